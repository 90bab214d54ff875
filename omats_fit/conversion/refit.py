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
       (:func:`omats_fit.mat.omats1.omats2_from_omats1`). Metallic stays 0 or
       1: an intermediate value fits OMATS1's dark channels a little better
       (OMATS2 has no specular level) but describes no real material.
    3. The *image error* (:func:`image_error`) of each candidate and of the
       analytic derivation: the fit's loss (``0.5 * sum(r**2)``,
       :mod:`._objective`) against the OMATS1 renders, every view and pixel.
       The refit is written only if its image error is lower than the
       analytic one's; otherwise the analytic answer is, and the report says so.
       Where the best metal and dielectric are within :data:`KIND_TIE`, the
       report lists both (:func:`_kinds_compared`).

    The fit's own pipeline (:func:`omats_fit.fitting.common_fit.fit_targets`) is not used:
    it draws an environment's quadrature once, at roughness 0.5, and a
    mirror-like metal's environment view is then wrong by far more than the
    differences between candidates (tests/test_convert.py measures it).

Export (:func:`omats1_from_omats2_fitted`)
    The OMATS1 keys written beside an OMATS2 material (``spe``, ``shi``,
    ``reflection``; ``dif`` is the shared key) are fitted to the OMATS2 renders
    in the same rig: a grid over ``shi`` and ``reflection``, with the level of
    ``spe`` in closed form (the Phong render is linear in it; its colour is
    grey for a dielectric, the base colour for a metal), against the analytic keys
    of :func:`omats_fit.mat.omats1.omats1_from_omats2`; the analytic keys are
    kept where their image error is as low.

The environment and deferred shading
    Deferred shading integrates an environment with a fixed quadrature whose
    BSDF half is drawn at the values the renderer was built with. Far from
    them (a mirror-like metal, when drawn at roughness 0.5) the quadrature
    misses the narrow lobe: the image is wrong by far more than the
    differences the fit must see. So the environment views are rendered by a
    renderer *anchored* at the candidate (:class:`RigRenderer`): drawn near
    its lobe width (:func:`.rig.sampling_values`, a coarse grid of roughness
    or shininess, all else fixed) at every roughness level of the search and
    at the start of each local solve, and the image error of every candidate
    is measured by one anchored at that candidate with more samples. Each
    drawn quadrature is kept for the process, so later candidates and
    materials of about that lobe width reuse it. The point-lit views are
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
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..common.color import linear_to_srgb, srgb_to_linear
from ..common.constants import CONVERT_RIG  # omats_fit/data/convert_rig.toml, package data
from ..forward.constants import F0_DIELECTRIC
from ..mat.omats1 import omats2_from_omats1
from ..mat.material import Material
from .rig import Rig, load_rig, omats1_renders, omats1_values, omats2_values, targets_of
from .search import image_error, omats2_renders, refine, search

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
    from ..render.scene_material import COLOR_NAMES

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
    weaker = " and ".join(part for part, share in shares.items() if share > F0_DIELECTRIC)
    consequence = f"its {weaker} are weaker in OMATS2" if weaker else "its highlight's level and colour are not matched"
    return [
        f"OMATS1's specular colour (up to {level:.2f} linear) is stronger than a dielectric reflects "
        f"(F0 = {F0_DIELECTRIC}; OMATS2 has no specular level): {consequence}; the closest dielectric is written"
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
        f"F0 = {F0_DIELECTRIC} of the light, so its glossy twin's highlight is brighter"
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
        from ..common.diagnostics import InputError

        try:
            path = resolve_image(name, tuple(m.base_color_map.file_types))
        except InputError:
            path = None
    if path is None:
        dif = ", ".join(f"{v:.3g}" for v in m.value("base_color"))
        return m, [f"base colour image {name} not found: converted from the uniform keys (dif {dif}); the image key is carried over unchanged"]
    from ..forward.textures import load_image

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

    ``options``: a :class:`omats_fit.fitting.common_fit.FitOptions`; only its
    ``time_limit`` (seconds for the local solves) is used.
    ``resolve_image``: ``(name, file_types) -> Path`` (see
    :func:`omats_fit.render.scene_material.image_resolver`); with it, the base
    colour image's mean colour is the renders' diffuse colour where the image
    is found (:func:`_base_color_image`). A material whose mirror term
    (:func:`mirror_term`) is at least :data:`METAL_MIRROR` converts as a
    metal: only metals are candidates, and the analytic derivation it is
    measured against is the metal one (metallic 1, base colour ``spe``).
    """
    from ..render.scene_material import LOBES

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
    if float(srgb_to_linear(np.array(m.value("specular_color"))).max()) >= F0_DIELECTRIC:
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




