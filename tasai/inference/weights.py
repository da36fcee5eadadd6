"""Model weights from AIC (paper section 3.3).

    AIC_k = chi2_k + 2 p_k            (p_k = number of free parameters actually fitted)
    w_k  ∝ exp(-AIC_k / 2) * P(M_k)   (P normalised over the candidate models)

The evidence ratio is w_leader / w_runner_up (capped at :data:`RATIO_CAP` so it stays a finite JSON
number), the entropy is the natural-log Shannon entropy of the weights with each weight floored at
1e-12 (the floored values are *not* renormalised), and the margin is p1 - p2.  A single model has no
runner-up: its ratio is :data:`RATIO_CAP` and its margin 1.
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

RATIO_CAP = 1e300
ENTROPY_FLOOR = 1e-12


def aic(chi2: float, p: int) -> float:
    return float(chi2) + 2.0 * int(p)


def model_weights(aics: Mapping[str, float], priors: Mapping[str, float]) -> dict[str, float]:
    """Normalised posterior weights; priors are renormalised over the models given."""
    names = list(aics)
    if not names:
        return {}
    pri = np.array([float(priors[n]) for n in names])
    if np.any(pri <= 0) or not np.all(np.isfinite(pri)):
        raise ValueError(f"model priors must be positive and finite, got {dict(zip(names, pri))}")
    a = np.array([float(aics[n]) for n in names])
    logw = -0.5 * np.where(np.isfinite(a), a, np.inf) + np.log(pri / pri.sum())
    if not np.any(np.isfinite(logw)):
        logw = np.log(pri / pri.sum())  # every model failed: fall back to the priors, not NaN
    m = np.max(logw)
    w = np.exp(logw - m)
    w /= w.sum()
    return dict(zip(names, map(float, w)))


def rank(weights: Mapping[str, float]) -> list[str]:
    """Model names, highest weight first (ties keep declaration order)."""
    names = list(weights)
    return sorted(names, key=lambda n: (-weights[n], names.index(n)))


def log10_odds(aics: Mapping[str, float], priors: Mapping[str, float]) -> dict[str, float]:
    """Per model, log10 of its posterior odds w_i / (1 - w_i) = w_i / sum_{j != i} w_j, in log space (exact
    where the weights round to 0 or 1); +-inf for a lone model or a failed fit."""
    names = list(aics)
    if not names:
        return {}
    pri = np.array([float(priors[n]) for n in names])
    a = np.array([float(aics[n]) for n in names])
    logw = -0.5 * np.where(np.isfinite(a), a, np.inf) + np.log(pri / pri.sum())
    out = {}
    for i, n in enumerate(names):
        rest = np.delete(logw, i)
        lr = np.logaddexp.reduce(rest) if len(rest) else -np.inf
        out[n] = float((logw[i] - lr) / math.log(10.0)) if np.isfinite(logw[i]) or np.isfinite(lr) else float("nan")
    return out


def evidence_ratio(aics: Mapping[str, float], priors: Mapping[str, float], leader: str,
                   runner_up: str | None) -> float:
    """w_leader / w_runner_up computed in log space (exact even when the weights underflow)."""
    if runner_up is None:
        return RATIO_CAP
    tot = sum(float(priors[n]) for n in aics)
    la = -0.5 * aics[leader] + math.log(priors[leader] / tot)
    lb = -0.5 * aics[runner_up] + math.log(priors[runner_up] / tot)
    d = la - lb
    if not math.isfinite(d):
        return RATIO_CAP if (d > 0 or math.isnan(d)) else 0.0
    return float(min(math.exp(min(d, 700.0)), RATIO_CAP))


def log_evidence_ratio(aics: Mapping[str, float], priors: Mapping[str, float], leader: str,
                       runner_up: str | None) -> float:
    """ln(w_leader / w_runner_up), uncapped (inf without a runner-up)."""
    if runner_up is None:
        return math.inf
    tot = sum(float(priors[n]) for n in aics)
    return float((-0.5 * aics[leader] + math.log(priors[leader] / tot))
                 - (-0.5 * aics[runner_up] + math.log(priors[runner_up] / tot)))


def entropy(weights: Mapping[str, float]) -> float:
    w = np.maximum(np.array(list(weights.values()), float), ENTROPY_FLOOR)
    return float(-np.sum(w * np.log(w)))


def margin(weights: Mapping[str, float]) -> float:
    v = sorted(weights.values(), reverse=True)
    if not v:
        return 0.0
    return float(v[0] - (v[1] if len(v) > 1 else 0.0))


#: evidence ratios above 10^LOG10_TEXT_CAP are written "log10 ratio > 10" in text (the JSON keeps the float)
LOG10_TEXT_CAP = 10.0


def ratio_text(log_ratio: float | None, cap: float = LOG10_TEXT_CAP) -> str:
    """The evidence ratio for people: ``log10 ratio 2.31`` or, beyond ``cap``, ``log10 ratio > 10`` - never
    1.09e+259.  ``log_ratio`` is the natural log (:func:`log_evidence_ratio`); None or +inf: no runner-up."""
    if log_ratio is None or (isinstance(log_ratio, float) and math.isnan(log_ratio)):
        return "no runner-up"
    if math.isinf(log_ratio):
        return "no runner-up" if log_ratio > 0 else f"log10 ratio < -{cap:g}"
    x = float(log_ratio) / math.log(10.0)
    if x > cap:
        return f"log10 ratio > {cap:g}"
    if x < -cap:
        return f"log10 ratio < -{cap:g}"
    return f"log10 ratio {x:.2f}"


def ratio_text_of(ratio=None, log10_ratio=None) -> str:
    """:func:`ratio_text` from what a record holds: a log10 ratio when given (exact), else the (capped) float
    ratio; ``RATIO_CAP`` means beyond any cap."""
    if isinstance(log10_ratio, (int, float)) and math.isfinite(log10_ratio):
        return ratio_text(float(log10_ratio) * math.log(10.0))
    if not isinstance(ratio, (int, float)) or ratio != ratio:
        return "n/a"
    if ratio <= 0:
        return f"log10 ratio < -{LOG10_TEXT_CAP:g}"
    if ratio >= RATIO_CAP:
        return f"log10 ratio > {LOG10_TEXT_CAP:g}"
    return ratio_text(math.log(ratio))
