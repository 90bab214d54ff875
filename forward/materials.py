"""Mitsuba scene-dict fragments for the OMATS material types *Glass* and *Illuminant*.

Both are composed from Mitsuba's built-in plugins: no Python BSDF is needed.
Each function returns a fresh dict, ready to put under a shape's ``"bsdf"`` or
``"emitter"`` key and to load with ``mi.load_dict``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

#: Smallest refractive index handed to Mitsuba. Its dielectrics need distinct
#: inside and outside indices (``roughdielectric`` refuses equal ones), while
#: OMATS' default is 1.0, vacuum. 1.0001 looks the same and keeps things valid.
MIN_REFRACTIVE_INDEX = 1.0001

#: Smallest GGX alpha: below it a rough lobe is numerically a delta lobe.
MIN_ALPHA = 1e-3

#: Maximum luminous efficacy of radiation, lm/W, at 555 nm.
LUMINOUS_EFFICACY = 683.0

#: Luminance weights of linear sRGB (Rec. 709) primaries.
RGB_TO_Y = (0.2126, 0.7152, 0.0722)


def _color(name: str, value: Sequence[float], upper: float) -> list[float]:
    rgb = [float(c) for c in value]
    if len(rgb) != 3 or not all(0.0 <= c <= upper and math.isfinite(c) for c in rgb):
        raise ValueError(
            f"{name} must be 3 values in [0, {upper}], got {list(value)!r}"
        )
    return rgb


def _unit(name: str, value: float) -> float:
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must lie in [0, 1], got {value!r}")
    return value


def _rgb(value: list[float]) -> dict:
    return {"type": "rgb", "value": value}


def glass_bsdf(
    base_color: Sequence[float],
    refractive_index: float,
    roughness: float,
    transparency: float,
) -> dict:
    """The BSDF of an OMATS *Glass* material.

    Parameters
    ----------
    base_color : sequence of 3 float
        Linear RGB in [0, 1]. Tints the transmitted light (per interface
        crossing, so a solid sphere applies it twice) and is the diffuse colour
        of the opaque part.
    refractive_index : float
        Index of refraction of the glass, >= 1; the outside is vacuum (1.0).
        Values below :data:`MIN_REFRACTIVE_INDEX`, such as the OMATS default
        1.0, are raised to it.
    roughness : float
        OMATS roughness in [0, 1]; GGX ``alpha = max(roughness**2, MIN_ALPHA)``.
        0 gives smooth (delta) interfaces.
    transparency : float
        In [0, 1]: the weight of the dielectric against an opaque plastic
        with the same colour, roughness and index.

    Returns
    -------
    dict
        A ``dielectric`` / ``roughdielectric`` for transparency 1, a
        ``plastic`` / ``roughplastic`` for transparency 0, otherwise a
        ``blendbsdf`` of the two with ``weight = transparency``.

    Raises
    ------
    ValueError
        If a value lies outside its range or is not finite.
    """
    color = _color("glass_bsdf(): base_color", base_color, 1.0)
    roughness = _unit("glass_bsdf(): roughness", roughness)
    transparency = _unit("glass_bsdf(): transparency", transparency)
    ior = float(refractive_index)
    if not 1.0 <= ior < math.inf:
        raise ValueError(
            f"glass_bsdf(): refractive_index must be a finite value >= 1, got {ior!r}"
        )
    ior = max(ior, MIN_REFRACTIVE_INDEX)

    # Smooth interfaces are their own plugins; rough ones need alpha > 0.
    interface = {"int_ior": ior, "ext_ior": 1.0}
    if roughness > 0.0:
        interface |= {"distribution": "ggx", "alpha": max(roughness**2, MIN_ALPHA)}
    prefix = "rough" if roughness > 0.0 else ""

    dielectric = {
        "type": prefix + "dielectric",
        **interface,
        "specular_transmittance": _rgb(color),
    }
    opaque = {
        "type": prefix + "plastic",
        **interface,
        "diffuse_reflectance": _rgb(color),
    }
    if transparency == 1.0:
        return dielectric
    if transparency == 0.0:
        return opaque
    # blendbsdf orders its children by name: weight 0 -> bsdf_0, 1 -> bsdf_1.
    return {
        "type": "blendbsdf",
        "weight": transparency,
        "bsdf_0": opaque,
        "bsdf_1": dielectric,
    }


def illuminant_emitter(emissive_color: Sequence[float], luminance: float) -> dict:
    """The area emitter of an OMATS *Illuminant* material.

    Parameters
    ----------
    emissive_color : sequence of 3 float
        Linear RGB, >= 0. Only its chromaticity matters; black counts as white.
    luminance : float
        Luminance in cd/m^2, >= 0.

    Returns
    -------
    dict
        An ``area`` emitter with constant ``radiance``, in W/(sr m^2) per channel.

    Raises
    ------
    ValueError
        If a value is negative or not finite.

    Notes
    -----
    Photometric luminance is ``L_v = K_m * integral(L_e(lambda) V(lambda))``
    with ``K_m = 683 lm/W``. In an RGB renderer we take the luminance of a
    linear-sRGB radiance triple to be ``K_m * Y`` with
    ``Y = 0.2126 R + 0.7152 G + 0.0722 B``, so that

    ``radiance = emissive_color * luminance / (683 * Y(emissive_color))``.

    This counts every radiometric unit of ``Y`` as if it were light at 555 nm,
    the peak of ``V``: real white light has a lower efficacy, so the absolute
    watts are nominal. The convention is consistent, though: a rendered
    radiance ``L`` always stands for ``683 * Y(L)`` cd/m^2, e.g. white
    ``(1, 1, 1)`` for 683 cd/m^2. A black ``emissive_color`` (``Y = 0``) with
    ``luminance > 0`` is treated as white, since luminance alone says the
    surface glows.
    """
    color = _color("illuminant_emitter(): emissive_color", emissive_color, math.inf)
    luminance = float(luminance)
    if not 0.0 <= luminance < math.inf:
        raise ValueError(
            "illuminant_emitter(): luminance must be a finite value >= 0 (cd/m^2), "
            f"got {luminance!r}"
        )
    y = sum(w * c for w, c in zip(RGB_TO_Y, color))
    if y == 0.0:
        color, y = [1.0, 1.0, 1.0], 1.0
    scale = luminance / (LUMINOUS_EFFICACY * y)
    return {"type": "area", "radiance": _rgb([c * scale for c in color])}


def illuminant_bsdf() -> dict:
    """The BSDF of an OMATS *Illuminant* surface: black, so it only emits.

    Returns
    -------
    dict
        A ``diffuse`` BSDF with zero reflectance.
    """
    return {"type": "diffuse", "reflectance": _rgb([0.0, 0.0, 0.0])}
