"""The results file of the independent-renderer benchmark (run.py's rows)."""

from __future__ import annotations

import json
import platform
import subprocess
import time
from collections import defaultdict

from .run import SPURIOUS_LOBE, TOLERANCE

#: Issue 20's targets: the share of parameters within tolerance, by photo format.
TARGET_WITHIN = {"png": 0.90, "exr": 0.95}
SHORT = {"base_color": "base", "roughness": "rough", "metallic": "metal", "clearcoat": "coat"}


def _commit() -> str:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip() or "?"


def summary(rows: list[dict]) -> list[dict]:
    groups = defaultdict(list)
    for r in rows:
        groups[(r["source"], r["rig"], r["format"], r["fitter"])].append(r)
    out = []
    for (source, rig, fmt, fitter), rs in sorted(groups.items()):
        params = [p for r in rs for p in r.get("params", {}).values()]
        within = sum(p["within"] for p in params)
        out.append({
            "source": source, "rig": rig, "format": fmt, "fitter": fitter, "fits": len(rs),
            "failed": sum(r["status"] == "failed" for r in rs),
            "within": within, "params": len(params), "share": within / len(params) if params else None,
            "target": TARGET_WITHIN[fmt],
            "spurious": sum(bool(r.get("spurious_lobes")) for r in rs),
            "silent": sum(p["silent_miss"] for p in params),
            "statuses": dict(sorted(_count(r["status"] for r in rs).items())),
            "exit_codes": dict(sorted(_count(str(r["exit_code"]) for r in rs).items())),
        })
    return out


def _count(xs):
    c = defaultdict(int)
    for x in xs:
        c[x] += 1
    return c


def deferred_vs_path(rows: list[dict]) -> list[dict]:
    by = defaultdict(dict)
    for r in rows:
        if "params" in r:
            by[(r["source"], r["rig"], r["material"], r["format"])][r["fitter"]] = r
    out = []
    for key, fits in sorted(by.items()):
        if "path" not in fits or len(fits) < 2:
            continue
        d = next(v for k, v in fits.items() if k != "path")
        p = fits["path"]
        diffs = {}
        for name in TOLERANCE:
            a, b = d["fitted"].get(name), p["fitted"].get(name)
            if name == "base_color":
                from .run import _linear

                diffs[name] = float(max(abs(x - y) for x, y in zip(_linear(a), _linear(b))))
            else:
                diffs[name] = abs((a or 0.0) - (b or 0.0))
        out.append({"source": key[0], "rig": key[1], "material": key[2], "format": key[3],
                    "same_lobes": d["lobes"] == p["lobes"], "deferred_lobes": d["lobes"], "path_lobes": p["lobes"],
                    "diffs": diffs, "agree": all(diffs[n] <= TOLERANCE[n] for n in TOLERANCE),
                    "rms": (d["relative_rms"], p["relative_rms"])})
    return out


def _fmt_param(p: dict) -> str:
    mark = "" if p["within"] else ("**!**" if p["silent_miss"] else "*")
    return f"{p['error']:.3f}{mark} {p['flag'][:5]}"


def markdown(rows, missing, options, seconds) -> str:
    s = summary(rows)
    dvp = deferred_vs_path(rows)
    lines = [
        "# Independent-renderer benchmark (issue 20)",
        "",
        f"`python -m benchmarks.independent` at {_commit()}, {time.strftime('%Y-%m-%d %H:%M')}, "
        f"{platform.machine()}, {seconds / 60:.1f} min for {len(rows)} fits ({len(missing)} cases not rendered, skipped). "
        f"Options: `{json.dumps({k: v for k, v in options.items() if k != 'reuse'})}`.",
        "Photos by Blender Cycles 5.0.1 (Principled BSDF) and Mitsuba 3's `principled`, mapped from the truths as "
        "`benchmarks/independent/README.md` says; renders by `python -m benchmarks.independent.render`.",
        "",
        "Errors against the truth the renderer drew: base colour in linear units (largest channel), perceptual roughness, "
        f"metallic, clearcoat; tolerances {', '.join(f'{k} {v}' for k, v in TOLERANCE.items())}. A lobe the truth lacks "
        f"counts as spurious above {SPURIOUS_LOBE}. A miss is silent unless its flag is "
        "`unconstrained`/`ambiguous`/`underdetermined` or the fit is `poor_fit`.",
        "",
        "## Summary against the targets",
        "",
        "| source | rig | format | fitter | fits | within | share | target | spurious lobes | silent misses | verdicts | exit codes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for g in s:
        share = "n/a" if g["share"] is None else f"{g['share']:.0%}"
        ok = g["share"] is not None and g["share"] >= g["target"] and g["spurious"] == 0 and g["silent"] == 0
        lines.append(
            f"| {g['source']} | {g['rig']} | {g['format']} | {g['fitter']} | {g['fits']} | {g['within']}/{g['params']} | "
            f"{share}{'' if ok else ' ✗'} | {g['target']:.0%} | {g['spurious']} | {g['silent']} | "
            f"{', '.join(f'{k} {v}' for k, v in g['statuses'].items())} | {', '.join(f'{k}: {v}' for k, v in g['exit_codes'].items())} |"
        )
    lines += ["", "✗: a target missed (share, a spurious lobe or a silent miss).", ""]
    if dvp:
        agree = sum(d["agree"] and d["same_lobes"] for d in dvp)
        lines += ["## Deferred against path-traced fits of the same photos", "",
                  f"{agree} of {len(dvp)} agree (same lobes, every parameter within tolerance of each other).", "",
                  "| source | rig | material | format | lobes deferred / path | base | rough | metal | coat | RMS deferred / path |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for d in dvp:
            lobes = f"{'+'.join(d['deferred_lobes']) or '-'} / {'+'.join(d['path_lobes']) or '-'}{'' if d['same_lobes'] else ' ✗'}"
            diffs = " | ".join(f"{d['diffs'][n]:.3f}{'' if d['diffs'][n] <= TOLERANCE[n] else ' ✗'}" for n in TOLERANCE)
            lines.append(f"| {d['source']} | {d['rig']} | {d['material']} | {d['format']} | {lobes} | {diffs} | "
                         f"{d['rms'][0]:.3f} / {d['rms'][1]:.3f} |")
        lines.append("")
    lines += ["## Every fit", "",
              "Per parameter: error, `*` outside tolerance (flagged), `**!**` a silent miss; then the flag (first 5 letters). "
              "RMS: the fit's `verdict.relative_rms`; truth: the same measure of omats-fit's path-traced render of the truth "
              f"against the same photo (the model-error floor).", "",
              "| source | rig | material | format | fitter | verdict | exit | base | rough | metal | coat | spurious | RMS | truth RMS |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["source"], r["rig"], r["material"], r["format"], r["fitter"])):
        if "params" not in r:
            lines.append(f"| {r['source']} | {r['rig']} | {r['material']} | {r['format']} | {r['fitter']} | failed | {r['exit_code']} | | | | | | | |")
            continue
        params = " | ".join(_fmt_param(r["params"][n]) for n in TOLERANCE)
        spurious = ", ".join(f"{k} {v:.2f}" for k, v in r["spurious_lobes"].items()) or "-"
        truth = "n/a" if r.get("truth_relative_rms") is None else f"{r['truth_relative_rms']:.3f}"
        lines.append(f"| {r['source']} | {r['rig']} | {r['material']} | {r['format']} | {r['fitter']} | {r['status']} | "
                     f"{r['exit_code']} | {params} | {spurious} | {r['relative_rms']:.3f} | {truth} |")
    if missing:
        lines += ["", f"Not rendered ({len(missing)}): " + ", ".join(missing[:40]) + (" ..." if len(missing) > 40 else "")]
    return "\n".join(lines) + "\n"


def write_results(rows, missing, options, seconds, json_path, md_path) -> None:
    json_path.parent.mkdir(parents=True, exist_ok=True)
    data = {"commit": _commit(), "date": time.strftime("%Y-%m-%d %H:%M"), "seconds": seconds, "options": options,
            "summary": summary(rows), "deferred_vs_path": deferred_vs_path(rows), "rows": rows, "not_rendered": missing}
    json_path.write_text(json.dumps(data, indent=1) + "\n")
    md_path.write_text(markdown(rows, missing, options, seconds))
