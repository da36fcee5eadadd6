"""``tasai bench pilot``: the full hybrid loop on the AFM J1-J2-D system (paper Figs 9-10, Table 3, S5.4).

Variants (rows): ``non-llm`` (the built-in pilot config), ``symmetry-seeded`` (the same plus three
high-symmetry seed points H = 0.5, 1.0, 1.5 at the energy the candidate with the highest prior (M4 at
0.7 in the protocol) predicts *at its prior means* - chosen by its prior, never by the true model's name,
and never at the truth), ``equal-priors`` (S5.4: all model priors 0.25; the posterior is also reported
at 40, 60 and 90 measurements) and ``llm`` (the same loop with the LLM committee auditing every batch after
discovery: ``--set 'llm_members=[{provider="anthropic"}, ...]'``; without members the row says "skipped").
LLM rows state the providers and models that answered, the share of valid replies and the batches that fell
back to the deterministic rule (:func:`tasai.bench.ghost_optic.llm_stats`).
Every run uses candidates started from their priors.  ``instrument-sampled`` is ``non-llm`` with the simulated
instrument seeing the full 4-D Cooper-Nathans resolution (``truth.resolution = "sampled"``) while the planner's
models keep the projected energy width; every other variant pins the published instrument
(``truth.resolution = "projected"``).  ``planner-linearised`` keeps the sampled instrument and puts the
planner's models on ``observation.resolution = "linearised"``.
"""
from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput
from tasai.errors import UsageError

NAME = "pilot"
PARALLEL_SEEDS = True   # runs go through tasai.bench.parallel.run_map (_row)
TRUE_MODEL = "M4"
PAPER = {
    "non-llm": {"n_measurements": 87, "posterior": 0.999, "J1": 1.247, "J1_stderr": 0.004, "J2": 0.198,
                "J2_stderr": 0.004, "D": 0.0201, "D_stderr": 0.0001},
    "symmetry-seeded": {"n_measurements": 86, "posterior": 0.999, "J1": 1.250, "J1_stderr": 0.004, "J2": 0.199,
                        "J2_stderr": 0.004, "D": 0.0199, "D_stderr": 0.0001},
    "llm": {"n_measurements": 90, "posterior": 0.999, "J1": 1.256, "J1_stderr": 0.010, "J2": 0.206,
            "J2_stderr": 0.009, "D": 0.0211, "D_stderr": 0.0007},
    "equal-priors": {"posterior_at_40": "M2 leads, ratio ~2.7", "posterior_at_90": "M2 leads, ratio ~2.7"},
}


VARIANTS = ("non-llm", "symmetry-seeded", "equal-priors", "llm", "instrument-sampled", "planner-linearised")
#: the llm variant's row name with the designer's hint (tasai.bench.ghost_optic.DESIGNER_ROW)
LLM_ROW = {"generic": "llm", "designer": "llm_designer_hint"}
#: the variant whose simulated instrument convolves the truth with the full 4-D resolution (``truth.resolution
#: = "sampled"``) while the planner's models keep the projected width: the realistic misspecification.  Every
#: other variant pins the instrument the headline was published with (``truth.resolution = "projected"``).
MISSPECIFIED = "instrument-sampled"
#: the same instrument (sampled) with the planner's models on the linearised 4-D form: does choosing the
#: richer model in [observation] recover the headline?
PLANNER_LINEARISED = "planner-linearised"


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    variants: list[str] = list(VARIANTS)
    budget: int = Field(default=90, ge=1)
    batch_size: int = Field(default=5, ge=1)
    llm_members: list[dict[str, Any]] = Field(
        default_factory=list, description="audit.committee.members of the llm variant (none: the row is skipped)")
    llm_hint: str = Field(default="generic", description="the llm variant's prompt hint: 'generic' (the shipped "
                          "one: the headline) or 'designer' (the benchmark designer's afm_gap hint from "
                          "tasai/bench/designer_hints: a labelled variant, row llm_designer_hint)")
    overrides: list[str] = []


def _config(variant: str, seed: int, protocol: Protocol):
    from tasai.config import builtin_config, load_config
    raw = builtin_config("pilot")
    raw["instrument"]["truth"]["resolution"] = ("sampled" if variant in (MISSPECIFIED, PLANNER_LINEARISED)
                                                else "projected")
    if variant == PLANNER_LINEARISED:
        raw["observation"]["resolution"] = "linearised"
    ov = [f"run.seed={seed}", f"run.budget={protocol.budget}", f"run.batch_size={protocol.batch_size}",
          *protocol.overrides]
    if variant == "equal-priors":
        ov += [f"models.{m}.prior=0.25" for m in ("M1", "M2", "M3", "M4")]
    if variant == "llm":   # the same loop with the committee auditing every batch (S5.4)
        raw.setdefault("audit", {})["auditor"] = "llm_committee"
        from tasai.bench.ghost_optic import llm_hint_overrides
        ov += llm_hint_overrides("pilot", protocol.llm_hint)[1]
        raw["audit"].setdefault("committee", {})["members"] = protocol.llm_members
    cfg, raw = load_config(data=raw, overrides=ov)
    if variant == "symmetry-seeded":
        # the candidate the experimenter believes most before any data (highest prior; ties: the first
        # listed) - chosen by its prior, never by the true model's name
        m4 = max(cfg.models, key=lambda m: m.prior)
        from tasai.plugins import default_registry
        fm = default_registry().create("backend", m4.backend, m4.model, **m4.backend_options)
        p = {k: (v.value if v.fixed else v.prior_mean if v.prior_mean is not None else 0.5 * (v.min + v.max))
             for k, v in m4.params.items() if k in fm.param_names}
        H = np.array([0.5, 1.0, 1.5])
        hkl = np.c_[H, H, 0 * H]
        w = fm.modes(p, hkl).energies[:, 0]
        raw["seeds"] = [[float(h), float(max(cfg.window.e_min, e))] for h, e in zip(H, w)]
        cfg, raw = load_config(data=raw)
    return cfg


def _row(variant: str, seed: int, protocol: Protocol) -> dict[str, Any]:
    """One (variant, seed) run and its row (in a worker when the seeds run in parallel:
    :mod:`tasai.bench.parallel`)."""
    from tasai.run.controller import run_experiment
    from tasai.bench.ghost_optic import llm_stats
    cfg = _config(variant, seed, protocol)
    truth = cfg.instrument.truth.params
    t0 = time.perf_counter()
    res = run_experiment(cfg, progress=None)
    wall = time.perf_counter() - t0
    s = res.summary
    m = s["models"].get(TRUE_MODEL, {})
    row = {"policy": LLM_ROW[protocol.llm_hint] if variant == "llm" else variant, "seed": seed, "n_measurements": s["n_measurements"],
           "posterior": m.get("posterior"), "leader": s["leader"], "decisive": s["decisive"],
           "evidence_ratio": s["evidence_ratio"], "wall_s": wall, "total_s": s["time"]["total_s"],
           "stop_reason": s.get("stop_reason")}
    ok = s["leader"] == TRUE_MODEL
    for p in ("J1", "J2", "D"):
        v = m.get("params", {}).get(p, {})
        row[p], row[f"{p}_stderr"] = v.get("value"), v.get("stderr")
        if v:
            err = abs(v["value"] - truth[p])
            ok = ok and err <= 3 * v["stderr"] + 1e-15 and err <= 0.03 * abs(truth[p])
        else:
            ok = False
    row["success"] = bool(ok and (m.get("posterior") or 0) > 0.999)
    if variant == "llm":
        row.update(llm_stats(res.events))
    for n in (40, 60, 90):
        h = [e for e in res.history if e["n_measurements"] <= n and e["posterior"]]
        if h:
            row[f"p_true_at_{n}"] = h[-1]["posterior"].get(TRUE_MODEL)
            row[f"leader_at_{n}"] = h[-1]["leader"]
    # the per-batch course of the run (what `--plot` draws: the paper's Figs 9-10)
    row["trace"] = [{"n": e["n_measurements"], "posterior": e["posterior"],
                     "params": (e.get("fits") or {}).get(TRUE_MODEL, {}).get("params", {})}
                    for e in res.history if e.get("posterior")]
    return row


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    from tasai.bench.ghost_optic import LLM_METRICS, llm_notes, llm_skip_reason
    from tasai.bench.parallel import run_map
    runs, skipped, notes = [], {}, []
    bad = [v for v in protocol.variants if v not in VARIANTS]
    if bad:
        raise UsageError(f"bench.pilot.variants: unknown variant(s) {bad}; choose from {list(VARIANTS)}")
    if protocol.llm_hint not in LLM_ROW:
        raise UsageError(f"bench.pilot.llm_hint: {protocol.llm_hint!r}; use generic (the shipped prompt hint, the "
                         f"headline) or designer (the benchmark designer's hint, a labelled variant)")
    jobs = []
    for variant in protocol.variants:
        if variant == "llm":
            why = llm_skip_reason(_config(variant, seeds[0], protocol).audit.committee if protocol.llm_members
                                  and seeds else None)
            if why:
                skipped[LLM_ROW[protocol.llm_hint]] = why
                continue
        jobs += [(variant, seed) for seed in seeds]
    for (variant, seed), row in zip(jobs, run_map([(_row, (v, sd, protocol)) for v, sd in jobs])):
        runs.append(row)
        progress(f"pilot {variant} seed {seed}: leader {row['leader']} P(M4)={row['posterior']} "
                 f"J1={row['J1']} J2={row['J2']} D={row['D']} ({row['wall_s']:.0f} s)")
    notes.append("success = leader M4 with posterior > 0.999 and J1, J2, D within 3 sigma and 3 % of the truth")
    notes += llm_notes(runs)
    return BenchOutput(runs=runs, noise_model="Poisson (counts = I*60 s) with a 3 % systematic floor in quadrature, "
                                              "sigma >= 1e-4",
                       metrics=["n_measurements", "posterior", "J1", "J1_stderr", "J2", "J2_stderr", "D", "D_stderr",
                                "p_true_at_40", "p_true_at_60", "p_true_at_90", "wall_s", *LLM_METRICS],
                       skipped=skipped, notes=notes)


def plot(output, path: str) -> None:
    """Paper Figs 9-10: P(M4) on a log-odds axis and the M4 parameters with standard errors against the
    number of measurements, every seed of every variant (the truth as a dashed line: a benchmark figure)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    runs = output["runs"] if isinstance(output, dict) else output.runs
    cfg = output.get("config", {}) if isinstance(output, dict) else {}
    runs = [r for r in runs if r.get("trace")]
    if not runs:
        raise UsageError("nothing to plot: no run has a trace (every variant skipped?)")
    from tasai.config import builtin_config
    truth = builtin_config("pilot")["instrument"]["truth"]["params"]
    variants = list(dict.fromkeys(r["policy"] for r in runs))
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    ax = axes[0, 0]
    for k, v in enumerate(variants):
        for j, r in enumerate(x for x in runs if x["policy"] == v):
            n = [t["n"] for t in r["trace"]]
            p = np.array([t["posterior"].get(TRUE_MODEL, np.nan) for t in r["trace"]], float)
            lo = np.log10(np.clip(p, 1e-12, None) / np.clip(1 - p, 1e-12, None))
            ax.plot(n, lo, "-", color=f"C{k}", alpha=0.75, lw=1.2, label=v if j == 0 else None)
    ax.axhline(np.log10(999), color="black", ls=":", lw=0.8)
    ax.text(1, np.log10(999) + 0.2, "P = 0.999 (paper)", fontsize=8)
    ax.set_ylim(-6, 12.5)
    ax.set_xlabel("measurements")
    ax.set_ylabel(f"log10 odds of {TRUE_MODEL}, P/(1-P) (clipped at 12)")
    ax.set_title(f"P({TRUE_MODEL}) per batch, {len(runs)} runs", fontsize=10)
    for ax, p in zip([axes[0, 1], axes[1, 0], axes[1, 1]], ("J1", "J2", "D")):
        for k, v in enumerate(variants):
            for j, r in enumerate(x for x in runs if x["policy"] == v):
                pts = [(t["n"], *t["params"][p]) for t in r["trace"] if p in t["params"]
                       and t["params"][p][0] is not None and t["params"][p][1] is not None]
                if not pts:
                    continue
                n, val, se = (np.array(c, float) for c in zip(*pts))
                off = (k - (len(variants) - 1) / 2) * 0.6 + 0.15 * j
                ax.errorbar(n + off, val, yerr=se, fmt="o", ms=2.5, color=f"C{k}", elinewidth=0.7, alpha=0.8,
                            label=v if j == 0 else None)
        t = float(truth[p])
        ax.axhline(t, color="black", ls="--", lw=0.9)
        ax.set_ylim(t * 0.9, t * 1.1)
        ax.set_xlabel("measurements")
        ax.set_ylabel(f"{p} of {TRUE_MODEL} (meV)")
        ax.set_title(f"{p}: fit ± stderr per batch (dashed: truth {t:g} meV; axis ±10 %)", fontsize=10)
    fig.suptitle(f"pilot bench: AFM J1-J2-D, budget {cfg.get('budget', '?')}, batch {cfg.get('batch_size', '?')}",
                 fontsize=12)
    handles = [plt.Line2D([], [], color=f"C{k}", lw=1.5, label=v) for k, v in enumerate(variants)]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False, fontsize=9)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)
