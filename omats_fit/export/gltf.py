"""glTF 2.0: a UV sphere wearing an OMATS material, built with ``pygltflib``.

``OUT.gltf`` is JSON with its geometry in ``OUT.bin`` and its images beside
it (``OUT_base_color.png``, ...), all referenced by relative URI; ``OUT.glb``
holds everything in one file. ``docs/export.md`` lists how each OMATS key maps.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pygltflib as gl

from .._material import Transform
from ._images import texture_image
from ._pbr import PbrMaterial, TextureUse
from ._sphere import Mesh, tangents, uv_sphere

#: Radius of the exported sphere in metres (OFML units): a 1 m ball, so one
#: texture repeat of an unscaled map spans it.
DEFAULT_RADIUS = 0.5

_FLOAT, _UINT32 = gl.FLOAT, gl.UNSIGNED_INT
_EXTENSIONS_OF_SLOT = {"clearcoat_normal": "KHR_materials_clearcoat"}
_IMAGE_SUFFIX = {"image/png": ".png", "image/jpeg": ".jpg"}


class _Builder:
    """Accumulates one binary buffer and the accessors and views into it."""

    def __init__(self):
        self.gltf = gl.GLTF2(asset=gl.Asset(version="2.0", generator="omats-fit"))
        self.blob = bytearray()

    def view(self, data: bytes, target: int | None = None) -> int:
        """A buffer view of ``data``, starting on a 4-byte boundary (every
        component here is 4 bytes, so every accessor is aligned)."""
        self.blob += b"\0" * (-len(self.blob) % 4)
        self.gltf.bufferViews.append(gl.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=len(data), target=target))
        self.blob += data
        return len(self.gltf.bufferViews) - 1

    def accessor(self, array: np.ndarray, kind: str, *, indices: bool = False, bounds: bool = False) -> int:
        view = self.view(array.tobytes(), gl.ELEMENT_ARRAY_BUFFER if indices else gl.ARRAY_BUFFER)
        flat = array.reshape(len(array), -1)
        self.gltf.accessors.append(gl.Accessor(
            bufferView=view, componentType=_UINT32 if indices else _FLOAT, count=len(flat) * (flat.shape[1] if indices else 1),
            type=kind, min=flat.min(0).tolist() if bounds else None, max=flat.max(0).tolist() if bounds else None,
        ))
        return len(self.gltf.accessors) - 1


def uv_transform(t: Transform) -> tuple[np.ndarray, np.ndarray]:
    """The OMATS transformation of ``t`` on glTF coordinates ``(u, -v)``:
    ``g = A w + b`` (``forward.textures.uv_transform`` gives ``M``, ``c`` on
    OMATS's (u, v); with ``D = diag(1, -1)``, ``A = D M D``, ``b = D c``)."""
    from ._images import _textures

    m, c = _textures().uv_transform(t.rotate or 0.0, t.offset or (0.0, 0.0), t.scale or (1.0, 1.0))
    d = np.diag([1.0, -1.0])
    return d @ m @ d, d @ c


def khr_texture_transform(a: np.ndarray, b: np.ndarray) -> dict | None:
    """``KHR_texture_transform`` for ``g = A w + b``, or None where none
    exists: it applies ``offset + R(rotation) diag(scale)`` with ``R`` as the
    extension's example reads it (``[[cos, sin], [-sin, cos]]``, counter-clockwise
    in an image whose t runs down), so ``A``'s columns must be orthogonal
    (a non-uniform scale under a rotation that is not a multiple of 90
    degrees shears, which the extension cannot say)."""
    col0, col1 = a[:, 0], a[:, 1]
    if abs(col0 @ col1) > 1e-9 * max(1.0, np.linalg.norm(col0) * np.linalg.norm(col1)):
        return None
    rotation = math.atan2(-col0[1], col0[0])  # col0 = sx (cos, -sin)
    sx = float(np.linalg.norm(col0))
    sy = float(col1 @ np.array([math.sin(rotation), math.cos(rotation)]))  # col1 = sy (sin, cos)
    return {"offset": [float(b[0]), float(b[1])], "rotation": rotation, "scale": [sx, sy]}


def _texture_sets(pbr: PbrMaterial, mesh: Mesh) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
    """Per transformation group: the transformed coordinates (each group
    with a transformation gets a set of its own, the set a viewer without
    ``KHR_texture_transform`` reads), and the extension's entry (with the
    untransformed set 0), where one exists."""
    baked, extension = {}, {}
    for use in pbr.textures.values():
        if use.group in baked:
            continue
        a, b = uv_transform(use.transform)
        baked[use.group] = (mesh.uv.astype(float) @ a.T + b).astype(np.float32)
        if not np.allclose(a, np.eye(2)) or np.any(b != 0.0):
            ext = khr_texture_transform(a, b)
            if ext is not None:
                extension[use.group] = ext
    return baked, extension


def build_gltf(pbr: PbrMaterial, path: Path, *, radius: float = DEFAULT_RADIUS, name: str = "material") -> dict[Path, bytes]:
    """Every file of the glTF export to ``path`` (``.gltf`` or ``.glb``), by
    path, as bytes: nothing is written."""
    path = Path(path)
    binary = path.suffix.lower() == ".glb"
    b = _Builder()
    # Untextured, the mapping has nothing to lay out: the sphere's own UVs.
    mesh = uv_sphere(radius, pbr.mapping if pbr.textures else _own_uv())
    baked, transforms = _texture_sets(pbr, mesh)
    attributes = gl.Attributes(
        POSITION=b.accessor(mesh.positions, gl.VEC3, bounds=True),
        NORMAL=b.accessor(mesh.normals, gl.VEC3),
        TEXCOORD_0=b.accessor(mesh.uv, gl.VEC2),
    )
    sets = {}
    for k, (group, uv) in enumerate(baked.items(), start=1):
        sets[group] = k
        setattr(attributes, f"TEXCOORD_{k}", b.accessor(uv, gl.VEC2))
    normal_use = pbr.textures.get("normal") or pbr.textures.get("clearcoat_normal")
    if normal_use is not None:  # the frame follows the normal map's own (transformed) coordinates
        attributes.TANGENT = b.accessor(tangents(mesh, baked[normal_use.group]), gl.VEC4)
    primitive = gl.Primitive(attributes=attributes, indices=b.accessor(mesh.indices.reshape(-1), gl.SCALAR, indices=True), material=0)
    b.gltf.meshes.append(gl.Mesh(name=name, primitives=[primitive]))
    b.gltf.nodes.append(gl.Node(name=name, mesh=0))
    b.gltf.scenes.append(gl.Scene(nodes=[0]))
    b.gltf.scene = 0

    files: dict[Path, bytes] = {}
    infos = {}
    if pbr.textures:
        b.gltf.samplers.append(gl.Sampler(magFilter=gl.LINEAR, minFilter=gl.LINEAR_MIPMAP_LINEAR, wrapS=gl.REPEAT, wrapT=gl.REPEAT))
    for slot, use in pbr.textures.items():
        data, mime = texture_image(use)
        if binary:
            image = gl.Image(bufferView=b.view(data), mimeType=mime)
        else:
            image_path = path.with_name(f"{path.stem}_{slot}{_IMAGE_SUFFIX[mime]}")
            files[image_path] = data
            image = gl.Image(uri=image_path.name, mimeType=mime)
        b.gltf.images.append(image)
        b.gltf.textures.append(gl.Texture(sampler=0, source=len(b.gltf.images) - 1))
        infos[slot] = _texture_info(len(b.gltf.textures) - 1, use, sets, transforms)

    b.gltf.materials.append(_material(pbr, infos, name, radius))
    used = set(b.gltf.materials[0].extensions)
    if any("KHR_texture_transform" in (i.get("extensions") or {}) for i in infos.values()):
        used.add("KHR_texture_transform")
    b.gltf.extensionsUsed = sorted(used)

    b.blob += b"\0" * (-len(b.blob) % 4)
    if binary:
        b.gltf.buffers.append(gl.Buffer(byteLength=len(b.blob)))
        b.gltf.set_binary_blob(bytes(b.blob))
        files[path] = b"".join(b.gltf.save_to_bytes())
    else:
        bin_path = path.with_suffix(".bin")
        b.gltf.buffers.append(gl.Buffer(byteLength=len(b.blob), uri=bin_path.name))
        files[bin_path] = bytes(b.blob)
        files[path] = b.gltf.gltf_to_json().encode("utf-8")
    return files


def _own_uv():
    from .._material import Mapping

    return Mapping("import")


def _texture_info(index: int, use: TextureUse, sets: dict[str, int], transforms: dict[str, dict]) -> dict:
    """A textureInfo: the transformed set for viewers without the
    extension; with it, the untransformed set 0 and the transformation."""
    info: dict = {"index": index, "texCoord": sets[use.group]}
    if use.group in transforms:
        info["extensions"] = {"KHR_texture_transform": {**transforms[use.group], "texCoord": 0}}
    return info


def _material(pbr: PbrMaterial, infos: dict[str, dict], name: str, radius: float) -> gl.Material:
    """The glTF material (``docs/export.md`` has the table)."""
    ext: dict[str, dict] = {}
    if pbr.clearcoat > 0.0:
        ext["KHR_materials_clearcoat"] = {"clearcoatFactor": pbr.clearcoat, "clearcoatRoughnessFactor": pbr.clearcoat_roughness}
        if "clearcoat_normal" in infos:
            ext["KHR_materials_clearcoat"]["clearcoatNormalTexture"] = infos["clearcoat_normal"]
    if pbr.has_sheen:
        ext["KHR_materials_sheen"] = {"sheenColorFactor": list(pbr.sheen_color), "sheenRoughnessFactor": pbr.sheen_roughness}
    if pbr.ior is not None:
        ext["KHR_materials_ior"] = {"ior": pbr.ior}
    if pbr.transmission > 0.0:
        ext["KHR_materials_transmission"] = {"transmissionFactor": pbr.transmission}
        # A solid ball refracts (the renderer's Glass does); glTF's default is a thin wall.
        ext["KHR_materials_volume"] = {"thicknessFactor": 2.0 * radius}
    if pbr.emissive_strength != 1.0 and max(pbr.emissive) > 0.0:
        ext["KHR_materials_emissive_strength"] = {"emissiveStrength": pbr.emissive_strength}
    pbr_mr = gl.PbrMetallicRoughness(
        baseColorFactor=[*pbr.base_color, pbr.alpha], metallicFactor=pbr.metallic, roughnessFactor=pbr.roughness,
        baseColorTexture=infos.get("base_color"), metallicRoughnessTexture=infos.get("metallic_roughness"),
    )
    return gl.Material(
        name=name, pbrMetallicRoughness=pbr_mr, normalTexture=infos.get("normal"),
        emissiveTexture=infos.get("emissive"), emissiveFactor=list(pbr.emissive),
        alphaMode=gl.BLEND if pbr.alpha_blend else gl.OPAQUE, doubleSided=False, extensions=ext,
    )
