"""Reading OFML material definitions (spec section 4); :mod:`.writer` writes them.

Two forms carry the same parameters: a material definition file (``.mat``, one
parameter per line) and an inline declaration (parameters separated by ``;``),
either pure (``$dif 1 0 0;shi 20``) or a material modifier (a fully qualified
base material name, then parameters that override the base's). Each statement
is parsed by :mod:`.statements`, which says what it decides where the spec is
silent; of the file as a whole, this module decides:

* Files may be UTF-8 (with or without BOM) or, failing that, Latin-1, with LF,
  CRLF or CR line ends. A file is text: UTF-16/UTF-32, NUL bytes and known
  binary formats (images, archives) are errors.
* :func:`load_material` also checks each texture map's image names
  (:mod:`.images`): an unsafe name is an error, an image not found beside
  the file or under the library roots a warning.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ..common.diagnostics import Diagnostic, InputError
from ..common.io import read_regular_file
from .images import find_image, image_problem, missing_image_message
from .material import MAP_ROLES, Material
from .statements import CONTROL, ParseResult, StatementParser

_LINE_END = re.compile(r"\r\n|\r|\n")

#: The largest .mat file read (bytes): the biggest real ones are a few kB; a
#: file of more is a mistake (or /dev/zero behind a link).
MAX_MAT_BYTES = 16 * 1024 * 1024

def decode_material_bytes(data: bytes) -> str:
    """Decode a material file: UTF-8 (a BOM is dropped), else Latin-1."""
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


# Files that are often renamed or saved as .mat by mistake, by their first bytes.
_SIGNATURES = (
    (b"\x89PNG\r\n\x1a\n", "a PNG image"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"GIF8", "a GIF image"),
    (b"v/1\x01", "an OpenEXR image"),
    (b"%PDF-", "a PDF document"),
    (b"PK\x03\x04", "a ZIP archive (or an Office document)"),
    (b"\x1f\x8b", "a gzip archive"),
)


def _not_text(data: bytes) -> str | None:
    """Why ``data`` cannot be a material file's text (UTF-16, a known binary
    format), or None. Other binary data is caught line by line."""
    for encoding, boms in (("UTF-32", (b"\xff\xfe\x00\x00", b"\x00\x00\xfe\xff")), ("UTF-16", (b"\xff\xfe", b"\xfe\xff"))):
        if data.startswith(boms):
            return f"the file is {encoding} text; a .mat file must be UTF-8: save it as UTF-8"
    # UTF-16 without a BOM: mostly-ASCII text has a NUL in every other byte.
    sample = data[:4096]
    pairs = len(sample) // 2
    if pairs:
        even, odd = sample[0 : 2 * pairs : 2].count(0), sample[1 : 2 * pairs : 2].count(0)
        if max(even, odd) > pairs / 2 and min(even, odd) < pairs / 10:
            return "the file looks like UTF-16 text (a NUL in every other byte); a .mat file must be UTF-8: save it as UTF-8"
    for signature, what in _SIGNATURES:
        if data.startswith(signature):
            return f"this is {what}, not a material definition (a .mat file is text, one 'key values' line per parameter)"
    return None


def _parse_lines(text: str, source: str) -> StatementParser:
    parser = StatementParser(source)
    parser.has_control = CONTROL.search(text) is not None
    for number, line in enumerate(_LINE_END.split(text), start=1):
        parser.statement(line, number, 1)
    return parser


def parse_material(text: str, *, source: str = "<string>") -> ParseResult:
    """Parse a material definition file's text (one parameter per line).

    Never raises on bad content: every problem is a diagnostic in the result.
    """
    return _parse_lines(text, source).result()


def find_texture(directory: Path, name: str, file_types, roots=()) -> Path | None:
    """The image of texture ``name`` for a material file in ``directory``:
    ``NAME.TYPE`` beside it for an unqualified OFML name, under the library
    ``roots`` (``ROOT/a/b/NAME.TYPE`` for ``::a::b::NAME``, then beside it)
    for a qualified one; as written or in lower case, for each file type in
    order; None if there is none or the name is unsafe (:mod:`.images`)."""
    return find_image(name, file_types, Path(directory), roots)


def missing_texture_message(name: str, file_types, roots=()) -> str:
    """The message for a texture :func:`find_texture` does not find."""
    return missing_image_message(name, file_types, roots)


#: Finds the base material of a modifier by its fully qualified name.
Resolver = Callable[[str], Material]


def parse_inline(text: str, *, resolve: Resolver | None = None, source: str = "<inline>") -> ParseResult:
    """Parse an inline declaration: ``$`` and ``;``-separated parameters, or a
    material modifier ``::pkg::name;param ...;param ...`` whose base material
    ``resolve(name)`` returns (see :class:`MaterialLibrary`)."""
    # A declaration is one line: line ends inside it count as blanks (columns kept).
    text = re.sub(r"[\r\n]", " ", text)
    segments, start = [], 0
    for m in re.finditer(r";|\Z", text):
        segments.append((text[start : m.start()], start + 1))
        start = m.end()
    first, col = segments[0]
    stripped = first.lstrip()
    col += len(first) - len(stripped)
    if stripped.startswith("$"):
        parser = StatementParser(source)
        segments[0] = (stripped[1:], col + 1)
    else:
        name = stripped.strip()
        if not name:
            parser = StatementParser(source)
            parser.error(1, col, "an inline declaration starts with '$' or with a base material's name")
            return parser.result()
        if resolve is None:
            parser = StatementParser(source)
            parser.error(1, col, f"material modifier of '{name}' needs a material library to find its base")
            return parser.result()
        try:
            base = resolve(name)
        except InputError as exc:
            parser = StatementParser(source)
            parser.error(1, col, f"cannot load base material '{name}': {exc.diagnostics[0].message}")
            parser.diagnostics.extend(exc.diagnostics[1:])
            return parser.result()
        parser = StatementParser(source, base)
        segments = segments[1:]
    for segment, col in segments:
        parser.statement(segment, 1, col)
    return parser.result()


def load_material(path: str | Path, *, textures: bool = True, library=(), strict_images: bool = False) -> ParseResult:
    """Read and parse a ``.mat`` file; an unreadable file is an error diagnostic.

    With ``textures`` (the default), each texture map's image names are
    checked (:mod:`.images`): a name that reaches outside the material's
    folder or the ``library`` roots is an error at its key; an image that is
    not found (the first name: the image a render loads) is a warning there,
    an error with ``strict_images``.
    Only a regular file (or a link to one) of at most :data:`MAX_MAT_BYTES`
    is read: a device or FIFO (``/dev/zero``) would read without end.
    """
    path = Path(path)
    try:
        data = read_regular_file(path, MAX_MAT_BYTES, "a .mat file")
    except InputError as exc:
        return ParseResult(Material(), tuple(exc.diagnostics))
    return parse_material_bytes(data, path, textures=textures, library=library, strict_images=strict_images)


def parse_material_bytes(data: bytes, path: Path, *, textures: bool = True, library=(), strict_images: bool = False) -> ParseResult:
    """Parse the bytes of a ``.mat`` file read from ``path`` (texture images
    are looked for beside it, and under ``library``; see
    :func:`load_material`); ``check -`` passes standard input's."""
    problem = _not_text(data)
    if problem is not None:
        return ParseResult(Material(), (Diagnostic("error", problem, str(path)),))
    parser = _parse_lines(decode_material_bytes(data), str(path))
    if textures:
        _check_images(parser, path.parent, library, strict_images)
    return parser.result()


def _check_images(parser: StatementParser, directory: Path, library, strict: bool) -> None:
    for role in sorted(MAP_ROLES, key=lambda r: parser.positions.get(r.name, (0, 0))):  # in line order
        texture_map = parser.values.get(role.name)
        if texture_map is None:
            continue
        line, col = parser.positions[role.name]
        for i, name in enumerate(texture_map.file_names):
            found = image_problem(name, texture_map.file_types, directory, library)
            if found is None or (i > 0 and found[0] == "warning"):
                continue
            severity, message = found
            (parser.error if severity == "error" or strict else parser.warning)(line, col, message)


def read_material(path: str | Path, *, textures: bool = True, library=()) -> Material:
    """Read a ``.mat`` file; raises :class:`InputError` if it has errors
    (an image name that leaves the material's folder is one; an image not
    found is only a warning, see :func:`load_material`)."""
    result = load_material(path, textures=textures, library=library)
    if not result.ok:
        raise InputError(result.errors)
    return result.material


@dataclass
class MaterialLibrary:
    """Finds base materials by the spec's naming rule: the file name is the
    last component of the fully qualified name, in lower case, plus ``.mat``,
    looked up in ``search_dirs`` in order."""

    search_dirs: list[Path] = field(default_factory=list)

    def __call__(self, name: str) -> Material:
        file_name = name.strip().split("::")[-1].lower() + ".mat"
        for directory in self.search_dirs:
            candidate = Path(directory) / file_name
            if candidate.is_file():
                return read_material(candidate)
        where = ", ".join(str(d) for d in self.search_dirs) or "no directories"
        raise InputError(Diagnostic("error", f"no file '{file_name}' in {where}", name))
