"""Converting whole catalogues: ``omats-fit convert DIR --out-dir NEW/``.

* **Parallel**: ``workers`` processes, or one Ray task per material on a
  cluster (``cluster``: ``ray://HOST:PORT``, or ``RAY_ADDRESS``), results
  collected as they finish (:mod:`.workers`). One worker converts in this process.
* **Resumable**: a complete, valid output (it parses, and has ``metallic``
  and ``roughness``) is skipped (:mod:`.catalogue`). Workers return the
  converted text and this process writes it atomically, so an interrupted
  run leaves no half file; the batch report (:mod:`.batch_report`) is
  rewritten, atomically, after every material.
* **One bad material does not stop the rest**: it is reported, one line, and
  the batch goes on; :attr:`BatchResult.failed` says whether any failed.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Iterable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from ..common.constants import CONVERT_RIG
from ..common.io import atomic_write, atomic_write_text
from .batch_report import previous_entries, summarize, write_report
from .catalogue import Job, gather_inputs, plan_jobs
from .progress import BatchProgress
from .workers import in_process, process_pool, ray_address, ray_tasks


@dataclass
class BatchResult:
    """What a batch did: one entry per material, in input order."""

    entries: list[dict]
    time_s: float
    workers: int  # processes; 0 on a Ray cluster
    engine: str
    summary: dict = field(default_factory=dict)

    @property
    def failed(self) -> list[dict]:
        return [e for e in self.entries if e["status"] == "failed"]


def convert_batch(
    inputs: Iterable[str | Path],
    out_dir: str | Path,
    *,
    workers: int | None = None,
    cluster: str | None = None,
    report: str | Path | None = None,
    time_limit: float | None = None,
    rig: str | Path = CONVERT_RIG,
    progress: bool = True,
    on_entry: Callable[[dict], None] | None = None,
    library: Sequence[str | Path] = (),
) -> BatchResult:
    """Convert every material of ``inputs`` (files, or directories of
    ``.mat`` files) into ``out_dir``, same file names; see the module
    docstring. ``workers``: processes (default: the number of cores);
    ``cluster``: a Ray address (or ``RAY_ADDRESS``; ``"local"``: start a
    local instance, or use the one this process started), instead of processes.
    ``on_entry`` is called with each material's report entry as it finishes.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    report = Path(report) if report else None
    files, entries = gather_inputs(inputs)
    # Made first: the report is written after the first result, a failure
    # perhaps, and a missing folder then ended the batch (the good ones lost).
    out_dir.mkdir(parents=True, exist_ok=True)
    if report:
        report.parent.mkdir(parents=True, exist_ok=True)
    own = {str(f) for f in files} | {e["file"] for e in entries}
    jobs, not_converted = plan_jobs(files, out_dir, previous_entries(report) if report else {}, rig=rig, time_limit=time_limit, library=library)
    entries += not_converted
    for e in entries:
        if on_entry:
            on_entry(e)

    workers, engine, stream = _engine(jobs, workers, cluster)
    result = BatchResult(entries, 0.0, workers, engine)
    with BatchProgress(len(jobs), progress) as bar, _closing(stream):
        for job, outcome in stream:
            entry = _write_outcome(job, outcome)
            entries.append(entry)
            if on_entry:
                on_entry(entry)
            bar.advance(Path(job.source).name, entry["status"])
            if report:
                in_progress = {"engine": engine, "workers": workers, "time_s": time.perf_counter() - t0, "in_progress": True}
                write_report(report, in_progress, entries, own)
    order = {str(f): i for i, f in enumerate(files)}
    entries.sort(key=lambda e: order.get(e["file"], -1))
    result.time_s = time.perf_counter() - t0
    result.summary = summarize(entries, engine=engine, workers=workers, time_s=result.time_s, n_jobs=len(jobs))
    if report:
        write_report(report, result.summary, entries, own)
    return result


def _engine(jobs: Sequence[Job], workers: int | None, cluster: str | None):
    """``(workers, engine's name, stream of (job, outcome))`` for ``jobs``."""
    address = ray_address(cluster)
    workers = max(1, workers or os.cpu_count() or 1)
    if address is not None:  # as many workers as the cluster runs
        return 0, f"ray ({address})", ray_tasks(jobs, address if address != "local" else None)
    if workers == 1 or len(jobs) <= 1:
        return workers, "in process", in_process(jobs)
    workers = min(workers, len(jobs))
    return workers, f"{workers} processes", process_pool(jobs, workers)


def _write_outcome(job: Job, outcome: dict) -> dict:
    """Write a converted material (and the images it needs beside it, if not
    there yet), atomically; its report entry, failed if it cannot be written."""
    entry = outcome["entry"]
    if outcome["text"] is None:
        return entry
    try:
        out = Path(job.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        for texture in outcome["textures"]:
            target = out.parent / Path(texture).name
            if not target.exists():
                atomic_write(target, lambda tmp, src=texture: shutil.copyfile(src, tmp))
        atomic_write_text(out, outcome["text"])
    except OSError as exc:
        return {**entry, "status": "failed", "errors": [f"{job.out}: cannot write: {exc.strerror or exc}"]}
    return entry


@contextmanager
def _closing(stream):
    """Close the engine's generator when the loop ends, normally or by
    Ctrl-C: its pool is shut down then, not when it is collected."""
    try:
        yield stream
    finally:
        close = getattr(stream, "close", None)
        if close is not None:
            close()
