"""Robust tuning: the config's law tuned for its ``stage:`` with margins that are computed, on a family of stages.

``piezo-rt tune CONFIG --out TUNED.yaml`` (``docs/tuning.md``):

1. From the stage model: the notch at its resonance, the feedforward's model
   (static gain, the hysteresis normalised to AO volts), the reference preview
   (the model's and the notch's delay at low frequency).
2. A candidate is admitted only if the linearised loop on the model has a gain
   margin of at least :data:`GM_MIN_DB` and a phase margin of at least
   :data:`PM_MIN_DEG`, and the loop is stable with :data:`MEMBER_GM_MIN_DB` of
   gain margin and a peak sensitivity below :data:`MEMBER_MAX_SENSITIVITY` on
   every member of the family (:func:`piezo_rt.tools.margins.family`).
3. Its score is the worst multi-sine e_rms over the family, from nonlinear runs
   of the hard loop; a run that trips, limit-cycles (:func:`piezo_rt.metrics.judge`)
   or, on the model, carries more than :data:`U_HF_QUIET_V` rms above 1 kHz
   scores infinity.
4. Search: Sobol points screened by the linear checks, the best few scored,
   Nelder-Mead from the best two, on every core.
5. The winner must also take steps of 1, 3 and 10 µm and a full-stroke triangle
   (:func:`stroke_nm`) on every member without a trip or a limit cycle; else the next best.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy import optimize
from scipy.stats import qmc

from .. import config as C
from .. import hysteresis
from .. import metrics
from ..errors import BudgetSpent, TuneFailed
from ..control import linear
from ..control import filters
from ..plant import model
from ..runtime.offline import simulate
from . import margins as M
from .experiments import MULTISINE_HZ, run_duration, sine_config, stage_figures, steady_window

GM_MIN_DB, PM_MIN_DEG = M.GM_MIN_DB, M.PM_MIN_DEG     #: the bars on the model (``set`` checks the same)
MEMBER_GM_MIN_DB = 1.0     #: gain margin every family member keeps
MEMBER_MAX_SENSITIVITY = M.MAX_SENSITIVITY   #: and its peak sensitivity |1/(1+L)|: no closed-loop pole near the unit circle
U_HF_QUIET_V = 0.01        #: the command's rms above 1 kHz on the model (100 mV at the piezo)
STEPS_NM = (1000.0, 3000.0, 10000.0)
NOTCH_DEPTH_DB = 20.0
#: the objective's multi-sine (Hz): disjoint from Table 1's sines and Table 2's y_m (1, 10, 50, 100 Hz),
#: which are evaluation only; a 0.25 s period, so the 0.5 s window holds two (the limit-cycle rule's)
OBJECTIVE_HZ = (4.0, 16.0, 64.0, 124.0)
OBJECTIVE_SETTLE_S = 0.25
OBJECTIVE_WINDOW_S = 0.5
#: a mode is notched when it lies below this fraction of the Nyquist frequency with a damping below
#: MODE_MAX_DAMPING (a resonance peak of 4.4 dB or more); otherwise the stage has none to notch
MODE_MAX_NYQUIST = 0.9
MODE_MAX_DAMPING = 0.3
#: the stage the search box was drawn for (the preset's: 10 µm/V, 700 Hz): the box follows the model from it
BOX_GAIN_NM_PER_V = 1.0e4
BOX_BANDWIDTH_HZ = 700.0
DEFAULT_BUDGET_S = 600.0   #: ``--budget-s``: the search stops here with the best verified candidate
#: Nelder-Mead's convergence: the simplex within this in log space (10 %) and its scores within this
#: fraction of the best scored before it
NM_XATOL = 0.1
NM_FATOL = 0.005
NM_RESTART_WITHIN = 1.5     #: a further start only from a point within this factor of the best found
MAX_VERIFY_PER_STRUCTURE = 4   #: candidates verified per structure before it falls back to the next
VERIFY_BATCHES = 4         #: the verification's runs, in family-sized batches (for the estimate of the time left)


@dataclass(frozen=True)
class Param:
    """A tuned key searched in ``[lo, hi]``, in log space."""

    key: str
    lo: float
    hi: float


def mode_hz(cfg):
    """The model's lightly damped mode to notch (Hz), or None: none below the Nyquist frequency.

    None when ``stage.mechanics.resonance_hz`` is absent (identify found no resonance), at or above
    :data:`MODE_MAX_NYQUIST` of the Nyquist frequency (pushed to the fit's limit), or damped by
    :data:`MODE_MAX_DAMPING` or more (no peak to notch).
    """
    mech = cfg.stage.mechanics
    fn = getattr(mech, "resonance_hz", None)
    if not fn or fn >= MODE_MAX_NYQUIST * 0.5 / cfg.period_s or mech.damping_ratio >= MODE_MAX_DAMPING:
        return None
    return float(fn)


def bandwidth_hz(cfg):
    """The model's bandwidth (Hz): its first mode, or where ``|P|`` falls 3 dB below the static gain."""
    f = M.frequency_grid(cfg, n=600, f_min_hz=1.0)
    mag = np.abs(model.linear_model(cfg).frequency_response(f))
    below = f[mag < mag[0] / math.sqrt(2.0)]
    f3 = float(below[0]) if below.size else float(f[-1])
    fn = mode_hz(cfg)
    return min(fn, f3) if fn else f3


def space(cfg, search_notch=True):
    """The searched parameters of the config's law (ε searched as the law's gain ρ2/ε, in the key's units).

    The box follows the model: gains scale with ``1/G`` (G the static gain), rates (the integral
    gains, ``1/τ``) with the model's bandwidth (:func:`bandwidth_hz`), α with ``G``, each from the
    preset stage's box (:data:`BOX_GAIN_NM_PER_V`, :data:`BOX_BANDWIDTH_HZ`); so the crossovers
    searched sit at the same place relative to the model's bandwidth whatever the stage.
    The notch width is searched when the config has the tuner's notch (``search_notch``).
    """
    law = cfg.controller.law
    kg = BOX_GAIN_NM_PER_V / model.static_gain_nm_per_v(cfg)
    kf = bandwidth_hz(cfg) / BOX_BANDWIDTH_HZ
    fl = cfg.filters
    notch = [Param("filters.notch_width_hz", 0.2 * fl.notch_hz[0], 2.0 * fl.notch_hz[0])] \
        if search_notch and fl.notch_hz else []
    if law == "pi":
        return [Param("controller.pi.kp_v_per_nm", 1e-10 * kg, 1e-3 * kg),
                Param("controller.pi.ki_v_per_nm_s", 1e-4 * kg * kf, 10.0 * kg * kf)] + notch
    if law not in ("tracking_smc", "boundary_layer"):
        raise ValueError(f"controller.law {law!r} cannot be tuned: tune tracking_smc, boundary_layer or pi")
    smc = [Param("controller.time_unit_s", 2e-5 / kf, 3e-3 / kf), Param("observer.xi", 1e2, 1e10),
           Param("observer.alpha", 1e-3 / kg, 1e9 / kg), Param("gain", 1e-9 * kg, 1e-3 * kg)]
    if law == "tracking_smc":
        smc.append(Param("controller.ki_v_per_nm_s", 1e-4 * kg * kf, 10.0 * kg * kf))
    return smc + notch


#: the ``controller.feedforward`` keys the tuner sets and writes (the model's inverse: :func:`feedforward_model`)
FF_KEYS = ("gain_nm_per_v", "preview_s", "model", "linear_weight", "thresholds_v", "weights", "bw_a", "bw_b",
           "bw_gamma")


def feedforward_model(cfg):
    """The ``controller.feedforward`` keys of the model stage: gain, its hysteresis in AO volts, normalised.

    The feedforward inverts the model :func:`feedforward_inverse` gives: the stage's own when it has an inverse
    (Prandtl-Ishlinskii; Bouc-Wen, monotone), else a Prandtl-Ishlinskii fit of it.
    """
    return feedforward_inverse(cfg)["keys"]


def feedforward_inverse(cfg):
    """The feedforward's model of ``cfg``'s ``stage:`` hysteresis, at the amplifier input (AO volts).

    Prandtl-Ishlinskii: its operators, thresholds / amplifier gain, weights normalised (Σ = 1). Bouc-Wen
    (``dh = A dv - B |dv| h - Γ dv |h|``, output ``v - h / d_p``, piezo volts ``v = k u``): ``a = A / d_p``,
    ``b = B k``, ``γ = Γ k``, compensated online when ``u - h`` is monotone
    (:func:`~piezo_rt.hysteresis.bouc_wen_peak_slope` < 1); otherwise no inverse exists and the feedforward
    inverts a Prandtl-Ishlinskii fit of the model's loops (:func:`pi_fit_of_bouc_wen`), its residual reported.

    Returns
    -------
    dict
        ``model`` (the one inverted), ``keys`` (dotted config keys), ``fallback`` (None, or ``from``,
        ``residual_rms_nm``, ``reason``).
    """
    st = cfg.stage
    h = st.piezo.hysteresis
    k = st.amplifier.gain
    gain = model.static_gain_nm_per_v(cfg)
    ff = "controller.feedforward."
    keys = {ff + "gain_nm_per_v": gain, ff + "model": "none", ff + "linear_weight": 1.0, ff + "thresholds_v": [],
            ff + "weights": [], ff + "bw_a": 0.0, ff + "bw_b": 0.0, ff + "bw_gamma": 0.0}
    fallback = None
    if h.model == "prandtl_ishlinskii" and h.weights:
        total = h.linear_weight + sum(h.weights)
        pairs = [(r / k, w / total) for r, w in zip(h.thresholds_v, h.weights) if w > 0]
        keys.update({ff + "model": "prandtl_ishlinskii", ff + "linear_weight": h.linear_weight / total,
                     ff + "thresholds_v": [r for r, _ in pairs], ff + "weights": [w for _, w in pairs]})
    elif h.model == "bouc_wen":
        a, b, g = h.bw_a / h.bw_dp, h.bw_b * k, h.bw_gamma * k
        slope = C.bouc_wen_peak_slope(a, b, g)
        if slope < 1.0:
            keys.update({ff + "model": "bouc_wen", ff + "bw_a": a, ff + "bw_b": b, ff + "bw_gamma": g})
        else:
            fit = pi_fit_of_bouc_wen(cfg, a, b, g)
            keys.update({ff + "model": "prandtl_ishlinskii", ff + "gain_nm_per_v": gain * fit["gain"],
                         ff + "linear_weight": fit["linear_weight"], ff + "thresholds_v": fit["thresholds_v"],
                         ff + "weights": fit["weights"]})
            fallback = {"from": "bouc_wen", "residual_rms_nm": gain * fit["residual_rms"],
                        "reason": f"the Bouc-Wen model's slope dh/du reaches {slope:.3g} >= 1: u - h is not monotone, "
                                  "no inverse"}
    return {"model": keys[ff + "model"], "keys": keys, "fallback": fallback}


def pi_fit_of_bouc_wen(cfg, a, b, g):
    """A Prandtl-Ishlinskii fit (the feedforward's normalisation) of the Bouc-Wen ``u - h`` (AO volts) on the
    identification's loops, over ``identify.large_min_v .. large_max_v``
    (:func:`~piezo_rt.hysteresis.prandtl_ishlinskii_of_bouc_wen`)."""
    return hysteresis.prandtl_ishlinskii_of_bouc_wen(a, b, g, cfg.identify.large_min_v, cfg.identify.large_max_v)


def preview_s(cfg, f_hz=20.0):
    """The model's and the notches' delay at low frequency: ``-φ(f) / 2πf`` of ``P(f) N(f)``."""
    P = model.linear_model(cfg).frequency_response(f_hz)
    fl = cfg.filters
    for f, d, w in zip(fl.notch_hz, fl.notch_depth_db, fl.notch_width_hz):
        P = P * filters.response(filters.notch(f, d, w, cfg.period_s), f_hz, cfg.period_s)
    return float(min(max(-np.angle(P) / (2 * np.pi * f_hz), 0.0), 0.01))


def prepared(cfg, fixed_filters=False, law=None, notch=True, feedforward=None):
    """``cfg`` with what the model fixes: the filters, the feedforward's model, the law's fixed gains.

    ``law`` (default the config's); ``notch``: one at the model's mode (:func:`mode_hz`; none if it
    has none), or no notch; ``fixed_filters`` keeps the config's filters instead. ``feedforward``
    (default: for tracking_smc only): the feedforward from the model. The PI alone is the paper's
    baseline and boundary_layer is eq. (27), both without feedforward.
    """
    law = law or cfg.controller.law
    fn = mode_hz(cfg) if notch else None
    over = {"controller.law": law}
    if not fixed_filters:
        over.update({"filters.notch_hz": [fn] if fn else [], "filters.notch_depth_db": [NOTCH_DEPTH_DB] if fn else [],
                     "filters.notch_width_hz": [0.5 * fn] if fn else []})
    ff = (law == "tracking_smc") if feedforward is None else bool(feedforward)
    if ff:
        over.update(feedforward_model(cfg))
    over["controller.feedforward.enabled"] = ff
    if law in ("tracking_smc", "boundary_layer"):
        over["controller.rho1"] = 0.0
        if law == "tracking_smc":
            over["controller.rho2"] = max(cfg.controller.rho2, 2.0)
    c = C.replace(cfg, **over)
    return C.replace(c, **{"controller.feedforward.preview_s": preview_s(c)})


@dataclass(frozen=True)
class Structure:
    """One controller structure the tuner tries: a name, the prepared config, its searched parameters."""

    name: str
    base: object
    params: tuple


def structures(cfg, fixed_filters=False):
    """The structures tried in turn, richest first: the law with a notch at the mode (if the model has
    one), the law without, and for tracking_smc at last a PI with the same feedforward."""
    law = cfg.controller.law
    plans = []
    if fixed_filters:
        plans.append((law, None, None))
    else:
        if mode_hz(cfg):
            plans.append((law, True, None))
        plans.append((law, False, None))
    if law == "tracking_smc":
        plans.append(("pi", None if fixed_filters else False, True))
    out = []
    for lw, notch, ff in plans:
        base = prepared(cfg, fixed_filters=notch is None, law=lw, notch=bool(notch), feedforward=ff)
        name = lw + (" + feedforward" if lw == "pi" and base.controller.feedforward.enabled else "")
        name += "" if notch is None else (" + notch" if notch else ", no notch")
        out.append(Structure(name, base, tuple(space(base, search_notch=bool(notch)))))
    return out


def candidate(cfg, params, x):
    """``cfg`` with the parameters at the log-space point ``x`` (clipped to the box); None if invalid."""
    over = {}
    for p, xi in zip(params, x):
        v = float(np.exp(np.clip(xi, np.log(p.lo), np.log(p.hi))))
        if p.key == "gain":
            over["controller.eps"] = cfg.controller.rho2 / v
        elif p.key == "filters.notch_width_hz":
            over[p.key] = [v]
        else:
            over[p.key] = v
    try:
        c = C.replace(cfg, **over)
        return C.replace(c, **{"controller.feedforward.preview_s": preview_s(c)})
    except C.ConfigError:
        return None


def _scales(cfg):
    """``(kg, kf)``: the box's gain and rate scales for ``cfg``'s model (:func:`space`)."""
    return BOX_GAIN_NM_PER_V / model.static_gain_nm_per_v(cfg), bandwidth_hz(cfg) / BOX_BANDWIDTH_HZ


def seeds(cfg, base, params):
    """Log-space points from the config's own controller, scored before the Sobol points.

    The config's values as they are, and moved to this model as the box moves (:func:`space`) from the
    stage they were tuned on (``tuned_on:``, else the box's origin): a good start for Nelder-Mead when
    the stage is like one tuned before. Parameters the config does not give (a law it does not run)
    are left out: then no seed.
    """
    c = cfg.controller
    ref = M.tuned_model(cfg) if cfg.tuned_on.recorded else None
    kg, kf = _scales(base)
    kg0, kf0 = _scales(ref) if ref is not None else (1.0, 1.0)
    rg, rf = kg / kg0, kf / kf0                 # how the box moved from the controller's stage to this one
    raw, moved = [], []
    for p in params:
        if p.key == "gain":
            if not c.eps or c.law not in ("tracking_smc", "boundary_layer"):
                return []
            v, m = c.rho2 / c.eps, rg
        elif p.key == "filters.notch_width_hz":
            fl = cfg.filters
            if not fl.notch_hz:
                return []
            v, m = fl.notch_width_hz[0] / fl.notch_hz[0] * base.filters.notch_hz[0], 1.0
        else:
            v = cfg
            for part in p.key.split("."):
                v = getattr(v, part)
            m = {"controller.time_unit_s": 1.0 / rf, "observer.alpha": 1.0 / rg, "observer.xi": 1.0,
                 "controller.ki_v_per_nm_s": rg * rf, "controller.pi.kp_v_per_nm": rg,
                 "controller.pi.ki_v_per_nm_s": rg * rf}[p.key]
        if not v or v <= 0:
            return []
        raw.append(math.log(v))
        moved.append(math.log(v * m))
    out = [np.array(raw)]
    if not np.allclose(raw, moved):
        out.append(np.array(moved))
    return out


def with_stage(cfg, member):
    """``cfg``'s controller on ``member``'s stage."""
    d = C.to_dict(cfg)
    d["stage"] = C.to_dict(member)["stage"]
    return C.from_dict(d)


# ------------------------------------------------------------------ linear screen
class LinearScreen:
    """The linear checks of a candidate against the family (plants built once)."""

    def __init__(self, cfg, members=None):
        self.members = members or M.family(cfg)
        self.plants = [model.linear_model(c) for _, c in self.members]
        self.f = M.frequency_grid(cfg, n=1200)
        self.P = [p.frequency_response(self.f) for p in self.plants]

    def __call__(self, cand):
        """``(admitted, info)``: margins on the model, the worst member's, a violation measure and ``failed``.

        ``failed``: the check that fails by most, ``(check, value, bar)`` (None when admitted).
        """
        try:
            ctrl = linear.linear_controller(cand)
        except (C.ConfigError, np.linalg.LinAlgError) as exc:
            return False, {"violation": 1e3, "failed": (f"controller design ({exc})", None, None)}
        K = ctrl.frequency_response(self.f)
        info = {}
        fails = []                 # (normalised shortfall, check, value, bar)
        for i, ((name, _), plant, P) in enumerate(zip(self.members, self.plants, self.P)):
            m = M.margins(-K * P, self.f)
            rad = float(np.max(np.abs(linear.closed_loop_poles(plant, ctrl))))
            if i == 0:
                info.update(gain_margin_db=m["gain_margin_db"], phase_margin_deg=m["phase_margin_deg"],
                            crossover_hz=m["crossover_hz"], spectral_radius=rad)
                fails.append((max(0.0, GM_MIN_DB - m["gain_margin_db"]), "gain margin on the model",
                              f"{m['gain_margin_db']:.2f} dB", f">= {GM_MIN_DB:g} dB"))
                fails.append((max(0.0, PM_MIN_DEG - m["phase_margin_deg"]), "phase margin on the model",
                              f"{m['phase_margin_deg']:.1f} deg", f">= {PM_MIN_DEG:g} deg"))
            s_peak = float(np.max(np.abs(1.0 / (1.0 - K * P))))
            fails.append((100.0 * max(0.0, rad - 0.9999), f"closed-loop poles on {name}",
                          f"spectral radius {rad:.4f}", "< 1"))
            fails.append((max(0.0, MEMBER_GM_MIN_DB - m["gain_margin_db"]), f"gain margin on {name}",
                          f"{m['gain_margin_db']:.2f} dB", f">= {MEMBER_GM_MIN_DB:g} dB"))
            fails.append((max(0.0, np.log(s_peak / MEMBER_MAX_SENSITIVITY)), f"peak sensitivity on {name}",
                          f"{20 * np.log10(s_peak):.1f} dB", f"<= {20 * np.log10(MEMBER_MAX_SENSITIVITY):.1f} dB"))
            info.setdefault("member_gm_db", {})[name] = m["gain_margin_db"]
            info.setdefault("member_sensitivity_peak", {})[name] = s_peak
        S = 1.0 / (1.0 - K * self.P[0])               # sensitivity e/d on the model (L = -K P)
        info["sensitivity_50_100hz"] = float(np.max(np.abs(np.interp([50.0, 100.0], self.f, np.abs(S)))))
        info["violation"] = violation = float(sum(f[0] for f in fails))
        worst = max(fails, key=lambda f: f[0])
        info["failed"] = worst[1:] if worst[0] > 0 else None
        return violation == 0.0, info


# ------------------------------------------------------------------ nonlinear runs
def objective_config(cfg):
    """``cfg`` with the objective's reference: the multi-sine :data:`OBJECTIVE_HZ` at eq. (25)'s 312.5 nm.

    Disjoint from the evaluation's references (Table 1's sines, Table 2's y_m), over a shorter run.
    """
    return sine_config(cfg, OBJECTIVE_HZ, **{"experiment.settle_s": OBJECTIVE_SETTLE_S,
                                             "experiment.window_s": OBJECTIVE_WINDOW_S})


_SCREEN = [None]      # the tune's LinearScreen, set before the Runner forks (its workers inherit it)


def _run(job):
    """One nonlinear run of a family member: ``(kind, cfg, arg) -> judged figures`` (in a worker process)."""
    kind, cfg, arg = job
    if kind == "screen":                       # the linear checks, on the screen the pool was forked with
        return _SCREEN[0](cfg)
    if kind in ("objective", "multisine"):    # the tuner's objective; Table 2's y_m (evaluation)
        c = objective_config(cfg) if kind == "objective" else sine_config(cfg, MULTISINE_HZ)
        t0, t1 = steady_window(c)
        return simulate(c, run_duration(c)).judge(t0, t1)
    if kind == "step":            # from rest to arg nm at 0.05 s; judged over 2 s after 0.25 s
        c = C.replace(cfg, **{"reference.kind": "step", "reference.offset_nm": 0.0, "reference.amplitude_nm": arg,
                              "reference.step_time_s": 0.05})
        return simulate(c, 2.25).judge(0.25, 2.25)
    # full-stroke triangle over arg = (low, high) nm at 1 Hz; judged over two whole periods after the first
    lo, hi = arg
    c = C.replace(cfg, **{"reference.kind": "triangle", "reference.freqs_hz": [1.0],
                          "reference.offset_nm": (lo + hi) / 2, "reference.amplitude_nm": (hi - lo) / 2,
                          "reference.phase_rad": 1.5 * math.pi})
    return simulate(c, 3.0).judge(1.0, 3.0)


def stroke_nm(cfg, margin=0.05):
    """``(low, high)``: the stroke the stage can be asked for, a feasible full-stroke test for every member.

    The positions it can hold under the output limits, ``margin`` of that span inside, and at least the
    following-error limit (``safety.max_error_nm``) inside the sensor's range: a member whose gain the
    controller does not know (twice the model's, say) follows with an error the controller corrects, and
    a reference that close to the sensor's limit would trip it on an error the controller is allowed.
    From a slow open-loop sweep of the noise-free stage, 0 V → ``u_max`` → ``u_min`` → ``u_max``: the
    hysteresis keeps a descending stage above its start, so the lowest position is the descending
    branch's at ``u_min``; the highest is ``u_max``'s.
    """
    from .experiments import open_loop_response
    s = cfg.safety
    n = int(0.5 / cfg.period_s)
    u = np.concatenate([np.linspace(0.0, s.u_max_v, n), np.linspace(s.u_max_v, s.u_min_v, 2 * n),
                        np.linspace(s.u_min_v, s.u_max_v, 2 * n)])
    y = open_loop_response(cfg, u) * cfg.sensor.nm_per_v
    lo, hi = float(y[n:].min()), float(y.max())
    lo, hi = lo + margin * (hi - lo), hi - margin * (hi - lo)
    sensor = [(v - cfg.stage.sensor.offset_v) * cfg.sensor.nm_per_v for v in (s.sensor_min_v, s.sensor_max_v)]
    guard = s.max_error_nm
    return max(lo, sensor[0] + guard), min(hi, sensor[1] - guard)


class Runner:
    """Runs the family's nonlinear jobs on every core (fork: the compiled kernels are inherited)."""

    def __init__(self, workers=None):
        self.workers = workers or os.cpu_count() or 1
        self.pool = None
        if self.workers > 1:
            self.pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("fork"))

    def map(self, jobs):
        return list(self.pool.map(_run, jobs)) if self.pool else [_run(j) for j in jobs]

    def close(self):
        if self.pool:
            self.pool.shutdown()


def _bad(row):
    return row["trip"] is not None or row["limit_cycle"] or not math.isfinite(row["e_rms_nm"])


def score(cand, members, runner, kind="objective"):
    """Worst e_rms over the family (nm; inf on a trip, a limit cycle or a noisy command) and the rows.

    ``kind``: the objective's multi-sine (the tuner's), or ``"multisine"``: Table 2's y_m (evaluation).
    """
    rows = runner.map([(kind, with_stage(cand, c), None) for _, c in members])
    worst = max(r["e_rms_nm"] for r in rows)
    if any(_bad(r) for r in rows) or rows[0]["u_hf_rms_v"] > U_HF_QUIET_V:
        worst = math.inf
    return worst, rows


def score_failure(rows, members):
    """Why a score is infinite: the first member's trip or limit cycle, or the noisy command; as a check."""
    for (name, _), r in zip(members, rows):
        if r["trip"] is not None:
            return (f"objective run on {name}", f"trip ({r['trip']})", "no trip")
        if r["limit_cycle"]:
            return (f"objective run on {name}", f"limit cycle ({r['oscillation_nm']:.1f} nm at "
                    f"{r['oscillation_hz']:.0f} Hz)", "none")
    return ("command above 1 kHz on the model", f"{rows[0]['u_hf_rms_v'] * 1e3:.1f} mV rms",
            f"<= {U_HF_QUIET_V * 1e3:g} mV rms")


def verify(cand, members, runner):
    """Steps of 1, 3, 10 µm and a full-stroke triangle (:func:`stroke_nm`) on every member: ``(passed, rows)``."""
    jobs, names = [], []
    for name, c in members:
        mc = with_stage(cand, c)
        for a in STEPS_NM:
            jobs.append(("step", mc, a))
            names.append(f"{name}: step {a / 1000:g} µm")
        lo, hi = stroke_nm(mc)
        jobs.append(("triangle", mc, (lo, hi)))
        names.append(f"{name}: triangle {lo / 1000:.1f} to {hi / 1000:.1f} µm")
    rows = runner.map(jobs)
    for n, r in zip(names, rows):
        r["test"] = n
    return not any(r["trip"] is not None or r["limit_cycle"] for r in rows), rows


def closed_loop_bandwidth_hz(cfg, f_hz=None):
    """The closed loop's bandwidth on the model (Hz): the lowest frequency where ``|T| = |L/(1+L)|`` falls
    3 dB below its value at low frequency (None if it never does below the Nyquist frequency)."""
    f = M.frequency_grid(cfg, n=2000) if f_hz is None else np.asarray(f_hz)
    L = M.loop_response(cfg, f)
    T = np.abs(L / (1.0 + L))
    below = np.nonzero(T < T[0] / math.sqrt(2.0))[0]
    return float(f[below[0]]) if below.size else None


# ------------------------------------------------------------------ robustness
def robustness(cfg, workers=None):
    """The check a controller can fail: the config's controller on stages and references the tuner did not
    optimise against.

    Members: the tuning's family around the config's ``stage:`` and the corners of
    :func:`piezo_rt.tools.margins.evaluation_members` (the family's deviations combined); reference:
    Table 2's multi-sine y_m, which the tuner's objective (:data:`OBJECTIVE_HZ`) does not contain.
    Each row: the linearised loop's margins and stability on that stage, and the run's figures
    (e_rms, slew-limited fraction, command above 1 kHz, error peak, limit cycle, trip). ``passed``:
    on the model the tuning's bars (:data:`GM_MIN_DB`, :data:`PM_MIN_DEG`), and on every member a
    stable loop with :data:`MEMBER_GM_MIN_DB`, no trip and no limit cycle; ``failed`` names what did not
    hold. Runs on every core.
    """
    members = M.family(cfg) + M.evaluation_members(cfg)
    law = cfg.controller.law
    lin = law in M.LINEAR_LAWS
    runner = Runner(workers)
    try:
        rows = runner.map([("multisine", with_stage(cfg, c), None) for _, c in members])
    finally:
        runner.close()
    out, failed = [], []
    for i, ((name, c), row) in enumerate(zip(members, rows)):
        if lin:
            m = M.analyse(with_stage(cfg, c))
            row.update(gain_margin_db=m["gain_margin_db"], phase_margin_deg=m["phase_margin_deg"],
                       stable=m["stable"])
            if not m["stable"] or m["gain_margin_db"] < MEMBER_GM_MIN_DB:
                failed.append(f"{name}: {'unstable' if not m['stable'] else 'gain margin'} "
                              f"{m['gain_margin_db']:.1f} dB (bar {MEMBER_GM_MIN_DB:g} dB)")
            if i == 0 and (m["gain_margin_db"] < GM_MIN_DB or m["phase_margin_deg"] < PM_MIN_DEG):
                failed.append(f"model: margins {m['gain_margin_db']:.1f} dB, {m['phase_margin_deg']:.1f} deg "
                              f"(bars {GM_MIN_DB:g} dB, {PM_MIN_DEG:g} deg)")
        else:
            failed.append(f"{name}: law {law} has no linear model: margins unknown")
        if row["trip"] or row["limit_cycle"]:
            failed.append(f"{name}: {row['trip'] or 'limit cycle'}")
        row["member"] = name
        row["e_percent"] = metrics.e_percent(row["e_rms_nm"])
        out.append(row)
    return {"experiment": "robustness", "law": law, "rows": out, "reference": "Table 2's y_m (1+10+50+100 Hz)",
            "note": "members and reference beyond the tuner's: its objective is the multi-sine "
                    f"{'+'.join(f'{f:g}' for f in OBJECTIVE_HZ)} Hz",
            "passed": not failed, "failed": failed,
            "worst_e_rms_nm": max(r["e_rms_nm"] for r in out),
            "limit_cycle": bool(any(r["limit_cycle"] for r in out)),
            "tripped": [r["member"] for r in out if r["trip"]], "stage": stage_figures(cfg)}


# ------------------------------------------------------------------ the search
class Progress:
    """The tuner's log: elapsed time, what it does, an estimate of the time left; never the same line twice."""

    def __init__(self, log, budget_s):
        self.log, self.budget_s = log, float(budget_s)
        self.t0 = time.monotonic()
        self.batch_s = []            # wall time of each family-sized batch of nonlinear runs
        self._said = set()
        self._last_t = -math.inf

    def elapsed(self):
        return time.monotonic() - self.t0

    def batch(self, fn, *args):
        t = time.monotonic()
        out = fn(*args)
        self.batch_s.append(time.monotonic() - t)
        return out

    def eta_s(self, batches):
        """At most this long for ``batches`` more batches (the mean so far), capped by the budget left."""
        if not self.batch_s or batches is None:
            return None
        return max(0.0, min(self.budget_s - self.elapsed(), batches * float(np.mean(self.batch_s))))

    def left_for(self, batches):
        """Whether ``batches`` more batches fit in the budget (at the mean so far)."""
        eta = self.eta_s(batches)
        return eta is None or self.elapsed() + batches * float(np.mean(self.batch_s)) <= self.budget_s

    def say(self, text, batches_left=None, every_s=0.0):
        """Log ``text`` (unless it was said before, or ``every_s`` has not passed since the last line)."""
        now = self.elapsed()
        if text in self._said or now - self._last_t < every_s:
            return
        self._said.add(text)
        self._last_t = now
        eta = self.eta_s(batches_left)
        self.log(f"[{now:5.0f} s] {text}" + ("" if eta is None else f"; at most {eta:.0f} s left"))


def _fmt_failed(failed):
    check, value, bar = failed
    return f"{check}: {value}" + (f" (bar {bar})" if bar else "")


def tune(cfg, log=print, workers=None, n_screen=128, n_score=6, maxiter=80, seed=0, fixed_filters=False, n_starts=2,
         budget_s=DEFAULT_BUDGET_S):
    """Tune ``cfg``'s law for its ``stage:``. Returns ``(tuned config, report dict)``.

    The structures of :func:`structures` are tried in turn, richest first; in each: Sobol points
    screened by the linear checks, the best ``n_score`` scored, the best verified, Nelder-Mead from
    the best ``n_starts`` (it is local), the improvement verified. ``fixed_filters`` keeps the
    config's notch filters (to tune a second law on the first one's). At ``budget_s`` the search stops
    with the best candidate that passed the verification.

    Raises
    ------
    TuneFailed
        When no structure gives a candidate that passes: the message names, for each, the check its
        best candidate failed and by how much.
    """
    prog = Progress(log, budget_s)
    structs = structures(cfg, fixed_filters)
    screen = LinearScreen(structs[0].base)
    members = screen.members
    _SCREEN[0] = screen
    runner = Runner(workers)
    failures = []
    try:
        for i, st in enumerate(structs):
            prog.say(f"structure {i + 1} of {len(structs)}: {st.name} ({len(st.params)} parameters)")
            found, failed = _tune_structure(st, screen, members, runner, prog, n_screen=n_screen, n_score=n_score,
                                            maxiter=maxiter, seed=seed, n_starts=n_starts, orig=cfg)
            if found is not None:
                cand, info, rows, vrows, extra = found
                report = _report(cand, st.params, info, rows, vrows, members, prog.elapsed())
                report.update(extra, structure=st.name, budget_s=budget_s,
                              fallbacks=[{"structure": n, "failed": _fmt_failed(f)} for n, f in failures])
                return cand, report
            failures.append((st.name, failed))
            prog.say(f"{st.name}: fails, {_fmt_failed(failed)}" + ("; falling back" if i + 1 < len(structs) else ""))
            if prog.elapsed() >= budget_s:
                break
        spent = prog.elapsed() >= budget_s
        raise TuneFailed("no candidate passes on this stage" + (f" within --budget-s {budget_s:g}" if spent else "")
                           + ": " + "; ".join(f"{n}: the best candidate fails the {_fmt_failed(f)}"
                                              for n, f in failures))
    finally:
        runner.close()


def _distinct(admitted):
    """``admitted`` without repeated points (a seed clipped to the box may repeat another)."""
    out, keys = [], set()
    for s, x in admitted:
        k = tuple(np.round(x, 9))
        if k not in keys:
            keys.add(k)
            out.append((s, x))
    return out


def _tune_structure(st, screen, members, runner, prog, n_screen, n_score, maxiter, seed, n_starts, orig=None):
    """One structure's search: ``((cand, info, rows, vrows, extra), None)``, or ``(None, failed check)``."""
    base, params = st.base, list(st.params)
    lo = np.log([p.lo for p in params])
    hi = np.log([p.hi for p in params])
    m = max(0, int(np.ceil(np.log2(n_screen))))                # Sobol' points come in powers of two
    pts = lo + qmc.Sobol(len(params), seed=seed).random_base2(m)[:n_screen] * (hi - lo)
    admitted, best_bad = [], None
    seeded = seeds(orig, base, params) if orig is not None else []
    cands = [(x, candidate(base, params, x)) for x in [*seeded, *pts]]
    cands = [(x, c) for x, c in cands if c is not None]
    checked = runner.map([("screen", c, None) for _, c in cands])      # on every core
    n_seed = len(seeded)
    for i, ((x, _), (ok, info)) in enumerate(zip(cands, checked)):
        if ok:       # the seeds first (scored before the Sobol points), then by the sensitivity at 50-100 Hz
            admitted.append((-math.inf if i < n_seed else info["sensitivity_50_100hz"], x))
        elif best_bad is None or info["violation"] < best_bad["violation"]:
            best_bad = info
    if not admitted:
        failed = best_bad["failed"] if best_bad else ("config", "no valid point in the search box", None)
        prog.say(f"{st.name}: none of {n_screen} points passes the linear checks")
        return None, failed
    prog.say(f"{st.name}: {len(admitted)} of {n_screen} points pass the linear checks (GM >= {GM_MIN_DB:g} dB, "
             f"PM >= {PM_MIN_DEG:g} deg on the model; on every member stable, GM >= {MEMBER_GM_MIN_DB:g} dB, "
             f"peak sensitivity <= {20 * np.log10(MEMBER_MAX_SENSITIVITY):.0f} dB)")
    admitted.sort(key=lambda t: t[0])
    admitted = _distinct(admitted)
    maxfev = 2 * maxiter                     # Nelder-Mead's evaluations per start, at most
    seen, scored = [], {}                    # the runs are seeded: a point is scored once
    state = {"runs": 0, "planned": min(n_score, len(admitted)) + n_starts * maxfev, "inf_rows": None}

    def objective(x):
        key = tuple(np.round(x, 12))
        if key not in scored:
            scored[key] = _objective(x)
        return scored[key]

    def _objective(x):
        cand = candidate(base, params, x)
        if cand is None:
            return 1e12
        ok, info = screen(cand)
        if not ok:
            return 1e9 * (1.0 + info["violation"])
        if not prog.left_for(1 + VERIFY_BATCHES):
            raise BudgetSpent
        v, rows = prog.batch(score, cand, members, runner)
        state["runs"] += 1
        best = min([s[0] for s in seen] + [math.inf])
        seen.append((v, tuple(x), info, rows))
        if not math.isfinite(v) and state["inf_rows"] is None:
            state["inf_rows"] = rows
        left = max(0, state["planned"] - state["runs"]) + VERIFY_BATCHES
        if math.isfinite(v) and v < best:
            prog.say(f"evaluation {state['runs']}: {v:.2f} nm worst objective e_rms over the family (new best); "
                     f"GM {info['gain_margin_db']:.1f} dB, PM {info['phase_margin_deg']:.1f} deg, crossover "
                     f"{info['crossover_hz'] or 0:.0f} Hz", left)
        else:
            prog.say(f"evaluation {state['runs']} of at most {state['planned']}: best {best:.2f} nm", left, every_s=15.0)
        return v if math.isfinite(v) else 1e8

    verified = {"v": math.inf, "found": None, "tried": set(), "failed": None}

    def verify_better(max_tries=MAX_VERIFY_PER_STRUCTURE, reserve=True):
        """Verify the scored candidates better than the verified one, best first, until one passes
        (at most ``max_tries``; ``reserve``: only while a verification fits in the budget)."""
        tries = 0
        for v, x, info, rows in sorted(seen, key=lambda s: s[0]):
            if not math.isfinite(v) or v >= verified["v"] or tries >= max_tries:
                return
            if x in verified["tried"]:
                continue
            if reserve and not prog.left_for(VERIFY_BATCHES):
                raise BudgetSpent
            verified["tried"].add(x)
            tries += 1
            cand = candidate(base, params, np.array(x))
            t = time.monotonic()
            passed, vrows = verify(cand, members, runner)
            prog.batch_s.extend([(time.monotonic() - t) / VERIFY_BATCHES] * VERIFY_BATCHES)
            bad = [r for r in vrows if r["trip"] is not None or r["limit_cycle"]]
            if passed:
                verified.update(v=v, found=(cand, info, rows, vrows))
                prog.say(f"verify {v:.2f} nm: passed the steps and the full-stroke triangle on every member")
                return
            r = bad[0]
            why = r["trip"] or (f"limit cycle, {r['oscillation_nm']:.1f} nm at {r['oscillation_hz']:.0f} Hz")
            verified["failed"] = (f"verification on {r['test']}", why, "no trip, no limit cycle")
            prog.say(f"verify {v:.2f} nm: failed {len(bad)} of {len(vrows)} runs, first {r['test']} ({why})")

    stopped, converged = False, True
    try:
        for _, x in admitted[:n_score]:
            objective(x)
        if not any(math.isfinite(s[0]) for s in seen):
            return None, score_failure(state["inf_rows"], members)
        verify_better()
        if verified["found"] is None:         # the best scored fail the verification: fall back
            return None, verified["failed"]
        starts = [s[1] for s in sorted(seen, key=lambda s: s[0])[:n_starts] if math.isfinite(s[0])]
        # the config's controller moved to this model, when the screen refused it (by a little, as a rule:
        # a stage like one tuned before): Nelder-Mead from it walks into the admitted region first
        unscored = [x for x in seeded if tuple(np.round(x, 12)) not in scored]
        if unscored and n_starts > 1:
            starts = [unscored[-1]] + starts[:n_starts - 1]
        fatol = NM_FATOL * min(s[0] for s in seen)
        for i, start in enumerate(starts):       # Nelder-Mead is local: from the best few scored points
            v0 = objective(np.array(start))
            if i and v0 > NM_RESTART_WITHIN * min(s[0] for s in seen):
                prog.say(f"{st.name}: no Nelder-Mead {i + 1}: its start ({v0:.2f} nm) is more than "
                         f"{NM_RESTART_WITHIN:g}x the best")
                break
            prog.say(f"{st.name}: Nelder-Mead {i + 1} of {len(starts)}")
            res = optimize.minimize(objective, np.array(start), method="Nelder-Mead",
                                    options=dict(maxiter=maxiter, maxfev=maxfev, xatol=NM_XATOL, fatol=fatol))
            converged = converged and bool(res.success)
            state["planned"] = state["runs"] + (len(starts) - i - 1) * maxfev
        verify_better()
    except BudgetSpent:
        stopped = True
        prog.say(f"budget of {prog.budget_s:g} s reached: the search stops; verifying its best")
        try:            # the search left room for one verification (left_for): of the best point found
            verify_better(max_tries=1, reserve=False)
        except BudgetSpent:
            pass
    if verified["found"] is None:
        return None, verified["failed"] or ("budget", f"spent ({prog.elapsed():.0f} s) before a candidate "
                                            "passed the verification", f"--budget-s {prog.budget_s:g}")
    cand, info, rows, vrows = verified["found"]
    return (cand, info, rows, vrows, {"stopped_by_budget": stopped, "converged": converged and not stopped,
                                      "nonlinear_evaluations": state["runs"]}), None


def _report(cand, params, info, rows, vrows, members, wall_s):
    worst = max(rows, key=lambda r: r["e_rms_nm"])
    values = {}
    for p in params:
        key = "controller.eps" if p.key == "gain" else p.key
        v = cand
        for part in key.split("."):
            v = getattr(v, part)
        values[key] = list(v) if isinstance(v, tuple) else v
    ff = cand.controller.feedforward
    values["controller.feedforward.enabled"] = ff.enabled
    if ff.enabled:
        values.update({f"controller.feedforward.{k}": (list(getattr(ff, k)) if isinstance(getattr(ff, k), tuple)
                                                       else getattr(ff, k))
                       for k in FF_KEYS})
    if cand.controller.law in ("tracking_smc", "boundary_layer"):
        values.update({"controller.rho1": cand.controller.rho1, "controller.rho2": cand.controller.rho2})
    if cand.controller.law == "pi":
        values.update({"controller.pi.kp_v_per_nm": cand.controller.pi.kp_v_per_nm,
                       "controller.pi.ki_v_per_nm_s": cand.controller.pi.ki_v_per_nm_s})
    for k in ("notch_hz", "notch_depth_db", "notch_width_hz"):
        values[f"filters.{k}"] = list(getattr(cand.filters, k))
    return {"law": cand.controller.law, "wall_s": round(wall_s, 1), "workers": os.cpu_count(),
            "load_average": list(os.getloadavg()),
            "gain_margin_db": info["gain_margin_db"], "phase_margin_deg": info["phase_margin_deg"],
            "crossover_hz": info["crossover_hz"], "closed_loop_bandwidth_hz": closed_loop_bandwidth_hz(cand),
            "peak_sensitivity_db": 20 * math.log10(info["member_sensitivity_peak"]["model"]),
            "member_gain_margin_db": info["member_gm_db"],
            "objective": {"freqs_hz": list(OBJECTIVE_HZ), "amplitude_nm": 312.5,
                          "note": "the tuner's reference; Table 1's sines and Table 2's y_m are evaluation only"},
            "measured_margins": M.measured_margins(cand),
            "family_worst_e_rms_nm": worst["e_rms_nm"],
            "family": [dict(member=n, **r) for (n, _), r in zip(members, rows)],
            "verification": vrows, "values": values,
            "feedforward_inverse": {k: v for k, v in feedforward_inverse(cand).items() if k != "keys"}}
