"""A fit's run state: the renderer and targets of a stage, the clock and its time limit, the
solver's tolerances, and the log of losses the report plots."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..capture.targets import Target
from ..forward.deferred import DeferredRenderer
from .budget import quadrature_lights
from .objective import Objective, Packing, loss_of
from .steps import is_ready
from .types import FIT_NAMES, FitOptions

#: Solver tolerances (optimistix's rtol, atol). Deferred shading is
#: deterministic, so these can be tight.
SOLVER_RTOL, SOLVER_ATOL = 1e-5, 1e-10

#: Seconds the first solve of a process may spend compiling its step: with
#: less time left, the fit keeps the search's answer (and says so) rather than
#: overrun its time limit.
COMPILE_S = 4.0


@dataclass(frozen=True)
class Solution:
    """A solved model: its values (linear colours), gain, free parameters and loss."""

    values: dict
    gain: float
    free: tuple[str, ...]
    loss: float
    steps: int = 0
    reason: str = "not solved"


@dataclass
class _Log:
    """The clock, the trace and the step count of one fit, shared by its stages."""

    t0: float = field(default_factory=time.perf_counter)
    trace: list[dict] = field(default_factory=list)
    steps: int = 0


class _Run:
    """What the phases of one fit share: the targets and renderer of a stage
    (all pixels, or a budget of them), the options and the log. Phases return
    new values; this only records."""

    def __init__(self, renderer, targets: Sequence[Target], options: FitOptions, progress, log: _Log | None = None,
                 build_s: float = 0.0):
        self.renderer, self.targets, self.options = renderer, list(targets), options
        self.progress = progress or (lambda phase, step, loss: None)
        self.fit_gain = any(t.fit_gain for t in targets)
        self.log = log or _Log()
        #: Seconds its renderer took to build, to foresee what another costs.
        self.build_s = build_s

    def stage(self, renderer, targets: Sequence[Target], build_s: float = 0.0) -> "_Run":
        """The same fit on other pixels."""
        return _Run(renderer, targets, self.options, self.progress, self.log, build_s)

    def build_estimate(self, targets: Sequence[Target], subpixels: int, light_samples: int) -> float:
        """Seconds to build a renderer of ``targets`` at these settings: this
        one's build time scaled by the lanes (pixels, times the subpixels of
        point-like lights and the directions of area and environment lights,
        which its subpixels share); an upper bound where a build has a fixed part."""
        ratio = _pixels(targets) / max(_pixels(self.targets), 1)
        r = self.renderer
        if isinstance(r, DeferredRenderer):
            quadrature = any(quadrature_lights(t) for t in targets)
            ratio *= max((subpixels / r.subpixels) ** 2, light_samples / r.n_light_samples if quadrature else 0.0)
        return self.build_s * ratio

    def has_time_for(self, seconds: float) -> bool:
        left = self.remaining()
        return left is None or left >= seconds

    @property
    def trace(self) -> list[dict]:
        return self.log.trace

    @property
    def steps(self) -> int:
        return self.log.steps

    def elapsed(self) -> float:
        return time.perf_counter() - self.log.t0

    def remaining(self) -> float | None:
        if self.options.time_limit is None:
            return None
        return max(self.options.time_limit - self.elapsed(), 0.0)

    def out_of_time(self) -> bool:
        return self.remaining() == 0.0

    def can_solve(self, n_params: int) -> bool:
        """Time for a solve: left at all, and for compiling if it must."""
        left = self.remaining()
        if left is None or self.options.solver == "adam":
            return left != 0.0
        compiled = is_ready(self.options.solver, SOLVER_RTOL, SOLVER_ATOL, n_params, n_params + 1)
        return left > (0.0 if compiled else COMPILE_S)

    def objective(self, free: Sequence[str], values: dict) -> Objective:
        """The objective over every parameter of the fit's BSDF, of which
        ``free`` may move; ``values`` gives the rest."""
        o = self.options
        names = [n for n in FIT_NAMES if n in values]
        packing = Packing(names, self.fit_gain)
        return Objective(self.renderer, self.targets, packing, {k: v for k, v in values.items() if k not in names}, o.spp, o.seed, free)

    def loss_at(self, solution: "Solution") -> float:
        """``solution``'s loss on these pixels."""
        objective = self.objective(solution.free, solution.values)
        return loss_of(objective.residuals(objective.packing.pack(solution.values, solution.gain)))

    def record(self, phase: str, loss: float, step: int | None = None) -> None:
        self.trace.append({"time_s": self.elapsed(), "step": self.steps if step is None else step, "loss": loss, "phase": phase})


def _pixels(targets: Sequence[Target]) -> int:
    return sum(int(np.count_nonzero(t.weight)) for t in targets)
