"""``map_idw``: the map-aware policy of the ``mapping`` phase (see :mod:`tasai.planning.mapping`).

It scores every candidate by the expected decrease of the map error of an inverse-distance interpolation of
the raw data, with the posterior-mean fitted map of the live models standing in for the truth on an ``n_ref``
x ``n_ref`` reference grid over the window.  Measured points count with their observed values, points already
planned for this batch (``ctx.planned``) and the candidate itself with the model's prediction and the predicted
measurement variance at the run's count time (so noisy, weak regions ask for more points, bright ones for
fewer).  The pool's ``marginal_gain(S)`` re-evaluates every candidate after a set S has joined (a greedy
sequencer builds the batch with it), and ``info`` is the one-point gain, raised by the two-point lookahead
below.  The gain is a fraction of the map error (dimensionless), not nats; the sequencer still divides gain^γ
by count + move time.

The interpolation settings (``k``, ``power``, ``e_scale``, ``n_ref``) are those of the blind-benchmark scorer
by default (paper Supplementary S2.1); a facility's own map grid or metric is one option away.  With more than
``max_candidates`` candidates the pool is the nearest candidate of every reference node plus a random fill
(``ctx.rng``) up to that number.

Two-point lookahead.  The one-point gain is myopic for an interpolated map: a node of the map on the flank of a
sharp ridge sits between candidate rows, and one point beside it pulls its estimate to that point's (biased)
value - often a loss - while two points bracketing it, or a point plus the neighbour that balances its weight,
fix it.  Greedy one-point planning therefore stalls (measured on the blind benchmark's single-branch map with
the *true* map standing in for the model: a one-point greedy plan from the hybrid's first 35 points reaches an
error of 0.34 at 100 and 0.28 at 300 points and stops improving).  So each candidate ``s`` near the
``lookahead_nodes`` nodes of largest expected error contribution (its ``lookahead_near`` nearest candidates)
is also valued as the first of a pair: the mean per-point gain of ``s`` plus its best partner given ``s``,
``(g(s) + max_j g(j | s)) / 2``, when that beats its own one-point gain.  The greedy sequencer then takes
``s`` and, with the set-aware ``marginal_gain``, the partner next (in the same batch or the next one).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (hookimpl, IDWMapState, LoopContext, map_reference, noise_from_context, predict_sigma,
                       reference_sigma_e, RefinementPolicy, RefinementPolicySpec, ScoredPool, UsageError)


class MapIDWOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    k: int = Field(default=8, ge=1, le=64, description="nearest points of the interpolation")
    power: float = Field(default=2.0, gt=0, le=8, description="inverse-distance weight exponent")
    e_scale: float = Field(default=100.0, gt=0, description="metric d² = ΔH² + ΔE²/e_scale")
    n_ref: int = Field(default=30, ge=2, le=200, description="reference grid n_ref x n_ref over the window")
    gamma: float = Field(default=1.0, gt=0, le=2, description="exponent of gain^γ/(count + move)")
    live_threshold: float = Field(default=1e-3, ge=0, lt=1, description="models above this posterior form the map")
    max_candidates: int = Field(default=3000, ge=10, description="candidates scored per batch (see the module doc)")
    noise: dict | None = Field(default=None, description="a [instrument.noise] table overriding the instrument's")
    lookahead_nodes: int = Field(default=12, ge=0, le=500, description="two-point lookahead (see the module doc): "
                                 "the reference nodes of largest expected error whose near candidates are tried "
                                 "as the first of a pair; 0 = one-point gains only")
    lookahead_near: int = Field(default=4, ge=1, le=64, description="...the nearest pool candidates of each such node "
                                "tried as the first point")
    lookahead_partners: int = Field(default=32, ge=1, le=512, description="...and the nearest pool candidates of "
                                    "that node searched for its partner")


class MapIDWPolicy(RefinementPolicy):
    name = "map_idw"

    def __init__(self, **options):
        self.opt = MapIDWOptions(**options)
        self.gamma = self.opt.gamma

    def _predict(self, st, live, w, hkl, E, sig):
        return sum(wi * np.asarray(st.predict(n, hkl, E, sig), float).reshape(-1) for n, wi in zip(live, w))

    def score(self, ctx: LoopContext, candidates) -> ScoredPool:
        st = ctx.inference
        if st is None:
            raise UsageError("the map_idw policy needs ctx.inference (an InferenceState): it maps with a fitted model")
        o = self.opt
        noise = noise_from_context(ctx, o.noise, "mapping.options.noise")
        post = st.posterior
        live = [n for n in st.ranking() if post[n] > o.live_threshold] or [st.leader]
        w = np.array([post[n] for n in live], float)
        w = w / w.sum()
        # the proxy truth on the reference nodes
        Hr, Er = map_reference(ctx.cut, o.n_ref)
        hkl_r = ctx.cut.hkl(Hr)
        T = self._predict(st, live, w, hkl_r, Er, reference_sigma_e(ctx.instrument, hkl_r, Er))
        # the pool: every candidate, or the nearest one of each node plus a random fill
        c = candidates
        N = len(c)
        if N > o.max_candidates:
            from scipy.spatial import cKDTree
            sh, se = max(float(np.ptp(c.H)), 1e-12), max(float(np.ptp(c.E)), 1e-12)
            near = np.unique(cKDTree(np.c_[c.H / sh, c.E / se]).query(np.c_[Hr / sh, Er / se])[1])
            rest = np.setdiff1d(np.arange(N), near)
            fill = ctx.rng.choice(rest, size=max(0, min(len(rest), o.max_candidates - len(near))), replace=False)
            c = c.subset(np.sort(np.concatenate([near, fill])))
        t = np.full(len(c), float(ctx.count_time))
        yc = self._predict(st, live, w, c.hkl, c.E, c.sigma_e)
        vc = predict_sigma(yc, t, noise) ** 2
        # the data: measured points as observed, planned ones as predicted
        d = ctx.data
        H, E, y, v = np.asarray(d.H, float), np.asarray(d.E, float), np.asarray(d.I, float), np.zeros(len(d))
        if ctx.planned:
            ph = np.array([p.H for p in ctx.planned], float)
            pe = np.array([p.E for p in ctx.planned], float)
            phkl = np.array([p.hkl for p in ctx.planned], float)
            py = self._predict(st, live, w, phkl, pe, reference_sigma_e(ctx.instrument, phkl, pe))
            pv = predict_sigma(py, float(ctx.count_time), noise) ** 2
            H, E, y, v = np.r_[H, ph], np.r_[E, pe], np.r_[y, py], np.r_[v, pv]
        state = IDWMapState.build(Hr, Er, T, H, E, y, v, k=o.k, power=o.power, e_scale=o.e_scale)
        D = state.distances(c.H, c.E)          # reused by every marginal_gain call of this batch

        def _with(indices: Sequence[int]) -> IDWMapState:
            idx = np.asarray(list(indices), int)
            return state.extended(c.H[idx], c.E[idx], yc[idx], vc[idx]) if idx.size else state

        def gain_fn(indices: Sequence[int]) -> float:
            return float(state.error() - _with(indices).error())

        raw = state.gains(c.H, c.E, yc, vc, d2=D)
        # the nearest pool candidates of every reference node, nearest first (the lookahead's pairs)
        P = min(max(o.lookahead_partners, o.lookahead_near), len(c))
        if o.lookahead_nodes > 0:
            near = np.argpartition(D, P - 1, axis=1)[:, :P] if P < len(c) else np.tile(np.arange(len(c)), (len(Hr), 1))
            near = np.take_along_axis(near, np.argsort(np.take_along_axis(D, near, axis=1), axis=1, kind="stable"), axis=1)

        def _marginal_raw(base: IDWMapState, g: np.ndarray, new: IDWMapState, cols=None) -> np.ndarray:
            # the gain is a sum over reference nodes: only the nodes ``new`` changed need recomputing
            # (``cols``: only these candidates)
            nodes = new.changed_nodes(base)
            cols = np.arange(len(c)) if cols is None else np.asarray(cols, int)
            if nodes.size == 0:
                return g[cols].copy()
            dd = D if len(cols) == len(c) else D[:, cols]
            args = (c.H[cols], c.E[cols], yc[cols], vc[cols])
            return g[cols] - base.gains(*args, d2=dd, nodes=nodes) + new.gains(*args, d2=dd, nodes=nodes)

        def _lookahead(st: IDWMapState, g: np.ndarray, taken: Sequence[int]) -> np.ndarray:
            """One-point gains ``g`` (given state ``st``) raised to the two-point value where that is larger."""
            out = g.copy()
            if o.lookahead_nodes <= 0:
                return out
            used = np.zeros(len(c), bool)
            used[np.asarray(list(taken), int)] = True
            worst = np.argsort(-(st.node_error() * st.T), kind="stable")[: o.lookahead_nodes]
            tried = used.copy()
            for node in worst:
                partners = near[node][~used[near[node]]]
                for s in near[node, : o.lookahead_near]:
                    if tried[s]:
                        continue
                    tried[s] = True
                    cols = partners[partners != s]
                    if cols.size == 0:
                        continue
                    g2 = _marginal_raw(st, g, st.extended(c.H[[s]], c.E[[s]], yc[[s]], vc[[s]]), cols)
                    pair = 0.5 * (g[s] + float(np.max(g2)))
                    if pair > out[s]:
                        out[s] = pair
            return out

        info = np.maximum(_lookahead(state, raw, []), 0.0)

        def marginal_gain(indices: Sequence[int]) -> np.ndarray:
            if len(indices) == 0:
                return info.copy()
            new = _with(indices)
            return np.maximum(_lookahead(new, _marginal_raw(state, raw, new), indices), 0.0)

        extra = {"predicted": yc, "sigma": np.sqrt(vc), "live": list(live), "leader": st.leader,
                 "map_error": state.error(), "marginal_gain": marginal_gain}
        return ScoredPool(candidates=c, info=info, count_time=t, gamma=o.gamma, gain_fn=gain_fn, extra=extra)


def make(**options) -> MapIDWPolicy:
    return MapIDWPolicy(**options)


@hookimpl
def tasai_refinement_policies():
    yield RefinementPolicySpec(name="map_idw", factory=make, options=MapIDWOptions,
                               summary="map-aware: where raw points best reproduce the fitted map by interpolation")
