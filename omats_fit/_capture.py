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

from ._diagnostics import Diagnostic, InputError, clip
from ._io import read_regular_file, special_kind
from ._photos import MAX_PIXELS

CAPTURE_FILE = "capture.toml"
#: The largest capture.toml read (bytes): a light stage's hundreds of photos take a few hundred kB.
MAX_TOML_BYTES = 16 * 1024 * 1024
PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr", ".hdr")

#: |exposure| in EV at most: 2^64 (1.8e19) is far beyond any real exposure
#: difference (starlight to sunlight is about 40 EV), so more is a typo; and
#: 2^EV overflows float64 from EV 1024 on.
MAX_EV = 64.0
#: Light quantities (W/sr, W/m^2, W/(sr m^2)) at most: the sun's radiance is
#: about 2e7 W/(sr m^2); a render of more, squared in the loss, nears float32's
#: 3.4e38.
MAX_LIGHT = 1e12
#: Coordinates (metres) at most: Mitsuba works in float32 (7 digits) and its
#: cameras see no farther than FAR_CLIP, so a larger rig cannot be rendered.
MAX_COORDINATE = 1e6
#: Lengths (metres) and scale factors at least / at most: a micrometre is
#: below what float32 resolves in a rig a few metres wide.
MIN_LENGTH, MAX_LENGTH = 1e-6, 1e6
#: Mitsuba's default far clipping distance (metres): nothing farther is seen.
FAR_CLIP = 1e4
#: Narrowest perspective field of view (degrees): long telephoto lenses reach
#: about 1 degree; below 0.01 neighbouring float32 camera rays coincide.
MIN_FOV = 0.01
#: A spot light's cone (degrees): Mitsuba's spot lights one hemisphere at most.
MAX_CUTOFF = 90.0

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


def _is_number(value) -> bool:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an integer beyond a float's range
        return False


def _fmt(v) -> str:
    return "(" + ", ".join(f"{x:g}" for x in v) + ")"


class _Checker:
    """Typed access to one TOML table, with errors located in the file."""

    def __init__(self, source: Path, text: str):
        self.source = source
        self.lines = text.splitlines()

    def locate(self, key: str, table: int = 0) -> int:
        """The line of ``key``: in the table whose header is at line ``table``
        (up to the next header; the header's line if the key is not there,
        as for a default), or anywhere when ``table`` is 0 (else line 1)."""
        pattern = re.compile(rf'^\s*(\[+\s*)?"?{re.escape(key)}"?\s*(=|\])')
        for number, line in enumerate(self.lines[table:], start=table + 1):
            if table and re.match(r"^\s*\[", line):
                return table
            if pattern.match(line):
                return number
        return table or 1

    def locate_table(self, where: str) -> int:
        """The line of the table header that ``where`` names (``[camera]``,
        ``[[photo]] #2``, ``[[photo]] #2 [[photo.light]] #1``), else 0."""
        line = 0
        for m in re.finditer(r"(\[\[?)([\w.]+)\]\]?(?: #(\d+))?", where):
            name, n = re.escape(m[2]), int(m[3] or 1)
            header = rf"^\s*\[\[\s*{name}\s*\]\]" if m[1] == "[[" else rf"^\s*\[\s*{name}\s*\]"
            found = [i for i, text in enumerate(self.lines[line:], line + 1) if re.match(header, text)]
            if n > len(found):
                return line
            line = found[n - 1]
        return line

    def fail(self, where: str, key: str, message: str, *, line: int | None = None):
        if line is None:
            line = self.locate(key, self.locate_table(where))
        raise InputError(Diagnostic("error", f"{where}: {message}", str(self.source), line or 1))

    def keys(self, table: dict, allowed: set[str], where: str) -> None:
        for key in table:
            if key not in allowed:
                self.fail(where, key, f"unknown key '{clip(key)}'; expected one of {', '.join(sorted(allowed))}")

    def number(self, table, key, where, default, *, minimum=None, maximum=None, positive=False):
        value = table.get(key, default)
        if not _is_number(value):
            self.fail(where, key, f"'{key}' must be a number, got {clip(repr(value))}")
        if positive and value <= 0:
            self.fail(where, key, f"'{key}' must be positive, got {clip(repr(value))}")
        if minimum is not None and value < minimum:
            self.fail(where, key, f"'{key}' must be at least {minimum:g}, got {clip(repr(value))}")
        if maximum is not None and value > maximum:
            self.fail(where, key, f"'{key}' must be at most {maximum:g}, got {clip(repr(value))}")
        return float(value)

    def length(self, table, key, where, default):
        """A positive length or scale factor, within what float32 resolves."""
        return self.number(table, key, where, default, minimum=MIN_LENGTH, maximum=MAX_LENGTH)

    def integer(self, table, key, where, default, *, maximum=None):
        value = table.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            self.fail(where, key, f"'{key}' must be a positive integer, got {clip(repr(value))}")
        if maximum is not None and value > maximum:
            self.fail(where, key, f"'{key}' must be at most {maximum}, got {clip(repr(value))}")
        return value

    def vector(self, table, key, where, default, *, nonnegative=False, nonzero=False, bound=MAX_COORDINATE):
        value = table.get(key, default)
        if value is None:
            self.fail(where, key, f"missing required key '{key}' (a list of 3 numbers)", line=self.locate_table(where))
        if (
            not isinstance(value, list)
            or len(value) != 3
            or not all(_is_number(v) for v in value)
        ):
            self.fail(where, key, f"'{key}' must be a list of 3 numbers, got {clip(repr(value))}")
        if nonnegative and min(value) < 0:
            self.fail(where, key, f"'{key}' must not be negative, got {clip(repr(value))}")
        if max(abs(v) for v in value) > bound:
            self.fail(where, key, f"'{key}' must have components of at most {bound:g} in size, got {clip(repr(value))}")
        if nonzero and math.hypot(*value) < MIN_LENGTH:
            self.fail(where, key, f"'{key}' must not be the zero vector (its length must be at least {MIN_LENGTH:g})")
        return tuple(float(v) for v in value)

    def choice(self, table, key, where, default, choices):
        value = table.get(key, default)
        names = [str(c) for c in choices if c is not None]
        if value is None and None not in choices:
            self.fail(where, key, f"missing required key '{key}' ({' | '.join(names)})", line=self.locate_table(where))
        if value not in choices:
            self.fail(where, key, f"'{key}' must be one of {', '.join(names)}, got {clip(repr(value))}")
        return value

    def file(self, table, key, where, *, required=True, must_exist=True):
        value = table.get(key)
        if value is None and not required:
            return None
        if not isinstance(value, str) or not value:
            self.fail(where, key, f"'{key}' must be a file name, got {clip(repr(value))}")
        path = self.source.parent / value
        try:
            is_dir, is_file = path.is_dir(), path.is_file()
        except (OSError, ValueError) as exc:  # a name too long, or with a NUL
            self.fail(where, key, f"'{key}' is not a usable file name: {getattr(exc, 'strerror', None) or exc}")
        if must_exist and is_dir:
            self.fail(where, key, f"'{clip(value)}' is a directory, not a file")
        if must_exist and not is_file and special_kind(path):
            self.fail(where, key, f"'{clip(value)}' is not a regular file: it is {special_kind(path)}")
        if must_exist and not is_file:
            self.fail(where, key, f"file '{clip(value)}' not found (looked for {clip(str(path))})")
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


def _flag(c: _Checker, t: dict, key: str, where: str) -> bool:
    value = t.get(key, False)
    if not isinstance(value, bool):
        c.fail(where, key, f"expected true or false, got {clip(repr(value))}")
    return value


def _bounding_sphere(sample: Sample) -> tuple[np.ndarray, float] | None:
    """Centre and radius of a sphere around the sample; None for a mesh (its
    extent is known only once Mitsuba loads it)."""
    radius = {
        "sphere": sample.radius,
        "cube": sample.size * math.sqrt(3) / 2,
        "cylinder": math.hypot(sample.radius, sample.height / 2),
        "plane": sample.size / math.sqrt(2),
    }.get(sample.shape)
    return None if radius is None else (np.array(sample.center), radius)


def _inside(sample: Sample, point) -> bool:
    """Whether ``point`` lies inside the (solid) sample; a plane has no inside,
    and a mesh is not looked into."""
    d = np.subtract(point, sample.center)
    if sample.shape == "sphere":
        return float(np.linalg.norm(d)) < sample.radius
    if sample.shape == "cube":  # axis-aligned, as forward.scene builds it
        return float(np.max(np.abs(d))) < sample.size / 2
    if sample.shape == "cylinder":  # along z
        return math.hypot(d[0], d[1]) < sample.radius and abs(d[2]) < sample.height / 2
    return False


def _check_view(c: _Checker, camera: Camera, sample: Sample, where: str) -> None:
    """Refuse a camera inside the sample, or one that cannot see it: the
    sample's bounding sphere wholly outside the view frustum. The side of the
    image that ``fov_axis`` (or ``half_width``) does not fix is checked only
    once the camera's width and height are known."""
    if _inside(sample, camera.position):
        c.fail(where, "position", f"the camera at {_fmt(camera.position)} is inside the sample")
    bounds = _bounding_sphere(sample)
    if bounds is None:
        return
    center, radius = bounds
    forward = np.subtract(camera.target, camera.position)
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, camera.up)
    right = right / np.linalg.norm(right)
    up = np.cross(right, forward)
    d = center - np.array(camera.position)
    x, y, z = float(d @ right), float(d @ up), float(d @ forward)
    aspect = camera.height / camera.width if camera.width and camera.height else None  # height / width
    outside = z < -radius or float(np.linalg.norm(d)) - radius > FAR_CLIP
    if camera.type == "perspective":
        t = math.tan(math.radians(camera.fov / 2))
        tx, ty = (t, None if aspect is None else t * aspect) if camera.fov_axis == "x" else (
            None if aspect is None else t / aspect,
            t,
        )
        for offset, tangent in ((x, tx), (y, ty)):
            if tangent is not None:  # the distance to the side plane of the frustum through the camera
                outside |= (abs(offset) - z * tangent) / math.hypot(1.0, tangent) > radius
    else:
        half = (camera.half_width, None if aspect is None else camera.half_width * aspect)
        for offset, extent in zip((x, y), half):
            outside |= extent is not None and abs(offset) > extent + radius
    if outside:
        c.fail(
            where,
            "target",
            f"the camera at {_fmt(camera.position)} looking at {_fmt(camera.target)} cannot see the sample "
            f"(about {_fmt(center)}, radius {radius:g}): it is outside the field of view",
        )


def _camera(c: _Checker, t: dict, where: str, base: Camera) -> Camera:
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


def _light(c: _Checker, t: dict, where: str, sample: Sample) -> Light:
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
                    isinstance(r, list) and len(r) == 4 and all(_is_number(v) for v in r) for r in m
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
    if "position" in values and _inside(sample, values["position"]):
        c.fail(where, "position", f"the {kind} light at {_fmt(values['position'])} is inside the sample")
    return dataclasses.replace(d, **values)


def _read_toml(source: Path) -> tuple[str, dict]:
    """The text (a UTF-8 byte order mark dropped, as editors on Windows write
    it) and its TOML data; an InputError located in the file otherwise."""
    data = read_regular_file(source, MAX_TOML_BYTES, "a capture file")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        col = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise InputError(
            Diagnostic("error", f"not UTF-8 text: byte 0x{data[exc.start]:02x} cannot be decoded", str(source), line, col)
        ) from None
    try:
        return text, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        # Python 3.11's message ends in "(at line L, column C)"; 3.14 adds attributes.
        m = re.search(r"\(at line (\d+), column (\d+)\)$", str(exc))
        line, col = (int(m[1]), int(m[2])) if m else (1, 1)
        message = str(exc)[: m.start()].strip() if m else str(exc)
        raise InputError(Diagnostic("error", f"invalid TOML: {message}", str(source), line, col)) from None
    except RecursionError:
        line, col = _deepest_nesting(text)
        raise InputError(Diagnostic("error", "invalid TOML: arrays or tables nested too deeply", str(source), line, col)) from None


def _refuse_duplicates(c: _Checker, photos: list[Photo]) -> None:
    """Refuse a [[photo]] that repeats an earlier one (the same file, camera,
    lights and exposure): it would count its pixels twice, without a word."""
    seen: dict = {}
    for i, photo in enumerate(photos, start=1):
        key = (photo.file.resolve(), photo.camera, photo.lights, photo.mask, photo.encoding, photo.exposure)
        if key in seen:
            c.fail(f"[[photo]] #{i}", "file", f"repeats [[photo]] #{seen[key]} (the same file, camera and lights): "
                   "its pixels would count twice; remove one")
        seen[key] = i


def _deepest_nesting(text: str, limit: int = 100) -> tuple[int, int]:
    """Where brackets or braces first nest ``limit`` deep (1-based line and
    column; strings are not looked into: this only places a message), else
    the deepest point."""
    depth, best, where, line, col = 0, -1, (1, 1), 1, 0
    for char in text:
        col += 1
        if char == "\n":
            line, col = line + 1, 0
        elif char in "[{":
            depth += 1
            if depth > best:
                best, where = depth, (line, col)
            if depth >= limit:
                return line, col
        elif char in "]}":
            depth = max(depth - 1, 0)
    return where


def load_capture(path: str | Path, *, photos_must_exist: bool = True) -> Capture:
    """Read a capture directory's ``capture.toml`` (or the file itself).

    ``photos_must_exist=False`` is for rendering a capture's photos anew.
    """
    path = Path(path)
    source = path / CAPTURE_FILE if path.is_dir() else path
    if not source.is_file() and not special_kind(source):  # a FIFO or device: "not a regular file", below
        what = "directory" if path.is_dir() else "path"
        raise InputError(Diagnostic("error", f"no {CAPTURE_FILE} in this {what}", str(path)))
    text, data = _read_toml(source)
    c = _Checker(source, text)
    c.keys(data, {"sample", "camera", "light", "photo"}, "top level")
    if "sample" not in data:  # fitting the default sphere to a photo of something else fits nonsense
        c.fail("top level", "sample", "no [sample] table: say what was photographed (shape = \"sphere\", radius, ...)", line=1)
    sample = _sample(c, c.table(data, "sample", "top level"))
    camera = _camera(c, c.table(data, "camera", "top level"), "[camera]", Camera(width=0, height=0))
    lights = tuple(
        _light(c, t, f"[[light]] #{i + 1}", sample) for i, t in enumerate(c.tables(data, "light", "top level"))
    )
    photos = []
    for i, t in enumerate(c.tables(data, "photo", "top level")):
        where = f"[[photo]] #{i + 1}"
        c.keys(t, _PHOTO_KEYS, where)
        file = c.file(t, "file", where, must_exist=photos_must_exist)
        if file.suffix.lower() not in PHOTO_SUFFIXES:
            c.fail(where, "file", f"'{file.name}': unsupported image type; expected {', '.join(PHOTO_SUFFIXES)}")
        exposure = t.get("exposure", 0.0)
        if exposure != "fit":
            if not _is_number(exposure):
                c.fail(where, "exposure", f"'exposure' must be a number (EV) or \"fit\", got {clip(repr(exposure))}")
            if abs(exposure) > MAX_EV:
                c.fail(where, "exposure", f"'exposure' must be within +-{MAX_EV:g} EV, got {clip(repr(exposure))}")
            exposure = float(exposure)
        photo_lights = lights
        if "light" in t:
            photo_lights = tuple(
                _light(c, lt, f"{where} [[photo.light]] #{j + 1}", sample)
                for j, lt in enumerate(c.tables(t, "light", where))
            )
        photo_camera = _camera(c, c.table(t, "camera", where), f"{where} [photo.camera]", camera)
        _check_view(c, photo_camera, sample, f"{where} [photo.camera]" if "camera" in t else "[camera]")
        photos.append(
            Photo(
                file=file,
                camera=photo_camera,
                lights=photo_lights,
                mask=c.file(t, "mask", where, required=False),
                encoding=c.choice(t, "encoding", where, None, (None, "srgb", "linear")),
                exposure=exposure,
            )
        )
    _refuse_duplicates(c, photos)
    if not photos:  # the rig's camera is the one rendered
        _check_view(c, camera, sample, "[camera]")
    return Capture(source.parent, sample, camera, lights, tuple(photos))
