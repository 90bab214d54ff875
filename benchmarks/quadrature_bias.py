"""How a fixed quadrature biases the fit towards rougher lobes.

    .venv/bin/python -m benchmarks.quadrature_bias

A mirror-like red dielectric (stiff case "roughness 0") is path-traced under the
environment rig (``configs/rigs/envmap.toml``, 96 px, 512 spp). Its fit's loss
(deferred shading, 2 x 2 subpixels) is then computed at roughness 0 to 0.12,
everything else at the truth, with 128 (the solve's), 1,024 and 4,096
directions per pixel. The expected loss is the misfit squared plus the
quadrature's variance, and that variance is largest for the narrowest lobe:
with few directions, a rougher lobe than the truth's fits best. Results go to
``benchmarks/results_quadrature.md``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
ROUGHNESS = (0.0, 0.02, 0.05, 0.08, 0.12)
DIRECTIONS = (128, 1024, 4096)
#: Roughnesses the BSDF half of the directions is drawn for: the truth's, and
#: the search's best point in the fit of this capture.
DRAWN_AT = (0.0, 0.1)
TRUTH = {"base_color": (0.6, 0.3, 0.2), "metallic": 0.0, "roughness": 0.0}


def main() -> int:
    from omats_fit import forward

    forward.use_variant()
    from omats_fit.forward.deferred import DeferredRenderer
    from omats_fit.forward.render import omats2_bsdf

    from . import roundtrip_harness as rt
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.fitting.objective import Objective, Packing, loss_of
    from omats_fit.capture.targets import photo_targets

    directory = ROOT / "out" / "benchmarks" / "quadrature_bias"
    capture = load_capture(rt.write_captures(directory, TRUTH, "envmap", ("exr",), spp=512, size=96)["exr"])
    targets = photo_targets(capture, resolution=96)
    lobes = {"clearcoat": 0.0, "clearcoat_roughness": 0.0, "sheen": 0.0, "sheen_color": (1.0, 1.0, 1.0), "sheen_roughness": 0.5}
    truth = {**lobes, **rt._linear(TRUTH)}
    rows = []
    for drawn in DRAWN_AT:
        for n in DIRECTIONS:
            renderer = DeferredRenderer(capture.sample, [t.view for t in targets], omats2_bsdf({**truth, "roughness": drawn}), n_light_samples=n)
            objective = Objective(renderer, targets, Packing([], False), {})
            losses = []
            for roughness in ROUGHNESS:
                renderer.set({**truth, "roughness": roughness})
                losses.append(loss_of(np.concatenate(objective.residual_parts(renderer.render(), 1.0))))
            rows.append((drawn, n, losses))
            print(drawn, n, " ".join(f"{x:.3g}" for x in losses), flush=True)
    lines = [
        "# A fixed quadrature's bias towards rougher lobes",
        "",
        "`.venv/bin/python -m benchmarks.quadrature_bias`: the fit's loss of a mirror-like red dielectric (truth roughness 0)",
        "path-traced under `configs/rigs/envmap.toml` at 96 px and 512 spp, at each roughness (everything else at the",
        "truth), with deferred shading at 2 x 2 subpixels and n directions per pixel, the BSDF half of them drawn for",
        "the roughness in the first column (the renderer's values when built). The lowest loss of each row is bold.",
        "",
        "| drawn for roughness | directions per pixel | " + " | ".join(f"roughness {r}" for r in ROUGHNESS) + " |",
        "|---|---|" + "---:|" * len(ROUGHNESS),
    ]
    for drawn, n, losses in rows:
        best = int(np.argmin(losses))
        cells = [f"**{x:.3g}**" if i == best else f"{x:.3g}" for i, x in enumerate(losses)]
        lines.append(f"| {drawn} | {n} | " + " | ".join(cells) + " |")
    (ROOT / "benchmarks" / "results_quadrature.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
