"""The compiled code built at install time (omats_fit/common/caches.py) and the
cache keys that let a copy of it hit (omats_fit/common/config.py)."""

import os
import subprocess
import sys
from pathlib import Path

from omats_fit.common import caches

ROOT = Path(__file__).resolve().parent.parent


def _bundle(folder: Path) -> Path:
    (folder / "drjit").mkdir(parents=True)
    (folder / "jax" / "omats-fit-steps").mkdir(parents=True)
    (folder / "drjit" / "k1.llvm.bin").write_bytes(b"kernel 1")
    (folder / "drjit" / "k2.llvm.bin").write_bytes(b"kernel 2")
    (folder / "jax" / "omats-fit-steps" / "lm-12.npz").write_bytes(b"step")
    (folder / caches.MANIFEST).write_text("drjit/k1.llvm.bin\ndrjit/k2.llvm.bin\njax/omats-fit-steps/lm-12.npz\n")
    return folder


def test_a_bundle_fills_what_the_users_caches_lack_once(tmp_path):
    bundle = _bundle(tmp_path / "bundle")
    drjit, jax = tmp_path / "home" / ".drjit", tmp_path / "home" / ".cache" / "omats-fit" / "jax"
    drjit.mkdir(parents=True)
    (drjit / "k2.llvm.bin").write_bytes(b"the user's own")
    assert caches.seed_user_caches(bundle, {"drjit": drjit, "jax": jax}) == [drjit, jax]
    assert (drjit / "k1.llvm.bin").read_bytes() == b"kernel 1"
    assert (drjit / "k2.llvm.bin").read_bytes() == b"the user's own"  # kept
    assert (jax / "omats-fit-steps" / "lm-12.npz").read_bytes() == b"step"
    assert not [p for p in drjit.iterdir() if p.name.endswith(".partial")]
    # Once per bundle: what the user removed since stays removed.
    (drjit / "k1.llvm.bin").unlink()
    assert caches.seed_user_caches(bundle, {"drjit": drjit, "jax": jax}) == []
    assert not (drjit / "k1.llvm.bin").exists()


def test_an_incomplete_bundle_or_an_unwritable_cache_is_skipped(tmp_path):
    bundle = _bundle(tmp_path / "bundle")
    (bundle / caches.MANIFEST).unlink()  # a build that did not finish
    assert caches.seed_user_caches(bundle, {"drjit": tmp_path / "drjit"}) == []
    assert not (tmp_path / "drjit").exists()
    (bundle / caches.MANIFEST).write_text("drjit/k1.llvm.bin\n")
    blocked = tmp_path / "a file"
    blocked.write_text("")
    assert caches.seed_user_caches(bundle, {"drjit": blocked / "drjit"}) == []


def test_cache_folders_the_user_chose_are_left_alone(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.delenv("DRJIT_CACHE_DIR", raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    assert caches.user_folders() == {"drjit": tmp_path / ".drjit", "jax": tmp_path / ".cache" / "omats-fit" / "jax"}
    monkeypatch.setenv("DRJIT_CACHE_DIR", str(tmp_path / "mine"))
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "mine too"))
    assert caches.user_folders() == {}


def test_jax_cache_keys_do_not_depend_on_the_cache_folder(tmp_path):
    """JAX put the path of XLA's GPU autotuning cache, a subfolder of its own,
    into every key: a copied cache (the bundle, seeded into a new HOME) never hit."""
    code = "import numpy, jax, omats_fit; omats_fit.configure(); jax.jit(lambda x: 2.0 * x)(numpy.ones(3))"
    names = []
    for folder in (tmp_path / "a", tmp_path / "b" / "elsewhere"):
        env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(folder), "PYTHONPATH": str(ROOT)}
        subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=120, capture_output=True)
        names.append({p.name for p in folder.iterdir() if p.name.endswith("-cache")})
    assert names[0] and names[0] == names[1]
