"""Where a flat swatch's photo pixels fall in its maps: the plane mapping that
lays a map on the sample (as OMATS2's ``prj`` mappings and ``forward.textures``
compute texture coordinates), and each pixel's footprint ``W`` in an n x n map
(the mean of its subpixel hits' bilinear weights)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sparse

from ..forward.scene import SAMPLE_ID, sample_shapes, scene_dict
from ..mat.material import Mapping, Transform

#: Subpixels per pixel side of a footprint: the deferred renderer's own 2 x 2,
#: so that the map's model of a pixel is the render's.
FOOTPRINT_SUBPIXELS = 2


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
    ``(row, sub, points)``, the index of the pixel among the masked ones (in
    ``np.nonzero`` order), of the subpixel in it, and the hit (n, 3), for
    the rays that hit."""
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
    return slot[hit], sub[hit], points[hit]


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


def footprints(sample, view, mask: np.ndarray, mapping: PlaneMapping, n: int) -> tuple[sparse.csr_matrix, tuple]:
    """``(W, subpixels)``: per masked pixel (rows, ``np.nonzero`` order),
    its footprint in an n x n map (columns, flat texels), the mean of its
    subpixel hits' bilinear weights; and per subpixel position its own
    bilinear weights (a row of zeros where its ray missed), whose mean is ``W``."""
    k = FOOTPRINT_SUBPIXELS
    row, sub, points = subpixel_points(sample, view, mask, k)
    texels, weights = bilinear_weights(mapping.uv(points), n)
    shape = (int(np.count_nonzero(mask)), n * n)
    subpixels = tuple(sparse.coo_matrix((weights[sub == s].ravel(), (np.repeat(row[sub == s], 4), texels[sub == s].ravel())),
                                        shape=shape).tocsr() for s in range(k * k))
    return (sum(subpixels) / k**2).tocsr(), subpixels


def footprint_matrix(sample, view, mask: np.ndarray, mapping: PlaneMapping, n: int) -> sparse.csr_matrix:
    """``W`` of :func:`footprints`."""
    return footprints(sample, view, mask, mapping, n)[0]
