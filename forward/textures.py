"""OMATS texture maps (spec section 3) as the Mitsuba texture plugin ``"omats_map"``.

An ``omats_map`` evaluates an image at texture coordinates that it computes
from the surface point by one of the OMATS mapping methods (plane mapping,
block mapping, or the mesh's own UVs), followed by the OMATS UV
transformations. It also gives the perturbed shading normal of a normal map
(:meth:`OmatsMapTexture.eval_normal`), with the tangent frame taken from the
mapping's U and V directions; the ``omats2`` BSDF uses it for its
``normal_map`` and ``clearcoat_normal_map`` properties.

Conventions
-----------
*Mapping coordinates.* Projections use ``p = to_object @ si.p`` and the
normal ``to_object @ si.sh_frame.n``. ``to_object`` defaults to the identity,
so by default the mapping works in world coordinates. The scene builder that
places the sample should pass the inverse of the sample's placement (at least
a translation by minus its centre), so that the texture sticks to the sample.
OFML models have y up and z towards the viewer; for a rig with z up and the
front facing -y, compose :data:`Z_UP_TO_OFML` into ``to_object`` to map the
rig's axes onto OFML's (world ``(x, y, z)`` becomes OFML ``(x, z, -y)``).
Coordinates are in metres: one texture repeat per metre before scaling.

*UV space.* ``(u, v)`` with the origin at the image's bottom-left corner, u
to the right, v up (spec figure 1); the image repeats in both directions.

*Plane mapping.* ``prjx``: u = y, v = z; ``prjy``: u = x, v = z; ``prjz``:
u = x, v = y (the plane's two axes in alphabetical order). ``prj`` with a
normal ``N``: the U and V axes are those of the plane mapping of N's
largest-magnitude component (ties: x before y before z), made orthonormal to N
by Gram-Schmidt (``U = normalize(a - (a.N) N)``, ``V = normalize(b - (b.N) N -
(b.U) U)``); so ``prj 0 0 1`` is ``prjz`` and ``prj 1 0 0`` is ``prjx``.

*Block mapping* (``auto`` with a variant, spec section 3.2 and figure 2, which
the text of the spec does not include). A point belongs to the side whose axis
is the largest-magnitude component of its normal (ties: x, then y, then z).
The variant gives the U axis of the front, right and top sides; in OFML's
y-up coordinates these are the sides facing +z, +x and +y, whose in-plane axes
are {x, y}, {y, z} and {x, z}: exactly the letters the 8 variants use (the first
letter is always x or y, the second y or z, the third x or z, and the 8
variants are all 2 x 2 x 2 combinations). V is the side's other axis. U and V
are the positive canonical axes, and the back, left and bottom sides use the
same axes as the front, right and top (seen from outside the block they are
mirrored, like a projection through the block). E.g. ``xyx``: front/back
u = x, v = y; right/left u = y, v = z; top/bottom u = x, v = z.

*Imported UVs* (``import``). The mesh's texture coordinates as stored in the
file: Mitsuba's OBJ loader stores ``1 - v`` (its images have their origin at
the top), so ``v = 1 - si.uv.y``.

*UV transformations* (spec section 3, in this order), applied to the
coordinates: rotation by ``rotate`` degrees counter-clockwise about the UV
origin, then translation by ``(offset_u, offset_v)``, then scaling by
``(scale_u, scale_v)``: ``t = S (R(rotate) uv + offset)``. A scale of 2
repeats the texture twice as often.

*Normal maps.* RGB encodes the tangent-space normal, with x along the
texture's +u direction, y along +v (the OpenGL convention: green points up in
the image) and z along the surface normal. 8-bit codes decode as
``(code - 128) / 127``, so the flat colour (128, 128, 255) is exactly the
unperturbed normal; other bit depths and float images as ``2 c - 1``. The
tangent is ``dp/dt_u`` (the surface direction of increasing transformed u,
so rotating or mirroring the UVs turns the bumps with the image) made
orthogonal to the shading normal; the bitangent is ``n x tangent``, flipped
to agree with ``dp/dt_v``.

Import this module only after a Mitsuba variant is set; :func:`forward.use_variant`
does both.
"""

from __future__ import annotations

import math
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

#: The mapping methods of spec section 3 by their ``.mat`` keys.
MAPPINGS: tuple[str, ...] = ("prjx", "prjy", "prjz", "prj", "auto", "import")

#: The 8 base variants of block mapping (spec section 3.2): U of front, right, top.
AUTO_VARIANTS: tuple[str, ...] = ("xyx", "xzx", "xzz", "yyz", "xyz", "yyx", "yzx", "yzz")

#: What an image holds, and so how it is decoded:
#: ``color``: sRGB-encoded RGB (a grey image gives grey RGB), decoded to linear;
#: ``gray``: one raw value per texel (roughness, metallic, opacity), an RGB
#: image giving its Rec. 709 luminance; ``normal``: a raw RGB normal map;
#: ``alpha``: the raw alpha channel of an RGBA image.
KINDS: tuple[str, ...] = ("color", "gray", "normal", "alpha")

#: Rigid transform from a rig with z up and its front towards -y to OFML model
#: axes (y up, z towards the front): world (x, y, z) -> OFML (x, z, -y).
Z_UP_TO_OFML: np.ndarray = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)

_AXIS = {"x": 0, "y": 1, "z": 2}
#: The in-plane (U, V) axes of the plane mappings, by projection axis.
_PLANE_AXES = {0: ("y", "z"), 1: ("x", "z"), 2: ("x", "y")}
_PLANE_MAPPINGS = {"prjx": 0, "prjy": 1, "prjz": 2}
#: Block sides in the variant's order (front, right, top) as the axis they face.
_VARIANT_SIDES = (2, 0, 1)

_LUMINANCE = (0.2126, 0.7152, 0.0722)


def _unit(axis: str) -> np.ndarray:
    e = np.zeros(3)
    e[_AXIS[axis]] = 1.0
    return e


def plane_axes(mapping: str, normal=None) -> tuple[np.ndarray, np.ndarray]:
    """The U and V axes of a plane mapping, in mapping coordinates.

    Parameters
    ----------
    mapping : {"prjx", "prjy", "prjz", "prj"}
        The plane mapping.
    normal : sequence of 3 float, optional
        The projection plane's normal, for ``prj`` (need not be normalised).

    Returns
    -------
    (ndarray of shape (3,), ndarray of shape (3,))
        Orthonormal U and V, both perpendicular to the plane's normal.
    """
    if mapping in _PLANE_MAPPINGS:
        a, b = _PLANE_AXES[_PLANE_MAPPINGS[mapping]]
        return _unit(a), _unit(b)
    if mapping != "prj":
        raise ValueError(f"plane_axes(): mapping {mapping!r} is not a plane mapping; expected one of prjx, prjy, prjz, prj")
    n = np.asarray(normal, dtype=float)
    if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0.0:
        raise ValueError(f"plane_axes(): prj needs a non-zero normal vector (x, y, z), got {normal!r}")
    n = n / np.linalg.norm(n)
    # argmax takes the first of equal magnitudes: x before y before z.
    a, b = (_unit(s) for s in _PLANE_AXES[int(np.argmax(np.abs(n)))])
    u = a - a.dot(n) * n
    u /= np.linalg.norm(u)
    v = b - b.dot(n) * n - b.dot(u) * u
    v /= np.linalg.norm(v)
    return u, v


def block_axes(variant: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The U and V axes of each block side for an ``auto`` variant.

    Parameters
    ----------
    variant : str
        One of :data:`AUTO_VARIANTS`.

    Returns
    -------
    dict
        ``{axis: (U, V)}`` for the sides facing ``axis`` (0 = x: right/left,
        1 = y: top/bottom, 2 = z: front/back), U and V canonical unit vectors.
    """
    if variant not in AUTO_VARIANTS:
        raise ValueError(f"block_axes(): unknown auto variant {variant!r}; expected one of {', '.join(AUTO_VARIANTS)}")
    axes = {}
    for side, letter in zip(_VARIANT_SIDES, variant):
        (other,) = set(_PLANE_AXES[side]) - {letter}
        axes[side] = (_unit(letter), _unit(other))
    return axes


def uv_transform(rotate: float = 0.0, offset=(0.0, 0.0), scale=(1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """The OMATS UV transformation as ``t = M uv + c``.

    Rotation by ``rotate`` degrees (counter-clockwise), then translation by
    ``offset``, then scaling by ``scale``: ``M = S R``, ``c = S offset``.

    Returns
    -------
    (ndarray of shape (2, 2), ndarray of shape (2,))
        ``M`` and ``c``.
    """
    scale = np.asarray(scale, dtype=float)
    if scale.shape != (2,) or np.any(scale == 0.0) or not np.all(np.isfinite(scale)):
        raise ValueError(f"uv_transform(): scale must be two finite, non-zero values (u, v), got {tuple(scale)!r}")
    w = math.radians(float(rotate))
    rotation = np.array([[math.cos(w), -math.sin(w)], [math.sin(w), math.cos(w)]])
    return np.diag(scale) @ rotation, scale * np.asarray(offset, dtype=float)


def load_image(path, kind: str) -> np.ndarray:
    """Read an image and decode it for ``kind`` (see :data:`KINDS`).

    Returns
    -------
    ndarray of shape (height, width, channels), float32
        3 channels for ``color`` and ``normal`` (a normal map decoded to
        [-1, 1]), 1 for ``gray`` and ``alpha``. Row 0 is the top of the image.
    """
    if kind not in KINDS:
        raise ValueError(f"load_image(): unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
    bitmap = mi.Bitmap(str(path))
    eight_bit = bitmap.component_format() == mi.Struct.Type.UInt8
    srgb = bitmap.srgb_gamma()
    # Keep the stored encoding: decoding is done below, per kind.
    raw = np.array(bitmap.convert(bitmap.pixel_format(), mi.Struct.Type.Float32, srgb), dtype=np.float32)
    if raw.ndim == 2:
        raw = raw[..., None]
    channels = raw.shape[-1]
    if channels not in (1, 2, 3, 4):
        raise ValueError(f"load_image(): {path}: unsupported pixel format {bitmap.pixel_format()}")
    has_alpha = channels in (2, 4)
    color = raw[..., :3] if channels >= 3 else np.repeat(raw[..., :1], 3, axis=-1)
    if kind == "alpha":
        if not has_alpha:
            raise ValueError(f"load_image(): {path} has no alpha channel")
        return np.ascontiguousarray(raw[..., -1:])
    if kind == "gray":
        grey = raw[..., :1] if channels < 3 else color @ np.array(_LUMINANCE, dtype=np.float32)[:, None]
        return np.ascontiguousarray(grey, dtype=np.float32)
    if kind == "color":
        if srgb:
            color = _srgb_to_linear(color)
        return np.ascontiguousarray(color, dtype=np.float32)
    if eight_bit:
        normal = (np.round(color * 255.0) - 128.0) / 127.0
    else:
        normal = 2.0 * color - 1.0
    return np.ascontiguousarray(np.clip(normal, -1.0, 1.0), dtype=np.float32)


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The sRGB EOTF (IEC 61966-2-1)."""
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _vector(v) -> mi.Vector3f:
    return mi.Vector3f(*(float(x) for x in v))


class OmatsMapTexture(mi.Texture):
    """An image with an OMATS mapping method and UV transformation.

    Parameters
    ----------
    filename : str
        The image (PNG, JPEG; anything ``mi.Bitmap`` reads).
    kind : str, default "color"
        ``color``, ``gray``, ``normal`` or ``alpha``, see :data:`KINDS`.
        ``eval`` of a ``normal`` map gives the decoded tangent-space normal.
    mapping : str, default "import"
        One of :data:`MAPPINGS`.
    normal : vector
        The projection plane's normal; ``prj`` only, and required there.
    variant : str, default "xyx"
        The block variant (:data:`AUTO_VARIANTS`); ``auto`` only.
    rotate : float, default 0
        Degrees, counter-clockwise.
    offset_u, offset_v : float, default 0
        The translation.
    scale_u, scale_v : float, default 1
        The scaling; non-zero (negative mirrors).
    to_object : transform, default identity
        World to mapping coordinates (see the module notes).

    Notes
    -----
    Lookups are bilinear with repeat wrapping, on decoded texels (sRGB is
    decoded before interpolating). The texture exposes no parameters to
    ``traverse``: its texels are data, not fitted.
    """

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        if "filename" not in props:
            raise ValueError('omats_map: "filename" is required')
        self.filename = str(props["filename"])
        self.kind = props.get("kind", "color")
        if self.kind not in KINDS:
            raise ValueError(f'omats_map: "kind" must be one of {", ".join(KINDS)}; got {self.kind!r}')
        self.mapping = props.get("mapping", "import")
        if self.mapping not in MAPPINGS:
            raise ValueError(f'omats_map: "mapping" must be one of {", ".join(MAPPINGS)}; got {self.mapping!r}')
        if self.mapping == "prj":
            if "normal" not in props:
                raise ValueError('omats_map: mapping "prj" needs "normal", the projection plane\'s normal vector')
            self.axes = plane_axes("prj", np.array(props["normal"]))
        elif self.mapping in _PLANE_MAPPINGS:
            self.axes = plane_axes(self.mapping)
        elif self.mapping == "auto":
            self.variant = props.get("variant", AUTO_VARIANTS[0])
            self.axes = block_axes(self.variant)
        for name, needed_by in (("normal", "prj"), ("variant", "auto")):
            if name in props and self.mapping != needed_by:
                raise ValueError(f'omats_map: "{name}" applies to mapping "{needed_by}" only, not {self.mapping!r}')

        self.matrix, self.shift = uv_transform(
            props.get("rotate", 0.0),
            (props.get("offset_u", 0.0), props.get("offset_v", 0.0)),
            (props.get("scale_u", 1.0), props.get("scale_v", 1.0)),
        )
        # dp/dt = [dp/du dp/dv] M^-1: the tangents of the transformed coordinates.
        self.inverse = np.linalg.inv(self.matrix)

        self.to_object = None
        if "to_object" in props:
            matrix = np.array(props["to_object"].matrix, dtype=float)
            if not np.allclose(matrix, np.eye(4)):
                self.to_object = mi.Transform4f(matrix)
                self.to_world = mi.Transform4f(np.linalg.inv(matrix))

        data = load_image(self.filename, self.kind)
        self.resolution = data.shape[:2]
        self._mean = data.reshape(-1, data.shape[-1]).mean(axis=0)
        # No hardware textures on CUDA: their interpolation weights have 8
        # bits, and the LLVM and CUDA variants should render alike.
        self._texture = mi.Texture2f(
            mi.TensorXf(data),
            use_accel=False,
            filter_mode=dr.FilterMode.Linear,
            wrap_mode=dr.WrapMode.Repeat,
        )

    # ---- Texture coordinates ----

    def mapping_uv(self, si: mi.SurfaceInteraction3f, active=True):
        """Untransformed UV of the mapping method, and its surface tangents.

        Returns
        -------
        (mi.Point2f, mi.Vector3f, mi.Vector3f)
            ``uv`` and the world-space ``dp/du``, ``dp/dv``.
        """
        if self.mapping == "import":
            # Mitsuba's OBJ loader stores 1 - v; undo it (and its tangent).
            return mi.Point2f(si.uv.x, 1.0 - si.uv.y), si.dp_du, -si.dp_dv
        p = mi.Point3f(si.p) if self.to_object is None else self.to_object @ si.p
        if self.mapping == "auto":
            n = si.sh_frame.n if self.to_object is None else self.to_object @ mi.Normal3f(si.sh_frame.n)
            a = dr.abs(n)
            side_x = (a.x >= a.y) & (a.x >= a.z)
            side_y = ~side_x & (a.y >= a.z)
            (ux, vx), (uy, vy), (uz, vz) = (self.axes[k] for k in range(3))
            u_axis = dr.select(side_x, _vector(ux), dr.select(side_y, _vector(uy), _vector(uz)))
            v_axis = dr.select(side_x, _vector(vx), dr.select(side_y, _vector(vy), _vector(vz)))
        else:
            u_axis, v_axis = (_vector(a) for a in self.axes)
        uv = mi.Point2f(dr.dot(p, u_axis), dr.dot(p, v_axis))
        if self.to_object is not None:
            u_axis, v_axis = self.to_world @ u_axis, self.to_world @ v_axis
        return uv, u_axis, v_axis

    def uv(self, si: mi.SurfaceInteraction3f, active=True):
        """Texture coordinates ``t = S (R uv + offset)`` and their tangents.

        Returns
        -------
        (mi.Point2f, mi.Vector3f, mi.Vector3f)
            ``t`` (OMATS UV space, v up) and the world-space ``dp/dt_u``, ``dp/dt_v``.
        """
        uv, du, dv = self.mapping_uv(si, active)
        # Python floats: a NumPy scalar would convert the Dr.Jit operand to NumPy.
        (m00, m01), (m10, m11) = self.matrix.tolist()
        c0, c1 = self.shift.tolist()
        t = mi.Point2f(m00 * uv.x + m01 * uv.y + c0, m10 * uv.x + m11 * uv.y + c1)
        (i00, i01), (i10, i11) = self.inverse.tolist()
        return t, du * i00 + dv * i10, du * i01 + dv * i11

    def _lookup(self, si, active):
        t, _, _ = self.uv(si, active)
        # Texture rows run from the top of the image; OMATS v runs up.
        return self._texture.eval(mi.Point2f(t.x, 1.0 - t.y), active)

    # ---- mi.Texture interface ----

    def eval(self, si, active=True):
        values = self._lookup(si, active)
        return mi.Color3f(*values) if len(values) == 3 else mi.Color3f(values[0])

    def eval_3(self, si, active=True):
        return self.eval(si, active)

    def eval_1(self, si, active=True):
        values = self._lookup(si, active)
        if len(values) == 1:
            return values[0]
        return sum(w * c for w, c in zip(_LUMINANCE, values))

    def mean(self):
        return float(self._mean[0] if len(self._mean) == 1 else np.dot(_LUMINANCE, self._mean))

    def is_spatially_varying(self):
        return True

    def eval_normal(self, si: mi.SurfaceInteraction3f, active=True) -> mi.Vector3f:
        """The shading normal perturbed by this normal map, in world space.

        Where ``dp/dt_u`` is parallel to the normal (a projection seen edge-on,
        e.g. ``prjz`` at a sphere's equator) any tangent is used: the map's
        tangential tilt is then meaningless but the result stays finite.
        """
        if self.kind != "normal":
            raise ValueError(f'omats_map {self.filename}: eval_normal() needs kind "normal", not {self.kind!r}')
        t, tu, tv = self.uv(si, active)
        x, y, z = self._texture.eval(mi.Point2f(t.x, 1.0 - t.y), active)
        # A normal below the horizon is not a valid map entry and would turn
        # the frame inside out.
        z = dr.maximum(z, 1e-3)
        n = si.sh_frame.n
        tangent = tu - n * dr.dot(n, tu)
        length2 = dr.squared_norm(tangent)
        ok = length2 > 1e-12 * dr.maximum(dr.squared_norm(tu), 1e-30)
        fallback, _ = mi.coordinate_system(n)
        s = dr.select(ok, tangent * dr.rsqrt(dr.maximum(length2, 1e-30)), fallback)
        b = dr.cross(n, s)
        b = dr.select(dr.dot(b, tv) < 0.0, -b, b)
        return dr.normalize(s * x + b * y + n * z)

    def to_string(self):
        return f'OmatsMapTexture[filename="{self.filename}", kind={self.kind}, mapping={self.mapping}]'


def omats_map(
    filename,
    *,
    kind: str = "color",
    mapping: str = "import",
    normal=None,
    variant: str | None = None,
    rotate: float | None = None,
    offset=None,
    scale=None,
    to_object=None,
) -> dict:
    """The ``omats_map`` plugin dict for ``mi.load_dict`` or a BSDF property.

    Parameters
    ----------
    filename : str or Path
        The image file.
    kind : str
        One of :data:`KINDS`.
    mapping : str
        One of :data:`MAPPINGS`.
    normal : sequence of 3 float, optional
        The plane normal for ``prj``.
    variant : str, optional
        The ``auto`` variant (default ``xyx``).
    rotate : float, optional
        Degrees.
    offset, scale : sequence of 2 float, optional
        (u, v).
    to_object : array_like of shape (4, 4), optional
        World to mapping coordinates (see the module notes).

    Returns
    -------
    dict
    """
    d = {"type": "omats_map", "filename": str(Path(filename)), "kind": kind, "mapping": mapping}
    if normal is not None:
        d["normal"] = [float(x) for x in normal]
    if variant is not None:
        d["variant"] = variant
    if rotate is not None:
        d["rotate"] = float(rotate)
    if offset is not None:
        d["offset_u"], d["offset_v"] = (float(x) for x in offset)
    if scale is not None:
        d["scale_u"], d["scale_v"] = (float(x) for x in scale)
    if to_object is not None:
        d["to_object"] = mi.ScalarTransform4f(np.asarray(to_object, dtype=float).tolist())
    return d


def has_alpha(path) -> bool:
    """Whether the image file has an alpha channel."""
    return mi.Bitmap(str(path)).has_alpha()


mi.register_texture("omats_map", lambda props: OmatsMapTexture(props))
