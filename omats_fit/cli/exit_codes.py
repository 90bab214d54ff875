"""The command line's exit codes (the contract in ``shared/DESIGN.md``)."""

from __future__ import annotations

EXIT_INPUT, EXIT_USAGE, EXIT_POOR_FIT, EXIT_INTERRUPTED = 1, 2, 3, 130

#: Ended by SIGTERM: 128 + 15, as a shell reports a process killed by it.
EXIT_TERMINATED = 143
