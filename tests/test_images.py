"""Images by OFML name (issue 21 part 2): qualified names through --library
roots, missing images as warnings, confined names, in check, render and convert."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from omats_fit._images import find_image, image_problem, unsafe_name_problem
from omats_fit.cli import main

OAK = "dif 0.6 0.45 0.3\nspe 0.3 0.3 0.3\nshi 32\ntex image jpg ::ofml::demo::oak\nauto xyz\nscale 2 2 0\n"
CHROME_M = "dif 0.1 0.1 0.1\nspe 0.9 0.9 0.9\nshi 128\nmetallic image jpg chrome_m\nprjz\n"


def _write(directory: Path, name: str, text: str) -> Path:
    path = directory / name
    path.write_text(text)
    return path


def _image(path: Path, rgb=(200, 120, 60), size: int = 8) -> Path:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((size, size, 3), rgb, np.uint8)).save(path)
    return path


@pytest.mark.parametrize("name", ["../oak", "/etc/passwd", "\\\\server\\oak", "C:oak", "a/../../oak", "::ofml::..::oak", "::ofml::a/b::oak", "::ofml::demo::../../oak", "::::oak"])
def test_names_that_leave_the_folder_or_root_are_refused(name):
    assert unsafe_name_problem(name) is not None
    assert find_image(name, ("jpg",), Path("/")) is None


@pytest.mark.parametrize("name", ["oak", "Oak", "woods/oak", "woods/../oak", "::ofml::demo::oak", "::ofml::demo::woods/oak"])
def test_names_that_stay_inside_are_allowed(name):
    assert unsafe_name_problem(name) is None


def test_qualified_names_resolve_to_the_series_data_directory(tmp_path):
    lib1, lib2, here = tmp_path / "lib1", tmp_path / "lib2", tmp_path / "series"
    here.mkdir()
    oak = _image(lib2 / "ofml" / "demo" / "oak.jpg")
    # ROOT/manufacturer/series/NAME.TYPE, roots in order; as written or lower case.
    assert find_image("::ofml::demo::oak", ("jpg",), here, [lib1, lib2]) == oak
    assert find_image("::ofml::demo::Oak", ("png", "jpg"), here, [lib1, lib2]) == oak
    assert find_image("::ofml::demo::oak", ("jpg",), here, [lib1]) is None
    assert find_image("::ofml::other::oak", ("jpg",), here, [lib2]) is None
    # An unqualified name is beside the material only, never under a root.
    assert find_image("oak", ("jpg",), here, [lib2 / "ofml" / "demo"]) is None
    beside = _image(here / "oak.jpg")
    assert find_image("oak", ("jpg",), here, [lib2]) == beside
    # A qualified name may name the material's own series: beside it, after the roots.
    assert find_image("::ofml::demo::oak", ("jpg",), here, [lib2]) == oak
    assert find_image("::ofml::mine::oak", ("jpg",), here, [lib2]) == beside
    assert image_problem("::ofml::x::gone", ("jpg",), here, [lib1]) == (
        "warning", f"texture image ::ofml::x::gone (gone.jpg) not found in ofml/x/ under the library roots ({lib1}) or beside the material")


def test_check_warns_about_images_not_found_and_fails_only_with_strict(tmp_path, capsys):
    oak, chrome = _write(tmp_path, "oak.mat", OAK), _write(tmp_path, "chrome.mat", CHROME_M)
    assert main(["check", str(oak), str(chrome)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [
        f"{oak}:4:1: warning: texture image ::ofml::demo::oak (oak.jpg) not found in ofml/demo/ under a library root "
        "(none given: --library DIR) or beside the material",
        f"{chrome}:4:1: warning: texture image chrome_m.jpg not found beside the material",
    ]
    assert main(["check", "--strict", str(oak), str(chrome)]) == 1
    assert [line.split(": ")[1] for line in capsys.readouterr().out.splitlines()] == ["error", "error"]
    # With the library root that holds the series, the qualified image is found.
    _image(tmp_path / "lib" / "ofml" / "demo" / "oak.jpg")
    assert main(["check", "--strict", "--library", str(tmp_path / "lib"), str(oak)]) == 0
    assert capsys.readouterr().out == ""


def test_check_refuses_a_name_that_leaves_the_folder(tmp_path, capsys):
    _image(tmp_path / "secret.jpg")
    (tmp_path / "sub").mkdir()
    bad = _write(tmp_path / "sub", "bad.mat", "dif 1 1 1\ntex image jpg ../secret\n")
    assert main(["check", str(bad)]) == 1
    assert capsys.readouterr().out == f"{bad}:2:1: error: image name '../secret' leaves the material's folder ('..'); images must lie inside it\n"


def test_render_resolver_finds_qualified_images_and_names_missing_ones(tmp_path):
    from omats_fit._diagnostics import InputError
    from omats_fit._scene_material import image_resolver

    mat = _write(tmp_path, "oak.mat", OAK)
    oak = _image(tmp_path / "lib" / "ofml" / "demo" / "oak.jpg")
    assert image_resolver(mat, [tmp_path / "lib"])("::ofml::demo::oak", ("jpg",)) == oak
    with pytest.raises(InputError) as exc:
        image_resolver(mat)("::ofml::demo::oak", ("jpg",))
    assert str(exc.value).startswith(f"{mat}:4:1: error: texture image ::ofml::demo::oak (oak.jpg) not found")


def test_convert_renders_with_the_base_colour_image_where_found(tmp_path, variant):
    from omats_fit import parse_material
    from omats_fit._refit import _base_color_image
    from omats_fit._scene_material import image_resolver

    mat = _write(tmp_path, "oak.mat", OAK)
    m = parse_material(OAK).material
    found, notes = _base_color_image(m, image_resolver(mat))
    assert found == m and "not found: converted from the uniform keys (dif 0.6, 0.45, 0.3)" in notes[0]
    _image(tmp_path / "lib" / "ofml" / "demo" / "oak.jpg", rgb=(200, 120, 60))
    found, notes = _base_color_image(m, image_resolver(mat, [tmp_path / "lib"]))
    np.testing.assert_allclose(found.base_color, np.array([200, 120, 60]) / 255, atol=0.01)  # the image's mean, sRGB
    assert found.base_color_map == m.base_color_map and "oak.jpg: its mean colour" in notes[0]


def _image_lines(text: str) -> list[str]:
    keys = ("tex ", "metallic image", "prjz", "auto ", "scale ")
    return [line for line in text.splitlines() if line.startswith(keys)]


@pytest.mark.slow
def test_convert_carries_missing_and_qualified_images_through(tmp_path, capsys):
    src = tmp_path / "old"
    src.mkdir()
    oak, chrome = _write(src, "oak.mat", OAK), _write(src, "chrome.mat", CHROME_M)
    args = ["convert", str(oak), str(chrome), "--out-dir", str(tmp_path / "new"), "--workers", "1", "--quiet", "--time-limit", "0"]
    assert main([*args, "--report", str(tmp_path / "r.json")]) == 0
    for old in (oak, chrome):
        new = (tmp_path / "new" / old.name).read_text()
        assert _image_lines(new) == _image_lines(old.read_text())  # byte for byte
        assert main(["check", str(tmp_path / "new" / old.name)]) == 0
    import json

    entries = {Path(e["file"]).name: e for e in json.loads((tmp_path / "r.json").read_text())["materials"]}
    assert any("not found: converted from the uniform keys" in n for n in entries["oak.mat"]["notes"])
