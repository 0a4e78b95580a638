"""The Python client of a running piezo-rt daemon: ``from piezo_rt import Client``.

Everything ``piezo-rt status/set/record/stop`` does, from a notebook, plus the telemetry
stream (``docs/stream.md``), triggered captures and trajectories uploaded at run time::

    from piezo_rt import Client
    with Client() as c:        # the default preset's daemon; Client("paper"), Client(path), Client(socket=...)
        print(c.status().e_rms_nm)
        c.set({"reference.freqs_hz": 10, "controller.pi.kp_v_per_nm": 1e-6})
        d = c.record(2.0)                         # numpy structured array, telemetry dtype
        for block in c.stream(["y_nm", "yr_nm"], decimate=20):
            ...

The client finds the daemon as the CLI does (the config's ``daemon.socket_path``, else the
default runtime directory) and believes it only if its ``SO_PEERCRED`` uid is root, ours or
the config's ``daemon.allowed_uids``/``allowed_users`` (:func:`piezo_rt.daemon.peer.daemon_trusted`).
Every error is a :class:`piezo_rt.errors.PiezoRtError`: a refused request is a
:class:`piezo_rt.errors.RequestError` carrying ``key`` and ``allowed``; no daemon, an
untrusted one or no reply are :class:`piezo_rt.errors.ClientError` subclasses.
"""

from __future__ import annotations

import base64
import collections
import dataclasses
import math
import operator
import os
import re
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Iterator, Optional

import numpy as np

from ..errors import (ClientError, ConfigError, DaemonNotRunning, GoalNotMet, NoEvent, NoReply, RequestError,
                      UsageError)
from ..runtime import layout as rl
from ..runtime.reader import TelemetryReader
from ..runtime.recfile import RECORD_DTYPE
from . import connection
from .framing import refusal
from .peer import resolve_users

__all__ = ["Client", "Status", "Summary", "Capture", "Stream", "Recording", "Trigger", "trusted_uids"]


def _stopped_state():
    """The telemetry writer's stopped state, imported on first use: the writer loads numba, the client does not."""
    from ..runtime.writer import STOPPED
    return STOPPED


def _stream_format():
    """The stream's wire format, imported on first use (its module loads numba)."""
    from . import stream
    return stream


def trusted_uids(daemon_cfg) -> tuple:
    """Uids whose daemon we believe besides root and ourselves: ``daemon.allowed_uids`` and ``allowed_users``."""
    return tuple(int(u) for u in daemon_cfg.allowed_uids) + resolve_users(daemon_cfg.allowed_users, strict=False)


# --------------------------------------------------------------------------- replies as objects
@dataclass(frozen=True)
class Status:
    """What ``piezo-rt status --json`` prints, as a frozen dataclass (``s.e_rms_nm``, or ``s["e_rms_nm"]``).

    Units are in the names. Figures over the last ``daemon.metrics_window_s`` of tracking (the ring):
    ``e_rms_nm``, ``e_percent`` (e_rms over ``reference_span_nm``, the reference's peak-to-peak span in
    the window, %; None for a constant reference). Over ``limit_cycle_window_s`` (that window or two
    periods of the reference after ``experiment.settle_s``, whichever is longer): ``slew_limited_fraction``,
    ``u_hf_rms_v`` (command rms above 1 kHz), ``error_peak_hz``/``error_peak_nm``,
    ``oscillation_hz``/``oscillation_nm``, ``limit_cycle`` (None until the ring holds two periods, or while
    missed edges leave less than half the window judged: ``limit_cycle_reason`` says which, ``judged_fraction``
    how much). ``chatter``: the command's rms above 1 kHz over ``chatter_level_v`` (half the oscillation
    trip's) for more than 0.5 s (``chatter_s`` now, ``run_chatter_max_s`` the run's longest);
    ``e_hf_rms_nm``: the error's rms above 100 Hz that the reference does not explain. ``learning``: the
    learned feedforward (periods learned, the last period's error, the table's size, the period; ``off``: why
    it does not learn a reference set at run time, e.g. a move; None when not enabled). Over
    the run (the loop's sums, after ``experiment.settle_s``): ``run_e_rms_nm``,
    ``run_slew_limited_fraction``, ``run_u_hf_rms_max_v``. Counters: ``samples``, ``late``, ``missed``
    (clock edges), ``resumes``, ``warnings`` (DAQmx); ``missed_warning``: above 1 % of the clock edges
    missed, what caused it and what to do (None below). Last sample: ``output_v``, ``y_nm``, ``yr_nm``.
    ``latency_us``: p50/p99/p99_9/max (µs, clock edge to written command). ``loop_busy_ns``: the loop's
    own work summed over the run (ns; ``loop_busy_ns_per_sample`` its mean). ``telemetry``: the current
    file; ``telemetry_writer``: its writer's state (docs/telemetry.md). ``trip``: the reason or None;
    ``trip_capture``: the file a trip left. ``reference``: kind, offset, amplitude, frequencies, slew and
    whether a transition runs; ``trajectory``: the sampled trajectory playing (or None). Motion
    (docs/motion.md): ``setpoint_nm`` (a move's target, else y_r), ``readback_nm``, ``moving``, ``on_target``
    (|e| <= motion.on_target_nm for motion.settle_s while the reference holds; ``on_target_s`` so far),
    ``stroke_nm`` ([lo, hi]: the positions a target may take, the safety sensor range through the calibration),
    ``raster`` (a scan's error in its lines' usable part: max, rms, % of the span). ``streams``:
    telemetry subscribers now; ``stream_queues``: each one's ``queued_bytes``, ``budget_bytes`` and
    ``dropped``. ``startup``: where the daemon's start went (wall and CPU seconds per phase). Keys a newer
    daemon sends that this class does not know are in ``extra``.
    """

    state: Optional[str] = None
    pid: Optional[int] = None
    backend: Optional[str] = None
    clock: Optional[str] = None
    config: Optional[str] = None
    law: Optional[str] = None
    sample_rate_hz: Optional[float] = None
    samples: Optional[int] = None
    late: Optional[int] = None
    missed: Optional[int] = None
    resumes: Optional[int] = None
    warnings: Optional[int] = None
    missed_warning: Optional[str] = None
    e_rms_nm: Optional[float] = None
    e_percent: Optional[float] = None
    reference_span_nm: Optional[float] = None
    limit_cycle_window_s: Optional[float] = None
    slew_limited_fraction: Optional[float] = None
    u_hf_rms_v: Optional[float] = None
    error_peak_hz: Optional[float] = None
    error_peak_nm: Optional[float] = None
    oscillation_hz: Optional[float] = None
    oscillation_nm: Optional[float] = None
    limit_cycle: Optional[bool] = None
    limit_cycle_reason: Optional[str] = None
    judged_fraction: Optional[float] = None
    chatter: Optional[bool] = None
    chatter_s: Optional[float] = None
    run_chatter_max_s: Optional[float] = None
    chatter_level_v: Optional[float] = None
    e_hf_rms_nm: Optional[float] = None
    learning: Optional[dict] = None
    window_s: Optional[float] = None
    run_e_rms_nm: Optional[float] = None
    run_slew_limited_fraction: Optional[float] = None
    run_u_hf_rms_max_v: Optional[float] = None
    output_v: Optional[float] = None
    y_nm: Optional[float] = None
    yr_nm: Optional[float] = None
    trip: Optional[str] = None
    trip_capture: Optional[str] = None
    telemetry: Optional[str] = None
    telemetry_overruns: Optional[int] = None
    telemetry_writer: Optional[dict] = None
    latency_us: Optional[dict] = None
    rt_warnings: Optional[list] = None
    uptime_s: Optional[float] = None
    reference: Optional[dict] = None
    trajectory: Optional[dict] = None
    streams: Optional[int] = None
    stream_queues: Optional[list] = None
    loop_busy_ns: Optional[int] = None
    loop_busy_ns_per_sample: Optional[float] = None
    setpoint_nm: Optional[float] = None
    readback_nm: Optional[float] = None
    on_target: Optional[bool] = None
    moving: Optional[bool] = None
    on_target_s: Optional[float] = None
    stroke_nm: Optional[list] = None
    raster: Optional[dict] = None
    startup: Optional[dict] = None
    extra: dict = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_reply(cls, reply: dict):
        """Build from a daemon reply (its ``ok`` dropped; keys this class does not name go to ``extra``)."""
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        return cls(**{k: reply.get(k) for k in names},
                   extra={k: v for k, v in reply.items() if k not in names and k != "ok"})

    def as_dict(self) -> dict:
        """The reply as a plain dict, as ``piezo-rt status --json`` prints it."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "extra"}
        out.update(self.extra)
        return out

    def __getitem__(self, key: str) -> Any:
        if key != "extra" and key in {f.name for f in dataclasses.fields(self)}:
            return getattr(self, key)
        return self.extra[key]


@dataclass(frozen=True)
class Summary(Status):
    """The final summary (``stop()``, ``piezo-rt stop --json``): the :class:`Status` fields plus

    ``final_output_v`` (V, 0 after the ramp), ``zero_error`` (why 0 V could not be written, or None),
    ``stop_errors`` (what failed on the way out), ``e_rms_window`` (what ``e_rms_nm`` covers: the run
    after ``experiment.settle_s``), ``duration_s`` (clock time run, s), ``telemetry_records`` (written).
    """

    final_output_v: Optional[float] = None
    zero_error: Optional[str] = None
    stop_errors: Optional[list] = None
    e_rms_window: Optional[str] = None
    duration_s: Optional[float] = None
    telemetry_records: Optional[int] = None


@dataclass(frozen=True)
class Capture:
    """A triggered capture (:meth:`Client.capture`).

    ``data``: the records around the event (structured array of the telemetry dtype, ``k`` ascending);
    ``trigger_k``: the sample that met the condition (None if none did before the stream ended);
    ``trigger``: the condition; ``pre_s``/``post_s``: what was asked (s); ``lost_samples``: samples the
    stream lost meanwhile (see ``docs/stream.md``); ``complete``: both windows are full; ``reason``: why
    not (e.g. the daemon stopped after a trip).
    """

    data: np.ndarray
    trigger_k: Optional[int]
    trigger: str
    pre_s: float
    post_s: float
    lost_samples: int
    complete: bool
    reason: Optional[str] = None


# --------------------------------------------------------------------------- triggers
_OPS = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge, "==": operator.eq,
        "!=": operator.ne}
_CONDITION = re.compile(r"\s*([A-Za-z_][A-Za-z0-9_]*)\s*(<=|>=|==|!=|<|>)\s*"
                        r"([-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?)\s*\Z")


class Trigger:
    """A capture's event, parsed without ``eval``: ``trip``, ``late``, or ``FIELD OP NUMBER``.

    ``trip``: the first sample with the trip flag (16); ``late``: the first late sample (flag 1);
    ``e_nm>50``: a telemetry field (:data:`piezo_rt.runtime.layout.FIELDS`), one of
    ``< <= > >= == !=`` and a finite number (in the field's unit). Raises :class:`UsageError` otherwise.
    """

    def __init__(self, text: str):
        if not isinstance(text, str):
            raise UsageError(f"trigger {text!r}: must be trip, late or FIELD<OP>NUMBER (e.g. e_nm>50)")
        self.text = text.strip()
        if self.text in ("trip", "late"):
            from ..control.layout import FLAG_LATE, FLAG_TRIP
            self.field, self.op, self.value = "flags", self.text, FLAG_TRIP if self.text == "trip" else FLAG_LATE
            return
        m = _CONDITION.match(text)
        if not m:
            raise UsageError(f"trigger {text!r} is not allowed: must be trip, late or FIELD<OP>NUMBER with one of "
                             f"{' '.join(_OPS)} (e.g. e_nm>50)")
        name, op, num = m.groups()
        if name not in rl.FIELDS:
            raise UsageError(f"trigger {text!r}: field {name!r} is not allowed: must be one of {', '.join(rl.FIELDS)}")
        value = float(num)
        if not math.isfinite(value):
            raise UsageError(f"trigger {text!r}: the number must be finite")
        self.field, self.op, self.value = name, op, value

    def mask(self, rows) -> np.ndarray:
        """Which records of a structured array meet the condition."""
        x = np.asarray(rows[self.field])
        if self.op in ("trip", "late"):
            return (x.astype(np.int64) & int(self.value)) != 0
        return _OPS[self.op](x, self.value)

    def first(self, rows) -> Optional[int]:
        """Index of the first record that meets it, or None."""
        hit = np.flatnonzero(self.mask(rows))
        return int(hit[0]) if len(hit) else None

    def __repr__(self):
        return f"Trigger({self.text!r})"


# --------------------------------------------------------------------------- the stream
class Stream:
    """A telemetry subscription (:meth:`Client.stream`): iterate it for numpy blocks while the daemon runs.

    Each block is a structured array of float64 fields ``fields`` (``k`` first, then the channels asked
    for), every ``decimate``-th sample (``k % decimate == 0``), oldest first; the iteration ends when the
    daemon ends the stream (it stopped) or closes the connection. A subscriber that does not keep up loses
    the oldest blocks in the daemon: ``lost_blocks``/``lost_samples`` say how many so far, ``skipped`` the
    ring records the daemon could not read in time (docs/stream.md). ``header`` is the last block's header.

    Attributes: ``fields``, ``dtype``, ``decimate``, ``sample_rate_hz`` (Hz, the loop's), ``now_k`` (the
    newest sample when subscribing), ``backlog_s`` (s of history sent first), ``block_s`` (s between
    blocks), ``queue_blocks``, ``blocks`` (received), ``samples`` (received).
    """

    def __init__(self, conn: connection.Connection, info: dict):
        self._conn = conn
        self.fields = tuple(info["fields"])
        self.dtype = np.dtype([(f, "<f8") for f in self.fields])
        self.decimate = int(info["decimate"])
        self.sample_rate_hz = float(info["sample_rate_hz"])
        self.now_k = info.get("now_k")
        self.backlog_s = float(info.get("backlog_s") or 0.0)
        self.block_s = float(info.get("block_s") or 0.02)
        self.queue_blocks = info.get("queue_blocks")
        self.header: Optional[dict] = None
        self.lost_blocks = self.lost_samples = self.skipped = 0
        self.blocks = self.samples = 0
        self.ended = False
        self.timeout_s = max(30.0, 10.0 * self.decimate / self.sample_rate_hz)

    def read(self, timeout_s: Optional[float] = None) -> Optional[np.ndarray]:
        """The next block (waits up to ``timeout_s``, default ``timeout_s`` attribute: 30 s); None at the end."""
        if self.ended:
            return None
        t = self.timeout_s if timeout_s is None else timeout_s
        fmt = _stream_format()
        HEADER, HEADER_FIELDS, MAGIC, VERSION, FLAG_END = fmt.HEADER, fmt.HEADER_FIELDS, fmt.MAGIC, fmt.VERSION, \
            fmt.FLAG_END
        raw = self._conn.read_exact(HEADER.size, t)
        if raw is None:
            self.ended = True
            return None
        h = dict(zip(HEADER_FIELDS, HEADER.unpack(raw)))
        if h["magic"] != MAGIC or h["version"] != VERSION or h["header_bytes"] != HEADER.size or \
                h["n_fields"] != len(self.fields) or h["payload_bytes"] != h["count"] * 8 * len(self.fields):
            self.close()
            raise NoReply(f"the piezo-rt daemon on {self._conn.path} sent a stream block this client cannot read "
                              f"(magic {h['magic']!r}, version {h['version']})")
        payload = self._conn.read_exact(h["payload_bytes"], t) if h["payload_bytes"] else b""
        if payload is None:
            self.ended = True
            return None
        self.header = h
        self.lost_blocks, self.lost_samples, self.skipped = h["lost_blocks"], h["lost_samples"], h["skipped"]
        if h["flags"] & FLAG_END:
            self.ended = True
            self.close()
            return None
        block = np.frombuffer(payload, dtype=self.dtype).copy()
        self.blocks += 1
        self.samples += len(block)
        return block

    def __iter__(self) -> Iterator[np.ndarray]:
        while True:
            b = self.read()
            if b is None:
                return
            yield b

    def close(self) -> None:
        """Unsubscribe (closes the connection)."""
        self._conn.close()

    def __enter__(self) -> "Stream":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- record from the files
def _stopped_text(w):
    return f"telemetry stopped since sample {w.get('since_k')}: {w.get('reason')}"


def check_seconds(seconds, flag: str = "--seconds") -> float:
    """``seconds`` as a float if it is a length of time to record (> 0 and finite); else :class:`UsageError`."""
    try:
        s = float(seconds)
    except (TypeError, ValueError):
        s = math.nan
    if not (s > 0 and math.isfinite(s)):
        shown = f"{seconds:g}" if isinstance(seconds, float) else seconds
        raise UsageError(f"{flag} {shown}: the value is not allowed: must be > 0 and finite (seconds of "
                         f"sample-clock time)")
    return s


class Recording:
    """The next ``seconds`` of sample-clock time read from the daemon's telemetry files (:meth:`Client.recording`).

    The window is ``round(seconds * sample_rate_hz)`` clock edges from the edge of the loop's sample at the
    request (``t_s`` is the edge's time, so the edge is ``t_s * sample_rate_hz``): on a machine that misses
    clock edges it holds fewer samples, never more time. Iterate for chunks (structured arrays of the
    telemetry dtype, oldest first); it follows rotation and reads only new records
    (:class:`piezo_rt.runtime.reader.TelemetryReader`). After the iteration: ``count`` the records returned,
    ``k_first``/``k_last`` their sample numbers (None if none), ``missed`` the window's clock edges at which
    the loop took no sample, ``lost`` the samples the loop took in the window that are not returned (dropped
    by telemetry, or not reached: ``why`` says why, or None). Attributes: ``path`` (the telemetry file it
    started from), ``k0`` (the loop's sample at the request), ``n_edges``, ``seconds``, ``sample_rate_hz``.
    """

    def __init__(self, client: "Client", seconds: float):
        seconds = check_seconds(seconds)
        self._client = client
        first = client.telemetry_info()
        self.path, w = first.get("telemetry"), first.get("telemetry_writer") or {}
        if w.get("state") == _stopped_state():
            raise UsageError(_stopped_text(w) + "; nothing to record")
        if not self.path:
            raise UsageError(_stopped_text(w) if w else "the daemon records no telemetry (daemon.telemetry: false)")
        self.sample_rate_hz = float(first["sample_rate_hz"])
        self.k0 = int(first["sample"])
        self.n_edges = max(int(round(seconds * self.sample_rate_hz)), 1)
        self.seconds = seconds
        self.count = self.missed = 0
        self.k_first = self.k_last = self.edge0 = self._edge_last = None
        self.why = None
        try:
            self._reader = TelemetryReader(self.path)
        except (OSError, ValueError) as exc:
            raise UsageError(f"{self.path}: cannot read the telemetry: {getattr(exc, 'strerror', None) or exc}") \
                from None

    @property
    def lost(self) -> int:
        """Samples the loop took in the window that were not returned (the edges neither returned nor missed)."""
        return max(self.n_edges - self.count - self.missed, 0)

    def _window(self, rows):
        """The rows of the clock window, counting the edges the loop missed between them; and whether it is done."""
        rows = rows[rows["k"] >= self.k0]
        if not len(rows):
            return rows, False
        edge = np.rint(rows["t_s"] * self.sample_rate_hz).astype(np.int64)
        if self.edge0 is None:
            self.edge0 = int(edge[0])
        inside = edge < self.edge0 + self.n_edges
        out, e_in = rows[inside], edge[inside]
        if len(out):
            k = out["k"].astype(np.int64)
            if self.k_last is not None:
                k, e_in = np.concatenate(([self.k_last], k)), np.concatenate(([self._edge_last], e_in))
            step = np.diff(k) == 1                     # consecutive samples: the edges between them were missed
            self.missed += int(np.sum(np.diff(e_in)[step] - 1))
            self.k_first = int(out["k"][0]) if self.k_first is None else self.k_first
            self.k_last, self._edge_last = int(out["k"][-1]), int(e_in[-1])
            self.count += len(out)
        end = self.edge0 + self.n_edges
        beyond = np.flatnonzero(~inside)
        if len(beyond) and self.k_last is not None and int(rows["k"][beyond[0]]) == self.k_last + 1:
            self.missed += end - self._edge_last - 1   # the next sample is past the window: its last edges missed
        return out, bool(edge[-1] >= end - 1)

    def __iter__(self) -> Iterator[np.ndarray]:
        deadline = time.monotonic() + self.seconds + 10.0
        with self._reader as reader:
            reader.seek_k(self.k0)
            done, daemon_gone = False, False
            while not done:
                rows = reader.read()
                if len(rows):
                    out, done = self._window(rows)
                    if len(out):
                        yield out
                    continue
                if daemon_gone:
                    break                       # drained what it wrote before it stopped
                s = self._client._poll_status()
                if s is None:
                    daemon_gone, self.why = True, "the daemon stopped"
                elif s:
                    tw = s.get("telemetry_writer") or {}
                    if tw.get("state") == _stopped_state():
                        self.why = _stopped_text(tw)
                        break
                    daemon_gone = s.get("state") != "running"
                    self.why = f"the daemon is {s.get('state')}" if daemon_gone else None
                if daemon_gone:
                    continue                    # one more pass over what it flushed
                if time.monotonic() > deadline:
                    self.why = "timed out waiting for the telemetry"
                    break
                time.sleep(0.1)

    def notes(self) -> list:
        """One line for each shortfall after the iteration: samples lost (and why), clock edges the loop missed."""
        out = []
        if self.lost:
            out.append(f"{self.lost} of {self.n_edges} samples missing"
                       f"{': ' + self.why if self.why else ' (dropped by the daemon: see status telemetry_writer)'}")
        if self.missed:
            out.append(f"the loop missed {self.missed} of the {self.n_edges} clock edges of these {self.seconds:g} s "
                       f"(no sample at them: see status late/missed)")
        return out


# --------------------------------------------------------------------------- the client
class Client:
    """A running piezo-rt daemon, from Python: status, set, record, stream, capture, trajectories, stop.

    Parameters
    ----------
    config : str, os.PathLike or piezo_rt.config.Config, optional
        The daemon's config (a file, or a preset's name such as ``"sim"``): its ``daemon.socket_path`` (empty: the default runtime directory,
        :mod:`piezo_rt.paths`) and whose daemon to believe (``daemon.allowed_uids``/``allowed_users``).
        Default: the packaged preset ``sim.yaml``, as ``piezo-rt status`` without ``--config``.
    socket : str or os.PathLike, optional
        The control socket, overriding the config's. With ``socket`` alone only a daemon of root or of
        our own uid is believed.
    timeout_s : float, optional
        Bound on each request (s); ``stop`` and ``set`` wait longer where the daemon does.

    The client keeps no connection between calls (the daemon closes idle ones); streams hold one each
    and count as the daemon's clients (``daemon.max_clients``). As a context manager it closes the
    streams it opened; it never stops the daemon (:meth:`stop` does).
    """

    def __init__(self, config=None, socket=None, timeout_s: float = 10.0):
        from .. import config as C
        from .. import paths
        self.timeout_s = float(timeout_s)
        if socket is not None and config is None:
            self.socket_path, self.trusted_uids, self.config = os.fspath(socket), (), None
        else:
            if config is not None and not isinstance(config, C.Config) and not os.path.exists(config):
                name = os.path.basename(os.fspath(config))     # "sim", or configs/sim.yaml outside the repository
                if os.sep not in os.fspath(config) or (name.endswith(".yaml") and name in C.presets()):
                    config = C.preset_path(name)
            cfg = config if isinstance(config, C.Config) else C.load(config or C.default_config())
            self.config = cfg
            self.socket_path = os.fspath(socket) if socket is not None else str(paths.socket_path(cfg.daemon))
            self.trusted_uids = trusted_uids(cfg.daemon)
        self._streams: list[Stream] = []

    def __repr__(self):
        return f"Client(socket={self.socket_path!r})"

    # -- plumbing -------------------------------------------------------------
    def _call(self, obj: dict, timeout_s: Optional[float] = None) -> dict:
        reply = connection.request(self.socket_path, obj, timeout_s=timeout_s or self.timeout_s,
                            trusted_uids=self.trusted_uids)
        if not reply.get("ok", False):
            raise refusal(reply)
        return reply

    def _connect(self, timeout_s: Optional[float] = None) -> connection.Connection:
        return connection.Connection(self.socket_path, timeout_s or self.timeout_s, self.trusted_uids)

    def _poll_status(self) -> Optional[dict]:
        """The status reply; None once the daemon is gone; {} for a failed or refused request (try again)."""
        try:
            reply = connection.request(self.socket_path, {"cmd": "status"}, timeout_s=self.timeout_s,
                                trusted_uids=self.trusted_uids)
        except (DaemonNotRunning, ConnectionError):
            return None
        except (OSError, ValueError, ClientError):
            return {}
        return reply if reply.get("ok") else {}

    # -- the daemon's state ----------------------------------------------------
    def status(self) -> Status:
        """The daemon's state, counters and figures now: a :class:`Status` (the fields of ``status --json``).

        Raises :class:`~piezo_rt.errors.DaemonNotRunning` if no daemon listens on the socket.
        """
        return Status.from_reply(self._call({"cmd": "status"}))

    def state(self) -> Status:
        """:meth:`status` with only the state, the counters, ``uptime_s`` (s), the trip, the telemetry file and
        ``startup``; the figures over the ring are None. Cheap to poll (``piezo-rt start`` polls it)."""
        return Status.from_reply(self._call({"cmd": "status", "only": "state"}))

    def learning_table(self) -> dict:
        """The learned feedforward's table (controller.learning): ``harmonics``, ``table_v`` (per harmonic
        its amplitude [re, im], in (V)), ``reference`` (the parameters it was learned for), ``period_s``, ``periods_learned``."""
        return self._call({"cmd": "learning"})

    def save_learning_table(self, path) -> dict:
        """Write :meth:`learning_table` to ``path`` (JSON); returns it."""
        import json
        t = self.learning_table()
        with open(path, "w", encoding="utf-8") as f:
            json.dump({k: t[k] for k in ("reference", "harmonics", "period_s", "table_v", "periods_learned")}, f)
        return t

    def load_learning_table(self, path) -> dict:
        """Load a table saved by :meth:`save_learning_table` back into the running loop: only for the same
        reference and learning design (:class:`~piezo_rt.errors.RequestError` otherwise); it plays from the
        next sample and learning goes on from it."""
        import json
        with open(path, encoding="utf-8") as f:
            saved = json.load(f)
        return self._call({"cmd": "learning", "load": saved})

    def set(self, changes: Optional[dict] = None, /, **kw) -> dict:
        """Change parameters while running, validated and applied between two samples (bumpless).

        ``set({"reference.freqs_hz": 10, "controller.rho2": 0.8})``, ``set(**{"reference.amplitude_nm": 200})``
        or, without dots, ``set(reference__amplitude_nm=200)`` (``__`` stands for ``.``). Values in the keys'
        units (nm, Hz, V, V/nm, ...; ``piezo-rt check`` documents each). The settable keys are
        :data:`piezo_rt.daemon.process.SETTABLE`; safety limits may only get stricter. A change of
        ``reference.kind`` restarts the reference through a transition at ``reference.slew_nm_s``.
        ``"reference.file": PATH`` reads PATH here (one value per line, scaled by ``reference.amplitude_nm``
        plus ``reference.offset_nm``, played at ``reference.file_rate_hz``) and uploads it as
        :meth:`load_trajectory` does.

        Returns the daemon's reply: ``applied`` (the values), ``sample`` (the loop sample by which they
        applied), ``trajectory`` (when one plays). Raises :class:`~piezo_rt.errors.RequestError` with
        ``key`` and ``allowed`` (e.g. ``"must be in [0, 20] (V)"``); nothing changes then.
        """
        values = dict(changes or {})
        values.update({k.replace("__", "."): v for k, v in kw.items()})
        if not values:
            raise UsageError("set needs at least one KEY=VALUE")
        if "reference.file" in values:
            from ..control import reference as ref
            path = values["reference.file"]
            try:
                samples = ref.read_samples(path)
            except ConfigError as exc:
                raise RequestError(str(exc), key="reference.file", allowed="a file of one number per line") from None
            return self._set_trajectory(samples, {**values, "reference.file": os.fspath(path)})
        return self._call({"cmd": "set", "values": values}, timeout_s=max(self.timeout_s, 10.0))

    def load_trajectory(self, samples_nm, rate_hz: float, **changes) -> dict:
        """Play a sampled trajectory from now on: ``samples_nm`` (nm, absolute positions) at ``rate_hz`` (Hz).

        Checked by the daemon before it is accepted: every sample within the stroke (the safety sensor
        range ``safety.sensor_min_v..sensor_max_v`` through the calibration ``sensor.nm_per_v``,
        ``offset_nm``); its rate of change, ``max |Δy| · rate_hz`` including the jump from the last sample
        back to the first (it repeats), at most ``reference.slew_nm_s`` and at most
        ``safety.slew_v_per_s · controller.feedforward.gain_nm_per_v``; at most
        ``daemon.max_trajectory_samples`` samples, ``rate_hz`` at most the loop rate. Each sample is held
        for ``1 / rate_hz``. It starts bumplessly: ``y_r`` moves from where the reference is to the first
        sample at ``reference.slew_nm_s``, then the trajectory plays from its start (``status().trajectory``:
        ``state`` transition or playing, ``index``). ``changes``: other settable keys applied with it
        (dotted keys via ``**{...}``, or ``__`` for ``.``).

        Returns the daemon's reply (as :meth:`set`); raises :class:`~piezo_rt.errors.RequestError`.
        """
        samples = np.ascontiguousarray(samples_nm, dtype="<f8").reshape(-1)
        values = {k.replace("__", "."): v for k, v in changes.items()}
        values = {"reference.amplitude_nm": 1.0, "reference.offset_nm": 0.0, **values,
                  "reference.file_rate_hz": float(rate_hz)}
        return self._set_trajectory(samples, values)

    def _set_trajectory(self, samples, values: dict) -> dict:
        samples = np.ascontiguousarray(samples, dtype="<f8").reshape(-1)
        if not len(samples):
            raise RequestError("reference.file: the trajectory has no samples", key="reference.file",
                                   allowed="at least one sample")
        with self._connect() as conn:
            begin = self._upload_call(conn, {"cmd": "trajectory", "op": "begin", "samples": int(len(samples))})
            uid, chunk = begin["upload"], int(begin["chunk_samples"])
            for i in range(0, len(samples), chunk):
                data = base64.b64encode(samples[i:i + chunk].tobytes()).decode("ascii")
                self._upload_call(conn, {"cmd": "trajectory", "op": "data", "upload": uid, "offset": i, "data": data})
            return self._upload_call(conn, {"cmd": "set", "values": values, "trajectory": uid},
                                     timeout_s=max(self.timeout_s, 10.0))

    def _upload_call(self, conn: connection.Connection, obj: dict, timeout_s: Optional[float] = None) -> dict:
        for _ in range(200):
            reply = conn.call(obj, timeout_s=timeout_s or self.timeout_s)
            if reply.get("ok"):
                return reply
            if not str(reply.get("error", "")).startswith("too many requests"):
                raise refusal(reply)
            time.sleep(0.05)                # the connection's request rate (daemon.max_requests_per_s)
        raise refusal(reply)

    # -- motion (docs/motion.md) ---------------------------------------------------
    def move(self, target_nm: float, wait: bool = True, timeout_s: Optional[float] = None,
             relative: bool = False, poll_s: float = 0.005) -> dict:
        """Move to ``target_nm`` (nm) along a profile bounded by ``motion.max_speed_nm_s`` and
        ``motion.max_accel_nm_s2``, bumpless from what the reference was doing, then hold there.

        ``wait``: return once on target (|e| <= ``motion.on_target_nm`` for ``motion.settle_s``); a move to
        where it already holds on target returns at once (``already_on_target`` True). ``timeout_s``
        (default: the client's) bounds the wait: then :class:`~piezo_rt.errors.GoalNotMet` names the
        residual error. Returns the daemon's reply plus, waited, ``readback_nm``, ``error_nm`` and ``waited_s``.
        """
        t0 = time.monotonic()
        out = self._call({"cmd": "move", "target_nm": float(target_nm), "relative": bool(relative)})
        if not wait or out.get("already_on_target"):
            return {**out, "waited_s": 0.0}
        return self.wait_on_target(out["target_nm"], self.timeout_s if timeout_s is None else timeout_s, t0,
                                   poll_s, out)

    def move_by(self, delta_nm: float, wait: bool = True, timeout_s: Optional[float] = None) -> dict:
        """:meth:`move` by ``delta_nm`` (nm) from the setpoint (a move's target, else the reference now)."""
        return self.move(delta_nm, wait=wait, timeout_s=timeout_s, relative=True)

    def wait_on_target(self, target_nm: float, timeout_s: float, t0: Optional[float] = None,
                       poll_s: float = 0.005, reply: Optional[dict] = None, cancelled=None) -> dict:
        """Wait until the daemon reports on target at ``target_nm`` (nm); GoalNotMet after ``timeout_s`` (s).
        ``cancelled``: a callable; once it returns true the wait ends, the reply's ``cancelled`` True."""
        t0 = time.monotonic() if t0 is None else t0
        while not (cancelled is not None and cancelled()):
            s = self.motion()
            if s.get("on_target") and s.get("setpoint_nm") == target_nm:
                return {**(reply or {}), "on_target": True, "readback_nm": s["readback_nm"],
                        "error_nm": s["readback_nm"] - target_nm, "waited_s": time.monotonic() - t0}
            if s.get("state") != "running":
                raise GoalNotMet(f"move to {target_nm:g} nm: the daemon is {s.get('state')} (trip: {s.get('trip')})")
            if time.monotonic() - t0 > timeout_s:
                y = s.get("readback_nm")
                raise GoalNotMet(f"move to {target_nm:g} nm: not on target after {timeout_s:g} s: readback {y:g} nm, "
                                 f"residual error {y - target_nm:+g} nm (motion.on_target_nm for motion.settle_s)")
            time.sleep(poll_s)
        return {**(reply or {}), "on_target": False, "cancelled": True, "waited_s": time.monotonic() - t0}

    def motion(self) -> dict:
        """The motion fields of :meth:`status` (``setpoint_nm``, ``readback_nm`` (nm), ``on_target``, ``moving``,
        ``on_target_s``, ``stroke_nm``) with ``state`` and ``trip``, none of the figures over the ring: cheap to
        poll (a move's wait polls it)."""
        return self._call({"cmd": "status", "only": "motion"})

    def stop_motion(self) -> dict:
        """Hold where the reference can stop (braking at ``motion.max_accel_nm_s2``); the reply's ``target_nm`` (nm)."""
        return self._call({"cmd": "stop_motion"})

    def scan(self, amplitude_nm: Optional[float] = None, line_rate_hz: Optional[float] = None,
             lines: Optional[int] = None, shape: Optional[str] = None, offset_nm: Optional[float] = None,
             usable: Optional[float] = None) -> dict:
        """Start a raster (reference kind raster) now: ``lines`` lines (0: continuous) of ``amplitude_nm`` from
        ``offset_nm`` (nm) at ``line_rate_hz`` (Hz), ``shape`` triangle or sawtooth, ``usable`` the fraction of a line at
        constant speed (telemetry flag ``line``); unnamed ones keep the daemon's values. Returns the reply
        with ``duration_s`` (None: continuous); ``status().raster`` gives the error in the lines' usable part.
        """
        req = {"cmd": "scan"}
        for k, v in (("amplitude_nm", amplitude_nm), ("line_rate_hz", line_rate_hz), ("lines", lines),
                     ("shape", shape), ("offset_nm", offset_nm), ("usable", usable)):
            if v is not None:
                req[k] = v
        return self._call(req)

    def stop(self, timeout_s: float = 60.0) -> Summary:
        """Stop the daemon: it ramps the output to 0 V, flushes telemetry and exits; returns its :class:`Summary`."""
        return Summary.from_reply(self._call({"cmd": "stop"}, timeout_s=timeout_s))

    # -- telemetry ---------------------------------------------------------------
    def telemetry_info(self) -> dict:
        """Where the telemetry goes now: ``telemetry`` (the file), ``sample`` (the loop's sample now),
        ``records_written``, ``sample_rate_hz`` (Hz), ``telemetry_writer`` (its state)."""
        return self._call({"cmd": "record"})

    def recording(self, seconds: float) -> Recording:
        """The next ``seconds`` (s) of sample-clock time of telemetry from the daemon's files, as an iterable of
        chunks (lossless; :class:`Recording`)."""
        return Recording(self, seconds)

    def record(self, seconds: float) -> np.ndarray:
        """The next ``seconds`` (s) of sample-clock time (``seconds * sample_rate_hz`` clock edges) of telemetry:
        a structured array of the telemetry dtype (``RECORD_DTYPE``).

        Fields (``piezo_rt.runtime.layout.FIELDS``): ``k`` (int64, loop sample), ``t_s`` (float64, s, sample
        clock), ``y_nm``, ``yr_nm``, ``e_nm`` (nm), ``u_v`` (V, the amplifier command), ``sigma_hat``,
        ``e_hat0..3`` (nm/τ^k), ``latency_us`` (µs), all float32, and ``flags`` (uint16: 1 late, 2 clamped,
        4 slew-limited, 8 ramp, 16 tripped, 32 resumed; ``d["flags"] & 16``). Read from the telemetry files
        the daemon writes (nothing is lost that reached the disk); fewer samples than the window's clock
        edges (the daemon stopped, telemetry stopped, the loop missed edges) come with a warning saying why.
        """
        rec = self.recording(seconds)
        chunks = list(rec)
        data = np.concatenate(chunks) if chunks else np.empty(0, RECORD_DTYPE)
        for note in rec.notes():
            warnings.warn(f"record: {note}", stacklevel=2)
        return data

    def stream(self, channels=None, decimate: int = 1, backlog_s: float = 0.0,
               queue_blocks: Optional[int] = None) -> Stream:
        """Subscribe to the live telemetry: a :class:`Stream` of numpy blocks while the daemon runs.

        ``channels``: telemetry field names (default all; ``k`` always comes first); ``decimate``: keep the
        samples with ``k % decimate == 0`` (no filtering: a scope's sample mode); ``backlog_s``: start that
        many seconds back (s, at most the daemon's telemetry ring, ``daemon.ring_seconds``);
        ``queue_blocks``: the daemon's queue for this subscriber (default and at most
        ``daemon.stream_queue_blocks``; a subscriber that falls behind loses the oldest blocks and is told).
        Blocks come every ``daemon.stream_block_s``. Wire format: ``docs/stream.md``.
        """
        req = {"cmd": "stream", "decimate": decimate, "backlog_s": backlog_s}
        if channels is not None:
            req["channels"] = [channels] if isinstance(channels, str) else list(channels)
        if queue_blocks is not None:
            req["queue_blocks"] = queue_blocks
        conn = self._connect()
        try:
            reply = conn.call(req, timeout_s=self.timeout_s)
            if not reply.get("ok"):
                raise refusal(reply)
        except BaseException:
            conn.close()
            raise
        s = Stream(conn, reply["stream"])
        self._streams = [x for x in self._streams if not x.ended] + [s]
        return s

    def capture(self, trigger: str, pre_s: float = 0.5, post_s: float = 0.5,
                timeout_s: Optional[float] = None) -> Capture:
        """Wait for the next event and keep the samples around it: a :class:`Capture`.

        ``trigger``: ``"trip"``, ``"late"`` or ``"FIELD OP NUMBER"`` (:class:`Trigger`, e.g. ``"e_nm>50"``,
        ``"latency_us>=100"``). ``pre_s``/``post_s``: seconds before and after the event (s); the stream
        starts ``pre_s`` back (at most the ring), so the pre-window is there at once. Only samples after
        the call can trigger. Every sample at full rate comes over the telemetry stream; if the stream
        loses blocks, ``lost_samples`` says so. ``timeout_s``: how long to wait for the event (s; None:
        as long as the daemon runs); raises :class:`~piezo_rt.errors.NoEvent` when it passes.
        """
        cond = Trigger(trigger)
        if not (pre_s >= 0 and post_s >= 0 and math.isfinite(pre_s) and math.isfinite(post_s)):
            raise UsageError(f"capture: --pre {pre_s} / --post {post_s}: must be >= 0 s")
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self.stream(None, decimate=1, backlog_s=pre_s) as st:
            rate = st.sample_rate_hz
            n_pre, n_post = int(round(pre_s * rate)), int(round(post_s * rate))
            arm_k = -math.inf if st.now_k is None else st.now_k + 1
            pre: collections.deque = collections.deque()
            kept = 0
            trig_k, after, reason = None, [], None
            while True:
                wait = st.timeout_s
                if trig_k is None and deadline is not None:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise NoEvent(f"capture: no {cond.text!r} event within {timeout_s:g} s")
                    wait = min(wait, remaining)
                try:
                    block = st.read(timeout_s=wait)
                except NoReply:
                    if trig_k is None and deadline is not None and time.monotonic() >= deadline:
                        raise NoEvent(f"capture: no {cond.text!r} event within {timeout_s:g} s") from None
                    raise
                if block is None:
                    reason = "the daemon stopped"
                    break
                if trig_k is None:
                    armed = block["k"] >= arm_k
                    i = cond.first(block[armed]) if armed.any() else None
                    if i is None:
                        pre.append(block)
                        kept += len(block)
                        while pre and kept - len(pre[0]) >= n_pre:
                            kept -= len(pre.popleft())
                        continue
                    j = int(np.flatnonzero(armed)[i])
                    trig_k = int(block["k"][j])
                    pre.append(block[:j])
                    after.append(block[j:])
                else:
                    after.append(block)
                if after and after[-1]["k"][-1] >= trig_k + n_post:
                    break
            lost = st.lost_samples + st.skipped
        if trig_k is None:
            data = np.concatenate(list(pre)) if pre else np.empty(0, st.dtype)
            data = data[-n_pre:] if n_pre else data[:0]
        else:
            data = np.concatenate(list(pre) + after)
            data = data[(data["k"] >= trig_k - n_pre) & (data["k"] <= trig_k + n_post)]
        out = np.zeros(len(data), RECORD_DTYPE)
        for f in rl.FIELDS:
            out[f] = data[f]
        complete = trig_k is not None and len(out) > 0 and out["k"][0] <= trig_k - n_pre and \
            out["k"][-1] >= trig_k + n_post
        if trig_k is not None and not complete and reason is None:
            reason = "the stream ended early"
        if trig_k is not None and out["k"][0] > trig_k - n_pre and reason is None:
            reason = "less history than --pre (the ring)"
        return Capture(data=out, trigger_k=trig_k, trigger=cond.text, pre_s=float(pre_s), post_s=float(post_s),
                       lost_samples=int(lost), complete=bool(complete), reason=None if complete else reason)

    # -- context manager -------------------------------------------------------
    def close(self) -> None:
        """Close the streams this client opened (the daemon keeps running)."""
        for s in self._streams:
            s.close()
        self._streams = []

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
