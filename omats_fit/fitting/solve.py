"""Renderer-agnostic nonlinear least squares over a NumPy black box.

The renderer is seen only through one NumPy-level callable of the unconstrained
parameters ``theta`` (float64, shape ``(P,)``): ``jacobian_fn(theta) -> (r, J)``,
the weighted residuals, shape ``(M,)``, and their Jacobian, shape ``(M, P)``,
computed together because a renderer gets both in one go.

:func:`solve` runs an optimistix solver on it one step at a time, so that it can
keep a trace, report progress and stop at a time limit. Every optimistix step
evaluates its function once, at the point the previous step chose
(``state.y_eval``), and linearises it there. So the renderer is called in
NumPy before each step, at that point, and the step is handed the affine model
``r + J (theta - y_eval)``, which has the renderer's value and Jacobian there.
The compiled step then holds no call back into Python: it is pure JAX, one
per problem shape, which JAX's persistent compilation cache keeps across
processes (it keeps nothing that holds a host callback), and which
:mod:`omats_fit.fitting.steps` exports and stores, so that a later process neither
traces it nor imports optimistix. Losses are
``0.5 * sum(r**2)`` throughout, as in optimistix. The module also holds the
cluster-robust uncertainty estimate; the transforms between bounded physical
parameters and ``theta`` are in :mod:`omats_fit.fitting.transforms`.

A solve runs JAX in float64: it applies :func:`omats_fit.common.config.apply_jax_settings`
first (importing this module changes no setting).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

from ..common.config import apply_jax_settings
from ..common.constants import SOLVER_NAMES
from .steps import is_ready, steps_for

JacobianFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def _loss(r: np.ndarray) -> float:
    # A wild trial step may overflow; an infinite loss is simply never the best.
    with np.errstate(over="ignore"):
        return 0.5 * float(np.dot(r, r))


@dataclasses.dataclass
class _Evaluation:
    theta: np.ndarray
    residuals: np.ndarray
    jacobian: np.ndarray
    loss: float


class _Evaluations:
    """The renderer as a solve sees it: ``jacobian_fn`` checked, counted, its
    latest evaluation kept (a step may ask again for the point it was given),
    and the lowest finite loss remembered."""

    def __init__(self, jacobian_fn: JacobianFn, n_params: int):
        self.jacobian_fn = jacobian_fn
        self.n_params = n_params
        self.n_residuals: int | None = None
        self.count = 0
        self.best: _Evaluation | None = None
        self._latest: tuple[bytes, np.ndarray, np.ndarray] | None = None

    def __call__(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        theta = np.ascontiguousarray(theta, dtype=np.float64)
        key = theta.tobytes()
        if self._latest is not None and self._latest[0] == key:
            return self._latest[1:]
        self.count += 1
        r, jac = _checked(*self.jacobian_fn(theta), self.n_params, self.n_residuals)
        self.n_residuals = r.size
        self._latest = (key, r, jac)
        loss = _loss(r)
        if np.isfinite(loss) and (self.best is None or loss < self.best.loss):
            self.best = _Evaluation(theta.copy(), r, jac, loss)
        return r, jac


def _checked(r, jac, n_params: int, n_residuals: int | None) -> tuple[np.ndarray, np.ndarray]:
    """A renderer's ``(r, J)`` as float64 arrays, or an error naming what is wrong."""
    r, jac = np.asarray(r, dtype=np.float64), np.asarray(jac, dtype=np.float64)
    if r.ndim != 1 or (n_residuals is not None and r.size != n_residuals):
        raise ValueError(
            f"jacobian_fn(): returned residuals of shape {r.shape}; expected ({n_residuals or 'n_residuals'},)"
        )
    if jac.shape != (r.size, n_params):
        raise ValueError(
            f"jacobian_fn(): returned a Jacobian of shape {jac.shape}; expected (n_residuals, n_params) = "
            f"{(r.size, n_params)}"
        )
    return r, jac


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
        ``"converged"`` (optimistix's own test; ``"converged (relative
        offset)"`` and ``"converged (stalled)"`` for ``offset`` and ``stall``),
        ``"time limit"``, :func:`step_cap` (the phase's step cap was reached
        first), or optimistix's message for a failed solve.
    trace : list of dict
        One ``{"time_s", "step", "loss"}`` per step: seconds since :func:`solve`
        started (the first step includes JIT compilation), the step number from 1,
        and the lowest loss evaluated so far.
    n_renders : int
        Renders of the residuals alone (by the Adam solver of ``_adam``; the
        solvers here render only with the Jacobian, so 0).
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
    offset: float | None = None,
    decided: Callable[[float, float], bool] | None = None,
) -> SolveResult:
    """Minimise ``0.5 * sum(r(theta)**2)`` with an optimistix solver.

    The solver's ``init``/``step``/``terminate`` are driven from a Python loop
    (one jitted step per iteration) rather than by ``optimistix.least_squares``,
    whose loop is a single ``jax.lax.while_loop``; that is what makes the trace,
    the progress callback and the time limit possible. Each step evaluates the
    renderer once, through ``jacobian_fn``, at the point the step will
    evaluate (``state.y_eval``), and is handed its affine model there (see the
    module docstring): the same steps as optimistix's own loop on a JAX
    function, with no host callback in the compiled step. The residuals are
    evaluated once before the loop, at ``theta0``, to learn ``M``; the first
    step reuses that evaluation.

    Parameters
    ----------
    jacobian_fn : callable
        ``jacobian_fn(theta) -> (r, J)``: the weighted residuals, shape
        ``(M,)``, and their Jacobian, shape ``(M, P)``.
    theta0 : array_like of shape (P,)
        The starting point, in unconstrained parameters.
    solver : {"lm", "gn", "dogleg", "bfgs"}, optional
        ``optimistix.LevenbergMarquardt`` (with its trust region grown at
        ``_steps.LM_GROW_RATIO``), ``GaussNewton`` or ``Dogleg`` (both with an SVD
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
    offset : float or None, optional
        Also stop, as converged, when :func:`relative_offset` at the best
        point is below this: the Gauss-Newton step still to go is that
        fraction of the parameters' statistical uncertainty, and further
        steps cannot move the answer by anything the data resolve (Bates and
        Watts 1981, R's ``nls``). Needs ``reduce``. ``None`` turns this off.
        (Default: None)
    decided : callable or None, optional
        ``decided(loss, predicted)`` after each step, with the lowest loss so
        far and the decrease a full Gauss-Newton step from there would bring
        (``0.5 |Q^T r|^2``); stop when it returns True. For solves that only
        answer a question ("is the loss without this lobe 2 % higher?"):
        they can stop once the answer is known. Needs ``reduce``.
        (Default: None)

    Returns
    -------
    SolveResult
        The best point evaluated, the per-step trace and the call counts.
    """
    apply_jax_settings()  # float64 and the compilation cache, for a library caller that did not configure()
    theta0 = np.asarray(theta0, dtype=np.float64)
    if theta0.ndim != 1 or not np.all(np.isfinite(theta0)):
        raise ValueError(
            f"solve(): theta0 must be a finite one-dimensional array, got {theta0!r}"
        )
    if max_steps < 1:
        raise ValueError(f"solve(): max_steps must be at least 1, got {max_steps}")
    if solver not in SOLVER_NAMES:
        raise ValueError(f"solve(): unknown solver {solver!r}; expected one of " + ", ".join(map(repr, SOLVER_NAMES)))

    if offset is not None and not reduce:
        raise ValueError("solve(): offset needs reduce=True (it reads the QR-reduced residuals)")
    if decided is not None and not reduce:
        raise ValueError("solve(): decided needs reduce=True (it reads the QR-reduced residuals)")

    start = time.perf_counter()
    if reduce:
        jacobian_fn = reduced = _QRReduced(jacobian_fn)
    r0, jac0 = _checked(*jacobian_fn(theta0), theta0.size, None)
    if not np.all(np.isfinite(r0)):
        raise ValueError("solve(): the residuals at theta0 are not all finite")
    scale = _column_scale(jac0) if x_scale == "jac" else np.ones(theta0.size)
    y0 = theta0 * scale

    def scaled_jacobian(y):
        if np.array_equal(y, y0):  # the start, evaluated above
            return r0, jac0 / scale
        r, jac = jacobian_fn(y / scale)
        return r, np.asarray(jac) / scale

    evaluate = _Evaluations(scaled_jacobian, theta0.size)
    steps = steps_for(solver, rtol, atol, theta0.size, r0.size)
    y, at = jnp.asarray(y0), y0
    state = steps.init(y, *evaluate(at), at)

    trace = []
    converged = False
    reason = step_cap(max_steps)
    for n in range(1, max_steps + 1):
        y, state, following, terminate, code = steps.step(y, state, *evaluate(at), at)
        at = np.asarray(following)  # the point the next step evaluates
        best = evaluate.best
        elapsed = time.perf_counter() - start
        trace.append({"time_s": elapsed, "step": n, "loss": best.loss})
        if callback is not None:
            callback(n, best.loss, best.theta / scale)
        if int(code) != 0:
            reason = steps.messages.get(int(code), f"optimistix result {int(code)}")
            break
        if terminate:
            converged = True
            reason = "converged"
            break
        if offset is not None and relative_offset(best.residuals, best.jacobian, reduced.n_residuals) < offset:
            converged = True
            reason = "converged (relative offset)"
            break
        if decided is not None and decided(best.loss, 0.5 * float(best.residuals[:-1] @ best.residuals[:-1])):
            converged = True
            reason = "converged (decided)"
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

    best = evaluate.best
    return SolveResult(
        theta=best.theta / scale,
        loss=best.loss,
        steps=n,
        converged=converged,
        reason=reason,
        trace=trace,
        n_renders=0,
        n_jacobians=evaluate.count,
        residuals=best.residuals,
        jacobian=best.jacobian * scale,
    )


class _QRReduced:
    """``jacobian_fn`` reduced by the QR decomposition of its Jacobian (see
    :func:`solve`'s ``reduce``), remembering how many residuals it had before
    (``n_residuals``). It keeps no evaluation: ``solve`` keeps its latest."""

    def __init__(self, jacobian_fn: JacobianFn):
        self.jacobian_fn = jacobian_fn
        self.n_residuals = 0

    def __call__(self, theta):
        r, jac = self.jacobian_fn(np.asarray(theta, dtype=np.float64))
        r, jac = np.asarray(r, dtype=np.float64), np.asarray(jac, dtype=np.float64)
        self.n_residuals, n = r.size, jac.shape[1]
        if r.size > n:
            # R of [J | r] is [[R, Q^T r], [0, +-|r - Q Q^T r|]]: Q is never
            # formed (a third of the time of np.linalg.qr's reduced mode), and
            # the rest comes directly, not by a subtraction of squares. Zero
            # columns (held parameters) are left out of it and get zero rows.
            moving = np.flatnonzero(np.any(jac != 0.0, axis=0))
            k = moving.size
            augmented = np.linalg.qr(np.column_stack([jac[:, moving], r]), mode="r")
            upper, along = np.zeros((n, n)), np.zeros(n)
            upper[np.ix_(moving, moving)], along[moving] = augmented[:k, :k], augmented[:k, k]
            rest = abs(float(augmented[k, k]))
        else:
            q, upper = np.linalg.qr(jac)
            along = q.T @ r
            rest = float(np.linalg.norm(r - q @ along))
        return np.append(along, rest), np.vstack([upper, np.zeros((1, n))])


def relative_offset(residuals: np.ndarray, jacobian: np.ndarray, n_residuals: int) -> float:
    """Bates and Watts' relative offset of a QR-reduced point (``residuals``
    ``(Q^T r, rest)`` and ``jacobian`` ``(R; 0)``, as :func:`solve`'s ``reduce``
    makes them, of ``n_residuals`` residuals before the reduction).

    The part of ``r`` in the Jacobian's column space, per parameter, against
    the rest, per degree of freedom: the length of the Gauss-Newton step still
    to go, measured by the parameters' (Gauss-Newton) standard errors, over
    ``sqrt(p)``. It is 0 at a least-squares solution, however large the
    residuals. Columns the parameters do not move (held ones, or clipped at a
    bound) do not count. Infinite where the residuals outside that space are
    zero: an exact fit has no scale to measure a step by."""
    along, rest = residuals[:-1], float(residuals[-1])
    u, s, _ = np.linalg.svd(jacobian[:-1])
    rank = int(np.count_nonzero(s > 1e-10 * s[0])) if s.size and s[0] > 0 else 0
    if rank == 0:
        return 0.0  # nothing moves: nothing to go
    inside = u[:, :rank].T @ along
    outside = rest**2 + float(along @ along - inside @ inside)
    dof = n_residuals - rank
    if dof <= 0 or outside <= 0.0:
        return float("inf")
    return float(np.sqrt(inside @ inside / rank) / np.sqrt(outside / dof))


def _column_scale(jac: np.ndarray) -> np.ndarray:
    """Moré's scaling: the solver sees ``theta`` times the column norms of the
    first Jacobian, so ``J^T J`` has a unit diagonal and Levenberg-Marquardt's
    initial damping is on the scale of every parameter (unscaled, a faint
    parameter creeps by tiny gradient steps). The floor keeps a barely visible
    parameter from being magnified into wild steps."""
    norms = np.linalg.norm(jac, axis=0)
    return np.maximum(norms, 1e-2 * max(float(norms.max(initial=0.0)), 1e-30))


def warm_up(solver: str, rtol: float, atol: float, n_params: int) -> None:
    """Compile the step of a QR-reduced solve (``reduce=True``) with
    ``n_params`` parameters, on a small linear problem: a fit knows its
    parameter count before it reads the photos, and can compile (seconds of
    tracing and XLA; tenths from JAX's cache) meanwhile. Two steps: JAX compiles the step once for
    the state that ``init`` returns and once for the one a step returns (the
    second took 20-35 ms of a fit's second step). Not thread-safe with a
    solve of the same shape: wait for it before solving."""
    if is_ready(solver, rtol, atol, n_params, n_params + 1):
        return
    rows = np.vstack([np.eye(n_params), np.ones((1, n_params))])
    target = np.arange(n_params + 1, dtype=np.float64)
    solve(lambda t: (rows @ t - target, rows), np.zeros(n_params), solver=solver, rtol=rtol, atol=atol,
          max_steps=2, reduce=True)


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
