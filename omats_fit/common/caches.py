"""Compiled code built at install time, so that a first run on a new account
does not compile it.

A fit compiles two kinds of code once per machine: Dr.Jit's LLVM kernels
(kept in ``$HOME/.drjit``) and the solver's step (JAX, kept in
:func:`omats_fit.common.config.compilation_cache_folder`). On an empty
``HOME`` a first fit compiled both, three to four times the time of a later
fit (``benchmarks/results_cold.md``). ``scripts/setup.sh`` runs::

    .venv/bin/python -m omats_fit.common.caches

which fits a few small synthetic captures (rendered here, not the bundled
example) and a conversion, with both caches pointed at a folder of the
environment (:func:`bundled_folder`: ``<venv>/share/omats-fit/caches``). The
program (:func:`omats_fit.common.config.configure` with ``seed_caches``) copies
into the user's caches what they lack of it, once per bundle: a marker file
records the bundle it copied. A cache folder the user chose
(``$DRJIT_CACHE_DIR``, ``$JAX_COMPILATION_CACHE_DIR``) is left as it is.

Both caches name their files by a hash of what was compiled (the code, the
CPU, the library versions), so a kernel or step of another machine or
version is never used, only not found. This module imports only the
standard library.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

#: The bundle's list of files, written last by :func:`build`: a bundle
#: without it is incomplete and ignored.
MANIFEST = "MANIFEST"
#: The marker of a bundle copied into a user's cache (its manifest's digest follows).
MARKER_PREFIX = ".omats-fit-bundle-"


def bundled_folder() -> Path:
    """The folder of the compiled code built at install time: in the
    environment the package is installed in (``sys.prefix``), or
    ``$OMATS_FIT_CACHE_BUNDLE``."""
    return Path(os.environ.get("OMATS_FIT_CACHE_BUNDLE") or Path(sys.prefix) / "share" / "omats-fit" / "caches")


def user_folders() -> dict[str, Path]:
    """The user's caches that a bundle seeds, by the bundle's subfolder:
    Dr.Jit's (``$HOME/.drjit``) and the solver steps' and JAX's
    (:func:`omats_fit.common.config.compilation_cache_folder`); those the user
    set a variable for are left out."""
    from .config import compilation_cache_folder

    folders = {}
    if not os.environ.get("DRJIT_CACHE_DIR") and os.environ.get("HOME"):
        folders["drjit"] = Path(os.environ["HOME"]) / ".drjit"
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        folders["jax"] = compilation_cache_folder()
    return folders


def seed_user_caches(bundle: Path | None = None, folders: dict[str, Path] | None = None) -> list[Path]:
    """Copy into each of the user's cache ``folders`` (default:
    :func:`user_folders`) the files of ``bundle`` (default:
    :func:`bundled_folder`) it lacks; files it has are kept. Once per bundle
    and folder (a marker file named after the manifest's digest); nothing
    without a complete bundle, and nothing where a folder cannot be written.
    Returns the folders it copied into."""
    bundle = bundled_folder() if bundle is None else bundle
    try:
        manifest = (bundle / MANIFEST).read_bytes()
    except OSError:
        return []
    marker = MARKER_PREFIX + hashlib.sha256(manifest).hexdigest()[:16]
    seeded = []
    for name, folder in (user_folders() if folders is None else folders).items():
        if (folder / marker).exists() or not (bundle / name).is_dir():
            continue
        try:
            _copy_missing(bundle / name, folder)
            (folder / marker).touch()
        except OSError:  # a read-only or full disk: the run compiles what it needs
            continue
        seeded.append(folder)
    return seeded


def _copy_missing(source: Path, target: Path) -> None:
    """Copy the files under ``source`` that ``target`` lacks, each through a
    temporary name, so that a process beside this one never reads half a file."""
    for path in source.rglob("*"):
        if not path.is_file():
            continue
        destination = target / path.relative_to(source)
        if destination.exists():
            continue
        destination.parent.mkdir(parents=True, exist_ok=True)
        partial = destination.with_name(f".{destination.name}.{os.getpid()}.partial")
        shutil.copyfile(path, partial)
        os.replace(partial, destination)


# ---- Building the bundle (scripts/setup.sh) ----

#: The synthetic captures the bundle is built from: a sample under point
#: lights in one perspective photo (as the bundled example, at another size
#: and pose), and a photometric-stereo set (orthographic, one directional
#: light per photo, 40 of them: many views, as a light stage takes). Kernels that
#: depend on a photo's size (Mitsuba's camera and its coverage render take it
#: as a constant) are compiled for these only.
_POINT_LIGHTS = """[sample]
shape = "sphere"
radius = 1.0
[camera]
position = [0.4, -4.2, 0.9]
target = [0.0, 0.0, 0.0]
up = [0.0, 0.0, 1.0]
fov = 32.0
width = 112
height = 96
[[light]]
type = "point"
position = [2.5, -3.0, 3.0]
intensity = [18.0, 18.0, 18.0]
[[light]]
type = "point"
position = [-3.0, -2.0, 1.0]
intensity = [7.0, 7.0, 7.0]
[[light]]
type = "point"
position = [0.5, -1.5, -3.5]
intensity = [5.0, 5.0, 5.0]
[[photo]]
file = "front.exr"
"""
_TRUTH = "type common\ndif 0.5 0.3 0.2\nmetallic 0\nroughness 0.4\nclearcoat 0.7\nclearcoat_roughness 0.15\n"


def _stereo_capture(n: int = 40) -> str:
    """A photometric-stereo capture.toml: ``n`` photos of a sphere, each under one directional light."""
    import math

    lines = ['[sample]\nshape = "sphere"\nradius = 1.0\n',
             '[camera]\ntype = "orthographic"\nposition = [0.0, -5.0, 0.0]\ntarget = [0.0, 0.0, 0.0]\n'
             'up = [0.0, 0.0, 1.0]\nhalf_width = 1.1\nwidth = 160\nheight = 160\n']
    for i in range(n):
        theta, phi = 0.35 + 0.8 * i / n, 2.0 * math.pi * i / n
        d = (-math.sin(theta) * math.cos(phi), math.cos(theta), -math.sin(theta) * math.sin(phi))
        lines.append(f'[[photo]]\nfile = "p{i:02d}.png"\nencoding = "linear"\n[[photo.light]]\ntype = "directional"\n'
                     f"direction = [{d[0]:.4f}, {d[1]:.4f}, {d[2]:.4f}]\nirradiance = [2.0, 2.0, 2.0]\n")
    return "\n".join(lines)


def _omats(args: list[str], env: dict) -> None:
    done = subprocess.run([sys.executable, "-m", "omats_fit", *args], env=env, capture_output=True, text=True)
    if done.returncode not in (0, 3):  # 3: a poor fit, written all the same
        raise RuntimeError(f"omats-fit {' '.join(args)} failed (exit {done.returncode}): {done.stderr.strip()[-500:]}")


#: What the bundle was built from (:func:`stamp`), beside its manifest.
STAMP = "STAMP"


def stamp() -> str:
    """A digest of what the compiled code depends on: the package's source
    files (the forward model's among them) and the versions of the libraries
    that compile it. A bundle of another stamp is rebuilt by ``--if-stale``."""
    import importlib.metadata
    import importlib.util

    digest = hashlib.sha256()
    for package in ("omats_fit", "omats_fit.forward"):
        root = Path(importlib.util.find_spec(package).submodule_search_locations[0])
        for path in sorted(root.glob("*.py" if package == "omats_fit.forward" else "**/*.py")):
            if "forward" in path.relative_to(root).parts[:1] and package == "omats_fit":
                continue  # (a link to the forward model in a checkout: hashed as omats_fit.forward)
            digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    for library in ("drjit", "mitsuba", "jax", "jaxlib", "optimistix"):
        digest.update(f"{library}=={importlib.metadata.version(library)}".encode())
    return digest.hexdigest()[:20]


def is_current(bundle: Path | None = None) -> bool:
    """Whether ``bundle`` is complete and was built from this code (:func:`stamp`)."""
    bundle = bundled_folder() if bundle is None else bundle
    try:
        return (bundle / MANIFEST).is_file() and (bundle / STAMP).read_text().strip() == stamp()
    except OSError:
        return False


def build(bundle: Path | None = None, *, corpus_material: Path | None = None) -> Path:
    """Build the bundle in ``bundle`` (default: :func:`bundled_folder`) from
    scratch: render and fit the synthetic captures, convert
    ``corpus_material`` (an OMATS1 ``.mat``), all with both caches pointed
    into it, then write its manifest."""
    bundle = bundled_folder() if bundle is None else bundle
    shutil.rmtree(bundle, ignore_errors=True)
    (bundle / "drjit").mkdir(parents=True)
    (bundle / "jax").mkdir()
    env = {**os.environ, "DRJIT_CACHE_DIR": str(bundle / "drjit"), "JAX_COMPILATION_CACHE_DIR": str(bundle / "jax")}
    with tempfile.TemporaryDirectory(prefix="omats-fit-bundle-") as scratch:
        scratch = Path(scratch)
        for name, toml in (("point", _POINT_LIGHTS), ("stereo", _stereo_capture())):
            capture = scratch / name
            capture.mkdir()
            (capture / "capture.toml").write_text(toml)
            (capture / "truth.mat").write_text(_TRUTH)
            _omats(["render", str(capture / "truth.mat"), "--capture", str(capture), "--out", f"{capture}/", "--spp", "16"], env)
            _omats([str(capture), "--out", str(scratch / f"{name}.mat"), "--report", str(scratch / f"{name}.json"), "--quiet"], env)
        if corpus_material is not None:
            _omats(["convert", str(corpus_material), "--out-dir", str(scratch / "converted")], env)
    (bundle / STAMP).write_text(stamp() + "\n")
    files = sorted(str(p.relative_to(bundle)) for p in bundle.rglob("*") if p.is_file())
    (bundle / MANIFEST).write_text("\n".join(files) + "\n")
    return bundle


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(description="Build the compiled code a first run on a new account loads "
                                     "(Dr.Jit's kernels, the solver's steps) into the environment.")
    parser.add_argument("--out", type=Path, default=None, help=f"the bundle's folder (default: {bundled_folder()})")
    parser.add_argument("--convert", type=Path, default=None, help="an OMATS1 .mat to convert, for convert's kernels")
    parser.add_argument("--if-stale", action="store_true", help="only if the bundle is missing or of other code")
    args = parser.parse_args(argv)
    if args.if_stale and is_current(args.out):
        print(f"omats-fit: the compiled code in {args.out or bundled_folder()} is current")
        return 0
    bundle = build(args.out, corpus_material=args.convert)
    print(f"omats-fit: built {sum(1 for _ in bundle.rglob('*'))} cached files in {bundle}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
