"""The ``omats-fit`` command line (contract in ``shared/DESIGN.md``).

Exit codes: 0 success, 1 invalid input (a message names the file and the
problem), 2 usage error. A user's mistake never shows a traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from ._diagnostics import Diagnostic, InputError
from ._matfile import load_material
from ._solve import SOLVER_NAMES
from ._targets import DEFAULT_RESOLUTION

COMMANDS = ("fit", "render", "convert", "check")


class UsageError(Exception):
    """A command line that cannot work, found after parsing: exit 2."""


def _output(path: str, what: str) -> Path:
    """An output file's path, its folder created; refuses a directory."""
    out = Path(path)
    if out.is_dir():
        raise InputError(Diagnostic("error", f"{what} is a directory; give a file name", str(out)))
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 0, got {text!r}")
    return value


def _cmd_check(args: argparse.Namespace) -> int:
    status = 0
    for path in args.files:
        result = load_material(path)
        for diagnostic in result.diagnostics:
            print(diagnostic, file=sys.stdout if diagnostic.severity == "error" else sys.stderr)
        if not result.ok:
            status = 1
    return status


def _fit_names(text: str) -> tuple[str, ...]:
    from ._fit import FIT_NAMES

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in FIT_NAMES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown parameter {', '.join(unknown) or '(none)'}; choose from {', '.join(FIT_NAMES)}"
        )
    return names


class _Progress:
    """A progress line on stderr: phase, step and loss (rich)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        if not quiet:
            from rich.console import Console
            from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

            self.bar = Progress(
                SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=Console(stderr=True)
            )
            self.task = self.bar.add_task("fitting", total=None)

    def __enter__(self):
        if not self.quiet:
            self.bar.start()
        return self

    def __exit__(self, *exc):
        if not self.quiet:
            self.bar.stop()

    def __call__(self, phase: str, step: int, loss: float) -> None:
        if not self.quiet:
            self.bar.update(self.task, description=f"fitting [bold]{phase}[/]  step {step}  loss {loss:.3e}")


def _cmd_fit(args: argparse.Namespace) -> int:
    import forward

    from ._capture import load_capture
    from ._convert import omats1_from_omats2
    from ._fit import FitOptions, fit_capture
    from ._illuminant import fit_illuminant, looks_emissive
    from ._matfile import write_material
    from ._targets import photo_targets

    if args.type == "glass":
        raise InputError(
            Diagnostic("error", "fitting a glass material is not supported yet; use --type common or illuminant", str(args.photos))
        )
    out = _output(args.out, "--out")
    report = _output(args.report, "--report") if args.report else None
    forward.use_variant()
    capture = load_capture(args.photos)
    targets = photo_targets(capture, resolution=args.resolution)
    options = FitOptions(solver=args.solver, fit=args.fit, time_limit=args.time_limit, spp=args.spp)
    kind = args.type or ("illuminant" if looks_emissive(capture.sample, targets) else "common")
    if kind == "illuminant":
        result = fit_illuminant(capture.sample, targets, options)
        material = result.material
    else:
        if not any(t.view.lights for t in targets):
            raise InputError(Diagnostic("error", "the capture has no light, so a Common material shows nothing: add a [[light]]", str(capture.path / "capture.toml")))
        with _Progress(args.quiet) as progress:
            result, targets = fit_capture(capture, options, resolution=args.resolution, progress=progress)
        material = omats1_from_omats2(result.material)
    write_material(out, material)
    written = [out]
    if report:
        from ._report import write_report

        written += write_report(report, result, targets, capture=str(capture.path), material_type=kind)
    if not args.quiet:
        values = ", ".join(
            f"{k} {'(' + ', '.join(f'{c:.3f}' for c in v) + ')' if isinstance(v, list) else f'{v:.3f}'}"
            for k, v in result.values.items()
        )
        left = "; ".join(f"{k}: {why}" for k, why in result.left_out.items()) or "nothing"
        print(
            f"Fitted {', '.join(result.fitted)} to {len(targets)} photo(s) in {result.time_s:.1f} s "
            f"({result.steps} {result.solver} steps, {result.reason}): {values}. "
            f"Check loss at {options.check_spp} spp: {result.final_loss:.3g} (fit {result.fit_loss:.3g}). "
            f"Left out: {left}. Wrote {', '.join(map(str, written))}."
        )
    return 0


def _photo_size(photo) -> tuple[int, int] | None:
    if photo.camera.width and photo.camera.height:
        return photo.camera.width, photo.camera.height
    if photo.file.is_file():
        from ._photos import read_photo

        h, w = read_photo(photo.file).weight.shape
        return w, h
    return None


def _cmd_render(args: argparse.Namespace) -> int:
    import dataclasses

    import forward
    import mitsuba as mi
    import numpy as np

    from forward.scene import scene_dict

    from ._capture import load_capture
    from ._matfile import read_material
    from ._photos import write_image
    from ._scene_material import image_resolver, path_depth, scene_material

    material = read_material(args.material)
    resolve = image_resolver(Path(args.material))
    capture = load_capture(args.capture, photos_must_exist=False)
    shots = [(p.file.stem, p.camera, p.lights, p, p.file.suffix) for p in capture.photos]
    if not shots:
        shots = [("render", capture.camera, capture.lights, None, ".exr")]
    out = Path(args.out)
    to_directory = args.out.endswith("/") or out.is_dir()
    if len(shots) > 1 and not to_directory:
        raise UsageError(f"--out {args.out}: the capture has {len(shots)} photos; give a directory (ending in /)")
    if not to_directory and out.suffix.lower() not in (".exr", ".png"):
        raise UsageError(f"--out {args.out}: the image must end in .exr or .png (or give a directory ending in /)")
    if to_directory:
        out.mkdir(parents=True, exist_ok=True)
    else:
        out = _output(args.out, "--out")
    forward.use_variant()
    for stem, camera, lights, photo, suffix in shots:
        size = _photo_size(photo) if photo is not None else (camera.width, camera.height)
        if not size or not all(size):
            raise InputError(
                Diagnostic("error", "the camera needs width and height (no photo file to take them from)", str(capture.path / "capture.toml"))
            )
        camera = dataclasses.replace(camera, width=size[0], height=size[1])
        shading = scene_material(material, resolve_image=resolve, center=capture.sample.center)
        scene = mi.load_dict(scene_dict(capture.sample, camera, lights, shading, spp=args.spp, max_depth=path_depth(material)))
        image = np.array(mi.render(scene, spp=args.spp, seed=args.seed), dtype=np.float32)
        if photo is not None and photo.exposure != "fit":
            image /= 2.0 ** float(photo.exposure)  # the photo's values times 2^EV are radiance
        target = out / f"{stem}{suffix.lower() if suffix.lower() in ('.exr', '.png') else '.exr'}" if to_directory else out
        write_image(target, image, encoding=photo.encoding if photo is not None else None)
        print(f"wrote {target}", file=sys.stderr)
    return 0


def _mat_inputs(paths: list[str]) -> list[Path]:
    files = []
    for name in paths:
        path = Path(name)
        if path.is_dir():
            found = sorted(path.glob("*.mat"))
            if not found:
                raise InputError(Diagnostic("error", "no .mat files in this directory", str(path)))
            files += found
        elif path.is_file():
            files.append(path)
        else:
            raise InputError(Diagnostic("error", "no such file or directory", str(path)))
    return files


def _cmd_convert(args: argparse.Namespace) -> int:
    import json

    import forward

    from ._convert import omats2_from_omats1
    from ._fit import FitOptions
    from ._io import atomic_write_text
    from ._matfile import read_material, write_material
    from ._refit import convert_material
    from ._scene_material import material_type

    files = _mat_inputs(args.materials)
    materials = [read_material(f) for f in files]  # every input valid before anything is written
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seen = {}
    for f in files:
        if (out_dir / f.name).resolve() == f.resolve():
            raise InputError(Diagnostic("error", "--out-dir would overwrite this input; choose another directory", str(f)))
        if f.name in seen:
            raise InputError(Diagnostic("error", f"another input ({seen[f.name]}) has the same name: one would overwrite the other in --out-dir", str(f)))
        seen[f.name] = f
    forward.use_variant()
    entries = []
    for f, m in zip(files, materials):
        out = out_dir / f.name
        entry = {"file": str(f), "out": str(out)}
        if m.metallic is not None and m.roughness is not None:
            converted, entry["method"] = m, "already OMATS2: copied"
        elif material_type(m) != "common":
            converted, entry["method"] = omats2_from_omats1(m), "analytic (only Common materials are refitted)"
        else:
            with _Progress(args.quiet) as progress:
                conversion = convert_material(m, FitOptions(time_limit=args.time_limit), progress)
            converted = conversion.material
            r = conversion.fit
            entry.update(
                method="rendered as OMATS1 and refitted",
                fitted=r.fitted,
                left_out=r.left_out,
                material=r.values,
                loss=r.final_loss,
                analytic={k: getattr(conversion.analytic, k) for k in ("base_color", "metallic", "roughness")},
                analytic_loss=conversion.analytic_loss,
                time_s=r.time_s,
            )
        write_material(out, converted)
        entries.append(entry)
        if not args.quiet:
            gain = f", loss {entry['loss']:.3g} vs analytic {entry['analytic_loss']:.3g}" if "loss" in entry else ""
            print(f"{f} -> {out}: {entry['method']}{gain}")
    if args.report:
        atomic_write_text(_output(args.report, "--report"), json.dumps({"materials": entries}, indent=2) + "\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="omats-fit",
        description="Fit OMATS2 materials to photos of a known sample, render and check OFML materials.",
        epilog="'omats-fit PHOTOS_DIR --out OUT.mat' is short for 'omats-fit fit PHOTOS_DIR --out OUT.mat'.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    fit = sub.add_parser("fit", help="fit an OMATS2 material to the photos of a capture directory")
    fit.add_argument("photos", metavar="PHOTOS_DIR", help="a directory with capture.toml and its photos")
    fit.add_argument("--out", required=True, metavar="OUT.mat", help="the .mat file to write")
    fit.add_argument("--report", metavar="REPORT.json", help="also write a JSON report, a loss plot and comparisons")
    fit.add_argument("--type", choices=("common", "glass", "illuminant"), help="the material type (default: from the photos)")
    fit.add_argument("--fit", type=_fit_names, metavar="NAMES", help="comma-separated parameters to fit (default: decide)")
    fit.add_argument("--solver", choices=(*SOLVER_NAMES, "adam"), default="lm", help="least-squares solver, or the adam baseline (default: lm)")
    fit.add_argument("--time-limit", type=_seconds, metavar="S", help="stop after S seconds, keeping the best so far")
    fit.add_argument("--resolution", type=_positive_int, default=DEFAULT_RESOLUTION, metavar="PX",
                     help=f"longest image side fitted (default: {DEFAULT_RESOLUTION})")
    fit.add_argument("--spp", type=_positive_int, default=16, help="samples per pixel while fitting (default: 16)")
    fit.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    fit.set_defaults(run=_cmd_fit)

    render = sub.add_parser("render", help="render a material as a capture's camera sees it")
    render.add_argument("material", metavar="MATERIAL.mat")
    render.add_argument("--capture", required=True, metavar="DIR_OR_TOML")
    render.add_argument("--out", required=True, metavar="IMAGE.exr|IMAGE.png|DIR/")
    render.add_argument("--spp", type=_positive_int, default=64, help="samples per pixel (default: 64)")
    render.add_argument("--seed", type=int, default=0, help="sampler seed (default: 0)")
    render.set_defaults(run=_cmd_render)

    convert = sub.add_parser("convert", help="convert OMATS1 materials to OMATS2 by rendering and refitting")
    convert.add_argument("materials", nargs="+", metavar="OLD.mat|DIR", help=".mat files, or directories of them")
    convert.add_argument("--out-dir", required=True, metavar="NEW/", help="where the converted files go (same names)")
    convert.add_argument("--report", metavar="REPORT.json", help="also write a JSON report with the evidence")
    convert.add_argument("--time-limit", type=_seconds, metavar="S", help="seconds per material, keeping the best so far")
    convert.add_argument("--quiet", action="store_true", help="no progress and no summary")
    convert.set_defaults(run=_cmd_convert)

    check = sub.add_parser("check", help="validate .mat files; exit 1 if any is invalid")
    check.add_argument("files", nargs="+", metavar="FILE.mat")
    check.set_defaults(run=_cmd_check)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in COMMANDS and not argv[0].startswith("-"):
        argv.insert(0, "fit")  # the main job needs no sub-command
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except UsageError as exc:
        parser.print_usage(sys.stderr)
        print(f"omats-fit: error: {exc}", file=sys.stderr)
        return 2
    except InputError as exc:
        for diagnostic in exc.diagnostics:
            print(diagnostic, file=sys.stderr)
        return 1
    except OSError as exc:  # an output that cannot be written
        print(f"{exc.filename}: error: {exc.strerror}", file=sys.stderr)
        return 1
    except RuntimeError as exc:  # Mitsuba refusing a scene: a broken mesh or environment map
        print(f"omats-fit: error: cannot build the scene: {str(exc).strip().splitlines()[-1]}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("omats-fit: interrupted", file=sys.stderr)
        return 130
