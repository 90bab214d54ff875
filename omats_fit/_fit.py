"""Fitting OMATS2 Common parameters to targets: photos, or renders of another
material (the OMATS1 conversion).

The plan, per fit:

1. A first guess: the base colour from the photos divided by the shading of a
   white Lambertian sample, then a few starts (metal or dielectric, three
   roughnesses, a thin or strong coat) compared by their loss, so the solver
   does not begin in the wrong basin (a rough metal mistaken for a glossy
   dielectric).
2. The core lobe (base colour, metallic, roughness, and the exposure gain where
   a photo asks for it) and the optional lobes (clearcoat, sheen) that pass a
   screen are solved together by an optimistix least-squares solver.
3. Each optional lobe is screened before that fit (a Gauss-Newton step on its
   weight alone must promise a real gain) and tested after it by backward
   elimination (without it, and the rest refitted, the loss must be clearly
   worse). A lobe that fails either is left out, reported with the reason,
   and not written.
   A metal that a dielectric fits as well is replaced by the dielectric (a
   black dielectric and a metal with base colour 0.04 are the same BRDF).
4. Steps 1-3 run on the photos at half resolution when they are large enough;
   the chosen model is then refined at full resolution and higher spp with a
   new seed (less sampling noise to fit), and a check render at higher spp
   still, with another seed, gives the final loss.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from forward.render import ViewRenderer, omats2_bsdf

from ._adam import ADAM_STEPS, adam_solve
from ._color import linear_to_srgb
from ._diagnostics import Diagnostic, InputError
from ._material import PARAMETERS_BY_NAME, Material
from ._scene_material import COLOR_NAMES, LOBES
from ._solve import (
    exp_positive,
    exp_positive_derivative,
    gauss_newton_uncertainty,
    log_positive,
    logit,
    sigmoid,
    sigmoid_derivative,
    solve,
)
from ._targets import DEFAULT_RESOLUTION, Target, photo_targets

#: Every parameter the Common fit can free, in packing order.
FIT_NAMES = LOBES["core"] + LOBES["clearcoat"] + LOBES["sheen"]
#: Where the core parameters stay when ``--fit`` leaves them out: the spec's
#: default base colour; metallic and roughness have none, so ours are written.
HELD = {"base_color": (1.0, 1.0, 1.0), "metallic": 0.0, "roughness": 0.5}
#: Starting values of an optional lobe when it is first freed.
LOBE_START = {
    "clearcoat": {"clearcoat": 0.5, "clearcoat_roughness": 0.1},
    "sheen": {"sheen": 0.02, "sheen_color": (0.6, 0.5, 0.4), "sheen_roughness": 0.5},
}
#: A lobe must cut the loss by this fraction to be kept: with 16 spp and common
#: random numbers, an unneeded lobe still fits a little of the sampling noise.
LOBE_GAIN = 0.02
#: The screen's bar is lower than LOBE_GAIN: one parameter moved alone, from a
#: rough start, understates what the lobe can do once fitted with the rest.
SCREEN_GAIN = 0.005
#: Steps of a backward-elimination refit.
ELIMINATION_STEPS = 10
#: Stop a phase when 3 steps together gained less than 0.1 % of the loss.
STALL = (3, 1e-3)
#: Solver tolerances (optimistix's rtol, atol): the sampling noise of a render
#: makes any finer convergence meaningless.
SOLVER_RTOL, SOLVER_ATOL = 1e-4, 1e-8
#: Values are packed this far inside [0, 1]: a start exactly on a bound would
#: sit where the interval transform clips and has no derivative.
MARGIN = 1e-4


@dataclass(frozen=True)
class FitOptions:
    """How to fit. ``fit`` names the parameters to free (``None``: decide)."""

    solver: str = "lm"
    fit: tuple[str, ...] | None = None
    time_limit: float | None = None
    spp: int = 16
    refine_spp: int = 64
    check_spp: int = 256
    max_steps: int = 20
    refine_steps: int = 6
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


class Packing:
    """Maps the free parameters (linear colours, values in [0, 1], a gain) to
    the unconstrained vector ``theta`` the solver sees, and back."""

    def __init__(self, names: Sequence[str], fit_gain: bool):
        self.names = list(names)
        self.fit_gain = fit_gain
        self.sizes = [3 if n in COLOR_NAMES else 1 for n in self.names]

    def pack(self, values: dict, gain: float = 1.0) -> np.ndarray:
        parts = [np.atleast_1d(np.asarray(values[n], float)) for n in self.names]
        theta = logit(np.clip(np.concatenate(parts) if parts else np.zeros(0), MARGIN, 1 - MARGIN))
        return np.append(theta, log_positive(gain)) if self.fit_gain else theta

    def unpack(self, theta: np.ndarray) -> tuple[dict, float]:
        n = sum(self.sizes)
        x = sigmoid(np.asarray(theta[:n]))
        values, i = {}, 0
        for name, size in zip(self.names, self.sizes):
            values[name] = tuple(float(v) for v in x[i : i + 3]) if size == 3 else float(x[i])
            i += size
        gain = float(exp_positive(theta[n])) if self.fit_gain else 1.0
        return values, gain

    def derivative(self, theta: np.ndarray) -> np.ndarray:
        """d(physical)/d(theta), elementwise; the gain's is the gain itself."""
        n = sum(self.sizes)
        d = sigmoid_derivative(np.asarray(theta[:n]))
        return np.append(d, exp_positive_derivative(theta[n])) if self.fit_gain else d


class Objective:
    """Residuals and their Jacobian in ``theta`` for one set of free parameters.

    A residual compares ``log1p(x / tau)`` of render and photo, with ``tau``
    the photo's mean brightness in the mask, per channel: near-linear in the body of the
    sample, logarithmic in highlights, so neither the many mid-tone pixels nor
    a few highlight pixels (nor their sampling noise) decide the fit alone.
    Each photo's residuals are scaled by ``1 / sqrt(3 N)`` (N its pixels), so
    every photo counts the same and the loss is a mean over pixels.
    """

    def __init__(self, renderer: ViewRenderer, targets: Sequence[Target], packing: Packing, fixed: dict, spp, seed):
        self.renderer, self.targets, self.packing = renderer, list(targets), packing
        self.fixed, self.spp, self.seed = fixed, spp, seed
        self.masks = [t.weight > 0 for t in self.targets]
        # Per channel, so that the colour of a dark channel (the green of a red
        # lacquer) is fitted to its own precision; floored for black channels.
        self.taus = []
        for t, m in zip(self.targets, self.masks):
            tau = np.mean(t.image[m], axis=0)
            self.taus.append(np.maximum(tau, max(1e-3 * tau.max(), 1e-12)))
        self.scales = [np.sqrt(t.weight[m] / (3 * m.sum()))[:, None] for t, m in zip(self.targets, self.masks)]
        self.goals = [np.log1p(t.image[m] / tau) for t, m, tau in zip(self.targets, self.masks, self.taus)]
        self._last = None

    def _set(self, theta) -> float:
        values, gain = self.packing.unpack(theta)
        self.renderer.set({**self.fixed, **values})
        return gain

    def _views(self, gain: float):
        for t, m, tau, s, goal in zip(self.targets, self.masks, self.taus, self.scales, self.goals):
            yield t, m, tau, s, goal, (gain if t.fit_gain else 1.0)

    def residual_parts(self, images, gain) -> list[np.ndarray]:
        return [
            ((np.log1p(g * img[m] / tau) - goal) * s).ravel()
            for img, (t, m, tau, s, goal, g) in zip(images, self._views(gain))
        ]

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        gain = self._set(theta)
        return np.concatenate(self.residual_parts(self.renderer.render(spp=self.spp, seed=self.seed), gain))

    def jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = np.asarray(theta).tobytes()
        if self._last is not None and self._last[0] == key:  # asked twice at a solve's start
            return self._last[1]
        gain = self._set(theta)
        images, jacobians, _ = self.renderer.jacobian(self.packing.names, spp=self.spp, seed=self.seed)
        r = np.concatenate(self.residual_parts(images, gain))
        d = self.packing.derivative(theta)
        blocks = []
        for img, jac, (t, m, tau, s, _, g) in zip(images, jacobians, self._views(gain)):
            slope = s / (tau + g * np.maximum(img[m], 0.0))  # d log1p(g x / tau) / d(g x), scaled
            block = (g * jac[m] * slope[:, :, None]).reshape(-1, jac.shape[-1])
            if self.packing.fit_gain:  # d(g x)/dg = x, for the photos that share the gain
                column = (img[m] * slope).ravel() if t.fit_gain else np.zeros(block.shape[0])
                block = np.column_stack([block, column])
            blocks.append(block * d)
        self._last = (key, (r, np.concatenate(blocks)))
        return self._last[1]


def _loss(r: np.ndarray) -> float:
    return float(np.dot(r, r))


def white_shading(renderer: ViewRenderer, values: dict, spp: int, seed: int) -> list[np.ndarray]:
    """Renders of a white, rough, uncoated dielectric: about the irradiance / pi."""
    white = {"base_color": (1.0, 1.0, 1.0), "metallic": 0.0, "roughness": 1.0}
    renderer.set({**values, **white, **{lobe: 0.0 for lobe in ("clearcoat", "sheen") if lobe in values}})
    return renderer.render(spp=spp, seed=seed)


def _base_color_guess(targets, shading) -> tuple[float, float, float]:
    """Albedo where the sample is well lit, below its highlights (40th percentile)."""
    ratios = []
    for t, s in zip(targets, shading):
        brightness = s.mean(axis=2)
        lit = (t.weight > 0) & (brightness > 0.3 * np.percentile(brightness[t.weight > 0], 90))
        ratios.append(t.image[lit] / np.maximum(s[lit], 1e-6))
    ratio = np.concatenate(ratios)
    if not ratio.size:
        raise InputError(Diagnostic("error", "the rig's lights do not light the sample's visible side", "capture.toml"))
    return tuple(float(v) for v in np.clip(np.percentile(ratio, 40, axis=0), 0.02, 0.98))


@dataclass
class _Stage:
    """Targets at one resolution and the renderer of their views."""

    targets: list[Target]
    renderer: ViewRenderer


class Fitter:
    """Fits a Common material to targets; see the module docstring."""

    def __init__(
        self,
        sample,
        targets: Sequence[Target],
        options: FitOptions = FitOptions(),
        progress: Callable[[str, int, float], None] | None = None,
        coarse_targets: Sequence[Target] | None = None,
    ):
        self.options = options
        self.progress = progress or (lambda phase, step, loss: None)
        self.fit_gain = any(t.fit_gain for t in targets)
        lobes = set(LOBES) - {"core"}
        if options.fit is not None:
            lobes = {lobe for lobe in lobes if set(LOBES[lobe]) & set(options.fit)}
        # One renderer with every lobe that may be freed; a lobe at weight 0
        # renders as if absent, so pruning needs no new scene.
        start = dict(HELD)
        for lobe in lobes:
            start.update(LOBE_START[lobe])
        self.candidate_lobes = [lobe for lobe in ("clearcoat", "sheen") if lobe in lobes]
        self.start_values = start
        # Coarse to fine: the model is chosen on the coarse targets (if any), then
        # refined and checked on the fine ones.
        self.fine = _Stage(list(targets), ViewRenderer(sample, [t.view for t in targets], omats2_bsdf(start)))
        self.coarse = self.fine
        if coarse_targets is not None:
            views = [t.view for t in coarse_targets]
            self.coarse = _Stage(list(coarse_targets), ViewRenderer(sample, views, omats2_bsdf(start)))
        self.stage = self.coarse
        self.trace: list[dict] = []
        self.t0 = time.perf_counter()
        self.steps = 0

    @property
    def renderer(self) -> ViewRenderer:
        return self.stage.renderer

    @property
    def targets(self) -> list[Target]:
        return self.stage.targets

    # -- helpers -----------------------------------------------------------

    def _remaining(self) -> float | None:
        if self.options.time_limit is None:
            return None
        return max(self.options.time_limit - (time.perf_counter() - self.t0), 0.0)

    def _objective(self, names, fixed, spp=None, seed=None) -> Objective:
        spp = spp or self.options.spp
        seed = self.options.seed if seed is None else seed
        return Objective(self.renderer, self.targets, Packing(names, self.fit_gain), fixed, spp, seed)

    def _solve(self, phase: str, names: list[str], values: dict, gain: float, *, spp=None, seed=None, max_steps=None):
        objective = self._objective(names, {k: v for k, v in values.items() if k not in names}, spp, seed)
        t_start = time.perf_counter() - self.t0

        def callback(step, loss, theta):
            self.progress(phase, step, 2 * loss)

        if self.options.solver == "adam":
            values, gain, result = adam_solve(
                objective, values, gain, max_steps=max_steps and 10 * max_steps or ADAM_STEPS,
                time_limit=self._remaining(), callback=callback,
            )
            self._record(phase, t_start, result)
            return values, gain, result, objective

        # Moré's scaling: the solver sees theta times the column norms of the
        # first Jacobian, so J^T J has a unit diagonal and Levenberg-Marquardt's
        # initial damping (1) is on the scale of the problem for every
        # parameter; unscaled, it starts as tiny gradient steps and creeps.
        theta0 = objective.packing.pack(values, gain)
        norms = np.linalg.norm(objective.jacobian(theta0)[1], axis=0)
        # The floor keeps a barely visible parameter (a sheen colour under a faint
        # sheen) from being magnified into wild steps.
        scale = np.maximum(norms, 1e-2 * max(norms.max(), 1e-30))

        y0 = theta0 * scale

        def unscaled(y):  # y0 maps back to theta0 itself, so its Jacobian comes from the cache
            return theta0 if np.array_equal(y, y0) else y / scale

        def jacobian(y):
            r, J = objective.jacobian(unscaled(y))
            return r, J / scale

        result = solve(
            lambda y: objective.residuals(unscaled(y)),
            jacobian,
            y0,
            solver=self.options.solver,
            rtol=SOLVER_RTOL,
            atol=SOLVER_ATOL,
            max_steps=max_steps or self.options.max_steps,
            time_limit=self._remaining(),
            callback=callback,
            stall=STALL,
        )
        self._record(phase, t_start, result)
        result = dataclasses.replace(
            result, theta=result.theta / scale, jacobian=None if result.jacobian is None else result.jacobian * scale
        )
        fitted, gain = objective.packing.unpack(result.theta)
        return {**values, **fitted}, gain, result, objective

    def _record(self, phase: str, t_start: float, result) -> None:
        for entry in result.trace:
            self.trace.append(
                {"time_s": t_start + entry["time_s"], "step": self.steps + entry["step"], "loss": 2 * entry["loss"], "phase": phase}
            )
        self.steps += result.steps

    def loss_at(self, values: dict, gain: float = 1.0, *, spp: int | None = None, seed: int | None = None) -> float:
        """The loss of ``values`` (unset parameters at their last values)."""
        objective = self._objective([], values)
        return _loss(np.concatenate(objective.residual_parts(self._render(values, spp, seed), gain)))

    def _render(self, values: dict, spp: int | None = None, seed: int | None = None) -> list[np.ndarray]:
        self.renderer.set(values)
        return self.renderer.render(spp=spp or self.options.spp, seed=self.options.seed if seed is None else seed)

    # -- the plan ----------------------------------------------------------

    def initial_guess(self, free: list[str]) -> tuple[dict, float]:
        """The best of a few starts: metal or dielectric, three roughnesses,
        and a thin or a strong clear coat when the coat may be fitted."""
        shading = white_shading(self.renderer, self.start_values, self.options.spp, self.options.seed)
        base = _base_color_guess(self.targets, shading) if "base_color" in free else self.start_values["base_color"]
        coats = (0.1, 0.6) if "clearcoat" in free else (None,)
        metals = (0.0, 1.0) if "metallic" in free else (self.start_values["metallic"],)
        roughnesses = (0.15, 0.4, 0.7) if "roughness" in free else (self.start_values["roughness"],)
        best = None
        for metallic in metals:
            for roughness in roughnesses:
                for coat in coats:
                    values = {**self.start_values, "base_color": base, "metallic": metallic, "roughness": roughness}
                    if coat is not None:
                        values["clearcoat"] = coat
                    loss = self.loss_at(values, 1.0)
                    if best is None or loss < best[0]:
                        best = (loss, values)
        self.trace.append({"time_s": time.perf_counter() - self.t0, "step": 0, "loss": best[0], "phase": "start"})
        return best[1], 1.0

    def _screen(self, lobe: str, values: dict, gain: float) -> str | None:
        """Why ``lobe`` is not worth fitting at all, or None if it may be: a
        Gauss-Newton step on its weight alone must promise to cut the loss by
        at least ``SCREEN_GAIN``."""
        # From (almost) no lobe: the alternative the screen weighs it against.
        probe = {**values, **LOBE_START[lobe], lobe: MARGIN}
        objective = self._objective([lobe], {k: v for k, v in probe.items() if k != lobe})
        theta = objective.packing.pack(probe, gain)
        r, J = objective.jacobian(theta)
        column = J[:, 0] / objective.packing.derivative(theta)[0]  # d r / d weight
        along = float(column @ r)
        if along >= 0.0:  # only a negative weight would help
            return "no effect on these photos"
        predicted = along**2 / float(column @ column) / max(float(r @ r), 1e-30)
        if predicted < SCREEN_GAIN:
            return f"no effect on these photos (at most {predicted:.1%} of the loss)"
        return None

    def _without(self, lobe, free, values, gain, loss):
        """Backward elimination: the fit without ``lobe`` (its weight at 0),
        refitted, must be clearly worse than ``loss`` for the lobe to stay.
        Returns ``(why, fit)``: the reason to leave it out (None to keep it)
        and the fit without it."""
        rest = [n for n in free if n not in LOBES[lobe]]
        trial = {**values, lobe: 0.0}  # renders as if the lobe were absent
        if (self.loss_at(trial, gain) - loss) / loss < 1e-3:
            return "no effect on these photos", (trial, gain, None, None)
        # The loss only falls with more steps: if a short refit has not come
        # within LOBE_GAIN of ``loss``, the lobe is needed.
        fit = self._solve(f"without {lobe}", rest, trial, gain, max_steps=ELIMINATION_STEPS)
        increase = (2 * fit[2].loss - loss) / loss
        if increase < LOBE_GAIN:
            return f"no improvement worth its parameters (fits within {max(increase, 0):.1%} without it)", fit
        return None, fit

    def _prefer_dielectric(self, free, values, gain, result, objective):
        """A black dielectric and a metal of base colour F0 = 0.04 look the
        same (their BRDFs are equal); so may a dark dielectric and a dark metal
        nearly. When a dielectric fits as well as the metal found, within
        ``LOBE_GAIN``, it is the answer: the commoner material, and the one
        whose derived OMATS1 keys old applications render right."""
        trial = {**values, "metallic": 0.0, "base_color": tuple(min(c, 0.02) for c in values["base_color"])}
        rest = [n for n in free if n != "metallic"]  # held at 0: the dielectric's own best
        alternative = self._solve("as dielectric", rest, trial, gain, max_steps=ELIMINATION_STEPS)
        if alternative[2].loss <= result.loss * (1 + LOBE_GAIN):
            return alternative
        return values, gain, result, objective

    def run(self) -> FitResult:
        opts = self.options
        free = [n for lobe in ["core", *self.candidate_lobes] for n in LOBES[lobe] if opts.fit is None or n in opts.fit]
        left_out = {}
        for name in FIT_NAMES:
            if opts.fit is not None and name not in free and name in HELD:
                left_out[name] = f"not in --fit (held at {HELD[name]})"
        values, gain = self.initial_guess(free)
        lobes = list(self.candidate_lobes)
        if opts.fit is None:  # a cheap screen first: lobes the photos cannot show
            for lobe in list(lobes):
                why = self._screen(lobe, values, gain)
                if why is not None:
                    left_out.update({n: why for n in LOBES[lobe]})
                    free = [n for n in free if n not in LOBES[lobe]]
                    values[lobe] = 0.0  # renders as if the lobe were absent
                    lobes.remove(lobe)
        # The remaining lobes are fitted together, then each is removed in turn
        # and the rest refitted: a lobe added after the others would find its
        # effect already absorbed by them.
        values, gain, result, objective = self._solve("joint", free, values, gain)
        if opts.fit is None:
            for lobe in lobes:
                if self._remaining() == 0.0:  # out of time: keep what the joint fit chose
                    break
                why, fit = self._without(lobe, free, values, gain, 2 * result.loss)
                if why is None:
                    continue
                left_out.update({n: why for n in LOBES[lobe]})
                free = [n for n in free if n not in LOBES[lobe]]
                values, gain = fit[0], fit[1]
                if fit[2] is not None:
                    result, objective = fit[2], fit[3]
        if "metallic" in free and values["metallic"] > 0.5 and self._remaining() != 0.0:
            values, gain, result, objective = self._prefer_dielectric(free, values, gain, result, objective)
        # Refine at full resolution and higher spp, with a new seed: less
        # sampling noise to fit.
        self.stage = self.fine
        if self._remaining() != 0.0 or self.coarse is not self.fine:  # the fine stage needs its own solution
            values, gain, result, objective = self._solve(
                "refine", free, values, gain, spp=opts.refine_spp, seed=opts.seed + 1,
                max_steps=opts.refine_steps if self._remaining() != 0.0 else 1,
            )
        return self._finish(values, gain, free, left_out, result, objective)

    def _finish(self, values, gain, free, left_out, result, objective) -> FitResult:
        opts = self.options
        check = self._render(values, spp=opts.check_spp, seed=opts.seed + 2)
        final_loss = _loss(np.concatenate(objective.residual_parts(check, gain)))
        self.trace.append({"time_s": time.perf_counter() - self.t0, "step": self.steps, "loss": final_loss, "phase": "check"})

        # Uncertainty: Gauss-Newton in the physical values themselves, then
        # carried to sRGB for colours. (In theta, a value at its bound has a
        # vanishing column and an infinite error; the Jacobian is taken again at
        # the values clipped clear of the bounds, where it is well defined.)
        theta = objective.packing.pack(values, gain)
        r, J = objective.jacobian(theta)
        sigma = gauss_newton_uncertainty(J / objective.packing.derivative(theta), r)
        uncertainty, reported, i = {}, {}, 0
        for name, size in zip(objective.packing.names, objective.packing.sizes):
            s = sigma[i : i + size]
            if name in COLOR_NAMES:  # to sRGB-encoded values, as written
                lin = np.asarray(values[name])
                h = 1e-6
                slope = (linear_to_srgb(np.clip(lin + h, 0, 1)) - linear_to_srgb(np.clip(lin - h, 0, 1))) / (2 * h)
                uncertainty[name] = [float(v) for v in s * slope]
            else:
                uncertainty[name] = float(s[0])
            i += size
        for name in FIT_NAMES:
            # Fitted values, and held ones the spec has no default for (so the
            # .mat renders as fitted); lobes left out are not written.
            if name in free or (name in left_out and name in HELD and PARAMETERS_BY_NAME[name].default is None):
                v = values[name]
                reported[name] = [float(c) for c in linear_to_srgb(np.asarray(v))] if name in COLOR_NAMES else float(v)
        if self.fit_gain:
            uncertainty["exposure_gain"] = float(sigma[-1])
        material = Material(
            material_type="common",
            **{n: (tuple(v) if isinstance(v, list) else v) for n, v in reported.items()},
        )
        return FitResult(
            material=material,
            fitted=list(free),
            left_out=left_out,
            values=reported,
            uncertainty=uncertainty,
            trace=self.trace,
            fit_loss=2 * result.loss,
            final_loss=final_loss,
            time_s=time.perf_counter() - self.t0,
            gain=gain if self.fit_gain else None,
            solver=opts.solver,
            steps=self.steps,
            reason=result.reason,
            renders=[img * (gain if t.fit_gain else 1.0) for img, t in zip(check, self.targets)],
        )


def fit_capture(capture, options: FitOptions = FitOptions(), *, resolution: int = DEFAULT_RESOLUTION, progress=None):
    """Fit a Common material to a capture's photos, coarse to fine: the model is
    chosen at half the fitting resolution when that is still 48 px or more and
    smaller than the fitted photos. Returns ``(result, targets)``."""
    targets = photo_targets(capture, resolution=resolution)
    half = resolution // 2
    coarse = None
    if half >= 48 and any(max(t.view.camera.width, t.view.camera.height) > half for t in targets):
        coarse = photo_targets(capture, resolution=half)
    return fit_targets(capture.sample, targets, options, progress, coarse), targets


def fit_targets(sample, targets, options: FitOptions = FitOptions(), progress=None, coarse_targets=None) -> FitResult:
    """Fit a Common OMATS2 material to ``targets`` (choosing the model on
    ``coarse_targets``, the same photos at a lower resolution, when given)."""
    return Fitter(sample, targets, options, progress, coarse_targets).run()
