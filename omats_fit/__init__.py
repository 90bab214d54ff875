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
    "configure": "._config",
    "omats1_from_omats2": "._convert",
    "omats2_from_omats1": "._convert",
    "Diagnostic": "._diagnostics",
    "InputError": "._diagnostics",
    "PARAMETERS": "._material",
    "Mapping": "._material",
    "Material": "._material",
    "TextureMap": "._material",
    "Transform": "._material",
    "MaterialLibrary": "._matfile",
    "ParseResult": "._matfile",
    "format_inline": "._matfile",
    "format_material": "._matfile",
    "load_material": "._matfile",
    "parse_inline": "._matfile",
    "parse_material": "._matfile",
    "read_material": "._matfile",
    "write_material": "._matfile",
    "Capture": "._capture",
    "load_capture": "._capture",
    "Fitted": "._api",
    "convert": "._api",
    "fit": "._api",
    "iter_renders": "._api",
    "render_capture": "._api",
    "FitOptions": "._fit",
    "FitResult": "._fit",
    "fit_capture": "._fit",
    "fit_targets": "._fit",
    "export_gltf": ".export",
    "export_mtlx": ".export",
}
__all__ = ["__version__", *_LAZY]

if TYPE_CHECKING:  # what the names are, for type checkers and editors
    from ._api import Fitted, convert, fit, iter_renders, render_capture
    from ._capture import Capture, load_capture
    from ._config import configure
    from ._convert import omats1_from_omats2, omats2_from_omats1
    from ._diagnostics import Diagnostic, InputError
    from ._fit import FitOptions, FitResult, fit_capture, fit_targets
    from .export import export_gltf, export_mtlx
    from ._material import PARAMETERS, Mapping, Material, TextureMap, Transform
    from ._matfile import (
        MaterialLibrary,
        ParseResult,
        format_inline,
        format_material,
        load_material,
        parse_inline,
        parse_material,
        read_material,
        write_material,
    )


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
