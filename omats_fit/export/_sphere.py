"""The UV sphere an exported material is shown on, with texture coordinates
laid out by the material's OMATS mapping method (spec section 3).

Axes are OFML's, which are glTF's: y up, z towards the viewer, metres, the
sphere centred on the origin. Texture coordinates follow ``forward.textures``
(the renderer) exactly at the vertices: a plane mapping is linear in the
position, so it is exact across each triangle too; block mapping (``auto``)
assigns whole triangles to a side by their centre's normal, so its seams
follow triangle edges instead of the renderer's curves ``|n_x| = |n_y|``.

Coordinates are stored in glTF's convention, ``(s, t) = (u, -v)``: OMATS
puts v = 0 at the bottom of the image, glTF t = 0 at the top, and an image
repeats, so ``-v`` is ``1 - v``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._material import Mapping

#: Rings (pole to pole) and segments (around y) of the exported sphere.
RINGS, SEGMENTS = 32, 64


@dataclass(frozen=True)
class Mesh:
    """Triangles with per-vertex positions, unit normals and glTF texture
    coordinates (``uv``, untransformed mapping coordinates)."""

    positions: np.ndarray  # (n, 3) float32
    normals: np.ndarray  # (n, 3) float32
    uv: np.ndarray  # (n, 2) float32
    indices: np.ndarray  # (m, 3) uint32


def uv_sphere(radius: float, mapping: Mapping, rings: int = RINGS, segments: int = SEGMENTS) -> Mesh:
    """A sphere of ``radius`` whose ``uv`` is ``mapping``'s (see the module notes)."""
    theta = np.linspace(0.0, np.pi, rings + 1)[:, None]  # from +y down
    phi = np.linspace(0.0, 2.0 * np.pi, segments + 1)[None, :]  # a seam column of its own
    normals = np.stack(np.broadcast_arrays(np.sin(theta) * np.sin(phi), np.cos(theta), np.sin(theta) * np.cos(phi)), -1)
    normals = normals.reshape(-1, 3)
    # Own UVs (``import``): u around, v up, as OMATS reads them (origin bottom left).
    own_uv = np.stack(np.broadcast_arrays(phi / (2 * np.pi), 1.0 - theta / np.pi), -1).reshape(-1, 2)
    indices = _grid_triangles(rings, segments)
    positions = radius * normals
    if mapping.method == "auto":
        positions, normals, omats_uv, indices = _block_uv(positions, normals, indices, mapping.variant)
    elif mapping.method == "import":
        omats_uv = own_uv
    else:
        from ._images import _textures

        u_axis, v_axis = _textures().plane_axes(mapping.method, mapping.vector)
        omats_uv = np.stack([positions @ u_axis, positions @ v_axis], -1)
    uv = omats_uv * np.array([1.0, -1.0])
    return Mesh(positions.astype(np.float32), normals.astype(np.float32), uv.astype(np.float32), indices.astype(np.uint32))


def _grid_triangles(rings: int, segments: int) -> np.ndarray:
    """Two triangles per grid cell, counter-clockwise seen from outside;
    the cells at the poles get one (the other would have no area)."""
    i, j = np.meshgrid(np.arange(rings), np.arange(segments), indexing="ij")
    a = i * (segments + 1) + j  # top left of each cell
    b, c, d = a + segments + 1, a + segments + 2, a + 1  # bottom left, bottom right, top right
    with_b = np.stack([a, b, c], -1)[:-1]  # b and c meet at the south pole in the last ring
    with_d = np.stack([a, c, d], -1)[1:]  # a and d meet at the north pole in the first
    return np.concatenate([with_b.reshape(-1, 3), with_d.reshape(-1, 3)])


def _block_uv(positions, normals, indices, variant):
    """Block mapping: each triangle on the side its centre's normal faces
    most (ties x, y, z, as the renderer), vertices split where sides meet."""
    from ._images import _textures

    axes = _textures().block_axes(variant or "xyx")
    centre = normals[indices].mean(axis=1)
    side = np.argmax(np.abs(centre), axis=1)  # per triangle
    keys = indices * 3 + side[:, None]  # (vertex, side) pairs
    unique, new_indices = np.unique(keys, return_inverse=True)
    vertex, vertex_side = unique // 3, unique % 3
    u_axes = np.array([axes[s][0] for s in range(3)])[vertex_side]
    v_axes = np.array([axes[s][1] for s in range(3)])[vertex_side]
    p = positions[vertex]
    uv = np.stack([(p * u_axes).sum(-1), (p * v_axes).sum(-1)], -1)
    return p, normals[vertex], uv, new_indices.reshape(-1, 3)


def tangents(mesh: Mesh, uv: np.ndarray) -> np.ndarray:
    """glTF ``TANGENT`` (xyz, w) for a normal map read at ``uv`` (glTF
    coordinates): xyz along increasing s, made orthogonal to the normal;
    ``w`` such that ``cross(normal, xyz) * w`` points up the image
    (decreasing t), where a normal map's green points (OpenGL convention,
    both glTF's and OMATS's)."""
    p, tri = mesh.positions.astype(float), mesh.indices
    e1, e2 = p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]
    d1, d2 = uv[tri[:, 1]] - uv[tri[:, 0]], uv[tri[:, 2]] - uv[tri[:, 0]]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    det = np.where(np.abs(det) < 1e-20, np.inf, det)  # a triangle without UV area adds nothing
    dp_ds = (e1 * d2[:, 1:] - e2 * d1[:, 1:]) / det[:, None]
    dp_dt = (e2 * d1[:, :1] - e1 * d2[:, :1]) / det[:, None]
    t_sum, b_sum = np.zeros_like(p), np.zeros_like(p)
    for k in range(3):
        np.add.at(t_sum, tri[:, k], dp_ds)
        np.add.at(b_sum, tri[:, k], dp_dt)
    n = mesh.normals.astype(float)
    t = t_sum - (t_sum * n).sum(-1, keepdims=True) * n
    length = np.linalg.norm(t, axis=-1, keepdims=True)
    fallback = np.cross(n, np.where(np.abs(n[:, 1:2]) < 0.9, [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]))
    t = np.where(length > 1e-12, t / np.maximum(length, 1e-12), fallback / np.linalg.norm(fallback, axis=-1, keepdims=True))
    w = np.where((np.cross(n, t) * -b_sum).sum(-1) < 0.0, -1.0, 1.0)
    return np.concatenate([t, w[:, None]], -1).astype(np.float32)
