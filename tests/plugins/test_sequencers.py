"""Sequencers greedy / nearest / as_given and the tour improver (tasai.planning.tour)."""
from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

from tasai.errors import UsageError
from tasai.instrument import Position
from tasai.plugins import Registry, get_plugin_manager
from tasai.planning.policy import Dataset, LoopContext, Proposal, ScoredPool
from tasai.planning.tour import (held_karp, improve_tour, local_search, move_time_matrix, nearest_neighbour_order,
                                 path_cost)
from tasai.physics.window import Candidates, Cut

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from motor_doubles import HEMotors, laplace  # noqa: E402


@pytest.fixture(scope="module")
def reg():
    return Registry(get_plugin_manager(load_entrypoints=False))


def make(H, E, info, count_time=10.0, start=(0.0, 5.0), gain_fn=None, gamma=0.7, bonus=None, seed=0, inst=None,
         planned=()):
    H = np.asarray(H, float)
    E = np.asarray(E, float)
    hkl = np.stack([H, np.zeros_like(H), np.zeros_like(H)], 1)
    c = Candidates(H, E, hkl, np.ones(len(H)))
    inst = inst or HEMotors()
    ctx = LoopContext(cut=Cut(np.zeros(3), np.array([1.0, 0, 0]), (0, 1), (0, 50)), data=Dataset.empty(),
                      instrument=inst, position=Position(start[0], 0, 0, start[1]), rng=np.random.default_rng(seed),
                      candidates=c, count_time=count_time, planned=list(planned))
    pool = ScoredPool(candidates=c, info=np.asarray(info, float), count_time=np.full(len(H), count_time),
                      gamma=gamma, gain_fn=gain_fn, bonus=None if bonus is None else np.asarray(bonus, float))
    return ctx, pool


def total_move(ctx, pool, order):
    c = pool.candidates
    return float(np.sum(ctx.instrument.path_move_times(ctx.position, c.hkl[order], c.E[order])))


# ---------------------------------------------------------------------------------------------- registry


def test_registered_with_options(reg):
    for name in ("greedy", "nearest", "as_given", "mcts"):
        spec = reg.get("sequencer", name)
        assert spec.options is not None
    with pytest.raises(UsageError, match="tour_restarts"):
        reg.create("sequencer", "greedy", tour_restarts=0)
    with pytest.raises(UsageError, match="colour"):
        reg.create("sequencer", "nearest", colour=1)
    with pytest.raises(UsageError, match="order"):
        reg.create("sequencer", "as_given", order="sideways")


def test_pool_shape_errors_name_the_field(reg):
    ctx, pool = make([0.1, 0.2], [5, 6], [1.0, 1.0])
    pool.info = np.ones(3)
    with pytest.raises(ValueError, match="info"):
        reg.create("sequencer", "greedy").plan(ctx, pool, 1)


# ---------------------------------------------------------------------------------------------- greedy


def reference_greedy(ctx, pool, n, gamma):
    """Independent restatement: argmax info^gamma / (count + move) from the advancing position."""
    c = pool.candidates
    pos = (ctx.position.h, ctx.position.E)
    left = list(range(len(c)))
    out = []
    inst = ctx.instrument
    for _ in range(n):
        best, ba = None, -1.0
        for i in left:
            mv = max(abs(c.H[i] - pos[0]) / inst.v_h, abs(c.E[i] - pos[1]) / inst.v_e) + inst.overhead
            a = pool.info[i] ** gamma / (pool.count_time[i] + mv)
            if a > ba:
                best, ba = i, a
        out.append(best)
        left.remove(best)
        pos = (c.H[best], c.E[best])
    return out


def test_greedy_matches_the_information_rate_rule(reg):
    rng = np.random.default_rng(3)
    for trial in range(5):
        n = 25
        ctx, pool = make(rng.uniform(0, 0.5, n), rng.uniform(0, 30, n), rng.uniform(0.05, 2, n), count_time=20)
        got = reg.create("sequencer", "greedy", improve=False).plan(ctx, pool, 6)
        assert got == reference_greedy(ctx, pool, 6, 0.7)


def test_greedy_known_best_small_case(reg):
    # start H=0, E=5.  A: far (H=0.4, 50 s) but informative; B: near (H=0.02, 3+2 s), a little less informative.
    ctx, pool = make([0.4, 0.02], [5.0, 5.0], [1.0, 0.6], count_time=10)
    # alpha_A = 1/(10+43) = 0.0189; alpha_B = 0.6^0.7/(10+5) = 0.0narrow ~ 0.0467 -> B first, then A
    assert reg.create("sequencer", "greedy", improve=False).plan(ctx, pool, 2) == [1, 0]
    # long counts: motion hardly matters, information wins
    ctx, pool = make([0.4, 0.02], [5.0, 5.0], [1.0, 0.6], count_time=10000)
    assert reg.create("sequencer", "greedy", improve=False).plan(ctx, pool, 1) == [0]


def test_gamma_option_overrides_pool_gamma(reg):
    # A: info 4 at 40 s move; B: info 1 at 5 s move; counts 10 s.
    # gamma = 0.3: A 4^0.3/50 = 0.030 < B 1/15 = 0.067 -> B.  gamma = 2: A 16/53 = 0.30 > B 0.067 -> A.
    ctx, pool = make([0.37, 0.02], [5.0, 5.0], [4.0, 1.0], count_time=10, gamma=0.7)
    assert reg.create("sequencer", "greedy", gamma=0.3, improve=False).plan(ctx, pool, 1) == [1]
    assert reg.create("sequencer", "greedy", gamma=2.0, improve=False).plan(ctx, pool, 1) == [0]


def test_greedy_uses_gain_fn_for_diminishing_returns(reg):
    # candidates 0 and 1 carry the same information direction; 2 a different one, slightly less informative
    U = np.array([[2.0, 0.0], [2.0, 0.0], [0.0, 1.6]])
    info, g = laplace(U)
    H, E = [0.10, 0.11, 0.12], [5.0, 5.0, 5.0]
    ctx, pool = make(H, E, info, gain_fn=g, count_time=100)
    set_aware = reg.create("sequencer", "greedy", improve=False).plan(ctx, pool, 2)
    assert set_aware[0] == 0 and set_aware[1] == 2
    ctx, pool = make(H, E, info, gain_fn=g, count_time=100)
    additive = reg.create("sequencer", "greedy", improve=False, use_gain_fn=False).plan(ctx, pool, 2)
    assert additive == [0, 1]


def test_lazy_is_exact_for_laplace_gain_and_saves_calls(reg):
    rng = np.random.default_rng(5)
    U = rng.normal(size=(80, 4)) * rng.uniform(0.1, 2, (80, 1))
    info, g = laplace(U)
    H, E = rng.uniform(0, 0.5, 80), rng.uniform(0, 30, 80)
    ctx, pool = make(H, E, info, gain_fn=g, count_time=30)
    lazy = reg.create("sequencer", "greedy", improve=False, lazy=True)
    a = lazy.plan(ctx, pool, 8)
    ctx, pool = make(H, E, info, gain_fn=g, count_time=30)
    full = reg.create("sequencer", "greedy", improve=False, lazy=False)
    b = full.plan(ctx, pool, 8)
    assert a == b
    assert lazy.last_stats["gain_fn_calls"] < full.last_stats["gain_fn_calls"]


def test_improve_reorders_for_less_motion(reg):
    rng = np.random.default_rng(11)
    H, E = rng.uniform(0, 0.5, 40), rng.uniform(0, 30, 40)
    info = np.ones(40)
    ctx, pool = make(H, E, info, count_time=60)
    plain = reg.create("sequencer", "greedy", improve=False).plan(ctx, pool, 40)
    ctx2, pool2 = make(H, E, info, count_time=60)
    better = reg.create("sequencer", "greedy", improve=True).plan(ctx2, pool2, 40)
    assert sorted(plain) == sorted(better) == list(range(40))
    assert total_move(ctx, pool, better) < total_move(ctx, pool, plain) - 1.0


def test_no_duplicates_planned_and_unreachable_are_skipped(reg):
    inst = HEMotors(blocked=[(0.2, 6.0)])
    planned = [Proposal(H=0.1, E=5.0, hkl=(0.1, 0.0, 0.0))]
    info = [5.0, 1.0, 9.0, np.nan, 0.5]
    for name in ("greedy", "nearest", "as_given"):
        ctx, pool = make([0.1, 0.15, 0.2, 0.3, 0.35], [5, 5, 6, 5, 5], info, inst=inst, planned=planned)
        got = reg.create("sequencer", name).plan(ctx, pool, 5)
        assert len(got) == len(set(got))
        assert 0 not in got, name          # already planned
        assert 3 not in got, name          # NaN info
        if name != "as_given":             # as_given ignores motion by design
            assert 2 not in got, name      # unreachable
            assert sorted(got) == [1, 4]
    ctx, pool = make([0.1], [5], [1.0])
    assert reg.create("sequencer", "greedy").plan(ctx, pool, 0) == []


def test_bonus_adds_to_the_gain(reg):
    ctx, pool = make([0.1, 0.1001], [5, 5], [1.0, 1.0], bonus=[0.0, 0.5])
    assert reg.create("sequencer", "greedy", improve=False).plan(ctx, pool, 1) == [1]


# ---------------------------------------------------------------------------------------------- nearest / as_given


def test_nearest_neighbour_in_move_time(reg):
    H = [0.30, 0.05, 0.20, 0.10]
    ctx, pool = make(H, [5, 5, 5, 5], [1, 1, 1, 1])
    assert reg.create("sequencer", "nearest", top_k=4).plan(ctx, pool, 4) == [1, 3, 2, 0]


def test_nearest_top_k_keeps_the_most_informative(reg):
    H = [0.01, 0.02, 0.40, 0.41, 0.42]
    info = [0.1, 0.2, 3.0, 2.0, 1.0]
    ctx, pool = make(H, [5] * 5, info)
    # k = 2: only the two most informative (far) points, visited nearest first
    assert reg.create("sequencer", "nearest", top_k=2).plan(ctx, pool, 2) == [2, 3]
    # default k = 2n = 4 for n = 2: the near, less informative point 1 is in, 0 is not
    assert reg.create("sequencer", "nearest").plan(ctx, pool, 2) == [1, 2]


def test_as_given_orders(reg):
    ctx, pool = make([0.1, 0.2, 0.3], [5, 5, 5], [1.0, 3.0, 2.0])
    assert reg.create("sequencer", "as_given").plan(ctx, pool, 2) == [0, 1]
    assert reg.create("sequencer", "as_given", order="info").plan(ctx, pool, 3) == [1, 2, 0]


# ---------------------------------------------------------------------------------------------- tour


def _instance(rng, n, asym):
    P = rng.uniform(0, 1, (n, 2))
    D = np.abs(P[:, None, :] - P[None, :, :]).max(-1)
    if asym:
        D = D + rng.uniform(0, 0.4, (n, n))
    np.fill_diagonal(D, 0.0)
    D0 = np.abs(P - rng.uniform(0, 1, 2)).max(-1)
    return D0, D


def test_held_karp_is_exact():
    rng = np.random.default_rng(0)
    for trial in range(12):
        n = int(rng.integers(1, 8))
        D0, D = _instance(rng, n, trial % 2)
        brute = min(path_cost(D0, D, o) for o in itertools.permutations(range(n)))
        hk = held_karp(D0, D)
        assert hk.cost == pytest.approx(brute, abs=1e-12)
        assert path_cost(D0, D, hk.order) == pytest.approx(brute, abs=1e-12)


def test_improver_reaches_the_optimum_on_small_instances():
    rng = np.random.default_rng(1)
    for trial in range(30):
        n = int(rng.integers(2, 10))
        D0, D = _instance(rng, n, trial % 2)
        best = held_karp(D0, D).cost
        res = improve_tour(D0, D, rng=np.random.default_rng(trial), restarts=3, kicks=10)
        assert sorted(res.order.tolist()) == list(range(n))
        assert res.cost == pytest.approx(best, abs=1e-9), (trial, n)
        assert res.cost == pytest.approx(path_cost(D0, D, res.order), abs=1e-9)


def test_local_search_never_worsens_and_nn_is_nn():
    rng = np.random.default_rng(2)
    D0, D = _instance(rng, 30, True)
    start = rng.permutation(30)
    res = local_search(D0, D, start)
    assert res.cost <= path_cost(D0, D, start) + 1e-12
    nn = nearest_neighbour_order(D0, D)
    assert nn[0] == int(np.argmin(D0))
    assert D[nn[0], nn[1]] == pytest.approx(np.min(np.delete(D[nn[0]], nn[0])))
    # the improver starting from a given order is never worse than that order's local optimum
    assert improve_tour(D0, D, order=start, restarts=1, kicks=0).cost == pytest.approx(res.cost)


def test_tour_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        path_cost(np.zeros(3), np.zeros((2, 2)), [0, 1, 2])
    with pytest.raises(ValueError, match="finite"):
        improve_tour(np.array([1.0, np.inf]), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="permutation"):
        local_search(np.zeros(3), np.zeros((3, 3)), [0, 0, 1])
    with pytest.raises(ValueError, match="restarts"):
        improve_tour(np.zeros(3), np.zeros((3, 3)), restarts=0)


def test_move_time_matrix_uses_the_instrument():
    inst = HEMotors()
    hkl = np.array([[0.1, 0, 0], [0.3, 0, 0]])
    D0, D = move_time_matrix(inst, Position(0, 0, 0, 5), hkl, np.array([5.0, 10.0]))
    assert D0 == pytest.approx([13.0, 33.0])
    assert D[0, 1] == pytest.approx(23.0) and D[1, 0] == pytest.approx(23.0) and D[0, 0] == pytest.approx(3.0)


def test_scheduling_table2_numbers():
    """The Table 2 protocol: a sweep is the best tour, ~53.9 min and 92.8 % (benchmarks.md)."""
    from tasai.bench import scheduling as S
    p = S.Protocol()
    model, hkl, E = S.table2_set(p.table2, p.start)
    ctx, pool = S._ctx(model, hkl, E, p.start, 60.0, np.random.default_rng(0))
    reg = Registry(get_plugin_manager(load_entrypoints=False))
    order = reg.create("sequencer", "greedy", improve=True).plan(ctx, pool, len(E))
    m = S._metrics(model, hkl, E, order, p.start, 60.0)
    assert m["total_min"] == pytest.approx(53.9, abs=0.05)
    assert m["efficiency"] == pytest.approx(92.8, abs=0.05)
    sweep = S._metrics(model, hkl, E, list(range(len(E))), p.start, 60.0)
    assert m["total_min"] <= sweep["total_min"] + 1e-9   # as good as the monotone sweep


def test_vectorised_marginal_gain_is_used_and_agrees(reg):
    from tasai.bench.mcts import laplace_gain
    rng = np.random.default_rng(8)
    U = rng.normal(size=(60, 4)) * rng.uniform(0.1, 2, (60, 1))
    info, g = laplace_gain(U)
    H, E = rng.uniform(0, 0.5, 60), rng.uniform(0, 30, 60)
    # the bench's marginal agrees with gain_fn differences
    S = [3, 7, 11]
    m = g.marginal_gain(S)
    assert m[20] == pytest.approx(g(S + [20]) - g(S), rel=1e-9) and m[3] == 0.0
    ctx, pool = make(H, E, info, gain_fn=g, count_time=30)
    pool.extra["marginal_gain"] = g.marginal_gain
    vec = reg.create("sequencer", "greedy", improve=False)
    a = vec.plan(ctx, pool, 8)
    assert vec.last_stats["marginal_calls"] == 8 and vec.last_stats["gain_fn_calls"] == 0
    ctx, pool = make(H, E, info, gain_fn=g, count_time=30)
    pool.extra["marginal_gain"] = g.marginal_gain
    per = reg.create("sequencer", "greedy", improve=False, use_marginal=False)
    assert per.plan(ctx, pool, 8) == a
    assert per.last_stats["marginal_calls"] == 0 and per.last_stats["gain_fn_calls"] > 8


def test_greedy_horizon_plans_ahead_and_returns_n(reg):
    from tasai_plugins.sequencers.basic import planning_length
    rng = np.random.default_rng(2)
    U = rng.normal(size=(25, 3))
    info, g = laplace(U)
    ctx, pool = make(rng.uniform(0, 0.5, 25), rng.uniform(0, 30, 25), info, gain_fn=g)
    full = reg.create("sequencer", "greedy", horizon=6).greedy_order(ctx, pool, 6)
    seq = reg.create("sequencer", "greedy", horizon=6, improve=False)
    assert seq.plan(ctx, pool, 2) == full[:2]
    assert len(reg.create("sequencer", "greedy", horizon=6).plan(ctx, pool, 1)) == 1
    assert planning_length(ctx, 2, None) == 2 and planning_length(ctx, 2, 6) == 6
    ctx.budget_left = 4
    assert planning_length(ctx, 2, 6) == 4 and planning_length(ctx, 5, 6) == 5
