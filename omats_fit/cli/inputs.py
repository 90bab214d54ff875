"""The capture a command reads, and the files it reads from it (which no output may replace)."""

from __future__ import annotations

from pathlib import Path


def _capture_file(path: str) -> Path:
    from ..capture.capture_file import CAPTURE_FILE

    return Path(path) / CAPTURE_FILE if Path(path).is_dir() else Path(path)


def _capture_inputs(capture, toml: Path, *, photos: bool = True) -> list[tuple[Path, str]]:
    """The files a capture reads: its TOML, photos and masks, mesh, environment maps."""
    inputs = [(toml, f"the capture file {toml.name}"), (capture.sample.file, "the sample's mesh")]
    lights = list(capture.lights)
    for p in capture.photos:
        if photos:
            inputs.append((p.file, f"the photo {p.file.name}"))
        inputs.append((p.mask, "a photo's mask"))
        lights += p.lights
    inputs += [(light.file, "an environment map") for light in lights]
    return [(path, what) for path, what in inputs if path is not None]
