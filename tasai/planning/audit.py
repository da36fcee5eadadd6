"""Shared audit helpers: posterior summaries, the deterministic audit rules, the loop-state ->
:class:`~tasai.messages.AuditRequest` builder, and the audit-benchmark metrics.

Everything here is a pure function of its arguments (no clock, no randomness), so an audit decision is
reproducible from the logged request alone and a resumed run makes the same choices.

**Deterministic rules** (notes §7.6, Supplementary S5).  All of them share one action space: a mode
(``loggp_active`` or ``physics``) plus up to ``request.max_inject`` ids from the request's candidate menu,
which the controller measures first; the mode fills the rest of the batch.

* ``none``: always ``physics``, no injection (the refinement-only baseline).
* ``loggp_only``: always ``loggp_active``, no injection (the bare Log-GP baseline).
* ``max_disagreement``: rank the menu by (falsification probe first, G of the leader against the
  runner-up, z, score) and inject the top rows; mode ``physics`` unless told to share the router's mode.
* ``max_disagreement_all``: the same ranking with G = the maximum over every live competitor.
* ``hybrid_router``: no injection; the mode from :func:`router_mode`.

**Metrics** (notes §7.7) work on the controller's per-batch history: a list of dicts with at least
``n_measurements``, ``batch_size``, ``posterior``, ``leader`` and ``points`` (each with ``H``, ``E``,
``phase``, ``is_falsification_probe``).  A batch whose points are all ``phase == "seed"`` is the seed
batch: it counts towards measurement totals but is not a decision batch (no dwell, not in fractions).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.messages import AuditDecision, AuditRequest, CandidateMenu, MenuItem, RecentPoint

ENTROPY_FLOOR = 1e-12
LOGGP_PHASES = frozenset({"discovery", "grid"})
PHYSICS_PHASES = frozenset({"physics", "refinement"})
RULES = ("none", "loggp_only", "max_disagreement", "max_disagreement_all", "hybrid_router")


# ---------------------------------------------------------------------------------------------- posterior


def ranked(posterior: Mapping[str, float]) -> list[tuple[str, float]]:
    """Models by descending posterior weight (ties broken by name, so the order is deterministic)."""
    return sorted(((str(k), float(v)) for k, v in posterior.items()), key=lambda kv: (-kv[1], kv[0]))


def entropy(posterior: Mapping[str, float]) -> float:
    """Natural-log Shannon entropy of the model weights, each weight floored at 1e-12 (notes §7.7)."""
    p = np.maximum(np.asarray(list(posterior.values()), float), ENTROPY_FLOOR)
    return float(-np.sum(p * np.log(p))) if p.size else 0.0


def margin(posterior: Mapping[str, float]) -> float:
    """p1 - p2 of the two largest weights (1.0 for a single model)."""
    r = ranked(posterior)
    if not r:
        return 0.0
    return r[0][1] - (r[1][1] if len(r) > 1 else 0.0)


def evidence_ratio(posterior: Mapping[str, float]) -> float:
    """Leader / runner-up posterior (inf when the runner-up has zero weight or there is one model)."""
    r = ranked(posterior)
    if len(r) < 2:
        return math.inf
    return r[0][1] / r[1][1] if r[1][1] > 0 else math.inf


# ---------------------------------------------------------------------------------------------- rules


@dataclass(frozen=True)
class RouterThresholds:
    """The hybrid router of Supplementary S5 / notes §7.6, with the paper's values as defaults."""
    min_run_points: int = 2
    forced_interval: int = 6
    entropy_min: float = 0.20
    coverage_min: float = 0.10
    margin_min: float = 0.35


class RouterOptions(BaseModel):
    """Thresholds of the hybrid router (Supplementary S5 values)."""
    model_config = ConfigDict(extra="forbid")
    min_run_points: int = Field(default=2, ge=1, description="hold a mode for at least this many measurements")
    forced_interval: int = Field(default=6, ge=1, description="force loggp_active after this many points without it")
    entropy_min: float = Field(default=0.20, ge=0, description="loggp_active when posterior entropy (nats) >= this")
    coverage_min: float = Field(default=0.10, ge=0, le=1, description="loggp_active when falsification coverage < this")
    margin_min: float = Field(default=0.35, ge=0, le=1, description="loggp_active when p1 - p2 < this")

    def thresholds(self) -> RouterThresholds:
        return RouterThresholds(**self.model_dump())


def mode_run_length(request: AuditRequest) -> int:
    """Measurements made in the current mode run, derived from the request only.

    Uses ``request.mode_run_length`` when the request carries it; otherwise counts the trailing recent
    points that do not belong to the other mode (Log-GP points have phase ``discovery``/``grid``, physics
    points ``physics``/``refinement``; injected ``audit`` points belong to the batch they ran in; a seed
    point ends the run).  Before any audited batch (``last_mode`` None) the run is ``physics`` with
    length ``batch_size``, as in the reference router."""
    explicit = getattr(request, "mode_run_length", None)
    if explicit is not None:
        return int(explicit)
    if request.last_mode is None:
        return int(request.batch_size)
    other = PHYSICS_PHASES if request.last_mode == "loggp_active" else LOGGP_PHASES
    n = 0
    for p in reversed(request.recent):
        if p.phase in other or p.phase == "seed":
            break
        n += 1
    return n


def router_mode(request: AuditRequest, th: RouterThresholds = RouterThresholds()) -> tuple[str, str]:
    """(mode, reason) of the deterministic hybrid router.

    1. hold the current mode until it has run ``min_run_points`` measurements;
    2. force ``loggp_active`` whenever ``points_since_loggp >= forced_interval``;
    3. ``loggp_active`` if entropy >= entropy_min, or coverage < coverage_min, or margin < margin_min;
    4. otherwise ``physics``.
    A mode not in ``request.allowed_modes`` is never returned (the other one is used, with the reason)."""
    last = request.last_mode or "physics"
    run = mode_run_length(request)
    if run < th.min_run_points:
        mode, why = last, f"hold {last}: run length {run} < {th.min_run_points}"
    elif request.points_since_loggp >= th.forced_interval:
        mode, why = "loggp_active", f"forced: {request.points_since_loggp} points since the last Log-GP batch"
    elif request.entropy >= th.entropy_min:
        mode, why = "loggp_active", f"entropy {request.entropy:.3f} >= {th.entropy_min}"
    elif request.coverage < th.coverage_min:
        mode, why = "loggp_active", f"coverage {request.coverage:.3f} < {th.coverage_min}"
    elif request.margin < th.margin_min:
        mode, why = "loggp_active", f"margin {request.margin:.3f} < {th.margin_min}"
    else:
        mode, why = "physics", (f"entropy {request.entropy:.3f}, coverage {request.coverage:.3f}, "
                                f"margin {request.margin:.3f}: refine")
    return _allowed(mode, why, request)


def _allowed(mode: str, why: str, request: AuditRequest) -> tuple[str, str]:
    if mode in request.allowed_modes or not request.allowed_modes:
        return mode, why
    alt = request.allowed_modes[0]
    return alt, f"{why}; {mode} not allowed, using {alt}"


def item_contrast(item: MenuItem, competitor: str | None) -> float:
    """G of the leader against ``competitor`` (None = the largest over all competitors on the row)."""
    if not item.G:
        return 0.0
    if competitor is None:
        return max(item.G.values())
    return float(item.G.get(competitor, 0.0))


def rank_menu(menu: CandidateMenu, competitor: str | None) -> list[MenuItem]:
    """Menu rows ranked as the max-disagreement rules rank them: falsification probes first, then by
    contrast G (against ``competitor``, or the max over competitors when None), then score, then id."""
    return sorted(menu.items, key=lambda it: (not it.is_falsification_probe, -item_contrast(it, competitor),
                                              -it.score, it.id))


def choose_injections(request: AuditRequest, competitor: str | None, min_g: float = 0.0,
                      n: int | None = None) -> list[MenuItem]:
    """The top ``n`` (default ``max_inject``, never more than the batch) ranked rows with G > ``min_g``."""
    cap = min(request.max_inject, request.batch_size) if n is None else min(n, request.max_inject,
                                                                           request.batch_size)
    rows = [it for it in rank_menu(request.menu, competitor) if item_contrast(it, competitor) > min_g]
    return rows[:max(cap, 0)]


def runner_up_of(request: AuditRequest) -> str | None:
    """The runner-up the menu was built against: its first competitor, else the posterior's second."""
    if request.menu.competitors:
        return request.menu.competitors[0]
    r = ranked(request.posterior)
    return r[1][0] if len(r) > 1 else None


def decide_rule(request: AuditRequest, rule: str, *, mode_rule: str = "physics", min_g: float = 0.0,
                thresholds: RouterThresholds = RouterThresholds(), auditor: str | None = None) -> AuditDecision:
    """The decision of one deterministic rule (see the module docstring)."""
    name = auditor or rule
    if rule == "none":
        mode, why = _allowed("physics", "refinement only (no audit)", request)
        return AuditDecision(mode=mode, inject_ids=[], reason=why, auditor=name)
    if rule == "loggp_only":
        mode, why = _allowed("loggp_active", "bare Log-GP exploration every batch", request)
        return AuditDecision(mode=mode, inject_ids=[], reason=why, auditor=name)
    if rule == "hybrid_router":
        mode, why = router_mode(request, thresholds)
        return AuditDecision(mode=mode, inject_ids=[], reason=why, auditor=name)
    if rule in ("max_disagreement", "max_disagreement_all"):
        comp = runner_up_of(request) if rule == "max_disagreement" else None
        rows = choose_injections(request, comp, min_g=min_g)
        if mode_rule == "hybrid_router":
            mode, mwhy = router_mode(request, thresholds)
        else:
            mode, mwhy = _allowed("physics", "physics fills the batch", request)
        versus = f"runner-up {comp}" if comp else "all competitors"
        if rows:
            desc = ", ".join(f"{it.id} (G={item_contrast(it, comp):.3g}{', falsifier' if it.is_falsification_probe else ''})"
                             for it in rows)
            why = f"max disagreement of {request.menu.leader} vs {versus}: {desc}; {mwhy}"
        else:
            why = f"no menu row separates {request.menu.leader} from {versus} (G > {min_g}); {mwhy}"
        return AuditDecision(mode=mode, inject_ids=[it.id for it in rows], reason=why[:500], auditor=name)
    raise ValueError(f"unknown deterministic rule {rule!r}; choose one of {', '.join(RULES)}")


def deterministic_choice(request: AuditRequest, rule: str = "max_disagreement") -> AuditDecision:
    """The decision of a deterministic rule with its default options; the LLM committee's fallback."""
    return decide_rule(request, rule)


def validate_decision(decision: AuditDecision, request: AuditRequest) -> AuditDecision:
    """Defensive check used by auditors: mode allowed, ids on the menu, unique, at most max_inject."""
    ids = {it.id for it in request.menu.items}
    bad = [i for i in decision.inject_ids if i not in ids]
    if bad:
        raise ValueError(f"auditor {decision.auditor}: ids {bad} are not on menu {request.menu.id}")
    if len(set(decision.inject_ids)) != len(decision.inject_ids):
        raise ValueError(f"auditor {decision.auditor}: duplicate ids {decision.inject_ids}")
    if len(decision.inject_ids) > request.max_inject:
        raise ValueError(f"auditor {decision.auditor}: {len(decision.inject_ids)} ids > max_inject {request.max_inject}")
    if request.allowed_modes and decision.mode not in request.allowed_modes:
        raise ValueError(f"auditor {decision.auditor}: mode {decision.mode} not in {request.allowed_modes}")
    return decision


# ---------------------------------------------------------------------------------------------- requests


def in_falsification_region(H, E, families) -> np.ndarray:
    """Bool mask: points inside any configured family with ``falsification = true``."""
    H = np.asarray(H, float).reshape(-1)
    E = np.asarray(E, float).reshape(-1)
    out = np.zeros(len(E), bool)
    for f in families or ():
        if f.falsification:
            out |= (H >= f.h_min) & (H <= f.h_max) & (E >= f.e_min) & (E <= f.e_max)
    return out


def data_coverage(data, families) -> float:
    """Fraction of measurements inside the falsification region(s).  Without configured falsification
    families, the fraction of measurements flagged as falsification probes."""
    n = len(data)
    if n == 0:
        return 0.0
    if any(f.falsification for f in (families or ())):
        return float(np.mean(in_falsification_region(data.H, data.E, families)))
    return float(np.mean(np.asarray(data.falsification, bool)))


def ambiguity_line(posterior: Mapping[str, float], coverage: float, menu: CandidateMenu | None = None,
                   families=None, decisive_ratio: float = 100.0) -> str:
    """One line describing the current ambiguity, generated from loop state (never from the truth)."""
    r = ranked(posterior)
    if not r:
        return "no candidate models"
    parts = [f"leader {r[0][0]} (p={r[0][1]:.3g})"]
    if len(r) > 1:
        ratio = evidence_ratio(posterior)
        parts.append(f"runner-up {r[1][0]} (p={r[1][1]:.3g}), evidence ratio "
                     f"{'inf' if math.isinf(ratio) else f'{ratio:.3g}'} (decisive at {decisive_ratio:g})")
        others = [f"{n} (p={p:.2g})" for n, p in r[2:] if p >= 1e-4]
        if others:
            parts.append("other live models " + ", ".join(others))
    fams = [f.name for f in (families or ()) if f.falsification]
    where = f" [{', '.join(fams)}]" if fams else ""
    parts.append(f"{100 * coverage:.0f}% of points in the falsification region{where}")
    if menu is not None:
        nf = sum(1 for it in menu.items if it.is_falsification_probe)
        parts.append(f"{nf} of {len(menu.items)} menu rows are falsification probes")
    return "; ".join(parts)


def make_audit_request(*, run_id: str, batch: int, batch_size: int, data, budget: int, max_inject: int,
                       posterior: Mapping[str, float], menu: CandidateMenu, window: Mapping[str, Sequence[float]],
                       families=None, allowed_modes: Sequence[str] = ("loggp_active", "physics"),
                       last_mode: str | None = None, last_reason: str | None = None,
                       points_since_loggp: int = 0, scenario: str = "generic", n_recent: int = 20,
                       last_violation: str | None = None, decisive_ratio: float = 100.0) -> AuditRequest:
    """Build the request an auditor sees from loop state (``data`` is a :class:`tasai.planning.policy.Dataset`).

    ``max_inject`` is capped at the batch size.  The request holds no truth: only measured data, the
    posterior, the menu and the limits."""
    cov = data_coverage(data, families)
    n = len(data)
    lo = max(0, n - n_recent)
    recent = [RecentPoint(h=float(data.hkl[i, 0]), k=float(data.hkl[i, 1]), l=float(data.hkl[i, 2]),
                          E=float(data.E[i]), intensity=float(data.I[i]), sigma=float(data.sigma[i]),
                          phase=str(data.phase[i])) for i in range(lo, n)]
    post = {str(k): float(v) for k, v in posterior.items()}
    return AuditRequest(
        run_id=run_id, batch=batch, batch_size=batch_size, n_measurements=n, budget=budget,
        max_inject=min(max_inject, batch_size), allowed_modes=list(allowed_modes), last_mode=last_mode,
        last_reason=last_reason, points_since_loggp=points_since_loggp, posterior=post,
        entropy=entropy(post), margin=margin(post), coverage=cov,
        ambiguity=ambiguity_line(post, cov, menu, families, decisive_ratio), scenario=scenario,
        window={k: [float(v[0]), float(v[1])] for k, v in window.items()}, recent=recent, menu=menu,
        last_violation=last_violation)


# ---------------------------------------------------------------------------------------------- metrics


def is_seed_batch(h: Mapping[str, Any]) -> bool:
    pts = h.get("points") or []
    if h.get("phase") == "seed":
        return True
    return bool(pts) and all(p.get("phase") == "seed" for p in pts)


def _decision_batches(history: Iterable[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    return [h for h in history if not is_seed_batch(h)]


def _ratio(h: Mapping[str, Any]) -> float:
    r = h.get("evidence_ratio")
    if r is None:
        return evidence_ratio(h.get("posterior") or {})
    return float(r)


def _leader(h: Mapping[str, Any]) -> str | None:
    if h.get("leader") is not None:
        return h["leader"]
    r = ranked(h.get("posterior") or {})
    return r[0][0] if r else None


def decisive_at(h: Mapping[str, Any], truth: str, ratio: float) -> bool:
    return _leader(h) == truth and _ratio(h) >= ratio


def time_to_decisive(history: Sequence[Mapping[str, Any]], truth: str, ratio: float = 100.0) -> int | None:
    """Measurement count (seeds included) at the end of the first batch whose leader is the truth with
    leader/runner-up >= ``ratio``; None if never.  Checked at batch ends only (the seed batch included:
    a seed that is already decisive counts)."""
    for h in history:
        if decisive_at(h, truth, ratio):
            return int(h["n_measurements"])
    return None


def decisive_first_batch(history: Sequence[Mapping[str, Any]], truth: str, ratio: float = 100.0) -> bool:
    """Decisive for the truth at the end of the first batch after the seed (the least the protocol allows,
    or earlier); a per-run yes/no, so the summary's k/n shows every run, where a median would hide one."""
    first = next(iter(_decision_batches(history)), None)
    t = time_to_decisive(history, truth, ratio)
    return first is not None and t is not None and t <= int(first["n_measurements"])


def wrong_leader_dwell(history: Sequence[Mapping[str, Any]], truth: str) -> int:
    """Sum of batch sizes of the (non-seed) batches whose post-batch leader is not the truth."""
    return int(sum(int(h["batch_size"]) for h in _decision_batches(history) if _leader(h) != truth))


def _batch_flagged(h: Mapping[str, Any]) -> bool:
    if any(bool(p.get("is_falsification_probe")) for p in (h.get("points") or [])):
        return True
    return bool(h.get("falsification_probe"))


def falsification_fraction(history: Sequence[Mapping[str, Any]]) -> float:
    """(Non-seed) batches holding >= 1 point flagged ``is_falsification_probe``, over all such batches."""
    b = _decision_batches(history)
    return float(np.mean([_batch_flagged(h) for h in b])) if b else 0.0


def _points(history: Iterable[Mapping[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    H, E = [], []
    for h in history:
        for p in h.get("points") or []:
            H.append(float(p["H"]))
            E.append(float(p["E"]))
    return np.asarray(H, float), np.asarray(E, float)


def region_hit_fraction(history: Sequence[Mapping[str, Any]], region: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> float:
    """(Non-seed) batches holding >= 1 point with ``region(H, E)`` true, over all such batches.  With the
    bilayer's optic region this is the optic-hit fraction."""
    b = _decision_batches(history)
    if not b:
        return 0.0
    hits = []
    for h in b:
        H, E = _points([h])
        hits.append(bool(len(E)) and bool(np.any(region(H, E))))
    return float(np.mean(hits))


def coverage(history: Sequence[Mapping[str, Any]], region: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> float:
    """Fraction of all measurements (seeds included) inside ``region``."""
    H, E = _points(history)
    return float(np.mean(region(H, E))) if len(E) else 0.0


def success(history: Sequence[Mapping[str, Any]], truth: str, ratio: float = 100.0) -> bool:
    """Decisive for the truth at the end of the run."""
    return bool(history) and decisive_at(history[-1], truth, ratio)


def final_posterior(history: Sequence[Mapping[str, Any]], name: str) -> float:
    return float((history[-1].get("posterior") or {}).get(name, 0.0)) if history else 0.0


def audit_metrics(history: Sequence[Mapping[str, Any]], truth: str, ratio: float = 100.0) -> dict[str, Any]:
    """The common audit-benchmark metrics of one run."""
    return {
        "time_to_decisive": time_to_decisive(history, truth, ratio),
        "decisive_first_batch": decisive_first_batch(history, truth, ratio),
        "wrong_leader_dwell": wrong_leader_dwell(history, truth),
        "falsification_fraction": falsification_fraction(history),
        "success": success(history, truth, ratio),
        "final_p_true": final_posterior(history, truth),
        "n_measurements": int(history[-1]["n_measurements"]) if history else 0,
    }
