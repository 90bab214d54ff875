"""Located problems in user input, printed as ``FILE:LINE:COL: severity: message``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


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
