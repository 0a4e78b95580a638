"""Tests of piezo_rt.plant.stage: play operator, Prandtl-Ishlinskii loop, quantisation,
HWTSP timing, DC gain, mechanics' resonance, sensor noise, and the issue's
hysteresis figures for configs/sim.yaml."""

from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from piezo_rt import config as C
from piezo_rt.tools import experiments
from piezo_rt.plant import stage as stg

ROOT = Path(__file__).resolve().parents[1]
SIM_YAML = ROOT / "configs" / "sim.yaml"


@pytest.fixture(scope="module")
def sim_cfg():
    return C.load(SIM_YAML)


def _model(cfg, **over):
    c = C.replace(cfg, **over) if over else cfg
    return c, stg.build(c.stage, c.daq, c.period_s)


QUIET = {"stage.piezo.hysteresis.model": "none", "stage.piezo.creep.gamma": 0.0,
         "stage.sensor.noise_nm_rms": 0.0}


# ----------------------------------------------------------------- play operator
def test_play_output_within_band_and_identity():
    rng = np.random.default_rng(0)
    for _ in range(500):
        v, y, r = rng.normal(0, 10), rng.normal(0, 10), abs(rng.normal(0, 3))
        out = stg.play(v, y, r)
        assert v - r <= out <= v + r
        if v - r <= y <= v + r:
            assert out == y                      # inside the band: holds
        assert stg.play(v, y, 0.0) == v          # r = 0: identity


def _play_seq(v, r, y0=0.0):
    y, out = y0, []
    for vk in v:
        y = stg.play(vk, y, r)
        out.append(y)
    return np.array(out)


def test_play_monotone_and_wiping_out():
    rng = np.random.default_rng(1)
    r = 1.5
    # monotone: increasing input -> non-decreasing output
    v = np.cumsum(rng.uniform(0, 0.3, 200))
    assert np.all(np.diff(_play_seq(v, r)) >= 0)
    # wiping out: minor loops inside [0, 10) are forgotten once the input reaches 10
    direct = np.linspace(0, 10, 50)
    minor = np.concatenate([np.linspace(0, 6, 30), np.linspace(6, 2, 20), np.linspace(2, 8, 30),
                            np.linspace(8, 3, 20), np.linspace(3, 10, 40)])
    tail = np.concatenate([np.linspace(10, -4, 70), np.linspace(-4, 5, 40)])
    a = _play_seq(np.concatenate([direct, tail]), r)
    b = _play_seq(np.concatenate([minor, tail]), r)
    np.testing.assert_array_equal(a[-len(tail):], b[-len(tail):])
    # ... but not before: at the inner turning points the histories differ
    assert _play_seq(minor, r)[49] != _play_seq(direct, r)[-1]


def _pi_params(sim_cfg, rate=0.0):
    _, m = _model(sim_cfg, **{"stage.piezo.hysteresis.rate_s_per_v": rate})
    return m.params


def _hyst_seq(p, v):
    s = np.zeros(stg.S_SIZE)
    out, prev = [], 0.0
    for vk in v:
        out.append(stg.hysteresis(p, s, vk, vk - prev))
        prev = vk
    return np.array(out)


@pytest.mark.parametrize("rate", [0.0, 1e-3])
def test_prandtl_ishlinskii_rate_independence(sim_cfg, rate):
    """With rate_s_per_v = 0 the output depends on the input's path, not its speed:
    the same path sampled 4× more densely (time-stretched 4×) gives the same output
    at the shared samples. With a rate dependence it must not."""
    p = _pi_params(sim_cfg, rate)
    knots = np.array([0.0, 40.0, 10.0, 70.0, 30.0, 90.0, 0.0])
    fast = np.concatenate([np.linspace(a, b, 50, endpoint=False) for a, b in zip(knots, knots[1:])])
    slow = np.concatenate([np.linspace(a, b, 200, endpoint=False) for a, b in zip(knots, knots[1:])])
    yf, ys = _hyst_seq(p, fast), _hyst_seq(p, slow)
    if rate == 0.0:
        np.testing.assert_allclose(ys[::4], yf, rtol=0, atol=1e-12)
    else:
        assert np.max(np.abs(ys[::4] - yf)) > 0.1


def test_prandtl_ishlinskii_loop_closes_after_first_cycle(sim_cfg):
    p = _pi_params(sim_cfg)
    n = 400
    k = np.arange(4 * n)
    v = 50.0 - 50.0 * np.cos(2 * np.pi * k / n)    # 0..100 V at the piezo
    y = _hyst_seq(p, v)
    np.testing.assert_allclose(y[2 * n:], y[n:3 * n], rtol=0, atol=1e-12)
    np.testing.assert_allclose(y[3 * n:], y[n:2 * n], rtol=0, atol=1e-12)
    assert np.max(np.abs(y[n:2 * n] - y[:n])) > 1.0   # the first (virgin) cycle differs
    # a real loop: at mid input, ascending and descending branches differ
    up, down = y[n + n // 4], y[n + 3 * n // 4]       # both at v = 50 V
    assert v[n + n // 4] == pytest.approx(v[n + 3 * n // 4])
    assert down - up > 1.0


# ----------------------------------------------------------------- quantisation
def test_quantise():
    lsb = stg.quantise_lsb(-10.0, 10.0, 16)
    assert lsb == pytest.approx(305.17578125e-6, rel=1e-12)
    rng = np.random.default_rng(2)
    for v in rng.uniform(-9.99, 9.99, 300):
        q = stg.quantise(v, lsb, -10.0, 10.0)
        assert abs(q - v) <= lsb / 2 + 1e-15
        assert abs(q / lsb - round(q / lsb)) < 1e-9    # on a code
    assert stg.quantise(25.0, lsb, -10.0, 10.0) <= 10.0                          # clamped
    assert stg.quantise(25.0, lsb, -10.0, 10.0) >= 10.0 - lsb
    assert stg.quantise(-25.0, lsb, -10.0, 10.0) == -10.0                       # code -32768
    assert stg.quantise(3.3, 0.0, -10.0, 10.0) == 3.3                           # no rounding
    assert stg.quantise(-12.0, 0.0, -10.0, 10.0) == -10.0


def test_quantise_has_at_most_2_pow_bits_levels():
    lsb = stg.quantise_lsb(-10.0, 10.0, 16)
    assert stg.quantise(25.0, lsb, -10.0, 10.0) == pytest.approx(10.0 - lsb)   # top code 32767
    levels = {round(stg.quantise(v, lsb, -10.0, 10.0) / lsb) for v in (-25.0, -10.0, 10.0, 25.0)}
    assert max(levels) - min(levels) + 1 <= 2**16


# ----------------------------------------------------------------- timing and DC gain
def test_ao_step_first_seen_two_cycles_later(sim_cfg):
    for bits in (0, 16):
        _, m = _model(sim_cfg, **QUIET, **{"daq.ai_bits": bits})
        p, s = m.params, m.new_state()
        k_step = 30
        ai = []
        for k in range(40):
            ai.append(stg.stage_clock_edge(p, s))
            stg.stage_write(p, s, 5.0 if k >= k_step else 0.0)
            stg.stage_advance(p, s)
        ai = np.array(ai)
        assert np.all(ai[:k_step + 2] == 0.0), ai[:k_step + 3]
        assert ai[k_step + 2] > 0.0
        # the pending value is not active until the edge
        assert s[stg.S_AO_ACTIVE_V] == pytest.approx(5.0)


def test_stage_tick_equals_advance_then_edge(sim_cfg):
    _, m = _model(sim_cfg)
    p = m.params
    s1, s2 = m.new_state(3), m.new_state(3)
    for k in range(50):
        u = 0.5 * np.sin(k / 5)
        stg.stage_write(p, s1, u)
        stg.stage_write(p, s2, u)
        a = stg.stage_tick(p, s1)
        stg.stage_advance(p, s2)
        b = stg.stage_clock_edge(p, s2)
        assert a == b


def _settle(p, s, u, n):
    ai = 0.0
    for _ in range(n):
        stg.stage_write(p, s, u)
        ai = stg.stage_tick(p, s)
    return ai


def test_dc_gain(sim_cfg):
    c, m = _model(sim_cfg, **QUIET, **{"daq.ai_bits": 0, "daq.ao_bits": 0})
    st = c.stage
    expected = 0.01 * st.amplifier.gain * st.piezo.nm_per_v / st.sensor.nm_per_v
    ai = _settle(m.params, m.new_state(), 0.01, 8000)       # 0.4 s: 20 decay times of the resonance
    assert ai == pytest.approx(expected, rel=1e-6)
    # with the converters: AO rounding (0.01 V is 32.77 codes) and AI rounding
    c, m = _model(sim_cfg, **QUIET)
    ao_lsb = stg.quantise_lsb(c.daq.ao_min_v, c.daq.ao_max_v, c.daq.ao_bits)
    ai_lsb = stg.quantise_lsb(c.daq.ai_min_v, c.daq.ai_max_v, c.daq.ai_bits)
    ai = _settle(m.params, m.new_state(), 0.01, 8000)
    ao_q = np.floor(0.01 / ao_lsb + 0.5) * ao_lsb
    assert abs(ai - ao_q * expected / 0.01) <= ai_lsb / 2 + 1e-12


def test_mechanics_discrete_eigenvalues(sim_cfg):
    for fr, zeta in ((700.0, 0.05), (300.0, 0.3), (1000.0, 0.01)):
        c, m = _model(sim_cfg, **{"stage.mechanics.resonance_hz": fr, "stage.mechanics.damping_ratio": zeta})
        p = m.params
        Phi = np.array([[p[stg.P_PHI00], p[stg.P_PHI01]], [p[stg.P_PHI10], p[stg.P_PHI11]]])
        h = c.period_s / c.stage.substeps
        wn = 2 * np.pi * fr
        s_c = np.array([-zeta * wn + 1j * wn * np.sqrt(1 - zeta**2), -zeta * wn - 1j * wn * np.sqrt(1 - zeta**2)])
        np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(Phi)), np.sort_complex(np.exp(s_c * h)),
                                   rtol=0, atol=1e-12)
        # unit DC gain of the mechanics: (I - Φ)^-1 Γ = [1, 0]
        G = np.array([p[stg.P_GAM0], p[stg.P_GAM1]])
        np.testing.assert_allclose(np.linalg.solve(np.eye(2) - Phi, G), [1.0, 0.0], atol=1e-9)


# ----------------------------------------------------------------- noise
def _rest_samples(m, n=20000):
    p, s = m.params, m.new_state(5)
    return np.array([stg.stage_tick(p, s) for _ in range(n)])


def test_noise_at_rest(sim_cfg):
    c, m = _model(sim_cfg, **{"daq.ai_bits": 0})
    sigma_v = c.stage.sensor.noise_nm_rms / c.stage.sensor.nm_per_v
    x = _rest_samples(m)
    assert np.std(x) == pytest.approx(sigma_v, rel=0.05)
    assert abs(np.mean(x)) < 5 * sigma_v / np.sqrt(len(x))
    rho1 = np.corrcoef(x[:-1], x[1:])[0, 1]
    assert abs(rho1) < 0.05                                  # white
    # with 16-bit AI: std of round(N(0, σ)/lsb)·lsb, computed from the normal distribution
    c, m = _model(sim_cfg)
    lsb = stg.quantise_lsb(c.daq.ai_min_v, c.daq.ai_max_v, c.daq.ai_bits)
    codes = np.arange(-20, 21)
    prob = stats.norm.cdf((codes + 0.5) * lsb / sigma_v) - stats.norm.cdf((codes - 0.5) * lsb / sigma_v)
    std_q = np.sqrt(np.sum(prob * (codes * lsb) ** 2))
    xq = _rest_samples(m)
    assert np.std(xq) == pytest.approx(std_q, rel=0.05)
    assert np.allclose(xq / lsb, np.round(xq / lsb))


def test_noise_off_is_silent(sim_cfg):
    _, m = _model(sim_cfg, **{"stage.sensor.noise_nm_rms": 0.0})
    assert np.all(_rest_samples(m, 500) == 0.0)


# ----------------------------------------------------------------- the figures
def test_sim_yaml_hysteresis_figures(sim_cfg):
    h625 = experiments.hysteresis_percent(sim_cfg, 625.0)
    st = sim_cfg.stage
    stroke_nm = st.piezo.nm_per_v * st.amplifier.gain * sim_cfg.safety.u_max_v
    hfull = experiments.hysteresis_percent(sim_cfg, stroke_nm)
    assert h625 >= 2.0
    assert hfull >= 10.0
    assert hfull > h625          # larger signals, wider loop (PI tutorial: ~2 % small, 10-15 % large)
    # the figure is a max vertical width, so 16-bit AO/AI steps (~3 nm each, 0.5 % of 625 nm) add to
    # it: with ideal converters the stage's own hysteresis must still meet the requirement
    ideal = {"daq.ai_bits": 0, "daq.ao_bits": 0}
    assert experiments.hysteresis_percent(C.replace(sim_cfg, **ideal), 625.0) >= 2.0
    # and without hysteresis and creep the measured loop width collapses
    quiet = C.replace(sim_cfg, **ideal, **{"stage.piezo.hysteresis.model": "none", "stage.piezo.creep.gamma": 0.0})
    assert experiments.hysteresis_percent(quiet, 625.0) < 0.2


# ----------------------------------------------------------------- structures: no mode, two modes, no lag
STRUCTURES = {
    "no-mode": {"stage.mechanics.resonance_hz": None},
    "two-modes": {"stage.mechanics.second_resonance_hz": 1900.0, "stage.mechanics.second_damping_ratio": 0.02,
                  "stage.mechanics.second_gain_fraction": 0.04},
    "anti-resonance-first": {"stage.mechanics.second_resonance_hz": 2500.0, "stage.mechanics.second_gain_fraction": -0.3},
    "no-lags": {"stage.amplifier.bandwidth_hz": None, "stage.sensor.bandwidth_hz": None, "stage.substeps": 3},
}


def _kernel_response(cfg, u):
    """The stage kernel cycle by cycle (HWTSP: the command written in cycle k is active from edge k + 1), the
    reading in calibrated nm."""
    m = stg.build(cfg.stage, cfg.daq, cfg.period_s)
    p, s = m.params, m.new_state()
    y = np.empty(u.size)
    for k, uk in enumerate(u):
        v = stg.stage_tick(p, s) if k else stg.sample_ai(p, s)
        y[k] = cfg.sensor.offset_nm + v * cfg.sensor.nm_per_v
        stg.stage_write(p, s, uk)
    return y


@pytest.mark.parametrize("name", list(STRUCTURES))
def test_linear_model_follows_the_kernel_for_every_structure(sim_cfg, name):
    """plant.model.linear_model and the kernel are the same linear system, whatever the mechanics' structure."""
    from scipy import signal
    from piezo_rt.plant import model as pm
    ideal = {**QUIET, "daq.ai_bits": 0, "daq.ao_bits": 0, "stage.sensor.offset_v": 0.0, "sensor.offset_nm": 0.0}
    cfg = C.replace(sim_cfg, **ideal, **STRUCTURES[name])
    rng = np.random.default_rng(3)
    u = np.concatenate([rng.uniform(-1, 1, 1500), np.full(400, 0.6)])
    y = _kernel_response(cfg, u)
    lm = pm.linear_model(cfg)
    _, yl, _ = signal.dlsim((lm.A, lm.B, lm.C, np.zeros((1, 1)), cfg.period_s), u)
    np.testing.assert_allclose(y, yl[:, 0], rtol=0, atol=1e-9 * np.max(np.abs(y)))
    # the static gain is the configured one whatever the modes' shares
    assert lm.frequency_response(0.0).real == pytest.approx(
        cfg.stage.amplifier.gain * cfg.stage.piezo.nm_per_v * cfg.sensor.nm_per_v / cfg.stage.sensor.nm_per_v, rel=1e-9)


def test_no_mode_has_no_resonance_and_two_modes_have_two(sim_cfg):
    from piezo_rt.plant import model as pm
    f = np.geomspace(50, 9000, 400)
    base = {**QUIET, "stage.amplifier.bandwidth_hz": None, "stage.sensor.bandwidth_hz": None}
    flat = np.abs(pm.linear_model(C.replace(sim_cfg, **base, **STRUCTURES["no-mode"])).frequency_response(f))
    assert np.all(np.diff(flat) <= 1e-9 * flat[0])            # ZOH and delay only: falls monotonically
    two = np.abs(pm.linear_model(C.replace(sim_cfg, **base, **STRUCTURES["two-modes"])).frequency_response(f))
    peaks = [f[i] for i in range(1, len(f) - 1) if two[i] > two[i - 1] and two[i] > two[i + 1]]
    assert len(peaks) == 2
    assert peaks[0] == pytest.approx(700.0, rel=0.03) and peaks[1] == pytest.approx(1900.0, rel=0.03)


def test_a_second_mode_needs_a_first(sim_cfg):
    with pytest.raises(C.ConfigError, match="stage.mechanics.second_resonance_hz"):
        C.replace(sim_cfg, **{"stage.mechanics.resonance_hz": None, "stage.mechanics.second_resonance_hz": 900.0})
    with pytest.raises(C.ConfigError, match="stage.mechanics.resonance_hz"):
        C.replace(sim_cfg, **{"stage.mechanics.resonance_hz": "none"})
