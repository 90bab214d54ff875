"""Base colour maps of flat swatches: round trips through ``omats-fit render``
(the path tracer) and ``omats-fit --maps base_color``.

``python -m benchmarks.maps`` writes ``benchmarks/results_maps.md`` and
``benchmarks/plots/maps_oak.png`` (photo | fitted render | map | uncertainty).
Per case: the map's PSNR (linear, on texels seen unclipped), the uniform
parameters' errors, and the command's time (wall; start-up included) with the
report's map time (``maps.time_s``: after the uniform fit, its refits included).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "examples" / "oak_swatch"))
from make_swatch import CAPTURE, LIGHTS, oak  # noqa: E402

#: name, texture, photo px, map px, photo type, extra truth keys
def _fabric(n):
    u, v = np.meshgrid(np.arange(n) / n, np.arange(n) / n)
    weave = (np.sin(2 * np.pi * 16 * u) * np.sin(2 * np.pi * 16 * v) > 0).astype(float)
    return 0.25 + 0.35 * weave[..., None] * np.array([0.5, 0.6, 1.0])


def _laminate(n):
    u, v = np.meshgrid(np.arange(n) / n, np.arange(n) / n)
    return np.clip(0.55 + 0.25 * np.sin(2 * np.pi * (2 * u + 0.2 * np.sin(2 * np.pi * 3 * v)))[..., None] * [1, 0.9, 0.8], 0, 1)


CASES = [
    ("wood, EXR", lambda n: oak(n), 192, 128, "exr", {"roughness": 0.45}),
    ("wood, PNG", lambda n: oak(n), 192, 128, "png", {"roughness": 0.45}),
    ("woven fabric with sheen, EXR", _fabric, 192, 128, "exr", {"roughness": 0.8, "sheen": 0.6, "sheen_roughness": 0.5}),
    ("laminate with a roughness pattern, PNG", _laminate, 192, 128, "png", {"roughness": 0.3, "roughness_map": True}),
    ("wood, 512 px photos, EXR (speed)", lambda n: oak(n), 512, 512, "exr", {"roughness": 0.45}),
]


def _truth(folder: Path, texture: np.ndarray, keys: dict) -> None:
    import forward

    forward.use_variant()
    from omats_fit._capture import load_capture
    from omats_fit._texels import plane_mapping

    mapping = plane_mapping(load_capture(folder, photos_must_exist=False).sample)
    t = mapping.transform
    Image.fromarray(np.round(np.clip(texture, 0, 1) * 255).astype(np.uint8), "RGB").save(folder / "truth_color.png")
    lines = ["type common", "dif 0.6 0.45 0.3", "metallic 0", f"roughness {keys['roughness']}", "tex image png truth_color"]
    if "sheen" in keys:
        lines += [f"sheen {keys['sheen']}", f"sheen_roughness {keys['sheen_roughness']}"]
    if keys.get("roughness_map"):
        n = texture.shape[0]
        u, _ = np.meshgrid(np.arange(n) / n, np.arange(n) / n)
        Image.fromarray(np.round(255 * (0.25 + 0.3 * (np.sin(2 * np.pi * 4 * u) > 0))).astype(np.uint8), "L").save(folder / "truth_rough.png")
        lines.append("roughness image png truth_rough")
    lines += [mapping.method, f"offset {t.offset[0]} {t.offset[1]} 0", f"scale {t.scale[0]} {t.scale[1]} 0"]
    (folder / "truth.mat").write_text("\n".join(lines) + "\n")


def run_case(name, make, photo_px, map_px, suffix, keys, work: Path) -> dict:
    from omats_fit._color import srgb_to_linear

    folder = work / "photos"
    folder.mkdir(parents=True)
    photos = "".join(f'\n[[photo]]\nfile = "light_{i}.{suffix}"\n[[photo.light]]\ntype = "point"\nposition = {list(p)}\n'
                     "intensity = [0.4, 0.4, 0.4]\n" for i, p in enumerate(LIGHTS))
    (folder / "capture.toml").write_text(CAPTURE.format(photo=photo_px, photos=photos).replace("[0.0, -0.06, 0.34]", "[0.0, -0.02, 0.3]"))
    texture = make(map_px)
    _truth(folder, texture, keys)
    cli = [sys.executable, "-m", "omats_fit"]
    subprocess.run([*cli, "render", str(folder / "truth.mat"), "--capture", str(folder), "--out", f"{folder}/", "--spp", "64"],
                   check=True, capture_output=True)
    out = work / "fit"
    out.mkdir()
    started = time.perf_counter()
    run = subprocess.run([*cli, str(folder), "--out", str(out / "swatch.mat"), "--report", str(out / "swatch.json"), "--maps",
                          "base_color", "--map-size", str(map_px), "--quiet"], capture_output=True, text=True)
    wall = time.perf_counter() - started
    report = json.loads((out / "swatch.json").read_text())
    entry = report["maps"]["base_color"]
    seen = np.asarray(Image.open(out / "swatch_coverage.png")) == 255
    row = {"case": name, "exit": run.returncode, "written": entry["written"], "wall_s": wall, "maps_s": report["maps"]["time_s"],
           "fit_s": report["time_s"], "roughness": report["material"].get("roughness"), "roughness_truth": keys["roughness"],
           "sheen": report["material"].get("sheen"), "sigma_median": entry["sigma"]["median"], "sigma_p95": entry["sigma"]["p95"],
           "seen": float(seen.mean()), "verdict": report["verdict"]["status"]}
    if entry["written"]:
        fitted = srgb_to_linear(np.asarray(Image.open(out / "swatch_base_color.png"), float) / 255)
        error = (fitted - srgb_to_linear(texture))[seen]
        row["psnr_db"] = float(10 * np.log10(1.0 / np.mean(error**2)))
    row["files"] = (folder, out)
    return row


def picture(row: dict, path: Path) -> None:
    """photo | fitted render (the report's comparison's middle) | map | uncertainty."""
    folder, out = row["files"]
    photo = Image.open(next(folder.glob("light_0.*"))).convert("RGB") if (folder / "light_0.png").exists() else None
    if photo is None:
        from omats_fit._color import linear_to_srgb
        from omats_fit._photos import read_photo

        rgb = read_photo(folder / "light_0.exr").rgb
        photo = Image.fromarray(np.round(linear_to_srgb(np.clip(rgb, 0, 1)) * 255).astype(np.uint8))
    comparison = Image.open(out / "swatch_light_0.png").convert("RGB")
    panels = [photo, comparison, Image.open(out / "swatch_base_color.png").convert("RGB"),
              Image.open(out / "swatch_base_color_sigma.png").convert("RGB")]
    h = 256
    panels = [p.resize((round(p.width * h / p.height), h)) for p in panels]
    sheet = Image.new("RGB", (sum(p.width for p in panels), h), "white")
    x = 0
    for p in panels:
        sheet.paste(p, (x, 0))
        x += p.width
    sheet.save(path)


def main() -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, case in enumerate(CASES):
            row = run_case(*case, Path(tmp) / str(i))
            print(row, flush=True)
            if i == 0:
                picture(row, HERE / "plots" / "maps_oak.png")
            rows.append(row)
    lines = ["# Base colour maps of flat swatches", "", "`python -m benchmarks.maps` (2 cores, shared machine). Photos path-traced "
             "(`omats-fit render`, 64 spp) from a truth `.mat` whose base colour map has the fitted map's size; four photos, "
             "one point light each (examples/oak_swatch's rig); fitted with `--maps base_color --map-size N`. PSNR: linear, "
             "texels seen unclipped. `maps s`: the map stage (after the uniform fit; its two refits included); `wall s`: the "
             "whole command, start-up included.", "",
             "| case | map PSNR dB | roughness (truth) | sheen | sigma median / p95 (sRGB) | seen | verdict | maps s | wall s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        psnr = f"{r['psnr_db']:.1f}" if "psnr_db" in r else "not written"
        sheen = "-" if r["sheen"] is None else f"{r['sheen']:.2f}"
        lines.append(f"| {r['case']} | {psnr} | {r['roughness']:.3f} ({r['roughness_truth']}) | {sheen} | "
                     f"{r['sigma_median']:.4f} / {r['sigma_p95']:.4f} | {r['seen']:.3f} | {r['verdict']} | {r['maps_s']:.1f} | {r['wall_s']:.1f} |")
    (HERE / "results_maps.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
