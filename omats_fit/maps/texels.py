"""The base colour of every texel of a flat swatch's map, in closed form, and
its uncertainty.

With every other parameter fixed, each channel of a pixel's render is affine
in the base colour (``render = B + A c``, :mod:`._search`). A texture is looked
up bilinearly at each of a pixel's subpixel hits, so a pixel's colour is
``sum_t W[p, t] c_t``, with ``W`` the pixel's footprint in the map: the mean
over its k x k subpixels of their bilinear weights. The map is then the
weighted linear least squares ``min sum_p w_p (I_p - B_p - A_p (W c)_p)^2``
per channel (``A`` is taken constant over a pixel: true of the diffuse part,
which is what the base colour scales). Its normal equations are sparse (a
texel couples to its neighbours only) and solved by conjugate gradients.
Photos from one view share ``W``: their weights are summed per pixel before
``Wᵀ D W`` is formed, once per view and channel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sparse
from scipy.sparse.linalg import cg

#: Ridge towards the uniform colour, relative to a seen texel's typical
#: weight (the median diagonal). Where photos see a texel well it moves it by
#: about this fraction of its difference from the uniform colour; it damps the
#: modes bilinear footprints barely see (a texel-scale checkerboard, texels at
#: the edge of the view), which noise excited. 512 px oak, one solve (green):
#: 1e-6 gave 38.5 dB on seen texels (a few edge texels off by up to 0.74),
#: noise gain 9.4, 1300 CG steps for the noise draw; 1e-3: 51.1 dB, gain 2.1,
#: 100 steps; 1e-2: 49.5 dB (the bias shows).
RIDGE = 1e-3
#: Conjugate-gradient tolerance (relative residual of the normal equations).
CG_RTOL = 1e-5
#: A texel is seen when unclipped pixels cover at least this fraction of one
#: pixel's footprint on it (over all photos).
SEEN_WEIGHT = 0.1


@dataclass
class PhotoRows:
    """One photo's rows of the per-texel problem: its footprints ``W``, the
    render's affine parts ``A`` and ``B`` (pixels, 3; the exposure gain
    included), the photo ``I``, ``usable`` (pixels, 3; False where clipped or
    black, or seen at a grazing angle: only a bound, or no texel's) and the
    weight of its pixels (1 / noise variance)."""

    W: sparse.csr_matrix
    A: np.ndarray
    B: np.ndarray
    I: np.ndarray
    usable: np.ndarray
    weight: float
    grazing: np.ndarray | None = None  # (pixels,): seen too obliquely for the map (not usable)


@dataclass
class TexelSolution:
    """The map (texels, 3) in linear colour, per texel and channel the
    weight of its normal equation's diagonal (``sum w A^2 W^2``, the inverse
    of its variance when neighbours are held), the footprint weight of
    usable and of censored pixels (those seen at a grazing angle among
    them, ``grazing``), and the CG iterations."""

    colour: np.ndarray
    diagonal: np.ndarray
    seen: np.ndarray
    censored: np.ndarray
    iterations: int
    grazing: np.ndarray | None = None


def solve_texels(photos: list[PhotoRows], n: int, prior: np.ndarray, start: np.ndarray | None = None) -> TexelSolution:
    """The least-squares base colour of every texel, per channel, with the
    uniform ``prior`` (linear, 3) only where no usable pixel reaches;
    ``start`` (texels, 3), a map near the solution (the previous alternation's),
    where the conjugate gradients start."""
    grouped = views(photos)
    colour, diagonal, iterations = np.zeros((n * n, 3)), np.zeros((n * n, 3)), 0
    for c in range(3):
        normal, rhs = _normal_equations(grouped, c, lambda p: p.I[:, c] - p.B[:, c])
        diagonal[:, c] = normal.diagonal()
        colour[:, c], its = _ridge_solve(normal, rhs, prior[c], None if start is None else start[:, c])
        iterations += its
    footprint = sum(np.asarray(p.W.sum(axis=0)).ravel() for p in photos) / len(photos)
    seen = sum(p.W.T @ p.usable.all(axis=1).astype(float) for p in photos) / len(photos)
    grazing = sum(p.W.T @ (np.zeros(p.W.shape[0]) if p.grazing is None else p.grazing.astype(float)) for p in photos) / len(photos)
    return TexelSolution(colour, diagonal, seen, footprint - seen, iterations, grazing)


def views(photos: list[PhotoRows]) -> list[tuple[sparse.csr_matrix, list[PhotoRows]]]:
    """The photos grouped by footprint matrix (one per view: photos from one
    camera under other lights share it): ``(W, photos)``."""
    groups: dict[int, tuple[sparse.csr_matrix, list[PhotoRows]]] = {}
    for p in photos:
        groups.setdefault(id(p.W), (p.W, []))[1].append(p)
    return list(groups.values())


def _normal_equations(views, channel: int, target) -> tuple[sparse.csr_matrix, np.ndarray]:
    """``(Σ Wᵀ diag(w a²) W, Σ Wᵀ (w a y))`` of one channel, ``a`` a photo's
    slope where usable (0 elsewhere), ``y = target(photo)``: the photos of a
    view summed per pixel first, so that each view costs one sparse product."""
    normal, rhs = 0, 0
    for W, members in views:
        weight, moment = np.zeros(W.shape[0]), np.zeros(W.shape[0])
        for p in members:
            a = np.where(p.usable[:, channel], p.A[:, channel], 0.0)
            weight += p.weight * a * a
            moment += p.weight * a * target(p)
        normal = normal + W.T @ W.multiply(weight[:, None]).tocsr()
        rhs = rhs + W.T @ moment
    return normal.tocsr(), rhs


def _ridge_solve(normal: sparse.csr_matrix, rhs: np.ndarray, prior: float, start: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """``(normal + r I) x = rhs + r prior`` by Jacobi-preconditioned CG,
    started from ``start``, else from the diagonal solution; ``r`` =
    :data:`RIDGE` times the median seen diagonal."""
    d = normal.diagonal()
    ridge = RIDGE * float(np.median(d[d > 0])) if np.any(d > 0) else 1.0
    system = (normal + sparse.identity(normal.shape[0], format="csr") * ridge).tocsr()
    b = rhs + ridge * prior
    inverse = 1.0 / (d + ridge)
    count = [0]

    def step(_):
        count[0] += 1

    x0 = b * inverse if start is None else start
    x, info = cg(system, b, x0=x0, rtol=CG_RTOL, maxiter=2000, M=sparse.diags(inverse), callback=step)
    return x, count[0]


def noise_gain(photos: list[PhotoRows], solution: TexelSolution, n: int, seed: int = 0) -> float:
    """How much the joint solve amplifies noise over what ``1 / diagonal``
    says (neighbouring texels share pixels, and bilinear footprints trade
    against each other): the mean of ``e_t^2 * diagonal_t`` over seen texels,
    where ``e`` is the solve of one draw of unit-weighted noise (green
    channel). Its square root scales the per-texel standard errors."""
    rng = np.random.default_rng(seed)
    noise = {id(p): rng.standard_normal(p.W.shape[0]) / np.sqrt(p.weight) for p in photos}  # each pixel's variance 1 / w
    normal, rhs = _normal_equations(views(photos), 1, lambda p: noise[id(p)])
    error, _ = _ridge_solve(normal, rhs, 0.0)
    seen = solution.seen >= SEEN_WEIGHT
    if not seen.any():
        return 1.0
    return float(max(np.mean(error[seen] ** 2 * solution.diagonal[seen, 1]), 1.0))


def residual_sd(photo: PhotoRows, colour: np.ndarray) -> float:
    """The RMS of a photo's usable residuals against the map's render."""
    r = photo.I - photo.B - photo.A * (photo.W @ colour)
    return float(np.sqrt(np.mean(r[photo.usable] ** 2))) if photo.usable.any() else 0.0



def photo_sandwich_variance(photos: list[PhotoRows], solution: TexelSolution) -> np.ndarray:
    """Per texel and channel, the variance of its colour from the photos'
    disagreement: the sandwich estimator clustered by photo, taken on the
    diagonal (``sum_k g_k^2 / D^2 * K / (K - 1)``, ``g_k`` photo k's share of
    the normal equations' residual). Unlike ``1 / D`` it holds where a photo's
    errors are correlated over a texel (8-bit quantisation of smooth shading
    is a slow sawtooth, not independent noise) or are model error; with one
    photo it is not defined (zeros)."""
    k = len(photos)
    total = np.zeros_like(solution.diagonal)
    if k < 2:
        return total
    for p in photos:
        r = np.where(p.usable, p.I - p.B - p.A * (p.W @ solution.colour), 0.0)
        total += (p.W.T @ (p.weight * p.A * r)) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(solution.diagonal > 0, total / solution.diagonal**2 * k / (k - 1), 0.0)
