"""Tests of the OMATS texture maps (forward/textures.py), their use by the
``omats2`` BSDF (maps, normal maps, opacity) and ``texture_properties``."""

import importlib

import numpy as np
import pytest

from bsdf_points import COLORS, INTERIOR

AXIS = {"x": 0, "y": 1, "z": 2}
#: Block sides in the order of an auto variant's letters (front, right, top),
#: as the axis each faces (OFML: z front, x right, y up), with the other axis
#: of its plane; written out here rather than taken from the module.
SIDE_PLANES = ((2, "xy"), (0, "yz"), (1, "xz"))
#: Linear RGB of the quadrants of the test image: top-left, top-right,
#: bottom-left, bottom-right; all distinct, so any flip or swap shows.
QUADRANT_CODES = {"tl": (255, 255, 255), "tr": (64, 64, 64), "bl": (255, 0, 0), "br": (0, 0, 255)}


@pytest.fixture(scope="module")
def tx(variant):
    """``forward.textures``, its plugin registered for the test variant."""
    import omats_fit.forward.textures

    return importlib.reload(omats_fit.forward.textures)


# ---- helpers ----


def _srgb_to_linear(code):
    c = np.asarray(code, dtype=float) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _write(path, array):
    """Write an image (uint8 PNG or float32 EXR), channels last."""
    import mitsuba as mi

    array = np.asarray(array)
    if array.ndim == 2:
        array = array[..., None]
    mi.Bitmap(array).write(str(path))
    return path


def _constant(path, value, size=4):
    value = np.atleast_1d(value)
    dtype = np.float32 if path.suffix == ".exr" else np.uint8
    return _write(path, np.tile(value.astype(dtype), (size, size, 1)))


def _quadrants(path, size=16):
    h = size // 2
    image = np.zeros((size, size, 3), dtype=np.uint8)
    image[:h, :h], image[:h, h:] = QUADRANT_CODES["tl"], QUADRANT_CODES["tr"]
    image[h:, :h], image[h:, h:] = QUADRANT_CODES["bl"], QUADRANT_CODES["br"]
    return _write(path, image)


def _quadrant_color(t):
    """Expected linear colour of the quadrant image at texture coordinates t
    (n, 2): OMATS UV space has v up, so v >= 0.5 is the image's top half."""
    t = np.mod(t, 1.0)
    right, top = t[:, 0] >= 0.5, t[:, 1] >= 0.5
    names = np.where(top, np.where(right, "tr", "tl"), np.where(right, "br", "bl"))
    return np.stack([_srgb_to_linear(QUADRANT_CODES[n]) for n in names])


def _texture(tx, path, **kwargs):
    import mitsuba as mi

    return mi.load_dict(tx.omats_map(path, **kwargs))


def _si(points, normals, uv=None):
    """Surface interactions at the given points with the given shading normals."""
    import drjit as dr
    import mitsuba as mi

    points = np.atleast_2d(np.asarray(points, dtype=np.float32))
    normals = np.atleast_2d(np.asarray(normals, dtype=np.float64))
    normals = np.broadcast_to(normals / np.linalg.norm(normals, axis=1, keepdims=True), points.shape)
    si = dr.zeros(mi.SurfaceInteraction3f, len(points))
    si.p = mi.Point3f(*points.T)
    n = mi.Vector3f(*normals.astype(np.float32).T)
    si.n = n
    si.sh_frame = mi.Frame3f(n)
    if uv is not None:
        si.uv = mi.Point2f(*np.asarray(uv, dtype=np.float32).T)
    return si


def _np(value):
    """Dr.Jit array -> NumPy, lanes first."""
    return np.array(value).T


def _uv(tex, si):
    """Texture coordinates and tangents, one row per lane (constant
    tangents come back as a single lane)."""
    t, du, dv = (_np(a) for a in tex.uv(si))
    return t, np.broadcast_to(du, (len(t), 3)), np.broadcast_to(dv, (len(t), 3))


def _random_hemisphere(rng, n):
    rows = rng.normal(size=(n, 3))
    rows[:, 2] = np.abs(rows[:, 2]) + 1e-3
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def _vectors(rows):
    import mitsuba as mi

    return mi.Vector3f(*np.asarray(rows, dtype=np.float32).T)


def _plugin_dict(params, **extra):
    import mitsuba as mi

    d = {"type": "omats2"}
    for name, value in params.items():
        d[name] = mi.ScalarColor3f(*value) if name in COLORS else float(value)
    return {**d, **extra}


def _eval(bsdf, si, wi, wo, ctx=None):
    import mitsuba as mi

    si.wi = _vectors(wi)
    value, pdf = bsdf.eval_pdf(mi.BSDFContext() if ctx is None else ctx, si, _vectors(wo))
    return _np(value), _np(pdf)


# ---- texture coordinates ----


@pytest.mark.parametrize("mapping, axes", [("prjx", (1, 2)), ("prjy", (0, 2)), ("prjz", (0, 1))])
def test_plane_mapping_uv(tx, tmp_path, mapping, axes):
    """prjx: u = y, v = z; prjy: u = x, v = z; prjz: u = x, v = y; the
    tangents are the unit axes."""
    tex = _texture(tx, _constant(tmp_path / "c.png", 128), mapping=mapping)
    points = np.array([[1.0, 2.0, 3.0], [-1.5, 0.25, -4.0]])
    uv, du, dv = _uv(tex, _si(points, [0.3, 0.4, 0.5]))
    np.testing.assert_allclose(uv, points[:, axes], atol=1e-6)
    np.testing.assert_allclose(du, np.tile(np.eye(3)[axes[0]], (2, 1)), atol=1e-7)
    np.testing.assert_allclose(dv, np.tile(np.eye(3)[axes[1]], (2, 1)), atol=1e-7)


def test_prj_mapping_uv(tx, tmp_path):
    """prj N: U and V of the plane mapping of N's largest component, made
    orthonormal to N. N = (0.6, 0, 0.8): U = (0.8, 0, -0.6), V = y."""
    path = _constant(tmp_path / "c.png", 128)
    p = [[1.0, 2.0, 3.0]]
    uv, du, dv = _uv(_texture(tx, path, mapping="prj", normal=(0.6, 0.0, 0.8)), _si(p, [0, 0, 1]))
    np.testing.assert_allclose(uv, [[-1.0, 2.0]], atol=1e-6)
    np.testing.assert_allclose(du, [[0.8, 0.0, -0.6]], atol=1e-6)
    np.testing.assert_allclose(dv, [[0.0, 1.0, 0.0]], atol=1e-6)
    # Axis-aligned (and not normalised) normals give the plane mappings.
    for normal, axes in [((0, 0, -1), (0, 1)), ((0, 2, 0), (0, 2)), ((3, 0, 0), (1, 2))]:
        uv, _, _ = _uv(_texture(tx, path, mapping="prj", normal=normal), _si(p, [0, 0, 1]))
        np.testing.assert_allclose(uv, [np.array(p[0])[list(axes)]], atol=1e-6)
    rng = np.random.default_rng(1)
    for n in rng.normal(size=(20, 3)):
        u, v = tx.plane_axes("prj", n)
        frame = np.stack([u, v, n / np.linalg.norm(n)])
        np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-12)


#: Normals and the block side (axis) they select: the largest |component|.
SIDE_NORMALS = [
    ((0, 0, 1), 2),
    ((0, 0, -1), 2),
    ((1, 0, 0), 0),
    ((-1, 0, 0), 0),
    ((0, 1, 0), 1),
    ((0, -1, 0), 1),
    ((0.3, -0.9, 0.2), 1),
    ((0.5, 0.1, -0.6), 2),
    ((-0.7, 0.6, 0.1), 0),
]


@pytest.mark.parametrize("auto_variant", ["xyx", "xzx", "xzz", "yyz", "xyz", "yyx", "yzx", "yzz"])
def test_block_mapping_uv(tx, tmp_path, auto_variant):
    """auto: the side is picked by the normal's largest |component|; its U
    axis is the variant's letter for that side (front, right, top), V the
    side's other axis, both positive on the opposite side too."""
    tex = _texture(tx, _constant(tmp_path / "c.png", 128), mapping="auto", variant=auto_variant)
    p = np.array([1.0, 2.0, 3.0])
    normals = [n for n, _ in SIDE_NORMALS]
    uv, du, dv = _uv(tex, _si(np.tile(p, (len(normals), 1)), normals))
    for k, (_, side) in enumerate(SIDE_NORMALS):
        letter_index, plane = next((i, plane) for i, (s, plane) in enumerate(SIDE_PLANES) if s == side)
        u_axis = AXIS[auto_variant[letter_index]]
        v_axis = AXIS[plane.replace(auto_variant[letter_index], "")]
        np.testing.assert_allclose(uv[k], [p[u_axis], p[v_axis]], atol=1e-6, err_msg=str(SIDE_NORMALS[k]))
        np.testing.assert_allclose(du[k], np.eye(3)[u_axis], atol=1e-7)
        np.testing.assert_allclose(dv[k], np.eye(3)[v_axis], atol=1e-7)


def test_block_mapping_literal_values(tx, tmp_path):
    """Two variants spelled out at p = (1, 2, 3) on the +z, +x and +y sides."""
    path = _constant(tmp_path / "c.png", 128)
    si = _si(np.tile([1.0, 2.0, 3.0], (3, 1)), [[0, 0, 1], [1, 0, 0], [0, 1, 0]])
    expected = {"xyx": [[1, 2], [2, 3], [1, 3]], "yzz": [[2, 1], [3, 2], [3, 1]]}
    for variant, uv in expected.items():
        np.testing.assert_allclose(_uv(_texture(tx, path, mapping="auto", variant=variant), si)[0], uv, atol=1e-6)


def test_import_mapping_undoes_mitsubas_v_flip(tx, tmp_path):
    """Mitsuba stores 1 - v of an OBJ; the map reads the file's v again."""
    tex = _texture(tx, _constant(tmp_path / "c.png", 128), mapping="import")
    uv, _, _ = _uv(tex, _si([[5.0, 5.0, 5.0]], [0, 0, 1], uv=[[0.2, 0.7]]))
    np.testing.assert_allclose(uv, [[0.2, 0.3]], atol=1e-6)


def test_to_object_moves_the_mapping_coordinates(tx, tmp_path):
    """A translation by minus the sample's centre makes the mapping relative
    to it; the ``Z_UP_TO_OFML`` axes turn a z-up rig's front (-y) into +z."""
    path = _constant(tmp_path / "c.png", 128)
    shift = np.eye(4)
    shift[:3, 3] = [-10.0, 0.0, 0.0]
    uv, _, _ = _uv(_texture(tx, path, mapping="prjz", to_object=shift), _si([[10.5, 0.25, 0.0]], [0, 0, 1]))
    np.testing.assert_allclose(uv, [[0.5, 0.25]], atol=1e-6)
    # A front face of a z-up rig (normal -y) is a front side of the block
    # (+z in OFML): xyx gives u = x, v = OFML y = world z, tangent world z.
    tex = _texture(tx, path, mapping="auto", variant="xyx", to_object=tx.Z_UP_TO_OFML)
    uv, du, dv = _uv(tex, _si([[0.5, -1.0, 0.25]], [0, -1, 0]))
    np.testing.assert_allclose(uv, [[0.5, 0.25]], atol=1e-6)
    np.testing.assert_allclose(du, [[1, 0, 0]], atol=1e-6)
    np.testing.assert_allclose(dv, [[0, 0, 1]], atol=1e-6)


def test_transformations_rotate_then_offset_then_scale(tx, tmp_path):
    """t = S (R uv + offset). At uv = (1, 0), rotate 90, offset (0.5, 0),
    scale (2, 3): R uv = (0, 1), + offset = (0.5, 1), scaled = (1, 3). Offset
    before rotation would give (0, 1.5) before scaling, (0, 4.5) after."""
    path = _constant(tmp_path / "c.png", 128)
    si = _si([[1.0, 0.0, 0.0]], [0, 0, 1])
    uv, _, _ = _uv(_texture(tx, path, mapping="prjz", rotate=90.0, offset=(0.5, 0.0)), si)
    np.testing.assert_allclose(uv, [[0.5, 1.0]], atol=1e-6)
    assert np.abs(uv - [[0.0, 1.5]]).max() > 0.4  # offset then rotation
    uv, du, dv = _uv(_texture(tx, path, mapping="prjz", rotate=90.0, offset=(0.5, 0.0), scale=(2.0, 3.0)), si)
    np.testing.assert_allclose(uv, [[1.0, 3.0]], atol=1e-6)
    assert np.abs(uv - [[0.0, 4.5]]).max() > 1.0
    # t_u = 2 (0.5 - y), t_v = 3 x: dp/dt_u = -y / 2, dp/dt_v = x / 3.
    np.testing.assert_allclose(du, [[0.0, -0.5, 0.0]], atol=1e-6)
    np.testing.assert_allclose(dv, [[1 / 3, 0.0, 0.0]], atol=1e-6)


def test_lookup_is_bilinear_repeating_and_srgb_decoded(tx, tmp_path):
    """A 2 x 1 image with codes (128, 255): texel centres at u = 0.25, 0.75;
    colour maps decode sRGB per texel before interpolating, grey maps do not."""
    import mitsuba as mi

    codes = np.array([[128, 255]], dtype=np.uint8)
    path = _write(tmp_path / "ramp.png", codes)
    u = np.array([0.25, 0.75, 0.5, 0.0, 1.25, -0.75, 3.5])
    si = _si(np.stack([u, np.full_like(u, 0.3), np.zeros_like(u)], axis=1), [0, 0, 1])
    lo, hi = _srgb_to_linear(128), 1.0
    expected = [lo, hi, (lo + hi) / 2, (lo + hi) / 2, lo, lo, (lo + hi) / 2]
    color = _np(_texture(tx, path, mapping="prjz").eval(si))
    np.testing.assert_allclose(color, np.tile(np.array(expected)[:, None], (1, 3)), atol=1e-5)
    grey = np.array(_texture(tx, path, kind="gray", mapping="prjz").eval_1(si))
    raw = np.array([128, 255, 191.5, 191.5, 128, 128, 191.5]) / 255
    np.testing.assert_allclose(grey, raw, atol=1e-5)
    with pytest.raises(RuntimeError, match="has no alpha channel"):
        mi.load_dict(tx.omats_map(path, kind="alpha"))


def test_invalid_properties_are_rejected(tx, tmp_path):
    import mitsuba as mi

    path = _constant(tmp_path / "c.png", 128)
    with pytest.raises(RuntimeError, match='"mapping" must be one of'):
        mi.load_dict(tx.omats_map(path, mapping="prjw"))
    with pytest.raises(RuntimeError, match="unknown auto variant 'xxx'"):
        mi.load_dict(tx.omats_map(path, mapping="auto", variant="xxx"))
    with pytest.raises(RuntimeError, match='needs "normal"'):
        mi.load_dict(tx.omats_map(path, mapping="prj"))
    with pytest.raises(RuntimeError, match="scale must be two finite, non-zero"):
        mi.load_dict(tx.omats_map(path, mapping="prjz", scale=(1.0, 0.0)))


# ---- rendering ----


def _top_view(shape, bsdf, *, res=32, spp=4):
    """An orthographic camera looking down -z at [-1, 1]^2 (image right = +x,
    up = +y), under a directional light of irradiance pi straight down, so
    a diffuse surface shows its albedo."""
    import mitsuba as mi

    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "prb", "max_depth": 2},
            "sensor": {
                "type": "orthographic",
                "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0]),
                "film": {"type": "hdrfilm", "width": res, "height": res, "pixel_format": "rgb", "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": spp},
            },
            "sample": {**shape, "bsdf": bsdf},
            "light": {"type": "directional", "direction": [0, 0, -1], "irradiance": {"type": "rgb", "value": np.pi}},
        }
    )
    image = np.array(mi.render(scene, spp=spp, seed=0), dtype=np.float64)
    # World coordinates of the pixel centres.
    c = -1.0 + (np.arange(res) + 0.5) * 2.0 / res
    x, y = np.meshgrid(c, -c)
    return image, x.ravel(), y.ravel()


def _assert_quadrants(image, t, margin=0.08):
    """Pixels whose texture coordinates t are clear of the quadrant edges
    show the quadrant's colour."""
    f = np.mod(t, 0.5)
    clear = np.all((f > margin) & (f < 0.5 - margin), axis=1)
    assert clear.sum() > 100
    np.testing.assert_allclose(image.reshape(-1, 3)[clear], _quadrant_color(t)[clear], atol=2e-3)


def test_plane_mapped_quadrants_render_in_place(tx, tmp_path):
    """prjz with scale 0.5 on the [-1, 1]^2 plane: t = (x, y) / 2, so the
    image appears once (wrapped at x = 0 and y = 0), each quadrant where t
    predicts it, with the quadrant's linear (sRGB-decoded) colour."""
    tex = tx.omats_map(_quadrants(tmp_path / "q.png"), mapping="prjz", scale=(0.5, 0.5))
    image, x, y = _top_view({"type": "rectangle"}, {"type": "diffuse", "reflectance": tex})
    _assert_quadrants(image, np.stack([x, y], axis=1) * 0.5)
    # Spelled out: the pixel at world (0.5, 0.5) has t = (0.25, 0.25): bottom-left, red.
    np.testing.assert_allclose(image[8, 24], [1.0, 0.0, 0.0], atol=2e-3)
    # (-0.5, 0.5): t = (-0.25, 0.25) = (0.75, 0.25): bottom-right, blue.
    np.testing.assert_allclose(image[8, 8], [0.0, 0.0, 1.0], atol=2e-3)


def test_imported_uvs_of_an_obj_render_in_place(tx, tmp_path):
    """A quad whose OBJ texture coordinates are u = (y + 1) / 2, v = (1 - x) / 2
    (the image turned by 90 degrees), with an offset of 0.5 in u."""
    obj = tmp_path / "quad.obj"
    obj.write_text(
        "v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\n"
        "vt 0 1\nvt 0 0\nvt 1 0\nvt 1 1\n"
        "vn 0 0 1\n"
        "f 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n"
    )
    tex = tx.omats_map(_quadrants(tmp_path / "q.png"), mapping="import", offset=(0.5, 0.0))
    image, x, y = _top_view({"type": "obj", "filename": str(obj)}, {"type": "diffuse", "reflectance": tex})
    _assert_quadrants(image, np.stack([(y + 1) / 2 + 0.5, (1 - x) / 2], axis=1))


def _sphere_scene(bsdf, *, res=24, spp=8, env=False, max_depth=2, shape=None):
    """A unit sphere (or ``shape``) seen from 5 m under a key and a rim light
    (and a constant environment if asked); prb with direct light only by default."""
    import mitsuba as mi

    def point(position, intensity):
        return {"type": "point", "position": position, "intensity": {"type": "rgb", "value": intensity}}

    d = {
        "type": "scene",
        "integrator": {"type": "prb", "max_depth": max_depth},
        "sensor": {
            "type": "perspective",
            "fov": 28,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, -5, 0.8], target=[0, 0, 0], up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": res, "height": res, "pixel_format": "rgb", "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": spp},
        },
        "sample": {**(shape or {"type": "sphere"}), "bsdf": bsdf},
        "key": point([3.0, -4.0, 2.5], 30.0),
        "rim": point([-3.0, 3.5, 1.0], 20.0),
    }
    if env:
        d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": 0.5}}
    return mi.load_dict(d)


def _render(scene, seed=0, spp=8):
    import mitsuba as mi

    return np.array(mi.render(scene, spp=spp, seed=seed), dtype=np.float64)


def test_flat_normal_maps_render_like_no_normal_map(tx, tmp_path):
    """The 8-bit flat colour (128, 128, 255) is exactly the unperturbed normal,
    for the base (block mapping) and the coat (prjz, whose tangent vanishes at
    the sphere's +-x points: the fallback frame is used there)."""
    flat = _constant(tmp_path / "flat.png", [128, 128, 255])
    plain = _render(_sphere_scene(_plugin_dict(INTERIOR)))
    maps = {
        "normal_map": tx.omats_map(flat, kind="normal", mapping="auto", variant="yzx"),
        "clearcoat_normal_map": tx.omats_map(flat, kind="normal", mapping="prjz"),
    }
    mapped = _render(_sphere_scene(_plugin_dict(INTERIOR, **maps)))
    assert plain.max() > 0.1
    assert np.abs(mapped - plain).max() < 1e-4
    tilted = _constant(tmp_path / "tilted.png", [200, 128, 220])
    bumped = _render(_sphere_scene(_plugin_dict(INTERIOR, normal_map=tx.omats_map(tilted, kind="normal", mapping="prjz"))))
    assert np.abs(bumped - plain).max() > 1e-2


def test_constant_maps_render_like_plain_values(tx, tmp_path):
    """A roughness map of constant 0.3 (float EXR) and a metallic map of
    constant code 102 (8-bit PNG, exactly 0.4) render as roughness 0.3 and
    metallic 0.4."""
    params = {**INTERIOR, "roughness": 0.3, "metallic": 0.4}
    plain = _render(_sphere_scene(_plugin_dict(params)))
    maps = {
        "roughness": tx.omats_map(_constant(tmp_path / "r.exr", 0.3), kind="gray", mapping="auto"),
        "metallic": tx.omats_map(_constant(tmp_path / "m.png", 102), kind="gray", mapping="prjx"),
    }
    mapped = _render(_sphere_scene(_plugin_dict(params, **maps)))
    assert plain.max() > 0.1
    assert np.abs(mapped - plain).max() < 1e-4


def test_opacity_blends_with_a_pass_through(tx, tmp_path):
    """A square facing the camera, under a constant environment: opacity 0
    shows only the environment, opacity 1 is the opaque material, and
    transparency 0.25 blends the two, 0.75 opaque + 0.25 environment (in
    expectation: the pass-through is picked at random)."""
    import mitsuba as mi

    params = {"base_color": (0.8, 0.3, 0.1), "roughness": 0.4}
    square = {"type": "rectangle", "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], 90)}

    def scene(**extra):
        return _sphere_scene(_plugin_dict(params, **extra), res=16, env=True, shape=square)

    opaque = _render(scene())
    background = _render(scene(opacity=tx.omats_map(_constant(tmp_path / "o0.png", 0), kind="gray", mapping="prjx")))
    np.testing.assert_allclose(background, 0.5, atol=1e-6)
    assert np.abs(opaque - background).max() > 0.1
    full = _render(scene(opacity=tx.omats_map(_constant(tmp_path / "o1.png", 255), kind="gray", mapping="prjx")))
    assert np.abs(full - opaque).max() < 1e-5
    blend_scene = scene(transparency=0.25)
    assert "sample.bsdf.transparency" in mi.traverse(blend_scene)
    blend = _render(blend_scene, spp=256)
    expected = 0.75 * _render(scene(), spp=256, seed=1) + 0.25 * background
    assert abs(blend.mean() - expected.mean()) < 0.005 * expected.mean()
    np.testing.assert_allclose(blend, expected, atol=0.1)  # per pixel: noise
    with pytest.raises(RuntimeError, match='give "opacity" \\(alpha\\) or "transparency"'):
        mi.load_dict(_plugin_dict(params, opacity=0.5, transparency=0.5))


# ---- normal maps in the BSDF ----


def _tilted(tx, tmp_path, **kwargs):
    path = _constant(tmp_path / "tilted.png", [200, 128, 220])
    return tx.omats_map(path, kind="normal", mapping="prjz", **kwargs)


#: The tangent-space normal of code (200, 128, 220): ((c - 128) / 127), normalised.
TILT = np.array([72.0, 0.0, 92.0]) / np.linalg.norm([72.0, 0.0, 92.0])


def test_normal_map_frame_follows_the_uv_transformation(tx, tmp_path):
    """prjz on a surface facing +z: the map's x tilts towards dp/dt_u and its
    y towards dp/dt_v. Rotating the UVs by 90 degrees makes them -y and +x;
    mirroring u or v flips that component alone."""
    import mitsuba as mi

    path = _constant(tmp_path / "xy.png", [200, 170, 220])
    x, y, z = np.array([72.0, 42.0, 92.0]) / np.linalg.norm([72.0, 42.0, 92.0])
    si = _si([[0.3, 0.2, 0.0]], [0, 0, 1])
    for kwargs, expected in [
        ({}, [x, y, z]),
        ({"rotate": 90.0}, [y, -x, z]),
        ({"scale": (-1.0, 1.0)}, [-x, y, z]),
        ({"scale": (1.0, -2.0)}, [x, -y, z]),
    ]:
        tex = mi.load_dict(tx.omats_map(path, kind="normal", mapping="prjz", **kwargs))
        np.testing.assert_allclose(_np(tex.eval_normal(si))[0], expected, atol=1e-5, err_msg=str(kwargs))


def test_normal_maps_rotate_the_whole_bsdf(tx, tmp_path):
    """With the same tilted map for the base and the coat, the BSDF equals the
    unmapped one with both directions expressed in the tilted frame."""
    import mitsuba as mi

    tilted = _tilted(tx, tmp_path)
    mapped = mi.load_dict(_plugin_dict(INTERIOR, normal_map=tilted, clearcoat_normal_map=tilted))
    plain = mi.load_dict(_plugin_dict(INTERIOR))
    rng = np.random.default_rng(2)
    wi, wo = _random_hemisphere(rng, 2000), _random_hemisphere(rng, 2000)
    frame = mi.Frame3f(mi.Vector3f(*TILT.tolist()))

    def to_tilted(v):
        return _np(frame.to_local(_vectors(v)))

    n = len(wi)
    value, pdf = _eval(mapped, _si(np.zeros((n, 3)), [0, 0, 1]), wi, wo)
    expected, expected_pdf = _eval(plain, _si(np.zeros((n, 3)), [0, 0, 1]), to_tilted(wi), to_tilted(wo))
    assert (value > 0).mean() > 0.3  # directions below the tilted frame give 0 in both
    np.testing.assert_allclose(value, expected, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(pdf, expected_pdf, rtol=1e-4, atol=1e-6)


def test_coat_ignores_the_normal_map_and_base_ignores_the_coat_map(tx, tmp_path):
    """f = coat + (1 - cw) base, cw = clearcoat (0.04 + 0.96 (1 - cos_i)^5):
    with a tilted normal map, the coat (f minus the weighted base) is that of
    the unmapped material; with clearcoat 0, a tilted coat map changes nothing."""
    import mitsuba as mi

    tilted = _tilted(tx, tmp_path)
    rng = np.random.default_rng(3)
    wi, wo = _random_hemisphere(rng, 2000), _random_hemisphere(rng, 2000)
    no_coat = {k: v for k, v in INTERIOR.items() if not k.startswith("clearcoat")}

    def f(params, **maps):
        si = _si(np.zeros((len(wi), 3)), [0, 0, 1])
        return _eval(mi.load_dict(_plugin_dict(params, **maps)), si, wi, wo)[0]

    cw = INTERIOR["clearcoat"] * (0.04 + 0.96 * (1 - wi[:, 2:]) ** 5)
    coat_mapped = f(INTERIOR, normal_map=tilted) - (1 - cw) * f(no_coat, normal_map=tilted)
    coat_plain = f(INTERIOR) - (1 - cw) * f(no_coat)
    assert np.abs(f(INTERIOR, normal_map=tilted) - f(INTERIOR)).max() > 1e-2
    np.testing.assert_allclose(coat_mapped, coat_plain, rtol=1e-4, atol=1e-6)
    zero_coat = {**INTERIOR, "clearcoat": 0.0}
    np.testing.assert_array_equal(f(zero_coat, clearcoat_normal_map=tilted), f(zero_coat))
    with pytest.raises(RuntimeError, match='"clearcoat_normal_map" was given without "clearcoat"'):
        mi.load_dict(_plugin_dict(no_coat, clearcoat_normal_map=tilted))
    with pytest.raises(RuntimeError, match='must be an "omats_map" texture of kind "normal"'):
        mi.load_dict(_plugin_dict(no_coat, normal_map={"type": "checkerboard"}))


def test_sample_weight_is_eval_over_pdf_with_maps(tx, tmp_path):
    """Sampling in tilted frames and through the null component: pdf and
    weight of each sample agree with eval_pdf; pass-throughs (-wi, weight 1)
    come with probability 1 - opacity."""
    import mitsuba as mi

    tilted = _tilted(tx, tmp_path)
    bsdf = mi.load_dict(
        _plugin_dict(INTERIOR, normal_map=tilted, clearcoat_normal_map=_tilted(tx, tmp_path, rotate=120.0), opacity=0.7)
    )
    n = 20000
    rng = np.random.default_rng(4)
    u = rng.random((3, n), dtype=np.float32)
    wi = np.tile([0.3, -0.2, np.sqrt(1 - 0.13)], (n, 1))
    si = _si(np.zeros((n, 3)), [0, 0, 1])
    si.wi = _vectors(wi)
    bs, weight = bsdf.sample(mi.BSDFContext(), si, mi.Float(u[0]), mi.Point2f(u[1], u[2]))
    weight, wo, pdf = _np(weight), _np(bs.wo), _np(bs.pdf)
    null = _np(bs.sampled_type) == int(mi.BSDFFlags.Null)
    assert abs(null.mean() - 0.3) < 0.02
    np.testing.assert_allclose(wo[null], -wi[null], atol=1e-6)
    np.testing.assert_allclose(weight[null], 1.0, atol=1e-6)
    np.testing.assert_allclose(pdf[null], 0.3, atol=1e-6)
    value, pdf_eval = _eval(bsdf, _si(np.zeros((n, 3)), [0, 0, 1]), wi, wo)
    ok = ~null & (pdf > 0)
    # The tilted frames send some samples below the surface: weight 0, pdf 0.
    assert ok.sum() > 0.5 * (~null).sum()
    assert (weight[~null & ~ok] == 0).all()
    np.testing.assert_allclose(pdf[ok], pdf_eval[ok], rtol=1e-4)
    np.testing.assert_allclose(weight[ok], value[ok] / pdf[ok, None], rtol=1e-4, atol=1e-7)


# ---- gradients ----


def test_textured_renders_and_gradients_are_finite(tx, tmp_path, image_and_gradients):
    """Every kind of map at once, with noisy content (steep normals too), under
    point lights and an environment: the image and its forward and reverse
    derivatives with respect to the plain parameters are finite and not all 0."""
    import mitsuba as mi

    rng = np.random.default_rng(5)

    def noise(*shape):
        return (rng.random((8, 8, *shape)) * 255).astype(np.uint8)

    normals = noise(3)
    normals[..., 2] = rng.integers(0, 256, (8, 8))  # some below the horizon
    maps = {
        "base_color": tx.omats_map(_write(tmp_path / "b.png", noise(3)), mapping="auto", variant="yzz"),
        "roughness": tx.omats_map(_write(tmp_path / "r.png", noise()), kind="gray", mapping="prjy"),
        "metallic": tx.omats_map(_write(tmp_path / "m.png", noise()), kind="gray", mapping="prj", normal=(1, 1, 1)),
        "normal_map": tx.omats_map(_write(tmp_path / "n.png", normals), kind="normal", mapping="prjz", rotate=30.0),
        "clearcoat_normal_map": tx.omats_map(tmp_path / "n.png", kind="normal", mapping="auto"),
        "opacity": tx.omats_map(_write(tmp_path / "o.png", noise()), kind="gray", mapping="prjx", scale=(3.0, 3.0)),
    }
    params = {k: v for k, v in INTERIOR.items() if k not in ("base_color", "roughness", "metallic")}
    scene = _sphere_scene(_plugin_dict(params, **maps), res=16, env=True)
    sp = mi.traverse(scene)
    keys = [f"sample.bsdf.{n}" for n in params]
    assert set(keys) <= set(sp.keys())
    image, tangent, grads = image_and_gradients(scene, sp, keys)
    assert np.isfinite(image).all()
    assert np.isfinite(tangent).all() and np.abs(tangent).max() > 0
    assert all(np.isfinite(g).all() for g in grads)
    assert any(np.abs(g).max() > 0 for g in grads)


def test_forward_gradients_with_maps_match_finite_differences(tx, tmp_path):
    """With normal maps (tilted frames) and a roughness map, forward-mode AD of
    the plain parameters agrees with central differences (common random
    numbers, point lights: each sample is smooth in the parameters)."""
    import drjit as dr
    import mitsuba as mi

    rng = np.random.default_rng(6)
    normals = np.stack([rng.integers(90, 166, (8, 8)), rng.integers(90, 166, (8, 8)), np.full((8, 8), 230)], axis=-1)
    maps = {
        "normal_map": tx.omats_map(_write(tmp_path / "n.png", normals.astype(np.uint8)), kind="normal", mapping="auto"),
        "clearcoat_normal_map": _tilted(tx, tmp_path, rotate=45.0),
        "roughness": tx.omats_map(_write(tmp_path / "r.png", rng.integers(40, 200, (8, 8), dtype=np.uint8)), kind="gray", mapping="prjz"),
    }
    params = {k: v for k, v in INTERIOR.items() if k != "roughness"}
    scene = _sphere_scene(_plugin_dict(params, **maps), res=16, spp=4)
    sp = mi.traverse(scene)
    seed, spp, h = 7, 4, 1e-3
    for name, tangent in [("base_color", (1.0, 0.5, 0.25)), ("clearcoat", 1.0), ("sheen_roughness", 1.0)]:
        key = f"sample.bsdf.{name}"
        point = np.array(params[name])
        value = sp[key]
        dr.enable_grad(value)
        sp.update()
        dr.set_grad(value, type(value)(*tangent) if name in COLORS else tangent)
        ad = np.array(scene.integrator().render_forward(scene, params=sp, seed=seed, spp=spp))
        dr.disable_grad(value)
        images = []
        for sign in (1, -1):
            shifted = point + sign * h * np.array(tangent)
            sp[key] = type(value)(*shifted.tolist()) if name in COLORS else float(shifted)
            sp.update()
            images.append(_render(scene, seed=seed, spp=spp))
        sp[key] = type(value)(*point.tolist()) if name in COLORS else float(point)
        sp.update()
        fd = (images[0] - images[1]) / (2 * h)
        assert np.linalg.norm(fd) > 0, name
        assert np.linalg.norm(ad - fd) <= 5e-3 * np.linalg.norm(fd), (name, np.linalg.norm(ad - fd) / np.linalg.norm(fd))


# ---- from a Material ----


def test_texture_properties_of_a_material(tx, tmp_path):
    """Maps become omats2 properties with the material's mapping and the
    transformation of their group (n* and clearcoat_* fall back); an RGBA
    base colour map gives opacity; the result loads and renders."""
    import mitsuba as mi

    from omats_fit.mat.material import Mapping, Material, TextureMap, Transform
    from omats_fit.render.scene_material import texture_properties

    rgba = np.full((4, 4, 4), 200, dtype=np.uint8)
    _write(tmp_path / "wood.png", rgba)
    _constant(tmp_path / "bumps.png", [128, 128, 255])
    _constant(tmp_path / "rough.jpg", 77)

    def resolve(name, types):
        return next(tmp_path / f"{name}.{t}" for t in types if (tmp_path / f"{name}.{t}").exists())

    m = Material(
        base_color_map=TextureMap(("png",), ("wood",)),
        normal_map=TextureMap(("png",), ("bumps",)),
        clearcoat_normal_map=TextureMap(("png",), ("bumps",)),
        roughness_map=TextureMap(("png", "jpg"), ("rough",)),
        clearcoat=0.5,
        mapping=Mapping("prj", vector=(0.0, 0.0, 1.0)),
        transform=Transform(rotate=30.0, offset=(0.1, 0.2), scale=(2.0, 2.0)),
        normal_transform=Transform(scale=(4.0, 4.0)),
        clearcoat_transform=Transform(rotate=0.0),
    )
    props = texture_properties(m, resolve)
    assert set(props) == {"base_color", "opacity", "roughness", "normal_map", "clearcoat_normal_map"}
    assert props["roughness"]["filename"].endswith("rough.jpg") and props["roughness"]["kind"] == "gray"
    assert props["base_color"]["kind"] == "color" and props["opacity"]["kind"] == "alpha"
    assert props["base_color"]["mapping"] == "prj" and props["base_color"]["normal"] == [0.0, 0.0, 1.0]
    nm, cc = props["normal_map"], props["clearcoat_normal_map"]
    assert (nm["rotate"], nm["offset_u"], nm["scale_u"]) == (30.0, 0.1, 4.0)
    assert (cc["rotate"], cc["offset_v"], cc["scale_v"]) == (0.0, 0.2, 2.0)
    # Without the coat lobe the coat map is left out (omats2 would refuse it).
    assert "clearcoat_normal_map" not in texture_properties(m, resolve, lobes=["core"])
    # An Opacity_Map replaces the alpha channel.
    _constant(tmp_path / "mask.png", 255)
    with_mask = texture_properties(m.replace(opacity_map=TextureMap(("png",), ("mask",))), resolve)
    assert with_mask["opacity"]["filename"].endswith("mask.png") and with_mask["opacity"]["kind"] == "gray"
    # No mapping given: block mapping.
    assert texture_properties(m.replace(mapping=None), resolve)["roughness"]["mapping"] == "auto"
    bsdf = mi.load_dict({"type": "omats2", "clearcoat": 0.5, **props})
    assert np.isfinite(_render(_sphere_scene(bsdf, res=8, spp=2))).all()
