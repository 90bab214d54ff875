"""Maps of samples that are not flat: a curved panel and a sphere under
twelve directional lights (a photometric-stereo rig), through ``omats-fit
render`` (the path tracer) and ``omats-fit --maps base_color``.

    python -m benchmarks.maps_curved [--cases 0,1] [--work DIR]

Per case: the truth is a wood-like base colour map in the plane mapping
along the camera's view that the fit chooses; the photos are path-traced at
64 spp (EXR). The fit sees the photos of :data:`FIT_LIGHTS`; the other four
are held out. Reported: the map's PSNR (linear) on texels seen unclipped
(coverage 255), the texels seen at a grazing angle only and filled; the
held-out relative RMS (the sample's pixels of the four held-out photos,
``omats-fit render`` of the written ``.mat`` against them) of the map fit
and of the uniform fit (``omats-fit`` without ``--maps``) and their ratio;
and the written ``.mat``'s render of the fitted photos against the fit's
own (the report's relative RMS). Writes the table into
``benchmarks/results_maps.md`` (between its marks: a rerun of some cases
replaces their rows) and ``benchmarks/plots/maps_CASE.png`` (photo | fit's
render | map | its uncertainty | coverage).

``python -m benchmarks.maps_curved --write-mesh`` writes
``tests/data/curved_panel.obj``, the panel's mesh.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
from PIL import Image

from benchmarks.maps import save_strip

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
PANEL = ROOT / "tests" / "data" / "curved_panel.obj"
sys.path.insert(0, str(ROOT / "examples" / "oak_swatch"))
from make_swatch import oak  # noqa: E402

CLI = [sys.executable, "-m", "omats_fit"]
#: Two rings of six directional lights, 25 and 50 degrees off the view axis (their azimuths staggered).
LIGHT_RINGS = ((25.0, 0.0), (50.0, 30.0))
#: The photos the fit sees; the rest (one in three, spread over both rings) are held out.
FIT_LIGHTS = (0, 2, 3, 5, 6, 8, 9, 11)
MAP_PX, PHOTO_PX, SPP = 128, 192, 64

CAMERA = """
[camera]
type = "perspective"
position = [0.0, -0.6, 0.08]
target = [0.0, 0.0, 0.0]
up = [0.0, 0.0, 1.0]
fov = 34.0
width = {px}
height = {px}
"""


class Case(NamedTuple):
    name: str
    sample: str  # the [sample] table
    slug: str


CASES = [
    Case("curved panel (mesh, 150 degrees of a 0.15 m cylinder), 12 directional lights, EXR",
         '[sample]\nshape = "mesh"\nfile = "curved_panel.obj"\n', "curved_panel"),
    Case("sphere (0.12 m), 12 directional lights, EXR", '[sample]\nshape = "sphere"\nradius = 0.12\n', "sphere"),
]


def curved_panel_obj(radius: float = 0.15, degrees: float = 150.0, height: float = 0.2, segments: int = 60) -> str:
    """OBJ text of a panel bent about a vertical axis, bulging towards the
    camera (-y): its centre line at y = 0, its edges turned away by half of
    ``degrees``, with the cylinder's own normals."""
    angles = np.radians(np.linspace(-degrees / 2, degrees / 2, segments + 1))
    lines = ["# A curved panel: omats-fit benchmarks/maps_curved.py --write-mesh"]
    for z in (-height / 2, height / 2):
        lines += [f"v {radius * np.sin(a):.6f} {radius * (1 - np.cos(a)):.6f} {z:.6f}" for a in angles]
    lines += [f"vn {np.sin(a):.6f} {-np.cos(a):.6f} 0" for a in angles]
    n = segments + 1
    for i in range(segments):
        a, b, c, d = i + 1, i + 2, n + i + 2, n + i + 1  # bottom, bottom, top, top
        na, nb = i + 1, i + 2
        lines += [f"f {a}//{na} {b}//{nb} {c}//{nb}", f"f {a}//{na} {c}//{nb} {d}//{na}"]
    return "\n".join(lines) + "\n"


def light_directions() -> list[np.ndarray]:
    """Unit vectors from the sample towards each light (the camera's side: -y)."""
    out = []
    for tilt, start in LIGHT_RINGS:
        for k in range(6):
            t, p = np.radians(tilt), np.radians(start + 60.0 * k)
            out.append(np.array([np.sin(t) * np.cos(p), -np.cos(t), np.sin(t) * np.sin(p)]))
    return out


def capture_toml(case: Case, lights: list[int], px: int = PHOTO_PX) -> str:
    photos = "".join(f'\n[[photo]]\nfile = "light_{i}.exr"\n[[photo.light]]\ntype = "directional"\n'
                     f"direction = [{-d[0]:.5f}, {-d[1]:.5f}, {-d[2]:.5f}]\nirradiance = [2.0, 2.0, 2.0]\n"
                     for i, d in enumerate(light_directions()) if i in lights)
    return case.sample + CAMERA.format(px=px) + photos


def make_photos(case: Case, folder: Path) -> None:
    """All twelve photos of the truth, path-traced, and the truth's texture."""
    from omats_fit import forward

    forward.use_variant()
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.maps.mapping import sample_mapping

    folder.mkdir(parents=True)
    shutil.copy(PANEL, folder / PANEL.name)
    (folder / "capture.toml").write_text(capture_toml(case, list(range(12))))
    m = sample_mapping(load_capture(folder, photos_must_exist=False))
    t = m.transform
    Image.fromarray(np.round(oak(MAP_PX) * 255).astype(np.uint8), "RGB").save(folder / "truth_color.png")
    projection = m.method if m.vector is None else "prj " + " ".join(map(str, m.vector))
    (folder / "truth.mat").write_text(
        f"type common\ndif 0.6 0.45 0.3\nmetallic 0\nroughness 0.45\ntex image png truth_color\n{projection}\n"
        f"rotate 0 0 {t.rotate}\noffset {t.offset[0]} {t.offset[1]} 0\nscale {t.scale[0]} {t.scale[1]} 0\n")
    subprocess.run([*CLI, "render", str(folder / "truth.mat"), "--capture", str(folder), "--out", f"{folder}/", "--spp", str(SPP)],
                   check=True, capture_output=True, cwd=ROOT)


def subset(folder: Path, target: Path, case: Case, lights) -> Path:
    """A capture of ``folder``'s photos under ``lights`` only."""
    target.mkdir(parents=True)
    shutil.copy(PANEL, target / PANEL.name)
    (target / "capture.toml").write_text(capture_toml(case, list(lights)))
    for i in lights:
        shutil.copy(folder / f"light_{i}.exr", target / f"light_{i}.exr")
    return target


def fit(capture: Path, out: Path, maps: bool) -> tuple[dict, float]:
    out.mkdir(parents=True)
    extra = ["--maps", "base_color", "--map-size", str(MAP_PX)] if maps else []
    started = time.perf_counter()
    run = subprocess.run([*CLI, str(capture), "--out", str(out / "fit.mat"), "--report", str(out / "fit.json"), "--quiet", *extra],
                         capture_output=True, text=True, cwd=ROOT)
    if not (out / "fit.json").exists():
        raise RuntimeError(f"omats-fit failed ({run.returncode}): {run.stderr[-2000:]}")
    return json.loads((out / "fit.json").read_text()), time.perf_counter() - started


def relative_rms(mat: Path, capture: Path, work: Path) -> float:
    """``omats-fit render`` of ``mat`` in ``capture``'s rig against its
    photos, over the pixels the fit compares (the sample's silhouette, less
    its outline: those pixels mix sample and background):
    ``sqrt(sum err^2 / sum photo^2)``, all photos together."""
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.capture.photos import read_photo
    from omats_fit.capture.targets import silhouette_weight

    subprocess.run([*CLI, "render", str(mat), "--capture", str(capture), "--out", f"{work}/", "--spp", str(SPP)], check=True,
                   capture_output=True, cwd=ROOT)
    from omats_fit import forward

    forward.use_variant()
    rig = load_capture(capture)
    error = total = 0.0
    for photo in rig.photos:
        p, r = read_photo(photo.file).rgb, read_photo(work / photo.file.name).rgb
        inside = silhouette_weight(rig.sample, photo.camera) > 0
        error += float(np.sum((r - p)[inside] ** 2))
        total += float(np.sum(p[inside] ** 2))
    return float(np.sqrt(error / total))


def run_case(case: Case, work: Path) -> dict:
    from omats_fit.common.color import srgb_to_linear

    photos = work / "photos"
    make_photos(case, photos)
    held = [i for i in range(12) if i not in FIT_LIGHTS]
    train, test = subset(photos, work / "train", case, FIT_LIGHTS), subset(photos, work / "test", case, held)
    uniform, uniform_s = fit(train, work / "uniform", maps=False)
    maps, maps_s = fit(train, work / "maps", maps=True)
    out = work / "maps"
    coverage = np.asarray(Image.open(out / "fit_coverage.png"))
    seen = coverage == 255
    fitted = srgb_to_linear(np.asarray(Image.open(out / "fit_base_color.png"), float) / 255)
    error = (fitted - srgb_to_linear(oak(MAP_PX)))[seen]
    row = {
        "case": case.name, "psnr_db": float(10 * np.log10(1.0 / np.mean(error**2))), "seen": float(seen.mean()),
        "grazing": float((coverage == 64).mean()), "sigma_median": maps["maps"]["base_color"]["sigma"]["median"],
        "held_out_uniform": relative_rms(work / "uniform" / "fit.mat", test, work / "render_uniform"),
        "held_out_maps": relative_rms(out / "fit.mat", test, work / "render_maps"),
        "train_mat_render": relative_rms(out / "fit.mat", train, work / "render_train"),
        "train_fit_own": maps["verdict"]["relative_rms"], "uniform_fit_own": uniform["verdict"]["relative_rms"],
        "verdict": maps["verdict"]["status"], "uniform_verdict": uniform["verdict"]["status"],
        "maps_s": maps["maps"]["time_s"], "wall_s": maps_s, "uniform_wall_s": uniform_s,
        "roughness": maps["material"].get("roughness"), "files": out,
    }
    row["ratio"] = row["held_out_maps"] / row["held_out_uniform"]
    return row


def picture(row: dict, path: Path) -> None:
    out = row["files"]
    panels = [Image.open(out / "fit_light_0.png").convert("RGB")]
    panels += [Image.open(out / name).convert("RGB") for name in ("fit_base_color.png", "fit_base_color_sigma.png", "fit_coverage.png")]
    save_strip(panels, path)


TABLE_START, TABLE_END = "<!-- curved table: python -m benchmarks.maps_curved -->", "<!-- end of curved table -->"
HEADER = ["| case | map PSNR dB (seen) | seen / grazing only | sigma median (sRGB) | held-out rel. RMS: uniform | maps | "
          "ratio | .mat render / fit's own (fitted photos) | verdict (uniform fit's) | roughness (0.45) | maps s | wall s |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]


def table_line(r: dict) -> str:
    return (f"| {r['case']} | {r['psnr_db']:.1f} | {r['seen']:.3f} / {r['grazing']:.3f} | {r['sigma_median']:.4f} | "
            f"{r['held_out_uniform']:.4f} | {r['held_out_maps']:.4f} | **{r['ratio']:.2f}** | {r['train_mat_render']:.4f} / "
            f"{r['train_fit_own']:.4f} | {r['verdict']} ({r['uniform_verdict']}) | {r['roughness']:.3f} | {r['maps_s']:.1f} | "
            f"{r['wall_s']:.1f} |")


def before_speed(text: str, block: str) -> str:
    """``text`` with ``block`` put before its speed section (``benchmarks.maps
    --speed`` rewrites everything from there on), else at its end."""
    mark = "\n## Speed"
    head, found, tail = text.partition(mark)
    return head.rstrip("\n") + "\n\n" + block + ("\n" + found.lstrip("\n") + tail if found else "")


def write_rows(lines: list[str]) -> None:
    """results_maps.md with these rows in the curved table (rows of other cases kept)."""
    path = HERE / "results_maps.md"
    text = path.read_text()
    if TABLE_START not in text:
        text = before_speed(text, "## Samples that are not flat\n\n" + TABLE_START + "\n" + "\n".join(HEADER) + "\n" + TABLE_END + "\n")
    before, _, rest = text.partition(TABLE_START)
    table, _, after = rest.partition(TABLE_END)
    rows = {line.split("|")[1].strip(): line for line in table.strip().splitlines()[2:] if line.startswith("|")}
    rows.update({line.split("|")[1].strip(): line for line in lines})
    order = [c.name for c in CASES]
    ordered = sorted(rows.values(), key=lambda line: order.index(line.split("|")[1].strip()) if line.split("|")[1].strip() in order else 99)
    path.write_text(before + TABLE_START + "\n" + "\n".join(HEADER + ordered) + "\n" + TABLE_END + after)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", help="comma-separated indices into CASES (default: all)")
    parser.add_argument("--work", type=Path, help="keep each case's files in WORK/INDEX")
    parser.add_argument("--write-mesh", action="store_true", help=f"write {PANEL.relative_to(ROOT)} and stop")
    args = parser.parse_args()
    if args.write_mesh:
        PANEL.write_text(curved_panel_obj())
        return
    chosen = [int(i) for i in args.cases.split(",")] if args.cases else range(len(CASES))
    with tempfile.TemporaryDirectory() as tmp:
        for i in chosen:
            row = run_case(CASES[i], (args.work or Path(tmp)) / str(i))
            print({k: v for k, v in row.items() if k != "files"}, flush=True)
            picture(row, HERE / "plots" / f"maps_{CASES[i].slug}.png")
            write_rows([table_line(row)])


if __name__ == "__main__":
    main()
