"""The OMATS1 Phong BSDF ``omats1``, shading as older real-time OFML applications did.

OMATS1 materials were shown by OpenGL fixed-function style Phong shading. This
plugin reproduces that look in Mitsuba so that OMATS2 parameters can be refitted
to renders of old materials. It is intentionally **neither energy conserving nor
reciprocal**: that is how the old applications looked, and matching them is the
point.

.. pluginparameters::

 * - dif
   - |rgb|
   - Diffuse colour, OMATS ``Base_Color``. (Default: 1, 1, 1)
 * - spe
   - |rgb|
   - Specular colour, OMATS ``Specular_Color``: colours both the Phong
     highlight and the mirror reflection. (Default: 0, 0, 0)
 * - shi
   - |float|
   - Phong exponent, OMATS ``Shininess``, >= 0. (Default: 30)
 * - reflection
   - |float|
   - Weight of the mirror reflection, OMATS ``Specular_Factor``. The
     highlight does not depend on it. (Default: 1)
 * - tra
   - |float|
   - Transparency in [0, 1], OMATS ``Transparency``: alpha blending.
     (Default: 0)

All five are exposed by ``traverse`` as differentiable parameters; updating them
through ``mi.traverse`` does not recompile kernels, except when the mirror or
pass-through lobe appears or disappears (see below).

Model
-----
With ``N`` the normal, ``V`` the direction to the viewer, ``L`` the direction to
the light and ``R`` the mirror image of ``L`` about ``N``, on the front side
(``N.V > 0`` and ``N.L > 0``):

* diffuse ``f_d = dif / pi``. A radiometric renderer then shows
  ``dif * N.L * E`` as the old applications did, up to their global ``1/pi``.
* Phong highlight ``f_s = spe * max(0, R.V)**shi / (pi * N.L)``. As in
  fixed-function OpenGL the highlight is gated by ``N.L > 0`` but not weighted by
  ``N.L``: ``f_s * N.L = spe * max(0, R.V)**shi / pi``. ``0**0`` is taken as 0,
  so at ``shi = 0`` the highlight covers the half space ``R.V > 0``.
* mirror reflection of the surroundings, a delta lobe of weight
  ``reflection * spe``, present only when ``reflection * spe`` is nonzero
  (OMATS: ``Specular_Factor`` is the weight of the specular colour for
  reflection, and does not affect highlights).
* transparency as alpha blending: a pass-through (delta transmission along
  ``-V``, Mitsuba's ``Null`` lobe) of weight ``tra`` on both sides, the three
  lobes above scaled by ``1 - tra``. Present only when ``tra > 0``.

The back side reflects nothing, as Mitsuba's one-sided BSDFs; a closed
transparent shape therefore shows its background weighted by ``tra**2``.

Sampling picks a lobe with probability proportional to an estimate of its albedo
(``mean(dif)``, ``mean(spe) * 2 / (shi + 2)``, ``mean(reflection * spe)``, all
times ``1 - tra``, and ``tra``), then samples the cosine hemisphere for the
diffuse lobe or the Phong lobe ``(shi + 1) / (2 pi) * cos(a)**shi`` around the
mirror direction of ``V``. Phong samples below the surface are folded back above
it (``z -> -z``), so their density is known exactly and integrates to one over
the hemisphere. ``pdf`` and ``eval`` cover the two non-delta lobes; sample
weights are ``eval / pdf`` for those. Sampling decisions are detached from the
parameters, so derivatives flow only through the BSDF values.
"""

from __future__ import annotations

import functools
import operator
from typing import NamedTuple

import drjit as dr
import mitsuba as mi


def _phong_power(x: mi.Float, n: mi.Float) -> mi.Float:
    """``x**n`` where ``x > 0``, else 0; finite for every ``n >= 0``, 0 and 10000 included.

    ``log2`` of the masked-out lanes is NaN, but ``select`` drops them, and
    Dr.Jit's AD passes zero derivatives through the dropped side.
    """
    return dr.select(x > 0.0, dr.exp2(n * dr.log2(x)), 0.0)


def _mean(c: mi.Color3f) -> mi.Float:
    return (c[0] + c[1] + c[2]) / 3.0


#: Accepted range of each property.
_RANGES = {"dif": dr.inf, "spe": dr.inf, "shi": dr.inf, "reflection": dr.inf, "tra": 1.0}


def _constant(props: mi.Properties, key: str, default: float):
    """A property that must be a number or an RGB constant, not a texture."""
    value = props.get(key, default)
    if isinstance(value, mi.Object):
        raise ValueError(f'omats1: "{key}" must be a constant, not a {value.class_name()}')
    return value


class _Lobes(NamedTuple):
    """Which lobes a BSDF context asks for."""

    diffuse: bool
    highlight: bool
    mirror: bool
    null: bool


class Omats1BSDF(mi.BSDF):
    """OMATS1 Phong shading of old OFML applications; see the module docstring."""

    _DIFFUSE = 0
    _HIGHLIGHT = 1

    def __init__(self, props: mi.Properties) -> None:
        mi.BSDF.__init__(self, props)
        self.dif = mi.Color3f(_constant(props, "dif", 1.0))
        self.spe = mi.Color3f(_constant(props, "spe", 0.0))
        self.shi = mi.Float(_constant(props, "shi", 30.0))
        self.reflection = mi.Float(_constant(props, "reflection", 1.0))
        self.tra = mi.Float(_constant(props, "tra", 0.0))
        for key, upper in _RANGES.items():
            value = getattr(self, key)
            # Written so that NaN fails too.
            if not bool(dr.all((value >= 0.0) & (value <= upper), axis=None)):
                raise ValueError(
                    f'omats1: "{key}" must lie in [0, {upper}], got {value}'
                )
        dr.make_opaque(self.dif, self.spe, self.shi, self.reflection, self.tra)
        self._configure_lobes()

    def _configure_lobes(self) -> None:
        """Set the components from the current values: delta lobes only where nonzero."""
        self._mirror = None
        self._null = None
        components = [
            mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide,
            mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide,
        ]
        if bool(dr.any(self.reflection * self.spe != 0.0, axis=None)):
            self._mirror = len(components)
            components.append(mi.BSDFFlags.DeltaReflection | mi.BSDFFlags.FrontSide)
        if bool(dr.any(self.tra > 0.0, axis=None)):
            self._null = len(components)
            components.append(
                mi.BSDFFlags.Null | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
            )
        self.m_components = components
        self.m_flags = functools.reduce(operator.or_, components)

    # ---- Lobe selection ----

    def _lobes(self, ctx: mi.BSDFContext) -> _Lobes:
        return _Lobes(
            diffuse=ctx.is_enabled(mi.BSDFFlags.DiffuseReflection, self._DIFFUSE),
            highlight=ctx.is_enabled(mi.BSDFFlags.GlossyReflection, self._HIGHLIGHT),
            mirror=self._mirror is not None
            and ctx.is_enabled(mi.BSDFFlags.DeltaReflection, self._mirror),
            null=self._null is not None
            and ctx.is_enabled(mi.BSDFFlags.Null, self._null),
        )

    def _lobe_probabilities(self, lobes: _Lobes) -> list[mi.Float]:
        """Detached selection probabilities, in the order of ``_Lobes``."""
        spe, shi, tra = dr.detach(self.spe), dr.detach(self.shi), dr.detach(self.tra)
        opaque = 1.0 - tra
        albedo = [
            _mean(dr.detach(self.dif)) * opaque,
            _mean(spe) * opaque * 2.0 / (shi + 2.0),
            _mean(spe) * dr.detach(self.reflection) * opaque,
            tra,
        ]
        weights = [a if on else mi.Float(0.0) for a, on in zip(albedo, lobes)]
        total = functools.reduce(operator.add, weights)
        # All enabled lobes black: any choice is right, pick uniformly.
        uniform = 1.0 / max(sum(lobes), 1)
        return [
            dr.select(total > 0.0, w / total, uniform if on else 0.0)
            for w, on in zip(weights, lobes)
        ]

    # ---- Non-delta lobes ----

    def _eval_smooth(self, lobes: _Lobes, si, wo: mi.Vector3f) -> mi.Color3f:
        """Diffuse plus highlight, times the cosine, as ``eval`` returns them."""
        cos_i = mi.Frame3f.cos_theta(si.wi)
        cos_o = mi.Frame3f.cos_theta(wo)
        value = mi.Color3f(0.0)
        if lobes.diffuse:
            value += self.dif * (dr.inv_pi * cos_o)
        if lobes.highlight:
            r_dot_v = dr.dot(mi.reflect(wo), si.wi)
            value += self.spe * (dr.inv_pi * _phong_power(r_dot_v, self.shi))
        return dr.select((cos_i > 0.0) & (cos_o > 0.0), value * (1.0 - self.tra), 0.0)

    def _pdf_smooth(self, lobes: _Lobes, probs, si, wo: mi.Vector3f) -> mi.Float:
        """Density of sampling ``wo`` through the diffuse or the highlight lobe."""
        cos_i = mi.Frame3f.cos_theta(si.wi)
        cos_o = mi.Frame3f.cos_theta(wo)
        pdf = mi.Float(0.0)
        if lobes.diffuse:
            pdf += probs[0] * mi.warp.square_to_cosine_hemisphere_pdf(wo)
        if lobes.highlight:
            n = dr.detach(self.shi)
            r = mi.reflect(si.wi)
            folded = mi.Vector3f(wo.x, wo.y, -wo.z)
            lobe = _phong_power(dr.dot(r, wo), n) + _phong_power(dr.dot(r, folded), n)
            pdf += probs[1] * (n + 1.0) * dr.inv_two_pi * lobe
        return dr.select((cos_i > 0.0) & (cos_o > 0.0), pdf, 0.0)

    def _sample_phong(self, si, sample2: mi.Point2f) -> mi.Vector3f:
        n = dr.detach(self.shi)
        # 1 - u lies in (0, 1]: the power stays finite for every exponent.
        cos_a = dr.exp2(dr.log2(1.0 - sample2.x) / (n + 1.0))
        sin_a = dr.safe_sqrt(1.0 - dr.square(cos_a))
        sin_phi, cos_phi = dr.sincos(dr.two_pi * sample2.y)
        local = mi.Vector3f(sin_a * cos_phi, sin_a * sin_phi, cos_a)
        wo = mi.Frame3f(mi.reflect(si.wi)).to_world(local)
        return mi.Vector3f(wo.x, wo.y, dr.abs(wo.z))

    # ---- mi.BSDF interface ----

    def sample(self, ctx, si, sample1, sample2, active=True):
        lobes = self._lobes(ctx)
        p_diffuse, p_highlight, p_mirror, p_null = self._lobe_probabilities(lobes)
        front = mi.Frame3f.cos_theta(si.wi) > 0.0
        if lobes.null:
            # Behind the surface only the pass-through lobe has any value.
            p_null = dr.select(front, p_null, 1.0)
        else:
            active &= front

        pick_null = sample1 < p_null
        pick_mirror = ~pick_null & (sample1 < p_null + p_mirror)
        pick_highlight = (
            ~pick_null & ~pick_mirror & (sample1 < p_null + p_mirror + p_highlight)
        )
        pick_smooth = ~pick_null & ~pick_mirror

        wo = dr.select(
            pick_highlight,
            self._sample_phong(si, sample2),
            mi.warp.square_to_cosine_hemisphere(sample2),
        )
        wo = dr.select(pick_mirror, mi.reflect(si.wi), wo)
        wo = dr.select(pick_null, -si.wi, wo)

        smooth_pdf = self._pdf_smooth(lobes, (p_diffuse, p_highlight), si, wo)
        smooth_value = self._eval_smooth(lobes, si, wo)
        opaque = 1.0 - self.tra
        # Each division is selected only where its divisor is positive.
        weight = smooth_value / smooth_pdf
        weight = dr.select(
            pick_mirror, self.spe * (self.reflection * opaque / p_mirror), weight
        )
        weight = dr.select(pick_null, mi.Color3f(self.tra / p_null), weight)

        bs = mi.BSDFSample3f()
        bs.wo = wo
        bs.eta = 1.0
        bs.pdf = dr.select(
            pick_null, p_null, dr.select(pick_mirror, p_mirror, smooth_pdf)
        )
        bs.sampled_type = mi.UInt32(+mi.BSDFFlags.DiffuseReflection)
        bs.sampled_component = mi.UInt32(self._DIFFUSE)
        for picked, flag, component in (
            (pick_highlight, mi.BSDFFlags.GlossyReflection, self._HIGHLIGHT),
            (pick_mirror, mi.BSDFFlags.DeltaReflection, self._mirror),
            (pick_null, mi.BSDFFlags.Null, self._null),
        ):
            if component is not None:
                bs.sampled_type = dr.select(picked, +flag, bs.sampled_type)
                bs.sampled_component = dr.select(picked, component, bs.sampled_component)
        active &= ~pick_smooth | (smooth_pdf > 0.0)
        bs.pdf = dr.select(active, bs.pdf, 0.0)
        return bs, dr.select(active, weight, 0.0)

    def eval(self, ctx, si, wo, active=True):
        return dr.select(active, self._eval_smooth(self._lobes(ctx), si, wo), 0.0)

    def pdf(self, ctx, si, wo, active=True):
        lobes = self._lobes(ctx)
        probs = self._lobe_probabilities(lobes)
        return dr.select(active, self._pdf_smooth(lobes, probs, si, wo), 0.0)

    def eval_pdf(self, ctx, si, wo, active=True):
        return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

    def eval_null_transmission(self, si, active=True):
        if self._null is None:
            return mi.Color3f(0.0)
        return dr.select(active, mi.Color3f(self.tra), 0.0)

    def eval_diffuse_reflectance(self, si, active=True):
        return dr.select(active, self.dif * (1.0 - self.tra), 0.0)

    def traverse(self, callback) -> None:
        for key in ("dif", "spe", "shi", "reflection", "tra"):
            callback.put(key, getattr(self, key), mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys) -> None:
        # Opaque values enter kernels as inputs, not literals: no recompilation.
        dr.make_opaque(self.dif, self.spe, self.shi, self.reflection, self.tra)
        self._configure_lobes()

    def to_string(self) -> str:
        return (
            "Omats1BSDF[\n"
            f"  dif = {self.dif},\n"
            f"  spe = {self.spe},\n"
            f"  shi = {self.shi},\n"
            f"  reflection = {self.reflection},\n"
            f"  tra = {self.tra}\n"
            "]"
        )


mi.register_bsdf("omats1", lambda props: Omats1BSDF(props))
