"""The fit's objective: residuals between renders and photos, and their Jacobian
in the solver's unconstrained parameters.

A residual compares ``log1p(x / tau)`` of render and photo, with ``tau`` the
photo's mean brightness in the mask, per channel: near-linear in the body of
the sample, logarithmic in highlights, so neither the many mid-tone pixels nor
a few highlight pixels decide the fit alone. Each photo's residuals are scaled
by ``sqrt(weight / (3 N))`` (N its pixels), so every photo counts the same and
the loss, ``0.5 * sum(r**2)`` as in optimistix, is half a mean over pixels.

Clipped pixels are censored data: a channel at an 8-bit photo's clip level
says "at least this bright", so it adds a residual only where the render falls
below it; a channel at 0 in an integer photo says "at most one quantisation
step", so it adds one only where the render rises above that step.

A path tracer's residuals and Jacobian come from renders of different seeds
(:data:`RESIDUAL_SEED_OFFSET`): with one seed, the solve fits that seed's
noise.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..capture.targets import Target
from ..render.scene_material import COLOR_NAMES
from .transforms import (
    exp_positive,
    exp_positive_derivative,
    log_positive,
    logit,
    sigmoid,
    sigmoid_derivative,
)

#: Values are packed this far inside [0, 1]: a start exactly on a bound would
#: sit where the interval transform clips and has no derivative.
MARGIN = 1e-4


#: The seed of a path tracer's residuals, after its Jacobian's. From one render,
#: the solve's gradient ``J^T r`` holds the correlation of the Jacobian's and the
#: residual's noise, and the solve follows it into that seed's noise, toward
#: parameters that render it: Cycles' white matte paint (roughness 0.95) under
#: a sky with a sun, at 16 spp, fitted roughness 0.016, whose loss on that seed
#: (0.00416) was below the truth's (0.00429), and five times the truth's at 256
#: spp. From independent renders the gradient's expectation is the noiseless
#: one's (the price: one more render per step).
RESIDUAL_SEED_OFFSET = 1


def loss_of(r: np.ndarray) -> float:
    """The loss convention of the whole fit (optimistix's): ``0.5 * sum(r**2)``."""
    return 0.5 * float(np.einsum("i,i", r, r))  # not BLAS: its threads fight on a busy machine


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

    def columns(self, names: Sequence[str]) -> np.ndarray:
        """The indices in ``theta`` of the named parameters' components."""
        starts = np.cumsum([0, *self.sizes])
        return np.concatenate([np.arange(starts[i], starts[i + 1]) for i, n in enumerate(self.names) if n in names] or [np.zeros(0, int)])

    def derivative(self, theta: np.ndarray) -> np.ndarray:
        """d(physical)/d(theta), elementwise; the gain's is the gain itself."""
        n = sum(self.sizes)
        d = sigmoid_derivative(np.asarray(theta[:n]))
        return np.append(d, exp_positive_derivative(theta[n])) if self.fit_gain else d


class PhotoTerms:
    """What the residuals of one photo compare against, computed once.

    Attributes: ``mask`` (pixels with weight), ``tau`` (per channel), ``scale``
    (per pixel, a column), ``goal`` (``log1p(photo / tau)``), ``above``
    (channels whose true value is at least the photo's: clipped), ``below``
    (channels whose true value is at most ``ceiling``: black in an integer
    photo) and ``ceiling`` (``log1p(floor / tau)``).
    """

    def __init__(self, target: Target):
        self.target = target
        self.mask = target.weight > 0
        pixels = target.image[self.mask]
        # Per channel, so that the colour of a dark channel (the green of a red
        # lacquer) is fitted to its own precision; floored for black channels.
        tau = np.mean(pixels, axis=0)
        self.tau = np.maximum(tau, max(1e-3 * tau.max(), 1e-12))
        self.scale = np.sqrt(target.weight[self.mask] / (3 * self.mask.sum()))[:, None]
        self.goal = np.log1p(pixels / self.tau)
        clipped = getattr(target, "clipped", None)
        self.above = np.zeros_like(self.goal, bool) if clipped is None else clipped[self.mask]
        floor = float(getattr(target, "floor", 0.0) or 0.0)
        self.below = (pixels <= 0.0) & (floor > 0.0) & ~self.above
        self.ceiling = np.log1p(floor / self.tau) * np.ones_like(self.goal)
        self.censored = bool(self.above.any() or self.below.any())
        # Full (pixels, 3) copies for the residuals: NumPy broadcasts a (3,)
        # or (pixels, 1) operand over the last axis in inner loops of 3
        # elements, 8x slower on the search's (points, pixels, 3) arrays.
        self._tau = np.ascontiguousarray(np.broadcast_to(self.tau, self.goal.shape))
        self._scale = np.ascontiguousarray(np.broadcast_to(self.scale, self.goal.shape))

    def residual_and_slope(self, image: np.ndarray, gain: float) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (pixels, 3) of ``gain * image`` and d(residual)/d(gain * image)."""
        return self.pixel_residual_and_slope(image[self.mask], gain)

    def pixel_residual(self, pixels: np.ndarray, gain: float, dtype=np.float64) -> np.ndarray:
        """The residuals of ``gain * pixels``, the masked pixels alone, (pixels, 3),
        computed in ``dtype`` (the grid search ranks its points in float32, in
        which the photo's own ``goal`` is, at twice the speed)."""
        # In place: the grid search passes (points, pixels, 3) at once.
        z = np.multiply(pixels, gain, dtype=dtype)
        np.maximum(z, 0.0, out=z)
        z /= self._tau
        # log1p(z) as log(1 + z): NumPy vectorises log and not log1p (2.5x
        # here), and a residual, a difference of logs, sees the absolute
        # error (1e-16), not the relative one.
        z += 1.0
        np.log(z, out=z)
        if not self.censored:
            z -= self.goal
            z *= self._scale.astype(dtype, copy=False)
            return z
        d = z - self.goal
        d = np.where(self.above & (d > 0), 0.0, d)  # brighter than the clip level: consistent
        d = np.where(self.below, np.maximum(z - self.ceiling, 0.0), d)  # darker than a step: consistent
        return d * self._scale.astype(dtype, copy=False)

    def pixel_residual_and_slope(self, pixels: np.ndarray, gain: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`residual_and_slope` of the masked pixels alone, (pixels, 3)."""
        r = self.pixel_residual(pixels, gain)
        # Zero where censored pixels agree with the photo (and wherever scale is 0).
        slope = np.where(r != 0.0, self._scale / (self._tau + np.maximum(gain * pixels, 0.0)), 0.0)
        return r, slope


class Objective:
    """Residuals and their Jacobian in ``theta`` for one set of free parameters.

    Parameters
    ----------
    renderer : a renderer of :mod:`forward` (``set``, ``render``, ``jacobian``)
    targets : sequence of Target
    packing : Packing
        The free parameters.
    fixed : dict
        Values of the parameters held fixed (linear colours).
    free : sequence of str, optional
        The packed parameters that may move (default: all). The others keep a
        zero Jacobian column, so the solver never moves them: every solve of
        one fit then has the same shape, and its step compiles once.
    spp, seed : int
        Passed to the renderer (the path tracer's; deferred shading ignores them).
    """

    def __init__(
        self, renderer, targets: Sequence[Target], packing: Packing, fixed: dict, spp: int = 16, seed: int = 1, free=None
    ):
        self.renderer, self.targets, self.packing = renderer, list(targets), packing
        self.fixed, self.spp, self.seed = fixed, spp, seed
        self.residual_seed = seed + RESIDUAL_SEED_OFFSET if getattr(renderer, "stochastic", False) else seed
        self.free = [n for n in packing.names if free is None or n in free]
        self.terms = [PhotoTerms(t) for t in self.targets]
        self._last = None
        # A renderer that shades exactly these pixels returns them alone.
        masks = getattr(renderer, "pixel_masks", None)
        self._compact = masks is not None and all(np.array_equal(m, p.mask) for m, p in zip(masks, self.terms))

    # The Adam baseline reads these per photo.
    @property
    def masks(self):
        return [p.mask for p in self.terms]

    @property
    def taus(self):
        return [p.tau for p in self.terms]

    @property
    def scales(self):
        return [p.scale for p in self.terms]

    @property
    def goals(self):
        return [p.goal for p in self.terms]

    def _gains(self, gain: float):
        return [gain if t.fit_gain else 1.0 for t in self.targets]

    def residual_parts(self, images, gain: float = 1.0) -> list[np.ndarray]:
        return [p.residual_and_slope(img, g)[0].ravel() for p, img, g in zip(self.terms, images, self._gains(gain))]

    def _set(self, theta) -> float:
        values, gain = self.packing.unpack(theta)
        self.renderer.set({**self.fixed, **values})
        return gain

    def pixels(self) -> list[np.ndarray]:
        """The render of every photo's masked pixels, (pixels, 3) each."""
        if self._compact:
            return self.renderer.render_pixels()
        return [img[p.mask] for img, p in zip(self.renderer.render(spp=self.spp, seed=self.residual_seed), self.terms)]

    def pixels_at(self, points: Sequence[dict]) -> list[list[np.ndarray]]:
        """:meth:`pixels` at each of ``points`` (values dicts): shaded together
        where the renderer can (deferred shading; its values are then left as
        they were), else one after another (it then holds the last point's)."""
        if self._compact and hasattr(self.renderer, "render_pixels_at"):
            return self.renderer.render_pixels_at(points)
        out = []
        for p in points:
            self.renderer.set(p)
            out.append(self.pixels())
        return out

    def affine_pixels_at(self, points: Sequence[dict], name: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """``(at_zero, slope)``, per photo, (points, pixels, 3): the masked
        pixels at each of ``points`` with the colour ``name`` at 0, and their
        change per unit of each channel of it (a colour the render is affine
        in, channel by channel: the base colour). In one pass where the
        renderer can, else from renders at 0 and at 1."""
        if self._compact and hasattr(self.renderer, "render_pixels_affine_at"):
            return self.renderer.render_pixels_affine_at(points, name)
        zero = self.pixels_at([{**p, name: (0.0, 0.0, 0.0)} for p in points])
        one = self.pixels_at([{**p, name: (1.0, 1.0, 1.0)} for p in points])
        at_zero = [np.stack([z[i] for z in zero]) for i in range(len(self.terms))]
        return at_zero, [np.stack([o[i] for o in one]) - z for i, z in enumerate(at_zero)]

    def _pixel_jacobian(self, names) -> tuple[list[np.ndarray], list[np.ndarray]]:
        if self._compact:
            return self.renderer.jacobian_pixels(names)
        images, jacobians, _ = self.renderer.jacobian(names, spp=self.spp, seed=self.seed)
        return [img[p.mask] for img, p in zip(images, self.terms)], [j[p.mask] for j, p in zip(jacobians, self.terms)]

    def pixel_residuals(self, pixels: Sequence[np.ndarray], gain: float = 1.0) -> np.ndarray:
        """All residuals, from :meth:`pixels`."""
        return np.concatenate(
            [p.pixel_residual(x, g).ravel() for p, x, g in zip(self.terms, pixels, self._gains(gain))]
        )

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        gain = self._set(theta)
        return self.pixel_residuals(self.pixels(), gain)

    def jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = np.asarray(theta).tobytes()
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        gain = self._set(theta)
        pixels, jacobians = self._pixel_jacobian(self.free)
        # The residuals from another seed than the Jacobian (and its slope), if any.
        residual_pixels = self.pixels() if self.residual_seed != self.seed else pixels
        d = self.packing.derivative(theta)
        columns = self.packing.columns(self.free)
        rs, blocks = [], []
        for p, x, x_r, jac, g in zip(self.terms, pixels, residual_pixels, jacobians, self._gains(gain)):
            r, slope = p.pixel_residual_and_slope(x, g)
            if x_r is not x:
                r = p.pixel_residual(x_r, g)
            rs.append(r.ravel())
            # d(residual)/d(theta): the residual's slope, times the gain, times
            # the render's derivative, times d(value)/d(theta); in one pass.
            scaled = jac.reshape(r.size, -1) * (g * slope).reshape(-1, 1)
            scaled *= d[columns]
            block = np.zeros((r.size, d.size))
            block[:, columns] = scaled
            if self.packing.fit_gain and p.target.fit_gain:  # d(g x)/dg = x, for the photos that share the gain
                block[:, -1] = (x * slope).ravel() * d[-1]
            blocks.append(block)
        both = (rs[0], blocks[0]) if len(rs) == 1 else (np.concatenate(rs), np.concatenate(blocks))
        self._last = (key, both)
        return both
