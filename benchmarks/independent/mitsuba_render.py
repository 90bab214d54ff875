"""Render jobs with Mitsuba 3's own ``principled`` BSDF (Disney-based), through
the plain Mitsuba API: none of omats-fit's plugins or scene code.

    python -m benchmarks.independent.mitsuba_render JOBS.json

Jobs as for ``cycles_render.py`` (written by ``render.py``); the material
entries here are already mapped to ``principled``'s parameters (``jobs.py``).
Variant ``llvm_ad_rgb`` (the one the venv's Dr.Jit runs on CPU), integrator
``path``, box-filtered film, independent sampler.
"""

from __future__ import annotations

import json
import sys
import time

import mitsuba as mi

mi.set_variant("llvm_ad_rgb")


def sensor(cam: dict, spp: int) -> dict:
    return {
        "type": "perspective",
        "fov": float(cam["fov"]),
        "fov_axis": cam["fov_axis"],
        "to_world": mi.ScalarTransform4f().look_at(origin=cam["position"], target=cam["target"], up=cam["up"]),
        "film": {"type": "hdrfilm", "width": int(cam["width"]), "height": int(cam["height"]),
                 "pixel_format": "rgb", "rfilter": {"type": "box"}},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


def emitter(light: dict) -> dict:
    if light["type"] == "point":
        return {"type": "point", "position": light["position"], "intensity": {"type": "rgb", "value": light["intensity"]}}
    if light["type"] == "envmap":
        d = {"type": "envmap", "filename": light["file"], "scale": float(light.get("scale", 1.0))}
        if light.get("to_world"):
            d["to_world"] = mi.ScalarTransform4f(light["to_world"])
        return d
    raise ValueError(f"mitsuba_render: light type {light['type']!r} is not mapped")


def scene(job: dict) -> dict:
    s = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 4},
        "sensor": sensor(job["camera"], job["spp"]),
        "sample": {"type": "sphere", "center": job["sample"]["center"], "radius": float(job["sample"]["radius"]),
                   "bsdf": {"type": "principled", **job["principled"]}},
    }
    for i, light in enumerate(job["lights"]):
        s[f"light_{i}"] = emitter(light)
    return s


def render(job: dict) -> float:
    start = time.time()
    image = mi.render(mi.load_dict(scene(job)), spp=int(job["spp"]), seed=int(job["seed"]))
    mi.Bitmap(image).write(job["out"])
    return time.time() - start


def main(argv: list[str]) -> None:
    for job in json.loads(open(argv[0]).read()):
        print(f"mitsuba: {job['out']} ({render(job):.1f} s)", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
