"""Section 4: seeded random round trips (issue 8's proof)."""

from __future__ import annotations

import time

import numpy as np

from . import _common as C

PARAMS = ("base_color", "roughness", "metallic", "clearcoat", "clearcoat_roughness", "sheen")


def settings(quick: bool) -> dict:
    if quick:
        return {"materials": 3, "rigs": {"three_points": 48, "envmap": 48}, "variants": ["exr", "png"],
                "extra_variants": ["jpeg", "noisy"], "extra_materials": 1, "spp": 256}
    return {"materials": 10, "rigs": {"three_points": 96, "envmap": 96, "multiview": 64},
            "variants": ["exr", "png"], "extra_variants": ["jpeg", "noisy"], "extra_materials": 3, "spp": 512}


def fit_one(capture_dir, truth: dict, resolution: int) -> dict:
    import omats_fit
    from . import roundtrip_harness as rt

    capture = omats_fit.load_capture(capture_dir)
    t0 = time.perf_counter()
    try:
        result, _ = omats_fit.fit_capture(capture, omats_fit.FitOptions(), resolution=resolution)
    except Exception as exc:  # a crash is a finding
        return {"crash": f"{type(exc).__name__}: {exc}"[:300], "time_s": time.perf_counter() - t0, "scores": []}
    elapsed = time.perf_counter() - t0
    scores = rt.score(truth, result)
    misses = [s for s in scores if s.tolerance is not None and s.error > s.tolerance]
    truth_loss = fit_loss = None
    if misses:
        truth_loss, fit_loss = rt.losses(capture_dir, [truth, result.values], resolution,
                                         None if result.gain is None else [1.0, result.gain])
    return {
        "time_s": elapsed,
        "status": result.verdict.get("status"),
        "relative_rms": result.verdict.get("relative_rms"),
        "noise_floor": result.verdict.get("noise_floor"),
        "parameters": result.verdict.get("parameters", {}),
        "ambiguous_with": result.verdict.get("ambiguous_with", []),
        "values": result.values,
        "fitted": result.fitted,
        "left_out": list(result.left_out),
        "scores": [s.__dict__ for s in scores],
        "truth_loss": truth_loss,
        "fit_loss": fit_loss,
        "finite": C.finite_json({"values": result.values, "uncertainty": result.uncertainty, "trace": result.trace,
                                 "verdict": result.verdict, "final_loss": result.final_loss}),
        "non_finite": C.non_finite_paths({"values": result.values, "uncertainty": result.uncertainty,
                                          "verdict": result.verdict, "final_loss": result.final_loss}),
    }


def run(quick: bool = False, log=print) -> dict:
    from . import roundtrip_harness as rt

    s = settings(quick)
    out = {"machine": C.machine(), "settings": s, "fits": []}
    for rig, size in s["rigs"].items():
        for seed in range(s["materials"]):
            truth = rt.random_material(seed)
            variants = list(s["variants"]) + (list(s["extra_variants"]) if seed < s["extra_materials"] else [])
            paths = C.capture_for(f"roundtrip/{rig}/{seed}", truth, rig, variants, size=size, spp=s["spp"], seed=seed)
            for variant in variants:
                r = fit_one(paths[variant], truth, size)
                r.update(rig=rig, seed=seed, variant=variant, truth=truth, clipped=rt.clipped_fraction(paths[variant]),
                         label=rt.describe(truth))
                out["fits"].append(r)
                kinds = [x["kind"] for x in r["scores"]]
                log(f"  {rig:14s} seed {seed:2d} {variant:5s} {r.get('time_s', 0):5.1f} s {r.get('status')}: "
                    f"{kinds.count('within')} within, {kinds.count('flagged')} flagged, {kinds.count('silent')} silent"
                    + (f" CRASH {r['crash']}" if "crash" in r else ""))
    return out


# ---- Tables ------------------------------------------------------------------


def _scores(fits, name=None, counted_only=True):
    for f in fits:
        for x in f["scores"]:
            if (name is None or x["name"] == name) and (x["counted"] or not counted_only):
                yield f, x


def table(fits: list[dict]) -> list[str]:
    lines = ["| parameter | counted / scored | median error | 90th pct | within tolerance | flagged misses | silent misses | truth within 2 sigma |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name in (*PARAMS, "sheen_color", "sheen_roughness"):
        scored = [x for _, x in _scores(fits, name, counted_only=False)]
        counted = [x for x in scored if x["counted"]]
        if not scored:
            continue
        errs = [x["error"] for x in counted] or [np.nan]
        within = sum(x["kind"] == "within" for x in counted)
        flagged = sum(x["kind"] == "flagged" for x in counted)
        silent = sum(x["kind"] == "silent" for x in counted)
        sig = [x for x in counted if x["sigma"] is not None and np.isfinite(x["sigma"])]
        cover = sum(x["error"] <= 2 * x["sigma"] for x in sig)
        tol = "no tolerance" if counted and counted[0]["tolerance"] is None else None
        frac = f"{within}/{len(counted)} ({100 * within / len(counted):.0f} %)" if counted and not tol else (tol or "-")
        lines.append(f"| {name} | {len(counted)} / {len(scored)} | {np.median(errs):.4f} | {np.percentile(errs, 90):.4f} | {frac} | "
                     f"{flagged} | {silent} | {f'{cover}/{len(sig)}' if sig else '-'} |")
    counted = [x for _, x in _scores(fits) if x["tolerance"] is not None]
    within = sum(x["kind"] == "within" for x in counted)
    sig = [x for x in counted if x["sigma"] is not None and np.isfinite(x["sigma"])]
    cover = sum(x["error"] <= 2 * x["sigma"] for x in sig)
    if counted:
        lines.append(f"| **all counted** | {len(counted)} | | | **{within}/{len(counted)} ({100 * within / len(counted):.0f} %)** | "
                     f"{sum(x['kind'] == 'flagged' for x in counted)} | **{sum(x['kind'] == 'silent' for x in counted)}** | "
                     f"{cover}/{len(sig)} ({100 * cover / max(len(sig), 1):.0f} %) |")
    return lines


def _v(v) -> str:
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(f"{c:.3f}" for c in v) + ")"
    return f"{v:.3f}"


def markdown(data: dict, plots: list) -> str:
    s, m = data["settings"], data["machine"]
    fits = data["fits"]
    lines = [
        "## 4. Seeded random round trips (issue 8)",
        "",
        f"Measured {m['date']}. Materials `benchmarks.roundtrip_harness.random_material(seed)` for seeds 0-{s['materials'] - 1} (the whole "
        "Common box: 55 % dielectric, 35 % metal, 10 % between; sRGB brightness 0.03-0.95; roughness 0.02-1; a coat in 30 %, "
        "sheen in 30 % of dielectrics and 10 % of the rest), path-traced at "
        f"{s['spp']} spp into the rigs {', '.join(f'`configs/rigs/{r}.toml` ({px} px)' for r, px in s['rigs'].items())}, "
        "fitted with `fit_capture(capture, FitOptions())` (all defaults, deferred shading) at the photo's size. Photos: "
        "`exr` linear; `png` 8-bit sRGB, highlights clipped at 1.0; for the first "
        f"{s['extra_materials']} seeds also `jpeg` (quality 85) and `noisy` (shot noise of a 4000 e- full well and read noise "
        "0.002, then 8-bit PNG).",
        "",
        "Errors are in the units a `.mat` file writes: sRGB-encoded base colour (largest channel), perceptual roughness. "
        "Tolerances: base colour 0.02, roughness 0.03, metallic 0.05, clearcoat 0.05, clearcoat roughness 0.05, sheen 0.05. "
        "A parameter is *counted* when the fit frees it and the verdict does not call it `unconstrained` or `ambiguous`; "
        "a lobe's weight the fit leaves out is scored (as 0) but not counted, nor is a lobe's roughness or colour when the "
        "truth has no such lobe. A counted miss is *flagged* when the verdict is `poor_fit`, *silent* when it is `ok`. "
        "*Truth within 2 sigma*: the fraction of counted parameters whose error is at most twice the reported uncertainty "
        "(issue 8 asks for 80 %).",
        "",
    ]
    for variant in ("exr", "png", "jpeg", "noisy"):
        sel = [f for f in fits if f["variant"] == variant]
        if not sel:
            continue
        lines += [f"### {variant}: all rigs ({len(sel)} fits; target {'95' if variant == 'exr' else '90'} % within)" if variant in ("exr", "png")
                  else f"### {variant}: all rigs ({len(sel)} fits)", ""] + table(sel) + [""]
    lines += ["### Per rig and photo type", "", "| rig | photos | fits | counted within | flagged | silent | ok / poor_fit | median s |",
              "|---|---|---:|---:|---:|---:|---|---:|"]
    for rig in s["rigs"]:
        for variant in ("exr", "png", "jpeg", "noisy"):
            sel = [f for f in fits if f["rig"] == rig and f["variant"] == variant]
            if not sel:
                continue
            counted = [x for _, x in _scores(sel) if x["tolerance"] is not None]
            w = sum(x["kind"] == "within" for x in counted)
            ok = sum(f.get("status") == "ok" for f in sel)
            lines.append(f"| {rig} | {variant} | {len(sel)} | {w}/{len(counted)} ({100 * w / max(len(counted), 1):.0f} %) | "
                         f"{sum(x['kind'] == 'flagged' for x in counted)} | {sum(x['kind'] == 'silent' for x in counted)} | "
                         f"{ok} / {len(sel) - ok} | {C.median([f['time_s'] for f in sel]):.1f} |")
    silent = [(f, x) for f, x in _scores(fits) if x["kind"] == "silent"]
    lines += ["", f"### Silent misses ({len(silent)}): wrong answers under a plain `ok`", "",
              "Each is a bug to fix or an ambiguity the verdict should state. *Loss truth / fit* below 0.8: the search "
              "missed a better answer; near 1: the photos cannot tell the two apart (an ambiguity not reported).", "",
              "| rig | seed | photos | truth | parameter | truth value | fitted | error | status | loss truth / fit |",
              "|---|---:|---|---|---|---|---|---:|---|---:|"]
    for f, x in silent:
        ratio = "-" if not f.get("fit_loss") else f"{f['truth_loss'] / f['fit_loss']:.2f}"
        lines.append(f"| {f['rig']} | {f['seed']} | {f['variant']} | {f['label']} | {x['name']} | {_v(x['truth'])} | {_v(x['value'])} | "
                     f"{x['error']:.3f} | {x['status']} | {ratio} |")
    flagged = [(f, x) for f, x in _scores(fits) if x["kind"] == "flagged"]
    if flagged:
        lines += ["", f"Flagged misses ({len(flagged)}, verdict poor_fit): "
                  + "; ".join(f"{f['rig']} seed {f['seed']} {f['variant']} {x['name']} {x['error']:.3f}" for f, x in flagged) + "."]
    lobes = [(f, x) for f, x in _scores(fits, counted_only=False) if x["status"] == "left_out" and x["tolerance"] and x["error"] > x["tolerance"]]
    if lobes:
        lines += ["", f"Lobes the truth has but the fit left out ({len(lobes)}, not counted above): "
                  + "; ".join(f"{f['rig']} seed {f['seed']} {f['variant']} {x['name']} {_v(x['truth'])}"
                              + (f" (loss truth / fit {f['truth_loss'] / f['fit_loss']:.2f})" if f.get("fit_loss") else "")
                              for f, x in lobes) + "."]
    crashes = [f for f in fits if "crash" in f]
    bad = [f for f in fits if not f.get("finite", True)]
    lines += ["", f"Crashes: {len(crashes)}" + ("".join(f"; {f['rig']} seed {f['seed']} {f['variant']}: {f['crash']}" for f in crashes)) + ". "
              f"Results with NaN or Inf: {len(bad)}" + ("".join(f"; {f['rig']} seed {f['seed']} {f['variant']} ({', '.join(f['non_finite'][:4])})" for f in bad)) + "."]
    return "\n".join(lines) + "\n"


def plot(data: dict, directory) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fits = data["fits"]
    fig, axes = plt.subplots(1, len(PARAMS), figsize=(16, 3.4))
    marks = {"within": ("o", "C2"), "flagged": ("s", "C1"), "silent": ("X", "C3"), "not counted": (".", "0.6")}
    for ax, name in zip(axes, PARAMS):
        for kind, (mk, col) in marks.items():
            pts = [(np.max(np.atleast_1d(x["truth"])), x["error"]) for _, x in _scores(fits, name, counted_only=False) if x["kind"] == kind]
            if pts:
                a, b = zip(*pts)
                ax.scatter(a, [max(e, 1e-4) for e in b], marker=mk, color=col, s=18, label=kind)
        from .roundtrip_harness import TOLERANCES

        ax.axhline(TOLERANCES[name], color="k", lw=0.6, ls=":")
        ax.set(yscale="log", xlabel=f"truth {name}" + (" (largest channel, sRGB)" if name == "base_color" else ""),
               ylabel="error" if name == PARAMS[0] else None, ylim=(1e-4, 1.5))
    axes[0].legend(fontsize=7)
    fig.suptitle("Round trips: error per parameter against its true value (all rigs and photo types; dotted: tolerance)", fontsize=9)
    fig.tight_layout()
    path = directory / "roundtrip_errors.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [path]
