"""The pixel budget: a deterministic, stratified subset of the photos' pixels
for the phases that do not need them all.

Large or many photos carry more pixels than a handful of parameters need.
The search and the solver then use a subset of at most a budget of pixels,
the same share of every photo, chosen evenly along each photo's brightness
order, so highlights, body and grazing parts keep their share. The final
loss, the verdict and the report use every pixel.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from ..capture.targets import Target
from ..forward.deferred import DELTA_LIGHTS

#: Pixels the grid search compares: enough to rank the basins (the round
#: trips' error tables came out the same at 3,000 as at 6,000, which took
#: twice the search's time) ...
SEARCH_PIXELS = 3_000
#: ... unless they would make more lanes (pixel x light direction) than this:
#: a pixel under an environment is SEARCH_LIGHT_SAMPLES lanes, one under a
#: point light one; but never fewer than MIN_SEARCH_PIXELS pixels.
SEARCH_LANES, MIN_SEARCH_PIXELS = 9_000, 1_000
#: Pixels the local solve compares.
SOLVE_PIXELS = 50_000
#: Directions per pixel of area and environment lights in the search (the
#: solve and the report use the renderer's default): the search ranks about
#: 200 points, each shaded twice, and under an environment a pixel is as many
#: lanes as it has directions. At 32 a coated rough metal under the
#: environment (round-trip seed 7) ranked a plain dielectric first, and its
#: coat gained under 1 %: it was left out.
SEARCH_LIGHT_SAMPLES = 64


def quadrature_lights(target: Target) -> int:
    """How many of the photo's lights need a quadrature (area, constant and
    environment lights; point-like ones are exact with one sample)."""
    return sum(light.type not in DELTA_LIGHTS for light in target.view.lights)


def search_pixels(targets: Sequence[Target]) -> int:
    """The search's pixel budget for these photos' lights."""
    per_pixel = np.mean([len(t.view.lights) + (SEARCH_LIGHT_SAMPLES - 1) * quadrature_lights(t) for t in targets])
    return int(np.clip(SEARCH_LANES / max(per_pixel, 1.0), MIN_SEARCH_PIXELS, SEARCH_PIXELS))


def subsample(targets: Sequence[Target], budget: int) -> list[Target]:
    """``targets`` with the weight of all but about ``budget`` pixels set to 0
    (unchanged when they hold no more)."""
    counts = [int(np.count_nonzero(t.weight)) for t in targets]
    total = sum(counts)
    if total <= budget:
        return list(targets)
    share = budget / total
    out = []
    for t, n in zip(targets, counts):
        ys, xs = np.nonzero(t.weight)
        order = np.argsort(t.image[ys, xs].mean(axis=1), kind="stable")
        keep = order[np.unique(np.linspace(0, n - 1, max(int(round(n * share)), 1)).round().astype(int))]
        weight = np.zeros_like(t.weight)
        weight[ys[keep], xs[keep]] = t.weight[ys[keep], xs[keep]]
        out.append(replace(t, weight=weight))
    return out
