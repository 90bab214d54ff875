"""The progress bar of a batch conversion, on stderr (rich)."""

from __future__ import annotations

import sys


class BatchProgress:
    """A bar of the materials converted, with the last one's name and the
    failures so far; nothing when ``show`` is false or there is nothing to do."""

    def __init__(self, total: int, show: bool):
        self.total, self.show = total, show and total > 0
        self.counts = {"converted": 0, "failed": 0}

    def __enter__(self):
        if self.show:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            self.bar = Progress(
                TextColumn("[bold]converting[/]"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                TextColumn("eta"), TimeRemainingColumn(), TextColumn("{task.description}"), transient=False,
                console=None if sys.stderr.isatty() else Console(file=sys.stderr),
            )
            self.bar.start()
            self.task = self.bar.add_task("", total=self.total)
        return self

    def advance(self, name: str, status: str) -> None:
        self.counts[status] = self.counts.get(status, 0) + 1
        if self.show:
            failed = f", [red]{self.counts['failed']} failed[/]" if self.counts.get("failed") else ""
            self.bar.update(self.task, advance=1, description=f"{name}{failed}")

    def __exit__(self, *exc):
        if self.show:
            self.bar.stop()
