"""Model-agnostic baseline discovery policies: ``grid`` and ``random``.

Both choose only from ``ctx.candidates`` (reachable points with cached resolution), never re-propose a
measured candidate or one already planned in this batch, and are pure functions of the data, the
candidates and ``ctx.rng`` (so a resumed run replays the same choices).

* ``grid``: a coarse regular (or checkerboard) grid of nodes over the window, each snapped to the nearest
  reachable candidate in window-normalised units, visited in boustrophedon order (rows of constant E,
  alternating the H direction, so consecutive moves are short).  Once every node is measured the policy
  continues by *maximin fill*: the candidate farthest (normalised distance) from everything measured or
  planned, i.e. a progressively refined space-filling design.
* ``random``: uniform without replacement over the untaken candidates, with ``ctx.rng``.
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import DiscoveryPolicy, DiscoveryPolicySpec, hookimpl, LoopContext, Proposal

KEY_RES = 1e-6   # taken-candidate matching resolution, in window-normalised units


# ------------------------------------------------------------------------------------------ helpers
def window_scale(ctx: LoopContext) -> tuple[float, float, float, float]:
    h0, h1 = ctx.cut.h_range
    e0, e1 = ctx.cut.e_range
    return float(h0), float(h1 - h0) or 1.0, float(e0), float(e1 - e0) or 1.0


def normalised(ctx: LoopContext, H, E) -> np.ndarray:
    h0, dh, e0, de = window_scale(ctx)
    return np.column_stack([(np.asarray(H, float) - h0) / dh, (np.asarray(E, float) - e0) / de])


def _keys(ctx: LoopContext, H, E) -> np.ndarray:
    x = normalised(ctx, H, E)
    q = np.rint(x / KEY_RES).astype(np.int64)
    return q[:, 0] * 4_000_000_003 + q[:, 1]


def taken_mask(ctx: LoopContext, extra_idx=()) -> np.ndarray:
    """Candidates already measured, already planned in this batch, or in ``extra_idx``."""
    c = ctx.candidates
    H = np.concatenate([ctx.data.H, [p.H for p in ctx.planned]]) if ctx.planned else ctx.data.H
    E = np.concatenate([ctx.data.E, [p.E for p in ctx.planned]]) if ctx.planned else ctx.data.E
    mask = np.zeros(len(c), bool)
    if len(H):
        mask = np.isin(_keys(ctx, c.H, c.E), _keys(ctx, H, E))
    if len(extra_idx):
        mask[np.asarray(extra_idx, int)] = True
    return mask


def nearest_candidates(ctx: LoopContext, H, E) -> np.ndarray:
    """Index of the nearest candidate (normalised distance) to each point."""
    xc = normalised(ctx, ctx.candidates.H, ctx.candidates.E)
    xp = normalised(ctx, H, E)
    out = np.empty(len(xp), int)
    for i in range(0, len(xp), 256):
        out[i:i + 256] = np.argmin(_d2(xp[i:i + 256], xc), axis=1)
    return out


def _d2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distances between the rows of a (n, 2) and b (m, 2): (n, m)."""
    return (a[:, None, 0] - b[None, :, 0]) ** 2 + (a[:, None, 1] - b[None, :, 1]) ** 2


def boustrophedon_nodes(h_range, e_range, n_h: int, n_e: int, checkerboard: bool, order: str = "e_rows"):
    """Grid nodes (H, E) in snake order.  ``e_rows``: rows of constant E, H direction alternating;
    ``h_columns``: columns of constant H, E direction alternating.  A checkerboard keeps i + j even."""
    Hs = np.linspace(h_range[0], h_range[1], n_h) if n_h > 1 else np.array([0.5 * (h_range[0] + h_range[1])])
    Es = np.linspace(e_range[0], e_range[1], n_e) if n_e > 1 else np.array([0.5 * (e_range[0] + e_range[1])])
    pts = []
    if order == "e_rows":
        for j in range(n_e):
            ii = range(n_h) if j % 2 == 0 else range(n_h - 1, -1, -1)
            pts += [(Hs[i], Es[j]) for i in ii if not checkerboard or (i + j) % 2 == 0]
    else:
        for i in range(n_h):
            jj = range(n_e) if i % 2 == 0 else range(n_e - 1, -1, -1)
            pts += [(Hs[i], Es[j]) for j in jj if not checkerboard or (i + j) % 2 == 0]
    a = np.asarray(pts, float).reshape(-1, 2)
    return a[:, 0], a[:, 1]


def grid_shape(n_points: int, checkerboard: bool) -> tuple[int, int]:
    """Square node counts: regular n x n with n = round(sqrt(N)) (>= 1); checkerboard: the smallest odd n
    with ceil(n^2 / 2) >= N (the list is then truncated to N)."""
    if checkerboard:
        n = 1
        while (n * n + 1) // 2 < n_points:
            n += 2
        return n, n
    n = max(1, int(round(math.sqrt(n_points))))
    return n, n


def snapped_sequence(ctx: LoopContext, Hn, En) -> np.ndarray:
    """Nodes snapped to their nearest candidates, duplicates dropped, order kept."""
    if len(ctx.candidates) == 0 or len(Hn) == 0:
        return np.zeros(0, int)
    idx = nearest_candidates(ctx, Hn, En)
    _, first = np.unique(idx, return_index=True)
    return idx[np.sort(first)]


def maximin_fill(ctx: LoopContext, taken: np.ndarray, n: int) -> list[int]:
    """Up to n candidates, each the farthest (normalised) from every measured, planned or chosen point."""
    c = ctx.candidates
    free = ~taken
    if n <= 0 or not free.any():
        return []
    xc = normalised(ctx, c.H, c.E)
    H = np.concatenate([ctx.data.H, [p.H for p in ctx.planned]]) if ctx.planned else ctx.data.H
    E = np.concatenate([ctx.data.E, [p.E for p in ctx.planned]]) if ctx.planned else ctx.data.E
    dmin = np.full(len(c), np.inf)
    if len(H):
        xp = normalised(ctx, H, E)
        for i in range(0, len(xp), 64):
            dmin = np.minimum(dmin, _d2(xc, xp[i:i + 64]).min(axis=1))
    out = []
    for _ in range(n):
        score = np.where(free, dmin, -1.0)
        j = int(np.argmax(score))
        if score[j] < 0:
            break
        out.append(j)
        free[j] = False
        dmin = np.minimum(dmin, (xc[:, 0] - xc[j, 0]) ** 2 + (xc[:, 1] - xc[j, 1]) ** 2)
    return out


def proposal(ctx: LoopContext, j: int, score: float, phase: str, policy: str) -> Proposal:
    c = ctx.candidates
    return Proposal(H=float(c.H[j]), E=float(c.E[j]), hkl=tuple(float(v) for v in c.hkl[j]), score=float(score),
                    phase=phase, policy=policy)


# ------------------------------------------------------------------------------------------ grid
class GridOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    n_points: int = Field(default=100, ge=1, le=100000, description="target number of grid nodes (square grid)")
    n_h: int | None = Field(default=None, ge=1, le=5000, description="nodes along H (overrides n_points)")
    n_e: int | None = Field(default=None, ge=1, le=5000, description="nodes along E (overrides n_points)")
    pattern: Literal["regular", "checkerboard"] = "regular"
    order: Literal["e_rows", "h_columns"] = Field(
        default="e_rows", description="snake order: rows of constant E (H alternating) or columns of constant H")


class GridPolicy(DiscoveryPolicy):
    name = "grid"

    def __init__(self, **options):
        self.opt = GridOptions(**options)
        self._seq_key = None
        self._seq = np.zeros(0, int)

    def sequence(self, ctx: LoopContext) -> np.ndarray:
        c = ctx.candidates
        key = (len(c), float(c.H.sum()) if len(c) else 0.0, float(c.E.sum()) if len(c) else 0.0,
               tuple(ctx.cut.h_range), tuple(ctx.cut.e_range))
        if key != self._seq_key:
            cb = self.opt.pattern == "checkerboard"
            if self.opt.n_h or self.opt.n_e:
                n_h = self.opt.n_h or 1
                n_e = self.opt.n_e or 1
                Hn, En = boustrophedon_nodes(ctx.cut.h_range, ctx.cut.e_range, n_h, n_e, cb, self.opt.order)
            else:
                n_h, n_e = grid_shape(self.opt.n_points, cb)
                Hn, En = boustrophedon_nodes(ctx.cut.h_range, ctx.cut.e_range, n_h, n_e, cb, self.opt.order)
                if cb:
                    Hn, En = Hn[:self.opt.n_points], En[:self.opt.n_points]
            self._seq = snapped_sequence(ctx, Hn, En)
            self._seq_key = key
        return self._seq

    def suggest(self, ctx: LoopContext, n: int) -> list[Proposal]:
        if n <= 0 or len(ctx.candidates) == 0:
            return []
        taken = taken_mask(ctx)
        seq = self.sequence(ctx)
        pick = [int(j) for j in seq[~taken[seq]][:n]] if len(seq) else []
        out = [proposal(ctx, j, 1.0, "grid", self.name) for j in pick]
        if len(out) < n:
            taken[pick] = True
            out += [proposal(ctx, j, 0.0, "grid", self.name) for j in maximin_fill(ctx, taken, n - len(out))]
        return out


# ------------------------------------------------------------------------------------------ random
class RandomOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RandomPolicy(DiscoveryPolicy):
    name = "random"

    def __init__(self, **options):
        RandomOptions(**options)

    def suggest(self, ctx: LoopContext, n: int) -> list[Proposal]:
        free = np.flatnonzero(~taken_mask(ctx))
        if n <= 0 or len(free) == 0:
            return []
        pick = ctx.rng.choice(free, size=min(n, len(free)), replace=False)
        return [proposal(ctx, int(j), 0.0, "discovery", self.name) for j in pick]


@hookimpl
def tasai_discovery_policies():
    yield DiscoveryPolicySpec(name="grid", factory=GridPolicy, options=GridOptions,
                              summary="Coarse regular/checkerboard grid in boustrophedon order, then maximin fill")
    yield DiscoveryPolicySpec(name="random", factory=RandomPolicy, options=RandomOptions,
                              summary="Uniform random reachable candidates (ctx.rng), without repeats")
