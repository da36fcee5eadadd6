"""The inference engine alone, on data measured elsewhere (``tasai fit CONFIG --data FILE``).

The config's candidate ``[[models]]``, ``[observation]``, ``[inference]`` and ``[instrument]`` (for the
Cooper-Nathans energy width at each point; never its hidden truth) are used exactly as a run uses them, and
the fit follows a run's sequence of updates so that a tasai run's own file gives that run's answer back:

* the points are taken in file order, in batches: the batches recorded in the file's provenance (a tasai
  NXtas file), else chunks of ``run.batch_size``; the engine is updated at every batch end once there are at
  least 3 points, with the run's random stream (``run.seed``);
* when the data has a discovery part (points of phase ``grid`` or ``discovery``), the background of every
  model listing it in ``frozen_after_discovery`` is frozen where the run freezes it - after the last batch
  of the leading seed/grid/discovery points, at the median of the lower half of the intensities so far -
  and the engine is updated once more; data without one (e.g. a plain table) fits the background freely.

The summary has the keys of a run's ``summary.json`` (posterior, AIC and parameters of every model, the
leader, decisive, evidence ratio, phases, frozen) plus ``data`` (file, format, number of points).
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from tasai.errors import UsageError
from tasai.planning.policy import Dataset

DISCOVERY_PHASES = ("seed", "grid", "discovery")


def dataset(points: list[dict], cut) -> Dataset:
    hkl = np.array([[p["h"], p["k"], p["l"]] for p in points], float).reshape(-1, 3)
    d = Dataset.empty()
    d.H = cut.H_of(hkl) if len(points) else np.zeros(0)
    d.hkl = hkl
    d.E = np.array([p["E"] for p in points], float)
    d.I = np.array([p["intensity"] for p in points], float)
    d.sigma = np.array([p["sigma"] for p in points], float)
    d.count_time = np.array([p["count_time"] for p in points], float)
    d.phase = [p["provenance"]["phase"] for p in points]
    d.falsification = np.array([bool(p["provenance"].get("is_falsification_probe")) for p in points], bool)
    return d


def batches(points: list[dict], batch_size: int) -> list[tuple[int, int]]:
    """(start, end) index ranges of the update batches (see the module doc)."""
    b = [p["provenance"].get("batch") for p in points]
    if points and all(isinstance(x, int) for x in b):
        cuts = [0] + [i for i in range(1, len(b)) if b[i] != b[i - 1]] + [len(b)]
    else:
        cuts = list(range(0, len(points), max(1, batch_size))) + [len(points)]
    return [(a, z) for a, z in zip(cuts[:-1], cuts[1:]) if z > a]


def phase_counts(phase: list[str]) -> dict[str, int]:
    """How many points each phase measured, in the order the phases first appear."""
    counts: dict[str, int] = {}
    for ph in phase:
        counts[ph] = counts.get(ph, 0) + 1
    return counts


def state_summary(state, decisive_ratio: float) -> dict[str, Any]:
    """The summary's ``leader``, ``decisive``, ``evidence_ratio`` and per-model ``models`` (posterior, AIC,
    chi2, fitted parameters) of a fitted state; the empty values before any fit (``state`` None).  An
    infinite evidence ratio is written as 1e300 (JSON has no infinity)."""
    out: dict[str, Any] = {"leader": None, "decisive": False, "evidence_ratio": None, "models": {}}
    if state is None:
        return out
    out["leader"] = state.leader
    out["decisive"] = bool(state.decisive(decisive_ratio))
    r = state.evidence_ratio
    out["evidence_ratio"] = float(r) if r is not None and math.isfinite(r) else (None if r is None else 1e300)
    for name, fit in state.fits.items():
        out["models"][name] = {
            "posterior": float(state.posterior.get(name, 0.0)), "aic": float(state.aic.get(name, float("nan"))),
            "chi2": float(fit.chi2), "redchi": float(fit.redchi), "method": fit.method,
            "params": {p: {"value": float(fit.values[p]),
                           "stderr": float(fit.stderr.get(p, float("nan"))) if p in fit.free else 0.0,
                           "free": p in fit.free} for p in fit.values}}
    return out


def summarise(state, cfg, data: Dataset, frozen: dict[str, float], extra: dict[str, Any]) -> dict[str, Any]:
    """A run's summary (same keys as :meth:`tasai.run.controller.Controller.summary`) of a fitted state."""
    phases: list[dict[str, Any]] = []
    for i, ph in enumerate(data.phase):
        if not phases or phases[-1]["phase"] != ph:
            if phases:
                phases[-1]["end"] = i
            phases.append({"phase": ph, "start": i, "end": None})
    if phases:
        phases[-1]["end"] = len(data)
    out: dict[str, Any] = {"run_id": extra.get("run_id"), "seed": cfg.run.seed, "n_measurements": len(data),
                           **state_summary(state, cfg.stop.decisive_ratio),
                           "time": extra.get("time", {"science_s": float(np.sum(data.count_time)), "move_s": 0.0,
                                                      "total_s": float(np.sum(data.count_time))}),
                           "phases": phases, "frozen": frozen, "phase_counts": phase_counts(data.phase)}
    out.update({k: v for k, v in extra.items() if k not in ("time",)})
    return out


def fit_points(cfg, points: list[dict], *, registry=None, progress: Callable[[str], None] | None = None,
               on_batch: Callable[[dict], None] | None = None, data_info: dict | None = None) -> dict[str, Any]:
    """Fit every candidate model to ``points`` (measurement records) as a run would; returns the summary."""
    from tasai.inference import InferenceEngine, build_candidates
    from tasai.plugins import default_registry
    from tasai.physics.tas import model_from_config
    from tasai.physics.window import Cut
    if not cfg.models:
        raise UsageError("models: tasai fit needs candidate [[models]] in the config")
    if len(points) < 3:
        raise UsageError(f"--data: {len(points)} points; a fit needs at least 3")
    progress = progress or (lambda msg: None)
    reg = registry or default_registry()
    cut = Cut.from_config(cfg.window)
    model = model_from_config(cfg.instrument, cfg.window)
    data_all = dataset(points, cut)
    sig_e_all = np.asarray(model.sigma_e(data_all.hkl, data_all.E), float)
    n_unreach = int(np.sum(~np.isfinite(sig_e_all)))
    if n_unreach:
        progress(f"note: {n_unreach} of {len(points)} points are not reachable by the configured instrument: "
                 "no resolution broadening there")
    sig_e_all = np.nan_to_num(sig_e_all, nan=0.0)
    engine = InferenceEngine(build_candidates(cfg, reg), cfg.inference, np.random.default_rng([cfg.run.seed, 1]),
                             explore=cfg.inference.explore, explore_polish=cfg.inference.explore_polish,
                             basin_dchi2=cfg.inference.basin_dchi2)
    ranges = batches(points, cfg.run.batch_size)
    phases = data_all.phase
    handoff_after = None        # index of the batch after which the run froze the background
    if any(ph in ("grid", "discovery") for ph in phases):
        lead = next((i for i, ph in enumerate(phases) if ph not in DISCOVERY_PHASES), len(phases))
        handoff_after = max(bi for bi, (a, z) in enumerate(ranges) if a < lead) if lead > 0 else None
    frozen: dict[str, float] = {}
    state = None

    def update(n: int, bi: int):
        nonlocal state
        d = dataset(points[:n], cut)
        state = engine.update(d, sig_e_all[:n], batch_boundary=True)
        if on_batch is not None:
            on_batch({"batch": bi, "n_measurements": n, "posterior": dict(state.posterior), "leader": state.leader,
                      "evidence_ratio": float(state.evidence_ratio) if state.evidence_ratio is not None else None})
    for bi, (a, z) in enumerate(ranges):
        if z >= 3:
            update(z, bi)
        if bi == handoff_after:
            I = np.sort(data_all.I[:z])
            frozen = {"background": float(np.median(I[: max(1, len(I) // 2)]))}
            engine.freeze(frozen)
            progress(f"background frozen at {frozen['background']:.4g} after the {z} discovery points "
                     "(models with frozen_after_discovery)")
            if z >= 3:
                update(z, bi)
    if handoff_after is None:
        progress("no discovery part in the data: the background is fitted")
    lead = ""
    if state is not None:
        lead = f"leader {state.leader}"
    progress(f"fitted {len(points)} points in {len(ranges)} batches; {lead}")
    t = data_all.count_time
    move = float(np.nansum([p.get("move_time") or 0.0 for p in points]))
    info = dict(data_info or {})
    return summarise(state, cfg, data_all, frozen,
                     {"run_id": info.pop("run_id", f"fit-{cfg.run.name}"),
                      "time": {"science_s": float(np.sum(t)), "move_s": move, "total_s": float(np.sum(t)) + move},
                      "data": info})
