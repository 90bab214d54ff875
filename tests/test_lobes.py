"""Lobe selection that survives model error (issue 20): a lobe is written only
if the photos need it beyond what the model's own error explains."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from omats_fit.cli import main
from omats_fit.fitting.phases import unneeded_lobes
from omats_fit.fitting.state import Solution
from omats_fit.fitting.verdict import ADVICE

DATA = Path(__file__).parent / "data"

SOLUTION = Solution({"clearcoat": 0.76, "sheen": 0.4}, 1.0, ("clearcoat", "sheen"), loss=1e-4)


def _result(parameters: dict, uncertainty: dict):
    return SimpleNamespace(verdict={"parameters": parameters}, uncertainty=uncertainty)


def test_a_lobe_whose_weight_the_photos_do_not_fix_may_go():
    result = _result({"clearcoat": "unconstrained", "sheen": "constrained"}, {"clearcoat": 0.11, "sheen": 0.01})
    why = unneeded_lobes(result, SOLUTION, {"clearcoat": 1.0, "sheen": 1.0}, allowance=1e-5)
    assert set(why) == {"clearcoat"}  # the sheen pays far beyond the allowance, and its weight is fixed
    assert "do not fix its weight" in why["clearcoat"] and "0.76 +-0.11" in why["clearcoat"]


def test_a_lobe_whose_gain_a_model_error_explains_may_go_though_its_weight_is_fixed():
    result = _result({"clearcoat": "constrained", "sheen": "ambiguous"}, {"clearcoat": 0.01, "sheen": None})
    why = unneeded_lobes(result, SOLUTION, {"clearcoat": 0.5e-5, "sheen": 2e-5}, allowance=1e-5)
    assert set(why) == {"clearcoat", "sheen"}
    assert "lowers the loss by 5.0%" in why["clearcoat"] and "1% model error" in why["clearcoat"]
    assert "ambiguous" in why["sheen"]
    kept = unneeded_lobes(result, SOLUTION, {"clearcoat": 2e-5}, allowance=1e-5)
    assert kept == {}  # fixed, and it pays beyond the model error: a coat the photos need


def test_a_glossy_dielectric_by_another_renderer_gets_no_coat(tmp_path, variant):
    """Blender Cycles' glossy blue dielectric (no coat, roughness 0.08) under
    three point lights, 8-bit: the fit with a full sharp coat over a sharper
    base explained it to 1.2 % RMS, without the coat to 2.8 %, both far
    inside the model's own error; the coat was written (1.0, flagged
    ambiguous). It is left out now, and the verdict says why."""
    report_path = tmp_path / "fit.json"
    code = main([str(DATA / "cycles_blue_glossy"), "--out", str(tmp_path / "fit.mat"), "--report", str(report_path),
                 "--quiet"])
    report = json.loads(report_path.read_text())
    assert code == 0 and report["verdict"]["status"] == "underdetermined"
    assert "clearcoat" not in report["material"] and "clearcoat" not in report["fitted"]
    assert report["material"]["roughness"] == pytest.approx(0.08, abs=0.02)
    assert report["material"]["metallic"] == 0.0
    assert report["left_out"]["clearcoat"].startswith("the photos do not fix its weight")
    assert report["verdict"]["undetermined"]["clearcoat"] == ADVICE["clearcoat"]
    assert any(n.startswith("clearcoat left out: ") for n in report["verdict"]["notes"])
