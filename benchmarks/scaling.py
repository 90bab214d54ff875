"""Section 2: how the cost of a fit grows with resolution, photos, free
parameters and pixels; and where the time goes (cProfile)."""

from __future__ import annotations

import cProfile
import math
import pstats
import time

import numpy as np

from . import _common as C
from .solvers import one_fit

#: The free-parameter series: ``FitOptions(fit=...)`` with 1 to 8 scalar unknowns.
PARAMETER_SETS = (
    ("roughness",),
    ("roughness", "metallic"),
    ("roughness", "metallic", "clearcoat"),
    ("roughness", "metallic", "clearcoat", "clearcoat_roughness"),
    ("base_color", "roughness", "metallic"),
    ("base_color", "roughness", "metallic", "clearcoat"),
    ("base_color", "roughness", "metallic", "clearcoat", "clearcoat_roughness"),
    ("base_color", "roughness", "metallic", "clearcoat", "clearcoat_roughness", "sheen"),
)
#: The truth for that series; each set's capture holds the rest at the fit's
#: held values (omats_fit.fitting.common_fit.HELD, LOBE_START), so that only the free ones are unknown.
PARAMETER_TRUTH = {"base_color": (0.6, 0.3, 0.2), "metallic": 0.0, "roughness": 0.35, "clearcoat": 0.7,
                   "clearcoat_roughness": 0.15, "sheen": 0.4}
RESOLUTION_TRUTH = {"base_color": (0.75, 0.55, 0.3), "metallic": 1.0, "roughness": 0.4}
PHOTO_TRUTH = {"base_color": (0.3, 0.5, 0.7), "metallic": 0.0, "roughness": 0.35}


def settings(quick: bool) -> dict:
    if quick:
        return {"resolutions": [64, 128, 256], "photos": [1, 4, 16], "photo_size": 32, "parameter_sets": [1, 4, 8],
                "parameter_size": 48, "repeats": 1, "spp": 128}
    return {"resolutions": [64, 128, 256, 512], "photos": [1, 3, 6, 12, 24, 48, 96], "photo_size": 32,
            "parameter_sets": list(range(1, 9)), "parameter_size": 96, "repeats": 3, "spp": 256}


def _light_stage(n: int, size: int) -> str:
    """A capture.toml: an orthographic camera above a sphere, ``n`` photos,
    each lit by one directional light on a spiral over the upper hemisphere."""
    text = ('[sample]\nshape = "sphere"\nradius = 1.0\n\n[camera]\ntype = "orthographic"\nposition = [0.0, 0.0, 5.0]\n'
            f'up = [0.0, 1.0, 0.0]\nhalf_width = 1.1\nwidth = {size}\nheight = {size}\n')
    golden = math.pi * (3 - math.sqrt(5))
    for i in range(n):
        z = 0.35 + 0.6 * (i + 0.5) / n  # cos of the light's angle from the camera axis
        a = golden * i
        r = math.sqrt(1 - z * z)
        d = [round(-r * math.cos(a), 5), round(-r * math.sin(a), 5), round(-z, 5)]
        text += f'\n[[photo]]\nfile = "light_{i}.exr"\n[[photo.light]]\ntype = "directional"\ndirection = {d}\nirradiance = [3.0, 3.0, 3.0]\n'
    return text


def _count(names) -> int:
    return sum(3 if n == "base_color" else 1 for n in names)


def _set_truth(names) -> dict:
    """The truth for a parameter set: free values from PARAMETER_TRUTH, the rest where the fit holds them."""
    from omats_fit.fitting.types import HELD, LOBE_START

    truth = {"base_color": (1.0, 1.0, 1.0), "metallic": HELD["metallic"], "roughness": HELD["roughness"]}
    for name in ("base_color", "metallic", "roughness"):
        if name in names:
            truth[name] = PARAMETER_TRUTH[name]
    if {"clearcoat", "clearcoat_roughness"} & set(names):
        truth.update(LOBE_START["clearcoat"])
        truth.update({n: PARAMETER_TRUTH[n] for n in ("clearcoat", "clearcoat_roughness") if n in names})
    if "sheen" in names:
        truth.update({k: v for k, v in LOBE_START["sheen"].items()})
        truth["sheen"] = PARAMETER_TRUTH["sheen"]
    return {k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in truth.items()}


def _point(capture, truth, resolution, repeats, fit=None) -> dict:
    import omats_fit

    runs = []
    for _ in range(repeats):
        try:
            r = one_fit_with(capture, truth, resolution, fit)
        except Exception as exc:  # a crash of the fit: recorded, reported as a bug
            return {"crash": f"{type(exc).__name__}: {exc}"[:300], "step_s": None, "reach_001": None, "time_s": None,
                    "steps": None, "pixels": None, "final_error": None, "status": ["crash"], "times": []}
        runs.append(r)
    return {
        "step_s": C.median([r["step_s"] for r in runs]),
        "reach_001": C.median([r["reach"]["0.01"] for r in runs]) if all(r["reach"]["0.01"] is not None for r in runs) else None,
        "time_s": C.median([r["time_s"] for r in runs]),
        "steps": C.median([r["steps"] for r in runs]),
        "pixels": runs[0]["pixels"],
        "final_error": C.median([r["final_error"] for r in runs]),
        "status": sorted({r["status"] for r in runs}),
        "times": [r["time_s"] for r in runs],
    }


def one_fit_with(capture, truth, resolution, fit=None) -> dict:
    """:func:`benchmarks.solvers.one_fit`, with a ``fit`` set and the pixel count."""
    import omats_fit

    tr = C.Trajectory()
    with tr.attach():
        tr.start()
        result, targets = omats_fit.fit_capture(capture, omats_fit.FitOptions(fit=fit), resolution=resolution, progress=tr.progress)
        total = time.perf_counter() - tr.t0
    curve = C.error_curve(tr.points, truth, total, result.values)
    offset = total - result.time_s
    trace = [{**e, "time_s": e["time_s"] + offset} for e in result.trace]
    return {"time_s": total, "step_s": C.step_time(trace), "reach": {"0.01": C.time_to(curve, 0.01)}, "steps": result.steps,
            "pixels": int(sum(int(np.sum(t.weight > 0)) for t in targets)), "final_error": curve[-1][1],
            "status": result.verdict.get("status")}


def exponent(xs, ys) -> float | None:
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x and y]
    if len(pts) < 2:
        return None
    a, b = np.array(pts).T
    return float(np.polyfit(a, b, 1)[0])


def run(quick: bool = False, log=print) -> dict:
    import omats_fit

    s = settings(quick)
    out = {"machine": C.machine(), "settings": s}

    # Resolution: one capture rendered at the largest size, fitted at each.
    top = max(s["resolutions"])
    paths = C.capture_for("scaling/resolution", RESOLUTION_TRUTH, "three_points", ("exr",), size=top, spp=s["spp"])
    capture = omats_fit.load_capture(paths["exr"])
    one_fit_with(capture, RESOLUTION_TRUTH, min(s["resolutions"]))  # warm-up
    res = {}
    for r in s["resolutions"]:
        res[r] = _point(capture, RESOLUTION_TRUTH, r, s["repeats"] if r < 512 else 1)
        log(f"  resolution {r}: {res[r]}")
    out["resolution"] = res

    # Photos: a light stage with n photos of photo_size px each.
    photos = {}
    for n in s["photos"]:
        directory = C.WORK / "scaling" / f"photos_{n}"
        directory.mkdir(parents=True, exist_ok=True)
        rig = directory.parent / f"light_stage_{n}.toml"
        rig.write_text(_light_stage(n, s["photo_size"]))
        paths = C.capture_for(f"scaling/photos_{n}", PHOTO_TRUTH, str(rig), ("exr",), spp=s["spp"])
        capture = omats_fit.load_capture(paths["exr"])
        photos[n] = _point(capture, PHOTO_TRUTH, s["photo_size"], s["repeats"] if n < 48 else 1)
        log(f"  photos {n}: {photos[n]}")
    out["photos"] = photos

    # Free parameters.
    params = {}
    for k in s["parameter_sets"]:
        names = PARAMETER_SETS[k - 1]
        truth = _set_truth(names)
        paths = C.capture_for(f"scaling/params_{k}", truth, "three_points", ("exr",), size=s["parameter_size"], spp=s["spp"])
        capture = omats_fit.load_capture(paths["exr"])
        params[k] = {**_point(capture, truth, s["parameter_size"], s["repeats"], fit=names), "names": list(names), "count": _count(names)}
        log(f"  parameters {k}: {params[k]}")
    out["parameters"] = params

    # Exponents (time per step against pixels).
    out["exponents"] = {
        "resolution_step": exponent([v["pixels"] for v in res.values()], [v["step_s"] for v in res.values()]),
        "resolution_step_top": exponent([v["pixels"] for v in list(res.values())[-2:]], [v["step_s"] for v in list(res.values())[-2:]]),
        "resolution_total": exponent([v["pixels"] for v in res.values()], [v["time_s"] for v in res.values()]),
        "photos_step": exponent(list(photos), [v["step_s"] for v in photos.values()]),
        "photos_step_top": exponent(list(photos)[-2:], [v["step_s"] for v in list(photos.values())[-2:]]),
        "photos_total": exponent(list(photos), [v["time_s"] for v in photos.values()]),
        "parameters_step": exponent([v["count"] for v in params.values() if v["step_s"]], [v["step_s"] for v in params.values() if v["step_s"]]),
    }
    out["profiles"] = {
        "128 px, 1 photo": profile(C.WORK / "scaling" / "resolution" / "exr", 128),
        f"{top} px, 1 photo": profile(C.WORK / "scaling" / "resolution" / "exr", top),
        f"{max(s['photos'])} photos of {s['photo_size']} px": profile(C.WORK / "scaling" / f"photos_{max(s['photos'])}" / "exr", s["photo_size"]),
    }
    return out


# ---- Profile -------------------------------------------------------------------

CATEGORIES = (
    ("render and Jacobian (forward/, Mitsuba, Dr.Jit kernels)", ("/forward/", "/mitsuba/", "/drjit/")),
    ("solver step (optimistix, lineax, equinox, JAX dispatch and tracing)", ("/jax/", "/jaxlib/", "/optimistix/", "/lineax/", "/equinox/", "/jaxtyping/")),
    ("residuals, projection, Jacobian assembly (NumPy in _objective, _search)", ("omats_fit/fitting/objective.py", "omats_fit/fitting/search.py")),
    ("solve loop (omats_fit/fitting/solve.py, Python)", ("omats_fit/fitting/solve.py",)),
    ("photos, targets, verdict, pipeline (Python, NumPy, scikit-image)", ("omats_fit/", "/skimage/", "/scipy/")),
)


def _category(filename: str) -> str:
    for name, keys in CATEGORIES:
        if any(k in filename for k in keys):
            return name
    return "other Python (NumPy internals, stdlib)"


def profile(capture_dir, resolution: int) -> dict:
    """Seconds of one default fit per category: each function's own time
    (cProfile's tottime); a C function's, NumPy's or the standard library's
    charged to the category of the caller that spent most time in it."""
    import omats_fit

    capture = omats_fit.load_capture(capture_dir)
    omats_fit.fit_capture(capture, omats_fit.FitOptions(), resolution=resolution)  # warm
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    omats_fit.fit_capture(capture, omats_fit.FitOptions(), resolution=resolution)
    prof.disable()
    total = time.perf_counter() - t0
    stats = pstats.Stats(prof).stats
    memo: dict = {}

    def resolve(func, depth=0) -> str:
        """A function's category; for NumPy internals, the standard library
        and C functions, that of the caller that spent most time in it."""
        if func in memo:
            return memo[func]
        category = _category(func[0]) if func[0] != "~" else None
        if (category is None or category.startswith("other")) and depth < 8:
            callers = stats.get(func, (0, 0, 0, 0, {}))[4]
            if callers:
                caller = max(callers.items(), key=lambda kv: kv[1][3])[0]
                category = resolve(caller, depth + 1)
        memo[func] = category or _category("~")
        return memo[func]

    out: dict[str, float] = {}
    for func, (_, _, tt, _, _) in stats.items():
        out[resolve(func)] = out.get(resolve(func), 0.0) + tt
    return {"total_s": total, "categories": dict(sorted(out.items(), key=lambda kv: -kv[1]))}


# ---- Report ----------------------------------------------------------------------


def plot(data: dict, directory) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    series = [
        ("resolution (px, longest side)", data["resolution"], lambda k: int(k)),
        ("photos", data["photos"], lambda k: int(k)),
        ("free parameters (scalars)", data["parameters"], lambda k: data["parameters"][k]["count"]),
    ]
    for ax, (label, pts, xof) in zip(axes, series):
        xs = [xof(k) for k in pts]
        ax.plot(xs, [_nan(v["step_s"]) for v in pts.values()], "o-", label="time per step")
        ax.plot(xs, [_nan(v["reach_001"]) for v in pts.values()], "s--", label="time to error 0.01")
        ax.plot(xs, [_nan(v["time_s"]) for v in pts.values()], "^:", label="whole fit")
        ax.set(xscale="log", yscale="log", xlabel=label, ylabel="seconds")
        ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.legend(fontsize=7)
    ax = axes[3]
    for name, pts in (("resolution", data["resolution"]), ("photos", data["photos"])):
        ok = [v for v in pts.values() if v["pixels"] and v["step_s"]]
        ax.plot([v["pixels"] for v in ok], [v["step_s"] for v in ok], "o-", label=f"time per step ({name} series)")
    x = np.array([min(v["pixels"] for v in data["resolution"].values()), max(v["pixels"] for v in data["resolution"].values())])
    y0 = list(data["resolution"].values())[0]["step_s"]
    ax.plot(x, y0 * x / x[0], "k:", lw=0.8, label="linear")
    ax.set(xscale="log", yscale="log", xlabel="pixels fitted (all photos)", ylabel="seconds per step")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = directory / "scaling.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [path]


def _g(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _nan(x):
    return np.nan if x is None else x


def _e(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def markdown(data: dict, plots: list) -> str:
    s, m, e = data["settings"], data["machine"], data["exponents"]
    f = lambda x: "never" if x is None else f"{x:.2f}"  # noqa: E731
    lines = [
        "## 2. How the cost grows",
        "",
        f"Measured {m['date']} ({m['cores']} shared cores, load {m['load_1min']}), LM, deferred shading, EXR photos; medians of "
        f"{s['repeats']} fits (1 at 512 px and at 48 or more photos). *Pixels* are the pixels the fit compares (the sample's "
        "silhouette at the fitting resolution, all photos).",
        "",
        "| series | value | pixels | s / step | t(0.01) s | whole fit s | steps | final error | verdict |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    def row(label, value, v):
        status = ", ".join(v["status"]) + (f" ({v['crash']})" if v.get("crash") else "")
        return (f"| {label} | {value} | {_g(v['pixels'], 'd')} | {_g(v['step_s'], '.3f')} | {f(v['reach_001'])} | "
                f"{_g(v['time_s'], '.1f')} | {_g(v['steps'], '.0f')} | {_g(v['final_error'], '.4f')} | {status} |")

    for label, pts in (("resolution (px)", data["resolution"]), ("photos", data["photos"])):
        for k, v in pts.items():
            lines.append(row(label, k, v))
    for k, v in data["parameters"].items():
        lines.append(row("free parameters", f"{v['count']} ({', '.join(v['names'])})", v))
    def top_total(pts):
        vals = [v for v in pts.values() if v["pixels"] and v["time_s"]]
        return exponent([v["pixels"] for v in vals[-2:]], [v["time_s"] for v in vals[-2:]])

    lines += [
        "",
        f"Whole fit between the two largest sizes: {_e(top_total(data['resolution']))} (resolution), "
        f"{_e(top_total(data['photos']))} (photos).",
        "",
        f"Fitted exponents (log-log slope of seconds per step against pixels): resolution series {_e(e['resolution_step'])} "
        f"over {min(s['resolutions'])}-{max(s['resolutions'])} px ({_e(e['resolution_step_top'])} between the two largest; the "
        f"whole fit {_e(e['resolution_total'])}); photos series {_e(e['photos_step'])} over {min(s['photos'])}-{max(s['photos'])} "
        f"photos ({_e(e['photos_step_top'])} between the two largest; whole fit {_e(e['photos_total'])}); free parameters: "
        f"{_e(e['parameters_step'])} against their count.",
        "",
        "Where one fit's time goes (cProfile, own time per function; C functions, NumPy and the standard library charged to "
        "the category of their main caller; Dr.Jit kernels run when their results are read, inside the render and Jacobian; the profiler "
        "itself slows Python-heavy code, so shares matter more than totals):",
        "",
    ]
    for name, p in data["profiles"].items():
        total = p["total_s"]
        top = "; ".join(f"{k} {v:.1f} s ({100 * v / total:.0f} %)" for k, v in list(p["categories"].items())[:4])
        lines.append(f"* {name}, {total:.1f} s: {top}.")
    tops = {}
    for name, p in data["profiles"].items():
        k, v = next(iter(p["categories"].items()))
        tops[name] = (k, 100 * v / p["total_s"])
    if tops:
        lines += ["", "**What dominates:** " + "; ".join(f"{name}: {k.split(' (')[0]} ({share:.0f} %)" for name, (k, share) in tops.items())
                  + ". The time per step grows more slowly than the pixels where fixed per-call costs (kernel launches, "
                  "Python per view and per parameter, the JAX step) are a large part of a step; the exponent between the two "
                  "largest sizes shows the trend once the pixels dominate."]
    lines += ["", f"Plot: `{plots[0].relative_to(C.ROOT)}`." if plots else ""]
    return "\n".join(lines) + "\n"
