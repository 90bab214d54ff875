"""omats-fit: fit OFML OMATS2 materials to photographs of a known sample.

The public API is re-exported here; the modules behind it are private. Every
name is imported on first use: the command line installs its Ctrl-C handling
before anything heavy loads (NumPy takes 0.1-0.2 s, JAX and Mitsuba seconds),
and the format-only uses (``check``, ``--help``) never load the fit.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

__version__ = "0.1.0"

_LAZY = {
    "configure": ".common.config",
    "omats1_from_omats2": ".mat.omats1",
    "omats2_from_omats1": ".mat.omats1",
    "Diagnostic": ".common.diagnostics",
    "InputError": ".common.diagnostics",
    "PARAMETERS": ".mat.material",
    "Mapping": ".mat.material",
    "Material": ".mat.material",
    "TextureMap": ".mat.material",
    "Transform": ".mat.material",
    "MaterialLibrary": ".mat.matfile",
    "ParseResult": ".mat.statements",
    "format_inline": ".mat.writer",
    "format_material": ".mat.writer",
    "load_material": ".mat.matfile",
    "parse_inline": ".mat.matfile",
    "parse_material": ".mat.matfile",
    "read_material": ".mat.matfile",
    "write_material": ".mat.writer",
    "Capture": ".capture.capture_file",
    "load_capture": ".capture.capture_file",
    "Fitted": ".fitting.api",
    "convert": ".conversion.api",
    "fit": ".fitting.api",
    "iter_renders": ".render.api",
    "render_capture": ".render.api",
    "FitOptions": ".fitting.common_fit",
    "FitResult": ".fitting.common_fit",
    "fit_capture": ".fitting.common_fit",
    "fit_targets": ".fitting.common_fit",
    "export_gltf": ".export",
    "export_mtlx": ".export",
}
__all__ = ["__version__", *_LAZY]

if TYPE_CHECKING:  # what the names are, for type checkers and editors
    from .conversion.api import convert
    from .fitting.api import Fitted, fit
    from .render.api import iter_renders, render_capture
    from .capture.capture_file import Capture, load_capture
    from .common.config import configure
    from .mat.omats1 import omats1_from_omats2, omats2_from_omats1
    from .common.diagnostics import Diagnostic, InputError
    from .fitting.types import FitOptions, FitResult
    from .fitting.common_fit import fit_capture, fit_targets
    from .export import export_gltf, export_mtlx
    from .mat.material import PARAMETERS, Mapping, Material, TextureMap, Transform
    from .mat.matfile import MaterialLibrary, load_material, parse_inline, parse_material, read_material
    from .mat.statements import ParseResult
    from .mat.writer import format_inline, format_material, write_material


def main() -> int:
    """The ``omats-fit`` console script (and ``python -m omats_fit``). Ctrl-C
    while the command line itself loads ends it as one during its run does:
    "interrupted", exit 130, no traceback."""
    try:
        from .cli import main as run
    except KeyboardInterrupt:
        import sys

        print("omats-fit: interrupted", file=sys.stderr)
        return 130
    return run()


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value  # found directly from now on
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
