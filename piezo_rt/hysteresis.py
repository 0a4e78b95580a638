"""Hysteresis models and their inverses: Prandtl-Ishlinskii (the play operator, the exact inverse), Bouc-Wen (an
online compensator, exact for the model's discretisation), and a Prandtl-Ishlinskii fit of any loop.

The simulated stage (:mod:`piezo_rt.plant.stage`) and the feedforward
(:mod:`piezo_rt.control.controller`) share the operator and the Bouc-Wen
form (``dh = a dv - b |dv| h - γ dv |h|`` per step, output ``v - h``); the
identification (:mod:`piezo_rt.tools.identify`) fits their parameters.
"""

from __future__ import annotations

import numpy as np

from .config_sections import bouc_wen_peak_slope  # noqa: F401 (re-exported: the compensator's condition)
from .jit import kernel

#: the least slope ``1 - dh/du`` the Bouc-Wen compensator divides by (a guard; an invertible model stays above it)
BW_MIN_SLOPE = 1e-3
#: play operators of a Prandtl-Ishlinskii fit (the feedforward holds up to 16)
MAX_FIT_OPERATORS = 15


@kernel
def play(v, y_prev, r):
    """Play (backlash) operator of threshold ``r``: ``max(v - r, min(v + r, y_prev))``."""
    lo = v - r
    hi = v + r
    if y_prev < lo:
        return lo
    if y_prev > hi:
        return hi
    return y_prev


def inverse_prandtl_ishlinskii(linear_weight, thresholds, weights):
    """The inverse of a Prandtl-Ishlinskii model, again a Prandtl-Ishlinskii model.

    For ``y = w0 v + Σ w_i play_{r_i}(v)`` (thresholds ascending, ``r_0 = 0``)
    the inverse is ``v = w0' y + Σ w'_i play_{r'_i}(y)`` with (Kuhnen 2003)
    ``w0' = 1 / w0``, ``r'_i = Σ_{j <= i} w_j (r_i - r_j)``,
    ``w'_i = -w_i / ((w0 + Σ_{j <= i} w_j)(w0 + Σ_{j < i} w_j))``.

    Parameters
    ----------
    linear_weight : float
        w0 > 0.
    thresholds, weights : sequence of float
        The operators (zero weights are dropped).

    Returns
    -------
    w0_inv : float
    thresholds : ndarray
    weights : ndarray
    """
    w0 = float(linear_weight)
    if w0 <= 0:
        raise ValueError("the linear weight must be > 0 for the inverse to exist")
    order = np.argsort(thresholds)
    r = np.asarray(thresholds, dtype=float)[order]
    w = np.asarray(weights, dtype=float)[order]
    keep = w > 0
    r, w = r[keep], w[keep]
    cum = w0 + np.cumsum(w)                        # slope with operators 1..i moving
    prev = np.concatenate([[w0], cum[:-1]])
    r_inv = np.array([w0 * r[i] + np.sum(w[:i + 1] * (r[i] - r[:i + 1])) for i in range(len(r))])
    w_inv = -w / (cum * prev)
    return 1.0 / w0, r_inv, w_inv


@kernel
def bouc_wen_inverse(y, u_prev, h_prev, a, b, g):
    """One sample of the Bouc-Wen compensator: the ``u`` for which the model's output ``u - h`` is ``y``.

    The model is stepped as the plant steps it (:func:`piezo_rt.plant.stage.hysteresis`, explicit in ``h``):
    ``h = h_prev + c du``, ``c = a - b sgn(du) h_prev - g |h_prev|``, ``du = u - u_prev``. Then
    ``u - h = y`` gives ``du (1 - c) = q`` with ``q = y - (u_prev - h_prev)``: ``sgn(du) = sgn(q)`` as
    ``1 - c > 0`` (an invertible model, :func:`bouc_wen_peak_slope` < 1), and ``du = q / (1 - c)``.
    Exact for that discretisation; the plant's finer substeps differ by O(du) (first order).

    Returns
    -------
    u, h : float
        The command and the model's new state.
    """
    q = y - (u_prev - h_prev)
    s = 1.0 if q >= 0.0 else -1.0
    c = a - s * b * h_prev - g * abs(h_prev)
    den = 1.0 - c
    if den < BW_MIN_SLOPE:
        den = BW_MIN_SLOPE
    du = q / den
    return u_prev + du, h_prev + c * du


@kernel
def bouc_wen_into(v, a, b, g, out):
    """``out``: the Bouc-Wen model's output ``v - h`` from rest, one step per sample,
    ``dh = a dv - b |dv| h - g dv |h|`` (the form of :func:`bouc_wen_inverse`)."""
    h = 0.0
    prev = 0.0
    for k in range(v.shape[0]):
        dv = v[k] - prev
        prev = v[k]
        h += a * dv - b * abs(dv) * h - g * dv * abs(h)
        out[k] = v[k] - h


def bouc_wen(v, a, b, g):
    """:func:`bouc_wen_into` into a new array."""
    v = np.ascontiguousarray(v, dtype=float)
    out = np.empty(len(v))
    bouc_wen_into(v, float(a), float(b), float(g), out)
    return out


@kernel
def plays_into(v, thresholds, out):
    """``out[:, j]``: the play operator of ``thresholds[j]`` on ``v`` from rest (0)."""
    for j in range(thresholds.shape[0]):
        y = 0.0
        r = thresholds[j]
        for k in range(v.shape[0]):
            y = play(v[k], y, r)
            out[k, j] = y


def plays(v, thresholds):
    """:func:`plays_into` into a new array, one column per threshold."""
    v = np.ascontiguousarray(v, dtype=float)
    r = np.ascontiguousarray(thresholds, dtype=float)
    out = np.zeros((len(v), r.size))
    plays_into(v, r, out)
    return out


def fit_prandtl_ishlinskii(v, y, thresholds):
    """A Prandtl-Ishlinskii model of the loop ``y(v)`` by non-negative least squares on the play operators
    (``r_0 = 0``: the linear operator, and ``thresholds``), normalised as the feedforward's (Σ weights = 1).

    Returns
    -------
    dict
        ``linear_weight``, ``thresholds_v``, ``weights`` (zero weights dropped), ``gain`` (``Σ θ``: the slope
        with every operator moving), ``residual_rms`` (in the units of ``y``).
    """
    from scipy import optimize          # design-time only: the daemon imports this module, never scipy.optimize

    r = np.concatenate([[0.0], np.asarray(thresholds, dtype=float)])
    P = plays(v, r)
    theta, _ = optimize.nnls(P, np.asarray(y, dtype=float), maxiter=50 * len(r))
    total = float(np.sum(theta))
    keep = theta[1:] > 1e-9 * total
    return {"linear_weight": float(theta[0] / total), "thresholds_v": [float(x) for x in r[1:][keep]],
            "weights": [float(x) for x in theta[1:][keep] / total], "gain": total,
            "residual_rms": float(np.sqrt(np.mean((P @ theta - y) ** 2)))}


def prandtl_ishlinskii_of_bouc_wen(a, b, g, lo_v, hi_v, n=4000):
    """A Prandtl-Ishlinskii fit (:func:`fit_prandtl_ishlinskii`, 15 log-spaced thresholds) of the Bouc-Wen
    ``u - h`` on a large loop ``0 -> hi -> lo -> hi`` and three minor loops shrinking about its middle: the
    feedforward's model when a Bouc-Wen has no inverse. Its linear weight is kept >= 0.01 (the inverse needs
    ``w0 > 0``), the weights rescaled to sum 1 with it."""
    mid, half = 0.5 * (lo_v + hi_v), 0.5 * (hi_v - lo_v)
    corners = [0.0, hi_v, lo_v, hi_v, mid] + [mid + s * half * f for f in (0.5, 0.25, 0.1) for s in (-1.0, 1.0)]
    corners.append(mid)
    seg = n // (len(corners) - 1)
    u = np.concatenate([np.linspace(x0, x1, seg, endpoint=False) for x0, x1 in zip(corners[:-1], corners[1:])])
    grid = np.geomspace(0.005 * (hi_v - lo_v), 0.6 * (hi_v - lo_v), MAX_FIT_OPERATORS)
    fit = fit_prandtl_ishlinskii(u, bouc_wen(u, a, b, g), grid)
    lw = max(fit["linear_weight"], 0.01)
    rest = sum(fit["weights"])
    fit["weights"] = [w * (1.0 - lw) / rest for w in fit["weights"]] if rest > 0 else []
    fit["linear_weight"] = lw if rest > 0 else 1.0
    return fit
