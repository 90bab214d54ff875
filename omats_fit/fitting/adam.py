"""The Adam baseline (``--solver adam``), as in Mitsuba's inverse-rendering
tutorials: reverse-mode gradients of the loss through ``mi.render``, an
``mi.ad.Adam`` step on the physical parameters, and a clamp to their range.

It minimises the same loss as the least-squares solvers (the log residuals of
``_fit.Objective``), so the two can be compared step for step and second for
second (``benchmarks/bench_fit.py --solver adam``).
"""

from __future__ import annotations

import time

import drjit as dr
import mitsuba as mi
import numpy as np

from .solve import SolveResult, step_cap

#: Learning rate on values in [0, 1] (and on the log of the exposure gain).
ADAM_LR = 0.02
#: Adam takes many cheap steps where Levenberg-Marquardt takes few dear ones.
ADAM_STEPS = 200


def _tensor(a: np.ndarray) -> mi.TensorXf:
    return mi.TensorXf(np.ascontiguousarray(a, dtype=np.float32))


def adam_solve(objective, values: dict, gain: float, *, max_steps=ADAM_STEPS, time_limit=None, callback=None):
    """Minimise ``objective``'s loss over its free parameters with Adam.

    Returns ``(values, gain, result)``; ``result`` is a :class:`SolveResult`
    whose ``loss`` is ``0.5 * sum(r**2)`` as for the other solvers.
    """
    renderer, names = objective.renderer, objective.packing.names
    renderer.set({**objective.fixed, **values})
    # Per view: the residual weights, tau and goal as full-window tensors, 0 outside the mask.
    views = []
    for t, m, tau, s, goal in zip(objective.targets, objective.masks, objective.taus, objective.scales, objective.goals):
        w, g = np.zeros(t.image.shape), np.zeros(t.image.shape)
        w[m], g[m] = s**2, goal
        views.append((_tensor(w), _tensor(np.broadcast_to(tau, t.image.shape)), _tensor(g), t.fit_gain))

    opt = mi.ad.Adam(lr=ADAM_LR)
    for name in names:
        v = values[name]
        opt[name] = mi.Color3f(*v) if isinstance(v, tuple) else mi.Float(v)
    if objective.packing.fit_gain:
        opt["log_gain"] = mi.Float(np.log(gain))

    start, trace, best, previous = time.perf_counter(), [], None, 0.0
    for step in range(1, max_steps + 1):
        loss = mi.Float(0.0)
        g = dr.exp(opt["log_gain"]) if "log_gain" in opt else mi.Float(1.0)
        for i, (scene, params) in enumerate(zip(renderer.scenes, renderer.params)):
            for name in names:
                params[renderer.key(params, name)] = opt[name]
            params.update()
            image = mi.render(scene, params, spp=objective.spp, seed=objective.seed + 7919 * i)
            w, tau, goal, fit_gain = views[i]
            x = image * g if fit_gain else image
            loss += dr.sum(w * dr.square(dr.log(1.0 + x / tau) - goal), axis=None)
        dr.backward(loss)
        current = (0.5 * _value(loss), {n: _value(opt[n]) for n in names}, _value(g) if "log_gain" in opt else gain)
        if best is None or current[0] < best[0]:
            best = current
        opt.step()
        for name in names:  # the physical range, as the tutorials clamp
            opt[name] = dr.clip(opt[name], 0.0, 1.0)
        elapsed = time.perf_counter() - start
        trace.append({"time_s": elapsed, "step": step, "loss": best[0]})
        if callback is not None:
            callback(step, best[0], None)
        # Stop in time: before a step that, as long as the last one, would end past the limit.
        if time_limit is not None and elapsed + (elapsed - previous) > time_limit:
            reason = "time limit"
            break
        previous = elapsed
    else:
        reason = step_cap(max_steps)
    loss, fitted, gain = best
    result = SolveResult(
        theta=np.zeros(0), loss=loss, steps=step, converged=False, reason=reason, trace=trace,
        n_renders=step * len(views), n_jacobians=0, residuals=np.zeros(0), jacobian=None,
    )
    return {**values, **fitted}, gain, result


def _value(v):
    a = np.array(v, dtype=np.float64).ravel()
    return tuple(float(c) for c in a) if a.size == 3 else float(a[0])
