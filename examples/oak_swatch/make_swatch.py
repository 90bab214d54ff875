"""Makes the oak swatch example: a 20 cm square of a wood-like material, seen
from above by one camera in four photos, each under one point light.

Run from the repository root: ``python examples/oak_swatch/make_swatch.py``.
It writes ``truth_base_color.png`` (a procedural oak: growth rings warped by
smooth noise, with fine grain; 256 x 256, periodic so that it tiles),
``truth.mat`` (the texture in the plane mapping omats-fit chooses for this
swatch, one repeat over the sample) and ``capture.toml``, then renders the
photos with ``omats-fit render truth.mat --capture . --out ./`` (the path
tracer). Rerunning gives the same files.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

HERE = Path(__file__).resolve().parent
SIZE = 256
#: Photo side in pixels (at most 256: the example stays small in git).
PHOTO = 192

CAPTURE = """\
# A 20 cm oak veneer swatch seen from above, one point light per photo.
# Made by make_swatch.py from truth.mat (omats-fit render, path tracer).

[sample]
shape = "plane"
size = 0.2
center = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]

[camera]
type = "perspective"
position = [0.0, -0.06, 0.34]
target = [0.0, 0.0, 0.0]
up = [0.0, 1.0, 0.0]
fov = 34.0
width = {photo}
height = {photo}
{photos}"""

LIGHTS = [(0.35, 0.0, 0.3), (0.0, 0.35, 0.3), (-0.35, 0.0, 0.3), (0.0, -0.35, 0.3)]


def oak(size: int = SIZE, seed: int = 3) -> np.ndarray:
    """sRGB values (size, size, 3) in [0, 1] of a periodic oak-like texture."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(size) / size, np.arange(size) / size)

    def noise(smooth: float) -> np.ndarray:
        f = np.fft.fftfreq(size)
        gain = np.exp(-(f[:, None] ** 2 + f[None, :] ** 2) * (size / smooth) ** 2)
        n = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((size, size))) * gain))
        return (n - n.mean()) / n.std()

    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (6 * u + 0.25 * noise(3.0) + 0.05 * noise(12.0)))
    rings = rings**3  # thin dark late wood in lighter early wood
    grain = 0.5 + 0.5 * np.tanh(noise(90.0))
    light, dark = np.array([0.78, 0.58, 0.38]), np.array([0.45, 0.28, 0.15])
    w = (0.75 * (1 - rings) + 0.25 * grain)[..., None]
    return np.clip(w * light + (1 - w) * dark, 0.0, 1.0)


def truth_material(mapping) -> str:
    t = mapping.transform
    lines = ["type common", "dif 0.62 0.45 0.3", "metallic 0", "roughness 0.45", "tex image png truth_base_color",
             mapping.method if mapping.vector is None else "prj " + " ".join(map(str, mapping.vector))]
    lines += [f"rotate 0 0 {t.rotate:g}", f"offset {t.offset[0]:g} {t.offset[1]:g} 0", f"scale {t.scale[0]:g} {t.scale[1]:g} 0"]
    return "\n".join(lines) + "\n"


def main() -> None:
    from omats_fit import forward

    forward.use_variant()
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.maps.mapping import plane_mapping

    Image.fromarray(np.round(oak() * 255).astype(np.uint8), "RGB").save(HERE / "truth_base_color.png", optimize=True)
    photos = "".join(
        f'\n[[photo]]\nfile = "light_{i}.png"\n[[photo.light]]\ntype = "point"\nposition = {list(p)}\n'
        f"intensity = [0.4, 0.4, 0.4]\n" for i, p in enumerate(LIGHTS)
    )
    (HERE / "capture.toml").write_text(CAPTURE.format(photo=PHOTO, photos=photos))
    capture = load_capture(HERE, photos_must_exist=False)
    (HERE / "truth.mat").write_text(truth_material(plane_mapping(capture.sample)))
    subprocess.run([sys.executable, "-m", "omats_fit", "render", str(HERE / "truth.mat"), "--capture", str(HERE),
                    "--out", f"{HERE}/", "--spp", "64"], check=True)


if __name__ == "__main__":
    main()
