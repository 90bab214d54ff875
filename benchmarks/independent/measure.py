"""Comparisons of images over the sample, with omats-fit's own definitions.

* :func:`block_rms`: the 4 x 4 block relative RMS over the sphere (issue 20's
  measure of how two renders of the same material differ): each 4 x 4 block
  that lies wholly on the sample (omats-fit's eroded silhouette) is averaged,
  and the RMS of the blocks' difference is divided by the mean of the
  reference over the sample.
* :func:`relative_rms`: the report's ``verdict.relative_rms`` of an image
  against a capture's photos, by the package's own ``residual_summary`` (the
  residual of the truth rendered by omats-fit: the model-error floor).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from .jobs import ROOT

BLOCK = 4


def omats_render(material: Path, capture: Path, out: Path, spp: int = 1024, renderer: str = "path", seed: int = 0) -> Path:
    """``omats-fit render`` through its command line, as a user runs it."""
    command = [sys.executable, "-m", "omats_fit", "render", str(material), "--capture", str(capture),
               "--out", str(out), "--spp", str(spp), "--renderer", renderer, "--seed", str(seed)]
    subprocess.run(command, check=True, cwd=ROOT, capture_output=True)
    return out


def targets(capture: Path):
    import forward
    from omats_fit._capture import load_capture
    from omats_fit._targets import photo_targets

    forward.use_variant()
    return photo_targets(load_capture(capture))


def _crop(image: np.ndarray, target) -> np.ndarray:
    x, y, w, h = target.view.crop
    return image[y : y + h, x : x + w, :3]


def block_rms(image: np.ndarray, reference: np.ndarray, target) -> float:
    """4 x 4 block relative RMS of ``image`` against ``reference`` (full frames)."""
    a, b, inside = _crop(image, target), _crop(reference, target), target.weight > 0
    h, w = inside.shape
    diffs = []
    for y in range(0, h - BLOCK + 1, BLOCK):
        for x in range(0, w - BLOCK + 1, BLOCK):
            if inside[y : y + BLOCK, x : x + BLOCK].all():
                diffs.append(a[y : y + BLOCK, x : x + BLOCK].mean(axis=(0, 1)) - b[y : y + BLOCK, x : x + BLOCK].mean(axis=(0, 1)))
    return float(np.sqrt(np.mean(np.square(diffs))) / b[inside].mean())


def relative_rms(capture: Path, images: list[np.ndarray]) -> float:
    """``verdict.relative_rms`` of full-frame ``images`` (one per photo) against the capture's photos."""
    from omats_fit._objective import PhotoTerms
    from omats_fit._verdict import residual_summary

    ts = targets(capture)
    return residual_summary([PhotoTerms(t) for t in ts], [_crop(i, t).astype(np.float64) for i, t in zip(images, ts)])["relative_rms"]
