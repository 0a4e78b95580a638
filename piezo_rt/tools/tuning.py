"""Robust tuning: the config's law tuned for its ``stage:`` with margins that are computed, on a family of stages.

``piezo-rt tune CONFIG --out TUNED.yaml`` (``docs/tuning.md``):

1. From the stage model: the notch at its resonance, the feedforward's model
   (static gain, the hysteresis normalised to AO volts), the reference preview
   (the model's and the notch's delay at low frequency).
2. A candidate is admitted only if the linearised loop on the model has a gain
   margin of at least :data:`DESIGN_GM_DB` and a phase margin of at least
   :data:`DESIGN_PM_DEG` (the bars plus a headroom for the model's error), and
   the loop is stable with :data:`MEMBER_GM_MIN_DB` of gain margin and a peak sensitivity below :data:`MEMBER_MAX_SENSITIVITY` on
   every member of the family (:func:`piezo_rt.tools.margins.family`).
3. Its score is the worst multi-sine e_rms over the family, from nonlinear runs
   of the hard loop; a run that trips, limit-cycles (:func:`piezo_rt.metrics.judge`)
   or, on the model, carries more than :data:`U_HF_QUIET_V` rms above 1 kHz
   scores infinity.
4. Search (:mod:`piezo_rt.tools.tuning_search`, ``tune``): Sobol points screened by the linear
   checks, the best few scored, Nelder-Mead from the best two, on every core.
5. The winner must also take steps of 1, 3 and 10 µm and a full-stroke triangle
   (:func:`stroke_nm`, :func:`triangle_nm`: from rest, turnarounds at the product's acceleration bound)
   on every member without a trip or a limit cycle; else the next best.

This module holds the pieces (the model's fixed parts, the search space, the screen, the runs, the
verification, the robustness check); the search that puts them together is ``tuning_search``.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from .. import config as C
from .. import hysteresis
from .. import metrics
from ..control import linear
from ..control import filters
from ..plant import model
from ..runtime.offline import simulate
from . import margins as M
from .experiments import MULTISINE_HZ, run_duration, sine_config, stage_figures, steady_window

GM_MIN_DB, PM_MIN_DEG = M.GM_MIN_DB, M.PM_MIN_DEG     #: the bars on the model (``set`` and ``verify`` check the same)
#: the tuner's own bars are higher by this headroom, so that the loop on the stage, which the model never matches
#: exactly, still meets the bars when ``verify`` measures it (the soft Bouc-Wen stage tuned to 41.0 deg on its model
#: measured 39.2 deg; docs/tuning.md)
GM_HEADROOM_DB, PM_HEADROOM_DEG = 0.5, 3.0
DESIGN_GM_DB, DESIGN_PM_DEG = GM_MIN_DB + GM_HEADROOM_DB, PM_MIN_DEG + PM_HEADROOM_DEG
MEMBER_GM_MIN_DB = 1.0     #: gain margin every family member keeps
MEMBER_MAX_SENSITIVITY = M.MAX_SENSITIVITY   #: and its peak sensitivity |1/(1+L)|: no closed-loop pole near the unit circle
U_HF_QUIET_V = 0.01        #: the command's rms above 1 kHz on the model (100 mV at the piezo)
STEPS_NM = (1000.0, 3000.0, 10000.0)
TRIANGLE_HZ = 1.0          #: the verification's full-stroke triangle: this rate's speed (at most motion.max_speed_nm_s)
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
                fails.append((max(0.0, DESIGN_GM_DB - m["gain_margin_db"]), "gain margin on the model",
                              f"{m['gain_margin_db']:.2f} dB", f">= {DESIGN_GM_DB:g} dB"))
                fails.append((max(0.0, DESIGN_PM_DEG - m["phase_margin_deg"]), "phase margin on the model",
                              f"{m['phase_margin_deg']:.1f} deg", f">= {DESIGN_PM_DEG:g} deg"))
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


def share_screen(screen):
    """Make ``screen`` the one the ``"screen"`` jobs use: call before the :class:`Runner` forks its workers."""
    _SCREEN[0] = screen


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
    # full-stroke triangle over arg = (low, high) nm from rest; judged over two whole periods after its run-in
    y, t_top, period = triangle_nm(cfg, *arg)
    c = C.replace(cfg, **{"reference.kind": "file", "reference.file": "verification triangle",
                          "reference.file_rate_hz": cfg.daq.sample_rate_hz, "reference.offset_nm": 0.0,
                          "reference.amplitude_nm": 1.0})
    rec = simulate(c, t_top + 2 * period, samples=y)
    return rec.judge(t_top, t_top + 2 * period, reference_period_s=period)


def triangle_nm(cfg, lo_nm, hi_nm, freq_hz=TRIANGLE_HZ):
    """The verification's full-stroke triangle between ``lo_nm`` and ``hi_nm``, from rest at 0 nm: ``(y_r
    samples, time of its first top (s), period (s))``.

    What the product itself would ask of the stage: the speed of a ``freq_hz`` triangle, at most
    ``motion.max_speed_nm_s``; a run-in from rest at 0 nm (the stage before the loop starts), no jump to
    the stroke's end; turnarounds at ``motion.max_accel_nm_s2``, like a raster's (a sharp corner asks an
    infinite acceleration): the sharp path averaged over ``2 v / a``, its corners moved out by ``v R / 4``
    so that the extremes stay ``lo_nm`` and ``hi_nm``.
    """
    T, mo = cfg.period_s, cfg.motion
    span = hi_nm - lo_nm
    v = min(2.0 * span * freq_hz, mo.max_speed_nm_s)
    n_avg = max(1, int(np.ceil(2.0 * v / mo.max_accel_nm_s2 / T)))
    d = 0.25 * v * n_avg * T                      # how far the average pulls a corner in
    top, bottom = hi_nm + d, lo_nm - d
    period = 2.0 * (top - bottom) / v
    t_top = top / v                              # up from 0 nm at the triangle's speed
    t = np.arange(int(np.ceil((t_top + 2.5 * period) / T)) + n_avg) * T
    ph = (t - t_top) % period                    # after the first top: down, then up
    y = np.where(t < t_top, v * t, np.where(ph < 0.5 * period, top - v * ph, bottom + v * (ph - 0.5 * period)))
    y = np.concatenate([np.zeros(n_avg), y])     # at rest before
    y = np.convolve(y, np.ones(n_avg) / n_avg, mode="valid")[:len(t)]
    return y, t_top + 0.5 * n_avg * T, period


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


def _run_timed(job):
    """:func:`_run` and the worker's CPU seconds for it (``time.process_time``)."""
    t = time.process_time()
    out = _run(job)
    return out, time.process_time() - t


class Runner:
    """Runs the family's nonlinear jobs on every core (fork: the compiled kernels are inherited).

    ``work``: per kind of job (screen, objective, step, triangle, multisine) the jobs run and the
    CPU seconds they took in the workers (``time.process_time``), for the tuner's report.
    """

    def __init__(self, workers=None):
        self.workers = workers or os.cpu_count() or 1
        self.pool = None
        self.work = {}
        if self.workers > 1:
            self.pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("fork"))

    def map(self, jobs):
        out = list(self.pool.map(_run_timed, jobs)) if self.pool else [_run_timed(j) for j in jobs]
        for job, (_, cpu_s) in zip(jobs, out):
            w = self.work.setdefault(job[0], {"jobs": 0, "cpu_s": 0.0})
            w["jobs"] += 1
            w["cpu_s"] += cpu_s
        return [r for r, _ in out]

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
    """Steps of 1, 3, 10 µm and a full-stroke triangle (:func:`stroke_nm`, :func:`triangle_nm`) on every member:
    ``(passed, rows)``."""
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


