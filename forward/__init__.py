"""The differentiable Mitsuba 3 forward model of OMATS materials.

Nothing here knows about files on disk or optimisers. Call :func:`use_variant`
once before building scenes; it picks a Mitsuba variant and registers the
project's BSDF plugins for it. Importing this package loads no Mitsuba, so its
variant-free parts (:mod:`.constants`) serve code that renders nothing.
"""

__all__ = ["use_variant"]


def use_variant(name: str | None = None) -> str:
    """Set the Mitsuba variant and register the OMATS plugins for it
    (:func:`._variant.use_variant`, which imports Mitsuba)."""
    from ._variant import use_variant as set_variant

    return set_variant(name)
