"""The keys of a material definition (spec section 4) as the parser and the
writer look them up: each parameter, texture map and UV transformation by its
key, and the material's field each one sets."""

from __future__ import annotations

from .material import MAP_ROLES, PARAMETERS

#: Each scalar or colour parameter by its key (``dif``, ``shi``, ...).
PARAMETER_BY_KEY = {p.key: p for p in PARAMETERS}
#: Each texture map by its key (``tex``, ``bump image``, ...).
MAP_BY_KEY = {" ".join(r.key): r for r in MAP_ROLES}
#: Keys whose second word "image" selects the map rather than the value.
IMAGE_PREFIXES = {r.key[0] for r in MAP_ROLES if len(r.key) == 2}
#: The key prefix of each group of UV transformations: ``rotate``, ``nrotate``, ``clearcoat_rotate``.
TRANSFORM_PREFIXES = {"": "maps", "n": "normal", "clearcoat_": "clearcoat"}
#: Each UV transformation key, as (group, component).
TRANSFORM_KEYS = {
    prefix + component: (group, component)
    for prefix, group in TRANSFORM_PREFIXES.items()
    for component in ("rotate", "offset", "scale")
}
#: The mapping methods' keys, which share one slot: the last one wins.
MAPPING_KEYS = ("prjx", "prjy", "prjz", "prj", "auto", "import")
#: The :class:`Material` field of each group's transformation.
GROUP_FIELD = {"maps": "transform", "normal": "normal_transform", "clearcoat": "clearcoat_transform"}
