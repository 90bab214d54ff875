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
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ._prb_tangents import FREEZE_WARN_AFTER, Tangents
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
#: GGX alpha's floor in ``omats2`` (``forward.omats2_bsdf.ALPHA_MIN``).
ALPHA_MIN = 1e-4
#: Lanes shaded in one kernel when many points are shaded at once
#: (:meth:`DeferredRenderer.render_pixels_at`): about 100 MB of lanes.
BATCH_LANES = 2_000_000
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
#: The R2 sequence's steps (powers of the inverse plastic number): shifted by
#: a random offset, any run of n of its points is spread like a stratified set.
R2_STEP = (0.7548776662466927, 0.5698402909980532)
#: Its 1D counterpart (the inverse golden ratio).
GOLDEN = 0.6180339887498949
#: Lights that need no quadrature: one sample gives their exact contribution.
DELTA_LIGHTS = ("point", "spot", "directional")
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
        self.lanes = [
            self._prepare(scene, gbuffers[key], fine[key], look, seed + 7919 * i, split)
            for i, (scene, key, look, split) in enumerate(zip(self.scenes, keys, looks, splits))
        ]
        # All views are shaded together, in one kernel per pass, by the first
        # scene's BSDF (the plugins read only the geometry of a hit, never its
        # shape, so any view's hits will do).
        self._all = _merge(self.lanes)
        self._bsdf = bsdfs[0]
        #: Per view, the pixels shaded (None: all); see :meth:`render_pixels`.
        self.pixel_masks = None if pixel_masks is None else [np.asarray(m, bool) for m in masks]
        self._compact = self._compact_index() if self.pixel_masks is not None else None
        # This renderer's BSDF only: Python state of the plugin that Dr.Jit
        # does not see (which lobes it has) cannot differ between replays.
        self._frozen_passes = dr.freeze(_shading_passes, warn_after=FREEZE_WARN_AFTER)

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
        [values] = self._pixel_values(shaded)
        grads = self._pixel_values(*derivatives, background=False)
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


def _merge(views: list[_Lanes]) -> _Merged:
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


def _is_delta(emitter: mi.Emitter) -> bool:
    flags = emitter.flags()
    return bool(flags & (mi.EmitterFlags.DeltaPosition | mi.EmitterFlags.DeltaDirection))


def _ggx(roughness: float, alpha_floor: float) -> mi.MicrofacetDistribution:
    """GGX at a perceptual roughness, alpha floored as ``omats2`` floors it
    (at least ``omats2_bsdf.ALPHA_MIN``; that module needs a variant to import)."""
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


def _jit(cls, array) -> "mi.UInt32 | mi.Bool":
    """``cls(array)`` (``mi.UInt32`` or ``mi.Bool``) from a buffer aligned to
    :data:`_ALIGNMENT`, copied into one if it is not."""
    dtype = np.bool_ if cls is mi.Bool else np.uint32
    array = np.ascontiguousarray(array, dtype)
    if array.ctypes.data % _ALIGNMENT:
        buffer = np.empty(array.nbytes + _ALIGNMENT, np.uint8)
        start = -buffer.ctypes.data % _ALIGNMENT
        aligned = buffer[start : start + array.nbytes].view(dtype)
        aligned[:] = array.ravel()
        array = aligned.reshape(array.shape)
    return cls(array)
