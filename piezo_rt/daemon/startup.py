"""Where a daemon's start goes: wall time since the process started and process CPU time, phase by phase."""

from __future__ import annotations

import os
import time


def _since_exec_s():
    """Seconds since this process was started (Linux ``/proc/self/stat``, 10 ms ticks), or None."""
    try:
        with open("/proc/self/stat", "rb") as f:
            start_ticks = int(f.read().rsplit(b")", 1)[1].split()[19])        # field 22, starttime
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def startup_point():
    """``(wall_s, cpu_s)`` now: seconds since the process started (or None) and its CPU time (StartupClock)."""
    return _since_exec_s(), time.process_time()


class StartupClock:
    """Where a daemon's start went, phase by phase: wall time since the process started and process CPU time.

    ``status`` reports it as ``startup`` (``piezo-rt bench``'s startup entry shows it): ``import`` (the
    interpreter, this module and what it imports), ``go`` (the daemon of ``piezo-rt start`` only: waiting for
    its go, after the start's own checks), ``config`` (load and validation), ``design`` (observer,
    design vector, loop and reference parameters), ``buffers`` (ring, trajectory banks, device lock, latch,
    the daemon's record), ``kernel_load`` (the hard loop from the numba cache, by the warm-up run),
    ``backend`` (device, telemetry file, control socket) and ``ready`` (threads, real-time setup with
    mlockall, the loop's first sample).
    """

    def __init__(self, marks=()):
        self.marks = [("exec", 0.0, 0.0), *marks]

    def mark(self, phase):
        self.marks.append((phase, *startup_point()))

    def report(self):
        out = {"wall_s": {}, "cpu_s": {}}
        for (_, w0, c0), (name, w1, c1) in zip(self.marks, self.marks[1:]):
            out["wall_s"][name] = round(w1 - w0, 4) if w0 is not None and w1 is not None else None
            out["cpu_s"][name] = round(c1 - c0, 4)
        _, w, c = self.marks[-1]
        out["total_wall_s"], out["total_cpu_s"] = (round(w, 4) if w is not None else None), round(c, 4)
        return out
