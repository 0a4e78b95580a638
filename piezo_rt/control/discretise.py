"""Discretisation of continuous state space: the formulas of ``scipy.signal.cont2discrete``.

Written here because importing ``scipy.signal`` costs over a second at daemon
start-up; ``tests/test_observer.py`` checks the result against scipy. numpy only
(the matrix exponential is :func:`piezo_rt.lti.expm`): no scipy.linalg at start-up either.
"""

from __future__ import annotations

import numpy as np

from ..lti import expm

#: methods accepted by :func:`cont2discrete` (scipy.signal.cont2discrete names)
METHODS = ("bilinear", "foh", "zoh", "euler")


def cont2discrete(A, B, C, D, period, method):
    """Discretise ``(A, B, C, D)`` at ``period``.

    Parameters
    ----------
    A, B, C, D : ndarray
    period : float
    method : {'zoh', 'foh', 'bilinear', 'euler'}

    Returns
    -------
    Ad, Bd, Cd, Dd : ndarray
    """
    n, m = A.shape[0], B.shape[1]
    if method == "zoh":
        M = expm(np.block([[A, B], [np.zeros((m, n + m))]]) * period)
        return M[:n, :n], M[:n, n:], C.copy(), D.copy()
    if method == "foh":
        em = np.block([[A * period, B * period, np.zeros((n, m))],
                       [np.zeros((m, n + m)), np.eye(m)],
                       [np.zeros((m, n + 2 * m))]])
        ms = expm(em)
        ms11, ms12, ms13 = ms[:n, :n], ms[:n, n:n + m], ms[:n, n + m:]
        return ms11, ms12 - ms13 + ms11 @ ms13, C.copy(), D + C @ ms13
    if method in ("bilinear", "euler"):
        alpha = 0.5 if method == "bilinear" else 0.0   # generalised bilinear transform
        ima = np.eye(n) - alpha * period * A
        Ad = np.linalg.solve(ima, np.eye(n) + (1.0 - alpha) * period * A)
        Bd = np.linalg.solve(ima, period * B)
        Cd = np.linalg.solve(ima.T, C.T).T
        return Ad, Bd, Cd, D + alpha * C @ Bd
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")
