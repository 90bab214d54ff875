"""Rendering a material as a capture's cameras see it: what ``omats-fit render`` does.

>>> from omats_fit import render_capture
>>> image = render_capture("out/red_lacquer.mat", "examples/red_lacquer")[0]
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np


def _use_variant() -> None:
    """The default Mitsuba variant, unless the caller chose one."""
    import mitsuba as mi

    from .. import forward

    if mi.variant() is None:
        forward.use_variant()


class RendererError(ValueError):
    """The renderer asked for cannot draw this material."""


def render_capture(material, capture, *, renderer: str = "path", spp: int = 64, seed: int = 0,
                   library: Sequence[Path] = (), sizes: Sequence[tuple[int, int]] | None = None) -> list[np.ndarray]:
    """Render ``material`` as each photo of ``capture`` shows the sample (the
    rig's camera alone where the capture has no photo), as ``omats-fit
    render`` does: linear RGB, ``(height, width, 3)`` float32, with each
    photo's ``exposure`` applied so that the image compares with the photo.

    ``material``: a :class:`~omats_fit.Material` or a ``.mat`` path (its
    texture images are looked for beside it, then under the ``library``
    roots). ``renderer``: ``"path"`` (the path tracer, ``spp`` samples per
    pixel) or ``"deferred"`` (what the fit draws: Common materials only,
    ``sqrt(spp)`` x ``sqrt(spp)`` rays per pixel). ``sizes``: each image's
    ``(width, height)``, by default the camera's or its photo's.
    """
    return list(iter_renders(material, capture, renderer=renderer, spp=spp, seed=seed, library=library, sizes=sizes))


def iter_renders(material, capture, *, renderer: str = "path", spp: int = 64, seed: int = 0,
                 library: Sequence[Path] = (), sizes: Sequence[tuple[int, int]] | None = None) -> Iterator[np.ndarray]:
    """:func:`render_capture`, one image at a time (a capture of many large
    photos need not be held at once)."""
    import dataclasses

    import mitsuba as mi

    from ..capture.capture_file import Capture, load_capture
    from ..forward.scene import scene_dict
    from ..mat.matfile import read_material
    from .scene_material import image_resolver, material_type, path_depth, scene_material

    _use_variant()
    mat_file = None
    if not hasattr(material, "maps"):
        mat_file = Path(material)
        material = read_material(mat_file, library=library)
    capture = capture if isinstance(capture, Capture) else load_capture(capture, photos_must_exist=False)
    shots = [(p.camera, p.lights, p) for p in capture.photos] or [(capture.camera, capture.lights, None)]
    # Images of a Material built in Python are looked for in the capture's folder.
    resolve = image_resolver(mat_file or capture.path / "material.mat", library=library)
    shading = scene_material(material, resolve_image=resolve, center=capture.sample.center)
    if renderer == "deferred" and (material_type(material) != "common" or "emitter" in shading):
        raise RendererError(f"deferred shading draws Common materials only, not {material_type(material)}: use the path tracer")
    for i, (camera, lights, photo) in enumerate(shots):
        if sizes is not None:
            camera = dataclasses.replace(camera, width=sizes[i][0], height=sizes[i][1])
        if renderer == "deferred":
            image = _render_deferred(shading, capture.sample, camera, lights, spp, seed)
        else:
            scene = mi.load_dict(scene_dict(capture.sample, camera, lights, shading, spp=spp, max_depth=path_depth(material)))
            image = np.array(mi.render(scene, spp=spp, seed=seed), dtype=np.float32)
        if photo is not None and photo.exposure != "fit":
            image /= 2.0 ** float(photo.exposure)  # the photo's values times 2^EV are radiance
        yield image


def _render_deferred(shading, sample, camera, lights, spp: int, seed: int) -> np.ndarray:
    from ..forward.deferred import DeferredRenderer
    from ..forward.render import View

    subpixels = max(1, round(spp**0.5))
    renderer = DeferredRenderer(sample, [View(camera, tuple(lights))], shading["bsdf"], subpixels=subpixels, seed=seed)
    return renderer.render()[0].astype(np.float32)
