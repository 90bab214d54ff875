"""Round trips of seeds no one tuned the fit to, at two search pixel budgets.

    .venv/bin/python -m benchmarks.unseen_seeds [--seeds 10-29] [--budgets 3000,6000]

The round trips of BENCHMARKS.md (section 4) use seeds 0-9, which earlier
changes were checked on. This fits ``benchmarks.roundtrip_harness.random_material(seed)``
for other seeds, path-traced at 512 spp into ``three_points`` (96 px) and
``multiview`` (64 px), EXR and PNG, once per search budget
(``omats_fit.fitting.budget.SEARCH_PIXELS``, with ``SEARCH_LANES`` three times it),
and scores them as section 4 does. Reported: the totals per budget, every miss,
and every fit whose outcome differs between the budgets. Results go to
``benchmarks/results_unseen.md``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from . import _common as C
from .roundtrip import fit_one

RIGS = {"three_points": 96, "multiview": 64}
VARIANTS = ("exr", "png")


def _range(text: str) -> range:
    first, _, last = text.partition("-")
    return range(int(first), int(last or first) + 1)


def _outcome(r: dict) -> tuple:
    kinds = [x["kind"] for x in r["scores"]]
    return (r.get("status"), kinds.count("within"), kinds.count("flagged"), kinds.count("silent"), bool(r.get("crash")))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="10-29", help="a range of seeds, FIRST-LAST")
    parser.add_argument("--budgets", default="3000,6000", help="search pixel budgets to compare (comma-separated)")
    args = parser.parse_args(argv)
    from omats_fit import forward

    forward.use_variant()
    from omats_fit.fitting import budget as _budget
    from . import roundtrip_harness as rt

    budgets = [int(b) for b in args.budgets.split(",")]
    kept = (_budget.SEARCH_PIXELS, _budget.SEARCH_LANES)
    started = time.perf_counter()
    fits = []
    try:
        for rig, size in RIGS.items():
            for seed in _range(args.seeds):
                truth = rt.random_material(seed)
                paths = C.capture_for(f"unseen/{rig}/{seed}", truth, rig, VARIANTS, size=size, spp=512, seed=seed)
                for variant in VARIANTS:
                    row = {"rig": rig, "seed": seed, "variant": variant, "truth": rt.describe(truth), "by": {}}
                    for budget in budgets:
                        _budget.SEARCH_PIXELS, _budget.SEARCH_LANES = budget, 3 * budget
                        row["by"][budget] = fit_one(paths[variant], truth, size)
                    print(rig, seed, variant, *(f"{b}: {_outcome(r)}" for b, r in row["by"].items()), flush=True)
                    fits.append(row)
    finally:
        _budget.SEARCH_PIXELS, _budget.SEARCH_LANES = kept
    lines = [
        "# Round trips of unseen seeds",
        "",
        f"`.venv/bin/python -m benchmarks.unseen_seeds --seeds {args.seeds} --budgets {args.budgets}` "
        f"({time.strftime('%Y-%m-%d %H:%M')}, {(time.perf_counter() - started) / 60:.1f} min; see the module's docstring). "
        "Scores as in BENCHMARKS.md section 4.",
        "",
        "| search pixels | fits | counted within | flagged | silent | crashes | ok / poor_fit | median s |",
        "|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    for b in budgets:
        outcomes = [_outcome(f["by"][b]) for f in fits]
        lines.append(
            f"| {b} | {len(fits)} | {sum(o[1] for o in outcomes)} | {sum(o[2] for o in outcomes)} | {sum(o[3] for o in outcomes)} | "
            f"{sum(o[4] for o in outcomes)} | {sum(o[0] == 'ok' for o in outcomes)} / {sum(o[0] == 'poor_fit' for o in outcomes)} | "
            f"{statistics.median(f['by'][b]['time_s'] for f in fits):.2f} |"
        )
    lines += ["", "Misses (flagged: the verdict is poor_fit; silent: it is ok):", ""]
    for f in fits:
        for b, r in f["by"].items():
            for x in r["scores"]:
                if x["kind"] in ("flagged", "silent"):
                    lines.append(f"- {f['rig']} seed {f['seed']} {f['variant']} at {b}: {x['name']} off by {x['error']:.3f} "
                                 f"({x['kind']}, {x['status']}); truth: {f['truth']}")
    lines += ["", "Fits whose outcome (verdict, within, flagged, silent) differs between the budgets:", ""]
    differ = [f for f in fits if len({_outcome(r)[:4] for r in f["by"].values()}) > 1]
    lines += [f"- {f['rig']} seed {f['seed']} {f['variant']}: " + "; ".join(f"{b}: {_outcome(r)[:4]}" for b, r in f["by"].items())
              for f in differ] or ["- none"]
    out = Path(__file__).resolve().parent / "results_unseen.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
