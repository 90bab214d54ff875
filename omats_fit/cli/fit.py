"""``omats-fit fit``: fit a capture's photos, write the material, its report and pictures."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..common.outputs import OutputError, OutputPlan, Staging, UsageError
from .exit_codes import EXIT_POOR_FIT
from .export import _plan_gltf
from .inputs import _capture_file, _capture_inputs
from .interrupts import _INTERRUPTS
from .progress import _Progress
from .stages import _load_engine, _load_scenes, _stage


def _fit_outputs(args: argparse.Namespace, capture, toml: Path) -> tuple[Path, Path | None]:
    """``--out`` and ``--report`` (with the report's pictures), all checked."""
    from ..report.report import report_paths

    plan = OutputPlan(_capture_inputs(capture, toml))
    out = plan.file(args.out, "--out")
    if args.gltf:
        _plan_gltf(plan, args.gltf)
    if getattr(args, "maps", None):
        from ..maps.fit_maps import map_files

        images, pictures = map_files(out, Path(args.report) if args.report else None, args.maps)
        for image in images:
            plan.output(image, f"a map of --out ({image.name})")
        for picture in pictures:
            plan.output(picture, f"a map picture of --report ({picture.name})")
    if not args.report:
        return out, None
    report = plan.file(args.report, "--report")
    loss_plot, pictures = report_paths(report, [p.file.stem for p in capture.photos])
    plan.output(loss_plot, f"the loss plot of --report ({loss_plot.name})")
    for photo, picture in zip(capture.photos, pictures):
        plan.output(picture, f"the comparison image of {photo.file.name} ({picture.name})")
    return out, report


def _fit(args: argparse.Namespace, capture):
    """Returns ``(type, result, targets, material to write)``: :func:`omats_fit.fit`."""
    from ..fitting.api import fit

    with _Progress(args.quiet) as progress:
        fitted = fit(capture, _fit_options(args), type=args.type, resolution=args.resolution, progress=progress)
    return fitted.kind, fitted.result, fitted.targets, fitted.material


def _fit_maps(args: argparse.Namespace, capture, kind: str, result, targets, out: Path, report: Path | None):
    """``(material, result, files, report entries)`` of ``--maps``: the
    uniform fit refitted with the maps held, and the maps' files."""
    from ..maps.fit_maps import MapOptions, fit_maps, write_png

    if kind != "common":
        raise UsageError(f"--maps fits the maps of a Common material; these photos are of an {kind}")
    with _Progress(args.quiet) as progress:
        maps = fit_maps(capture, result, targets, _fit_options(args), MapOptions(args.maps, args.map_size, args.tileable),
                        out.stem, progress)
    files = [(out.with_name(f"{out.stem}{suffix}.png"), lambda path, codes=codes: write_png(path, codes))
             for suffix, codes in maps.images.items()]
    if report is not None:
        files += [(report.with_name(f"{report.stem}{suffix}.png"), lambda path, codes=codes: write_png(path, codes))
                  for suffix, codes in maps.pictures.items()]
    return maps.material, maps.result, files, {"maps": maps.report}


def _fit_options(args: argparse.Namespace):
    from ..fitting.types import FitOptions

    return FitOptions(solver=args.solver, fit=args.fit, time_limit=args.time_limit, spp=args.spp, renderer=args.renderer,
                      roughness_map="roughness" in (args.maps or ()))


def _write_fit(out: Path, report: Path | None, material, result, targets, helper=None, gltf=None, files=(),
               **extra) -> list[Path]:
    """The .mat file, the report (and with ``gltf``, the glTF export), moved
    into place together; ``helper`` (a ``_report.PictureHelper``) draws the
    report's pictures; ``files``, ``(path, write(path))`` pairs, are written
    with them (the maps)."""
    from ..mat.writer import write_material
    from ..report.report import write_report

    with Staging() as staging:
        written = [staging.write(out, lambda path: write_material(path, material))]
        if gltf:  # the material as the .mat file holds it (values rounded as written)
            from ..export import gltf_files
            from ..mat.matfile import parse_material
            from ..mat.writer import format_material

            as_written = parse_material(format_material(material)).material
            for path, data in gltf_files(as_written, gltf).items():
                staging.write(path, lambda staged, data=data: staged.write_bytes(data))
        if report is not None:  # second: the summary names it
            try:
                written += write_report(report, result, targets, staged=staging.path, helper=helper, **extra)
            except OSError as exc:
                raise OutputError(report, f"cannot write the report: {exc.strerror or exc}") from None
        written += [staging.write(path, write) for path, write in files]
        _INTERRUPTS.check()
        staging.commit()
    return written


def _number(value) -> str:
    """A value rounded to 3 decimals, without trailing zeros."""
    return f"{round(float(value), 3):.12g}"


def _count(n: int, thing: str) -> str:
    return f"{n} {thing}{'' if n == 1 else 's'}"


def _summary(kind: str, result, targets, written: list[Path]) -> list[str]:
    """A few short lines: the material, the verdict, the time and the files."""
    values = "; ".join(
        f"{k} {' '.join(map(_number, v)) if isinstance(v, (list, tuple)) else _number(v)}" for k, v in result.values.items()
    )
    lines = [f"{kind}: {values}"]
    verdict = getattr(result, "verdict", None)
    if verdict:
        rms = verdict.get("relative_rms")
        lines.append(f"verdict: {verdict.get('status')}" + (f" (relative RMS {rms:.3g})" if isinstance(rms, (int, float)) else ""))
        lines += [f"  {note}" for note in verdict.get("notes", [])]
        if verdict.get("status") == "underdetermined":
            lines += [f"  {name} is not fixed by these photos: {fix}" for name, fix in verdict.get("undetermined", {}).items()]
    wrote = str(written[0]) + (f", report {written[1]} (+ {_count(len(written) - 2, 'image')})" if len(written) > 1 else "")
    lines.append(f"{_count(len(targets), 'photo')} in {result.time_s:.1f} s; wrote {wrote}")
    return lines


def _cmd_fit(args: argparse.Namespace) -> int:
    from ..report.pictures import PictureHelper

    # Started first, it has imported matplotlib when the fit ends.
    helper = PictureHelper.start() if args.report else None
    try:
        return _fit_and_write(args, helper)
    finally:
        if helper is not None:
            helper.close()


def _photo_notes(capture) -> dict:
    """The report's ``notes`` on how photos were read (an alpha channel used as a mask)."""
    from ..capture.photos import alpha_note

    notes = [n for n in (alpha_note(p.file) for p in capture.photos) if n]
    return {"notes": notes} if notes else {}


def _fit_and_write(args: argparse.Namespace, helper) -> int:
    from ..capture.capture_file import load_capture

    capture = load_capture(args.photos)
    out, report = _fit_outputs(args, capture, _capture_file(args.photos))
    _load_engine(solver=True)
    if args.type != "illuminant":  # a Common fit's solver step compiles while the photos are read
        from ..fitting.compile import start_compiling_for

        start_compiling_for(capture, _fit_options(args))
    _load_scenes(capture)
    _INTERRUPTS.check()
    with _stage("the fit failed"):
        kind, result, targets, material = _fit(args, capture)
    files, extra = [], _photo_notes(capture)
    if args.maps:
        with _stage("the map fit failed"):
            material, result, files, maps_entry = _fit_maps(args, capture, kind, result, targets, out, report)
        extra.update(maps_entry)
    written = _write_fit(out, report, material, result, targets, helper, gltf=args.gltf, files=files,
                         capture=str(capture.path), material_type=kind, **extra)
    if not args.quiet:
        print("\n".join(_summary(kind, result, targets, written)))
    if (getattr(result, "verdict", None) or {}).get("status") == "poor_fit":
        where = f"; see {report}" if report else "; --report shows where"
        print(f"omats-fit: the fitted material does not explain the photos (verdict: poor_fit){where}", file=sys.stderr)
        return EXIT_POOR_FIT
    return 0
