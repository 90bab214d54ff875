"""The .mat format: every key of spec section 4, valid and invalid, round trips."""

from __future__ import annotations

import dataclasses
import math
import random
import string
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from omats_fit import (
    InputError,
    Mapping,
    Material,
    MaterialLibrary,
    TextureMap,
    Transform,
    format_inline,
    format_material,
    load_material,
    parse_inline,
    parse_material,
    read_material,
    write_material,
)
from omats_fit.mat.material import AUTO_VARIANTS, MAP_ROLES, PARAMETERS
from omats_fit.mat.matfile import find_texture
from omats_fit.mat.statements import SHOWN_PER_KIND
from omats_fit.mat.writer import _fmt

EXAMPLES = Path(__file__).parent.parent / "examples" / "materials"

# -- every key, valid -------------------------------------------------------

VALID = [
    ("type glass", {"material_type": "glass"}),
    ("dif 0.5 0.25 1", {"base_color": (0.5, 0.25, 1.0)}),
    ("tex image png wood", {"base_color_map": TextureMap(("png",), ("wood",))}),
    ("tex image png jpg wood", {"base_color_map": TextureMap(("png", "jpg"), ("wood",))}),
    ("tex image jpg wood wood_rt", {"base_color_map": TextureMap(("jpg",), ("wood", "wood_rt"))}),
    ("tex image png jpg ::pkg::wood ::pkg::wood2", {"base_color_map": TextureMap(("png", "jpg"), ("::pkg::wood", "::pkg::wood2"))}),
    ("clearcoat 0.75", {"clearcoat": 0.75}),
    ("clearcoat_bumps png coat_n", {"clearcoat_normal_map": TextureMap(("png",), ("coat_n",))}),
    ("clearcoat_roughness 0", {"clearcoat_roughness": 0.0}),
    ("emission 1 0.5 0", {"emissive_color": (1.0, 0.5, 0.0)}),
    ("emission image jpg glow", {"emissive_color_map": TextureMap(("jpg",), ("glow",))}),
    ("luminance 1500.5", {"luminance": 1500.5}),
    ("metallic 1", {"metallic": 1.0}),
    ("metallic image png metal", {"metallic_map": TextureMap(("png",), ("metal",))}),
    ("bumps png normals", {"normal_map": TextureMap(("png",), ("normals",))}),
    ("opacity image png alpha", {"opacity_map": TextureMap(("png",), ("alpha",))}),
    ("refraction 1.33", {"refractive_index": 1.33}),
    ("roughness .5", {"roughness": 0.5}),
    ("roughness image jpg rough", {"roughness_map": TextureMap(("jpg",), ("rough",))}),
    ("sheen 1", {"sheen": 1.0}),
    ("sheen_color 0.1 0.2 0.3", {"sheen_color": (0.1, 0.2, 0.3)}),
    ("sheen_roughness 0.35", {"sheen_roughness": 0.35}),
    ("shi 64", {"shininess": 64.0}),
    ("sndabsorb 6 125 0.1 250 0.3 500 0.2 1000 0.1 2000 0.5 4000 1.05",
     {"sound_absorption": ((125, 0.1), (250, 0.3), (500, 0.2), (1000, 0.1), (2000, 0.5), (4000, 1.05))}),
    ("spe 0.2 0.2 0.2", {"specular_color": (0.2, 0.2, 0.2)}),
    ("reflection 2.5e-1", {"specular_factor": 0.25}),
    ("tra 0.3", {"transparency": 0.3}),
    ("rotate 0 0 90", {"transform": Transform(rotate=90.0)}),
    ("offset 0.5 -0.5 0", {"transform": Transform(offset=(0.5, -0.5))}),
    ("scale 2 -3 0", {"transform": Transform(scale=(2.0, -3.0))}),
    ("nrotate 0 0 -45", {"normal_transform": Transform(rotate=-45.0)}),
    ("noffset 0.1 0.2 0", {"normal_transform": Transform(offset=(0.1, 0.2))}),
    ("nscale 4 4 0.0", {"normal_transform": Transform(scale=(4.0, 4.0))}),
    ("clearcoat_rotate 0 0 10", {"clearcoat_transform": Transform(rotate=10.0)}),
    ("clearcoat_offset 1 2 0", {"clearcoat_transform": Transform(offset=(1.0, 2.0))}),
    ("clearcoat_scale 0.5 0.5 0", {"clearcoat_transform": Transform(scale=(0.5, 0.5))}),
    ("prjx", {"mapping": Mapping("prjx")}),
    ("prjy", {"mapping": Mapping("prjy")}),
    ("prjz", {"mapping": Mapping("prjz")}),
    ("prj 0 0.6 0.8", {"mapping": Mapping("prj", vector=(0.0, 0.6, 0.8))}),
    ("import", {"mapping": Mapping("import")}),
] + [(f"auto {v}", {"mapping": Mapping("auto", variant=v)}) for v in AUTO_VARIANTS]


@pytest.mark.parametrize("line, expected", VALID, ids=[v[0] for v in VALID])
def test_valid_key(line, expected):
    result = parse_material(line + "\n")
    assert result.diagnostics == ()
    assert result.material == Material(**expected)
    # The canonical writer gives back the same material.
    assert parse_material(format_material(result.material)).material == result.material


def test_every_key_of_both_tables_is_covered():
    keys = {line.split()[0] + (" image" if " image " in line else "") for line, _ in VALID}
    table = {p.key for p in PARAMETERS} | {" ".join(r.key) for r in MAP_ROLES}
    table |= {p + c for p in ("", "n", "clearcoat_") for c in ("rotate", "offset", "scale")}
    table |= {"prjx", "prjy", "prjz", "prj", "auto", "import"}
    assert table <= keys


# -- every key, invalid -----------------------------------------------------

INVALID = [
    ("type metal", 6, "unknown material type 'metal'"),
    ("type", 1, "'type' expects 1 argument"),
    ("dif 0.5 0.5", 1, "'dif' expects 3 arguments (R G B), got 2"),
    ("dif 0.5 0.5 0.5 0.5", 17, "'dif' expects 3 arguments"),
    ("dif 1.2 0 0", 5, "R = 1.2 is outside [0, 1]"),
    ("dif 0 -0.1 0", 7, "G = -0.1 is outside [0, 1]"),
    ("dif 0 0 red", 9, "B must be a decimal number, got 'red'"),
    ("dif 0,5 0 0", 5, "must be a decimal number"),
    ("dif nan 0 0", 5, "must be a decimal number"),
    ("dif inf 0 0", 5, "must be a decimal number"),
    ("dif 1e999 0 0", 5, "is out of range"),
    ("tex png wood", 1, "'tex' must be followed by 'image'"),
    ("tex image any wood", 11, "file type 'any' was removed in OMATS 2.2"),
    ("tex image bmp wood", 11, "unknown file type 'bmp'; expected png or jpg"),
    ("tex image png", 1, "expects FT [FT] FN [FN]"),
    ("tex image png jpg a b c", 23, "expects FT [FT] FN [FN]"),
    ("tex image png any wood", 15, "file type 'any' was removed"),
    ("clearcoat 1.01", 11, "outside [0, 1]"),
    ("clearcoat", 1, "'clearcoat' expects 1 argument (S), got 0"),
    ("clearcoat_bumps tga n", 17, "unknown file type 'tga'"),
    ("clearcoat_roughness -0.5", 21, "outside [0, 1]"),
    ("emission 0 0 2", 14, "B = 2 is outside [0, 1]"),
    ("emission image gif x", 16, "unknown file type 'gif'"),
    ("luminance -1", 11, "is below 0"),
    ("luminance 1 2", 13, "'luminance' expects 1 argument"),
    ("metallic 2", 10, "outside [0, 1]"),
    ("metallic image", 1, "expects FT [FT] FN [FN]"),
    ("bumps png", 1, "expects FT [FT] FN [FN]"),
    ("opacity 0.5", 1, "'opacity' must be followed by 'image'"),
    ("refraction 0.5", 12, "below 1, the smallest value of vacuum"),
    ("refraction glass", 12, "must be a decimal number"),
    ("roughness 1.5", 11, "outside [0, 1]"),
    ("roughness image any r", 17, "file type 'any' was removed"),
    ("sheen -1", 7, "outside [0, 1]"),
    ("sheen_color 1 1", 1, "'sheen_color' expects 3 arguments"),
    ("sheen_roughness 3", 17, "outside [0, 1]"),
    ("shi -5", 5, "is below 0"),
    ("sndabsorb 2 125 0.1", 1, "declares 2 pairs, which need 4 values, but 2 follow"),
    ("sndabsorb 1 125 0.1 250", 21, "declares 1 pairs, which need 2 values, but 3 follow"),
    ("sndabsorb 1 125 -0.1", 17, "absorption coefficient -0.1 is negative"),
    ("sndabsorb 0", 11, "count must be a positive integer"),
    ("sndabsorb x 125 0.1", 11, "count must be a positive integer"),
    ("sndabsorb 1 12.5 0.1", 13, "frequency must be a positive integer"),
    ("sndabsorb", 1, "expects a count N"),
    ("spe 0.5 0.5", 1, "'spe' expects 3 arguments"),
    ("reflection -0.5", 12, "is below 0"),
    ("tra 1.5", 5, "outside [0, 1]"),
    ("rotate 1 0 90", 8, "rotation is about the W axis only"),
    ("rotate 0 0", 1, "'rotate' expects 3 arguments (0 0 A)"),
    ("offset 0.5 0.5 1", 16, "UV has no third axis"),
    ("scale 0 1 0", 1, "a scale of 0 collapses the texture"),
    ("nrotate 0 0 x", 13, "A must be a decimal number"),
    ("noffset 1 2", 1, "'noffset' expects 3 arguments (U V 0)"),
    ("nscale 1 1 1", 12, "UV has no third axis"),
    ("clearcoat_rotate 0 1 5", 20, "rotation is about the W axis only"),
    ("clearcoat_offset a 0 0", 18, "U must be a decimal number"),
    ("clearcoat_scale 1 0 0", 1, "a scale of 0"),
    ("prjx 1", 6, "'prjx' expects 0 arguments, got 1"),
    ("prjy 0 1 0", 6, "'prjy' expects 0 arguments"),
    ("prjz z", 6, "'prjz' expects 0 arguments"),
    ("prj 0 0", 1, "'prj' expects 3 arguments (X Y Z)"),
    ("prj 0 0 0", 1, "must not be the zero vector"),
    ("prj 0 0 -1", 9, "Z = -1 is outside [0, 1]"),
    ("auto xxx", 6, "unknown block-mapping variant 'xxx'"),
    ("auto", 1, "'auto' expects 1 argument (VARIANT)"),
    ("import now", 8, "'import' expects 0 arguments"),
]


@pytest.mark.parametrize("line, col, message", INVALID, ids=[v[0] for v in INVALID])
def test_invalid_key(line, col, message):
    result = parse_material("# leading comment\n" + line + "\n", source="bad.mat")
    assert not result.ok
    [error] = result.errors
    assert message in error.message
    assert (error.source, error.line, error.col) == ("bad.mat", 2, col)
    assert str(error).startswith(f"bad.mat:2:{col}: error: ")


def test_invalid_key_leaves_the_rest_valid():
    result = parse_material("dif 0.5 0.5 0.5\nroughness 7\nmetallic 1\n")
    assert len(result.errors) == 1
    assert result.material == Material(base_color=(0.5, 0.5, 0.5), metallic=1.0)


# -- warnings and decisions where the spec is silent ------------------------


def test_unknown_key_is_a_warning_and_kept_verbatim():
    result = parse_material("dif 1 1 1\nfancy_key  a   b\n")
    assert result.ok
    [warning] = result.warnings
    assert (warning.line, warning.col) == (2, 1) and "unknown key 'fancy_key'" in warning.message
    assert result.material.verbatim == ("fancy_key  a   b",)
    assert format_material(result.material) == "dif 1 1 1\nfancy_key  a   b\n"


def test_ref_is_read_as_refraction_and_written_as_refraction():
    result = parse_material("ref 1.5\n")
    assert result.ok and result.material.refractive_index == 1.5
    assert "deprecated" in result.warnings[0].message
    assert format_material(result.material) == "refraction 1.5\n"


def test_duplicate_key_warns_and_last_wins():
    result = parse_material("dif 1 0 0\nshi 3\ndif 0 1 0\n")
    assert result.ok and result.material.base_color == (0.0, 1.0, 0.0)
    [warning] = result.warnings
    assert warning.line == 3 and "first on line 1" in warning.message


def test_mapping_keys_share_one_slot():
    result = parse_material("prjx\nauto yzz\n")
    assert result.material.mapping == Mapping("auto", variant="yzz")
    assert "the mapping method given again" in result.warnings[0].message


def test_key_and_symbol_case_is_accepted_with_a_warning():
    result = parse_material("DIF 1 1 1\ntype Glass\nTex Image PNG wood\n")
    assert result.ok
    assert result.material == Material(
        material_type="glass", base_color=(1.0, 1.0, 1.0), base_color_map=TextureMap(("png",), ("wood",))
    )
    assert len(result.warnings) == 4


def test_blank_lines_crlf_and_comments():
    text = "\r\n# comment\r\n\r\n   dif 0.5 0.5 0.5   \r\n\t\r\nshi 10\r"
    result = parse_material(text)
    assert result.diagnostics == ()
    assert result.material == Material(base_color=(0.5, 0.5, 0.5), shininess=10.0, verbatim=("# comment",))
    assert parse_material(text.replace("\r\n", "\n")).material == result.material


def test_prj_vector_not_normalised_warns():
    result = parse_material("prj 1 1 0\n")
    assert result.ok and "normalised" in result.warnings[0].message


def test_latin1_and_utf8_files(tmp_path):
    text = "dif 1 1 1\nbeschreibung Möbelstoff grün\n"
    for encoding in ("utf-8", "latin-1", "utf-8-sig"):
        path = tmp_path / f"m_{encoding}.mat"
        path.write_bytes(text.encode(encoding))
        result = load_material(path)
        assert result.ok
        assert result.material.verbatim == ("beschreibung Möbelstoff grün",)


def test_unreadable_file_is_an_error(tmp_path):
    result = load_material(tmp_path / "missing.mat")
    assert not result.ok and "cannot read file" in result.errors[0].message
    with pytest.raises(InputError, match="missing.mat"):
        read_material(tmp_path / "missing.mat")


def test_transform_fallback_rule():
    m = parse_material("rotate 0 0 30\noffset 0.5 0.5 0\nnrotate 0 0 60\nclearcoat_scale 2 2 0\n").material
    assert m.effective_transform("maps") == Transform(rotate=30.0, offset=(0.5, 0.5))
    assert m.effective_transform("normal") == Transform(rotate=60.0, offset=(0.5, 0.5))
    assert m.effective_transform("clearcoat") == Transform(rotate=30.0, offset=(0.5, 0.5), scale=(2.0, 2.0))


def test_value_falls_back_to_spec_defaults():
    m = Material()
    assert m.value("base_color") == (1.0, 1.0, 1.0)
    assert m.value("sheen_roughness") == 0.5
    assert m.value("shininess") == 30.0
    assert m.value("specular_factor") == 1.0
    assert m.value("refractive_index") == 1.0
    assert m.value("metallic") is None  # derived from OMATS1, no predefined value


# -- inline declarations ----------------------------------------------------


def test_pure_inline_equals_file_form():
    inline = "$type common; dif 0.2 0.4 0.6 ;metallic 1;roughness 0.3;auto xzx;"
    result = parse_inline(inline)
    assert result.diagnostics == ()
    assert result.material == parse_material(inline[1:].replace(";", "\n")).material


def test_inline_error_columns():
    result = parse_inline("$dif 1 1 1;roughness 2", source="odb")
    [error] = result.errors
    assert (error.line, error.col) == (1, 22)


def test_material_modifier_overrides_base(tmp_path):
    (tmp_path / "chrome.mat").write_text("dif 0.9 0.9 0.9\nmetallic 1\nroughness 0.1\noffset 0.5 0.5 0\n")
    library = MaterialLibrary([tmp_path / "nowhere", tmp_path])
    result = parse_inline("::egr::basics::Chrome;roughness 0.4;scale 2 2 0", resolve=library)
    assert result.diagnostics == ()
    assert result.material == Material(
        base_color=(0.9, 0.9, 0.9), metallic=1.0, roughness=0.4,
        transform=Transform(offset=(0.5, 0.5), scale=(2.0, 2.0)),
    )


def test_material_modifier_missing_base(tmp_path):
    result = parse_inline("::egr::basics::gold;metallic 1", resolve=MaterialLibrary([tmp_path]))
    assert not result.ok
    assert "cannot load base material '::egr::basics::gold': no file 'gold.mat'" in result.errors[0].message
    result = parse_inline("::egr::basics::gold;metallic 1")
    assert "needs a material library" in result.errors[0].message


# -- round trip property ----------------------------------------------------

unit = st.floats(0.0, 1.0)
real = st.floats(-1e6, 1e6, allow_nan=False)
rgb = st.tuples(unit, unit, unit)
name = st.text(string.ascii_lowercase + string.digits + "_:", min_size=1, max_size=12).filter(
    lambda s: s.lower() not in ("png", "jpg", "any")
)
texture = st.builds(
    TextureMap,
    st.lists(st.sampled_from(["png", "jpg"]), min_size=1, max_size=2).map(tuple),
    st.lists(name, min_size=1, max_size=2).map(tuple),
)
nonzero = real.filter(lambda x: x != 0.0)
transform = st.builds(
    Transform,
    st.none() | real,
    st.none() | st.tuples(real, real),
    st.none() | st.tuples(nonzero, nonzero),
)


def _unit_vector(v):
    length = math.sqrt(sum(x * x for x in v))
    return tuple(x / length for x in v)


mapping = st.one_of(
    st.builds(Mapping, st.sampled_from(["prjx", "prjy", "prjz", "import"])),
    st.builds(lambda v: Mapping("prj", vector=v), st.tuples(unit, unit, unit).filter(lambda v: sum(v) > 0.1)),
    st.builds(lambda v: Mapping("auto", variant=v), st.sampled_from(AUTO_VARIANTS)),
)
known_keys = {p.key for p in PARAMETERS} | {"tex", "emission", "metallic", "roughness", "opacity", "bumps",
                                            "clearcoat_bumps", "ref", "prjx", "prjy", "prjz", "prj", "auto",
                                            "import"} | {p + c for p in ("", "n", "clearcoat_")
                                                         for c in ("rotate", "offset", "scale")}
verbatim_line = st.tuples(
    st.text(string.ascii_lowercase + "_", min_size=1, max_size=10).filter(lambda k: k not in known_keys),
    st.text(string.ascii_letters + string.digits + " .", max_size=15),
).map(lambda kv: (kv[0] + " " + kv[1]).strip())

materials = st.builds(
    Material,
    material_type=st.none() | st.sampled_from(["common", "glass", "illuminant"]),
    base_color=st.none() | rgb,
    clearcoat=st.none() | unit,
    clearcoat_roughness=st.none() | unit,
    emissive_color=st.none() | rgb,
    luminance=st.none() | st.floats(0.0, 1e6),
    metallic=st.none() | unit,
    refractive_index=st.none() | st.floats(1.0, 4.0),
    roughness=st.none() | unit,
    sheen=st.none() | unit,
    sheen_color=st.none() | rgb,
    sheen_roughness=st.none() | unit,
    shininess=st.none() | st.floats(0.0, 1e4),
    sound_absorption=st.none() | st.lists(st.tuples(st.integers(1, 20000), st.floats(0.0, 2.0)), min_size=1, max_size=8).map(tuple),
    specular_color=st.none() | rgb,
    specular_factor=st.none() | st.floats(0.0, 10.0),
    transparency=st.none() | unit,
    base_color_map=st.none() | texture,
    clearcoat_normal_map=st.none() | texture,
    emissive_color_map=st.none() | texture,
    metallic_map=st.none() | texture,
    normal_map=st.none() | texture,
    opacity_map=st.none() | texture,
    roughness_map=st.none() | texture,
    mapping=st.none() | mapping,
    transform=transform,
    normal_transform=transform,
    clearcoat_transform=transform,
    verbatim=st.lists(verbatim_line, max_size=3).map(tuple),
)


def _assert_close(a, b, path="material"):
    """Equal up to the writer's rounding: 1e-4, or a relative 1e-4 above 1."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            _assert_close(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_close(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert abs(a - b) <= 1e-4 * max(1.0, abs(b)), f"{path}: {a} != {b}"
    else:
        assert a == b, path


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(materials)
def test_round_trip_file_and_inline(m):
    text = format_material(m)
    result = parse_material(text)
    assert result.ok, result.errors
    _assert_close(result.material, m)
    assert format_material(result.material) == text  # a second round changes nothing
    assert [w for w in result.warnings if "unknown key" not in w.message and "normalised" not in w.message] == []
    inline = parse_inline(format_inline(m))
    assert inline.ok
    _assert_close(inline.material, m)


def test_write_material_is_atomic_and_validates(tmp_path):
    path = tmp_path / "out.mat"
    path.write_text("precious\n")
    with pytest.raises(ValueError, match="outside"):
        write_material(path, Material(roughness=2.0))
    assert path.read_text() == "precious\n"  # untouched on failure
    assert list(tmp_path.iterdir()) == [path]  # no temporary left behind
    write_material(path, Material(roughness=0.25))
    assert read_material(path) == Material(roughness=0.25)


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.mat")), ids=lambda p: p.name)
def test_bundled_examples_are_valid_and_canonical(path):
    result = load_material(path)
    assert result.diagnostics == ()
    assert parse_material(format_material(result.material)).material == result.material


def test_every_key_example_sets_every_field():
    m = read_material(EXAMPLES / "every_key.mat")
    unset = [f for f in Material.__dataclass_fields__ if getattr(m, f) in (None, Transform())]
    assert unset == ["verbatim"] or unset == []


# -- fuzzing: nothing raises, whatever the input ---------------------------

alphabet = st.sampled_from(list(" \t\r\n;$#:.-+e0123456789") + ["dif", "tex", "image", "png", "any", "auto",
                                                                  "sndabsorb", "prj", "rotate", "ref", "\x00", "ü"])


@settings(max_examples=400, deadline=None)
@given(st.lists(alphabet, max_size=40).map("".join) | st.text(max_size=80))
def test_fuzz_parser_never_raises(text):
    for result in (parse_material(text), parse_inline(text, resolve=MaterialLibrary([]))):
        assert all(d.line >= 1 and d.col >= 1 for d in result.diagnostics)
        if result.ok:  # whatever parsed cleanly writes back to the same material
            assert parse_material(format_material(result.material)).material == result.material


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_bytes_never_raise(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("fuzz") / "f.mat"
    path.write_bytes(data)
    load_material(path)


# -- hostile input: a .mat file is text --------------------------------------


def _load(tmp_path, data: bytes, name="f.mat"):
    path = tmp_path / name
    path.write_bytes(data)
    return load_material(path)


def test_random_bytes_are_errors_with_line_and_column(tmp_path):
    result = _load(tmp_path, random.Random(9).randbytes(4000))
    assert not result.ok
    assert all(d.severity == "error" for d in result.diagnostics)
    first = result.errors[0]
    assert "control character" in first.message or "NUL byte" in first.message
    assert len({(d.line, d.col) for d in result.errors}) > 1  # located, not all at 1:1


def test_png_renamed_to_mat_is_an_error(tmp_path):
    from PIL import Image

    Image.new("RGB", (4, 4), (200, 10, 10)).save(tmp_path / "red.png")
    result = _load(tmp_path, (tmp_path / "red.png").read_bytes(), "red.mat")
    [error] = result.diagnostics
    assert error.severity == "error" and (error.line, error.col) == (1, 1)
    assert "this is a PNG image, not a material definition" in error.message


@pytest.mark.parametrize("encoding", ["utf-16", "utf-16-le", "utf-16-be", "utf-32"])
def test_utf16_file_is_an_error_asking_for_utf8(tmp_path, encoding):
    result = _load(tmp_path, "dif 1 1 1\nroughness 0.5\n".encode(encoding))
    [error] = result.diagnostics
    assert error.severity == "error" and (error.line, error.col) == (1, 1)
    assert "UTF-" + encoding[4:6] in error.message and "must be UTF-8" in error.message


def test_nul_and_control_characters_are_errors_at_their_column(tmp_path):
    result = _load(tmp_path, b"dif 1 1 1\nshi 3\x00\nroughness\x1b 0.5\n\tmetallic\t1\n")
    assert [(d.line, d.col) for d in result.diagnostics] == [(2, 6), (3, 10)]
    assert "NUL byte" in result.diagnostics[0].message
    assert "control character U+001B" in result.diagnostics[1].message
    assert result.material == Material(base_color=(1.0, 1.0, 1.0), metallic=1.0)  # tab is fine


def test_control_characters_in_inline_declarations():
    [error] = parse_inline("$dif 1 1 1;shi 3\x07").diagnostics
    assert (error.line, error.col) == (1, 17) and "U+0007" in error.message


@pytest.mark.parametrize(
    "line, col, word",
    [("%%garbage 1 2", 1, "%%garbage"), ("  12.5 3", 3, "12.5"), ("{", 1, "{"), ("dif-x 1", 1, "dif-x"), ("größe 3", 1, "größe")],
)
def test_a_line_that_is_not_key_values_is_an_error(line, col, word):
    result = parse_material("dif 1 1 1\n" + line + "\n", source="m.mat")
    [error] = result.diagnostics
    assert (error.severity, error.line, error.col) == ("error", 2, col)
    assert f"expected a key (letters, digits and '_') followed by its values, got '{word}'" in error.message


def test_real_latin1_text_still_reads_but_windows_1252_is_flagged(tmp_path):
    assert _load(tmp_path, "dif 1 1 1\n# Möbelstoff grün, 5 µm\n".encode("latin-1")).ok
    [error] = _load(tmp_path, "dif 1 1 1\n# price 5 \u20ac\n".encode("cp1252")).diagnostics
    assert (error.line, error.col) == (2, 11) and "Windows-1252" in error.message


# -- hostile input: a huge file ------------------------------------------------


def test_repeated_diagnostics_are_listed_a_few_times_then_counted():
    text = "dif 1 1 1\n" * 1000 + "".join(f"vendor_{i} 1\n" for i in range(100)) + "roughness 2\n" * 50
    result = parse_material(text, source="big.mat")
    shown = result.diagnostics[:-1]
    assert len(shown) == 3 * SHOWN_PER_KIND
    summary = result.diagnostics[-1]
    assert summary.severity == "error"  # errors were left out too
    assert summary.message.startswith(f"{50 - SHOWN_PER_KIND} more errors and {999 + 100 - 2 * SHOWN_PER_KIND} more warnings not shown")
    assert (summary.line, summary.col) == (2 + SHOWN_PER_KIND, 1)  # the first one left out
    assert parse_material("dif 1 1 1\n" * (SHOWN_PER_KIND + 1)).diagnostics[-1].severity == "warning"


def test_no_summary_when_nothing_is_left_out():
    result = parse_material("dif 1 1 1\n" * (SHOWN_PER_KIND + 1))
    assert len(result.diagnostics) == SHOWN_PER_KIND
    assert not any("not shown" in d.message for d in result.diagnostics)


def test_parse_time_is_linear_in_file_size():
    lines = ["dif 0.5 0.5 0.5", "Shi 30", "vendor_key 1 2 3", "roughness 2", "tex image png wood", "# comment"]
    small = "\n".join(lines * 2000)
    big = "\n".join(lines * 20000)

    def seconds(text):
        start = time.perf_counter()
        parse_material(text)
        return time.perf_counter() - start

    t_small = min(seconds(small) for _ in range(3))
    t_big = seconds(big)
    # 10 times the text: about 10 times the time; quadratic would be 100 times.
    assert t_big < 30 * t_small, (t_small, t_big)


# -- numbers are written short ------------------------------------------------


def test_numbers_are_written_with_few_digits():
    m = Material(
        base_color=(0.7182276571792967, 0.9999999999999999, 9.999999999999557e-05),
        roughness=0.123456,
        luminance=3000.123456,
        shininess=123.456789,
        refractive_index=1.4500000000000002,
        transform=Transform(rotate=-0.0, offset=(-1e-7, 2.5), scale=(1e-6, 1e6)),
    )
    assert format_material(m).splitlines() == [
        "dif 0.7182 1 0.0001",
        "luminance 3000.1",
        "refraction 1.45",
        "roughness 0.1235",
        "shi 123.46",
        "rotate 0 0 0",
        "offset 0 2.5 0",
        "scale 0.000001 1000000 0",  # a tiny scale stays non-zero: 0 is invalid
    ]


@given(st.floats(0.0, 1.0) | st.floats(-1e7, 1e7))
def test_a_written_number_has_no_exponent_and_keeps_1e4(x):
    text = _fmt(x)
    assert "e" not in text.lower()
    assert abs(float(text) - x) <= 1e-4 * max(1.0, abs(x))
    assert len(text.split(".")[-1]) <= 4 if "." in text else True


# -- textures -------------------------------------------------------------------


def test_missing_texture_is_a_warning_at_its_key(tmp_path):
    # Issue 21: an image not found may be in a library not at hand; an error only when strict.
    (tmp_path / "rough.jpg").write_bytes(b"")
    (tmp_path / "m.mat").write_text("dif 1 1 1\n  bumps png nowhere\nroughness image jpg ::pkg::Rough\ntex image png jpg ::p::gone\n")
    result = load_material(tmp_path / "m.mat")
    assert result.ok and [str(d) for d in result.diagnostics] == [
        f"{tmp_path / 'm.mat'}:2:3: warning: texture image nowhere.png not found beside the material",
        f"{tmp_path / 'm.mat'}:4:1: warning: texture image ::p::gone (gone.png or gone.jpg) not found in p/ under a "
        "library root (none given: --library DIR) or beside the material",
    ]
    assert [d.severity for d in load_material(tmp_path / "m.mat", strict_images=True).diagnostics] == ["error", "error"]
    assert find_texture(tmp_path, "::pkg::Rough", ("jpg",)) == tmp_path / "rough.jpg"  # its own series: beside it
    assert load_material(tmp_path / "m.mat", textures=False).diagnostics == ()


def test_render_resolver_reports_a_missing_texture_at_its_key(tmp_path):
    from omats_fit.render.scene_material import image_resolver

    (tmp_path / "m.mat").write_text("dif 1 1 1\n\nopacity image png jpg alpha\n")
    with pytest.raises(InputError) as exc:
        image_resolver(tmp_path / "m.mat")("alpha", ("png", "jpg"))
    assert str(exc.value) == f"{tmp_path / 'm.mat'}:3:1: error: texture image alpha.png or alpha.jpg not found beside the material"


# Image kinds of spec 2.4: grayscale maps are one channel, normal maps RGB.
_MAP_MODES = {"metallic_map": "L", "roughness_map": "L", "opacity_map": "L", "normal_map": "RGB", "clearcoat_normal_map": "RGB"}


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.mat")), ids=lambda p: p.name)
def test_bundled_example_textures_are_shipped(path):
    from PIL import Image

    result = load_material(path)
    assert result.errors == []
    for role, texture_map in result.material.maps().items():
        image_path = find_texture(path.parent, texture_map.file_names[0], texture_map.file_types)
        assert image_path is not None, f"{path.name}: {role} {texture_map.file_names[0]} is not shipped"
        with Image.open(image_path) as image:
            assert image.format == {"png": "PNG", "jpg": "JPEG"}[image_path.suffix[1:]]
            w, h = image.size
            assert w == h and w & (w - 1) == 0 and w <= 256  # small, a power of two (spec 2.2)
            assert image.mode == _MAP_MODES.get(role, image.mode) and image.mode in ("L", "RGB", "RGBA")
