"""Whether a rig can photograph its sample: no camera or light inside it, and
each camera's view holding some of it."""

from __future__ import annotations

import math

import numpy as np

from ..forward.rig import Camera, Sample
from .limits import FAR_CLIP
from .toml_checker import TableChecker


def _point(v) -> str:
    return "(" + ", ".join(f"{x:g}" for x in v) + ")"


def _bounding_sphere(sample: Sample) -> tuple[np.ndarray, float] | None:
    """Centre and radius of a sphere around the sample; None for a mesh (its
    extent is known only once Mitsuba loads it)."""
    radius = {
        "sphere": sample.radius,
        "cube": sample.size * math.sqrt(3) / 2,
        "cylinder": math.hypot(sample.radius, sample.height / 2),
        "plane": sample.size / math.sqrt(2),
    }.get(sample.shape)
    return None if radius is None else (np.array(sample.center), radius)


def _inside(sample: Sample, point) -> bool:
    """Whether ``point`` lies inside the (solid) sample; a plane has no inside,
    and a mesh is not looked into."""
    d = np.subtract(point, sample.center)
    if sample.shape == "sphere":
        return float(np.linalg.norm(d)) < sample.radius
    if sample.shape == "cube":  # axis-aligned, as forward.scene builds it
        return float(np.max(np.abs(d))) < sample.size / 2
    if sample.shape == "cylinder":  # along z
        return math.hypot(d[0], d[1]) < sample.radius and abs(d[2]) < sample.height / 2
    return False


def check_view(c: TableChecker, camera: Camera, sample: Sample, where: str) -> None:
    """Refuse a camera inside the sample, or one that cannot see it: the
    sample's bounding sphere wholly outside the view frustum. The side of the
    image that ``fov_axis`` (or ``half_width``) does not fix is checked only
    once the camera's width and height are known."""
    check_outside(c, sample, camera.position, where, "the camera")
    bounds = _bounding_sphere(sample)
    if bounds is None:
        return
    center, radius = bounds
    forward = np.subtract(camera.target, camera.position)
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, camera.up)
    right = right / np.linalg.norm(right)
    up = np.cross(right, forward)
    d = center - np.array(camera.position)
    x, y, z = float(d @ right), float(d @ up), float(d @ forward)
    aspect = camera.height / camera.width if camera.width and camera.height else None  # height / width
    outside = z < -radius or float(np.linalg.norm(d)) - radius > FAR_CLIP
    if camera.type == "perspective":
        t = math.tan(math.radians(camera.fov / 2))
        tx, ty = (t, None if aspect is None else t * aspect) if camera.fov_axis == "x" else (
            None if aspect is None else t / aspect,
            t,
        )
        for offset, tangent in ((x, tx), (y, ty)):
            if tangent is not None:  # the distance to the side plane of the frustum through the camera
                outside |= (abs(offset) - z * tangent) / math.hypot(1.0, tangent) > radius
    else:
        half = (camera.half_width, None if aspect is None else camera.half_width * aspect)
        for offset, extent in zip((x, y), half):
            outside |= extent is not None and abs(offset) > extent + radius
    if outside:
        c.fail(
            where,
            "target",
            f"the camera at {_point(camera.position)} looking at {_point(camera.target)} cannot see the sample "
            f"(about {_point(center)}, radius {radius:g}): it is outside the field of view",
        )


def check_outside(c: TableChecker, sample: Sample, position, where: str, what: str) -> None:
    """Refuse ``what`` (a camera, a light) at ``position`` inside the sample."""
    if _inside(sample, position):
        c.fail(where, "position", f"{what} at {_point(position)} is inside the sample")
