"""Deferred shading: a deterministic forward model for samples without interreflection.

A convex sample (or one that only shadows itself) sends the camera light that
bounced once: every pixel is the mean over its subpixels of
``sum over light samples of f(wi, wo) L(wo) / q(wo)``. Everything except
``f`` is fixed for a fit, because geometry, camera and lights are known:

1. **Per view, once**: camera rays through k x k stratified subpixel positions
   of every pixel (the film's box filter), intersected with the scene; the
   hits on the sample keep their ``SurfaceInteraction`` (position, shading
   frame, uv for texture maps). Rays that miss or hit a light keep the
   radiance they see, which is constant: the *background*. Pixels where a
   light's mirror reflection falls (*highlight pixels*) are shaded at
   ``HIGHLIGHT_FACTOR`` times as many positions per side instead: a lobe
   narrower than a pixel would alias at k x k fixed positions. A lobe
   narrower than even their spacing still would, so GGX alpha is floored at
   that spacing (``alpha_floor``): such lobes all look alike, as they do in
   a photo of pixels that size.
2. **Per light, once**: point, spot and directional lights are exact (one
   sample). Area, constant and envmap lights get ``n_light_samples`` fixed
   directions per pixel, shared among its subpixels' hits, half from the
   emitter's ``sample_direction`` and half from a mixture of the BSDF at
   its values then and GGX directions (:data:`MIXTURE_ROUGHNESS`), weighted
   by the balance heuristic (``1 / (N_e p_e + N_b p_b)``): a quadrature that
   stays unbiased for any material values, samples any roughness's lobe
   well, and uses the same directions at every solver step (common random
   numbers). Each pixel's directions of each kind are a stratified set (a
   lattice shifted at random per pixel), not independent draws.
   An environment map's bright regions (a sun, a strobe, a softbox:
   texels :data:`BRIGHT_RATIO` times its median) are split off as lights of
   their own, each with a fixed number of the light's directions, and the
   rest of the map keeps the others. Drawn from the whole map, the number of
   a hit's directions that found a 0.5-degree sun holding half the light was
   random, and so was each pixel's brightness (2 % to 6 % in 4 x 4 blocks
   against the path tracer); a region's own directions sample its disc, not
   its centre, so a lobe narrower than the sun still sees all of it, and the
   mixture's BSDF directions carry such a lobe where the two overlap. Their
   mirror reflections get highlight pixels, as point lights do.
   Visibility comes from one ``ray_test`` (or ray cast, for BSDF directions)
   per sample.
3. **Per evaluation**: the BSDF plugin's own ``eval`` (``omats2``, ``omats1``,
   texture maps) on every (hit, direction) pair, times the fixed factor,
   summed into pixels. There is one BRDF, the plugin's.

The Jacobian is Dr.Jit forward mode, one pass per tangent, over the same few
kernels. Nothing here is random after construction, so the same values give
bit-identical images.

This module is the renderer (steps 1 and 2, and the mixture half of the
quadrature); the jobs it calls are apart: an environment map's bright regions
(:mod:`.envmap_regions`), the quadrature's lanes and stratified points
(:mod:`.quadrature`), and the shading kernel with its per-pixel sums
(:mod:`.lane_sums`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ._prb_tangents import FREEZE_WARN_AFTER
from .constants import ALPHA_MIN
# The split-off jobs; their names stay importable from here.
from .envmap_regions import BRIGHT_RATIO, MAX_BRIGHT_REGIONS, MAX_SPOT_RADIUS, _environment_split, _Region, _Split, _split_map  # noqa: F401
from .lane_sums import (_bincount, _by_pixel, _concat, _jit, _merge, _Merged, _numpy, _pixel_sum, _scalar,  # noqa: F401
                        _Segments, _shading_passes, _sum_lanes)
from .quadrature import DELTA_LIGHTS, GOLDEN, R2_STEP, _is_delta, _keep, _lanes_per_hit, _Strata  # noqa: F401
from .render import View, ViewRenderer, _columns, _stack_columns
from .rig import Sample

#: Subpixels per pixel side: 2 x 2 positions per pixel resolve silhouettes and
#: the box filter as well as the fit needs (edge pixels carry no weight).
DEFAULT_SUBPIXELS = 2
#: Directions per pixel for each area, constant or envmap light (half from
#: the emitter, half from the mixture below), shared among its subpixels' hits: the
#: subpixels resolve the box filter, and the quadrature's error depends on the
#: directions per pixel, so more subpixels need not cost more lanes. (Under
#: the sky with a sun, at 128 px, 4 x 4 blocks of polished, rough and very
#: rough metals came 0.9 % to 1.4 % RMS off the path tracer at 128, 0.6 % to
#: 0.7 % at 256, 0.4 % to 0.5 % at 512; benchmarks/results_deferred_sky.md.)
DEFAULT_LIGHT_SAMPLES = 256
#: The BSDF half of an area or environment light's directions is half from
#: the BSDF at its values when the renderer is built and half from GGX
#: reflections at these perceptual roughnesses, picked alike: the first
#: serves materials near those values, the others any smooth one. (From the
#: BSDF alone, drawn at a rough dielectric's values, the directions missed a
#: mirror's reflection of the environment: roughness 0 came back 0.13, with
#: the truth's loss 7.5x lower. From a fixed mixture alone, a coated rough
#: metal's search, at 32 directions per pixel, fell into a dielectric.)
MIXTURE_ROUGHNESS = (0.0, 0.1, 0.25)
#: Lanes shaded in one kernel when many points are shaded at once
#: (:meth:`DeferredRenderer.render_pixels_at`): about 100 MB of lanes.
BATCH_LANES = 2_000_000
#: Highlight pixels get this many times the subpixels per side. A clear coat
#: or a polished metal has a highlight smaller than a pixel, and k x k fixed
#: positions either miss it or hit its peak: on a coat of roughness 0.054 at
#: 128 px the fit returned clearcoat 0.71 for 0.92 at k = 2 (0.92 at k = 8).
HIGHLIGHT_FACTOR = 8


@dataclass
class _GBuffer:
    """One camera's rays through the subpixels of its window, and the hits on
    the sample among them (``hits``, with their pixel and sensor weight)."""

    ray: mi.Ray3f
    weight: mi.Spectrum
    pixel: mi.UInt32
    on_sample: mi.Bool
    shape: tuple[int, int]
    hits: mi.SurfaceInteraction3f
    hit_pixel: mi.UInt32
    hit_weight: mi.Spectrum
    hit_pixel_np: np.ndarray  # hit_pixel in NumPy
    hit_subpixel_np: np.ndarray  # per hit, which of its pixel's k x k positions it is
    coverage: np.ndarray  # per pixel of the window: the fraction of its subpixels on the sample


@dataclass
class _Look:
    """What one view sees of its G-buffer (flat, per pixel of the window)."""

    background: np.ndarray  # (pixels, 3)
    covered: np.ndarray
    shaded: np.ndarray  # bool: the pixels the view shades
    highlights: np.ndarray  # bool: those shaded at the finer positions
    spacing: float


@dataclass
class _Part:
    """Fixed light samples on one set of hits: per (hit, light direction)
    lane, the hit it belongs to, the direction in the hit's local frame, the
    factor ``L visibility / q`` the BSDF value is multiplied by (the
    subpixel's share of its pixel included), and the pixel it lands in."""

    si: mi.SurfaceInteraction3f  # one per hit
    hit: mi.UInt32  # per lane: index into ``si``
    wo: mi.Vector3f  # per lane, local frame
    factor: mi.Color3f  # per lane
    pixel: mi.UInt32  # per lane: index of the pixel


@dataclass
class _Lanes:
    """What one view's shading needs, fixed for the fit: its lanes on the
    G-buffer (shared by views that see the sample alike) and on its own
    highlight pixels' hits."""

    parts: list[_Part]
    n_pixels: int
    shape: tuple[int, int]  # (height, width) of the rendered window
    background: np.ndarray  # (height, width, 3): what misses and lights add
    coverage: np.ndarray  # (height, width): fraction of subpixels on the sample
    highlights: np.ndarray  # (height, width) bool: shaded at more subpixels
    spacing: float  # typical angle between the half vectors of neighbouring highlight positions (0: none)

    @property
    def si(self) -> mi.SurfaceInteraction3f:
        """The G-buffer's hits."""
        return self.parts[0].si


class DeferredRenderer(ViewRenderer):
    """Deferred shading of the sample in every view, with one shared material.

    The interface is :class:`ViewRenderer`'s (``set``, ``render``,
    ``jacobian``); ``spp`` and ``seed`` are accepted and ignored, since the
    quadrature is fixed at construction.

    Parameters
    ----------
    sample, views, bsdf
        As for :class:`ViewRenderer`.
    subpixels : int
        k: k x k fixed, stratified ray positions per pixel.
    highlight_factor : int
        Highlight pixels get ``highlight_factor * k`` positions per side
        (1: none are treated apart).
    n_light_samples : int
        Directions per pixel for each area, constant or envmap light (at
        least 2 per hit).
    seed : int
        Seed of those directions.
    pixel_masks : sequence of bool arrays (height, width), optional
        Per view, the pixels of its window to shade; the others show only the
        background. A fit shades only the pixels it compares (a pixel budget).
    """

    stochastic = False

    def __init__(
        self,
        sample: Sample,
        views: Sequence[View],
        bsdf: dict,
        *,
        subpixels: int = DEFAULT_SUBPIXELS,
        highlight_factor: int = HIGHLIGHT_FACTOR,
        n_light_samples: int = DEFAULT_LIGHT_SAMPLES,
        seed: int = 0,
        pixel_masks: Sequence[np.ndarray] | None = None,
    ):
        super().__init__(sample, views, bsdf, max_depth=2)
        self.subpixels = int(subpixels)
        self.highlight_subpixels = max(1, int(highlight_factor)) * self.subpixels
        self.n_light_samples = max(2, int(n_light_samples) // 2 * 2)
        masks = [None] * len(self.views) if pixel_masks is None else list(pixel_masks)
        # Views with the same camera and window (a light stage: one camera, a
        # light per photo) share one G-buffer, of the pixels any of them shades.
        unions, scenes = {}, {}
        for scene, view, mask in zip(self.scenes, self.views, masks):
            key = (view.camera, view.crop)
            scenes.setdefault(key, scene)
            if mask is None or unions.get(key, 0) is None:
                unions[key] = None
            else:
                unions[key] = np.asarray(mask, bool) | unions.get(key, False)
        gbuffers = {key: self._gbuffer(scenes[key], self.subpixels, mask=union) for key, union in unions.items()}
        keys = [(view.camera, view.crop) for view in self.views]
        splits = [_environment_split(view.lights) for view in self.views]
        looks = [self._look(scene, gbuffers[key], mask, split) for scene, key, mask, split in zip(self.scenes, keys, masks, splits)]
        # Their highlight pixels too share one G-buffer, at the finer positions.
        fine = {}
        for key, look in zip(keys, looks):
            fine[key] = fine.get(key, False) | look.highlights
        fine = {key: self._gbuffer(scenes[key], self.highlight_subpixels, pixels=np.flatnonzero(union)) if union.any() else None
                for key, union in fine.items()}
        bsdfs = [next(s.bsdf() for s in scene.shapes() if not s.is_emitter()) for scene in self.scenes]
        #: GGX alpha's floor: the spacing of the highlight positions, in
        #: radians of half vector (the widest of the views), where the BSDF has one.
        self.alpha_floor = max([look.spacing for look in looks] + [getattr(bsdfs[0], "alpha_min", 0.0)])
        for bsdf in bsdfs:  # before the light samples: the BSDF's own directions follow the floor too
            if hasattr(bsdf, "alpha_min"):  # opaque: a literal would compile new kernels for each floor
                bsdf.alpha_min = dr.opaque(mi.Float, self.alpha_floor)
        self._bsdf = bsdfs[0]
        #: Per view, the pixels shaded (None: all); see :meth:`render_pixels`.
        self.pixel_masks = None if pixel_masks is None else [np.asarray(m, bool) for m in masks]
        # What the quadrature is drawn on, kept for redraw(): it depends only on the views.
        self._geometry = [(scene, gbuffers[key], fine[key], look, seed + 7919 * i, split)
                          for i, (scene, key, look, split) in enumerate(zip(self.scenes, keys, looks, splits))]
        self._draw()
        # This renderer's BSDF only: Python state of the plugin that Dr.Jit
        # does not see (which lobes it has) cannot differ between replays.
        self._frozen_passes = dr.freeze(_shading_passes, warn_after=FREEZE_WARN_AFTER)

    def _draw(self) -> None:
        """The fixed light samples of every view, at the BSDFs' values now."""
        self.lanes = [self._prepare(*geometry) for geometry in self._geometry]
        # All views are shaded together, in one kernel per pass, by the first
        # scene's BSDF (the plugins read only the geometry of a hit, never its
        # shape, so any view's hits will do).
        self._all = _merge(self.lanes)
        self._compact = self._compact_index() if self.pixel_masks is not None else None

    def redraw(self, values: dict) -> None:
        """Draw the quadrature anew with every view's BSDF at ``values``, as
        a renderer built with them would (the same directions from the same
        seeds): the camera rays, hits, backgrounds and highlight pixels are
        kept, and so are the scenes, so no kernel is compiled again (a new
        renderer's new BSDF objects compiled about ten kernels, seconds)."""
        for params in self.params:
            self._set_in(params, values)
        self._draw()

    def quadrature_arrays(self) -> dict[str, np.ndarray]:
        """The drawn light samples of every view (merged, in pixel order) as
        NumPy arrays, to keep on disk: per lane its hit, direction (local
        frame) and factor, float32 as drawn, and its pixel. The hits
        themselves, the pixels' backgrounds and the masks depend on the views
        alone. :meth:`use_quadrature_arrays` shades with them again."""
        lanes = self._all
        return {"hit": np.asarray(lanes.hit, np.uint32), "pixel": np.asarray(lanes.pixel, np.uint32),
                "wo": np.stack([np.asarray(c, np.float32) for c in lanes.wo]),
                "factor": np.stack([np.asarray(c, np.float32) for c in lanes.factor])}

    def use_quadrature_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Shade with the light samples of :meth:`quadrature_arrays` of a
        renderer of the same views (the same bits: the same images as the
        renderer that drew them). The views' own lanes (:attr:`lanes`) keep
        the draw before, of which only the hits and the pixels' layout are read."""
        lanes = self._all
        hit, pixel = _jit(mi.UInt32, arrays["hit"]), _jit(mi.UInt32, arrays["pixel"])
        wo = mi.Vector3f(*[_jit(mi.Float, c) for c in arrays["wo"]])
        factor = mi.Color3f(*[_jit(mi.Float, c) for c in arrays["factor"]])
        dr.eval(hit, pixel, wo, factor)
        self._all = _Merged(lanes.si, hit, wo, factor, pixel, lanes.n_pixels)
        self._compact = self._compact_index() if self.pixel_masks is not None else None

    @property
    def quadrature(self) -> tuple:
        """The drawn light samples, to hand back to :meth:`use_quadrature`
        (a renderer that switches between several drawn ones)."""
        return self.lanes, self._all, self._compact

    def use_quadrature(self, quadrature: tuple) -> None:
        """Shade with light samples this renderer drew before (:attr:`quadrature`)."""
        self.lanes, self._all, self._compact = quadrature

    def set(self, values: dict) -> None:
        """Set material parameters (linear colours) in the scene whose BSDF
        shades every view (the others' are read only at construction)."""
        self._set_in(self.params[0], values)

    @property
    def n_hits(self) -> int:
        """Sample hits over all views (the G-buffers and the highlight pixels)."""
        unique = {id(part.si): part.si for lanes in self.lanes for part in lanes.parts}
        return sum(dr.width(si) for si in unique.values())

    # ---- Construction: the G-buffer and the fixed light samples ----

    def _camera_rays(self, scene: mi.Scene, k: int, pixels: np.ndarray | None = None):
        """Rays through k x k stratified positions of every pixel of the film's
        window (or of the flat indices ``pixels``), ordered pixel-major, as
        ``ADIntegrator.sample_rays`` maps them."""
        sensor = scene.sensors()[0]
        film = sensor.film()
        width, height = (int(v) for v in film.crop_size())
        n = (width * height if pixels is None else len(pixels)) * k * k
        # The window's size and k are opaque: one kernel for every film and
        # subpixel count (as literals, each photo size compiled its own).
        k_, k2, row = dr.opaque(mi.UInt32, k), dr.opaque(mi.UInt32, k * k), dr.opaque(mi.UInt32, width)
        idx = dr.arange(mi.UInt32, n)
        slot = idx // k2
        pixel = slot if pixels is None else dr.gather(mi.UInt32, _jit(mi.UInt32, pixels), slot)
        sub = idx - slot * k2
        pos = mi.Vector2f(mi.Float(pixel % row), mi.Float(pixel // row))
        # (Products with the reciprocals, as Dr.Jit makes of a division by a literal.)
        offset = (mi.Vector2f(mi.Float(sub % k_), mi.Float(sub // k_)) + 0.5) * dr.opaque(mi.Float, 1.0 / k)
        # Film coordinates relative to the window, as the sensor expects them.
        pos_adjusted = (pos + offset) * mi.Vector2f(dr.opaque(mi.Float, 1.0 / width), dr.opaque(mi.Float, 1.0 / height))
        ray, weight = sensor.sample_ray(
            time=0.0, sample1=0.5, sample2=pos_adjusted, sample3=mi.Vector2f(0.5), active=True
        )
        return ray, weight, pixel, (height, width)

    def _gbuffer(self, scene: mi.Scene, k: int, *, mask: np.ndarray | None = None, pixels: np.ndarray | None = None) -> _GBuffer:
        """Camera rays at k x k positions per pixel (of the window, or of the
        flat indices ``pixels``), where they hit the sample, and those hits."""
        with dr.suspend_grad():
            ray, weight, pixel, shape = self._camera_rays(scene, k, pixels)
            # Where each ray ends; full interactions only for the hits below.
            first = scene.ray_intersect_preliminary(ray)
            on_sample = first.is_valid() & ~first.shape.is_emitter()
            if mask is not None:
                if np.shape(mask) != shape:
                    raise ValueError(f"DeferredRenderer(): a pixel mask of shape {np.shape(mask)} for a {shape} window")
                on_sample &= dr.gather(mi.Bool, _jit(mi.Bool, np.ravel(mask)), pixel)
            idx = dr.compress(on_sample)
            # (Mitsuba cannot trace no rays: a view that misses the sample has no hits.)
            hits = scene.ray_intersect(dr.gather(mi.Ray3f, ray, idx)) if dr.width(idx) else dr.zeros(mi.SurfaceInteraction3f, 0)
            hit_pixel = dr.gather(mi.UInt32, pixel, idx)
            hit_weight = dr.gather(mi.Spectrum, weight, idx)
            dr.eval(on_sample, hits, hit_pixel, hit_weight)
            n_pixels = shape[0] * shape[1]
            hit_pixel_np = np.array(hit_pixel, np.int64)
            hit_subpixel_np = np.array(idx, np.int64) % k**2  # rays are pixel-major
            coverage = np.bincount(hit_pixel_np, minlength=n_pixels)[:n_pixels] / k**2
        return _GBuffer(ray, weight, pixel, on_sample, shape, hits, hit_pixel, hit_weight, hit_pixel_np, hit_subpixel_np, coverage)

    def _look(self, scene: mi.Scene, g: _GBuffer, mask: np.ndarray | None, split: "_Split | None") -> "_Look":
        """What one view sees of its G-buffer: the background, the coverage,
        the pixels it shades, and which of them are highlight pixels."""
        with dr.suspend_grad():
            n_pixels = g.shape[0] * g.shape[1]
            k2 = self.subpixels**2
            # Background: what a camera ray that misses the sample sees (an
            # area light or the environment; point-like lights cannot be seen).
            background = np.zeros((n_pixels, 3))
            if any(not _is_delta(e) for e in scene.emitters()):
                si = scene.ray_intersect(g.ray, ~g.on_sample)
                seen = dr.select(g.on_sample, 0.0, si.emitter(scene).eval(si, ~g.on_sample) * g.weight)
                background = _pixel_sum(seen, g.pixel, n_pixels) / k2
            covered = g.coverage
            shaded = np.ones(n_pixels, bool) if mask is None else np.ravel(mask).astype(bool)
            highlights, steps = np.zeros(n_pixels, bool), np.zeros(0)
            if self.highlight_subpixels > self.subpixels:
                highlights, steps = _highlight_pixels(scene, g, shaded & (covered > 1.0 - 1e-6), split)
            spacing = float(np.median(steps)) / self.highlight_subpixels if steps.size else 0.0
        return _Look(background, covered, shaded, highlights, spacing)

    def _prepare(self, scene: mi.Scene, g: _GBuffer, fine: _GBuffer | None, look: "_Look", seed: int, split: "_Split | None") -> _Lanes:
        """One view's fixed light samples on the hits of its G-buffer in the
        pixels it shades, and on the finer hits of its highlight pixels."""
        with dr.suspend_grad():
            parts = [self._light_samples(scene, g, look.shaded & ~look.highlights, seed, self.subpixels**2, split)]
            if look.highlights.any():
                parts.append(self._light_samples(scene, fine, look.highlights, seed + 1, self.highlight_subpixels**2, split))
        return _Lanes(
            parts=parts, n_pixels=look.shaded.size, shape=g.shape, background=look.background.reshape(*g.shape, 3),
            coverage=look.covered.reshape(g.shape), highlights=look.highlights.reshape(g.shape), spacing=look.spacing,
        )

    def _light_samples(self, scene: mi.Scene, g: _GBuffer, keep: np.ndarray, seed: int, k2: int, split: "_Split | None") -> _Part:
        """Every light's fixed samples on the hits of ``g`` whose pixel is in
        ``keep`` (flat bool), each subpixel ``1 / k2`` of its pixel; ``split``:
        the bright regions of the view's environment map, if any."""
        per_hit = max(2, round(self.n_light_samples / k2 / 2) * 2)
        chosen = np.flatnonzero(keep[g.hit_pixel_np]).astype(np.uint32)
        hits = dr.gather(mi.SurfaceInteraction3f, g.hits, _jit(mi.UInt32, chosen)) if chosen.size < g.hit_pixel_np.size else g.hits
        strata = _Strata(_jit(mi.UInt32, g.hit_pixel_np[chosen]), _jit(mi.UInt32, g.hit_subpixel_np[chosen]),
                         k2, g.shape[0] * g.shape[1])
        parts = [self._light_lanes(scene, hits, emitter, seed + 104729 * j, per_hit, split, strata)
                 for j, emitter in enumerate(scene.emitters())]
        parts = [p for p in parts if p is not None and dr.width(p[0]) > 0]  # a light may reach no hit
        if parts:
            hit = _jit(mi.UInt32, chosen[np.concatenate([np.array(p[0], np.uint32) for p in parts])])  # into g.hits
            wo = _concat([p[1] for p in parts])
            factor = _concat([p[2] for p in parts]) * dr.gather(mi.Spectrum, g.hit_weight, hit) / k2
        else:
            hit, wo, factor = mi.UInt32(), mi.Vector3f(), mi.Color3f()
        lane_pixel = dr.gather(mi.UInt32, g.hit_pixel, hit)
        dr.eval(hit, wo, factor, lane_pixel)
        return _Part(g.hits, hit, wo, factor, lane_pixel)

    def _light_lanes(self, scene: mi.Scene, hits: mi.SurfaceInteraction3f, emitter: mi.Emitter, seed: int, per_hit: int,
                     split: "_Split | None", strata: "_Strata"):
        """``(hit, wo_local, factor)`` of one light's fixed samples for every
        hit (``per_hit`` of them where the light needs a quadrature)."""
        n_hits = dr.width(hits)
        if n_hits == 0:
            return None
        if emitter.is_environment() or not _is_delta(emitter):
            return self._quadrature_lanes(scene, hits, emitter, seed, per_hit, split if emitter.is_environment() else None, strata)
        hit = dr.arange(mi.UInt32, n_hits)
        ds, radiance = emitter.sample_direction(hits, mi.Point2f(0.5), True)  # L / pdf, exact for delta lights
        visible = ~scene.ray_test(hits.spawn_ray_to(ds.p))
        factor = dr.select(visible & (ds.pdf > 0), radiance, 0.0)
        return _keep(hit, hits.to_local(ds.d), factor)

    def _quadrature_lanes(self, scene, hits, emitter, seed: int, per_hit: int, split: "_Split | None", strata: "_Strata"):
        """``(hit, wo_local, factor)`` of an area, constant or envmap light's
        ``per_hit`` fixed directions per hit: half from the mixture
        (:func:`_mixture_sample`), half from the light's own sampling, which
        for an environment map with bright regions (``split``) its regions
        and its rest share in proportion to their power.
        Each light's samples are weighted by the balance heuristic against the mixture's; a pixel's
        samples of each technique, over all its subpixels' hits, are a
        stratified set (a lattice shifted at random per pixel)."""
        n_mix = per_hit // 2
        sources, counts = [emitter], [per_hit - n_mix]  # the light's own directions per hit, per source
        if split is not None:  # in proportion to power, at least one each
            own = counts[0]
            sources = [r.emitter for r in split.regions]
            counts = [max(1, round(own * r.share)) for r in split.regions]
            if split.rest is not None:
                sources, counts = [split.rest, *sources], [max(1, own - sum(counts)), *counts]
        environment = emitter.is_environment()
        ctx = mi.BSDFContext()
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(seed, strata.n_pixels)
        shifts = [sampler.next_2d() for _ in range(len(sources) + 1)]  # per pixel: one lattice shift per technique
        choice_shift = sampler.next_1d()

        parts = []
        for source, shift, n_each in zip(sources, shifts, counts):
            hit, j = _lanes_per_hit(dr.width(hits), n_each)
            si = dr.gather(mi.SurfaceInteraction3f, hits, hit)
            ds, radiance = source.sample_direction(si, strata.point(shift, hit, j, n_each), True)
            wo = si.to_local(ds.d)
            # (An environment's split-off parts know no scene: test the ray towards infinity.)
            visible = ~scene.ray_test(si.spawn_ray(ds.d) if environment else si.spawn_ray_to(ds.p))
            q = n_each * ds.pdf + n_mix * _mixture_pdf(si.bsdf(), ctx, si, wo, self.alpha_floor)
            parts.append((hit, wo, dr.select(visible & (ds.pdf > 0) & (q > 0), radiance * ds.pdf / q, 0.0)))

        # Mixture samples: what each of the light's sources sends along them.
        hit, j = _lanes_per_hit(dr.width(hits), n_mix)
        si = dr.gather(mi.SurfaceInteraction3f, hits, hit)
        choice, u = strata.choice(choice_shift, hit, j, n_mix), strata.point(shifts[-1], hit, j, n_mix)
        wo, pdf = _mixture_sample(si.bsdf(), ctx, si, choice, u, self.alpha_floor)
        seen = scene.ray_intersect(si.spawn_ray(si.to_world(wo)))
        sees_light = seen.emitter(scene) == mi.EmitterPtr(emitter)
        ds = mi.DirectionSample3f(scene, si=seen, ref=si)
        factor = mi.Color3f(0.0)
        for source, n_each in zip(sources, counts):
            q = n_each * source.pdf_direction(si, ds, sees_light) + n_mix * pdf
            factor += dr.select(sees_light & (pdf > 0) & (q > 0), source.eval(seen, sees_light) / q, 0.0)
        parts.append((hit, wo, factor))
        return _keep(*(_concat([p[i] for p in parts]) for i in range(3)))

    # ---- Evaluation ----

    @property
    def _no_lanes(self) -> bool:
        """Whether no view has a lane (it misses the sample, or no light
        reaches what it sees of it): every image is then its background, and
        nothing is shaded (the plugins cannot evaluate no lanes)."""
        return dr.width(self._all.hit) == 0

    def _shade(self) -> mi.Color3f:
        """Per lane of every view, the BSDF value times its fixed factor."""
        lanes = self._all
        if self._no_lanes:
            return dr.zeros(mi.Color3f, 0)
        si = dr.gather(mi.SurfaceInteraction3f, lanes.si, lanes.hit)
        return self._bsdf.eval(mi.BSDFContext(), si, lanes.wo) * lanes.factor

    def _images(self, per_lane: mi.Color3f, background: bool = True) -> list[np.ndarray]:
        """Lanes summed into their pixels, one (height, width, 3) image per view.
        In NumPy, in lane order: Dr.Jit's parallel atomic sums would not be
        deterministic."""
        sums = _pixel_sum(per_lane, self._all.pixel, self._all.n_pixels)
        images, start = [], 0
        for lanes in self.lanes:
            image = sums[start : start + lanes.n_pixels].reshape(*lanes.shape, 3)
            images.append(image + lanes.background if background else image)
            start += lanes.n_pixels
        return images

    def render(self, *, spp: int | None = None, seed: int | None = None) -> list[np.ndarray]:
        """Every view's image: linear RGB arrays (height, width, 3)."""
        with dr.suspend_grad():
            return self._images(self._shade())

    # Only the masked pixels: a fit compares nothing else, and whole images
    # (and whole Jacobians, mostly zeros) of many large photos cost more than
    # shading them.

    def _compact_index(self) -> tuple[_Segments, list[int], list[np.ndarray]]:
        """Where the lanes of all views' masked pixels lie; per view, the
        number of those pixels and their backgrounds."""
        compact = np.full(self._all.n_pixels, -1, np.int64)
        counts, backgrounds, start = [], [], 0
        for lanes, mask in zip(self.lanes, self.pixel_masks):
            flat = np.flatnonzero(mask)
            compact[start + flat] = np.arange(flat.size) + sum(counts)
            counts.append(flat.size)
            backgrounds.append(lanes.background.reshape(-1, 3)[flat])
            start += lanes.n_pixels
        lane_index = compact[np.asarray(self._all.pixel)]
        return _Segments.of(lane_index, sum(counts)), counts, backgrounds

    def _pixel_values(self, *per_lane: mi.Color3f, background: bool = True) -> list[list[np.ndarray]]:
        """Per array of ``per_lane``, per view, its masked pixels' sums (pixels, 3)."""
        segments, counts, backgrounds = self._compact
        cuts = np.cumsum(counts)[:-1]
        out = [np.split(sums[0], cuts) for sums in _sum_lanes(segments, per_lane)]
        return [[v + b for v, b in zip(views, backgrounds)] for views in out] if background else out

    def render_pixels(self) -> list[np.ndarray]:
        """Per view, the values of the pixels of its mask (row-major order),
        (pixels, 3); needs ``pixel_masks``."""
        with dr.suspend_grad():
            [views] = self._pixel_values(self._shade())
            return views

    def render_pixels_at(self, points: Sequence[dict]) -> list[list[np.ndarray]]:
        """:meth:`render_pixels` at each of ``points`` (values as :meth:`set`
        takes them), shaded together: the lanes are repeated once per point,
        and each copy reads its point's values, in one kernel per
        :data:`BATCH_LANES` lanes. A grid search's points then cost one
        kernel launch and one transfer between them, not one each. The
        renderer's own values are left as they were; parameters a point does
        not name take them."""
        [shaded] = self._shade_points(points)
        return [[view[k] for view in shaded] for k in range(len(points))]

    def render_pixels_affine_at(self, points: Sequence[dict], name: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """``(at_zero, slope)``, per view, (points, pixels, 3): the masked
        pixels at each of ``points`` (as :meth:`render_pixels_at`) with the
        colour ``name`` at 0, and their change per unit of each of its
        channels, for a colour that each channel of the render is affine in
        (the base colour: ``render = at_zero + slope * colour``). Both from
        one forward-mode pass, which costs less than shading the points twice."""
        return self._shade_points(points, affine=name)

    def _shade_points(self, points: Sequence[dict], affine: str | None = None) -> list[list[np.ndarray]]:
        """Per view, (points, pixels, 3): the shaded pixels, and with
        ``affine`` also their slope in that colour (set to 0), in chunks of
        :data:`BATCH_LANES` lanes."""
        per_chunk = max(1, BATCH_LANES // max(dr.width(self._all.hit), 1))
        chunks = [self._shade_chunk(list(points[i : i + per_chunk]), affine) for i in range(0, len(points), per_chunk)]
        _, counts, backgrounds = self._compact
        parts = [np.concatenate(part) if len(chunks) > 1 else part[0] for part in zip(*chunks)]  # (point, pixel, channel)
        views = [np.split(part, np.cumsum(counts)[:-1], axis=1) for part in parts]
        for view, background in zip(views[0], backgrounds):
            view += background  # in place: the sums are this call's own
        return views

    def _shade_chunk(self, points: list[dict], affine: str | None) -> list[np.ndarray]:
        """:meth:`_shade_points` of one chunk, backgrounds left out: per part,
        (points, pixels, 3) over every view's masked pixels."""
        bsdf, lanes = self._bsdf, self._all
        names = sorted({name for p in points for name in p} | ({affine} if affine else set()))
        saved = {name: getattr(bsdf, name) for name in names}
        if any(isinstance(v, mi.Texture) for v in saved.values()):  # a texture has no per-lane value to swap
            return self._shade_chunk_one_by_one(points, saved, affine)
        if self._no_lanes:
            return [np.zeros((len(points), self._compact[0].n, 3)) for _ in range(1 if affine is None else 2)]
        n_lanes, n_points = dr.width(lanes.hit), len(points)
        index = dr.arange(mi.UInt32, n_points * n_lanes)
        per_point = dr.opaque(mi.UInt32, n_lanes)  # not a literal: one kernel for any number of lanes
        point = index // per_point
        lane = index - point * per_point
        try:
            for name, current in saved.items():
                if name == affine:
                    continue
                value = _scalar(current)
                table = np.array([p.get(name, value) for p in points], np.float32)
                cls = type(current)
                setattr(bsdf, name, dr.gather(cls, cls(table.T) if table.ndim == 2 else cls(table), point))
            with dr.suspend_grad():
                si = dr.gather(mi.SurfaceInteraction3f, lanes.si, dr.gather(mi.UInt32, lanes.hit, lane))
                wo = dr.gather(mi.Vector3f, lanes.wo, lane)
                factor = dr.gather(mi.Color3f, lanes.factor, lane)
            if affine is None:
                with dr.suspend_grad():
                    per_lane = [bsdf.eval(mi.BSDFContext(), si, wo) * factor]
            else:
                colour = type(saved[affine])(0.0)
                dr.enable_grad(colour)
                setattr(bsdf, affine, colour)
                dr.set_grad(colour, 1.0)  # every channel at once: each channel of the render depends on its own
                value = bsdf.eval(mi.BSDFContext(), si, wo) * factor
                dr.forward_to(value)
                per_lane = [dr.detach(value), dr.grad(value)]
            return _sum_lanes(self._compact[0], per_lane, n_points)  # each point's lanes are contiguous
        finally:
            for name, value in saved.items():
                setattr(bsdf, name, value)

    def _shade_chunk_one_by_one(self, points: list[dict], saved: dict, affine: str | None) -> list[np.ndarray]:
        """:meth:`_shade_chunk` where a parameter is a texture map (it has no
        per-lane value to swap): one render per point, two with ``affine``."""
        out = []
        for value in [0.0, 1.0] if affine else [None]:
            colour = {} if affine is None else {affine: (value,) * 3}
            shaded = []
            for p in points:
                self.set({**p, **colour})
                with dr.suspend_grad():
                    [views] = self._pixel_values(self._shade(), background=False)
                    shaded.append(np.concatenate(views))
            out.append(np.stack(shaded))
        self.set({name: _scalar(v) for name, v in saved.items() if not isinstance(v, mi.Texture)})
        return out if affine is None else [out[0], out[1] - out[0]]

    def jacobian_pixels(self, names: Sequence[str]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """:meth:`jacobian` of the masked pixels alone: per view, values
        (pixels, 3) and derivatives (pixels, 3, columns)."""
        tangents = self._tangents(self.params[0], names)
        # Keys of the BSDF's own parameters ("roughness"), not the scene's ("material.roughness").
        sources = tuple((key.split(".", 1)[1], tangent) for _, key, tangent in tangents)
        lanes = self._all
        if self._no_lanes:
            shaded, *derivatives = [dr.zeros(mi.Color3f, 0) for _ in range(1 + len(tangents))]
        else:
            shaded, *derivatives = self._frozen_passes(self._bsdf, lanes.si, lanes.hit, lanes.wo, lanes.factor, sources)
        # Values and derivatives summed in one kernel and one transfer; the
        # background is the values' alone.
        values, *grads = self._pixel_values(shaded, *derivatives, background=False)
        values = [v + b for v, b in zip(values, self._compact[2])]
        return values, [_stack_columns(tangents, [g[v] for g in grads]) for v in range(len(self.lanes))]

    def jacobian(self, names: Sequence[str], *, spp: int | None = None, seed: int | None = None, grad_spp=None):
        """Images and their derivatives with respect to each named parameter:
        ``(images, jacobians, columns)`` as :meth:`ViewRenderer.jacobian`."""
        params = self.params[0]  # the scene whose BSDF shades every view
        tangents = self._tangents(params, names)
        images = self.render()
        grads = [self._tangent_pass(params, key, t, self._images) for _, key, t in tangents]  # per tangent, per view
        jacobians = [_stack_columns(tangents, [g[v] for g in grads]) for v in range(len(self.lanes))]
        return images, jacobians, _columns(names)

    jacobian_passes = jacobian

    def _tangent_pass(self, params, key: str, tangent, gather) -> list[np.ndarray]:
        """One forward-mode pass, traced: ``gather`` (:meth:`_images`) of the
        derivative along ``tangent``. (:meth:`jacobian_pixels` replays
        :func:`_shading_passes` instead.)"""
        if self._no_lanes:
            return gather(dr.zeros(mi.Color3f, 0), background=False)
        parameter = params[key]
        dr.enable_grad(parameter)
        params.update()
        try:
            dr.set_grad(parameter, type(parameter)(*tangent) if isinstance(tangent, tuple) else tangent)
            value = self._shade()
            dr.forward_to(value)
            return gather(dr.grad(value), background=False)
        finally:
            dr.disable_grad(parameter)
            params.update()


def _highlight_pixels(scene: mi.Scene, g: _GBuffer, candidates: np.ndarray, split: "_Split | None" = None) -> tuple[np.ndarray, np.ndarray]:
    """Flat bool: the ``candidates`` pixels in or next to one where a light's
    mirror reflection falls, i.e. where the angle between the shading normal
    and the half vector (towards the light's centre) comes within 1.5 times
    its change to a neighbour of 0; and that change (radians) in each such pixel.
    An environment map has such spots only where a bright region was split
    off it (``split``): towards each region's centre, and as wide as the
    region (a mirror shows a softbox's edges)."""
    height, width = g.shape
    n_pixels = height * width
    flagged, steps = np.zeros(n_pixels, bool), []
    chosen = np.flatnonzero(candidates[g.hit_pixel_np])
    if chosen.size == 0:
        return flagged, np.zeros(0)
    hits = dr.gather(mi.SurfaceInteraction3f, g.hits, _jit(mi.UInt32, chosen))
    pixel = g.hit_pixel_np[chosen]
    count = np.maximum(np.bincount(pixel, minlength=n_pixels), 1)
    towards = []  # per light with a spot: the direction of its centre (per hit), and the half vector's angle across it
    for emitter in scene.emitters():
        if emitter.is_environment():
            towards += [(mi.Vector3f(*region.centre), region.radius / 2) for region in (split.regions if split else ())
                        if region.radius <= MAX_SPOT_RADIUS]
        else:
            towards.append((emitter.sample_direction(hits, mi.Point2f(0.5), True)[0].d, 0.0))
    for direction, spread in towards:
        half = dr.normalize(hits.to_local(direction) + hits.wi)
        angle = np.arccos(np.clip(np.array(half.z, np.float64), -1.0, 1.0))
        mean = np.where(candidates, np.bincount(pixel, angle, n_pixels) / count, np.nan).reshape(height, width)
        step = _steepest_step(mean)
        with np.errstate(invalid="ignore"):
            near = mean <= 1.5 * step + spread
        flagged |= near.ravel()
        steps.append(step[near])
    return flagged & candidates, np.concatenate(steps) if steps else np.zeros(0)


def _steepest_step(image: np.ndarray) -> np.ndarray:
    """Per pixel, the largest change to a neighbour (NaN neighbours ignored)."""
    step = np.zeros_like(image)
    for axis in (0, 1):
        d = np.abs(np.diff(image, axis=axis))
        pad = [(0, 0), (0, 0)]
        before, after = list(pad), list(pad)
        before[axis], after[axis] = (1, 0), (0, 1)
        larger = np.fmax(np.pad(d, before, constant_values=np.nan), np.pad(d, after, constant_values=np.nan))
        step = np.hypot(step, np.nan_to_num(larger))
    return step


def _ggx(roughness: float, alpha_floor: float) -> mi.MicrofacetDistribution:
    """GGX at a perceptual roughness, alpha floored as ``omats2`` floors it
    (at least ``constants.ALPHA_MIN``, the floor of the ``omats2`` plugin too)."""
    return mi.MicrofacetDistribution(mi.MicrofacetType.GGX, max(roughness**2, ALPHA_MIN, alpha_floor), True)


def _mixture_sample(bsdf: mi.BSDF, ctx: mi.BSDFContext, si: mi.SurfaceInteraction3f, choice: mi.Float,
                    u: mi.Point2f, alpha_floor: float) -> tuple[mi.Vector3f, mi.Float]:
    """A direction (local frame) from the mixture of the BSDF at its values
    now (``choice`` below 1/2, which then also picks the BSDF's lobe) and GGX
    reflections at :data:`MIXTURE_ROUGHNESS` (the other half, shared alike),
    drawn with ``u``; and the mixture's density there."""
    use_bsdf = choice < 0.5
    bs, _ = bsdf.sample(ctx, si, dr.minimum(2.0 * choice, 0.99999994), u, True)
    n = len(MIXTURE_ROUGHNESS)
    pick = mi.UInt32(dr.clip((choice - 0.5) * 2 * n, 0, n - 1))
    wo = mi.Vector3f(0.0, 0.0, 1.0)
    for i, roughness in enumerate(MIXTURE_ROUGHNESS):
        m, _ = _ggx(roughness, alpha_floor).sample(si.wi, u)
        wo = dr.select(pick == i, mi.reflect(si.wi, m), wo)
    wo = dr.select(use_bsdf, bs.wo, wo)
    return wo, _mixture_pdf(bsdf, ctx, si, wo, alpha_floor)


def _mixture_pdf(bsdf: mi.BSDF, ctx: mi.BSDFContext, si: mi.SurfaceInteraction3f, wo: mi.Vector3f, alpha_floor: float) -> mi.Float:
    """The density of :func:`_mixture_sample` at ``wo`` (solid angle, local frame)."""
    wi = si.wi
    h = dr.normalize(wi + wo)
    ggx = mi.Float(0.0)
    for roughness in MIXTURE_ROUGHNESS:
        ggx += _ggx(roughness, alpha_floor).pdf(wi, h) / (4.0 * dr.maximum(dr.dot(wo, h), 1e-12))
    ggx = dr.select((wi.z > 0) & (wo.z > 0), ggx / len(MIXTURE_ROUGHNESS), 0.0)
    return 0.5 * bsdf.pdf(ctx, si, wo) + 0.5 * ggx


