"""The library's equivalents of the commands: what ``omats-fit fit``,
``render`` and ``convert`` do, without arguments to parse, files to stage or
exit codes. The command line (:mod:`omats_fit.cli`) parses, calls these,
writes and prints.

>>> from omats_fit import fit, load_capture, write_material
>>> fitted = fit(load_capture("examples/red_lacquer"))
>>> fitted.verdict["status"], fitted.material.roughness
('ok', 0.45...)
>>> write_material("red_lacquer.mat", fitted.material)
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._diagnostics import Diagnostic, InputError
from ._targets import DEFAULT_RESOLUTION, Target


@dataclass
class Fitted:
    """A fit of a capture's photos.

    ``kind``: ``"common"`` or ``"illuminant"``; ``material``: what a ``.mat``
    file holds (for a Common material with the derived OMATS1 keys);
    ``result``: the :class:`~omats_fit.FitResult` (values, uncertainties,
    trace, renders); ``targets``: the photos as the fit compared them.
    """

    kind: str
    material: object
    result: object
    targets: list[Target] = field(repr=False)

    @property
    def verdict(self) -> dict:
        """The verdict: ``status`` ``ok``, ``underdetermined`` or ``poor_fit``."""
        return self.result.verdict


def _use_variant() -> None:
    """The default Mitsuba variant, unless the caller chose one."""
    import mitsuba as mi

    import forward

    if mi.variant() is None:
        forward.use_variant()


def fit(capture, options=None, *, type: str | None = None, resolution: int = DEFAULT_RESOLUTION,
        progress: Callable[[str, int, float], None] | None = None) -> Fitted:
    """Fit a material to ``capture``'s photos (a :class:`~omats_fit.Capture`
    or its directory), as ``omats-fit fit`` does.

    Parameters
    ----------
    capture : Capture or path
        The capture (:func:`~omats_fit.load_capture`) or its directory.
    options : FitOptions, optional
        How to fit (solver, ``--fit``, time limit, renderer).
    type : {"common", "illuminant"}, optional
        The material type; by default chosen from the photos: a sample that
        sends the camera more light than any reflector could under the
        capture's lights is an Illuminant, with a ``poor_fit`` verdict that
        says the capture may be wrong (see :mod:`omats_fit._illuminant`).
    resolution : int, optional
        The longest side, in pixels, the photos are fitted at.
    progress : callable, optional
        Called with ``(phase, step, loss)`` after every solver step.
    """
    from ._capture import Capture, load_capture
    from ._convert import omats1_from_omats2
    from ._fit import FitOptions, fit_targets, start_compiling_for
    from ._illuminant import EMITTING_ALBEDO, apparent_albedo, fit_illuminant
    from ._targets import photo_targets

    _use_variant()
    capture = capture if isinstance(capture, Capture) else load_capture(capture)
    options = options or FitOptions()
    if type not in (None, "illuminant"):  # compiles while the photos are read
        start_compiling_for(capture, options)
    targets = photo_targets(capture, resolution=resolution)
    lit = any(t.view.lights for t in targets)
    kind, unasked = type, None
    if kind is None:
        albedo = apparent_albedo(capture.sample, targets)
        kind = "illuminant" if albedo > EMITTING_ALBEDO else "common"
        if kind == "illuminant" and lit:
            unasked = albedo  # brighter than any reflector under the stated lights: said in the verdict
    if kind == "illuminant":
        result = fit_illuminant(capture.sample, targets, options, unasked=unasked)
        return Fitted(kind, result.material, result, targets)
    if not lit:
        message = "the capture has no light, so a Common material shows nothing: add a [[light]]"
        raise InputError(Diagnostic("error", message, str(capture.path / "capture.toml")))
    # Waited for, so that its threads do not share the cores with the fit (whose clock starts after).
    start_compiling_for(capture, options).join()
    result = fit_targets(capture.sample, targets, options, progress)
    return Fitted(kind, omats1_from_omats2(result.material), result, targets)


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

    from forward.scene import scene_dict

    from ._capture import Capture, load_capture
    from ._matfile import read_material
    from ._scene_material import image_resolver, material_type, path_depth, scene_material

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
    from forward.deferred import DeferredRenderer
    from forward.render import View

    subpixels = max(1, round(spp**0.5))
    renderer = DeferredRenderer(sample, [View(camera, tuple(lights))], shading["bsdf"], subpixels=subpixels, seed=seed)
    return renderer.render()[0].astype(np.float32)


def convert(materials, out_dir, *, workers: int | None = None, cluster: str | None = None, report=None,
            time_limit: float | None = None, library: Sequence[Path] = (), progress: bool = False, on_entry=None):
    """Convert OMATS1 materials to OMATS2, as ``omats-fit convert`` does:
    ``materials`` is one ``.mat`` path, a folder, or a list of them; each
    converted file is written into ``out_dir`` as it is done (a complete one
    there already is skipped). Returns the batch's result
    (:class:`omats_fit._batch.BatchResult`: ``summary``, ``entries``,
    ``failed``); bad files are listed there, not raised."""
    from ._batch import convert_batch

    if isinstance(materials, (str, Path)):
        materials = [materials]
    return convert_batch([str(m) for m in materials], Path(out_dir), workers=workers, cluster=cluster, report=report,
                         time_limit=time_limit, progress=progress, on_entry=on_entry, library=list(library))


__all__ = ["Fitted", "RendererError", "convert", "fit", "iter_renders", "render_capture"]
