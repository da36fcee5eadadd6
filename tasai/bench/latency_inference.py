"""Latency of the inference engine and the physics planner (rows for ``tasai bench latency``).

Setup: the built-in pilot config (AFM J1-J2-D truth, candidates M1-M4 with their priors, Cooper-Nathans
σ_E of the pilot spectrometer), 60 simulated measurements drawn with Poisson + 3 % noise near the true
branch and at random (seeded), and 1000 reachable candidates of the pilot window.

Rows ``{"component", "ms" (median), "p90", "goal_ms", "paper_ms", "repeats"}``:

* ``physics suggestion (1000 candidates)`` - ``info_rate.score`` over 1000 candidates plus the registry
  ``greedy`` sequencer choosing one point, at the state after the fits (goal 2 ms for the scoring part is
  reported separately as ``info_rate score (1000 candidates)``; paper 16 ms);
* ``info_rate score, k live models`` - the same with equal priors at the first data prefix where at least
  two models are live (posterior > 1e-3), so the contrast term and two gradient sets are computed;
* ``local fit`` - one warm M4 fit after a new point arrives (~50 points), i.e. the per-update cost of the
  leading model (goal 20 ms; paper ~100 ms);
* ``inference update (4 models)`` - a full mid-batch update of M1-M4 after a new point.
"""
from __future__ import annotations

import time

import numpy as np

from tasai.run.streams import RunStreams


class _Timer:
    """Wall-clock and thread-CPU samples of repeated calls: ``with t: ...`` records one."""

    def __init__(self):
        self.wall, self.cpu = [], []

    def __enter__(self):
        self._t = (time.perf_counter(), time.thread_time())
        return self

    def __exit__(self, *exc):
        self.cpu.append(time.thread_time() - self._t[1])
        self.wall.append(time.perf_counter() - self._t[0])
        return False

    def row(self) -> dict:
        w = np.asarray(self.wall) * 1e3
        return {"ms": float(np.median(w)), "p90": float(np.percentile(w, 90)), "min_ms": float(w.min()),
                "cpu_ms": float(np.median(self.cpu) * 1e3), "repeats": len(w)}


def _setup(equal_priors: bool = False, n_data: int = 60, seed: int = 0):
    from tasai.config import load_config
    from tasai.inference import build_candidates
    from tasai.physics.noise import sample
    from tasai.physics.observation import ObservationModel
    from tasai.plugins import default_registry
    from tasai.planning.policy import Dataset
    from tasai.physics.tas import TASModel
    from tasai.physics.window import Cut, grid_candidates

    cfg, _ = load_config(None)
    reg = default_registry()
    models = build_candidates(cfg, reg)
    if equal_priors:
        for m in models:
            m.prior = 1.0
    inst = TASModel(cfg.instrument, cut_direction=cfg.window.direction)
    cut = Cut.from_config(cfg.window)
    cands = grid_candidates(cut, cfg.window.n_h, cfg.window.n_e, inst)
    streams = RunStreams(seed)           # scenario draws, noise and the planner's generator: independent streams
    place, rng = streams.scenario_rng(), streams.planner_rng()
    if len(cands) > 1000:
        cands = cands.subset(np.sort(place.choice(len(cands), 1000, replace=False)))
    t = cfg.instrument.truth
    fwd = reg.create("backend", t.backend, t.model, **t.backend_options)
    tobs = ObservationModel(fwd, cfg.observation_for(t.observation))
    H = place.uniform(cfg.window.h_min, cfg.window.h_max, n_data)
    hkl = cut.hkl(H)
    phys = {k: v for k, v in t.params.items() if k in fwd.param_names}
    w = fwd.modes(phys, hkl).energies.max(axis=1)
    E = np.where(place.random(n_data) < 0.7, w + place.normal(0, 0.7, n_data),
                 place.uniform(cfg.window.e_min, cfg.window.e_max, n_data))
    E = np.clip(E, cfg.window.e_min, cfg.window.e_max)
    ok = inst.reachable(hkl, E).ok
    H, hkl, E = H[ok], hkl[ok], E[ok]
    se = inst.sigma_e(hkl, E)
    I = tobs.intensity(t.params, hkl, E, se)
    _, Iobs, sig = sample(I, cfg.run.count_time, cfg.instrument.noise, streams.rng("noise"))
    data = Dataset.empty()
    for i in range(len(E)):
        data.append(H[i], hkl[i], E[i], Iobs[i], sig[i], cfg.run.count_time, "physics")
    return cfg, reg, models, inst, cut, cands, data, se, rng


def _slice(data, k):
    from tasai.planning.policy import Dataset
    return Dataset(data.H[:k], data.hkl[:k], data.E[:k], data.I[:k], data.sigma[:k], data.count_time[:k],
                   data.phase[:k], data.falsification[:k])


def _timed_updates(eng, data, se, n0: int):
    """Fit the first ``n0`` points, then time one warm update per further point: (timer, last state)."""
    eng.update(_slice(data, n0), se[:n0])
    t, st = _Timer(), None
    for k in range(n0 + 1, len(data) + 1):
        d = _slice(data, k)
        with t:
            st = eng.update(d, se[:k], batch_boundary=False)
    return t, st


def rows(repeats: int = 30) -> list[dict]:
    from tasai.inference import InferenceEngine
    from tasai.instrument import Position
    from tasai.planning.policy import LoopContext
    out = []
    try:
        cfg, reg, models, inst, cut, cands, data, se, rng = _setup()
    except Exception as exc:  # reported, not hidden
        return [{"component": "physics suggestion (1000 candidates)", "ms": None, "p90": None, "goal_ms": 2.0,
                 "paper_ms": 16.0, "skipped": f"skipped: {type(exc).__name__}: {exc}"}]
    icfg = cfg.inference.model_copy(update={"mcmc": False})
    n0 = max(len(data) - 12, 5)
    # ---- local fit: warm M4 fit after each new point
    m4 = [m for m in models if m.name == max(models, key=lambda m: len(m.free)).name]
    eng = InferenceEngine(m4, icfg, RunStreams(0).inference_rng(1))
    t, _ = _timed_updates(eng, data, se, n0)
    out.append({"component": "local fit", **t.row(), "goal_ms": 20.0, "paper_ms": 100.0,
                "n_points": int(len(data)), "model": m4[0].name})
    # ---- full update, all candidates
    eng = InferenceEngine(models, icfg, RunStreams(0).inference_rng(2))
    t, st = _timed_updates(eng, data, se, n0)
    out.append({"component": f"inference update ({len(models)} models)", **t.row(), "goal_ms": None,
                "paper_ms": None})
    # ---- physics suggestion
    pol = reg.create("refinement", "info_rate", gamma=cfg.refinement.gamma)
    seq = reg.create("sequencer", cfg.sequencer.name)
    ctx = LoopContext(cut=cut, data=data, instrument=inst, position=Position(1.0, 1.0, 0.0, 5.0), rng=rng,
                      candidates=cands, count_time=cfg.run.count_time, inference=st)

    def score():
        return pol.score(ctx, cands)

    def suggest():
        return seq.plan(ctx, pol.score(ctx, cands), 1)

    for name, fn, goal, paper in (("info_rate score (1000 candidates)", score, 2.0, None),
                                  ("physics suggestion (1000 candidates)", suggest, 2.0, 16.0)):
        for _ in range(2):
            fn()
        t = _Timer()
        for _ in range(repeats):
            with t:
                fn()
        out.append({"component": name, **t.row(), "goal_ms": goal, "paper_ms": paper,
                    "live_models": len(score().extra["live"]), "n_candidates": len(cands)})
    # ---- two live models
    cfg2, reg2, models2, inst2, cut2, cands2, data2, se2, rng2 = _setup(equal_priors=True)
    eng = InferenceEngine(models2, icfg, RunStreams(0).inference_rng(3))
    k2 = 4
    for k2 in range(4, len(data2) + 1):           # the first data prefix with at least two live models
        st2 = eng.update(_slice(data2, k2), se2[:k2])
        if sum(w > 1e-3 for w in st2.posterior.values()) >= 2:
            break
    ctx2 = LoopContext(cut=cut2, data=_slice(data2, k2), instrument=inst2, position=Position(1.0, 1.0, 0.0, 5.0),
                       rng=rng2, candidates=cands2, count_time=cfg2.run.count_time, inference=st2)
    t = _Timer()
    for _ in range(repeats):
        with t:
            pool = pol.score(ctx2, cands2)
    out.append({"component": f"info_rate score, {len(pool.extra['live'])} live models", **t.row(),
                "goal_ms": None, "paper_ms": None, "n_candidates": len(cands2)})
    return out
