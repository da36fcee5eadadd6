"""Open-path tour improvement for ordering a fixed set of measurements.

The problem: visit every one of ``N`` points once, starting from a fixed position (the spectrometer's
current one) and ending anywhere, minimising the total move time.  Move times may be asymmetric
(``D[i, j] != D[j, i]``; e.g. backlash or an angle model with direction-dependent cost).

Internally the path is closed with two virtual nodes: node ``0`` is the start (``C[0, j] = D0[j]``) and
node ``N + 1`` a free end (``C[i, N + 1] = 0``), so every move is a change of *interior* edges of a path
with fixed end points.  Two neighbourhoods are searched, each evaluated for all positions at once with
numpy (best improvement per step):

* **2-opt**: reverse the segment ``p[i..j]``.  Because moves may be asymmetric, the reversed interior
  edges are re-costed with prefix sums of the forward and backward leg costs along the current order.
* **Or-opt**: move a segment of 1..``or_max`` consecutive points to any other gap, optionally reversed.

The local search runs to a local optimum; :func:`improve_tour` then perturbs it with random
double-bridge kicks (segment exchange, orientation-preserving, safe for asymmetric costs) and keeps a
kick only when it leads to a better local optimum (iterated local search), over several restarts from
the nearest-neighbour order, the given order and random orders.  :func:`held_karp` gives the exact
optimum for small sets (used to check the improver).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["TourResult", "path_cost", "nearest_neighbour_order", "local_search", "improve_tour",
           "held_karp", "move_time_matrix"]


@dataclass
class TourResult:
    order: np.ndarray       # (N,) indices into the points, in visiting order
    cost: float             # total move time of the open path from the start
    local_searches: int     # how many local searches were run
    improvements: int       # accepted improving moves in all local searches


def _check(D0, D) -> tuple[np.ndarray, np.ndarray]:
    D0 = np.asarray(D0, float).reshape(-1)
    D = np.asarray(D, float)
    n = len(D0)
    if D.shape != (n, n):
        raise ValueError(f"move-time matrix must be ({n}, {n}) to match the {n} start legs, got {D.shape}")
    if not (np.all(np.isfinite(D0)) and np.all(np.isfinite(D))):
        raise ValueError("move times must be finite (remove unreachable points first)")
    return D0, D


def path_cost(D0, D, order: Sequence[int]) -> float:
    """Total move time of start -> order[0] -> order[1] -> ... (open path)."""
    D0, D = _check(D0, D)
    o = np.asarray(order, int)
    if len(o) == 0:
        return 0.0
    return float(D0[o[0]] + D[o[:-1], o[1:]].sum())


def _closed(D0: np.ndarray, D: np.ndarray) -> np.ndarray:
    n = len(D0)
    C = np.zeros((n + 2, n + 2))
    C[0, 1:n + 1] = D0
    C[1:n + 1, 1:n + 1] = D
    C[0, n + 1] = 0.0
    big = 1e3 * (1.0 + D0.max(initial=0.0) + D.max(initial=0.0)) * (n + 2)
    C[1:, 0] = big        # never return to the start
    C[n + 1, :n + 1] = big  # never leave the end
    C[0, 0] = C[n + 1, n + 1] = 0.0
    np.fill_diagonal(C[1:n + 1, 1:n + 1], 0.0)
    return C


def nearest_neighbour_order(D0, D, first: int | None = None) -> np.ndarray:
    """Greedy nearest neighbour from the start (or from ``first``)."""
    D0, D = _check(D0, D)
    n = len(D0)
    if n == 0:
        return np.zeros(0, int)
    left = np.ones(n, bool)
    cur = int(np.argmin(D0)) if first is None else int(first)
    out = [cur]
    left[cur] = False
    for _ in range(n - 1):
        row = np.where(left, D[cur], np.inf)
        cur = int(np.argmin(row))
        out.append(cur)
        left[cur] = False
    return np.asarray(out, int)


def _legs(Cp: np.ndarray):
    m = len(Cp)
    f = Cp[np.arange(m - 1), np.arange(1, m)]     # forward leg k: p[k] -> p[k+1]
    b = Cp[np.arange(1, m), np.arange(m - 1)]     # the same leg travelled backwards
    b[0] = b[-1] = 0.0    # into the start / out of the end: never used, and large (keep the sums exact)
    return f, np.concatenate([[0.0], np.cumsum(f)]), np.concatenate([[0.0], np.cumsum(b)])


def _best_two_opt(Cp: np.ndarray):
    """Best 2-opt reversal of p[i..j] (1 <= i < j <= m-2); ``Cp = C[p][:, p]``.  Returns (delta, i, j)."""
    m = len(Cp)
    f, F, B = _legs(Cp)
    r = np.arange(1, m - 1)
    # remove (p[i-1],p[i]) and (p[j],p[j+1]); add (p[i-1],p[j]) and (p[i],p[j+1]); interior reversed
    delta = (Cp[0:m - 2, 1:m - 1] + Cp[1:m - 1, 2:m] - f[0:m - 2, None] - f[None, 1:m - 1]
             + (B[None, r] - B[r, None]) - (F[None, r] - F[r, None]))
    delta[np.tril_indices(m - 2)] = np.inf
    k = int(np.argmin(delta))
    i, j = divmod(k, m - 2)
    return float(delta[i, j]), i + 1, j + 1


def _best_or_opt(Cp: np.ndarray, L: int):
    """Best move of segment p[i..i+L-1] into gap (p[k], p[k+1]), plain or reversed; (delta, i, k, rev)."""
    m = len(Cp)
    if m - 2 < L + 1:
        return np.inf, 0, 0, False
    f, F, B = _legs(Cp)
    i = np.arange(1, m - L)                     # segment start; segment end e = i+L-1 <= m-2
    e = i + L - 1
    k = np.arange(0, m - 1)                     # gap after p[k]
    valid = (k[None, :] < i[:, None] - 1) | (k[None, :] > e[:, None])
    remove = (f[i - 1] + f[e])[:, None] + f[None, k]
    bridge = Cp[i - 1, e + 1][:, None]
    plain = bridge + Cp[np.ix_(k, i)].T + Cp[np.ix_(e, k + 1)] - remove
    rev = (bridge + Cp[np.ix_(k, e)].T + Cp[np.ix_(i, k + 1)] - remove
           + ((B[e] - B[i]) - (F[e] - F[i]))[:, None])
    plain = np.where(valid, plain, np.inf)
    rev = np.where(valid, rev, np.inf)
    kp, kr = int(np.argmin(plain)), int(np.argmin(rev))
    if plain.flat[kp] <= rev.flat[kr]:
        a, c = divmod(kp, m - 1)
        return float(plain.flat[kp]), int(i[a]), int(k[c]), False
    a, c = divmod(kr, m - 1)
    return float(rev.flat[kr]), int(i[a]), int(k[c]), True


def _apply_or(p: np.ndarray, i: int, L: int, k: int, rev: bool) -> np.ndarray:
    seg = p[i:i + L]
    if rev:
        seg = seg[::-1]
    rest = np.concatenate([p[:i], p[i + L:]])
    pos = k + 1 if k < i else k + 1 - L     # insertion point in ``rest``
    return np.concatenate([rest[:pos], seg, rest[pos:]])


def _local_search_closed(C: np.ndarray, p: np.ndarray, or_max: int, tol: float, max_moves: int):
    moves = 0
    while moves < max_moves:
        best = (-tol, None)
        Cp = C[np.ix_(p, p)]
        d2, i2, j2 = _best_two_opt(Cp)
        if d2 < best[0]:
            best = (d2, ("2", i2, j2))
        for L in range(1, or_max + 1):
            d, i, k, rev = _best_or_opt(Cp, L)
            if d < best[0]:
                best = (d, ("or", i, L, k, rev))
        if best[1] is None:
            break
        mv = best[1]
        if mv[0] == "2":
            _, i, j = mv
            q = np.concatenate([p[:i], p[i:j + 1][::-1], p[j + 1:]])
        else:
            _, i, L, k, rev = mv
            q = _apply_or(p, i, L, k, rev)
        if not C[q[:-1], q[1:]].sum() < C[p[:-1], p[1:]].sum() - 0.5 * tol:  # guard against rounding
            break
        p = q
        moves += 1
    return p, moves


def local_search(D0, D, order: Sequence[int], or_max: int = 3, tol: float = 1e-9,
                 max_moves: int = 100000) -> TourResult:
    """2-opt + Or-opt best-improvement descent from ``order`` to a local optimum."""
    D0, D = _check(D0, D)
    n = len(D0)
    order = np.asarray(order, int)
    if sorted(order.tolist()) != list(range(n)):
        raise ValueError(f"order must be a permutation of 0..{n - 1}")
    if n <= 1:
        return TourResult(order.copy(), path_cost(D0, D, order), 1, 0)
    C = _closed(D0, D)
    p = np.concatenate([[0], order + 1, [n + 1]])
    p, moves = _local_search_closed(C, p, or_max, tol, max_moves)
    o = p[1:-1] - 1
    return TourResult(o, path_cost(D0, D, o), 1, moves)


def _double_bridge(order: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    n = len(order)
    if n < 4:
        return rng.permutation(order)
    a, b, c = np.sort(rng.choice(np.arange(1, n), size=3, replace=False))
    return np.concatenate([order[:a], order[b:c], order[a:b], order[c:]])


def improve_tour(D0, D, order: Sequence[int] | None = None, rng: np.random.Generator | None = None,
                 restarts: int = 4, kicks: int = 30, or_max: int = 3, tol: float = 1e-9) -> TourResult:
    """Iterated local search with restarts; returns the best open path found.

    Start orders: the given ``order`` (if any), nearest neighbour, then random permutations, ``restarts``
    in total (at least one).  Each start is descended to a local optimum and then kicked ``kicks``
    times (double bridge + descent, accepted only if strictly better).  Deterministic for a given rng."""
    D0, D = _check(D0, D)
    n = len(D0)
    if restarts < 1:
        raise ValueError(f"restarts must be >= 1, got {restarts}")
    if kicks < 0:
        raise ValueError(f"kicks must be >= 0, got {kicks}")
    if n == 0:
        return TourResult(np.zeros(0, int), 0.0, 0, 0)
    rng = rng if rng is not None else np.random.default_rng(0)
    starts: list[np.ndarray] = []
    if order is not None:
        starts.append(np.asarray(order, int))
    starts.append(nearest_neighbour_order(D0, D))
    while len(starts) < restarts:
        starts.append(rng.permutation(n))
    starts = starts[:restarts]
    C = _closed(D0, D)
    best_o, best_c = None, np.inf
    searches = improvements = 0
    for s in starts:
        if sorted(np.asarray(s).tolist()) != list(range(n)):
            raise ValueError(f"order must be a permutation of 0..{n - 1}")
        p = np.concatenate([[0], np.asarray(s, int) + 1, [n + 1]])
        p, mv = _local_search_closed(C, p, or_max, tol, 100000)
        searches += 1
        improvements += mv
        cur = p[1:-1] - 1
        cur_c = path_cost(D0, D, cur)
        for _ in range(kicks if n >= 4 else 0):
            q = _double_bridge(cur, rng)
            pq = np.concatenate([[0], q + 1, [n + 1]])
            pq, mv = _local_search_closed(C, pq, or_max, tol, 100000)
            searches += 1
            improvements += mv
            qo = pq[1:-1] - 1
            qc = path_cost(D0, D, qo)
            if qc < cur_c - tol:
                cur, cur_c = qo, qc
        if cur_c < best_c - tol:
            best_o, best_c = cur, cur_c
    return TourResult(np.asarray(best_o, int), float(best_c), searches, improvements)


def held_karp(D0, D) -> TourResult:
    """Exact minimum open path from the start through all points (dynamic programming, N <= 15)."""
    D0, D = _check(D0, D)
    n = len(D0)
    if n > 15:
        raise ValueError(f"held_karp is exponential; use it for at most 15 points, got {n}")
    if n == 0:
        return TourResult(np.zeros(0, int), 0.0, 0, 0)
    full = 1 << n
    cost = np.full((full, n), np.inf)
    parent = np.full((full, n), -1, int)
    for j in range(n):
        cost[1 << j, j] = D0[j]
    masks = np.arange(full)
    popc = np.array([bin(m).count("1") for m in range(full)])
    bits = 1 << np.arange(n)
    for size in range(2, n + 1):
        for m in masks[popc == size]:
            members = np.nonzero(m & bits)[0]
            for j in members:
                prev = m ^ (1 << j)
                cand = cost[prev, members] + D[members, j]
                cand[members == j] = np.inf
                k = int(np.argmin(cand))
                cost[m, j] = cand[k]
                parent[m, j] = members[k]
    m = full - 1
    j = int(np.argmin(cost[m]))
    best = float(cost[m, j])
    order = []
    while j >= 0:
        order.append(j)
        pj = parent[m, j]
        m ^= (1 << j)
        j = pj
    return TourResult(np.asarray(order[::-1], int), best, 0, 0)


def move_time_matrix(instrument, start, hkl, E) -> tuple[np.ndarray, np.ndarray]:
    """(D0, D): start -> point and point -> point move times from an InstrumentModel's ``move_time``.

    One vectorised ``move_time`` call per row (N + 1 calls for N points)."""
    from tasai.instrument import Position
    hkl = np.asarray(hkl, float).reshape(-1, 3)
    E = np.asarray(E, float).reshape(-1)
    n = len(E)
    D0 = np.asarray(instrument.move_time(start, hkl, E), float).reshape(n)
    D = np.empty((n, n))
    for i in range(n):
        D[i] = instrument.move_time(Position(*map(float, hkl[i]), float(E[i])), hkl, E)
    return D0, D
