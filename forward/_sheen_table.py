"""Directional albedo of the Charlie sheen BRDF (KHR_materials_sheen), in NumPy.

The sheen layer of :mod:`forward.omats2_bsdf` darkens the base beneath it by
``1 - sheen * max3(sheen_color) * E``, where ``E(mu, sheen_roughness)`` is the
directional albedo of the sheen BRDF alone (white, weight 1) seen from a
direction whose cosine to the normal is ``mu``. This module computes ``E`` by
quadrature once per process, so that no data file has to ship with the code.

The formulas here are the reference for the Dr.Jit versions in the plugin:
Charlie distribution with ``r = sheen_roughness**2`` and the Charlie visibility
built on the fitted ``Lambda`` of the glTF extension (Estevez and Kulla 2017).

Notes
-----
With this ``Lambda`` fit the sheen BRDF is not energy conserving at grazing
angles: ``E`` exceeds 1 for ``mu`` below about 0.05 when ``sheen_roughness`` is
below about 0.3 (up to about 6 at ``mu = 1e-3``, ``sheen_roughness = 0``). The
plugin clamps the resulting base attenuation at 0.
"""

from __future__ import annotations

import functools

from pathlib import Path

import numpy as np

#: Smallest Charlie roughness ``r``: ``r -> 0`` is singular (``sin^(1/r)``).
SHEEN_R_MIN = 1e-3

#: ``Lambda`` fit coefficients ``(a, b, c, d, e)``: value at ``r = 1`` and at
#: ``r = 0``; each is interpolated with the weight ``(1 - r)**2``.
LAMBDA_FIT = (
    (21.5473, 25.3245),
    (3.82987, 3.32435),
    (0.19823, 0.16801),
    (-1.97760, -1.27393),
    (-4.32054, -4.85967),
)

#: Table resolution: ``sqrt(mu)`` and ``sheen_roughness``, both uniform on [0, 1].
TABLE_SHAPE = (32, 32)

# The Lambda fit has an infinite slope at 0 (x**c with c < 1).
_X_MIN = 1e-6
# The Charlie visibility has 1/mu: the mu = 0 row is evaluated here instead.
_MU_MIN = 1e-4


def sheen_r(sheen_roughness):
    """Charlie roughness ``r = max(sheen_roughness**2, SHEEN_R_MIN)``."""
    return np.maximum(np.square(sheen_roughness), SHEEN_R_MIN)


def charlie_d(sin2_h, r):
    """Charlie distribution ``(2 + 1/r) sin(theta_h)^(1/r) / (2 pi)``.

    Parameters
    ----------
    sin2_h : array_like
        Squared sine of the half vector's angle to the normal.
    r : float or array_like
        Charlie roughness (already squared and clamped, see :func:`sheen_r`).
    """
    return (2.0 + 1.0 / r) * np.power(np.maximum(sin2_h, 0.0), 0.5 / r) / (2.0 * np.pi)


def charlie_lambda(mu, r):
    """The fitted Smith ``Lambda`` of the Charlie distribution at cosine ``mu``."""
    t = np.square(1.0 - r)
    a, b, c, d, e = (lo + (hi - lo) * t for lo, hi in LAMBDA_FIT)

    def fit(x):
        return a / (1.0 + b * np.power(np.maximum(x, _X_MIN), c)) + d * x + e

    # The fit covers [0, 0.5]; the upper half is its reflection about 0.5.
    lower = mu < 0.5
    l_x = fit(np.where(lower, mu, 1.0 - mu))
    return np.exp(np.where(lower, l_x, 2.0 * fit(0.5) - l_x))


def charlie_vis(mu_i, mu_o, r):
    """Charlie visibility ``1 / ((1 + Lambda_i + Lambda_o) 4 mu_i mu_o)``."""
    lam = 1.0 + charlie_lambda(mu_i, r) + charlie_lambda(mu_o, r)
    return 1.0 / (lam * 4.0 * mu_i * mu_o)


@functools.cache
def _gauss_legendre(n):
    return np.polynomial.legendre.leggauss(n)


def directional_albedo(mu, sheen_roughness, n_u=128, n_phi=64):
    """Directional albedo of the white Charlie sheen BRDF, by quadrature.

    The integral over incident directions is taken over half vectors ``h``
    instead, with ``d omega_i = 4 (wo . h) d omega_h``, after the substitution
    ``sin(theta_h) = u^(1 / (2 + 1/r))`` that makes ``D(h) cos(theta_h) d omega_h``
    uniform in ``u``; Gauss-Legendre rules in ``u`` and in the azimuth then
    stay accurate (about 1e-3) down to ``r = SHEEN_R_MIN``.

    Parameters
    ----------
    mu : array_like of shape (M,)
        Cosines of the outgoing direction, in (0, 1].
    sheen_roughness : float
        OMATS ``SheenRoughness`` in [0, 1].
    n_u, n_phi : int
        Quadrature points in ``u`` and in the azimuth over [0, pi] (the
        integrand is symmetric about the plane of incidence).

    Returns
    -------
    ndarray of shape (M,)
        ``E(mu) = integral of D V cos(theta_i) over the hemisphere``.
    """
    r = sheen_r(sheen_roughness)
    x, w_u = _gauss_legendre(n_u)
    y, w_phi = _gauss_legendre(n_phi)
    u, phi = 0.5 * (x + 1.0), 0.5 * np.pi * (y + 1.0)
    # u-weights sum to 1 (D cos dw_h is a probability measure); azimuth over
    # [0, pi] counts twice, normalised by 2 pi.
    weight = np.outer(0.5 * w_u, 0.5 * w_phi)
    sin_h = u ** (1.0 / (2.0 + 1.0 / r))
    cos_h = np.sqrt(np.maximum(1.0 - sin_h**2, 0.0))
    hx = np.outer(sin_h, np.cos(phi))
    hz = np.broadcast_to(cos_h[:, None], hx.shape)

    mu = np.asarray(mu, dtype=np.float64)[:, None, None]
    wo_dot_h = np.sqrt(1.0 - mu**2) * hx + mu * hz
    mu_i = 2.0 * wo_dot_h * hz - mu  # cosine of wi = reflect(wo, h)
    valid = (mu_i > 0.0) & (wo_dot_h > 0.0)
    mu_i = np.where(valid, mu_i, 1.0)
    # D cos_h dw_h is the measure; what is left of D V cos_i 4 (wo.h) dw_h:
    f = charlie_vis(mu_i, mu, r) * mu_i * 4.0 * wo_dot_h / np.maximum(hz, 1e-12)
    return np.sum(np.where(valid, f, 0.0) * weight, axis=(1, 2))


#: :func:`compute_albedo_table`'s result, shipped: computing it costs about
#: a second per process (tests/test_omats2_bsdf.py checks it is current).
TABLE_FILE = Path(__file__).parent / "sheen_albedo.npy"


@functools.cache
def albedo_table() -> np.ndarray:
    """The tabulated ``E`` (see :func:`compute_albedo_table`), read once."""
    table = np.load(TABLE_FILE) if TABLE_FILE.exists() else compute_albedo_table()
    table.setflags(write=False)
    return table


def compute_albedo_table() -> np.ndarray:
    """The tabulated ``E``, by quadrature.

    Returns
    -------
    ndarray of float32, shape TABLE_SHAPE
        ``table[i, j] = E(mu_i, rho_j)`` with ``sqrt(mu_i) = i / (n_mu - 1)``
        (``mu_0`` taken as 1e-4) and ``rho_j = j / (n_rho - 1)``. The square
        root axis puts nodes where ``E`` changes fastest, near grazing.
    """
    n_mu, n_rho = TABLE_SHAPE
    mu = np.maximum(np.linspace(0.0, 1.0, n_mu) ** 2, _MU_MIN)
    table = np.stack(
        [directional_albedo(mu, rho) for rho in np.linspace(0.0, 1.0, n_rho)], axis=1
    )
    return table.astype(np.float32)
