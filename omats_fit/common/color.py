"""sRGB encoding of colour values.

Spec section 2.2: "The sRGB color space is assumed for RGB color values." We
read this as the values in a ``.mat`` file being sRGB-*encoded*, as colour
pickers and textures are; the renderer works on linear values. These are the
IEC 61966-2-1 transfer functions, written for NumPy arrays (and JAX arrays:
only ``where``, ``power`` and arithmetic are used).
"""

from __future__ import annotations

import numpy as np


def srgb_to_linear(c, xp=np):
    """Decode sRGB-encoded values in [0, 1] to linear."""
    c = xp.asarray(c)
    return xp.where(c <= 0.04045, c / 12.92, xp.power((xp.maximum(c, 0.04045) + 0.055) / 1.055, 2.4))


def linear_to_srgb(c, xp=np):
    """Encode linear values in [0, 1] with the sRGB transfer function."""
    c = xp.asarray(c)
    return xp.where(
        c <= 0.0031308, 12.92 * c, 1.055 * xp.power(xp.maximum(c, 0.0031308), 1.0 / 2.4) - 0.055
    )


def luminance(c_linear) -> float:
    """Relative luminance Y of a linear sRGB colour (Rec. 709 primaries)."""
    r, g, b = c_linear
    return 0.2126 * r + 0.7152 * g + 0.0722 * b
