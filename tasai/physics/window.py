"""The candidate set of an experiment: one cut, or a domain of several cuts and recorded points.

One cut (``[window]``, :class:`Cut`): Q(H) = origin + H * direction in r.l.u.; the window is H in [h_min, h_max]
and E in [e_min, e_max].  Candidates are a regular (H, E) grid filtered through the instrument model's
reachability, with the projected energy resolution cached per point (the geometry is fixed, so it is computed
once).

A domain (``[domain]``, :class:`PathDomain`): several parts - cuts (each with its own origin, direction and
ranges; constant-Q and constant-E cuts included) and the recorded (h, k, l, E) points of data files, one part per
scan.  No point is ever moved or projected: a candidate is a grid point of a cut or a recorded point.  The
planning layer works in two coordinates (H, E); for a domain, H is the **path coordinate**: the arc length
(1/Å, from the lattice's B matrix) along a path that visits the parts in order - each cut from its start to its
end, each scan along its own principal Q direction (zero length for a constant-Q scan) - with a straight jump
(of its real length in Q) from the end of one part to the start of the next.  Cuts keep the order of the
config (a path through the zone, as a dispersion figure draws it: consecutive cuts that meet have no jump); the
scans of a data folder are ordered along the principal axis of their Q positions.  Points close in Q along the
path are close in H; parts far apart in Q are far apart in H (the GP's correlation, grid spacing and exclusion
zones follow), while two parts that cross at one Q are only correlated there through their shared candidate.
A one-cut ``[window]`` stays a :class:`Cut` (H in r.l.u. of its direction), exactly as before.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tasai.config import WindowConfig


@dataclass
class Cut:
    origin: np.ndarray
    direction: np.ndarray
    h_range: tuple[float, float]
    e_range: tuple[float, float]

    @classmethod
    def from_config(cls, w: WindowConfig) -> "Cut":
        return cls(np.asarray(w.origin, float), np.asarray(w.direction, float), (w.h_min, w.h_max), (w.e_min, w.e_max))

    def hkl(self, H) -> np.ndarray:
        H = np.asarray(H, float).reshape(-1)
        return self.origin[None, :] + H[:, None] * self.direction[None, :]

    def H_of(self, hkl) -> np.ndarray:
        """Project (N, 3) points back onto the cut coordinate H."""
        hkl = np.asarray(hkl, float).reshape(-1, 3)
        d = self.direction
        return (hkl - self.origin) @ d / float(d @ d)

    def inside(self, H, E, tol: float = 1e-9) -> np.ndarray:
        H = np.asarray(H, float)
        E = np.asarray(E, float)
        return ((H >= self.h_range[0] - tol) & (H <= self.h_range[1] + tol)
                & (E >= self.e_range[0] - tol) & (E <= self.e_range[1] + tol))


@dataclass
class Candidates:
    """A fixed set of reachable candidate points on the cut."""
    H: np.ndarray        # (N,)
    E: np.ndarray        # (N,)
    hkl: np.ndarray      # (N, 3)
    sigma_e: np.ndarray  # (N,) projected Gaussian energy resolution, meV
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.H)

    def subset(self, idx) -> "Candidates":
        idx = np.asarray(idx)
        return Candidates(self.H[idx], self.E[idx], self.hkl[idx], self.sigma_e[idx],
                          {k: v[idx] for k, v in self.extra.items()})


def grid_candidates(cut: Cut, n_h: int, n_e: int, instrument=None) -> Candidates:
    """A regular n_h x n_e grid over the window, keeping only points the instrument can reach."""
    Hs = np.linspace(cut.h_range[0], cut.h_range[1], n_h) if n_h > 1 else np.array([cut.h_range[0]])
    Es = np.linspace(cut.e_range[0], cut.e_range[1], n_e) if n_e > 1 else np.array([cut.e_range[0]])
    HH, EE = np.meshgrid(Hs, Es, indexing="ij")
    return make_candidates(cut, HH.ravel(), EE.ravel(), instrument)


def make_candidates(cut: Cut, H, E, instrument=None) -> Candidates:
    H = np.asarray(H, float).reshape(-1)
    E = np.asarray(E, float).reshape(-1)
    hkl = cut.hkl(H)
    if instrument is not None:
        ok = instrument.reachable(hkl, E).ok
        H, E, hkl = H[ok], E[ok], hkl[ok]
        sig = instrument.sigma_e(hkl, E) if len(E) else np.zeros(0)
    else:
        sig = np.zeros(len(E))
    return Candidates(H, E, hkl, np.asarray(sig, float))


def point_candidates(cut: Cut, hkl, E, instrument=None) -> Candidates:
    """A given set of points as the candidates, never moved: (h, k, l) as given (e.g. the recorded points a
    replay instrument offers), H their projection on the cut; unreachable points dropped like the grid's."""
    hkl = np.asarray(hkl, float).reshape(-1, 3)
    E = np.asarray(E, float).reshape(-1)
    if instrument is not None and len(E):
        ok = instrument.reachable(hkl, E).ok
        hkl, E = hkl[ok], E[ok]
    H = cut.H_of(hkl) if len(E) else np.zeros(0)
    sig = instrument.sigma_e(hkl, E) if instrument is not None and len(E) else np.zeros(len(E))
    return Candidates(np.asarray(H, float), E, hkl, np.asarray(sig, float))


# ---------------------------------------------------------------------------------------------- domains


@dataclass
class Part:
    """One part of a :class:`PathDomain`: a cut (``kind = "cut"``) or the recorded points of one scan
    (``kind = "points"``), with its place on the path (``offset``, ``length`` in path units, 1/Å)."""
    kind: str
    name: str
    offset: float = 0.0
    length: float = 0.0
    # a cut
    origin: np.ndarray | None = None
    direction: np.ndarray | None = None
    h_range: tuple[float, float] = (0.0, 0.0)
    e_range: tuple[float, float] = (0.0, 0.0)
    n_h: int = 1
    n_e: int = 1
    scale: float = 1.0                       # path units per unit of the cut's own H (1/Å per r.l.u.)
    # recorded points
    hkl_pts: np.ndarray | None = None        # (N, 3)
    E_pts: np.ndarray | None = None          # (N,)
    s_pts: np.ndarray | None = None          # (N,) local path coordinate (0 .. length)
    axis: np.ndarray | None = None           # r.l.u. per path unit along the scan (zero for constant Q)
    origin_pts: np.ndarray | None = None     # hkl at s_local = 0

    def start_end(self) -> tuple[np.ndarray, np.ndarray]:
        """hkl at the part's start and end on the path."""
        if self.kind == "cut":
            return (self.origin + self.h_range[0] * self.direction, self.origin + self.h_range[1] * self.direction)
        return self.origin_pts, self.origin_pts + self.length * self.axis

    def grid(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(hkl, E, local path coordinate) of every candidate of the part (before reachability)."""
        if self.kind == "points":
            return self.hkl_pts, self.E_pts, self.s_pts
        h0, h1 = self.h_range
        e0, e1 = self.e_range
        Hs = np.linspace(h0, h1, self.n_h) if self.n_h > 1 and h1 > h0 else np.array([h0])
        Es = np.linspace(e0, e1, self.n_e) if self.n_e > 1 and e1 > e0 else np.array([e0])
        HH, EE = np.meshgrid(Hs, Es, indexing="ij")
        HH, EE = HH.ravel(), EE.ravel()
        return self.origin + HH[:, None] * self.direction, EE, (HH - h0) * self.scale

    def describe(self) -> str:
        if self.kind == "cut":
            o, d = tuple(float(x) for x in self.origin), tuple(float(x) for x in self.direction)
            q = f"Q = {o}" if self.h_range[0] == self.h_range[1] else (
                f"Q = {o} + H*{d}, H in [{self.h_range[0]:g}, {self.h_range[1]:g}]")
            e = (f"E = {self.e_range[0]:g}" if self.e_range[0] == self.e_range[1]
                 else f"E in [{self.e_range[0]:g}, {self.e_range[1]:g}]")
            return f"{self.name}: {q}, {e} meV"
        return f"{self.name}: {len(self.E_pts)} recorded points"


class PathDomain:
    """Several cuts and recorded scans on one path coordinate (see the module doc).  Offers what the
    planning layer uses of a :class:`Cut`: ``h_range`` / ``e_range`` (the path's and the energies' span),
    ``hkl(H)`` (the path's Q at path coordinate H, jumps included: for drawing), ``H_of(hkl)`` (the path
    coordinate of a point that lies on a part; NaN off every part - never a projection), ``origin`` and
    ``direction`` (None: a domain has no one direction; per-candidate directions are in
    ``candidates.extra["direction"]``)."""

    origin = None
    direction = None
    TOL_Q = 1e-6        # r.l.u.: a point lies on a cut when its distance from the line is below this
    TOL_E = 1e-6        # meV

    def __init__(self, parts: list[Part], B: np.ndarray):
        if not parts:
            raise ValueError("a domain needs at least one part")
        self.B = np.asarray(B, float)
        self.parts = parts
        s = 0.0
        prev_end = None
        for p in parts:
            start, end = p.start_end()
            if prev_end is not None:
                s += self._qlen(start - prev_end)
            p.offset = s
            s += p.length
            prev_end = end
        self.total = s
        e_lo = min(p.e_range[0] if p.kind == "cut" else float(np.min(p.E_pts)) for p in parts)
        e_hi = max(p.e_range[1] if p.kind == "cut" else float(np.max(p.E_pts)) for p in parts)
        self.h_range = (0.0, float(s))
        self.e_range = (float(e_lo), float(e_hi))
        # the path as a polyline of (s, hkl) knots: each part's start and end (jumps are straight lines)
        knots_s, knots_q = [], []
        for p in parts:
            a, b = p.start_end()
            knots_s += [p.offset, p.offset + p.length]
            knots_q += [a, b]
        self._ks = np.array(knots_s)
        self._kq = np.array(knots_q)

    def _qlen(self, dhkl) -> float:
        return float(2 * np.pi * np.linalg.norm(self.B @ np.asarray(dhkl, float)))

    def __len__(self) -> int:
        return len(self.parts)

    def describe(self) -> str:
        return "; ".join(p.describe() for p in self.parts)

    def hkl(self, H) -> np.ndarray:
        H = np.clip(np.asarray(H, float).reshape(-1), self._ks[0], self._ks[-1])
        return np.stack([np.interp(H, self._ks, self._kq[:, j]) for j in range(3)], axis=1)

    def locate(self, hkl, E=None) -> tuple[np.ndarray, np.ndarray]:
        """(path coordinate, part index) of each point (N, 3) [and energy]: the first part the point lies on
        (a cut: on its line within ``TOL_Q`` r.l.u., H and E inside its ranges; a scan: at one of its recorded Q
        within ``TOL_Q``, E inside its recorded span); NaN and -1 for a point on no part."""
        hkl = np.asarray(hkl, float).reshape(-1, 3)
        n = len(hkl)
        Ev = None if E is None else np.broadcast_to(np.asarray(E, float).reshape(-1), (n,))
        s = np.full(n, np.nan)
        part = np.full(n, -1)
        for k, p in enumerate(self.parts):
            todo = part < 0
            if not todo.any():
                break
            if p.kind == "cut":
                d = p.direction
                dd = float(d @ d)
                rel = hkl - p.origin
                H = rel @ d / dd if dd > 0 else np.zeros(n)
                off = np.linalg.norm(rel - H[:, None] * d, axis=1)
                ok = (off <= self.TOL_Q) & (H >= p.h_range[0] - 1e-9) & (H <= p.h_range[1] + 1e-9)
                if Ev is not None:
                    ok &= (Ev >= p.e_range[0] - self.TOL_E) & (Ev <= p.e_range[1] + self.TOL_E)
                loc = p.offset + (H - p.h_range[0]) * p.scale
            else:
                dist = np.linalg.norm(hkl[:, None, :] - p.hkl_pts[None, :, :], axis=2)
                j = np.argmin(dist, axis=1)
                ok = dist[np.arange(n), j] <= self.TOL_Q
                if Ev is not None:
                    ok &= (Ev >= p.E_pts.min() - self.TOL_E) & (Ev <= p.E_pts.max() + self.TOL_E)
                loc = p.offset + p.s_pts[j]
            take = todo & ok
            s[take] = loc[take]
            part[take] = k
        return s, part

    def H_of(self, hkl) -> np.ndarray:
        return self.locate(hkl)[0]

    def candidates(self, instrument=None) -> Candidates:
        """Every part's points (cut grids, recorded points), without repeats (a point two parts share is the
        first part's), filtered through the instrument's reachability; ``extra``: ``part`` (index) and
        ``direction`` (r.l.u. per path unit along the path there; zero on a constant-Q part)."""
        hs, es, ss, ks, ds = [], [], [], [], []
        for k, p in enumerate(self.parts):
            hkl, E, sl = p.grid()
            hs.append(hkl)
            es.append(E)
            ss.append(p.offset + sl)
            ks.append(np.full(len(E), k))
            if p.kind == "cut":
                t = p.direction / p.scale if p.scale > 0 and p.length > 0 else np.zeros(3)
            else:
                t = p.axis
            ds.append(np.tile(t, (len(E), 1)))
        hkl, E, H = np.vstack(hs), np.concatenate(es), np.concatenate(ss)
        part, dirs = np.concatenate(ks), np.vstack(ds)
        key = np.round(np.c_[hkl, E], 9)
        _, first = np.unique(key, axis=0, return_index=True)
        keep = np.sort(first)
        hkl, E, H, part, dirs = hkl[keep], E[keep], H[keep], part[keep], dirs[keep]
        if instrument is not None:
            ok = instrument.reachable(hkl, E).ok
            hkl, E, H, part, dirs = hkl[ok], E[ok], H[ok], part[ok], dirs[ok]
            sig = instrument.sigma_e(hkl, E) if len(E) else np.zeros(0)
        else:
            sig = np.zeros(len(E))
        return Candidates(H, E, hkl, np.asarray(sig, float), {"part": part, "direction": dirs})


def cut_part(B: np.ndarray, origin, direction, h_range, e_range, n_h: int, n_e: int, name: str) -> Part:
    """A cut of a domain (path units: 1/Å along it)."""
    o, d = np.asarray(origin, float), np.asarray(direction, float)
    scale = float(2 * np.pi * np.linalg.norm(np.asarray(B, float) @ d))
    h0, h1 = float(h_range[0]), float(h_range[1])
    return Part("cut", name, length=(h1 - h0) * scale, origin=o, direction=d, h_range=(h0, h1),
                e_range=(float(e_range[0]), float(e_range[1])), n_h=int(n_h), n_e=int(n_e), scale=scale)


def points_part(B: np.ndarray, hkl, E, name: str) -> Part:
    """The recorded points of one scan: local path coordinate along the principal direction of their Q
    (Cartesian, 1/Å), so a line scan is laid out by its arc length and a constant-Q scan has length 0."""
    hkl = np.asarray(hkl, float).reshape(-1, 3)
    E = np.asarray(E, float).reshape(-1)
    Bm = np.asarray(B, float)
    q = 2 * np.pi * hkl @ Bm.T
    qc = q - q.mean(axis=0)
    if len(q) > 1 and np.max(np.linalg.norm(qc, axis=1)) > 1e-9:
        u = np.linalg.svd(qc, full_matrices=False)[2][0]
        if u[np.argmax(np.abs(u))] < 0:
            u = -u
        t = qc @ u
    else:
        u, t = np.zeros(3), np.zeros(len(q))
    s_loc = t - t.min()
    i0 = int(np.argmin(t))
    axis = np.linalg.solve(2 * np.pi * Bm, u) if np.any(u) else np.zeros(3)   # r.l.u. per 1/Å along u
    origin = hkl[i0] - (t[i0] - t.min()) * axis
    return Part("points", name, length=float(s_loc.max()), hkl_pts=hkl, E_pts=E, s_pts=s_loc, axis=axis,
                origin_pts=origin)


def order_scans(parts: list[Part], B: np.ndarray) -> list[Part]:
    """Recorded scans in path order: along the principal axis of their mean Q positions (stable)."""
    if len(parts) < 2:
        return list(parts)
    Bm = np.asarray(B, float)
    c = np.array([2 * np.pi * Bm @ p.hkl_pts.mean(axis=0) for p in parts])
    cc = c - c.mean(axis=0)
    if np.max(np.linalg.norm(cc, axis=1)) <= 1e-9:
        return list(parts)
    u = np.linalg.svd(cc, full_matrices=False)[2][0]
    if u[np.argmax(np.abs(u))] < 0:
        u = -u
    order = np.argsort(np.round(cc @ u, 9), kind="stable")
    return [parts[i] for i in order]
