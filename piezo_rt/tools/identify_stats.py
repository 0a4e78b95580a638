"""The uncertainty of a least-squares fit of ``piezo-rt identify`` (docs/identify.md) when its residuals are
correlated: a smooth model error spans many samples (or lines), so ``s² (JᵀJ)⁻¹`` with independent residuals
would understate σ by the square root of the residual's correlation time."""

from __future__ import annotations

import numpy as np


def correlation_time(r):
    """The integrated correlation time of the residual sequence ``r``, in samples: ``1 + 2 Σ_k ρ_k`` summed over
    the initial positive lags (Geyer's initial positive sequence); 1 for white residuals."""
    r = np.asarray(r, dtype=float)
    r = r - r.mean()
    n = len(r)
    if n < 4 or not np.any(r):
        return 1.0
    F = np.fft.rfft(r, 2 * n)
    acf = np.fft.irfft(F * F.conj())[:n]
    rho = acf / acf[0]
    k = np.argmax(rho[1:] <= 0.0) + 1 if np.any(rho[1:] <= 0.0) else n
    return float(max(1.0, 1.0 + 2.0 * np.sum(rho[1:k])))


def covariance(J, r, n_params=None):
    """``s² (JᵀJ)⁻¹ x`` :func:`correlation_time` of ``r``: the parameters' covariance from the Jacobian ``J`` and
    the residuals ``r`` (``s² = Σ r² / (n - p)``)."""
    J = np.asarray(J, dtype=float)
    p = J.shape[1] if n_params is None else n_params
    s2 = float(np.sum(np.asarray(r) ** 2)) / max(len(r) - p, 1)
    return np.linalg.pinv(J.T @ J) * s2 * correlation_time(r)
