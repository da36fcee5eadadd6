"""Laplace (local Gaussian) covariance at a weighted least-squares optimum, with bound handling.

With residuals r = (I - model)/sigma and J = dr/dθ = -(dI/dθ)/sigma, the Fisher matrix of the data is
F = JᵀJ = Gᵀ W G (W = diag 1/sigma²) and the Laplace covariance is F⁻¹.  Two corrections make it usable
in a loop that starts with very few points:

* **weak prior curvature** - we invert F + Σ0⁻¹, where Σ0 is diagonal with each parameter's prior
  variance (``prior_sigma``² when the config gives one, else the variance of a uniform over its bounds,
  (max - min)²/12).  Directions the data do not constrain then keep their prior width instead of a zero
  (pinv) or infinite variance; where the data dominate the correction is negligible.
* **parameters pinned at a bound** - a parameter within ``bound_tol`` x (max - min) of a bound is listed
  in ``at_bounds``.  Its Gaussian approximation is one-sided, so it is *excluded* from the joint
  covariance: the covariance of the other parameters is computed with it held fixed (conditional), its
  own variance is the one-sided curvature 1 / (F_kk + Σ0⁻¹_kk) (the curvature along that coordinate
  only), and its off-diagonal entries are 0.  Such fits are also an escalation trigger (MCMC).
"""
from __future__ import annotations

import numpy as np


def pinned(values: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float) -> np.ndarray:
    span = hi - lo
    return (values - lo <= tol * span) | (hi - values <= tol * span)


def prior_precision(lo: np.ndarray, hi: np.ndarray, prior_sigma: np.ndarray | None = None) -> np.ndarray:
    var = (hi - lo) ** 2 / 12.0
    if prior_sigma is not None:
        ps = np.asarray(prior_sigma, float)
        var = np.where(np.isfinite(ps) & (ps > 0), ps ** 2, var)
    return 1.0 / var


def laplace_cov(G: np.ndarray, sigma: np.ndarray, values: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                tol: float = 1e-3, prior_sigma: np.ndarray | None = None,
                joint: bool = False):
    """Covariance (p, p) and the boolean pinned mask (p,) from the intensity gradient G = dI/dθ (n, p).

    With ``joint=True`` also return the joint inverse (F + Σ0⁻¹)⁻¹ that ignores the bounds: the width of
    the curvature Gaussian along every direction, including the pinned ones (used for *planning*, where a
    parameter on a bound is an uncertain direction, not a known one)."""
    p = len(values)
    if p == 0:
        return (np.zeros((0, 0)), np.zeros(0, bool), np.zeros((0, 0))) if joint else (np.zeros((0, 0)), np.zeros(0, bool))
    A = G / np.asarray(sigma, float)[:, None]
    F = A.T @ A
    P = prior_precision(lo, hi, prior_sigma)
    H = F + np.diag(P)
    pin = pinned(values, lo, hi, tol)
    cov = np.zeros((p, p))
    f = ~pin
    if f.any():
        Hf = H[np.ix_(f, f)]
        cov[np.ix_(f, f)] = _inv_psd(Hf)
    for k in np.flatnonzero(pin):
        cov[k, k] = 1.0 / H[k, k]
    if joint:
        return cov, pin, (cov.copy() if not pin.any() else _inv_psd(H))
    return cov, pin


def _inv_psd(H: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive-definite matrix (eigen-decomposition; tiny eigenvalues clipped)."""
    H = 0.5 * (H + H.T)
    w, V = np.linalg.eigh(H)
    w = np.maximum(w, w.max() * 1e-14 if w.max() > 0 else 1e-300)
    return (V / w) @ V.T
