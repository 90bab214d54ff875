"""The process-wide settings a fit relies on, applied by :func:`configure`,
never by importing a module of the package.

* **JAX** runs in float64: the residuals of a converged fit are small
  differences of pixel values, and the solvers' tolerances are meaningless in
  float32. Its persistent compilation cache keeps the compiled solver steps
  (and ``_steps`` the traced ones) between processes. jaxlib's CPU kernels take
  their BLAS and LAPACK functions from two of SciPy's modules, loaded here
  without the rest of ``scipy.linalg``.
* **BLAS** runs in one thread while a fit or a conversion solves
  (:func:`one_blas_thread`); the caller's setting is restored after.
* **glibc's malloc** keeps the memory it frees (:func:`keep_freed_memory`):
  only when asked, by the ``omats-fit`` program.
* **Compiled code built at install time** (Dr.Jit's kernels, the solver's
  steps: :mod:`omats_fit.common.caches`) is copied into the user's caches
  where they lack it: only when asked, by the program.

A library user need not call :func:`configure`: the first solve applies JAX's
settings itself (:func:`apply_jax_settings`), and the BLAS limit is on unless
turned off. This module imports nothing but the standard library, so that the
command line can call it before it knows whether it will fit at all.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib.machinery
import importlib.util
import os
import sys
import threading
from pathlib import Path


@dataclasses.dataclass
class _Settings:
    single_thread_blas: bool = True


_SETTINGS = _Settings()
_JAX_LOCK = threading.Lock()
_jax_applied = False


def configure(*, defer_jax: bool = False, single_thread_blas: bool = True, keep_freed_memory: bool = False,
              seed_caches: bool = False) -> None:
    """Apply the process settings omats-fit relies on (see the module's
    docstring). It may be called again: JAX's settings are applied once, the
    BLAS policy is the last call's.

    Parameters
    ----------
    defer_jax : bool, optional
        Leave JAX's settings to the first solve, which applies them anyway, so
        that a process that never solves never imports JAX (the command line's
        ``--help``, ``check`` and ``render``). (Default: False: import JAX and
        apply them now.)
    single_thread_blas : bool, optional
        BLAS runs in one thread while a fit or a conversion solves; False
        leaves BLAS as the caller set it. (Default: True)
    keep_freed_memory : bool, optional
        Raise glibc's malloc thresholds (:func:`keep_freed_memory`): a
        program's choice, not a library's. (Default: False)
    seed_caches : bool, optional
        Copy the compiled code built at install time into the user's caches
        where they lack it (:func:`omats_fit.common.caches.seed_user_caches`),
        before Dr.Jit or JAX look there: a program's choice, as it writes
        into the user's cache folders. (Default: False)
    """
    _SETTINGS.single_thread_blas = single_thread_blas
    if seed_caches:
        from .caches import seed_user_caches

        seed_user_caches()
    if not defer_jax:
        apply_jax_settings()
    if keep_freed_memory:
        _keep_freed_memory()


# ---- JAX ----


def apply_jax_settings() -> None:
    """JAX in float64, with its persistent compilation cache, and jaxlib's
    LAPACK bindings loaded; the one-time parts once per process. Every solve
    calls it first (it is then one attribute read), and float64 is turned on
    again if a caller turned it off."""
    global _jax_applied
    import jax

    if _jax_applied and jax.config.jax_enable_x64:
        return
    with _JAX_LOCK:
        jax.config.update("jax_enable_x64", True)
        if not _jax_applied:
            _use_compilation_cache(jax)
            _load_lapack_bindings()
            _jax_applied = True


def compilation_cache_folder() -> Path:
    """The folder the compiled steps go to when ``$JAX_COMPILATION_CACHE_DIR``
    is not set: ``omats-fit/jax`` in the user's cache folder (``$XDG_CACHE_HOME``
    or ``~/.cache``)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "omats-fit" / "jax"


def _use_compilation_cache(jax) -> None:
    """Keep XLA's compiled solver steps on disk between runs: in a folder the
    caller chose (``$JAX_COMPILATION_CACHE_DIR``, which JAX reads itself, or
    JAX's own setting), else :func:`compilation_cache_folder`; nothing if that
    cannot be made. Every step is kept, however fast it compiled (by default
    JAX keeps only those over 1 s), under keys that do not depend on the
    folder's path (so a copied cache hits)."""
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    # JAX turns on XLA's GPU autotuning cache in a subfolder of this one, and
    # its path goes into every cache key: a cache built elsewhere (at install
    # time: omats_fit.common.caches) or moved never hit. The CPU has no use for it.
    jax.config.update("jax_persistent_cache_enable_xla_caches", "none")
    if jax.config.jax_compilation_cache_dir:
        return
    folder = compilation_cache_folder()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    jax.config.update("jax_compilation_cache_dir", str(folder))


def _load_lapack_bindings() -> None:
    """Load ``scipy.linalg.cython_blas`` and ``cython_lapack`` without
    ``scipy.linalg``'s ``__init__``. jaxlib's CPU kernels import those two at
    a process's first solve; imported the usual way, they run all of
    scipy.linalg first (a tenth of a second or more, holding the GIL that the
    search beside the compiling thread needs), and nothing else in a fit uses
    scipy.linalg. They are loaded from their files under their own names, so
    that a later ``import scipy.linalg`` imports the real package and finds
    them; ``sys.modules["scipy.linalg"]`` is never touched. Each is loaded
    under the import system's own lock for its name, so that a thread
    importing scipy.linalg meanwhile waits for it, or it for that thread.
    Where anything fails, jaxlib imports them as usual."""
    if "scipy.linalg" in sys.modules:
        return
    try:
        bootstrap = importlib._bootstrap  # the locks and loading that ``import`` itself uses
        package = importlib.util.find_spec("scipy.linalg")  # imports scipy, not scipy.linalg
        finder = importlib.machinery.FileFinder(
            package.submodule_search_locations[0],
            (importlib.machinery.ExtensionFileLoader, importlib.machinery.EXTENSION_SUFFIXES),
        )
        for name in ("scipy.linalg.cython_blas", "scipy.linalg.cython_lapack"):  # lapack's needs blas's
            with bootstrap._ModuleLockManager(name):
                if name not in sys.modules:
                    bootstrap._load_unlocked(finder.find_spec(name))
    except Exception:  # noqa: BLE001 - only a start-up shortcut
        pass


# ---- BLAS ----


@functools.cache
def blas_libraries():
    """The BLAS libraries a solve uses, found once (a
    ``threadpoolctl.ThreadpoolController``; the search takes milliseconds):
    NumPy's OpenBLAS, and SciPy's, which jaxlib's kernels call. Its LAPACK
    bindings, which bring it, are loaded first if they are not yet: found
    before it, the limit of :func:`one_blas_thread` would leave it alone."""
    import threadpoolctl

    _load_lapack_bindings()
    return threadpoolctl.ThreadpoolController()


@contextlib.contextmanager
def one_blas_thread():
    """Within it (or a function it decorates), BLAS runs in one thread, unless
    :func:`configure` turned that off. A fit's BLAS work is small (a QR of
    30,000 x 9 per step: faster in one thread than in two), and OpenBLAS's
    idle threads spin for a while after each call: on two cores they took the
    cores from the Dr.Jit kernels that follow (``docs/performance.md``)."""
    if not _SETTINGS.single_thread_blas:
        yield
        return
    with blas_libraries().limit(limits=1, user_api="blas"):
        yield


# ---- glibc's malloc ----

#: glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def keep_freed_memory() -> bool:
    """Let this process reuse the memory it frees (glibc; elsewhere nothing
    changes). By default glibc gives large freed blocks back to the system
    (those it mapped for themselves, and the heap's free top past a
    threshold), and the next ones come as fresh pages that the kernel must
    fault in and zero: the grid search's NumPy temporaries (a few MB each, a
    dozen per batch of points) spent half their time there. Blocks up to
    32 MB (glibc's largest) now come from the heap, which keeps up to 1 GB
    free. A process setting, so the program's (``configure(keep_freed_memory=True)``):
    a library that imports omats_fit keeps its own. True where set."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # a C library without mallopt
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, 32 << 20)) and bool(mallopt(_M_TRIM_THRESHOLD, 1 << 30))


_keep_freed_memory = keep_freed_memory  # configure's argument of the same name hides it there
