"""Building blocks of motion-aware sequencers: a scored pool as arrays, moves, the planning length, the
shortest-path reordering of a chosen set, and the greedy information-rate order.

A sequencer (:class:`tasai.planning.policy.Sequencer`) orders the candidates of a :class:`tasai.planning.policy.ScoredPool`
for execution.  The rules these functions share: candidates already in ``ctx.planned`` (same hkl and E)
are never chosen, nor is a candidate whose gain or count time is not finite, or whose move time from the
simulated position is not finite (unreachable); move times come from ``ctx.instrument.move_time``,
vectorised over the candidates; the information of a set does not depend on its order, so reordering a
chosen set to its shortest path (:func:`tour_reorder`) only removes motor time.
"""
from __future__ import annotations

import numpy as np

from tasai.instrument import Position
from tasai.planning.policy import LoopContext, ScoredPool
from tasai.planning.tour import held_karp, improve_tour, move_time_matrix, path_cost

__all__ = ["scored_pool_arrays", "candidate_position", "move_times_from", "planning_length", "tour_reorder",
           "greedy_rate_order"]


def scored_pool_arrays(ctx: LoopContext, pool: ScoredPool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(gain, count_time, usable) as arrays over the pool, with shape checks naming the bad field.

    gain = info (+ bonus); count_time per candidate (``ctx.count_time`` when the pool has none); usable:
    finite gain and count time, and not already in ``ctx.planned`` (same hkl and E to 1e-9)."""
    c = pool.candidates
    n = len(c)
    info = np.asarray(pool.info, float).reshape(-1)
    if len(info) != n:
        raise ValueError(f"ScoredPool.info has {len(info)} entries for {n} candidates")
    gain = info.copy()
    if pool.bonus is not None:
        bonus = np.asarray(pool.bonus, float).reshape(-1)
        if len(bonus) != n:
            raise ValueError(f"ScoredPool.bonus has {len(bonus)} entries for {n} candidates")
        gain = gain + bonus
    if pool.count_time is None:
        ct = np.full(n, float(ctx.count_time))
    else:
        ct = np.asarray(pool.count_time, float).reshape(-1)
        if ct.size == 1 and n != 1:
            ct = np.full(n, float(ct[0]))
        if len(ct) != n:
            raise ValueError(f"ScoredPool.count_time has {len(ct)} entries for {n} candidates")
    usable = np.isfinite(gain) & np.isfinite(ct) & (ct >= 0)
    if ctx.planned:
        hkl = np.asarray(c.hkl, float)
        for p in ctx.planned:
            same = np.all(np.abs(hkl - np.asarray(p.hkl, float)) < 1e-9, axis=1) & (np.abs(c.E - p.E) < 1e-9)
            usable &= ~same
    return gain, ct, usable


def candidate_position(pool: ScoredPool, i: int) -> Position:
    """The instrument position (h, k, l, E) of pool candidate ``i``."""
    c = pool.candidates
    h, k, l = (float(x) for x in c.hkl[i])
    return Position(h, k, l, float(c.E[i]))


def move_times_from(ctx: LoopContext, pool: ScoredPool, pos: Position) -> np.ndarray:
    """(N,) move times (s) from ``pos`` to every pool candidate (``ctx.instrument.move_time``); inf: unreachable."""
    c = pool.candidates
    return np.asarray(ctx.instrument.move_time(pos, c.hkl, c.E), float).reshape(len(c))


def planning_length(ctx: LoopContext, n: int, horizon: int | None) -> int:
    """How many points to plan for a request of ``n``: ``n`` without a horizon, else ``max(n, min(horizon,
    budget_left))`` (``ctx.budget_left`` <= 0 means unknown: the horizon alone)."""
    n = max(0, int(n))
    if horizon is None or n == 0:
        return n
    h = int(horizon)
    if ctx.budget_left and ctx.budget_left > 0:
        h = min(h, int(ctx.budget_left))
    return max(n, h)


#: sets of at most this many points are reordered exactly (Held-Karp), larger ones by the tour improver
EXACT_MAX = 9


def tour_reorder(ctx: LoopContext, pool: ScoredPool, order: list[int], restarts: int, kicks: int) -> list[int]:
    """Reorder a chosen set to the shortest open path from ctx.position (never worse than ``order``): exactly
    (:func:`held_karp`) for at most ``EXACT_MAX`` points, else by :func:`improve_tour` (2-opt + Or-opt from
    ``order``, ``restarts`` start orders and ``kicks`` double-bridge kicks each, drawing from ``ctx.rng``)."""
    if len(order) < 2:
        return list(order)
    c = pool.candidates
    idx = np.asarray(order, int)
    D0, D = move_time_matrix(ctx.instrument, ctx.position, c.hkl[idx], c.E[idx])
    if not (np.all(np.isfinite(D0)) and np.all(np.isfinite(D))):
        return list(order)
    if len(idx) <= EXACT_MAX:
        res = held_karp(D0, D)
    else:
        res = improve_tour(D0, D, order=np.arange(len(idx)), rng=ctx.rng, restarts=restarts, kicks=kicks)
    if res.cost < path_cost(D0, D, np.arange(len(idx))) - 1e-12:
        return [int(x) for x in idx[res.order]]
    return list(order)


def greedy_rate_order(ctx: LoopContext, pool: ScoredPool, n: int, gamma: float | None = None,
                      use_gain_fn: bool = True, lazy: bool = True,
                      use_marginal: bool = True) -> tuple[list[int], dict[str, int]]:
    """The one-step greedy information-rate order of up to ``n`` pool candidates (no reordering), and its
    call counts (``gain_fn_calls``, ``move_time_calls``, ``marginal_calls``).

    Each step picks ``argmax_c gain_c^gamma / (count_time_c + move_time(pos -> c))`` from the simulated
    position, which then advances to the pick; ``gamma`` None is the pool's.  Set-aware with the pool's
    ``gain_fn`` (``use_gain_fn``): the gain is the marginal gain of the set, from the pool's vectorised
    ``extra["marginal_gain"]`` when present (``use_marginal``), else from ``gain_fn`` calls, lazily
    (``lazy``: the last marginal gain bounds the next, exact for a submodular gain)."""
    gain, ct, usable = scored_pool_arrays(ctx, pool)
    g = float(gamma if gamma is not None else pool.gamma)
    bonus = np.zeros(len(gain)) if pool.bonus is None else np.asarray(pool.bonus, float)
    set_aware = use_gain_fn and pool.gain_fn is not None
    marginal = pool.extra.get("marginal_gain") if (set_aware and use_marginal) else None
    if marginal is not None and not callable(marginal):
        raise ValueError("ScoredPool.extra['marginal_gain'] must be a callable S -> (N,) marginal gains")
    stats = {"gain_fn_calls": 0, "move_time_calls": 0, "marginal_calls": 0}
    bound = gain.copy()                    # lazy upper bounds of the marginal gain (+ bonus)
    chosen: list[int] = []
    g_cur = 0.0
    if set_aware and marginal is None:
        g_cur = float(pool.gain_fn([]))
        stats["gain_fn_calls"] += 1
    pos = ctx.position
    avail = usable.copy()
    for _ in range(max(0, int(n))):
        mt = move_times_from(ctx, pool, pos)
        stats["move_time_calls"] += 1
        ok = avail & np.isfinite(mt)
        if not ok.any():
            break
        denom = ct + mt
        if not set_aware:
            alpha = np.where(ok, np.maximum(gain, 0.0) ** g / denom, -np.inf)
            best = int(np.argmax(alpha))
        elif marginal is not None:
            marg = np.asarray(marginal(list(chosen)), float).reshape(-1)
            stats["marginal_calls"] += 1
            if len(marg) != len(gain):
                raise ValueError(f"ScoredPool.extra['marginal_gain'] returned {len(marg)} values for "
                                 f"{len(gain)} candidates")
            alpha = np.where(ok & np.isfinite(marg), np.maximum(marg + bonus, 0.0) ** g / denom, -np.inf)
            best = int(np.argmax(alpha))
            if not np.isfinite(alpha[best]):
                break
        else:
            best, best_a = -1, -np.inf
            ub = np.where(ok, np.maximum(bound, 0.0) ** g / denom, -np.inf)
            for c in np.argsort(-ub, kind="stable"):
                if not ok[c]:
                    break
                if lazy and best >= 0 and ub[c] <= best_a:
                    break
                marg = float(pool.gain_fn(chosen + [int(c)])) - g_cur
                stats["gain_fn_calls"] += 1
                val = marg + bonus[c]
                bound[c] = val
                a = max(val, 0.0) ** g / denom[c]
                if a > best_a or (a == best_a and c < best):
                    best, best_a = int(c), a
            if best < 0:
                break
            g_cur = float(pool.gain_fn(chosen + [best]))
            stats["gain_fn_calls"] += 1
        chosen.append(best)
        avail[best] = False
        pos = candidate_position(pool, best)
    return chosen, stats


