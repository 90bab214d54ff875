"""Deferred shading's kernel and its sums (:mod:`.deferred`): the BSDF times each lane's fixed factor
(with its forward-mode derivatives, in one frozen kernel), the views' lanes merged and ordered by
pixel, and the lanes summed into pixels deterministically."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ._prb_tangents import Tangents



def _shading_passes(bsdf: mi.BSDF, si: mi.SurfaceInteraction3f, hit: mi.UInt32, wo: mi.Vector3f, factor: mi.Color3f,
                    sources: tuple) -> list[mi.Color3f]:
    """Per lane, ``bsdf``'s value times ``factor``, and its derivative along
    each ``(key, tangent)`` of ``sources`` (forward mode, one tangent seeded
    at a time), in one kernel. :class:`DeferredRenderer` freezes it
    (``dr.freeze``): later calls replay the recorded kernel with the BSDF's
    current values instead of tracing the BSDF's Python again for every pass
    (about 5 of a Jacobian's 18 ms on the lacquer)."""
    tangents = Tangents.of(mi.traverse(bsdf), sources)
    ctx = mi.BSDFContext()
    with dr.suspend_grad():
        si = dr.gather(mi.SurfaceInteraction3f, si, hit)
        outputs = [bsdf.eval(ctx, si, wo) * factor]
    tangents.enable()
    try:
        for k in range(tangents.n):
            tangents.seed(k)
            shaded = bsdf.eval(ctx, si, wo) * factor
            dr.forward_to(shaded)
            outputs.append(dr.grad(shaded))
    finally:
        tangents.disable()
    dr.eval(*outputs)
    return outputs


@dataclass
class _Merged:
    """Every view's lanes as one set: hit and pixel indices offset per view."""

    si: mi.SurfaceInteraction3f
    hit: mi.UInt32
    wo: mi.Vector3f
    factor: mi.Color3f
    pixel: mi.UInt32
    n_pixels: int


def _merge(views: list) -> _Merged:  # of deferred._Lanes
    parts = [(part, offset) for v, offset in zip(views, np.cumsum([0] + [v.n_pixels for v in views])) for part in v.parts]
    if len(parts) == 1:
        p = parts[0][0]
        return _by_pixel(_Merged(p.si, p.hit, p.wo, p.factor, p.pixel, views[0].n_pixels))
    unique, offsets, start = [], {}, 0
    for part, _ in parts:
        if id(part.si) not in offsets:
            offsets[id(part.si)] = start
            unique.append(part.si)
            start += dr.width(part.si)
    merged = _Merged(
        si=_concat(unique),
        hit=_jit(mi.UInt32, np.concatenate([np.array(p.hit, np.uint32) + offsets[id(p.si)] for p, _ in parts])),
        wo=_concat([p.wo for p, _ in parts]),
        factor=_concat([p.factor for p, _ in parts]),
        pixel=_jit(mi.UInt32, np.concatenate([np.array(p.pixel, np.uint32) + int(o) for p, o in parts])),
        n_pixels=int(sum(v.n_pixels for v in views)),
    )
    dr.eval(merged.si, merged.hit, merged.wo, merged.factor, merged.pixel)
    return _by_pixel(merged)


def _by_pixel(lanes: _Merged) -> _Merged:
    """``lanes`` reordered by pixel, each pixel's in their order before: a
    pixel's lanes are then contiguous, for :func:`_sum_lanes`."""
    order = np.argsort(np.asarray(lanes.pixel), kind="stable").astype(np.uint32)
    if np.array_equal(order, np.arange(order.size)):
        return lanes
    order = _jit(mi.UInt32, order)
    out = _Merged(lanes.si, dr.gather(mi.UInt32, lanes.hit, order), dr.gather(mi.Vector3f, lanes.wo, order),
                  dr.gather(mi.Color3f, lanes.factor, order), dr.gather(mi.UInt32, lanes.pixel, order), lanes.n_pixels)
    dr.eval(out.hit, out.wo, out.factor, out.pixel)
    return out


def _concat(arrays: list):
    """Dr.Jit arrays, or structs (``SurfaceInteraction3f``), joined along
    their lanes: each array scattered into its place, one launch of one
    kernel each. The offsets are opaque, so any sizes and any number of
    arrays share the kernel (``dr.concat`` bakes each size into a kernel of
    its own; one kernel that selected among all the arrays grew with their
    number: 48 photos' G-buffers took a kernel of 3,000 operations, compiled
    for that count of photos alone)."""
    if len(arrays) == 1:
        return arrays[0]
    cls, sizes = type(arrays[0]), [dr.width(a) for a in arrays]
    dr.eval(*arrays)  # together, in one kernel: each would otherwise recompute what they share
    out, start = dr.zeros(cls, sum(sizes)), 0
    dr.eval(out)
    for array, size in zip(arrays, sizes):
        if size:  # (Dr.Jit scatters no lanes only with an error)
            dr.scatter(out, array, dr.arange(mi.UInt32, size) + dr.opaque(mi.UInt32, start))
            dr.eval(out)
        start += size
    return out


def _pixel_sum(value: mi.Color3f, pixel: mi.UInt32, n_pixels: int) -> np.ndarray:
    """Per-lane colours summed per pixel, (n_pixels, 3), deterministically."""
    return _bincount(np.asarray(pixel), _numpy(value), n_pixels)


@dataclass(frozen=True)
class _Segments:
    """Where each of ``n`` pixels' lanes lie among lanes ordered by pixel
    (:func:`_by_pixel`): from ``starts``, ``counts`` of them."""

    starts: mi.UInt32
    counts: mi.UInt32
    n: int

    @classmethod
    def of(cls, index: np.ndarray, n: int) -> "_Segments":
        """From each lane's pixel ``index`` in ``range(n)``, contiguous per pixel."""
        pixels, starts, counts = np.unique(index, return_index=True, return_counts=True)
        if pixels.size and (pixels[0] < 0 or np.any(np.diff(starts) != counts[:-1])):
            raise ValueError("_Segments.of(): lanes outside the pixels, or not in pixel order")
        first, count = np.zeros(n, np.uint32), np.zeros(n, np.uint32)
        first[pixels], count[pixels] = starts, counts
        return cls(_jit(mi.UInt32, first), _jit(mi.UInt32, count), n)


def _sum_lanes(segments: _Segments, per_lane: Sequence[mi.Color3f], rows: int = 1) -> list[np.ndarray]:
    """Each of ``per_lane`` (``rows`` copies of the lanes, one after another)
    summed into its pixels, (rows, pixels, 3) in float64. One Dr.Jit
    kernel, each pixel's lanes added in lane order by one thread:
    deterministic, as Dr.Jit's atomic scatters are not, and the lanes never
    travel to NumPy (a fifth of the time of a sparse product there)."""
    if dr.width(per_lane[0]) == 0:  # no lanes (Dr.Jit gathers from none)
        return [np.zeros((rows, segments.n, 3)) for _ in per_lane]
    dr.eval(*per_lane)  # one kernel for all of them, before the sums read them
    n, n_lanes = segments.n, dr.width(per_lane[0]) // rows
    # Opaque sizes: one kernel for any number of pixels, lanes and rows.
    out, pixels = dr.arange(mi.UInt32, rows * n), dr.opaque(mi.UInt32, n)
    row = out // pixels
    pixel = out - row * pixels
    lane = row * dr.opaque(mi.UInt32, n_lanes) + dr.gather(mi.UInt32, segments.starts, pixel)
    end = lane + dr.gather(mi.UInt32, segments.counts, pixel)

    def add(lane, *totals):
        return (lane + 1, *(t + mi.Color3d(dr.gather(mi.Color3f, v, lane)) for t, v in zip(totals, per_lane)))

    _, *totals = dr.while_loop((lane, *[mi.Color3d(0.0) for _ in per_lane]), lambda lane, *_: lane < end, add)
    flat = [dr.ravel(t, order="F") for t in totals]  # (pixel, channel) order
    dr.eval(*flat)
    return [f.numpy().reshape(rows, n, 3) for f in flat]


def _bincount(index: np.ndarray, value: np.ndarray, n: int) -> np.ndarray:
    return np.stack([np.bincount(index, value[:, c], minlength=n) for c in range(3)], axis=1)


def _scalar(value) -> float | tuple:
    """A width-1 BSDF parameter (``mi.Float`` or ``mi.Color3f``) in Python."""
    array = np.array(value, np.float64).ravel()
    return float(array[0]) if array.size == 1 else tuple(float(v) for v in array)


def _numpy(color: mi.Color3f) -> np.ndarray:
    """A Dr.Jit colour array as float64 (n, 3), channel by channel: converted
    whole, Dr.Jit copies it into one buffer in a kernel with its width as a
    literal, one kernel per lane count."""
    dr.eval(color)
    return np.stack([np.asarray(channel, np.float64) for channel in color], axis=1)


#: Dr.Jit reads a NumPy array in place and compiles its loads for the
#: alignment it finds: vector loads where the buffer is aligned, byte loads
#: where not. NumPy's buffers fall either way from run to run, so the same
#: kernel was compiled twice in a fit, and missed the disk cache of earlier runs.
_ALIGNMENT = 64


def _jit(cls, array) -> "mi.UInt32 | mi.Bool | mi.Float":
    """``cls(array)`` (``mi.UInt32``, ``mi.Bool`` or ``mi.Float``) from a buffer
    aligned to :data:`_ALIGNMENT`, copied into one if it is not."""
    dtype = np.bool_ if cls is mi.Bool else np.float32 if cls is mi.Float else np.uint32
    array = np.ascontiguousarray(array, dtype)
    if array.ctypes.data % _ALIGNMENT:
        buffer = np.empty(array.nbytes + _ALIGNMENT, np.uint8)
        start = -buffer.ctypes.data % _ALIGNMENT
        aligned = buffer[start : start + array.nbytes].view(dtype)
        aligned[:] = array.ravel()
        array = aligned.reshape(array.shape)
    return cls(array)
