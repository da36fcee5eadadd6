"""Latency of the discovery planner (rows for ``tasai bench latency``): enhanced Log-GP against gpCAM.

Problem: the ``single_branch`` blind scenario, 300 Poisson-noisy measurements (25 checkerboard points, the
rest uniform over the window), the 101 x 101 = 10 201 candidate grid.  Both planners see the same data in
the same process, one BLAS thread.

* ``enhanced Log-GP suggestion (N=300)``: the steady-state cost of one suggestion while the experiment
  runs: measure the suggested point, append it, suggest again (incremental Cholesky row + O(N M)
  candidate-cache update + scoring), for ``steps`` suggestions from N = 300.  ``ms`` is the median,
  ``p90`` the 90th percentile; scheduled hyperparameter refits (every 25 points at this N) fall inside
  these steps and show in ``mean_ms`` and the p90/max.
* ``enhanced Log-GP cold start (N=300)``: a fresh policy given all 300 points (hyperparameter fit, dense
  factorisation, candidate cache), i.e. what a resumed run pays once.
* ``enhanced Log-GP run mean per suggestion (300-point run, refits included)``: the paper's Table S1
  metric (``mean_time_per_suggestion`` of the reference benchmark: the mean over every suggestion of one
  whole run).  A fresh policy runs the scenario from no data to 300 measurements (its 25 grid points, then
  active picks), every ``suggest`` timed, scheduled hyperparameter refits included; ``ms`` is that mean,
  beside ``std_ms``, the median, p90, max and the number of refits.  (The reference code refits its
  scikit-learn GP, three restarts, on every suggestion; tasai refits on a schedule, which is the design.)
* ``Log-GP cold start, fit on all N points (N=...)`` at N = 100, 300, 1000: a fresh :class:`tasai.planning.gp.LogGP`
  with ``fit_max`` above N (the hyperparameters fitted on every point, not the policy's 200-point
  subsample), given N points: fit + dense factorisation + the candidate cache; ``fit_ms`` is the
  hyperparameter fit alone.  ``growth_exponent`` is the least-squares slope of log ms against log N
  (``cpu_growth_exponent`` of the thread CPU time, the one load does not scatter; ``fit_growth_exponent``
  of the fit alone).
* ``gpCAM LogGPOptimizer ask() (N=300)``: ``tell`` one new point, then gpCAM's own
  ``ask(candidates, acquisition_function="variance", n=1)`` over the same 10 201 candidates (a list, the
  vectorised evaluation); hyperparameters trained once beforehand (``train(method="local")``, its own
  row), not per suggestion.  ``gpCAM posterior, chunked by hand (N=300)`` is the cheaper route a user can
  take: the log-space posterior mean and variance in chunks of 500 and the lognormal-variance argmax.

Each row: ``{"component", "ms", "p90", "goal_ms", "paper_ms", ...}``; ``cpu_ms`` is the median thread CPU
time of the same calls (what load on other cores does not inflate; process CPU time for gpCAM's ``ask``);
``speedup`` = gpCAM ms / tasai ms.
"""
from __future__ import annotations

import gc
import time

import numpy as np

GOAL_MS = 50.0
PAPER_MS = 848.0     # paper Table S1, analytic enhanced Log-GP mean time per suggestion over a run


def _problem(n: int = 300, seed: int = 0):
    from tasai.bench.blind import Protocol, make_world
    from tasai.run.streams import RunStreams
    world = make_world("single_branch", Protocol())
    streams = RunStreams(seed)   # planner, noise and the scenario's random points: independent streams
    rng, noise, place = streams.planner_rng(), streams.rng("noise"), streams.scenario_rng()
    from tasai.planning.policy import Dataset
    data = Dataset.empty()
    from tasai_plugins.policies.loggp import EnhancedLogGPPolicy
    g = EnhancedLogGPPolicy().grid_sequence(_ctx(world, data, rng))   # the policy's own 25 grid candidates
    c = world.candidates
    H = np.concatenate([c.H[g], place.uniform(*world.cut.h_range, n - len(g))])
    E = np.concatenate([c.E[g], place.uniform(*world.cut.e_range, n - len(g))])
    for h, e in zip(H, E):
        I, s = world.measure(h, e, noise)
        data.append(h, world.cut.hkl([h])[0], e, I, s, 60.0, "discovery")
    return world, data, rng, noise


def _ctx(world, data, rng):
    from tasai.instrument import Position
    from tasai.planning.policy import LoopContext
    return LoopContext(cut=world.cut, data=data, instrument=world.instrument, position=Position(0, 0, 0, 5.0),
                       rng=rng, candidates=world.candidates, count_time=60.0)


def _clock():
    return time.perf_counter(), time.thread_time()


def _since(t):
    return time.perf_counter() - t[0], time.thread_time() - t[1]


def tasai_timings(steps: int = 40, cold_repeats: int = 3):
    gc.collect()
    from tasai.plugins import default_registry
    reg = default_registry()
    world, data, rng, noise = _problem()
    cold, cold_cpu = [], []
    for _ in range(cold_repeats):
        pol = reg.create("discovery", "enhanced_loggp")
        t0 = _clock()
        props = pol.suggest(_ctx(world, data, rng), 1)
        w, c = _since(t0)
        cold.append(w)
        cold_cpu.append(c)
    ts, cpu = [], []
    for _ in range(steps):
        p = props[0]
        I, s = world.measure(p.H, p.E, noise)
        data.append(p.H, p.hkl, p.E, I, s, 60.0, p.phase)
        t0 = _clock()
        props = pol.suggest(_ctx(world, data, rng), 1)
        w, c = _since(t0)
        ts.append(w)
        cpu.append(c)
    return (np.array(ts) * 1e3, np.array(cold) * 1e3, len(world.candidates), np.array(cpu) * 1e3,
            np.array(cold_cpu) * 1e3)


def run_timings(n: int = 300, seed: int = 0):
    """Every ``suggest`` of one whole enhanced Log-GP run from no data to ``n`` measurements (the paper's
    Table S1 protocol): (wall ms, thread CPU ms) per suggestion, the refit count and the picks."""
    gc.collect()
    from tasai.bench.blind import Protocol, make_world
    from tasai.planning.policy import Dataset
    from tasai.plugins import default_registry
    from tasai.run.streams import RunStreams
    world = make_world("single_branch", Protocol())
    streams = RunStreams(seed)
    rng, noise = streams.planner_rng(), streams.rng("noise")
    data = Dataset.empty()
    pol = default_registry().create("discovery", "enhanced_loggp")
    ts, cpu, picks = [], [], []
    while len(data) < n:
        t0 = _clock()
        props = pol.suggest(_ctx(world, data, rng), 1)
        w, c = _since(t0)
        ts.append(w)
        cpu.append(c)
        p = props[0]
        picks.append((p.H, p.E))
        I, s = world.measure(p.H, p.E, noise)
        data.append(p.H, p.hkl, p.E, I, s, 60.0, p.phase)
    return np.array(ts) * 1e3, np.array(cpu) * 1e3, int(pol.gp.n_refits), np.array(picks)


def full_fit_timings(sizes=(100, 300, 1000), repeats=(3, 2, 1)):
    """Cold start of a LogGP whose hyperparameters are fitted on all N points (``fit_max`` above N), at each
    N: (N, wall ms, thread CPU ms, fit-only wall ms, the number of candidates, repeats)."""
    gc.collect()
    from tasai.planning.gp import LogGP
    world, data, _, _ = _problem(max(sizes))
    c = world.candidates
    out = []
    for n, rep in zip(sizes, repeats):
        H, E, I, S = data.H[:n], data.E[:n], data.I[:n], data.sigma[:n]
        walls, cpus, fits = [], [], []
        for _ in range(rep):
            gp = LogGP(world.cut.h_range, world.cut.e_range, fit_max=n)
            t0 = _clock()
            gp._fit(H, E, I, S)
            fits.append(time.perf_counter() - t0[0])
            gp._build(H, E, I, S)
            gp.attach(c.H, c.E)
            w, cp = _since(t0)
            walls.append(w)
            cpus.append(cp)
        out.append((n, float(np.median(walls)) * 1e3, float(np.median(cpus)) * 1e3, float(np.median(fits)) * 1e3,
                    len(c), rep))
    return out


def growth_exponent(ns, ms) -> float:
    """Least-squares slope of log(ms) against log(N)."""
    return float(np.polyfit(np.log(np.asarray(ns, float)), np.log(np.asarray(ms, float)), 1)[0])


def gpcam_timings(repeats: int = 5, chunk: int = 500, ask_repeats: int = 1):
    """gpCAM on the same problem: (chunked-posterior ms per suggestion, ask() ms per suggestion, ask() thread
    CPU ms, train ms)."""
    gc.collect()
    import warnings
    from gpcam import LogGPOptimizer
    world, data, rng, noise = _problem()
    X = np.column_stack([data.H, data.E])
    y = np.maximum(data.I, 1e-9)
    C = np.column_stack([world.candidates.H, world.candidates.E])
    gp = LogGPOptimizer(X, y, init_hyperparameters=np.array([1.0, 0.1, 5.0]), noise_variances=data.sigma ** 2)
    t0 = time.perf_counter()
    gp.train(hyperparameter_bounds=np.array([[1e-3, 1e3], [1e-3, 1.0], [1e-2, 40.0]]), method="local", max_iter=200)
    t_train = (time.perf_counter() - t0) * 1e3

    def tell():
        h, e = rng.uniform(*world.cut.h_range), rng.uniform(*world.cut.e_range)
        I, s = world.measure(h, e, noise)
        gp.tell(np.array([[h, e]]), np.array([max(I, 1e-9)]), noise_variances=np.array([s * s]), append=True)

    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        tell()
        mu = np.concatenate([np.asarray(gp.posterior_mean(C[i:i + chunk])["m(x)"]).ravel()
                             for i in range(0, len(C), chunk)])
        var = np.concatenate([np.asarray(gp.posterior_covariance(C[i:i + chunk], variance_only=True)["v(x)"]).ravel()
                              for i in range(0, len(C), chunk)])
        score = np.expm1(np.maximum(var, 0)) * np.exp(2 * mu + var)
        int(np.argmax(score))
        ts.append(time.perf_counter() - t0)
    cands = list(C)
    ask, ask_cpu = [], []
    for _ in range(ask_repeats):
        t0, c0 = time.perf_counter(), time.process_time()    # process CPU: gpCAM may use worker threads
        tell()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gp.ask(cands, acquisition_function="variance", n=1, vectorized=True)
        ask_cpu.append(time.process_time() - c0)
        ask.append(time.perf_counter() - t0)
    return np.array(ts) * 1e3, np.array(ask) * 1e3, np.array(ask_cpu) * 1e3, t_train


def _pct(a, q):
    return float(np.percentile(a, q))


def rows() -> list[dict]:
    out = []
    ts, cold, m, cpu, cold_cpu = tasai_timings()
    ours = float(np.median(ts))
    out.append({"component": "enhanced Log-GP suggestion (N=300)", "ms": ours, "p90": _pct(ts, 90),
                "min_ms": float(ts.min()), "cpu_ms": float(np.median(cpu)), "goal_ms": GOAL_MS, "paper_ms": None,
                "mean_ms": float(ts.mean()), "max_ms": float(ts.max()), "candidates": m, "repeats": len(ts),
                "note": "median of incremental steps from N = 300; the paper's figure is a run mean (next row)"})
    rt, rcpu, refits, _ = run_timings()
    out.append({"component": "enhanced Log-GP run mean per suggestion (300-point run, refits included)",
                "ms": float(rt.mean()), "std_ms": float(rt.std(ddof=1)), "median_ms": float(np.median(rt)),
                "p90": _pct(rt, 90), "max_ms": float(rt.max()), "cpu_ms": float(rcpu.mean()),
                "total_s": float(rt.sum() / 1e3), "refits": refits, "goal_ms": None, "paper_ms": PAPER_MS,
                "candidates": m, "repeats": len(rt),
                "note": "paper Table S1 metric: mean over every suggestion of one run (scheduled refits included)"})
    out.append({"component": "enhanced Log-GP cold start (N=300)", "ms": float(np.median(cold)),
                "p90": _pct(cold, 90), "cpu_ms": float(np.median(cold_cpu)), "goal_ms": None, "paper_ms": None,
                "candidates": m, "repeats": len(cold), "note": "the policy's own fit (200-point subsample)"})
    full = full_fit_timings()
    k = growth_exponent([f[0] for f in full], [f[1] for f in full])
    k_cpu = growth_exponent([f[0] for f in full], [f[2] for f in full])
    k_fit = growth_exponent([f[0] for f in full], [f[3] for f in full])
    for n, wall, cp, fit, mc, rep in full:
        out.append({"component": f"Log-GP cold start, fit on all N points (N={n})", "ms": wall, "p90": None,
                    "cpu_ms": cp, "fit_ms": fit, "growth_exponent": k, "cpu_growth_exponent": k_cpu,
                    "fit_growth_exponent": k_fit,
                    "goal_ms": None, "paper_ms": None, "n_points": n, "candidates": mc, "repeats": rep})
    try:
        g, ask, ask_cpu, t_train = gpcam_timings()
    except ImportError as exc:
        out.append({"component": "gpCAM LogGPOptimizer ask() (N=300)", "ms": None, "p90": None, "goal_ms": None,
                    "paper_ms": None, "skipped": f"skipped: gpcam not importable ({exc})"})
        return out
    am = float(np.median(ask))
    out.append({"component": "gpCAM LogGPOptimizer ask() (N=300)", "ms": am, "p90": None,
                "cpu_ms": float(np.median(ask_cpu)), "goal_ms": None, "paper_ms": None, "candidates": m,
                "repeats": len(ask), "speedup": am / ours,
                "note": "tell + ask(candidate list, 'variance', n=1); trained once beforehand, no retrain"})
    gm = float(np.median(g))
    out.append({"component": "gpCAM posterior, chunked by hand (N=300)", "ms": gm, "p90": _pct(g, 90),
                "goal_ms": None, "paper_ms": None, "candidates": m, "repeats": len(g), "speedup": gm / ours,
                "note": "tell + chunked (500) posterior mean/variance + lognormal-variance argmax; no retrain"})
    out.append({"component": "gpCAM LogGPOptimizer train (local, N=300)", "ms": t_train, "p90": None,
                "goal_ms": None, "paper_ms": None, "repeats": 1})
    out[0]["speedup_vs_gpcam"] = am / ours
    return out


if __name__ == "__main__":  # pragma: no cover
    for r in rows():
        print(r)
