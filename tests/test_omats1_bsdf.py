"""Tests of the OMATS1 Phong BSDF plugin ``omats1`` (forward/omats1_bsdf.py)."""

import numpy as np
import pytest


def _bsdf(**props):
    import mitsuba as mi

    return mi.load_dict({"type": "omats1", **props})


def _direction(theta_deg, phi_deg=0.0):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def _si(wi):
    import drjit as dr
    import mitsuba as mi

    si = dr.zeros(mi.SurfaceInteraction3f)
    si.wi = mi.Vector3f(*(float(c) for c in wi))
    return si


def _vectors(rows):
    import mitsuba as mi

    rows = np.atleast_2d(rows)
    return mi.Vector3f(rows[:, 0], rows[:, 1], rows[:, 2])


def _np(value):
    return np.array(value).T  # (channels, n) -> (n, channels)


def _hemisphere_grid(n_mu, n_phi):
    """Midpoint grid over the upper hemisphere and the solid angle of each cell."""
    mu = (np.arange(n_mu) + 0.5) / n_mu
    phi = (np.arange(n_phi) + 0.5) / n_phi * 2 * np.pi
    mu, phi = [a.ravel() for a in np.meshgrid(mu, phi, indexing="ij")]
    s = np.sqrt(1 - mu**2)
    rows = np.stack([s * np.cos(phi), s * np.sin(phi), mu], axis=1)
    return rows, 2 * np.pi / (n_mu * n_phi)


# ---- eval ----


@pytest.mark.parametrize("tra", [0.0, 0.25])
def test_diffuse_eval_is_dif_over_pi_times_cos(variant, tra):
    import mitsuba as mi

    dif = np.array([0.2, 0.5, 0.8])
    bsdf = _bsdf(dif=dif.tolist(), tra=tra)
    rng = np.random.default_rng(1)
    wi = _direction(35.0, 20.0)
    rows = rng.normal(size=(200, 3))
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    value = _np(bsdf.eval(mi.BSDFContext(), _si(wi), _vectors(rows)))

    cos_o = rows[:, 2]
    expected = np.where(cos_o[:, None] > 0, (1 - tra) * dif / np.pi * cos_o[:, None], 0.0)
    np.testing.assert_allclose(value, expected, rtol=1e-6, atol=1e-9)
    assert np.all(value[cos_o <= 0] == 0.0)


@pytest.mark.parametrize("shi", [1.0, 30.0, 200.0])
def test_highlight_peaks_at_mirror_direction_and_falls_off_as_cos_power(variant, shi):
    import mitsuba as mi

    spe = np.array([0.3, 0.6, 0.9])
    bsdf = _bsdf(dif=[0.0, 0.0, 0.0], spe=spe.tolist(), shi=shi)
    theta_i = 30.0
    # wo at angle a from the mirror direction of wi, within the plane of incidence:
    # then R.V = cos(a), and N.L varies freely (it must not weight the highlight).
    angles = np.array([0.0, 2.0, 5.0, 10.0, 20.0, 40.0, 55.0])
    rows = np.stack([_direction(theta_i + a, 180.0) for a in angles])
    value = _np(bsdf.eval(mi.BSDFContext(), _si(_direction(theta_i)), _vectors(rows)))

    expected = spe / np.pi * np.cos(np.radians(angles))[:, None] ** shi
    np.testing.assert_allclose(value, expected, rtol=2e-5, atol=1e-12)
    np.testing.assert_allclose(value[0], spe / np.pi, rtol=1e-6)


def test_highlight_is_gated_by_the_light_side(variant):
    import mitsuba as mi

    bsdf = _bsdf(dif=[0.0] * 3, spe=[1.0] * 3, shi=0.0, reflection=0.0)
    wi = _direction(80.0)
    # Just below the horizon, R.V > 0 still holds, but N.L <= 0: no light.
    below = np.stack([_direction(90.5, 180.0), [-1.0, 0.0, 0.0]])
    value = _np(bsdf.eval(mi.BSDFContext(), _si(wi), _vectors(below)))
    assert np.all(value == 0.0)
    above = _vectors(_direction(89.5, 180.0))
    np.testing.assert_allclose(
        _np(bsdf.eval(mi.BSDFContext(), _si(wi), above)), 1.0 / np.pi, rtol=1e-6
    )


@pytest.mark.parametrize("shi", [0.0, 1.0, 30.0, 10000.0])
def test_values_and_gradients_are_finite(variant, shi):
    import drjit as dr
    import mitsuba as mi

    bsdf = _bsdf(dif=[0.5] * 3, spe=[0.7] * 3, shi=shi, reflection=0.5, tra=0.3)
    params = mi.traverse(bsdf)
    keys = ["dif", "spe", "shi", "reflection", "tra"]
    for key in keys:
        dr.enable_grad(params[key])
    params.update()

    ctx = mi.BSDFContext()
    grazing = [0.0, 1e-7, 1e-3, 0.5, 1.0 - 1e-7, 1.0, -1e-7, -0.5]
    rng = np.random.default_rng(2)
    for cos_i in grazing:
        wi = np.array([np.sqrt(max(0.0, 1 - cos_i**2)), 0.0, cos_i])
        si = _si(wi)
        mirror = wi * [-1, -1, 1]
        rows = np.concatenate(
            [
                [mirror, [-1.0, 0.0, 0.0], [-1.0, 0.0, 1e-7], [0.0, 0.0, 1.0], -wi],
                rng.normal(size=(64, 3)),
            ]
        )
        rows /= np.linalg.norm(rows, axis=1, keepdims=True)
        value, pdf = bsdf.eval_pdf(ctx, si, _vectors(rows))
        n = 256
        bs, weight = bsdf.sample(
            ctx, si, mi.Float(rng.random(n)), mi.Point2f(rng.random(n), rng.random(n))
        )
        outputs = [value, pdf, bs.wo, bs.pdf, weight]
        for out in outputs:
            assert np.all(np.isfinite(np.array(out))), (cos_i, out)
        dr.backward(dr.sum(value, axis=None) + dr.sum(weight, axis=None))
        for key in keys:
            grad = np.array(dr.grad(params[key]))
            assert np.all(np.isfinite(grad)), (cos_i, key, grad)


# ---- sampling ----


def test_sample_weight_is_eval_over_pdf(variant):
    import drjit as dr
    import mitsuba as mi

    spe, refl, tra = np.array([0.4, 0.3, 0.2]), 0.6, 0.25
    bsdf = _bsdf(dif=[0.5, 0.6, 0.7], spe=spe.tolist(), shi=20.0, reflection=refl, tra=tra)
    ctx = mi.BSDFContext()
    si = _si(_direction(50.0, 30.0))
    rng = np.random.default_rng(3)
    n = 20000
    bs, weight = bsdf.sample(
        ctx, si, mi.Float(rng.random(n)), mi.Point2f(rng.random(n), rng.random(n))
    )
    value, pdf = bsdf.eval_pdf(ctx, si, bs.wo)
    kind = np.array(bs.sampled_type)
    smooth = (kind & int(mi.BSDFFlags.Smooth)) != 0
    mirror = kind == int(mi.BSDFFlags.DeltaReflection)
    null = kind == int(mi.BSDFFlags.Null)
    assert smooth.sum() > 1000 and mirror.sum() > 1000 and null.sum() > 1000
    assert np.all(smooth | mirror | null)

    weight, value = _np(weight), _np(value)
    bs_pdf, pdf = np.array(bs.pdf), np.array(pdf)
    np.testing.assert_allclose(bs_pdf[smooth], pdf[smooth], rtol=1e-5)
    np.testing.assert_allclose(
        weight[smooth], value[smooth] / pdf[smooth, None], rtol=1e-4, atol=1e-7
    )
    # Delta lobes: weight * probability is the lobe's weight itself.
    np.testing.assert_allclose(
        weight[mirror] * bs_pdf[mirror, None],
        np.broadcast_to((1 - tra) * refl * spe, (mirror.sum(), 3)),
        rtol=1e-5,
    )
    np.testing.assert_allclose(weight[null] * bs_pdf[null, None], tra, rtol=1e-5)
    wi = np.array(si.wi).ravel()
    wo = _np(bs.wo)
    np.testing.assert_allclose(wo[mirror] - wi * [-1, -1, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(wo[null] + wi, 0.0, atol=1e-6)
    assert dr.all(bsdf.eval_null_transmission(si) == tra, axis=None)


def test_sample_weight_derivatives_come_from_the_bsdf_value_only(variant):
    import drjit as dr
    import mitsuba as mi

    tra = 0.2
    bsdf = _bsdf(dif=[0.5, 0.6, 0.7], spe=[0.4] * 3, shi=10.0, reflection=0.0, tra=tra)
    params = mi.traverse(bsdf)
    dr.enable_grad(params["dif"])
    params.update()
    ctx = mi.BSDFContext()
    si = _si(_direction(30.0))
    rng = np.random.default_rng(5)
    n = 4000
    bs, weight = bsdf.sample(
        ctx, si, mi.Float(rng.random(n)), mi.Point2f(rng.random(n), rng.random(n))
    )
    smooth = mi.Float((np.array(bs.sampled_type) & int(mi.BSDFFlags.Smooth)) != 0)
    dr.backward(dr.sum(weight * smooth, axis=None))
    # d(eval / pdf) / d(dif) with the sampling pdf held fixed.
    cos_o, pdf = np.array(bs.wo)[2], np.array(bs.pdf)
    expected = np.sum(np.array(smooth) * (1 - tra) * cos_o / np.pi / pdf)
    grad = np.array(dr.grad(params["dif"])).ravel()
    np.testing.assert_allclose(grad, expected, rtol=1e-4)


@pytest.mark.parametrize("shi", [0.0, 1.0, 30.0, 300.0])
@pytest.mark.parametrize("theta_i", [0.0, 45.0, 85.0])
def test_pdf_integrates_to_one_over_the_hemisphere(variant, shi, theta_i):
    import mitsuba as mi

    bsdf = _bsdf(dif=[0.3] * 3, spe=[0.8] * 3, shi=shi, reflection=0.0)
    rows, d_omega = _hemisphere_grid(1500, 1500)
    pdf = np.array(bsdf.pdf(mi.BSDFContext(), _si(_direction(theta_i)), _vectors(rows)))
    assert pdf.sum() * d_omega == pytest.approx(1.0, abs=2e-3)


def test_pdf_of_non_delta_part_with_delta_lobes_present(variant):
    import mitsuba as mi

    bsdf = _bsdf(dif=[0.3] * 3, spe=[0.8] * 3, shi=30.0, reflection=0.5, tra=0.4)
    rows, d_omega = _hemisphere_grid(1000, 1000)
    si, wo = _si(_direction(40.0)), _vectors(rows)
    p_diffuse, p_highlight, _, _ = [
        float(np.array(p)[0])
        for p in bsdf._lobe_probabilities(bsdf._lobes(mi.BSDFContext()))
    ]
    total = np.array(bsdf.pdf(mi.BSDFContext(), si, wo)).sum() * d_omega
    assert total == pytest.approx(p_diffuse + p_highlight, abs=2e-3)
    assert total < 0.9

    ctx = mi.BSDFContext()
    ctx.type_mask = +mi.BSDFFlags.Smooth
    assert np.array(bsdf.pdf(ctx, si, wo)).sum() * d_omega == pytest.approx(1.0, abs=2e-3)


@pytest.mark.parametrize(
    "props, theta_i",
    [
        ({"dif": [0.5] * 3, "spe": [0.5] * 3, "shi": 30.0}, 60.0),
        ({"dif": [0.1] * 3, "spe": [0.9] * 3, "shi": 200.0}, 85.0),
        ({"dif": [0.0] * 3, "spe": [0.9] * 3, "shi": 1.0}, 45.0),
    ],
)
def test_samples_follow_the_pdf_chi2(variant, props, theta_i, tmp_path, monkeypatch):
    import mitsuba as mi

    monkeypatch.chdir(tmp_path)  # a failing test writes chi2_data.py here
    sample, pdf = mi.chi2.BSDFAdapter(
        "omats1", {"type": "omats1", "reflection": 0.0, **props}, wi=_direction(theta_i)
    )
    test = mi.chi2.ChiSquareTest(
        domain=mi.chi2.SphericalDomain(), sample_func=sample, pdf_func=pdf, sample_dim=3
    )
    assert test.run(), test.messages


# ---- lobes and parameters ----


@pytest.mark.parametrize(
    "spe, reflection, present",
    [
        ([0.5] * 3, 1.0, True),
        ([0.0, 0.0, 0.1], 0.2, True),
        ([0.5] * 3, 0.0, False),
        ([0.0] * 3, 1.0, False),
    ],
)
def test_mirror_lobe_present_iff_reflection_times_spe(variant, spe, reflection, present):
    import mitsuba as mi

    bsdf = _bsdf(spe=spe, reflection=reflection)
    assert mi.has_flag(bsdf.flags(), mi.BSDFFlags.DeltaReflection) == present
    assert bsdf.component_count() == 2 + present
    assert not mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null)


def test_lobes_follow_parameter_updates(variant):
    import mitsuba as mi

    bsdf = _bsdf(spe=[0.5] * 3, reflection=0.0)
    params = mi.traverse(bsdf)
    assert set(params.keys()) == {"dif", "spe", "shi", "reflection", "tra"}
    for key in params.keys():
        assert params.flags(key) & mi.ParamFlags.NonDifferentiable == 0

    params["reflection"] = mi.Float(0.5)
    params["tra"] = mi.Float(0.3)
    params.update()
    assert mi.has_flag(bsdf.flags(), mi.BSDFFlags.DeltaReflection)
    assert mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null)
    assert bsdf.component_count() == 4

    params["tra"] = mi.Float(0.0)
    params.update()
    assert not mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null)
    assert bsdf.component_count() == 3


@pytest.mark.parametrize(
    "props",
    [{"dif": [0.5, -0.1, 0.5]}, {"shi": -1.0}, {"tra": 1.5}, {"reflection": float("nan")}],
)
def test_invalid_properties_raise(variant, props):
    with pytest.raises(Exception, match="omats1"):
        _bsdf(**props)


# ---- rendering ----


_POINT_LIGHT = {"type": "point", "position": [2.0, -3.0, 2.0], "intensity": 10.0}


def _sphere_scene(bsdf, *, res=32, spp=4, integrator=None, emitter=None):
    import mitsuba as mi

    return mi.load_dict(
        {
            "type": "scene",
            "integrator": integrator or {"type": "direct"},
            "sensor": {
                "type": "perspective",
                "fov": 35.0,
                "to_world": mi.ScalarTransform4f().look_at(
                    [0, -4, 0.5], [0, 0, 0], [0, 0, 1]
                ),
                "film": {
                    "type": "hdrfilm",
                    "width": res,
                    "height": res,
                    "rfilter": {"type": "box"},
                },
                "sampler": {"type": "independent", "sample_count": spp},
            },
            "sphere": {"type": "sphere", "bsdf": bsdf},
            "light": emitter or _POINT_LIGHT,
        }
    )


def test_render_with_dif_only_matches_builtin_diffuse(variant):
    import mitsuba as mi

    dif = [0.2, 0.5, 0.8]
    ours = np.array(mi.render(_sphere_scene({"type": "omats1", "dif": dif}), seed=3))
    diffuse = {"type": "diffuse", "reflectance": {"type": "rgb", "value": dif}}
    ref = np.array(mi.render(_sphere_scene(diffuse), seed=3))
    assert ref.max() > 0.1
    np.testing.assert_allclose(ours, ref, rtol=1e-4, atol=1e-6 * ref.max())


def test_transparency_is_alpha_blending(variant):
    import mitsuba as mi

    path = {"type": "path", "max_depth": 8}
    env = {"type": "constant", "radiance": 1.0}
    black = {"dif": [0.0] * 3, "spe": [0.0] * 3}

    def render(tra):
        bsdf = {"type": "omats1", **black, "tra": tra}
        return np.array(mi.render(_sphere_scene(bsdf, res=8, integrator=path, emitter=env)))

    np.testing.assert_allclose(render(1.0), 1.0, rtol=1e-6)
    # Front and back face each pass tra of the light: the centre shows tra**2.
    np.testing.assert_allclose(render(0.5)[3:5, 3:5], 0.25, rtol=1e-6)


def test_render_gradients_match_central_differences(variant):
    import drjit as dr
    import mitsuba as mi

    scene = _sphere_scene(
        {"type": "omats1", "dif": [0.4, 0.5, 0.6], "spe": [0.5, 0.4, 0.3], "shi": 20.0},
        res=16,
        spp=4,
    )
    params = mi.traverse(scene)
    keys = ["sphere.bsdf.dif", "sphere.bsdf.spe", "sphere.bsdf.shi"]
    start = {k: np.array(params[k]).ravel() for k in keys}
    weights = mi.TensorXf(np.random.default_rng(4).random((16, 16, 3)))
    seed_grad = 11  # mi.render computes gradients with this seed: the FD renders use it too

    def loss(image):
        return dr.sum(image * weights, axis=None)

    for key in keys:
        dr.enable_grad(params[key])
    params.update()
    dr.backward(loss(mi.render(scene, params, seed=1, seed_grad=seed_grad)))
    grads = {k: np.array(dr.grad(params[k])).ravel() for k in keys}
    for key in keys:
        dr.disable_grad(params[key])

    def set_value(key, value):
        params[key] = (mi.Color3f if value.size == 3 else mi.Float)(*value.tolist())
        params.update()

    steps = {"sphere.bsdf.dif": 0.02, "sphere.bsdf.spe": 0.02, "sphere.bsdf.shi": 0.2}
    for key, h in steps.items():
        for c in range(start[key].size):
            values = []
            for sign in (1, -1):
                value = start[key].copy()
                value[c] += sign * h
                set_value(key, value)
                values.append(float(loss(mi.render(scene, seed=seed_grad)).numpy()))
            set_value(key, start[key])
            fd = (values[0] - values[1]) / (2 * h)
            assert grads[key][c] == pytest.approx(fd, rel=2e-3), (key, c)
    assert abs(grads["sphere.bsdf.shi"][0]) > 1e-4


def test_parameter_updates_do_not_recompile(variant):
    import drjit as dr
    import mitsuba as mi

    scene = _sphere_scene(
        {"type": "omats1", "spe": [0.2] * 3, "reflection": 0.5, "tra": 0.2}, res=8, spp=1
    )
    params = mi.traverse(scene)

    def kernel_hashes():
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory):
            mi.render(scene, seed=0).numpy()
            return [k["hash"] for k in dr.kernel_history([dr.KernelType.JIT])]

    first = kernel_hashes()
    params["sphere.bsdf.dif"] = mi.Color3f(0.3, 0.4, 0.5)
    params["sphere.bsdf.spe"] = mi.Color3f(0.1, 0.2, 0.3)
    params["sphere.bsdf.shi"] = mi.Float(12.0)
    params["sphere.bsdf.reflection"] = mi.Float(0.8)
    params["sphere.bsdf.tra"] = mi.Float(0.6)
    params.update()
    assert first and kernel_hashes() == first
