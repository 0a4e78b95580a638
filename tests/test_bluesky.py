"""The Bluesky devices (issue 17, item 4; docs/bluesky.md): a real RunEngine against a daemon on the sim backend.

A step scan of :class:`piezo_rt.bluesky.PiezoStage` reads each point on target; a fly scan of
:class:`piezo_rt.bluesky.PiezoRaster` gives its lines as events. Needs the ``bluesky`` extra (the ``test``
extra, and so CI, installs it).
"""

from __future__ import annotations

import numpy as np
import pytest
from harness import realtime_overrides

pytest.importorskip("bluesky", reason="the bluesky extra is not installed (pip install -e '.[test]' installs it)")
pytest.importorskip("ophyd", reason="the bluesky extra is not installed (pip install -e '.[test]' installs it)")

from bluesky import RunEngine  # noqa: E402
from bluesky.plans import fly, scan  # noqa: E402
from ophyd.utils import LimitError  # noqa: E402

from piezo_rt import config as C  # noqa: E402
from piezo_rt.bluesky import PiezoRaster, PiezoStage  # noqa: E402
from piezo_rt.errors import GoalNotMet, UsageError  # noqa: E402


def _run(plan):
    """Run ``plan`` in a fresh RunEngine; the documents it emitted, as (name, doc)."""
    docs = []
    RunEngine({})(plan, lambda name, doc: docs.append((name, doc)))
    return docs


def test_a_step_scan_reads_each_point_on_target(make_cfg, daemons):
    path = make_cfg("bs", **{"motion.max_speed_nm_s": 10000.0})     # the move stop() stops takes seconds
    daemons.start(path)
    tol = C.load(path).motion.on_target_nm
    stage = PiezoStage(name="stage", config=path)
    lo, hi = stage.limits
    assert stage.egu == "nm" and lo < 0 < 5000 < hi

    docs = _run(scan([stage], stage, 0, 5000, 6))
    events = [d for n, d in docs if n == "event"]
    desc = next(d for n, d in docs if n == "descriptor")
    assert desc["data_keys"]["stage"]["units"] == "nm"
    assert (desc["data_keys"]["stage"]["lower_ctrl_limit"], desc["data_keys"]["stage"]["upper_ctrl_limit"]) == (lo, hi)
    assert desc["hints"]["stage"] == {"fields": ["stage"]}
    assert len(events) == 6
    setpoints = [e["data"]["stage_setpoint"] for e in events]
    assert setpoints == pytest.approx(np.linspace(0, 5000, 6), abs=1e-9)
    for e in events:
        assert abs(e["data"]["stage"] - e["data"]["stage_setpoint"]) <= tol, e["data"]
    assert next(d for n, d in docs if n == "stop")["exit_status"] == "success"

    # the same target again: done without a wait on the daemon (the known never-done bug of such devices)
    assert stage.set(5000).wait(10) is None and stage.position == pytest.approx(5000, abs=2 * tol)
    with pytest.raises(LimitError, match="stroke"):
        stage.set(hi + 1000)
    stage.client.set({"motion.on_target_nm": 1e-6})          # below the sensor noise: never on target
    st = stage.set(3000, timeout=0.3)
    with pytest.raises(GoalNotMet, match="residual error"):
        st.wait(30)
    stage.client.set({"motion.on_target_nm": tol})
    st = stage.set(60000)
    stage.stop()
    with pytest.raises(GoalNotMet, match="stopped"):
        st.wait(30)
    s = stage.client.status()
    assert s.trip is None and lo <= s.setpoint_nm <= 60000


def test_a_fly_scan_of_a_raster_gives_its_lines(make_cfg, daemons):
    # in real time (the virtual clock outruns a subscriber), a queue of 20 s: this VM stalls the subscriber
    path = make_cfg("bf", **realtime_overrides(), **{"daemon.stream_queue_blocks": 1000})
    daemons.start(path)
    stage = PiezoStage(name="stage", config=path)
    lines, span, dec = 6, 10000.0, 10
    with pytest.raises(UsageError, match="lines"):
        PiezoRaster(stage, lines=0)                            # continuous: it would never complete
    raster = PiezoRaster(stage, amplitude_nm=span, line_rate_hz=10.0, lines=lines, offset_nm=20000.0,
                         shape="triangle", decimate=dec)
    docs = _run(fly([raster]))
    assert next(d for n, d in docs if n == "stop")["exit_status"] == "success"
    desc = next(d for n, d in docs if n == "descriptor")
    assert desc["name"] == "stage_raster" and desc["data_keys"]["stage_raster_readback"]["units"] == "nm"
    pages = [d for n, d in docs if n == "event_page"]
    data = {k: np.concatenate([np.asarray(p["data"][k]) for p in pages]) for k in pages[0]["data"]}
    k, line = data["stage_raster_k"], data["stage_raster_line"]
    y, yr, e = data["stage_raster_readback"], data["stage_raster_setpoint"], data["stage_raster_error"]
    assert np.all(k % dec == 0) and np.all(np.diff(k) > 0)
    assert sorted(set(line[line >= 0].tolist())) == list(range(lines))
    assert np.all(np.diff(line[line >= 0]) >= 0)                # numbered in order
    for i in range(lines):                  # a line covers the span (less what stalls of this VM's loop skip)
        seg = yr[line == i]
        assert 0.5 * span <= np.ptp(seg) <= span + 0.01, (i, np.ptp(seg))          # float32 telemetry
        assert 20000.0 - 0.01 <= seg.min() and seg.max() <= 20000.0 + span + 0.01
    assert np.allclose(e, y - yr, atol=0.05)                  # the channels where they belong (float32 telemetry)
    assert not stage.client.status().moving                  # the raster ended in its hold


@pytest.mark.parametrize("shape", ["triangle", "sawtooth"])
def test_lines_are_numbered_across_a_stall_that_skips_a_turnaround(shape):
    """The flyer's numbering (plain numpy, no daemon): a run of line samples, a missed turnaround, blocks split."""
    from piezo_rt.bluesky import _Lines
    from piezo_rt.control.layout import FLAG_LINE
    up = np.linspace(0.0, 100.0, 11)
    line2 = up[::-1] if shape == "triangle" else up
    # line 0, a turnaround; line 1 up to its middle, then the loop stalls past the turnaround into line 2
    yr = np.concatenate([up, [105.0, 95.0] if shape == "triangle" else [50.0, 0.0], up[:6], line2[4:]])
    flags = np.concatenate([np.full(11, FLAG_LINE), [0, 0], np.full(6 + 7, FLAG_LINE)]).astype(float)
    lines = _Lines()
    got = np.concatenate([lines.number(flags[:15], yr[:15]), lines.number(flags[15:], yr[15:])])
    want = np.concatenate([np.zeros(11), [-1, -1], np.ones(6), np.full(7, 2)])
    if shape == "triangle":
        want[19] = 1               # from 50 to 60 after the stall: still up, so the first step down starts line 2
    assert got.tolist() == want.astype(int).tolist() and lines.count == 3
