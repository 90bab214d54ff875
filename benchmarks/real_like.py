"""Real-like photos against synthetic ones: solver steps and time (issue 20, part 5).

    .venv/bin/python -m benchmarks.real_like [--repeats N] [--baseline COMMIT] [--resolution PX]

Two 48-photo photometric-stereo sets of one sphere (176 px, one directional
light each, an unknown exposure gain, 16-bit linear PNG), path-traced by
omats-fit at 32 spp:

* *synthetic*: a uniform lacquer, which the OMATS2 model explains exactly;
* *real-like*: the bundled painted wood (``examples/materials/painted_wood.mat``:
  an oak veneer texture, a roughness map and a normal map), which no uniform
  material explains: every uniform fit leaves a residual of tens of percent,
  as on real photographs of a non-uniform object.

Each set is fitted with the default command (lobes chosen, no ``--fit``) in
fresh processes, interleaved, by this checkout and, with ``--baseline
COMMIT``, by that commit's code (a temporary git worktree) on the same
photos; the table gives the medians of the report's ``steps`` and
``time_s``, the verdict, and the command's wall time. ``--resolution``: the
fits' ``--resolution`` (default: the command's own). Writes
``benchmarks/results_real_like.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import deferred_vs_path as dvp

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results_real_like.md"
TEXTURES = ("oak_veneer.jpg", "oak_roughness.png", "oak_normal.png")


def make_set(directory: Path, truth: str, textures: tuple[str, ...] = ()) -> Path:
    """A 48-photo set of ``truth`` (a .mat text), its photos' exposure unknown."""
    directory.mkdir(parents=True, exist_ok=True)
    for name in textures:
        shutil.copy(ROOT / "examples" / "materials" / name, directory / name)
    dvp.PS_TRUTH, saved = truth, dvp.PS_TRUTH
    try:
        dvp.photometric_stereo(directory)
    finally:
        dvp.PS_TRUTH = saved
    toml = directory / "capture.toml"
    toml.write_text(toml.read_text().replace('encoding = "linear"\n', 'encoding = "linear"\nexposure = "fit"\n'))
    return directory


def fit_once(capture: Path, out: Path, source: Path = ROOT, resolution: int | None = None) -> dict:
    """One fit in a fresh process, by the code in ``source``."""
    t0 = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": str(source)}
    extra = ["--resolution", str(resolution)] if resolution else []
    subprocess.run([sys.executable, "-m", "omats_fit", str(capture), "--out", str(out / "fit.mat"), "--report",
                    str(out / "fit.json"), "--quiet", *extra], cwd=source, env=env, capture_output=True)
    wall = time.perf_counter() - t0
    report = json.loads((out / "fit.json").read_text())
    phases: dict[str, int] = {}
    previous = 0
    for entry in report["trace"]:
        phases[entry["phase"]] = phases.get(entry["phase"], 0) + max(entry["step"] - previous, 0)
        previous = entry["step"]
    return {"steps": report["steps"], "time_s": report["time_s"], "wall_s": wall, "status": report["verdict"]["status"],
            "relative_rms": report["verdict"]["relative_rms"], "phases": phases, "material": report["material"],
            "gain": report.get("exposure_gain")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=1, help="fits of each set by each code (default: 1)")
    parser.add_argument("--baseline", help="also fit with this commit's code (e.g. the session's start)")
    parser.add_argument("--resolution", type=int, help="the fits' --resolution (default: the command's)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        codes = {"this checkout": ROOT}
        if args.baseline:
            codes[args.baseline] = tmp / "baseline"
            subprocess.run(["git", "worktree", "add", "--detach", str(codes[args.baseline]), args.baseline], cwd=ROOT,
                           check=True, capture_output=True)
        try:
            sets = {
                "synthetic (uniform lacquer)": make_set(tmp / "synthetic", dvp.PS_TRUTH),
                "real-like (painted wood, textured)": make_set(
                    tmp / "real", (ROOT / "examples" / "materials" / "painted_wood.mat").read_text(), TEXTURES),
            }
            runs = {(code, name): [] for code in codes for name in sets}
            for i in range(args.repeats):
                for (code, name), rs in runs.items():  # interleaved
                    out = tmp / f"out_{len(os.listdir(tmp))}"
                    out.mkdir()
                    rs.append(fit_once(sets[name], out, codes[code], args.resolution))
        finally:
            if args.baseline:
                subprocess.run(["git", "worktree", "remove", "--force", str(codes[args.baseline])], cwd=ROOT, capture_output=True)
    lines = [
        "# Real-like photos against synthetic ones",
        "",
        f"`python -m benchmarks.real_like --repeats {args.repeats}" + (f" --baseline {args.baseline}" if args.baseline else "")
        + (f" --resolution {args.resolution}" if args.resolution else "")
        + f"`; medians of {args.repeats} fresh process(es) per set and code, interleaved. 48 photos of 176 px"
        + (f" (fitted at {args.resolution} px)" if args.resolution else "") + ", one directional light each, unknown "
        "exposure gain (the synthetic set's truth: base 0.6 0.45 0.3, roughness 0.35, coat 0.6 of roughness 0.1, gain 1).",
        "",
        "| code | set | solver steps | fit s | command s | verdict | relative RMS |",
        "|---|---|---|---|---|---|---|",
    ]
    for (code, name), rs in runs.items():
        med = lambda key: statistics.median(r[key] for r in rs)  # noqa: E731
        lines.append(f"| {code} | {name} | {med('steps'):.0f} | {med('time_s'):.2f} | {med('wall_s'):.1f} | "
                     f"{', '.join(sorted({r['status'] for r in rs}))} | {med('relative_rms'):.3f} |")
    lines += ["", "Steps by phase, and the answer (first run of each):", ""]
    for (code, name), rs in runs.items():
        m = rs[0]["material"]
        answer = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {' '.join(f'{c:.3g}' for c in v)}"
                           for k, v in m.items() if isinstance(v, (float, list)))
        gain = rs[0]["gain"]
        lines.append(f"* {code}, {name}: " + ", ".join(f"{phase} {n}" for phase, n in rs[0]["phases"].items())
                     + f"; {answer}" + (f", gain {gain:.4g}" if isinstance(gain, float) else ""))
    lines.append("")
    for code in codes:
        steps = [statistics.median(r["steps"] for r in runs[(code, name)]) for name in sets]
        lines.append(f"{code}: real-like / synthetic steps **{steps[1] / max(steps[0], 1):.1f}x** (issue 20's target: at most 2x).")
    RESULTS.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
