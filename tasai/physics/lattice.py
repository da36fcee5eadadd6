"""The crystal's cell and the length of a scattering vector in it, for any lattice.

A lattice is six numbers ``(a, b, c, alpha, beta, gamma)`` (Å, degrees); three numbers ``(a, b, c)`` mean an
orthogonal cell (all angles 90°).  The reciprocal basis follows Busing & Levy (1967): the matrix ``B`` has the
reciprocal lengths a*, b*, c* *without* the 2π (1/Å), so the Cartesian scattering vector is
``Q = 2π · B · hkl`` and its length

    |Q| = 2π sqrt(hklᵀ G* hkl),   G* = Bᵀ B   (the reciprocal metric tensor, 1/Å²).

``G*`` is the inverse of the direct metric ``G`` (``G_ij = a_i · a_j``), which is how it is computed here, so the
two routes (B matrix, metric tensor) check each other in the tests.  A UB matrix (the orientation ``U`` times
``B``) gives the same length, ``|2π · UB · hkl|``, because ``U`` is a rotation: :func:`qmag_ub`.
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from tasai.config import check_lattice
from tasai.errors import ConfigError


def as_lattice(values: Iterable[float], key: str = "lattice") -> tuple[float, float, float, float, float, float]:
    """Six numbers (a, b, c, alpha, beta, gamma) from three (orthogonal) or six; a bad cell raises naming ``key``."""
    try:
        return check_lattice(values)
    except ValueError as exc:
        raise ConfigError(key, str(exc), value=values) from None


def direct_metric(lattice: Sequence[float], key: str = "lattice") -> np.ndarray:
    """G (Å²): G_ij = a_i · a_j of the direct basis vectors."""
    a, b, c, al, be, ga = as_lattice(lattice, key)
    ca, cb, cg = np.cos(np.radians([al, be, ga]))
    return np.array([[a * a, a * b * cg, a * c * cb],
                     [a * b * cg, b * b, b * c * ca],
                     [a * c * cb, b * c * ca, c * c]])


def reciprocal_metric(lattice: Sequence[float], key: str = "lattice") -> np.ndarray:
    """G* = G⁻¹ (1/Å², without 2π): |Q|² = (2π)² hklᵀ G* hkl."""
    return np.linalg.inv(direct_metric(lattice, key))


def b_matrix(lattice: Sequence[float], key: str = "lattice") -> np.ndarray:
    """Busing-Levy B matrix (1/Å, no 2π): columns map (h, k, l) to a Cartesian reciprocal vector, x ∥ a*,
    y in the a*-b* plane, z ∥ c (so Bᵀ B = G*)."""
    a, b, c, al, be, ga = as_lattice(lattice, key)
    al, be, ga = np.radians([al, be, ga])
    ca, cb, cg = np.cos([al, be, ga])
    sa, sb, sg = np.sin([al, be, ga])
    V = a * b * c * np.sqrt(1 - ca ** 2 - cb ** 2 - cg ** 2 + 2 * ca * cb * cg)
    ast, bst, cst = b * c * sa / V, a * c * sb / V, a * b * sg / V
    cos_bst = (ca * cg - cb) / (sa * sg)
    cos_gst = (ca * cb - cg) / (sa * sb)
    sin_bst = np.sqrt(1 - cos_bst ** 2)
    sin_gst = np.sqrt(1 - cos_gst ** 2)
    return np.array([[ast, bst * cos_gst, cst * cos_bst],
                     [0.0, bst * sin_gst, -cst * sin_bst * ca],
                     [0.0, 0.0, 1.0 / c]])


def qmag(hkl, lattice: Sequence[float], key: str = "lattice") -> np.ndarray:
    """|Q| (1/Å) of points ``hkl`` (N, 3) in r.l.u. of ``lattice`` (3 or 6 numbers), from the reciprocal metric."""
    h = np.asarray(hkl, float).reshape(-1, 3)
    lat = as_lattice(lattice, key)
    if lat[3:] == (90.0, 90.0, 90.0):        # orthogonal axes: the diagonal metric, term by term
        a, b, c = lat[:3]
        return 2 * np.pi * np.sqrt((h[:, 0] / a) ** 2 + (h[:, 1] / b) ** 2 + (h[:, 2] / c) ** 2)
    g = reciprocal_metric(lat, key)
    return 2 * np.pi * np.sqrt(np.maximum(np.einsum("ni,ij,nj->n", h, g, h), 0.0))


def qmag_ub(hkl, ub) -> np.ndarray:
    """|Q| (1/Å) from a UB matrix (Busing-Levy, 1/Å without 2π: Q = 2π · UB · hkl)."""
    h = np.asarray(hkl, float).reshape(-1, 3)
    m = np.asarray(ub, float).reshape(3, 3)
    return 2 * np.pi * np.linalg.norm(h @ m.T, axis=1)
