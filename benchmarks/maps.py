"""Maps of flat swatches: round trips through ``omats-fit render`` (the path
tracer) and ``omats-fit --maps base_color[,roughness]``.

``python -m benchmarks.maps`` writes the cases' table of
``benchmarks/results_maps.md`` (``--cases 6,7`` updates those rows only) and
per case ``benchmarks/plots/maps_CASE.png`` (photo | fitted render | maps |
their uncertainty; ``maps_oak.png`` for the first).
Per case: the maps' PSNR (linear base colour, perceptual roughness, on texels
seen unclipped), the uniform parameters' errors, the verdict, and the
command's time (wall; start-up included) with the report's map time
(``maps.time_s``, ``maps.cpu_s``: after the uniform fit, its refits included).

``python -m benchmarks.maps --speed --against REV`` fits the 512 px case with
this checkout and with revision REV on the same photos (its speed section).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
from PIL import Image

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "examples" / "oak_swatch"))
from make_swatch import CAPTURE, LIGHTS, oak  # noqa: E402

def _fabric(n):
    u, v = np.meshgrid(np.arange(n) / n, np.arange(n) / n)
    weave = (np.sin(2 * np.pi * 16 * u) * np.sin(2 * np.pi * 16 * v) > 0).astype(float)
    return 0.25 + 0.35 * weave[..., None] * np.array([0.5, 0.6, 1.0])


def _laminate(n):
    u, v = np.meshgrid(np.arange(n) / n, np.arange(n) / n)
    return np.clip(0.55 + 0.25 * np.sin(2 * np.pi * (2 * u + 0.2 * np.sin(2 * np.pi * 3 * v)))[..., None] * [1, 0.9, 0.8], 0, 1)


#: Mirror points on the swatch: a 3 x 3 grid of lights 0.3 m up (the four of
#: LIGHTS put theirs 0.175 m from the centre, off the 0.2 m swatch).
GRID_LIGHTS = [(x, y, 0.3) for x in (-0.14, 0.0, 0.14) for y in (-0.14, 0.0, 0.14)]
RIGS = HERE.parent / "configs" / "rigs"
#: Mitsuba's y-up environment map turned z-up, as configs/rigs/envmap.toml does.
ENV_TO_WORLD = [[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


class Case(NamedTuple):
    """A benchmark case: its truth (texture, uniform keys), photos and what is fitted."""

    name: str
    make: Callable[[int], np.ndarray]  # the base colour map (sRGB, 0-1) at a side
    photo_px: int
    map_px: int
    suffix: str  # exr | png
    keys: dict  # the truth's uniform values; roughness_map: the laminate's stripes
    maps: str
    lights: tuple = tuple(LIGHTS)  # one photo per point light...
    intensity: float = 0.4
    environment: str | None = None  # ... or one photo under this map of configs/rigs/
    #: The path tracer's samples per pixel: a point light's direct light is exact at 64, an environment's
    #: is not (64 spp left 8 % RMS noise per pixel under the studio map, 1024 about 2 %, a camera's order).
    spp: int = 64
    slug: str = ""  # the picture's name, plots/maps_SLUG.png


CASES = [
    Case("wood, EXR", lambda n: oak(n), 192, 128, "exr", {"roughness": 0.45}, "base_color", slug="oak"),
    Case("wood, PNG", lambda n: oak(n), 192, 128, "png", {"roughness": 0.45}, "base_color", slug="oak_png"),
    Case("woven fabric with sheen, EXR", _fabric, 192, 128, "exr", {"roughness": 0.8, "sheen": 0.6, "sheen_roughness": 0.5},
         "base_color", slug="fabric"),
    Case("laminate with a roughness pattern, PNG", _laminate, 192, 128, "png", {"roughness": 0.3, "roughness_map": True},
         "base_color,roughness", slug="laminate_png"),
    Case("laminate with a roughness pattern, EXR", _laminate, 192, 128, "exr", {"roughness": 0.3, "roughness_map": True},
         "base_color,roughness", slug="laminate"),
    Case("wood, 512 px photos, EXR (speed)", lambda n: oak(n), 512, 512, "exr", {"roughness": 0.45}, "base_color",
         slug="oak_512"),
    Case("laminate, 9 lights with mirror points on it, EXR", _laminate, 192, 128, "exr",
         {"roughness": 0.3, "roughness_map": True}, "base_color,roughness", tuple(GRID_LIGHTS), 0.2, slug="laminate_9"),
    Case("wood, studio environment, EXR", lambda n: oak(n), 192, 128, "exr", {"roughness": 0.45}, "base_color",
         environment="studio.exr", spp=1024, slug="oak_studio"),
    Case("wood, studio environment, PNG", lambda n: oak(n), 192, 128, "png", {"roughness": 0.45}, "base_color",
         environment="studio.exr", spp=1024, slug="oak_studio_png"),
]
SPEED_CASE = CASES[5]


def _truth(folder: Path, texture: np.ndarray, keys: dict) -> None:
    from omats_fit import forward

    forward.use_variant()
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.maps.mapping import plane_mapping

    mapping = plane_mapping(load_capture(folder, photos_must_exist=False).sample)
    t = mapping.transform
    Image.fromarray(np.round(np.clip(texture, 0, 1) * 255).astype(np.uint8), "RGB").save(folder / "truth_color.png")
    lines = ["type common", "dif 0.6 0.45 0.3", "metallic 0", f"roughness {keys['roughness']}", "tex image png truth_color"]
    if "sheen" in keys:
        lines += [f"sheen {keys['sheen']}", f"sheen_roughness {keys['sheen_roughness']}"]
    if keys.get("roughness_map"):
        Image.fromarray(np.round(255 * _laminate_roughness(texture.shape[0])).astype(np.uint8), "L").save(folder / "truth_rough.png")
        lines.append("roughness image png truth_rough")
    lines += [mapping.method, f"offset {t.offset[0]} {t.offset[1]} 0", f"scale {t.scale[0]} {t.scale[1]} 0"]
    (folder / "truth.mat").write_text("\n".join(lines) + "\n")


def _laminate_roughness(n: int) -> np.ndarray:
    """Perceptual roughness: stripes of 0.25 and 0.55 along u (four periods)."""
    u, _ = np.meshgrid(np.arange(n) / n, np.arange(n) / n)
    return 0.25 + 0.3 * (np.sin(2 * np.pi * 4 * u) > 0)


def _photos_toml(case: Case, folder: Path) -> str:
    """The ``[[photo]]`` tables: one per point light, or one under the environment (copied beside the photos)."""
    if case.environment:
        (folder / case.environment).write_bytes((RIGS / case.environment).read_bytes())
        return (f'\n[[photo]]\nfile = "light_0.{case.suffix}"\n[[photo.light]]\ntype = "envmap"\nfile = "{case.environment}"\n'
                f"scale = 1.0\nto_world = {ENV_TO_WORLD}\n")
    return "".join(f'\n[[photo]]\nfile = "light_{i}.{case.suffix}"\n[[photo.light]]\ntype = "point"\nposition = {list(p)}\n'
                   f"intensity = [{case.intensity}, {case.intensity}, {case.intensity}]\n" for i, p in enumerate(case.lights))


def write_case(case: Case, folder: Path) -> None:
    """The case's capture.toml and truth.mat (with its maps) in a new ``folder``."""
    folder.mkdir(parents=True)
    capture = CAPTURE.format(photo=case.photo_px, photos=_photos_toml(case, folder))
    (folder / "capture.toml").write_text(capture.replace("[0.0, -0.06, 0.34]", "[0.0, -0.02, 0.3]"))
    _truth(folder, case.make(case.map_px), case.keys)


def make_photos(case: Case, folder: Path) -> None:
    """The case's capture.toml, truth.mat and path-traced photos in ``folder``."""
    write_case(case, folder)
    subprocess.run([*CLI, "render", str(folder / "truth.mat"), "--capture", str(folder), "--out", f"{folder}/", "--spp", str(case.spp)],
                   check=True, capture_output=True)


CLI = [sys.executable, "-m", "omats_fit"]


def fit(folder: Path, out: Path, maps: str, map_px: int, code: Path | None = None) -> tuple[dict, float, float, int]:
    """``omats-fit FOLDER --maps MAPS`` (with ``code`` on PYTHONPATH: another
    revision's omats_fit): ``(report, wall s, CPU s of the command, exit)``."""
    out.mkdir(parents=True)
    env = dict(os.environ, PYTHONPATH=str(code or HERE.parent))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    run = subprocess.run([*CLI, str(folder), "--out", str(out / "swatch.mat"), "--report", str(out / "swatch.json"), "--maps",
                          maps, "--map-size", str(map_px), "--quiet"], capture_output=True, text=True, env=env,
                         cwd=str(code or HERE.parent))  # python -m puts the working folder before PYTHONPATH
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if not (out / "swatch.json").exists():
        raise RuntimeError(f"omats-fit failed ({run.returncode}): {run.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return json.loads((out / "swatch.json").read_text()), wall, cpu, run.returncode


def _psnr(error: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / np.mean(error**2)))


def run_case(case, work: Path) -> dict:
    folder, out = work / "photos", work / "fit"
    make_photos(case, folder)
    return score(case, folder, out, *fit(folder, out, case.maps, case.map_px))


def score(case: Case, folder: Path, out: Path, report: dict, wall: float, cpu: float, status: int) -> dict:
    """The table's row of a case's fit (``fit``'s result, the fit in ``out``) against its truth in ``folder``."""
    from omats_fit.common.color import srgb_to_linear

    name, make, map_px, keys = case.name, case.make, case.map_px, case.keys
    entry = report["maps"]["base_color"]
    seen = np.asarray(Image.open(out / "swatch_coverage.png")) == 255
    verdict = report["verdict"]
    row = {"case": name, "exit": status, "written": entry["written"], "wall_s": wall, "cpu_s": cpu,
           "maps_s": report["maps"]["time_s"], "maps_cpu_s": report["maps"].get("cpu_s"), "fit_s": report["time_s"],
           "roughness": report["material"].get("roughness"), "roughness_truth": keys["roughness"],
           "sheen": report["material"].get("sheen"), "sigma_median": entry["sigma"]["median"], "sigma_p95": entry["sigma"]["p95"],
           "seen": float(seen.mean()), "verdict": verdict["status"], "map_verdicts": verdict.get("maps", {})}
    if entry["written"]:
        fitted = srgb_to_linear(np.asarray(Image.open(out / "swatch_base_color.png"), float) / 255)
        row["psnr_db"] = _psnr((fitted - srgb_to_linear(make(map_px)))[seen])
    rough = report["maps"].get("roughness")
    if rough:
        row["roughness_map"] = rough
        if rough.get("written"):
            fitted = np.asarray(Image.open(out / "swatch_roughness.png"), float) / 255
            truth = np.asarray(Image.open(folder / "truth_rough.png"), float) / 255 if keys.get("roughness_map") else keys["roughness"]
            row["roughness_psnr_db"] = _psnr((fitted - truth)[seen])
    row["files"] = (folder, out)
    return row


def save_strip(panels: list, path: Path, height: int = 256, gap: int = 4) -> None:
    """``panels`` (PIL images) side by side, each scaled to ``height`` px, ``gap`` px of white between."""
    panels = [p.resize((round(p.width * height / p.height), height)) for p in panels]
    sheet = Image.new("RGB", (sum(p.width for p in panels) + gap * (len(panels) - 1), height), "white")
    x = 0
    for p in panels:
        sheet.paste(p, (x, 0))
        x += p.width + gap
    sheet.save(path)


def picture(row: dict, path: Path) -> None:
    """The report's picture of the first photo (photo | fitted render with the maps | residual), then the base
    colour map | its uncertainty and, with a roughness map, the map | its uncertainty."""
    _, out = row["files"]
    panels = [Image.open(out / "swatch_light_0.png").convert("RGB")]
    for name in ("swatch_base_color.png", "swatch_base_color_sigma.png", "swatch_roughness.png", "swatch_roughness_sigma.png"):
        if (out / name).exists():
            panels.append(Image.open(out / name).convert("RGB"))
    save_strip(panels, path)


def _table(rows: list[dict]) -> list[str]:
    lines = ["| case | maps | map PSNR dB | roughness map PSNR dB | roughness (truth) | sheen | sigma median / p95 (sRGB) | seen "
             "| verdict (maps) | maps s (CPU) | wall s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        psnr = f"{r['psnr_db']:.1f}" if "psnr_db" in r else "not written"
        rough = r.get("roughness_map")
        rpsnr = "-" if not rough else f"{r['roughness_psnr_db']:.1f}" if "roughness_psnr_db" in r else "not written"
        sheen = "-" if r["sheen"] is None else f"{r['sheen']:.2f}"
        maps = ", ".join(f"{k} {v['status']}" for k, v in r["map_verdicts"].items()) or "-"
        cpu = "" if r.get("maps_cpu_s") is None else f" ({r['maps_cpu_s']:.1f})"
        lines.append(f"| {r['case']} | {'+'.join(k for k in ('base_color', 'roughness') if k == 'base_color' or rough)} | {psnr} | "
                     f"{rpsnr} | {r['roughness']:.3f} ({r['roughness_truth']}) | {sheen} | {r['sigma_median']:.4f} / "
                     f"{r['sigma_p95']:.4f} | {r['seen']:.3f} | {r['verdict']} ({maps}) | {r['maps_s']:.1f}{cpu} | {r['wall_s']:.1f} |")
    return lines


def speed(against: str, repeats: int) -> list[str]:
    """The 512 px case fitted by this checkout and by revision ``against``
    (``git archive`` into a temporary folder, on PYTHONPATH), alternately, on
    the same photos: markdown lines."""
    from omats_fit.common.color import srgb_to_linear

    name, make, map_px, maps = SPEED_CASE.name, SPEED_CASE.make, SPEED_CASE.map_px, SPEED_CASE.maps
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        old = tmp / "old"
        old.mkdir()
        archive = subprocess.run(["git", "-C", str(HERE.parent), "archive", against], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(old)], input=archive, check=True)
        make_photos(SPEED_CASE, tmp / "photos")
        truth = srgb_to_linear(make(map_px))
        for i in range(repeats):
            for label, code in ((against, old), ("this checkout", None)):
                out = tmp / f"fit_{i}_{'old' if code else 'new'}"
                report, wall, cpu, _ = fit(tmp / "photos", out, maps, map_px, code)
                seen = np.asarray(Image.open(out / "swatch_coverage.png")) == 255
                fitted = srgb_to_linear(np.asarray(Image.open(out / "swatch_base_color.png"), float) / 255)
                row = (label, report["maps"]["time_s"], report["maps"].get("cpu_s"), wall, cpu, _psnr((fitted - truth)[seen]),
                       os.getloadavg()[0])
                print(row, flush=True)
                rows.append(row)
    lines = [f"`python -m benchmarks.maps --speed --against {against}`: {name}, {map_px} x {map_px} map; the map stage's wall "
             "time (report `maps.time_s`) and CPU time (`maps.cpu_s`, core-seconds; `-` where that revision did not report "
             "it), the command's wall and CPU time (start-up and uniform fit included), the map's PSNR on texels seen "
             "unclipped, and the machine's 1-minute load average after the run (2 cores, shared).", "",
             "| code | maps s | maps CPU s | command wall s | command CPU s | PSNR dB | load |", "|---|---|---|---|---|---|---|"]
    for label, maps_s, maps_cpu, wall, cpu, psnr, load in rows:
        lines.append(f"| {label} | {maps_s:.1f} | {'-' if maps_cpu is None else f'{maps_cpu:.1f}'} | {wall:.1f} | {cpu:.1f} | "
                     f"{psnr:.1f} | {load:.1f} |")
    return lines


SPEED_MARK = "## Speed"
#: The cases' table lies between these lines of results_maps.md; a partial rerun replaces its rows only.
TABLE_START, TABLE_END = "<!-- cases table: python -m benchmarks.maps -->", "<!-- end of cases table -->"


def merge_rows(old: list[str], new: list[str]) -> list[str]:
    """The table ``old`` (markdown lines, header first) with the rows of
    ``new`` put in place of those of the same case (first column), in
    :data:`CASES`' order; rows of other cases kept."""
    def case(line: str) -> str:
        return line.split("|")[1].strip()

    header = new[:2]
    rows = {case(line): line for line in old[2:] if line.startswith("|")}
    rows.update({case(line): line for line in new[2:]})
    order = [c.name for c in CASES]
    return header + sorted(rows.values(), key=lambda line: order.index(case(line)) if case(line) in order else len(order))


def _write(results: list[str] | None = None, speed_lines: list[str] | None = None, path: Path | None = None) -> None:
    """results_maps.md (or ``path``): the cases' table (its rerun rows) and the speed section; the rest of the file kept."""
    path = path or HERE / "results_maps.md"
    text = path.read_text() if path.exists() else ""
    if results:
        if TABLE_START in text:
            before, _, rest = text.partition(TABLE_START)
            table, _, after = rest.partition(TABLE_END)
            lines = merge_rows([line for line in table.strip().splitlines()], results)
        else:
            before, lines, after = "", results, "\n\n" + text
        text = before + TABLE_START + "\n" + "\n".join(lines) + "\n" + TABLE_END + after
    if speed_lines:
        cases, _, _ = text.partition(SPEED_MARK)
        text = cases.rstrip("\n") + "\n\n" + SPEED_MARK + "\n\n" + "\n".join(speed_lines) + "\n"
    path.write_text(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", action="store_true", help="only the 512 px case, this checkout against --against")
    parser.add_argument("--against", default="30bfbed", help="the revision to compare with (default: the first slice of maps)")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--cases", help="comma-separated indices into CASES (default: all)")
    parser.add_argument("--work", type=Path, help="keep each case's photos and fit in WORK/INDEX (default: a temporary folder)")
    args = parser.parse_args()
    if args.speed:
        _write(speed_lines=speed(args.against, args.repeats))
        return
    rows = []
    chosen = [int(i) for i in args.cases.split(",")] if args.cases else range(len(CASES))
    with tempfile.TemporaryDirectory() as tmp:
        for i in chosen:
            row = run_case(CASES[i], (args.work or Path(tmp)) / str(i))
            print({k: v for k, v in row.items() if k != "files"}, flush=True)
            picture(row, HERE / "plots" / f"maps_{CASES[i].slug}.png")
            rows.append(row)
            _write(results=_table(rows))  # each case as it ends: a run stopped for time keeps what it measured


if __name__ == "__main__":
    main()
