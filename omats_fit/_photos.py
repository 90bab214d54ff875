"""Reading photos: linear RGB in float32, with a weight per pixel.

PNG and JPEG are sRGB-encoded unless the capture says ``encoding = "linear"``;
EXR and HDR are linear. 8- and 16-bit PNGs are accepted; the EXIF orientation
is applied. Saturated pixels (any channel at or above 0.99 of full scale in an
integer image) carry no weight. Anything the spec or physics rules out is an
:class:`InputError` naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
from skimage.transform import resize_local_mean

from ._color import linear_to_srgb, srgb_to_linear
from ._diagnostics import Diagnostic, InputError
from ._io import atomic_write

SATURATION = 0.99
#: Larger photos are refused: they cost memory and carry no more information
#: than the fitting resolution (at most a few hundred pixels) can use.
MAX_PIXELS = 16384


@dataclass(frozen=True)
class PhotoImage:
    """A photo as linear RGB (height, width, 3) and per-pixel weights (height, width)."""

    rgb: np.ndarray
    weight: np.ndarray


def _error(path: Path, message: str) -> InputError:
    return InputError(Diagnostic("error", message, str(path)))


def _is_animated_png(path: Path) -> bool:
    data = path.read_bytes()
    idat = data.find(b"IDAT")
    actl = data.find(b"acTL")
    return actl != -1 and (idat == -1 or actl < idat)


def _jpeg_frame_marker(path: Path) -> int | None:
    """The JPEG's start-of-frame marker (0xC0 ... 0xCF), walking the segments."""
    data = path.read_bytes()
    i = 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # DHT, JPG, DAC are not frames
            return marker
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None


def read_photo(path: Path, *, encoding: str | None = None) -> PhotoImage:
    """Read one photo at its own resolution."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".png" and _is_animated_png(path):
        raise _error(path, "animated PNG: a photo must be a single image")
    if suffix in (".jpg", ".jpeg") and (_jpeg_frame_marker(path) or 0) >= 0xC9:
        raise _error(path, "arithmetic-coded JPEG: photos must use Huffman coding (spec 2.2)")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise _error(path, f"cannot read image: {oiio.geterror().strip() or 'unknown format'}")
    try:
        spec = inp.spec()
        if spec.get_string_attribute("jpeg:ColorSpace").upper() in ("CMYK", "YCCK") or (
            suffix in (".jpg", ".jpeg") and spec.nchannels == 4
        ):
            raise _error(path, "CMYK JPEG: photos must be RGB (YCbCr) JPEGs")
        if max(spec.width, spec.height) > MAX_PIXELS:
            raise _error(path, f"image is {spec.width} x {spec.height} px; at most {MAX_PIXELS} px a side are accepted")
        pixels = inp.read_image(format=oiio.FLOAT)
        if pixels is None:
            raise _error(path, f"cannot decode image: {inp.geterror().strip() or oiio.geterror().strip()}")
        orientation = spec.get_int_attribute("Orientation", 1)
        integer_format = spec.format.basetype not in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)
    finally:
        inp.close()

    if orientation != 1:
        buf = oiio.ImageBuf(np.ascontiguousarray(pixels))
        buf.specmod().attribute("Orientation", orientation)
        pixels = oiio.ImageBufAlgo.reorient(buf).get_pixels(oiio.FLOAT)
    pixels = np.asarray(pixels, dtype=np.float32).reshape(pixels.shape[0], pixels.shape[1], -1)
    channels = pixels.shape[2]
    if channels in (1, 2):  # grey, grey + alpha
        rgb = np.repeat(pixels[..., :1], 3, axis=2)
    elif channels in (3, 4):  # RGB, RGBA (alpha is not a weight: a mask file is)
        rgb = pixels[..., :3]
    else:
        raise _error(path, f"image has {channels} channels; expected grey, RGB or RGBA")

    if not np.all(np.isfinite(rgb)):
        bad = int(np.sum(~np.isfinite(rgb).all(axis=2)))
        raise _error(path, f"{bad} pixels are NaN or infinite")
    if np.min(rgb) < 0:
        raise _error(path, "image has negative pixel values; photos record non-negative light")
    if np.max(rgb) <= 0:
        raise _error(path, "image is all black: no light reached the camera (or the exposure is wrong)")

    weight = np.ones(rgb.shape[:2], np.float32)
    if integer_format:
        weight[np.max(rgb, axis=2) >= SATURATION] = 0.0
    if encoding is None:
        encoding = "linear" if suffix in (".exr", ".hdr") else "srgb"
    if encoding == "srgb":
        rgb = srgb_to_linear(np.clip(rgb, 0.0, 1.0)).astype(np.float32)
    return PhotoImage(np.ascontiguousarray(rgb), weight)


def check_aspect(path: Path, image: PhotoImage, width: int, height: int) -> None:
    """Refuse a photo whose aspect ratio differs from the camera's by over 1 %."""
    h, w = image.weight.shape
    if abs((w / h) / (width / height) - 1.0) > 0.01:
        raise _error(path, f"photo is {w} x {h} px but the camera is {width} x {height}: the aspect ratios differ")


def resample(image: PhotoImage, width: int, height: int) -> PhotoImage:
    """Resample to (height, width) by area averaging, as a box-filtered render
    of the smaller image would see it. A pixel keeps full weight only if every
    source pixel under it had it."""
    if image.weight.shape == (height, width):
        return image
    rgb = resize_local_mean(image.rgb, (height, width), channel_axis=2)
    coverage = resize_local_mean(image.weight, (height, width))
    weight = (coverage > 0.999).astype(np.float32)
    return PhotoImage(rgb.astype(np.float32), weight)


def write_image(path: Path, rgb: np.ndarray, *, encoding: str | None = None) -> None:
    """Write linear RGB: EXR as it is; PNG sRGB-encoded in 8 bits, or with
    ``encoding="linear"`` linear in 16 bits (as scientific cameras write)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    if path.suffix.lower() == ".png" and encoding == "linear":
        data = np.round(np.clip(rgb, 0.0, 1.0) * 65535).astype(np.uint16)
        fmt = oiio.UINT16
    elif path.suffix.lower() == ".png":
        data = np.round(linear_to_srgb(np.clip(rgb, 0.0, 1.0)) * 255).astype(np.uint8)
        fmt = oiio.UINT8
    else:
        data, fmt = rgb, oiio.FLOAT

    def write(tmp: Path) -> None:
        out = oiio.ImageOutput.create(str(path))  # by the real suffix: tmp keeps it too
        if out is None:
            raise _error(path, f"cannot write image: {oiio.geterror().strip()}")
        spec = oiio.ImageSpec(data.shape[1], data.shape[0], data.shape[2], fmt)
        if not out.open(str(tmp), spec) or not out.write_image(data):
            message = out.geterror()
            out.close()
            raise _error(path, f"cannot write image: {message}")
        out.close()

    atomic_write(path, write)
