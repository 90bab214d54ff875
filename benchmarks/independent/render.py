"""Render the corpus with both independent renderers and lay out capture folders.

    python -m benchmarks.independent.render [--renderer cycles,mitsuba] [--rig three_points,envmap,sky_sun]
                                            [--materials NAMES|GROUPS] [--cycles-spp 256] [--mitsuba-spp 1024] [--force]

Writes, per renderer x rig x material, ``out/RENDERER/RIG/MATERIAL/``:
``render.exr`` (the renderer's linear output), ``truth.mat`` (the truth the
renderer was asked to draw, in OMATS2 terms) and two capture folders omats-fit
fits as they stand: ``exr/`` (capture.toml + front.exr, linear float) and
``png/`` (capture.toml + front.png, clipped 8-bit sRGB). Existing renders are
kept unless --force. Cycles needs ``setup_blender.sh`` first.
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

from . import jobs
from .exr import read_exr, write_exr  # noqa: F401 (the other benchmarks read and write EXRs through here)
from .materials import select, write_truth

BPY_PYTHON = jobs.HERE / ".venv-bpy" / "bin" / "python"


def seed_of(renderer: str, rig: str, material: str) -> int:
    return zlib.crc32(f"{renderer}/{rig}/{material}".encode()) % 2**31


def write_png(linear: np.ndarray, path: Path) -> None:
    """Clipped 8-bit sRGB, as a camera's JPEG-free PNG would be."""
    import OpenImageIO as oiio

    from omats_fit.common.color import linear_to_srgb

    encoded = np.round(np.clip(linear_to_srgb(np.clip(linear, 0.0, 1.0)), 0.0, 1.0) * 255).astype(np.uint8)
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(encoded.shape[1], encoded.shape[0], 3, oiio.UINT8))
    out.write_image(encoded)
    out.close()


def lay_out_captures(case: Path, rig: str) -> None:
    """The exr/ and png/ capture folders of one rendered case."""
    image = read_exr(case / "render.exr")
    for fmt in jobs.FORMATS:
        folder = case / fmt
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "capture.toml").write_text(jobs.capture_toml(rig, f"front.{fmt}"))
        write_exr(image, folder / "front.exr") if fmt == "exr" else write_png(image, folder / "front.png")


def render_all(renderer: str, rigs: list[str], materials, spp: int, force: bool) -> list[tuple[Path, str]]:
    todo, cases = [], []
    for rig in rigs:
        for t in materials:
            case = jobs.case_dir(renderer, rig, t.name)
            case.mkdir(parents=True, exist_ok=True)
            write_truth(jobs.effective_truth(t, renderer), case / "truth.mat")
            cases.append((case, rig))
            if force or not (case / "render.exr").is_file():
                todo.append(jobs.job(renderer, rig, t, spp, seed_of(renderer, rig, t.name)))
    if todo:
        with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
            json.dump(todo, f)
        if renderer == "cycles":
            if not BPY_PYTHON.is_file():
                raise SystemExit(f"{BPY_PYTHON}: missing; run benchmarks/independent/setup_blender.sh")
            command = [str(BPY_PYTHON), str(jobs.HERE / "cycles_render.py"), f.name]
        else:
            command = [sys.executable, "-m", "benchmarks.independent.mitsuba_render", f.name]
        print(f"{renderer}: {len(todo)} renders", flush=True)
        subprocess.run(command, check=False, cwd=jobs.ROOT, stderr=subprocess.DEVNULL if renderer == "cycles" else None)
    done = [(c, r) for c, r in cases if (c / "render.exr").is_file()]
    for case, rig in done:
        lay_out_captures(case, rig)
    return done


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--renderer", default="cycles,mitsuba")
    ap.add_argument("--rig", default=",".join(jobs.RIGS))
    ap.add_argument("--materials", default=None, help="comma list of names or groups (default: all)")
    ap.add_argument("--cycles-spp", type=int, default=256)
    ap.add_argument("--mitsuba-spp", type=int, default=1024)
    ap.add_argument("--force", action="store_true", help="render again what exists")
    args = ap.parse_args(argv)
    materials = select(args.materials)
    for renderer in args.renderer.split(","):
        spp = args.cycles_spp if renderer == "cycles" else args.mitsuba_spp
        done = render_all(renderer, args.rig.split(","), materials, spp, args.force)
        print(f"{renderer}: {len(done)} cases laid out under {jobs.OUT / renderer}")


if __name__ == "__main__":
    main()
