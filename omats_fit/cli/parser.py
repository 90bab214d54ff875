"""The argument parser: every command's options, their types and bounds."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from .. import __version__
from ..common.constants import DEFAULT_RESOLUTION, SOLVER_NAMES
from .check import _cmd_check
from .convert import _cmd_convert
from .exit_codes import EXIT_USAGE
from .export import _cmd_export
from .fit import _cmd_fit
from .interrupts import _INTERRUPTS
from .render import _cmd_render

COMMANDS = ("fit", "render", "convert", "check", "export")

#: Largest fitting resolution (longest side, pixels).
MAX_RESOLUTION = 4096

#: Smallest: the fit needs 8 px on a photo's shorter side (``_targets.MIN_FIT_SIDE``).
MIN_RESOLUTION = 8

#: A --time-limit above this (seconds, about 4 months) or inf means no limit:
#: more overflows the clocks that threads wait on (1e10 raised OverflowError).
NO_TIME_LIMIT_ABOVE = 1e7

#: Mitsuba's sampler seed is an unsigned 32-bit integer.
MAX_SEED = 2**32 - 1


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
    from ..common.diagnostics import clip

    return clip(text)


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line, ``omats-fit: error: ...`` and where to look,
    not argparse's usage block first."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _map_names(text: str) -> tuple[str, ...]:
    from ..maps.fit_maps import MAP_NAMES  # numpy only: --help stays quick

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
        from ..fitting.types import FIT_NAMES

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in FIT_NAMES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown parameter {', '.join(unknown) or '(none)'}; choose from {', '.join(FIT_NAMES)}"
        )
    return names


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
    fit.add_argument("--maps", type=_map_names, metavar="NAMES", help="also fit these maps (base_color, or base_color,roughness), written beside --out; a flat swatch is mapped along its normal, any other sample along the first camera's view")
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
