"""Regenerate BENCHMARKS.md and its plots.

    .venv/bin/python -m benchmarks                 # everything (about an hour on 2 shared cores)
    .venv/bin/python -m benchmarks --quick         # small sizes, one repeat (minutes)
    .venv/bin/python -m benchmarks --sections stiff,roundtrip
    .venv/bin/python -m benchmarks --report-only   # BENCHMARKS.md and plots from benchmarks/results/*.json

Each section's measurements are saved to ``benchmarks/results/<section>.json``
(``--quick`` runs to ``<section>_quick.json``, so they never replace a full
run's); BENCHMARKS.md is written from the saved results of every section, so
one section can be rerun alone. Captures are rendered under ``out/benchmarks``
(git-ignored) and reused while their truth and rig are unchanged.
"""

from __future__ import annotations

import argparse
import sys
import time

from . import _common as C
from . import roundtrip, scaling, solvers, stiff

SECTIONS = {"solvers": solvers, "scaling": scaling, "stiff": stiff, "roundtrip": roundtrip}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes and one repeat: a smoke run, results kept apart")
    parser.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated, of {', '.join(SECTIONS)}")
    parser.add_argument("--report-only", action="store_true", help="only rewrite BENCHMARKS.md and the plots from saved results")
    parser.add_argument("--out", default=None, help="the Markdown file (default: BENCHMARKS.md, or out/BENCHMARKS_quick.md with --quick)")
    args = parser.parse_args(argv)
    chosen = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = [s for s in chosen if s not in SECTIONS]
    if unknown:
        parser.error(f"unknown section(s): {', '.join(unknown)}")
    suffix = "_quick" if args.quick else ""
    if not args.report_only:
        from omats_fit import forward

        forward.use_variant()
        for name in chosen:
            t0 = time.perf_counter()
            print(f"[{name}]", flush=True)
            data = SECTIONS[name].run(args.quick, log=lambda line: print(line, flush=True))
            data["wall_s"] = time.perf_counter() - t0
            C.save(name + suffix, data)
            print(f"[{name}] {data['wall_s']:.0f} s", flush=True)
    out = args.out or (C.ROOT / "out" / "BENCHMARKS_quick.md" if args.quick else C.ROOT / "BENCHMARKS.md")
    write_report(out, suffix)
    print(f"wrote {out}")
    return 0


def write_report(out, suffix: str = "") -> None:
    from pathlib import Path

    from . import report

    plots = C.PLOTS if not suffix else C.ROOT / "out" / "benchmarks" / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    sections = {name: C.load(name + suffix) for name in SECTIONS}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(report.document(sections, plots, quick=bool(suffix)))


if __name__ == "__main__":
    sys.exit(main())
