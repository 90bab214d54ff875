"""Which lobes and which metallic level a Common fit writes, once it is solved:
a lobe that only model error pays for is left out, a highlight gets its second
explanation (a coat over a rougher base; the base's own specular at a coat's
width), a metal of a colour no metal has meets the dielectric, a metallic
the photos do not fix is held at a level (the dielectric where the two fit
alike), and every parameter those choices move is ``ambiguous``
(``docs/method.md``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from ..common.color import linear_to_srgb
from ..render.scene_material import LOBES
from .phases import (
    DECISION_OFFSET,
    alike_bound,
    as_start,
    canonical_sheen,
    deciding,
    fit_alike,
    model_error_loss,
    solve_from,
    start_without,
)
from .rim import rim_gain
from .search import ROUGHNESS_LEVELS, SHEEN_LEVELS, Candidate, project_points
from .state import Solution, _Run
from .types import FitResult
from .uncertainty import MODEL_SHAPE_ERROR
from .verdict import AT_BOUND, POOR_FIT_NOISE_FACTOR, POOR_FIT_RMS, PRECISION


def _solve_to_decide(run: _Run, phase: str, start, free: Sequence[str], max_steps: int, loss: float) -> Solution:
    """A solve of ``free`` from ``start`` (a Candidate or Solution), stopped
    as soon as it is clear whether it fits alike with ``loss``
    (:func:`alike_bound`): deciding needs no more precision than that."""
    return solve_from(run, phase, start.values, start.gain, free, max_steps, DECISION_OFFSET,
                      deciding(alike_bound(run, loss), below=False))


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


#: The least channel of a metal's base colour (its reflectance at normal
#: incidence, linear) over its greatest, below which no metal reflects: gold,
#: the most coloured, reflects about a third as much blue as red (Real-Time
#: Rendering, 4th ed., table 9.2: 1.00 0.78 0.34; brass 0.46 of its greatest,
#: copper 0.56, the other metals near grey). A "metal" more saturated is a
#: coloured dielectric whose reflection the metal's coloured specular mimics.
METAL_SATURATION_FLOOR = 0.2

#: The reflectance at normal incidence (a metal's base colour's greatest
#: channel, linear) at or below which a "metal" reflects no more than a
#: common dielectric: plastics and lacquers of IOR 1.4 to 1.65 reflect 0.03
#: to 0.06 there (OMATS2's dielectric 0.04); the darkest metal, titanium,
#: 0.54. Such a metal is a black dielectric's specular.
METAL_DARKEST = 0.06


#: How much more green or blue than red a metal reflects at most: zinc, the
#: bluest, 1.28 times (0.66 0.82 0.85, Real-Time Rendering's table); a
#: metal's reflectance is flat or falls toward short wavelengths (gold,
#: copper, brass). A bluer "metal" is a blue dielectric.
METAL_BLUE_RATIO = 1.5


def why_no_metal(base_color) -> str | None:
    """Why no real metal has ``base_color`` (linear) as its reflectance at
    normal incidence: too dark (:data:`METAL_DARKEST`), too saturated
    (:data:`METAL_SATURATION_FLOOR`) or blue or green
    (:data:`METAL_BLUE_RATIO`); None where some metal could."""
    c = np.asarray(base_color, float)
    top, least, red = float(np.max(c)), float(np.min(c)), float(c[0])
    if top <= METAL_DARKEST:
        return (f"its greatest channel {top:.3f}, linear, is a plastic's or a lacquer's, 0.03 to 0.06; the darkest "
                "metal's, titanium's, about 0.54")
    if least < METAL_SATURATION_FLOOR * top:
        return (f"its least channel {least / top:.2f} of its greatest, linear; gold's, the most coloured metal's, "
                "about 0.34")
    if top > METAL_BLUE_RATIO * red:
        return (f"it reflects {top / max(red, 1e-6):.2f} times as much green or blue as red; zinc, the bluest metal, "
                "1.28 times")
    return None


def is_metal_color(base_color) -> bool:
    """Whether some real metal could have ``base_color`` (linear) as its
    reflectance at normal incidence (:func:`why_no_metal`)."""
    return why_no_metal(base_color) is None


def refit_with_sheen(run: _Run, solution: Solution, result: FitResult, bases: Sequence[dict], free: tuple,
                     phase: str) -> Solution:
    """Another explanation of ``solution``'s photos: ``free`` solved from
    the best of ``bases`` (values), each bare and, where the answer has no
    sheen because the screen left it out, under each of
    :data:`.search.SHEEN_LEVELS` with sheen freed too (the screen's white
    grid levels can miss a coloured sheen); the base colour and gain
    projected, the best start of each group solved until it decides
    (:func:`_solve_to_decide`), the lower on to the fit's precision. Its
    ``free`` is the answer's, with sheen where it was added."""
    added = () if "sheen" in solution.free or not set(LOBES["sheen"]) <= set(result.left_out) else tuple(LOBES["sheen"])
    sheens = [{"sheen": w, "sheen_roughness": r, "sheen_color": (1.0, 1.0, 1.0)} for w, r in SHEEN_LEVELS]
    groups = {(): list(bases), added: [{**b, **level} for b in bases for level in sheens]} if added else {(): list(bases)}
    objective = run.objective(["base_color"], bases[0])
    alpha_floor = getattr(run.renderer, "alpha_floor", 0.0)
    solved = []
    for extra, points in groups.items():
        best = min(project_points(objective, points, solution.gain), key=lambda c: c.loss)
        start = as_start(best, [], ["sheen"] if extra else [], alpha_floor)
        solved.append((_solve_to_decide(run, phase, start, free + extra, run.options.elimination_steps, solution.loss), extra))
    trial, extra = min(solved, key=lambda t: t[0].loss)
    trial = solve_from(run, phase, trial.values, trial.gain, free + extra, run.options.max_steps)
    return replace(trial, free=tuple(solution.free) + extra)


def as_dielectric(run: _Run, solution: Solution, result: FitResult, candidates: Sequence[Candidate]) -> Solution:
    """The dielectric explanation of a metal's answer: metallic held at 0,
    with the answer's lobes (and sheen: a fabric's rim under Cycles' sheen
    was a saturated metal's Fresnel rim, and no grid point with sheen gained
    on it), from the answer's values or the best dielectric grid point's
    roughness (:func:`refit_with_sheen`)."""
    values = {**solution.values, "metallic": 0.0}
    grid = next((c for c in candidates if c.values.get("metallic") == 0.0), None)
    bases = [values] + ([{**values, "roughness": grid.values["roughness"]}] if grid is not None else [])
    free = tuple(n for n in solution.free if n != "metallic")
    return refit_with_sheen(run, solution, result, bases, free, "solve (a dielectric: no metal has that colour)")


def real_metal_or_dielectric(run: _Run, solution: Solution, result: FitResult, candidates: Sequence[Candidate],
                             refinish: Callable[[Solution, dict, dict], FitResult], unshown: dict
                             ) -> tuple[Solution, FitResult, dict]:
    """A metal whose base colour no metal has (:func:`why_no_metal`: too
    dark, too saturated, or blue) against the dielectric (:func:`as_dielectric`): the dielectric is
    written where it explains the photos (its verdict not ``poor_fit``, or
    both ``poor_fit`` and it fits better), with metallic and every parameter
    the two put apart ``ambiguous``, both values in the notes. Cycles' red
    velvet (a dielectric with sheen) came back a metal of base colour
    (0.58, 0.07, 0.08) linear, its least channel 0.11 of its greatest; its
    blue satin a metal under a coat, ``poor_fit`` at 7.2 % RMS, whose
    dielectric with sheen has a fifth of its loss. Where the dielectric fits
    better beyond :func:`fit_alike`, the photos chose it, and nothing is
    flagged. Returns the answer, its result and ``unshown``."""
    why = why_no_metal(solution.values["base_color"])
    if ("metallic" not in solution.free or solution.values.get("metallic", 0.0) < 0.5 or why is None
            or run.out_of_time()):
        return solution, result, unshown
    dielectric = as_dielectric(run, solution, result, candidates)
    c = np.asarray(solution.values["base_color"], float)
    increase = (dielectric.loss - solution.loss) / max(solution.loss, 1e-300)
    reason = (f"a metal of base colour {' '.join(f'{v:.3g}' for v in linear_to_srgb(c))} (sRGB) fits better (the "
              f"dielectric's loss is {increase:+.1%} higher), but no metal reflects such a light ({why}): the "
              "dielectric is written")
    opened = unshown
    if dielectric.loss > solution.loss or fit_alike(run, solution.loss, dielectric.loss):  # else the photos choose it
        moved = moved_between(dielectric, replace(solution, free=dielectric.free), "as a dielectric", "as a metal")
        opened = {**unshown, **moved, "metallic": reason}
    added = [n for n in dielectric.free if n not in solution.free]
    left_out = {k: v for k, v in result.left_out.items() if k not in added}
    candidate = refinish(dielectric, left_out, opened)
    poor = [r.verdict["status"] == "poor_fit" for r in (candidate, result)]
    if poor[0] and not (poor[1] and dielectric.loss < solution.loss):
        return solution, result, unshown
    return dielectric, candidate, opened


def unneeded_lobes(result: FitResult, solution: Solution, gains: dict[str, float], allowance: float) -> dict[str, str]:
    """The lobes of ``solution`` the photos may not need, with why: a
    written weight within omats-fit's stated accuracy (``PRECISION``) of 0
    (Cycles' black gloss plastic under the sky: a sheen of strength 0.009),
    the coat's weight's flag (the photos do not fix it: ``unconstrained`` or
    ``ambiguous``), or a gain in loss (``gains``, the refit without it
    against the fit with it) within ``allowance`` (:func:`model_error_loss`)."""
    parameters = result.verdict.get("parameters", {})
    written = canonical_sheen(solution.values, solution.free)
    why = {}
    for lobe, gain in gains.items():
        status = parameters.get(lobe)
        sigma = result.uncertainty.get(lobe)
        given = f" +-{sigma:.2f}" if isinstance(sigma, float) else ""
        weight = written.get(lobe, 0.0)  # as written: sheen as its strength
        if weight <= PRECISION[lobe]:
            why[lobe] = (f"its weight, {weight:.3f}, is within omats-fit's stated accuracy of none "
                         f"({PRECISION[lobe]:g})")
        # Sheen's weight and colour multiply: with the colour free the weight
        # alone is never fixed (they trade at correlation 1), their product is.
        elif status in ("unconstrained", "ambiguous") and lobe != "sheen":
            why[lobe] = f"the photos do not fix its weight ({lobe} {solution.values[lobe]:.2f}{given}, {status})"
        elif gain <= allowance:
            beside = " beside a difference toward the rim such as renderers make" if lobe == "clearcoat" else ""
            why[lobe] = (f"it lowers the loss by {gain / max(solution.loss, 1e-300):.1%}{beside}, less than a "
                         f"{MODEL_SHAPE_ERROR:.0%} model error explains")
    return why


def _beside_rim(run: _Run, solution: Solution, free: tuple) -> float:
    """``solution``'s loss once a rim-shaped model difference is allowed
    beside ``free`` (:mod:`.rim`)."""
    objective = run.objective([n for n in free if n in solution.values], solution.values)
    return solution.loss - rim_gain(objective, objective.packing.pack(solution.values, solution.gain))


def explained_without(verdict: dict, with_lobe: dict | None = None) -> bool:
    """Whether a fit without a lobe still explains the photos: not
    ``poor_fit``, and its worst region (a photo's highlights or body) within
    the overall bound of the verdict's residual test, not the twice as wide
    one of a region. A lobe shows in a few highlight pixels, whose model
    error that wider bound allows for; taken away, it must not leave its
    highlights explained only that loosely (Cycles' red car paint, 8-bit,
    lost its full sharp coat that way: 3.2 % RMS with it, 5.0 % without).
    Where the answer with the lobe (``with_lobe``, its verdict) left its
    worst region beyond that bound too, the lobe explains that region only
    if taking it away costs more there than a model error of
    :data:`MODEL_SHAPE_ERROR` (Cycles' black gloss plastic under a sky: a
    sheen of strength 0.009 kept, its highlights at 6.5 % with it)."""
    bound = max(POOR_FIT_NOISE_FACTOR * verdict.get("noise_floor", 0.0), POOR_FIT_RMS)
    if with_lobe is not None:
        bound = max(bound, (with_lobe.get("worst") or {}).get("relative_rms", 0.0) + MODEL_SHAPE_ERROR)
    worst = (verdict.get("worst") or {}).get("relative_rms", 0.0)
    return verdict["status"] != "poor_fit" and worst <= bound


def moved_between(first: Solution, second: Solution, first_as: str, second_as: str) -> dict:
    """The parameters whose answer depends on a choice the photos do not
    make (a lobe kept or left out, metallic free or held at a level): each
    scalar that the two fits put further apart than the accuracy omats-fit
    states (``verdict.PRECISION``), with both values. Neither value is fixed
    by the photos (Cycles' coated white under three points: roughness 0.34
    without the coat the photos did not need, 0.70 in the truth, and was
    called constrained; a half metal held at metallic 0: roughness 0.69 for
    0.81)."""
    moved = {}
    values = [canonical_sheen(s.values, s.free) for s in (first, second)]  # as they are written
    for name in second.free:
        a, b = values[0].get(name), values[1].get(name)
        if name not in PRECISION or a is None or b is None:
            continue
        if np.ndim(a):  # a colour: compared as the .mat writes it, sRGB-encoded, its largest channel
            a, b = linear_to_srgb(np.asarray(a, float)), linear_to_srgb(np.asarray(b, float))
            if np.max(np.abs(a - b)) > PRECISION[name]:
                shown = [" ".join(f"{v:.3g}" for v in c) for c in (a, b)]
                moved[name] = f"{shown[0]} (sRGB) {first_as}, {shown[1]} {second_as}, and the photos do not choose"
        elif abs(float(a) - float(b)) > PRECISION[name]:
            moved[name] = f"{float(a):.3g} {first_as}, {float(b):.3g} {second_as}, and the photos do not choose"
    return moved


def moved_without(with_lobe: Solution, without: Solution, lobe: str) -> dict:
    """:func:`moved_between` a fit with ``lobe`` and the fit without it."""
    return moved_between(with_lobe, without, f"with the {lobe}", "without it")


#: The coat weights tried over a rougher base (:func:`coat_over_rougher_base`):
#: a full coat, and two fainter ones; the local solve sets the value.
ALTERNATIVE_COAT_WEIGHTS = (1.0, 0.6, 0.3)


def _projected(run: _Run, values: dict, gain: float) -> Candidate:
    """``values`` with the base colour (and gain) that fit best for the rest,
    in closed form (:func:`.search.project_points`)."""
    return project_points(run.objective(["base_color"], values), [values], gain)[0]


def coat_over_rougher_base(run: _Run, solution: Solution, max_steps: int) -> Solution | None:
    """The second explanation of an answer without a coat: a coat at its
    lobe's width over a rougher base, of the same kind (metallic held). A
    coat over a rougher base (Cycles' satin lacquer: coat 0.6 of roughness
    0.35 over 0.7) makes a highlight that one lobe in between explains about
    as well; no grid point with a coat (its roughness on the grid's levels,
    the base's too) gained over that lobe, and the coat was screened out,
    the in-between roughness called constrained. Here the coat's roughness
    is the answer's own, the base's each grid level rougher by more than
    the stated accuracy, the weight :data:`ALTERNATIVE_COAT_WEIGHTS`; the
    base colour and gain are projected at each point, and the best is solved
    locally, until it decides whether it fits alike (:func:`alike_bound`).
    None where no base is rougher, or the solve lost the coat (its weight
    within its stated accuracy of 0: the answer itself)."""
    width = float(solution.values["roughness"])
    rougher = [r for r in ROUGHNESS_LEVELS if r > width + 2 * PRECISION["roughness"]]
    if not rougher or run.out_of_time():
        return None
    points = [{**solution.values, "roughness": r, "clearcoat": w, "clearcoat_roughness": width}
              for r in rougher for w in ALTERNATIVE_COAT_WEIGHTS]
    objective = run.objective(["base_color"], solution.values)
    best = min(project_points(objective, points, solution.gain), key=lambda c: c.loss)
    start = as_start(best, [], ["clearcoat"], getattr(run.renderer, "alpha_floor", 0.0))
    free = tuple(n for n in solution.free if n != "metallic") + tuple(LOBES["clearcoat"])
    coated = _solve_to_decide(run, "solve (coat over a rougher base)", start, free, max_steps, solution.loss)
    if coated.values["clearcoat"] <= PRECISION["clearcoat"]:
        return None
    return replace(coated, free=tuple(solution.free) + tuple(LOBES["clearcoat"]))


def kind_with_coat(run: _Run, coated: Solution, max_steps: int) -> tuple[Solution, dict]:
    """A coat found after the kind was chosen (:func:`coat_over_rougher_base`)
    changes which kind fits: the other kind, metallic held, from the coated
    answer (its base colour projected anew), as :func:`resolve_ambiguity`
    decides. Returns the answer, solved to the fit's precision, and the
    parameters the two kinds put apart when they fit alike (for ``unshown``).
    Cycles' coated fabric under a sky (a dielectric with a coat of 0.5 and
    sheen) was a dielectric of roughness 0.08 without a coat; with the coat
    found, the metal fits 20 % better than the dielectric, and is written."""
    level = float(round(coated.values.get("metallic", 0.0)))
    chosen, moved = coated, {}
    if "metallic" in coated.free and not run.out_of_time():
        rest = tuple(n for n in coated.free if n != "metallic")
        start = _projected(run, {**coated.values, "metallic": 1.0 - level}, coated.gain)
        other = _solve_to_decide(run, "solve (other kind, with the coat)", start, rest, max_steps, coated.loss)
        other = replace(other, free=coated.free)
        if other.values["metallic"] == 1.0 and not is_metal_color(other.values["base_color"]):
            pass  # no metal has its colour (real_metal_or_dielectric)
        elif fit_alike(run, coated.loss, other.loss):  # the dielectric, as resolve_ambiguity writes it
            chosen = min((coated, other), key=lambda s: s.values["metallic"])
            rejected = other if chosen is coated else coated
            moved = moved_between(chosen, rejected, f"as metallic {chosen.values['metallic']:.0f}",
                                  f"as metallic {rejected.values['metallic']:.0f}")
        elif other.loss < coated.loss:
            chosen = other
    if run.out_of_time():
        return chosen, moved
    free = chosen.free if chosen is coated else tuple(n for n in chosen.free if n != "metallic")
    solved = solve_from(run, "solve (coat over a rougher base)", chosen.values, chosen.gain, free, run.options.max_steps)
    return replace(solved, free=chosen.free), moved


def second_coat_explanation(run: _Run, solution: Solution, result: FitResult,
                            refinish: Callable[[Solution, dict, dict], FitResult], unshown: dict,
                            may_write: bool = True) -> tuple[Solution, FitResult, dict]:
    """An answer without a coat (the screen or the lobe test left it out)
    against :func:`coat_over_rougher_base`. Where the coat fits better
    (beyond :func:`fit_alike`), it is the answer (:func:`kind_with_coat`);
    where the two fit alike and put some parameter further apart than its
    stated accuracy (:func:`moved_between`), the simpler answer stays, and
    the coat and those parameters are ``ambiguous``, with both values
    (``unshown``, for the verdict). With ``may_write`` False (a coat has
    just gone as model error) a coat that fits better is not written either,
    only reported the same way: Cycles' plain white plastic (one lobe of
    roughness 0.34) is drawn 86 % closer by a coat of 0.86 over a base of
    0.67, its layered dielectric's difference from OMATS2's, and its truth
    is 3 % RMS off the photo. Returns the answer, its result, and
    ``unshown``. Not tried where a roughness map follows the fit: stripes of
    two roughnesses show the same mix of a sharp and a broad highlight."""
    if ("clearcoat" not in result.left_out or "clearcoat" in solution.free or run.options.roughness_map
            or run.out_of_time()):
        return solution, result, unshown
    coated = coat_over_rougher_base(run, solution, run.options.elimination_steps)
    if coated is None or coated.loss > alike_bound(run, solution.loss):
        return solution, result, unshown
    coat = f"coat {coated.values['clearcoat']:.2f} of roughness {coated.values['clearcoat_roughness']:.2f}"
    better = not fit_alike(run, solution.loss, coated.loss)
    if better and may_write:  # the coat explains the photos better
        left_out = {k: v for k, v in result.left_out.items() if k not in LOBES["clearcoat"]}
        coated, moved = kind_with_coat(run, coated, run.options.elimination_steps)
        unshown = {**unshown, **moved}
        return coated, refinish(coated, left_out, unshown), unshown
    # Alike, the question is which base: where the coated answer's base is the
    # same within the stated accuracy (a coat at the base's own roughness, seen
    # faintly over a bright metal), the written one is fixed all the same.
    moved = moved_between(solution, replace(coated, free=solution.free), "without a coat", f"under a {coat}")
    if not moved:
        return solution, result, unshown
    increase = (coated.loss - solution.loss) / max(solution.loss, 1e-300)
    how = ("fits better than one lobe, but a coat here may fit only the model's own error" if better
           else "fits as well as one lobe")
    reason = (f"a {coat} over a base of roughness {coated.values['roughness']:.2f} {how} "
              f"(its loss {increase:+.1%}): the simpler answer is written")
    unshown = {**unshown, "clearcoat": reason, **moved}
    left_out = {**result.left_out, **{n: reason for n in LOBES["clearcoat"]}}
    return solution, refinish(solution, left_out, unshown), unshown


def coat_as_base(run: _Run, solution: Solution) -> Solution:
    """The mirror of :func:`coat_over_rougher_base`: the coat off and the
    base's roughness the coat's, as a dielectric and as a metal where
    metallic is free (the base colour and gain projected); the better start
    solved, metallic held, until it decides whether it fits alike. A
    dielectric's own specular has the coat's Fresnel (F0 0.04), so a coat of
    roughness r over a dark or rough base is nearly the base's specular at
    r."""
    levels = (0.0, 1.0) if "metallic" in solution.free else (solution.values.get("metallic", 0.0),)
    alpha_floor = getattr(run.renderer, "alpha_floor", 0.0)
    points = [as_start(_projected(run, {**solution.values, "clearcoat": 0.0, "metallic": level,
                                        "roughness": solution.values["clearcoat_roughness"]}, solution.gain),
                       [], [], alpha_floor) for level in levels]
    start = min(points, key=lambda c: run.loss_at(Solution(c.values, c.gain, solution.free, c.loss)))
    rest = tuple(n for n in solution.free if n not in LOBES["clearcoat"] and n != "metallic")
    plain = _solve_to_decide(run, "without clearcoat (the base's specular)", start, rest, run.options.elimination_steps,
                             solution.loss)
    return replace(plain, free=tuple(n for n in solution.free if n not in LOBES["clearcoat"]))


def coat_or_base_specular(run: _Run, solution: Solution, result: FitResult,
                          refinish: Callable[[Solution, dict, dict], FitResult], unshown: dict
                          ) -> tuple[Solution, FitResult, dict]:
    """A coat against the base's own specular at its width
    (:func:`coat_as_base`): where they fit alike (:func:`fit_alike`), the
    answer with fewer lobes is written, solved to the fit's precision, with
    the coat and every parameter the two put apart ``ambiguous``
    (``unshown``). Cycles' black gloss plastic (a dielectric of roughness
    0.1, no coat) under three points came back a 0.72 metal under a coat of
    0.56; the refit without the coat, from the base it had, ended at 11
    times the loss of this one, which is the truth. Returns the answer, its
    result, and ``unshown``."""
    if "clearcoat" not in solution.free or solution.values.get("clearcoat", 0.0) <= 0.0 or run.out_of_time():
        return solution, result, unshown
    plain = coat_as_base(run, solution)
    if not fit_alike(run, solution.loss, plain.loss) or run.out_of_time():
        return solution, result, unshown
    rest = tuple(n for n in plain.free if n != "metallic")
    plain = replace(solve_from(run, "without clearcoat (the base's specular)", plain.values, plain.gain, rest,
                               run.options.max_steps), free=plain.free)
    increase = (plain.loss - solution.loss) / max(solution.loss, 1e-300)
    reason = (f"the base's own specular at the coat's width fits as well (its loss {increase:+.1%}, within the "
              "model's own error): the answer with fewer lobes is written")
    open_ = {"clearcoat": reason, **moved_without(solution, plain, "clearcoat")}
    left_out = {**result.left_out, **{n: reason for n in LOBES["clearcoat"]}}
    candidate = refinish(plain, left_out, {**unshown, **open_})
    if candidate.verdict["status"] == "poor_fit" and result.verdict["status"] != "poor_fit":
        return solution, result, unshown
    return plain, candidate, {**unshown, **open_}


def coat_or_sheen(run: _Run, solution: Solution, result: FitResult,
                  refinish: Callable[[Solution, dict, dict], FitResult], unshown: dict
                  ) -> tuple[Solution, FitResult, dict]:
    """A coat at least as rough as the base it covers is no layer a material
    has: light through a rough coat is spread as the coat spreads it, so a
    sharper highlight of the base beneath cannot show; in OMATS2's sum of
    lobes it draws only a broad glow, which is what sheen draws, or the
    model's own error. Such an answer meets the same without the coat, with
    sheen (:func:`refit_with_sheen`), which is written where it fits better
    or alike (:func:`fit_alike`), or where it fits worse but still explains
    the photos (its verdict not ``poor_fit``), the coat then named in the
    verdict's ``undetermined``, and every parameter the two put apart
    ``ambiguous``. Only where the answer without it does not explain the
    photos is the coat written, ``ambiguous``. A seeded round trip's rough
    metal with a faint sheen (0.33 of roughness 0.49), its sheen screened
    out, came back under a coat of 0.30 of roughness 1.0; Cycles' blue satin
    under a studio map (a dielectric with sheen, whose microfibre sheen is not
    OMATS2's) under a coat of 0.17 of roughness 1.0 over 0.69, now left out.
    Its red velvet keeps a coat of 0.31 of roughness 0.96 over 0.91, flagged:
    without it the answer is ``poor_fit``. Returns the answer, its result and
    ``unshown``."""
    values = solution.values
    if ("clearcoat" not in solution.free or values.get("clearcoat", 0.0) <= 0.0
            or values["clearcoat_roughness"] < values["roughness"] or run.out_of_time()):
        return solution, result, unshown
    # The kind held: it was chosen with the coat (drop_unneeded_lobes does the same).
    free = tuple(n for n in solution.free if n not in LOBES["clearcoat"] and n != "metallic")
    bare = refit_with_sheen(run, solution, result, [{**values, "clearcoat": 0.0}], free,
                            "without clearcoat (a coat rougher than its base)")
    bare = replace(bare, free=tuple(n for n in bare.free if n not in LOBES["clearcoat"]))
    alike = fit_alike(run, solution.loss, bare.loss)
    worse = bare.loss > solution.loss and not alike
    increase = (bare.loss - solution.loss) / max(solution.loss, 1e-300)
    coat = f"a coat of roughness {values['clearcoat_roughness']:.2f} over a base of {values['roughness']:.2f}"
    without = f"the answer without it{' (with sheen)' if bare.values.get('sheen') else ''}"
    if worse:
        reason = (f"{coat} is no layer a material has (light through a rough coat is spread as the coat spreads it): "
                  f"it pays for a broad glow, which may be the model's own error, and {without} still explains the "
                  f"photos (its loss {increase:+.1%})")
    else:
        reason = (f"{coat} draws no sharper highlight, and {without} fits {'as well' if alike else 'better'} "
                  f"(its loss {increase:+.1%})")
    opened = unshown  # where the photos choose the answer without it, nothing is open
    if alike or worse:
        opened = {**unshown, "clearcoat": reason, **moved_without(solution, bare, "clearcoat")}
    added = [n for n in bare.free if n not in solution.free]
    left_out = {**{k: v for k, v in result.left_out.items() if k not in added}, **{n: reason for n in LOBES["clearcoat"]}}
    candidate = refinish(bare, left_out, opened)
    # Not explained_without's stricter test: that is for a lobe seen in a few highlight pixels, not a glow.
    if worse and candidate.verdict["status"] == "poor_fit":  # written, but what it is the photos do not show
        why = (f"{coat} draws no sharper highlight: it pays for a broad glow ({without}: loss {increase:+.1%}, and it "
               "does not explain the photos), which may be the model's own error")
        unshown = {**unshown, "clearcoat": why}
        return solution, refinish(solution, result.left_out, unshown), unshown
    if candidate.verdict["status"] == "poor_fit" and result.verdict["status"] != "poor_fit":
        return solution, result, unshown
    return bare, candidate, opened


def other_level(run: _Run, solution: Solution, result: FitResult) -> tuple[Solution | None, dict]:
    """A metallic at 0 or 1 that the photos do not fix (``unconstrained``)
    against the fit held at the other level: where the two fit alike
    (:func:`fit_alike`), that fit and the parameters it puts further apart
    than their stated accuracy (:func:`moved_between`), with both values;
    else ``(None, {})``. Neither value is fixed: Cycles' grey felt under
    three points fitted as a metal with its metallic unconstrained, and its
    base colour 0.58 off was called constrained."""
    m = solution.values.get("metallic")
    status = result.verdict.get("parameters", {}).get("metallic")
    if "metallic" not in solution.free or m not in (0.0, 1.0) or status != "unconstrained" or run.out_of_time():
        return None, {}
    start = _projected(run, {**solution.values, "metallic": 1.0 - m}, solution.gain)
    rest = tuple(n for n in solution.free if n != "metallic")
    held = _solve_to_decide(run, f"solve (metallic {1.0 - m:.0f})", start, rest, run.options.elimination_steps, solution.loss)
    if not fit_alike(run, solution.loss, held.loss):
        return None, {}
    held = replace(held, free=solution.free)
    return held, moved_between(solution, held, f"as metallic {m:.0f}", f"as metallic {1.0 - m:.0f}")


def dielectric_where_alike(run: _Run, solution: Solution, result: FitResult,
                           refinish: Callable[[Solution, dict, dict], FitResult], unshown: dict
                           ) -> tuple[Solution, FitResult, dict]:
    """:func:`other_level`'s two kinds, where they fit alike: the dielectric
    is written, as :func:`.phases.resolve_ambiguity` writes it (a metal has
    to be shown by the photos: its coloured, grazing-flat reflection), unless
    it alone is ``poor_fit``; the parameters the two put apart are
    ``ambiguous``. Cycles' grey felt (a dielectric with sheen) fitted as a
    grey metal of roughness 1 whose metallic the photos did not fix."""
    other, moved = other_level(run, solution, result)
    moved = {k: v for k, v in moved.items() if k not in unshown}
    if not moved:
        return solution, result, unshown
    unshown = {**unshown, **moved}
    if other.values["metallic"] == 0.0 and not run.out_of_time():
        rest = tuple(n for n in other.free if n != "metallic")
        dielectric = replace(solve_from(run, "solve (metallic 0)", other.values, other.gain, rest, run.options.max_steps),
                             free=other.free)
        candidate = refinish(dielectric, result.left_out, unshown)
        if candidate.verdict["status"] != "poor_fit" or result.verdict["status"] == "poor_fit":
            return dielectric, candidate, unshown
    return solution, refinish(solution, result.left_out, unshown), unshown


def drop_unneeded_lobes(run: _Run, every_pixel: _Run, solution: Solution, result: FitResult, candidates: Sequence[Candidate],
                        refinish: Callable[[Solution, dict, dict], FitResult]) -> tuple[Solution, FitResult, dict]:
    """Issue 20's rule: a lobe is written only if the photos need it beyond
    what the model's own error explains. Each lobe the fit kept whose weight
    the photos do not fix, or whose gain in loss is within
    :func:`model_error_loss`, is refitted away (the rest solved to the fit's
    precision, from :func:`start_without`); the fit without it is the answer
    when it still explains the photos (:func:`explained_without`), with the
    lobe in ``left_out`` and the verdict's
    ``undetermined`` (the photos do not show it absent either). Backward
    elimination's :data:`LOBE_GAIN` is a fraction of the loss: on photos no
    model explains exactly, 2 % of it buys lobes that only fit model error
    (a glossy blue dielectric under point lights got a sharp coat of 0.76
    over a sharper base). ``refinish(solution, left_out, unshown)``: the
    finish of a candidate answer. Returns the answer, its result, and the
    lobes left out with why (``unshown`` for later finishes).

    First, each answer meets the other explanation of its highlight: without
    a coat, a coat over a rougher base (:func:`second_coat_explanation`);
    with one, the base's own specular at its width
    (:func:`coat_or_base_specular`); and once a coat goes for model error
    below, the coat over a rougher base again, as a reason for ambiguity
    only (Cycles' coated fabric, PNG: a coat of 0.6 over a base as sharp,
    0.08, went, and the sharp base was called constrained; the truth is a
    coat of 0.5 over 0.8). Then a metal of a colour no metal has
    meets the dielectric (:func:`real_metal_or_dielectric`), and a coat at
    least as rough as its base meets sheen (:func:`coat_or_sheen`). Last, a
    metallic at a level the photos do not fix is compared with the other
    level, and the dielectric written where they fit alike
    (:func:`dielectric_where_alike`)."""
    solution, result, unshown = second_coat_explanation(run, solution, result, refinish, {})
    solution, result, unshown = coat_or_base_specular(run, solution, result, refinish, unshown)
    solution, result, unshown = real_metal_or_dielectric(run, solution, result, candidates, refinish, unshown)
    solution, result, unshown = coat_or_sheen(run, solution, result, refinish, unshown)
    allowance = model_error_loss(run)
    for lobe in ("clearcoat", "sheen"):
        if run.out_of_time() or lobe not in solution.free or solution.values.get(lobe, 0.0) <= 0.0:
            continue
        # The kind (metal or dielectric) was chosen with the lobe: without it,
        # the same kind, or the question is another one.
        rest = tuple(n for n in solution.free if n not in LOBES[lobe] and n != "metallic")
        kind = {"metallic": solution.values["metallic"]} if "metallic" in solution.values else {}
        trial = start_without(run, solution, lobe, [c for c in candidates if c.values.get("metallic") == kind.get("metallic")])
        trial = replace(trial, values={**trial.values, **kind})
        without = solve_from(run, f"without {lobe} (model error)", trial.values, trial.gain, rest,
                             run.options.elimination_steps)
        without = replace(without, free=tuple(n for n in solution.free if n not in LOBES[lobe]))
        gain = without.loss - solution.loss
        if lobe == "clearcoat":  # net of what renderers' difference toward the rim would give as well
            gain = _beside_rim(run, without, rest) - _beside_rim(run, solution, rest + tuple(LOBES[lobe]))
        why = unneeded_lobes(result, solution, {lobe: gain}, allowance).get(lobe)
        if why is None:
            continue
        increase = (without.loss - solution.loss) / max(solution.loss, 1e-300)
        reason = f"{why}, and the fit without it still explains the photos (its loss {max(increase, 0.0):.1%} higher)"
        left_out = {**result.left_out, **{n: reason for n in LOBES[lobe]}}
        open_ = {lobe: reason, **moved_without(solution, without, lobe)}
        candidate = refinish(without, left_out, {**unshown, **open_})
        if not explained_without(candidate.verdict, result.verdict):
            continue
        unshown.update(open_)
        solution, result = without, candidate
        if lobe == "clearcoat":  # a coat went as model error: does a coat over a rougher base say otherwise?
            solution, result, unshown = second_coat_explanation(run, solution, result, refinish, unshown,
                                                                may_write=False)
    solution, result, unshown = dielectric_where_alike(run, solution, result, refinish, unshown)
    if run.trace and run.trace[-1]["phase"] != "final":  # a lobe kept: the trace ends at the answer's final loss
        run.record("final", result.final_loss)
    return solution, result, unshown
