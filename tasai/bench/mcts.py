"""``tasai bench mcts``: MCTS against greedy batch ordering, computed (paper Fig 8, which is hard-coded).

Scenario (per seed): the square-lattice FM ``fm_square`` of the analytic backend, truth (J1, J2, D) = (5.0,
0.8, 0.1), S = 1, along (H, H, 0), observed through :class:`tasai.physics.observation.ObservationModel` (Gaussian
line of the instrument width ``sigma_e``, amplitude 1, background 0.01, Poisson at 20 counts/s per unit
intensity, notes §2.4).  The planner's state is a Laplace posterior over (J1, J2, D, amplitude,
background): a weak Gaussian prior updated with six 30 s measurements on the branch at H = 0.1, 0.2,
0.25, 0.3, 0.35, 0.4, evaluated at the truth.  The pool has ``n_pool`` candidates drawn with the seed,
half near the branch and half anywhere in the window.

Information is the real Laplace information: with ``Sigma = L L^T`` and ``u_i = L^T g_i / sigma_i`` (``g_i`` the
intensity gradient, ``sigma_i`` the predicted Poisson sigma at the count time),
``gain(S) = 1/2 log det(I + sum_{i in S} u_i u_i^T) = 1/2 log det(I_k + U_S U_S^T)`` (diminishing returns),
one-step ``info_i = 1/2 log(1 + |u_i|^2)``.  Motors: the paper's simplified model (v_H = 0.01 r.l.u./s,
v_E = 0.5 meV/s, 3 s overhead), start at H = 0, E = 5 meV.  The motion fraction is swept by the count
time (600 s: count-dominated ... 2 s: motion-dominated; ``speed_scale`` scales both motor speeds).

Policies (same pool, same start, same batch): ``greedy`` (one-step information rate, set-aware, no
reordering: the paper's baseline), ``greedy+tour`` (tasai's default greedy: plus the tour post-pass),
``mcts`` (Supplementary defaults: 100 simulations, c = 1.41, 20 candidates, rollout depth 3, discount
0.95, max depth = batch), ``mcts+tour``, ``mcts(1000)`` (1000 simulations) and, for batches up to
``exhaustive_max_batch`` (3), ``optimum``: every ordered batch of the pool valued at once (the exact best
information rate, to show how much any planner can gain over greedy).  Metric ``info_rate`` = gain(batch) / (count + move time) in
nats/s; ``gain_vs_greedy_pct`` = 100 (rate / rate_greedy - 1) on the same seed, batch and regime;
``pct_of_optimum`` = 100 rate / rate_optimum (small batches); ``motion_fraction`` = move / total time of
the batch; ``plan_ms`` the planning time.
"""
from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput
from tasai.run.streams import RunStreams

NAME = "mcts"

_PAPER_GREEDY = [0.115, 0.098, 0.082, 0.071]
_PAPER_MCTS = [0.118, 0.108, 0.098, 0.092]
#: Fig 8's hard-coded "representative data" (notes §4.5), per batch 3/5/8/12; no regime or unit given.
PAPER = {**{f"greedy b={b}": {"info_rate": v} for b, v in zip((3, 5, 8, 12), _PAPER_GREEDY)},
         **{f"mcts b={b}": {"info_rate": v} for b, v in zip((3, 5, 8, 12), _PAPER_MCTS)}}


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    batches: list[int] = Field(default_factory=lambda: [3, 5, 8, 12])
    count_times: list[float] = Field(default_factory=lambda: [600.0, 60.0, 10.0, 2.0],
                                     description="s; from count-dominated to motion-dominated")
    speed_scale: float = Field(default=1.0, gt=0, description="multiplies v_H and v_E")
    v_h: float = Field(default=0.01, gt=0)
    v_e: float = Field(default=0.5, gt=0)
    overhead: float = Field(default=3.0, ge=0)
    n_pool: int = Field(default=60, ge=4, le=5000)
    h_min: float = 0.05
    h_max: float = 0.45
    e_max: float = Field(default=42.0, gt=0)
    sigma_e: float = Field(default=1.0, gt=0, description="meV Gaussian energy resolution of the toy")
    counts_per_unit: float = Field(default=20.0, gt=0)
    truth: dict[str, float] = Field(default_factory=lambda: {"J1": 5.0, "J2": 0.8, "D": 0.1, "S": 1.0,
                                                             "amplitude": 1.0, "background": 0.01})
    prior_sigma: dict[str, float] = Field(default_factory=lambda: {"J1": 1.0, "J2": 0.5, "D": 0.2,
                                                                   "amplitude": 0.3, "background": 0.01})
    seed_h: list[float] = Field(default_factory=lambda: [0.1, 0.2, 0.25, 0.3, 0.35, 0.4])
    seed_count_time: float = Field(default=30.0, gt=0)
    policies: dict[str, dict] = Field(default_factory=lambda: {
        "greedy": {"sequencer": "greedy", "improve": False},
        "greedy+tour": {"sequencer": "greedy", "improve": True},
        "mcts": {"sequencer": "mcts"},
        "mcts+tour": {"sequencer": "mcts", "improve": True},
        "mcts(1000)": {"sequencer": "mcts", "n_simulations": 1000},
    })
    baseline: str = "greedy"
    exhaustive_max_batch: int = Field(default=3, ge=0, le=4, description="also compute the exact optimum "
                                      "(all ordered batches) for batches up to this size")


def laplace_gain(U: np.ndarray) -> tuple[np.ndarray, Callable[[Sequence[int]], float]]:
    """(one-step info (N,), gain_fn) for whitened sensitivities ``U`` (N, P): ½ log det(I + U_SᵀU_S)."""
    U = np.asarray(U, float)
    info = 0.5 * np.log1p(np.einsum("ij,ij->i", U, U))

    def gain_fn(indices: Sequence[int]) -> float:
        idx = np.asarray(list(indices), int)
        if idx.size == 0:
            return 0.0
        A = U[idx]
        K = np.eye(len(idx)) + A @ A.T
        sign, logdet = np.linalg.slogdet(K)
        return 0.5 * float(logdet)

    def marginal_gain(indices: Sequence[int]) -> np.ndarray:
        """gain(S + {j}) - gain(S) for every j (matrix determinant lemma; 0 for j already in S)."""
        idx = np.asarray(list(indices), int)
        A = U[idx]
        M = np.eye(U.shape[1]) + A.T @ A
        X = np.linalg.solve(M, U.T)
        out = 0.5 * np.log1p(np.einsum("ij,ji->i", U, X))
        out[idx] = 0.0
        return out

    gain_fn.marginal_gain = marginal_gain
    return info, gain_fn


def scenario(p: Protocol, rng: np.random.Generator):
    """(observation model, truth params, names, hkl (N,3), E (N,), posterior covariance) for one seed."""
    from tasai.config import NoiseConfig, ObservationConfig
    from tasai.physics.noise import predict_sigma
    from tasai.physics.observation import ObservationModel
    from tasai.plugins import default_registry
    fm = default_registry().create("backend", "analytic", "fm_square")
    t = dict(p.truth)
    obs = ObservationModel(fm, ObservationConfig(amplitude=t.get("amplitude", 1.0), background=t.get("background", 0.0),
                                                 lineshape="gaussian"))
    names = list(p.prior_sigma)
    phys = {k: t[k] for k in fm.param_names}
    noise = NoiseConfig(kind="poisson", counts_per_unit=p.counts_per_unit)
    # the planner's current posterior: prior + six seed measurements on the branch
    Hs = np.asarray(p.seed_h, float)
    hkl_s = np.stack([Hs, Hs, np.zeros_like(Hs)], 1)
    E_s = fm.modes(phys, hkl_s).energies[:, 0]
    sig_s = np.full(len(Hs), p.sigma_e)
    G = obs.gradient(t, hkl_s, E_s, sig_s, names=names)
    I_s = obs.intensity(t, hkl_s, E_s, sig_s)
    s = predict_sigma(I_s, p.seed_count_time, noise)
    F = (G / s[:, None]).T @ (G / s[:, None])
    prec = np.diag(1.0 / np.array([p.prior_sigma[k] for k in names]) ** 2) + F
    cov = np.linalg.inv(prec)
    # the pool
    n_on = p.n_pool // 2
    H = rng.uniform(p.h_min, p.h_max, p.n_pool)
    hkl = np.stack([H, H, np.zeros_like(H)], 1)
    w = fm.modes(phys, hkl).energies[:, 0]
    E = np.concatenate([w[:n_on] + p.sigma_e * rng.standard_normal(n_on),
                        rng.uniform(0.5, p.e_max, p.n_pool - n_on)])
    E = np.clip(E, 0.2, None)
    return obs, t, names, hkl, E, cov, noise


def pool_for(p: Protocol, obs, t, names, hkl, E, cov, noise, count_time: float):
    from tasai.physics.noise import predict_sigma
    from tasai.planning.policy import ScoredPool
    from tasai.physics.window import Candidates
    sig_e = np.full(len(E), p.sigma_e)
    G = obs.gradient(t, hkl, E, sig_e, names=names)
    I = obs.intensity(t, hkl, E, sig_e)
    s = predict_sigma(I, count_time, noise)
    L = np.linalg.cholesky(cov)
    U = (G @ L) / s[:, None]
    info, gain_fn = laplace_gain(U)
    cands = Candidates(hkl[:, 0].copy(), E.copy(), hkl.copy(), sig_e)
    return ScoredPool(candidates=cands, info=info, count_time=np.full(len(E), count_time), gamma=0.7,
                      gain_fn=gain_fn, extra={"marginal_gain": gain_fn.marginal_gain, "U": U})


def exhaustive_best(U: np.ndarray, count_time: float, D0: np.ndarray, D: np.ndarray, b: int):
    """The exact best ordered batch of size b: every ordered b-tuple, valued at once (vectorised)."""
    import itertools
    n = len(D0)
    perm = np.array(list(itertools.permutations(range(n), b)), int)
    T = b * count_time + D0[perm[:, 0]]
    for k in range(1, b):
        T = T + D[perm[:, k - 1], perm[:, k]]
    A = U[perm]
    g = 0.5 * np.linalg.slogdet(np.eye(b)[None] + A @ A.transpose(0, 2, 1))[1]
    r = g / T
    j = int(np.argmax(r))
    return [int(x) for x in perm[j]], float(r[j]), float(g[j]), float(T[j])


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    from tasai.config import InstrumentConfig, MotorConfig
    from tasai.instrument import Position
    from tasai.plugins import default_registry
    from tasai.planning.policy import Dataset, LoopContext
    from tasai.physics.noise import describe
    from tasai.physics.tas import TASModel
    from tasai.planning.tour import move_time_matrix
    from tasai.physics.window import Cut
    from tasai_plugins.sequencers.basic import rate_of
    reg = default_registry()
    p = protocol
    if p.baseline not in p.policies:
        from tasai.errors import ConfigError
        raise ConfigError("bench.mcts.baseline", f"{p.baseline!r} is not one of the policies {list(p.policies)}")
    model = TASModel(InstrumentConfig(kinematics="none", motors=MotorConfig(
        model="simple", v_h=p.v_h * p.speed_scale, v_e=p.v_e * p.speed_scale, overhead=p.overhead)),
        cut_direction=(1.0, 1.0, 0.0))
    start = Position(0.0, 0.0, 0.0, 5.0)
    cut = Cut(np.zeros(3), np.array([1.0, 1.0, 0.0]), (p.h_min, p.h_max), (0.0, p.e_max))
    runs = []
    noise_desc = None
    for seed in seeds:
        streams = RunStreams(seed)   # the scenario draws and each sequencer's generator: independent streams
        obs, t, names, hkl, E, cov, noise = scenario(p, streams.scenario_rng())
        noise_desc = describe(noise)
        for ri, ct in enumerate(p.count_times):
            pool = pool_for(p, obs, t, names, hkl, E, cov, noise, ct)
            for b in p.batches:
                progress(f"mcts: seed {seed} count {ct:g}s batch {b}")
                res = {}
                for pol, spec in p.policies.items():  # common random numbers across policies
                    opts = {k: v for k, v in spec.items() if k != "sequencer"}
                    seq = reg.create("sequencer", spec.get("sequencer", pol), **opts)
                    ctx = LoopContext(cut=cut, data=Dataset.empty(), instrument=model, position=start,
                                      rng=streams.planner_rng(ri, b), candidates=pool.candidates,
                                      count_time=ct)
                    t0 = time.perf_counter()
                    order = seq.plan(ctx, pool, b)
                    ms = 1e3 * (time.perf_counter() - t0)
                    if len(set(order)) != len(order) or len(order) != b:
                        raise RuntimeError(f"mcts bench: {pol} returned {order} for batch {b}")
                    r = rate_of(ctx, pool, order)
                    res[pol] = (r, ms)
                if b <= p.exhaustive_max_batch:
                    t0 = time.perf_counter()
                    D0, D = move_time_matrix(model, start, hkl, E)
                    o, rate, g_, T_ = exhaustive_best(pool.extra["U"], ct, D0, D, b)
                    ms = 1e3 * (time.perf_counter() - t0)
                    chk = rate_of(ctx, pool, o)
                    if abs(chk["rate"] - rate) > 1e-9 * max(rate, 1e-300):
                        raise RuntimeError("mcts bench: exhaustive optimum disagrees with the sequencer valuation")
                    res["optimum"] = (chk, ms)
                base = res[p.baseline][0]["rate"]
                opt = res["optimum"][0]["rate"] if "optimum" in res else None
                for pol, (r, ms) in res.items():
                    runs.append({"policy": f"{pol} b={b} t={ct:g}s", "seed": seed, "batch": b, "count_time": ct,
                                 "info_rate": r["rate"], "info_nats": r["info"], "total_s": r["science_s"] + r["move_s"],
                                 "motion_fraction": r["move_s"] / (r["science_s"] + r["move_s"]),
                                 "gain_vs_greedy_pct": 100 * (r["rate"] / base - 1) if base > 0 else None,
                                 "pct_of_optimum": 100 * r["rate"] / opt if opt else None,
                                 "plan_ms": ms})
    # the computed Fig 8 summary: median gain of each policy over the baseline per batch and regime
    table = {}
    pols = list(p.policies) + (["optimum"] if any(b <= p.exhaustive_max_batch for b in p.batches) else [])
    for pol in pols:
        for ct in p.count_times:
            for b in p.batches:
                rows = [r for r in runs if r["policy"] == f"{pol} b={b} t={ct:g}s"]
                if not rows:
                    continue
                table.setdefault(pol, {}).setdefault(f"t={ct:g}s", {})[f"b={b}"] = {
                    "gain_vs_greedy_pct_median": float(np.median([r["gain_vs_greedy_pct"] for r in rows])),
                    "motion_fraction_median": float(np.median([r["motion_fraction"] for r in rows])),
                    "wins": f"{sum(r['gain_vs_greedy_pct'] > 1e-9 for r in rows)}/{len(rows)}"}
    notes = ["info_rate in nats/s: Laplace information of the batch (1/2 log det(I + U_S U_S^T), posterior after "
             "six seed points) over count + move time; motion fraction set by the count time (see rows' t=)",
             "paper Fig 8 numbers are hard-coded in the paper's script (notes 4.5), without unit or regime; shown "
             "beside no row because no regime matches them"]
    for pol in pols:
        if pol == p.baseline:
            continue
        for ct in p.count_times:
            row_t = table[pol][f"t={ct:g}s"]
            cells = "  ".join(f"{bk}: {v['gain_vs_greedy_pct_median']:+.1f}% ({v['wins']})" for bk, v in row_t.items())
            mf = np.median([table[p.baseline][f"t={ct:g}s"][f"b={b}"]["motion_fraction_median"] for b in p.batches])
            notes.append(f"{pol} vs {p.baseline}, t={ct:g}s (greedy motion fraction ~{mf:.2f}): {cells}")
    return BenchOutput(runs=runs, noise_model=f"{noise_desc} (expected sigma only: plans are valued, not measured)",
                       metrics=["info_rate", "gain_vs_greedy_pct", "pct_of_optimum", "motion_fraction", "plan_ms"],
                       notes=notes,
                       extra={"gain_table": table, "paper_fig8": {"greedy": _PAPER_GREEDY, "mcts": _PAPER_MCTS}},
                       success_key=None)


def plot(output, path: str) -> None:
    """One panel per motion regime: median information-rate gain over greedy against batch size."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    extra = output["extra"] if isinstance(output, dict) else output.extra   # the CLI passes the result doc
    table = extra["gain_table"]
    regimes = list(next(iter(table.values())))
    fig, axes = plt.subplots(1, len(regimes), figsize=(3.6 * len(regimes), 3.4), sharey=True, squeeze=False)
    for ax, tkey in zip(axes[0], regimes):
        mf = None
        for pol, by_t in table.items():
            by_b = by_t.get(tkey, {})
            if not by_b:
                continue
            bs = [int(k[2:]) for k in by_b]
            ys = [v["gain_vs_greedy_pct_median"] for v in by_b.values()]
            ax.plot(bs, ys, marker="o" if len(bs) > 1 else "*", ms=6 if len(bs) > 1 else 12, label=pol)
            if pol == "greedy":
                mf = np.median([v["motion_fraction_median"] for v in by_b.values()])
        ax.axhline(0, color="k", lw=0.5)
        ax.set_title(f"count {tkey[2:]}" + (f", motion {mf:.0%}" if mf is not None else ""), fontsize=9)
        ax.set_xlabel("batch size")
    axes[0][0].set_ylabel("info-rate gain over greedy (%, median)")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
