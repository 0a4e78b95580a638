"""Playing a command sequence through the hard loop for ``piezo-rt identify`` (docs/identify.md): open loop,
the safety chain active, on the sim backend (virtual clock) or NI-DAQmx (device lock, signals ramp to 0 V)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import config as C
from ..control import controller as ctl_
from ..control import layout as cl
from ..control import reference as ref
from ..control import safety
from ..errors import SafetyTrip
from ..runtime import layout as rl
from ..runtime import loop as L
from ..runtime.ring import Ring


def open_loop_config(cfg):
    """``cfg`` set up to play a command sequence: law ``open_loop``, reference ``file`` at the sample rate
    (amplitude 1, offset 0: the samples are the command in V), no feedforward; the safety chain as configured."""
    return C.replace(cfg, **{
        "controller.law": "open_loop", "controller.feedforward.enabled": False,
        "reference.kind": "file", "reference.file": "identify", "reference.file_rate_hz": cfg.daq.sample_rate_hz,
        "reference.amplitude_nm": 1.0, "reference.offset_nm": 0.0, "reference.slew_nm_s": 1e12})


@dataclass
class Recording:
    """What the hard loop recorded while playing a sequence, on the clock's sample grid.

    Attributes
    ----------
    u_v, y_nm : ndarray
        The command written (after the safety chain) and the calibrated sensor reading, one per clock edge
        (edges the loop missed: command held, reading interpolated).
    flags : ndarray of int
        Telemetry flags per edge.
    figures : dict
        The run's figures: ``trip`` (None: none), ``samples``, ``late``, ``missed``, ``slew_limited``,
        ``clamped``, ``u_hf_rms_max_v`` (the oscillation trip's largest), ``duration_s``.
    """

    u_v: np.ndarray
    y_nm: np.ndarray
    flags: np.ndarray
    figures: dict


def _on_grid(rows, n, period_s):
    """Telemetry rows onto the clock's edge grid of ``n`` edges."""
    edge = np.rint(rows[:, rl.F_T_S] / period_s).astype(np.int64)
    keep = (edge >= 0) & (edge < n)
    edge, rows = edge[keep], rows[keep]
    u = np.zeros(n)
    y = np.full(n, np.nan)
    flags = np.zeros(n, dtype=np.int64)
    u[edge], y[edge] = rows[:, rl.F_U_V], rows[:, rl.F_Y_NM]
    flags[edge] = rows[:, rl.F_FLAGS].astype(np.int64)
    have = np.zeros(n, dtype=bool)
    have[edge] = True
    if not have.all():
        idx = np.maximum.accumulate(np.where(have, np.arange(n), 0))
        u = u[idx]
        ok = have & np.isfinite(y)
        y = np.interp(np.arange(n), np.nonzero(ok)[0], y[ok])
    return u, y, flags


def _figures(ctl, st, flags, period_s):
    trip = int(ctl[rl.C_TRIP])
    return {"trip": None if trip in cl.TRIPS_NORMAL else cl.TRIP_NAMES.get(trip, f"trip {trip}"),
            "trip_code": trip, "samples": int(ctl[rl.C_SAMPLES]), "late": int(ctl[rl.C_LATE]),
            "missed": int(ctl[rl.C_MISSED]), "slew_limited": int(np.count_nonzero(flags & cl.FLAG_SLEW)),
            "clamped": int(np.count_nonzero(flags & cl.FLAG_CLAMPED)),
            "u_hf_rms_max_v": float(st[rl.T_UHF_MAX_V]), "duration_s": int(ctl[rl.C_EDGES]) * period_s}


def play_sequence(cfg, u_v):
    """Play the command sequence ``u_v`` (V, one per sample) through the hard loop in open loop: :func:`play`
    of :func:`open_loop_config`."""
    return play(open_loop_config(cfg), u_v, "identify")


def play(c, samples, what):
    """Play the reference file ``samples`` (one per sample) through the hard loop of ``c`` on its backend.

    ``c`` is already set up for it (``reference.kind: file`` at the sample rate; :func:`open_loop_config` for a
    command sequence, :func:`piezo_rt.tools.verify.verify_config` for a closed-loop measurement); ``what`` names
    the command in a trip's message.

    ``daq.backend: sim``: :class:`~piezo_rt.runtime.loop.SimulatedRun` on the virtual clock (a fresh stage at
    rest). ``daqmx``: :func:`~piezo_rt.runtime.loop.make_backend` and :func:`~piezo_rt.runtime.loop.run` with a
    telemetry ring for the whole sequence, the backend closed in any case; the caller holds the device lock
    (:class:`DeviceLockFor`) and SIGINT/SIGTERM ramp the output to 0 V. The loop ramps to 0 V at the end
    (the sequence already ends there) and on a trip.

    Returns
    -------
    Recording

    Raises
    ------
    SafetyTrip
        When the safety chain stopped the run (the output ramped to 0 V).
    """
    T = c.period_s
    n = len(samples)
    samples = np.ascontiguousarray(samples, dtype=float)
    cap = n + int(c.safety.ramp_down_s / T) + 1024
    ring = Ring(cap)
    if c.daq.backend == "sim":
        run = L.SimulatedRun(C.replace(c, **{"daq.clock": "virtual"}), n, ring=ring, samples=samples)
        run.ctl[rl.C_BACKPRESSURE] = 0
        run()
        ctl, st = run.ctl, run.st
    else:
        ctl, st = _run_daqmx(c, n, samples, ring)
    rows = ring.data[:int(ring.idx[rl.I_WRITTEN])]
    u, y, flags = _on_grid(rows, n, T)
    fig = _figures(ctl, st, flags, T)
    if fig["trip"] is not None:
        raise SafetyTrip(f"{what}: the safety chain tripped ({fig['trip']}) at t = "
                         f"{int(ctl[rl.C_RAMP_START]) * T:.4f} s of a {n * T:.3f} s sequence; the output ramped "
                         "to 0 V")
    return Recording(u_v=u, y_nm=y, flags=flags, figures=fig)


class DeviceLockFor:
    """The device lock for the configured backend, as the daemon takes it (a no-op for the sim backend, whose
    virtual-clock stage is private to this process)."""

    def __init__(self, cfg):
        self.lock = None
        if cfg.daq.backend == "daqmx":
            from ..daemon.lock import device_lock
            self.lock = device_lock(cfg.daq)          # the daemon's: machine-wide, by the device's identity

    def __enter__(self):
        if self.lock is not None:
            self.lock.acquire()
        return self

    def __exit__(self, *exc):
        if self.lock is not None:
            self.lock.release()


def _run_in_thread(ctl, fn):
    """Run the compiled loop ``fn`` in a thread (it holds no GIL) while this one waits: SIGINT and SIGTERM
    then ask the loop to ramp to 0 V (``C_STOP``, as the daemon does) instead of leaving the output where
    it is. Exceptions of ``fn`` are raised here."""
    import signal
    import threading
    box = []

    def target():
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001 - raised again in the caller's thread
            box.append(exc)

    def on_signal(signum, frame):
        if ctl[rl.C_STOP] == 0:
            ctl[rl.C_STOP] = cl.TRIP_SIGNAL

    main = threading.current_thread() is threading.main_thread()
    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:
        t = threading.Thread(target=target, name="piezo-rt-identify-loop", daemon=True)
        t.start()
        while t.is_alive():
            t.join(0.05)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    if box:
        raise box[0]


def _run_daqmx(c, n, samples, ring):
    """The hard loop on the NI-DAQmx backend (the caller holds the device lock: :class:`DeviceLockFor`)."""
    from ..errors import DriverError
    backend = None
    try:
        od = ctl_.design_vector(c)
        lp = ctl_.loop_params(c)
        rp, rs, smp = ref.arrays(c.reference, c.period_s, samples=samples)
        cs, ss = ctl_.new_state(), safety.new_state(lp)
        ctl, st, hist, tbuf = L.new_control()
        ctl[rl.C_MAX_SAMPLES] = n
        ctl[rl.C_TELEMETRY] = 1
        backend = L.make_backend(c)
        kind, bi, bf = backend.open()
        backend.start_clock()
        _run_in_thread(ctl, lambda: L.run(kind, bi, bf, lp, od, rp, rs, smp, cs, ss, ctl, st, lp.copy(), rp.copy(),
                                          ring.data, ring.idx, hist, tbuf))
        if int(ctl[rl.C_TRIP]) == cl.TRIP_SIGNAL:
            raise KeyboardInterrupt("identify: stopped by a signal; the output ramped to 0 V")
        if int(ctl[rl.C_TRIP]) == cl.TRIP_DAQ:
            from ..runtime.daqmx import describe_status
            raise DriverError(f"identify: {describe_status(int(ctl[rl.C_TRIP_STATUS]))}")
        if ctl[rl.C_STATE] != rl.STATE_STOPPED or st[rl.T_U_V] != 0.0 or not ctl[rl.C_LAST_WRITE_OK]:
            backend.write_zero_on_demand()
        return ctl, st
    except BaseException:
        if backend is not None:
            try:
                backend.write_zero_on_demand()
            except Exception:  # noqa: BLE001 - the first error is the one to report
                pass
        raise
    finally:
        if backend is not None:
            backend.close()
