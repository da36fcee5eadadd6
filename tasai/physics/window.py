"""The measured cut and its candidate points.

Q(H) = origin + H * direction in r.l.u.; the window is H in [h_min, h_max] and E in [e_min, e_max].
Candidates are a regular (H, E) grid filtered through the instrument model's reachability, with the
projected energy resolution cached per point (the geometry is fixed, so it is computed once).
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
