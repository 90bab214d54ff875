"""The fit report (contract in DESIGN.md): JSON, a plot of loss against run
time, and per photo a side-by-side image (photo | fitted render | residual)."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ._color import srgb_to_linear  # noqa: E402
from ._fit import FitResult  # noqa: E402
from ._io import atomic_write, atomic_write_text  # noqa: E402
from ._photos import write_image  # noqa: E402
from ._targets import Target  # noqa: E402


def report_dict(result: FitResult, **extra) -> dict:
    """The report's JSON object."""
    return {
        "material": result.values,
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
        **extra,
    }


def write_report(path: Path, result: FitResult, targets: list[Target], **extra) -> list[Path]:
    """Write the JSON report and its pictures; returns every file written."""
    path = Path(path)
    atomic_write_text(path, json.dumps(report_dict(result, **extra), indent=2) + "\n")
    written = [path, plot_trace(path.with_name(path.stem + "_loss.png"), result.trace)]
    for target, render in zip(targets, result.renders):
        out = path.with_name(f"{path.stem}_{target.name}.png")
        write_image(out, side_by_side(target, render))
        written.append(out)
    return written


def plot_trace(path: Path, trace: list[dict]) -> Path:
    """Loss against wall time, one colour per phase, log scale."""
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    phases = list(dict.fromkeys(e.get("phase", "fit") for e in trace))
    for phase in phases:
        points = [(e["time_s"], e["loss"]) for e in trace if e.get("phase", "fit") == phase]
        t, loss = zip(*points)
        ax.plot(t, loss, "o-" if len(points) > 1 else "o", ms=3, label=phase)
    ax.set_yscale("log")
    ax.set_xlabel("wall time (s)")
    ax.set_ylabel("loss (mean squared log error)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)
    return path


def side_by_side(target: Target, render: np.ndarray) -> np.ndarray:
    """Linear RGB: photo | render | |render - photo| as a heat map (0 to the
    photo's 99th percentile / 4), all within the fitted window."""
    photo = target.image
    mask = target.weight > 0
    error = np.abs(render - photo).mean(axis=2)
    scale = max(float(np.percentile(photo[mask], 99)) / 4, 1e-6)
    heat = plt.get_cmap("inferno")(np.clip(error / scale, 0, 1))[..., :3]
    heat = np.where(mask[..., None], heat, 0.15)
    # The heat map's colours are display colours: decode so write_image's sRGB encoding restores them.
    gap = np.ones((photo.shape[0], 2, 3))
    return np.concatenate([photo, gap, render, gap, srgb_to_linear(heat)], axis=1)
