"""The optimistix solver steps that :func:`omats_fit.fitting.solve.solve` drives,
compiled once per problem shape and stored on disk.

A step is handed the renderer's affine model at the point it evaluates (see
``_solve``), so it is a pure function of arrays: ``init(y, r, J, at)`` gives
the solver state's arrays, and ``step(y, state, r, J, at)`` gives the next
``y``, the next state, the next point to evaluate, whether to stop, and
optimistix's result code. Building one imports optimistix, equinox and lineax
and traces the solver (0.4 s and 0.35 s of a process's first solve); JAX's
persistent compilation cache keeps only what comes after. So a built step is
also exported (``jax.export``: StableHLO with its calling convention) into the
compilation cache's folder, keyed by everything that made it, and a later
process loads it in milliseconds, imports no optimistix, and gets its compiled
code from JAX's cache.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import export

from ..common.config import apply_jax_settings
from ..common.constants import SOLVER_NAMES
from ..common.io import atomic_write

#: Levenberg-Marquardt grows its trust region (lowers the damping) when a step
#: achieves this fraction of the predicted reduction. optimistix's default, 0.99,
#: almost never triggers on a nonlinear problem, so the damping stays near its
#: initial value and the solve crawls; 0.75 is the classical value (Moré 1978;
#: Nocedal & Wright, Algorithm 4.1) and cut the steps by half or more on the
#: test problems.
LM_GROW_RATIO = 0.75

#: Custom calls the exported steps make that JAX does not promise to keep
#: compatible across its versions. Safe here: a step is loaded only by the
#: versions that exported it (they are in its key).
_UNGUARANTEED_CALLS = ("lapack_dormqr_ffi",)


def make_solver(name: str, rtol: float, atol: float):
    """The optimistix solver called ``name`` (see :data:`SOLVER_NAMES`)."""
    if name not in SOLVER_NAMES:
        raise ValueError(f"unknown solver {name!r}; expected one of " + ", ".join(repr(n) for n in SOLVER_NAMES))
    import equinox as eqx
    import lineax as lx
    import optimistix as optx

    if name == "lm":
        lm = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
        search = optx.ClassicalTrustRegion(high_cutoff=LM_GROW_RATIO)
        return eqx.tree_at(lambda s: s.search, lm, search)
    # SVD rather than the default QR: a parameter clipped to a bound has a zero
    # Jacobian column, on which QR returns NaN.
    if name == "gn":
        return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=lx.SVD())
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol, linear_solver=lx.SVD())
    return optx.BFGS(rtol=rtol, atol=atol)


def affine(theta: jax.Array, model) -> jax.Array:
    """The renderer's first-order model at ``at``: ``r + J (theta - at)``. Its
    value and Jacobian at ``at`` are the renderer's own (``J @ 0`` adds an
    exact zero), and that is all a step asks of it."""
    r, jac, at = model
    return r + jac @ (theta - at)


@dataclasses.dataclass(frozen=True)
class Steps:
    """A solver's compiled ``init`` and ``step`` for one problem shape.

    Attributes
    ----------
    init : callable
        ``init(y, r, jac, at) -> state``, a list of arrays.
    step : callable
        ``step(y, state, r, jac, at) -> (y, state, at, terminate, code)``:
        ``at`` is the point the next step evaluates.
    messages : dict
        optimistix's message for each result code; code 0 is success.
    stored : bool
        Whether these came from the disk (no tracing in this process).
    """

    init: Callable
    step: Callable
    messages: dict[int, str]
    stored: bool


_IN_PROCESS: dict[tuple, Steps] = {}


def steps_for(solver: str, rtol: float, atol: float, n_params: int, n_residuals: int) -> Steps:
    """The steps of ``solver`` for ``n_params`` parameters and ``n_residuals``
    residuals: from this process, else from the disk, else built (and stored)."""
    apply_jax_settings()  # steps are float64, and stored in the compilation cache's folder
    key = (solver, rtol, atol, n_params, n_residuals)
    if key not in _IN_PROCESS:
        _IN_PROCESS[key] = _load(*key) or _build(*key)
    return _IN_PROCESS[key]


def is_ready(solver: str, rtol: float, atol: float, n_params: int, n_residuals: int) -> bool:
    """Whether :func:`steps_for` has these steps in this process already."""
    return (solver, rtol, atol, n_params, n_residuals) in _IN_PROCESS


# ---- Building ----


def _structs(n_params: int, n_residuals: int):
    f64 = jnp.float64
    return (
        jax.ShapeDtypeStruct((n_params,), f64),
        jax.ShapeDtypeStruct((n_residuals,), f64),
        jax.ShapeDtypeStruct((n_residuals, n_params), f64),
        jax.ShapeDtypeStruct((n_params,), f64),
    )


def _build(solver: str, rtol: float, atol: float, n_params: int, n_residuals: int) -> Steps:
    import equinox as eqx
    import optimistix as optx

    optimiser = make_solver(solver, rtol, atol)
    if isinstance(optimiser, optx.AbstractMinimiser):

        def fn(theta, model):
            r = affine(theta, model)
            return 0.5 * jnp.dot(r, r), None

        f_struct = jax.ShapeDtypeStruct((), jnp.float64)
    else:

        def fn(theta, model):
            return affine(theta, model), None

        f_struct = jax.ShapeDtypeStruct((n_residuals,), jnp.float64)

    y_struct, r_struct, jac_struct, at_struct = _structs(n_params, n_residuals)
    # The state's static part (functions, shapes) and its array layout, the
    # same for every problem of this shape: from one abstract init.
    state = eqx.filter_eval_shape(
        lambda y, model: optimiser.init(fn, y, model, {}, f_struct, None, frozenset()),
        y_struct, (r_struct, jac_struct, at_struct),
    )
    if not hasattr(state, "y_eval"):
        raise TypeError(f"{type(optimiser).__name__}'s state has no y_eval, the point its step evaluates")
    abstract, static = eqx.partition(state, lambda x: isinstance(x, jax.ShapeDtypeStruct))
    leaves, layout = jax.tree.flatten(abstract)

    def arrays_of(state) -> list:
        arrays = jax.tree.leaves(eqx.filter(state, eqx.is_array))
        if [(a.shape, a.dtype) for a in arrays] != [(a.shape, a.dtype) for a in leaves]:
            raise TypeError(f"{type(optimiser).__name__}'s state does not keep the arrays of its first one")
        return arrays

    def init(y, r, jac, at):
        return arrays_of(optimiser.init(fn, y, (r, jac, at), {}, f_struct, None, frozenset()))

    def step(y, arrays, r, jac, at):
        model = (r, jac, at)
        state = eqx.combine(jax.tree.unflatten(layout, arrays), static)
        y, state, _ = optimiser.step(fn, y, model, {}, state, frozenset())
        terminate, result = optimiser.terminate(fn, y, model, {}, state, frozenset())
        result = optx.RESULTS.where(jnp.all(jnp.isfinite(y)), result, optx.RESULTS.nonfinite)
        (code,) = jax.tree.leaves(result)
        return y, arrays_of(state), state.y_eval, terminate, code

    messages = {int(jax.tree.leaves(item)[0]): optx.RESULTS[item] for item in _results(optx.RESULTS)}
    if int(jax.tree.leaves(optx.RESULTS.successful)[0]) != 0:
        raise TypeError("optimistix's RESULTS.successful is no longer code 0, which solve() reads as success")
    checks = [export.DisabledSafetyCheck.custom_call(name) for name in _UNGUARANTEED_CALLS]
    try:
        exported = (
            export.export(jax.jit(init), disabled_checks=checks)(y_struct, r_struct, jac_struct, at_struct),
            export.export(jax.jit(step), disabled_checks=checks)(y_struct, leaves, r_struct, jac_struct, at_struct),
        )
    except ValueError:  # a custom call JAX will not export: this process compiles its own
        return Steps(jax.jit(init), jax.jit(step), messages, stored=False)
    _store(_path(solver, rtol, atol, n_params, n_residuals), exported, messages)
    return _steps(exported, messages, stored=False)


def _results(results) -> list:
    """Every result of optimistix's ``RESULTS``: an equinox enumeration, which
    lists its items only in ``_name_to_item`` (declared in its type stub)."""
    return list(results._name_to_item.values())


def _steps(exported, messages: dict[int, str], stored: bool) -> Steps:
    init, step = exported
    return Steps(jax.jit(init.call), jax.jit(step.call), messages, stored)


# ---- The disk ----


def _path(solver: str, rtol: float, atol: float, n_params: int, n_residuals: int) -> Path | None:
    """Where these steps are stored: named by everything that makes them
    (the shape, the solver and its tolerances, this file, and the versions of
    the libraries that trace and compile them); None without a cache folder."""
    folder = _folder()
    if not folder:
        return None
    versions = [importlib.metadata.version(p) for p in ("jax", "jaxlib", "optimistix", "equinox", "lineax")]
    digest = hashlib.sha256(repr((solver, rtol, atol, n_params, n_residuals, versions)).encode())
    digest.update(Path(__file__).read_bytes())
    return Path(folder) / "omats-fit-steps" / f"{solver}-{rtol:g}-{atol:g}-{n_params}x{n_residuals}-{digest.hexdigest()[:20]}.npz"


def _folder() -> str | None:
    """JAX's compilation cache folder (``_config`` sets it), where steps go too."""
    return jax.config.jax_compilation_cache_dir


def _store(path: Path | None, exported, messages: dict[int, str]) -> None:
    """Write the exported steps atomically (a worker beside this one may be
    writing the same file), and remove other versions' of this shape; nothing
    if the folder cannot be written."""
    if path is None:
        return
    codes = sorted(messages)
    arrays = {
        "init": np.frombuffer(exported[0].serialize(), np.uint8),
        "step": np.frombuffer(exported[1].serialize(), np.uint8),
        "codes": np.array(codes),
        "messages": np.array([messages[c] for c in codes]),
    }
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda tmp: np.savez(tmp, **arrays))
        for stale in path.parent.glob(path.name.rsplit("-", 1)[0] + "-*.npz"):
            if stale != path:
                stale.unlink(missing_ok=True)
    except OSError:
        pass


def _load(solver: str, rtol: float, atol: float, n_params: int, n_residuals: int) -> Steps | None:
    """The stored steps, or None if there are none or they cannot be read (a
    damaged file is then built again, and replaced)."""
    path = _path(solver, rtol, atol, n_params, n_residuals)
    if path is None or not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            exported = (export.deserialize(bytearray(data["init"].tobytes())),
                        export.deserialize(bytearray(data["step"].tobytes())))
            messages = {int(c): str(m) for c, m in zip(data["codes"], data["messages"])}
    except Exception:  # noqa: BLE001 - any damage means: build it again
        return None
    return _steps(exported, messages, stored=True)
