"""The environment views' quadratures kept on disk (``~/.cache/omats-fit/quadratures``).

A worker drew each quadrature it used (0.2-0.4 s of CPU each, a few dozen per
worker, most of them in its first materials): with 2 workers on 24
materials, each worker's start-up and first draws were about half of the
batch's CPU time. A drawn quadrature depends only on the rig, the plugin,
the values it is drawn at (sampling_values: a few dozen points), the sample
count and the code that draws it, so later processes read it from disk.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

#: The most the folder holds (bytes); the least recently used files go first.
QUADRATURE_CACHE_BYTES = 1 << 30


def cache_folder() -> Path | None:
    """Where drawn quadratures are kept: ``$OMATS_FIT_QUADRATURE_CACHE`` (``off``:
    nowhere), else ``omats-fit/quadratures`` in the user's cache folder
    (``$XDG_CACHE_HOME`` or ``~/.cache``), beside the compiled solver steps."""
    import os

    chosen = os.environ.get("OMATS_FIT_QUADRATURE_CACHE")
    if chosen:
        return None if chosen.lower() == "off" else Path(chosen)
    from ..common.config import compilation_cache_folder

    return compilation_cache_folder().parent / "quadratures"


@functools.lru_cache(maxsize=1)
def _code_digest() -> str:
    """What the drawn samples depend on besides the rig and the values: the
    drawing code, the BSDF plugins and Mitsuba's and Dr.Jit's versions."""
    import hashlib

    import drjit
    import mitsuba

    from .. import forward

    digest = hashlib.sha256(f"{mitsuba.__version__} {drjit.__version__} {mitsuba.variant()}".encode())
    for path in sorted(Path(forward.__file__).parent.glob("*.py")) + [Path(__file__).with_name("rig.py")]:  # sampling_values
        digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()


@functools.lru_cache(maxsize=8)
def _rig_digest(rig) -> str:
    """The rig file and every file its lights and sample name (environment maps, a mesh)."""
    import hashlib

    digest = hashlib.sha256(Path(rig.path).read_bytes())
    files = {str(getattr(rig.sample, "file", None) or "")}
    files |= {str(getattr(light, "file", None) or "") for view in rig.views for light in view.lights}
    for name in sorted(f for f in files if f):
        digest.update(name.encode() + Path(name).read_bytes())
    return digest.hexdigest()


def cache_file(rig, plugin: str, at: tuple, n_light_samples: int, subpixels: int, group) -> Path | None:
    """The file of the quadrature drawn at ``at`` (the sampling values as a
    sorted tuple of items; None: no cache folder)."""
    import hashlib

    folder = cache_folder()
    if folder is None:
        return None
    try:
        key = repr((_code_digest(), _rig_digest(rig), plugin, at, n_light_samples, subpixels, tuple(group)))
    except OSError:  # a file the rig names cannot be read for its digest: no cache
        return None
    return folder / f"{plugin}_{n_light_samples}_{hashlib.sha256(key.encode()).hexdigest()[:32]}.npz"


def load(part, path: Path) -> bool:
    """Shade ``part`` with the quadrature in ``path``; False where there is
    none there (or it cannot be read: it is drawn again)."""
    try:
        with np.load(path) as data:
            arrays = {name: data[name] for name in ("hit", "pixel", "wo", "factor")}
    except (OSError, ValueError, KeyError, EOFError):
        return False
    if arrays["pixel"].size and int(arrays["pixel"].max()) >= part._all.n_pixels:
        return False  # not drawn on these views: drawn again
    part.use_quadrature_arrays(arrays)
    try:
        path.touch()  # recently used: evicted last
    except OSError:
        pass
    return True


def save(part, path: Path) -> None:
    """Keep ``part``'s quadrature in ``path`` (atomically: workers draw the
    same ones at once), then trim the folder to :data:`QUADRATURE_CACHE_BYTES`.
    A folder that cannot be written is left alone: the conversion goes on."""
    import os
    import tempfile

    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as f:
            tmp = f.name
            np.savez(f, **part.quadrature_arrays())
        os.replace(tmp, path)
        total = 0
        for f in sorted(path.parent.glob("*.npz"), key=lambda f: f.stat().st_mtime, reverse=True):
            total += f.stat().st_size
            if total > QUADRATURE_CACHE_BYTES:
                f.unlink(missing_ok=True)
    except OSError:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
