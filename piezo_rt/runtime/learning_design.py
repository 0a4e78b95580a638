"""The learned feedforward's design (outside the loop): its harmonics, its filters, and the proof that it converges.

Iterative learning control on one period of the reference. The correction
``c`` (V) is a table over the reference's phase, held as the period's
harmonics ``C_m`` (:mod:`piezo_rt.control.learning`), added to the
**command** after the notch filters. From there to the error the loop
responds with ``G = P S = P / (1 + L)`` (``L = -K P``, the loop of
:mod:`piezo_rt.tools.margins`): ``e_j = G c_j + d`` with ``d`` the error
without learning. Once per period every harmonic ``f_m = m / period``
becomes::

    C_{j+1,m} = Q_m (C_{j,m} - α E_{j,m} / G_model(f_m))      (L = α G_model⁻¹)

``Q_m = 1 / sqrt(1 + (f_m / f_c)^(2·Q_ORDER))`` is real: a zero-phase
low-pass, exactly, on the harmonics; the inverse's phase lead previews the
loop's delay. The learning converges on a stage with response ``G`` iff
``ρ = max_m |Q_m (1 - α G(f_m) / G_model(f_m))| < 1``: the operator is
diagonal in the harmonics, so this is the condition itself, not a bound.
:func:`check` refuses ``ρ > 1 - MIN_MARGIN`` naming the margin it has.

The harmonics learned are the multiples of each line of the reference (a
sine's, a multi-sine's, a triangle's frequency; every multiple of ``1 /
period`` for a trajectory) up to where ``Q`` falls below :data:`Q_MIN`,
the lower orders first (every line, then every second harmonic, ...), at most
:data:`MAX_HARMONICS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..control import controller as ctl
from ..control import reference as ref
from ..errors import ConfigError, RequestError
from ..plant import model
from ..control import learning as lk
from ..control.layout import (MAX_HARMONICS, MAX_TABLE, OD_L_BOUND_V, OD_L_DX, OD_L_H, OD_L_HARM, OD_L_JOB_K,
                              OD_L_BLOCK, OD_L_LOGM, OD_L_M, OD_L_NH, OD_L_ON, OD_L_PERIODS, OD_L_Q, OD_L_REV, OD_L_RP,
                              OD_L_T0_S, OD_L_T1_S, OD_L_TW, OD_LP, OD_LP_PENDING, OD_SIZE)

assert OD_L_HARM - OD_L_RP >= ref.RP_SIZE
#: the learning is refused when ρ = max |Q (1 - L G)| exceeds 1 - MIN_MARGIN on the model
MIN_MARGIN = 0.1
#: order of the Q filter's zero-phase Butterworth magnitude
Q_ORDER = 4
#: harmonics where Q is below this are not learned
Q_MIN = 0.02
#: points of the played table per cycle of its highest harmonic, at least (linear interpolation between them)
POINTS_PER_CYCLE = 3
#: the update's job ends within this fraction of the period it runs in
JOB_FRACTION = 0.75


@dataclass(frozen=True)
class LearningDesign:
    """One period's harmonics and filters.

    Attributes
    ----------
    period_s : float
        The reference's period.
    harmonics : ndarray of int
        The harmonic numbers learned (``f = m / period``).
    f_hz, q_m, h_m : ndarray
        Their frequencies, the Q filter's gains and the learning filter's ``-α Q / G_model``.
    bound_v : float
        The table's bound, V.
    """

    period_s: float
    harmonics: np.ndarray
    f_hz: np.ndarray
    q_m: np.ndarray
    h_m: np.ndarray
    bound_v: float


def error_response(cfg, f_hz, plant=None, ctrl=None):
    """``G = P S``: the error's response to a command correction at ``f_hz`` (nm/V), on the model of ``cfg``."""
    from ..control import linear
    plant = plant or model.linear_model(cfg)
    ctrl = ctrl or linear.linear_controller(cfg)
    P = plant.frequency_response(f_hz)
    loop = -ctrl.frequency_response(f_hz) * P
    return P / (1.0 + loop)


def q_filter(f_hz, cutoff_hz):
    """The Q filter's zero-phase gain at ``f_hz``."""
    return 1.0 / np.sqrt(1.0 + (np.asarray(f_hz) / cutoff_hz) ** (2 * Q_ORDER))


def learning_harmonics(cfg, cutoff_hz, period_s=None):
    """``(period_s, harmonics)`` of the reference of ``cfg``, or a reason (str) why it cannot learn.

    ``period_s`` gives the period instead of :func:`piezo_rt.control.reference.period_s` (a trajectory uploaded at
    run time has no file to read: its length over its rate).
    """
    r = cfg.reference
    if r.kind in ("step", "move"):
        return f"a {r.kind} is not periodic"
    try:
        period = ref.period_s(r) if period_s is None else period_s
    except ConfigError as exc:
        return str(exc)
    if not period or not math.isfinite(period):
        return "the reference has no period"
    f_edge = cutoff_hz * (Q_MIN ** -2 - 1.0) ** (1.0 / (2 * Q_ORDER))      # where Q = Q_MIN
    f_edge = min(f_edge, 0.5 / cfg.period_s)
    lines = ([1] if r.kind in ("file", "raster")
             else sorted({max(1, int(round(f * period))) for f in r.freqs_hz if f > 0}))
    cand = sorted((k, k * m) for m in lines for k in range(1, int(f_edge * period / m) + 1))   # by order, then f
    m_cap = max_points(period, cfg.period_s)
    harm = []
    for _, m in cand:
        if POINTS_PER_CYCLE * m >= m_cap:           # the played table resolves it
            continue
        if m not in harm and len(harm) < MAX_HARMONICS:
            harm.append(m)
    if not harm:
        return f"its lines lie above the Q filter's band ({f_edge:g} Hz)"
    return period, np.asarray(sorted(harm), dtype=int)


def design(cfg, gain=None, cutoff_hz=None, period_s=None):
    """The :class:`LearningDesign` of ``cfg`` (``controller.learning``; ``gain``/``cutoff_hz`` override it;
    ``period_s`` the reference's period, as in :func:`learning_harmonics`).

    Raises
    ------
    ConfigError
        Naming ``controller.learning.enabled`` when the reference cannot learn.
    """
    lc = cfg.controller.learning
    alpha = lc.gain if gain is None else gain
    fc = lc.cutoff_hz if cutoff_hz is None else cutoff_hz
    per = learning_harmonics(cfg, fc, period_s)
    if isinstance(per, str):
        raise ConfigError(f"controller.learning.enabled: true is not allowed for this reference: {per}")
    period, harm = per
    f = harm / period
    q = q_filter(f, fc)
    h = -alpha * q / error_response(cfg, f)
    bound = lc.bound_fraction * (cfg.safety.u_max_v - cfg.safety.u_min_v)
    return LearningDesign(period_s=period, harmonics=harm, f_hz=f, q_m=q, h_m=h, bound_v=bound)


def convergence(cfg, d, stage_cfg=None):
    """``(ρ, f_hz)``: the largest ``|Q + H G|`` over the harmonics and where, ``G`` of ``stage_cfg`` (default ``cfg``).

    ``stage_cfg`` is the stage the learning runs on (a member of the tuning's family), with the controller of ``cfg``.
    """
    G = error_response(cfg, d.f_hz, plant=model.linear_model(stage_cfg or cfg))
    rho = np.abs(d.q_m + d.h_m * G)
    i = int(np.argmax(rho))
    return float(rho[i]), float(d.f_hz[i])


def check(cfg, family=(), gain=None, cutoff_hz=None, key="controller.learning.gain", period_s=None):
    """Refuse learning that does not converge on the model with :data:`MIN_MARGIN`; report the family.

    Parameters
    ----------
    family : sequence of (name, Config)
        The stages it should also converge on (:func:`piezo_rt.tools.margins.family`).

    Returns
    -------
    dict
        ``rho``, ``margin`` and where on the model, ``period_s``, ``harmonics``, and ``family``: per member
        ``rho``, ``margin``, ``admitted``. None when learning is off.

    Raises
    ------
    ConfigError
        Naming ``key`` with the margin it has, when the model's ρ exceeds ``1 - MIN_MARGIN``.
    """
    lc = cfg.controller.learning
    if not lc.enabled:
        return None
    d = design(cfg, gain, cutoff_hz, period_s)
    rho, f_at = convergence(cfg, d)
    if not rho <= 1.0 - MIN_MARGIN:         # (a NaN is refused too)
        raise ConfigError(f"{key}: gain {lc.gain if gain is None else gain:g} with cutoff_hz "
                          f"{lc.cutoff_hz if cutoff_hz is None else cutoff_hz:g} is not allowed: the learning's "
                          f"|Q(1 - L G)| reaches {rho:.3f} at {f_at:g} Hz on the model (margin {1 - rho:+.3f}, "
                          f"at least {MIN_MARGIN:g} needed): lower the gain or the cutoff")
    fam = []
    for name, member in family:
        r, fr = convergence(cfg, d, member)
        fam.append({"name": name, "rho": round(r, 4), "margin": round(1.0 - r, 4), "at_hz": round(fr, 2),
                    "admitted": bool(r <= 1.0 - MIN_MARGIN)})
    return {"rho": round(rho, 4), "margin": round(1.0 - rho, 4), "at_hz": round(f_at, 2), "period_s": d.period_s,
            "harmonics": len(d.harmonics), "family": fam}


def check_running(cfg, new_cfg, key, period_s=None):
    """Refuse a controller change (``new_cfg``) under which the running learning (designed for ``cfg``) diverges.

    The filters stay those of ``cfg`` (a controller change keeps the learning's block); ``ρ`` is theirs on the model
    with the new controller. ``period_s``: the running reference's period (:func:`learning_harmonics`). Returns ``ρ``.

    Raises
    ------
    ConfigError
        Naming ``key`` with the margin it would leave.
    """
    if not cfg.controller.learning.enabled or isinstance(
            learning_harmonics(cfg, cfg.controller.learning.cutoff_hz, period_s), str):
        return None
    rho, f_at = convergence(new_cfg, design(cfg, period_s=period_s))
    if not rho <= 1.0 - MIN_MARGIN:
        raise ConfigError(f"{key}: this change is not allowed while learning: the learning's |Q(1 - L G)| would "
                          f"reach {rho:.3f} at {f_at:g} Hz on the model (margin {1 - rho:+.3f}, at least "
                          f"{MIN_MARGIN:g} needed)")
    return rho


def max_points(period_s, sample_period_s):
    """The most points a period's table may have: a power of two, at most the period's samples (every point is
    binned some error) and ``MAX_TABLE``."""
    m = 16
    while 2 * m <= min(MAX_TABLE, period_s / sample_period_s):
        m *= 2
    return m


def table_points(harmonics):
    """``(M, log2 M)``: the played table's points, a power of two, :data:`POINTS_PER_CYCLE` per cycle of the
    highest harmonic at least (and at least 16)."""
    m = 16
    while m < POINTS_PER_CYCLE * int(max(harmonics)) + 1:
        m *= 2
    return m, int(round(math.log2(m)))


def periodic_part_s(rcfg):
    """``(t0, t1)``: when the reference is periodic (s from its start): a raster's lines, after its run-in and
    before its run-out (``t1`` inf when continuous); every other periodic reference always (0, inf)."""
    if rcfg.kind != "raster":
        return 0.0, math.inf
    p = 1.0 / rcfg.freqs_hz[0]
    u = rcfg.raster_usable * p
    h = 0.5 * (p - u)
    lines = rcfg.raster_lines
    return h, (math.inf if lines == 0 else h + (lines - 1) * p + u)


def design_vector(cfg, observer_design=None):
    """:func:`piezo_rt.control.controller.design_vector` of ``cfg`` with its learning block (:func:`pack`): the
    design vector every run of the loop uses (the simulated runs, the daemon)."""
    return pack(cfg, ctl.design_vector(cfg, observer_design))


def pack(cfg, od, rp=None, period_s=None):
    """Write the learning block of ``od`` (``OD_L_*``) for ``cfg``: off unless enabled on a periodic reference.

    ``rp``: the reference's parameters as the loop gets them (default those of ``cfg`` at start); ``period_s`` as
    in :func:`learning_harmonics`.
    """
    od[OD_L_ON] = 0.0
    lc = cfg.controller.learning
    if not lc.enabled or cfg.controller.law == "open_loop":
        return od
    check(cfg, period_s=period_s)       # a learning that does not converge on the model never runs
    d = design(cfg, period_s=period_s)
    nh = len(d.harmonics)
    dx = cfg.period_s / d.period_s
    od[OD_L_NH] = nh
    od[OD_L_DX] = dx
    od[OD_L_BOUND_V] = d.bound_v
    od[OD_L_PERIODS] = lc.periods
    od[OD_L_HARM:OD_L_HARM + nh] = d.harmonics
    m, logm = table_points(d.harmonics)
    od[OD_L_M], od[OD_L_LOGM] = m, logm
    od[OD_L_JOB_K] = max(1, math.ceil(lk.job_items(m, nh) / (JOB_FRACTION * d.period_s / cfg.period_s)))
    od[OD_L_T0_S], od[OD_L_T1_S] = periodic_part_s(cfg.reference)
    tw = np.exp(-2j * np.pi * np.arange(m // 2) / m)
    od[OD_L_TW:OD_L_TW + m:2], od[OD_L_TW + 1:OD_L_TW + m:2] = tw.real, tw.imag
    od[OD_L_REV:OD_L_REV + m] = [int(format(i, f"0{logm}b")[::-1], 2) for i in range(m)]
    od[OD_L_Q:OD_L_Q + nh] = d.q_m
    od[OD_L_H:OD_L_H + 2 * nh:2], od[OD_L_H + 1:OD_L_H + 2 * nh:2] = d.h_m.real, d.h_m.imag
    if rp is None:
        rp = ref.params(cfg.reference, cfg.period_s)
    od[OD_L_RP:OD_L_RP + ref.RP_SIZE] = rp
    od[OD_L_ON] = 1.0
    return od


def run_time_block(cfg, rp, period_s=None, key="reference.kind"):
    """The learning block for a reference set at run time (``cfg`` with it, ``rp`` as the loop gets it).

    Returns
    -------
    (ndarray, str or None)
        The block (``od[OD_L_ON : OD_L_END]``, for :func:`hand_over`) and, when it is off, why: a reference that is
        not periodic (a step, a move) or cannot learn (:func:`learning_harmonics`) runs without learning. None
        when ``controller.learning`` is off: nothing to hand over.

    Raises
    ------
    ConfigError
        Naming ``key`` with the margin, when the learning would not converge on the model (:func:`check`): the
        running reference and its learning are kept.
    """
    lc = cfg.controller.learning
    if not lc.enabled or cfg.controller.law == "open_loop":
        return None, None
    scratch = np.zeros(OD_SIZE)
    per = learning_harmonics(cfg, lc.cutoff_hz, period_s)
    if isinstance(per, str):
        return scratch[OD_L_ON:OD_L_ON + OD_L_BLOCK], per
    try:
        pack(cfg, scratch, rp=rp, period_s=period_s)
    except ConfigError as exc:
        raise ConfigError(f"{key}: this reference is not allowed while learning: "
                          f"{str(exc).split(' is not allowed: ', 1)[-1]}; the running reference is kept") from None
    return scratch[OD_L_ON:OD_L_ON + OD_L_BLOCK], None


def for_set(new, new_rp, rp, n, ref_key):
    """The daemon's ``set``: ``(block, off, period_s)`` for the reference of ``new`` (:func:`run_time_block`), the
    period it was designed for (a trajectory's ``n`` samples over its rate; None: the config's), or ``(None, None,
    None)`` when the reference does not change (no ``reference.*`` key ``ref_key`` and the generation of
    ``new_rp`` that of the running ``rp``) or learning is off.

    Raises
    ------
    RequestError
        Naming the key with the margin, when the learning would not converge: nothing is changed.
    """
    if ref_key is None and new_rp[ref.RP_GENERATION] == rp[ref.RP_GENERATION]:
        return None, None, None
    period = n / new.reference.file_rate_hz if new.reference.kind == "file" else None
    key = ref_key or "reference.kind"
    try:
        block, off = run_time_block(new, new_rp, period, key)
    except ConfigError as exc:
        raise RequestError(str(exc), key=key,
                           allowed=f"a learning with |Q(1 - L G)| <= {1.0 - MIN_MARGIN:g} on the model") from None
    return block, off, period


def hand_over(od, block):
    """Write ``block`` (:func:`run_time_block`) as ``od``'s pending learning block; the loop takes it with the next
    parameters (publish them after this: ``ctl[C_PARAM_SEQ]``), between two samples
    (:func:`piezo_rt.control.learning.learning_apply`)."""
    od[OD_LP:OD_LP + OD_L_BLOCK] = block
    od[OD_LP_PENDING] = 1.0
