"""``tasai bench ghost-optic``: posterior lock-in on a bright branch, weak optic falsifier (paper section 5.3.1,
Table 4, Supplementary S4-S5 / Table S5).

Every row runs the **real loop** (:func:`tasai.controller.run_experiment`) on ``examples/ghost_optic.toml``:
the same seed, candidates, refinement policy (pure Laplace refinement), sequencer, menu, batch size and
budget for every policy.  Policies differ only in the auditor:

* ``none``             no audit: physics refinement of the live models every batch;
* ``loggp``            ``loggp_only``: every batch is a bare Log-GP (``loggp``) exploration batch;
* ``max_disagreement`` the deterministic top-two falsification rule (2 menu probes injected per batch);
* ``llm``              the LLM committee on the same menu - skipped unless ``llm_members`` is given.

Metrics (notes section 7.7, :mod:`tasai.audit`): ``time_to_decisive`` (measurements incl. seeds at the first
batch end with leader = truth and leader/runner-up >= 100), ``wrong_leader_dwell``, ``falsification_fraction``
(batches with >= 1 point in the falsification region E >= 11, reached by injection or by exploration),
``success`` (decisive for the truth at the end).  The summary median of ``time_to_decisive`` is over the
successful runs (Supplementary S5 convention); ``success`` is k/n.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from . import BenchOutput
from ..errors import UsageError

NAME = "ghost-optic"
TRUE_MODEL = "M_B"
PAPER = {  # Table S5 (five seeds, batch 5, N = 30); the one-seed Table 4 is in the notes
    "none": {"time_to_decisive": 30, "wrong_leader_dwell": 25, "success": "2/5"},
    "loggp": {"time_to_decisive": 29, "wrong_leader_dwell": 15, "falsification_fraction": 0.75, "success": "5/5"},
    "max_disagreement": {"time_to_decisive": 9, "wrong_leader_dwell": 0, "falsification_fraction": 1.0,
                         "success": "5/5"},
    "llm": {"time_to_decisive": 9, "wrong_leader_dwell": 0, "falsification_fraction": 1.0, "success": "5/5"},
}
AUDITORS = {"none": "none", "loggp": "loggp_only", "max_disagreement": "max_disagreement", "llm": "llm_committee"}
EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    policies: list[str] = ["none", "loggp", "max_disagreement", "llm"]
    batch_size: int = Field(default=5, ge=1)
    budget: int = Field(default=30, ge=1)
    max_inject: int = Field(default=2, ge=0)
    decisive_ratio: float = Field(default=100.0, gt=1)
    falsification_e_min: float = Field(default=11.0, description="falsification region E >= this (meV)")
    config: str | None = Field(default=None, description="experiment TOML (default examples/ghost_optic.toml)")
    llm_members: list[dict[str, Any]] = Field(default_factory=list,
                                              description="audit.committee.members for the llm row (none: skipped)")
    overrides: list[str] = Field(default_factory=list, description="extra dotted config overrides for every row")


# ---------------------------------------------------------------------------------------------- shared runner


def load_example(name: str, path: str | None):
    """Raw TOML mapping of an example config (``path`` overrides the bundled example)."""
    from ..config import read_toml
    p = Path(path) if path else EXAMPLES / f"{name}.toml"
    if not p.is_file():
        raise UsageError(f"bench config {p} not found (pass --set config=PATH)")
    return read_toml(p)


def llm_skip_reason(committee=None) -> str | None:
    """Why an LLM row cannot run as configured (``committee``: the validated ``[audit.committee]``): no
    members, or a member that reports it cannot be called (:meth:`tasai.providers.Provider.check`: a missing
    API key names the variable to set, a missing CLI its executable) - a row whose every batch fell back to
    the deterministic rule would be that rule under another name.  None when the row can run."""
    if committee is None or not committee.members:
        return "skipped: no provider configured (pass --set 'llm_members=[{provider=\"anthropic\"}, ...]')"
    from ..providers import build_members
    providers, labels = build_members(committee)
    try:
        problems = [f"member {i} ({lab}): {why}" for i, (p, lab) in enumerate(zip(providers, labels))
                    if (why := p.check())]
    finally:
        for p in providers:
            p.close()
    return ("skipped: " + "; ".join(problems)) if problems else None


def llm_stats(events: list[dict[str, Any]]) -> dict[str, Any]:
    """What an LLM row's committee did, from the run's events: the members that answered (``provider:model``,
    as the providers report them), the calls, the fraction of replies that passed the contract, the audited
    batches, how many of them fell back to the deterministic rule, and the seconds per decision (the slower
    of the concurrent proposers plus the decider, averaged over the audited batches)."""
    calls = [e["data"] for e in events if e.get("type") == "llm_call"]
    audits = [e["data"] for e in events if e.get("type") == "audit"]
    members = sorted({f"{c.get('provider')}:{c.get('model')}" for c in calls})
    per_batch: dict[Any, dict[str, float]] = {}
    for c in calls:
        b = per_batch.setdefault(c.get("batch"), {"proposer": 0.0, "decider": 0.0})
        lat = float(c.get("latency_s") or 0.0)
        role = "decider" if c.get("role") == "decider" else "proposer"
        b[role] = (b[role] + lat) if role == "decider" else max(b[role], lat)
    s_per = (sum(b["proposer"] + b["decider"] for b in per_batch.values()) / len(per_batch)) if per_batch else None
    return {"llm_members": ", ".join(members) or "none answered", "llm_calls": len(calls),
            "llm_valid_fraction": (sum(bool(c.get("valid")) for c in calls) / len(calls)) if calls else 0.0,
            "llm_batches": len(audits), "llm_fallback_batches": sum(bool(a.get("fallback")) for a in audits),
            "llm_s_per_decision": s_per}


LLM_METRICS = ["llm_valid_fraction", "llm_fallback_batches", "llm_s_per_decision"]


def llm_notes(rows: list[dict[str, Any]]) -> list[str]:
    """One note per LLM row set, stating the providers and models that ran and how often the rule stood in."""
    llm = [r for r in rows if "llm_members" in r]
    if not llm:
        return []
    members = sorted({m for r in llm for m in r["llm_members"].split(", ")})
    calls = sum(r["llm_calls"] for r in llm)
    valid = sum(r["llm_valid_fraction"] * r["llm_calls"] for r in llm)
    fb, nb = sum(r["llm_fallback_batches"] for r in llm), sum(r["llm_batches"] for r in llm)
    spd = [r["llm_s_per_decision"] for r in llm if r.get("llm_s_per_decision") is not None]
    per = f"; {float(np.median(spd)):.1f} s per decision (median over runs)" if spd else ""
    return [f"llm: providers/models {', '.join(members)}; {calls} calls, {valid / calls if calls else 0:.0%} valid "
            f"replies; {fb} of {nb} audited batches fell back to the deterministic rule{per}"]


def policy_setup(bench: str, protocol, raw: dict[str, Any], auditors: dict[str, str]
                 ) -> tuple[list[str], dict[str, list[str]], dict[str, str]]:
    """The overrides every row shares, the per-policy auditor overrides, and the skipped rows (an LLM row
    without configured members).  Configured LLM members are written into ``raw``'s committee."""
    common = [f"run.batch_size={protocol.batch_size}", f"run.budget={protocol.budget}",
              f"audit.max_inject={protocol.max_inject}", f"stop.decisive_ratio={protocol.decisive_ratio}",
              *protocol.overrides]
    skipped: dict[str, str] = {}
    pov: dict[str, list[str]] = {}
    for pol in protocol.policies:
        if pol not in auditors:
            raise UsageError(f"bench.{bench}.policies: unknown policy {pol!r}; choose from {list(auditors)}")
        pov[pol] = [f"audit.auditor={auditors[pol]}"]
        if pol == "llm":
            if protocol.llm_members:   # validated like any config (errors name the member and key, exit 2)
                from ..config import load_config
                raw.setdefault("audit", {}).setdefault("committee", {})["members"] = protocol.llm_members
                cfg, _ = load_config(data=raw, overrides=[*common, *pov[pol]])
                why = llm_skip_reason(cfg.audit.committee)
            else:
                why = llm_skip_reason(None)
            if why:
                skipped[pol] = why
    return common, pov, skipped


def run_rows(raw: dict[str, Any], policy_overrides: dict[str, list[str]], seeds, progress: Callable[[str], None],
             metrics_fn: Callable[[list[dict], Any], dict[str, Any]], common: list[str],
             skipped: dict[str, str]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Run every (policy, seed) through the controller; return metric rows and per-run traces."""
    from ..config import load_config
    from ..controller import run_experiment
    rows, traces = [], {}
    for pol, ov in policy_overrides.items():
        if pol in skipped:
            continue
        for seed in seeds:
            cfg, _ = load_config(data=raw, overrides=[f"run.seed={seed}", *common, *ov])
            t0 = time.perf_counter()
            res = run_experiment(cfg)
            wall = time.perf_counter() - t0
            m = metrics_fn(res.history, cfg)
            row = {"policy": pol, "seed": seed, **m, "wall_s": wall}
            if cfg.audit.auditor == "llm_committee":
                row.update(llm_stats(res.events))
            rows.append(row)
            traces.setdefault(pol, {})[str(seed)] = [
                {"n": h["n_measurements"], "leader": h["leader"], "posterior": h["posterior"], "mode": h["mode"],
                 "injected": h["injected"], "points": [[p["H"], p["E"], p["phase"]] for p in h["points"]]}
                for h in res.history]
            ttd = m.get("time_to_decisive")
            progress(f"{pol} seed {seed}: decisive at {ttd if ttd is not None else 'never'}, dwell "
                     f"{m.get('wrong_leader_dwell')}, final P(true) {m.get('final_p_true', float('nan')):.3g} "
                     f"({wall:.1f} s)")
    return rows, traces


def region_flagged(history: list[dict], region, menu_flags_only: bool = False) -> list[dict]:
    """A copy of the history whose points inside ``region(H, E)`` are flagged as falsification probes (the
    paper counts falsification-region measurements however they were reached).  With ``menu_flags_only``
    a planner flag counts only on an injected menu probe (``phase == "audit"``): an exploration pick the
    planner labelled for the router's coverage counts only if it is inside ``region``."""
    out = []
    for h in history:
        pts = []
        for p in h["points"]:
            inside = bool(region(np.array([p["H"]]), np.array([p["E"]]))[0])
            flag = bool(p.get("is_falsification_probe")) and (not menu_flags_only or p.get("phase") == "audit")
            pts.append({**p, "is_falsification_probe": flag or inside})
        out.append({**h, "points": pts})
    return out


def ttd_over_successes(rows: list[dict]) -> None:
    """Supplementary S5 convention: time to decisive summarised over successful runs only."""
    for r in rows:
        if not r.get("success"):
            r["time_to_decisive"] = None


def plot_traces(output, path: str, truth: str, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    extra = output.get("extra", {}) if isinstance(output, dict) else output.extra   # the JSON doc or a BenchOutput
    traces = extra.get("traces", {})
    pols = list(traces)
    if not pols:
        raise UsageError("nothing to plot: every policy was skipped")
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for k, pol in enumerate(pols):
        col = f"C{k}"
        for s, tr in traces[pol].items():
            n = [t["n"] for t in tr]
            p = [t["posterior"].get(truth, np.nan) for t in tr]
            axes[0].plot(n, p, "-o", color=col, ms=3, alpha=0.7, label=pol if s == next(iter(traces[pol])) else None)
        first = traces[pol][next(iter(traces[pol]))]
        for t in first:
            for H, E, ph in t["points"]:
                axes[1].plot(t["n"], E, "D" if ph == "audit" else "o", color=col, ms=3, alpha=0.6)
    axes[0].set_xlabel("measurements")
    axes[0].set_ylabel(f"P({truth})")
    axes[0].set_ylim(-0.02, 1.02)
    axes[0].legend()
    axes[1].set_xlabel("measurements (batch end)")
    axes[1].set_ylabel("E of measured points (meV), first seed")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- ghost optic


def _metrics(protocol: Protocol):
    from ..audit import audit_metrics, falsification_fraction

    def region(H, E):
        return np.asarray(E) >= protocol.falsification_e_min

    def fn(history, cfg):
        m = audit_metrics(history, TRUE_MODEL, protocol.decisive_ratio)
        m["falsification_fraction"] = falsification_fraction(region_flagged(history, region))
        m["injected_fraction"] = float(np.mean([bool(h["injected"]) for h in history if h.get("phase") != "seed"]
                                               or [0.0]))
        return m
    return fn


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    from ..noise import describe
    from ..config import load_config
    raw = load_example("ghost_optic", protocol.config)
    common, pov, skipped = policy_setup("ghost-optic", protocol, raw, AUDITORS)
    rows, traces = run_rows(raw, pov, seeds, progress, _metrics(protocol), common, skipped)
    ttd_over_successes(rows)
    cfg, _ = load_config(data=raw, overrides=common)
    notes = [
        "every row runs tasai.controller.run_experiment on examples/ghost_optic.toml; policies differ only in the "
        "auditor (same seed points, models, refinement, sequencer, menu, batch size and budget)",
        "refinement = info_rate with contrast_weight 0 (pure Laplace refinement), so the audit channel is the only "
        "falsification mechanism compared",
        f"falsification region E >= {protocol.falsification_e_min:g} meV; time_to_decisive is the median over "
        "successful runs (Supplementary S5 convention)",
        "simulated noise uses the true intensity as I_ref; the planner's sigma uses the leader's prediction",
    ]
    notes += llm_notes(rows)
    return BenchOutput(runs=rows, noise_model=describe(cfg.instrument.noise),
                       metrics=["time_to_decisive", "decisive_first_batch", "wrong_leader_dwell", "falsification_fraction", "final_p_true",
                                "n_measurements", *LLM_METRICS],
                       skipped=skipped, notes=notes, extra={"traces": traces})


def plot(output, path: str) -> None:
    plot_traces(output, path, TRUE_MODEL, "ghost-optic ablation: P(M_B) and measured energies")
