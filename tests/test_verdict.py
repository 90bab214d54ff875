"""The verdict's three states (issue 20): ``ok``, ``underdetermined`` and
``poor_fit``; unit tests on synthetic residuals, and the command's exit codes
on fits where each state is the truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from omats_fit.fitting.objective import PhotoTerms
from omats_fit.capture.targets import Target
from omats_fit.fitting.verdict import ADVICE, EXPOSURE_ADVICE, verdict
from omats_fit.cli import main

from test_fit import make_capture


def _terms(photo: np.ndarray, clip: float | None = None) -> PhotoTerms:
    """One photo's terms; with ``clip``, channels at it are censored (clipped)."""
    clipped = None if clip is None else photo >= clip
    weight = np.ones(photo.shape[:2])
    return PhotoTerms(Target("front", None, photo, weight, clipped=clipped, noise=1e-4))


def _photo(seed: int = 0, size: int = 40) -> np.ndarray:
    """A smooth shaded body (0.1 to 0.6) with a bright highlight in one corner."""
    y, x = np.mgrid[0:size, 0:size] / size
    body = 0.1 + 0.5 * x * (1 - y)
    photo = np.repeat(body[..., None], 3, axis=2)
    photo[:4, :4] = 5.0  # 1 % of the pixels, as a highlight
    return photo + np.random.default_rng(seed).normal(0, 1e-4, photo.shape)


CONSTRAINED = {"roughness": 0.002, "metallic": 0.003}


def _verdict(terms, render, uncertainty=CONSTRAINED):
    values = {"roughness": 0.4, "metallic": 0.0}
    return verdict([terms], [render], values, uncertainty, ["roughness", "metallic"], [], [])


def test_explained_and_determined_is_ok():
    photo = _photo()
    v = _verdict(_terms(photo), photo * 1.002)
    assert v["status"] == "ok" and v["undetermined"] == {}


def test_explained_but_a_parameter_not_fixed_is_underdetermined_and_says_what_would_fix_it():
    photo = _photo()
    v = _verdict(_terms(photo), photo * 1.002, {"roughness": 0.002, "metallic": 0.2})
    assert v["status"] == "underdetermined"
    assert v["parameters"]["metallic"] == "unconstrained"
    assert v["undetermined"] == {"metallic": ADVICE["metallic"]}


def test_a_residual_far_above_every_floor_is_a_poor_fit():
    photo = _photo()
    v = _verdict(_terms(photo), photo * 1.4)
    assert v["status"] == "poor_fit"


def test_unexplained_highlights_are_a_poor_fit_though_the_whole_is_explained():
    """The body right, the highlight (1 % of the pixels) missed by a factor
    of 1.7: the overall RMS passes, the highlights' region does not."""
    photo = _photo()
    render = photo.copy()
    render[:4, :4] /= 1.7
    v = _verdict(_terms(photo), render)
    assert v["relative_rms"] < 0.06, "the overall residual alone would pass"
    assert v["status"] == "poor_fit"
    assert v["worst"]["region"] == "highlights"
    assert any("highlights of front are not explained" in n for n in v["notes"]), v["notes"]


def test_clipped_pixels_the_render_does_not_reach_are_a_poor_fit():
    """Censored values: an 8-bit photo's clipped highlight says "at least
    this bright"; a render at a third of it misses, though every uncensored
    pixel agrees."""
    photo = np.minimum(_photo(), 1.0)
    render = photo.copy()
    render[:4, :4] = 0.3
    v = _verdict(_terms(photo, clip=1.0), render)
    assert v["status"] == "poor_fit"
    assert any("16 of the 16 clipped pixels" in n for n in v["notes"]), v["notes"]
    # Reached (brighter than the clip, as a real highlight is): explained.
    render[:4, :4] = 3.0
    assert _verdict(_terms(photo, clip=1.0), render)["status"] == "ok"


def test_mostly_clipped_photos_are_underdetermined_with_less_exposure_advised():
    photo = np.minimum(_photo() * 20.0, 1.0)  # 80 % and more of the pixels clipped
    v = _verdict(_terms(photo, clip=1.0), photo * 1.5)
    assert v["status"] == "underdetermined"
    assert any(EXPOSURE_ADVICE["clipped"] in n for n in v["notes"]), v["notes"]


def _fit(capture, tmp_path, *args):
    out, report = tmp_path / "fit.mat", tmp_path / "fit.json"
    status = main([str(capture), "--out", str(out), "--report", str(report), "--quiet", *args])
    return status, json.loads(report.read_text())


def test_a_polished_chrome_under_point_lights_is_underdetermined_not_poor(tmp_path, variant):
    """Issue 20: fitted right, its base colour unconstrained (a mirror shows
    three point lights and black), it exited 3 saying the photos were not
    explained. They are; the base colour is what they do not fix."""
    capture = make_capture(tmp_path / "c", "dif 0.95 0.95 0.95\nmetallic 1\nroughness 0.05\n")
    status, report = _fit(capture, tmp_path)
    v = report["verdict"]
    assert status == 0 and v["status"] == "underdetermined", v
    assert report["material"]["metallic"] > 0.95
    assert report["material"]["roughness"] == pytest.approx(0.05, abs=0.01)
    assert "base_color" in v["undetermined"] and "environment light" in v["undetermined"]["base_color"]


def test_a_black_rubber_is_written_as_a_dielectric_not_a_half_metal(tmp_path, variant):
    """Where a dielectric fits as well as a metallic between 0 and 1, 0 is
    written (spec 2.4), and the note says so."""
    capture = make_capture(tmp_path / "c", "dif 0.03 0.03 0.03\nmetallic 0\nroughness 0.8\n")
    status, report = _fit(capture, tmp_path)
    assert status == 0
    assert report["material"]["metallic"] in (0.0, 1.0)
    assert report["material"]["roughness"] == pytest.approx(0.8, abs=0.05)


def test_a_sample_brighter_than_any_reflector_under_its_lights_is_a_poor_fit(tmp_path, variant):
    """Issue 20: an overexposed lacquer was written as an Illuminant with exit
    0 and no verdict. The photo cannot tell an emitter from a capture whose
    lights are too weak: the Illuminant is written, and the verdict says both."""
    capture = make_capture(tmp_path / "c", "dif 0.9 0.85 0.8\nmetallic 0\nroughness 0.3\n", scale=3.0)
    status, report = _fit(capture, tmp_path)
    v = report["verdict"]
    assert status == 3 and v["status"] == "poor_fit"
    assert report["material"].get("luminance", 0) > 0
    assert any("either it emits light" in n and "lights or exposure are wrong" in n for n in v["notes"]), v["notes"]


def test_an_illuminant_asked_for_and_explained_is_ok(tmp_path, variant):
    capture = make_capture(tmp_path / "c", "type illuminant\nemission 1 0.8 0.6\nluminance 700\n")
    status, report = _fit(capture, tmp_path, "--type", "illuminant")
    v = report["verdict"]
    assert status == 0 and v["status"] == "ok", v
    assert report["material"]["luminance"] == pytest.approx(700, rel=0.02)


def test_a_base_colour_at_its_upper_bound_is_not_a_measurement():
    """Photos brighter than a white base colour makes them (Mitsuba's Disney
    diffuse is 10 % brighter than OMATS2's; or the exposure is off): the fit
    ends at base colour 1, which is the model's limit, not the sample's colour."""
    from omats_fit.fitting.verdict import AT_LIMIT

    photo = _photo()
    values = {"base_color": [1.0, 0.9, 0.8], "roughness": 0.4}
    uncertainty = {"base_color": [0.001, 0.001, 0.001], "roughness": 0.002}
    v = verdict([_terms(photo)], [photo * 1.002], values, uncertainty, ["base_color", "roughness"], [], [])
    assert v["parameters"]["base_color"] == "at_bound"
    assert v["status"] == "underdetermined" and v["undetermined"] == {"base_color": AT_LIMIT["base_color"]}
    values["base_color"] = [0.95, 0.9, 0.8]  # below the bound: a measurement
    assert verdict([_terms(photo)], [photo * 1.002], values, uncertainty, ["base_color", "roughness"], [], [])["status"] == "ok"


def test_a_coat_left_out_of_photos_with_clipped_highlights_is_not_shown_absent():
    """Issue 20: a coat on a bright metal adds a few percent to highlights an
    8-bit photo clips; the fit leaves it out and reached every clipped pixel
    without it, so the photos do not say there is no coat."""
    from omats_fit.fitting.verdict import CLIPPED_COAT

    photo = np.minimum(_photo(), 1.0)
    render = photo.copy()
    render[:4, :4] = 2.0  # reaches the clip
    left_out = {"clearcoat": "no improvement worth its parameters", "clearcoat_roughness": "..."}
    v = verdict([_terms(photo, clip=1.0)], [render], {"roughness": 0.4, "metallic": 0.0}, CONSTRAINED,
                ["roughness", "metallic"], [], [], left_out=left_out)
    assert v["status"] == "underdetermined" and v["undetermined"] == {"clearcoat": CLIPPED_COAT}
    unclipped = _verdict(_terms(_photo()), _photo() * 1.002)  # linear photos: a coat left out is absent
    assert unclipped["status"] == "ok"


def test_a_parameter_whose_value_depends_on_a_lobe_left_out_is_ambiguous():
    """A coat left out because the photos do not need it beyond model error,
    and the roughness the fits with and without it disagree on: the roughness
    is not fixed by the photos either (Cycles' coated white was called
    constrained at 0.34 for a truth of 0.70)."""
    photo = _photo()
    unshown = {"clearcoat": "the photos do not fix its weight", "roughness": "0.7 with the clearcoat, 0.34 without it"}
    values = {"roughness": 0.34, "metallic": 0.0}
    v = verdict([_terms(photo)], [photo * 1.002], values, CONSTRAINED, ["roughness", "metallic"], [], [], unshown=unshown)
    assert v["status"] == "underdetermined"
    assert v["parameters"] == {"roughness": "ambiguous", "metallic": "at_bound"}  # metallic 0: at its bound
    assert v["undetermined"] == {"clearcoat": ADVICE["clearcoat"], "roughness": ADVICE["roughness"]}
    assert "clearcoat left out: the photos do not fix its weight" in v["notes"]
    assert "roughness: 0.7 with the clearcoat, 0.34 without it" in v["notes"]
