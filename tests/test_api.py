"""The public API does what the command line does (issue 22): ``fit``,
``render_capture`` and ``convert`` give the command's answers."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import omats_fit
from omats_fit import Fitted, fit, load_capture, read_material, render_capture
from omats_fit.cli import main

from test_fit import make_capture

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_the_package_exports_the_commands():
    for name in ("fit", "render_capture", "iter_renders", "convert", "load_capture", "Fitted", "write_material"):
        assert name in omats_fit.__all__ and callable(getattr(omats_fit, name))


def test_fit_gives_the_commands_material_verdict_and_omats1_keys(tmp_path, variant):
    capture = make_capture(tmp_path / "c", "dif 0.6 0.3 0.2\nmetallic 0\nroughness 0.4\n")
    fitted = fit(capture)
    assert isinstance(fitted, Fitted) and fitted.kind == "common"
    assert fitted.verdict["status"] in ("ok", "underdetermined")
    assert fitted.material.specular_color is not None and fitted.material.shininess is not None  # OMATS1 keys derived
    out, report = tmp_path / "cli.mat", tmp_path / "cli.json"
    assert main([str(capture), "--out", str(out), "--report", str(report), "--quiet"]) == 0
    by_command = json.loads(report.read_text())
    assert by_command["verdict"]["status"] == fitted.verdict["status"]
    for name in ("metallic", "roughness"):  # the same fit: deterministic
        assert fitted.result.values[name] == pytest.approx(by_command["material"][name], abs=1e-6)
    assert read_material(out).roughness == pytest.approx(fitted.material.roughness, abs=1e-3)


def test_fit_capture_works_in_a_fresh_process():
    """The lower-level ``fit_capture`` chooses the default Mitsuba variant
    itself, as ``fit`` does (it failed with "Cannot access
    'ScalarTransform4f' before setting a variant")."""
    code = ("import omats_fit, sys; result, _ = omats_fit.fit_capture(omats_fit.load_capture(sys.argv[1]));"
            "print(result.verdict['status'])")
    run = subprocess.run([sys.executable, "-c", code, str(EXAMPLES / "red_lacquer")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split()[-1] in ("ok", "underdetermined")


def test_fit_infers_an_illuminant_and_says_the_capture_may_be_wrong(tmp_path, variant):
    capture = make_capture(tmp_path / "c", "dif 0.9 0.85 0.8\nmetallic 0\nroughness 0.3\n", scale=3.0)
    fitted = fit(load_capture(capture))
    assert fitted.kind == "illuminant" and fitted.verdict["status"] == "poor_fit"


def test_render_capture_draws_what_the_render_command_writes(tmp_path, variant):
    from omats_fit.capture.photos import read_photo

    truth = EXAMPLES / "red_lacquer" / "truth.mat"
    out = tmp_path / "front.exr"
    assert main(["render", str(truth), "--capture", str(EXAMPLES / "red_lacquer"), "--out", str(out), "--spp", "4"]) == 0
    (image,) = render_capture(truth, EXAMPLES / "red_lacquer", spp=4)
    assert image.dtype == np.float32
    np.testing.assert_allclose(image, read_photo(out).rgb, rtol=1e-3, atol=1e-4)


def test_convert_converts_one_material_as_the_command_does(tmp_path):
    result = omats_fit.convert(EXAMPLES / "omats1_corpus" / "gold.mat", tmp_path / "new", workers=1)
    assert result.summary["converted"] == 1 and not result.failed
    converted = read_material(tmp_path / "new" / "gold.mat")
    assert converted.metallic is not None
