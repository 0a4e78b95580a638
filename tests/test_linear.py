"""Tests of the linear models against the kernels they linearise: piezo_rt.control.linear (the controller inside
its boundary layer) against control_step, in time (scipy.signal.dlsim) and in the steady-state ratio u/e of a
small sine against ControllerModel.frequency_response; piezo_rt.plant.model.linear_model against the simulated
stage (hysteresis none, converters ideal; and a Prandtl-Ishlinskii stage at its small-signal slope); and
closed_loop_poles against python-control's feedback and against the simulated loop."""

import functools
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from piezo_rt import config as C
from piezo_rt import metrics
from piezo_rt.control import controller as ctl
from piezo_rt.control import linear, safety
from piezo_rt.plant import model
from piezo_rt.runtime import loop
from piezo_rt.runtime import simdaq as sd
from piezo_rt.runtime import layout as rl
from piezo_rt.runtime import ring as tring
from plain import PLAIN  # noqa: E402 (tests/ is on sys.path)

ROOT = Path(__file__).resolve().parents[1]
BASE = C.replace(PLAIN, **{"daq.clock": "virtual"})
T = BASE.period_s
NOTCH = {"filters.notch_hz": [700.0], "filters.notch_depth_db": [20.0], "filters.notch_width_hz": [200.0]}
CONTROLLERS = {
    "boundary_layer": {},                                                        # sim.yaml: the tuned eq. 27
    "tracking_smc": {"controller.law": "tracking_smc", "controller.ki_v_per_nm_s": 0.02, "controller.rho1": 1e-8,
                     **NOTCH},
    "pi": {"controller.law": "pi", **NOTCH},
}
IDEAL = {"stage.piezo.hysteresis.model": "none", "stage.piezo.creep.gamma": 0.0, "stage.sensor.noise_nm_rms": 0.0,
         "daq.ai_bits": 0, "daq.ao_bits": 0}


@functools.lru_cache(maxsize=None)
def _cfg(name):
    return C.replace(BASE, **CONTROLLERS[name])


def _kernel_response(cfg, e):
    """control_step on the error sequence e (y = 0, y_r = -e), the α·u input its own last output."""
    lp, od, cs = ctl.loop_params(cfg), ctl.design_vector(cfg), ctl.new_state()
    ss = safety.new_state(lp)
    u, up = np.empty(e.size), 0.0
    for k, ek in enumerate(e):
        up = u[k] = ctl.control_step(lp, od, cs, ss, 0.0, -ek, -ek, up, 0)[2]
        assert abs(cs[ctl.CS_SIGMA]) < 1e-6 * cfg.controller.eps      # inside the boundary layer
    return u


# ------------------------------------------------------------------------------------- the controller
@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_linear_controller_time_response_equals_the_kernels(name):
    cfg = _cfg(name)
    m = linear.linear_controller(cfg)
    rng = np.random.default_rng(2)
    e = 1e-6 * rng.standard_normal(1500)                 # 1 fnm: |σ̂| ≪ ε, eq. 27 linear to 1e-9
    u = _kernel_response(cfg, e)
    _, ul, _ = signal.dlsim((m.A, m.B, m.C, m.D, T), e)
    np.testing.assert_allclose(u, ul[:, 0], rtol=0, atol=1e-7 * np.max(np.abs(u)))


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
@pytest.mark.parametrize("f_hz", [50.0, 700.0, 2500.0])
def test_frequency_response_is_the_kernels_steady_state_ratio(name, f_hz):
    cfg = _cfg(name)
    n, keep = 5000, 3000
    t = np.arange(n) * T
    amp = 1e-6
    e = amp * np.sin(2 * np.pi * f_hz * t)
    u = _kernel_response(cfg, e)
    # least squares on the steady state: u = a cos + b sin + c (c: what the integral keeps)
    w = 2 * np.pi * f_hz * t[-keep:]
    X = np.column_stack([np.cos(w), np.sin(w), np.ones(keep)])
    coef = np.linalg.lstsq(X, u[-keep:], rcond=None)[0]
    a, b = coef[:2]
    assert np.max(np.abs(X @ coef - u[-keep:])) < 1e-6 * np.hypot(a, b)        # a sine and a constant: settled
    ratio = (a - 1j * b) / (-1j * amp)                    # phasors: u = Re(U e^{jωt}), e = Re(-jA e^{jωt})
    K = linear.linear_controller(cfg).frequency_response(f_hz)
    assert ratio == pytest.approx(K, rel=1e-6)


def test_linear_controller_refuses_the_relay_and_open_loop():
    for law in ("sgn", "open_loop"):
        with pytest.raises(ValueError, match="no linearisation"):
            linear.linear_controller(C.replace(BASE, **{"controller.law": law}))


# ------------------------------------------------------------------------------------- the stage
def _stage_response(cfg, u):
    """The simulated backend, cycle by cycle as the loop drives it: y_k read in cycle k (controller nm), then
    u_k written."""
    be = sd.SimBackend(cfg, faults="")
    _, bi, bf = be.open()
    y = np.empty(u.size)
    for k, uk in enumerate(u):
        sd.sim_wait(bi, bf)
        y[k] = cfg.sensor.offset_nm + sd.sim_read(bi, bf) * cfg.sensor.nm_per_v
        sd.sim_write(bi, bf, uk)
    return y


@pytest.mark.parametrize("over", [{}, {"stage.extra_delay_samples": 2, "stage.substeps": 3, "sensor.nm_per_v": 9000.0},
                                  {"stage.mechanics.resonance_hz": 1500.0, "stage.amplifier.bandwidth_hz": 8000.0}],
                         ids=["sim", "delay-substeps-calibration", "stiffer"])
def test_plant_linear_model_equals_the_simulated_stage(over):
    cfg = C.replace(BASE, **{**IDEAL, **over})
    rng = np.random.default_rng(8)
    u = np.concatenate([rng.uniform(-1, 1, 1500), np.full(500, 0.7)])
    y = _stage_response(cfg, u)
    p = model.linear_model(cfg)
    _, yl, _ = signal.dlsim((p.A, p.B, p.C, np.zeros((1, 1)), T), u)
    np.testing.assert_allclose(y, yl[:, 0], rtol=0, atol=1e-10 * np.max(np.abs(y)))
    d = 1 + cfg.stage.extra_delay_samples
    assert np.all(y[:d + 1] == 0.0) and y[d + 1] != 0.0    # the command of cycle 0 is first read in cycle d + 1


def test_plant_small_signal_slope_of_the_prandtl_ishlinskii_stage():
    """Below its smallest threshold no play operator moves: the stage is linear with slope w0."""
    cfg = C.replace(BASE, **{k: v for k, v in IDEAL.items() if k != "stage.piezo.hysteresis.model"})
    h = cfg.stage.piezo.hysteresis
    assert h.model == "prandtl_ishlinskii"
    u_max = 0.9 * min(h.thresholds_v) / cfg.stage.amplifier.gain       # at the piezo: below 0.1 V
    u = u_max * np.random.default_rng(9).uniform(-1, 1, 1500)
    y = _stage_response(cfg, u)
    small, large = model.linear_model(cfg, small_signal=True), model.linear_model(cfg)
    _, ys, _ = signal.dlsim((small.A, small.B, small.C, np.zeros((1, 1)), T), u)
    np.testing.assert_allclose(y, ys[:, 0], rtol=0, atol=1e-10 * np.max(np.abs(y)))
    assert abs(small.frequency_response(0.0) / large.frequency_response(0.0)) == pytest.approx(
        h.linear_weight / (h.linear_weight + sum(h.weights)))


def test_plant_static_gain():
    for cfg in (BASE, C.replace(BASE, **{"sensor.nm_per_v": 9000.0, "stage.amplifier.gain": 12.0})):
        g = model.linear_model(cfg).frequency_response(0.0)
        assert g.real == pytest.approx(model.static_gain_nm_per_v(cfg), rel=1e-9) and abs(g.imag) < 1e-9 * abs(g)
    assert model.static_gain_nm_per_v(BASE) == pytest.approx(10.0 * 1000.0 * 1.0)


def test_plant_frequency_response_equals_freqz_of_its_matrices():
    p = model.linear_model(BASE)
    b, a = signal.ss2tf(p.A, p.B, p.C, np.zeros((1, 1)))
    f = np.array([1.0, 100.0, 700.0, 3000.0, 9000.0])
    _, h = signal.freqz(b[0], a, worN=f, fs=1 / T)
    np.testing.assert_allclose(p.frequency_response(f), h, rtol=1e-6)


# ------------------------------------------------------------------------------------- the closed loop
def test_closed_loop_poles_equal_python_controls_feedback():
    control = pytest.importorskip("control")
    cfg = _cfg("tracking_smc")
    p, k = model.linear_model(cfg), linear.linear_controller(cfg)
    P = control.ss(p.A, p.B, p.C, np.zeros((1, 1)), T)
    K = control.ss(k.A, k.B, k.C, k.D, T)
    cl = control.feedback(P, K, sign=+1)                 # u = K(z) y: K carries its own minus sign
    ours = np.sort_complex(linear.closed_loop_poles(p, k))
    theirs = np.sort_complex(np.linalg.eigvals(cl.A))
    np.testing.assert_allclose(ours, theirs, rtol=1e-7, atol=1e-9)


#: the previous session's tuned eq. (27) (git 9123409), unstable at the stage's large-signal gain (issue 8)
OLD = C.replace(BASE, **{"controller.law": "boundary_layer", "controller.time_unit_s": 0.00019255984956668626,
                         "observer.xi": 890124.1406724314, "observer.alpha": 492.0032646749317,
                         "controller.eps": 176664.5995449269, "controller.rho2": 1.0, "controller.rho1": 0.0,
                         "controller.ki_v_per_nm_s": 0.0, "controller.feedforward.enabled": False,
                         "filters.notch_hz": [], "filters.notch_depth_db": [], "filters.notch_width_hz": [],
                         "safety.slew_v_per_s": 2000.0})


def test_closed_loop_poles_predict_the_simulated_loop():
    """The old tuning on the stage's linear part (hysteresis none: its large-signal gain): the model has a pole
    outside the unit circle near 2.55 kHz, and the simulated loop rings there; at a quarter of ρ2 both are quiet."""
    results = []
    for rho2 in (OLD.controller.rho2, OLD.controller.rho2 / 4):
        cfg = C.replace(OLD, **{"stage.piezo.hysteresis.model": "none", "controller.rho2": rho2,
                                "safety.max_u_hf_rms_v": 20.0})
        p = linear.closed_loop_poles(model.linear_model(cfg), linear.linear_controller(cfg))
        worst = p[np.argmax(np.abs(p))]
        r = loop.SimulatedRun(cfg, 12000, ring=tring.Ring(14000))
        r()
        u = r.ring.tail(14000)[4000:12000, rl.F_U_V]
        f_line, a_line = metrics.peak_line(u, T, metrics.U_HF_HZ)
        results.append((abs(worst), abs(np.angle(worst)) / (2 * np.pi * T), metrics.u_hf_rms(u, T), f_line))
    (rad0, f0, uhf0, fl0), (rad1, _, uhf1, _) = results
    assert rad0 > 1.0 and f0 == pytest.approx(2550.0, rel=0.05)
    assert fl0 == pytest.approx(f0, rel=0.05) and uhf0 > 0.05            # rings, bounded by the slew limit
    assert rad1 < 1.0 and uhf1 < 0.01


def test_a_stable_boundary_layer_loop_has_its_poles_inside_the_unit_circle():
    cfg = C.replace(BASE, **{"controller.rho2": 0.01})
    p = linear.closed_loop_poles(model.linear_model(cfg), linear.linear_controller(cfg))
    assert np.max(np.abs(p)) < 1.0
