"""glTF and MaterialX export (omats_fit.export, ``omats-fit export``).

No Khronos validator runs offline, so :func:`validate_gltf` checks the rules
of the glTF 2.0 specification that an exporter can break: accessor bounds,
buffer views, alignment, indices, unit normals and tangents, extension
declarations, factor ranges.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pygltflib
import pytest

from omats_fit import export_gltf, export_mtlx, read_material
from omats_fit.common.color import luminance, srgb_to_linear

ROOT = Path(__file__).resolve().parents[1]
MATERIALS = ROOT / "examples" / "materials"
LACQUER = ROOT / "examples" / "red_lacquer" / "truth.mat"
BLENDER_PYTHON = ROOT / "benchmarks" / "independent" / ".venv-bpy" / "bin" / "python"  # setup_blender.sh

_COMPONENTS = {5120: ("b", 1), 5121: ("B", 1), 5122: ("h", 2), 5123: ("H", 2), 5125: ("I", 4), 5126: ("f", 4)}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _linear(rgb) -> list[float]:
    return [float(c) for c in srgb_to_linear(np.array(rgb, dtype=float))]


def accessor_data(gltf: pygltflib.GLTF2, blob: bytes, index: int) -> np.ndarray:
    a = gltf.accessors[index]
    view = gltf.bufferViews[a.bufferView]
    code, size = _COMPONENTS[a.componentType]
    start = (view.byteOffset or 0) + (a.byteOffset or 0)
    n = a.count * _WIDTH[a.type]
    return np.frombuffer(blob, dtype=np.dtype(code).newbyteorder("<"), count=n, offset=start).reshape(a.count, -1)


def validate_gltf(gltf: pygltflib.GLTF2, blob: bytes) -> None:
    """Assert the validator's rules that matter for this exporter."""
    assert gltf.asset.version == "2.0"
    assert sum(b.byteLength for b in gltf.buffers) == len(blob) == gltf.buffers[0].byteLength
    for view in gltf.bufferViews:
        assert (view.byteOffset or 0) % 4 == 0 and (view.byteOffset or 0) + view.byteLength <= len(blob)
    for i, a in enumerate(gltf.accessors):
        view = gltf.bufferViews[a.bufferView]
        size = _COMPONENTS[a.componentType][1]
        assert ((view.byteOffset or 0) + (a.byteOffset or 0)) % size == 0, "accessor not aligned to its component"
        assert (a.byteOffset or 0) + a.count * size * _WIDTH[a.type] <= view.byteLength, "accessor overruns its view"
        assert np.all(np.isfinite(accessor_data(gltf, blob, i)))
    for mesh in gltf.meshes:
        for prim in mesh.primitives:
            attrs = prim.attributes
            position = gltf.accessors[attrs.POSITION]
            data = accessor_data(gltf, blob, attrs.POSITION)
            # POSITION must have min and max, and they must be the data's.
            np.testing.assert_allclose(position.min, data.min(0), rtol=0, atol=1e-7)
            np.testing.assert_allclose(position.max, data.max(0), rtol=0, atol=1e-7)
            count = position.count
            for name in ("NORMAL", "TANGENT", "TEXCOORD_0", "TEXCOORD_1", "TEXCOORD_2", "TEXCOORD_3"):
                if getattr(attrs, name, None) is not None:
                    assert gltf.accessors[getattr(attrs, name)].count == count
            normals = accessor_data(gltf, blob, attrs.NORMAL)
            np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
            if attrs.TANGENT is not None:
                tangent = accessor_data(gltf, blob, attrs.TANGENT)
                np.testing.assert_allclose(np.linalg.norm(tangent[:, :3], axis=1), 1.0, atol=1e-5)
                assert np.all(np.abs(np.abs(tangent[:, 3]) - 1.0) == 0.0)
                assert np.max(np.abs((tangent[:, :3] * normals).sum(1))) < 1e-4
            indices = accessor_data(gltf, blob, prim.indices)
            assert gltf.bufferViews[gltf.accessors[prim.indices].bufferView].target == pygltflib.ELEMENT_ARRAY_BUFFER
            assert indices.min() >= 0 and indices.max() < count and indices.size % 3 == 0
            triangles = data[indices.reshape(-1, 3)]
            area = np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1)
            assert area.min() > 0.0, "degenerate triangle"
            # Counter-clockwise seen from outside: the face normal points away from the centre.
            face_normal = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
            assert np.all((face_normal * triangles.mean(1)).sum(1) > 0.0)
    used = set(gltf.extensionsUsed or [])
    found = set()
    for m in gltf.materials:
        found |= set(m.extensions or {})
        pbr = m.pbrMetallicRoughness
        assert all(0.0 <= c <= 1.0 for c in pbr.baseColorFactor)
        assert 0.0 <= pbr.metallicFactor <= 1.0 and 0.0 <= pbr.roughnessFactor <= 1.0
        assert all(0.0 <= c <= 1.0 for c in m.emissiveFactor)
        for name, ext in (m.extensions or {}).items():
            for key, value in ext.items():
                if key.endswith("Factor") and key != "thicknessFactor":
                    values = value if isinstance(value, list) else [value]
                    assert all(0.0 <= v <= 1.0 for v in values), (name, key, value)
        for info in _texture_infos(m):
            assert 0 <= info["index"] < len(gltf.textures)
            assert getattr(gltf.meshes[0].primitives[0].attributes, f"TEXCOORD_{info.get('texCoord', 0)}", None) is not None
            found |= set(info.get("extensions") or {})
    assert found <= used, f"extensions used but not declared: {found - used}"
    assert not (used - found), f"extensions declared but not used: {used - found}"


def as_dict(info):
    """A textureInfo as a dict (pygltflib loads the core ones as objects)."""
    return info if isinstance(info, dict) or info is None else info.to_dict()


def _texture_infos(m) -> list[dict]:
    pbr = m.pbrMetallicRoughness
    infos = [as_dict(i) for i in (pbr.baseColorTexture, pbr.metallicRoughnessTexture, m.normalTexture, m.emissiveTexture)]
    for ext in (m.extensions or {}).values():
        infos += [v for k, v in ext.items() if k.endswith("Texture")]
    return [i for i in infos if i]


def load(path: Path) -> tuple[pygltflib.GLTF2, bytes]:
    gltf = pygltflib.GLTF2().load(str(path))
    if path.suffix == ".glb":
        return gltf, gltf.binary_blob()
    return gltf, (path.parent / gltf.buffers[0].uri).read_bytes()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Each example exported once to .gltf: ``{name: (gltf, blob, folder)}``."""
    out = tmp_path_factory.mktemp("gltf")
    result = {}
    for name, mat in (("chrome", MATERIALS / "chrome.mat"), ("lacquer", LACQUER), ("velvet", MATERIALS / "velvet.mat"),
                      ("glass", MATERIALS / "glass.mat"), ("lamp", MATERIALS / "lamp.mat"),
                      ("painted_wood", MATERIALS / "painted_wood.mat"), ("every_key", MATERIALS / "every_key.mat")):
        export_gltf(mat, out / f"{name}.gltf")
        result[name] = (*load(out / f"{name}.gltf"), out)
    return result


@pytest.mark.parametrize("name", ["chrome", "lacquer", "velvet", "glass", "lamp", "painted_wood", "every_key"])
def test_gltf_is_valid(exported, name):
    gltf, blob, _ = exported[name]
    validate_gltf(gltf, blob)


def test_chrome_is_a_linear_metal(exported):
    m = exported["chrome"][0].materials[0]
    np.testing.assert_allclose(m.pbrMetallicRoughness.baseColorFactor, [*_linear([0.96, 0.96, 0.97]), 1.0], atol=1e-7)
    assert m.pbrMetallicRoughness.metallicFactor == 1.0
    assert m.pbrMetallicRoughness.roughnessFactor == 0.05  # perceptual: glTF squares it, as OMATS2 does
    assert m.alphaMode == "OPAQUE" and not m.extensions


def test_lacquer_has_a_clearcoat(exported):
    gltf = exported["lacquer"][0]
    m = gltf.materials[0]
    assert m.extensions == {"KHR_materials_clearcoat": {"clearcoatFactor": 0.8, "clearcoatRoughnessFactor": 0.15}}
    assert gltf.extensionsUsed == ["KHR_materials_clearcoat"]
    np.testing.assert_allclose(m.pbrMetallicRoughness.baseColorFactor[:3], _linear([0.72, 0.06, 0.05]), atol=1e-7)


def test_velvet_sheen_color_carries_the_sheen_strength(exported):
    # OMATS: sheen * sheen_color * D V + base * (1 - sheen * max3(sheen_color) * E); glTF with
    # sheenColorFactor = sheen * sheen_color is the same: max3 is homogeneous.
    m = read_material(MATERIALS / "velvet.mat")
    sheen = exported["velvet"][0].materials[0].extensions["KHR_materials_sheen"]
    np.testing.assert_allclose(sheen["sheenColorFactor"], m.sheen * np.array(_linear(m.sheen_color)), atol=1e-7)
    assert sheen["sheenRoughnessFactor"] == m.sheen_roughness


def test_glass_transmits_and_refracts(exported):
    ext = exported["glass"][0].materials[0].extensions
    assert ext["KHR_materials_transmission"] == {"transmissionFactor": 0.9}
    assert ext["KHR_materials_ior"] == {"ior": 1.52}
    assert ext["KHR_materials_volume"]["thicknessFactor"] == pytest.approx(1.0)  # the ball's diameter
    assert exported["glass"][0].materials[0].alphaMode == "OPAQUE"  # its transparency is transmission


def test_illuminant_luminance_is_factor_luminance_times_strength():
    from omats_fit import Material
    from omats_fit.export._pbr import emission

    factor, strength = emission((1.0, 0.5, 0.2), 250.0)
    assert max(factor) == pytest.approx(1.0)
    assert luminance(factor) * strength == pytest.approx(250.0)
    np.testing.assert_allclose(np.array(factor) / factor[0], np.array(_linear((1.0, 0.5, 0.2))) / _linear((1.0, 0.5, 0.2))[0])
    assert emission((0.0, 0.0, 0.0), 10.0) == ((1.0, 1.0, 1.0), 10.0)  # black counts as white, as in the renderer
    del Material


def test_lamp_is_emissive_with_its_maps(exported):
    gltf, _, folder = exported["lamp"]
    m = gltf.materials[0]
    assert m.extensions["KHR_materials_emissive_strength"]["emissiveStrength"] == pytest.approx(3000.0)
    assert m.emissiveFactor == [1.0, 1.0, 1.0]  # the emission map is the colour
    assert m.alphaMode == "BLEND"  # the opacity map travels as the base colour's alpha
    image = gltf.images[gltf.textures[as_dict(m.pbrMetallicRoughness.baseColorTexture)["index"]].source]
    import OpenImageIO as oiio

    straight = oiio.ImageSpec()
    straight.attribute("oiio:UnassociatedAlpha", 1)  # as stored, not premultiplied
    rgba = oiio.ImageBuf(str(folder / image.uri), 0, 0, straight).get_pixels(oiio.FLOAT)
    alpha = oiio.ImageBuf(str(MATERIALS / "lamp_shade_alpha.png")).get_pixels(oiio.FLOAT)
    np.testing.assert_allclose(rgba[..., 3], alpha[..., 0], atol=0.5 / 255)
    np.testing.assert_allclose(rgba[..., :3], 1.0)


def test_textured_wood_packs_roughness_in_green(exported):
    import OpenImageIO as oiio

    gltf, blob, folder = exported["painted_wood"]
    m = gltf.materials[0]
    pbr = m.pbrMetallicRoughness
    assert pbr.roughnessFactor == 1.0 and pbr.metallicFactor == 0.0  # the map replaces roughness; metallic stays
    packed = oiio.ImageBuf(str(folder / gltf.images[gltf.textures[as_dict(pbr.metallicRoughnessTexture)["index"]].source].uri))
    packed = packed.get_pixels(oiio.FLOAT)
    source = oiio.ImageBuf(str(MATERIALS / "oak_roughness.png")).get_pixels(oiio.FLOAT)
    np.testing.assert_allclose(packed[..., 1], source[..., 0], atol=0.5 / 255)
    np.testing.assert_allclose(packed[..., 2], 1.0)
    # The base colour image is the .mat's own file, copied: glTF reads it as sRGB too.
    color = gltf.images[gltf.textures[as_dict(pbr.baseColorTexture)["index"]].source]
    assert (folder / color.uri).read_bytes() == (MATERIALS / "oak_veneer.jpg").read_bytes()
    assert gltf.meshes[0].primitives[0].attributes.TANGENT is not None
    assert as_dict(m.normalTexture)["extensions"]["KHR_texture_transform"]["scale"] == [0.25, 0.25]


def _apply(ext: dict, uv: np.ndarray) -> np.ndarray:
    """KHR_texture_transform as its README's example reads (offset + R S uv)."""
    c, s = math.cos(ext.get("rotation", 0.0)), math.sin(ext.get("rotation", 0.0))
    rotation = np.array([[c, s], [-s, c]])
    return uv * np.array(ext.get("scale", [1.0, 1.0])) @ rotation.T + np.array(ext.get("offset", [0.0, 0.0]))


@pytest.mark.parametrize("name", ["painted_wood", "every_key"])
def test_texture_transform_matches_the_baked_coordinates(exported, name):
    """Each transformed set (for viewers without the extension) equals the
    extension applied to set 0: rotation, offset and scale all checked
    (every_key rotates by 30, 45 and 60 degrees)."""
    gltf, blob, _ = exported[name]
    attrs = gltf.meshes[0].primitives[0].attributes
    raw = accessor_data(gltf, blob, attrs.TEXCOORD_0)
    checked = 0
    for info in _texture_infos(gltf.materials[0]):
        ext = info["extensions"]["KHR_texture_transform"]
        baked = accessor_data(gltf, blob, getattr(attrs, f"TEXCOORD_{info['texCoord']}"))
        np.testing.assert_allclose(_apply(ext, raw), baked, atol=1e-5)
        checked += 1
    assert checked >= 3


def test_baked_coordinates_are_the_renderers(exported, variant):
    """At the vertices, the glTF coordinates of a plane mapping are the
    renderer's (forward.textures) with v turned into glTF's downward t."""
    from omats_fit.forward.textures import plane_axes, uv_transform

    gltf, blob, _ = exported["every_key"]
    m = read_material(MATERIALS / "every_key.mat")
    attrs = gltf.meshes[0].primitives[0].attributes
    p = accessor_data(gltf, blob, attrs.POSITION).astype(float)
    u_axis, v_axis = plane_axes("prj", m.mapping.vector)
    matrix, shift = uv_transform(m.transform.rotate, m.transform.offset, m.transform.scale)
    t = np.stack([p @ u_axis, p @ v_axis], -1) @ matrix.T + shift
    info = as_dict(gltf.materials[0].pbrMetallicRoughness.baseColorTexture)
    np.testing.assert_allclose(accessor_data(gltf, blob, getattr(attrs, f"TEXCOORD_{info['texCoord']}")), t * [1, -1], atol=1e-5)


def test_glb_holds_the_same_material(tmp_path, exported):
    export_gltf(MATERIALS / "painted_wood.mat", tmp_path / "wood.glb")
    assert sorted(os.listdir(tmp_path)) == ["wood.glb"]
    gltf, blob = load(tmp_path / "wood.glb")
    validate_gltf(gltf, blob)
    assert gltf.materials[0].to_dict() == exported["painted_wood"][0].materials[0].to_dict()
    assert all(image.bufferView is not None and image.uri is None for image in gltf.images)


def test_export_from_a_material_object(tmp_path):
    from omats_fit import parse_inline

    m = parse_inline("$type common;dif 0.5 0.5 0.5;metallic 0;roughness 0.3;tra 0.25").material
    written = export_gltf(m, tmp_path / "grey.gltf")
    assert written[-1] == tmp_path / "grey.gltf"
    gltf, blob = load(tmp_path / "grey.gltf")
    validate_gltf(gltf, blob)
    assert gltf.materials[0].alphaMode == "BLEND"
    assert gltf.materials[0].pbrMetallicRoughness.baseColorFactor[3] == 0.75


# ---------------------------------------------------------------- MaterialX


@pytest.mark.parametrize("name", ["chrome.mat", "velvet.mat", "glass.mat", "lamp.mat", "painted_wood.mat", "every_key.mat"])
def test_mtlx_validates_and_reads_back(tmp_path, name):
    import MaterialX as mx

    from omats_fit.export.mtlx import standard_libraries

    export_mtlx(MATERIALS / name, tmp_path / "m.mtlx")
    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(tmp_path / "m.mtlx"))
    doc.setDataLibrary(standard_libraries())
    valid, message = doc.validate()
    assert valid, message
    (shader,) = doc.getNodes("gltf_pbr") if hasattr(doc, "getNodes") else [n for n in doc.getNodes() if n.getCategory() == "gltf_pbr"]
    assert doc.getMaterialNodes()
    for image in doc.getNodes("image"):  # every image it names is beside it
        assert (tmp_path / image.getInputValue("file")).is_file()
    m = read_material(MATERIALS / name)
    if name == "chrome.mat":
        assert shader.getInputValue("metallic") == 1.0
        np.testing.assert_allclose(list(shader.getInputValue("base_color")), _linear(m.base_color), atol=1e-6)
    if name == "velvet.mat":
        np.testing.assert_allclose(list(shader.getInputValue("sheen_color")), np.array(_linear(m.sheen_color)) * m.sheen, atol=1e-6)
    if name == "glass.mat":
        assert shader.getInputValue("ior") == pytest.approx(1.52) and shader.getInputValue("transmission") == pytest.approx(0.9)
    if name == "lamp.mat":
        assert shader.getInputValue("emissive_strength") == pytest.approx(3000.0)


# ---------------------------------------------------------------- command line


def _cli(*args, cwd=None):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "omats_fit", *map(str, args)], capture_output=True, text=True, env=env, cwd=cwd, timeout=300)


def test_cli_export_writes_both(tmp_path):
    run = _cli("export", MATERIALS / "velvet.mat", "--gltf", tmp_path / "v.gltf", "--mtlx", tmp_path / "v.mtlx")
    assert run.returncode == 0, run.stderr
    assert {"v.gltf", "v.bin", "v_base_color.png", "v.mtlx", "v_base_color_map.png"} == set(os.listdir(tmp_path))
    assert json.loads((tmp_path / "v.gltf").read_text())["buffers"][0]["uri"] == "v.bin"


def test_cli_export_bad_input_names_the_file(tmp_path):
    bad = tmp_path / "bad.mat"
    bad.write_text("type common\ndif 2 0 0\n")
    run = _cli("export", bad, "--gltf", tmp_path / "b.gltf")
    assert run.returncode == 1
    assert run.stderr.startswith(f"{bad}:2:") and "Traceback" not in run.stderr
    assert not (tmp_path / "b.gltf").exists()
    missing = tmp_path / "missing.mat"
    missing.write_text("type common\ntex image png nowhere\n")
    run = _cli("export", missing, "--gltf", tmp_path / "b.gltf")
    assert run.returncode == 1 and run.stderr.startswith(f"{missing}:2:1: error: texture image nowhere.png")
    assert sorted(os.listdir(tmp_path)) == ["bad.mat", "missing.mat"]  # nothing written


def test_cli_export_usage_errors(tmp_path):
    assert _cli("export", MATERIALS / "chrome.mat").returncode == 2  # neither --gltf nor --mtlx
    run = _cli("export", MATERIALS / "chrome.mat", "--gltf", tmp_path / "x.obj")
    assert run.returncode == 2 and "must end in .gltf or .glb" in run.stderr
    copy = tmp_path / "chrome.gltf"
    run = _cli("export", MATERIALS / "chrome.mat", "--gltf", copy, "--mtlx", copy)
    assert run.returncode == 2


def test_cli_export_finds_images_in_a_library(tmp_path):
    mat = tmp_path / "m.mat"
    mat.write_text("type common\ntex image png ::egr::wood::oak_normal\n")
    assert _cli("export", mat, "--gltf", tmp_path / "out" / "m.gltf").returncode == 1
    series = tmp_path / "library" / "egr" / "wood"  # ::egr::wood::NAME is ROOT/egr/wood/NAME.TYPE (docs/images.md)
    series.mkdir(parents=True)
    shutil.copy(MATERIALS / "oak_normal.png", series)
    run = _cli("export", mat, "--gltf", tmp_path / "out" / "m.gltf", "--library", tmp_path / "library")
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "out" / "m_base_color.png").read_bytes() == (MATERIALS / "oak_normal.png").read_bytes()


@pytest.mark.slow
@pytest.mark.skipif(not BLENDER_PYTHON.exists(), reason="no Python with bpy (benchmarks/independent/setup_blender.sh)")
def test_blender_imports_the_same_values(exported):
    """Blender's glTF importer (Khronos's add-on) reads back the base colour,
    metallic, roughness and clearcoat of the lacquer."""
    _, _, folder = exported["lacquer"]
    script = (
        "import bpy, json, sys\n"
        "bpy.ops.wm.read_factory_settings(use_empty=True)\n"
        f"bpy.ops.import_scene.gltf(filepath={str(folder / 'lacquer.gltf')!r})\n"
        "node = next(n for m in bpy.data.materials if m.node_tree for n in m.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')\n"
        "i = node.inputs\n"
        "print('VALUES', json.dumps({'base': list(i['Base Color'].default_value)[:3], 'metallic': i['Metallic'].default_value,"
        " 'roughness': i['Roughness'].default_value, 'coat': i['Coat Weight'].default_value, 'coat_roughness': i['Coat Roughness'].default_value}))\n"
    )
    run = subprocess.run([str(BLENDER_PYTHON), "-c", script], capture_output=True, text=True, timeout=300)
    line = next(line for line in run.stdout.splitlines() if line.startswith("VALUES"))
    values = json.loads(line[len("VALUES "):])
    np.testing.assert_allclose(values["base"], _linear([0.72, 0.06, 0.05]), atol=1e-6)
    assert values["metallic"] == pytest.approx(0.0) and values["roughness"] == pytest.approx(0.45)
    assert values["coat"] == pytest.approx(0.8) and values["coat_roughness"] == pytest.approx(0.15)


def test_fit_gltf_is_checked_before_the_fit(tmp_path):
    run = _cli("fit", ROOT / "examples" / "red_lacquer", "--out", tmp_path / "x.mat", "--gltf", tmp_path / "x.mat")
    assert run.returncode == 2 and "--gltf" in run.stderr
    run = _cli("fit", ROOT / "examples" / "red_lacquer", "--out", tmp_path / "x.bin", "--gltf", tmp_path / "x.gltf")
    assert run.returncode == 2 and "x.bin" in run.stderr  # the buffer beside x.gltf would replace --out
    assert os.listdir(tmp_path) == []


@pytest.mark.slow
def test_fit_writes_the_fitted_material_as_gltf(tmp_path):
    run = _cli("fit", ROOT / "examples" / "red_lacquer", "--out", tmp_path / "fit.mat", "--gltf", tmp_path / "fit.gltf", "--quiet")
    assert run.returncode in (0, 3), run.stderr
    fitted = read_material(tmp_path / "fit.mat")
    gltf, blob = load(tmp_path / "fit.gltf")
    validate_gltf(gltf, blob)
    pbr = gltf.materials[0].pbrMetallicRoughness
    np.testing.assert_allclose(pbr.baseColorFactor[:3], _linear(fitted.base_color), atol=1e-6)
    assert pbr.roughnessFactor == pytest.approx(fitted.roughness, abs=1e-4)


@pytest.mark.slow
def test_convert_writes_gltf_beside_each_mat(tmp_path):
    old = tmp_path / "old"
    old.mkdir()
    (old / "plastic.mat").write_text("type common\ndif 0.2 0.4 0.8\nspe 0.5 0.5 0.5\nshi 40\n")
    run = _cli("convert", old, "--out-dir", tmp_path / "new", "--gltf", "--workers", "1", "--time-limit", "1", "--quiet")
    assert run.returncode == 0, run.stderr
    converted = read_material(tmp_path / "new" / "plastic.mat")
    gltf, blob = load(tmp_path / "new" / "plastic.gltf")
    validate_gltf(gltf, blob)
    assert gltf.materials[0].pbrMetallicRoughness.roughnessFactor == pytest.approx(converted.roughness, abs=1e-4)
