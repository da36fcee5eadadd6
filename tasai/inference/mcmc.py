"""The escalation stage: an affine-invariant ensemble MCMC (emcee) over a model's free parameters.

The target is exp(-chi2(θ)/2) inside the bounds (flat prior on the box, zero outside).  Walkers start in
a Gaussian ball from the Laplace fit (covariance-shaped, reflected into the bounds), the first
``burn`` fraction of steps is discarded, and the chain summary (mean, std, covariance, 5/95 % quantiles,
acceptance, best sample) replaces the Laplace covariance.  With ``vectorized=True`` the χ² function takes
the whole walker set (W, p) and returns (W,), and emcee calls it once per half-ensemble update
(``vectorize=True``) instead of once per walker; the proposals and the chain are the same either way.  emcee is the ``mcmc`` extra: if it is missing
while escalation is enabled, :func:`require_emcee` raises :class:`tasai.errors.MissingDependencyError`.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from tasai.errors import MissingDependencyError
from tasai.interrupt import deferred


def require_emcee():
    try:
        import emcee  # noqa: F401
    except ImportError:
        raise MissingDependencyError(
            "inference.mcmc = true needs 'emcee' (part of tasai's base install: pip install emcee); "
            "install it or set inference.mcmc = false") from None
    return emcee


def _reflect(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    span = hi - lo
    y = np.mod(x - lo, 2 * span)
    y = np.where(y > span, 2 * span - y, y)
    return lo + np.clip(y, 1e-9 * span, span * (1 - 1e-9))


def run_mcmc(chi2_fn: Callable[[np.ndarray], float | np.ndarray], x0: np.ndarray, cov0: np.ndarray,
             lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator, n_walkers: int, n_steps: int,
             burn: float = 0.5, vectorized: bool = False) -> dict:
    """Sample exp(-chi2/2) on the open box (lo, hi).  ``chi2_fn(theta)`` takes one parameter vector (p,), or
    with ``vectorized=True`` a walker set (W, p) and returns (W,) values (non-finite = rejected)."""
    emcee = require_emcee()
    p = len(x0)
    n_walkers = max(int(n_walkers), 2 * p + 2)
    if n_walkers % 2:
        n_walkers += 1
    cov0 = 0.5 * (cov0 + cov0.T)
    try:
        L = np.linalg.cholesky(cov0 + 1e-18 * np.eye(p))
    except np.linalg.LinAlgError:
        L = np.diag(np.sqrt(np.maximum(np.diag(cov0), 1e-18)))
    start = x0[None, :] + rng.standard_normal((n_walkers, p)) @ L.T
    start = _reflect(start, lo, hi)

    def logp(theta):
        if np.any(theta <= lo) or np.any(theta >= hi):
            return -np.inf
        c = chi2_fn(theta)
        return -0.5 * c if np.isfinite(c) else -np.inf

    def logp_set(thetas):
        thetas = np.atleast_2d(np.asarray(thetas, float))
        inside = np.all((thetas > lo) & (thetas < hi), axis=1)
        out = np.full(len(thetas), -np.inf)
        if inside.any():
            c = np.asarray(chi2_fn(thetas[inside]), float).reshape(-1)
            if len(c) != int(inside.sum()):
                raise ValueError(f"vectorized chi2_fn returned {len(c)} values for {int(inside.sum())} walkers")
            out[inside] = np.where(np.isfinite(c), -0.5 * c, -np.inf)
        return out

    seed = int(rng.integers(0, 2 ** 31 - 1))
    state = np.random.RandomState(seed)  # emcee's own stream, seeded from the run's Generator
    if vectorized:
        sampler = emcee.EnsembleSampler(n_walkers, p, logp_set, vectorize=True)
    else:
        sampler = emcee.EnsembleSampler(n_walkers, p, logp)
    sampler.random_state = state.get_state()
    # step by step (the same chain as sampler.run_mcmc): an interrupt waits for the step in progress and
    # is raised here, not inside emcee, whose likelihood wrapper would print its arguments on the way out
    steps = sampler.sample(start, iterations=int(n_steps), progress=False)
    while True:
        with deferred():
            if next(steps, None) is None:
                break
    nb = int(burn * n_steps)
    chain = sampler.get_chain(discard=nb, flat=True)
    lp = sampler.get_log_prob(discard=nb, flat=True)
    ok = np.isfinite(lp)
    chain, lp = chain[ok], lp[ok]
    ib = int(np.argmax(lp))
    return {
        "mean": chain.mean(axis=0),
        "std": chain.std(axis=0, ddof=1),
        "cov": np.atleast_2d(np.cov(chain, rowvar=False)),
        "q05": np.quantile(chain, 0.05, axis=0),
        "q95": np.quantile(chain, 0.95, axis=0),
        "best": chain[ib],
        "best_chi2": float(-2 * lp[ib]),
        "acceptance": float(np.mean(sampler.acceptance_fraction)),
        "n_samples": int(len(chain)),
        "n_walkers": n_walkers,
        "n_steps": int(n_steps),
    }
