"""Writing a material as a ``.mat`` file or an inline declaration (spec section 4): the
parameters in the spec's order, each number as short as it is exact."""

from __future__ import annotations

import math
from pathlib import Path

from ..common.io import atomic_write_text
from .material import (
    MAP_ROLES,
    PARAMETERS,
    Material,
)
from .keys import GROUP_FIELD, TRANSFORM_PREFIXES
from .matfile import parse_material


def _fmt(x: float, *, nonzero: bool = False) -> str:
    """``x`` with the fewest digits that keep it within 1e-4, or within a
    relative 1e-4 above 1 (``3000.1``, not ``3000.1234``), never with an
    exponent. With ``nonzero``, a tiny value keeps its first digits instead of
    becoming 0 (a scale of 0 is invalid)."""
    x = float(x)
    if not math.isfinite(x):
        return repr(x)  # the parser rejects it: write_material() refuses the material
    magnitude = math.floor(math.log10(abs(x))) if x else 0
    decimals = 4 - max(magnitude, 0)
    if nonzero and x and abs(x) < 5e-5:
        decimals = 4 - magnitude
    text = f"{x:.{max(decimals, 0)}f}"
    if "." in text:
        text = text.rstrip("0").rstrip(".")
    return "0" if text == "-0" else text


def _fmt_all(values, *, nonzero: bool = False) -> str:
    return " ".join(_fmt(v, nonzero=nonzero) for v in values)


def material_lines(m: Material) -> list[str]:
    """The canonical parameter lines of ``m``, in the order of spec section 4."""
    lines = []
    for p in PARAMETERS:
        value = getattr(m, p.name)
        if value is None:
            continue
        if p.kind == "type":
            text = value
        elif p.kind == "rgb":
            text = _fmt_all(value)
        elif p.kind == "sound":
            text = " ".join([str(len(value))] + [f"{f} {_fmt(c)}" for f, c in value])
        else:
            text = _fmt(value)
        lines.append(f"{p.key} {text}")
    for role in MAP_ROLES:
        tex = getattr(m, role.name)
        if tex is not None:
            lines.append(" ".join(role.key + tex.file_types + tex.file_names))
    if m.mapping is not None:
        if m.mapping.method == "prj":
            lines.append(f"prj {_fmt_all(m.mapping.vector)}")
        elif m.mapping.method == "auto":
            lines.append(f"auto {m.mapping.variant}")
        else:
            lines.append(m.mapping.method)
    for prefix, group in TRANSFORM_PREFIXES.items():
        t = getattr(m, GROUP_FIELD[group])
        if t.rotate is not None:
            lines.append(f"{prefix}rotate 0 0 {_fmt(t.rotate)}")
        if t.offset is not None:
            lines.append(f"{prefix}offset {_fmt_all(t.offset)} 0")
        if t.scale is not None:
            lines.append(f"{prefix}scale {_fmt_all(t.scale, nonzero=True)} 0")
    lines.extend(m.verbatim)
    return lines


def format_material(m: Material) -> str:
    """The canonical material definition file text of ``m``."""
    return "".join(line + "\n" for line in material_lines(m))


def format_inline(m: Material) -> str:
    """The pure inline declaration (``$...;...``) of ``m``."""
    lines = material_lines(m)
    if any(";" in line for line in lines):
        raise ValueError("format_inline(): a verbatim line contains ';', which an inline declaration cannot hold")
    return "$" + ";".join(lines)


def write_material(path: str | Path, m: Material) -> None:
    """Write ``m`` as a ``.mat`` file, atomically (an existing file is replaced
    only by a complete new one).

    Raises ``ValueError`` if ``m`` holds a value the format does not allow.
    """
    text = format_material(m)
    result = parse_material(text, source=str(path))
    if not result.ok:
        raise ValueError("write_material(): invalid material:\n" + "\n".join(map(str, result.errors)))
    atomic_write_text(Path(path), text)
