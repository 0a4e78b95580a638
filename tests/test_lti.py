"""piezo_rt.lti.frequency_response against python-control's state-space evaluation (an independent implementation)."""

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
