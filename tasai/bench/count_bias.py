"""``tasai bench count-bias``: the bias of a fitted level at low counts (issue 25 item 2).

Fit a constant level to ``n_points`` = 20 Poisson points at 1, 3, 10, 30 and 100 expected counts per point,
``draws`` = 200 times per level (one :class:`numpy.random.SeedSequence` child per seed, spawned into one
stream per level), and report the mean of recovered / true level.  Each fit is the real inference engine
(:class:`tasai.inference.InferenceEngine`, a candidate with only ``background`` free in [0, 10^4] and the
amplitude fixed at 0), so the rows differ only in the likelihood:

* ``neyman`` - ``inference.likelihood = "gaussian"``: weighted least squares with the *observed* sigma
  sqrt(max(n, 1)) (Neyman's χ², what tasai did before issue 25): low counts pull the level down;
* ``poisson`` - ``inference.likelihood = "auto"`` on points that carry their counts and exposure: the
  Poisson deviance (its maximum is the mean of the counts: unbiased);
* ``poisson_systematic`` - the same with ``systematic`` = 0.03 (the negative-binomial likelihood of
  :mod:`tasai.inference.likelihood`): the floor must not bring the bias back.

Metrics ``ratio_1``, ``ratio_3``, ... (the mean ratio at that level over the draws); ``success`` = the ratio at
the lowest level is within ``tolerance`` (0.03) of 1.  The issue's before figures are the paper column.
"""
from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput

NAME = "count-bias"
#: issue 25's measurement of the code before the change (Neyman's χ²): recovered / true at 1/3/10/30/100 counts
ISSUE_BEFORE = {1: 0.745, 3: 0.70, 10: 0.89, 30: 0.97, 100: 0.99}
PAPER = {"neyman": {f"ratio_{k:g}": v for k, v in ISSUE_BEFORE.items()}}
ROWS = {"neyman": ("gaussian", 0.0), "poisson": ("auto", 0.0), "poisson_systematic": ("auto", 0.03)}


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    policies: list[str] = ["neyman", "poisson", "poisson_systematic"]
    levels: list[float] = [1.0, 3.0, 10.0, 30.0, 100.0]
    n_points: int = Field(default=20, ge=2)
    draws: int = Field(default=200, ge=1)
    tolerance: float = Field(default=0.03, gt=0)
    systematic: float = Field(default=0.03, ge=0, le=1, description="the poisson_systematic row's fraction")


def _engine(likelihood: str, systematic: float, seed: int):
    from tasai.config import InferenceConfig, ObservationConfig
    from tasai.inference import CandidateModel, InferenceEngine
    from tasai.physics.observation import ObservationModel
    from tasai.plugins import default_registry
    fwd = default_registry().create("backend", "analytic", "fm_square")
    obs = ObservationModel(fwd, ObservationConfig(amplitude=0.0, background=1.0, resolution="none"))
    m = CandidateModel("level", obs, free=["background"], bounds={"background": (0.0, 1e4)},
                       fixed={"J1": 1.0, "J2": 0.0, "D": 0.0, "S": 1.0, "amplitude": 0.0})
    cfg = InferenceConfig(mcmc=False, n_starts=2, likelihood=likelihood, systematic=systematic)
    return InferenceEngine([m], cfg, np.random.default_rng(np.random.SeedSequence([seed, 7])))


def fit_levels(counts: np.ndarray, likelihood: str, systematic: float, seed: int = 0) -> np.ndarray:
    """The fitted level of each row of ``counts`` (draws, n_points), exposure 1 (one count per unit)."""
    from tasai.planning.policy import Dataset
    eng = _engine(likelihood, systematic, seed)
    n = counts.shape[1]
    out = np.empty(len(counts))
    for j, c in enumerate(counts):
        d = Dataset(H=np.zeros(n), hkl=np.tile([0.1, 0.1, 0.0], (n, 1)), E=np.full(n, 5.0), I=c.astype(float),
                    sigma=np.sqrt(np.maximum(c, 1.0)), count_time=np.ones(n), phase=["seed"] * n,
                    falsification=np.zeros(n, bool), counts=c.astype(float), exposure=np.ones(n))
        eng._fits.clear()       # every draw is a fresh data set: no warm start from the previous one
        out[j] = eng.update(d, None).fits["level"].values["background"]
    return out


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    p = protocol
    bad = [r for r in p.policies if r not in ROWS]
    if bad:
        from tasai.errors import UsageError
        raise UsageError(f"bench.count-bias.policies: unknown rows {bad}; rows are {list(ROWS)}")
    runs = []
    for s in seeds:
        streams = np.random.SeedSequence(int(s)).spawn(len(p.levels))
        draws = [np.random.default_rng(ss).poisson(lv, size=(p.draws, p.n_points)) for ss, lv in zip(streams, p.levels)]
        for row in p.policies:
            lik, sysf = ROWS[row]
            sysf = p.systematic if row == "poisson_systematic" else sysf
            rec = {"policy": row, "seed": int(s)}
            for lv, c in zip(p.levels, draws):
                rec[f"ratio_{lv:g}"] = float(np.mean(fit_levels(c, lik, sysf, int(s)) / lv))
            rec["success"] = bool(abs(rec[f"ratio_{p.levels[0]:g}"] - 1.0) <= p.tolerance)
            runs.append(rec)
            progress(f"count-bias seed {s} {row}: " + ", ".join(f"{lv:g}: {rec[f'ratio_{lv:g}']:.3f}"
                                                                for lv in p.levels))
    return BenchOutput(runs=runs, noise_model=f"poisson: counts ~ Poisson(level), {p.n_points} points per fit, "
                       f"{p.draws} fits per level per seed; exposure 1",
                       metrics=[f"ratio_{lv:g}" for lv in p.levels],
                       notes=["ratio = mean over the draws of fitted level / true level; paper column = issue 25's "
                              "measurement of the code before the change (Neyman's chi2)"])


def plot(output, path: str) -> None:
    """Fitted level / true level against counts per point, one line per likelihood (and seed), with the
    issue's target band at 1 count (>= 0.97)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    runs = output["runs"] if isinstance(output, dict) else output.runs
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for k, row in enumerate(dict.fromkeys(r["policy"] for r in runs)):
        for j, r in enumerate(x for x in runs if x["policy"] == row):
            lv = sorted(float(key[len("ratio_"):]) for key in r if key.startswith("ratio_"))
            ax.plot(lv, [r[f"ratio_{v:g}"] for v in lv], marker="os^"[k % 3], color=f"C{k}",
                    label=row if j == 0 else None)
    ax.axhline(1.0, color="black", lw=0.8)
    ax.axhspan(0.97, 1.03, color="#dddddd", lw=0, zorder=0)
    ax.set_xscale("log")
    ax.set_xlabel("true counts per point")
    ax.set_ylabel("fitted level / true level (mean of the draws)")
    ax.set_title("a constant level fitted to 20 Poisson points")
    ax.legend(frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
