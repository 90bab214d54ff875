"""Seeded random round trips: draw a material, photograph it, fit it, score it.

The proof of issue 8 and the captures of the benchmark suite (``python -m
benchmarks``) come from here; ``tests/test_roundtrip.py`` runs a few. Test and
benchmark machinery, not part of the package: it reads the rigs of
``configs/rigs`` in the repository, and calls the package as a user would:
its public API, but :func:`run_case`, which runs the program end to end
(``cli.main``) and judges its report and exit code.

* :func:`random_material` draws a Common material from the whole box of the
  spec (metals and dielectrics, dark to bright, roughness 0.02 to 1, with and
  without coat and sheen; metals in real metals' colours, :data:`METAL_SATURATION`,
  :data:`METAL_VALUE`), or from a named corner of it (:data:`KINDS`), from a
  seed. Values are as a ``.mat`` file writes them: sRGB-encoded colours,
  perceptual roughness.
* :func:`write_captures` renders that truth with the project's path tracer
  (:func:`omats_fit.render_capture`) at high spp into a rig (``configs/rigs/*.toml``) and
  writes the photos as linear EXR, as 8-bit sRGB PNG (highlights clipped at
  1.0), as JPEG quality 85 and as 8-bit PNG with sensor noise: one capture
  directory each.
* :func:`score` compares a fit with the truth, parameter by parameter, against
  :data:`TOLERANCES`, and sorts each miss into *flagged* (the fit said it was
  unsure: a ``poor_fit`` verdict, or the parameter ``ambiguous`` or
  ``unconstrained``) or *silent* (a wrong answer under a plain ``ok``).
* :data:`STIFF_CASES`: the corners of issue 11 (roughness 0, metals with black
  and white base, a glass-smooth coat, sheen on black, very dark and
  saturated photos, an unknown exposure with a free metallic, ...).
"""

from __future__ import annotations

import colorsys
import dataclasses
import shutil
import tomllib
from pathlib import Path

import numpy as np

from omats_fit import Material, load_capture, render_capture, write_material
from omats_fit.common.color import linear_to_srgb, srgb_to_linear
from omats_fit.capture.photos import read_photo, write_image
from omats_fit.render.scene_material import COLOR_NAMES
from omats_fit.fitting.phases import canonical_sheen
from omats_fit.fitting.verdict import PRECISION

#: The standard rigs (``configs/rigs``), by name.
RIGS_DIR = Path(__file__).resolve().parent.parent / "configs" / "rigs"
RIGS = ("three_points", "envmap", "multiview", "photometric_stereo")

#: Issue 8's tolerances, in the units a .mat file writes (sRGB-encoded base
#: colour, the largest channel error; perceptual roughness): the accuracy the
#: verdict states (a parameter known less well is ``unconstrained``).
TOLERANCES = PRECISION
#: Also reported, with no tolerance in issue 8 (not counted in the fractions).
REPORTED = ("sheen_color", "sheen_roughness")
#: Statuses under which a parameter is not counted: the fit says the photos
#: do not determine it.
UNCOUNTED = ("unconstrained", "ambiguous")

#: Variants of a capture's photos: suffix, and how the linear render becomes the photo.
VARIANTS = ("exr", "png", "jpeg", "noisy")
_SUFFIX = {"exr": ".exr", "png": ".png", "jpeg": ".jpg", "noisy": ".png"}
#: JPEG quality of the ``jpeg`` variant.
JPEG_QUALITY = 85
#: Sensor noise of the ``noisy`` variant, in linear units of full scale:
#: shot noise of a sensor whose full scale holds FULL_WELL electrons, plus read noise.
FULL_WELL = 4000.0
READ_NOISE = 0.002

#: The most saturated sRGB colour (HSV saturation) and the darkest (HSV
#: value) a metal is drawn with (its channels in falling order, red first):
#: its linear channels then stay above 0.2 of its greatest, and its greatest
#: above 0.1 (a plastic reflects 0.06 at most), as every real metal's do
#: (gold's blue is a third of its red; titanium, the darkest, reflects 0.54).
#: omats-fit writes a "metal" out of that range as the dielectric where one
#: explains the photos (``fitting/lobe_choice.py``, ``is_metal_color``);
#: ``tests/test_roundtrip.py`` checks the two agree.
METAL_SATURATION = 0.5
METAL_VALUE = 0.36

#: Named corners of the box, for the benchmark's solver comparison.
KINDS = ("any", "lacquer", "rough_metal", "polished_metal", "sheen_fabric", "dark_dielectric", "plain")


def _color(rng: np.random.Generator, value: tuple[float, float], saturation: tuple[float, float]) -> tuple[float, float, float]:
    """An sRGB colour of random hue with its HSV value and saturation drawn in the ranges."""
    h = rng.uniform(0.0, 1.0)
    s = rng.uniform(*saturation)
    v = rng.uniform(*value)
    return tuple(round(float(c), 4) for c in colorsys.hsv_to_rgb(h, s, v))


def random_material(seed: int, kind: str = "any") -> dict:
    """A Common material drawn from ``seed``: ``{name: value}`` with sRGB
    colours and perceptual roughness; a lobe appears only when its weight is
    above 0. ``kind`` (one of :data:`KINDS`) narrows the box."""
    if kind not in KINDS:
        raise ValueError(f"random_material(): unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    u = rng.uniform
    if kind == "lacquer":
        m = {"base_color": _color(rng, (0.4, 0.9), (0.6, 0.95)), "metallic": 0.0, "roughness": u(0.3, 0.6),
             "clearcoat": u(0.6, 1.0), "clearcoat_roughness": u(0.05, 0.25)}
    elif kind == "rough_metal":
        m = {"base_color": _color(rng, (0.6, 0.95), (0.1, METAL_SATURATION)), "metallic": 1.0, "roughness": u(0.4, 0.7)}
    elif kind == "polished_metal":
        m = {"base_color": _color(rng, (0.6, 0.95), (0.0, METAL_SATURATION)), "metallic": 1.0, "roughness": u(0.06, 0.15)}
    elif kind == "sheen_fabric":
        m = {"base_color": _color(rng, (0.2, 0.6), (0.4, 0.9)), "metallic": 0.0, "roughness": u(0.75, 1.0),
             "sheen": u(0.7, 1.0), "sheen_color": _color(rng, (0.8, 1.0), (0.0, 0.3)), "sheen_roughness": u(0.3, 0.6)}
    elif kind == "dark_dielectric":
        m = {"base_color": _color(rng, (0.03, 0.08), (0.0, 0.6)), "metallic": 0.0, "roughness": u(0.2, 0.4)}
    elif kind == "plain":
        m = {"base_color": _color(rng, (0.3, 0.8), (0.2, 0.8)), "metallic": 0.0, "roughness": u(0.25, 0.5)}
    else:
        # The whole box: dielectrics 55 %, metals 35 %, in between 10 %;
        # brightness (HSV value of the sRGB colour) uniform from 0.03 to 0.95.
        which = rng.uniform()
        metallic = 0.0 if which < 0.55 else 1.0 if which < 0.9 else u(0.1, 0.9)
        value = u(0.03, 0.95)
        saturation = 0.9
        if metallic > 0.0:  # real metals' colours (a half metal's too): the same draw, mapped into their range
            value, saturation = METAL_VALUE + (value - 0.03) * (0.95 - METAL_VALUE) / 0.92, METAL_SATURATION
        m = {"base_color": _color(rng, (value, value), (0.0, saturation)), "metallic": metallic, "roughness": u(0.02, 1.0)}
        if rng.uniform() < 0.3:
            m.update(clearcoat=u(0.2, 1.0), clearcoat_roughness=u(0.02, 0.5))
        if rng.uniform() < (0.3 if metallic == 0.0 else 0.1):
            m.update(sheen=u(0.3, 1.0), sheen_color=_color(rng, (0.5, 1.0), (0.0, 0.6)), sheen_roughness=u(0.1, 1.0))
    if m["metallic"] > 0.0:  # real metals reflect no more green or blue than red (zinc's 1.28 times at most)
        m["base_color"] = tuple(sorted(m["base_color"], reverse=True))
    return {k: (round(float(v), 4) if not isinstance(v, tuple) else v) for k, v in m.items()}


def describe(values: dict) -> str:
    """A short label: ``metal r0.12 cc0.8/0.05 sh0.9``."""
    parts = ["metal" if values.get("metallic", 0) >= 0.5 else "dielectric", f"r{values.get('roughness', 0.5):.2f}"]
    if values.get("clearcoat", 0) > 0:
        parts.append(f"cc{values['clearcoat']:.2f}/{values.get('clearcoat_roughness', 0):.2f}")
    if values.get("sheen", 0) > 0:
        parts.append(f"sh{values['sheen']:.2f}/{values.get('sheen_roughness', 0.5):.2f}")
    return " ".join(parts)


def write_truth(path: Path, values: dict, material_type: str = "common") -> None:
    """``values`` (.mat units) as a ``.mat`` file."""
    write_material(path, Material(material_type=material_type, **{k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in values.items()}))


def rig_path(rig: str | Path) -> Path:
    """A rig by name (``configs/rigs/NAME.toml``) or path."""
    p = Path(rig)
    if p.suffix == ".toml":
        return p
    return RIGS_DIR / f"{rig}.toml"


def rig_text(rig: str | Path, *, suffix: str = ".exr", size: int | None = None, photo_extra: str = "") -> str:
    """The rig's TOML with every photo's file given ``suffix``, the camera
    resized to ``size`` (longest side; per photo too) and ``photo_extra`` lines
    added to every ``[[photo]]`` (e.g. ``exposure = "fit"``)."""
    text = rig_path(rig).read_text()
    data = tomllib.loads(text)
    for photo in data.get("photo", []):
        old = photo["file"]
        text = text.replace(f'file = "{old}"', f'file = "{Path(old).stem}{suffix}"' + (f"\n{photo_extra}" if photo_extra else ""))
    if size is not None:
        cam = data["camera"]
        w, h = cam.get("width", 128), cam.get("height", 128)
        scale = size / max(w, h)
        text = text.replace(f"width = {w}\n", f"width = {max(1, round(w * scale))}\n", 1)
        text = text.replace(f"height = {h}\n", f"height = {max(1, round(h * scale))}\n", 1)
    return text


def _aux_files(rig: str | Path) -> list[Path]:
    """Files a rig names besides photos (environment maps, meshes)."""
    data = tomllib.loads(rig_path(rig).read_text())
    names = [light["file"] for light in data.get("light", []) if "file" in light]
    names += [light["file"] for p in data.get("photo", []) for light in p.get("light", []) if "file" in light]
    if "file" in data.get("sample", {}):
        names.append(data["sample"]["file"])
    return [rig_path(rig).parent / n for n in dict.fromkeys(names)]


def render_truth(directory: Path, values: dict, rig: str | Path, *, spp: int = 512, size: int | None = None, seed: int = 0,
                 photo_extra: str = "", material_type: str = "common", scale: float = 1.0, renderer: str = "path") -> Path:
    """A capture directory whose EXR photos are renders of ``values``
    (:func:`omats_fit.render_capture` at ``spp``, path-traced unless
    ``renderer`` says ``deferred``). ``scale`` multiplies the photos (an
    exposure the capture does not know, with ``exposure = "fit"``)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "capture.toml").write_text(rig_text(rig, suffix=".exr", size=size, photo_extra=photo_extra))
    for aux in _aux_files(rig):
        shutil.copyfile(aux, directory / aux.name)
    write_truth(directory / "truth.mat", values, material_type)
    capture = load_capture(directory, photos_must_exist=False)
    images = render_capture(directory / "truth.mat", capture, renderer=renderer, spp=spp, seed=seed)
    for photo, image in zip(capture.photos, images):
        write_image(photo.file, image * np.float32(scale))
    return directory


def photo_files(directory: Path) -> list[Path]:
    data = tomllib.loads((Path(directory) / "capture.toml").read_text())
    return [Path(directory) / p["file"] for p in data.get("photo", [])]


def _write_8bit(path: Path, linear: np.ndarray, quality: int | None = None) -> None:
    import OpenImageIO as oiio

    data = np.round(linear_to_srgb(np.clip(linear, 0.0, 1.0)) * 255).astype(np.uint8)
    spec = oiio.ImageSpec(data.shape[1], data.shape[0], 3, oiio.UINT8)
    if quality is not None:
        spec.attribute("Compression", f"jpeg:{quality}")
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec) or not out.write_image(data):
        raise OSError(f"cannot write {path}: {oiio.geterror()}")
    out.close()


def derive_variant(exr_capture: Path, directory: Path, variant: str, *, seed: int = 0) -> Path:
    """A copy of ``exr_capture`` whose photos are ``variant`` (:data:`VARIANTS`)."""
    if variant not in VARIANTS:
        raise ValueError(f"derive_variant(): unknown variant {variant!r}")
    exr_capture, directory = Path(exr_capture), Path(directory)
    if variant == "exr":
        return exr_capture
    directory.mkdir(parents=True, exist_ok=True)
    text = (exr_capture / "capture.toml").read_text()
    rng = np.random.default_rng([seed, VARIANTS.index(variant)])
    for photo in photo_files(exr_capture):
        out = directory / (photo.stem + _SUFFIX[variant])
        text = text.replace(f'file = "{photo.name}"', f'file = "{out.name}"')
        linear = read_photo(photo).rgb.astype(np.float64)
        if variant == "noisy":
            sd = np.sqrt(np.maximum(linear, 0.0) / FULL_WELL + READ_NOISE**2)
            linear = linear + rng.normal(size=linear.shape) * sd
        _write_8bit(out, linear, JPEG_QUALITY if variant == "jpeg" else None)
    (directory / "capture.toml").write_text(text)
    photos = {p.name for p in photo_files(exr_capture)}
    for extra in exr_capture.iterdir():  # truth.mat, environment maps, meshes
        if extra.is_file() and extra.name != "capture.toml" and extra.name not in photos:
            shutil.copyfile(extra, directory / extra.name)
    return directory


def write_captures(directory: Path, values: dict, rig: str | Path, variants=("exr", "png"), *, spp: int = 512,
                   size: int | None = None, seed: int = 0, photo_extra: str = "", scale: float = 1.0,
                   material_type: str = "common", renderer: str = "path") -> dict[str, Path]:
    """``{variant: capture directory}`` for ``values`` photographed in ``rig``:
    ``directory/exr`` rendered, the others derived from it."""
    directory = Path(directory)
    exr = render_truth(directory / "exr", values, rig, spp=spp, size=size, seed=seed, photo_extra=photo_extra, scale=scale,
                       material_type=material_type, renderer=renderer)
    return {v: derive_variant(exr, directory / v, v, seed=seed) for v in variants}


def clipped_fraction(capture: Path) -> float:
    """The fraction of the photos' channels on the sample (non-black pixels)
    at the 8-bit clip level; 0 for float photos."""
    n, clipped = 0, 0
    for photo in photo_files(capture):
        p = read_photo(photo, allow_black=True)
        on = p.rgb.max(axis=-1) > 0
        n += int(on.sum()) * 3
        if p.clipped is not None:
            clipped += int(p.clipped[on].sum())
    return clipped / max(n, 1)


# ---- Scoring ---------------------------------------------------------------

_LOBE_OF = {"clearcoat_roughness": "clearcoat", "sheen_color": "sheen", "sheen_roughness": "sheen"}


def _error(name: str, got, true) -> float:
    return float(np.max(np.abs(np.subtract(np.asarray(got, float), np.asarray(true, float)))))


@dataclasses.dataclass(frozen=True)
class Score:
    """One parameter of one fit against its truth.

    ``status`` is the verdict's word for it (``constrained``, ``at_bound``,
    ``ambiguous``, ``unconstrained``), or ``left_out`` when the fit did not
    free it. ``counted``: fitted and not ambiguous or unconstrained (issue 8's
    "parameters the rig constrains"). ``kind``: ``within``, ``flagged`` (a
    miss under a ``poor_fit`` verdict), ``silent`` (a miss under ``ok``), or
    ``not counted``. ``sigma``: the reported standard error (largest channel).
    """

    name: str
    truth: object
    value: object
    error: float
    tolerance: float | None
    status: str
    counted: bool
    kind: str
    sigma: float | None


def truth_value(truth: dict, name: str):
    """The truth's value of ``name``; None where it has no meaning (a lobe's
    roughness or colour when the lobe is off). Sheen as the fit writes it, as
    its strength (:func:`omats_fit.fitting.phases.canonical_sheen`): a
    render depends on the product of its weight and colour alone."""
    if truth.get("sheen") and name in ("sheen", "sheen_color"):
        color = srgb_to_linear(np.asarray(truth.get("sheen_color", (1.0, 1.0, 1.0)), float))
        strength = canonical_sheen({"sheen": truth["sheen"], "sheen_color": color})
        if name == "sheen":
            return strength["sheen"]
        return tuple(float(c) for c in linear_to_srgb(np.asarray(strength["sheen_color"])))
    if name in ("clearcoat", "sheen"):
        return truth.get(name, 0.0)
    lobe = _LOBE_OF.get(name)
    if lobe is not None and truth.get(lobe, 0.0) <= 0.0:
        return None
    return truth.get(name)


def fitted_value(values: dict, name: str):
    """The written value of ``name``; a lobe weight the fit left out is 0 (the
    written material has none); None for a lobe parameter of an absent lobe."""
    if name in values:
        return values[name]
    if name in ("clearcoat", "sheen"):
        return 0.0
    return None


def score(truth: dict, result) -> list[Score]:
    """Every parameter of issue 8's list (and :data:`REPORTED`) that has a
    truth and a fitted value, scored. ``result`` is a :class:`FitResult`
    (or anything with ``values``, ``fitted``, ``uncertainty`` and ``verdict``)."""
    verdict = result.verdict or {}
    statuses = verdict.get("parameters", {})
    ok = verdict.get("status", "ok") == "ok"
    out = []
    for name in (*TOLERANCES, *REPORTED):
        true, got = truth_value(truth, name), fitted_value(result.values, name)
        if true is None or got is None:
            continue
        status = statuses.get(name, "constrained") if name in result.fitted else "left_out"
        tolerance = TOLERANCES.get(name)
        counted = tolerance is not None and name in result.fitted and status not in UNCOUNTED
        error = _error(name, got, true)
        if not counted:
            kind = "not counted"
        elif error <= tolerance:
            kind = "within"
        else:
            kind = "flagged" if not ok else "silent"
        sigma = None  # none given
        if name in result.uncertainty:  # null there: not determined at all
            given = np.atleast_1d(np.asarray(result.uncertainty[name], dtype=object))
            sigma = float(np.max([np.inf if v is None else v for v in given]))
        out.append(Score(name, true, got, error, tolerance, status, counted, kind, sigma))
    return out


def parameter_error(truth: dict, values: dict, names=None) -> float:
    """The largest error over the truth's parameters (issue 8's list, .mat
    units): the single number the benchmark plots against time. A lobe the
    truth lacks counts by its weight only."""
    worst = 0.0
    for name in names or TOLERANCES:
        true, got = truth_value(truth, name), fitted_value(values, name)
        if true is None or got is None:
            continue
        worst = max(worst, _error(name, got, true))
    return worst


def srgb_values(linear: dict) -> dict:
    """Values with linear colours (the fit's working values) in .mat units."""
    return {k: (tuple(float(c) for c in linear_to_srgb(np.clip(np.asarray(v, float), 0.0, 1.0))) if k in COLOR_NAMES else v)
            for k, v in linear.items()}


# ---- Stiff and extreme cases (issue 11) --------------------------------------


@dataclasses.dataclass(frozen=True)
class Case:
    """One stiff or extreme case: a truth in a rig, with the photo variant and
    what the capture adds. ``fit`` narrows the free parameters (None: decide);
    ``renderer`` photographs it (``omats-fit render --renderer``);
    ``scale`` multiplies the photos; ``photo_extra`` is added to each
    ``[[photo]]``; ``material_type`` is ``common`` or ``illuminant``."""

    name: str
    truth: dict
    rig: str = "three_points"
    variant: str = "exr"
    fit: tuple[str, ...] | None = None
    scale: float = 1.0
    photo_extra: str = ""
    material_type: str = "common"
    note: str = ""
    renderer: str = "path"


STIFF_CASES: tuple[Case, ...] = (
    # A path tracer cannot photograph these: a point light's mirror image on
    # GGX alpha 1e-4 is a spot about 1e-6 of a pixel, which every one of its
    # samples misses (no BSDF sample can hit a point light), so its photo
    # shows no highlight at all and a rough dielectric explains it best.
    # Deferred shading draws that spot with its expected energy, in its pixel,
    # as a camera would.
    Case("roughness 0", {"base_color": (0.6, 0.3, 0.2), "metallic": 0.0, "roughness": 0.0}, renderer="deferred",
         note="photographed by deferred shading (a path tracer's samples miss the point lights' mirror images)"),
    Case("roughness 0.01", {"base_color": (0.6, 0.3, 0.2), "metallic": 0.0, "roughness": 0.01}, renderer="deferred",
         note="photographed by deferred shading, as roughness 0"),
    Case("roughness 1", {"base_color": (0.6, 0.3, 0.2), "metallic": 0.0, "roughness": 1.0}),
    Case("dielectric, black base", {"base_color": (0.0, 0.0, 0.0), "metallic": 0.0, "roughness": 0.3}),
    Case("dielectric, white base", {"base_color": (1.0, 1.0, 1.0), "metallic": 0.0, "roughness": 0.3}),
    Case("metal, black base", {"base_color": (0.0, 0.0, 0.0), "metallic": 1.0, "roughness": 0.3},
         note="a black metal reflects nothing: only the base colour is determined"),
    Case("metal, white base", {"base_color": (1.0, 1.0, 1.0), "metallic": 1.0, "roughness": 0.3}),
    Case("clearcoat 1, coat roughness 0", {"base_color": (0.1, 0.3, 0.7), "metallic": 0.0, "roughness": 0.5,
                                           "clearcoat": 1.0, "clearcoat_roughness": 0.0}),
    Case("sheen 1 on black", {"base_color": (0.0, 0.0, 0.0), "metallic": 0.0, "roughness": 0.9, "sheen": 1.0,
                              "sheen_color": (0.9, 0.9, 0.9), "sheen_roughness": 0.5}),
    Case("sheen roughness 0", {"base_color": (0.3, 0.1, 0.4), "metallic": 0.0, "roughness": 0.8, "sheen": 1.0,
                               "sheen_color": (1.0, 1.0, 1.0), "sheen_roughness": 0.0}),
    Case("sheen roughness 1", {"base_color": (0.3, 0.1, 0.4), "metallic": 0.0, "roughness": 0.8, "sheen": 1.0,
                               "sheen_color": (1.0, 1.0, 1.0), "sheen_roughness": 1.0}),
    Case("clipped highlights, 8-bit", {"base_color": (0.8, 0.75, 0.7), "metallic": 1.0, "roughness": 0.1}, variant="png"),
    Case("very dark photo, 8-bit", {"base_color": (0.5, 0.45, 0.4), "metallic": 0.0, "roughness": 0.4}, variant="png",
         photo_extra="exposure = 7.0", note="exposed 7 EV under (stated): the sample's values are below 10/255"),
    Case("99 % saturated photo", {"base_color": (0.7, 0.7, 0.7), "metallic": 0.0, "roughness": 0.5}, variant="png",
         photo_extra="exposure = -7.0", note="exposed 7 EV over (stated): nearly every pixel clipped"),
    Case("Illuminant 1e4 cd/m2", {"emissive_color": (1.0, 0.9, 0.8), "luminance": 10000.0}, rig="three_points",
         material_type="illuminant"),
    Case("exposure gain, free metallic", {"base_color": (0.7, 0.6, 0.5), "metallic": 1.0, "roughness": 0.35},
         fit=("base_color", "metallic", "roughness"), photo_extra='exposure = "fit"', scale=2.5,
         note="an unknown gain and a metal's F0 trade off exactly"),
)


def _strict_json(text: str) -> list[str]:
    """The non-finite constants (NaN, Infinity) a JSON text holds."""
    import json

    found = []

    def constant(name):
        found.append(name)
        return float(name.replace("Infinity", "inf"))

    json.loads(text, parse_constant=constant)
    return found


def _linear(values: dict) -> dict:
    return {k: (tuple(float(c) for c in srgb_to_linear(np.asarray(v, float))) if k in COLOR_NAMES else float(v)) for k, v in values.items()}


def jacobian_finite(capture_dir: Path, values: dict, resolution: int) -> bool:
    """Whether the deferred renderer's image and Jacobian (every Common
    parameter in ``values``, .mat units) are finite for the capture's photos."""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import omats2_bsdf

    from omats_fit.fitting.types import FIT_NAMES
    from omats_fit.capture.targets import photo_targets

    capture = load_capture(capture_dir)
    targets = photo_targets(capture, resolution=resolution)
    full = {"base_color": (0.5, 0.5, 0.5), "metallic": 0.0, "roughness": 0.5, **_linear({k: v for k, v in values.items() if k in FIT_NAMES})}
    renderer = DeferredRenderer(capture.sample, [t.view for t in targets], omats2_bsdf(full))
    renderer.set(full)
    names = [n for n in FIT_NAMES if n in full]
    images, jacobians, _ = renderer.jacobian(names)
    return all(np.all(np.isfinite(a)) for a in [*images, *jacobians])


def losses(capture_dir: Path, values: list[dict], resolution: int, gains=None) -> list[float]:
    """The fit's loss (``omats_fit.fitting.objective``, deferred shading at the
    fitting resolution) of each of ``values`` (.mat units), with its exposure
    gain (1 where not given): is the truth a better explanation of the photos
    than the fit's answer (the search missed it), or not (the photos cannot
    tell them apart)?"""
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import omats2_bsdf

    from omats_fit.fitting.types import FIT_NAMES
    from omats_fit.fitting.objective import Objective, Packing, loss_of
    from omats_fit.capture.targets import photo_targets

    capture = load_capture(capture_dir)
    targets = photo_targets(capture, resolution=resolution)
    lobes = {"clearcoat": 0.0, "clearcoat_roughness": 0.0, "sheen": 0.0, "sheen_color": (1.0, 1.0, 1.0), "sheen_roughness": 0.5}
    sets = [{**lobes, **_linear({k: v for k, v in v.items() if k in FIT_NAMES})} for v in values]
    renderer = DeferredRenderer(capture.sample, [t.view for t in targets], omats2_bsdf(sets[0]))
    objective = Objective(renderer, targets, Packing([], any(t.fit_gain for t in targets)), {})
    out = []
    for v, g in zip(sets, gains or [1.0] * len(sets)):
        renderer.set(v)
        out.append(loss_of(np.concatenate(objective.residual_parts(renderer.render(), g))))
    return out


#: The truth is a clearly better explanation than the fit's answer when its
#: loss is below this fraction of the answer's: the search missed it.
BETTER = 0.8
#: An answer whose loss is below this matches the photos to a relative RMS
#: of about 4e-4 (an 8-bit step at mid grey is about 2 %): no photo tells it
#: from the truth, whatever the ratio of two such losses.
NEGLIGIBLE_LOSS = 1e-7


@dataclasses.dataclass
class CaseResult:
    """What :func:`run_case` found.

    ``outcome``:

    * ``within``: every scored parameter within tolerance;
    * ``explicit``: a miss, and the report says so (exit 3 / ``poor_fit``, or
      each missed parameter ``ambiguous`` or ``unconstrained``);
    * ``at bound only``: a miss whose only flag is the parameter's
      ``at_bound`` (issue 11 counts "at a bound" as explicit; the value is
      still wrong);
    * ``left out``: the fit left out a lobe the truth has, and the truth
      explains the photos no better than the answer (they cannot show it);
    * ``silent``: a miss under a plain ``ok`` and exit 0 (a bug), a left-out
      lobe included when the truth explains the photos clearly better;
    * ``crash``: no report.

    ``finite``: no NaN or Inf in the report or in the Jacobian at the fitted
    values and at the truth.
    """

    case: Case
    exit_code: int | None
    report: dict
    scores: list
    non_finite: list
    jacobian_finite: bool
    outcome: str
    error: str = ""
    truth_loss: float | None = None
    fit_loss: float | None = None

    @property
    def search_missed(self) -> bool:
        """The truth explains the photos clearly better than the answer."""
        return self.truth_loss is not None and self.fit_loss is not None and self.truth_loss < BETTER * self.fit_loss

    @property
    def finite(self) -> bool:
        return not self.non_finite and self.jacobian_finite


#: Statuses that state a parameter's trouble explicitly (issue 11).
EXPLICIT = ("ambiguous", "unconstrained")
#: An Illuminant's luminance: relative tolerance.
LUMINANCE_RTOL = 0.01


def run_case(case: Case, directory: Path, *, size: int = 64, spp: int = 512, resolution: int | None = None) -> CaseResult:
    """Photograph ``case.truth`` in its rig, fit it with the command line
    (``omats-fit DIR --report``: the program end to end), and judge the report: no NaN or Inf in it
    or in the Jacobian at the fitted values and at the truth, and either within
    tolerance or explicit about the miss."""
    import contextlib
    import io
    import json

    from omats_fit.forward.deferred import DEFAULT_SUBPIXELS

    from omats_fit.cli import main

    directory = Path(directory)
    with contextlib.redirect_stderr(io.StringIO()):
        # Deferred photos are shaded as the fit shades (k x k subpixels, which
        # `render --renderer deferred` takes as k^2 spp): the photo is then
        # the model itself at the truth.
        spp = DEFAULT_SUBPIXELS**2 if case.renderer == "deferred" else spp
        caps = write_captures(directory / "capture", case.truth, case.rig, (case.variant,), spp=spp, size=size,
                              photo_extra=case.photo_extra, scale=case.scale, material_type=case.material_type,
                              renderer=case.renderer)
    capture = caps[case.variant]
    out, report_path = directory / "fit.mat", directory / "fit.json"
    resolution = resolution or size
    args = [str(capture), "--out", str(out), "--report", str(report_path), "--quiet", "--resolution", str(resolution)]
    if case.fit:
        args += ["--fit", ",".join(case.fit)]
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr):
            code = main(args)  # the command line itself: its report file and exit code are what is judged
    except BaseException as exc:  # noqa: BLE001 - a crash is a finding
        return CaseResult(case, None, {}, [], [], False, "crash", f"{type(exc).__name__}: {exc}")
    if not report_path.is_file():
        return CaseResult(case, code, {}, [], [], False, "crash", f"exit {code}, no report: {stderr.getvalue().strip()[-300:]}")
    text = report_path.read_text()
    non_finite = _strict_json(text)
    report = json.loads(text)
    verdict = report.get("verdict", {})
    statuses = verdict.get("parameters", {})
    if case.material_type == "illuminant":
        m = report.get("material", {})
        ok_lum = abs(m.get("luminance", 0.0) / case.truth["luminance"] - 1.0) <= LUMINANCE_RTOL
        ok_col = _error("emissive_color", m.get("emissive_color", (0, 0, 0)), case.truth["emissive_color"]) <= TOLERANCES["base_color"]
        within = ok_lum and ok_col and report.get("material_type", "illuminant") == "illuminant"
        outcome = "within" if within else ("explicit" if code == 3 else "silent")
        return CaseResult(case, code, report, [], non_finite, True, outcome)
    fitted = dataclasses.make_dataclass("R", ["values", "fitted", "uncertainty", "verdict"])(
        report.get("material", {}), report.get("fitted", []), report.get("uncertainty", {}), verdict)
    scores = score(case.truth, fitted)
    finite = jacobian_finite(capture, report.get("material", {}), resolution) and jacobian_finite(capture, case.truth, resolution)
    misses = [s for s in scores if s.tolerance is not None and s.error > s.tolerance]
    fitted_misses = [s for s in misses if s.status != "left_out"]
    gain = report.get("exposure_gain")
    truth_loss, fit_loss = losses(capture, [case.truth, report.get("material", {})], resolution,
                                  None if gain is None else [case.scale, gain])
    hidden = not truth_loss < BETTER * fit_loss or fit_loss < NEGLIGIBLE_LOSS
    if not misses:
        outcome = "within"
    elif code == 3 or verdict.get("status") == "poor_fit":
        outcome = "explicit"
    elif all(s.status in EXPLICIT for s in fitted_misses) and hidden:
        outcome = "explicit" if fitted_misses else "left out"
    elif all(s.status in (*EXPLICIT, "at_bound") for s in fitted_misses) and hidden:
        outcome = "at bound only"
    else:
        outcome = "silent"
    return CaseResult(case, code, report, scores, non_finite, finite, outcome, truth_loss=truth_loss, fit_loss=fit_loss)


__all__ = [
    "KINDS", "RIGS", "STIFF_CASES", "CaseResult", "run_case", "jacobian_finite", "TOLERANCES", "VARIANTS", "Case", "Score", "clipped_fraction", "derive_variant",
    "describe", "parameter_error", "random_material", "render_truth", "rig_text", "score", "srgb_values",
    "write_captures", "write_truth",
]
