"""``omats-fit convert``: OMATS1 materials to OMATS2, by rendering and refitting."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..common.diagnostics import InputError
from ..common.outputs import OutputError, OutputPlan, writable_folder


def _mat_inputs(paths: list[str]) -> list[Path]:
    """The .mat files (suffix in any case) named or in the named folders; a
    name that is neither is reported by the batch, which goes on."""
    from ..conversion.catalogue import gather_inputs

    return gather_inputs(paths)[0]


def _convert_outputs(args: argparse.Namespace, files: list[Path]) -> tuple[Path, Path | None]:
    """``--out-dir`` (one file per input, same name) and ``--report``, checked."""
    out_dir = Path(args.out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(args.out_dir, "is a file, not a folder")
    writable_folder(out_dir, args.out_dir)
    # An output that is an input, or two inputs of one name: usage errors (2), as for fit and render.
    plan = OutputPlan((f, f"the input {f.name}") for f in files)
    for f in files:
        plan.output(out_dir / f.name, f"the conversion of {f}")
        if args.gltf:
            plan.output((out_dir / f.name).with_suffix(".gltf"), f"the glTF export of {f}")
            plan.output((out_dir / f.name).with_suffix(".bin"), f"the glTF buffer of {f}")
    return out_dir, plan.file(args.report, "--report") if args.report else None


def _convert_batch(args: argparse.Namespace, out_dir: Path, report: Path | None) -> int:
    """Convert every input (omats_fit.conversion.batch); each bad file is one line on
    stderr and the rest go on; 1 if any failed."""
    from ..conversion.batch import convert_batch

    def show(entry: dict) -> None:
        if entry["status"] == "failed":
            # One line per bad file: its first problem (a diagnostic already
            # starts FILE:LINE:COL), and how many more the batch report lists.
            first, more = entry["errors"][0], len(entry["errors"]) - 1
            line = first if first.startswith(entry["file"]) else f"{entry['file']}: {first}"
            print(line + (f" (and {more} more)" if more else ""), file=sys.stderr)
        elif not args.quiet and entry["status"] == "converted":
            errors = entry.get("image_error")
            detail = f" (image error {errors['written']:.3g}, analytic {errors['analytic']:.3g})" if errors else ""
            print(f"{entry['file']} -> {entry['out']}: {entry.get('written', entry['method'])}{detail}")
        if args.gltf and entry["status"] in ("converted", "skipped"):
            gltf_failures.extend(_convert_gltf(entry))

    gltf_failures: list[str] = []

    result = convert_batch(
        args.materials, out_dir, workers=args.workers, cluster=args.cluster, report=report,
        time_limit=args.time_limit, progress=not args.quiet, on_entry=show, library=args.library,
    )
    if not args.quiet:
        s = result.summary
        print(f"{s['converted']} converted, {s['skipped']} skipped (already done), {s['failed']} failed; {result.engine}, {result.time_s:.0f} s", file=sys.stderr)
    return 1 if result.failed or gltf_failures else 0


def _convert_gltf(entry: dict) -> list[str]:
    """Write a converted material's glTF beside it (``--gltf``), its images
    found beside the input; a skipped one's only if missing. The failure, if
    any, is one line on stderr."""
    from ..export import export_gltf

    gltf = Path(entry["out"]).with_suffix(".gltf")
    if entry["status"] == "skipped" and gltf.is_file():
        return []
    try:
        export_gltf(entry["out"], gltf, image_dir=Path(entry["file"]).parent)
    except (InputError, OutputError, OSError) as exc:
        line = str(exc).splitlines()[0]
        print(line if line.startswith(str(entry["out"])) else f"{gltf}: error: {line}", file=sys.stderr)
        return [line]
    return []


def _cmd_convert(args: argparse.Namespace) -> int:
    files = _mat_inputs(args.materials)
    out_dir, report = _convert_outputs(args, files)  # checked before anything converts
    return _convert_one(args, out_dir, report)


#: The name the tests patch to see that nothing converts before the outputs are checked.
_convert_one = _convert_batch
