"""Analytic OMATS1 <-> OMATS2 derivations."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from omats_fit import Material, omats1_from_omats2, omats2_from_omats1
from omats_fit.common.color import linear_to_srgb, srgb_to_linear
from omats_fit.mat.omats1 import roughness_from_shininess, shininess_from_roughness


def test_srgb_transfer_round_trip_and_anchor_values():
    x = np.linspace(0, 1, 101)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-12)
    # IEC 61966-2-1: encoded 0.5 is linear 0.21404; the knee is continuous.
    assert srgb_to_linear(0.5) == pytest.approx(0.214041, abs=1e-6)
    assert srgb_to_linear(0.04045) == pytest.approx(0.04045 / 12.92)


@pytest.mark.parametrize("n, r", [(0, 1.0), (30, 61**-0.25), (0.5, 2**-0.25)])
def test_shininess_to_roughness_values(n, r):
    assert roughness_from_shininess(n) == pytest.approx(r, rel=1e-12)


@given(st.floats(0.0, 5000.0))
def test_shininess_roughness_inverse(n):
    assert shininess_from_roughness(roughness_from_shininess(n)) == pytest.approx(n, rel=1e-9, abs=1e-9)


def test_roughness_zero_gives_capped_shininess():
    assert shininess_from_roughness(0.0) == pytest.approx(10000.0)
    assert np.isfinite(shininess_from_roughness(0.0))


def test_chrome_is_recognised_as_metal():
    # Appendix B: chrome (dark diffuse, bright specular) must come out metallic.
    m = omats2_from_omats1(Material(base_color=(0.2, 0.2, 0.2), specular_color=(0.9, 0.9, 0.9), shininess=200))
    assert m.metallic > 0.95
    assert m.base_color[0] == pytest.approx(0.9, abs=0.03)  # the metal's colour is its specular
    assert m.roughness == pytest.approx(401**-0.25)


def test_matte_omats1_material_is_rough_dielectric():
    m = omats2_from_omats1(Material(base_color=(0.6, 0.3, 0.1)))  # spe defaults to black
    assert (m.metallic, m.roughness) == (0.0, 1.0)
    assert m.base_color == pytest.approx((0.6, 0.3, 0.1), abs=1e-9)


def test_explicit_omats2_values_are_kept():
    m = Material(metallic=0.0, roughness=0.2, specular_color=(1, 1, 1))
    assert omats2_from_omats1(m) == m


# Metals darker than F0 = 0.04 cannot be told from dielectrics by brightness alone.
@given(st.tuples(*[st.floats(0.4, 1.0)] * 3), st.floats(0.0, 1.0), st.sampled_from([0.0, 1.0]))
def test_specular_round_trip_through_omats1(base, roughness, metallic):
    # OMATS2 -> spe (as F0) -> OMATS2 recovers metallic at its typical values
    # and the specular colour a second export would write.
    exported = omats1_from_omats2(Material(base_color=base, metallic=metallic, roughness=roughness))
    base_lin = srgb_to_linear(np.array(base))
    diffuse = linear_to_srgb(base_lin * (1 - 0.04) * (1 - metallic))
    old = Material(base_color=tuple(diffuse), specular_color=exported.specular_color, shininess=exported.shininess)
    back = omats2_from_omats1(old)
    if metallic == 1.0 or roughness > 0.0:
        assert back.metallic == pytest.approx(metallic, abs=0.02)
        assert back.roughness == pytest.approx(max(roughness, roughness_from_shininess(1e4)), abs=0.01)
    again = omats1_from_omats2(back.replace(specular_color=None))
    assert again.specular_color == pytest.approx(exported.specular_color, abs=0.03)


def test_export_fills_only_missing_keys():
    m = omats1_from_omats2(Material(base_color=(1, 0.8, 0.3), metallic=1.0, roughness=0.3, shininess=5.0))
    assert m.shininess == 5.0
    assert m.specular_color == pytest.approx((1, 0.8, 0.3))
    assert m.specular_factor == pytest.approx(0.7)


# ---- The conversion rig and the render-and-refit conversion (issue 10) ----


def test_environment_map_is_reproducible_from_its_script():
    import OpenImageIO as oiio

    from omats_fit.common.constants import CONVERT_RIG
    from omats_fit.data.make_envmap import envmap

    committed = oiio.ImageBuf(str(CONVERT_RIG.parent / "studio_env.exr")).get_pixels(oiio.FLOAT)
    np.testing.assert_allclose(committed, envmap(), rtol=1e-6)
    # Soft boxes much brighter than the room: a mirror shows them.
    assert committed.max() > 5 * np.median(committed)


def test_rig_shows_environment_and_highlight_closeups(variant):
    from omats_fit.conversion.rig import load_rig

    rig = load_rig()
    assert rig.names == ("front", "side", "key_closeup", "top_closeup", "front_mirror", "side_mirror")
    assert rig.environment == (True, True, False, False, True, True)
    assert rig.fit_gain == (False, False, True, True, False, False)  # the close-ups are auto-exposed
    for weight in rig.weights[2:4]:  # a close-up sees only the sphere
        assert weight.mean() > 0.85
    # The mirror views: the panel room alone, no point light (issue 21).
    for view in rig.views[4:]:
        assert [light.type for light in view.lights] == ["envmap"]


def test_panel_room_has_hard_edges_and_is_reproducible():
    import OpenImageIO as oiio

    from omats_fit.common.constants import CONVERT_RIG
    from omats_fit.data.make_envmap import panels_envmap

    committed = oiio.ImageBuf(str(CONVERT_RIG.parent / "panels_env.exr")).get_pixels(oiio.FLOAT)
    np.testing.assert_allclose(committed, panels_envmap(), rtol=1e-6)
    # Panels at least 10x the room, switching within one map pixel: a mirror shows edges a diffuse grey cannot.
    steps = np.abs(np.diff(committed[..., 1], axis=1))
    assert committed.max() > 10 * np.median(committed) and steps.max() > 0.9 * (committed.max() - np.median(committed))


@pytest.mark.parametrize(("text", "mirror", "lacquer"), [
    ("dif 0.5 0.5 0.5\nspe 0.95 0.95 0.95\nshi 128\nreflection 0.9\n", 0.80, False),  # the chrome
    ("dif 0.02 0.02 0.02\nspe 0.5 0.5 0.52\nshi 128\nreflection 1\n", 0.233, False),  # black chrome
    ("dif 0.55 0.05 0.05\nspe 0.7 0.7 0.7\nshi 128\nreflection 0.9\n", 0.403, True),  # red lacquer, grey mirror
    ("dif 0.3 0.2 0.05\nspe 1 0.8 0.35\nshi 100\nreflection 0.9\n", 0.9, False),  # gold: diffuse of its reflection's hue
    ("dif 0.6 0.1 0.05\nspe 0.8 0.5 0.2\nshi 40\nreflection 0.2\n", 0.12, False),  # red under orange: 0.25 apart, a metal may be
])
def test_mirror_term_and_lacquer_rule(text, mirror, lacquer):
    from omats_fit import parse_material
    from omats_fit.conversion.refit import diffuse_rules_out_metal, mirror_term

    m = parse_material(text).material
    assert mirror_term(m) == pytest.approx(mirror, abs=0.005)  # linear, as the omats1 plugin weighs its mirror
    assert diffuse_rules_out_metal(m) is lacquer


def test_close_metal_and_dielectric_are_both_reported():
    from omats_fit.conversion.refit import _kinds_compared

    candidates = {"refit from search metal": {"metallic": 1.0, "base_color": (0.2,) * 3, "roughness": 0.2},
                  "refit from search dielectric": {"metallic": 0.0, "base_color": (0.05,) * 3, "roughness": 0.25}}
    kinds, notes = _kinds_compared(candidates, {"refit from search metal": 0.100, "refit from search dielectric": 0.108})
    assert kinds["metal"]["image_error"] == 0.100 and kinds["dielectric"]["image_error"] == 0.108
    assert "the metal is kept because its image error is 7.4% lower" in notes[0]
    assert _kinds_compared(candidates, {"refit from search metal": 0.100, "refit from search dielectric": 0.2}) == ({}, [])


@pytest.fixture(scope="module")
def rig(variant):
    from omats_fit.conversion.rig import load_rig

    return load_rig()


def test_omats1_reference_matches_the_path_traced_plugin(rig):
    # The reference adds OMATS1's mirror lobe (which deferred shading cannot
    # show) by hand: it must agree with Mitsuba path tracing the omats1 plugin.
    from omats_fit.forward.render import ViewRenderer, omats1_bsdf

    from omats_fit.conversion.rig import omats1_renders

    values = {"dif": (0.05, 0.1, 0.2), "spe": (0.6, 0.5, 0.3), "shi": 40.0, "reflection": 0.8, "tra": 0.0}
    mine = omats1_renders(values, rig)
    traced = ViewRenderer(rig.sample, list(rig.views), omats1_bsdf(values)).render(spp=256, seed=3)
    for name, a, b, w in zip(rig.names, mine, traced, rig.weights):
        inside = w > 0
        np.testing.assert_allclose(a[inside].mean(axis=0), b[inside].mean(axis=0), rtol=0.03, err_msg=name)
    # Without its mirror term the environment views would be far darker.
    plain = omats1_renders({**values, "reflection": 0.0}, rig)
    assert plain[0][rig.weights[0] > 0].mean() < 0.7 * mine[0][rig.weights[0] > 0].mean()


def test_environment_quadrature_is_drawn_at_the_values_rendered(rig):
    # A mirror-like metal, rendered by a renderer whose quadrature was drawn at
    # roughness 0.5, is further from the truth than one anchored at its own values.
    import dataclasses

    from omats_fit.forward.render import ViewRenderer, omats2_bsdf

    from omats_fit.conversion.rig import Rig, RigRenderer

    view = rig.views[0]  # the front view under its environment alone
    view = dataclasses.replace(view, lights=tuple(light for light in view.lights if light.type == "envmap"))
    env_only = Rig(rig.path, rig.sample, (view,), ("front",), rig.weights[:1], (True,))
    metal = {"base_color": (0.9, 0.9, 0.9), "metallic": 1.0, "roughness": 0.05}
    truth = ViewRenderer(rig.sample, [view], omats2_bsdf(metal)).render(spp=512, seed=1)[0]
    inside = rig.weights[0] > 0

    def error(image):
        return float(np.sqrt(np.mean((np.log1p(image[inside]) - np.log1p(truth[inside])) ** 2)))

    renderer = RigRenderer(env_only, "omats2", {**metal, "roughness": 0.5}, n_light_samples=64)
    renderer.set(metal)
    stale = error(renderer.render()[0])
    renderer.anchor(metal)
    anchored = error(renderer.render()[0])
    # Anchored, within 3 %; drawn for roughness 0.5, the GGX part of the
    # quadrature's mixture keeps it within about 13 % (it was 5x worse than
    # anchored before that mixture, and is still worse).
    assert anchored < 0.03 and stale > 2 * anchored


def test_nearby_candidates_share_one_environment_quadrature(rig):
    # The quadrature is drawn at sampling_values(): candidates whose lobes
    # are alike (roughness 0.05 and 0.052) reuse one drawn renderer, and a
    # candidate between grid points is still rendered within 3 % of the
    # path tracer; another lobe width draws another one.
    import dataclasses

    from omats_fit.forward.render import ViewRenderer, omats2_bsdf

    from omats_fit.conversion.rig import Rig, RigRenderer, sampling_values

    view = rig.views[0]
    view = dataclasses.replace(view, lights=tuple(light for light in view.lights if light.type == "envmap"))
    env_only = Rig(rig.path, rig.sample, (view,), ("front",), rig.weights[:1], (True,))
    metal = {"base_color": (0.9, 0.8, 0.7), "metallic": 1.0, "roughness": 0.052}
    near = sampling_values("omats2", metal)
    assert near == sampling_values("omats2", {**metal, "roughness": 0.05, "base_color": (0.2, 0.3, 0.4)})
    assert near["roughness"] != metal["roughness"] and abs(near["roughness"] / metal["roughness"] - 1) < 0.06
    assert sampling_values("omats2", {**metal, "roughness": 0.1})["roughness"] != near["roughness"]
    renderer = RigRenderer(env_only, "omats2", metal, n_light_samples=64)
    first = renderer.parts[1].quadrature
    renderer.anchor({**metal, "roughness": 0.05})
    assert renderer.parts[1].quadrature[1] is first[1]  # the lanes shaded
    renderer.anchor(metal)
    truth = ViewRenderer(rig.sample, [view], omats2_bsdf(metal)).render(spp=512, seed=1)[0]
    inside = rig.weights[0] > 0
    error = float(np.sqrt(np.mean((np.log1p(renderer.render()[0][inside]) - np.log1p(truth[inside])) ** 2)))
    assert error < 0.03
    renderer.anchor({**metal, "roughness": 0.3})
    assert renderer.parts[1].quadrature[1] is not first[1]


def test_materials_of_one_lobe_width_share_one_quadrature():
    # Only the lobe width picks the environment's quadrature: a red
    # dielectric and a grey metal of one roughness, or two OMATS1 materials
    # of one shininess whatever their colours, are drawn once between them
    # (benchmarks/convert_sampling.py: drawn so, they render as close to the
    # path tracer as drawn at their own values).
    from omats_fit.conversion.rig import sampling_values

    dielectric = {"base_color": (0.6, 0.1, 0.1), "metallic": 0.0, "roughness": 0.3}
    assert sampling_values("omats2", dielectric) == sampling_values("omats2", {**dielectric, "base_color": (0.9, 0.9, 0.9), "metallic": 1.0})
    assert sampling_values("omats2", dielectric) != sampling_values("omats2", {**dielectric, "roughness": 0.4})
    matte = {"dif": (0.6, 0.5, 0.4), "spe": (0.05, 0.05, 0.05), "shi": 40.0, "reflection": 0.0, "tra": 0.0}
    glossy = {**matte, "dif": (0.02, 0.02, 0.02), "spe": (0.9, 0.9, 0.9)}
    assert sampling_values("omats1", matte) == sampling_values("omats1", glossy)
    assert sampling_values("omats1", matte) != sampling_values("omats1", {**matte, "shi": 80.0})


def test_rig_renderer_gives_the_objective_its_masked_pixels(rig):
    # The local solves' Objective takes the masked-pixel path (the frozen
    # shading kernel, lanes summed in Dr.Jit): the same values and Jacobian
    # as the full images, masked.
    from omats_fit.conversion.rig import RigRenderer, targets_of
    from omats_fit.conversion.search import _objective

    values = {"base_color": (0.5, 0.2, 0.1), "metallic": 0.0, "roughness": 0.3}
    renderer = RigRenderer(rig, "omats2", values, n_light_samples=8)
    images, jacobians, _ = renderer.jacobian(["base_color", "roughness"])
    pixels, pixel_jacobians = renderer.jacobian_pixels(["base_color", "roughness"])
    for mask, image, jacobian, p, j, q in zip(renderer.pixel_masks, images, jacobians, pixels, pixel_jacobians, renderer.render_pixels()):
        np.testing.assert_allclose(p, image[mask], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(q, image[mask], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(j, jacobian[mask], rtol=1e-4, atol=1e-6)
    assert _objective(renderer, targets_of(images, rig), values)._compact


def _convert(text: str, **kw):
    from omats_fit.conversion.refit import convert_material

    from omats_fit import parse_material

    return convert_material(parse_material(text).material, **kw)


def test_chrome_converts_to_a_metal_better_than_the_formula(variant):
    c = _convert("dif 0.1 0.1 0.1\nspe 0.95 0.95 0.95\nshi 128\nreflection 1\n")
    assert c.method == "refit" and c.refit_error < c.analytic_error
    assert c.material.metallic >= 0.9 and c.material.roughness < 0.3
    assert c.material.base_color[0] > 0.7  # a bright mirror, not a dark dielectric
    assert c.material.shininess == 128  # the OMATS1 keys stay for older applications
    e = c.evidence()
    assert e["written"] == "refit" and e["image_error"]["written"] == c.refit_error
    assert set(e["candidates"]) >= {"analytic", "refit from analytic"}


def test_the_analytic_answer_is_kept_when_the_refit_is_worse(variant, monkeypatch):
    import omats_fit.conversion.refit as refit

    # A refit that goes wrong (here: every local solve returns a black mirror).
    def wrong(rig, targets, values, free, **kw):
        return {**values, "base_color": (0.0, 0.0, 0.0), "roughness": 0.02}, 0.0, 0

    monkeypatch.setattr(refit, "refine", wrong)
    c = _convert("dif 0.6 0.5 0.4\nspe 0.3 0.3 0.3\nshi 20\nreflection 0\n")
    assert c.method == "analytic" and c.refit_error >= c.analytic_error
    assert (c.material.metallic, c.material.roughness) == (c.analytic.metallic, c.analytic.roughness)
    assert "analytic derivation written" in c.notes[0]


def test_a_time_limit_that_leaves_no_local_solve_says_so(variant):
    """``--time-limit 0`` once wrote the grid search's point as "rendered as
    OMATS1 and refitted"."""
    from omats_fit.fitting.types import FitOptions

    c = _convert("dif 0.5 0.5 0.5\nspe 0.5 0.5 0.5\nshi 64\nreflection 0\n", options=FitOptions(time_limit=0.0))
    assert set(c.errors) == {"analytic", "search"}  # no local solve ran
    assert c.method == "search" and c.errors["search"] < c.errors["analytic"]  # the formula's highlight is far too bright
    e = c.evidence()
    assert e["written"] == "search" and "grid search only" in e["method"] and e["material"] == c.refit


@pytest.mark.slow
def test_strong_specular_on_a_dielectric_gets_the_closest_answer_and_a_note(variant):
    c = _convert("dif 0.8 0.8 0.8\nspe 1 1 1\nshi 64\nreflection 0\n")
    assert c.refit_error < c.analytic_error
    assert c.material.metallic == 0.0
    assert any("stronger than a dielectric reflects" in n for n in c.notes)


def test_export_keys_are_fitted_to_the_omats2_renders(variant, monkeypatch):
    import omats_fit.conversion.to_omats1 as to_omats1

    monkeypatch.setattr(to_omats1, "SHININESS_LEVELS", (4.0, 32.0, 256.0))
    monkeypatch.setattr(to_omats1, "REFLECTION_LEVELS", (0.0, 0.5, 1.0))
    # A glossy dark-blue dielectric: the analytic keys (spe = F0 = 0.04,
    # a very high shi) give a faint, tiny Phong highlight; the fit finds the
    # brighter, wider one of the OMATS2 renders.
    m = Material(base_color=(0.1, 0.15, 0.4), metallic=0.0, roughness=0.2)
    e = to_omats1.omats1_from_omats2_fitted(m)
    assert e.method == "fitted" and e.fitted_error < e.analytic_error
    r, g, b = e.fitted["specular_color"]
    assert r == g == b and r > 0.3  # a dielectric's specular colour is grey
    assert e.material.specular_color == e.fitted["specular_color"] and e.material.base_color == m.base_color
    # A metal's specular colour is its base colour's.
    gold = to_omats1.omats1_from_omats2_fitted(Material(base_color=(1.0, 0.8, 0.35), metallic=1.0, roughness=0.15))
    spe = np.array(gold.fitted["specular_color"])
    if spe.max() > 0:
        np.testing.assert_allclose(srgb_to_linear(spe) / srgb_to_linear(spe).max(), srgb_to_linear(np.array([1.0, 0.8, 0.35])), atol=1e-6)
    # Keys the material has are kept.
    kept = to_omats1.omats1_from_omats2_fitted(m.replace(shininess=7.0))
    assert kept.material.shininess == 7.0


@pytest.mark.slow
def test_a_glossy_material_stays_glossy(variant):
    """Grey spe 0.5 at shi 128: its Phong highlight carries 0.8 % of the light,
    an OMATS2 dielectric's about 4 %, and the refit's best image error comes at
    roughness 0.6, a satin. The written roughness stays within 0.1 of the
    Phong width's (0.25), and the report gives both errors."""
    from omats_fit.mat.omats1 import roughness_from_shininess
    from omats_fit.conversion.refit import GLOSSY_BAND

    c = _convert("dif 0.5 0.5 0.5\nspe 0.5 0.5 0.5\nshi 128\nreflection 0\n")
    glossy = roughness_from_shininess(128)
    assert abs(c.material.roughness - glossy) <= GLOSSY_BAND + 1e-9
    assert c.method == "refit" and c.refit_error < c.analytic_error
    spread = [k for k, v in c.errors.items() if k.startswith("refit from") and v < c.refit_error]
    assert spread, c.errors  # a rougher refit fitted the images better, and is in the report
    assert any("roughness kept within" in n for n in c.notes), c.notes


@pytest.mark.slow
def test_chrome_is_metal_and_a_red_lacquer_stays_dielectric(variant):
    """Issue 21: a mirror term of 0.5 or more converts as a metal, whatever the
    diffuse (the issue's chrome, with a grey 0.5 diffuse, was written m 0 r 0.26);
    a dark mirror is a metal by its image error in the panel room (black
    chrome was written as a dielectric before the mirror views); a red
    lacquer under a strong grey mirror stays a dielectric."""
    chrome = _convert("dif 0.5 0.5 0.5\nspe 0.95 0.95 0.95\nshi 128\nreflection 0.9\n")
    assert chrome.material.metallic == 1.0 and not any("dielectric" in name for name in chrome.errors)  # only metals tried
    assert chrome.analytic.metallic == 1.0 and "analytic, formula's metallic 0.97" in chrome.errors
    assert any("converts as a metal" in n for n in chrome.notes)
    dark = _convert("dif 0.02 0.02 0.02\nspe 0.5 0.5 0.52\nshi 128\nreflection 1\n")
    assert dark.material.metallic == 1.0 and dark.errors["refit from search metal"] < dark.errors["refit from search dielectric"]
    lacquer = _convert("dif 0.55 0.05 0.05\nspe 0.7 0.7 0.7\nshi 128\nreflection 0.9\n")
    # Red stays red (sRGB 0.75 0.36 0.36: the base colour takes up part of the grey mirror no dielectric shows).
    assert lacquer.material.metallic == 0.0 and lacquer.material.base_color[0] > 2 * lacquer.material.base_color[1]
    assert any("no metal shows" in n for n in lacquer.notes)


def test_golden_section_evaluates_once_per_step():
    from omats_fit.conversion.search import _golden

    calls = []

    def f(x):
        calls.append(x)
        return (x - 0.3) ** 2

    x = _golden(f, 0.0, 1.0, steps=24)
    assert abs(x - 0.3) < 1e-4 and len(calls) == 25  # before: 48 evaluations for the same interval
    assert abs(_golden(lambda v: abs(v - 0.9), 0.0, 1.0, steps=30) - 0.9) < 1e-5
    assert _golden(lambda v: v, 0.2, 0.7, steps=30) == pytest.approx(0.2, abs=1e-5)  # a minimum on the bound


def test_golden_section_on_arrays_is_each_interval_on_its_own():
    """The base colour's three channels are searched at once: each interval
    gets exactly what a golden section of it alone gets, one call per step."""
    from omats_fit.conversion.search import _golden

    goals, lo, hi = np.array([0.3, 0.05, 0.9]), np.array([0.0, 0.0, 0.5]), np.array([1.0, 0.1, 1.0])
    calls = []

    def f(x):
        calls.append(x)
        return np.abs(x - goals) ** 1.5

    together = _golden(f, lo, hi, steps=20)
    alone = [_golden(lambda v, g=g: abs(v - g) ** 1.5, a, b, steps=20) for g, a, b in zip(goals, lo, hi)]
    assert len(calls) == 21 and np.array_equal(together, alone)
    assert np.allclose(together, goals, atol=1e-4)


def test_rig_renderer_shades_the_search_points_with_their_base_colour_slope(rig):
    # The search shades a roughness level's dielectric and metal together,
    # with their slopes in the base colour, in one pass: the same pixels as
    # a render at base colour 0 and at 1.
    from omats_fit.conversion.rig import RigRenderer

    values = {"base_color": (0.5, 0.2, 0.1), "metallic": 0.0, "roughness": 0.3}
    renderer = RigRenderer(rig, "omats2", values, n_light_samples=8)
    points = [{**values, "metallic": 0.0}, {**values, "metallic": 1.0}]
    zero, slope = renderer.render_pixels_affine_at(points, "base_color")
    for k, point in enumerate(points):
        renderer.set({**point, "base_color": (0.0, 0.0, 0.0)})
        at_zero = renderer.render_pixels()
        renderer.set({**point, "base_color": (1.0, 1.0, 1.0)})
        at_one = renderer.render_pixels()
        for z, s, a0, a1 in zip(zero, slope, at_zero, at_one):
            np.testing.assert_allclose(z[k], a0, rtol=1e-5, atol=1e-7)
            np.testing.assert_allclose(s[k], a1 - a0, rtol=1e-4, atol=1e-6)


def test_the_gain_search_ranks_in_float32_and_returns_the_objectives_loss(rig):
    # best_gain_pixels ranks gains on the auto-exposed views alone, in
    # float32; the gain is that of a float64 search of the whole loss (to
    # the golden sections' precision), and the loss returned is the objective's.
    from omats_fit.conversion.rig import RigRenderer, targets_of
    from omats_fit.conversion.search import GAIN_RANGE, _objective, best_gain_pixels
    from omats_fit.fitting.objective import loss_of

    values = {"base_color": (0.5, 0.2, 0.1), "metallic": 0.0, "roughness": 0.3}
    renderer = RigRenderer(rig, "omats2", values, n_light_samples=8)
    targets = targets_of(renderer.render(), rig)
    assert any(t.fit_gain for t in targets)
    renderer.set({**values, "base_color": (0.3, 0.25, 0.2)})
    objective = _objective(renderer, targets, values)
    pixels = objective.pixels()
    gain, loss = best_gain_pixels(objective, pixels)
    log_gains = np.linspace(-GAIN_RANGE, GAIN_RANGE, 2001)
    losses = [loss_of(objective.pixel_residuals(pixels, np.exp(s))) for s in log_gains]
    assert np.log(gain) == pytest.approx(log_gains[int(np.argmin(losses))], abs=6e-3)
    assert loss == loss_of(objective.pixel_residuals(pixels, gain)) and loss <= min(losses) * (1 + 1e-6)


def test_drawn_quadratures_are_read_back_from_disk_bit_for_bit(rig, tmp_path, monkeypatch):
    # A worker reads the quadratures an earlier process drew (the cache
    # folder, OMATS_FIT_QUADRATURE_CACHE) instead of drawing them again: the
    # same pixels, bit for bit, and no draw.
    from omats_fit.conversion.rig import RigRenderer
    from omats_fit.forward.deferred import DeferredRenderer

    monkeypatch.setenv("OMATS_FIT_QUADRATURE_CACHE", str(tmp_path))
    values = {"base_color": (0.5, 0.2, 0.1), "metallic": 0.0, "roughness": 0.3}
    first = RigRenderer(rig, "omats2", values, n_light_samples=8)
    first.anchor({**values, "roughness": 0.6})  # drawn, and kept on disk
    drawn = first.render_pixels()
    assert len(list(tmp_path.glob("*.npz"))) == 2  # the constructor's quadrature and the anchor's

    def no_draw(self, values):
        raise AssertionError("drawn again")

    monkeypatch.setattr(DeferredRenderer, "redraw", no_draw)
    later = RigRenderer(rig, "omats2", values, n_light_samples=8)  # as a new process would
    later.anchor({**values, "roughness": 0.6})
    for a, b in zip(drawn, later.render_pixels()):
        assert np.array_equal(a, b)
    values_1, jacobians_1 = first.jacobian_pixels(["roughness"])
    values_2, jacobians_2 = later.jacobian_pixels(["roughness"])
    assert all(np.array_equal(a, b) for a, b in zip(values_1 + jacobians_1, values_2 + jacobians_2))


def test_the_quadrature_cache_can_be_turned_off_and_survives_a_bad_file(rig, tmp_path, monkeypatch):
    from omats_fit.conversion.quadrature_cache import cache_folder
    from omats_fit.conversion.rig import RigRenderer

    monkeypatch.setenv("OMATS_FIT_QUADRATURE_CACHE", "off")
    assert cache_folder() is None
    values = {"base_color": (0.5, 0.2, 0.1), "metallic": 0.0, "roughness": 0.3}
    RigRenderer(rig, "omats2", values, n_light_samples=8)
    monkeypatch.setenv("OMATS_FIT_QUADRATURE_CACHE", str(tmp_path))
    RigRenderer(rig, "omats2", values, n_light_samples=8)
    [kept] = tmp_path.glob("*.npz")
    kept.write_bytes(b"not a quadrature")  # a file cut short, say: drawn again, and written again
    RigRenderer(rig, "omats2", values, n_light_samples=8)
    assert np.load(kept)["hit"].size > 0
