"""Sliding variable and sliding-mode control laws (eqs. 19, 20, 27).

All functions are numba kernels, allocation-free, called once per sample by the
hard loop and by the offline simulation.
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel
from .observer import OD_LAM, OD_R


def surface_coefficients(poles_per_tau):
    """λ coefficients of a sliding surface with the given roots.

    Parameters
    ----------
    poles_per_tau : array_like, shape (r-1,)
        Roots of ``s^(r-1) + λ_(r-2) s^(r-2) + ... + λ_0`` in 1/τ.

    Returns
    -------
    lam : ndarray, shape (r-1,)
        ``[λ_0, λ_1, ..., λ_(r-2)]`` (ascending order, as :func:`sliding_variable` uses).
    """
    c = np.real(np.poly(np.asarray(poles_per_tau)))
    return c[1:][::-1].copy()


def surface_poles(lam):
    """Roots of the sliding surface for ``lam = [λ_0, ..., λ_(r-2)]``, in 1/τ."""
    lam = np.asarray(lam, dtype=float)
    return np.roots(np.concatenate([[1.0], lam[::-1]]))


@kernel
def sliding_variable(od, st, ehat, e):
    """Estimated sliding variable σ̂ (eq. 19).

    ``σ̂ = ê^(r-1) + λ_(r-2) ê^(r-2) + ... + λ_1 ê' + λ_0 e``: the measured error
    is used for the zeroth-order term, the observer's estimates for the others
    (the paper's "λ_1 ê" is a typo for the first derivative).

    Parameters
    ----------
    od : ndarray
        Packed observer design with the surface ``[λ_0, ..., λ_(r-2)]``
        (:func:`piezo_rt.control.observer.pack`).
    st : ndarray
        State vector holding the estimates ``[ê, ..., ê^(r-1)]`` at ``ehat``.
    ehat : int
        Offset of the estimates in ``st``.
    e : float
        Measured error, nm.

    Returns
    -------
    float
        σ̂ in nm/τ^(r-1).
    """
    r = int(od[OD_R])
    s = st[ehat + r - 1] + od[OD_LAM] * e
    for k in range(1, r - 1):
        s += od[OD_LAM + k] * st[ehat + k]
    return s


@kernel
def sgn_law(sigma, rho1, rho2):
    """Discontinuous SMC law (eq. 20): ``u = -ρ1 σ̂ - ρ2 sgn(σ̂)``, in V."""
    if sigma > 0.0:
        sg = 1.0
    elif sigma < 0.0:
        sg = -1.0
    else:
        sg = 0.0
    return -rho1 * sigma - rho2 * sg


@kernel
def boundary_layer_law(sigma, rho1, rho2, eps):
    """Boundary-layer SMC law (eq. 27): ``u = -ρ1 σ̂ - ρ2 σ̂ / (|σ̂| + ε)``, in V.

    ``|u| <= ρ1 |σ̂| + ρ2`` for every σ̂, and the law is odd in σ̂.
    """
    return -rho1 * sigma - rho2 * sigma / (abs(sigma) + eps)
