"""Weighted least-squares fits with lmfit (Levenberg-Marquardt for interior starts, trust-region reflective
least squares with native bounds for starts near a bound or under-determined problems).

:func:`fit_from_starts` runs one local fit per start vector and keeps the lowest chi2.  Start vectors are
made by :func:`draw_starts` from each parameter's prior (N(prior_mean, prior_sigma) clipped into the
bounds when the config gives a prior, else uniform in the bounds) with the run's Generator - never from
the truth.  Residuals are (I - model)/sigma; a non-finite model value is a failed evaluation (lmfit
stops), never a numerical penalty.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np


@dataclass
class LocalFit:
    x: np.ndarray
    chi2: float
    nfev: int
    success: bool


def draw_starts(rng: np.random.Generator, n: int, lo: np.ndarray, hi: np.ndarray,
                prior_mean: np.ndarray, prior_sigma: np.ndarray) -> np.ndarray:
    """(n, p) start vectors strictly inside the bounds."""
    p = len(lo)
    if n <= 0 or p == 0:
        return np.zeros((0, p))
    span = hi - lo
    u = lo + span * rng.uniform(0.02, 0.98, size=(n, p))
    has = np.isfinite(prior_mean) & np.isfinite(prior_sigma)
    g = prior_mean + prior_sigma * rng.standard_normal((n, p))
    x = np.where(has[None, :], g, u)
    return np.clip(x, lo + 1e-3 * span, hi - 1e-3 * span)


def _inside(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    span = hi - lo
    return np.clip(x, lo + 1e-6 * span, hi - 1e-6 * span)


def local_fit(resid: Callable[[np.ndarray], np.ndarray], names: Sequence[str], x0: np.ndarray,
              lo: np.ndarray, hi: np.ndarray, max_nfev: int) -> LocalFit:
    import lmfit

    names = list(names)
    params = lmfit.Parameters()
    x0 = _inside(np.asarray(x0, float), lo, hi)
    # lmfit parameter names must be identifiers; map ours to p0, p1, ...
    keys = [f"p{i}" for i in range(len(names))]
    for k, v, a, b in zip(keys, x0, lo, hi):
        params.add(k, value=float(v), min=float(a), max=float(b))

    def fcn(pars):
        v = pars.valuesdict()
        r = resid(np.fromiter((v[k] for k in keys), float, len(keys)))
        if not np.all(np.isfinite(r)):
            return np.full_like(r, 1e150) if r.size else r
        return r

    import warnings
    try:
        # MINPACK Levenberg-Marquardt (lmfit's bound transform) is the fastest for interior optima with at
        # least as many points as parameters; trust-region reflective (scipy least_squares) handles bounds
        # natively, so a start on or near a bound converges in a few steps (LM's sine transform crawls
        # there, ~400 evaluations), and it allows under-determined fits
        n_res = len(resid(x0))
        span = hi - lo
        near = np.any((x0 - lo <= 1e-2 * span) | (hi - x0 <= 1e-2 * span))
        method = "leastsq" if (n_res >= len(keys) and not near) else "least_squares"
        with warnings.catch_warnings():  # lmfit's own covariance of a degenerate fit warns; we compute ours
            warnings.simplefilter("ignore", RuntimeWarning)
            out = lmfit.minimize(fcn, params, method=method, max_nfev=int(max_nfev), calc_covar=False)
        x = np.array([out.params[k].value for k in keys])
        r = resid(x)
        chi2 = float(r @ r) if np.all(np.isfinite(r)) else np.inf
        return LocalFit(x, chi2, int(out.nfev), bool(out.success) and np.isfinite(chi2))
    except (ValueError, FloatingPointError, np.linalg.LinAlgError):
        r = resid(x0)
        chi2 = float(r @ r) if np.all(np.isfinite(r)) else np.inf
        return LocalFit(x0, chi2, 1, False)


def fit_from_starts(resid: Callable[[np.ndarray], np.ndarray], names: Sequence[str], starts: np.ndarray,
                    lo: np.ndarray, hi: np.ndarray, max_nfev: int) -> tuple[LocalFit, int]:
    """Best local fit over the start rows, and the total number of function evaluations."""
    best: LocalFit | None = None
    nfev = 0
    for x0 in np.atleast_2d(starts):
        f = local_fit(resid, names, x0, lo, hi, max_nfev)
        nfev += f.nfev
        if best is None or f.chi2 < best.chi2:
            best = f
    assert best is not None
    return best, nfev
