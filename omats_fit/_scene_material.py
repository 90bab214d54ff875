"""From a :class:`Material` to what the forward model renders.

Colours in a ``.mat`` file are sRGB-encoded; the renderer takes linear values.
Only the lobes a material uses are built: no clearcoat lobe when clearcoat is
0, no sheen lobe when sheen is 0, unless the caller asks for them (a fit that
frees them).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from forward.materials import glass_bsdf, illuminant_bsdf, illuminant_emitter
from forward.render import omats2_bsdf

from ._color import srgb_to_linear
from ._diagnostics import Diagnostic, InputError
from ._convert import omats2_from_omats1
from ._material import MAP_ROLES_BY_NAME, Mapping, Material
from ._images import unsafe_name_problem
from ._matfile import find_texture, load_material, missing_texture_message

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


def scene_material(m: Material, extra_lobes=(), *, resolve_image=None, center=(0.0, 0.0, 0.0)) -> dict:
    """``{"bsdf": ...}`` or ``{"emitter": ...}`` for the sample's shapes.

    With ``resolve_image`` (see :func:`texture_properties`) a Common
    material's texture maps are rendered too, mapped in OFML's axes about the
    sample's ``center``; without it they are left out (the fit has no use for them).
    """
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
    lobes = used_lobes(m, extra_lobes)
    values = linear_values(m, [n for lobe in lobes for n in LOBES[lobe]])
    if (m.transparency or 0.0) > 0.0:
        values["transparency"] = m.transparency
    bsdf = omats2_bsdf(values)
    if resolve_image is not None and m.maps():
        from forward.textures import Z_UP_TO_OFML  # a Mitsuba plugin module: only once a variant is set

        to_object = Z_UP_TO_OFML @ _translation(-np.asarray(center, float))
        bsdf.update(texture_properties(m, resolve_image, lobes=lobes, to_object=to_object))
    return {"bsdf": bsdf}


def path_depth(m: Material) -> int:
    """Path depth a render of ``m`` needs: 2 (direct light) for an opaque
    convex sample; light that passes through glass or a transparent surface
    crosses several interfaces first."""
    see_through = material_type(m) == "glass" or (m.transparency or 0.0) > 0.0 or m.opacity_map is not None
    return 8 if see_through else 2


def _translation(offset) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = offset
    return t


def image_resolver(mat_file: Path, library=()):
    """``resolve_image(name, file_types)`` for maps named in ``mat_file``:
    the image of an OFML name beside it or under the ``library`` roots
    (:mod:`omats_fit._images`). An image that must be drawn and is not found
    is an error (``InputError``) at the line and column of its key."""
    mat_file = Path(mat_file)

    def resolve(name: str, file_types) -> Path:
        found = find_texture(mat_file.parent, name, file_types, library)
        if found is not None:
            return found
        problem = unsafe_name_problem(name)
        message = problem or missing_texture_message(name, file_types, library)
        # The loader reports it (as a warning, or an error for an unsafe name)
        # at the line and column of the key that names it.
        located = [d for d in load_material(mat_file, library=library).diagnostics if d.message == message]
        raise InputError([dataclasses.replace(d, severity="error") for d in located[:1]] or Diagnostic("error", message, str(mat_file)))

    return resolve


def texture_properties(
    material: Material,
    resolve_image,
    *,
    lobes=None,
    to_object=None,
    default_mapping: Mapping | None = None,
) -> dict:
    """The ``omats2`` properties for the texture maps of ``material``.

    Each map becomes an ``omats_map`` texture dict that replaces the plain
    property (``base_color``, ``metallic``, ``roughness``, ``opacity``) or adds
    one (``normal_map``, ``clearcoat_normal_map``), with the material's mapping
    method and the transformation of the map's group (``n*`` and
    ``clearcoat_*`` fall back to the plain keys, spec section 4).

    Parameters
    ----------
    material : Material
        The material; only its maps, mapping and transformations are read.
    resolve_image : callable
        ``resolve_image(ofml_name, file_types) -> Path``: the image file of a
        map's first file name, given its file types (``("png",)``).
    lobes : iterable of str, optional
        The lobes the BSDF is built with (:func:`used_lobes`, the default):
        the clearcoat normal map is returned only with the ``clearcoat`` lobe,
        since ``omats2`` refuses it without the coat.
    to_object : array_like of shape (4, 4), optional
        World to mapping coordinates, e.g. a translation by minus the
        sample's centre (see :mod:`forward.textures`). Default: identity.
    default_mapping : Mapping, optional
        The mapping when the material names none. The spec gives no default;
        ours is block mapping ``auto xyx``, which covers every side of any
        sample shape.

    Returns
    -------
    dict
        Property name to texture dict; empty for a material without maps.
        The alpha channel of an RGBA ``Base_Color_Map`` becomes ``opacity``
        unless an ``Opacity_Map`` is given (spec 2.4).
    """
    # forward.textures defines a Mitsuba class: import it once a variant is set.
    from forward.textures import has_alpha, omats_map

    # omats2 property and image kind (forward.textures.KINDS) of each map.
    # Emissive_Color_Map belongs to the Illuminant emitter, not to omats2.
    map_properties = (
        ("base_color_map", "base_color", "color"),
        ("metallic_map", "metallic", "gray"),
        ("roughness_map", "roughness", "gray"),
        ("normal_map", "normal_map", "normal"),
        ("clearcoat_normal_map", "clearcoat_normal_map", "normal"),
        ("opacity_map", "opacity", "gray"),
    )
    mapping = material.mapping or default_mapping or Mapping("auto", variant="xyx")
    lobes = set(used_lobes(material) if lobes is None else lobes)

    def image(role):
        texture_map = getattr(material, role)
        return resolve_image(texture_map.file_names[0], tuple(texture_map.file_types))

    def texture(path, role, kind):
        t = material.effective_transform(MAP_ROLES_BY_NAME[role].transform_group)
        return omats_map(
            path,
            kind=kind,
            mapping=mapping.method,
            normal=mapping.vector if mapping.method == "prj" else None,
            variant=mapping.variant if mapping.method == "auto" else None,
            rotate=t.rotate,
            offset=t.offset,
            scale=t.scale,
            to_object=to_object,
        )

    props = {}
    for role, name, kind in map_properties:
        if getattr(material, role) is None or (role == "clearcoat_normal_map" and "clearcoat" not in lobes):
            continue
        props[name] = texture(image(role), role, kind)
    if material.base_color_map is not None and material.opacity_map is None:
        path = image("base_color_map")
        if has_alpha(path):
            props["opacity"] = texture(path, "base_color_map", "alpha")
    return props
