"""``--solver adam --time-limit``: Adam stops before a step that would end past
the limit (issue 24: a first run took 8.8 s of a 2 s limit). Timed by a fake
clock that each render advances, so the test does not depend on the machine."""

from types import SimpleNamespace

import numpy as np
import pytest

STEP_S = 0.7  # what each step's render takes on the fake clock


class _Clock:
    def __init__(self):
        self.now = 100.0

    def perf_counter(self):
        return self.now


def _objective(mi, dr, clock):
    """One 2 x 2 view whose render is the parameter ``roughness`` everywhere."""

    def render(scene, params, spp, seed):
        clock.now += STEP_S
        return mi.TensorXf(dr.gather(mi.Float, params["roughness"], dr.zeros(mi.UInt32, 12)), (2, 2, 3))

    class Params(dict):
        def update(self):
            pass

    renderer = SimpleNamespace(scenes=[None], params=[Params()], key=lambda params, name: name, set=lambda values: None)
    target = SimpleNamespace(image=np.zeros((2, 2, 3)), fit_gain=False)
    objective = SimpleNamespace(
        renderer=renderer, packing=SimpleNamespace(names=["roughness"], fit_gain=False), fixed={}, targets=[target],
        masks=[np.ones((2, 2), bool)], taus=[np.full(3, 0.05)], scales=[1.0], goals=[np.zeros((4, 3))], spp=1, seed=0,
    )
    return objective, render


@pytest.mark.parametrize("limit, steps", [(2.0, 2), (2.2, 3), (0.5, 1)])
def test_adam_stops_before_a_step_that_would_end_past_the_limit(variant, monkeypatch, limit, steps):
    import drjit as dr
    import mitsuba as mi

    from omats_fit.fitting import adam

    clock = _Clock()
    objective, render = _objective(mi, dr, clock)
    monkeypatch.setattr(adam, "time", clock)
    monkeypatch.setattr(adam.mi, "render", render)
    _, _, result = adam.adam_solve(objective, {"roughness": 0.5}, 1.0, max_steps=50, time_limit=limit)
    assert result.reason == "time limit"
    assert result.steps == steps
    # Within the limit, but for a first step longer than the whole limit (it always runs).
    assert result.trace[-1]["time_s"] <= max(limit, STEP_S) + 1e-9
