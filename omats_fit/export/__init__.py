"""Export OMATS materials to glTF 2.0 and MaterialX (``omats-fit export``).

>>> from omats_fit import export_gltf, export_mtlx
>>> export_gltf("examples/materials/chrome.mat", "out/chrome.gltf")   # doctest: +SKIP
>>> export_mtlx("examples/materials/chrome.mat", "out/chrome.mtlx")   # doctest: +SKIP

How each OMATS key maps, and what does not: ``docs/export.md``.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from .._material import Material
from .._diagnostics import InputError
from .._matfile import load_material, read_material
from .._outputs import Staging

GLTF_SUFFIXES = (".gltf", ".glb")
MTLX_SUFFIXES = (".mtlx",)


def _gltf_values(material: Material | str | Path, image_dir, library):
    """The glTF values of ``material`` (a :class:`Material`, or a ``.mat``
    file whose images lie beside it), its maps' images found."""
    from ._images import find_images
    from ._pbr import pbr_material

    if isinstance(material, Material):
        return pbr_material(material, find_images(material, image_dir, library))
    mat_file = Path(material)
    image_dir = mat_file.parent if image_dir is None else image_dir
    material = read_material(mat_file, textures=False)  # images: looked up in the library too
    try:
        images = find_images(material, image_dir, library, source=str(mat_file))
    except InputError as exc:  # the loader knows the line and column of each map's key
        located = {d.message: d for d in load_material(mat_file, library=library, strict_images=True).errors}
        raise InputError([located.get(d.message, d) for d in exc.diagnostics]) from None
    return pbr_material(material, images)


def _name(material, path: Path) -> str:
    return Path(material).stem if not isinstance(material, Material) else Path(path).stem


def gltf_files(material, path, *, image_dir=None, library: Iterable = (), radius: float | None = None) -> dict[Path, bytes]:
    """Every file :func:`export_gltf` writes, by path, without writing any."""
    from .gltf import DEFAULT_RADIUS, build_gltf

    if Path(path).suffix.lower() not in GLTF_SUFFIXES:
        raise ValueError(f"export_gltf(): {path}: the file must end in .gltf or .glb")
    pbr = _gltf_values(material, image_dir, library)
    return build_gltf(pbr, Path(path), radius=radius or DEFAULT_RADIUS, name=_name(material, path))


def mtlx_files(material, path, *, image_dir=None, library: Iterable = ()) -> dict[Path, bytes]:
    """Every file :func:`export_mtlx` writes, by path, without writing any."""
    from .mtlx import build_mtlx

    if Path(path).suffix.lower() not in MTLX_SUFFIXES:
        raise ValueError(f"export_mtlx(): {path}: the file must end in .mtlx")
    return build_mtlx(_gltf_values(material, image_dir, library), Path(path), name=_name(material, path))


def write_files(files: dict[Path, bytes]) -> list[Path]:
    """Write ``files`` together: all of them, or (on any error) none."""
    with Staging() as staging:
        for final, data in files.items():
            staging.write(final, lambda staged, data=data: staged.write_bytes(data))
        staging.commit()
    return list(files)


def export_gltf(material: Material | str | Path, path: str | Path, *, image_dir=None, library: Iterable = (),
                radius: float | None = None) -> list[Path]:
    """Write ``material`` on a UV sphere as glTF 2.0.

    Parameters
    ----------
    material : Material or path
        The material, or a ``.mat`` file (its images beside it).
    path : path
        ``OUT.gltf`` (JSON, with ``OUT.bin`` and ``OUT_<slot>.png|jpg``
        beside it) or ``OUT.glb`` (one binary file).
    image_dir : path, optional
        Where the material's images are (default: beside the ``.mat``).
    library : iterable of paths
        Further folders to look for images in (``--library``).
    radius : float, optional
        The sphere's radius in metres (default 0.5).

    Returns
    -------
    list of Path
        The files written, the glTF file last.

    Raises
    ------
    InputError
        If the material has errors or an image is missing.
    """
    return write_files(gltf_files(material, path, image_dir=image_dir, library=library, radius=radius))


def export_mtlx(material: Material | str | Path, path: str | Path, *, image_dir=None, library: Iterable = ()) -> list[Path]:
    """Write ``material`` as a MaterialX document (``gltf_pbr`` and a
    ``surfacematerial``), validated against MaterialX's standard libraries.
    Parameters as :func:`export_gltf`; images are referenced where they lie."""
    return write_files(mtlx_files(material, path, image_dir=image_dir, library=library))
