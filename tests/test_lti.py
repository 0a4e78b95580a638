"""piezo_rt.lti.frequency_response against python-control's state-space evaluation (an independent implementation),
and piezo_rt.lti.expm against scipy.linalg.expm."""

import numpy as np
import pytest
import control

from piezo_rt import lti


@pytest.mark.parametrize("d", [0.0, 0.7])
def test_frequency_response_is_scipys(d):
    rng = np.random.default_rng(3)
    A = 0.5 * rng.normal(size=(4, 4)) / 2.0
    B, C = rng.normal(size=(4, 1)), rng.normal(size=(1, 4))
    T = 5e-5
    f = np.geomspace(1.0, 9000.0, 50)
    sys = control.ss(A, B, C, np.array([[d]]), T)
    H = np.array([complex(np.squeeze(sys(np.exp(2j * np.pi * fk * T)))) for fk in f])
    np.testing.assert_allclose(lti.frequency_response(A, B, C, d, T, f), H, rtol=1e-9, atol=1e-12)


def test_the_shape_of_the_frequencies_is_kept():
    A, B, C = np.array([[0.5]]), np.array([[1.0]]), np.array([[1.0]])
    H = lti.frequency_response(A, B, C, 0.0, 1e-3, np.ones((2, 3)) * 10.0)
    assert H.shape == (2, 3)
    # a first-order lag 1 / (z - 0.5) at z = e^{jωT}
    z = np.exp(2j * np.pi * 10.0 * 1e-3)
    assert H[0, 0] == pytest.approx(1.0 / (z - 0.5))


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
@pytest.mark.parametrize("scale", [1e-6, 1e-2, 1.0, 10.0])
def test_expm_is_scipys(n, scale):
    from scipy import linalg
    M = scale * np.random.default_rng(n).normal(size=(n, n))
    np.testing.assert_allclose(lti.expm(M), linalg.expm(M), rtol=1e-11, atol=1e-13 * np.abs(linalg.expm(M)).max())


@pytest.mark.parametrize("h_s", [5e-5, 1e-4])
def test_expm_of_a_stage_mode_step_is_scipys(h_s):
    from scipy import linalg
    wn = 2 * np.pi * 350.0           # the zero-order hold of a lightly damped mode, as the simulated stage builds it
    A = np.array([[0.0, 1.0, 0.0], [-wn ** 2, -2 * 0.02 * wn, wn ** 2], [0.0, 0.0, 0.0]]) * h_s
    ref = linalg.expm(A)
    np.testing.assert_allclose(lti.expm(A), ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())


def test_expm_of_zero_is_the_identity_and_of_a_non_finite_matrix_nan():
    np.testing.assert_allclose(lti.expm(np.zeros((3, 3))), np.eye(3), rtol=0, atol=1e-15)
    assert np.isnan(lti.expm(np.array([[np.inf]]))).all()
