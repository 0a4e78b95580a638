"""Offline closed loop: controller + simulated stage, as fast as possible (experiments, tuning).

:func:`simulate` runs the per-sample data path of the hard loop
(sensor volts → nm → error → observer → σ̂ → law → safety → volts) against
the simulated stage with the hardware-timed single-point timing (the command
written in cycle k acts from edge k+1), and records every sample. It is what
``piezo-rt experiment`` and the ``sim_closed_loop`` benchmark run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import metrics
from ..control import controller as ctl
from ..control import layout as cl
from ..control import observer as obs
from ..control import reference as ref
from ..control import safety
from ..jit import kernel
from ..plant import stage as stg


@kernel
def simulate_kernel(n, lp, od, rp, rs, samples, p, s, cs, ss,
                    rec_y, rec_yr, rec_u, rec_sigma, rec_ehat, rec_true, dtrue, record_every):
    """Run ``n`` samples. Returns the sample index of a trip (or n) and the trip code.

    Records every ``record_every``-th sample into the ``rec_*`` arrays (``rec_true``
    holds the noise-free error and its analytic derivatives, nm/s^k).
    """
    r = rec_ehat.shape[1]
    u_prev = 0.0
    j = 0
    for k in range(n):
        # clock edge k: AI sampled, the command written in cycle k-1 becomes active
        ai_v = stg.stage_clock_edge(p, s)
        yr = ref.reference_value(rp, rs, samples)
        trip = safety.check_input(lp, ss, ai_v, 0)
        if trip != 0:
            return k, trip
        y, e, u = ctl.control_step(lp, od, cs, ai_v, yr, u_prev)
        if u != u:
            return k, cl.TRIP_NAN
        u = safety.limit_output(lp, ss, u, u_prev)
        stg.stage_write(p, s, u)
        if k % record_every == 0 and j < rec_y.shape[0]:
            rec_y[j] = y
            rec_yr[j] = yr
            rec_u[j] = u
            rec_sigma[j] = cs[cl.CS_SIGMA]
            for i in range(r):
                rec_ehat[j, i] = cs[cl.CS_EHAT + i]
            stg.clean_position_derivatives(p, s, dtrue)
            for i in range(4):
                rec_true[j, i] = dtrue[i] - ref.reference_derivative(rp, rs, samples, i)
            j += 1
        u_prev = u
        ref.reference_advance(rp, rs)
        # the stage moves over [t_k, t_k+1] with the command active since edge k
        stg.stage_advance(p, s)
    return n, 0


@dataclass
class SimResult:
    """Recorded run: time and signals (recorded samples), trip information."""

    t_s: np.ndarray
    y_nm: np.ndarray
    yr_nm: np.ndarray
    u_v: np.ndarray
    sigma: np.ndarray
    e_hat: np.ndarray
    e_true: np.ndarray
    samples: int
    trip: int

    @property
    def e_nm(self):
        return self.y_nm - self.yr_nm

    def window(self, t0_s, t1_s=np.inf):
        """Mask of the recorded samples in ``[t0, t1)``."""
        return metrics.window(self.t_s, t0_s, t1_s)

    def e_rms_nm(self, t0_s, t1_s=np.inf):
        """RMS of the measured error over ``[t0, t1)``."""
        return metrics.e_rms(self.e_nm[self.window(t0_s, t1_s)])


class Simulation:
    """A configured closed loop on the simulated stage, reusable for several runs."""

    def __init__(self, cfg, observer_design=None):
        self.cfg = cfg
        self.T = cfg.period_s
        self.design = observer_design or ctl.design_observer(cfg)
        self.lam = ctl.surface_lambdas(cfg)
        self.od = obs.pack(self.design, self.lam)
        self.lp = ctl.loop_params(cfg)
        self.stage = stg.build(cfg.stage, cfg.daq, self.T)

    def run(self, duration_s, record_every=1, seed=None):
        """Simulate ``duration_s`` seconds from rest. Returns a :class:`SimResult`."""
        cfg = self.cfg
        n = int(round(duration_s / self.T))
        d = self.design
        r = d.r
        rp, rs, samples = ref.arrays(cfg.reference, self.T)
        s = self.stage.new_state(cfg.stage.seed if seed is None else seed)
        m = (n + record_every - 1) // record_every
        rec = dict(y=np.zeros(m), yr=np.zeros(m), u=np.zeros(m), sigma=np.zeros(m),
                   ehat=np.zeros((m, r)), true=np.zeros((m, 4)))
        cs = ctl.new_state()
        ss = safety.new_state(self.lp)
        k, trip = simulate_kernel(n, self.lp, self.od, rp, rs, samples, self.stage.params, s, cs, ss,
                                  rec["y"], rec["yr"], rec["u"], rec["sigma"], rec["ehat"], rec["true"],
                                  np.zeros(4), record_every)
        t = np.arange(m) * self.T * record_every
        used = (k + record_every - 1) // record_every
        return SimResult(t_s=t[:used], y_nm=rec["y"][:used], yr_nm=rec["yr"][:used], u_v=rec["u"][:used],
                         sigma=rec["sigma"][:used], e_hat=rec["ehat"][:used], e_true=rec["true"][:used],
                         samples=int(k), trip=int(trip))
