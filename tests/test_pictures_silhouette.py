"""The report's comparison picture draws its photo, fit and residual panels
over one silhouette (issue 24: a 296 x 320 photo of a figurine looked drawn at
a larger scale than its fit, whose deferred render is black outside the
fitted, eroded mask)."""

import numpy as np
import pytest

from omats_fit.report.pictures import Picture, _Comparison, _pyplot

#: The residual panel's grey for pixels the fit did not compare.
NOT_FITTED = 0.5


def _figurine(height=64, width=59):
    """A non-square photo of a blob on black, the fitted mask one pixel inside
    its silhouette, and a render that, as deferred shading's, is 0 outside the mask."""
    y, x = np.mgrid[:height, :width]
    inside = ((x - width / 2) / 22.0) ** 2 + ((y - height / 2) / 28.0) ** 2 <= 1.0
    mask = inside.copy()
    for axis in (0, 1):
        for shift in (1, -1):
            mask &= np.roll(inside, shift, axis=axis)
    photo = np.where(inside[..., None], np.array([0.30, 0.18, 0.08]), 0.0)
    render = np.where(mask[..., None], np.array([0.29, 0.18, 0.08]), 0.0)
    heat = np.where(mask, 0.01, np.nan)
    return Picture("figurine", photo, mask, render, heat), inside


@pytest.fixture(scope="module")
def drawn(tmp_path_factory):
    picture, inside = _figurine()
    figure = _Comparison(_pyplot(), picture.image.shape[:2])
    try:
        figure.draw(tmp_path_factory.mktemp("pictures") / "figurine.png", picture)
        photo, fit = (np.asarray(image.get_array())[:: figure.k, :: figure.k] for image in figure.images[:2])
        heat = np.ma.getmaskarray(figure.images[2].get_array())[:: figure.k, :: figure.k]  # True: not fitted
    finally:
        figure.close()
    return picture, inside, photo, fit, heat


def test_the_fit_panel_shows_no_black_margin_inside_the_photos_silhouette(drawn):
    picture, inside, photo, fit, _ = drawn
    ring = inside & ~picture.mask  # the photo shows the sample there; the fit rendered nothing
    assert ring.sum() > 100
    assert not np.any(np.all(fit[ring] == 0.0, axis=-1)), "the fit panel is black where the photo shows the sample"
    np.testing.assert_allclose(fit[ring], NOT_FITTED)


def test_the_panels_share_the_fitted_silhouette(drawn):
    picture, _, photo, fit, not_fitted = drawn
    np.testing.assert_array_equal(not_fitted, ~picture.mask)
    np.testing.assert_array_equal(np.all(fit == NOT_FITTED, axis=-1), ~picture.mask)
    # Inside the mask both panels show their image unchanged; outside it the photo is dimmed towards the grey.
    assert np.all(fit[picture.mask] != NOT_FITTED)
    background = ~picture.mask & np.all(picture.image == 0.0, axis=-1)
    np.testing.assert_allclose(photo[background], NOT_FITTED / 2)
