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
* ``gpCAM LogGPOptimizer suggestion (N=300)``: ``tell`` one new point, then the log-space posterior mean
  and variance over the same candidates in chunks of 500 (gpCAM's one-shot variance builds the M x M
  candidate covariance), and the same lognormal-variance argmax; hyperparameters trained once beforehand
  (``train(method="local")``, reported as its own row), not per suggestion.

Each row: ``{"component", "ms", "p90", "goal_ms", "paper_ms", ...}``; ``speedup`` = gpCAM ms / tasai ms.
"""
from __future__ import annotations

import time

import numpy as np

GOAL_MS = 50.0
PAPER_MS = 848.0     # paper Table S1, analytic enhanced Log-GP mean time per suggestion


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


def tasai_timings(steps: int = 40, cold_repeats: int = 3):
    from tasai.plugins import default_registry
    reg = default_registry()
    world, data, rng, noise = _problem()
    cold = []
    for _ in range(cold_repeats):
        pol = reg.create("discovery", "enhanced_loggp")
        t0 = time.perf_counter()
        props = pol.suggest(_ctx(world, data, rng), 1)
        cold.append(time.perf_counter() - t0)
    ts = []
    for _ in range(steps):
        p = props[0]
        I, s = world.measure(p.H, p.E, noise)
        data.append(p.H, p.hkl, p.E, I, s, 60.0, p.phase)
        t0 = time.perf_counter()
        props = pol.suggest(_ctx(world, data, rng), 1)
        ts.append(time.perf_counter() - t0)
    return np.array(ts) * 1e3, np.array(cold) * 1e3, len(world.candidates)


def gpcam_timings(repeats: int = 5, chunk: int = 500):
    from gpcam import LogGPOptimizer
    world, data, rng, noise = _problem()
    X = np.column_stack([data.H, data.E])
    y = np.maximum(data.I, 1e-9)
    C = np.column_stack([world.candidates.H, world.candidates.E])
    gp = LogGPOptimizer(X, y, init_hyperparameters=np.array([1.0, 0.1, 5.0]), noise_variances=data.sigma ** 2)
    t0 = time.perf_counter()
    gp.train(hyperparameter_bounds=np.array([[1e-3, 1e3], [1e-3, 1.0], [1e-2, 40.0]]), method="local", max_iter=200)
    t_train = (time.perf_counter() - t0) * 1e3
    ts = []
    for _ in range(repeats):
        h, e = rng.uniform(*world.cut.h_range), rng.uniform(*world.cut.e_range)
        I, s = world.measure(h, e, noise)
        t0 = time.perf_counter()
        gp.tell(np.array([[h, e]]), np.array([max(I, 1e-9)]), noise_variances=np.array([s * s]), append=True)
        mu = np.concatenate([np.asarray(gp.posterior_mean(C[i:i + chunk])["m(x)"]).ravel()
                             for i in range(0, len(C), chunk)])
        var = np.concatenate([np.asarray(gp.posterior_covariance(C[i:i + chunk], variance_only=True)["v(x)"]).ravel()
                              for i in range(0, len(C), chunk)])
        score = np.expm1(np.maximum(var, 0)) * np.exp(2 * mu + var)
        int(np.argmax(score))
        ts.append(time.perf_counter() - t0)
    return np.array(ts) * 1e3, t_train


def rows() -> list[dict]:
    out = []
    ts, cold, m = tasai_timings()
    ours = float(np.median(ts))
    out.append({"component": "enhanced Log-GP suggestion (N=300)", "ms": ours, "p90": float(np.percentile(ts, 90)),
                "goal_ms": GOAL_MS, "paper_ms": PAPER_MS, "mean_ms": float(ts.mean()), "max_ms": float(ts.max()),
                "candidates": m, "repeats": len(ts)})
    out.append({"component": "enhanced Log-GP cold start (N=300)", "ms": float(np.median(cold)),
                "p90": float(np.percentile(cold, 90)), "goal_ms": None, "paper_ms": None, "candidates": m,
                "repeats": len(cold)})
    try:
        g, t_train = gpcam_timings()
    except ImportError as exc:
        out.append({"component": "gpCAM LogGPOptimizer suggestion (N=300)", "ms": None, "p90": None, "goal_ms": None,
                    "paper_ms": None, "skipped": f"skipped: gpcam not importable ({exc})"})
        return out
    gm = float(np.median(g))
    out.append({"component": "gpCAM LogGPOptimizer suggestion (N=300)", "ms": gm, "p90": float(np.percentile(g, 90)),
                "goal_ms": None, "paper_ms": None, "candidates": m, "repeats": len(g), "speedup": gm / ours,
                "note": "tell + chunked (500) posterior mean/variance + lognormal-variance argmax; no retrain"})
    out.append({"component": "gpCAM LogGPOptimizer train (local, N=300)", "ms": t_train, "p90": None,
                "goal_ms": None, "paper_ms": None, "repeats": 1})
    out[0]["speedup_vs_gpcam"] = gm / ours
    return out


if __name__ == "__main__":  # pragma: no cover
    for r in rows():
        print(r)
