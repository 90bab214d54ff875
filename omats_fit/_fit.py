"""Fitting OMATS2 Common parameters to targets: photos, or renders of another
material (the OMATS1 conversion).

A fit is a short pipeline of named phases over explicit state:

1. **plan**: which parameters are free and which optional lobes (clearcoat,
   sheen) may be fitted; the renderer (deferred shading unless the sample
   needs interreflection).
2. **search**: one grid over metallic, roughness and the optional lobes,
   with the base colour and exposure gain solved in closed form at every
   point (:mod:`._search`). A lobe enters the local solve only if some grid
   point with it beats the best without it by :data:`SCREEN_GAIN`. The
   solver's step compiles in a thread meanwhile.
3. **solve**: an optimistix least-squares solve of every free parameter from
   the best grid point.
4. **select lobes**: backward elimination; without a lobe, and the rest
   refitted, the loss must be worse by :data:`LOBE_GAIN` for the lobe to stay.
5. **ambiguities**: the best explanation of the other kind (metal or
   dielectric, metallic held at 1 or 0) is solved too, unless the search
   rules it out (:data:`OTHER_KIND_RATIO`); when the two fit within
   :data:`AMBIGUOUS_GAIN` of each other, the dielectric is the answer (the
   commoner material, and the one old applications render right) and the
   metal is reported in ``ambiguous_with``. A metallic between 0 and 1 is
   written as 0 or 1 unless the photos need the value between
   (:func:`snap_metallic`).
6. **verdict** (:mod:`._verdict`): the residual against the photos' noise
   floor, and what each parameter's uncertainty (a cluster-robust sandwich,
   see :func:`_uncertainty`) says.

Losses are ``0.5 * sum(r**2)`` throughout (:mod:`._objective`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from forward.deferred import DEFAULT_LIGHT_SAMPLES, DeferredRenderer
from forward.render import ViewRenderer, omats2_bsdf

from ._adam import ADAM_STEPS, adam_solve
from ._budget import SEARCH_LIGHT_SAMPLES, SOLVE_PIXELS, quadrature_lights, search_pixels, subsample
from ._color import linear_to_srgb
from ._material import PARAMETERS_BY_NAME, Material
from ._objective import MARGIN, Objective, Packing, loss_of
from ._scene_material import COLOR_NAMES, LOBES
from ._search import Candidate, grid_search
from ._config import blas_libraries, one_blas_thread
from ._solve import sandwich_uncertainty, solve, warm_up
from ._steps import is_ready
from ._targets import DEFAULT_RESOLUTION, Target, photo_targets
from ._verdict import AT_BOUND, traded_pairs, verdict

#: Every parameter the Common fit can free, in packing order.
FIT_NAMES = LOBES["core"] + LOBES["clearcoat"] + LOBES["sheen"]
#: Where the core parameters stay when ``--fit`` leaves them out: the spec's
#: default base colour; metallic and roughness have none, so ours are written.
HELD = {"base_color": (1.0, 1.0, 1.0), "metallic": 0.0, "roughness": 0.5}
#: Values of an optional lobe's parameters before the search sets them.
LOBE_START = {
    "clearcoat": {"clearcoat": 0.5, "clearcoat_roughness": 0.1},
    "sheen": {"sheen": 0.5, "sheen_color": (1.0, 1.0, 1.0), "sheen_roughness": 0.5},
}
#: A lobe enters the solve if a grid point with it beats the best without it
#: by this fraction of the loss.
SCREEN_GAIN = 0.01
#: A lobe stays if the fit without it (refitted) is worse by this fraction.
LOBE_GAIN = 0.02
#: The lobe test runs on the search's pixels (its solves cost a fifth), and
#: within this factor of LOBE_GAIN (0.5 % to 8 %) again on the solve's. In
#: 140 tests of the round trips (seeds 0-29, ad hoc) the two increases were
#: on the same side of LOBE_GAIN except once (3.1 % against 1.6 %), and
#: within a factor 2.7 of each other wherever either was 1 % to 30 %.
CONFIRM = 4.0
#: Two explanations whose losses differ by less than this fraction fit alike.
AMBIGUOUS_GAIN = 0.02
#: The other kind (metal or dielectric) is solved too unless its best grid
#: point is this many times worse than the best: then it cannot be an
#: alternative. (Measured grid ratios: 1.0 to 2.7 where both kinds explain the
#: photos, 8.7 to 370 where only one does.)
OTHER_KIND_RATIO = 5.0
#: Solver tolerances (optimistix's rtol, atol). Deferred shading is
#: deterministic, so these can be tight.
SOLVER_RTOL, SOLVER_ATOL = 1e-5, 1e-10
#: Seconds the first solve of a process may spend compiling its step: with
#: less time left, the fit keeps the search's answer (and says so) rather than
#: overrun its time limit.
COMPILE_S = 4.0
#: Grid values of roughness and of the lobes' parameters are moved this far
#: inside [0, 1] before the local solve: at a bound the interval transform is
#: flat, and a solve started there stays (a coat of 0.92 started at the grid's
#: 1.0 ended at 1.0, though 0.92 fit better).
START_MARGIN = 0.02
#: Directions per pixel of area and environment lights in the final check.
CHECK_LIGHT_SAMPLES = 512
#: Also stop when 3 steps together gained less than this fraction of the loss:
#: Levenberg-Marquardt's own test can keep rejecting ever smaller steps.
STALL = (3, 1e-6)
#: And stop once the step still to go is a hundredth of the parameters'
#: standard errors (``_solve.relative_offset``): the lacquer's solve then ends
#: after 8 steps, not 11, at the same values to 4 decimals.
RELATIVE_OFFSET = 0.01
#: The solves that only decide (a lobe's test, the other kind) stop at a
#: relative offset of 1: the loss is then within ``rank / dof`` of its
#: minimum (2e-4 of the lacquer's), far finer than the 2 % they decide by.
DECISION_OFFSET = 1.0


@dataclass(frozen=True)
class FitOptions:
    """How to fit. ``fit`` names the parameters to free (``None``: decide).
    ``renderer``: ``"auto"`` (deferred shading unless the sample needs
    interreflection), ``"deferred"`` or ``"path"``; ``spp`` and ``seed`` are the
    path tracer's."""

    solver: str = "lm"
    fit: tuple[str, ...] | None = None
    time_limit: float | None = None
    renderer: str = "auto"
    spp: int = 16
    check_spp: int = 256
    subpixels: int = 2
    max_steps: int = 40
    elimination_steps: int = 15
    seed: int = 1


@dataclass
class FitResult:
    """The outcome of a fit; colours in ``values`` are sRGB-encoded, as in a ``.mat``."""

    material: Material
    fitted: list[str]
    left_out: dict[str, str]
    values: dict
    uncertainty: dict
    trace: list[dict]
    fit_loss: float
    final_loss: float
    time_s: float
    gain: float | None
    solver: str
    steps: int
    reason: str
    renders: list[np.ndarray] = field(repr=False, default_factory=list)
    verdict: dict = field(default_factory=dict)
    renderer: str = "deferred"
    renderer_reason: str = ""
    #: The pixels ``renders`` and the verdict compare (the photos' own, or,
    #: where the time limit left no every-pixel check, the fit's subset).
    checked: list[Target] = field(repr=False, default_factory=list)


@dataclass(frozen=True)
class Solution:
    """A solved model: its values (linear colours), gain, free parameters and loss."""

    values: dict
    gain: float
    free: tuple[str, ...]
    loss: float
    steps: int = 0
    reason: str = "not solved"


@dataclass
class _Log:
    """The clock, the trace and the step count of one fit, shared by its stages."""

    t0: float = field(default_factory=time.perf_counter)
    trace: list[dict] = field(default_factory=list)
    steps: int = 0


class _Run:
    """What the phases of one fit share: the targets and renderer of a stage
    (all pixels, or a budget of them), the options and the log. Phases return
    new values; this only records."""

    def __init__(self, renderer, targets: Sequence[Target], options: FitOptions, progress, log: _Log | None = None,
                 build_s: float = 0.0):
        self.renderer, self.targets, self.options = renderer, list(targets), options
        self.progress = progress or (lambda phase, step, loss: None)
        self.fit_gain = any(t.fit_gain for t in targets)
        self.log = log or _Log()
        #: Seconds its renderer took to build, to foresee what another costs.
        self.build_s = build_s

    def stage(self, renderer, targets: Sequence[Target], build_s: float = 0.0) -> "_Run":
        """The same fit on other pixels."""
        return _Run(renderer, targets, self.options, self.progress, self.log, build_s)

    def build_estimate(self, targets: Sequence[Target], subpixels: int, light_samples: int) -> float:
        """Seconds to build a renderer of ``targets`` at these settings: this
        one's build time scaled by the lanes (pixels, times the subpixels of
        point-like lights and the directions of area and environment lights,
        which its subpixels share); an upper bound where a build has a fixed part."""
        ratio = _pixels(targets) / max(_pixels(self.targets), 1)
        r = self.renderer
        if isinstance(r, DeferredRenderer):
            quadrature = any(quadrature_lights(t) for t in targets)
            ratio *= max((subpixels / r.subpixels) ** 2, light_samples / r.n_light_samples if quadrature else 0.0)
        return self.build_s * ratio

    def has_time_for(self, seconds: float) -> bool:
        left = self.remaining()
        return left is None or left >= seconds

    @property
    def trace(self) -> list[dict]:
        return self.log.trace

    @property
    def steps(self) -> int:
        return self.log.steps

    def elapsed(self) -> float:
        return time.perf_counter() - self.log.t0

    def remaining(self) -> float | None:
        if self.options.time_limit is None:
            return None
        return max(self.options.time_limit - self.elapsed(), 0.0)

    def out_of_time(self) -> bool:
        return self.remaining() == 0.0

    def can_solve(self, n_params: int) -> bool:
        """Time for a solve: left at all, and for compiling if it must."""
        left = self.remaining()
        if left is None or self.options.solver == "adam":
            return left != 0.0
        compiled = is_ready(self.options.solver, SOLVER_RTOL, SOLVER_ATOL, n_params, n_params + 1)
        return left > (0.0 if compiled else COMPILE_S)

    def objective(self, free: Sequence[str], values: dict) -> Objective:
        """The objective over every parameter of the fit's BSDF, of which
        ``free`` may move; ``values`` gives the rest."""
        o = self.options
        names = [n for n in FIT_NAMES if n in values]
        packing = Packing(names, self.fit_gain)
        return Objective(self.renderer, self.targets, packing, {k: v for k, v in values.items() if k not in names}, o.spp, o.seed, free)

    def loss_at(self, solution: "Solution") -> float:
        """``solution``'s loss on these pixels."""
        objective = self.objective(solution.free, solution.values)
        return loss_of(objective.residuals(objective.packing.pack(solution.values, solution.gain)))

    def record(self, phase: str, loss: float, step: int | None = None) -> None:
        self.trace.append({"time_s": self.elapsed(), "step": self.steps if step is None else step, "loss": loss, "phase": phase})


# ---- Phases --------------------------------------------------------------


def plan(options: FitOptions) -> tuple[list[str], list[str], dict, dict]:
    """``(free, lobes, start, left_out)``: the free core parameters, the optional
    lobes that may be fitted, every parameter's starting value, and what
    ``--fit`` leaves out."""
    lobes = ["clearcoat", "sheen"]
    if options.fit is not None:
        lobes = [lobe for lobe in lobes if set(LOBES[lobe]) & set(options.fit)]
    start = dict(HELD)
    for lobe in lobes:
        start.update(LOBE_START[lobe])
    free = [n for n in LOBES["core"] if options.fit is None or n in options.fit]
    left_out = {}
    if options.fit is not None:
        left_out = {n: f"not in --fit (held at {HELD[n]})" for n in LOBES["core"] if n not in free}
    return free, lobes, start, left_out


def search(run: _Run, start: dict, free: list[str], lobes: list[str]) -> tuple[list[Candidate], list[str], dict]:
    """The grid search. Returns the candidates (best first), the lobes that
    enter the solve, and why the others are left out."""
    objective = run.objective([], start)
    fit = run.options.fit
    free_names = free if fit is None else list(fit)
    candidates = grid_search(objective, start, free_names, lobes, out_of_time=run.out_of_time, screen=fit is None)
    run.record("search", candidates[0].loss)
    entering, left_out = [], {}
    if fit is not None:
        return candidates, list(lobes), left_out
    plain = min(c.loss for c in candidates if not any(c.values.get(lobe, 0.0) > 0 for lobe in lobes))
    for lobe in lobes:
        with_lobe = [c.loss for c in candidates if c.values.get(lobe, 0.0) > 0]
        gain = (plain - min(with_lobe)) / max(plain, 1e-300) if with_lobe else 0.0
        if gain >= SCREEN_GAIN:
            entering.append(lobe)
        else:
            why = f"no effect on these photos (at most {max(gain, 0.0):.1%} of the loss)"
            left_out.update({n: why for n in LOBES[lobe]})
    # The solves start from points without the lobes left out: the written
    # material has none of them (a best point under a coat that gained under
    # 1 % once started a solve that kept the coat, unwritten).
    kept = [c for c in candidates if all(c.values.get(lobe, 0.0) == 0.0 for lobe in lobes if lobe not in entering)]
    return kept, entering, left_out


def starts(candidates: list[Candidate], lobes: list[str], free: list[str], alpha_floor: float = 0.0) -> list[Candidate]:
    """The best candidate, and the best of the other kind (metal or
    dielectric) when metallic is free and it is within
    :data:`OTHER_KIND_RATIO`; each with the entering lobes at their best grid
    values, :data:`START_MARGIN` inside the bounds, and roughnesses above
    the renderer's GGX alpha floor (below it they have no derivative, and a
    solve started there stays: a coat of roughness 0.054 stayed at the grid's
    0.03)."""
    lowest = 1.05 * float(np.sqrt(alpha_floor))
    def with_lobes(c: Candidate) -> Candidate:
        values = dict(c.values)
        for lobe in lobes:
            best = next((b for b in candidates if b.values.get(lobe, 0.0) > 0.0), None)
            if values.get(lobe, 0.0) <= 0.0 and best is not None:
                values.update({n: best.values[n] for n in LOBES[lobe]})
        for name in ["roughness"] + [n for lobe in lobes for n in LOBES[lobe]]:
            inside = np.clip(values[name], START_MARGIN, 1.0 - START_MARGIN)
            if name in ("roughness", "clearcoat_roughness"):
                inside = np.maximum(inside, lowest)
            values[name] = tuple(float(v) for v in inside) if np.ndim(inside) else float(inside)
        return replace(c, values=values)

    first = candidates[0]
    chosen = [with_lobes(first)]
    if "metallic" in free:
        other = next((c for c in candidates if c.is_metal != first.is_metal), None)
        if other is not None and other.loss <= OTHER_KIND_RATIO * first.loss:
            chosen.append(with_lobes(other))
    return chosen


def deciding(threshold: float, below: bool = True) -> Callable[[float, float], bool]:
    """When a solve that only decides which side of ``threshold`` its loss
    ends on may stop: once it is below (with ``below``: further steps only
    lower it), or above by more than twice the decrease a Gauss-Newton step
    still promises. On real photos, whose residual no model explains, such
    solves crawled on for their whole step budget (11 of 15 steps)."""
    return lambda loss, predicted: (below and loss < threshold) or loss - 2.0 * predicted > threshold


def solve_from(run: _Run, phase: str, values: dict, gain: float, free: Sequence[str], max_steps: int,
               offset: float = RELATIVE_OFFSET, decided: Callable[[float, float], bool] | None = None) -> Solution:
    """A local solve of ``free`` from ``values``, to a relative offset of
    ``offset``, or until ``decided`` (see :func:`deciding`)."""
    objective = run.objective(free, values)
    theta0 = objective.packing.pack(values, gain)
    t_start = run.elapsed()

    def callback(step, loss, theta):
        run.progress(phase, run.steps + step, loss)

    if run.options.solver == "adam":
        fitted, gain, result = adam_solve(
            objective, values, gain, max_steps=10 * max_steps or ADAM_STEPS, time_limit=run.remaining(), callback=callback
        )
        theta = objective.packing.pack(fitted, gain)
    else:
        result = solve(
            objective.jacobian, theta0, solver=run.options.solver, rtol=SOLVER_RTOL,
            atol=SOLVER_ATOL, max_steps=max_steps, time_limit=run.remaining(), callback=callback, x_scale="jac",
            stall=STALL, reduce=True, offset=offset, decided=decided,
        )
        theta = result.theta
    for entry in result.trace:
        run.trace.append({"time_s": t_start + entry["time_s"], "step": run.steps + entry["step"], "loss": entry["loss"], "phase": phase})
    run.log.steps += result.steps
    fitted, gain = objective.packing.unpack(theta)
    fitted = {k: v for k, v in fitted.items() if k in free}  # the held ones keep their exact values
    return Solution({**values, **fitted}, gain, tuple(free), result.loss, result.steps, result.reason)


def solve_other_kind(run: _Run, point: Candidate, best: Solution, lobes: list[str], max_steps: int) -> Solution:
    """The best explanation of the other kind: from its best grid point, with
    metallic held at that point's level (left free, a solve from a dielectric
    start may slide into the metal's basin, and the alternative would go
    untested) and the lobes ``best`` kept."""
    dropped = {lobe: 0.0 for lobe in lobes if not set(LOBES[lobe]) & set(best.free)}
    free = tuple(n for n in best.free if n != "metallic")
    # Stopped early only when clearly worse: below the threshold, which kind is better matters.
    decided = deciding((1.0 + AMBIGUOUS_GAIN) * best.loss, below=False)
    other = solve_from(run, "solve (other kind)", {**point.values, **dropped}, point.gain, free, max_steps, DECISION_OFFSET,
                       decided)
    return replace(other, free=best.free)


def select_lobes(run: _Run, solution: Solution, lobes: list[str], screen: _Run | None = None) -> tuple[Solution, dict]:
    """Backward elimination: each lobe in turn is removed (weight 0) and the
    rest refitted; a lobe that does not pay by :data:`LOBE_GAIN` goes.
    With ``screen`` (the search's pixels, whose solves cost a fifth), the
    test runs there first, and again on ``run``'s pixels only when it comes
    within a factor :data:`CONFIRM` of :data:`LOBE_GAIN`."""
    left_out = {}
    for lobe in lobes:
        if run.out_of_time() or not set(LOBES[lobe]) & set(solution.free):
            continue
        rest = tuple(n for n in solution.free if n not in LOBES[lobe])
        phase = f"without {lobe}"
        # On run's pixels the solution's loss is its own, unless it is a grid point's (of the search's pixels).
        own = solution.loss if solution.reason != "not solved" else run.loss_at(solution)
        where, loss = (run, own) if screen is None else (screen, screen.loss_at(solution))
        increase, without = _increase_without(where, solution, loss, lobe, rest, phase)
        if where is screen and 1.0 / CONFIRM < increase / LOBE_GAIN < CONFIRM and not run.out_of_time():
            where = run
            increase, without = _increase_without(run, solution, own, lobe, rest, phase)
        if increase < LOBE_GAIN:
            why = f"no improvement worth its parameters (fits within {max(increase, 0.0):.1%} without it)"
            left_out.update({n: why for n in LOBES[lobe]})
            if not run.out_of_time():  # solved on to the fit's precision
                solution = solve_from(run, phase, without.values, without.gain, rest, run.options.elimination_steps)
            else:  # its values are the answer, with their loss on the fit's pixels
                solution = without if where is run else replace(without, loss=run.loss_at(without))
    return solution, left_out


def _increase_without(run: _Run, solution: Solution, loss: float, lobe: str, rest: tuple, phase: str) -> tuple[float, Solution]:
    """The loss without ``lobe`` (weight 0, the ``rest`` refitted) on
    ``run``'s pixels, relative to ``loss``, ``solution``'s there; and that refit."""
    trial = {**solution.values, lobe: 0.0}  # renders as if the lobe were absent
    without = solve_from(run, phase, trial, solution.gain, rest, run.options.elimination_steps, DECISION_OFFSET,
                         deciding((1.0 + LOBE_GAIN) * loss))
    return (without.loss - loss) / max(loss, 1e-300), without


def resolve_ambiguity(run: _Run, best: Solution, other: Solution | None) -> tuple[Solution, list[dict], list[str]]:
    """The metal and the dielectric: when both fit within
    :data:`AMBIGUOUS_GAIN`, the dielectric is chosen and the metal reported."""
    if other is None:
        return best, [], []
    if other.loss < best.loss:
        best, other = other, best
    if (other.loss - best.loss) > AMBIGUOUS_GAIN * max(best.loss, 1e-300):
        return best, [], []
    dielectric, metal = (best, other) if best.values["metallic"] < other.values["metallic"] else (other, best)
    alternative = {"metallic": metal.values["metallic"], "base_color": _srgb(metal.values["base_color"])}
    note = (
        f"a metal (metallic {metal.values['metallic']:.2f}) fits as well as the dielectric "
        f"(losses {metal.loss:.3g} and {dielectric.loss:.3g}): the dielectric is written"
    )
    return dielectric, [alternative], [note]


def refine_held_kind(run: _Run, held: Solution, max_steps: int) -> Solution:
    """The other kind, which won with metallic held at its level, solved to
    the fit's precision: with metallic free, if that fits better by
    :data:`AMBIGUOUS_GAIN` (a semi-metal; the solve stops as soon as it cannot),
    else held."""
    threshold = (1.0 - AMBIGUOUS_GAIN) * held.loss
    freed = solve_from(run, "solve (other kind, metallic free)", held.values, held.gain, held.free, max_steps,
                       decided=deciding(threshold, below=False))
    if freed.loss < threshold or run.out_of_time():
        return freed
    rest = tuple(n for n in held.free if n != "metallic")
    return replace(solve_from(run, "solve (metallic held)", held.values, held.gain, rest, max_steps), free=held.free)


def snap_metallic(run: _Run, solution: Solution, held: Sequence[Solution], max_steps: int) -> tuple[Solution, list[str]]:
    """Metallic 0 or 1 in place of a value between, unless the photos need it.

    Spec 2.4: "for most materials, this value should be 0.0 or 1.0"; values
    between stand for semi-metals and contaminated metals. A free metallic
    that ends between (a black rubber, whose faint reflection a half-metal
    explains about as well as a dielectric does) is compared with the fit
    held at the nearer level (``held``: solutions already solved at a level,
    the other kind's; else it is solved), which is written when it fits
    within :data:`AMBIGUOUS_GAIN` of the value between."""
    m = solution.values.get("metallic", 0.0)
    if "metallic" not in solution.free:
        return solution, []
    if not AT_BOUND < m < 1.0 - AT_BOUND:  # within rounding of a level: that level, exactly
        return replace(solution, values={**solution.values, "metallic": float(round(m))}), []
    level = float(round(m))
    rest = tuple(n for n in solution.free if n != "metallic")
    trial = next((h for h in held if h.values.get("metallic") == level), None)
    if trial is None:
        if run.out_of_time():
            return solution, []
        trial = solve_from(run, f"solve (metallic {level:.0f})", {**solution.values, "metallic": level}, solution.gain,
                           rest, run.options.elimination_steps, DECISION_OFFSET, deciding((1.0 + AMBIGUOUS_GAIN) * solution.loss))
    if trial.loss > (1.0 + AMBIGUOUS_GAIN) * solution.loss:
        return solution, [f"metallic {m:.2f}: the photos need a value between 0 and 1 (a semi-metal or a contaminated "
                          f"metal: held at {level:.0f}, the loss is {trial.loss / solution.loss - 1:.1%} higher)"]
    if not run.out_of_time():  # the decision's precision is coarse: on to the fit's
        trial = solve_from(run, "solve (metallic held)", trial.values, trial.gain, rest, max_steps)
    note = (f"metallic {m:.2f} fits no better than {level:.0f} (losses {solution.loss:.3g} and {trial.loss:.3g}): "
            f"{level:.0f} is written, as spec 2.4 asks of all but semi-metals")
    return replace(trial, free=solution.free), [note]


def _srgb(color) -> list[float]:
    return [float(c) for c in linear_to_srgb(np.asarray(color, float))]


def finish(
    run: _Run, every_pixel: _Run, solution: Solution, left_out: dict, ambiguous_with: list[dict], notes: list[str],
    resampled: _Run | None = None,
) -> FitResult:
    """Uncertainties (on the solve's pixels), the written values, the verdict
    and the final loss (on every pixel). ``resampled``: the solve's pixels
    shaded at half the subpixels (twice, where that is one), to estimate
    the model's own discretisation error.
    A fit the time limit stopped before its local solve gets no uncertainties:
    its values are a grid point, where Gauss-Newton's say nothing."""
    objective = run.objective(solution.free, solution.values)
    final = every_pixel.objective(solution.free, solution.values)
    every_pixel.renderer.set(solution.values)
    images = every_pixel.renderer.render(spp=run.options.check_spp, seed=run.options.seed + 2)
    final_loss = loss_of(np.concatenate(final.residual_parts(images, solution.gain)))
    run.record("final", final_loss)
    unrefined = solution.reason == "not solved"
    if unrefined:
        names = [n for n in objective.packing.names if n in objective.free] + (["exposure_gain"] if run.fit_gain else [])
        uncertainty, traded = dict.fromkeys(names), []
        notes = [*notes, "the time limit ended the fit before the local solve: these are the grid search's values"]
        solution = replace(solution, reason="time limit")
    else:
        uncertainty, traded = _uncertainties(run, every_pixel, objective, final, solution, images, resampled)

    free = list(solution.free)
    reported = {}
    for name in FIT_NAMES:
        lobe = next(k for k, names in LOBES.items() if name in names)
        lobe_fitted = lobe != "core" and bool(set(LOBES[lobe]) & set(free))
        held_without_default = name in HELD and name not in free and PARAMETERS_BY_NAME[name].default is None
        # Fitted values; the rest of a fitted lobe (so the .mat renders as
        # fitted); held core values the spec has no default for.
        if name in free or lobe_fitted or held_without_default:
            v = solution.values[name]
            reported[name] = _srgb(v) if name in COLOR_NAMES else float(v)
    material = Material(material_type="common", **{n: (tuple(v) if isinstance(v, list) else v) for n, v in reported.items()})
    shown = [img * (solution.gain if t.fit_gain else 1.0) for img, t in zip(images, every_pixel.targets)]
    notes = [*notes, *_below_resolution(solution, getattr(run.renderer, "alpha_floor", 0.0))]
    result_verdict = verdict(final.terms, shown, {**reported}, uncertainty, free, ambiguous_with, notes, traded, unrefined,
                             left_out)
    return FitResult(
        material=material,
        fitted=free,
        left_out=left_out,
        values=reported,
        uncertainty=uncertainty,
        trace=run.trace,
        fit_loss=solution.loss,
        final_loss=final_loss,
        time_s=run.elapsed(),
        gain=solution.gain if run.fit_gain else None,
        solver=run.options.solver,
        steps=run.steps,
        reason=solution.reason,
        renders=shown,
        verdict=result_verdict,
        checked=list(every_pixel.targets),
    )


def _uncertainties(
    run: _Run, every_pixel: _Run, objective: Objective, final: Objective, solution: Solution, images: list,
    resampled: _Run | None,
) -> tuple[dict, list]:
    """Each free parameter's standard error, as written (sRGB for colours;
    None where not determined), and the pairs that trade against each other."""
    theta = objective.packing.pack(solution.values, solution.gain)
    r, J = objective.jacobian(theta)
    keep = np.concatenate([objective.packing.columns(objective.free), [J.shape[1] - 1] if run.fit_gain else []]).astype(int)
    J = J[:, keep]
    # A stratified subset of n of N pixels: the variance of the estimate falls as 1/N.
    subset = np.sqrt(sum(p.mask.sum() for p in objective.terms) / sum(p.mask.sum() for p in final.terms))

    # In the physical values themselves: in theta a value at its bound has a
    # vanishing column.
    physical_J = J / objective.packing.derivative(theta)[keep]
    sigma = _uncertainty(objective, physical_J, r) * subset
    if resampled is not None:
        # Shading a pixel at k x k points errs about as C / k (measured against
        # the path tracer: 0.35 %, 0.17 %, 0.07 % at k = 2, 4, 8), so the change
        # to k' points, C (1/k' - 1/k), gives the error at k: the change times
        # k' / (k - k') (at k' = 1 for k = 2, the change itself). The parameters
        # it moves, by the Gauss-Newton step that absorbs it, add to the uncertainty.
        k, other = run.renderer.subpixels, resampled.renderer.subpixels
        shaded = resampled.objective(solution.free, solution.values)
        resampled.renderer.set(solution.values)
        error = (shaded.pixel_residuals(shaded.pixels(), solution.gain) - r) * other / (k - other)
        shift, *_ = np.linalg.lstsq(physical_J, error, rcond=None)
        # And the model's accuracy against the path tracer that the photos
        # are compared with in our round trips (tests/test_deferred.py holds
        # channel sums to MODEL_ACCURACY): a render brighter by that much
        # moves, above all, the base colour.
        objective.renderer.set(solution.values)
        brighter = objective.pixel_residuals([x * (1.0 + MODEL_ACCURACY) for x in objective.pixels()], solution.gain) - r
        bias, *_ = np.linalg.lstsq(physical_J, brighter, rcond=None)
        # Model error: renderers that agree on every parameter still differ
        # in how the light spreads between a sample's highlights and its body
        # (a diffuse model's falloff, a multiple-scattering term): a render
        # whose brighter pixels are brighter, and darker ones darker, by
        # MODEL_SHAPE_ERROR RMS. A parameter that such a difference moves
        # beyond its stated accuracy is not fixed by the photos of a real
        # sample (under point lights, a rough dielectric's roughness).
        shaped = [x * (1.0 + MODEL_SHAPE_ERROR * _brightness_rank(x)) for x in objective.pixels()]
        shape, *_ = np.linalg.lstsq(physical_J, objective.pixel_residuals(shaped, solution.gain) - r, rcond=None)
        sigma = np.sqrt(sigma**2 + shift**2 + bias**2 + shape**2)
    if every_pixel is not run and any(quadrature_lights(t) for t in objective.targets):
        # Likewise the quadrature of area and environment lights: the check's
        # renders use four times the directions (half the error), so their
        # change from the solve's is about the solve's own error, and the
        # step that absorbs it moves the parameters as that error does.
        error = objective.pixel_residuals([img[p.mask] for img, p in zip(images, objective.terms)], solution.gain) - r
        shift, *_ = np.linalg.lstsq(physical_J, error, rcond=None)
        sigma = np.sqrt(sigma**2 + shift**2)
    uncertainty, i = {}, 0
    for name, size in zip(objective.packing.names, objective.packing.sizes):
        if name not in objective.free:
            continue
        s = sigma[i : i + size]
        if name in COLOR_NAMES:  # to sRGB-encoded values, as written
            lin = np.asarray(solution.values[name])
            h = 1e-6
            slope = (linear_to_srgb(np.clip(lin + h, 0, 1)) - linear_to_srgb(np.clip(lin - h, 0, 1))) / (2 * h)
            uncertainty[name] = [float(v) for v in s * slope]
        else:
            uncertainty[name] = float(s[0])
        i += size
    if run.fit_gain:
        uncertainty["exposure_gain"] = float(sigma[-1])
    # Not determined at all: null in the report (JSON has no infinity).
    uncertainty = {k: _finite_or_none(v) for k, v in uncertainty.items()}
    columns = [n for n, size in zip(objective.packing.names, objective.packing.sizes) if n in objective.free for _ in range(size)]
    return uncertainty, traded_pairs(physical_J, columns + (["exposure_gain"] if run.fit_gain else []))


def _below_resolution(solution: Solution, alpha_floor: float) -> list[str]:
    """Notes on fitted roughnesses whose lobe is narrower than the photos
    resolve: deferred shading floors GGX alpha there, and any smaller value
    looks the same (their uncertainty is then unbounded)."""
    floor = float(np.sqrt(alpha_floor))
    return [
        f"{name} {solution.values[name]:.3f} is below what these photos resolve ({floor:.3f}: a highlight narrower "
        "than the pixels' spacing looks the same at any smaller roughness)"
        for name in ("roughness", "clearcoat_roughness")
        if name in solution.free and solution.values[name] < floor and (name == "roughness" or solution.values.get("clearcoat", 0.0) > 0.0)
    ]


#: Relative accuracy of deferred shading's renders (channel sums against the
#: path tracer, tests/test_deferred.py).
MODEL_ACCURACY = 3e-3
#: RMS of the model error in the spread of light between highlight and body
#: that the uncertainties allow for (see :func:`_uncertainties`): the
#: difference of independent renderers drawing the same parameters
#: (benchmarks/independent/README.md's validation: Cycles against omats-fit,
#: 1.2 % for a white diffuse and 1.3 % for a rough steel under point lights).
MODEL_SHAPE_ERROR = 0.01
#: Side of the pixel blocks whose residuals are taken as correlated.
CLUSTER_BLOCK = 8


def _brightness_rank(pixels: np.ndarray) -> np.ndarray:
    """Each pixel's brightness rank among ``pixels`` (n, 3), centred and
    scaled to unit RMS (uniform on [-sqrt 3, sqrt 3]), as a column."""
    order = np.argsort(np.argsort(pixels.sum(axis=1)))
    u = (order + 0.5) / max(len(order), 1) - 0.5
    return (u * np.sqrt(12.0))[:, None]


def _uncertainty(objective: Objective, jacobian: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Standard errors of the parameters (``jacobian``'s columns).

    What is left after a fit is mostly not noise but smooth model error
    (shading a pixel at a few points, a camera a little off): larger in the
    highlights than in the body, and alike over neighbouring pixels. So the
    covariance is the cluster-robust sandwich over blocks of
    :data:`CLUSTER_BLOCK` pixels (``_solve.sandwich_uncertainty``), not
    Gauss-Newton's, which assumes independent residuals of one size. Where the
    photos are noisier than the fit is close, the noise they imply is used
    instead, pixel by pixel."""
    if r.size <= jacobian.shape[1]:
        return np.full(jacobian.shape[1], np.inf)
    expected = _noise_floor_residuals(objective, r)
    if expected is not r:
        return sandwich_uncertainty(jacobian, expected, np.arange(r.size))
    return sandwich_uncertainty(jacobian, r, _pixel_blocks(objective))


def _pixel_blocks(objective: Objective) -> np.ndarray:
    """Per residual, the index of its pixel's block (each photo's own)."""
    b, out, offset = CLUSTER_BLOCK, [], 0
    for p in objective.terms:
        height, width = (n // b + 1 for n in p.mask.shape)
        ys, xs = np.nonzero(p.mask)  # the residuals' pixel order
        out.append(np.repeat(offset + (ys // b) * width + xs // b, 3))
        offset += height * width
    return np.concatenate(out)


def _finite_or_none(v):
    if isinstance(v, list):
        return [_finite_or_none(c) for c in v]
    return float(v) if np.isfinite(v) else None


def _noise_floor_residuals(objective: Objective, r: np.ndarray) -> np.ndarray:
    """Residuals for the uncertainty: the fit's own, or, where the photos are
    noisier than the fit is close, residuals of the size their noise implies."""
    expected = []
    for p in objective.terms:
        noise = float(getattr(p.target, "noise", 0.0) or 0.0)
        y = p.target.image[p.mask]
        expected.append((p.scale * noise / (p.tau + y)).ravel())
    expected = np.concatenate(expected)
    if np.dot(expected, expected) > np.dot(r, r):
        return expected
    return r


# ---- Entry points ----------------------------------------------------------


def choose_renderer(sample, options: FitOptions) -> tuple[str, str]:
    """``(renderer, why)``."""
    if options.renderer in ("deferred", "path"):
        return options.renderer, "chosen on the command line"
    if getattr(sample, "interreflection", False):
        return "path", "the capture says the sample reflects light onto itself (interreflection = true)"
    return "deferred", "the sample receives light from the rig only (no interreflection): shaded directly, deterministic"


def make_renderer(kind: str, sample, targets: Sequence[Target], values: dict, subpixels: int = 2,
                  light_samples: int = DEFAULT_LIGHT_SAMPLES):
    """The renderer of the targets' views; deferred shading shades only the
    pixels the targets weigh, at ``subpixels`` x ``subpixels`` rays each, with
    ``light_samples`` directions per pixel for area and environment lights."""
    views = [t.view for t in targets]
    if kind == "deferred":
        masks = [t.weight > 0 for t in targets]
        return DeferredRenderer(sample, views, omats2_bsdf(values), pixel_masks=masks, subpixels=subpixels, n_light_samples=light_samples)
    # Light that bounced off the sample once more, where it reflects onto itself.
    return ViewRenderer(sample, views, omats2_bsdf(values), max_depth=4 if sample.interreflection else 2)


@one_blas_thread()
def fit_targets(sample, targets: Sequence[Target], options: FitOptions = FitOptions(), progress: Callable | None = None) -> FitResult:
    """Fit a Common OMATS2 material to ``targets``; see the module docstring."""
    free, lobes, start, left_out = plan(options)
    kind, why = choose_renderer(sample, options)

    log = _Log()  # the clock starts here: building the renderers counts against the time limit

    def stage(subset, values, subpixels=options.subpixels, light_samples=DEFAULT_LIGHT_SAMPLES):
        # ``values``: half the BSDF part of an area or environment light's
        # directions is drawn for them, so they are as near the answer as is known.
        started = time.perf_counter()
        renderer = make_renderer(kind, sample, subset, values, subpixels, light_samples)
        return renderer, subset, time.perf_counter() - started

    # The solve's step depends only on the parameter count, known already:
    # the command line and fit_capture compile it while the photos are read;
    # called alone, the fit compiles it while the search renders.
    fit_gain = any(t.fit_gain for t in targets)
    n_params = parameter_count(options, fit_gain)
    compiling = start_compiling(options, fit_gain)
    # One ray per pixel, and a coarser quadrature, are enough to rank the basins.
    renderer, subset, build_s = stage(subsample(targets, search_pixels(targets)), start, 1, SEARCH_LIGHT_SAMPLES)
    run = _Run(renderer, subset, options, progress, log, build_s)
    candidates, entering, screened = search(run, start, free, lobes)
    searched = run
    left_out.update(screened)
    if not run.out_of_time():  # else no solve follows: the search's pixels serve the rest
        run = run.stage(*stage(subsample(targets, SOLVE_PIXELS), candidates[0].values))

    free_all = free + [n for lobe in entering for n in LOBES[lobe] if options.fit is None or n in options.fit]
    points = starts(candidates, entering, free, getattr(run.renderer, "alpha_floor", 0.0))
    best = Solution(points[0].values, points[0].gain, tuple(free_all), points[0].loss)
    compiling.join(timeout=run.remaining())
    if run.can_solve(n_params):
        best = solve_from(run, "solve", best.values, best.gain, best.free, options.max_steps)
    if options.fit is None:
        # Deferred shading shades only the search's pixels: its solves there cost less.
        screen = searched if kind == "deferred" and searched is not run else None
        best, dropped = select_lobes(run, best, entering, screen)
        left_out.update(dropped)
    other = None
    if len(points) > 1 and not run.out_of_time():
        other = solve_other_kind(run, points[1], best, entering, options.max_steps)
    chosen, ambiguous_with, notes = resolve_ambiguity(run, best, other)
    if chosen is other and not run.out_of_time():
        chosen = refine_held_kind(run, other, options.max_steps)
    at_levels = [other] if other is not None else []  # solved with metallic held at 0 or 1
    chosen, snapped = snap_metallic(run, chosen, at_levels, options.max_steps)
    # The final loss, the verdict and the report: every pixel, and under area
    # or environment lights a finer quadrature, whose own error (about 5 %
    # RMS per pixel at the solve's 128 directions) would pass for misfit.
    every_pixel = run
    quadrature = any(quadrature_lights(t) for t in targets)
    if quadrature or any(a is not b for a, b in zip(run.targets, targets)):
        samples = CHECK_LIGHT_SAMPLES if quadrature else DEFAULT_LIGHT_SAMPLES
        if run.has_time_for(run.build_estimate(targets, options.subpixels, samples)):
            every_pixel = run.stage(*stage(list(targets), chosen.values, light_samples=samples))
        elif _pixels(run.targets) < _pixels(targets):  # its renderer alone would overrun the limit (1 s of 48 photos of 176 px)
            notes = [*notes, f"the time limit left no time to check every pixel: the loss, the verdict and the pictures are "
                             f"of the {_pixels(run.targets)} pixels the fit used (of {_pixels(targets)})"]
        else:
            notes = [*notes, f"the time limit left no time for the final check's finer quadrature ({samples} directions per "
                             "pixel for area and environment lights): the loss and the verdict are of the fit's own"]
    # The shading's own error, from the solve's pixels at other subpixels:
    # half as many where that is one or more (a quarter of the rays; twice as
    # many took 0.16 s of the lacquer's 1.4 s fit). Near the time limit the
    # uncertainties leave it out.
    other = options.subpixels // 2 or 2 * options.subpixels
    late = not run.has_time_for(run.build_estimate(run.targets, other, DEFAULT_LIGHT_SAMPLES))
    if late and chosen.reason != "not solved":  # unsolved, it has no uncertainties at all
        notes = [*notes, "the time limit ended the fit: the uncertainties leave out the shading's own error"]
    resampled = run.stage(*stage(run.targets, chosen.values, other)) if kind == "deferred" and not late else None
    result = finish(run, every_pixel, chosen, left_out, ambiguous_with, [*notes, *snapped], resampled)
    held = hold_undetermined_metallic(run, chosen, result, at_levels, options.max_steps)
    if held is not None:  # it replaces what snap_metallic said, if it explains the photos as well
        at_level, note = held
        result_at_level = finish(run, every_pixel, at_level, left_out, ambiguous_with, [*notes, note], resampled)
        if result_at_level.verdict["status"] != "poor_fit" or result.verdict["status"] == "poor_fit":
            result = result_at_level
    result.renderer, result.renderer_reason = kind, why
    return result


def hold_undetermined_metallic(run: _Run, solution: Solution, result: FitResult, known: Sequence[Solution],
                               max_steps: int) -> tuple[Solution, str] | None:
    """A metallic between 0 and 1 that the photos do not fix (its
    uncertainty, model error included, beyond omats-fit's stated accuracy)
    is no evidence of a semi-metal: the fit held at the nearer level (from
    ``known``'s solution at that level where there is one, the other kind's),
    and the note that says so; None where metallic is at a level or fixed.
    The caller keeps it only where it explains the photos too."""
    m = solution.values.get("metallic", 0.0)
    status = result.verdict.get("parameters", {}).get("metallic")
    if status not in ("unconstrained", "ambiguous") or not AT_BOUND < m < 1.0 - AT_BOUND or run.out_of_time():
        return None
    level = float(round(m))
    rest = tuple(n for n in solution.free if n != "metallic")
    start = next((k for k in known if k.values.get("metallic") == level), None)
    start = start or replace(solution, values={**solution.values, "metallic": level})
    held = solve_from(run, "solve (metallic held)", start.values, start.gain, rest, max_steps)
    sigma = result.uncertainty.get("metallic")
    given = f" (+-{sigma:.2f})" if isinstance(sigma, float) else ""
    note = (f"metallic {m:.2f} is not fixed by these photos{given}: {level:.0f} is written, as spec 2.4 asks of all "
            "but semi-metals")
    return replace(held, free=solution.free), note


def _pixels(targets: Sequence[Target]) -> int:
    return sum(int(np.count_nonzero(t.weight)) for t in targets)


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


def fit_capture(capture, options: FitOptions = FitOptions(), *, resolution: int = DEFAULT_RESOLUTION, progress=None):
    """Fit a Common material to a capture's photos. Returns ``(result, targets)``."""
    compiling = start_compiling_for(capture, options)  # while the photos are read
    targets = photo_targets(capture, resolution=resolution)
    compiling.join()  # not under way beside the fit, whose clock starts then
    return fit_targets(capture.sample, targets, options, progress), targets


__all__ = ["FIT_NAMES", "FitOptions", "FitResult", "MARGIN", "Objective", "Packing", "fit_capture", "fit_targets"]
