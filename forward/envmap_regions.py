"""An environment map's bright regions (a sun, a strobe, a softbox) split off as lights of their own,
for deferred shading's quadrature (:mod:`.deferred`): each region gets a fixed share of a hit's
directions, in proportion to its power, and its mirror reflection gets highlight pixels."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

#: An environment map's texels brighter than this many times its median
#: radiance (a sun, a strobe, a softbox) are split off as lights of their own
#: (one per connected region), each given a fixed share of every hit's
#: directions (its share of the power); the rest of the map keeps the others. Under a sky with a
#: 0.5-degree sun 6e4 times as bright, the importance-sampled map sent a
#: random number of each hit's directions to the sun, and 4 x 4 blocks of a
#: rough metal came out about 3 % off the path tracer.
BRIGHT_RATIO = 30.0
#: At most this many bright regions become lights (the most powerful); the
#: others stay in the map.
MAX_BRIGHT_REGIONS = 4
#: A bright region wider than this (radians) has no highlight pixels: a
#: mirror would show its edges in too many pixels to shade them all finely.
MAX_SPOT_RADIUS = np.radians(20.0)


@dataclass(frozen=True)
class _Region:
    """A bright region of an environment map, split off as a light: an
    ``envmap`` emitter of its texels alone (zero elsewhere), the world
    direction of its centre and its angular radius (radians; for
    :func:`_highlight_pixels`), and its share of the map's power: the share
    of the light's own directions it gets. (An equal share for each region
    and the rest left the studio's three softboxes, three quarters of its
    power, 2.7 % to 3.1 % RMS off the path tracer in 4 x 4 blocks at 128
    directions per pixel; in proportion to power 1.1 % to 1.2 %, the path
    tracer's own noise 0.9 %.)"""

    emitter: mi.Emitter
    centre: tuple[float, float, float]
    radius: float
    share: float


@dataclass(frozen=True)
class _Split:
    """An environment map as its bright regions and the rest: ``rest`` is
    the map with the regions' texels at zero (None where nothing is left).
    Mitsuba's envmap interpolates its texels bilinearly, so the parts'
    radiances sum to the map's exactly."""

    rest: mi.Emitter | None
    regions: tuple[_Region, ...]


def _environment_split(lights) -> _Split | None:
    """The bright regions of the environment map among ``lights`` (a view's
    rig lights; a scene has one at most), or None where there is none."""
    maps = [light for light in lights if light.type == "envmap"]
    return _split_map(maps[0]) if maps else None


@functools.lru_cache(maxsize=4)
def _split_map(light) -> _Split | None:
    """:class:`_Split` of one ``envmap`` rig light (kept: a fit builds several
    renderers of the same lights). Bright texels (:data:`BRIGHT_RATIO`) are
    grouped into 8-connected regions; the :data:`MAX_BRIGHT_REGIONS` of most
    power become lights."""
    from scipy import ndimage

    from .scene import light_dict

    spec = light_dict(light)
    params = mi.traverse(mi.load_dict(spec))
    texels = np.array(params["data"])[:, 1:-1, :3]  # Mitsuba pads a column each side for the wrap
    height, width = texels.shape[:2]
    luminance = texels @ np.array([0.2126, 0.7152, 0.0722])
    solid_angle = np.sin((np.arange(height) + 0.5) / height * np.pi)[:, None]  # per texel, up to a constant
    labels, n = ndimage.label(luminance > BRIGHT_RATIO * np.median(luminance), structure=np.ones((3, 3)))
    if n == 0:
        return None
    power = ndimage.sum_labels(luminance * solid_angle, labels, index=np.arange(1, n + 1))
    total = float((luminance * solid_angle).sum())
    kept = 1 + np.argsort(power)[::-1][:MAX_BRIGHT_REGIONS]

    def envmap(data: np.ndarray) -> mi.Emitter:
        return mi.load_dict({**{k: v for k, v in spec.items() if k != "filename"}, "bitmap": mi.Bitmap(data.astype(np.float32))})

    regions = []
    for label in kept:
        inside = (labels == label)[..., None]
        emitter = envmap(np.where(inside, texels, 0.0))
        # Its centre: the mean of directions drawn in proportion to its power.
        u = (np.stack(np.meshgrid(np.arange(16), np.arange(16)), -1).reshape(-1, 2) + 0.5) / 16
        ds, _ = emitter.sample_direction(dr.zeros(mi.Interaction3f, len(u)), mi.Point2f(u.T.astype(np.float32)), True)
        directions = np.array(ds.d)
        centre = directions.mean(axis=1)
        centre /= np.linalg.norm(centre)
        radius = float(np.arccos(np.clip(centre @ directions, -1.0, 1.0)).max())
        regions.append(_Region(emitter, tuple(float(c) for c in centre), radius, float(power[label - 1] / total)))
    rest = np.where(np.isin(labels, kept)[..., None], 0.0, texels)
    return _Split(envmap(rest) if rest.any() else None, tuple(regions))
