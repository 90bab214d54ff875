"""Importing a module of the package changes nothing outside it; the process
settings a fit needs are set by ``omats_fit.configure()``, or by the first
solve of a library caller who did not call it.

Each check runs in a fresh interpreter with an empty HOME and cache folder,
so that what an import leaves behind (a JAX setting, a folder, a module
swapped in ``sys.modules``) is its own."""

from __future__ import annotations

import json
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import omats_fit
from omats_fit import forward

ROOT = Path(__file__).resolve().parent.parent

#: Every module of the package (and of the forward model it ships), but the
#: ``python -m omats_fit`` entry point, which runs the program when imported.
MODULES = sorted(
    name
    for package in (omats_fit, forward)
    for _, name, _ in pkgutil.walk_packages(package.__path__, package.__name__ + ".")
    if not name.endswith(".__main__")
) + ["omats_fit", "omats_fit.forward"]

#: Mitsuba plugins, which subclass the variant's classes: they are imported
#: once a variant is chosen (``forward.use_variant()``, as the package does).
PLUGINS = {"omats_fit.forward.omats1_bsdf", "omats_fit.forward.omats2_bsdf", "omats_fit.forward.textures"}

#: Run before the code under test. Dr.Jit makes its kernel cache (``~/.drjit``)
#: when it is imported: its own doing, whichever module imports it.
BEFORE = """
import os, pathlib
import drjit
{prepare}
def files():
    return {str(p) for root in (os.environ["HOME"], os.environ["XDG_CACHE_HOME"]) for p in pathlib.Path(root).rglob("*")}
before = files()
"""

#: Run after the code under test: what it left in the process and on disk, as JSON.
STATE = """
import json, sys
jax = sys.modules.get("jax")
linalg = sys.modules.get("scipy.linalg")
print("STATE", json.dumps({
    "jax": jax is not None,
    "x64": bool(jax.config.jax_enable_x64) if jax else None,
    "cache_dir": jax.config.jax_compilation_cache_dir if jax else None,
    # The LAPACK bindings jaxlib uses, loaded without scipy.linalg itself: configure()'s doing.
    "lapack_alone": "scipy.linalg.cython_lapack" in sys.modules and linalg is None,
    "scipy_linalg_whole": linalg is None or hasattr(linalg, "qr"),
    "made": sorted(files() - before),
}))
"""


def _run(code: str, tmp_path: Path, prepare: str = "") -> tuple[dict, list[str]]:
    """Run ``prepare`` and then ``code`` in a fresh interpreter with an empty
    HOME and cache folder; returns the state ``code`` left and the files it
    made there (relative to ``tmp_path``)."""
    home, cache = tmp_path / "home", tmp_path / "cache"
    home.mkdir()
    cache.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env.update(HOME=str(home), XDG_CACHE_HOME=str(cache), PYTHONPATH=str(ROOT))
    done = subprocess.run([sys.executable, "-c", BEFORE.replace("{prepare}", prepare) + code + STATE], capture_output=True, text=True, cwd=tmp_path,
                          env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    (line,) = [line for line in done.stdout.splitlines() if line.startswith("STATE ")]
    state = json.loads(line.removeprefix("STATE "))
    return state, [str(Path(p).relative_to(tmp_path)) for p in state["made"]]


@pytest.mark.parametrize("module", MODULES)
def test_importing_a_module_changes_nothing_outside_it(module, tmp_path):
    prepare = "from omats_fit import forward\nforward.use_variant()" if module in PLUGINS else ""
    state, made = _run(f"import {module}", tmp_path, prepare)
    assert made == [], f"importing {module} made {made}"
    assert state["x64"] in (None, False), f"importing {module} turned on JAX's float64"
    assert state["cache_dir"] in (None, ""), f"importing {module} set JAX's compilation cache to {state['cache_dir']}"
    assert not state["lapack_alone"], f"importing {module} loaded scipy.linalg's LAPACK bindings on their own"
    assert state["scipy_linalg_whole"]


def test_the_module_list_is_the_package():
    assert {"omats_fit.fitting.solve", "omats_fit.fitting.steps", "omats_fit.fitting.objective", "omats_fit.fitting.verdict", "omats_fit.cli",
            "omats_fit.forward.render"} <= set(MODULES)


def test_the_objective_and_the_verdict_import_no_jax(tmp_path):
    """Their transforms (``_transforms``) take JAX arrays without importing JAX."""
    state, _ = _run("import omats_fit.fitting.objective, omats_fit.fitting.verdict, omats_fit.fitting.transforms", tmp_path)
    assert not state["jax"]


def test_configure_sets_jax_to_float64_with_its_cache(tmp_path):
    state, made = _run("import omats_fit\nomats_fit.configure()", tmp_path)
    assert state["x64"] is True
    assert state["cache_dir"] == str(tmp_path / "cache" / "omats-fit" / "jax")
    assert "cache/omats-fit/jax" in made and not [m for m in made if m.startswith("home")]
    assert state["lapack_alone"] and state["scipy_linalg_whole"]


def test_configure_keeps_a_compilation_cache_the_caller_chose(tmp_path):
    chosen = tmp_path / "mine"
    state, made = _run(f"import jax\njax.config.update('jax_compilation_cache_dir', {str(chosen)!r})\n"
                       "import omats_fit\nomats_fit.configure()", tmp_path)
    assert state["x64"] is True and state["cache_dir"] == str(chosen)
    assert not [m for m in made if m.startswith("cache")]


def test_configure_can_leave_jax_to_the_first_solve(tmp_path):
    """What the command line does: ``--help``, ``check`` and ``render`` never import JAX."""
    state, made = _run("import omats_fit\nomats_fit.configure(defer_jax=True, keep_freed_memory=True)", tmp_path)
    assert not state["jax"] and made == []


def test_a_library_solve_without_configure_runs_in_float64(tmp_path):
    """A library user need not call configure(): the first solve applies JAX's settings."""
    code = """
import numpy as np
from omats_fit.fitting import solve as _solve
rows = np.vstack([np.eye(3), np.ones((1, 3))])
truth = np.array([1.0, 2.0, 3.0])
result = _solve.solve(lambda t: (rows @ (t - truth), rows), np.zeros(3), max_steps=20, reduce=True)
assert result.theta.dtype == np.float64
np.testing.assert_allclose(result.theta, truth, rtol=1e-12)
"""
    state, made = _run(code, tmp_path)
    assert state["x64"] is True and state["cache_dir"] == str(tmp_path / "cache" / "omats-fit" / "jax")
    assert any(m.startswith("cache/omats-fit/jax/omats-fit-steps/") for m in made)  # the traced steps, stored


def _blas_threads() -> set[int]:
    import threadpoolctl

    return {i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"}


def test_configure_sets_the_blas_policy_of_a_solve():
    from omats_fit.common import config as _config

    before = _blas_threads()
    if before <= {1}:
        pytest.skip("BLAS runs in one thread already: nothing to tell the policies apart by")
    try:
        _config.configure(defer_jax=True, single_thread_blas=False)
        with _config.one_blas_thread():
            assert _blas_threads() == before
        _config.configure(defer_jax=True)
        with _config.one_blas_thread():
            assert _blas_threads() == {1}
    finally:
        _config.configure(defer_jax=True)
    assert _blas_threads() == before
