"""Mitsuba scenes from a rig: the sample, a camera, and the lights.

A scene holds only what it needs: the sample with its BSDF (or emitter), the
camera, and the rig's lights; no environment unless the rig has one.
"""

from __future__ import annotations

import mitsuba as mi
import numpy as np

from .rig import Camera, Light, Sample

SAMPLE_ID = "sample"
#: The scene-level id of the sample's BSDF; all of the sample's shapes refer to
#: it, so a parameter appears once in ``mi.traverse`` (``material.roughness``).
MATERIAL_ID = "material"


def _look_at(origin, target, up) -> mi.ScalarTransform4f:
    return mi.ScalarTransform4f().look_at(origin=list(origin), target=list(target), up=list(up))


def _rgb(value) -> dict:
    return {"type": "rgb", "value": [float(v) for v in value]}


def _orthogonal_up(direction) -> list[float]:
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    return list(up)


def sample_shapes(sample: Sample, material: dict) -> dict[str, dict]:
    """Shape dicts for the sample; ``material`` holds a ``bsdf`` and/or an
    ``emitter`` entry for every shape."""
    c = [float(v) for v in sample.center]
    T = mi.ScalarTransform4f
    if sample.shape == "sphere":
        return {SAMPLE_ID: {"type": "sphere", "center": c, "radius": float(sample.radius), **material}}
    if sample.shape == "cube":
        return {SAMPLE_ID: {"type": "cube", "to_world": T().translate(c) @ T().scale(sample.size / 2), **material}}
    if sample.shape == "cylinder":
        h, r = sample.height / 2, float(sample.radius)
        bottom, top = [c[0], c[1], c[2] - h], [c[0], c[1], c[2] + h]
        cap = lambda z, flip: T().translate([c[0], c[1], z]) @ T().scale([r, r, 1]) @ T().rotate([1, 0, 0], flip)  # noqa: E731
        return {
            SAMPLE_ID: {"type": "cylinder", "p0": bottom, "p1": top, "radius": r, **material},
            f"{SAMPLE_ID}_top": {"type": "disk", "to_world": cap(top[2], 0), **material},
            f"{SAMPLE_ID}_bottom": {"type": "disk", "to_world": cap(bottom[2], 180), **material},
        }
    if sample.shape == "plane":
        n = np.asarray(sample.normal, float)
        frame = _look_at(c, list(np.asarray(c) + n), _orthogonal_up(n))
        return {SAMPLE_ID: {"type": "rectangle", "to_world": frame @ T().scale(sample.size / 2), **material}}
    if sample.shape == "mesh":
        kind = {".obj": "obj", ".ply": "ply"}.get(sample.file.suffix.lower())
        if kind is None:
            raise ValueError(f"sample mesh {sample.file}: expected an .obj or .ply file")
        return {
            SAMPLE_ID: {
                "type": kind,
                "filename": str(sample.file),
                "to_world": T().translate(c) @ T().scale(sample.scale),
                **material,
            }
        }
    raise ValueError(f"unknown sample shape {sample.shape!r}")


def camera_dict(camera: Camera, spp: int = 16, crop: tuple[int, int, int, int] | None = None) -> dict:
    """A sensor with a box-filtered linear film (each pixel averages its own
    area only, as a photo's pixel does). ``crop`` = (x, y, width, height)
    renders only that window of the image."""
    film = {
        "type": "hdrfilm",
        "width": int(camera.width),
        "height": int(camera.height),
        "pixel_format": "rgb",
        "rfilter": {"type": "box"},
    }
    if crop is not None:
        x, y, w, h = (int(v) for v in crop)
        film.update(crop_offset_x=x, crop_offset_y=y, crop_width=w, crop_height=h)
    to_world = _look_at(camera.position, camera.target, camera.up)
    sampler = {"type": "independent", "sample_count": int(spp)}
    if camera.type == "perspective":
        return {
            "type": "perspective",
            "fov": float(camera.fov),
            "fov_axis": camera.fov_axis,
            "to_world": to_world,
            "film": film,
            "sampler": sampler,
        }
    # Mitsuba's orthographic camera sees [-1, 1] along the film's x axis
    # (scaled by the aspect ratio along y), so scale by the half width.
    s = float(camera.half_width)
    return {
        "type": "orthographic",
        "to_world": to_world @ mi.ScalarTransform4f().scale([s, s, 1.0]),
        "film": film,
        "sampler": sampler,
    }


def light_dict(light: Light) -> dict:
    """The Mitsuba emitter (or emitting shape) of one rig light."""
    t = light.type
    if t == "point":
        return {"type": "point", "position": list(light.position), "intensity": _rgb(light.intensity)}
    if t == "spot":
        return {
            "type": "spot",
            "to_world": _look_at(light.position, light.target, _orthogonal_up(np.subtract(light.target, light.position))),
            "intensity": _rgb(light.intensity),
            "cutoff_angle": float(light.cutoff_angle),
            "beam_width": float(light.beam_width),
        }
    if t == "directional":
        return {"type": "directional", "direction": list(light.direction), "irradiance": _rgb(light.irradiance)}
    if t == "area":
        d = np.subtract(light.target, light.position)
        return {
            "type": "rectangle",
            "to_world": _look_at(light.position, light.target, _orthogonal_up(d))
            @ mi.ScalarTransform4f().scale(light.size / 2),
            "emitter": {"type": "area", "radiance": _rgb(light.radiance)},
        }
    if t == "envmap":
        d = {"type": "envmap", "filename": str(light.file), "scale": float(light.scale)}
        if light.to_world is not None:
            d["to_world"] = mi.ScalarTransform4f(np.array(light.to_world, dtype=float))
        return d
    if t == "constant":
        return {"type": "constant", "radiance": _rgb(light.radiance)}
    raise ValueError(f"unknown light type {t!r}")


def scene_dict(
    sample: Sample,
    camera: Camera,
    lights: list[Light] | tuple[Light, ...],
    material: dict,
    *,
    spp: int = 16,
    max_depth: int = 2,
    crop: tuple[int, int, int, int] | None = None,
) -> dict:
    """The full scene dict. ``material`` is ``{"bsdf": {...}}`` and/or
    ``{"emitter": {...}}``. ``max_depth`` 2 (direct light only) suffices for a
    convex, opaque sample; a concave mesh needs 3 or more for interreflections,
    glass or a transparent surface more still."""
    scene = {
        "type": "scene",
        # prb: Mitsuba's path-replay integrator, differentiable in forward and reverse mode.
        "integrator": {"type": "prb", "max_depth": int(max_depth)},
        "sensor": camera_dict(camera, spp, crop),
    }
    if "bsdf" in material:
        scene[MATERIAL_ID] = material["bsdf"]
        material = {**material, "bsdf": {"type": "ref", "id": MATERIAL_ID}}
    scene.update(sample_shapes(sample, material))
    for i, light in enumerate(lights):
        scene[f"light_{i}"] = light_dict(light)
    return scene


def coverage(sample: Sample, camera: Camera, *, spp: int = 16) -> np.ndarray:
    """The fraction of each pixel the sample covers, shape (height, width).

    The sample becomes a unit-radiance emitter in an empty scene, so a box-
    filtered pixel's value is exactly its covered fraction (up to sampling).
    """
    scene = {
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": camera_dict(camera, spp),
        **sample_shapes(sample, {"emitter": {"type": "area", "radiance": _rgb((1.0, 1.0, 1.0))}}),
    }
    image = np.asarray(mi.render(mi.load_dict(scene), spp=spp, seed=0))
    # Disks/rectangles emit on one side only: take any channel of any hit.
    return np.clip(image[..., 0], 0.0, 1.0)



def inward_facing(mesh) -> bool:
    """Whether a closed triangle mesh (every edge shared by exactly two
    triangles) has its triangles wound inward: a negative signed volume
    (the sum of v0 . (v1 x v2) / 6). Such a sample renders black, its
    normals pointing away from every camera. An open mesh (a swatch) has no
    inside to face: False."""
    vertices = np.asarray(mesh.vertex_positions_buffer(), dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(mesh.faces_buffer(), dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        return False
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    if not np.all(counts == 2):
        return False
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    volume = np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() / 6.0
    return bool(volume < 0)
