"""The stage as Bluesky devices: an ophyd positioner and a raster flyer (``pip install 'piezo_rt[bluesky]'``).

Both talk to a running daemon through :class:`piezo_rt.Client` (docs/bluesky.md)::

    from bluesky import RunEngine
    from bluesky.plans import fly, scan
    from piezo_rt.bluesky import PiezoRaster, PiezoStage

    stage = PiezoStage(name="stage", config="sim")         # or socket="/run/piezo-rt/piezo-rt.sock"
    RE = RunEngine({})
    RE(scan([stage], stage, 0, 5000, 6))                   # six points, each read once on target
    RE(fly([PiezoRaster(stage, amplitude_nm=10000, line_rate_hz=50, lines=20, offset_nm=20000)]))

:class:`PiezoStage` is a positioner in nm (docs/motion.md's moves): ``set(x)`` starts ``Client.move`` and
returns a :class:`ophyd.status.MoveStatus` that completes once the daemon reports on target at ``x``
(``motion.on_target_nm`` for ``motion.settle_s``) and fails with the error itself (a
:class:`~piezo_rt.errors.GoalNotMet` naming the residual error after ``timeout``, the trip, a refused
target). :class:`PiezoRaster` starts a raster (``Client.scan``) and yields its decimated telemetry as events.

This module imports ophyd (and with it its dependencies); ``piezo_rt`` itself does not import it.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Optional

import numpy as np
from ophyd import Component as Cpt
from ophyd import Device, Kind, Signal
from ophyd.positioner import PositionerBase
from ophyd.status import DeviceStatus, MoveStatus
from ophyd.utils import InvalidState, LimitError

from .control.layout import FLAG_LINE
from .daemon.client import Client
from .errors import ClientError, GoalNotMet, PiezoRtError, UsageError

__all__ = ["PiezoStage", "PiezoRaster"]

#: the telemetry channels a raster's events carry (docs/telemetry.md), and their event keys' suffixes
_CHANNELS = (("t_s", "t_s", "s"), ("y_nm", "readback", "nm"), ("yr_nm", "setpoint", "nm"), ("e_nm", "error", "nm"))


def _daemon_state(client: Client) -> dict:
    """The daemon's motion status (``Client.motion``); ``{"state": "gone"}`` when it does not answer."""
    try:
        return client.motion()
    except PiezoRtError:
        return {"state": "gone"}


def _settle(status, exc: Optional[BaseException] = None) -> bool:
    """Finish ``status`` (with ``exc``: failed with it) unless it is already done; whether this call finished it."""
    try:
        status.set_finished() if exc is None else status.set_exception(exc)
    except InvalidState:                # done already: superseded, stopped, or finished by another thread
        return False
    return True


class PiezoStage(Device, PositionerBase):
    """The stage's position as an ophyd positioner, in nm, on a running daemon.

    Parameters
    ----------
    name : str
        The device's name: ``read()`` gives the readback under it, the setpoint under ``<name>_setpoint``.
    config, socket :
        Which daemon, as :class:`piezo_rt.Client` takes them (a config file or preset name; a socket path).
    timeout : float
        Bound on a move's wait for on target (s; ``set(x, timeout=...)`` per move), default 10 s.
    poll_s : float
        How often a move's thread asks the daemon whether it is on target (s), default 0.01 s.
    client : piezo_rt.Client, optional
        A client to use instead of one built from ``config``/``socket``.

    ``position`` (nm) and ``limits`` (the stroke ``[lo, hi]``, nm, as the daemon reports it: ``stroke_nm``)
    ask the daemon each time (``Client.motion``: no figures over the ring, cheap); ``check_value`` refuses a
    target outside the stroke (:class:`ophyd.utils.LimitError`).
    ``stop()`` holds where the reference can stop (``Client.stop_motion``) and ends the move's status. ``describe()``
    gives ``units: nm`` and the stroke as ``lower_ctrl_limit``/``upper_ctrl_limit``.
    """

    readback = Cpt(Signal, value=math.nan, kind=Kind.hinted)
    setpoint = Cpt(Signal, value=math.nan, kind=Kind.normal)

    def __init__(self, prefix: str = "", *, name: str, config=None, socket=None, timeout: float = 10.0,
                 poll_s: float = 0.01, client: Optional[Client] = None, **kwargs):
        self._client = client if client is not None else Client(config=config, socket=socket)
        self._poll_s = float(poll_s)
        self._status: Optional[MoveStatus] = None
        self._lock = threading.Lock()
        super().__init__(prefix, name=name, timeout=timeout, **kwargs)
        self.readback.name = self.name              # the readback under the device's name (as ophyd's EpicsMotor)

    @property
    def client(self) -> Client:
        """The :class:`piezo_rt.Client` this device talks through."""
        return self._client

    # -- what the daemon says ----------------------------------------------------
    def _refresh(self):
        """One motion request: the readback and setpoint signals (nm) and the position, stamped now."""
        s = self._client.motion()
        t = time.time()
        self.setpoint.put(float(s["setpoint_nm"]), timestamp=t)
        self.readback.put(float(s["readback_nm"]), timestamp=t)
        self._set_position(float(s["readback_nm"]), timestamp=t)
        return s

    @property
    def position(self) -> float:
        """The readback now (nm): the sensor's position of the stage's last sample."""
        return float(self._refresh()["readback_nm"])

    @property
    def egu(self) -> str:
        return "nm"

    @property
    def limits(self) -> tuple:
        """The stroke ``(lo, hi)`` (nm) the daemon accepts targets in; ``(0, 0)`` (none) if the daemon does not say."""
        lo_hi = self._client.motion().get("stroke_nm")
        return (float(lo_hi[0]), float(lo_hi[1])) if lo_hi else (0.0, 0.0)

    @property
    def moving(self) -> bool:
        """A move started here has not yet completed."""
        st = self._status
        return st is not None and not st.done

    def check_value(self, value):
        """Refuse a target that is not a finite number or lies outside the stroke (:class:`LimitError`)."""
        try:
            x = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{self.name}: target {value!r} is not a number (nm)") from None
        if not math.isfinite(x):
            raise ValueError(f"{self.name}: target {value!r} is not allowed: must be finite (nm)")
        lo, hi = self.limits
        if lo < hi and not lo <= x <= hi:
            raise LimitError(f"{self.name}: target {x:g} nm is not allowed: must lie within the stroke "
                             f"[{lo:g}, {hi:g}] nm")

    def read(self):
        self._refresh()
        return super().read()

    def describe(self):
        self._refresh()
        out = super().describe()
        lo, hi = self.limits
        for key in (self.readback.name, self.setpoint.name):
            out[key].update(units="nm", lower_ctrl_limit=lo, upper_ctrl_limit=hi,
                            source=f"piezo-rt:{self._client.socket_path}")
        return out

    # -- moves -------------------------------------------------------------------
    def move(self, position, wait: bool = False, moved_cb=None, timeout: Optional[float] = None) -> MoveStatus:
        """Start a move to ``position`` (nm); the status completes on target (see the class)."""
        self.check_value(position)
        target = float(position)
        reply = self._client.move(target, wait=False)        # a refusal raises here: nothing moved, no status
        status = MoveStatus(self, reply["target_nm"], settle_time=self.settle_time)
        if moved_cb is not None:
            status.add_callback(lambda st: moved_cb(st, obj=self))
        with self._lock:
            old, self._status = self._status, status
        if old is not None:
            _settle(old, GoalNotMet(f"{self.name}: superseded by a move to {target:g} nm"))
        self._run_subs(sub_type=self.SUB_START, timestamp=time.time())
        if reply.get("already_on_target"):                   # held there on target: done without waiting
            self._finish(status, None)
        else:
            wait_s = float(timeout if timeout is not None else (self.timeout or self._client.timeout_s))
            threading.Thread(target=self._wait, args=(status, reply, wait_s), daemon=True,
                             name=f"{self.name} move").start()
        if wait:
            status.wait()
        return status

    def _wait(self, status: MoveStatus, reply: dict, timeout_s: float):
        """The move's thread: wait for on target at the target and finish ``status`` (or fail it with the error)."""
        try:
            r = self._client.wait_on_target(reply["target_nm"], timeout_s, poll_s=self._poll_s, reply=reply,
                                            cancelled=lambda: status.done)
        except Exception as exc:                             # GoalNotMet (timeout, trip), no daemon: the error itself
            self._finish(status, exc)
            return
        if not r.get("cancelled"):
            self._set_position(float(r["readback_nm"]))
            self._finish(status, None)

    def _finish(self, status: MoveStatus, exc: Optional[BaseException]):
        if _settle(status, exc) and exc is None:
            self._run_subs(sub_type=self.SUB_DONE, timestamp=time.time())

    def stop(self, *, success: bool = False):
        """Hold where the reference can stop (``Client.stop_motion``); the move's status ends (failed unless
        ``success``)."""
        self._client.stop_motion()
        st = self._status
        if st is not None:
            self._finish(st, None if success else GoalNotMet(f"{self.name}: stopped"))


class _Lines:
    """Numbers a raster's lines in its telemetry, sample by sample (the state carries over between blocks).

    A line is a run of samples with the flag ``line`` (its usable part, at constant speed: y_r monotone). A
    flagged sample after an unflagged one starts a line; so does, inside a run, a step of y_r against the
    line's direction: the loop missed the clock edges of a whole turnaround (a stall of the machine), and the
    reference, which keeps the sample clock's time, went on into the next line.
    """

    def __init__(self):
        self.count, self.in_line, self._prev, self._dir = 0, False, 0.0, 0.0

    def number(self, flags, yr_nm) -> np.ndarray:
        """The line index (from 0) of each sample, -1 outside the lines' usable parts."""
        flag = ((flags.astype(np.int64) & FLAG_LINE) != 0).tolist()
        out = np.full(len(flag), -1, np.int64)
        count, in_line, prev, sgn = self.count, self.in_line, self._prev, self._dir
        for i, (f, y) in enumerate(zip(flag, yr_nm.tolist())):
            if not f:
                in_line = False
                continue
            if not in_line:
                count, in_line, sgn = count + 1, True, 0.0
            else:
                step = y - prev
                if sgn == 0.0:
                    sgn = 1.0 if step > 0 else -1.0 if step < 0 else 0.0
                elif step * sgn < 0:                         # against the line: the next line, its turnaround missed
                    count, sgn = count + 1, 0.0
            prev = y
            out[i] = count - 1
        self.count, self.in_line, self._prev, self._dir = count, in_line, prev, sgn
        return out


class PiezoRaster(Device):
    """A raster scan (``Client.scan``) as a Bluesky flyer: its decimated telemetry as events of one stream.

    Parameters
    ----------
    stage : PiezoStage
        The stage (its daemon; the flyer's default name is ``<stage>_raster``).
    amplitude_nm, line_rate_hz, lines, shape, offset_nm, usable :
        The raster, as :meth:`piezo_rt.Client.scan` takes them (nm, Hz, lines >= 1, ``triangle``/``sawtooth``,
        nm, fraction of a line at constant speed); unnamed ones keep the daemon's values.
    decimate : int
        Every ``decimate``-th loop sample (``k % decimate == 0``) becomes an event (default 10: 2 kHz at
        20 kHz). The lines are numbered from every sample (the telemetry flag ``line``), whatever ``decimate``.
    timeout : float
        Bound on the scan beyond its ``duration_s`` (s) before :meth:`complete` fails, default 30 s.

    :meth:`kickoff` subscribes to the telemetry stream first, then starts the raster (the samples from its
    ``start_sample`` on are kept); :meth:`complete` finishes once the last line's usable part has ended;
    :meth:`collect` yields one event per kept sample: ``<name>_t_s`` (s, sample clock), ``<name>_readback``
    (y), ``<name>_setpoint`` (y_r), ``<name>_error`` (e = y - y_r) in nm, ``<name>_line`` (the line's index
    from 0 in the usable part, -1 in the turnarounds: :class:`_Lines`) and ``<name>_k`` (the loop's sample).
    An event's time is the wall clock of its sample, from the sample clock anchored at the subscription.
    """

    def __init__(self, stage: PiezoStage, *, amplitude_nm=None, line_rate_hz=None, lines: int = 1, shape=None,
                 offset_nm=None, usable=None, decimate: int = 10, timeout: float = 30.0, name: Optional[str] = None,
                 **kwargs):
        if isinstance(lines, bool) or not isinstance(lines, int) or lines < 1:
            raise UsageError(f"lines {lines!r} is not allowed: a fly scan needs an integer number of lines >= 1")
        if isinstance(decimate, bool) or not isinstance(decimate, int) or decimate < 1:
            raise UsageError(f"decimate {decimate!r} is not allowed: must be an integer >= 1")
        super().__init__("", name=name or f"{stage.name}_raster", **kwargs)
        self._client = stage.client
        self.scan_args = {"amplitude_nm": amplitude_nm, "line_rate_hz": line_rate_hz, "lines": lines,
                          "shape": shape, "offset_nm": offset_nm, "usable": usable}
        self.lines, self.decimate, self.timeout = lines, decimate, float(timeout)
        self._lock = threading.Lock()
        self._rows: list = []
        self._complete: Optional[DeviceStatus] = None
        self.lines_seen = 0

    def _keys(self):
        return [f"{self.name}_{suffix}" for _, suffix, _ in _CHANNELS] + [f"{self.name}_line", f"{self.name}_k"]

    def describe_collect(self):
        src = f"piezo-rt:{self._client.socket_path}"
        out = {f"{self.name}_{suffix}": {"source": f"{src}:{ch}", "dtype": "number", "shape": [], "units": unit}
               for ch, suffix, unit in _CHANNELS}
        out[f"{self.name}_line"] = {"source": f"{src}:flags", "dtype": "integer", "shape": []}
        out[f"{self.name}_k"] = {"source": f"{src}:k", "dtype": "integer", "shape": []}
        return {self.name: out}

    def kickoff(self) -> DeviceStatus:
        """Subscribe to the telemetry, then start the raster; the status is done once it runs."""
        stream = self._client.stream(["t_s", "y_nm", "yr_nm", "e_nm", "flags"])     # every sample: the lines
        anchor = (time.time(), stream.now_k)
        try:
            reply = self._client.scan(**self.scan_args)
        except BaseException:
            stream.close()
            raise
        with self._lock:
            self._rows, self.lines_seen = [], 0
        self._complete = DeviceStatus(self)
        threading.Thread(target=self._follow, args=(stream, reply, anchor, self._complete), daemon=True,
                         name=f"{self.name} telemetry").start()
        st = DeviceStatus(self)
        st.set_finished()
        return st

    def _follow(self, stream, reply, anchor, done: DeviceStatus):
        """The telemetry thread: keep the raster's samples, number its lines, finish ``done`` after the last."""
        k0, rate = int(reply["start_sample"]), stream.sample_rate_hz
        t_wall0, k_ref = anchor[0], (anchor[1] if anchor[1] is not None else k0)
        duration_s = float(reply.get("duration_s") or 0.0)
        k_end = k0 + duration_s * rate                      # the raster's samples (its transition lengthens it)
        deadline = time.monotonic() + duration_s + self.timeout
        lines, in_line, count, end_k = _Lines(), False, 0, None
        try:
            with stream:
                while not done.done:
                    if time.monotonic() > deadline:
                        raise GoalNotMet(f"{self.name}: {count} of {self.lines} lines after the raster's "
                                         f"{reply.get('duration_s')} s and {self.timeout:g} s more")
                    block = stream.read()
                    if block is None:
                        s = _daemon_state(self._client)
                        raise ClientError(f"{self.name}: the telemetry stream ended after {count} of {self.lines} "
                                          f"lines (daemon {s.get('state')}, trip: {s.get('trip')})")
                    block = block[block["k"] >= k0]
                    if not len(block):
                        continue
                    line = lines.number(block["flags"], block["yr_nm"])
                    count, in_line = lines.count, lines.in_line
                    keep = block["k"] % self.decimate == 0
                    with self._lock:
                        self._rows.append((block[keep], line[keep], t_wall0 + (block["k"][keep] - k_ref) / rate))
                        self.lines_seen = count
                    if count > self.lines:
                        raise ClientError(f"{self.name}: {count} lines seen, {self.lines} asked for: the raster "
                                          "was restarted or changed meanwhile")
                    if count == self.lines and not in_line:
                        _settle(done)
                        continue
                    if end_k is None and block["k"][-1] > k_end and \
                            _daemon_state(self._client).get("moving") is False:
                        end_k = int(self._client.telemetry_info()["sample"])     # the raster ended before it
                    if end_k is not None and block["k"][-1] >= end_k:
                        raise ClientError(f"{self.name}: the raster ended with {count} of {self.lines} lines seen: "
                                          f"it was stopped, or the stream lost samples ({stream.lost_samples} so "
                                          "far: the subscriber fell behind)")
        except Exception as exc:
            _settle(done, exc)

    def complete(self) -> DeviceStatus:
        """The status that completes after the last line (fails with the reason: stream ended, timeout, ...)."""
        if self._complete is None:
            raise UsageError(f"{self.name}: complete() before kickoff()")
        return self._complete

    def collect(self):
        """The events kept since the last collect, oldest first (see the class)."""
        with self._lock:
            rows, self._rows = self._rows, []
        keys = self._keys()
        for block, line, t_wall in rows:
            cols = [block[ch] for ch, _, _ in _CHANNELS] + [line, block["k"].astype(np.int64)]
            for i in range(len(block)):
                t = float(t_wall[i])
                data = {k: (int(c[i]) if j >= len(_CHANNELS) else float(c[i])) for j, (k, c) in
                        enumerate(zip(keys, cols))}
                yield {"time": t, "data": data, "timestamps": {k: t for k in keys}}

    def stop(self, *, success: bool = False):
        """Brake the raster to a hold if it still runs (``Client.stop_motion``); the completion fails."""
        done = self._complete
        if done is not None and not done.done:
            self._client.stop_motion()
            _settle(done, None if success else GoalNotMet(f"{self.name}: stopped"))
