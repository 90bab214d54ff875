"""Fuzzing the inputs: whatever capture.toml says and whatever bytes a photo
holds, reading the capture and building the fit's targets either works or is
an InputError, never another exception (issue 9)."""

from __future__ import annotations

import copy
import io
import math
import tempfile
import time
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from omats_fit import InputError
from omats_fit._capture import load_capture
from omats_fit._photos import write_image
from omats_fit._targets import photo_targets

FUZZ = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])

#: The rig every example starts from: valid, so each mutation is what is tested.
BASE = {
    "sample": {"shape": "sphere", "radius": 1.0, "center": [0.0, 0.0, 0.0]},
    "camera": {"position": [0.0, -4.0, 0.0], "fov": 30.0},
    "light": [
        {"type": "point", "position": [3.0, -3.0, 3.0], "intensity": [20.0, 20.0, 20.0]},
        {"type": "spot", "position": [1.0, -3.0, 1.0], "intensity": [5.0, 5.0, 5.0], "cutoff_angle": 30.0},
    ],
    "photo": [{"file": "p.png"}],
}
#: Where a mutation may put a value.
PLACES = [
    ("sample", key) for key in ("shape", "radius", "center", "size", "height", "normal", "scale", "file")
] + [
    ("camera", key) for key in ("type", "position", "target", "up", "fov", "fov_axis", "half_width", "width", "height")
] + [
    ("light", 0, key) for key in ("type", "position", "intensity")
] + [
    ("light", 1, key) for key in ("position", "target", "intensity", "cutoff_angle", "beam_width")
] + [
    ("photo", 0, key) for key in ("file", "mask", "encoding", "exposure", "camera", "light")
] + [("sample",), ("camera",), ("light",), ("photo",), ("extra",)]

_numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-10.0, 10.0),  # plausible: they get past the type checks to the geometry's
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, 0.0, -0.0, 1, -1, 1e-300, 1e300, 5e-324, 1.0, 90, 180, 200, 5000, 16384, 16385, 2**63 - 1]),
)
_text = st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=8)
_names = st.sampled_from(
    ["p.png", "m.png", "p.exr", "missing.png", "", ".", "..", "capture.toml", "a" * 300, "fit", "srgb", "linear"]
    + ["perspective", "orthographic", "x", "y", "sphere", "mesh", "cube", "cylinder", "plane", "point", "spot", "area"]
)
_scalars = st.one_of(_numbers, st.booleans(), _text, _names)
_vectors = st.lists(_numbers, min_size=3, max_size=3)
_anything = st.recursive(
    st.one_of(_scalars, _vectors),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.sampled_from(["type", "position", "file", "x"]), inner, max_size=3)),
    max_leaves=8,
)
_VECTOR_KEYS = {"center", "normal", "position", "target", "up", "intensity"}
_NAME_KEYS = {"shape", "type", "fov_axis", "file", "mask", "encoding"}


def _value_for(place) -> st.SearchStrategy:
    """Mostly a value of the place's own kind (so checks beyond the type are reached), sometimes anything."""
    key = place[-1]
    typed = _vectors if key in _VECTOR_KEYS else _names if key in _NAME_KEYS else _numbers if len(place) > 1 else _anything
    return st.one_of(typed, typed, typed, _anything)


_mutations = st.lists(st.sampled_from(PLACES).flatmap(lambda place: st.tuples(st.just(place), _value_for(place))), min_size=1, max_size=3)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return '"' + "".join(f"\\u{ord(ch):04x}" if ord(ch) < 0x20 or ch in '"\\\x7f' else ch for ch in v) + '"'
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


def _toml(table: dict, prefix: str = "") -> list[str]:
    lines, tables = [], []
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            tables += [f"[{name}]", *_toml(value, name + ".")]
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for v in value:
                tables += [f"[[{name}]]", *_toml(v, name + ".")]
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    return lines + tables


def _mutated(mutations) -> dict:
    """BASE with each (place, value) set, where an earlier mutation left the place."""
    data = copy.deepcopy(BASE)
    for place, value in mutations:
        node = data
        for step in place[:-1]:
            try:
                node = node[step]
            except (KeyError, IndexError, TypeError):
                node = None
        key = place[-1]
        if isinstance(node, dict) and isinstance(key, str):
            node[key] = value
        elif isinstance(node, list) and isinstance(key, int) and key < len(node):
            node[key] = value
    return data


def _png(rgb: np.ndarray) -> bytes:
    out = io.BytesIO()
    Image.fromarray(rgb).save(out, format="PNG")
    return out.getvalue()


def _check(directory: Path) -> None:
    try:
        capture = load_capture(directory)
        photo_targets(capture, resolution=16)
    except InputError:
        pass


@FUZZ
@given(mutations=_mutations)
def test_capture_toml_values_are_accepted_or_refused_cleanly(variant, mutations):
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        (directory / "p.png").write_bytes(_png(np.full((16, 16, 3), 128, np.uint8)))
        (directory / "m.png").write_bytes(_png(np.full((16, 16), 255, np.uint8)))
        write_image(directory / "p.exr", np.full((16, 16, 3), 0.5, np.float32))
        (directory / "capture.toml").write_text("\n".join(_toml(_mutated(mutations))) + "\n")
        _check(directory)


_PIXEL_SCALES = [0.0, 1e-30, 1e-3, 1.0, 1e4, 1e30, float("inf"), float("nan"), -1.0]


@st.composite
def _photo_bytes(draw) -> tuple[str, bytes]:
    kind = draw(st.sampled_from(["png8", "png16", "grey", "rgba", "jpg", "exr", "random"]))
    h, w = draw(st.integers(1, 24)), draw(st.integers(1, 24))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    level = draw(st.sampled_from([0.0, 1.0, 0.5, "noise"]))
    unit = rng.random((h, w, 3)) if level == "noise" else np.full((h, w, 3), level)
    if kind == "random":
        return ".png", rng.integers(0, 256, draw(st.integers(0, 300)), dtype=np.uint8).tobytes()
    if kind == "exr":
        with tempfile.TemporaryDirectory() as tmp:
            with np.errstate(invalid="ignore", over="ignore"):  # 0 * inf, 1e30 in float32
                pixels = (unit * draw(st.sampled_from(_PIXEL_SCALES))).astype(np.float32)
            write_image(Path(tmp) / "x.exr", pixels)
            data, suffix = (Path(tmp) / "x.exr").read_bytes(), ".exr"
    elif kind == "jpg":
        out = io.BytesIO()
        Image.fromarray((unit * 255).astype(np.uint8)).save(out, format="JPEG")
        data, suffix = out.getvalue(), ".jpg"
    elif kind == "png16":
        data, suffix = _png((unit[..., 0] * 65535).astype(np.uint16)), ".png"
    elif kind == "grey":
        data, suffix = _png((unit[..., 0] * 255).astype(np.uint8)), ".png"
    elif kind == "rgba":
        data, suffix = _png((np.concatenate([unit, unit[..., :1]], axis=2) * 255).astype(np.uint8)), ".png"
    else:
        data, suffix = _png((unit * 255).astype(np.uint8)), ".png"
    damage = draw(st.sampled_from(["none", "truncate", "flip"]))
    if damage == "truncate":
        data = data[: draw(st.integers(0, len(data)))]
    elif damage == "flip":
        data = bytearray(data)
        for _ in range(draw(st.integers(1, 8))):
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
        data = bytes(data)
    return suffix, data


@FUZZ
@given(photo=_photo_bytes(), mask=st.one_of(st.none(), _photo_bytes()), exposure=st.sampled_from([0.0, "fit", 64.0, -64.0]))
def test_photo_bytes_are_accepted_or_refused_cleanly(variant, photo, mask, exposure):
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        (directory / f"photo{photo[0]}").write_bytes(photo[1])
        entry = {"file": f"photo{photo[0]}", "exposure": exposure}
        if mask is not None:
            (directory / f"mask{mask[0]}").write_bytes(mask[1])
            entry["mask"] = f"mask{mask[0]}"
        (directory / "capture.toml").write_text("\n".join(_toml({**BASE, "photo": [entry]})) + "\n")
        _check(directory)


_MESH_HEADS = [
    b"",
    b"ply\nformat ascii 1.0\n",
    b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
    b"element face 1\nproperty list uchar int vertex_indices\nend_header\n",
    b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
]


class _Fitted(Exception):
    """The scene was built and the fit was about to start: the mesh was accepted."""


@FUZZ
@given(suffix=st.sampled_from([".ply", ".obj"]), head=st.sampled_from(_MESH_HEADS), body=st.binary(max_size=400))
def test_mesh_bytes_are_accepted_or_refused_cleanly(variant, suffix, head, body):
    """Whatever bytes the mesh holds, the command line builds the scene or
    names the file in one line (exit 1); a binary mesh once ended in a
    UnicodeDecodeError traceback."""
    import contextlib

    import pytest

    from omats_fit.cli import main

    def fit(*args):
        raise _Fitted

    with tempfile.TemporaryDirectory() as tmp, pytest.MonkeyPatch.context() as patch:
        directory = Path(tmp)
        patch.setattr("omats_fit.cli._fit", fit)
        (directory / "p.png").write_bytes(_png(np.full((16, 16, 3), 128, np.uint8)))
        (directory / f"m{suffix}").write_bytes(head + body)
        rig = {**BASE, "sample": {"shape": "mesh", "file": f"m{suffix}"}, "camera": {**BASE["camera"], "width": 16, "height": 16}}
        (directory / "capture.toml").write_text("\n".join(_toml(rig)) + "\n")
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            try:
                code = main([str(directory), "--out", str(directory / "o.mat"), "--quiet"])
            except _Fitted:
                return
        assert code == 1, err.getvalue()
        assert f"m{suffix}" in err.getvalue() and "Traceback" not in err.getvalue(), err.getvalue()


# -- .mat lines built to make a parser backtrack (issue 24) -------------------

from omats_fit._matfile import parse_material  # noqa: E402

_KEYS = st.sampled_from(["roughness", "dif", "prj", "sndabsorb 1", "sndabsorb 1 1", "tex image png", "vendor", "9", "Roughness"])
_UNITS = st.sampled_from(["9", "0", ".", "9.", ".9", "e", "9e", "e9", "-", "+9", "a", " 9", "::", "'", ";", "\t9"])
_TAILS = st.sampled_from(["", "x", "e", ".", "e+", "-", "9", "\x01"])


def _parse_seconds(text: str) -> float:
    """The least of a few parse times (the machine's other load only adds)."""
    best = math.inf
    for _ in range(5):
        start = time.perf_counter()
        parse_material(text)
        best = min(best, time.perf_counter() - start)
    return best


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(key=_KEYS, unit=_UNITS, tail=_TAILS)
def test_a_long_adversarial_line_parses_in_linear_time(key, unit, tail):
    """Four times the line, at most about four times the time: the number
    pattern took N squared for "roughness 999...9x" (10,000 digits: 4 s)."""
    n = 20000 // len(unit)  # long enough that caches and the timer no longer decide the ratio (4000: 7.5x when linear)
    short, long = (f"{key} {unit * k}{tail}\n" for k in (n, 4 * n))
    t_short, t_long = _parse_seconds(short), _parse_seconds(long)
    # Linear is 4x, quadratic 16x; the millisecond covers timer noise on tiny times.
    assert t_long < 10 * t_short + 1e-3, (key, unit, tail, t_short, t_long)
    result = parse_material(long)
    assert all(len(d.message) < 400 for d in result.diagnostics)  # a message quotes a few characters of the line
