"""Base colour maps of a flat swatch (omats_fit.maps): round trips
through ``omats-fit render`` and ``omats-fit --maps``."""

from __future__ import annotations

import json
from types import SimpleNamespace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from omats_fit.cli import main

MAP = 32  # texels per side, about what the 64 px photos resolve of the swatch

CAPTURE = """\
[sample]
shape = "plane"
size = 0.2
normal = [0.0, 0.0, 1.0]

[camera]
type = "perspective"
position = [0.0, -0.02, 0.32]
target = [0.0, 0.0, 0.0]
up = [0.0, 1.0, 0.0]
fov = 40.0
width = 64
height = 64
"""


def _swatch(folder: Path, texture: np.ndarray, suffix: str) -> Path:
    """A capture of four photos under one point light each, rendered from a
    material with ``texture`` (sRGB, 0-1) as its base colour map."""
    from omats_fit import forward

    forward.use_variant()
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.maps.mapping import plane_mapping

    folder.mkdir()
    photos = "".join(f'\n[[photo]]\nfile = "light_{i}.{suffix}"\n[[photo.light]]\ntype = "point"\nposition = [{x}, {y}, 0.3]\n'
                     "intensity = [0.4, 0.4, 0.4]\n" for i, (x, y) in enumerate([(0.3, 0), (0, 0.3), (-0.3, 0), (0, -0.3)]))
    (folder / "capture.toml").write_text(CAPTURE + photos)
    mapping = plane_mapping(load_capture(folder, photos_must_exist=False).sample)
    t = mapping.transform
    Image.fromarray(np.round(texture * 255).astype(np.uint8), "RGB").save(folder / "truth_color.png")
    (folder / "truth.mat").write_text(
        f"type common\ndif 0.6 0.5 0.4\nmetallic 0\nroughness 0.4\ntex image png truth_color\n{mapping.method}\n"
        f"offset {t.offset[0]} {t.offset[1]} 0\nscale {t.scale[0]} {t.scale[1]} 0\n")
    assert main(["render", str(folder / "truth.mat"), "--capture", str(folder), "--out", f"{folder}/", "--renderer", "deferred", "--spp", "4"]) == 0
    return folder


def _fit(folder: Path, out: Path) -> dict:
    out.mkdir()
    status = main([str(folder), "--out", str(out / "swatch.mat"), "--report", str(out / "swatch.json"), "--maps", "base_color",
                   "--map-size", str(MAP), "--quiet"])
    assert status == 0
    return json.loads((out / "swatch.json").read_text())


def _linear(srgb):
    from omats_fit.common.color import srgb_to_linear

    return srgb_to_linear(np.asarray(srgb, float))


@pytest.fixture(scope="module")
def textured(tmp_path_factory):
    """A wood-like texture (stripes and blobs, smooth at the map's scale)."""
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.arange(MAP) / MAP, np.arange(MAP) / MAP)
    w = 0.5 + 0.5 * np.sin(2 * np.pi * (3 * u + 0.3 * np.sin(2 * np.pi * v)))
    texture = np.clip(w[..., None] * [0.75, 0.55, 0.35] + (1 - w[..., None]) * [0.4, 0.25, 0.12]
                      + 0.02 * rng.standard_normal((MAP, MAP, 1)), 0, 1)
    base = tmp_path_factory.mktemp("textured")
    folder = _swatch(base / "photos", texture, "exr")
    return folder, base / "fit", _fit(folder, base / "fit"), texture


def test_round_trip_recovers_the_map(textured):
    folder, out, report, texture = textured
    entry = report["maps"]["base_color"]
    assert entry["written"] and entry["size"] == [MAP, MAP]
    fitted = _linear(np.asarray(Image.open(out / "swatch_base_color.png"), float) / 255)
    seen = np.asarray(Image.open(out / "swatch_coverage.png")) == 255
    assert seen.mean() > 0.9
    error = (fitted - _linear(texture))[seen]
    psnr = 10 * np.log10(1.0 / np.mean(error**2))
    assert psnr > 45.0, psnr  # measured 52.1 dB (EXR photos; the map written in 8 bits)
    assert abs(report["material"]["roughness"] - 0.4) < 0.03
    assert entry["sigma"]["median"] > 0 and entry["sigma"]["p95"] >= entry["sigma"]["median"]


def test_written_material_is_valid_and_renders_the_photos(textured, tmp_path):
    folder, out, report, _ = textured
    mat = out / "swatch.mat"
    text = mat.read_text()
    assert "tex image png swatch_base_color" in text and "prjy" in text
    assert main(["check", str(mat)]) == 0
    assert main(["render", str(mat), "--capture", str(folder), "--out", f"{tmp_path}/", "--renderer", "deferred", "--spp", "4"]) == 0
    from omats_fit.capture.photos import read_photo

    for i in range(4):
        photo = read_photo(folder / f"light_{i}.exr").rgb
        render = read_photo(tmp_path / f"light_{i}.exr").rgb
        inside = photo.sum(axis=2) > 0.02 * photo.sum(axis=2).max()
        relative = np.sqrt(np.mean((render - photo)[inside] ** 2)) / np.sqrt(np.mean(photo[inside] ** 2))
        # The fit's own render of the same photos, as the report gives it, and what the edges add.
        print("REL", relative, report["verdict"]["relative_rms"])
        assert relative < max(2.0 * report["verdict"]["relative_rms"], 0.03), (i, relative)


def test_a_noise_only_texture_is_not_written(tmp_path):
    """A uniform swatch in 8-bit photos: the map would be quantisation noise."""
    folder = _swatch(tmp_path / "photos", np.full((MAP, MAP, 3), [0.6, 0.45, 0.3]), "png")
    report = _fit(folder, tmp_path / "fit")
    entry = report["maps"]["base_color"]
    assert not entry["written"] and entry["variation_sigmas"] < 2.0  # measured 1.62 (1.94 with the noise's sigma alone)
    assert not (tmp_path / "fit" / "swatch_base_color.png").exists()
    assert "tex " not in (tmp_path / "fit" / "swatch.mat").read_text()
    assert any("not written" in note for note in report["maps"]["notes"])


def test_tileable_map_has_no_seam():
    """A ramp jumps from 1 to 0 across the wrap; made tileable, it steps
    across the wrap no more than between neighbours inside."""
    from omats_fit.maps.fill import make_tileable

    n = 32
    ramp = np.add.outer(np.arange(n), np.arange(n)) / (2.0 * n)
    image = np.repeat(ramp[..., None], 3, axis=2)
    tiled = make_tileable(image)
    seam = max(np.abs(tiled[:, 0] - tiled[:, -1]).max(), np.abs(tiled[0] - tiled[-1]).max())
    inside = max(np.abs(np.diff(tiled, axis=1)).max(), np.abs(np.diff(tiled, axis=0)).max())
    assert np.abs(image[:, 0] - image[:, -1]).max() > 0.45  # the ramp's own seam
    assert seam <= 1.01 * inside, (seam, inside)
    assert np.allclose(tiled[n // 2, n // 2], image[n // 2, n // 2], atol=0.02)  # the centre is the map's own


def _box_problem(n: int, noise: float, share: float, spread: float, seed: int = 0):
    """Photos of an n x n map, one pixel per texel, each pixel's footprint
    ``share +- spread`` of a texel and the rest of its neighbour along u (near
    0.5 the texel-scale alternation is all but unseen); two photos from one
    view, under lights of other strength: ``(photos, truth)``."""
    import scipy.sparse as sparse

    from omats_fit.maps.texels import PhotoRows

    rng = np.random.default_rng(seed)
    truth = 0.3 + 0.2 * rng.random((n * n, 3))
    rows, cols, vals = [], [], []
    for t in range(n * n):
        r, c = divmod(t, n)
        own = share + spread * (2 * rng.random() - 1)
        rows += [t, t]
        cols += [t, r * n + (c + 1) % n]
        vals += [own, 1.0 - own]
    W = sparse.csr_matrix((vals, (rows, cols)), shape=(n * n, n * n))
    photos = []
    for gain in (1.0, 0.7):
        A = np.full((n * n, 3), gain)
        B = np.full((n * n, 3), 0.01)
        I = B + A * (W @ truth) + noise * rng.standard_normal((n * n, 3))
        photos.append(PhotoRows(W, A, B, I, np.ones((n * n, 3), bool), 1.0 / noise**2))
    return photos, truth


def test_texel_solve_is_the_least_squares_map():
    """Photos that share a view are summed before the normal equations:
    the map is still the weighted least squares of all their pixels."""
    from omats_fit.maps.texels import solve_texels

    photos, truth = _box_problem(6, 1e-3, 0.85, 0.1)
    solution = solve_texels(photos, 6, np.array([0.4, 0.4, 0.4]))
    W = photos[0].W.toarray()
    for c in range(3):
        design = np.vstack([p.A[:, c, None] * W for p in photos])
        y = np.concatenate([p.I[:, c] - p.B[:, c] for p in photos])
        exact = np.linalg.lstsq(design, y, rcond=None)[0]
        assert np.abs(solution.colour[:, c] - exact).max() < 1e-3, np.abs(solution.colour[:, c] - exact).max()


def test_texel_solve_damps_what_footprints_barely_see():
    """Footprints straddling two texels nearly equally leave the texel-scale
    alternation nearly unseen: the ridge (1e-3) damps the noise it would
    amplify (the map's error 4.8 times the pixels' noise; 19 with a ridge of 1e-6)."""
    from omats_fit.maps import texels as _texels

    noise = 0.01
    photos, truth = _box_problem(16, noise, 0.5, 0.05)
    error = _texels.solve_texels(photos, 16, np.full(3, 0.4)).colour - truth
    rms = float(np.sqrt(np.mean(error**2)))
    assert rms < 8.0 * noise, rms / noise


def test_fill_continues_a_smooth_map_across_its_wrap(monkeypatch):
    """The unseen texels, a disc and a band across the map's edge (it
    repeats), are filled from the seen ones, directly and at half resolution."""
    from omats_fit.maps import fill as _fill

    n = 64
    u, v = np.meshgrid(np.arange(n) / n, np.arange(n) / n)
    image = 0.5 + 0.4 * np.stack([np.sin(2 * np.pi * u), np.cos(2 * np.pi * v), np.sin(2 * np.pi * (u + v))], axis=-1)
    holes = ((u - 0.5) ** 2 + (v - 0.5) ** 2 < 0.04) | (u > 0.93) | (u < 0.03)
    direct = _fill.fill_unseen(image, holes)
    assert np.array_equal(direct[~holes], image[~holes])
    assert np.abs(direct - image)[holes].max() < 0.03  # measured 0.017
    monkeypatch.setattr(_fill, "MAX_FILLED_DIRECTLY", 100)
    coarse = _fill.fill_unseen(image, holes)
    assert np.array_equal(coarse[~holes], image[~holes])
    assert np.abs(coarse - image)[holes].max() < 0.12  # measured 0.089


def test_alternations_stop_when_the_refit_moves_nothing():
    from types import SimpleNamespace

    from omats_fit.maps.fit_maps import moved

    before = SimpleNamespace(values={"base_color": [0.6, 0.5, 0.4], "roughness": 0.45}, uncertainty={})
    after = lambda values, sigma: SimpleNamespace(values=values, uncertainty=sigma)  # noqa: E731
    assert not moved(before, after({"base_color": [0.6, 0.5, 0.4], "roughness": 0.4504}, {"roughness": 1e-4}))  # < 0.1 x 0.03
    assert moved(before, after({"base_color": [0.6, 0.5, 0.4], "roughness": 0.46}, {"roughness": 1e-3}))
    assert not moved(before, after({"base_color": [0.6, 0.5, 0.4], "roughness": 0.46}, {"roughness": 0.02}))
    assert moved(before, after({"base_color": [0.6, 0.5, 0.43], "roughness": 0.45}, {"base_color": [0.001] * 3}))
    assert moved(before, after({"base_color": [0.6, 0.5, 0.4], "roughness": 0.45, "clearcoat": 0.1}, {}))


def test_an_open_map_makes_the_verdict_underdetermined():
    from omats_fit.maps.verdict import with_map_verdicts

    def entry(sigma, filled=0.0):
        return {"written": True, "sigma": {"median": sigma}, "coverage": {"filled": filled}}

    ok = {"status": "ok", "undetermined": {}, "notes": []}
    verdict = with_map_verdicts(ok, {"base_color": entry(0.004, 0.15), "roughness": entry(0.05)})
    assert verdict["status"] == "underdetermined" and ok["status"] == "ok"
    assert verdict["maps"]["base_color"]["status"] == "constrained" and verdict["maps"]["base_color"]["filled"] == 0.15
    assert verdict["maps"]["roughness"]["status"] == "underdetermined"
    assert "mirror reflections" in verdict["undetermined"]["roughness_map"]
    assert any("15.0% of the base_color map" in note for note in verdict["notes"])
    assert with_map_verdicts(ok, {"base_color": entry(0.004)})["status"] == "ok"
    assert with_map_verdicts({**ok, "status": "poor_fit"}, {"roughness": entry(0.05)})["status"] == "poor_fit"


def test_a_roughness_map_from_one_light_is_underdetermined(tmp_path):
    """One photo under one light: its highlight covers a few texels, so the
    roughness map is written but the verdict says the photos leave it open."""
    texture = np.full((MAP, MAP, 3), [0.6, 0.45, 0.3])
    texture[:, : MAP // 2] *= 0.6
    folder = _swatch(tmp_path / "photos", texture, "exr")
    toml = (folder / "capture.toml").read_text()
    (folder / "capture.toml").write_text(toml[: toml.index("[[photo]]", toml.index("[[photo]]") + 1)])  # the first photo only
    out = tmp_path / "fit"
    out.mkdir()
    assert main([str(folder), "--out", str(out / "s.mat"), "--report", str(out / "s.json"), "--maps", "base_color,roughness",
                 "--map-size", str(MAP), "--quiet"]) == 0
    report = json.loads((out / "s.json").read_text())
    verdict = report["verdict"]
    assert verdict["status"] == "underdetermined"
    assert verdict["maps"]["roughness"]["status"] == "underdetermined" and "roughness_map" in verdict["undetermined"]
    # (report["maps"]["roughness"]["fixed"], the per-texel information, is high in these noise-free deferred
    # renders: the colour channels' split tells a texel's diffuse from its highlight's tail; the map's verdict
    # does not count on it, MIN_ROUGHNESS_PHOTOS.)
    assert report["maps"]["roughness"]["photos"] == 1
    assert (out / "s_roughness_sigma.png").exists()


def test_a_roughness_map_needs_the_base_colour_map(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["photos", "--out", "x.mat", "--maps", "roughness"])
    assert exit_.value.code == 2 and "--maps base_color,roughness" in capsys.readouterr().err


def _laminate_swatch(folder: Path) -> Path:
    """A laminate whose roughness alternates in stripes (0.25 / 0.55, 8 texels
    wide) under nine point lights whose mirror points fall on the swatch."""
    from omats_fit import forward

    forward.use_variant()
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.maps.mapping import plane_mapping

    folder.mkdir()
    lights = [(x, y) for x in (-0.14, 0.0, 0.14) for y in (-0.14, 0.0, 0.14)]
    photos = "".join(f'\n[[photo]]\nfile = "light_{i}.exr"\n[[photo.light]]\ntype = "point"\nposition = [{x}, {y}, 0.3]\n'
                     "intensity = [0.2, 0.2, 0.2]\n" for i, (x, y) in enumerate(lights))
    (folder / "capture.toml").write_text(CAPTURE + photos)
    t = plane_mapping(load_capture(folder, photos_must_exist=False).sample)
    u = np.arange(MAP) / MAP
    stripes = np.tile(0.25 + 0.3 * (np.sin(2 * np.pi * 2 * u + 0.1) > 0), (MAP, 1))
    Image.fromarray(np.round(255 * stripes).astype(np.uint8), "L").save(folder / "truth_rough.png")
    colour = np.tile((0.5 + 0.1 * np.sin(2 * np.pi * 3 * u))[None, :, None] * [1.0, 0.9, 0.8], (MAP, 1, 1))
    Image.fromarray(np.round(colour * 255).astype(np.uint8), "RGB").save(folder / "truth_color.png")
    (folder / "truth.mat").write_text(
        f"type common\ndif 0.6 0.5 0.4\nmetallic 0\nroughness 0.4\ntex image png truth_color\nroughness image png truth_rough\n"
        f"{t.method}\noffset {t.transform.offset[0]} {t.transform.offset[1]} 0\nscale {t.transform.scale[0]} {t.transform.scale[1]} 0\n")
    assert main(["render", str(folder / "truth.mat"), "--capture", str(folder), "--out", f"{folder}/", "--renderer", "deferred", "--spp", "4"]) == 0
    return folder


@pytest.mark.slow
def test_a_roughness_map_that_explains_the_highlights_is_not_a_poor_fit(tmp_path, monkeypatch):
    """The verdict is of the material with every map: a laminate's stripes of
    roughness, fitted with a roughness map under lights that cover it, are
    explained; judged with the uniform roughness (the verdict of the fit the
    maps were taken out of) the same fit is poor."""
    from omats_fit.maps import rows as map_rows

    folder = _laminate_swatch(tmp_path / "photos")
    reports = {}
    for label in ("maps", "uniform"):
        if label == "uniform":  # the verdict of the uniform render, as before the fix
            monkeypatch.setattr(map_rows, "verdict_with_maps", lambda result, targets, renders: result.verdict)
        out = tmp_path / label
        out.mkdir()
        status = main([str(folder), "--out", str(out / "s.mat"), "--report", str(out / "s.json"), "--maps",
                       "base_color,roughness", "--map-size", str(MAP), "--quiet"])
        reports[label] = (status, json.loads((out / "s.json").read_text()))
    status, report = reports["maps"]
    print({k: (s, r["verdict"]["status"], r["verdict"]["relative_rms"], r["verdict"]["worst"]) for k, (s, r) in reports.items()})
    assert status == 0 and report["verdict"]["status"] != "poor_fit", report["verdict"]
    assert report["verdict"]["maps"]["roughness"]["status"] == "constrained"
    fitted = np.asarray(Image.open(tmp_path / "maps" / "s_roughness.png"), float) / 255
    truth = np.asarray(Image.open(folder / "truth_rough.png"), float) / 255
    seen = np.asarray(Image.open(tmp_path / "maps" / "s_coverage.png")) == 255
    assert np.median(np.abs(fitted - truth)[seen]) < 0.03
    assert reports["uniform"][0] == 3 and reports["uniform"][1]["verdict"]["status"] == "poor_fit"


def _quadrature_noise(folder: Path, light_samples: int, monkeypatch) -> float:
    """The pixel-to-pixel noise of the map stage's slope ``A`` (its RMS less
    a 3 x 3 box mean's, relative to its mean): on a uniform plane under a
    distant environment ``A`` is smooth, so what varies from one pixel to the
    next is the quadrature's error, which goes straight into the map."""
    from scipy.ndimage import uniform_filter

    from omats_fit import load_capture
    from omats_fit.capture.targets import photo_targets
    from omats_fit.mat.matfile import parse_material
    from omats_fit.maps import rows as map_rows
    from omats_fit.maps.mapping import plane_mapping

    monkeypatch.setattr(map_rows, "MAP_LIGHT_SAMPLES", light_samples)
    capture = load_capture(folder)
    targets = photo_targets(capture, resolution=4096)
    rows = map_rows.Rows(capture.sample, targets, plane_mapping(capture.sample), MAP)
    result = SimpleNamespace(material=parse_material((folder / "truth.mat").read_text()).material, gain=None)
    (A,), _ = rows.affine(result)
    mask = targets[0].weight > 0
    image = np.zeros(mask.shape)
    image[mask] = A[:, 1]
    inner = uniform_filter(mask.astype(float), 5) > 0.999  # pixels whose 3 x 3 neighbours are all on the swatch
    detail = image - uniform_filter(image, 3)
    return float(np.sqrt(np.mean(detail[inner] ** 2)) / np.mean(image[inner]))


def test_the_map_stage_averages_an_environment_s_quadrature_noise(tmp_path, monkeypatch):
    """Under an environment the map stage shades each pixel with
    MAP_LIGHT_SAMPLES directions, not the uniform fit's 256: a texel sees a
    few pixels, so their quadrature noise is the map's (wood under the studio
    map: 35.9 dB with 256, 40.4 dB with 1024)."""
    from omats_fit.maps.rows import MAP_LIGHT_SAMPLES

    folder = tmp_path / "photos"
    folder.mkdir()
    studio = Path(__file__).resolve().parents[1] / "configs" / "rigs" / "studio.exr"
    (folder / "studio.exr").write_bytes(studio.read_bytes())
    (folder / "capture.toml").write_text(
        CAPTURE + '\n[[photo]]\nfile = "light_0.exr"\n[[photo.light]]\ntype = "envmap"\nfile = "studio.exr"\n'
        "to_world = [[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]\n")
    (folder / "truth.mat").write_text("type common\ndif 0.6 0.5 0.4\nmetallic 0\nroughness 0.45\n")
    assert main(["render", str(folder / "truth.mat"), "--capture", str(folder), "--out", f"{folder}/", "--renderer", "deferred",
                 "--spp", "4"]) == 0
    fine, coarse = (_quadrature_noise(folder, n, monkeypatch) for n in (MAP_LIGHT_SAMPLES, 256))
    print("quadrature noise", fine, coarse)
    assert fine < 0.6 * coarse, (fine, coarse)  # the noise falls as one over the square root of the directions


def test_a_pixel_across_a_roughness_edge_sees_the_mean_of_both_highlights():
    """A pixel whose subpixels fall on a smooth and on a rough texel shows the
    mean of a sharp and a broad highlight, not the highlight of the mean
    roughness (which the footprint's mean alone would give)."""
    import scipy.sparse as sparse

    from omats_fit.maps.roughness import ROUGHNESS_GRID, RoughnessRows

    grid = np.asarray(ROUGHNESS_GRID)
    highlight = np.exp(-((grid / 0.1) ** 2))  # a pixel's highlight at each grid roughness: bright only when smooth
    B = np.repeat(highlight[:, None, None], 3, axis=2) * np.ones((1, 1, 3))
    A = np.full_like(B, 0.5)
    texels = np.array([grid[1], grid[-1]])  # one smooth texel, one rough
    halves = [sparse.csr_matrix(np.array([[1.0, 0.0]])), sparse.csr_matrix(np.array([[1.0, 0.0]])),
              sparse.csr_matrix(np.array([[0.0, 1.0]])), sparse.csr_matrix(np.array([[0.0, 1.0]]))]
    W = (sum(halves) / 4).tocsr()
    rows = RoughnessRows(W, A, B, np.zeros((1, 3)), np.ones((1, 3), bool), 1.0, subpixels=tuple(halves))
    _, mixed, _, _ = rows.effective(texels)
    _, mean_roughness, _, _ = rows.at(W @ texels)
    expected = 0.5 * (highlight[1] + highlight[-1])
    assert np.allclose(mixed, expected), (mixed, expected)
    assert not np.allclose(mean_roughness, expected, rtol=0.2)  # the footprint's mean roughness: a dimmer highlight
    assert np.array_equal(RoughnessRows(W, A, B, None, None, 1.0).effective(texels)[1], mean_roughness)


def test_the_summary_names_the_report_not_a_map(textured, tmp_path, capsys):
    folder = textured[0]
    assert main([str(folder), "--out", str(tmp_path / "s.mat"), "--report", str(tmp_path / "r.json"), "--maps", "base_color",
                 "--map-size", str(MAP)]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert f"report {tmp_path / 'r.json'} (+ " in last, last  # the map's PNG came second, and was named as the report


def test_a_texel_in_the_wrong_basin_jumps_to_the_value_its_neighbours_leave():
    """A texel that Gauss-Newton left at 0.25 in a stripe of 0.55 (its start
    from a search that took its pixels to see it alone) jumps to the grid
    value nearest the truth, its neighbours held; the others stay."""
    import scipy.sparse as sparse

    from omats_fit.maps.roughness import ROUGHNESS_GRID, RoughnessRows, jump_roughness

    grid = np.asarray(ROUGHNESS_GRID)
    n = 4
    W = sparse.identity(n * n, format="csr")
    shading = np.exp(-((np.log(grid) - np.log(0.55)) ** 2))  # each pixel's highlight against its roughness
    B = np.repeat(shading[:, None, None], n * n, axis=1) * np.ones((1, 1, 3))
    A = np.zeros_like(B)
    truth = np.full(n * n, grid[np.argmin(np.abs(grid - 0.55))])
    observed = np.repeat(np.interp(np.log(truth), np.log(grid), shading)[:, None], 3, axis=1)
    rows = RoughnessRows(W, A, B, observed, np.ones((n * n, 3), bool), 1e6, subpixels=(W, W, W, W))
    start = truth.copy()
    start[5] = 0.25
    jumped = jump_roughness([rows], np.zeros((n * n, 3)), start, uniform=0.4)
    assert jumped[5] == truth[5], jumped[5]
    assert np.array_equal(np.delete(jumped, 5), np.delete(truth, 5))
