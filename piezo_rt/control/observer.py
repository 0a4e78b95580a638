"""LTR observer of the tracking error and its derivatives (eqs. 16-17).

The observer of Yeh, Pan & Shen (2023) estimates the error state
``E = [e, e', ..., e^(r-1)]`` of an r-integrator chain from the measured error
``e`` alone (eq. 16)::

    dÊ/dt = A_r Ê + B_r α u + L_r (e - C_r Ê)

with the loop-transfer-recovery gain ``L_r = Q C_r^T / μ`` and ``Q`` the
stabilising solution of the Riccati equation (eq. 17)::

    Q (A_r + δI)^T + (A_r + δI) Q - Q C_r^T C_r Q / μ + ξ B_r B_r^T = 0.

The paper does not state the time unit of δ, μ, ξ. Here the design is made in
an explicit time unit ``time_unit_s`` (τ): the continuous matrices, ``L`` and
the estimates are in units of τ (``e^(k)`` in nm/τ^k). All of this is design
math, done once with numpy outside the hard loop (the daemon designs at every
start; scipy.linalg would cost it 0.3 s of CPU to import); the per-sample
update is the numba kernel :func:`observer_step`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from ..errors import ObserverDesignError
from ..jit import kernel
from .discretise import METHODS, cont2discrete
from .layout import (MAX_R, OD_AD, OD_BD, OD_CD, OD_DD, OD_LAM, OD_R, OD_SIZE,  # noqa: F401 (re-exported)
                     ST_EHAT, ST_SCRATCH, ST_SIZE, ST_X)

#: The default, chosen by measurement (``tests/test_observer.py``, ``docs/background.md#discretisation``):
#: Tustin keeps ë and e⃛ right for a *sampled* error signal; ZOH assumes a staircase.
DEFAULT_METHOD = "bilinear"
#: Fastest observer pole times the sample period above which the estimates of the
#: higher derivatives degrade (warning); a discrete observer that is not stable is an error,
#: and so is one whose fastest continuous pole lies at or above the Nyquist frequency (the
#: discretisation folds it back: the observer no longer estimates the derivatives it designs).
WARN_POLE_PERIOD = 0.5


def chain_matrices(r):
    """Return ``(A_r, B_r, C_r)`` of the r-integrator chain (eq. 15).

    Parameters
    ----------
    r : int
        Relative degree, ``r >= 1``.

    Returns
    -------
    A : ndarray, shape (r, r)
        Ones on the superdiagonal.
    B : ndarray, shape (r, 1)
        ``[0, ..., 0, 1]^T``.
    C : ndarray, shape (1, r)
        ``[1, 0, ..., 0]``.
    """
    r = int(r)
    if r < 1:
        raise ValueError(f"relative degree r must be >= 1, got {r}")
    A = np.eye(r, k=1)
    B = np.zeros((r, 1))
    B[-1, 0] = 1.0
    C = np.zeros((1, r))
    C[0, 0] = 1.0
    return A, B, C


def riccati_q(r, delta, mu, xi):
    """Solve the observer Riccati equation (eq. 17) for ``Q``.

    Parameters
    ----------
    r : int
        Relative degree.
    delta, mu, xi : float
        δ (1/τ, prescribed stability margin), μ > 0 and ξ > 0 of eq. (17).

    Returns
    -------
    Q : ndarray, shape (r, r)
        Symmetric positive definite solution.

    Notes
    -----
    Solved with numpy alone: the stabilising solution's gain ``L = Q C^T / μ`` is the closed form's
    (:func:`closed_form_gain`), so with ``F = A_r + δI - L C_r`` (stable) eq. (17) reads as the Lyapunov
    equation ``F Q + Q F^T + μ L L^T + ξ B_r B_r^T = 0``, a linear system in the r² entries of ``Q``.
    ``tests/test_observer.py`` checks it against scipy's Riccati solver and its residual.
    """
    A, B, C = chain_matrices(r)
    L = closed_form_gain(r, delta, mu, xi).reshape(r, 1)
    F = A + delta * np.eye(r) - L @ C
    eye = np.eye(r)
    q = np.linalg.solve(np.kron(F, eye) + np.kron(eye, F), -(mu * (L @ L.T) + xi * (B @ B.T)).ravel())
    Q = q.reshape(r, r)
    return 0.5 * (Q + Q.T)


def riccati_residual(Q, r, delta, mu, xi):
    """Residual matrix of eq. (17) for a candidate ``Q`` (zero for the exact solution)."""
    A, B, C = chain_matrices(r)
    Ad = A + delta * np.eye(r)
    return Q @ Ad.T + Ad @ Q - Q @ C.T @ C @ Q / mu + xi * (B @ B.T)


def ltr_gain(r, delta, mu, xi):
    """Observer gain ``L_r = Q C_r^T / μ`` (eq. 17), in units of 1/τ^k.

    Returns
    -------
    L : ndarray, shape (r,)
    """
    _, _, C = chain_matrices(r)
    Q = riccati_q(r, delta, mu, xi)
    return (Q @ C.T / mu).ravel()


def closed_form_poles(r, delta, mu, xi):
    """Observer poles of eq. (17) in closed form, ``p_k = -δ - sqrt(δ² - w_k)``.

    For the integrator chain the filter's spectral factorisation gives
    ``(δ² - s²)^r = -ξ/μ``; the r stable roots shifted by ``-δ`` are the
    poles of ``A_r - L_r C_r``. :func:`riccati_q` builds on them (a Schur-based
    Riccati solver becomes ill-conditioned as ξ grows).

    Returns
    -------
    poles : ndarray of complex, shape (r,)
        In 1/τ, sorted by real part.
    """
    rho = (xi / mu) ** (1.0 / r)
    # 1 + (ξ/μ) G(s) G(-s) = 0 with G(s) = 1/(s - δ)^r gives (δ² - s²)^r = -ξ/μ:
    # w = δ² - s² runs over the r-th roots of -ξ/μ.
    w = rho * np.exp(1j * (np.pi + 2 * np.pi * np.arange(r)) / r)
    p = -delta - np.sqrt(delta**2 - w + 0j)
    # principal sqrt has Re >= 0, so every p has Re <= -δ: the stable branch.
    return np.sort_complex(p)


def closed_form_gain(r, delta, mu, xi):
    """Observer gain from the closed-form poles: the coefficients of prod(s - p_k)."""
    return np.real(np.poly(closed_form_poles(r, delta, mu, xi))[1:])


@dataclass(frozen=True)
class ObserverDesign:
    """A designed and discretised LTR observer.

    Attributes
    ----------
    r : int
        Relative degree.
    time_unit_s : float
        τ, the time unit of the continuous design, in seconds.
    sample_period_s : float
        Sample period in seconds.
    method : str
        Discretisation method (one of :data:`METHODS`).
    L : ndarray, shape (r,)
        Continuous gain in 1/τ^k (eq. 17).
    riccati_residual : float
        Largest entry of the residual of eq. (17) for the ``Q`` behind ``L``.
    alpha : float
        α of eq. (16), in (nm/τ^r)/V; 0 drops the input term.
    poles : ndarray
        Continuous observer poles in 1/τ.
    Ad, Bd, Cd, Dd : ndarray
        Discrete observer ``x+ = Ad x + Bd [e, u]``, ``Ê = Cd x + Dd [e, u]``.
    warnings : tuple of str
        Reasons the design may be poor (sample period long for the observer).
    """

    r: int
    time_unit_s: float
    sample_period_s: float
    method: str
    L: np.ndarray
    riccati_residual: float
    alpha: float
    poles: np.ndarray
    Ad: np.ndarray
    Bd: np.ndarray
    Cd: np.ndarray
    Dd: np.ndarray
    warnings: tuple = ()

    @property
    def poles_hz(self):
        """Continuous observer poles converted to Hz (``|p| / 2π τ``)."""
        return np.abs(self.poles) / (2 * np.pi * self.time_unit_s)

    @property
    def discrete_poles(self):
        """Eigenvalues of ``Ad``."""
        return np.linalg.eigvals(self.Ad)


def continuous_observer(L, alpha, r):
    """State space of eq. (16) with inputs ``[e, u]`` and output ``Ê``.

    Returns
    -------
    A, B, C, D : ndarray
        ``A = A_r - L C_r``, ``B = [L, α B_r]``, ``C = I``, ``D = 0``.
    """
    A_r, B_r, C_r = chain_matrices(r)
    L = np.asarray(L, dtype=float).reshape(r, 1)
    A = A_r - L @ C_r
    B = np.hstack([L, alpha * B_r])
    return A, B, np.eye(r), np.zeros((r, 2))


def discretise(L, alpha, r, period, method=DEFAULT_METHOD):
    """Discretise the observer (eq. 16) at ``period`` (in units of τ).

    Parameters
    ----------
    L : array_like, shape (r,)
        Continuous gain in 1/τ^k.
    alpha : float
        α of eq. (16).
    r : int
        Relative degree.
    period : float
        Sample period in units of τ.
    method : {'bilinear', 'foh', 'zoh', 'euler'}
        Same meaning as in ``scipy.signal.cont2discrete``.

    Returns
    -------
    Ad, Bd, Cd, Dd : ndarray
    """
    if method not in METHODS:
        raise ValueError(f"observer method must be one of {METHODS}, got {method!r}")
    A, B, C, D = continuous_observer(L, alpha, r)
    return tuple(np.ascontiguousarray(m, dtype=np.float64) for m in cont2discrete(A, B, C, D, period, method))


def design(r, delta, mu, xi, time_unit_s, sample_period_s, alpha=0.0, method=DEFAULT_METHOD,
           time_unit_key="controller.time_unit_s"):
    """Design the LTR observer and discretise it at the sample period.

    The same arguments give the same :class:`ObserverDesign` object (the last 32 are kept: the tuner
    runs one controller on every member of its family); its arrays are read, never written.

    Parameters
    ----------
    r : int
        Relative degree of the error dynamics.
    delta, mu, xi : float
        δ, μ, ξ of eq. (17), in the time unit τ.
    time_unit_s : float
        τ in seconds (docs/background.md#time-unit: seconds put the paper's observer at 1.3 Hz,
        milliseconds at 1.3 kHz).
    sample_period_s : float
        Sample period in seconds.
    alpha : float, optional
        α of eq. (16) in (nm/τ^r)/V.
    method : str, optional
        Discretisation method, default :data:`DEFAULT_METHOD`.
    time_unit_key : str, optional
        The config key of τ, named in the error.

    Returns
    -------
    ObserverDesign

    Raises
    ------
    ObserverDesignError
        When the discrete observer is not stable at this sample period, or its fastest
        continuous pole is at or above the Nyquist frequency (``τ <= |p|·T/π``).
    """
    return _design(int(r), float(delta), float(mu), float(xi), float(time_unit_s), float(sample_period_s),
                   float(alpha), method, time_unit_key)


@functools.lru_cache(maxsize=32)
def _design(r, delta, mu, xi, time_unit_s, sample_period_s, alpha, method, time_unit_key):
    """:func:`design`, cached."""
    Q = riccati_q(r, delta, mu, xi)
    L = (Q[:, 0] / mu).copy()                      # L_r = Q C_r^T / μ
    residual = float(np.max(np.abs(riccati_residual(Q, r, delta, mu, xi))))
    A, _, _, _ = continuous_observer(L, alpha, r)
    poles = np.sort_complex(np.linalg.eigvals(A))
    period = sample_period_s / time_unit_s
    Ad, Bd, Cd, Dd = discretise(L, alpha, r, period, method)
    warns = []
    fastest = float(np.max(np.abs(poles)))
    rad = float(np.max(np.abs(np.linalg.eigvals(Ad))))
    fast_hz = fastest / (2 * np.pi * time_unit_s)
    if rad >= 1.0:
        raise ObserverDesignError(
            f"observer unstable with method {method!r} at sample period {sample_period_s:g} s: "
            f"fastest pole {fast_hz:.4g} Hz, |pole|·T = {fastest * period:.3g}, "
            f"discrete spectral radius {rad:.4g} >= 1; raise daq.sample_rate_hz, "
            "lengthen controller.time_unit_s or lower observer.xi")
    nyquist_hz = 0.5 / sample_period_s
    if fast_hz >= nyquist_hz:
        tau_min = fastest * sample_period_s / np.pi        # fast_hz < nyquist_hz  <=>  τ > |pole|·T_s/π
        raise ObserverDesignError(
            f"{time_unit_key}: {time_unit_s:g} is not allowed: must be > {tau_min:.4g} (s) with observer.xi "
            f"{xi:g}: the observer's fastest pole {fast_hz:.4g} Hz is above the Nyquist frequency "
            f"{nyquist_hz:g} Hz (lengthen {time_unit_key}, lower observer.xi or raise daq.sample_rate_hz)")
    if fastest * period > WARN_POLE_PERIOD:
        warns.append(
            f"sample period {sample_period_s:g} s is long for the observer: fastest pole "
            f"{fast_hz:.4g} Hz gives |pole|·T = {fastest * period:.3g} > {WARN_POLE_PERIOD}; "
            "the estimates of the higher derivatives lose accuracy")
    return ObserverDesign(r=int(r), time_unit_s=float(time_unit_s),
                          sample_period_s=float(sample_period_s), method=method, L=L, riccati_residual=residual,
                          alpha=float(alpha), poles=poles, Ad=Ad, Bd=Bd, Cd=Cd, Dd=Dd,
                          warnings=tuple(warns))


# ---- packed form for the per-sample kernels: the layouts live in piezo_rt.control.layout
def pack(design, lam):
    """Pack a discrete observer and the surface ``[λ_0, ..., λ_(r-2)]`` into ``od``.

    Parameters
    ----------
    design : ObserverDesign
    lam : array_like, shape (r-1,)

    Returns
    -------
    od : ndarray, shape (OD_SIZE,)
    """
    r = design.r
    if r > MAX_R:
        raise ValueError(f"relative degree r must be <= {MAX_R}, got {r}")
    od = np.zeros(OD_SIZE)
    od[OD_R] = r
    od[OD_AD:OD_AD + r * r] = design.Ad.ravel()
    od[OD_BD:OD_BD + 2 * r] = design.Bd.ravel()
    od[OD_CD:OD_CD + r * r] = design.Cd.ravel()
    od[OD_DD:OD_DD + 2 * r] = design.Dd.ravel()
    od[OD_LAM:OD_LAM + r - 1] = np.asarray(lam, dtype=float)
    return od


@kernel
def observer_step(od, st, base, e, u):
    """One sample of the discrete observer (eq. 16), in place and allocation-free.

    Writes ``Ê_k = Cd x_k + Dd [e_k, u_k]`` and advances
    ``x_{k+1} = Ad x_k + Bd [e_k, u_k]``.

    Parameters
    ----------
    od : ndarray
        Packed design from :func:`pack`.
    st : ndarray
        State vector holding the observer block at ``base``: ``x`` at
        ``base + ST_X``, work space at ``base + ST_SCRATCH``, and the estimates
        ``Ê = [ê, ê', ..., ê^(r-1)]`` (nm/τ^k) at ``base + ST_EHAT``.
    base : int
        Offset of the block in ``st``.
    e : float
        Measured error at this sample, nm.
    u : float
        Control input over this sample, V (the α·u term; no effect when α = 0).
    """
    r = int(od[OD_R])
    bx = base + ST_X
    if r == 4:  # the paper's case, unrolled: ~3x faster than the generic loops
        x0, x1, x2, x3 = st[bx], st[bx + 1], st[bx + 2], st[bx + 3]
        for i in range(4):
            c = OD_CD + 4 * i
            a = OD_AD + 4 * i
            st[base + ST_EHAT + i] = (od[OD_DD + 2 * i] * e + od[OD_DD + 2 * i + 1] * u + od[c] * x0
                                      + od[c + 1] * x1 + od[c + 2] * x2 + od[c + 3] * x3)
            st[bx + i] = (od[OD_BD + 2 * i] * e + od[OD_BD + 2 * i + 1] * u + od[a] * x0
                          + od[a + 1] * x1 + od[a + 2] * x2 + od[a + 3] * x3)
        return
    for i in range(r):
        acc = od[OD_DD + 2 * i] * e + od[OD_DD + 2 * i + 1] * u
        nxt = od[OD_BD + 2 * i] * e + od[OD_BD + 2 * i + 1] * u
        for j in range(r):
            xj = st[bx + j]
            acc += od[OD_CD + r * i + j] * xj
            nxt += od[OD_AD + r * i + j] * xj
        st[base + ST_EHAT + i] = acc
        st[base + ST_SCRATCH + i] = nxt
    for i in range(r):
        st[bx + i] = st[base + ST_SCRATCH + i]
