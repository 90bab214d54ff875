"""The fit report (contract in DESIGN.md): JSON, a plot of loss against run
time, and per photo a labelled comparison (photo | fitted render | residual).

The pictures' names derive from the report's: ``REPORT_loss.png`` and
``REPORT_<photo>.png``, or ``REPORT_<n>_<photo>.png`` for every photo when two
photos share a name or one is called ``loss`` (:func:`report_paths`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..common.color import srgb_to_linear
from ..common.io import atomic_write_text
from .pictures import draw, picture

if TYPE_CHECKING:
    from ..capture.targets import Target
    from ..fitting.types import FitResult

#: Colours in reports are sRGB-encoded, as in a .mat file (spec 2.2).
COLOR_ENCODING = "srgb"
ROUGHNESS_ENCODING = "perceptual: the GGX alpha is roughness^2 (as in glTF and Mitsuba's principled BSDF)"


def report_paths(report: Path, photo_names: list[str]) -> tuple[Path, list[Path]]:
    """The loss plot's path and each photo's comparison image's path."""
    report = Path(report)
    folded = [n.casefold() for n in photo_names]
    numbered = len(set(folded)) < len(folded) or "loss" in folded
    names = [f"{i}_{n}" if numbered else n for i, n in enumerate(photo_names, 1)]
    return report.with_name(f"{report.stem}_loss.png"), [report.with_name(f"{report.stem}_{n}.png") for n in names]


def linear_report_values(values: dict) -> dict:
    """The material with linear colours and the GGX alphas, for renderers that
    take those (Mitsuba's plugins, glTF's linear colour factors)."""
    from ..render.scene_material import COLOR_NAMES

    linear = {
        k: [float(c) for c in srgb_to_linear(np.asarray(v))] if k in COLOR_NAMES else v for k, v in values.items()
    }
    for name in ("roughness", "clearcoat_roughness", "sheen_roughness"):
        if name in values:
            linear[name.replace("roughness", "alpha")] = float(values[name]) ** 2
    return linear


#: Significant digits of the report's numbers: far beyond what a fit
#: determines (its uncertainties are percent), and 0.719782 reads better than
#: 0.7197818390586871. Times (keys ending in "time_s" or "_s") keep milliseconds.
REPORT_DIGITS = 6


def rounded(value, key: str = ""):
    """``value`` (the report's JSON data) with floats to :data:`REPORT_DIGITS`
    significant digits, and times in seconds to the millisecond."""
    if isinstance(value, dict):
        return {k: rounded(v, str(k)) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [rounded(v, key) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and math.isfinite(value):
        if key == "time_s" or key.endswith("_s"):
            return round(value, 3)
        return float(f"{value:.{REPORT_DIGITS}g}")
    return value


def report_dict(result: FitResult, **extra) -> dict:
    """The report's JSON object."""
    optional = {name: getattr(result, name) for name in ("renderer", "renderer_reason", "verdict") if getattr(result, name, None) is not None}
    return {
        "material": result.values,
        "color_encoding": COLOR_ENCODING,
        "roughness_encoding": ROUGHNESS_ENCODING,
        "linear": linear_report_values(result.values),
        "fitted": result.fitted,
        "left_out": result.left_out,
        "uncertainty": result.uncertainty,
        "trace": result.trace,
        "fit_loss": result.fit_loss,
        "final_loss": result.final_loss,
        "time_s": result.time_s,
        "solver": result.solver,
        "steps": result.steps,
        "stop_reason": result.reason,
        **({"exposure_gain": result.gain} if result.gain is not None else {}),
        **optional,
        **extra,
    }


def write_report(path: Path, result: FitResult, targets: list[Target], *, staged=None, helper=None, **extra) -> list[Path]:
    """Write the JSON report and its pictures; returns every file written.

    ``staged(final)`` gives the path to write ``final`` to for now
    (:meth:`omats_fit.common.outputs.Staging.path`); by default the file itself.
    ``helper``, a :class:`PictureHelper`, draws the pictures (or some)."""
    staged = staged or (lambda p: p)
    path = Path(path)
    loss_plot, comparisons = report_paths(path, [t.name for t in targets])
    atomic_write_text(staged(path), json.dumps(rounded(report_dict(result, **extra)), indent=2) + "\n")
    # Against the pixels the final check compared: grey where it did not.
    checked = getattr(result, "checked", None) or targets
    jobs = [("loss", staged(loss_plot), result.trace)]
    jobs += [("comparison", staged(out), picture(t, r)) for out, t, r in zip(comparisons, checked, result.renders)]
    draw(jobs, helper)
    return [path, loss_plot, *comparisons[: len(result.renders)]]


