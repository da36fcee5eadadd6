"""``mcts``: Monte Carlo tree search over short measurement sequences (the paper's batch planner, §3.7).

The objective is the batch's **information rate**: ``G(S) / T(S)``, where ``G`` is the joint information of
the chosen set (``pool.gain_fn``; the sum of ``info`` when the pool has none; ``bonus`` added per point) and
``T`` the total time, science (``count_time``) plus every move from ``ctx.position`` along the sequence
(``ctx.instrument.move_time``).  A node of the tree is a partial sequence; its children are the
``n_candidates`` best next points by the one-step rate ``gain^gamma / (count + move)`` *from that node's
position* (expanded best first), followed by the ``n_informative`` (default 0) most informative remaining
points whatever their move time, where ``gain`` is the marginal gain given the node's set when the pool
provides a vectorised ``extra["marginal_gain"]`` (``use_marginal``), else ``info`` (+ ``bonus``).

One simulation (``n_simulations`` of them) is

1. **select**: from the root, descend by UCB1 ``q + c sqrt(ln N_parent / N_child)`` with ``c =
   exploration_constant`` while a node is fully expanded; ``q`` is the child's mean value min-max
   normalised over all values seen so far (information rates have arbitrary units, UCB needs ~[0, 1]);
2. **expand** the next untried child (nodes exist down to ``max_depth``, default the batch size);
3. **rollout**: ``rollout_depth`` uniformly random steps (``ctx.rng``) among the ``n_candidates`` best next
   points, then the one-step greedy default policy until the sequence has the batch size, so every
   simulation values a complete batch;
4. **backpropagate** with discount: with per-step information gains ``dG_t`` and times ``dT_t`` (count +
   move of step t) of the simulated sequence, the node at depth k receives
   ``R_k = (G_<k + sum_{t>=k} f^(t-k) dG_t) / (T_<k + sum_{t>=k} f^(t-k) dT_t)``, ``f = discount_factor``:
   its fixed prefix counts fully, steps further below it count less (they are less certain to be taken).
   With ``f = 1`` every node receives the exact batch rate.

No measurement outcome is simulated and no weights are resampled: within a batch the information of a
set is the Laplace (Gaussian) information, which does not depend on the outcomes.  With
``seed_greedy=True`` the greedy sequencer's plan is inserted as the first path (not counted in
``n_simulations``), so the search starts from, and can only improve on, the greedy batch.  The result is the
best complete batch seen (``select="best"``, by exact undiscounted rate) or the most-visited path
completed greedily (``select="visits"``).  ``improve=True`` uses that the order of a batch is free (the
set's information does not depend on it): the result, the ``improve_top`` best distinct sets seen and the
greedy seed's set are each reordered to their shortest path (tour improver, exact up to 9 points) and the
best rate wins.  With ``horizon = h`` the search runs over sequences of ``max(n, min(h, budget_left))``
points (max depth = that length unless ``max_depth`` is set) and the first ``n`` of the best are returned
(receding horizon: a move is valued by the information of the sequence it opens up, and the rest is
re-planned once the data come in).  ``last_stats`` records
simulations, random rollout steps, nodes and calls.
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (candidate_position, greedy_rate_order, hookimpl, LoopContext, move_times_from, planning_length,
                       scored_pool_arrays, ScoredPool, Sequencer, SequencerSpec, tour_reorder)

__all__ = ["MCTSOptions", "MCTSSequencer"]


class MCTSOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    n_simulations: int = Field(default=100, ge=0, le=1_000_000, description="tree simulations per plan")
    exploration_constant: float = Field(default=1.41, ge=0, description="UCB1 exploration constant c")
    n_candidates: int = Field(default=20, ge=1, le=100_000, description="children per node (best next points)")
    rollout_depth: int = Field(default=3, ge=0, le=10_000, description="random steps before the greedy completion")
    discount_factor: float = Field(default=0.95, gt=0, le=1, description="discount of deeper steps in backprop")
    max_depth: int | None = Field(default=None, ge=1, description="tree depth; None = the batch size")
    gamma: float | None = Field(default=None, gt=0, le=2, description="one-step ranking exponent; None = pool gamma")
    use_gain_fn: bool = Field(default=True, description="value sets with the pool's gain_fn when present")
    use_marginal: bool = Field(default=True, description="rank next points by the pool's vectorised "
                               "extra['marginal_gain'] (set-aware) when present, else by info")
    seed_greedy: bool = Field(default=True, description="insert the greedy plan as the first path")
    select: Literal["best", "visits"] = Field(default="best", description="best batch seen, or most-visited path")
    improve: bool = Field(default=False, description="reorder the best batches seen with the tour improver")
    improve_top: int = Field(default=5, ge=1, le=1000,
                             description="improve: how many of the best distinct sets seen (plus the greedy seed's) are reordered")
    tour_restarts: int = Field(default=3, ge=1, le=1000)
    tour_kicks: int = Field(default=20, ge=0, le=100000)
    n_informative: int = Field(default=0, ge=0, le=100_000, description="children per node also include this "
                               "many most informative next points regardless of their move time (so a long "
                               "move to an informative region is a branch of the tree); 0 = rate-ranked only")
    horizon: int | None = Field(default=None, ge=1, le=10_000, description="receding horizon: search sequences "
                                "of this many points (at most the budget left, at least n) and return the "
                                "first n of the best; None = sequences of exactly n")


class _Node:
    __slots__ = ("action", "parent", "depth", "seq", "n", "w", "children", "untried")

    def __init__(self, action: int, parent: "_Node | None", seq: tuple[int, ...]):
        self.action = action
        self.parent = parent
        self.seq = seq
        self.depth = len(seq)
        self.n = 0
        self.w = 0.0
        self.children: list[_Node] = []
        self.untried: list[int] | None = None


class MCTSSequencer(Sequencer):
    name = "mcts"

    def __init__(self, n_simulations: int = 100, exploration_constant: float = 1.41, n_candidates: int = 20,
                 rollout_depth: int = 3, discount_factor: float = 0.95, max_depth: int | None = None,
                 gamma: float | None = None, use_gain_fn: bool = True, use_marginal: bool = True,
                 seed_greedy: bool = True,
                 select: str = "best", improve: bool = False, improve_top: int = 5, tour_restarts: int = 3,
                 tour_kicks: int = 20, horizon: int | None = None, n_informative: int = 0):
        self.horizon = horizon
        self.n_informative = int(n_informative)
        self.n_simulations = int(n_simulations)
        self.c = float(exploration_constant)
        self.n_candidates = int(n_candidates)
        self.rollout_depth = int(rollout_depth)
        self.discount = float(discount_factor)
        self.max_depth = max_depth
        self.gamma = gamma
        self.use_gain_fn = use_gain_fn
        self.use_marginal = use_marginal
        self.seed_greedy = seed_greedy
        if select not in ("best", "visits"):
            raise ValueError(f"select must be 'best' or 'visits', got {select!r}")
        self.select = select
        self.improve = improve
        self.improve_top = int(improve_top)
        self.tour_restarts = tour_restarts
        self.tour_kicks = tour_kicks
        self.last_stats: dict = {}
        self.last_root: _Node | None = None

    # ------------------------------------------------------------------------------------------ plan

    def plan(self, ctx: LoopContext, pool: ScoredPool, n: int) -> list[int]:
        n = max(0, int(n))
        return self._plan(ctx, pool, planning_length(ctx, n, self.horizon))[:n]

    def _plan(self, ctx: LoopContext, pool: ScoredPool, n: int) -> list[int]:
        gain, ct, usable = scored_pool_arrays(ctx, pool)
        g = float(self.gamma if self.gamma is not None else pool.gamma)
        gpow = np.maximum(gain, 0.0) ** g
        bonus = np.zeros(len(gain)) if pool.bonus is None else np.asarray(pool.bonus, float)
        set_aware = self.use_gain_fn and pool.gain_fn is not None
        rng = ctx.rng
        K = self.n_candidates
        stats = {"simulations": 0, "rollout_steps": 0, "nodes": 1, "gain_fn_calls": 0, "move_time_calls": 0,
                 "marginal_calls": 0, "seeded": False}
        rows: dict[int, np.ndarray] = {}

        def row(i: int) -> np.ndarray:
            r = rows.get(i)
            if r is None:
                r = move_times_from(ctx, pool, ctx.position if i < 0 else candidate_position(pool, i))
                rows[i] = r
                stats["move_time_calls"] += 1
            return r

        marginal = pool.extra.get("marginal_gain") if (set_aware and self.use_marginal) else None
        marg_cache: dict[frozenset, np.ndarray] = {}

        def numerator(seq) -> np.ndarray:
            if marginal is None or not len(seq):
                return gpow
            key = frozenset(seq)
            v = marg_cache.get(key)
            if v is None:
                m = np.asarray(marginal(list(seq)), float).reshape(-1)
                v = np.maximum(np.nan_to_num(m + bonus, nan=0.0), 0.0) ** g
                marg_cache[key] = v
                stats["marginal_calls"] += 1
            return v

        def alpha(last: int, seq) -> np.ndarray:
            a = numerator(seq) / (ct + row(last))
            a = np.where(usable & np.isfinite(a), a, -np.inf)
            if len(seq):
                a[list(seq)] = -np.inf
            return a

        KI = self.n_informative

        def top(last: int, seq) -> list[int]:
            a = alpha(last, seq)
            fin = np.nonzero(np.isfinite(a))[0]
            ok = fin
            if len(ok) > K:
                ok = ok[np.argpartition(-a[ok], K - 1)[:K]]
            out = [int(i) for i in ok[np.argsort(-a[ok], kind="stable")]]
            if KI and len(fin) > len(out):
                num = numerator(seq)[fin]
                rest = fin[np.argsort(-num, kind="stable")]
                have = set(out)
                out += [int(i) for i in rest if int(i) not in have][:KI]
            return out

        L = min(n, int(usable.sum()))
        if L == 0:
            self.last_stats = stats
            return []
        depth_cap = min(L, self.max_depth if self.max_depth is not None else L)

        set_cache: dict[frozenset, float] = {}

        def set_gain(items) -> float:
            key = frozenset(items)
            v = set_cache.get(key)
            if v is None:
                v = float(pool.gain_fn(list(items))) if key else float(pool.gain_fn([]))
                stats["gain_fn_calls"] += 1
                set_cache[key] = v
            return v

        def steps(seq: list[int]):
            idx = np.asarray(seq, int)
            prev = [-1] + seq[:-1]
            legs = np.array([row(p)[c] for p, c in zip(prev, seq)])
            dT = ct[idx] + legs
            if set_aware:
                G = np.array([set_gain(seq[:t + 1]) for t in range(len(seq))]) - set_gain(())
                dG = np.diff(np.concatenate([[0.0], G])) + bonus[idx]
            else:
                dG = gain[idx]
            return dG, dT

        kk, tt = np.arange(L + 1)[:, None], np.arange(L)[None, :]
        W = np.where(tt >= kk, self.discount ** np.maximum(tt - kk, 0).astype(float), 0.0)  # (L+1, L)
        vmin, vmax = math.inf, -math.inf
        best_seq: list[int] | None = None
        best_rate = -math.inf
        seen: dict[frozenset, tuple[float, list[int]]] = {}
        seed_seq: list[int] | None = None

        def backprop(path: list[_Node], seq: list[int]):
            nonlocal vmin, vmax, best_seq, best_rate
            dG, dT = steps(seq)
            m = len(seq)
            d = len(path)                                    # path[k] has depth k (prefix length k)
            Gp = np.concatenate([[0.0], np.cumsum(dG)])[:d]
            Tp = np.concatenate([[0.0], np.cumsum(dT)])[:d]
            Wk = W[:d, :m]
            R = (Gp + Wk @ dG) / (Tp + Wk @ dT)
            for node, r in zip(path, R):
                node.n += 1
                node.w += float(r)
            vmin = min(vmin, float(R.min()))
            vmax = max(vmax, float(R.max()))
            rate = float(dG.sum() / dT.sum())
            if m == L:
                key = frozenset(seq)
                if rate > seen.get(key, (-math.inf,))[0]:
                    seen[key] = (rate, list(seq))
                if rate > best_rate:
                    best_rate, best_seq = rate, list(seq)

        def complete(seq: list[int], random_steps: int) -> list[int]:
            seq = list(seq)
            for _ in range(min(random_steps, L - len(seq))):
                acts = top(seq[-1] if seq else -1, seq)
                if not acts:
                    break
                seq.append(acts[int(rng.integers(len(acts)))])
                stats["rollout_steps"] += 1
            while len(seq) < L:
                a = alpha(seq[-1] if seq else -1, seq)
                j = int(np.argmax(a))
                if not np.isfinite(a[j]):
                    break
                seq.append(j)
            return seq

        def child(node: _Node, a: int) -> _Node:
            for ch in node.children:
                if ch.action == a:
                    return ch
            ch = _Node(a, node, node.seq + (a,))
            node.children.append(ch)
            stats["nodes"] += 1
            if node.untried is not None and a in node.untried:
                node.untried.remove(a)
            return ch

        root = _Node(-1, None, ())

        if self.seed_greedy:
            seed, _ = greedy_rate_order(ctx, pool, L, gamma=self.gamma, use_gain_fn=self.use_gain_fn,
                                        use_marginal=self.use_marginal)
            if seed:
                node, path = root, [root]
                for a in seed[:depth_cap]:
                    if node.untried is None:
                        node.untried = top(node.seq[-1] if node.seq else -1, node.seq)
                    node = child(node, a)
                    path.append(node)
                seq = complete(list(seed), 0)
                backprop(path, seq)
                seed_seq = seq
                stats["seeded"] = True

        for _ in range(self.n_simulations):
            node, path = root, [root]
            while node.depth < depth_cap:
                if node.untried is None:
                    node.untried = top(node.seq[-1] if node.seq else -1, node.seq)
                if node.untried:
                    node = child(node, node.untried[0])
                    path.append(node)
                    break
                if not node.children:
                    break
                node = self._ucb(node, vmin, vmax)
                path.append(node)
            seq = complete(list(node.seq), self.rollout_depth)
            backprop(path, seq)
            stats["simulations"] += 1

        if self.select == "best" and best_seq is not None:
            out = best_seq
        else:
            node = root
            while node.children:
                node = max(node.children, key=lambda ch: (ch.n, ch.w / max(ch.n, 1)))
            out = complete(list(node.seq), 0)
        if self.improve and len(out) > 2:
            # the order of a set is free: reorder the best sets seen (and the greedy seed's) and keep the best
            cands = [out] + [v[1] for v in sorted(seen.values(), key=lambda v: -v[0])[:self.improve_top]]
            if seed_seq is not None and len(seed_seq) == len(out):
                cands.append(seed_seq)
            done, best_r = set(), -math.inf
            for cand in cands:
                key = frozenset(cand)
                if key in done:
                    continue
                done.add(key)
                r_seq = tour_reorder(ctx, pool, cand, self.tour_restarts, self.tour_kicks)
                dG, dT = steps(r_seq)
                r = float(dG.sum() / dT.sum())
                if r > best_r:
                    best_r, out = r, r_seq
            stats["reordered_sets"] = len(done)
        stats["best_rate"] = best_rate if best_seq is not None else None
        stats["root_visits"] = root.n
        self.last_stats = stats
        self.last_root = root
        return [int(i) for i in out]

    def _ucb(self, node: _Node, vmin: float, vmax: float) -> _Node:
        span = vmax - vmin
        logn = math.log(max(node.n, 1))
        best, best_u = node.children[0], -math.inf
        for ch in node.children:
            q = (ch.w / ch.n - vmin) / span if span > 0 else 0.5
            u = q + self.c * math.sqrt(logn / ch.n)
            if u > best_u:
                best, best_u = ch, u
        return best


@hookimpl
def tasai_sequencers():
    yield SequencerSpec(name="mcts", factory=MCTSSequencer, options=MCTSOptions,
                        summary="MCTS over short sequences maximising batch information per total (count + move) time")
