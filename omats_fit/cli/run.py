"""The ``omats-fit`` command line (contract in ``shared/DESIGN.md``).

Exit codes: 0 success, 1 invalid input (a message names the file and the
problem), 2 usage error, 3 fitted and written but the photos are not explained
(the verdict is ``poor_fit``), 130 interrupted. A user's mistake never shows a
traceback.

Only the standard library and the light modules are imported here; each
command imports what it needs (JAX, Mitsuba, scikit-image) itself, so that
``--help``, ``--version`` and ``check`` start at once.
"""

from __future__ import annotations

import argparse
import atexit
import os
import signal
import sys
import threading
from collections.abc import Sequence

from ..common.config import configure
from ..common.diagnostics import InputError
from ..common.outputs import OutputError, UsageError
from .exit_codes import EXIT_INPUT, EXIT_INTERRUPTED, EXIT_TERMINATED, EXIT_USAGE
from .interrupts import _INTERRUPTS, _mentions_interrupt
from .parser import _with_command, build_parser
from .stages import StageError, _last_line


def _run(args: argparse.Namespace) -> int:
    try:
        return args.run(args)
    except UsageError as exc:
        print(f"{args.parser.prog}: error: {exc} (see '{args.parser.prog} --help')", file=sys.stderr)
        return EXIT_USAGE
    except InputError as exc:
        for diagnostic in exc.diagnostics:
            print(diagnostic, file=sys.stderr)
        return EXIT_INPUT
    except OutputError as exc:
        print(exc, file=sys.stderr)
        return EXIT_INPUT
    except StageError as exc:
        print(f"omats-fit: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except OSError as exc:  # an input that cannot be read
        print(f"{exc.filename}: error: {exc.strerror}", file=sys.stderr)
        return EXIT_INPUT
    except RuntimeError as exc:
        if _mentions_interrupt(exc):
            raise KeyboardInterrupt from exc
        print(f"omats-fit: error: {type(exc).__name__}: {_last_line(exc)}", file=sys.stderr)
        return EXIT_INPUT


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default: the program's arguments) and
    return its exit code. Run as a program (``argv`` None), it applies the
    program's process settings (:func:`omats_fit.common.config.configure`: glibc
    keeps the memory it frees; the code compiled at install time seeds empty
    caches; JAX's settings wait for the first solve, so
    that ``--help``, ``check`` and ``render`` never import JAX) and ends
    without the interpreter's shut-down (:func:`_end_program`)."""
    if argv is None:
        configure(defer_jax=True, keep_freed_memory=True, seed_caches=True)
    status = _main(sys.argv[1:] if argv is None else list(argv))
    if argv is None:
        _end_program(status)
    return status


def _end_program(status: int) -> None:
    """End the process with ``status``, skipping the interpreter's teardown of
    its modules: XLA's and Dr.Jit's took 0.25-0.45 s of a 3.5 s lacquer fit.
    What shut-down does that matters still happens: threads that are not
    daemons finish, ``atexit`` handlers run (Ray's, for one), and the standard
    streams are flushed; every file was closed by then. An interrupted run
    ends at once: a library stopped half-way through a call (Dr.Jit, XLA) can
    crash in its teardown, and in a thread's."""
    # Past this point the files are in place and the status is decided: a
    # Ctrl-C or SIGTERM now ends the process at once with that status. With
    # Python's default handler, a KeyboardInterrupt inside an atexit handler
    # was printed as ignored (exit 0), and one in a thread's join was a traceback.
    def end_now(signum, frame):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)

    for signum in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(signum) in (signal.default_int_handler, signal.SIG_DFL):
            signal.signal(signum, end_now)
    if status not in (EXIT_INTERRUPTED, EXIT_TERMINATED):
        for thread in threading.enumerate():
            if thread is not threading.main_thread() and not thread.daemon:
                thread.join()
        atexit._run_exitfuncs()  # what sys.exit would run; private, but in every CPython
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


def _main(argv: list[str]) -> int:
    try:
        with _INTERRUPTS:
            status = _run(build_parser().parse_args(_with_command(argv)))
            _INTERRUPTS.check()
        return status
    except Exception as exc:
        if not _mentions_interrupt(exc):
            raise
    except KeyboardInterrupt:
        pass
    if _INTERRUPTS.hit and _INTERRUPTS.signum == signal.SIGTERM:
        print("omats-fit: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    print("omats-fit: interrupted", file=sys.stderr)
    return EXIT_INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
