"""Tests of the Glass and Illuminant scene fragments (forward/materials.py)."""

import itertools

import numpy as np
import pytest

from omats_fit.forward.materials import MIN_REFRACTIVE_INDEX, glass_bsdf, illuminant_bsdf, illuminant_emitter


def _types(fragment):
    """Every plugin type named anywhere in a scene-dict fragment."""
    if not isinstance(fragment, dict):
        return set()
    found = {fragment["type"]} if "type" in fragment else set()
    for value in fragment.values():
        found |= _types(value)
    return found


_POINT_LIGHT = {"type": "point", "position": [2.0, -3.0, 2.0], "intensity": 10.0}


def _scene(shape, *, lights=(), res=16, spp=4, integrator=None):
    import mitsuba as mi

    scene = {
        "type": "scene",
        "integrator": integrator or {"type": "path", "max_depth": 8},
        "sensor": {
            "type": "perspective",
            "fov": 30.0,
            "to_world": mi.ScalarTransform4f().look_at([0, -4, 0], [0, 0, 0], [0, 0, 1]),
            "film": {
                "type": "hdrfilm",
                "width": res,
                "height": res,
                "rfilter": {"type": "box"},
            },
            "sampler": {"type": "independent", "sample_count": spp},
        },
        "sample": shape,
    }
    scene |= {f"light_{i}": light for i, light in enumerate(lights)}
    return mi.load_dict(scene)


# ---- Illuminant ----


def test_white_683_cd_per_m2_is_unit_radiance():
    emitter = illuminant_emitter([1.0, 1.0, 1.0], 683.0)
    assert emitter["type"] == "area"
    assert emitter["radiance"]["value"] == pytest.approx([1.0, 1.0, 1.0], rel=1e-12)


def test_radiance_keeps_the_colour_and_the_luminance():
    color = np.array([1.0, 0.5, 0.2])
    radiance = np.array(illuminant_emitter(color, 1000.0)["radiance"]["value"])
    y = radiance @ [0.2126, 0.7152, 0.0722]
    assert 683.0 * y == pytest.approx(1000.0, rel=1e-12)
    np.testing.assert_allclose(radiance / radiance[0], color, rtol=1e-12)


def test_black_emissive_colour_counts_as_white_and_zero_luminance_as_dark():
    black = illuminant_emitter([0.0, 0.0, 0.0], 1366.0)
    assert black["radiance"]["value"] == pytest.approx([2.0] * 3)
    dark = illuminant_emitter([0.3, 0.2, 0.1], 0.0)
    assert dark["radiance"]["value"] == [0.0] * 3


@pytest.mark.parametrize(
    "color, luminance",
    [
        ([1, 1, 1], -1.0),
        ([1, 1, 1], float("nan")),
        ([1, 1, 1], float("inf")),
        ([1, -0.1, 1], 10.0),
        ([1, 1], 10.0),
    ],
)
def test_invalid_illuminant_values_raise(color, luminance):
    with pytest.raises(ValueError, match="illuminant_emitter"):
        illuminant_emitter(color, luminance)


def test_rendered_illuminant_shows_its_radiance(variant):
    import mitsuba as mi

    emitter = illuminant_emitter([1.0, 0.5, 0.25], 500.0)
    expected = np.array(emitter["radiance"]["value"])
    shape = {"type": "sphere", "bsdf": illuminant_bsdf(), "emitter": emitter}
    image = np.array(mi.render(_scene(shape, res=32, integrator={"type": "direct"})))
    centre = image[12:20, 12:20].reshape(-1, 3)
    np.testing.assert_allclose(centre, np.broadcast_to(expected, centre.shape), rtol=1e-5)
    assert np.all(image[0, 0] == 0.0)  # no other light, nothing else lit


def test_illuminant_bsdf_reflects_nothing(variant):
    import mitsuba as mi

    shape = {"type": "sphere", "bsdf": illuminant_bsdf()}
    lights = [_POINT_LIGHT, {"type": "constant"}]
    image = np.array(mi.render(_scene(shape, lights=lights, integrator={"type": "direct"})))
    assert np.all(image[6:10, 6:10] == 0.0)


# ---- Glass ----


@pytest.mark.parametrize(
    "transparency, kind", [(0.0, "plastic"), (0.5, "blendbsdf"), (1.0, "dielectric")]
)
@pytest.mark.parametrize("roughness", [0.0, 0.5])
def test_glass_dict_structure(transparency, kind, roughness):
    bsdf = glass_bsdf([0.9, 0.8, 0.7], 1.5, roughness, transparency)
    prefix = "rough" if roughness > 0 and kind != "blendbsdf" else ""
    assert bsdf["type"] == prefix + kind
    types = _types(bsdf)
    assert any("dielectric" in t for t in types) == (transparency > 0.0)
    assert any("plastic" in t for t in types) == (transparency < 1.0)
    if kind == "blendbsdf":
        assert bsdf["weight"] == 0.5
        assert "plastic" in bsdf["bsdf_0"]["type"]
        assert "dielectric" in bsdf["bsdf_1"]["type"]


def test_glass_parameters_reach_the_plugins():
    smooth = glass_bsdf([1.0, 0.2, 0.1], 1.7, 0.0, 1.0)
    assert smooth["int_ior"] == 1.7 and smooth["ext_ior"] == 1.0 and "alpha" not in smooth
    assert smooth["specular_transmittance"]["value"] == [1.0, 0.2, 0.1]
    rough = glass_bsdf([1.0, 0.2, 0.1], 1.7, 0.5, 0.4)
    for part in (rough["bsdf_0"], rough["bsdf_1"]):
        assert part["alpha"] == pytest.approx(0.25) and part["distribution"] == "ggx"
        assert part["int_ior"] == 1.7
    assert rough["bsdf_0"]["diffuse_reflectance"]["value"] == [1.0, 0.2, 0.1]
    assert glass_bsdf([1.0] * 3, 1.5, 0.01, 1.0)["alpha"] == pytest.approx(1e-3)


def test_vacuum_index_is_raised_to_the_minimum(variant):
    import mitsuba as mi

    bsdf = glass_bsdf([1.0] * 3, 1.0, 0.5, 1.0)
    assert bsdf["int_ior"] == MIN_REFRACTIVE_INDEX
    mi.load_dict(bsdf)  # roughdielectric refuses equal indices


@pytest.mark.parametrize(
    "args",
    [
        ([1.0] * 3, 0.9, 0.5, 1.0),
        ([1.0] * 3, float("nan"), 0.5, 1.0),
        ([1.0] * 3, 1.5, 1.5, 1.0),
        ([1.0] * 3, 1.5, 0.5, -0.1),
        ([1.0, 2.0, 1.0], 1.5, 0.5, 1.0),
    ],
)
def test_invalid_glass_values_raise(args):
    with pytest.raises(ValueError, match="glass_bsdf"):
        glass_bsdf(*args)


def test_glass_renders_without_nan(variant):
    import mitsuba as mi

    lights = [{"type": "constant", "radiance": 0.5}, _POINT_LIGHT]
    for roughness, transparency in itertools.product([0.0, 0.5, 1.0], [0.0, 0.5, 1.0]):
        bsdf = glass_bsdf([0.9, 0.6, 0.3], 1.5, roughness, transparency)
        scene = _scene({"type": "sphere", "bsdf": bsdf}, lights=lights, res=12)
        image = np.array(mi.render(scene))
        assert np.all(np.isfinite(image)) and image.min() >= 0.0, (roughness, transparency)
        assert image[5:7, 5:7].max() > 0.05, (roughness, transparency)


@pytest.mark.parametrize("roughness", [0.0, 0.3])
def test_red_glass_tints_the_white_wall_behind_it(variant, roughness):
    import mitsuba as mi

    # The only light is a white wall behind the sphere, facing the camera: what
    # the sphere shows, it shows by transmission.
    wall = {
        "type": "rectangle",
        "to_world": mi.ScalarTransform4f()
        .translate([0, 3, 0])
        .rotate([1, 0, 0], 90)
        .scale(10),
        "emitter": {"type": "area", "radiance": 1.0},
    }

    def centre(transparency):
        bsdf = glass_bsdf([1.0, 0.1, 0.1], 1.5, roughness, transparency)
        scene = _scene({"type": "sphere", "bsdf": bsdf}, lights=[wall], spp=16)
        image = np.array(mi.render(scene))
        np.testing.assert_allclose(image[0, 0], 1.0, rtol=1e-6)  # the wall itself is white
        return image[6:10, 6:10].reshape(-1, 3).mean(axis=0)

    r, g, b = centre(1.0)
    assert r > 0.5
    # The tint applies at each crossing: twice through a sphere.
    assert g == pytest.approx(0.1**2 * r, rel=0.05) and b == pytest.approx(g, rel=1e-6)
    assert centre(0.0).max() < 0.05 * r  # opaque: the wall does not show through
