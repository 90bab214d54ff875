"""Fitting OMATS2 Common parameters to targets: photos, or renders of another
material (the OMATS1 conversion).

The plan, per fit:

1. A first guess: the base colour from the photos divided by the shading of a
   white Lambertian sample, then a few starts (metal or dielectric, a few
   roughnesses) compared by their loss, so the solver does not begin in the
   wrong basin (a rough metal mistaken for a glossy dielectric).
2. The core lobe (base colour, metallic, roughness, and the exposure gain where
   a photo asks for it) is solved by an optimistix least-squares solver.
3. Each optional lobe (clearcoat, sheen) is screened: a Gauss-Newton step on
   its weight alone must promise a real improvement, and a fit with it must
   deliver one; otherwise it is left out, reported, and not written.
4. A check render at higher spp with a fresh seed gives the final loss.

Residuals are relative: each photo's are divided by its mean brightness and
by the square root of its pixel count, so photos of any size and exposure count
the same, and the loss is a mean squared relative error.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from forward.render import ViewRenderer, omats2_bsdf

from ._color import linear_to_srgb
from ._material import Material
from ._scene_material import COLOR_NAMES, LOBES
from ._solve import gauss_newton_uncertainty, logit, sigmoid, sigmoid_derivative, solve
from ._targets import Target

#: Every parameter the Common fit can free, in packing order.
FIT_NAMES = LOBES["core"] + LOBES["clearcoat"] + LOBES["sheen"]
#: Starting values of an optional lobe when it is first freed.
LOBE_START = {
    "clearcoat": {"clearcoat": 0.5, "clearcoat_roughness": 0.1},
    "sheen": {"sheen": 0.5, "sheen_color": (0.5, 0.5, 0.5), "sheen_roughness": 0.5},
}
#: A lobe must cut the loss by this fraction to be kept: with 16 spp and common
#: random numbers, an unneeded lobe still fits a little of the sampling noise.
LOBE_GAIN = 0.02
#: Bounds of the values a fit may reach; clearing the ends by a little keeps
#: logits finite without moving any value visibly.
MARGIN = 1e-4


@dataclass(frozen=True)
class FitOptions:
    """How to fit. ``fit`` names the parameters to free (``None``: decide)."""

    solver: str = "lm"
    fit: tuple[str, ...] | None = None
    time_limit: float | None = None
    spp: int = 16
    check_spp: int = 64
    max_steps: int = 30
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


class _Packing:
    """Maps the free parameters (linear colours, values in [0, 1], a gain) to
    the unconstrained vector ``theta`` the solver sees, and back."""

    def __init__(self, names: Sequence[str], fit_gain: bool):
        self.names = list(names)
        self.fit_gain = fit_gain
        self.sizes = [3 if n in COLOR_NAMES else 1 for n in self.names]

    @property
    def size(self) -> int:
        return sum(self.sizes) + self.fit_gain

    def pack(self, values: dict, gain: float = 1.0) -> np.ndarray:
        parts = [np.atleast_1d(np.asarray(values[n], float)) for n in self.names]
        theta = logit(np.clip(np.concatenate(parts) if parts else np.zeros(0), MARGIN, 1 - MARGIN))
        return np.append(theta, math.log(gain)) if self.fit_gain else theta

    def unpack(self, theta: np.ndarray) -> tuple[dict, float]:
        n = sum(self.sizes)
        x = sigmoid(np.asarray(theta[:n]))
        values, i = {}, 0
        for name, size in zip(self.names, self.sizes):
            values[name] = tuple(float(v) for v in x[i : i + 3]) if size == 3 else float(x[i])
            i += size
        gain = math.exp(float(theta[n])) if self.fit_gain else 1.0
        return values, gain

    def derivative(self, theta: np.ndarray) -> np.ndarray:
        """d(physical)/d(theta), elementwise; the gain's is the gain itself."""
        n = sum(self.sizes)
        d = sigmoid_derivative(np.asarray(theta[:n]))
        return np.append(d, math.exp(float(theta[n]))) if self.fit_gain else d


class _Objective:
    """Residuals and their Jacobian in ``theta`` for one set of free parameters."""

    def __init__(self, renderer: ViewRenderer, targets: Sequence[Target], packing: _Packing, fixed: dict, spp, seed):
        self.renderer, self.targets, self.packing = renderer, list(targets), packing
        self.fixed, self.spp, self.seed = fixed, spp, seed
        self.masks = [t.weight > 0 for t in self.targets]
        self.scales = [
            np.sqrt(t.weight[m])[:, None] / (float(np.mean(t.image[m])) * math.sqrt(3 * m.sum()))
            for t, m in zip(self.targets, self.masks)
        ]

    def _set(self, theta) -> float:
        values, gain = self.packing.unpack(theta)
        self.renderer.set({**self.fixed, **values})
        return gain

    def _gains(self, gain: float) -> list[float]:
        return [gain if t.fit_gain else 1.0 for t in self.targets]

    def residual_parts(self, images, gain) -> list[np.ndarray]:
        return [
            ((g * img[m] - t.image[m]) * s).ravel()
            for img, t, m, s, g in zip(images, self.targets, self.masks, self.scales, self._gains(gain))
        ]

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        gain = self._set(theta)
        return np.concatenate(self.residual_parts(self.renderer.render(spp=self.spp, seed=self.seed), gain))

    def jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gain = self._set(theta)
        images, jacobians, _ = self.renderer.jacobian(self.packing.names, spp=self.spp, seed=self.seed)
        r = np.concatenate(self.residual_parts(images, gain))
        d = self.packing.derivative(theta)
        blocks = []
        for img, jac, t, m, s, g in zip(images, jacobians, self.targets, self.masks, self.scales, self._gains(gain)):
            block = (g * jac[m] * s[:, :, None]).reshape(-1, jac.shape[-1])
            if self.packing.fit_gain:  # d(g img)/d(log g) = g img, for photos that share the gain
                column = (g * img[m] * s).ravel() if t.fit_gain else np.zeros(block.shape[0])
                block = np.column_stack([block, column])
            blocks.append(block * d)
        return r, np.concatenate(blocks)


def _loss(r: np.ndarray) -> float:
    return float(np.dot(r, r))


def _white_shading(renderer: ViewRenderer, spp: int, seed: int) -> list[np.ndarray]:
    renderer.set({"base_color": (1.0, 1.0, 1.0), "metallic": 0.0, "roughness": 1.0})
    return renderer.render(spp=spp, seed=seed)


def _base_color_guess(targets, shading) -> tuple[float, float, float]:
    """Albedo where the sample is well lit, below its highlights (40th percentile)."""
    ratios = []
    for t, s in zip(targets, shading):
        lit = (t.weight > 0) & (s.mean(axis=2) > 0.2 * s.mean(axis=2)[t.weight > 0].max())
        ratios.append(t.image[lit] / np.maximum(s[lit], 1e-6))
    ratio = np.concatenate(ratios)
    return tuple(float(v) for v in np.clip(np.percentile(ratio, 40, axis=0), 0.02, 0.98))


class Fitter:
    """Fits a Common material to targets; see the module docstring."""

    def __init__(
        self,
        sample,
        targets: Sequence[Target],
        options: FitOptions = FitOptions(),
        progress: Callable[[str, int, float], None] | None = None,
    ):
        self.targets = list(targets)
        self.options = options
        self.progress = progress or (lambda phase, step, loss: None)
        self.fit_gain = any(t.fit_gain for t in self.targets)
        lobes = set(LOBES) - {"core"}
        if options.fit is not None:
            lobes = {lobe for lobe in lobes if set(LOBES[lobe]) & set(options.fit)}
        # One renderer with every lobe that may be freed; a lobe at weight 0
        # renders as if absent (its derivative is what the screen needs).
        start = {"base_color": (0.5, 0.5, 0.5), "metallic": 0.0, "roughness": 0.5}
        for lobe in lobes:
            start.update({n: 0.0 if n in ("clearcoat", "sheen") else v for n, v in LOBE_START[lobe].items()})
        self.candidate_lobes = [lobe for lobe in ("clearcoat", "sheen") if lobe in lobes]
        self.renderer = ViewRenderer(sample, [t.view for t in self.targets], omats2_bsdf(start))
        self.start_values = start
        self.trace: list[dict] = []
        self.t0 = time.perf_counter()
        self.steps = 0

    # -- helpers -----------------------------------------------------------

    def _remaining(self) -> float | None:
        if self.options.time_limit is None:
            return None
        return max(self.options.time_limit - (time.perf_counter() - self.t0), 0.0)

    def _objective(self, names, fixed) -> _Objective:
        return _Objective(self.renderer, self.targets, _Packing(names, self.fit_gain), fixed, self.options.spp, self.options.seed)

    def _solve(self, phase: str, names: list[str], values: dict, gain: float):
        objective = self._objective(names, {k: v for k, v in values.items() if k not in names})
        t_start = time.perf_counter() - self.t0

        def callback(step, loss, theta):
            self.progress(phase, step, 2 * loss)

        result = solve(
            objective.residuals,
            objective.jacobian,
            objective.packing.pack(values, gain),
            solver=self.options.solver,
            max_steps=self.options.max_steps,
            time_limit=self._remaining(),
            callback=callback,
        )
        for entry in result.trace:
            self.trace.append(
                {"time_s": t_start + entry["time_s"], "step": self.steps + entry["step"], "loss": 2 * entry["loss"], "phase": phase}
            )
        self.steps += result.steps
        fitted, gain = objective.packing.unpack(result.theta)
        return {**values, **fitted}, gain, result, objective

    def _loss_at(self, values: dict, gain: float) -> float:
        objective = self._objective([], values)
        return _loss(np.concatenate(objective.residual_parts(self._render(values), gain)))

    def _render(self, values: dict, spp: int | None = None, seed: int | None = None) -> list[np.ndarray]:
        self.renderer.set(values)
        return self.renderer.render(spp=spp or self.options.spp, seed=self.options.seed if seed is None else seed)

    # -- the plan ----------------------------------------------------------

    def initial_guess(self) -> tuple[dict, float]:
        shading = _white_shading(self.renderer, self.options.spp, self.options.seed)
        base = _base_color_guess(self.targets, shading)
        gain = 1.0
        best = None
        for metallic in (0.0, 1.0):
            for roughness in (0.15, 0.4, 0.7):
                values = {**self.start_values, "base_color": base, "metallic": metallic, "roughness": roughness}
                loss = self._loss_at(values, gain)
                if best is None or loss < best[0]:
                    best = (loss, values)
        self.trace.append({"time_s": time.perf_counter() - self.t0, "step": 0, "loss": best[0], "phase": "start"})
        return best[1], gain

    def _screen(self, lobe: str, values: dict, gain: float) -> str | None:
        """Why ``lobe`` is not worth fitting, or None if it may be."""
        weight = lobe  # a lobe's weight parameter bears its name
        probe = {**values, **LOBE_START[lobe], weight: MARGIN}
        objective = self._objective([weight], {k: v for k, v in probe.items() if k != weight})
        theta = objective.packing.pack(probe, gain)
        r, J = objective.jacobian(theta)
        column = J[:, 0] / objective.packing.derivative(theta)[0]  # d r / d weight
        norm = float(column @ column)
        if norm == 0.0 or float(column @ r) >= 0.0:
            return "no effect on these photos"
        predicted = (column @ r) ** 2 / norm / max(_loss(r), 1e-30)
        if predicted < LOBE_GAIN:
            return f"no effect on these photos (at most {predicted:.1%} of the loss)"
        return None

    def run(self) -> FitResult:
        opts = self.options
        values, gain = self.initial_guess()
        core = [n for n in LOBES["core"] if opts.fit is None or n in opts.fit]
        left_out: dict[str, str] = {}
        if opts.fit is not None:
            for n in LOBES["core"]:
                if n not in opts.fit:
                    left_out[n] = "not in --fit"
        values, gain, result, objective = self._solve("core", core, values, gain)
        free = list(core)
        for lobe in self.candidate_lobes:
            names = [n for n in LOBES[lobe] if opts.fit is None or n in opts.fit]
            if opts.fit is None:
                why = self._screen(lobe, values, gain)
                if why is None:
                    trial = {**values, **LOBE_START[lobe]}
                    t_values, t_gain, t_result, t_objective = self._solve(lobe, free + names, trial, gain)
                    if t_result.loss < result.loss * (1 - LOBE_GAIN):
                        values, gain, result, objective = t_values, t_gain, t_result, t_objective
                        free += names
                        continue
                    why = "no improvement worth its parameters"
                left_out.update({n: why for n in LOBES[lobe]})
                values[lobe] = 0.0  # the lobe's weight: renders as if absent
            else:
                values.update({k: v for k, v in LOBE_START[lobe].items() if k in names})
                values, gain, result, objective = self._solve(lobe, free + names, values, gain)
                free += names
                for n in LOBES[lobe]:
                    if n not in names:
                        left_out[n] = "not in --fit"
        return self._finish(values, gain, free, left_out, result, objective)

    def _finish(self, values, gain, free, left_out, result, objective) -> FitResult:
        opts = self.options
        check = self._render(values, spp=opts.check_spp, seed=opts.seed + 1000)
        final_loss = _loss(np.concatenate(objective.residual_parts(check, gain)))
        self.trace.append({"time_s": time.perf_counter() - self.t0, "step": self.steps, "loss": final_loss, "phase": "check"})

        # Uncertainty: Gauss-Newton in theta, carried to the reported values.
        sigma_theta = gauss_newton_uncertainty(result.jacobian, result.residuals)
        theta = objective.packing.pack(values, gain)
        sigma = sigma_theta * objective.packing.derivative(theta)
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
            if name in values and name not in left_out:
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
            fitted=[n for n in free],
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


def fit_targets(sample, targets, options: FitOptions = FitOptions(), progress=None) -> FitResult:
    """Fit a Common OMATS2 material to ``targets``."""
    return Fitter(sample, targets, options, progress).run()
