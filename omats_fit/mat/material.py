"""The typed OMATS material model (spec sections 2 and 3).

A :class:`Material` holds every parameter of spec section 2.4 for both models,
OMATS1 and OMATS2. ``None`` means "not specified": the application then uses the
spec's predefined value (:meth:`Material.value`), or, for the OMATS2 parameters
that have none (``metallic``, ``roughness``), a value derived from OMATS1 (see
:mod:`omats_fit.mat.omats1`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

RGB = tuple[float, float, float]
MaterialType = Literal["common", "glass", "illuminant"]
MATERIAL_TYPES: tuple[str, ...] = ("common", "glass", "illuminant")


@dataclass(frozen=True)
class Parameter:
    """One scalar or colour parameter of spec section 2.4.

    Attributes
    ----------
    name : str
        The snake_case OMATS2 name used in reports and in :class:`Material`.
    spec_name : str
        The identifier in the spec (``Base_Color``).
    key : str
        The key in a material definition file (spec section 4).
    kind : {"rgb", "f1", "float", "sound", "type"}
        The argument type: three F1 values, one F1, one F, a sound-absorption
        list, or the material type symbol.
    default : object
        The spec's predefined value, or None where the spec has none.
    models : frozenset of int
        The models (1 = OMATS1, 2 = OMATS2) that use the parameter.
    types : frozenset of str
        The material types that use the parameter.
    minimum : float
        The smallest allowed value (for ``float`` kinds; F1 is always [0, 1]).
    """

    name: str
    spec_name: str
    key: str
    kind: str
    default: object
    models: frozenset[int]
    types: frozenset[str]
    minimum: float = 0.0


def _p(name, spec_name, key, kind, default, models, types, minimum=0.0):
    return Parameter(
        name, spec_name, key, kind, default, frozenset(models), frozenset(types), minimum
    )


_ALL = ("common", "glass", "illuminant")

#: Every non-texture parameter of spec section 2.4, in the order of the key table
#: of section 4 (alphabetical by spec name), which is also the writer's order.
PARAMETERS: tuple[Parameter, ...] = (
    _p("material_type", "Material_Type", "type", "type", None, (1, 2), _ALL),
    _p("base_color", "Base_Color", "dif", "rgb", (1.0, 1.0, 1.0), (1, 2), ("common", "glass")),
    _p("clearcoat", "Clearcoat", "clearcoat", "f1", 0.0, (2,), ("common",)),
    _p("clearcoat_roughness", "Clearcoat_Roughness", "clearcoat_roughness", "f1", 0.0, (2,), ("common",)),
    _p("emissive_color", "Emissive_Color", "emission", "rgb", (0.0, 0.0, 0.0), (1, 2), ("illuminant",)),
    _p("luminance", "Luminance", "luminance", "float", 0.0, (1, 2), ("illuminant",)),
    _p("metallic", "Metallness", "metallic", "f1", None, (2,), ("common",)),
    # The refractive index of a real medium is at least that of vacuum, 1.0.
    _p("refractive_index", "Refractive_Index", "refraction", "float", 1.0, (1, 2), ("glass",), 1.0),
    _p("roughness", "Roughness", "roughness", "f1", None, (2,), ("common", "glass")),
    _p("sheen", "Sheen", "sheen", "f1", 0.0, (2,), ("common",)),
    _p("sheen_color", "Sheen_Color", "sheen_color", "rgb", (1.0, 1.0, 1.0), (2,), ("common",)),
    _p("sheen_roughness", "Sheen_Roughness", "sheen_roughness", "f1", 0.5, (2,), ("common",)),
    _p("shininess", "Shininess", "shi", "float", 30.0, (1,), ("common",)),
    _p("sound_absorption", "Sound_Absorption", "sndabsorb", "sound", None, (1, 2), _ALL),
    _p("specular_color", "Specular_Color", "spe", "rgb", (0.0, 0.0, 0.0), (1,), ("common",)),
    _p("specular_factor", "Specular_Factor", "reflection", "float", 1.0, (1,), ("common",)),
    _p("transparency", "Transparency", "tra", "f1", 0.0, (1, 2), _ALL),
)
PARAMETERS_BY_NAME: dict[str, Parameter] = {p.name: p for p in PARAMETERS}


@dataclass(frozen=True)
class MapRole:
    """One texture-map parameter: its name, spec name, and key words."""

    name: str
    spec_name: str
    key: tuple[str, ...]
    transform_group: Literal["maps", "normal", "clearcoat"]


#: The texture maps of spec section 2.4 with their keys (section 4) and the
#: transformation group whose ``rotate``/``offset``/``scale`` apply to them.
MAP_ROLES: tuple[MapRole, ...] = (
    MapRole("base_color_map", "Base_Color_Map", ("tex", "image"), "maps"),
    MapRole("clearcoat_normal_map", "Clearcoat_Normal_Map", ("clearcoat_bumps",), "clearcoat"),
    MapRole("emissive_color_map", "Emissive_Color_Map", ("emission", "image"), "maps"),
    MapRole("metallic_map", "Metallness_Map", ("metallic", "image"), "maps"),
    MapRole("normal_map", "Normal_Map", ("bumps",), "normal"),
    MapRole("opacity_map", "Opacity_Map", ("opacity", "image"), "maps"),
    MapRole("roughness_map", "Roughness_Map", ("roughness", "image"), "maps"),
)
MAP_ROLES_BY_NAME: dict[str, MapRole] = {r.name: r for r in MAP_ROLES}

FILE_TYPES: tuple[str, ...] = ("png", "jpg")

#: The 8 base variants of block mapping (spec section 3.2, figure 2).
AUTO_VARIANTS: tuple[str, ...] = ("xyx", "xzx", "xzz", "yyz", "xyz", "yyx", "yzx", "yzz")


@dataclass(frozen=True)
class TextureMap:
    """A referenced image: ``FT [FT] FN [FN]``: one or two file types, then one
    or two OFML file names (without extension; the type gives it)."""

    file_types: tuple[str, ...]
    file_names: tuple[str, ...]


@dataclass(frozen=True)
class Mapping:
    """The texture mapping method (spec section 3).

    ``method`` is ``prjx``, ``prjy``, ``prjz`` (plane projections onto the YZ, XZ
    and XY planes), ``prj`` (projection along ``vector``), ``auto`` (block
    mapping, ``variant`` one of :data:`AUTO_VARIANTS`) or ``import`` (the
    geometry's own UV coordinates).
    """

    method: Literal["prjx", "prjy", "prjz", "prj", "auto", "import"]
    vector: tuple[float, float, float] | None = None
    variant: str | None = None


@dataclass(frozen=True)
class Transform:
    """UV transformations, applied in this order: rotation by ``rotate``
    degrees, translation by ``offset`` (u, v), scaling by ``scale`` (u, v).
    ``None`` means the key is absent."""

    rotate: float | None = None
    offset: tuple[float, float] | None = None
    scale: tuple[float, float] | None = None


SoundAbsorption = tuple[tuple[int, float], ...]


@dataclass(frozen=True)
class Material:
    """An OMATS material: every parameter of both models, the texture maps,
    the mapping method and the UV transformations.

    Values are ``None`` when not specified. ``verbatim`` keeps lines the parser
    did not understand (unknown keys, comments), so they survive a round trip.
    """

    material_type: MaterialType | None = None
    base_color: RGB | None = None
    clearcoat: float | None = None
    clearcoat_roughness: float | None = None
    emissive_color: RGB | None = None
    luminance: float | None = None
    metallic: float | None = None
    refractive_index: float | None = None
    roughness: float | None = None
    sheen: float | None = None
    sheen_color: RGB | None = None
    sheen_roughness: float | None = None
    shininess: float | None = None
    sound_absorption: SoundAbsorption | None = None
    specular_color: RGB | None = None
    specular_factor: float | None = None
    transparency: float | None = None

    base_color_map: TextureMap | None = None
    clearcoat_normal_map: TextureMap | None = None
    emissive_color_map: TextureMap | None = None
    metallic_map: TextureMap | None = None
    normal_map: TextureMap | None = None
    opacity_map: TextureMap | None = None
    roughness_map: TextureMap | None = None

    mapping: Mapping | None = None
    transform: Transform = field(default_factory=Transform)
    normal_transform: Transform = field(default_factory=Transform)
    clearcoat_transform: Transform = field(default_factory=Transform)

    verbatim: tuple[str, ...] = ()

    def value(self, name: str):
        """The parameter's value, or the spec's predefined one when unset."""
        value = getattr(self, name)
        return PARAMETERS_BY_NAME[name].default if value is None else value

    def effective_transform(self, group: Literal["maps", "normal", "clearcoat"]) -> Transform:
        """The transformation that applies to a map of ``group``.

        Spec section 4, footnote a: an ``n*`` (normal map) or ``clearcoat_*``
        component that is not given falls back to the plain one.
        """
        if group == "maps":
            return self.transform
        own = self.normal_transform if group == "normal" else self.clearcoat_transform
        base = self.transform
        return Transform(
            rotate=base.rotate if own.rotate is None else own.rotate,
            offset=base.offset if own.offset is None else own.offset,
            scale=base.scale if own.scale is None else own.scale,
        )

    def maps(self) -> dict[str, TextureMap]:
        """The texture maps that are set, by role name."""
        return {r.name: getattr(self, r.name) for r in MAP_ROLES if getattr(self, r.name)}

    def replace(self, **changes) -> Material:
        """A copy with the given fields changed."""
        return dataclasses.replace(self, **changes)
