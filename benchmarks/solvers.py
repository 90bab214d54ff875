"""Section 1: error against wall time, per solver, on captures from the seeded
generator; and deferred shading against the path tracer."""

from __future__ import annotations

import time

from . import _common as C

SOLVERS = ("lm", "dogleg", "gn", "bfgs", "adam")
THRESHOLDS = (0.05, 0.01, 0.002)

#: (name, kind of roundtrip_harness.random_material, seed, rig)
CAPTURES = (
    ("lacquer", "lacquer", 1, "three_points"),
    ("rough metal", "rough_metal", 1, "three_points"),
    ("polished metal", "polished_metal", 1, "envmap"),
    ("sheen fabric", "sheen_fabric", 1, "three_points"),
    ("dark dielectric", "dark_dielectric", 1, "three_points"),
    ("multi-view", "plain", 1, "multiview"),
    ("photometric stereo", "rough_metal", 2, "photometric_stereo"),
)
#: Captures fitted by both renderers.
RENDERER_CAPTURES = ("lacquer", "rough metal", "sheen fabric")


def settings(quick: bool) -> dict:
    if quick:
        return {"size": 64, "resolution": 64, "spp": 256, "repeats": 1, "adam_repeats": 1, "adam_limit": 30.0,
                "captures": [c[0] for c in CAPTURES[:3]], "renderer_captures": ["lacquer"]}
    return {"size": 128, "resolution": 128, "spp": 512, "repeats": 3, "adam_repeats": 1, "adam_limit": 100.0,
            "captures": [c[0] for c in CAPTURES], "renderer_captures": list(RENDERER_CAPTURES)}


def one_fit(capture, truth: dict, solver: str, resolution: int, *, renderer: str = "auto", time_limit=None) -> dict:
    """One fit with its trajectory: the error curve, the trace, the verdict."""
    import omats_fit

    tr = C.Trajectory()
    options = omats_fit.FitOptions(solver=solver, renderer=renderer, time_limit=time_limit)
    with tr.attach():
        tr.start()
        result, _ = omats_fit.fit_capture(capture, options, resolution=resolution, progress=tr.progress)
        total = time.perf_counter() - tr.t0
    curve = C.error_curve(tr.points, truth, total, result.values)
    offset = total - result.time_s  # photos read and renderer built before the fit's own clock starts
    trace = [{**e, "time_s": e["time_s"] + offset} for e in result.trace]
    return {
        "solver": solver,
        "renderer": result.renderer,
        "time_s": total,
        "curve": curve,
        "reach": {str(t): C.time_to(curve, t) for t in THRESHOLDS},
        "final_error": curve[-1][1],
        "best_error": min(e for _, e, _ in curve),
        "final_loss": result.final_loss,
        "step_s": C.step_time(trace),
        "steps": result.steps,
        "status": result.verdict.get("status"),
        "parameters": result.verdict.get("parameters"),
        "values": result.values,
        "finite": C.finite_json({"values": result.values, "uncertainty": result.uncertainty, "trace": result.trace,
                                 "verdict": result.verdict, "final_loss": result.final_loss}),
    }


def summarise(runs: list[dict]) -> dict:
    """Medians over repeats."""
    reach = {}
    for t in THRESHOLDS:
        times = [r["reach"][str(t)] for r in runs]
        reached = [x for x in times if x is not None]
        reach[str(t)] = C.median(reached) if len(reached) * 2 > len(times) else None
    return {
        "repeats": len(runs),
        "reach": reach,
        "final_error": C.median([r["final_error"] for r in runs]),
        "best_error": C.median([r["best_error"] for r in runs]),
        "final_loss": C.median([r["final_loss"] for r in runs]),
        "step_s": C.median([r["step_s"] for r in runs]),
        "time_s": C.median([r["time_s"] for r in runs]),
        "steps": C.median([r["steps"] for r in runs]),
        "status": sorted({r["status"] for r in runs}),
        "finite": all(r["finite"] for r in runs),
    }


def run(quick: bool = False, log=print) -> dict:
    import omats_fit
    from . import roundtrip_harness as rt

    s = settings(quick)
    out = {"machine": C.machine(), "settings": s, "captures": {}}
    spec = {c[0]: c for c in CAPTURES}
    for name in s["captures"]:
        _, kind, seed, rig = spec[name]
        truth = rt.random_material(seed, kind)
        paths = C.capture_for(f"solvers/{name.replace(' ', '_')}", truth, rig, ("exr",), size=s["size"], spp=s["spp"], seed=seed)
        capture = omats_fit.load_capture(paths["exr"])
        entry = {"truth": truth, "kind": kind, "seed": seed, "rig": rig, "runs": {k: [] for k in SOLVERS}, "renderers": {}}
        one_fit(capture, truth, "lm", s["resolution"])  # warm-up: compiles kernels and the solver step
        # Rounds interleave the solvers, so load on the shared machine hits all alike.
        for k in range(s["repeats"]):
            for solver in SOLVERS:
                if solver == "adam" and k >= s["adam_repeats"]:
                    continue
                limit = s["adam_limit"] if solver == "adam" else None
                r = one_fit(capture, truth, solver, s["resolution"], time_limit=limit)
                entry["runs"][solver].append(r)
                log(f"  {name:18s} {solver:6s} {r['time_s']:6.1f} s  error {r['final_error']:.4f}  reach {r['reach']}  {r['status']}")
        entry["summary"] = {solver: summarise(runs) for solver, runs in entry["runs"].items() if runs}
        if name in s["renderer_captures"]:
            for renderer in ("deferred", "path"):
                r = one_fit(capture, truth, "lm", s["resolution"], renderer=renderer)
                entry["renderers"][renderer] = r
                log(f"  {name:18s} lm/{renderer:8s} {r['time_s']:6.1f} s  error {r['final_error']:.4f}  step {r['step_s']}")
        out["captures"][name] = entry
    return out


# ---- Report ------------------------------------------------------------------


def _fmt_t(x) -> str:
    return "never" if x is None else f"{x:.1f}"


def _fmt_s(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def plot(data: dict, directory) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    colors = {"lm": "C0", "dogleg": "C1", "gn": "C2", "bfgs": "C3", "adam": "C4"}
    files = []
    for name, entry in data["captures"].items():
        fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
        for solver, runs in entry["runs"].items():
            for i, r in enumerate(runs):
                t, e, _ = zip(*r["curve"])
                a.step(t, [max(x, 1e-4) for x in e], where="post", color=colors[solver], alpha=1.0 if i == 0 else 0.35,
                       label=solver if i == 0 else None)
                b.step(t, [(2 * max(x, 1e-12)) ** 0.5 for _, _, x in r["curve"]], where="post", color=colors[solver],
                       alpha=1.0 if i == 0 else 0.35, label=solver if i == 0 else None)
        for th in THRESHOLDS:
            a.axhline(th, color="grey", lw=0.6, ls=":")
        a.set(xscale="log", yscale="log", xlabel="wall time (s)", ylabel="parameter error (largest, .mat units)", title=f"{name}: parameters")
        b.set(xscale="log", yscale="log", xlabel="wall time (s)", ylabel="image error sqrt(2 loss)", title=f"{name}: image (the estimate's loss)")
        for ax in (a, b):
            ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        a.legend(fontsize=7)
        b.legend(fontsize=7)
        fig.suptitle(f"{name} ({entry['rig']}): truth {_truth_text(entry['truth'])}", fontsize=8)
        fig.tight_layout()
        path = directory / f"solvers_{name.replace(' ', '_').replace('-', '_')}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        files.append(path)
    return files


def _truth_text(truth: dict) -> str:
    parts = []
    for k, v in truth.items():
        parts.append(f"{k} {'(' + ', '.join(f'{c:.2f}' for c in v) + ')' if isinstance(v, (list, tuple)) else f'{v:.3g}'}")
    return "; ".join(parts)


def markdown(data: dict, plots: list) -> str:
    s = data["settings"]
    m = data["machine"]
    lines = [
        "## 1. Error against wall time, per solver",
        "",
        f"Measured {m['date']} on {m['cores']} shared cores (load {m['load_1min']}), `{m['variant']}`, commit `{m['commit']}`. "
        f"Captures: {s['size']} px photos path-traced at {s['spp']} spp from `benchmarks.roundtrip_harness.random_material(seed, kind)` "
        f"(EXR), fitted at {s['resolution']} px with `fit_capture(capture, FitOptions(solver=...))` and everything else default "
        f"(deferred shading). Rounds interleave the solvers; medians of {s['repeats']} repeats (Adam: {s['adam_repeats']}, "
        f"time limit {s['adam_limit']:.0f} s). Times are wall time from the call of `fit_capture` (photos read, renderer built, "
        "grid search, solves, lobe selection, final check).",
        "",
        "*Parameter error* is the largest absolute error over base colour (sRGB, as written; largest channel), metallic, "
        "roughness (perceptual), clearcoat, clearcoat roughness and sheen (a lobe the truth lacks counts by its weight); "
        "the estimate at time t is the lowest-loss point the fit held by then (see `benchmarks/_common.Trajectory`), and the "
        "last point is the fit's answer. *Time to e* is the first time after which the error stays at or below e to the end. "
        "*Image error* is sqrt(2 x loss) of that estimate, about the RMS relative residual (Adam's loss is its own, "
        "path-traced at 16 spp, so its image error sits higher at equal parameters).",
        "",
        "| capture | solver | t(0.05) s | t(0.01) s | t(0.002) s | final error | best error | final loss | s / step | total s | steps | verdict |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for name, entry in data["captures"].items():
        for solver, r in entry["summary"].items():
            reach = r["reach"]
            lines.append(
                f"| {name} | {solver} | {_fmt_t(reach['0.05'])} | {_fmt_t(reach['0.01'])} | {_fmt_t(reach['0.002'])} | "
                f"{r['final_error']:.4f} | {r['best_error']:.4f} | {r['final_loss']:.3g} | "
                f"{_fmt_s(r['step_s'])} | {r['time_s']:.1f} | {r['steps']:.0f} | {', '.join(r['status'])} |"
            )
    lines += ["", "**Default solver (LM) against Adam, time to parameter error 0.01:**", ""]
    for name, entry in data["captures"].items():
        lm, adam = entry["summary"].get("lm"), entry["summary"].get("adam")
        if not lm or not adam:
            continue
        t_lm, t_adam = lm["reach"]["0.01"], adam["reach"]["0.01"]
        if t_lm is not None and t_adam is not None:
            verdict = "meets the 10x target" if t_adam / t_lm >= 10 else "misses the 10x target"
            lines.append(f"* {name}: LM {t_lm:.1f} s, Adam {t_adam:.1f} s: {t_adam / t_lm:.1f}x ({verdict}).")
        elif t_lm is not None:
            lines.append(f"* {name}: LM {t_lm:.1f} s; Adam never reaches 0.01 (best {adam['best_error']:.3f}, final "
                         f"{adam['final_error']:.3f} after {adam['time_s']:.0f} s).")
        else:
            lines.append(f"* {name}: LM does not reach 0.01 (final {lm['final_error']:.3f}); Adam: "
                         f"{_fmt_t(t_adam)} (final {adam['final_error']:.3f}).")
    lines += ["", "Plots (parameter error and image error against time, every repeat; the first repeat drawn solid):", ""]
    lines += [f"* `{p.relative_to(C.ROOT)}`" for p in plots]
    rend = [(n, e["renderers"]) for n, e in data["captures"].items() if e.get("renderers")]
    if rend:
        lines += ["", "### Deferred shading against the path tracer (LM, one run each, same capture)", "",
                  "| capture | renderer | total s | s / step | steps | t(0.01) s | final error | final loss | verdict |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---|"]
        for name, rr in rend:
            for kind, r in rr.items():
                lines.append(f"| {name} | {kind} | {r['time_s']:.1f} | {_fmt_s(r['step_s'])} | "
                             f"{r['steps']} | {_fmt_t(r['reach']['0.01'])} | {r['final_error']:.4f} | {r['final_loss']:.3g} | {r['status']} |")
        ratios = [rr["path"]["time_s"] / rr["deferred"]["time_s"] for _, rr in rend if "path" in rr and "deferred" in rr]
        if ratios:
            lines += ["", f"Path tracing / deferred shading, whole fit: {', '.join(f'{x:.1f}x' for x in ratios)} "
                          f"(the path tracer at the fit's 16 spp; the final check at 256 spp)."]
    bad = [f"{n}/{s}" for n, e in data["captures"].items() for s, r in e["summary"].items() if not r["finite"]]
    lines += ["", f"NaN or Inf in any result (values, uncertainty, trace, verdict): {', '.join(bad) if bad else 'none'}."]
    return "\n".join(lines) + "\n"
