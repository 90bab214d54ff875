"""Converting OMATS1 materials to OMATS2: what ``omats-fit convert`` does."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


def convert(materials, out_dir, *, workers: int | None = None, cluster: str | None = None, report=None,
            time_limit: float | None = None, library: Sequence[Path] = (), progress: bool = False, on_entry=None):
    """Convert OMATS1 materials to OMATS2, as ``omats-fit convert`` does:
    ``materials`` is one ``.mat`` path, a folder, or a list of them; each
    converted file is written into ``out_dir`` as it is done (a complete one
    there already is skipped). Returns the batch's result
    (:class:`omats_fit.conversion.batch.BatchResult`: ``summary``, ``entries``,
    ``failed``); bad files are listed there, not raised."""
    from .batch import convert_batch

    if isinstance(materials, (str, Path)):
        materials = [materials]
    return convert_batch([str(m) for m in materials], Path(out_dir), workers=workers, cluster=cluster, report=report,
                         time_limit=time_limit, progress=progress, on_entry=on_entry, library=list(library))
