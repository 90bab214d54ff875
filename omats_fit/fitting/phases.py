"""The phases of a Common fit (:mod:`.common_fit` says what each does), over explicit run
state: plan, search, solve, lobe selection, ambiguities, metallic snapping, and the finish.
What the answer writes after that (lobes left out, second explanations, a metallic held at a
level) is :mod:`.lobe_choice`'s."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from ..common.color import linear_to_srgb
from ..mat.material import PARAMETERS_BY_NAME, Material
from ..render.scene_material import COLOR_NAMES, LOBES
from .adam import ADAM_STEPS, adam_solve
from .objective import loss_of
from .search import Candidate, grid_search
from .solve import solve
from .state import SOLVER_ATOL, SOLVER_RTOL, Solution, _Run
from .types import FIT_NAMES, HELD, LOBE_START, FitOptions, FitResult
from .uncertainty import MODEL_SHAPE_ERROR, _below_resolution, _uncertainties
from .verdict import AT_BOUND, verdict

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


#: Besides the best grid point, the local solve starts from the best point
#: of at most this many other lobe shapes (:func:`other_shapes`).
OTHER_SHAPES = 2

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


def choose_renderer(sample, options: FitOptions) -> tuple[str, str]:
    """``(renderer, why)``."""
    if options.renderer in ("deferred", "path"):
        return options.renderer, "chosen on the command line"
    if getattr(sample, "interreflection", False):
        return "path", "the capture says the sample reflects light onto itself (interreflection = true)"
    return "deferred", "the sample receives light from the rig only (no interreflection): shaded directly, deterministic"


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
            why = f"no gain on these photos: explained as well without it (it lowers the loss by at most {max(gain, 0.0):.1%})"
            left_out.update({n: why for n in LOBES[lobe]})
    # The solves start from points without the lobes left out: the written
    # material has none of them (a best point under a coat that gained under
    # 1 % once started a solve that kept the coat, unwritten).
    kept = [c for c in candidates if all(c.values.get(lobe, 0.0) == 0.0 for lobe in lobes if lobe not in entering)]
    return kept, entering, left_out


def starts(candidates: list[Candidate], lobes: list[str], free: list[str], alpha_floor: float = 0.0) -> list[Candidate]:
    """The best candidate, and the best of the other kind (metal or
    dielectric) when metallic is free and it is within
    :data:`OTHER_KIND_RATIO`; each made a start by :func:`as_start`."""
    first = candidates[0]
    chosen = [as_start(first, candidates, lobes, alpha_floor)]
    if "metallic" in free:
        other = next((c for c in candidates if c.is_metal != first.is_metal), None)
        if other is not None and other.loss <= OTHER_KIND_RATIO * first.loss:
            chosen.append(as_start(other, candidates, lobes, alpha_floor))
    return chosen


def as_start(c: Candidate, candidates: Sequence[Candidate], lobes: Sequence[str], alpha_floor: float = 0.0) -> Candidate:
    """A grid point as a local solve's start: the entering ``lobes`` it lacks
    at their best grid values, every value :data:`START_MARGIN` inside the
    bounds, and roughnesses above the renderer's GGX alpha floor (below it
    they have no derivative, and a solve started there stays: a coat of
    roughness 0.054 stayed at the grid's 0.03)."""
    lowest = 1.05 * float(np.sqrt(alpha_floor))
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


def _lobe_shape(c: Candidate) -> tuple:
    """The lobe layer a grid point is on, by the lobes' roughness: the shape
    of their highlight, which a weight or a gain cannot change."""
    return (c.values.get("clearcoat_roughness") if c.values.get("clearcoat", 0.0) > 0 else None,
            c.values.get("sheen_roughness") if c.values.get("sheen", 0.0) > 0 else None)


def other_shapes(candidates: Sequence[Candidate], lobes: Sequence[str], alpha_floor: float = 0.0) -> list[Candidate]:
    """Starts besides the best grid point: the best point of each other lobe
    shape (:func:`_lobe_shape`) of the same kind, within
    :data:`OTHER_KIND_RATIO` of the best, at most :data:`OTHER_SHAPES`, best
    first. The grid's weights are coarse (a full coat or 0.3), and with an
    unknown exposure a coat's weight trades against the gain: on a 48-photo
    lacquer (coat 0.6 of roughness 0.1) the best point was a full coat of 0.2,
    whose solve ended in a local minimum 25 times the truth's loss after 19
    steps; from the best full coat of 0.1, 2.7 times worse on the grid, the
    solve reached the truth in 9."""
    if not lobes:
        return []
    first = candidates[0]
    seen, out = {_lobe_shape(first)}, []
    for c in candidates[1:]:
        shape = _lobe_shape(c)
        if c.is_metal != first.is_metal or shape in seen or c.loss > OTHER_KIND_RATIO * first.loss:
            continue
        seen.add(shape)
        out.append(as_start(c, candidates, lobes, alpha_floor))
        if len(out) == OTHER_SHAPES:
            break
    return out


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


def solve_other_shapes(run: _Run, best: Solution, others: Sequence[Candidate], max_steps: int) -> Solution:
    """``best``, or the solve from one of ``others`` (:func:`other_shapes`)
    that ends below it: each solved until it is clearly above the lowest
    loss so far, or to a decision's precision (the caller solves the
    answer on to the fit's)."""
    for start in others:
        if run.out_of_time():
            break
        trial = solve_from(run, "solve (other lobe shape)", start.values, start.gain, best.free, max_steps, DECISION_OFFSET,
                           deciding(best.loss, below=False))
        if trial.loss < best.loss:
            best = trial
    return best


def solve_other_kind(run: _Run, point: Candidate, best: Solution, lobes: list[str], max_steps: int) -> Solution:
    """The best explanation of the other kind: from its best grid point, with
    metallic held at that point's level (left free, a solve from a dielectric
    start may slide into the metal's basin, and the alternative would go
    untested) and the lobes ``best`` kept."""
    dropped = {lobe: 0.0 for lobe in lobes if not set(LOBES[lobe]) & set(best.free)}
    free = tuple(n for n in best.free if n != "metallic")
    # Stopped early only when clearly worse: below the threshold, which kind is better matters.
    decided = deciding(alike_bound(run, best.loss), below=False)
    other = solve_from(run, "solve (other kind)", {**point.values, **dropped}, point.gain, free, max_steps, DECISION_OFFSET,
                       decided)
    return replace(other, free=best.free)


def select_lobes(run: _Run, solution: Solution, lobes: list[str], screen: _Run | None = None,
                 candidates: Sequence[Candidate] = ()) -> tuple[Solution, dict]:
    """Backward elimination: each lobe in turn is removed (weight 0) and the
    rest refitted; a lobe that does not pay by :data:`LOBE_GAIN` goes.
    With ``screen`` (the search's pixels, whose solves cost a fifth), the
    test runs there first, and again on ``run``'s pixels only when it comes
    within a factor :data:`CONFIRM` of :data:`LOBE_GAIN`. ``candidates``: the
    grid's points, whose best without the lobe may start its refit
    (:func:`start_without`)."""
    left_out = {}
    for lobe in lobes:
        if run.out_of_time() or not set(LOBES[lobe]) & set(solution.free):
            continue
        rest = tuple(n for n in solution.free if n not in LOBES[lobe])
        phase = f"without {lobe}"
        # On run's pixels the solution's loss is its own, unless it is a grid point's (of the search's pixels).
        own = solution.loss if solution.reason != "not solved" else run.loss_at(solution)
        where, loss = (run, own) if screen is None else (screen, screen.loss_at(solution))
        trial = start_without(where, solution, lobe, candidates)
        increase, without = _increase_without(where, trial, loss, rest, phase)
        if where is screen and 1.0 / CONFIRM < increase / LOBE_GAIN < CONFIRM and not run.out_of_time():
            where = run
            increase, without = _increase_without(run, start_without(run, solution, lobe, candidates), own, rest, phase)
        if increase < LOBE_GAIN:
            why = f"no improvement worth its parameters (fits within {max(increase, 0.0):.1%} without it)"
            left_out.update({n: why for n in LOBES[lobe]})
            if not run.out_of_time():  # solved on to the fit's precision
                solution = solve_from(run, phase, without.values, without.gain, rest, run.options.elimination_steps)
            else:  # its values are the answer, with their loss on the fit's pixels
                solution = without if where is run else replace(without, loss=run.loss_at(without))
    return solution, left_out


def start_without(run: _Run, solution: Solution, lobe: str, candidates: Sequence[Candidate] = ()) -> Solution:
    """Where the refit without ``lobe`` starts: of ``solution`` with the
    lobe's weight at 0, that with a coat's roughness given to the base, and
    the core (base colour, metallic, roughness, gain) of the best grid point
    without the lobe beside ``solution``'s other lobes, the one that renders
    closest to the photos on ``run``'s pixels. A lobe reshapes the
    base it sits on: a sharp coat over a rough base, with the coat taken
    away, leaves a base whose highlight is far too wide and dim, in a basin
    the decision's short refit cannot leave (a glossy dielectric's coat
    "paid" 7000 % that way; from the grid's base without it, 2 %)."""
    zeroed = replace(solution, values={**solution.values, lobe: 0.0}, reason="not solved")
    starts = [zeroed]
    if lobe == "clearcoat" and "clearcoat_roughness" in solution.values:
        # The coat's highlight drawn by the base's own specular (a dielectric's
        # has the coat's Fresnel): Cycles' blue glossy (0.08) under the sky, a
        # full coat of 0.08 over a base of 0.89 taken off, was refitted from
        # the base's 0.89 to 50 times the loss in 15 steps.
        starts.append(replace(zeroed, values={**zeroed.values, "roughness": solution.values["clearcoat_roughness"]}))
    # Of the same kind: under a sky, a half metal's sharp base passed for a dark blue paint's coat on the
    # search's pixels, and the coat went; on every pixel that fit missed by 15 %.
    kind = solution.values.get("metallic")
    plain = [c for c in candidates if c.values.get(lobe, 0.0) == 0.0 and c.values.get("metallic") == kind]
    if plain:
        best = as_start(min(plain, key=lambda c: c.loss), [], [], getattr(run.renderer, "alpha_floor", 0.0))
        core = {n: best.values[n] for n in LOBES["core"] if n in best.values}
        starts.append(replace(zeroed, values={**zeroed.values, **core}, gain=best.gain))
    return min(starts, key=lambda s: run.loss_at(s)) if len(starts) > 1 else zeroed


def _increase_without(run: _Run, trial: Solution, loss: float, rest: tuple, phase: str) -> tuple[float, Solution]:
    """The loss of ``trial`` (a lobe's weight at 0, from :func:`start_without`)
    with the ``rest`` refitted on ``run``'s pixels, relative to ``loss``, the
    loss with the lobe there; and that refit."""
    without = solve_from(run, phase, trial.values, trial.gain, rest, run.options.elimination_steps, DECISION_OFFSET,
                         deciding((1.0 + LOBE_GAIN) * loss))
    return (without.loss - loss) / max(loss, 1e-300), without


def resolve_ambiguity(run: _Run, best: Solution, other: Solution | None) -> tuple[Solution, list[dict], list[str]]:
    """The metal and the dielectric: when both fit alike (:func:`fit_alike`),
    the dielectric is chosen and the metal reported."""
    if other is None:
        return best, [], []
    if other.loss < best.loss:
        best, other = other, best
    if not fit_alike(run, best.loss, other.loss):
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
    alike (:func:`fit_alike`) with the value between."""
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
                           rest, run.options.elimination_steps, DECISION_OFFSET, deciding(alike_bound(run, solution.loss)))
    if trial.loss > alike_bound(run, solution.loss):
        return solution, [f"metallic {m:.2f}: the photos need a value between 0 and 1 (a semi-metal or a contaminated "
                          f"metal: held at {level:.0f}, the loss is {trial.loss / solution.loss - 1:.1%} higher)"]
    if not run.out_of_time():  # the decision's precision is coarse: on to the fit's
        trial = solve_from(run, "solve (metallic held)", trial.values, trial.gain, rest, max_steps)
    note = (f"metallic {m:.2f} fits no better than {level:.0f} (losses {solution.loss:.3g} and {trial.loss:.3g}): "
            f"{level:.0f} is written, as spec 2.4 asks of all but semi-metals")
    return replace(trial, free=solution.free), [note]


def canonical_sheen(values: dict, free: Sequence[str] = ("sheen", "sheen_color")) -> dict:
    """``values`` with the sheen written as its strength, where the fit freed
    both its weight and colour (held ones are written as given): the colour's
    largest channel 1 (linear, so 1 in sRGB too) and the weight the product. A render
    depends on ``sheen * sheen_color`` alone (the lobe, and the albedo scaling
    by ``sheen * max(sheen_color)``), so the pair trades at correlation 1 and a
    weight alone says nothing: Cycles' black gloss plastic came back with
    sheen 0.15 of colour 0.056, a sheen of strength 0.008."""
    color = values.get("sheen_color")
    if color is None or not values.get("sheen") or not {"sheen", "sheen_color"} <= set(free):
        return values
    top = float(np.max(color))
    if top <= 0.0:
        return {**values, "sheen": 0.0, "sheen_color": (1.0, 1.0, 1.0)}
    return {**values, "sheen": float(values["sheen"]) * top, "sheen_color": tuple(float(c) / top for c in color)}


def _srgb(color) -> list[float]:
    return [float(c) for c in linear_to_srgb(np.asarray(color, float))]


def finish(
    run: _Run, every_pixel: _Run, solution: Solution, left_out: dict, ambiguous_with: list[dict], notes: list[str],
    resampled: _Run | None = None, unshown: dict | None = None,
) -> FitResult:
    """Uncertainties (on the solve's pixels), the written values, the verdict
    and the final loss (on every pixel). ``resampled``: the solve's pixels
    shaded at half the subpixels (twice, where that is one), to estimate
    the model's own discretisation error.
    A fit the time limit stopped before its local solve gets no uncertainties:
    its values are a grid point, where Gauss-Newton's say nothing.
    ``unshown``: lobes left out that the photos do not show absent
    (:func:`.lobe_choice.drop_unneeded_lobes`), with why; the verdict names them."""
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
    written = canonical_sheen(solution.values, solution.free)
    reported = {}
    for name in FIT_NAMES:
        lobe = next(k for k, names in LOBES.items() if name in names)
        lobe_fitted = lobe != "core" and bool(set(LOBES[lobe]) & set(free))
        held_without_default = name in HELD and name not in free and PARAMETERS_BY_NAME[name].default is None
        # Fitted values; the rest of a fitted lobe (so the .mat renders as
        # fitted); held core values the spec has no default for.
        if name in free or lobe_fitted or held_without_default:
            v = written[name]
            reported[name] = _srgb(v) if name in COLOR_NAMES else float(v)
    material = Material(material_type="common", **{n: (tuple(v) if isinstance(v, list) else v) for n, v in reported.items()})
    shown = [img * (solution.gain if t.fit_gain else 1.0) for img, t in zip(images, every_pixel.targets)]
    notes = [*notes, *_below_resolution(solution, getattr(run.renderer, "alpha_floor", 0.0))]
    result_verdict = verdict(final.terms, shown, {**reported}, uncertainty, free, ambiguous_with, notes, traded, unrefined,
                             left_out, unshown)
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


def model_error_loss(run: _Run) -> float:
    """The loss a residual of :data:`MODEL_SHAPE_ERROR` RMS on every pixel
    of ``run`` would have: what the model's own error (independent
    renderers drawing the same material differ by about that much) leaves
    on a material fitted right. Two explanations whose losses differ by less
    than this are alike, and a lobe that lowers the loss by less explains
    nothing the model error could not."""
    weight = 0.0  # twice the loss of unit residuals: each photo's residuals are scaled to count the same
    for t in run.targets:
        inside = t.weight[t.weight > 0]
        weight += float(np.mean(inside)) if inside.size else 0.0
    return 0.5 * MODEL_SHAPE_ERROR**2 * weight


def alike_bound(run: _Run, loss: float) -> float:
    """The highest loss that fits alike with ``loss`` (:func:`fit_alike`)."""
    return loss + max(AMBIGUOUS_GAIN * loss, model_error_loss(run))


def fit_alike(run: _Run, loss: float, other: float) -> bool:
    """Whether two losses on ``run``'s pixels fit alike: within
    :data:`AMBIGUOUS_GAIN` of the lower, or within what the model's own error
    explains (:func:`model_error_loss`). On photos no model explains exactly,
    a fixed fraction of the loss is not enough: a black rubber by Cycles
    under a studio map fitted as a metal 12 % better than as a dielectric,
    a difference a 1 % model error leaves three times over."""
    return abs(other - loss) <= max(AMBIGUOUS_GAIN * min(loss, other), model_error_loss(run))
