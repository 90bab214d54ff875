"""What a fit compares against: per photo, a view, the linear target image and
per-pixel weights, at the fitting resolution and cropped to the sample."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from skimage.morphology import disk, erosion

from forward.render import View
from forward.rig import Camera, Sample
from forward.scene import coverage

from ._capture import Capture, Photo
from ._diagnostics import Diagnostic, InputError
from ._photos import check_aspect, read_photo, resample

#: Longest image side the fit renders at, by default.
DEFAULT_RESOLUTION = 128


@dataclass(frozen=True)
class Target:
    """One photo, ready to compare with a render of ``view``.

    ``image`` and ``weight`` cover ``view.crop`` (x, y, width, height) of the
    ``view.camera`` image. ``fit_gain`` marks photos whose exposure is unknown.
    """

    name: str
    view: View
    image: np.ndarray
    weight: np.ndarray
    fit_gain: bool = False


def fitting_camera(camera: Camera, width: int, height: int, resolution: int) -> Camera:
    """The camera at the fitting resolution: the longest side at most ``resolution``."""
    scale = min(1.0, resolution / max(width, height))
    w, h = max(1, round(width * scale)), max(1, round(height * scale))
    return dataclasses.replace(camera, width=w, height=h)


def silhouette_weight(sample: Sample, camera: Camera) -> np.ndarray:
    """1 inside the sample's silhouette, eroded by one pixel (edge pixels mix
    sample and background, and are the most sensitive to calibration error)."""
    inside = coverage(sample, camera, spp=16) >= 0.999
    return erosion(inside, disk(1)).astype(np.float32)


def crop_box(weight: np.ndarray, margin: int = 1) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(weight)
    h, w = weight.shape
    x0, y0 = max(int(xs.min()) - margin, 0), max(int(ys.min()) - margin, 0)
    x1, y1 = min(int(xs.max()) + margin + 1, w), min(int(ys.max()) + margin + 1, h)
    return (x0, y0, x1 - x0, y1 - y0)


def _photo_target(capture: Capture, photo: Photo, resolution: int) -> Target:
    image = read_photo(photo.file, encoding=photo.encoding)
    h, w = image.weight.shape
    camera = photo.camera
    if camera.width and camera.height:
        check_aspect(photo.file, image, camera.width, camera.height)
    else:
        camera = dataclasses.replace(camera, width=w, height=h)
    camera = fitting_camera(camera, w, h, resolution)
    image = resample(image, camera.width, camera.height)
    weight = image.weight * silhouette_weight(capture.sample, camera)
    if photo.mask is not None:
        mask = read_photo(photo.mask, encoding="linear")
        check_aspect(photo.mask, mask, w, h)
        mask = resample(mask, camera.width, camera.height)
        weight = weight * (mask.rgb[..., 0] > 0.5)
    if not weight.any():
        raise InputError(
            Diagnostic("error", "no usable pixel: the sample is not in view, masked out or saturated", str(photo.file))
        )
    if not np.any(image.rgb[weight > 0] > 0):
        raise InputError(Diagnostic("error", "the sample is black in this photo: there is nothing to fit", str(photo.file)))
    gain = 1.0 if photo.exposure == "fit" else 2.0 ** float(photo.exposure)
    x, y, cw, ch = crop = crop_box(weight)
    return Target(
        name=photo.file.stem,
        view=View(camera, photo.lights, crop),
        image=image.rgb[y : y + ch, x : x + cw] * gain,
        weight=weight[y : y + ch, x : x + cw],
        fit_gain=photo.exposure == "fit",
    )


def photo_targets(capture: Capture, *, resolution: int = DEFAULT_RESOLUTION) -> list[Target]:
    """A :class:`Target` for every ``[[photo]]`` of the capture."""
    if not capture.photos:
        raise InputError(Diagnostic("error", "the capture lists no [[photo]]", str(capture.path / "capture.toml")))
    return [_photo_target(capture, photo, resolution) for photo in capture.photos]
