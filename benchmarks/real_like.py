"""Real-like photos against synthetic ones: solver steps and time (issue 20, part 5).

    .venv/bin/python -m benchmarks.real_like [--repeats N]

Two 48-photo photometric-stereo sets of one sphere (176 px, one directional
light each, an unknown exposure gain, 16-bit linear PNG), path-traced by
omats-fit at 32 spp:

* *synthetic*: a uniform lacquer, which the OMATS2 model explains exactly;
* *real-like*: the bundled painted wood (``examples/materials/painted_wood.mat``:
  an oak veneer texture, a roughness map and a normal map), which no uniform
  material explains: every uniform fit leaves a residual of tens of percent,
  as on real photographs of a non-uniform object.

Each set is fitted with the default command (lobes chosen, no ``--fit``) in
fresh processes, interleaved; the table gives the medians of the report's
``steps`` and ``time_s``, the verdict, and the command's wall time. Writes
``benchmarks/results_real_like.md``.
"""

from __future__ import annotations

import argparse
import json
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


def fit_once(capture: Path, out: Path) -> dict:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "omats_fit", str(capture), "--out", str(out / "fit.mat"), "--report",
                    str(out / "fit.json"), "--quiet"], cwd=ROOT, capture_output=True)
    wall = time.perf_counter() - t0
    report = json.loads((out / "fit.json").read_text())
    phases: dict[str, int] = {}
    previous = 0
    for entry in report["trace"]:
        phases[entry["phase"]] = phases.get(entry["phase"], 0) + max(entry["step"] - previous, 0)
        previous = entry["step"]
    return {"steps": report["steps"], "time_s": report["time_s"], "wall_s": wall, "status": report["verdict"]["status"],
            "relative_rms": report["verdict"]["relative_rms"], "phases": phases}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=1, help="fits of each set (default: 1)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sets = {
            "synthetic (uniform lacquer)": make_set(tmp / "synthetic", dvp.PS_TRUTH),
            "real-like (painted wood, textured)": make_set(
                tmp / "real", (ROOT / "examples" / "materials" / "painted_wood.mat").read_text(), TEXTURES),
        }
        runs: dict[str, list[dict]] = {name: [] for name in sets}
        for i in range(args.repeats):
            for name, capture in sets.items():  # interleaved
                out = tmp / f"out_{i}_{len(runs[name])}_{capture.name}"
                out.mkdir()
                runs[name].append(fit_once(capture, out))
    lines = [
        "# Real-like photos against synthetic ones",
        "",
        f"`python -m benchmarks.real_like --repeats {args.repeats}`; medians of {args.repeats} fresh processes per set, "
        "interleaved. 48 photos of 176 px, one directional light each, unknown exposure gain.",
        "",
        "| set | solver steps | fit s | command s | verdict | relative RMS |",
        "|---|---|---|---|---|---|",
    ]
    for name, rs in runs.items():
        med = lambda key: statistics.median(r[key] for r in rs)  # noqa: E731
        lines.append(f"| {name} | {med('steps'):.0f} | {med('time_s'):.2f} | {med('wall_s'):.1f} | "
                     f"{', '.join(sorted({r['status'] for r in rs}))} | {med('relative_rms'):.3f} |")
    lines += ["", "Steps by phase (first run of each set):", ""]
    for name, rs in runs.items():
        lines.append(f"* {name}: " + ", ".join(f"{phase} {n}" for phase, n in rs[0]["phases"].items()))
    ratio = statistics.median(r["steps"] for r in runs["real-like (painted wood, textured)"]) / max(
        statistics.median(r["steps"] for r in runs["synthetic (uniform lacquer)"]), 1)
    lines += ["", f"Real-like / synthetic steps: **{ratio:.1f}x** (issue 20's target: at most 2x)."]
    RESULTS.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
