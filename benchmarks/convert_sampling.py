"""Does an environment view's quadrature need to be drawn at a material's own values?

    python -m benchmarks.convert_sampling

Per environment view of the conversion rig (front, side, front_mirror,
side_mirror), the RMS log error of deferred shading against a 256-spp path
trace, the quadrature drawn at the material's own values or as
:func:`omats_fit.conversion.rig.sampling_values` draws it now: OMATS2 as a
metal of the same roughness (times an offset along the roughness grid),
OMATS1 at fixed diffuse shares and off its shininess. Prints one line per
case (about 2 minutes on 2 loaded cores).
"""

from __future__ import annotations

import numpy as np


def _error(image, truth, inside) -> float:
    return float(np.sqrt(np.mean((np.log1p(image[inside]) - np.log1p(truth[inside])) ** 2)))


def main() -> None:
    from omats_fit import forward

    forward.use_variant()
    from omats_fit.conversion.rig import Rig, RigRenderer, load_rig
    from omats_fit.forward.render import ViewRenderer, omats1_bsdf, omats2_bsdf

    rig = load_rig()
    offsets = (1.0, 1.05, 1.1, 1.22)
    print("omats2 view, material, roughness: own values | as a metal at roughness x", " ".join(map(str, offsets)))
    for vi in (i for i, env in enumerate(rig.environment) if env):
        view = rig.views[vi]
        one = Rig(rig.path, rig.sample, (view,), (rig.names[vi],), rig.weights[vi : vi + 1], (True,))
        inside = rig.weights[vi] > 0
        for name, base, metallic in (("red dielectric", (0.5, 0.1, 0.1), 0.0), ("grey dielectric", (0.8, 0.8, 0.8), 0.0), ("metal", (0.9, 0.8, 0.7), 1.0)):
            for roughness in (0.06, 0.15, 0.35):
                m = {"base_color": base, "metallic": metallic, "roughness": roughness}
                truth = ViewRenderer(rig.sample, [view], omats2_bsdf(m)).render(spp=256, seed=1)[0]
                renderer = RigRenderer(one, "omats2", m, n_light_samples=64)
                errors = []
                for at in [m] + [{"base_color": (0.5,) * 3, "metallic": 1.0, "roughness": roughness * f} for f in offsets]:
                    renderer.parts[1].redraw(at)
                    renderer.set(m)
                    errors.append(_error(renderer.render()[0], truth, inside))
                print(rig.names[vi], name, roughness, f"{errors[0]:.4f} |", " ".join(f"{e:.4f}" for e in errors[1:]), flush=True)
    shares = (0.2, 0.5, 0.8)
    shi_offsets = (1.22, 1.41, 1 / 1.41)
    print("omats1 view, shi, dif: own values | diffuse share", " ".join(map(str, shares)), "| share 0.2 at shi x",
          " ".join(f"{f:.2f}" for f in shi_offsets))
    for vi in (i for i, env in enumerate(rig.environment) if env):
        view = rig.views[vi]
        one = Rig(rig.path, rig.sample, (view,), (rig.names[vi],), rig.weights[vi : vi + 1], (True,))
        inside = rig.weights[vi] > 0
        for dif, spe, shi in (((0.05,) * 3, (0.5,) * 3, 64.0), ((0.6, 0.4, 0.3), (0.05,) * 3, 4.0), ((0.3, 0.05, 0.05), (0.7,) * 3, 128.0), ((0.2,) * 3, (0.4,) * 3, 16.0)):
            m = {"dif": dif, "spe": spe, "shi": shi, "reflection": 0.0, "tra": 0.0}
            truth = ViewRenderer(rig.sample, [view], omats1_bsdf(m)).render(spp=256, seed=1)[0]
            renderer = RigRenderer(one, "omats1", m, n_light_samples=128)
            level = 2.0 / (shi + 2.0)
            errors = []
            at_shares = [{**m, "dif": (s * level,) * 3, "spe": (1.0 - s,) * 3} for s in shares]
            at_shininess = [{**m, "shi": shi * f, "dif": (0.2 * 2.0 / (shi * f + 2.0),) * 3, "spe": (0.8,) * 3} for f in shi_offsets]
            for at in [m] + at_shares + at_shininess:
                renderer.parts[1].redraw(at)
                renderer.set(m)
                errors.append(_error(renderer.render()[0], truth, inside))
            n = 1 + len(shares)
            print(rig.names[vi], shi, dif[0], f"{errors[0]:.4f} |", " ".join(f"{e:.4f}" for e in errors[1:n]), "|",
                  " ".join(f"{e:.4f}" for e in errors[n:]), flush=True)


if __name__ == "__main__":
    main()
