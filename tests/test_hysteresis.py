"""Tests of piezo_rt.hysteresis: the play operator kernel, and the inverse Prandtl-Ishlinskii model composed with
the forward one (written out here with NumPy) giving the identity on random signals, both ways round."""

import numpy as np
import pytest

from piezo_rt import hysteresis as hy
from plain import bouc_wen_forward  # tests/ is on sys.path


def _pi(v, w0, r, w, kernel=False):
    """Prandtl-Ishlinskii ``w0 v + Σ w_i play_{r_i}(v)`` from rest, NumPy (or the play kernel)."""
    r, w = np.asarray(r, dtype=float), np.asarray(w, dtype=float)
    p = np.zeros(r.size)
    out = np.empty(len(v))
    for k, x in enumerate(v):
        if kernel:
            p = np.array([hy.play(x, p[i], r[i]) for i in range(r.size)])
        else:
            p = np.maximum(x - r, np.minimum(x + r, p))
        out[k] = w0 * x + np.dot(w, p)
    return out


def _signals(rng, n=1500, scale=5.0):
    """A random walk, a sine with decaying minor loops, and random jumps."""
    t = np.linspace(0, 1, n)
    return [np.cumsum(rng.normal(0, scale / 20, n)),
            scale * np.sin(2 * np.pi * 7 * t) * (1 - 0.8 * t) + 0.3 * scale * np.sin(2 * np.pi * 41 * t),
            rng.uniform(-scale, scale, n)]


def _model(rng, n):
    w0 = rng.uniform(0.2, 1.0)
    return w0, np.sort(rng.uniform(0.0, 4.0, n)), rng.uniform(0.0, 0.3, n)


def test_play_kernel():
    assert hy.play(1.0, 0.0, 0.5) == 0.5          # pushed up: v - r
    assert hy.play(-1.0, 0.0, 0.5) == -0.5        # pushed down: v + r
    assert hy.play(0.2, 0.1, 0.5) == 0.1          # inside the band: holds
    assert hy.play(3.0, 7.0, 0.0) == 3.0          # r = 0: the identity
    rng = np.random.default_rng(0)
    for _ in range(300):
        v, y, r = rng.normal(0, 3), rng.normal(0, 3), abs(rng.normal(0, 1))
        assert hy.play(v, y, r) == max(v - r, min(v + r, y))


def test_play_kernel_equals_numpy_model():
    rng = np.random.default_rng(1)
    w0, r, w = _model(rng, 5)
    for v in _signals(rng, n=400):
        np.testing.assert_array_equal(_pi(v, w0, r, w, kernel=True), _pi(v, w0, r, w))


@pytest.mark.parametrize("seed", range(6))
def test_inverse_composed_with_forward_is_the_identity(seed):
    rng = np.random.default_rng(seed)
    w0, r, w = _model(rng, int(rng.integers(1, 16)))
    w0i, ri, wi = hy.inverse_prandtl_ishlinskii(w0, r, w)
    for y in _signals(rng):
        v = _pi(y, w0i, ri, wi)                    # the inverse, then the model
        np.testing.assert_allclose(_pi(v, w0, r, w), y, rtol=0, atol=1e-9 * np.max(np.abs(y)))
        u = _pi(y, w0, r, w)                       # the model, then the inverse
        np.testing.assert_allclose(_pi(u, w0i, ri, wi), y, rtol=0, atol=1e-9 * np.max(np.abs(y)))


def test_inverse_of_the_presets_model_numbers():
    """Kuhnen's formulas by hand for two operators: w0' = 1/w0, r'_i = w0 r_i + Σ_{j<=i} w_j (r_i - r_j),
    w'_i = -w_i / ((w0 + Σ_{j<=i} w_j)(w0 + Σ_{j<i} w_j))."""
    w0i, ri, wi = hy.inverse_prandtl_ishlinskii(0.5, [0.1, 0.5], [0.2, 0.3])
    assert w0i == 2.0
    np.testing.assert_allclose(ri, [0.05, 0.25 + 0.2 * 0.4])
    np.testing.assert_allclose(wi, [-0.2 / (0.7 * 0.5), -0.3 / (1.0 * 0.7)])


def test_inverse_sorts_thresholds_and_drops_zero_weights():
    a = hy.inverse_prandtl_ishlinskii(0.6, [2.0, 0.5, 1.0], [0.1, 0.2, 0.0])
    b = hy.inverse_prandtl_ishlinskii(0.6, [0.5, 2.0], [0.2, 0.1])
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-15)


@pytest.mark.parametrize("w0", [0.0, -0.1])
def test_inverse_needs_a_positive_linear_weight(w0):
    with pytest.raises(ValueError, match="linear weight"):
        hy.inverse_prandtl_ishlinskii(w0, [0.1], [0.2])


# ------------------------------------------------------------------------------------- Bouc-Wen
#: the simulator's default Bouc-Wen (stage.piezo.hysteresis: A, B, Γ in piezo volts, d_p) and amplifier gain
BW_PIEZO = dict(A=0.40648, B=0.00833, G=0.00833, dp=1.0773)
AMP_GAIN = 10.0




def _compensate(y, a, b, g):
    u, up, hp = np.empty(len(y)), 0.0, 0.0
    for k, x in enumerate(y):
        up, hp = hy.bouc_wen_inverse(x, up, hp, a, b, g)
        u[k] = up
    return u


def _triangle_and_sine(n=4000, top=6.0):
    """A 1 Hz-like triangle 0 -> top -> 0 (twice) and a sine of the same span, sampled n times a period."""
    ph = np.arange(2 * n) / n
    return {"triangle": top * (1.0 - np.abs(1.0 - 2.0 * (ph % 1.0))),
            "sine": 0.5 * top * (1.0 + np.sin(2 * np.pi * ph + 1.5 * np.pi))}


@pytest.mark.parametrize("shape", ["triangle", "sine"])
def test_bouc_wen_compensator_then_the_model_gives_back_the_reference(shape):
    """Exact for the model's per-sample discretisation: |model(compensator(y)) - y| <= 1e-12 of the span, while
    the compensator's command differs from y by the loop's width (tens of per cent)."""
    a, b, g = BW_PIEZO["A"] / BW_PIEZO["dp"], BW_PIEZO["B"] * AMP_GAIN, BW_PIEZO["G"] * AMP_GAIN
    y = _triangle_and_sine()[shape]
    u = _compensate(y, a, b, g)
    np.testing.assert_allclose(bouc_wen_forward(u, a, b, g), y, rtol=0, atol=1e-12 * np.ptp(y))
    assert np.max(np.abs(u - y)) > 0.2 * np.ptp(y)


@pytest.mark.parametrize("shape", ["triangle", "sine"])
def test_bouc_wen_compensator_inverts_the_plants_kernel(shape):
    """The plant's own Bouc-Wen (piezo_rt.plant.stage.hysteresis: piezo volts, A, B, Γ, d_p) on ``v = k u``, one
    step per sample (the amplifier without lag holds the command over the substeps) gives back ``k y`` exactly
    with the feedforward's conversion a = A/d_p, b = B k, γ = Γ k: the sign convention and the scaling agree."""
    from piezo_rt.plant import stage as stg
    k = AMP_GAIN
    a, b, g = BW_PIEZO["A"] / BW_PIEZO["dp"], BW_PIEZO["B"] * k, BW_PIEZO["G"] * k
    y = _triangle_and_sine()[shape]
    u = _compensate(y, a, b, g)
    p = np.zeros(stg.P_SIZE)
    p[stg.P_HYST_MODEL] = stg.HYST_BOUC_WEN
    p[stg.P_BW_A], p[stg.P_BW_B], p[stg.P_BW_G], p[stg.P_BW_DP] = BW_PIEZO["A"], BW_PIEZO["B"], BW_PIEZO["G"], \
        BW_PIEZO["dp"]
    s = np.zeros(stg.S_SIZE)
    out, prev = np.empty(len(u)), 0.0
    for i, x in enumerate(k * u):
        out[i] = stg.hysteresis(p, s, x, x - prev)
        prev = x
    np.testing.assert_allclose(out, k * y, rtol=0, atol=1e-11 * k * np.ptp(y))


def test_bouc_wen_compensator_error_is_first_order_in_the_step():
    """When the plant spreads each sample's step over substeps (an amplifier lag), the compensator is off by the
    explicit step's O(du) error: the error halves when the sample rate doubles, and stays below
    (b + |γ|) max|du| span, the first-order term's bound, on the sine."""
    a, b, g = BW_PIEZO["A"] / BW_PIEZO["dp"], BW_PIEZO["B"] * AMP_GAIN, BW_PIEZO["G"] * AMP_GAIN
    errs = []
    for n in (1000, 2000):
        y = _triangle_and_sine(n)["sine"]
        u = _compensate(y, a, b, g)
        fine = np.interp(np.arange(len(u) * 8 + 1) / 8.0, np.arange(len(u) + 1), np.concatenate([[0.0], u]))[1:]
        back = bouc_wen_forward(fine, a, b, g)[7::8]
        err = float(np.max(np.abs(back - y)))
        assert err <= (b + abs(g)) * np.max(np.abs(np.diff(u))) * np.ptp(y)
        errs.append(err)
    assert 0.4 < errs[1] / errs[0] < 0.6


def test_bouc_wen_peak_slope_is_the_condition_for_an_inverse():
    assert hy.bouc_wen_peak_slope(0.3, 0.0, 0.0) == 0.3
    assert hy.bouc_wen_peak_slope(0.3, 0.1, 0.1) == 0.3                   # b = γ: a
    assert hy.bouc_wen_peak_slope(0.3, 0.1, 0.0) == pytest.approx(0.6)    # γ = 0: 2a
    assert hy.bouc_wen_peak_slope(0.3, 0.1, -0.1) == np.inf              # b + γ = 0: h unbounded
    # below 1 the model's output rises with its input on every branch; above 1 it falls somewhere
    v = _triangle_and_sine(4000, top=60.0)["triangle"]
    rising = np.diff(v) > 0
    for (a, bb, gg), monotone in (((0.45, 0.1, 0.0), True), ((0.55, 0.1, 0.0), False)):
        assert (hy.bouc_wen_peak_slope(a, bb, gg) < 1.0) == monotone
        d = np.diff(bouc_wen_forward(v, a, bb, gg))
        assert bool(np.all(d[rising] >= -1e-12) and np.all(d[~rising] <= 1e-12)) == monotone


def test_prandtl_ishlinskii_fit_recovers_a_prandtl_ishlinskii_loop():
    v = np.concatenate([np.linspace(0, 8, 500), np.linspace(8, 1, 500), np.linspace(1, 6, 400), np.linspace(6, 3, 300)])
    r, w = [0.2, 1.0, 2.5], [0.1, 0.2, 0.15]
    fit = hy.fit_prandtl_ishlinskii(v, 1.3 * _pi(v, 0.55, r, w), [0.2, 0.5, 1.0, 2.5])
    assert fit["residual_rms"] < 1e-9 and fit["gain"] == pytest.approx(1.3)
    assert fit["linear_weight"] == pytest.approx(0.55) and fit["thresholds_v"] == pytest.approx(r)
    assert fit["weights"] == pytest.approx(w)
