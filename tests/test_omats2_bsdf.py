"""Tests of the OMATS2 BSDF plugin ``omats2`` (forward/omats2_bsdf.py)."""

import itertools

import numpy as np
import pytest

from bsdf_points import COLORS, INTERIOR


def _plugin_dict(params):
    import mitsuba as mi

    d = {"type": "omats2"}
    for name, value in params.items():
        d[name] = mi.ScalarColor3f(*value) if name in COLORS else float(value)
    return d


def _bsdf(**params):
    import mitsuba as mi

    return mi.load_dict(_plugin_dict(params))


def _vectors(rows):
    import mitsuba as mi

    rows = np.atleast_2d(np.asarray(rows, dtype=np.float32))
    return mi.Vector3f(rows[:, 0], rows[:, 1], rows[:, 2])


def _si(wi_rows):
    import drjit as dr
    import mitsuba as mi

    wi = _vectors(wi_rows)
    si = dr.zeros(mi.SurfaceInteraction3f, dr.width(wi))
    si.wi = wi
    return si


def _np(value):
    """Dr.Jit array -> NumPy, samples first: (n,) or (n, channels)."""
    return np.array(value).T


def _direction(cos_theta, phi=0.0):
    s = np.sqrt(1.0 - cos_theta**2)
    return np.array([s * np.cos(phi), s * np.sin(phi), cos_theta])


def _random_hemisphere(rng, n):
    rows = rng.normal(size=(n, 3))
    rows[:, 2] = np.abs(rows[:, 2]) + 1e-3
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def _eval(bsdf, wi, wo, ctx=None):
    import mitsuba as mi

    ctx = mi.BSDFContext() if ctx is None else ctx
    value, pdf = bsdf.eval_pdf(ctx, _si(wi), _vectors(wo))
    return _np(value), _np(pdf)


def _sample(bsdf, cos_i, n, seed):
    """``n`` BSDF samples at incidence ``cos_i``: (weight, wo, pdf) as NumPy."""
    import mitsuba as mi

    rng = np.random.default_rng(seed)
    u = rng.random((3, n), dtype=np.float32)
    si = _si(np.tile(_direction(cos_i), (n, 1)))
    bs, weight = bsdf.sample(mi.BSDFContext(), si, mi.Float(u[0]), mi.Point2f(u[1], u[2]))
    return _np(weight), _np(bs.wo), _np(bs.pdf)


# ---- energy ----

CORNERS = [
    dict(roughness=r, metallic=m, **layers)
    for r, m in itertools.product([0.0, 1.0], [0.0, 1.0])
    for layers in [
        {},
        {"clearcoat": 1.0, "clearcoat_roughness": 0.0},
        {"sheen": 1.0, "sheen_roughness": 0.0},
        {"sheen": 1.0, "sheen_roughness": 1.0},
        {"clearcoat": 1.0, "clearcoat_roughness": 0.0, "sheen": 1.0, "sheen_roughness": 0.0},
    ]
]


@pytest.mark.parametrize("params", CORNERS, ids=lambda p: ",".join(f"{k}={v}" for k, v in p.items()))
def test_white_furnace_albedo_at_most_one(variant, params):
    """Monte Carlo albedo of a white material (sample weights) stays <= 1.

    The smooth dielectric is checked at near-normal incidence only: glTF's
    fresnel_mix gains energy at oblique incidence by design, see
    test_dielectric_excess_is_the_gltf_model. Grazing incidence stops at cos
    0.15: the Charlie Lambda fit gains energy below about 0.05 (see _sheen_table).
    """
    bsdf = _bsdf(base_color=(1, 1, 1), **params)
    smooth_dielectric = params["metallic"] == 0.0 and params["roughness"] == 0.0
    cosines = [1.0, 0.8] if smooth_dielectric else [1.0, 0.8, 0.45, 0.15]
    n = 1 << 17
    for cos_i in cosines:
        weight, _, _ = _sample(bsdf, cos_i, n, seed=1)
        assert np.isfinite(weight).all() and (weight >= 0).all()
        albedo = weight.mean(axis=0)
        noise = weight.std(axis=0) / np.sqrt(n)
        # 1e-3: accuracy of the tabulated sheen albedo (bilinear lookup).
        assert (albedo <= 1.0 + 4 * noise + 1e-3).all(), (cos_i, albedo, noise)


@pytest.mark.parametrize("coat", [False, True])
def test_white_smooth_metal_reflects_everything(variant, coat):
    """A white mirror metal (Schlick F = 1) reflects 1, with or without a
    smooth coat (coat and base share the Fresnel weight exactly)."""
    layers = {"clearcoat": 1.0, "clearcoat_roughness": 0.0} if coat else {}
    bsdf = _bsdf(base_color=(1, 1, 1), metallic=1.0, roughness=0.0, **layers)
    for cos_i in [1.0, 0.7, 0.3, 0.1]:
        weight, _, _ = _sample(bsdf, cos_i, 1 << 14, seed=2)
        np.testing.assert_allclose(weight.mean(axis=0), 1.0, atol=1e-3)


def test_dielectric_excess_is_the_gltf_model(variant):
    """At oblique incidence a smooth white dielectric reflects more than 1:
    fresnel_mix weights the diffuse by 1 - F(V.H) per direction, not by the
    specular lobe's albedo. Its albedo matches glTF appendix B computed here
    independently: F(cos_i) for the mirror plus the integral of
    (1 - F(V.H)) cos_o / pi."""
    cos_i = 0.5
    n = 1000
    mu, phi = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n * np.pi, indexing="ij")
    s = np.sqrt(1 - mu**2)
    wo = np.stack([s * np.cos(phi), s * np.sin(phi), mu])
    h = wo + _direction(cos_i)[:, None, None]
    h /= np.linalg.norm(h, axis=0)
    fresnel_vh = 0.04 + 0.96 * (1 - np.einsum("i,ijk->jk", _direction(cos_i), h)) ** 5
    diffuse = np.mean((1 - fresnel_vh) * mu) * 2.0  # 2 pi / pi
    expected = 0.04 + 0.96 * (1 - cos_i) ** 5 + diffuse
    assert expected > 1.02

    weight, _, _ = _sample(_bsdf(base_color=(1, 1, 1), roughness=0.0), cos_i, 1 << 17, seed=3)
    np.testing.assert_allclose(weight.mean(axis=0), expected, rtol=2e-3)


@pytest.mark.parametrize("sheen_roughness", [0.3, 1.0])
def test_sheen_albedo_table_matches_the_lobe(variant, sheen_roughness):
    """The sheen lobe alone (component 1 of a metal: no Lambert) reflects the
    tabulated albedo E(cos_i) that scales the base."""
    import mitsuba as mi

    from omats_fit.forward import _sheen_table

    bsdf = _bsdf(metallic=1.0, sheen=1.0, sheen_roughness=sheen_roughness)
    n = 1000
    mu, phi = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n * np.pi, indexing="ij")
    s = np.sqrt(1 - mu**2)
    wo = np.stack([s * np.cos(phi), s * np.sin(phi), mu], axis=-1).reshape(-1, 3)
    ctx = mi.BSDFContext()
    ctx.component = 1
    for cos_i in [0.2, 0.5, 0.9]:
        value, _ = _eval(bsdf, np.tile(_direction(cos_i), (len(wo), 1)), wo, ctx)
        albedo = value[:, 0].mean() * 2 * np.pi
        exact = _sheen_table.directional_albedo(np.array([cos_i]), sheen_roughness)[0]
        np.testing.assert_allclose(albedo, exact, atol=2e-3)


def test_sheen_table_quadrature(variant):
    """The half-vector quadrature agrees with a brute-force grid over wi."""
    from omats_fit.forward import _sheen_table as st

    n = 2000
    mu_i, phi = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n * np.pi, indexing="ij")
    s = np.sqrt(1 - mu_i**2)
    wi = np.stack([s * np.cos(phi), s * np.sin(phi), mu_i])
    for mu, rho in [(0.1, 0.1), (0.4, 0.5), (0.9, 1.0)]:
        h = wi + _direction(mu)[:, None, None]
        h /= np.linalg.norm(h, axis=0)
        r = st.sheen_r(rho)
        f = st.charlie_d(h[0] ** 2 + h[1] ** 2, r) * st.charlie_vis(mu_i, mu, r) * mu_i
        brute_force = f.mean() * 2 * np.pi
        np.testing.assert_allclose(st.directional_albedo(np.array([mu]), rho)[0], brute_force, atol=1e-3)


# ---- eval ----


def test_reciprocal_and_nonnegative(variant):
    """f(wi, wo) = f(wo, wi) without a coat; eval includes cos(theta_o)."""
    rng = np.random.default_rng(4)
    wi, wo = _random_hemisphere(rng, 4000), _random_hemisphere(rng, 4000)
    params = {k: v for k, v in INTERIOR.items() if not k.startswith("clearcoat")}
    for roughness in [0.05, 0.35, 1.0]:
        bsdf = _bsdf(**{**params, "roughness": roughness})
        f_io = _eval(bsdf, wi, wo)[0] / wo[:, 2:]
        f_oi = _eval(bsdf, wo, wi)[0] / wi[:, 2:]
        assert (f_io > 0).all()
        np.testing.assert_allclose(f_io, f_oi, rtol=2e-4, atol=1e-7)


def test_coat_eval_is_the_adjoint_in_importance_mode(variant):
    """The coat's Fresnel weight uses the view direction, which is wi in
    radiance and wo in importance transport: f_radiance(wi, wo) = f_importance(wo, wi)."""
    import mitsuba as mi

    rng = np.random.default_rng(5)
    wi, wo = _random_hemisphere(rng, 4000), _random_hemisphere(rng, 4000)
    bsdf = _bsdf(**INTERIOR)
    f_rad = _eval(bsdf, wi, wo)[0] / wo[:, 2:]
    f_imp = _eval(bsdf, wo, wi, mi.BSDFContext(mi.TransportMode.Importance))[0] / wi[:, 2:]
    np.testing.assert_allclose(f_rad, f_imp, rtol=2e-4, atol=1e-7)
    f_rev = _eval(bsdf, wo, wi)[0] / wi[:, 2:]
    assert np.abs(f_rad - f_rev).max() > 1e-3  # glTF's coat is not reciprocal


def test_below_the_surface_is_zero(variant):
    rng = np.random.default_rng(6)
    up, down = _random_hemisphere(rng, 500), -_random_hemisphere(rng, 500)
    bsdf = _bsdf(**INTERIOR)
    for wi, wo in [(up, down), (down, up), (down, down)]:
        value, pdf = _eval(bsdf, wi, wo)
        assert (value == 0).all() and (pdf == 0).all()


def test_lambert_part_is_one_minus_fresnel_times_diffuse(variant):
    """Component 1 (diffuse) of a dielectric is (1 - F(V.H)) times Mitsuba's
    ``diffuse`` BSDF: Schlick F with F0 = 0.04, computed here."""
    import mitsuba as mi

    rng = np.random.default_rng(7)
    wi, wo = _random_hemisphere(rng, 2000), _random_hemisphere(rng, 2000)
    color = (0.7, 0.4, 0.2)
    ctx = mi.BSDFContext()
    ctx.component = 1
    value, _ = _eval(_bsdf(base_color=color, roughness=0.35), wi, wo, ctx)
    diffuse = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": color}})
    lambert, _ = _eval(diffuse, wi, wo)
    h = (wi + wo) / np.linalg.norm(wi + wo, axis=1, keepdims=True)
    fresnel = 0.04 + 0.96 * (1 - np.sum(wi * h, axis=1, keepdims=True)) ** 5
    np.testing.assert_allclose(value, (1 - fresnel) * lambert, rtol=1e-5, atol=1e-8)


def _g_separable_and_correlated(alpha, wi, wo):
    import mitsuba as mi

    distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True)
    h = (wi + wo) / np.linalg.norm(wi + wo, axis=1, keepdims=True)
    g1_i = _np(distr.smith_g1(_vectors(wi), _vectors(h)))
    g1_o = _np(distr.smith_g1(_vectors(wo), _vectors(h)))
    lam_i, lam_o = 1 / g1_i - 1, 1 / g1_o - 1
    return g1_i * g1_o, 1 / (1 + lam_i + lam_o)


@pytest.mark.parametrize("roughness", [0.1, 0.5, 1.0])
def test_white_metal_is_roughconductor_with_height_correlated_g(variant, roughness):
    """A white metal (Schlick F = 1) equals ``roughconductor`` with material
    "none" (F = 1) once Mitsuba's separable Smith G is swapped for glTF's
    height-correlated G2 = 1 / (1 + Lambda_i + Lambda_o)."""
    import mitsuba as mi

    rng = np.random.default_rng(8)
    wi, wo = _random_hemisphere(rng, 3000), _random_hemisphere(rng, 3000)
    alpha = roughness**2
    ours, _ = _eval(_bsdf(metallic=1.0, roughness=roughness), wi, wo)
    rc = mi.load_dict({"type": "roughconductor", "distribution": "ggx", "alpha": alpha, "material": "none"})
    theirs, _ = _eval(rc, wi, wo)
    g_sep, g_hc = _g_separable_and_correlated(alpha, wi, wo)
    np.testing.assert_allclose(ours, theirs * (g_hc / g_sep)[:, None], rtol=2e-4, atol=1e-6)


def test_sheen_lobe_and_albedo_scaling(variant):
    """The sheen lobe is sheen * sheen_color * D_c * V_c (the NumPy reference
    formulas), and it scales the base by 1 - sheen max3(sheen_color) max(E_i, E_o),
    with E read from the table at its nodes."""
    import mitsuba as mi

    from omats_fit.forward import _sheen_table as st

    table = st.albedo_table()
    n_mu, n_rho = st.TABLE_SHAPE
    j = 14  # a roughness node
    rho = j / (n_rho - 1)
    k_i, k_o = np.meshgrid(np.arange(3, n_mu), np.arange(5, n_mu, 3), indexing="ij")
    cos_i, cos_o = (k_i.ravel() / (n_mu - 1)) ** 2, (k_o.ravel() / (n_mu - 1)) ** 2
    wi = np.stack([_direction(c) for c in cos_i])
    wo = np.stack([_direction(c, 2.0) for c in cos_o])
    sheen, color = 0.8, np.array([0.5, 0.9, 0.3])
    params = dict(base_color=(0.6, 0.5, 0.4), roughness=0.4, metallic=0.2)
    with_sheen = _bsdf(**params, sheen=sheen, sheen_color=tuple(color), sheen_roughness=rho)
    glossy, diffuse = mi.BSDFContext(), mi.BSDFContext()
    glossy.component, diffuse.component = 0, 1

    scale = 1 - sheen * color.max() * np.maximum(table[k_i.ravel(), j], table[k_o.ravel(), j])
    base = _eval(_bsdf(**params), wi, wo, glossy)[0]
    ours = _eval(with_sheen, wi, wo, glossy)[0]
    np.testing.assert_allclose(ours, base * scale[:, None], rtol=2e-4, atol=1e-7)

    h = (wi + wo) / np.linalg.norm(wi + wo, axis=1, keepdims=True)
    r = st.sheen_r(rho)
    charlie = st.charlie_d(h[:, 0] ** 2 + h[:, 1] ** 2, r) * st.charlie_vis(cos_i, cos_o, r)
    lobe = sheen * color * (charlie * cos_o)[:, None]
    lambert = _eval(_bsdf(**params), wi, wo, diffuse)[0] * scale[:, None]
    np.testing.assert_allclose(_eval(with_sheen, wi, wo, diffuse)[0], lobe + lambert, rtol=1e-3, atol=1e-7)


def test_textured_base_color(variant):
    """base_color accepts a nested texture; traverse exposes its parameters."""
    import mitsuba as mi

    color = [0.3, 0.6, 0.1]
    rgb = {"type": "rgb", "value": color}
    textured = mi.load_dict({"type": "omats2", "base_color": {"type": "checkerboard", "color0": rgb, "color1": rgb}})
    rng = np.random.default_rng(9)
    wi, wo = _random_hemisphere(rng, 100), _random_hemisphere(rng, 100)
    uniform = _bsdf(base_color=tuple(color))
    np.testing.assert_allclose(_eval(textured, wi, wo)[0], _eval(uniform, wi, wo)[0], rtol=1e-6)
    assert {"base_color.color0.value", "base_color.color1.value"} <= set(mi.traverse(textured).keys())


# ---- sampling ----


@pytest.mark.parametrize(
    "params",
    [
        INTERIOR,
        {**INTERIOR, "roughness": 0.0, "clearcoat_roughness": 0.0, "sheen_roughness": 0.0},
        {"metallic": 1.0, "roughness": 0.2},
    ],
    ids=["interior", "smooth", "metal"],
)
def test_sample_weight_is_eval_over_pdf(variant, params):
    bsdf = _bsdf(**params)
    for cos_i in [0.9, 0.3]:
        weight, wo, pdf = _sample(bsdf, cos_i, 20000, seed=10)
        value, pdf_eval = _eval(bsdf, np.tile(_direction(cos_i), (len(wo), 1)), wo)
        ok = pdf > 0
        assert ok.mean() > 0.9
        np.testing.assert_allclose(pdf[ok], pdf_eval[ok], rtol=1e-4)
        np.testing.assert_allclose(weight[ok], value[ok] / pdf[ok, None], rtol=1e-4, atol=1e-7)
        assert (weight[~ok] == 0).all()


def _sphere_integral(fn, n_theta=1200, n_phi=600):
    """Midpoint rule over the full sphere for a function of direction rows."""
    theta = (np.arange(n_theta) + 0.5) / n_theta * np.pi
    phi = (np.arange(n_phi) + 0.5) / n_phi * 2 * np.pi
    t, p = [a.ravel() for a in np.meshgrid(theta, phi, indexing="ij")]
    rows = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=1)
    return np.sum(fn(rows) * np.sin(t)) * (np.pi / n_theta) * (2 * np.pi / n_phi)


@pytest.mark.parametrize("cos_i", [1.0, 0.5])
def test_pdf_integrates_to_at_most_one(variant, cos_i):
    """Over the sphere the pdf integrates to <= 1 (visible-normal samples that
    leave the hemisphere are lost), to ~1 at normal incidence, and to 1 for
    the cosine lobe alone (diffuse component)."""
    import mitsuba as mi

    bsdf = _bsdf(**INTERIOR)
    wi = _direction(cos_i)
    total = _sphere_integral(lambda wo: _eval(bsdf, np.tile(wi, (len(wo), 1)), wo)[1])
    assert total <= 1.0 + 2e-3
    if cos_i == 1.0:
        assert total >= 0.99
    ctx = mi.BSDFContext()
    ctx.component = 1
    cosine = _sphere_integral(lambda wo: _eval(bsdf, np.tile(wi, (len(wo), 1)), wo, ctx)[1])
    np.testing.assert_allclose(cosine, 1.0, atol=2e-3)


@pytest.mark.parametrize(
    "params",
    [INTERIOR, {"metallic": 0.5, "roughness": 0.6, "sheen": 1.0, "sheen_roughness": 0.8}],
    ids=["all", "sheen"],
)
def test_chi2(variant, params):
    import mitsuba as mi

    sample_func, pdf_func = mi.chi2.BSDFAdapter("omats2", _plugin_dict(params), wi=_direction(0.6).tolist())
    chi2 = mi.chi2.ChiSquareTest(
        domain=mi.chi2.SphericalDomain(),
        sample_func=sample_func,
        pdf_func=pdf_func,
        sample_dim=3,
        sample_count=400_000,
    )
    assert chi2.run(), chi2.messages


# ---- rendering ----


def _point(position, intensity):
    return {"type": "point", "position": position, "intensity": {"type": "rgb", "value": intensity}}


# A key light and a rim light behind the sphere, which lights grazing angles.
LIGHTS = {"key": _point([3.0, -4.0, 2.5], 30.0), "rim": _point([-3.0, 3.5, 1.0], 20.0)}


def _scene(bsdf, *, res=32, spp=16, integrator="prb", env=False, lights=LIGHTS):
    """A unit sphere seen from 5 m; prb is limited to direct light."""
    import mitsuba as mi

    d = {
        "type": "scene",
        "integrator": {"type": "prb", "max_depth": 2} if integrator == "prb" else {"type": integrator},
        "sensor": {
            "type": "perspective",
            "fov": 28,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, -5, 0.8], target=[0, 0, 0], up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": spp},
        },
        "sample": {"type": "sphere", "bsdf": bsdf},
        **lights,
    }
    if env:
        d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": 0.5}}
    return mi.load_dict(d)


def _render(scene, seed=0, spp=0):
    """A primal render as NumPy; ``spp=0`` keeps the scene's sample count."""
    import mitsuba as mi

    return np.array(mi.render(scene, seed=seed, spp=spp), dtype=np.float64)


def test_render_diffuse_part_matches_builtin_diffuse(variant):
    """The base-colour-dependent part of a dielectric image, I(c) - I(0), is
    (1 - F(V.H)) times Mitsuba's ``diffuse`` image (the specular part does not
    depend on the base colour and cancels). With the light 45 deg from the
    camera V.H > 0.92 on the whole sphere, so 0.95998 < 1 - F <= 0.96."""
    color = (0.7, 0.4, 0.2)
    bsdfs = [
        _plugin_dict({"base_color": color, "roughness": 0.5}),
        _plugin_dict({"base_color": (0, 0, 0), "roughness": 0.5}),
        {"type": "diffuse", "reflectance": {"type": "rgb", "value": color}},
    ]
    lights = {"key": _point([3.5, -3.5, 0.8], 30.0)}
    images = [_render(_scene(b, res=64, integrator="direct", lights=lights), seed=3) for b in bsdfs]
    ours, lambert = images[0] - images[1], images[2]
    lit = lambert > 1e-3 * lambert.max()
    np.testing.assert_allclose(ours[lit], 0.96 * lambert[lit], rtol=1e-4)


def test_render_white_metal_matches_roughconductor(variant):
    """White metal vs ``roughconductor`` (GGX, same alpha, F = 1) on a 64x64
    sphere under two point lights, same seed. They differ only by glTF's
    height-correlated G2 vs Mitsuba's separable G1 G1, a ratio of
    1 + Lambda_i Lambda_o / (1 + Lambda_i + Lambda_o) >= 1 that stays below
    1 % at alpha = 0.09 (0.75 % at the silhouette's grazing pixels)."""

    roughness = 0.3
    images = []
    for bsdf in [
        _plugin_dict({"metallic": 1.0, "roughness": roughness}),
        {"type": "roughconductor", "distribution": "ggx", "alpha": roughness**2, "material": "none"},
    ]:
        scene = _scene(bsdf, res=64, spp=16, integrator="direct")
        images.append(_render(scene, seed=4))
    ours, theirs = images
    lit = theirs > 1e-3 * theirs.max()
    assert lit.sum() > 500
    np.testing.assert_allclose(ours[lit], theirs[lit], rtol=1e-2)
    np.testing.assert_allclose(ours.sum(), theirs.sum(), rtol=1e-3)
    assert (ours >= theirs * (1 - 1e-5)).all()  # G2 >= G1 G1


# ---- parameters and gradients ----


def test_traverse_exposes_only_given_lobes(variant):
    import mitsuba as mi

    base = {"base_color", "metallic", "roughness"}
    assert set(mi.traverse(_bsdf()).keys()) == base
    assert set(mi.traverse(_bsdf(clearcoat=0.0)).keys()) == base | {"clearcoat", "clearcoat_roughness"}
    assert set(mi.traverse(_bsdf(sheen=0.0)).keys()) == base | {"sheen", "sheen_color", "sheen_roughness"}
    params = mi.traverse(_bsdf(**INTERIOR))
    assert set(params.keys()) == set(INTERIOR)
    assert not any(params.flags(k) & mi.ParamFlags.NonDifferentiable for k in params.keys())


def test_lobe_parameters_without_weight_are_rejected(variant):
    # mi.load_dict re-raises the plugin's ValueError as a RuntimeError.
    with pytest.raises(RuntimeError, match='"sheen_color" was given without "sheen"'):
        _bsdf(sheen_color=(1, 1, 1))
    with pytest.raises(RuntimeError, match='"clearcoat_roughness" was given without "clearcoat"'):
        _bsdf(clearcoat_roughness=0.2)


def test_parameter_update_reuses_kernels(variant):
    """Parameters are opaque: new values through mi.traverse compile nothing."""
    import drjit as dr
    import mitsuba as mi

    scene = _scene(_plugin_dict(INTERIOR), res=16, spp=4, env=True)
    params = mi.traverse(scene)
    _render(scene)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()  # clear
        for name, value in INTERIOR.items():
            _set(params, name, 0.5 * np.array(value))
        params.update()
        image = _render(scene)
        kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert np.isfinite(image).all()
    assert kernels and all(k["cache_hit"] for k in kernels)


def _set(params, name, value):
    key = f"sample.bsdf.{name}"
    params[key] = type(params[key])(*map(float, value)) if name in COLORS else float(value)


def _forward_gradient(scene, params, name, tangent, seed, spp):
    import drjit as dr

    key = f"sample.bsdf.{name}"
    value = params[key]
    dr.enable_grad(value)
    params.update()
    dr.set_grad(value, type(value)(*map(float, tangent)) if name in COLORS else float(tangent))
    try:
        tangent = scene.integrator().render_forward(scene, params=params, seed=seed, spp=spp)
        return np.array(tangent, dtype=np.float64)
    finally:
        dr.disable_grad(value)
        params.update()


# Directions of the derivative for the colours (channels differ, so
# max3(sheen_color) has a unique argmax).
TANGENTS = {"base_color": (1.0, 0.5, 0.25), "sheen_color": (0.3, 1.0, 0.6)}
NEAR_BOUNDS = {
    "base_color": (0.98, 0.95, 0.9),
    "metallic": 0.98,
    "roughness": 0.02,
    "clearcoat": 0.98,
    "clearcoat_roughness": 0.03,
    "sheen": 0.98,
    "sheen_color": (0.97, 0.99, 0.95),
    "sheen_roughness": 0.05,
}


@pytest.mark.parametrize("where", ["interior", "near_bounds"])
@pytest.mark.parametrize("integrator", ["prb", "direct"])
def test_forward_gradients_match_finite_differences(variant, integrator, where):
    """Forward-mode AD vs central differences, common random numbers. With
    point lights only, each sample's value is a smooth function of the
    parameters, so the two agree up to the O(h^2) error of the differences."""
    import mitsuba as mi

    scene = _scene(_plugin_dict(INTERIOR), res=32, spp=8, integrator=integrator)
    params = mi.traverse(scene)
    seed, spp = 11, 8
    for name in INTERIOR:
        point = INTERIOR[name] if where == "interior" else NEAR_BOUNDS[name]
        for n, v in INTERIOR.items():
            _set(params, n, v)
        _set(params, name, point)
        params.update()
        tangent = np.array(TANGENTS.get(name, 1.0))
        ad = _forward_gradient(scene, params, name, tuple(tangent) if name in COLORS else 1.0, seed, spp)
        h = min(1e-3, 0.01 * float(np.min(point)))
        images = []
        for sign in (1, -1):
            _set(params, name, np.asarray(point) + sign * h * tangent)
            params.update()
            images.append(_render(scene, seed=seed, spp=spp))
        fd = (images[0] - images[1]) / (2 * h)
        assert np.isfinite(ad).all()
        scale = np.linalg.norm(fd)
        assert scale > 0, name
        # Observed: <= 6.5e-4 (roughness 0.02).
        assert np.linalg.norm(ad - fd) <= 5e-3 * scale, (name, np.linalg.norm(ad - fd) / scale)


@pytest.mark.parametrize("integrator", ["prb", "direct"])
def test_gradients_are_unbiased_under_an_environment(variant, integrator):
    """Under a constant environment (BSDF and emitter sampling, MIS) the
    forward-mode derivative with respect to metallic, which moves the lobe
    selection, agrees with finite differences in expectation. (Differentiating
    through the lobe choice gave 3x the true value with ``direct``.)"""
    import mitsuba as mi

    params_ = {"base_color": (0.5, 0.5, 0.5), "metallic": 0.0, "roughness": 0.3}
    scene = _scene(_plugin_dict(params_), res=16, spp=16, integrator=integrator, env=True, lights={})
    params = mi.traverse(scene)
    seeds, spp, h = range(8), 512, 0.02
    ad = [_forward_gradient(scene, params, "metallic", 1.0, 100 + s, spp).sum() for s in seeds]
    fd = []
    for s in seeds:
        sums = []
        for sign in (1, -1):
            _set(params, "metallic", sign * h)
            params.update()
            sums.append(_render(scene, seed=200 + s, spp=spp).sum())
        fd.append((sums[0] - sums[1]) / (2 * h))
    error = np.sqrt((np.var(ad, ddof=1) + np.var(fd, ddof=1)) / len(seeds))
    assert abs(np.mean(ad) - np.mean(fd)) < 4 * error, (np.mean(ad), np.mean(fd), error)
    assert error < 0.1 * abs(np.mean(fd))  # enough power to see a bias of 40 %


def test_reverse_mode_matches_forward_mode(variant):
    """One reverse pass gives the same parameter gradients as forward passes."""
    import drjit as dr
    import mitsuba as mi

    scene = _scene(_plugin_dict(INTERIOR), res=16, spp=4)
    params = mi.traverse(scene)
    seed = 12
    rng = np.random.default_rng(13)
    weights = rng.random((16, 16, 3))
    keys = [f"sample.bsdf.{n}" for n in INTERIOR]
    for key in keys:
        dr.enable_grad(params[key])
    params.update()
    image = mi.render(scene, params, seed=0, seed_grad=seed, spp=4)
    dr.backward(dr.sum(image * mi.TensorXf(weights.astype(np.float32)), axis=None))
    reverse = {n: np.array(dr.grad(params[k])).ravel() for n, k in zip(INTERIOR, keys)}
    for key in keys:
        dr.disable_grad(params[key])
    params.update()
    for name in INTERIOR:
        channels = range(3) if name in COLORS else [None]
        for c in channels:
            tangent = tuple(float(i == c) for i in range(3)) if c is not None else 1.0
            forward = np.sum(_forward_gradient(scene, params, name, tangent, seed, 4) * weights)
            np.testing.assert_allclose(reverse[name][c or 0], forward, rtol=2e-3, atol=1e-6, err_msg=name)


def _corner(color, metallic, roughness, layer, layer_roughness):
    """A corner of the parameter box; both layers share weight and roughness."""
    return {
        "base_color": color,
        "metallic": metallic,
        "roughness": roughness,
        "clearcoat": layer,
        "clearcoat_roughness": layer_roughness,
        "sheen": layer,
        "sheen_color": color,
        "sheen_roughness": layer_roughness,
    }


CORNER_POINTS = [
    _corner((1, 1, 1), 0.0, 0.0, 1.0, 0.0),
    _corner((0, 0, 0), 1.0, 0.0, 0.0, 0.0),
    _corner((1, 1, 1), 1.0, 1.0, 1.0, 1.0),
    _corner((0, 0, 0), 0.0, 1.0, 0.0, 1.0),
]


@pytest.mark.parametrize("integrator", ["prb", "direct"])
def test_corners_are_finite_in_values_and_gradients(variant, integrator, image_and_gradients):
    """At the corners of the parameter box (roughnesses exactly 0 included),
    under point lights and a constant environment, the image and its forward
    and reverse derivatives with respect to every parameter are finite."""
    import mitsuba as mi

    scene = _scene(_plugin_dict(INTERIOR), res=16, spp=8, integrator=integrator, env=True)
    params = mi.traverse(scene)
    keys = [f"sample.bsdf.{n}" for n in INTERIOR]
    for point in CORNER_POINTS:
        for n, v in point.items():
            _set(params, n, v)
        image, tangent, grads = image_and_gradients(scene, params, keys)
        assert np.isfinite(image).all(), point
        assert np.isfinite(tangent).all(), point
        assert all(np.isfinite(g).all() for g in grads), point


def test_shipped_sheen_albedo_table_is_current():
    """forward/sheen_albedo.npy is compute_albedo_table()'s output: regenerate
    it with np.save(TABLE_FILE, compute_albedo_table()) after changing the lobe."""
    from omats_fit.forward import _sheen_table as st

    np.testing.assert_allclose(np.load(st.TABLE_FILE), st.compute_albedo_table(), rtol=1e-6, atol=1e-7)
