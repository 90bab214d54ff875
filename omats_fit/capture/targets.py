"""What a fit compares against: per photo, a view, the linear target image and
per-pixel weights, at the fitting resolution and cropped to the sample."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from ..common.constants import DEFAULT_RESOLUTION  # the longest image side the fit renders at, by default
from ..common.diagnostics import Diagnostic, InputError
from ..forward.render import View
from ..forward.rig import Camera, Sample
from ..forward.scene import coverage
from .capture_file import Capture, Photo
from .photos import check_aspect, noise_sd, read_photo, resample

#: The shortest image side the fit accepts: the silhouette is eroded by a
#: pixel and cropped with a margin of one, so a smaller image leaves the sample
#: a handful of pixels at best, too few to tell shading from highlight.
MIN_FIT_SIDE = 8


@dataclass(frozen=True)
class Target:
    """One photo, ready to compare with a render of ``view``.

    ``image`` and ``weight`` cover ``view.crop`` (x, y, width, height) of the
    ``view.camera`` image. ``fit_gain`` marks photos whose exposure is unknown.

    Censored pixels keep their weight; these say what they mean:

    * ``clipped`` (bool, like ``image``; None for float photos): the channel
      was at the photo's clip level, so the true value is at least ``image``.
    * ``floor``: a channel at 0 says only that the true value is at most this
      (the linear value of one quantisation step, times the exposure gain;
      0 for float photos).
    * ``noise``: the noise standard deviation of one pixel of ``image``, in its
      units (quantisation and sensor noise, see :func:`omats_fit.capture.photos.noise_sd`).
    """

    name: str
    view: View
    image: np.ndarray
    weight: np.ndarray
    fit_gain: bool = False
    clipped: np.ndarray | None = None
    floor: float = 0.0
    noise: float = 0.0


def fitting_camera(camera: Camera, width: int, height: int, resolution: int) -> Camera:
    """The camera at the fitting resolution: the longest side at most ``resolution``."""
    scale = min(1.0, resolution / max(width, height))
    w, h = max(1, round(width * scale)), max(1, round(height * scale))
    return dataclasses.replace(camera, width=w, height=h)


def silhouette_weight(sample: Sample, camera: Camera) -> np.ndarray:
    """1 inside the sample's silhouette, eroded by one pixel (edge pixels mix
    sample and background, and are the most sensitive to calibration error)."""
    return _silhouette(sample, camera).copy()


@functools.lru_cache(maxsize=64)
def _silhouette(sample: Sample, camera: Camera) -> np.ndarray:
    # A light stage has one camera for all its photos: rendered once.
    return eroded(coverage(sample, camera, spp=16) >= 0.999).astype(np.float32)


def eroded(inside: np.ndarray) -> np.ndarray:
    """``inside`` less its pixels with a 4-neighbour outside it; the photo's
    border does not erode. As ``skimage.morphology.erosion(inside, disk(1))``
    (tested), in four shifted ANDs: importing scikit-image's or
    scipy.ndimage's took 0.1-0.3 s of every fit's start."""
    inside = np.asarray(inside, dtype=bool)
    out = inside.copy()
    out[1:] &= inside[:-1]
    out[:-1] &= inside[1:]
    out[:, 1:] &= inside[:, :-1]
    out[:, :-1] &= inside[:, 1:]
    return out


def crop_box(weight: np.ndarray, margin: int = 1) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(weight)
    h, w = weight.shape
    x0, y0 = max(int(xs.min()) - margin, 0), max(int(ys.min()) - margin, 0)
    x1, y1 = min(int(xs.max()) + margin + 1, w), min(int(ys.max()) + margin + 1, h)
    return (x0, y0, x1 - x0, y1 - y0)


def _error(path, message: str) -> InputError:
    return InputError(Diagnostic("error", message, str(path)))


def _photo_target(capture: Capture, photo: Photo, resolution: int) -> Target:
    full = read_photo(photo.file, encoding=photo.encoding)
    h, w = full.weight.shape
    camera = photo.camera
    if camera.width and camera.height:
        check_aspect(photo.file, full, camera.width, camera.height)
    else:
        camera = dataclasses.replace(camera, width=w, height=h)
    camera = fitting_camera(camera, w, h, resolution)
    if min(camera.width, camera.height) < MIN_FIT_SIDE:
        raise _error(
            photo.file,
            f"photo is too small: {w} x {h} px, fitted at {camera.width} x {camera.height}; "
            f"need at least {MIN_FIT_SIDE} px on the shorter side (a larger photo or --resolution)",
        )
    image = resample(full, camera.width, camera.height)
    silhouette = silhouette_weight(capture.sample, camera)
    if not silhouette.any():
        raise _error(photo.file, "the sample covers no whole pixel of this photo: it is out of view or too small in it")
    weight = image.weight * silhouette
    if photo.mask is not None:
        mask = read_photo(photo.mask, encoding="linear", allow_black=True)
        check_aspect(photo.mask, mask, w, h)
        if not np.any(mask.rgb[..., 0] > 0.5):
            raise _error(photo.mask, "the mask excludes every pixel (none is above half of full scale)")
        mask = resample(mask, camera.width, camera.height)
        weight = weight * (mask.rgb[..., 0] > 0.5)
        if not weight.any():
            raise _error(photo.mask, "the mask excludes every pixel of the sample")
    if not weight.any():
        raise _error(photo.file, "no usable pixel on the sample")
    if not np.any(image.rgb[weight > 0] > 0):
        raise _error(photo.file, "the sample is black in this photo: there is nothing to fit")
    gain = 1.0 if photo.exposure == "fit" else 2.0 ** float(photo.exposure)
    x, y, cw, ch = crop = crop_box(weight)
    with np.errstate(over="ignore"):  # refused just below
        target = image.rgb[y : y + ch, x : x + cw] * np.float32(gain)
    if not np.all(np.isfinite(target)):
        raise _error(photo.file, f"the photo times 2^exposure ({gain:.3g}) overflows: lower the exposure")
    return Target(
        name=photo.file.stem,
        view=View(camera, photo.lights, crop),
        image=target,
        weight=weight[y : y + ch, x : x + cw],
        fit_gain=photo.exposure == "fit",
        clipped=None if image.clipped is None else image.clipped[y : y + ch, x : x + cw],
        floor=image.floor * gain,
        noise=noise_sd(full, image, weight > 0) * gain,
    )


def photo_targets(capture: Capture, *, resolution: int = DEFAULT_RESOLUTION) -> list[Target]:
    """A :class:`Target` for every ``[[photo]]`` of the capture."""
    if not capture.photos:
        raise _error(capture.path / "capture.toml", "the capture lists no [[photo]]")
    return [_photo_target(capture, photo, resolution) for photo in capture.photos]
