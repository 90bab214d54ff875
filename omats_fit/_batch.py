"""Converting whole catalogues: ``omats-fit convert DIR --out-dir NEW/``.

* **Parallel**: ``workers`` processes (``concurrent.futures`` with the
  ``spawn`` start method: Mitsuba and Dr.Jit do not survive a fork), each
  setting the Mitsuba variant once; or, with ``cluster`` (``ray://HOST:PORT``,
  or ``RAY_ADDRESS``), one Ray task per material, retried on worker loss,
  results collected as they finish. One worker converts in this process.
* **Resumable**: a complete, valid output (it parses, and has ``metallic``
  and ``roughness``) is skipped. Workers return the converted text and this
  process writes it atomically (:mod:`._io`), so an interrupted run leaves no
  half file; the batch report is rewritten (atomically) after every material.
* **One bad material does not stop the rest**: it is reported, one line, and
  the batch goes on; :attr:`BatchResult.failed` says whether any failed.

The batch report lists every material with its status (``converted``,
``skipped``, ``failed``), the method that was written, both image errors,
notes, errors and time.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from contextlib import contextmanager
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from ._constants import CONVERT_RIG
from ._io import atomic_write, atomic_write_text

#: For tests: stop the process (as a kill would) after this many outputs are written.
EXIT_AFTER_ENV = "OMATS_FIT_TEST_EXIT_AFTER"
#: Ray task retries when a worker dies.
RAY_RETRIES = 3


@dataclass(frozen=True)
class Job:
    """One material to convert: its input, its output, and how."""

    source: str
    out: str
    rig: str = str(CONVERT_RIG)
    time_limit: float | None = None
    library: tuple[str, ...] = ()  # roots for qualified image names (--library)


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


# ---- Inputs and outputs -----------------------------------------------------


def is_mat_file(path: Path) -> bool:
    """A ``.mat`` file, the suffix in any case (``.MAT`` from old catalogues)."""
    return path.suffix.lower() == ".mat"


def gather_inputs(paths: Iterable[str | Path]) -> tuple[list[Path], list[dict]]:
    """The ``.mat`` files named or found (not recursively) in the named
    directories, and a failed entry for each name that is neither."""
    files, problems = [], []
    for name in paths:
        path = Path(name)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.is_file() and is_mat_file(p))
            if not found:
                problems.append(_failed(str(path), None, "no .mat files in this directory"))
            files += found
        elif path.is_file():
            files.append(path)
        else:
            problems.append(_failed(str(path), None, "no such file or directory"))
    return files, problems


def complete_output(path: Path) -> bool:
    """Whether ``path`` is a finished conversion: a valid ``.mat`` file with
    ``metallic`` and ``roughness``, as every conversion writes."""
    from ._matfile import load_material

    if not path.is_file():
        return False
    result = load_material(path, textures=False)
    return result.ok and result.material.metallic is not None and result.material.roughness is not None


def _one_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__


def _failed(source: str, out: str | None, *errors: str) -> dict:
    return {"file": source, "out": out, "status": "failed", "errors": list(errors), "time_s": 0.0}


# ---- The work of one material (in a worker) ------------------------------------

_READY = False


def init_worker() -> None:
    """Set the Mitsuba variant once per process."""
    global _READY
    if not _READY:
        import forward

        forward.use_variant()
        _READY = True


def _init_pool_worker() -> None:
    """A pool worker: end with its parent (a killed batch leaves no worker
    converting on for nobody; Linux), and set the variant."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            import signal

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    # Ctrl-C reaches the whole process group: the batch decides (it keeps
    # what is done and ends the workers), not a traceback in each worker.
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    init_worker()


def convert_job(job: Job) -> dict:
    """Convert one material; never raises for a bad material.

    Returns ``{"entry": report entry, "text": the .mat text or None,
    "textures": [image files the output needs beside it]}``.
    """
    from ._diagnostics import InputError

    t0 = time.perf_counter()
    try:
        init_worker()
        entry, text, textures = _convert(job)
    except InputError as exc:
        return {"entry": _failed(job.source, job.out, *[str(d) for d in exc.diagnostics]), "text": None, "textures": []}
    except Exception as exc:  # a bug or a Mitsuba error: report it, and go on with the rest
        return {"entry": _failed(job.source, job.out, f"internal error: {type(exc).__name__}: {exc}"), "text": None, "textures": []}
    entry["time_s"] = time.perf_counter() - t0
    return {"entry": entry, "text": text, "textures": textures}


def _convert(job: Job) -> tuple[dict, str, list[str]]:
    from ._convert import omats2_from_omats1
    from ._matfile import find_texture, format_material, read_material
    from ._refit import convert_material
    from ._scene_material import image_resolver, material_type

    source = Path(job.source)
    m = read_material(source)  # InputError (with line and column) for a bad file
    entry = {"file": job.source, "out": job.out, "status": "converted", "errors": []}
    if m.metallic is not None and m.roughness is not None:
        entry.update(method="copied", written="copied", notes=["already OMATS2 (metallic and roughness given): copied"])
        converted = m
    elif material_type(m) != "common":
        entry.update(method="analytic", written="analytic", notes=[f"a {material_type(m)} material: only Common materials are refitted"])
        converted = omats2_from_omats1(m)
    else:
        from ._fit import FitOptions

        conversion = convert_material(m, FitOptions(time_limit=job.time_limit), rig=Path(job.rig), resolve_image=image_resolver(source, job.library))
        entry.update(conversion.evidence())
        converted = conversion.material
    textures = []
    for texture_map in converted.maps().values():
        found = find_texture(source.parent, texture_map.file_names[0], texture_map.file_types)
        if found is not None:
            textures.append(str(found))
    return entry, format_material(converted), textures


# ---- Engines ---------------------------------------------------------------------


def _in_process(jobs: Sequence[Job]):
    for job in jobs:
        yield job, convert_job(job)


def _process_pool(jobs: Sequence[Job], workers: int):
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_pool_worker)
    pending = {pool.submit(convert_job, job): job for job in jobs}
    try:
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                job = pending.pop(future)
                try:
                    yield job, future.result()
                except Exception as exc:  # the worker process died (killed, out of memory)
                    yield job, {"entry": _failed(job.source, job.out, f"worker failed: {type(exc).__name__}: {exc}"), "text": None, "textures": []}
    except KeyboardInterrupt:
        # Ctrl-C: hand over the conversions already back (they are written),
        # then stop; the ones under way are abandoned.
        for future in [f for f in pending if f.done() and not f.cancelled() and f.exception() is None]:
            yield pending.pop(future), future.result()
        raise
    finally:
        _stop(pool, abandon=bool(pending))


def _stop(pool: ProcessPoolExecutor, *, abandon: bool) -> None:
    """Shut ``pool`` down; with ``abandon``, at once: its workers are ended
    rather than waited for (a Ctrl-C waited 13 s for the conversions under way)."""
    if not abandon:
        pool.shutdown(wait=True)
        return
    processes = list((getattr(pool, "_processes", None) or {}).values())  # private, but in every CPython since 3.2
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(5)


def ray_address(cluster: str | None) -> str | None:
    """The Ray cluster to use: ``cluster``, else ``RAY_ADDRESS``, else None."""
    return cluster or os.environ.get("RAY_ADDRESS") or None


def _ray(jobs: Sequence[Job], address: str | None):
    try:
        import ray
    except ImportError:
        raise RuntimeError("--cluster needs Ray: pip install 'omats-fit[cluster]'") from None
    if not ray.is_initialized():
        try:
            ray.init(address=address, log_to_driver=False)
        except Exception as exc:  # no cluster there, or no Ray Client (grpcio) for ray:// addresses
            hint = " (ray:// addresses need Ray Client: pip install 'omats-fit[cluster]')" if "grpc" in str(exc).lower() else ""
            raise RuntimeError(f"cannot reach the Ray cluster at {address}: {_one_line(exc)}{hint}") from None
    task = ray.remote(max_retries=RAY_RETRIES)(convert_job)
    pending = {task.remote(job): job for job in jobs}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            job = pending.pop(ref)
            try:
                yield job, ray.get(ref)
            except Exception as exc:  # retries exhausted, or the task could not run
                yield job, {"entry": _failed(job.source, job.out, f"Ray task failed: {type(exc).__name__}: {exc}"), "text": None, "textures": []}


# ---- The batch ---------------------------------------------------------------------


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
    files, entries = gather_inputs(inputs)
    previous = _previous_entries(Path(report)) if report else {}
    # Made first: the report is written after the first result, a failure
    # perhaps, and a missing folder then ended the batch (the good ones lost).
    out_dir.mkdir(parents=True, exist_ok=True)
    if report:
        Path(report).parent.mkdir(parents=True, exist_ok=True)
    own = {str(f) for f in files} | {e["file"] for e in entries}
    jobs, seen = [], {}
    for f in files:
        out = out_dir / f.name
        if f.name in seen:
            entries.append(_failed(str(f), str(out), f"another input ({seen[f.name]}) has the same name: one would overwrite the other"))
            continue
        seen[f.name] = f
        if out.resolve() == f.resolve():
            entries.append(_failed(str(f), str(out), "--out-dir would overwrite this input; choose another directory"))
        elif complete_output(out):
            entry = {**previous.get(str(f), {}), "file": str(f), "out": str(out), "status": "skipped", "errors": []}
            entry.setdefault("notes", []).append("a complete output exists: skipped (delete it to convert again)")
            entries.append(entry)
        else:
            jobs.append(Job(str(f), str(out), str(rig), time_limit, tuple(str(d) for d in library)))
    for e in entries:
        if on_entry:
            on_entry(e)

    address = ray_address(cluster)
    workers = max(1, workers or os.cpu_count() or 1)
    if address is not None:
        workers = 0  # as many as the cluster runs
        engine, stream = f"ray ({address})", _ray(jobs, address if address != "local" else None)
    elif workers == 1 or len(jobs) <= 1:
        engine, stream = "in process", _in_process(jobs)
    else:
        workers = min(workers, len(jobs))
        engine, stream = f"{workers} processes", _process_pool(jobs, workers)

    exit_after = int(os.environ.get(EXIT_AFTER_ENV, "0") or 0)
    written = 0
    result = BatchResult(entries, 0.0, workers, engine)
    with _Bar(len(jobs), progress) as bar, _closing(stream):
        for job, outcome in stream:
            entry = outcome["entry"]
            if outcome["text"] is not None:
                try:
                    out = Path(job.out)
                    out.parent.mkdir(parents=True, exist_ok=True)
                    for texture in outcome["textures"]:
                        target = out.parent / Path(texture).name
                        if not target.exists():
                            atomic_write(target, lambda tmp, src=texture: shutil.copyfile(src, tmp))
                    atomic_write_text(out, outcome["text"])
                    written += 1
                except OSError as exc:
                    entry = {**entry, "status": "failed", "errors": [f"{job.out}: cannot write: {exc.strerror or exc}"]}
            entries.append(entry)
            if on_entry:
                on_entry(entry)
            bar.advance(Path(job.source).name, entry["status"])
            if report:
                _write_report(Path(report), result, t0, own)
            if exit_after and written >= exit_after:
                os._exit(137)  # the test of resumability: as if killed here
    order = {str(f): i for i, f in enumerate(files)}
    entries.sort(key=lambda e: order.get(e["file"], -1))
    result.time_s = time.perf_counter() - t0
    result.summary = _summary(result, len(jobs))
    if report:
        _write_report(Path(report), result, t0, own)
    return result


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


def _summary(result: BatchResult, n_jobs: int) -> dict:
    counts = {s: sum(e["status"] == s for e in result.entries) for s in ("converted", "skipped", "failed")}
    methods = {}
    for e in result.entries:
        if e["status"] == "converted":
            kind = e.get("written", e.get("method", "?"))
            methods[kind] = methods.get(kind, 0) + 1
    minutes = result.time_s / 60.0
    return {
        **counts, "methods": methods, "engine": result.engine, "workers": result.workers, "time_s": result.time_s,
        "materials_per_minute": counts["converted"] / minutes if minutes > 0 and n_jobs else None,
    }


def _write_report(path: Path, result: BatchResult, t0: float, own: set[str]) -> None:
    """Write the batch report, keeping the entries another run wrote there
    for files this run does not convert (``own``): two runs sharing one
    ``--report`` lost each other's entries (the last writer won). Read,
    merged and replaced under a lock on the report's folder."""
    summary = result.summary or {"engine": result.engine, "workers": result.workers, "time_s": time.perf_counter() - t0, "in_progress": True}
    with _locked(path.parent):
        others = [e for e in _report_entries(path) if e.get("file") not in own]
        if others:
            summary = {**summary, "entries_of_other_runs": len(others)}
        text = json.dumps({"summary": summary, "materials": [*result.entries, *others]}, indent=2, default=_json) + "\n"
        atomic_write_text(path, text)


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


def _previous_entries(path: Path) -> dict:
    """The entries of an earlier run's report, by input file (for the skipped ones)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return {e["file"]: e for e in data.get("materials", []) if e.get("status") in ("converted", "skipped")}
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return {}


class _Bar:
    """A rich progress bar for the batch (nothing when ``show`` is false or
    there is nothing to do)."""

    def __init__(self, total: int, show: bool):
        self.total, self.show = total, show and total > 0
        self.counts = {"converted": 0, "failed": 0}

    def __enter__(self):
        if self.show:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            self.bar = Progress(
                TextColumn("[bold]converting[/]"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                TextColumn("eta"), TimeRemainingColumn(), TextColumn("{task.description}"), transient=False,
                console=None if sys.stderr.isatty() else _plain_console(),
            )
            self.bar.start()
            self.task = self.bar.add_task("", total=self.total)
        return self

    def advance(self, name: str, status: str) -> None:
        self.counts[status] = self.counts.get(status, 0) + 1
        if self.show:
            failed = f", [red]{self.counts['failed']} failed[/]" if self.counts.get("failed") else ""
            self.bar.update(self.task, advance=1, description=f"{name}{failed}")

    def __exit__(self, *exc):
        if self.show:
            self.bar.stop()


def _plain_console():
    from rich.console import Console

    return Console(file=sys.stderr)
