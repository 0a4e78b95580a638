"""Prandtl-Ishlinskii hysteresis: the play operator, and the model's exact inverse.

The simulated stage (:mod:`piezo_rt.plant.stage`) and the feedforward
(:mod:`piezo_rt.control.controller`) share the operator; the identification
(:mod:`piezo_rt.tools.identify`) fits its weights.
"""

from __future__ import annotations

import numpy as np

from .jit import kernel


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
