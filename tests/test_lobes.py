"""Lobe selection that survives model error (issue 20): a lobe is written only
if the photos need it beyond what the model's own error explains."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from omats_fit.cli import main
from omats_fit.fitting.lobe_choice import unneeded_lobes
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
    assert set(why) == {"clearcoat"}  # sheen's weight trades with its colour: judged by its gain alone
    assert "lowers the loss by 5.0%" in why["clearcoat"] and "1% model error" in why["clearcoat"]
    why = unneeded_lobes(result, SOLUTION, {"sheen": 0.5e-5}, allowance=1e-5)
    assert set(why) == {"sheen"} and "model error" in why["sheen"]
    kept = unneeded_lobes(result, SOLUTION, {"clearcoat": 2e-5}, allowance=1e-5)
    assert kept == {}  # fixed, and it pays beyond the model error: a coat the photos need
    unfixed = _result({"clearcoat": "ambiguous"}, {"clearcoat": 0.3})
    assert "ambiguous" in unneeded_lobes(unfixed, SOLUTION, {"clearcoat": 2e-5}, allowance=1e-5)["clearcoat"]


def test_a_glossy_dielectric_by_another_renderer_gets_no_coat(tmp_path, variant):
    """Blender Cycles' glossy blue dielectric (no coat, roughness 0.08) under
    three point lights, 8-bit: the fit with a full sharp coat over a sharper
    base explained it to 1.2 % RMS, without the coat to 2.8 %, both far
    inside the model's own error; the coat was written (1.0, flagged
    ambiguous). It is left out now, and the verdict says why: a coat rougher
    than its base is no layer a material has (lobe_choice.coat_or_sheen)."""
    report_path = tmp_path / "fit.json"
    code = main([str(DATA / "cycles_blue_glossy"), "--out", str(tmp_path / "fit.mat"), "--report", str(report_path),
                 "--quiet"])
    report = json.loads(report_path.read_text())
    assert code == 0 and report["verdict"]["status"] == "underdetermined"
    assert "clearcoat" not in report["material"] and "clearcoat" not in report["fitted"]
    assert report["material"]["roughness"] == pytest.approx(0.08, abs=0.02)
    assert report["material"]["metallic"] == 0.0
    why = report["left_out"]["clearcoat"]
    assert "over a base of" in why and "is no layer a material has" in why
    assert report["verdict"]["undetermined"]["clearcoat"] == ADVICE["clearcoat"]
    assert any(n.startswith("clearcoat left out: ") for n in report["verdict"]["notes"])


def test_the_refit_without_a_lobe_starts_from_the_grids_best_base_without_it(monkeypatch):
    """A sharp coat over a sharper base, the coat taken away, leaves a base
    too sharp and dim; the grid's best point without a coat is a better
    start, where it renders closer (its core, beside the solution's other lobes)."""
    from omats_fit.fitting.phases import start_without
    from omats_fit.fitting.search import Candidate
    from omats_fit.fitting.state import _Run
    from omats_fit.fitting.types import FitOptions

    run = _Run(None, [], FitOptions(), None)
    monkeypatch.setattr(_Run, "loss_at", lambda self, s: 0.5 if s.values["roughness"] == 0.1 else 2.0)
    solution = Solution({"base_color": (0.1, 0.2, 0.7), "metallic": 0.0, "roughness": 0.036, "clearcoat": 1.0,
                         "clearcoat_roughness": 0.08, "sheen": 0.2}, 1.0, ("roughness", "clearcoat", "sheen"), 1e-4)
    plain = Candidate({"base_color": (0.1, 0.2, 0.68), "metallic": 0.0, "roughness": 0.1, "clearcoat": 0.0}, 1.1, 3e-4)
    coated = Candidate({"base_color": (0.1, 0.2, 0.7), "metallic": 0.0, "roughness": 0.02, "clearcoat": 1.0}, 1.0, 2e-4)
    start = start_without(run, solution, "clearcoat", [coated, plain])
    assert start.values["roughness"] == 0.1 and start.values["base_color"] == (0.1, 0.2, 0.68) and start.gain == 1.1
    assert start.values["clearcoat"] == 0.0 and start.values["sheen"] == 0.2  # the other lobe as it was
    monkeypatch.setattr(_Run, "loss_at", lambda self, s: 2.0 if s.values["roughness"] == 0.1 else 0.5)
    assert start_without(run, solution, "clearcoat", [coated, plain]).values["roughness"] == 0.036  # closer: kept


def test_the_solve_also_starts_from_the_best_point_of_other_lobe_shapes():
    """With an unknown gain a coat's weight trades against the gain, and the
    grid's best full coat may lie in another basin than the truth's: the best
    point of each other coat roughness of the same kind, within
    OTHER_KIND_RATIO of the best, starts a solve too (at most OTHER_SHAPES)."""
    from omats_fit.fitting.phases import OTHER_KIND_RATIO, OTHER_SHAPES, other_shapes
    from omats_fit.fitting.search import Candidate

    def point(loss, coat=1.0, coat_roughness=0.2, metallic=0.0):
        return Candidate({"base_color": (0.5, 0.4, 0.3), "metallic": metallic, "roughness": 0.4, "clearcoat": coat,
                          "clearcoat_roughness": coat_roughness}, 0.8, loss)

    candidates = [point(1.0), point(1.2), point(1.5, metallic=1.0, coat_roughness=0.1), point(1.6, 0.3, 0.1),
                  point(2.0, 1.0, 0.1), point(2.5, 1.0, 0.03), point(OTHER_KIND_RATIO + 1, 1.0, 0.5)]
    starts = other_shapes(candidates, ["clearcoat"])
    assert OTHER_SHAPES == 2 and [(s.loss, s.values["clearcoat_roughness"]) for s in starts] == [(1.6, 0.1), (2.5, 0.03)]
    assert starts[0].values["clearcoat"] == pytest.approx(0.3)  # inside its bounds, as every start
    assert other_shapes(candidates, []) == []  # no lobe entered: nothing else to start from


def test_a_fit_without_a_lobe_must_explain_its_highlights_within_the_overall_bound():
    """poor_fit allows a region twice the overall bound (highlights carry
    the model's largest errors); a lobe lives in those highlights, so the fit
    without it must explain them within the overall bound."""
    from omats_fit.fitting.lobe_choice import explained_without
    from omats_fit.fitting.verdict import POOR_FIT_RMS

    def verdict(status, worst, floor=0.003):
        return {"status": status, "noise_floor": floor, "worst": {"relative_rms": worst}}

    assert explained_without(verdict("underdetermined", 0.028))
    assert not explained_without(verdict("underdetermined", POOR_FIT_RMS + 0.005))  # not poor, yet a lobe's region is off
    assert not explained_without(verdict("poor_fit", 0.02))
    assert explained_without(verdict("ok", POOR_FIT_RMS + 0.005, floor=POOR_FIT_RMS))  # within twice a high noise floor
    # With the lobe the highlights were off already: the lobe must have explained a model error's worth of them.
    with_it = verdict("underdetermined", POOR_FIT_RMS + 0.005)
    assert explained_without(verdict("underdetermined", POOR_FIT_RMS + 0.012), with_it)
    assert not explained_without(verdict("underdetermined", POOR_FIT_RMS + 0.02), with_it)
    assert not explained_without(verdict("underdetermined", POOR_FIT_RMS + 0.005), verdict("ok", 0.03))


def test_what_moves_beyond_its_stated_accuracy_without_a_lobe_depends_on_it():
    from omats_fit.fitting.lobe_choice import moved_without

    free = ("base_color", "metallic", "roughness")
    with_coat = Solution({"base_color": (0.8, 0.8, 0.8), "metallic": 0.0, "roughness": 0.70, "clearcoat": 0.5}, 1.0,
                         free + ("clearcoat",), 1e-3)
    without = Solution({"base_color": (0.79, 0.8, 0.8), "metallic": 0.0, "roughness": 0.34}, 1.0, free, 2e-3)
    moved = moved_without(with_coat, without, "clearcoat")
    assert set(moved) == {"roughness"}  # the colours 0.004 apart in sRGB; metallic did not move
    assert moved["roughness"].startswith("0.7 with the clearcoat, 0.34 without it")
    darker = Solution({**without.values, "base_color": (0.7, 0.8, 0.8)}, 1.0, free, 2e-3)
    assert set(moved_without(with_coat, darker, "clearcoat")) == {"base_color", "roughness"}  # 0.046 in sRGB
    near = Solution({**without.values, "roughness": 0.68}, 1.0, free, 2e-3)
    assert moved_without(with_coat, near, "clearcoat") == {}  # 0.02 apart: within roughness's 0.03


def test_the_sheen_is_written_as_its_strength_which_renders_the_same(variant):
    """Sheen's weight and colour multiply in every render (the lobe, and the
    base's albedo scaling by ``sheen * max(sheen_color)``): written as its
    strength, the colour's largest channel 1 and the weight the product, the
    material renders the same (Cycles' black gloss plastic: sheen 0.15 of
    colour 0.056 is a sheen of 0.008)."""
    import numpy as np

    from omats_fit.fitting.phases import canonical_sheen
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import View, omats2_bsdf
    from omats_fit.forward.rig import Camera, Light, Sample

    values = {"base_color": (0.3, 0.1, 0.05), "metallic": 0.0, "roughness": 0.6,
              "sheen": 0.6, "sheen_color": (0.05, 0.4, 0.2), "sheen_roughness": 0.5}
    written = canonical_sheen(values)
    assert written["sheen"] == pytest.approx(0.24) and written["sheen_color"] == pytest.approx((0.125, 1.0, 0.5))
    assert canonical_sheen({**values, "sheen": 0.0}) == {**values, "sheen": 0.0}  # no sheen: as it was
    camera = Camera(type="perspective", position=(0.0, -4.0, 0.6), fov=34.0, width=24, height=24)
    grazing = View(camera, (Light(type="point", position=(4.0, 0.5, 0.6), intensity=(40.0,) * 3),))  # the rim lit
    front = View(camera, (Light(type="point", position=(3.0, -3.0, 3.0), intensity=(20.0,) * 3),))
    halved = {**values, "sheen": 0.3}
    images = [DeferredRenderer(Sample("sphere", radius=1.0), [grazing, front], omats2_bsdf(v), subpixels=1).render()
              for v in (values, written, halved)]
    for a, b, c in zip(*images):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-7)
        assert np.abs(c - a).max() > 0.05 * a.max()  # the sheen shows: half of it renders otherwise


def test_a_lobe_weaker_than_the_stated_accuracy_may_go_whatever_it_gains():
    """A written weight within omats-fit's stated accuracy of 0 says nothing
    omats-fit can state: Cycles' black gloss plastic under a sky came back
    with a sheen of strength 0.009 (0.15 of colour 0.06), gaining more than a
    model error would. Sheen is judged as written, weight times colour."""
    solution = Solution({"clearcoat": 0.76, "sheen": 0.15, "sheen_color": (0.06, 0.06, 0.05)}, 1.0,
                        ("clearcoat", "sheen", "sheen_color"), loss=1e-4)
    result = _result({"clearcoat": "constrained", "sheen": "constrained"}, {"clearcoat": 0.01, "sheen": 0.01})
    why = unneeded_lobes(result, solution, {"clearcoat": 1.0, "sheen": 1.0}, allowance=1e-5)
    assert set(why) == {"sheen"} and "0.009" in why["sheen"] and "stated accuracy" in why["sheen"]
    strong = Solution({**solution.values, "sheen_color": (1.0, 0.9, 0.8)}, 1.0, solution.free, loss=1e-4)
    assert unneeded_lobes(result, strong, {"clearcoat": 1.0, "sheen": 1.0}, allowance=1e-5) == {}


def test_the_refit_without_a_coat_may_start_from_the_base_at_the_coats_width():
    """A full sharp coat over a rough base, taken off, leaves a base whose
    highlight is too wide and dim; the base at the coat's width draws it."""
    from omats_fit.fitting.phases import start_without

    coated = Solution({"base_color": (0.1, 0.2, 0.7), "metallic": 0.0, "roughness": 0.89, "clearcoat": 1.0,
                       "clearcoat_roughness": 0.08}, 1.0, ("base_color", "roughness", "clearcoat", "clearcoat_roughness"),
                      loss=1e-4)
    run = SimpleNamespace(renderer=SimpleNamespace(alpha_floor=0.0), loss_at=lambda s: abs(s.values["roughness"] - 0.08))
    start = start_without(run, coated, "clearcoat")
    assert start.values["clearcoat"] == 0.0 and start.values["roughness"] == 0.08
    far = SimpleNamespace(renderer=run.renderer, loss_at=lambda s: abs(s.values["roughness"] - 0.9))
    assert start_without(far, coated, "clearcoat").values["roughness"] == 0.89  # where the base's own is closer
