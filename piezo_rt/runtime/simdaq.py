"""Simulated DAQ backend: the simulated stage behind the hard loop's I/O protocol.

Two clocks:

``virtual``
    Each wait advances the stage by one sample period at once: as fast as the
    CPU allows, deterministic.
``realtime``
    Each wait sleeps until the next sample-clock edge with an absolute
    ``clock_nanosleep`` on CLOCK_MONOTONIC (``daq.wait_mode: wait_for_interrupt``)
    or spins on the clock (``wait_mode: poll``, as DAQmx's poll mode). When the loop is late the clock
    does not slow down, as with HWTSP: the missed edges are counted, the stage
    advances through them with the output held, and the deadline skips ahead.

I/O protocol (:mod:`piezo_rt.runtime.backend`): ``sim_wait(bi, bf) -> status``
(sets ``bi[IO_LATE]`` to the late/missed edges of this cycle),
``sim_read(bi, bf) -> volts``, ``sim_write(bi, bf, v) -> status``. A trigger line (``daq.trigger``) has no
output here: its level is in the telemetry's ``flags`` (``FLAG_TRIGGER``), and the line's name is checked
for its syntax only (when the config is validated).

Fault drills for tests and commissioning, from the environment variable
``PIEZO_RT_SIM_FAULTS`` (comma list, cycles counted from 0):
``nan@N`` (the read of cycle N is NaN), ``range@N`` (the read from cycle N on is
11 V), ``missed@N:M`` (cycle N misses M clock edges: a stall of M periods),
``stalls@N:M:P:K`` (K stalls of M edges, every P cycles from cycle N).
"""

from __future__ import annotations

import os

import numpy as np

from ..jit import kernel
from ..plant import stage as stg
from . import clock
from .backend import Backend
from ..control import trigger
from .layout import BACKEND_SIM, BI_RESERVED, IO_EDGE_NS, IO_LATE, IO_RESERVED, IO_STATUS, IO_TRIGGER, IO_TRIGGER_SIZE

CLOCK_VIRTUAL, CLOCK_REALTIME = 0, 1
# bi layout, after the I/O protocol's slots
(BI_CLOCK, BI_FN_GETTIME, BI_FN_SLEEP, BI_PERIOD_NS, BI_DEADLINE_NS, BI_TS_SEC, BI_TS_NSEC, BI_CYCLE,
 BI_MISSED, BI_FAULT_NAN_AT, BI_FAULT_RANGE_AT, BI_STALL_AT, BI_STALL_N, BI_POLL, BI_STALL_EVERY, BI_STALL_COUNT) = \
    range(BI_RESERVED, BI_RESERVED + 16)
BI_SIZE = BI_RESERVED + 16
# bf layout
BF_AI_V = IO_RESERVED
BF_P = 8
BF_S = BF_P + stg.P_SIZE
BF_SIZE = BF_S + stg.S_SIZE
NO_FAULT = -1


def parse_faults(text):
    """``nan@N,range@N,missed@N:M`` into a dict (``ValueError`` naming the bad item)."""
    out = {}
    for item in filter(None, (t.strip() for t in (text or "").split(","))):
        try:
            name, at = item.split("@")
            if name == "missed":
                n, m = at.split(":")
                out["stalls"] = (int(n), int(m), 1, 1)
            elif name == "stalls":
                n, m, every, count = at.split(":")
                out["stalls"] = (int(n), int(m), int(every), int(count))
                if int(every) < 1 or int(m) < 0 or int(count) < 0:
                    raise ValueError
            elif name in ("nan", "range"):
                out[name] = int(at)
            else:
                raise ValueError
        except ValueError:
            raise ValueError(f"PIEZO_RT_SIM_FAULTS: {item!r} is not allowed: use nan@N, range@N, missed@N:M or "
                             "stalls@N:M:P:K") from None
    return out


@kernel
def now_ns(bi):
    """CLOCK_MONOTONIC in ns (through the address in ``bi``)."""
    clock.c_clock_gettime(bi[BI_FN_GETTIME], clock.CLOCK_MONOTONIC, bi.ctypes.data + 8 * BI_TS_SEC)
    return bi[BI_TS_SEC] * 1000000000 + bi[BI_TS_NSEC]


@kernel
def _tick(bf):
    p = bf[BF_P:BF_S]
    s = bf[BF_S:BF_SIZE]
    bf[BF_AI_V] = stg.stage_tick(p, s)


@kernel
def sim_wait(bi, bf):
    """Wait for the next clock edge; advance the stage through every edge that passed."""
    cyc = bi[BI_CYCLE]
    extra = 0
    if bi[BI_CLOCK] == CLOCK_REALTIME:
        period = bi[BI_PERIOD_NS]
        deadline = bi[BI_DEADLINE_NS] + period
        now = now_ns(bi)
        if now < deadline:
            if bi[BI_POLL] != 0:            # wait mode poll: spin on the clock (one core, lowest latency)
                while now < deadline:
                    now = now_ns(bi)
            else:                           # wait mode wait_for_interrupt: sleep until the edge
                bi[BI_TS_SEC] = deadline // 1000000000
                bi[BI_TS_NSEC] = deadline % 1000000000
                clock.c_clock_nanosleep(bi[BI_FN_SLEEP], clock.CLOCK_MONOTONIC, clock.TIMER_ABSTIME,
                                        bi.ctypes.data + 8 * BI_TS_SEC, 0)
            late = 0
        else:
            extra = (now - deadline) // period
            deadline += extra * period
            late = 1 + extra
        bi[BI_DEADLINE_NS] = deadline
        bi[IO_EDGE_NS] = deadline
    else:
        late = 0
    d = cyc - bi[BI_STALL_AT]
    if bi[BI_STALL_COUNT] > 0 and d >= 0 and d % bi[BI_STALL_EVERY] == 0 and d // bi[BI_STALL_EVERY] < bi[BI_STALL_COUNT]:
        extra += bi[BI_STALL_N]      # a stall of N periods: the cycle is late and N edges passed unseen
        late = (late if late > 0 else 1) + bi[BI_STALL_N]
    for _ in range(extra):  # HWTSP: the clock keeps running, the output is held
        _tick(bf)
    _tick(bf)
    bi[BI_MISSED] += extra
    bi[IO_LATE] = late
    bi[BI_CYCLE] = cyc + 1
    return 0


@kernel
def sim_read(bi, bf):
    """The AI sample of this edge, V."""
    cyc = bi[BI_CYCLE] - 1
    bi[IO_STATUS] = 0
    if cyc == bi[BI_FAULT_NAN_AT]:
        return np.nan
    if bi[BI_FAULT_RANGE_AT] != NO_FAULT and cyc >= bi[BI_FAULT_RANGE_AT]:
        return 11.0
    return bf[BF_AI_V]


@kernel
def sim_write(bi, bf, v):
    """Write the AO value: active from the next edge."""
    stg.stage_write(bf[BF_P:BF_S], bf[BF_S:BF_SIZE], v)
    return 0


class SimBackend(Backend):
    """The simulated DAQ: stage model + clock behind the hard loop's protocol.

    Parameters
    ----------
    cfg : Config
        Uses ``daq`` (rate, clock, ranges) and ``stage``.
    faults : str, optional
        Fault drills; default from ``PIEZO_RT_SIM_FAULTS``.
    """

    kind = BACKEND_SIM
    BI_SIZE = BI_SIZE
    BF_SIZE = BF_SIZE

    def __init__(self, cfg, faults=None):
        self.cfg = cfg
        self.model = stg.build(cfg.stage, cfg.daq, cfg.period_s)
        self.faults = parse_faults(os.environ.get("PIEZO_RT_SIM_FAULTS", "") if faults is None else faults)
        self.bi = np.zeros(BI_SIZE, dtype=np.int64)
        self.bf = np.zeros(BF_SIZE)

    def open(self):
        """Reset the stage and the clock; returns ``(kind, bi, bf)``."""
        bi, bf = self.bi, self.bf
        bi[:] = 0
        bi[BI_CLOCK] = CLOCK_REALTIME if self.cfg.daq.clock == "realtime" else CLOCK_VIRTUAL
        bi[BI_FN_GETTIME], bi[BI_FN_SLEEP] = clock.addresses()
        bi[BI_PERIOD_NS] = int(round(1e9 / self.cfg.daq.sample_rate_hz))
        bi[BI_POLL] = 1 if self.cfg.daq.wait_mode == "poll" else 0
        bi[BI_FAULT_NAN_AT] = self.faults.get("nan", NO_FAULT)
        bi[BI_FAULT_RANGE_AT] = self.faults.get("range", NO_FAULT)
        bi[BI_STALL_AT], bi[BI_STALL_N], bi[BI_STALL_EVERY], bi[BI_STALL_COUNT] = \
            self.faults.get("stalls", (NO_FAULT, 0, 1, 0))
        trigger.configure(bi[IO_TRIGGER:IO_TRIGGER + IO_TRIGGER_SIZE], self.cfg.daq.trigger)   # its level: telemetry
        bf[:] = 0.0
        bf[BF_P:BF_S] = self.model.params
        bf[BF_S:BF_SIZE] = self.model.new_state(self.cfg.stage.seed)
        return self.checked(bi, bf)

    def start_clock(self):
        """Start the sample clock now (realtime mode): the first edge is one period away."""
        self.bi[BI_DEADLINE_NS] = now_ns(self.bi)

    @property
    def last_output_v(self):
        """The AO value most recently written (pending or active), V."""
        return float(self.bf[BF_S + stg.S_AO_PENDING_V])

    def write_zero_on_demand(self):
        """Put 0 V on the (simulated) AO at once."""
        stg.stage_write(self.bf[BF_P:BF_S], self.bf[BF_S:BF_SIZE], 0.0)

    def close(self):
        """Nothing to release."""
