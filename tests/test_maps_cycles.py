"""benchmarks/maps_cycles.py's scene description for Cycles (no Blender needed):
the swatch's corners and texture coordinates, the material's inputs and
textures, one job per photo, and the results file's sections."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import maps  # noqa: E402
from benchmarks import maps_cycles as mc  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def _variant():
    from omats_fit import forward

    forward.use_variant()


def _case(tmp_path: Path, index: int) -> Path:
    folder = tmp_path / "case"
    maps.write_case(maps.CASES[index], folder)
    return folder


def _sample(folder: Path):
    from omats_fit.capture.capture_file import load_capture

    return load_capture(folder, photos_must_exist=False).sample


@pytest.mark.parametrize("normal", [(0.0, 0.0, 1.0), (0.0, -1.0, 0.0), (0.6, 0.0, 0.8)])
def test_the_plane_s_corners_wind_about_its_normal_and_carry_one_repeat_of_the_map(tmp_path, normal):
    from omats_fit.maps.mapping import plane_mapping

    sample = dataclasses.replace(_sample(_case(tmp_path, 0)), normal=normal)
    corners, uv = (np.asarray(a) for a in mc.plane_geometry(sample))
    face_normal = np.cross(corners[1] - corners[0], corners[3] - corners[0])
    np.testing.assert_allclose(face_normal / np.linalg.norm(face_normal), normal, atol=1e-6)  # faces the camera side
    np.testing.assert_allclose(np.linalg.norm(corners - sample.center, axis=1), sample.size / np.sqrt(2), rtol=1e-6)
    assert sorted(map(tuple, np.round(uv, 6) + 0.0)) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    # Cycles interpolates the corners' coordinates linearly: right, since the mapping is affine in position.
    middle = (corners[0] + corners[1] + 2 * corners[2]) / 4
    np.testing.assert_allclose((uv[0] + uv[1] + 2 * uv[2]) / 4, plane_mapping(sample).uv(middle[None])[0], atol=1e-6)


def test_the_material_hands_cycles_linear_texels_and_the_roughness_map_as_data(tmp_path):
    from benchmarks.independent.render import read_exr
    from omats_fit.common.color import srgb_to_linear

    folder = _case(tmp_path, 3)  # the laminate: a base colour and a roughness map
    p = mc.principled_inputs(folder / "truth.mat", tmp_path)
    np.testing.assert_allclose(p["base_color"], srgb_to_linear(np.array([0.6, 0.45, 0.3])), rtol=1e-9)  # the .mat's dif
    assert (p["roughness"], p["metallic"], p["sheen"]) == (0.3, 0.0, 0.0)
    png = np.asarray(Image.open(folder / "truth_color.png"), float) / 255
    np.testing.assert_allclose(read_exr(Path(p["base_color_image"])), srgb_to_linear(png), atol=1e-6)
    assert Path(p["roughness_image"]) == folder / "truth_rough.png"

    fabric = mc.principled_inputs(_case(tmp_path / "f", 2) / "truth.mat", tmp_path / "f")
    assert (fabric["sheen"], fabric["sheen_roughness"], fabric["sheen_color"]) == (0.6, 0.5, [1.0, 1.0, 1.0])
    assert "roughness_image" not in fabric


def test_one_job_per_photo_with_its_own_light_and_seed(tmp_path):
    folder = _case(tmp_path, 6)  # nine point lights
    jobs = mc.cycles_jobs(folder, tmp_path, 512)
    assert [j["out"] for j in jobs] == [str(tmp_path / f"light_{i}.exr") for i in range(9)]
    assert [j["lights"][0]["position"] for j in jobs] == [list(p) for p in maps.GRID_LIGHTS]
    assert all(j["lights"][0]["intensity"] == [0.2] * 3 and j["spp"] == 512 for j in jobs)
    assert len({j["seed"] for j in jobs}) == 9
    assert jobs[0]["camera"] == {"position": [0.0, -0.02, 0.3], "target": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0],
                                 "fov": 34.0, "fov_axis": "x", "width": 192, "height": 192}

    (studio,) = mc.cycles_jobs(_case(tmp_path / "s", 7), tmp_path / "s", 1024)
    (env,) = studio["lights"]
    assert env["type"] == "envmap" and Path(env["file"]).is_absolute() and Path(env["file"]).is_file()
    assert env["to_world"] == maps.ENV_TO_WORLD


def test_the_results_file_keeps_the_check_and_the_table_apart(tmp_path, monkeypatch):
    monkeypatch.setattr(mc, "RESULTS", tmp_path / "results.md")
    (tmp_path / "results.md").write_text("# Title\n\nprose\n")
    mc.write_check(["| a | b |", "|---|---|", "| 1 | 2 |"])  # a file without the section gets it at its end
    assert (tmp_path / "results.md").read_text() == f"# Title\n\nprose\n\n{mc.CHECK_SECTION}\n\n| a | b |\n|---|---|\n| 1 | 2 |\n"
    with (tmp_path / "results.md").open("a") as f:
        f.write("\n## Later\n\nkept\n")
    mc.write_check(["| a | b |", "|---|---|", "| 3 | 4 |"])  # a rerun replaces the section only
    text = (tmp_path / "results.md").read_text()
    assert text.count(mc.CHECK_SECTION) == 1 and "| 3 | 4 |" in text and "| 1 | 2 |" not in text
    assert text.startswith("# Title\n\nprose\n\n") and text.endswith("\n## Later\n\nkept\n")

    row = {"case": maps.CASES[0].name, "psnr_db": 40.0, "roughness": 0.45, "roughness_truth": 0.45, "sheen": None,
           "sigma_median": 0.004, "sigma_p95": 0.009, "seen": 0.87, "verdict": "ok", "map_verdicts": {}, "maps_s": 5.0,
           "wall_s": 20.0, "block_rms": [0.001, 0.007, 0.004, 0.001]}
    header, rule, line = mc.table([row])
    assert header.endswith("block RMS (median / max over photos) |") and rule.count("|") == header.count("|")
    assert line.endswith("| 0.25% / 0.70% |")
