"""Whether the photos support the fitted material: the verdict of a fit.

Every fit ends in one of three states (``status``):

* ``poor_fit``: the photos are not explained. The residual is far above what
  the photos themselves allow (their noise floor: quantisation and sensor
  noise) and above what the model's own error leaves on a material fitted
  right, overall or in one region (a photo's highlights or its body), or the
  render stays far below pixels the photo shows clipped (censored values it
  must reach). The files are written, and the command exits 3.
* ``underdetermined``: the photos are explained, but some written parameter
  is not fixed by them (its uncertainty is wider than omats-fit's stated
  accuracy, another explanation fits as well, or it stopped at the model's
  limit, :data:`AT_LIMIT`). Each is named in ``undetermined`` with the photo
  (or the check) that would fix it. Exit 0.
* ``ok``: explained, and every written parameter is determined. Exit 0.

Each fitted parameter is ``constrained``, ``at_bound`` (determined, at a
bound of its range), ``ambiguous`` (another explanation fits as well) or
``unconstrained`` (the photos fix it less well than omats-fit's stated
accuracy, :data:`PRECISION`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .objective import PhotoTerms

#: A fit is poor when its relative RMS residual exceeds this many noise floors...
POOR_FIT_NOISE_FACTOR = 2.0
#: ... and this, whatever the noise. Measured on path-traced renders (256 spp,
#: 96 px, EXR and 8-bit PNG) of twelve materials fitted right: 2.0 to 4.2 %;
#: a camera moved by 8.5 degrees: 9.1 %; a light on the wrong side: 35 %.
POOR_FIT_RMS = 0.06
#: One region of one photo (the brightest 10 % of its pixels, or the rest) is
#: not explained beyond this, whatever the rest does: a highlight carries the
#: model's largest errors (twice the overall bound), and a lobe missed in it
#: (a coat seen in a few highlight pixels) leaves an error there far larger.
POOR_REGION_RMS = 2 * POOR_FIT_RMS
#: The render misses a clipped pixel when it stays below this fraction of the
#: clip level: a factor 2, far beyond any model error, where the photo says
#: "at least this bright".
CLIP_MISS_LEVEL = 0.5
#: The photos are not explained when the render misses this fraction of
#: their clipped pixels (and at least CLIP_MISS_MIN of them).
CLIP_MISS_FRACTION = 0.25
CLIP_MISS_MIN = 4
#: Below this fraction of uncensored pixels (neither clipped nor black), the
#: photos say little about the material: an ``underdetermined`` fit at best.
MIN_INFORMATIVE = 0.2
#: What photo would fix a parameter the photos leave undetermined.
ADVICE = {
    "base_color": "add a photo under an environment light or a large area light, "
                  "so that the whole of the material's reflection is seen, not only point-light highlights",
    "metallic": "add a photo at a grazing angle to a light's reflection (a dielectric's reflection rises there, "
                "a metal's does not), or under an environment light",
    "roughness": "add a photo in which a light's mirror reflection falls on the sample, at a resolution "
                 "that resolves the highlight",
    "clearcoat": "add a photo with a light's mirror reflection on the sample near a grazing angle, where a coat "
                 "reflects most",
    "clearcoat_roughness": "add a photo at a higher resolution, or with a light's mirror reflection on the "
                           "sample, so that the coat's highlight is resolved",
    "sheen": "add a photo with a light behind the sample or at a grazing angle, where sheen shows",
    "sheen_color": "add a photo with a light behind the sample or at a grazing angle, where sheen shows",
    "sheen_roughness": "add a photo with a light behind the sample or at a grazing angle, where sheen shows",
    "exposure_gain": "give one photo a known exposure (or photograph a grey card with it)",
}
#: Parameters whose upper bound is the model's limit rather than a value a
#: material has: a fit that ends there asked for more than the model allows
#: (photos brighter than a white base colour: an exposure or light intensity
#: off, or a renderer's diffuse brighter than OMATS2's), so the value written
#: is not a measurement. Metallic's bounds are its usual values, and a
#: roughness of 1 is a material's.
AT_LIMIT = {
    "base_color": "the photos are brighter than a white base colour makes them: check the capture's exposure and "
                  "light intensities (the value written is the model's limit, not a measurement)",
    "clearcoat": "a full coat, and the photos ask for more specular reflection than one gives: check the lights' "
                 "intensities, or whether the sample has a feature the model lacks",
    "sheen": "full sheen, and the photos ask for more light at grazing angles than it gives",
}
#: Advice where most pixels of the photos are clipped or black.
EXPOSURE_ADVICE = {
    "clipped": "add a photo with less exposure: most pixels are clipped",
    "black": "add a photo with more exposure or light: most pixels are black",
}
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
    "emissive_color": 0.02,
}
#: Parameters of no fixed scale, whose accuracy is relative: an Illuminant's
#: luminance (cd/m^2) within 2 %.
RELATIVE_PRECISION = {"luminance": 0.02}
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
    where it is worst (which photo, and whether in the highlights, the
    brightest 10 % of its pixels, or the body); the fractions of pixels that
    are informative (neither clipped nor black), clipped and black; and the
    clipped pixels the render leaves below :data:`CLIP_MISS_LEVEL` of the
    clip level (``clip_misses``, of ``clipped_pixels``)."""
    sq, count, worst = 0.0, 0, None
    informative = clipped = black = clip_misses = clipped_pixels = 0
    for p, image in zip(terms, images):
        d, _ = p.residual_and_slope(image, 1.0)
        d = d / p.scale  # unweighted
        informative += int(np.sum(~(p.above | p.below)))
        clipped += int(np.sum(p.above))
        black += int(np.sum(p.below))
        count += d.size
        sq += float(np.sum(d**2))
        photo = p.target.image[p.mask]
        hit = p.above.any(axis=1)
        clipped_pixels += int(hit.sum())
        short = p.above & (image[p.mask] < CLIP_MISS_LEVEL * photo)
        clip_misses += int(short.any(axis=1).sum())
        brightness = photo.mean(axis=1)
        high = brightness >= np.percentile(brightness, 90)
        for region, sel in (("highlights", high), ("body", ~high)):
            if sel.any():
                rms = float(np.sqrt(np.mean(d[sel] ** 2)))
                if worst is None or rms > worst[0]:
                    worst = (rms, p.target.name, region)
    n = max(count, 1)
    return {
        "relative_rms": float(np.sqrt(sq / n)),
        "worst": {"photo": worst[1], "region": worst[2], "relative_rms": worst[0]} if worst else None,
        "informative": informative / n,
        "clipped": clipped / n,
        "black": black / n,
        "clip_misses": clip_misses,
        "clipped_pixels": clipped_pixels,
    }


def unexplained(summary: dict, floor: float) -> list[str]:
    """Why the photos are not explained (empty when they are): the residual
    overall, in its worst region, or at clipped pixels the render misses."""
    bound = max(POOR_FIT_NOISE_FACTOR * floor, POOR_FIT_RMS)
    worst = summary["worst"] or {"relative_rms": 0.0}
    why = []
    if summary["relative_rms"] > bound:
        why.append(
            f"the render misses the photos by {summary['relative_rms']:.1%} RMS (noise floor {floor:.1%}); worst in "
            f"the {worst['region']} of {worst['photo']}: check the capture's camera, lights and exposure"
        )
    elif worst["relative_rms"] > max(POOR_FIT_NOISE_FACTOR * floor, POOR_REGION_RMS):
        why.append(
            f"the {worst['region']} of {worst['photo']} are not explained ({worst['relative_rms']:.1%} RMS there, "
            f"{summary['relative_rms']:.1%} overall): the material has a feature the model did not find, "
            "or the capture's lights are off"
        )
    misses, clipped = summary["clip_misses"], summary["clipped_pixels"]
    if misses >= max(CLIP_MISS_MIN, CLIP_MISS_FRACTION * clipped):
        why.append(
            f"{misses} of the {clipped} clipped pixels are rendered at less than {CLIP_MISS_LEVEL:.0%} of the clip "
            "level: the photos show highlights the fitted material does not have"
        )
    return why


def advice(name: str, summary: dict) -> str:
    """What photo would fix ``name``, given what the photos show."""
    if summary["informative"] < MIN_INFORMATIVE and summary["clipped"] >= summary["black"]:
        return EXPOSURE_ADVICE["clipped"]
    return ADVICE.get(name, EXPOSURE_ADVICE["black"] if summary["informative"] < MIN_INFORMATIVE else
                      "add photos under other lights or from other views")


def parameter_status(name: str, value, sigma, ambiguous: set[str]) -> str:
    """``ambiguous``, ``unconstrained``, ``at_bound`` or ``constrained``."""
    if name in ambiguous:
        return "ambiguous"
    s = np.max([np.inf if x is None else x for x in np.atleast_1d(np.asarray(sigma, dtype=object))]) if sigma is not None else np.inf
    if name in RELATIVE_PRECISION:
        limit = RELATIVE_PRECISION[name] / 2 * abs(float(value))
    else:
        limit = PRECISION[name] / 2 if name in PRECISION else UNCONSTRAINED_SIGMA
    if not np.isfinite(s) or s > limit:
        return "unconstrained"
    v = np.atleast_1d(value)
    if name not in ("exposure_gain", "luminance") and np.any((v < AT_BOUND) | (v > 1 - AT_BOUND)):
        return "at_bound"
    return "constrained"


#: Where a coat left out would have shown: in highlights the photos clip.
CLIPPED_COAT = ("the photos' highlights, where a coat shows, are clipped, and a render without a coat reaches the "
                "clip as well: add a photo with less exposure, or linear (EXR) photos")


def verdict(
    terms, images, values: dict, uncertainty: dict, fitted: list[str], ambiguous_with: list[dict], notes: list[str],
    traded: list[tuple[str, str, float]] = (), unrefined: bool = False, left_out: dict | None = None,
    unshown: dict | None = None,
) -> dict:
    """The report's ``verdict`` (see the module docstring). ``unrefined``: no
    local solve ran (the time limit), so nothing says the values are the best
    the photos allow: a ``poor_fit`` whatever the residual. ``left_out``: the
    lobes the fit left out (a coat left out of photos whose highlights clip
    is not shown absent: the clipped pixels cannot tell). ``unshown``: lobes
    left out because the photos do not need them beyond the model's error
    (``lobe_choice.drop_unneeded_lobes``), which the photos do not show absent
    either, and the fitted parameters whose value depends on that choice
    (``ambiguous``): named in ``undetermined``."""
    summary = residual_summary(terms, images)
    floor = noise_floor(terms)
    notes = list(notes)
    for a, b, c in traded:
        notes.append(f"{a} and {b} trade against each other (correlation {c:.3f}): the photos fix a combination of them")
    why = [] if unrefined else unexplained(summary, floor)
    notes += why
    ambiguous = {k for alt in ambiguous_with for k in alt} | {n for pair in traded for n in pair[:2]}
    parameters = {name: parameter_status(name, values.get(name), uncertainty.get(name), ambiguous) for name in fitted}
    if "exposure_gain" in uncertainty:
        parameters["exposure_gain"] = parameter_status("exposure_gain", None, uncertainty["exposure_gain"], ambiguous)
    undetermined = {name: advice(name, summary) for name, s in parameters.items() if s in ("ambiguous", "unconstrained")}
    for name in AT_LIMIT:
        if parameters.get(name) == "at_bound" and np.max(values[name]) > 1.0 - AT_BOUND:
            undetermined[name] = AT_LIMIT[name]
    if "clearcoat" in (left_out or {}) and summary["clipped_pixels"] >= CLIP_MISS_MIN:
        undetermined["clearcoat"] = CLIPPED_COAT
    for name, reason in (unshown or {}).items():
        undetermined[name] = ADVICE[name]
        if name in parameters:  # fitted, but its value depends on the lobe left out
            parameters[name] = "ambiguous"
            notes.append(f"{name}: {reason}")
        else:
            notes.append(f"{name} left out: {reason}")
    if summary["informative"] < MIN_INFORMATIVE:
        notes.append(
            f"only {summary['informative']:.0%} of the pixels are neither clipped nor black: "
            + advice("", summary)
        )
    if why or unrefined:
        status = "poor_fit"
    elif undetermined or summary["informative"] < MIN_INFORMATIVE:
        status = "underdetermined"
    else:
        status = "ok"
    return {
        "status": status,
        "relative_rms": summary["relative_rms"],
        "noise_floor": floor,
        "worst": summary["worst"],
        "parameters": parameters,
        "undetermined": undetermined,
        "ambiguous_with": ambiguous_with,
        "notes": notes,
    }
