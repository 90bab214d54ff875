"""The command line: exit codes and messages of the contract."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from omats_fit.cli import main

EXAMPLES = Path(__file__).parent.parent / "examples" / "materials"


def test_check_valid_examples(capsys):
    assert main(["check", *map(str, sorted(EXAMPLES.glob("*.mat")))]) == 0
    assert capsys.readouterr().out == ""


def test_check_reports_one_line_per_problem(tmp_path, capsys):
    bad = tmp_path / "bad.mat"
    bad.write_text("dif 2 0 0\nunknown_key 1\ntex image any x\n")
    good = tmp_path / "good.mat"
    good.write_text("dif 1 1 1\n")
    assert main(["check", str(good), str(bad)]) == 1
    out, err = capsys.readouterr()
    # Errors and warnings on one stream, in file order.
    assert out.splitlines() == [
        f"{bad}:1:5: error: 'dif': R = 2 is outside [0, 1]",
        f"{bad}:2:1: warning: unknown key 'unknown_key' (kept as it is)",
        f"{bad}:3:11: error: file type 'any' was removed in OMATS 2.2; use png or jpg",
    ]
    assert err == ""


def test_check_missing_file(tmp_path, capsys):
    assert main(["check", str(tmp_path / "nope.mat")]) == 1
    assert "nope.mat:1:1: error: cannot read file" in capsys.readouterr().out


def test_usage_error_exits_2():
    with pytest.raises(SystemExit) as exc:
        main(["check"])
    assert exc.value.code == 2


def test_console_script_runs():
    result = subprocess.run(
        [sys.executable, "-m", "omats_fit", "check", str(EXAMPLES / "chrome.mat")], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr


def _render_capture(tmp_path):
    (tmp_path / "capture.toml").write_text(
        '[sample]\nshape = "plane"\nsize = 2.0\n[camera]\ntype = "orthographic"\nposition = [0.0, 0.0, 4.0]\n'
        'up = [0.0, 1.0, 0.0]\nhalf_width = 1.0\nwidth = 32\nheight = 32\n'
        '[[light]]\ntype = "directional"\ndirection = [0.0, 0.0, -1.0]\nirradiance = [3.14159265, 3.14159265, 3.14159265]\n'
    )
    return tmp_path


def test_render_draws_texture_maps(tmp_path, variant):
    from PIL import Image

    from omats_fit.capture.photos import read_photo

    capture = _render_capture(tmp_path)
    half = np.zeros((8, 8, 3), np.uint8)
    half[:, :4] = (255, 0, 0)  # left half red, right half blue (in image space)
    half[:, 4:] = (0, 0, 255)
    Image.fromarray(half).save(tmp_path / "halves.png")
    (tmp_path / "m.mat").write_text("dif 1 1 1\nmetallic 0\nroughness 1\ntex image png halves\nauto xyx\nscale 0.5 0.5 0\n")
    assert main(["render", str(tmp_path / "m.mat"), "--capture", str(capture), "--out", str(tmp_path / "r.exr"), "--spp", "16"]) == 0
    image = read_photo(tmp_path / "r.exr").rgb
    # One repeat across the 2 m plane: a red half and a blue half, split down the middle.
    left, right = image[16, 4], image[16, 27]
    assert {tuple(np.argmax([left, right], axis=1))} <= {(0, 2), (2, 0)}
    assert max(left[1], right[1]) < 0.05 * max(left.max(), right.max())


def test_render_names_a_missing_texture(tmp_path, capsys, variant):
    capture = _render_capture(tmp_path)
    (tmp_path / "m.mat").write_text("dif 1 1 1\nmetallic 0\nroughness 1\ntex image png jpg nowhere\n")
    assert main(["render", str(tmp_path / "m.mat"), "--capture", str(capture), "--out", str(tmp_path / "r.exr")]) == 1
    err = capsys.readouterr().err
    assert "m.mat:" in err and "error: texture image nowhere.png or nowhere.jpg not found beside the material" in err


@pytest.mark.parametrize(
    "args",
    [
        ["fit", "photos", "--out", "o.mat", "--spp", "0"],
        ["fit", "photos", "--out", "o.mat", "--resolution", "-5"],
        ["fit", "photos", "--out", "o.mat", "--time-limit", "nan"],
        ["render", "m.mat", "--capture", "c", "--out", "r.exr", "--spp", "0"],
        ["render", "m.mat", "--capture", "c", "--out", "r.exr", "--seed", "-5"],
        ["render", "m.mat", "--capture", "c", "--out", "r.exr", "--seed", "4294967296"],
        ["fit", "photos", "--out", "o.mat", "--resolution", "100000"],
        ["fit", "photos", "--out", "o.mat", "--type", "glass"],
    ],
)
def test_bad_numbers_are_usage_errors(args):
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 2


def test_render_output_must_be_an_image_or_a_directory(tmp_path, capsys, variant):
    capture = _render_capture(tmp_path)
    (tmp_path / "m.mat").write_text("dif 1 1 1\n")
    assert main(["render", str(tmp_path / "m.mat"), "--capture", str(capture), "--out", str(tmp_path / "r.tif")]) == 2
    assert "must end in .exr or .png" in capsys.readouterr().err
    several = tmp_path / "several"
    several.mkdir()
    text = (capture / "capture.toml").read_text() + '[[photo]]\nfile = "a.exr"\n[[photo]]\nfile = "b.exr"\n'
    (several / "capture.toml").write_text(text)
    assert main(["render", str(tmp_path / "m.mat"), "--capture", str(several), "--out", str(tmp_path / "x.exr")]) == 2
    assert "the capture has 2 photos; give a directory" in capsys.readouterr().err
    assert not (tmp_path / "x.exr").exists()


def test_convert_refuses_two_inputs_of_one_name(tmp_path, capsys):
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        (tmp_path / d / "x.mat").write_text("dif 1 1 1\n")
    assert main(["convert", str(tmp_path / "a" / "x.mat"), str(tmp_path / "b" / "x.mat"), "--out-dir", str(tmp_path / "n")]) == 2
    err = capsys.readouterr().err
    assert f"the conversion of {tmp_path / 'b' / 'x.mat'} and the conversion of {tmp_path / 'a' / 'x.mat'} are the same file" in err


def test_bad_numbers_are_reported_without_a_traceback(capsys):
    with pytest.raises(SystemExit):
        main(["render", "m.mat", "--capture", "c", "--out", "r.exr", "--seed", "-5"])
    err = capsys.readouterr().err
    assert "argument --seed: expected an integer from 0 to 4294967295" in err and "Traceback" not in err


def test_fit_offers_only_the_types_it_fits(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["fit", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "{common,illuminant}" in out and "glass" not in out


def test_render_help_describes_every_argument(capsys):
    with pytest.raises(SystemExit):
        main(["render", "--help"])
    out = capsys.readouterr().out
    for words in ("the material to render", "a capture directory or its capture.toml", "the image to write",
                  "samples per pixel", "sampler seed"):
        assert words in out


def test_version(capsys):
    from omats_fit import __version__

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"omats-fit {__version__}"


@pytest.mark.parametrize("args", [["--help"], ["fit", "--help"], ["render", "--help"], ["check", str(EXAMPLES / "chrome.mat")]])
def test_light_commands_import_no_heavy_library(args):
    # --help and check must start at once: JAX, Mitsuba and scikit-image take seconds to import.
    code = (
        "import sys\nfrom omats_fit.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('jax', 'mitsuba', 'drjit', 'skimage', 'matplotlib', 'optimistix') if m in sys.modules]\n"
        "print('HEAVY', heavy, file=sys.stderr)\n"
    )
    result = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
    assert "HEAVY []" in result.stderr, result.stderr


def test_the_command_line_loads_without_numpy():
    """Ctrl-C is handled once ``main`` runs; before that only Python's own
    start-up and these light imports (not NumPy's 0.1-0.2 s) can be hit."""
    code = "import sys, omats_fit.cli\nprint(sorted(m for m in ('numpy', 'tomllib', 'jax', 'mitsuba') if m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.stdout.strip() == "[]", result.stderr


def test_ctrl_c_while_the_command_line_loads_says_interrupted():
    # The console script's own import of the command line, interrupted.
    code = (
        "import builtins, sys\nreal = builtins.__import__\n"
        "def interrupted(name, *args, **kwargs):\n"
        "    if name == 'cli':\n        raise KeyboardInterrupt\n"
        "    return real(name, *args, **kwargs)\n"
        "builtins.__import__ = interrupted\nimport omats_fit\nsys.exit(omats_fit.main())\n"
    )
    result = subprocess.run([sys.executable, "-c", code, "--version"], capture_output=True, text=True)
    assert (result.returncode, result.stderr.strip()) == (130, "omats-fit: interrupted")


def test_module_runs_as_a_script():
    result = subprocess.run([sys.executable, "-m", "omats_fit.cli", "--version"], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.startswith("omats-fit ")


def test_a_program_run_skips_teardown_but_not_what_shut_down_must_do(tmp_path):
    """Run as a program the command ends with os._exit (XLA's and Dr.Jit's
    teardown took 0.25-0.45 s), yet a thread that is not a daemon finishes,
    atexit handlers run, and what was printed is not lost; the exit code is
    the command's. A failing command keeps its code."""
    code = (
        "import atexit, sys, threading, time\nfrom pathlib import Path\nfrom omats_fit import main\n"
        f"folder = Path({str(tmp_path)!r})\n"
        "atexit.register(lambda: (folder / 'atexit').write_text('ran'))\n"
        "threading.Thread(target=lambda: (time.sleep(0.3), (folder / 'thread').write_text('done'))).start()\n"
        "print('buffered', end='')\nsys.exit(main())\n"
    )
    ok = subprocess.run([sys.executable, "-c", code, "--version"], capture_output=True, text=True)
    assert ok.returncode == 0 and ok.stdout.startswith("bufferedomats-fit ")
    assert (tmp_path / "atexit").read_text() == "ran" and (tmp_path / "thread").read_text() == "done"
    failed = subprocess.run([sys.executable, "-c", code, "check", str(tmp_path / "absent.mat")], capture_output=True, text=True)
    assert failed.returncode == 1 and "absent.mat:1:1: error: cannot read file" in failed.stdout


def test_shorthand_takes_options_before_the_directory(tmp_path, capsys):
    from omats_fit.cli.parser import _with_command

    assert _with_command(["--quiet", "photos", "--out", "x.mat"]) == ["fit", "--quiet", "photos", "--out", "x.mat"]
    assert _with_command(["--out", "x.mat", "photos"]) == ["fit", "--out", "x.mat", "photos"]
    assert _with_command(["--version"]) == ["--version"]
    assert _with_command(["check", "a.mat"]) == ["check", "a.mat"]
    # Parsed as a fit: the error is the missing capture (1), not the command line (2).
    assert main(["--quiet", str(tmp_path), "--out", str(tmp_path / "x.mat")]) == 1
    assert "no capture.toml in this directory" in capsys.readouterr().err


def test_render_with_deferred_shading_matches_the_path_tracer(tmp_path, variant):
    from omats_fit.capture.photos import read_photo

    (tmp_path / "capture.toml").write_text((Path("examples/red_lacquer/capture.toml")).read_text())
    truth = "examples/red_lacquer/truth.mat"
    assert main(["render", truth, "--capture", str(tmp_path), "--out", str(tmp_path / "d.exr"), "--renderer", "deferred", "--spp", "16"]) == 0
    assert main(["render", truth, "--capture", str(tmp_path), "--out", str(tmp_path / "p.exr"), "--spp", "512"]) == 0
    deferred, path = read_photo(tmp_path / "d.exr").rgb, read_photo(tmp_path / "p.exr").rgb
    from skimage.morphology import disk, erosion

    lit = erosion(path.mean(axis=2) > 0.01, disk(1)).astype(bool)  # edge pixels alias differently
    np.testing.assert_allclose(deferred[lit].sum(axis=0), path[lit].sum(axis=0), rtol=0.01)


KEPT = """
import ctypes, sys
import numpy as np
from omats_fit.common.config import keep_freed_memory

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
if sys.argv[1] == "kept":
    assert keep_freed_memory()
mapped = []
for _ in range(2):  # NumPy temporaries of 8 MB, freed in turn
    a = np.ones(1 << 20)
    mapped.append(libc.mallinfo2().hblkhd)
    del a
several = [np.ones(1 << 20) for _ in range(4)]
del several
print(max(mapped) - libc.mallinfo2().hblkhd, libc.mallinfo2().fordblks)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc only")
def test_the_program_keeps_the_memory_it_frees():
    """keep_freed_memory (which the program calls first): arrays of 8 MB then
    come from malloc's heap, which keeps them when freed, not from blocks
    mapped for them (or a heap trimmed of them) and new pages each time."""
    mapped, free = {}, {}
    for how in ("default", "kept"):
        out = subprocess.run([sys.executable, "-c", KEPT, how], capture_output=True, text=True, check=True).stdout
        mapped[how], free[how] = (int(v) for v in out.split())
    # glibc's default: a block mapped for the first array, and the heap's
    # free top given back once it holds 32 MB.
    assert mapped["default"] >= 8 << 20 and free["default"] < 8 << 20
    assert mapped["kept"] == 0 and free["kept"] >= 32 << 20
