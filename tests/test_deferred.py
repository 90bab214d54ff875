"""Deferred shading (forward/deferred.py) against the path tracer, finite
differences and itself (determinism)."""

import numpy as np
import pytest

VALUES = {
    "base_color": (0.7, 0.35, 0.15),
    "metallic": 0.3,
    "roughness": 0.4,
    "clearcoat": 0.5,
    "clearcoat_roughness": 0.2,
    "sheen": 0.4,
    "sheen_color": (0.9, 0.8, 0.7),
    "sheen_roughness": 0.5,
}
POINT = dict(type="point", position=(3.0, -3.0, 3.0), intensity=(20.0,) * 3)
LIGHTS = {
    "point": [POINT, dict(type="point", position=(-3.0, -2.0, 1.0), intensity=(8.0,) * 3)],
    "spot": [dict(type="spot", position=(2.0, -3.0, 2.0), target=(0.0, 0.0, 0.0), intensity=(20.0,) * 3, cutoff_angle=25.0, beam_width=15.0)],
    "directional": [dict(type="directional", direction=(-1.0, 1.0, -1.0), irradiance=(3.0,) * 3)],
    "area": [dict(type="area", position=(2.0, -3.0, 3.0), target=(0.0, 0.0, 0.0), size=1.5, radiance=(8.0,) * 3)],
    "constant": [dict(type="constant", radiance=(0.5,) * 3)],
}
#: Area and environment lights are a fixed quadrature: per-hit noise that
#: averages out in sums, less so in small blocks (measured p50 0.3 %, p99 2 %
#: per 4 x 4 block at 128 samples per hit).
EXACT = ("point", "spot", "directional")


def _lights(kind):
    from omats_fit.forward.rig import Light

    return tuple(Light(**light) for light in LIGHTS[kind])


def _sample(shape):
    from omats_fit.forward.rig import Sample

    return {
        "sphere": Sample("sphere", radius=1.0),
        "cube": Sample("cube", size=1.4),
        "cylinder": Sample("cylinder", radius=0.8, height=1.4),
        "plane": Sample("plane", size=2.0, normal=(0.0, -1.0, 0.3)),
    }[shape]


def _camera(kind="perspective", size=32):
    from omats_fit.forward.rig import Camera

    return Camera(type=kind, position=(0.0, -4.0, 1.2), fov=34.0, half_width=1.3, width=size, height=size)


def _pair(sample, view, bsdf, spp=1024, **kw):
    """Deferred and path-traced images of one view."""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import ViewRenderer

    deferred = DeferredRenderer(sample, [view], bsdf, **{"subpixels": 4, **kw})
    path = ViewRenderer(sample, [view], bsdf)
    reference = np.mean([path.render(spp=spp, seed=s)[0] for s in range(4)], axis=0)
    return deferred, deferred.render()[0], reference


def _blocks(image, n=4):
    h, w = image.shape[:2]
    return image[: h // n * n, : w // n * n].reshape(h // n, n, w // n, n, -1).mean(axis=(1, 3))


def _compare(deferred, image, reference, block_tol, sum_tol=3e-3):
    """Channel sums over the pixels the fit uses (inside the silhouette, eroded
    by a pixel, as the fit's weights), and the 95th percentile of the error of
    4 x 4 blocks: what remains is subpixel aliasing of sharp highlights and
    face edges (it falls as 1/k: measured 0.35 %, 0.17 %, 0.07 % in sums at
    k = 2, 4, 8) and the reference's own noise."""
    from skimage.morphology import disk, erosion

    whole = erosion(deferred.lanes[0].coverage > 0.999, disk(1)).astype(bool)
    sums = image[whole].sum(axis=0) / reference[whole].sum(axis=0) - 1
    assert np.all(np.abs(sums) < sum_tol), sums
    inside = _blocks(whole[..., None].astype(float))[..., 0] > 0.999
    a, b = _blocks(image), _blocks(reference)
    lit = inside[..., None] & (b > 0.02 * b.max())
    assert lit.sum() > 10
    error = np.percentile(np.abs(a - b)[lit] / b[lit], 95)
    assert error < block_tol, error


@pytest.mark.parametrize("lights", ["point", "spot", "directional", "area", "constant"])
def test_matches_path_tracer_under_each_light(variant, lights):
    from omats_fit.forward.render import View, omats2_bsdf

    view = View(_camera(), _lights(lights))
    deferred, image, reference = _pair(_sample("sphere"), view, omats2_bsdf(VALUES), n_light_samples=16 * 256)
    _compare(deferred, image, reference, block_tol=1e-2 if lights in EXACT else 3e-2)


@pytest.mark.parametrize("shape", ["cube", "cylinder", "plane"])
@pytest.mark.parametrize("camera", ["perspective", "orthographic"])
def test_matches_path_tracer_on_each_shape(variant, shape, camera):
    from omats_fit.forward.render import View, omats2_bsdf

    view = View(_camera(camera), _lights("point"))
    # The cube's top face is seen at a grazing angle, a strip a few pixels
    # tall whose edge pixels alias most.
    _compare(*_pair(_sample(shape), view, omats2_bsdf(VALUES)), block_tol=1.5e-2 if shape == "cube" else 1e-2)


def test_matches_path_tracer_on_a_mesh_with_shadows(variant, tmp_path):
    """An OBJ box under a light from the side: faces that face away are black."""
    from omats_fit.forward.render import View, omats2_bsdf
    from omats_fit.forward.rig import Sample

    corners = [(x, y, z) for x in (-0.7, 0.7) for y in (-0.7, 0.7) for z in (-0.7, 0.7)]
    faces = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    obj = tmp_path / "box.obj"
    obj.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in corners) + "".join(f"f {a} {b} {c}\nf {a} {c} {d}\n" for a, b, c, d in faces))
    view = View(_camera(), _lights("point"))
    _compare(*_pair(Sample("mesh", file=obj), view, omats2_bsdf(VALUES)), block_tol=1e-2)


def test_highlights_smaller_than_a_pixel_are_supersampled(variant):
    """A coat of roughness 0.1 at 32 px: its highlights are a fraction of a
    pixel. Shaded at 2 x 2 positions they alias (measured 3 % to 5 % off in
    the highlight pixels' sums); the highlight pixels' 16 x 16 positions
    bring them within the reference's noise."""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, ViewRenderer, omats2_bsdf

    values = {**VALUES, "metallic": 0.0, "roughness": 0.6, "clearcoat": 1.0, "clearcoat_roughness": 0.1, "sheen": 0.0}
    view, bsdf = View(_camera(size=32), _lights("point")), omats2_bsdf(values)
    sharp = DeferredRenderer(_sample("sphere"), [view], bsdf, subpixels=2)
    plain = DeferredRenderer(_sample("sphere"), [view], bsdf, subpixels=2, highlight_factor=1)
    path = ViewRenderer(_sample("sphere"), [view], bsdf)
    reference = np.mean([path.render(spp=1024, seed=s)[0] for s in range(8)], axis=0)
    highlights = sharp.lanes[0].highlights
    assert 2 * len(LIGHTS["point"]) <= highlights.sum() <= 0.1 * (sharp.lanes[0].coverage > 0.999).sum()
    error = {
        name: np.abs(r.render()[0][highlights].sum(axis=0) / reference[highlights].sum(axis=0) - 1).max()
        for name, r in (("sharp", sharp), ("plain", plain))
    }
    assert error["sharp"] < 0.012 and error["plain"] > 0.02, error


def test_lobes_narrower_than_the_highlight_positions_look_alike(variant):
    """GGX alpha is floored at the spacing of the highlight positions: below
    it every roughness renders alike (no aliasing, and a zero derivative the
    fit reads as 'unconstrained'); above it roughness still matters."""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.omats2_bsdf import ALPHA_MIN
    from omats_fit.forward.render import View, omats2_bsdf

    metal = {"base_color": (0.9, 0.8, 0.6), "metallic": 1.0, "roughness": 0.3}
    renderer = DeferredRenderer(_sample("sphere"), [View(_camera(size=32), _lights("point"))], omats2_bsdf(metal))
    floor = np.sqrt(renderer.alpha_floor)
    assert 10 * np.sqrt(ALPHA_MIN) > floor > np.sqrt(ALPHA_MIN)

    def at(roughness):
        renderer.set({**metal, "roughness": roughness})
        images, jacobians, _ = renderer.jacobian(["roughness"])
        return images[0], jacobians[0]

    (below, d_below), (further, _), (above, d_above) = at(0.8 * floor), at(0.4 * floor), at(1.5 * floor)
    np.testing.assert_array_equal(below, further)
    assert not np.any(d_below) and np.any(d_above)
    assert np.abs(above - below).max() > 0.01 * below.max()


def test_omats1_matches_path_tracer(variant):
    from omats_fit.forward.render import View, omats1_bsdf

    bsdf = omats1_bsdf({"dif": (0.5, 0.3, 0.2), "spe": (0.4, 0.4, 0.4), "shi": 30.0, "reflection": 0.0, "tra": 0.0})
    view = View(_camera(), _lights("point"))
    _compare(*_pair(_sample("sphere"), view, bsdf), block_tol=1e-2)


def test_texture_map_matches_path_tracer(variant, tmp_path):
    """A roughness map (an omats_map texture) is read through the hit's uv.
    A smooth ramp: sharp texture edges would alias like face edges."""
    from omats_fit.forward.render import View, omats2_bsdf
    from omats_fit.capture.photos import write_image

    ramp = np.broadcast_to(np.linspace(0.1, 0.9, 16)[None, :, None], (16, 16, 3))
    write_image(tmp_path / "r.png", ramp, encoding="linear")
    bsdf = omats2_bsdf({"base_color": (0.6, 0.5, 0.4), "metallic": 0.0})
    bsdf["roughness"] = {"type": "omats_map", "kind": "gray", "filename": str(tmp_path / "r.png"), "mapping": "import"}
    view = View(_camera(), _lights("point"))
    _compare(*_pair(_sample("sphere"), view, bsdf), block_tol=1e-2)


@pytest.fixture(scope="module")
def renderer(variant):
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, omats2_bsdf

    views = [View(_camera(size=24), _lights("point")), View(_camera(size=24), _lights("area"), crop=(2, 3, 18, 16))]
    return DeferredRenderer(_sample("sphere"), views, omats2_bsdf(VALUES), n_light_samples=16)


NAMES = ["base_color", "metallic", "roughness", "clearcoat", "clearcoat_roughness", "sheen", "sheen_color", "sheen_roughness"]


@pytest.mark.parametrize("where", ["interior", "low", "high"])
def test_jacobian_matches_central_differences(renderer, where):
    from omats_fit.forward.render import COLOR_PARAMETERS

    # Near a bound, colour channels differ: max3(sheen_color) has no
    # derivative where two channels tie.
    edge = {"interior": None, "low": (0.002, 0.004, 0.003), "high": (0.998, 0.996, 0.997)}[where]
    values = dict(VALUES)
    if edge is not None:
        values.update({n: edge if n in COLOR_PARAMETERS else edge[0] for n in NAMES})
    renderer.set(values)
    images, jacobians, columns = renderer.jacobian(NAMES)
    assert len(columns) == 12
    h = 1e-3
    col = 0
    for name in NAMES:
        for c in range(3 if name in COLOR_PARAMETERS else 1):
            def at(delta):
                v = dict(values)
                if name in COLOR_PARAMETERS:
                    v[name] = tuple(x + delta * (i == c) for i, x in enumerate(values[name]))
                else:
                    v[name] = values[name] + delta
                renderer.set(v)
                return renderer.render()
            up, down = at(h), at(-h)
            for view in range(2):
                fd = (up[view] - down[view]) / (2 * h)
                analytic = jacobian = jacobians[view][..., col]
                assert np.all(np.isfinite(jacobian)) and np.all(np.isfinite(images[view]))
                scale = max(np.abs(fd).max(), 1e-3)
                assert np.abs(fd - analytic).max() < 2e-2 * scale, (name, c, view)
            col += 1
    renderer.set(VALUES)


def test_bounds_are_finite(renderer):
    """Roughness 0, every weight at 0 and at 1, black and white colours."""
    from omats_fit.forward.render import COLOR_PARAMETERS

    for edge in (0.0, 1.0):
        renderer.set({n: (edge,) * 3 if n in COLOR_PARAMETERS else edge for n in NAMES})
        images, jacobians, _ = renderer.jacobian(NAMES)
        for a in (*images, *jacobians):
            assert np.all(np.isfinite(a))
    renderer.set(VALUES)


def test_deterministic(renderer):
    first = renderer.render()
    renderer.set({**VALUES, "roughness": 0.7})
    renderer.render()
    renderer.set(VALUES)
    for a, b in zip(first, renderer.render()):
        np.testing.assert_array_equal(a, b)
    j1 = renderer.jacobian(["roughness"])[1]
    j2 = renderer.jacobian(["roughness"])[1]
    for a, b in zip(j1, j2):
        np.testing.assert_array_equal(a, b)


def test_views_of_one_camera_share_a_gbuffer_and_render_as_alone(variant):
    """A light stage: one camera, a light per photo. Shaded together (one
    G-buffer, one kernel), each view renders as it does on its own."""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, omats2_bsdf

    lights = [_lights("point")[:1], _lights("directional"), _lights("spot")]
    views = [View(_camera(size=24), l) for l in lights]
    together = DeferredRenderer(_sample("sphere"), views, omats2_bsdf(VALUES))
    assert len({id(lanes.si) for lanes in together.lanes}) == 1
    images, jacobians, _ = together.jacobian(["roughness"])
    for view, image, jacobian in zip(views, images, jacobians):
        alone = DeferredRenderer(_sample("sphere"), [view], omats2_bsdf(VALUES))
        np.testing.assert_allclose(image, alone.render()[0], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(jacobian, alone.jacobian(["roughness"])[1][0], rtol=1e-5, atol=1e-6)


def test_masked_pixels_alone_match_the_whole_images(variant):
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, omats2_bsdf

    views = [View(_camera(size=24), _lights("point")), View(_camera(size=24), _lights("directional"))]
    rng = np.random.default_rng(3)
    masks = [rng.random((24, 24)) < 0.3 for _ in views]
    renderer = DeferredRenderer(_sample("sphere"), views, omats2_bsdf(VALUES), pixel_masks=masks)
    images, jacobians, _ = renderer.jacobian(["base_color", "roughness"])
    pixels, pixel_jacobians = renderer.jacobian_pixels(["base_color", "roughness"])
    for mask, image, jacobian, p, pj in zip(masks, images, jacobians, pixels, pixel_jacobians):
        np.testing.assert_array_equal(p, image[mask])
        np.testing.assert_array_equal(pj, jacobian[mask])
        assert np.abs(p).max() > 0
    for mask, p in zip(masks, renderer.render_pixels()):
        assert p.shape == (mask.sum(), 3)


def test_the_frozen_jacobian_replays_with_the_values_set_since(variant):
    """jacobian_pixels replays a recording (dr.freeze): after set() it must
    give what tracing every pass gives (jacobian), for every lobe's
    parameters, to float32 rounding (one kernel for all passes rounds a few
    lanes differently from one kernel each), and the same bits every time;
    another set of parameters is recorded apart."""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, omats2_bsdf

    views = [View(_camera(size=24), _lights("point")), View(_camera(size=24), _lights("area"))]
    masks = [np.random.default_rng(4).random((24, 24)) < 0.4 for _ in views]
    renderer = DeferredRenderer(_sample("sphere"), views, omats2_bsdf(VALUES), pixel_masks=masks, n_light_samples=16)
    for names in (NAMES, ["base_color", "roughness"]):
        for k, roughness in enumerate((0.3, 0.55, 0.8)):
            renderer.set({"roughness": roughness, "clearcoat": 0.2 + 0.3 * k, "sheen_color": (0.1 + 0.1 * k, 0.5, 0.9)})
            images, jacobians, _ = renderer.jacobian(names)
            pixels, pixel_jacobians = renderer.jacobian_pixels(names)
            for mask, image, jacobian, p, pj in zip(masks, images, jacobians, pixels, pixel_jacobians):
                np.testing.assert_array_equal(p, image[mask])
                np.testing.assert_allclose(pj, jacobian[mask], rtol=1e-6, atol=1e-6 * np.abs(jacobian).max())
            for a, b in zip(renderer.jacobian_pixels(names)[1], pixel_jacobians):
                np.testing.assert_array_equal(a, b)
    # New values are replayed, not recorded again (the traced passes above,
    # between the calls, may change how a parameter is held, and with it the
    # recording's inputs; a fit calls only jacobian_pixels).
    recordings = renderer._frozen_passes.n_recordings
    for roughness in (0.2, 0.4, 0.9):
        renderer.set({"roughness": roughness, "clearcoat": roughness / 2})
        renderer.jacobian_pixels(NAMES)
    assert renderer._frozen_passes.n_recordings <= recordings + 1


def test_the_mixture_floors_alpha_as_the_plugin_does(variant):
    import omats_fit.forward.deferred as deferred
    from omats_fit.forward import omats2_bsdf

    assert deferred.ALPHA_MIN == omats2_bsdf.ALPHA_MIN


def test_points_shaded_together_render_as_one_at_a_time(variant, monkeypatch):
    """The grid search's batches (render_pixels_at): each point as set() and
    render_pixels() give it, across a chunk boundary, with every lobe's
    parameters and the renderer's own values untouched."""
    import drjit as dr

    import omats_fit.forward.deferred as deferred
    from omats_fit.forward.render import View, omats2_bsdf

    views = [View(_camera(size=24), _lights("point")), View(_camera(size=24), _lights("area"))]
    masks = [np.random.default_rng(5).random((24, 24)) < 0.5 for _ in views]
    renderer = deferred.DeferredRenderer(_sample("sphere"), views, omats2_bsdf(VALUES), pixel_masks=masks)
    before = renderer.render_pixels()
    points = [
        {"roughness": 0.1, "metallic": 1.0, "base_color": (0.9, 0.6, 0.2)},
        {"clearcoat": 1.0, "clearcoat_roughness": 0.05, "sheen": 0.0},
        {"sheen": 1.0, "sheen_roughness": 0.9, "sheen_color": (0.2, 0.5, 1.0), "roughness": 1.0},
    ]
    monkeypatch.setattr(deferred, "BATCH_LANES", dr.width(renderer._all.hit) * 2)  # two points per kernel
    together = renderer.render_pixels_at(points)
    for a, b in zip(renderer.render_pixels(), before):
        np.testing.assert_array_equal(a, b)
    for point, shaded in zip(points, together):
        renderer.set({**VALUES, **point})
        for a, b in zip(shaded, renderer.render_pixels()):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
        assert not np.allclose(shaded[0], before[0], rtol=1e-2)


@pytest.mark.parametrize("roughness_map", [False, True])
def test_the_base_colours_affine_pass_matches_renders_at_black_and_white(variant, monkeypatch, tmp_path, roughness_map):
    """render_pixels_affine_at (the grid search's projection): the pixels at
    base colour 0 and their slope per channel, from one forward-mode pass (two
    renders per point under a texture map), as renders at 0 and 1 give them,
    for points that set any lobe, across a chunk boundary; the renderer's
    values untouched."""
    import drjit as dr

    import omats_fit.forward.deferred as deferred
    from omats_fit.forward.render import View, omats2_bsdf
    from omats_fit.capture.photos import write_image

    views = [View(_camera(size=24), _lights("point")), View(_camera(size=24), _lights("area"))]
    masks = [np.random.default_rng(6).random((24, 24)) < 0.5 for _ in views]
    bsdf = omats2_bsdf(VALUES)
    if roughness_map:
        write_image(tmp_path / "r.png", np.broadcast_to(np.linspace(0.1, 0.9, 16)[None, :, None], (16, 16, 3)), encoding="linear")
        bsdf["roughness"] = {"type": "omats_map", "kind": "gray", "filename": str(tmp_path / "r.png"), "mapping": "import"}
    renderer = deferred.DeferredRenderer(_sample("sphere"), views, bsdf, pixel_masks=masks)
    before = renderer.render_pixels()
    points = [
        {"roughness": 0.1, "metallic": 1.0},
        {"clearcoat": 1.0, "clearcoat_roughness": 0.05, "metallic": 0.5},
        {"sheen": 1.0, "sheen_roughness": 0.9, "sheen_color": (0.2, 0.5, 1.0), "roughness": 1.0, "metallic": 0.0},
    ]
    if roughness_map:  # the map holds the roughness
        points = [{k: v for k, v in p.items() if k != "roughness"} for p in points]
    monkeypatch.setattr(deferred, "BATCH_LANES", dr.width(renderer._all.hit) * 2)  # two points per kernel
    at_zero, slope = renderer.render_pixels_affine_at(points, "base_color")
    for a, b in zip(renderer.render_pixels(), before):
        np.testing.assert_array_equal(a, b)
    held = {k: v for k, v in VALUES.items() if not (roughness_map and k == "roughness")}
    assert [z.shape for z in at_zero] == [a.shape for a in slope] == [(len(points), m.sum(), 3) for m in masks]
    for k, point in enumerate(points):
        renderer.set({**held, **point, "base_color": (0.0, 0.0, 0.0)})
        black = renderer.render_pixels()
        renderer.set({**held, **point, "base_color": (1.0, 1.0, 1.0)})
        white = renderer.render_pixels()
        for z, a, b, w in zip([z[k] for z in at_zero], [a[k] for a in slope], black, white):
            np.testing.assert_allclose(z, b, rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(a, w - b, rtol=1e-4, atol=1e-7)
            assert np.abs(a).max() > 0.01  # the base colour shows


def test_a_light_that_reaches_no_visible_hit_renders_black(variant):
    """A light behind the sample, in a view of its own: no lanes, no crash."""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, omats2_bsdf
    from omats_fit.forward.rig import Light

    behind = (Light("point", position=(0.0, 5.0, 0.0), intensity=(5.0,) * 3),)
    views = [View(_camera(size=16), behind), View(_camera(size=16), _lights("point"))]
    renderer = DeferredRenderer(_sample("sphere"), views, omats2_bsdf(VALUES))
    dark, lit = renderer.render()
    assert dark.sum() == 0.0 and lit.sum() > 0.0
    assert all(np.all(np.isfinite(j)) for j in renderer.jacobian(["roughness"])[1])


@pytest.mark.parametrize("case", ["camera looks away", "no light reaches the sample"])
def test_views_with_nothing_to_shade_render_their_background(variant, case):
    """No lane at all (Mitsuba traces no empty ray batch, the plugins
    evaluate none): every image is its background, every derivative 0, and
    nothing crashes; under a constant light the background is its radiance."""
    import dataclasses

    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, omats2_bsdf
    from omats_fit.forward.rig import Light

    camera, lights = _camera(size=16), _lights("point")
    if case == "camera looks away":
        camera = dataclasses.replace(camera, target=(0.0, -9.0, 1.2))
        lights = (Light("constant", radiance=(0.25, 0.5, 0.75)),)
    else:
        lights = (Light("point", position=(0.0, 5.0, 0.0), intensity=(5.0,) * 3),)
    background = np.zeros(3) if case != "camera looks away" else np.array([0.25, 0.5, 0.75])
    mask = np.ones((16, 16), bool)
    for masks in (None, [mask]):
        renderer = DeferredRenderer(_sample("sphere"), [View(camera, lights)], omats2_bsdf(VALUES), pixel_masks=masks)
        images, jacobians, _ = renderer.jacobian(["roughness", "base_color"])
        np.testing.assert_allclose(images[0], np.broadcast_to(background, images[0].shape), rtol=1e-5)
        assert np.all(jacobians[0] == 0.0)
        if masks is not None:
            [pixels] = renderer.render_pixels()
            np.testing.assert_allclose(pixels, np.broadcast_to(background, pixels.shape), rtol=1e-5)
            [values], [jacobian] = renderer.jacobian_pixels(["roughness"])
            np.testing.assert_array_equal(values, pixels)
            assert np.all(jacobian == 0.0)
            [zero], [slope] = renderer.render_pixels_affine_at([VALUES, {**VALUES, "roughness": 0.2}], "base_color")
            np.testing.assert_array_equal(zero, np.broadcast_to(pixels, zero.shape))
            assert np.all(slope == 0.0)


#: Turns Mitsuba's y-up environment map z-up, as the rigs do (configs/rigs/envmap.toml).
Z_UP = ((0.0, 0.0, 1.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def _sky_with_sun(path, width=256, height=128, sun=(0.45, -0.62, 0.64), diameter=2.0, radiance=3e3):
    """A sky (radiance 0.5 to 1, a dim ground) with a sun of ``diameter``
    degrees holding about half the irradiance, as configs/rigs/make_sky_sun.py
    makes it (smaller and coarser: a few texels of sun)."""
    import OpenImageIO as oiio

    from omats_fit.forward.rig import Light

    phi, theta = np.meshgrid(2 * np.pi * (np.arange(width) + 0.5) / width, np.pi * (np.arange(height) + 0.5) / height)
    local = np.stack([np.sin(theta) * np.sin(phi), np.cos(theta), -np.sin(theta) * np.cos(phi)], axis=-1)
    world = local[..., [2, 0, 1]]
    up = world[..., 2:3]
    image = np.where(up > 0, 0.9 + (np.array([0.35, 0.5, 0.8]) - 0.9) * np.clip(up, 0, 1) ** 0.5, 0.12)
    angle = np.degrees(np.arccos(np.clip(world @ (np.array(sun) / np.linalg.norm(sun)), -1, 1)))
    image = np.where((angle < diameter / 2)[..., None], radiance, image).astype(np.float32)
    output = oiio.ImageOutput.create(str(path))
    output.open(str(path), oiio.ImageSpec(width, height, 3, oiio.FLOAT))
    output.write_image(image)
    output.close()
    return (Light("envmap", file=path, scale=1.0, to_world=Z_UP),)


def test_an_environment_maps_bright_regions_split_off_exactly(variant, tmp_path):
    """The sun becomes a light of its own and the rest of the map another:
    their radiances sum to the map's in every direction (bilinear
    interpolation is linear), and the sun's centre is where it was drawn."""
    import drjit as dr
    import mitsuba as mi

    from omats_fit.forward.deferred import _environment_split
    from omats_fit.forward.scene import light_dict

    lights = _sky_with_sun(tmp_path / "sky.exr")
    split = _environment_split(lights)
    assert split is not None and len(split.regions) == 1
    rng = np.random.default_rng(0)
    d = rng.normal(size=(3, 20000))
    d /= np.linalg.norm(d, axis=0)
    sun = np.array([0.45, -0.62, 0.64]) / np.linalg.norm([0.45, -0.62, 0.64])
    d[:, :2000] = (sun[:, None] + 0.02 * d[:, :2000]) / np.linalg.norm(sun[:, None] + 0.02 * d[:, :2000], axis=0)  # near the sun
    si = dr.zeros(mi.SurfaceInteraction3f, d.shape[1])
    si.wi = -mi.Vector3f(d.astype(np.float32))
    whole = np.array(mi.load_dict(light_dict(lights[0])).eval(si))
    parts = np.array(split.rest.eval(si)) + sum(np.array(r.emitter.eval(si)) for r in split.regions)
    np.testing.assert_allclose(parts, whole, rtol=1e-5, atol=1e-5)
    assert whole.max() > 1e3  # the sun was seen
    assert np.degrees(np.arccos(np.dot(split.regions[0].centre, sun))) < 1.0  # within a texel (1.4 degrees)
    assert _environment_split(_lights("area")) is None


@pytest.mark.parametrize("values", [
    {"base_color": (0.9, 0.6, 0.3), "metallic": 1.0, "roughness": 0.35},
    {"base_color": (0.8, 0.8, 0.8), "metallic": 0.0, "roughness": 0.15},
], ids=["rough metal", "glossy white"])
def test_matches_path_tracer_under_a_small_bright_sun(variant, tmp_path, values):
    """A sky with a sun of 3,000 times its radiance (issue 20): at the fit's
    2 x 2 subpixels and default directions, 4 x 4 blocks within 1.5 % RMS of
    the path tracer (measured 0.66 % and 0.48 %; the reference's own noise
    0.58 % and 0.44 %). When the importance-sampled map sent each hit a
    random number of directions towards the sun, they were 3.0 % and 2.7 % off."""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, ViewRenderer, omats2_bsdf

    lights = _sky_with_sun(tmp_path / "sky.exr")
    camera = _camera(size=32)
    view, bsdf = View(camera, lights), omats2_bsdf({**VALUES, "clearcoat": 0.0, "sheen": 0.0, **values})
    deferred = DeferredRenderer(_sample("sphere"), [view], bsdf)
    path = ViewRenderer(_sample("sphere"), [view], bsdf)
    reference = np.mean([path.render(spp=1024, seed=s)[0] for s in range(4)], axis=0)
    inside = _blocks(deferred.lanes[0].coverage[..., None] > 0.999)[..., 0] > 0.999
    a, b = _blocks(deferred.render()[0])[inside], _blocks(reference)[inside]
    error = np.sqrt(np.mean(((a - b) / b) ** 2))
    assert error < 1.5e-2, error


def test_environment_light_samples_are_deterministic(variant, tmp_path):
    """Two renderers built alike, under a split environment map, shade alike
    to the bit; the sun's mirror reflection gets highlight pixels, as a point
    light's does."""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, omats2_bsdf

    view = View(_camera(size=16), _sky_with_sun(tmp_path / "sky.exr"))
    renderers = [DeferredRenderer(_sample("sphere"), [view], omats2_bsdf(VALUES)) for _ in range(2)]
    np.testing.assert_array_equal(*(r.render()[0] for r in renderers))
    assert 1 <= renderers[0].lanes[0].highlights.sum() <= 16


def test_a_redrawn_quadrature_is_the_one_a_new_renderer_draws(variant):
    """redraw() (the conversion's anchors): the light samples drawn anew at
    other values on the same scenes give the images of a renderer built at
    those values; a quadrature drawn before can be switched back to."""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, omats2_bsdf

    views = [View(_camera(size=24), _lights("area"))]
    masks = [np.ones((24, 24), bool)]
    glossy = {**VALUES, "roughness": 0.08, "metallic": 1.0}
    renderer = DeferredRenderer(_sample("sphere"), views, omats2_bsdf(VALUES), n_light_samples=32, pixel_masks=masks)
    before = renderer.quadrature
    shown_before = renderer.render_pixels()
    renderer.redraw(glossy)
    fresh = DeferredRenderer(_sample("sphere"), views, omats2_bsdf(glossy), n_light_samples=32, pixel_masks=masks)
    for values in (glossy, VALUES):
        renderer.set(values), fresh.set(values)
        for a, b in zip(renderer.render_pixels(), fresh.render_pixels()):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
    assert not np.allclose(renderer.render_pixels()[0], shown_before[0], rtol=1e-3)  # another quadrature
    renderer.use_quadrature(before)
    np.testing.assert_array_equal(renderer.render_pixels()[0], shown_before[0])
