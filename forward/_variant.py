"""Choosing the Mitsuba variant and registering our plugins for it."""

from __future__ import annotations

import importlib

import mitsuba as mi

#: Plugin modules registered by :func:`use_variant`, each ending in its own
#: ``mi.register_bsdf`` call (Mitsuba's convention: one plugin per file).
PLUGIN_MODULES: list[str] = [
    "omats_fit.forward.omats1_bsdf",
    "omats_fit.forward.omats2_bsdf",
    "omats_fit.forward.textures",
]


def _cuda_available() -> bool:
    try:
        import drjit as dr

        return bool(dr.has_backend(dr.JitBackend.CUDA))
    except Exception:  # no CUDA driver: Dr.Jit raises on probing
        return False


def use_variant(name: str | None = None) -> str:
    """Set the Mitsuba variant and register the OMATS plugins for it.

    Parameters
    ----------
    name : str, optional
        A Mitsuba variant such as ``"llvm_ad_rgb"``. By default
        ``"cuda_ad_rgb"`` when a CUDA GPU is present, else ``"llvm_ad_rgb"``.

    Returns
    -------
    str
        The variant in use.
    """
    if name is None:
        name = "cuda_ad_rgb" if _cuda_available() else "llvm_ad_rgb"
    if mi.variant() != name:
        mi.set_variant(name)
    for module in PLUGIN_MODULES:
        # Plugins are classes of the active variant: (re)load them after each switch.
        mod = importlib.import_module(module)
        importlib.reload(mod)
    return name
