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
from .. import metrics
from ..control import linear
from ..control import filters
from ..plant import model
from ..runtime.offline import simulate
from . import margins as M
from .experiments import MULTISINE_HZ, run_duration, sine_config, stage_figures, steady_window

GM_MIN_DB = 6.0            #: gain margin of the linearised loop on the model
PM_MIN_DEG = 40.0          #: phase margin of the linearised loop on the model
MEMBER_GM_MIN_DB = 1.0     #: gain margin every family member keeps
MEMBER_MAX_SENSITIVITY = 4.0   #: and its peak sensitivity |1/(1+L)| (12 dB): no closed-loop pole near the unit circle
U_HF_QUIET_V = 0.01        #: the command's rms above 1 kHz on the model (100 mV at the piezo)
STEPS_NM = (1000.0, 3000.0, 10000.0)
NOTCH_DEPTH_DB = 20.0


@dataclass(frozen=True)
class Param:
    """A tuned key searched in ``[lo, hi]``, in log space."""

    key: str
    lo: float
    hi: float


def space(cfg, fixed_filters=False):
    """The searched parameters of the config's law (ε searched as the law's gain ρ2/ε, in the key's units)."""
    law = cfg.controller.law
    fn = cfg.stage.mechanics.resonance_hz
    notch = [] if fixed_filters else [Param("filters.notch_width_hz", 0.2 * fn, 2.0 * fn)]
    if law == "pi":
        return [Param("controller.pi.kp_v_per_nm", 1e-10, 1e-3), Param("controller.pi.ki_v_per_nm_s", 1e-4, 10.0)] \
            + notch
    smc = [Param("controller.time_unit_s", 2e-5, 3e-3), Param("observer.xi", 1e2, 1e10),
           Param("observer.alpha", 1e-3, 1e9), Param("gain", 1e-9, 1e-3)]
    if law == "tracking_smc":
        smc.append(Param("controller.ki_v_per_nm_s", 1e-4, 10.0))
    if law not in ("tracking_smc", "boundary_layer"):
        raise ValueError(f"controller.law {law!r} cannot be tuned: tune tracking_smc, boundary_layer or pi")
    return smc + notch


def feedforward_model(cfg):
    """The ``controller.feedforward`` keys of the model stage: gain, its hysteresis in AO volts, normalised."""
    st = cfg.stage
    h = st.piezo.hysteresis
    out = {"controller.feedforward.gain_nm_per_v": model.static_gain_nm_per_v(cfg),
           "controller.feedforward.linear_weight": 1.0, "controller.feedforward.thresholds_v": [],
           "controller.feedforward.weights": []}
    if h.model == "prandtl_ishlinskii" and h.weights:
        total = h.linear_weight + sum(h.weights)
        pairs = [(r / st.amplifier.gain, w / total) for r, w in zip(h.thresholds_v, h.weights) if w > 0]
        out.update({"controller.feedforward.linear_weight": h.linear_weight / total,
                    "controller.feedforward.thresholds_v": [r for r, _ in pairs],
                    "controller.feedforward.weights": [w for _, w in pairs]})
    return out


def preview_s(cfg, f_hz=20.0):
    """The model's and the notches' delay at low frequency: ``-φ(f) / 2πf`` of ``P(f) N(f)``."""
    P = model.linear_model(cfg).frequency_response(f_hz)
    fl = cfg.filters
    for f, d, w in zip(fl.notch_hz, fl.notch_depth_db, fl.notch_width_hz):
        P = P * filters.response(filters.notch(f, d, w, cfg.period_s), f_hz, cfg.period_s)
    return float(min(max(-np.angle(P) / (2 * np.pi * f_hz), 0.0), 0.01))


def prepared(cfg, fixed_filters=False):
    """``cfg`` with what the model fixes: notch at the resonance, the feedforward's model, the law's fixed gains.

    The PI is the paper's baseline, without feedforward; boundary_layer is eq. (27), without it too.
    """
    law = cfg.controller.law
    fn = cfg.stage.mechanics.resonance_hz
    over = {} if fixed_filters else {"filters.notch_hz": [fn], "filters.notch_depth_db": [NOTCH_DEPTH_DB],
                                     "filters.notch_width_hz": [0.5 * fn]}
    if law == "tracking_smc":
        over.update(feedforward_model(cfg))
    over["controller.feedforward.enabled"] = law == "tracking_smc"
    if law in ("tracking_smc", "boundary_layer"):
        over["controller.rho1"] = 0.0
        if law == "tracking_smc":
            over["controller.rho2"] = max(cfg.controller.rho2, 2.0)
    c = C.replace(cfg, **over)
    return C.replace(c, **{"controller.feedforward.preview_s": preview_s(c)})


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


def with_stage(cfg, member):
    """``cfg``'s controller on ``member``'s stage."""
    d = C.to_dict(cfg)
    d["stage"] = C.to_dict(member)["stage"]
    return C.from_dict(d)


# ------------------------------------------------------------------ linear screen
class LinearScreen:
    """The linear checks of a candidate against the family (plants built once)."""

    def __init__(self, cfg):
        self.members = M.family(cfg)
        self.plants = [model.linear_model(c) for _, c in self.members]
        self.f = M.frequency_grid(cfg, n=1200)
        self.P = [p.frequency_response(self.f) for p in self.plants]

    def __call__(self, cand):
        """``(admitted, info)``: margins on the model, the worst member's, and a violation measure."""
        try:
            ctrl = linear.linear_controller(cand)
        except (C.ConfigError, np.linalg.LinAlgError):
            return False, {"violation": 1e3}
        K = ctrl.frequency_response(self.f)
        info = {}
        violation = 0.0
        for i, ((name, _), plant, P) in enumerate(zip(self.members, self.plants, self.P)):
            m = M.margins(-K * P, self.f)
            rad = float(np.max(np.abs(linear.closed_loop_poles(plant, ctrl))))
            if i == 0:
                info.update(gain_margin_db=m["gain_margin_db"], phase_margin_deg=m["phase_margin_deg"],
                            crossover_hz=m["crossover_hz"], spectral_radius=rad)
                violation += max(0.0, GM_MIN_DB - m["gain_margin_db"]) + max(0.0, PM_MIN_DEG - m["phase_margin_deg"])
            s_peak = float(np.max(np.abs(1.0 / (1.0 - K * P))))
            violation += (100.0 * max(0.0, rad - 0.9999) + max(0.0, MEMBER_GM_MIN_DB - m["gain_margin_db"])
                          + max(0.0, np.log(s_peak / MEMBER_MAX_SENSITIVITY)))
            info.setdefault("member_gm_db", {})[name] = m["gain_margin_db"]
            info.setdefault("member_sensitivity_peak", {})[name] = s_peak
        S = 1.0 / (1.0 - K * self.P[0])               # sensitivity e/d on the model (L = -K P)
        info["sensitivity_50_100hz"] = float(np.max(np.abs(np.interp([50.0, 100.0], self.f, np.abs(S)))))
        info["violation"] = violation
        return violation == 0.0, info


# ------------------------------------------------------------------ nonlinear runs
def _run(job):
    """One nonlinear run of a family member: ``(kind, cfg, arg) -> judged figures`` (in a worker process)."""
    kind, cfg, arg = job
    if kind == "multisine":
        c = sine_config(cfg, MULTISINE_HZ)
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
    """``(low, high)``: the positions the stage can hold under the output limits, ``margin`` of the span inside.

    From a slow open-loop sweep of the noise-free stage, 0 V → ``u_max`` → ``u_min`` → ``u_max``: the
    hysteresis keeps a descending stage above its start, so the lowest position is the descending
    branch's at ``u_min``; the highest is ``u_max``'s, inside the sensor's range.
    """
    from .experiments import open_loop_response
    s = cfg.safety
    n = int(0.5 / cfg.period_s)
    u = np.concatenate([np.linspace(0.0, s.u_max_v, n), np.linspace(s.u_max_v, s.u_min_v, 2 * n),
                        np.linspace(s.u_min_v, s.u_max_v, 2 * n)])
    y = open_loop_response(cfg, u) * cfg.sensor.nm_per_v
    sensor = [(v - cfg.stage.sensor.offset_v) * cfg.sensor.nm_per_v for v in (s.sensor_min_v, s.sensor_max_v)]
    lo, hi = max(float(y[n:].min()), sensor[0]), min(float(y.max()), sensor[1])
    return lo + margin * (hi - lo), hi - margin * (hi - lo)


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


def score(cand, members, runner):
    """Worst multi-sine e_rms over the family (nm; inf on a trip, a limit cycle or a noisy command) and the rows."""
    rows = runner.map([("multisine", with_stage(cand, c), None) for _, c in members])
    worst = max(r["e_rms_nm"] for r in rows)
    if any(_bad(r) for r in rows) or rows[0]["u_hf_rms_v"] > U_HF_QUIET_V:
        worst = math.inf
    return worst, rows


def verify(cand, members, runner):
    """Steps of 1, 3, 10 µm and a full-stroke triangle on every member: ``(passed, rows)``."""
    jobs, names = [], []
    for name, c in members:
        mc = with_stage(cand, c)
        for a in STEPS_NM:
            jobs.append(("step", mc, a))
            names.append(f"{name}: step {a / 1000:g} µm")
        lo, hi = stroke_nm(mc)
        jobs.append(("triangle", mc, (lo, hi)))
        names.append(f"{name}: triangle {lo / 1000:.0f}-{hi / 1000:.0f} µm")
    rows = runner.map(jobs)
    for n, r in zip(names, rows):
        r["test"] = n
    return not any(r["trip"] is not None or r["limit_cycle"] for r in rows), rows


# ------------------------------------------------------------------ robustness
def robustness(cfg, workers=None):
    """The config's controller on the family of stages around its ``stage:`` (the tuning's family).

    Each row: the linearised loop's margins and stability on that stage, and the
    multi-sine run's figures (e_rms, slew-limited fraction, command above 1 kHz,
    error peak, limit cycle, trip). Runs on every core.
    """
    members = M.family(cfg)
    law = cfg.controller.law
    lin = law in ("tracking_smc", "boundary_layer", "pi")
    runner = Runner(workers)
    try:
        rows = runner.map([("multisine", with_stage(cfg, c), None) for _, c in members])
    finally:
        runner.close()
    out = []
    for (name, c), row in zip(members, rows):
        if lin:
            m = M.analyse(with_stage(cfg, c))
            row.update(gain_margin_db=m["gain_margin_db"], phase_margin_deg=m["phase_margin_deg"],
                       stable=m["stable"])
        row["member"] = name
        row["e_percent"] = metrics.e_percent(row["e_rms_nm"])
        out.append(row)
    return {"experiment": "robustness", "law": law, "rows": out,
            "worst_e_rms_nm": max(r["e_rms_nm"] for r in out),
            "limit_cycle": bool(any(r["limit_cycle"] for r in out)),
            "tripped": [r["member"] for r in out if r["trip"]], "stage": stage_figures(cfg)}


# ------------------------------------------------------------------ the search
def tune(cfg, log=print, workers=None, n_screen=128, n_score=6, maxiter=80, seed=0, fixed_filters=False, n_starts=2):
    """Tune ``cfg``'s law for its ``stage:``. Returns ``(tuned config, report dict)``.

    ``fixed_filters`` keeps the config's notch filters instead of placing one at the resonance and
    searching its width (to tune a second law on the first one's filters).

    Raises
    ------
    RuntimeError
        When no candidate passes the linear checks, or none passes verification.
    """
    t_start = time.monotonic()
    base = prepared(cfg, fixed_filters)
    params = space(base, fixed_filters)
    screen = LinearScreen(base)
    members = screen.members
    lo = np.log([p.lo for p in params])
    hi = np.log([p.hi for p in params])
    m = max(0, int(np.ceil(np.log2(n_screen))))                # Sobol' points come in powers of two
    pts = lo + qmc.Sobol(len(params), seed=seed).random_base2(m)[:n_screen] * (hi - lo)
    admitted = []
    for x in pts:
        cand = candidate(base, params, x)
        if cand is None:
            continue
        ok, info = screen(cand)
        if ok:
            admitted.append((info["sensitivity_50_100hz"], x))
    log(f"screen: {len(admitted)} of {n_screen} points pass the linear checks "
        f"(GM >= {GM_MIN_DB:g} dB, PM >= {PM_MIN_DEG:g} deg, every member stable)")
    if not admitted:
        raise RuntimeError("no candidate passes the linear margin checks on this stage: widen the search or "
                           "check the stage model")
    admitted.sort(key=lambda t: t[0])
    runner = Runner(workers)
    seen = []
    scored = {}                # the runs are seeded: a point is scored once (Nelder-Mead starts on scored points)
    try:
        def objective(x):
            key = tuple(x)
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
            v, rows = score(cand, members, runner)
            seen.append((v, tuple(x), info, rows))
            if math.isfinite(v) and v <= min(s[0] for s in seen):
                log(f"  {v:9.2f} nm worst multi-sine e_rms; GM {info['gain_margin_db']:.1f} dB, "
                    f"PM {info['phase_margin_deg']:.1f} deg, crossover {info['crossover_hz'] or 0:.0f} Hz")
            return v if math.isfinite(v) else 1e8

        for _, x in admitted[:n_score]:
            objective(x)
        starts = [s[1] for s in sorted(seen, key=lambda s: s[0])[:n_starts] if math.isfinite(s[0])]
        for i, start in enumerate(starts):       # Nelder-Mead is local: from the best few scored points
            log(f"Nelder-Mead {i + 1} of {len(starts)}")
            optimize.minimize(objective, np.array(start), method="Nelder-Mead",
                              options=dict(maxiter=maxiter, xatol=0.02, fatol=0.1))
        for v, x, info, rows in sorted(seen, key=lambda s: s[0]):
            if not math.isfinite(v):
                break
            cand = candidate(base, params, np.array(x))
            passed, vrows = verify(cand, members, runner)
            bad = [r for r in vrows if r["trip"] is not None or r["limit_cycle"]]
            log(f"verify {v:.2f} nm: " + ("passed steps and full-stroke triangle" if passed else
                "failed " + "; ".join(f"{r['test']} ({r['trip'] or 'limit cycle'}, oscillation "
                                      f"{r['oscillation_nm']:.1f} nm at {r['oscillation_hz']:.0f} Hz, slew "
                                      f"{100 * r['slew_limited_fraction']:.1f} %)" for r in bad[:4])))
            if passed:
                report = _report(cand, params, info, rows, vrows, members, time.monotonic() - t_start)
                return cand, report
        raise RuntimeError("no candidate passed the steps and the full-stroke triangle on the whole family")
    finally:
        runner.close()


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
                       for k in ("gain_nm_per_v", "preview_s", "linear_weight", "thresholds_v", "weights")})
    if cand.controller.law in ("tracking_smc", "boundary_layer"):
        values.update({"controller.rho1": cand.controller.rho1, "controller.rho2": cand.controller.rho2})
    for k in ("notch_hz", "notch_depth_db", "notch_width_hz"):
        values[f"filters.{k}"] = list(getattr(cand.filters, k))
    return {"law": cand.controller.law, "wall_s": round(wall_s, 1), "workers": os.cpu_count(),
            "gain_margin_db": info["gain_margin_db"], "phase_margin_deg": info["phase_margin_deg"],
            "crossover_hz": info["crossover_hz"], "member_gain_margin_db": info["member_gm_db"],
            "measured_margins": M.measured_margins(cand),
            "family_worst_e_rms_nm": worst["e_rms_nm"],
            "family": [dict(member=n, **r) for (n, _), r in zip(members, rows)],
            "verification": vrows, "values": values}
