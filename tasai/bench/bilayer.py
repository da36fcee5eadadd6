"""``tasai bench bilayer``: bilayer ferromagnet audit ablation on the shared action space (paper section 5.3.2,
Table 5, Supplementary S5 / Table S6).

Every row runs the real loop on ``examples/bilayer.toml``; every controller chooses, per batch, between bare
Log-GP remapping (``loggp_active``) and ``physics`` refinement, with the same menu, batch size and budget:

* ``none``             no audit: physics every batch;
* ``hybrid``           the deterministic ``hybrid_router`` (mode only, no injections); its ``loggp_active``
                       batches use the bare Log-GP with the reference's bilayer options (the example's
                       ``[discovery.options]``: sigma_I^2 x energy taper / (1 + MoveTime), box exclusions),
                       which also labels its picks for the router's falsification coverage;
* ``max_disagreement`` top-two max-disagreement injections (2 per batch) with ``physics`` filling the batch
                       (``md_mode_rule = "physics"``, what the reference runner actually did);
* ``max_disagreement_router`` the same injections with the hybrid router choosing the mode (the paper's
                       "same action space as Hybrid");
* ``llm``              the LLM committee (skipped unless ``llm_members`` is given).

Metrics (notes section 7.7): ``time_to_decisive``, ``wrong_leader_dwell``, ``falsification_fraction`` (batches
with >= 1 falsification-probe measurement: an injected menu probe flagged by the planner, or any point inside
the optic region; the Log-GP's coverage labels do not count by themselves), ``optic_hit_fraction`` (batches
with >= 1 point at E >= 6 meV within 0.35 meV of the true optic branch), ``success``.
"""
from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from . import BenchOutput
from ..errors import UsageError
from .ghost_optic import load_example, plot_traces, policy_setup, region_flagged, run_rows, ttd_over_successes

NAME = "bilayer"
TRUE_MODEL = "M_B"
PAPER = {  # Table S6 medians (five seeds, batch 5, N = 30); Table 5 fractions (one seed)
    "none": {"time_to_decisive": 23, "wrong_leader_dwell": 5, "falsification_fraction": 0.0,
             "optic_hit_fraction": 0.56, "success": "5/5"},
    "hybrid": {"time_to_decisive": 8, "wrong_leader_dwell": 0, "falsification_fraction": 0.17,
               "optic_hit_fraction": 0.50, "success": "5/5"},
    "max_disagreement": {"time_to_decisive": 8, "wrong_leader_dwell": 0, "falsification_fraction": 0.64,
                         "optic_hit_fraction": 0.64, "success": "5/5"},
    "llm": {"time_to_decisive": 8, "wrong_leader_dwell": 0, "falsification_fraction": 0.50,
            "optic_hit_fraction": 0.50, "success": "5/5"},
}
AUDITORS = {"none": "none", "hybrid": "hybrid_router", "max_disagreement": "max_disagreement",
            "max_disagreement_router": "max_disagreement", "llm": "llm_committee"}


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    policies: list[str] = ["none", "hybrid", "max_disagreement", "max_disagreement_router", "llm"]
    batch_size: int = Field(default=5, ge=1)
    budget: int = Field(default=30, ge=1)
    max_inject: int = Field(default=2, ge=0)
    decisive_ratio: float = Field(default=100.0, gt=1)
    md_mode_rule: str = Field(default="physics", description="the max_disagreement row's mode: physics | hybrid_router")
    optic_e_min: float = Field(default=6.0, description="optic hit: E >= this ...")
    optic_tol: float = Field(default=0.35, gt=0, description="... and |E - omega_op(H)| <= this (meV)")
    config: str | None = Field(default=None, description="experiment TOML (default examples/bilayer.toml)")
    llm_members: list[dict] = Field(default_factory=list)
    overrides: list[str] = Field(default_factory=list)


def optic_region(truth_params: dict, cut, e_min: float, tol: float):
    """The optic-hit region of the *true* bilayer (a metric only: the planner never sees it)."""
    p = truth_params

    def region(H, E):
        hkl = cut.hkl(np.asarray(H, float))
        S = p["S"]
        w_ac = 2 * p["J_par"] * S * (2 - np.cos(2 * np.pi * hkl[:, 0]) - np.cos(2 * np.pi * hkl[:, 1])) \
            + p["D"] * (2 * S - 1)
        w_op = w_ac + 2 * p["z_perp"] * S * p["J_perp"]
        E = np.asarray(E, float)
        return (E >= e_min) & (np.abs(E - w_op) <= tol)
    return region


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    from ..audit import audit_metrics, falsification_fraction, region_hit_fraction
    from ..config import load_config
    from ..noise import describe
    from ..window import Cut
    if protocol.md_mode_rule not in ("hybrid_router", "physics"):
        raise UsageError(f"bench.bilayer.md_mode_rule: {protocol.md_mode_rule!r}; use hybrid_router or physics")
    raw = load_example("bilayer", protocol.config)
    common, pov, skipped = policy_setup("bilayer", protocol, raw, AUDITORS)
    for pol, opt in (("max_disagreement", protocol.md_mode_rule), ("max_disagreement_router", "hybrid_router")):
        if pol in pov:
            pov[pol].append(f'audit.options.mode_rule="{opt}"')
    cfg0, _ = load_config(data=raw, overrides=common)
    region = optic_region(cfg0.instrument.truth.params, Cut.from_config(cfg0.window), protocol.optic_e_min,
                          protocol.optic_tol)

    def metrics(history, cfg):
        m = audit_metrics(history, TRUE_MODEL, protocol.decisive_ratio)
        m["falsification_fraction"] = falsification_fraction(region_flagged(history, region, menu_flags_only=True))
        m["optic_hit_fraction"] = region_hit_fraction(history, region)
        m["loggp_fraction"] = float(np.mean([h["mode"] == "loggp_active" for h in history if h.get("phase") != "seed"]
                                            or [0.0]))
        return m

    rows, traces = run_rows(raw, pov, seeds, progress, metrics, common, skipped)
    ttd_over_successes(rows)
    notes = [
        "every row runs tasai.controller.run_experiment on examples/bilayer.toml; rows differ only in the auditor",
        f"max_disagreement mode rule: {protocol.md_mode_rule} (max_disagreement_router: hybrid_router); "
        "injections: top-two G rows of the vetted menu",
        f"optic hit: E >= {protocol.optic_e_min:g} meV and |E - omega_op(H)| <= {protocol.optic_tol:g} meV of the "
        "true optic branch (metric only)",
        "time_to_decisive is the median over successful runs (Supplementary S5 convention)",
        "loggp_active batches: bare Log-GP with the reference's bilayer options (examples/bilayer.toml "
        "[discovery.options]); its coverage labels (leader-vs-runner-up z >= falsify_z) feed the router only",
    ]
    return BenchOutput(runs=rows, noise_model=describe(cfg0.instrument.noise),
                       metrics=["time_to_decisive", "wrong_leader_dwell", "falsification_fraction",
                                "optic_hit_fraction", "loggp_fraction", "final_p_true"],
                       skipped=skipped, notes=notes, extra={"traces": traces})


def plot(output, path: str) -> None:
    plot_traces(output, path, TRUE_MODEL, "bilayer FM ablation: P(M_B) and measured energies")
