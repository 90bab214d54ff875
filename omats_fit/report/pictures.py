"""The report's pictures: the loss against run time, and per photo photo | fit | residual.
They are drawn by matplotlib in a low-priority helper process (:class:`PictureHelper`)
while the program writes the rest, or in this process."""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..common.color import linear_to_srgb
from ..common.io import atomic_write

if TYPE_CHECKING:
    from ..capture.targets import Target

#: Each panel of a comparison image is at least this many pixels wide or high.
PANEL_PX = 256


def draw(jobs: list[tuple], helper: PictureHelper | None = None) -> None:
    """Draw ``jobs`` (see :func:`_draw`): in ``helper`` where there is one
    (it spreads them over the cores, and this process imports no
    matplotlib), else here; here too if the helper fails."""
    if helper is None or not helper.send(jobs) or not helper.receive():
        _draw(jobs)


def _draw(jobs: list[tuple]) -> None:
    """Draw each ``(kind, path, data)``: ``("loss", path, trace)`` or
    ``("comparison", path, Picture)``, a comparison figure drawn again for
    every photo of one size (building one costs more than drawing it: 48
    photos took 29 s, one figure each)."""
    if not jobs:  # nothing to draw here: no matplotlib to import
        return
    plt, figures = _pyplot(), {}
    try:
        for kind, path, data in jobs:
            if kind == "loss":
                plot_trace(path, data)
                continue
            shape = data.image.shape[:2]
            figure = figures.get(shape) or figures.setdefault(shape, _Comparison(plt, shape))
            figure.draw(path, data)
    finally:
        for figure in figures.values():
            figure.close()


class PictureHelper:
    """A process that draws a report's pictures. Started before the fit, it
    imports matplotlib (0.5-0.8 s) while the fit runs, which then costs this
    process nothing. If it cannot start or dies, this process draws.

    A plain ``python -c`` child that imports this module, talking pickles over
    its stdin and stdout: multiprocessing's spawn would run the caller's main
    script again in the child, and a script that calls the command without an
    ``if __name__ == "__main__"`` guard would fit twice."""

    def __init__(self):
        root = str(Path(__file__).resolve().parent.parent)  # this omats_fit, whatever the child's path
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
        # Born ignoring Ctrl-C (an ignored signal stays ignored across exec, and
        # Python then installs no handler): the command handles it, and ends
        # the helper, which prints nothing.
        handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            self._process = subprocess.Popen(
                # At the lowest priority (os.nice there: a preexec_fn would fork this
                # threaded process): its import of matplotlib (0.7 s) overlaps the fit and
                # must take only what the fit leaves idle (at equal priority, the lacquer's
                # fit took 0.54 s, not 0.37). It then draws while this process waits.
                [sys.executable, "-c", "import os; os.nice(19); from omats_fit.report.pictures import _serve; _serve()"],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
            )
        finally:
            signal.signal(signal.SIGINT, handler)

    @classmethod
    def start(cls) -> PictureHelper | None:
        """A started helper, or None where none can start (this process draws then)."""
        try:
            return cls()
        except (OSError, ValueError):
            return None

    def send(self, jobs: list[tuple]) -> bool:
        """Hand it ``jobs``; False if it is gone."""
        try:
            pickle.dump(jobs, self._process.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self._process.stdin.flush()
            return True
        except OSError:
            return False

    def receive(self) -> bool:
        """Wait for the jobs sent; False if it died on them. Raises what
        drawing raised there (a full disk, a folder gone)."""
        try:
            error = pickle.load(self._process.stdout)
        except (EOFError, OSError, pickle.UnpicklingError):
            return False
        if error is not None:
            raise error
        return True

    def close(self) -> None:
        for stream in (self._process.stdin, self._process.stdout):
            try:
                stream.close()
            except OSError:
                pass
        self._process.terminate()
        try:
            self._process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()


def _serve() -> None:
    """The helper's loop: import matplotlib, then draw the jobs that come on
    stdin, answering each batch on stdout with None or the error raised."""
    requests, answers = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # nothing else may write to the answers
    _pyplot()
    while True:
        try:
            jobs = pickle.load(requests)
        except (EOFError, OSError):
            return
        _draw_and_answer(_draw_in_parts, jobs, answers)


def _draw_and_answer(draw, jobs: list[tuple], answers) -> None:
    """``draw(jobs)``, then None or the error it raised, pickled to ``answers``
    (the stream that the process waiting for these pictures reads)."""
    try:
        draw(jobs)
        answer = None
    except Exception as exc:  # noqa: BLE001 - the reader raises it
        answer = exc
    pickle.dump(answer, answers, protocol=pickle.HIGHEST_PROTOCOL)
    answers.flush()


def _draw_in_parts(jobs: list[tuple]) -> None:
    """:func:`_draw`, the jobs split over this process and forked copies of
    it, one part per core (matplotlib is imported already: a fork costs
    milliseconds), while the command waits. The lacquer's loss plot and
    comparison take the time of one; 48 photos' pictures took 2.9-3.0 s,
    against 3.3-3.6 s when the command drew a share beside the helper's two
    (2 cores, *ad hoc*). Raises what a part raised; a copy that died has
    its part drawn here. Without ``os.fork``, one by one."""
    n = min(len(jobs), os.cpu_count() or 1)
    if n < 2 or not hasattr(os, "fork"):
        return _draw(jobs)
    parts = [jobs[k * len(jobs) // n : (k + 1) * len(jobs) // n] for k in range(n)]
    copies = []  # (pid, the pipe its answer comes on, its part)
    for part in parts[1:]:
        read, write = os.pipe()
        pid = os.fork()
        if pid == 0:  # the copy: draw, answer, and end without the parent's clean-up
            os.close(read)
            with os.fdopen(write, "wb") as out:
                _draw_and_answer(_draw, part, out)
            os._exit(0)
        os.close(write)
        copies.append((pid, read, part))
    try:
        _draw(parts[0])
    finally:
        answers = [_answer_of(*copy) for copy in copies]
    for answer in answers:
        if answer is not None:
            raise answer


def _answer_of(pid: int, read: int, part: list[tuple]):
    """A forked copy's answer (None, or the error it raised), once it ended;
    if it died, its part drawn here."""
    with os.fdopen(read, "rb") as answers:
        try:
            answer = pickle.load(answers)
        except (EOFError, pickle.UnpicklingError):
            answer = None
            _draw(part)
    os.waitpid(pid, 0)
    return answer


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def _phase_runs(trace: list[dict]) -> list[tuple[str, list[dict]]]:
    """The trace cut where its phase changes: (phase, entries) in order."""
    runs: list[tuple[str, list[dict]]] = []
    for entry in trace:
        phase = entry.get("phase", "fit")
        if not runs or runs[-1][0] != phase:
            runs.append((phase, []))
        runs[-1][1].append(entry)
    return runs


def plot_trace(path: Path, trace: list[dict]) -> Path:
    """Loss against wall time on a log scale, one colour per phase, each
    phase's start marked and named (phases differ in resolution and samples
    per pixel, so the loss may jump between them)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    colors: dict[str, str] = {}
    for phase, entries in _phase_runs(trace):
        points = [(e["time_s"], e["loss"]) for e in entries if e["loss"] > 0]
        if not points:
            continue
        if phase not in colors:
            colors[phase] = f"C{len(colors) % 10}"
        t, loss = zip(*points)
        ax.plot(t, loss, "o-", ms=3, color=colors[phase], label=phase if phase not in ax.get_legend_handles_labels()[1] else None)
        ax.axvline(t[0], color=colors[phase], ls=":", lw=0.8)
        ax.annotate(phase, (t[0], 1.0), xycoords=("data", "axes fraction"), rotation=90, va="top", ha="right",
                    fontsize=7, color=colors[phase], xytext=(-2, -2), textcoords="offset points")
    ax.set_yscale("log")
    ax.set_xlabel("wall time (s)")
    ax.set_ylabel("loss (mean squared log error)")
    # Title and labels at fixed places: placing them by the tick labels'
    # extents took half of the plot's time.
    ax.set_title("Loss by phase (phases differ in resolution and samples per pixel)", fontsize=9, y=1.0, pad=6)
    ax.xaxis.set_label_coords(0.5, -0.09)
    ax.yaxis.set_label_coords(-0.085, 0.5)
    ax.grid(True, which="both", alpha=0.3)
    if colors:
        ax.legend(fontsize=8, loc="lower left")
    # Fixed margins: tight_layout measured every tick label, 0.2 s of 0.5.
    fig.subplots_adjust(left=0.11, right=0.98, bottom=0.12, top=0.93)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)
    return path


def residual_map(target: Target, render: np.ndarray) -> np.ndarray:
    """Each pixel's share of the loss (height, width), NaN outside the mask:
    the squared residual of the fit's objective averaged over the channels,
    so that its mean over the photo's pixels is the photo's loss."""
    from ..fitting.objective import Objective, Packing, loss_of

    mask = target.weight > 0
    residuals = Objective(None, [target], Packing([], False), {}, 0, 0).residual_parts([render], 1.0)[0]
    squares = np.square(residuals)
    # The fit's loss convention (0.5 * sum(r**2) for optimistix), per pixel.
    loss = loss_of(residuals)
    per_pixel = squares.reshape(-1, 3).sum(axis=1) * mask.sum() * (loss / max(float(squares.sum()), 1e-300))
    heat = np.full(mask.shape, np.nan)
    heat[mask] = per_pixel
    return heat


#: The grey of what a fit did not compare (the residual panel's "not fitted").
NOT_FITTED = 0.5


def _display(image: np.ndarray, scale: float, k: int) -> np.ndarray:
    """Linear RGB to sRGB for display, scaled, each pixel k x k."""
    shown = linear_to_srgb(np.clip(image * scale, 0.0, 1.0))
    return np.repeat(np.repeat(shown, k, axis=0), k, axis=1)


def panels(picture: "Picture", scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The photo and fit panels (sRGB, one pixel each), drawn over the same
    silhouette: the pixels the fit compared (``picture.mask``). Outside it the
    fit is grey, as in the residual panel (deferred shading renders no other
    pixel: it was black there, an eroded silhouette that looked like the
    photo drawn at a larger scale), and the photo is shown half-way to that
    grey, so that what was not compared reads as such in both."""
    outside = ~picture.mask
    photo, fit = _display(picture.image, scale, 1), _display(picture.render, scale, 1)
    photo[outside] = 0.5 * (photo[outside] + NOT_FITTED)
    fit[outside] = NOT_FITTED
    return photo, fit


@dataclass(frozen=True)
class Picture:
    """What a comparison shows, with no fit objects in it (a helper process
    draws it): the photo, its mask, the fitted render and the residual map."""

    name: str
    image: np.ndarray
    mask: np.ndarray
    render: np.ndarray
    heat: np.ndarray


def picture(target: Target, render: np.ndarray) -> Picture:
    """The comparison of ``render`` with ``target``'s photo, for :func:`draw`."""
    render = np.asarray(render)
    return Picture(target.name, target.image, target.weight > 0, render, residual_map(target, render))


class _Comparison:
    """Photo | fitted render | residual heat map with its colour bar, each
    panel at least :data:`PANEL_PX` pixels (nearest-neighbour upscaling): the
    figure for photos of one size, laid out once (a fixed layout:
    matplotlib's constrained layout took most of the time of each picture)."""

    def __init__(self, plt, shape: tuple[int, int]):
        h, w = shape
        self.plt, self.k = plt, max(1, -(-PANEL_PX // max(h, w)))
        panel = 3.2 * max(1.0, max(h, w) * self.k / (100 * 3.2))  # inches
        width, height = 3 * panel + 1.6, panel * h / w + 0.7
        self.fig = plt.figure(figsize=(width, height), dpi=100)
        gap, bar = 0.1 / width, 0.15 / width
        left = [gap + i * (panel + 0.1) / width for i in range(3)]
        bottom, top = 0.1 / height, (panel * h / w + 0.1) / height
        self.axes = [self.fig.add_axes((x, bottom, panel / width, top - bottom)) for x in left]
        blank = np.zeros((h * self.k, w * self.k))
        self.images = [ax.imshow(np.zeros((*blank.shape, 3)), interpolation="nearest") for ax in self.axes[:2]]
        cmap = plt.get_cmap("inferno").with_extremes(bad=(NOT_FITTED,) * 3)
        self.images.append(self.axes[2].imshow(blank, cmap=cmap, vmin=0.0, vmax=1.0, interpolation="nearest"))
        colorbar_axes = self.fig.add_axes((left[2] + panel / width + gap / 2, bottom, bar, top - bottom))
        self.bar = self.fig.colorbar(self.images[2], cax=colorbar_axes)
        self.bar.set_label("loss per pixel (the loss's units); grey: not fitted", fontsize=8)
        for ax in self.axes:
            ax.set_xticks([])
            ax.set_yticks([])
        self.suptitle = self.fig.suptitle("", fontsize=10, y=1.0 - 0.05 / height, va="top")

    def draw(self, path: Path, picture: Picture) -> Path:
        photo, render, mask, heat = picture.image, picture.render, picture.mask, picture.heat
        bright = float(np.percentile(photo[mask], 99)) if mask.any() else 1.0
        scale = 1.0 / bright if bright > 1.0 else 1.0  # HDR photos: their 99th percentile shown white
        note = f" (x{scale:.3g} for display)" if scale != 1.0 else ""
        for ax, shown, image, title in zip(self.axes, self.images, panels(picture, scale), ("photo" + note, "fit" + note)):
            shown.set_data(np.repeat(np.repeat(image, self.k, axis=0), self.k, axis=1))
            ax.set_title(title, fontsize=10, y=1.0, pad=6)  # a fixed place: see plot_trace
        top = float(np.nanpercentile(heat, 99.5)) if mask.any() else 1.0
        self.images[2].set_data(np.repeat(np.repeat(heat, self.k, axis=0), self.k, axis=1))
        self.images[2].set_clim(0.0, max(top, 1e-12))
        self.axes[2].set_title(f"residual (mean {np.nanmean(heat) if mask.any() else 0:.3g} = this photo's loss)", fontsize=10,
                               y=1.0, pad=6)
        self.suptitle.set_text(picture.name)
        atomic_write(path, lambda tmp: self.fig.savefig(tmp, format="png"))
        return path

    def close(self) -> None:
        self.plt.close(self.fig)
