"""benchmarks/independent/envmaps.py: the map Cycles is given shows what Mitsuba's envmap shows."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.independent import envmaps  # noqa: E402


def _texels(h=8, w=16, seed=3):
    rng = np.random.default_rng(seed)
    texels = rng.random((h, w, 3)).astype(np.float32)
    texels[2, 5] = 40.0  # a small bright source, as the studio's softboxes
    return texels


def _mitsuba_eval(texels, u, v):
    """Mitsuba's own envmap at the directions of Mitsuba's (u, v)."""
    import mitsuba as mi

    emitter = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(texels)})
    phi, theta = 2 * np.pi * u, np.pi * v
    si = mi.SurfaceInteraction3f()
    si.wi = -mi.Vector3f(np.sin(phi) * np.sin(theta), np.cos(theta), -np.cos(phi) * np.sin(theta))
    return np.array(emitter.eval(si)).T  # (3, n) lanes -> (n, 3)


def _centre_lookup(texels, u, v):
    """Cycles' bilinear lookup: every texel at its centre, periodic in u."""
    h, w = texels.shape[:2]
    x, y = u * w - 0.5, np.clip(v * h - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.minimum(np.floor(y).astype(int), h - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    left, right = x0 % w, (x0 + 1) % w
    top = texels[y0, left] * (1 - fx) + texels[y0, right] * fx
    bottom = texels[y0 + 1, left] * (1 - fx) + texels[y0 + 1, right] * fx
    return top * (1 - fy) + bottom * fy


def test_the_lookup_is_mitsubas(variant):
    texels = _texels()
    rng = np.random.default_rng(0)
    u, v = rng.random(4000), rng.uniform(0.01, 0.99, 4000)
    ours = envmaps.mitsuba_lookup(texels, u, v)
    theirs = _mitsuba_eval(texels, u, v)
    assert np.abs(ours - theirs).max() < 1e-4 * texels.max()
    # and it is not the centre convention: on this small map the two differ by far more
    assert np.abs(_centre_lookup(texels, u, v) - theirs).max() > 0.1 * texels.max()


def test_cycles_sees_mitsubas_map_on_the_resampled_grid():
    texels = _texels()
    fine = envmaps.cycles_texels(texels, 16)
    rng = np.random.default_rng(1)
    u, v = rng.random(4000), rng.uniform(0.01, 0.99, 4000)
    truth = envmaps.mitsuba_lookup(texels, u, v)
    as_is = np.abs(_centre_lookup(texels, u, v) - truth)
    resampled = np.abs(_centre_lookup(fine, u, v) - truth)
    assert resampled.mean() < 0.1 * as_is.mean()
    assert resampled.max() < 0.1 * as_is.max()


def test_a_tall_map_is_given_as_it_is(tmp_path):
    from benchmarks.independent.render import write_exr

    tall = tmp_path / "tall.exr"
    write_exr(np.ones((envmaps.UPSAMPLE_TO, 2 * envmaps.UPSAMPLE_TO, 3), np.float32), tall)
    assert envmaps.for_cycles(tall, tmp_path / "maps") == tall
    small = tmp_path / "small.exr"
    write_exr(_texels(), small)
    out = envmaps.for_cycles(small, tmp_path / "maps")
    assert out != small and out.is_file()
