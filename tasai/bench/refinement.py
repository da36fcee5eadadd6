"""``tasai bench refinement``: wall-clock-aware parameter refinement with a known model family (paper Fig. 5,
Supplementary S3.1-S3.2).

Scenario (``../shared/spec/benchmarks.md``): square-lattice FM with the paper's dispersion
ω = 2S[2J1(1-cos2πH) + 2J2(1-cos²2πH)] + D(2S-1) along (H,H,0), truth (J1, J2, D) = (5.3, 0.6, 0.28),
S = 1; I = background + amplitude·L(E-ω; η)·[n(E,T)+1] with the area-normalised Lorentzian of HWHM
η = 0.5 meV, T = 5 K, amplitude 1, background 0.01 (no resolution: a fixed-Q toy); Poisson counts at 20
counts/s per unit intensity, 10 s per point (notes §2.4).  Simplified motors v_H = 0.01 r.l.u./s, v_E =
0.5 meV/s, 3 s overhead, start (0, 0, 0, 5 meV).  Budget 18 measurements including three prior-triplet
seeds at H = 0.07, 0.18, 0.30 with E = ω_prior(H) + {0, +0.35, -0.35} (ω_prior from the prior means
(4.2, 0.35, 0.12), never the truth).

Every policy uses the same action space (the reachable 47 x 199 candidate grid of the window H ∈ [0.02,
0.48], E ∈ [0.5, 50]), the same batch size (1: re-planned after every point), the same simulated
instrument (registry driver ``simulated_tas`` with ``kinematics = "none"``) and the same inference engine
(fits of J1, J2, D - and of amplitude and background, see below - after every point; ``explore`` > 0 adds the engine's
global chi2 exploration, off by default: it did not change the medians, see ``InferenceEngine``).  The fits
are MAP (``prior_in_fit = true``, every row alike): the protocol's priors J1 = 4.2 +- 1.0, J2 = 0.35 +- 0.3,
D = 0.12 +- 0.15 (the reference's start model as the means; the widths were fixed with the benchmark, before
MAP existed) enter the fitted objective, so the estimate maximises the posterior whose curvature the Laplace
covariance already used.  With 3-6 points the maximum-likelihood fit sits in far basins (J2 pinned at a
bound) and the planner chases them; the prior keeps the early estimates physical.  ``--set
prior_in_fit=false`` gives the maximum-likelihood rows.  Policies:

Nuisances (issue 29): the planner does not get the truth's amplitude, background, linewidth and temperature.
Each seed draws them from the priors of :data:`NUISANCE_PRIORS` (none centred on the truth; one
SeedSequence.spawn() child of the seed's ``scenario`` stream per parameter, :func:`planner_nuisance`, the same
draws for every policy of a seed); amplitude and background are then fitted (MAP, the draws as prior means),
linewidth and temperature stay at the draws (the planner's observation model is not the instrument's).  The
A-optimal criterion counts the trace of (J1, J2, D) only (``a_params``).  ``--set nuisance=truth`` is the
set-up before issue 29 (the truth's values, amplitude and background known), a labelled variant.

* ``tasai`` (the headline row): registry refinement policy ``info_rate`` with the A-optimal criterion +
  registry sequencer ``greedy`` (α = info^γ / (count + move), γ = 0.7), at the protocol's fixed 10 s.  The
  criterion follows the bench's goal: the target is the RMS error of (J1, J2, D), three energies in meV, i.e.
  the trace of their error covariance, and ``a_optimal`` scores a point by the share of tr Σ it removes; the
  paper's log-det InfoGain (``d_optimal``, the policy's own default, scale-free and so the right choice when
  the free parameters mix units, as in the pilot) also rewards shrinking directions that are already known.
  ``--set policy_options.criterion=d_optimal`` gives the paper's row.  Median time to threshold (never =
  inf), successes, MAP fits: seeds 0-4 105 s 5/5, seeds 0-19 146 s 20/20, seeds 20-39 164 s 20/20 (d_optimal:
  144 s 4/5, 178 s 16/20, 210 s 16/20);
* ``tasai_adaptive`` (a default row): the same planner with adaptive count time - a menu of count times
  (``count_times`` = 5, 10, 20, 40 s, on top of ``policy_options``: each candidate gets the time with the
  best information rate info(t)^γ/(t + move) from the current position, and the instrument counts for it);
  options ``adaptive_policy_options``; paired with the ``tasai`` row's random stream, so the two rows
  differ only in the count time.  Not the headline: the protocol fixes 10 s counts (the paper's setting,
  Supplementary "Fixed count time"), and over the fixed-time A-optimal row it gains little: seeds 0-4 100 s
  5/5, seeds 0-19 145 s 20/20, seeds 20-39 154 s 20/20 (with ``d_optimal`` it gains more, 158 s 16/20 on
  seeds 0-19);
* ``tasai_lookahead`` (opt-in, add it to ``policies``): the non-myopic variant - ``info_rate`` with the
  A-optimal criterion and the ``mcts`` sequencer as a receding-horizon planner (``horizon`` = 8 points,
  ``n_informative`` = 5 far-away informative children per node), executing the first point of the best
  8-point sequence; options ``lookahead_policy_options`` / ``lookahead_sequencer_options``; it uses the
  ``tasai`` row's random stream (a paired comparison).  Not the default: against the A-optimal greedy row it
  is slower on seeds 0-4 (128 s 5/5 vs 105 s) and level on seeds 0-19 (144 s 20/20 vs 146 s) for far more
  planning (229 s wall for its 5 runs at load ~8; medians never = inf, measured at 3fc9578);
* ``random``: H uniform in the window, E = ω_fit(H) + U(-2, 2), snapped to the nearest candidate
  (the reference baseline);
* ``grid``: 60 H values across the window visited in order, E = ω_fit(H), snapped;
* ``loggp``: registry discovery policy ``loggp`` (model-agnostic GP variance), or "skipped: reason".

Metrics: ``measurements_to_threshold`` and ``time_to_threshold_s`` (instrument clock at the end of the
first measurement after whose fit RMS(θ̂ - θ) over (J1, J2, D) ≤ 0.05 meV, counted once the fit has
at least ``min_points`` = 4 points - fewer points than 3 parameters + 1 can cross by luck; None if never),
``final_rms`` after the budget, ``success`` = threshold reached within the budget.
"""
from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput
from tasai.bench.fm_scenario import FMScenario, noise_config, physics_chooser, run_policies

NAME = "refinement"

PAPER = {
    "tasai": {"measurements_to_threshold": 8, "time_to_threshold_s": 205.0,
              "note": "median over five seeds 205 s; the representative (searched) seed 170.3 s at 8 points"},
    "random": {"measurements_to_threshold": 17, "time_to_threshold_s": 542.2},
    "grid": {"final_rms": 0.576, "success": "0/1"},
    "loggp": {"final_rms": 0.152, "success": "0/1"},
}

PARAMS = ("J1", "J2", "D")

#: what a scientist knows of the nuisances before the experiment (log-normal: median, log_sigma), none centred
#: on the truth (amplitude 1, background 0.01, linewidth 0.5 meV, temperature 5 K): the absolute scale to a
#: factor ~1.5, the background to a factor ~1.6, the linewidth from the resolution and a previous scan to
#: ~20 %, the sample temperature from a thermometer that reads 0.3 K high to ~5 %.  Each seed draws the
#: planner's values from these (:func:`planner_nuisance`)
NUISANCE_PRIORS: dict[str, dict[str, float]] = {
    "amplitude": {"median": 0.7, "log_sigma": 0.4},
    "background": {"median": 0.02, "log_sigma": 0.5},
    "linewidth": {"median": 0.6, "log_sigma": 0.2},
    "temperature": {"median": 5.3, "log_sigma": 0.05},
}
#: the ``scenario`` stream key of the nuisance draws (tasai.run.streams): one spawned child per parameter
NUISANCE_STREAM = 29
#: fitted nuisances (nuisance = 'prior'): bounds, and the prior width relative to the drawn mean (amplitude) or
#: absolute (background)
NUISANCE_FIT = {"amplitude": {"bounds": (0.02, 20.0), "sigma_rel": 1.0},
                "background": {"bounds": (0.0, 1.0), "sigma_abs": 0.05}}


def planner_nuisance(priors: dict[str, dict[str, float]], seed: int) -> dict[str, float]:
    """The planner's nuisance values of run ``seed``: each drawn from its log-normal prior with its own spawned
    child of the seed's ``scenario`` stream (``RunStreams(seed).seq("scenario", NUISANCE_STREAM, i)``), so the
    draws depend on the seed and the priors only - never on the truth - and are the same for every policy."""
    from tasai.run.streams import RunStreams
    st = RunStreams(seed)
    out = {}
    for i, name in enumerate(("amplitude", "background", "linewidth", "temperature")):
        pr = priors[name]
        z = float(st.rng("scenario", NUISANCE_STREAM, i).standard_normal())
        out[name] = float(pr["median"] * math.exp(pr["log_sigma"] * z))
    return out


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    truth: dict[str, float] = Field(default_factory=lambda: {"J1": 5.3, "J2": 0.6, "D": 0.28, "S": 1.0})
    prior_mean: dict[str, float] = Field(default_factory=lambda: {"J1": 4.2, "J2": 0.35, "D": 0.12})
    prior_sigma: dict[str, float] = Field(default_factory=lambda: {"J1": 1.0, "J2": 0.3, "D": 0.15})
    bounds: dict[str, tuple[float, float]] = Field(
        default_factory=lambda: {"J1": (3.0, 7.0), "J2": (0.0, 1.2), "D": (0.0, 1.0)})
    linewidth: float = Field(default=0.5, gt=0)
    temperature: float = Field(default=5.0, gt=0)
    amplitude: float = Field(default=1.0, gt=0)
    background: float = Field(default=0.01, ge=0)
    rate: float = Field(default=20.0, gt=0, description="counts/s per unit intensity")
    count_time: float = Field(default=10.0, gt=0)
    v_h: float = Field(default=0.01, gt=0)
    v_e: float = Field(default=0.5, gt=0)
    overhead: float = Field(default=3.0, ge=0)
    start: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 5.0)
    h_min: float = 0.02
    h_max: float = 0.48
    e_min: float = 0.5
    e_max: float = 50.0
    n_h: int = Field(default=47, ge=2)
    n_e: int = Field(default=199, ge=2)
    seed_h: list[float] = Field(default_factory=lambda: [0.07, 0.18, 0.30])
    seed_de: list[float] = Field(default_factory=lambda: [0.0, 0.35, -0.35])
    budget: int = Field(default=18, ge=1)
    threshold: float = Field(default=0.05, gt=0)
    policies: list[str] = Field(default_factory=lambda: ["tasai", "random", "grid", "loggp", "tasai_adaptive"])
    gamma: float = Field(default=0.7, gt=0)
    sequencer: str = "greedy"
    nuisance: Literal["prior", "truth"] = Field(
        default="prior", description="the planner's amplitude, background, linewidth and temperature: 'prior' = "
        "drawn per seed from nuisance_priors (never from the truth; amplitude and background then fitted, "
        "with the draws as prior means); 'truth' = the truth's own values, amplitude and background known (the "
        "set-up before issue 29, a labelled variant)")
    nuisance_priors: dict[str, dict[str, float]] = Field(
        default_factory=lambda: {k: dict(v) for k, v in NUISANCE_PRIORS.items()},
        description="log-normal priors (median, log_sigma) of the planner's nuisance values")
    policy_options: dict = Field(default_factory=lambda: {"criterion": "a_optimal", "a_params": list(PARAMS)},
                                 description="options of the info_rate policy (tasai row): the A-optimal criterion "
                                 "(the bench's target is the RMS error of J1, J2, D, all in meV); "
                                 "policy_options.criterion=d_optimal gives the paper's log-det InfoGain row")
    sequencer_options: dict = Field(default_factory=dict, description="options of the sequencer (tasai row)")
    lookahead_policy_options: dict = Field(default_factory=lambda: {"criterion": "a_optimal", "a_params": list(PARAMS)},
                                           description="info_rate options of the tasai_lookahead row")
    adaptive_policy_options: dict = Field(
        default_factory=lambda: {"count_times": [5.0, 10.0, 20.0, 40.0]},
        description="info_rate options of the tasai_adaptive row (on top of policy_options): adaptive count time")
    lookahead_sequencer: str = "mcts"
    lookahead_sequencer_options: dict = Field(default_factory=lambda: {"horizon": 8, "n_informative": 5},
                                              description="sequencer options of the tasai_lookahead row")
    mcmc: bool = Field(default=False, description="escalate to MCMC inside the loop (off: the paper's fast loop)")
    prior_in_fit: bool = Field(default=True, description="MAP fits for every row (inference.prior_in_fit): the "
                               "prior_mean +- prior_sigma priors enter the fitted objective")
    explore: int = Field(default=0, ge=0, le=100_000, description="global chi2 exploration of the inference "
                         "engine: parameter vectors scored per fit (InferenceEngine(explore=...)); 0 = off")
    explore_polish: int = Field(default=6, ge=1, le=100, description="distinct best explored vectors polished")
    grid_columns: int = Field(default=60, ge=2)
    batch_size: int = Field(default=1, ge=1, description="points planned per batch (the same for every policy)")
    min_points: int = Field(default=4, ge=1, description="the threshold counts only once the fit has this many "
                                                         "points (and more than the 3 parameters): the reference "
                                                         "fits from 4 points; earlier crossings are luck")


# ---------------------------------------------------------------------------------------------- setup


def omega_fm(p: dict[str, float], H: np.ndarray) -> np.ndarray:
    """The paper's FM dispersion along (H,H,0) (used only for seeds from the prior and baselines' targets)."""
    c = np.cos(2 * np.pi * np.asarray(H, float))
    S = p.get("S", 1.0)
    return 2 * S * (2 * p["J1"] * (1 - c) + 2 * p["J2"] * (1 - c * c)) + p["D"] * (2 * S - 1)


class Scenario(FMScenario):
    """One seeded run of the refinement scenario (shared by refinement and coverage): the FM toy of
    :mod:`tasai.bench.fm_scenario` with the simplified motors and the one-model (J1, J2, D) engine."""

    def __init__(self, proto: Protocol, seed: int, stream: int, registry, inference_overrides=None):
        from tasai.config import InferenceConfig, MotorConfig
        from tasai.inference import CandidateModel

        nz = planner_nuisance(proto.nuisance_priors, seed) if proto.nuisance == "prior" else None
        free, bounds = list(PARAMS), dict(proto.bounds)
        pm, ps = dict(proto.prior_mean), dict(proto.prior_sigma)
        if nz is not None:      # amplitude and background fitted, their drawn values the prior means
            for k, f in NUISANCE_FIT.items():
                free.append(k)
                bounds[k] = f["bounds"]
                pm[k] = nz[k]
                ps[k] = f["sigma_rel"] * nz[k] if "sigma_rel" in f else f["sigma_abs"]

        def models(obs):
            return [CandidateModel(name="fm", obs=obs, free=free, bounds=bounds,
                                   fixed={"S": proto.truth.get("S", 1.0)}, prior_mean=pm, prior_sigma=ps)]
        super().__init__(proto, seed, registry, stream=stream, run_id=f"bench-{NAME}-{seed}-{stream}",
                         motors=MotorConfig(model="simple", v_h=proto.v_h, v_e=proto.v_e, overhead=proto.overhead),
                         start=proto.start, models=models,
                         inference=InferenceConfig(mcmc=proto.mcmc, prior_in_fit=proto.prior_in_fit,
                                                   **(inference_overrides or {})),
                         engine_options={"explore": proto.explore, "explore_polish": proto.explore_polish},
                         planner_nuisance=nz)
        self.model = self.models[0]

    def measure(self, i: int, phase: str, policy: str) -> None:
        m = super().measure(i, phase, policy, boundary=True)
        f = self.state.fits["fm"]
        err = np.array([f.values[p] - self.proto.truth[p] for p in PARAMS])
        self.trace.append({"n": len(self.data), "t": self.driver.clock(), "H": float(self.cands.H[i]),
                           "E": float(self.cands.E[i]), "rms": float(np.sqrt(np.mean(err ** 2))),
                           "move": m.move_time, "count": m.count_time, **{p: f.values[p] for p in PARAMS}})

    def seed_points(self) -> list[int]:
        pm = dict(self.proto.prior_mean, S=self.proto.truth.get("S", 1.0))
        out = []
        for h, de in zip(self.proto.seed_h, self.proto.seed_de):
            e = float(np.clip(omega_fm(pm, np.array([h]))[0] + de, self.proto.e_min, self.proto.e_max))
            out.append(self.nearest(h, e))
        return out

    def omega_fit(self, H) -> np.ndarray:
        p = self.state.params("fm")
        return omega_fm(p, np.asarray(H, float))


def _chooser(name: str, sc: Scenario, proto: Protocol):
    """A function () -> candidate index for policy ``name``, or a skip reason (str)."""
    reg = sc.reg
    physics_rows = {   # row -> (info_rate options, sequencer, sequencer options)
        "tasai": (proto.policy_options, proto.sequencer, proto.sequencer_options),
        "tasai_adaptive": ({**proto.policy_options, **proto.adaptive_policy_options}, proto.sequencer,
                           proto.sequencer_options),
        "tasai_lookahead": (proto.lookahead_policy_options, proto.lookahead_sequencer,
                            proto.lookahead_sequencer_options),
    }
    if name in physics_rows:
        pol_opts, seq_name, seq_opts = physics_rows[name]
        pol = reg.create("refinement", "info_rate", **{"gamma": proto.gamma, **pol_opts})
        try:
            seq = reg.create("sequencer", seq_name, **seq_opts)
        except Exception as exc:  # noqa: BLE001 - reported as a skipped row
            return f"skipped: sequencer {seq_name!r} unavailable ({exc})"
        return physics_chooser(sc, pol, seq)
    if name == "random":
        @_batched
        def choose():
            h = sc.rng.uniform(proto.h_min, proto.h_max)
            e = float(sc.omega_fit([h])[0]) + sc.rng.uniform(-2.0, 2.0)
            return sc.nearest(h, float(np.clip(e, proto.e_min, proto.e_max)))
        return choose
    if name == "grid":
        cols = np.linspace(proto.h_min, proto.h_max, proto.grid_columns)
        state = {"k": 0}

        @_batched
        def choose():
            h = cols[state["k"] % len(cols)]
            state["k"] += 1
            e = float(sc.omega_fit([h])[0])
            return sc.nearest(h, float(np.clip(e, proto.e_min, proto.e_max)))
        return choose
    if name == "loggp":
        try:
            pol = reg.create("discovery", "loggp")
        except Exception as exc:  # noqa: BLE001
            return f"skipped: discovery policy 'loggp' unavailable ({exc})"

        def choose(n=1):
            return [sc.nearest(p.H, p.E) for p in pol.suggest(sc.ctx(), n)]
        return choose
    raise ValueError(f"policies: unknown policy {name!r}; choose from tasai, tasai_adaptive, tasai_lookahead, "
                     "random, grid, loggp")


def _batched(fn):
    def choose(n=1):
        return [fn() for _ in range(n)]
    return choose


def run_policy(name: str, proto: Protocol, seed: int, registry, stream: int) -> dict[str, Any] | str:
    sc = Scenario(proto, seed, stream, registry)
    choose = _chooser(name, sc, proto)
    if isinstance(choose, str):
        return choose
    for i in sc.seed_points()[: proto.budget]:
        sc.measure(i, "seed", "seed")
    while len(sc.data) < proto.budget:
        n = min(proto.batch_size, proto.budget - len(sc.data))
        idx = choose(n)
        if not idx:
            break
        for i in idx:
            sc.measure(i, "physics", name)
    n_min = max(proto.min_points, len(PARAMS) + 1)
    hit = next((r for r in sc.trace if r["n"] >= n_min and r["rms"] <= proto.threshold), None)
    last = sc.trace[-1]
    return {"policy": name, "seed": seed,
            "measurements_to_threshold": hit["n"] if hit else None,
            "time_to_threshold_s": hit["t"] if hit else None,
            "final_rms": last["rms"], "elapsed_s": last["t"], "success": hit is not None,
            "final": {p: last[p] for p in PARAMS},
            "stderr": dict(sc.state.fits["fm"].stderr),
            "planner_nuisance": sc.planner_nuisance,
            "final_nuisance": {k: sc.state.fits["fm"].values[k] for k in NUISANCE_FIT
                               if k in sc.state.fits["fm"].values},
            "move_s": float(sum(r["move"] for r in sc.trace)),
            "trace": sc.trace}


def _registry():
    from tasai.plugins import default_registry
    return default_registry()


def run(protocol: Protocol, seeds: list[int], progress) -> BenchOutput:
    reg = _registry()
    def one(name, seed, k):
        if name in ("tasai_lookahead", "tasai_adaptive"):  # paired with the tasai row: the same random stream
            k = protocol.policies.index("tasai") if "tasai" in protocol.policies else 0
        return run_policy(name, protocol, seed, reg, stream=k)
    runs, skipped = run_policies(protocol.policies, seeds, progress, one)
    notes = [f"threshold RMS(J1,J2,D) <= {protocol.threshold} meV; budget {protocol.budget} incl. "
             f"{len(protocol.seed_h)} prior-triplet seeds; batch size 1 for every policy; same candidate grid "
             f"({protocol.n_h}x{protocol.n_e}) and inference engine for every policy ("
             + ("MAP fits: the priors " + ", ".join(f"{k} = {protocol.prior_mean[k]:g} +- {protocol.prior_sigma[k]:g}"
                                                   for k in PARAMS) + " enter the objective"
                if protocol.prior_in_fit else "maximum-likelihood fits") + ")",
             "time_to_threshold_s in the rows is the median over the runs that reached it (see success); the "
             "line below counts a run that never reaches it as infinite",
             ("planner's nuisances from priors, never the truth's: each seed draws amplitude, background, "
              "linewidth and temperature from log-normal priors (" + ", ".join(
                  f"{k} median {v['median']:g} x/ exp({v['log_sigma']:g})" for k, v in protocol.nuisance_priors.items())
              + "), one spawned child of the seed's scenario stream each; amplitude and background are fitted "
              "(the draws their prior means), linewidth and temperature fixed at the draws; the instrument "
              f"simulates the truth's ({protocol.amplitude:g}, {protocol.background:g}, {protocol.linewidth:g} meV, "
              f"{protocol.temperature:g} K); the A-optimal trace is over J1, J2, D (a_params)"
              if protocol.nuisance == "prior" else
              "nuisance = 'truth' (labelled variant, the set-up before issue 29): the planner's amplitude, "
              "background, linewidth and temperature are the truth's, amplitude and background known"),
             "time = instrument clock (move + count); the paper's 170 s is one searched seed, its five-seed "
             "median 205 s",
             f"tasai row: info_rate criterion {protocol.policy_options.get('criterion', 'd_optimal')}, sequencer "
             f"{protocol.sequencer}, the protocol's fixed {protocol.count_time:g} s per point"
             + ("; tasai_adaptive: the same with count times "
                + ", ".join(f"{t:g}" for t in {**protocol.policy_options, **protocol.adaptive_policy_options}
                            .get("count_times") or []) + " s"
                if "tasai_adaptive" in protocol.policies else "")]
    tas = [r for r in runs if r["policy"] == "tasai"]
    if tas:
        med_t = _median([r["time_to_threshold_s"] for r in tas])
        others = {}
        for name in protocol.policies:
            if name in ("tasai", "tasai_lookahead", "tasai_adaptive") or name in skipped:
                continue
            others[name] = _median([r["time_to_threshold_s"] for r in runs if r["policy"] == name])
        extra = ""
        for row in ("tasai_adaptive", "tasai_lookahead"):
            rr = [r for r in runs if r["policy"] == row]
            if rr:
                extra += f" ({row} {_s(_median([r['time_to_threshold_s'] for r in rr]))})"
        notes.append("median time to threshold (never = inf): tasai "
                     + _s(med_t) + extra + "; " + ", ".join(f"{k} {_s(v)}" for k, v in others.items()))
    from tasai.physics.noise import describe
    return BenchOutput(runs=runs, noise_model=describe(_noise(protocol)),
                       metrics=["measurements_to_threshold", "time_to_threshold_s", "final_rms"],
                       skipped=skipped, notes=notes)


def _noise(proto):
    return noise_config(proto)


def _median(vals):
    v = [x if x is not None else math.inf for x in vals]
    return float(np.median(v)) if v else math.nan


def _s(v):
    return "never" if not math.isfinite(v) else f"{v:.0f} s"


def plot(doc: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    colors = {"tasai": "C3", "tasai_lookahead": "C4", "tasai_adaptive": "C5", "random": "C0", "grid": "C2", "loggp": "C1"}
    for r in doc["runs"]:
        tr = r["trace"]
        ax[0].semilogy([x["t"] for x in tr], [x["rms"] for x in tr], color=colors.get(r["policy"], "k"), alpha=0.6,
                       label=r["policy"] if r["seed"] == doc["seeds"][0] else None)
        if r["policy"] == "tasai" and r["seed"] == doc["seeds"][0]:
            ax[1].plot([x["H"] for x in tr], [x["E"] for x in tr], "o-", color="C3")
    thr = doc["config"]["threshold"]
    ax[0].axhline(thr, color="k", ls="--", lw=1)
    ax[0].set_xlabel("elapsed time (s)")
    ax[0].set_ylabel("RMS parameter error (meV)")
    ax[0].legend()
    ax[1].set_xlabel("H (r.l.u.)")
    ax[1].set_ylabel("E (meV)")
    ax[1].set_title(f"tasai path, seed {doc['seeds'][0]}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
