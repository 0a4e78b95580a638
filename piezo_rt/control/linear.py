"""The controller linearised: a discrete state-space model from the error ``e_k`` (nm) to the command ``u_k`` (V).

Inside the boundary layer eq. (27) is linear, ``-(ρ1 + ρ2/ε) σ̂``; with the
observer (eq. 16, its α·u term fed back from the last command), the surface
(eq. 19), the integral term and the notch filters, the law is a linear
system, the same the kernels of :mod:`piezo_rt.control.controller` compute
(``tests/test_linear.py`` checks the two against each other). The
feedforward does not act on stability and is left out; so is the sgn law
(a relay has no linearisation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import lti
from . import filters
from .controller import design_observer, surface_lambdas


@dataclass(frozen=True)
class ControllerModel:
    """``x_{k+1} = A x_k + B e_k``, ``u_k = C x_k + D e_k``, at ``period_s`` (``u = -K(z) e``: K positive feedback)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    period_s: float

    def frequency_response(self, f_hz):
        """``U/E`` at ``f_hz`` (complex, V/nm)."""
        return lti.frequency_response(self.A, self.B, self.C, self.D[0, 0], self.period_s, f_hz)


def linear_controller(cfg, observer_design=None):
    """The linearised controller of ``cfg`` (laws tracking_smc, boundary_layer, pi).

    State: the observer's ``x`` (r), the last command (the α·u input), the
    integral (for a law with one), two per notch. Built by stepping the exactly linear recursion on
    unit vectors, so the matrices are the recursion's.
    """
    c = cfg.controller
    if c.law not in ("tracking_smc", "boundary_layer", "pi"):
        raise ValueError(f"controller.law {c.law!r} has no linearisation (a relay or open loop)")
    d = observer_design or design_observer(cfg)
    r, T = d.r, cfg.period_s
    lam = surface_lambdas(cfg)                      # [λ_0, ..., λ_(r-2)]
    w = np.zeros(r)                                  # σ̂ = w·Ê + λ_0 e
    w[r - 1] = 1.0
    w[1:r - 1] = lam[1:r - 1]
    fl = cfg.filters
    notches = [filters.notch(f, dd, ww, T) for f, dd, ww in zip(fl.notch_hz, fl.notch_depth_db, fl.notch_width_hz)]
    law = c.law
    gain = c.rho1 + c.rho2 / c.eps
    ki = c.ki_v_per_nm_s if law == "tracking_smc" else (c.pi.ki_v_per_nm_s if law == "pi" else 0.0)
    ni = 1 if ki else 0                              # no integral state without an integral (it would be a unit pole)
    n = r + 1 + ni + 2 * len(notches)
    iu, ii = r, r + 1
    nb = r + 1 + ni                                  # first notch state

    def step(x, e):
        xo, u_last = x[:r], x[iu]
        ehat = d.Cd @ xo + d.Dd[:, 0] * e + d.Dd[:, 1] * u_last
        sigma = w @ ehat + lam[0] * e
        u = (-c.pi.kp_v_per_nm * e if law == "pi" else -gain * sigma)
        nx = np.zeros(n)
        if ni:
            integ = x[ii] + ki * e * T
            u -= integ
            nx[ii] = integ
        for j, (b0, b1, b2, a1, a2) in enumerate(notches):
            s0, s1 = x[nb + 2 * j], x[nb + 1 + 2 * j]
            y = b0 * u + s0
            nx[nb + 2 * j] = b1 * u - a1 * y + s1
            nx[nb + 1 + 2 * j] = b2 * u - a2 * y
            u = y
        nx[:r] = d.Ad @ xo + d.Bd[:, 0] * e + d.Bd[:, 1] * u_last
        nx[iu] = u
        return nx, u

    A, B = np.zeros((n, n)), np.zeros((n, 1))
    C, D = np.zeros((1, n)), np.zeros((1, 1))
    for j in range(n):
        ej = np.zeros(n)
        ej[j] = 1.0
        A[:, j], C[0, j] = step(ej, 0.0)
    B[:, 0], D[0, 0] = step(np.zeros(n), 1.0)
    return ControllerModel(A=A, B=B, C=C, D=D, period_s=T)


def closed_loop_poles(plant, ctrl):
    """Poles of the loop ``u = K e``, ``e = y`` (the reference at 0): stable when all lie inside the unit circle."""
    n_p, n_c = plant.A.shape[0], ctrl.A.shape[0]
    A = np.zeros((n_p + n_c, n_p + n_c))
    # plant: z+ = Ap z + Bp u, u = Cc x + Dc Cp z ; controller: x+ = Ac x + Bc Cp z
    A[:n_p, :n_p] = plant.A + plant.B @ ctrl.D @ plant.C
    A[:n_p, n_p:] = plant.B @ ctrl.C
    A[n_p:, :n_p] = ctrl.B @ plant.C
    A[n_p:, n_p:] = ctrl.A
    return np.linalg.eigvals(A)
