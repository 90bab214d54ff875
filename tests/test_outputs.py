"""What the commands write (issue 9): no output replaces an input or another
output, every output location is checked before the work, a failed or
interrupted run leaves nothing behind, and the results are short and readable."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from omats_fit.cli import main

ROOT = Path(__file__).parent.parent
LACQUER = ROOT / "examples" / "red_lacquer"

RIG = """[sample]
shape = "sphere"
[camera]
type = "orthographic"
position = [0.0, 0.0, 5.0]
up = [0.0, 1.0, 0.0]
half_width = 1.1
width = {size}
height = {size}
[[light]]
type = "directional"
direction = [0.3, 0.2, -1.0]
irradiance = [3.0, 3.0, 3.0]
"""
TRUTH = "dif 0.6 0.3 0.2\nmetallic 0\nroughness 0.4\n"


def make_capture(tmp_path: Path, *photos: str, size: int = 32, extra: str = "") -> Path:
    """A capture directory listing ``photos`` (placeholder images, grey)."""
    from omats_fit.capture.photos import write_image

    capture = tmp_path / "cap"
    capture.mkdir()
    (capture / "capture.toml").write_text(RIG.format(size=size) + extra + "".join(f'[[photo]]\nfile = "{p}"\n' for p in photos))
    for p in photos:
        (capture / p).parent.mkdir(parents=True, exist_ok=True)
        if Path(p).suffix in (".exr", ".png", ".hdr"):
            write_image(capture / p, np.full((size, size, 3), 0.25, np.float32))
        else:
            (capture / p).write_bytes(b"placeholder")
    return capture


@pytest.fixture
def no_fit(monkeypatch):
    """Fail the test if the fit starts: the refusal must come first."""

    def fit(*args):
        raise AssertionError("the fit started before the outputs were checked")

    monkeypatch.setattr("omats_fit.cli.fit._fit", fit, raising=False)


def files_in(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


# ---------------------------------------------------------------- 1. no output replaces an input or another output


def test_out_may_not_replace_a_photo(tmp_path, capsys, no_fit):
    capture = make_capture(tmp_path, "front.exr")
    before = (capture / "front.exr").read_bytes()
    assert main([str(capture), "--out", str(capture / "front.exr")]) == 2
    err = capsys.readouterr().err
    assert f"--out {capture / 'front.exr'} would overwrite the photo front.exr" in err
    assert (capture / "front.exr").read_bytes() == before


@pytest.mark.parametrize("name", ["capture.toml", "mask.png", "sample.ply", "studio.exr"])
def test_out_may_not_replace_any_input_of_the_capture(tmp_path, capsys, no_fit, name):
    extra = '[[light]]\ntype = "envmap"\nfile = "studio.exr"\n[[photo]]\nfile = "front.exr"\nmask = "mask.png"\n'
    capture = make_capture(tmp_path, extra=extra)
    text = (capture / "capture.toml").read_text().replace('shape = "sphere"', 'shape = "mesh"\nfile = "sample.ply"')
    (capture / "capture.toml").write_text(text)
    for other in ("front.exr", "mask.png", "studio.exr", "sample.ply"):
        (capture / other).write_bytes(b"placeholder")
    assert main([str(capture), "--out", str(capture / name)]) == 2
    assert f"--out {capture / name} would overwrite" in capsys.readouterr().err
    assert (capture / name).stat().st_size in (len(b"placeholder"), len(text))


def test_out_and_report_may_not_be_one_file(tmp_path, capsys, no_fit):
    capture = make_capture(tmp_path, "front.exr")
    x = tmp_path / "x.json"
    assert main([str(capture), "--out", str(x), "--report", str(x)]) == 2
    assert f"--report {x} and --out {x} are the same file" in capsys.readouterr().err
    assert not x.exists()


def test_report_pictures_may_not_replace_out(tmp_path, capsys, no_fit):
    capture = make_capture(tmp_path, "front.exr")
    out = tmp_path / "r_front.png"
    assert main([str(capture), "--out", str(out), "--report", str(tmp_path / "r.json")]) == 2
    assert "the comparison image of front.exr (r_front.png) and --out" in capsys.readouterr().err


def test_report_picture_names_never_collide():
    from omats_fit.report.report import report_paths

    loss, pictures = report_paths(Path("o/r.json"), ["front", "back"])
    assert loss == Path("o/r_loss.png") and pictures == [Path("o/r_front.png"), Path("o/r_back.png")]
    for names in (["loss"], ["front", "front"], ["front", "Front", "back"]):
        loss, pictures = report_paths(Path("r.json"), names)
        assert pictures == [Path(f"r_{i}_{n}.png") for i, n in enumerate(names, 1)]
        assert len({loss, *pictures}) == len(names) + 1


def test_photos_of_one_name_in_two_folders_get_two_comparisons(tmp_path, no_fit):
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.cli.fit import _fit_outputs
    from omats_fit.cli.inputs import _capture_file

    capture = make_capture(tmp_path, "a/front.exr", "b/front.exr")
    args = SimpleNamespace(out=str(tmp_path / "o.mat"), report=str(tmp_path / "r.json"), gltf=None, maps=None)
    _fit_outputs(args, load_capture(capture), _capture_file(str(capture)))  # no collision
    from omats_fit.report.report import report_paths

    assert report_paths(tmp_path / "r.json", ["front", "front"])[1] == [tmp_path / "r_1_front.png", tmp_path / "r_2_front.png"]


# ---------------------------------------------------------------- 2. every output location checked first


def test_trailing_slash_names_a_folder(tmp_path, capsys, no_fit):
    capture = make_capture(tmp_path, "front.exr")
    assert main([str(capture), "--out", f"{tmp_path}/o/newdir/"]) == 2
    assert "a path ending in '/' names a folder; give a file name" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_out_under_a_file_says_the_parent_is_a_file(tmp_path, capsys, no_fit):
    capture = make_capture(tmp_path, "front.exr")
    (tmp_path / "afile").write_text("")
    assert main([str(capture), "--out", str(tmp_path / "afile" / "x.mat")]) == 1
    err = capsys.readouterr().err
    assert f"{tmp_path / 'afile' / 'x.mat'}: error:" in err and f"{tmp_path / 'afile'} is a file, not a folder" in err
    assert "File exists" not in err


def test_an_unwritable_report_is_found_before_the_fit(tmp_path, capsys, monkeypatch, no_fit):
    import omats_fit.common.outputs as outputs

    capture = make_capture(tmp_path, "front.exr")
    (tmp_path / "locked").mkdir()
    out = tmp_path / "chair.mat"
    out.write_text("dif 1 0 0\n")
    real = outputs.tempfile.mkstemp

    def mkstemp(*args, dir, **kwargs):  # a folder the user may not write to (root may write anywhere)
        if Path(dir).name == "locked":
            raise PermissionError(13, "Permission denied")
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(outputs.tempfile, "mkstemp", mkstemp)
    report = tmp_path / "locked" / "r.json"
    assert main([str(capture), "--out", str(out), "--report", str(report)]) == 1
    err = capsys.readouterr().err
    assert f"{report}: error: cannot write to the folder {tmp_path / 'locked'}: Permission denied" in err
    assert ".partial" not in err and out.read_text() == "dif 1 0 0\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap", "chair.mat", "locked"]  # no probe left


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc, where no file can be created")
def test_a_folder_that_takes_no_files_is_found_before_the_fit(tmp_path, capsys, no_fit):
    """``os.access`` says yes to root for /proc; only trying to write tells."""
    capture = make_capture(tmp_path, "front.exr")
    assert main([str(capture), "--out", "/proc/chair.mat"]) == 1
    assert capsys.readouterr().err.startswith("/proc/chair.mat: error: cannot write to the folder /proc: ")


def test_a_failed_write_names_the_users_path_and_leaves_nothing(tmp_path):
    from omats_fit.common.outputs import OutputError, Staging

    final = tmp_path / "new" / "x.mat"

    def full_disk(path: Path):
        path.write_text("half")
        raise OSError(28, "No space left on device", str(path))

    with pytest.raises(OutputError) as exc, Staging() as staging:
        staging.write(final, full_disk)
    assert str(exc.value) == f"{final}: error: cannot write: No space left on device"
    assert files_in(tmp_path) == []  # the folder made for it is gone too


def test_staged_files_appear_together_or_not_at_all(tmp_path):
    from omats_fit.common.outputs import Staging

    old = tmp_path / "a.txt"
    old.write_text("old")
    with pytest.raises(KeyboardInterrupt), Staging() as staging:
        staging.write(old, lambda p: p.write_text("new"))
        staging.write(tmp_path / "sub" / "b.txt", lambda p: p.write_text("new"))
        raise KeyboardInterrupt
    assert files_in(tmp_path) == ["a.txt"] and old.read_text() == "old"
    with Staging() as staging:
        staging.write(old, lambda p: p.write_text("new"))
        staging.write(tmp_path / "sub" / "b.txt", lambda p: p.write_text("new"))
        staging.commit()
    assert files_in(tmp_path) == ["a.txt", "sub", "sub/b.txt"] and old.read_text() == "new"


def test_convert_checks_its_outputs_first(tmp_path, capsys, monkeypatch):
    def convert(*args):
        raise AssertionError("the conversion started before the outputs were checked")

    monkeypatch.setattr("omats_fit.cli.convert._convert_one", convert)
    old = tmp_path / "a.mat"
    old.write_text("dif 1 1 1\n")
    (tmp_path / "afile").write_text("")
    assert main(["convert", str(old), "--out-dir", str(tmp_path / "afile")]) == 1
    assert f"{tmp_path / 'afile'}: error: is a file, not a folder" in capsys.readouterr().err
    assert main(["convert", str(old), "--out-dir", str(tmp_path / "new"), "--report", str(old)]) == 2
    assert f"--report {old} would overwrite the input a.mat" in capsys.readouterr().err
    assert main(["convert", str(old), "--out-dir", str(tmp_path / "new"), "--report", str(tmp_path / "new" / "a.mat")]) == 2
    assert old.read_text() == "dif 1 1 1\n" and not (tmp_path / "new").exists()


# ---------------------------------------------------------------- render


def test_render_keeps_each_photos_name_and_type(tmp_path, variant):
    from omats_fit.capture.photos import read_photo

    capture = make_capture(tmp_path, "a.jpg", "sub/b.png", "c.exr", "d.hdr")
    (tmp_path / "truth.mat").write_text(TRUTH)
    for p in ("a.jpg", "sub/b.png", "c.exr", "d.hdr"):
        (capture / p).unlink()
    assert main(["render", str(tmp_path / "truth.mat"), "--capture", str(capture), "--out", f"{capture}/", "--spp", "16"]) == 0
    assert files_in(capture) == ["a.jpg", "c.exr", "capture.toml", "d.hdr", "sub", "sub/b.png"]
    assert (capture / "a.jpg").read_bytes()[:2] == b"\xff\xd8"  # a JPEG, not an EXR named .jpg
    jpeg, png, exr = (read_photo(capture / p).rgb for p in ("a.jpg", "sub/b.png", "c.exr"))
    assert np.abs(jpeg - png).mean() < 0.01 and np.abs(png - np.clip(exr, 0, 1)).max() < 0.02  # all sRGB-encoded alike


def test_render_may_not_replace_its_texture_or_environment_map(tmp_path, capsys, variant):
    from omats_fit.capture.photos import write_image

    capture = make_capture(tmp_path, "front.exr", extra='[[light]]\ntype = "envmap"\nfile = "studio.exr"\n')
    write_image(capture / "studio.exr", np.full((8, 16, 3), 0.5, np.float32))
    write_image(tmp_path / "wood.png", np.full((8, 8, 3), 0.5, np.float32))
    (tmp_path / "m.mat").write_text("dif 1 1 1\nmetallic 0\nroughness 1\ntex image png wood\n")
    for out in (tmp_path / "wood.png", capture / "studio.exr"):
        before = out.read_bytes()
        assert main(["render", str(tmp_path / "m.mat"), "--capture", str(capture), "--out", str(out)]) == 2
        assert f"--out {out} would overwrite" in capsys.readouterr().err
        assert out.read_bytes() == before


def test_render_refuses_two_photos_of_one_name(tmp_path, capsys, variant):
    capture = make_capture(tmp_path, "../x/front.png", "../y/front.png")
    (tmp_path / "truth.mat").write_text(TRUTH)
    out = tmp_path / "renders"
    assert main(["render", str(tmp_path / "truth.mat"), "--capture", str(capture), "--out", f"{out}/"]) == 2
    assert f"the render of front.png and the render of front.png are the same file ({out / 'front.png'})" in capsys.readouterr().err
    assert not out.exists()


def test_render_refuses_a_huge_image_before_rendering(tmp_path, capsys, variant):
    capture = make_capture(tmp_path, size=8192)
    (tmp_path / "truth.mat").write_text(TRUTH)
    assert main(["render", str(tmp_path / "truth.mat"), "--capture", str(capture), "--out", str(tmp_path / "r.exr")]) == 1
    err = capsys.readouterr().err
    assert "the render would be 8192 x 8192 = 67108864 pixels; at most 16777216 (4096 x 4096)" in err
    # At the [camera] table's line, not 1:1 (issue 24).
    line = (capture / "capture.toml").read_text().splitlines().index("[camera]") + 1
    assert f"capture.toml:{line}:1: error:" in err and line > 1


# ---------------------------------------------------------------- 3. errors and Ctrl-C


@pytest.mark.parametrize("error", [KeyboardInterrupt(), RuntimeError("drjit callback failed: KeyboardInterrupt: ")])
def test_an_interrupted_render_writes_nothing(tmp_path, capsys, monkeypatch, variant, error):
    capture = make_capture(tmp_path, "a.exr", "b.exr")
    (tmp_path / "truth.mat").write_text(TRUTH)

    def renders(*args, **kwargs):  # the first photo's render, then the interrupt
        yield np.full((32, 32, 3), 0.5, np.float32)
        raise error

    monkeypatch.setattr("omats_fit.render.api.iter_renders", renders)
    out = tmp_path / "renders"
    assert main(["render", str(tmp_path / "truth.mat"), "--capture", str(capture), "--out", f"{out}/"]) == 130
    assert capsys.readouterr().err.strip() == "omats-fit: interrupted"
    assert not out.exists()


def test_a_swallowed_interrupt_still_stops_the_fit(tmp_path, capsys, monkeypatch, variant):
    # Python drops a KeyboardInterrupt raised inside a gc callback or __del__
    # (it prints "Exception ignored"): the run must stop all the same.
    from omats_fit.cli.interrupts import _INTERRUPTS

    capture = make_capture(tmp_path, "front.exr")

    def fit(*args):
        _INTERRUPTS.hit = True  # the handler ran; its exception was lost
        return _fake_fit()

    monkeypatch.setattr("omats_fit.cli.fit._fit", fit)
    assert main([str(capture), "--out", str(tmp_path / "o.mat")]) == 130
    assert capsys.readouterr().err.strip() == "omats-fit: interrupted"
    assert not (tmp_path / "o.mat").exists()


def _wait_for_libraries(pid: int, names=("mitsuba", "drjit", "jaxlib"), timeout: float = 60.0) -> None:
    """Wait until process ``pid`` has loaded one of the heavy libraries (Linux), or 3 s elsewhere."""
    maps = Path(f"/proc/{pid}/maps")
    if not maps.exists():
        time.sleep(3)
        return
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if any(n in maps.read_text() for n in names):
                return
        except OSError:
            return
        time.sleep(0.05)


#: A command line whose function ``omats_fit.MODULE.NAME`` first says so on
#: stderr and then waits: a signal sent after that line arrives during that
#: phase, however fast or loaded the machine (a fixed 1 s after the libraries
#: loaded once fell after the fit on a loaded machine).
PAUSED_COMMAND = """
import sys, time
import omats_fit.{module} as m
real = m.{name}
def paused(*args, **kwargs):
    print("test: {name} reached", file=sys.stderr, flush=True)
    time.sleep(120)  # the test's signal ends this
    return real(*args, **kwargs)
m.{name} = paused
from omats_fit.cli import main
main()
"""


def run_paused(module: str, name: str, args: list[str], signum: int) -> tuple[int, str]:
    """Run the command line ``args`` paused in ``module.name``, send it
    ``signum`` once it is there; returns its exit status and the rest of stderr."""
    code = PAUSED_COMMAND.format(module=module, name=name)
    process = subprocess.Popen([sys.executable, "-c", code, *args], stderr=subprocess.PIPE, text=True)
    marker = process.stderr.readline()
    assert marker.strip() == f"test: {name} reached", marker + process.communicate(timeout=60)[1]
    process.send_signal(signum)
    err = process.communicate(timeout=60)[1]
    return process.returncode, err


def test_ctrl_c_during_a_fit(tmp_path):
    capture = tmp_path / "cap"
    shutil.copytree(LACQUER, capture)
    out = tmp_path / "out"
    args = [str(capture), "--out", str(out / "a.mat"), "--report", str(out / "a.json"), "--quiet"]
    status, err = run_paused("fitting.common_fit", "fit_targets", args, signal.SIGINT)
    assert status == 130, err
    assert err.strip() == "omats-fit: interrupted"
    assert not out.exists()


def test_sigterm_while_writing_removes_the_staged_files(tmp_path):
    capture = tmp_path / "cap"
    shutil.copytree(LACQUER, capture)
    out = tmp_path / "out"
    out.mkdir()
    args = [str(capture), "--out", str(out / "a.mat"), "--report", str(out / "a.json"), "--quiet"]
    # Paused in the report's writing: a.mat is already staged in out/.a.mat.XXXX.partial/.
    status, err = run_paused("report.report", "write_report", args, signal.SIGTERM)
    assert status == 143, err
    assert err.strip() == "omats-fit: terminated"
    assert list(out.iterdir()) == []  # no .partial folder left


def test_ctrl_c_waits_for_the_libraries_start_up():
    # A KeyboardInterrupt inside JAX's or Dr.Jit's import aborts the process
    # (std::terminate in nanobind): held, it is raised once they are loaded.
    from omats_fit.cli.interrupts import _Interrupts

    interrupts, reached = _Interrupts(), []
    with interrupts:
        if not interrupts.installed:
            pytest.skip("SIGINT is not Python's default handler here")
        with pytest.raises(KeyboardInterrupt), interrupts.held():
            signal.raise_signal(signal.SIGINT)
            reached.append(True)
    assert reached == [True]


def test_a_library_error_outside_the_scene_is_not_called_a_scene_error(tmp_path, capsys, monkeypatch, variant):
    capture = make_capture(tmp_path, "front.exr")

    def fit(*args):
        raise RuntimeError("jit_malloc(): out of memory!\n  (allocating 64 GiB)")

    monkeypatch.setattr("omats_fit.cli.fit._fit", fit)
    assert main([str(capture), "--out", str(tmp_path / "o.mat")]) == 1
    err = capsys.readouterr().err
    assert err.strip() == "omats-fit: error: the fit failed: (allocating 64 GiB)" and "scene" not in err


def test_a_broken_mesh_is_a_scene_error(tmp_path, capsys, variant):
    capture = make_capture(tmp_path, "front.exr")
    text = (capture / "capture.toml").read_text().replace('shape = "sphere"', 'shape = "mesh"\nfile = "sample.ply"')
    (capture / "capture.toml").write_text(text)
    (capture / "sample.ply").write_text("ply\nthis is not a mesh\n")
    assert main([str(capture), "--out", str(tmp_path / "o.mat")]) == 1
    assert "omats-fit: error: cannot build the scene:" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["fit", "render"])
def test_binary_garbage_as_a_mesh_names_the_mesh(tmp_path, capsys, variant, command):
    """Random bytes as a .ply once ended in a UnicodeDecodeError traceback."""
    capture = make_capture(tmp_path, "front.exr")
    text = (capture / "capture.toml").read_text().replace('shape = "sphere"', 'shape = "mesh"\nfile = "sample.ply"')
    (capture / "capture.toml").write_text(text)
    (capture / "sample.ply").write_bytes(np.random.default_rng(0).integers(0, 256, 3000, dtype=np.uint8).tobytes())
    material = tmp_path / "m.mat"
    material.write_text(TRUTH)
    if command == "fit":
        argv = [str(capture), "--out", str(tmp_path / "o.mat")]
    else:
        argv = ["render", str(material), "--capture", str(capture), "--out", str(tmp_path / "r.exr")]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"omats-fit: error: cannot build the scene: {capture / 'sample.ply'}: "), err
    assert "\n" not in err and not list(tmp_path.glob("[or].*"))


def test_a_corrupt_environment_map_is_named(tmp_path, capsys, variant):
    capture = make_capture(tmp_path, "front.exr", extra='[[light]]\ntype = "envmap"\nfile = "studio.exr"\n')
    (capture / "studio.exr").write_bytes(b"\x76\x2f\x31\x01" + bytes(200))  # an EXR's magic number, then nothing
    assert main([str(capture), "--out", str(tmp_path / "o.mat")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"omats-fit: error: cannot build the scene: {capture / 'studio.exr'}: "), err


def test_a_fit_the_time_limit_ends_during_the_compile_exits_cleanly(tmp_path):
    """The solver's step compiles in a thread; a fit that ends before it
    (``--time-limit 0``) once let Python shut down under XLA's compiler:
    "terminate called ...", exit 134, in 7 of 10 runs. A fresh compilation
    cache makes sure the compile is still running."""
    capture = tmp_path / "cap"
    shutil.copytree(LACQUER, capture)
    command = [sys.executable, "-m", "omats_fit", str(capture), "--out", str(tmp_path / "a.mat"), "--time-limit", "0", "--resolution", "16", "--quiet"]
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax_cache")}
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 3, done.stderr  # written, and said to be the search's values
    assert "terminate called" not in done.stderr and (tmp_path / "a.mat").exists()


# ---------------------------------------------------------------- 6. summary, verdict, report


def _fake_fit(verdict=None):
    from omats_fit.mat.material import Material

    result = SimpleNamespace(
        values={"base_color": [0.71822, 0.0629, 0.05345], "metallic": 0.0, "roughness": 0.44266},
        fitted=["base_color", "metallic", "roughness"], left_out={"sheen": "no effect on these photos"},
        uncertainty={"roughness": 0.001}, trace=[{"time_s": 0.5, "step": 1, "loss": 0.01, "phase": "joint"}],
        fit_loss=0.01, final_loss=0.012, time_s=7.94, solver="lm", steps=23, reason="step cap reached (23 steps)", gain=None,
        renders=[], renderer="deferred", verdict=verdict,
    )
    material = Material(material_type="common", base_color=tuple(result.values["base_color"]), metallic=0.0, roughness=0.44266)
    return "common", result, [], material


def test_poor_fit_exits_3_with_files_written(tmp_path, capsys, monkeypatch, variant):
    verdict = {"status": "poor_fit", "relative_rms": 0.21, "notes": ["the highlights are sharper than any roughness gives"]}
    monkeypatch.setattr("omats_fit.cli.fit._fit", lambda *args: _fake_fit(verdict))
    capture = make_capture(tmp_path, "front.exr")
    out, report = tmp_path / "o.mat", tmp_path / "r.json"
    assert main([str(capture), "--out", str(out), "--report", str(report)]) == 3
    captured = capsys.readouterr()
    assert captured.out.splitlines() == [
        "common: base_color 0.718 0.063 0.053; metallic 0; roughness 0.443",
        "verdict: poor_fit (relative RMS 0.21)",
        "  the highlights are sharper than any roughness gives",
        f"0 photos in 7.9 s; wrote {out}, report {report} (+ 1 image)",
    ]
    assert "poor_fit" in captured.err
    data = json.loads(report.read_text())
    assert data["verdict"] == verdict and data["renderer"] == "deferred"
    assert out.is_file()


def test_report_says_how_colours_and_roughness_are_encoded(tmp_path, monkeypatch, variant):
    from omats_fit.common.color import srgb_to_linear

    monkeypatch.setattr("omats_fit.cli.fit._fit", lambda *args: _fake_fit({"status": "ok", "relative_rms": 0.01, "notes": []}))
    capture = make_capture(tmp_path, "front.exr")
    report = tmp_path / "r.json"
    assert main([str(capture), "--out", str(tmp_path / "o.mat"), "--report", str(report), "--quiet"]) == 0
    data = json.loads(report.read_text())
    assert data["color_encoding"] == "srgb"
    assert "alpha is roughness^2" in data["roughness_encoding"]
    assert data["linear"]["base_color"] == pytest.approx(srgb_to_linear(np.array(data["material"]["base_color"])))
    assert data["linear"]["roughness"] == data["material"]["roughness"]
    assert data["linear"]["alpha"] == pytest.approx(data["material"]["roughness"] ** 2)


def test_a_real_fit_prints_a_short_summary(tmp_path, capsys, variant):
    from PIL import Image

    capture = make_capture(tmp_path, "loss.exr", "sub/loss.exr")
    (tmp_path / "truth.mat").write_text(TRUTH)
    assert main(["render", str(tmp_path / "truth.mat"), "--capture", str(capture), "--out", f"{capture}/", "--spp", "64"]) == 0
    capsys.readouterr()
    out, report = tmp_path / "o" / "x.mat", tmp_path / "o" / "x.json"
    status = main([str(capture), "--out", str(out), "--report", str(report), "--time-limit", "0", "--resolution", "32"])
    data = json.loads(report.read_text())
    assert status == (3 if data.get("verdict", {}).get("status") == "poor_fit" else 0)
    lines = capsys.readouterr().out.replace(str(out.parent), "o").splitlines()
    assert len(lines) <= 8 and all(len(line) < 160 for line in lines), lines
    assert "steps" not in " ".join(lines) and "max_steps" not in " ".join(lines)
    assert files_in(out.parent) == ["x.json", "x.mat", "x_1_loss.png", "x_2_loss.png", "x_loss.png"]
    width, height = Image.open(out.parent / "x_1_loss.png").size
    assert width >= 3 * 256 and height >= 256


# ---------------------------------------------------------------- 7. pictures


def test_comparison_is_large_enough_to_read(tmp_path):
    from PIL import Image

    from omats_fit.report.pictures import draw, picture, residual_map

    rng = np.random.default_rng(1)
    photo = rng.uniform(0.1, 0.6, (40, 48, 3)).astype(np.float32)
    weight = np.ones((40, 48), np.float32)
    weight[:5] = 0
    target = SimpleNamespace(name="front", view=None, image=photo, weight=weight, fit_gain=False)
    render = photo * 1.1
    heat = residual_map(target, render)
    assert np.isnan(heat[:5]).all() and np.all(heat[5:] >= 0)
    draw([("comparison", tmp_path / "c.png", picture(target, render))])
    width, height = Image.open(tmp_path / "c.png").size
    assert width >= 3 * 256 and height >= 256


def test_comparisons_of_many_photos_each_show_their_own(tmp_path):
    """One figure is drawn again per photo of a size: each picture must still
    show its own photo (and photos of another size get their own figure)."""
    from PIL import Image

    from omats_fit.report.pictures import draw, picture

    rng = np.random.default_rng(2)
    targets = [SimpleNamespace(name=f"p{i}", view=None, image=rng.uniform(0.1, 0.6, shape).astype(np.float32),
                               weight=np.ones(shape[:2], np.float32), fit_gain=False)
               for i, shape in enumerate([(40, 48, 3), (40, 48, 3), (30, 30, 3)])]
    paths = [tmp_path / f"{t.name}.png" for t in targets]
    draw([("comparison", p, picture(t, t.image * 1.1)) for p, t in zip(paths, targets)])
    pictures = [np.asarray(Image.open(p).convert("RGB"), float) for p in paths]
    assert pictures[0].shape == pictures[1].shape != pictures[2].shape
    assert np.abs(pictures[0] - pictures[1]).mean() > 1.0  # not the first photo drawn twice


def test_loss_plot_marks_each_phase(tmp_path):
    from omats_fit.report.pictures import _phase_runs, plot_trace

    trace = [
        {"time_s": 0.1, "step": 0, "loss": 0.1, "phase": "start"},
        {"time_s": 0.5, "step": 1, "loss": 0.05, "phase": "joint"},
        {"time_s": 0.9, "step": 2, "loss": 0.02, "phase": "joint"},
        {"time_s": 1.5, "step": 3, "loss": 0.03, "phase": "refine"},
        {"time_s": 1.9, "step": 3, "loss": 0.0, "phase": "check"},  # no log of 0
    ]
    assert [(p, len(e)) for p, e in _phase_runs(trace)] == [("start", 1), ("joint", 2), ("refine", 1), ("check", 1)]
    plot_trace(tmp_path / "l.png", trace)
    assert (tmp_path / "l.png").stat().st_size > 1000


def _pictures(tmp_path, n):
    from omats_fit.report.pictures import picture

    rng = np.random.default_rng(3)
    jobs = []
    for i in range(n):
        image = rng.uniform(0.1, 0.6, (30, 36, 3)).astype(np.float32)
        target = SimpleNamespace(name=f"p{i}", view=None, image=image, weight=np.ones((30, 36), np.float32), fit_gain=False)
        jobs.append(("comparison", tmp_path / f"p{i}.png", picture(target, image * (1.0 + 0.05 * i))))
    trace = [{"time_s": 0.1 * k, "step": k, "loss": 1.0 / (k + 1), "phase": "solve"} for k in range(5)]
    return [("loss", tmp_path / "loss.png", trace), *jobs]


@pytest.mark.parametrize("n", [1, 9])  # the helper, and the copies it forks for many
def test_a_picture_helper_draws_what_this_process_draws(tmp_path, n):
    """The same pictures, pixel for pixel, from the helper process (spread
    over the cores) and from this one."""
    from PIL import Image

    from omats_fit.report.pictures import PictureHelper, draw

    (tmp_path / "here").mkdir()
    (tmp_path / "there").mkdir()
    draw(_pictures(tmp_path / "here", n))
    helper = PictureHelper()
    try:
        draw(_pictures(tmp_path / "there", n), helper)
        assert helper._process.poll() is None  # still serving
    finally:
        helper.close()
    assert helper._process.poll() is not None
    names = sorted(p.name for p in (tmp_path / "here").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "there").iterdir()) and len(names) == n + 1
    for name in names:
        here, there = (np.asarray(Image.open(tmp_path / d / name).convert("RGB")) for d in ("here", "there"))
        np.testing.assert_array_equal(here, there)


def test_with_a_helper_this_process_draws_nothing(tmp_path, monkeypatch):
    """All pictures go to the helper (it spreads them over the cores): this
    process neither draws nor imports matplotlib for them."""
    from omats_fit.report import pictures as _report

    drawn_here = []
    monkeypatch.setattr(_report, "_draw", lambda jobs: drawn_here.extend(jobs))
    helper = _report.PictureHelper()
    try:
        _report.draw(_pictures(tmp_path, 9), helper)
    finally:
        helper.close()
    assert drawn_here == [] and len(list(tmp_path.iterdir())) == 10


@pytest.mark.skipif(not hasattr(os, "getpriority"), reason="POSIX priorities")
def test_the_picture_helper_runs_at_the_lowest_priority(tmp_path):
    """It imports matplotlib while the fit runs, on what the fit leaves idle."""
    from omats_fit.report.pictures import PictureHelper

    helper = PictureHelper()
    try:
        deadline = time.monotonic() + 20.0
        while os.getpriority(os.PRIO_PROCESS, helper._process.pid) != 19 and time.monotonic() < deadline:
            time.sleep(0.01)  # (it lowers its own once its interpreter is up)
        assert os.getpriority(os.PRIO_PROCESS, helper._process.pid) == 19
    finally:
        helper.close()
    assert os.getpriority(os.PRIO_PROCESS, os.getpid()) < 19  # this process keeps its own


def test_a_dead_picture_helper_leaves_the_drawing_here(tmp_path):
    from omats_fit.report.pictures import PictureHelper, draw

    helper = PictureHelper()
    helper._process.kill()
    helper._process.wait()
    draw(_pictures(tmp_path, 2), helper)
    helper.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loss.png", "p0.png", "p1.png"]


def test_a_picture_helper_that_cannot_write_says_why(tmp_path):
    from omats_fit.report.pictures import PictureHelper, draw

    jobs = _pictures(tmp_path / "gone", 1)  # a folder that does not exist
    helper = PictureHelper()
    try:
        with pytest.raises(OSError):
            draw(jobs, helper)
    finally:
        helper.close()


def test_report_module_does_not_import_matplotlib():
    code = "import sys, omats_fit.report.report\nprint('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


# ---------------------------------------------------------------- 8. package data


def test_convert_rig_is_package_data():
    from importlib.resources import files

    import omats_fit
    from omats_fit.common.constants import CONVERT_RIG

    assert files("omats_fit").joinpath("data/convert_rig.toml").is_file()
    assert CONVERT_RIG.is_file() and Path(omats_fit.__file__).parent in CONVERT_RIG.parents


def test_every_data_file_is_shipped():
    import fnmatch
    import tomllib

    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["omats_fit.data"]
    for f in (ROOT / "omats_fit" / "data").iterdir():
        if f.is_file() and f.suffix != ".py":
            assert any(fnmatch.fnmatch(f.name, p) for p in patterns), f"{f.name} is not in pyproject's package-data"


def test_with_a_helper_a_few_pictures_leave_matplotlib_out_of_the_command(tmp_path):
    """The helper's point: the command then never imports matplotlib itself."""
    code = textwrap.dedent(f"""
        import sys
        from pathlib import Path
        import numpy as np
        from omats_fit.report.pictures import PictureHelper, draw
        trace = [{{"time_s": 0.1, "step": 1, "loss": 0.5, "phase": "solve"}}]
        helper = PictureHelper()
        draw([("loss", Path({str(tmp_path / "loss.png")!r}), trace)], helper)
        helper.close()
        print("matplotlib" in sys.modules, Path({str(tmp_path / "loss.png")!r}).is_file())
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.stdout.split() == ["False", "True"], done.stderr


def test_a_script_without_a_main_guard_runs_once_beside_its_helper(tmp_path):
    """The helper is not a multiprocessing child, which would run the caller's
    script again (a second fit, where the script calls the command)."""
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent(f"""
        from pathlib import Path
        print("run", flush=True)
        from omats_fit.report.pictures import PictureHelper, draw
        helper = PictureHelper()
        draw([("loss", Path({str(tmp_path / "loss.png")!r}), [{{"time_s": 0.1, "step": 1, "loss": 0.5}}])], helper)
        helper.close()
    """))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["run"]
    assert (tmp_path / "loss.png").is_file()
