"""Export: the OMATS1 keys (``spe``, ``shi``, ``reflection``) written beside an OMATS2
material, fitted to its renders in the conversion rig (:mod:`.refit`, "Export")."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..common.color import linear_to_srgb, srgb_to_linear
from ..common.constants import CONVERT_RIG
from ..mat.material import Material
from ..mat.omats1 import omats1_from_omats2
from .rig import (
    EVAL_LIGHT_SAMPLES,
    Rig,
    load_rig,
    mirror_images,
    omats1_renders,
    omats1_values,
    omats2_values,
    targets_of,
)
from .search import _objective, best_gain, omats2_renders

#: Shininess and reflection levels of the export fit.
SHININESS_LEVELS = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 1024.0)

REFLECTION_LEVELS = (0.0, 0.25, 0.5, 0.75, 1.0)

#: The analytic export is kept where its image error is within this fraction
#: of the fitted one's ("as low").
EXPORT_TIE = 0.02


@dataclasses.dataclass
class Export:
    """OMATS1 keys for an OMATS2 material, with their evidence."""

    material: Material  # the OMATS2 material with spe, shi, reflection filled in
    method: str  # "fitted" or "analytic"
    fitted_error: float
    analytic_error: float
    fitted: dict  # spe (sRGB), shi, reflection
    analytic: dict


def _phong_unit(rig: Rig, shininess: float) -> list:
    """The omats1 render per unit of ``spe`` at ``shininess``, reflection 0
    and ``dif`` 0: the Phong highlight under every light."""
    values = {"dif": (0.0, 0.0, 0.0), "spe": (1.0, 1.0, 1.0), "shi": shininess, "reflection": 0.0, "tra": 0.0}
    return omats1_renders(values, rig, n_light_samples=EVAL_LIGHT_SAMPLES)


def _spe_level(terms, base, slope, tint: np.ndarray) -> float:
    """The level ``k`` of ``spe = k * tint`` minimising the (linearised)
    loss of the render ``base + spe * slope``, clipped so that ``spe`` stays
    within [0, 1]."""
    num = den = 0.0
    for p, b, s in zip(terms, base, slope):
        y = p.target.image[p.mask]
        w = (p.scale / (p.tau + y)) ** 2
        a = s[p.mask] * tint
        num += float(np.sum(w * a * (y - b[p.mask])))
        den += float(np.sum(w * a * a))
    return float(np.clip(num / max(den, 1e-300), 0.0, 1.0 / max(float(tint.max()), 1e-12)))


def omats1_from_omats2_fitted(m: Material, *, rig: Path = CONVERT_RIG) -> Export:
    """The OMATS1 keys (``spe``, ``shi``, ``reflection``) that make the
    ``omats1`` plugin look most like ``m`` in the rig, or the analytic ones
    (:func:`omats1_from_omats2`) where their image error is as low (within
    :data:`EXPORT_TIE`). Keys ``m`` already has are kept."""
    from ..fitting.objective import PhotoTerms

    r = load_rig(Path(rig))
    values = omats2_values(m)
    targets = targets_of(omats2_renders(r, values), r)
    terms = [PhotoTerms(t) for t in targets]
    dif = tuple(srgb_to_linear(np.array(m.value("base_color"))).tolist())
    mirror = mirror_images(r)

    scorer = _objective(None, targets, values)  # the residuals only, no renderer

    def loss(images) -> float:  # with the auto-exposed views' best gain, as image_error
        return best_gain(scorer, images)[1]

    analytic = omats1_from_omats2(m.replace(specular_color=None, shininess=None, specular_factor=None))
    a = omats1_values(analytic, opaque=True)
    analytic_error = loss(omats1_renders({**a, "dif": dif}, r, n_light_samples=EVAL_LIGHT_SAMPLES))

    # A dielectric's specular colour is grey (F0 is achromatic); a metal's is
    # its base colour: one level to fit, in closed form.
    metallic = float(values.get("metallic", 0.0))
    tint = np.asarray(values["base_color"], float) if metallic >= 0.5 else np.ones(3)
    tint = tint / max(float(tint.max()), 1e-6) if tint.max() > 0 else np.ones(3)
    base = omats1_renders({"dif": dif, "spe": (0.0, 0.0, 0.0), "shi": 1.0, "reflection": 0.0, "tra": 0.0}, r, n_light_samples=EVAL_LIGHT_SAMPLES)
    best = (np.inf, None)
    for shi in SHININESS_LEVELS:
        unit = _phong_unit(r, shi)
        for refl in REFLECTION_LEVELS:
            slope = [u + refl * mi for u, mi in zip(unit, mirror)]
            spe = _spe_level(terms, base, slope, tint) * tint
            err = loss([b + spe * s for b, s in zip(base, slope)])
            if err < best[0]:
                best = (err, {"spe": spe, "shi": shi, "reflection": refl})
    fitted_error, f = best
    fitted = {
        "specular_color": tuple(float(c) for c in linear_to_srgb(f["spe"])),
        "shininess": float(f["shi"]),
        "specular_factor": float(f["reflection"]),
    }
    analytic_keys = {k: getattr(analytic, k) for k in ("specular_color", "shininess", "specular_factor")}
    use_analytic = analytic_error <= fitted_error * (1.0 + EXPORT_TIE)
    keys = analytic_keys if use_analytic else fitted
    keys = {k: v for k, v in keys.items() if getattr(m, k) is None}
    return Export(
        material=m.replace(**keys), method="analytic" if use_analytic else "fitted",
        fitted_error=float(fitted_error), analytic_error=float(analytic_error), fitted=fitted, analytic=analytic_keys,
    )
