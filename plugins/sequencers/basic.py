"""Motion-aware sequencers: ``greedy`` (information rate), ``nearest`` (nearest neighbour) and ``as_given``.

All sequencers receive a :class:`tasai.policy.ScoredPool` and return indices into ``pool.candidates`` in
execution order.  Shared rules:

* Candidates already in ``ctx.planned`` (same hkl and E) are never chosen again, nor is any candidate
  chosen twice.  Candidates whose ``info`` is not finite, or whose move time from the simulated position
  is not finite (unreachable), are skipped.
* The *gain* of a point is ``info`` (one-step expected information, nats) plus ``bonus`` when the pool
  has one.  With a ``gain_fn`` (joint information of a set) the greedy sequencer uses the *marginal*
  gain ``gain_fn(S + [c]) - gain_fn(S)`` instead of ``info`` (the bonus is still added), so points that
  carry the same information as those already chosen lose value (diminishing returns).  When the policy
  also puts a vectorised ``pool.extra["marginal_gain"](S) -> (N,)`` in the pool (the ``info_rate`` policy
  does), greedy uses it (one call per step, ``use_marginal=True``) instead of per-candidate ``gain_fn`` calls.
* Move times come from ``ctx.instrument.move_time(position, hkl, E)``, vectorised over candidates; the
  simulated position advances to each chosen point.  ``count_time`` per candidate comes from the pool
  (``ctx.count_time`` when the pool has none).

``greedy`` -- repeatedly pick ``argmax_c gain_c^gamma / (count_time_c + move_time(pos -> c))`` (the paper's
information-rate acquisition of §3.7, gamma from the pool unless the ``gamma`` option overrides it).
With ``lazy=True`` marginal gains are evaluated lazily: a candidate's last marginal gain (initially its
``info``) bounds its future marginal gains (the joint information is submodular), so candidates are
evaluated in order of that bound and the search stops once no bound can beat the best exact score.
This is exact when ``gain_fn([c]) <= info[c]`` (as for the Laplace information) and otherwise a
heuristic; ``lazy=False`` evaluates every candidate at every step.  With ``improve=True`` (default) the
chosen set is then reordered to the shortest open path from the current position: exactly
(:func:`tasai.tour.held_karp`) for at most 9 points, else by :func:`tasai.tour.improve_tour` (2-opt + Or-opt
from the greedy order, ``tour_restarts`` starts and ``tour_kicks`` kicks each): the information of a set does not depend on its
order, so the reordering only removes motor time and never lowers the batch's information rate.
With ``horizon = h`` the sequencer plans ``max(n, min(h, budget_left))`` points and returns the first ``n``
of that plan (receding horizon: the rest is re-planned after the data come in).

``nearest`` -- keep the ``top_k`` most informative candidates (gain = info + bonus; default
``top_k = 2 n``, at least ``n``), then visit ``n`` of them by nearest neighbour in move time from the
current position (ties: the more informative).  ``improve=True`` reorders the result like ``greedy``.

``as_given`` -- the first ``n`` usable candidates in the pool's order (``order="pool"``) or by
decreasing gain (``order="info"``), without regard to motion: a baseline.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import hookimpl, LoopContext, Position, ScoredPool, Sequencer, SequencerSpec

__all__ = ["GreedyOptions", "NearestOptions", "AsGivenOptions", "GreedySequencer", "NearestSequencer",
           "AsGivenSequencer", "pool_arrays", "planning_length", "rate_of", "reorder"]


class _Opts(BaseModel):
    model_config = ConfigDict(extra="forbid")


class GreedyOptions(_Opts):
    gamma: float | None = Field(default=None, gt=0, le=2,
                                description="exponent on the gain; None = the pool's gamma")
    use_gain_fn: bool = Field(default=True, description="use the pool's gain_fn for marginal (set) gains when present")
    lazy: bool = Field(default=True, description="lazy evaluation of marginal gains (submodular bound)")
    use_marginal: bool = Field(default=True, description="use the pool's vectorised extra['marginal_gain'] when present")
    improve: bool = Field(default=True, description="reorder the chosen set with the tour improver")
    tour_restarts: int = Field(default=3, ge=1, le=1000, description="tour improver: start orders")
    tour_kicks: int = Field(default=20, ge=0, le=100000, description="tour improver: double-bridge kicks per start")
    horizon: int | None = Field(default=None, ge=1, le=10_000, description="receding horizon: plan this many "
                                "points (at most the budget left, at least n) and return the first n of the "
                                "planned order; None = plan exactly n")


class NearestOptions(_Opts):
    top_k: int | None = Field(default=None, ge=1, description="candidates kept by gain before the tour; None = 2*n")
    improve: bool = Field(default=False, description="reorder the chosen points with the tour improver")
    tour_restarts: int = Field(default=3, ge=1, le=1000)
    tour_kicks: int = Field(default=20, ge=0, le=100000)


class AsGivenOptions(_Opts):
    order: Literal["pool", "info"] = Field(default="pool", description="'pool' = pool order, 'info' = by decreasing gain")


# ---------------------------------------------------------------------------------------------- helpers


def pool_arrays(ctx: LoopContext, pool: ScoredPool):
    """(gain, count_time, usable) as arrays over the pool, with shape checks naming the bad field."""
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


def position_of(pool: ScoredPool, i: int) -> Position:
    c = pool.candidates
    h, k, l = (float(x) for x in c.hkl[i])
    return Position(h, k, l, float(c.E[i]))


def moves_from(ctx: LoopContext, pool: ScoredPool, pos: Position) -> np.ndarray:
    c = pool.candidates
    return np.asarray(ctx.instrument.move_time(pos, c.hkl, c.E), float).reshape(len(c))


def rate_of(ctx: LoopContext, pool: ScoredPool, order, use_gain_fn: bool = True) -> dict[str, float]:
    """Information, science time, move time and information rate of executing ``order`` from ctx.position."""
    order = [int(i) for i in order]
    gain, ct, _ = pool_arrays(ctx, pool)
    if not order:
        return {"info": 0.0, "science_s": 0.0, "move_s": 0.0, "rate": 0.0}
    c = pool.candidates
    legs = np.asarray(ctx.instrument.path_move_times(ctx.position, c.hkl[order], c.E[order]), float)
    if pool.gain_fn is not None and use_gain_fn:
        info = float(pool.gain_fn(order))
        if pool.bonus is not None:
            info += float(np.sum(np.asarray(pool.bonus, float)[order]))
    else:
        info = float(np.sum(gain[order]))
    sci = float(np.sum(ct[order]))
    mv = float(np.sum(legs))
    return {"info": info, "science_s": sci, "move_s": mv, "rate": info / (sci + mv) if sci + mv > 0 else 0.0}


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


def reorder(ctx: LoopContext, pool: ScoredPool, order: list[int], restarts: int, kicks: int) -> list[int]:
    """Reorder a chosen set to the shortest open path from ctx.position (never worse than ``order``)."""
    from tasai.api import held_karp, improve_tour, move_time_matrix, path_cost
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


# ---------------------------------------------------------------------------------------------- greedy


class GreedySequencer(Sequencer):
    name = "greedy"

    def __init__(self, gamma: float | None = None, use_gain_fn: bool = True, lazy: bool = True,
                 use_marginal: bool = True, improve: bool = True, tour_restarts: int = 3, tour_kicks: int = 20,
                 horizon: int | None = None):
        self.gamma = gamma
        self.horizon = horizon
        self.use_gain_fn = use_gain_fn
        self.lazy = lazy
        self.use_marginal = use_marginal
        self.improve = improve
        self.tour_restarts = tour_restarts
        self.tour_kicks = tour_kicks
        self.last_stats: dict[str, int] = {}

    def plan(self, ctx: LoopContext, pool: ScoredPool, n: int) -> list[int]:
        n = max(0, int(n))
        order = self.greedy_order(ctx, pool, planning_length(ctx, n, self.horizon))
        if self.improve and len(order) > 2:
            order = reorder(ctx, pool, order, self.tour_restarts, self.tour_kicks)
        return order[:n]

    def greedy_order(self, ctx: LoopContext, pool: ScoredPool, n: int) -> list[int]:
        """The one-step greedy order (no reordering)."""
        gain, ct, usable = pool_arrays(ctx, pool)
        g = float(self.gamma if self.gamma is not None else pool.gamma)
        bonus = np.zeros(len(gain)) if pool.bonus is None else np.asarray(pool.bonus, float)
        set_aware = self.use_gain_fn and pool.gain_fn is not None
        marginal = pool.extra.get("marginal_gain") if (set_aware and self.use_marginal) else None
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
            mt = moves_from(ctx, pool, pos)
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
                    if self.lazy and best >= 0 and ub[c] <= best_a:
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
            pos = position_of(pool, best)
        self.last_stats = stats
        return chosen


# ---------------------------------------------------------------------------------------------- nearest


class NearestSequencer(Sequencer):
    name = "nearest"

    def __init__(self, top_k: int | None = None, improve: bool = False, tour_restarts: int = 3, tour_kicks: int = 20):
        self.top_k = top_k
        self.improve = improve
        self.tour_restarts = tour_restarts
        self.tour_kicks = tour_kicks

    def plan(self, ctx: LoopContext, pool: ScoredPool, n: int) -> list[int]:
        n = max(0, int(n))
        gain, _, usable = pool_arrays(ctx, pool)
        k = max(n, self.top_k if self.top_k is not None else 2 * n)
        cand = np.nonzero(usable)[0]
        cand = cand[np.argsort(-gain[cand], kind="stable")][:k]
        keep = np.zeros(len(gain), bool)
        keep[cand] = True
        chosen: list[int] = []
        pos = ctx.position
        for _ in range(n):
            mt = moves_from(ctx, pool, pos)
            ok = keep & np.isfinite(mt)
            if not ok.any():
                break
            m = np.where(ok, mt, np.inf)
            near = np.nonzero(m <= m.min() + 1e-12)[0]
            best = int(near[np.argmax(gain[near])])
            chosen.append(best)
            keep[best] = False
            pos = position_of(pool, best)
        if self.improve and len(chosen) > 2:
            chosen = reorder(ctx, pool, chosen, self.tour_restarts, self.tour_kicks)
        return chosen


# ---------------------------------------------------------------------------------------------- as given


class AsGivenSequencer(Sequencer):
    name = "as_given"

    def __init__(self, order: str = "pool"):
        self.order = order

    def plan(self, ctx: LoopContext, pool: ScoredPool, n: int) -> list[int]:
        gain, _, usable = pool_arrays(ctx, pool)
        idx = np.nonzero(usable)[0]
        if self.order == "info":
            idx = idx[np.argsort(-gain[idx], kind="stable")]
        return [int(i) for i in idx[:max(0, int(n))]]


@hookimpl
def tasai_sequencers():
    yield SequencerSpec(name="greedy", factory=GreedySequencer, options=GreedyOptions,
                        summary="One-step information rate gain^gamma/(count+move), set-aware via gain_fn, "
                                "then tour-improved order")
    yield SequencerSpec(name="nearest", factory=NearestSequencer, options=NearestOptions,
                        summary="Nearest neighbour in move time among the top-k most informative candidates")
    yield SequencerSpec(name="as_given", factory=AsGivenSequencer, options=AsGivenOptions,
                        summary="Keep the pool's (or the information) order, ignoring motion")
