"""The transforms between bounded physical parameters and the unconstrained
``theta`` a solver moves: stretched logistic curves for values in an interval,
logarithms for values above a bound.

Each works on NumPy and on JAX arrays (a JAX input gives a JAX result, so the
transforms can be traced and differentiated); this module imports no JAX, so
that the objective and the verdict, which use the NumPy side, import nothing
heavy.
"""

from __future__ import annotations

import importlib
import sys

import numpy as np

#: Relative margin of the interval transforms: the logistic curve's values
#: ``INTERVAL_MARGIN`` and ``1 - INTERVAL_MARGIN`` are stretched onto the bounds,
#: so that a bound is reached at a finite ``theta`` where the slope is still about
#: 1% of the range per unit of ``theta`` (25% at the centre). A smaller margin
#: makes that slope smaller, and Levenberg-Marquardt then crawls towards an
#: answer on a bound; a larger one brings the flat, clipped zone beyond the
#: bounds (``|theta| > 4.6`` here) within reach of ordinary steps.
INTERVAL_MARGIN = 1e-2


def _xp(*arrays):
    """JAX's NumPy for JAX inputs (arrays and tracers), NumPy otherwise. An
    input can be a JAX array only once JAX is loaded, so JAX is looked up, not
    imported."""
    jax = sys.modules.get("jax")
    array_type = getattr(jax, "Array", None)
    if array_type is not None and any(isinstance(a, array_type) for a in arrays):
        return importlib.import_module("jax.numpy")
    return np


def _expit(xp, theta):
    # The tanh form neither overflows nor warns for large |theta|.
    return 0.5 * (1.0 + xp.tanh(0.5 * theta))


def logit(x, lo=0.0, hi=1.0, margin=INTERVAL_MARGIN):
    """Map values in ``[lo, hi]`` to unconstrained ``theta`` (inverse of sigmoid).

    The logistic curve is stretched so that its values ``m`` and ``1 - m``
    (``m = margin``) fall exactly on ``lo`` and ``hi``:
    ``theta = log(s / (1 - s))`` with ``s = m + (1 - 2m) (x - lo) / (hi - lo)``.
    The bounds therefore map to finite values, ``theta = -/+ 4.595`` for the
    default margin, and :func:`sigmoid` reaches them at a finite ``theta`` with
    a nonzero slope, so a fit whose answer lies on a bound (a metallic of 0)
    converges there instead of running ``theta`` off to infinity, as it does
    with a plain logistic. Values outside ``[lo, hi]`` are clipped first.

    Parameters
    ----------
    x : array_like
        Physical values (NumPy or JAX; the result is of the same kind).
    lo, hi : float or array_like, optional
        The bounds, broadcast against ``x``. (Default: 0, 1)
    margin : float, optional
        ``m`` above; use the same value in :func:`sigmoid` and
        :func:`sigmoid_derivative`. (Default: ``INTERVAL_MARGIN``, 0.01)

    Returns
    -------
    array
        ``theta``, finite everywhere.
    """
    xp = _xp(x, lo, hi)
    u = xp.clip((x - lo) / (hi - lo), 0.0, 1.0)
    s = margin + (1.0 - 2.0 * margin) * u
    return xp.log(s) - xp.log1p(-s)


def sigmoid(theta, lo=0.0, hi=1.0, margin=INTERVAL_MARGIN):
    """Map unconstrained ``theta`` into ``[lo, hi]`` (inverse of :func:`logit`).

    ``x = lo + (hi - lo) * clip((expit(theta) - m) / (1 - 2m), 0, 1)`` with
    ``m = margin``. Beyond ``logit``'s image of the bounds the value stays on
    the bound, so the renderer never sees a value outside the range; there the
    derivative is zero, and a parameter that a solver throws that far stays on
    the bound.

    Parameters
    ----------
    theta : array_like
        Unconstrained values (NumPy or JAX).
    lo, hi : float or array_like, optional
        The bounds, broadcast against ``theta``. (Default: 0, 1)
    margin : float, optional
        As in :func:`logit`. (Default: ``INTERVAL_MARGIN``, 0.01)

    Returns
    -------
    array
        Physical values in ``[lo, hi]``.
    """
    xp = _xp(theta, lo, hi)
    u = (_expit(xp, theta) - margin) / (1.0 - 2.0 * margin)
    return lo + (hi - lo) * xp.clip(u, 0.0, 1.0)


def sigmoid_derivative(theta, lo=0.0, hi=1.0, margin=INTERVAL_MARGIN):
    """The derivative of :func:`sigmoid` with respect to ``theta``.

    Zero where :func:`sigmoid` is clipped to a bound.
    """
    xp = _xp(theta, lo, hi)
    e = _expit(xp, theta)
    inside = (e >= margin) & (e <= 1.0 - margin)
    slope = (hi - lo) * e * (1.0 - e) / (1.0 - 2.0 * margin)
    return xp.where(inside, slope, 0.0)


def log_positive(x, lo=0.0, floor=1e-12):
    """Map values above ``lo`` to unconstrained ``theta = log(x - lo)``.

    Parameters
    ----------
    x : array_like
        Physical values (NumPy or JAX), e.g. a luminance or ``IOR - 1``.
    lo : float or array_like, optional
        The lower bound. (Default: 0)
    floor : float, optional
        ``x - lo`` is raised to at least ``floor`` so that ``x = lo`` maps to a
        finite ``theta`` (``log(1e-12) = -27.6``); :func:`exp_positive` returns
        ``lo + floor`` there. (Default: 1e-12)

    Returns
    -------
    array
        ``theta``, finite everywhere.
    """
    xp = _xp(x, lo)
    return xp.log(xp.maximum(x - lo, floor))


def exp_positive(theta, lo=0.0):
    """Map unconstrained ``theta`` to ``lo + exp(theta)`` (inverse of log_positive)."""
    xp = _xp(theta, lo)
    return lo + xp.exp(theta)


def exp_positive_derivative(theta):
    """The derivative of :func:`exp_positive` with respect to ``theta``."""
    return _xp(theta).exp(theta)
