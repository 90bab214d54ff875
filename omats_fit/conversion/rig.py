"""The conversion rig (``data/convert_rig.toml``) and its renderers: OMATS1 renders as the
reference, OMATS2 renders anchored at a candidate (see :mod:`.refit`, "The environment and
deferred shading"), and the targets made of them."""

from __future__ import annotations

import dataclasses
import functools
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..common.color import srgb_to_linear
from ..common.constants import CONVERT_RIG
from ..mat.material import Material
from . import quadrature_cache

#: Directions per hit in environment views: the OMATS1 reference, the image
#: error's evaluation, and the local solve.
REFERENCE_LIGHT_SAMPLES = 128

EVAL_LIGHT_SAMPLES = 64

SOLVE_LIGHT_SAMPLES = 24

#: Samples per pixel of the (material-independent) mirror image.
MIRROR_SPP = 256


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
    from ..capture.capture_file import load_capture
    from ..capture.targets import crop_box, silhouette_weight
    from ..forward.render import View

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
    from ..forward.render import ViewRenderer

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


class RigRenderer:
    """A deferred renderer of every view of a rig with one material, with the
    interface of :class:`forward.render.ViewRenderer` (``set``, ``render``,
    ``jacobian``) and one more method, :meth:`anchor`.

    Two deferred renderers, both built once: the point-lit views, exact for
    any values, and the environment views, whose quadrature is drawn near the
    values of the last :meth:`anchor` call (see the module docstring) on the
    same scenes (:meth:`forward.deferred.DeferredRenderer.redraw`: a new
    renderer compiled its kernels anew, most of a conversion's time). A
    renderer lives for the process (:func:`rig_renderer`). Every silhouette
    pixel is shaded, one ray each.
    """

    def __init__(self, rig: Rig, plugin: str, values: dict, *, n_light_samples: int, subpixels: int = 1):
        self.rig, self.plugin = rig, plugin
        self.n_light_samples, self.subpixels = n_light_samples, subpixels
        self.values = dict(values)
        self.groups = [[i for i, env in enumerate(rig.environment) if not env], [i for i, env in enumerate(rig.environment) if env]]
        at = sampling_values(plugin, self.values)
        self.parts = [self._build(self.groups[0], self.values), self._build(self.groups[1], at)]
        if self.parts[1] is not None:
            path = quadrature_cache.cache_file(rig, plugin, _key(at), n_light_samples, subpixels, self.groups[1])
            if path is not None and not quadrature_cache.load(self.parts[1], path):  # drawn by the constructor: keep it
                quadrature_cache.save(self.parts[1], path)
        #: The environment views' quadratures drawn so far, by the
        #: sampling_values() they were drawn at, least recently used first.
        self._drawn = OrderedDict()
        if self.parts[1] is not None:
            self._drawn[_key(at)] = self.parts[1].quadrature
        self.set(self.values)

    def _build(self, group: list[int], values: dict):
        from ..forward.deferred import DeferredRenderer
        from ..forward.render import plugin_dict

        if not group:
            return None
        return DeferredRenderer(
            self.rig.sample, [self.rig.views[i] for i in group], plugin_dict(self.plugin, values),
            n_light_samples=self.n_light_samples, subpixels=self.subpixels,
            pixel_masks=[self.rig.weights[i] > 0 for i in group],
        )

    def anchor(self, values: dict) -> None:
        """Set ``values`` and shade the environment views with a quadrature
        drawn near them: at :func:`sampling_values` of them, drawn once per
        renderer for each such point and kept (the last
        :data:`ENVIRONMENT_QUADRATURES`), so that nearby candidates and
        materials share one."""
        self.values.update(values)
        part = self.parts[1]
        if part is not None:
            at = sampling_values(self.plugin, self.values)
            key = _key(at)
            if key in self._drawn:
                part.use_quadrature(self._drawn[key])
                self._drawn.move_to_end(key)
            else:
                self._draw_or_load(part, at)
                self._drawn[key] = part.quadrature
                while len(self._drawn) > ENVIRONMENT_QUADRATURES:
                    self._drawn.popitem(last=False)
        self.set(self.values)

    def _draw_or_load(self, part, at: dict) -> None:
        """Shade the environment views with the quadrature drawn at ``at``:
        from the disk cache (:func:`.quadrature_cache.cache_folder`) where an earlier
        process drew it, else drawn (and kept there for later processes)."""
        path = quadrature_cache.cache_file(self.rig, self.plugin, _key(at), self.n_light_samples, self.subpixels,
                                           self.groups[1])
        if path is not None and quadrature_cache.load(part, path):
            return
        part.redraw(at)
        if path is not None:
            quadrature_cache.save(part, path)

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

    # The silhouette's pixels alone (the fit's Objective asks for them where
    # the masks are its targets'): the Jacobian then replays the deferred
    # renderers' frozen shading kernel and sums the lanes in Dr.Jit, instead
    # of tracing the BSDF once per tangent and summing the lanes in NumPy.

    @property
    def pixel_masks(self) -> list[np.ndarray]:
        return [weight > 0 for weight in self.rig.weights]

    def render_pixels(self) -> list[np.ndarray]:
        return self._merge([part.render_pixels() if part is not None else [] for part in self.parts])

    def render_pixels_affine_at(self, points: Sequence[dict], name: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Per view, (points, pixels, 3): the masked pixels at each of
        ``points`` with the colour ``name`` at 0, and their slope in it
        (:meth:`forward.deferred.DeferredRenderer.render_pixels_affine_at`,
        one forward-mode pass per part for all the points)."""
        zero, slope = [], []
        for part in self.parts:
            z, s = part.render_pixels_affine_at(points, name) if part is not None else ([], [])
            zero.append(z), slope.append(s)
        return self._merge(zero), self._merge(slope)

    def jacobian_pixels(self, names: Sequence[str]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        values, jacobians = [], []
        for part in self.parts:
            v, j = part.jacobian_pixels(names) if part is not None else ([], [])
            values.append(v), jacobians.append(j)
        return self._merge(values), self._merge(jacobians)

    def jacobian(self, names: Sequence[str], *, spp: int | None = None, seed: int | None = None, grad_spp=None):
        images, jacobians, columns = [], [], None
        for part in self.parts:
            if part is None:
                images.append([]), jacobians.append([])
                continue
            i, j, columns = part.jacobian(names)
            images.append(i), jacobians.append(j)
        return self._merge(images), self._merge(jacobians), columns


#: Where the environment views' quadrature is drawn (:func:`sampling_values`):
#: OMATS2 roughness on a grid ROUGHNESS_RATIO apart (GGX alpha 1.44x), from
#: MIN_ROUGHNESS; OMATS1's shininess SHININESS_RATIO apart (its lobe's width
#: 1.41x, as the roughness grid's). What else the
#: plugins' sampling reads is fixed: OMATS2's BSDF directions are a metal's
#: (its GGX lobe alone), OMATS1's diffuse share of its sampled lobes is
#: SAMPLED_DIFFUSE_SHARE.
ROUGHNESS_RATIO, MIN_ROUGHNESS = 1.2, 0.02
SHININESS_RATIO = 2.0
SAMPLED_DIFFUSE_SHARE = 0.2
#: Environment quadratures kept per renderer (each a few MB of lanes).
ENVIRONMENT_QUADRATURES = 96


def _on_ratio_grid(value: float, ratio: float, lowest: float) -> float:
    """``value`` rounded to the nearest of ``lowest * ratio**k`` (in log)."""
    k = round(np.log(max(value, lowest) / lowest) / np.log(ratio))
    return float(lowest * ratio**k)


def sampling_values(plugin: str, values: dict) -> dict:
    """The values an environment view's quadrature is drawn at for a
    material of ``values``: near its lobe width (OMATS2's roughness,
    OMATS1's shininess) on a coarse grid, and fixed in all else, so that
    every material of about that lobe width shares one quadrature, drawn
    once per process (a few dozen in all, not one per material).

    Any such point gives an unbiased quadrature (the balance heuristic weighs
    the directions by the densities they were drawn from), and the lobes'
    shares hardly matter: half the directions are the light's own, and the
    BSDF's half a GGX mixture (:data:`forward.deferred.MIXTURE_ROUGHNESS`)
    besides. Against a 256-spp path trace in the rig's four environment
    views (``python -m benchmarks.convert_sampling``), dielectrics drawn as a
    metal came 0.0087-0.030 RMS (log) off, drawn at their own values
    0.0087-0.034 (better in the mirror room, up to 9 % worse in the side
    view); a metal drawn 1.1x off its roughness up to 7 % worse; OMATS1
    materials drawn at diffuse share 0.2 0.0023-0.015, and also at 1.41x or
    0.71x their shininess 0.0023-0.016, at their own values 0.0024-0.0165."""
    out = dict(values)
    if plugin == "omats2":
        out["metallic"] = 1.0  # the BSDF's directions: its GGX lobe alone (a dielectric's diffuse is the light's to sample)
        if "roughness" in values:
            out["roughness"] = min(_on_ratio_grid(float(values["roughness"]), ROUGHNESS_RATIO, MIN_ROUGHNESS), 1.0)
        if "base_color" in values:
            out["base_color"] = (0.5,) * 3  # a metal's base colour is not read by its sampling
    elif plugin == "omats1":
        # Its smooth lobes are sampled by shininess and by their shares,
        # mean(dif) : mean(spe) * 2 / (shi + 2) (the mirror is added apart).
        shi = _on_ratio_grid(float(values["shi"]), SHININESS_RATIO, 1.0)
        level = 2.0 / (shi + 2.0)
        out.update(shi=shi, dif=(SAMPLED_DIFFUSE_SHARE * level,) * 3, spe=(1.0 - SAMPLED_DIFFUSE_SHARE,) * 3)
    return {k: (tuple(round(float(c), 6) for c in v) if isinstance(v, (tuple, list)) else round(float(v), 6)) for k, v in out.items()}


def _key(values: dict) -> tuple:
    return tuple(sorted(values.items()))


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
    from ..capture.targets import Target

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
    from ..render.scene_material import LOBES, linear_values, used_lobes

    names = names or [n for lobe in used_lobes(m) for n in LOBES[lobe]]
    return linear_values(m, names)


