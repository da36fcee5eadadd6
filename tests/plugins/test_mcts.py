"""The ``mcts`` sequencer: every setting honoured, determinism, quality against greedy and brute force."""
from __future__ import annotations

import itertools
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tasai.instrument import Position
from tasai.plugins import Registry, get_plugin_manager
from tasai.planning.policy import Dataset, LoopContext, ScoredPool
from tasai.physics.window import Candidates, Cut
from tasai_plugins.sequencers.basic import rate_of

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from motor_doubles import HEMotors, laplace  # noqa: E402


@pytest.fixture(scope="module")
def reg():
    return Registry(get_plugin_manager(load_entrypoints=False))


def make(H, E, info, count_time=2.0, gain_fn=None, seed=0, overhead=0.0):
    H = np.asarray(H, float)
    E = np.asarray(E, float)
    hkl = np.stack([H, np.zeros_like(H), np.zeros_like(H)], 1)
    c = Candidates(H, E, hkl, np.ones(len(H)))
    ctx = LoopContext(cut=Cut(np.zeros(3), np.array([1.0, 0, 0]), (0, 1), (0, 50)), data=Dataset.empty(),
                      instrument=HEMotors(overhead=overhead), position=Position(0, 0, 0, 5.0),
                      rng=np.random.default_rng(seed), candidates=c, count_time=count_time)
    pool = ScoredPool(candidates=c, info=np.asarray(info, float), count_time=np.full(len(H), count_time),
                      gamma=0.7, gain_fn=gain_fn)
    return ctx, pool


def random_case(seed, n=30, with_gain=True, count_time=5.0):
    rng = np.random.default_rng(seed)
    U = rng.normal(size=(n, 4)) * rng.uniform(0.1, 1.5, (n, 1))
    info, g = laplace(U)
    return make(rng.uniform(0, 0.5, n), rng.uniform(0, 30, n), info, count_time=count_time,
                gain_fn=g if with_gain else None, seed=seed, overhead=3.0)


def tree_nodes(root):
    out, stack = [], [root]
    while stack:
        nd = stack.pop()
        out.append(nd)
        stack.extend(nd.children)
    return out


def test_defaults_are_the_supplementary_ones(reg):
    s = reg.create("sequencer", "mcts")
    assert (s.n_simulations, s.c, s.n_candidates, s.rollout_depth, s.discount, s.max_depth) == \
        (100, 1.41, 20, 3, 0.95, None)
    with pytest.raises(Exception, match="discount_factor"):
        reg.create("sequencer", "mcts", discount_factor=0.0)
    with pytest.raises(Exception, match="select"):
        reg.create("sequencer", "mcts", select="most")


@pytest.mark.parametrize("n_sim", [0, 7, 40])
def test_n_simulations_is_the_number_of_rollouts(reg, n_sim):
    ctx, pool = random_case(0)
    s = reg.create("sequencer", "mcts", n_simulations=n_sim)
    out = s.plan(ctx, pool, 5)
    assert len(out) == 5 and len(set(out)) == 5
    assert s.last_stats["simulations"] == n_sim
    assert s.last_root.n == n_sim + 1            # + the greedy seed path
    ctx, pool = random_case(0)
    s = reg.create("sequencer", "mcts", n_simulations=n_sim, seed_greedy=False)
    s.plan(ctx, pool, 5)
    assert s.last_root.n == n_sim


def test_rollout_depth_is_honoured(reg):
    ctx, pool = random_case(1)
    s = reg.create("sequencer", "mcts", n_simulations=30, rollout_depth=0)
    s.plan(ctx, pool, 6)
    assert s.last_stats["rollout_steps"] == 0
    ctx, pool = random_case(1)
    s = reg.create("sequencer", "mcts", n_simulations=30, rollout_depth=2)
    s.plan(ctx, pool, 6)
    # every simulation of a 6-long batch ends at tree depth <= 4 here (30 sims, 20 children per node)
    assert s.last_stats["rollout_steps"] == 2 * 30


def test_n_candidates_and_max_depth_bound_the_tree(reg):
    ctx, pool = random_case(2)
    s = reg.create("sequencer", "mcts", n_simulations=200, n_candidates=4, max_depth=2, seed_greedy=False)
    out = s.plan(ctx, pool, 5)
    assert len(out) == 5
    nodes = tree_nodes(s.last_root)
    assert max(nd.depth for nd in nodes) == 2
    assert all(len(nd.children) <= 4 for nd in nodes)
    assert len(s.last_root.children) == 4
    ctx, pool = random_case(2)
    s = reg.create("sequencer", "mcts", n_simulations=200, n_candidates=4, seed_greedy=False)
    s.plan(ctx, pool, 5)
    assert max(nd.depth for nd in tree_nodes(s.last_root)) > 2   # default max_depth = batch size


def test_exploration_constant_changes_the_search(reg):
    def root_spread(c):
        ctx, pool = random_case(3)
        s = reg.create("sequencer", "mcts", n_simulations=150, exploration_constant=c)
        s.plan(ctx, pool, 5)
        v = np.array([ch.n for ch in s.last_root.children], float)
        return v.max() / v.sum()
    greedy_search, wide_search = root_spread(0.0), root_spread(20.0)
    assert greedy_search > 2 * wide_search
    assert wide_search < 0.08          # c = 20: nearly uniform over the 20 root children


def test_discount_is_used_in_backprop(reg):
    ctx, pool = random_case(4)
    a = reg.create("sequencer", "mcts", n_simulations=50, discount_factor=1.0)
    a.plan(ctx, pool, 5)
    ctx, pool = random_case(4)
    b = reg.create("sequencer", "mcts", n_simulations=50, discount_factor=0.5)
    b.plan(ctx, pool, 5)
    assert a.last_root.w != pytest.approx(b.last_root.w, rel=1e-6)
    # with discount 1 a node's value is the exact rate of a complete simulated batch: never above the best
    best = a.last_stats["best_rate"]
    assert all(nd.w / nd.n <= best + 1e-12 for nd in tree_nodes(a.last_root))
    # a one-point batch has nothing to discount
    ctx, pool = random_case(4)
    c1 = reg.create("sequencer", "mcts", n_simulations=20, discount_factor=1.0)
    c1.plan(ctx, pool, 1)
    ctx, pool = random_case(4)
    c2 = reg.create("sequencer", "mcts", n_simulations=20, discount_factor=0.3)
    c2.plan(ctx, pool, 1)
    assert c1.last_root.w == pytest.approx(c2.last_root.w)


def test_seeded_rng_is_deterministic(reg):
    outs = []
    for _ in range(2):
        ctx, pool = random_case(5)
        s = reg.create("sequencer", "mcts", n_simulations=60, select="visits")
        outs.append((s.plan(ctx, pool, 5), s.last_stats["rollout_steps"], s.last_root.w))
    assert outs[0] == outs[1]
    ctx, pool = random_case(5)
    ctx.rng = np.random.default_rng(999)
    s = reg.create("sequencer", "mcts", n_simulations=60, select="visits")
    s.plan(ctx, pool, 5)
    assert s.last_root.w != outs[0][2]


def test_select_best_returns_the_best_batch_seen_and_never_loses_to_greedy(reg):
    for seed in range(6):
        ctx, pool = random_case(seed, count_time=2.0)
        g = reg.create("sequencer", "greedy", improve=False).plan(ctx, pool, 5)
        ctx2, pool2 = random_case(seed, count_time=2.0)
        s = reg.create("sequencer", "mcts")
        m = s.plan(ctx2, pool2, 5)
        rm, rg = rate_of(ctx2, pool2, m)["rate"], rate_of(ctx, pool, g)["rate"]
        assert rm == pytest.approx(s.last_stats["best_rate"], rel=1e-9)
        assert rm >= rg - 1e-12


def test_mcts_escapes_the_greedy_trap(reg):
    """A near, weak point lures greedy away from a far cluster; the best 3-batch skips it."""
    H = [0.05, 0.50, 0.51, 0.52, 0.30, 0.25]
    E = [5.0, 5.0, 5.0, 5.0, 20.0, 28.0]
    info = [1.0, 3.0, 3.0, 3.0, 0.5, 0.5]
    ctx, pool = make(H, E, info, count_time=2.0)
    g = reg.create("sequencer", "greedy", improve=False).plan(ctx, pool, 3)
    assert g[0] == 0
    best = max(rate_of(ctx, pool, list(o))["rate"] for o in itertools.permutations(range(6), 3))
    ctx, pool = make(H, E, info, count_time=2.0)
    m = reg.create("sequencer", "mcts", n_simulations=200).plan(ctx, pool, 3)
    assert rate_of(ctx, pool, m)["rate"] == pytest.approx(best, rel=1e-12)
    assert rate_of(ctx, pool, g)["rate"] < 0.9 * best
    assert sorted(m) == [1, 2, 3]


def test_visits_selection_and_improve(reg):
    ctx, pool = random_case(6, count_time=2.0)
    s = reg.create("sequencer", "mcts", select="visits")
    out = s.plan(ctx, pool, 6)
    node, path = s.last_root, []
    while node.children:
        node = max(node.children, key=lambda ch: (ch.n, ch.w / ch.n))
        path.append(node.action)
    assert out[:len(path)] == path
    ctx, pool = random_case(6, count_time=2.0)
    plain = reg.create("sequencer", "mcts").plan(ctx, pool, 6)
    ctx2, pool2 = random_case(6, count_time=2.0)
    tour = reg.create("sequencer", "mcts", improve=True).plan(ctx2, pool2, 6)
    assert sorted(plain) == sorted(tour)
    assert rate_of(ctx2, pool2, tour)["rate"] >= rate_of(ctx, pool, plain)["rate"] - 1e-12


def test_additive_info_without_gain_fn(reg):
    ctx, pool = random_case(7, with_gain=False)
    s = reg.create("sequencer", "mcts", n_simulations=30)
    out = s.plan(ctx, pool, 4)
    assert s.last_stats["gain_fn_calls"] == 0 and len(out) == 4
    r = rate_of(ctx, pool, out)
    assert r["info"] == pytest.approx(float(np.sum(pool.info[out])))


def test_plan_time_batch5_over_20_candidates(reg):
    ctx, pool = random_case(8, n=20)
    s = reg.create("sequencer", "mcts")
    s.plan(ctx, pool, 5)
    times = []
    for k in range(5):
        ctx, pool = random_case(8 + k, n=20)
        t0 = time.perf_counter()
        s.plan(ctx, pool, 5)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 0.5      # target ~<100 ms (the benchmark reports the measured value)


def test_gamma_use_gain_fn_and_improve_top_are_honoured(reg):
    # gamma sets the one-step ranking of children: A info 4 at 40 s, B info 1 at 5 s, count 10 s
    for gamma, first in ((0.3, 1), (2.0, 0)):
        ctx, pool = make([0.37, 0.02], [5.0, 5.0], [4.0, 1.0], count_time=10.0, overhead=3.0)
        s = reg.create("sequencer", "mcts", gamma=gamma, n_simulations=1, seed_greedy=False)
        s.plan(ctx, pool, 1)
        assert s.last_root.children[0].action == first
    ctx, pool = random_case(9)
    s = reg.create("sequencer", "mcts", use_gain_fn=False, n_simulations=20)
    s.plan(ctx, pool, 4)
    assert s.last_stats["gain_fn_calls"] == 0
    counts = {}
    for top in (1, 20):
        ctx, pool = random_case(9, count_time=2.0)
        s = reg.create("sequencer", "mcts", improve=True, improve_top=top)
        s.plan(ctx, pool, 5)
        counts[top] = s.last_stats["reordered_sets"]
    assert counts[1] <= 3 < counts[20] <= 22


def test_tour_settings_reach_the_improver(reg, monkeypatch):
    import tasai.planning.sequencing as tour   # the sequencers reorder with tasai.api.tour_reorder, defined here
    seen = []
    real = tour.improve_tour

    def spy(*a, **k):
        seen.append((k["restarts"], k["kicks"]))
        return real(*a, **k)
    monkeypatch.setattr(tour, "improve_tour", spy)
    ctx, pool = random_case(10, n=30, with_gain=False)
    reg.create("sequencer", "greedy", tour_restarts=2, tour_kicks=7).plan(ctx, pool, 12)
    ctx, pool = random_case(10, n=30, with_gain=False)
    reg.create("sequencer", "mcts", improve=True, improve_top=1, tour_restarts=4, tour_kicks=1,
               n_simulations=5).plan(ctx, pool, 12)
    ctx, pool = random_case(10, n=30, with_gain=False)
    reg.create("sequencer", "nearest", improve=True, tour_restarts=5, tour_kicks=3).plan(ctx, pool, 12)
    assert seen[0] == (2, 7) and (4, 1) in seen and seen[-1] == (5, 3)


def test_mcts_benchmark_small_run_is_consistent():
    from tasai.bench import mcts as B
    p = B.Protocol(batches=[3], count_times=[2.0], n_pool=24,
                   policies={"greedy": {"sequencer": "greedy", "improve": False}, "mcts": {"sequencer": "mcts"}})
    out = B.run(p, [0, 1], lambda m: None)
    rows = {(r["policy"].split(" ")[0], r["seed"]): r for r in out.runs}
    for seed in (0, 1):
        opt = rows[("optimum", seed)]["info_rate"]
        assert rows[("greedy", seed)]["info_rate"] <= opt * (1 + 1e-12)
        assert rows[("greedy", seed)]["info_rate"] <= rows[("mcts", seed)]["info_rate"] * (1 + 1e-12) <= opt * (1 + 1e-9)
        assert rows[("optimum", seed)]["pct_of_optimum"] == pytest.approx(100.0)
        assert 0 < rows[("greedy", seed)]["motion_fraction"] < 1
    assert "optimum" in out.extra["gain_table"]


def test_horizon_and_n_informative(reg):
    """horizon: the search runs over longer sequences and the first n are returned; n_informative adds the
    most informative far-away points as children, so a long move to a rich region can be found."""
    # a cheap, poor cluster next to the start and a rich one far away (long move)
    H = np.r_[np.full(10, 0.01), np.full(10, 0.45)]
    E = np.r_[np.linspace(5, 6, 10), np.linspace(40, 41, 10)]
    U = np.r_[np.eye(10)[:, :10] * 0.3, np.eye(10) * 3.0]
    info, g = laplace(U)
    ctx, pool = make(H, E, info, count_time=2.0, gain_fn=g, overhead=1.0)
    myopic = reg.create("sequencer", "mcts", n_candidates=3, n_simulations=60)
    assert myopic.plan(ctx, pool, 1)[0] < 10          # one step: the nearby point has the better rate
    far = reg.create("sequencer", "mcts", n_candidates=3, n_simulations=60, horizon=8, n_informative=3)
    out = far.plan(ctx, pool, 1)
    assert len(out) == 1 and out[0] >= 10              # over 8 steps the trip to the rich cluster pays
    assert far.last_root is not None and max(nd.depth for nd in tree_nodes(far.last_root)) <= 8
    near_only = reg.create("sequencer", "mcts", n_candidates=3, n_simulations=60, horizon=8, n_informative=0,
                           seed_greedy=True)
    assert len(near_only.plan(ctx, pool, 2)) == 2
