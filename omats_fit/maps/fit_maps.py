"""Base colour maps of a flat swatch (``omats-fit --maps base_color``).

1. The uniform material is fitted as always (:func:`._fit.fit_targets`).
2. The photos are read again at their own resolution, and with the uniform
   parameters fixed the base colour of every texel is solved in closed form
   (:mod:`._texels`: the render is affine in it).
3. The uniform parameters are refitted with the map held: the photos are
   *flattened*, each pixel less what the map adds over the uniform colour
   (``A (W c - c_uniform)``, at the fit's own resolution), and fitted again;
   then the map is solved again at the new values. :data:`ALTERNATIONS`
   rounds of this make the uniform parameters and the map a joint fit (to
   first order in the change of ``A``, the render's slope in the base colour,
   which the other parameters move little).
4. What no usable pixel reaches is inpainted and marked in the coverage map;
   per texel a standard error; a map whose variation the photos cannot tell
   from their noise is not written (the uniform colour is).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from pathlib import Path

import numpy as np

from ..common.color import linear_to_srgb, srgb_to_linear
from ..common.diagnostics import Diagnostic, InputError
from ..mat.material import TextureMap

# (._texels and the fit import Mitsuba and JAX: imported where used, so that
# the command line can check --maps without them.)

#: Maps ``--maps`` can fit.
MAP_NAMES = ("base_color", "roughness")
#: At most this many rounds of (refit the uniform parameters with the map
#: held, solve the map again); a refit that moves no parameter by more than its
#: standard error ends them.
ALTERNATIONS = 2
#: The largest map side, by default and on request (spec 2.2 allows 4096;
#: the issue asks at most 2048 by default).
MAX_MAP_SIZE = 2048
#: A map is written only if its texels vary by more than this many of their
#: standard errors (RMS over seen texels): else it is noise about the uniform value.
NOISE_SIGMAS = 2.0
#: The sigma pictures' full scale: sRGB-encoded base colour, perceptual roughness.
SIGMA_FULL_SCALE = {"base_color": 0.05, "roughness": 0.15}
#: Rounds of (roughness map with the base colour map held, base colour map at
#: each pixel's roughness).
ROUGHNESS_ROUNDS = 2
#: Directions per pixel for area and environment lights in the map stage's
#: renders (the uniform fit's 256, :data:`forward.deferred.DEFAULT_LIGHT_SAMPLES`,
#: average their quadrature's noise over the whole swatch; a texel sees only its
#: own few pixels, so that noise, in ``A`` and ``B`` pixel by pixel, goes into
#: the map). Wood under the studio map, 2048-spp photos, truth roughness: 256
#: gave 35.9 dB, 1024 40.4 dB; point lights are exact and cost nothing more.
MAP_LIGHT_SAMPLES = 1024


@dataclass(frozen=True)
class MapOptions:
    maps: tuple[str, ...] = ("base_color",)
    size: int | None = None  # texels per side; None: what the photos resolve
    tileable: bool = False
    alternations: int = ALTERNATIONS


@dataclass
class MapResult:
    """The material with its maps, the uniform fit (with the map held) and what
    to write: ``images`` by file suffix (``_base_color`` -> 8-bit sRGB codes),
    ``pictures`` for the report (``_base_color_sigma``, ``_coverage``, 8-bit)."""

    material: object
    result: object
    report: dict
    images: dict = field(default_factory=dict)
    pictures: dict = field(default_factory=dict)
    colour: np.ndarray | None = None  # the map, linear (n, n, 3), before filling and tiling
    sigma: np.ndarray | None = None  # its standard error, linear (n, n, 3)
    seen: np.ndarray | None = None  # bool (n, n): reached by unclipped pixels


def map_files(out: Path, report: Path | None, maps=MAP_NAMES) -> tuple[list[Path], list[Path]]:
    """The files a map fit writes: beside ``out`` (``NAME_base_color.png``)
    and, with a report, beside it (``REPORT_base_color_sigma.png``, ``REPORT_coverage.png``)."""
    out = Path(out)
    images = [out.with_name(f"{out.stem}_{name}.png") for name in maps]
    pictures = [] if report is None else [Path(report).with_name(f"{Path(report).stem}_{s}.png")
                                         for s in [f"{name}_sigma" for name in maps] + ["coverage"]]
    return images, pictures


def check_sample(capture) -> None:
    """Maps are fitted on flat swatches only, for now."""
    if capture.sample.shape != "plane":
        raise InputError(Diagnostic("error", f'--maps needs a flat swatch ([sample] shape = "plane"); this sample is a '
                                    f"{capture.sample.shape}", str(capture.path / "capture.toml")))


def fit_maps(capture, result, targets, options, map_options: MapOptions = MapOptions(), name: str = "material",
             progress=None) -> MapResult:
    """Fit the maps of ``capture`` (a plane) from the uniform fit ``result``
    of ``targets`` (the photos at the fit's resolution); ``name`` is the
    ``.mat`` file's stem, which the maps' file names extend."""
    from ..common.config import one_blas_thread

    with one_blas_thread():  # OpenBLAS's spinning threads took the cores: the oak's maps 101 s, not 11
        return _fit_maps(capture, result, targets, options, map_options, name, progress)


def _fit_maps(capture, result, targets, options, map_options: MapOptions, name: str, progress) -> MapResult:
    from ..capture.targets import photo_targets
    from ..fitting.common_fit import fit_targets
    from .texels import plane_mapping

    check_sample(capture)
    started, started_cpu = time.perf_counter(), time.process_time()
    sample = capture.sample
    full = photo_targets(capture, resolution=4096)
    mapping = plane_mapping(sample)
    n = map_options.size or default_size(full)
    full_rows = _Rows(sample, full, mapping, n)
    fit_rows = _Rows(sample, targets, mapping, n)
    solution, photos = full_rows.solve(result)
    # The refits free what the first fit freed: a lobe is chosen against the
    # photos themselves (flattened, a 2 % gain in their much smaller loss is
    # within what the map's own error leaves: a coat appeared on the oak).
    refit = dataclasses.replace(options, fit=tuple(result.fitted))
    rounds = 0
    for rounds in range(1, map_options.alternations + 1):
        flat = fit_rows.flattened(result, solution.colour)
        previous, result = result, fit_targets(sample, flat, refit, progress)
        if not moved(previous, result):
            break  # the map solved at the previous values is the map at these, within their uncertainty
        solution, photos = full_rows.solve(result, (solution, photos))
    rough = None
    if "roughness" in map_options.maps:
        solution, photos, rough, ambiguous = _fit_roughness(full_rows, result, solution, photos)
    # The verdict and the comparison pictures: the photos themselves against the material with every map.
    result = fit_rows.with_map(result, targets, solution.colour, None if rough is None else rough.roughness)
    maps = _finish(result, solution, photos, mapping, n, dataclasses.replace(map_options, alternations=rounds), name,
                   time.perf_counter() - started)
    if rough is not None:
        _add_roughness(maps, rough, ambiguous.reshape(n, n), mapping, n, map_options, name)
    maps.result = dataclasses.replace(maps.result, verdict=with_map_verdicts(maps.result.verdict, maps.report))
    maps.report["cpu_s"] = time.process_time() - started_cpu  # core-seconds: on a shared machine, time_s counts waits
    return maps


def _fit_roughness(rows: "_Rows", result, solution, photos):
    """The roughness map with the base colour map held, then the base colour
    map at each pixel's roughness, :data:`ROUGHNESS_ROUNDS` times:
    ``(TexelSolution, PhotoRows, RoughnessSolution, ambiguous)``, ``ambiguous``
    the texels whose roughness branch the photos leave open (held at the
    uniform value, the prior's)."""
    from .texels import search_roughness, solve_roughness, solve_texels

    table = rows.roughness_rows(result, photos)
    uniform = float(_linear(result.material)["roughness"])
    prior = np.asarray(_linear(result.material)["base_color"])
    roughness = np.full(table[0].W.shape[1], uniform)
    for _ in range(ROUGHNESS_ROUNDS):
        rows._weigh_robustly(table, roughness, solution.colour)
        start = search_roughness(table, uniform)
        rough = solve_roughness(table, solution.colour, uniform, start.roughness, held=start.ambiguous)
        roughness = rough.roughness
        photos = [dataclasses.replace(p, A=A.astype(np.float64), B=B.astype(np.float64))
                  for p, t in zip(photos, table) for A, B, _, _ in [t.at(t.W @ roughness)]]
        rows._weigh_by_residual(photos, solution.colour)
        solution = solve_texels(photos, rows.n, prior, solution.colour)
    return solution, photos, rough, start.ambiguous


def _add_roughness(maps: MapResult, rough, ambiguous: np.ndarray, mapping, n: int, map_options: MapOptions, name: str) -> None:
    """The roughness map's image, sigma picture, report entry and key;
    ``ambiguous`` (n, n), the texels held at the prior's value."""
    from .texels import ROUGHNESS_PRIOR_SD, fill_unseen, make_tileable

    seen = maps.seen
    values = rough.roughness.reshape(n, n)
    # The posterior's standard deviation: the prior's where no highlight shows a texel, or where the photos
    # fit a smoother and a rougher value alike.
    sigma = np.sqrt(1.0 / (rough.information + 1.0 / ROUGHNESS_PRIOR_SD**2)).reshape(n, n)
    sigma[ambiguous] = ROUGHNESS_PRIOR_SD
    uniform = float(maps.result.values.get("roughness", np.mean(values)))
    variation = _variation_in_sigmas(values[..., None], sigma[..., None], seen, uniform)
    written = bool(seen.any()) and variation > NOISE_SIGMAS
    from ..fitting.verdict import PRECISION

    fixed = seen & (2 * sigma <= PRECISION["roughness"])
    image = fill_unseen(values[..., None], ~seen)[..., 0]
    if map_options.tileable:
        image = make_tileable(image[..., None])[..., 0]
    codes = lambda x: np.round(np.clip(x, 0.0, 1.0) * 255).astype(np.uint8)  # noqa: E731
    if written:
        maps.images["_roughness"] = codes(image)
        maps.material = maps.material.replace(roughness_map=TextureMap(("png",), (f"{name}_roughness",)), mapping=mapping.mapping,
                                              transform=mapping.transform)
    else:
        maps.report["notes"].append(f"the roughness map is not written: its texels vary by {variation:.2f} of their standard "
                                    f"errors (RMS), at most {NOISE_SIGMAS:g}; the uniform value is written")
    maps.pictures["_roughness_sigma"] = codes(sigma / SIGMA_FULL_SCALE["roughness"])
    s = sigma[seen]
    maps.report["roughness"] = {
        "written": written,
        "file": f"{name}_roughness.png" if written else None,
        "size": [n, n],
        "encoding": "perceptual roughness, 8-bit grayscale",
        "sigma": {"median": float(np.median(s)) if s.size else None, "p95": float(np.percentile(s, 95)) if s.size else None,
                  "units": "perceptual roughness; the prior's where no highlight shows a texel",
                  "prior": ROUGHNESS_PRIOR_SD, "picture_full_scale": SIGMA_FULL_SCALE["roughness"]},
        "fixed": float(fixed.sum() / max(seen.sum(), 1)),
        "prior_filled": float((seen & ambiguous).sum() / max(seen.sum(), 1)),
        "photos": len(maps.result.checked) if maps.result.checked else None,
        "variation_sigmas": variation,
        "coverage": maps.report["base_color"]["coverage"],
        "cg_iterations": rough.iterations,
    }
    maps.report["roughness_rounds"] = ROUGHNESS_ROUNDS


def moved(before, after) -> bool:
    """Whether a refit moved a uniform parameter by more than its standard
    error or a tenth of the accuracy omats-fit states for it (``_verdict.PRECISION``:
    the photos of a swatch fix roughness to 1e-4, far below what matters), or
    changed which lobes are fitted."""
    from ..fitting.verdict import PRECISION

    if set(before.values) != set(after.values):
        return True
    for name, value in after.values.items():
        sigma = np.nan_to_num(np.asarray(after.uncertainty.get(name, np.nan), dtype=float), nan=0.0)
        change = np.abs(np.asarray(value, float) - np.asarray(before.values[name], float))
        if np.any(~(change <= np.maximum(sigma, 0.1 * PRECISION.get(name, 0.0)))):
            return True
    return False


#: A roughness map needs this many photos (lights or views): in one, a texel's
#: roughness trades against its colour (a brighter diffuse looks like a
#: broader highlight's tail), and only the split between the colour channels,
#: which model error and white balance blur, tells them apart (a synthetic
#: photo without either came out "constrained").
MIN_ROUGHNESS_PHOTOS = 2
#: What photo would fix a map the photos leave open.
MAP_ADVICE = {
    "base_color": "add photos under other lights or from closer, so that every texel is seen in several unclipped pixels",
    "roughness": "add photos under lights whose mirror reflections fall across the rest of the swatch (a texel's "
                 "roughness shows only in a highlight that covers it)",
}


def map_verdict(name: str, entry: dict) -> dict:
    """A map's verdict: ``constrained`` when the photos fix its median seen
    texel to the accuracy omats-fit states for the parameter
    (``_verdict.PRECISION``: its 2-sigma interval within it), else
    ``underdetermined`` with what photo would fix it; ``filled``, the
    fraction of texels no photo sees (inpainted)."""
    from ..fitting.verdict import PRECISION

    median = entry["sigma"]["median"]
    fixed = median is not None and 2 * median <= PRECISION[name]
    if name == "roughness" and (entry.get("photos") or MIN_ROUGHNESS_PHOTOS) < MIN_ROUGHNESS_PHOTOS:
        fixed = False  # in one photo a texel's roughness trades against its colour
    out = {"status": "constrained" if fixed else "underdetermined", "sigma_median": median,
           "filled": entry["coverage"]["filled"], "written": entry["written"]}
    if "fixed" in entry:
        out["fixed"] = entry["fixed"]
    if not fixed:
        out["fix"] = MAP_ADVICE[name]
    return out


def with_map_verdicts(verdict: dict, report: dict) -> dict:
    """The fit's verdict with a ``maps`` entry per map (:func:`map_verdict`):
    a map the photos leave open makes an ``ok`` fit ``underdetermined``,
    named in ``undetermined`` as ``NAME_map``."""
    verdict = dict(verdict, maps={}, undetermined=dict(verdict.get("undetermined", {})), notes=list(verdict.get("notes", [])))
    for name in MAP_NAMES:
        if name in report:
            entry = verdict["maps"][name] = map_verdict(name, report[name])
            if entry["status"] == "underdetermined":
                verdict["undetermined"][f"{name}_map"] = entry["fix"]
            if entry["filled"] > 0:
                verdict["notes"].append(f"{entry['filled']:.1%} of the {name} map's texels are seen by no usable pixel: filled "
                                        "from their neighbours (the report's coverage picture)")
    if verdict.get("status") == "ok" and verdict["undetermined"]:
        verdict["status"] = "underdetermined"
    return verdict


def default_size(targets) -> int:
    """What the photos resolve on the sample: the power of two nearest to the
    side, in pixels, of the largest view of it, at most :data:`MAX_MAP_SIZE`."""
    side = max(np.sqrt(np.count_nonzero(t.weight)) for t in targets)
    return int(min(2 ** round(np.log2(max(side, 2.0))), MAX_MAP_SIZE))


class _Rows:
    """The per-texel problem of one set of photos (at one resolution): each
    photo's footprints, and a renderer of its pixels for the render's affine parts."""

    def __init__(self, sample, targets, mapping, n: int):
        from .texels import footprint_matrix

        self.sample, self.targets, self.n = sample, list(targets), n
        # One matrix per camera and mask (photos under other lights share it, and a solve sums them first).
        shared = {}
        for t in self.targets:
            mask = t.weight > 0
            key = (t.view.camera, t.view.crop, mask.shape, mask.tobytes())
            if key not in shared:
                shared[key] = footprint_matrix(sample, t.view, mask, mapping, n)
        self.footprints = [shared[(t.view.camera, t.view.crop, (t.weight > 0).shape, (t.weight > 0).tobytes())]
                           for t in self.targets]
        self.renderers = {}

    def affine(self, result) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Per photo, ``(A, B)`` (pixels, 3) at the uniform fit's values, its gain included."""
        values = _linear(result.material)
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
        """Per photo, its :class:`._texels.RoughnessRows`: ``A`` and ``B`` at
        each roughness of the grid (the other parameters the uniform fit's),
        three grid values at a time (float64 renders of every pixel)."""
        from .texels import ROUGHNESS_GRID, RoughnessRows

        values = _linear(result.material)
        zeros, slopes = [[] for _ in photos], [[] for _ in photos]
        for i in range(0, len(ROUGHNESS_GRID), 3):
            points = [{**values, "roughness": r} for r in ROUGHNESS_GRID[i : i + 3]]
            zero, slope = self._renderer(values).render_pixels_affine_at(points, "base_color")
            for k, g in enumerate(self._gains(result)):
                zeros[k].append((g * zero[k]).astype(np.float32))
                slopes[k].append((g * slope[k]).astype(np.float32))
        return [RoughnessRows(p.W, np.concatenate(a), np.concatenate(b), p.I, p.usable, p.weight)
                for p, a, b in zip(photos, slopes, zeros)]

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
        for t, W, A, B in zip(self.targets, self.footprints, slopes, zeros):
            mask = t.weight > 0
            usable = np.ones(A.shape, bool) if t.clipped is None else ~t.clipped[mask]
            usable &= ~((t.image[mask] <= 0.0) & (t.floor > 0.0))  # black in an integer photo: only a bound
            photos.append(PhotoRows(W, A, B, t.image[mask].astype(np.float64), usable, 1.0))
        prior = np.asarray(_linear(result.material)["base_color"])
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
            A, B, _, _ = t.at(t.W @ roughness)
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
        :data:`._texels.ROUGHNESS_GRID`'s values, as the map was fitted."""
        slopes, zeros = self.affine(result)
        uniform = np.asarray(_linear(result.material)["base_color"])
        if roughness is None:
            return [A * (W @ colour - uniform) for A, W in zip(slopes, self.footprints)]
        grid = self.roughness_rows(result, [SimpleNamespace(W=W, I=None, usable=None, weight=1.0) for W in self.footprints])
        terms = []
        for rows, A, B in zip(grid, slopes, zeros):
            A_r, B_r, _, _ = rows.at(rows.W @ roughness)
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


def verdict_with_maps(result, targets, renders) -> dict:
    """``result``'s verdict with its residual part (relative RMS, worst
    region, ``poor_fit``) judged on ``renders`` (the material with its maps)
    against ``targets`` (the photos), not on the uniform render of the photos
    the maps were taken out of (``result.checked``): a roughness map that
    explains the highlights is judged by them. The parameters' part is kept."""
    from ..fitting.objective import PhotoTerms
    from ..fitting.verdict import MIN_INFORMATIVE, noise_floor, residual_summary, unexplained

    verdict = dict(result.verdict)
    before = [PhotoTerms(t) for t in result.checked]
    stale = set(unexplained(residual_summary(before, result.renders), noise_floor(before)))
    terms = [PhotoTerms(t) for t in targets]
    summary, floor = residual_summary(terms, renders), noise_floor(terms)
    why = unexplained(summary, floor)
    unrefined = result.reason == "time limit" and all(v is None for v in result.uncertainty.values())
    if why or unrefined:
        status = "poor_fit"
    elif verdict.get("undetermined") or summary["informative"] < MIN_INFORMATIVE:
        status = "underdetermined"
    else:
        status = "ok"
    verdict.update(status=status, relative_rms=summary["relative_rms"], noise_floor=floor, worst=summary["worst"],
                   notes=[n for n in verdict.get("notes", []) if n not in stale] + why)
    return verdict


def _linear(material) -> dict:
    from ..render.scene_material import LOBES, linear_values, used_lobes

    return linear_values(material, [n for lobe in used_lobes(material) for n in LOBES[lobe]])


def _finish(result, solution, photos, mapping, n: int, map_options: MapOptions, name: str, elapsed: float) -> MapResult:
    """The map filled, tested against noise, made tileable if asked, and the
    material and report that describe it."""
    from ..mat.omats1 import omats1_from_omats2
    from .texels import SEEN_WEIGHT, fill_unseen, make_tileable, noise_gain, photo_sandwich_variance

    seen = (solution.seen >= SEEN_WEIGHT).reshape(n, n)
    censored_only = ~seen & (solution.censored >= SEEN_WEIGHT).reshape(n, n)
    colour = np.clip(solution.colour, 0.0, 1.0).reshape(n, n, 3)
    gain = noise_gain(photos, solution, n)
    with np.errstate(divide="ignore"):
        # The larger of what the noise implies and what the photos' disagreement shows.
        variance = np.maximum(1.0 / solution.diagonal, photo_sandwich_variance(photos, solution))
    sigma = np.sqrt(gain * variance).reshape(n, n, 3)
    uniform = np.asarray(_linear(result.material)["base_color"])
    variation = _variation_in_sigmas(colour, sigma, seen, uniform)
    written = bool(seen.any()) and variation > NOISE_SIGMAS
    image = fill_unseen(colour, ~seen)
    if map_options.tileable:
        image = make_tileable(image)
    srgb_sigma = sigma * _srgb_slope(colour)
    material = omats1_from_omats2(result.material)
    notes = []
    if written:
        material = material.replace(base_color_map=TextureMap(("png",), (f"{name}_base_color",)), mapping=mapping.mapping,
                                    transform=mapping.transform)
    else:
        notes.append(f"the base colour map is not written: its texels vary by {variation:.2f} of their standard errors "
                     f"(RMS), at most {NOISE_SIGMAS:g}: the photos show no texture beyond their noise; the uniform value is written")
    sigma_seen = np.max(srgb_sigma, axis=2)[seen]
    report = {
        "base_color": {
            "written": written,
            "file": f"{name}_base_color.png" if written else None,
            "size": [n, n],
            "color_encoding": "srgb",
            "mapping": {"method": mapping.method, "vector": mapping.vector, "rotate": mapping.rotate,
                        "offset": list(mapping.transform.offset), "scale": list(mapping.transform.scale),
                        "repeat_m": mapping.size},
            "sigma": {
                "median": float(np.median(sigma_seen)) if sigma_seen.size else None,
                "p95": float(np.percentile(sigma_seen, 95)) if sigma_seen.size else None,
                "units": "sRGB-encoded base colour, the largest channel's standard error per texel",
                "picture_full_scale": SIGMA_FULL_SCALE["base_color"],
                "noise_gain": gain,
            },
            "variation_sigmas": variation,
            "coverage": {"seen": float(seen.mean()), "censored_only": float(censored_only.mean()),
                         "filled": float((~seen).mean())},
            "tileable": map_options.tileable,
            "cg_iterations": solution.iterations,
        },
        "alternations": map_options.alternations,
        "time_s": elapsed,
        "notes": notes,
    }
    codes = lambda x: np.round(np.clip(x, 0.0, 1.0) * 255).astype(np.uint8)  # noqa: E731
    coverage = np.where(seen, 255, np.where(censored_only, 128, 0)).astype(np.uint8)
    return MapResult(
        material=material, result=result, report=report,
        images={"_base_color": codes(linear_to_srgb(image))} if written else {},
        pictures={"_base_color_sigma": codes(np.max(srgb_sigma, axis=2) / SIGMA_FULL_SCALE["base_color"]), "_coverage": coverage},
        colour=colour, sigma=sigma, seen=seen,
    )


def _variation_in_sigmas(colour, sigma, seen, uniform) -> float:
    """The RMS over seen texels of ``(c - mean) / sigma``, the largest channel's."""
    if not seen.any():
        return 0.0
    c, s = colour[seen], sigma[seen]
    z = (c - c.mean(axis=0)) / np.maximum(s, 1e-12)
    return float(np.max(np.sqrt(np.mean(z**2, axis=0))))


def _srgb_slope(linear: np.ndarray) -> np.ndarray:
    h = 1e-4
    return (linear_to_srgb(np.clip(linear + h, 0, 1)) - linear_to_srgb(np.clip(linear - h, 0, 1))) / (2 * h)


def srgb_codes_to_linear(codes: np.ndarray) -> np.ndarray:
    """An 8-bit sRGB map back to linear colour (for tests and benchmarks)."""
    return srgb_to_linear(np.asarray(codes, float) / 255.0)


def write_png(path: Path, codes: np.ndarray) -> None:
    """An 8-bit PNG (RGB or grayscale)."""
    import OpenImageIO as oiio

    data = np.ascontiguousarray(codes if codes.ndim == 3 else codes[..., None])
    spec = oiio.ImageSpec(data.shape[1], data.shape[0], data.shape[2], oiio.UINT8)
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec) or not out.write_image(data):
        raise OSError(f"cannot write PNG: {(out.geterror() if out else '') or oiio.geterror()}")
    out.close()
