"""The frequency response of a discrete-time state-space model: one home for the controller's and the stage's;
and the matrix exponential of the zero-order-hold discretisations (the stage's mode, the observer's ``zoh``).

numpy only: the daemon builds its simulated stage and designs its observer at every start, and importing
scipy.linalg would cost it about 0.3 s of CPU (docs/performance.md, where a start goes).
"""

from __future__ import annotations

import numpy as np

#: the Padé (13, 13) approximant's coefficients and the 1-norm up to which it needs no scaling
#: (Higham, "The scaling and squaring method for the matrix exponential revisited", 2005; scipy's expm)
_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0, 129060195264000.0,
           10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0,
           1.0)
_THETA13 = 5.371920351148152


def _balance(A):
    """``(B, d)`` with ``B = D^-1 A D``, ``D = diag(d)`` of powers of 2 (exact), off-diagonal row and column sums
    brought together (Parlett-Reinsch); a row or column of zeros off the diagonal lets its partner shrink to ~1.

    A zero-order-hold block ``[[A h, B h], [0, 0]]`` of a stiff mode has a 1-norm of hundreds through its ``B``
    column alone; balanced, it needs no squaring and keeps machine precision (``tests/test_stage.py``).
    """
    B = np.array(A, dtype=float)
    n = B.shape[0]
    d = np.ones(n)
    for _ in range(32):
        changed = False
        for i in range(n):
            c = float(np.abs(B[:, i]).sum() - abs(B[i, i]))
            r = float(np.abs(B[i, :]).sum() - abs(B[i, i]))
            if c == 0.0 and r == 0.0:
                continue
            if c == 0.0 or r == 0.0:              # free: only one side is scaled
                f = 2.0 ** -np.round(np.log2(c)) if r == 0.0 else 2.0 ** np.round(np.log2(r))
                if f == 1.0:
                    continue
            else:
                f = 2.0 ** np.round(0.5 * np.log2(r / c))
                if f == 1.0 or c * f + r / f >= 0.95 * (c + r):
                    continue
            B[:, i] *= f
            B[i, :] /= f
            d[i] *= f
            changed = True
        if not changed:
            break
    return B, d


def expm(A):
    """``e^A`` of a small real square matrix: balancing, then scaling and squaring with the Padé (13, 13)
    approximant.

    ``tests/test_lti.py`` checks it against ``scipy.linalg.expm``. A matrix with a non-finite entry gives NaN.
    """
    A = np.asarray(A, dtype=float)
    if A.size == 0 or not np.all(np.isfinite(A)):
        return np.full(A.shape, np.nan)
    A, d = _balance(A)
    return _expm_pade(A) * d[:, None] / d[None, :]


def _expm_pade(A):
    norm = float(np.linalg.norm(A, 1))
    s = max(0, int(np.ceil(np.log2(norm / _THETA13)))) if norm > 0.0 else 0
    A = A / 2.0 ** s
    b = _PADE13
    eye = np.eye(A.shape[0])
    A2 = A @ A
    A4 = A2 @ A2
    A6 = A4 @ A2
    U = A @ (A6 @ (b[13] * A6 + b[11] * A4 + b[9] * A2) + b[7] * A6 + b[5] * A4 + b[3] * A2 + b[1] * eye)
    V = A6 @ (b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 + b[0] * eye
    R = np.linalg.solve(V - U, V + U)
    for _ in range(s):
        R = R @ R
    return R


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
