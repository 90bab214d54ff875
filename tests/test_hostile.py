"""Hostile input, round two (issue 24): device files, oversized files and
values, standard input, and the smaller sharp edges. Each test fails without
its fix; none touches a real device node (FIFOs are made in tmp_path)."""

from __future__ import annotations

import io
import os
import sys
from pathlib import Path

import pytest

from omats_fit import load_material, parse_material
from omats_fit.common.diagnostics import clip
from omats_fit.mat.matfile import MAX_MAT_BYTES
from omats_fit.cli import main


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


# -- reading .mat files -------------------------------------------------------


def test_a_fifo_is_not_a_regular_file_and_is_not_waited_on(tmp_path):
    result = load_material(_fifo(tmp_path / "pipe.mat"))  # would block for ever if opened for reading
    assert not result.ok
    assert "not a regular file" in result.errors[0].message and "FIFO" in result.errors[0].message


def test_a_link_to_a_fifo_is_refused_like_the_fifo(tmp_path):
    link = tmp_path / "link.mat"
    link.symlink_to(_fifo(tmp_path / "pipe"))
    assert "not a regular file" in load_material(link).errors[0].message


def test_a_mat_file_over_the_size_cap_is_not_read(tmp_path):
    big = tmp_path / "big.mat"
    with open(big, "wb") as f:
        f.truncate(MAX_MAT_BYTES + 1)  # sparse: no 16 MB written
    result = load_material(big)
    assert not result.ok and "16 MB" in result.errors[0].message


def test_check_dash_reads_standard_input(monkeypatch, capsys):
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(b"roughness 2\n")))
    assert main(["check", "-"]) == 1
    assert capsys.readouterr().out.startswith("<stdin>:1:11: error: 'roughness'")


def test_check_of_a_fifo_says_not_a_regular_file(tmp_path, capsys):
    assert main(["check", str(_fifo(tmp_path / "p.mat"))]) == 1
    assert "not a regular file" in capsys.readouterr().out


# -- what messages quote ------------------------------------------------------


def test_a_huge_value_is_quoted_in_part():
    result = parse_material("roughness " + "9" * 1_000_000 + "x\n" + "k" * 1_000_000 + " 1\n")
    assert len(result.diagnostics) == 2
    assert all(len(d.message) < 200 for d in result.diagnostics), [len(d.message) for d in result.diagnostics]
    assert "(1000001 characters)" in result.diagnostics[0].message


def test_an_integer_of_thousands_of_digits_is_an_error_not_a_crash():
    # int() refuses strings of more than 4300 digits with a ValueError.
    result = parse_material("sndabsorb " + "1" * 5000 + " 100 0.5\n")
    assert not result.ok and "positive integer" in result.errors[0].message


def test_clip_keeps_short_text_and_cuts_long_text():
    assert clip("abc") == "abc"
    assert clip("x" * 81).startswith("x" * 77 + "...") and "81 characters" in clip("x" * 81)


# -- outputs that are not regular files ---------------------------------------

import socket  # noqa: E402
import stat  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402

from omats_fit.common.io import atomic_write_text  # noqa: E402
from omats_fit.common.outputs import OutputError, OutputPlan, Staging, UsageError  # noqa: E402


def _read_fifo_in_background(fifo: Path) -> dict:
    """Read what is written into ``fifo`` (as ``cat fifo`` would), in a thread."""
    got: dict = {}

    def read():
        with open(fifo, "rb") as f:
            got["data"] = f.read()

    got["thread"] = threading.Thread(target=read, daemon=True)
    got["thread"].start()
    return got


def test_an_output_fifo_is_written_into_and_stays_a_fifo(tmp_path):
    fifo = _fifo(tmp_path / "out.mat")
    path = OutputPlan().file(str(fifo), "--out")
    reader = _read_fifo_in_background(fifo)
    with Staging() as staging:
        staging.write(path, lambda p: p.write_text("roughness 0.5\n"))
        staging.commit()
    reader["thread"].join(10)
    assert reader["data"] == b"roughness 0.5\n"
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)  # not replaced by a regular file
    assert [p.name for p in tmp_path.iterdir()] == ["out.mat"]  # no staging folder left beside it


def test_a_character_device_output_is_written_into_not_replaced(tmp_path, monkeypatch):
    """As for /dev/null, without touching it: a FIFO stands in, and the check
    is told it is a character device."""
    import omats_fit.common.io as io_module

    fifo = _fifo(tmp_path / "null.mat")
    monkeypatch.setattr(io_module, "_special_kind", lambda mode: "a character device" if stat.S_ISFIFO(mode) else None)
    reader = _read_fifo_in_background(fifo)
    atomic_write_text(fifo, "x\n")
    reader["thread"].join(10)
    assert reader["data"] == b"x\n" and stat.S_ISFIFO(os.stat(fifo).st_mode)


def test_a_socket_output_is_refused_naming_the_path():
    folder = tempfile.mkdtemp(prefix="h")  # short: a socket's path is at most 107 bytes
    path = Path(folder) / "s.mat"
    with socket.socket(socket.AF_UNIX) as s:
        s.bind(str(path))
        with pytest.raises(UsageError, match="is a socket, not a regular file"):
            OutputPlan().file(str(path), "--out")
        with pytest.raises(OSError, match="not a regular file"):
            atomic_write_text(path, "x")
        assert stat.S_ISSOCK(os.stat(path).st_mode)
    path.unlink()
    os.rmdir(folder)


def test_a_read_only_report_is_refused_not_replaced(tmp_path):
    report = tmp_path / "rep.json"
    report.write_text("{}")
    report.chmod(0o444)
    with pytest.raises(OutputError, match="read-only"):
        OutputPlan().file(str(report), "--report")
    assert stat.S_IMODE(report.stat().st_mode) == 0o444 and report.read_text() == "{}"


# -- the command line's arguments ---------------------------------------------

from omats_fit.cli import parser as cli  # noqa: E402


@pytest.mark.parametrize("text", ["1e10", "1e308", "inf", "Infinity"])
def test_a_huge_time_limit_means_no_limit(text):
    assert cli._seconds(text) is None  # 1e10 ended in OverflowError: timestamp out of range


def test_a_usage_error_is_one_line_with_a_hint(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["fit", "photos", "--out", "o.mat", "--time-limit", "nan"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.splitlines() == [
        "omats-fit fit: error: argument --time-limit: expected a number of seconds >= 0 (or inf for no limit), "
        "got 'nan' (see 'omats-fit fit --help')"
    ]


@pytest.mark.parametrize("value", ["1", "7"])
def test_a_resolution_the_fit_cannot_use_is_refused_by_the_parser(value, capsys, monkeypatch):
    monkeypatch.setattr(cli, "_cmd_fit", lambda args: pytest.fail("the command started"))
    with pytest.raises(SystemExit) as exc:
        main(["fit", "photos", "--out", "o.mat", "--resolution", value])
    assert exc.value.code == 2 and "from 8 to 4096" in capsys.readouterr().err


def test_the_smallest_resolution_is_what_the_fit_needs():
    from omats_fit.capture.targets import MIN_FIT_SIDE

    assert cli.MIN_RESOLUTION == MIN_FIT_SIDE


# -- photos: alpha, pixel budget, special files --------------------------------

import textwrap  # noqa: E402

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from omats_fit import InputError  # noqa: E402
from omats_fit.capture.capture_file import load_capture  # noqa: E402
from omats_fit.capture.photos import alpha_note, read_photo  # noqa: E402
from test_inputs import RIG  # noqa: E402

SPHERE_RIG = RIG + '\n[[photo]]\nfile = "front.png"\n'  # test_inputs' rig, one photo


def _rgba_capture(tmp_path: Path, size: int = 32) -> Path:
    """A sphere photographed grey, with its right half transparent (and black there)."""
    rgba = np.zeros((size, size, 4), np.uint8)
    rgba[..., :3], rgba[..., 3] = 128, 255
    rgba[:, size // 2 :] = 0
    Image.fromarray(rgba, "RGBA").save(tmp_path / "front.png")
    (tmp_path / "capture.toml").write_text(textwrap.dedent(SPHERE_RIG))
    return tmp_path


def test_a_png_alpha_channel_is_a_mask_intersected_with_the_silhouette(tmp_path, variant):
    from omats_fit.capture.targets import photo_targets

    capture = load_capture(_rgba_capture(tmp_path))
    photo = read_photo(capture.photos[0].file)
    assert photo.alpha_masked and photo.weight[:, :16].all() and not photo.weight[:, 16:].any()
    [target] = photo_targets(capture, resolution=32)
    x0, _, w, _ = target.view.crop
    columns = np.arange(x0, x0 + w)
    assert target.weight.any() and not target.weight[:, columns >= 16].any()  # transparent: not fitted
    assert "alpha channel is used as a mask" in alpha_note(capture.photos[0].file)


def test_an_image_whose_header_declares_too_many_pixels_is_refused_before_decoding(tmp_path, monkeypatch):
    import omats_fit.capture.photos as photos

    path = tmp_path / "huge.png"
    Image.fromarray(np.full((4, 4, 3), 100, np.uint8)).save(path)
    monkeypatch.setattr(photos, "MAX_PHOTO_PIXELS", 15)  # this 16-pixel header is "too many"
    decoded = []
    monkeypatch.setattr(photos.oiio.ImageInput, "read_image", lambda *a, **k: decoded.append(1))
    with pytest.raises(InputError, match="at most 15"):
        read_photo(path)
    assert not decoded


def test_a_photo_that_is_a_fifo_is_not_a_regular_file(tmp_path):
    with pytest.raises(InputError, match="not a regular file"):
        read_photo(_fifo(tmp_path / "front.png"))


# -- capture.toml ---------------------------------------------------------------


def _toml(tmp_path: Path, text: str) -> Path:
    (tmp_path / "capture.toml").write_text(textwrap.dedent(text))
    return tmp_path


def test_a_capture_without_a_sample_is_an_error(tmp_path):
    text = SPHERE_RIG.replace('[sample]\nshape = "sphere"\nradius = 1.0\n', "")
    with pytest.raises(InputError, match=r"no \[sample\] table"):
        load_capture(_toml(tmp_path, text), photos_must_exist=False)


def test_a_repeated_photo_is_an_error_at_its_line(tmp_path):
    text = SPHERE_RIG + '\n[[photo]]\nfile = "front.png"\n'
    with pytest.raises(InputError) as exc:
        load_capture(_toml(tmp_path, text), photos_must_exist=False)
    [d] = exc.value.diagnostics
    assert "repeats [[photo]] #1" in d.message and d.line == text.count("\n", 0, text.rindex("file =")) + 1


def test_one_file_under_two_lights_is_two_photos(tmp_path):
    text = SPHERE_RIG + '\n[[photo]]\nfile = "front.png"\n[[photo.light]]\ntype = "point"\nposition = [-3.0, -3.0, 3.0]\nintensity = [20.0, 20.0, 20.0]\n'
    assert len(load_capture(_toml(tmp_path, text), photos_must_exist=False).photos) == 2


def test_a_huge_unknown_key_and_value_are_quoted_in_part(tmp_path):
    for line in ("k" * 1_000_000 + " = 1", 'radius = "' + "x" * 1_000_000 + '"'):
        text = SPHERE_RIG.replace("radius = 1.0", line)
        with pytest.raises(InputError) as exc:
            load_capture(_toml(tmp_path, text), photos_must_exist=False)
        assert len(str(exc.value)) < 400, str(exc.value)[:200]


def test_too_deep_nesting_points_at_its_line(tmp_path):
    text = SPHERE_RIG + "\nx = " + "[" * 5000 + "]" * 5000 + "\n"
    with pytest.raises(InputError) as exc:
        load_capture(_toml(tmp_path, text), photos_must_exist=False)
    [d] = exc.value.diagnostics
    assert "nested too deeply" in d.message and d.line == text.count("\n", 0, text.index("x = [")) + 1 and d.col > 4


def test_a_photo_file_that_is_a_fifo_is_named_so(tmp_path):
    _fifo(tmp_path / "front.png")
    with pytest.raises(InputError, match="is not a regular file: it is a FIFO"):
        load_capture(_toml(tmp_path, SPHERE_RIG))


def test_a_capture_toml_that_is_a_fifo_is_not_waited_on(tmp_path):
    _fifo(tmp_path / "capture.toml")
    with pytest.raises(InputError, match="not a regular file"):
        load_capture(tmp_path)


# -- the report's numbers --------------------------------------------------------


def test_report_numbers_are_rounded_times_to_the_millisecond():
    from omats_fit.report.report import rounded

    data = rounded({"roughness": 0.7197818390586871, "time_s": 0.5973428140000578, "trace": [{"t_s": 1.23456789, "loss": 1.234567891e-7}],
                    "steps": 12, "ok": True, "base_color": (0.1234567891, np.float32(0.5), 1e-300)})
    assert data == {"roughness": 0.719782, "time_s": 0.597, "trace": [{"t_s": 1.235, "loss": 1.23457e-07}],
                    "steps": 12, "ok": True, "base_color": [0.123457, 0.5, 1e-300]}


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_an_empty_mesh_file_is_named_as_empty(tmp_path, suffix):
    (tmp_path / f"m{suffix}").write_bytes(b"")
    text = SPHERE_RIG.replace('shape = "sphere"\nradius = 1.0', f'shape = "mesh"\nfile = "m{suffix}"')
    with pytest.raises(InputError, match=f"the mesh file 'm{suffix}' is empty"):
        load_capture(_toml(tmp_path, text), photos_must_exist=False)


# -- a mesh wound inward ----------------------------------------------------------

_CUBE_VERTICES = [(x, y, z) for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]
# Counter-clockwise seen from outside: outward normals (1-based OBJ indices).
_CUBE_FACES = [(1, 2, 4), (1, 4, 3), (5, 7, 8), (5, 8, 6), (1, 5, 6), (1, 6, 2),
               (3, 4, 8), (3, 8, 7), (1, 3, 7), (1, 7, 5), (2, 6, 8), (2, 8, 4)]


def _cube_obj(path: Path, inward: bool) -> Path:
    faces = [tuple(reversed(f)) if inward else f for f in _CUBE_FACES]
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in _CUBE_VERTICES) + "".join(f"f {a} {b} {c}\n" for a, b, c in faces))
    return path


@pytest.mark.parametrize("inward", [False, True])
def test_a_closed_mesh_wound_inward_is_detected(tmp_path, variant, inward):
    import mitsuba as mi

    from omats_fit.forward.scene import inward_facing

    mesh = mi.load_dict({"type": "obj", "filename": str(_cube_obj(tmp_path / "cube.obj", inward))})
    assert inward_facing(mesh) == inward


def test_render_of_an_inward_mesh_says_so(tmp_path, variant, capsys):
    _cube_obj(tmp_path / "cube.obj", inward=True)
    text = SPHERE_RIG.replace('shape = "sphere"\nradius = 1.0', 'shape = "mesh"\nfile = "cube.obj"').replace(
        "fov = 30.0", "fov = 30.0\nwidth = 16\nheight = 16").replace('[[photo]]\nfile = "front.png"\n', "")
    _toml(tmp_path, text)
    (tmp_path / "m.mat").write_text("dif 0.5 0.5 0.5\n")
    assert main(["render", str(tmp_path / "m.mat"), "--capture", str(tmp_path), "--out", str(tmp_path / "r.exr"), "--spp", "1"]) == 1
    err = capsys.readouterr().err
    assert "cube.obj" in err and "face inward" in err and not (tmp_path / "r.exr").exists()
