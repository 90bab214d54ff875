"""Renderer-agnostic nonlinear least squares over a NumPy black box.

The renderer is seen only through two NumPy-level callables of the unconstrained
parameters ``theta`` (float64, shape ``(P,)``):

* ``residual_fn(theta) -> r``, the weighted residuals, shape ``(M,)``;
* ``jacobian_fn(theta) -> (r, J)``, the residuals and their Jacobian, shape
  ``(M, P)``, computed together because a renderer gets both in one go.

:class:`JaxResidual` turns them into a JAX function that optimistix can
differentiate, and :func:`solve` runs an optimistix solver on it one step at a
time, so that it can keep a trace, report progress and stop at a time limit.
Losses are ``0.5 * sum(r**2)`` throughout, as in optimistix. The module also
holds the Gauss-Newton uncertainty estimate and the transforms between bounded
physical parameters and ``theta``.

Importing this module turns on JAX's float64 mode (``jax_enable_x64``): the
residuals of a converged fit are small differences of pixel values, and the
tolerances of the solvers are meaningless in float32.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import time
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

jax.config.update("jax_enable_x64", True)


def _use_compilation_cache() -> None:
    """Keep XLA's compiled solver steps on disk between runs (about a third of
    a step's 1.5 s compile; a catalogue's worker processes each compile
    anew): in ``$JAX_COMPILATION_CACHE_DIR`` if set, else the user's cache
    folder; nothing if that cannot be made."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return  # JAX reads it itself
    folder = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "omats-fit" / "jax"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


_use_compilation_cache()

ResidualFn = Callable[[np.ndarray], np.ndarray]
JacobianFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

#: Solver names accepted by :func:`solve`.
SOLVER_NAMES = ("lm", "gn", "dogleg", "bfgs")

#: Levenberg-Marquardt grows its trust region (lowers the damping) when a step
#: achieves this fraction of the predicted reduction. optimistix's default, 0.99,
#: almost never triggers on a nonlinear problem, so the damping stays near its
#: initial value and the solve crawls; 0.75 is the classical value (Moré 1978;
#: Nocedal & Wright, Algorithm 4.1) and cut the steps by half or more on the
#: test problems.
LM_GROW_RATIO = 0.75

#: Relative margin of the interval transforms: the logistic curve's values
#: ``INTERVAL_MARGIN`` and ``1 - INTERVAL_MARGIN`` are stretched onto the bounds,
#: so that a bound is reached at a finite ``theta`` where the slope is still about
#: 1% of the range per unit of ``theta`` (25% at the centre). A smaller margin
#: makes that slope smaller, and Levenberg-Marquardt then crawls towards an
#: answer on a bound; a larger one brings the flat, clipped zone beyond the
#: bounds (``|theta| > 4.6`` here) within reach of ordinary steps.
INTERVAL_MARGIN = 1e-2


def _make_solver(name: str, rtol: float, atol: float):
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
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise ValueError(
        f"solve(): unknown solver {name!r}; expected one of "
        + ", ".join(repr(n) for n in SOLVER_NAMES)
    )


def _loss(r: np.ndarray) -> float:
    # A wild trial step may overflow; an infinite loss is simply never the best.
    with np.errstate(over="ignore"):
        return 0.5 * float(np.dot(r, r))


@dataclasses.dataclass
class _Evaluation:
    theta: np.ndarray
    residuals: np.ndarray
    jacobian: np.ndarray | None
    loss: float


class JaxResidual:
    """A NumPy-level renderer as a differentiable JAX function of ``theta``.

    Calling the object inside or outside ``jax.jit`` returns the residuals. It is a
    ``jax.custom_jvp`` function: the primal is a ``jax.pure_callback`` to
    ``residual_fn``, and the JVP is ``J @ t`` with ``J`` from a second callback to
    ``jacobian_fn``. ``J`` does not depend on the tangent ``t``, so when JAX
    linearises the function (as optimistix's Gauss-Newton solvers and BFGS do) the
    Jacobian callback runs once per linearisation, and materialising the linear
    operator (``vmap`` over the ``P`` basis vectors) only batches the matrix
    product. The JVP is linear in ``t``, so reverse mode works by transposition.

    Both callbacks use ``vmap_method="sequential"``: under ``jax.vmap`` over
    ``theta`` the renderer is called once per ``theta`` and never sees a batch.

    Parameters
    ----------
    residual_fn : callable
        ``residual_fn(theta) -> r`` with ``theta`` of shape ``(P,)`` and ``r`` of
        shape ``(n_residuals,)``.
    jacobian_fn : callable
        ``jacobian_fn(theta) -> (r, J)`` with ``J`` of shape ``(n_residuals, P)``.
    n_residuals : int or None
        ``M``, the number of residuals. ``None`` learns it from the first
        NumPy-level call of :meth:`residuals` or :meth:`jacobian`, which must then
        come before the object is called from JAX.
    cache_size : int, optional
        How many recent residual vectors are kept, keyed on the bytes of
        ``theta``, so that asking for the residuals at a ``theta`` that was just
        rendered (for instance by ``jacobian_fn``) does not render again. Only the
        latest Jacobian is kept. (Default: 4)

    Attributes
    ----------
    n_renders : int
        Calls of ``residual_fn`` so far.
    n_jacobians : int
        Calls of ``jacobian_fn`` so far.
    best : _Evaluation or None
        The evaluation with the lowest loss ``0.5 * sum(r**2)`` so far, whether
        it came from ``residual_fn`` or ``jacobian_fn``; non-finite losses never
        count as best.
    """

    def __init__(
        self,
        residual_fn: ResidualFn,
        jacobian_fn: JacobianFn,
        n_residuals: int | None,
        *,
        cache_size: int = 4,
    ):
        if cache_size < 1:
            raise ValueError(
                f"JaxResidual(): cache_size must be at least 1, got {cache_size}"
            )
        self.residual_fn = residual_fn
        self.jacobian_fn = jacobian_fn
        self.n_residuals = n_residuals
        self.n_renders = 0
        self.n_jacobians = 0
        self.best: _Evaluation | None = None
        self._cache_size = cache_size
        self._residual_cache: collections.OrderedDict[bytes, np.ndarray] = (
            collections.OrderedDict()
        )
        self._jacobian_cache: tuple[bytes, np.ndarray, np.ndarray] | None = None

        self._fn = jax.custom_jvp(self._jax_primal)
        self._fn.defjvp(self._jax_jvp)

    def __call__(self, theta: jax.Array) -> jax.Array:
        return self._fn(theta)

    def reset(self, residual_fn: ResidualFn, jacobian_fn: JacobianFn) -> None:
        """Point this object at another problem of the same shape: a step
        compiled around it then serves that problem too (see :func:`solve`)."""
        self.residual_fn, self.jacobian_fn = residual_fn, jacobian_fn
        self.n_renders = self.n_jacobians = 0
        self.best = None
        self._residual_cache.clear()
        self._jacobian_cache = None

    # ---- NumPy level: counting, caching, best so far ----

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        """Return the residuals at ``theta``, rendering only on a cache miss."""
        theta = np.ascontiguousarray(theta, dtype=np.float64)
        key = theta.tobytes()
        if key in self._residual_cache:
            self._residual_cache.move_to_end(key)
            return self._residual_cache[key]
        self.n_renders += 1
        r = self._check_residuals(self.residual_fn(theta), "residual_fn")
        self._remember(theta, key, r, None)
        return r

    def jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the residuals and Jacobian at ``theta``, rendering on a miss."""
        theta = np.ascontiguousarray(theta, dtype=np.float64)
        key = theta.tobytes()
        if self._jacobian_cache is not None and self._jacobian_cache[0] == key:
            return self._jacobian_cache[1:]
        self.n_jacobians += 1
        r, jac = self.jacobian_fn(theta)
        r = self._check_residuals(r, "jacobian_fn")
        jac = np.asarray(jac, dtype=np.float64)
        if jac.shape != (r.size, theta.size):
            raise ValueError(
                f"jacobian_fn(): returned a Jacobian of shape {jac.shape}; "
                f"expected (n_residuals, n_params) = {(r.size, theta.size)}"
            )
        self._jacobian_cache = (key, r, jac)
        self._remember(theta, key, r, jac)
        return r, jac

    def _check_residuals(self, r: np.ndarray, name: str) -> np.ndarray:
        r = np.asarray(r, dtype=np.float64)
        if self.n_residuals is None and r.ndim == 1:
            self.n_residuals = r.size
        if r.shape != (self.n_residuals,):
            raise ValueError(
                f"{name}(): returned residuals of shape {r.shape}; expected "
                f"({self.n_residuals},)"
            )
        return r

    def _remember(
        self, theta: np.ndarray, key: bytes, r: np.ndarray, jac: np.ndarray | None
    ) -> None:
        self._residual_cache[key] = r
        self._residual_cache.move_to_end(key)
        while len(self._residual_cache) > self._cache_size:
            self._residual_cache.popitem(last=False)
        loss = _loss(r)
        if np.isfinite(loss) and (self.best is None or loss < self.best.loss):
            self.best = _Evaluation(theta.copy(), r, jac, loss)

    # ---- JAX level ----

    def _structs(self, theta: jax.Array):
        if self.n_residuals is None:
            raise ValueError(
                "JaxResidual(): n_residuals is unknown; pass it, or call "
                ".residuals(theta) or .jacobian(theta) once before using JAX"
            )
        if theta.ndim != 1:
            raise ValueError(
                f"JaxResidual(): theta must be one-dimensional, got shape "
                f"{theta.shape}"
            )
        r = jax.ShapeDtypeStruct((self.n_residuals,), jnp.float64)
        jac = jax.ShapeDtypeStruct((self.n_residuals, theta.shape[0]), jnp.float64)
        return r, jac

    def _jax_primal(self, theta: jax.Array) -> jax.Array:
        r_struct, _ = self._structs(theta)
        return jax.pure_callback(
            self.residuals, r_struct, theta, vmap_method="sequential"
        )

    def _jax_jvp(self, primals, tangents):
        (theta,), (t,) = primals, tangents
        structs = self._structs(theta)
        # Depends on theta only, so linearisation keeps it out of the linear part.
        r, jac = jax.pure_callback(
            self.jacobian, structs, theta, vmap_method="sequential"
        )
        return r, jac @ t


def make_jax_residual(
    residual_fn: ResidualFn, jacobian_fn: JacobianFn, n_residuals: int
) -> JaxResidual:
    """Wrap a NumPy-level renderer as a differentiable JAX function.

    Parameters
    ----------
    residual_fn : callable
        ``residual_fn(theta) -> r``, ``theta`` of shape ``(P,)``, ``r`` of shape
        ``(n_residuals,)``.
    jacobian_fn : callable
        ``jacobian_fn(theta) -> (r, J)``, ``J`` of shape ``(n_residuals, P)``.
    n_residuals : int
        The number of residuals ``M``.

    Returns
    -------
    JaxResidual
        ``r(theta)`` usable under ``jax.jit``, ``jax.jvp``, ``jax.grad``,
        ``jax.jacfwd``/``jacrev`` and ``jax.vmap``, with call counters
        ``n_renders`` and ``n_jacobians``.
    """
    return JaxResidual(residual_fn, jacobian_fn, n_residuals)


@dataclasses.dataclass(frozen=True)
class SolveResult:
    """The outcome of :func:`solve`.

    Attributes
    ----------
    theta : ndarray of shape (P,)
        The best parameters evaluated (lowest loss).
    loss : float
        ``0.5 * sum(r**2)`` at ``theta``.
    steps : int
        Solver steps taken (accepted or not).
    converged : bool
        Whether the solver's own termination test passed.
    reason : str
        ``"converged"``, ``"time limit"``, :func:`step_cap` (the phase's step
        cap was reached first), or optimistix's message for a failed solve.
    trace : list of dict
        One ``{"time_s", "step", "loss"}`` per step: seconds since :func:`solve`
        started (the first step includes JIT compilation), the step number from 1,
        and the lowest loss evaluated so far.
    n_renders : int
        Calls of ``residual_fn``.
    n_jacobians : int
        Calls of ``jacobian_fn``.
    residuals : ndarray of shape (M,)
        The residuals at ``theta``.
    jacobian : ndarray of shape (M, P) or None
        The Jacobian at ``theta``, when ``theta`` was evaluated by
        ``jacobian_fn`` (always, for the solvers here); ready for
        :func:`sandwich_uncertainty`.
    """

    theta: np.ndarray
    loss: float
    steps: int
    converged: bool
    reason: str
    trace: list[dict]
    n_renders: int
    n_jacobians: int
    residuals: np.ndarray
    jacobian: np.ndarray | None


def step_cap(max_steps: int) -> str:
    """The stop reason of a solve that used all its steps: the phase's cap, not
    a failure (the fit keeps the lowest loss it reached)."""
    return f"step cap reached ({max_steps} steps)"


def solve(
    residual_fn: ResidualFn,
    jacobian_fn: JacobianFn,
    theta0: np.ndarray,
    *,
    solver: str = "lm",
    rtol: float = 1e-6,
    atol: float = 1e-9,
    max_steps: int = 100,
    time_limit: float | None = None,
    callback: Callable[[int, float, np.ndarray], None] | None = None,
    stall: tuple[int, float] | None = None,
    x_scale: str | None = None,
    reduce: bool = False,
) -> SolveResult:
    """Minimise ``0.5 * sum(residual_fn(theta)**2)`` with an optimistix solver.

    The solver's ``init``/``step``/``terminate`` are driven from a Python loop
    (one jitted step per iteration) rather than by ``optimistix.least_squares``,
    whose loop is a single ``jax.lax.while_loop``; that is what makes the trace,
    the progress callback and the time limit possible. Each step evaluates the
    renderer once, through ``jacobian_fn``. The residuals are evaluated once
    before the loop, by ``jacobian_fn`` at ``theta0``, to learn ``M``; the first
    step reuses that evaluation.

    Parameters
    ----------
    residual_fn : callable
        ``residual_fn(theta) -> r``, the weighted residuals, shape ``(M,)``.
    jacobian_fn : callable
        ``jacobian_fn(theta) -> (r, J)``, ``J`` of shape ``(M, P)``.
    theta0 : array_like of shape (P,)
        The starting point, in unconstrained parameters.
    solver : {"lm", "gn", "dogleg", "bfgs"}, optional
        ``optimistix.LevenbergMarquardt`` (with its trust region grown at
        ``LM_GROW_RATIO``), ``GaussNewton`` or ``Dogleg`` (both with an SVD
        linear solve, which tolerates a parameter clipped to a bound), or
        ``BFGS`` on the loss. Gauss-Newton and Dogleg take the fewest steps on
        well-posed problems; Levenberg-Marquardt is the most robust, since its
        damping keeps a step from throwing a parameter far past a bound of
        :func:`sigmoid`, where it would stay. BFGS needs many more steps.
        (Default: "lm")
    rtol, atol : float, optional
        optimistix's tolerances: stop when both the step in ``theta`` and the
        change in residuals (the loss, for BFGS) are below
        ``atol + rtol * |value|``. (Default: 1e-6, 1e-9)
    max_steps : int, optional
        The most solver steps to take. (Default: 100)
    time_limit : float or None, optional
        Seconds after which to stop, checked after each step; the best point so
        far is returned. ``None`` means no limit. (Default: None)
    callback : callable or None, optional
        ``callback(step, loss, theta)`` after each step, with the lowest loss so
        far and its ``theta``, e.g. for a progress bar.
    stall : (int, float) or None, optional
        ``(k, rtol)``: also stop, as converged, when the lowest loss has fallen by
        less than ``rtol`` (relative) over the last ``k`` steps: for objectives
        with sampling noise, where optimistix's own test asks for more
        precision than the noise allows. ``None`` turns this off. (Default: None)
    x_scale : {"jac", None}, optional
        ``"jac"`` solves in ``theta`` scaled by the column norms of the Jacobian
        at ``theta0`` (as scipy's ``least_squares(x_scale="jac")``); results are
        returned in ``theta``. (Default: None)
    reduce : bool, optional
        Hand the solver the QR-reduced problem: ``(Q^T r, |r - Q Q^T r|)`` and
        ``(R; 0)`` for ``J = Q R``, ``P + 1`` residuals instead of ``M``. It has
        the same loss, gradient ``J^T r`` and Gauss-Newton matrix ``J^T J`` at
        every point, so Gauss-Newton and Levenberg-Marquardt take the same
        steps, but the solver's own linear algebra no longer grows with the
        number of pixels, and one compiled step serves every problem with
        ``P`` parameters. Each evaluation then needs the Jacobian. The
        returned ``residuals`` and ``jacobian`` are the reduced ones.
        (Default: False)

    Returns
    -------
    SolveResult
        The best point evaluated, the per-step trace and the call counts.
    """
    theta0 = np.asarray(theta0, dtype=np.float64)
    if theta0.ndim != 1 or not np.all(np.isfinite(theta0)):
        raise ValueError(
            f"solve(): theta0 must be a finite one-dimensional array, got {theta0!r}"
        )
    if max_steps < 1:
        raise ValueError(f"solve(): max_steps must be at least 1, got {max_steps}")

    start = time.perf_counter()
    if reduce:
        jacobian_fn = _qr_reduced(jacobian_fn)
        residual_fn = lambda theta: jacobian_fn(theta)[0]  # noqa: E731
    r0, jac0 = jacobian_fn(theta0)
    r0, jac0 = np.asarray(r0, dtype=np.float64), np.asarray(jac0, dtype=np.float64)
    if not np.all(np.isfinite(r0)):
        raise ValueError("solve(): the residuals at theta0 are not all finite")
    scale = _column_scale(jac0) if x_scale == "jac" else np.ones(theta0.size)
    y0 = theta0 * scale

    def scaled_residuals(y):
        return residual_fn(y / scale)

    def scaled_jacobian(y):
        if np.array_equal(y, y0):  # the start, evaluated above
            return r0, jac0 / scale
        r, jac = jacobian_fn(y / scale)
        return r, np.asarray(jac) / scale

    cached = _compiled_step(solver, rtol, atol, theta0.size, r0.size)
    residual, fn = cached.residual, cached.fn
    residual.reset(scaled_residuals, scaled_jacobian)
    residual.jacobian(y0)
    optimiser = cached.optimiser
    y = jnp.asarray(y0)
    state = optimiser.init(fn, y, None, {}, cached.f_struct, None, frozenset())
    dynamic, static = eqx.partition(state, eqx.is_array)
    if cached.step is None:
        cached.step = _make_step(optimiser, fn, static)
    step = cached.step

    trace = []
    converged = False
    reason = step_cap(max_steps)
    for n in range(1, max_steps + 1):
        y, dynamic, terminate, result = step(y, dynamic)
        best = residual.best
        elapsed = time.perf_counter() - start
        trace.append({"time_s": elapsed, "step": n, "loss": best.loss})
        if callback is not None:
            callback(n, best.loss, best.theta / scale)
        if result != optx.RESULTS.successful:
            reason = optx.RESULTS[result]
            break
        if terminate:
            converged = True
            reason = "converged"
            break
        if stall is not None and n > stall[0]:
            earlier = trace[-1 - stall[0]]["loss"]
            if earlier - best.loss <= stall[1] * earlier:
                converged = True
                reason = "converged (stalled)"
                break
        if time_limit is not None and elapsed >= time_limit:
            reason = "time limit"
            break

    best = residual.best
    return SolveResult(
        theta=best.theta / scale,
        loss=best.loss,
        steps=n,
        converged=converged,
        reason=reason,
        trace=trace,
        n_renders=residual.n_renders,
        n_jacobians=residual.n_jacobians,
        residuals=best.residuals,
        jacobian=None if best.jacobian is None else best.jacobian * scale,
    )


def _qr_reduced(jacobian_fn: JacobianFn) -> JacobianFn:
    """``jacobian_fn`` reduced by the QR decomposition of its Jacobian (see
    :func:`solve`'s ``reduce``); remembers its last evaluation."""
    last: list = []

    def reduced(theta):
        theta = np.asarray(theta, dtype=np.float64)
        if last and np.array_equal(last[0], theta):
            return last[1]
        r, jac = jacobian_fn(theta)
        r, jac = np.asarray(r, dtype=np.float64), np.asarray(jac, dtype=np.float64)
        n = jac.shape[1]
        if r.size > n:
            # R of [J | r] is [[R, Q^T r], [0, +-|r - Q Q^T r|]]: Q is never
            # formed (a third of the time of np.linalg.qr's reduced mode), and
            # the rest comes directly, not by a subtraction of squares.
            augmented = np.linalg.qr(np.column_stack([jac, r]), mode="r")
            upper, along, rest = augmented[:n, :n], augmented[:n, n], abs(float(augmented[n, n]))
        else:
            q, upper = np.linalg.qr(jac)
            along = q.T @ r
            rest = float(np.linalg.norm(r - q @ along))
        out = (np.append(along, rest), np.vstack([upper, np.zeros((1, n))]))
        last[:] = [theta.copy(), out]
        return out

    return reduced


def _column_scale(jac: np.ndarray) -> np.ndarray:
    """Moré's scaling: the solver sees ``theta`` times the column norms of the
    first Jacobian, so ``J^T J`` has a unit diagonal and Levenberg-Marquardt's
    initial damping is on the scale of every parameter (unscaled, a faint
    parameter creeps by tiny gradient steps). The floor keeps a barely visible
    parameter from being magnified into wild steps."""
    norms = np.linalg.norm(jac, axis=0)
    return np.maximum(norms, 1e-2 * max(float(norms.max(initial=0.0)), 1e-30))


@dataclasses.dataclass
class _CompiledStep:
    optimiser: object
    residual: JaxResidual
    fn: Callable
    f_struct: object
    step: Callable | None


#: One compiled solver step per (solver, tolerances, parameters, residuals):
#: a fit solves many problems of the same shape, and compiling a step costs
#: about 0.3 s. Each entry's ``residual`` is re-pointed at the problem at hand.
_STEPS: dict[tuple, _CompiledStep] = {}


def is_compiled(solver: str, rtol: float, atol: float, n_params: int, n_residuals: int) -> bool:
    """Whether a solve of this shape finds its step compiled (no first-step
    compilation, which costs seconds)."""
    entry = _STEPS.get((solver, rtol, atol, n_params, n_residuals))
    return entry is not None and entry.step is not None


def _compiled_step(solver: str, rtol: float, atol: float, n_params: int, n_residuals: int) -> _CompiledStep:
    key = (solver, rtol, atol, n_params, n_residuals)
    if key in _STEPS:
        return _STEPS[key]
    optimiser = _make_solver(solver, rtol, atol)
    residual = JaxResidual(lambda t: None, lambda t: None, n_residuals=n_residuals)
    if isinstance(optimiser, optx.AbstractMinimiser):

        def fn(theta, args):
            r = residual(theta)
            return 0.5 * jnp.dot(r, r), None

        f_struct = jax.ShapeDtypeStruct((), jnp.float64)
    else:

        def fn(theta, args):
            return residual(theta), None

        f_struct = jax.ShapeDtypeStruct((n_residuals,), jnp.float64)
    _STEPS[key] = _CompiledStep(optimiser, residual, fn, f_struct, None)
    return _STEPS[key]


def warm_up(solver: str, rtol: float, atol: float, n_params: int) -> None:
    """Compile the step of a QR-reduced solve (``reduce=True``) with
    ``n_params`` parameters, on a small linear problem: a fit knows its
    parameter count before its search, and can compile (seconds of tracing and
    XLA) while the search renders. Not thread-safe with a solve of the same
    shape: wait for it before solving."""
    if is_compiled(solver, rtol, atol, n_params, n_params + 1):
        return
    rows = np.vstack([np.eye(n_params), np.ones((1, n_params))])
    target = np.arange(n_params + 1, dtype=np.float64)
    solve(lambda t: rows @ t - target, lambda t: (rows @ t - target, rows), np.zeros(n_params),
          solver=solver, rtol=rtol, atol=atol, max_steps=1, reduce=True)


def _make_step(optimiser, fn, static) -> Callable:
    """One solver step, jitted. As optimistix's own loop does, only the array
    part of the state is an argument; the static part (functions, shapes) is
    the same for every problem of one shape, so it is closed over."""

    @eqx.filter_jit
    def step(y, dynamic):
        state = eqx.combine(dynamic, static)
        y, state, _ = optimiser.step(fn, y, None, {}, state, frozenset())
        terminate, result = optimiser.terminate(fn, y, None, {}, state, frozenset())
        finite = jnp.all(jnp.isfinite(y))
        result = optx.RESULTS.where(finite, result, optx.RESULTS.nonfinite)
        return y, eqx.filter(state, eqx.is_array), terminate, result

    return step


# ---- Uncertainty ----


def sandwich_uncertainty(jacobian: np.ndarray, residuals: np.ndarray, clusters: np.ndarray) -> np.ndarray:
    """Standard errors from the cluster-robust ("sandwich") covariance.

    ``H^+ B H^+`` with ``H = J.T @ J`` and ``B = sum_c g_c g_c^T``, where
    ``g_c = J_c.T @ r_c`` sums over the residuals of cluster ``c`` (Liang and
    Zeger 1986), times ``C / (C - 1)`` for ``C`` clusters. Unlike
    Gauss-Newton's ``s**2 pinv(J.T @ J)`` it does not assume that every residual
    has the same variance, nor that residuals are independent: only that
    clusters are. A fit's residuals are mostly smooth model error, larger in
    highlights than in the body and alike over neighbouring pixels, so a
    cluster is a block of pixels. A parameter along a direction of zero
    singular value gets ``inf``.

    Parameters
    ----------
    jacobian : ndarray of shape (M, P)
    residuals : ndarray of shape (M,)
    clusters : int ndarray of shape (M,)
        Each residual's cluster; ``np.arange(M)`` gives the
        heteroscedasticity-consistent estimate (HC0).
    """
    jacobian = np.asarray(jacobian, dtype=np.float64)
    residuals = np.asarray(residuals, dtype=np.float64)
    m, p = jacobian.shape
    if residuals.shape != (m,) or np.shape(clusters) != (m,):
        raise ValueError(
            f"sandwich_uncertainty(): residuals {residuals.shape} and clusters {np.shape(clusters)} "
            f"must match a Jacobian of shape {jacobian.shape}"
        )
    _, index = np.unique(clusters, return_inverse=True)
    n_clusters = int(index.max()) + 1 if m else 0
    if n_clusters < 2:
        raise ValueError("sandwich_uncertainty(): needs at least two clusters")
    scores = np.stack([np.bincount(index, jacobian[:, j] * residuals, n_clusters) for j in range(p)], axis=1)
    _, sv, vt = np.linalg.svd(jacobian, full_matrices=m < p)
    sv = np.concatenate([sv, np.zeros(vt.shape[0] - sv.size)])
    kept = sv > max(m, p) * np.finfo(np.float64).eps * max(float(sv[0]) if sv.size else 0.0, 1e-300)
    bread = (vt[kept].T / sv[kept] ** 2) @ vt[kept]
    cov = bread @ (scores.T @ scores) @ bread * (n_clusters / (n_clusters - 1))
    sigma = np.sqrt(np.maximum(np.diag(cov), 0.0))
    null = np.sum(vt[~kept] ** 2, axis=0) > 1e-12
    return np.where(null, np.inf, sigma)


def _xp(*arrays):
    """JAX for JAX inputs (arrays and tracers), NumPy otherwise."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def _expit(xp, theta):
    # The tanh form neither overflows nor warns for large |theta|.
    return 0.5 * (1.0 + xp.tanh(0.5 * theta))


def logit(x, lo=0.0, hi=1.0, margin=INTERVAL_MARGIN):
    """Map values in ``[lo, hi]`` to unconstrained ``theta`` (inverse of sigmoid).

    The logistic curve is stretched so that its values ``m`` and ``1 - m``
    (``m = margin``) fall exactly on ``lo`` and ``hi``:
    ``theta = log(s / (1 - s))`` with ``s = m + (1 - 2m) (x - lo) / (hi - lo)``.
    The bounds therefore map to finite values, ``theta = -/+ 4.595`` for the
    default margin, and :func:`sigmoid` reaches them at a finite ``theta`` with
    a nonzero slope, so a fit whose answer lies on a bound (a metallic of 0)
    converges there instead of running ``theta`` off to infinity, as it does
    with a plain logistic. Values outside ``[lo, hi]`` are clipped first.

    Parameters
    ----------
    x : array_like
        Physical values (NumPy or JAX; the result is of the same kind).
    lo, hi : float or array_like, optional
        The bounds, broadcast against ``x``. (Default: 0, 1)
    margin : float, optional
        ``m`` above; use the same value in :func:`sigmoid` and
        :func:`sigmoid_derivative`. (Default: ``INTERVAL_MARGIN``, 0.01)

    Returns
    -------
    array
        ``theta``, finite everywhere.
    """
    xp = _xp(x, lo, hi)
    u = xp.clip((x - lo) / (hi - lo), 0.0, 1.0)
    s = margin + (1.0 - 2.0 * margin) * u
    return xp.log(s) - xp.log1p(-s)


def sigmoid(theta, lo=0.0, hi=1.0, margin=INTERVAL_MARGIN):
    """Map unconstrained ``theta`` into ``[lo, hi]`` (inverse of :func:`logit`).

    ``x = lo + (hi - lo) * clip((expit(theta) - m) / (1 - 2m), 0, 1)`` with
    ``m = margin``. Beyond ``logit``'s image of the bounds the value stays on
    the bound, so the renderer never sees a value outside the range; there the
    derivative is zero, and a parameter that a solver throws that far stays on
    the bound.

    Parameters
    ----------
    theta : array_like
        Unconstrained values (NumPy or JAX).
    lo, hi : float or array_like, optional
        The bounds, broadcast against ``theta``. (Default: 0, 1)
    margin : float, optional
        As in :func:`logit`. (Default: ``INTERVAL_MARGIN``, 0.01)

    Returns
    -------
    array
        Physical values in ``[lo, hi]``.
    """
    xp = _xp(theta, lo, hi)
    u = (_expit(xp, theta) - margin) / (1.0 - 2.0 * margin)
    return lo + (hi - lo) * xp.clip(u, 0.0, 1.0)


def sigmoid_derivative(theta, lo=0.0, hi=1.0, margin=INTERVAL_MARGIN):
    """The derivative of :func:`sigmoid` with respect to ``theta``.

    Zero where :func:`sigmoid` is clipped to a bound.
    """
    xp = _xp(theta, lo, hi)
    e = _expit(xp, theta)
    inside = (e >= margin) & (e <= 1.0 - margin)
    slope = (hi - lo) * e * (1.0 - e) / (1.0 - 2.0 * margin)
    return xp.where(inside, slope, 0.0)


def log_positive(x, lo=0.0, floor=1e-12):
    """Map values above ``lo`` to unconstrained ``theta = log(x - lo)``.

    Parameters
    ----------
    x : array_like
        Physical values (NumPy or JAX), e.g. a luminance or ``IOR - 1``.
    lo : float or array_like, optional
        The lower bound. (Default: 0)
    floor : float, optional
        ``x - lo`` is raised to at least ``floor`` so that ``x = lo`` maps to a
        finite ``theta`` (``log(1e-12) = -27.6``); :func:`exp_positive` returns
        ``lo + floor`` there. (Default: 1e-12)

    Returns
    -------
    array
        ``theta``, finite everywhere.
    """
    xp = _xp(x, lo)
    return xp.log(xp.maximum(x - lo, floor))


def exp_positive(theta, lo=0.0):
    """Map unconstrained ``theta`` to ``lo + exp(theta)`` (inverse of log_positive)."""
    xp = _xp(theta, lo)
    return lo + xp.exp(theta)


def exp_positive_derivative(theta):
    """The derivative of :func:`exp_positive` with respect to ``theta``."""
    return _xp(theta).exp(theta)
