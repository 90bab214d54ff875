"""The progress line on stderr during a fit."""

from __future__ import annotations

from .interrupts import _INTERRUPTS


class _Progress:
    """A progress line on stderr: phase, step and loss (rich)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        if not quiet:
            from rich.console import Console
            from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

            self.bar = Progress(
                SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=Console(stderr=True)
            )
            self.task = self.bar.add_task("fitting", total=None)

    def __enter__(self):
        if not self.quiet:
            self.bar.start()
        return self

    def __exit__(self, *exc):
        if not self.quiet:
            self.bar.stop()

    def __call__(self, phase: str, step: int, loss: float) -> None:
        _INTERRUPTS.check()
        if not self.quiet:
            self.bar.update(self.task, description=f"fitting [bold]{phase}[/]  step {step}  loss {loss:.3e}")
