"""Whether the photos support the fitted material: the verdict of a fit.

The final residual is compared with what the photos themselves allow (their
noise floor: quantisation and sensor noise, estimated from the photos), and
each fitted parameter is classed as ``constrained``, ``at_bound``,
``ambiguous`` (another explanation fits as well) or ``unconstrained`` (the
photos fix it less well than omats-fit's stated accuracy, :data:`PRECISION`).
A fit whose residual is far above the noise floor is a ``poor_fit``: the
files are written, and the command exits 3.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ._objective import PhotoTerms

#: A fit is poor when its relative RMS residual exceeds this many noise floors...
POOR_FIT_NOISE_FACTOR = 2.0
#: ... and this, whatever the noise. Measured on path-traced renders (256 spp,
#: 96 px, EXR and 8-bit PNG) of twelve materials fitted right: 2.0 to 4.2 %;
#: a camera moved by 8.5 degrees: 9.1 %; a light on the wrong side: 35 %.
POOR_FIT_RMS = 0.06
#: A fit needs this fraction of its pixels uncensored (not clipped, not black).
MIN_INFORMATIVE = 0.2
#: A parameter in [0, 1] this close to a bound is reported ``at_bound``.
AT_BOUND = 0.01
#: The accuracy omats-fit states for each parameter, in the units a .mat file
#: writes (sRGB-encoded colours, the largest channel; perceptual roughness):
#: issue 8's tolerances, which the round-trip benchmark checks. A parameter
#: whose 95 % interval (2 sigma) is wider than this is ``unconstrained``: the
#: photos do not pin it down that well, even where the value is likely close.
PRECISION = {
    "base_color": 0.02,
    "roughness": 0.03,
    "metallic": 0.05,
    "clearcoat": 0.05,
    "clearcoat_roughness": 0.05,
    "sheen": 0.05,
}
#: Parameters without a stated accuracy (sheen colour and roughness, the
#: exposure gain, emission) are ``unconstrained`` above this standard error.
UNCONSTRAINED_SIGMA = 0.1
#: Two parameters whose estimates correlate this strongly trade against each
#: other (an exposure gain and a metal's base colour; sheen and roughness):
#: the photos fix a combination of them, not each one.
CORRELATED = 0.98


def traded_pairs(jacobian: np.ndarray, names: list[str]) -> list[tuple[str, str, float]]:
    """Pairs of parameters whose Gauss-Newton estimates correlate beyond
    :data:`CORRELATED`: ``(a, b, correlation)``. ``names`` gives each column's
    parameter (a colour has three columns)."""
    _, sv, vt = np.linalg.svd(jacobian, full_matrices=False)
    kept = sv > max(jacobian.shape) * np.finfo(float).eps * max(sv[0], 1e-300)
    cov = (vt[kept].T / sv[kept] ** 2) @ vt[kept]
    sd = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(sd, sd)
    pairs = {}
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if names[i] != names[j] and abs(corr[i, j]) > CORRELATED:
                key = (names[i], names[j])
                pairs[key] = max(pairs.get(key, 0.0), abs(float(corr[i, j])))
    return [(a, b, c) for (a, b), c in pairs.items()]


def noise_floor(terms: Sequence[PhotoTerms]) -> float:
    """The RMS, over the photos' pixels, of their noise (``Target.noise``:
    sensor noise and quantisation) in the units of :func:`residual_summary`."""
    sq, count = 0.0, 0
    for p in terms:
        noise = float(getattr(p.target, "noise", 0.0) or 0.0)
        y = p.target.image[p.mask]
        sq += float(np.sum((noise / (p.tau + y)) ** 2))
        count += y.size
    return float(np.sqrt(sq / max(count, 1)))


def residual_summary(terms: Sequence[PhotoTerms], images: Sequence[np.ndarray]) -> dict:
    """The RMS residual over all photos' pixels, relative to each pixel's
    brightness plus the photo's mean (``d log1p(x / tau)``: the fit's own
    residual, unweighted), with censored channels that agree counted as 0;
    and where it is worst: which photo, and whether in the highlights (the
    brightest 10 % of its pixels) or the body."""
    sq, count, worst, informative = 0.0, 0, None, 0
    for p, image in zip(terms, images):
        d, _ = p.residual_and_slope(image, 1.0)
        d = d / p.scale  # unweighted
        informative += int(np.sum(~(p.above | p.below)))
        count += d.size
        sq += float(np.sum(d**2))
        brightness = p.target.image[p.mask].mean(axis=1)
        high = brightness >= np.percentile(brightness, 90)
        for region, sel in (("highlights", high), ("body", ~high)):
            if sel.any():
                rms = float(np.sqrt(np.mean(d[sel] ** 2)))
                if worst is None or rms > worst[0]:
                    worst = (rms, p.target.name, region)
    return {
        "relative_rms": float(np.sqrt(sq / max(count, 1))),
        "worst": {"photo": worst[1], "region": worst[2], "relative_rms": worst[0]} if worst else None,
        "informative": informative / max(count, 1),
    }


def parameter_status(name: str, value, sigma, ambiguous: set[str]) -> str:
    """``ambiguous``, ``unconstrained``, ``at_bound`` or ``constrained``."""
    if name in ambiguous:
        return "ambiguous"
    s = np.max([np.inf if x is None else x for x in np.atleast_1d(np.asarray(sigma, dtype=object))]) if sigma is not None else np.inf
    limit = PRECISION[name] / 2 if name in PRECISION else UNCONSTRAINED_SIGMA
    if not np.isfinite(s) or s > limit:
        return "unconstrained"
    v = np.atleast_1d(value)
    if name != "exposure_gain" and np.any((v < AT_BOUND) | (v > 1 - AT_BOUND)):
        return "at_bound"
    return "constrained"


def verdict(
    terms, images, values: dict, uncertainty: dict, fitted: list[str], ambiguous_with: list[dict], notes: list[str],
    traded: list[tuple[str, str, float]] = (), unrefined: bool = False,
) -> dict:
    """The report's ``verdict`` (contract in shared/DESIGN.md). ``unrefined``:
    no local solve ran (the time limit), so nothing says the values are the
    best the photos allow: a ``poor_fit`` whatever the residual."""
    summary = residual_summary(terms, images)
    floor = noise_floor(terms)
    notes = list(notes)
    for a, b, c in traded:
        notes.append(f"{a} and {b} trade against each other (correlation {c:.3f}): the photos fix a combination of them")
    poor = summary["relative_rms"] > max(POOR_FIT_NOISE_FACTOR * floor, POOR_FIT_RMS)
    if poor and not unrefined:
        worst = summary["worst"]
        notes.append(
            f"the render misses the photos by {summary['relative_rms']:.1%} RMS (noise floor {floor:.1%}); "
            f"worst in the {worst['region']} of {worst['photo']}: check the capture's camera, lights and exposure"
        )
    if summary["informative"] < MIN_INFORMATIVE:
        poor = True
        notes.append(
            f"only {summary['informative']:.0%} of the pixels are neither clipped nor black: the photos cannot tell the material"
        )
    poor = poor or unrefined
    ambiguous = {k for alt in ambiguous_with for k in alt} | {n for pair in traded for n in pair[:2]}
    parameters = {name: parameter_status(name, values.get(name), uncertainty.get(name), ambiguous) for name in fitted}
    if "exposure_gain" in uncertainty:
        parameters["exposure_gain"] = parameter_status("exposure_gain", None, uncertainty["exposure_gain"], ambiguous)
    return {
        "status": "poor_fit" if poor else "ok",
        "relative_rms": summary["relative_rms"],
        "noise_floor": floor,
        "worst": summary["worst"],
        "parameters": parameters,
        "ambiguous_with": ambiguous_with,
        "notes": notes,
    }
