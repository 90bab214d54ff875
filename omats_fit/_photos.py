"""Reading photos: linear RGB in float32, with a weight per pixel.

PNG and JPEG are sRGB-encoded unless the capture says ``encoding = "linear"``;
EXR and HDR are linear. 8- and 16-bit PNGs are accepted; the EXIF orientation
is applied. Anything the spec or physics rules out, a truncated or corrupt file
included, is an :class:`InputError` naming the file.

Clipped pixels are data, not gaps: an integer photo's channel at its clip level
(``SATURATION`` of full scale) says "the true value is at least this", and a
channel at 0 says "at most ``floor``". Both keep their weight; ``clipped`` and
``floor`` let the fit treat them as the bounds they are (censored data).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from ._color import linear_to_srgb, srgb_to_linear
from ._diagnostics import Diagnostic, InputError
from ._io import atomic_write, read_regular_file

#: An integer photo's channel at or above this fraction of full scale is
#: clipped: sensors and JPEG encoders roll off or overshoot in the last
#: percent, so a value there only bounds the true one from below.
SATURATION = 0.99
#: Larger photos are refused: they cost memory and carry no more information
#: than the fitting resolution (at most a few hundred pixels) can use.
MAX_PIXELS = 16384
#: And so are photos of more pixels in all than this (8192 x 8192, 64 Mpx: more
#: than any camera's 50 Mpx), before decoding: a 1.5 MB PNG whose header said
#: 16000 x 16000 x 16-bit took 27 s and 6.3 GB to decode. The fit uses at most
#: 4096 px a side.
MAX_PHOTO_PIXELS = 8192 * 8192
#: The largest photo file read (bytes); a device or FIFO is not read at all.
MAX_PHOTO_BYTES = 1 << 30
#: Alpha at or above this counts as opaque: an RGBA photo's alpha is a mask.
OPAQUE = 0.5
#: The standard deviation of uniform rounding error, in units of one step.
_ROUNDING_SD = 1.0 / np.sqrt(12.0)
#: The median absolute deviation of normal noise, in units of its standard
#: deviation (Donoho & Johnstone's robust noise estimate divides by it).
_MAD_PER_SD = 0.6745


@dataclass(frozen=True)
class PhotoImage:
    """A photo as linear RGB (height, width, 3) and per-pixel weights (height, width).

    ``clipped`` (bool, height x width x 3; None for float photos) is True where
    a channel of an integer photo was at its clip level: the true value is at
    least ``rgb`` there. ``floor`` is the linear value one quantisation step
    above 0 (0 for float photos): a channel at 0 says only "at most ``floor``".
    ``encoding`` and ``step`` (one quantisation step in the encoded values, 0
    for float photos) are what :func:`noise_sd` needs.
    """

    rgb: np.ndarray
    weight: np.ndarray
    clipped: np.ndarray | None = None
    floor: float = 0.0
    encoding: str = "linear"
    step: float = 0.0
    #: Whether an alpha channel left some pixels out (see :data:`OPAQUE`).
    alpha_masked: bool = False


def alpha_note(path: Path) -> str | None:
    """The report's note for a photo with an alpha channel (from its header), or None."""
    with _quiet_stderr():
        inp = oiio.ImageInput.open(str(path))
        if inp is None:
            return None
        try:
            spec = inp.spec()
            alpha = spec.alpha_channel >= 0 or spec.nchannels in (2, 4)
        finally:
            inp.close()
    return f"{Path(path).name}: its alpha channel is used as a mask (pixels with alpha below {OPAQUE:g} are not fitted)" if alpha else None


def _error(path: Path, message: str) -> InputError:
    return InputError(Diagnostic("error", message, str(path)))


def _is_animated_png(data: bytes) -> bool:
    idat = data.find(b"IDAT")
    actl = data.find(b"acTL")
    return actl != -1 and (idat == -1 or actl < idat)


def _jpeg_frame_marker(data: bytes) -> int | None:
    """The JPEG's start-of-frame marker (0xC0 ... 0xCF), walking the segments."""
    i = 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # DHT, JPG, DAC are not frames
            return marker
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None


@contextlib.contextmanager
def _quiet_stderr():
    """Keep the image libraries' own messages (libpng's "libpng error: ...")
    off the terminal: OpenImageIO reports the same problem through geterror,
    which goes into our message. Redirects file descriptor 2 meanwhile."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _oiio_error(inp=None) -> str:
    """The first line of OpenImageIO's pending error messages (reading them
    clears them); the lines after it repeat it in libpng's words."""
    messages = []
    for source in (inp, oiio):
        try:
            messages.append(source.geterror() if source is not None else "")
        except UnicodeDecodeError:  # it quotes the file's own bytes
            messages.append("(a message that is not UTF-8)")
    lines = [line.strip() for m in messages for line in m.splitlines() if line.strip()]
    return lines[0] if lines else ""


def _decode(path: Path):
    """(pixels, spec) as OpenImageIO reads them; an InputError for a file it
    cannot read completely."""
    try:
        return _decode_quietly(path)
    except UnicodeDecodeError:  # a header's text (an attribute, a name) that is not UTF-8
        raise _error(path, "cannot read image: its header holds text that is not UTF-8 (a corrupt file?)") from None


def _decode_quietly(path: Path):
    with _quiet_stderr():
        inp = oiio.ImageInput.open(str(path))
        if inp is None:
            raise _error(path, f"cannot read image: {_oiio_error() or 'unknown format'}")
        try:
            spec = inp.spec()
            if spec.get_string_attribute("jpeg:ColorSpace").upper() in ("CMYK", "YCCK") or (
                path.suffix.lower() in (".jpg", ".jpeg") and spec.nchannels == 4
            ):
                raise _error(path, "CMYK JPEG: photos must be RGB (YCbCr) JPEGs")
            if max(spec.width, spec.height) > MAX_PIXELS:
                raise _error(path, f"image is {spec.width} x {spec.height} px; at most {MAX_PIXELS} px a side are accepted")
            if spec.width * spec.height > MAX_PHOTO_PIXELS:
                raise _error(path, f"image is {spec.width} x {spec.height} = {spec.width * spec.height} px; at most "
                                   f"{MAX_PHOTO_PIXELS} (8192 x 8192) are decoded: scale it down (the fit uses at most 4096 px a side)")
            if min(spec.width, spec.height) < 1 or spec.nchannels < 1:
                raise _error(path, f"image is {spec.width} x {spec.height} px with {spec.nchannels} channels: it holds no pixel")
            pixels = inp.read_image(format=oiio.FLOAT)
            # A truncated or corrupt file can still decode in part (libjpeg
            # fills the rest grey): the error flag is what tells.
            if pixels is None or inp.has_error:
                raise _error(path, f"cannot decode image (truncated or corrupt?): {_oiio_error(inp) or 'no pixels'}")
        finally:
            inp.close()
    expected = (spec.height, spec.width, spec.nchannels)
    if np.shape(pixels) not in (expected, expected[:2]):
        raise _error(path, f"decoded {np.shape(pixels)} pixels but the header says {spec.width} x {spec.height} x {spec.nchannels}")
    return pixels, spec


def read_photo(path: Path, *, encoding: str | None = None, allow_black: bool = False) -> PhotoImage:
    """Read one photo at its own resolution (``allow_black`` for a mask)."""
    path = Path(path)
    suffix = path.suffix.lower()
    data = read_regular_file(path, MAX_PHOTO_BYTES, "an image")
    if suffix == ".png" and _is_animated_png(data):
        raise _error(path, "animated PNG: a photo must be a single image")
    if suffix in (".jpg", ".jpeg") and (_jpeg_frame_marker(data) or 0) >= 0xC9:
        raise _error(path, "arithmetic-coded JPEG: photos must use Huffman coding (spec 2.2)")
    pixels, spec = _decode(path)
    orientation = spec.get_int_attribute("Orientation", 1)
    integer_format = spec.format.basetype not in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)

    if orientation != 1:
        buf = oiio.ImageBuf(np.ascontiguousarray(pixels))
        buf.specmod().attribute("Orientation", orientation)
        pixels = oiio.ImageBufAlgo.reorient(buf).get_pixels(oiio.FLOAT)
    pixels = np.asarray(pixels, dtype=np.float32).reshape(pixels.shape[0], pixels.shape[1], -1)
    channels = pixels.shape[2]
    alpha = None
    if channels in (1, 2):  # grey, grey + alpha
        rgb = np.repeat(pixels[..., :1], 3, axis=2)
    elif channels in (3, 4):  # RGB, RGBA
        rgb = pixels[..., :3]
    else:
        raise _error(path, f"image has {channels} channels; expected grey, RGB or RGBA")

    if not np.all(np.isfinite(rgb)):
        bad = int(np.sum(~np.isfinite(rgb).all(axis=2)))
        raise _error(path, f"{bad} pixels are NaN or infinite")
    if np.min(rgb) < 0:
        raise _error(path, "image has negative pixel values; photos record non-negative light")
    if np.max(rgb) <= 0 and not allow_black:
        raise _error(path, "image is all black: no light reached the camera (or the exposure is wrong)")

    if encoding is None:
        encoding = "linear" if suffix in (".exr", ".hdr") else "srgb"
    decode = srgb_to_linear if encoding == "srgb" else (lambda v: v)
    clipped, floor, step = None, 0.0, 0.0
    if integer_format:
        clipped = rgb >= SATURATION
        step = 1.0 / (2.0 ** (8 * spec.format.size()) - 1)  # 8-bit: 1/255, 16-bit: 1/65535
        floor = float(decode(step))
    if encoding == "srgb":
        rgb = srgb_to_linear(np.clip(rgb, 0.0, 1.0)).astype(np.float32)
    if channels in (2, 4) and not allow_black:  # a photo's alpha (a mask file's is ignored: its grey is the mask)
        alpha = pixels[..., -1]
    # Transparent pixels were read as black at full weight (a poor_fit at 57 %
    # RMS): an alpha channel is a mask, intersected with the sample's silhouette.
    weight = np.ones(rgb.shape[:2], np.float32) if alpha is None else (alpha >= OPAQUE).astype(np.float32)
    if alpha is not None and not weight.any():
        raise _error(path, "the photo's alpha channel is transparent everywhere: no pixel to fit")
    return PhotoImage(np.ascontiguousarray(rgb), weight, clipped, floor, encoding, step, alpha_masked=alpha is not None and not weight.all())


def check_aspect(path: Path, image: PhotoImage, width: int, height: int) -> None:
    """Refuse a photo whose aspect ratio differs from the camera's by over 1 %."""
    h, w = image.weight.shape
    if abs((w / h) / (width / height) - 1.0) > 0.01:
        raise _error(path, f"photo is {w} x {h} px but the camera is {width} x {height}: the aspect ratios differ")


def resample(image: PhotoImage, width: int, height: int) -> PhotoImage:
    """Resample to (height, width) by area averaging, as a box-filtered render
    of the smaller image would see it. A pixel keeps full weight only if every
    source pixel under it had it; a channel is clipped if any source pixel
    under it was (its mean is then a lower bound)."""
    if image.weight.shape == (height, width):
        return image
    # Imported here: it brings scipy.ndimage and scipy.spatial (0.2-0.4 s),
    # which a photo at the fit's size never needs.
    from skimage.transform import resize_local_mean

    rgb = resize_local_mean(image.rgb, (height, width), channel_axis=2)
    coverage = resize_local_mean(image.weight, (height, width))
    weight = (coverage > 0.999).astype(np.float32)
    clipped = image.clipped
    if clipped is not None:
        # Any overlap counts; the tolerance only absorbs rounding in the overlaps.
        clipped = resize_local_mean(clipped.astype(np.float32), (height, width), channel_axis=2) > 1e-6
    return dataclasses.replace(image, rgb=rgb.astype(np.float32), weight=weight, clipped=clipped)


def _encode(image: PhotoImage, linear: np.ndarray) -> np.ndarray:
    return linear_to_srgb(np.clip(linear, 0.0, 1.0)) if image.encoding == "srgb" else linear


def _linear_width(image: PhotoImage, level: np.ndarray, width: float) -> np.ndarray:
    """How wide, in linear units, the interval of encoded values ``level`` +-
    ``width`` / 2 is (sRGB's steps widen with the level)."""
    if image.encoding != "srgb":
        return np.full(np.shape(level), width)
    lo, hi = np.clip(level - width / 2, 0.0, 1.0), np.clip(level + width / 2, 0.0, 1.0)
    return srgb_to_linear(hi) - srgb_to_linear(lo)


def _sensor_sd(encoded: np.ndarray, usable: np.ndarray) -> float | None:
    """Noise standard deviation of encoded values, from the finest diagonal
    Haar wavelet detail (a - b - c + d) / 2 of 2 x 2 blocks that lie wholly in
    ``usable``: its median absolute value / 0.6745 (Donoho & Johnstone's
    robust estimate, the one skimage.restoration.estimate_sigma makes with a
    db2 wavelet; PyWavelets, which that needs, is not a dependency). Smooth
    shading contributes nothing to this detail; only edges and texture bias it
    upwards, and the median ignores them unless they cover most blocks."""
    h, w = (encoded.shape[0] // 2) * 2, (encoded.shape[1] // 2) * 2
    e, u = encoded[:h, :w], usable[:h, :w]
    detail = (e[0::2, 0::2] - e[0::2, 1::2] - e[1::2, 0::2] + e[1::2, 1::2]) / 2
    whole = u[0::2, 0::2] & u[0::2, 1::2] & u[1::2, 0::2] & u[1::2, 1::2]
    values = np.abs(detail[whole])
    return float(np.median(values) / _MAD_PER_SD) if values.size else None


def noise_sd(photo: PhotoImage, small: PhotoImage, pixels: np.ndarray) -> float:
    """The noise standard deviation of one pixel of ``small`` (``photo``
    resampled), in its linear units, over its ``pixels`` (bool, the sample).

    Two parts, added in quadrature:

    * quantisation: one step / sqrt(12) (uniform rounding error), turned into
      linear units at each pixel's level, the median over ``pixels``. It is
      not reduced by resampling: over smooth shading the rounding errors of
      neighbouring pixels are alike and do not average out.
    * sensor noise: estimated from ``photo`` itself at its own resolution in
      its encoded values (:func:`_sensor_sd` per channel, over the sample's
      pixels where that channel is neither clipped nor 0; the mean over the
      channels), turned into linear units at the median level there, then divided by the square root of the number of photo
      pixels averaged into one pixel of ``small`` (independent noise).

    Where the sensor noise exceeds a step it already holds the rounding
    error, which is then counted twice: a slight overestimate (at most
    sqrt(2), where the two are equal).
    """
    if not pixels.any():
        return 0.0
    level = _encode(photo, small.rgb[pixels])
    quantisation = float(np.median(_linear_width(photo, level, photo.step))) * _ROUNDING_SD if photo.step else 0.0

    h, w = photo.weight.shape
    rows = np.minimum(np.arange(h) * pixels.shape[0] // h, pixels.shape[0] - 1)
    cols = np.minimum(np.arange(w) * pixels.shape[1] // w, pixels.shape[1] - 1)
    on_sample = pixels[np.ix_(rows, cols)] & (photo.weight > 0)  # nearest-neighbour upsampling
    usable = on_sample[..., None] & (photo.rgb > 0)  # per channel: a 0 or a clipped value is not noisy
    if photo.clipped is not None:
        usable &= ~photo.clipped
    encoded = _encode(photo, photo.rgb)
    sds = [sd for k in range(3) if (sd := _sensor_sd(encoded[..., k], usable[..., k])) is not None]
    sensor = 0.0
    if sds:
        median_level = np.median(encoded[usable])
        sensor = float(_linear_width(photo, median_level, 2 * float(np.mean(sds)))) / 2
    averaged = (h * w) / (pixels.shape[0] * pixels.shape[1])
    return float(np.hypot(quantisation, sensor / np.sqrt(averaged)))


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
