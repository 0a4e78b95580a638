"""Tests of piezo_rt.hysteresis: the play operator kernel, and the inverse Prandtl-Ishlinskii model composed with
the forward one (written out here with NumPy) giving the identity on random signals, both ways round."""

import numpy as np
import pytest

from piezo_rt import hysteresis as hy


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
