"""What a fit takes and gives: :class:`FitOptions`, :class:`FitResult`, and the parameters a
Common fit can free."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..capture.targets import Target
from ..mat.material import Material
from ..render.scene_material import LOBES

#: Every parameter the Common fit can free, in packing order.
FIT_NAMES = LOBES["core"] + LOBES["clearcoat"] + LOBES["sheen"]

#: Where the core parameters stay when ``--fit`` leaves them out: the spec's
#: default base colour; metallic and roughness have none, so ours are written.
HELD = {"base_color": (1.0, 1.0, 1.0), "metallic": 0.0, "roughness": 0.5}

#: Values of an optional lobe's parameters before the search sets them.
LOBE_START = {
    "clearcoat": {"clearcoat": 0.5, "clearcoat_roughness": 0.1},
    "sheen": {"sheen": 0.5, "sheen_color": (1.0, 1.0, 1.0), "sheen_roughness": 0.5},
}


@dataclass(frozen=True)
class FitOptions:
    """How to fit. ``fit`` names the parameters to free (``None``: decide).
    ``renderer``: ``"auto"`` (deferred shading unless the sample needs
    interreflection), ``"deferred"`` or ``"path"``; ``spp`` and ``seed`` are the
    path tracer's. ``roughness_map``: a roughness map follows the fit (``--maps
    roughness``), so a highlight of mixed lobe widths is the map's to explain,
    not a coat over a rougher base (:func:`.lobe_choice.second_coat_explanation`)."""

    solver: str = "lm"
    fit: tuple[str, ...] | None = None
    time_limit: float | None = None
    renderer: str = "auto"
    spp: int = 16
    check_spp: int = 256
    subpixels: int = 2
    max_steps: int = 40
    elimination_steps: int = 15
    seed: int = 1
    roughness_map: bool = False


@dataclass
class FitResult:
    """The outcome of a fit; colours in ``values`` are sRGB-encoded, as in a ``.mat``."""

    material: Material
    fitted: list[str]
    left_out: dict[str, str]
    values: dict
    uncertainty: dict
    trace: list[dict]
    fit_loss: float
    final_loss: float
    time_s: float
    gain: float | None
    solver: str
    steps: int
    reason: str
    renders: list[np.ndarray] = field(repr=False, default_factory=list)
    verdict: dict = field(default_factory=dict)
    renderer: str = "deferred"
    renderer_reason: str = ""
    #: The pixels ``renders`` and the verdict compare (the photos' own, or,
    #: where the time limit left no every-pixel check, the fit's subset).
    checked: list[Target] = field(repr=False, default_factory=list)
