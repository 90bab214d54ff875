"""Where a material's images are: OFML image names (spec section 4, ``FN``).

An image is named by a possibly qualified OFML name (``oak``, or
``::ofml::demo::oak``). Footnote 13: qualification is needed exactly when the
image is *not* in the data directory of the series the material file belongs
to. So:

* an unqualified name ``NAME`` is ``NAME.TYPE`` beside the material file;
* a qualified name ``::a::b::NAME`` is ``ROOT/a/b/NAME.TYPE`` under a library
  root (``--library ROOT``, the same roots that resolve material modifiers'
  base materials), roots in order: ``ROOT/manufacturer/series/`` is the
  series' data directory; failing that, beside the material (a qualified name
  may name the material's own series, whose directory that is).

For each directory the name is tried as written and in lower case (OFML's
file names are lower case), for each of the map's file types in order.

Names are confined: an absolute path, a drive letter, a package component
that is a path, or ``..`` that climbs out of the directory the name is looked
up in (the material's folder, a series' directory) is refused (an error, not a
missing image), so a catalogue cannot make a command read arbitrary files.
A name with ``/`` that stays inside (``woods/oak``) is allowed.

A name that is safe but not found is a *warning* for ``check`` (an error with
``--strict``): the image may be in a library that is not at hand. Commands
that must draw an image (``render``) stop with the error then; ``convert``
carries the key through untouched.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

from ._diagnostics import clip

_SEPARATORS = re.compile(r"[/\\]")
_DRIVE = re.compile(r"[A-Za-z]:")


def split_name(name: str) -> tuple[tuple[str, ...], str]:
    """``(package components, last component)`` of an OFML name:
    ``::ofml::demo::oak`` -> ``(("ofml", "demo"), "oak")``; ``oak`` -> ``((), "oak")``."""
    parts = name.split("::")
    if name.startswith("::"):
        parts = parts[1:]
    return tuple(parts[:-1]), parts[-1]


def is_qualified(name: str) -> bool:
    return "::" in name


def unsafe_name_problem(name: str) -> str | None:
    """Why ``name`` may not be used as an image name (it would reach outside
    the material's folder or the library roots), or None."""
    package, last = split_name(name)
    for component in (*package, last):
        if not component:
            return f"image name '{name}' has an empty component"
        if component.startswith(("/", "\\")) or _DRIVE.match(component):
            return f"image name '{name}' is an absolute path; an OFML image name is a name or ::package::name"
    for component in package:
        if _SEPARATORS.search(component) or component in (".", ".."):
            return f"image name '{name}': a package component may not be a path ('{component}')"
    # The last component is looked up in one directory (the material's
    # folder, a series' directory under a root): it may not climb out of it.
    depth = 0
    for part in _SEPARATORS.split(last):
        depth += -1 if part == ".." else (0 if part in ("", ".") else 1)
        if depth < 0:
            where = "its series' directory" if package else "the material's folder"
            return f"image name '{name}' leaves {where} ('..'); images must lie inside it"
    return None


def search_directories(name: str, material_dir: Path, roots: Sequence[Path] = ()) -> list[Path]:
    """The directories where ``name``'s image is looked for, in order."""
    package, _ = split_name(name)
    if not package:
        return [Path(material_dir)]
    return [Path(root).joinpath(*package) for root in roots] + [Path(material_dir)]


def find_image(name: str, file_types: Sequence[str], material_dir: Path, roots: Sequence[Path] = ()) -> Path | None:
    """The image file of ``name`` (see the module docstring), or None when it
    is not found or the name is unsafe (:func:`unsafe_name_problem`)."""
    if unsafe_name_problem(name) is not None:
        return None
    _, last = split_name(name)
    for directory in search_directories(name, material_dir, roots):
        for file_type in file_types:
            for stem in dict.fromkeys((last, last.lower())):
                candidate = directory / f"{stem}.{file_type}"
                if candidate.is_file():
                    return candidate
    return None


def missing_image_message(name: str, file_types: Sequence[str], roots: Sequence[Path] = ()) -> str:
    """``texture image X not found ...``, saying where it was looked for."""
    package, last = split_name(name)
    wanted = clip(" or ".join(f"{last}.{t}" for t in file_types))
    name = clip(name)
    if not package:
        return f"texture image {wanted} not found beside the material"
    series = "/".join(package)
    where = ", ".join(str(Path(r)) for r in roots)
    libraries = f"{series}/ under the library roots ({where})" if roots else f"{series}/ under a library root (none given: --library DIR)"
    return f"texture image {name} ({wanted}) not found in {libraries} or beside the material"


def image_problem(name: str, file_types: Sequence[str], material_dir: Path, roots: Sequence[Path] = ()) -> tuple[str, str] | None:
    """``("error", message)`` for an unsafe name, ``("warning", message)`` for
    an image not found, None when it is found."""
    unsafe = unsafe_name_problem(name)
    if unsafe is not None:
        return "error", unsafe
    if find_image(name, file_types, material_dir, roots) is None:
        return "warning", missing_image_message(name, file_types, roots)
    return None
