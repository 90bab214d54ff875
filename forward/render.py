"""Rendering views of the sample, and their derivatives, for given material values.

:class:`ViewRenderer` keeps one Mitsuba scene per view, loaded once; material
values are changed in place through ``mi.traverse`` (reloading a scene would
recompile its kernels). Derivatives come from Dr.Jit forward-mode AD: one
tangent per scalar parameter, except that colour parameters whose channels do
not mix (``base_color``) need one tangent for all three channels.

:meth:`ViewRenderer.jacobian` computes all tangents of a view in one kernel
(see :mod:`forward._prb_tangents`), reuses the primal render's radiance as
PRB's differential state instead of rendering it again, and replays that
work with ``dr.freeze`` instead of re-tracing it; the plain way, one
``Integrator.render_forward`` pass per tangent, is
:meth:`ViewRenderer.jacobian_passes` (the same numbers, about 4x slower:
``benchmarks/results_jacobian.md``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ._prb_tangents import FREEZE_WARN_AFTER, primal_with_state, supports_tangent_pass, view_jacobian
from .rig import Camera, Light, Sample
from .scene import MATERIAL_ID, scene_dict

#: Colour parameters of the OMATS2 BSDF: 3 components each.
COLOR_PARAMETERS = ("base_color", "sheen_color", "dif", "spe")
#: Colour parameters whose red, green and blue act on their own channel only,
#: so one forward pass with tangent (1, 1, 1) gives all three derivatives.
#: (``sheen_color`` mixes channels through max(sheen_color) in the albedo scaling.)
CHANNEL_SEPARABLE = ("base_color", "dif", "spe")


@dataclass(frozen=True)
class View:
    """One photo's camera and lights, and the image window to render."""

    camera: Camera
    lights: tuple[Light, ...]
    crop: tuple[int, int, int, int] | None = None


def omats2_bsdf(values: dict) -> dict:
    """The ``omats2`` plugin dict; colours are linear. Optional lobes
    (clearcoat, sheen) are built only when their weight is in ``values``."""
    return plugin_dict("omats2", values)


def omats1_bsdf(values: dict) -> dict:
    """The ``omats1`` (Phong) plugin dict: ``dif``, ``spe`` (linear), ``shi``,
    ``reflection``, ``tra``."""
    return plugin_dict("omats1", values)


def plugin_dict(plugin: str, values: dict) -> dict:
    """A BSDF plugin dict from parameter values (colours as 3-tuples)."""
    d = {"type": plugin}
    for name, value in values.items():
        if name in COLOR_PARAMETERS:
            d[name] = mi.ScalarColor3f(*(float(v) for v in value))
        else:
            d[name] = float(value)
    return d


class ViewRenderer:
    """Renders the sample in every view with one shared, mutable material.

    Parameters
    ----------
    sample : Sample
        The sample geometry.
    views : sequence of View
        One per photo.
    bsdf : dict
        The sample's BSDF plugin dict (e.g. :func:`omats2_bsdf`).
    max_depth : int
        Path depth: 2 (direct light) for a convex sample.
    """

    def __init__(self, sample: Sample, views: Sequence[View], bsdf: dict, *, max_depth: int = 2):
        self.views = list(views)
        self.scenes = [
            mi.load_dict(scene_dict(sample, v.camera, v.lights, {"bsdf": bsdf}, max_depth=max_depth, crop=v.crop))
            for v in self.views
        ]
        self.params = [mi.traverse(s) for s in self.scenes]
        # One frozen function per scene, so that a recording is only ever
        # replayed on the scene it was made on: scalar state that Dr.Jit does
        # not see (film size, integrator depth, which lobes exist) cannot differ.
        # A recording is made per (parameters, spp); the seed is an opaque input.
        self._frozen_jacobian = [dr.freeze(view_jacobian, warn_after=FREEZE_WARN_AFTER) for _ in self.scenes]

    #: Compute :meth:`jacobian` with one multi-tangent pass per view, replayed
    #: with ``dr.freeze``. False: one ``render_forward`` pass per tangent, as
    #: :meth:`jacobian_passes` (same values; for debugging or comparison).
    fast_jacobian: bool = True

    #: Its renders are Monte Carlo estimates: another seed draws other noise
    #: (:class:`.deferred.DeferredRenderer`'s are not).
    stochastic: bool = True

    def key(self, params: mi.SceneParameters, name: str) -> str:
        for key in (f"{MATERIAL_ID}.{name}.value", f"{MATERIAL_ID}.{name}"):
            if key in params:
                return key
        raise KeyError(f"the sample's BSDF has no parameter {name!r}; it has: {list(params.keys())}")

    def set(self, values: dict) -> None:
        """Set material parameters (linear colours) in every scene."""
        for params in self.params:
            self._set_in(params, values)

    def _set_in(self, params: mi.SceneParameters, values: dict) -> None:
        for name, value in values.items():
            key = self.key(params, name)
            params[key] = type(params[key])(*(float(v) for v in value)) if name in COLOR_PARAMETERS else float(value)
        params.update()

    def render(self, *, spp: int, seed: int) -> list[np.ndarray]:
        """Render every view: linear RGB arrays (height, width, 3)."""
        images = []
        for i, scene in enumerate(self.scenes):
            image = mi.render(scene, self.params[i], spp=spp, seed=seed + 7919 * i)
            images.append(np.array(image, dtype=np.float64))
        return images

    def jacobian(
        self, names: Sequence[str], *, spp: int, seed: int, grad_spp: int | None = None
    ) -> tuple[list[np.ndarray], list[np.ndarray], list[str]]:
        """Images and their derivatives with respect to each named parameter.

        Returns ``(images, jacobians, columns)``: per view, an image
        (height, width, 3) and a Jacobian (height, width, 3, n_columns); a colour
        parameter contributes three columns (``base_color[0]`` ...).
        Primal and derivative passes use the same seed (common random numbers).

        The derivatives are those of :meth:`jacobian_passes` (one
        ``render_forward`` pass per tangent), computed in one pass per view:
        see :func:`view_jacobian`. Its first call for a set of ``names`` and
        ``spp`` traces and compiles (and records a frozen function); later calls
        replay it, and see values changed by :meth:`set`. Only the ``prb``
        integrator and material (BSDF) parameters go this way; anything else,
        or ``fast_jacobian = False``, falls back to :meth:`jacobian_passes`.

        ``grad_spp`` (default ``spp``) renders the derivatives with fewer (or
        more) samples than the image. A trade-off, off by default: the
        Jacobian then costs about ``grad_spp / spp`` as much but is noisier,
        and, the sample sets differing, its noise no longer matches the image's.
        """
        grad_spp = spp if grad_spp is None else int(grad_spp)
        if not (self.fast_jacobian and all(supports_tangent_pass(s) for s in self.scenes)):
            return self.jacobian_passes(names, spp=spp, seed=seed, grad_spp=grad_spp)
        images, jacobians = [], []
        for i, scene in enumerate(self.scenes):
            tangents = self._tangents(self.params[i], names)
            sources = tuple((key, t) for _, key, t in tangents)
            frozen = self._frozen_jacobian[i]
            args = (scene, sources, spp, grad_spp, dr.opaque(mi.UInt32, seed + 7919 * i))
            if getattr(frozen, "n_recordings", None) == 0:
                # A scene's first render initialises state that a recording
                # cannot keep (Dr.Jit would discard it and trace again).
                primal_with_state(scene, spp, seed)
            try:
                image, *grads = frozen(*args)
            except RuntimeError:
                # Some scenes hold state dr.freeze cannot traverse (seen with
                # directional lights): trace those every call instead.
                self._frozen_jacobian[i] = view_jacobian
                image, *grads = view_jacobian(*args)
            images.append(np.array(image, dtype=np.float64))
            jacobians.append(_stack_columns(tangents, [np.array(g, dtype=np.float64) for g in grads]))
        return images, jacobians, _columns(names)

    def jacobian_passes(
        self, names: Sequence[str], *, spp: int, seed: int, grad_spp: int | None = None
    ) -> tuple[list[np.ndarray], list[np.ndarray], list[str]]:
        """:meth:`jacobian` the plain way: ``mi.render`` for the images and one
        ``Integrator.render_forward`` pass per tangent, traced every call."""
        grad_spp = spp if grad_spp is None else int(grad_spp)
        images = self.render(spp=spp, seed=seed)
        jacobians = []
        for i, scene in enumerate(self.scenes):
            params, integrator = self.params[i], scene.integrator()
            tangents = self._tangents(params, names)
            grads = [self._forward(scene, params, integrator, key, t, grad_spp, seed + 7919 * i) for _, key, t in tangents]
            jacobians.append(_stack_columns(tangents, grads))
        return images, jacobians, _columns(names)

    def _tangents(self, params: mi.SceneParameters, names: Sequence[str]) -> list[tuple[str, str, float | tuple]]:
        """``(name, key, tangent)`` per forward-mode tangent, in column order."""
        out = []
        for name in names:
            key = self.key(params, name)
            if name in CHANNEL_SEPARABLE:
                out.append((name, key, (1.0, 1.0, 1.0)))
            elif name in COLOR_PARAMETERS:
                out += [(name, key, tuple(float(c == k) for k in range(3))) for c in range(3)]
            else:
                out.append((name, key, 1.0))
        return out

    @staticmethod
    def _forward(scene, params, integrator, key, tangent, spp, seed) -> np.ndarray:
        value = params[key]
        dr.enable_grad(value)
        params.update()
        dr.set_grad(value, type(value)(*tangent) if isinstance(tangent, tuple) else tangent)
        try:
            grad = integrator.render_forward(scene, params=params, seed=seed, spp=spp)
            return np.array(grad, dtype=np.float64)
        finally:
            dr.disable_grad(value)
            params.update()


def _columns(names: Sequence[str]) -> list[str]:
    columns = []
    for name in names:
        columns += [f"{name}[{c}]" for c in range(3)] if name in COLOR_PARAMETERS else [name]
    return columns


def _stack_columns(tangents, grads) -> np.ndarray:
    """The Jacobian (height, width, 3, n_columns) from one gradient image per tangent."""
    width = sum(3 if name in CHANNEL_SEPARABLE else 1 for name, _, _ in tangents)
    jacobian = np.zeros((*np.shape(grads[0]), width))
    column = 0
    for (name, _, _), grad in zip(tangents, grads):
        if name in CHANNEL_SEPARABLE:  # channel c of the image depends on component c only
            for c in range(3):
                jacobian[..., c, column + c] = grad[..., c]
            column += 3
        else:
            jacobian[..., column] = grad
            column += 1
    return jacobian
