"""Where a sample's photo pixels fall in its maps: the plane mapping that
lays a map on the sample (as OMATS2's ``prj`` mappings and ``forward.textures``
compute texture coordinates), and each pixel's footprint ``W`` in an n x n map
(the mean of its subpixel hits' bilinear weights).

A flat swatch is mapped along its normal (:func:`plane_mapping`); any other
sample along the first camera's view (:func:`view_mapping`): the map is then
the sample as that camera sees it, drawn onto the surface by a parallel
projection, which every OFML application can draw. Surface the projection
meets at a grazing angle gets texels stretched over a long stretch of it
(1 / cos of the angle), and a projection paints a sample's back with its
front's texels: pixels whose surface turns more than :data:`GRAZING_DEGREES`
from the projection's axis (or away from it) are left out of the map's solve."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sparse

from ..forward.scene import SAMPLE_ID, sample_shapes, scene_dict
from ..mat.material import Mapping, Transform

#: Subpixels per pixel side of a footprint: the deferred renderer's own 2 x 2,
#: so that the map's model of a pixel is the render's.
FOOTPRINT_SUBPIXELS = 2
#: Pixels whose surface normal is further than this from the projection's
#: axis (the mean over their subpixel hits) do not enter the map: there a
#: texel covers over 3.2 times its area of surface, and the pixel's colour
#: hangs on its normal (on a mesh, interpolated) and on the silhouette.
GRAZING_DEGREES = 72.0
#: The view mapping's square is the sample's projected extent, widened by
#: this fraction: a bilinear lookup at its edge must not wrap to the other side.
EXTENT_MARGIN = 0.04


@dataclass(frozen=True)
class PlaneMapping:
    """A plane mapping that lays one repeat of a map on the sample: a square
    of the projection plane (side ``size`` metres; a swatch's own) is UV ``[0, 1]^2``."""

    method: str  # prjx, prjy, prjz or prj (spec section 3.1)
    vector: tuple[float, float, float] | None  # the prj normal, OFML axes
    rotate: float  # degrees: the square's edges along U and V
    size: float
    center: tuple[float, float, float]
    #: The view mapping's own offset and scale (its square need not be centred
    #: on the sample's centre, and it may mirror v); None: a swatch's.
    offset: tuple[float, float] | None = None
    scale: tuple[float, float] | None = None
    #: World direction towards the viewer the projection runs along (the
    #: view mapping's), for the grazing test; None: a flat swatch, every pixel faces it.
    axis: tuple[float, float, float] | None = None

    @property
    def mapping(self) -> Mapping:
        return Mapping(self.method, vector=self.vector)

    @property
    def transform(self) -> Transform:
        half = self.size / 2
        return Transform(rotate=self.rotate, offset=self.offset or (half, half),
                         scale=self.scale or (1.0 / self.size, 1.0 / self.size))

    def uv(self, points: np.ndarray) -> np.ndarray:
        """OMATS texture coordinates (u right, v up; spec figure 1) of world
        points (n, 3), as ``forward.textures`` computes them."""
        from ..forward.textures import Z_UP_TO_OFML, plane_axes, uv_transform

        local = (np.asarray(points, float) - self.center) @ Z_UP_TO_OFML[:3, :3].T
        u_axis, v_axis = plane_axes(self.method, self.vector)
        t = self.transform
        matrix, shift = uv_transform(t.rotate, t.offset, t.scale)
        return np.stack([local @ u_axis, local @ v_axis], axis=1) @ matrix.T + shift


def sample_mapping(capture) -> PlaneMapping:
    """The mapping ``--maps`` lays its maps on ``capture``'s sample with: a
    swatch's :func:`plane_mapping`, any other sample's :func:`view_mapping`
    along the first photo's camera."""
    if capture.sample.shape == "plane":
        return plane_mapping(capture.sample)
    camera = capture.photos[0].camera if capture.photos else capture.camera
    return view_mapping(capture.sample, camera)


def _as_written(x: float) -> float:
    """``x`` as a ``.mat`` file keeps it (``mat.writer``: 4 decimals, fewer
    above 10): the fit maps with the numbers the file will hold."""
    magnitude = int(np.floor(np.log10(abs(x)))) if x else 0
    return float(round(x, 4 - max(magnitude, 0)))


def _projection(world_normal, digits: int = 6) -> tuple[str, tuple | None, np.ndarray, np.ndarray]:
    """``(method, vector, U, V)`` of the plane projection along a world
    direction: prjx, prjy or prjz where it is an OFML axis, else prj; U and V
    (OFML axes) as ``forward.textures`` takes them."""
    from ..forward.textures import Z_UP_TO_OFML, plane_axes

    normal = Z_UP_TO_OFML[:3, :3] @ np.asarray(world_normal, float)
    normal /= np.linalg.norm(normal)
    axis = int(np.argmax(np.abs(normal)))
    if np.isclose(abs(normal[axis]), 1.0, atol=1e-9):
        method, vector = "prj" + "xyz"[axis], None
    else:
        method, vector = "prj", tuple(float(round(v, digits)) for v in normal)
    u_axis, v_axis = plane_axes(method, vector)
    return method, vector, u_axis, v_axis


def plane_mapping(sample) -> PlaneMapping:
    """The mapping of a ``plane`` sample: a plane projection along its normal
    (prjx, prjy or prjz where the normal is an OFML axis, else prj), rotated
    so that the square's edges run along U and V."""
    from ..forward.textures import Z_UP_TO_OFML

    rotation = Z_UP_TO_OFML[:3, :3]
    method, vector, u_axis, v_axis = _projection(sample.normal)
    to_world = sample_shapes(sample, {})[SAMPLE_ID]["to_world"].matrix
    edge = rotation @ np.asarray(to_world, float)[:3, 0]  # the rectangle's local x edge
    angle = np.degrees(np.arctan2(edge @ v_axis, edge @ u_axis))
    rotate = float(round(-angle, 6)) % 360.0
    return PlaneMapping(method, vector, rotate, float(sample.size), tuple(float(c) for c in sample.center))


def view_mapping(sample, camera) -> PlaneMapping:
    """A plane projection along ``camera``'s view axis whose square is the
    sample's projected extent (widened by :data:`EXTENT_MARGIN`), turned and,
    where the projection's U and V are mirrored against the image, flipped in
    v, so that the map shows the sample as the camera does: u to the image's
    right, v up."""
    from ..forward.textures import Z_UP_TO_OFML

    forward = np.asarray(camera.target, float) - np.asarray(camera.position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(camera.up, float))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    method, vector, u_axis, v_axis = _projection(-forward, digits=4)
    to_ofml = Z_UP_TO_OFML[:3, :3]
    u_world, v_world = to_ofml.T @ u_axis, to_ofml.T @ v_axis
    angle = np.arctan2(right @ v_world, right @ u_world)
    # Rotating (p.U, p.V) by -angle gives (p.right, p.w), w = right turned a quarter in the plane: +-up.
    w = -np.sin(angle) * u_world + np.cos(angle) * v_world
    flip = 1.0 if w @ up > 0 else -1.0
    points = extent_points(sample) - np.asarray(sample.center, float)
    a, b = points @ right, points @ up
    scale = np.floor(1e4 / (max(np.ptp(a), np.ptp(b)) * (1.0 + EXTENT_MARGIN))) / 1e4  # as written, the square no smaller
    size = 1.0 / scale
    middle_a, middle_b = (a.max() + a.min()) / 2, (b.max() + b.min()) / 2
    return PlaneMapping(method, vector, _as_written(float(-np.degrees(angle)) % 360.0), size,
                        tuple(float(c) for c in sample.center),
                        offset=(_as_written(size / 2 - middle_a), _as_written(flip * (size / 2 - middle_b))),
                        scale=(float(scale), float(flip * scale)), axis=tuple(float(c) for c in -forward))


def extent_points(sample) -> np.ndarray:
    """World points (n, 3) whose projection onto any line spans the
    sample's (within 0.1 %, which :data:`EXTENT_MARGIN` covers): 4096 points
    spread over a sphere, a cylinder's end circles, a mesh's or cube's vertices."""
    c = np.asarray(sample.center, float)
    if sample.shape == "sphere":
        # A Fibonacci lattice: evenly spread, so that no direction's extreme is missed by more than 0.1 %.
        k = np.arange(4096) + 0.5
        z, phi = 1 - 2 * k / k.size, np.pi * (1 + 5**0.5) * k
        r = np.sqrt(1 - z**2)
        return c + float(sample.radius) * np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    if sample.shape == "cylinder":
        angles = np.linspace(0.0, 2 * np.pi, 1024, endpoint=False)
        ring = float(sample.radius) * np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        h = np.array([0.0, 0.0, sample.height / 2])
        return np.concatenate([c + ring + h, c + ring - h])
    import mitsuba as mi

    shape = mi.load_dict(sample_shapes(sample, {"bsdf": {"type": "diffuse"}})[SAMPLE_ID])
    return np.array(shape.vertex_positions_buffer(), np.float64).reshape(-1, 3)


def subpixel_points(sample, view, mask: np.ndarray, k: int = FOOTPRINT_SUBPIXELS) -> tuple[np.ndarray, ...]:
    """Where rays through k x k stratified positions of each masked pixel of
    ``view``'s window hit the sample (as the deferred renderer places them):
    ``(row, sub, points, normals)``, the index of the pixel among the masked
    ones (in ``np.nonzero`` order), of the subpixel in it, the hit and its
    shading normal (n, 3), for the rays that hit."""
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
    points, normals = np.array(si.p, np.float64).T, np.array(si.sh_frame.n, np.float64).T
    return slot[hit], sub[hit], points[hit], normals[hit]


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


def footprints(sample, view, mask: np.ndarray, mapping: PlaneMapping, n: int) -> tuple[sparse.csr_matrix, tuple, np.ndarray]:
    """``(W, subpixels, grazing)``: per masked pixel (rows, ``np.nonzero``
    order), its footprint in an n x n map (columns, flat texels), the mean of
    its subpixel hits' bilinear weights; per subpixel position its own
    bilinear weights (a row of zeros where its ray missed), whose mean is
    ``W``; and per pixel whether its surface meets the projection further
    than :data:`GRAZING_DEGREES` from its axis (or faces away from it)."""
    k = FOOTPRINT_SUBPIXELS
    row, sub, points, normals = subpixel_points(sample, view, mask, k)
    texels, weights = bilinear_weights(mapping.uv(points), n)
    shape = (int(np.count_nonzero(mask)), n * n)
    subpixels = tuple(sparse.coo_matrix((weights[sub == s].ravel(), (np.repeat(row[sub == s], 4), texels[sub == s].ravel())),
                                        shape=shape).tocsr() for s in range(k * k))
    grazing = np.zeros(shape[0], bool)
    if mapping.axis is not None:
        hits = np.bincount(row, minlength=shape[0])
        facing = np.bincount(row, normals @ np.asarray(mapping.axis, float), minlength=shape[0]) / np.maximum(hits, 1)
        grazing = (hits > 0) & (facing < np.cos(np.radians(GRAZING_DEGREES)))
    return (sum(subpixels) / k**2).tocsr(), subpixels, grazing


def footprint_matrix(sample, view, mask: np.ndarray, mapping: PlaneMapping, n: int) -> sparse.csr_matrix:
    """``W`` of :func:`footprints`."""
    return footprints(sample, view, mask, mapping, n)[0]
