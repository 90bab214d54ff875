"""The fit's objective (omats_fit/fitting/objective.py): its Jacobian in the
solver's parameters against central differences of its residuals."""

import numpy as np
import pytest


def _objective(fit_gain: bool, censored: bool):
    """Two photos of a sphere under point lights, rendered by deferred shading
    at the truth; the objective over base colour, roughness and clearcoat
    (and the exposure gain of the first photo, with ``fit_gain``)."""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, omats2_bsdf
    from omats_fit.forward.rig import Camera, Light, Sample
    from omats_fit.fitting.objective import Objective, Packing
    from omats_fit.capture.targets import Target, silhouette_weight

    sample = Sample("sphere", radius=1.0)
    camera = Camera(type="perspective", position=(0.0, -4.0, 0.6), fov=34.0, width=20, height=20)
    lights = [(Light(type="point", position=(3.0, -3.0, 3.0), intensity=(20.0,) * 3),),
              (Light(type="point", position=(-3.0, -2.5, 1.0), intensity=(8.0,) * 3),)]
    views = [View(camera, l) for l in lights]
    truth = {"base_color": (0.6, 0.3, 0.1), "metallic": 0.0, "roughness": 0.3, "clearcoat": 0.5, "clearcoat_roughness": 0.2}
    photos = DeferredRenderer(sample, views, omats2_bsdf(truth), subpixels=1).render()
    targets = []
    for i, (view, photo) in enumerate(zip(views, photos)):
        clipped = (photo >= np.quantile(photo, 0.97)) if censored else None
        weight = silhouette_weight(sample, camera)
        targets.append(Target(f"photo {i}", view, 1.3 * photo, weight, fit_gain=fit_gain and i == 0, clipped=clipped))
    start = {**truth, "base_color": (0.5, 0.35, 0.15), "roughness": 0.35, "clearcoat": 0.4}
    renderer = DeferredRenderer(sample, views, omats2_bsdf(start), subpixels=1, pixel_masks=[t.weight > 0 for t in targets])
    names = ["base_color", "metallic", "roughness", "clearcoat", "clearcoat_roughness"]
    free = ["base_color", "roughness", "clearcoat"]
    return Objective(renderer, targets, Packing(names, fit_gain), {}, free=free), start


@pytest.mark.parametrize("fit_gain, censored", [(False, False), (True, False), (True, True)])
def test_the_jacobian_matches_central_differences_of_the_residuals(variant, fit_gain, censored):
    """Every column, the held ones zero; with an unknown exposure its gain
    column too, and with clipped pixels, whose residuals are censored."""
    objective, start = _objective(fit_gain, censored)
    theta = objective.packing.pack(start, 1.2)
    r, jacobian = objective.jacobian(theta)
    np.testing.assert_array_equal(r, objective.residuals(theta))
    held = np.setdiff1d(np.arange(theta.size), objective.packing.columns(objective.free))
    if fit_gain:
        held = held[held != theta.size - 1]  # the gain is free
    assert np.all(jacobian[:, held] == 0.0)
    h = 1e-3
    for k in np.setdiff1d(np.arange(theta.size), held):
        step = np.zeros_like(theta)
        step[k] = h
        central = (objective.residuals(theta + step) - objective.residuals(theta - step)) / (2 * h)
        np.testing.assert_allclose(jacobian[:, k], central, rtol=2e-3, atol=2e-3 * np.abs(central).max())
    assert np.abs(jacobian).max() > 0


def test_a_path_tracers_residuals_and_jacobian_come_from_different_seeds(variant):
    """From one render the solve's gradient holds the correlation of the
    Jacobian's and the residual's noise and fits that seed's noise (Cycles'
    white matte paint under a sky: roughness 0.016 for 0.95). The residuals
    the solver gets with the Jacobian are those of :meth:`residuals`, another
    seed's render than the Jacobian's."""
    from omats_fit.fitting.objective import RESIDUAL_SEED_OFFSET, Objective, Packing
    from omats_fit.forward.render import ViewRenderer, omats2_bsdf
    from omats_fit.forward.rig import Sample

    deferred, start = _objective(False, False)
    renderer = ViewRenderer(Sample("sphere", radius=1.0), deferred.renderer.views, omats2_bsdf(start))
    objective = Objective(renderer, deferred.targets, deferred.packing, {}, spp=4, seed=3, free=deferred.free)
    assert RESIDUAL_SEED_OFFSET != 0 and objective.residual_seed == 3 + RESIDUAL_SEED_OFFSET
    theta = objective.packing.pack(start, 1.0)
    r, jacobian = objective.jacobian(theta)
    np.testing.assert_array_equal(r, objective.residuals(theta))
    images, _, _ = renderer.jacobian(objective.free, spp=4, seed=3)
    own_seed = objective.pixel_residuals([img[p.mask] for img, p in zip(images, objective.terms)])
    assert np.abs(r - own_seed).max() > 1e-3  # another seed's noise
    assert np.abs(jacobian).max() > 0
    # Deferred shading draws no noise: one render serves both.
    assert deferred.residual_seed == deferred.seed
