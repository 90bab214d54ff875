"""An OMATS material as glTF's metallic-roughness model sees it.

One translation, shared by the glTF and the MaterialX writers (``gltf_pbr`` is
glTF's model node for node), so that the two files always agree. Colours here
are linear (glTF factors are linear; ``.mat`` colours are sRGB-encoded);
roughnesses stay perceptual, since glTF squares them too (``alpha = r^2``),
as OMATS2 and the renderer do. ``docs/export.md`` lists every key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._color import luminance, srgb_to_linear
from .._material import MAP_ROLES_BY_NAME, Mapping, Material, Transform
from .._scene_material import linear_values, material_type

RGB = tuple[float, float, float]

#: The mapping the renderer uses when a material names none
#: (``omats_fit._scene_material.texture_properties``): block mapping ``auto xyx``.
DEFAULT_MAPPING = Mapping("auto", variant="xyx")
#: glTF's default (and OMATS2's Common) dielectric: ior 1.5, F0 = 0.04.
GLTF_DEFAULT_IOR = 1.5


@dataclass(frozen=True)
class TextureUse:
    """One image a glTF texture slot takes: the role it fills (an OMATS map
    role, or ``metallic_roughness`` / ``base_color_alpha`` for the images
    :mod:`._images` composes), its source images, and its UV transformation."""

    role: str
    sources: dict[str, Path]
    transform: Transform
    group: str


@dataclass(frozen=True)
class PbrMaterial:
    """The glTF metallic-roughness values of one OMATS material.

    Attributes
    ----------
    kind : {"common", "glass", "illuminant"}
        The OMATS material type (the spec's heuristic when unset).
    base_color : RGB
        Linear ``baseColorFactor`` (white where a base colour map replaces it).
    alpha : float
        ``baseColorFactor``'s alpha: ``1 - Transparency`` (Common and
        Illuminant; 1 where an opacity map replaces it; 1 for Glass, whose
        transparency is transmission).
    alpha_blend : bool
        Whether the surface is partly transparent (glTF ``alphaMode`` BLEND).
    metallic, roughness : float
        ``metallicFactor``, ``roughnessFactor`` (1 where a map replaces them).
    clearcoat, clearcoat_roughness : float
        ``KHR_materials_clearcoat`` factors.
    sheen_color : RGB
        ``KHR_materials_sheen`` ``sheenColorFactor``: OMATS ``sheen`` times the
        linear ``sheen_color`` (glTF has no separate strength; the layering is
        the same, since ``max3(sheen c) = sheen max3(c)``).
    sheen_roughness : float
        ``sheenRoughnessFactor``.
    ior : float or None
        ``KHR_materials_ior`` (Glass only; Common dielectrics are glTF's 1.5).
    transmission : float
        ``KHR_materials_transmission`` (Glass: its ``Transparency``).
    emissive : RGB
        Linear ``emissiveFactor``, its largest component 1 (or 0).
    emissive_strength : float
        ``KHR_materials_emissive_strength``: luminance in cd/m^2 per unit of
        the factor's luminance, so that ``Y(emissive) * strength`` is the
        OMATS ``Luminance`` (see :func:`emission`).
    textures : dict
        Slot name (``base_color``, ``metallic_roughness``, ``normal``,
        ``clearcoat_normal``, ``emissive``) to :class:`TextureUse`.
    mapping : Mapping
        How the images are laid onto the surface.
    """

    kind: str
    base_color: RGB
    alpha: float
    alpha_blend: bool
    metallic: float
    roughness: float
    clearcoat: float = 0.0
    clearcoat_roughness: float = 0.0
    sheen_color: RGB = (0.0, 0.0, 0.0)
    sheen_roughness: float = 0.0
    ior: float | None = None
    transmission: float = 0.0
    emissive: RGB = (0.0, 0.0, 0.0)
    emissive_strength: float = 1.0
    textures: dict[str, TextureUse] = field(default_factory=dict)
    mapping: Mapping = DEFAULT_MAPPING

    @property
    def has_sheen(self) -> bool:
        return max(self.sheen_color) > 0.0


def _rgb(values) -> RGB:
    return tuple(float(v) for v in values)


def emission(emissive_color, luminance_cd_m2: float, *, textured: bool = False) -> tuple[RGB, float]:
    """``emissiveFactor`` and ``emissiveStrength`` for an Illuminant.

    glTF gives emission no unit; under ``KHR_lights_punctual``'s photometric
    lights (candela, lux) a white Lambertian under E lux shades to E / pi,
    its luminance in cd/m^2, so an emissive value is one in cd/m^2 too. The
    factor is the linear colour scaled to a largest component of 1 (glTF
    caps factors at 1); the strength carries the brightness:
    ``strength = Luminance / Y(factor)``. Black counts as white, as in the
    renderer (``forward.materials.illuminant_emitter``). With an
    emissive map the factor is white and the map's texels are the colour.
    """
    color = np.asarray(srgb_to_linear(np.array(emissive_color, dtype=float)), dtype=float)
    if textured or color.max() <= 0.0:
        color = np.ones(3)
    factor = color / color.max()
    return _rgb(factor), float(luminance_cd_m2) / luminance(factor)


def pbr_material(m: Material, images: dict[str, Path]) -> PbrMaterial:
    """The glTF values of ``m``; ``images`` gives the image file of each of
    its maps by role name (see :func:`omats_fit.export._images.find_images`).

    OMATS maps replace their parameter (as in the renderer); glTF multiplies
    a texture by its factor, so a factor is 1 where its map is given.
    """
    kind = material_type(m)
    mapping = m.mapping or DEFAULT_MAPPING
    textures = _texture_uses(m, images, kind)
    if kind == "illuminant":
        factor, strength = emission(m.value("emissive_color"), m.value("luminance"), textured="emissive" in textures)
        alpha = 1.0 - m.value("transparency")
        blend = alpha < 1.0 or "base_color" in textures  # the opacity map travels as base colour alpha
        return PbrMaterial(kind, (0.0, 0.0, 0.0), 1.0 if "base_color" in textures else alpha, blend,
                           metallic=0.0, roughness=1.0, emissive=factor, emissive_strength=strength,
                           textures=textures, mapping=mapping)
    v = linear_values(m, ("base_color", "metallic", "roughness", "sheen_color"))
    base_color = (1.0, 1.0, 1.0) if m.base_color_map is not None else _rgb(v["base_color"])
    metallic = 1.0 if m.metallic_map is not None else v["metallic"]
    roughness = 1.0 if m.roughness_map is not None else v["roughness"]
    if kind == "glass":
        from forward.materials import MIN_REFRACTIVE_INDEX  # the renderer's floor

        return PbrMaterial(kind, base_color, 1.0, False, metallic=0.0, roughness=roughness,
                           ior=max(m.value("refractive_index"), MIN_REFRACTIVE_INDEX),
                           transmission=m.value("transparency"), textures=textures, mapping=mapping)
    has_opacity = m.opacity_map is not None or _base_color_has_alpha(images)
    alpha = 1.0 if has_opacity else 1.0 - m.value("transparency")
    sheen = m.value("sheen")
    return PbrMaterial(
        kind, base_color, alpha, alpha < 1.0 or has_opacity, metallic, roughness,
        clearcoat=m.value("clearcoat"), clearcoat_roughness=m.value("clearcoat_roughness"),
        sheen_color=_rgb(sheen * np.asarray(v["sheen_color"])) if sheen > 0.0 else (0.0, 0.0, 0.0),
        sheen_roughness=m.value("sheen_roughness") if sheen > 0.0 else 0.0,
        textures=textures, mapping=mapping,
    )


def _base_color_has_alpha(images: dict[str, Path]) -> bool:
    from ._images import has_alpha

    return "base_color_map" in images and has_alpha(images["base_color_map"])


def _texture_uses(m: Material, images: dict[str, Path], kind: str) -> dict[str, TextureUse]:
    """The glTF texture slots ``m``'s maps fill, for its type (spec 2.1's
    table: no metallic map on Glass, only emission and opacity on an
    Illuminant, the clearcoat normal map only under a coat)."""

    def use(role: str, sources: dict[str, Path]) -> TextureUse:
        group = MAP_ROLES_BY_NAME[role].transform_group
        return TextureUse(role, sources, m.effective_transform(group), group)

    maps = {role: path for role, path in images.items() if getattr(m, role) is not None}
    slots: dict[str, TextureUse] = {}
    opacity = {"opacity_map": maps["opacity_map"]} if "opacity_map" in maps else {}
    if kind == "illuminant":
        if "emissive_color_map" in maps:
            slots["emissive"] = use("emissive_color_map", {"emissive_color_map": maps["emissive_color_map"]})
        if opacity:
            slots["base_color"] = use("opacity_map", opacity)
        return slots
    color = {"base_color_map": maps["base_color_map"]} if "base_color_map" in maps else {}
    if color or (opacity and kind == "common"):
        slots["base_color"] = use("base_color_map" if color else "opacity_map", {**color, **opacity})
    packed = {r: maps[r] for r in ("metallic_map", "roughness_map") if r in maps and not (kind == "glass" and r == "metallic_map")}
    if packed:
        slots["metallic_roughness"] = use(next(iter(packed)), packed)
    if "normal_map" in maps:
        slots["normal"] = use("normal_map", {"normal_map": maps["normal_map"]})
    if "clearcoat_normal_map" in maps and kind == "common" and m.value("clearcoat") > 0.0:
        slots["clearcoat_normal"] = use("clearcoat_normal_map", {"clearcoat_normal_map": maps["clearcoat_normal_map"]})
    return slots
