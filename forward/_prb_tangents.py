"""The Jacobian of a view in one pass: PRB's forward mode, all tangents at once.

PRB's forward mode (``RBIntegrator.render_forward``) renders the primal (its
radiance is the differential phase's state) and then replays every path once
more with AD to propagate one tangent. Per Jacobian that means one primal
render per tangent, one full path replay per tangent, and re-tracing the
Python BSDF for every pass. Here the primal radiance comes from the image
render, all tangents ride on one path replay (:func:`_prb_sample_tangents`),
and ``dr.freeze`` replays the recorded kernels on later calls.

Correct for material (BSDF) parameters of a scene rendered by Mitsuba's own
``prb``; a fork of its forward mode (Mitsuba 3.9.1), checked against plain
``render_forward`` passes by ``tests/test_render.py``.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

#: Recordings per frozen function (one per set of parameters and spp) before
#: Dr.Jit warns about re-tracing; a fit frees several different sets.
FREEZE_WARN_AFTER = 64


def supports_tangent_pass(scene: mi.Scene) -> bool:
    """Whether :func:`_tangent_images` reproduces this scene's integrator: Mitsuba's
    ``prb`` itself (a subclass may change ``sample``) on one sensor."""
    # Through mi.ad: importing mitsuba.ad.integrators.prb would load a second
    # copy of the module (and register "prb" again).
    return type(scene.integrator()) is mi.ad.integrators.prb.PRBIntegrator and len(scene.sensors()) == 1


def _splat(integrator, film, spp, pos, value, valid, wavelengths) -> mi.TensorXf:
    """Develop one film image from per-sample values, as ``ADIntegrator`` does."""
    block = film.create_block()
    block.set_coalesce(block.coalesce() and spp >= 4)
    mi.ad.integrators.common.ADIntegrator._splat_to_block(
        block, film, pos, value=value, weight=1.0, alpha=dr.select(valid, mi.Float(1), mi.Float(0)),
        aovs=[], wavelengths=wavelengths,
    )
    film.put_block(block)
    return film.develop()


def primal_with_state(scene: mi.Scene, spp: int, seed) -> tuple[mi.TensorXf, mi.Spectrum]:
    """The image ``mi.render(scene, spp=spp, seed=seed)`` gives (``ADIntegrator.render``)
    and PRB's differential state, the radiance of every sample, in one kernel.
    ``render_forward`` would render this state again for every tangent."""
    integrator, sensor = scene.integrator(), scene.sensors()[0]
    film = sensor.film()
    with dr.suspend_grad():
        sampler, spp = integrator.prepare(sensor, seed, spp, integrator.aov_names())
        ray, weight, pos = integrator.sample_rays(scene, sensor, sampler)
        L, valid, _, state = integrator.sample(
            mode=dr.ADMode.Primal, scene=scene, sampler=sampler, ray=ray, depth=mi.UInt32(0),
            δL=None, δaovs=None, state_in=None, active=mi.Bool(True),
        )
        dr.schedule(state)  # stored by the kernel that splats the image
        image = _splat(integrator, film, spp, pos, L * weight, valid, ray.wavelengths)
        dr.eval(image, state)
    return image, state


def view_jacobian(scene: mi.Scene, sources: tuple, spp: int, grad_spp: int, seed) -> list[mi.TensorXf]:
    """The image (``spp`` samples per pixel) and one gradient image per
    ``(key, tangent)`` of ``sources`` (``grad_spp``), both with ``seed``: the
    function :class:`ViewRenderer` freezes, one per view."""
    image, state = primal_with_state(scene, spp, seed)
    if grad_spp != spp:
        _, state = primal_with_state(scene, grad_spp, seed)
    return [image, *_tangent_images(scene, sources, grad_spp, seed, state)]


def _tangent_images(scene: mi.Scene, sources: tuple, spp: int, seed, state) -> list[mi.TensorXf]:
    """One gradient image per ``(key, tangent)`` of ``sources`` (scene parameter
    keys of the BSDF), equal to ``render_forward`` with that tangent alone,
    given the primal ``state`` of :func:`primal_with_state` for the same
    ``spp`` and ``seed``."""
    tangents = Tangents.of(mi.traverse(scene), sources)
    integrator, sensor = scene.integrator(), scene.sensors()[0]
    film = sensor.film()
    tangents.enable()
    try:
        with dr.suspend_grad():
            sampler, spp = integrator.prepare(sensor, seed, spp, integrator.aov_names())
            ray, weight, pos = integrator.sample_rays(scene, sensor, sampler)
            δLs, valid = _prb_sample_tangents(integrator, scene, sampler, ray, state, tangents)
            values = [δL * weight for δL in δLs]
            dr.eval(values, valid)  # one kernel for every tangent
            images = []
            for value in values:
                film.prepare(integrator.aov_names())
                images.append(_splat(integrator, film, spp, pos, value, valid, ray.wavelengths))
            return images
    finally:
        tangents.disable()


class Tangents:
    """The differentiated parameters and a tangent for each; a plain object, so
    that ``dr.syntax`` does not make them loop state (its copies would not be
    the variables the BSDF reads)."""

    def __init__(self, items):
        self.items = items  # [(parameter variable, tangent)], a variable may repeat
        self.n = len(items)

    @classmethod
    def of(cls, params: mi.SceneParameters, sources: tuple) -> "Tangents":
        """The parameters ``params[key]`` of ``sources``' ``(key, tangent)``
        pairs, each with its tangent as an array of its type."""
        items = []
        for key, tangent in sources:
            value = params[key]
            items.append((value, type(value)(*tangent) if isinstance(tangent, tuple) else type(value)(tangent)))
        return cls(items)

    def enable(self):
        for value, _ in self.items:
            dr.enable_grad(value)

    def disable(self):
        for value, _ in self.items:
            dr.disable_grad(value)

    def seed(self, k: int):
        """Tangent ``k`` alone: the others have no gradient, so Dr.Jit skips them."""
        for value, _ in self.items:
            dr.clear_grad(value)
        value, tangent = self.items[k]
        dr.set_grad(value, tangent)


@dr.syntax
def _prb_sample_tangents(self, scene, sampler, ray, state_in, tangents, active=True):
    """``PRBIntegrator.sample(mode=dr.ADMode.Forward, state_in=...)`` of Mitsuba
    3.9.1 (``mitsuba/python/ad/integrators/prb.py``, BSD-3-Clause) for several
    tangents at once: the paths are traced once, and the BSDF terms, the only
    ones that depend on material parameters, are evaluated once per tangent
    with only that tangent seeded (one ``dr.forward_to`` of the path vertex's
    contribution each). Returns one differential radiance per tangent and the
    validity mask.

    Everything else is PRB's code unchanged (same random numbers, same
    arithmetic), so each result equals a ``render_forward`` pass with that
    tangent alone. Only parameters of BSDFs may be differentiated: derivatives
    reaching the path through emitters or geometry would be counted for the
    first tangent only.
    """
    mis_weight = mi.ad.integrators.common.mis_weight
    solid_angle_to_area_jacobian = mi.ad.integrators.common.solid_angle_to_area_jacobian

    bsdf_ctx = mi.BSDFContext()

    ray = mi.Ray3f(dr.detach(ray))
    depth = mi.UInt32(0)
    L = mi.Spectrum(state_in)
    δLs = [mi.Spectrum(0) for _ in range(tangents.n)]
    β = mi.Spectrum(1)
    η = mi.Float(1)
    active = mi.Bool(active)
    pi = scene.ray_intersect_preliminary(ray, coherent=True, reorder=False, active=active)

    ray_prev = mi.Ray3f(ray)
    pi_prev = dr.zeros(mi.PreliminaryIntersection3f)
    si_prev = dr.zeros(mi.SurfaceInteraction3f)
    bsdf_pdf_prev = mi.Float(1.0)
    bsdf_delta_prev = mi.Bool(True)

    if dr.hint(self.hide_emitters, mode="scalar"):
        skip_emitters = pi.is_valid() & (pi.shape.emitter() != None) & active
        si_skip = pi.compute_surface_interaction(ray, mi.RayFlags.Minimal, skip_emitters)
        ray_skip = si_skip.spawn_ray(ray.d)
        pi_after_skip = self.skip_area_emitters(scene, ray_skip, True, skip_emitters)
        pi[skip_emitters] = pi_after_skip

    while dr.hint(active, max_iterations=self.max_depth, label="Path Replay Backpropagation (tangents)"):
        active_next = mi.Bool(active)

        with dr.resume_grad():
            si = pi.compute_surface_interaction(ray, ray_flags=mi.RayFlags.All)
            if mi.Bool(depth >= 1):
                si_prev_diff = pi_prev.compute_surface_interaction(ray_prev, ray_flags=mi.RayFlags.Minimal)
                si_prev = dr.replace_grad(si_prev, si_prev_diff)
                si_detached = dr.detach(si)
                wi_global = dr.normalize(si_prev.p - si_detached.p)
                si.wi = dr.replace_grad(si.wi, si_detached.to_local(wi_global))

        bsdf = si.bsdf(ray)

        # ---- Direct emission
        if dr.hint(self.hide_emitters, mode="scalar"):
            active_next &= ~((depth == 0) & ~si.is_valid())
        ds = mi.DirectionSample3f(scene, si=si, ref=si_prev)
        mis = mis_weight(bsdf_pdf_prev, scene.pdf_emitter_direction(si_prev, ds, ~bsdf_delta_prev))
        with dr.resume_grad():
            Le = β * mis * ds.emitter.eval(si, active_next)

        # ---- Emitter sampling
        active_next &= (depth + 1 < self.max_depth) & si.is_valid()
        active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
        ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), True, active_em)
        active_em &= ds.pdf != 0.0

        with dr.resume_grad():
            is_surface = mi.has_flag(ds.emitter.flags(), mi.EmitterFlags.Surface)
            is_infinite = mi.has_flag(ds.emitter.flags(), mi.EmitterFlags.Infinite)
            is_spatially_varying = mi.has_flag(ds.emitter.flags(), mi.EmitterFlags.SpatiallyVarying)
            textured_area_em = active_em & is_surface & is_spatially_varying
            ray_em = si.spawn_ray_to(ds.p)
            ray_em.o = dr.fma(ray_em.d, ray_em.maxt, ray_em.o)
            ray_em.maxt = dr.largest(ray_em.maxt)
            si_em = scene.ray_intersect(ray_em, textured_area_em)
            ds_diff = mi.DirectionSample3f(scene, si_em, si)
            ds_diff = dr.select(textured_area_em, ds_diff, dr.zeros(mi.DirectionSample3f))
            ds_diff.d = dr.select(textured_area_em, ds_diff.d, dr.normalize(ds.p - si.p))
            ds_diff.d = dr.select(~is_infinite, ds_diff.d, ds.d)
            ds = dr.replace_grad(ds, ds_diff)
            J = solid_angle_to_area_jacobian(si.p, dr.detach(ds.p), dr.detach(ds.n), active_em & is_surface)
            em_val_diff = scene.eval_emitter_direction(si, ds, active_em)
            inv_ds_pdf = dr.select(ds.pdf != 0, dr.rcp(ds.pdf), 0)
            em_weight = dr.replace_grad(em_weight, em_val_diff * dr.detach(inv_ds_pdf))
            em_weight *= dr.relative_grad(J)
            wo_em = si.to_local(ds.d)
        # The primal of the emitter sample's contribution; its derivatives
        # are taken per tangent below.
        with dr.suspend_grad():
            bsdf_value_em, bsdf_pdf_em = bsdf.eval_pdf(bsdf_ctx, si, wo_em, active_em)
            mis_em = dr.select(ds.delta, 1, mis_weight(ds.pdf, bsdf_pdf_em))
            Lr_dir = β * mis_em * bsdf_value_em * em_weight
            β_em = mi.Spectrum(β)

        # ---- Detached BSDF sampling
        bsdf_sample, bsdf_weight = bsdf.sample(bsdf_ctx, si, sampler.next_1d(), sampler.next_2d(), active_next)

        # ---- Update loop variables based on current interaction
        L = L - Le - Lr_dir
        ray_next = si.spawn_ray(si.to_world(bsdf_sample.wo))
        η *= bsdf_sample.eta
        β *= bsdf_weight
        si_prev = dr.detach(si, True)
        bsdf_pdf_prev = bsdf_sample.pdf
        bsdf_delta_prev = mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Delta)

        # ---- Stopping criterion
        β_max = dr.max(mi.unpolarized_spectrum(β))
        active_next &= β_max != 0
        rr_prob = dr.minimum(β_max * η**2, 0.95)
        rr_active = depth >= self.rr_depth
        β[rr_active] *= dr.rcp(rr_prob)
        rr_continue = sampler.next_1d() < rr_prob
        active_next &= ~rr_active | rr_continue

        # ---- Find the next interaction
        pi_next = scene.ray_intersect_preliminary(ray_next, coherent=False, reorder=False, active=active_next)

        # ---- Differential phase
        si_next = pi_next.compute_surface_interaction(ray_next, ray_flags=mi.RayFlags.Minimal, active=active_next)
        with dr.resume_grad():
            J = solid_angle_to_area_jacobian(si.p, si_next.p, si_next.n, active_next & si_next.is_valid())
            wo_world_diff = dr.normalize(si_next.p - si.p)
            wo_world = dr.replace_grad(ray_next.d, dr.select(si_next.is_valid(), wo_world_diff, ray_next.d))
            wo = si.to_local(wo_world)
            # PRB's Lo = Le + Lr_dir + Lr_ind, once per tangent. Each
            # forward_to() consumes (clears) the AD graph it traverses, so the
            # BSDF terms are built again for every tangent.
            δLs_next = []
            for k in range(tangents.n):
                tangents.seed(k)
                bsdf_value_em_k, bsdf_pdf_em_k = bsdf.eval_pdf(bsdf_ctx, si, wo_em, active_em)
                mis_em_k = dr.select(ds.delta, 1, mis_weight(ds.pdf, bsdf_pdf_em_k))
                Lr_dir_k = β_em * mis_em_k * bsdf_value_em_k * em_weight
                bsdf_val = bsdf.eval(bsdf_ctx, si, wo, active_next)
                Lr_ind = L * dr.relative_grad(bsdf_val) * dr.relative_grad(J)
                Lo = Le + Lr_dir_k + Lr_ind
                δLs_next.append(δLs[k] + dr.forward_to(Lo))
            δLs = δLs_next

        # ---- Reorder threads for the next iteration
        reorder_hint = dr.reinterpret_array(mi.UInt32, pi_next.shape)
        reorder_hint = (reorder_hint << 1) | dr.select(active_next, 1, 0)
        depth = dr.reorder_threads(reorder_hint, 16, depth)

        # ---- Update loop variables
        depth[si.is_valid()] += 1
        active = active_next
        pi_prev = pi
        pi = pi_next
        ray_prev = ray
        ray = ray_next

    return δLs, depth != 0
