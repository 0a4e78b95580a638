"""What the daemon reports: ``status``, the metrics over its telemetry ring, the learned table, the summary.

:class:`Report` is the reporting half of :class:`piezo_rt.daemon.process.Daemon` (which derives from it):
its methods read the loop's arrays and the ring through the daemon's attributes, and never write them,
except :meth:`Report.learning_table` loading a saved table back (between two samples, as ``set`` does).
"""

from __future__ import annotations

from __future__ import annotations
import logging
import os
import time

import numpy as np

from .. import metrics
from ..control import layout as cl
from ..control import reference as ref
from ..errors import RequestError
from ..runtime import layout as rl
from ..runtime.summary import judge_records, window_metrics
from . import sched

log = logging.getLogger("piezo_rt.daemon")


def latency_percentiles(hist):
    """p50, p99, p99.9 and max (µs) of a 1 µs-bin histogram (last bin = overflow)."""
    hist = hist.copy()            # the loop goes on counting: work on one snapshot
    n = int(hist.sum())
    if n == 0:
        return {"p50": None, "p99": None, "p99_9": None, "max": None}
    c = np.cumsum(hist)
    out = {}
    for name, q in (("p50", 0.5), ("p99", 0.99), ("p99_9", 0.999)):
        out[name] = float(np.searchsorted(c, q * n))
    out["max"] = float(np.nonzero(hist)[0][-1])
    return out


class Report:
    """``status``, ``metrics``, the learned table and the summary of a :class:`~piezo_rt.daemon.process.Daemon`."""

    def _tracking_rows(self, n):
        """The last ``n`` rows of the ring before the ramp to 0 V (fewer if the ring holds fewer)."""
        extra = int(self.cfg.safety.ramp_down_s * self.cfg.daq.sample_rate_hz) + 4     # the ramp and its hold
        rows = self.ring.tail(min(n + extra, self.ring.data.shape[0] - 1))
        if len(rows) == 0:
            return rows
        flags = rows[:, rl.F_FLAGS].astype(np.int64)
        return rows[(flags & cl.FLAG_RAMP) == 0][-n:]

    def metrics(self):
        """The figures of the last ``daemon.metrics_window_s`` of tracking (ring), or None before any.

        e_rms, e_percent and the latency are the window's. The spectral figures and the limit-cycle
        verdict (:func:`piezo_rt.metrics.judge`) need whole periods of the reference to tell its own error
        from an oscillation: they are taken over at least two of them (``limit_cycle_window_s``), and
        ``limit_cycle`` is None while the ring holds fewer (early in a run, or a period longer than half of
        ``daemon.ring_seconds``), or while missed edges leave less than half of the window judged
        (``judged_fraction``); ``limit_cycle_reason`` then says which.
        """
        rate = self.cfg.daq.sample_rate_hz
        cap = self.ring.data.shape[0] - 1
        n = int(self.cfg.daemon.metrics_window_s * rate)
        rows = self._tracking_rows(min(n, cap))
        if len(rows) == 0:
            return None
        e = rows[:, rl.F_E_NM]
        ok = np.isfinite(e)
        span = float(np.ptp(rows[ok, rl.F_YR_NM])) if ok.any() else 0.0   # the reference's, over the window
        out = window_metrics(rows, span_nm=span if span > 0 else np.nan).as_dict()
        if not np.isfinite(out["e_percent"]):
            out["e_percent"] = None                  # a constant reference has no span
        out["reference_span_nm"] = span
        period = self._reference_period_s()
        n_lc = max(n, int(np.ceil(2 * period * rate))) if period else n
        wide = self._tracking_rows(min(n_lc, cap)) if n_lc > n else rows
        wide = wide[wide[:, rl.F_T_S] >= self.cfg.experiment.settle_s]     # as the experiments: no start-up
        if len(wide) < 4:
            wide = rows
        e = wide[:, rl.F_E_NM]
        ok = np.isfinite(e)
        judged = judge_records(e[ok], wide[ok, rl.F_U_V], wide[ok, rl.F_YR_NM], wide[ok, rl.F_FLAGS],
                               wide[ok, rl.F_T_S], self.cfg.period_s, period)
        out.update({k: judged[k] for k in ("slew_limited_fraction", "u_hf_rms_v", "error_peak_hz", "error_peak_nm",
                                           "oscillation_hz", "oscillation_nm", "limit_cycle", "limit_cycle_reason",
                                           "judged_fraction")})
        t = wide[:, rl.F_T_S]
        judged_s = float(t[-1] - t[0]) + self.cfg.period_s
        if period and judged_s < 2 * period - 0.5 * self.cfg.period_s:
            out.update(oscillation_hz=None, oscillation_nm=None, limit_cycle=None,
                       limit_cycle_reason="the ring holds less than two reference periods of tracking yet")
        out["limit_cycle_window_s"] = judged_s
        return out

    def _reference_period_s(self):
        if self.cfg.reference.kind == "file":
            t = self.trajectory
            return t["samples"] / t["rate_hz"] if t else None
        try:
            return ref.period_s(self.cfg.reference)
        except (OSError, ValueError):
            return None

    def _run_e_rms(self):
        """e_rms over the run after ``experiment.settle_s``, ramp excluded: from the loop's own sums.

        A run shorter than the settling time has no such samples: then the last
        metrics window's (from the ring), or None before any tracking.
        """
        n = int(self.ctl[rl.C_TRACK_N])
        if n:
            return float(np.sqrt(self.st[rl.T_E2_SUM] / n))
        m = self.metrics()
        return m["e_rms_nm"] if m else None

    def state_status(self):
        """``status`` with ``only: state``: the state, the counters, the uptime, the trip and the telemetry file,
        none of the figures over the ring (a full ``status`` judges the ring: tens of ms). What ``start`` polls
        while the daemon starts and settles."""
        c = self.ctl
        return {
            "state": rl.STATE_NAMES.get(int(c[rl.C_STATE]), "?"), "pid": os.getpid(),
            "backend": self.cfg.daq.backend, "clock": self.cfg.daq.clock, "config": self.config_path,
            "law": self.cfg.controller.law, "sample_rate_hz": self.cfg.daq.sample_rate_hz,
            "samples": int(c[rl.C_SAMPLES]), "late": int(c[rl.C_LATE]), "missed": int(c[rl.C_MISSED]),
            "resumes": int(c[rl.C_RESUMES]), "warnings": int(c[rl.C_WARNINGS]),
            "missed_warning": sched.missed_edges_warning(int(c[rl.C_MISSED]), int(c[rl.C_EDGES]), self.cfg.daemon,
                                                         self.cfg.daq.clock),
            "trip": self.trip_reason(), "trip_capture": self.trip_capture,
            "telemetry": self.writer.path if self.writer else None,
            "uptime_s": time.time() - self.started_at if self.started_at else 0.0,
        }

    def status(self):
        c = self.ctl
        m = self.metrics()
        n = int(c[rl.C_TRACK_N])
        figures = ("e_rms_nm", "e_percent", "reference_span_nm", "slew_limited_fraction", "u_hf_rms_v", "error_peak_hz",
                   "error_peak_nm", "oscillation_hz", "oscillation_nm", "limit_cycle", "limit_cycle_reason",
                   "judged_fraction", "limit_cycle_window_s")
        return {
            **self.state_status(),
            **{k: (m[k] if m else None) for k in figures},
            "window_s": self.cfg.daemon.metrics_window_s,
            "run_e_rms_nm": self._run_e_rms(),
            "run_slew_limited_fraction": float(c[rl.C_SLEW_N]) / n if n else None,
            "run_u_hf_rms_max_v": float(self.st[rl.T_UHF_MAX_V]),
            **self._chatter(), "e_hf_rms_nm": float(np.sqrt(self.st[rl.T_EHF_MS_NM2])),
            "output_v": float(self.st[rl.T_U_V]), "y_nm": float(self.st[rl.T_Y_NM]),
            "yr_nm": float(self.st[rl.T_YR_NM]),
            "telemetry_overruns": int(self.ring.idx[rl.I_OVERRUNS]),
            "telemetry_writer": self.writer.status() if self.writer else None,
            "latency_us": latency_percentiles(self.hist), "rt_warnings": self.rt_warnings,
            "reference": self._reference_status(), "trajectory": self._trajectory_status(), **self._motion_status(),
            "streams": self.hub.subscribers if self.hub else 0,
            "stream_queues": self.hub.queues() if self.hub else [],
            "learning": self._learning_status(),
            "loop_busy_ns": int(c[rl.C_BUSY_NS]),
            "loop_busy_ns_per_sample": float(c[rl.C_BUSY_NS]) / int(c[rl.C_SAMPLES]) if c[rl.C_SAMPLES] else None,
        }

    def _chatter(self):
        """Chatter (metrics.CHATTER_*): the oscillation trip's signal, the command's rms above 1 kHz, above half
        of ``safety.max_u_hf_rms_v`` for more than 0.5 s: ``chatter`` now, how long now, the run's longest."""
        now_s, max_s = float(self.st[rl.T_CHATTER_S]), float(self.st[rl.T_CHATTER_MAX_S])
        return {"chatter": now_s > metrics.CHATTER_S, "chatter_s": now_s, "run_chatter_max_s": max_s,
                "chatter_level_v": metrics.CHATTER_FRACTION * self.cfg.safety.max_u_hf_rms_v}

    def _learning_status(self):
        """The learned feedforward (controller.learning): None when not enabled. ``off``: why it does not learn the
        reference set at run time (a move, a step; None when it learns); ``designs``: the learning blocks designed
        for references set at run time; ``period_s``: the period it learns."""
        od = getattr(self, "od", None)
        off = getattr(self, "_learning_off", None)
        if od is None or getattr(self, "cs", None) is None or (od[cl.OD_L_ON] == 0.0 and off is None):
            return None
        cs, on = self.cs, od[cl.OD_L_ON] != 0.0
        return {"active": bool(on and cs[cl.CS_L_ACTIVE]), "periods_learned": int(cs[cl.CS_L_PERIODS]),
                "last_period_e_rms_nm": float(cs[cl.CS_L_LAST_E_NM]) if on else None,
                "table_harmonics": int(od[cl.OD_L_NH]) if on else 0,
                "period_s": float(self.cfg.period_s / od[cl.OD_L_DX]) if on else None,
                "resets": int(cs[cl.CS_L_RESETS]), "correction_v": float(cs[cl.CS_L_CORR_V]),
                "off": None if on else off, "designs": int(getattr(self, "_learning_blocks", 0))}

    def learning_table(self, load=None):
        """``learning``: the learned table (harmonics and their amplitudes, V) with the reference it belongs to;
        with ``load`` (such a reply), the table is written back for the same reference (refused otherwise)."""
        od, cs = self.od, self.cs
        if od[cl.OD_L_ON] == 0.0:
            off = getattr(self, "_learning_off", None)
            raise RequestError(f"learning: off for this reference ({off})" if off else
                               "learning: controller.learning is not enabled", key="controller.learning.enabled")
        nh = int(od[cl.OD_L_NH])
        sig = [float(v) for v in od[cl.OD_L_RP:cl.OD_L_RP + ref.RP_SIZE]]
        harm = [int(v) for v in od[cl.OD_L_HARM:cl.OD_L_HARM + nh]]
        if load is not None:
            try:
                ok = (list(map(float, load["reference"])) == sig and list(map(int, load["harmonics"])) == harm)
                tab = np.asarray(load["table_v"], dtype=float).reshape(nh, 2)
            except (KeyError, TypeError, ValueError):
                raise RequestError("learning: load needs the reply of a learning request (reference, harmonics, "
                                   "table_v)", key="load") from None
            if not ok or not cs[cl.CS_L_ACTIVE]:
                raise RequestError("learning: the table is for another reference or tuning: not loaded", key="load",
                                   allowed="a table saved for this reference")
            total = float(np.abs(tab[:, 0] + 1j * tab[:, 1]).sum())
            if not np.all(np.isfinite(tab)) or total > od[cl.OD_L_BOUND_V]:
                raise RequestError(f"learning: the table's Σ|C| {total:g} V is not allowed: must be finite and <= "
                                   f"{od[cl.OD_L_BOUND_V]:g} V (controller.learning.bound_fraction)", key="load")
            cs[cl.CS_L_TAB:cl.CS_L_TAB + 2 * nh] = tab.ravel()
            cs[cl.CS_L_SYNTH] = 1.0     # the loop synthesises its played table from it
        return {"reference": sig, "harmonics": harm, "period_s": float(self.cfg.period_s / od[cl.OD_L_DX]),
                "table_v": cs[cl.CS_L_TAB:cl.CS_L_TAB + 2 * nh].reshape(nh, 2).tolist(),
                "periods_learned": int(cs[cl.CS_L_PERIODS]), "loaded": load is not None}

    def _reference_status(self):
        r = self.cfg.reference
        return {"kind": r.kind, "offset_nm": r.offset_nm, "amplitude_nm": r.amplitude_nm,
                "freqs_hz": list(r.freqs_hz), "slew_nm_s": r.slew_nm_s,
                "transition": bool(self.rs[ref.RS_TRANSITION] != 0.0)}

    def _trajectory_status(self):
        """The trajectory playing (kind file): what was loaded, and where it is now; None for other kinds."""
        t = self.trajectory
        if t is None or self.cfg.reference.kind != "file":
            return None
        out = dict(t)
        out["state"] = "transition" if self.rs[ref.RS_TRANSITION] != 0.0 else "playing"
        out["index"] = int(self.rs[ref.RS_INDEX]) % t["samples"] if out["state"] == "playing" else 0
        return out

    def _summary(self, final_output_v):
        """The final summary: the status, the run's e_rms from the loop's sums, the last window's figures."""
        s = self.status()
        run_e = self._run_e_rms()
        span = s.get("reference_span_nm")
        s.update(state="stopped", final_output_v=final_output_v, e_rms_nm=run_e,
                 chatter=s["run_chatter_max_s"] > metrics.CHATTER_S,       # the run chattered
                 e_percent=metrics.e_percent(run_e, span) if run_e is not None and span else None,
                 trip_capture=self.trip_capture,
                 slew_limited_fraction=s["run_slew_limited_fraction"], zero_error=self.zero_error,
                 stop_errors=list(self.stop_errors),
                 e_rms_window="t >= experiment.settle_s, ramp excluded (the loop's sums; e_percent of the "
                              "reference's span in the last window); slew, spectral figures and limit_cycle: "
                              "the last limit_cycle_window_s of tracking (at least two reference periods)",
                 duration_s=int(self.ctl[rl.C_EDGES]) / self.cfg.daq.sample_rate_hz,
                 telemetry_records=self.writer.records_written if self.writer else 0)
        return s

    # ---------------------------------------------------------------- control socket
