"""The candidate set of a config - its ``[window]`` (one cut) or its ``[domain]`` (several cuts and the recorded
points of data files) - and the one rule that ``tasai run``, ``tasai run --seed-data`` and ``tasai fit --data``
share for points measured elsewhere: a point is accepted when it lies on the candidate set, and refused with one
line naming it otherwise.  Nothing is ever projected or moved.

*On the candidate set* means: on a cut's line within :data:`TOL_Q` r.l.u. (files print 4 decimals and real
motors settle within that), with H and E inside that cut's ranges; or at one of the recorded Q of a scan of
``domain.points`` within :data:`TOL_Q`, with E inside that scan's span.  To fit or seed from points that are on
no cut, name their files in ``[domain] points`` (they become candidates themselves), or add a cut through them.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from tasai.errors import ConfigError, UsageError
from tasai.physics.window import Candidates, Cut, PathDomain, cut_part, grid_candidates, order_scans, points_part

TOL_Q = 1e-3   # r.l.u.
TOL_E = 1e-6   # meV


def experiment_domain(cfg) -> Cut | PathDomain:
    """The config's candidate set: a :class:`Cut` for ``[window]`` (as always), else a :class:`PathDomain`."""
    if cfg.window is not None:
        return Cut.from_config(cfg.window)
    from tasai.physics.lattice import b_matrix
    B = b_matrix(cfg.instrument.lattice, key="instrument.lattice")
    parts = [cut_part(B, c.origin, c.direction, (c.h_min, c.h_max), (c.e_min, c.e_max), c.n_h, c.n_e,
                      c.name or f"cut {i + 1}") for i, c in enumerate(cfg.domain.cuts)]
    for i, pl in enumerate(cfg.domain.planes):
        parts += plane_rows(B, pl, pl.name or f"plane {i + 1}")
    if cfg.domain.points:
        parts += order_scans(recorded_parts(cfg.domain.points, B), B)
    return PathDomain(parts, B)


def plane_rows(B, pl, name: str) -> list:
    """A plane region as its ``n_v`` rows along u, alternate rows reversed (boustrophedon), so the path steps by the
    row spacing from the end of one row to the start of the next."""
    u, v, o = np.asarray(pl.u, float), np.asarray(pl.v, float), np.asarray(pl.origin, float)
    Vs = np.linspace(pl.v_min, pl.v_max, pl.n_v) if pl.n_v > 1 and pl.v_max > pl.v_min else np.array([pl.v_min])
    rows = []
    for j, V in enumerate(Vs):
        d, (h0, h1) = (u, (pl.u_min, pl.u_max)) if j % 2 == 0 else (-u, (-pl.u_max, -pl.u_min))
        rows.append(cut_part(B, o + V * v, d, (h0, h1), (pl.e_min, pl.e_max), pl.n_u, pl.n_e, f"{name} row {j + 1}"))
    return rows


def recorded_parts(paths: Sequence[str], B) -> list:
    """One domain part per triple-axis scan in ``paths`` (files or folders, any format the readers know)."""
    import glob
    from tasai.data.readers import read_paths
    expanded = []
    for p in paths:                  # a pattern (scan*.dat, scan00[4-9]?.dat) names the files it matches
        if any(ch in str(p) for ch in "*?["):
            hits = sorted(glob.glob(str(p)))
            if not hits:
                raise ConfigError("domain.points", f"{p}: the pattern matches no file", value=list(paths))
            expanded += hits
        else:
            expanded.append(p)
    try:
        scans, _refused = read_paths(expanded)
    except UsageError as exc:
        raise ConfigError("domain.points", str(exc), value=list(paths)) from None
    parts = []
    for s in scans:
        if not s.is_tas:
            continue
        hkl = np.c_[s.column("h"), s.column("k"), s.column("l")]
        E = np.asarray(s.column("E"), float)
        ok = np.all(np.isfinite(hkl), axis=1) & np.isfinite(E)
        if ok.any():
            scan = s.provenance.get("scan")
            name = f"{s.path.rsplit('/', 1)[-1]}" + (f" (scan {scan})" if scan is not None else "")
            parts.append(points_part(B, hkl[ok], E[ok], name))
    if not parts:
        raise ConfigError("domain.points", f"no triple-axis scan with (h, k, l, E) points in {list(paths)}",
                          value=list(paths))
    return parts


def domain_candidates(domain: Cut | PathDomain, cfg, instrument=None) -> Candidates:
    """The reachable candidates of the config's candidate set (the ``[window]`` grid, or every part's points)."""
    if isinstance(domain, PathDomain):
        return domain.candidates(instrument)
    return grid_candidates(domain, cfg.window.n_h, cfg.window.n_e, instrument)


def describe(domain: Cut | PathDomain) -> str:
    if isinstance(domain, PathDomain):
        return f"[domain] {domain.describe()}"
    o, d = tuple(float(x) for x in domain.origin), tuple(float(x) for x in domain.direction)
    return (f"[window] Q = {o} + H*{d}, H in [{domain.h_range[0]:g}, {domain.h_range[1]:g}], "
            f"E in [{domain.e_range[0]:g}, {domain.e_range[1]:g}] meV")


def locate(domain: Cut | PathDomain, hkl, E, tol_q: float = TOL_Q) -> np.ndarray:
    """The H coordinate (cut: r.l.u. along it; domain: the path coordinate) of each point on the candidate
    set, NaN for a point on none (see the module doc)."""
    hkl = np.asarray(hkl, float).reshape(-1, 3)
    E = np.asarray(E, float).reshape(-1)
    if isinstance(domain, PathDomain):
        old = domain.TOL_Q
        domain.TOL_Q = tol_q
        try:
            return domain.locate(hkl, E)[0]
        finally:
            domain.TOL_Q = old
    H = domain.H_of(hkl)
    off = np.linalg.norm(hkl - domain.hkl(H), axis=1)
    ok = off <= tol_q
    th = tol_q / max(float(np.linalg.norm(domain.direction)), 1e-12)
    ok &= (H >= domain.h_range[0] - th) & (H <= domain.h_range[1] + th)
    ok &= (E >= domain.e_range[0] - TOL_E) & (E <= domain.e_range[1] + TOL_E)
    return np.where(ok, H, np.nan)


def require_on_domain(domain: Cut | PathDomain, hkl, E, source: str, what: str = "point") -> np.ndarray:
    """:func:`locate` every point; the first point on no part is refused with one line naming the source, the
    point and the candidate set.  Returns the H coordinates."""
    hkl = np.asarray(hkl, float).reshape(-1, 3)
    E = np.asarray(E, float).reshape(-1)
    H = locate(domain, hkl, E)
    bad = np.flatnonzero(~np.isfinite(H))
    if len(bad):
        i = int(bad[0])
        h, k, l = (float(x) for x in hkl[i])
        raise UsageError(f"{source}: {what} {i}: (h, k, l, E) = ({h:g}, {k:g}, {l:g}, {E[i]:g}) is on no part of the "
                         f"candidate set ({len(bad)} of {len(E)} such points) - {describe(domain)}; tasai never "
                         "projects a point onto a cut: add a cut through it ([[domain.cuts]]) or name its files in "
                         "[domain] points")
    return H
