"""The images of an exported material: found beside the ``.mat`` (or in
``--library`` folders), copied as they are where glTF reads them as OMATS
does, or composed where glTF packs them differently.

Images are decoded as the renderer decodes them (``forward.textures.load_image``),
which needs Mitsuba: it is imported only for a material with maps.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from .._color import linear_to_srgb
from .._diagnostics import Diagnostic, InputError
from .._material import MAP_ROLES, Material
from .._matfile import find_texture, missing_texture_message
from ._pbr import TextureUse

MIME_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}


def find_images(m: Material, image_dir: Path | None, library=(), *, source: str = "<material>") -> dict[str, Path]:
    """The image file of each of ``m``'s maps (the first file name, the one
    a render loads), found as every command finds images
    (:func:`omats_fit._matfile.find_texture`: beside the material in
    ``image_dir``, the current folder if None; a qualified name under the
    ``library`` roots). A missing image is an :class:`InputError` naming
    ``source``."""
    directory = Path(image_dir) if image_dir is not None else Path.cwd()
    found, missing = {}, []
    for role in MAP_ROLES:
        texture_map = getattr(m, role.name)
        if texture_map is None:
            continue
        name = texture_map.file_names[0]
        path = find_texture(directory, name, texture_map.file_types, library)
        if path is None:
            missing.append(Diagnostic("error", missing_texture_message(name, texture_map.file_types, library), source))
        else:
            found[role.name] = path
    if missing:
        raise InputError(missing)
    return found


def _textures():
    """``forward.textures``, once a Mitsuba variant is set."""
    import forward

    forward.use_variant()
    from forward import textures

    return textures


def has_alpha(path: Path) -> bool:
    """Whether an image has an alpha channel."""
    return _textures().has_alpha(path)


def texture_image(use: TextureUse) -> tuple[bytes, str]:
    """The bytes and MIME type of the image one glTF texture slot takes."""
    roles = set(use.sources)
    if roles <= {"metallic_map", "roughness_map"}:
        return _metallic_roughness(use.sources), "image/png"
    if "opacity_map" in roles:
        return _with_alpha(use.sources.get("base_color_map"), use.sources["opacity_map"]), "image/png"
    (path,) = use.sources.values()
    mime = MIME_TYPES.get(path.suffix.lower())
    if mime is None:  # .mat files name png or jpg only; anything else is re-encoded
        return _png(_to_codes(linear_to_srgb(_textures().load_image(path, "color")))), "image/png"
    return path.read_bytes(), mime


def _gray(path: Path) -> np.ndarray:
    return _textures().load_image(path, "gray")[..., 0]


def _same_size(images: list[np.ndarray]) -> list[np.ndarray]:
    """Images resampled (bilinearly) to the largest one's size."""
    from skimage.transform import resize

    shape = max((im.shape[:2] for im in images), key=lambda s: s[0] * s[1])
    return [im if im.shape[:2] == shape else resize(im, shape, order=1, preserve_range=True) for im in images]


def _metallic_roughness(sources: dict[str, Path]) -> bytes:
    """glTF's packed map: roughness in green, metallic in blue, raw values
    (red, occlusion, is unused: 1). A missing one is 1, its factor carries it."""
    metallic, roughness = (_gray(sources[r]) if r in sources else None for r in ("metallic_map", "roughness_map"))
    present = _same_size([im for im in (metallic, roughness) if im is not None])
    it = iter(present)
    metallic = next(it) if metallic is not None else None
    roughness = next(it) if roughness is not None else None
    shape = present[0].shape
    ones = np.ones(shape, np.float32)
    rgb = np.stack([ones, ones if roughness is None else roughness, ones if metallic is None else metallic], axis=-1)
    return _png(_to_codes(rgb))


def _with_alpha(color_path: Path | None, opacity_path: Path) -> bytes:
    """RGBA: the base colour (sRGB codes as stored; white without a map)
    and the opacity map as alpha, which glTF reads from the base colour."""
    alpha = _gray(opacity_path)
    if color_path is None:
        rgb = np.ones(alpha.shape + (3,), np.float32)
    else:
        rgb = linear_to_srgb(_textures().load_image(color_path, "color"))
        rgb, alpha = _same_size([rgb, alpha])
    return _png(_to_codes(np.concatenate([rgb, alpha[..., None]], axis=-1)))


def _to_codes(values: np.ndarray) -> np.ndarray:
    return np.round(np.clip(values, 0.0, 1.0) * 255.0).astype(np.uint8)


def _png(codes: np.ndarray) -> bytes:
    """An 8-bit PNG of ``codes`` (rows from the top), as bytes."""
    import OpenImageIO as oiio

    handle, name = tempfile.mkstemp(suffix=".png")
    os.close(handle)
    try:
        out = oiio.ImageOutput.create(name)
        spec = oiio.ImageSpec(codes.shape[1], codes.shape[0], codes.shape[2], oiio.UINT8)
        spec.attribute("oiio:UnassociatedAlpha", 1)  # PNG's alpha is straight: colours as they are
        if out is None or not out.open(name, spec) or not out.write_image(np.ascontiguousarray(codes)):
            raise OSError(f"cannot encode PNG: {(out.geterror() if out else '') or oiio.geterror()}")
        out.close()
        return Path(name).read_bytes()
    finally:
        os.unlink(name)
