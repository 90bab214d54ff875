"""Fit benchmark: parameter error and wall time on synthetic captures with a
known truth (``truth.mat`` beside ``capture.toml``).

    .venv/bin/python benchmarks/bench_fit.py [CAPTURE_DIR ...] [--repeats N] [--solvers lm,adam]

Prints a table and writes ``benchmarks/results_fit.md``. Each repeat is a full
fit (sampler seed varied), so the spread shows both timing noise and the
sampling noise of the answer. Report medians: this machine is shared and noisy.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from omats_fit import forward  # noqa: E402
from omats_fit.capture.capture_file import load_capture  # noqa: E402
from omats_fit.fitting.types import FIT_NAMES, FitOptions  # noqa: E402
from omats_fit.fitting.common_fit import fit_capture
from omats_fit.mat.matfile import read_material  # noqa: E402


def errors(truth, values: dict) -> dict:
    """Absolute error per parameter, in the .mat's own units (max over channels)."""
    out = {}
    for name in FIT_NAMES:
        true = getattr(truth, name)
        if true is None and name in ("clearcoat", "sheen"):
            true = 0.0
        if true is None or (name not in values and name not in ("clearcoat", "sheen")):
            continue
        got = values.get(name, 0.0)
        out[name] = float(np.max(np.abs(np.subtract(got, true))))
    return out


def run(capture_dir: Path, repeats: int, solver: str) -> dict:
    truth = read_material(capture_dir / "truth.mat")
    capture = load_capture(capture_dir)
    rows = []
    for k in range(repeats):
        t0 = time.perf_counter()  # as the command line does it: photos read, coarse to fine
        result, _ = fit_capture(capture, FitOptions(solver=solver, seed=1 + 10 * k))
        rows.append({"time_s": time.perf_counter() - t0, "errors": errors(truth, result.values),
                     "fitted": result.fitted, "loss": result.final_loss})
    names = sorted({n for r in rows for n in r["errors"]})
    return {
        "capture": capture_dir.name,
        "time_s": statistics.median(r["time_s"] for r in rows),
        "times": [r["time_s"] for r in rows],
        "errors": {n: statistics.median(r["errors"].get(n, np.nan) for r in rows) for n in names},
        "max_errors": {n: max(r["errors"].get(n, np.nan) for r in rows) for n in names},
        "fitted": rows[-1]["fitted"],
        "loss": statistics.median(r["loss"] for r in rows),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("captures", nargs="*", type=Path, default=[ROOT / "examples" / "red_lacquer"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--solvers", default="lm", help="comma-separated, run side by side")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results_fit.md")
    args = parser.parse_args()
    variant = forward.use_variant()
    lines = [
        "# Fit benchmark",
        "",
        f"`{' '.join(['benchmarks/bench_fit.py', *(os.path.relpath(c, ROOT) for c in args.captures), '--repeats', str(args.repeats), '--solvers', args.solvers])}`"
        f" on {platform.processor() or platform.machine()}, variant `{variant}`, {args.repeats} repeats (median; max in brackets).",
        "",
        "| capture | solver | wall time (s) | fitted | parameter: abs. error | check loss |",
        "|---|---|---|---|---|---|",
    ]
    for capture_dir in args.captures:
        for solver in args.solvers.split(","):
            r = run(capture_dir.resolve(), args.repeats, solver)
            errs = ", ".join(f"{n} {r['errors'][n]:.4f} [{r['max_errors'][n]:.4f}]" for n in r["errors"])
            times = ", ".join(f"{t:.1f}" for t in r["times"])
            lines.append(
                f"| {r['capture']} | {solver} | {r['time_s']:.1f} ({times}) | {', '.join(r['fitted'])} | {errs} | {r['loss']:.4g} |"
            )
            print(lines[-1], flush=True)
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
