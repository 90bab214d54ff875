"""Time the forward model: the ``omats2`` plugin against Mitsuba's ``principled``.

For a 128x128 sphere at 16 spp (``prb``, direct light only, as the fit renders
it) under three point lights and under a constant environment, this times a
primal render and a full forward-mode Jacobian (one ``render_forward`` pass
per scalar parameter component) and writes the medians to
``benchmarks/results_forward.md``.

Usage: ``python benchmarks/bench_forward.py [--repeats N]``
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from omats_fit import forward

RES, SPP = 128, 16

# Similar lobes: glTF metallic-roughness + clearcoat + sheen, and the Disney
# counterparts (principled's specular 0.5 is F0 = 0.04, like glTF).
BSDFS = {
    "omats2": {
        "bsdf": {
            "type": "omats2",
            "base_color": {"type": "rgb", "value": [0.7, 0.4, 0.2]},
            "metallic": 0.3,
            "roughness": 0.35,
            "clearcoat": 0.5,
            "clearcoat_roughness": 0.2,
            "sheen": 0.5,
            "sheen_color": {"type": "rgb", "value": [0.9, 0.8, 0.7]},
            "sheen_roughness": 0.5,
        },
        # (key, components): one forward pass per component.
        "parameters": [
            ("base_color", 3), ("metallic", 1), ("roughness", 1), ("clearcoat", 1),
            ("clearcoat_roughness", 1), ("sheen", 1), ("sheen_color", 3), ("sheen_roughness", 1),
        ],
    },
    "principled": {
        "bsdf": {
            "type": "principled",
            "base_color": {"type": "rgb", "value": [0.7, 0.4, 0.2]},
            "metallic": 0.3,
            "roughness": 0.35,
            "clearcoat": 0.5,
            "clearcoat_gloss": 0.8,
            "sheen": 0.5,
            "sheen_tint": 0.5,
        },
        "parameters": [
            ("base_color.value", 3), ("metallic.value", 1), ("roughness.value", 1), ("clearcoat.value", 1),
            ("clearcoat_gloss.value", 1), ("sheen.value", 1), ("sheen_tint.value", 1),
        ],
    },
}


def _point(position, intensity):
    return {"type": "point", "position": position, "intensity": {"type": "rgb", "value": intensity}}


LIGHTINGS = {
    "3 point lights": {
        "key": _point([3.0, -4.0, 2.5], 30.0),
        "fill": _point([-4.0, -2.0, 1.0], 10.0),
        "rim": _point([-3.0, 3.5, 1.0], 20.0),
    },
    "constant environment": {"env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.5}}},
}


def scene(bsdf: dict, lights: dict) -> mi.Scene:
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "prb", "max_depth": 2},
            "sensor": {
                "type": "perspective",
                "fov": 28,
                "to_world": mi.ScalarTransform4f().look_at(origin=[0, -5, 0.8], target=[0, 0, 0], up=[0, 0, 1]),
                "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": SPP},
            },
            "sample": {"type": "sphere", "bsdf": bsdf},
            **lights,
        }
    )


def primal(scene: mi.Scene, seed: int) -> np.ndarray:
    # Converting to NumPy waits for the kernels to finish.
    return np.array(mi.render(scene, seed=seed, spp=SPP))


def jacobian(scene: mi.Scene, params: mi.SceneParameters, parameters, seed: int) -> np.ndarray:
    integrator = scene.integrator()
    columns = []
    for name, components in parameters:
        value = params[f"sample.bsdf.{name}"]
        for c in range(components):
            dr.enable_grad(value)
            params.update()
            tangent = 1.0 if components == 1 else type(value)(*(float(i == c) for i in range(3)))
            dr.set_grad(value, tangent)
            columns.append(np.array(integrator.render_forward(scene, params=params, seed=seed, spp=SPP)))
            dr.disable_grad(value)
            params.update()
    return np.stack(columns, axis=-1)


def timed(fn, repeats: int) -> tuple[float, float]:
    """(first call, median of the next ``repeats`` calls) in seconds."""
    times = []
    for _ in range(repeats + 1):
        start = time.perf_counter()
        fn()
        dr.sync_thread()
        times.append(time.perf_counter() - start)
    return times[0], statistics.median(times[1:])


def _cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("results_forward.md"))
    args = parser.parse_args()
    variant = forward.use_variant("llvm_ad_rgb")

    rows = []
    for lighting, lights in LIGHTINGS.items():
        for name, spec in BSDFS.items():
            s = scene(spec["bsdf"], lights)
            params = mi.traverse(s)
            passes = sum(n for _, n in spec["parameters"])
            first_p, render_s = timed(lambda: primal(s, seed=1), args.repeats)
            first_j, jac_s = timed(lambda: jacobian(s, params, spec["parameters"], seed=2), args.repeats)
            rows.append((lighting, name, render_s, first_p, jac_s, first_j, passes))
            print(
                f"{lighting:22s} {name:11s} render {render_s * 1e3:7.1f} ms  jacobian {jac_s:6.2f} s "
                f"({passes} passes, {jac_s / passes * 1e3:6.1f} ms/pass)",
                flush=True,
            )

    lines = [
        "# Forward-model timings",
        "",
        f"`python benchmarks/bench_forward.py --repeats {args.repeats}`: {RES}x{RES} sphere, {SPP} spp, "
        f"`prb` max_depth 2, variant `{variant}`, Mitsuba {mi.__version__}, Dr.Jit {dr.__version__}, "
        f"{platform.processor() or platform.machine()} ({_cpus()} CPUs). Medians of {args.repeats} "
        "runs after a first run, which compiles the kernels (less so when Dr.Jit's on-disk kernel cache "
        "already holds them); every timing ends with a NumPy conversion and `dr.sync_thread()`.",
        "A Jacobian is one `render_forward` pass per scalar component (a colour counts 3).",
        "",
        "| lighting | BSDF | render (ms) | first render (ms) | Jacobian (s) | passes | per pass (ms) "
        "| first Jacobian (s) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for lighting, name, render_s, first_p, jac_s, first_j, passes in rows:
        lines.append(
            f"| {lighting} | {name} | {render_s * 1e3:.1f} | {first_p * 1e3:.0f} | {jac_s:.2f} | {passes} "
            f"| {jac_s / passes * 1e3:.1f} | {first_j:.2f} |"
        )
    lines += ["", "Ratios omats2 / principled (per render, per Jacobian pass):", ""]
    by = {(r[0], r[1]): r for r in rows}
    for lighting in LIGHTINGS:
        o, p = by[(lighting, "omats2")], by[(lighting, "principled")]
        lines.append(f"* {lighting}: render {o[2] / p[2]:.2f}x, pass {(o[4] / o[6]) / (p[4] / p[6]):.2f}x")
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
