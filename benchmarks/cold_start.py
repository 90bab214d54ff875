"""First runs against later ones (issue 21 part 4): each command in a fresh
``HOME``, with and without the compiled code built at install time, and again
in the same ``HOME``.

    .venv/bin/python -m benchmarks.cold_start [--repeats N] [--stereo-repeats N] [--bundle DIR] [--cases example,stereo,convert]

Per case and repeat, three processes in a row:

* ``cold``: a new, empty ``HOME`` (so empty Dr.Jit, JAX, matplotlib caches,
  and no ``XDG_CACHE_HOME``), no bundle (``OMATS_FIT_CACHE_BUNDLE`` names an
  empty folder): a new machine;
* ``new HOME``: another empty ``HOME``, with the bundle that
  ``python -m omats_fit.common.caches`` builds (``scripts/setup.sh`` does, into
  the environment; ``--bundle`` builds one here first if it is missing): a new
  account where the program was installed;
* ``warm``: the second run in that ``HOME``.

Cases: the bundled example's fit; a 48-photo photometric-stereo fit
(``benchmarks.deferred_vs_path.photometric_stereo``; neither is in the bundle,
which is built from captures of other sizes); a conversion of 3 corpus
materials with one worker (the report's ``time_s`` per material: the first
against the later ones; the bundle holds one other material's conversion).
Reported: medians of the fit's own time (report ``time_s``) and of the whole
command. Results go to ``benchmarks/results_cold.md``.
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

ROOT = Path(__file__).resolve().parent.parent
CONVERTED = ("beige_matte.mat", "black_chrome.mat", "black_plastic.mat")


def _env(home: Path, bundle: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XDG_CACHE_HOME", "DRJIT_CACHE_DIR", "JAX_COMPILATION_CACHE_DIR",
                                                            "MPLCONFIGDIR")}
    return {**env, "HOME": str(home), "OMATS_FIT_CACHE_BUNDLE": str(bundle), "PYTHONPATH": str(ROOT)}


def _run(args: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "omats_fit", *args], cwd=ROOT, env=env, capture_output=True, text=True)
    if done.returncode not in (0, 3):
        raise RuntimeError(f"omats-fit {' '.join(args)}: exit {done.returncode}: {done.stderr[-400:]}")
    return time.perf_counter() - t0


def fit_case(capture: Path):
    def run(env: dict, out: Path) -> dict:
        wall = _run([str(capture), "--out", str(out / "fit.mat"), "--report", str(out / "fit.json"), "--quiet"], env)
        return {"fit_s": json.loads((out / "fit.json").read_text())["time_s"], "wall_s": wall}
    return run


def convert_case(materials: list[Path]):
    def run(env: dict, out: Path) -> dict:
        report = out / "convert.json"
        wall = _run(["convert", *map(str, materials), "--out-dir", str(out / "converted"), "--report", str(report),
                     "--workers", "1"], env)
        entries = json.loads(report.read_text())["materials"]
        times = [e["time_s"] for e in entries]
        return {"fit_s": times[0], "later_s": statistics.median(times[1:]), "wall_s": wall}
    return run


def measure(run, repeats: int, bundle: Path, scratch: Path) -> dict[str, list[dict]]:
    rows = {"cold": [], "new HOME": [], "warm": []}
    empty = scratch / "no-bundle"
    empty.mkdir(exist_ok=True)
    for _ in range(repeats):
        for label, home, source in (("cold", Path(tempfile.mkdtemp(dir=scratch)), empty),
                                    ("new HOME", Path(tempfile.mkdtemp(dir=scratch)), bundle)):
            out = Path(tempfile.mkdtemp(dir=scratch))
            rows[label].append(run(_env(home, source), out))
            if label == "new HOME":
                rows["warm"].append(run(_env(home, source), Path(tempfile.mkdtemp(dir=scratch))))
        print({k: v[-1] for k, v in rows.items()}, flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--stereo-repeats", type=int, default=2)
    parser.add_argument("--cases", default="example,stereo,convert")
    parser.add_argument("--bundle", type=Path, default=None, help="the bundle (default: the environment's; built if missing)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results_cold.md")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from omats_fit.common import caches

    bundle = args.bundle or caches.bundled_folder()
    if not caches.is_current(bundle):
        print(f"building the bundle in {bundle}", flush=True)
        caches.build(bundle, corpus_material=ROOT / "examples" / "omats1_corpus" / "aluminium.mat")
    cases = args.cases.split(",")
    table = []
    with tempfile.TemporaryDirectory(prefix="cold-start-") as scratch:
        scratch = Path(scratch)
        plan = []
        if "example" in cases:
            plan.append(("the bundled example (1 photo, 128 px)", fit_case(ROOT / "examples" / "red_lacquer"), args.repeats))
        if "stereo" in cases:
            from benchmarks.deferred_vs_path import photometric_stereo

            plan.append(("48 photos (176 px, orthographic)", fit_case(photometric_stereo(scratch / "stereo")), args.stereo_repeats))
        if "convert" in cases:
            corpus = ROOT / "examples" / "omats1_corpus"
            plan.append(("convert, 3 materials, 1 worker: the first", convert_case([corpus / m for m in CONVERTED]), args.repeats))
        for name, run, repeats in plan:
            rows = measure(run, repeats, bundle, scratch)
            warm_fit = statistics.median(r["fit_s"] for r in rows["warm"])
            for label, runs in rows.items():
                fit_s = statistics.median(r["fit_s"] for r in runs)
                wall_s = statistics.median(r["wall_s"] for r in runs)
                later = f" (later ones {statistics.median(r['later_s'] for r in runs):.2f})" if "later_s" in runs[0] else ""
                table.append(f"| {name} | {label} | {len(runs)} | {fit_s:.2f}{later} | {wall_s:.1f} | {fit_s / warm_fit:.2f}x |")
                print(table[-1], flush=True)
    text = "\n".join([
        "# First runs against later ones",
        "",
        f"`.venv/bin/python -m benchmarks.cold_start --repeats {args.repeats} --stereo-repeats {args.stereo_repeats} "
        f"--cases {args.cases}` (2 shared cores; 1-min load at the end {os.getloadavg()[0]:.2f}; {time.strftime('%Y-%m-%d %H:%M')}).",
        "`cold`: an empty HOME and no bundle; `new HOME`: an empty HOME with the install-time bundle; `warm`: the next run in",
        "that HOME. `fit s`: the report's `time_s` (for convert: the first material's, the later ones' in brackets);",
        "`command s`: the whole process. Medians of `n` runs.",
        "",
        "| case | caches | n | fit s | command s | fit vs warm |",
        "|---|---|---|---|---|---|",
        *table,
        "",
    ])
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
