"""What every benchmark section shares: the machine, the clock, captures from
the seeded generator, the trajectory recorder and the result files."""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
PLOTS = ROOT / "benchmarks" / "plots"
#: Captures and fits are written here (git-ignored ``out/``).
WORK = ROOT / "out" / "benchmarks"


def machine() -> dict:
    """Where the numbers come from."""
    import drjit
    import jax
    import mitsuba

    from omats_fit import forward

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = "?"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "load_1min": round(load, 2),
        "variant": forward.use_variant(),
        "mitsuba": mitsuba.__version__,
        "drjit": drjit.__version__,
        "jax": jax.__version__,
        "python": platform.python_version(),
        "commit": commit,
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }


def median(xs):
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return statistics.median(xs) if xs else None


def _results_dir(section: str) -> Path:
    """Quick runs' results stay out of the repository (``out/``)."""
    return WORK / "results" if section.endswith("_quick") else RESULTS


def save(section: str, data: dict) -> Path:
    directory = _results_dir(section)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{section}.json"
    path.write_text(json.dumps(data, indent=1, default=_jsonable) + "\n")
    return path


def load(section: str) -> dict | None:
    path = _results_dir(section) / f"{section}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _jsonable(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(f"not JSON: {type(x)}")


def finite_json(obj) -> bool:
    """Whether ``obj`` serialises to strict JSON (no NaN, no Infinity)."""
    try:
        json.dumps(obj, allow_nan=False, default=_jsonable)
        return True
    except ValueError:
        return False


def non_finite_paths(obj, path: str = "") -> list[str]:
    """Where in ``obj`` (nested dicts and lists) a NaN or an Inf sits."""
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += non_finite_paths(v, f"{path}.{k}" if path else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            out += non_finite_paths(v, f"{path}[{i}]")
    elif isinstance(obj, np.ndarray):
        if not np.all(np.isfinite(obj)):
            out.append(path)
    elif isinstance(obj, float) and not math.isfinite(obj):
        out.append(path)
    return out


# ---- Trajectories ------------------------------------------------------------


class Trajectory:
    """Records the fit's current estimate over wall time, without changing it.

    Inside :meth:`attach`, ``omats_fit.fitting.phases``'s calls of ``grid_search``,
    ``solve`` and ``adam_solve`` are wrapped (the originals run unchanged):
    after the search, and after every solver step, the point the solver holds
    (its lowest loss so far, and the parameters of that loss) is recorded with
    the time. The fit's phase names come from its progress callback.

    The *estimate at time t* is the lowest-loss point recorded up to t: what a
    fit stopped at t would have in hand (every phase minimises the same loss;
    the first solve's points replace the search's regardless, since Adam's
    path-traced loss is not comparable with the search's deferred one).
    The fit's final answer (after lobe selection and the metal/dielectric
    rule) is appended by the caller at the time the fit returns.
    """

    def __init__(self):
        self.t0 = time.perf_counter()
        self.points: list[dict] = []  # {"t", "loss", "values" (linear), "phase"}

    def start(self) -> None:
        self.t0 = time.perf_counter()
        self.points = []

    def add(self, loss: float, values: dict, phase: str = "") -> None:
        self.points.append({"t": time.perf_counter() - self.t0, "loss": float(loss), "values": dict(values), "phase": phase})

    def progress(self, phase: str, step: int, loss: float) -> None:
        if self.points and not self.points[-1]["phase"]:
            self.points[-1]["phase"] = phase

    @contextlib.contextmanager
    def attach(self):
        import mitsuba as mi

        import omats_fit.fitting.phases as F

        real_grid, real_solve, real_adam = F.grid_search, F.solve, F.adam_solve
        real_optimizer = mi.ad.Adam
        me = self
        optimizers = []

        def grid_search(objective, start, *args, **kwargs):
            candidates = real_grid(objective, start, *args, **kwargs)
            me.add(candidates[0].loss, candidates[0].values, "search")
            return candidates

        def solve(jacobian_fn, theta0, *args, callback=None, **kwargs):
            objective = getattr(jacobian_fn, "__self__", None)

            def traced(step, loss, theta):
                if objective is not None and theta is not None:
                    values, _ = objective.packing.unpack(np.asarray(theta))
                    me.add(loss, {**objective.fixed, **values})
                if callback is not None:
                    callback(step, loss, theta)

            return real_solve(jacobian_fn, theta0, *args, callback=traced, **kwargs)

        class RecordingAdam(real_optimizer):  # the optimiser adam_solve makes, remembered
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                optimizers.append(self)

        def adam_solve(objective, values, gain, *args, callback=None, **kwargs):
            previous = {**objective.fixed, **values}

            def traced(step, loss, theta):
                nonlocal previous
                # Adam's reported loss (its lowest so far) was evaluated before
                # this step's update, at the previous step's values.
                me.add(loss, previous)
                if optimizers:
                    opt = optimizers[-1]
                    previous = {**previous, **{n: _value(opt[n]) for n in objective.packing.names if n in opt}}
                if callback is not None:
                    callback(step, loss, theta)

            return real_adam(objective, values, gain, *args, callback=traced, **kwargs)

        F.grid_search, F.solve, F.adam_solve, mi.ad.Adam = grid_search, solve, adam_solve, RecordingAdam
        try:
            yield self
        finally:
            F.grid_search, F.solve, F.adam_solve, mi.ad.Adam = real_grid, real_solve, real_adam, real_optimizer


def _value(v):
    a = np.array(v, dtype=np.float64).ravel()
    return tuple(float(c) for c in a) if a.size == 3 else float(a[0])


def error_curve(points: list[dict], truth: dict, final_t: float, final_values: dict) -> list[tuple[float, float, float]]:
    """``[(t, parameter error, loss)]`` of the lowest-loss estimate over time,
    then the fit's final answer at ``final_t`` (.mat units: sRGB colours)."""
    from .roundtrip_harness import parameter_error, srgb_values

    best, curve = None, []
    for p in sorted(points, key=lambda p: p["t"]):
        # The search's loss (deferred shading) and Adam's (path traced) are not
        # comparable: the first solve takes over from the search whatever its loss.
        takes_over = best is not None and best["phase"] == "search" and p["phase"] == "solve"
        if best is None or takes_over or p["loss"] < best["loss"]:
            best = p
            curve.append((p["t"], parameter_error(truth, srgb_values(best["values"])), best["loss"]))
    loss = best["loss"] if best else float("nan")
    curve.append((final_t, parameter_error(truth, final_values), loss))
    return curve


def time_to(curve: list[tuple[float, float, float]], threshold: float) -> float | None:
    """The first time after which the error stays at or below ``threshold``
    to the end (the final answer included); None if the final answer misses it."""
    t = None
    for when, err, _ in curve:
        if err <= threshold:
            t = when if t is None else t
        else:
            t = None
    return t


def step_time(trace: list[dict]) -> float | None:
    """Median seconds between consecutive solver steps of one phase (a
    phase's first step, which may compile, is left out)."""
    gaps = []
    for a, b in zip(trace, trace[1:]):
        if a.get("phase") == b.get("phase") and b.get("phase") not in ("search", "final") and b["step"] == a["step"] + 1:
            gaps.append(b["time_s"] - a["time_s"])
    return median(gaps)


@contextlib.contextmanager
def quiet():
    """The command line's 'wrote ...' lines off stderr."""
    import io
    import sys

    old = sys.stderr
    sys.stderr = io.StringIO()
    try:
        yield
    finally:
        sys.stderr = old


def capture_for(name: str, values: dict, rig: str, variants=("exr",), *, size: int | None = None, spp: int = 512, seed: int = 0,
                photo_extra: str = "", scale: float = 1.0) -> dict[str, Path]:
    """Captures of ``values`` in ``rig`` under ``out/benchmarks/NAME``, rendered
    once and reused while the truth, rig and settings are unchanged."""
    from . import roundtrip_harness as rt

    directory = WORK / name
    stamp = json.dumps({"values": values, "rig": rig, "rig_text": rt.rig_text(rig), "size": size, "spp": spp, "seed": seed,
                        "extra": photo_extra, "scale": scale, "variants": list(variants)}, sort_keys=True, default=_jsonable)
    marker = directory / "stamp.json"
    paths = {v: directory / v if v != "exr" else directory / "exr" for v in variants}
    if marker.is_file() and marker.read_text() == stamp and all((p / "capture.toml").is_file() for p in paths.values()):
        return paths
    import shutil

    shutil.rmtree(directory, ignore_errors=True)
    with quiet():
        paths = rt.write_captures(directory, values, rig, variants, spp=spp, size=size, seed=seed, photo_extra=photo_extra, scale=scale)
    marker.write_text(stamp)
    return paths
