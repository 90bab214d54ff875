"""``omats-fit render``: draw a material as a capture's cameras see it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..common.diagnostics import Diagnostic, InputError
from ..common.outputs import OutputError, OutputPlan, Staging, UsageError, names_a_folder, writable_folder
from .inputs import _capture_file, _capture_inputs
from .interrupts import _INTERRUPTS
from .stages import _load_engine, _load_scenes, _stage

#: Largest image rendered (pixels): 4096 x 4096. More costs tens of GB.
MAX_RENDER_PIXELS = 4096 * 4096

#: Image types `render --out` writes.
RENDER_SUFFIXES = (".exr", ".png")


def _photo_size(photo) -> tuple[int, int] | None:
    if photo.camera.width and photo.camera.height:
        return photo.camera.width, photo.camera.height
    if photo.file.is_file():
        from ..capture.photos import read_photo

        h, w = read_photo(photo.file).weight.shape
        return w, h
    return None


def _shot_size(photo, camera, toml: Path, index: int = 0) -> tuple[int, int]:
    """A render's size: the camera's, else its photo's; refuses one too large,
    at the line of its ``[[photo]]`` (``index``, from 1) or of ``[camera]``."""
    size = _photo_size(photo) if photo is not None else (camera.width, camera.height)
    line = _table_line(toml, f"[[photo]] #{index}" if photo is not None else "[camera]")
    if not size or not all(size):
        raise InputError(Diagnostic("error", "the camera needs width and height (no photo file to take them from)", str(toml), line))
    w, h = size
    if w * h > MAX_RENDER_PIXELS:
        what = f"the render of {photo.file.name}" if photo is not None else "the render"
        message = f"{what} would be {w} x {h} = {w * h} pixels; at most {MAX_RENDER_PIXELS} (4096 x 4096) can be rendered"
        raise InputError(Diagnostic("error", message, str(toml), line))
    return w, h


def _table_line(toml: Path, where: str) -> int:
    """The line of the table ``where`` names in ``toml`` (1 if not found)."""
    from ..capture.toml_checker import TableChecker

    try:
        return TableChecker(toml, toml.read_text(encoding="utf-8-sig")).locate_table(where) or 1
    except (OSError, ValueError):
        return 1


def _render_name(photo, capture) -> Path:
    """A photo's render in ``--out DIR/``: its path in the capture directory
    (its own name and suffix, so the capture can be refitted as it stands)."""
    if photo is None:
        return Path("render.exr")
    try:
        return photo.file.resolve().relative_to(capture.path.resolve())
    except ValueError:  # a photo outside the capture directory
        return Path(photo.file.name)


def _texture_files(material, mat_file: Path, library=()) -> list[Path]:
    from ..mat.matfile import find_texture

    found = (find_texture(mat_file.parent, name, m.file_types, library) for m in material.maps().values() for name in m.file_names)
    return [f for f in found if f is not None]


def _render_outputs(args: argparse.Namespace, capture, material, shots) -> list[Path]:
    """One checked output path per shot. Photos may be overwritten (that is how
    a synthetic capture is made); the material, its textures and the rest of
    the capture may not."""
    plan = OutputPlan(_capture_inputs(capture, _capture_file(args.capture), photos=False))
    plan.add_input(Path(args.material), "the material")
    for texture in _texture_files(material, Path(args.material), args.library):
        plan.add_input(texture, f"the texture {texture.name}")
    folder = Path(args.out)
    if not (names_a_folder(args.out) or folder.is_dir()):
        if len(shots) > 1:
            raise UsageError(f"--out {args.out}: the capture has {len(shots)} photos; give a directory (ending in /)")
        if folder.suffix.lower() not in RENDER_SUFFIXES:
            raise UsageError(f"--out {args.out}: the image must end in .exr or .png (or give a directory ending in /)")
        return [plan.file(args.out, "--out")]
    if folder.exists() and not folder.is_dir():
        raise OutputError(args.out, "is a file, not a folder")
    writable_folder(folder, args.out)
    return [plan.output(folder / _render_name(photo, capture), f"the render of {name}") for name, _, _, photo in shots]


def _write_jpeg(path: Path, rgb, encoding: str | None) -> None:
    """An 8-bit JPEG, sRGB-encoded unless the photo's encoding is linear."""
    import numpy as np
    import OpenImageIO as oiio

    from ..common.color import linear_to_srgb

    rgb = np.clip(rgb, 0.0, 1.0)
    data = np.round((rgb if encoding == "linear" else linear_to_srgb(rgb)) * 255).astype(np.uint8)
    spec = oiio.ImageSpec(data.shape[1], data.shape[0], data.shape[2], oiio.UINT8)
    spec.attribute("Compression", "jpeg:95")
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec) or not out.write_image(data):
        raise OSError(f"cannot write JPEG: {(out.geterror() if out else '') or oiio.geterror()}")
    out.close()


def _write_render(path: Path, image, encoding: str | None) -> None:
    from ..capture.photos import write_image

    if path.suffix.lower() in (".jpg", ".jpeg"):
        _write_jpeg(path, image, encoding)
    else:
        write_image(path, image, encoding=encoding)


def _cmd_render(args: argparse.Namespace) -> int:
    """``omats-fit render``: :func:`omats_fit.iter_renders`, each image staged."""
    from ..capture.capture_file import load_capture
    from ..mat.matfile import read_material
    from ..render.api import RendererError, iter_renders

    material = read_material(args.material, library=args.library)
    capture = load_capture(args.capture, photos_must_exist=False)
    shots = [(p.file.name, p.camera, p.lights, p) for p in capture.photos] or [("render", capture.camera, capture.lights, None)]
    outputs = _render_outputs(args, capture, material, shots)
    toml = _capture_file(args.capture)
    _load_engine(solver=False)
    _load_scenes(capture)  # a broken or inward-facing mesh is named before rendering
    sizes = [_shot_size(photo, camera, toml, i) for i, (_, camera, _, photo) in enumerate(shots, start=1)]  # every photo read before any is replaced
    renders = iter_renders(args.material, capture, renderer=args.renderer, spp=args.spp, seed=args.seed,
                           library=args.library, sizes=sizes)
    with Staging() as staging:
        for (_, _, lights, photo), target in zip(shots, outputs):
            _INTERRUPTS.check()
            with _stage("rendering failed", capture.sample, lights):
                try:
                    image = next(renders)
                except RendererError as exc:
                    raise UsageError(f"--renderer deferred: {exc}") from None
            encoding = photo.encoding if photo is not None else None
            staging.write(target, lambda path: _write_render(path, image, encoding))
        _INTERRUPTS.check()
        staging.commit()
    for target in outputs:
        print(f"wrote {target}", file=sys.stderr)
    return 0
