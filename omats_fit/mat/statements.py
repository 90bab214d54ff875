"""Parsing the statements of a material definition (spec section 4), one
``key values`` statement at a time, into a :class:`Material` and located
diagnostics; :mod:`.matfile` splits files and inline declarations into them.

Where the spec is silent, this module decides (``docs/matfile.md`` repeats it):

* Lines whose first non-blank character is ``#`` are comments. Comments and
  lines with unknown keys are kept verbatim in :attr:`Material.verbatim` so that
  they survive a round trip; unknown keys are reported as warnings.
* Keys and symbolic values are lower case in the spec; other cases are accepted
  with a warning and written in lower case.
* A key given twice is a warning; the last one wins, as in a modifier. The
  mapping keys (``prjx`` ... ``import``) share one slot: the last one wins.
* Numbers are decimal literals (``1``, ``-0.5``, ``.5``, ``2e-3``); ``nan``,
  ``inf``, hexadecimal and decimal commas are errors.
* Values physics rules out are errors: negative ``luminance``, ``shi`` or
  ``reflection``, ``refraction`` below 1 (vacuum), a zero ``scale``, a zero
  ``prj`` vector.
* Control characters other than tab are errors, and so is a statement whose
  first word is not a key (letters, digits, ``_``).
* Each kind of diagnostic is listed at most :data:`SHOWN_PER_KIND` times; one
  last diagnostic counts the rest.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from ..common.diagnostics import Diagnostic, clip
from .keys import (
    GROUP_FIELD,
    IMAGE_PREFIXES,
    MAP_BY_KEY,
    MAPPING_KEYS,
    PARAMETER_BY_KEY,
    TRANSFORM_KEYS,
)
from .material import (
    AUTO_VARIANTS,
    FILE_TYPES,
    MAP_ROLES,
    MATERIAL_TYPES,
    PARAMETERS,
    Mapping,
    Material,
    TextureMap,
    Transform,
)

# No two parts of the number pattern can match the same digits, so a long run
# of digits that fails at its end is given up in linear time: the earlier
# "\d+\.?\d*" split N digits between two runs in N ways, each tried to the end
# (quadratic: 4 s for 10,000 digits).
_NUMBER = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?\Z")
# Integers of up to 18 digits (int() refuses more than 4300 digits anyway).
_INTEGER = re.compile(r"[+-]?\d{1,18}\Z")
_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
#: C0 controls but tab (line ends never reach a statement), DEL and C1 controls.
CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x9f]")
# What varies between diagnostics of one kind: quoted text, numbers, code points.
_VARYING = re.compile(r"'[^']*'|U\+[0-9A-F]+|\d+(?:\.\d+)?")

#: Diagnostics of one kind (one message template) listed before the rest are counted only.
SHOWN_PER_KIND = 5

@dataclass(frozen=True)
class ParseResult:
    """A parsed material with every problem found on the way.

    ``material`` holds all parameters that were valid, even when others were
    not; a caller that needs a valid material checks :attr:`ok`.
    """

    material: Material
    diagnostics: tuple[Diagnostic, ...]

    @property
    def errors(self) -> list[Diagnostic]:
        return [d for d in self.diagnostics if d.severity == "error"]

    @property
    def warnings(self) -> list[Diagnostic]:
        return [d for d in self.diagnostics if d.severity == "warning"]

    @property
    def ok(self) -> bool:
        return not self.errors


@dataclass(slots=True)  # slots: one per word of a possibly huge file
class _Token:
    text: str
    col: int

    @property
    def shown(self) -> str:
        """The text as a message quotes it: a long one is cut short."""
        return clip(self.text)


class StatementParser:
    """Collects parameters statement by statement into one material."""

    def __init__(self, source: str, base: Material | None = None):
        self.source = source
        self.diagnostics: list[Diagnostic] = []
        self.values: dict[str, object] = {}
        self.transforms: dict[str, dict[str, object]] = {g: {} for g in GROUP_FIELD}
        self.verbatim: list[str] = []
        self.first_seen: dict[str, int] = {}
        self.positions: dict[str, tuple[int, int]] = {}  # slot -> (line, col) of the key that set it
        self.kinds: dict[str, tuple[str, str]] = {}  # message -> (severity, template)
        self.kind_counts: dict[tuple[str, str], int] = {}
        self.suppressed = {"error": 0, "warning": 0}
        self.first_suppressed: tuple[int, int] | None = None
        self.has_control = True  # False skips the search line by line (the caller searched all the text)
        if base is not None:
            self._start_from(base)

    def _start_from(self, base: Material) -> None:
        for name in [p.name for p in PARAMETERS] + [r.name for r in MAP_ROLES] + ["mapping"]:
            if getattr(base, name) is not None:
                self.values[name] = getattr(base, name)
        for group, field_name in GROUP_FIELD.items():
            t: Transform = getattr(base, field_name)
            for component in ("rotate", "offset", "scale"):
                if getattr(t, component) is not None:
                    self.transforms[group][component] = getattr(t, component)
        self.verbatim = list(base.verbatim)

    # -- diagnostics -------------------------------------------------------

    def _report(self, severity, line, col, message):
        # A hostile or generated file can repeat one mistake millions of times:
        # list a few of each kind and count the rest (see result()).
        kind = self.kinds.get(message)
        if kind is None:
            kind = self.kinds[message] = (severity, _VARYING.sub("_", message))
        count = self.kind_counts[kind] = self.kind_counts.get(kind, 0) + 1
        if count <= SHOWN_PER_KIND:
            self.diagnostics.append(Diagnostic(severity, message, self.source, line, col))
            return
        self.suppressed[severity] += 1
        if self.first_suppressed is None:
            self.first_suppressed = (line, col)

    def error(self, line: int, col: int, message: str) -> None:
        self._report("error", line, col, message)

    def warning(self, line: int, col: int, message: str) -> None:
        self._report("warning", line, col, message)

    # -- statements --------------------------------------------------------

    def statement(self, text: str, line: int, col0: int) -> None:
        """Parse one parameter; ``col0`` is the column of ``text[0]``."""
        control = self.has_control and CONTROL.search(text)
        if control:
            self._control_character(control.group(), line, col0 + control.start())
            return
        stripped = text.strip()
        if not stripped:
            return
        if stripped.startswith("#"):
            self.verbatim.append(stripped)
            return
        # str.split() and find(): several times faster than a regex per word on a huge file.
        tokens, pos = [], 0
        for word in stripped.split():
            pos = text.find(word, pos)
            tokens.append(_Token(word, col0 + pos))
            pos += len(word)
        head = tokens[0]
        if not _KEY.match(head.text):
            shown = head.text if len(head.text) <= 20 else head.text[:20] + "..."
            self.error(
                line, head.col,
                f"expected a key (letters, digits and '_') followed by its values, got '{shown}'; "
                "comments start with '#'",
            )
            return
        key = head.text.lower()
        if key != head.text:
            self.warning(line, head.col, f"key '{head.shown}' should be written in lower case: '{key}'")
        args = tokens[1:]
        if key == "ref":
            self.warning(line, head.col, "key 'ref' is deprecated since OMATS 2.2; use 'refraction'")
            key = "refraction"

        if key in IMAGE_PREFIXES and args and args[0].text.lower() == "image":
            self._map(MAP_BY_KEY[f"{key} image"], head, args[1:], line)
        elif key in MAP_BY_KEY:
            self._map(MAP_BY_KEY[key], head, args, line)
        elif key in IMAGE_PREFIXES and key not in PARAMETER_BY_KEY:
            self.error(line, head.col, f"'{key}' must be followed by 'image' and a file type and name")
        elif key in PARAMETER_BY_KEY:
            self._parameter(PARAMETER_BY_KEY[key], head, args, line)
        elif key in TRANSFORM_KEYS:
            self._transform(key, head, args, line)
        elif key in MAPPING_KEYS:
            self._mapping(key, head, args, line)
        else:
            self.warning(line, head.col, f"unknown key '{head.shown}' (kept as it is)")
            self.verbatim.append(text.strip())

    def _control_character(self, char: str, line: int, col: int) -> None:
        if char == "\x00":
            self.error(line, col, "NUL byte: a .mat file is text, and this looks like a binary file")
            return
        hint = "only tab, CR and LF are allowed"
        if "\x80" <= char <= "\x9f":
            hint += "; if the file is Windows-1252 text, save it as UTF-8"
        self.error(line, col, f"control character U+{ord(char):04X} in a text file ({hint})")

    def _store(self, slot: str, value: object, line: int, col: int, what: str) -> None:
        if slot in self.first_seen:
            self.warning(
                line, col, f"{what} given again (first on line {self.first_seen[slot]}); the last one is used"
            )
        else:
            self.first_seen[slot] = line
        self.positions[slot] = (line, col)
        if slot.startswith("transform:"):
            _, group, component = slot.split(":")
            self.transforms[group][component] = value
        else:
            self.values[slot] = value

    # -- argument helpers --------------------------------------------------

    def _count(self, key: str, head: _Token, args: list[_Token], names: tuple[str, ...], line: int) -> bool:
        if len(args) == len(names):
            return True
        col = args[len(names)].col if len(args) > len(names) else head.col
        expected = f"{len(names)} argument{'s' if len(names) != 1 else ''}"
        if names:
            expected += f" ({' '.join(names)})"
        self.error(line, col, f"'{key}' expects {expected}, got {len(args)}")
        return False

    def _number(self, key: str, name: str, token: _Token, line: int) -> float | None:
        if not _NUMBER.match(token.text):
            self.error(line, token.col, f"'{key}': {name} must be a decimal number, got '{token.shown}'")
            return None
        value = float(token.text)
        if not math.isfinite(value):
            self.error(line, token.col, f"'{key}': {name} = {token.shown} is out of range")
            return None
        return value

    def _numbers(self, key, head, args, names, line) -> list[float] | None:
        if not self._count(key, head, args, names, line):
            return None
        values = [self._number(key, n, t, line) for n, t in zip(names, args)]
        return None if None in values else values

    def _unit(self, key, names, args, values, line) -> bool:
        ok = True
        for name, token, value in zip(names, args, values):
            if not 0.0 <= value <= 1.0:
                self.error(line, token.col, f"'{key}': {name} = {token.shown} is outside [0, 1]")
                ok = False
        return ok

    def _symbol(self, token: _Token, line: int, what: str) -> str:
        symbol = token.text.lower()
        if symbol != token.text:
            self.warning(line, token.col, f"{what} '{token.shown}' should be written in lower case: '{symbol}'")
        return symbol

    def _one_of(self, key, head, args, line, name, what, choices) -> str | None:
        """The single argument, a symbol from ``choices``; None after an error."""
        if not self._count(key, head, args, (name,), line):
            return None
        symbol = self._symbol(args[0], line, what)
        if symbol not in choices:
            self.error(line, args[0].col, f"unknown {what} '{args[0].shown}'; expected one of {', '.join(choices)}")
            return None
        return symbol

    # -- parameter kinds ---------------------------------------------------

    def _parameter(self, p, head, args, line) -> None:
        key = p.key
        if p.kind == "type":
            value = self._one_of(key, head, args, line, "TYPE", "material type", MATERIAL_TYPES)
            if value is None:
                return
        elif p.kind == "rgb":
            names = ("R", "G", "B")
            values = self._numbers(key, head, args, names, line)
            if values is None or not self._unit(key, names, args, values, line):
                return
            value = tuple(values)
        elif p.kind in ("f1", "float"):
            values = self._numbers(key, head, args, ("S",), line)
            if values is None:
                return
            value = values[0]
            if p.kind == "f1" and not self._unit(key, ("S",), args, values, line):
                return
            if p.kind == "float" and value < p.minimum:
                why = "of vacuum" if p.minimum == 1.0 else "allowed"
                self.error(line, args[0].col, f"'{key}': {args[0].shown} is below {p.minimum:g}, the smallest value {why}")
                return
        else:
            value = self._sound(head, args, line)
            if value is None:
                return
        self._store(p.name, value, line, head.col, f"'{key}'")

    def _sound(self, head, args, line):
        if not args:
            self.error(line, head.col, "'sndabsorb' expects a count N, then N pairs of frequency and coefficient")
            return None
        count_token = args[0]
        if not _INTEGER.match(count_token.text) or int(count_token.text) < 1:
            self.error(line, count_token.col, f"'sndabsorb': the count must be a positive integer, got '{count_token.shown}'")
            return None
        count, rest = int(count_token.text), args[1:]
        if len(rest) != 2 * count:
            col = rest[2 * count].col if len(rest) > 2 * count else head.col
            self.error(
                line, col, f"'sndabsorb' declares {count} pairs, which need {2 * count} values, but {len(rest)} follow"
            )
            return None
        pairs = []
        for freq, coeff in zip(rest[::2], rest[1::2]):
            if not _INTEGER.match(freq.text) or int(freq.text) < 1:
                self.error(line, freq.col, f"'sndabsorb': frequency must be a positive integer (Hz), got '{freq.shown}'")
                return None
            c = self._number("sndabsorb", "coefficient", coeff, line)
            if c is None:
                return None
            if c < 0:
                self.error(line, coeff.col, f"'sndabsorb': absorption coefficient {coeff.shown} is negative")
                return None
            pairs.append((int(freq.text), c))
        return tuple(pairs)

    def _file_type(self, token: _Token, line: int) -> str | None:
        ft = token.text.lower()
        if ft == "any":
            self.error(line, token.col, "file type 'any' was removed in OMATS 2.2; use png or jpg")
            return None
        if ft not in FILE_TYPES:
            self.error(line, token.col, f"unknown file type '{token.shown}'; expected png or jpg")
            return None
        if ft != token.text:
            self.warning(line, token.col, f"file type '{token.shown}' should be written in lower case: '{ft}'")
        return ft

    def _map(self, role, head, args, line) -> None:
        key = " ".join(role.key)
        if not 2 <= len(args) <= 4:
            col = args[4].col if len(args) > 4 else head.col
            self.error(line, col, f"'{key}' expects FT [FT] FN [FN] (1 or 2 file types, then 1 or 2 names), got {len(args)} arguments")
            return
        # FT [FT] FN [FN]: with 3 arguments, the second is a type only if it looks like one.
        n_types = 2 if len(args) == 4 or (len(args) == 3 and args[1].text.lower() in FILE_TYPES + ("any",)) else 1
        types = [self._file_type(t, line) for t in args[:n_types]]
        if None in types:
            return
        names = tuple(t.text for t in args[n_types:])
        self._store(role.name, TextureMap(tuple(types), names), line, head.col, f"'{key}'")

    def _transform(self, key, head, args, line) -> None:
        group, component = TRANSFORM_KEYS[key]
        names = ("0", "0", "A") if component == "rotate" else ("U", "V", "0")
        values = self._numbers(key, head, args, names, line)
        if values is None:
            return
        for name, token, value in zip(names, args, values):
            if name == "0" and value != 0.0:
                what = "rotation is about the W axis only" if component == "rotate" else "UV has no third axis"
                self.error(line, token.col, f"'{key}': {what}; this argument must be 0, got '{token.shown}'")
                return
        if component == "rotate":
            value = values[2]
        else:
            value = (values[0], values[1])
            if component == "scale" and 0.0 in value:
                self.error(line, head.col, f"'{key}': a scale of 0 collapses the texture; use a non-zero scale")
                return
        self._store(f"transform:{group}:{component}", value, line, head.col, f"'{key}'")

    def _mapping(self, key, head, args, line) -> None:
        if key == "prj":
            names = ("X", "Y", "Z")
            values = self._numbers(key, head, args, names, line)
            if values is None or not self._unit(key, names, args, values, line):
                return
            length = math.sqrt(sum(v * v for v in values))
            if length == 0.0:
                self.error(line, head.col, "'prj': the projection normal must not be the zero vector")
                return
            if abs(length - 1.0) > 1e-3:
                self.warning(line, head.col, f"'prj': the normal vector should be normalised (its length is {length:.4g})")
            mapping = Mapping("prj", vector=tuple(values))
        elif key == "auto":
            variant = self._one_of(key, head, args, line, "VARIANT", "block-mapping variant", AUTO_VARIANTS)
            if variant is None:
                return
            mapping = Mapping("auto", variant=variant)
        else:
            if not self._count(key, head, args, (), line):
                return
            mapping = Mapping(key)
        self._store("mapping", mapping, line, head.col, "the mapping method")

    # -- result ------------------------------------------------------------

    def result(self) -> ParseResult:
        transforms = {
            GROUP_FIELD[g]: Transform(**components) for g, components in self.transforms.items()
        }
        material = Material(**self.values, **transforms, verbatim=tuple(self.verbatim))
        diagnostics = list(self.diagnostics)
        if self.first_suppressed is not None:
            errors, warnings = self.suppressed["error"], self.suppressed["warning"]
            counts = [f"{n} more {what}{'s' if n != 1 else ''}" for n, what in ((errors, "error"), (warnings, "warning")) if n]
            diagnostics.append(
                Diagnostic(
                    "error" if errors else "warning",
                    f"{' and '.join(counts)} not shown ({SHOWN_PER_KIND} of each kind are listed; "
                    "this is where the first one left out is)",
                    self.source,
                    *self.first_suppressed,
                )
            )
        return ParseResult(material, tuple(diagnostics))
