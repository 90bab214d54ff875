"""Validate the renderer mappings before trusting any fit: a white diffuse, a
rough metal and a mirror-like metal in every rig, each independent render
against ``omats-fit render --renderer path --spp 1024`` of the same truth
(4 x 4 block relative RMS over the sphere; measure.py).

    python -m benchmarks.independent.validate [--renderer cycles,mitsuba] [--rig ...]

Renders the three materials (render.py) if missing; prints a table and writes
``out/validation.json``. A unit or orientation error (point-light power,
environment map layout, camera fov axis) shows as tens of percent.
"""

from __future__ import annotations

import argparse
import json

from . import jobs, render
from .materials import select
from .measure import block_rms, omats_render, targets

VALIDATION = "white_matte_paint,rough_steel,chrome"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--renderer", default="cycles,mitsuba")
    ap.add_argument("--rig", default=",".join(jobs.RIGS))
    ap.add_argument("--spp", type=int, default=1024, help="omats-fit's path tracer (default 1024)")
    args = ap.parse_args(argv)
    rigs, rows = args.rig.split(","), []
    render.main(["--renderer", args.renderer, "--rig", args.rig, "--materials", VALIDATION])
    for rig in rigs:
        for t in select(VALIDATION):
            for renderer in args.renderer.split(","):
                case = jobs.case_dir(renderer, rig, t.name)
                reference = case / f"omats_path_{args.spp}.exr"
                if not reference.is_file():
                    omats_render(case / "truth.mat", case / "exr", reference, spp=args.spp)
                target = targets(case / "exr")[0]
                rms = block_rms(render.read_exr(case / "render.exr"), render.read_exr(reference), target)
                rows.append({"renderer": renderer, "rig": rig, "material": t.name, "block_rms": rms})
                print(f"{renderer:8s} {rig:13s} {t.name:18s} {rms:7.2%}", flush=True)
    (jobs.OUT / "validation.json").write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
