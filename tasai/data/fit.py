"""The inference engine alone, on data measured elsewhere (``tasai fit CONFIG --data FILE``).

The config's candidate ``[[models]]``, ``[observation]``, ``[inference]`` and ``[instrument]`` (for the
Cooper-Nathans energy width at each point; never its hidden truth) are used exactly as a run uses them, and
the fit follows a run's sequence of updates so that a tasai run's own file gives that run's answer back:

* the points are taken in file order, in batches: the batches recorded in the file's provenance (a tasai
  NXtas file), else chunks of ``run.batch_size``; the engine is updated at every batch end once there are at
  least 3 points, with the run's random stream (``run.seed``);
* the background is a fitted parameter (issue 25.3); only when the data has a discovery part (points of phase
  ``grid`` or ``discovery``) and a model opts in with ``frozen_after_discovery = ["background"]`` is its
  background frozen where the run freezes it - after the last batch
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
from tasai.inference.likelihood import record_counts

DISCOVERY_PHASES = ("seed", "grid", "discovery")
#: at most this many engine updates for a table without batch provenance (<= 100 rows in batches of 5: as before)
MAX_TABLE_UPDATES = 20


def dataset(points: list[dict], cut) -> Dataset:
    """The points as a Dataset; H is each point's coordinate on the candidate set (``cut``: a :class:`Cut` or a
    :class:`tasai.physics.window.PathDomain`; NaN for a point on no part - callers refuse those first)."""
    from tasai.data.domain import locate
    from tasai.physics.window import PathDomain
    hkl = np.array([[p["h"], p["k"], p["l"]] for p in points], float).reshape(-1, 3)
    d = Dataset.empty()
    d.E = np.array([p["E"] for p in points], float)
    if not len(points):
        d.H = np.zeros(0)
    elif isinstance(cut, PathDomain):
        d.H = locate(cut, hkl, d.E)
    else:
        d.H = cut.H_of(hkl)
    d.hkl = hkl
    d.I = np.array([p["intensity"] for p in points], float)
    d.sigma = np.array([p["sigma"] for p in points], float)
    d.count_time = np.array([p["count_time"] for p in points], float)
    d.phase = [p["provenance"]["phase"] for p in points]
    d.falsification = np.array([bool(p["provenance"].get("is_falsification_probe")) for p in points], bool)
    ce = np.array([record_counts(p) for p in points], float).reshape(-1, 2)
    d.counts, d.exposure = ce[:, 0], ce[:, 1]
    return d


def batches(points: list[dict], batch_size: int) -> list[tuple[int, int]]:
    """(start, end) index ranges of the update batches (see the module doc)."""
    b = [p["provenance"].get("batch") for p in points]
    if points and all(isinstance(x, int) for x in b):
        cuts = [0] + [i for i in range(1, len(b)) if b[i] != b[i - 1]] + [len(b)]
    else:   # a table: chunks of batch_size, but never more than MAX_TABLE_UPDATES engine updates (10^4 rows
        # in chunks of 5 were 2000 full updates: more than 10 minutes for a fit nobody had replayed as a run)
        size = max(1, batch_size, math.ceil(len(points) / MAX_TABLE_UPDATES))
        cuts = list(range(0, len(points), size)) + [len(points)]
    return [(a, z) for a, z in zip(cuts[:-1], cuts[1:]) if z > a]


def phase_counts(phase: list[str]) -> dict[str, int]:
    """How many points each phase measured, in the order the phases first appear."""
    counts: dict[str, int] = {}
    for ph in phase:
        counts[ph] = counts.get(ph, 0) + 1
    return counts


def state_summary(state, decisive_ratio: float, groups=None, without=None) -> dict[str, Any]:
    """The summary's ``leader``, ``decisive``, ``evidence_ratio`` and per-model ``models`` (posterior, AIC,
    chi2 - the deviance where the data carry counts -, fitted parameters, ``quality``) of a fitted state, and
    what says how far to believe it (:func:`trust`); the empty values before any fit (``state`` None).  An
    infinite evidence ratio is written as 1e300 (JSON has no infinity); ``log10_evidence_ratio`` is the
    uncapped value and ``evidence_text`` the one to print (``log10 ratio > 10`` beyond 10^10).  ``groups``:
    a label per point (the scan or batch it belongs to) for the one-scan check."""
    from tasai.inference.weights import ratio_text
    out: dict[str, Any] = {"leader": None, "decisive": False, "evidence_ratio": None, "log10_evidence_ratio": None,
                           "evidence_text": None, "models": {}, "trust": None}
    if state is None:
        return out
    out["leader"] = state.leader
    out["decisive"] = bool(state.decisive(decisive_ratio))
    r = state.evidence_ratio
    out["evidence_ratio"] = float(r) if r is not None and math.isfinite(r) else (None if r is None else 1e300)
    lr = getattr(state, "log_evidence_ratio", None)
    out["log10_evidence_ratio"] = (float(lr) / math.log(10.0)) if lr is not None and math.isfinite(lr) else None
    out["evidence_text"] = ratio_text(lr if state.runner_up is not None else None)
    for name, fit in state.fits.items():
        out["models"][name] = {
            "posterior": float(state.posterior.get(name, 0.0)), "aic": float(state.aic.get(name, float("nan"))),
            "chi2": float(fit.chi2), "redchi": float(fit.redchi), "method": fit.method,
            "statistic": getattr(fit, "statistic", "chi2"), "quality": dict(getattr(fit, "quality", {}) or {}),
            "params": {p: {"value": float(fit.values[p]),
                           "stderr": float(fit.stderr.get(p, float("nan"))) if p in fit.free else 0.0,
                           "free": p in fit.free} for p in fit.values}}
    out["trust"] = trust(state, decisive_ratio, groups, without)
    return out


def trust(state, decisive_ratio: float, groups=None, without=None) -> dict[str, Any]:
    """When the leader's fit should not be believed, in plain lines (``warnings``) and as numbers:

    * its deviance (χ² without counts) per degree of freedom against the range expected if the model were
      right (``FitResult.quality``: exact Poisson moments at the fitted counts);
    * free parameters pinned at a bound;
    * points outside the model's reach (|signed residual| > 3) beyond what chance gives;
    * the likelihood used: how many points carry counts (Poisson) and how many are Gaussian;
    * ``decisive_rests_on``: with a decisive verdict, the groups (``groups``: scans of a data file, a run's
      batches) without which the leader's evidence over the runner-up would fall below ``decisive_ratio``:
      ``without`` maps a group to the ln evidence ratio with both models refitted without it
      (:meth:`tasai.inference.InferenceEngine.log_ratio_without`); without that map, each group's points are
      taken out of both fits' statistics without refitting (a quick estimate).  One group holding all the
      points is such a group too."""
    lead = state.leader
    f = state.fits[lead]
    q = dict(getattr(f, "quality", {}) or {})
    warn: list[str] = []
    stat = q.get("statistic", getattr(f, "statistic", "chi2"))
    word = {"deviance": "deviance", "chi2": "chi2", "mixed": "deviance + chi2"}.get(stat, stat)
    n = int(q.get("n", f.n))
    nc = int(q.get("n_counts", 0))
    if q and q.get("per_dof") is not None and None not in q.get("range", [None]):
        lo, hi = q["range"]
        if q["verdict"] == "above":
            warn.append(f"{lead}: {word} per degree of freedom {q['per_dof']:.3g} is above the {lo:.3g}-{hi:.3g} "
                        "expected if the model were right: it misses structure in the data, or the errors are "
                        "too small")
        elif q["verdict"] == "below":
            warn.append(f"{lead}: {word} per degree of freedom {q['per_dof']:.3g} is below the {lo:.3g}-{hi:.3g} "
                        "expected from counting alone: the errors (e.g. the systematic floor) are larger than "
                        "the scatter")
        k, e = int(q.get("n_outliers", 0)), float(q.get("expected_outliers", 0.0))
        if k > e + 3.0 * math.sqrt(max(e, 1e-12)) + 1.0:
            worst = ", ".join(f"point {w['index']} ({w['residual']:+.1f})" for w in q.get("worst", []))
            warn.append(f"{lead}: {k} of {n} points lie outside the model's reach (|residual| > 3, {e:.2g} expected"
                        f" by chance): {worst}")
    if f.at_bounds:
        warn.append(f"{lead}: {', '.join(f.at_bounds)} at a bound of the prior box: the interval is one-sided")
    if n and nc < n:
        warn.append(f"{n - nc} of {n} points carry no counts: Gaussian chi2 on their reported sigma there"
                    + (" (biased low at low counts)" if nc == 0 else ""))
    rests: list[str] = []
    ru = state.runner_up
    if ru is not None and state.decisive(decisive_ratio) and groups is not None:
        tl, tr = getattr(f, "terms", None), getattr(state.fits[ru], "terms", None)
        g = np.asarray(list(groups), dtype=object)
        if tl is not None and tr is not None and len(tl) == len(tr) == len(g):
            delta = 0.5 * (np.asarray(tr, float) - np.asarray(tl, float))   # ln-evidence each point adds
            base = float(state.log_evidence_ratio)
            need = math.log(decisive_ratio)
            labels = list(dict.fromkeys(g.tolist()))
            for lab in labels:
                if without is not None and str(lab) in without:
                    rest = float(without[str(lab)])
                else:
                    rest = base - float(np.sum(delta[g == lab]))
                if rest < need:
                    rests.append(str(lab))
            if rests:
                one = len(labels) == 1
                warn.append(f"decisive rests on {'the only scan' if one else 'one scan'}: without "
                            f"{', '.join(rests[:5])}{' ...' if len(rests) > 5 else ''} the evidence for {lead} over "
                            f"{ru} falls below {decisive_ratio:g}:1" + (" (all the data are one scan)" if one else ""))
    return {"leader": lead, "statistic": stat, "quality": q, "at_bounds": list(f.at_bounds),
            "n_counts": nc, "n_gaussian": n - nc, "decisive_rests_on": rests, "warnings": warn}


def scan_groups(points: list[dict]) -> list[str]:
    """A label per point naming the scan it came from: a facility file's file and scan number
    (``source``), else the run batch of its provenance, else ``data`` (one group)."""
    out = []
    for p in points:
        src = p.get("source") if isinstance(p.get("source"), dict) else {}
        b = (p.get("provenance") or {}).get("batch")
        if src.get("file") or src.get("scan") is not None:
            name = str(src.get("file") or "").rsplit("/", 1)[-1]
            out.append(name + (f" scan {src['scan']}" if src.get("scan") is not None and
                               str(src.get("scan")) not in name else ""))
        elif isinstance(b, int):
            out.append(f"batch {b}")
        else:
            out.append("data")
    return out


def summarise(state, cfg, data: Dataset, frozen: dict[str, float], extra: dict[str, Any],
              groups=None, without=None) -> dict[str, Any]:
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
                           **state_summary(state, cfg.stop.decisive_ratio, groups, without),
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
    from tasai.data.domain import experiment_domain, require_on_domain
    if not cfg.models:
        raise UsageError("models: tasai fit needs candidate [[models]] in the config")
    if len(points) < 3:
        raise UsageError(f"--data: {len(points)} points; a fit needs at least 3")
    progress = progress or (lambda msg: None)
    reg = registry or default_registry()
    cut = experiment_domain(cfg)
    require_on_domain(cut, [[p["h"], p["k"], p["l"]] for p in points], [p["E"] for p in points],
                      (data_info or {}).get("file") or "--data")
    model = model_from_config(cfg.instrument, cfg.window)
    data_all = dataset(points, cut)
    sig_e_all = np.asarray(model.sigma_e(data_all.hkl, data_all.E), float)
    n_unreach = int(np.sum(~np.isfinite(sig_e_all)))
    if n_unreach:
        progress(f"note: {n_unreach} of {len(points)} points are not reachable by the configured instrument: "
                 "no resolution broadening there")
    sig_e_all = np.nan_to_num(sig_e_all, nan=0.0)
    # the run's own inference stream (tasai.run.streams: child 2, "inference", of the run seed's SeedSequence),
    # so that a run's file is fitted with the same multi-start draws as the run
    inference_rng = np.random.default_rng(np.random.SeedSequence(cfg.run.seed).spawn(4)[2])
    engine = InferenceEngine(build_candidates(cfg, reg), cfg.inference, inference_rng,
                             explore=cfg.inference.explore, explore_polish=cfg.inference.explore_polish,
                             basin_dchi2=cfg.inference.basin_dchi2, systematic=cfg.instrument.noise.systematic)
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
        if bi == handoff_after and any("background" in m.frozen_after_discovery for m in engine.models):
            I = np.sort(data_all.I[:z])
            frozen = {"background": float(np.median(I[: max(1, len(I) // 2)]))}
            engine.freeze(frozen)
            progress(f"background frozen at {frozen['background']:.4g} after the {z} discovery points "
                     "(models with frozen_after_discovery)")
            if z >= 3:
                update(z, bi)
    if not frozen:
        progress("the background is fitted with the other parameters (no model freezes it)"
                 if handoff_after is not None else "no discovery part in the data: the background is fitted")
    lead = ""
    if state is not None:
        lead = f"leader {state.leader}"
    progress(f"fitted {len(points)} points in {len(ranges)} batches; {lead}")
    t = data_all.count_time
    move = float(np.nansum([p.get("move_time") or 0.0 for p in points]))
    info = dict(data_info or {})
    groups = scan_groups(points)
    without = None
    if state is not None and state.runner_up is not None and state.decisive(cfg.stop.decisive_ratio):
        without = engine.log_ratio_without(data_all, sig_e_all, groups)    # each scan left out, both refitted
    return summarise(state, cfg, data_all, frozen,
                     {"run_id": info.pop("run_id", f"fit-{cfg.run.name}"),
                      "time": {"science_s": float(np.sum(t)), "move_s": move, "total_s": float(np.sum(t)) + move},
                      "data": info}, groups=groups, without=without)
