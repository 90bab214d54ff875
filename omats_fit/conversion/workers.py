"""The work of one material, and the engines that run a batch's jobs: in this
process, in worker processes, or on a Ray cluster.

Each engine is a generator of ``(job, outcome)`` pairs in the order the jobs
finish; an outcome is what :func:`convert_job` returns. Worker processes use
the ``spawn`` start method (Mitsuba and Dr.Jit do not survive a fork) and set
the Mitsuba variant once; a Ray task is retried when its worker is lost.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

from .catalogue import Job, failed_entry

#: Ray task retries when a worker dies.
RAY_RETRIES = 3

_READY = False


def init_worker() -> None:
    """Set the Mitsuba variant once per process."""
    global _READY
    if not _READY:
        from .. import forward

        forward.use_variant()
        _READY = True


def _init_pool_worker() -> None:
    """A pool worker: end with its parent (a killed batch leaves no worker
    converting on for nobody; Linux), and set the variant."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    # Ctrl-C reaches the whole process group: the batch decides (it keeps
    # what is done and ends the workers), not a traceback in each worker.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    init_worker()


def _failed_outcome(job: Job, *errors: str) -> dict:
    return {"entry": failed_entry(job.source, job.out, *errors), "text": None, "textures": []}


def convert_job(job: Job) -> dict:
    """Convert one material; never raises for a bad material.

    Returns ``{"entry": report entry, "text": the .mat text or None,
    "textures": [image files the output needs beside it]}``.
    """
    from ..common.diagnostics import InputError

    t0 = time.perf_counter()
    try:
        init_worker()
        entry, text, textures = _convert(job)
    except InputError as exc:
        return _failed_outcome(job, *[str(d) for d in exc.diagnostics])
    except Exception as exc:  # a bug or a Mitsuba error: report it, and go on with the rest
        return _failed_outcome(job, f"internal error: {type(exc).__name__}: {exc}")
    entry["time_s"] = time.perf_counter() - t0
    return {"entry": entry, "text": text, "textures": textures}


def _convert(job: Job) -> tuple[dict, str, list[str]]:
    from ..mat.matfile import find_texture, read_material
    from ..mat.omats1 import omats2_from_omats1
    from ..mat.writer import format_material
    from ..render.scene_material import image_resolver, material_type
    from .refit import convert_material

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
        from ..fitting.types import FitOptions

        conversion = convert_material(m, FitOptions(time_limit=job.time_limit), rig=Path(job.rig), resolve_image=image_resolver(source, job.library))
        entry.update(conversion.evidence())
        converted = conversion.material
    textures = []
    for texture_map in converted.maps().values():
        found = find_texture(source.parent, texture_map.file_names[0], texture_map.file_types)
        if found is not None:
            textures.append(str(found))
    return entry, format_material(converted), textures


def in_process(jobs: Sequence[Job]):
    """The jobs one after the other, in this process."""
    for job in jobs:
        yield job, convert_job(job)


def process_pool(jobs: Sequence[Job], workers: int):
    """The jobs in ``workers`` processes. Closing the generator (the batch's
    loop ended, by Ctrl-C perhaps) ends the workers of the jobs under way."""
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
                    yield job, _failed_outcome(job, f"worker failed: {type(exc).__name__}: {exc}")
    except KeyboardInterrupt:
        # Ctrl-C: hand over the conversions already back (they are written),
        # then stop; the ones under way are abandoned.
        for future in [f for f in pending if f.done() and not f.cancelled() and f.exception() is None]:
            yield pending.pop(future), future.result()
        raise
    finally:
        stop_pool(pool, abandon=bool(pending))


def stop_pool(pool: ProcessPoolExecutor, *, abandon: bool) -> None:
    """Shut ``pool`` down; with ``abandon``, at once: its workers are ended
    rather than waited for (a Ctrl-C waited 13 s for the conversions under way).

    Either way this returns only once the pool's manager thread has ended and
    let go of its queues, whose named semaphores are unlinked then. Shut down
    without waiting, the thread raced the program's end (``os._exit``, as the
    command line ends on Ctrl-C), and in about one Ctrl-C out of two it lost:
    multiprocessing's resource tracker then warned of "5 leaked semaphore objects".
    """
    if abandon:
        processes = list((getattr(pool, "_processes", None) or {}).values())  # private, but in every CPython since 3.2
        for process in processes:
            process.terminate()
        for process in processes:
            process.join(5)
            if process.is_alive():  # deaf to SIGTERM: the wait below would wait for it
                process.kill()
    pool.shutdown(wait=True, cancel_futures=True)


def ray_address(cluster: str | None) -> str | None:
    """The Ray cluster to use: ``cluster``, else ``RAY_ADDRESS``, else None."""
    return cluster or os.environ.get("RAY_ADDRESS") or None


def _one_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__


def ray_tasks(jobs: Sequence[Job], address: str | None):
    """The jobs as Ray tasks on the cluster at ``address`` (None: start a local
    Ray, or use the one this process started)."""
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
                yield job, _failed_outcome(job, f"Ray task failed: {type(exc).__name__}: {exc}")
