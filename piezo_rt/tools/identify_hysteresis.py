"""The hysteresis fits of ``piezo-rt identify`` (docs/identify.md): Prandtl-Ishlinskii by NNLS, Bouc-Wen, and
the loops' figures."""

from __future__ import annotations

import numpy as np
from scipy import optimize

from ..hysteresis import bouc_wen_into, plays_into
from . import identify_creep as cr
from . import identify_stats as st

PLAY_OPERATORS = 16             #: thresholds of the Prandtl-Ishlinskii grid (plus the linear operator)
FIT_EVERY = 4                   #: the hysteresis fits' residuals on every 4th sample (the triangles are slow)
GRID_SHIFTS = (0.25, 0.5, 0.75)  #: the threshold grid's shifts (fractions of its log step) the gain is refitted on


def piezo_volts(cfg, u_v, delay_samples):
    """The piezo voltage the command ``u_v`` makes: ``amplifier.gain x u``, delayed by ``delay_samples``."""
    k = np.arange(len(u_v), dtype=float)
    return cfg.stage.amplifier.gain * np.interp(k - delay_samples, k, u_v, left=0.0)


def threshold_grid(v_minor_span, v_large_span, n=PLAY_OPERATORS):
    """The Prandtl-Ishlinskii thresholds tried (piezo V): log-spaced from a twentieth of the minor loop's span to
    the large loop's half span, and one beyond (its operator only moves on the virgin rise)."""
    lo = max(v_minor_span / 20.0, 1e-3)
    hi = max(0.5 * v_large_span, 2 * lo)
    return np.concatenate([np.geomspace(lo, hi, n - 1), [1.5 * hi]])


def _wrms(weights, r):
    return float(np.sqrt(np.sum(weights * r * r) / np.sum(weights)))


def fit_prandtl_ishlinskii(cfg, v, y_nm, weights, creep, thresholds, every=FIT_EVERY):
    """Prandtl-Ishlinskii weights by non-negative least squares: ``y = Σ θ_i (1 + γ S)[play_{r_i}(v)]``
    (``r_0 = 0``: the linear operator; ``S`` the creep lags of ``creep``), on every ``every``-th sample.
    1-σ of ``Σ θ`` and of the linear weight from the residuals (``s² (AᵀA)⁻¹`` on the operators kept, x the
    residual's correlation time: :func:`~piezo_rt.tools.identify_stats.covariance`).

    Returns
    -------
    dict
        ``nm_per_v`` (``Σ θ``: the slope with every operator moving, nm per piezo V), ``linear_weight`` and
        ``weights`` (``θ / Σ θ``), ``thresholds_v``, ``fit_nm`` (the model's output), ``residual_rms_nm``
        (weighted as the fit), ``sigma``.
    """
    r = np.concatenate([[0.0], thresholds])
    P = np.zeros((len(v), len(r)))
    plays_into(np.ascontiguousarray(v), r, P)
    Q = np.column_stack([cr.with_creep(creep, cfg.period_s, P[:, j]) for j in range(len(r))])
    sw = np.sqrt(weights[::every])
    scale = np.max(np.abs(Q), axis=0) + 1e-300
    A = (Q[::every] / scale) * sw[:, None]
    theta, _ = optimize.nnls(A, y_nm[::every] * sw, maxiter=50 * len(r))
    theta = theta / scale
    fit = np.sum(Q * theta, axis=1)
    total = float(np.sum(theta))
    keep = theta[1:] > 1e-9 * total
    active = np.concatenate([[True], keep])
    cov = st.covariance((Q[::every] * sw[:, None])[:, active], (y_nm[::every] - fit[::every]) * sw)
    ones = np.ones(int(np.count_nonzero(active)))
    g = -theta[0] / total ** 2 * ones                    # d(θ_0 / Σθ)/dθ
    g[0] += 1.0 / total
    sigma = {"nm_per_v": float(np.sqrt(max(ones @ cov @ ones, 0.0))),
             "linear_weight": float(np.sqrt(max(g @ cov @ g, 0.0)))}
    return {"model": "prandtl_ishlinskii", "nm_per_v": total, "linear_weight": float(theta[0] / total),
            "thresholds_v": [float(x) for x in thresholds[keep]],
            "weights": [float(x) for x in theta[1:][keep] / total], "fit_nm": fit,
            "residual_rms_nm": _wrms(weights, y_nm - fit), "sigma": sigma}


def with_systematic(cfg, v, y_nm, weights, creep, thresholds, pi, every=FIT_EVERY):
    """``pi`` (:func:`fit_prandtl_ishlinskii`'s result) with the systematic part of ``Σ θ``'s 1-σ added, from
    refits of the same data (docs/identify.md, "the static gain's σ").

    Two terms, each from NNLS refits: the threshold grid's (the grid shifted by :data:`GRID_SHIFTS` of its log
    step but its last, the operator beyond the large loop, kept where it is, and a threshold shifted past it
    dropped; ``Σ θ`` over the four grids, their sample standard deviation) and the creep model's (each of γ and the
    ``τ_j`` moved by its 1-σ, the changes of ``Σ θ`` in quadrature). Both in quadrature with the statistical σ.

    Returns
    -------
    dict
        ``pi`` with ``sigma["nm_per_v"]`` the combined σ and ``systematic``: ``statistical_nm_per_v``,
        ``grid_nm_per_v``, ``creep_nm_per_v``, ``grid_values_nm_per_v`` (the unshifted grid first).
    """
    def total(c, r):
        return fit_prandtl_ishlinskii(cfg, v, y_nm, weights, c, r, every)["nm_per_v"]

    step = np.log(thresholds[1] / thresholds[0])
    shifted = [thresholds[:-1] * np.exp(f * step) for f in GRID_SHIFTS]       # the last kept: the virgin rise's
    grid = [pi["nm_per_v"]] + [total(creep, np.concatenate([r[r < thresholds[-1]], thresholds[-1:]]))
                               for r in shifted]
    s_grid = float(np.std(grid, ddof=1))
    sc, moved = creep["sigma"], []
    if creep["gamma"] > 0:
        moved.append({**creep, "gamma": creep["gamma"] + sc["gamma"]})
        for j, s in enumerate(sc["time_constants_s"]):
            taus = list(creep["time_constants_s"])
            taus[j] += s
            moved.append({**creep, "time_constants_s": taus})
    s_creep = float(np.sqrt(sum((total(c, thresholds) - pi["nm_per_v"]) ** 2 for c in moved)))
    s_stat = pi["sigma"]["nm_per_v"]
    sigma = {**pi["sigma"], "nm_per_v": float(np.sqrt(s_stat ** 2 + s_grid ** 2 + s_creep ** 2))}
    return {**pi, "sigma": sigma, "systematic": {
        "statistical_nm_per_v": s_stat, "grid_nm_per_v": s_grid, "creep_nm_per_v": s_creep,
        "grid_values_nm_per_v": [float(x) for x in grid]}}


def fit_bouc_wen(cfg, v, y_nm, weights, creep, every=FIT_EVERY):
    """Bouc-Wen (n = 1): ``y = c (1 + γ S)[v - h/d_p]``. The output depends on A and d_p only through
    ``A/d_p`` (h scales with A), so the model is written with ``d_p = 1`` and ``A = A/d_p``: every parameter of
    it is measured. ``c`` (nm per piezo V) by linear least squares inside, ``A/d_p``, B and Γ by bounded
    nonlinear least squares from the best two points of a grid (the model runs on every sample, the residual on
    every ``every``-th); 1-σ from the Jacobian and the residuals.

    Returns
    -------
    dict
        ``nm_per_v`` (c), ``bw_a`` (``A/d_p``), ``bw_b``, ``bw_gamma``, ``bw_dp`` (1), ``fit_nm``,
        ``residual_rms_nm``, ``sigma``.
    """
    v = np.ascontiguousarray(v, dtype=float)
    gamma = creep["gamma"]
    taus = np.asarray(creep["time_constants_s"], dtype=float)
    decays = np.exp(-cfg.period_s / taus) if gamma > 0 else np.zeros(0)
    w = weights[::every]
    yd = y_nm[::every]
    x = np.zeros(len(v))
    lags = np.zeros(len(v))

    def shape(p):
        """``(1 + γ S)[v - h']``: Bouc-Wen, then the creep lags ``S``."""
        bouc_wen_into(v, float(p[0]), float(p[1]), float(p[2]), x)
        cr.lag_sum(x, decays, lags)
        return x + gamma * lags

    def scaled(p):
        s = shape(p)[::every]
        return float(np.sum(w * s * yd) / np.sum(w * s * s)) * s

    def res(p):
        return np.sqrt(w) * (scaled(p) - yd)

    lo, hi = np.array([0.0, 0.0, -1.0]), np.array([0.99, 1.0, 1.0])
    grid = [(a, b, g * b) for a in (0.1, 0.25, 0.4, 0.55, 0.7) for b in (0.001, 0.003, 0.01, 0.03, 0.1)
            for g in (-0.8, 0.0, 0.8)]
    ranked = sorted(grid, key=lambda p: float(np.sum(res(p) ** 2)))
    best = None
    for p0 in ranked[:2]:
        r = optimize.least_squares(res, p0, bounds=(lo, hi), method="trf", x_scale=[0.1, 0.01, 0.01],
                                   max_nfev=100)
        if best is None or r.cost < best.cost:
            best = r
    a, b, g = best.x
    s = shape(best.x).copy()
    c = float(np.sum(weights * s * y_nm) / np.sum(weights * s * s))
    fit = c * s
    # 1-σ of (c, A/d_p, B, Γ): the Jacobian of the weighted residual in all four, s² from the residual
    sd = s[::every]
    J = np.column_stack([np.sqrt(w) * sd, best.jac])
    var = np.diag(st.covariance(J, best.fun))
    sig = dict(zip(("nm_per_v", "bw_a", "bw_b", "bw_gamma"), map(float, np.sqrt(np.maximum(var, 0.0)))))
    return {"model": "bouc_wen", "nm_per_v": c, "bw_a": float(a), "bw_b": float(b), "bw_gamma": float(g),
            "bw_dp": 1.0, "fit_nm": fit, "residual_rms_nm": _wrms(weights, y_nm - fit), "sigma": sig}


def loop_branches(u_v, y_nm, first, n, bins=200):
    """One triangle period ``[first, first + n)`` (down, then up) as two branches binned on the input.

    Returns ``(grid_v, down_nm, up_nm)``: bin centres over the period's input span and the mean output of
    each branch in each bin (the noise averages out; NaN where a branch has no sample).
    """
    u = np.asarray(u_v[first:first + n])
    y = np.asarray(y_nm[first:first + n], dtype=float)
    half = n // 2
    lo, hi = float(np.min(u)), float(np.max(u))
    edges = np.linspace(lo, hi, bins + 1)
    grid = 0.5 * (edges[1:] + edges[:-1])
    out = []
    for seg in (slice(0, half), slice(half, n)):
        idx = np.clip(np.searchsorted(edges, u[seg], side="right") - 1, 0, bins - 1)
        s = np.bincount(idx, weights=y[seg], minlength=bins)
        c = np.bincount(idx, minlength=bins)
        out.append(np.where(c > 0, s / np.maximum(c, 1), np.nan))
    return grid, out[0], out[1]


def hysteresis_width_percent(grid_v, down_nm, up_nm):
    """The loop's largest vertical width over 2-98 % of its input span / its output span, in %
    (:func:`piezo_rt.tools.experiments.hysteresis_percent`'s figure)."""
    lo, hi = grid_v[0], grid_v[-1]
    inner = (grid_v >= lo + 0.02 * (hi - lo)) & (grid_v <= hi - 0.02 * (hi - lo))
    ok = np.isfinite(down_nm) & np.isfinite(up_nm)
    width = float(np.max(np.abs(down_nm - up_nm)[inner & ok]))
    both = np.concatenate([down_nm[ok], up_nm[ok]])
    return 100.0 * width / float(np.max(both) - np.min(both))


def loop_figures(u_al, y, first, n):
    grid, down, up = loop_branches(u_al, y, first, n)
    return {"grid_v": grid, "down_nm": down, "up_nm": up,
            "hysteresis_percent": hysteresis_width_percent(grid, down, up),
            "span_nm": float(np.nanmax(np.concatenate([down, up])) - np.nanmin(np.concatenate([down, up])))}
