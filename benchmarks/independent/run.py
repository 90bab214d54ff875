"""Fit every rendered independent case with omats-fit and tabulate the errors.

    python -m benchmarks.independent [--source cycles,mitsuba] [--rig three_points,envmap,sky_sun]
                                     [--format exr,png] [--materials NAMES|GROUPS] [--renderer auto]
                                     [--path-subset sky_sun/exr] [--workers 2] [--reuse]

Fits the capture folders ``render.py`` laid out (cases not rendered are
skipped and counted), each by omats-fit's command line (``python -m omats_fit
CAPTURE --out X.mat --report X.json [--renderer R]``) in at most ``--workers``
processes. ``--renderer`` is omats-fit's (auto = deferred shading here); the
path tracer fits again the cases of ``--path-subset`` (RIG/FORMAT, comma list;
"none" for none): the deferred-vs-path comparison. Per fit it records the
error of each parameter against the truth the renderer drew
(``jobs.effective_truth``), its flag, the verdict, the exit code, lobes the
truth lacks written above 0.15, and the fit's relative RMS beside the truth's
(``omats-fit render truth.mat``, measured as the verdict measures: the
model-error floor). Writes ``benchmarks/results/independent.json`` and
``benchmarks/results_independent.md``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from . import jobs, render
from .materials import BY_NAME, select
from .measure import omats_render, relative_rms

RESULTS_JSON = jobs.ROOT / "benchmarks" / "results" / "independent.json"
RESULTS_MD = jobs.ROOT / "benchmarks" / "results_independent.md"
FITS = jobs.OUT / "fits"

#: Issue 20's tolerances (base colour in linear units, its largest channel).
TOLERANCE = {"base_color": 0.05, "roughness": 0.07, "metallic": 0.1, "clearcoat": 0.15}
#: A lobe the truth lacks counts as written above this weight.
SPURIOUS_LOBE = 0.15
#: Flags that say "the photos do not fix this" (today's, and issue 20's coming ones).
MISS_FLAGS = {"unconstrained", "ambiguous", "underdetermined"}
#: Verdicts that excuse every miss.
EXCUSING_STATUS = {"poor_fit"}
#: The floor is path-traced: at 256 spp its own noise (3 to 4 % RMS under
#: the point lights, measured on rough_steel and white_matte_paint) is in it,
#: so it is an upper bound of the model error there.
FLOOR_SPP = 256


def fit_case(capture: Path, out: Path, renderer: str) -> dict:
    out.parent.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "omats_fit", str(capture), "--out", str(out.with_suffix(".mat")),
               "--report", str(out.with_suffix(".json")), "--quiet"]
    if renderer != "auto":
        command += ["--renderer", renderer]
    start = time.time()
    done = subprocess.run(command, cwd=jobs.ROOT, capture_output=True, text=True)
    return {"exit_code": done.returncode, "wall_s": round(time.time() - start, 2), "stderr": done.stderr.strip()[-400:]}


def floor_image(case: Path, reuse: bool = False) -> np.ndarray:
    """omats-fit's path-traced render of the truth in the case's rig."""
    path = case / f"omats_path_{FLOOR_SPP}.exr"
    if not path.is_file():
        if reuse:
            raise OSError(f"{path}: not rendered (--reuse)")
        omats_render(case / "truth.mat", case / "exr", path, spp=FLOOR_SPP, seed=1)
    return render.read_exr(path)


def _linear(c):
    from omats_fit._color import srgb_to_linear

    return np.asarray(srgb_to_linear(np.asarray(c, float)))


def score(truth, report: dict | None, fit: dict) -> dict:
    """Errors, flags and outcome of one fit against its truth."""
    row = {"exit_code": fit["exit_code"], "wall_s": fit["wall_s"]}
    if report is None:
        row.update(status="failed", stderr=fit["stderr"])
        return row
    m, verdict = report.get("material", {}), report.get("verdict") or {}
    flags = verdict.get("parameters") or {}
    status = verdict.get("status", "none")
    truth_values = {
        "base_color": truth.linear_base_color(),
        "roughness": truth.roughness,
        "metallic": truth.metallic,
        "clearcoat": truth.clearcoat or 0.0,
    }
    fitted_values = {
        "base_color": _linear(m.get("base_color", (1.0, 1.0, 1.0))),
        "roughness": m.get("roughness", 0.5),
        "metallic": m.get("metallic", 0.0),
        "clearcoat": m.get("clearcoat", 0.0) or 0.0,
    }
    params = {}
    for name, tol in TOLERANCE.items():
        error = float(np.max(np.abs(np.asarray(fitted_values[name], float) - np.asarray(truth_values[name], float))))
        flag = flags.get(name, "not fitted")
        within = error <= tol
        flagged = flag in MISS_FLAGS or status in EXCUSING_STATUS or (status == "underdetermined" and flag != "constrained")
        params[name] = {"error": error, "within": within, "flag": flag, "silent_miss": not within and not flagged}
    spurious = {lobe: m[lobe] for lobe in ("clearcoat", "sheen") if lobe not in truth.lobes() and (m.get(lobe) or 0.0) > SPURIOUS_LOBE}
    row.update(status=status, relative_rms=verdict.get("relative_rms"), noise_floor=verdict.get("noise_floor"),
               params=params, spurious_lobes=spurious, lobes=sorted(k for k in ("clearcoat", "sheen") if (m.get(k) or 0) > 0),
               fitted={k: m.get(k) for k in ("base_color", "roughness", "metallic", "clearcoat", "clearcoat_roughness", "sheen")},
               renderer=report.get("renderer"), time_s=report.get("time_s"))
    return row


def run_case(source: str, rig: str, material: str, fmt: str, fitter: str, reuse: bool) -> dict:
    case = jobs.case_dir(source, rig, material)
    capture = case / fmt
    out = FITS / source / rig / material / f"{fmt}_{fitter}"
    report_path = out.with_suffix(".json")
    if reuse:
        if not report_path.is_file() or not out.with_suffix(".run.json").is_file():
            return None  # not fitted yet: --reuse only tabulates
        fit = json.loads(out.with_suffix(".run.json").read_text())
    else:
        report_path.unlink(missing_ok=True)
        fit = fit_case(capture, out, fitter)
        out.with_suffix(".run.json").write_text(json.dumps(fit))
    report = json.loads(report_path.read_text()) if report_path.is_file() else None
    row = {"source": source, "rig": rig, "material": material, "format": fmt, "fitter": fitter,
           **score(jobs.effective_truth(BY_NAME[material], source), report, fit)}
    try:
        row["truth_relative_rms"] = relative_rms(capture, [floor_image(case, reuse)])
    except (subprocess.CalledProcessError, OSError, ValueError) as e:
        row["truth_relative_rms"] = None
        row["floor_error"] = str(e)[-200:]
    line = f"{source}/{rig}/{material}/{fmt}/{fitter}: {row['status']} exit {row['exit_code']}"
    if "params" in row:
        line += "  " + " ".join(f"{k} {v['error']:.3f}{'' if v['within'] else '!'}" for k, v in row["params"].items())
        line += f"  rms {row['relative_rms']:.3f} truth {row['truth_relative_rms'] or float('nan'):.3f}"
    print(line, flush=True)
    return row


def cases(args) -> tuple[list[tuple], list[str]]:
    todo, missing = [], []
    subset = set() if args.path_subset == "none" else {tuple(s.split("/")) for s in args.path_subset.split(",")}
    for source in args.source.split(","):
        for rig in args.rig.split(","):
            for t in select(args.materials):
                for fmt in args.format.split(","):
                    if not (jobs.case_dir(source, rig, t.name) / fmt / f"front.{fmt}").is_file():
                        missing.append(f"{source}/{rig}/{t.name}/{fmt}")
                        continue
                    todo.append((source, rig, t.name, fmt, args.renderer))
                    if (rig, fmt) in subset and args.renderer != "path":
                        todo.append((source, rig, t.name, fmt, "path"))
    return todo, missing


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--source", default=",".join(jobs.RENDERERS), help="the independent renderers whose photos to fit")
    ap.add_argument("--rig", default=",".join(jobs.RIGS))
    ap.add_argument("--format", default=",".join(jobs.FORMATS))
    ap.add_argument("--materials", default=None)
    ap.add_argument("--renderer", default="auto", choices=("auto", "deferred", "path"), help="omats-fit's renderer")
    ap.add_argument("--path-subset", default="sky_sun/exr", help="RIG/FORMAT cases also fitted with --renderer path")
    ap.add_argument("--workers", type=int, default=2, choices=(1, 2))
    ap.add_argument("--reuse", action="store_true", help="only tabulate the fits already made (skip the rest)")
    args = ap.parse_args(argv)
    todo, missing = cases(args)
    print(f"{len(todo)} fits, {len(missing)} cases not rendered", flush=True)
    start = time.time()
    with ThreadPoolExecutor(args.workers) as pool:
        rows = [r for r in pool.map(lambda c: run_case(*c, args.reuse), todo) if r is not None]
    from .report import write_results

    write_results(rows, missing, vars(args), time.time() - start, RESULTS_JSON, RESULTS_MD)
    print(f"wrote {RESULTS_MD} and {RESULTS_JSON} ({time.time() - start:.0f} s)")


if __name__ == "__main__":
    main()
