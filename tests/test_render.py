"""Tests of ViewRenderer's Jacobian (forward/render.py): the one-pass, frozen
``jacobian()`` against plain ``render_forward`` passes and finite differences."""

import numpy as np
import pytest

VALUES = {
    "base_color": (0.7, 0.4, 0.2),
    "metallic": 0.3,
    "roughness": 0.35,
    "clearcoat": 0.5,
    "clearcoat_roughness": 0.2,
    "sheen": 0.5,
    "sheen_color": (0.9, 0.8, 0.7),
    "sheen_roughness": 0.5,
}
# base_color: one tangent for three columns; sheen_color: three tangents on one variable.
NAMES = ["base_color", "roughness", "clearcoat", "sheen_color", "sheen_roughness"]
SPP, SEED = 4, 11


def _renderer(values=VALUES):
    from omats_fit.forward.render import View, ViewRenderer, omats2_bsdf
    from omats_fit.forward.rig import Camera, Light, Sample

    lights = (
        Light("point", position=(3.0, -4.0, 2.5), intensity=(30.0,) * 3),
        Light("point", position=(-4.0, -2.0, 1.0), intensity=(10.0,) * 3),
        Light("point", position=(-3.0, 3.5, 1.0), intensity=(20.0,) * 3),
    )
    views = [
        View(Camera(position=(0.0, -5.0, 0.8), fov=28.0, width=24, height=24), lights),
        View(Camera(position=(4.0, -3.0, 1.0), fov=30.0, width=32, height=24), lights[:2], crop=(4, 2, 20, 18)),
    ]
    return ViewRenderer(Sample(), views, omats2_bsdf(values))


def _assert_same(fast, plain):
    """Same images, columns and Jacobians, to float32 rounding."""
    assert fast[2] == plain[2]
    for a, b in zip(fast[0], plain[0]):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(fast[1], plain[1]):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6 * np.abs(b).max())


@pytest.fixture(scope="module")
def renderer(variant):
    return _renderer()


def test_jacobian_equals_plain_passes(renderer):
    plain = renderer.jacobian_passes(NAMES, spp=SPP, seed=SEED)
    assert all(np.abs(j).max() > 0 for j in plain[1])
    _assert_same(renderer.jacobian(NAMES, spp=SPP, seed=SEED), plain)
    # Replayed (frozen), not traced again: still the same.
    _assert_same(renderer.jacobian(NAMES, spp=SPP, seed=SEED), plain)
    # Another seed is an input of the recording, not part of it.
    _assert_same(renderer.jacobian(NAMES, spp=SPP, seed=SEED + 1), renderer.jacobian_passes(NAMES, spp=SPP, seed=SEED + 1))


def test_jacobian_sees_new_values(renderer):
    before = renderer.jacobian(NAMES, spp=SPP, seed=SEED)
    renderer.set({"roughness": 0.6, "sheen_color": (0.3, 0.5, 0.4), "base_color": (0.2, 0.5, 0.3)})
    try:
        after = renderer.jacobian(NAMES, spp=SPP, seed=SEED)
        _assert_same(after, renderer.jacobian_passes(NAMES, spp=SPP, seed=SEED))
        assert not np.allclose(after[1][0], before[1][0])  # no stale values
        # Replays, however often the values change (at most one more
        # recording: the film's state after mi.render differs from after a replay).
        for r in (0.4, 0.5):
            renderer.set({"roughness": r})
            renderer.render(spp=SPP, seed=SEED)
            renderer.jacobian(NAMES, spp=SPP, seed=SEED)
        assert all(f.n_recordings <= 2 for f in renderer._frozen_jacobian)
    finally:
        renderer.set({name: VALUES[name] for name in ("roughness", "sheen_color", "base_color")})


def test_grad_spp_and_subsets(renderer):
    _assert_same(
        renderer.jacobian(["metallic", "roughness"], spp=SPP, seed=SEED, grad_spp=2),
        renderer.jacobian_passes(["metallic", "roughness"], spp=SPP, seed=SEED, grad_spp=2),
    )
    renderer.fast_jacobian = False
    try:
        _assert_same(renderer.jacobian(["metallic"], spp=SPP, seed=SEED), renderer.jacobian_passes(["metallic"], spp=SPP, seed=SEED))
    finally:
        renderer.fast_jacobian = True


def test_jacobian_matches_central_differences(variant):
    """d image / d roughness against central differences of renders with the
    same seed. Under point lights with max_depth 2 every contribution is a
    light sample (the BSDF-sampled rays leave the sphere and find nothing),
    so the estimate is a smooth function of the roughness: its derivative,
    not only its expectation, is what PRB computes."""
    values = {k: VALUES[k] for k in ("base_color", "metallic", "roughness", "clearcoat", "clearcoat_roughness")}
    r = _renderer(values)
    h = 3e-3  # truncation error ~1e-4 of the largest derivative; 1e-2 gives ~1e-3
    _, (jac, _), _ = r.jacobian(["roughness"], spp=SPP, seed=SEED)
    images = []
    for x in (values["roughness"] + h, values["roughness"] - h):
        r.set({"roughness": x})
        images.append(r.render(spp=SPP, seed=SEED)[0])
    fd = (images[0] - images[1]) / (2 * h)
    ad = jac[..., 0]
    assert np.abs(ad).max() > 0.1
    np.testing.assert_allclose(ad, fd, atol=1e-3 * np.abs(fd).max())
    assert abs(ad.sum() - fd.sum()) < 1e-4 * np.abs(fd).sum()


def test_directional_light_falls_back_to_tracing_and_stays_exact(variant):
    # dr.freeze cannot record this scene (a directional light under an
    # orthographic camera): the one-pass Jacobian is then traced every call.
    from omats_fit.forward.render import View, ViewRenderer, omats2_bsdf
    from omats_fit.forward.rig import Camera, Light, Sample

    camera = Camera(type="orthographic", position=(0.0, 0.0, 5.0), up=(0.0, 1.0, 0.0), half_width=1.1, width=20, height=20)
    light = Light("directional", direction=(-0.5, -0.3, -0.8), irradiance=(2.0,) * 3)
    r = ViewRenderer(Sample(), [View(camera, (light,))], omats2_bsdf({k: VALUES[k] for k in ("base_color", "metallic", "roughness")}))
    names = ["base_color", "metallic", "roughness"]
    plain = r.jacobian_passes(names, spp=SPP, seed=SEED)
    _assert_same(r.jacobian(names, spp=SPP, seed=SEED), plain)
    _assert_same(r.jacobian(names, spp=SPP, seed=SEED), plain)
    from omats_fit.forward._prb_tangents import view_jacobian

    assert r._frozen_jacobian[0] is view_jacobian  # the fallback was taken
