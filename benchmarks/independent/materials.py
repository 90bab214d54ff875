"""The corpus: truths in OMATS2 terms, as a .mat file writes them.

Colours are sRGB-encoded (spec 2.2); roughnesses are perceptual (GGX alpha =
roughness^2). ``None`` means the lobe is absent (not written). The set spans
the OMATS2 box: mirror to rough metals, black to white dielectrics, glossy and
rough, sharp and soft coats, sheen fabrics, and the hard combinations (a coat
over a metal, sheen under a coat, dark metals that look like dielectrics).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Truth:
    name: str
    base_color: tuple[float, float, float]
    roughness: float
    metallic: float = 0.0
    clearcoat: float | None = None
    clearcoat_roughness: float | None = None
    sheen: float | None = None
    sheen_color: tuple[float, float, float] | None = None
    sheen_roughness: float | None = None
    group: str = ""

    def linear_base_color(self) -> np.ndarray:
        from omats_fit._color import srgb_to_linear

        return np.asarray(srgb_to_linear(np.asarray(self.base_color, float)))

    def lobes(self) -> set[str]:
        return {lobe for lobe, w in (("clearcoat", self.clearcoat), ("sheen", self.sheen)) if w}


def _metal(name, color, roughness):
    return Truth(name, color, roughness, metallic=1.0, group="metal")


def _dielectric(name, color, roughness):
    return Truth(name, color, roughness, group="dielectric")


def _coat(name, color, roughness, coat, coat_roughness, metallic=0.0):
    return Truth(name, color, roughness, metallic, coat, coat_roughness, group="coat")


def _sheen(name, color, roughness, sheen, sheen_color, sheen_roughness):
    return Truth(name, color, roughness, sheen=sheen, sheen_color=sheen_color, sheen_roughness=sheen_roughness, group="sheen")


MATERIALS: tuple[Truth, ...] = (
    # Metals, mirror to rough (F0 of real metals, sRGB-encoded).
    _metal("chrome", (0.77, 0.78, 0.78), 0.05),
    _metal("polished_silver", (0.98, 0.97, 0.95), 0.1),
    _metal("gold", (1.0, 0.86, 0.57), 0.2),
    _metal("rough_gold", (1.0, 0.86, 0.57), 0.45),
    _metal("copper", (0.98, 0.82, 0.76), 0.3),
    _metal("brass", (0.89, 0.78, 0.47), 0.25),
    _metal("brushed_aluminium", (0.91, 0.92, 0.92), 0.35),
    _metal("rough_steel", (0.77, 0.76, 0.75), 0.6),
    _metal("matte_iron", (0.56, 0.57, 0.58), 0.85),
    _metal("dark_rough_metal", (0.3, 0.3, 0.3), 0.7),
    # Dielectrics, black to white, glossy to rough.
    _dielectric("black_rubber", (0.05, 0.05, 0.05), 0.8),
    _dielectric("black_gloss_plastic", (0.04, 0.04, 0.04), 0.1),
    _dielectric("white_plastic", (0.9, 0.9, 0.88), 0.35),
    _dielectric("white_matte_paint", (0.92, 0.92, 0.92), 0.95),
    _dielectric("red_plastic", (0.75, 0.08, 0.06), 0.25),
    _dielectric("blue_glossy", (0.1, 0.2, 0.7), 0.08),
    _dielectric("green_satin", (0.2, 0.55, 0.25), 0.5),
    _dielectric("grey_concrete", (0.5, 0.5, 0.48), 1.0),
    _dielectric("yellow_rough", (0.9, 0.75, 0.1), 0.7),
    _dielectric("mid_grey_glossy", (0.45, 0.45, 0.45), 0.15),
    # Coats, sharp and soft.
    _coat("red_car_paint", (0.7, 0.05, 0.05), 0.4, 1.0, 0.03),
    _coat("dark_blue_car_paint", (0.05, 0.08, 0.3), 0.5, 1.0, 0.05),
    _coat("lacquered_wood", (0.55, 0.33, 0.18), 0.6, 0.8, 0.1),
    _coat("satin_lacquer_wood", (0.6, 0.4, 0.25), 0.7, 0.6, 0.35),
    _coat("coated_white", (0.9, 0.9, 0.9), 0.6, 0.5, 0.2),
    _coat("black_piano", (0.03, 0.03, 0.03), 0.5, 1.0, 0.02),
    _coat("coated_metal_flake", (0.8, 0.8, 0.82), 0.35, 1.0, 0.05, metallic=1.0),
    # Sheen fabrics.
    _sheen("red_velvet", (0.5, 0.05, 0.1), 0.9, 1.0, (1.0, 0.6, 0.7), 0.4),
    _sheen("white_cotton", (0.85, 0.85, 0.82), 0.95, 0.8, (1.0, 1.0, 1.0), 0.6),
    _sheen("blue_satin_fabric", (0.1, 0.15, 0.45), 0.7, 1.0, (0.6, 0.7, 1.0), 0.3),
    _sheen("grey_felt", (0.35, 0.35, 0.35), 1.0, 0.6, (1.0, 1.0, 1.0), 0.8),
    # Sheen under a coat.
    replace(_coat("coated_fabric", (0.3, 0.3, 0.6), 0.8, 0.5, 0.1), sheen=0.5, sheen_color=(1.0, 1.0, 1.0), sheen_roughness=0.5, group="hard"),
)

BY_NAME = {m.name: m for m in MATERIALS}


def select(names: str | None) -> list[Truth]:
    """Materials named in a comma list (or a group: metal, dielectric, coat, sheen, hard); all for None."""
    if not names:
        return list(MATERIALS)
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    out = [m for m in MATERIALS if m.name in wanted or m.group in wanted]
    unknown = set(wanted) - {m.name for m in MATERIALS} - {m.group for m in MATERIALS}
    if unknown:
        raise SystemExit(f"unknown material or group: {', '.join(sorted(unknown))}")
    return out


def as_material(t: Truth):
    """The truth as omats-fit's ``Material`` (what ``write_material`` writes)."""
    from omats_fit._material import Material

    values = {k: getattr(t, k) for k in ("base_color", "roughness", "metallic", "clearcoat", "clearcoat_roughness",
                                          "sheen", "sheen_color", "sheen_roughness")}
    return Material(material_type="common", **{k: v for k, v in values.items() if v is not None})


def write_truth(t: Truth, path: Path) -> Path:
    from omats_fit import write_material

    path.parent.mkdir(parents=True, exist_ok=True)
    write_material(path, as_material(t))
    return path
