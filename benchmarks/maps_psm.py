"""Real photos: a public photometric-stereo set (twelve photos of a painted
figurine under twelve known directional lights, with a mask) converted into
captures, fitted on eight lights with and without ``--maps base_color``,
and the other four predicted.

    python -m benchmarks.maps_psm PSM_DIR OBJECT [--work DIR] [--scale 2]

``PSM_DIR`` is the ``psmImages`` folder of the University of Washington's
CSE 455/576 photometric-stereo project (Steven Seitz's data; a copy is in the
GitHub repository ``xiumingzhang/photometric-stereo``): ``lights.txt`` (12
unit directions towards the lights, x right, y up, z towards the camera) and
``OBJECT/OBJECT.{0..11,mask}.tga`` (512 x 340, 8-bit). The set is not in git.

The set has no geometry and no light intensities: the lights are taken to be
alike (their irradiance set from the fitted photos, :func:`irradiance`), the camera orthographic, and the
surface is what Lambertian photometric stereo gives from the **eight fitted
photos only** (per pixel the least-squares ``rho n`` of their grey values,
shadows and highlights left out by rank; the normals integrated into a height
field by Frankot-Chellappa), written as an OBJ with those normals. Both fits
see that mesh and those eight photos; the held-out four are never used
before they are predicted. Prints and writes the result into
``benchmarks/results_maps.md`` (its "Real photos" section).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from benchmarks.maps import save_strip

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CLI = [sys.executable, "-m", "omats_fit"]
HELD_OUT = (1, 4, 7, 10)
#: Metres per pixel of the downscaled photos: the figurine about 0.2 m tall.
PIXEL_M = 0.001
#: The lights' irradiance is set so that the photometric albedo of the brightest texels (99th percentile
#: over pixels and channels, from the fitted photos) is this base colour: a fitted exposure gain trades
#: exactly against the base colour, and the owl's fit put its red at the bound 1.0 (gain 1.43 at irradiance
#: 1, 0.357 at 4), clipping half of the map's red texels (held out: uniform 0.336, map 0.218, ratio 0.65).
#: At 0.85 the buddha (white plaster) still came out as a white metal at the bounds, over half its map's
#: texels clipped at 1 (held out: uniform 0.225, map 0.234); 0.6 leaves the model room.
BRIGHTEST_ALBEDO = 0.6
SPP = 16


def read_set(psm: Path, name: str, scale: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(photos (12, h, w, 3) in 0-1, mask (h, w), lights (12, 3))``, the
    photos box-filtered by ``scale`` and the mask kept where a whole block is in it."""
    lights = np.loadtxt(psm / "lights.txt", skiprows=1)
    photos = np.stack([np.asarray(Image.open(psm / name / f"{name}.{i}.tga").convert("RGB"), float) / 255 for i in range(12)])
    mask = np.asarray(Image.open(psm / name / f"{name}.mask.tga").convert("L")) > 127
    h, w = (mask.shape[0] // scale) * scale, (mask.shape[1] // scale) * scale
    blocks = lambda a: a[..., :h, :w, :].reshape(*a.shape[:-3], h // scale, scale, w // scale, scale, a.shape[-1])  # noqa: E731
    photos = blocks(photos).mean(axis=(-4, -2))
    mask = blocks(mask[..., None]).all(axis=(-4, -2))[..., 0]
    return photos, mask, lights / np.linalg.norm(lights, axis=1, keepdims=True)


def lambertian_normals(photos: np.ndarray, mask: np.ndarray, lights: np.ndarray) -> np.ndarray:
    """Per pixel the unit normal (h, w, 3; x right, y up, z towards the
    camera) of the least-squares ``I = L (rho n)`` over its photos, without
    the darkest two (shadows) and the brightest one (a highlight) of each pixel."""
    grey = photos.mean(axis=-1)[:, mask]  # (photos, pixels)
    order = np.argsort(grey, axis=0)
    keep = np.ones_like(grey, bool)
    for k in (0, 1, -1):
        np.put_along_axis(keep, order[k][None], False, axis=0)
    g = np.zeros((grey.shape[1], 3))
    for p in range(grey.shape[1]):  # 8 x 3 solves: fast enough for 20 000 pixels
        use = keep[:, p]
        g[p] = np.linalg.lstsq(lights[use], grey[use, p], rcond=None)[0]
    normals = np.zeros(mask.shape + (3,))
    normals[..., 2] = 1.0
    n = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
    n[n[:, 2] < 0.05] = [0.0, 0.0, 1.0]  # facing away from the camera: noise
    normals[mask] = n
    return normals


def irradiance(photos: np.ndarray, mask: np.ndarray, lights: np.ndarray, normals: np.ndarray) -> float:
    """The irradiance (all lights alike) at which a Lambertian surface of the
    photos' albedo has its brightest at :data:`BRIGHTEST_ALBEDO`: radiance =
    albedo E cos / pi, the albedo per pixel and channel the least-squares
    ratio of the photos to ``cos`` where the surface is lit well (cos > 0.3)."""
    cos = np.einsum("lk,pk->lp", lights, normals[mask])  # (photos, pixels)
    lit = cos > 0.3
    values = photos[:, mask, :]  # (photos, pixels, 3)
    ratio = (np.where(lit[..., None], values * cos[..., None], 0).sum(0)
             / np.maximum(np.where(lit, cos**2, 0).sum(0), 1e-9)[:, None])  # I / cos = albedo E / pi
    return float(np.pi * np.percentile(ratio, 99) / BRIGHTEST_ALBEDO)


def heights(normals: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Frankot-Chellappa: the height field (pixels, towards the camera)
    whose gradient is nearest the normals' (zero gradient outside the mask)."""
    nz = np.maximum(normals[..., 2], 0.1)
    p = np.where(mask, -normals[..., 0] / nz, 0.0)  # dz/dx, x right
    q = np.where(mask, normals[..., 1] / nz, 0.0)  # dz/drow: rows run down, y up
    h, w = mask.shape
    wx, wy = np.meshgrid(2 * np.pi * np.fft.fftfreq(w), 2 * np.pi * np.fft.fftfreq(h))
    denominator = wx**2 + wy**2
    denominator[0, 0] = 1.0
    z = np.fft.ifft2((-1j * wx * np.fft.fft2(p) - 1j * wy * np.fft.fft2(q)) / denominator).real
    return z - z[mask].min()


def mesh_obj(z: np.ndarray, normals: np.ndarray, mask: np.ndarray) -> str:
    """OBJ text: a vertex per masked pixel (world x right, z up, y away from
    the camera), the photometric normals, two triangles per 2 x 2 block inside the mask."""
    h, w = mask.shape
    index = -np.ones(mask.shape, int)
    index[mask] = np.arange(1, mask.sum() + 1)
    rows, cols = np.nonzero(mask)
    x, up, depth = (cols - w / 2 + 0.5) * PIXEL_M, (h / 2 - rows - 0.5) * PIXEL_M, -z[mask] * PIXEL_M
    n = normals[mask]
    lines = [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in zip(x, depth, up)]
    lines += [f"vn {a:.5f} {-c:.5f} {b:.5f}" for a, b, c in n]  # image (x, y up, z to camera) -> world (x, -z, y)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    whole = (a > 0) & (b > 0) & (c > 0) & (d > 0)
    for i, j, k, m in zip(a[whole], b[whole], c[whole], d[whole]):  # wound to face the camera (-y)
        lines += [f"f {i}//{i} {k}//{k} {j}//{j}", f"f {j}//{j} {k}//{k} {m}//{m}"]
    return "\n".join(lines) + "\n"


def capture(folder: Path, photos: np.ndarray, lights: np.ndarray, which, mask: np.ndarray, train: bool, e: float) -> Path:
    folder.mkdir(parents=True)
    h, w = mask.shape
    Image.fromarray((mask * 255).astype(np.uint8), "L").save(folder / "mask.png")
    lines = ['[sample]\nshape = "mesh"\nfile = "figurine.obj"\n',
             f'[camera]\ntype = "orthographic"\nposition = [0.0, -1.0, 0.0]\ntarget = [0.0, 0.0, 0.0]\nup = [0.0, 0.0, 1.0]\n'
             f"half_width = {w / 2 * PIXEL_M}\nwidth = {w}\nheight = {h}\n"]
    for i in which:
        # The held-out capture names EXR files that are not there: omats-fit render writes them (linear).
        name = f"photo_{i}.png" if train else f"photo_{i}.exr"
        if train:
            Image.fromarray(np.round(np.clip(photos[i], 0, 1) * 255).astype(np.uint8), "RGB").save(folder / name)
        lx, ly, lz = lights[i]
        lines.append(f'[[photo]]\nfile = "{name}"\nmask = "mask.png"\nencoding = "linear"\n'
                     + f'[[photo.light]]\ntype = "directional"\ndirection = [{-lx:.6f}, {lz:.6f}, {-ly:.6f}]\n'
                     f"irradiance = [{e:.5f}, {e:.5f}, {e:.5f}]\n")
    (folder / "capture.toml").write_text("\n".join(lines))
    return folder


def fit(train: Path, out: Path, maps: bool) -> tuple[dict, float]:
    out.mkdir(parents=True)
    extra = ["--maps", "base_color"] if maps else []
    started = time.perf_counter()
    run = subprocess.run([*CLI, str(train), "--out", str(out / "fit.mat"), "--report", str(out / "fit.json"), "--quiet", *extra],
                         capture_output=True, text=True, cwd=ROOT)
    if not (out / "fit.json").exists():
        raise RuntimeError(f"omats-fit failed ({run.returncode}): {run.stderr[-3000:]}")
    return json.loads((out / "fit.json").read_text()), time.perf_counter() - started


def held_out_rms(mat: Path, gain: float, test: Path, photos: np.ndarray, mask: np.ndarray, work: Path) -> tuple[float, list]:
    """``omats-fit render`` of ``mat`` under the held-out lights, times the
    fit's exposure gain, against those photos on the mask: relative RMS
    (all four together) and per photo."""
    from omats_fit.capture.photos import read_photo

    subprocess.run([*CLI, "render", str(mat), "--capture", str(test), "--out", f"{work}/", "--spp", str(SPP)], check=True,
                   capture_output=True, cwd=ROOT)
    error = total = 0.0
    each = []
    for i in HELD_OUT:
        render = gain * read_photo(work / f"photo_{i}.exr").rgb
        e, t = float(np.sum((render - photos[i])[mask] ** 2)), float(np.sum(photos[i][mask] ** 2))
        error, total = error + e, total + t
        each.append(np.sqrt(e / t))
    return float(np.sqrt(error / total)), each


def picture(photos: np.ndarray, work: Path, path: Path, shown: int = HELD_OUT[2]) -> None:
    """A held-out photo | the uniform fit's prediction | the map fit's |
    the base colour map | its coverage, sRGB, 256 px high."""
    from omats_fit.capture.photos import read_photo
    from omats_fit.common.color import linear_to_srgb

    srgb = lambda a: Image.fromarray(np.round(np.clip(linear_to_srgb(np.clip(a, 0, 1)), 0, 1) * 255).astype(np.uint8), "RGB")  # noqa: E731
    panels = [srgb(photos[shown])] + [srgb(read_photo(work / f"render_{k}" / f"photo_{shown}.exr").rgb) for k in ("uni", "bas")]
    panels += [Image.open(work / "base_colour_map" / name).convert("RGB") for name in ("fit_base_color.png", "fit_coverage.png")]
    save_strip(panels, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("psm", type=Path)
    parser.add_argument("object", nargs="?", default="owl")
    parser.add_argument("--scale", type=int, default=2, help="box-filter the photos by this factor (default 2: 256 x 170)")
    parser.add_argument("--work", type=Path)
    args = parser.parse_args()
    photos, mask, lights = read_set(args.psm, args.object, args.scale)
    fitted = [i for i in range(12) if i not in HELD_OUT]
    normals = lambertian_normals(photos[fitted], mask, lights[fitted])
    z = heights(normals, mask)
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        e = irradiance(photos[fitted], mask, lights[fitted], normals)
        print(f"irradiance {e:.4f}", flush=True)
        train = capture(work / "train", photos, lights, fitted, mask, train=True, e=e)
        test = capture(work / "test", photos, lights, HELD_OUT, mask, train=False, e=e)
        obj = mesh_obj(z, normals, mask)
        for folder in (train, test):
            (folder / "figurine.obj").write_text(obj)
        rows = {}
        for label, maps in (("uniform", False), ("base colour map", True)):
            report, wall = fit(train, work / label.replace(" ", "_"), maps)
            gain = float(report.get("exposure_gain") or 1.0)
            rms, each = held_out_rms(work / label.replace(" ", "_") / "fit.mat", gain, test, photos, mask, work / f"render_{label[:3]}")
            rows[label] = {"held_out": rms, "each": each, "fit_rms": report["verdict"]["relative_rms"], "gain": gain,
                           "verdict": report["verdict"]["status"], "wall_s": wall, "material": report["material"],
                           "maps": {k: v for k, v in report.get("maps", {}).get("base_color", {}).items() if k in ("size", "sigma", "coverage")}}
            print(label, json.dumps(rows[label], default=float), flush=True)
        picture(photos, work, HERE / "plots" / f"maps_psm_{args.object}.png")
    ratio = rows["base colour map"]["held_out"] / rows["uniform"]["held_out"]
    print(f"ratio {ratio:.3f}")
    lines = [f"`python -m benchmarks.maps_psm PSM_DIR {args.object} --scale {args.scale}`: {args.object}, {photos.shape[2]} x "
             f"{photos.shape[1]} px, fitted on lights {', '.join(map(str, fitted))}, held out {', '.join(map(str, HELD_OUT))}.", "",
             "| fit | relative RMS on the fitted photos | held-out relative RMS (each) | verdict | wall s |", "|---|---|---|---|---|"]
    for label, r in rows.items():
        lines.append(f"| {label} | {r['fit_rms']:.3f} | {r['held_out']:.3f} ({', '.join(f'{e:.3f}' for e in r['each'])}) | "
                     f"{r['verdict']} | {r['wall_s']:.0f} |")
    lines += ["", f"Held-out ratio, map / uniform: **{ratio:.2f}** (target at most 0.6)."]
    print("\n".join(lines))
    write_section(args.object, lines)


PSM_START, PSM_END = "<!-- real photos: python -m benchmarks.maps_psm -->", "<!-- end of real photos -->"


def write_section(name: str, lines: list[str]) -> None:
    """``lines`` as the object's part of results_maps.md's real-photos section (other objects' parts kept)."""
    path = HERE / "results_maps.md"
    text = path.read_text()
    if PSM_START not in text:
        from benchmarks.maps_curved import before_speed

        text = before_speed(text, "## Real photos\n\n" + PSM_START + "\n" + PSM_END + "\n")
    before, _, rest = text.partition(PSM_START)
    section, _, after = rest.partition(PSM_END)
    parts = {}
    for part in section.strip().split("\n<!-- object: ")[0:]:
        if part.strip():
            key, _, body = part.removeprefix("<!-- object: ").partition(" -->\n")
            parts[key] = body.strip("\n")
    parts[name] = "\n".join(lines)
    body = "\n".join(f"<!-- object: {k} -->\n{v}\n" for k, v in sorted(parts.items()))
    path.write_text(before + PSM_START + "\n" + body + PSM_END + after)


if __name__ == "__main__":
    main()
