"""The maps benchmark's swatches rendered by an independent renderer, Blender
Cycles, and fitted with ``omats-fit --maps`` (issue 23, item 6).

    python -m benchmarks.maps_cycles [--cases 0,3] [--check] [--spp 512] [--env-spp 1024]

Each case of ``benchmarks/maps.py`` (its truth texture, ``.mat``, camera,
lights or studio environment, photo and map size) is drawn by Cycles
(``benchmarks/cycles_swatch.py`` in the independent benchmark's Blender
environment, ``benchmarks/independent/setup_blender.sh``) instead of omats-fit's
path tracer: a plane with a Principled BSDF whose base colour (and the
laminate's roughness) are image textures laid on by omats-fit's own plane
mapping. The photos are written as the maps benchmark's captures (EXR, or
clipped 8-bit sRGB PNG from the same EXR), fitted by ``maps.fit`` and scored
by ``maps.score``; the table goes to ``benchmarks/results_maps_cycles.md``, with a
column for how far Cycles' photos are from ``omats-fit render --renderer
path`` of the same truth (4 x 4 block relative RMS, ``independent.measure``).

``--check`` renders uniform swatches (no maps) in both renderers first: the
units, camera, lights and environment (see the results file).

Renders, captures and fits stay under ``benchmarks/out/maps_cycles/``
(gitignored); a scene's Cycles photos are reused when they exist
(``--force`` renders again).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

from benchmarks import maps
from benchmarks.independent import envmaps
from benchmarks.independent.measure import block_rms, targets
from benchmarks.independent.render import BPY_PYTHON, read_exr, write_exr, write_png

HERE = Path(__file__).resolve().parent
OUT = HERE / "out" / "maps_cycles"
RESULTS = HERE / "results_maps_cycles.md"
SCENE_SCRIPT = HERE / "cycles_swatch.py"
#: Every case but the 512 px speed case (its time is the product's, not the renderer's).
DEFAULT_CASES = (0, 1, 2, 3, 4, 6, 7, 8)
#: Samples per pixel: under one point light only the pixel's area is sampled (the light is exact);
#: under the studio map 1024 is what the maps benchmark's own photos use.
POINT_SPP, ENV_SPP = 512, 1024
#: omats-fit's path tracer for the reference renders, as the maps benchmark's photos.
OMATS_POINT_SPP, OMATS_ENV_SPP = 64, 1024
CHECK_SECTION = "## Mapping check"


def scene_name(case: maps.Case) -> str:
    """The scene a case photographs: EXR and PNG cases of one scene share its renders."""
    return case.slug.removesuffix("_png")


def has_environment(case: maps.Case) -> bool:
    return case.environment is not None


# --- the Cycles jobs --------------------------------------------------------------------------------------------


def plane_geometry(sample) -> tuple[list, list]:
    """The swatch's four world corners (counter-clockwise about its normal) and their
    OMATS texture coordinates, as omats-fit's rectangle and plane mapping place them."""
    from omats_fit.forward.scene import SAMPLE_ID, sample_shapes
    from omats_fit.maps.mapping import plane_mapping

    to_world = np.asarray(sample_shapes(sample, {})[SAMPLE_ID]["to_world"].matrix, float)
    local = np.array([[-1, -1, 0, 1], [1, -1, 0, 1], [1, 1, 0, 1], [-1, 1, 0, 1]], float)
    corners = (local @ to_world.T)[:, :3]
    return corners.tolist(), plane_mapping(sample).uv(corners).tolist()


def camera_job(camera) -> dict:
    return {"position": list(camera.position), "target": list(camera.target), "up": list(camera.up), "fov": camera.fov,
            "fov_axis": camera.fov_axis, "width": camera.width, "height": camera.height}


def light_job(light, folder: Path, scene: Path) -> dict:
    if light.type == "point":
        return {"type": "point", "position": list(light.position), "intensity": list(light.intensity)}
    if light.type == "envmap":
        # Mitsuba and Blender lay an equirectangular map's rows out differently: envmaps.py says how, and resamples it.
        file = envmaps.for_cycles((folder / light.file).resolve(), scene)
        return {"type": "envmap", "file": str(file), "scale": light.scale,
                "to_world": [list(row) for row in light.to_world] if light.to_world else None}
    raise ValueError(f"maps_cycles: light type {light.type!r} is not mapped to Cycles")


def _linear(srgb) -> list[float]:
    from omats_fit.common.color import srgb_to_linear

    return [float(v) for v in srgb_to_linear(np.asarray(srgb, float))]


def principled_inputs(truth: Path, scene: Path) -> dict:
    """Principled BSDF inputs (``cycles_render.principled_material``'s dict) of the truth ``.mat``, its maps
    as image textures (read as omats-fit reads them). The base colour map is handed over decoded to linear
    floats (EXR, in ``scene``), so that both renderers interpolate linear texels."""
    from omats_fit.common.color import srgb_to_linear
    from omats_fit.mat.matfile import read_material

    m = read_material(truth)
    p = {"base_color": _linear(m.value("base_color")), "metallic": m.value("metallic"), "roughness": m.value("roughness"),
         "clearcoat": m.value("clearcoat"), "clearcoat_roughness": m.value("clearcoat_roughness"), "sheen": m.value("sheen"),
         "sheen_roughness": m.value("sheen_roughness"), "sheen_color": _linear(m.value("sheen_color"))}
    if m.base_color_map:
        texels = srgb_to_linear(np.asarray(Image.open(_image(truth, m.base_color_map)).convert("RGB"), float) / 255)
        write_exr(texels.astype(np.float32), scene / "base_color.exr")
        p["base_color_image"] = str(scene / "base_color.exr")
    if m.roughness_map:
        p["roughness_image"] = str(_image(truth, m.roughness_map))  # 8-bit perceptual roughness, read as data
    return p


def _image(truth: Path, texture) -> Path:
    return truth.parent / f"{texture.file_names[0]}.{texture.file_types[0]}"


def cycles_jobs(folder: Path, scene: Path, spp: int) -> list[dict]:
    """One job per photo of the capture in ``folder`` (truth.mat beside it), rendering to ``scene/PHOTO.exr``."""
    from omats_fit.capture.capture_file import load_capture

    capture = load_capture(folder, photos_must_exist=False)
    corners, uv = plane_geometry(capture.sample)
    material = principled_inputs(folder / "truth.mat", scene)
    return [{"camera": camera_job(photo.camera), "plane": {"corners": corners, "uv": uv}, "material": material,
             "lights": [light_job(light, folder, scene) for light in photo.lights], "spp": spp, "threads": 2,
             "seed": zlib.crc32(f"{scene.name}/{photo.file.stem}".encode()) % 2**31,
             "out": str(scene / f"{photo.file.stem}.exr")} for photo in capture.photos]


def render_cycles(jobs: list[dict]) -> None:
    """The jobs whose EXR is not there yet, in Blender (a run stopped half-way resumes)."""
    jobs = [j for j in jobs if not Path(j["out"]).is_file()]
    if not jobs:
        return
    if not BPY_PYTHON.is_file():
        raise SystemExit(f"{BPY_PYTHON}: missing; run benchmarks/independent/setup_blender.sh")
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(jobs, f)
    try:
        run = subprocess.run([str(BPY_PYTHON), str(SCENE_SCRIPT), f.name], capture_output=True, text=True)
    finally:
        Path(f.name).unlink()
    missing = [j["out"] for j in jobs if not Path(j["out"]).is_file()]
    if run.returncode or missing:
        raise RuntimeError(f"cycles_swatch failed ({run.returncode}; missing {missing}): {run.stderr[-2000:]}")
    print(run.stdout.strip(), flush=True)


# --- captures, references, scores -------------------------------------------------------------------------------


def lay_out_photos(folder: Path, scene: Path, suffix: str) -> None:
    """The scene's Cycles EXRs as the capture's photos (``light_I.SUFFIX``): EXR as rendered, PNG clipped 8-bit sRGB."""
    for exr in sorted(scene.glob("light_*.exr")):
        image = read_exr(exr)
        write_exr(image, folder / exr.name) if suffix == "exr" else write_png(image, folder / f"{exr.stem}.png")


def omats_reference(folder: Path, out: Path, spp: int) -> Path:
    """``omats-fit render truth.mat --renderer path`` into ``out/`` as EXRs (the photos' names), for the comparison."""
    capture = folder / "exr_reference"
    if not capture.exists():
        capture.mkdir()
        text = (folder / "capture.toml").read_text().replace(".png\"", ".exr\"")
        (capture / "capture.toml").write_text(text)
        for extra in folder.glob("*.exr"):
            if not extra.name.startswith("light_"):
                shutil.copy(extra, capture / extra.name)  # the environment map
    out.mkdir(parents=True, exist_ok=True)
    subprocess.run([*maps.CLI, "render", str(folder / "truth.mat"), "--capture", str(capture), "--out", f"{out}/",
                    "--spp", str(spp), "--renderer", "path", "--seed", "7"], check=True, capture_output=True)
    return capture


def compare(scene: Path, reference: Path, capture: Path) -> list[float]:
    """Per photo, the 4 x 4 block relative RMS of Cycles' EXR (in ``scene``) against omats-fit's (in ``reference``)."""
    for exr in scene.glob("light_*.exr"):  # targets() reads the capture's photos
        shutil.copy(exr, capture / exr.name)
    return [block_rms(read_exr(scene / f"{t.name}.exr"), read_exr(reference / f"{t.name}.exr"), t) for t in targets(capture)]


def side_by_side(scene: Path, reference: Path, path: Path, photo: str = "light_0") -> None:
    """Cycles | omats-fit's path tracer, one photo, clipped sRGB."""
    from omats_fit.common.color import linear_to_srgb

    images = [read_exr(d / f"{photo}.exr") for d in (scene, reference)]
    tiles = [np.round(np.clip(linear_to_srgb(np.clip(i, 0, 1)), 0, 1) * 255).astype(np.uint8) for i in images]
    Image.fromarray(np.concatenate([tiles[0], np.full((tiles[0].shape[0], 4, 3), 255, np.uint8), tiles[1]], axis=1)).save(path)


def render_scene(case: maps.Case, spp: int, force: bool) -> tuple[Path, list[float]]:
    """The case's scene in Cycles (reused if rendered) and its block RMS against omats-fit's path tracer:
    ``(scene folder, per-photo block RMS)``. The scene folder holds its own capture (``truth/``)."""
    scene = OUT / "scenes" / scene_name(case)
    truth = scene / "truth"
    if force and scene.exists():
        shutil.rmtree(scene)
    if not truth.exists():
        maps.write_case(case._replace(suffix="exr"), truth)
    render_cycles(cycles_jobs(truth, scene, spp))
    reference = scene / "omats_path"
    if not (reference / "light_0.exr").exists():
        omats_reference(truth, reference, OMATS_ENV_SPP if has_environment(case) else OMATS_POINT_SPP)
    rms = compare(scene, reference, truth / "exr_reference")
    side_by_side(scene, reference, scene / "cycles_vs_omats.png")
    return scene, rms


def run_case(case: maps.Case, work: Path, spp: int, force: bool) -> dict:
    """Render (or reuse) the scene, lay out the case's capture from its Cycles photos, fit and score it."""
    scene, rms = render_scene(case, spp, force)
    folder, out = work / "photos", work / "fit"
    if work.exists():
        shutil.rmtree(work)
    maps.write_case(case, folder)
    lay_out_photos(folder, scene, case.suffix)
    row = maps.score(case, folder, out, *maps.fit(folder, out, case.maps, case.map_px))
    row["block_rms"] = rms
    return row


# --- the results file -------------------------------------------------------------------------------------------


def table(rows: list[dict]) -> list[str]:
    """The maps benchmark's table with one more column: Cycles against omats-fit's path tracer on the truth."""
    lines = maps._table(rows)
    lines[0] += " Cycles vs omats-fit, block RMS (median / max over photos) |"
    lines[1] += "---|"
    for k, r in enumerate(rows, start=2):
        lines[k] += f" {np.median(r['block_rms']):.2%} / {max(r['block_rms']):.2%} |"
    return lines


def write_check(lines: list[str]) -> None:
    """The check's section of the results file (replaced; the rest kept)."""
    text = RESULTS.read_text() if RESULTS.exists() else ""
    before, _, rest = text.partition(CHECK_SECTION)
    after = rest[rest.index("\n## "):] if "\n## " in rest else ""
    RESULTS.write_text(before.rstrip("\n") + ("\n\n" if before.strip() else "") + CHECK_SECTION + "\n\n" + "\n".join(lines) + "\n" + after)


#: Uniform swatches (no maps) for the mapping check: the wood rig's four lights, the fabric's sheen, the studio map.
CHECKS = [("uniform wood, four point lights", 0), ("uniform fabric with sheen, four point lights", 2),
          ("uniform wood, studio environment", 7)]


def check(spp: int, env_spp: int, force: bool) -> list[str]:
    """Uniform swatches in Cycles and omats-fit's path tracer: markdown lines (a table)."""
    lines = ["| swatch | photos | Cycles spp | block RMS per photo | Cycles / omats-fit mean over the swatch |", "|---|---|---|---|---|"]
    for label, index in CHECKS:
        case = maps.CASES[index]
        uniform = case._replace(slug=f"uniform_{scene_name(case)}")
        scene = OUT / "scenes" / uniform.slug
        if force and scene.exists():
            shutil.rmtree(scene)
        truth = scene / "truth"
        if not truth.exists():
            maps.write_case(uniform._replace(suffix="exr"), truth)
            mat = truth / "truth.mat"
            mat.write_text("".join(line + "\n" for line in mat.read_text().splitlines() if not line.startswith("tex ")))
        samples = env_spp if has_environment(case) else spp
        render_cycles(cycles_jobs(truth, scene, samples))
        reference = scene / "omats_path"
        if not (reference / "light_0.exr").exists():
            omats_reference(truth, reference, OMATS_ENV_SPP if has_environment(case) else OMATS_POINT_SPP)
        rms = compare(scene, reference, truth / "exr_reference")
        ratio = mean_ratio(scene, reference, truth / "exr_reference")
        side_by_side(scene, reference, scene / "cycles_vs_omats.png")
        lines.append(f"| {label} | {len(rms)} | {samples} | {', '.join(f'{v:.2%}' for v in rms)} | "
                     f"{', '.join(f'{v:.3f}' for v in ratio)} |")
        print(lines[-1], flush=True)
    return lines


def mean_ratio(scene: Path, reference: Path, capture: Path) -> list[float]:
    """Per photo, Cycles' mean over the swatch (all channels) over omats-fit's."""
    ratios = []
    for t in targets(capture):
        x, y, w, h = t.view.crop
        inside = t.weight > 0
        a, b = (read_exr(d / f"{t.name}.exr")[y : y + h, x : x + w] for d in (scene, reference))
        ratios.append(float(a[inside].mean() / b[inside].mean()))
    return ratios


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", help=f"comma-separated indices into benchmarks.maps.CASES (default: {DEFAULT_CASES})")
    parser.add_argument("--check", action="store_true", help="only the mapping check (uniform swatches)")
    parser.add_argument("--spp", type=int, default=POINT_SPP, help="Cycles' samples per pixel under point lights")
    parser.add_argument("--env-spp", type=int, default=ENV_SPP, help="... under the studio environment")
    parser.add_argument("--force", action="store_true", help="render again what exists")
    args = parser.parse_args()
    from omats_fit import forward

    forward.use_variant()
    if args.check:
        write_check(check(args.spp, args.env_spp, args.force))
        return
    rows = []
    for i in [int(i) for i in args.cases.split(",")] if args.cases else DEFAULT_CASES:
        case = maps.CASES[i]
        row = run_case(case, OUT / "cases" / str(i), args.env_spp if has_environment(case) else args.spp, args.force)
        print({k: v for k, v in row.items() if k != "files"}, flush=True)
        maps.picture(row, OUT / f"maps_cycles_{case.slug}.png")
        rows.append(row)
        maps._write(results=table(rows), path=RESULTS)  # each case as it ends: a run stopped for time keeps what it measured


if __name__ == "__main__":
    main()
