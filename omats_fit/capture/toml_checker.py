"""Reading a TOML file with errors located in it: the text and its data
(:func:`read_toml`), and typed access to its tables (:class:`TableChecker`),
each wrong value an :class:`InputError` naming the file, the line and the key."""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path

from ..common.diagnostics import Diagnostic, InputError, clip
from ..common.io import read_regular_file, special_kind
from .limits import MAX_COORDINATE, MAX_LENGTH, MAX_TOML_BYTES, MIN_LENGTH


def is_number(value) -> bool:
    """A finite int or float (not a bool)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an integer beyond a float's range
        return False


class TableChecker:
    """Typed access to one TOML table, with errors located in the file."""

    def __init__(self, source: Path, text: str):
        self.source = source
        self.lines = text.splitlines()

    def locate(self, key: str, table: int = 0) -> int:
        """The line of ``key``: in the table whose header is at line ``table``
        (up to the next header; the header's line if the key is not there,
        as for a default), or anywhere when ``table`` is 0 (else line 1)."""
        pattern = re.compile(rf'^\s*(\[+\s*)?"?{re.escape(key)}"?\s*(=|\])')
        for number, line in enumerate(self.lines[table:], start=table + 1):
            if table and re.match(r"^\s*\[", line):
                return table
            if pattern.match(line):
                return number
        return table or 1

    def locate_table(self, where: str) -> int:
        """The line of the table header that ``where`` names (``[camera]``,
        ``[[photo]] #2``, ``[[photo]] #2 [[photo.light]] #1``), else 0."""
        line = 0
        for m in re.finditer(r"(\[\[?)([\w.]+)\]\]?(?: #(\d+))?", where):
            name, n = re.escape(m[2]), int(m[3] or 1)
            header = rf"^\s*\[\[\s*{name}\s*\]\]" if m[1] == "[[" else rf"^\s*\[\s*{name}\s*\]"
            found = [i for i, text in enumerate(self.lines[line:], line + 1) if re.match(header, text)]
            if n > len(found):
                return line
            line = found[n - 1]
        return line

    def fail(self, where: str, key: str, message: str, *, line: int | None = None):
        if line is None:
            line = self.locate(key, self.locate_table(where))
        raise InputError(Diagnostic("error", f"{where}: {message}", str(self.source), line or 1))

    def keys(self, table: dict, allowed: set[str], where: str) -> None:
        for key in table:
            if key not in allowed:
                self.fail(where, key, f"unknown key '{clip(key)}'; expected one of {', '.join(sorted(allowed))}")

    def number(self, table, key, where, default, *, minimum=None, maximum=None, positive=False):
        value = table.get(key, default)
        if not is_number(value):
            self.fail(where, key, f"'{key}' must be a number, got {clip(repr(value))}")
        if positive and value <= 0:
            self.fail(where, key, f"'{key}' must be positive, got {clip(repr(value))}")
        if minimum is not None and value < minimum:
            self.fail(where, key, f"'{key}' must be at least {minimum:g}, got {clip(repr(value))}")
        if maximum is not None and value > maximum:
            self.fail(where, key, f"'{key}' must be at most {maximum:g}, got {clip(repr(value))}")
        return float(value)

    def length(self, table, key, where, default):
        """A positive length or scale factor, within what float32 resolves."""
        return self.number(table, key, where, default, minimum=MIN_LENGTH, maximum=MAX_LENGTH)

    def integer(self, table, key, where, default, *, maximum=None):
        value = table.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            self.fail(where, key, f"'{key}' must be a positive integer, got {clip(repr(value))}")
        if maximum is not None and value > maximum:
            self.fail(where, key, f"'{key}' must be at most {maximum}, got {clip(repr(value))}")
        return value

    def vector(self, table, key, where, default, *, nonnegative=False, nonzero=False, bound=MAX_COORDINATE):
        value = table.get(key, default)
        if value is None:
            self.fail(where, key, f"missing required key '{key}' (a list of 3 numbers)", line=self.locate_table(where))
        if (
            not isinstance(value, list)
            or len(value) != 3
            or not all(is_number(v) for v in value)
        ):
            self.fail(where, key, f"'{key}' must be a list of 3 numbers, got {clip(repr(value))}")
        if nonnegative and min(value) < 0:
            self.fail(where, key, f"'{key}' must not be negative, got {clip(repr(value))}")
        if max(abs(v) for v in value) > bound:
            self.fail(where, key, f"'{key}' must have components of at most {bound:g} in size, got {clip(repr(value))}")
        if nonzero and math.hypot(*value) < MIN_LENGTH:
            self.fail(where, key, f"'{key}' must not be the zero vector (its length must be at least {MIN_LENGTH:g})")
        return tuple(float(v) for v in value)

    def choice(self, table, key, where, default, choices):
        value = table.get(key, default)
        names = [str(c) for c in choices if c is not None]
        if value is None and None not in choices:
            self.fail(where, key, f"missing required key '{key}' ({' | '.join(names)})", line=self.locate_table(where))
        if value not in choices:
            self.fail(where, key, f"'{key}' must be one of {', '.join(names)}, got {clip(repr(value))}")
        return value

    def file(self, table, key, where, *, required=True, must_exist=True):
        value = table.get(key)
        if value is None and not required:
            return None
        if not isinstance(value, str) or not value:
            self.fail(where, key, f"'{key}' must be a file name, got {clip(repr(value))}")
        path = self.source.parent / value
        try:
            is_dir, is_file = path.is_dir(), path.is_file()
        except (OSError, ValueError) as exc:  # a name too long, or with a NUL
            self.fail(where, key, f"'{key}' is not a usable file name: {getattr(exc, 'strerror', None) or exc}")
        if must_exist and is_dir:
            self.fail(where, key, f"'{clip(value)}' is a directory, not a file")
        if must_exist and not is_file and special_kind(path):
            self.fail(where, key, f"'{clip(value)}' is not a regular file: it is {special_kind(path)}")
        if must_exist and not is_file:
            self.fail(where, key, f"file '{clip(value)}' not found (looked for {clip(str(path))})")
        return path

    def table(self, parent, key, where) -> dict:
        value = parent.get(key, {})
        if not isinstance(value, dict):
            self.fail(where, key, f"'{key}' must be a table ([{key}])")
        return value

    def tables(self, parent, key, where) -> list[dict]:
        value = parent.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.fail(where, key, f"'{key}' must be an array of tables ([[{key}]])")
        return value


def read_toml(source: Path) -> tuple[str, dict]:
    """The text (a UTF-8 byte order mark dropped, as editors on Windows write
    it) and its TOML data; an InputError located in the file otherwise."""
    data = read_regular_file(source, MAX_TOML_BYTES, "a capture file")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        col = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise InputError(
            Diagnostic("error", f"not UTF-8 text: byte 0x{data[exc.start]:02x} cannot be decoded", str(source), line, col)
        ) from None
    try:
        return text, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        # Python 3.11's message ends in "(at line L, column C)"; 3.14 adds attributes.
        m = re.search(r"\(at line (\d+), column (\d+)\)$", str(exc))
        line, col = (int(m[1]), int(m[2])) if m else (1, 1)
        message = str(exc)[: m.start()].strip() if m else str(exc)
        raise InputError(Diagnostic("error", f"invalid TOML: {message}", str(source), line, col)) from None
    except RecursionError:
        line, col = _deepest_nesting(text)
        raise InputError(Diagnostic("error", "invalid TOML: arrays or tables nested too deeply", str(source), line, col)) from None


def _deepest_nesting(text: str, limit: int = 100) -> tuple[int, int]:
    """Where brackets or braces first nest ``limit`` deep (1-based line and
    column; strings are not looked into: this only places a message), else
    the deepest point."""
    depth, best, where, line, col = 0, -1, (1, 1), 1, 0
    for char in text:
        col += 1
        if char == "\n":
            line, col = line + 1, 0
        elif char in "[{":
            depth += 1
            if depth > best:
                best, where = depth, (line, col)
            if depth >= limit:
                return line, col
        elif char in "]}":
            depth = max(depth - 1, 0)
    return where
