"""Margins of the linearised loop on the measured response, and the family of stages the tuning must hold on.

The margins themselves, their bars and the check ``set`` runs are
:mod:`piezo_rt.runtime.loopcheck` (re-exported here: ``margins``, ``analyse``,
``loop_response``, ``frequency_grid``).
"""

from __future__ import annotations

import numpy as np

from .. import config as C
from ..control import linear
from ..runtime.loopcheck import (GM_MIN_DB, LINEAR_LAWS, MAX_SENSITIVITY, PM_MIN_DEG, analyse,  # noqa: F401
                                 check_controller, frequency_grid, loop_response, margins, tuned_model)


def measured_margins(cfg):
    """Margins on the measured response of ``identified:`` (where identify stored one), else None."""
    idf = cfg.identified
    if not idf.freqs_hz:
        return None
    f = np.asarray(idf.freqs_hz)
    coh = np.asarray(idf.coherence)
    P = np.asarray(idf.magnitude_nm_per_v) * np.exp(1j * np.radians(idf.phase_deg))
    keep = coh >= 0.9
    K = linear.linear_controller(cfg).frequency_response(f[keep])
    return margins(-K * P[keep], f[keep])


def _h_doubled(h):
    """The hysteresis with twice the loop width: Prandtl-Ishlinskii thresholds x2, Bouc-Wen A x2."""
    if h.model == "prandtl_ishlinskii":
        return {"stage.piezo.hysteresis.thresholds_v": [2 * t for t in h.thresholds_v]}
    if h.model == "bouc_wen":
        return {"stage.piezo.hysteresis.bw_a": min(2 * h.bw_a, 0.95 * h.bw_dp)}
    return {}


def family(cfg):
    """The stages the tuning must hold on, around the config's ``stage:``: ``[(name, config), ...]``.

    The model itself; gain x0.5 and x2; resonance -20 % and +20 %; damping
    x0.5; one extra sample of delay; hysteresis off and doubled.
    """
    st = cfg.stage
    g, fn, z = st.piezo.nm_per_v, getattr(st.mechanics, "resonance_hz", None), st.mechanics.damping_ratio
    mode = [] if not fn else [            # a model without a resonance (identify found none) has no such members
        ("resonance -20 %", {"stage.mechanics.resonance_hz": 0.8 * fn}),
        ("resonance +20 %", {"stage.mechanics.resonance_hz": 1.2 * fn}),
        ("damping x0.5", {"stage.mechanics.damping_ratio": 0.5 * z})]
    variants = [
        ("model", {}),
        ("gain x0.5", {"stage.piezo.nm_per_v": 0.5 * g}),
        ("gain x2", {"stage.piezo.nm_per_v": 2.0 * g}),
        *mode,
        ("delay +1 sample", {"stage.extra_delay_samples": min(st.extra_delay_samples + 1, 8)}),
        ("hysteresis off", {"stage.piezo.hysteresis.model": "none"}),
        ("hysteresis doubled", _h_doubled(st.piezo.hysteresis)),
    ]
    return [(name, C.replace(cfg, **over)) for name, over in variants]


def evaluation_members(cfg):
    """Stages beyond the tuning's family, for ``experiment robustness``: two of its deviations combined.

    Gain x2 with one more sample of delay; gain x0.5 with the hysteresis doubled. The tuner never scores
    on them. (Resonance -20 % with half the damping is not among them: far beyond what identify leaves
    uncertain, it destabilises the preset, whose notch then misses the mode.)
    """
    st = cfg.stage
    g = st.piezo.nm_per_v
    corners = [
        ("gain x2 + delay +1", {"stage.piezo.nm_per_v": 2.0 * g,
                                "stage.extra_delay_samples": min(st.extra_delay_samples + 1, 8)}),
        ("gain x0.5 + hysteresis x2", {"stage.piezo.nm_per_v": 0.5 * g, **_h_doubled(st.piezo.hysteresis)}),
    ]
    return [(name, C.replace(cfg, **over)) for name, over in corners]
