"""Time ways of computing ``ViewRenderer.jacobian()``, side by side in one run.

A 128x128 sphere at 16 spp (``prb``, max_depth 2) under three point lights,
with the ``omats2`` BSDF, differentiated with respect to

* ``clearcoat``: base_color, metallic, roughness, clearcoat,
  clearcoat_roughness (a BSDF with a coat; 5 tangents, 7 columns), and
* ``clearcoat+sheen``: those and sheen, sheen_color, sheen_roughness (a BSDF
  with coat and sheen; 10 tangents, 12 columns).

Variants (each returns the image and the Jacobian):

0. ``passes``: ``mi.render`` and one ``render_forward`` per tangent, traced
   every call (``ViewRenderer.jacobian_passes``, the old ``jacobian()``).
1. ``freeze``: the same passes, each through ``dr.freeze``.
2. ``reuse``: the image render also keeps PRB's primal state (per-sample
   radiance), and each tangent runs only PRB's differential replay
   (``render_forward`` renders that state again for every tangent).
3. ``reuse+freeze``: 2 with each tangent's replay frozen.
4. ``one pass``: 2 with all tangents in one path replay (``_tangent_images``).
5. ``one pass+freeze``: 4 with image and tangents frozen together:
   ``ViewRenderer.jacobian()`` as shipped.
6. ``... grad_spp 8``: 5 with 8 spp for the derivatives (a trade-off, not the
   default): the ratio to 0 and the extra noise (relative RMS difference from
   the 16 spp Jacobian of 0).

Rounds are interleaved (each round calls every variant once), so load on the
shared CPUs affects all variants alike; the medians are of ``--repeats``
rounds after the first, which is the first call (trace, compile or load from
Dr.Jit's on-disk kernel cache, record). With ``--cold`` each variant's first
call is also timed in a fresh process with an empty kernel cache (``HOME``
pointed at a temporary directory), which includes every LLVM compilation.

Usage: ``python benchmarks/bench_jacobian.py [--repeats N] [--cold]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from omats_fit import forward

RES, SPP, GRAD_SPP, SEED = 128, 16, 8, 2

VALUES = {
    "base_color": (0.7, 0.4, 0.2),
    "metallic": 0.3,
    "roughness": 0.35,
    "clearcoat": 0.5,
    "clearcoat_roughness": 0.2,
}
SHEEN = {"sheen": 0.5, "sheen_color": (0.9, 0.8, 0.7), "sheen_roughness": 0.5}
SETS = {"clearcoat": VALUES, "clearcoat+sheen": {**VALUES, **SHEEN}}

NOTES = """
## Findings

* **What each step saves.** `dr.freeze` removes the re-tracing of Python (PRB's loop, the
  `omats2` BSDF) on every pass. Reusing the primal state removes the primal render that
  `render_forward` performs before every tangent's replay (PRB needs each sample's radiance).
  The one-pass replay traces each path once for all tangents (intersections, light sampling,
  BSDF sampling, splatting are shared); per tangent only the BSDF's `eval_pdf` and `eval` run
  again with AD, seeded with that tangent alone. The three combine: variant 5, now
  `ViewRenderer.jacobian()`.
* **Exact.** Images are identical to `mi.render`; Jacobians are identical to the plain
  passes or within float32 rounding of them (error column). `tests/test_render.py` checks
  this, that values changed with `set()` reach the replayed kernels, and one column against
  central differences of same-seed renders.
* **First calls.** The one-pass kernel is compiled once instead of once per tangent, so
  with an empty kernel cache the first Jacobian is about 3x cheaper than the plain passes'.
  A recording is made per view, set of parameters and spp (variants 5 and 6 share one
  frozen function: one recording each); a changed seed or changed values replay it.
* **Dead ends.** Several `dr.forward_to` on one shared AD graph (keeping its edges) fail in
  Dr.Jit 1.5: the derivative of a symbolic call (the BSDF) then meets the previous call's
  isolated subgraph ("edge ... lies outside of the current dr.isolate_grad() scope").
  Enabling gradients inside the loop body instead loses them: AD variables created in a
  symbolic scope are not implicit inputs of symbolic calls. Hence one BSDF evaluation per
  tangent. Splitting `sheen_color` into 2 tangents (the components other than the largest
  act on their own channel only) would save one BSDF evaluation of ten, and depends on ties
  in `max(sheen_color)`: not done.
* **Fewer spp for the derivatives** (`jacobian(..., grad_spp=8)`): cheaper again, but the
  per-pixel derivative noise is high already at 16 spp (noise column) and the derivative
  samples no longer match the image's (no common random numbers between residual and
  Jacobian). Off by default.
* **Caveats.** The one-pass replay (`forward._prb_tangents._prb_sample_tangents`) is a copy of the
  forward mode of Mitsuba 3.9.1's `prb` with the per-tangent loop added: it is used only for
  that integrator and for BSDF parameters (derivatives that reach the path through lights
  or geometry would be missed), and a Mitsuba upgrade needs the tests rerun (they compare
  with `render_forward`). `dr.freeze` is marked experimental by Dr.Jit;
  `ViewRenderer.fast_jacobian = False` restores the plain passes.
"""

VARIANTS = ["passes", "freeze", "reuse", "reuse+freeze", "one pass", "one pass+freeze", f"one pass+freeze, grad_spp {GRAD_SPP}"]


def renderer(values: dict):
    from omats_fit.forward.render import View, ViewRenderer, omats2_bsdf
    from omats_fit.forward.rig import Camera, Light, Sample

    camera = Camera(position=(0.0, -5.0, 0.8), target=(0.0, 0.0, 0.0), fov=28.0, width=RES, height=RES)
    lights = (
        Light("point", position=(3.0, -4.0, 2.5), intensity=(30.0,) * 3),
        Light("point", position=(-4.0, -2.0, 1.0), intensity=(10.0,) * 3),
        Light("point", position=(-3.0, 3.5, 1.0), intensity=(20.0,) * 3),
    )
    return ViewRenderer(Sample(shape="sphere", radius=1.0), [View(camera, lights)], omats2_bsdf(values))


# ---- The experimental variants (1-4), built from forward.render's helpers ----


def _pass(scene, key, tangent, spp, seed):
    """One ``render_forward`` pass with one tangent (the frozen function of 1)."""
    params = mi.traverse(scene)
    value = params[key]
    dr.enable_grad(value)
    params.update()
    dr.set_grad(value, type(value)(*tangent) if isinstance(tangent, tuple) else tangent)
    grad = scene.integrator().render_forward(scene, params=params, seed=seed, spp=spp)
    dr.disable_grad(value)
    params.update()
    return grad


def _replay(scene, key, tangent, spp, seed, state):
    """PRB's differential replay alone, given the primal state (2 and 3)."""
    from omats_fit.forward._prb_tangents import _splat

    params = mi.traverse(scene)
    value = params[key]
    dr.enable_grad(value)
    dr.set_grad(value, type(value)(*tangent) if isinstance(tangent, tuple) else tangent)
    integrator, sensor = scene.integrator(), scene.sensors()[0]
    try:
        with dr.suspend_grad():
            sampler, spp = integrator.prepare(sensor, seed, spp, integrator.aov_names())
            ray, weight, pos = integrator.sample_rays(scene, sensor, sampler)
            δL, valid, _, _ = integrator.sample(
                mode=dr.ADMode.Forward, scene=scene, sampler=sampler, ray=ray, depth=mi.UInt32(0),
                δL=None, δaovs=None, state_in=state, active=mi.Bool(True),
            )
            return _splat(integrator, sensor.film(), spp, pos, δL * weight, valid, ray.wavelengths)
    finally:
        dr.disable_grad(value)


class Variants:
    def __init__(self, r, names):
        self.r, self.names = r, list(names)
        self.frozen_pass = [dr.freeze(_pass, warn_after=100) for _ in r.scenes]
        self.frozen_replay = [dr.freeze(_replay, warn_after=100) for _ in r.scenes]

    def run(self, variant: str):
        import omats_fit.forward._prb_tangents as pt
        import omats_fit.forward.render as fr

        r, names = self.r, self.names
        if variant == "passes":
            return r.jacobian_passes(names, spp=SPP, seed=SEED)[:2]
        if variant.startswith("one pass+freeze"):
            return r.jacobian(names, spp=SPP, seed=SEED, grad_spp=GRAD_SPP if "grad_spp" in variant else None)[:2]
        if variant == "freeze":
            images = r.render(spp=SPP, seed=SEED)
        images, jacobians = [] if variant != "freeze" else images, []
        for i, scene in enumerate(r.scenes):
            seed = SEED + 7919 * i
            tangents = r._tangents(r.params[i], names)
            if variant == "freeze":
                grads = [self.frozen_pass[i](scene, key, t, SPP, dr.opaque(mi.UInt32, seed)) for _, key, t in tangents]
            else:
                image, state = pt.primal_with_state(scene, SPP, seed)
                images.append(np.array(image, dtype=np.float64))
                if variant == "reuse":
                    grads = [_replay(scene, key, t, SPP, seed, state) for _, key, t in tangents]
                elif variant == "reuse+freeze":
                    grads = [self.frozen_replay[i](scene, key, t, SPP, dr.opaque(mi.UInt32, seed), state) for _, key, t in tangents]
                elif variant == "one pass":
                    grads = pt._tangent_images(scene, tuple((key, t) for _, key, t in tangents), SPP, seed, state)
                else:
                    raise ValueError(variant)
            jacobians.append(fr._stack_columns(tangents, [np.array(g, dtype=np.float64) for g in grads]))
        return images, jacobians

    def recordings(self, variant: str):
        if variant == "freeze":
            return sum(f.n_recordings for f in self.frozen_pass)
        if variant == "reuse+freeze":
            return sum(f.n_recordings for f in self.frozen_replay)
        if variant.startswith("one pass+freeze"):
            return sum(f.n_recordings for f in self.r._frozen_jacobian)
        return None


def timed(fn):
    start = time.perf_counter()
    out = fn()
    dr.sync_thread()
    return time.perf_counter() - start, out


def _cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def cold_first_call(set_name: str, variant: str) -> dict:
    """First and second call of one variant in a fresh process with an empty kernel cache."""
    with tempfile.TemporaryDirectory() as home:
        env = {**os.environ, "HOME": home}
        cmd = [sys.executable, __file__, "--cold-child", set_name, variant]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True, cwd=Path(__file__).parent.parent)
    return json.loads(out.stdout.strip().splitlines()[-1])


def cold_child(set_name: str, variant: str) -> None:
    forward.use_variant("llvm_ad_rgb")
    values = SETS[set_name]
    v = Variants(renderer(values), values)
    first, _ = timed(lambda: v.run(variant))
    second, _ = timed(lambda: v.run(variant))
    print(json.dumps({"first": first, "second": second}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--cold", action="store_true", help="also time first calls with an empty kernel cache")
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("results_jacobian.md"))
    parser.add_argument("--cold-child", nargs=2, metavar=("SET", "VARIANT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.cold_child:
        cold_child(*args.cold_child)
        return
    variant_name = forward.use_variant("llvm_ad_rgb")

    results = {}
    for set_name, values in SETS.items():
        v = Variants(renderer(values), values)
        times = {name: [] for name in VARIANTS}
        outputs = {}
        for round_ in range(args.repeats + 1):
            for name in VARIANTS:
                t, out = timed(lambda v=v, name=name: v.run(name))
                times[name].append(t)
                if round_ == 0:
                    outputs[name] = out
        ref_img, ref_jac = outputs["passes"][0][0], outputs["passes"][1][0]
        ref_low = v.r.jacobian_passes(list(values), spp=SPP, seed=SEED, grad_spp=GRAD_SPP)[1][0]
        scale = np.abs(ref_jac).max()
        rows = []
        for name in VARIANTS:
            img, jac = outputs[name][0][0], outputs[name][1][0]
            low = "grad_spp" in name
            err = np.abs(jac - (ref_low if low else ref_jac)).max() / scale
            noise = np.sqrt(np.mean((jac - ref_jac) ** 2) / np.mean(ref_jac**2)) if low else None
            rows.append({
                "variant": name,
                "median": statistics.median(times[name][1:]),
                "first": times[name][0],
                "img_err": float(np.abs(img - ref_img).max()),
                "jac_err": float(err),
                "noise": noise,
                "recordings": v.recordings(name),
            })
        base = rows[0]["median"]
        for row in rows:
            row["ratio"] = row["median"] / base
            print(
                f"{set_name:16s} {row['variant']:32s} {row['median'] * 1e3:7.1f} ms  x{row['ratio']:.2f}  "
                f"first {row['first'] * 1e3:7.0f} ms  jac err {row['jac_err']:.1e}  img err {row['img_err']:.1e}",
                flush=True,
            )
            if args.cold:
                row["cold"] = cold_first_call(set_name, row["variant"])
                print(f"{'':16s} {'':32s} cold first call {row['cold']['first']:.2f} s, then {row['cold']['second'] * 1e3:.0f} ms", flush=True)
        results[set_name] = (rows, len(v.r._tangents(v.r.params[0], list(values))), len(v.r.jacobian(list(values), spp=SPP, seed=SEED)[2]))

    lines = [
        "# Jacobian timings",
        "",
        f"`python benchmarks/bench_jacobian.py --repeats {args.repeats}{' --cold' if args.cold else ''}`: "
        f"{RES}x{RES} sphere, {SPP} spp, `prb` max_depth 2, three point lights, `omats2`; variant "
        f"`{variant_name}`, Mitsuba {mi.__version__}, Dr.Jit {dr.__version__}, "
        f"{platform.processor() or platform.machine()} ({_cpus()} CPUs, shared). One process; every round "
        "calls each variant once (interleaved), medians of the rounds after the first. Each timing is "
        "a whole `jacobian()` (image and Jacobian, to NumPy). *First* is the first call in this "
        "process: tracing, recording a frozen function, and compiling or loading kernels from "
        "Dr.Jit's on-disk cache (earlier variants' kernels already in memory)."
        + (" *Cold first* is the first call in a fresh process with an empty kernel cache (every "
           "kernel compiled), *then* its second call." if args.cold else ""),
        (
            "*Error* is the largest absolute difference from variant 0's Jacobian over its largest "
            "absolute entry (the grad_spp variant: from variant 0 at the same grad_spp); *noise* the "
            "relative RMS difference of the grad_spp Jacobian from the full-spp one."
        ),
        "",
        (
            "Variants: 0 `passes` = `mi.render` + one `render_forward` per tangent (the old `jacobian()`, "
            "now `jacobian_passes()`); 1 `freeze` = those passes through `dr.freeze`; 2 `reuse` = the image "
            "render keeps PRB's primal state and each tangent runs only PRB's differential replay; "
            "3 `reuse+freeze`; 4 `one pass` = all tangents in one path replay; 5 `one pass+freeze` = the "
            "shipped `jacobian()`; 6 the same with fewer spp for the derivatives (not the default)."
        ),
    ]
    for set_name, (rows, n_tangents, n_columns) in results.items():
        cold = args.cold
        lines += [
            "",
            f"## {set_name}: {n_tangents} tangents, {n_columns} columns",
            "",
            "| variant | median (ms) | / passes | first (ms) |" + (" cold first (s) | then (ms) |" if cold else "")
            + " error | recordings |",
            "|---|---:|---:|---:|" + ("---:|---:|" if cold else "") + "---:|---:|",
        ]
        for i, row in enumerate(rows):
            err = f"{row['jac_err']:.1e}" + (f" (noise {row['noise']:.2f})" if row["noise"] is not None else "")
            lines.append(
                f"| {i} {row['variant']} | {row['median'] * 1e3:.1f} | {row['ratio']:.2f} | {row['first'] * 1e3:.0f} |"
                + (f" {row['cold']['first']:.2f} | {row['cold']['second'] * 1e3:.0f} |" if cold else "")
                + f" {err} | {row['recordings'] if row['recordings'] is not None else '-'} |"
            )
    args.out.write_text("\n".join(lines) + "\n" + NOTES)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
