"""The known capture rig: sample geometry, camera and lights, as plain data.

Units: metres, degrees, linear RGB; light quantities are radiometric
(intensity in W/sr, irradiance in W/m^2, radiance in W/(sr m^2)), per channel.
``omats_fit`` fills these from ``capture.toml``; :mod:`forward.scene` turns them
into a Mitsuba scene.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

Vec3 = tuple[float, float, float]

SHAPES = ("sphere", "cube", "cylinder", "plane", "mesh")
CAMERA_TYPES = ("perspective", "orthographic")
LIGHT_TYPES = ("point", "spot", "directional", "area", "envmap", "constant")


@dataclass(frozen=True)
class Sample:
    """The sample's geometry.

    ``sphere``: ``radius`` about ``center``. ``cube``: edge length ``size``
    about ``center``. ``cylinder``: ``radius`` and ``height`` along z about
    ``center``, with caps. ``plane``: a ``size`` x ``size`` square about
    ``center`` facing ``normal``. ``mesh``: an OBJ or PLY ``file``, moved by
    ``center`` and scaled by ``scale``. ``interreflection``: the sample
    reflects light onto itself (a concave mesh), which only the path tracer
    draws.
    """

    shape: str = "sphere"
    radius: float = 1.0
    center: Vec3 = (0.0, 0.0, 0.0)
    size: float = 2.0
    height: float = 2.0
    normal: Vec3 = (0.0, 0.0, 1.0)
    file: Path | None = None
    scale: float = 1.0
    interreflection: bool = False


@dataclass(frozen=True)
class Camera:
    """A look-at camera; ``fov`` (degrees, along ``fov_axis``) for perspective,
    ``half_width`` (metres, half the image width) for orthographic."""

    type: str = "perspective"
    position: Vec3 = (0.0, -4.0, 0.0)
    target: Vec3 = (0.0, 0.0, 0.0)
    up: Vec3 = (0.0, 0.0, 1.0)
    fov: float = 30.0
    fov_axis: str = "x"
    half_width: float = 1.2
    width: int = 128
    height: int = 128


@dataclass(frozen=True)
class Light:
    """One light. Which fields matter depends on ``type``:

    ``point``: position, intensity. ``spot``: position, target, intensity,
    cutoff_angle, beam_width. ``directional``: direction (the way the light
    travels), irradiance. ``area``: a square of edge ``size`` at position
    facing target, radiance. ``envmap``: file, scale, to_world. ``constant``:
    radiance.
    """

    type: str
    position: Vec3 = (0.0, 0.0, 0.0)
    target: Vec3 = (0.0, 0.0, 0.0)
    direction: Vec3 = (0.0, 0.0, -1.0)
    intensity: Vec3 = (1.0, 1.0, 1.0)
    irradiance: Vec3 = (1.0, 1.0, 1.0)
    radiance: Vec3 = (1.0, 1.0, 1.0)
    cutoff_angle: float = 20.0
    beam_width: float = 15.0
    size: float = 1.0
    file: Path | None = None
    scale: float = 1.0
    to_world: tuple[tuple[float, ...], ...] | None = None
