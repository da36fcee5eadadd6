"""The blind-reconstruction scorer (paper Supplementary Note S2.1; reference-implementation notes section 4.1).

A method's raw observations are interpolated onto a fixed reference grid by inverse-distance weighting
and compared with the truth on that grid:

    err = sum_i |I_hat_i - I_i| * I_i / (sum_i I_i^2 + 1e-12),   I_hat and I clipped at >= 0

* reference grid: ``n x n`` (default 30 x 30) ``linspace`` over the scenario bounds, endpoints included;
* I_hat: the ``k`` (default 8) nearest observations under d^2 = dH^2 + dE^2 / e_scale (default 100),
  weights 1 / d^power (power 2); a reference point that coincides with an observation (d^2 <= 1e-12)
  takes that observation's value (the first one, if several coincide); with no observations I_hat = 0;
  with fewer than k observations all of them are used.

Everything is vectorised over reference points.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

EXACT_D2 = 1e-12


def reference_grid(h_range, e_range, n: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """The n x n reference grid (flattened, H-major) over the scenario bounds, endpoints included."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    Hs = np.linspace(float(h_range[0]), float(h_range[1]), n)
    Es = np.linspace(float(e_range[0]), float(e_range[1]), n)
    HH, EE = np.meshgrid(Hs, Es, indexing="ij")
    return HH.ravel(), EE.ravel()


def idw_estimate(H_obs, E_obs, I_obs, H_ref, E_ref, *, k: int = 8, power: float = 2.0,
                 e_scale: float = 100.0) -> np.ndarray:
    """Inverse-distance estimate at the reference points from the k nearest raw observations."""
    H_obs = np.asarray(H_obs, float).reshape(-1)
    E_obs = np.asarray(E_obs, float).reshape(-1)
    I_obs = np.asarray(I_obs, float).reshape(-1)
    H_ref = np.asarray(H_ref, float).reshape(-1)
    E_ref = np.asarray(E_ref, float).reshape(-1)
    if not (len(H_obs) == len(E_obs) == len(I_obs)):
        raise ValueError(f"observation arrays differ in length: {len(H_obs)}, {len(E_obs)}, {len(I_obs)}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    n = len(I_obs)
    if n == 0:
        return np.zeros(len(H_ref))
    d2 = (H_ref[:, None] - H_obs[None, :]) ** 2 + (E_ref[:, None] - E_obs[None, :]) ** 2 / e_scale
    kk = min(k, n)
    if kk < n:
        idx = np.argpartition(d2, kk - 1, axis=1)[:, :kk]
    else:
        idx = np.broadcast_to(np.arange(n), (len(H_ref), n))
    dk = np.take_along_axis(d2, idx, axis=1)
    Ik = I_obs[idx]
    exact = dk <= EXACT_D2
    hit = exact.any(axis=1)
    wts = 1.0 / np.maximum(dk, EXACT_D2) ** (power / 2.0)
    est = np.sum(wts * Ik, axis=1) / np.sum(wts, axis=1)
    if hit.any():
        # the first coinciding observation (lowest index) gives the value
        big = np.where(exact, idx, n)
        first = big.min(axis=1)
        est = np.where(hit, I_obs[np.minimum(first, n - 1)], est)
    return est


def reconstruction_error(H_obs, E_obs, I_obs, I_true_ref, H_ref, E_ref, *, k: int = 8, power: float = 2.0,
                         e_scale: float = 100.0) -> float:
    """err = sum |I_hat - I| * I / (sum I^2 + 1e-12) on the reference grid, both clipped at >= 0."""
    est = np.maximum(idw_estimate(H_obs, E_obs, I_obs, H_ref, E_ref, k=k, power=power, e_scale=e_scale), 0.0)
    tru = np.maximum(np.asarray(I_true_ref, float).reshape(-1), 0.0)
    if len(tru) != len(est):
        raise ValueError(f"I_true_ref has {len(tru)} values for {len(est)} reference points")
    return float(np.sum(np.abs(est - tru) * tru) / (np.sum(tru * tru) + 1e-12))


class BlindScorer:
    """The scorer bound to one scenario: reference grid and true intensities computed once."""

    def __init__(self, truth: Callable[[np.ndarray, np.ndarray], np.ndarray], h_range, e_range, *, n: int = 30,
                 k: int = 8, power: float = 2.0, e_scale: float = 100.0):
        self.H_ref, self.E_ref = reference_grid(h_range, e_range, n)
        self.I_ref = np.asarray(truth(self.H_ref, self.E_ref), float).reshape(-1)
        self.k, self.power, self.e_scale = k, power, e_scale

    def __call__(self, H_obs, E_obs, I_obs) -> float:
        return reconstruction_error(H_obs, E_obs, I_obs, self.I_ref, self.H_ref, self.E_ref, k=self.k,
                                    power=self.power, e_scale=self.e_scale)
