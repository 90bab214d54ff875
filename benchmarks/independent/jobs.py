"""Rigs, parameter mappings and capture folders shared by both independent renderers.

A job is plain JSON (``cycles_render.py`` runs under another Python): the rig's
camera, lights and sphere from ``configs/rigs/RIG.toml``, the material mapped
to the renderer's own parameters, samples, seed and the output EXR.
"""

from __future__ import annotations

import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np

from .materials import Truth

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
RIGS_DIR = ROOT / "configs" / "rigs"
OUT = HERE / "out"
RIGS = ("three_points", "envmap", "sky_sun")
RENDERERS = ("cycles", "mitsuba")
FORMATS = ("exr", "png")

#: Mitsuba's principled clearcoat is Disney's: 0.25 x clearcoat x F D_GTR1 G,
#: a quarter of a full F0 = 0.04 coat at clearcoat 1, and GTR1 alpha from
#: lerp(0.1, 0.001, clearcoat_gloss). OMATS2's coat c is matched by 4c (at
#: most 1, so at most an OMATS2 coat of 0.25), its alpha = roughness^2 by the
#: gloss, within GTR1's alpha range [0.001, 0.1] (roughness 0.032 to 0.32).
DISNEY_COAT_SCALE = 0.25
GTR1_ALPHA_RANGE = (0.001, 0.1)


def rig(name: str) -> dict:
    """The rig's camera, sphere and lights, as a job gives them."""
    data = tomllib.loads((RIGS_DIR / f"{name}.toml").read_text())
    lights = []
    for light in data.get("light", []):
        if light["type"] == "point":
            lights.append({"type": "point", "position": light["position"], "intensity": light["intensity"]})
        elif light["type"] == "envmap":
            lights.append({"type": "envmap", "file": str(RIGS_DIR / light["file"]), "scale": light.get("scale", 1.0),
                           "to_world": light.get("to_world")})
        else:
            raise ValueError(f"{name}.toml: light type {light['type']!r} is not mapped to the independent renderers")
    s = data["sample"]
    assert s["shape"] == "sphere", "the independent renderers draw spheres only"
    return {"camera": data["camera"], "sample": {"radius": s["radius"], "center": s["center"]}, "lights": lights}


def effective_truth(t: Truth, renderer: str) -> Truth:
    """What the renderer was actually asked to draw, in OMATS2 terms: Mitsuba's
    Disney coat caps the coat weight and its roughness range."""
    if renderer != "mitsuba" or not t.clearcoat:
        return t
    lo, hi = (np.sqrt(a) for a in GTR1_ALPHA_RANGE)
    return replace(t, clearcoat=min(t.clearcoat, DISNEY_COAT_SCALE),
                   clearcoat_roughness=float(np.clip(t.clearcoat_roughness or 0.0, lo, hi)))


def _linear(c) -> list[float]:
    from omats_fit.common.color import srgb_to_linear

    return [float(v) for v in srgb_to_linear(np.asarray(c, float))]


def cycles_material(t: Truth) -> dict:
    """Principled BSDF inputs (Cycles): linear colours, perceptual roughnesses."""
    return {
        "base_color": _linear(t.base_color),
        "metallic": t.metallic,
        "roughness": t.roughness,
        "clearcoat": t.clearcoat or 0.0,
        "clearcoat_roughness": t.clearcoat_roughness or 0.0,
        "sheen": t.sheen or 0.0,
        "sheen_color": _linear(t.sheen_color or (1.0, 1.0, 1.0)),
        "sheen_roughness": 0.5 if t.sheen_roughness is None else t.sheen_roughness,
    }


def principled_material(t: Truth) -> dict:
    """Mitsuba ``principled`` parameters. ``specular`` 0.5 is IOR 1.5 (F0 0.04);
    the coat as :data:`DISNEY_COAT_SCALE` says; sheen is Disney's (sheen x
    (1 - cos_d)^5, tinted towards the base colour's hue by ``sheen_tint``): a
    white OMATS sheen colour gets no tint, a coloured one full tint."""
    p = {"base_color": {"type": "rgb", "value": _linear(t.base_color)}, "roughness": t.roughness,
         "metallic": t.metallic, "specular": 0.5}
    if t.clearcoat:
        p["clearcoat"] = min(1.0, t.clearcoat / DISNEY_COAT_SCALE)
        alpha = float(np.clip((t.clearcoat_roughness or 0.0) ** 2, *GTR1_ALPHA_RANGE))
        p["clearcoat_gloss"] = (GTR1_ALPHA_RANGE[1] - alpha) / (GTR1_ALPHA_RANGE[1] - GTR1_ALPHA_RANGE[0])
    if t.sheen:
        p["sheen"] = t.sheen
        grey = t.sheen_color is None or np.ptp(t.sheen_color) < 0.05
        p["sheen_tint"] = 0.0 if grey else 1.0
    return p


def cycles_light(light: dict) -> dict:
    """An envmap light with the map Cycles must read to see what Mitsuba sees
    (``envmaps.for_cycles``); other lights as they are."""
    if light["type"] != "envmap":
        return light
    from .envmaps import for_cycles

    return {**light, "file": str(for_cycles(Path(light["file"]), OUT / "maps"))}


def case_dir(renderer: str, rig_name: str, material: str) -> Path:
    return OUT / renderer / rig_name / material


def job(renderer: str, rig_name: str, t: Truth, spp: int, seed: int) -> dict:
    j = {**rig(rig_name), "spp": spp, "seed": seed, "out": str(case_dir(renderer, rig_name, t.name) / "render.exr")}
    if renderer == "cycles":
        j["material"] = cycles_material(t)
        j["lights"] = [cycles_light(light) for light in j["lights"]]
    else:
        j["principled"] = principled_material(t)
    return j


def capture_toml(rig_name: str, photo: str) -> str:
    """The rig's capture.toml with the photo's file name and the environment
    map's path made absolute (the capture folder lives under out/)."""
    text = (RIGS_DIR / f"{rig_name}.toml").read_text()
    data = tomllib.loads(text)
    for light in data.get("light", []):
        if "file" in light:
            text = text.replace(f'file = "{light["file"]}"', f'file = "{RIGS_DIR / light["file"]}"')
    return text.replace('file = "front.exr"', f'file = "{photo}"')
