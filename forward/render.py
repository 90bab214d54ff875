"""Rendering views of the sample, and their derivatives, for given material values.

:class:`ViewRenderer` keeps one Mitsuba scene per view, loaded once; material
values are changed in place through ``mi.traverse`` (reloading a scene would
recompile its kernels). Derivatives come from Dr.Jit forward-mode AD, one
pass per parameter (``Integrator.render_forward``); colour parameters whose
channels do not mix (``base_color``) need one pass for all three channels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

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

    def key(self, params: mi.SceneParameters, name: str) -> str:
        for key in (f"{MATERIAL_ID}.{name}.value", f"{MATERIAL_ID}.{name}"):
            if key in params:
                return key
        raise KeyError(f"the sample's BSDF has no parameter {name!r}; it has: {list(params.keys())}")

    def set(self, values: dict) -> None:
        """Set material parameters (linear colours) in every scene."""
        for params in self.params:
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

    def jacobian(self, names: Sequence[str], *, spp: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray], list[str]]:
        """Images and their derivatives with respect to each named parameter.

        Returns ``(images, jacobians, columns)``: per view, an image
        (height, width, 3) and a Jacobian (height, width, 3, n_columns); a colour
        parameter contributes three columns (``base_color[0]`` ...).
        Primal and derivative passes use the same seed (common random numbers).
        """
        columns = []
        for name in names:
            columns += [f"{name}[{c}]" for c in range(3)] if name in COLOR_PARAMETERS else [name]
        images = self.render(spp=spp, seed=seed)
        jacobians = []
        for i, scene in enumerate(self.scenes):
            params, integrator = self.params[i], scene.integrator()
            cols = []
            for name in names:
                key = self.key(params, name)
                if name in CHANNEL_SEPARABLE:
                    tangents = [(1.0, 1.0, 1.0)]
                elif name in COLOR_PARAMETERS:
                    tangents = [tuple(float(c == k) for k in range(3)) for c in range(3)]
                else:
                    tangents = [1.0]
                for tangent in tangents:
                    grad = self._forward(scene, params, integrator, key, tangent, spp, seed + 7919 * i)
                    if name in CHANNEL_SEPARABLE:  # channel c of the image depends on component c only
                        cols += [grad * (np.arange(3) == c) for c in range(3)]
                    else:
                        cols.append(grad)
            jacobians.append(np.stack(cols, axis=-1))
        return images, jacobians, columns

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
