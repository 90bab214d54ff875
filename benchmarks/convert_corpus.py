"""OMATS1 -> OMATS2 on the corpus, both ways, and the batch's throughput.

    python -m benchmarks.convert_corpus                 # corpus table + contact sheet
    python -m benchmarks.convert_corpus --throughput 12 # materials/min: 1, 2 workers, local Ray
    python -m benchmarks.convert_corpus --throughput 12 --baseline 24d3c9c   # each engine: 24d3c9c's code, then this
    python -m benchmarks.convert_corpus --resume 100    # a batch killed half-way, restarted
    python -m benchmarks.convert_corpus --resume 1000 --resume-dir out/resume_1000   # repeatable: goes on where it was
    python -m benchmarks.convert_corpus --report        # rewrite results_convert.md only

Every section saves its raw numbers in ``benchmarks/results/convert_*.json``;
``benchmarks/results_convert.md`` is written from all that exist, with the
contact sheet ``benchmarks/convert_contact_sheet.png`` (per material: the
OMATS1 render | the analytic derivation | the refit, each in the rig's four
views, the auto-exposed close-ups at the gain they are compared at;
``--sheet`` redraws it from the saved results). The image error is the fit's loss against the OMATS1 renders
(:func:`omats_fit.conversion.search.image_error`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT / "examples" / "omats1_corpus"
RESULTS = ROOT / "benchmarks" / "results"
MARKDOWN = ROOT / "benchmarks" / "results_convert.md"
SHEET = ROOT / "benchmarks" / "convert_contact_sheet.png"
#: Chrome is metal (issue 21): a mirror term (reflection x spe, linear) of at
#: least METAL_MIRROR must come out metallic >= 0.9, and so must a dark mirror
#: (diffuse at most DARK_DIF, sRGB, and a mirror term of DARK_MIRROR or more);
#: the coloured lacquers (group "lacquer", navy_lacquer, oxblood_gloss) stay
#: dielectric (metallic <= 0.1).
METAL_MIRROR, DARK_MIRROR, DARK_DIF = 0.5, 0.15, 0.1
LACQUERS = ("navy_lacquer", "oxblood_gloss")
#: "Glossy stays glossy": where the analytic roughness is below this, the
#: refit's must be within GLOSSY_TOLERANCE of it.
GLOSSY_BELOW, GLOSSY_TOLERANCE = 0.4, 0.1


def _corpus_module():
    """``examples/omats1_corpus/make_corpus.py`` (not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_corpus", CORPUS / "make_corpus.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _machine() -> dict:
    import platform

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    return {"cores": os.cpu_count(), "load_1min": round(os.getloadavg()[0], 2), "python": platform.python_version(), "commit": commit}


def _save(name: str, data) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"convert_{name}.json").write_text(json.dumps(data, indent=1, default=_plain) + "\n")


def _load(name: str):
    path = RESULTS / f"convert_{name}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _plain(value):
    if isinstance(value, tuple):
        return list(value)
    if hasattr(value, "item"):
        return value.item()
    return str(value)


# ---- The corpus ----------------------------------------------------------------


def _display(image: np.ndarray, size: int = 48) -> np.ndarray:
    """Linear RGB to 8-bit sRGB, padded to ``size`` x ``size``."""
    from omats_fit.common.color import linear_to_srgb

    out = np.zeros((size, size, 3))
    h, w = min(image.shape[0], size), min(image.shape[1], size)
    out[:h, :w] = linear_to_srgb(np.clip(image[:h, :w], 0.0, 1.0))
    return np.round(out * 255).astype(np.uint8)


def run_corpus(names: list[str] | None = None, export: bool = True) -> None:
    from omats_fit import forward

    TABLE = _corpus_module().CORPUS
    from omats_fit import read_material
    from omats_fit.conversion.refit import convert_material, mirror_term
    from omats_fit.conversion.rig import load_rig
    from omats_fit.conversion.to_omats1 import omats1_from_omats2_fitted
    from omats_fit.render.scene_material import image_resolver

    forward.use_variant()
    load_rig()
    rows, sheet = [], []
    files = sorted(CORPUS.glob("*.mat"))
    if names:
        files = [f for f in files if f.stem in names]
    t_all = time.perf_counter()
    for i, f in enumerate(files):
        m = read_material(f)
        t0 = time.perf_counter()
        c = convert_material(m, keep_renders=True, resolve_image=image_resolver(f))  # as convert: the images beside it
        t_convert = time.perf_counter() - t0
        # Export: the OMATS1 keys of the written OMATS2 material, fitted or analytic.
        omats2 = c.material.replace(specular_color=None, shininess=None, specular_factor=None)
        t0 = time.perf_counter()
        exported = omats1_from_omats2_fitted(omats2) if export else None
        t_export = time.perf_counter() - t0
        refit = c.refit
        row = {
            "name": f.stem, "group": TABLE[f.stem][-1],
            "omats1": {"dif": m.value("base_color"), "spe": m.value("specular_color"), "shi": m.value("shininess"), "reflection": m.value("specular_factor"), "tra": m.value("transparency")},
            "analytic": {"metallic": c.analytic.metallic, "roughness": c.analytic.roughness, "base_color": c.analytic.base_color},
            "refit": refit, "analytic_error": c.analytic_error, "refit_error": c.refit_error, "written": c.method,
            "candidates": c.errors, "notes": c.notes, "time_s": t_convert, "mirror_term": mirror_term(m), "kinds": c.kinds,
            "export": None if exported is None else {
                "method": exported.method, "fitted_error": exported.fitted_error, "analytic_error": exported.analytic_error,
                "fitted": exported.fitted, "analytic": exported.analytic, "time_s": t_export},
        }
        rows.append(row)
        sheet.append((f.stem, [np.concatenate([_display(img) for img in c.renders[k]], axis=1) for k in ("omats1", "analytic", "refit")]))
        print(f"[{i + 1}/{len(files)}] {f.stem}: analytic {c.analytic_error:.4g}, refit {c.refit_error:.4g} -> {c.method} "
              f"(m {refit['metallic']:.2f}, r {refit['roughness']:.3f}; analytic m {c.analytic.metallic:.2f}, r {c.analytic.roughness:.3f}); "
              + (f"export {exported.method} {exported.fitted_error:.3g}/{exported.analytic_error:.3g}; " if exported else "")
              + f"{t_convert:.1f}+{t_export:.1f} s", flush=True)
    result = {"machine": _machine(), "time_s": time.perf_counter() - t_all, "rows": rows}
    saved = _load("corpus")
    if names and saved:  # --only: these rows replace theirs in the saved run (its time and machine stay)
        fresh = {r["name"]: r for r in rows}
        rows = [fresh.pop(r["name"], r) for r in saved["rows"]] + list(fresh.values())
        result = {**saved, "rows": rows, "rerun": {"names": sorted(names), **_machine()}}
    _save("corpus", result)
    if not names:  # with --only, redraw the whole sheet with --sheet
        _contact_sheet(sheet)


def redraw_sheet() -> None:
    """The contact sheet again from ``convert_corpus.json`` (no fitting)."""
    from omats_fit import forward

    from omats_fit import Material, read_material
    from omats_fit.mat.omats1 import omats2_from_omats1
    from omats_fit.conversion.rig import load_rig, omats1_renders, omats1_values, omats2_values, targets_of
    from omats_fit.conversion.search import omats2_renders

    forward.use_variant()
    rig = load_rig()
    sheet = []
    for row in _load("corpus")["rows"]:
        m = read_material(CORPUS / f"{row['name']}.mat")
        targets = targets_of(omats1_renders(omats1_values(m, opaque=True), rig), rig)
        core = ("base_color", "metallic", "roughness")
        saved = {k: v for k, v in row["analytic"].items() if v is not None}  # as measured (the metal one for chrome)
        analytic = omats2_values(omats2_from_omats1(m.replace(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()})).replace(clearcoat=None, sheen=None), core)
        refit = omats2_values(Material(**{k: tuple(v) if isinstance(v, list) else v for k, v in row["refit"].items()}), core)
        strips = [[t.image for t in targets], omats2_renders(rig, analytic, targets), omats2_renders(rig, refit, targets)]
        sheet.append((row["name"], [np.concatenate([_display(img) for img in images], axis=1) for images in strips]))
    _contact_sheet(sheet)


def _contact_sheet(sheet) -> None:
    from PIL import Image, ImageDraw

    label_w, gap, head = 130, 6, 18
    strip_w = sheet[0][1][0].shape[1]
    h = sheet[0][1][0].shape[0]
    width = label_w + 3 * strip_w + 2 * gap
    canvas = Image.new("RGB", (width, head + len(sheet) * (h + 2)), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for k, title in enumerate(("OMATS1 (omats1 plugin)", "analytic derivation", "refit")):
        draw.text((label_w + k * (strip_w + gap) + 4, 3), title, fill=(0, 0, 0))
    for row, (name, strips) in enumerate(sheet):
        y = head + row * (h + 2)
        draw.text((4, y + h // 2 - 6), name, fill=(0, 0, 0))
        for k, strip in enumerate(strips):
            canvas.paste(Image.fromarray(strip), (label_w + k * (strip_w + gap), y))
    canvas.save(SHEET)
    print(f"wrote {SHEET}")


# ---- Throughput and resumability -------------------------------------------------


def _cli(args: list[str], root: Path = ROOT, env: dict | None = None, **kw) -> subprocess.Popen:
    """``omats-fit convert`` of the code in ``root`` (a checkout: this one, or a baseline's), with ``env`` besides."""
    env = {**os.environ, **(env or {}), "PYTHONPATH": str(root)}
    return subprocess.Popen([sys.executable, "-m", "omats_fit", "convert", *args], cwd=root, env=env, **kw)


def _checkout(commit: str, where: Path) -> Path:
    """A detached worktree of ``commit`` at ``where``, importable on its own:
    ``omats_fit/forward`` links to its ``forward/`` (the editable install maps
    that package to the main checkout's)."""
    subprocess.run(["git", "worktree", "add", "--detach", str(where), commit], cwd=ROOT, check=True, capture_output=True)
    (where / "omats_fit" / "forward").symlink_to("../forward")
    return where


ENGINES = {"1 worker": ["--workers", "1"], "2 workers": ["--workers", "2"], "local Ray (2 CPUs)": ["--cluster", "local"]}


def _children_cpu() -> float:
    """CPU seconds (user + sys) of this process's finished children: the batch
    and its worker processes (a Ray cluster's workers are not children)."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_throughput(n: int, engines: list[str] | None = None, baseline: str | None = None) -> None:
    """``n`` random materials through each engine; each run's result is
    merged into ``convert_throughput.json`` as it finishes. With
    ``baseline`` (a commit), each engine runs that commit's code right
    before this checkout's, on the same materials, so that both see the
    same load."""
    write_random = _corpus_module().write_random
    saved = _load("throughput") or {"runs": []}
    results = [r for r in saved["runs"] if engines and r["engine"] not in engines]
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "in"
        write_random(n, src, seed=1)
        codes = {_machine()["commit"]: ROOT}
        if baseline:
            codes = {baseline: _checkout(baseline, Path(tmp) / "baseline"), **codes}
        try:
            for label, extra in ENGINES.items():
                if engines and label not in engines:
                    continue
                # This checkout twice: its quadrature cache empty (a machine's
                # first batch), then holding what that run drew (every later one).
                cache = Path(tmp) / f"quadratures_{label.replace(' ', '_')}"
                runs = [(commit, root, None) for commit, root in codes.items() if root != ROOT]
                runs += [(commit, ROOT, state) for commit, root in codes.items() if root == ROOT for state in ("empty", "filled")]
                for commit, root, state in runs:
                    tag = f"{label.replace(' ', '_')}_{commit}_{state}"
                    out, report = Path(tmp) / tag, Path(tmp) / f"{tag}.json"
                    env = {"OMATS_FIT_QUADRATURE_CACHE": str(cache)} if state else {}
                    load_before = round(os.getloadavg()[0], 2)
                    t0, cpu0 = time.perf_counter(), _children_cpu()
                    code = _cli([str(src), "--out-dir", str(out), "--quiet", "--report", str(report), *extra], root, env=env).wait()
                    wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
                    summary = json.loads(report.read_text())["summary"]
                    results.append({"engine": label, "commit": commit, "materials": n, "exit": code, "wall_s": wall,
                                    "cpu_s": cpu, "converted": summary["converted"], "failed": summary["failed"],
                                    "per_minute": summary["converted"] / wall * 60.0, "load_1min_before": load_before,
                                    "load_1min": round(os.getloadavg()[0], 2), "quadrature_cache": state})
                    print(results[-1], flush=True)
                    _save("throughput", {"machine": _machine(), "baseline": baseline,
                                         "runs": sorted(results, key=lambda r: list(ENGINES).index(r["engine"]))})
        finally:
            if baseline:
                subprocess.run(["git", "worktree", "remove", "--force", str(codes[baseline])], cwd=ROOT, capture_output=True)


def run_resume(n: int, workers: int = 2, directory: Path | None = None) -> None:
    """Convert ``n`` random materials with ``workers``, kill the batch (SIGKILL
    to its process group) once half are written, restart it, and check that
    nothing finished was redone.

    ``directory`` (default: a temporary one) keeps the inputs, the outputs and
    ``state.json``, so that a long batch (1,000 materials take hours on 2
    cores) can itself be stopped and this call repeated: it goes on where the
    batch was, kills it at half-way if that has not happened yet, and
    finishes the restart. Wall times then count only the runs made by the
    call that finished each phase."""
    write_random = _corpus_module().write_random
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(directory) if directory else Path(tmp)
        src, out, report, state_file = base / "in", base / "out", base / "report.json", base / "state.json"
        if len(list(src.glob("*.mat"))) != n:
            write_random(n, src, seed=2)
        state = json.loads(state_file.read_text()) if state_file.exists() else {}
        args = [str(src), "--out-dir", str(out), "--workers", str(workers), "--quiet", "--report", str(report)]
        if "killed" not in state:  # the first run, up to half-way
            t0 = time.perf_counter()
            first = _cli(args, start_new_session=True)
            while first.poll() is None and len(list(out.glob("*.mat"))) < n // 2:
                time.sleep(0.5)
            os.killpg(first.pid, signal.SIGKILL)
            first.wait()
            state = {
                "killed": True, "killed_after_s": time.perf_counter() - t0,
                "done": {p.name: p.stat().st_mtime_ns for p in out.glob("*.mat")},
                "temporary_files_left": [p.name for p in out.iterdir() if p.name.startswith(".")],
            }
            state_file.write_text(json.dumps(state))
        t0 = time.perf_counter()
        code = _cli(args).wait()
        t_second = time.perf_counter() - t0
        entries = json.loads(report.read_text())["materials"]
        done = state["done"]
        redone = [name for name, mtime in done.items() if (out / name).stat().st_mtime_ns != mtime]
        result = {
            "materials": n, "workers": workers, "killed_after_s": state["killed_after_s"], "written_before_kill": len(done),
            "temporary_files_left": state["temporary_files_left"], "restart_s": t_second, "restart_exit": code,
            "skipped": sum(e["status"] == "skipped" for e in entries), "converted": sum(e["status"] == "converted" for e in entries),
            "failed": sum(e["status"] == "failed" for e in entries), "redone": redone,
            "outputs": len(list(out.glob("*.mat"))), "load_1min": round(os.getloadavg()[0], 2),
        }
        print(result, flush=True)
    _save(f"resume_{n}", {"machine": _machine(), **result})


# ---- The results file ----------------------------------------------------------------


def run_ray_check(n: int) -> None:
    """A local Ray cluster (``ray start --head --num-cpus 2``) against
    ``--workers 2``: the same ``n`` random materials through both (the
    written files compared byte for byte), then a Ray batch in which one
    worker is killed (SIGKILL) while it converts, which Ray retries. The
    cluster is stopped at the end. Saved as ``convert_ray.json``."""
    import filecmp

    ray = str(Path(sys.executable).with_name("ray"))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}  # the cluster's workers import this checkout
    result = {"machine": _machine(), "materials": n}
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "in"
        _corpus_module().write_random(n, src, seed=2)
        subprocess.run([ray, "start", "--head", "--num-cpus", "2", "--include-dashboard", "false"], env=env, check=True, capture_output=True)
        try:
            runs = {"workers": ["--workers", "2"], "ray": ["--cluster", "ray://127.0.0.1:10001"]}
            for name, extra in runs.items():
                t0 = time.perf_counter()
                result[f"{name}_exit"] = _cli([str(src), "--out-dir", str(Path(tmp) / name), "--quiet", *extra]).wait()
                result[f"{name}_s"] = time.perf_counter() - t0
            names = sorted(f.name for f in (Path(tmp) / "workers").glob("*.mat"))
            result["outputs"] = {k: len(list((Path(tmp) / k).glob("*.mat"))) for k in runs}
            result["identical"] = names == sorted(f.name for f in (Path(tmp) / "ray").glob("*.mat")) and all(
                filecmp.cmp(Path(tmp) / "workers" / f, Path(tmp) / "ray" / f, shallow=False) for f in names)
            # A worker killed mid-batch: the first Ray worker seen converting.
            out = Path(tmp) / "killed"
            batch = _cli([str(src), "--out-dir", str(out), "--quiet", "--cluster", "ray://127.0.0.1:10001",
                          "--report", str(Path(tmp) / "killed.json")])
            killed = None
            deadline = time.time() + 300
            while killed is None and batch.poll() is None and time.time() < deadline:
                time.sleep(0.5)
                found = subprocess.run(["pgrep", "-f", "ray::convert_job"], capture_output=True, text=True).stdout.split()
                if found:
                    killed = int(found[0])
                    os.kill(killed, signal.SIGKILL)
            result["killed_pid"] = killed
            result["killed_exit"] = batch.wait()
            summary = json.loads((Path(tmp) / "killed.json").read_text())["summary"]
            result["killed_summary"] = {k: summary.get(k) for k in ("converted", "failed", "skipped")}
            result["killed_outputs"] = len(list(out.glob("*.mat")))
            result["killed_identical"] = all(filecmp.cmp(Path(tmp) / "workers" / f, out / f, shallow=False) for f in names if (out / f).exists())
        finally:
            subprocess.run([ray, "stop", "--force"], env=env, capture_output=True)
    print(result, flush=True)
    _save("ray", result)


def _fmt(x, digits=3) -> str:
    return "—" if x is None else f"{x:.{digits}g}" if isinstance(x, float) else str(x)


def _throughput_lines(throughput: dict) -> list[str]:
    """The throughput section: per engine, the baseline's run (``--baseline``)
    beside this checkout's, each with the load it started and ended at."""
    m, baseline = throughput["machine"], throughput.get("baseline")
    lines = ["## Throughput", "", f"Random OMATS1 materials (`make_corpus.write_random`), `omats-fit convert` end to end "
             f"(process start-up, Mitsuba JIT, every worker's first kernels included), {m['cores']} shared cores, commit {m['commit']}"
             + (f", each engine run with the baseline commit {baseline}'s code right before this one's, on the same files "
                f"(`--throughput N --baseline {baseline}`)." if baseline else "."), "",
             "| engine | commit | quadrature cache | materials | wall time | materials / minute | CPU s per material (user + sys) | 1-min load before → after |",
             "|---|---|---|---|---|---|---|---|"]
    for r in throughput["runs"]:
        load = f"{r['load_1min_before']} → {r['load_1min']}" if "load_1min_before" in r else str(r["load_1min"])
        cpu = f"{r['cpu_s'] / max(r['converted'], 1):.2f}" if r.get("cpu_s") and not r["engine"].startswith("local Ray") else "—"
        cache = {"empty": "empty", "filled": "from the run before"}.get(r.get("quadrature_cache"), "—")
        lines.append(f"| {r['engine']} | {r.get('commit', m['commit'])} | {cache} | {r['converted']}/{r['materials']} | {r['wall_s']:.0f} s | "
                     f"**{r['per_minute']:.1f}** | {cpu} | {load} |")
    lines += ["", "The load is the 1-minute load average of the machine's 2 cores, which other sessions share: "
              "the runs' own workers add 1 or 2 to it; the CPU seconds (the batch's and its worker processes', start-up included; "
              "a Ray cluster's workers are not counted) depend less on it than the wall time. The quadrature cache: the environment "
              "views' quadratures that earlier processes drew (`conversion/quadrature_cache.py`, `$OMATS_FIT_QUADRATURE_CACHE`), empty as on a "
              "machine's first batch, or holding what the run before drew. Every worker pays Mitsuba's start-up and its first kernels once, "
              "so short batches understate what a long one reaches.", ""]
    return lines


def _quiet_lines(quiet: dict) -> list[str]:
    """Throughput measured by hand on a quiet machine (``convert_throughput_quiet.json``:
    no command makes it, since the machine is quiet only when nobody else runs)."""
    lines = [f"### On a quiet machine ({quiet['when']})", "", quiet["how"], "",
             "| code | workers | materials | wall time | materials / minute |", "|---|---|---|---|---|"]
    for r in quiet["runs"]:
        lines.append(f"| {r['code']} | {r['workers']} | {r['materials']}/{r['materials']} | {r['wall_s']:.1f} s | "
                     f"**{r['materials'] / r['wall_s'] * 60:.0f}** |")
    return lines + ["", quiet["note"], ""]


def write_markdown() -> None:
    corpus, throughput = _load("corpus"), _load("throughput")
    resumes = sorted(RESULTS.glob("convert_resume_*.json"))
    lines = ["# OMATS1 → OMATS2 conversion: corpus, export, throughput", "",
             "Written by `python -m benchmarks.convert_corpus` (see its docstring for the sections).", ""]
    if corpus:
        rows = corpus["rows"]
        n = len(rows)
        better = [r for r in rows if r["refit_error"] < r["analytic_error"]]
        worse5 = [r for r in rows if min(r["refit_error"], r["analytic_error"]) > 1.05 * r["analytic_error"]]
        glossy = [r for r in rows if r["analytic"]["roughness"] < GLOSSY_BELOW]
        # (+1e-9: convert holds a glossy roughness at the band's edge, analytic + 0.1 in floating point)
        glossy_ok = [r for r in glossy if abs(r["refit"]["roughness"] - r["analytic"]["roughness"]) <= GLOSSY_TOLERANCE + 1e-9]
        kept = [r for r in rows if any("roughness kept within" in note for note in r["notes"])]
        freer = {r["name"]: min(v for k, v in r["candidates"].items() if k.startswith("refit from")) for r in kept}
        glossy_written_ok = [r for r in glossy if r["written"] == "refit" and r["refit"]["roughness"] < GLOSSY_BELOW + GLOSSY_TOLERANCE or r["written"] == "analytic"]
        def written_metallic(r):
            return r["analytic"]["metallic"] if r["written"] == "analytic" else r["refit"]["metallic"]

        mirrors = [r for r in rows if r.get("mirror_term", 0.0) >= METAL_MIRROR]
        dark = [r for r in rows if DARK_MIRROR <= r.get("mirror_term", 0.0) < METAL_MIRROR and max(r["omats1"]["dif"]) <= DARK_DIF]
        lacquers = [r for r in rows if r["group"] == "lacquer" or r["name"] in LACQUERS]
        mirrors_ok = [r for r in mirrors if written_metallic(r) >= 0.9]
        dark_ok = [r for r in dark if written_metallic(r) >= 0.9]
        lacquers_ok = [r for r in lacquers if written_metallic(r) <= 0.1]
        ties = [r for r in rows if r.get("kinds")]
        exports = [r["export"] for r in rows if r["export"]]
        m = corpus["machine"]
        lines += [
            "## Corpus", "",
            f"{n} OMATS1 materials (`examples/omats1_corpus/`), converted on {m['cores']} shared cores "
            f"(1-min load {m['load_1min']}, commit {m['commit']}) in {corpus['time_s'] / 60:.1f} min; "
            f"one conversion took {np.median([r['time_s'] for r in rows]):.1f} s (median, "
            f"{min(r['time_s'] for r in rows):.1f}–{max(r['time_s'] for r in rows):.1f} s)."
            + (f" Rerun with `--only` at commit {corpus['rerun']['commit']} (load {corpus['rerun']['load_1min']}), their rows "
               f"replacing the full run's: {', '.join(corpus['rerun']['names'])}." if corpus.get("rerun") else ""), "",
            "| target | result |", "|---|---|",
            f"| refit's image error lower than the analytic one's on ≥ 90 % | **{len(better)}/{n} ({100 * len(better) / n:.0f} %)** |",
            f"| written answer never worse than analytic by > 5 % | {n - len(worse5)}/{n} (the keep-the-better rule) |",
            f"| glossy stays glossy: refit roughness within {GLOSSY_TOLERANCE} of analytic where analytic < {GLOSSY_BELOW} | {len(glossy_ok)}/{len(glossy)} |",
            f"| … written answer still glossy (roughness < {GLOSSY_BELOW + GLOSSY_TOLERANCE}, or the analytic one) | {len(glossy_written_ok)}/{len(glossy)} |",
            f"| mirror term (reflection × spe, linear) ≥ {METAL_MIRROR} written with metallic ≥ 0.9 | {len(mirrors_ok)}/{len(mirrors)} |",
            f"| dark mirrors (dif ≤ {DARK_DIF}, mirror term {DARK_MIRROR}–{METAL_MIRROR}) written with metallic ≥ 0.9 | {len(dark_ok)}/{len(dark)} ({', '.join(r['name'] for r in dark)}) |",
            f"| coloured lacquers stay dielectric (metallic ≤ 0.1) | {len(lacquers_ok)}/{len(lacquers)} ({', '.join(r['name'] for r in lacquers)}) |",
            f"| metal and dielectric within 10 %: both listed in the report | {len(ties)} ({', '.join(r['name'] for r in ties) or 'none'}) |",
            (f"| export: fitted OMATS1 keys written (vs analytic where as low) | fitted {sum(e['method'] == 'fitted' for e in exports)}, analytic {sum(e['method'] == 'analytic' for e in exports)} |"
             if exports else "| export | not run (`--no-export`) |"),
            "",
            "Image error: the fit's loss (0.5 Σ r², log-compressed residuals per channel, every view "
            "counting the same) of the OMATS2 renders against the OMATS1 renders in the conversion rig. "
            "*Written*: the answer in the output file. Export: the OMATS1 keys fitted to the written OMATS2 "
            "material's renders, against `omats1_from_omats2`.", "",
            "| material | group | OMATS1 spe · shi · refl | mirror | analytic m / r | error | refit m / r | error | written | export fitted / analytic error |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            o, a, f, e = r["omats1"], r["analytic"], r["refit"], r["export"]
            exported = f"{e['fitted_error']:.3g} / {e['analytic_error']:.3g} ({e['method']})" if e else "—"
            lines.append(
                f"| {r['name']} | {r['group']} | {max(o['spe']):.2f} · {o['shi']:g} · {o['reflection']:g} | {r.get('mirror_term', float('nan')):.2f} | "
                f"{a['metallic']:.2f} / {a['roughness']:.2f} | {r['analytic_error']:.3g} | {f['metallic']:.2f} / {f['roughness']:.2f} | "
                f"{r['refit_error']:.3g} | {r['written']} | {exported} |"
            )
        missed = [r for r in glossy if r not in glossy_ok]
        metals = [r for r in rows if r["group"] in ("metal", "chrome", "dark mirror")]
        lines += ["", f"Materials with the note that OMATS2 cannot match their specular level: "
                  f"{sum(any('stronger than a dielectric' in n for n in r['notes']) for r in rows)}.", "",
                  "Metals, chrome and dark mirrors (written metallic, refit roughness): " + ", ".join(
                      f"{r['name']} m {written_metallic(r):.0f} r {r['refit']['roughness']:.2f}" for r in metals) + ".", "",
                  "Glossy materials whose refit roughness is more than "
                  f"{GLOSSY_TOLERANCE} from the analytic one (analytic → refit, OMATS1 reflection): " + (", ".join(
                      f"{r['name']} {r['analytic']['roughness']:.2f} → {r['refit']['roughness']:.2f} (refl {r['omats1']['reflection']:g})"
                      for r in missed) or "none") + ".", "",
                  f"![contact sheet]({SHEET.name})", "",
                  "### Reading the numbers", "",
                  "* **Refit against formula.** The analytic derivation reads OMATS1's `spe` as F0 and `shi` as a lobe "
                  "width; rendered, its highlights are far brighter than OMATS1's, whose Phong lobe is unnormalised "
                  "(at shininess n it carries 2/(n+2) of the energy of a normalised lobe of the same width: appendix B's "
                  "\"materials shine more intensely\"), and its intermediate metallic values (0.3–0.9 for most grey or "
                  "coloured `spe`) tint the reflections. The refit is held to metallic 0 or 1; where the formula's "
                  "half-metal fits better (grey_shi002) the formula is written.",
                  "* **Glossy within 0.1.** OMATS1's Phong highlight carries `spe` · 2/(`shi` + 2) of the light (0.8 % at "
                  "grey `spe` 0.5, `shi` 128), an OMATS2 dielectric's about F0 = 4 %, so no OMATS2 dielectric makes a highlight "
                  "that faint at that width. The freest image match spreads it until it blends into the diffuse (0.45–0.9, "
                  "nearly independent of `shi`): a glossy material made satin. `convert` therefore keeps a glossy material's "
                  "roughness within 0.1 of the analytic one (`conversion.refit._keep_gloss`), solving again at the band's edge, and "
                  f"reports the freer refit's error beside it. That happened for {len(kept)} materials; their written image error "
                  + (f"is {min(r['refit_error'] / freer[r['name']] for r in kept):.1f}–{max(r['refit_error'] / freer[r['name']] for r in kept):.1f}x "
                     f"the freer refit's, and {min(r['analytic_error'] / r['refit_error'] for r in kept):.1f}–"
                     f"{max(r['analytic_error'] / r['refit_error'] for r in kept):.0f}x below the analytic one's." if kept else "."),
                  "* **Chrome is metal.** A mirror term of 0.5 or more is more mirror than any OMATS2 dielectric shows "
                  "(F0 4 %, a coat's 4 % besides), so such materials convert as metals (`conversion.refit.METAL_MIRROR`) and are "
                  "measured against the metal derivation (base colour = `spe`). Below that the refit decides, in a rig "
                  "with two views of the sphere in a room of hard-edged window panels and no point light "
                  "(`front_mirror`, `side_mirror`): a mirror shows the panels' edges, a diffuse grey only their mean, "
                  "so a dark mirror is no longer matched by a black lacquer whose base colour imitates its reflection "
                  "(before: black_chrome was written as a dielectric, m 0 r 0.24). A visible diffuse colour of another "
                  "hue than `spe` (a red lacquer under a grey mirror) rules the metal out (`conversion.refit.diffuse_rules_out_metal`): "
                  "in the mirror views a red metal matches OMATS1's 40 % grey mirror better than a dielectric's 4 % can, "
                  "but a metal has no diffuse and reflects in its own colour.",
                  "* **Before and after (issue 21).** At 785c845 (45 materials, a rig of four views without the mirror "
                  "views): refit better than analytic on 44/45, glossy 29/29, chrome-like 2/3 (black_chrome written as a "
                  "dielectric), 5.0 s per conversion (median, load 1.88). The image errors of the two rigs are not "
                  "comparable (six views instead of four, two of them of the panel room); the times of this run were "
                  "taken on a machine at a load of about 10 on 2 cores, and are not comparable either.",
                  ("* **Export.** For every written OMATS2 material the fitted OMATS1 keys render closer to it than "
                   "`omats1_from_omats2`'s (spe = F0 is far too faint for a Phong highlight; reflection = 1 - roughness "
                   "is too strong for rough ones), so the fitted keys are the ones a `convert`/`fit` report would name."
                   if exports else "* **Export.** Not run this time (`--no-export`: on the loaded machine it took as long as "
                   "the import); its code is unchanged, but it is fitted in the rig with the mirror views now."),
                  ""]
    if throughput:
        lines += _throughput_lines(throughput)
    quiet = _load("throughput_quiet")
    if quiet:
        lines += _quiet_lines(quiet)
    ray = _load("ray")
    if ray:
        m = ray["machine"]
        lines += ["## A local Ray cluster", "",
                  f"`python -m benchmarks.convert_corpus --ray-check {ray['materials']}` (commit {m['commit']}, 1-min load {m['load_1min']}): "
                  f"`ray start --head --num-cpus 2`, then the same {ray['materials']} random materials with `--workers 2` "
                  f"(exit {ray['workers_exit']}, {ray['workers_s']:.0f} s) and `--cluster ray://127.0.0.1:10001` (exit {ray['ray_exit']}, "
                  f"{ray['ray_s']:.0f} s): outputs {ray['outputs']['workers']} and {ray['outputs']['ray']}, "
                  f"{'byte for byte identical' if ray['identical'] else 'NOT identical'}. A third batch through the cluster, one of "
                  f"whose Ray workers was killed (SIGKILL, pid {ray['killed_pid']}) while it converted: exit {ray['killed_exit']}, "
                  f"{ray['killed_summary']['converted']} converted, {ray['killed_summary']['failed']} failed, {ray['killed_outputs']} outputs, "
                  f"{'identical to --workers 2' if ray['killed_identical'] else 'NOT identical to --workers 2'} (Ray ran the killed task again). "
                  "`ray stop` at the end.", ""]
    for path in resumes:
        r = json.loads(path.read_text())
        lines += [f"## A batch of {r['materials']} killed half-way and restarted", "",
                  f"`--workers {r['workers']}`; SIGKILL to the batch's process group once {r['written_before_kill']} outputs "
                  f"were written ({r['killed_after_s']:.0f} s); temporary files left: {len(r['temporary_files_left'])}. "
                  f"The restart (exit {r['restart_exit']}, {r['restart_s']:.0f} s) skipped {r['skipped']}, converted {r['converted']}, "
                  f"failed {r['failed']}; outputs {r['outputs']}/{r['materials']}; finished files redone: {len(r['redone'])}.", ""]
        rate = (r["written_before_kill"] + r["converted"]) / max(r["killed_after_s"] + r["restart_s"], 1e-9)
        if r["materials"] < 1000:
            lines += [f"Not run at 1,000 (it would outlast the session): at this rate ({rate * 60:.1f} materials/min, both "
                      f"runs together) 1,000 materials take about {1000 / rate / 3600:.1f} h with `--workers {r['workers']}` "
                      "on this machine; the batch's work per material does not grow with the batch (one job each, outputs "
                      "checked one by one on restart), so the kill-and-restart behaviour is the same.", ""]
    MARKDOWN.write_text("\n".join(lines) + "\n")
    print(f"wrote {MARKDOWN}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="OMATS1 -> OMATS2 conversion benchmark")
    parser.add_argument("--throughput", type=int, metavar="N", help="materials per engine for the throughput runs")
    parser.add_argument("--engines", nargs="*", choices=list(ENGINES), help="throughput: only these engines")
    parser.add_argument("--baseline", metavar="COMMIT", help="throughput: run COMMIT's code before this checkout's, engine by engine")
    parser.add_argument("--ray-check", type=int, metavar="N", help="N materials: a local Ray cluster against --workers 2, and a killed Ray worker")
    parser.add_argument("--resume", type=int, metavar="N", help="a batch of N killed half-way and restarted")
    parser.add_argument("--resume-dir", type=Path, metavar="DIR", help="--resume: keep the batch here, and go on with it if it is there")
    parser.add_argument("--report", action="store_true", help="only rewrite results_convert.md")
    parser.add_argument("--sheet", action="store_true", help="redraw the contact sheet from the saved corpus results")
    parser.add_argument("--only", nargs="*", metavar="NAME", help="corpus materials to run (default: all)")
    parser.add_argument("--no-export", action="store_true", help="corpus: skip the OMATS2 -> OMATS1 export fit (about as long as the import)")
    args = parser.parse_args(argv)
    if args.throughput:
        run_throughput(args.throughput, args.engines, args.baseline)
    if args.resume:
        run_resume(args.resume, directory=args.resume_dir)
    if args.ray_check:
        run_ray_check(args.ray_check)
    if args.sheet:
        redraw_sheet()
    if not (args.throughput or args.resume or args.report or args.sheet or args.ray_check):
        run_corpus(args.only, export=not args.no_export)
    write_markdown()


if __name__ == "__main__":
    main()
