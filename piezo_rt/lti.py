"""The frequency response of a discrete-time state-space model: one home for the controller's and the stage's."""

from __future__ import annotations

import numpy as np


def frequency_response(A, B, C, D, period_s, f_hz):
    """``C (zI - A)^-1 B + D`` at ``z = exp(j 2π f T)`` for a single-input, single-output model.

    Parameters
    ----------
    A, B, C : ndarray
        ``(n, n)``, ``(n, 1)``, ``(1, n)``.
    D : float
        The direct term.
    period_s : float
        Sample period ``T``.
    f_hz : array_like
        Frequencies; the result has their shape (complex).
    """
    f = np.asarray(f_hz, dtype=float)
    z = np.exp(2j * np.pi * f.ravel() * period_s)
    n = A.shape[0]
    M = z[:, None, None] * np.eye(n) - A            # one (zI - A) per frequency, solved together
    x = np.linalg.solve(M, np.broadcast_to(B.astype(complex), (z.size, n, 1)))
    return ((C @ x)[:, 0, 0] + D).reshape(f.shape)
