"""The likelihood of a measurement: Poisson (with a systematic floor) where the counts are known, Gaussian
where they are not.

Notation per point i: ``n`` the raw detector counts, ``e`` the *exposure* (counts per unit of intensity:
intensity = counts / e; for a timed count e = count time x counts_per_unit, for a monitor count the monitor
in the units the intensity is normalised to), ``I(θ)`` the model intensity, ``μ = e·I(θ)`` the expected
counts and ``s`` the fractional systematic (``inference.systematic``, default the instrument's
``noise.systematic``).

**The model.**  The rate a point sees is the model's times a systematic factor g with mean 1 and variance
s² (an imperfect normalisation, sample-environment drift, the model's own imperfection), drawn
independently per point from a Gamma distribution; given g the counts are Poisson(g·μ).  Integrating g out
gives the negative-binomial law with mean μ and shape k = 1/s²:

    P(n | μ) = Γ(n+k) / (Γ(k) n!) · (μ/(μ+k))^n · (k/(μ+k))^k,        Var n = μ + s²μ².

Its limits are the ones a facility scientist expects: s = 0 is exactly Poisson (k → ∞); at low counts
(μ ≪ 1/s²) the Poisson term dominates; at high counts the relative error tends to s, the same variance as
the Gaussian σ² = σ_P² + (s·I)² that the instrument reports.  (A Gaussian of that variance would keep
Neyman's low-count bias; a Poisson likelihood with the systematic added to σ only has no likelihood.)

**The statistic** is the deviance, minus twice the log-likelihood ratio to the saturated model (μ = n):

    d_i = 2 [ n ln(n/μ) - (n + k) ln((n + k)/(μ + k)) ]           (NB; n ln(n/μ) = 0 at n = 0)
    d_i = 2 [ μ - n + n ln(n/μ) ]                                 (s = 0: Poisson, the Cash statistic)

so D = Σ d_i differs from -2 ln L by a constant of the data only: differences of D between models and
parameter values are exact log-likelihood differences (AIC weights, MCMC, the fit), and D is χ²-like at
high counts.  Points without counts keep the Gaussian term ((I_obs - I(θ))/σ)².  The fit minimises the sum
of squares of the *signed deviance residuals* r_i = sign(n - μ) √d_i (least squares on these is exact
maximum likelihood), computed in a form that does not cancel near n = μ.

**Fisher information** (Laplace covariance, the planner): the expected information of one point about θ is
(∂μ/∂θ)² / Var n, i.e. Gaussian with σ_F² = I/e + (s·I)², evaluated at the fitted (or predicted) I, with
the expected counts floored at 1 (the same rule as :func:`tasai.physics.noise.predict_sigma`, so a point
predicted empty never carries unbounded weight).

Everything is vectorised over points and, for the walker-set objective, over parameter vectors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["CountData", "deviance", "signed_residuals", "expected_deviance", "infer_exposure",
           "MU_FLOOR", "LIKELIHOODS"]

#: expected counts below this are raised to it (a model predicting exactly 0 where counts were seen would
#: give an infinite deviance; 1e-9 counts keeps it finite and still rejects such a model by ~40 per count)
MU_FLOOR = 1e-9
LIKELIHOODS = ("auto", "poisson", "gaussian")


def _h(z: np.ndarray) -> np.ndarray:
    """z - ln(1 + z), >= 0, accurate for small z (log1p)."""
    return z - np.log1p(z)


def deviance(n, mu, systematic=0.0) -> np.ndarray:
    """Per-point deviance d(n | μ) of the Poisson (``systematic`` = 0) or negative-binomial (shape 1/s²)
    law; broadcasts over any leading axes of ``mu``."""
    n = np.asarray(n, float)
    mu = np.maximum(np.asarray(mu, float), MU_FLOOR)
    s2 = np.asarray(systematic, float) ** 2
    pos = n > 0
    nn = np.where(pos, n, 1.0)
    delta = mu - n
    # n ln(n/μ) - n + μ = n h((μ - n)/n); at n = 0 it is μ
    a = np.where(pos, nn * _h(delta / nn), mu)
    if np.all(s2 == 0):
        return np.maximum(2.0 * a, 0.0)
    k = np.where(s2 > 0, 1.0 / np.where(s2 > 0, s2, 1.0), np.inf)
    kf = np.where(np.isfinite(k), k, 1.0)
    # (n + k) h((μ - n)/(n + k)): the part the systematic takes away (0 as k -> inf)
    b = np.where(np.isfinite(k), (n + kf) * _h(delta / (n + kf)), 0.0)
    return np.maximum(2.0 * (a - b), 0.0)


def signed_residuals(n, mu, systematic=0.0) -> np.ndarray:
    """sign(n - μ) √d: their sum of squares is the deviance."""
    mu = np.maximum(np.asarray(mu, float), MU_FLOOR)
    return np.sign(np.asarray(n, float) - mu) * np.sqrt(deviance(n, mu, systematic))


_EXP_GRID: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


def _expected_table():
    """Mean and variance of the Poisson deviance of one point, on a log grid of μ (exact sums over n)."""
    global _EXP_GRID
    if _EXP_GRID is None:
        from scipy.stats import poisson
        mus = np.geomspace(1e-4, 60.0, 500)
        nmax = int(60 + 12 * math.sqrt(60) + 30)
        n = np.arange(nmax + 1, dtype=float)
        P = poisson.pmf(n[None, :], mus[:, None])
        d = deviance(n[None, :], mus[:, None])
        m = np.sum(P * d, axis=1)
        v = np.sum(P * d * d, axis=1) - m * m
        _EXP_GRID = (mus, m, v)
    return _EXP_GRID


def expected_deviance(mu) -> tuple[np.ndarray, np.ndarray]:
    """(mean, variance) of the Poisson deviance of a point with expected counts μ (exact to ~1e-4 below 60
    counts from a tabulated sum over n; above, the asymptotic 1 + 1/(6μ) and 2).  At μ = 1 the mean is
    1.15, at 0.1 it is 0.43: a low-count fit's deviance per point is not expected to be 1."""
    mu = np.asarray(mu, float)
    mus, m, v = _expected_table()
    lm = np.log(np.clip(mu, mus[0], mus[-1]))
    mean = np.interp(lm, np.log(mus), m)
    var = np.interp(lm, np.log(mus), v)
    hi = mu > mus[-1]
    mean = np.where(hi, 1.0 + 1.0 / (6.0 * np.maximum(mu, 1.0)), mean)
    var = np.where(hi, 2.0, var)
    return mean, var


def infer_exposure(counts, intensity, count_time) -> np.ndarray:
    """Exposures (counts per unit intensity) of records that do not state one (run logs and files written
    before the field existed): counts / intensity where both are > 0; a point with 0 counts gets
    ``rate x count_time`` when every point with counts shows the same rate = exposure / count time (to 1e-6,
    i.e. one normalisation per second); otherwise NaN (that point stays on the Gaussian path)."""
    n = np.asarray(counts, float)
    I = np.asarray(intensity, float)
    t = np.asarray(count_time, float)
    ok = np.isfinite(n) & np.isfinite(I) & (n > 0) & (I > 0)
    e = np.full(n.shape, np.nan)
    e[ok] = n[ok] / I[ok]
    timed = np.isfinite(n) & (n >= 0) & np.isfinite(t) & (t > 0)
    if ok.any() and np.all(timed[ok]):
        rate = e[ok] / t[ok]
        r0 = float(np.median(rate))
        if np.all(np.abs(rate - r0) <= 1e-6 * r0):
            # one normalisation per second: the rate rounded to 12 digits (undoes the round-off of the stored
            # intensities, so a run's own file gives the run's exposures back exactly) for every timed point
            r0 = float(f"{r0:.12g}")
            e = np.where(timed & (ok | (n == 0)), r0 * t, e)
    return e


@dataclass
class CountData:
    """What the likelihood needs of a data set: per point the Gaussian pair (I_obs, σ) and, where known, the
    raw counts and exposure.  ``poisson`` marks the points on the count path."""
    I: np.ndarray
    sigma: np.ndarray
    counts: np.ndarray
    exposure: np.ndarray
    systematic: float
    poisson: np.ndarray

    @classmethod
    def build(cls, I, sigma, counts=None, exposure=None, systematic: float = 0.0,
              likelihood: Literal["auto", "poisson", "gaussian"] = "auto") -> "CountData":
        I = np.asarray(I, float).reshape(-1)
        sigma = np.asarray(sigma, float).reshape(-1)
        n = len(I)
        c = np.full(n, np.nan) if counts is None else np.asarray(counts, float).reshape(-1)
        e = np.full(n, np.nan) if exposure is None else np.asarray(exposure, float).reshape(-1)
        if len(c) != n or len(e) != n:
            raise ValueError(f"counts/exposure have {len(c)}/{len(e)} entries for {n} points")
        if likelihood not in LIKELIHOODS:
            raise ValueError(f"likelihood must be one of {LIKELIHOODS}, got {likelihood!r}")
        s = float(systematic)
        if not (math.isfinite(s) and s >= 0):
            raise ValueError(f"systematic must be a finite fraction >= 0, got {systematic!r}")
        known = np.isfinite(c) & (c >= 0) & np.isfinite(e) & (e > 0)
        if likelihood == "gaussian":
            known = np.zeros(n, bool)
        elif likelihood == "poisson" and not known.all():
            bad = int(np.flatnonzero(~known)[0])
            raise ValueError(f"inference.likelihood = 'poisson' needs counts and an exposure for every point; "
                             f"point {bad} has counts={c[bad]!r}, exposure={e[bad]!r}")
        return cls(I, sigma, np.where(known, c, 0.0), np.where(known, e, 1.0), s, known)

    def __len__(self) -> int:
        return len(self.I)

    @property
    def kind(self) -> str:
        """'poisson' (every point has counts), 'gaussian' (none) or 'mixed'."""
        if self.poisson.all() and len(self.I):
            return "poisson"
        return "gaussian" if not self.poisson.any() else "mixed"

    def extend(self, I, sigma) -> "CountData":
        """This data plus Gaussian points (I, σ) - hypothetical measurements without counts."""
        I = np.asarray(I, float).reshape(-1)
        k = len(I)
        return CountData(np.append(self.I, I), np.append(self.sigma, np.asarray(sigma, float).reshape(-1)),
                         np.append(self.counts, np.zeros(k)), np.append(self.exposure, np.ones(k)),
                         self.systematic, np.append(self.poisson, np.zeros(k, bool)))

    def subset(self, idx) -> "CountData":
        return CountData(self.I[idx], self.sigma[idx], self.counts[idx], self.exposure[idx], self.systematic,
                         self.poisson[idx])

    def residuals(self, model) -> np.ndarray:
        """Signed residuals (deviance on the count path, (I - model)/σ elsewhere); ``model`` is (..., n)."""
        model = np.asarray(model, float)
        g = (self.I - model) / self.sigma
        if not self.poisson.any():
            return g
        r = signed_residuals(self.counts, self.exposure * model, self.systematic)
        return np.where(self.poisson, r, g)

    def terms(self, model) -> np.ndarray:
        """Per-point contributions to the statistic (d_i or the Gaussian χ² term), (..., n)."""
        model = np.asarray(model, float)
        g = ((self.I - model) / self.sigma) ** 2
        if not self.poisson.any():
            return g
        return np.where(self.poisson, deviance(self.counts, self.exposure * model, self.systematic), g)

    def statistic(self, model) -> np.ndarray:
        """Deviance (+ Gaussian χ²) summed over the last axis; NaN/inf model values give inf."""
        t = self.terms(model)
        out = np.sum(t, axis=-1)
        return np.where(np.isfinite(out), out, np.inf)

    def fisher_sigma(self, model) -> np.ndarray:
        """σ of the expected Fisher information at ``model`` (see the module doc); the observed σ off the
        count path."""
        if not self.poisson.any():
            return self.sigma
        I = np.asarray(model, float)
        mu = np.maximum(self.exposure * np.maximum(I, 0.0), 1.0)
        sig = np.sqrt(mu / self.exposure ** 2 + (self.systematic * np.maximum(I, 0.0)) ** 2)
        return np.where(self.poisson, sig, self.sigma)

    def expected(self, model) -> tuple[float, float]:
        """(mean, variance) of the statistic at ``model`` if the model were true: each count point's exact
        Poisson deviance moments (the systematic, which lowers them, is not included: the range is that of
        pure counting noise), 1 and 2 per Gaussian point."""
        m = np.ones(len(self.I))
        v = np.full(len(self.I), 2.0)
        if self.poisson.any():
            mu = self.exposure * np.maximum(np.asarray(model, float), 0.0)
            pm, pv = expected_deviance(mu)
            m = np.where(self.poisson, pm, m)
            v = np.where(self.poisson, pv, v)
        return float(np.sum(m)), float(np.sum(v))


def record_counts(rec) -> tuple[float, float]:
    """(counts, exposure) of a measurement record (a :class:`tasai.messages.Measurement` or its dict) for the
    likelihood: the record's ``exposure`` when it gives one; (NaN, NaN) - no raw counts, the Gaussian path -
    (a facility reader's point carries it as ``source.norm.exposure``); (NaN, NaN) when it says ``exposure = None`` explicitly (a Gaussian-noise simulation, a table of intensities); and
    (counts, NaN) when the record predates the field (an old run log): the engine then infers the exposure
    from integer counts (:func:`infer_exposure`)."""
    if isinstance(rec, dict):
        has, e, c, src = "exposure" in rec, rec.get("exposure"), rec.get("counts"), rec.get("source")
    else:
        has, e, c, src = "exposure" in getattr(rec, "model_fields_set", ()), getattr(rec, "exposure", None), \
            getattr(rec, "counts", None), getattr(rec, "source", None)
    if e is None and isinstance(src, dict):      # a facility reader's point: source.norm.exposure
        norm = src.get("norm")
        if isinstance(norm, dict) and isinstance(norm.get("exposure"), (int, float)) and norm["exposure"] > 0:
            e = norm["exposure"]
    c = float("nan") if c is None else float(c)
    if e is not None:
        return c, float(e)
    return (float("nan"), float("nan")) if has else (c, float("nan"))
