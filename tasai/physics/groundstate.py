"""Classical ground states of a magnet description (``ground_state = "minimize"``): the spin directions that
minimise H = sum_bonds S_i^T M S_j + sum_i S_i^T A_i S_i for the given couplings, instead of taking the order
as given.

* In the magnetic supercell (``order = "collinear"``, or a spiral computed in a supercell): every spin of
  the supercell is free (periodic boundary conditions), minimised from ``minimize_restarts`` starts (the
  described state and random ones from a fixed seed, so the same parameters always give the same state)
  with L-BFGS on unconstrained 3-vectors normalised to the spin length; the lowest energy wins.
* A single-k planar spiral (``order = "spiral"`` in the rotating frame): the energy per cell of
  S_i(R) = S_i (e1 cos(2 pi k.R + phi_i) + e2 sin(2 pi k.R + phi_i)) is minimised over k and the site phases
  phi_i (phi of the first site fixed), e1 = the first site's direction, e2 = n x e1.

The single-ion matrices are the classical ones the LSWT uses (the description's ``single_ion`` factor
applied), so the state is the one the spin-wave expansion is about.  Energies are in meV per chemical cell.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
from scipy.optimize import minimize

from tasai.physics.magnet import MagnetDescription


def _supercell_terms(d: MagnetDescription, p: Mapping[str, float]):
    """Index arrays and matrices of every bond and single-ion term of the periodic supercell."""
    sc = d.supercell_size()
    ns = len(d.magnetic_sites())
    cells = np.stack(np.meshgrid(*[np.arange(n) for n in sc], indexing="ij"), -1).reshape(-1, 3)
    ncell = len(cells)
    size = np.asarray(sc)

    def index(site, cell):
        c = np.mod(cell, size)
        return ((c[:, 0] * sc[1] + c[:, 1]) * sc[2] + c[:, 2]) * ns + site

    I, J, M = [], [], []
    for b in d.bonds():
        m = d.bond_matrix(b, p)
        I.append(index(b.i, cells))
        J.append(index(b.j, cells + np.asarray(b.offset)))
        M.append(np.broadcast_to(m, (ncell, 3, 3)))
    A = np.zeros((ncell * ns, 3, 3))
    for s in range(ns):
        A[index(s, cells)] = d.site_anisotropy(s, p, "classical")
    if I:
        I, J, M = np.concatenate(I), np.concatenate(J), np.concatenate(M)
    else:
        I = J = np.zeros(0, int)
        M = np.zeros((0, 3, 3))
    S = np.tile([d.value(s.S, p) for s in d.magnetic_sites()], ncell)
    return I, J, M, A, S, ncell


def supercell_energy(d: MagnetDescription, p: Mapping[str, float], spins: np.ndarray) -> float:
    """Classical energy per chemical cell (meV) of supercell spins (n_cells * n_sites, 3), ordered as
    cells (a fastest last) then sites."""
    I, J, M, A, S, ncell = _supercell_terms(d, p)
    e = np.einsum("bi,bij,bj->", spins[I], M, spins[J]) + np.einsum("ni,nij,nj->", spins, A, spins)
    return float(e) / ncell


def _minimise_supercell(d: MagnetDescription, p, start: np.ndarray, restarts: int, seed: int = 0):
    I, J, M, A, S, ncell = _supercell_terms(d, p)
    n = len(S)
    As = A + np.transpose(A, (0, 2, 1))

    def f(x):
        v = x.reshape(n, 3)
        r = np.linalg.norm(v, axis=1)
        r = np.where(r > 1e-12, r, 1e-12)
        u = v / r[:, None]
        s = S[:, None] * u
        e = np.einsum("bi,bij,bj->", s[I], M, s[J]) + np.einsum("ni,nij,nj->", s, A, s)
        g = np.zeros_like(s)
        np.add.at(g, I, np.einsum("bij,bj->bi", M, s[J]))
        np.add.at(g, J, np.einsum("bij,bi->bj", M, s[I]))
        g += np.einsum("nij,nj->ni", As, s)
        gs = g * S[:, None]
        gv = (gs - np.sum(gs * u, 1)[:, None] * u) / r[:, None]
        return e, gv.ravel()

    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    best = None
    starts = [start] + [rng.normal(size=(n, 3)) for _ in range(restarts - 1)]
    for x0 in starts:
        res = minimize(f, np.asarray(x0, float).ravel(), jac=True, method="L-BFGS-B",
                       options={"maxiter": 5000, "gtol": 1e-12, "ftol": 1e-15})
        if best is None or res.fun < best.fun - 1e-12:
            best = res
    v = best.x.reshape(n, 3)
    u = v / np.linalg.norm(v, axis=1)[:, None]
    return u, best.fun / ncell


def _spiral_energy(d: MagnetDescription, p, k, phi, e1, e2):
    """Energy per cell of the planar spiral (k, phases phi) and its gradient in (k, phi)."""
    sites = d.magnetic_sites()
    S = np.array([d.value(s.S, p) for s in sites])
    e = 0.0
    gk = np.zeros(3)
    gphi = np.zeros(len(sites))
    B = np.stack([e1, e2])                   # rows: the plane's basis
    for b in d.bonds():
        Mp = B @ d.bond_matrix(b, p) @ B.T   # 2x2 in the plane
        ti = phi[b.i]
        tj = 2 * np.pi * np.dot(k, b.offset) + phi[b.j]
        ui, uj = np.array([np.cos(ti), np.sin(ti)]), np.array([np.cos(tj), np.sin(tj)])
        dui, duj = np.array([-np.sin(ti), np.cos(ti)]), np.array([-np.sin(tj), np.cos(tj)])
        ss = S[b.i] * S[b.j]
        e += ss * ui @ Mp @ uj
        dj = ss * ui @ Mp @ duj
        gphi[b.i] += ss * dui @ Mp @ uj
        gphi[b.j] += dj
        gk += dj * 2 * np.pi * np.asarray(b.offset, float)
    for i in range(len(sites)):   # the plane average of S^T A S (exact for an incommensurate k)
        Ap = B @ d.site_anisotropy(i, p, "classical") @ B.T
        e += S[i] ** 2 * 0.5 * (Ap[0, 0] + Ap[1, 1])
    return e, gk, gphi


def spiral_energy(d: MagnetDescription, p: Mapping[str, float], k=None, phases=None) -> float:
    """Classical energy per chemical cell (meV) of the described planar spiral (or of ``k``, ``phases``)."""
    n = d.spiral_axis_unit()
    e1, phi0 = _plane(d, n)
    k = np.asarray(d.propagation if k is None else k, float)
    phi = phi0 if phases is None else np.asarray(phases, float)
    return _spiral_energy(d, p, k, phi, e1, np.cross(n, e1))[0]


def _plane(d: MagnetDescription, n: np.ndarray):
    sites = d.magnetic_sites()
    e1 = np.asarray(sites[0].direction, float)
    e1 = e1 - (e1 @ n) * n
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    phi = np.array([np.arctan2(np.asarray(s.direction) @ e2, np.asarray(s.direction) @ e1) for s in sites])
    return e1, phi


def _minimise_spiral(d: MagnetDescription, p, restarts: int, seed: int = 0):
    n = d.spiral_axis_unit()
    e1, phi0 = _plane(d, n)
    e2 = np.cross(n, e1)
    ns = len(phi0)

    def f(x):
        k, phi = x[:3], np.r_[0.0, x[3:]]
        e, gk, gphi = _spiral_energy(d, p, k, phi, e1, e2)
        return e, np.r_[gk, gphi[1:]]

    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    k0 = np.asarray(d.propagation, float)
    starts = [np.r_[k0, phi0[1:] - phi0[0]]] + [np.r_[k0 + rng.uniform(-0.25, 0.25, 3), rng.uniform(0, 2 * np.pi, ns - 1)]
                                               for _ in range(restarts - 1)]
    best = None
    for x0 in starts:
        res = minimize(f, x0, jac=True, method="L-BFGS-B", options={"maxiter": 5000, "gtol": 1e-13, "ftol": 1e-16})
        if best is None or res.fun < best.fun - 1e-12:
            best = res
    k = best.x[:3]
    phi = np.r_[0.0, best.x[3:]]
    dirs = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    return k, dirs, best.fun


def minimise(d: MagnetDescription, p: Mapping[str, float], seed: int = 0) -> dict:
    """The classical ground state of ``d`` at parameters ``p``: ``{"energy": meV per cell, "directions":
    site name -> unit vectors (supercell array, or (3,) for a spiral), "k": the spiral's k or None}``."""
    if d.order == "spiral" and d.uses_rotating_frame():
        k, dirs, e = _minimise_spiral(d, p, d.minimize_restarts, seed)
        return {"energy": float(e), "k": k, "directions": {s.name: dirs[i] for i, s in enumerate(d.magnetic_sites())}}
    pat = d.moment_pattern(p)
    sites = d.magnetic_sites()
    sc = d.supercell_size()
    start = np.stack([pat[s.name] for s in sites], axis=3).reshape(-1, 3)   # cells (C order) then sites
    u, e = _minimise_supercell(d, p, start, d.minimize_restarts, seed)
    u = u.reshape(*sc, len(sites), 3)
    return {"energy": float(e), "k": None, "directions": {s.name: u[..., i, :] for i, s in enumerate(sites)}}
