"""The fixed directions of deferred shading's quadrature (:mod:`.deferred`): which lights need one,
the lanes of a set of hits, and each pixel's stratified sequence of sample points."""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

#: The R2 sequence's steps (powers of the inverse plastic number): shifted by
#: a random offset, any run of n of its points is spread like a stratified set.
R2_STEP = (0.7548776662466927, 0.5698402909980532)
#: Its 1D counterpart (the inverse golden ratio).
GOLDEN = 0.6180339887498949
#: Lights that need no quadrature: one sample gives their exact contribution.
DELTA_LIGHTS = ("point", "spot", "directional")


def _is_delta(emitter: mi.Emitter) -> bool:
    flags = emitter.flags()
    return bool(flags & (mi.EmitterFlags.DeltaPosition | mi.EmitterFlags.DeltaDirection))


def _lanes_per_hit(n_hits: int, n: int) -> tuple[mi.UInt32, mi.UInt32]:
    """``n`` lanes per hit, hit-major: each lane's hit, and its rank among the hit's."""
    lane = dr.arange(mi.UInt32, n_hits * n)
    hit = lane // n
    return hit, lane - hit * n


@dataclass(frozen=True)
class _Strata:
    """Where a set of hits lie in their pixels (``pixel``, ``subpixel`` of
    ``per_pixel``; ``n_pixels`` in the window), to spread each pixel's
    samples: sample ``j`` of a hit is number ``subpixel * n + j`` of its
    pixel's sequence. Points ``j`` of the R2 sequence (and of the golden
    ratio's in 1D) shifted by a random ``shift`` per pixel, mod 1: any run of
    them covers the unit square like a stratified set, and each is uniform
    on its own, so the quadrature stays unbiased (a Cranley-Patterson
    rotation of a lattice)."""

    pixel: mi.UInt32
    subpixel: mi.UInt32
    per_pixel: int
    n_pixels: int

    def _index(self, hit: mi.UInt32, j: mi.UInt32, n: int) -> mi.Float:
        return mi.Float(dr.gather(mi.UInt32, self.subpixel, hit) * n + j + 1)

    def point(self, shift: mi.Point2f, hit: mi.UInt32, j: mi.UInt32, n: int) -> mi.Point2f:
        point = dr.gather(mi.Point2f, shift, dr.gather(mi.UInt32, self.pixel, hit)) + self._index(hit, j, n) * mi.Point2f(*R2_STEP)
        return point - dr.floor(point)

    def choice(self, shift: mi.Float, hit: mi.UInt32, j: mi.UInt32, n: int) -> mi.Float:
        value = dr.gather(mi.Float, shift, dr.gather(mi.UInt32, self.pixel, hit)) + self._index(hit, j, n) * GOLDEN
        return value - dr.floor(value)


def _keep(hit, wo, factor):
    """The lanes whose factor is not zero (shadowed or unlit ones add nothing)."""
    keep = dr.compress(dr.any(factor != 0.0))
    return dr.gather(mi.UInt32, hit, keep), dr.gather(mi.Vector3f, wo, keep), dr.gather(mi.Color3f, factor, keep)
