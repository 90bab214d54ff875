"""Seeded random round trips and the stiff cases of issue 11 (a fast subset of
``python -m benchmarks``; see BENCHMARKS.md for the full tables)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import roundtrip_harness as rt

#: Small photos and few samples: the tests check the logic and the verdicts,
#: the benchmark the accuracy at full size.
SIZE, SPP = 48, 256


# ---- The generator and the scorer (no rendering) --------------------------------


def test_random_material_is_seeded_and_inside_the_box():
    assert rt.random_material(7) == rt.random_material(7)
    assert rt.random_material(7) != rt.random_material(8)
    draws = [rt.random_material(seed) for seed in range(300)]
    for m in draws:
        assert all(0.0 <= c <= 1.0 for c in m["base_color"])
        assert 0.02 <= m["roughness"] <= 1.0 and 0.0 <= m["metallic"] <= 1.0
        if "clearcoat" in m:
            assert 0.0 < m["clearcoat"] <= 1.0 and 0.0 <= m["clearcoat_roughness"] <= 1.0
        if "sheen" in m:
            assert 0.0 < m["sheen"] <= 1.0 and len(m["sheen_color"]) == 3
    kinds = [m["metallic"] for m in draws]
    assert 0.4 < np.mean([k == 0.0 for k in kinds]) < 0.7 and 0.2 < np.mean([k == 1.0 for k in kinds]) < 0.5
    assert 0.2 < np.mean(["clearcoat" in m for m in draws]) < 0.4 and 0.1 < np.mean(["sheen" in m for m in draws]) < 0.35
    from omats_fit.common.color import srgb_to_linear
    from omats_fit.fitting.lobe_choice import is_metal_color

    assert all(is_metal_color(srgb_to_linear(m["base_color"])) for m in draws if m["metallic"] > 0.0)
    brightness = [max(m["base_color"]) for m in draws]
    assert min(brightness) < 0.1 and max(brightness) > 0.85  # dark to bright
    assert min(m["roughness"] for m in draws) < 0.06 and max(m["roughness"] for m in draws) > 0.95


@pytest.mark.parametrize("kind", rt.KINDS)
def test_every_kind_draws_a_writable_material(kind, tmp_path):
    m = rt.random_material(3, kind)
    rt.write_truth(tmp_path / "t.mat", m)
    from omats_fit import read_material

    assert read_material(tmp_path / "t.mat").roughness == pytest.approx(m["roughness"], abs=1e-4)


def test_unknown_kind_is_refused():
    with pytest.raises(ValueError, match="unknown kind"):
        rt.random_material(0, "velvet")


def test_rig_text_renames_photos_and_resizes():
    text = rt.rig_text("multiview", suffix=".png", size=40, photo_extra='exposure = "fit"')
    assert text.count('.png"') == 5 and ".exr" not in text
    assert "width = 40\n" in text and "height = 40\n" in text
    assert text.count('exposure = "fit"') == 5


class _Result:
    def __init__(self, values, fitted, statuses, status="ok", uncertainty=None):
        self.values, self.fitted = values, fitted
        self.uncertainty = uncertainty or {}
        self.verdict = {"status": status, "parameters": statuses}


def test_score_sorts_misses_into_within_flagged_silent_and_not_counted():
    truth = {"base_color": (0.5, 0.5, 0.5), "metallic": 0.0, "roughness": 0.3, "clearcoat": 0.5, "clearcoat_roughness": 0.1}
    values = {"base_color": [0.51, 0.5, 0.5], "metallic": 0.2, "roughness": 0.4}
    statuses = {"base_color": "constrained", "metallic": "ambiguous", "roughness": "constrained"}
    scores = {s.name: s for s in rt.score(truth, _Result(values, ["base_color", "metallic", "roughness"], statuses))}
    assert scores["base_color"].kind == "within"
    assert scores["metallic"].kind == "not counted"  # ambiguous: the fit says so
    assert scores["roughness"].kind == "silent"  # 0.1 off under ok
    assert scores["clearcoat"].status == "left_out" and scores["clearcoat"].error == pytest.approx(0.5)
    assert "clearcoat_roughness" not in scores  # no coat in the answer: nothing to compare
    poor = {s.name: s for s in rt.score(truth, _Result(values, ["base_color", "metallic", "roughness"], statuses, "poor_fit"))}
    assert poor["roughness"].kind == "flagged"
    assert rt.parameter_error(truth, values) == pytest.approx(0.5)  # the coat left out


def test_score_reads_a_null_uncertainty_as_infinite():
    """A report writes null where a parameter is not determined at all."""
    truth = {"base_color": (0.5, 0.5, 0.5), "metallic": 0.0, "roughness": 0.3}
    values = {"base_color": [0.5, 0.5, 0.5], "metallic": 0.0, "roughness": 0.3}
    uncertainty = {"base_color": [None, 0.01, None], "metallic": None, "roughness": 0.02}
    result = _Result(values, list(values), {n: "unconstrained" for n in values}, uncertainty=uncertainty)
    sigma = {s.name: s.sigma for s in rt.score(truth, result)}
    assert (sigma["base_color"], sigma["metallic"], sigma["roughness"]) == (np.inf, np.inf, 0.02)
    assert sigma["clearcoat"] is None  # not fitted: no uncertainty given


# ---- Captures ---------------------------------------------------------------------


def test_capture_writer_makes_every_variant(tmp_path, variant):
    truth = rt.random_material(1, "polished_metal")
    caps = rt.write_captures(tmp_path, truth, "three_points", rt.VARIANTS, spp=32, size=24)
    assert sorted(caps) == sorted(rt.VARIANTS)
    import omats_fit

    for v, directory in caps.items():
        capture = omats_fit.load_capture(directory)
        assert capture.photos[0].file.suffix == {"exr": ".exr", "png": ".png", "jpeg": ".jpg", "noisy": ".png"}[v]
        assert (directory / "truth.mat").is_file()
    assert rt.clipped_fraction(caps["exr"]) == 0.0
    assert rt.clipped_fraction(caps["png"]) > 0.0  # a polished metal's highlights clip in 8 bits
    from omats_fit.capture.photos import read_photo

    png, noisy = read_photo(caps["png"] / "front.png").rgb, read_photo(caps["noisy"] / "front.png").rgb
    assert np.any(png != noisy)


def test_envmap_rig_carries_its_environment(tmp_path, variant):
    caps = rt.write_captures(tmp_path, rt.random_material(0, "plain"), "envmap", ("exr", "png"), spp=16, size=16)
    assert (caps["png"] / "studio.exr").is_file() and (caps["exr"] / "studio.exr").is_file()


# ---- Round trips ----------------------------------------------------------------------


@pytest.mark.parametrize("seed,photo", [
    (0, "exr"),
    (1, "exr"),
    (2, "exr"),  # a rough dielectric under a thin coat: came back smooth under a full coat before the joint search
    (0, "png"),
])
def test_seeded_round_trip_is_within_tolerance_or_says_why(seed, photo, tmp_path, variant):
    import omats_fit

    truth = rt.random_material(seed)
    caps = rt.write_captures(tmp_path, truth, "three_points", (photo,), spp=SPP, size=SIZE, seed=seed)
    result, _ = omats_fit.fit_capture(omats_fit.load_capture(caps[photo]), omats_fit.FitOptions(), resolution=SIZE)
    scores = rt.score(truth, result)
    silent = [(s.name, s.truth, s.value, s.status) for s in scores if s.kind == "silent"]
    assert not silent, f"seed {seed} ({rt.describe(truth)}): wrong under a plain ok: {silent}"
    assert all(np.all(np.isfinite(v)) for v in result.values.values())
    assert np.isfinite(result.final_loss) and all(np.isfinite(e["loss"]) for e in result.trace)


# ---- Stiff and extreme cases (issue 11) ------------------------------------------------

#: Cases that fail today, with what goes wrong (BENCHMARKS.md section 3, at
#: 96 px and 512 spp; at this test's 48 px some pass): the test documents the
#: bug and passes once it is fixed.
KNOWN: dict[str, str] = {}  # none: "sheen 1 on black" at 48 px passes since the verdict's stated accuracies (848cd7a)
#: Cases slower than about 20 s on the shared 2-core machine.
SLOW = {"sheen 1 on black", "sheen roughness 1", "sheen roughness 0"}


def _marks(case):
    marks = []
    if case.name in KNOWN:
        marks.append(pytest.mark.xfail(reason=KNOWN[case.name], strict=False))
    if case.name in SLOW:
        marks.append(pytest.mark.slow)
    return marks


@pytest.mark.parametrize("case", [pytest.param(c, id=c.name, marks=_marks(c)) for c in rt.STIFF_CASES])
def test_stiff_case_is_finite_and_right_or_explicit(case, tmp_path, variant):
    r = rt.run_case(case, tmp_path, size=SIZE, spp=SPP)
    assert r.outcome != "crash", r.error
    assert not r.non_finite, f"NaN/Inf in the report: {r.non_finite}"
    assert r.jacobian_finite
    assert r.exit_code in (0, 3)
    if r.exit_code == 3:
        assert r.report["verdict"]["status"] == "poor_fit"
    misses = [(s.name, s.truth, s.value, s.status) for s in r.scores if s.tolerance is not None and s.error > s.tolerance]
    assert r.outcome in ("within", "explicit", "at bound only", "left out"), (
        f"{case.name}: a wrong answer under exit 0: {misses}; verdict {r.report.get('verdict', {}).get('parameters')}; "
        f"loss at truth / answer {r.truth_loss} / {r.fit_loss}"
    )


def test_a_faint_sheen_on_a_metal_is_not_written_as_a_coat_rougher_than_the_base(tmp_path, variant):
    """A metal of roughness 0.40 with a faint reddish sheen (0.33 of
    roughness 0.49; the seeded round trips' seed 5 before their metals were
    drawn red first), three points: the screen's white sheen levels gained
    nothing, and the broad glow came back as a coat of 0.29 of roughness 1.0
    over the base of 0.40 (flagged, but written). Without the coat, with
    sheen, it fits as well, and that is written."""
    import omats_fit

    truth = {"base_color": (0.7171, 0.8257, 0.8367), "metallic": 1.0, "roughness": 0.3957, "sheen": 0.3341,
             "sheen_color": (0.6173, 0.3756, 0.3768), "sheen_roughness": 0.4915}
    caps = rt.write_captures(tmp_path, truth, "three_points", ("exr",), spp=SPP, size=96, seed=5)  # sheen shows at 96 px
    result, _ = omats_fit.fit_capture(omats_fit.load_capture(caps["exr"]), omats_fit.FitOptions(), resolution=96)
    assert result.values.get("clearcoat", 0.0) == 0.0, result.values
    assert result.values.get("sheen", 0.0) > 0.0 and result.values["roughness"] == pytest.approx(truth["roughness"], abs=0.03)
