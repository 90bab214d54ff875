"""OMATS2 material type Common as the Mitsuba BSDF plugin ``"omats2"``.

The model is the glTF 2.0 metallic-roughness BRDF (specification appendix B)
with the KHR_materials_sheen and KHR_materials_clearcoat layers, stacked as
glTF stacks them: clearcoat over sheen over the base. Import this module only
after a Mitsuba variant is set; :func:`forward.use_variant` does both.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from . import _sheen_table
from .constants import ALPHA_MIN, F0_DIELECTRIC

# Cosines are clamped to this in the formulas. Masked-out lanes are replaced
# by the normal beforehand, so every lane stays finite and cannot turn a zero
# adjoint into NaN (0 * inf) in reverse mode.
_COS_EPS = 1e-6

#: ``BSDFContext.component`` when every component is enabled.
_ALL_COMPONENTS = 0xFFFFFFFF


def _schlick_weight(cos_theta):
    """``(1 - cos)^5``, the angular part of Schlick's Fresnel approximation."""
    c = 1.0 - cos_theta
    c2 = c * c
    return c2 * c2 * c


def _schlick_dielectric(cos_theta):
    return F0_DIELECTRIC + (1.0 - F0_DIELECTRIC) * _schlick_weight(cos_theta)


def _ggx_alpha(roughness, alpha_min=ALPHA_MIN):
    return dr.maximum(dr.square(roughness), alpha_min)


def _ggx_d(cos2_h, sin2_h, alpha2):
    """GGX / Trowbridge-Reitz D, written with sin^2 for float32 accuracy."""
    return alpha2 * dr.inv_pi / dr.square(sin2_h + cos2_h * alpha2)


def _ggx_vis(cos_i, cos_o, alpha2):
    """Height-correlated Smith visibility ``G2 / (4 cos_i cos_o)`` of glTF."""
    root_i = dr.sqrt(dr.fma(dr.square(cos_i), 1.0 - alpha2, alpha2))
    root_o = dr.sqrt(dr.fma(dr.square(cos_o), 1.0 - alpha2, alpha2))
    return 0.5 / (cos_o * root_i + cos_i * root_o)


def _vndf_pdf(alpha, wi, wo, h):
    """Solid-angle density of ``wo = reflect(wi, m)`` with ``m`` drawn from the
    visible normals of GGX, as ``mi.MicrofacetDistribution`` samples them."""
    distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True)
    return distr.pdf(wi, h) / (4.0 * dr.dot(wo, h))


def _charlie_d(sin2_h, r):
    """Charlie sheen distribution ``(2 + 1/r) sin(theta_h)^(1/r) / (2 pi)``."""
    inv_r = dr.rcp(r)
    # The floor keeps log(0) out of the derivative with respect to r.
    return (2.0 + inv_r) * dr.power(dr.maximum(sin2_h, 1e-12), 0.5 * inv_r) * (0.5 * dr.inv_pi)


def _charlie_lambda(cos_theta, r):
    """The fitted Smith ``Lambda`` of the Charlie distribution (glTF sheen)."""
    t = dr.square(1.0 - r)
    a, b, c, d, e = (dr.lerp(lo, hi, t) for lo, hi in _sheen_table.LAMBDA_FIT)

    def fit(x):
        # x^c with c < 1 has an infinite slope at 0.
        return a / (1.0 + b * dr.power(dr.maximum(x, _COS_EPS), c)) + d * x + e

    lower = cos_theta < 0.5
    l_x = fit(dr.select(lower, cos_theta, 1.0 - cos_theta))
    return dr.exp(dr.select(lower, l_x, 2.0 * fit(0.5) - l_x))


def _charlie_vis(cos_i, cos_o, r):
    """Charlie visibility ``1 / ((1 + Lambda_i + Lambda_o) 4 cos_i cos_o)``.

    Unclamped, as the extension writes it (glTF-Sample-Viewer clamps it to 1).
    """
    lam = 1.0 + _charlie_lambda(cos_i, r) + _charlie_lambda(cos_o, r)
    return dr.rcp(lam * 4.0 * cos_i * cos_o)


def _opaque(value):
    """Evaluate a parameter so that kernels read it instead of inlining it:
    updating it through ``mi.traverse`` then reuses the compiled kernels."""
    dr.make_opaque(value)
    return value


def _plain(props, name, cls, default):
    """Property ``name`` as an opaque ``cls`` (``mi.Float`` or ``mi.Color3f``)."""
    if name in props and props.type(name) == mi.Properties.Type.Object:
        raise ValueError(f'omats2: "{name}" must be a plain value; it does not take a texture')
    return _opaque(cls(props.get(name, default)))


def _plain_or_texture(props, name, cls, default):
    """Property ``name`` as a nested texture, or else as :func:`_plain` makes it."""
    if name in props and props.type(name) == mi.Properties.Type.Object:
        return props.get_texture(name)
    return _plain(props, name, cls, default)


def _normal_map(props, name):
    """The nested normal-map texture ``name``, or None if not given. It must
    give the perturbed normal (``eval_normal``), as ``omats_map`` does."""
    if name not in props:
        return None
    texture = props.get_texture(name) if props.type(name) == mi.Properties.Type.Object else None
    if not hasattr(texture, "eval_normal"):
        raise ValueError(
            f'omats2: "{name}" must be an "omats_map" texture of kind "normal" '
            "(it supplies the tangent frame of the mapping)"
        )
    return texture


def _in_frame(frame, v):
    """``v`` (local to ``si.sh_frame``) in ``frame``; None is ``si.sh_frame`` itself."""
    return v if frame is None else frame.to_local(v)


def _from_frame(frame, v):
    return v if frame is None else frame.to_world(v)


class _Directions:
    """``wi``, ``wo`` and the half vector in one lobe's shading frame, with
    the clamped cosines and ``sin^2``/``cos^2`` of the half vector. Lanes that
    are not ``active`` use the normal for both directions, so they stay finite."""

    def __init__(self, wi, wo, active):
        normal = mi.Vector3f(0.0, 0.0, 1.0)
        self.wi = dr.select(active, wi, normal)
        self.wo = dr.select(active, wo, normal)
        self.cos_i = dr.maximum(self.wi.z, _COS_EPS)
        self.cos_o = dr.maximum(self.wo.z, _COS_EPS)
        self.h = dr.normalize(self.wi + self.wo)
        self.sin2_h = dr.square(self.h.x) + dr.square(self.h.y)
        self.cos2_h = dr.square(self.h.z)


def _refuse_without(props, weight: str, meaning: str, keys) -> None:
    """A lobe's parameters mean nothing without its weight: refuse them."""
    unused = [k for k in keys if k in props]
    if unused:
        raise ValueError(
            f'omats2: "{unused[0]}" was given without "{weight}"; give "{weight}" ({meaning}) to enable that lobe'
        )


class Omats2BSDF(mi.BSDF):
    """OMATS2 material type Common: glTF metallic-roughness, sheen, clearcoat.

    ``f = coat + (1 - clearcoat Fc) (sheen_lobe + S base)``, with

    * ``base = mix(fresnel_mix(0.04, base_color/pi, spec), spec F_schlick(base_color),
      metallic)``, ``spec = D V`` (GGX with ``alpha = roughness**2``,
      height-correlated Smith ``V``), Schlick Fresnel on ``V.H``;
    * ``sheen_lobe = sheen sheen_color D_c V_c`` (Charlie, ``r = sheen_roughness**2``)
      and ``S = max(0, 1 - sheen max3(sheen_color) max(E(cos_i), E(cos_o)))``,
      the symmetric (min over both directions) form of the glTF albedo
      scaling, with ``E`` the tabulated albedo of the sheen lobe (bilinear);
    * ``coat = clearcoat Fc D V`` (GGX with ``alpha = clearcoat_roughness**2``),
      ``Fc = 0.04 + 0.96 (1 - N.V)^5`` on the view direction, as glTF says.

    OMATS ``Sheen`` is a strength in [0, 1] that glTF lacks: it multiplies the
    sheen lobe and the albedo scaling alike, so ``sheen = 1`` is glTF's sheen
    and ``sheen = 0`` removes it.

    Parameters
    ----------
    base_color : rgb or texture, default (1, 1, 1)
        glTF ``baseColorFactor``: the diffuse albedo of the dielectric and F0
        of the metal, linear RGB.
    metallic : float or texture, default 0
        Blend from the dielectric (0) to the metal (1). A texture (OMATS
        ``Metallness_Map``) replaces the value.
    roughness : float or texture, default 0.5
        Perceptual roughness; OMATS gives no default, 0.5 is ours. A texture
        (OMATS ``Roughness_Map``) replaces the value.
    clearcoat : float, optional
        Coat weight. The coat lobe exists only if this property is given.
    clearcoat_roughness : float, default 0
        Perceptual roughness of the coat.
    sheen : float, optional
        Sheen strength. The sheen lobe exists only if this property is given.
    sheen_color : rgb, default (1, 1, 1)
        glTF ``sheenColorFactor``.
    sheen_roughness : float, default 0.5
        glTF ``sheenRoughnessFactor``.
    normal_map : texture, optional
        OMATS ``Normal_Map``: an ``omats_map`` of kind ``normal``. It tilts the
        shading frame of the base and sheen lobes, not the coat's.
    clearcoat_normal_map : texture, optional
        OMATS ``Clearcoat_Normal_Map`` (an ``omats_map`` of kind ``normal``);
        only with ``clearcoat``. It tilts the coat's frame, which is otherwise
        the surface's (never the ``normal_map``'s, spec 2.4).
    opacity : float or texture, optional
        Alpha (OMATS ``Opacity_Map``, or ``1 - Transparency``): the surface
        scatters with weight ``alpha`` and lets light pass straight through
        with weight ``1 - alpha`` (a null component, like Mitsuba's ``mask``).
    transparency : float, optional
        Instead of ``opacity``: ``alpha = 1 - transparency``, fitted under
        this name.

    Notes
    -----
    Every given parameter is exposed by ``traverse`` as differentiable under
    its own name (a texture's under ``base_color.*``). Roughnesses are clamped
    to ``alpha >= ALPHA_MIN`` and ``r >= _sheen_table.SHEEN_R_MIN``, so
    roughness 0 is finite in values and gradients.

    A normal map works like Mitsuba's ``normalmap`` BSDF, per lobe: the
    lobes it tilts are evaluated in the tilted frame (their cosine factor
    too), and a lobe counts only where both directions lie above the surface
    and above the lobe's frame. Where the view lies below the coat's tilted
    frame, the coat reflects nothing but still attenuates the base (its
    Fresnel weight is then ``clearcoat``). Without normal maps or opacity no
    frame or null component is built.

    The clearcoat attenuation uses the view direction only, so the BSDF is
    not reciprocal when a coat is present; the view direction is ``si.wi`` in
    radiance transport and ``wo`` in importance transport (the adjoint).

    Like glTF, the model is not energy conserving everywhere: fresnel_mix
    weights the diffuse by ``1 - F(V.H)`` per direction, so a smooth white
    dielectric reflects 1.04 at cos_i 0.45 and 1.4 at 0.15; and the Charlie
    ``Lambda`` fit makes the sheen albedo exceed 1 below cos 0.05 at low
    sheen roughness (``S`` is then clamped to 0).

    Component 0 (glossy) holds the specular and coat lobes, component 1
    (diffuse) the Lambert and sheen lobes, which are importance-sampled by
    one cosine-weighted lobe; specular and coat sample GGX visible normals.
    One lobe is picked per sample with probabilities estimated from wi.
    With opacity, component 2 is the null pass-through, picked with
    probability ``1 - alpha`` (from either side).

    Sampling is detached from the parameters: ``pdf``/``eval_pdf`` return a
    density without derivatives and ``sample`` returns a detached direction
    whose weight carries the derivative of ``f`` only (``df / pdf``). Both
    ``prb`` and ``direct`` then estimate ``integral of df L`` without bias under
    non-delta lights; differentiating the lobe choice (a discontinuous function
    of the parameters) or the MIS weights of only one technique would not.
    """

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        #: GGX alpha's floor. A renderer that shades a pixel at a few fixed
        #: points raises it to their spacing (``forward.deferred``): a lobe
        #: narrower than that would alias, and any narrower lobe looks alike.
        self.alpha_min = ALPHA_MIN
        self.base_color = _plain_or_texture(props, "base_color", mi.Color3f, 1.0)
        self.metallic = _plain_or_texture(props, "metallic", mi.Float, 0.0)
        self.roughness = _plain_or_texture(props, "roughness", mi.Float, 0.5)
        self.normal_map = _normal_map(props, "normal_map")

        self.has_clearcoat = "clearcoat" in props
        self.clearcoat_normal_map = None
        if self.has_clearcoat:
            self.clearcoat = _plain(props, "clearcoat", mi.Float, None)
            self.clearcoat_roughness = _plain(props, "clearcoat_roughness", mi.Float, 0.0)
            self.clearcoat_normal_map = _normal_map(props, "clearcoat_normal_map")
        else:
            _refuse_without(props, "clearcoat", "the coat weight", ("clearcoat_roughness", "clearcoat_normal_map"))

        self.has_sheen = "sheen" in props
        if self.has_sheen:
            self.sheen = _plain(props, "sheen", mi.Float, None)
            self.sheen_color = _plain(props, "sheen_color", mi.Color3f, 1.0)
            self.sheen_roughness = _plain(props, "sheen_roughness", mi.Float, 0.5)
            # Built here, outside any kernel: kernels only gather from it.
            self._albedo_table = mi.Float(_sheen_table.albedo_table().ravel())
        else:
            _refuse_without(props, "sheen", "the sheen strength", ("sheen_color", "sheen_roughness"))

        if "opacity" in props and "transparency" in props:
            raise ValueError('omats2: give "opacity" (alpha) or "transparency" (1 - alpha), not both')
        self.opacity_name = next((k for k in ("opacity", "transparency") if k in props), None)
        self.has_opacity = self.opacity_name is not None
        if self.opacity_name == "opacity":
            self.opacity = _plain_or_texture(props, "opacity", mi.Float, None)
        elif self.opacity_name == "transparency":
            self.transparency = _plain(props, "transparency", mi.Float, None)

        glossy = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
        diffuse = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
        self.m_components = [glossy, diffuse]
        self.m_flags = glossy | diffuse
        if self.has_opacity:
            null = mi.BSDFFlags.Null | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
            self.m_components.append(null)
            self.m_flags = self.m_flags | null

    # ---- Parameters ----

    def _parameters(self) -> dict:
        names = ["base_color", "metallic", "roughness"]
        if self.normal_map is not None:
            names.append("normal_map")
        if self.has_clearcoat:
            names += ["clearcoat", "clearcoat_roughness"]
            if self.clearcoat_normal_map is not None:
                names.append("clearcoat_normal_map")
        if self.has_sheen:
            names += ["sheen", "sheen_color", "sheen_roughness"]
        if self.has_opacity:
            names.append(self.opacity_name)
        return {name: getattr(self, name) for name in names}

    def traverse(self, cb):
        for name, value in self._parameters().items():
            cb.put(name, value, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys):
        # New values arrive as literals; a literal baked into a kernel would
        # force a recompilation at the next change.
        for value in self._parameters().values():
            if not isinstance(value, mi.Texture):
                dr.make_opaque(value)

    def to_string(self):
        lines = [f"  {name} = {value}" for name, value in self._parameters().items()]
        return "Omats2BSDF[\n" + ",\n".join(lines) + "\n]"

    # ---- Model ----

    def _textured(self, si, active):
        """``base_color``, ``metallic`` and ``roughness`` at ``si``."""
        def value(v, color):
            if isinstance(v, mi.Texture):
                return v.eval(si, active) if color else v.eval_1(si, active)
            return v

        return value(self.base_color, True), value(self.metallic, False), value(self.roughness, False)

    def _opacity(self, si, active):
        """Alpha at ``si``, in [0, 1]."""
        if self.opacity_name == "transparency":
            alpha = 1.0 - self.transparency
        elif isinstance(self.opacity, mi.Texture):
            alpha = self.opacity.eval_1(si, active)
        else:
            alpha = self.opacity
        return dr.clip(alpha, 0.0, 1.0)

    def _frames(self, si, active):
        """The shading frames of the base and of the coat lobes, relative to
        ``si.sh_frame``; None where a lobe uses ``si.sh_frame`` itself."""

        def frame(texture):
            if texture is None:
                return None
            # Isotropic lobes: any tangent about the tilted normal will do.
            return mi.Frame3f(si.to_local(texture.eval_normal(si, active)))

        return frame(self.normal_map), frame(self.clearcoat_normal_map)

    def _sheen_albedo(self, cos_theta):
        """Bilinear lookup of the sheen albedo ``E(cos_theta, sheen_roughness)``."""
        n_mu, n_rho = _sheen_table.TABLE_SHAPE
        x = dr.sqrt(dr.clip(cos_theta, _COS_EPS, 1.0)) * (n_mu - 1)
        y = dr.clip(self.sheen_roughness, 0.0, 1.0) * (n_rho - 1)
        i = dr.minimum(mi.UInt32(dr.detach(x)), n_mu - 2)
        j = dr.minimum(mi.UInt32(dr.detach(y)), n_rho - 2)
        fx, fy = x - mi.Float(i), y - mi.Float(j)
        k = i * n_rho + j
        table = self._albedo_table
        e0 = dr.lerp(dr.gather(mi.Float, table, k), dr.gather(mi.Float, table, k + 1), fy)
        e1 = dr.lerp(
            dr.gather(mi.Float, table, k + n_rho), dr.gather(mi.Float, table, k + n_rho + 1), fy
        )
        return dr.lerp(e0, e1, fx)

    def _sheen_strength(self):
        """``sheen max3(sheen_color)``: the albedo scaling is ``1 - strength E``."""
        return self.sheen * dr.max(self.sheen_color)

    def _lobe_probabilities(self, ctx, cos_i, cos_i_coat, base_color, metallic, albedo_i, base_ok=None, coat_ok=None):
        """One-sample selection probabilities ``(specular, coat, cosine)`` from
        estimates of each lobe's share of the reflected energy seen from wi
        (``cos_i`` in the base frame, ``cos_i_coat`` in the coat's). Where wi
        lies below a tilted frame (``base_ok``/``coat_ok`` false), its lobes
        are not picked."""
        glossy = ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 0)
        diffuse = ctx.is_enabled(mi.BSDFFlags.DiffuseReflection, 1)
        fresnel = _schlick_dielectric(cos_i)
        w_spec = mi.Float(dr.lerp(fresnel, 1.0, metallic) if glossy else 0.0)
        w_cos = mi.Float(0.0)
        if diffuse:
            mean_color = (base_color.x + base_color.y + base_color.z) / 3.0
            w_cos = (1.0 - metallic) * (1.0 - fresnel) * mean_color
        if self.has_sheen:
            sheen_albedo = self._sheen_strength() * albedo_i
            s = dr.maximum(1.0 - sheen_albedo, 0.0)
            w_spec, w_cos = w_spec * s, w_cos * s + (sheen_albedo if diffuse else 0.0)
        if base_ok is not None:
            w_spec, w_cos = dr.select(base_ok, w_spec, 0.0), dr.select(base_ok, w_cos, 0.0)
        w_coat = mi.Float(0.0)
        if self.has_clearcoat and glossy:
            w_coat = self.clearcoat * _schlick_dielectric(cos_i_coat)
            if coat_ok is not None:
                w_coat = dr.select(coat_ok, w_coat, 0.0)
            w_spec, w_cos = w_spec * (1.0 - w_coat), w_cos * (1.0 - w_coat)
        total = w_spec + w_coat + w_cos
        inv = dr.select(total > 0.0, dr.rcp(dr.maximum(total, 1e-12)), 0.0)
        return w_spec * inv, w_coat * inv, w_cos * inv

    def _eval_pdf(self, ctx, si, wo, active, with_pdf=True):
        """``f(wi, wo) cos(theta_o)`` and, if asked, the density of ``sample``."""
        glossy = ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 0)
        diffuse = ctx.is_enabled(mi.BSDFFlags.DiffuseReflection, 1)
        active = active & (mi.Frame3f.cos_theta(si.wi) > 0.0) & (mi.Frame3f.cos_theta(wo) > 0.0)
        if not (glossy or diffuse):
            return mi.Color3f(0.0), mi.Float(0.0)
        base_frame, coat_frame = self._frames(si, active)
        wi_b, wo_b = _in_frame(base_frame, si.wi), _in_frame(base_frame, wo)
        wi_c, wo_c = _in_frame(coat_frame, si.wi), _in_frame(coat_frame, wo)
        # Each lobe counts where both directions lie above its own frame.
        base_ok = None if base_frame is None else wi_b.z > 0.0
        coat_ok = None if coat_frame is None else wi_c.z > 0.0
        active_b = active if base_frame is None else active & base_ok & (wo_b.z > 0.0)
        active_c = active if coat_frame is None else active & coat_ok & (wo_c.z > 0.0)
        b = _Directions(wi_b, wo_b, active_b)
        c = b if base_frame is None and coat_frame is None else _Directions(wi_c, wo_c, active_c)
        fresnel_w = _schlick_weight(dr.dot(b.wi, b.h))
        base_color, metallic, roughness = self._textured(si, active)

        # Base: glTF appendix B.
        alpha = _ggx_alpha(roughness, self.alpha_min)
        alpha2 = dr.square(alpha)
        spec = _ggx_d(b.cos2_h, b.sin2_h, alpha2) * _ggx_vis(b.cos_i, b.cos_o, alpha2)
        fresnel = F0_DIELECTRIC + (1.0 - F0_DIELECTRIC) * fresnel_w
        value = mi.Color3f(0.0)
        if diffuse:
            value += (1.0 - metallic) * (1.0 - fresnel) * dr.inv_pi * base_color
        if glossy:
            metal_fresnel = base_color + (1.0 - base_color) * fresnel_w
            value += dr.lerp(mi.Color3f(fresnel), metal_fresnel, metallic) * spec

        albedo_i = mi.Float(0.0)
        if self.has_sheen:
            albedo_i = self._sheen_albedo(b.cos_i)
            albedo = dr.maximum(albedo_i, self._sheen_albedo(b.cos_o))
            value *= dr.maximum(1.0 - self._sheen_strength() * albedo, 0.0)
            if diffuse:
                r = dr.maximum(dr.square(self.sheen_roughness), _sheen_table.SHEEN_R_MIN)
                sheen = _charlie_d(b.sin2_h, r) * _charlie_vis(b.cos_i, b.cos_o, r)
                value += self.sheen * self.sheen_color * sheen
        value *= b.cos_o
        if base_frame is not None:
            value = dr.select(active_b, value, 0.0)

        if self.has_clearcoat:
            if coat_frame is None:
                cos_v = c.cos_i if ctx.mode == mi.TransportMode.Radiance else c.cos_o
            else:
                # Unmasked: the coat still attenuates the base where the view
                # lies below the coat's frame (Fresnel 1 there).
                cos_v = dr.maximum((wi_c if ctx.mode == mi.TransportMode.Radiance else wo_c).z, _COS_EPS)
            coat_weight = self.clearcoat * _schlick_dielectric(cos_v)
            value *= 1.0 - coat_weight
            if glossy:
                alpha_c2 = dr.square(_ggx_alpha(self.clearcoat_roughness, self.alpha_min))
                coat = _ggx_d(c.cos2_h, c.sin2_h, alpha_c2) * _ggx_vis(c.cos_i, c.cos_o, alpha_c2)
                coat = coat_weight * coat * c.cos_o
                value += coat if coat_frame is None else dr.select(active_c, coat, 0.0)

        opacity = mi.Float(1.0)
        if self.has_opacity:
            opacity = self._opacity(si, active)
            value *= opacity
        value = dr.select(active, value, 0.0)
        if not with_pdf:
            return value, None

        # Sampling is detached from the parameters (see the class notes).
        with dr.suspend_grad():
            p_spec, p_coat, p_cos = self._lobe_probabilities(
                ctx, b.cos_i, c.cos_i, base_color, metallic, albedo_i, base_ok, coat_ok
            )
            pdf = p_cos * b.cos_o * dr.inv_pi + p_spec * _vndf_pdf(alpha, b.wi, b.wo, b.h)
            if base_frame is not None:
                pdf = dr.select(active_b, pdf, 0.0)
            if self.has_clearcoat:
                pdf_c = p_coat * _vndf_pdf(_ggx_alpha(self.clearcoat_roughness, self.alpha_min), c.wi, c.wo, c.h)
                pdf += pdf_c if coat_frame is None else dr.select(active_c, pdf_c, 0.0)
            if self.has_opacity and ctx.is_enabled(mi.BSDFFlags.Null, 2):
                pdf *= dr.detach(opacity)
            return value, dr.select(active, pdf, 0.0)

    def _sample_surface(self, ctx, si, sample1, sample2, active):
        """``sample`` of the scattering lobes (components 0 and 1)."""
        active = active & (mi.Frame3f.cos_theta(si.wi) > 0.0)
        with dr.suspend_grad():
            base_frame, coat_frame = self._frames(si, active)
            wi_b, wi_c = _in_frame(base_frame, si.wi), _in_frame(coat_frame, si.wi)
            base_ok = None if base_frame is None else wi_b.z > 0.0
            coat_ok = None if coat_frame is None else wi_c.z > 0.0
            normal = mi.Vector3f(0.0, 0.0, 1.0)
            wi_b = wi_b if base_ok is None else dr.select(base_ok, wi_b, normal)
            wi_c = wi_c if coat_ok is None else dr.select(coat_ok, wi_c, normal)
            wi_b, wi_c = dr.select(active, wi_b, normal), dr.select(active, wi_c, normal)
            cos_i, cos_i_coat = dr.maximum(wi_b.z, _COS_EPS), dr.maximum(wi_c.z, _COS_EPS)
            albedo_i = self._sheen_albedo(cos_i) if self.has_sheen else mi.Float(0.0)
            base_color, metallic, roughness = self._textured(si, active)
            p_spec, p_coat, _ = self._lobe_probabilities(
                ctx, cos_i, cos_i_coat, base_color, metallic, albedo_i, base_ok, coat_ok
            )
            pick_spec = sample1 < p_spec
            pick_cos = sample1 >= p_spec + p_coat
            pick_coat = ~pick_spec & ~pick_cos

            alpha, wi = _ggx_alpha(roughness, self.alpha_min), wi_b
            if self.has_clearcoat:
                alpha = dr.select(pick_spec, alpha, _ggx_alpha(self.clearcoat_roughness, self.alpha_min))
                if base_frame is not None or coat_frame is not None:
                    wi = dr.select(pick_coat, wi_c, wi_b)
            distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True)
            m, _ = distr.sample(wi, sample2)
            wo = dr.select(
                pick_cos, mi.warp.square_to_cosine_hemisphere(sample2), mi.reflect(wi, m)
            )
            if base_frame is not None or coat_frame is not None:
                wo = dr.select(pick_coat, _from_frame(coat_frame, wo), _from_frame(base_frame, wo))

        value, pdf = self._eval_pdf(ctx, si, wo, active)
        active &= pdf > 0.0
        bs = dr.zeros(mi.BSDFSample3f)
        bs.wo = wo
        bs.pdf = dr.select(active, pdf, 0.0)
        bs.eta = 1.0
        bs.sampled_component = dr.select(pick_cos, mi.UInt32(1), mi.UInt32(0))
        bs.sampled_type = dr.select(
            pick_cos,
            mi.UInt32(+mi.BSDFFlags.DiffuseReflection),
            mi.UInt32(+mi.BSDFFlags.GlossyReflection),
        )
        weight = dr.select(active, value / dr.select(active, pdf, 1.0), 0.0)
        return bs, weight

    # ---- mi.BSDF interface ----

    def sample(self, ctx, si, sample1, sample2, active=True):
        if not self.has_opacity:
            return self._sample_surface(ctx, si, sample1, sample2, active)
        # Component 2, the null pass-through, as Mitsuba's mask BSDF does it.
        null = ctx.is_enabled(mi.BSDFFlags.Null, 2)
        surface = ctx.component == _ALL_COMPONENTS or ctx.component < 2
        opacity = self._opacity(si, active)
        if null and surface:
            alpha = dr.detach(opacity)
        else:
            alpha = mi.Float(1.0 if surface else 0.0)
        pick_surface = sample1 < alpha
        bs, weight = self._sample_surface(
            ctx, si, sample1 / dr.maximum(alpha, 1e-12), sample2, active & pick_surface
        )
        through = active & ~pick_surface
        bs.wo = dr.select(through, -si.wi, bs.wo)
        bs.pdf = dr.select(through, 1.0 - alpha, bs.pdf)
        bs.eta = 1.0
        bs.sampled_component = dr.select(through, mi.UInt32(2), bs.sampled_component)
        bs.sampled_type = dr.select(through, mi.UInt32(+mi.BSDFFlags.Null), bs.sampled_type)
        # (1 - opacity) / (1 - alpha): 1, carrying the derivative of the null
        # weight; the denominator is guarded where the lane is not a pass-through,
        # so a zero adjoint cannot meet an infinite derivative there.
        through_weight = (1.0 - opacity) / dr.select(through, 1.0 - alpha, 1.0)
        weight = dr.select(through, mi.Color3f(through_weight), weight)
        return bs, weight

    def eval(self, ctx, si, wo, active=True):
        return self._eval_pdf(ctx, si, wo, active, with_pdf=False)[0]

    def pdf(self, ctx, si, wo, active=True):
        return self._eval_pdf(ctx, si, wo, active)[1]

    def eval_pdf(self, ctx, si, wo, active=True):
        return self._eval_pdf(ctx, si, wo, active)

    def eval_null_transmission(self, si, active=True):
        if not self.has_opacity:
            return mi.Color3f(0.0)
        return mi.Color3f(1.0 - self._opacity(si, active))


mi.register_bsdf("omats2", lambda props: Omats2BSDF(props))
