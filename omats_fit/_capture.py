"""Reading ``capture.toml`` (the capture-directory contract in DESIGN.md).

Every key is checked: an unknown key, a value of the wrong type or outside its
range is an :class:`InputError` naming the file, the line and the key.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forward.rig import CAMERA_TYPES, LIGHT_TYPES, SHAPES, Camera, Light, Sample

from ._diagnostics import Diagnostic, InputError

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
_SAMPLE_KEYS = {"shape", "radius", "center", "file", "size", "height", "normal", "scale"}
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


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


class _Checker:
    """Typed access to one TOML table, with errors located in the file."""

    def __init__(self, source: Path, text: str):
        self.source = source
        self.lines = text.splitlines()

    def locate(self, key: str, after: int = 0) -> int:
        pattern = re.compile(rf'^\s*(\[+\s*)?"?{re.escape(key)}"?\s*(=|\])')
        for number, line in enumerate(self.lines[after:], start=after + 1):
            if pattern.match(line):
                return number
        return 1

    def locate_table(self, where: str) -> int:
        """The line of the n-th ``[[name]]`` header named in ``where``, else 1."""
        m = re.match(r"\[\[(\w+)\]\] #(\d+)", where)
        if not m:
            return 1
        headers = [i for i, line in enumerate(self.lines, 1) if re.match(rf"^\s*\[\[\s*{m[1]}\s*\]\]", line)]
        n = int(m[2])
        return headers[n - 1] if n <= len(headers) else 1

    def fail(self, where: str, key: str, message: str, *, line: int | None = None):
        if line is None:  # search from the table's own header on
            line = self.locate(key, after=self.locate_table(where) - 1)
        raise InputError(Diagnostic("error", f"{where}: {message}", str(self.source), line))

    def keys(self, table: dict, allowed: set[str], where: str) -> None:
        for key in table:
            if key not in allowed:
                self.fail(where, key, f"unknown key '{key}'; expected one of {', '.join(sorted(allowed))}")

    def number(self, table, key, where, default, *, minimum=None, positive=False):
        value = table.get(key, default)
        if not _is_number(value):
            self.fail(where, key, f"'{key}' must be a number, got {value!r}")
        if positive and value <= 0:
            self.fail(where, key, f"'{key}' must be positive, got {value!r}")
        if minimum is not None and value < minimum:
            self.fail(where, key, f"'{key}' must be at least {minimum}, got {value!r}")
        return float(value)

    def integer(self, table, key, where, default):
        value = table.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            self.fail(where, key, f"'{key}' must be a positive integer, got {value!r}")
        return value

    def vector(self, table, key, where, default, *, nonnegative=False, nonzero=False):
        value = table.get(key, default)
        if value is None:
            self.fail(where, key, f"missing required key '{key}' (a list of 3 numbers)", line=self.locate_table(where))
        if (
            not isinstance(value, list)
            or len(value) != 3
            or not all(_is_number(v) for v in value)
        ):
            self.fail(where, key, f"'{key}' must be a list of 3 numbers, got {value!r}")
        if nonnegative and min(value) < 0:
            self.fail(where, key, f"'{key}' must not be negative, got {value!r}")
        if nonzero and not any(value):
            self.fail(where, key, f"'{key}' must not be the zero vector")
        return tuple(float(v) for v in value)

    def choice(self, table, key, where, default, choices):
        value = table.get(key, default)
        names = [str(c) for c in choices if c is not None]
        if value is None and None not in choices:
            self.fail(where, key, f"missing required key '{key}' ({' | '.join(names)})", line=self.locate_table(where))
        if value not in choices:
            self.fail(where, key, f"'{key}' must be one of {', '.join(names)}, got {value!r}")
        return value

    def file(self, table, key, where, *, required=True, must_exist=True):
        value = table.get(key)
        if value is None and not required:
            return None
        if not isinstance(value, str) or not value:
            self.fail(where, key, f"'{key}' must be a file name, got {value!r}")
        path = self.source.parent / value
        if must_exist and path.is_dir():
            self.fail(where, key, f"'{value}' is a directory, not a file")
        if must_exist and not path.is_file():
            self.fail(where, key, f"file '{value}' not found (looked for {path})")
        return path

    def table(self, parent, key, where) -> dict:
        value = parent.get(key, {})
        if not isinstance(value, dict):
            self.fail(where, key, f"'{key}' must be a table ([{key}])")
        return value

    def tables(self, parent, key, where) -> list[dict]:
        value = parent.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.fail(where, key, f"'{key}' must be an array of tables ([[{key}]])")
        return value


def _sample(c: _Checker, t: dict) -> Sample:
    where = "[sample]"
    c.keys(t, _SAMPLE_KEYS, where)
    shape = c.choice(t, "shape", where, "sphere", SHAPES)
    if shape == "mesh" and Path(str(t.get("file", ""))).suffix.lower() not in (".obj", ".ply"):
        c.fail(where, "file", f"a mesh sample must be an .obj or .ply file, got {t.get('file')!r}")
    d = Sample()
    return Sample(
        shape=shape,
        radius=c.number(t, "radius", where, d.radius, positive=True),
        center=c.vector(t, "center", where, list(d.center)),
        size=c.number(t, "size", where, d.size, positive=True),
        height=c.number(t, "height", where, d.height, positive=True),
        normal=c.vector(t, "normal", where, list(d.normal), nonzero=True),
        file=c.file(t, "file", where, required=shape == "mesh"),
        scale=c.number(t, "scale", where, d.scale, positive=True),
    )


def _camera(c: _Checker, t: dict, where: str, base: Camera) -> Camera:
    c.keys(t, _CAMERA_KEYS, where)
    camera = Camera(
        type=c.choice(t, "type", where, base.type, CAMERA_TYPES),
        position=c.vector(t, "position", where, list(base.position)),
        target=c.vector(t, "target", where, list(base.target)),
        up=c.vector(t, "up", where, list(base.up), nonzero=True),
        fov=c.number(t, "fov", where, base.fov, positive=True),
        fov_axis=c.choice(t, "fov_axis", where, base.fov_axis, ("x", "y")),
        half_width=c.number(t, "half_width", where, base.half_width, positive=True),
        width=c.integer(t, "width", where, base.width) if "width" in t else base.width,
        height=c.integer(t, "height", where, base.height) if "height" in t else base.height,
    )
    if camera.fov >= 180:
        c.fail(where, "fov", f"'fov' must be below 180 degrees, got {camera.fov}")
    view = np.subtract(camera.target, camera.position)
    if not view.any():
        c.fail(where, "target", "'target' must differ from 'position'")
    elif np.linalg.norm(np.cross(view, camera.up)) < 1e-9 * np.linalg.norm(view) * np.linalg.norm(camera.up):
        c.fail(where, "up", "'up' must not be parallel to the viewing direction (target - position)")
    return camera


def _light(c: _Checker, t: dict, where: str) -> Light:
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
            values[key] = c.vector(t, key, where, None, nonnegative=True)
        elif key == "file":
            values[key] = c.file(t, key, where)
        elif key == "to_world":
            m = t.get(key)
            if m is not None:
                ok = isinstance(m, list) and len(m) == 4 and all(
                    isinstance(r, list) and len(r) == 4 and all(_is_number(v) for v in r) for r in m
                )
                if not ok:
                    c.fail(where, key, "'to_world' must be a 4x4 matrix (4 lists of 4 numbers)")
                values[key] = tuple(tuple(float(v) for v in row) for row in m)
        else:  # cutoff_angle, beam_width, size, scale
            values[key] = c.number(t, key, where, getattr(d, key), positive=True)
    if kind in ("spot", "area") and values["position"] == values["target"]:
        c.fail(where, "target", f"a {kind} light's 'target' must differ from its 'position'")
    return dataclasses.replace(d, **values)


def load_capture(path: str | Path, *, photos_must_exist: bool = True) -> Capture:
    """Read a capture directory's ``capture.toml`` (or the file itself).

    ``photos_must_exist=False`` is for rendering a capture's photos anew.
    """
    path = Path(path)
    source = path / CAPTURE_FILE if path.is_dir() else path
    if not source.is_file():
        what = "directory" if path.is_dir() else "path"
        raise InputError(Diagnostic("error", f"no {CAPTURE_FILE} in this {what}", str(path)))
    text = source.read_bytes().decode("utf-8", errors="replace")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        # Python 3.11's message ends in "(at line L, column C)"; 3.14 adds attributes.
        m = re.search(r"\(at line (\d+), column (\d+)\)$", str(exc))
        line, col = (int(m[1]), int(m[2])) if m else (1, 1)
        message = str(exc)[: m.start()].strip() if m else str(exc)
        raise InputError(Diagnostic("error", f"invalid TOML: {message}", str(source), line, col)) from None
    c = _Checker(source, text)
    c.keys(data, {"sample", "camera", "light", "photo"}, "top level")
    sample = _sample(c, c.table(data, "sample", "top level"))
    camera = _camera(c, c.table(data, "camera", "top level"), "[camera]", Camera(width=0, height=0))
    lights = tuple(_light(c, t, f"[[light]] #{i + 1}") for i, t in enumerate(c.tables(data, "light", "top level")))
    photos = []
    for i, t in enumerate(c.tables(data, "photo", "top level")):
        where = f"[[photo]] #{i + 1}"
        c.keys(t, _PHOTO_KEYS, where)
        file = c.file(t, "file", where, must_exist=photos_must_exist)
        if file.suffix.lower() not in PHOTO_SUFFIXES:
            c.fail(where, "file", f"'{file.name}': unsupported image type; expected {', '.join(PHOTO_SUFFIXES)}")
        exposure = t.get("exposure", 0.0)
        if exposure != "fit" and not _is_number(exposure):
            c.fail(where, "exposure", f"'exposure' must be a number (EV) or \"fit\", got {exposure!r}")
        exposure = exposure if exposure == "fit" else float(exposure)
        photo_lights = lights
        if "light" in t:
            photo_lights = tuple(
                _light(c, lt, f"{where} [[photo.light]] #{j + 1}") for j, lt in enumerate(c.tables(t, "light", where))
            )
        photos.append(
            Photo(
                file=file,
                camera=_camera(c, c.table(t, "camera", where), f"{where} [photo.camera]", camera),
                lights=photo_lights,
                mask=c.file(t, "mask", where, required=False),
                encoding=c.choice(t, "encoding", where, None, (None, "srgb", "linear")),
                exposure=exposure,
            )
        )
    return Capture(source.parent, sample, camera, lights, tuple(photos))
