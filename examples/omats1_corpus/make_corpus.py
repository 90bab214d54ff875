"""Writes the OMATS1 corpus of ``benchmarks/convert_corpus.py``: 42 old-style
materials (keys ``dif``, ``spe``, ``shi``, ``reflection``, ``tra``, ``tex``
only), and on request any number of random ones for batch tests.

    python examples/omats1_corpus/make_corpus.py            # the corpus, here
    python examples/omats1_corpus/make_corpus.py --random 1000 --out /tmp/many

The corpus covers shininess 1 to 128, grey and coloured specular colours,
specular 0 to 1, dark and light diffuse colours, metals (chrome, steel,
brass, gold, copper, aluminium), transparent and textured materials. Colours
are sRGB-encoded, as a ``.mat`` file holds them. The output is deterministic.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent

#: name: (dif, spe, shi, reflection, tra, texture); None leaves a key out.
CORPUS: dict[str, tuple] = {}


def _add(name, dif, spe=None, shi=None, reflection=None, tra=None, tex=None, group=""):
    CORPUS[name] = (dif, spe, shi, reflection, tra, tex, group)


# Shininess 1..128, grey specular, no environment reflection.
for _n in (1, 2, 4, 8, 16, 32, 64, 128):
    _add(f"grey_shi{_n:03d}", (0.5, 0.5, 0.5), (0.5, 0.5, 0.5), _n, 0.0, group="shininess")
# The same with OMATS1's default reflection (1): a mirror of the surroundings.
for _n in (4, 16, 64, 128):
    _add(f"grey_shi{_n:03d}_mirror", (0.5, 0.5, 0.5), (0.5, 0.5, 0.5), _n, 1.0, group="shininess")
# Specular level 0..1 on a white diffuse.
for _s in (0.0, 0.1, 0.25, 0.5, 0.75, 1.0):
    _add(f"white_spe{int(_s * 100):03d}", (0.8, 0.8, 0.8), (_s, _s, _s), 32, 0.5, group="specular")
# Dark and light diffuse colours.
_add("black_plastic", (0.05, 0.05, 0.05), (0.5, 0.5, 0.5), 64, 0.3, group="diffuse")
_add("navy_lacquer", (0.05, 0.08, 0.3), (0.6, 0.6, 0.6), 100, 0.6, group="diffuse")
_add("beige_matte", (0.85, 0.78, 0.62), (0.05, 0.05, 0.05), 4, 0.0, group="diffuse")
_add("white_matte", (0.9, 0.9, 0.9), group="diffuse")  # spe defaults to black
_add("oxblood_gloss", (0.35, 0.04, 0.04), (0.7, 0.7, 0.7), 80, 0.8, group="diffuse")
# Coloured specular colours.
_add("red_orange_spec", (0.6, 0.1, 0.05), (0.8, 0.5, 0.2), 40, 0.2, group="coloured specular")
_add("blue_yellow_spec", (0.1, 0.2, 0.6), (0.6, 0.6, 0.2), 24, 0.0, group="coloured specular")
_add("green_green_spec", (0.1, 0.5, 0.15), (0.3, 0.7, 0.3), 60, 0.4, group="coloured specular")
_add("purple_pink_spec", (0.4, 0.1, 0.45), (0.9, 0.5, 0.8), 16, 0.0, group="coloured specular")
# Metals: dark diffuse, bright (coloured) specular.
_add("chrome", (0.1, 0.1, 0.1), (0.95, 0.95, 0.95), 128, 1.0, group="metal")
_add("polished_chrome", (0.05, 0.05, 0.05), (0.9, 0.9, 0.92), 128, 0.9, group="metal")
_add("black_chrome", (0.02, 0.02, 0.02), (0.5, 0.5, 0.52), 128, 1.0, group="metal")
_add("brushed_steel", (0.2, 0.2, 0.2), (0.7, 0.7, 0.72), 16, 0.3, group="metal")
_add("aluminium", (0.3, 0.3, 0.3), (0.8, 0.8, 0.8), 24, 0.5, group="metal")
_add("brass", (0.25, 0.18, 0.05), (0.9, 0.75, 0.4), 64, 0.8, group="metal")
_add("gold", (0.3, 0.2, 0.05), (1.0, 0.8, 0.35), 100, 0.9, group="metal")
_add("copper", (0.3, 0.12, 0.06), (0.95, 0.6, 0.45), 48, 0.7, group="metal")
# Chrome, polished steel and dark mirrors (issue 21): little diffuse, a strong
# mirror. Mirror term (reflection x spe, linear) >= 0.5 for chrome and
# polished steel, 0.15 to 0.5 for the dark mirrors.
_add("chrome_satin", (0.15, 0.15, 0.15), (0.9, 0.9, 0.9), 40, 0.8, group="chrome")
_add("chrome_tap", (0.08, 0.08, 0.08), (1.0, 1.0, 1.0), 200, 1.0, group="chrome")
_add("chrome_bright_dif", (0.5, 0.5, 0.5), (0.95, 0.95, 0.95), 128, 0.9, group="chrome")
_add("polished_steel", (0.12, 0.12, 0.13), (0.85, 0.86, 0.88), 96, 0.85, group="chrome")
_add("polished_steel_warm", (0.1, 0.09, 0.08), (0.88, 0.85, 0.8), 64, 0.9, group="chrome")
_add("nickel", (0.1, 0.09, 0.07), (0.85, 0.82, 0.74), 80, 0.8, group="chrome")
_add("dark_mirror", (0.05, 0.05, 0.05), (0.7, 0.7, 0.7), 64, 0.6, group="dark mirror")
_add("smoked_mirror", (0.03, 0.03, 0.03), (0.6, 0.6, 0.62), 128, 0.9, group="dark mirror")
_add("black_nickel", (0.04, 0.04, 0.04), (0.65, 0.64, 0.62), 96, 0.7, group="dark mirror")
_add("gunmetal", (0.06, 0.06, 0.07), (0.55, 0.56, 0.6), 48, 1.0, group="dark mirror")
_add("tinted_mirror_bronze", (0.04, 0.03, 0.02), (0.7, 0.6, 0.45), 128, 0.8, group="dark mirror")
_add("dark_steel", (0.08, 0.08, 0.08), (0.75, 0.75, 0.76), 32, 0.5, group="dark mirror")
# Lacquers: a visible colour under a strong grey reflection; they stay dielectric.
_add("red_piano_lacquer", (0.55, 0.05, 0.05), (0.7, 0.7, 0.7), 128, 0.9, group="lacquer")
_add("green_car_paint", (0.05, 0.35, 0.12), (0.8, 0.8, 0.8), 100, 0.7, group="lacquer")
_add("yellow_lacquer", (0.8, 0.65, 0.1), (0.6, 0.6, 0.6), 80, 1.0, group="lacquer")
_add("blue_gloss_lacquer", (0.08, 0.15, 0.55), (0.75, 0.75, 0.75), 128, 0.8, group="lacquer")
# Transparent.
_add("clear_acrylic", (0.9, 0.9, 0.9), (0.8, 0.8, 0.8), 100, 0.5, 0.8, group="transparent")
_add("smoked_glass", (0.2, 0.2, 0.2), (0.6, 0.6, 0.6), 128, 1.0, 0.6, group="transparent")
_add("frosted_panel", (0.8, 0.82, 0.85), (0.3, 0.3, 0.3), 8, 0.0, 0.5, group="transparent")
# Textured: the map replaces dif in the render; the fit uses dif.
_add("wood_veneer", (0.6, 0.45, 0.3), (0.3, 0.3, 0.3), 32, 0.2, tex="corpus_wood", group="textured")
_add("fabric_weave", (0.4, 0.45, 0.55), None, 1, None, tex="corpus_fabric", group="textured")
_add("marble_polished", (0.85, 0.85, 0.82), (0.6, 0.6, 0.6), 64, 0.5, tex="corpus_marble", group="textured")
# Spec defaults: only dif, or only a highlight.
_add("defaults_only", (0.6, 0.6, 0.6), group="defaults")
_add("default_shininess", (0.5, 0.3, 0.2), (0.4, 0.4, 0.4), group="defaults")
_add("dull_highlight", (0.45, 0.4, 0.35), (0.2, 0.2, 0.2), 2, 0.0, group="defaults")
_add("tight_highlight", (0.45, 0.4, 0.35), (0.8, 0.8, 0.8), 128, 0.0, group="defaults")


def mat_text(dif, spe=None, shi=None, reflection=None, tra=None, tex=None) -> str:
    """An OMATS1 ``.mat`` file's text (no OMATS2 keys)."""
    def rgb(c):
        return " ".join(f"{v:.4g}" for v in c)

    lines = [f"dif {rgb(dif)}"]
    if spe is not None:
        lines.append(f"spe {rgb(spe)}")
    if shi is not None:
        lines.append(f"shi {shi:g}")
    if reflection is not None:
        lines.append(f"reflection {reflection:g}")
    if tra is not None:
        lines.append(f"tra {tra:g}")
    if tex is not None:
        lines.append(f"tex image png {tex}")
        lines.append("auto xyz")
    return "\n".join(lines) + "\n"


def texture(name: str, size: int = 32) -> np.ndarray:
    """A small tileable RGB texture for the textured materials."""
    u, v = np.meshgrid(np.arange(size) / size, np.arange(size) / size)
    if name == "corpus_wood":
        w = 0.5 + 0.5 * np.sin(2 * np.pi * (6 * u + 0.5 * np.sin(2 * np.pi * v)))
        lo, hi = np.array([0.45, 0.3, 0.18]), np.array([0.7, 0.52, 0.34])
    elif name == "corpus_fabric":
        w = (np.sin(2 * np.pi * 8 * u) * np.sin(2 * np.pi * 8 * v) > 0).astype(float)
        lo, hi = np.array([0.3, 0.35, 0.45]), np.array([0.45, 0.5, 0.62])
    else:
        w = 0.5 + 0.5 * np.sin(2 * np.pi * (2 * u + 3 * v + 0.3 * np.sin(2 * np.pi * 3 * u)))
        lo, hi = np.array([0.75, 0.75, 0.72]), np.array([0.92, 0.92, 0.9])
    rgb = lo + (hi - lo) * w[..., None]
    return np.round(rgb * 255).astype(np.uint8)


def write_corpus(out: Path = HERE) -> list[Path]:
    from PIL import Image

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (dif, spe, shi, reflection, tra, tex, _group) in CORPUS.items():
        path = out / f"{name}.mat"
        path.write_text(mat_text(dif, spe, shi, reflection, tra, tex), encoding="utf-8")
        written.append(path)
        if tex is not None:
            Image.fromarray(texture(tex)).save(out / f"{tex}.png")
    return written


def random_material(rng: np.random.Generator) -> str:
    """A random OMATS1 material: dielectric or metal-like, any shininess."""
    metal = rng.random() < 0.25
    if metal:
        tint = rng.uniform(0.5, 1.0, 3)
        spe = tint / tint.max() * rng.uniform(0.6, 1.0)
        dif = tint * rng.uniform(0.0, 0.3)
    else:
        dif = rng.uniform(0.02, 0.95, 3)
        spe = np.full(3, rng.uniform(0.0, 1.0))
    shi = float(np.round(2 ** rng.uniform(0, 7), 1))
    reflection = float(np.round(rng.choice([0.0, rng.uniform(0, 1), 1.0]), 2))
    tra = float(np.round(rng.uniform(0.2, 0.8), 2)) if rng.random() < 0.05 else None
    return mat_text(np.round(dif, 3), np.round(spe, 3), shi, reflection, tra)


def write_random(n: int, out: Path, seed: int = 0) -> list[Path]:
    """``n`` random OMATS1 materials ``random_0000.mat`` ... in ``out``."""
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for i in range(n):
        path = out / f"random_{i:04d}.mat"
        path.write_text(random_material(rng), encoding="utf-8")
        written.append(path)
    return written


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random", type=int, metavar="N", help="write N random materials instead of the corpus")
    parser.add_argument("--out", type=Path, help="output directory (default: beside this script for the corpus)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.random:
        files = write_random(args.random, args.out or Path("omats1_random"), args.seed)
    else:
        files = write_corpus(args.out or HERE)
    print(f"wrote {len(files)} materials")


if __name__ == "__main__":
    main()
