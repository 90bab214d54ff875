"""The model difference renderers make toward a sample's rim, and what a fit
loses once it is allowed for.

Renderers drawing the same dielectric differ most where the view grazes the
surface: Cycles scales its diffuse by one minus the specular layer's albedo
(its photos of a glossy grey are darker than OMATS2's beyond 0.7 of the
radius), Disney's diffuse brightens there, glTF's weights it by
``1 - F(V.H)``. A clearcoat's own signature beside a specular lobe is of
that shape too: ``1 - c Fc(N.V)`` darkens the base toward the rim. So a coat
whose gain a rim-shaped difference of free size would give as well is no
evidence of a coat (Cycles' blue satin under a sky: a coat of 0.19 lowered
the loss from 4.8e-4 to 2.3e-4, all but 7e-6 of which such a difference
gives both answers as well).

The difference is the render times ``1 + eta (1 - N.V)^RIM_POWER``, linearised
in ``eta`` beside the fit's own parameters.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .objective import Objective

#: The power of ``1 - N.V`` in the rim's shape. Of powers 2, 3 and 5, 3 took
#: the most of the loss of a one-lobe fit to Cycles' photos of mid-grey glossy
#: and white plastic under the studio map (38 % and 58 %).
RIM_POWER = 3
#: The relative size of the finite step in ``eta``: residuals are smooth in it.
_STEP = 1e-3


def _film_shape(scene: mi.Scene) -> tuple[int, int]:
    """(height, width) of ``scene``'s cropped film."""
    width, height = (int(v) for v in scene.sensors()[0].film().crop_size())
    return height, width


def view_cosines(scene: mi.Scene, shape: tuple[int, int]) -> np.ndarray:
    """``N.V`` at every pixel's centre of ``scene``'s (cropped) film, (height,
    width); 0 where the pixel's centre misses the sample."""
    sensor = scene.sensors()[0]
    height, width = _film_shape(scene)
    if (height, width) != tuple(shape):
        raise ValueError(f"view_cosines(): a film of {height} x {width} for a mask of {shape}")
    with dr.suspend_grad():
        idx = dr.arange(mi.UInt32, width * height)
        position = mi.Vector2f((mi.Float(idx % width) + 0.5) / width, (mi.Float(idx // width) + 0.5) / height)
        ray, _ = sensor.sample_ray(0.0, 0.5, position, mi.Vector2f(0.5))
        si = scene.ray_intersect(ray)
        cosine = dr.select(si.is_valid(), dr.abs(si.wi.z), 0.0)
    return np.array(cosine, np.float64).reshape(height, width)


def rim_gain(objective: Objective, theta: np.ndarray) -> float:
    """How much lower ``objective``'s loss at ``theta`` gets once a rim-shaped
    difference of any size (either sign) is allowed beside its free
    parameters, to first order; 0 where the renderer's views and films do
    not match the photos one to one."""
    scenes = getattr(objective.renderer, "scenes", None)
    if scenes is None or len(scenes) != len(objective.terms) or any(
            _film_shape(s) != p.mask.shape for s, p in zip(scenes, objective.terms)):
        return 0.0
    r, J = objective.jacobian(theta)
    gain = objective.packing.unpack(theta)[1]
    pixels = objective.pixels()
    shaped = [x * (1.0 + _STEP * (1.0 - view_cosines(s, p.mask.shape)[p.mask][:, None]) ** RIM_POWER)
              for x, s, p in zip(pixels, scenes, objective.terms)]
    base = objective.pixel_residuals(pixels, gain)
    column = (objective.pixel_residuals(shaped, gain) - base) / _STEP
    moving = J[:, np.any(J != 0.0, axis=0)]  # the held parameters' columns are 0
    if moving.size:
        coef, *_ = np.linalg.lstsq(moving, column, rcond=None)
        column = column - moving @ coef
    norm = float(column @ column)
    return 0.5 * float(column @ r) ** 2 / norm if norm > 0.0 else 0.0
