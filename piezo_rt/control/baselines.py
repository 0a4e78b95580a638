"""The paper's baselines: the PI controller (Table 2) and the low-pass +
backward-difference differentiator (eq. 26, Fig. 7).
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel
from .discretise import cont2discrete


@kernel
def pi_step(integ_prev, e, kp, ki, period_s, u_min, u_max):
    """One sample of a PI controller with conditional-integration anti-windup.

    ``u = -(K_P e + I)``, ``I += K_I e T`` unless that would drive a saturated
    output further into saturation.

    Parameters
    ----------
    integ_prev : float
        The integral term ``I`` in V before this sample.
    e : float
        Error ``y - y_r`` in nm.
    kp : float
        Proportional gain, V/nm.
    ki : float
        Integral gain, V/(nm·s).
    period_s : float
        Sample period, s.
    u_min, u_max : float
        Output range, V (for anti-windup only; the safety chain clamps).

    Returns
    -------
    u : float
        Command in V.
    integ : float
        The integral term after this sample, V.
    """
    integ = integ_prev + ki * e * period_s
    u = -(kp * e + integ)
    if (u > u_max and e < 0.0) or (u < u_min and e > 0.0):
        integ = integ_prev
        u = -(kp * e + integ)
    return u, integ


def lowpass_differentiator_design(q_rad_s, period_s, order=3):
    """Discrete low-pass ``F(s) = (q/(s+q))^order`` of eq. (26), by ZOH.

    Returns
    -------
    b, a : ndarray
        Transfer-function coefficients in z^-1.
    """
    # controllable canonical form of q^n / (s + q)^n
    den = np.real(np.poly([-q_rad_s] * order))
    A = np.zeros((order, order))
    A[0, :] = -den[1:]
    A[1:, :-1] = np.eye(order - 1)
    B = np.zeros((order, 1))
    B[0, 0] = 1.0
    C = np.zeros((1, order))
    C[0, -1] = q_rad_s**order
    Ad, Bd, Cd, Dd = cont2discrete(A, B, C, np.zeros((1, 1)), period_s, "zoh")
    # SISO: C adj(zI - A) B = det(zI - A + B C) - det(zI - A)
    a = np.real(np.poly(Ad))
    b = np.real(np.poly(Ad - Bd @ Cd)) - a + Dd[0, 0] * a
    return b, a


@kernel
def lowpass_difference_step(b, a, zi, prev, e, period_s, out):
    """Low-pass filter then backward differences (eq. 26), one sample.

    ``ē = F(z) e``, ``ē' = (ē_k - ē_{k-1})/T``, and so on: each order is the
    backward difference of the one below.

    Parameters
    ----------
    b, a : ndarray
        Low-pass coefficients from :func:`lowpass_differentiator_design`.
    zi : ndarray, shape (len(a) - 1,)
        Direct-form II transposed filter state.
    prev : ndarray, shape (n,)
        Previous estimates of orders 0..n-1 (modified in place).
    e : float
        Error sample, nm.
    period_s : float
        Sample period, s.
    out : ndarray, shape (n,)
        Output: estimates of orders 0..n-1, nm/s^k.
    """
    # direct-form II transposed, a[0] == 1
    y = b[0] * e + zi[0]
    m = zi.shape[0]
    for i in range(m - 1):
        zi[i] = b[i + 1] * e + zi[i + 1] - a[i + 1] * y
    zi[m - 1] = b[m] * e - a[m] * y
    out[0] = y
    for k in range(1, out.shape[0]):
        out[k] = (out[k - 1] - prev[k - 1]) / period_s
    for k in range(out.shape[0]):
        prev[k] = out[k]
