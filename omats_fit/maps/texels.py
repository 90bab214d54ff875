"""Texels of a flat swatch's maps: the plane mapping that lays a map on the
sample, where each photo pixel falls in the map, and the base colour of every
texel in closed form.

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

from ..forward.scene import SAMPLE_ID, sample_shapes, scene_dict
from ..mat.material import Mapping, Transform

#: Subpixels per pixel side of a footprint: the deferred renderer's own 2 x 2,
#: so that the map's model of a pixel is the render's.
FOOTPRINT_SUBPIXELS = 2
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


@dataclass(frozen=True)
class PlaneMapping:
    """A plane mapping that lays one repeat of a map on the swatch: the
    plane's own square (side ``size`` metres) is UV ``[0, 1]^2``."""

    method: str  # prjx, prjy, prjz or prj (spec section 3.1)
    vector: tuple[float, float, float] | None  # the prj normal, OFML axes
    rotate: float  # degrees: the square's edges along U and V
    size: float
    center: tuple[float, float, float]

    @property
    def mapping(self) -> Mapping:
        return Mapping(self.method, vector=self.vector)

    @property
    def transform(self) -> Transform:
        half = self.size / 2
        return Transform(rotate=self.rotate, offset=(half, half), scale=(1.0 / self.size, 1.0 / self.size))

    def uv(self, points: np.ndarray) -> np.ndarray:
        """OMATS texture coordinates (u right, v up; spec figure 1) of world
        points (n, 3), as ``forward.textures`` computes them."""
        from ..forward.textures import Z_UP_TO_OFML, plane_axes, uv_transform

        local = (np.asarray(points, float) - self.center) @ Z_UP_TO_OFML[:3, :3].T
        u_axis, v_axis = plane_axes(self.method, self.vector)
        t = self.transform
        matrix, shift = uv_transform(t.rotate, t.offset, t.scale)
        return np.stack([local @ u_axis, local @ v_axis], axis=1) @ matrix.T + shift


def plane_mapping(sample) -> PlaneMapping:
    """The mapping of a ``plane`` sample: a plane projection along its normal
    (prjx, prjy or prjz where the normal is an OFML axis, else prj), rotated
    so that the square's edges run along U and V."""
    from ..forward.textures import Z_UP_TO_OFML, plane_axes

    rotation = Z_UP_TO_OFML[:3, :3]
    normal = rotation @ np.asarray(sample.normal, float)
    normal /= np.linalg.norm(normal)
    axis = int(np.argmax(np.abs(normal)))
    if np.isclose(abs(normal[axis]), 1.0, atol=1e-9):
        method, vector = "prj" + "xyz"[axis], None
    else:
        method, vector = "prj", tuple(float(round(v, 6)) for v in normal)
    u_axis, v_axis = plane_axes(method, vector)
    to_world = sample_shapes(sample, {})[SAMPLE_ID]["to_world"].matrix
    edge = rotation @ np.asarray(to_world, float)[:3, 0]  # the rectangle's local x edge
    angle = np.degrees(np.arctan2(edge @ v_axis, edge @ u_axis))
    rotate = float(round(-angle, 6)) % 360.0
    return PlaneMapping(method, vector, rotate, float(sample.size), tuple(float(c) for c in sample.center))


def subpixel_points(sample, view, mask: np.ndarray, k: int = FOOTPRINT_SUBPIXELS) -> tuple[np.ndarray, np.ndarray]:
    """Where rays through k x k stratified positions of each masked pixel of
    ``view``'s window hit the sample (as the deferred renderer places them):
    ``(row, points)``, the index of the pixel among the masked ones (in
    ``np.nonzero`` order) and the hit (n, 3), for the rays that hit."""
    import mitsuba as mi

    scene = mi.load_dict(scene_dict(sample, view.camera, (), {"bsdf": {"type": "diffuse"}}, crop=view.crop))
    sensor = scene.sensors()[0]
    width, height = (int(v) for v in sensor.film().crop_size())
    pixels = np.flatnonzero(mask)
    slot = np.repeat(np.arange(pixels.size), k * k)
    sub = np.tile(np.arange(k * k), pixels.size)
    x = (pixels[slot] % width + (sub % k + 0.5) / k) / width
    y = (pixels[slot] // width + (sub // k + 0.5) / k) / height
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(mi.Float(x), mi.Float(y)), mi.Point2f(0.5, 0.5), True)
    si = scene.ray_intersect(ray)
    hit = np.array(si.is_valid(), bool)
    points = np.array(si.p, np.float64).T
    return slot[hit], points[hit]


def bilinear_weights(uv: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The texels (flat, row 0 at the top) and weights of a bilinear,
    repeating lookup of an n x n map at ``uv`` (n, 2): ``(texels, weights)``,
    each (n_points, 4). Texel centres lie at ``(i + 0.5) / n``, as Dr.Jit's
    textures place them."""
    x = uv[:, 0] * n - 0.5
    y = (1.0 - uv[:, 1]) * n - 0.5  # rows run down the image, v up
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    texels, weights = [], []
    for dy, wy in ((0, 1.0 - fy), (1, fy)):
        for dx, wx in ((0, 1.0 - fx), (1, fx)):
            row, col = (y0.astype(np.int64) + dy) % n, (x0.astype(np.int64) + dx) % n
            texels.append(row * n + col)
            weights.append(wy * wx)
    return np.stack(texels, axis=1), np.stack(weights, axis=1)


def footprint_matrix(sample, view, mask: np.ndarray, mapping: PlaneMapping, n: int) -> sparse.csr_matrix:
    """``W``: per masked pixel (rows, ``np.nonzero`` order), its footprint in
    an n x n map (columns, flat texels): the mean of its subpixel hits'
    bilinear weights."""
    k = FOOTPRINT_SUBPIXELS
    row, points = subpixel_points(sample, view, mask, k)
    texels, weights = bilinear_weights(mapping.uv(points), n)
    rows = np.repeat(row, 4)
    matrix = sparse.coo_matrix((weights.ravel() / k**2, (rows, texels.ravel())), shape=(int(np.count_nonzero(mask)), n * n))
    return matrix.tocsr()  # duplicates summed


@dataclass
class PhotoRows:
    """One photo's rows of the per-texel problem: its footprints ``W``, the
    render's affine parts ``A`` and ``B`` (pixels, 3; the exposure gain
    included), the photo ``I``, ``usable`` (pixels, 3; False where clipped or
    black: only a bound) and the weight of its pixels (1 / noise variance)."""

    W: sparse.csr_matrix
    A: np.ndarray
    B: np.ndarray
    I: np.ndarray
    usable: np.ndarray
    weight: float


@dataclass
class TexelSolution:
    """The map (texels, 3) in linear colour, per texel and channel the
    weight of its normal equation's diagonal (``sum w A^2 W^2``, the inverse
    of its variance when neighbours are held), the footprint weight of
    usable and of censored pixels, and the CG iterations."""

    colour: np.ndarray
    diagonal: np.ndarray
    seen: np.ndarray
    censored: np.ndarray
    iterations: int


def solve_texels(photos: list[PhotoRows], n: int, prior: np.ndarray, start: np.ndarray | None = None) -> TexelSolution:
    """The least-squares base colour of every texel, per channel, with the
    uniform ``prior`` (linear, 3) only where no usable pixel reaches;
    ``start`` (texels, 3), a map near the solution (the previous alternation's),
    where the conjugate gradients start."""
    views = _views(photos)
    colour, diagonal, iterations = np.zeros((n * n, 3)), np.zeros((n * n, 3)), 0
    for c in range(3):
        normal, rhs = _normal_equations(views, c, lambda p: p.I[:, c] - p.B[:, c])
        diagonal[:, c] = normal.diagonal()
        colour[:, c], its = _ridge_solve(normal, rhs, prior[c], None if start is None else start[:, c])
        iterations += its
    footprint = sum(np.asarray(p.W.sum(axis=0)).ravel() for p in photos) / len(photos)
    seen = sum(p.W.T @ p.usable.all(axis=1).astype(float) for p in photos) / len(photos)
    return TexelSolution(colour, diagonal, seen, footprint - seen, iterations)


def _views(photos: list[PhotoRows]) -> list[tuple[sparse.csr_matrix, list[PhotoRows]]]:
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
    normal, rhs = _normal_equations(_views(photos), 1, lambda p: noise[id(p)])
    error, _ = _ridge_solve(normal, rhs, 0.0)
    seen = solution.seen >= SEEN_WEIGHT
    if not seen.any():
        return 1.0
    return float(max(np.mean(error[seen] ** 2 * solution.diagonal[seen, 1]), 1.0))


def residual_sd(photo: PhotoRows, colour: np.ndarray) -> float:
    """The RMS of a photo's usable residuals against the map's render."""
    r = photo.I - photo.B - photo.A * (photo.W @ colour)
    return float(np.sqrt(np.mean(r[photo.usable] ** 2))) if photo.usable.any() else 0.0


#: The most unseen texels filled by one sparse direct solve (about 0.7 s for
#: 39 000, 4 s for 156 000 on one core: its cost grows faster than their number);
#: more are filled at half resolution, then interpolated.
MAX_FILLED_DIRECTLY = 65536


def fill_unseen(image: np.ndarray, unseen: np.ndarray) -> np.ndarray:
    """``image`` (n, n, channels) with the ``unseen`` texels inpainted from
    the seen ones: the biharmonic fill (``Δ²x = 0`` in the holes, which
    continues the seen texels' values and gradients smoothly), on the torus,
    as the map repeats."""
    if not unseen.any() or unseen.all():
        return image
    if np.count_nonzero(unseen) > MAX_FILLED_DIRECTLY and all(m % 2 == 0 for m in unseen.shape):
        coarse, coarse_unseen = _halve(image, unseen)
        return np.where(unseen[..., None], _double(fill_unseen(coarse, coarse_unseen)), image)
    from scipy.sparse.linalg import splu

    laplacian = _periodic_laplacian(*unseen.shape)
    biharmonic = (laplacian @ laplacian).tocsr()
    holes, known = np.flatnonzero(unseen), np.flatnonzero(~unseen)
    rows = biharmonic[holes]
    flat = image.reshape(-1, image.shape[-1]).astype(np.float64)
    filled = flat.copy()
    filled[holes] = splu(rows[:, holes].tocsc()).solve(-(rows[:, known] @ flat[known]))
    return np.clip(filled.reshape(image.shape), 0.0, 1.0)


def _periodic_laplacian(rows: int, cols: int) -> sparse.csr_matrix:
    """The 5-point Laplacian of a rows x cols grid that wraps around."""

    def ring(m: int) -> sparse.csr_matrix:
        step = sparse.diags([np.ones(m - 1), np.ones(m - 1)], [-1, 1], shape=(m, m), format="csr")
        wrap = sparse.csr_matrix((np.ones(2), ([0, m - 1], [m - 1, 0])), shape=(m, m))
        return step + wrap - 2.0 * sparse.identity(m, format="csr")

    return (sparse.kron(ring(rows), sparse.identity(cols)) + sparse.kron(sparse.identity(rows), ring(cols))).tocsr()


def _halve(image: np.ndarray, unseen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """2 x 2 blocks: the mean of their seen texels, unseen where none is."""
    r, c = unseen.shape
    seen = (~unseen).astype(float).reshape(r // 2, 2, c // 2, 2)
    total = (image.reshape(r // 2, 2, c // 2, 2, -1) * seen[..., None]).sum(axis=(1, 3))
    count = seen.sum(axis=(1, 3))
    return total / np.maximum(count, 1.0)[..., None], count == 0


def _double(image: np.ndarray) -> np.ndarray:
    """Twice the resolution, bilinear and periodic (texel centres kept)."""
    out = image
    for axis in (0, 1):
        before, after = np.roll(out, 1, axis=axis), np.roll(out, -1, axis=axis)
        even, odd = 0.75 * out + 0.25 * before, 0.75 * out + 0.25 * after
        out = np.stack([even, odd], axis=axis + 1).reshape(*out.shape[:axis], -1, *out.shape[axis + 1 :])
    return out


def make_tileable(image: np.ndarray) -> np.ndarray:
    """A map that repeats without seams: the image cross-faded with its
    copies shifted by half a period along u, v and both, with separable
    weights ``s(x) s(y)`` (``s = sin^2``, 1 at the centre, 0 at the edges).
    Each copy weighs 0 along its own seams, so none shows; the cost is some
    loss of contrast where copies mix (a quarter of the way in)."""
    n_rows, n_cols = image.shape[:2]
    sy = np.sin(np.pi * (np.arange(n_rows) + 0.5) / n_rows) ** 2
    sx = np.sin(np.pi * (np.arange(n_cols) + 0.5) / n_cols) ** 2
    wx, wy = sx[None, :, None], sy[:, None, None]
    shift_x, shift_y = np.roll(image, n_cols // 2, axis=1), np.roll(image, n_rows // 2, axis=0)
    both = np.roll(shift_x, n_rows // 2, axis=0)
    return wy * wx * image + wy * (1 - wx) * shift_x + (1 - wy) * wx * shift_y + (1 - wy) * (1 - wx) * both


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

    def at(self, roughness: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, dA, dB)`` (pixels, 3) at each pixel's roughness (pixels,):
        interpolated between the grid's values, and their slopes."""
        grid = np.log(ROUGHNESS_GRID)
        t = np.log(np.clip(roughness, ROUGHNESS_GRID[0], ROUGHNESS_GRID[-1]))
        k = np.clip(np.searchsorted(grid, t) - 1, 0, len(grid) - 2)
        step = grid[k + 1] - grid[k]
        f = ((t - grid[k]) / step)[:, None]
        pixels = np.arange(roughness.size)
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
        for W, members in _views(photos):
            weight, moment, counted = np.zeros(W.shape[0]), np.zeros(W.shape[0]), np.zeros(W.shape[0])
            rp = W @ r
            for p in members:
                A, B, dA, dB = p.at(rp)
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
