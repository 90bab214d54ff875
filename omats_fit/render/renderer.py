"""The renderer of a fit's views: deferred shading (direct light, deterministic), or Mitsuba's
path tracer where the sample reflects light onto itself."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from ..forward.deferred import DEFAULT_LIGHT_SAMPLES, DeferredRenderer
from ..forward.render import ViewRenderer, omats2_bsdf

if TYPE_CHECKING:
    from ..capture.targets import Target


def make_renderer(kind: str, sample, targets: Sequence[Target], values: dict, subpixels: int = 2,
                  light_samples: int = DEFAULT_LIGHT_SAMPLES):
    """The renderer of the targets' views; deferred shading shades only the
    pixels the targets weigh, at ``subpixels`` x ``subpixels`` rays each, with
    ``light_samples`` directions per pixel for area and environment lights."""
    views = [t.view for t in targets]
    if kind == "deferred":
        masks = [t.weight > 0 for t in targets]
        return DeferredRenderer(sample, views, omats2_bsdf(values), pixel_masks=masks, subpixels=subpixels, n_light_samples=light_samples)
    # Light that bounced off the sample once more, where it reflects onto itself.
    return ViewRenderer(sample, views, omats2_bsdf(values), max_depth=4 if sample.interreflection else 2)
