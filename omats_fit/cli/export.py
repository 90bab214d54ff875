"""``omats-fit export``: a material on a sphere as glTF 2.0 or MaterialX."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..common.outputs import OutputPlan, UsageError
from .render import _texture_files


def _export_files(mat_file: Path, gltf: str | None, mtlx: str | None, library=()) -> dict[Path, bytes]:
    """The files of a glTF and/or MaterialX export (omats_fit.export), none written."""
    from ..export import gltf_files, mtlx_files

    files: dict[Path, bytes] = {}
    if gltf:
        files.update(gltf_files(mat_file, gltf, library=library))
    if mtlx:
        files.update(mtlx_files(mat_file, mtlx, library=library))
    return files


def _check_export_outputs(plan: OutputPlan, files: dict[Path, bytes], given: dict[Path, str]) -> None:
    for path in files:
        plan.output(path, given.get(Path(path), f"the exported file {Path(path).name}"))


def _export_suffix(option: str, text: str | None, suffixes: tuple[str, ...]) -> None:
    if text is not None and Path(text).suffix.lower() not in suffixes:
        raise UsageError(f"{option} {text}: the file must end in {' or '.join(suffixes)}")


def _plan_gltf(plan: OutputPlan, text: str) -> None:
    """Check ``--gltf`` and the buffer a ``.gltf`` has beside it (a fitted material has no images)."""
    from ..export import GLTF_SUFFIXES

    _export_suffix("--gltf", text, GLTF_SUFFIXES)
    path = plan.file(text, "--gltf")
    if path.suffix.lower() == ".gltf":
        plan.output(path.with_suffix(".bin"), f"the buffer of --gltf {text} ({path.with_suffix('.bin').name})")


def _cmd_export(args: argparse.Namespace) -> int:
    from ..export import GLTF_SUFFIXES, MTLX_SUFFIXES, write_files
    from ..mat.matfile import read_material

    if not (args.gltf or args.mtlx):
        raise UsageError("give --gltf OUT.gltf|OUT.glb, --mtlx OUT.mtlx, or both")
    _export_suffix("--gltf", args.gltf, GLTF_SUFFIXES)
    _export_suffix("--mtlx", args.mtlx, MTLX_SUFFIXES)
    mat_file = Path(args.material)
    plan = OutputPlan([(mat_file, "the material")])
    given = {plan.file(text, option): f"{option} {text}" for option, text in (("--gltf", args.gltf), ("--mtlx", args.mtlx)) if text}
    material = read_material(mat_file, textures=False)  # images: beside it or in --library
    files = _export_files(mat_file, args.gltf, args.mtlx, args.library)
    plan = OutputPlan([(mat_file, "the material"), *((p, f"the image {p.name}") for p in _texture_files(material, mat_file))])
    _check_export_outputs(plan, files, given)
    for path in write_files(files):
        print(f"wrote {path}", file=sys.stderr)
    return 0
