"""Base colour and roughness maps (``omats-fit --maps base_color[,roughness]``),
laid on the sample by :func:`.mapping.sample_mapping` (a swatch along its
normal, any other sample along the first camera's view).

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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .output import MapResult, add_roughness, finish_maps, srgb_codes_to_linear, write_png  # noqa: F401 (the API)
from .verdict import with_map_verdicts

# (.rows, .texels, .roughness and the fit import Mitsuba and JAX: imported where
# used, so that the command line can check --maps without them.)

#: Maps ``--maps`` can fit.
MAP_NAMES = ("base_color", "roughness")
#: At most this many rounds of (refit the uniform parameters with the map
#: held, solve the map again); a refit that moves no parameter by more than its
#: standard error ends them.
ALTERNATIONS = 2
#: The largest map side, by default and on request (spec 2.2 allows 4096;
#: the issue asks at most 2048 by default).
MAX_MAP_SIZE = 2048
#: Rounds of (roughness map with the base colour map held, base colour map at
#: each pixel's roughness).
ROUGHNESS_ROUNDS = 2
#: Only texels the photos fix to this standard deviation (perceptual) may jump
#: to another basin (:func:`.roughness.jump_roughness`): where no highlight
#: shows a texel the photos cannot say which basin is right (four lights with
#: mirror points off the laminate: roughness map 15.5 dB without jumps, 12.4 with every texel
#: tried, 13.2 with sd 0.05, 13.7 with 0.015; the 9-light laminate 26.6 dB with 0.015).
JUMP_SIGMA = 0.015


@dataclass(frozen=True)
class MapOptions:
    maps: tuple[str, ...] = ("base_color",)
    size: int | None = None  # texels per side; None: what the photos resolve
    tileable: bool = False
    alternations: int = ALTERNATIONS



def map_files(out: Path, report: Path | None, maps=MAP_NAMES) -> tuple[list[Path], list[Path]]:
    """The files a map fit writes: beside ``out`` (``NAME_base_color.png``)
    and, with a report, beside it (``REPORT_base_color_sigma.png``, ``REPORT_coverage.png``)."""
    out = Path(out)
    images = [out.with_name(f"{out.stem}_{name}.png") for name in maps]
    pictures = [] if report is None else [Path(report).with_name(f"{Path(report).stem}_{s}.png")
                                         for s in [f"{name}_sigma" for name in maps] + ["coverage"]]
    return images, pictures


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
    from .mapping import sample_mapping
    from .rows import Rows

    started, started_cpu = time.perf_counter(), time.process_time()
    sample = capture.sample
    full = photo_targets(capture, resolution=4096)
    mapping = sample_mapping(capture)
    n = map_options.size or default_size(full)
    full_rows = Rows(sample, full, mapping, n)
    fit_rows = Rows(sample, targets, mapping, n)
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
    maps = finish_maps(result, solution, photos, mapping, n, dataclasses.replace(map_options, alternations=rounds), name,
                      time.perf_counter() - started)
    if rough is not None:
        add_roughness(maps, rough, ambiguous.reshape(n, n), mapping, n, map_options, name)
        maps.report["roughness_rounds"] = ROUGHNESS_ROUNDS
    maps.result = dataclasses.replace(maps.result, verdict=with_map_verdicts(maps.result.verdict, maps.report))
    maps.report["cpu_s"] = time.process_time() - started_cpu  # core-seconds: on a shared machine, time_s counts waits
    return maps


def _fit_roughness(rows: "Rows", result, solution, photos):
    """The roughness map with the base colour map held, then the base colour
    map at each pixel's roughness, :data:`ROUGHNESS_ROUNDS` times:
    ``(TexelSolution, PhotoRows, RoughnessSolution, ambiguous)``, ``ambiguous``
    the texels whose roughness branch the photos leave open (held at the
    uniform value, the prior's)."""
    from .roughness import jump_roughness, search_roughness, solve_roughness
    from .rows import linear_values_of
    from .texels import solve_texels

    table = rows.roughness_rows(result, photos)
    uniform = float(linear_values_of(result.material)["roughness"])
    prior = np.asarray(linear_values_of(result.material)["base_color"])
    roughness = np.full(table[0].W.shape[1], uniform)
    for _ in range(ROUGHNESS_ROUNDS):
        rows._weigh_robustly(table, roughness, solution.colour)
        start = search_roughness(table, uniform)
        rough = solve_roughness(table, solution.colour, uniform, start.roughness, held=start.ambiguous)
        # Texels that a better value, their neighbours held, shows to be in the wrong basin: solved again from there.
        jumped = jump_roughness(table, solution.colour, rough.roughness, uniform,
                                held=start.ambiguous | (rough.information < 1.0 / JUMP_SIGMA**2))
        if np.any(jumped != rough.roughness):
            rough = solve_roughness(table, solution.colour, uniform, jumped, held=start.ambiguous)
        roughness = rough.roughness
        photos = [dataclasses.replace(p, A=A.astype(np.float64), B=B.astype(np.float64))
                  for p, t in zip(photos, table) for A, B, _, _ in [t.effective(roughness)]]
        rows._weigh_by_residual(photos, solution.colour)
        solution = solve_texels(photos, rows.n, prior, solution.colour)
    return solution, photos, rough, start.ambiguous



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



def default_size(targets) -> int:
    """What the photos resolve on the sample: the power of two nearest to the
    side, in pixels, of the largest view of it, at most :data:`MAX_MAP_SIZE`."""
    side = max(np.sqrt(np.count_nonzero(t.weight)) for t in targets)
    return int(min(2 ** round(np.log2(max(side, 2.0))), MAX_MAP_SIZE))
