"""A fit of a capture's photos: what ``omats-fit fit`` does, without arguments to parse,
files to stage or exit codes. The library's other commands are
:func:`omats_fit.render.api.render_capture` and :func:`omats_fit.conversion.api.convert`;
the command line (:mod:`omats_fit.cli`) parses, calls these, writes and prints.

>>> from omats_fit import fit, load_capture, write_material
>>> fitted = fit(load_capture("examples/red_lacquer"))
>>> fitted.verdict["status"], fitted.material.roughness
('ok', 0.45...)
>>> write_material("red_lacquer.mat", fitted.material)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from ..capture.targets import DEFAULT_RESOLUTION, Target
from ..common.diagnostics import Diagnostic, InputError
from ..render.api import _use_variant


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
        says the capture may be wrong (see :mod:`omats_fit.fitting.illuminant_fit`).
    resolution : int, optional
        The longest side, in pixels, the photos are fitted at.
    progress : callable, optional
        Called with ``(phase, step, loss)`` after every solver step.
    """
    from ..capture.capture_file import Capture, load_capture
    from ..capture.targets import photo_targets
    from ..mat.omats1 import omats1_from_omats2
    from .common_fit import fit_targets
    from .compile import start_compiling_for
    from .illuminant_fit import EMITTING_ALBEDO, apparent_albedo, fit_illuminant
    from .types import FitOptions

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


__all__ = ["Fitted", "fit"]
