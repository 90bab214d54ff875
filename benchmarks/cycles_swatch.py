"""Render flat swatches with textures in Blender Cycles (the ``bpy`` wheel).

Runs in the independent benchmark's Blender environment, not omats-fit's:

    benchmarks/independent/.venv-bpy/bin/python benchmarks/cycles_swatch.py JOBS.json

``JOBS.json`` is a list of jobs written by ``benchmarks/maps_cycles.py``: the
camera and lights as ``benchmarks/independent/cycles_render.py`` takes them,
the plane as four world-space corners with their OMATS texture coordinates
(u right, v up, computed by omats-fit's own plane mapping), and the material
as Principled BSDF inputs, with optional image textures for base colour
(a linear float EXR) and roughness (perceptual, an 8-bit grayscale PNG read
as data). The scene (render settings, camera, point lights, world, the
Principled BSDF) is built by ``cycles_render``'s functions; only the plane
and the textures are added here. This file imports nothing of omats-fit.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import bpy

sys.path.insert(0, str(Path(__file__).resolve().parent / "independent"))
import cycles_render  # noqa: E402  (the independent benchmark's scene code)


def plane_mesh(corners: list, uv: list) -> bpy.types.Mesh:
    """One quad, counter-clockwise seen from its normal side, with a UV layer.

    The OMATS plane mapping is affine in position, so per-corner texture
    coordinates interpolated over the quad's two triangles are exact.
    Blender's image texture puts UV (0, 0) at the image's bottom-left, as
    OMATS does (v up, the file's row 0 at v = 1).
    """
    mesh = bpy.data.meshes.new("swatch")
    mesh.from_pydata([tuple(c) for c in corners], [], [(0, 1, 2, 3)])
    layer = mesh.uv_layers.new(name="UVMap")
    for loop in mesh.loops:
        layer.data[loop.index].uv = tuple(uv[loop.vertex_index])
    mesh.update()
    return mesh


def image_node(nodes, path: str, colorspace: str):
    image = bpy.data.images.load(path)
    image.colorspace_settings.name = colorspace
    node = nodes.new("ShaderNodeTexImage")
    node.image, node.interpolation, node.extension = image, "Linear", "REPEAT"  # bilinear, repeating: as omats-fit's maps
    return node


def textured_material(p: dict) -> bpy.types.Material:
    """``cycles_render``'s Principled BSDF with the job's image textures linked in."""
    material = cycles_render.principled_material(p)
    nodes, links = material.node_tree.nodes, material.node_tree.links
    bsdf = nodes.get("Principled BSDF")
    uv = nodes.new("ShaderNodeUVMap")
    uv.uv_map = "UVMap"
    # The base colour as linear floats: Cycles interpolates an 8-bit sRGB texture before decoding it, omats-fit after.
    for key, socket, colorspace in (("base_color_image", "Base Color", "Linear Rec.709"), ("roughness_image", "Roughness", "Non-Color")):
        if p.get(key):
            node = image_node(nodes, p[key], colorspace)
            links.new(uv.outputs["UV"], node.inputs["Vector"])
            links.new(node.outputs["Color"], bsdf.inputs[socket])
    return material


def render(job: dict) -> float:
    start = time.time()
    scene = cycles_render.reset_scene(job)
    cycles_render.add_camera(scene, job["camera"])
    mesh = plane_mesh(job["plane"]["corners"], job["plane"]["uv"])
    mesh.materials.append(textured_material(job["material"]))
    obj = bpy.data.objects.new("swatch", mesh)
    scene.collection.objects.link(obj)
    for i, light in enumerate(job["lights"]):
        if light["type"] == "point":
            cycles_render.add_point_light(scene, i, light)
        elif light["type"] != "envmap":
            raise ValueError(f"cycles_swatch: light type {light['type']!r} is not mapped")
    cycles_render.set_world(scene, job["lights"])
    scene.render.filepath = job["out"]
    bpy.ops.render.render(write_still=True)
    return time.time() - start


def main(argv: list[str]) -> None:
    for job in json.loads(Path(argv[0]).read_text()):
        print(f"cycles: {job['out']} ({render(job):.1f} s)", flush=True)


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:])
