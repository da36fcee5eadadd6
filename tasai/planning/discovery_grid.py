"""Choosing among the window's candidates: window-normalised distances, what is taken, snapping, grid designs.

Discovery policies pick from ``ctx.candidates`` (the reachable points of the cut, :class:`tasai.physics.window.
Candidates`), never re-propose a measured candidate or one already planned in the batch, and often start
from a coarse grid of nodes over the window.  These are the pieces they share:

* distances are measured in *window-normalised* units, ((H - h0) / (h1 - h0), (E - e0) / (e1 - e0)), so
  that one r.l.u. and one meV weigh as much as their window's extent (:func:`window_normalised`);
* :func:`taken_mask`: the candidates already measured or planned (matched in normalised units to 1e-6);
* :func:`nearest_candidates` and :func:`snapped_sequence`: points snapped to their nearest candidates;
* :func:`grid_shape` and :func:`boustrophedon_nodes`: a square regular or checkerboard grid of nodes in
  snake (boustrophedon) order, so consecutive moves are short;
* :func:`maximin_fill`: a space-filling continuation, each pick the candidate farthest from everything
  measured, planned or already picked;
* :func:`candidate_proposal`: candidate ``j`` as a :class:`tasai.planning.policy.Proposal`.

All are vectorised over the candidates (chunked where an (n, m) distance matrix would be large) and pure
functions of their arguments, so a resumed run replays the same choices.
"""
from __future__ import annotations

import math

import numpy as np

from tasai.planning.policy import LoopContext, Proposal

__all__ = ["window_normalised", "taken_mask", "nearest_candidates", "snapped_sequence", "grid_shape",
           "boustrophedon_nodes", "maximin_fill", "candidate_proposal"]

KEY_RES = 1e-6   # taken-candidate matching resolution, in window-normalised units


def _window_scale(ctx: LoopContext) -> tuple[float, float, float, float]:
    h0, h1 = ctx.cut.h_range
    e0, e1 = ctx.cut.e_range
    return float(h0), float(h1 - h0) or 1.0, float(e0), float(e1 - e0) or 1.0


def window_normalised(ctx: LoopContext, H, E) -> np.ndarray:
    """(N, 2) window-normalised coordinates of the points (H, E) of ``ctx.cut``'s window (an empty range
    counts as 1)."""
    h0, dh, e0, de = _window_scale(ctx)
    return np.column_stack([(np.asarray(H, float) - h0) / dh, (np.asarray(E, float) - e0) / de])


def _keys(ctx: LoopContext, H, E) -> np.ndarray:
    x = window_normalised(ctx, H, E)
    q = np.rint(x / KEY_RES).astype(np.int64)
    return q[:, 0] * 4_000_000_003 + q[:, 1]


def _measured_and_planned(ctx: LoopContext) -> tuple[np.ndarray, np.ndarray]:
    if not ctx.planned:
        return ctx.data.H, ctx.data.E
    return (np.concatenate([ctx.data.H, [p.H for p in ctx.planned]]),
            np.concatenate([ctx.data.E, [p.E for p in ctx.planned]]))


def taken_mask(ctx: LoopContext, extra_idx=()) -> np.ndarray:
    """Candidates already measured, already planned in this batch, or in ``extra_idx``."""
    c = ctx.candidates
    H, E = _measured_and_planned(ctx)
    mask = np.zeros(len(c), bool)
    if len(H):
        mask = np.isin(_keys(ctx, c.H, c.E), _keys(ctx, H, E))
    if len(extra_idx):
        mask[np.asarray(extra_idx, int)] = True
    return mask


def _d2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distances between the rows of a (n, 2) and b (m, 2): (n, m)."""
    return (a[:, None, 0] - b[None, :, 0]) ** 2 + (a[:, None, 1] - b[None, :, 1]) ** 2


def nearest_candidates(ctx: LoopContext, H, E) -> np.ndarray:
    """Index of the nearest candidate (normalised distance) to each point."""
    xc = window_normalised(ctx, ctx.candidates.H, ctx.candidates.E)
    xp = window_normalised(ctx, H, E)
    out = np.empty(len(xp), int)
    for i in range(0, len(xp), 256):
        out[i:i + 256] = np.argmin(_d2(xp[i:i + 256], xc), axis=1)
    return out


def snapped_sequence(ctx: LoopContext, Hn, En) -> np.ndarray:
    """Nodes snapped to their nearest candidates, duplicates dropped, order kept."""
    if len(ctx.candidates) == 0 or len(Hn) == 0:
        return np.zeros(0, int)
    idx = nearest_candidates(ctx, Hn, En)
    _, first = np.unique(idx, return_index=True)
    return idx[np.sort(first)]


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


def maximin_fill(ctx: LoopContext, taken: np.ndarray, n: int) -> list[int]:
    """Up to n candidates, each the farthest (normalised) from every measured, planned or chosen point;
    candidates where the mask ``taken`` is True are never chosen (the mask is not modified)."""
    c = ctx.candidates
    free = ~taken
    if n <= 0 or not free.any():
        return []
    xc = window_normalised(ctx, c.H, c.E)
    H, E = _measured_and_planned(ctx)
    dmin = np.full(len(c), np.inf)
    if len(H):
        xp = window_normalised(ctx, H, E)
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


def candidate_proposal(ctx: LoopContext, j: int, score: float, phase: str, policy: str) -> Proposal:
    """Candidate ``j`` of ``ctx.candidates`` as a Proposal with this score, phase and policy name."""
    c = ctx.candidates
    return Proposal(H=float(c.H[j]), E=float(c.E[j]), hkl=tuple(float(v) for v in c.hkl[j]), score=float(score),
                    phase=phase, policy=policy)
