"""The closed loop offline, as fast as the CPU allows: the hard loop itself on the simulated backend.

:func:`simulate` runs :func:`piezo_rt.runtime.loop.hard_loop` — the very function
the daemon runs, late samples, fault drills, trips and the ramp to 0 V
included — with the simulated backend's virtual clock and a telemetry ring
large enough for the whole run, and returns the recorded samples. What the
experiments and the tuning measure is what runs on the rig.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import config as C
from .. import metrics
from ..control import layout as cl
from ..control import reference as ref
from ..jit import kernel
from ..plant import stage as stg
from . import layout as rl
from .loop import SimulatedRun
from .ring import Ring
from .simdaq import BF_S, BF_SIZE, sim_read, sim_wait, sim_write
from .summary import judge_records


@dataclass
class Record:
    """A simulated run: every sample's signals (telemetry fields), and how it ended.

    Attributes
    ----------
    cfg : Config
    t_s, y_nm, yr_nm, e_nm, u_v, sigma : ndarray
        Per sample (clock time, position, reference, error, command, σ̂).
    e_hat : ndarray, shape (n, 4)
        The observer's estimates, nm/τ^k.
    flags : ndarray of int
        Telemetry flag bits (:data:`piezo_rt.control.layout.FLAG_NAMES`).
    trip : int
        Trip code (0: none; ``TRIP_STOP`` is the end of the run, not a trip).
    trip_t_s : float
        When the trip began the ramp (NaN without one).
    """

    cfg: object
    t_s: np.ndarray
    y_nm: np.ndarray
    yr_nm: np.ndarray
    e_nm: np.ndarray
    u_v: np.ndarray
    sigma: np.ndarray
    e_hat: np.ndarray
    flags: np.ndarray
    trip: int
    trip_t_s: float

    @property
    def tripped(self):
        """Whether a safety trip ended the run."""
        return self.trip not in cl.TRIPS_NORMAL

    def window(self, t0_s, t1_s=np.inf):
        """Mask of the tracking samples (no ramp) in ``[t0, t1)``."""
        return metrics.window(self.t_s, t0_s, t1_s) & ((self.flags & cl.FLAG_RAMP) == 0)

    def e_rms_nm(self, t0_s, t1_s=np.inf):
        """RMS of the measured error over ``[t0, t1)``; infinite after a trip."""
        return math.inf if self.tripped else metrics.e_rms(self.e_nm[self.window(t0_s, t1_s)])

    def judge(self, t0_s, t1_s=np.inf, reference_period_s=None):
        """The figures of :func:`piezo_rt.metrics.judge` over ``[t0, t1)``, with the trip.

        After a trip, the figures are those of the samples before it (why it tripped), e_rms infinite.
        ``reference_period_s``: the reference's period (default from ``reference:``; a trajectory given as
        ``samples`` has none there).
        """
        m = self.window(t0_s, t1_s)
        if self.tripped:
            m = self.window(min(t0_s, 0.5 * self.trip_t_s), self.trip_t_s)
        late = metrics.after((self.flags & (cl.FLAG_LATE | cl.FLAG_RESUME)) != 0, self.cfg.period_s)
        out = judge_records(self.e_nm[m], self.u_v[m], self.yr_nm[m], self.flags[m], self.t_s[m], self.cfg.period_s,
                            reference_period_s or ref.period_s(self.cfg.reference), disturbed=late[m])
        out["trip"] = cl.trip_message(self.trip, self.cfg) if self.tripped else None
        if self.tripped:
            out["e_rms_nm"] = math.inf
            out["trip_t_s"] = self.trip_t_s
        return out


def simulate(cfg, duration_s, faults="", samples=None, seed=None, od=None):
    """Run the hard loop for ``duration_s`` on the simulated stage of ``cfg``, from rest. Returns a :class:`Record`.

    Parameters
    ----------
    cfg : Config
    duration_s : float
        Clock time to run (then the ramp to 0 V, recorded too).
    faults : str, optional
        Fault drills (``PIEZO_RT_SIM_FAULTS`` syntax: ``missed@N:M``, ``stalls@N:M:P:K``, ...).
    samples : ndarray, optional
        Reference samples (kind ``file``) instead of ``reference.file``.
    seed : int, optional
        The stage's noise seed (default ``stage.seed``).
    od : ndarray, optional
        A design vector (default from ``cfg``).
    """
    over = {"daq.backend": "sim", "daq.clock": "virtual"}
    if seed is not None:
        over["stage.seed"] = int(seed)
    cfg = C.replace(cfg, **over)
    n = int(round(duration_s / cfg.period_s))
    extra = int(cfg.safety.ramp_down_s / cfg.period_s) + 64
    ring = Ring(n + extra)
    run = SimulatedRun(cfg, n, ring=ring, od=od, faults=faults, samples=samples)
    run.ctl[rl.C_BACKPRESSURE] = 0
    run()
    rows = ring.data[:int(ring.idx[rl.I_WRITTEN])]
    trip = int(run.ctl[rl.C_TRIP])
    if trip not in cl.TRIPS_NORMAL:
        trip_t = float(rows[int(run.ctl[rl.C_RAMP_START]), rl.F_T_S])
    else:
        trip_t = math.nan
    ehat = rows[:, rl.F_E_HAT0:rl.F_E_HAT3 + 1]
    return Record(cfg=cfg, t_s=rows[:, rl.F_T_S].copy(), y_nm=rows[:, rl.F_Y_NM].copy(),
                  yr_nm=rows[:, rl.F_YR_NM].copy(), e_nm=rows[:, rl.F_E_NM].copy(), u_v=rows[:, rl.F_U_V].copy(),
                  sigma=rows[:, rl.F_SIGMA_HAT].copy(), e_hat=ehat.copy(),
                  flags=rows[:, rl.F_FLAGS].astype(np.int64), trip=trip, trip_t_s=trip_t)


class Simulation:
    """A configured closed loop on the simulated stage, reusable for several runs.

    Parameters
    ----------
    cfg : Config
    observer_design : ObserverDesign, optional
        Use this observer instead of designing the config's.
    """

    def __init__(self, cfg, observer_design=None):
        from .learning_design import design_vector
        self.cfg = cfg
        self.od = design_vector(cfg, observer_design)

    def run(self, duration_s, seed=None, faults="", samples=None):
        """Simulate ``duration_s`` seconds from rest. Returns a :class:`Record`."""
        return simulate(self.cfg, duration_s, faults=faults, samples=samples, seed=seed, od=self.od)


@kernel
def _replay(bi, bf, u, clean):
    """Drive the simulated backend with the commands ``u`` (same timing as the loop); the noise-free position."""
    s = bf[BF_S:BF_SIZE]
    for k in range(u.shape[0]):
        sim_wait(bi, bf)
        sim_read(bi, bf)
        clean[k] = s[stg.S_PS_NM]
        sim_write(bi, bf, u[k])


def clean_position(record):
    """The sensed position of a run's stage without sensor noise and AI quantisation (nm), by replaying its commands.

    The stage is deterministic and the noise only enters the measurement, so the
    same commands move it the same way (for runs without fault drills).
    """
    from .simdaq import SimBackend
    cfg = record.cfg
    be = SimBackend(C.replace(cfg, **{"daq.clock": "virtual"}), faults="")
    _, bi, bf = be.open()
    clean = np.zeros(len(record.u_v))
    _replay(bi, bf, np.ascontiguousarray(record.u_v), clean)
    return clean
