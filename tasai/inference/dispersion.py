"""Fitting candidate models to measured mode energies (a dispersion table) instead of intensities.

Each measured energy E_i +- sigma_i at Q_i is matched to one model mode: at every distinct Q the measured
energies and the model modes that carry weight there (weight >= ``min_weight`` x the largest weight at that
Q; folded copies of a supercell carry none) are paired one to one by the assignment that minimises
sum ((E_i - omega_j) / sigma_i)^2 (Hungarian algorithm, as SpinW's ``fitspec`` and Sunny's band loss pair
data and bands), except points that name their mode (``mode``, 1 = the lowest such mode).  A Q with more
measured energies than modes pairs the surplus with the nearest mode.  The pairing is redone at every
evaluation, so the fit may move a point from one branch to another.

The statistic is chi2 = sum ((omega_assigned - E) / sigma)^2; the fit, its covariance and the model weights
use the same machinery as intensity fits: multi-start local fits (:func:`tasai.inference.fitting
.fit_from_starts`, starts from :func:`~tasai.inference.fitting.draw_starts`: the parameters' priors or
uniform in their bounds, from the run's seed, plus the config's start values), the Laplace covariance with
the weak prior curvature and bound handling of :func:`tasai.inference.laplace.laplace_cov` (the gradient
d omega / d theta by central differences with the pairing held), AIC = chi2 + 2 p and the weights,
evidence ratio and ranking of :class:`tasai.inference.engine.InferenceState`.  The nuisance parameters
(amplitude, background) do not move mode energies and stay fixed.
"""
from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment

from tasai.inference.engine import CandidateModel, FitResult, InferenceState
from tasai.inference.fitting import draw_starts, fit_from_starts
from tasai.inference.laplace import laplace_cov, pinned
from tasai.inference.weights import aic
from tasai.physics.observation import NUISANCE


def _groups(hkl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distinct Q rows, index of each point's Q)."""
    key = np.round(np.asarray(hkl, float), 6)
    uq, inv = np.unique(key, axis=0, return_inverse=True)
    return uq, inv.reshape(-1)


def assign(E: np.ndarray, sigma: np.ndarray, mode: np.ndarray, inv: np.ndarray, energies: np.ndarray,
           weights: np.ndarray, min_weight: float = 1e-3) -> np.ndarray:
    """The model mode (column of ``energies``, shape (n_q, n_modes)) each point is paired with; -1 where
    no mode carries weight.  See the module doc for the rule."""
    out = np.full(len(E), -1, int)
    for g in range(energies.shape[0]):
        pts = np.flatnonzero(inv == g)
        w = weights[g]
        vis = np.flatnonzero(w >= min_weight * max(float(np.max(w)), 1e-300)) if w.size else np.zeros(0, int)
        if vis.size == 0:
            continue
        vis = vis[np.argsort(energies[g, vis], kind="stable")]
        free_modes = list(vis)
        todo = []
        for i in pts:
            if mode[i] > 0:
                j = vis[min(mode[i], len(vis)) - 1]
                out[i] = j
                if j in free_modes:
                    free_modes.remove(j)
            else:
                todo.append(i)
        if not todo:
            continue
        cols = np.array(free_modes if free_modes else list(vis))
        cost = ((E[todo][:, None] - energies[g, cols][None, :]) / sigma[todo][:, None]) ** 2
        if len(todo) <= len(cols):
            r, c = linear_sum_assignment(cost)
            out[np.asarray(todo)[r]] = cols[c]
        else:   # more measured energies than modes: one to one as far as it goes, the rest to the nearest
            r, c = linear_sum_assignment(cost.T)
            done = set()
            for ci, ri in zip(r, c):
                out[todo[ri]] = cols[ci]
                done.add(ri)
            for ri, i in enumerate(todo):
                if ri not in done:
                    out[i] = cols[int(np.argmin(cost[ri]))]
    return out


class DispersionFit:
    """Fits of every candidate model to one dispersion table (arrays ``hkl``, ``E``, ``sigma``, ``mode``)."""

    def __init__(self, models: list[CandidateModel], hkl, E, sigma, mode=None, *, rng: np.random.Generator,
                 n_starts: int = 6, max_nfev: int = 400, bound_tol: float = 1e-3, min_weight: float = 1e-3,
                 bound_penalty: bool = False):
        self.models = models
        self.hkl = np.asarray(hkl, float).reshape(-1, 3)
        self.E = np.asarray(E, float).reshape(-1)
        self.sigma = np.asarray(sigma, float).reshape(-1)
        self.mode = np.zeros(len(self.E), int) if mode is None else np.asarray(mode, int).reshape(-1)
        self.uq, self.inv = _groups(self.hkl)
        self.rng = rng
        self.n_starts = int(n_starts)
        self.max_nfev = int(max_nfev)
        self.bound_tol = float(bound_tol)
        self.min_weight = float(min_weight)
        self.bound_penalty = bool(bound_penalty)

    # ---- one model
    def _free(self, m: CandidateModel) -> list[str]:
        return [p for p in m.free if p not in NUISANCE]

    def _params(self, m: CandidateModel, free: list[str], x) -> dict[str, float]:
        out = dict(m.fixed)
        for p in m.free:                       # nuisance parameters the config frees: their start / midpoint
            if p not in free:
                lo, hi = m.bounds[p]
                out[p] = float(m.start.get(p, 0.5 * (lo + hi)))
        out.update(dict(zip(free, map(float, x))))
        return out

    def modes(self, m: CandidateModel, p: dict[str, float]):
        md = m.obs.model.modes(p, self.uq)
        return np.asarray(md.energies, float), np.asarray(md.weights, float)

    def assigned(self, m: CandidateModel, p: dict[str, float], pairing: np.ndarray | None = None):
        """(model energy paired with each point, the pairing); NaN where no mode carries weight."""
        e, w = self.modes(m, p)
        if pairing is None:
            pairing = assign(self.E, self.sigma, self.mode, self.inv, e, w, self.min_weight)
        om = np.where(pairing >= 0, e[self.inv, np.maximum(pairing, 0)], np.nan)
        return om, pairing

    def fit_model(self, m: CandidateModel) -> FitResult:
        t0 = time.perf_counter()
        free = self._free(m)
        lo = np.array([m.bounds[p][0] for p in free], float)
        hi = np.array([m.bounds[p][1] for p in free], float)
        pm = np.array([m.prior_mean.get(p, np.nan) for p in free], float)
        ps = np.array([m.prior_sigma.get(p, np.nan) for p in free], float)
        n = len(self.E)

        def resid(x):
            try:
                om, _ = self.assigned(m, self._params(m, free, x))
            except Exception:   # noqa: BLE001 - a parameter set the backend refuses (unstable order): failed
                return np.full(n, np.nan)
            return (om - self.E) / self.sigma

        starts = draw_starts(self.rng, self.n_starts, lo, hi, pm, ps)
        hint = np.array([m.start.get(p, 0.5 * (a + b)) for p, a, b in zip(free, lo, hi)], float)
        starts = np.vstack([hint[None, :], starts]) if free else np.zeros((1, 0))
        if free:
            best, nfev = fit_from_starts(resid, free, starts, lo, hi, self.max_nfev)
            x, chi2, ok = best.x, best.chi2, best.success or math.isfinite(best.chi2)
        else:
            r = resid(np.zeros(0))
            x, chi2, ok, nfev = np.zeros(0), float(r @ r) if np.all(np.isfinite(r)) else math.inf, True, 1
        p_fit = self._params(m, free, x)
        G = np.zeros((n, len(free)))
        if free and math.isfinite(chi2):
            _, pairing = self.assigned(m, p_fit)
            span = hi - lo
            for k in range(len(free)):
                h = 1e-5 * span[k]
                xp, xm = x.copy(), x.copy()
                xp[k] = min(x[k] + h, hi[k])
                xm[k] = max(x[k] - h, lo[k])
                ep, _ = self.assigned(m, self._params(m, free, xp), pairing)
                em, _ = self.assigned(m, self._params(m, free, xm), pairing)
                G[:, k] = (ep - em) / (xp[k] - xm[k])
            G = np.nan_to_num(G)
        cov, pin = laplace_cov(G, self.sigma, x, lo, hi, tol=self.bound_tol, prior_sigma=ps)
        se = np.sqrt(np.maximum(np.diag(cov), 0.0)) if free else np.zeros(0)
        dof = max(n - len(free), 1)
        res = FitResult(values={k: float(v) for k, v in p_fit.items()}, stderr={p: float(s) for p, s in zip(free, se)}, cov=cov, free=list(free), chi2=float(chi2),
                        n=n, redchi=float(chi2) / dof, aic=aic(chi2, len(free)) if math.isfinite(chi2) else math.inf,
                        at_bounds=[p for p, b in zip(free, pinned(x, lo, hi, self.bound_tol)) if b] if free else [],
                        method="laplace", success=bool(ok and math.isfinite(chi2)), nfev=int(nfev),
                        ms=1e3 * (time.perf_counter() - t0), statistic="chi2")
        res.quality = {"expected_chi2": float(dof), "sd_chi2": float(math.sqrt(2 * dof)),
                       "unassigned": int(np.sum(~np.isfinite(resid(x)))) if math.isfinite(chi2) else n}
        return res

    def fit(self, progress: Callable[[str], None] | None = None) -> InferenceState:
        fits = {}
        for m in self.models:
            fits[m.name] = self.fit_model(m)
            if progress is not None:
                f = fits[m.name]
                progress(f"{m.name}: chi2 = {f.chi2:.4g} for {f.n} energies, {len(f.free)} free parameters")
        return InferenceState(fits, self.models, bound_penalty=self.bound_penalty)
