"""Analytic OMATS1 <-> OMATS2 derivations: the baseline the render-and-refit
conversion is measured against.

Spec section 1: an OMATS2 application derives the OMATS2 parameters that an
OMATS1 material lacks (appendix B), and when exporting it derives the OMATS1
parameters from the OMATS2 ones. The spec leaves the procedures open; ours are:

Shininess <-> roughness
    OMATS1's Shininess is the exponent n of a Phong lobe cos^n of the angle to
    the mirror direction. A Blinn-Phong exponent n_b about the half vector
    matches a Phong exponent n = n_b / 4 (the half-vector angle is half the
    mirror angle: cos(t/2)^(4n) ~ cos(t)^n for small t), and Walter et al.
    2007 ("Microfacet models for refraction", eq. 30) match Blinn-Phong to a
    microfacet slope width alpha by n_b = 2 / alpha^2 - 2. With glTF's
    alpha = roughness^2 (Karis's mapping, cited in ``reference/anchors.md`` s. 4)
    this gives ``roughness = (2 n + 1) ** -0.25`` and ``n = (roughness**-4 - 1) / 2``.
    Default Shininess 30 maps to roughness 0.358. FBX2glTF omits the outer
    square root; Assimp and Babylon.js use ad-hoc curves.

Specular colour <-> metallic and base colour
    Dielectrics reflect an achromatic F0 = 0.04 at normal incidence; metals
    reflect their base colour. We read OMATS1's Specular_Color as F0 and its
    Base_Color as the diffuse colour, as the specular-glossiness workflow does,
    and invert ``F0 = mix(0.04, base, metallic)``,
    ``diffuse = base (1 - 0.04) (1 - metallic)`` with the quadratic that
    Babylon.js's glTF exporter uses (``_SolveMetallic``, after the
    KHR_materials_pbrSpecularGlossiness conversion sample), on perceived
    brightness. A black Specular_Color (the OMATS1 default) means no highlight
    at all: metallic 0 and roughness 1, which avoids appendix B's first caution
    ("materials shine more intensely") for matte OMATS1 materials. Appendix B's
    second caution (chrome not recognised as metal) is met by the quadratic: a
    bright Specular_Color over a dark Base_Color solves to metallic near 1.

Specular_Factor (``reflection``)
    The weight of the specular colour in mirror reflections of the
    environment. A rough PBR surface blurs its reflection away, an old
    application's mirror does not; we export ``reflection = 1 - roughness``,
    the simplest monotone choice, and ignore it on import (its default, 1.0,
    carries no evidence).

All colours are decoded from sRGB first and encoded again (see ``_color``).
The key ``dif`` is shared by Base_Color in both models, so exporting leaves it
as the OMATS2 base colour.
"""

from __future__ import annotations

import math

import numpy as np

from ..common.color import linear_to_srgb, srgb_to_linear
from ..forward.constants import F0_DIELECTRIC
from .material import Material

#: Shininess written for roughness 0 (the exponent diverges there).
MAX_SHININESS = 10000.0


def roughness_from_shininess(shininess: float) -> float:
    """glTF roughness of a Phong exponent: ``(2 n + 1) ** -0.25``."""
    return float((2.0 * max(shininess, 0.0) + 1.0) ** -0.25)


def shininess_from_roughness(roughness: float) -> float:
    """Phong exponent of a glTF roughness: ``(roughness**-4 - 1) / 2``, capped."""
    floor = roughness_from_shininess(MAX_SHININESS)
    return float((max(roughness, floor) ** -4 - 1.0) / 2.0)


def _perceived_brightness(c) -> float:
    r, g, b = c
    return math.sqrt(0.299 * r * r + 0.587 * g * g + 0.114 * b * b)


def solve_metallic(diffuse: float, specular: float, one_minus_specular_strength: float) -> float:
    """Metallic from the brightness of diffuse and specular colours (Babylon.js)."""
    if specular < F0_DIELECTRIC:
        return 0.0
    a = F0_DIELECTRIC
    b = diffuse * one_minus_specular_strength / (1.0 - F0_DIELECTRIC) + specular - 2.0 * F0_DIELECTRIC
    c = F0_DIELECTRIC - specular
    discriminant = max(b * b - 4.0 * a * c, 0.0)
    return float(np.clip((-b + math.sqrt(discriminant)) / (2.0 * a), 0.0, 1.0))


def _rgb(values) -> tuple[float, float, float]:
    r, g, b = (float(v) for v in np.clip(values, 0.0, 1.0))
    return (r, g, b)


def omats2_from_omats1(m: Material) -> Material:
    """Fill in the OMATS2 parameters an OMATS1 material lacks.

    Sets ``metallic``, ``roughness`` and (for a metal) ``base_color`` when ``metallic`` and
    ``roughness`` are not both given; everything else is kept.
    """
    if m.metallic is not None and m.roughness is not None:
        return m
    diffuse = srgb_to_linear(np.array(m.value("base_color")))
    specular = srgb_to_linear(np.array(m.value("specular_color")))
    strength = float(specular.max())
    if m.metallic is not None:
        metallic = m.metallic
    else:
        metallic = solve_metallic(_perceived_brightness(diffuse), _perceived_brightness(specular), 1.0 - strength)
    if m.roughness is not None:
        roughness = m.roughness
    elif strength == 0.0:
        roughness = 1.0
    else:
        roughness = roughness_from_shininess(m.value("shininess"))
    if metallic == 0.0:  # a dielectric's base colour is its diffuse colour
        return m.replace(metallic=metallic, roughness=roughness)
    eps = 1e-6
    from_diffuse = diffuse * (1.0 - strength) / (1.0 - F0_DIELECTRIC) / max(1.0 - metallic, eps)
    from_specular = (specular - F0_DIELECTRIC * (1.0 - metallic)) / max(metallic, eps)
    base = from_diffuse + (from_specular - from_diffuse) * metallic**2
    base_color = _rgb(linear_to_srgb(np.clip(base, 0.0, 1.0)))
    return m.replace(metallic=metallic, roughness=roughness, base_color=base_color)


def omats1_from_omats2(m: Material) -> Material:
    """Fill in the OMATS1 keys (``spe``, ``shi``, ``reflection``) an OMATS2
    material lacks, for export to older applications."""
    metallic = m.value("metallic") if m.metallic is not None else 0.0
    roughness = m.roughness if m.roughness is not None else 0.5
    base = srgb_to_linear(np.array(m.value("base_color")))
    f0 = F0_DIELECTRIC + (base - F0_DIELECTRIC) * metallic
    changes = {}
    if m.specular_color is None:
        changes["specular_color"] = _rgb(linear_to_srgb(f0))
    if m.shininess is None:
        changes["shininess"] = shininess_from_roughness(roughness)
    if m.specular_factor is None:
        changes["specular_factor"] = 1.0 - roughness
    return m.replace(**changes) if changes else m
