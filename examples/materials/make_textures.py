"""Writes the small texture images the example materials reference.

Run from anywhere: ``python examples/materials/make_textures.py``. The images
are 64 x 64 (a power of two, spec 2.2), tile seamlessly (every pattern is
periodic over the image), carry no metadata, and are RGB or grayscale as the
map's role asks (spec 2.4): grayscale for metallic, roughness and opacity
maps, RGB for colour and normal maps. The output is committed; rerunning
gives the same images.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

SIZE = 64
HERE = Path(__file__).parent
_u, _v = np.meshgrid(np.arange(SIZE) / SIZE, np.arange(SIZE) / SIZE)  # u right, v down the rows


def _noise(rng, smooth: float) -> np.ndarray:
    """Periodic noise in [0, 1]: white noise low-passed in the Fourier domain."""
    f = np.fft.fftfreq(SIZE)
    gain = np.exp(-(f[:, None] ** 2 + f[None, :] ** 2) * (SIZE / smooth) ** 2)
    n = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((SIZE, SIZE))) * gain))
    return (n - n.min()) / (n.max() - n.min())


def _wave(cycles_u: int, cycles_v: int, phase=0.0) -> np.ndarray:
    """A periodic stripe pattern in [0, 1]."""
    return 0.5 + 0.5 * np.sin(2 * np.pi * (cycles_u * _u + cycles_v * _v + phase))


def _rgb(weight: np.ndarray, dark, light) -> np.ndarray:
    w = weight[..., None]
    return (1 - w) * np.asarray(dark, float) + w * np.asarray(light, float)


def _normal(height: np.ndarray, strength: float) -> np.ndarray:
    """A tangent-space normal map of ``height`` (x along +u, y along +v up the
    image, the OpenGL convention of forward.textures), as 8-bit RGB values."""
    dh_du = (np.roll(height, -1, axis=1) - np.roll(height, 1, axis=1)) / 2
    dh_dv = -(np.roll(height, -1, axis=0) - np.roll(height, 1, axis=0)) / 2  # rows run down, v up
    n = np.stack([-strength * dh_du, -strength * dh_dv, np.ones_like(height)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return 128 + 127 * n  # (128, 128, 255) is the flat normal


def _save(name: str, values: np.ndarray, *, codes: bool = False) -> None:
    """``values`` in [0, 1], or 8-bit ``codes`` (normal maps)."""
    codes = np.clip(np.round(values if codes else values * 255), 0, 255).astype(np.uint8)
    image = Image.fromarray(codes, "L" if codes.ndim == 2 else "RGB")
    if name.endswith(".jpg"):
        image.save(HERE / name, quality=92)
    else:
        image.save(HERE / name, optimize=True)


def main() -> None:
    rng = np.random.default_rng(2025)

    # painted_wood.mat: oak veneer grain, a matching roughness and normal map.
    warp = _noise(rng, 6)
    grain = _wave(0, 6, 0.35 * warp + 0.05 * _wave(3, 0))
    fibres = _noise(rng, 1.5)
    wood = np.clip(0.75 * grain ** 3 + 0.25 * fibres, 0, 1)
    _save("oak_veneer.jpg", _rgb(wood, (0.78, 0.62, 0.42), (0.50, 0.34, 0.19)))
    _save("oak_roughness.png", 0.45 + 0.2 * wood)
    _save("oak_normal.png", _normal(wood, 3.0), codes=True)

    # velvet.mat: a woven pile, dark and bright threads.
    weave = np.where((np.floor(_u * 16) + np.floor(_v * 16)) % 2 == 0, _wave(16, 0), _wave(0, 16))
    pile = 0.7 * weave + 0.3 * _noise(rng, 2)
    _save("velvet_weave.png", _rgb(pile, (0.22, 0.02, 0.07), (0.52, 0.10, 0.22)))

    # lamp.mat: a fabric shade, its glow and its opacity.
    cloth = 0.6 * _wave(8, 0) * _wave(0, 8) + 0.4 * _noise(rng, 3)
    _save("lamp_shade.png", _rgb(cloth, (0.85, 0.72, 0.55), (1.0, 0.95, 0.85)))
    _save("lamp_shade_alpha.png", 0.75 + 0.2 * cloth)

    # every_key.mat: one image per map role.
    tiles = _wave(4, 0) * _wave(0, 4)
    _save("every_key_color.png", _rgb(tiles, (0.8, 0.7, 0.6), (0.4, 0.3, 0.2)))
    _save("every_key_emission.png", 0.2 * tiles[..., None] * np.ones(3))
    _save("every_key_metal.png", (tiles > 0.5).astype(float) * 0.25)
    _save("every_key_opacity.png", 0.8 + 0.2 * tiles)
    _save("every_key_roughness.jpg", 0.3 + 0.2 * _noise(rng, 4))
    _save("every_key_normal.png", _normal(tiles, 2.0), codes=True)
    _save("every_key_coat_normal.png", _normal(_noise(rng, 3), 4.0), codes=True)


if __name__ == "__main__":
    main()
