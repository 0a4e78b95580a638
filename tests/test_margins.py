"""piezo_rt.tools.margins.margins against analytic answers: a third-order loop whose gain and phase margins
have closed forms, and a crossover near +1 (the angle to -1 is reported, not a wrapped negative number)."""

import numpy as np
import pytest
from scipy.optimize import brentq

from piezo_rt.tools import margins

W = np.geomspace(1e-3, 1e3, 200001)                    # rad/s, used as the "frequency" axis


def _l3(k, w):
    s = 1j * w
    return k / (s * (s + 1.0) * (s + 2.0))


@pytest.mark.parametrize("k", [1.0, 2.0, 4.0])
def test_third_order_loop_margins_are_the_closed_forms(k):
    m = margins.margins(_l3(k, W), W)
    # phase -180 deg where w^2 = 2: |L| = k / 6 there
    assert m["phase_crossover_hz"] == pytest.approx(np.sqrt(2.0), rel=1e-6)
    assert m["gain_margin_db"] == pytest.approx(20 * np.log10(6.0 / k), abs=1e-6)
    wc = brentq(lambda w: abs(_l3(k, w)) - 1.0, 1e-3, 1e3)
    pm = 180.0 + np.degrees(np.angle(_l3(k, wc)))
    assert m["crossover_hz"] == pytest.approx(wc, rel=1e-6)
    assert m["phase_margin_deg"] == pytest.approx(pm, abs=1e-4)


def test_no_crossover_is_an_infinite_margin():
    m = margins.margins(0.5 / (1 + 1j * W), W)
    assert m["gain_margin_db"] == np.inf and m["phase_margin_deg"] == np.inf and m["crossover_hz"] is None


def test_a_crossover_near_plus_one_is_far_from_minus_one():
    # |L| falls through 1 at an angle of +10 deg: 170 deg away from -1 (a wrap would report -170)
    L = (2.0 / (1.0 + W)) * np.exp(1j * np.radians(10.0))
    m = margins.margins(L, W)
    assert m["crossover_hz"] == pytest.approx(1.0, rel=1e-6)
    assert m["phase_margin_deg"] == pytest.approx(170.0, abs=1e-6)
    # and at -170 deg the same distance from +1 is 10 deg from -1
    m = margins.margins(L * np.exp(1j * np.radians(-180.0)), W)
    assert m["phase_margin_deg"] == pytest.approx(10.0, abs=1e-6)
