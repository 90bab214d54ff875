"""MaterialX 1.39: a ``gltf_pbr`` surface shader and a ``surfacematerial``,
built with the ``MaterialX`` package and validated against its standard
libraries before anything is written.

``gltf_pbr`` is glTF's model, so the values are those of the glTF export
(:mod:`._pbr`). The images are copied beside the document
(``OUT_<map role>.png|jpg``) and named by relative file names. MaterialX images have their origin at the
bottom left, like OMATS's UV space, so the OMATS transformation applies as
it stands (a ``transformmatrix`` node); plane mappings become a projection
of the object-space position, ``import`` the geometry's UV set 0. Block
mapping (``auto``) has no MaterialX node: it reads UV set 0 too, which the
glTF export's sphere lays out by block mapping.
"""

from __future__ import annotations

from pathlib import Path

import MaterialX as mx
import numpy as np

from ._pbr import PbrMaterial, TextureUse

#: Where ``gltf_pbr`` takes each texture slot, and the image type it reads.
_SLOT_INPUTS = {"emissive": ("emissive", "color3"), "normal": ("normal", "vector3"), "clearcoat_normal": ("clearcoat_normal", "vector3")}


def standard_libraries() -> mx.Document:
    """MaterialX's standard data libraries (node definitions), loaded once."""
    global _LIBRARIES
    if _LIBRARIES is None:
        _LIBRARIES = mx.createDocument()
        mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), _LIBRARIES)
    return _LIBRARIES


_LIBRARIES: mx.Document | None = None


def build_mtlx(pbr: PbrMaterial, path: Path, *, name: str = "material") -> dict[Path, bytes]:
    """The MaterialX document (and the packed images it names) for ``path``,
    validated; raises ``ValueError`` with MaterialX's message if it is not valid."""
    path = Path(path)
    name = mx.createValidName(name)
    doc = mx.createDocument()
    doc.setDataLibrary(standard_libraries())
    shader = doc.addNode("gltf_pbr", f"SR_{name}", "surfaceshader")
    _constant_inputs(shader, pbr)
    files: dict[Path, bytes] = {}
    for slot, use in pbr.textures.items():
        _texture_inputs(doc, shader, slot, use, pbr, path, files)
    doc.addMaterialNode(f"M_{name}", shader)
    valid, message = doc.validate()
    if not valid:
        raise ValueError(f"export_mtlx(): the MaterialX document is not valid: {message}")
    files[path] = mx.writeToXmlString(doc).encode("utf-8")
    return files


def _constant_inputs(shader: mx.Node, pbr: PbrMaterial) -> None:
    shader.setInputValue("base_color", mx.Color3(*pbr.base_color))
    for key, value in (("metallic", pbr.metallic), ("roughness", pbr.roughness), ("alpha", pbr.alpha)):
        shader.setInputValue(key, float(value))
    shader.setInputValue("alpha_mode", 2 if pbr.alpha_blend else 0)  # glTF's BLEND, OPAQUE
    if pbr.clearcoat > 0.0:
        shader.setInputValue("clearcoat", float(pbr.clearcoat))
        shader.setInputValue("clearcoat_roughness", float(pbr.clearcoat_roughness))
    if pbr.has_sheen:
        shader.setInputValue("sheen_color", mx.Color3(*pbr.sheen_color))
        shader.setInputValue("sheen_roughness", float(pbr.sheen_roughness))
    if pbr.ior is not None:
        shader.setInputValue("ior", float(pbr.ior))
    if pbr.transmission > 0.0:
        shader.setInputValue("transmission", float(pbr.transmission))
    if max(pbr.emissive) > 0.0:
        shader.setInputValue("emissive", mx.Color3(*pbr.emissive))
        shader.setInputValue("emissive_strength", float(pbr.emissive_strength))


def _texture_inputs(doc, shader, slot: str, use: TextureUse, pbr: PbrMaterial, path: Path, files) -> None:
    """Image nodes for one glTF texture slot, connected to the shader; the
    images they read go into ``files``, beside the document."""
    uv = _uv_node(doc, f"{slot}_uv", use, pbr)

    def image(key: str, kind: str, source: Path, colorspace: str | None = None) -> mx.Node:
        node = doc.addNode("image", f"{slot}_{key}", kind)
        role = next(r for r, p in sources.items() if p == source)
        copy = path.with_name(f"{path.stem}_{role}{source.suffix.lower()}")
        files[copy] = source.read_bytes()
        node.setInputValue("file", copy.name, "filename")
        if colorspace:
            node.getInput("file").setColorSpace(colorspace)
        node.addInput("texcoord", "vector2").setConnectedNode(uv)
        return node

    sources = use.sources
    if slot == "base_color":
        if "base_color_map" in sources:
            _connect(shader, "base_color", "color3", image("color", "color3", sources["base_color_map"], "srgb_texture"))
        if "opacity_map" in sources:
            _connect(shader, "alpha", "float", image("alpha", "float", sources["opacity_map"]))
        elif pbr.alpha_blend:  # the base colour image's own alpha
            rgba = image("rgba", "color4", sources["base_color_map"], "srgb_texture")
            alpha = doc.addNode("extract", f"{slot}_alpha", "float")
            alpha.addInput("in", "color4").setConnectedNode(rgba)
            alpha.setInputValue("index", 3)
            _connect(shader, "alpha", "float", alpha)
        return
    if slot == "metallic_roughness":
        for role, key in (("metallic_map", "metallic"), ("roughness_map", "roughness")):
            if role in sources:
                _connect(shader, key, "float", image(key, "float", sources[role]))
        return
    key, kind = _SLOT_INPUTS[slot]
    (source,) = sources.values()
    if kind == "vector3":  # a tangent-space normal map, OpenGL convention
        normal = doc.addNode("normalmap", f"{slot}_normal", "vector3")
        normal.addInput("in", "vector3").setConnectedNode(image("image", "vector3", source))
        _connect(shader, key, "vector3", normal)
    else:
        _connect(shader, key, kind, image("image", kind, source, "srgb_texture"))


def _connect(shader: mx.Node, key: str, kind: str, node: mx.Node) -> None:
    """Connect ``node`` to the shader's input ``key`` (its constant, if any, goes)."""
    port = shader.getInput(key) or shader.addInput(key, kind)
    port.removeAttribute("value")
    port.setConnectedNode(node)


def _uv_node(doc, name: str, use: TextureUse, pbr: PbrMaterial) -> mx.Node:
    """OMATS texture coordinates: the mapping (see the module notes), then
    ``t = M uv + c`` as a row-vector matrix (MaterialX's convention)."""
    mapping = pbr.mapping
    if mapping.method in ("prjx", "prjy", "prjz", "prj"):
        from ._images import _textures

        position = doc.addNode("position", f"{name}_position", "vector3")
        position.setInputValue("space", "object")
        axes = []
        for axis_name, axis in zip("uv", _textures().plane_axes(mapping.method, mapping.vector)):
            dot = doc.addNode("dotproduct", f"{name}_{axis_name}", "float")
            dot.addInput("in1", "vector3").setConnectedNode(position)
            dot.setInputValue("in2", mx.Vector3(*map(float, axis)))
            axes.append(dot)
        raw = doc.addNode("combine2", f"{name}_raw", "vector2")
        for key, node in zip(("in1", "in2"), axes):
            raw.addInput(key, "float").setConnectedNode(node)
    else:
        raw = doc.addNode("texcoord", f"{name}_raw", "vector2")
    from ._images import _textures

    t = use.transform
    m, c = _textures().uv_transform(t.rotate or 0.0, t.offset or (0.0, 0.0), t.scale or (1.0, 1.0))
    if np.allclose(m, np.eye(2)) and not np.any(c):
        return raw
    node = doc.addNode("transformmatrix", name, "vector2")
    node.addInput("in", "vector2").setConnectedNode(raw)
    node.setInputValue("mat", mx.Matrix33(m[0, 0], m[1, 0], 0.0, m[0, 1], m[1, 1], 0.0, c[0], c[1], 1.0))
    return node
