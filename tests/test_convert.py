"""Analytic OMATS1 <-> OMATS2 derivations."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from omats_fit import Material, omats1_from_omats2, omats2_from_omats1
from omats_fit._color import linear_to_srgb, srgb_to_linear
from omats_fit._convert import roughness_from_shininess, shininess_from_roughness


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
