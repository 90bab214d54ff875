"""capture.toml and photos: what is accepted, and a clear error for the rest."""

from __future__ import annotations

import re
import textwrap

import numpy as np
import pytest
from PIL import Image

from omats_fit import InputError
from omats_fit.capture.capture_file import load_capture
from omats_fit.capture.photos import read_photo, resample, write_image

RIG = """
[sample]
shape = "sphere"
radius = 1.0

[camera]
position = [0.0, -4.0, 0.0]
fov = 30.0

[[light]]
type = "point"
position = [3.0, -3.0, 3.0]
intensity = [20.0, 20.0, 20.0]
"""


def _capture(tmp_path, extra="", photo="front.exr", rig=RIG):
    (tmp_path / "capture.toml").write_text(textwrap.dedent(rig) + textwrap.dedent(extra) + (f'\n[[photo]]\nfile = "{photo}"\n' if photo else ""))
    return tmp_path


def _exr(path, rgb):
    write_image(path, np.asarray(rgb, np.float32))


def test_valid_capture_with_every_light_type(tmp_path):
    _exr(tmp_path / "front.exr", np.full((8, 8, 3), 0.5))
    _exr(tmp_path / "studio.exr", np.full((4, 8, 3), 1.0))
    extra = """
    [[light]]
    type = "directional"
    direction = [0.0, 1.0, -1.0]
    irradiance = [3.0, 3.0, 3.0]
    [[light]]
    type = "spot"
    position = [1.0, -2.0, 1.0]
    target = [0.0, 0.0, 0.0]
    intensity = [5.0, 5.0, 5.0]
    [[light]]
    type = "area"
    position = [0.0, -3.0, 3.0]
    target = [0.0, 0.0, 0.0]
    radiance = [2.0, 2.0, 2.0]
    [[light]]
    type = "envmap"
    file = "studio.exr"
    scale = 0.5
    [[light]]
    type = "constant"
    radiance = [0.1, 0.1, 0.1]
    """
    capture = load_capture(_capture(tmp_path, extra))
    assert [light.type for light in capture.lights] == ["point", "directional", "spot", "area", "envmap", "constant"]
    assert capture.photos[0].file == tmp_path / "front.exr"
    assert capture.photos[0].camera.fov == 30.0


def test_per_photo_camera_and_lights(tmp_path):
    _exr(tmp_path / "a.exr", np.ones((8, 8, 3)))
    text = RIG + """
[[photo]]
file = "a.exr"
exposure = "fit"
[photo.camera]
position = [4.0, 0.0, 0.0]
[[photo.light]]
type = "directional"
direction = [-1.0, 0.0, 0.0]
irradiance = [1.0, 1.0, 1.0]
"""
    (tmp_path / "capture.toml").write_text(text)
    photo = load_capture(tmp_path).photos[0]
    assert photo.camera.position == (4.0, 0.0, 0.0) and photo.camera.fov == 30.0  # merged onto the rig's
    assert [light.type for light in photo.lights] == ["directional"] and photo.exposure == "fit"


@pytest.mark.parametrize(
    "extra, message, marker",
    [
        ("[extra]\nx = 1\n", "top level: unknown key 'extra'", "[extra]"),
        ('\n[[light]]\ntype = "point"\nposition = [0, 0, 1]\nintensity = [1, 1]\n', "'intensity' must be a list of 3 numbers", "intensity = [1, 1]"),
        ('\n[[light]]\ntype = "laser"\n', "'type' must be one of point, spot", 'type = "laser"'),
        ('\n[[light]]\ntype = "point"\nposition = [0, 0, 1]\n', "[[light]] #2: missing required key 'intensity'", "[[light]]"),
        ('\n[[light]]\ntype = "point"\nposition = [0, 0, 1]\nintensity = [1, 1, 1]\ncolour = 2\n', "unknown key 'colour'", "colour"),
    ],
)
def test_bad_capture_keys(tmp_path, extra, message, marker):
    _exr(tmp_path / "front.exr", np.ones((8, 8, 3)))
    with pytest.raises(InputError) as exc:
        load_capture(_capture(tmp_path, extra))
    [d] = exc.value.diagnostics
    assert message in d.message
    lines = (tmp_path / "capture.toml").read_text().splitlines()
    expected = max(i for i, text in enumerate(lines, 1) if marker in text)  # the last one: the bad table's
    assert d.source.endswith("capture.toml") and d.line == expected


def test_unknown_camera_key_names_file_line_and_key(tmp_path):
    rig = RIG.replace("fov = 30.0", "fov = 30.0\nfvo = 12")
    with pytest.raises(InputError, match=r"capture.toml:9:1: error: \[camera\]: unknown key 'fvo'"):
        load_capture(_capture(tmp_path, rig=rig, photo=None))


def test_missing_capture_toml(tmp_path):
    with pytest.raises(InputError, match="no capture.toml in this directory"):
        load_capture(tmp_path)


def test_missing_photo_file(tmp_path):
    with pytest.raises(InputError, match=r"\[\[photo\]\] #1: file 'front.exr' not found"):
        load_capture(_capture(tmp_path))
    # Rendering a capture anew does not need the photos.
    assert load_capture(tmp_path, photos_must_exist=False).photos[0].file.name == "front.exr"


def test_invalid_toml_is_located(tmp_path):
    (tmp_path / "capture.toml").write_text("[sample]\nshape = \n")
    with pytest.raises(InputError, match=r"capture.toml:2:\d+: error: invalid TOML"):
        load_capture(tmp_path)


def test_a_capture_may_have_no_light(tmp_path):
    # An Illuminant sample needs none; the fit decides what that means.
    _exr(tmp_path / "front.exr", np.ones((8, 8, 3)))
    rig = RIG.split("[[light]]")[0]
    capture = load_capture(_capture(tmp_path, rig=rig))
    assert capture.lights == () and capture.photos[0].lights == ()


# -- photos -----------------------------------------------------------------


def test_png_is_linearised_and_clipped_channels_are_marked_not_dropped(tmp_path):
    data = np.zeros((4, 4, 3), np.uint8)
    data[..., :] = 128
    data[0, 0] = (255, 10, 10)
    data[0, 1] = (253, 252, 0)  # 253 / 255 >= 0.99: clipped too
    Image.fromarray(data).save(tmp_path / "p.png")
    photo = read_photo(tmp_path / "p.png")
    assert photo.rgb[1, 1, 0] == pytest.approx(0.21586, abs=1e-4)  # sRGB 128/255 decoded
    assert photo.weight.min() == 1  # clipped pixels are data: "at least this"
    assert photo.clipped.shape == (4, 4, 3) and photo.clipped.dtype == bool
    assert np.argwhere(photo.clipped).tolist() == [[0, 0, 0], [0, 1, 0]]
    assert photo.floor == pytest.approx((1 / 255) / 12.92)  # sRGB 1/255 decoded: "0 means at most this"


def test_16_bit_linear_png(tmp_path):
    data = np.full((4, 4, 3), 32768, np.uint16)
    Image.fromarray(data[..., 0]).save(tmp_path / "g16.png")  # 16-bit grey
    photo = read_photo(tmp_path / "g16.png", encoding="linear")
    assert photo.rgb.shape == (4, 4, 3)
    assert photo.rgb[0, 0, 0] == pytest.approx(32768 / 65535, abs=1e-5)


def test_exif_orientation_is_applied(tmp_path):
    data = np.zeros((2, 4, 3), np.uint8)
    data[0, 0] = 200  # bright top-left pixel
    image = Image.fromarray(data)
    exif = image.getexif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise for display
    image.save(tmp_path / "r.jpg", exif=exif, quality=100)
    photo = read_photo(tmp_path / "r.jpg")
    assert photo.rgb.shape[:2] == (4, 2)
    assert np.unravel_index(np.argmax(photo.rgb[..., 0]), (4, 2)) == (0, 1)  # now top-right


def test_all_black_photo(tmp_path):
    _exr(tmp_path / "b.exr", np.zeros((4, 4, 3)))
    with pytest.raises(InputError, match="b.exr:1:1: error: image is all black"):
        read_photo(tmp_path / "b.exr")


def test_nan_pixels_in_exr(tmp_path):
    rgb = np.ones((4, 4, 3), np.float32)
    rgb[1, 2, 0] = np.nan
    _exr(tmp_path / "n.exr", rgb)
    with pytest.raises(InputError, match="1 pixels are NaN or infinite"):
        read_photo(tmp_path / "n.exr")


def test_cmyk_jpeg_is_refused(tmp_path):
    Image.new("CMYK", (8, 8), (10, 20, 30, 0)).save(tmp_path / "c.jpg")
    with pytest.raises(InputError, match="CMYK JPEG"):
        read_photo(tmp_path / "c.jpg")


def test_arithmetic_coded_jpeg_is_refused(tmp_path):
    Image.new("RGB", (8, 8), (100, 50, 25)).save(tmp_path / "h.jpg")
    assert read_photo(tmp_path / "h.jpg").rgb.shape == (8, 8, 3)  # Huffman (SOF0): fine
    data = bytearray((tmp_path / "h.jpg").read_bytes())
    sof = data.index(b"\xff\xc0")
    data[sof + 1] = 0xC9  # the same frame, declared arithmetic-coded (SOF9)
    (tmp_path / "a.jpg").write_bytes(bytes(data))
    with pytest.raises(InputError, match="arithmetic-coded JPEG"):
        read_photo(tmp_path / "a.jpg")


def test_animated_png_is_refused(tmp_path):
    frames = [Image.new("RGB", (8, 8), (v, v, v)) for v in (50, 150)]
    frames[0].save(tmp_path / "a.png", save_all=True, append_images=frames[1:])
    with pytest.raises(InputError, match="animated PNG"):
        read_photo(tmp_path / "a.png")


def test_not_an_image(tmp_path):
    (tmp_path / "x.png").write_text("hello")
    with pytest.raises(InputError, match="x.png:1:1: error: cannot read image"):
        read_photo(tmp_path / "x.png")


def test_resample_keeps_mean_and_drops_partial_weight():
    from omats_fit.capture.photos import PhotoImage

    rgb = np.random.default_rng(0).random((64, 64, 3)).astype(np.float32)
    weight = np.ones((64, 64), np.float32)
    weight[0, 0] = 0
    small = resample(PhotoImage(rgb, weight), 16, 16)
    assert small.rgb.shape == (16, 16, 3)
    assert small.rgb.mean() == pytest.approx(rgb.mean(), abs=2e-3)
    assert small.weight[0, 0] == 0 and small.weight[8, 8] == 1


@pytest.mark.parametrize(
    "change, message",
    [
        (('[camera]', '[camera]\nup = [1.0, 0.0, 0.0]'), None),  # fine: up is not parallel
        (("fov = 30.0", "fov = 30.0\nup = [0.0, -1.0, 0.0]"), "'up' must not be parallel to the viewing direction"),
        (('shape = "sphere"', 'shape = "mesh"\nfile = "sample.stl"'), "a mesh sample must be an .obj or .ply file"),
        (('radius = 1.0', 'radius = "big"'), "'radius' must be a number, got 'big'"),
    ],
)
def test_bad_geometry(tmp_path, change, message):
    _exr(tmp_path / "front.exr", np.ones((8, 8, 3)))
    rig = RIG.replace(*change)
    if message is None:
        assert load_capture(_capture(tmp_path, rig=rig)).camera.up == (1.0, 0.0, 0.0)
        return
    with pytest.raises(InputError, match=re.escape(message)):
        load_capture(_capture(tmp_path, rig=rig))


def test_bad_photo_keys(tmp_path):
    _exr(tmp_path / "front.exr", np.ones((8, 8, 3)))
    (tmp_path / "dir.exr").mkdir()
    cases = [
        ('encoding = "raw"', "'encoding' must be one of srgb, linear, got 'raw'"),
        ('exposure = "auto"', "'exposure' must be a number (EV) or \"fit\""),
    ]
    for extra, message in cases:
        (tmp_path / "capture.toml").write_text(RIG + f'\n[[photo]]\nfile = "front.exr"\n{extra}\n')
        with pytest.raises(InputError, match=re.escape(message)):
            load_capture(tmp_path)
    (tmp_path / "capture.toml").write_text(RIG + '\n[[photo]]\nfile = "dir.exr"\n')
    with pytest.raises(InputError, match="'dir.exr' is a directory, not a file"):
        load_capture(tmp_path)
    (tmp_path / "capture.toml").write_text(
        RIG + '\n[[light]]\ntype = "envmap"\nfile = "front.exr"\nto_world = [["a", 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n'
    )
    with pytest.raises(InputError, match="'to_world' must be a 4x4 matrix"):
        load_capture(tmp_path)


# -- issue 9: corrupt files, odd capture.toml values, clearer messages -------


def _random_photo(path, size=64):
    data = (np.random.default_rng(1).random((size, size, 3)) * 255).astype(np.uint8)
    if path.suffix == ".exr":
        _exr(path, data / 255.0)
    else:
        Image.fromarray(data).save(path)


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _bad_marker(path):  # a restart marker in the middle of the scan: libjpeg notices
    data = bytearray(path.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 2] = b"\xff\xd5"
    path.write_bytes(bytes(data))


def _bad_filter(path):  # garbage in a PNG's compressed rows
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = np.random.default_rng(2).integers(0, 256, 64, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    "name, damage",
    [("t.jpg", _truncate), ("t.png", _truncate), ("t.exr", _truncate), ("m.jpg", _bad_marker), ("f.png", _bad_filter)],
)
def test_truncated_or_corrupt_photo_is_refused_quietly(tmp_path, capfd, name, damage):
    path = tmp_path / name
    _random_photo(path)
    damage(path)
    with pytest.raises(InputError, match=re.escape(f"{path}:1:1: error: cannot decode image")) as exc:
        read_photo(path)
    assert "\n" not in str(exc.value)  # one line, not libpng's three
    assert capfd.readouterr().err == ""  # nothing of libpng's or libjpeg's own on the terminal


def test_utf8_byte_order_mark_is_accepted(tmp_path):
    _exr(tmp_path / "front.exr", np.ones((8, 8, 3)))
    _capture(tmp_path)
    text = (tmp_path / "capture.toml").read_bytes()
    (tmp_path / "capture.toml").write_bytes(b"\xef\xbb\xbf" + text)
    assert load_capture(tmp_path).sample.radius == 1.0


def test_text_that_is_not_utf8_is_located(tmp_path):
    (tmp_path / "capture.toml").write_bytes(b'[sample]\nshape = "sph\xe9re"\n')
    with pytest.raises(InputError, match=r"capture.toml:2:13: error: not UTF-8 text: byte 0xe9"):
        load_capture(tmp_path)


def _line_of(tmp_path, marker):
    lines = (tmp_path / "capture.toml").read_text().splitlines()
    return max(i for i, text in enumerate(lines, 1) if marker in text)


def _refusal(tmp_path, rig_change, extra):
    """The one diagnostic of the capture of one photo in :data:`RIG` with
    ``rig_change`` (old, new) and ``extra`` lines in its [[photo]]."""
    _exr(tmp_path / "front.exr", np.ones((8, 8, 3)))
    rig = RIG.replace(*rig_change) if rig_change else RIG
    (tmp_path / "capture.toml").write_text(rig + f'\n[[photo]]\nfile = "front.exr"\n{extra}')
    with pytest.raises(InputError) as exc:
        load_capture(tmp_path)
    [d] = exc.value.diagnostics
    return d


@pytest.mark.parametrize(
    "rig_change, extra, message, marker",
    [
        (None, "exposure = 200\n", "[[photo]] #1: 'exposure' must be within +-64 EV, got 200", "exposure"),
        (None, "exposure = 5000\n", "'exposure' must be within +-64 EV, got 5000", "exposure"),
        (None, "exposure = -1e400\n", "'exposure' must be a number (EV)", "exposure"),
        (("[20.0, 20.0, 20.0]", "[1e300, 1e300, 1e300]"), "", "[[light]] #1: 'intensity' must have components of at most 1e+12", "intensity"),
        (("fov = 30.0", "fov = 30.0\nwidth = 0"), "", "[camera]: 'width' must be a positive integer, got 0", "width"),
        (("fov = 30.0", "fov = 30.0\nheight = 16385"), "", "[camera]: 'height' must be at most 16384, got 16385", "height"),
        (("fov = 30.0", "fov = 1e-9"), "", "[camera]: 'fov' must be at least 0.01", "fov"),
        (("radius = 1.0", "radius = 1e-300"), "", "[sample]: 'radius' must be at least 1e-06", "radius"),
        (("[0.0, -4.0, 0.0]", "[0.0, -1e300, 0.0]"), "", "[camera]: 'position' must have components of at most 1e+06", "position = [0.0, -1e300"),
    ],
)
def test_out_of_range_values_name_the_file_and_line(tmp_path, rig_change, extra, message, marker):
    d = _refusal(tmp_path, rig_change, extra)
    assert message in d.message
    assert d.source == str(tmp_path / "capture.toml") and d.line == _line_of(tmp_path, marker)


SPOT = '\n[[light]]\ntype = "spot"\nposition = [1.0, -2.0, 1.0]\nintensity = [5.0, 5.0, 5.0]\n'


@pytest.mark.parametrize(
    "angles, message, marker",
    [
        ("cutoff_angle = 0.0\n", "'cutoff_angle' must be positive", "cutoff_angle"),
        ("cutoff_angle = 120.0\n", "'cutoff_angle' must be at most 90", "cutoff_angle"),
        ("cutoff_angle = 30.0\nbeam_width = 40.0\n", "'beam_width' (40) must not exceed 'cutoff_angle' (30)", "beam_width"),
        ("beam_width = -1.0\n", "'beam_width' must be positive", "beam_width"),
        ("beam_width = 25.0\n", "'beam_width' (25) must not exceed 'cutoff_angle' (20)", "beam_width"),  # the default cutoff
    ],
)
def test_spot_light_angles(tmp_path, angles, message, marker):
    _exr(tmp_path / "front.exr", np.ones((8, 8, 3)))
    with pytest.raises(InputError) as exc:
        load_capture(_capture(tmp_path, SPOT + angles))
    [d] = exc.value.diagnostics
    assert d.message.startswith("[[light]] #2: ") and message in d.message
    assert d.line == _line_of(tmp_path, marker)


def test_spot_light_beam_defaults_within_its_cutoff(tmp_path):
    _exr(tmp_path / "front.exr", np.ones((8, 8, 3)))
    spot = load_capture(_capture(tmp_path, SPOT + "cutoff_angle = 10.0\n")).lights[1]
    assert (spot.cutoff_angle, spot.beam_width) == (10.0, 7.5)  # Mitsuba's default: 3/4 of the cutoff
    spot = load_capture(_capture(tmp_path, SPOT + "cutoff_angle = 90.0\nbeam_width = 90.0\n")).lights[1]
    assert (spot.cutoff_angle, spot.beam_width) == (90.0, 90.0)


@pytest.mark.parametrize(
    "rig_change, extra, message, marker",
    [
        (("[0.0, -4.0, 0.0]", "[0.0, -0.5, 0.2]"), "", "[camera]: the camera at (0, -0.5, 0.2) is inside the sample", "position = [0.0, -0.5"),
        (("fov = 30.0", "fov = 30.0\ntarget = [0.0, -8.0, 0.0]"), "", "[camera]: the camera at (0, -4, 0) looking at (0, -8, 0) cannot see the sample", "target"),
        (("fov = 30.0", "fov = 30.0\ntarget = [3.0, -3.0, 0.0]"), "", "cannot see the sample", "target"),  # 45 degrees off, fov 30
        (("[3.0, -3.0, 3.0]", "[0.1, 0.2, -0.3]"), "", "[[light]] #1: the point light at (0.1, 0.2, -0.3) is inside the sample", "position = [0.1"),
        (None, "[photo.camera]\nposition = [0.0, 8.0, 0.0]\ntarget = [0.0, 16.0, 0.0]\n", "[[photo]] #1 [photo.camera]: the camera at (0, 8, 0)", "target = [0.0, 16.0"),
        (None, '[[photo.light]]\ntype = "spot"\nposition = [0.0, 0.0, 0.5]\nintensity = [1.0, 1.0, 1.0]\n', "[[photo]] #1 [[photo.light]] #1: the spot light at (0, 0, 0.5) is inside", "position = [0.0, 0.0, 0.5]"),
    ],
)
def test_cameras_and_lights_must_be_outside_and_see_the_sample(tmp_path, rig_change, extra, message, marker):
    d = _refusal(tmp_path, rig_change, extra)
    assert message in d.message
    assert d.line == _line_of(tmp_path, marker)


@pytest.mark.parametrize(
    "camera",
    [
        "position = [0.0, -4.0, 0.0]\ntarget = [1.3, 0.0, 0.0]",  # the sphere at the image's left edge (fov 30)
        "position = [0.0, -3.0, 0.0]\ntarget = [0.0, 0.0, 2.5]\nfov = 60.0\nfov_axis = \"y\"",
        "type = \"orthographic\"\nposition = [1.9, -4.0, 0.0]\nhalf_width = 1.0",
        "position = [0.0, 0.0, 5.0]\nup = [0.0, 1.0, 0.0]",  # from above
    ],
)
def test_a_camera_that_sees_the_sample_in_part_is_fine(tmp_path, camera):
    _exr(tmp_path / "front.exr", np.ones((8, 8, 3)))
    rig = RIG.replace("position = [0.0, -4.0, 0.0]\nfov = 30.0", camera)
    assert load_capture(_capture(tmp_path, rig=rig)).photos[0].camera.position


def test_orthographic_camera_beside_the_sample(tmp_path):
    _exr(tmp_path / "front.exr", np.ones((8, 8, 3)))
    rig = RIG.replace("position = [0.0, -4.0, 0.0]\nfov = 30.0", 'type = "orthographic"\nposition = [2.1, -4.0, 0.0]\ntarget = [2.1, 0.0, 0.0]\nhalf_width = 1.0')
    with pytest.raises(InputError, match=r"\[camera\]: .* cannot see the sample"):
        load_capture(_capture(tmp_path, rig=rig))


def test_a_camera_beside_a_sample_above_its_image_is_refused_once_the_size_is_known(tmp_path):
    # Seen along x the frustum is 30 degrees wide; its height depends on the
    # image's aspect ratio, so a sample above a wide image is refused only
    # once width and height are given.
    _exr(tmp_path / "front.exr", np.ones((8, 8, 3)))
    rig = RIG.replace("fov = 30.0", "fov = 30.0\ntarget = [0.0, 0.0, -2.0]")
    assert load_capture(_capture(tmp_path, rig=rig))
    with pytest.raises(InputError, match="cannot see the sample"):
        load_capture(_capture(tmp_path, rig=rig.replace("fov = 30.0", "fov = 30.0\nwidth = 400\nheight = 100")))


def test_a_tiny_photo_or_resolution_says_so(tmp_path, variant):
    from omats_fit.capture.targets import photo_targets

    Image.fromarray(np.full((1, 1, 3), 128, np.uint8)).save(tmp_path / "p.png")
    capture = load_capture(_capture(tmp_path, photo="p.png"))
    with pytest.raises(InputError, match=r"p.png:1:1: error: photo is too small: 1 x 1 px, fitted at 1 x 1; need at least 8 px"):
        photo_targets(capture)
    Image.fromarray(np.full((64, 64, 3), 128, np.uint8)).save(tmp_path / "p.png")
    with pytest.raises(InputError, match="photo is too small: 64 x 64 px, fitted at 4 x 4"):
        photo_targets(capture, resolution=4)
    assert photo_targets(capture, resolution=8)[0].view.camera.width == 8


def test_an_all_zero_mask_says_it_excludes_every_pixel(tmp_path, variant):
    from omats_fit.capture.targets import photo_targets

    Image.fromarray(np.full((32, 32, 3), 128, np.uint8)).save(tmp_path / "p.png")
    Image.fromarray(np.zeros((32, 32), np.uint8)).save(tmp_path / "m.png")
    (tmp_path / "capture.toml").write_text(RIG + '\n[[photo]]\nfile = "p.png"\nmask = "m.png"\n')
    with pytest.raises(InputError, match=r"m.png:1:1: error: the mask excludes every pixel"):
        photo_targets(load_capture(tmp_path))
    corner = np.zeros((32, 32), np.uint8)
    corner[:2, :2] = 255  # off the sample
    Image.fromarray(corner).save(tmp_path / "m.png")
    with pytest.raises(InputError, match=r"m.png:1:1: error: the mask excludes every pixel of the sample"):
        photo_targets(load_capture(tmp_path))


# -- issue 8: clipped pixels as censored data ---------------------------------


def test_16_bit_linear_png_clip_level_and_floor(tmp_path):
    data = np.full((4, 4), 30000, np.uint16)
    data[1, 1] = 65535
    data[2, 2] = 64880  # 0.99 of 65535 (64879.65) and above: clipped
    data[3, 3] = 64879  # just below
    Image.fromarray(data).save(tmp_path / "g16.png")
    photo = read_photo(tmp_path / "g16.png", encoding="linear")
    assert photo.floor == pytest.approx(1 / 65535)
    assert np.argwhere(photo.clipped.all(axis=2)).tolist() == [[1, 1], [2, 2]]  # grey: all three channels
    assert photo.weight.min() == 1


def test_float_photos_have_no_clip_level_or_floor(tmp_path):
    _exr(tmp_path / "f.exr", np.full((4, 4, 3), 7.5))
    photo = read_photo(tmp_path / "f.exr")
    assert photo.clipped is None and photo.floor == 0.0


def test_resample_marks_a_channel_clipped_if_any_source_pixel_was():
    from omats_fit.capture.photos import PhotoImage

    rgb = np.full((8, 8, 3), 0.5, np.float32)
    clipped = np.zeros((8, 8, 3), bool)
    clipped[0, 0, 1] = True  # one source pixel's green
    clipped[5, 6, :] = True
    small = resample(PhotoImage(rgb, np.ones((8, 8), np.float32), clipped, 0.001), 4, 4)
    assert small.clipped.shape == (4, 4, 3)
    assert np.argwhere(small.clipped).tolist() == [[0, 0, 1], [2, 3, 0], [2, 3, 1], [2, 3, 2]]
    assert small.weight.min() == 1 and small.floor == 0.001  # still weighted; the floor is the photo's
    # Not at a whole factor: a source pixel straddling two target pixels marks both.
    odd = resample(PhotoImage(np.full((3, 3, 3), 0.5, np.float32), np.ones((3, 3), np.float32), np.pad(np.ones((1, 1, 3), bool), ((1, 1), (1, 1), (0, 0)))), 2, 2)
    assert odd.clipped.all()


def _sphere_photo(tmp_path, rgb8, extra=""):
    Image.fromarray(rgb8).save(tmp_path / "p.png")
    (tmp_path / "capture.toml").write_text(RIG + f'\n[[photo]]\nfile = "p.png"\n{extra}')
    return load_capture(tmp_path)


def test_targets_keep_clipped_pixels_weighted_and_marked(tmp_path, variant):
    from omats_fit.common.color import srgb_to_linear
    from omats_fit.capture.targets import photo_targets

    data = np.full((64, 64, 3), 100, np.uint8)
    data[28:36, 28:36] = (255, 255, 200)  # a highlight blown out in red and green, on the sample
    [target] = photo_targets(_sphere_photo(tmp_path, data, "exposure = 1.0\n"), resolution=32)
    x, y, w, h = target.view.crop
    assert target.clipped.shape == target.image.shape and target.clipped.dtype == bool
    highlight = (slice(14 - y, 18 - y), slice(14 - x, 18 - x))
    assert target.clipped[highlight][..., :2].all() and not target.clipped[highlight][..., 2].any()
    assert target.weight[highlight].min() == 1  # kept: "at least this" is information
    assert target.clipped.sum() == 2 * 16
    assert target.floor == pytest.approx(2.0 * srgb_to_linear(1 / 255))  # times the exposure gain of 1 EV


def test_target_noise_from_quantisation_and_sensor(tmp_path, variant):
    from omats_fit.common.color import srgb_to_linear
    from omats_fit.capture.targets import photo_targets

    # A clean 8-bit photo: the noise is the rounding error, a step / sqrt(12), in linear units at its level.
    level = 128
    [clean] = photo_targets(_sphere_photo(tmp_path, np.full((64, 64, 3), level, np.uint8)), resolution=64)
    step = srgb_to_linear((level + 0.5) / 255) - srgb_to_linear((level - 0.5) / 255)
    assert clean.noise == pytest.approx(step / np.sqrt(12), rel=0.01)

    # A 16-bit linear photo with sensor noise of 0.01: measured from the photo itself.
    rng = np.random.default_rng(3)
    noisy = np.clip(0.4 + 0.01 * rng.standard_normal((128, 128)), 0, 1)
    Image.fromarray(np.round(noisy * 65535).astype(np.uint16)).save(tmp_path / "n.png")
    (tmp_path / "capture.toml").write_text(RIG + '\n[[photo]]\nfile = "n.png"\nencoding = "linear"\nexposure = -1.0\n')
    capture = load_capture(tmp_path)
    [full] = photo_targets(capture, resolution=128)
    assert full.noise == pytest.approx(0.5 * 0.01, rel=0.1)  # times the gain of -1 EV
    [half] = photo_targets(capture, resolution=64)  # 4 photo pixels averaged into one
    assert half.noise == pytest.approx(0.5 * 0.01 / 2, rel=0.1)


def test_a_sample_black_in_the_photo_is_still_refused(tmp_path, variant):
    from omats_fit.capture.targets import photo_targets

    data = np.zeros((64, 64, 3), np.uint8)
    data[:2] = 255  # only the top rows, clipped, off the sample
    with pytest.raises(InputError, match="the sample is black in this photo"):
        photo_targets(_sphere_photo(tmp_path, data))


def test_targets_built_elsewhere_need_not_name_the_new_fields():
    from omats_fit.forward.render import View
    from omats_fit.forward.rig import Camera
    from omats_fit.capture.targets import Target

    target = Target("t", View(Camera(), (), (0, 0, 2, 2)), np.zeros((2, 2, 3), np.float32), np.ones((2, 2), np.float32))
    assert (target.clipped, target.floor, target.noise) == (None, 0.0, 0.0)


def test_interreflection_is_a_boolean_of_the_sample(tmp_path):
    from omats_fit.capture.capture_file import load_capture
    from omats_fit.common.diagnostics import InputError

    rig = "[sample]\nshape = \"sphere\"\ninterreflection = {}\n[camera]\nposition = [0.0, -4.0, 0.0]\nwidth = 16\nheight = 16\n"
    (tmp_path / "capture.toml").write_text(rig.format("true"))
    assert load_capture(tmp_path, photos_must_exist=False).sample.interreflection is True
    (tmp_path / "capture.toml").write_text(rig.format('"yes"'))
    with pytest.raises(InputError, match="interreflection"):
        load_capture(tmp_path, photos_must_exist=False)
