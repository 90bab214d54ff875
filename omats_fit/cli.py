"""The ``omats-fit`` command line (contract in ``shared/DESIGN.md``).

Exit codes: 0 success, 1 invalid input (a message names the file and the
problem), 2 usage error, 3 fitted and written but the photos are not explained
(the verdict is ``poor_fit``), 130 interrupted. A user's mistake never shows a
traceback.

Only the standard library and the light modules are imported here; each
command imports what it needs (JAX, Mitsuba, scikit-image) itself, so that
``--help``, ``--version`` and ``check`` start at once.
"""

from __future__ import annotations

import argparse
import atexit
import math
import os
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from . import __version__
from ._config import configure
from ._constants import DEFAULT_RESOLUTION, SOLVER_NAMES
from ._diagnostics import Diagnostic, InputError
from ._outputs import OutputError, OutputPlan, Staging, UsageError, names_a_folder, writable_folder

COMMANDS = ("fit", "render", "convert", "check")
EXIT_INPUT, EXIT_USAGE, EXIT_POOR_FIT, EXIT_INTERRUPTED = 1, 2, 3, 130
#: Largest image rendered (pixels): 4096 x 4096. More costs tens of GB.
MAX_RENDER_PIXELS = 4096 * 4096
#: Largest fitting resolution (longest side, pixels).
MAX_RESOLUTION = 4096
#: Mitsuba's sampler seed is an unsigned 32-bit integer.
MAX_SEED = 2**32 - 1
#: Image types `render --out` writes.
RENDER_SUFFIXES = (".exr", ".png")


class StageError(Exception):
    """A library (Mitsuba, Dr.Jit, JAX) failed; the message says at what: exit 1."""


# ---------------------------------------------------------------- arguments


def _integer(text: str, low: int, high: int | None, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or value < low or (high is not None and value > high):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    return _integer(text, 1, None, "a positive integer")


def _resolution(text: str) -> int:
    return _integer(text, 1, MAX_RESOLUTION, f"a number of pixels from 1 to {MAX_RESOLUTION}")


def _seed(text: str) -> int:
    return _integer(text, 0, MAX_SEED, f"an integer from 0 to {MAX_SEED} (2^32 - 1)")


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 0, got {text!r}")
    return value


def _fit_names(text: str) -> tuple[str, ...]:
    with _INTERRUPTS.held():
        from ._fit import FIT_NAMES

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in FIT_NAMES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown parameter {', '.join(unknown) or '(none)'}; choose from {', '.join(FIT_NAMES)}"
        )
    return names


# ---------------------------------------------------------------- failures


def _mentions_interrupt(exc: BaseException | None) -> bool:
    """Whether ``exc`` is, wraps or reports a KeyboardInterrupt (Dr.Jit and
    JAX callbacks turn one into a RuntimeError that names it)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt) or "KeyboardInterrupt" in str(exc):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


class _Interrupts:
    """Ctrl-C made reliable. SIGINT raises KeyboardInterrupt as usual, except
    inside :meth:`held` blocks, and is also remembered: one raised where
    Python can only print "Exception ignored" (a gc callback, a ``__del__``)
    is dropped silently, and :meth:`check` stops the run at the next step or
    before files are written."""

    def __init__(self):
        self.hit = False
        self.installed = False
        self.holding = False

    def __enter__(self) -> _Interrupts:
        self.hit = False
        self.installed = (
            threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler
        )
        if self.installed:
            signal.signal(signal.SIGINT, self._handler)
            self.unraisable, sys.unraisablehook = sys.unraisablehook, self._unraisable
        return self

    def __exit__(self, *exc) -> None:
        if self.installed:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            sys.unraisablehook = self.unraisable

    def _handler(self, signum, frame):
        self.hit = True
        if not self.holding:
            raise KeyboardInterrupt

    @contextmanager
    def held(self) -> Iterator[None]:
        """Ctrl-C waits for the end of the block: a KeyboardInterrupt inside
        the start-up of a C++ extension (JAX's, Dr.Jit's) aborts the process."""
        self.holding = True
        try:
            yield
        finally:
            self.holding = False
        self.check()

    def _unraisable(self, info) -> None:
        if not issubclass(info.exc_type, KeyboardInterrupt):
            self.unraisable(info)

    def check(self) -> None:
        if self.hit:
            raise KeyboardInterrupt


_INTERRUPTS = _Interrupts()


def _load_engine(*, solver: bool) -> None:
    """Import Mitsuba and Dr.Jit (and JAX with ``solver``) and pick the variant."""
    with _INTERRUPTS.held():
        import forward

        from . import _photos  # noqa: F401  (OpenImageIO, scikit-image)

        forward.use_variant()
        if solver:
            from . import _fit  # noqa: F401  (JAX, optimistix)


def _last_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[-1].strip() if lines else type(exc).__name__


@contextmanager
def _stage(what: str, sample=None, lights=()) -> Iterator[None]:
    """Turn a RuntimeError from the libraries into a :class:`StageError`
    that starts with ``what`` (or into the KeyboardInterrupt it carries).
    Given the scene's ``sample`` and ``lights``, the message names the file
    (mesh, environment map) behind the part of the scene that failed; a
    binary mesh that Mitsuba reads as text fails with a UnicodeDecodeError."""
    try:
        yield
    except (RuntimeError, UnicodeDecodeError) as exc:
        if _mentions_interrupt(exc):
            raise KeyboardInterrupt from exc
        file = _scene_file(exc, sample, lights)
        binary = file is not None and isinstance(exc, UnicodeDecodeError)
        why = f"not a file Mitsuba can read ({exc})" if binary else _last_line(exc)
        raise StageError(f"{what}: {f'{file}: ' if file else ''}{why}") from exc


def _scene_file(exc: BaseException, sample, lights) -> Path | None:
    """The file of the scene node a Mitsuba error names (``forward.scene``'s
    ``sample`` and ``light_<i>``), if that node reads one."""
    import re

    if isinstance(exc, UnicodeDecodeError) or re.search(r'node "sample"', str(exc)):
        return getattr(sample, "file", None)
    match = re.search(r'node "light_(\d+)"', str(exc))
    if match and int(match.group(1)) < len(lights):
        return getattr(lights[int(match.group(1))], "file", None)
    return None


# ---------------------------------------------------------------- inputs and outputs


def _capture_file(path: str) -> Path:
    from ._capture import CAPTURE_FILE

    return Path(path) / CAPTURE_FILE if Path(path).is_dir() else Path(path)


def _capture_inputs(capture, toml: Path, *, photos: bool = True) -> list[tuple[Path, str]]:
    """The files a capture reads: its TOML, photos and masks, mesh, environment maps."""
    inputs = [(toml, f"the capture file {toml.name}"), (capture.sample.file, "the sample's mesh")]
    lights = list(capture.lights)
    for p in capture.photos:
        if photos:
            inputs.append((p.file, f"the photo {p.file.name}"))
        inputs.append((p.mask, "a photo's mask"))
        lights += p.lights
    inputs += [(light.file, "an environment map") for light in lights]
    return [(path, what) for path, what in inputs if path is not None]


def _fit_outputs(args: argparse.Namespace, capture, toml: Path) -> tuple[Path, Path | None]:
    """``--out`` and ``--report`` (with the report's pictures), all checked."""
    from ._report import report_paths

    plan = OutputPlan(_capture_inputs(capture, toml))
    out = plan.file(args.out, "--out")
    if not args.report:
        return out, None
    report = plan.file(args.report, "--report")
    loss_plot, pictures = report_paths(report, [p.file.stem for p in capture.photos])
    plan.output(loss_plot, f"the loss plot of --report ({loss_plot.name})")
    for photo, picture in zip(capture.photos, pictures):
        plan.output(picture, f"the comparison image of {photo.file.name} ({picture.name})")
    return out, report


# ---------------------------------------------------------------- check


def _cmd_check(args: argparse.Namespace) -> int:
    from ._matfile import load_material

    status = 0
    for path in args.files:
        result = load_material(path)
        for diagnostic in sorted(result.diagnostics, key=lambda d: (d.line, d.col)):
            print(diagnostic)  # errors and warnings on one stream, in file order
        if not result.ok:
            status = 1
    return status


# ---------------------------------------------------------------- fit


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
        _INTERRUPTS.check()
        if not self.quiet:
            self.bar.update(self.task, description=f"fitting [bold]{phase}[/]  step {step}  loss {loss:.3e}")


def _load_scenes(capture) -> None:
    """Load the sample under each photo's lights once (a tiny camera, a plain
    BSDF), so that a broken mesh or environment map is named before the fit."""
    import dataclasses

    import mitsuba as mi

    from forward.scene import scene_dict

    camera = dataclasses.replace(capture.camera, width=4, height=4)
    for lights in dict.fromkeys(p.lights for p in capture.photos) or [capture.lights]:
        with _stage("cannot build the scene", capture.sample, lights):
            mi.load_dict(scene_dict(capture.sample, camera, lights, {"bsdf": {"type": "diffuse"}}))


def _fit(args: argparse.Namespace, capture):
    """Returns ``(type, result, targets, material to write)``."""
    from ._convert import omats1_from_omats2
    from ._fit import fit_targets, start_compiling_for
    from ._illuminant import fit_illuminant, looks_emissive
    from ._targets import photo_targets

    targets = photo_targets(capture, resolution=args.resolution)
    _INTERRUPTS.check()
    options = _fit_options(args)
    kind = args.type or ("illuminant" if looks_emissive(capture.sample, targets) else "common")
    _INTERRUPTS.check()
    if kind == "illuminant":
        result = fit_illuminant(capture.sample, targets, options)
        return kind, result, targets, result.material
    if not any(t.view.lights for t in targets):
        raise InputError(Diagnostic("error", "the capture has no light, so a Common material shows nothing: add a [[light]]", str(capture.path / "capture.toml")))
    # The solver's step, compiling since the engine loaded: waited for, so that
    # its threads do not share the cores with the fit (its clock starts after).
    start_compiling_for(capture, options).join()
    with _Progress(args.quiet) as progress:
        result = fit_targets(capture.sample, targets, options, progress)
    return kind, result, targets, omats1_from_omats2(result.material)


def _fit_options(args: argparse.Namespace):
    from ._fit import FitOptions

    return FitOptions(solver=args.solver, fit=args.fit, time_limit=args.time_limit, spp=args.spp, renderer=args.renderer)


def _write_fit(out: Path, report: Path | None, material, result, targets, helper=None, **extra) -> list[Path]:
    """The .mat file and the report, moved into place together; ``helper``
    (a ``_report.PictureHelper``) draws the report's pictures."""
    from ._matfile import write_material
    from ._report import write_report

    with Staging() as staging:
        written = [staging.write(out, lambda path: write_material(path, material))]
        if report is not None:
            try:
                written += write_report(report, result, targets, staged=staging.path, helper=helper, **extra)
            except OSError as exc:
                raise OutputError(report, f"cannot write the report: {exc.strerror or exc}") from None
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
    wrote = str(written[0]) + (f", report {written[1]} (+ {_count(len(written) - 2, 'image')})" if len(written) > 1 else "")
    lines.append(f"{_count(len(targets), 'photo')} in {result.time_s:.1f} s; wrote {wrote}")
    return lines


def _cmd_fit(args: argparse.Namespace) -> int:
    from ._report import PictureHelper

    # Started first, it has imported matplotlib when the fit ends.
    helper = PictureHelper.start() if args.report else None
    try:
        return _fit_and_write(args, helper)
    finally:
        if helper is not None:
            helper.close()


def _fit_and_write(args: argparse.Namespace, helper) -> int:
    from ._capture import load_capture

    capture = load_capture(args.photos)
    out, report = _fit_outputs(args, capture, _capture_file(args.photos))
    _load_engine(solver=True)
    if args.type != "illuminant":  # a Common fit's solver step compiles while the photos are read
        from ._fit import start_compiling_for

        start_compiling_for(capture, _fit_options(args))
    _load_scenes(capture)
    _INTERRUPTS.check()
    with _stage("the fit failed"):
        kind, result, targets, material = _fit(args, capture)
    written = _write_fit(out, report, material, result, targets, helper, capture=str(capture.path), material_type=kind)
    if not args.quiet:
        print("\n".join(_summary(kind, result, targets, written)))
    if (getattr(result, "verdict", None) or {}).get("status") == "poor_fit":
        where = f"; see {report}" if report else "; --report shows where"
        print(f"omats-fit: the fitted material does not explain the photos (verdict: poor_fit){where}", file=sys.stderr)
        return EXIT_POOR_FIT
    return 0


# ---------------------------------------------------------------- render


def _photo_size(photo) -> tuple[int, int] | None:
    if photo.camera.width and photo.camera.height:
        return photo.camera.width, photo.camera.height
    if photo.file.is_file():
        from ._photos import read_photo

        h, w = read_photo(photo.file).weight.shape
        return w, h
    return None


def _shot_size(photo, camera, toml: Path) -> tuple[int, int]:
    """A render's size: the camera's, else its photo's; refuses one too large."""
    size = _photo_size(photo) if photo is not None else (camera.width, camera.height)
    if not size or not all(size):
        raise InputError(Diagnostic("error", "the camera needs width and height (no photo file to take them from)", str(toml)))
    w, h = size
    if w * h > MAX_RENDER_PIXELS:
        what = f"the render of {photo.file.name}" if photo is not None else "the render"
        message = f"{what} would be {w} x {h} = {w * h} pixels; at most {MAX_RENDER_PIXELS} (4096 x 4096) can be rendered"
        raise InputError(Diagnostic("error", message, str(toml)))
    return w, h


def _render_name(photo, capture) -> Path:
    """A photo's render in ``--out DIR/``: its path in the capture directory
    (its own name and suffix, so the capture can be refitted as it stands)."""
    if photo is None:
        return Path("render.exr")
    try:
        return photo.file.resolve().relative_to(capture.path.resolve())
    except ValueError:  # a photo outside the capture directory
        return Path(photo.file.name)


def _texture_files(material, mat_file: Path) -> list[Path]:
    from ._matfile import find_texture

    found = (find_texture(mat_file.parent, name, m.file_types) for m in material.maps().values() for name in m.file_names)
    return [f for f in found if f is not None]


def _render_outputs(args: argparse.Namespace, capture, material, shots) -> list[Path]:
    """One checked output path per shot. Photos may be overwritten (that is how
    a synthetic capture is made); the material, its textures and the rest of
    the capture may not."""
    plan = OutputPlan(_capture_inputs(capture, _capture_file(args.capture), photos=False))
    plan.add_input(Path(args.material), "the material")
    for texture in _texture_files(material, Path(args.material)):
        plan.add_input(texture, f"the texture {texture.name}")
    folder = Path(args.out)
    if not (names_a_folder(args.out) or folder.is_dir()):
        if len(shots) > 1:
            raise UsageError(f"--out {args.out}: the capture has {len(shots)} photos; give a directory (ending in /)")
        if folder.suffix.lower() not in RENDER_SUFFIXES:
            raise UsageError(f"--out {args.out}: the image must end in .exr or .png (or give a directory ending in /)")
        return [plan.file(args.out, "--out")]
    if folder.exists() and not folder.is_dir():
        raise OutputError(args.out, "is a file, not a folder")
    writable_folder(folder, args.out)
    return [plan.output(folder / _render_name(photo, capture), f"the render of {name}") for name, _, _, photo in shots]


def _write_jpeg(path: Path, rgb, encoding: str | None) -> None:
    """An 8-bit JPEG, sRGB-encoded unless the photo's encoding is linear."""
    import numpy as np
    import OpenImageIO as oiio

    from ._color import linear_to_srgb

    rgb = np.clip(rgb, 0.0, 1.0)
    data = np.round((rgb if encoding == "linear" else linear_to_srgb(rgb)) * 255).astype(np.uint8)
    spec = oiio.ImageSpec(data.shape[1], data.shape[0], data.shape[2], oiio.UINT8)
    spec.attribute("Compression", "jpeg:95")
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec) or not out.write_image(data):
        raise OSError(f"cannot write JPEG: {(out.geterror() if out else '') or oiio.geterror()}")
    out.close()


def _write_render(path: Path, image, encoding: str | None) -> None:
    from ._photos import write_image

    if path.suffix.lower() in (".jpg", ".jpeg"):
        _write_jpeg(path, image, encoding)
    else:
        write_image(path, image, encoding=encoding)


def _render_shot(args: argparse.Namespace, capture, material, camera, lights):
    import mitsuba as mi
    import numpy as np

    from forward.scene import scene_dict

    from ._scene_material import image_resolver, path_depth, scene_material

    with _stage("cannot build the scene", capture.sample, lights):
        shading = scene_material(material, resolve_image=image_resolver(Path(args.material)), center=capture.sample.center)
        if args.renderer == "deferred":
            return _render_deferred(args, capture, material, shading, camera, lights)
        scene = mi.load_dict(scene_dict(capture.sample, camera, lights, shading, spp=args.spp, max_depth=path_depth(material)))
    with _stage("rendering failed"):
        return np.array(mi.render(scene, spp=args.spp, seed=args.seed), dtype=np.float32)


def _render_deferred(args: argparse.Namespace, capture, material, shading, camera, lights):
    """What the fit draws: deferred shading, sqrt(spp) x sqrt(spp) rays per pixel."""
    import numpy as np

    from forward.deferred import DeferredRenderer
    from forward.render import View

    from ._scene_material import material_type

    if material_type(material) != "common" or "emitter" in shading:
        raise UsageError(f"--renderer deferred draws Common materials only; {args.material} is {material_type(material)}: use --renderer path")
    subpixels = max(1, round(args.spp**0.5))
    renderer = DeferredRenderer(capture.sample, [View(camera, tuple(lights))], shading["bsdf"], subpixels=subpixels, seed=args.seed)
    return renderer.render()[0].astype(np.float32)


def _cmd_render(args: argparse.Namespace) -> int:
    import dataclasses

    from ._capture import load_capture
    from ._matfile import read_material

    material = read_material(args.material)
    capture = load_capture(args.capture, photos_must_exist=False)
    shots = [(p.file.name, p.camera, p.lights, p) for p in capture.photos] or [("render", capture.camera, capture.lights, None)]
    outputs = _render_outputs(args, capture, material, shots)
    toml = _capture_file(args.capture)
    _load_engine(solver=False)
    sizes = [_shot_size(photo, camera, toml) for _, camera, _, photo in shots]  # every photo read before any is replaced
    with Staging() as staging:
        for (_, camera, lights, photo), (w, h), target in zip(shots, sizes, outputs):
            _INTERRUPTS.check()
            image = _render_shot(args, capture, material, dataclasses.replace(camera, width=w, height=h), lights)
            if photo is not None and photo.exposure != "fit":
                image /= 2.0 ** float(photo.exposure)  # the photo's values times 2^EV are radiance
            encoding = photo.encoding if photo is not None else None
            staging.write(target, lambda path: _write_render(path, image, encoding))
        _INTERRUPTS.check()
        staging.commit()
    for target in outputs:
        print(f"wrote {target}", file=sys.stderr)
    return 0


# ---------------------------------------------------------------- convert


def _mat_inputs(paths: list[str]) -> list[Path]:
    """The .mat files (suffix in any case) named or in the named folders; a
    name that is neither is reported by the batch, which goes on."""
    from ._batch import gather_inputs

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
    return out_dir, plan.file(args.report, "--report") if args.report else None


def _convert_batch(args: argparse.Namespace, out_dir: Path, report: Path | None) -> int:
    """Convert every input (omats_fit._batch); each bad file is one line on
    stderr and the rest go on; 1 if any failed."""
    from ._batch import convert_batch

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

    result = convert_batch(
        args.materials, out_dir, workers=args.workers, cluster=args.cluster, report=report,
        time_limit=args.time_limit, progress=not args.quiet, on_entry=show,
    )
    if not args.quiet:
        s = result.summary
        print(f"{s['converted']} converted, {s['skipped']} skipped (already done), {s['failed']} failed; {result.engine}, {result.time_s:.0f} s", file=sys.stderr)
    return 1 if result.failed else 0


#: The name the tests patch to see that nothing converts before the outputs are checked.
_convert_one = _convert_batch


def _cmd_convert(args: argparse.Namespace) -> int:
    files = _mat_inputs(args.materials)
    out_dir, report = _convert_outputs(args, files)  # checked before anything converts
    return _convert_one(args, out_dir, report)


# ---------------------------------------------------------------- parser


def _add_fit_arguments(fit: argparse.ArgumentParser) -> None:
    fit.add_argument("photos", metavar="PHOTOS_DIR", help="a directory with capture.toml and its photos")
    fit.add_argument("--out", required=True, metavar="OUT.mat", help="the .mat file to write")
    fit.add_argument("--report", metavar="REPORT.json",
                     help="also write a JSON report, REPORT_loss.png (loss against time) and REPORT_<photo>.png (photo | fit | residual)")
    fit.add_argument("--type", choices=("common", "illuminant"), help="the material type (default: from the photos)")
    fit.add_argument("--fit", type=_fit_names, metavar="NAMES", help="comma-separated parameters to fit (default: decide)")
    fit.add_argument("--solver", choices=(*SOLVER_NAMES, "adam"), default="lm", help="least-squares solver, or the adam baseline (default: lm)")
    fit.add_argument("--time-limit", type=_seconds, metavar="S", help="stop fitting after S seconds (the final check may add about 1 s; start-up, about 3 s, comes before), keeping the best so far")
    fit.add_argument("--resolution", type=_resolution, default=DEFAULT_RESOLUTION, metavar="PX",
                     help=f"longest image side fitted, at most {MAX_RESOLUTION} (default: {DEFAULT_RESOLUTION})")
    fit.add_argument("--renderer", choices=("auto", "deferred", "path"), default="auto",
                     help="auto (default): deferred shading, or the path tracer where [sample] says interreflection = true")
    fit.add_argument("--spp", type=_positive_int, default=16, metavar="N", help="the path tracer's samples per pixel while fitting (default: 16)")
    fit.add_argument("--quiet", action="store_true", help="no progress bar and no summary")


def _add_render_arguments(render: argparse.ArgumentParser) -> None:
    render.add_argument("material", metavar="MATERIAL.mat", help="the material to render (its texture images beside it)")
    render.add_argument("--capture", required=True, metavar="DIR_OR_TOML",
                        help="a capture directory or its capture.toml: the sample, camera and lights")
    render.add_argument("--out", required=True, metavar="IMAGE.exr|IMAGE.png|DIR/",
                        help="the image to write (linear EXR, or sRGB PNG); with DIR/ one image per [[photo]], "
                             "named and typed like the photo's file, so DIR/ may be the capture itself")
    render.add_argument("--spp", type=_positive_int, default=64, metavar="N", help="samples per pixel (default: 64)")
    render.add_argument("--seed", type=_seed, default=0, metavar="N", help=f"sampler seed, 0 to {MAX_SEED} (default: 0)")
    render.add_argument("--renderer", choices=("path", "deferred"), default="path",
                        help="path: the path tracer (default); deferred: deferred shading, as the fit draws "
                             "(Common materials; sqrt(spp) x sqrt(spp) rays per pixel)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="omats-fit",
        description="Fit OMATS2 materials to photos of a known sample, render and check OFML materials.",
        epilog="'omats-fit PHOTOS_DIR --out OUT.mat' is short for 'omats-fit fit PHOTOS_DIR --out OUT.mat'. "
               "Exit codes: 0 success, 1 invalid input, 2 usage error, 3 fitted but the photos are not explained, "
               "130 interrupted.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    fit = sub.add_parser("fit", help="fit an OMATS2 material to the photos of a capture directory")
    _add_fit_arguments(fit)
    fit.set_defaults(run=_cmd_fit, parser=fit)

    render = sub.add_parser("render", help="render a material as a capture's camera sees it")
    _add_render_arguments(render)
    render.set_defaults(run=_cmd_render, parser=render)

    convert = sub.add_parser("convert", help="convert OMATS1 materials to OMATS2 by rendering and refitting")
    convert.add_argument("materials", nargs="+", metavar="OLD.mat|DIR", help=".mat files, or directories of them")
    convert.add_argument("--out-dir", required=True, metavar="NEW/", help="where the converted files go (same names)")
    convert.add_argument("--report", metavar="REPORT.json", help="also write a JSON report with the evidence")
    convert.add_argument("--time-limit", type=_seconds, metavar="S", help="seconds of local solving per material (after its renders and grid search), keeping the best so far")
    convert.add_argument("--workers", type=_positive_int, metavar="N", help="parallel worker processes (default: the number of cores)")
    convert.add_argument("--cluster", metavar="ray://HOST:PORT", help="one Ray task per material on this cluster (default: $RAY_ADDRESS if set)")
    convert.add_argument("--quiet", action="store_true", help="no progress and no summary")
    convert.set_defaults(run=_cmd_convert, parser=convert)

    check = sub.add_parser("check", help="validate .mat files; exit 1 if any is invalid")
    check.add_argument("files", nargs="+", metavar="FILE.mat", help="the files to check")
    check.set_defaults(run=_cmd_check, parser=check)
    return parser


def _with_command(argv: list[str]) -> list[str]:
    """``argv`` with ``fit`` in front when its first positional argument is
    not a command: the main job needs none, and its options may come first
    (``omats-fit --quiet photos --out x.mat``)."""
    probe = argparse.ArgumentParser(add_help=False)
    _add_fit_arguments(probe)
    takes_value = {s for a in probe._actions if a.nargs != 0 for s in a.option_strings}
    i = 0
    while i < len(argv):
        token = argv[i]
        if token == "--" or not token.startswith("-"):
            return argv if token in COMMANDS else ["fit", *argv]
        i += 2 if token in takes_value else 1
    return argv


# ---------------------------------------------------------------- main


def _run(args: argparse.Namespace) -> int:
    try:
        return args.run(args)
    except UsageError as exc:
        args.parser.print_usage(sys.stderr)
        print(f"{args.parser.prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except InputError as exc:
        for diagnostic in exc.diagnostics:
            print(diagnostic, file=sys.stderr)
        return EXIT_INPUT
    except OutputError as exc:
        print(exc, file=sys.stderr)
        return EXIT_INPUT
    except StageError as exc:
        print(f"omats-fit: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except OSError as exc:  # an input that cannot be read
        print(f"{exc.filename}: error: {exc.strerror}", file=sys.stderr)
        return EXIT_INPUT
    except RuntimeError as exc:
        if _mentions_interrupt(exc):
            raise KeyboardInterrupt from exc
        print(f"omats-fit: error: {type(exc).__name__}: {_last_line(exc)}", file=sys.stderr)
        return EXIT_INPUT


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default: the program's arguments) and
    return its exit code. Run as a program (``argv`` None), it applies the
    program's process settings (:func:`omats_fit._config.configure`: glibc
    keeps the memory it frees; JAX's settings wait for the first solve, so
    that ``--help``, ``check`` and ``render`` never import JAX) and ends
    without the interpreter's shut-down (:func:`_end_program`)."""
    if argv is None:
        configure(defer_jax=True, keep_freed_memory=True)
    status = _main(sys.argv[1:] if argv is None else list(argv))
    if argv is None:
        _end_program(status)
    return status


def _end_program(status: int) -> None:
    """End the process with ``status``, skipping the interpreter's teardown of
    its modules: XLA's and Dr.Jit's took 0.25-0.45 s of a 3.5 s lacquer fit.
    What shut-down does that matters still happens: threads that are not
    daemons finish, ``atexit`` handlers run (Ray's, for one), and the standard
    streams are flushed; every file was closed by then. An interrupted run
    ends at once: a library stopped half-way through a call (Dr.Jit, XLA) can
    crash in its teardown, and in a thread's."""
    if status != EXIT_INTERRUPTED:
        for thread in threading.enumerate():
            if thread is not threading.main_thread() and not thread.daemon:
                thread.join()
        atexit._run_exitfuncs()  # what sys.exit would run; private, but in every CPython
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


def _main(argv: list[str]) -> int:
    try:
        with _INTERRUPTS:
            status = _run(build_parser().parse_args(_with_command(argv)))
            _INTERRUPTS.check()
        return status
    except Exception as exc:
        if not _mentions_interrupt(exc):
            raise
    except KeyboardInterrupt:
        pass
    print("omats-fit: interrupted", file=sys.stderr)
    return EXIT_INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
