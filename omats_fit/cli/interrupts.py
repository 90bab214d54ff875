"""Ctrl-C and SIGTERM: held while a library loads, then turned into a clean exit (130, 143)."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager


def _mentions_interrupt(exc: BaseException | None) -> bool:
    """Whether ``exc`` is, wraps or reports a KeyboardInterrupt (Dr.Jit and
    JAX callbacks turn one into a RuntimeError that names it)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt) or "KeyboardInterrupt" in str(exc):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


class _Interrupts:
    """Ctrl-C made reliable. SIGINT raises KeyboardInterrupt as usual, except
    inside :meth:`held` blocks, and is also remembered: one raised where
    Python can only print "Exception ignored" (a gc callback, a ``__del__``)
    is dropped silently, and :meth:`check` stops the run at the next step or
    before files are written."""

    def __init__(self):
        self.hit = False
        self.signum = signal.SIGINT
        self.installed = False
        self.terminate = False
        self.holding = False

    def __enter__(self) -> _Interrupts:
        self.hit, self.signum = False, signal.SIGINT
        main = threading.current_thread() is threading.main_thread()
        self.installed = main and signal.getsignal(signal.SIGINT) is signal.default_int_handler
        # SIGTERM (kill, a batch system) ends the run as Ctrl-C does, so that
        # its staged files are removed too: by default it killed the process
        # and left the .NAME.XXXX.partial/ folders behind.
        self.terminate = main and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
        if self.installed:
            signal.signal(signal.SIGINT, self._handler)
            self.unraisable, sys.unraisablehook = sys.unraisablehook, self._unraisable
        if self.terminate:
            signal.signal(signal.SIGTERM, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self.installed:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            sys.unraisablehook = self.unraisable
        if self.terminate:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)

    def _handler(self, signum, frame):
        self.hit, self.signum = True, signum
        if not self.holding:
            raise KeyboardInterrupt

    @contextmanager
    def held(self) -> Iterator[None]:
        """Ctrl-C waits for the end of the block: a KeyboardInterrupt inside
        the start-up of a C++ extension (JAX's, Dr.Jit's) aborts the process."""
        self.holding = True
        try:
            yield
        finally:
            self.holding = False
        self.check()

    def _unraisable(self, info) -> None:
        if not issubclass(info.exc_type, KeyboardInterrupt):
            self.unraisable(info)

    def check(self) -> None:
        if self.hit:
            raise KeyboardInterrupt


_INTERRUPTS = _Interrupts()
