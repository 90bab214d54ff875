"""A command's stages: loading the engine, and a library's failure as one line that names its file."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..common.diagnostics import Diagnostic, InputError
from .interrupts import _INTERRUPTS, _mentions_interrupt


class StageError(Exception):
    """A library (Mitsuba, Dr.Jit, JAX) failed; the message says at what: exit 1."""


def _load_engine(*, solver: bool) -> None:
    """Import Mitsuba and Dr.Jit (and JAX with ``solver``) and pick the variant."""
    with _INTERRUPTS.held():
        from .. import forward
        from ..capture import photos as _photos  # noqa: F401  (OpenImageIO, scikit-image)

        forward.use_variant()
        if solver:
            from ..fitting import common_fit as _fit  # noqa: F401  (JAX, optimistix)


def _last_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[-1].strip() if lines else type(exc).__name__


@contextmanager
def _stage(what: str, sample=None, lights=()) -> Iterator[None]:
    """Turn a RuntimeError from the libraries into a :class:`StageError`
    that starts with ``what`` (or into the KeyboardInterrupt it carries).
    Given the scene's ``sample`` and ``lights``, the message names the file
    (mesh, environment map) behind the part of the scene that failed; a
    binary mesh that Mitsuba reads as text fails with a UnicodeDecodeError."""
    try:
        yield
    except (RuntimeError, UnicodeDecodeError) as exc:
        if _mentions_interrupt(exc):
            raise KeyboardInterrupt from exc
        file = _scene_file(exc, sample, lights)
        binary = file is not None and isinstance(exc, UnicodeDecodeError)
        why = f"not a file Mitsuba can read ({exc})" if binary else _last_line(exc)
        raise StageError(f"{what}: {f'{file}: ' if file else ''}{why}") from exc


def _scene_file(exc: BaseException, sample, lights) -> Path | None:
    """The file of the scene node a Mitsuba error names (``forward.scene``'s
    ``sample`` and ``light_<i>``), if that node reads one."""
    import re

    if isinstance(exc, UnicodeDecodeError) or re.search(r'node "sample"', str(exc)):
        return getattr(sample, "file", None)
    match = re.search(r'node "light_(\d+)"', str(exc))
    if match and int(match.group(1)) < len(lights):
        return getattr(lights[int(match.group(1))], "file", None)
    return None


def _load_scenes(capture) -> None:
    """Load the sample under each photo's lights once (a tiny camera, a plain
    BSDF), so that a broken mesh or environment map is named before the fit."""
    import dataclasses

    import mitsuba as mi

    from ..forward.scene import scene_dict

    camera = dataclasses.replace(capture.camera, width=4, height=4)
    for lights in dict.fromkeys(p.lights for p in capture.photos) or [capture.lights]:
        with _stage("cannot build the scene", capture.sample, lights):
            scene = mi.load_dict(scene_dict(capture.sample, camera, lights, {"bsdf": {"type": "diffuse"}}))
    _check_mesh(capture, scene)


def _check_mesh(capture, scene) -> None:
    """Refuse a closed mesh whose triangles face inward: it rendered black
    (exit 0), and a fit said the sample covers no pixel."""
    from ..forward.scene import inward_facing

    if capture.sample.shape != "mesh":
        return
    if any(inward_facing(shape) for shape in scene.shapes() if shape.is_mesh()):
        message = ("[sample]: the mesh's triangles face inward (its signed volume is negative), so its normals point "
                   "away from the cameras: reverse the triangles' vertex order (or flip the normals in the modeller)")
        raise InputError(Diagnostic("error", message, str(capture.sample.file)))
