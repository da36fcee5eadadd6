"""``tasai bench pilot``: the full hybrid loop on the AFM J1-J2-D system (paper Figs 9-10, Table 3, S5.4).

Variants (rows): ``non-llm`` (the built-in pilot config), ``symmetry-seeded`` (the same plus three
high-symmetry seed points H = 0.5, 1.0, 1.5 at the energy the candidate with the highest prior (M4 at
0.7 in the protocol) predicts *at its prior means* - chosen by its prior, never by the true model's name,
and never at the truth), ``equal-priors`` (S5.4: all model priors 0.25; the posterior is also reported
at 40, 60 and 90 measurements) and ``llm`` (the same loop with the LLM committee auditing every batch after
discovery: ``--set 'llm_members=[{provider="anthropic"}, ...]'``; without members the row says "skipped").
LLM rows state the providers and models that answered, the share of valid replies and the batches that fell
back to the deterministic rule (:func:`tasai.bench.ghost_optic.llm_stats`).
Every run uses candidates started from their priors.
"""
from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from . import BenchOutput
from ..errors import UsageError

NAME = "pilot"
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


VARIANTS = ("non-llm", "symmetry-seeded", "equal-priors", "llm")


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    variants: list[str] = list(VARIANTS)
    budget: int = Field(default=90, ge=1)
    batch_size: int = Field(default=5, ge=1)
    llm_members: list[dict[str, Any]] = Field(
        default_factory=list, description="audit.committee.members of the llm variant (none: the row is skipped)")
    llm_scenario: str = Field(default="afm_gap", description="prompt hint of the llm variant's committee")
    overrides: list[str] = []


def _config(variant: str, seed: int, protocol: Protocol):
    from ..config import builtin_config, load_config
    raw = builtin_config("pilot")
    ov = [f"run.seed={seed}", f"run.budget={protocol.budget}", f"run.batch_size={protocol.batch_size}",
          *protocol.overrides]
    if variant == "equal-priors":
        ov += [f"models.{m}.prior=0.25" for m in ("M1", "M2", "M3", "M4")]
    if variant == "llm":   # the same loop with the committee auditing every batch (S5.4)
        raw.setdefault("audit", {})["auditor"] = "llm_committee"
        raw["audit"]["scenario"] = protocol.llm_scenario
        raw["audit"].setdefault("committee", {})["members"] = protocol.llm_members
    cfg, raw = load_config(data=raw, overrides=ov)
    if variant == "symmetry-seeded":
        # the candidate the experimenter believes most before any data (highest prior; ties: the first
        # listed) - chosen by its prior, never by the true model's name
        m4 = max(cfg.models, key=lambda m: m.prior)
        from ..plugins import default_registry
        fm = default_registry().create("backend", m4.backend, m4.model, **m4.backend_options)
        p = {k: (v.value if v.fixed else v.prior_mean if v.prior_mean is not None else 0.5 * (v.min + v.max))
             for k, v in m4.params.items() if k in fm.param_names}
        H = np.array([0.5, 1.0, 1.5])
        hkl = np.c_[H, H, 0 * H]
        w = fm.modes(p, hkl).energies[:, 0]
        raw["seeds"] = [[float(h), float(max(cfg.window.e_min, e))] for h, e in zip(H, w)]
        cfg, raw = load_config(data=raw)
    return cfg


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    from ..controller import run_experiment
    from .ghost_optic import LLM_METRICS, llm_notes, llm_skip_reason, llm_stats
    runs, skipped, notes = [], {}, []
    bad = [v for v in protocol.variants if v not in VARIANTS]
    if bad:
        raise UsageError(f"bench.pilot.variants: unknown variant(s) {bad}; choose from {list(VARIANTS)}")
    for variant in protocol.variants:
        if variant == "llm":
            why = llm_skip_reason(_config(variant, seeds[0], protocol).audit.committee if protocol.llm_members
                                  and seeds else None)
            if why:
                skipped[variant] = why
                continue
        for seed in seeds:
            cfg = _config(variant, seed, protocol)
            truth = cfg.instrument.truth.params
            t0 = time.perf_counter()
            res = run_experiment(cfg, progress=None)
            wall = time.perf_counter() - t0
            s = res.summary
            m = s["models"].get(TRUE_MODEL, {})
            row = {"policy": variant, "seed": seed, "n_measurements": s["n_measurements"],
                   "posterior": m.get("posterior"), "leader": s["leader"], "decisive": s["decisive"],
                   "evidence_ratio": s["evidence_ratio"], "wall_s": wall, "total_s": s["time"]["total_s"]}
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
            runs.append(row)
            progress(f"pilot {variant} seed {seed}: leader {s['leader']} P(M4)={row['posterior']} "
                     f"J1={row['J1']} J2={row['J2']} D={row['D']} ({wall:.0f} s)")
    notes.append("success = leader M4 with posterior > 0.999 and J1, J2, D within 3 sigma and 3 % of the truth")
    notes += llm_notes(runs)
    return BenchOutput(runs=runs, noise_model="Poisson (counts = I*60 s) with a 3 % systematic floor in quadrature, "
                                              "sigma >= 1e-4",
                       metrics=["n_measurements", "posterior", "J1", "J1_stderr", "J2", "J2_stderr", "D", "D_stderr",
                                "p_true_at_40", "p_true_at_60", "p_true_at_90", "wall_s", *LLM_METRICS],
                       skipped=skipped, notes=notes)
