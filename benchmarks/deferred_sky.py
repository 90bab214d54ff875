"""Deferred shading against the path tracer under a sky with a sun, a studio
environment and an area light (issue 20, part 2), before and after.

    .venv/bin/python -m benchmarks.deferred_sky [--baseline main] [--spp 4096] [--size 128]
        [--rigs sky_sun,envmap,area] [--materials mirror,...] [--fits rough_metal,polished_metal]

Nine materials (mirror to very rough metals, dielectrics white to black, a
coat, a sheen) are rendered in each rig by the path tracer at ``--spp`` (two
seeds: the second is the path tracer's own noise floor) and by deferred
shading, as the fit's solve shades (2 x 2 subpixels, the default directions
per pixel) and as ``render --renderer deferred`` draws (its default 64 spp:
8 x 8 subpixels), today's and ``--baseline``'s (a git worktree of that
commit, run with this venv). The error is the RMS over the 4 x 4 pixel
blocks wholly on the sample of each block's relative error (per channel).
Then two path-traced photos under the sky (a rough and a polished metal,
the references above) are fitted by the command with deferred shading
(today's and the baseline's) and with ``--renderer path``. The path
tracer's renders are kept in ``out/benchmarks/deferred_sky/`` (minutes
each), so a rerun renders only what changed. Results go to
``benchmarks/results_deferred_sky.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: The repository (a copy of this file run for the baseline is told it).
ROOT = Path(os.environ.get("DEFERRED_SKY_ROOT", Path(__file__).resolve().parent.parent))
CACHE = ROOT / "out" / "benchmarks" / "deferred_sky"
PYTHON = sys.executable
#: Linear colours. The lobes a material does not name are off.
MATERIALS = {
    "mirror metal (r 0.02)": dict(base_color=(0.9, 0.9, 0.9), metallic=1.0, roughness=0.02),
    "polished metal (r 0.1)": dict(base_color=(0.95, 0.7, 0.4), metallic=1.0, roughness=0.1),
    "rough metal (r 0.35)": dict(base_color=(0.9, 0.6, 0.3), metallic=1.0, roughness=0.35),
    "very rough metal (r 0.8)": dict(base_color=(0.7, 0.7, 0.75), metallic=1.0, roughness=0.8),
    "glossy white (r 0.15)": dict(base_color=(0.8, 0.8, 0.8), metallic=0.0, roughness=0.15),
    "rough dielectric (r 0.6)": dict(base_color=(0.3, 0.5, 0.7), metallic=0.0, roughness=0.6),
    "black dielectric (r 0.3)": dict(base_color=(0.02, 0.02, 0.02), metallic=0.0, roughness=0.3),
    "coated (coat 1, r 0.03)": dict(base_color=(0.6, 0.1, 0.1), metallic=0.0, roughness=0.5, clearcoat=1.0, clearcoat_roughness=0.03),
    "sheen fabric": dict(base_color=(0.3, 0.3, 0.6), metallic=0.0, roughness=0.9, sheen=1.0, sheen_color=(1.0, 1.0, 1.0), sheen_roughness=0.5),
}
OFF = dict(clearcoat=0.0, clearcoat_roughness=0.0, sheen=0.0, sheen_color=(1.0, 1.0, 1.0), sheen_roughness=0.5)
RIGS = ("sky_sun", "envmap", "area")
#: The photos fitted (materials above, under the sky).
FITS = {"rough_metal": "rough metal (r 0.35)", "polished_metal": "polished metal (r 0.1)"}
#: Deferred shading's two settings: the fit's solve, and ``render --renderer deferred`` at its default 64 spp.
SETTINGS = {"fit's solve (2 x 2)": 2, "render (8 x 8)": 8}


def rig_view(rig: str, size: int):
    """``(sample, view)``: the rig's sphere and camera at ``size`` px; ``area``
    is envmap.toml's camera under one square area light."""
    from omats_fit.forward.render import View
    from omats_fit.forward.rig import Light

    from omats_fit.capture.capture_file import load_capture

    capture = load_capture(ROOT / "configs" / "rigs" / f"{'envmap' if rig == 'area' else rig}.toml", photos_must_exist=False)
    lights = tuple(capture.lights)
    if rig == "area":
        lights = (Light("area", position=(2.5, -3.0, 2.5), target=(0.0, 0.0, 0.0), size=1.0, radiance=(12.0, 12.0, 12.0)),)
    return capture.sample, View(dataclasses.replace(capture.camera, width=size, height=size), lights)


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_")


def reference(rig: str, material: str, size: int, spp: int, seed: int) -> np.ndarray:
    """The path tracer's render, from the cache if it has it."""
    path = CACHE / f"path_{rig}_{_slug(material)}_{size}_{spp}_{seed}.npy"
    if not path.exists():
        from omats_fit.forward.render import ViewRenderer, omats2_bsdf

        sample, view = rig_view(rig, size)
        t0 = time.perf_counter()
        image = ViewRenderer(sample, [view], omats2_bsdf({**OFF, **MATERIALS[material]})).render(spp=spp, seed=seed)[0]
        print(f"  path {rig} {material} seed {seed}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, image.astype(np.float32))
    return np.load(path).astype(np.float64)


def emit_deferred(out: Path, rigs, materials, size: int) -> None:
    """Every deferred render (each setting) as ``out/<rig>_<material>_<k>.npy``,
    and each view's coverage, with the ``forward`` on ``sys.path`` (today's or
    the baseline's)."""
    from omats_fit import forward

    forward.use_variant()
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import omats2_bsdf

    out.mkdir(parents=True, exist_ok=True)
    for rig in rigs:
        sample, view = rig_view(rig, size)
        for material in materials:
            for k in SETTINGS.values():
                renderer = DeferredRenderer(sample, [view], omats2_bsdf({**OFF, **MATERIALS[material]}), subpixels=k)
                np.save(out / f"{rig}_{_slug(material)}_{k}.npy", renderer.render()[0])
                np.save(out / f"{rig}_coverage.npy", renderer.lanes[0].coverage)


def block_error(image: np.ndarray, reference: np.ndarray, coverage: np.ndarray, n: int = 4) -> float:
    """RMS over the n x n blocks wholly on the sample, and lit (above 1 % of
    the median block: an area light leaves some black), of their relative
    error (every channel)."""
    def blocks(a):
        h, w = a.shape[:2]
        return a[: h // n * n, : w // n * n].reshape(h // n, n, w // n, n, -1).mean(axis=(1, 3))

    inside = blocks(coverage[..., None] > 0.999)[..., 0] > 0.999
    a, b = blocks(image)[inside], blocks(reference)[inside]
    lit = b > 0.01 * np.median(b, axis=0)
    return float(np.sqrt(np.mean(((a[lit] - b[lit]) / b[lit]) ** 2)))


def deferred_table(args, sources: dict[str, Path], tmp: Path) -> list[str]:
    """Per rig and material: the path tracer against itself, and each
    deferred render (per source and setting) against the path tracer."""
    for rig in args.rigs:  # the path tracer's renders first (the long part): then the deferred ones are of the code at the end
        for material in args.materials:
            for seed in (0, 1):
                reference(rig, material, args.size, args.rig_spp.get(rig, args.spp), seed)
    renders = {}
    for label, source in sources.items():
        out = tmp / _slug(label)
        code = (f"import sys; sys.path.insert(0, {str(source)!r}); from benchmarks.deferred_sky import emit_deferred; "
                f"emit_deferred(__import__('pathlib').Path({str(out)!r}), {args.rigs!r}, {args.materials!r}, {args.size})")
        # This script, with the source's forward: a baseline from before this file existed imports it from here.
        env = {**os.environ, "PYTHONPATH": f"{source}{os.pathsep}{ROOT}", "DEFERRED_SKY_ROOT": str(ROOT)}
        subprocess.run([PYTHON, "-c", code.replace("from benchmarks.deferred_sky", "from deferred_sky_emit")],
                       cwd=tmp, env=env, check=True)
        renders[label] = out
    header = ["rig", "path spp", "material", "path vs itself"] + [f"{label}, {s}" for label in sources for s in SETTINGS]
    lines = ["| " + " | ".join(header) + " |", "|---|---:|---|" + "---:|" * (len(header) - 3)]
    for rig in args.rigs:
        for material in args.materials:
            spp = args.rig_spp.get(rig, args.spp)
            ref, again = (reference(rig, material, args.size, spp, seed) for seed in (0, 1))
            coverage = np.load(renders[next(iter(sources))] / f"{rig}_coverage.npy")
            cells = [f"{100 * block_error(again, ref, coverage):.2f} %"]
            for label in sources:
                for k in SETTINGS.values():
                    image = np.load(renders[label] / f"{rig}_{_slug(material)}_{k}.npy")
                    cells.append(f"{100 * block_error(image, ref, coverage):.2f} %")
            lines.append(f"| {rig} | {spp} | {material} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
    return lines


def fit_table(args, sources: dict[str, Path], tmp: Path) -> list[str]:
    """Each path-traced photo under the sky fitted by the command, with
    deferred shading (each source) and with ``--renderer path`` (today's)."""
    import OpenImageIO as oiio

    lines = ["| photo | fit | lobes | roughness | metallic | clearcoat | relative RMS | verdict | fit s |",
             "|---|---|---|---:|---:|---:|---:|---|---:|"]
    for name in args.fits:
        material = FITS[name]
        capture = tmp / f"capture_{name}"
        capture.mkdir()
        shutil.copy(ROOT / "configs" / "rigs" / "sky_sun.toml", capture / "capture.toml")
        shutil.copy(ROOT / "configs" / "rigs" / "sky_sun.exr", capture / "sky_sun.exr")
        image = reference("sky_sun", material, args.size, args.spp, 0).astype(np.float32)
        spec = oiio.ImageSpec(image.shape[1], image.shape[0], 3, oiio.FLOAT)
        output = oiio.ImageOutput.create(str(capture / "front.exr"))
        output.open(str(capture / "front.exr"), spec)
        output.write_image(image)
        output.close()
        truth = MATERIALS[material]
        lines.append(f"| {name} | truth | - | {truth['roughness']} | {truth['metallic']} | 0 | - | - | - |")
        runs = [(f"deferred ({label})", source, None) for label, source in sources.items()]
        runs.append(("path tracer (today)", ROOT, "path"))
        for label, source, renderer in runs:
            out = tmp / f"fit_{name}_{_slug(label)}"
            out.mkdir()
            command = [PYTHON, "-m", "omats_fit", str(capture), "--out", str(out / "fit.mat"), "--report", str(out / "fit.json"), "--quiet"]
            if renderer:
                command += ["--renderer", renderer]
            subprocess.run(command, cwd=source, env={**os.environ, "PYTHONPATH": str(source)}, capture_output=True)
            report = json.loads((out / "fit.json").read_text())
            m, verdict = report["material"], report["verdict"]
            lobes = ", ".join(lobe for lobe in ("clearcoat", "sheen") if m.get(lobe, 0.0) > 0.0) or "none"
            lines.append(f"| {name} | {label} | {lobes} | {m['roughness']:.3f} | {m['metallic']:.3f} | {m.get('clearcoat', 0.0):.3f} | "
                         f"{100 * verdict['relative_rms']:.2f} % | {verdict['status']} | {report['time_s']:.1f} |")
            print(lines[-1], flush=True)
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="main", help="the commit to compare with ('' for none)")
    parser.add_argument("--spp", type=int, default=4096, help="the path tracer's samples per pixel")
    parser.add_argument("--rig-spp", default="", help="spp of some rigs' path tracing instead, e.g. envmap=1024,area=1024")
    parser.add_argument("--size", type=int, default=128, help="image width and height (px)")
    parser.add_argument("--rigs", default=",".join(RIGS))
    parser.add_argument("--materials", default=None, help="comma-separated slugs of MATERIALS' names (default: all)")
    parser.add_argument("--fits", default=",".join(FITS), help="photos to fit ('' for none)")
    args = parser.parse_args(argv)
    args.rigs = [r for r in args.rigs.split(",") if r]
    args.rig_spp = {rig: int(n) for rig, n in (item.split("=") for item in args.rig_spp.split(",") if item)}
    slugs = {_slug(m): m for m in MATERIALS}
    args.materials = list(MATERIALS) if args.materials is None else [slugs[s] for s in args.materials.split(",")]
    args.fits = [f for f in args.fits.split(",") if f]
    sys.path.insert(0, str(ROOT))
    from omats_fit import forward

    forward.use_variant()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        shutil.copy(Path(__file__), tmp / "deferred_sky_emit.py")
        sources = {"today": ROOT}
        if args.baseline:
            old = tmp / "baseline"
            subprocess.run(["git", "worktree", "add", "--detach", str(old), args.baseline], cwd=ROOT, check=True, capture_output=True)
            sources[args.baseline] = old
        try:
            commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
            deferred = deferred_table(args, sources, tmp) if args.rigs and args.materials else []
            fits = fit_table(args, sources, tmp) if args.fits else []
        finally:
            if args.baseline:
                subprocess.run(["git", "worktree", "remove", "--force", str(old)], cwd=ROOT, capture_output=True)
    lines = [
        "# Deferred shading under environment and area lights",
        "",
        f"`.venv/bin/python -m benchmarks.deferred_sky --baseline {args.baseline or repr('')} --spp {args.spp} --size {args.size}"
        + (f" --rig-spp {','.join(f'{r}={n}' for r, n in args.rig_spp.items())}" if args.rig_spp else "") + "` "
        f"at `{commit}`.",
        "Error: the RMS, over the 4 x 4 pixel blocks wholly on the sphere and lit (above 1 % of the median), of each block's relative error per channel",
        "against the path tracer at `path spp` (seed 0; 'path vs itself': seed 1). Deferred shading as the fit's",
        "solve shades (2 x 2 subpixels) and as `render --renderer deferred` draws by default (8 x 8). Rigs:",
        "`configs/rigs/sky_sun.toml` (a 0.5-degree sun of 6e4 times the sky), `configs/rigs/envmap.toml` (the studio),",
        "and `area`: envmap.toml's camera under one 1 m square area light.",
        "",
        *deferred,
        "",
    ]
    if fits:
        lines += [
            f"Fits of the path tracer's photos above under the sky ({args.spp} spp, seed 0, linear EXR), every parameter",
            "free (the command's defaults); `relative RMS` is the report's `verdict.relative_rms`.",
            "",
            *fits,
            "",
        ]
    (ROOT / "benchmarks" / "results_deferred_sky.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
