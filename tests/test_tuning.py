"""The robust tuner: what the model fixes, the linear admission, and a tuning on a stage not in the repository."""

import json
import subprocess
import sys

import numpy as np
import pytest

from piezo_rt import config as C
from piezo_rt.errors import TuneFailed
from piezo_rt.control import filters
from piezo_rt.plant import model
from piezo_rt.tools import margins as M
from piezo_rt.tools import tuning
from piezo_rt.tools import tuning_search

SIM = C.load("configs/sim.yaml")
#: the previous session's tuned eq. (27) (git 9123409): stable only thanks to the hysteresis's low small-signal gain
OLD_SMC = C.replace(SIM, **{"controller.law": "boundary_layer", "controller.time_unit_s": 0.00019255984956668626,
                            "observer.xi": 890124.1406724314, "observer.alpha": 492.0032646749317,
                            "controller.eps": 176664.5995449269, "controller.rho2": 1.0, "controller.rho1": 0.0,
                            "filters.notch_hz": [], "filters.notch_depth_db": [], "filters.notch_width_hz": [],
                            "controller.feedforward.enabled": False})


def test_feedforward_model_is_the_stage_in_ao_volts():
    ff = tuning.feedforward_model(SIM)
    st = SIM.stage
    h = st.piezo.hysteresis
    total = h.linear_weight + sum(h.weights)
    assert ff["controller.feedforward.gain_nm_per_v"] == pytest.approx(model.static_gain_nm_per_v(SIM))
    assert ff["controller.feedforward.gain_nm_per_v"] == pytest.approx(st.amplifier.gain * st.piezo.nm_per_v)
    np.testing.assert_allclose(ff["controller.feedforward.thresholds_v"], np.array(h.thresholds_v) / st.amplifier.gain)
    assert ff["controller.feedforward.linear_weight"] + sum(ff["controller.feedforward.weights"]) == pytest.approx(1.0)
    assert ff["controller.feedforward.linear_weight"] == pytest.approx(h.linear_weight / total)


def test_preview_is_the_low_frequency_delay_of_stage_and_notch():
    c = tuning.prepared(C.replace(SIM, **{"controller.law": "tracking_smc"}))
    f = 20.0
    P = model.linear_model(c).frequency_response(f)
    N = filters.response(filters.notch(c.filters.notch_hz[0], c.filters.notch_depth_db[0], c.filters.notch_width_hz[0],
                                       c.period_s), f, c.period_s)
    assert c.controller.feedforward.preview_s == pytest.approx(-np.angle(P * N) / (2 * np.pi * f))
    # more than the HWTSP sample and a half: the amplifier's, the sensor's and the notch's lags
    assert c.controller.feedforward.preview_s > 1.5 * c.period_s


def test_prepared_puts_the_notch_at_the_resonance_and_keeps_the_pi_the_papers():
    c = tuning.prepared(C.replace(SIM, **{"controller.law": "tracking_smc"}))
    assert c.filters.notch_hz == (SIM.stage.mechanics.resonance_hz,) and c.controller.feedforward.enabled
    p = tuning.prepared(C.replace(SIM, **{"controller.law": "pi"}))
    assert not p.controller.feedforward.enabled
    kept = tuning.prepared(C.replace(SIM, **{"controller.law": "pi"}), fixed_filters=True)
    assert kept.filters == SIM.filters


def test_linear_screen_refuses_the_old_tuning_and_the_preset_keeps_its_margins():
    screen = tuning.LinearScreen(SIM)
    ok, info = screen(OLD_SMC)
    assert not ok and info["spectral_radius"] > 1.0     # unstable at the large-signal gain (issue 8's "real margin")
    # the preset was admitted on the identified model's family; on the true stage's it keeps its margins
    # on the model and every member stays stable with gain margin to spare
    _, info = screen(SIM)
    assert info["gain_margin_db"] >= tuning.GM_MIN_DB and info["phase_margin_deg"] >= tuning.PM_MIN_DEG, info
    assert info["spectral_radius"] < 1.0 and min(info["member_gm_db"].values()) > 0.5, info


#: the issue's stiffer stage (resonance 1100 Hz, gain x1.3) and a first-order 2 kHz one (no resonance to notch)
STIFF = C.replace(SIM, **{"stage.mechanics.resonance_hz": 1100.0, "stage.piezo.nm_per_v": 1300.0})
FIRST_ORDER = C.replace(SIM, **{"stage.amplifier.bandwidth_hz": 2048.0, "stage.mechanics.resonance_hz": 9990.0,
                                "stage.mechanics.damping_ratio": 0.7})


def test_the_triangle_asks_each_member_for_a_stroke_it_can_follow_inside_its_sensor_range():
    # issue 14: the gain-x2 member of the stiffer stage was asked for -5 to 94 µm, 6 µm from the sensor's
    # limit, and tripped on it whatever the controller; now every member keeps the following-error limit inside
    s = STIFF.safety
    sensor = (s.sensor_min_v * STIFF.sensor.nm_per_v, s.sensor_max_v * STIFF.sensor.nm_per_v)
    for name, c in M.family(STIFF):
        lo, hi = tuning.stroke_nm(c)
        assert sensor[0] + s.max_error_nm <= lo < hi <= sensor[1] - s.max_error_nm, name
        assert hi - lo > 0.5 * (sensor[1] - sensor[0]), name       # still most of the stroke
    half = dict(M.family(STIFF))["gain x0.5"]                      # and a weak member within its own reach
    assert tuning.stroke_nm(half)[1] < 0.95 * 10.0 * 650.0 * 10.0


def test_the_triangle_starts_from_rest_and_turns_around_at_the_products_acceleration_bound():
    # issue 14 item 2: the triangle used to start at the stroke's low end, a jump of up to 33 µm from rest (the
    # hysteresis-doubled member's), beyond the 10 µm following-error limit for any loop slower than 5 ms
    for name, c in M.family(STIFF):
        lo, hi = tuning.stroke_nm(c)
        y, t_top, period = tuning.triangle_nm(c, lo, hi)
        T = c.period_s
        v = np.diff(y) / T
        a = np.diff(y, 2) / T ** 2
        assert y[0] == 0.0 and abs(v[0]) < 0.1 * np.abs(v).max(), name              # from rest at 0 nm
        assert np.abs(a).max() <= c.motion.max_accel_nm_s2 * (1 + 1e-9), name        # no corner
        assert np.abs(v).max() <= c.motion.max_speed_nm_s * (1 + 1e-9), name
        k = int(round(t_top / T))
        after = y[k:k + int(2 * period / T)]                                       # the judged periods
        assert after.min() == pytest.approx(lo, abs=1.0) and after.max() == pytest.approx(hi, abs=1.0), name
        assert len(y) * T >= t_top + 2 * period


def test_the_search_follows_the_model():
    assert tuning.mode_hz(SIM) == 700.0 and tuning.mode_hz(FIRST_ORDER) is None
    assert tuning.mode_hz(C.replace(SIM, **{"stage.mechanics.resonance_hz": 9500.0})) is None   # at the fit's limit
    names = [s.name for s in tuning.structures(FIRST_ORDER)]
    assert names == ["tracking_smc, no notch", "pi + feedforward, no notch"]         # nothing to notch
    assert all(not s.base.filters.notch_hz for s in tuning.structures(FIRST_ORDER))
    assert [s.name for s in tuning.structures(SIM)][0] == "tracking_smc + notch"
    # the box moves with the static gain and the bandwidth: 1.3x the gain, 1100/700 the bandwidth
    base, stiff = (dict((p.key, p) for p in tuning.structures(c)[0].params) for c in (SIM, STIFF))
    kf = tuning.bandwidth_hz(STIFF) / tuning.bandwidth_hz(SIM)
    assert kf == pytest.approx(1100 / 700)
    assert stiff["controller.time_unit_s"].hi == pytest.approx(base["controller.time_unit_s"].hi / kf)
    assert stiff["gain"].hi == pytest.approx(base["gain"].hi / 1.3)
    assert stiff["controller.ki_v_per_nm_s"].hi == pytest.approx(base["controller.ki_v_per_nm_s"].hi * kf / 1.3)
    assert tuning.bandwidth_hz(FIRST_ORDER) == pytest.approx(2000.0, rel=0.15)


def test_observer_poles_above_nyquist_are_refused_naming_the_key_and_range():
    from piezo_rt.control import controller as ctl
    bad = C.replace(SIM, **{"controller.time_unit_s": 4.6e-5, "observer.xi": 1e10})
    with pytest.raises(C.ConfigError, match=r"controller.time_unit_s: 4.6e-05 is not allowed: must be > [0-9.e-]+ \(s\)"):
        ctl.design_observer(bad)
    assert tuning.LinearScreen(SIM)(bad)[0] is False             # the tuner never proposes it


def test_check_refuses_observer_poles_above_nyquist(tmp_path):
    src = tmp_path / "fast.yaml"
    text = open("configs/sim.yaml").read()
    assert "  time_unit_s: 0.0007849494395232124" in text
    src.write_text(text.replace("  time_unit_s: 0.0007849494395232124", "  time_unit_s: 4.6e-5"))   # the issue's τ
    r = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "check", str(src)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "controller.time_unit_s" in r.stderr and "Nyquist" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_the_screen_names_the_check_that_fails_and_by_how_much():
    ok, info = tuning.LinearScreen(SIM)(OLD_SMC)
    check, value, bar = info["failed"]
    assert not ok and check.startswith("closed-loop poles on") and bar == "< 1"
    assert float(value.split()[-1]) > 1.0
    # the preset was tuned on the identified model (699.2 Hz); on the truth's family it misses one bar by a
    # little, and the screen says which and by how much
    ok, info = tuning.LinearScreen(SIM)(SIM)
    assert ok == (info["failed"] is None)
    if not ok:
        check, value, bar = info["failed"]
        assert check.startswith("peak sensitivity on") and bar == "<= 12.0 dB"
        assert 12.0 < float(value.split()[0]) < 13.0


def test_a_failing_tune_falls_back_then_names_each_structures_failed_check(monkeypatch):
    def never(self, cand):
        return False, {"violation": 1.0, "failed": ("gain margin on the model", "2.50 dB", ">= 6 dB")}
    monkeypatch.setattr(tuning.LinearScreen, "__call__", never)
    lines = []
    with pytest.raises(TuneFailed) as ei:
        tuning_search.tune(C.replace(SIM, **{"controller.law": "tracking_smc"}), log=lines.append, n_screen=8, workers=1)
    msg = str(ei.value)
    for name in ("tracking_smc + notch", "tracking_smc, no notch", "pi + feedforward, no notch"):
        assert f"{name}: the best candidate fails the gain margin on the model: 2.50 dB (bar >= 6 dB)" in msg
    assert any("falling back" in ln for ln in lines)
    texts = [ln.split("] ", 1)[1] for ln in lines]
    assert len(texts) == len(set(texts))                          # no line repeated


def test_progress_repeats_no_line_and_estimates_the_time_left():
    lines = []
    p = tuning_search.Progress(lines.append, budget_s=100.0)
    p.say("screen")
    p.say("screen")
    assert len(lines) == 1
    p.batch_s.extend([2.0, 4.0])
    p.say("scoring", batches_left=5)
    assert lines[-1].endswith("at most 15 s left")
    assert p.left_for(10) and not p.left_for(60)


def test_family_is_the_issues():
    names = [n for n, _ in M.family(SIM)]
    assert names == ["model", "gain x0.5", "gain x2", "resonance -20 %", "resonance +20 %", "damping x0.5",
                     "delay +1 sample", "hysteresis off", "hysteresis doubled"]
    fam = dict(M.family(SIM))
    assert fam["gain x2"].stage.piezo.nm_per_v == 2 * SIM.stage.piezo.nm_per_v
    assert fam["delay +1 sample"].stage.extra_delay_samples == SIM.stage.extra_delay_samples + 1
    assert fam["hysteresis doubled"].stage.piezo.hysteresis.thresholds_v == tuple(
        2 * t for t in SIM.stage.piezo.hysteresis.thresholds_v)


#: a stage not in the repository, inside the identification's ranges: stiffer, less damped, more gain,
#: a slow amplifier, a fast sensor, Bouc-Wen hysteresis
UNSEEN = C.replace(SIM, **{"stage.mechanics.resonance_hz": 1300.0, "stage.mechanics.damping_ratio": 0.02,
                           "stage.piezo.nm_per_v": 1500.0, "stage.amplifier.bandwidth_hz": 1500.0,
                           "stage.sensor.bandwidth_hz": 8000.0, "stage.piezo.hysteresis.model": "bouc_wen"})


@pytest.mark.slow
def test_tune_on_an_unseen_stage_meets_its_margins_and_holds_the_family():
    best, rep = tuning_search.tune(C.replace(UNSEEN, **{"controller.law": "tracking_smc"}), log=lambda s: None,
                            n_screen=64, n_score=3, maxiter=12)
    assert rep["gain_margin_db"] >= tuning.GM_MIN_DB and rep["phase_margin_deg"] >= tuning.PM_MIN_DEG
    a = M.analyse(best)
    assert a["stable"] and a["gain_margin_db"] == pytest.approx(rep["gain_margin_db"], abs=0.2)
    assert all(r["trip"] is None and not r["limit_cycle"] for r in rep["family"])
    assert all(r["trip"] is None and not r["limit_cycle"] for r in rep["verification"])
    assert {r["test"].split(": ", 1)[1].split(" ")[0] for r in rep["verification"]} == {"step", "triangle"}
    assert best.filters.notch_hz == (1300.0,)
    assert rep["wall_s"] > 0 and rep["family_worst_e_rms_nm"] == max(r["e_rms_nm"] for r in rep["family"])
    assert 0 < rep["closed_loop_bandwidth_hz"] < 0.5 / SIM.period_s


@pytest.mark.slow
def test_tune_falls_back_and_tunes_a_first_order_stage():
    # issue 14: "no candidate passes the linear margin checks on this stage"; a PI holds it to 3.8 nm
    best, rep = tuning_search.tune(FIRST_ORDER, log=lambda s: None, n_screen=64, n_score=3, maxiter=12)
    assert not best.filters.notch_hz
    assert rep["gain_margin_db"] >= tuning.GM_MIN_DB and rep["phase_margin_deg"] >= tuning.PM_MIN_DEG
    assert all(r["trip"] is None and not r["limit_cycle"] for r in rep["verification"])


@pytest.mark.slow
def test_tune_stops_at_its_budget_with_a_verified_candidate_and_says_so():
    lines = []
    best, rep = tuning_search.tune(STIFF, log=lines.append, n_screen=32, n_score=3, maxiter=4, budget_s=1e-3)
    assert rep["stopped_by_budget"] and not rep["converged"] and rep["nonlinear_evaluations"] == 1
    assert any("budget of 0.001 s reached" in ln for ln in lines)
    assert all(r["trip"] is None and not r["limit_cycle"] for r in rep["verification"])   # it passed


@pytest.mark.slow
def test_cli_tune_writes_a_whole_config_with_its_margins(tmp_path):
    src = tmp_path / "in.yaml"
    src.write_text(open("configs/sim.yaml").read())
    out = tmp_path / "tuned.yaml"
    r = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "tune", "pi", str(src), "--quick", "--fixed-filters",
                        "--out", str(out), "--json"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(r.stdout)
    text = out.read_text()
    assert text.startswith("# tuned by `piezo-rt tune") and "gain margin" in text.splitlines()[0]
    tuned = C.load(out)
    assert tuned.controller.law == SIM.controller.law            # a second law: its gains, not the config's law
    assert tuned.controller.pi.kp_v_per_nm == pytest.approx(rep["values"]["controller.pi.kp_v_per_nm"])
    assert tuned.filters == SIM.filters and tuned.stage == SIM.stage
    assert "# E-509 sensor monitor output" in text              # the input's comments are kept


@pytest.mark.slow
def test_robustness_fails_a_known_bad_controller():
    # the preset's controller on a stage with 3x its gain: no 6 dB on that model, unstable members (that the
    # preset itself passes is asserted by the README's test command: tests/test_experiments.py)
    bad = tuning.robustness(C.replace(SIM, **{"stage.piezo.nm_per_v": 3 * SIM.stage.piezo.nm_per_v}))
    assert not bad["passed"] and bad["failed"], bad["failed"]
    # for the right reason: the linearised loop on that model (the preset's 9 dB of gain margin, less 9.5 dB) is
    # unstable, 5 deg of phase margin; its nonlinear run does not trip (the hysteresis' small-signal gain is lower)
    model = bad["rows"][0]
    assert model["member"] == "model" and not model["stable"] and model["phase_margin_deg"] < tuning.PM_MIN_DEG, model
    assert any(f.startswith("model: ") and "bars 6 dB, 40 deg" in f for f in bad["failed"]), bad["failed"]
    assert any(r["member"] == "gain x2 + delay +1" for r in bad["rows"])      # members the tuner never scored


# ------------------------------------------------------------------ the search's cost (issue 14 item 2)
def _family_max(x, members=5):
    """A family of smooth members (their worst is the score): member i is the quadratic scaled by 1 + 0.1 i."""
    base = 10.0 + float(np.sum((np.asarray(x) - np.array([1.0, -2.0, 0.5])) ** 2))
    return [base * (1.0 + 0.1 * ((i * 3) % members)) for i in range(members)]


def test_bounded_evaluations_leave_nelder_mead_on_the_exact_path_and_cost_less():
    runs = {"exact": 0, "bounded": 0}

    def exact(x, bound):
        runs["exact"] += 5
        return max(_family_max(x))

    def bounded(x, bound):          # the members one at a time, the worst at the start first (as Scores orders
        worst = -np.inf             # them), stopped once the worst so far exceeds the bound
        vals = _family_max(x)
        for v in [vals[i] for i in np.argsort(_family_max([3.0, 3.0, 3.0]))[::-1]]:
            runs["bounded"] += 1
            worst = max(worst, v)
            if worst > bound:
                break
        return worst

    a = tuning_search.nelder_mead(exact, [3.0, 3.0, 3.0], maxiter=200, maxfev=400, xatol=1e-3, fatol=1e-6)
    b = tuning_search.nelder_mead(bounded, [3.0, 3.0, 3.0], maxiter=200, maxfev=400, xatol=1e-3, fatol=1e-6)
    assert a["ended_by"] == b["ended_by"] and a["iterations"] == b["iterations"] and a["calls"] == b["calls"]
    np.testing.assert_array_equal(a["x"], b["x"])
    assert a["f"] == b["f"] and a["f"] == pytest.approx(14.0, rel=1e-3)   # the worst member's minimum, 10 x 1.4
    assert runs["bounded"] < runs["exact"]          # the rejected reflections stopped after their worst member


def test_nelder_mead_says_which_criterion_ended_it():
    def quad(x, bound):
        return 1.0 + float(np.sum(np.asarray(x) ** 2))
    res = tuning_search.nelder_mead(quad, [1.0, 1.0], xatol=0.05, fatol=0.01, maxiter=500, maxfev=1000, stall_rel=0.0)
    assert res["ended_by"] == "simplex" and res["f"] < 1.01
    # a tolerance the simplex never meets: the best stops improving by 1 % over 2 n iterations
    res = tuning_search.nelder_mead(quad, [1.0, 1.0], xatol=1e-12, fatol=0.0, maxiter=500, maxfev=1000)
    assert res["ended_by"] == "stall" and res["iterations"] < 500 and res["f"] < 1.01
    res = tuning_search.nelder_mead(quad, [1.0, 1.0], xatol=1e-12, fatol=0.0, maxiter=3, maxfev=1000,
                                    stall_rel=0.0)
    assert res["ended_by"] == "evaluation limit" and res["iterations"] == 3


class _FakeRunner:
    """Objective rows from the member's gain and the candidate's kp (no kernels): member gain x0.5 is the worst."""

    workers = 2

    def __init__(self):
        self.jobs = []

    def map(self, jobs):
        self.jobs.extend(jobs)
        g0 = SIM.stage.piezo.nm_per_v
        out = []
        for _, c, _ in jobs:
            kp = c.controller.pi.kp_v_per_nm
            e = 50.0 * (1.0 + np.log(kp / 1e-6) ** 2) * (1.0 + abs(np.log(c.stage.piezo.nm_per_v / g0)))
            out.append({"e_rms_nm": e, "trip": None, "limit_cycle": False, "u_hf_rms_v": 0.0})
        return out


def test_scores_run_each_point_once_worst_member_first_and_stop_when_it_cannot_matter():
    st = tuning.structures(C.replace(SIM, **{"controller.law": "pi"}), fixed_filters=True)[0]
    members = M.family(st.base)
    info = {"violation": 0.0, "failed": None, "gain_margin_db": 10.0, "phase_margin_deg": 60.0, "crossover_hz": 100.0}
    runner = _FakeRunner()
    scores = tuning_search.Scores(st.base, st.params, lambda c: (True, info), members, runner,
                                  tuning_search.Progress(lambda s: None, 1e9))
    x = tuning_search.snap(np.log([1e-6, 1.0, 100.0])[:len(st.params)])
    v = scores(x)
    assert len(runner.jobs) == len(members) and scores.stats["complete"] == 1
    assert v == pytest.approx(50.0 * (1 + np.log(2.0)), rel=1e-3)           # the gain x0.5 member's
    assert scores(x + 0.2 * tuning_search.GRID) == v and len(runner.jobs) == len(members)   # same grid point: cached
    # a worse point: the incumbent's worst member runs first (with one more, a core's worth) and that is enough
    y = x + np.array([1.0] + [0.0] * (len(x) - 1))
    w = scores(y, bound=v)
    assert w > v and len(runner.jobs) == len(members) + 2 and scores.stats["partial"] == 1
    assert runner.jobs[len(members)][1].stage.piezo.nm_per_v == 0.5 * SIM.stage.piezo.nm_per_v
    assert not any(p.complete for p in scores.points.values() if p.value == w)
    # asked again with no bound, it runs only the members it has not run (its worst ran first: the same value)
    assert scores(y) == w and len(runner.jobs) == 2 * len(members) and scores.stats["cached"] == 1
    assert len(scores.complete()) == 2


def test_tune_reports_how_its_search_ended_and_what_it_ran(monkeypatch):
    info = {"violation": 0.0, "failed": None, "gain_margin_db": 10.0, "phase_margin_deg": 60.0, "crossover_hz": 100.0,
            "sensitivity_50_100hz": 0.5, "member_sensitivity_peak": {"model": 1.5}, "member_gm_db": {"model": 10.0}}
    monkeypatch.setattr(tuning.LinearScreen, "__call__", lambda self, c: (True, dict(info)))
    fake, ran = _FakeRunner(), []
    real_run = tuning._run

    def run(job):
        if job[0] != "objective":
            return real_run(job)
        c = job[1]
        ran.append((c.controller.pi.kp_v_per_nm, c.controller.pi.ki_v_per_nm_s, c.stage))
        return fake.map([job])[0]
    monkeypatch.setattr(tuning, "_run", run)
    monkeypatch.setattr(tuning, "verify", lambda cand, members, runner: (True, [{"test": "step", "trip": None,
                                                                                 "limit_cycle": False}]))
    lines = []
    best, rep = tuning_search.tune(C.replace(SIM, **{"controller.law": "pi"}), log=lines.append, n_screen=16,
                                   n_score=3, workers=1, fixed_filters=True)
    assert rep["converged"] and rep["stopped_by"] is None and not rep["stopped_by_budget"]
    assert set(rep["ended_by"]) <= {"simplex", "stall"} and rep["convergence"].startswith("Nelder-Mead 1 converged")
    assert best.controller.pi.kp_v_per_nm == pytest.approx(1e-6, rel=0.05)      # the fake objective's optimum
    ev = rep["evaluations"][0]
    assert ev["member_runs"] == len(ran) == rep["work"]["objective"]["jobs"]
    assert len(set(ran)) == len(ran)                          # no candidate ran twice on a member
    assert ev["complete"] == rep["nonlinear_evaluations"] and ev["verifications"] >= 1
    assert rep["cpu_s"] > 0 and any(rep["convergence"] in ln for ln in lines)
    assert rep["idle_estimate_s"] == pytest.approx(rep["cpu_s"], abs=0.1)         # one process: all of it serial


def test_scores_stop_a_candidate_at_its_first_trip():
    class Tripping(_FakeRunner):
        def map(self, jobs):
            rows = super().map(jobs)
            for (_, c, _), r in zip(jobs, rows):
                if c.stage.piezo.nm_per_v < SIM.stage.piezo.nm_per_v:
                    r["trip"] = "following error"
            return rows
    st = tuning.structures(C.replace(SIM, **{"controller.law": "pi"}), fixed_filters=True)[0]
    members = M.family(st.base)
    runner = Tripping()
    scores = tuning_search.Scores(st.base, st.params, lambda c: (True, {"violation": 0.0}), members, runner,
                                  tuning_search.Progress(lambda s: None, 1e9))
    assert scores(np.log([1e-6, 1.0])) == tuning_search.DIVERGED
    assert len(runner.jobs) == 2 and scores.stats["diverged"] == 1 and scores.complete() == []
    rows, mem = scores.inf_rows
    assert tuning.score_failure(rows, mem) == ("objective run on gain x0.5", "trip (following error)", "no trip")
