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
   the best grid point, and from the best points of other lobe shapes
   (:func:`other_shapes`), the lowest solved on.
4. **select lobes**: backward elimination; without a lobe, and the rest
   refitted, the loss must be worse by :data:`LOBE_GAIN` for the lobe to stay.
5. **ambiguities**: the best explanation of the other kind (metal or
   dielectric, metallic held at 1 or 0) is solved too, unless the search
   rules it out (:data:`OTHER_KIND_RATIO`); when the two fit alike
   (:func:`fit_alike`), the dielectric is the answer (the
   commoner material, and the one old applications render right) and the
   metal is reported in ``ambiguous_with``. A metallic between 0 and 1 is
   written as 0 or 1 unless the photos need the value between
   (:func:`snap_metallic`).
6. **verdict** (:mod:`._verdict`): the residual against the photos' noise
   floor, and what each parameter's uncertainty (a cluster-robust sandwich,
   see :func:`_uncertainty`) says.
7. **lobes the photos do not need** (:func:`drop_unneeded_lobes`): a lobe
   whose weight the verdict finds unfixed, or whose gain a 1 % model error
   explains, is refitted away; without it is the answer if it still
   explains the photos.

Losses are ``0.5 * sum(r**2)`` throughout (:mod:`._objective`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from ..capture.targets import DEFAULT_RESOLUTION, Target, photo_targets
from ..common.config import one_blas_thread
from ..forward.deferred import DEFAULT_LIGHT_SAMPLES
from ..render.renderer import make_renderer
from ..render.scene_material import LOBES
from .budget import SEARCH_LIGHT_SAMPLES, SOLVE_PIXELS, quadrature_lights, search_pixels, subsample
from .compile import parameter_count, start_compiling, start_compiling_for
from .lobe_choice import drop_unneeded_lobes, hold_undetermined_metallic, moved_between
from .phases import (
    DECISION_OFFSET,
    RELATIVE_OFFSET,
    CHECK_LIGHT_SAMPLES,
    choose_renderer,
    finish,
    other_shapes,
    plan,
    refine_held_kind,
    resolve_ambiguity,
    search,
    select_lobes,
    snap_metallic,
    solve_other_shapes,
    solve_from,
    solve_other_kind,
    starts,
)
from .state import Solution, _Log, _pixels, _Run
from .types import FitOptions, FitResult
from .verdict import PRECISION

# ---- Phases --------------------------------------------------------------


# ---- Entry points ----------------------------------------------------------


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
        # Only with an unknown exposure, whose gain trades against a lobe's weight
        # (the round trips' own renders, exposure known: steps doubled, answers the same).
        others = other_shapes(candidates, entering, getattr(run.renderer, "alpha_floor", 0.0)) if fit_gain else []
        # With other starts, each is solved until it decides which is lowest;
        # the lowest then on to the fit's precision.
        offset = DECISION_OFFSET if others else RELATIVE_OFFSET
        best = solve_from(run, "solve", best.values, best.gain, best.free, options.max_steps, offset)
        if others:
            best = solve_other_shapes(run, best, others, options.max_steps)
            best = solve_from(run, "solve", best.values, best.gain, best.free, options.max_steps)
    if options.fit is None:
        # Deferred shading shades only the search's pixels: its solves there cost less.
        screen = searched if kind == "deferred" and searched is not run else None
        best, dropped = select_lobes(run, best, entering, screen, candidates)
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
    unshown = {}
    if options.fit is None:
        chosen, result, unshown = drop_unneeded_lobes(
            run, every_pixel, chosen, result, candidates,
            lambda s, out, unshown: finish(run, every_pixel, s, out, ambiguous_with, [*notes, *snapped], resampled, unshown))
        left_out = result.left_out
    held = hold_undetermined_metallic(run, chosen, result, at_levels, options.max_steps)
    if held is not None:  # it replaces what snap_metallic said, if it explains the photos as well
        at_level, note = held
        level = f"with metallic held at {at_level.values['metallic']:.0f}"
        moved = moved_between(chosen, at_level, "with metallic free", level)  # metallic among them

        def refinish(s, out, shown):
            return finish(run, every_pixel, s, out, ambiguous_with, [*notes, note], resampled, {**shown, **moved})

        result_at_level = refinish(at_level, left_out, unshown)
        # Lobes that holding metallic changed beyond their stated accuracy meet again the rules that
        # kept them (Cycles' blue glossy under the sky: a full coat over a rough half metal, kept,
        # became a coat of 0.10 over the dielectric's roughness of 0.08).
        if options.fit is None and any(abs(at_level.values.get(lobe, 0.0) - chosen.values.get(lobe, 0.0)) > PRECISION[lobe]
                                       for lobe in ("clearcoat", "sheen")):
            at_level, result_at_level, _ = drop_unneeded_lobes(run, every_pixel, at_level, result_at_level, candidates,
                                                               refinish)
        if result_at_level.verdict["status"] != "poor_fit" or result.verdict["status"] == "poor_fit":
            result = result_at_level
    result.renderer, result.renderer_reason = kind, why
    result.steps, result.time_s = run.steps, run.elapsed()  # with the solves after the answer's finish
    return result


def fit_capture(capture, options: FitOptions = FitOptions(), *, resolution: int = DEFAULT_RESOLUTION, progress=None):
    """Fit a Common material to a capture's photos. Returns ``(result, targets)``."""
    from ..render.api import _use_variant

    _use_variant()  # the default variant, unless the caller chose one (as fit and render_capture do)
    compiling = start_compiling_for(capture, options)  # while the photos are read
    targets = photo_targets(capture, resolution=resolution)
    compiling.join()  # not under way beside the fit, whose clock starts then
    return fit_targets(capture.sample, targets, options, progress), targets


