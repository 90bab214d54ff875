"""OMATS1 -> OMATS2 by rendering and refitting (``omats-fit convert``).

An OMATS1 material is rendered the way older real-time applications showed it
(the ``omats1`` Phong plugin) in a standard rig (``configs/convert_rig.toml``);
those renders are then the photos of an ordinary OMATS2 fit. The analytic
derivation of ``_convert`` is the baseline: the report gives the loss of both
against the OMATS1 renders, so the refit's gain over it is measured, not assumed.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from forward.deferred import DeferredRenderer
from forward.render import View, omats1_bsdf

from ._capture import load_capture
from ._color import srgb_to_linear
from ._convert import omats2_from_omats1
from ._fit import FitOptions, FitResult, fit_targets, make_renderer
from ._objective import Objective, Packing
from ._material import Material
from ._scene_material import LOBES, linear_values
from ._targets import Target, crop_box, silhouette_weight

from ._constants import CONVERT_RIG  # omats_fit/data/convert_rig.toml, package data


def omats1_values(m: Material) -> dict:
    """The ``omats1`` plugin's parameters of ``m`` (spec defaults filled in)."""
    return {
        "dif": tuple(srgb_to_linear(np.array(m.value("base_color"))).tolist()),
        "spe": tuple(srgb_to_linear(np.array(m.value("specular_color"))).tolist()),
        "shi": float(m.value("shininess")),
        "reflection": float(m.value("specular_factor")),
        "tra": float(m.value("transparency")),
    }


def reference_targets(m: Material, rig: Path = CONVERT_RIG) -> tuple[object, list[Target]]:
    """The rig's sample and, per view, the OMATS1 render of ``m`` as a target."""
    capture = load_capture(rig, photos_must_exist=False)
    views, weights = [], []
    for photo in capture.photos:
        weight = silhouette_weight(capture.sample, photo.camera)
        views.append(View(photo.camera, photo.lights, crop_box(weight)))
        weights.append(weight)
    # Deferred shading: exact for the rig's point lights, and deterministic.
    images = DeferredRenderer(capture.sample, views, omats1_bsdf(omats1_values(m))).render()
    targets = []
    for photo, view, weight, image in zip(capture.photos, views, weights, images):
        x, y, w, h = view.crop
        targets.append(Target(photo.file.stem, view, image, weight[y : y + h, x : x + w]))
    return capture.sample, targets


@dataclasses.dataclass
class Conversion:
    """A converted material with the evidence for it."""

    material: Material
    fit: FitResult
    analytic: Material
    analytic_loss: float


def convert_material(m: Material, options: FitOptions = FitOptions(), progress=None) -> Conversion:
    """Refit ``m``'s OMATS1 look as OMATS2; keep every key it had, add the fitted ones."""
    sample, targets = reference_targets(m)
    result = fit_targets(sample, targets, options, progress)
    analytic = omats2_from_omats1(m)
    # The analytic baseline's loss, on the same terms as the fit's final loss.
    baseline = linear_values(analytic, LOBES["core"])
    renderer = make_renderer(result.renderer, sample, targets, baseline)
    analytic_loss = Objective(renderer, targets, Packing([], False), {}, options.check_spp, options.seed + 2).loss_at(baseline)
    fitted = {k: (tuple(v) if isinstance(v, list) else v) for k, v in result.values.items()}
    return Conversion(m.replace(**fitted), result, analytic, analytic_loss)
