"""Deferred shading against path tracing, and against the fit before deferred
shading (issue 7's targets), measured side by side in one run.

    .venv/bin/python -m benchmarks.deferred_vs_path [--baseline COMMIT] [--baseline-python PATH] [--repeats N]
        [--stereo-repeats N] [--fits deferred,path,baseline] [--stereo-fits deferred,baseline]

Two captures: the standard case (the bundled red lacquer: 128 x 128, three
point lights, one photo, 5 free parameters) and a synthetic photometric-stereo
set (48 linear 16-bit photos of 176 x 176, one directional light each, a
sphere under an orthographic camera; 3 free parameters and a coat). Each is
fitted by today's command with deferred shading (the default), by today's
command with ``--renderer path``, and by
the command as it was at ``--baseline`` (a git worktree, run with this venv,
or with ``--baseline-python``: an interpreter whose libraries were those of
that day), every run a fresh process. Reported: the fit's own time (the report's
``time_s``), the whole command's wall time, and the largest parameter error
against the truth (sRGB colours, as written). Results go to
``benchmarks/results_deferred.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable
FIVE = "base_color,metallic,roughness,clearcoat,clearcoat_roughness"
#: The photometric-stereo truth.
PS_TRUTH = "type common\ndif 0.6 0.45 0.3\nmetallic 0\nroughness 0.35\nclearcoat 0.6\nclearcoat_roughness 0.1\n"
#: Time limit for the baseline on the 48-photo set: it did not finish in 25 minutes.
BASELINE_LIMIT = 180


def photometric_stereo(directory: Path, n: int = 48) -> Path:
    """A capture of ``n`` photos rendered by the path tracer (32 spp)."""
    rng = np.random.default_rng(0)
    lines = [
        '[sample]\nshape = "sphere"\nradius = 1.0\n',
        '[camera]\ntype = "orthographic"\nposition = [0.0, -5.0, 0.0]\ntarget = [0.0, 0.0, 0.0]\n'
        "up = [0.0, 0.0, 1.0]\nhalf_width = 1.1\nwidth = 176\nheight = 176\n",
    ]
    for i in range(n):
        th, ph = np.arccos(rng.uniform(0.3, 1.0)), rng.uniform(0, 2 * np.pi)
        v = np.array([np.sin(th) * np.cos(ph), -np.cos(th), np.sin(th) * np.sin(ph)])
        lines.append(
            f'[[photo]]\nfile = "p{i:02d}.png"\nencoding = "linear"\n[[photo.light]]\ntype = "directional"\n'
            f"direction = [{-v[0]:.4f}, {-v[1]:.4f}, {-v[2]:.4f}]\nirradiance = [2.0, 2.0, 2.0]\n"
        )
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "capture.toml").write_text("\n".join(lines))
    (directory / "truth.mat").write_text(PS_TRUTH)
    subprocess.run(
        [PYTHON, "-m", "omats_fit.cli", "render", str(directory / "truth.mat"), "--capture", str(directory),
         "--out", f"{directory}/", "--spp", "32"], check=True, cwd=ROOT, capture_output=True,
    )
    return directory


def _truth(capture: Path) -> dict:
    sys.path.insert(0, str(ROOT))
    from omats_fit import read_material

    m = read_material(capture / "truth.mat")
    return {n: m.value(n) for n in ("base_color", "metallic", "roughness", "clearcoat", "clearcoat_roughness")}


def _error(truth: dict, material: dict) -> float:
    errors = [np.max(np.abs(np.subtract(material[k], v))) for k, v in truth.items() if k in material]
    return float(max(errors)) if errors else float("nan")


def run_fit(capture: Path, out: Path, *, source: Path, renderer: str | None, fit: str, limit: int | None, python: str = PYTHON) -> dict:
    """One fit in a fresh process, the command as ``omats-fit`` runs it (``python -m
    omats_fit``: the program, with its settings for a whole process, which
    ``main(argv)`` called from a script leaves alone): the report, and the
    command's wall time."""
    args = ["-m", "omats_fit", str(capture), "--out", str(out / "fit.mat"), "--report", str(out / "fit.json"), "--quiet", "--fit", fit]
    if limit is not None:
        args += ["--time-limit", str(limit)]
    if renderer is not None:
        args += ["--renderer", renderer]
    env = {**os.environ, "PYTHONPATH": str(source)}
    t0 = time.perf_counter()
    subprocess.run([python, *args], cwd=source, env=env, capture_output=True)
    wall = time.perf_counter() - t0
    report = json.loads((out / "fit.json").read_text())
    return {"fit_s": report["time_s"], "wall_s": wall, "material": report["material"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="be7d260", help="commit of the fit before deferred shading")
    parser.add_argument("--baseline-python", default=PYTHON, help="the interpreter for the baseline's fits (default: this venv's)")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each fit of the lacquer")
    parser.add_argument("--stereo-repeats", type=int, default=1, help="runs of each fit of the 48-photo set (13 s or more each; 0: none)")
    parser.add_argument("--fits", default="deferred,path,baseline", help="which fits to run (the path tracer's take tens of minutes)")
    parser.add_argument("--stereo-fits", default=None, help="which fits to run on the 48-photo set (default: --fits)")
    parser.add_argument("--time-limits", default="2,5", help="--time-limit values also run on the 48-photo set (comma-separated)")
    args = parser.parse_args(argv)
    chosen = set(args.fits.split(","))
    chosen_stereo = set((args.stereo_fits or args.fits).split(","))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        old = tmp / "baseline"
        subprocess.run(["git", "worktree", "add", "--detach", str(old), args.baseline], cwd=ROOT, check=True, capture_output=True)
        try:
            stereo = photometric_stereo(tmp / "ps")
            # (case, capture, --fit, repeats, limit of the slow fits, limit of every fit)
            cases = [
                ("standard (lacquer, 128 px, 3 point lights, 1 photo)", ROOT / "examples" / "red_lacquer", FIVE, args.repeats, None, None),
                ("photometric stereo (48 photos, 176 px, 1 directional light each)", stereo, FIVE, args.stereo_repeats, BASELINE_LIMIT, None),
            ] + [
                (f"photometric stereo, --time-limit {limit:g}", stereo, FIVE, args.stereo_repeats, limit, limit)
                for limit in (float(v) for v in args.time_limits.split(",") if v)
            ]
            rows = []
            for name, capture, fit, repeats, limit, every_limit in cases:
                if repeats == 0:  # --stereo-repeats 0: the lacquer alone
                    continue
                truth = _truth(capture)
                baseline = f"at {args.baseline}" + (f" ({args.baseline_python})" if args.baseline_python != PYTHON else "")
                fits = [
                    ("deferred", "deferred (today)", ROOT, None, every_limit, PYTHON),
                    ("path", "path tracer (today's fit)", ROOT, "path", limit, PYTHON),
                    ("baseline", baseline, old, None, limit, args.baseline_python),
                ]
                fits = [f for f in fits if f[0] in (chosen_stereo if capture == stereo else chosen)]
                runs = {key: [] for key, *_ in fits}
                for k in range(repeats):  # interleaved: a change in the machine's load falls on every fit alike
                    for key, label, source, renderer, case_limit, python in fits:
                        out = tmp / f"out_{len(rows)}_{key}_{k}"
                        out.mkdir()
                        runs[key].append(run_fit(capture, out, source=source, renderer=renderer, fit=fit, limit=case_limit, python=python))
                        print(name, label, runs[key][-1]["fit_s"], file=sys.stderr)
                for key, label, source, renderer, case_limit, python in fits:
                    rows.append({
                        "case": name, "renderer": label + (f", --time-limit {case_limit}" if case_limit else ""),
                        "fit_s": statistics.median(r["fit_s"] for r in runs[key]),
                        "wall_s": statistics.median(r["wall_s"] for r in runs[key]),
                        "error": max(_error(truth, r["material"]) for r in runs[key]),
                        "n": repeats,
                    })
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(old)], cwd=ROOT, capture_output=True)
    lines = [
        "# Deferred shading against path tracing",
        "",
        "`.venv/bin/python -m benchmarks.deferred_vs_path` (this machine: 2 shared cores; medians of `n` fresh",
        "processes, side by side in one run, the fits of a case interleaved). `fit s`: the fit's own time (report `time_s`); `command s`: the",
        "whole command, imports and report included; `error`: the largest parameter error against the truth",
        "(sRGB colours as written).",
        "",
        "| case | fit | n | fit s | command s | error | fit time vs deferred |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        base = next(r for r in rows if r["case"] == row["case"])
        lines.append(
            f"| {row['case']} | {row['renderer']} | {row['n']} | {row['fit_s']:.2f} | {row['wall_s']:.1f} | "
            f"{row['error']:.4f} | {row['fit_s'] / base['fit_s']:.1f}x |"
        )
    (ROOT / "benchmarks" / "results_deferred.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
