"""Linear EXR files in and out (OpenImageIO): the renders, photos and maps of the benchmark."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def read_exr(path: Path) -> np.ndarray:
    import OpenImageIO as oiio

    image = oiio.ImageInput.open(str(path))
    pixels = image.read_image(format=oiio.FLOAT)[..., :3]
    image.close()
    return np.asarray(pixels, np.float32)


def write_exr(linear: np.ndarray, path: Path) -> None:
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(linear.shape[1], linear.shape[0], 3, oiio.FLOAT)
    spec.attribute("compression", "zip")
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), spec)
    out.write_image(np.ascontiguousarray(linear[..., :3], np.float32))
    out.close()
