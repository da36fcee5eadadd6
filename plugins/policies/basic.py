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

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (boustrophedon_nodes, candidate_proposal, DiscoveryPolicy, DiscoveryPolicySpec, grid_shape,
                       hookimpl, LoopContext, maximin_fill, Proposal, snapped_sequence, taken_mask)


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
        out = [candidate_proposal(ctx, j, 1.0, "grid", self.name) for j in pick]
        if len(out) < n:
            taken[pick] = True
            out += [candidate_proposal(ctx, j, 0.0, "grid", self.name)
                    for j in maximin_fill(ctx, taken, n - len(out))]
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
        return [candidate_proposal(ctx, int(j), 0.0, "discovery", self.name) for j in pick]


@hookimpl
def tasai_discovery_policies():
    yield DiscoveryPolicySpec(name="grid", factory=GridPolicy, options=GridOptions,
                              summary="Coarse regular/checkerboard grid in boustrophedon order, then maximin fill")
    yield DiscoveryPolicySpec(name="random", factory=RandomPolicy, options=RandomOptions,
                              summary="Uniform random reachable candidates (ctx.rng), without repeats")
