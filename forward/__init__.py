"""The differentiable Mitsuba 3 forward model of OMATS materials.

Nothing here knows about files on disk or optimisers. Call :func:`use_variant`
once before building scenes; it picks a Mitsuba variant and registers the
project's BSDF plugins for it.
"""

from ._variant import use_variant as use_variant

__all__ = ["use_variant"]
