import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def quadrature_cache(tmp_path_factory):
    """Conversions keep their drawn quadratures on disk; a test run keeps them
    in its own temporary folder (subprocesses inherit it), not the user's cache."""
    folder = tmp_path_factory.mktemp("quadratures")
    before = os.environ.get("OMATS_FIT_QUADRATURE_CACHE")
    if before is None or before.lower() != "off":
        os.environ["OMATS_FIT_QUADRATURE_CACHE"] = str(folder)
    yield folder
    if before is None:
        os.environ.pop("OMATS_FIT_QUADRATURE_CACHE", None)
    else:
        os.environ["OMATS_FIT_QUADRATURE_CACHE"] = before


@pytest.fixture(scope="session")
def variant():
    """The Mitsuba variant all forward-model tests run under (CPU, LLVM)."""
    from omats_fit import forward

    return forward.use_variant("llvm_ad_rgb")


def _image_and_gradients(scene, params, keys, spp=8):
    """The image, its forward-mode derivative along all ``keys`` at once, and
    the reverse-mode gradient of its sum with respect to each key."""
    import drjit as dr
    import mitsuba as mi
    import numpy as np

    for key in keys:
        dr.enable_grad(params[key])
    params.update()
    for key in keys:
        dr.set_grad(params[key], type(params[key])(1.0))
    try:
        tangent = np.array(scene.integrator().render_forward(scene, params=params, seed=5, spp=spp))
        image = mi.render(scene, params, seed=0, seed_grad=5, spp=spp)
        dr.backward(dr.sum(image, axis=None))
        grads = [np.array(dr.grad(params[k])) for k in keys]
    finally:
        for key in keys:
            dr.disable_grad(params[key])
        params.update()
    return np.array(image), tangent, grads


@pytest.fixture
def image_and_gradients():
    """:func:`_image_and_gradients`, for tests that look for NaN and Inf."""
    return _image_and_gradients
