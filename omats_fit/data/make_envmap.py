"""Write ``studio_env.exr``, the environment of the conversion rig
(``convert_rig.toml``): a small, smooth, synthetic studio.

OMATS1's ``reflection`` is a mirror reflection of the surroundings, so the rig
needs surroundings for a mirror to show: a grey room, brighter overhead, a
darker floor, and two soft boxes (one warm key, one cool strip) whose
reflections tell a mirror from a blurred reflection. Everything is smooth
(Gaussian edges several pixels wide): a sharp edge would alias at the rig's
resolution and make the quadrature of the fit's deferred shading noisy.

The map is equirectangular in Mitsuba's ``envmap`` layout (local +Y up); the
rig's ``to_world`` turns local +Y to world +Z. The radiance is defined here in
world directions (z up) and sampled through the same transform.

Run ``python omats_fit/data/make_envmap.py`` to regenerate it; the output is
deterministic.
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
    """Unit directions (height, width, 3) of the pixel centres, as Mitsuba's
    ``envmap`` maps them: ``u -> phi``, ``v -> theta`` from local +Y."""
    u = (np.arange(width) + 0.5) / width
    v = (np.arange(height) + 0.5) / height
    phi, theta = np.meshgrid(u * 2 * np.pi, v * np.pi)
    return np.stack([np.sin(phi) * np.sin(theta), np.cos(theta), -np.cos(phi) * np.sin(theta)], axis=-1)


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


def envmap(width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """The studio as a float32 (height, width, 3) image."""
    world = local_directions(width, height) @ TO_WORLD.T
    return radiance(world).astype(np.float32)


def main(out: Path = Path(__file__).with_name("studio_env.exr")) -> None:
    import OpenImageIO as oiio

    image = envmap()
    spec = oiio.ImageSpec(image.shape[1], image.shape[0], 3, oiio.FLOAT)
    spec.attribute("compression", "zip")
    writer = oiio.ImageOutput.create(str(out))
    if writer is None or not writer.open(str(out), spec):
        raise SystemExit(f"cannot write {out}: {oiio.geterror()}")
    writer.write_image(image)
    writer.close()
    print(f"wrote {out} ({image.shape[1]} x {image.shape[0]})")


if __name__ == "__main__":
    main()
