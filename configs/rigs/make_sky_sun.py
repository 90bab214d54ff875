"""Write ``sky_sun.exr``: a clear sky with a sun, for the ``sky_sun.toml`` rig
(equirectangular, linear RGB, laid out as Mitsuba's ``envmap`` and turned z-up
by the rig's ``to_world``, as every rig's map: ``omats_fit/data/make_envmap.py``).

    .venv/bin/python configs/rigs/make_sky_sun.py

Deterministic. A sky brighter at the horizon than at the zenith (radiance
about 0.5 to 1), a dim ground (0.12), and a sun of 0.5 degrees' diameter, 38
degrees up, front right of the camera, of radiance 5e4: about 6e4 times the
sky beside it, and 3 W/m^2 of irradiance, as much as the rest of the sky
together. This is the hard case of issue 20: a small, very bright region that
a fixed quadrature of the environment misses or overweights. 2048 x 1024
texels, so that the sun covers a few of them (0.18 degrees each).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from omats_fit.data.make_envmap import world_directions, write_exr  # the layout of every rig's map

WIDTH, HEIGHT = 2048, 1024
#: World direction towards the sun (z up; the camera looks along +y).
SUN_DIRECTION = (0.45, -0.62, 0.64)
SUN_DIAMETER_DEG = 0.5
SUN_RADIANCE = (5.2e4, 5.0e4, 4.6e4)


def sky_with_sun(width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    d = world_directions(width, height)
    up = d[..., 2:3]
    zenith, horizon, ground = np.array([0.35, 0.5, 0.8]), np.array([0.9, 0.95, 1.0]), np.array([0.12, 0.11, 0.1])
    t = np.clip(up, 0.0, 1.0) ** 0.5
    sky = horizon + (zenith - horizon) * t
    image = np.where(up > 0.0, sky, ground)
    sun = np.asarray(SUN_DIRECTION) / np.linalg.norm(SUN_DIRECTION)
    angle = np.degrees(np.arccos(np.clip(d @ sun, -1.0, 1.0)))
    image = np.where((angle < SUN_DIAMETER_DEG / 2)[..., None], np.asarray(SUN_RADIANCE), image)
    return image.astype(np.float32)


def main() -> None:
    image = sky_with_sun()
    write_exr(Path(__file__).with_name("sky_sun.exr"), image)  # not half floats: they stop at 65504
    print(f"sun texels {int((image[..., 0] > 1e3).sum())}")


if __name__ == "__main__":
    main()
