"""The global search: a grid over the nonlinear parameters, with the base
colour and the exposure gain solved in closed form at every grid point
(variable projection).

For fixed metallic, roughness, coat and sheen, every term of the glTF model is
affine in the base colour, channel by channel (``render = A b + B``: the
diffuse and the metal's F0 scale with it, the coat and sheen do not), and the
exposure gain multiplies the whole render. One forward-mode pass at base 0
gives ``B`` and ``A`` (:meth:`Objective.affine_pixels_at`); the best base colour (and gain) is then a small weighted
linear least-squares problem. Its weights linearise the objective's
``log1p(x / tau)`` residual at the photo (``d/dx = 1 / (tau + x)``), and
censored pixels (clipped, or black in an integer photo) are left out of it;
the loss of the projected colour is then computed as the fit computes it
(in float32, to 1e-7 of it). With deferred shading the grid's points are shaded together, in a few
kernels: a point costs about a millisecond.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .objective import Objective, loss_of

#: Metallic levels: the two pure materials and their mix.
METALLIC_LEVELS = (0.0, 0.5, 1.0)
#: Perceptual roughness levels, finer near 0, where a highlight's width
#: (alpha = roughness^2) changes fastest.
ROUGHNESS_LEVELS = (0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.85, 1.0)
#: (clearcoat, clearcoat_roughness) levels of the lobe grid. The weak ones
#: stand for faint coats, sharp and rough: without (0.3, 0.5) a coat of 0.30
#: at roughness 0.475 on a base of 0.93 (round-trip seed 11, unseen seeds
#: 10-29) gained nothing at any level, was left out, and the base's roughness
#: came back 0.65, with the truth's loss 0.68 times the answer's.
COAT_LEVELS = ((1.0, 0.03), (1.0, 0.1), (1.0, 0.2), (1.0, 0.3), (1.0, 0.5), (0.3, 0.1), (0.3, 0.5))
#: (sheen, sheen_roughness) levels, with a white sheen colour. The weakest
#: stands for faint sheens of any colour: without it a faint red sheen on a
#: cyan metal (round-trip seed 5, environment, PNG) gained nothing at any
#: level, was left out, and a rough coat was invented in its place. (Solving
#: the sheen colour with the base colour at every sheen point found that
#: sheen too, but also fitted a bluish sheen to the quantisation of a very
#: dark 8-bit photo of a plain dielectric: it is not done.)
SHEEN_LEVELS = ((1.0, 0.3), (1.0, 0.7), (0.5, 0.5), (0.15, 0.5))
#: The lobe layers of the grid take every other roughness level; the best
#: REFINE points are then tried at the levels next to theirs.
LOBE_ROUGHNESS_LEVELS = ROUGHNESS_LEVELS[::2]
REFINE = 3
#: Points shaded together between two checks of the time limit (deferred
#: shading shades a batch in one kernel). 64 rather than 32: half the kernels
#: and NumPy passes, the lacquer's search 20-30 ms shorter, and a batch still
#: takes tens of milliseconds.
BATCH = 64
#: Unknown gains are kept above this, so that a base colour can be divided out.
MIN_GAIN = 1e-6


@dataclass(frozen=True)
class Candidate:
    """One grid point with its projected base colour and gain."""

    values: dict  # linear colours
    gain: float
    loss: float

    @property
    def is_metal(self) -> bool:
        return self.values.get("metallic", 0.0) >= 0.5


def project_points(objective: Objective, points: list[dict], gain: float = 1.0) -> list[Candidate]:
    """At each of ``points``, the best base colour (and gain, when the photos
    ask for one) for its other parameters, and its loss; the points are
    shaded together, and projected together (arrays with a leading point axis)."""
    zero, slope = objective.affine_pixels_at(points, "base_color")  # per photo (points, pixels, 3)
    n = len(points)
    fit_gain = objective.packing.fit_gain and all(t.fit_gain for t in objective.targets)
    rows = [1.0 if fit_gain or not terms.target.fit_gain else gain for terms in objective.terms]
    A, B = _joined(rows, slope), _joined(rows, zero)
    Y, W = _projection_weights(objective)
    base, gains = _base_and_gains(A, B, Y, W, fit_gain, gain)
    # The loss of each projected colour, as Objective.pixel_residuals
    # computes it (in float32: to 1e-7), for all points at once.
    losses = np.zeros(n)
    for terms, a, b in zip(objective.terms, slope, zero):
        g = gains[:, None, None] if terms.target.fit_gain else 1.0
        x = np.empty_like(a)
        for c in range(3):  # a channel at a time: (points, 1, 3) broadcasts in inner loops of 3
            np.multiply(a[:, :, c], base[:, c, None], out=x[:, :, c])
        x += b
        r = terms.pixel_residual(x, g, dtype=np.float32)
        losses += 0.5 * np.einsum("pij,pij->p", r, r, dtype=np.float64)
    return [
        Candidate({**p, "base_color": tuple(float(c) for c in colour)}, float(g), float(loss))
        for p, colour, g, loss in zip(points, base, gains, losses)
    ]


def _pixel_sums(x: np.ndarray) -> np.ndarray:
    """(points, pixels, 3) summed over the pixels: a matrix product, 30x
    faster than ``x.sum(axis=1)`` (which adds in inner loops of 3)."""
    return np.ones(x.shape[1]) @ x


def _joined(gains: list[float], per_photo: list[np.ndarray]) -> np.ndarray:
    """The photos' (points, pixels, 3) arrays side by side along the pixels,
    each times its gain (one photo at gain 1: itself, not a copy)."""
    if len(per_photo) == 1 and gains[0] == 1.0:
        return per_photo[0]
    return np.concatenate([g * a for g, a in zip(gains, per_photo)], axis=1)


def _projection_weights(objective: Objective) -> tuple[np.ndarray, np.ndarray]:
    """The photos' masked pixels ``Y`` and the weights ``W`` of the linearised
    log residual at them (``scale / (tau + y)``; 0 where censored), (pixels, 3)."""
    ys, ws = [], []
    for terms in objective.terms:
        y = terms.target.image[terms.mask]
        ys.append(y)
        ws.append(np.where(terms.above | terms.below, 0.0, terms.scale / (terms.tau + y)))
    return np.concatenate(ys), np.concatenate(ws)


def _base_and_gains(A, B, Y, W, fit_gain: bool, gain: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Per point, the base colour (and the gain, with ``fit_gain``) of the
    weighted least squares ``W Y ~ W g (A b + B)``, per channel; ``A`` and
    ``B`` (points, pixels, 3), ``Y`` and ``W`` (pixels, 3). ``(base colours, gains)``."""
    AW = A * (W * W)
    AY, AB, AA = (_pixel_sums(AW * X) for X in (Y, B, A))  # (points, 3) each
    if not fit_gain:
        return np.clip((AY - AB) / np.maximum(AA, 1e-300), 0.0, 1.0), np.full(A.shape[0], float(gain))
    # With the gain: linear in u = g b and g. The normal equations, 4 x 4
    # per point, solved together.
    BW = B * (W * W)
    normal = np.zeros((A.shape[0], 4, 4))
    right = np.zeros((A.shape[0], 4))
    for c in range(3):
        normal[:, c, c] = AA[:, c]
        normal[:, c, 3] = normal[:, 3, c] = AB[:, c]
    normal[:, 3, 3] = _pixel_sums(BW * B).sum(axis=1)
    right[:, :3], right[:, 3] = AY, _pixel_sums(BW * Y).sum(axis=1)
    # The pseudo-inverse: a channel that the base colour does not reach
    # (zero column) gets 0, as least squares gives it.
    x = np.einsum("pij,pj->pi", np.linalg.pinv(normal, rcond=1e-12, hermitian=True), right)
    gains = np.maximum(x[:, 3], MIN_GAIN)
    flat = x[:, 3] <= MIN_GAIN  # no specular term to fix the gain: take the brightest colour as 1
    gains[flat] = np.maximum(np.max(x[flat, :3], axis=1), MIN_GAIN)
    return np.clip(x[:, :3] / gains[:, None], 0.0, 1.0), gains


def grid_search(
    objective: Objective, start: dict, free: list[str], lobes: list[str], gain: float = 1.0, out_of_time=lambda: False,
    screen: bool = True,
) -> list[Candidate]:
    """Every grid point's :class:`Candidate`, best first.

    The grid is metallic x roughness (where free) x the optional lobes: off,
    and each of ``lobes`` at each of its levels (at every other roughness
    level, refined next to the best :data:`REFINE` points). Lobe and base are searched
    together because a lobe changes which base fits best: a coat takes over
    the sharp part of a highlight, and the base is then its rough part (or
    the other way round); a coat can make a half metal beat a plain
    dielectric, and sheen a black dielectric beat a rough grey metal.
    ``screen``: "off" means the lobes' weights at 0 (to weigh each lobe
    against none); otherwise (``--fit``) they keep their values in ``start``
    and the levels change only the parameters in ``free``. When
    ``out_of_time()`` turns true, the points evaluated so far are returned
    (at least one).
    """
    off = {lobe: 0.0 for lobe in lobes if lobe in start} if screen else {}
    metallic = METALLIC_LEVELS if "metallic" in free else (start["metallic"],)
    roughness = ROUGHNESS_LEVELS if "roughness" in free else (start["roughness"],)
    levels = []
    if "clearcoat" in lobes:
        levels += [{"clearcoat": w, "clearcoat_roughness": r} for w, r in COAT_LEVELS]
    if "sheen" in lobes:
        levels += [{"sheen": w, "sheen_roughness": r, "sheen_color": (1.0, 1.0, 1.0)} for w, r in SHEEN_LEVELS]
    if not screen:  # held parameters keep their values
        levels = [{k: v for k, v in level.items() if k in free} for level in levels]
        levels = [dict(t) for t in dict.fromkeys(tuple(level.items()) for level in levels if level)]

    def evaluate(points: list[dict]) -> list[Candidate]:
        if "base_color" in free:
            return project_points(objective, points, gain)
        return [Candidate(p, gain, loss_of(objective.pixel_residuals(x, gain))) for p, x in zip(points, objective.pixels_at(points))]

    found, seen = [], set()

    def add(keys: list[tuple[int, float, float]]) -> bool:
        """Evaluate the points ``(level index, metallic, roughness)`` not seen
        yet, in batches; False when time ran out before all were."""
        keys = [key for key in dict.fromkeys(keys) if key not in seen]
        for first in range(0, len(keys), BATCH):
            if found and out_of_time():
                return False
            batch = keys[first : first + BATCH]
            seen.update(batch)
            points = [{**start, **off, "metallic": m, "roughness": r, **(levels[i - 1] if i else {})} for i, m, r in batch]
            found.extend(zip([i for i, _, _ in batch], evaluate(points)))
        return True

    layers = [(0, roughness)] + [(i, _coarse(roughness)) for i in range(1, len(levels) + 1)]
    if add([(i, m, r) for i, rs in layers for m in metallic for r in rs]):
        refine = []
        for i, c in sorted(found, key=lambda f: f[1].loss)[:REFINE]:
            j = roughness.index(c.values["roughness"])
            refine += [(i, c.values["metallic"], r) for r in roughness[max(j - 1, 0) : j + 2]]
        add(refine)
    return sorted((c for _, c in found), key=lambda c: c.loss)


def _coarse(roughness: tuple) -> tuple:
    """Every other of the roughness levels (all of a single held one)."""
    return roughness if roughness != ROUGHNESS_LEVELS else LOBE_ROUGHNESS_LEVELS
