"""Scenes from a rig: geometry, cameras and light units against closed forms."""

from __future__ import annotations

import math

import mitsuba as mi
import numpy as np
import pytest

from omats_fit.forward.rig import Camera, Light, Sample
from omats_fit.forward.scene import coverage, scene_dict

WHITE = {"bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}}


def render(sample, camera, lights, material=WHITE, spp=64):
    scene = mi.load_dict(scene_dict(sample, camera, lights, material, spp=spp))
    return np.asarray(mi.render(scene, spp=spp, seed=0))


def test_orthographic_half_width_spans_the_image(variant):
    camera = Camera(type="orthographic", position=(0, -4, 0), half_width=1.0, width=64, height=32)
    c = coverage(Sample(radius=0.5), camera)
    # Diameter 1 of a 2 m wide view: half the width, and all of the 1 m height.
    assert (c[16] > 0.5).sum() == 32 and (c[:, 32] > 0.5).sum() == 32


@pytest.mark.parametrize("fov_axis", ["x", "y"])
def test_perspective_silhouette_matches_the_field_of_view(variant, fov_axis):
    d, r, fov, w, h = 4.0, 0.5, 30.0, 96, 64
    camera = Camera(position=(0, -d, 0), fov=fov, fov_axis=fov_axis, width=w, height=h)
    c = coverage(Sample(radius=r), camera, spp=64)
    half_px = (w if fov_axis == "x" else h) / 2
    radius_px = math.tan(math.asin(r / d)) / math.tan(math.radians(fov) / 2) * half_px
    assert c.sum() == pytest.approx(math.pi * radius_px**2, rel=0.01)


def test_point_light_irradiance(variant):
    # A white Lambertian plane facing a point light at distance d: L = I / d^2 / pi.
    camera = Camera(type="orthographic", position=(0, 0, 5), target=(0, 0, 0), up=(0, 1, 0), half_width=0.05, width=4, height=4)
    image = render(Sample(shape="plane", size=1.0), camera, [Light("point", position=(0, 0, 2), intensity=(8, 8, 8))])
    assert image.mean() == pytest.approx(8 / 4 / math.pi, rel=2e-3)


def test_directional_light_irradiance(variant):
    camera = Camera(type="orthographic", position=(0, 0, 5), target=(0, 0, 0), up=(0, 1, 0), half_width=0.2, width=4, height=4)
    tilted = (0.0, math.sin(math.radians(60)), -math.cos(math.radians(60)))
    image = render(Sample(shape="plane", size=1.0), camera, [Light("directional", direction=tilted, irradiance=(3, 3, 3))])
    assert image.mean() == pytest.approx(3 * math.cos(math.radians(60)) / math.pi, rel=1e-3)


def test_constant_environment_white_furnace(variant):
    camera = Camera(position=(0, -4, 0), width=32, height=32)
    image = render(Sample(), camera, [Light("constant", radiance=(0.5, 0.5, 0.5))], spp=128)
    inside = coverage(Sample(), camera) > 0.999
    assert image[inside].mean() == pytest.approx(0.5, rel=5e-3)


def test_area_light_is_a_square_of_the_given_size(variant):
    # Seen head-on from far away, a square emitter of side s covers s^2 / (2 h)^2 of an orthographic view.
    camera = Camera(type="orthographic", position=(0, -5, 0), half_width=1.0, width=64, height=64)
    light = Light("area", position=(0, 0, 0), target=(0, -1, 0), size=1.0, radiance=(2, 2, 2))
    scene = mi.load_dict({**scene_dict(Sample(radius=0.01, center=(0, 3, 0)), camera, [light], WHITE, spp=16)})
    image = np.asarray(mi.render(scene, spp=16, seed=0))
    assert (image[..., 0] > 1.0).sum() == pytest.approx(32 * 32, rel=0.02)
    assert image.max() == pytest.approx(2.0)


@pytest.mark.parametrize("shape", ["cube", "cylinder", "plane"])
def test_other_shapes_have_the_stated_size(variant, shape):
    camera = Camera(type="orthographic", position=(0, -4, 0), half_width=1.0, width=64, height=64)
    sample = Sample(shape=shape, size=1.0, radius=0.5, height=1.0, normal=(0, -1, 0))
    c = coverage(sample, camera)
    # Each shows a 1 m x 1 m square outline from the front: a quarter of the view.
    assert c.sum() == pytest.approx(64 * 64 / 4, rel=0.02)


def test_cylinder_caps_close_it(variant):
    camera = Camera(type="orthographic", position=(0, 0, 4), up=(0, 1, 0), half_width=1.0, width=64, height=64)
    c = coverage(Sample(shape="cylinder", radius=0.5, height=1.0), camera)
    assert c.sum() == pytest.approx(math.pi * 16**2, rel=0.02)  # the top cap: a disk of radius 16 px


def test_mesh_sample(variant, tmp_path):
    # A unit square facing -y as an OBJ, scaled by 0.5 and moved: 0.5 m wide at the centre.
    (tmp_path / "quad.obj").write_text("v -1 0 -1\nv 1 0 -1\nv 1 0 1\nv -1 0 1\nf 1 2 3\nf 1 3 4\n")
    camera = Camera(type="orthographic", position=(0, -4, 0), half_width=1.0, width=64, height=64)
    c = coverage(Sample(shape="mesh", file=tmp_path / "quad.obj", scale=0.25, center=(0.5, 0, 0)), camera)
    assert c.sum() == pytest.approx(16 * 16, rel=0.02)  # 0.5 m at 32 px/m: 16 px a side
    columns = np.nonzero(c.sum(axis=0))[0]
    assert abs(columns.mean() + 0.5 - 32) == pytest.approx(16, abs=0.5)  # 0.5 m off centre
