"""Section 3: stiff and extreme cases (issue 11), through the command line."""

from __future__ import annotations

import time

from . import _common as C


def settings(quick: bool) -> dict:
    return {"size": 48 if quick else 96, "spp": 256 if quick else 512}


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_")


def run(quick: bool = False, log=print) -> dict:
    import shutil

    from . import roundtrip_harness as rt

    s = settings(quick)
    out = {"machine": C.machine(), "settings": s, "cases": []}
    for case in rt.STIFF_CASES:
        directory = C.WORK / "stiff" / _slug(case.name)
        shutil.rmtree(directory, ignore_errors=True)
        t0 = time.perf_counter()
        r = rt.run_case(case, directory, size=s["size"], spp=s["spp"])
        v = r.report.get("verdict", {})
        entry = {
            "name": case.name, "truth": case.truth, "rig": case.rig, "variant": case.variant, "fit": case.fit,
            "photo_extra": case.photo_extra, "note": case.note, "renderer": case.renderer, "exit_code": r.exit_code, "outcome": r.outcome,
            "error": r.error, "material": r.report.get("material", {}), "status": v.get("status"),
            "parameters": v.get("parameters", {}), "notes": v.get("notes", []), "ambiguous_with": v.get("ambiguous_with", []),
            "left_out": r.report.get("left_out", {}), "exposure_gain": r.report.get("exposure_gain"),
            "non_finite": r.non_finite, "jacobian_finite": r.jacobian_finite, "finite": r.finite,
            "misses": [{"name": x.name, "truth": x.truth, "value": x.value, "error": x.error, "status": x.status}
                       for x in r.scores if x.tolerance is not None and x.error > x.tolerance],
            "truth_loss": r.truth_loss, "fit_loss": r.fit_loss, "time_s": time.perf_counter() - t0,
        }
        out["cases"].append(entry)
        log(f"  {case.name:32s} exit {r.exit_code} {r.outcome:14s} finite {r.finite}  {entry['time_s']:.0f} s")
    return out


def _short(values: dict) -> str:
    parts = []
    for k, v in values.items():
        if isinstance(v, (list, tuple)):
            parts.append(f"{k} ({', '.join(f'{c:.2f}' for c in v)})")
        else:
            parts.append(f"{k} {v:.3g}")
    return "; ".join(parts)


def markdown(data: dict, plots: list) -> str:
    s, m = data["settings"], data["machine"]
    lines = [
        "## 3. Stiff and extreme cases",
        "",
        f"Measured {m['date']}. Each case: the truth path-traced at {s['spp']} spp into a {s['size']} px photo of its rig, "
        f"fitted by the command line (`omats-fit DIR --out --report --resolution {s['size']}`, `--fit` where shown), the report "
        "read back. *Finite*: the report is strict JSON (no NaN, no Infinity) and the deferred renderer's image and Jacobian "
        "are finite at the answer and at the truth. *Outcome*: `within` (every parameter within issue 8's tolerance), "
        "`explicit` (a miss, and exit 3 / poor_fit, or the missed parameters ambiguous or unconstrained), `at bound only` "
        "(a miss flagged only by `at_bound`, which issue 11 counts as explicit though the value is wrong), `left out` (a lobe "
        "the truth has was left out, and the truth explains the photos no better), `silent` (a wrong answer under ok and "
        "exit 0). *Loss truth / fit*: the fit's own loss at the truth over its loss at the answer (deferred shading): "
        "below 0.8 the search missed a better answer; near 1 or above, the photos cannot tell the two apart.",
        "",
        "The cases are `benchmarks.roundtrip_harness.STIFF_CASES`; `tests/test_roundtrip.py` runs each as a test.",
        "",
        "| case | truth | result | verdict (exit) | parameters | misses | loss truth / fit | finite | outcome |",
        "|---|---|---|---|---|---|---:|---|---|",
    ]
    for c in data["cases"]:
        params = ", ".join(f"{k}: {v}" for k, v in c["parameters"].items())
        misses = "; ".join(f"{x['name']} {x['error']:.3f} ({x['status']})" for x in c["misses"]) or "-"
        ratio = "-" if not c.get("fit_loss") else f"{c['truth_loss'] / c['fit_loss']:.2f}"
        result = _short(c["material"]) + (f"; gain {c['exposure_gain']:.3g}" if c.get("exposure_gain") else "")
        finite = "yes" if c["finite"] else f"**no** ({', '.join(c['non_finite'][:3])}{'' if c['jacobian_finite'] else ', Jacobian'})"
        outcome = f"**{c['outcome']}**" if c["outcome"] in ("silent", "crash") else c["outcome"]
        extra = (f" {c['photo_extra']}" if c["photo_extra"] else "") + (f", {c['renderer']} photo" if c.get("renderer", "path") != "path" else "")
        lines.append(
            f"| {c['name']} ({c['rig']}, {c['variant']}{extra}{', fit ' + ','.join(c['fit']) if c['fit'] else ''}) | "
            f"{_short(c['truth'])} | {result or c['error']} | {c['status']} ({c['exit_code']}) | {params} | {misses} | {ratio} | "
            f"{finite} | {outcome} |"
        )
    silent = [c["name"] for c in data["cases"] if c["outcome"] in ("silent", "crash")]
    bad = [c["name"] for c in data["cases"] if not c["finite"]]
    lines += ["", f"Silent wrong answers or crashes: {', '.join(silent) if silent else 'none'}. "
                  f"NaN or Inf: {', '.join(bad) if bad else 'none'}."]
    notes = [(c["name"], n) for c in data["cases"] for n in c["notes"]]
    if notes:
        lines += ["", "Verdict notes:", ""] + [f"* {name}: {n}" for name, n in notes]
    return "\n".join(lines) + "\n"
