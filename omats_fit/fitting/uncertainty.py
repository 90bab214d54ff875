"""The fitted parameters' uncertainties: a cluster-robust sandwich over pixel blocks, with
the model's own error and the photos' noise floor."""

from __future__ import annotations

import numpy as np

from ..common.color import linear_to_srgb
from ..render.scene_material import COLOR_NAMES
from .budget import quadrature_lights
from .objective import Objective
from .solve import sandwich_uncertainty
from .state import Solution, _Run
from .verdict import traded_pairs


def _uncertainties(
    run: _Run, every_pixel: _Run, objective: Objective, final: Objective, solution: Solution, images: list,
    resampled: _Run | None,
) -> tuple[dict, list]:
    """Each free parameter's standard error, as written (sRGB for colours;
    None where not determined), and the pairs that trade against each other."""
    theta = objective.packing.pack(solution.values, solution.gain)
    r, J = objective.jacobian(theta)
    keep = np.concatenate([objective.packing.columns(objective.free), [J.shape[1] - 1] if run.fit_gain else []]).astype(int)
    J = J[:, keep]
    # A stratified subset of n of N pixels: the variance of the estimate falls as 1/N.
    subset = np.sqrt(sum(p.mask.sum() for p in objective.terms) / sum(p.mask.sum() for p in final.terms))

    # In the physical values themselves: in theta a value at its bound has a
    # vanishing column.
    physical_J = J / objective.packing.derivative(theta)[keep]
    sigma = _uncertainty(objective, physical_J, r) * subset
    if resampled is not None:
        # Shading a pixel at k x k points errs about as C / k (measured against
        # the path tracer: 0.35 %, 0.17 %, 0.07 % at k = 2, 4, 8), so the change
        # to k' points, C (1/k' - 1/k), gives the error at k: the change times
        # k' / (k - k') (at k' = 1 for k = 2, the change itself). The parameters
        # it moves, by the Gauss-Newton step that absorbs it, add to the uncertainty.
        k, other = run.renderer.subpixels, resampled.renderer.subpixels
        shaded = resampled.objective(solution.free, solution.values)
        resampled.renderer.set(solution.values)
        error = (shaded.pixel_residuals(shaded.pixels(), solution.gain) - r) * other / (k - other)
        shift, *_ = np.linalg.lstsq(physical_J, error, rcond=None)
        # And the model's accuracy against the path tracer that the photos
        # are compared with in our round trips (tests/test_deferred.py holds
        # channel sums to MODEL_ACCURACY): a render brighter by that much
        # moves, above all, the base colour.
        objective.renderer.set(solution.values)
        brighter = objective.pixel_residuals([x * (1.0 + MODEL_ACCURACY) for x in objective.pixels()], solution.gain) - r
        bias, *_ = np.linalg.lstsq(physical_J, brighter, rcond=None)
        # Model error: renderers that agree on every parameter still differ
        # in how the light spreads between a sample's highlights and its body
        # (a diffuse model's falloff, a multiple-scattering term): a render
        # whose brighter pixels are brighter, and darker ones darker, by
        # MODEL_SHAPE_ERROR RMS. A parameter that such a difference moves
        # beyond its stated accuracy is not fixed by the photos of a real
        # sample (under point lights, a rough dielectric's roughness).
        shaped = [x * (1.0 + MODEL_SHAPE_ERROR * _brightness_rank(x)) for x in objective.pixels()]
        shape, *_ = np.linalg.lstsq(physical_J, objective.pixel_residuals(shaped, solution.gain) - r, rcond=None)
        sigma = np.sqrt(sigma**2 + shift**2 + bias**2 + shape**2)
    if every_pixel is not run and any(quadrature_lights(t) for t in objective.targets):
        # Likewise the quadrature of area and environment lights: the check's
        # renders use four times the directions (half the error), so their
        # change from the solve's is about the solve's own error, and the
        # step that absorbs it moves the parameters as that error does.
        error = objective.pixel_residuals([img[p.mask] for img, p in zip(images, objective.terms)], solution.gain) - r
        shift, *_ = np.linalg.lstsq(physical_J, error, rcond=None)
        sigma = np.sqrt(sigma**2 + shift**2)
    uncertainty, i = {}, 0
    for name, size in zip(objective.packing.names, objective.packing.sizes):
        if name not in objective.free:
            continue
        s = sigma[i : i + size]
        if name in COLOR_NAMES:  # to sRGB-encoded values, as written
            lin = np.asarray(solution.values[name])
            h = 1e-6
            slope = (linear_to_srgb(np.clip(lin + h, 0, 1)) - linear_to_srgb(np.clip(lin - h, 0, 1))) / (2 * h)
            uncertainty[name] = [float(v) for v in s * slope]
        else:
            uncertainty[name] = float(s[0])
        i += size
    if run.fit_gain:
        uncertainty["exposure_gain"] = float(sigma[-1])
    # Not determined at all: null in the report (JSON has no infinity).
    uncertainty = {k: _finite_or_none(v) for k, v in uncertainty.items()}
    columns = [n for n, size in zip(objective.packing.names, objective.packing.sizes) if n in objective.free for _ in range(size)]
    return uncertainty, traded_pairs(physical_J, columns + (["exposure_gain"] if run.fit_gain else []))


def _below_resolution(solution: Solution, alpha_floor: float) -> list[str]:
    """Notes on fitted roughnesses whose lobe is narrower than the photos
    resolve: deferred shading floors GGX alpha there, and any smaller value
    looks the same (their uncertainty is then unbounded)."""
    floor = float(np.sqrt(alpha_floor))
    return [
        f"{name} {solution.values[name]:.3f} is below what these photos resolve ({floor:.3f}: a highlight narrower "
        "than the pixels' spacing looks the same at any smaller roughness)"
        for name in ("roughness", "clearcoat_roughness")
        if name in solution.free and solution.values[name] < floor and (name == "roughness" or solution.values.get("clearcoat", 0.0) > 0.0)
    ]


#: Relative accuracy of deferred shading's renders (channel sums against the
#: path tracer, tests/test_deferred.py).
MODEL_ACCURACY = 3e-3

#: RMS of the model error in the spread of light between highlight and body
#: that the uncertainties allow for (see :func:`_uncertainties`): the
#: difference of independent renderers drawing the same parameters
#: (benchmarks/independent/README.md's validation: Cycles against omats-fit,
#: 1.2 % for a white diffuse and 1.3 % for a rough steel under point lights).
MODEL_SHAPE_ERROR = 0.01

#: Side of the pixel blocks whose residuals are taken as correlated.
CLUSTER_BLOCK = 8


def _brightness_rank(pixels: np.ndarray) -> np.ndarray:
    """Each pixel's brightness rank among ``pixels`` (n, 3), centred and
    scaled to unit RMS (uniform on [-sqrt 3, sqrt 3]), as a column."""
    order = np.argsort(np.argsort(pixels.sum(axis=1)))
    u = (order + 0.5) / max(len(order), 1) - 0.5
    return (u * np.sqrt(12.0))[:, None]


def _uncertainty(objective: Objective, jacobian: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Standard errors of the parameters (``jacobian``'s columns).

    What is left after a fit is mostly not noise but smooth model error
    (shading a pixel at a few points, a camera a little off): larger in the
    highlights than in the body, and alike over neighbouring pixels. So the
    covariance is the cluster-robust sandwich over blocks of
    :data:`CLUSTER_BLOCK` pixels (``_solve.sandwich_uncertainty``), not
    Gauss-Newton's, which assumes independent residuals of one size. Where the
    photos are noisier than the fit is close, the noise they imply is used
    instead, pixel by pixel."""
    if r.size <= jacobian.shape[1]:
        return np.full(jacobian.shape[1], np.inf)
    expected = _noise_floor_residuals(objective, r)
    if expected is not r:
        return sandwich_uncertainty(jacobian, expected, np.arange(r.size))
    return sandwich_uncertainty(jacobian, r, _pixel_blocks(objective))


def _pixel_blocks(objective: Objective) -> np.ndarray:
    """Per residual, the index of its pixel's block (each photo's own)."""
    b, out, offset = CLUSTER_BLOCK, [], 0
    for p in objective.terms:
        height, width = (n // b + 1 for n in p.mask.shape)
        ys, xs = np.nonzero(p.mask)  # the residuals' pixel order
        out.append(np.repeat(offset + (ys // b) * width + xs // b, 3))
        offset += height * width
    return np.concatenate(out)


def _finite_or_none(v):
    if isinstance(v, list):
        return [_finite_or_none(c) for c in v]
    return float(v) if np.isfinite(v) else None


def _noise_floor_residuals(objective: Objective, r: np.ndarray) -> np.ndarray:
    """Residuals for the uncertainty: the fit's own, or, where the photos are
    noisier than the fit is close, residuals of the size their noise implies."""
    expected = []
    for p in objective.terms:
        noise = float(getattr(p.target, "noise", 0.0) or 0.0)
        y = p.target.image[p.mask]
        expected.append((p.scale * noise / (p.tau + y)).ravel())
    expected = np.concatenate(expected)
    if np.dot(expected, expected) > np.dot(r, r):
        return expected
    return r
