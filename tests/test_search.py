"""The grid search (omats_fit/fitting/search.py) on photos shaded by the fit's own
model: a material on the grid must come back as the best point, exactly."""

import numpy as np
import pytest


def _objective(truth: dict, size: int = 32):
    """An objective whose one photo is the deferred render of ``truth``, under
    three point lights (the fit's start values for everything else)."""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, omats2_bsdf
    from omats_fit.forward.rig import Camera, Light, Sample
    from omats_fit.fitting.types import FitOptions
    from omats_fit.fitting.state import _Run
    from omats_fit.fitting.phases import plan
    from omats_fit.capture.targets import Target, silhouette_weight

    sample = Sample("sphere", radius=1.0)
    camera = Camera(type="perspective", position=(0.0, -4.0, 0.6), fov=34.0, width=size, height=size)
    lights = (
        Light(type="point", position=(3.0, -3.0, 3.0), intensity=(20.0,) * 3),
        Light(type="point", position=(-3.0, -2.5, 1.0), intensity=(8.0,) * 3),
        Light(type="point", position=(0.5, -1.5, -3.5), intensity=(6.0,) * 3),
    )
    view = View(camera, lights)
    _, _, start, _ = plan(FitOptions())
    truth = {**start, **truth}
    photo = DeferredRenderer(sample, [view], omats2_bsdf(truth), subpixels=1).render()[0]
    target = Target("photo", view, photo, silhouette_weight(sample, camera))
    renderer = DeferredRenderer(sample, [view], omats2_bsdf(start), subpixels=1, pixel_masks=[target.weight > 0])
    return _Run(renderer, [target], FitOptions(), None).objective([], start), start


@pytest.mark.parametrize("truth", [
    # A half metal, rough, under a coat: the best plain point is a smooth
    # dielectric; searched apart from the base, the coat never won.
    {"base_color": (0.8, 0.4, 0.2), "metallic": 0.5, "roughness": 0.85, "clearcoat": 1.0, "clearcoat_roughness": 0.3, "sheen": 0.0},
    # Coat and base of similar roughness: the coat takes the sharp part, or the base does.
    {"base_color": (0.2, 0.05, 0.02), "metallic": 0.0, "roughness": 0.4, "clearcoat": 1.0, "clearcoat_roughness": 0.2, "sheen": 0.0},
    # Sheen on a dark dielectric.
    {"base_color": (0.05, 0.02, 0.02), "metallic": 0.0, "roughness": 0.7, "clearcoat": 0.0, "sheen": 1.0, "sheen_roughness": 0.3},
    # A faint sheen on a metal (the weakest sheen level).
    {"base_color": (0.3, 0.5, 0.55), "metallic": 1.0, "roughness": 0.4, "clearcoat": 0.0, "sheen": 0.15, "sheen_roughness": 0.5},
])
def test_a_material_on_the_grid_is_the_best_point(variant, truth):
    from omats_fit.fitting.types import FIT_NAMES
    from omats_fit.fitting.search import grid_search

    objective, start = _objective(truth)
    best = grid_search(objective, start, list(FIT_NAMES), ["clearcoat", "sheen"])[0]
    for name in ("metallic", "roughness", "clearcoat", "sheen"):
        assert best.values[name] == pytest.approx(truth[name]), (name, best.values)
    np.testing.assert_allclose(best.values["base_color"], truth["base_color"], atol=2e-3)
    assert best.loss < 1e-5  # not 0: pixels at the mask's edge may be highlight pixels in one renderer only


def test_held_parameters_keep_their_values(variant):
    """``--fit`` without the coat weight: the grid varies the coat's roughness only."""
    from omats_fit.fitting.search import grid_search

    truth = {"base_color": (0.2, 0.05, 0.02), "metallic": 0.0, "roughness": 0.4, "clearcoat": 0.5, "clearcoat_roughness": 0.2, "sheen": 0.0}
    objective, start = _objective(truth)
    free = ["base_color", "metallic", "roughness", "clearcoat_roughness"]
    candidates = grid_search(objective, {**start, "sheen": 0.0}, free, ["clearcoat"], screen=False)
    assert {c.values["clearcoat"] for c in candidates} == {start["clearcoat"]}
    assert candidates[0].values["clearcoat_roughness"] == pytest.approx(0.2)
    assert candidates[0].values["roughness"] == pytest.approx(0.4)


def test_solves_start_above_the_alpha_floor_and_inside_the_bounds():
    """Below the renderer's GGX alpha floor a roughness has no derivative, and
    on a bound the interval transform is flat: a solve started there stays."""
    from omats_fit.fitting.phases import START_MARGIN, starts
    from omats_fit.fitting.search import Candidate

    grid_point = Candidate({"base_color": (0.2, 0.1, 0.1), "metallic": 0.0, "roughness": 1.0,
                            "clearcoat": 1.0, "clearcoat_roughness": 0.03}, 1.0, 1e-3)
    [start] = starts([grid_point], ["clearcoat"], ["base_color", "roughness"], alpha_floor=0.04**2)
    assert start.values["clearcoat_roughness"] >= 0.04
    assert start.values["clearcoat"] == start.values["roughness"] == 1.0 - START_MARGIN


def test_the_solve_starts_without_a_lobe_the_search_leaves_out(monkeypatch):
    """The best grid point has a coat that gains less than SCREEN_GAIN: the
    coat is left out, so the solve must start from the best point without it
    (it once started from the coated one and kept the coat, unwritten: the
    report's material then rendered 30 % darker than the fit's renders)."""
    from types import SimpleNamespace

    from omats_fit.fitting import phases
    from omats_fit.fitting.search import Candidate
    from omats_fit.fitting.types import FitOptions

    base = {"base_color": (0.5, 0.2, 0.1), "metallic": 0.0, "roughness": 0.1, "clearcoat": 0.0, "clearcoat_roughness": 0.0,
            "sheen": 0.0, "sheen_color": (1.0, 1.0, 1.0), "sheen_roughness": 0.5}
    coated = Candidate({**base, "roughness": 0.9, "clearcoat": 1.0, "clearcoat_roughness": 0.1}, 1.0, 0.995 * 2e-3)
    sheened = Candidate({**base, "sheen": 1.0, "sheen_roughness": 0.3}, 1.0, 0.999 * 2e-3)
    plain = Candidate(base, 1.0, 2e-3)
    monkeypatch.setattr(phases, "grid_search", lambda *args, **kwargs: [coated, sheened, plain])
    run = SimpleNamespace(objective=lambda free, values: None, options=FitOptions(), out_of_time=lambda: False,
                          record=lambda *args: None)
    free, lobes, start, _ = phases.plan(FitOptions())
    candidates, entering, left_out = phases.search(run, start, free, lobes)
    assert entering == []
    assert {"clearcoat", "sheen"} <= set(left_out)
    assert candidates == [plain]
    assert phases.starts(candidates, entering, free)[0].values["clearcoat"] == 0.0


def test_the_projection_is_the_weighted_optimum_with_the_objectives_loss(variant):
    """project_points solves every point's base colour at once: each must be
    the weighted least-squares colour of that point alone (clipped to [0, 1]),
    and its loss the objective's own loss of the render at that colour."""
    from omats_fit.fitting.objective import loss_of
    from omats_fit.fitting.search import _projection_weights, project_points

    objective, start = _objective({"base_color": (0.6, 0.3, 0.1), "metallic": 0.0, "roughness": 0.3, "clearcoat": 0.0, "sheen": 0.0})
    points = [{**start, "clearcoat": 0.0, "sheen": 0.0, "metallic": m, "roughness": r} for m, r in ((0.0, 0.3), (1.0, 0.5), (0.5, 0.85), (0.0, 0.02))]
    y, w = _projection_weights(objective)
    # Its input, the render at base 0 and the slope, is tested against renders
    # at 0 and 1 in test_deferred.py; here the projection of that input.
    at_zero, slopes = objective.affine_pixels_at(points, "base_color")
    for point, found, zero, a in zip(points, project_points(objective, points), at_zero[0], slopes[0]):
        expected = [np.clip(np.linalg.lstsq((w * a)[:, [c]], (w * (y - zero))[:, c], rcond=None)[0][0], 0, 1) for c in range(3)]
        np.testing.assert_allclose(found.values["base_color"], expected, rtol=1e-9, atol=1e-12)
        [shaded] = objective.pixels_at([found.values])
        assert found.loss == pytest.approx(loss_of(objective.pixel_residuals(shaded, found.gain)), rel=1e-5)
    assert project_points(objective, points)[0].loss < 1e-5  # the truth's point


@pytest.mark.parametrize("case", ["general", "a channel out of reach", "no specular term"])
def test_the_gain_projection_is_each_points_least_squares(case):
    """_base_and_gains solves every point's 4 x 4 normal equations at once:
    each answer must be that point's least-squares ``Y ~ g (A b + B)`` (in
    ``u = g b`` and ``g``), as lstsq gives it on the point's own rows."""
    from omats_fit.fitting.search import MIN_GAIN, _base_and_gains

    rng = np.random.default_rng(7)
    points, pixels = 5, 300
    A, B = rng.uniform(0.0, 1.0, (points, pixels, 3)), rng.uniform(0.0, 0.3, (points, pixels, 3))
    if case == "a channel out of reach":
        A[:, :, 1] = 0.0
    if case == "no specular term":
        B[:] = 0.0
    truth = rng.uniform(0.1, 0.9, (points, 3))
    Y = 2.0 * (A[0] * truth[0] + B[0]) * rng.uniform(0.95, 1.05, (pixels, 3))
    W = rng.uniform(0.5, 2.0, (pixels, 3))
    base, gains = _base_and_gains(A, B, Y, W, fit_gain=True)
    for p in range(points):
        M = np.zeros((3 * pixels, 4))
        for c in range(3):
            M[c * pixels : (c + 1) * pixels, c] = A[p, :, c] * W[:, c]
            M[c * pixels : (c + 1) * pixels, 3] = B[p, :, c] * W[:, c]
        x = np.linalg.lstsq(M, (Y * W).T.ravel(), rcond=None)[0]
        gain = x[3] if x[3] > MIN_GAIN else max(np.max(x[:3]), MIN_GAIN)
        assert gains[p] == pytest.approx(gain, rel=1e-8)
        np.testing.assert_allclose(base[p], np.clip(x[:3] / gain, 0.0, 1.0), rtol=1e-8, atol=1e-12)
    if case == "general":
        assert gains[0] == pytest.approx(2.0, rel=0.05)  # the point that made the photo
