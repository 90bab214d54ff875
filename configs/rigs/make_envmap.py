"""Write ``studio.exr``: a small synthetic studio environment for the
``envmap.toml`` rig (equirectangular, linear RGB, laid out as Mitsuba's
``envmap`` and turned z-up by the rig's ``to_world``).

    .venv/bin/python configs/rigs/make_envmap.py

Deterministic: a dim sky-to-floor gradient, a small bright warm key softbox
front right (bright enough that smooth highlights clip in 8-bit photos), a
cooler fill strip on the left and a rim light behind. 64 x 32 texels.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from omats_fit.data.make_envmap import world_directions, write_exr  # the layout of every rig's map

WIDTH, HEIGHT = 64, 32
#: (world direction towards the light, angular radius in degrees, radiance RGB)
LIGHTS = (
    ((0.55, -0.65, 0.52), 9.0, (30.0, 28.0, 25.0)),   # key softbox
    ((-0.9, -0.35, 0.25), 14.0, (3.0, 3.3, 3.8)),     # fill strip
    ((0.1, 0.75, 0.65), 10.0, (8.0, 8.0, 8.0)),       # rim
)


def studio(width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    d = world_directions(width, height)
    up = d[..., 2:3]
    sky, floor = np.array([0.10, 0.11, 0.13]), np.array([0.04, 0.035, 0.03])
    image = floor + (sky - floor) * (0.5 + 0.5 * up)
    for direction, radius, radiance in LIGHTS:
        axis = np.asarray(direction) / np.linalg.norm(direction)
        angle = np.degrees(np.arccos(np.clip(d @ axis, -1.0, 1.0)))
        weight = np.clip((radius + 1.5 - angle) / 3.0, 0.0, 1.0)[..., None]  # a soft edge, 3 degrees wide
        image = image + weight * np.asarray(radiance)
    return image.astype(np.float32)


def main() -> None:
    write_exr(Path(__file__).with_name("studio.exr"), studio(), half=True)


if __name__ == "__main__":
    main()
