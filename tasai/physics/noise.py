"""The counting-noise model shared by the simulated instrument and the planner's σ prediction.

Notation: ``I`` is the true intensity (model units), ``t`` the count time (s), ``r = counts_per_unit``
(counts per second per unit intensity), ``s = systematic`` and ``floor`` the minimum σ.

``kind = "poisson"``
    counts ~ Poisson(max(I, 0) · r · t);  intensity = counts / (r·t);
    σ_P = sqrt(max(counts, 1)) / (r·t);  σ = max(sqrt(σ_P² + (s·intensity)²), floor).
    ``predict_sigma`` uses the expected counts max(I, 0)·r·t in place of the observed counts.

``kind = "gaussian"``
    σ_G²(x) = gaussian_var_slope · max(x, gaussian_ref_min) + gaussian_var_offset, or σ_G = gaussian_sigma
    when that is set; independent of the count time.
    intensity ~ N(I, σ_G²(I_ref))  (the draw: I_ref defaults to the true I);  counts = max(intensity, 0)·r·t
    (the equivalent counts, for the record only).
    The *reported* σ is computed from the observation, like a detector's:
    σ = max(sqrt(σ_G²(intensity) + (s·intensity)²), floor).  It never encodes the true intensity (a σ
    evaluated at I could be inverted to I exactly).

The systematic term is likewise evaluated at the observed intensity in every ``sample`` branch; only
``predict_sigma`` (the planner's expectation at a model intensity) evaluates it at the intensity it is given.

``kind = "none"``
    intensity = I exactly, counts = max(I, 0)·r·t; σ is the Poisson prediction (so fits stay weighted).

:func:`describe` renders the same formula with the configured numbers (benchmarks print it as
``noise_model``).  All functions are vectorised; the RNG is always passed in.
"""
from __future__ import annotations

import numpy as np

from tasai.config import NoiseConfig
from tasai.errors import ConfigError


def _rt(count_time, cfg: NoiseConfig) -> np.ndarray:
    t = np.asarray(count_time, float)
    if np.any(~(t > 0)):
        raise ConfigError("count_time", f"count times must be > 0 s, got {t[~(t > 0)].ravel()[:3].tolist()}")
    return cfg.counts_per_unit * t


def _gauss_sigma(I, cfg: NoiseConfig, I_ref) -> np.ndarray:
    I = np.asarray(I, float)
    if cfg.gaussian_sigma is not None:
        return np.full(I.shape, float(cfg.gaussian_sigma))
    ref = I if I_ref is None else np.broadcast_to(np.asarray(I_ref, float), I.shape)
    var = cfg.gaussian_var_slope * np.maximum(ref, cfg.gaussian_ref_min) + cfg.gaussian_var_offset
    return np.sqrt(np.maximum(var, 0.0))


def predict_sigma(I, count_time, cfg: NoiseConfig, I_ref=None) -> np.ndarray:
    """Expected one-sigma uncertainty of the measured intensity at true intensity ``I`` (vectorised)."""
    I = np.asarray(I, float)
    rt = np.broadcast_to(_rt(count_time, cfg), I.shape)
    if cfg.kind == "gaussian":
        sig2 = _gauss_sigma(I, cfg, I_ref) ** 2
    else:
        mu = np.maximum(I, 0.0) * rt
        sig2 = np.maximum(mu, 1.0) / rt ** 2
    sig = np.sqrt(sig2 + (cfg.systematic * I) ** 2)
    return np.maximum(sig, cfg.floor)


def expected_llr(I_a, I_b, count_time, cfg: NoiseConfig, systematic: float | None = None) -> np.ndarray:
    """The expected log-likelihood ratio one point carries between two predicted intensities, symmetrised:
    ½ [KL(a‖b) + KL(b‖a)] (vectorised; nats).

    Count noise (``kind`` poisson or none): the counts law of :mod:`tasai.inference.likelihood` - negative
    binomial with mean μ = I·r·t and shape 1/s² (Poisson at s = 0) - whose log-likelihood is linear in n, so
    KL(a‖b) = a ln(a/b) - (a + k) ln((a + k)/(b + k)) exactly (a ln(a/b) - a + b for Poisson), with the expected
    counts floored at 1e-9.  Its small-difference limit is the Gaussian (ΔI)²/(2σ²) with σ² = I/(r t) + (s I)².
    Gaussian noise: (I_a - I_b)² / (2 σ̄²), σ̄² = ½(σ_a² + σ_b²) from :func:`predict_sigma`."""
    Ia = np.asarray(I_a, float)
    Ib = np.asarray(I_b, float)
    s = cfg.systematic if systematic is None else float(systematic)
    if cfg.kind == "gaussian":
        sa, sb = predict_sigma(Ia, count_time, cfg), predict_sigma(Ib, count_time, cfg)
        return (Ia - Ib) ** 2 / (sa ** 2 + sb ** 2)
    rt = _rt(count_time, cfg)
    a = np.maximum(np.maximum(Ia, 0.0) * rt, 1e-9)
    b = np.maximum(np.maximum(Ib, 0.0) * rt, 1e-9)
    la = np.log(a / b)
    if s > 0:
        k = 1.0 / (s * s)
        lk = np.log((a + k) / (b + k))
        kl_ab = a * la - (a + k) * lk
        kl_ba = -b * la + (b + k) * lk
    else:
        kl_ab = a * la - a + b
        kl_ba = -b * la - b + a
    return np.maximum(0.5 * (kl_ab + kl_ba), 0.0)


def intensity_from_counts(counts, count_time, cfg: NoiseConfig) -> tuple[np.ndarray, np.ndarray]:
    """(intensity, sigma) of detector counts by the Poisson rule above: ``intensity = counts / (r t)``,
    ``sigma = max(sqrt(max(counts, 1) / (r t)^2 + (s intensity)^2), floor)`` (vectorised; scalars give 0-d
    arrays).  Every driver that reads real counts (NICOS, bluesky, ARIANE) and the simulated instrument use it."""
    c = np.asarray(counts, float)
    rt = _rt(count_time, cfg)
    inten = c / rt
    sig = np.sqrt(np.maximum(c, 1.0) / rt ** 2 + (cfg.systematic * inten) ** 2)
    return inten, np.maximum(sig, cfg.floor)


def sample(I_true, count_time, cfg: NoiseConfig, rng: np.random.Generator, I_ref=None):
    """Draw a measurement at true intensity ``I_true``: returns ``(counts, intensity, sigma)`` arrays."""
    I = np.asarray(I_true, float)
    if np.any(~np.isfinite(I)):
        raise ConfigError("I_true", "true intensities must be finite")
    rt = np.broadcast_to(_rt(count_time, cfg), I.shape)
    if cfg.kind == "poisson":
        counts = rng.poisson(np.maximum(I, 0.0) * rt).astype(float)
        inten, sig = intensity_from_counts(counts, count_time, cfg)
    elif cfg.kind == "gaussian":
        sg = _gauss_sigma(I, cfg, I_ref)               # the draw may use the truth ...
        inten = I + sg * rng.standard_normal(I.shape)
        counts = np.maximum(inten, 0.0) * rt
        sig = np.sqrt(_gauss_sigma(inten, cfg, None) ** 2 + (cfg.systematic * inten) ** 2)   # ... the report never
    elif cfg.kind == "none":
        inten = I.copy()
        counts = np.maximum(I, 0.0) * rt
        return counts, inten, predict_sigma(I, count_time, cfg)
    else:  # pragma: no cover - the config model restricts kind
        raise ConfigError("instrument.noise.kind", f"unknown noise kind {cfg.kind!r}; use poisson, gaussian or none")
    return counts, inten, np.maximum(sig, cfg.floor)


def describe(cfg: NoiseConfig) -> str:
    """One line stating the noise formula with the configured numbers."""
    s = f" (+) {cfg.systematic:g}*I systematic in quadrature" if cfg.systematic else ""
    s_obs = f" (+) {cfg.systematic:g}*I_obs systematic in quadrature" if cfg.systematic else ""
    fl = f", sigma >= {cfg.floor:g}"
    if cfg.kind == "poisson":
        return (f"poisson: counts ~ Poisson(I*{cfg.counts_per_unit:g}*t), I_obs = counts/({cfg.counts_per_unit:g}*t), "
                f"reported sigma = sqrt(max(counts,1))/({cfg.counts_per_unit:g}*t){s_obs}{fl}")
    if cfg.kind == "gaussian":
        if cfg.gaussian_sigma is not None:
            return (f"gaussian: I_obs ~ N(I, sigma_G^2), sigma_G = {cfg.gaussian_sigma:g}, independent of count "
                    f"time; reported sigma = sigma_G{s_obs}{fl}")
        a, b, m = cfg.gaussian_var_slope, cfg.gaussian_var_offset, cfg.gaussian_ref_min
        return (f"gaussian: I_obs ~ N(I, sigma_G^2), sigma_G^2 = {a:g}*max(I_ref,{m:g}) + {b:g} with I_ref = the "
                f"true I, independent of count time; reported sigma = sqrt({a:g}*max(I_obs,{m:g}) + {b:g}) "
                f"(from the observation, never the truth){s_obs}{fl}")
    return (f"none: I_obs = I (no noise); sigma reported as the Poisson expectation "
            f"sqrt(max(I*{cfg.counts_per_unit:g}*t,1))/({cfg.counts_per_unit:g}*t){s}{fl}")


def noise_from_context(ctx, override: dict | None = None, field: str = "options.noise") -> NoiseConfig:
    """The noise model a planning plugin predicts σ with: ``override`` (a ``[instrument.noise]`` table from the
    plugin's options) if given, else the run's (``ctx.options["noise"]``, set by the controller), else the
    instrument model's ``config.noise``.  Raises a :class:`tasai.errors.UsageError` naming ``field`` when none
    is known (never a silently assumed noise model)."""
    from tasai.errors import UsageError
    if override is not None:
        return NoiseConfig.model_validate(override)
    opt = getattr(ctx, "options", {}) or {}
    if isinstance(opt.get("noise"), NoiseConfig):
        return opt["noise"]
    cfg = getattr(getattr(ctx, "instrument", None), "config", None)
    if cfg is not None and getattr(cfg, "noise", None) is not None:
        return cfg.noise
    raise UsageError(f"{field}: this policy needs the noise model to predict σ and the run gives none - pass "
                     f"a [instrument.noise] table as {field}")
