"""The rim-shaped model difference (omats_fit/fitting/rim.py): the view
cosines of a sphere, and the loss a rim-shaped brightness change takes."""

import numpy as np
import pytest


CAMERA = dict(position=(0.0, -4.0, 0.6), target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), fov=34.0, size=24)


def _sphere_cosines() -> np.ndarray:
    """N.V at each pixel centre of CAMERA's view of the unit sphere, from the
    ray's intersection by hand (Mitsuba's look_at frame: x left, y up)."""
    c, t, up = (np.array(CAMERA[k]) for k in ("position", "target", "up"))
    forward = (t - c) / np.linalg.norm(t - c)
    left = np.cross(up, forward)
    left /= np.linalg.norm(left)
    above = np.cross(forward, left)
    n = CAMERA["size"]
    u = (np.arange(n) + 0.5) / n
    tan = np.tan(np.radians(CAMERA["fov"]) / 2)
    sx, sy = np.meshgrid(-(2 * u - 1) * tan, -(2 * u - 1) * tan)
    d = sx[..., None] * left + sy[..., None] * above + forward
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    b = d @ c  # |c + s d|^2 = 1
    disc = b**2 - (c @ c - 1.0)
    hit = disc > 0
    s = -b - np.sqrt(np.where(hit, disc, 0.0))
    normal = c + s[..., None] * d
    return np.where(hit, np.einsum("ijk,ijk->ij", normal, -d), 0.0)


def _setup(distortion):
    """A sphere under a point light, its photo the deferred render of a
    paint times ``distortion(N.V)`` (cosines by hand); the objective over base
    colour and roughness at the truth."""
    from omats_fit.capture.targets import Target, silhouette_weight
    from omats_fit.fitting.objective import Objective, Packing
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, omats2_bsdf
    from omats_fit.forward.rig import Camera, Light, Sample

    sample = Sample("sphere", radius=1.0)
    camera = Camera(type="perspective", position=CAMERA["position"], target=CAMERA["target"], up=CAMERA["up"],
                    fov=CAMERA["fov"], width=CAMERA["size"], height=CAMERA["size"])
    view = View(camera, (Light(type="point", position=(3.0, -3.0, 3.0), intensity=(20.0,) * 3),))
    truth = {"base_color": (0.6, 0.3, 0.1), "metallic": 0.0, "roughness": 0.3}
    weight = silhouette_weight(sample, camera)
    renderer = DeferredRenderer(sample, [view], omats2_bsdf(truth), subpixels=1, pixel_masks=[weight > 0])
    photo = DeferredRenderer(sample, [view], omats2_bsdf(truth), subpixels=1).render()[0]
    target = Target("front", view, photo * distortion(_sphere_cosines())[..., None], weight)
    objective = Objective(renderer, [target], Packing(list(truth), False), {}, free=["base_color", "roughness"])
    return objective, objective.packing.pack(truth)


def _losses(objective, theta) -> tuple[float, float]:
    """The loss at ``theta``, and once the free parameters move by the
    Gauss-Newton step."""
    r, J = objective.jacobian(theta)
    J = J[:, np.any(J != 0.0, axis=0)]
    step, *_ = np.linalg.lstsq(J, r, rcond=None)
    left = r - J @ step
    return 0.5 * float(r @ r), 0.5 * float(left @ left)


def test_a_spheres_view_cosines_are_its_geometrys(variant):
    """Against the rays' intersections with the sphere by hand: the camera
    looks at its centre (cosine 1) and sees its silhouette edge-on."""
    from omats_fit.fitting.rim import view_cosines

    objective, _ = _setup(np.ones_like)
    cosines = view_cosines(objective.renderer.scenes[0], objective.terms[0].mask.shape)
    expected = _sphere_cosines()
    np.testing.assert_allclose(cosines, expected, atol=1e-4)
    assert expected.max() > 0.99 and expected[expected > 0].min() < 0.35 and (expected == 0).any()


@pytest.mark.parametrize("size", [0.05, -0.08])
def test_a_rim_shaped_difference_is_all_the_rim_takes(variant, size):
    """Photos brighter (or darker) toward the rim by ``size (1 - N.V)^3``: once
    the parameters move, what is left is the rim's, all of it."""
    from omats_fit.fitting.rim import RIM_POWER, rim_gain

    objective, theta = _setup(lambda mu: 1.0 + size * (1.0 - mu) ** RIM_POWER)
    loss, left = _losses(objective, theta)
    assert left > 0.2 * loss  # the parameters cannot take it all
    np.testing.assert_allclose(rim_gain(objective, theta), left, rtol=0.05)


def test_a_difference_of_another_shape_is_not_the_rims(variant):
    """A checkerboard of 4 % over the sample: the rim takes almost none of it."""
    from omats_fit.fitting.rim import rim_gain

    def checker(mu):
        y, x = np.indices(mu.shape)
        return 1.0 + 0.04 * np.where((x // 3 + y // 3) % 2 == 0, 1.0, -1.0)

    objective, theta = _setup(checker)
    loss, left = _losses(objective, theta)
    assert left > 0.5 * loss
    assert rim_gain(objective, theta) < 0.05 * left


def test_no_rim_is_allowed_where_the_views_do_not_match_the_photos():
    """A renderer without per-photo scenes (or films of another size) gets
    no rim term rather than an error in the middle of a fit."""
    from types import SimpleNamespace

    from omats_fit.fitting.rim import rim_gain

    objective, theta = _setup(np.ones_like)
    assert rim_gain(SimpleNamespace(renderer=SimpleNamespace(), terms=objective.terms), theta) == 0.0
    other = SimpleNamespace(mask=np.ones((5, 7), bool))
    assert rim_gain(SimpleNamespace(renderer=objective.renderer, terms=[other]), theta) == 0.0
