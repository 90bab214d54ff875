"""Batch conversion (issue 10): parallel, resumable, one bad file does not
stop the rest, a report of every material; processes and Ray."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from omats_fit import read_material
from omats_fit.cli import main
from omats_fit.conversion.batch import convert_batch
from omats_fit.conversion.catalogue import complete_output, gather_inputs

#: Already OMATS2 (metallic and roughness given): the batch copies it, so the
#: tests of the batch machinery need no fit.
OMATS2 = "dif 0.5 0.4 0.3\nmetallic 0\nroughness 0.4\nspe 0.2 0.2 0.2\n"
OMATS1 = "dif 0.6 0.3 0.2\nspe 0.5 0.5 0.5\nshi 24\nreflection 0.5\n"
REPO = Path(__file__).resolve().parents[1]
#: Runs ``omats-fit convert`` and stops once it has written N materials (for a kill from outside).
CONVERT_UNTIL = Path(__file__).resolve().with_name("convert_until.py")


def _inputs(folder: Path, n: int, text: str = OMATS2) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        path = folder / f"m{i}.mat"
        path.write_text(text)
        paths.append(path)
    return paths


def test_inputs_are_mat_files_in_any_case(tmp_path):
    (tmp_path / "a.mat").write_text(OMATS2)
    (tmp_path / "B.MAT").write_text(OMATS2)
    (tmp_path / "c.Mat").write_text(OMATS2)
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "sub.mat").mkdir()
    files, problems = gather_inputs([tmp_path, tmp_path / "missing.mat"])
    assert [f.name for f in files] == ["B.MAT", "a.mat", "c.Mat"]
    [problem] = problems
    assert problem["status"] == "failed" and problem["errors"] == ["no such file or directory"]


def test_only_a_complete_valid_output_counts_as_done(tmp_path):
    out = tmp_path / "x.mat"
    assert not complete_output(out)
    out.write_text(OMATS2)
    assert complete_output(out)
    out.write_text(OMATS2[:20])  # cut off: no roughness
    assert not complete_output(out)
    out.write_text(OMATS1)  # not converted
    assert not complete_output(out)
    out.write_bytes(b"\x00\x01binary")
    assert not complete_output(out)


def test_bad_files_are_reported_one_line_each_and_the_rest_go_on(tmp_path, capsys):
    src = tmp_path / "old"
    _inputs(src, 3)
    (src / "short.mat").write_text("dif 0.5 0.5\n")
    # An image not found converts (issue 21); a name that leaves the folder is refused.
    (src / "textured.mat").write_text("dif 0.5 0.5 0.5\ntex image png ../nowhere\n")
    # Not text at all: once "converted" by copying the bytes into the output.
    (src / "noise.mat").write_bytes(np.random.default_rng(1).integers(0, 256, 400, dtype=np.uint8).tobytes())
    (src / "image.mat").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    (src / "wide.mat").write_text("dif 0.5 0.5 0.5\n", encoding="utf-16")
    bad = {"short.mat": "'dif' expects 3 arguments", "textured.mat": "leaves the material's folder", "noise.mat": "error", "image.mat": "error", "wide.mat": "UTF-16"}
    report = tmp_path / "report.json"
    code = main(["convert", str(src), "--out-dir", str(tmp_path / "new"), "--workers", "1", "--report", str(report), "--quiet"])
    assert code == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == len(bad)
    for name, words in bad.items():
        line = next(line for line in err if name in line)
        assert words in line and line.startswith(f"{src / name}:") and line.count(name) == 1, line
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == ["m0.mat", "m1.mat", "m2.mat"]
    data = json.loads(report.read_text())
    by_name = {Path(e["file"]).name: e for e in data["materials"]}
    assert set(by_name) == {"m0.mat", "m1.mat", "m2.mat", *bad}
    assert {by_name[f"m{i}.mat"]["status"] for i in range(3)} == {"converted"}
    assert all(by_name[name]["status"] == "failed" and by_name[name]["errors"] for name in bad)
    assert all("time_s" in e and "errors" in e for e in data["materials"])
    assert data["summary"]["converted"] == 3 and data["summary"]["failed"] == len(bad)


def _run_cli(args):
    return subprocess.run(
        [sys.executable, "-m", "omats_fit", "convert", *args], cwd=REPO, capture_output=True, text=True, timeout=900
    )


def _kill_once_written(args, outputs: list[Path], n: int, log: Path) -> int:
    """Run ``convert args`` in a process group of its own, stopping once it
    has written ``n`` materials (:data:`CONVERT_UNTIL`), and kill the whole
    group (the batch and its workers) with SIGKILL as soon as ``n`` of
    ``outputs`` are complete; returns its exit status."""
    with log.open("w") as stderr:
        process = subprocess.Popen([sys.executable, str(CONVERT_UNTIL), str(n), "convert", *args], cwd=REPO,
                                   stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)
    try:
        deadline = time.monotonic() + 900
        while sum(complete_output(p) for p in outputs) < n:
            assert process.poll() is None, f"ended before it was killed: {log.read_text()}"
            assert time.monotonic() < deadline, "no outputs in 15 minutes"
            time.sleep(0.05)
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=60)
    return process.returncode


def _check_resume(tmp_path, text, workers, kill_after):
    src, out, report = tmp_path / "old", tmp_path / "new", tmp_path / "report.json"
    inputs = _inputs(src, 6, text)
    args = [str(src), "--out-dir", str(out), "--workers", str(workers), "--report", str(report), "--quiet"]
    killed = _kill_once_written(args, [out / p.name for p in inputs], kill_after, tmp_path / "killed.log")
    assert killed == -signal.SIGKILL, (tmp_path / "killed.log").read_text()
    done = sorted(out.iterdir())
    assert len(done) == kill_after and all(complete_output(p) for p in done)  # no half files, no temporaries
    before = {p.name: (p.stat().st_mtime_ns, p.read_text()) for p in done}
    # A half-written file (from a tool that does not write atomically) is not "done".
    left = sorted(set(p.name for p in inputs) - set(before))
    (out / left[0]).write_text(text[:10])

    again = _run_cli(args)
    assert again.returncode == 0, again.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in inputs)
    for name, (mtime, content) in before.items():  # the finished ones were not redone
        assert (out / name).stat().st_mtime_ns == mtime and (out / name).read_text() == content
    statuses = {Path(e["file"]).name: e["status"] for e in json.loads(report.read_text())["materials"]}
    assert sorted(n for n, s in statuses.items() if s == "skipped") == sorted(before)
    assert sorted(n for n, s in statuses.items() if s == "converted") == left
    assert all(read_material(out / n).roughness is not None for n in left)


def test_a_killed_batch_resumes_without_redoing_finished_files(tmp_path):
    _check_resume(tmp_path, OMATS2, workers=1, kill_after=2)


@pytest.mark.slow
def test_a_killed_batch_of_omats1_files_resumes_with_two_workers(tmp_path):
    _check_resume(tmp_path, OMATS1, workers=2, kill_after=2)


def test_worker_processes_convert_in_parallel(tmp_path):
    _inputs(tmp_path / "old", 3)
    (tmp_path / "old" / "bad.mat").write_text("dif 0.5 0.5\n")
    result = convert_batch([tmp_path / "old"], tmp_path / "new", workers=2, progress=False)
    assert result.engine == "2 processes"
    assert [e["status"] for e in result.entries] == ["failed", "converted", "converted", "converted"]
    assert len(result.failed) == 1 and result.summary["converted"] == 3


def test_one_omats1_conversion_in_process_is_written_with_its_evidence(tmp_path, variant):
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "lacquer.mat").write_text(OMATS1)
    report = tmp_path / "r.json"
    result = convert_batch([tmp_path / "old"], tmp_path / "new", workers=1, report=report, progress=False)
    [entry] = result.entries
    assert entry["status"] == "converted" and entry["written"] in ("refit", "analytic")
    errors = entry["image_error"]
    assert errors["written"] == min(errors["refit"], errors["analytic"]) or entry["written"] == "analytic"
    m = read_material(tmp_path / "new" / "lacquer.mat")
    assert m.metallic is not None and m.roughness is not None and m.shininess == 24.0
    assert json.loads(report.read_text())["materials"][0]["image_error"] == errors


def _ray():
    return pytest.importorskip("ray", reason="Ray is not installed: pip install 'omats-fit[cluster]'")


@pytest.fixture
def local_ray():
    ray = _ray()
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_converts_a_batch_one_task_per_material(tmp_path, local_ray):
    _inputs(tmp_path / "old", 3)
    (tmp_path / "old" / "bad.mat").write_text("dif 0.5 0.5\n")
    result = convert_batch([tmp_path / "old"], tmp_path / "new", cluster="local", progress=False)
    assert result.engine.startswith("ray")
    assert [e["status"] for e in result.entries] == ["failed", "converted", "converted", "converted"]
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == ["m0.mat", "m1.mat", "m2.mat"]


@pytest.mark.slow
def test_ray_refits_an_omats1_material(tmp_path, local_ray):
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "lacquer.mat").write_text(OMATS1)
    result = convert_batch([tmp_path / "old"], tmp_path / "new", cluster="local", progress=False)
    [entry] = result.entries
    assert entry["status"] == "converted" and "image_error" in entry


# -- issue 24: a missing out-dir, a shared report, Ctrl-C with workers ----------


def test_a_missing_out_dir_is_made_and_a_first_failure_loses_nothing(tmp_path):
    (tmp_path / "a.mat").write_text("dif 0.5 0.5\n")  # bad: converted (and failed) first
    (tmp_path / "b.mat").write_text(OMATS2)
    new = tmp_path / "NEW"
    code = main(["convert", str(tmp_path / "a.mat"), str(tmp_path / "b.mat"), "--out-dir", f"{new}/",
                 "--report", str(new / "rep.json"), "--workers", "1", "--quiet"])
    assert code == 1
    assert (new / "b.mat").read_text() and not (new / "a.mat").exists()
    statuses = {Path(e["file"]).name: e["status"] for e in json.loads((new / "rep.json").read_text())["materials"]}
    assert statuses == {"a.mat": "failed", "b.mat": "converted"}


def test_two_runs_sharing_a_report_keep_each_others_entries(tmp_path):
    report = tmp_path / "rep.json"
    first, second = _inputs(tmp_path / "one", 2), _inputs(tmp_path / "two", 1)
    convert_batch(first, tmp_path / "new1", workers=1, report=report, progress=False)
    convert_batch(second, tmp_path / "new2", workers=1, report=report, progress=False)
    data = json.loads(report.read_text())
    assert sorted(e["file"] for e in data["materials"]) == sorted(map(str, first + second))
    assert data["summary"]["converted"] == 1 and data["summary"]["entries_of_other_runs"] == 2


@pytest.mark.slow
def test_ctrl_c_during_a_batch_with_two_workers_ends_promptly_keeping_what_is_done(tmp_path):
    src, out = tmp_path / "old", tmp_path / "new"
    _inputs(src, 1, OMATS2)  # m0.mat: copied at once
    for i in range(1, 4):
        (src / f"o{i}.mat").write_text(OMATS1)  # refitted: seconds each
    process = subprocess.Popen(
        [sys.executable, "-m", "omats_fit", "convert", str(src), "--out-dir", str(out), "--workers", "2", "--quiet"],
        cwd=REPO, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )
    deadline = time.monotonic() + 300
    while not (out / "m0.mat").exists() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.05)
    assert (out / "m0.mat").exists(), process.communicate()[1]
    os.killpg(process.pid, signal.SIGINT)  # as Ctrl-C does: the whole process group
    sent = time.monotonic()
    err = process.communicate(timeout=60)[1]
    assert process.returncode == 130, err
    assert time.monotonic() - sent < 5, "took more than a few seconds"  # 13 s before (waited for the workers)
    # Nothing after the program's last line: multiprocessing's resource tracker warned of "leaked
    # semaphore objects" when the pool's manager thread outlived the program (stop_pool).
    assert err.strip().splitlines()[-1] == "omats-fit: interrupted" and "Traceback" not in err
    assert "leaked" not in err and "resource_tracker" not in err, err
    assert complete_output(out / "m0.mat")


def test_a_pool_stopped_mid_batch_leaves_no_semaphore_to_the_resource_tracker(tmp_path, monkeypatch):
    """The pool's queues unlink their named semaphores (and tell the resource
    tracker) only when they are freed, which its manager thread delays: a
    pool stopped by Ctrl-C is done with them when ``stop_pool`` returns, so
    a program ending at once (``os._exit``) leaves the tracker nothing to
    warn of."""
    from multiprocessing import resource_tracker

    from omats_fit.conversion.catalogue import Job
    from omats_fit.conversion.workers import process_pool

    held, register, unregister = set(), resource_tracker.register, resource_tracker.unregister

    def registering(name, rtype):
        held.add(name)
        register(name, rtype)

    def unregistering(name, rtype):
        held.discard(name)
        unregister(name, rtype)

    monkeypatch.setattr(resource_tracker, "register", registering)
    monkeypatch.setattr(resource_tracker, "unregister", unregistering)
    # The race made sure to be lost: the manager thread lets go of the queues
    # after it has joined the workers, which took longer than the program's
    # end in about one Ctrl-C out of two (private, but in every CPython since 3.9).
    from concurrent.futures.process import _ExecutorManagerThread

    join = _ExecutorManagerThread.join_executor_internals

    def slow_join(thread):
        time.sleep(0.5)
        join(thread)

    monkeypatch.setattr(_ExecutorManagerThread, "join_executor_internals", slow_join)
    [copied] = _inputs(tmp_path / "omats2", 1)
    refitted = _inputs(tmp_path / "omats1", 2, OMATS1)  # seconds each: under way when the pool stops
    jobs = [Job(str(p), str(tmp_path / "new" / f"{i}.mat")) for i, p in enumerate([copied, *refitted])]
    stream = process_pool(jobs, workers=2)
    next(stream)  # the copy is back, the refits under way
    assert held, "the pool's queues hold no named semaphores: this test sees nothing"
    stream.close()  # as the batch's loop ends on Ctrl-C
    assert held == set()
