"""What a map fit writes and reports: each map filled where no photo sees
it, tested against its noise (a map that is noise is not written), made
tileable if asked, with its uncertainty picture, coverage and report entry;
the PNG writer."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..common.color import linear_to_srgb, srgb_to_linear
from ..mat.material import TextureMap
from .rows import linear_values_of

#: A map is written only if its texels vary by more than this many of their
#: standard errors (RMS over seen texels): else it is noise about the uniform value.
NOISE_SIGMAS = 2.0
#: The sigma pictures' full scale: sRGB-encoded base colour, perceptual roughness.
SIGMA_FULL_SCALE = {"base_color": 0.05, "roughness": 0.15}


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



def finish_maps(result, solution, photos, mapping, n: int, map_options, name: str, elapsed: float) -> MapResult:
    """The map filled, tested against noise, made tileable if asked, and the
    material and report that describe it."""
    from ..mat.omats1 import omats1_from_omats2
    from .fill import fill_unseen, make_tileable
    from .texels import SEEN_WEIGHT, noise_gain, photo_sandwich_variance

    seen = (solution.seen >= SEEN_WEIGHT).reshape(n, n)
    grazing = np.zeros(n * n) if solution.grazing is None else solution.grazing
    censored_only = ~seen & (solution.censored - grazing >= SEEN_WEIGHT).reshape(n, n)
    grazing_only = ~seen & ~censored_only & (grazing >= SEEN_WEIGHT).reshape(n, n)
    colour = np.clip(solution.colour, 0.0, 1.0).reshape(n, n, 3)
    gain = noise_gain(photos, solution, n)
    with np.errstate(divide="ignore"):
        # The larger of what the noise implies and what the photos' disagreement shows.
        variance = np.maximum(1.0 / solution.diagonal, photo_sandwich_variance(photos, solution))
    sigma = np.sqrt(gain * variance).reshape(n, n, 3)
    sigma[~seen] = np.inf  # filled, not measured: the picture's full scale
    uniform = np.asarray(linear_values_of(result.material)["base_color"])
    variation = _variation_in_sigmas(colour, sigma, seen, uniform)
    written = bool(seen.any()) and variation > NOISE_SIGMAS
    image = fill_unseen(colour, ~seen, fill_order(mapping))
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
                        "repeat_m": mapping.size,
                        "along": "the sample's normal" if mapping.axis is None else "the first camera's view"},
            "sigma": {
                "median": float(np.median(sigma_seen)) if sigma_seen.size else None,
                "p95": float(np.percentile(sigma_seen, 95)) if sigma_seen.size else None,
                "units": "sRGB-encoded base colour, the largest channel's standard error per texel",
                "picture_full_scale": SIGMA_FULL_SCALE["base_color"],
                "noise_gain": gain,
            },
            "variation_sigmas": variation,
            "coverage": {"seen": float(seen.mean()), "censored_only": float(censored_only.mean()),
                         "grazing_only": float(grazing_only.mean()), "filled": float((~seen).mean())},
            "tileable": map_options.tileable,
            "cg_iterations": solution.iterations,
        },
        "alternations": map_options.alternations,
        "time_s": elapsed,
        "notes": notes,
    }
    codes = lambda x: np.round(np.clip(x, 0.0, 1.0) * 255).astype(np.uint8)  # noqa: E731
    coverage = np.select([seen, censored_only, grazing_only], [255, 128, 64], 0).astype(np.uint8)
    return MapResult(
        material=material, result=result, report=report,
        images={"_base_color": codes(linear_to_srgb(image))} if written else {},
        pictures={"_base_color_sigma": codes(np.max(srgb_sigma, axis=2) / SIGMA_FULL_SCALE["base_color"]), "_coverage": coverage},
        colour=colour, sigma=sigma, seen=seen,
    )



def add_roughness(maps: MapResult, rough, ambiguous: np.ndarray, mapping, n: int, map_options, name: str) -> None:
    """The roughness map's image, sigma picture, report entry and key;
    ``ambiguous`` (n, n), the texels held at the prior's value."""
    from .fill import fill_unseen, make_tileable
    from .roughness import ROUGHNESS_PRIOR_SD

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
    image = fill_unseen(values[..., None], ~seen, fill_order(mapping))[..., 0]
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



def fill_order(mapping) -> int:
    """The fill of unseen texels (:func:`.fill.fill_unseen`): biharmonic on a
    swatch (a few holes in a seen square), harmonic on a view-mapped sample
    (the square around its outline is unseen: a fill that keeps to the seen values)."""
    return 2 if mapping.axis is None else 1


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
