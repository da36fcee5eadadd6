"""``tasai bench ghost-optic``: posterior lock-in on a bright branch, weak optic falsifier (paper section 5.3.1,
Table 4, Supplementary S4-S5 / Table S5).

Every row runs the **real loop** (:func:`tasai.run.controller.run_experiment`) on ``examples/ghost_optic.toml``:
the same seed, candidates, refinement policy (pure Laplace refinement), sequencer, menu, batch size and
budget for every policy.  Policies differ only in the auditor:

* ``none``             no audit: physics refinement of the live models every batch;
* ``loggp``            ``loggp_only``: every batch is a bare Log-GP (``loggp``) exploration batch;
* ``max_disagreement`` the deterministic top-two falsification rule (2 menu probes injected per batch);
* ``llm``              the LLM committee on the same menu - skipped unless ``llm_members`` is given.

Metrics (notes section 7.7, :mod:`tasai.planning.audit`): ``time_to_decisive`` (measurements incl. seeds at the first
batch end with leader = truth and leader/runner-up >= 100), ``wrong_leader_dwell``, ``falsification_fraction``
(batches with >= 1 point in the falsification region E >= 11, reached by injection or by exploration),
``success`` (decisive for the truth at the end).  The summary median of ``time_to_decisive`` is over the
successful runs (Supplementary S5 convention); ``success`` is k/n.

Seeds (``seeds``): the headline (``prior``) keeps the example's seed columns and count but places their
energies at the quantiles of the peak the candidates' priors predict (:func:`prior_seed_energies`); the
paper's seeds, symmetric about the true E_ac, are the labelled variant ``--set seeds=paper``.  Each run also
gets ``design_nats`` - the evidence for the truth that the points it measured can carry (noise-free truth,
every candidate refitted: :func:`design_evidence`, a diagnostic from the truth) - which is the computed
reason printed for the ``none`` row's figure.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput
from tasai.errors import UsageError

NAME = "ghost-optic"
PARALLEL_SEEDS = True   # runs go through tasai.bench.parallel.run_map (run_rows)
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
#: the benchmark designer's prompt hints (labelled variants only; the default prompts ship hints/generic.j2)
DESIGNER_HINTS = Path(__file__).resolve().parent / "designer_hints"
#: bench -> its designer hint (DESIGNER_HINTS / "hints" / NAME.j2)
DESIGNER_HINT = {"ghost-optic": "ghost_optic", "bilayer": "bilayer", "trap": "trap", "pilot": "afm_gap"}
#: the name of the llm row when it runs with the designer's hint (never the headline "llm")
DESIGNER_ROW = "llm_designer_hint"
LLM_HINT_FIELD = Field(default="generic", description="the llm row's prompt hint: 'generic' (the shipped one, "
                       "what a user knows before the experiment: the headline) or 'designer' (the benchmark "
                       "designer's hint from tasai/bench/designer_hints: a labelled variant, row "
                       "llm_designer_hint)")

RIVAL_FIELD = Field(default="free", description="rival hypotheses: 'free' (their unknowns free within the "
                    "example's priors, not centred on the truth: the headline) or 'fixed' (the paper's protocol: "
                    "fixed at the truth's values, a labelled variant)")


def llm_hint_overrides(bench: str, hint: str) -> tuple[str, list[str]]:
    """The llm row's name and its config overrides for the protocol's ``llm_hint``: ``generic`` keeps the
    shipped prompts (row ``llm``); ``designer`` points ``audit.committee.templates`` at
    :data:`DESIGNER_HINTS` and ``audit.scenario`` at the bench's hint (row :data:`DESIGNER_ROW`)."""
    if hint == "generic":
        return "llm", ['audit.scenario="generic"']
    if hint == "designer":
        return DESIGNER_ROW, [f'audit.scenario="{DESIGNER_HINT[bench]}"',
                              f'audit.committee.templates="{DESIGNER_HINTS.as_posix()}"']
    raise UsageError(f"bench.{bench}.llm_hint: {hint!r}; use generic (the shipped prompt hint, the headline) or "
                     f"designer (the benchmark designer's hint, a labelled variant)")


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    policies: list[str] = ["none", "loggp", "max_disagreement", "llm"]
    batch_size: int = Field(default=5, ge=1)
    budget: int = Field(default=30, ge=1)
    max_inject: int = Field(default=2, ge=0)
    decisive_ratio: float = Field(default=100.0, gt=1)
    falsification_e_min: float = Field(default=11.0, description="falsification region E >= this (meV)")
    seeds: str = Field(default="prior", description="seed rule: 'prior' (energies from the candidates' priors, "
                       "the headline) or 'paper' (the paper's seeds, symmetric about the true E_ac: a labelled "
                       "variant)")
    decisive_by: int = Field(default=9, ge=1, description="decisive_by_N: decisive at or before N measurements")
    rival: str = RIVAL_FIELD
    config: str | None = Field(default=None, description="experiment TOML (default examples/ghost_optic.toml)")
    llm_members: list[dict[str, Any]] = Field(default_factory=list,
                                              description="audit.committee.members for the llm row (none: skipped)")
    llm_hint: str = LLM_HINT_FIELD
    overrides: list[str] = Field(default_factory=list, description="extra dotted config overrides for every row")


# ---------------------------------------------------------------------------------------------- shared runner


def load_example(name: str, path: str | None):
    """Raw TOML mapping of an example config (``path`` overrides the bundled example)."""
    from tasai.config import read_toml
    p = Path(path) if path else EXAMPLES / f"{name}.toml"
    if not p.is_file():
        raise UsageError(f"bench config {p} not found (pass --set config=PATH)")
    return read_toml(p)


#: entropy of the generator that samples the candidates' priors for the seed energies (a protocol constant:
#: the seeds are part of the design, the same for every run seed, and drawn from no run's streams)
PRIOR_SEED_ENTROPY = 20261216


def prior_seed_energies(cfg, H: float, n: int, draws: int = 2000) -> list[float]:
    """Energies of ``n`` seed points at ``H`` from the candidates' priors - never the truth.

    ``draws`` prior draws: a candidate by its prior probability, its free parameters from their Gaussian
    priors (uniform over the bounds when a parameter has none) clipped to the bounds, fixed ones at their
    values; each draw's predicted intensity over the window's energy grid at ``H`` gives its peak energy
    (the argmax), and the seeds sit at the (k - 1/2)/n quantiles of those peaks (k = 1..n): where the
    candidates, before any data, expect the bright branch, spread over their prior uncertainty."""
    from tasai.inference import build_candidates
    from tasai.physics.window import Cut, make_candidates
    models = build_candidates(cfg)
    from tasai.run.streams import RunStreams
    rng = RunStreams(PRIOR_SEED_ENTROPY).scenario_rng()
    cut = Cut.from_config(cfg.window)
    E = np.linspace(cfg.window.e_min, cfg.window.e_max, max(cfg.window.n_e, 2))
    c = make_candidates(cut, np.full(len(E), float(H)), E, None)
    pri = np.array([m.prior for m in models], float)
    which = rng.choice(len(models), size=draws, p=pri / pri.sum())
    peaks = np.empty(draws)
    for d, k in enumerate(which):
        m = models[k]
        par = dict(m.fixed)
        for q in m.free:
            lo, hi = m.bounds[q]
            if q in m.prior_mean:
                v = rng.normal(m.prior_mean[q], m.prior_sigma.get(q, (hi - lo) / 4.0))
            else:
                v = rng.uniform(lo, hi)
            par[q] = float(np.clip(v, lo, hi))
        I = np.asarray(m.obs.intensity(par, c.hkl, c.E, c.sigma_e), float)
        peaks[d] = E[int(np.argmax(I))]
    q = (np.arange(1, n + 1) - 0.5) / n
    return [round(float(e), 3) for e in np.quantile(peaks, q)]


def apply_seed_rule(raw: dict[str, Any], rule: str, where: str) -> list[list[float]]:
    """Set ``raw["seeds"]`` by the protocol's seed rule and return them.  ``paper``: the example's seeds as
    the paper placed them (on the true branch - a labelled variant).  ``prior``: the same number of points at
    the same H values (a column the experimenter chose, not the truth's), energies from the candidates'
    priors (:func:`prior_seed_energies`)."""
    from tasai.config import load_config
    paper = [list(map(float, s)) for s in raw.get("seeds", [])]
    if rule == "paper":
        return paper
    if rule != "prior":
        raise UsageError(f"{where}: {rule!r}; use prior (the headline: energies from the candidates' priors) or "
                         f"paper (the paper's truth-placed seeds)")
    cfg, _ = load_config(data=raw)
    out: list[list[float]] = []
    for H in dict.fromkeys(s[0] for s in paper):
        n = sum(1 for s in paper if s[0] == H)
        out += [[H, e] for e in prior_seed_energies(cfg, H, n)]
    raw["seeds"] = out
    return out


#: the paper's fixed-value protocol of each bench's rival hypotheses (the truth's values: a labelled variant)
FIXED_RIVALS = {
    "ghost-optic": {"M_B": {"E_op": 15.0, "w_op": 0.05}},
    "bilayer": {"M_A": {"D": 0.10, "z_bi": 0.35}, "M_B": {"J_perp": 0.45, "D": 0.10, "z_bi": 0.35, "z_perp": 1.0}},
}


def apply_rival_rule(raw: dict[str, Any], rule: str, bench: str) -> dict[str, dict[str, float]]:
    """``free``: the example's candidates as they stand.  ``fixed``: the paper's protocol - the rival's unknowns
    (:data:`FIXED_RIVALS`) fixed at the truth's values in ``raw``.  Returns what was fixed."""
    if rule == "free":
        return {}
    if rule != "fixed":
        raise UsageError(f"bench.{bench}.rival: {rule!r}; use free (the headline: the rivals' unknowns free within "
                         f"priors) or fixed (the paper's truth-valued protocol, a labelled variant)")
    fixed = FIXED_RIVALS[bench]
    for m in raw.get("models", []):
        for k, v in fixed.get(m.get("name"), {}).items():
            m.setdefault("params", {})[k] = {"fixed": True, "value": float(v)}
    return fixed


def rival_note(rule: str, fixed: dict[str, dict[str, float]], cfg) -> str:
    if rule == "fixed":
        return ("rival: the paper's fixed-value protocol (a labelled variant, --set rival=fixed): "
                + "; ".join(f"{m} " + ", ".join(f"{k} = {v:g}" for k, v in p.items()) for m, p in fixed.items())
                + " - the truth's values")
    parts = []
    for m in cfg.models:
        free = [f"{k} {p.prior_mean:g} +- {p.prior_sigma:g} in [{p.min:g}, {p.max:g}]" for k, p in m.params.items()
                if not p.fixed and k not in ("amplitude",) and p.prior_mean is not None]
        parts.append(f"{m.name}: " + ", ".join(free))
    return ("rival: every candidate's unknowns free within priors not centred on the truth (the headline; "
            "--set rival=fixed is the paper's protocol): " + "; ".join(parts))


def llm_skip_reason(committee=None) -> str | None:
    """Why an LLM row cannot run as configured (``committee``: the validated ``[audit.committee]``): no
    members, or a member that reports it cannot be called (:meth:`tasai.planning.providers.Provider.check`: a missing
    API key names the variable to set, a missing CLI its executable) - a row whose every batch fell back to
    the deterministic rule would be that rule under another name.  None when the row can run."""
    if committee is None or not committee.members:
        return "skipped: no provider configured (pass --set 'llm_members=[{provider=\"anthropic\"}, ...]')"
    from tasai.planning.providers import build_members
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
    own = [c["agrees_with_rule"] for c in calls if c.get("role") == "decider" and c.get("agrees_with_rule") is not None]
    constrained = sum(bool((c.get("usage") or {}).get("constrained")) for c in calls)
    return {"llm_members": ", ".join(members) or "none answered", "llm_calls": len(calls),
            "llm_valid_fraction": (sum(bool(c.get("valid")) for c in calls) / len(calls)) if calls else 0.0,
            "llm_batches": len(audits), "llm_fallback_batches": sum(bool(a.get("fallback")) for a in audits),
            "llm_s_per_decision": s_per,
            # of the batches the committee decided itself, the share where it chose what the rule chooses
            "llm_rule_agreement": (sum(own) / len(own)) if own else None,
            "llm_constrained_calls": constrained}


LLM_METRICS = ["llm_valid_fraction", "llm_fallback_batches", "llm_s_per_decision", "llm_rule_agreement"]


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
    agree = [(r["llm_rule_agreement"], r["llm_batches"] - r["llm_fallback_batches"]) for r in llm
             if r.get("llm_rule_agreement") is not None]
    n_own = sum(n for _, n in agree)
    same = (f"; of the {n_own} batches the committee decided itself, {sum(a * n for a, n in agree) / n_own:.0%} "
            "chose what the deterministic rule chooses (same mode and menu ids)") if n_own else ""
    cons = sum(r.get("llm_constrained_calls", 0) for r in llm)
    how = f"; {cons} of {calls} calls schema-constrained by the runtime" if "llm_constrained_calls" in llm[0] else ""
    return [f"llm: providers/models {', '.join(members)}; {calls} calls, {valid / calls if calls else 0:.0%} valid "
            f"replies; {fb} of {nb} audited batches fell back to the deterministic rule{per}{same}{how}"]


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
        ov = [f"audit.auditor={auditors[pol]}"]
        if pol == "llm":
            pol, hint_ov = llm_hint_overrides(bench, getattr(protocol, "llm_hint", "generic"))
            ov += hint_ov
            if protocol.llm_members:   # validated like any config (errors name the member and key, exit 2)
                from tasai.config import load_config
                raw.setdefault("audit", {}).setdefault("committee", {})["members"] = protocol.llm_members
                cfg, _ = load_config(data=raw, overrides=[*common, *ov])
                why = llm_skip_reason(cfg.audit.committee)
            else:
                why = llm_skip_reason(None)
            if why:
                skipped[pol] = why
        pov[pol] = ov
    return common, pov, skipped


def _run_one(raw: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """One (policy, seed) run through the controller (in a worker when the seeds run in parallel:
    :mod:`tasai.bench.parallel`); plain data back - the history, the events and the wall time."""
    from tasai.config import load_config
    from tasai.run.controller import run_experiment
    cfg, _ = load_config(data=raw, overrides=overrides)
    t0 = time.perf_counter()
    res = run_experiment(cfg)
    return {"history": res.history, "events": res.events, "wall": time.perf_counter() - t0}


def run_rows(raw: dict[str, Any], policy_overrides: dict[str, list[str]], seeds, progress: Callable[[str], None],
             metrics_fn: Callable[[list[dict], Any], dict[str, Any]], common: list[str],
             skipped: dict[str, str]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Run every (policy, seed) through the controller; return metric rows and per-run traces.  The runs go
    through :func:`tasai.bench.parallel.run_map` (serial unless ``--workers`` / ``--scheduler``); metrics are
    computed here, in this process, in the serial order."""
    from tasai.bench.parallel import run_map
    from tasai.config import load_config
    jobs = [(pol, seed, [f"run.seed={seed}", *common, *ov]) for pol, ov in policy_overrides.items()
            if pol not in skipped for seed in seeds]
    rows, traces = [], {}
    for (pol, seed, ovs), res in zip(jobs, run_map([(_run_one, (raw, ovs)) for _, _, ovs in jobs])):
        cfg, _ = load_config(data=raw, overrides=ovs)
        wall = res["wall"]
        m = metrics_fn(res["history"], cfg)
        row = {"policy": pol, "seed": seed, **m, "wall_s": wall}
        if cfg.audit.auditor == "llm_committee":
            row.update(llm_stats(res["events"]))
        rows.append(row)
        traces.setdefault(pol, {})[str(seed)] = [
            {"n": h["n_measurements"], "leader": h["leader"], "posterior": h["posterior"], "mode": h["mode"],
             "injected": h["injected"], "points": [[p["H"], p["E"], p["phase"]] for p in h["points"]]}
            for h in res["history"]]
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


def add_decisive_by(m: dict[str, Any], n: int) -> None:
    """``decisive_by_<n>``: decisive for the truth (at a batch end) at or before ``n`` measurements."""
    t = m.get("time_to_decisive")
    m[f"decisive_by_{n}"] = bool(t is not None and m.get("success") and t <= n)


def distinct_points(history: list[dict]) -> int:
    """How many different (H, E) points a run measured (a refinement that re-measures scores low)."""
    return len({(round(p["H"], 9), round(p["E"], 9)) for h in history for p in h["points"]})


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
    from tasai.planning.audit import audit_metrics, falsification_fraction

    def region(H, E):
        return np.asarray(E) >= protocol.falsification_e_min

    def fn(history, cfg):
        m = audit_metrics(history, TRUE_MODEL, protocol.decisive_ratio)
        add_decisive_by(m, protocol.decisive_by)
        m["falsification_fraction"] = falsification_fraction(region_flagged(history, region))
        m["injected_fraction"] = float(np.mean([bool(h["injected"]) for h in history if h.get("phase") != "seed"]
                                               or [0.0]))
        return m
    return fn


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    from tasai.physics.noise import describe
    from tasai.config import load_config
    raw = load_example("ghost_optic", protocol.config)
    fixed = apply_rival_rule(raw, protocol.rival, NAME)
    seed_pts = apply_seed_rule(raw, protocol.seeds, "bench.ghost-optic.seeds")
    common, pov, skipped = policy_setup("ghost-optic", protocol, raw, AUDITORS)
    rows, traces = run_rows(raw, pov, seeds, progress, _metrics(protocol), common, skipped)
    ttd_over_successes(rows)
    cfg, _ = load_config(data=raw, overrides=common)
    notes = [
        "every row runs tasai.run.controller.run_experiment on examples/ghost_optic.toml; policies differ only in the "
        "auditor (same seed points, models, refinement, sequencer, menu, batch size and budget)",
        "refinement = info_rate with contrast_weight 0 (pure Laplace refinement), so the audit channel is the only "
        "falsification mechanism compared",
        f"falsification region E >= {protocol.falsification_e_min:g} meV; time_to_decisive is the median over "
        "successful runs (Supplementary S5 convention)",
        "simulated noise is drawn with the true intensity as I_ref and reports sigma at the observed intensity; "
        "the planner's sigma uses the leader's prediction",
        seed_note(protocol.seeds, seed_pts),
        rival_note(protocol.rival, fixed, cfg),
    ]
    notes += llm_notes(rows)
    add_design_evidence(rows, traces, cfg, TRUE_MODEL)
    notes += none_notes(rows, "none")
    return BenchOutput(runs=rows, noise_model=describe(cfg.instrument.noise),
                       metrics=["time_to_decisive", "decisive_first_batch", f"decisive_by_{protocol.decisive_by}",
                                "wrong_leader_dwell", "falsification_fraction", "final_p_true",
                                "n_measurements", "design_nats", "distinct_points", *LLM_METRICS],
                       skipped=skipped, notes=notes, extra={"traces": traces})


def design_evidence(cfg, points, true_model: str) -> dict[str, float] | None:
    """How much evidence for ``true_model`` the measured ``points`` ((H, E), seeds included) can carry: the
    truth measured there without noise (sigma from the noise model at the true intensity), every candidate
    refitted by the run's inference engine, gain over competitor c = (chi2_c - chi2_true) / 2 nats - the
    expected log-likelihood ratio of that design.  A diagnostic that uses the truth (never seen by a planner).
    Returns ``{"nats": min over competitors, "needed": ln(ratio) + ln(prior odds) of that competitor}``."""
    from tasai.inference import InferenceEngine, build_candidates
    from tasai.physics.noise import predict_sigma
    from tasai.physics.observation import truth_observation
    from tasai.planning.policy import Dataset
    from tasai.physics.window import Cut, make_candidates
    if not points:
        return None
    models = build_candidates(cfg)
    by = {m.name: m for m in models}
    if true_model not in by or len(models) < 2:
        return None
    cut = Cut.from_config(cfg.window)
    c = make_candidates(cut, np.asarray([p[0] for p in points], float), np.asarray([p[1] for p in points], float),
                        None)
    It = np.asarray(truth_observation(cfg).intensity(dict(cfg.instrument.truth.params), c.hkl, c.E, c.sigma_e), float)
    sig = np.asarray(predict_sigma(np.maximum(It, 0.0), cfg.run.count_time, cfg.instrument.noise), float)
    data = Dataset.empty()
    for i in range(len(It)):
        data.append(c.H[i], c.hkl[i], c.E[i], It[i], sig[i], cfg.run.count_time, "x")
    from tasai.run.streams import RunStreams
    engine = InferenceEngine(models, cfg.inference.model_copy(update={"mcmc": False}), RunStreams(0).inference_rng())
    st = engine.update(data, c.sigma_e)
    gains = {m.name: 0.5 * (st.fits[m.name].chi2 - st.fits[true_model].chi2) for m in models if m.name != true_model}
    worst = min(gains, key=gains.get)
    return {"nats": float(gains[worst]),
            "needed": float(math.log(cfg.stop.decisive_ratio) + math.log(by[worst].prior / by[true_model].prior))}


def add_design_evidence(rows: list[dict], traces: dict, cfg, true_model: str) -> None:
    """Each row gets ``design_nats`` (:func:`design_evidence` of the points it measured) and
    ``distinct_points``."""
    for r in rows:
        tr = traces.get(r["policy"], {}).get(str(r["seed"]))
        if tr is None:
            continue
        pts = [(H, E) for t in tr for H, E, _ in t["points"]]
        r["distinct_points"] = len({(round(H, 9), round(E, 9)) for H, E in pts})
        ev = design_evidence(cfg, pts, true_model)
        if ev:
            r["design_nats"], r["design_needed_nats"] = ev["nats"], ev["needed"]


def none_notes(rows: list[dict], pol: str = "none", paper: str = "") -> list[str]:
    """The computed reason behind a no-audit row's figure (from :func:`add_design_evidence`)."""
    rs = [r for r in rows if r["policy"] == pol and "design_nats" in r]
    if not rs:
        return []
    nats = [r["design_nats"] for r in rs]
    need = rs[0]["design_needed_nats"]
    n_meas = [r.get("n_measurements") for r in rs]
    dist = [r["distinct_points"] for r in rs]
    others = sorted({r["policy"] for r in rows if "design_nats" in r and r["policy"] != pol})
    cmp = "; ".join(f"{o} {np.median([r['design_nats'] for r in rows if r['policy'] == o]):.1f}" for o in others)
    return [f"{pol} (computed from the truth, diagnostic only): its runs measured {int(np.median(dist))} distinct "
            f"points (median; of {int(np.median(n_meas))} measurements) and those points carry "
            f"{np.median(nats):.1f} nats [{min(nats):.1f}-{max(nats):.1f}] for the truth with every candidate "
            f"refitted to noise-free data, against {need:.2f} needed to be decisive (other rows: {cmp}). The "
            f"refinement re-measures where the leader's own parameters are best determined and never looks where "
            f"the hypotheses differ; that is the measured reason for its figure{paper}"]


def seed_note(rule: str, pts) -> str:
    where = ", ".join(f"({h:g}, {e:g})" for h, e in pts)
    if rule == "paper":
        return (f"seeds: the paper's, placed with the truth (a labelled variant, --set seeds=paper): {where}")
    return (f"seeds (H, E meV): {where} - the example's H values, energies at the quantiles of the peak the "
            f"candidates' priors predict (prior_seed_energies), never the truth; --set seeds=paper gives the "
            f"paper's truth-placed seeds")


def plot(output, path: str) -> None:
    plot_traces(output, path, TRUE_MODEL, "ghost-optic ablation: P(M_B) and measured energies")
