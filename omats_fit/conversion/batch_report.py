"""The batch report (``convert --report``): every material with its status
(``converted``, ``skipped``, ``failed``), the method written, both image
errors, notes, errors and time, under a summary of the whole batch.

It is rewritten, atomically, after every material, so that a killed batch's
report says what was done; entries of another run sharing the file are kept.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path

from ..common.io import atomic_write_text

STATUSES = ("converted", "skipped", "failed")


def summarize(entries: list[dict], *, engine: str, workers: int, time_s: float, n_jobs: int) -> dict:
    """The report's summary: how many of each status, of each method written, and the rate."""
    counts = {s: sum(e["status"] == s for e in entries) for s in STATUSES}
    methods = {}
    for e in entries:
        if e["status"] == "converted":
            kind = e.get("written", e.get("method", "?"))
            methods[kind] = methods.get(kind, 0) + 1
    minutes = time_s / 60.0
    return {
        **counts, "methods": methods, "engine": engine, "workers": workers, "time_s": time_s,
        "materials_per_minute": counts["converted"] / minutes if minutes > 0 and n_jobs else None,
    }


def write_report(path: Path, summary: dict, entries: list[dict], own: set[str]) -> None:
    """Write the batch report, keeping the entries another run wrote there
    for files this run does not convert (``own``): two runs sharing one
    ``--report`` lost each other's entries (the last writer won). Read,
    merged and replaced under a lock on the report's folder."""
    with _locked(path.parent):
        others = [e for e in _report_entries(path) if e.get("file") not in own]
        if others:
            summary = {**summary, "entries_of_other_runs": len(others)}
        text = json.dumps({"summary": summary, "materials": [*entries, *others]}, indent=2, default=_json) + "\n"
        atomic_write_text(path, text)


def previous_entries(path: Path) -> dict:
    """The entries of an earlier run's report, by input file (for the skipped ones)."""
    return {e["file"]: e for e in _report_entries(path) if e.get("status") in ("converted", "skipped") and "file" in e}


@contextmanager
def _locked(folder: Path):
    """An exclusive lock (flock) on ``folder`` while the block runs; none
    where the system has no flock."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _report_entries(path: Path) -> list[dict]:
    """The entries of the report at ``path`` now (none if it is missing or not one)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return [e for e in data.get("materials", []) if isinstance(e, dict)]
    except (OSError, ValueError, TypeError, AttributeError):
        return []


def _json(value):
    if isinstance(value, tuple):
        return list(value)
    if hasattr(value, "item"):
        return value.item()
    return str(value)
