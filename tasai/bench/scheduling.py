"""``tasai bench scheduling``: ordering a fixed candidate set (paper Table 2, Fig 7).

Two fixed sets, 60 s counts, start at H = 0, E = 5 meV (``start``), each order executed on the TAS model
(:class:`tasai.physics.tas.TASModel`, the planner's own instrument model):

* ``table2``: 50 points on the square-lattice FM branch (J1, J2, D) = (5.0, 0.8, 0.1), S = 1, along
  (H, H, 0) at H = linspace(0.05, 0.45, 50), E = omega(H) = 2S[2J1(1 - cos 2piH) + 2J2(1 - cos^2 2piH)] +
  D(2S - 1) (the analytic ``fm_square`` backend gives the same numbers), with the paper's simplified
  motors (v_H = 0.01 r.l.u./s, v_E = 0.5 meV/s, 3 s overhead).  An abstract FM toy: the instrument has
  ``kinematics="none"`` (no scattering triangle), as in the paper's own Table 2 script.
* ``scattered``: 60 points drawn (seeded) across the pilot's AFM window, H in [0.5, 1.7] along (H, H, 0),
  E in [0.5, 30] meV, half on the AFM branch (J1, J2, D, S) = (1.25, 0.20, 0.020, 5/2) (jittered by
  ``branch_jitter`` meV) and half uniform, keeping only points the pilot spectrometer can reach (Ef =
  14.7 meV, PG(002), a = b = 4, c = 10 Å), with the angle-space motor model (per-motor speeds, parallel
  moves, settling per moving motor).

Orders: ``random`` (a permutation from the seed's planner stream, :mod:`tasai.run.streams`), ``nearest`` (the ``nearest`` sequencer over the whole set: nearest
neighbour in move time), ``tasai`` (the configured sequencer, default ``greedy`` with ``improve=True``) and
``reference`` (:func:`tasai.planning.tour.improve_tour` with a large budget, the best-known order).  For ordering a
fixed set the information of every point is the same (``info = 1``), so the information-rate score
``info^gamma / (count + move)`` reduces to the move time and the greedy sequencer is nearest neighbour
followed by its tour post-pass.  Metrics: ``science_min``, ``move_min``, ``total_min``, ``efficiency`` (%,
science / total) and ``gap_pct`` (total above the best order found by any method for that set).  A run
(``success``, computed for every order; the goal is tasai's) succeeds when its gap <= 1 % and, on
``table2`` (the paper's Table 2, 83 % there), its efficiency >= 90 %.  On ``scattered`` even the best
tour's efficiency is fixed by the angle motor model (speeds and settling per moving motor), so only the
gap is a goal.
"""
from __future__ import annotations

import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput
from tasai.run.streams import RunStreams

NAME = "scheduling"

PAPER = {
    "table2/random": {"science_min": 50, "move_min": 38, "total_min": 88, "efficiency": 57},
    "table2/nearest": {"science_min": 50, "move_min": 22, "total_min": 72, "efficiency": 69},
    "table2/tasai": {"science_min": 50, "move_min": 10, "total_min": 60, "efficiency": 83},
}


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Table2Set(_M):
    n_points: int = Field(default=50, ge=2, le=2000)
    h_min: float = 0.05
    h_max: float = 0.45
    J1: float = 5.0
    J2: float = 0.8
    D: float = 0.1
    S: float = Field(default=1.0, gt=0)
    v_h: float = Field(default=0.01, gt=0)
    v_e: float = Field(default=0.5, gt=0)
    overhead: float = Field(default=3.0, ge=0)


class ScatteredSet(_M):
    n_points: int = Field(default=60, ge=2, le=2000)
    h_min: float = 0.5
    h_max: float = 1.7
    e_min: float = 0.5
    e_max: float = 30.0
    on_branch_fraction: float = Field(default=0.5, ge=0, le=1)
    branch_jitter: float = Field(default=0.5, ge=0, description="meV, sd of the on-branch offset")
    J1: float = 1.25
    J2: float = 0.20
    D: float = 0.020
    S: float = Field(default=2.5, gt=0)
    efixed: float = Field(default=14.7, gt=0)


class Protocol(_M):
    sets: list[str] = Field(default_factory=lambda: ["table2", "scattered"])
    count_time: float = Field(default=60.0, gt=0)
    start: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 5.0)
    table2: Table2Set = Field(default_factory=Table2Set)
    scattered: ScatteredSet = Field(default_factory=ScatteredSet)
    tasai_sequencer: str = "greedy"
    tasai_options: dict = Field(default_factory=lambda: {"improve": True})
    reference_restarts: int = Field(default=10, ge=1)
    reference_kicks: int = Field(default=150, ge=0)
    efficiency_goal: float = 90.0
    gap_goal_pct: float = 1.0


def fm_branch(H, p: Table2Set) -> np.ndarray:
    c = np.cos(2 * np.pi * np.asarray(H, float))
    return 2 * p.S * (2 * p.J1 * (1 - c) + 2 * p.J2 * (1 - c * c)) + p.D * (2 * p.S - 1)


def table2_set(p: Table2Set, start):
    """(instrument model, hkl, E) of the Table 2 set."""
    from tasai.config import InstrumentConfig, MotorConfig
    from tasai.physics.tas import TASModel
    H = np.linspace(p.h_min, p.h_max, p.n_points)
    hkl = np.stack([H, H, np.zeros_like(H)], 1)
    E = fm_branch(H, p)
    cfg = InstrumentConfig(kinematics="none", start=tuple(start),
                           motors=MotorConfig(model="simple", v_h=p.v_h, v_e=p.v_e, overhead=p.overhead))
    return TASModel(cfg, cut_direction=(1.0, 1.0, 0.0)), hkl, E


def scattered_set(p: ScatteredSet, start, rng: np.random.Generator):
    """(instrument model, hkl, E): reachable points on and off the AFM branch, drawn with ``rng``."""
    from tasai.config import InstrumentConfig, MotorConfig
    from tasai.plugins import default_registry
    from tasai.physics.tas import TASModel
    cfg = InstrumentConfig(efixed=p.efixed, start=tuple(start), motors=MotorConfig(model="angles"))
    model = TASModel(cfg, cut_direction=(1.0, 1.0, 0.0))
    afm = default_registry().create("backend", "analytic", "afm_square")
    n_on = int(round(p.on_branch_fraction * p.n_points))
    H_out, E_out = [], []
    for want, on in ((n_on, True), (p.n_points - n_on, False)):
        got = 0
        for _ in range(200):
            if got >= want:
                break
            m = 4 * (want - got) + 8
            H = rng.uniform(p.h_min, p.h_max, m)
            hkl = np.stack([H, H, np.zeros(m)], 1)
            if on:
                w = afm.modes({"J1": p.J1, "J2": p.J2, "D": p.D, "S": p.S}, hkl).energies[:, 0]
                E = w + p.branch_jitter * rng.standard_normal(m)
            else:
                E = rng.uniform(p.e_min, p.e_max, m)
            ok = model.reachable(hkl, E).ok & (E >= p.e_min) & (E <= p.e_max)
            take = np.nonzero(ok)[0][:want - got]
            H_out.append(H[take])
            E_out.append(E[take])
            got += len(take)
        if got < want:
            raise RuntimeError(f"scattered set: only {got} of {want} reachable points could be drawn")
    H = np.concatenate(H_out)
    E = np.concatenate(E_out)
    return model, np.stack([H, H, np.zeros_like(H)], 1), E


def _ctx(model, hkl, E, start, count_time, rng):
    from tasai.instrument import Position
    from tasai.planning.policy import Dataset, LoopContext, ScoredPool
    from tasai.physics.window import Candidates, Cut
    cut = Cut(np.zeros(3), np.array([1.0, 1.0, 0.0]), (float(hkl[:, 0].min()), float(hkl[:, 0].max())),
              (float(E.min()), float(E.max())))
    cands = Candidates(hkl[:, 0].copy(), E.copy(), hkl.copy(), np.zeros(len(E)))
    ctx = LoopContext(cut=cut, data=Dataset.empty(), instrument=model, position=Position(*start), rng=rng,
                      candidates=cands, count_time=count_time)
    pool = ScoredPool(candidates=cands, info=np.ones(len(E)), count_time=np.full(len(E), count_time))
    return ctx, pool


def _metrics(model, hkl, E, order, start, count_time) -> dict:
    from tasai.instrument import Position
    order = np.asarray(order, int)
    legs = model.path_move_times(Position(*start), hkl[order], E[order])
    sci = count_time * len(order)
    mv = float(np.sum(legs))
    return {"science_min": sci / 60, "move_min": mv / 60, "total_min": (sci + mv) / 60,
            "efficiency": 100 * sci / (sci + mv)}


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    from tasai.instrument import Position
    from tasai.plugins import default_registry
    from tasai.planning.tour import improve_tour, move_time_matrix
    reg = default_registry()
    unknown = [s for s in protocol.sets if s not in ("table2", "scattered")]
    if unknown:
        from tasai.errors import ConfigError
        raise ConfigError("bench.scheduling.sets", f"unknown set {unknown[0]!r}; choose from table2, scattered")
    runs = []
    t = protocol.count_time
    start = protocol.start
    for name in protocol.sets:
        for seed in seeds:
            progress(f"scheduling: {name} seed {seed}")
            streams = RunStreams(seed)   # the scattered set and each order's generator: independent streams
            if name == "table2":
                model, hkl, E = table2_set(protocol.table2, start)
            else:
                model, hkl, E = scattered_set(protocol.scattered, start, streams.scenario_rng())
            n = len(E)
            orders, ms = {}, {}
            orders["random"] = streams.planner_rng(0).permutation(n)
            ctx, pool = _ctx(model, hkl, E, start, t, streams.planner_rng(1))
            t0 = time.perf_counter()
            orders["nearest"] = reg.create("sequencer", "nearest", top_k=n).plan(ctx, pool, n)
            ms["nearest"] = 1e3 * (time.perf_counter() - t0)
            ctx, pool = _ctx(model, hkl, E, start, t, streams.planner_rng(2))
            t0 = time.perf_counter()
            orders["tasai"] = reg.create("sequencer", protocol.tasai_sequencer, **protocol.tasai_options).plan(ctx, pool, n)
            ms["tasai"] = 1e3 * (time.perf_counter() - t0)
            t0 = time.perf_counter()
            D0, D = move_time_matrix(model, Position(*start), hkl, E)
            ref = improve_tour(D0, D, rng=streams.planner_rng(3), restarts=protocol.reference_restarts,
                               kicks=protocol.reference_kicks)
            orders["reference"] = ref.order
            ms["reference"] = 1e3 * (time.perf_counter() - t0)
            rows = {}
            for pol, o in orders.items():
                if sorted(int(i) for i in o) != list(range(n)):
                    raise RuntimeError(f"scheduling: order {pol!r} is not a permutation of the {n} points")
                rows[pol] = _metrics(model, hkl, E, o, start, t)
            best = min(r["total_min"] for r in rows.values())
            for pol, r in rows.items():
                r["gap_pct"] = 100 * (r["total_min"] / best - 1)
                row = {"policy": f"{name}/{pol}", "seed": seed, "n_points": n, **r}
                if pol in ms:
                    row["plan_ms"] = ms[pol]
                ok = r["gap_pct"] <= protocol.gap_goal_pct
                if name == "table2":
                    ok = ok and r["efficiency"] >= protocol.efficiency_goal
                row["success"] = bool(ok)
                runs.append(row)
    notes = [
        "every point carries the same information (info = 1), so the information-rate order reduces to "
        "minimising motion; 'tasai' = sequencer "
        f"{protocol.tasai_sequencer!r} with {protocol.tasai_options}",
        "gap_pct: total time above the best order any method found for the same set and seed; 'reference' "
        f"= tasai.planning.tour.improve_tour(restarts={protocol.reference_restarts}, kicks={protocol.reference_kicks})",
        "table2: FM toy with kinematics='none' and the simplified (H,E) motors; scattered: pilot TAS "
        "(Ef 14.7 meV, PG(002), a=b=4, c=10 A), reachable points only, angle-space motors",
        f"success (every order, the goal is tasai's): gap <= {protocol.gap_goal_pct:g} %, and on table2 also efficiency >= "
        f"{protocol.efficiency_goal:g} % (the paper's 83 % row); on 'scattered' the best tour's efficiency is "
        "set by the angle motor model (speeds, settling), so only the gap is a goal there",
        "paper Table 2 used 50 points; the reference script reproduces none of its numbers (notes 4.4)",
    ]
    return BenchOutput(runs=runs, noise_model="none (ordering only, no counts are simulated)",
                       metrics=["science_min", "move_min", "total_min", "efficiency", "gap_pct", "plan_ms"],
                       notes=notes, success_key="success")


def plot(output: BenchOutput, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    runs = output["runs"] if isinstance(output, dict) else output.runs    # the CLI passes the result doc
    sets = list(dict.fromkeys(r["policy"].split("/")[0] for r in runs))
    fig, axes = plt.subplots(1, len(sets), figsize=(5 * len(sets), 3.6), squeeze=False)
    for ax, s in zip(axes[0], sets):
        pols = list(dict.fromkeys(r["policy"].split("/")[1] for r in runs if r["policy"].startswith(s + "/")))
        sci = [np.median([r["science_min"] for r in runs if r["policy"] == f"{s}/{p}"]) for p in pols]
        mv = [np.median([r["move_min"] for r in runs if r["policy"] == f"{s}/{p}"]) for p in pols]
        ax.bar(pols, sci, label="science")
        ax.bar(pols, mv, bottom=sci, label="move")
        ax.set_title(f"{s} (median over seeds)")
        ax.set_ylabel("minutes")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
