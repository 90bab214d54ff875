"""Maps of samples that are not flat (omats_fit.maps.mapping.view_mapping):
a plane mapping along the first camera's view, round trips through
``omats-fit render`` and ``omats-fit --maps``."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from omats_fit.cli import main

MAP = 32

SPHERE = """\
[sample]
shape = "sphere"
radius = 0.1

[camera]
type = "perspective"
position = [0.05, -0.5, 0.15]
target = [0.0, 0.0, 0.0]
up = [0.0, 0.0, 1.0]
fov = 30.0
width = 64
height = 64
"""

#: Eight point lights on a ring in front of the sample, as a photometric-stereo rig's.
RING = [(0.4 * np.cos(a), -0.4 + 0.2 * np.sin(a), 0.3 * np.sin(a)) for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]


def _linear(srgb):
    from omats_fit.common.color import srgb_to_linear

    return srgb_to_linear(np.asarray(srgb, float))


def _wood(n: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(n) / n, np.arange(n) / n)
    w = 0.5 + 0.5 * np.sin(2 * np.pi * (3 * u + 0.3 * np.sin(2 * np.pi * v)))
    return np.clip(w[..., None] * [0.75, 0.55, 0.35] + (1 - w[..., None]) * [0.4, 0.25, 0.12], 0, 1)


def _capture(folder: Path, rig: str, lights, texture: np.ndarray) -> Path:
    """Photos (EXR, one point light each, deferred shading) of a material
    with ``texture`` as its base colour map in the mapping the fit chooses."""
    from omats_fit import forward

    forward.use_variant()
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.maps.mapping import sample_mapping

    folder.mkdir(exist_ok=True)
    photos = "".join(f'\n[[photo]]\nfile = "light_{i}.exr"\n[[photo.light]]\ntype = "point"\n'
                     f"position = [{x:.4f}, {y:.4f}, {z:.4f}]\nintensity = [0.3, 0.3, 0.3]\n" for i, (x, y, z) in enumerate(lights))
    (folder / "capture.toml").write_text(rig + photos)
    m = sample_mapping(load_capture(folder, photos_must_exist=False))
    t = m.transform
    Image.fromarray(np.round(texture * 255).astype(np.uint8), "RGB").save(folder / "truth_color.png")
    projection = m.method if m.vector is None else "prj " + " ".join(map(str, m.vector))
    (folder / "truth.mat").write_text(
        f"type common\ndif 0.6 0.5 0.4\nmetallic 0\nroughness 0.4\ntex image png truth_color\n{projection}\n"
        f"rotate 0 0 {t.rotate}\noffset {t.offset[0]} {t.offset[1]} 0\nscale {t.scale[0]} {t.scale[1]} 0\n")
    assert main(["render", str(folder / "truth.mat"), "--capture", str(folder), "--out", f"{folder}/", "--renderer", "deferred",
                 "--spp", "4"]) == 0
    return folder


def _fit(folder: Path, out: Path) -> dict:
    out.mkdir()
    assert main([str(folder), "--out", str(out / "fit.mat"), "--report", str(out / "fit.json"), "--maps", "base_color",
                 "--map-size", str(MAP), "--quiet"]) == 0
    return json.loads((out / "fit.json").read_text())


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    base = tmp_path_factory.mktemp("sphere")
    folder = _capture(base / "photos", SPHERE, RING, _wood(MAP))
    return folder, base / "fit", _fit(folder, base / "fit")


def test_the_view_mapping_shows_the_sample_as_the_camera_does():
    """u runs to the image's right and v up, the square spans the sample's
    projection (a sphere's: its diameter, and the margin), centred on it."""
    from omats_fit import forward

    forward.use_variant()
    from omats_fit.maps.mapping import EXTENT_MARGIN, view_mapping

    sample = SimpleNamespace(shape="sphere", radius=0.1, center=(0.3, 0.0, 0.1))
    for up in ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0)):  # a camera turned a quarter: the map turns with it
        camera = SimpleNamespace(position=(0.3, -1.0, 0.1), target=(0.3, 0.0, 0.1), up=up)
        m = view_mapping(sample, camera)
        right = np.cross([0.0, 1.0, 0.0], up)
        c = np.asarray(sample.center)
        uv = m.uv(np.array([c, c + 0.1 * right, c + 0.1 * np.asarray(up), c - 0.1 * right]))
        np.testing.assert_allclose(uv[0], [0.5, 0.5], atol=1e-3)
        assert uv[1, 0] > 0.97 and abs(uv[1, 1] - 0.5) < 1e-3  # to the right: u up to the square's edge
        assert uv[2, 1] > 0.97 and abs(uv[2, 0] - 0.5) < 1e-3  # up: v
        assert uv[3, 0] < 0.03
        assert m.size == pytest.approx(0.2 * (1 + EXTENT_MARGIN), rel=1e-3)


def test_a_sphere_s_base_colour_map_is_recovered(sphere):
    folder, out, report = sphere
    entry = report["maps"]["base_color"]
    assert entry["written"] and entry["mapping"]["along"] == "the first camera's view"
    seen = np.asarray(Image.open(out / "fit_coverage.png")) == 255
    assert 0.5 < seen.mean() < np.pi / 4  # the disc the camera sees, in its square
    fitted = _linear(np.asarray(Image.open(out / "fit_base_color.png"), float) / 255)
    error = (fitted - _linear(_wood(MAP)))[seen]
    psnr = 10 * np.log10(1.0 / np.mean(error**2))
    assert psnr > 40.0, psnr  # measured 45.4 dB
    assert report["verdict"]["status"] == "ok"


def test_a_sphere_s_written_material_renders_its_photos(sphere, tmp_path):
    folder, out, report = sphere
    mat = out / "fit.mat"
    assert "tex image png fit_base_color" in mat.read_text() and "\nprj " in mat.read_text()
    assert main(["check", str(mat)]) == 0
    assert main(["render", str(mat), "--capture", str(folder), "--out", f"{tmp_path}/", "--renderer", "deferred", "--spp", "4"]) == 0
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.capture.photos import read_photo
    from omats_fit.capture.targets import silhouette_weight

    capture = load_capture(folder)
    for i, shot in enumerate(capture.photos):
        photo, render = read_photo(shot.file).rgb, read_photo(tmp_path / f"light_{i}.exr").rgb
        # The pixels the fit compares: the silhouette less its outline (pixels that mix sample and background).
        inside = silhouette_weight(capture.sample, shot.camera) > 0
        relative = np.sqrt(np.mean((render - photo)[inside] ** 2)) / np.sqrt(np.mean(photo[inside] ** 2))
        print("REL", i, relative, report["verdict"]["relative_rms"])
        assert relative < 1.5 * report["verdict"]["relative_rms"], (i, relative)


FOLD = """\
[sample]
shape = "mesh"
file = "fold.obj"

[camera]
type = "perspective"
position = [0.0, -0.6, 0.0]
target = [0.0, 0.0, 0.0]
up = [0.0, 0.0, 1.0]
fov = 24.0
width = 64
height = 64
"""


def _fold_obj(path: Path, turn_degrees: float = 80.0) -> None:
    """A 0.15 m panel facing the camera (-y) with a 0.2 m wing on its right
    turned away by ``turn_degrees`` about a vertical fold; each face with its own normal."""
    w = np.radians(turn_degrees)
    fold, rest = 0.05, 0.2
    far = (fold + rest * np.cos(w), rest * np.sin(w))
    quads = [((-0.1, 0.0), (fold, 0.0), (0.0, -1.0, 0.0)), ((fold, 0.0), far, (-np.sin(w), -np.cos(w), 0.0))]
    lines = []
    for k, ((x0, y0), (x1, y1), n) in enumerate(quads):
        lines += [f"v {x0} {y0} -0.1", f"v {x1} {y1} -0.1", f"v {x1} {y1} 0.1", f"v {x0} {y0} 0.1", f"vn {n[0]} {n[1]} {n[2]}"]
        a = 4 * k + 1
        lines += [f"f {a}//{k + 1} {a + 1}//{k + 1} {a + 2}//{k + 1}", f"f {a}//{k + 1} {a + 2}//{k + 1} {a + 3}//{k + 1}"]
    path.write_text("\n".join(lines) + "\n")


def test_texels_seen_only_at_a_grazing_angle_are_filled_and_marked(tmp_path):
    """The wing meets the view at 80 degrees: its texels are left out of the
    solve, filled, marked 64 in the coverage map, their sigma the picture's
    full scale; the front's are solved. The lights are on the left, so that
    both faces are lit."""
    folder = tmp_path / "photos"
    folder.mkdir()
    _fold_obj(folder / "fold.obj")
    lights = [(-0.3 + 0.1 * np.cos(a), -0.5, 0.25 * np.sin(a)) for a in np.linspace(0, 2 * np.pi, 4, endpoint=False)]
    _capture(folder, FOLD, lights, _wood(MAP))
    report = _fit(folder, tmp_path / "fit")
    coverage = np.asarray(Image.open(tmp_path / "fit" / "fit_coverage.png"))
    sigma = np.asarray(Image.open(tmp_path / "fit" / "fit_base_color_sigma.png"))
    grazing = coverage == 64
    # The wing projects to 0.2 cos(80 deg) = 35 mm of the 0.208 m square, at its right: columns 25 to 30 of 32.
    columns = np.flatnonzero(grazing.mean(axis=0) > 0.5)
    assert 2 <= columns.size <= 6 and columns.min() >= 24, columns
    assert report["maps"]["base_color"]["coverage"]["grazing_only"] == pytest.approx(grazing.mean())
    assert np.all(sigma[grazing] == 255) and np.median(sigma[coverage == 255]) < 64
    assert (coverage == 255).mean() > 0.6  # the front, seen


def test_the_harmonic_fill_keeps_to_the_seen_values():
    """Around a view-mapped sample most of the square is unseen: the harmonic
    fill stays within the seen texels' range, the biharmonic one (a swatch's)
    carries the outline's gradients past it."""
    from omats_fit.maps.fill import fill_unseen

    n = 32
    y, x = np.mgrid[0:n, 0:n]
    seen = (x - 16) ** 2 + (y - 16) ** 2 < 8**2  # a disc in an unseen square
    image = np.where(seen, 0.5 + 0.3 * np.sin(2 * np.pi * x / 12), 0.0)[..., None]  # stripes across the disc
    low, high = image[seen].min(), image[seen].max()
    harmonic = fill_unseen(image, ~seen, order=1)
    assert low - 1e-9 <= harmonic.min() and harmonic.max() <= high + 1e-9
    np.testing.assert_array_equal(harmonic[seen], image[seen])
    biharmonic = fill_unseen(image, ~seen, order=2)
    assert biharmonic.min() < low - 0.05  # measured 0.135 against 0.2


@pytest.mark.parametrize("shape", ["cube", "cylinder", "mesh"])
def test_the_view_mapping_s_square_holds_the_whole_sample(shape):
    """Every point of the sample projects inside the map's square, none within
    a texel of its edge at 64 texels (a bilinear lookup there would wrap to the
    other side), and the square is no larger than the extent and its margin."""
    from omats_fit import forward

    forward.use_variant()
    import mitsuba as mi

    from omats_fit.forward.rig import Camera, Sample
    from omats_fit.forward.scene import SAMPLE_ID, sample_shapes
    from omats_fit.maps.mapping import EXTENT_MARGIN, view_mapping

    panel = Path(__file__).parent / "data" / "curved_panel.obj"
    sample = Sample(shape=shape, center=(0.1, 0.2, -0.05), size=0.2, radius=0.08, height=0.25, file=panel, scale=0.8)
    camera = Camera(position=(0.5, -0.8, 0.4), target=(0.1, 0.2, -0.05), up=(0.0, 0.0, 1.0))
    m = view_mapping(sample, camera)
    shape_ = mi.load_dict(sample_shapes(sample, {"bsdf": {"type": "diffuse"}})[SAMPLE_ID])
    rng = np.random.default_rng(0)
    samples = mi.Point2f(rng.random(20000), rng.random(20000))
    points = np.array(shape_.sample_position(0.0, samples).p, np.float64).T
    uv = m.uv(points)
    inner = 1.0 / 64
    assert uv.min() > inner and uv.max() < 1 - inner, (uv.min(), uv.max())
    spans = uv.max(axis=0) - uv.min(axis=0)
    assert spans.max() > 1 / (1 + EXTENT_MARGIN) - 0.02  # the square is the extent, not more


def test_photos_from_a_second_camera_join_the_first_camera_s_map(tmp_path):
    """A sphere seen from the front and from 60 degrees round: the side
    photos' pixels that face the front camera within 72 degrees enter its
    map, the rest (surface the front projection stretches, or its back,
    which it paints with the front's texels) are left out. The written
    material renders the front photos, and the side photos where they face
    the front, as the fit does; the rest of the side photos it cannot."""
    from omats_fit import forward

    forward.use_variant()
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.capture.photos import read_photo
    from omats_fit.capture.targets import photo_targets
    from omats_fit.maps.mapping import footprints, sample_mapping

    side = "\n[photo.camera]\nposition = [0.433, -0.25, 0.0]\n"  # 0.5 m away, 60 degrees round from the front
    rig = SPHERE.replace("position = [0.05, -0.5, 0.15]", "position = [0.0, -0.5, 0.0]")
    folder = tmp_path / "photos"
    folder.mkdir()
    photos = "".join(f'\n[[photo]]\nfile = "{view}_{i}.exr"{camera}\n[[photo.light]]\ntype = "point"\n'
                     f"position = [{x:.4f}, {y:.4f}, {z:.4f}]\nintensity = [0.3, 0.3, 0.3]\n"
                     for view, camera in (("front", ""), ("side", side)) for i, (x, y, z) in enumerate(RING[::2]))
    _capture(folder, rig, [], _wood(MAP))  # the truth, in the front camera's mapping
    (folder / "capture.toml").write_text(rig + photos)
    assert main(["render", str(folder / "truth.mat"), "--capture", str(folder), "--out", f"{folder}/", "--renderer", "deferred",
                 "--spp", "4"]) == 0
    report = _fit(folder, tmp_path / "fit")
    seen = np.asarray(Image.open(tmp_path / "fit" / "fit_coverage.png")) == 255
    fitted = _linear(np.asarray(Image.open(tmp_path / "fit" / "fit_base_color.png"), float) / 255)
    psnr = 10 * np.log10(1.0 / np.mean((fitted - _linear(_wood(MAP)))[seen] ** 2))
    assert psnr > 45.0, psnr  # measured 55.0 dB
    assert main(["render", str(tmp_path / "fit" / "fit.mat"), "--capture", str(folder), "--out", f"{tmp_path}/", "--renderer",
                 "deferred", "--spp", "4"]) == 0
    capture = load_capture(folder)
    mapping = sample_mapping(capture)
    errors = {}
    for shot, target in zip(capture.photos, photo_targets(capture, resolution=4096)):
        x, y, w, h = target.view.crop
        mask = target.weight > 0
        render = read_photo(tmp_path / shot.file.name).rgb[y : y + h, x : x + w][mask]
        photo = target.image[mask]
        facing = ~footprints(capture.sample, target.view, mask, mapping, MAP)[2]
        for part, keep in (("facing", facing), ("away", ~facing)):
            if np.any(photo[keep] > 0):
                relative = np.sqrt(np.mean((render - photo)[keep] ** 2) / np.mean(photo[keep] ** 2))
                key = shot.file.name.split("_")[0], part
                errors[key] = max(errors.get(key, 0.0), relative)  # the worst photo of each camera
    print(psnr, errors, report["verdict"]["relative_rms"])
    # Measured: front 0.0022, side where it faces the front 0.0029, elsewhere 0.10 (the fit's own: 0.0167 overall).
    assert errors["front", "facing"] < 0.005 and errors["side", "facing"] < 0.006, errors
    assert errors["side", "away"] > 10 * errors["side", "facing"], errors
