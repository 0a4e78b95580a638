"""Tests of piezo_rt.tools.plots: the experiment figures are written as PNG files."""

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from piezo_rt import config as C  # noqa: E402
from piezo_rt.tools import experiments as E  # noqa: E402
from piezo_rt.tools import plots  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "sim.yaml"


@pytest.fixture(scope="module")
def cfg():
    return C.replace(C.load(CONFIG), **{"experiment.settle_s": 0.2, "experiment.window_s": 1.0})


def _check_pngs(paths, names, out):
    assert [Path(p).name for p in paths] == names
    for p in paths:
        p = Path(p)
        assert p.parent == out
        assert p.is_file() and p.stat().st_size > 1000
        assert p.read_bytes()[:8] == PNG_SIGNATURE


def test_derivatives_figures(cfg, tmp_path):
    out = tmp_path / "new" / "dir"          # created by plot()
    res = E.derivatives(cfg)
    paths = plots.plot("derivatives", cfg, res, out)
    _check_pngs(paths, ["fig7_lowpass.png", "fig8_ltr.png"], out)


def test_table2_figure(cfg, tmp_path):
    res = E.table2(cfg)
    paths = plots.plot("table2", cfg, res, tmp_path)
    _check_pngs(paths, ["fig10_multisine.png"], tmp_path)


def test_unknown_experiment(cfg, tmp_path):
    with pytest.raises(ValueError):
        plots.plot("table3", cfg, {}, tmp_path)


def test_decimate_keeps_envelope():
    t = np.arange(100000) * 1e-4
    y = np.sin(t)
    y[12345] = 50.0
    y[54321] = -50.0
    td, yd = plots.decimate(t, y, 2000)
    assert len(yd) <= 2000 + 100
    assert yd.max() == 50.0 and yd.min() == -50.0
    assert np.all(np.diff(td) > 0)
    t2, y2 = plots.decimate(t[:10], y[:10], 2000)
    assert len(y2) == 10
