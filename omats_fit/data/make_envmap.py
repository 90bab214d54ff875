"""Write the environments of the conversion rig (``convert_rig.toml``):
``studio_env.exr``, a small, smooth, synthetic studio, and ``panels_env.exr``,
a room of hard-edged window panels for the rig's mirror views.

OMATS1's ``reflection`` is a mirror reflection of the surroundings, so the rig
needs surroundings for a mirror to show: a grey room, brighter overhead, a
darker floor, and two soft boxes (one warm key, one cool strip) whose
reflections tell a mirror from a blurred reflection. Everything is smooth
(Gaussian edges several pixels wide): a sharp edge would alias at the rig's
resolution and make the quadrature of the fit's deferred shading noisy.

The map is equirectangular in Mitsuba's ``envmap`` layout (local +Y up); the
rig's ``to_world`` turns local +Y to world +Z. The radiance is defined here in
world directions (z up) and sampled through the same transform.

The panels (:func:`panels_radiance`) are what an OFML application's reflection
map shows: bright rectangles with edges under a degree wide (one map pixel)
on a dim room. A mirror shows their edges; a blurred or diffuse grey shows
their average, however well its level is matched, so the mirror views tell a
metal from a dielectric whose base colour imitates the reflection's mean
(issue 21). Their edges are one pixel of a 512 x 256 map wide, and still
sub-pixel in the rig's 48-pixel views.

Run ``python omats_fit/data/make_envmap.py`` to regenerate both; the output
is deterministic. The rigs of ``configs/rigs`` make theirs with this module's
:func:`world_directions` and :func:`write_exr`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

WIDTH, HEIGHT = 256, 128
#: The rig's ``to_world`` (rotation part): local envmap axes to world axes.
TO_WORLD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
#: Soft boxes: (world direction towards the box, angular radius in degrees, RGB radiance).
BOXES = (
    ((-0.55, -0.75, 0.45), 14.0, (5.0, 4.4, 3.6)),  # warm key, front left, above
    ((0.85, 0.35, 0.15), 9.0, (2.2, 2.8, 3.6)),  # cool strip, right, behind
)


def local_directions(width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """Unit directions (height, width, 3) of the pixel centres, ``u -> phi``,
    ``v -> theta`` from local +Y, rows at their centres ``(r + 0.5) / height``
    (the usual convention; Mitsuba's ``envmap`` reads row ``r`` at
    ``r / (height - 1)``, half a row apart: ``docs/capture.md``)."""
    u = (np.arange(width) + 0.5) / width
    v = (np.arange(height) + 0.5) / height
    phi, theta = np.meshgrid(u * 2 * np.pi, v * np.pi)
    return np.stack([np.sin(phi) * np.sin(theta), np.cos(theta), -np.cos(phi) * np.sin(theta)], axis=-1)


def world_directions(width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """Unit world directions (height, width, 3) of the pixel centres of a map
    that a rig turns with :data:`TO_WORLD` (local +Y to world +Z, up)."""
    return local_directions(width, height) @ TO_WORLD.T


def radiance(d: np.ndarray) -> np.ndarray:
    """Linear RGB radiance of the studio towards world directions ``d`` (..., 3)."""
    z = d[..., 2:3]
    sky = np.array([0.55, 0.6, 0.7]) * (0.45 + 0.55 * np.clip(z, 0.0, 1.0))
    floor = np.array([0.16, 0.13, 0.1]) * np.ones_like(z)
    blend = 0.5 * (1.0 + np.tanh(z / 0.08))  # a soft horizon
    out = floor + (sky - floor) * blend
    for direction, radius, rgb in BOXES:
        c = np.asarray(direction, float)
        c /= np.linalg.norm(c)
        angle = np.arccos(np.clip(d @ c, -1.0, 1.0))[..., None]
        out = out + np.asarray(rgb) * np.exp(-0.5 * (angle / np.radians(radius)) ** 4)
    return out


#: Window panels: (azimuth, elevation) of the centre in degrees (world,
#: azimuth from +x towards +y), half width and half height in degrees, RGB
#: radiance. Placed so that both mirror views see several edges on the sphere.
PANELS = (
    ((-100.0, 15.0), 12.0, 20.0, (4.0, 4.0, 4.0)),  # behind the front camera, left
    ((-70.0, 40.0), 8.0, 8.0, (3.0, 3.2, 3.6)),
    ((-125.0, -5.0), 6.0, 14.0, (2.5, 2.5, 2.2)),
    ((-20.0, 25.0), 10.0, 6.0, (3.6, 3.4, 3.0)),  # towards the side camera
    ((-45.0, 5.0), 4.0, 12.0, (4.0, 4.0, 4.0)),
    ((60.0, 30.0), 15.0, 10.0, (2.5, 2.8, 3.2)),
    ((160.0, 10.0), 10.0, 15.0, (3.0, 3.0, 3.0)),
    ((0.0, 75.0), 40.0, 8.0, (3.0, 3.0, 3.0)),  # a strip overhead
)
PANELS_WIDTH, PANELS_HEIGHT = 512, 256


def panels_radiance(d: np.ndarray) -> np.ndarray:
    """Linear RGB radiance of the panel room towards world directions ``d``:
    a dim room (a hard horizon between a grey wall and a darker floor) with
    the bright rectangles of :data:`PANELS` (hard edges in azimuth and elevation)."""
    azimuth = np.degrees(np.arctan2(d[..., 1], d[..., 0]))
    elevation = np.degrees(np.arcsin(np.clip(d[..., 2], -1.0, 1.0)))
    out = np.where(elevation[..., None] >= 0.0, np.array([0.25, 0.25, 0.27]), np.array([0.08, 0.07, 0.06]))
    out = np.broadcast_to(out, d.shape).copy()
    for (az, el), half_w, half_h, rgb in PANELS:
        delta = (azimuth - az + 180.0) % 360.0 - 180.0
        inside = (np.abs(delta) <= half_w) & (np.abs(elevation - el) <= half_h)
        out[inside] = rgb
    return out


def envmap(width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """The studio as a float32 (height, width, 3) image."""
    return radiance(world_directions(width, height)).astype(np.float32)


def panels_envmap(width: int = PANELS_WIDTH, height: int = PANELS_HEIGHT) -> np.ndarray:
    """The panel room as a float32 (height, width, 3) image."""
    return panels_radiance(world_directions(width, height)).astype(np.float32)


def write_exr(out: Path, image: np.ndarray, *, half: bool = False) -> None:
    """Write ``image`` as a zip-compressed OpenEXR file, of 32-bit floats or,
    with ``half``, 16-bit ones (which stop at 65504)."""
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(image.shape[1], image.shape[0], 3, oiio.HALF if half else oiio.FLOAT)
    spec.attribute("compression", "zip")
    writer = oiio.ImageOutput.create(str(out))
    if writer is None or not writer.open(str(out), spec):
        raise SystemExit(f"cannot write {out}: {oiio.geterror()}")
    writer.write_image(image)
    writer.close()
    print(f"wrote {out} ({image.shape[1]} x {image.shape[0]}, max {image.max():.3g})")


def main(here: Path = Path(__file__).parent) -> None:
    write_exr(here / "studio_env.exr", envmap())
    write_exr(here / "panels_env.exr", panels_envmap())


if __name__ == "__main__":
    main()
