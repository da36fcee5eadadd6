"""Space-group symmetry for magnet descriptions: the operations of a space group (from spglib's database),
the orbit of a Wyckoff position, and how an operation maps a bond and its exchange matrix.

Conventions: an operation (R, t) acts on fractional coordinates as r' = R r + t; on Cartesian vectors (the
descriptions' frame: x along a, z along a x b) as R_c = L^T R L^-T with L the rows a, b, c.  Spins are axial
vectors (S' = det(R_c) R_c S), so a bilinear exchange matrix maps as M' = R_c M R_c^T and a single-ion
matrix as A' = R_c A R_c^T, for proper and improper operations alike; a bond mapped onto its own reverse
takes M^T.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

POS_TOL = 1e-5


def _spglib():
    try:
        import spglib
    except ImportError:  # pragma: no cover - spglib comes with pyspinw's dependencies
        raise ImportError("space groups need spglib (pip install spglib, or pip install 'tasai[pyspinw]')") from None
    return spglib


def _norm_symbol(s: str) -> str:
    return s.replace(" ", "").replace("_", "").lower()


@lru_cache(maxsize=None)
def _types() -> list:
    import warnings
    sg = _spglib()
    with warnings.catch_warnings():   # spglib 2.x: a DeprecationWarning about its error handling per call
        warnings.simplefilter("ignore", DeprecationWarning)
        return [sg.get_spacegroup_type(h) for h in range(1, 531)]


def hall_number(spacegroup) -> int:
    """A space group given as its number (1-230; the ITA standard setting: origin choice 2, hexagonal
    axes), its Hermann-Mauguin symbol ("P6_3/mmc", "P 63/m m c", "Fd-3m") or ``"hall:N"`` -> spglib's Hall
    number.  ValueError naming what was given otherwise."""
    types = _types()
    if isinstance(spacegroup, bool):
        raise ValueError(f"space group {spacegroup!r}: give a number 1-230 or a symbol")
    if isinstance(spacegroup, int):
        if not 1 <= spacegroup <= 230:
            raise ValueError(f"space group number {spacegroup} is outside 1-230")
        cands = [i + 1 for i, t in enumerate(types) if t.number == spacegroup]
        for pref in ("2", "H", ""):
            for h in cands:
                if types[h - 1].choice == pref:
                    return h
        return cands[0]
    s = str(spacegroup).strip()
    if s.lower().startswith("hall:"):
        h = int(s.split(":", 1)[1])
        if not 1 <= h <= 530:
            raise ValueError(f"Hall number {h} is outside 1-530")
        return h
    if s.isdigit():
        return hall_number(int(s))
    want = _norm_symbol(s)
    hits = []
    for i, t in enumerate(types):
        if want in (_norm_symbol(t.international_short), _norm_symbol(t.international_full),
                    _norm_symbol(t.international)):
            hits.append(i + 1)
    if not hits:
        raise ValueError(f"unknown space-group symbol {s!r} (give e.g. 'P6_3/mmc', 'Fd-3m' or the number)")
    return hall_number(types[hits[0] - 1].number) if len({types[h - 1].number for h in hits}) == 1 and \
        hall_number(types[hits[0] - 1].number) in hits else hits[0]


def describe(hall: int) -> str:
    t = _types()[hall - 1]
    return f"{t.international_short} (No. {t.number}{', setting ' + t.choice if t.choice else ''})"


@lru_cache(maxsize=None)
def operations(hall: int) -> tuple[np.ndarray, np.ndarray]:
    """(rotations (n, 3, 3) integer, translations (n, 3)) of the space group with this Hall number."""
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        sym = _spglib().get_symmetry_from_database(hall)
    return np.asarray(sym["rotations"], float), np.asarray(sym["translations"], float)


def _same(a, b) -> bool:
    d = (np.asarray(a) - np.asarray(b) + 0.5) % 1.0 - 0.5
    return bool(np.all(np.abs(d) < POS_TOL))


def orbit(position, hall: int) -> tuple[list[np.ndarray], list[int]]:
    """The distinct positions (in [0, 1)) of the orbit of ``position``, in the order the operations reach
    them, starting with ``position`` itself (wrapped), and for each the index of one operation mapping
    ``position`` there."""
    rots, trans = operations(hall)
    p0 = np.asarray(position, float)
    out, ops = [p0 % 1.0], [0]
    for k, (R, t) in enumerate(zip(rots, trans)):
        q = (R @ p0 + t) % 1.0
        if not any(_same(q, x) for x in out):
            out.append(q)
            ops.append(k)
    out[0] = p0 % 1.0
    # operation 0 of spglib's database is the identity
    return out, ops


def cartesian_rotation(R: np.ndarray, L: np.ndarray) -> np.ndarray:
    """R_c = L^T R L^-T: the operation's rotation on Cartesian vectors (L: rows a, b, c)."""
    return L.T @ R @ np.linalg.inv(L.T)


def locate(pos: np.ndarray, positions: np.ndarray) -> tuple[int, np.ndarray]:
    """(index of the site at fractional ``pos`` modulo a lattice vector, the lattice vector n with pos =
    positions[index] + n); (-1, None) if none."""
    for i, p in enumerate(positions):
        d = pos - p
        n = np.rint(d)
        if np.all(np.abs(d - n) < POS_TOL):
            return i, n.astype(int)
    return -1, None


def bond_images(i: int, j: int, offset, positions: np.ndarray, hall: int, L: np.ndarray):
    """Every image of the bond (site i in cell 0 -> site j in cell ``offset``) under the group: a list of
    (i', j', offset', R_c) with the operation's Cartesian rotation (one entry per operation)."""
    rots, trans = operations(hall)
    ri = positions[i]
    rj = positions[j] + np.asarray(offset, float)
    out = []
    for R, t in zip(rots, trans):
        a, na = locate(R @ ri + t, positions)
        b, nb = locate(R @ rj + t, positions)
        if a < 0 or b < 0:
            raise ValueError("the sites are not closed under the space group (expand them first)")
        out.append((a, b, tuple(int(x) for x in nb - na), cartesian_rotation(R, L)))
    return out


def site_images(i: int, positions: np.ndarray, hall: int, L: np.ndarray):
    """(i', R_c) for every operation: where site i goes and the Cartesian rotation."""
    rots, trans = operations(hall)
    out = []
    for R, t in zip(rots, trans):
        a, _ = locate(R @ positions[i] + t, positions)
        out.append((a, cartesian_rotation(R, L)))
    return out
