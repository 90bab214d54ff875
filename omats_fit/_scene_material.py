"""From a :class:`Material` to what the forward model renders.

Colours in a ``.mat`` file are sRGB-encoded; the renderer takes linear values.
Only the lobes a material uses are built: no clearcoat lobe when clearcoat is
0, no sheen lobe when sheen is 0, unless the caller asks for them (a fit that
frees them).
"""

from __future__ import annotations

import numpy as np

from forward.materials import glass_bsdf, illuminant_bsdf, illuminant_emitter
from forward.render import omats2_bsdf

from ._color import srgb_to_linear
from ._convert import omats2_from_omats1
from ._material import Material

#: OMATS2 Common parameters by lobe; the ``core`` lobe is always present.
LOBES: dict[str, tuple[str, ...]] = {
    "core": ("base_color", "metallic", "roughness"),
    "clearcoat": ("clearcoat", "clearcoat_roughness"),
    "sheen": ("sheen", "sheen_color", "sheen_roughness"),
}
COLOR_NAMES = ("base_color", "sheen_color", "emissive_color", "specular_color")


def material_type(m: Material) -> str:
    """The material type, or the spec's heuristic (2.3, footnote 9) when unset:
    luminance above 0 on an untextured material means Illuminant."""
    if m.material_type is not None:
        return m.material_type
    if (m.luminance or 0.0) > 0.0 and not m.maps():
        return "illuminant"
    return "common"


def linear_values(m: Material, names) -> dict:
    """The named parameters of ``m`` for the renderer: spec defaults filled
    in (metallic and roughness derived from OMATS1 when unset), colours linear."""
    m = omats2_from_omats1(m)
    values = {}
    for name in names:
        value = m.value(name)
        values[name] = tuple(float(v) for v in srgb_to_linear(np.array(value))) if name in COLOR_NAMES else float(value)
    return values


def used_lobes(m: Material, extra=()) -> list[str]:
    """The Common lobes ``m`` needs, plus those in ``extra``."""
    lobes = ["core"]
    if (m.clearcoat or 0.0) > 0.0 or "clearcoat" in extra:
        lobes.append("clearcoat")
    if (m.sheen or 0.0) > 0.0 or "sheen" in extra:
        lobes.append("sheen")
    return lobes


def scene_material(m: Material, extra_lobes=()) -> dict:
    """``{"bsdf": ...}`` or ``{"emitter": ...}`` for the sample's shapes."""
    kind = material_type(m)
    if kind == "illuminant":
        return {
            "emitter": illuminant_emitter(
                srgb_to_linear(np.array(m.value("emissive_color"))).tolist(), m.value("luminance")
            ),
            "bsdf": illuminant_bsdf(),
        }
    if kind == "glass":
        v = linear_values(m, ("base_color", "roughness"))
        return {
            "bsdf": glass_bsdf(
                v["base_color"], m.value("refractive_index"), v["roughness"], m.value("transparency")
            )
        }
    names = [n for lobe in used_lobes(m, extra_lobes) for n in LOBES[lobe]]
    return {"bsdf": omats2_bsdf(linear_values(m, names))}
