"""omats-fit: fit OFML OMATS2 materials to photographs of a known sample.

The public API is re-exported here; the modules behind it are private.
"""

from ._convert import omats1_from_omats2 as omats1_from_omats2
from ._convert import omats2_from_omats1 as omats2_from_omats1
from ._diagnostics import Diagnostic as Diagnostic
from ._diagnostics import InputError as InputError
from ._material import PARAMETERS as PARAMETERS
from ._material import Mapping as Mapping
from ._material import Material as Material
from ._material import TextureMap as TextureMap
from ._material import Transform as Transform
from ._matfile import MaterialLibrary as MaterialLibrary
from ._matfile import ParseResult as ParseResult
from ._matfile import format_inline as format_inline
from ._matfile import format_material as format_material
from ._matfile import load_material as load_material
from ._matfile import parse_inline as parse_inline
from ._matfile import parse_material as parse_material
from ._matfile import read_material as read_material
from ._matfile import write_material as write_material

__version__ = "0.1.0"

#: The fitting API, imported on first use: it loads JAX and Mitsuba, which
#: the format-only uses (``check``, ``--help``) should not pay for.
_LAZY = {"load_capture": "._capture", "FitOptions": "._fit", "FitResult": "._fit", "fit_capture": "._fit", "fit_targets": "._fit"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
