"""``tasai bench trap``: the multi-model trap, top-two blindness (Supplementary S5.3).

Three fixed-parameter hypotheses (``examples/trap.toml``): the true M4 (ridge + pocket), the runner-up M2
(nearly the same ridge, the same pocket) and the lower-ranked M3 (nearly the same ridge, no pocket).  The
falsifier of M3 is in the pocket, which a leader-vs-runner-up rule does not look at while M2 is the runner-up.
Every row runs the real loop (4 seeds + 2 batches of 2 = 8 measurements) and differs only in the auditor:

* ``none``                 no audit (physics refinement: the fixed hypotheses carry no parameter information);
* ``max_disagreement``     top-two falsification (leader vs runner-up menu);
* ``max_disagreement_all`` leader vs every live competitor (menu with G against all of them);
* ``llm``                  the LLM committee on the all-competitor menu (skipped unless ``llm_members`` is given).

Metrics: ``final_p_true`` = P(M4) at N = 8, ``pocket_probe_used`` (a measurement with |h - 0.30| <= 0.08 and
|E - 0.75| <= 0.08), ``pocket_first_batch`` (the first audited batch already probes the pocket: the
structural top-two blindness shows here), ``pocket_with_M2_runner_up`` (a pocket probe in a batch planned
while M2 was the runner-up: never for top-two, by construction of its menu), ``pocket_batch`` (the first audited batch, 1-based, with a pocket
probe), ``p_true_after_first_batch`` and ``p_M2/p_M3_after_first_batch`` (who the runner-up of the second
batch is), ``time_to_decisive`` at ratio 20, ``wrong_leader_dwell``; ``success`` = decisive for M4 at the end.

Why top-two still uses the pocket by N = 8: its first batch takes the two best M4-vs-M2 ridge rows (G = 0.75
each with sigma = 1.5), which in expectation take M2 from 0.405 to 0.14, below M3 (0.17).  The second batch's
runner-up is then M3, and the same rule probes the pocket; the bench states the exact probability of that
switch for each run's first batch (:func:`runner_up_switch`, 0.62 for the protocol's points).  Both rules
measure the same four points in the opposite order, so their expected P(M4) at N = 8 is the same (0.83); the
blindness lasts one batch.
"""
from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput
from tasai.bench.ghost_optic import LLM_HINT_FIELD, LLM_METRICS, llm_notes, load_example, plot_traces, policy_setup, run_rows

NAME = "trap"
PARALLEL_SEEDS = True   # runs go through tasai.bench.parallel.run_map (ghost_optic.run_rows)
TRUE_MODEL = "M4"
PAPER = {  # Supplementary S5.3 (one seed)
    "none": {"final_p_true": 0.663, "pocket_probe_used": 0.0},
    "max_disagreement": {"final_p_true": 0.668, "pocket_probe_used": 0.0},
    "max_disagreement_all": {"final_p_true": 0.843, "pocket_probe_used": 1.0},
    "llm": {"final_p_true": 0.843, "pocket_probe_used": 1.0},
}
AUDITORS = {"none": "none", "max_disagreement": "max_disagreement", "max_disagreement_all": "max_disagreement_all",
            "llm": "llm_committee"}


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    policies: list[str] = ["none", "max_disagreement", "max_disagreement_all", "llm"]
    batch_size: int = Field(default=2, ge=1)
    budget: int = Field(default=8, ge=1)
    max_inject: int = Field(default=2, ge=0)
    decisive_ratio: float = Field(default=20.0, gt=1)
    pocket_h: float = 0.30
    pocket_e: float = 0.75
    pocket_tol: float = Field(default=0.08, gt=0)
    eliminate_by: int = Field(default=6, ge=1, description="m3_eliminated_by_N: P(M3) < 0.01 at a batch end by N")
    config: str | None = Field(default=None, description="experiment TOML (default examples/trap.toml)")
    llm_members: list[dict] = Field(default_factory=list)
    llm_hint: str = LLM_HINT_FIELD
    overrides: list[str] = Field(default_factory=list)


def runner_up_switch(cfg, points, leader: str = TRUE_MODEL, a: str = "M2", b: str = "M3") -> dict:
    """Exact for fixed-parameter hypotheses and Gaussian noise of known sigma: after measuring ``points``
    ((H, E) pairs, seeds included) with the truth generating the data, the probability that ``b`` ranks above
    ``a`` (log p_b - log p_a = ln(prior_b / prior_a) + sum (I_b - I_a)(2 y - I_a - I_b) / (2 sigma^2) is Gaussian
    in the noise), and the expected log-likelihood gain of ``leader`` over each.  A diagnostic from the truth:
    no planner sees it."""
    from tasai.inference import build_candidates
    from tasai.physics.noise import predict_sigma
    from tasai.physics.observation import truth_observation
    from tasai.physics.window import Cut, make_candidates
    t = cfg.instrument.truth
    truth = truth_observation(cfg)
    models = {m.name: m for m in build_candidates(cfg)}
    c = make_candidates(Cut.from_config(cfg.window), np.asarray([p[0] for p in points], float),
                        np.asarray([p[1] for p in points], float), None)
    It = np.asarray(truth.intensity(dict(t.params), c.hkl, c.E, c.sigma_e), float)
    sig2 = np.asarray(predict_sigma(np.maximum(It, 0.0), cfg.run.count_time, cfg.instrument.noise), float) ** 2
    I = {n: np.asarray(m.obs.intensity(dict(m.fixed), c.hkl, c.E, c.sigma_e), float) for n, m in models.items()}
    d = I[b] - I[a]
    mean = math.log(models[b].prior / models[a].prior) + float(np.sum(d * (2 * It - I[a] - I[b]) / (2 * sig2)))
    sd = float(np.sqrt(np.sum(d ** 2 / sig2)))
    gain = {n: float(np.sum(((It - I[n]) ** 2 - (It - I[leader]) ** 2) / (2 * sig2))) for n in (a, b)}
    return {"p_switch": float(0.5 * math.erfc(-mean / (sd * math.sqrt(2.0)))) if sd > 0 else float(mean > 0),
            "expected_gain_nats": gain}


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    from tasai.planning.audit import audit_metrics
    from tasai.config import load_config
    from tasai.physics.noise import describe
    raw = load_example("trap", protocol.config)
    common, pov, skipped = policy_setup("trap", protocol, raw, AUDITORS)

    def in_pocket(H, E):
        return (np.abs(np.asarray(H) - protocol.pocket_h) <= protocol.pocket_tol) & \
               (np.abs(np.asarray(E) - protocol.pocket_e) <= protocol.pocket_tol)

    def metrics(history, cfg):
        m = audit_metrics(history, TRUE_MODEL, protocol.decisive_ratio)
        pts = [p for h in history for p in h["points"] if p["phase"] != "seed"]
        m["pocket_probe_used"] = bool(pts) and bool(np.any(in_pocket([p["H"] for p in pts], [p["E"] for p in pts])))
        first = [h for h in history if h.get("phase") != "seed"][:1]
        fp = [p for h in first for p in h["points"]]
        m["pocket_first_batch"] = bool(fp) and bool(np.any(in_pocket([p["H"] for p in fp], [p["E"] for p in fp])))
        m["p_true_after_first_batch"] = float(first[0]["posterior"].get(TRUE_MODEL, 0.0)) if first else None
        audited = [h for h in history if h.get("phase") != "seed"]
        hit = [k + 1 for k, h in enumerate(audited)
               if h["points"] and np.any(in_pocket([p["H"] for p in h["points"]], [p["E"] for p in h["points"]]))]
        m["pocket_batch"] = hit[0] if hit else None
        # the structural blindness: a pocket probe in a batch planned while M2 was the runner-up
        blind_hit = False
        for prev, h in zip(history, history[1:]):
            ranked = sorted(prev.get("posterior", {}).items(), key=lambda kv: -kv[1])
            if len(ranked) > 1 and ranked[1][0] == "M2" and h["points"] and np.any(
                    in_pocket([p["H"] for p in h["points"]], [p["E"] for p in h["points"]])):
                blind_hit = True
        m["pocket_with_M2_runner_up"] = blind_hit
        # restated targets (issue 13): M3 eliminated (P < 0.01) at a batch end by N = eliminate_by; a pocket
        # probe in every batch planned while M4 led with M2 runner-up and M3 was still live (P >= 0.01: the trap;
        # once M3 is out the pocket separates nothing) - None when that never happened; the
        # runner-up M2 after every batch end, and the final P(M4) of the runs where it stayed so
        m[f"m3_eliminated_by_{protocol.eliminate_by}"] = any(
            h["n_measurements"] <= protocol.eliminate_by and h.get("posterior")
            and h["posterior"].get("M3", 1.0) < 0.01 for h in history)
        planned = []
        for prev, h in zip(history, history[1:]):
            ranked = [k for k, _ in sorted(prev.get("posterior", {}).items(), key=lambda kv: -kv[1])]
            if ranked[:2] == [TRUE_MODEL, "M2"] and prev["posterior"].get("M3", 0.0) >= 0.01:
                planned.append(bool(h["points"]) and bool(np.any(
                    in_pocket([p["H"] for p in h["points"]], [p["E"] for p in h["points"]]))))
        m["pocket_whenever_M4_leads_M2_runner_up"] = all(planned) if planned else None
        # "the runner-up stays M2": M3 never ranks among the top two at a batch end (seeds included), so the
        # rule's second choice never moves to M3 - the runs in which top-two stays blind to the pocket
        stays = bool(history) and all(
            len(h.get("posterior", {})) > 2
            and "M3" not in [k for k, _ in sorted(h["posterior"].items(), key=lambda kv: -kv[1])[:2]]
            for h in history)
        m["runner_up_stays_M2"] = stays
        m["final_p_true_given_M2_runner_up"] = m["final_p_true"] if stays else None
        post = history[-1]["posterior"] if history else {}
        for name in ("M2", "M3"):
            m[f"final_p_{name}"] = float(post.get(name, 0.0))
            m[f"p_{name}_after_first_batch"] = float(first[0]["posterior"].get(name, 0.0)) if first else None
        return m

    rows, traces = run_rows(raw, pov, seeds, progress, metrics, common, skipped)
    cfg0, _ = load_config(data=raw, overrides=common)
    notes = [
        "every row runs tasai.run.controller.run_experiment on examples/trap.toml; rows differ only in the auditor",
        f"pocket probe: |h - {protocol.pocket_h:g}| <= {protocol.pocket_tol:g} and |E - {protocol.pocket_e:g}| <= "
        f"{protocol.pocket_tol:g}; decisive ratio {protocol.decisive_ratio:g}",
        "medians over seeds; the paper's numbers are one seed",
        "top-two's ridge batch demotes M2 below M3 (p_M2/p_M3_after_first_batch), so its second batch probes the "
        "pocket (pocket_batch = 2); at N = 8 both rules have measured the same four points",
        "none: the fixed hypotheses have no free parameter and the example's contrast_weight is 0, so every "
        "candidate carries zero refinement information; the planner abstains (warning no_information, stopped "
        "after the seeds) instead of measuring a sequencer tie-break (which used to be the window corner h = 0, "
        "E = 0.13, one ridge width below the ridge, and gave none 0.88 by a coincidence of the grid); none's "
        "final P(M4) is the seeds' (n_measurements)",
    ]
    switch = {}
    for seed, tr in traces.get("max_disagreement", {}).items():
        batches = [h for h in tr if h.get("mode") != "seed"]
        if batches:
            pts = [(H, E) for h in tr[:tr.index(batches[0]) + 1] for H, E, _ in h["points"]]
            switch[seed] = runner_up_switch(cfg0, pts)
    if switch:
        ps = [v["p_switch"] for v in switch.values()]
        g = next(iter(switch.values()))["expected_gain_nats"]
        notes.append(f"top-two's first audited batch (seeds included; from the truth, diagnostic only): expected "
                     f"log-likelihood gain of M4 over M2 {g['M2']:.2f} nats, over M3 {g['M3']:.2f}; probability that "
                     f"M3 then ranks above M2 (so the second batch's runner-up is M3 and the rule probes the "
                     f"pocket) {min(ps):.2f}-{max(ps):.2f} over the seeds' batches (exact: fixed hypotheses, "
                     f"Gaussian noise)")
    notes += llm_notes(rows)
    return BenchOutput(runs=rows, noise_model=describe(cfg0.instrument.noise),
                       metrics=["final_p_true", "pocket_probe_used", "pocket_first_batch", "pocket_with_M2_runner_up",
                                "pocket_batch",
                                "p_true_after_first_batch", "p_M2_after_first_batch", "p_M3_after_first_batch",
                                "final_p_M2", "final_p_M3", "time_to_decisive", "wrong_leader_dwell",
                                f"m3_eliminated_by_{protocol.eliminate_by}", "pocket_whenever_M4_leads_M2_runner_up",
                                "runner_up_stays_M2", "final_p_true_given_M2_runner_up", "n_measurements",
                                *LLM_METRICS],
                       skipped=skipped, notes=notes, extra={"traces": traces, "runner_up_switch": switch})


def plot(output, path: str) -> None:
    plot_traces(output, path, TRUE_MODEL, "multi-model trap: P(M4) and measured energies")
