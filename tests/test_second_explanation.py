"""Model selection on photos omats-fit did not render (issue 20): before a
lobe is left out or written, the other explanation of the same highlight is
tried (a coat over a rougher base for one lobe in between; the base's own
specular at a coat's width for a coat)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from omats_fit.cli import main
from omats_fit.fitting.lobe_choice import other_level
from omats_fit.fitting.state import Solution
from omats_fit.fitting.verdict import ADVICE

DATA = Path(__file__).parent / "data"


def _fit(capture: Path, tmp_path: Path) -> tuple[int, dict]:
    report = tmp_path / "fit.json"
    code = main([str(capture), "--out", str(tmp_path / "fit.mat"), "--report", str(report), "--quiet"])
    return code, json.loads(report.read_text())


def test_a_coat_over_a_rougher_base_is_not_called_one_lobe_in_between(tmp_path, variant):
    """Cycles' satin lacquer (coat 0.6 of roughness 0.35 over a base of 0.7),
    8-bit: no grid point with a coat gained over one lobe of roughness 0.4,
    the coat was screened out and the verdict was ``ok`` with roughness 0.40
    constrained. Solved locally, a coat at that lobe's width over a rougher
    base finds the truth's coat and base; the photos (within the model's
    error) do not choose between them, and the verdict says so."""
    code, report = _fit(DATA / "cycles_satin_lacquer", tmp_path)
    v = report["verdict"]
    assert code == 0 and v["status"] == "underdetermined", v
    assert v["parameters"]["roughness"] == "ambiguous"
    assert v["undetermined"]["clearcoat"] == ADVICE["clearcoat"]
    note = next(n for n in v["notes"] if n.startswith("roughness: "))
    # "roughness: 0.651 with the clearcoat, 0.405 without it, ..." or "0.405 without a coat, 0.651 under a coat ..."
    base_under_coat = float(re.search(r"(\d\.\d+) (?:with the clearcoat|under a coat)", note).group(1))
    assert base_under_coat == pytest.approx(0.7, abs=0.07), note


def test_a_coat_that_is_the_bases_own_specular_is_not_written(tmp_path, variant):
    """Cycles' black gloss plastic (a dielectric of roughness 0.1, no coat),
    linear, three points: written as a 0.72 metal under a coat of 0.56 (the
    refit without the coat started from the base it had and ended at 11
    times the loss). From the coat off and the base at the coat's width, as
    a dielectric, it is the truth."""
    code, report = _fit(DATA / "cycles_black_gloss", tmp_path)
    m = report["material"]
    assert code == 0 and "clearcoat" not in m, m
    assert m["metallic"] == 0.0 and m["roughness"] == pytest.approx(0.1, abs=0.02)
    assert report["left_out"]["clearcoat"].startswith("the base's own specular at the coat's width fits as well")
    assert report["verdict"]["undetermined"]["clearcoat"] == ADVICE["clearcoat"]


def test_a_metallic_at_a_level_the_photos_do_not_fix_makes_what_the_other_level_moves_ambiguous(monkeypatch):
    """A metallic at 1, unconstrained: the fit held at 0 (here a stub) fits
    alike and puts the base colour elsewhere, so the base colour is not
    fixed either (Cycles' grey felt: metallic 1 unconstrained, base colour
    0.58 off called constrained). Where the other level fits clearly worse,
    or metallic is fixed, nothing moves."""
    import omats_fit.fitting.lobe_choice as lobe_choice
    import omats_fit.fitting.phases as phases
    from omats_fit.fitting.search import Candidate
    from omats_fit.fitting.state import _Run
    from omats_fit.fitting.types import FitOptions

    run = _Run(None, [], FitOptions(), None)
    free = ("base_color", "metallic", "roughness")
    metal = Solution({"base_color": (0.7, 0.7, 0.7), "metallic": 1.0, "roughness": 1.0}, 1.0, free, 1e-3)
    dielectric = {"base_color": (0.12, 0.12, 0.12), "metallic": 0.0, "roughness": 1.0}
    monkeypatch.setattr(lobe_choice, "_projected", lambda run, values, gain: Candidate(values, gain, 2e-3))
    for module in (phases, lobe_choice):  # fit_alike reads it in phases
        monkeypatch.setattr(module, "model_error_loss", lambda run: 1e-4)

    def solved(loss):
        return lambda run, phase, values, gain, free, *a, **k: Solution({**values, **dielectric}, gain, free, loss)

    def result(status):
        return type("R", (), {"verdict": {"parameters": {"metallic": status}}})()

    monkeypatch.setattr(lobe_choice, "solve_from", solved(1.01e-3))
    held, moved = other_level(run, metal, result("unconstrained"))
    assert held.values["metallic"] == 0.0 and held.free == free
    assert set(moved) == {"base_color", "metallic"} and "as metallic 1" in moved["base_color"]
    assert other_level(run, metal, result("at_bound")) == (None, {})  # fixed at its level
    monkeypatch.setattr(lobe_choice, "solve_from", solved(1.5e-3))
    assert other_level(run, metal, result("unconstrained")) == (None, {})  # the other level fits clearly worse


def test_where_metal_and_dielectric_fit_alike_the_dielectric_is_written(monkeypatch):
    """Alike, the two kinds leave the photos' choice open; the dielectric is
    written (as where the grid's two kinds fit alike), its moved parameters
    ambiguous, unless it alone does not explain the photos."""
    import omats_fit.fitting.lobe_choice as lobe_choice
    import omats_fit.fitting.phases as phases
    from omats_fit.fitting.search import Candidate
    from omats_fit.fitting.state import _Run
    from omats_fit.fitting.types import FitOptions

    run = _Run(None, [], FitOptions(), None)
    free = ("base_color", "metallic", "roughness")
    metal = Solution({"base_color": (0.7, 0.7, 0.7), "metallic": 1.0, "roughness": 1.0}, 1.0, free, 1e-3)
    monkeypatch.setattr(lobe_choice, "_projected", lambda run, values, gain: Candidate(values, gain, 2e-3))
    for module in (phases, lobe_choice):
        monkeypatch.setattr(module, "model_error_loss", lambda run: 1e-4)
    monkeypatch.setattr(lobe_choice, "solve_from", lambda run, phase, values, gain, free, *a, **k: Solution(
        {**values, "base_color": (0.12, 0.12, 0.12), "metallic": 0.0}, gain, free, 1.01e-3))

    def result(status, metallic="unconstrained"):
        return type("R", (), {"verdict": {"status": status, "parameters": {"metallic": metallic}}, "left_out": {}})()

    def refinish(status):
        return lambda s, left_out, unshown: result(status, "ambiguous" if "metallic" in unshown else "constrained")

    chosen, finished, unshown = lobe_choice.dielectric_where_alike(run, metal, result("ok"), refinish("underdetermined"), {})
    assert chosen.values["metallic"] == 0.0 and set(unshown) == {"base_color", "metallic"}
    assert finished.verdict["parameters"]["metallic"] == "ambiguous"
    chosen, finished, unshown = lobe_choice.dielectric_where_alike(run, metal, result("ok"), refinish("poor_fit"), {})
    assert chosen is metal and set(unshown) == {"base_color", "metallic"}  # kept, and its moved parameters flagged


def test_a_metal_of_a_colour_no_metal_has_is_met_by_the_dielectric(tmp_path, variant):
    """Cycles' blue satin (a dielectric of roughness 0.7 with a blue sheen),
    8-bit, three points: the screen found no gain in a white sheen, and the
    fit was a metal of base colour (0.29, 0.33, 0.68) sRGB under a coat,
    ``poor_fit`` at 7.2 % RMS: a blue no metal reflects. The dielectric, with
    sheen, is the truth and explains the photo."""
    from omats_fit.common.color import srgb_to_linear
    from omats_fit.fitting.lobe_choice import is_metal_color

    assert not is_metal_color(srgb_to_linear((0.29, 0.33, 0.68)))
    assert is_metal_color(srgb_to_linear((1.0, 0.86, 0.57)))  # gold
    assert not is_metal_color((0.04, 0.04, 0.04))  # a black dielectric's specular
    assert not is_metal_color(srgb_to_linear((0.55, 0.55, 0.92)))  # blue: no metal reflects more blue than red
    assert is_metal_color(srgb_to_linear((0.86, 0.93, 0.94)))  # zinc, the bluest metal
    code, report = _fit(DATA / "cycles_blue_satin", tmp_path)
    m, v = report["material"], report["verdict"]
    assert code == 0 and v["status"] != "poor_fit", v
    assert m["metallic"] == 0.0 and "clearcoat" not in m and m.get("sheen", 0.0) > 0.15, m
    truth = srgb_to_linear((0.1, 0.15, 0.45))
    assert max(abs(a - b) for a, b in zip(srgb_to_linear(m["base_color"]), truth)) < 0.05, m
    assert m["roughness"] == pytest.approx(0.7, abs=0.07)


def test_a_coat_left_out_for_model_error_meets_a_coat_over_a_rougher_base(tmp_path, variant):
    """Cycles' coated fabric (a coat of 0.5, roughness 0.1, over a blue
    dielectric of roughness 0.8 with sheen), 8-bit, three points: the main
    solve found a coat of 0.6 over a base as sharp (0.08), the lobe test
    left that coat out for model error, and the sharp base was written and
    called constrained (a silent miss of 0.72). Once the coat goes, the
    coat over a rougher base is tried; it fits better, but a coat that may
    fit only model error is not written again: the base's roughness is
    ``ambiguous``, with both values."""
    code, report = _fit(DATA / "cycles_coated_fabric", tmp_path)
    m, v = report["material"], report["verdict"]
    assert code == 0 and v["status"] != "poor_fit", v
    if "clearcoat" in m:  # found: the truth's coat and base
        assert m["clearcoat"] == pytest.approx(0.5, abs=0.15) and m["roughness"] == pytest.approx(0.8, abs=0.07), m
    else:  # or written without, and then the base's roughness is not called fixed
        assert v["parameters"]["roughness"] == "ambiguous", v


def test_a_coat_that_holding_metallic_shrank_meets_the_lobe_rules_again(tmp_path, variant):
    """Cycles' blue glossy (a dielectric of roughness 0.08, no coat), 8-bit,
    under the sky with a sun: the answer with metallic free was a full coat
    of 0.08 over a half metal of roughness 0.89, whose refit without the coat
    (from the base's 0.89) ended at 50 times the loss, so the coat stayed;
    held at metallic 0 it became a coat of 0.10 over the dielectric's 0.08,
    written unjudged. Judged again (and refitted without it from the base at
    the coat's width), it goes: the truth."""
    code, report = _fit(DATA / "cycles_blue_glossy_sky", tmp_path)
    m, v = report["material"], report["verdict"]
    assert code == 0 and v["status"] != "poor_fit", v
    assert "clearcoat" not in m and m["metallic"] == 0.0, m
    assert m["roughness"] == pytest.approx(0.08, abs=0.02)


def test_a_coat_a_rim_shaped_model_difference_explains_is_not_written(tmp_path, variant):
    """Cycles' blue satin (a dielectric of roughness 0.7 with a blue sheen),
    8-bit, under the sky: a coat of 0.19 of roughness 0.58 over the base
    lowered the loss beyond a 1 % model error, but no more than a
    brightness change toward the rim of free size does (Cycles' microfibre
    sheen is not OMATS2's Charlie: the truth is 18 % RMS off the photo). It
    goes; the photos do not show it absent either."""
    code, report = _fit(DATA / "cycles_blue_satin_sky", tmp_path)
    m, v = report["material"], report["verdict"]
    assert code == 0 and v["status"] == "underdetermined", v
    assert "clearcoat" not in m and m["metallic"] == 0.0 and m.get("sheen", 0.0) > 0.15, m
    assert m["roughness"] == pytest.approx(0.7, abs=0.07)
    assert "clearcoat" in v["undetermined"]
