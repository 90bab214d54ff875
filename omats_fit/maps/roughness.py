"""The roughness map of a flat swatch, the base colour map held: each
pixel's render at :data:`ROUGHNESS_GRID`'s values (interpolated in log
roughness between them), a per-texel grid search for a start, then
Gauss-Newton over the footprints (a pixel sees ``W r``), drawn toward the
uniform roughness by a prior that decides the texels no highlight shows."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sparse
from scipy.sparse.linalg import cg

from .texels import CG_RTOL, views

#: Perceptual roughness values at which a roughness map's pixels are shaded
#: (a pixel's render between them interpolated in log roughness, where a
#: highlight's shape changes about evenly).
ROUGHNESS_GRID = tuple(float(v) for v in np.geomspace(0.05, 1.0, 12))
#: A texel's roughness is drawn toward the uniform value as by a prior of this
#: standard deviation (perceptual): it decides the texels no highlight shows.
ROUGHNESS_PRIOR_SD = 0.15
#: Gauss-Newton steps of the roughness map, and the largest change of a
#: texel in one step (the interpolated render's slope is piecewise).
ROUGHNESS_STEPS = 8
#: Ridge toward the start, relative to the median texel's information (as
#: :data:`RIDGE` for the base colour): it damps the texel-scale modes bilinear
#: footprints barely see, which Gauss-Newton on the nonlinear highlight otherwise
#: excites (a checkerboard next to the highlights' centres). 9-light laminate, 128 px
#: map: 0 gave 23.1 dB (4.4 % of texels off by over 0.1), 0.1 23.6 dB, 1 24.1 dB (3.1 %).
ROUGHNESS_RIDGE = 1.0
ROUGHNESS_MAX_STEP = 0.15
#: A pixel whose subpixels' roughness values span more than this is shaded per
#: subpixel (:meth:`RoughnessRows.effective`); others at their mean, which
#: differs from the subpixels' mean render by second order in the span.
MIXED_SPREAD = 0.01




@dataclass
class RoughnessRows:
    """One photo's rows of the roughness map: its footprints ``W``, per
    roughness of :data:`ROUGHNESS_GRID` the render's affine parts in the base
    colour ``A``, ``B`` (grid, pixels, 3; float32), the photo ``I``, ``usable``
    and its pixels' ``weight``."""

    W: sparse.csr_matrix
    A: np.ndarray
    B: np.ndarray
    I: np.ndarray
    usable: np.ndarray
    weight: float
    #: The weight the texels' uncertainty counts (what the maps leave of the
    #: photo, model error included); None: ``weight``.
    model_weight: float | None = None
    #: Per subpixel position its bilinear weights (:func:`.mapping.footprints`);
    #: empty: a pixel sees its footprint's mean roughness.
    subpixels: tuple = ()
    _hits: list | None = field(default=None, repr=False)

    def effective(self, roughness: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, dA, dB)`` (pixels, 3) of a roughness map (texels,): the
        mean over a pixel's subpixel hits of the render's parts at each one's
        roughness, and their slopes in it. Across a stripe's edge the photo
        shows the mean of a sharp and a broad highlight, not the highlight of
        the mean roughness (9-light laminate: the texels next to edges, 12 %
        of them, held the map at 24.0 dB, 26.6 dB without them)."""
        if not self.subpixels:
            return self.at(self.W @ roughness)
        if self._hits is None:  # per subpixel position, the pixels whose ray there hit the sample
            self._hits = [np.asarray(S.sum(axis=1)).ravel() > 0.5 for S in self.subpixels]
        at_mean = self.at(self.W @ roughness)
        values = [S @ roughness for S in self.subpixels]
        high = np.max([np.where(h, v, -np.inf) for v, h in zip(values, self._hits)], axis=0)
        low = np.min([np.where(h, v, np.inf) for v, h in zip(values, self._hits)], axis=0)
        # Where a pixel's subpixels see about one roughness the two agree to second order: only pixels
        # across an edge (or a steep slope) are shaded per subpixel.
        mixed = np.flatnonzero(high - low > MIXED_SPREAD)
        if mixed.size == 0:
            return at_mean
        total, count = [0.0] * 4, 0.0
        for v, hit in zip(values, self._hits):
            h = hit[mixed][:, None]
            for i, part in enumerate(self.at(v[mixed], mixed)):
                total[i] = total[i] + np.where(h, part, 0.0)
            count = count + h
        out = [a.copy() for a in at_mean]
        for o, t in zip(out, total):
            o[mixed] = t / np.maximum(count, 1.0)
        return tuple(out)

    def at(self, roughness: np.ndarray, pixels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, dA, dB)`` (pixels, 3) at each pixel's roughness (pixels,):
        interpolated between the grid's values, and their slopes; ``pixels``,
        which pixels ``roughness`` gives (default: all)."""
        grid = np.log(ROUGHNESS_GRID)
        t = np.log(np.clip(roughness, ROUGHNESS_GRID[0], ROUGHNESS_GRID[-1]))
        k = np.clip(np.searchsorted(grid, t) - 1, 0, len(grid) - 2)
        step = grid[k + 1] - grid[k]
        f = ((t - grid[k]) / step)[:, None]
        pixels = np.arange(roughness.size) if pixels is None else pixels
        a0, a1 = self.A[k, pixels], self.A[k + 1, pixels]
        b0, b1 = self.B[k, pixels], self.B[k + 1, pixels]
        per_unit = (1.0 / (np.exp(t) * step))[:, None]  # d t / d roughness over the segment's width
        return a0 + f * (a1 - a0), b0 + f * (b1 - b0), (a1 - a0) * per_unit, (b1 - b0) * per_unit


@dataclass
class RoughnessSolution:
    """The roughness map (texels,), per texel the photos' information on it
    (``sum w f'^2 W^2``, the inverse of its variance when neighbours are held;
    the prior left out), and the CG iterations."""

    roughness: np.ndarray
    information: np.ndarray
    iterations: int


def solve_roughness(photos: list[RoughnessRows], colour: np.ndarray, uniform: float, start: np.ndarray | None = None,
                    held: np.ndarray | None = None) -> RoughnessSolution:
    """Every texel's perceptual roughness, the base colour map ``colour``
    (texels, 3) held: Gauss-Newton on the pixels' residuals, a pixel seeing
    its footprint's roughness ``W r`` (the texels' bilinear mix), the render's
    slope from its values at :data:`ROUGHNESS_GRID`; regularised toward
    ``uniform`` by :data:`ROUGHNESS_PRIOR_SD`. ``held`` (texels,): texels kept
    at ``uniform`` (those whose branch the photos leave open)."""
    texels = photos[0].W.shape[1]
    r = np.full(texels, float(uniform)) if start is None else start.copy()
    prior = np.full(texels, 1.0 / ROUGHNESS_PRIOR_SD**2)
    if held is not None:
        r[held] = uniform
        prior[held] = 1e12  # far above any texel's information: the step leaves it where it is
    colour_at = {id(p.W): p.W @ colour for p in photos}
    anchor = r.copy()  # the start (the search's per-texel values), which the ridge draws toward
    iterations, information = 0, np.zeros(texels)
    for _ in range(ROUGHNESS_STEPS):
        normal, rhs, information = 0, 0, np.zeros(texels)
        for W, members in views(photos):
            weight, moment, counted = np.zeros(W.shape[0]), np.zeros(W.shape[0]), np.zeros(W.shape[0])
            for p in members:
                A, B, dA, dB = p.effective(r)
                c = colour_at[id(W)]
                slope = np.where(p.usable, dB + dA * c, 0.0)
                residual = np.where(p.usable, p.I - B - A * c, 0.0)
                weight += p.weight * np.sum(slope * slope, axis=1)
                moment += p.weight * np.sum(slope * residual, axis=1)
                counted += (p.weight if p.model_weight is None else p.model_weight) * np.sum(slope * slope, axis=1)
            normal = normal + W.T @ W.multiply(weight[:, None]).tocsr()
            rhs = rhs + W.T @ moment
            information = information + W.multiply(W).T @ counted
        normal = normal.tocsr()
        decisive = normal.diagonal()
        seen = decisive[decisive > 0]
        ridge = ROUGHNESS_RIDGE * (float(np.median(seen)) if seen.size else 0.0)
        system = (normal + sparse.diags(prior + ridge)).tocsr()
        b = rhs + prior * (uniform - r) + ridge * (anchor - r)
        inverse = 1.0 / (decisive + prior + ridge)
        count = [0]
        step, _ = cg(system, b, x0=b * inverse, rtol=CG_RTOL, maxiter=2000, M=sparse.diags(inverse),
                     callback=lambda _: count.__setitem__(0, count[0] + 1))
        iterations += count[0]
        r = np.clip(r + np.clip(step, -ROUGHNESS_MAX_STEP, ROUGHNESS_MAX_STEP), ROUGHNESS_GRID[0], ROUGHNESS_GRID[-1])
        if np.max(np.abs(step)) < 1e-3:
            break
    return RoughnessSolution(r, information, iterations)


#: A texel's roughness is ambiguous when a grid value this many steps or more
#: from its best one (another branch: a highlight's tail is dim both for a much
#: smoother and a much rougher texel) fits within :data:`AMBIGUOUS_COST` of it.
BRANCH_STEPS = 3
#: ... within this much of the cost (a chi-square: the photos' weights are
#: their noise's): 4, a 2-sigma difference.
AMBIGUOUS_COST = 4.0


@dataclass
class RoughnessStart:
    """:func:`search_roughness`'s answer: per texel the start (texels,) and
    whether the photos leave its branch open (``ambiguous``)."""

    roughness: np.ndarray
    ambiguous: np.ndarray


def search_roughness(photos: list[RoughnessRows], uniform: float) -> RoughnessStart:
    """A start for :func:`solve_roughness`: per texel the roughness of
    :data:`ROUGHNESS_GRID` whose render, with the texel's base colour solved
    in closed form at it (every pixel that touches the texel taken to see
    it alone), fits best, the prior's term added; refined by a parabola
    through its neighbours (in log roughness). A highlight's tail is dim
    both for a much smoother and a much rougher texel: Gauss-Newton from
    the uniform value would take the branch nearer to it. A texel whose best
    value on another branch (:data:`BRANCH_STEPS` away) fits within
    :data:`AMBIGUOUS_COST` of its best, the photos alone (no prior), is
    ``ambiguous``: the prior, not the photos, would choose."""
    texels = photos[0].W.shape[1]
    grid = np.asarray(ROUGHNESS_GRID)
    cost = np.zeros((grid.size, texels))
    for k in range(grid.size):
        upper, lower = np.zeros((texels, 3)), np.zeros((texels, 3))
        for p in photos:
            a = np.where(p.usable, p.A[k], 0.0)
            upper += p.W.T @ (p.weight * a * (p.I - p.B[k]))
            lower += p.W.T @ (p.weight * a * a)
        colour = np.clip(upper / np.maximum(lower, 1e-30), 0.0, 1.0)
        for p in photos:
            residual = np.where(p.usable, p.I - p.B[k] - p.A[k] * (p.W @ colour), 0.0)
            cost[k] += p.W.T @ (p.weight * np.sum(residual**2, axis=1))
    ambiguous = _other_branch_fits(cost)
    cost += ((grid - uniform) ** 2 / ROUGHNESS_PRIOR_SD**2)[:, None]
    best = np.argmin(cost, axis=0)
    inner = np.clip(best, 1, grid.size - 2)
    t = np.log(grid)
    c0, c1, c2 = (cost[inner + d, np.arange(texels)] for d in (-1, 0, 1))
    curvature = c0 - 2 * c1 + c2
    shift = np.where(curvature > 0, 0.5 * (c0 - c2) / np.where(curvature > 0, curvature, 1.0), 0.0)
    shift = np.where(best == inner, np.clip(shift, -1.0, 1.0), 0.0)
    step = t[inner + 1] - t[inner]
    return RoughnessStart(np.exp(t[best] + shift * step), ambiguous)


def _other_branch_fits(cost: np.ndarray) -> np.ndarray:
    """Per texel (columns of ``cost``, grid x texels), whether a grid value
    :data:`BRANCH_STEPS` or more from the best fits within :data:`AMBIGUOUS_COST`."""
    best = np.argmin(cost, axis=0)
    steps = np.abs(np.arange(cost.shape[0])[:, None] - best[None, :])
    other = np.where(steps >= BRANCH_STEPS, cost, np.inf).min(axis=0)
    return other - cost.min(axis=0) < AMBIGUOUS_COST


#: A texel jumps to another grid value (:func:`jump_roughness`) when that
#: lowers its cost, neighbours held, by more than this (a chi-square in the
#: photos' robust weights, which model error inflates: 9-light laminate, 4 made
#: texels away from edges jump, 30.8 -> 23.7 dB there; 100 left them, and the
#: edge texels went 18.7 -> 22.0 dB).
JUMP_COST = 100.0
#: Only texels whose present value differs from a neighbour's by more than
#: this are tried (the edges; in a smooth region the search's start was right).
JUMP_SPREAD = 0.05


def _neighbour_range(roughness: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per texel of a square map (flat), the least and the largest value of
    it and its four neighbours (the map repeats)."""
    n = int(round(np.sqrt(roughness.size)))
    r = roughness.reshape(n, n)
    low, high = r.copy(), r.copy()
    for axis in (0, 1):
        for shift in (1, -1):
            low, high = np.minimum(low, np.roll(r, shift, axis=axis)), np.maximum(high, np.roll(r, shift, axis=axis))
    return low.ravel(), high.ravel()


def jump_roughness(photos: list[RoughnessRows], colour: np.ndarray, roughness: np.ndarray, uniform: float,
                   held: np.ndarray | None = None) -> np.ndarray:
    """``roughness`` with each texel moved to the value of
    :data:`ROUGHNESS_GRID` that fits best *with its neighbours held at
    their values in* ``roughness`` (each pixel's subpixels seeing the
    texel's new value through their own bilinear weights), where that beats
    its present value by more than :data:`JUMP_COST`. The grid search takes
    every pixel that touches a texel to see it alone: next to a stripe's
    edge its pixels see both stripes, and it starts the texel between them,
    in a basin Gauss-Newton does not leave (9-light laminate: edge texels at
    18.7 dB; started from the truth, 40.9 dB). Tried: the texels that differ
    from a neighbour by over :data:`JUMP_SPREAD`, to values within a grid
    step of theirs and their neighbours'; ``held`` texels stay."""
    texels = roughness.size
    grid = np.asarray(ROUGHNESS_GRID)
    low, high = _neighbour_range(roughness)
    tried = high - low > JUMP_SPREAD
    if held is not None:
        tried &= ~held
    if not tried.any():
        return roughness
    candidates = [None, *grid]  # None: the present value
    cost = np.zeros((len(candidates), texels))
    shared = {}
    for p in photos:
        if id(p.W) not in shared:  # photos from one view share their footprints
            pairs = p.W.tocoo()
            keep = tried[pairs.col]
            pixel, texel = pairs.row[keep], pairs.col[keep]
            subpixels = p.subpixels or (p.W,)
            shared[id(p.W)] = (pixel, texel, pairs.data[keep], (p.W @ colour)[pixel],
                               [np.asarray(S[pixel, texel]).ravel() for S in subpixels] if p.subpixels else [np.ones(pixel.size)],
                               [(S @ roughness)[pixel] for S in subpixels],
                               [(np.asarray(S.sum(axis=1)).ravel()[pixel] > 0.5)[:, None] for S in subpixels])
        pixel, texel, footprint, colour_at, shares, values, hits = shared[id(p.W)]
        usable, observed = p.usable[pixel], p.I[pixel]
        count = np.maximum(sum(h.astype(float) for h in hits), 1.0)
        for i, value in enumerate(candidates):
            change = 0.0 if value is None else value - roughness[texel]
            total_A, total_B = 0.0, 0.0
            for share, v, hit in zip(shares, values, hits):
                A, B, _, _ = p.at(v + share * change, pixel)
                total_A, total_B = total_A + A * hit, total_B + B * hit
            residual = np.where(usable, observed - (total_B + total_A * colour_at) / count, 0.0)
            cost[i] += np.bincount(texel, weights=p.weight * footprint * np.sum(residual**2, axis=1), minlength=texels)
    present = np.clip(roughness, grid[0], grid[-1])
    cost[0] += (present - uniform) ** 2 / ROUGHNESS_PRIOR_SD**2
    cost[1:] += ((grid - uniform) ** 2 / ROUGHNESS_PRIOR_SD**2)[:, None]
    # A jump stays within the values around it (a grid step beyond them): at an edge the texel belongs to one of
    # the stripes; a jump beyond them would be to another branch the photos do not tell apart (four lights with
    # mirror points off the laminate: roughness map 15.5 -> 12.4 dB without this bound).
    step = grid[1] / grid[0]
    outside = (grid[:, None] < low[None, :] / step) | (grid[:, None] > high[None, :] * step)
    cost[1:][outside] = np.inf
    best = 1 + np.argmin(cost[1:], axis=0)
    jump = tried & (cost[best, np.arange(texels)] < cost[0] - JUMP_COST)
    return np.where(jump, grid[best - 1], roughness)
