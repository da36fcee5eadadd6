"""``tasai bench discrimination``: in-loop model selection, NN vs J1-J2 (paper Fig. 6).

Truth: square-lattice FM (J1, J2, D) = (5.0, 0.5, 0.1), S = 1, the refinement benchmark's observation
(Lorentzian η = 0.5 meV, T = 5 K, amplitude 1, background 0.01) and noise (Poisson, 20 counts/s per unit
intensity), 30 s counts.  Candidates: ``NN`` (fm_square with J2 = 0 fixed; J1, D free) nested in ``J1J2``
(J1, J2, D free), equal priors, fits started from the priors (J1 ~ N(4, 2) in [2, 10], J2 ~ N(0, 0.5) in
[-0.5, 2], D ~ N(0.1, 0.1) in [0, 1]) - never the truth.

Seeds: six points at H = 0.1, 0.2, 0.25, 0.3, 0.35, 0.4 "on the observed branch (what a discovery phase
hands over)".  The branch energy is *located from data*, not taken from the truth: a model-free
constant-H energy scan (``locate_step`` meV steps, ``locate_time`` s each, not handed to the fit) gives the
energy of the highest observed intensity at each H, and the seed is measured there (snapped to the candidate
grid).  The scan is counted: the headline ``measurements_to_decisive`` and ``beam_time_to_decisive_h`` run
from nothing (scan + seeds + planner, moves and counts on the instrument clock);
``measurements_after_locating`` is the paper's count (seeds + planner).

``end_to_end`` runs the same scenario through the hybrid controller from no data at all (discovery,
automatic handoff, physics batches) and reports the count at which it becomes decisive.

Then the refinement policy ``info_rate`` (posterior-weighted Laplace information + leader/competitor
contrast) and the registry sequencer ``greedy`` choose ``batch_size`` points per batch; ``random`` (uniform
over the candidates) is the baseline.  Metric: ``measurements_to_decisive`` = the measurement count from
nothing (locating scan + seeds + planner points) at the end of the first batch where the leader is the true
family (J1J2) and the evidence ratio ≥ ``decisive_ratio`` (100), ``beam_time_to_decisive_h`` the instrument
clock then; ``budget`` counts the fitted measurements (seeds + planner), the scan comes on top;
``final_evidence_ratio`` at the budget (log10 is also reported); ``success`` = decisive within
``decisive_within`` (8) measurements after locating; ``log10_ratio_at_within`` = log10 of
the J1J2/NN evidence ratio after measurement 8 (how strongly the two post-seed points discriminate).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput
from tasai.bench.fm_scenario import FMScenario, noise_config, physics_chooser, run_policies

NAME = "discrimination"

PAPER = {"tasai": {"measurements_after_locating": 8, "success": "1/1 (one representative seed)"}}


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    truth: dict[str, float] = Field(default_factory=lambda: {"J1": 5.0, "J2": 0.5, "D": 0.1, "S": 1.0})
    linewidth: float = Field(default=0.5, gt=0)
    temperature: float = Field(default=5.0, gt=0)
    amplitude: float = Field(default=1.0, gt=0)
    background: float = Field(default=0.01, ge=0)
    rate: float = Field(default=20.0, gt=0)
    count_time: float = Field(default=30.0, gt=0)
    h_min: float = 0.05
    h_max: float = 0.45
    e_min: float = 0.5
    e_max: float = 45.0
    n_h: int = Field(default=41, ge=2)
    n_e: int = Field(default=90, ge=2)
    seed_h: list[float] = Field(default_factory=lambda: [0.1, 0.2, 0.25, 0.3, 0.35, 0.4])
    locate_step: float = Field(default=1.0, gt=0, description="meV step of the branch-locating scan")
    locate_time: float = Field(default=5.0, gt=0, description="s per point of the branch-locating scan")
    budget: int = Field(default=20, ge=1)
    batch_size: int = Field(default=1, ge=1)
    decisive_ratio: float = Field(default=100.0, gt=1)
    decisive_within: int = Field(default=8, ge=1)
    policies: list[str] = Field(default_factory=lambda: ["tasai", "random", "end_to_end"])
    e2e_budget: int = Field(default=60, ge=1, description="end_to_end: measurement budget of the hybrid run")
    e2e_batch: int = Field(default=2, ge=1, description="end_to_end: batch size of the hybrid run")
    e2e_grid_points: int = Field(default=16, ge=0, description="end_to_end: coarse discovery grid points")
    gamma: float = Field(default=0.7, gt=0)
    sequencer: str = "greedy"
    mcmc: bool = False


class Scenario(FMScenario):
    """One seeded run: the FM toy of :mod:`tasai.bench.fm_scenario` with the default simple motors and the
    NN / J1J2 candidates (equal priors, started from their priors)."""

    def __init__(self, proto: Protocol, seed: int, stream: int, registry):
        from tasai.config import InferenceConfig, MotorConfig
        from tasai.inference import CandidateModel
        S = proto.truth.get("S", 1.0)

        def models(obs):
            pm = {"J1": 4.0, "J2": 0.0, "D": 0.1}
            ps = {"J1": 2.0, "J2": 0.5, "D": 0.1}
            b = {"J1": (2.0, 10.0), "J2": (-0.5, 2.0), "D": (0.0, 1.0)}
            nn = CandidateModel(name="NN", obs=obs, free=["J1", "D"], bounds={k: b[k] for k in ("J1", "D")},
                                fixed={"S": S, "J2": 0.0}, prior=0.5, nested_in=["J1J2"],
                                prior_mean={k: pm[k] for k in ("J1", "D")},
                                prior_sigma={k: ps[k] for k in ("J1", "D")})
            full = CandidateModel(name="J1J2", obs=obs, free=["J1", "J2", "D"], bounds=dict(b), fixed={"S": S},
                                  prior=0.5, prior_mean=dict(pm), prior_sigma=dict(ps))
            return [nn, full]
        super().__init__(proto, seed, registry, stream=stream, run_id=f"bench-{NAME}-{seed}-{stream}",
                         motors=MotorConfig(model="simple"), start=(0.0, 0.0, 0.0, 5.0), models=models,
                         inference=InferenceConfig(mcmc=proto.mcmc), log=None)
        self.truth_model = "J1J2"

    def locate_branch(self, h: float) -> float:
        """Energy of the highest observed intensity in a model-free constant-H scan (discovery stand-in)."""
        p = self.proto
        Es = np.arange(p.e_min, p.e_max + 1e-9, p.locate_step)
        hkl = self.cut.hkl([h])[0]
        I = [self.request(hkl, e, p.locate_time, "discovery", "locate").intensity for e in Es]
        return float(Es[int(np.argmax(I))])

    def measure(self, i: int, phase: str, policy: str, boundary: bool) -> None:
        m = super().measure(i, phase, policy, boundary=boundary)
        c = self.cands
        st = self.state
        self.trace.append({"n": len(self.data), "clock_s": float(m.finished_at), "H": float(c.H[i]), "E": float(c.E[i]), "leader": st.leader,
                           "ratio": float(st.evidence_ratio), "ln_ratio": float(st.log_evidence_ratio),
                           "p_true": float(st.posterior[self.truth_model]), "boundary": boundary})


def end_to_end_config(proto: Protocol, seed: int):
    """The same scenario as a full hybrid run from nothing: discovery (registry ``enhanced_loggp``), the
    controller's automatic handoff, then info_rate + greedy batches (``e2e_batch`` points)."""
    from tasai.config import validate_config
    pm = {"J1": 4.0, "J2": 0.0, "D": 0.1}
    ps = {"J1": 2.0, "J2": 0.5, "D": 0.1}
    b = {"J1": (2.0, 10.0), "J2": (-0.5, 2.0), "D": (0.0, 1.0)}

    def par(k):
        return {"min": b[k][0], "max": b[k][1], "prior_mean": pm[k], "prior_sigma": ps[k]}
    S = proto.truth.get("S", 1.0)
    data = {
        "run": {"name": "discrimination-e2e", "seed": seed, "budget": proto.e2e_budget,
                "batch_size": proto.e2e_batch, "count_time": proto.count_time},
        "window": {"origin": [0, 0, 0], "direction": [1, 1, 0], "h_min": proto.h_min, "h_max": proto.h_max,
                   "e_min": proto.e_min, "e_max": proto.e_max, "n_h": proto.n_h, "n_e": proto.n_e},
        "observation": {"amplitude": proto.amplitude, "background": proto.background,
                        "temperature": proto.temperature, "linewidth": proto.linewidth, "resolution": "none"},
        "instrument": {"kinematics": "none", "start": [0.0, 0.0, 0.0, 5.0],
                       "noise": {"kind": "poisson", "counts_per_unit": proto.rate, "systematic": 0.0},
                       "truth": {"backend": "analytic", "model": "fm_square", "params": dict(proto.truth)}},
        "models": [
            {"name": "NN", "model": "fm_square", "prior": 0.5, "nested_in": ["J1J2"],
             "params": {"J1": par("J1"), "D": par("D"), "J2": {"value": 0.0, "fixed": True},
                        "S": {"value": S, "fixed": True}}},
            {"name": "J1J2", "model": "fm_square", "prior": 0.5,
             "params": {"J1": par("J1"), "J2": par("J2"), "D": par("D"), "S": {"value": S, "fixed": True}}}],
        "discovery": {"policy": "enhanced_loggp", "grid_points": proto.e2e_grid_points},
        "inference": {"mcmc": proto.mcmc},
        "stop": {"decisive_ratio": proto.decisive_ratio},
    }
    return validate_config(data)


def run_end_to_end(proto: Protocol, seed: int, registry) -> dict[str, Any] | str:
    try:
        from tasai.run.controller import run_experiment
    except ImportError as exc:
        return f"skipped: the hybrid controller is unavailable ({exc})"
    cfg = end_to_end_config(proto, seed)
    res = run_experiment(cfg, registry=registry, progress=None)
    hist = [h for h in res.history if h.get("posterior")]
    hit = next((h for h in hist if h.get("leader") == "J1J2" and (h.get("evidence_ratio") or 0) >= proto.decisive_ratio),
               None)
    s = res.summary
    beam = float(res.measurements[hit["n_measurements"] - 1].finished_at) / 3600.0 if hit else None
    return {"policy": "end_to_end", "seed": seed, "measurements_to_decisive": hit["n_measurements"] if hit else None,
            "beam_time_to_decisive_h": beam,
            "final_p_true": (s.get("models", {}).get("J1J2", {}) or {}).get("posterior"),
            "n_measurements": s.get("n_measurements"), "success": hit is not None,
            "phases": [(h.get("n_measurements"), h.get("mode"), h.get("leader")) for h in res.history]}


def run_policy(name: str, proto: Protocol, seed: int, registry, stream: int) -> dict[str, Any] | str:
    if name == "end_to_end":
        return run_end_to_end(proto, seed, registry)
    sc = Scenario(proto, seed, stream, registry)
    if name == "tasai":
        choose = physics_chooser(sc, registry.create("refinement", "info_rate", gamma=proto.gamma),
                                 registry.create("sequencer", proto.sequencer))
    elif name == "random":
        def choose(n):
            return [int(i) for i in sc.rng.choice(len(sc.cands), size=n, replace=False)]
    else:
        raise ValueError(f"policies: unknown policy {name!r}; choose from tasai, random")
    seeds = [sc.nearest(h, sc.locate_branch(h)) for h in proto.seed_h]
    n_locate = sc._seq                  # the locating scan's measurements (counted, not fitted)
    for k, i in enumerate(seeds):
        sc.measure(i, "seed", "seed", boundary=(k == len(seeds) - 1))
    while len(sc.data) < proto.budget:
        n = min(proto.batch_size, proto.budget - len(sc.data))
        idx = choose(n)
        for k, i in enumerate(idx):
            sc.measure(i, "physics", name, boundary=(k == len(idx) - 1))
    hit = next((r for r in sc.trace if r["boundary"] and r["leader"] == sc.truth_model
                and r["ratio"] >= proto.decisive_ratio), None)
    last = sc.trace[-1]
    lr = last["ln_ratio"] / math.log(10.0)
    return {"policy": name, "seed": seed, "measurements_to_decisive": n_locate + hit["n"] if hit else None,
            "beam_time_to_decisive_h": hit["clock_s"] / 3600.0 if hit else None,
            "measurements_after_locating": hit["n"] if hit else None, "locating_measurements": n_locate,
            "final_evidence_ratio": last["ratio"] if last["leader"] == sc.truth_model else 1.0 / last["ratio"],
            "log10_final_ratio": lr if last["leader"] == sc.truth_model else -lr,
            "final_p_true": last["p_true"], "success": bool(hit and hit["n"] <= proto.decisive_within),
            "log10_ratio_at_within": _log10_at(sc.trace, proto.decisive_within, sc.truth_model),
            "seed_E": [float(sc.cands.E[i]) for i in seeds], "trace": sc.trace}


def _log10_at(trace, n, truth):
    """log10(w_truth / w_other) after measurement ``n`` (None if the run is shorter)."""
    r = next((x for x in trace if x["n"] == n), None)
    if r is None:
        return None
    v = r["ln_ratio"] / math.log(10.0)
    return v if r["leader"] == truth else -v


def run(protocol: Protocol, seeds: list[int], progress) -> BenchOutput:
    from tasai.physics.noise import describe
    from tasai.plugins import default_registry
    reg = default_registry()
    runs, skipped = run_policies(protocol.policies, seeds, progress,
                                 lambda name, seed, k: run_policy(name, protocol, seed, reg, stream=k))
    notes = [f"decisive = leader is J1J2 with evidence ratio >= {protocol.decisive_ratio:g}, checked at batch ends "
             f"(batch {protocol.batch_size}); measurements_to_decisive and beam_time_to_decisive_h count from "
             f"nothing: the locating scan, the {len(protocol.seed_h)} seeds and the planner's points (moves and "
             f"counts on the instrument clock); measurements_after_locating = the seeds and the planner's points "
             f"(the paper's count); success = decisive within {protocol.decisive_within} after locating",
             f"seed energies located by a model-free constant-H energy scan ({protocol.locate_step:g} meV steps, "
             f"{protocol.locate_time:g} s per point; counted in the headline, not fitted), never the truth",
             "final_evidence_ratio is J1J2 / NN (< 1 when NN leads)",
             f"end_to_end: the hybrid controller from nothing (enhanced_loggp discovery with "
             f"{protocol.e2e_grid_points} grid points, automatic handoff, info_rate + greedy, batch "
             f"{protocol.e2e_batch}, budget {protocol.e2e_budget}); decisive checked at its batch ends"]
    return BenchOutput(runs=runs, noise_model=describe(NoiseConfig_for(protocol)),
                       metrics=["measurements_to_decisive", "beam_time_to_decisive_h", "measurements_after_locating",
                                "locating_measurements", "log10_ratio_at_within", "final_evidence_ratio",
                                "log10_final_ratio", "final_p_true"], skipped=skipped, notes=notes)


def NoiseConfig_for(proto):
    return noise_config(proto)


def plot(output, path: str) -> None:
    """Paper Fig. 6: log10 of the J1J2 / NN evidence ratio after every measurement, per policy and seed, with
    the decisive threshold and the measurement at which each run became decisive."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tasai.errors import UsageError
    runs = output["runs"] if isinstance(output, dict) else output.runs
    cfg = output.get("config", {}) if isinstance(output, dict) else {}
    thr = float(cfg.get("decisive_ratio", 100.0))
    traced = [r for r in runs if r.get("trace")]
    if not traced:
        raise UsageError("nothing to plot: no run with a per-measurement trace (end_to_end only?)")
    fig, ax = plt.subplots(figsize=(9, 5.2))
    pols = list(dict.fromkeys(r["policy"] for r in traced))
    n_seed = len(cfg.get("seed_h", [])) or 6
    ax.axvspan(0, n_seed + 0.5, color="#eeeeee", lw=0, zorder=0)
    ax.text(n_seed / 2 + 0.25, 0.97, "seeds", transform=ax.get_xaxis_transform(), ha="center", va="top", fontsize=8)
    top = 10.0
    for k, pol in enumerate(pols):
        for j, r in enumerate(x for x in traced if x["policy"] == pol):
            n = np.array([t["n"] for t in r["trace"]], float)
            v = np.array([t["ln_ratio"] / math.log(10.0) * (1 if t["leader"] == "J1J2" else -1) for t in r["trace"]])
            v = np.clip(v, -20, 400)
            top = max(top, float(np.nanmax(v)))
            ax.plot(n, v, ls="-" if k == 0 else "--", marker="os^D"[k % 4], ms=3, lw=1.2, color=f"C{k}", alpha=0.8,
                    label=pol if j == 0 else None, zorder=3)
            if r.get("measurements_to_decisive"):
                ax.plot([r["measurements_to_decisive"]], [math.log10(thr)], "v", ms=8, color=f"C{k}", mec="black",
                        mew=0.5, zorder=4)
    ax.axhline(math.log10(thr), color="black", ls=":", lw=0.8)
    ax.text(0.3, math.log10(thr) + 0.01 * top, f"decisive: ratio {thr:g}", fontsize=8)
    ax.axhline(0, color="grey", lw=0.6)
    ax.axvline(8, color="grey", ls="--", lw=0.8)
    ax.text(8.2, 0.9 * top, "paper: decisive at 8", fontsize=8, color="grey")
    ax.set_ylim(-0.05 * top, 1.05 * top)
    ax.set_xlim(0, max(max(t["n"] for r in traced for t in r["trace"]), 9) + 0.5)
    ax.set_xlabel("measurements (seeds included)")
    ax.set_ylabel("log10 evidence ratio J1J2 / NN")
    ax.set_title(f"discrimination: NN vs J1-J2, {len(traced)} runs (triangles: decisive at a batch end)",
                 fontsize=11)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
