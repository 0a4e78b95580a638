"""``piezo-rt scope``: a live view of the telemetry stream (halscope / PIMikroMove style), and PNG snapshots.

Four traces against the sample-clock time ``t_s``: the position ``y`` with the reference
``y_r`` (nm), the error ``e`` (nm), the command ``u`` (V) and the loop latency (µs, late
samples marked). The data come from the daemon's telemetry stream (:meth:`Client.stream`,
``docs/stream.md``), every ``decimate``-th sample (default: at most :data:`MAX_POINTS`
points a trace over the window). Live: a rolling window; space pauses and resumes the
view (the stream goes on), ``a`` toggles autoscale. :func:`snapshot` writes one PNG with
matplotlib's Agg backend and needs no display.
"""

from __future__ import annotations

import collections
import math
import threading
import time

import numpy as np

from ..control.layout import FLAG_LATE

#: the stream's channels the scope shows (``k`` comes with every block)
CHANNELS = ("t_s", "y_nm", "yr_nm", "e_nm", "u_v", "latency_us", "flags")
#: one axis per entry: (telemetry fields, y label)
PANELS = ((("y_nm", "yr_nm"), "position (nm)"), (("e_nm",), "error e (nm)"), (("u_v",), "command u (V)"),
          (("latency_us",), "latency (µs)"))
LABELS = {"y_nm": "y", "yr_nm": "y_r", "e_nm": "e", "u_v": "u", "latency_us": "latency"}
#: most points a trace gets by default (the decimation follows from the window and the rate)
MAX_POINTS = 20000


def auto_decimate(sample_rate_hz, window_s, max_points=MAX_POINTS):
    """The smallest decimation that keeps ``window_s`` of samples at ``sample_rate_hz`` within ``max_points``."""
    return max(1, int(math.ceil(sample_rate_hz * window_s / max_points)))


def _figure(fig):
    """Four stacked axes sharing the time axis, and a line per trace: ``(axes, {field: Line2D})``."""
    axes = fig.subplots(len(PANELS), 1, sharex=True)
    lines = {}
    for ax, (fields, label) in zip(axes, PANELS):
        for f in fields:
            (lines[f],) = ax.plot([], [], lw=0.8, label=LABELS[f])
        ax.set_ylabel(label)
        ax.grid(True, lw=0.3)
        if len(fields) > 1:
            ax.legend(loc="upper right", fontsize="small")
    (lines["late"],) = axes[-1].plot([], [], "r.", ms=3, label="late")
    axes[-1].set_xlabel("t (s, sample clock)")
    return axes, lines


def _show(axes, lines, data, autoscale=True, window_s=None):
    """Put ``data`` (a structured block of the scope's channels) on the lines."""
    t = data["t_s"]
    for ax, (fields, _) in zip(axes, PANELS):
        for f in fields:
            lines[f].set_data(t, data[f])
    late = (data["flags"].astype(np.int64) & FLAG_LATE) != 0
    lines["late"].set_data(t[late], data["latency_us"][late])
    if autoscale:
        for ax in axes:
            ax.relim()
            ax.autoscale_view()
    if len(t):
        t1 = float(t[-1])
        t0 = t1 - window_s if window_s else float(t[0])
        axes[0].set_xlim(t0, t1 if t1 > t0 else t0 + 1e-3)


def collect(client, seconds, decimate=None, timeout_s=None):
    """The last ``seconds`` of the stream's scope channels: ``(data, stream)``.

    Starts ``seconds`` back (the ring's history, at once) and reads on until the data span ``seconds`` or
    the stream ends.
    """
    if decimate is None:
        decimate = auto_decimate(client.status().sample_rate_hz, seconds)
    st = client.stream(CHANNELS, decimate=decimate, backlog_s=seconds)
    deadline = time.monotonic() + seconds + (30.0 if timeout_s is None else timeout_s)
    blocks, n_span = [], int(round(seconds * st.sample_rate_hz))
    with st:
        while time.monotonic() < deadline:
            b = st.read(timeout_s=max(deadline - time.monotonic(), 0.001))
            if b is None:
                break
            blocks.append(b)
            k_last = b["k"][-1]
            if k_last - blocks[0]["k"][0] >= n_span - st.decimate and \
                    (st.now_k is None or k_last >= st.now_k):
                break
    data = np.concatenate(blocks) if blocks else np.empty(0, st.dtype)
    if len(data):
        data = data[data["k"] > data["k"][-1] - n_span]
    return data, st


def snapshot(client, path, seconds=2.0, decimate=None):
    """Write one PNG of the last ``seconds`` (s) of the stream to ``path`` (Agg: no display needed).

    Returns ``{"path", "samples", "k": (first, last), "decimate", "data", "figure", "lines"}``: ``data`` is
    what was plotted (a structured array of :data:`CHANNELS` and ``k``), ``lines`` the matplotlib lines by
    field (``y_nm``, ``yr_nm``, ``e_nm``, ``u_v``, ``latency_us``, ``late``).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from ..errors import UsageError
    if not seconds > 0:
        raise UsageError(f"--seconds {seconds:g}: must be > 0")
    data, st = collect(client, seconds, decimate)
    if not len(data):
        raise UsageError("scope: the stream gave no samples (is the daemon running?)")
    fig = Figure(figsize=(10, 8))
    FigureCanvasAgg(fig)
    axes, lines = _figure(fig)
    _show(axes, lines, data)
    fig.suptitle(f"piezo-rt: {len(data)} samples, k {int(data['k'][0])}..{int(data['k'][-1])}, "
                 f"decimate {st.decimate}, loop at {st.sample_rate_hz:g} Hz")
    fig.savefig(path, dpi=80)
    return {"path": str(path), "samples": len(data), "k": (int(data["k"][0]), int(data["k"][-1])),
            "decimate": st.decimate, "data": data, "figure": fig, "lines": lines}


class LiveScope:
    """The live scope's state: the stream, a rolling buffer of ``window_s`` (s), the figure and its keys.

    A thread reads the stream into the buffer; :meth:`update` (matplotlib's timer calls it every
    ``refresh_s``) puts the buffer on the lines unless paused; :meth:`on_key`: space pauses and resumes
    the view (the stream goes on), ``a`` toggles autoscale (on at start). Works with any backend (Agg too).
    """

    def __init__(self, client, fig, window_s=5.0, decimate=None):
        rate = client.status().sample_rate_hz
        self.window_s = float(window_s)
        self.stream = client.stream(CHANNELS, decimate=decimate or auto_decimate(rate, window_s),
                                    backlog_s=window_s)
        self.rate = rate
        self.n_keep = int(round(window_s * rate))
        self.buf: collections.deque = collections.deque()
        self.lock = threading.Lock()
        self.paused, self.autoscale, self.ended = False, True, False
        self.fig = fig
        self.axes, self.lines = _figure(fig)
        self.thread = threading.Thread(target=self._read, name="scope-stream", daemon=True)
        self.thread.start()

    def _read(self):
        try:
            for b in self.stream:
                with self.lock:
                    self.buf.append(b)
                    while len(self.buf) > 1 and self.buf[-1]["k"][-1] - self.buf[1]["k"][0] >= self.n_keep:
                        self.buf.popleft()
        except Exception:  # noqa: BLE001 - the window says the stream ended
            pass
        self.ended = True

    def data(self):
        """What the buffer holds now (a structured array of :data:`CHANNELS` and ``k``)."""
        with self.lock:
            return np.concatenate(list(self.buf)) if self.buf else np.empty(0, self.stream.dtype)

    def on_key(self, event):
        key = getattr(event, "key", event)
        if key == " ":
            self.paused = not self.paused
        elif key == "a":
            self.autoscale = not self.autoscale

    def update(self, _frame=None):
        if self.paused:
            self.fig.suptitle("paused (space: resume)")
            return []
        data = self.data()
        if len(data):
            _show(self.axes, self.lines, data, autoscale=self.autoscale, window_s=self.window_s)
        st = self.stream
        lost = f", lost {st.lost_blocks} blocks" if st.lost_blocks else ""
        self.fig.suptitle(f"piezo-rt scope: decimate {st.decimate}, loop at {self.rate:g} Hz{lost}"
                          f"{' (autoscale off: a)' if not self.autoscale else ''}"
                          f"{' - the stream ended' if self.ended else ''}")
        return []

    def close(self):
        self.stream.close()


def live(client, window_s=5.0, decimate=None, refresh_s=0.1):
    """The live scope: a rolling ``window_s`` (s) window, redrawn every ``refresh_s`` (s); until the window closes.

    Keys: space pauses/resumes the view, ``a`` toggles autoscale (on at start).
    """
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation
    fig = plt.figure(figsize=(10, 8))
    sc = LiveScope(client, fig, window_s=window_s, decimate=decimate)
    fig.canvas.mpl_connect("key_press_event", sc.on_key)
    anim = FuncAnimation(fig, sc.update, interval=int(refresh_s * 1000), cache_frame_data=False)
    try:
        plt.show()
    finally:
        sc.close()
    return anim
