"""The solver's step compiled in a thread while the photos are read or the search renders:
one compile per (solver, parameter count) in a process."""

from __future__ import annotations

import threading

from ..common.config import blas_libraries
from .objective import Packing
from .phases import plan
from .solve import warm_up
from .state import SOLVER_ATOL, SOLVER_RTOL
from .types import FIT_NAMES, FitOptions


def parameter_count(options: FitOptions, fit_gain: bool) -> int:
    """The length of the solver's parameter vector: every parameter the fit
    may free (the held ones keep zero columns), and the gain with ``fit_gain``."""
    _, _, start, _ = plan(options)
    return sum(Packing([n for n in FIT_NAMES if n in start], fit_gain).sizes) + fit_gain


#: The compiles started in this process, by (solver, parameter count).
_COMPILING: dict[tuple[str, int], threading.Thread] = {}


def start_compiling(options: FitOptions, fit_gain: bool) -> threading.Thread:
    """The thread compiling the solver's step (see ``_solve.warm_up``), and finding the
    BLAS libraries that :func:`one_blas_thread` limits, for a
    fit with ``options`` of photos with (``fit_gain``) or without an unknown
    exposure, unless one for its shape is under way. A caller that knows
    these before it reads the photos (:func:`fit_capture`, the command line:
    :func:`start_compiling_for`) starts it then, and waits for it before
    the fit: beside the search, its threads took the search's cores (0.1 to
    0.3 s from JAX's cache). A fit finds it done, or (called alone) under
    way, and then waits before its first solve. Not a
    daemon: a fit the time limit ends before the compile does must not let
    the interpreter shut down under XLA's compiler (an abort, exit 134)."""
    n_params = parameter_count(options, fit_gain)
    key = (options.solver, n_params)
    if key not in _COMPILING or not _COMPILING[key].is_alive():  # once compiled, a new one returns at once
        _COMPILING[key] = threading.Thread(target=_prepare_solver, args=(options.solver, n_params), name="omats-fit compile",
                                           daemon=False)
        _COMPILING[key].start()
    return _COMPILING[key]


def _prepare_solver(solver: str, n_params: int) -> None:
    blas_libraries()  # one_blas_thread's search of the loaded libraries: 12 ms, here rather than in the fit
    if solver != "adam":
        warm_up(solver, SOLVER_RTOL, SOLVER_ATOL, n_params)


def start_compiling_for(capture, options: FitOptions) -> threading.Thread:
    """:func:`start_compiling` for a fit of ``capture``'s photos, before they are read."""
    return start_compiling(options, any(photo.exposure == "fit" for photo in capture.photos))
