"""Reading ``capture.toml`` (the contract in ``docs/capture.md``) into a :class:`Capture`.

Every key is checked: an unknown key, a value of the wrong type or outside its
range (:mod:`.limits`) is an :class:`InputError` naming the file, the line and
the key (:mod:`.toml_checker`); so is a rig that cannot photograph its sample
(:mod:`.rig_checks`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..common.diagnostics import Diagnostic, InputError, clip
from ..common.io import special_kind
from ..forward.rig import CAMERA_TYPES, LIGHT_TYPES, SHAPES, Camera, Light, Sample
from .limits import MAX_COORDINATE, MAX_CUTOFF, MAX_EV, MAX_LIGHT, MIN_FOV, MIN_LENGTH
from .photos import MAX_PIXELS
from .rig_checks import check_outside, check_view
from .toml_checker import TableChecker, is_number, read_toml

CAPTURE_FILE = "capture.toml"
PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr", ".hdr")

_LIGHT_KEYS = {
    "point": {"position", "intensity"},
    "spot": {"position", "target", "intensity", "cutoff_angle", "beam_width"},
    "directional": {"direction", "irradiance"},
    "area": {"position", "target", "size", "radiance"},
    "envmap": {"file", "scale", "to_world"},
    "constant": {"radiance"},
}
_SAMPLE_KEYS = {"shape", "radius", "center", "file", "size", "height", "normal", "scale", "interreflection"}
_CAMERA_KEYS = {"type", "position", "target", "up", "fov", "fov_axis", "half_width", "width", "height"}
_PHOTO_KEYS = {"file", "mask", "encoding", "exposure", "camera", "light"}


@dataclass(frozen=True)
class Photo:
    """One photo and the camera and lights it was taken with.

    ``exposure`` is EV added before comparison, or ``"fit"`` for one unknown
    gain shared by all photos that say so. ``camera.width``/``height`` are 0
    until the photo's size is known.
    """

    file: Path
    camera: Camera
    lights: tuple[Light, ...]
    mask: Path | None = None
    encoding: str | None = None
    exposure: float | str = 0.0


@dataclass(frozen=True)
class Capture:
    """A parsed capture directory."""

    path: Path
    sample: Sample
    camera: Camera
    lights: tuple[Light, ...]
    photos: tuple[Photo, ...]


def _sample(c: TableChecker, t: dict) -> Sample:
    where = "[sample]"
    c.keys(t, _SAMPLE_KEYS, where)
    shape = c.choice(t, "shape", where, "sphere", SHAPES)
    if shape == "mesh" and Path(str(t.get("file", ""))).suffix.lower() not in (".obj", ".ply"):
        c.fail(where, "file", f"a mesh sample must be an .obj or .ply file, got {clip(repr(t.get('file')))}")
    d = Sample()
    file = c.file(t, "file", where, required=shape == "mesh")
    if shape == "mesh" and file.stat().st_size == 0:
        # Mitsuba's own words: "[parser.cpp:1718] ... Could not map ... to memory!"
        c.fail(where, "file", f"the mesh file '{file.name}' is empty: it holds no triangle")
    return Sample(
        shape=shape,
        radius=c.length(t, "radius", where, d.radius),
        center=c.vector(t, "center", where, list(d.center)),
        size=c.length(t, "size", where, d.size),
        height=c.length(t, "height", where, d.height),
        normal=c.vector(t, "normal", where, list(d.normal), nonzero=True),
        file=file,
        scale=c.length(t, "scale", where, d.scale),
        interreflection=_flag(c, t, "interreflection", where),
    )


def _flag(c: TableChecker, t: dict, key: str, where: str) -> bool:
    value = t.get(key, False)
    if not isinstance(value, bool):
        c.fail(where, key, f"expected true or false, got {clip(repr(value))}")
    return value


def _camera(c: TableChecker, t: dict, where: str, base: Camera) -> Camera:
    c.keys(t, _CAMERA_KEYS, where)
    camera = Camera(
        type=c.choice(t, "type", where, base.type, CAMERA_TYPES),
        position=c.vector(t, "position", where, list(base.position)),
        target=c.vector(t, "target", where, list(base.target)),
        up=c.vector(t, "up", where, list(base.up), nonzero=True),
        fov=c.number(t, "fov", where, base.fov, minimum=MIN_FOV),
        fov_axis=c.choice(t, "fov_axis", where, base.fov_axis, ("x", "y")),
        half_width=c.length(t, "half_width", where, base.half_width),
        width=c.integer(t, "width", where, base.width, maximum=MAX_PIXELS) if "width" in t else base.width,
        height=c.integer(t, "height", where, base.height, maximum=MAX_PIXELS) if "height" in t else base.height,
    )
    if camera.fov >= 180:
        c.fail(where, "fov", f"'fov' must be below 180 degrees, got {camera.fov}")
    view = np.subtract(camera.target, camera.position)
    if np.linalg.norm(view) < MIN_LENGTH:
        c.fail(where, "target", "'target' must differ from 'position'")
    elif np.linalg.norm(np.cross(view, camera.up)) < 1e-9 * np.linalg.norm(view) * np.linalg.norm(camera.up):
        c.fail(where, "up", "'up' must not be parallel to the viewing direction (target - position)")
    return camera


def _light(c: TableChecker, t: dict, where: str, sample: Sample) -> Light:
    kind = c.choice(t, "type", where, None, LIGHT_TYPES)
    c.keys(t, _LIGHT_KEYS[kind] | {"type"}, f"{where} (type {kind})")
    d = Light(kind)
    values = {}
    for key in _LIGHT_KEYS[kind]:
        if key in ("position", "target"):
            values[key] = c.vector(t, key, where, list(getattr(d, key)))
        elif key == "direction":
            values[key] = c.vector(t, key, where, None, nonzero=True)
        elif key in ("intensity", "irradiance", "radiance"):
            values[key] = c.vector(t, key, where, None, nonnegative=True, bound=MAX_LIGHT)
        elif key == "file":
            values[key] = c.file(t, key, where)
        elif key == "to_world":
            m = t.get(key)
            if m is not None:
                ok = isinstance(m, list) and len(m) == 4 and all(
                    isinstance(r, list) and len(r) == 4 and all(is_number(v) for v in r) for r in m
                )
                if not ok:
                    c.fail(where, key, "'to_world' must be a 4x4 matrix (4 lists of 4 numbers)")
                if np.max(np.abs(m)) > MAX_COORDINATE or abs(np.linalg.det(np.array(m, float))) < 1e-12:
                    c.fail(where, key, f"'to_world' must be invertible, with entries of at most {MAX_COORDINATE:g} in size")
                values[key] = tuple(tuple(float(v) for v in row) for row in m)
        elif key == "cutoff_angle":
            values[key] = c.number(t, key, where, d.cutoff_angle, positive=True, maximum=MAX_CUTOFF)
        elif key == "beam_width":  # read after cutoff_angle, below
            continue
        elif key == "scale":  # an envmap's factor on its radiance
            values[key] = c.number(t, key, where, d.scale, positive=True, maximum=MAX_LIGHT)
        else:  # size
            values[key] = c.length(t, key, where, getattr(d, key))
    if kind == "spot":
        # Mitsuba's default beam width is 3/4 of the cutoff angle (15 of 20 degrees).
        cutoff = values["cutoff_angle"]
        beam = values["beam_width"] = c.number(t, "beam_width", where, 0.75 * cutoff, positive=True)
        if beam > cutoff:
            c.fail(where, "beam_width", f"'beam_width' ({beam:g}) must not exceed 'cutoff_angle' ({cutoff:g})")
    if kind in ("spot", "area") and np.linalg.norm(np.subtract(values["position"], values["target"])) < MIN_LENGTH:
        c.fail(where, "target", f"a {kind} light's 'target' must differ from its 'position'")
    if "position" in values:
        check_outside(c, sample, values["position"], where, f"the {kind} light")
    return dataclasses.replace(d, **values)


def _refuse_duplicates(c: TableChecker, photos: list[Photo]) -> None:
    """Refuse a [[photo]] that repeats an earlier one (the same file, camera,
    lights and exposure): it would count its pixels twice, without a word."""
    seen: dict = {}
    for i, photo in enumerate(photos, start=1):
        key = (photo.file.resolve(), photo.camera, photo.lights, photo.mask, photo.encoding, photo.exposure)
        if key in seen:
            c.fail(f"[[photo]] #{i}", "file", f"repeats [[photo]] #{seen[key]} (the same file, camera and lights): "
                   "its pixels would count twice; remove one")
        seen[key] = i


def _photo(c: TableChecker, t: dict, where: str, sample: Sample, camera: Camera, lights: tuple[Light, ...],
           must_exist: bool) -> Photo:
    """One [[photo]]: its file, exposure, and the rig's camera and lights
    with what the photo's own tables change."""
    c.keys(t, _PHOTO_KEYS, where)
    file = c.file(t, "file", where, must_exist=must_exist)
    if file.suffix.lower() not in PHOTO_SUFFIXES:
        c.fail(where, "file", f"'{file.name}': unsupported image type; expected {', '.join(PHOTO_SUFFIXES)}")
    exposure = t.get("exposure", 0.0)
    if exposure != "fit":
        if not is_number(exposure):
            c.fail(where, "exposure", f"'exposure' must be a number (EV) or \"fit\", got {clip(repr(exposure))}")
        if abs(exposure) > MAX_EV:
            c.fail(where, "exposure", f"'exposure' must be within +-{MAX_EV:g} EV, got {clip(repr(exposure))}")
        exposure = float(exposure)
    if "light" in t:
        lights = tuple(
            _light(c, lt, f"{where} [[photo.light]] #{j + 1}", sample) for j, lt in enumerate(c.tables(t, "light", where))
        )
    photo_camera = _camera(c, c.table(t, "camera", where), f"{where} [photo.camera]", camera)
    check_view(c, photo_camera, sample, f"{where} [photo.camera]" if "camera" in t else "[camera]")
    return Photo(
        file=file,
        camera=photo_camera,
        lights=lights,
        mask=c.file(t, "mask", where, required=False),
        encoding=c.choice(t, "encoding", where, None, (None, "srgb", "linear")),
        exposure=exposure,
    )


def load_capture(path: str | Path, *, photos_must_exist: bool = True) -> Capture:
    """Read a capture directory's ``capture.toml`` (or the file itself).

    ``photos_must_exist=False`` is for rendering a capture's photos anew.
    """
    path = Path(path)
    source = path / CAPTURE_FILE if path.is_dir() else path
    if not source.is_file() and not special_kind(source):  # a FIFO or device: "not a regular file", below
        what = "directory" if path.is_dir() else "path"
        raise InputError(Diagnostic("error", f"no {CAPTURE_FILE} in this {what}", str(path)))
    text, data = read_toml(source)
    c = TableChecker(source, text)
    c.keys(data, {"sample", "camera", "light", "photo"}, "top level")
    if "sample" not in data:  # fitting the default sphere to a photo of something else fits nonsense
        c.fail("top level", "sample", "no [sample] table: say what was photographed (shape = \"sphere\", radius, ...)", line=1)
    sample = _sample(c, c.table(data, "sample", "top level"))
    camera = _camera(c, c.table(data, "camera", "top level"), "[camera]", Camera(width=0, height=0))
    lights = tuple(
        _light(c, t, f"[[light]] #{i + 1}", sample) for i, t in enumerate(c.tables(data, "light", "top level"))
    )
    photos = [
        _photo(c, t, f"[[photo]] #{i + 1}", sample, camera, lights, photos_must_exist)
        for i, t in enumerate(c.tables(data, "photo", "top level"))
    ]
    _refuse_duplicates(c, photos)
    if not photos:  # the rig's camera is the one rendered
        check_view(c, camera, sample, "[camera]")
    return Capture(source.parent, sample, camera, lights, tuple(photos))
