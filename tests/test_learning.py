"""The learned feedforward (controller.learning) on the virtual clock: convergence proven, then measured."""

import numpy as np
import pytest

from piezo_rt import config as C
from piezo_rt.control import controller as ctl
from piezo_rt.control import layout as cl
from piezo_rt.control import learning
from piezo_rt.control import reference as ref
from piezo_rt.errors import ConfigError
from piezo_rt.runtime import learning_design as LD
from piezo_rt.runtime.loop import SimulatedRun
from piezo_rt.runtime.offline import simulate
from piezo_rt.tools import experiments as E
from piezo_rt.tools import margins as M

SIM = C.replace(C.load("configs/sim.yaml"), **{"daq.clock": "virtual"})


def _on(cfg, **over):
    return C.replace(cfg, **{"controller.learning.enabled": True, **over})


def _sync_rms(rec, f_hz, t0, t1):
    n = int(round(1.0 / (f_hz * rec.cfg.period_s)))
    return float(np.sqrt(np.mean(E.synchronous_error(rec.e_nm[rec.window(t0, t1)], n) ** 2)))


def test_off_by_default_and_the_design_vector_unchanged_when_off():
    assert not SIM.controller.learning.enabled
    od = LD.design_vector(E.sine_config(SIM, [100.0]))
    assert od[cl.OD_L_ON] == 0.0
    assert np.array_equal(od, ctl.design_vector(E.sine_config(SIM, [100.0])))


@pytest.mark.parametrize("f_hz, amp_nm, most", [(100.0, 312.5, 0.1), (50.0, 5000.0, 0.1), (100.0, 40000.0, 0.2)])
def test_learning_cuts_the_synchronous_error(f_hz, amp_nm, most):
    runs = {}
    for on in (False, True):
        c = E.sine_config(SIM, [f_hz], amp_nm, **{"controller.learning.enabled": on})
        r = simulate(c, 6.0)
        assert not r.tripped
        assert not np.any(r.flags[r.window(0.0)] & cl.FLAG_SLEW)
        j = r.judge(5.0, 6.0)
        assert not j["limit_cycle"], j
        runs[on] = _sync_rms(r, f_hz, 5.0, 6.0)
    assert runs[True] <= most * runs[False], runs


def test_the_check_admits_the_nominal_and_names_the_members_it_refuses():
    c = _on(E.sine_config(SIM, [100.0]))
    res = LD.check(c, M.family(c))
    assert res["margin"] >= LD.MIN_MARGIN
    fam = {m["name"]: m for m in res["family"]}
    assert fam["model"]["admitted"]
    for m in res["family"]:
        assert m["admitted"] == (m["rho"] <= 1.0 - LD.MIN_MARGIN)


def test_a_gain_that_does_not_converge_is_refused_with_its_margin():
    c = _on(E.sine_config(SIM, [100.0]), **{"controller.learning.gain": 1.95})
    with pytest.raises(ConfigError, match=r"controller.learning.gain: .*margin -?\+?0\.\d+"):
        LD.check(c)
    with pytest.raises(ConfigError, match="controller.learning.gain"):
        LD.design_vector(c)              # nothing runs with it


def test_a_step_cannot_learn():
    c = _on(C.replace(SIM, **{"reference.kind": "step"}))
    with pytest.raises(ConfigError, match="controller.learning.enabled"):
        LD.design(c)


def test_on_every_admitted_member_the_period_error_falls_and_never_grows_three_periods_in_a_row():
    base = _on(E.sine_config(SIM, [100.0], 312.5, **{"stage.sensor.noise_nm_rms": 0.0}))
    res = LD.check(base, M.family(base))
    admitted = [m["name"] for m in res["family"] if m["admitted"]]
    assert "model" in admitted
    for name, member in M.family(base):
        if name not in admitted:
            continue
        off = E.period_errors(simulate(C.replace(member, **{"controller.learning.enabled": False}), 5.0), 0.01)
        pe = E.period_errors(simulate(member, 5.0), 0.01)
        assert pe[-1] <= off[-1] / 3.0, (name, pe[-1], off[-1])
        # while it learns (above twice the floor it settles on: below, the AI's quantisation makes it wander)
        floor = np.median(pe[-100:])
        learning_ = pe[1:np.nonzero(pe > 2.0 * floor)[0][-1] + 2]
        grows = np.diff(learning_) > 0.0
        run = max((len(s) for s in "".join("1" if g else "0" for g in grows).split("0")), default=0)
        assert run <= 2, (name, run, learning_)


def test_a_multisine_and_a_triangle_learn_too():
    for c, f in ((E.sine_config(SIM, [50.0, 100.0], 312.5), 50.0),
                 (C.replace(E.sine_config(SIM, [50.0], 2500.0), **{"reference.kind": "triangle"}), 50.0)):
        off, on = simulate(c, 4.0), simulate(_on(c), 4.0)
        assert not on.tripped
        assert _sync_rms(on, f, 3.0, 4.0) <= 0.25 * _sync_rms(off, f, 3.0, 4.0)


def test_a_changed_reference_resets_and_stops_the_table():
    c = _on(E.sine_config(SIM, [100.0]))
    run = SimulatedRun(c, 4000)
    run()
    assert run.cs[cl.CS_L_PERIODS] > 5 and run.cs[cl.CS_L_RESETS] == 0
    rp = run.rp.copy()
    rp[ref.RP_AMPLITUDE_NM] *= 1.01         # another amplitude
    learning.learning_apply(run.lp, run.od, run.cs, rp, run.rs)
    assert run.cs[cl.CS_L_PERIODS] == 0 and run.cs[cl.CS_L_RESETS] == 1 and run.cs[cl.CS_L_ACTIVE] == 0
    assert np.all(run.cs[cl.CS_L_TAB:cl.CS_L_TAB + 2 * int(run.od[cl.OD_L_NH])] == 0.0)


def test_the_table_is_bounded():
    c = _on(E.sine_config(SIM, [100.0], 40000.0), **{"controller.learning.bound_fraction": 0.001})
    run = SimulatedRun(c, 20000)
    run()
    nh = int(run.od[cl.OD_L_NH])
    tab = run.cs[cl.CS_L_TAB:cl.CS_L_TAB + 2 * nh]
    total = np.abs(tab[0::2] + 1j * tab[1::2]).sum()
    assert total <= run.od[cl.OD_L_BOUND_V] * (1 + 1e-9) and total > 0.5 * run.od[cl.OD_L_BOUND_V]


def test_missed_samples_freeze_the_learning():
    c = _on(E.sine_config(SIM, [100.0]))
    clean = SimulatedRun(c, 4000)
    clean()
    drilled = SimulatedRun(c, 4000, faults="missed@1000:3")
    drilled()
    # the periods around the missed edges are not learned from
    assert drilled.cs[cl.CS_L_PERIODS] < clean.cs[cl.CS_L_PERIODS]


def test_a_trip_clears_the_table():
    c = _on(E.sine_config(SIM, [100.0]))
    run = SimulatedRun(c, 8000, faults="nan@6000")
    run()
    from piezo_rt.runtime import layout as rl
    assert run.ctl[rl.C_TRIP] == cl.TRIP_NAN
    assert run.cs[cl.CS_L_PERIODS] == 0 and run.cs[cl.CS_L_RESETS] == 1


def _learning_cfg(make_cfg, name, learning, **dotted):
    """A test config (harness.make_cfg) with a controller.learning section (the preset has none: all defaults)."""
    import yaml
    path = make_cfg(name, **dotted)
    data = yaml.safe_load(path.read_text())
    data["controller"]["learning"] = learning
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_the_daemon_reports_learning_saves_its_table_and_a_changed_reference_resets_it(make_cfg, daemons, tmp_path):
    from harness import cli, realtime_overrides, status, wait_samples
    from piezo_rt.daemon.client import Client
    from piezo_rt.errors import RequestError
    cfg = _learning_cfg(make_cfg, "learn", {"enabled": True}, **realtime_overrides(),
                        **{"reference.freqs_hz": [50.0]})
    sock, _ = daemons.start(cfg)
    wait_samples(sock, 3000)
    s = status(sock)["learning"]
    assert s["active"] and s["table_harmonics"] > 0 and s["resets"] == 0
    client = Client(socket=sock)
    saved = client.save_learning_table(tmp_path / "table.json")
    assert len(saved["table_v"]) == s["table_harmonics"]
    assert client.load_learning_table(tmp_path / "table.json")["loaded"]        # the same reference: loaded
    assert cli("set", "--socket", sock, "reference.amplitude_nm=300").returncode == 0
    s = status(sock)["learning"]        # a new reference: the table reset, learning designed anew and restarted
    assert s["resets"] == 1 and s["designs"] == 1 and s["off"] is None and s["period_s"] == pytest.approx(0.02)
    with pytest.raises(RequestError, match="another reference"):
        client.load_learning_table(tmp_path / "table.json")
    assert cli("set", "--socket", sock, "controller.learning.gain=0.4").returncode == 2   # fixed while running


def test_check_reports_the_learning_and_refuses_a_gain_that_diverges(make_cfg):
    from harness import cli
    ok = cli("check", _learning_cfg(make_cfg, "chk", {"enabled": True}, **{"reference.freqs_hz": [100.0]}))
    assert ok.returncode == 0 and "learning: margin" in ok.stdout, ok
    assert "resonance" in ok.stderr                     # the family members it refuses are named
    bad = cli("check", _learning_cfg(make_cfg, "chkbad", {"enabled": True, "gain": 1.95},
                                     **{"reference.freqs_hz": [100.0]}))
    assert bad.returncode == 2 and "controller.learning.gain" in bad.stderr and "margin" in bad.stderr, bad
    assert "Traceback" not in bad.stderr


def test_a_reference_change_then_many_periods_does_not_upset_the_loop():
    """After another reference stops the learning, its periods go on ending without a table update (no 0/0)."""
    c = _on(E.sine_config(SIM, [100.0]))
    run = SimulatedRun(c, 2000)
    run()
    rp = run.rp.copy()
    rp[ref.RP_AMPLITUDE_NM] *= 1.01
    learning.learning_apply(run.lp, run.od, run.cs, rp, run.rs)
    for k in range(2000):               # 10 periods of the kernel alone, inactive
        assert learning.learning_step(run.lp, run.od, run.cs, run.rs, 1.0, 0, False, 0) == 0.0
    assert run.cs[cl.CS_L_PERIODS] == 0


def _raster(**over):
    return C.replace(SIM, **{"reference.kind": "raster", "reference.freqs_hz": [50.0], "reference.amplitude_nm": 2000.0,
                             "reference.offset_nm": 20000.0, **over})


def test_a_raster_learns_its_line_pairs():
    """A continuous triangle raster (50 lines/s): the period is a line pair; after learning, its synchronous error
    is at most a fifth of the same raster's without."""
    c = _raster()
    period = LD.design(_on(c)).period_s
    assert period == pytest.approx(2.0 / 50.0)
    off, on = simulate(c, 4.0), simulate(_on(c), 4.0)
    assert not on.tripped and not np.any(on.flags[on.window(1.0)] & cl.FLAG_SLEW)   # (the start slews to 20 µm)
    assert _sync_rms(on, 1.0 / period, 3.0, 4.0) <= 0.2 * _sync_rms(off, 1.0 / period, 3.0, 4.0)


def test_a_raster_of_n_lines_learns_over_its_lines_only():
    """Nothing is played or learned in the run-in, nor after the last line (the run-out and the hold)."""
    c = _on(_raster(**{"reference.raster_lines": 40}))
    t0, t1 = LD.periodic_part_s(c.reference)
    assert t0 > 0.0 and t1 == pytest.approx(t0 + 39 / 50.0 + 0.8 / 50.0)
    run = SimulatedRun(c, int(1.2 / c.period_s))
    first = learning.learning_step(run.lp, run.od, run.cs, run.rs, 5.0, 0, False, 0)      # the run-in: nothing
    assert first == 0.0 and run.cs[cl.CS_L_VALID] == 0.0
    run = SimulatedRun(c, int(1.2 / c.period_s))
    run()
    assert run.cs[cl.CS_L_PERIODS] >= 5                  # it learned over the lines
    assert run.cs[cl.CS_L_CORR_V] == 0.0                 # ... and plays nothing in the hold


def test_a_sampled_periodic_trajectory_learns(tmp_path):
    """A trajectory of samples (kind file: what ``trajectory`` uploads), one period of a waveform with harmonics,
    repeated: its period is its length over its rate, and it learns."""
    n = 400                                               # 20 ms at 20 kHz: 50 Hz
    x = np.arange(n) / n
    y = 0.5 * np.sin(2 * np.pi * x) + 0.2 * np.sin(6 * np.pi * x + 0.3)
    path = tmp_path / "wave.txt"
    np.savetxt(path, y)
    c = C.replace(SIM, **{"reference.kind": "file", "reference.file": str(path), "reference.file_rate_hz": 20000.0,
                          "reference.amplitude_nm": 4000.0, "reference.offset_nm": 20000.0})
    assert LD.design(_on(c)).period_s == pytest.approx(0.02)
    off, on = simulate(c, 3.0), simulate(_on(c), 3.0)
    assert not on.tripped
    assert _sync_rms(on, 50.0, 2.0, 3.0) <= 0.2 * _sync_rms(off, 50.0, 2.0, 3.0)


def test_the_update_is_the_exact_iteration_on_a_period_of_whole_samples():
    """The job's FFT update equals ``C ← Q C + H E`` with E the period's DFT lines (on the table's points)."""
    c = _on(E.sine_config(SIM, [100.0]))
    run = SimulatedRun(c, 10)
    od, cs = run.od, run.cs
    nh, m = int(od[cl.OD_L_NH]), int(od[cl.OD_L_M])
    per = int(round(1.0 / od[cl.OD_L_DX]))
    rng = np.random.default_rng(3)
    e = rng.standard_normal(per)
    for k in range(per):
        learning.learning_step(run.lp, od, cs, run.rs, e[k], 0, False, 0)
    bins = cs[cl.CS_L_BIN:cl.CS_L_BIN + m + 1].copy()
    w = cs[cl.CS_L_WBIN:cl.CS_L_WBIN + m + 1].copy()
    bins[0] += bins[m]
    w[0] += w[m]
    assert np.all(w[:m] > 0.0) and w[:m].sum() == pytest.approx(per)       # every point has samples
    harm = od[cl.OD_L_HARM:cl.OD_L_HARM + nh].astype(int)
    E_m = 2.0 / m * np.fft.fft(bins[:m] / w[:m])[harm]      # the error resampled on the points, its lines
    for k in range(per + 1):                              # the job runs over the next period, then swaps
        learning.learning_step(run.lp, od, cs, run.rs, 0.0, 0, False, 0)
    H = od[cl.OD_L_H:cl.OD_L_H + 2 * nh:2] + 1j * od[cl.OD_L_H + 1:cl.OD_L_H + 2 * nh:2]
    want = H * E_m
    tab = cs[cl.CS_L_TAB:cl.CS_L_TAB + 2 * nh:2] + 1j * cs[cl.CS_L_TAB + 1:cl.CS_L_TAB + 2 * nh:2]
    assert cs[cl.CS_L_PERIODS] == 1
    assert np.allclose(tab, want, rtol=1e-9, atol=1e-12)
    # the played table is its synthesis, c(i/M) = Re Σ C_m e^{j2π m i/M}
    play = cs[cl.CS_L_PLAY + cl.MAX_TABLE + 1:cl.CS_L_PLAY + cl.MAX_TABLE + 1 + m]
    i = np.arange(m)
    assert np.allclose(play, np.real(np.exp(2j * np.pi * np.outer(i, harm) / m) @ tab), atol=1e-12)


# ---------------------------------------------------------------- references set at run time
class _Staged:
    """The hard loop in a thread on the virtual clock, held every ``chunk`` samples by the telemetry's back pressure
    (the ring holds one chunk; the test is its reader), so that new parameters are handed over, as the daemon's
    ``set`` does, at a known sample: after :meth:`take` of chunk ``i`` (the loop waits), at sample
    ``(i + 1) chunk + 1``."""

    def __init__(self, cfg, chunk, bank=0):
        import threading
        from piezo_rt.runtime import layout as rl
        from piezo_rt.runtime import loop as L
        from piezo_rt.runtime.ring import Ring
        self.rl, self.chunk, self.bank = rl, chunk, bank
        self.cfg = cfg
        run = self.run = SimulatedRun(cfg, 0, ring=Ring(chunk), samples=np.zeros(max(2 * bank, 1)))
        run.ctl[rl.C_BACKPRESSURE] = 1
        self.pend_lp, self.pend_rp = run.lp.copy(), run.rp.copy()
        self.gen = 0
        self.thread = threading.Thread(target=L.run, args=(
            run.kind, run.bi, run.bf, run.lp, run.od, run.rp, run.rs, run.samples, run.cs, run.ss, run.ctl, run.st,
            self.pend_lp, self.pend_rp, run.ring.data, run.ring.idx, run.hist, run.tbuf), daemon=True)
        self.thread.start()

    def take(self):
        """The next chunk's error (nm), once the loop has run it; the loop waits until the next :meth:`take`."""
        import time
        idx = self.run.ring.idx
        if idx[0] - idx[1] >= self.chunk:    # the chunk taken last: the loop goes on
            idx[1] += self.chunk
        while idx[0] - idx[1] < self.chunk:
            assert self.thread.is_alive() and self.run.ctl[self.rl.C_TRIP] == 0
            time.sleep(0.002)
        return self.run.ring.data[:, self.rl.F_E_NM].copy()

    def hand_over(self, new, samples=None, learn=True):
        """``new``'s reference (and a trajectory's ``samples``, into the bank not playing), with its learning block
        (``learn``), the daemon's way: the buffers, then the sequence number. Returns the block's reason (off)."""
        start, n = 0, 0
        if samples is not None:
            start, n = self.bank, len(samples)
            self.run.samples[start:start + n] = samples
        restart = samples is not None or new.reference.kind != self.cfg.reference.kind
        self.gen += 1 if restart else 0
        rp = ref.params(new.reference, new.period_s, samples_start=start, samples_n=n, generation=self.gen,
                        motion=new.motion)
        block, off = LD.run_time_block(new, rp, n / new.reference.file_rate_hz if samples is not None else None)
        self.pend_lp[:] = ctl.loop_params(new)
        self.pend_rp[:] = rp
        if learn and block is not None:
            LD.hand_over(self.run.od, block)
        self.cfg = new
        self.run.ctl[self.rl.C_PARAM_SEQ] += 1
        return off

    def stop(self):
        self.run.ctl[self.rl.C_STOP] = 1
        self.run.ring.idx[1] = self.run.ring.idx[0]
        self.thread.join(30.0)
        assert not self.thread.is_alive()


def _sync(e, n):
    return float(np.sqrt(np.mean(E.synchronous_error(e, n) ** 2)))


def _run_time(start, new, n_period, learn, samples=None, chunk=10000, chunks=6, bank=0):
    """``start`` for one chunk, then ``new`` handed over; ``(synchronous error of the last two chunks, cs)``."""
    st = _Staged(start, chunk, bank)
    try:
        st.take()
        off = st.hand_over(new, samples, learn)
        assert off is None
        es = [st.take() for _ in range(chunks)]
    finally:
        st.stop()
    return _sync(np.concatenate(es[-2:]), n_period), st.run.cs.copy(), st.run.od


_MID = {"reference.offset_nm": 20000.0}


def test_an_uploaded_periodic_trajectory_at_run_time_learns():
    """A 100 Hz sine learning, then a periodic trajectory uploaded (50 Hz, with a third harmonic): its learning block
    is designed in Python and taken with it; 3 s later its synchronous error is at most a fifth of the same run's
    without learning."""
    n = 400
    x = np.arange(n) / n
    y = 0.5 * np.sin(2 * np.pi * x) + 0.2 * np.sin(6 * np.pi * x + 0.3)
    start = C.replace(E.sine_config(SIM, [100.0], 312.5), **_MID)
    new = C.replace(start, **{"reference.kind": "file", "reference.file": "<uploaded>",
                              "reference.file_rate_hz": 20000.0, "reference.amplitude_nm": 4000.0})
    with_, cs, od = _run_time(_on(start), _on(new), n, True, samples=y, bank=n)
    without, _, _ = _run_time(start, new, n, False, samples=y, bank=n)
    assert od[cl.OD_L_ON] == 1.0 and 1.0 / od[cl.OD_L_DX] == pytest.approx(n)    # its period, 400 samples
    assert cs[cl.CS_L_RESETS] == 1 and cs[cl.CS_L_PERIODS] >= 20
    assert with_ <= 0.2 * without, (with_, without)


def test_a_scan_at_run_time_learns():
    """What ``Client.scan`` hands over: a continuous triangle raster of 50 lines/s (period: a line pair)."""
    start = C.replace(E.sine_config(SIM, [100.0], 312.5), **_MID)
    new = C.replace(start, **{"reference.kind": "raster", "reference.freqs_hz": [50.0],
                              "reference.amplitude_nm": 2000.0})
    with_, cs, od = _run_time(_on(start), _on(new), 800, True)
    without, _, _ = _run_time(start, new, 800, False)
    assert od[cl.OD_L_ON] == 1.0 and cs[cl.CS_L_RESETS] == 1
    assert with_ <= 0.2 * without, (with_, without)


def test_a_new_sine_frequency_at_run_time_learns_the_new_one():
    start = E.sine_config(SIM, [100.0], 312.5)
    new = C.replace(start, **{"reference.freqs_hz": [80.0]})
    with_, cs, od = _run_time(_on(start), _on(new), 250, True)
    without, _, _ = _run_time(start, new, 250, False)
    assert 1.0 / od[cl.OD_L_DX] == pytest.approx(250) and cs[cl.CS_L_RESETS] == 1
    assert with_ <= 0.2 * without, (with_, without)


def test_a_move_turns_learning_off_and_a_periodic_reference_back_on():
    c = _on(C.replace(E.sine_config(SIM, [100.0], 312.5), **_MID))
    st = _Staged(c, 4000)
    try:
        st.take()
        assert st.run.cs[cl.CS_L_PERIODS] >= 3
        off = st.hand_over(C.replace(st.cfg, **{"reference.kind": "move", "reference.offset_nm": 20500.0}))
        assert off == "a move is not periodic"
        st.take()
        assert st.run.od[cl.OD_L_ON] == 0.0 and st.run.cs[cl.CS_L_CORR_V] == 0.0 and st.run.cs[cl.CS_L_PERIODS] == 0
        assert not np.any(st.run.cs[cl.CS_L_PLAY:cl.CS_L_WORK])        # the old table's banks and bins cleared
        assert st.hand_over(C.replace(st.cfg, **{"reference.kind": "sine", "reference.freqs_hz": [50.0]})) is None
        st.take()
        st.take()
        assert st.run.od[cl.OD_L_ON] == 1.0 and 1.0 / st.run.od[cl.OD_L_DX] == pytest.approx(400)
        assert st.run.cs[cl.CS_L_ACTIVE] == 1.0 and st.run.cs[cl.CS_L_PERIODS] >= 3
        assert st.run.cs[cl.CS_L_RESETS] == 2
    finally:
        st.stop()


def test_a_learning_refused_at_run_time_leaves_the_old_state():
    """A learning that would not converge is refused with its margin before anything is handed over: the loop goes
    on learning the reference it has."""
    from piezo_rt.errors import RequestError
    c = _on(E.sine_config(SIM, [100.0], 312.5))
    st = _Staged(c, 4000)
    try:
        st.take()
        before = st.run.cs[cl.CS_L_PERIODS]
        bad = C.replace(c, **{"reference.freqs_hz": [80.0], "controller.learning.gain": 1.95})   # (as if running)
        with pytest.raises(ConfigError, match=r"reference.freqs_hz: this reference is not allowed while learning: "
                                              r".*margin -?\+?0\.\d+"):
            LD.run_time_block(bad, ref.params(bad.reference, bad.period_s), key="reference.freqs_hz")
        with pytest.raises(RequestError, match="margin") as exc:      # the daemon's refusal: exit 2, nothing set
            LD.for_set(bad, ref.params(bad.reference, bad.period_s), st.run.rp, 0, "reference.freqs_hz")
        assert exc.value.exit_code == 2
        assert st.run.od[cl.OD_LP_PENDING] == 0.0
        st.take()
        assert st.run.cs[cl.CS_L_RESETS] == 0 and st.run.cs[cl.CS_L_PERIODS] > before
        assert 1.0 / st.run.od[cl.OD_L_DX] == pytest.approx(200)
    finally:
        st.stop()


def test_the_daemon_learns_a_new_sine_frequency_a_scan_and_an_upload_and_not_a_move(make_cfg, daemons):
    from harness import cli, status, wait_samples
    from piezo_rt.daemon.client import Client
    cfg = _learning_cfg(make_cfg, "learnrt", {"enabled": True}, **{"reference.freqs_hz": [50.0]})
    sock, _ = daemons.start(cfg)
    wait_samples(sock, 4000)
    assert cli("set", "--socket", sock, "reference.freqs_hz=[80]").returncode == 0
    k = status(sock)["samples"]
    s = wait_samples(sock, k + 8000)["learning"]
    assert s["resets"] == 1 and s["designs"] == 1 and s["off"] is None
    assert s["period_s"] == pytest.approx(1 / 80.0) and s["active"] and s["periods_learned"] >= 3
    client = Client(socket=sock)
    client.move(1000.0, wait=False)
    s = status(sock)["learning"]
    assert not s["active"] and s["off"] == "a move is not periodic" and s["correction_v"] == 0.0
    client.move(1200.0, wait=False)                      # another move: nothing to hand over, no reset
    assert status(sock)["learning"]["resets"] == s["resets"] and status(sock)["learning"]["designs"] == 2
    client.scan(amplitude_nm=1000.0, line_rate_hz=50.0, offset_nm=2000.0)
    k = status(sock)["samples"]
    s = wait_samples(sock, k + 12000)["learning"]
    assert s["off"] is None and s["designs"] == 3 and s["period_s"] == pytest.approx(0.04)
    assert s["active"] and s["periods_learned"] >= 3
    n = 400                                              # then a periodic trajectory uploaded: 50 Hz
    x = np.arange(n) / n
    client.load_trajectory(2000.0 + 1000.0 * (0.5 * np.sin(2 * np.pi * x) + 0.2 * np.sin(6 * np.pi * x)), 20000.0)
    k = status(sock)["samples"]
    s = wait_samples(sock, k + 12000)["learning"]
    assert s["off"] is None and s["designs"] == 4 and s["period_s"] == pytest.approx(0.02)
    assert s["active"] and s["periods_learned"] >= 3
    assert client.learning_table()["period_s"] == pytest.approx(0.02)
