"""Tests for the renderer-agnostic least-squares layer (`omats_fit.fitting.solve`).

The "renderer" here is a NumPy black box with call counters, so the tests can
check how often the solver layer renders, not only what it returns.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from omats_fit.common import config as _config
from omats_fit.fitting import solve as _solve, steps as _steps, transforms as _transforms

SOLVERS = list(_solve.SOLVER_NAMES)
# BFGS only sees the loss and its gradient, so it converges far more slowly and
# its answer is the least precise of the four.
TOLERANCE = {"lm": 1e-6, "gn": 1e-6, "dogleg": 1e-6, "bfgs": 1e-4}


@pytest.fixture(autouse=True, scope="module")
def float64():
    """The tests' own JAX (optimistix's loop, autodiff) in float64, as a solve
    would set it: importing the package no longer does."""
    _config.configure()


class BlackBox:
    """A NumPy renderer stand-in that counts its calls.

    ``model(p)`` gives the prediction and ``model_jacobian(p)`` its Jacobian in
    the physical parameters ``p = to_physical(theta)``; ``derivative(theta)`` is
    ``dp/dtheta`` (elementwise).
    """

    def __init__(self, model, model_jacobian, target, to_physical, derivative):
        self.model = model
        self.model_jacobian = model_jacobian
        self.target = target
        self.to_physical = to_physical
        self.derivative = derivative
        self.n_residuals = 0
        self.n_jacobians = 0
        self.shapes = []
        self.evaluated = []  # (theta, loss) of every call

    def residual(self, theta):
        self.n_residuals += 1
        self.shapes.append(np.shape(theta))
        r = self.model(self.to_physical(theta)) - self.target
        self.evaluated.append((np.array(theta), 0.5 * np.sum(r**2)))
        return r

    def jacobian(self, theta):
        self.n_jacobians += 1
        self.shapes.append(np.shape(theta))
        p = self.to_physical(theta)
        r = self.model(p) - self.target
        self.evaluated.append((np.array(theta), 0.5 * np.sum(r**2)))
        return r, self.model_jacobian(p) * self.derivative(theta)


# ---- y = a exp(-b x) + c, unconstrained ----

X_EXP = np.linspace(0.0, 2.0, 40)
TRUE_EXP = np.array([2.0, 1.3, 0.5])
THETA0_EXP = np.array([1.0, 1.0, 0.0])


def exp_model(p):
    a, b, c = p
    return a * np.exp(-b * X_EXP) + c


def exp_model_jacobian(p):
    a, b, _ = p
    e = np.exp(-b * X_EXP)
    return np.stack([e, -a * X_EXP * e, np.ones_like(X_EXP)], axis=1)


def exp_black_box():
    return BlackBox(
        exp_model,
        exp_model_jacobian,
        exp_model(TRUE_EXP),
        lambda theta: np.asarray(theta),
        np.ones_like,
    )


def exp_residual_jax(theta):
    """The same residuals, written in JAX, as the reference for autodiff."""
    a, b, c = theta
    return a * jnp.exp(-b * X_EXP) + c - exp_model(TRUE_EXP)


# ---- Five parameters: four in intervals (two on a bound), one positive ----

X_FIVE = np.linspace(-1.0, 1.0, 80)
LO = np.array([0.0, 0.0, 0.5, -1.0])
HI = np.array([1.0, 1.0, 3.0, 1.0])
INTERVAL = [0, 1, 2, 4]  # index 3 is positive (log/exp)
TRUE_FIVE = np.array([0.0, 0.6, 1.7, 0.4, 1.0])  # a on its lower bound, e on its upper
START_FIVE = np.array([0.5, 0.5, 1.75, 1.0, 0.0])


def to_physical(theta):
    theta = np.asarray(theta)
    p = np.empty(5)
    p[INTERVAL] = _transforms.sigmoid(theta[INTERVAL], LO, HI)
    p[3] = _transforms.exp_positive(theta[3])
    return p


def to_theta(p):
    theta = np.empty(5)
    theta[INTERVAL] = _transforms.logit(p[INTERVAL], LO, HI)
    theta[3] = _transforms.log_positive(p[3])
    return theta


def physical_derivative(theta):
    d = np.empty(5)
    d[INTERVAL] = _transforms.sigmoid_derivative(theta[INTERVAL], LO, HI)
    d[3] = _transforms.exp_positive_derivative(theta[3])
    return d


def five_model(p):
    a, b, c, d, e = p
    x = X_FIVE
    return a + b * np.sin(c * np.pi * x) + d * (1.5 * x**2 - 0.5) + e * x**3


def five_model_jacobian(p):
    _, b, c, _, _ = p
    x = X_FIVE
    return np.stack(
        [
            np.ones_like(x),
            np.sin(c * np.pi * x),
            b * np.pi * x * np.cos(c * np.pi * x),
            1.5 * x**2 - 0.5,
            x**3,
        ],
        axis=1,
    )


def five_black_box():
    return BlackBox(
        five_model,
        five_model_jacobian,
        five_model(TRUE_FIVE),
        to_physical,
        physical_derivative,
    )


# ---- The renderer seen by optimistix ----


@pytest.mark.parametrize("solver", SOLVERS)
def test_the_steps_are_optimistix_own_on_the_same_function(solver):
    """The affine model handed to each step (the renderer's value and Jacobian
    at the point the step evaluates) leads optimistix along the path its own
    loop takes on the JAX function: same steps, same answer, and the
    renderer called once per step."""
    # Tolerances well above rounding, and a noisy target, whose answer has a
    # loss above zero: else the last steps' termination tests compare
    # rounding errors (the paths agree to 1e-15 but end a few steps apart).
    rtol, atol = 1e-6, 1e-9
    box = exp_black_box()
    box.target = box.target + 0.01 * np.random.default_rng(0).standard_normal(X_EXP.size)
    reference = optx.least_squares(
        lambda theta, args: exp_residual_jax(theta) + exp_model(TRUE_EXP) - box.target,
        _steps.make_solver(solver, rtol, atol), jnp.asarray(THETA0_EXP), max_steps=300,
    )
    result = _solve.solve(box.jacobian, THETA0_EXP, solver=solver, rtol=rtol, atol=atol, max_steps=300)
    assert result.converged
    assert result.steps == int(reference.stats["num_steps"])
    np.testing.assert_allclose(result.theta, reference.value, rtol=1e-9, atol=1e-12)
    assert box.n_jacobians == result.n_jacobians == result.steps  # the first step reuses theta0's


@pytest.fixture
def step_store(tmp_path, monkeypatch):
    """An empty folder for stored steps, and none in this process."""
    monkeypatch.setattr(_steps, "_folder", lambda: str(tmp_path))
    monkeypatch.setattr(_steps, "_IN_PROCESS", {})
    return tmp_path / "omats-fit-steps"


def test_a_stored_step_takes_the_same_steps_without_tracing(step_store, monkeypatch):
    """A later process loads the exported steps and traces nothing (it needs
    no optimistix); they hold no callback into Python, which JAX's compilation
    cache would refuse to keep."""
    step_store.mkdir()
    (step_store / "lm-1e-06-1e-09-3x40-0123456789abcdef0123.npz").write_bytes(b"another version's")
    built = _solve.solve(exp_black_box().jacobian, THETA0_EXP, solver="lm")
    (stored,) = step_store.glob("lm-1e-06-1e-09-3x40-*.npz")  # and the other version's is gone
    with np.load(stored) as data:
        assert "callback" not in jax.export.deserialize(bytearray(data["step"].tobytes())).mlir_module()
    monkeypatch.setattr(_steps, "_IN_PROCESS", {})
    monkeypatch.setattr(_steps, "_build", lambda *key: pytest.fail("built again"))
    loaded = _solve.solve(exp_black_box().jacobian, THETA0_EXP, solver="lm")
    assert _steps.steps_for("lm", 1e-6, 1e-9, 3, 40).stored
    np.testing.assert_array_equal(loaded.theta, built.theta)
    assert loaded.steps == built.steps and loaded.reason == built.reason == "converged"


def test_a_damaged_stored_step_is_built_again(step_store, monkeypatch):
    built = _solve.solve(exp_black_box().jacobian, THETA0_EXP, solver="gn")
    (stored,) = step_store.glob("gn-1e-06-1e-09-3x40-*.npz")
    stored.write_bytes(b"not a step")
    monkeypatch.setattr(_steps, "_IN_PROCESS", {})
    again = _solve.solve(exp_black_box().jacobian, THETA0_EXP, solver="gn")
    np.testing.assert_array_equal(again.theta, built.theta)
    assert not _steps.steps_for("gn", 1e-6, 1e-9, 3, 40).stored
    assert _steps._load("gn", 1e-6, 1e-9, 3, 40) is not None  # replaced by a good one


def test_a_renderer_of_the_wrong_shape_is_named():
    with pytest.raises(ValueError, match=r"jacobian_fn\(\): returned a Jacobian of shape \(7, 2\); expected .*\(7, 3\)"):
        _solve.solve(lambda t: (np.zeros(7), np.zeros((7, 2))), np.zeros(3))
    sizes = iter([7, 5])  # theta0, then the second step's point (the first reuses theta0)

    def shrinking(theta):
        m = next(sizes)
        return np.full(m, float(theta.sum()) + 1.0), np.ones((m, 3))

    with pytest.raises(ValueError, match=r"jacobian_fn\(\): returned residuals of shape \(5,\); expected \(7,\)"):
        _solve.solve(shrinking, np.zeros(3), solver="gn")


# ---- solve ----


@pytest.mark.parametrize("solver", SOLVERS)
def test_solve_recovers_exponential(solver):
    box = exp_black_box()
    jacobians_after_step = []
    result = _solve.solve(
        box.jacobian,
        THETA0_EXP,
        solver=solver,
        rtol=1e-10,
        atol=1e-12,
        max_steps=200,
        callback=lambda step, loss, theta: jacobians_after_step.append(box.n_jacobians),
    )
    assert result.converged, result.reason
    assert result.reason == "converged"
    np.testing.assert_allclose(result.theta, TRUE_EXP, atol=TOLERANCE[solver])

    # One Jacobian per step: the probe at theta0 is reused by the first step.
    assert result.n_jacobians == box.n_jacobians <= result.steps + 1
    per_step = np.diff([1] + jacobians_after_step)
    assert per_step.max() == 1
    assert result.n_renders == box.n_residuals == 0
    assert len(jacobians_after_step) == result.steps


@pytest.mark.parametrize("solver", SOLVERS)
def test_solve_recovers_bounded_parameters_on_their_bounds(solver):
    box = five_black_box()
    result = _solve.solve(
        box.jacobian,
        to_theta(START_FIVE),
        solver=solver,
        rtol=1e-10,
        atol=1e-12,
        max_steps=300,
    )
    assert result.converged, result.reason
    physical = to_physical(result.theta)
    np.testing.assert_allclose(physical, TRUE_FIVE, atol=TOLERANCE[solver])
    assert np.all(physical[INTERVAL] >= LO) and np.all(physical[INTERVAL] <= HI)
    assert result.n_jacobians <= result.steps + 1


def test_trace_times_increase_and_end_at_the_reported_loss():
    box = five_black_box()
    result = _solve.solve(
        box.jacobian, to_theta(START_FIVE), rtol=1e-10, atol=1e-12
    )
    times = [entry["time_s"] for entry in result.trace]
    losses = [entry["loss"] for entry in result.trace]
    assert [entry["step"] for entry in result.trace] == list(
        range(1, result.steps + 1)
    )
    assert all(t1 >= t0 for t0, t1 in zip(times, times[1:]))
    assert all(l1 <= l0 for l0, l1 in zip(losses, losses[1:]))
    assert losses[-1] == result.loss
    assert result.loss == pytest.approx(0.5 * np.sum(result.residuals**2), rel=1e-15)
    np.testing.assert_array_equal(result.jacobian, box.jacobian(result.theta)[1])


def test_time_limit_stops_after_the_first_step_with_the_best_so_far():
    box = five_black_box()
    theta0 = to_theta(START_FIVE)
    result = _solve.solve(box.jacobian, theta0, time_limit=0.0)
    assert result.steps == 1
    assert result.reason == "time limit"
    assert not result.converged
    # The first step only evaluates theta0, so that is the best so far.
    np.testing.assert_array_equal(result.theta, theta0)
    r0 = box.residual(theta0)
    assert result.loss == pytest.approx(0.5 * np.sum(r0**2), rel=1e-15)


def test_stopping_early_returns_the_lowest_loss_evaluated():
    box = five_black_box()
    result = _solve.solve(
        box.jacobian, to_theta(START_FIVE), solver="gn", max_steps=3
    )
    assert (result.steps, result.reason) == (3, "step cap reached (3 steps)")
    thetas, losses = zip(*box.evaluated)
    best = int(np.argmin(losses))
    assert result.loss == losses[best]
    np.testing.assert_array_equal(result.theta, thetas[best])


def test_solve_rejects_bad_arguments():
    box = exp_black_box()
    with pytest.raises(ValueError, match="unknown solver 'adam'; expected one of"):
        _solve.solve(box.jacobian, THETA0_EXP, solver="adam")
    with pytest.raises(ValueError, match="one-dimensional"):
        _solve.solve(box.jacobian, THETA0_EXP[None, :])


# ---- Uncertainty ----


def linear_regression(rng, m=50, p=3):
    design = np.column_stack([np.ones(m), rng.normal(size=(m, p - 1))])
    y = design @ rng.normal(size=p) + 0.1 * rng.normal(size=m)
    beta, *_ = np.linalg.lstsq(design, y, rcond=None)
    return design, y, beta


def test_uncertainty_of_independent_residuals_is_white_s_estimator():
    """One residual per cluster: the heteroscedasticity-consistent (HC0)
    covariance (X^T X)^-1 X^T diag(r^2) X (X^T X)^-1, times m / (m - 1)."""
    rng = np.random.RandomState(0)
    design, y, beta = linear_regression(rng)
    residuals = design @ beta - y
    m = len(y)
    bread = np.linalg.inv(design.T @ design)
    expected = np.sqrt(np.diag(bread @ (design.T * residuals**2) @ design @ bread) * m / (m - 1))
    sigma = _solve.sandwich_uncertainty(design, residuals, np.arange(m))
    np.testing.assert_allclose(sigma, expected, rtol=1e-8)


def test_uncertainty_follows_correlated_residuals():
    """Residuals that share an offset within blocks of 25 (smooth model error)
    spread the estimates several times more than independent ones would: the
    clustered sandwich matches that spread (within 20 %), while treating every
    residual as independent falls short by half or more."""
    rng = np.random.RandomState(2)
    m, block = 2000, 25
    clusters = np.arange(m) // block
    x = np.column_stack([np.ones(m), np.linspace(-1, 1, m)])
    estimates, clustered, independent = [], [], []
    for _ in range(300):
        noise = 0.1 * rng.randn(m) + 0.3 * rng.randn(m // block)[clusters]
        beta, *_ = np.linalg.lstsq(x, noise, rcond=None)
        r = x @ beta - noise
        estimates.append(beta)
        clustered.append(_solve.sandwich_uncertainty(x, r, clusters))
        independent.append(_solve.sandwich_uncertainty(x, r, np.arange(m)))
    spread = np.std(estimates, axis=0)
    np.testing.assert_allclose(np.median(clustered, axis=0), spread, rtol=0.2)
    assert np.all(np.median(independent, axis=0) < 0.5 * spread)


def test_uncertainty_is_infinite_for_a_parameter_without_effect():
    rng = np.random.RandomState(1)
    design, y, beta = linear_regression(rng)
    residuals = design @ beta - y
    with_dead = np.column_stack([design[:, :1], np.zeros(len(y)), design[:, 1:]])
    clusters = np.arange(len(y)) // 4
    sigma = _solve.sandwich_uncertainty(with_dead, residuals, clusters)
    assert np.isinf(sigma[1])
    np.testing.assert_allclose(np.delete(sigma, 1), _solve.sandwich_uncertainty(design, residuals, clusters), rtol=1e-8)


def test_uncertainty_needs_two_clusters():
    with pytest.raises(ValueError, match="two clusters"):
        _solve.sandwich_uncertainty(np.eye(3), np.ones(3), np.zeros(3, int))


# ---- Transforms ----


@pytest.mark.parametrize("lo, hi", [(0.0, 1.0), (0.5, 3.0), (-1.0, 1.0)])
def test_interval_transform_round_trips_and_is_finite_on_the_bounds(lo, hi):
    x = np.concatenate([[lo, hi], np.linspace(lo, hi, 101)])
    theta = _transforms.logit(x, lo, hi)
    assert np.all(np.isfinite(theta))
    np.testing.assert_allclose(_transforms.sigmoid(theta, lo, hi), x, atol=1e-14 * (hi - lo))
    assert _transforms.sigmoid(theta[0], lo, hi) == pytest.approx(lo, abs=1e-15)
    assert _transforms.sigmoid(theta[1], lo, hi) == pytest.approx(hi, abs=1e-15)


def test_sigmoid_never_leaves_its_interval():
    theta = np.array([-1e6, -50.0, -5.0, 0.0, 5.0, 50.0, 1e6])
    with np.errstate(all="raise"):
        x = _transforms.sigmoid(theta, 0.5, 3.0)
        d = _transforms.sigmoid_derivative(theta, 0.5, 3.0)
    assert np.all((x >= 0.5) & (x <= 3.0))
    assert np.all(np.isfinite(d)) and np.all(d >= 0.0)
    np.testing.assert_array_equal(x[[0, 1, -2, -1]], [0.5, 0.5, 3.0, 3.0])
    np.testing.assert_array_equal(d[[0, 1, -2, -1]], 0.0)


def test_transform_derivatives_match_jax_autodiff():
    theta = jnp.linspace(-4.0, 4.0, 9)
    d_sigmoid = jax.vmap(jax.grad(lambda t: _transforms.sigmoid(t, 0.5, 3.0)))(theta)
    np.testing.assert_allclose(
        _transforms.sigmoid_derivative(np.asarray(theta), 0.5, 3.0), d_sigmoid, rtol=1e-12
    )
    d_exp = jax.vmap(jax.grad(lambda t: _transforms.exp_positive(t, 1.0)))(theta)
    np.testing.assert_allclose(
        _transforms.exp_positive_derivative(np.asarray(theta)), d_exp, rtol=1e-14
    )


def test_transforms_keep_the_array_kind():
    assert isinstance(_transforms.sigmoid(np.zeros(3)), np.ndarray)
    assert isinstance(_transforms.sigmoid(jnp.zeros(3)), jax.Array)
    assert isinstance(_transforms.logit(jnp.zeros(3)), jax.Array)
    assert isinstance(_transforms.log_positive(np.ones(3)), np.ndarray)


def test_positive_transform_round_trips_and_is_finite_at_its_bound():
    x = np.array([1.0, 1.0 + 1e-9, 1.5, 3.0, 1e6])
    theta = _transforms.log_positive(x, lo=1.0)
    assert np.all(np.isfinite(theta))
    # x = lo comes back as lo + floor.
    np.testing.assert_allclose(
        _transforms.exp_positive(theta, lo=1.0), x, rtol=1e-14, atol=1e-12
    )


def test_stall_stops_a_solve_that_no_longer_gains():
    # Noisy targets: the exact fit leaves a residual floor. With a loose stall
    # test the solve stops (as converged) once three steps gain under 10 %,
    # which is before optimistix's own tight test would.
    noise = 0.05 * np.random.default_rng(3).standard_normal(X_EXP.size)
    box = exp_black_box()
    box.target = box.target + noise
    loose = _solve.solve(box.jacobian, THETA0_EXP, stall=(3, 0.1), rtol=1e-12, atol=1e-14)
    box.n_jacobians = 0
    tight = _solve.solve(box.jacobian, THETA0_EXP, rtol=1e-12, atol=1e-14, max_steps=60)
    assert loose.reason == "converged (stalled)" and loose.converged
    assert loose.steps < tight.steps
    trace = [e["loss"] for e in loose.trace]
    assert trace[-4] - trace[-1] <= 0.1 * trace[-4]  # the rule that stopped it
    assert loose.loss == pytest.approx(tight.loss, rel=0.1)  # and little was lost by stopping


def _reduced(r, jac):
    """What solve(reduce=True) hands its solver: (Q^T r, rest) and (R; 0)."""
    q, upper = np.linalg.qr(jac)
    return np.append(q.T @ r, np.linalg.norm(r - q @ (q.T @ r))), np.vstack([upper, np.zeros((1, jac.shape[1]))])


def test_the_qr_reduction_keeps_loss_gradient_and_gauss_newton_matrix_with_a_held_column():
    rng = np.random.default_rng(8)
    jac = np.column_stack([rng.standard_normal((50, 2)), np.zeros(50), rng.standard_normal(50)])
    r = rng.standard_normal(50)
    along_rest, upper = _solve._QRReduced(lambda theta: (r, jac))(np.zeros(4))
    assert along_rest @ along_rest == pytest.approx(r @ r, rel=1e-12)
    np.testing.assert_allclose(upper.T @ along_rest, jac.T @ r, atol=1e-12)
    np.testing.assert_allclose(upper.T @ upper, jac.T @ jac, atol=1e-12)
    assert np.all(upper[2] == 0.0) and along_rest[2] == 0.0 and np.allclose(upper, np.triu(upper))


def test_the_relative_offset_is_the_step_still_to_go_in_standard_errors():
    """At theta + delta of a linear problem's least-squares solution theta, the
    relative offset is |J delta| / sqrt(p) over the residuals' standard
    deviation: 0 at the solution, and the same for any scale of the columns."""
    rng = np.random.default_rng(5)
    jac = rng.standard_normal((200, 3))
    y = jac @ np.array([1.0, -2.0, 0.5]) + 0.1 * rng.standard_normal(200)
    solution, *_ = np.linalg.lstsq(jac, y, rcond=None)
    s = np.linalg.norm(jac @ solution - y) / np.sqrt(200 - 3)
    assert _solve.relative_offset(*_reduced(jac @ solution - y, jac), 200) == pytest.approx(0.0, abs=1e-12)
    delta = np.array([0.01, -0.02, 0.03])
    expected = np.linalg.norm(jac @ delta) / np.sqrt(3) / s
    at = jac @ (solution + delta) - y
    assert _solve.relative_offset(*_reduced(at, jac), 200) == pytest.approx(expected, rel=1e-10)
    assert _solve.relative_offset(*_reduced(at, jac * [1.0, 100.0, 1e-3]), 200) == pytest.approx(expected, rel=1e-8)
    # A column the parameters do not move (held, or clipped at a bound) does
    # not count, whatever the QR puts in its row.
    held = np.column_stack([jac, np.zeros(200)])
    assert _solve.relative_offset(*_reduced(at, held), 200) == pytest.approx(expected, rel=1e-8)
    # An exact fit has no scale (its rest is rounding): never "close enough".
    assert _solve.relative_offset(*_reduced(jac @ delta, jac), 200) > 1e6
    assert _solve.relative_offset(np.zeros(4), np.vstack([jac[:3], np.zeros((1, 3))]), 200) == np.inf


def test_the_relative_offset_stops_a_solve_as_soon_as_steps_stop_mattering():
    """Noisy data: the solve stops (converged) at a relative offset below the
    tolerance, sooner than optimistix's tight test, at the same answer to a
    small fraction of its standard error."""
    noise = 0.05 * np.random.default_rng(3).standard_normal(X_EXP.size)
    box = exp_black_box()
    box.target = box.target + noise
    early = _solve.solve(box.jacobian, THETA0_EXP, reduce=True, offset=0.01, rtol=1e-12, atol=1e-14, max_steps=60)
    tight = _solve.solve(box.jacobian, THETA0_EXP, reduce=True, rtol=1e-12, atol=1e-14, max_steps=60)
    assert early.reason == "converged (relative offset)" and early.converged
    assert early.steps < tight.steps
    assert _solve.relative_offset(early.residuals, early.jacobian, X_EXP.size) < 0.01
    r, jac = box.jacobian(tight.theta)
    sigma = np.sqrt(np.diag(np.linalg.inv(jac.T @ jac)) * (r @ r) / (X_EXP.size - 3))
    assert np.all(np.abs(early.theta - tight.theta) < 0.02 * sigma)
    with pytest.raises(ValueError, match="offset needs reduce"):
        _solve.solve(box.jacobian, THETA0_EXP, offset=0.01)


@pytest.mark.parametrize("solver", ["lm", "gn"])
def test_a_compiled_step_serves_every_problem_of_its_shape(solver, step_store):
    """The second problem of one shape reuses the first one's compiled step,
    and gets exactly what a fresh compilation gives."""
    import time

    def box_for(target):
        box = exp_black_box()
        box.target = exp_model(target)
        return box

    t0 = time.perf_counter()
    first = _solve.solve(box_for(TRUE_EXP).jacobian, THETA0_EXP, solver=solver)
    t_first = time.perf_counter() - t0
    other = np.array([1.5, 0.8, 0.2])
    t0 = time.perf_counter()
    reused = _solve.solve(box_for(other).jacobian, THETA0_EXP, solver=solver)
    t_reused = time.perf_counter() - t0
    assert len(_steps._IN_PROCESS) == 1
    _steps._IN_PROCESS.clear()
    fresh = _solve.solve(box_for(other).jacobian, THETA0_EXP, solver=solver)
    np.testing.assert_array_equal(reused.theta, fresh.theta)
    assert reused.steps == fresh.steps
    np.testing.assert_allclose(first.theta, TRUE_EXP, rtol=1e-6)
    np.testing.assert_allclose(reused.theta, other, rtol=1e-6)
    assert t_reused < t_first  # no second compilation


def test_jacobian_scaling_gives_the_same_answer():
    box = exp_black_box()
    plain = _solve.solve(box.jacobian, THETA0_EXP)
    scaled = _solve.solve(box.jacobian, THETA0_EXP, x_scale="jac")
    np.testing.assert_allclose(scaled.theta, plain.theta, rtol=1e-6)
    assert scaled.jacobian.shape == plain.jacobian.shape
    np.testing.assert_allclose(scaled.jacobian, box.jacobian(scaled.theta)[1], rtol=1e-6)


@pytest.mark.parametrize("solver", ["lm", "gn"])
def test_the_qr_reduced_problem_takes_the_same_steps(solver):
    """Same loss, gradient and Gauss-Newton matrix at every point: the same
    path to the same answer, with P + 1 residuals for the solver."""
    box = exp_black_box()
    full = _solve.solve(box.jacobian, THETA0_EXP, solver=solver, rtol=1e-10, atol=1e-12)
    reduced = _solve.solve(box.jacobian, THETA0_EXP, solver=solver, rtol=1e-10, atol=1e-12, reduce=True)
    np.testing.assert_allclose(reduced.theta, full.theta, rtol=1e-8)
    assert reduced.loss == pytest.approx(full.loss, rel=1e-6, abs=1e-20)
    assert reduced.residuals.shape == (THETA0_EXP.size + 1,)
    full_losses = [e["loss"] for e in full.trace][:5]
    reduced_losses = [e["loss"] for e in reduced.trace][:5]
    np.testing.assert_allclose(reduced_losses, full_losses, rtol=1e-6)


def test_a_failed_step_says_what_optimistix_says():
    """A Jacobian that turns NaN reaches the linear solve: the solve stops with
    optimistix's own message (stored with the steps) and the best point so far."""
    box = exp_black_box()

    def breaking(theta):
        r, jac = box.jacobian(theta)
        return r, jac if box.n_jacobians < 3 else np.full_like(jac, np.nan)

    result = _solve.solve(breaking, THETA0_EXP, solver="gn")
    assert not result.converged
    assert "received non-finite (NaN or inf) input" in result.reason  # lineax's, through optimistix
    assert np.isfinite(result.loss) and result.loss == min(loss for _, loss in box.evaluated)


def test_a_solve_loads_lapack_without_the_rest_of_scipy_linalg(tmp_path):
    """jaxlib's CPU kernels need only scipy.linalg's BLAS and LAPACK bindings;
    a solve loads them alone (_config; scipy.linalg itself costs 0.22 s of a command).
    In a fresh process, a solve must work without scipy.linalg imported, and
    scipy.linalg must import whole afterwards, bindings included."""
    import subprocess
    import sys
    from pathlib import Path

    script = """
import sys
import numpy as np
from omats_fit.fitting import solve as _solve
rows = np.vstack([np.eye(3), np.ones((1, 3))])
truth = np.array([1.0, 2.0, 3.0])
result = _solve.solve(lambda t: (rows @ (t - truth), rows), np.zeros(3), max_steps=20, reduce=True)
np.testing.assert_allclose(result.theta, truth, atol=1e-5)
assert "scipy.linalg" not in sys.modules and "scipy.linalg.cython_lapack" in sys.modules
import scipy.linalg
from scipy.linalg import cython_lapack, cython_blas
assert scipy.linalg.qr(np.eye(2))[0].shape == (2, 2) and "dgeqrf" in cython_lapack.__pyx_capi__
print("OK")
"""
    root = Path(__file__).resolve().parent.parent
    env = {**__import__("os").environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path)}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=root, env=env, timeout=300)
    assert done.returncode == 0 and done.stdout.strip().endswith("OK"), done.stderr[-2000:]


def test_one_blas_thread_also_limits_the_blas_the_first_solve_loads(tmp_path):
    """The first solve loads SciPy's LAPACK bindings, and with them SciPy's
    own OpenBLAS; a fit looks for the BLAS libraries before that (in its
    compiling thread). Its one BLAS thread must hold for SciPy's OpenBLAS too."""
    import subprocess
    import sys
    from pathlib import Path

    script = """
import numpy as np
import threadpoolctl
from omats_fit.common import config as _config
from omats_fit.fitting import solve as _solve
_config.blas_libraries()  # as the compiling thread does, before the first solve
rows = np.vstack([np.eye(3), np.ones((1, 3))])
_solve.solve(lambda t: (rows @ t - 1.0, rows), np.zeros(3), max_steps=2, reduce=True)
blas = lambda: [(i["filepath"], i["num_threads"]) for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]
assert len(blas()) >= 2 and max(n for _, n in blas()) > 1, blas()  # NumPy's and SciPy's, threaded
with _config.one_blas_thread():
    assert all(n == 1 for _, n in blas()), blas()
print("OK")
"""
    root = Path(__file__).resolve().parent.parent
    env = {**__import__("os").environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path), "OPENBLAS_NUM_THREADS": "2"}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=root, env=env, timeout=300)
    assert done.returncode == 0 and done.stdout.strip().endswith("OK"), done.stderr[-2000:]


def _blas_threads() -> list[int]:
    import threadpoolctl

    return [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]


def test_one_blas_thread_limits_blas_within_and_restores_it_after():
    before = _blas_threads()
    with _config.one_blas_thread():
        inside = _blas_threads()
    assert inside and set(inside) == {1}
    assert _blas_threads() == before



def test_after_warm_up_a_solve_of_its_shape_compiles_nothing(caplog):
    """The step is compiled for the state init returns and for the one a
    step returns; warm_up must leave neither to the solve (it cost 20-35 ms
    of a fit's second step). A shape and tolerance no other test uses."""
    import logging

    rtol, atol, n = 3e-5, 1e-10, 5
    _solve.warm_up("lm", rtol, atol, n)
    rng = np.random.default_rng(1)
    A = rng.uniform(0.5, 1.5, (40, n))
    with jax.log_compiles(True), caplog.at_level(logging.DEBUG):
        result = _solve.solve(lambda t: (np.sin(A @ t) - 0.5, np.cos(A @ t)[:, None] * A), np.zeros(n), rtol=rtol,
                              atol=atol, max_steps=6, reduce=True)
    assert result.steps >= 3
    assert not [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
