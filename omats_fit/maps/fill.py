"""What a map needs besides its solve: the texels no photo sees filled from
the seen ones (on the torus: the map repeats), and a tileable version."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sparse


#: The most unseen texels filled by one sparse direct solve (about 0.7 s for
#: 39 000, 4 s for 156 000 on one core: its cost grows faster than their number);
#: more are filled at half resolution, then interpolated.
MAX_FILLED_DIRECTLY = 65536


def fill_unseen(image: np.ndarray, unseen: np.ndarray, order: int = 2) -> np.ndarray:
    """``image`` (n, n, channels) with the ``unseen`` texels inpainted from
    the seen ones, on the torus, as the map repeats: ``order`` 2, the
    biharmonic fill (``Δ²x = 0`` in the holes, which continues the seen
    texels' values and gradients smoothly: a swatch's few holes); 1, the
    harmonic fill (``Δx = 0``), which stays within the seen values (the
    maximum principle): around a figurine, where half the square is unseen,
    the biharmonic fill carried the outline's gradients out into colours far
    beyond any seen texel's."""
    if not unseen.any() or unseen.all():
        return image
    if np.count_nonzero(unseen) > MAX_FILLED_DIRECTLY and all(m % 2 == 0 for m in unseen.shape):
        coarse, coarse_unseen = _halve(image, unseen)
        return np.where(unseen[..., None], _double(fill_unseen(coarse, coarse_unseen, order)), image)
    from scipy.sparse.linalg import splu

    laplacian = _periodic_laplacian(*unseen.shape)
    operator = laplacian if order == 1 else (laplacian @ laplacian).tocsr()
    holes, known = np.flatnonzero(unseen), np.flatnonzero(~unseen)
    rows = operator[holes]
    flat = image.reshape(-1, image.shape[-1]).astype(np.float64)
    filled = flat.copy()
    filled[holes] = splu(rows[:, holes].tocsc()).solve(-(rows[:, known] @ flat[known]))
    return np.clip(filled.reshape(image.shape), 0.0, 1.0)


def _periodic_laplacian(rows: int, cols: int) -> sparse.csr_matrix:
    """The 5-point Laplacian of a rows x cols grid that wraps around."""

    def ring(m: int) -> sparse.csr_matrix:
        step = sparse.diags([np.ones(m - 1), np.ones(m - 1)], [-1, 1], shape=(m, m), format="csr")
        wrap = sparse.csr_matrix((np.ones(2), ([0, m - 1], [m - 1, 0])), shape=(m, m))
        return step + wrap - 2.0 * sparse.identity(m, format="csr")

    return (sparse.kron(ring(rows), sparse.identity(cols)) + sparse.kron(sparse.identity(rows), ring(cols))).tocsr()


def _halve(image: np.ndarray, unseen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """2 x 2 blocks: the mean of their seen texels, unseen where none is."""
    r, c = unseen.shape
    seen = (~unseen).astype(float).reshape(r // 2, 2, c // 2, 2)
    total = (image.reshape(r // 2, 2, c // 2, 2, -1) * seen[..., None]).sum(axis=(1, 3))
    count = seen.sum(axis=(1, 3))
    return total / np.maximum(count, 1.0)[..., None], count == 0


def _double(image: np.ndarray) -> np.ndarray:
    """Twice the resolution, bilinear and periodic (texel centres kept)."""
    out = image
    for axis in (0, 1):
        before, after = np.roll(out, 1, axis=axis), np.roll(out, -1, axis=axis)
        even, odd = 0.75 * out + 0.25 * before, 0.75 * out + 0.25 * after
        out = np.stack([even, odd], axis=axis + 1).reshape(*out.shape[:axis], -1, *out.shape[axis + 1 :])
    return out


def make_tileable(image: np.ndarray) -> np.ndarray:
    """A map that repeats without seams: the image cross-faded with its
    copies shifted by half a period along u, v and both, with separable
    weights ``s(x) s(y)`` (``s = sin^2``, 1 at the centre, 0 at the edges).
    Each copy weighs 0 along its own seams, so none shows; the cost is some
    loss of contrast where copies mix (a quarter of the way in)."""
    n_rows, n_cols = image.shape[:2]
    sy = np.sin(np.pi * (np.arange(n_rows) + 0.5) / n_rows) ** 2
    sx = np.sin(np.pi * (np.arange(n_cols) + 0.5) / n_cols) ** 2
    wx, wy = sx[None, :, None], sy[:, None, None]
    shift_x, shift_y = np.roll(image, n_cols // 2, axis=1), np.roll(image, n_rows // 2, axis=0)
    both = np.roll(shift_x, n_rows // 2, axis=0)
    return wy * wx * image + wy * (1 - wx) * shift_x + (1 - wy) * wx * shift_y + (1 - wy) * (1 - wx) * both
