"""Trigger pulses for a detector (``daq.trigger``, docs/motion.md#trigger-lines): one bit per sample.

A pulse of ``pulse_samples`` samples starts at each event the config asks for (``daq.trigger.events``):

``line_start``
    the first sample of a raster line's usable part (telemetry ``FLAG_LINE`` rising);
``pixel``
    every ``pixel_samples`` samples inside a line's usable part, counted from its first sample
    (pixel 0 is the line start);
``on_target``
    the sample on which the stage comes on target (|e| within ``motion.on_target_nm`` for
    ``motion.settle_s`` while the reference holds: :func:`piezo_rt.control.reference.reference_on_target`).

The state is an int64 vector ``tg`` (``TG_*`` of :mod:`piezo_rt.control.layout`; the loop keeps it in its
backend's ``bi``, so that the backend's write puts the level out with the command of the same sample).
:func:`trigger_step` is allocation-free; when the loop ramps to 0 V the line is low.
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel
from .layout import (TG_EDGES, TG_LEFT, TG_ON, TG_OUT, TG_PIXEL_K, TG_PIXEL_N, TG_PREV_LINE, TG_PREV_ONT, TG_PULSE_N,
                     TG_SIZE, TRIGGER_BITS, TRIGGER_ON_LINE_START, TRIGGER_ON_PIXEL, TRIGGER_ON_TARGET)


def events_mask(events):
    """``tg[TG_ON]`` of the ``daq.trigger.events`` names."""
    return int(sum(TRIGGER_BITS[name] for name in set(events)))


def configure(tg, tcfg):
    """Fill the parameters of ``tg`` from a :class:`~piezo_rt.config.TriggerConfig` (``None`` or no line: off)
    and clear its state."""
    tg[:TG_SIZE] = 0
    if tcfg is None or not tcfg.line:
        return tg
    tg[TG_ON] = events_mask(tcfg.events)
    tg[TG_PIXEL_N] = tcfg.pixel_samples
    tg[TG_PULSE_N] = tcfg.pulse_samples
    return tg


@kernel
def trigger_step(tg, in_line, on_target, off):
    """The trigger line's level for this sample (1 high, 0 low), and its state advanced by one sample.

    Parameters
    ----------
    tg : int64[:]
        Trigger vector (``TG_*``).
    in_line : bool
        The sample is in a raster line's usable part (``FLAG_LINE``).
    on_target : bool
        The stage is on target.
    off : bool
        The loop ramps to 0 V: the line goes (and stays) low.
    """
    on = tg[TG_ON]
    start = in_line and tg[TG_PREV_LINE] == 0
    ont = on_target and tg[TG_PREV_ONT] == 0
    tg[TG_PREV_LINE] = 1 if in_line else 0
    tg[TG_PREV_ONT] = 1 if on_target else 0
    if start:
        tg[TG_PIXEL_K] = 0
    event = False
    if in_line:
        if (on & TRIGGER_ON_LINE_START) != 0 and start:
            event = True
        if (on & TRIGGER_ON_PIXEL) != 0 and tg[TG_PIXEL_N] > 0 and tg[TG_PIXEL_K] % tg[TG_PIXEL_N] == 0:
            event = True
        tg[TG_PIXEL_K] += 1
    if (on & TRIGGER_ON_TARGET) != 0 and ont:
        event = True
    if off:
        tg[TG_LEFT] = 0
    elif event:
        tg[TG_LEFT] = tg[TG_PULSE_N]
    out = np.int64(0)
    if tg[TG_LEFT] > 0:
        tg[TG_LEFT] -= 1
        out = np.int64(1)
    if out == 1 and tg[TG_OUT] == 0:
        tg[TG_EDGES] += 1
    tg[TG_OUT] = out
    return out
