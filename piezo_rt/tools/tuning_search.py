"""The tuner's search: structures in turn, Sobol points screened, the best scored, Nelder-Mead, verified.

``piezo-rt tune`` (``docs/tuning.md`` §5) puts the pieces of :mod:`piezo_rt.tools.tuning` together:

- a candidate's score is the worst objective e_rms over the family; its members run a core's worth at
  a time, the incumbent's worst members first, and a candidate stops running as soon as the worst of
  its members so far shows it cannot change what the search does (:class:`Scores`); every candidate
  reported, verified or started from has run on every member;
- each candidate runs once: points are snapped to a grid of :data:`GRID` in log space (0.1 %) and
  their runs kept;
- Nelder-Mead (:func:`nelder_mead`) ends on a stated criterion, reported: the simplex small
  (``simplex``), the best no longer improving (``stall``), or its evaluation limit (not converged);
  the budget (``--budget-s``) stops everything with the best verified candidate.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import qmc

from ..errors import BudgetSpent, PiezoRtError, TuneFailed
from ..runtime.offline import simulate
from . import margins as M
from . import tuning as T
from .experiments import open_loop_response

DEFAULT_BUDGET_S = 600.0   #: ``--budget-s``: the search stops here with the best verified candidate
#: Nelder-Mead's convergence: the simplex within this in log space (10 %) and its scores within this
#: fraction of the best scored before it ...
NM_XATOL = 0.1
NM_FATOL = 0.005
#: ... or the best improved by less than STALL_REL (1 %) over the last STALL_ITERS_PER_PARAM x n iterations
#: (n the parameters searched): the objective's differences below that are not worth the runs
STALL_REL = 0.01
STALL_ITERS_PER_PARAM = 2
#: Nelder-Mead's iterations per start (evaluations: twice that): the limit is no end but a guard (not converged).
#: 80 stopped the 1100 Hz x1.3 stage's second start at 25.4 nm (from 59) while it still improved by more than the
#: stall criterion's 1 %, and 120 stopped the unseen corner soft-light-slow still improving (18.7 -> 16.9 nm over its
#: last 20 evaluations); a start that stalls earlier takes the same path either way
MAX_ITERATIONS = 200
NM_RESTART_WITHIN = 1.5     #: a further start only from a point within this factor of the best found
MAX_VERIFY_PER_STRUCTURE = 4   #: candidates verified per structure before it falls back to the next
VERIFY_BATCHES = 4         #: the verification's runs, in family-sized batches (for the estimate of the time left)
GRID = 1e-3                #: candidates are snapped to this grid in log space (0.1 %): each runs once
INVALID, REFUSED, DIVERGED = 1e12, 1e9, 1e8   #: the search's values for no config, refused by the screen, inf


# ------------------------------------------------------------------ Nelder-Mead
def nelder_mead(f, x0, maxiter=80, maxfev=160, xatol=NM_XATOL, fatol=0.0, stall_iters=None, stall_rel=STALL_REL,
                snap=None):
    """Minimise ``f(x, bound)`` from ``x0``: scipy's Nelder-Mead (coefficients 1, 2, 0.5, 0.5 and first
    simplex: 5 % of each coordinate), with bounded evaluations and a stated end.

    ``f(x, bound)`` must return ``f(x)`` exactly when ``f(x) <= bound``, and may return any value
    above ``bound`` otherwise (a lower bound, when that is cheaper to find); every bound passed is
    the value the step compares with, so the path is the one exact evaluations would take and only
    exact values enter the simplex. ``snap`` (default: none) maps every point before it is evaluated.

    Returns ``{"x", "f", "ended_by", "iterations", "calls"}``; ``ended_by``: ``"simplex"`` (every
    vertex within ``xatol`` of the best in every coordinate and its value within ``fatol``),
    ``"stall"`` (the best improved by less than ``stall_rel`` of itself over the last ``stall_iters``
    iterations, default :data:`STALL_ITERS_PER_PARAM` per parameter) or ``"evaluation limit"``
    (``maxiter`` iterations or ``maxfev`` calls: not converged).
    """
    snap = snap or (lambda x: x)
    x0 = np.asarray(x0, float)
    n = x0.size
    stall_iters = stall_iters or STALL_ITERS_PER_PARAM * n
    calls = [0]

    def ev(x, bound=math.inf):
        calls[0] += 1
        return float(f(x, bound))

    sim = [snap(x0.copy())]
    for k in range(n):
        y = x0.copy()
        y[k] = 1.05 * y[k] if y[k] != 0 else 0.00025
        sim.append(snap(y))
    fs = [ev(x) for x in sim]
    best = [min(fs)]
    it, ended = 0, None
    while True:
        order = np.argsort(fs, kind="stable")
        sim, fs = [sim[i] for i in order], [fs[i] for i in order]
        if (max(float(np.max(np.abs(s - sim[0]))) for s in sim[1:]) <= xatol
                and max(abs(v - fs[0]) for v in fs[1:]) <= fatol):
            ended = "simplex"
        elif it >= stall_iters and best[-1 - stall_iters] - fs[0] < stall_rel * abs(best[-1 - stall_iters]):
            ended = "stall"
        elif it >= maxiter or calls[0] >= maxfev:
            ended = "evaluation limit"
        if ended:
            break
        xbar = np.mean(sim[:-1], axis=0)
        xr = snap((1 + 1.0) * xbar - 1.0 * sim[-1])
        fr = ev(xr, fs[-1])
        if fr < fs[0]:
            xe = snap((1 + 2.0) * xbar - 2.0 * sim[-1])
            fe = ev(xe, fr)
            sim[-1], fs[-1] = (xe, fe) if fe < fr else (xr, fr)
        elif fr < fs[-2]:
            sim[-1], fs[-1] = xr, fr
        else:
            if fr < fs[-1]:          # outside contraction
                xc = snap((1 + 0.5) * xbar - 0.5 * sim[-1])
                fc = ev(xc, fr)
                keep = fc <= fr
            else:                    # inside contraction
                xc = snap(0.5 * xbar + 0.5 * sim[-1])
                fc = ev(xc, fs[-1])
                keep = fc < fs[-1]
            if keep:
                sim[-1], fs[-1] = xc, fc
            else:                    # shrink towards the best
                for j in range(1, n + 1):
                    sim[j] = snap(sim[0] + 0.5 * (sim[j] - sim[0]))
                    fs[j] = ev(sim[j])
        it += 1
        best.append(min(fs))
    return {"x": sim[0], "f": fs[0], "ended_by": ended, "iterations": it, "calls": calls[0]}


# ------------------------------------------------------------------ the objective, by point
@dataclass
class Point:
    """One candidate's objective runs: ``rows`` by member index; ``value`` the worst so far (a lower bound
    of its score until ``complete``); ``inf`` once a run trips, limit-cycles or the command is noisy."""

    x: tuple
    cand: object
    info: dict
    rows: dict = field(default_factory=dict)
    value: float = -math.inf
    complete: bool = False


def snap(x):
    """``x`` on the grid of :data:`GRID` in log space."""
    return np.round(np.asarray(x, float) / GRID) * GRID


def key(x):
    """The cache's key of ``x``: its grid point (integers)."""
    return tuple(int(v) for v in np.round(np.asarray(x, float) / GRID))


class Scores:
    """The objective of one structure's candidates (:func:`piezo_rt.tools.tuning.score`), each point run once.

    ``scores(x, bound)``: the search's value of the point ``x`` (snapped, :func:`snap`): the worst objective
    e_rms over the family (nm), :data:`DIVERGED` on a trip, a limit cycle or a noisy command,
    ``REFUSED * (1 + violation)`` when the linear screen refuses it, :data:`INVALID` for no valid config.
    The members run ``runner.workers`` at a time, those worst for the incumbent (the best complete
    point) first, and stop once the worst so far exceeds ``bound``: then the value returned is that
    lower bound, and the point is completed if it is asked for again with a higher bound.
    """

    def __init__(self, base, params, screen, members, runner, prog):
        self.base, self.params, self.screen, self.members = base, list(params), screen, members
        self.runner, self.prog = runner, prog
        self.points = {}
        self.stats = {"calls": 0, "cached": 0, "refused": 0, "complete": 0, "partial": 0, "diverged": 0,
                      "member_runs": 0}
        self.inf_rows = None          # (members, rows) of the first point that scored infinity
        self.planned = None

    def complete(self):
        """``[(value, x, info, rows)]`` of the points run on every member (rows in the members' order)."""
        n = len(self.members)
        return [(p.value, p.x, p.info, [p.rows[i] for i in range(n)]) for p in self.points.values()
                if len(p.rows) == n]

    def best(self):
        done = [p for p in self.points.values() if len(p.rows) == len(self.members) and math.isfinite(p.value)]
        return min(done, key=lambda p: p.value) if done else None

    def scored(self, x):
        p = self.points.get(key(x))
        return p is not None and p.complete

    def _order(self):
        inc = self.best()
        idx = list(range(len(self.members)))
        return idx if inc is None else sorted(idx, key=lambda i: -inc.rows[i]["e_rms_nm"])

    def __call__(self, x, bound=math.inf):
        self.stats["calls"] += 1
        k = key(x)
        p = self.points.get(k)
        if p is None:
            xs = snap(x)
            cand = T.candidate(self.base, self.params, xs)
            if cand is None:
                p = Point(tuple(xs), None, {}, value=INVALID, complete=True)
            else:
                ok, info = self.screen(cand)
                p = Point(tuple(xs), cand, info)
                if not ok:
                    p.value, p.complete = REFUSED * (1.0 + info["violation"]), True
                    self.stats["refused"] += 1
            self.points[k] = p
        elif p.complete or p.value > bound:
            self.stats["cached"] += 1
        if not p.complete and not p.value > bound:
            self._run(p, bound)
        return p.value if math.isfinite(p.value) else DIVERGED

    def _run(self, p, bound):
        prog = self.prog
        if not prog.left_for(1 + VERIFY_BATCHES):
            raise BudgetSpent
        prior = self.best()
        todo = [i for i in self._order() if i not in p.rows]
        t, ran = time.monotonic(), 0
        while todo and not p.value > bound and p.value != math.inf:     # a trip: infinite whatever the rest
            batch, todo = todo[:max(1, self.runner.workers)], todo[max(1, self.runner.workers):]
            rows = self.runner.map([("objective", T.with_stage(p.cand, self.members[i][1]), None) for i in batch])
            ran += len(batch)
            for i, r in zip(batch, rows):
                p.rows[i] = r
                bad = r["trip"] is not None or r["limit_cycle"] or not math.isfinite(r["e_rms_nm"])
                if bad or (i == 0 and r["u_hf_rms_v"] > T.U_HF_QUIET_V):
                    p.value = math.inf
                else:
                    p.value = max(p.value, r["e_rms_nm"])
        prog.batch_s.append((time.monotonic() - t) * len(self.members) / ran)
        self.stats["member_runs"] += ran
        p.complete = len(p.rows) == len(self.members) or math.isinf(p.value)
        self.stats["diverged" if math.isinf(p.value) else "complete" if p.complete else "partial"] += 1
        if math.isinf(p.value) and self.inf_rows is None:
            idx = sorted(p.rows)
            self.inf_rows = ([p.rows[i] for i in idx], [self.members[i] for i in idx])
        n = self.stats["complete"] + self.stats["partial"] + self.stats["diverged"]
        left = VERIFY_BATCHES + (max(0, self.planned - n) if self.planned else 0)
        info = p.info
        if p.complete and math.isfinite(p.value) and (prior is None or p.value < prior.value):
            prog.say(f"evaluation {n}: {p.value:.2f} nm worst objective e_rms over the family (new best); "
                     f"GM {info['gain_margin_db']:.1f} dB, PM {info['phase_margin_deg']:.1f} deg, crossover "
                     f"{info['crossover_hz'] or 0:.0f} Hz", left)
        else:
            b = self.best()
            prog.say(f"evaluation {n}" + (f" of at most {self.planned}" if self.planned else "")
                     + (f": best {b.value:.2f} nm" if b else ": none finite yet")
                     + f" ({self.stats['member_runs']} member runs)", left, every_s=15.0)


# ------------------------------------------------------------------ progress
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


ENDED = {"simplex": "converged: the simplex within {xatol:g} in log space and its scores within {fatol:.2f} nm",
         "stall": "converged: the best improved by less than {rel:g} % over the last {k} iterations",
         "evaluation limit": "stopped by the evaluation limit ({maxiter} iterations, {maxfev} evaluations): "
                             "not converged"}


def tune(cfg, log=print, workers=None, n_screen=128, n_score=6, maxiter=MAX_ITERATIONS, seed=0, fixed_filters=False,
         n_starts=2, budget_s=DEFAULT_BUDGET_S):
    """Tune ``cfg``'s law for its ``stage:``. Returns ``(tuned config, report dict)``.

    The structures of :func:`piezo_rt.tools.tuning.structures` are tried in turn, richest first; in
    each: Sobol points screened by the linear checks, the best ``n_score`` scored, the best verified,
    Nelder-Mead (:func:`nelder_mead`, at most ``maxiter`` iterations and ``2 maxiter`` evaluations)
    from the best ``n_starts`` (it is local), the improvement verified. ``fixed_filters`` keeps the
    config's notch filters (to tune a second law on the first one's). At ``budget_s`` the search stops
    with the best candidate that passed the verification. The report says how the search ended
    (``converged``, ``ended_by``, ``stopped_by``) and what it cost (``evaluations``, ``work``, ``cpu_s``).

    Raises
    ------
    TuneFailed
        When no structure gives a candidate that passes: the message names, for each, the check its
        best candidate failed and by how much.
    """
    prog = Progress(log, budget_s)
    cpu0 = time.process_time()
    structs = T.structures(cfg, fixed_filters)
    screen = T.LinearScreen(structs[0].base)
    members = screen.members
    T.share_screen(screen)
    t = time.monotonic()
    warm(structs[0].base)
    prog.say(f"the kernels ready in {time.monotonic() - t:.0f} s (compiled or loaded once, before the workers fork)")
    runner = T.Runner(workers)
    failures, evaluations = [], []
    try:
        for i, st in enumerate(structs):
            prog.say(f"structure {i + 1} of {len(structs)}: {st.name} ({len(st.params)} parameters)")
            found, failed, ev = _tune_structure(st, screen, members, runner, prog, n_screen=n_screen,
                                                n_score=n_score, maxiter=maxiter, seed=seed, n_starts=n_starts,
                                                orig=cfg)
            evaluations.append(dict(structure=st.name, **ev))
            if found is not None:
                cand, info, rows, vrows, extra = found
                report = _report(cand, st.params, info, rows, vrows, members, prog.elapsed())
                report.update(extra, structure=st.name, budget_s=budget_s,
                              fallbacks=[{"structure": n, "failed": _fmt_failed(f)} for n, f in failures])
                report.update(_cost(evaluations, runner, cpu0))
                prog.say(f"{report['convergence']}; {report['wall_s']:g} s, {report['cpu_s']:.0f} CPU s on "
                         f"{runner.workers} workers")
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


def warm(cfg):
    """Compile (or load from numba's cache) the kernels the runs use, in this process before the workers
    fork: they inherit them, instead of compiling each its own, and the first batch's time (the estimate
    of the time left, the budget) is a run's, not a compilation's."""
    try:
        simulate(cfg, 10 * cfg.period_s)
        open_loop_response(cfg, np.zeros(4))
    except (PiezoRtError, ValueError):      # a config the runs refuse: its candidates will say why
        pass


def _cost(evaluations, runner, cpu0):
    """The search's cost: evaluations per structure, CPU seconds per kind of job, the parent's own."""
    work = {k: {"jobs": w["jobs"], "cpu_s": round(w["cpu_s"], 2)} for k, w in runner.work.items()}
    parent = time.process_time() - cpu0
    if runner.pool is not None:
        total = parent + sum(w["cpu_s"] for w in runner.work.values())
    else:     # one process: the jobs' CPU is the parent's
        total = parent
    return {"evaluations": evaluations, "work": work, "parent_cpu_s": round(parent, 2), "cpu_s": round(total, 1),
            "cpu_per_worker_s": round(total / runner.workers, 1), "tuner_workers": runner.workers,
            # on an idle machine: the parent's own work, then the workers' shared among them
            "idle_estimate_s": round(parent + (total - parent) / runner.workers, 1)}


def _distinct(admitted):
    """``admitted`` without repeated points (a seed clipped to the box may repeat another)."""
    out, keys = [], set()
    for s, x in admitted:
        k = key(x)
        if k not in keys:
            keys.add(k)
            out.append((s, x))
    return out


def _tune_structure(st, screen, members, runner, prog, n_screen, n_score, maxiter, seed, n_starts, orig=None):
    """One structure's search: ``((cand, info, rows, vrows, extra), None, evaluations)``, or
    ``(None, failed check, evaluations)``."""
    base, params = st.base, list(st.params)
    lo = np.log([p.lo for p in params])
    hi = np.log([p.hi for p in params])
    m = max(0, int(np.ceil(np.log2(n_screen))))                # Sobol' points come in powers of two
    pts = lo + qmc.Sobol(len(params), seed=seed).random_base2(m)[:n_screen] * (hi - lo)
    admitted, best_bad = [], None
    seeded = T.seeds(orig, base, params) if orig is not None else []
    cands = [(x, T.candidate(base, params, x)) for x in [*seeded, *pts]]
    cands = [(x, c) for x, c in cands if c is not None]
    checked = runner.map([("screen", c, None) for _, c in cands])      # on every core
    n_seed = len(seeded)
    scores = Scores(base, params, screen, members, runner, prog)
    ev = {"screened": len(cands), "admitted": 0, "verifications": 0, "nelder_mead": []}

    def evaluations():
        return dict(ev, **scores.stats)

    for i, ((x, _), (ok, info)) in enumerate(zip(cands, checked)):
        if ok:       # the seeds first (scored before the Sobol points), then by the sensitivity at 50-100 Hz
            admitted.append((-math.inf if i < n_seed else info["sensitivity_50_100hz"], x))
        elif best_bad is None or info["violation"] < best_bad["violation"]:
            best_bad = info
    ev["admitted"] = len(admitted)
    if not admitted:
        failed = best_bad["failed"] if best_bad else ("config", "no valid point in the search box", None)
        prog.say(f"{st.name}: none of {n_screen} points passes the linear checks")
        return None, failed, evaluations()
    prog.say(f"{st.name}: {len(admitted)} of {n_screen} points pass the linear checks (GM >= {T.DESIGN_GM_DB:g} dB, "
             f"PM >= {T.DESIGN_PM_DEG:g} deg on the model; on every member stable, GM >= {T.MEMBER_GM_MIN_DB:g} dB, "
             f"peak sensitivity <= {20 * np.log10(T.MEMBER_MAX_SENSITIVITY):.0f} dB)")
    admitted.sort(key=lambda t: t[0])
    admitted = _distinct(admitted)
    maxfev = 2 * maxiter                     # Nelder-Mead's evaluations per start, at most
    scores.planned = min(n_score, len(admitted)) + n_starts * maxfev
    verified = {"v": math.inf, "found": None, "tried": set(), "failed": None}

    def verify_better(max_tries=MAX_VERIFY_PER_STRUCTURE, reserve=True):
        """Verify the scored candidates better than the verified one, best first, until one passes
        (at most ``max_tries``; ``reserve``: only while a verification fits in the budget)."""
        tries = 0
        for v, x, info, rows in sorted(scores.complete(), key=lambda s: s[0]):
            if not math.isfinite(v) or v >= verified["v"] or tries >= max_tries:
                return
            if x in verified["tried"]:
                continue
            if reserve and not prog.left_for(VERIFY_BATCHES):
                raise BudgetSpent
            verified["tried"].add(x)
            tries += 1
            ev["verifications"] += 1
            cand = T.candidate(base, params, np.array(x))
            t = time.monotonic()
            passed, vrows = T.verify(cand, members, runner)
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

    stopped, ended = None, []
    try:
        for _, x in admitted[:n_score]:
            scores(x)
        if not any(math.isfinite(s[0]) for s in scores.complete()):
            rows, mem = scores.inf_rows
            return None, T.score_failure(rows, mem), evaluations()
        verify_better()
        if verified["found"] is None:         # the best scored fail the verification: fall back
            return None, verified["failed"], evaluations()
        done = sorted((s for s in scores.complete() if math.isfinite(s[0])), key=lambda s: s[0])
        starts = [np.array(s[1]) for s in done[:n_starts]]
        # the config's controller moved to this model, when the screen refused it (by a little, as a rule:
        # a stage like one tuned before): Nelder-Mead from it walks into the admitted region first
        unscored = [x for x in seeded if not scores.scored(x)]
        if unscored and n_starts > 1:
            starts = [unscored[-1]] + starts[:n_starts - 1]
        fatol = NM_FATOL * done[0][0]
        for i, start in enumerate(starts):       # Nelder-Mead is local: from the best few scored points
            v0 = scores(start)
            if i and v0 > NM_RESTART_WITHIN * scores.best().value:
                prog.say(f"{st.name}: no Nelder-Mead {i + 1}: its start ({v0:.2f} nm) is more than "
                         f"{NM_RESTART_WITHIN:g}x the best")
                break
            prog.say(f"{st.name}: Nelder-Mead {i + 1} of {len(starts)}")
            res = nelder_mead(scores, start, maxiter=maxiter, maxfev=maxfev, xatol=NM_XATOL, fatol=fatol, snap=snap)
            k = STALL_ITERS_PER_PARAM * len(params)
            text = ENDED[res["ended_by"]].format(xatol=NM_XATOL, fatol=fatol, rel=100 * STALL_REL, k=k,
                                                 maxiter=maxiter, maxfev=maxfev)
            ended.append({"ended_by": res["ended_by"], "iterations": res["iterations"], "calls": res["calls"],
                          "best_nm": res["f"], "text": text})
            ev["nelder_mead"] = ended
            prog.say(f"{st.name}: Nelder-Mead {i + 1}: {text}, after {res['iterations']} iterations "
                     f"({res['calls']} points asked for)")
            scores.planned = (sum(scores.stats[k] for k in ("complete", "partial", "diverged"))
                              + (len(starts) - i - 1) * maxfev)
        verify_better()
    except BudgetSpent:
        stopped = "budget"
        prog.say(f"budget of {prog.budget_s:g} s reached: the search stops; verifying its best")
        try:            # the search left room for one verification (left_for): of the best point found
            verify_better(max_tries=1, reserve=False)
        except BudgetSpent:
            pass
    if verified["found"] is None:
        return None, verified["failed"] or ("budget", f"spent ({prog.elapsed():.0f} s) before a candidate "
                                            "passed the verification", f"--budget-s {prog.budget_s:g}"), evaluations()
    if stopped is None and any(e["ended_by"] == "evaluation limit" for e in ended):
        stopped = "evaluation limit"
    converged = stopped is None and bool(ended)
    if converged:
        text = "; ".join(f"Nelder-Mead {j + 1} {e['text']}" for j, e in enumerate(ended))
    elif stopped == "budget":
        text = f"stopped by --budget-s {prog.budget_s:g}: not converged"
    elif stopped:
        text = "; ".join(f"Nelder-Mead {j + 1} {e['text']}" for j, e in enumerate(ended))
    else:
        text = "no Nelder-Mead run: not converged"
    cand, info, rows, vrows = verified["found"]
    return (cand, info, rows, vrows, {"stopped_by_budget": stopped == "budget", "converged": converged,
                                      "stopped_by": stopped, "convergence": text,
                                      "ended_by": [e["ended_by"] for e in ended],
                                      "nonlinear_evaluations": len(scores.complete())}), None, evaluations()


def _report(cand, params, info, rows, vrows, members, wall_s):
    worst = max(rows, key=lambda r: r["e_rms_nm"])
    values = {}
    for p in params:
        k = "controller.eps" if p.key == "gain" else p.key
        v = cand
        for part in k.split("."):
            v = getattr(v, part)
        values[k] = list(v) if isinstance(v, tuple) else v
    ff = cand.controller.feedforward
    values["controller.feedforward.enabled"] = ff.enabled
    if ff.enabled:
        values.update({f"controller.feedforward.{k}": (list(getattr(ff, k)) if isinstance(getattr(ff, k), tuple)
                                                       else getattr(ff, k))
                       for k in T.FF_KEYS})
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
            "crossover_hz": info["crossover_hz"], "closed_loop_bandwidth_hz": T.closed_loop_bandwidth_hz(cand),
            "peak_sensitivity_db": 20 * math.log10(info["member_sensitivity_peak"]["model"]),
            "member_gain_margin_db": info["member_gm_db"],
            "objective": {"freqs_hz": list(T.OBJECTIVE_HZ), "amplitude_nm": 312.5,
                          "note": "the tuner's reference; Table 1's sines and Table 2's y_m are evaluation only"},
            "measured_margins": M.measured_margins(cand),
            "family_worst_e_rms_nm": worst["e_rms_nm"],
            "family": [dict(member=n, **r) for (n, _), r in zip(members, rows)],
            "verification": vrows, "values": values,
            "feedforward_inverse": {k: v for k, v in T.feedforward_inverse(cand).items() if k != "keys"}}
