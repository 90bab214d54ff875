"""Illuminant materials: fitted in closed form, and told apart from Common ones.

An Illuminant surface emits a uniform radiance and reflects nothing, so the
camera sees that radiance directly: its least-squares estimate is the mean of
the photos' pixels, per channel. ``forward.materials.illuminant_emitter``
maps ``(Emissive_Color, Luminance)`` to radiance as
``color * luminance / (683 Y(color))``; we invert it with the colour scaled to a
maximum channel of 1 and ``luminance = 683 Y(radiance)`` (cd/m^2).

Spec 2.3 leaves the type to heuristics when unset. Ours is physical: a surface
that sends the camera more light than a white Lambertian would under the rig's
lights (an albedo above 1) must be emitting. Or the capture is wrong: its
lights too weak, or the photos' exposure too high. Photos cannot tell the two
apart, so where the capture has lights and the type was not asked for, the
Illuminant is fitted and written but its verdict is ``poor_fit``, saying so
(:func:`fit_illuminant`'s ``unasked``).
"""

from __future__ import annotations

import time

import mitsuba as mi
import numpy as np

from forward.materials import LUMINOUS_EFFICACY, RGB_TO_Y
from forward.scene import scene_dict

from ._budget import search_pixels, subsample
from ._color import linear_to_srgb
from ._fit import FIT_NAMES, FitOptions, FitResult, choose_renderer, make_renderer
from ._objective import Objective, Packing, loss_of
from ._material import Material
from ._scene_material import scene_material
from ._targets import Target
from ._verdict import verdict

#: A white, rough, uncoated dielectric: its render is about the irradiance / pi.
WHITE = {"base_color": (1.0, 1.0, 1.0), "metallic": 0.0, "roughness": 1.0}
#: The albedo a reflecting sample would need, above which it is taken to emit.
EMITTING_ALBEDO = 1.05


def looks_emissive(sample, targets: list[Target], spp: int = 16) -> bool:
    """Whether the photos need an albedo above :data:`EMITTING_ALBEDO`."""
    return apparent_albedo(sample, targets, spp) > EMITTING_ALBEDO


def apparent_albedo(sample, targets: list[Target], spp: int = 16) -> float:
    """The albedo a white Lambertian would need to send the camera what the
    photos show (the median over pixels of photo / render): infinite where no
    light reaches the sample, 0 where an unknown exposure hides it."""
    if not any(t.view.lights for t in targets):
        return float("inf")  # lit by nothing, yet seen
    if all(t.fit_gain for t in targets):
        return 0.0  # an unknown exposure hides the absolute albedo: say --type illuminant
    # Shaded as the fit's search shades (deferred, one ray per pixel, a
    # coarse quadrature, its stratified subset of the pixels: a median with a
    # 5 % margin needs no more; every pixel of 48 photos of 176 px took 0.4 s,
    # and the path tracer 5.8 s). A sample that reflects light onto itself
    # keeps the path tracer, as the fit does.
    targets = subsample(targets, search_pixels(targets))
    kind, _ = choose_renderer(sample, FitOptions())
    renderer = make_renderer(kind, sample, targets, WHITE, subpixels=1, light_samples=32)
    if kind == "deferred":
        shading = renderer.render_pixels()
    else:
        shading = [image[t.weight > 0] for image, t in zip(renderer.render(spp=spp, seed=0), targets)]
    ratios = [t.image[t.weight > 0].mean(axis=1) / np.maximum(s.mean(axis=1), 1e-30) for t, s in zip(targets, shading)]
    return float(np.median(np.concatenate(ratios)))


def fit_illuminant(sample, targets: list[Target], options: FitOptions = FitOptions(), unasked: float | None = None) -> FitResult:
    """The Illuminant whose radiance best matches the photos (closed form),
    with its verdict. ``unasked``: the type was inferred from the photos'
    apparent albedo, this one, though the capture has lights; the verdict is
    then ``poor_fit`` (see the module docstring)."""
    t0 = time.perf_counter()
    pixels = np.concatenate([t.image[t.weight > 0] for t in targets]).astype(np.float64)
    radiance = pixels.mean(axis=0)
    sem = pixels.std(axis=0) / np.sqrt(len(pixels))
    y = float(np.dot(RGB_TO_Y, radiance))
    luminance = LUMINOUS_EFFICACY * y
    peak = max(float(radiance.max()), 1e-30)
    color_linear = radiance / peak
    values = {"emissive_color": [float(c) for c in linear_to_srgb(color_linear)], "luminance": luminance}
    # Standard errors as written: the colour's in sRGB (its slope there), the luminance's in cd/m^2.
    h = 1e-6
    slope = (linear_to_srgb(np.clip(color_linear + h, 0, 1)) - linear_to_srgb(np.clip(color_linear - h, 0, 1))) / (2 * h)
    uncertainty = {
        "emissive_color": [float(v) for v in slope * sem / peak],
        "luminance": float(LUMINOUS_EFFICACY * np.dot(RGB_TO_Y, sem)),
    }
    material = Material(material_type="illuminant", emissive_color=tuple(values["emissive_color"]), luminance=luminance)

    # The check: render the fitted emitter in every view, compare as the Common fit does.
    renders = []
    for t in targets:
        scene = scene_dict(sample, t.view.camera, t.view.lights, scene_material(material), spp=options.check_spp, crop=t.view.crop)
        renders.append(np.array(mi.render(mi.load_dict(scene), spp=options.check_spp, seed=options.seed + 2), dtype=np.float64))
    objective = Objective(None, targets, Packing([], False), {}, options.check_spp, options.seed)
    r = np.concatenate(objective.residual_parts(renders, 1.0))
    loss = loss_of(r)
    notes = []
    if unasked is not None:
        notes.append(
            f"the sample sends the camera {unasked:.3g} times the light a white diffuse surface would under the "
            "capture's lights: either it emits light (then say --type illuminant), or the capture's lights or "
            "exposure are wrong"
        )
    result_verdict = verdict(objective.terms, renders, values, uncertainty, ["emissive_color", "luminance"], [], notes)
    if unasked is not None:
        result_verdict["status"] = "poor_fit"
    elapsed = time.perf_counter() - t0
    return FitResult(
        material=material,
        fitted=["emissive_color", "luminance"],
        left_out={n: "an Illuminant does not use it" for n in FIT_NAMES},
        values=values,
        uncertainty=uncertainty,
        trace=[{"time_s": elapsed, "step": 1, "loss": loss, "phase": "closed form"}],
        fit_loss=loss,
        final_loss=loss,
        time_s=elapsed,
        gain=None,
        solver="closed form",
        steps=1,
        reason="converged",
        renders=renders,
        verdict=result_verdict,
        checked=list(targets),
    )
