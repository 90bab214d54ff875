"""OMATS1 <-> OMATS2 by rendering and refitting (``omats-fit convert``).

An OMATS1 material is rendered the way older real-time applications showed it
(the ``omats1`` Phong plugin) in the conversion rig (``data/convert_rig.toml``):
the whole sphere from two sides under three point lights and a studio
environment (where OMATS1's mirror ``reflection`` shows), two close-ups
of single highlights (where the highlight's shape weighs as much as the rest
of the sphere), and the same two sides in a room of hard-edged window panels
without point lights (where a mirror shows edges that a diffuse or blurred
grey cannot). Those renders are the photos of an OMATS2 fit.

Import (:func:`convert_material`)
    0. Which kinds are candidates: a mirror term (:func:`mirror_term`) of at
       least :data:`METAL_MIRROR` is a metal, and is measured against the
       metal derivation; a visible diffuse of another hue than ``spe``
       (:func:`diffuse_rules_out_metal`) a dielectric; otherwise both.
    1. A global search (:func:`search`): roughness levels for a pure
       dielectric and, where OMATS1's specular colour is at least a
       dielectric's F0, a pure metal; the base colour solved per channel on
       the exact loss (:func:`project_base`).
    2. Local solves (:func:`refine`, Levenberg-Marquardt as the fit's) of
       base colour and roughness on every view from the search's best
       dielectric, its best metal, and the analytic derivation
       (:func:`omats_fit._convert.omats2_from_omats1`). Metallic stays 0 or
       1: an intermediate value fits OMATS1's dark channels a little better
       (OMATS2 has no specular level) but describes no real material.
    3. The *image error* (:func:`image_error`) of each candidate and of the
       analytic derivation: the fit's loss (``0.5 * sum(r**2)``,
       :mod:`._objective`) against the OMATS1 renders, every view and pixel.
       The refit is written only if its image error is lower than the
       analytic one's; otherwise the analytic answer is, and the report says so.
       Where the best metal and dielectric are within :data:`KIND_TIE`, the
       report lists both (:func:`_kinds_compared`).

    The fit's own pipeline (:func:`omats_fit._fit.fit_targets`) is not used:
    it draws an environment's quadrature once, at roughness 0.5, and a
    mirror-like metal's environment view is then wrong by far more than the
    differences between candidates (tests/test_convert.py measures it).

Export (:func:`omats1_from_omats2_fitted`)
    The OMATS1 keys written beside an OMATS2 material (``spe``, ``shi``,
    ``reflection``; ``dif`` is the shared key) are fitted to the OMATS2 renders
    in the same rig: a grid over ``shi`` and ``reflection``, with the level of
    ``spe`` in closed form (the Phong render is linear in it; its colour is
    grey for a dielectric, the base colour for a metal), against the analytic keys
    of :func:`omats_fit._convert.omats1_from_omats2`; the analytic keys are
    kept where their image error is as low.

The environment and deferred shading
    Deferred shading integrates an environment with a fixed quadrature whose
    BSDF half is drawn at the values the renderer was built with. Far from
    them (a mirror-like metal, when drawn at roughness 0.5) the quadrature
    misses the narrow lobe: the image is wrong by far more than the
    differences the fit must see. So the environment views are rendered by a
    renderer *anchored* at the candidate (:class:`RigRenderer`): drawn anew
    at every roughness level of the search and at the start of each local
    solve, and the image error of every candidate is measured by one
    anchored at that candidate with more samples. The point-lit views are
    exact and need no anchor.

OMATS1's mirror lobe is a delta: deferred shading (which evaluates BSDFs)
cannot show it, so the reference adds it: what a perfect mirror shows in each
environment view (path traced once per process, material-independent) times
``spe * reflection * (1 - tra)``, exactly what the ``omats1`` plugin's mirror
sample weighs.

Transparency (``tra``, the same key and alpha-blending meaning in both models)
and texture maps are carried over unchanged; the fit is of the opaque look,
with the base colour image's mean colour as the diffuse where the image is
found (:func:`_base_color_image`), else the uniform ``dif``.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ._color import linear_to_srgb, srgb_to_linear
from ._constants import CONVERT_RIG  # omats_fit/data/convert_rig.toml, package data
from ._convert import DIELECTRIC_F0, omats1_from_omats2, omats2_from_omats1
from ._material import Material

#: Directions per hit in environment views: the OMATS1 reference, the image
#: error's evaluation, and the local solve.
REFERENCE_LIGHT_SAMPLES = 128
EVAL_LIGHT_SAMPLES = 64
SOLVE_LIGHT_SAMPLES = 24
#: Samples per pixel of the (material-independent) mirror image.
MIRROR_SPP = 256
#: Roughness levels of the global search (the environment's quadrature is
#: drawn anew at each: the fit's own 12 levels cost too much here).
ROUGHNESS_LEVELS = (0.03, 0.08, 0.15, 0.25, 0.4, 0.6, 0.85)
#: Metallic levels of the global search: the physically plausible materials.
SEARCH_METALLIC = (0.0, 1.0)
#: Base colour levels per channel of the search's projection, and golden
#: section steps after it.
BASE_LEVELS, GOLDEN_STEPS = 24, 12
#: Auto-exposed views: their gain is searched within exp(+-GAIN_RANGE), and
#: alternated with the base colour this many times in the search.
GAIN_RANGE, GAIN_ROUNDS = 5.0, 3
#: Solver steps per local solve.
REFINE_STEPS = 12
#: A dielectric cannot show a Phong highlight whose specular colour is
#: stronger than this (linear; F0 0.04 and a coat's 0.04 besides).
DIELECTRIC_SPECULAR_LIMIT = 0.15
#: Glossy stays glossy: where the analytic roughness (the Phong exponent's
#: highlight width) is below GLOSSY_BELOW, the refit's roughness is kept
#: within GLOSSY_BAND of it (see :func:`_keep_gloss`).
GLOSSY_BELOW, GLOSSY_BAND = 0.4, 0.1
#: Chrome is metal (issue 21): an OMATS1 material whose mirror term
#: (``reflection * spe``, largest channel, linear: the weight of the
#: ``omats1`` plugin's mirror sample) is at least this converts as a metal.
#: No OMATS2 dielectric, coat included, reflects more than about 8 % at
#: normal incidence; spec appendix B asks for metallic 1.0 on such surfaces.
METAL_MIRROR = 0.5
#: A lacquer, not a metal: OMATS1's diffuse colour is visible (largest linear
#: channel at least LACQUER_DIFFUSE) and its chromaticity (rgb / sum) differs
#: from the specular colour's by more than LACQUER_HUE in some channel (a
#: grey mirror over a coloured diffuse: 0.5 and more; gold, brass, copper,
#: whose diffuse has about their reflection's hue: 0.15 at most).
LACQUER_DIFFUSE, LACQUER_HUE = 0.03, 0.3
#: Metal and dielectric this close in image error (relative) are both
#: listed in the report, with why the written one won.
KIND_TIE = 0.10
#: Shininess and reflection levels of the export fit.
SHININESS_LEVELS = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 1024.0)
REFLECTION_LEVELS = (0.0, 0.25, 0.5, 0.75, 1.0)
#: The analytic export is kept where its image error is within this fraction
#: of the fitted one's ("as low").
EXPORT_TIE = 0.02


# ---- The rig ----------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)  # hashed by identity: cached per process
class Rig:
    """The conversion rig, ready to render: the sample, one view per photo,
    each view's silhouette weight (cropped to the view's window), and which
    views have an environment (a light that is not a point, spot or
    directional one)."""

    path: Path
    sample: object
    views: tuple
    names: tuple[str, ...]
    weights: tuple[np.ndarray, ...]
    environment: tuple[bool, ...]
    #: Views exposed automatically (``exposure = "fit"``): one unknown gain
    #: shared by them, solved for every candidate.
    fit_gain: tuple[bool, ...] = ()


@functools.lru_cache(maxsize=4)
def load_rig(path: Path = CONVERT_RIG) -> Rig:
    """The rig of ``path`` (cached per process). Needs a Mitsuba variant."""
    from forward.render import View

    from ._capture import load_capture
    from ._targets import crop_box, silhouette_weight

    capture = load_capture(Path(path), photos_must_exist=False)
    views, names, weights, environment, gains = [], [], [], [], []
    for photo in capture.photos:
        weight = silhouette_weight(capture.sample, photo.camera)
        crop = crop_box(weight)
        x, y, w, h = crop
        views.append(View(photo.camera, photo.lights, crop))
        names.append(photo.file.stem)
        weights.append(weight[y : y + h, x : x + w])
        environment.append(any(light.type not in ("point", "spot", "directional") for light in photo.lights))
        gains.append(photo.exposure == "fit")
    return Rig(Path(path), capture.sample, tuple(views), tuple(names), tuple(weights), tuple(environment), tuple(gains))


@functools.lru_cache(maxsize=4)
def mirror_images(rig: Rig) -> tuple[np.ndarray, ...]:
    """Per view, what a perfect mirror sphere adds to the image: the
    environment seen in the mirror direction, times each pixel's coverage
    (0 in views without an environment)."""
    from forward.render import ViewRenderer

    out = []
    for view, env in zip(rig.views, rig.environment):
        x, y, w, h = view.crop
        if not env:
            out.append(np.zeros((h, w, 3)))
            continue
        mirror = ViewRenderer(rig.sample, [view], {"type": "conductor", "material": "none"}).render(spp=MIRROR_SPP, seed=11)[0]
        black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
        background = ViewRenderer(rig.sample, [view], black).render(spp=MIRROR_SPP, seed=11)[0]
        out.append(np.maximum(mirror - background, 0.0))
    return tuple(out)


# ---- OMATS1 renders -----------------------------------------------------------


def omats1_values(m: Material, *, opaque: bool = False) -> dict:
    """The ``omats1`` plugin's parameters of ``m`` (spec defaults filled in,
    colours linear); ``opaque``: with ``tra`` 0."""
    return {
        "dif": tuple(srgb_to_linear(np.array(m.value("base_color"))).tolist()),
        "spe": tuple(srgb_to_linear(np.array(m.value("specular_color"))).tolist()),
        "shi": float(m.value("shininess")),
        "reflection": float(m.value("specular_factor")),
        "tra": 0.0 if opaque else float(m.value("transparency")),
    }


# ---- Renders of the rig, anchored -----------------------------------------------


class RigRenderer:
    """A deferred renderer of every view of a rig with one material, with the
    interface of :class:`forward.render.ViewRenderer` (``set``, ``render``,
    ``jacobian``) and one more method, :meth:`anchor`.

    Two deferred renderers: the point-lit views, exact for any values and
    built once, and the environment views, whose quadrature is drawn at the
    values of the last :meth:`anchor` call (see the module docstring) by
    building them anew. A renderer lives for the process
    (:func:`rig_renderer`). Every silhouette pixel is shaded, one ray each.
    """

    def __init__(self, rig: Rig, plugin: str, values: dict, *, n_light_samples: int, subpixels: int = 1):
        self.rig, self.plugin = rig, plugin
        self.n_light_samples, self.subpixels = n_light_samples, subpixels
        self.values = dict(values)
        self.groups = [[i for i, env in enumerate(rig.environment) if not env], [i for i, env in enumerate(rig.environment) if env]]
        self.parts = [self._build(group) for group in self.groups]

    def _build(self, group: list[int]):
        from forward.deferred import DeferredRenderer
        from forward.render import plugin_dict

        if not group:
            return None
        return DeferredRenderer(
            self.rig.sample, [self.rig.views[i] for i in group], plugin_dict(self.plugin, self.values),
            n_light_samples=self.n_light_samples, subpixels=self.subpixels,
            pixel_masks=[self.rig.weights[i] > 0 for i in group],
        )

    def anchor(self, values: dict) -> None:
        """Set ``values`` and draw the environment views' quadrature at them."""
        self.set(values)
        self.parts[1] = self._build(self.groups[1])

    def set(self, values: dict) -> None:
        self.values.update(values)
        for part in self.parts:
            if part is not None:
                part.set(values)

    def _merge(self, per_part: list[list]) -> list:
        out = [None] * len(self.rig.views)
        for group, items in zip(self.groups, per_part):
            for i, item in zip(group, items):
                out[i] = item
        return out

    def render(self, *, spp: int | None = None, seed: int | None = None) -> list[np.ndarray]:
        return self._merge([part.render() if part is not None else [] for part in self.parts])

    def jacobian(self, names: Sequence[str], *, spp: int | None = None, seed: int | None = None, grad_spp=None):
        images, jacobians, columns = [], [], None
        for part in self.parts:
            if part is None:
                images.append([]), jacobians.append([])
                continue
            i, j, columns = part.jacobian(names)
            images.append(i), jacobians.append(j)
        return self._merge(images), self._merge(jacobians), columns


_RENDERERS: dict = {}


def rig_renderer(rig: Rig, plugin: str, values: dict, *, n_light_samples: int, subpixels: int = 1) -> RigRenderer:
    """The process's renderer of ``rig`` for ``plugin`` (``omats1`` or
    ``omats2``) with the parameters of ``values``, anchored at ``values``."""
    key = (id(rig), plugin, frozenset(values), n_light_samples, subpixels)
    renderer = _RENDERERS.get(key)
    if renderer is None:
        renderer = _RENDERERS[key] = RigRenderer(rig, plugin, values, n_light_samples=n_light_samples, subpixels=subpixels)
    else:
        renderer.anchor(values)
    return renderer


def omats1_renders(values: dict, rig: Rig, *, n_light_samples: int = REFERENCE_LIGHT_SAMPLES) -> list[np.ndarray]:
    """Every view of the ``omats1`` plugin with ``values``: its diffuse and
    Phong lobes by deferred shading (quadrature drawn at ``values``), plus its
    mirror lobe (:func:`mirror_images`)."""
    smooth = {**values, "reflection": 0.0}  # the mirror is added below; no quadrature sample is spent on it
    images = rig_renderer(rig, "omats1", smooth, n_light_samples=n_light_samples).render()
    weight = np.asarray(values["spe"], float) * values["reflection"] * (1.0 - values.get("tra", 0.0))
    return [image + mirror * weight for image, mirror in zip(images, mirror_images(rig))]


def targets_of(images: Sequence[np.ndarray], rig: Rig) -> list:
    """The fit's targets: each view's image with its silhouette weight."""
    from ._targets import Target

    gains = rig.fit_gain or (False,) * len(rig.views)
    return [
        Target(name, view, np.asarray(image), weight, fit_gain=gain)
        for name, view, image, weight, gain in zip(rig.names, rig.views, images, rig.weights, gains)
    ]


def reference_targets(m: Material, rig: Path = CONVERT_RIG) -> tuple[object, list]:
    """The rig's sample and, per view, the (opaque) OMATS1 render of ``m`` as a target."""
    r = load_rig(Path(rig))
    return r.sample, targets_of(omats1_renders(omats1_values(m, opaque=True), r), r)


def omats2_values(m: Material, names: Sequence[str] | None = None) -> dict:
    """``m``'s OMATS2 Common values for the renderer (linear colours): the
    core parameters and the lobes it uses."""
    from ._scene_material import LOBES, linear_values, used_lobes

    names = names or [n for lobe in used_lobes(m) for n in LOBES[lobe]]
    return linear_values(m, names)


def _objective(renderer, targets, values: dict, free: Sequence[str] = ()):
    from ._fit import FIT_NAMES
    from ._objective import Objective, Packing

    names = [n for n in FIT_NAMES if n in values]
    packing = Packing(names, any(t.fit_gain for t in targets))
    return Objective(renderer, targets, packing, {k: v for k, v in values.items() if k not in names}, free=list(free) or None)


#: The golden ratio's inverse: a golden section's kept inner point is the
#: next interval's other inner point, so each step evaluates ``f`` once.
_GOLDEN = (5.0**0.5 - 1.0) / 2.0


def _golden(f, lo: float, hi: float, steps: int = GOLDEN_STEPS) -> float:
    """The minimiser of a unimodal ``f`` on ``[lo, hi]`` by ``steps`` golden
    sections (the interval shrinks by 0.618 each), ``steps + 1`` evaluations."""
    m1, m2 = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
    f1, f2 = f(m1), f(m2)
    for _ in range(steps - 1):
        if f1 <= f2:  # the minimum is in [lo, m2]: m1 is its upper inner point
            hi, m2, f2 = m2, m1, f1
            m1 = hi - _GOLDEN * (hi - lo)
            f1 = f(m1)
        else:  # in [m1, hi]: m2 is its lower inner point
            lo, m1, f1 = m1, m2, f2
            m2 = lo + _GOLDEN * (hi - lo)
            f2 = f(m2)
    lo, hi = (lo, m2) if f1 <= f2 else (m1, hi)
    return 0.5 * (lo + hi)


def best_gain(objective, images) -> tuple[float, float]:
    """``(gain, loss)``: the exposure gain of the auto-exposed views that
    minimises the loss of ``images``, and that loss (1 and the plain loss
    when no view is auto-exposed)."""
    from ._objective import loss_of

    def loss(gain: float) -> float:
        return loss_of(np.concatenate(objective.residual_parts(images, gain)))

    if not any(t.fit_gain for t in objective.targets):
        return 1.0, loss(1.0)
    parts = [(p, img) for p, img in zip(objective.terms, images) if p.target.fit_gain]

    def gained(log_gain: float) -> float:
        return sum(0.5 * float(np.sum(p.residual_and_slope(img, np.exp(log_gain))[0] ** 2)) for p, img in parts)

    grid = np.linspace(-GAIN_RANGE, GAIN_RANGE, 17)
    k = int(np.argmin([gained(x) for x in grid]))
    log_gain = _golden(gained, grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)], 2 * GOLDEN_STEPS)
    return float(np.exp(log_gain)), loss(float(np.exp(log_gain)))


def image_error(rig: Rig, targets: Sequence, values: dict) -> float:
    """The image error of OMATS2 ``values``: the fit's loss against
    ``targets``, every view and pixel, the environment views anchored at
    ``values`` with :data:`EVAL_LIGHT_SAMPLES` directions."""
    renderer = rig_renderer(rig, "omats2", values, n_light_samples=EVAL_LIGHT_SAMPLES)
    renderer.set(values)
    return best_gain(_objective(renderer, targets, values), renderer.render())[1]


def omats2_renders(rig: Rig, values: dict, targets: Sequence | None = None) -> list[np.ndarray]:
    """Every view of OMATS2 ``values``, rendered as :func:`image_error` does;
    with ``targets``, the auto-exposed views at their best gain, as compared."""
    renderer = rig_renderer(rig, "omats2", values, n_light_samples=EVAL_LIGHT_SAMPLES)
    renderer.set(values)
    images = renderer.render()
    if targets is None:
        return images
    gain, _ = best_gain(_objective(renderer, targets, values), images)
    return [img * gain if t.fit_gain else img for img, t in zip(images, targets)]


def project_base(objective, values: dict):
    """The base colour minimising the exact loss for the other parameters in
    ``values``, and that loss, as an :class:`omats_fit._search.Candidate`.

    The render is affine in the base colour, channel by channel (``A b + B``;
    two renders give ``A`` and ``B``), so each channel's loss is a function
    of one number, minimised here on a grid of :data:`BASE_LEVELS` levels and
    refined by golden sections. (A least-squares projection linearised at the
    photo, as the fit's search uses, is pulled to black where the model's
    highlight peaks far above the photo's: OMATS1's Phong highlight is dimmer
    at its peak than any GGX lobe of the same width.)
    """
    from ._objective import loss_of
    from ._search import Candidate

    renderer = objective.renderer
    renderer.set({**values, "base_color": (0.0, 0.0, 0.0)})
    offset = renderer.render()
    renderer.set({**values, "base_color": (1.0, 1.0, 1.0)})
    slope = [one - zero for one, zero in zip(renderer.render(), offset)]
    A = [a[p.mask] for p, a in zip(objective.terms, slope)]
    B = [b[p.mask] for p, b in zip(objective.terms, offset)]

    gained = [p.target.fit_gain for p in objective.terms]

    def channel_loss(c: int, levels: np.ndarray, gain: float) -> np.ndarray:
        total = np.zeros(len(levels))
        for p, a, b, g in zip(objective.terms, A, B, gained):
            x = np.maximum(a[:, c, None] * levels[None, :] + b[:, c, None], 0.0) * (gain if g else 1.0)
            d = (np.log1p(x / p.tau[c]) - p.goal[:, c, None]) * p.scale[:, 0, None]
            total += 0.5 * np.sum(d * d, axis=0)
        return total

    # Base colour per channel for the gain, then the gain for the base colour.
    base, gain = np.zeros(3), 1.0
    grid = np.concatenate([[0.0], np.geomspace(1e-3, 1.0, BASE_LEVELS - 1)])
    for _ in range(GAIN_ROUNDS if any(gained) else 1):
        for c in range(3):
            k = int(np.argmin(channel_loss(c, grid, gain)))
            base[c] = _golden(lambda v: float(channel_loss(c, np.array([v]), gain)[0]), grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)])
        if any(gained):
            gain, _ = best_gain(objective, [a * base + b for a, b in zip(slope, offset)])
    images = [a * base + b for a, b in zip(slope, offset)]
    result = {**values, "base_color": tuple(float(v) for v in base)}
    renderer.set(result)
    return Candidate(result, gain, loss_of(np.concatenate(objective.residual_parts(images, gain))))


def search(rig: Rig, targets: Sequence, start: dict, metallic_levels: Sequence[float] = SEARCH_METALLIC) -> list:
    """The global search: every level of :data:`ROUGHNESS_LEVELS` for a
    dielectric (metallic 0) and a metal (metallic 1), the base colour solved
    for (:func:`project_base`), the environment quadrature drawn at each
    roughness. Candidates, best first."""
    found = []
    for roughness in ROUGHNESS_LEVELS:
        values = {**start, "metallic": 1.0, "roughness": roughness}
        renderer = rig_renderer(rig, "omats2", values, n_light_samples=SOLVE_LIGHT_SAMPLES)
        objective = _objective(renderer, targets, values)
        for metallic in metallic_levels:
            found.append(project_base(objective, {**values, "metallic": metallic}))
    return sorted(found, key=lambda c: c.loss)


def refine(rig: Rig, targets: Sequence, values: dict, free: Sequence[str], *, max_steps: int = REFINE_STEPS, time_limit: float | None = None, progress=None) -> tuple[dict, float, int]:
    """A local solve (Levenberg-Marquardt) of ``free`` (and the auto-exposed
    views' gain) on every view from ``values``, the environment quadrature
    drawn at ``values``. Returns ``(values, loss, steps)``."""
    from ._fit import RELATIVE_OFFSET, SOLVER_ATOL, SOLVER_RTOL, STALL
    from ._config import one_blas_thread
    from ._solve import solve

    renderer = rig_renderer(rig, "omats2", values, n_light_samples=SOLVE_LIGHT_SAMPLES)
    objective = _objective(renderer, targets, values, free)
    renderer.set(values)
    gain, _ = best_gain(objective, renderer.render())
    callback = None if progress is None else (lambda step, loss, theta: progress("refine", step, loss))
    with one_blas_thread():
        result = solve(
            objective.jacobian, objective.packing.pack(values, gain), solver="lm", rtol=SOLVER_RTOL,
            atol=SOLVER_ATOL, max_steps=max_steps, time_limit=time_limit, callback=callback, x_scale="jac", stall=STALL,
            reduce=True, offset=RELATIVE_OFFSET,  # reduced: the same steps; one small compiled step serves every rig and material
        )
    fitted, _ = objective.packing.unpack(result.theta)
    fitted = {k: v for k, v in fitted.items() if k in objective.free}  # held ones keep their exact values
    return {**values, **fitted}, result.loss, result.steps


# ---- Import: OMATS1 -> OMATS2 ---------------------------------------------------


@dataclasses.dataclass
class Conversion:
    """A converted material with the evidence for it.

    ``material`` is what is written: ``m`` with the OMATS2 values of the
    ``method`` that won (``"refit"``, ``"analytic"``, or ``"search"`` when the
    time limit left no time for a local solve). ``errors`` holds the
    image error of every candidate measured: ``analytic``, and the local
    solves from the global search's best dielectric and metal and from the
    analytic answer (``refit from search dielectric``, ``refit from search
    metal``, ``refit from analytic``).
    """

    material: Material
    method: str
    refit_error: float
    analytic_error: float
    refit: dict  # the best refit's values, sRGB colours
    analytic: Material
    errors: dict
    notes: list[str]
    time_s: float
    renders: dict = dataclasses.field(default_factory=dict, repr=False)  # name -> images, for the contact sheet
    #: Where metal and dielectric came within KIND_TIE: the best of each,
    #: ``{"metal": {"candidate", "image_error", "material"}, "dielectric": ...}``.
    kinds: dict = dataclasses.field(default_factory=dict)

    @property
    def analytic_loss(self) -> float:  # the earlier name
        return self.analytic_error

    def evidence(self) -> dict:
        """The report's entry: both image errors, which answer was written, and why."""
        fields = ("base_color", "metallic", "roughness")
        analytic = {k: getattr(self.analytic, k) for k in fields}
        refit = self.method in ("refit", "search")
        written_error = self.refit_error if refit else self.analytic_error
        return {
            "method": _METHODS[self.method],
            "written": self.method,
            "image_error": {"refit": self.refit_error, "analytic": self.analytic_error, "written": written_error},
            "material": dict(self.refit) if refit else analytic,
            "refit": dict(self.refit),
            "analytic": analytic,
            "candidates": dict(self.errors),
            "kinds": dict(self.kinds),
            "notes": list(self.notes),
            "loss": written_error,  # the names of the earlier report
            "analytic_loss": self.analytic_error,
            "time_s": self.time_s,
        }


#: The report's words for what was written (``Conversion.method``).
_METHODS = {
    "refit": "rendered as OMATS1 and refitted",
    "search": "rendered as OMATS1 and matched by the grid search only: the time limit ended it before any local solve",
    "analytic": "analytic derivation (the refit's image error is not lower)",
}


def _srgb_values(values: dict) -> dict:
    from ._scene_material import COLOR_NAMES

    return {k: (tuple(float(c) for c in linear_to_srgb(np.clip(np.asarray(v, float), 0.0, 1.0))) if k in COLOR_NAMES else float(v)) for k, v in values.items()}


def _unmatched_notes(m: Material, written: dict) -> list[str]:
    """What OMATS2 could not match: a strong specular colour on a dielectric."""
    spe = srgb_to_linear(np.array(m.value("specular_color")))
    if written.get("metallic", 0.0) >= 0.5 or float(spe.max()) <= DIELECTRIC_SPECULAR_LIMIT:
        return []
    # The shares of the light in OMATS1's Phong highlight and in its mirror:
    # where one exceeds F0, OMATS2's dielectric shows less of it.
    level = float(spe.max())
    shares = {"highlights": level * 2.0 / (m.value("shininess") + 2.0), "reflection": level * m.value("specular_factor")}
    weaker = " and ".join(part for part, share in shares.items() if share > DIELECTRIC_F0)
    consequence = f"its {weaker} are weaker in OMATS2" if weaker else "its highlight's level and colour are not matched"
    return [
        f"OMATS1's specular colour (up to {level:.2f} linear) is stronger than a dielectric reflects "
        f"(F0 = {DIELECTRIC_F0}; OMATS2 has no specular level): {consequence}; the closest dielectric is written"
    ]


def _keep_gloss(rig: Rig, targets: Sequence, candidates: dict, errors: dict, glossy: float, time_limit: float | None,
                progress=None) -> list[str]:
    """Glossy stays glossy. Where OMATS1's exponent gives a highlight
    narrower than roughness :data:`GLOSSY_BELOW` (``glossy``: the analytic
    roughness), the refits whose roughness is more than :data:`GLOSSY_BAND`
    from it leave ``candidates`` (their errors stay in ``errors``), and if
    none is left, the best of them is solved again with its roughness held
    at the band's nearer edge.

    Why: OMATS1's Phong highlight carries ``spe * 2 / (shi + 2)`` of the light
    (under 1 % at ``spe`` 0.5, ``shi`` 128), and an OMATS2 dielectric's always
    about F0 = 0.04, so a glossy OMATS2 twin shines more (spec appendix B:
    converted materials "shine more intensely"). The image error's answer is
    to spread the highlight until it blends into the diffuse (roughness 0.45
    to 0.9 on the corpus): a glossy material made satin, which a planner
    reads as another material. Returns the report's notes."""
    if glossy >= GLOSSY_BELOW:
        return []
    band = (max(glossy - GLOSSY_BAND, 0.0), glossy + GLOSSY_BAND)
    inside = {k: v for k, v in candidates.items() if band[0] - 1e-9 <= v["roughness"] <= band[1] + 1e-9}
    freest = min(candidates, key=lambda k: errors[k])
    if freest in inside:
        return []
    if not inside and time_limit != 0.0:
        held = {**candidates[freest], "roughness": float(np.clip(candidates[freest]["roughness"], *band))}
        values, _, _ = refine(rig, targets, held, ("base_color",), time_limit=time_limit, progress=progress)
        inside["refit, gloss kept"] = values
        errors["refit, gloss kept"] = image_error(rig, targets, values)
    if not inside:
        return []
    kept, spread = min(inside, key=lambda k: errors[k]), candidates[freest]["roughness"]
    for name in [k for k in candidates if k not in inside]:
        del candidates[name]
    candidates.update(inside)
    return [
        f"roughness kept within {GLOSSY_BAND} of OMATS1's highlight width ({glossy:.2f}): {inside[kept]['roughness']:.2f} "
        f"({kept}, image error {errors[kept]:.4g}) rather than {spread:.2f} ({freest}, {errors[freest]:.4g}), which "
        "matches OMATS1's faint highlight by spreading it; an OMATS2 highlight carries at least a dielectric's "
        f"F0 = {DIELECTRIC_F0} of the light, so its glossy twin's highlight is brighter"
    ]


def mirror_term(m: Material) -> float:
    """OMATS1's mirror weight: ``reflection * spe``, largest channel, linear
    (what the ``omats1`` plugin's mirror sample weighs, before ``tra``)."""
    return float(m.value("specular_factor")) * float(srgb_to_linear(np.array(m.value("specular_color"))).max())


def _chromaticity(c: np.ndarray) -> np.ndarray:
    return c / max(float(c.sum()), 1e-12)


def diffuse_rules_out_metal(m: Material) -> bool:
    """Whether OMATS1's diffuse colour is one no metal shows: visible, and
    of another hue than its reflections (a red lacquer under a grey mirror).
    A metal has no diffuse lobe and reflects in its base colour, so such a
    material is a coloured dielectric under a clear reflection, however
    strong the mirror (below :data:`METAL_MIRROR`): in the rig's mirror
    views a red metal would match OMATS1's grey reflection better than any
    dielectric can (F0 4 %), but it is another material."""
    dif = srgb_to_linear(np.array(m.value("base_color")))
    spe = srgb_to_linear(np.array(m.value("specular_color")))
    if float(dif.max()) < LACQUER_DIFFUSE or float(spe.max()) <= 0.0:
        return False
    return float(np.abs(_chromaticity(dif) - _chromaticity(spe)).max()) > LACQUER_HUE


def _base_color_image(m: Material, resolve_image) -> tuple[Material, list[str]]:
    """``m`` with the mean linear colour of its base colour image as ``dif``
    (the renders' diffuse colour), and the report's note; ``m`` unchanged and
    a note when there is no image or it cannot be found."""
    if m.base_color_map is None:
        return m, []
    name = m.base_color_map.file_names[0]
    path = None
    if resolve_image is not None:
        from ._diagnostics import InputError

        try:
            path = resolve_image(name, tuple(m.base_color_map.file_types))
        except InputError:
            path = None
    if path is None:
        dif = ", ".join(f"{v:.3g}" for v in m.value("base_color"))
        return m, [f"base colour image {name} not found: converted from the uniform keys (dif {dif}); the image key is carried over unchanged"]
    from forward.textures import load_image

    mean = np.clip(load_image(path, "color").reshape(-1, 3).mean(axis=0), 0.0, 1.0)
    dif = tuple(float(c) for c in linear_to_srgb(mean))
    shown = ", ".join(f"{v:.3g}" for v in dif)
    return m.replace(base_color=dif), [
        f"base colour image {path.name}: its mean colour (sRGB {shown}) is the diffuse colour of the renders and the fit "
        "(the rig's 48-pixel views do not resolve the texture); the image key is carried over unchanged"
    ]


def _kinds_compared(candidates: dict, errors: dict) -> tuple[dict, list[str]]:
    """The best metal and best dielectric candidate with their errors, and a
    note, where they are within :data:`KIND_TIE` of each other; empty otherwise."""
    best = {}
    for name, values in candidates.items():
        kind = "metal" if values.get("metallic", 0.0) >= 0.5 else "dielectric"
        if kind not in best or errors[name] < errors[best[kind]]:
            best[kind] = name
    if len(best) < 2:
        return {}, []
    metal, dielectric = errors[best["metal"]], errors[best["dielectric"]]
    if abs(metal - dielectric) > KIND_TIE * min(metal, dielectric):
        return {}, []
    kinds = {k: {"candidate": n, "image_error": errors[n], "material": _srgb_values(candidates[n])} for k, n in best.items()}
    won, lost = ("metal", "dielectric") if metal <= dielectric else ("dielectric", "metal")
    return kinds, [
        f"metal (image error {metal:.4g}, {best['metal']}) and dielectric ({dielectric:.4g}, {best['dielectric']}) "
        f"are within {KIND_TIE:.0%} of each other: of the refits the {won} is kept because its image error is "
        f"{abs(metal - dielectric) / max(errors[best[lost]], 1e-300):.1%} lower"
    ]


def convert_material(m: Material, options=None, progress: Callable | None = None, *, rig: Path = CONVERT_RIG,
                     keep_renders: bool = False, resolve_image=None) -> Conversion:
    """Refit ``m``'s OMATS1 look as OMATS2; keep every key it had, add the
    OMATS2 ones of the better of refit and analytic derivation.

    ``options``: a :class:`omats_fit._fit.FitOptions`; only its
    ``time_limit`` (seconds for the local solves) is used.
    ``resolve_image``: ``(name, file_types) -> Path`` (see
    :func:`omats_fit._scene_material.image_resolver`); with it, the base
    colour image's mean colour is the renders' diffuse colour where the image
    is found (:func:`_base_color_image`). A material whose mirror term
    (:func:`mirror_term`) is at least :data:`METAL_MIRROR` converts as a
    metal: only metals are candidates, and the analytic derivation it is
    measured against is the metal one (metallic 1, base colour ``spe``).
    """
    from ._scene_material import LOBES

    t0 = time.perf_counter()
    time_limit = getattr(options, "time_limit", None)

    def remaining() -> float | None:
        """Seconds of the time limit left for the local solves (None: no limit)."""
        return None if time_limit is None else max(time_limit - (time.perf_counter() - t0), 0.0)

    r = load_rig(Path(rig))
    shown, image_notes = _base_color_image(m, resolve_image)  # m as it is rendered
    targets = targets_of(omats1_renders(omats1_values(shown, opaque=True), r), r)

    # 0. Which kinds are candidates: a pure dielectric and, where OMATS1's
    # specular colour is at least a dielectric's F0, a pure metal; only the
    # metal where OMATS1's mirror is stronger than a dielectric's can be, only
    # the dielectric where its diffuse has a colour no metal shows. The
    # analytic answer measured is then the derivation of that kind.
    kinds = {"dielectric": 0.0}
    if float(srgb_to_linear(np.array(m.value("specular_color"))).max()) >= DIELECTRIC_F0:
        kinds["metal"] = 1.0
    mirror = mirror_term(m)
    forced_metal = mirror >= METAL_MIRROR and m.metallic is None
    lacquer = not forced_metal and "metal" in kinds and m.metallic is None and diffuse_rules_out_metal(shown)
    if forced_metal:
        kinds = {"metal": 1.0}
    elif lacquer:
        del kinds["metal"]
    analytic = omats2_from_omats1(shown.replace(metallic=1.0) if forced_metal else shown.replace(metallic=0.0) if lacquer else shown)
    a_values = omats2_values(analytic.replace(clearcoat=None, sheen=None), LOBES["core"])
    errors = {"analytic": image_error(r, targets, a_values)}
    if forced_metal or lacquer:  # the unrestricted formula's error, for the report
        formula = omats2_values(omats2_from_omats1(shown).replace(clearcoat=None, sheen=None), LOBES["core"])
        errors[f"analytic, formula's metallic {formula['metallic']:.2f}"] = image_error(r, targets, formula)

    # 1. The global search over those kinds.
    found = search(r, targets, a_values, tuple(kinds.values()))
    starts = {"analytic": {**a_values, "metallic": float(round(a_values["metallic"])) if "metal" in kinds else 0.0}}
    for kind, metallic in kinds.items():
        starts[f"search {kind}"] = next(c for c in found if c.values["metallic"] == metallic).values

    # 2. Local solves from the search's best dielectric and metal and from the
    # analytic answer, metallic held at 0 or 1: physically plausible materials only.
    candidates = {}
    for name in [k for k in starts if k != "analytic"] + ["analytic"]:
        left = remaining()
        if left == 0.0:
            break
        values, _, _ = refine(r, targets, starts[name], ("base_color", "roughness"), time_limit=left, progress=progress)
        candidates[f"refit from {name}"] = values
        errors[f"refit from {name}"] = image_error(r, targets, values)

    gloss_notes = []
    if not candidates:  # the time limit ended it before any local solve
        candidates["search"] = found[0].values
        errors["search"] = image_error(r, targets, found[0].values)
    else:
        gloss_notes = _keep_gloss(r, targets, candidates, errors, a_values["roughness"], remaining(), progress)

    # 3. Keep the refit only where it beats the analytic derivation.
    best = min(candidates, key=lambda k: errors[k])
    compared, kind_notes = _kinds_compared(candidates, errors)
    refit = _srgb_values(candidates[best])
    refit_error = errors[best]
    if refit_error < errors["analytic"]:
        method, written, chosen = ("search" if best == "search" else "refit"), m.replace(**refit), candidates[best]
        notes = [f"refit ({best}) written: image error {refit_error:.4g} against the analytic derivation's {errors['analytic']:.4g}"]
    else:
        method, written, chosen = "analytic", analytic, a_values
        notes = [f"analytic derivation written: its image error {errors['analytic']:.4g} is not beaten by the refit's {refit_error:.4g}"]
    if forced_metal:
        notes.append(
            f"OMATS1's mirror term (reflection x spe, {mirror:.2f} linear) is at least {METAL_MIRROR}: more mirror than "
            "any OMATS2 dielectric shows, so it converts as a metal (spec appendix B: chrome needs metallic 1.0); "
            "the analytic answer compared is the metal derivation (base colour spe)"
        )
    if lacquer:
        notes.append(
            "a dielectric: OMATS1's diffuse colour has another hue than its reflections (spe), which no metal shows "
            "(a metal reflects in its base colour and has no diffuse), so only dielectrics were refitted, and the "
            "analytic answer compared is the dielectric derivation (metallic 0)"
        )
    notes += kind_notes + gloss_notes + _unmatched_notes(m, chosen) + image_notes
    if m.maps():
        notes.append("texture maps and their mapping keys are carried over unchanged")
    if (m.transparency or 0.0) > 0.0:
        notes.append("transparency is carried over unchanged (alpha blending in both models); the opaque look was fitted")
    renders = {}
    if keep_renders:
        renders = {"omats1": [t.image for t in targets], "analytic": omats2_renders(r, a_values, targets), "refit": omats2_renders(r, candidates[best], targets)}
    return Conversion(
        material=written, method=method, refit_error=refit_error, analytic_error=errors["analytic"], refit=refit,
        analytic=analytic, errors=errors, notes=notes, time_s=time.perf_counter() - t0, renders=renders,
        kinds=compared,
    )


# ---- Export: OMATS2 -> OMATS1 keys -------------------------------------------------


@dataclasses.dataclass
class Export:
    """OMATS1 keys for an OMATS2 material, with their evidence."""

    material: Material  # the OMATS2 material with spe, shi, reflection filled in
    method: str  # "fitted" or "analytic"
    fitted_error: float
    analytic_error: float
    fitted: dict  # spe (sRGB), shi, reflection
    analytic: dict


def _phong_unit(rig: Rig, shininess: float) -> list:
    """The omats1 render per unit of ``spe`` at ``shininess``, reflection 0
    and ``dif`` 0: the Phong highlight under every light."""
    values = {"dif": (0.0, 0.0, 0.0), "spe": (1.0, 1.0, 1.0), "shi": shininess, "reflection": 0.0, "tra": 0.0}
    return omats1_renders(values, rig, n_light_samples=EVAL_LIGHT_SAMPLES)


def _spe_level(terms, base, slope, tint: np.ndarray) -> float:
    """The level ``k`` of ``spe = k * tint`` minimising the (linearised)
    loss of the render ``base + spe * slope``, clipped so that ``spe`` stays
    within [0, 1]."""
    num = den = 0.0
    for p, b, s in zip(terms, base, slope):
        y = p.target.image[p.mask]
        w = (p.scale / (p.tau + y)) ** 2
        a = s[p.mask] * tint
        num += float(np.sum(w * a * (y - b[p.mask])))
        den += float(np.sum(w * a * a))
    return float(np.clip(num / max(den, 1e-300), 0.0, 1.0 / max(float(tint.max()), 1e-12)))


def omats1_from_omats2_fitted(m: Material, *, rig: Path = CONVERT_RIG) -> Export:
    """The OMATS1 keys (``spe``, ``shi``, ``reflection``) that make the
    ``omats1`` plugin look most like ``m`` in the rig, or the analytic ones
    (:func:`omats1_from_omats2`) where their image error is as low (within
    :data:`EXPORT_TIE`). Keys ``m`` already has are kept."""
    from ._objective import PhotoTerms, loss_of

    r = load_rig(Path(rig))
    values = omats2_values(m)
    targets = targets_of(omats2_renders(r, values), r)
    terms = [PhotoTerms(t) for t in targets]
    dif = tuple(srgb_to_linear(np.array(m.value("base_color"))).tolist())
    mirror = mirror_images(r)

    scorer = _objective(None, targets, values)  # the residuals only, no renderer

    def loss(images) -> float:  # with the auto-exposed views' best gain, as image_error
        return best_gain(scorer, images)[1]

    analytic = omats1_from_omats2(m.replace(specular_color=None, shininess=None, specular_factor=None))
    a = omats1_values(analytic, opaque=True)
    analytic_error = loss(omats1_renders({**a, "dif": dif}, r, n_light_samples=EVAL_LIGHT_SAMPLES))

    # A dielectric's specular colour is grey (F0 is achromatic); a metal's is
    # its base colour: one level to fit, in closed form.
    metallic = float(values.get("metallic", 0.0))
    tint = np.asarray(values["base_color"], float) if metallic >= 0.5 else np.ones(3)
    tint = tint / max(float(tint.max()), 1e-6) if tint.max() > 0 else np.ones(3)
    base = omats1_renders({"dif": dif, "spe": (0.0, 0.0, 0.0), "shi": 1.0, "reflection": 0.0, "tra": 0.0}, r, n_light_samples=EVAL_LIGHT_SAMPLES)
    best = (np.inf, None)
    for shi in SHININESS_LEVELS:
        unit = _phong_unit(r, shi)
        for refl in REFLECTION_LEVELS:
            slope = [u + refl * mi for u, mi in zip(unit, mirror)]
            spe = _spe_level(terms, base, slope, tint) * tint
            err = loss([b + spe * s for b, s in zip(base, slope)])
            if err < best[0]:
                best = (err, {"spe": spe, "shi": shi, "reflection": refl})
    fitted_error, f = best
    fitted = {
        "specular_color": tuple(float(c) for c in linear_to_srgb(f["spe"])),
        "shininess": float(f["shi"]),
        "specular_factor": float(f["reflection"]),
    }
    analytic_keys = {k: getattr(analytic, k) for k in ("specular_color", "shininess", "specular_factor")}
    use_analytic = analytic_error <= fitted_error * (1.0 + EXPORT_TIE)
    keys = analytic_keys if use_analytic else fitted
    keys = {k: v for k, v in keys.items() if getattr(m, k) is None}
    return Export(
        material=m.replace(**keys), method="analytic" if use_analytic else "fitted",
        fitted_error=float(fitted_error), analytic_error=float(analytic_error), fitted=fitted, analytic=analytic_keys,
    )


__all__ = [
    "Conversion", "Export", "Rig", "RigRenderer", "convert_material", "diffuse_rules_out_metal", "image_error", "load_rig",
    "mirror_images", "mirror_term",
    "omats1_from_omats2_fitted", "omats1_renders", "omats1_values", "omats2_renders", "reference_targets", "refine",
    "rig_renderer", "search",
]
