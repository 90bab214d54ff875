"""The environment map as Cycles must see it to draw what omats-fit's rig holds.

Mitsuba 3's ``envmap`` (omats-fit's renderer) and Blender's Environment
Texture read the same equirectangular file slightly differently:

* Mitsuba interpolates bilinearly with the first row *at* the pole (v = 0)
  and the last at the other (v = 1): row r lies at polar angle r / (H - 1) pi;
  columns at their centres, (c + 0.5) / W, periodic.
* Cycles interpolates with every texel at its centre: row r at (r + 0.5) / H pi.

The two agree within half a row, which is nothing on a 1024-row sky (0.09
degrees) but 2.8 degrees on the 32 x 64 studio map, whose softboxes are 3
texels wide: a chrome sphere's reflection of them moves by a pixel, and a
polished material's highlights differ by 12 to 21 % RMS (measured:
``results_independent.md``). So Cycles gets :func:`for_cycles`'s map: Mitsuba's
own lookup (:func:`mitsuba_lookup`, checked against Mitsuba's ``eval`` in
``tests/test_independent_envmaps.py``) sampled at the centres of a grid
:data:`UPSAMPLE_TO` rows tall, which Cycles' bilinear lookup then reproduces.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

#: Maps shorter than this are resampled to at least this many rows for Cycles
#: (half a row of the original is then 1/32 of a degree or less); taller ones
#: are given as they are (half a row: at most 0.18 degrees).
UPSAMPLE_TO = 512


def mitsuba_lookup(texels: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Mitsuba 3's ``envmap`` texel lookup at Mitsuba's (u, v) (its local
    frame: u = atan2(x, -z) / 2 pi, v = acos(y) / pi), both in [0, 1]:
    bilinear, columns at their centres and periodic, rows from the first at
    v = 0 to the last at v = 1."""
    h, w = texels.shape[:2]
    x = np.asarray(u, float) * w - 0.5
    y = np.clip(np.asarray(v, float) * (h - 1), 0, h - 1)
    x0 = np.floor(x).astype(int)
    y0 = np.minimum(np.floor(y).astype(int), h - 2)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    left, right = x0 % w, (x0 + 1) % w
    top = texels[y0, left] * (1 - fx) + texels[y0, right] * fx
    bottom = texels[y0 + 1, left] * (1 - fx) + texels[y0 + 1, right] * fx
    return top * (1 - fy) + bottom * fy


def cycles_texels(texels: np.ndarray, factor: int) -> np.ndarray:
    """Mitsuba's lookup at the texel centres of a map ``factor`` times finer:
    what Cycles' centre-sampled lookup of that map gives back."""
    h, w = texels.shape[:2]
    v = (np.arange(h * factor) + 0.5) / (h * factor)
    u = (np.arange(w * factor) + 0.5) / (w * factor)
    return mitsuba_lookup(texels, u[None, :], v[:, None]).astype(np.float32)


def for_cycles(file: Path, out_dir: Path) -> Path:
    """The map Cycles is given for ``file``: the file itself when it is
    tall enough, else its resampled copy under ``out_dir`` (made once)."""
    from .exr import read_exr, write_exr

    texels = read_exr(file)
    factor = math.ceil(UPSAMPLE_TO / texels.shape[0])
    if factor <= 1:
        return file
    out = out_dir / f"{file.stem}_cycles_x{factor}.exr"
    if not out.is_file():
        out_dir.mkdir(parents=True, exist_ok=True)
        write_exr(cycles_texels(texels, factor), out)
    return out
