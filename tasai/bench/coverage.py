"""``tasai bench coverage``: calibration of the Laplace intervals and of the escalated MCMC posterior
(paper Supplementary S3.4).

For each seed, the refinement scenario of :mod:`tasai.bench.refinement` is run with the ``tasai`` policy
to its budget (18 points, fast Laplace loop).  At the end:

* Laplace: the nominal 90 % interval of each parameter is value ± 1.645·stderr from the final fit
  (a parameter pinned at a bound uses its one-sided curvature, see :mod:`tasai.inference.laplace`);
* MCMC: the engine's escalation stage (emcee over the free parameters inside the bounds, flat prior) is run
  on the same final data and the interval is the 5-95 % quantile range of the chain.

The planner's nuisances are those of the refinement bench (issue 29: drawn per seed from priors not centred on
the truth, amplitude and background fitted, linewidth and temperature fixed at the draws);
``--set refinement.nuisance=truth`` gives the truth's own values (the set-up before issue 29).

``covered_<p>`` = whether a seed's interval contains the true value (a yes/no metric: the summary counts it
k/n with its binomial interval, which is the coverage); ``width_<p>`` = the interval width (meV), medianed.
One row per method and seed; per-seed intervals are in ``extra``.  Run it on >= 20 seeds (``min_seeds``).
The paper's Laplace coverage: J1 0.30, J2 0.70, D 0.10 (10 seeds).
"""
from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput
from tasai.bench.refinement import PARAMS, Protocol as RefinementProtocol, Scenario, _chooser

NAME = "coverage"

PAPER = {"laplace": {"covered_J1": "3/10", "covered_J2": "7/10", "covered_D": "1/10",
                     "width_J1": 0.0171, "width_J2": 0.0277, "width_D": 0.0258}}


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    refinement: RefinementProtocol = Field(default_factory=RefinementProtocol)
    level: float = Field(default=0.90, gt=0, lt=1)
    mcmc_steps: int = Field(default=1000, ge=50)
    mcmc_walkers: int = Field(default=32, ge=4)
    min_seeds: int = Field(default=20, ge=1, description="fewer seeds are flagged in the notes (a coverage of 0.9 "
                           "needs >= 20 seeds to be told from 0.7)")


def coverage_of(intervals: list[tuple[float, float]], truth: float) -> float:
    """Fraction of intervals (lo, hi) containing ``truth``."""
    if not intervals:
        return float("nan")
    return float(np.mean([lo <= truth <= hi for lo, hi in intervals]))


def run_seed(proto: Protocol, seed: int, registry) -> dict[str, Any]:
    rp = proto.refinement
    sc = Scenario(rp, seed, 0, registry,
                  inference_overrides={"mcmc_steps": proto.mcmc_steps, "mcmc_walkers": proto.mcmc_walkers})
    choose = _chooser("tasai", sc, rp)
    for i in sc.seed_points()[: rp.budget]:
        sc.measure(i, "seed", "seed")
    while len(sc.data) < rp.budget:
        for i in choose(1):
            sc.measure(i, "physics", "tasai")
    lap = sc.state.fits["fm"]
    out: dict[str, Any] = {"seed": seed, "laplace": {}, "mcmc": {}, "at_bounds": list(lap.at_bounds)}
    for p in PARAMS:
        out["laplace"][p] = lap.interval(p, proto.level)
    if abs(proto.level - 0.90) > 1e-12:
        raise ValueError(f"level: the MCMC interval is the 5-95 % quantile range, so level must be 0.90 (got {proto.level})")
    from tasai.errors import MissingDependencyError
    try:
        sc.engine.cfg = sc.engine.cfg.model_copy(update={"mcmc": True})
        mc = sc.engine.escalate(sc.data, np.zeros(len(sc.data)), "fm")
    except MissingDependencyError as exc:
        out["mcmc_error"] = str(exc)
        return out
    for p in PARAMS:
        out["mcmc"][p] = mc.interval(p, proto.level)
    out["mcmc_acceptance"] = mc.mcmc["acceptance"] if mc.mcmc else None
    return out


def run(protocol: Protocol, seeds: list[int], progress) -> BenchOutput:
    from tasai.physics.noise import describe
    from tasai.plugins import default_registry
    from tasai.bench.refinement import _noise
    reg = default_registry()
    per_seed = []
    for s in seeds:
        progress(f"seed {s}")
        per_seed.append(run_seed(protocol, s, reg))
    truth = protocol.refinement.truth
    runs, skipped = [], {}
    for method in ("laplace", "mcmc"):
        rows = [r for r in per_seed if r.get(method)]
        if not rows:
            skipped[method] = "skipped: " + (per_seed[0].get("mcmc_error", "no intervals") if per_seed else "no seeds")
            continue
        for r in rows:                      # one row per seed: covered_<p> is a yes/no metric, counted k/n
            row: dict[str, Any] = {"policy": method, "seed": r["seed"]}
            for p in PARAMS:
                lo, hi = r[method][p]
                row[f"covered_{p}"] = bool(lo <= truth[p] <= hi)
                row[f"width_{p}"] = float(hi - lo)
            runs.append(row)
    notes = [("planner's nuisances drawn per seed from priors (refinement.nuisance = 'prior': amplitude and "
              "background fitted, linewidth and temperature fixed at the draws, never the truth's)"
              if protocol.refinement.nuisance == "prior" else "refinement.nuisance = 'truth': the planner has "
              "the truth's amplitude, background, linewidth and temperature (the set-up before issue 29)"),
             f"nominal {protocol.level:.2f} intervals at the end of the refinement run (budget "
             f"{protocol.refinement.budget}), {len(seeds)} seeds; Laplace = value ± z·stderr, MCMC = 5-95 % "
             f"chain quantiles ({protocol.mcmc_walkers} walkers x {protocol.mcmc_steps} steps, half burn-in)"]
    if len(seeds) < protocol.min_seeds:
        notes.append(f"only {len(seeds)} seeds (< {protocol.min_seeds}): binomial s.e. ~ "
                     f"{np.sqrt(0.9 * 0.1 / max(len(seeds), 1)):.2f} at 0.9")
    metrics = [f"covered_{p}" for p in PARAMS] + [f"width_{p}" for p in PARAMS]
    return BenchOutput(runs=runs, noise_model=describe(_noise(protocol.refinement)), metrics=metrics,
                       skipped=skipped, notes=notes, extra={"per_seed": per_seed}, success_key=None)


def plot(output, path: str) -> None:
    """Supplementary S3.4: every seed's nominal 90 % interval per parameter and method, the truth as a
    vertical line, and the coverage k/n in each panel title."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tasai.errors import UsageError
    extra = output.get("extra", {}) if isinstance(output, dict) else output.extra
    cfg = output.get("config", {}) if isinstance(output, dict) else {}
    per_seed = extra.get("per_seed", [])
    if not per_seed:
        raise UsageError("nothing to plot: no per-seed intervals")
    truth = (cfg.get("refinement") or {}).get("truth") or RefinementProtocol().truth
    fig, axes = plt.subplots(1, len(PARAMS), figsize=(4.2 * len(PARAMS), 0.35 * len(per_seed) + 2.4), sharey=True)
    for ax, p in zip(axes, PARAMS):
        t = float(truth[p])
        for k, method in enumerate(("laplace", "mcmc")):
            iv = [(i, r[method][p]) for i, r in enumerate(per_seed) if r.get(method) and p in r[method]]
            if not iv:
                continue
            y = np.array([i for i, _ in iv], float) + (0.15 if k else -0.15)
            lo = np.array([a for _, (a, b) in iv])
            hi = np.array([b for _, (a, b) in iv])
            hit = (lo <= t) & (t <= hi)
            ax.hlines(y, lo, hi, color=f"C{k}", lw=2.2, label=f"{method}: {int(hit.sum())}/{len(hit)} cover")
            ax.plot(lo[~hit], y[~hit], "|", color="black", ms=7)
            ax.plot(hi[~hit], y[~hit], "|", color="black", ms=7)
        ax.axvline(t, color="black", ls="--", lw=0.9)
        ax.set_xlabel(f"{p} (meV); dashed: truth {t:g}")
        ax.set_title(f"{p}: 90 % intervals", fontsize=10)
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.18), frameon=False, ncol=2)
    axes[0].set_yticks(range(len(per_seed)))
    axes[0].set_yticklabels([str(r.get("seed", i)) for i, r in enumerate(per_seed)])
    axes[0].set_ylabel("seed")
    fig.suptitle("coverage: nominal 90 % intervals at the end of the refinement run (black ticks: miss)",
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
