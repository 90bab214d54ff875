"""Render jobs with Blender Cycles (the ``bpy`` wheel), Principled BSDF.

Runs in its own virtual environment (``setup_blender.sh``), not omats-fit's:

    benchmarks/independent/.venv-bpy/bin/python benchmarks/independent/cycles_render.py JOBS.json

``JOBS.json`` is a list of jobs written by ``render.py`` (see ``jobs.py``): the
rig (camera, point lights or an environment map), the sphere, the material in
linear OMATS2 terms already mapped to Principled inputs, samples, seed and the
output EXR (linear, float32, scene-referred Linear Rec.709 = linear sRGB).
This file imports nothing of omats-fit; the mapping and where Cycles' model
differs from OMATS2 are in README.md.
"""

from __future__ import annotations

import json
import math
import sys
import time

import bpy
from mathutils import Matrix, Vector

#: Blender's point light of power P (W) has radiant intensity P / (4 pi) W/sr
#: (Cycles spreads the power over the sphere; radius 0). Checked against
#: omats-fit's point light on a white Lambertian sphere (validate.py).
WATTS_PER_W_SR = 4.0 * math.pi

#: Smooth-shaded UV sphere: 512 x 256 segments leave a sagitta of 2e-5 radii,
#: far below a pixel (Cycles has no analytic sphere for meshes).
SPHERE_SEGMENTS, SPHERE_RINGS = 512, 256

#: Mitsuba's envmap lays a local direction l out at u = atan2(l.x, -l.z)/2pi,
#: v = acos(l.y)/pi; Blender's equirectangular texture lays a direction b out at
#: u = -atan2(b.y, b.x)/2pi + 1/2, v = acos(b.z)/pi. These agree for
#: b = (l.z, l.x, l.y): the rig's own to_world (y-up to z-up) is exactly this.
MITSUBA_LOCAL_TO_BLENDER = Matrix(((0, 0, 1), (1, 0, 0), (0, 1, 0)))


def reset_scene(job: dict) -> bpy.types.Scene:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    c = scene.cycles
    c.device = "CPU"
    c.samples = int(job["spp"])
    c.use_adaptive_sampling = False  # a fixed sample count: the noise is known
    c.use_denoising = False
    c.seed = int(job["seed"])
    c.sample_clamp_direct = 0.0  # no clamping: it would dim the sun's highlight
    c.sample_clamp_indirect = 0.0
    c.max_bounces = 4  # a convex sphere: direct light only, in effect
    c.pixel_filter_type = "BOX"  # each pixel averages its own area, as omats-fit's film
    c.filter_width = 1.0
    scene.render.threads_mode = "FIXED"
    scene.render.threads = int(job.get("threads", 2))
    scene.view_settings.view_transform = "Standard"  # not Filmic / AgX
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    cam = job["camera"]
    scene.render.resolution_x, scene.render.resolution_y = int(cam["width"]), int(cam["height"])
    scene.render.resolution_percentage = 100
    s = scene.render.image_settings
    s.file_format, s.color_depth, s.color_mode, s.exr_codec = "OPEN_EXR", "32", "RGB", "ZIP"
    return scene


def look_at(position, target, up) -> Matrix:
    """Blender's camera looks down its local -Z with +Y up."""
    p, f = Vector(position), (Vector(target) - Vector(position)).normalized()
    right = f.cross(Vector(up)).normalized()
    true_up = right.cross(f)
    m = Matrix.Identity(4)
    for i in range(3):
        m[i][0], m[i][1], m[i][2], m[i][3] = right[i], true_up[i], -f[i], p[i]
    return m


def add_camera(scene, cam: dict) -> None:
    data = bpy.data.cameras.new("camera")
    data.type = "PERSP"
    data.sensor_fit = "HORIZONTAL" if cam["fov_axis"] == "x" else "VERTICAL"
    data.angle = math.radians(cam["fov"])
    data.clip_start, data.clip_end = 1e-3, 1e4
    obj = bpy.data.objects.new("camera", data)
    obj.matrix_world = look_at(cam["position"], cam["target"], cam["up"])
    scene.collection.objects.link(obj)
    scene.camera = obj


def principled_material(p: dict) -> bpy.types.Material:
    mat = bpy.data.materials.new("truth")
    mat.use_nodes = True
    nodes = mat.node_tree.nodes
    bsdf = nodes.get("Principled BSDF")
    bsdf.distribution = "GGX"  # single-scatter GGX, as OMATS2 (not multiscatter)
    inputs = {
        "Base Color": (*p["base_color"], 1.0),
        "Metallic": p["metallic"],
        "Roughness": p["roughness"],
        "IOR": 1.5,
        "Specular IOR Level": 0.5,  # 0.5 leaves F0 as the IOR gives it (0.04)
        "Specular Tint": (1.0, 1.0, 1.0, 1.0),  # F82 tint white: the metal's Fresnel is Schlick's
        "Coat Weight": p["clearcoat"],
        "Coat Roughness": p["clearcoat_roughness"],
        "Coat IOR": 1.5,
        "Coat Tint": (1.0, 1.0, 1.0, 1.0),
        "Sheen Weight": p["sheen"],
        "Sheen Roughness": p["sheen_roughness"],
        "Sheen Tint": (*p["sheen_color"], 1.0),
        "Subsurface Weight": 0.0,
        "Transmission Weight": 0.0,
        "Emission Strength": 0.0,
    }
    for name, value in inputs.items():
        bsdf.inputs[name].default_value = value
    return mat


def sphere_mesh(radius: float) -> bpy.types.Mesh:
    """A UV sphere (poles on z) built directly: bmesh's create_uvsphere and
    bpy.ops' primitive are superlinear in the segments (a minute at 512)."""
    verts = [(0.0, 0.0, radius)]
    for ring in range(1, SPHERE_RINGS):
        theta = math.pi * ring / SPHERE_RINGS
        for seg in range(SPHERE_SEGMENTS):
            phi = 2 * math.pi * seg / SPHERE_SEGMENTS
            verts.append((radius * math.sin(theta) * math.cos(phi), radius * math.sin(theta) * math.sin(phi), radius * math.cos(theta)))
    verts.append((0.0, 0.0, -radius))
    south, n = len(verts) - 1, SPHERE_SEGMENTS

    def index(ring, seg):  # ring 1 .. RINGS-1
        return 1 + (ring - 1) * n + seg % n

    faces = [(0, index(1, s), index(1, s + 1)) for s in range(n)]
    for ring in range(1, SPHERE_RINGS - 1):
        faces += [(index(ring, s), index(ring + 1, s), index(ring + 1, s + 1), index(ring, s + 1)) for s in range(n)]
    faces += [(south, index(SPHERE_RINGS - 1, s + 1), index(SPHERE_RINGS - 1, s)) for s in range(n)]
    mesh = bpy.data.meshes.new("sphere")
    mesh.from_pydata(verts, [], faces)
    mesh.polygons.foreach_set("use_smooth", [True] * len(mesh.polygons))
    mesh.update()
    return mesh


def add_sphere(scene, sample: dict, material) -> None:
    mesh = sphere_mesh(float(sample["radius"]))
    mesh.materials.append(material)
    obj = bpy.data.objects.new("sphere", mesh)
    obj.location = sample["center"]
    scene.collection.objects.link(obj)


def add_point_light(scene, i: int, light: dict) -> None:
    intensity = [float(v) for v in light["intensity"]]
    peak = max(intensity)
    data = bpy.data.lights.new(f"point_{i}", "POINT")
    data.energy = WATTS_PER_W_SR * peak
    data.color = [v / peak for v in intensity] if peak > 0 else (1.0, 1.0, 1.0)
    data.shadow_soft_size = 0.0  # a true point, as Mitsuba's
    if hasattr(data, "use_soft_falloff"):
        data.use_soft_falloff = False  # Blender 4+: softens the falloff near a sized light
    obj = bpy.data.objects.new(f"point_{i}", data)
    obj.location = light["position"]
    scene.collection.objects.link(obj)


def set_world(scene, lights: list[dict]) -> None:
    world = bpy.data.worlds.new("world")
    scene.world = world
    world.use_nodes = True
    nodes, links = world.node_tree.nodes, world.node_tree.links
    background = nodes.get("Background")
    envmaps = [l for l in lights if l["type"] == "envmap"]
    if not envmaps:
        background.inputs["Strength"].default_value = 0.0
        return
    (env,) = envmaps
    image = bpy.data.images.load(env["file"])
    for name in ("Linear Rec.709", "Linear"):  # the name changed in Blender 4
        try:
            image.colorspace_settings.name = name
            break
        except TypeError:
            continue
    tex = nodes.new("ShaderNodeTexEnvironment")
    tex.image, tex.interpolation, tex.projection = image, "Linear", "EQUIRECTANGULAR"
    coords, mapping = nodes.new("ShaderNodeTexCoord"), nodes.new("ShaderNodeMapping")
    mapping.vector_type = "VECTOR"
    # Blender direction b = C R^T d for the world direction d, R the rig's to_world.
    to_world = Matrix([row[:3] for row in (env.get("to_world") or ((1, 0, 0), (0, 1, 0), (0, 0, 1)))[:3]])
    rotation = MITSUBA_LOCAL_TO_BLENDER @ to_world.transposed()
    mapping.inputs["Rotation"].default_value = rotation.to_euler("XYZ")
    links.new(coords.outputs["Generated"], mapping.inputs["Vector"])
    links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
    links.new(tex.outputs["Color"], background.inputs["Color"])
    background.inputs["Strength"].default_value = float(env.get("scale", 1.0))
    # AUTOMATIC sizes the importance map from the image: the sun is found. A
    # MANUAL map of 2048 left fireflies of 200 on a white diffuse at 64 spp
    # and a mean 4 % low (measured: validate.py's white_matte_paint).
    world.cycles.sampling_method = "AUTOMATIC"


def render(job: dict) -> float:
    start = time.time()
    scene = reset_scene(job)
    add_camera(scene, job["camera"])
    add_sphere(scene, job["sample"], principled_material(job["material"]))
    for i, light in enumerate(job["lights"]):
        if light["type"] == "point":
            add_point_light(scene, i, light)
        elif light["type"] != "envmap":
            raise ValueError(f"cycles_render: light type {light['type']!r} is not mapped")
    set_world(scene, job["lights"])
    scene.render.filepath = job["out"]
    bpy.ops.render.render(write_still=True)
    return time.time() - start


def main(argv: list[str]) -> None:
    jobs = json.loads(open(argv[0]).read())
    for job in jobs:
        seconds = render(job)
        print(f"cycles: {job['out']} ({seconds:.1f} s)", flush=True)


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:])
