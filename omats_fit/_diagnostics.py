"""Located problems in user input, printed as ``FILE:LINE:COL: severity: message``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


#: The most characters of a user's value that a message quotes: a 30 MB value
#: or a 1 MB key is cut to this (with "..." and its full length).
QUOTED_LIMIT = 80


def clip(text: str, limit: int = QUOTED_LIMIT) -> str:
    """``text`` as a message quotes it: whole if short, else its start,
    "..." and how long it was."""
    text = str(text)
    if len(text) <= limit:
        return text
    return f"{text[: limit - 3]}... ({len(text)} characters)"


@dataclass(frozen=True)
class Diagnostic:
    """One problem found in an input file; ``line`` and ``col`` are 1-based."""

    severity: Literal["error", "warning"]
    message: str
    source: str
    line: int = 1
    col: int = 1

    def __str__(self) -> str:
        return f"{self.source}:{self.line}:{self.col}: {self.severity}: {self.message}"


class InputError(ValueError):
    """Invalid user input; carries the diagnostics that explain it.

    The command line prints each diagnostic on its own line and exits with 1.
    """

    def __init__(self, diagnostics: list[Diagnostic] | Diagnostic):
        if isinstance(diagnostics, Diagnostic):
            diagnostics = [diagnostics]
        self.diagnostics = list(diagnostics)
        super().__init__("\n".join(str(d) for d in self.diagnostics))
