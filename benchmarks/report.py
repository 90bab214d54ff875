"""BENCHMARKS.md from the saved results of every section."""

from __future__ import annotations

from . import _common as C
from . import roundtrip, scaling, solvers, stiff

MODULES = {"solvers": solvers, "scaling": scaling, "stiff": stiff, "roundtrip": roundtrip}


def headline(sections: dict) -> list[str]:
    out = []
    s = sections.get("solvers")
    if s:
        for name, entry in s["captures"].items():
            lm, adam = entry["summary"].get("lm"), entry["summary"].get("adam")
            if lm and adam:
                t_lm, t_adam = lm["reach"]["0.01"], adam["reach"]["0.01"]
                if t_lm and t_adam:
                    out.append(f"{name}: LM reaches parameter error 0.01 in {t_lm:.1f} s, Adam in {t_adam:.1f} s ({t_adam / t_lm:.1f}x).")
                elif t_lm:
                    out.append(f"{name}: LM reaches 0.01 in {t_lm:.1f} s; Adam never does (best {adam['best_error']:.3f} in {adam['time_s']:.0f} s).")
                else:
                    out.append(f"{name}: LM does not reach 0.01 (final error {lm['final_error']:.3f}, verdict {', '.join(lm['status'])}).")
    g = sections.get("scaling")
    if g:
        e = g["exponents"]
        out.append(f"Cost per solver step against pixels: exponent {_x(e['resolution_step'])} over resolutions "
                   f"{min(g['settings']['resolutions'])}-{max(g['settings']['resolutions'])} px, {_x(e['photos_step'])} over "
                   f"{min(g['settings']['photos'])}-{max(g['settings']['photos'])} photos (target: at most 1.1).")
    t = sections.get("stiff")
    if t:
        kinds = [c["outcome"] for c in t["cases"]]
        counts = ", ".join(f"{kinds.count(k)} {k}" for k in ("within", "explicit", "at bound only", "left out", "silent", "crash") if kinds.count(k))
        bad = [c["name"] for c in t["cases"] if not c["finite"]]
        out.append(f"Stiff and extreme cases ({len(kinds)}): {counts}; NaN/Inf in {len(bad)} ({', '.join(bad) or 'none'}).")
    r = sections.get("roundtrip")
    if r:
        for variant, target in (("exr", 95), ("png", 90)):
            xs = [x for f in r["fits"] if f["variant"] == variant for x in f["scores"] if x["counted"] and x["tolerance"] is not None]
            if xs:
                w = sum(x["kind"] == "within" for x in xs)
                silent = sum(x["kind"] == "silent" for x in xs)
                out.append(f"Round trips, {variant}: {w}/{len(xs)} counted parameters within tolerance ({100 * w / len(xs):.0f} %, "
                           f"target {target} %); {silent} silent misses.")
    return out


def _x(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def document(sections: dict, plots_dir, quick: bool = False) -> str:
    lines = [
        "# Benchmarks" + (" (quick run: small sizes, one repeat)" if quick else ""),
        "",
        "Regenerate with `.venv/bin/python -m benchmarks` (all sections, about an hour on this 2-core shared machine; "
        "`--sections solvers,scaling,stiff,roundtrip` for some, `--quick` for a smoke run written to `out/`, "
        "`--report-only` to rewrite this file and the plots from `benchmarks/results/*.json`). The code is in `benchmarks/`; "
        "captures come from `benchmarks/roundtrip_harness.py` and the rigs in `configs/rigs/`. The machine is shared and noisy: "
        "every comparison below was measured side by side in one run (solvers interleaved round by round), and the numbers "
        "are medians. The forward model's own timings are in `benchmarks/results_forward.md` and "
        "`benchmarks/results_jacobian.md` (`bench_forward.py`, `bench_jacobian.py`).",
        "",
    ]
    some = next((v for v in sections.values() if v), None)
    if some:
        m = some["machine"]
        lines += [f"Machine: {m['cpu']}, {m['cores']} cores (shared), Python {m['python']}, Mitsuba {m['mitsuba']} "
                  f"(`{m['variant']}`), Dr.Jit {m['drjit']}, JAX {m['jax']}.", ""]
    head = headline(sections)
    if head:
        lines += ["## Headline", ""] + [f"* {h}" for h in head] + [""]
    notes = C.ROOT / "benchmarks" / "notes.md"
    if notes.is_file() and not quick:  # findings written by hand after a full run
        lines += [notes.read_text().rstrip(), ""]
    for name, module in MODULES.items():
        data = sections.get(name)
        if not data:
            lines += [f"*(section `{name}` not run yet)*", ""]
            continue
        plots = module.plot(data, plots_dir) if hasattr(module, "plot") else []
        lines.append(module.markdown(data, plots))
        if data.get("wall_s"):
            lines += [f"*(section run time {data['wall_s'] / 60:.0f} min)*", ""]
    return "\n".join(lines).rstrip() + "\n"
