"""The fit, end to end: synthetic round trips through the command line."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

from omats_fit import read_material
from omats_fit.cli import main

RIG = """
[sample]
shape = "sphere"
radius = 1.0

[camera]
position = [0.0, -4.0, 0.6]
fov = 34.0
width = {size}
height = {size}

[[light]]
type = "point"
position = [3.0, -3.0, 3.0]
intensity = [20.0, 20.0, 20.0]

[[light]]
type = "point"
position = [-3.0, -2.5, 1.0]
intensity = [8.0, 8.0, 8.0]

[[light]]
type = "point"
position = [0.5, -1.5, -3.5]
intensity = [6.0, 6.0, 6.0]

[[photo]]
file = "front.exr"
{photo_extra}
"""


def make_capture(directory: Path, truth: str, *, size: int = 64, photo_extra: str = "", scale: float = 1.0) -> Path:
    """A capture whose photo is our own render of ``truth`` (a .mat text)."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "capture.toml").write_text(RIG.format(size=size, photo_extra=photo_extra))
    (directory / "truth.mat").write_text(textwrap.dedent(truth))
    args = ["render", str(directory / "truth.mat"), "--capture", str(directory), "--out", str(directory / "front.exr")]
    assert main(args + ["--spp", "512"]) == 0
    if scale != 1.0:  # an unknown camera gain
        from omats_fit.capture.photos import read_photo, write_image

        write_image(directory / "front.exr", read_photo(directory / "front.exr").rgb * scale)
    return directory


def fit(capture: Path, tmp_path: Path, *extra: str) -> tuple[dict, Path]:
    out, report = tmp_path / "fit.mat", tmp_path / "fit.json"
    assert main([str(capture), "--out", str(out), "--report", str(report), "--quiet", *extra]) == 0
    return json.loads(report.read_text()), out


@pytest.fixture(scope="module")
def lacquer(tmp_path_factory, variant):
    capture = make_capture(
        tmp_path_factory.mktemp("lacquer"),
        """
        type common
        dif 0.72 0.06 0.05
        metallic 0
        roughness 0.45
        clearcoat 0.8
        clearcoat_roughness 0.15
        """,
    )
    out_dir = tmp_path_factory.mktemp("lacquer_fit")
    report, mat = fit(capture, out_dir)
    return capture, report, mat, out_dir


def test_round_trip_recovers_the_lacquer(lacquer):
    _, report, _, _ = lacquer
    m = report["material"]
    assert m["base_color"] == pytest.approx([0.72, 0.06, 0.05], abs=0.02)
    assert m["metallic"] == pytest.approx(0.0, abs=0.02)
    assert m["roughness"] == pytest.approx(0.45, abs=0.03)
    assert m["clearcoat"] == pytest.approx(0.8, abs=0.05)
    assert m["clearcoat_roughness"] == pytest.approx(0.15, abs=0.03)
    # Sheen cannot be seen on this sample: left out, with a reason, not written.
    assert set(report["left_out"]) == {"sheen", "sheen_color", "sheen_roughness"}
    assert report["fitted"] == ["base_color", "metallic", "roughness", "clearcoat", "clearcoat_roughness"]


def test_report_follows_the_contract(lacquer):
    _, report, _, out_dir = lacquer
    for key in ("material", "fitted", "left_out", "uncertainty", "trace", "final_loss", "time_s"):
        assert key in report
    assert set(report["uncertainty"]) == set(report["fitted"])
    assert all(np.all(np.isfinite(v)) and np.all(np.asarray(v) > 0) for v in report["uncertainty"].values())
    times = [e["time_s"] for e in report["trace"]]
    assert times == sorted(times) and report["trace"][-1]["loss"] == report["final_loss"]
    assert report["final_loss"] < report["trace"][0]["loss"] / 3  # the fit improved on its start
    assert (out_dir / "fit_loss.png").stat().st_size > 1000
    assert (out_dir / "fit_front.png").stat().st_size > 1000


def test_written_mat_is_valid_with_derived_omats1_keys(lacquer):
    _, report, mat, _ = lacquer
    assert main(["check", str(mat)]) == 0
    m = read_material(mat)
    assert m.material_type == "common"
    assert m.sheen is None and m.sheen_color is None  # left out: not written
    assert m.clearcoat == pytest.approx(report["material"]["clearcoat"], abs=1e-4)  # written to 4 decimals
    assert m.specular_color is not None and m.shininess is not None and m.specular_factor is not None


def test_plain_dielectric_leaves_out_the_coat(tmp_path, variant):
    capture = make_capture(tmp_path / "c", "dif 0.2 0.35 0.6\nmetallic 0\nroughness 0.3\n")
    report, mat = fit(capture, tmp_path)
    assert "clearcoat" in report["left_out"] and "sheen" in report["left_out"]
    assert report["material"]["roughness"] == pytest.approx(0.3, abs=0.03)
    assert report["material"]["base_color"] == pytest.approx([0.2, 0.35, 0.6], abs=0.02)
    assert read_material(mat).clearcoat is None


def test_rough_metal_is_not_mistaken_for_a_dielectric(tmp_path, variant):
    capture = make_capture(tmp_path / "c", "dif 0.95 0.7 0.35\nmetallic 1\nroughness 0.5\n")
    report, _ = fit(capture, tmp_path, "--fit", "base_color,metallic,roughness")
    assert report["material"]["metallic"] > 0.95
    assert report["material"]["roughness"] == pytest.approx(0.5, abs=0.03)
    assert report["material"]["base_color"] == pytest.approx([0.95, 0.7, 0.35], abs=0.03)


def test_a_bright_smooth_metal_stays_a_metal(tmp_path, variant):
    """Issue 8's first case, with nothing held: a bright, fairly smooth metal
    once came back as a near-black dielectric under a full coat."""
    capture = make_capture(tmp_path / "c", "dif 0.9 0.85 0.75\nmetallic 1\nroughness 0.2\n")
    report, mat = fit(capture, tmp_path)
    assert report["material"]["metallic"] > 0.95 and "clearcoat" in report["left_out"]
    assert report["material"]["roughness"] == pytest.approx(0.2, abs=0.03)
    assert report["material"]["base_color"] == pytest.approx([0.9, 0.85, 0.75], abs=0.03)
    assert report["verdict"]["status"] == "ok"


def test_a_capture_that_does_not_match_its_photo_is_a_poor_fit(tmp_path, variant):
    """The key light moved to the other side after the photo was taken: no
    material explains the photo, and the fit must say so (exit 3), not
    invent a lobe under an ordinary summary."""
    capture = make_capture(tmp_path / "c", "dif 0.6 0.3 0.2\nmetallic 0\nroughness 0.4\n")
    toml = capture / "capture.toml"
    toml.write_text(toml.read_text().replace("position = [3.0, -3.0, 3.0]", "position = [-3.0, -3.0, -3.0]"))
    out, report = tmp_path / "fit.mat", tmp_path / "fit.json"
    assert main([str(capture), "--out", str(out), "--report", str(report), "--quiet"]) == 3
    verdict = json.loads(report.read_text())["verdict"]
    assert verdict["status"] == "poor_fit" and verdict["relative_rms"] > 0.06
    assert out.exists()  # written all the same


def test_unknown_exposure_is_fitted_as_one_gain(tmp_path, variant):
    capture = make_capture(
        tmp_path / "c", "dif 0.5 0.5 0.5\nmetallic 0\nroughness 0.25\n", photo_extra='exposure = "fit"', scale=3.0
    )
    report, mat = fit(capture, tmp_path, "--fit", "base_color,roughness")
    # With metallic held at 0, the dielectric's F0 = 0.04 highlight fixes the scale.
    assert report["exposure_gain"] == pytest.approx(3.0, rel=0.02)
    assert report["material"]["base_color"] == pytest.approx([0.5, 0.5, 0.5], abs=0.03)
    assert report["material"]["roughness"] == pytest.approx(0.25, abs=0.03)
    # Held, not fitted; written all the same, as the spec gives metallic no default.
    assert report["left_out"]["metallic"] == "not in --fit (held at 0.0)" and read_material(mat).metallic == 0.0


def test_existing_output_survives_a_failed_fit(tmp_path, capsys):
    out = tmp_path / "chair.mat"
    out.write_text("dif 1 0 0\n")
    (tmp_path / "photos").mkdir()
    assert main([str(tmp_path / "photos"), "--out", str(out)]) == 1
    assert "no capture.toml in this directory" in capsys.readouterr().err
    assert out.read_text() == "dif 1 0 0\n"


def test_capture_without_photos(tmp_path, capsys, variant):
    (tmp_path / "capture.toml").write_text(RIG.format(size=32, photo_extra="").split("[[photo]]")[0])
    assert main([str(tmp_path), "--out", str(tmp_path / "o.mat")]) == 1
    assert "the capture lists no [[photo]]" in capsys.readouterr().err


def test_unknown_fit_parameter_is_a_usage_error(tmp_path):
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path), "--out", "x.mat", "--fit", "base_color,shininess"])
    assert exc.value.code == 2


PHOTOMETRIC_STEREO = """
[sample]
shape = "sphere"
radius = 1.0

[camera]
type = "orthographic"
position = [0.0, 0.0, 5.0]
up = [0.0, 1.0, 0.0]
half_width = 1.1
width = 40
height = 40
"""


@pytest.mark.slow
def test_photometric_stereo_set_fits_jointly(tmp_path, variant):
    # Six linear 16-bit PNGs, each lit by one calibrated directional light.
    text = PHOTOMETRIC_STEREO
    for i in range(6):
        a = 2 * np.pi * i / 6
        d = [float(-0.6 * np.cos(a)), float(-0.6 * np.sin(a)), -0.8]
        text += f'\n[[photo]]\nfile = "light_{i}.png"\nencoding = "linear"\n'
        text += f"[[photo.light]]\ntype = \"directional\"\ndirection = {d}\nirradiance = [2.0, 2.0, 2.0]\n"
    capture = tmp_path / "ps"
    capture.mkdir()
    (capture / "capture.toml").write_text(text)
    (capture / "truth.mat").write_text("dif 0.3 0.5 0.7\nmetallic 0\nroughness 0.35\n")
    assert main(["render", str(capture / "truth.mat"), "--capture", str(capture), "--out", f"{capture}/", "--spp", "256"]) == 0
    assert sorted(p.name for p in capture.glob("*.png")) == [f"light_{i}.png" for i in range(6)]
    report, _ = fit(capture, tmp_path, "--fit", "base_color,metallic,roughness")
    assert report["material"]["base_color"] == pytest.approx([0.3, 0.5, 0.7], abs=0.02)
    assert report["material"]["roughness"] == pytest.approx(0.35, abs=0.03)
    assert report["material"]["metallic"] == pytest.approx(0.0, abs=0.02)


def test_time_limit_keeps_the_best_so_far(lacquer, tmp_path):
    mat, out = tmp_path / "fit.mat", tmp_path / "fit.json"
    code = main([str(lacquer[0]), "--out", str(mat), "--report", str(out), "--quiet", "--time-limit", "0.5"])
    report = json.loads(out.read_text())
    # Stopped before its local solve, a fit does not claim success (exit 3).
    unrefined = any("before the local solve" in note for note in report["verdict"]["notes"])
    assert code == (3 if unrefined else 0)
    if report["stop_reason"] != "time limit":
        # A fast machine (CI's) can finish the whole fit inside the limit;
        # then it must have converged, and before the limit (plus one step:
        # the stall test runs before the clock test).
        solve_end = max(e["time_s"] for e in report["trace"] if e["phase"] != "final")
        assert report["stop_reason"].startswith("converged")
        assert solve_end < 0.5 + 0.1
    # Issue 7 allows 1 s over (the final every-pixel check runs after the
    # limit): 0.6-0.7 s here on 2 idle cores, 2.5 s with two other fits
    # running; 3 s leaves room for a busy machine (a limit ignored fails the
    # stop reason or the solve's end above).
    assert report["time_s"] < 0.5 + 3.0
    assert main(["check", str(mat)]) == 0


def test_aspect_mismatch_is_an_input_error(lacquer, tmp_path, capsys):
    capture = tmp_path / "c"
    capture.mkdir()
    text = (lacquer[0] / "capture.toml").read_text().replace("height = 64", "height = 48")
    (capture / "capture.toml").write_text(text)
    (capture / "front.exr").write_bytes((lacquer[0] / "front.exr").read_bytes())
    assert main([str(capture), "--out", str(tmp_path / "o.mat"), "--quiet"]) == 1
    assert "front.exr:1:1: error: photo is 64 x 64 px but the camera is 64 x 48" in capsys.readouterr().err


def test_convert_refits_an_omats1_material(tmp_path, variant):
    old = tmp_path / "old"
    old.mkdir()
    (old / "felt.mat").write_text("dif 0.6 0.3 0.2\nshi 30\n")  # no specular: a matte OMATS1 material
    report = tmp_path / "convert.json"
    assert main(["convert", str(old), "--out-dir", str(tmp_path / "new"), "--report", str(report), "--quiet"]) == 0
    [entry] = json.loads(report.read_text())["materials"]
    assert entry["method"] == "rendered as OMATS1 and refitted"
    m = read_material(tmp_path / "new" / "felt.mat")
    assert m.shininess == 30.0  # the OMATS1 keys stay for older applications
    # OMATS2 always reflects F0 = 0.04 where a Lambert surface reflects nothing
    # specular; the refit trades a little metal for it, and stays rough.
    assert m.metallic < 0.2 and m.roughness > 0.8
    # Compared linear: the F0 = 0.04 reflection takes a little from every
    # channel's diffuse, which the sRGB curve magnifies in the dark blue.
    from omats_fit.common.color import srgb_to_linear

    assert srgb_to_linear(np.array(m.base_color)) == pytest.approx(srgb_to_linear(np.array([0.6, 0.3, 0.2])), abs=0.02)
    assert entry["loss"] <= entry["analytic_loss"] * 1.05  # at least as good as the analytic baseline


def test_convert_refuses_to_overwrite_its_input(tmp_path, capsys):
    (tmp_path / "a.mat").write_text("dif 1 1 1\n")
    assert main(["convert", str(tmp_path / "a.mat"), "--out-dir", str(tmp_path), "--quiet"]) == 2
    assert f"the conversion of {tmp_path / 'a.mat'} would overwrite the input" in capsys.readouterr().err
    assert (tmp_path / "a.mat").read_text() == "dif 1 1 1\n"


def test_illuminant_is_recognised_and_fitted(tmp_path, variant):
    text = RIG.format(size=32, photo_extra="").split("[[light]]")[0] + '[[photo]]\nfile = "front.exr"\n'
    capture = tmp_path / "lamp"
    capture.mkdir()
    (capture / "capture.toml").write_text(text)
    (capture / "truth.mat").write_text("type illuminant\nemission 1 0.9 0.7\nluminance 300\n")
    assert main(["render", str(capture / "truth.mat"), "--capture", str(capture), "--out", str(capture / "front.exr")]) == 0
    report, mat = fit(capture, tmp_path)  # no --type: an unlit sample that is seen must emit
    assert report["material_type"] == "illuminant"
    assert report["material"]["luminance"] == pytest.approx(300, rel=1e-3)
    assert report["material"]["emissive_color"] == pytest.approx([1.0, 0.9, 0.7], abs=1e-3)
    assert read_material(mat).material_type == "illuminant"


def test_common_fit_needs_a_light(tmp_path, capsys, variant):
    text = RIG.format(size=32, photo_extra="").split("[[light]]")[0] + '[[photo]]\nfile = "front.exr"\n'
    (tmp_path / "capture.toml").write_text(text)
    from omats_fit.capture.photos import write_image

    write_image(tmp_path / "front.exr", np.full((32, 32, 3), 0.5, np.float32))
    assert main([str(tmp_path), "--out", str(tmp_path / "o.mat"), "--type", "common", "--quiet"]) == 1
    assert "the capture has no light" in capsys.readouterr().err


def test_a_thin_coat_is_kept(tmp_path, variant):
    capture = make_capture(tmp_path / "c", "dif 0.3 0.5 0.2\nmetallic 0\nroughness 0.6\nclearcoat 0.25\nclearcoat_roughness 0.1\n")
    report, _ = fit(capture, tmp_path)
    assert "clearcoat" in report["fitted"]
    assert report["material"]["clearcoat"] == pytest.approx(0.25, abs=0.05)
    assert report["material"]["metallic"] == pytest.approx(0.0, abs=0.02)


def test_outputs_go_into_new_folders(lacquer, tmp_path):
    out = tmp_path / "new" / "deeper" / "x.mat"
    report = tmp_path / "reports" / "x.json"
    assert main([str(lacquer[0]), "--out", str(out), "--report", str(report), "--quiet"]) == 0
    assert out.is_file() and report.is_file() and (report.parent / "x_loss.png").is_file()


def test_a_time_limit_of_zero_says_the_result_is_unrefined(lacquer, tmp_path):
    """No local solve: the grid search's point is written, the verdict says
    so, and the command does not claim success."""
    out, report = tmp_path / "x.mat", tmp_path / "x.json"
    assert main([str(lacquer[0]), "--out", str(out), "--report", str(report), "--quiet", "--time-limit", "0"]) == 3
    data = json.loads(report.read_text())
    assert any("before the local solve" in note for note in data["verdict"]["notes"])
    assert out.is_file()
    # A grid point is no least-squares optimum: no Gauss-Newton uncertainty is claimed for it.
    assert data["fitted"] and all(data["uncertainty"][name] is None for name in data["fitted"])
    assert set(data["verdict"]["parameters"].values()) <= {"unconstrained", "ambiguous"}


def test_black_sample_is_an_input_error(tmp_path, capsys, variant):
    (tmp_path / "capture.toml").write_text(RIG.format(size=32, photo_extra=""))
    from omats_fit.capture.photos import write_image

    image = np.zeros((32, 32, 3), np.float32)
    image[0, 0] = 1.0  # a corner of background light, the sample itself black
    write_image(tmp_path / "front.exr", image)
    assert main([str(tmp_path), "--out", str(tmp_path / "o.mat"), "--quiet"]) == 1
    assert "the sample is black in this photo" in capsys.readouterr().err


def test_black_dielectric_is_not_taken_for_a_dark_metal(tmp_path, variant):
    # A black dielectric's BRDF equals a metal's of base colour F0 = 0.04: the
    # fit must settle on the dielectric, whose OMATS1 keys render right.
    capture = make_capture(tmp_path / "c", "dif 0 0 0\nmetallic 0\nroughness 0.2\n")
    report, _ = fit(capture, tmp_path, "--fit", "base_color,metallic,roughness")
    assert report["material"]["metallic"] < 0.05
    assert max(report["material"]["base_color"]) < 0.05
    assert report["material"]["roughness"] == pytest.approx(0.2, abs=0.02)


def test_a_held_lobe_weight_is_written(tmp_path, variant):
    """--fit clearcoat_roughness holds the coat's weight: the written file
    carries it, so it renders as the fit did."""
    capture = make_capture(tmp_path / "c", "dif 0.5 0.2 0.1\nmetallic 0\nroughness 0.4\nclearcoat 0.5\nclearcoat_roughness 0.2\n", size=32)
    report, mat = fit(capture, tmp_path, "--fit", "base_color,metallic,roughness,clearcoat_roughness")
    m = read_material(mat)
    assert report["fitted"] == ["base_color", "metallic", "roughness", "clearcoat_roughness"]
    assert m.clearcoat == pytest.approx(0.5) and m.clearcoat_roughness == pytest.approx(0.2, abs=0.03)


def test_a_held_sheen_is_written(tmp_path, variant):
    """--fit base_color,sheen_roughness holds the sheen's weight and colour:
    both are written (they once were not), at the values the fit rendered."""
    from omats_fit.fitting.types import LOBE_START

    capture = make_capture(tmp_path / "c", "dif 0.3 0.1 0.4\nmetallic 0\nroughness 0.5\nsheen 0.5\nsheen_color 1 1 1\nsheen_roughness 0.3\n", size=32)
    report, mat = fit(capture, tmp_path, "--fit", "base_color,sheen_roughness")
    m = read_material(mat)
    assert report["fitted"] == ["base_color", "sheen_roughness"]
    assert m.sheen == pytest.approx(LOBE_START["sheen"]["sheen"]) and m.sheen_color is not None
    assert list(m.sheen_color) == pytest.approx(report["material"]["sheen_color"], abs=1e-4)
    assert (m.metallic, m.roughness) == (0.0, 0.5)  # held, and written: the spec has no default for them


def test_the_renderer_follows_the_sample(variant):
    from omats_fit.forward.rig import Sample
    from omats_fit.fitting.types import FitOptions
    from omats_fit.fitting.phases import choose_renderer

    assert choose_renderer(Sample(), FitOptions())[0] == "deferred"
    assert choose_renderer(Sample(shape="mesh", interreflection=True), FitOptions())[0] == "path"
    assert choose_renderer(Sample(), FitOptions(renderer="path"))[0] == "path"


def test_traded_parameters_are_found():
    """Columns that are (nearly) proportional: the photos fix their combination."""
    from omats_fit.fitting.verdict import traded_pairs

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=200), rng.normal(size=200)
    J = np.column_stack([a, b, 2.0 * a + 1e-4 * rng.normal(size=200)])
    pairs = traded_pairs(J, ["metallic", "roughness", "exposure_gain"])
    assert [(x, y) for x, y, _ in pairs] == [("metallic", "exposure_gain")]
    assert traded_pairs(np.column_stack([a, b]), ["metallic", "roughness"]) == []


def test_a_parameter_known_less_well_than_stated_is_unconstrained():
    """``constrained`` promises the stated accuracy: a clearcoat of sigma 0.045
    (95 % interval +-0.09, the round trips' one silent miss) is not that,
    though a standard error under 0.1 once passed; a colour's worst channel decides."""
    from omats_fit.fitting.verdict import PRECISION, parameter_status

    assert PRECISION["clearcoat"] == 0.05
    assert parameter_status("clearcoat", 0.79, 0.045, set()) == "unconstrained"
    assert parameter_status("clearcoat", 0.79, 0.02, set()) == "constrained"
    assert parameter_status("roughness", 0.5, 0.016, set()) == "unconstrained"
    assert parameter_status("base_color", [0.5, 0.5, 0.5], [0.001, 0.011, 0.001], set()) == "unconstrained"
    assert parameter_status("base_color", [0.5, 0.5, 0.005], [0.001, 0.002, 0.001], set()) == "at_bound"
    assert parameter_status("sheen_roughness", 0.5, 0.09, set()) == "constrained"  # no stated accuracy: sigma 0.1
    assert parameter_status("sheen_roughness", 0.5, None, set()) == "unconstrained"
    assert parameter_status("roughness", 0.5, 0.001, {"roughness"}) == "ambiguous"


def test_the_public_api_imports_before_a_variant_is_set():
    """Importing the fit must not touch Mitsuba's variant-dependent classes
    (``mi.BSDF``): a library user sets the variant later, or never."""
    import subprocess
    import sys

    code = "import omats_fit, forward.deferred; omats_fit.fit_capture; omats_fit.FitOptions()"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_the_written_material_renders_as_the_fit_did(tmp_path, variant):
    """The report's render of the fit is the written .mat's: nothing the fit
    solved with is missing from the file, from the search to the sRGB
    colours. (A coat the search left out once stayed in the solve, unwritten:
    test_search.py holds that case; this one checks the whole path.)"""
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.fitting.common_fit import fit_capture
    from omats_fit.mat.writer import write_material
    from omats_fit.capture.photos import read_photo
    from benchmarks.roundtrip_harness import write_captures

    truth = {"base_color": (0.6, 0.3, 0.2), "metallic": 0.0, "roughness": 0.0}
    capture = write_captures(tmp_path / "c", truth, "envmap", ("exr",), spp=64, size=48)["exr"]
    result, targets = fit_capture(load_capture(capture), resolution=48)
    write_material(tmp_path / "fit.mat", result.material)
    args = ["render", str(tmp_path / "fit.mat"), "--capture", str(capture), "--out", str(tmp_path / "r.exr"),
            "--renderer", "deferred", "--spp", "4"]
    assert main(args) == 0
    written = read_photo(tmp_path / "r.exr").rgb
    if targets[0].view.crop is not None:  # the fit renders the photo's window around the sample
        x, y, w, h = targets[0].view.crop
        written = written[y : y + h, x : x + w]
    inside = targets[0].weight > 0
    ratio = written[inside].sum(axis=0) / result.renders[0][inside].sum(axis=0)
    np.testing.assert_allclose(ratio, 1.0, atol=0.02)  # the two quadratures' directions differ, not the material


@pytest.mark.parametrize("solve_pixels, note", [
    (50_000, "the time limit left no time for the final check's finer quadrature"),  # the solve had every pixel
    (500, "the time limit left no time to check every pixel: the loss, the verdict and the pictures are of the"),
])
def test_a_time_limit_too_short_for_the_every_pixel_check_says_what_was_checked(tmp_path, variant, monkeypatch, solve_pixels, note):
    """Under an environment the final check builds a renderer of every pixel
    at a finer quadrature (for 48 photos of 176 px such a build alone took
    1 s, past a 2 s limit). When the limit leaves less time than it is
    foreseen to take, the fit reports on what it used instead, and says so."""
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.fitting import common_fit as _fit
    from omats_fit.fitting.state import _Run
    from omats_fit.fitting.types import FitOptions
    from benchmarks.roundtrip_harness import write_captures

    truth = {"base_color": (0.6, 0.3, 0.2), "metallic": 0.0, "roughness": 0.3}
    capture = load_capture(write_captures(tmp_path / "c", truth, "envmap", ("exr",), spp=64, size=48)["exr"])
    original, built = _fit.make_renderer, []

    def counted(*args, **kwargs):
        built.append(args)
        return original(*args, **kwargs)

    monkeypatch.setattr(_fit, "make_renderer", counted)
    monkeypatch.setattr(_Run, "build_estimate", lambda self, targets, subpixels, samples: 1e6)
    monkeypatch.setattr(_fit, "SOLVE_PIXELS", solve_pixels)
    result, targets = _fit.fit_capture(capture, FitOptions(time_limit=600.0), resolution=48)
    notes = result.verdict["notes"]
    assert any(n.startswith(note) for n in notes), notes
    # The pictures and the verdict compare the pixels the fit used, no others.
    checked, every = (sum(int((t.weight > 0).sum()) for t in ts) for ts in (result.checked, targets))
    assert (checked < every) == (solve_pixels < every) and checked > 0
    assert any("uncertainties leave out the shading's own error" in n for n in notes), notes
    assert len(built) == 2  # the search's and the solve's renderers: neither the every-pixel one nor the finer one
    assert np.isfinite(result.final_loss) and result.verdict["status"] in ("ok", "poor_fit")


@pytest.mark.parametrize("scale, emissive, size", [(1.0, False, 64), (0.8, False, 64), (1.2, True, 64), (1.0, False, 96), (1.2, True, 96)])
def test_the_illuminant_test_reads_the_albedo(tmp_path, variant, scale, emissive, size):
    """A white rough dielectric path-traced (albedo 1) reflects; 20 % brighter
    than any reflector can be, it emits. The test shades with deferred
    shading, so this also holds it to the path tracer's brightness. At 96 px
    it compares the search's subset of the pixels (3,000 of about 4,000)."""
    from omats_fit.fitting.budget import SEARCH_PIXELS
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.fitting.illuminant_fit import looks_emissive
    from omats_fit.capture.targets import photo_targets

    capture = make_capture(tmp_path / "c", "type common\ndif 1 1 1\nmetallic 0\nroughness 1\n", scale=scale, size=size)
    assert (sum(int((t.weight > 0).sum()) for t in photo_targets(load_capture(capture))) > SEARCH_PIXELS) == (size == 96)
    loaded = load_capture(capture)
    assert looks_emissive(loaded.sample, photo_targets(loaded)) is emissive


def test_the_silhouette_is_eroded_as_scikit_image_erodes_it():
    """One pixel off the silhouette's edge, none off the photo's border (a
    plane can fill the photo), on random masks: scikit-image's erosion with
    disk(1) is the reference."""
    from skimage.morphology import disk, erosion

    from omats_fit.capture.targets import eroded

    rng = np.random.default_rng(0)
    for k in range(100):
        inside = rng.random((23, 31)) > rng.uniform(0.05, 0.6)
        inside[:, : 5 * (k % 2)] = True  # touching the border
        np.testing.assert_array_equal(eroded(inside), erosion(inside, disk(1)))
    full = np.ones((5, 6), bool)
    assert eroded(full).all()
    full[2, 3] = False
    assert eroded(full).sum() == full.size - 5


def test_fits_and_conversions_solve_with_one_blas_thread(lacquer, monkeypatch):
    """OpenBLAS's idle threads spin after each call and took the cores from
    the Dr.Jit kernels between solver steps: every solve of a fit and of a
    conversion must run with one BLAS thread."""
    import threading

    import threadpoolctl

    from omats_fit.fitting import phases, solve as _solve
    from omats_fit.fitting.common_fit import fit_capture
    from omats_fit.fitting.types import FitOptions
    from omats_fit.conversion import refit as _refit
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.mat.matfile import parse_material

    seen, real = [], _solve.solve

    def spying(*args, **kwargs):
        # Not the compile thread's warm-up solve (a linear toy, before the fit;
        # run only where this process has not loaded the step yet).
        if threading.current_thread().name != "omats-fit compile":
            seen.append({i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"})
        return real(*args, **kwargs)

    monkeypatch.setattr(phases, "solve", spying)
    monkeypatch.setattr(_solve, "solve", spying)  # refine imports it when it runs
    fit_capture(load_capture(lacquer[0]), FitOptions(fit=("base_color", "roughness")))
    fits = len(seen)
    _refit.convert_material(parse_material("dif 0.5 0.4 0.3\nspe 0.2 0.2 0.2\nshi 20\n").material)
    assert fits and len(seen) > fits and all(s == {1} for s in seen)


@pytest.mark.parametrize(
    "screened, confirmed, kept",
    [(0.5, None, True), (0.001, None, False), (0.03, 0.01, False), (0.01, 0.03, True)],
)
def test_the_lobe_test_is_confirmed_on_the_solves_pixels_only_near_its_threshold(monkeypatch, screened, confirmed, kept):
    """select_lobes decides on the search's pixels, and only an increase
    within CONFIRM of LOBE_GAIN is measured again on the solve's, whose
    answer then decides; a lobe that goes is solved on with the solve's pixels."""
    from dataclasses import replace

    from omats_fit.fitting import phases
    from omats_fit.fitting.state import Solution, _Run
    from omats_fit.fitting.types import FitOptions

    screen, run = (_Run(None, [], FitOptions(), None) for _ in range(2))
    measured, solved = [], []

    def increase_without(where, trial, loss, rest, phase):  # trial: the start without the lobe (its weight 0)
        measured.append(where)
        assert trial.values["clearcoat"] == 0.0
        without = replace(trial, free=rest)
        return (screened if where is screen else confirmed), without

    def solve_from(where, phase, values, gain, free, max_steps, offset=None):
        solved.append(where)
        return Solution(values, gain, tuple(free), 1.0)

    monkeypatch.setattr(phases, "_increase_without", increase_without)
    monkeypatch.setattr(phases, "solve_from", solve_from)
    monkeypatch.setattr(_Run, "loss_at", lambda self, solution: 1.0)
    solution = Solution({"clearcoat": 0.5, "clearcoat_roughness": 0.1, "roughness": 0.3}, 1.0,
                             ("roughness", "clearcoat", "clearcoat_roughness"), 1.0, 5, "converged")
    answer, left_out = phases.select_lobes(run, solution, ["clearcoat"], screen)
    assert measured == ([screen] if confirmed is None else [screen, run])
    assert ("clearcoat" in answer.free) is kept and ("clearcoat" not in left_out) is kept
    assert solved == ([] if kept else [run])
