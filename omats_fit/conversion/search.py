"""The refit's search and solve: roughness levels with the base colour and exposure solved in
closed form, then local Levenberg-Marquardt solves, and the image error that compares candidates."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .rig import EVAL_LIGHT_SAMPLES, SOLVE_LIGHT_SAMPLES, Rig, rig_renderer

#: Roughness levels of the global search (the environment's quadrature is
#: drawn anew at each: the fit's own 12 levels cost too much here).
ROUGHNESS_LEVELS = (0.03, 0.08, 0.15, 0.25, 0.4, 0.6, 0.85)

#: Metallic levels of the global search: the physically plausible materials.
SEARCH_METALLIC = (0.0, 1.0)

#: Base colour levels per channel of the search's projection, and golden
#: section steps after it.
BASE_LEVELS, GOLDEN_STEPS = 24, 12

#: Auto-exposed views: their gain is searched within exp(+-GAIN_RANGE), and
#: alternated with the base colour this many times in the search.
GAIN_RANGE, GAIN_ROUNDS = 5.0, 3

#: Solver steps per local solve.
REFINE_STEPS = 12


def _objective(renderer, targets, values: dict, free: Sequence[str] = ()):
    from ..fitting.objective import Objective, Packing
    from ..fitting.types import FIT_NAMES

    names = [n for n in FIT_NAMES if n in values]
    packing = Packing(names, any(t.fit_gain for t in targets))
    return Objective(renderer, targets, packing, {k: v for k, v in values.items() if k not in names}, free=list(free) or None)


#: The golden ratio's inverse: a golden section's kept inner point is the
#: next interval's other inner point, so each step evaluates ``f`` once.
_GOLDEN = (5.0**0.5 - 1.0) / 2.0


def _golden(f, lo, hi, steps: int = GOLDEN_STEPS):
    """The minimiser of a unimodal ``f`` on ``[lo, hi]`` by ``steps`` golden
    sections (the interval shrinks by 0.618 each), ``steps + 1`` evaluations.

    Elementwise on arrays: ``lo`` and ``hi`` may be arrays of independent
    intervals, and ``f`` then maps an array of points to their values, one
    call per step for all of them (the base colour's three channels)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m1, m2 = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
    f1, f2 = f(m1), f(m2)
    for _ in range(steps - 1):
        # Where f1 <= f2 the minimum is in [lo, m2] and m1 is its upper inner
        # point; elsewhere in [m1, hi] and m2 is its lower inner point.
        left = f1 <= f2
        lo, hi = np.where(left, lo, m1), np.where(left, m2, hi)
        kept, kept_f = np.where(left, m1, m2), np.where(left, f1, f2)
        new = np.where(left, hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo))
        new_f = f(new)
        m1, f1, m2, f2 = np.where(left, new, kept), np.where(left, new_f, kept_f), np.where(left, kept, new), np.where(left, kept_f, new_f)
    left = f1 <= f2
    middle = 0.5 * (np.where(left, lo, m1) + np.where(left, m2, hi))
    return float(middle) if middle.ndim == 0 else middle


def best_gain(objective, images) -> tuple[float, float]:
    """``(gain, loss)``: the exposure gain of the auto-exposed views that
    minimises the loss of ``images`` (whole images), and that loss (1 and
    the plain loss when no view is auto-exposed)."""
    return best_gain_pixels(objective, [img[p.mask] for p, img in zip(objective.terms, images)])


def best_gain_pixels(objective, pixels) -> tuple[float, float]:
    """:func:`best_gain` of every view's masked pixels (``objective.pixels()``):
    the log gain on a grid of 17 in +-:data:`GAIN_RANGE` (at once), then golden
    sections between the best one's neighbours, on the auto-exposed views'
    share of the loss alone (the others' does not depend on the gain),
    ranked in float32; the loss returned is the objective's, in float64."""
    from ..fitting.objective import loss_of

    def loss(gain: float) -> float:
        return loss_of(objective.pixel_residuals(pixels, gain))

    parts = [(p, x) for p, x in zip(objective.terms, pixels) if p.target.fit_gain]
    if not parts:
        return 1.0, loss(1.0)
    gained = _gained_loss(parts)
    grid = np.linspace(-GAIN_RANGE, GAIN_RANGE, 17)
    k = int(np.argmin(gained(grid)))
    log_gain = _golden(gained, grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)], 2 * GOLDEN_STEPS)
    return float(np.exp(log_gain)), loss(float(np.exp(log_gain)))


def _gained_loss(parts):
    """The auto-exposed views' share of the loss (``parts``: their terms and
    masked pixels) as a function of the log gain, elementwise on an array of
    them. All their pixels in one array, divided by their channel's tau
    once, in float32 (half the time of float64; it ranks gains, and the
    loss that is returned is recomputed in float64). Censored terms (clipped
    photos; the conversion's float renders have none) go through their
    :meth:`~omats_fit.fitting.objective.PhotoTerms.pixel_residual`."""
    if any(p.censored for p, _ in parts):
        def censored(log_gain):
            g = np.exp(np.asarray(log_gain, float))[..., None, None]
            return sum(0.5 * np.sum(p.pixel_residual(x, g) ** 2, axis=(-2, -1)) for p, x in parts)
        return censored
    scaled = np.concatenate([np.maximum(x, 0.0) / p.tau for p, x in parts]).astype(np.float32)
    goal = np.concatenate([p.goal for p, _ in parts]).astype(np.float32)
    weight = np.concatenate([np.broadcast_to(0.5 * p.scale**2, p.goal.shape) for p, _ in parts]).astype(np.float32)

    def loss(log_gain):
        z = scaled * np.exp(np.asarray(log_gain, np.float32))[..., None, None]
        z += 1.0
        np.log(z, out=z)
        z -= goal
        z *= z
        z *= weight
        return z.sum(axis=(-2, -1), dtype=np.float64)

    return loss


def image_error(rig: Rig, targets: Sequence, values: dict) -> float:
    """The image error of OMATS2 ``values``: the fit's loss against
    ``targets``, every view and pixel, the environment views anchored at
    ``values`` with :data:`EVAL_LIGHT_SAMPLES` directions."""
    renderer = rig_renderer(rig, "omats2", values, n_light_samples=EVAL_LIGHT_SAMPLES)
    renderer.set(values)
    objective = _objective(renderer, targets, values)
    return best_gain_pixels(objective, objective.pixels())[1]


def _channel_losses(a: np.ndarray, b: np.ndarray, goal: np.ndarray, weight: np.ndarray, levels: np.ndarray,
                    gain: float) -> np.ndarray:
    """Per channel ``c``, the loss of pixels ``a b + b0`` (``a``, ``b``:
    (pixels, 3), in units of the channel's tau) at base colour ``levels[c]``,
    all at one ``gain``: (3,) for ``levels`` (3,), (3, L) for (3, L); the
    channels' losses are independent. (As the objective computes residuals:
    log(1 + z), which NumPy vectorises and log1p not.)"""
    per_level = (...,) + (None,) * (levels.ndim - 1)  # the pixels' arrays broadcast over the L levels
    z = a[per_level] * levels.astype(a.dtype) + b[per_level]
    np.maximum(z, 0.0, out=z)
    if gain != 1.0:
        z *= a.dtype.type(gain)
    z += 1.0
    np.log(z, out=z)
    z -= goal[per_level]
    z *= z
    z *= weight[per_level]
    return z.sum(axis=0, dtype=np.float64)


def project_base(objective, values: dict, zero: Sequence[np.ndarray] | None = None,
                 slope: Sequence[np.ndarray] | None = None):
    """The base colour minimising the exact loss for the other parameters in
    ``values``, and that loss, as an :class:`omats_fit.fitting.search.Candidate`.

    The render is affine in the base colour, channel by channel (``A b + B``:
    ``zero`` is B, ``slope`` A, per view its masked pixels, (pixels, 3);
    from one forward-mode pass when not given), so each channel's loss is a
    function of one number, minimised here on a grid of :data:`BASE_LEVELS`
    levels and refined by golden sections, alternated with the auto-exposed
    views' gain :data:`GAIN_ROUNDS` times. (A least-squares projection
    linearised at the photo, as the fit's search uses, is pulled to black
    where the model's highlight peaks far above the photo's: OMATS1's Phong
    highlight is dimmer at its peak than any GGX lobe of the same width.)

    The levels are ranked in float32 (half the time; the loss returned is
    the objective's, in float64), and the views that are not auto-exposed,
    whose losses do not move with the gain, are ranked on the grid once.
    """
    from ..fitting.search import Candidate

    if zero is None or slope is None:
        zero, slope = objective.affine_pixels_at([values], "base_color")
        zero, slope = [z[0] for z in zero], [s[0] for s in slope]
    terms = objective.terms
    gained = np.concatenate([np.full(p.goal.shape[0], p.target.fit_gain) for p in terms])
    # Every view's masked pixels in one array, divided by their channel's
    # tau once: the loss of base colour b is then, per channel,
    # 0.5 * sum(scale**2 * (log(1 + max(a b + c, 0) * gain) - goal)**2),
    # the gain applying to the auto-exposed views' rows.
    stacked = [np.concatenate(parts).astype(np.float32) for parts in (
        [a / p.tau for p, a in zip(terms, slope)], [b / p.tau for p, b in zip(terms, zero)],
        [p.goal for p in terms], [np.broadcast_to(0.5 * p.scale**2, p.goal.shape) for p in terms])]
    fixed = [x[~gained] for x in stacked]  # rows whose loss does not depend on the gain
    varying = [x[gained] for x in stacked]

    def channel_losses(levels: np.ndarray, gain: float) -> np.ndarray:
        return _channel_losses(*fixed, levels, 1.0) + _channel_losses(*varying, levels, gain)

    # Base colour per channel for the gain, then the gain for the base colour;
    # the three channels' grids and golden sections at once.
    base, gain = np.zeros(3), 1.0
    grid = np.tile(np.concatenate([[0.0], np.geomspace(1e-3, 1.0, BASE_LEVELS - 1)]), (3, 1))
    on_grid_fixed = _channel_losses(*fixed, grid, 1.0)
    for _ in range(GAIN_ROUNDS if gained.any() else 1):
        k = np.argmin(on_grid_fixed + _channel_losses(*varying, grid, gain), axis=1)
        lo, hi = grid[0, np.maximum(k - 1, 0)], grid[0, np.minimum(k + 1, grid.shape[1] - 1)]
        base = _golden(lambda v: channel_losses(v, gain), lo, hi)
        if gained.any():
            gain, _ = best_gain_pixels(objective, [a * base + b for a, b in zip(slope, zero)])
    pixels = [a * base + b for a, b in zip(slope, zero)]
    result = {**values, "base_color": tuple(float(v) for v in base)}
    return Candidate(result, gain, loss_of_pixels(objective, pixels, gain))


def loss_of_pixels(objective, pixels, gain: float) -> float:
    """The objective's loss of every view's masked pixels at ``gain``."""
    from ..fitting.objective import loss_of

    return loss_of(objective.pixel_residuals(pixels, gain))


def search(rig: Rig, targets: Sequence, start: dict, metallic_levels: Sequence[float] = SEARCH_METALLIC) -> list:
    """The global search: every level of :data:`ROUGHNESS_LEVELS` for a
    dielectric (metallic 0) and a metal (metallic 1), the base colour solved
    for (:func:`project_base`), the environment quadrature drawn at each
    roughness; the metallic levels of one roughness shaded together, with
    their slopes in the base colour, in one pass. Candidates, best first."""
    found = []
    for roughness in ROUGHNESS_LEVELS:
        values = {**start, "metallic": 1.0, "roughness": roughness}
        renderer = rig_renderer(rig, "omats2", values, n_light_samples=SOLVE_LIGHT_SAMPLES)
        objective = _objective(renderer, targets, values)
        points = [{**values, "metallic": metallic} for metallic in metallic_levels]
        zero, slope = objective.affine_pixels_at(points, "base_color")
        for k, point in enumerate(points):
            found.append(project_base(objective, point, [z[k] for z in zero], [s[k] for s in slope]))
    return sorted(found, key=lambda c: c.loss)


def refine(rig: Rig, targets: Sequence, values: dict, free: Sequence[str], *, max_steps: int = REFINE_STEPS, time_limit: float | None = None, progress=None) -> tuple[dict, float, int]:
    """A local solve (Levenberg-Marquardt) of ``free`` (and the auto-exposed
    views' gain) on every view from ``values``, the environment quadrature
    drawn at ``values``. Returns ``(values, loss, steps)``."""
    from ..common.config import one_blas_thread
    from ..fitting.phases import RELATIVE_OFFSET, STALL
    from ..fitting.solve import solve
    from ..fitting.state import SOLVER_ATOL, SOLVER_RTOL

    renderer = rig_renderer(rig, "omats2", values, n_light_samples=SOLVE_LIGHT_SAMPLES)
    objective = _objective(renderer, targets, values, free)
    renderer.set(values)
    gain, _ = best_gain_pixels(objective, objective.pixels())
    callback = None if progress is None else (lambda step, loss, theta: progress("refine", step, loss))
    with one_blas_thread():
        result = solve(
            objective.jacobian, objective.packing.pack(values, gain), solver="lm", rtol=SOLVER_RTOL,
            atol=SOLVER_ATOL, max_steps=max_steps, time_limit=time_limit, callback=callback, x_scale="jac", stall=STALL,
            reduce=True, offset=RELATIVE_OFFSET,  # reduced: the same steps; one small compiled step serves every rig and material
        )
    fitted, _ = objective.packing.unpack(result.theta)
    fitted = {k: v for k, v in fitted.items() if k in objective.free}  # held ones keep their exact values
    return {**values, **fitted}, result.loss, result.steps


def omats2_renders(rig: Rig, values: dict, targets: Sequence | None = None) -> list[np.ndarray]:
    """Every view of OMATS2 ``values``, rendered as :func:`image_error` does;
    with ``targets``, the auto-exposed views at their best gain, as compared."""
    renderer = rig_renderer(rig, "omats2", values, n_light_samples=EVAL_LIGHT_SAMPLES)
    renderer.set(values)
    images = renderer.render()
    if targets is None:
        return images
    gain, _ = best_gain(_objective(renderer, targets, values), images)
    return [img * gain if t.fit_gain else img for img, t in zip(images, targets)]
