"""Motion-aware sequencers: ``greedy`` (information rate), ``nearest`` (nearest neighbour) and ``as_given``.

All sequencers receive a :class:`tasai.planning.policy.ScoredPool` and return indices into ``pool.candidates`` in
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
(:func:`tasai.planning.tour.held_karp`) for at most 9 points, else by :func:`tasai.planning.tour.improve_tour` (2-opt + Or-opt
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

from tasai.api import (candidate_position, greedy_rate_order, hookimpl, LoopContext, move_times_from, planning_length,
                       scored_pool_arrays, ScoredPool, Sequencer, SequencerSpec, tour_reorder)

__all__ = ["GreedyOptions", "NearestOptions", "AsGivenOptions", "GreedySequencer", "NearestSequencer",
           "AsGivenSequencer", "rate_of"]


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


def rate_of(ctx: LoopContext, pool: ScoredPool, order, use_gain_fn: bool = True) -> dict[str, float]:
    """Information, science time, move time and information rate of executing ``order`` from ctx.position."""
    order = [int(i) for i in order]
    gain, ct, _ = scored_pool_arrays(ctx, pool)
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
            order = tour_reorder(ctx, pool, order, self.tour_restarts, self.tour_kicks)
        return order[:n]

    def greedy_order(self, ctx: LoopContext, pool: ScoredPool, n: int) -> list[int]:
        """The one-step greedy order (no reordering); its call counts go to ``last_stats``."""
        order, self.last_stats = greedy_rate_order(ctx, pool, n, gamma=self.gamma, use_gain_fn=self.use_gain_fn,
                                                   lazy=self.lazy, use_marginal=self.use_marginal)
        return order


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
        gain, _, usable = scored_pool_arrays(ctx, pool)
        k = max(n, self.top_k if self.top_k is not None else 2 * n)
        cand = np.nonzero(usable)[0]
        cand = cand[np.argsort(-gain[cand], kind="stable")][:k]
        keep = np.zeros(len(gain), bool)
        keep[cand] = True
        chosen: list[int] = []
        pos = ctx.position
        for _ in range(n):
            mt = move_times_from(ctx, pool, pos)
            ok = keep & np.isfinite(mt)
            if not ok.any():
                break
            m = np.where(ok, mt, np.inf)
            near = np.nonzero(m <= m.min() + 1e-12)[0]
            best = int(near[np.argmax(gain[near])])
            chosen.append(best)
            keep[best] = False
            pos = candidate_position(pool, best)
        if self.improve and len(chosen) > 2:
            chosen = tour_reorder(ctx, pool, chosen, self.tour_restarts, self.tour_kicks)
        return chosen


# ---------------------------------------------------------------------------------------------- as given


class AsGivenSequencer(Sequencer):
    name = "as_given"

    def __init__(self, order: str = "pool"):
        self.order = order

    def plan(self, ctx: LoopContext, pool: ScoredPool, n: int) -> list[int]:
        gain, _, usable = scored_pool_arrays(ctx, pool)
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
