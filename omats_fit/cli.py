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

COMMANDS = ("fit", "render", "convert", "check", "export")
EXIT_INPUT, EXIT_USAGE, EXIT_POOR_FIT, EXIT_INTERRUPTED = 1, 2, 3, 130
#: Ended by SIGTERM: 128 + 15, as a shell reports a process killed by it.
EXIT_TERMINATED = 143
#: Largest image rendered (pixels): 4096 x 4096. More costs tens of GB.
MAX_RENDER_PIXELS = 4096 * 4096
#: Largest fitting resolution (longest side, pixels).
MAX_RESOLUTION = 4096
#: Smallest: the fit needs 8 px on a photo's shorter side (``_targets.MIN_FIT_SIDE``).
MIN_RESOLUTION = 8
#: A --time-limit above this (seconds, about 4 months) or inf means no limit:
#: more overflows the clocks that threads wait on (1e10 raised OverflowError).
NO_TIME_LIMIT_ABOVE = 1e7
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
    return _integer(text, MIN_RESOLUTION, MAX_RESOLUTION, f"a number of pixels from {MIN_RESOLUTION} to {MAX_RESOLUTION}")


def _seed(text: str) -> int:
    return _integer(text, 0, MAX_SEED, f"an integer from 0 to {MAX_SEED} (2^32 - 1)")


def _seconds(text: str) -> float | None:
    """A time limit in seconds; None (no limit) for inf or more than
    :data:`NO_TIME_LIMIT_ABOVE`."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value >= 0:  # nan too
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 0 (or inf for no limit), got {_clip(text)!r}")
    return None if value > NO_TIME_LIMIT_ABOVE else value


def _clip(text: str) -> str:
    from ._diagnostics import clip

    return clip(text)


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line, ``omats-fit: error: ...`` and where to look,
    not argparse's usage block first."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _map_names(text: str) -> tuple[str, ...]:
    from ._maps import MAP_NAMES  # numpy only: --help stays quick

    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    unknown = [n for n in names if n not in MAP_NAMES]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"{', '.join(unknown) or repr(text)}: maps that can be fitted: {', '.join(MAP_NAMES)}")
    if "roughness" in names and "base_color" not in names:
        raise argparse.ArgumentTypeError("a roughness map is fitted with the base colour map held: --maps base_color,roughness")
    return names


def _map_size(text: str) -> int:
    return _integer(text, 8, 2048, "a map size")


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
        self.signum = signal.SIGINT
        self.installed = False
        self.terminate = False
        self.holding = False

    def __enter__(self) -> _Interrupts:
        self.hit, self.signum = False, signal.SIGINT
        main = threading.current_thread() is threading.main_thread()
        self.installed = main and signal.getsignal(signal.SIGINT) is signal.default_int_handler
        # SIGTERM (kill, a batch system) ends the run as Ctrl-C does, so that
        # its staged files are removed too: by default it killed the process
        # and left the .NAME.XXXX.partial/ folders behind.
        self.terminate = main and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
        if self.installed:
            signal.signal(signal.SIGINT, self._handler)
            self.unraisable, sys.unraisablehook = sys.unraisablehook, self._unraisable
        if self.terminate:
            signal.signal(signal.SIGTERM, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self.installed:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            sys.unraisablehook = self.unraisable
        if self.terminate:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)

    def _handler(self, signum, frame):
        self.hit, self.signum = True, signum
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
    if args.gltf:
        _plan_gltf(plan, args.gltf)
    if getattr(args, "maps", None):
        from ._maps import map_files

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


# ---------------------------------------------------------------- check


def _check_stdin(args: argparse.Namespace):
    """``check -``: the material on standard input (texture images are
    looked for in the current folder and under --library), at most as much as a file."""
    from ._matfile import MAX_MAT_BYTES, parse_material_bytes

    data = sys.stdin.buffer.read(MAX_MAT_BYTES + 1)
    if len(data) > MAX_MAT_BYTES:
        return None
    return parse_material_bytes(data, Path("<stdin>"), library=args.library, strict_images=args.strict)


def _cmd_check(args: argparse.Namespace) -> int:
    from ._matfile import MAX_MAT_BYTES, load_material

    status = 0
    for path in args.files:
        result = load_material(path, library=args.library, strict_images=args.strict) if path != "-" else _check_stdin(args)
        if result is None:
            print(f"<stdin>: error: more than {MAX_MAT_BYTES} bytes; a .mat file is at most that", file=sys.stderr)
            status = 1
            continue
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
            scene = mi.load_dict(scene_dict(capture.sample, camera, lights, {"bsdf": {"type": "diffuse"}}))
    _check_mesh(capture, scene)


def _check_mesh(capture, scene) -> None:
    """Refuse a closed mesh whose triangles face inward: it rendered black
    (exit 0), and a fit said the sample covers no pixel."""
    from forward.scene import inward_facing

    if capture.sample.shape != "mesh":
        return
    if any(inward_facing(shape) for shape in scene.shapes() if shape.is_mesh()):
        message = ("[sample]: the mesh's triangles face inward (its signed volume is negative), so its normals point "
                   "away from the cameras: reverse the triangles' vertex order (or flip the normals in the modeller)")
        raise InputError(Diagnostic("error", message, str(capture.sample.file)))


def _fit(args: argparse.Namespace, capture):
    """Returns ``(type, result, targets, material to write)``: :func:`omats_fit.fit`."""
    from ._api import fit

    with _Progress(args.quiet) as progress:
        fitted = fit(capture, _fit_options(args), type=args.type, resolution=args.resolution, progress=progress)
    return fitted.kind, fitted.result, fitted.targets, fitted.material


def _fit_maps(args: argparse.Namespace, capture, kind: str, result, targets, out: Path, report: Path | None):
    """``(material, result, files, report entries)`` of ``--maps``: the
    uniform fit refitted with the maps held, and the maps' files."""
    from ._maps import MapOptions, fit_maps, write_png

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
    from ._fit import FitOptions

    return FitOptions(solver=args.solver, fit=args.fit, time_limit=args.time_limit, spp=args.spp, renderer=args.renderer)


def _write_fit(out: Path, report: Path | None, material, result, targets, helper=None, gltf=None, files=(),
               **extra) -> list[Path]:
    """The .mat file, the report (and with ``gltf``, the glTF export), moved
    into place together; ``helper`` (a ``_report.PictureHelper``) draws the
    report's pictures; ``files``, ``(path, write(path))`` pairs, are written
    with them (the maps)."""
    from ._matfile import write_material
    from ._report import write_report

    with Staging() as staging:
        written = [staging.write(out, lambda path: write_material(path, material))]
        if gltf:  # the material as the .mat file holds it (values rounded as written)
            from ._matfile import format_material, parse_material
            from .export import gltf_files

            as_written = parse_material(format_material(material)).material
            for path, data in gltf_files(as_written, gltf).items():
                staging.write(path, lambda staged, data=data: staged.write_bytes(data))
        written += [staging.write(path, write) for path, write in files]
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
        if verdict.get("status") == "underdetermined":
            lines += [f"  {name} is not fixed by these photos: {fix}" for name, fix in verdict.get("undetermined", {}).items()]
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


def _photo_notes(capture) -> dict:
    """The report's ``notes`` on how photos were read (an alpha channel used as a mask)."""
    from ._photos import alpha_note

    notes = [n for n in (alpha_note(p.file) for p in capture.photos) if n]
    return {"notes": notes} if notes else {}


def _fit_and_write(args: argparse.Namespace, helper) -> int:
    from ._capture import load_capture

    capture = load_capture(args.photos)
    if args.maps:
        from ._maps import check_sample

        check_sample(capture)
    out, report = _fit_outputs(args, capture, _capture_file(args.photos))
    _load_engine(solver=True)
    if args.type != "illuminant":  # a Common fit's solver step compiles while the photos are read
        from ._fit import start_compiling_for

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


# ---------------------------------------------------------------- render


def _photo_size(photo) -> tuple[int, int] | None:
    if photo.camera.width and photo.camera.height:
        return photo.camera.width, photo.camera.height
    if photo.file.is_file():
        from ._photos import read_photo

        h, w = read_photo(photo.file).weight.shape
        return w, h
    return None


def _shot_size(photo, camera, toml: Path, index: int = 0) -> tuple[int, int]:
    """A render's size: the camera's, else its photo's; refuses one too large,
    at the line of its ``[[photo]]`` (``index``, from 1) or of ``[camera]``."""
    size = _photo_size(photo) if photo is not None else (camera.width, camera.height)
    line = _table_line(toml, f"[[photo]] #{index}" if photo is not None else "[camera]")
    if not size or not all(size):
        raise InputError(Diagnostic("error", "the camera needs width and height (no photo file to take them from)", str(toml), line))
    w, h = size
    if w * h > MAX_RENDER_PIXELS:
        what = f"the render of {photo.file.name}" if photo is not None else "the render"
        message = f"{what} would be {w} x {h} = {w * h} pixels; at most {MAX_RENDER_PIXELS} (4096 x 4096) can be rendered"
        raise InputError(Diagnostic("error", message, str(toml), line))
    return w, h


def _table_line(toml: Path, where: str) -> int:
    """The line of the table ``where`` names in ``toml`` (1 if not found)."""
    from ._capture import _Checker

    try:
        return _Checker(toml, toml.read_text(encoding="utf-8-sig")).locate_table(where) or 1
    except (OSError, ValueError):
        return 1


def _render_name(photo, capture) -> Path:
    """A photo's render in ``--out DIR/``: its path in the capture directory
    (its own name and suffix, so the capture can be refitted as it stands)."""
    if photo is None:
        return Path("render.exr")
    try:
        return photo.file.resolve().relative_to(capture.path.resolve())
    except ValueError:  # a photo outside the capture directory
        return Path(photo.file.name)


def _texture_files(material, mat_file: Path, library=()) -> list[Path]:
    from ._matfile import find_texture

    found = (find_texture(mat_file.parent, name, m.file_types, library) for m in material.maps().values() for name in m.file_names)
    return [f for f in found if f is not None]


def _render_outputs(args: argparse.Namespace, capture, material, shots) -> list[Path]:
    """One checked output path per shot. Photos may be overwritten (that is how
    a synthetic capture is made); the material, its textures and the rest of
    the capture may not."""
    plan = OutputPlan(_capture_inputs(capture, _capture_file(args.capture), photos=False))
    plan.add_input(Path(args.material), "the material")
    for texture in _texture_files(material, Path(args.material), args.library):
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


def _cmd_render(args: argparse.Namespace) -> int:
    """``omats-fit render``: :func:`omats_fit.iter_renders`, each image staged."""
    from ._api import RendererError, iter_renders
    from ._capture import load_capture
    from ._matfile import read_material

    material = read_material(args.material, library=args.library)
    capture = load_capture(args.capture, photos_must_exist=False)
    shots = [(p.file.name, p.camera, p.lights, p) for p in capture.photos] or [("render", capture.camera, capture.lights, None)]
    outputs = _render_outputs(args, capture, material, shots)
    toml = _capture_file(args.capture)
    _load_engine(solver=False)
    _load_scenes(capture)  # a broken or inward-facing mesh is named before rendering
    sizes = [_shot_size(photo, camera, toml, i) for i, (_, camera, _, photo) in enumerate(shots, start=1)]  # every photo read before any is replaced
    renders = iter_renders(args.material, capture, renderer=args.renderer, spp=args.spp, seed=args.seed,
                           library=args.library, sizes=sizes)
    with Staging() as staging:
        for (_, _, lights, photo), target in zip(shots, outputs):
            _INTERRUPTS.check()
            with _stage("rendering failed", capture.sample, lights):
                try:
                    image = next(renders)
                except RendererError as exc:
                    raise UsageError(f"--renderer deferred: {exc}") from None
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
        if args.gltf:
            plan.output((out_dir / f.name).with_suffix(".gltf"), f"the glTF export of {f}")
            plan.output((out_dir / f.name).with_suffix(".bin"), f"the glTF buffer of {f}")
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
    from .export import export_gltf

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


#: The name the tests patch to see that nothing converts before the outputs are checked.
_convert_one = _convert_batch


def _cmd_convert(args: argparse.Namespace) -> int:
    files = _mat_inputs(args.materials)
    out_dir, report = _convert_outputs(args, files)  # checked before anything converts
    return _convert_one(args, out_dir, report)


# ---------------------------------------------------------------- export


def _export_files(mat_file: Path, gltf: str | None, mtlx: str | None, library=()) -> dict[Path, bytes]:
    """The files of a glTF and/or MaterialX export (omats_fit.export), none written."""
    from .export import gltf_files, mtlx_files

    files: dict[Path, bytes] = {}
    if gltf:
        files.update(gltf_files(mat_file, gltf, library=library))
    if mtlx:
        files.update(mtlx_files(mat_file, mtlx, library=library))
    return files


def _check_export_outputs(plan: OutputPlan, files: dict[Path, bytes], given: dict[Path, str]) -> None:
    for path in files:
        plan.output(path, given.get(Path(path), f"the exported file {Path(path).name}"))


def _export_suffix(option: str, text: str | None, suffixes: tuple[str, ...]) -> None:
    if text is not None and Path(text).suffix.lower() not in suffixes:
        raise UsageError(f"{option} {text}: the file must end in {' or '.join(suffixes)}")


def _plan_gltf(plan: OutputPlan, text: str) -> None:
    """Check ``--gltf`` and the buffer a ``.gltf`` has beside it (a fitted material has no images)."""
    from .export import GLTF_SUFFIXES

    _export_suffix("--gltf", text, GLTF_SUFFIXES)
    path = plan.file(text, "--gltf")
    if path.suffix.lower() == ".gltf":
        plan.output(path.with_suffix(".bin"), f"the buffer of --gltf {text} ({path.with_suffix('.bin').name})")


def _cmd_export(args: argparse.Namespace) -> int:
    from ._matfile import read_material
    from .export import GLTF_SUFFIXES, MTLX_SUFFIXES, write_files

    if not (args.gltf or args.mtlx):
        raise UsageError("give --gltf OUT.gltf|OUT.glb, --mtlx OUT.mtlx, or both")
    _export_suffix("--gltf", args.gltf, GLTF_SUFFIXES)
    _export_suffix("--mtlx", args.mtlx, MTLX_SUFFIXES)
    mat_file = Path(args.material)
    plan = OutputPlan([(mat_file, "the material")])
    given = {plan.file(text, option): f"{option} {text}" for option, text in (("--gltf", args.gltf), ("--mtlx", args.mtlx)) if text}
    material = read_material(mat_file, textures=False)  # images: beside it or in --library
    files = _export_files(mat_file, args.gltf, args.mtlx, args.library)
    plan = OutputPlan([(mat_file, "the material"), *((p, f"the image {p.name}") for p in _texture_files(material, mat_file))])
    _check_export_outputs(plan, files, given)
    for path in write_files(files):
        print(f"wrote {path}", file=sys.stderr)
    return 0


# ---------------------------------------------------------------- parser


def _add_fit_arguments(fit: argparse.ArgumentParser) -> None:
    fit.add_argument("photos", metavar="PHOTOS_DIR", help="a directory with capture.toml and its photos")
    fit.add_argument("--out", required=True, metavar="OUT.mat", help="the .mat file to write")
    fit.add_argument("--report", metavar="REPORT.json",
                     help="also write a JSON report, REPORT_loss.png (loss against time) and REPORT_<photo>.png (photo | fit | residual)")
    fit.add_argument("--type", choices=("common", "illuminant"), help="the material type (default: from the photos)")
    fit.add_argument("--fit", type=_fit_names, metavar="NAMES", help="comma-separated parameters to fit (default: decide)")
    fit.add_argument("--solver", choices=(*SOLVER_NAMES, "adam"), default="lm", help="least-squares solver, or the adam baseline (default: lm)")
    fit.add_argument("--time-limit", type=_seconds, metavar="S", help="stop fitting after S seconds (the final check may add about 1 s; start-up, about 3 s, comes before), keeping the best so far; inf: no limit")
    fit.add_argument("--resolution", type=_resolution, default=DEFAULT_RESOLUTION, metavar="PX",
                     help=f"longest image side fitted, {MIN_RESOLUTION} to {MAX_RESOLUTION} (default: {DEFAULT_RESOLUTION})")
    fit.add_argument("--renderer", choices=("auto", "deferred", "path"), default="auto",
                     help="auto (default): deferred shading, or the path tracer where [sample] says interreflection = true")
    fit.add_argument("--spp", type=_positive_int, default=16, metavar="N", help="the path tracer's samples per pixel while fitting (default: 16)")
    fit.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    fit.add_argument("--gltf", metavar="OUT.gltf|OUT.glb", help="also write the fitted material on a sphere as glTF 2.0")
    fit.add_argument("--maps", type=_map_names, metavar="NAMES", help="also fit these maps of a flat swatch (base_color, or base_color,roughness), written beside --out")
    fit.add_argument("--map-size", type=_map_size, metavar="PX", help="texels per map side (default: what the photos resolve, at most 2048)")
    fit.add_argument("--tileable", action="store_true", help="make the maps repeat without seams (--maps)")


def _add_render_arguments(render: argparse.ArgumentParser) -> None:
    render.add_argument("material", metavar="MATERIAL.mat", help="the material to render (its texture images beside it)")
    render.add_argument("--capture", required=True, metavar="DIR_OR_TOML",
                        help="a capture directory or its capture.toml: the sample, camera and lights")
    render.add_argument("--out", required=True, metavar="IMAGE.exr|IMAGE.png|DIR/",
                        help="the image to write (linear EXR, or sRGB PNG); with DIR/ one image per [[photo]], "
                             "named and typed like the photo's file, so DIR/ may be the capture itself")
    render.add_argument("--spp", type=_positive_int, default=64, metavar="N", help="samples per pixel (default: 64)")
    render.add_argument("--seed", type=_seed, default=0, metavar="N", help=f"sampler seed, 0 to {MAX_SEED} (default: 0)")
    _add_library_argument(render)
    render.add_argument("--renderer", choices=("path", "deferred"), default="path",
                        help="path: the path tracer (default); deferred: deferred shading, as the fit draws "
                             "(Common materials; sqrt(spp) x sqrt(spp) rays per pixel)")


def _add_library_argument(command: argparse.ArgumentParser) -> None:
    command.add_argument(
        "--library", action="append", type=Path, default=[], metavar="DIR",
        help="a library root (repeatable): qualified image names ::a::b::NAME are DIR/a/b/NAME.TYPE (docs/images.md)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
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
    convert.add_argument("--gltf", action="store_true", help="also write each converted material as NEW/NAME.gltf (+ .bin, images) beside its .mat")
    _add_library_argument(convert)
    convert.set_defaults(run=_cmd_convert, parser=convert)

    check = sub.add_parser("check", help="validate .mat files; exit 1 if any is invalid")
    check.add_argument("files", nargs="+", metavar="FILE.mat", help="the files to check ('-': standard input; './-' for a file named -)")
    check.add_argument("--strict", action="store_true", help="an image that is not found is an error, not a warning")
    _add_library_argument(check)
    check.set_defaults(run=_cmd_check, parser=check)

    export = sub.add_parser("export", help="write a material as glTF 2.0 (on a sphere) and/or MaterialX")
    export.add_argument("material", metavar="MATERIAL.mat", help="the material (its images beside it, or in --library)")
    export.add_argument("--gltf", metavar="OUT.gltf|OUT.glb", help="glTF 2.0: OUT.gltf with OUT.bin and images beside it, or one OUT.glb")
    export.add_argument("--mtlx", metavar="OUT.mtlx", help="a MaterialX document (gltf_pbr), its images copied beside it")
    _add_library_argument(export)
    export.set_defaults(run=_cmd_export, parser=export)
    return parser


def _with_command(argv: list[str]) -> list[str]:
    """``argv`` with ``fit`` in front when its first positional argument is
    not a command: the main job needs none, and its options may come first
    (``omats-fit --quiet photos --out x.mat``)."""
    probe = _Parser(add_help=False)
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
        print(f"{args.parser.prog}: error: {exc} (see '{args.parser.prog} --help')", file=sys.stderr)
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
    # Past this point the files are in place and the status is decided: a
    # Ctrl-C or SIGTERM now ends the process at once with that status. With
    # Python's default handler, a KeyboardInterrupt inside an atexit handler
    # was printed as ignored (exit 0), and one in a thread's join was a traceback.
    def end_now(signum, frame):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)

    for signum in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(signum) in (signal.default_int_handler, signal.SIG_DFL):
            signal.signal(signum, end_now)
    if status not in (EXIT_INTERRUPTED, EXIT_TERMINATED):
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
    if _INTERRUPTS.hit and _INTERRUPTS.signum == signal.SIGTERM:
        print("omats-fit: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    print("omats-fit: interrupted", file=sys.stderr)
    return EXIT_INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
