"""The per-texel problem of a set of photos: each photo's footprints in the
map, and the render's affine parts in the base colour (``B + A c``) at the
uniform fit's values (or at each roughness of the roughness grid), from
which the maps are solved, the photos flattened for the refits, and the
render with every map made for the verdict."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np

from .verdict import verdict_with_maps

#: Directions per pixel for area and environment lights in the map stage's
#: renders (the uniform fit's 256, :data:`forward.deferred.DEFAULT_LIGHT_SAMPLES`,
#: average their quadrature's noise over the whole swatch; a texel sees only its
#: own few pixels, so that noise, in ``A`` and ``B`` pixel by pixel, goes into
#: the map). Wood under the studio map, 2048-spp photos, truth roughness: 256
#: gave 35.9 dB, 1024 40.4 dB; point lights are exact and cost nothing more.
MAP_LIGHT_SAMPLES = 1024


class Rows:
    """The per-texel problem of one set of photos (at one resolution): each
    photo's footprints, and a renderer of its pixels for the render's affine parts."""

    def __init__(self, sample, targets, mapping, n: int):
        from .mapping import footprints

        self.sample, self.targets, self.n = sample, list(targets), n
        # One matrix per camera and mask (photos under other lights share it, and a solve sums them first).
        shared = {}
        for t in self.targets:
            mask = t.weight > 0
            key = (t.view.camera, t.view.crop, mask.shape, mask.tobytes())
            if key not in shared:
                shared[key] = footprints(sample, t.view, mask, mapping, n)
        keys = [(t.view.camera, t.view.crop, (t.weight > 0).shape, (t.weight > 0).tobytes()) for t in self.targets]
        self.footprints = [shared[key][0] for key in keys]
        self.subpixels = [shared[key][1] for key in keys]
        self.grazing = [shared[key][2] for key in keys]  # per pixel: left out of the map (mapping.GRAZING_DEGREES)
        self.renderers = {}

    def affine(self, result) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Per photo, ``(A, B)`` (pixels, 3) at the uniform fit's values, its gain included."""
        values = linear_values_of(result.material)
        zero, slope = self._renderer(values).render_pixels_affine_at([values], "base_color")
        gains = self._gains(result)
        return [g * s[0] for g, s in zip(gains, slope)], [g * z[0] for g, z in zip(gains, zero)]

    def _renderer(self, values: dict):
        from ..render.renderer import make_renderer

        key = tuple(sorted(values))  # a refit may add or drop a lobe: the BSDF has other parameters
        if key not in self.renderers:
            self.renderers[key] = make_renderer("deferred", self.sample, self.targets, values, light_samples=MAP_LIGHT_SAMPLES)
        return self.renderers[key]

    def _gains(self, result) -> list[float]:
        return [(result.gain or 1.0) if t.fit_gain else 1.0 for t in self.targets]

    def roughness_rows(self, result, photos) -> list:
        """Per photo, its :class:`.roughness.RoughnessRows`: ``A`` and ``B`` at
        each roughness of the grid (the other parameters the uniform fit's),
        three grid values at a time (float64 renders of every pixel)."""
        from .roughness import ROUGHNESS_GRID, RoughnessRows

        values = linear_values_of(result.material)
        zeros, slopes = [[] for _ in photos], [[] for _ in photos]
        for i in range(0, len(ROUGHNESS_GRID), 3):
            points = [{**values, "roughness": r} for r in ROUGHNESS_GRID[i : i + 3]]
            zero, slope = self._renderer(values).render_pixels_affine_at(points, "base_color")
            for k, g in enumerate(self._gains(result)):
                zeros[k].append((g * zero[k]).astype(np.float32))
                slopes[k].append((g * slope[k]).astype(np.float32))
        return [RoughnessRows(p.W, np.concatenate(a), np.concatenate(b), p.I, p.usable, p.weight, subpixels=s)
                for p, a, b, s in zip(photos, slopes, zeros, self.subpixels)]

    def solve(self, result, previous=None):
        """The map at the uniform fit's values: ``(TexelSolution, PhotoRows)``.
        Each photo weighs ``1 / s^2``, ``s`` the larger of its noise and what
        the map leaves of it (a model error larger than the noise weighs its
        photo down): the map is solved with the noise's weights, then again
        with these. ``previous``, the ``(TexelSolution, PhotoRows)`` of an
        earlier solve: its map gives the weights and the start, one solve."""
        from .texels import PhotoRows, solve_texels

        slopes, zeros = self.affine(result)
        photos = []
        for t, W, A, B, grazing in zip(self.targets, self.footprints, slopes, zeros, self.grazing):
            mask = t.weight > 0
            usable = np.ones(A.shape, bool) if t.clipped is None else ~t.clipped[mask]
            usable &= ~((t.image[mask] <= 0.0) & (t.floor > 0.0))  # black in an integer photo: only a bound
            usable &= ~grazing[:, None]
            photos.append(PhotoRows(W, A, B, t.image[mask].astype(np.float64), usable, 1.0, grazing))
        prior = np.asarray(linear_values_of(result.material)["base_color"])
        if previous is None:
            for p, t in zip(photos, self.targets):
                p.weight = 1.0 / max(t.noise, 1e-4 * float(np.mean(p.I))) ** 2
            start = solve_texels(photos, self.n, prior).colour
        else:
            start = previous[0].colour
        self._weigh_by_residual(photos, start)
        return solve_texels(photos, self.n, prior, start), photos

    def _weigh_robustly(self, table, roughness: np.ndarray, colour: np.ndarray) -> None:
        """Each photo's roughness rows weigh ``1 / s^2``, ``s`` the larger of
        its noise and the robust spread (1.4826 MAD) of what the maps at
        ``roughness`` leave of it: an RMS would count the texels the map has
        wrong (the very pattern it is being fitted to explain: the uniform
        roughness left 0.09 RMS of the 9-light laminate, its truth 0.004,
        the MAD 0.0005), weighing the photos 50x down, so that the prior, not
        the photos, chose between a texel's smoother and rougher branches.
        The texels' uncertainty keeps the RMS (``model_weight``)."""
        for t, target in zip(table, self.targets):
            A, B, _, _ = t.effective(roughness)
            residual = (t.I - B - A * (t.W @ colour))[t.usable]
            spread = 1.4826 * float(np.median(np.abs(residual))) if residual.size else 0.0
            rms = float(np.sqrt(np.mean(residual**2))) if residual.size else 0.0
            t.weight = 1.0 / max(target.noise, spread, 1e-12) ** 2
            t.model_weight = 1.0 / max(target.noise, rms, 1e-12) ** 2  # the uncertainty counts the model's error

    def _weigh_by_residual(self, photos, colour: np.ndarray) -> None:
        from .texels import residual_sd

        for p, t in zip(photos, self.targets):
            p.weight = 1.0 / max(t.noise, residual_sd(p, colour), 1e-12) ** 2

    def map_term(self, result, colour: np.ndarray, roughness: np.ndarray | None = None) -> list[np.ndarray]:
        """Per photo, what the maps add to each pixel over the uniform
        material: the base colour map's ``A (W c - c_uniform)``, and with a
        roughness map ``B(W r) + A(W r) W c - (B + A c_uniform)``, the
        render's affine parts at each pixel's roughness interpolated between
        :data:`.roughness.ROUGHNESS_GRID`'s values, as the map was fitted."""
        slopes, zeros = self.affine(result)
        uniform = np.asarray(linear_values_of(result.material)["base_color"])
        if roughness is None:
            return [A * (W @ colour - uniform) for A, W in zip(slopes, self.footprints)]
        grid = self.roughness_rows(result, [SimpleNamespace(W=W, I=None, usable=None, weight=1.0) for W in self.footprints])
        terms = []
        for rows, A, B in zip(grid, slopes, zeros):
            A_r, B_r, _, _ = rows.effective(roughness)
            terms.append(B_r + A_r * (rows.W @ colour) - (B + A * uniform))
        return terms

    def flattened(self, result, colour: np.ndarray) -> list:
        """The photos less what the map adds: what a uniform material of the
        fit's colour would show (clipped pixels keep their flag)."""
        out = []
        for t, term in zip(self.targets, self.map_term(result, colour)):
            image = t.image.copy()
            image[t.weight > 0] -= term.astype(image.dtype)
            out.append(dataclasses.replace(t, image=np.maximum(image, 0.0)))
        return out

    def with_map(self, result, targets, colour: np.ndarray, roughness: np.ndarray | None = None):
        """``result`` with its renders, checked pixels and verdict those of
        the material with the maps (``roughness``: a roughness map too),
        against the photos themselves (:func:`verdict_with_maps`)."""
        if len(result.renders) != len(self.targets) or any(r.shape[:2] != t.weight.shape for r, t in zip(result.renders, self.targets)):
            return result  # the time limit left the check on a subset: keep the flattened comparison
        renders = [r.copy() for r in result.renders]
        for r, t, term in zip(renders, self.targets, self.map_term(result, colour, roughness)):
            r[t.weight > 0] += term
        return dataclasses.replace(result, renders=renders, checked=list(targets),
                                   verdict=verdict_with_maps(result, list(targets), renders))



def linear_values_of(material) -> dict:
    from ..render.scene_material import LOBES, linear_values, used_lobes

    return linear_values(material, [n for lobe in used_lobes(material) for n in LOBES[lobe]])
