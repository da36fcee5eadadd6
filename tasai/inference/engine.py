"""The inference engine: fits of every candidate Hamiltonian, their Laplace (or escalated MCMC)
posteriors, and AIC model weights.

* :class:`CandidateModel` - one candidate (an :class:`tasai.physics.observation.ObservationModel` plus which
  parameters are free, their bounds and priors, which are fixed, its prior weight and the models it is
  nested in), built from the config by :func:`build_candidates`.
* :class:`InferenceEngine` - ``update(data, sigma_e)`` refits every model and returns an
  :class:`InferenceState` (fits, AIC, posterior weights, leader / runner-up, evidence ratio, entropy,
  margin) which policies use to predict intensities and parameter gradients.

Fitting policy (fast by design):

1. the first fit of a model runs ``n_starts`` cheap starts drawn from the priors / bounds with the run's
   Generator (plus the config ``value`` of a free parameter when one is given, as a user start hint) and
   polishes the best;
2. later fits start warm from the previous optimum; cheap multi-starts are added only when the warm fit
   is poor (reduced chi2 > ``escalate_chi2``, failed, or a parameter pinned at a bound) - at once when it
   becomes poor, at batch boundaries while it stays poor - or on a schedule (every ``multistart_every``
   batch-boundary updates);
3. nested families (``nested_in``, from the config, never from names): a model can fit at least as well
   as any model nested in it, so when a parent's chi2 is worse than its child's the parent is refitted
   starting from the child's parameter values;
4. covariance: Laplace at the optimum (:mod:`tasai.inference.laplace`, bound handling documented there);
5. escalation: when reduced chi2 > ``escalate_chi2`` or a parameter sits on a bound (and there are at
   least p + 2 points) for a model whose AIC weight is at least ``escalate_min_weight`` (a dead model does
   not steer the planner, and sampling it would cost seconds per boundary), an emcee stage runs at the next
   batch boundary; its chain covariance replaces the
   Laplace one (``method = "mcmc"``; the point estimate stays the best chi2 found, so chi2 and AIC remain
   those of an optimum - a better chain sample triggers a polishing fit) and the event is logged as
   ``log("escalation", {...})``.  The next update refits with Laplace again (and escalates again at the
   following boundary if the trigger persists).  ``FitResult.planning_cov()`` is what the refinement
   policy uses: the MCMC covariance when escalated, else the joint Laplace inverse (see laplace.py).
6. ``prior_in_fit`` (MAP, off by default): the Gaussian parameter priors (``prior_mean`` +- ``prior_sigma``)
   enter the fitted objective as residuals (theta - mu)/s, so the point estimate maximises the same posterior
   whose curvature the Laplace covariance already uses (it always adds the prior precision); the MCMC stage
   and the exploration sample that posterior too.  ``FitResult.chi2``, ``redchi`` and ``aic`` stay the
   *data's* chi2 (model weights compare fits to the data, not to the priors), as do the basins' chi2.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from tasai.physics.backend import Modes, as_hkl
from tasai.errors import ConfigError
from tasai.interrupt import activity
from tasai.physics.observation import NUISANCE, ObservationModel
from tasai.inference import weights as W
from tasai.inference.fitting import draw_starts, fit_from_starts, local_fit
from tasai.inference.laplace import laplace_cov
from tasai.inference.likelihood import CountData, infer_exposure

__all__ = ["CandidateModel", "build_candidates", "FitResult", "InferenceState", "InferenceEngine"]


# ---------------------------------------------------------------------------------------------- models


@dataclass
class CandidateModel:
    name: str
    obs: ObservationModel
    free: list[str]
    bounds: dict[str, tuple[float, float]]
    fixed: dict[str, float] = field(default_factory=dict)
    prior: float = 1.0
    nested_in: list[str] = field(default_factory=list)
    prior_mean: dict[str, float] = field(default_factory=dict)
    prior_sigma: dict[str, float] = field(default_factory=dict)
    start: dict[str, float] = field(default_factory=dict)      # user start hints for free parameters
    frozen_after_discovery: list[str] = field(default_factory=list)
    #: per free parameter: its prior enters the fitted objective (True/False), else inference.prior_in_fit
    prior_in_fit: dict[str, bool] = field(default_factory=dict)

    def __post_init__(self):
        self.free = list(self.free)
        names = set(self.obs.param_names)
        where = f"models.{self.name}.params"
        bad = [p for p in list(self.free) + list(self.fixed) if p not in names]
        if bad:
            raise ConfigError(where, f"unknown parameters {bad}; model {self.obs.model.name!r} takes "
                                     f"{list(self.obs.param_names)}")
        both = set(self.free) & set(self.fixed)
        if both:
            raise ConfigError(where, f"parameters {sorted(both)} are both free and fixed")
        missing = [p for p in self.obs.model.param_names if p not in self.free and p not in self.fixed]
        if missing:
            raise ConfigError(where, f"model {self.obs.model.name!r} needs parameters {missing} "
                                     f"(give each a value or bounds)")
        for p in NUISANCE:  # amplitude/background default to the observation config, held fixed
            if p not in self.free and p not in self.fixed:
                self.fixed[p] = float(getattr(self.obs.obs, p))
        for p in self.free:
            if p not in self.bounds:
                raise ConfigError(f"{where}.{p}", "a free parameter needs bounds (min and max)")
            lo, hi = self.bounds[p]
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ConfigError(f"{where}.{p}", f"bounds must be finite with min < max, got {(lo, hi)}")
        bad = [p for p in self.frozen_after_discovery if p not in names]
        if bad:
            raise ConfigError(f"models.{self.name}.frozen_after_discovery",
                              f"unknown parameters {bad}; the model takes {list(self.obs.param_names)}")
        if not (self.prior > 0 and math.isfinite(self.prior)):
            raise ConfigError(f"models.{self.name}.prior", f"must be > 0, got {self.prior}")

    @property
    def p(self) -> int:
        return len(self.free)

    def arrays(self):
        lo = np.array([self.bounds[p][0] for p in self.free], float)
        hi = np.array([self.bounds[p][1] for p in self.free], float)
        pm = np.array([self.prior_mean.get(p, np.nan) for p in self.free], float)
        ps = np.array([self.prior_sigma.get(p, np.nan) for p in self.free], float)
        return lo, hi, pm, ps

    def params(self, values: Mapping[str, float]) -> dict[str, float]:
        out = dict(self.fixed)
        out.update({k: float(values[k]) for k in self.free})
        return out


def _create_backend(registry, i: int, m):
    """The forward model of the ``i``-th ``[[models]]`` entry; a bad backend, model or option name is one line
    naming that entry (``models[1] (M2).model: unknown analytic model ...``)."""
    from tasai.errors import ConfigError, PluginError
    where = f"models[{i}] ({m.name})"
    try:
        return registry.create("backend", m.backend, m.model, **m.backend_options)
    except ConfigError as exc:
        msg = str(exc)[len(exc.key) + 2:] if str(exc).startswith(f"{exc.key}: ") else str(exc)
        key = exc.key
        opts = f"backend:{m.backend}.options"
        if key.startswith(opts):          # the registry names the options table by plugin: name the config's
            key = "backend_options" + key[len(opts):]
        key = key if key.startswith("models") else f"{where}.{key}"
        raise ConfigError(key, msg, exc.value) from None
    except PluginError as exc:
        raise ConfigError(f"{where}.backend", str(exc), m.backend) from None


def build_candidates(cfg, registry=None) -> list[CandidateModel]:
    """Candidate models of an :class:`tasai.config.ExperimentConfig` (backends from the registry)."""
    if registry is None:
        from tasai.plugins import default_registry
        registry = default_registry()
    if not cfg.models:
        raise ConfigError("models", "no candidate models: add at least one [[models]] table")
    out = []
    inst = None                    # the planner's instrument model: only the 4-D resolution forms need it
    for i, m in enumerate(cfg.models):
        fwd = _create_backend(registry, i, m)
        ocfg = cfg.observation_for(m.observation)
        if ocfg.resolution in ("linearised", "sampled") and inst is None:
            from tasai.physics.tas import model_from_config
            inst = model_from_config(cfg.instrument, cfg.window)
        obs = ObservationModel(fwd, ocfg, instrument=inst)
        free, fixed, bounds, pmean, psig, start, pin = [], {}, {}, {}, {}, {}, {}
        for k, pc in m.params.items():
            if pc.fixed:
                fixed[k] = float(pc.value)
                continue
            free.append(k)
            bounds[k] = (float(pc.min), float(pc.max))
            if getattr(pc, "prior_in_fit", None) is not None:
                pin[k] = bool(pc.prior_in_fit)
            if pc.prior_mean is not None:
                pmean[k] = float(pc.prior_mean)
                psig[k] = float(pc.prior_sigma) if pc.prior_sigma is not None else (pc.max - pc.min) / 4.0
            elif pc.prior_sigma is not None:
                psig[k] = float(pc.prior_sigma)
            if pc.value is not None:
                if not pc.min <= pc.value <= pc.max:
                    raise ConfigError(f"models.{m.name}.params.{k}.value",
                                      f"start value {pc.value} is outside [min, max] = [{pc.min}, {pc.max}]")
                start[k] = float(pc.value)
        out.append(CandidateModel(name=m.name, obs=obs, free=free, bounds=bounds, fixed=fixed, prior=m.prior,
                                  nested_in=list(m.nested_in), prior_mean=pmean, prior_sigma=psig, start=start,
                                  frozen_after_discovery=list(m.frozen_after_discovery), prior_in_fit=pin))
    return out


# ---------------------------------------------------------------------------------------------- results


@dataclass
class FitResult:
    values: dict[str, float]
    stderr: dict[str, float]
    cov: np.ndarray
    free: list[str]
    chi2: float
    n: int
    redchi: float
    aic: float
    at_bounds: list[str]
    method: str = "laplace"
    success: bool = True
    nfev: int = 0
    needs_escalation: bool = False
    mcmc: dict[str, Any] | None = None
    ms: float = 0.0
    #: covariance for planning: the MCMC covariance when escalated, else the joint Laplace inverse that keeps
    #: pinned parameters' correlated width (``cov`` itself excludes them, see :mod:`tasai.inference.laplace`)
    cov_plan: np.ndarray | None = None
    #: other local optima of chi2 found by the global exploration (``InferenceEngine(explore=...)``), each
    #: ``{"values": {...}, "chi2": float}`` with chi2 within ``basin_dchi2`` of this fit's (best first); empty
    #: without exploration.  Planners use them as within-model competitors (the likelihood is multimodal
    #: while few points are measured).
    basins: list[dict[str, Any]] = field(default_factory=list)
    #: the statistic ``chi2`` holds: "deviance" (Poisson / negative-binomial, every point has counts), "chi2"
    #: (Gaussian, no counts) or "mixed" (see :mod:`tasai.inference.likelihood`)
    statistic: str = "chi2"
    #: how far to believe the fit (see :func:`fit_quality`): expected statistic and its sd under the model,
    #: points outside the model's reach, parameters at their bounds
    quality: dict[str, Any] = field(default_factory=dict)
    #: per-point contributions to ``chi2`` (not serialised; for the leave-one-scan-out check)
    terms: np.ndarray | None = field(default=None, repr=False)

    def planning_cov(self) -> np.ndarray:
        return np.asarray(self.cov if self.cov_plan is None else self.cov_plan, float)

    def interval(self, name: str, level: float = 0.90) -> tuple[float, float]:
        """Central credible interval of one parameter: MCMC quantiles when escalated (5/95 % at 0.90),
        else value ± z * stderr (Laplace)."""
        if self.method == "mcmc" and self.mcmc and abs(level - 0.90) < 1e-12:
            i = self.free.index(name)
            return float(self.mcmc["q05"][i]), float(self.mcmc["q95"][i])
        from scipy.stats import norm
        z = float(norm.ppf(0.5 + level / 2))
        return self.values[name] - z * self.stderr[name], self.values[name] + z * self.stderr[name]

    def to_dict(self) -> dict[str, Any]:
        d = {"values": dict(self.values), "stderr": dict(self.stderr), "cov": np.asarray(self.cov).tolist(),
             "free": list(self.free), "chi2": _fin(self.chi2), "n": int(self.n), "redchi": _fin(self.redchi),
             "aic": _fin(self.aic), "at_bounds": list(self.at_bounds), "method": self.method,
             "success": bool(self.success), "nfev": int(self.nfev), "needs_escalation": bool(self.needs_escalation),
             "ms": float(self.ms), "statistic": self.statistic}
        if self.quality:
            d["quality"] = dict(self.quality)
        if self.cov_plan is not None:
            d["cov_plan"] = np.asarray(self.cov_plan).tolist()
        if self.basins:
            d["basins"] = [{"values": dict(b["values"]), "chi2": float(b["chi2"])} for b in self.basins]
        if self.mcmc is not None:
            d["mcmc"] = {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v) for k, v in self.mcmc.items()}
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "FitResult":
        mc = d.get("mcmc")
        if mc is not None:
            mc = {k: (np.asarray(v, float) if isinstance(v, list) else v) for k, v in mc.items()}
        inf = lambda v: math.inf if v is None else float(v)  # noqa: E731
        free = list(d["free"])
        return cls(values={k: float(v) for k, v in d["values"].items()},
                   stderr={k: float(v) for k, v in d["stderr"].items()},
                   cov=np.asarray(d["cov"], float).reshape(len(free), len(free)), free=free,
                   chi2=inf(d["chi2"]), n=int(d["n"]), redchi=inf(d["redchi"]), aic=inf(d["aic"]),
                   at_bounds=list(d["at_bounds"]), method=d.get("method", "laplace"),
                   success=bool(d.get("success", True)), nfev=int(d.get("nfev", 0)),
                   needs_escalation=bool(d.get("needs_escalation", False)), mcmc=mc, ms=float(d.get("ms", 0.0)),
                   cov_plan=(np.asarray(d["cov_plan"], float).reshape(len(free), len(free))
                             if d.get("cov_plan") is not None else None),
                   basins=[{"values": {k: float(v) for k, v in b["values"].items()}, "chi2": float(b["chi2"])}
                           for b in d.get("basins", [])],
                   statistic=str(d.get("statistic", "chi2")), quality=dict(d.get("quality") or {}))


#: AIC units added in the weights of a model with a parameter at a bound when inference.bound_penalty is on
BOUND_PENALTY = 4.0


def _fin(x: float):
    return float(x) if math.isfinite(x) else None


class InferenceState:
    """A snapshot of the inference after an update (what policies, auditors and stop rules read)."""

    def __init__(self, fits: dict[str, FitResult], models: list[CandidateModel], bound_penalty: bool = False):
        self.fits = fits
        self._models = {m.name: m for m in models}
        self.priors = {m.name: m.prior for m in models}
        self.aic = {n: f.aic for n, f in fits.items()}
        # inference.bound_penalty (the reference code's rule, off by default): a model with a parameter pinned
        # at a bound loses 2 in log weight, i.e. its AIC counts 4 more in the weights (``aic`` stays chi2 + 2p)
        score = {n: a + (BOUND_PENALTY if bound_penalty and fits[n].at_bounds else 0.0) for n, a in self.aic.items()}
        self.bound_penalty = bool(bound_penalty)
        self.posterior = W.model_weights(score, self.priors)
        self.log10_odds = W.log10_odds(score, self.priors)
        order = W.rank(self.posterior)
        self.leader = order[0]
        self.runner_up = order[1] if len(order) > 1 else None
        self.evidence_ratio = W.evidence_ratio(score, self.priors, self.leader, self.runner_up)
        self.log_evidence_ratio = W.log_evidence_ratio(score, self.priors, self.leader, self.runner_up)
        self.entropy = W.entropy(self.posterior)
        self.margin = W.margin(self.posterior)
        self.n = max((f.n for f in fits.values()), default=0)

    def decisive(self, ratio: float = 100.0) -> bool:
        return self.evidence_ratio >= ratio

    def ranking(self) -> list[str]:
        return W.rank(self.posterior)

    def model(self, name: str) -> CandidateModel:
        try:
            return self._models[name]
        except KeyError:
            raise KeyError(f"unknown model {name!r}; models are {list(self._models)}") from None

    def params(self, name: str) -> dict[str, float]:
        return self.model(name).params(self.fits[name].values)

    def predict(self, name: str, hkl, E, sigma_e) -> np.ndarray:
        m = self.model(name)
        return m.obs.intensity(self.params(name), as_hkl(hkl), np.asarray(E, float).reshape(-1), sigma_e)

    def gradient(self, name: str, hkl, E, sigma_e) -> np.ndarray:
        m = self.model(name)
        E = np.asarray(E, float).reshape(-1)
        if not m.free:
            return np.zeros((len(E), 0))
        return m.obs.gradient(self.params(name), as_hkl(hkl), E, sigma_e, names=m.free, bounds=m.bounds)

    def to_dict(self) -> dict[str, Any]:
        return {"fits": {n: f.to_dict() for n, f in self.fits.items()}, "posterior": dict(self.posterior),
                "aic": {n: _fin(a) for n, a in self.aic.items()}, "leader": self.leader,
                "runner_up": self.runner_up, "evidence_ratio": float(self.evidence_ratio),
                "log_evidence_ratio": _fin(self.log_evidence_ratio),
                "entropy": self.entropy, "margin": self.margin, "n": self.n}


# ---------------------------------------------------------------------------------------------- engine


class InferenceEngine:
    """Fits every candidate model after each update (see the module docstring).

    ``explore`` > 0 switches on a global exploration at every update: ``explore`` parameter vectors drawn
    uniformly in the bounds (plus as many from the priors) are scored in one vectorised chi2 call
    (:func:`walker_chi2`), the ``explore_polish`` best distinct ones are polished by local fits
    (``multistart_nfev``), a better optimum replaces the warm fit, and the distinct optima within
    ``basin_dchi2`` of the best are kept as ``FitResult.basins`` (the other basins of a multimodal
    likelihood, which the ``info_rate`` policy treats as competitors to discriminate).  Off by default."""

    def __init__(self, models: list[CandidateModel], cfg, rng: np.random.Generator,
                 log: Callable[[str, dict], None] | None = None, *, explore: int = 0, explore_polish: int = 6,
                 basin_dchi2: float = 9.0, basin_sep: float = 0.02, systematic: float = 0.0):
        if not models:
            raise ConfigError("models", "the inference engine needs at least one candidate model")
        names = [m.name for m in models]
        if len(set(names)) != len(names):
            raise ConfigError("models", f"duplicate model names in {names}")
        for m in models:
            for parent in m.nested_in:
                if parent not in names:
                    raise ConfigError(f"models.{m.name}.nested_in", f"unknown model {parent!r}; models are {names}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError("InferenceEngine needs a numpy.random.Generator (the run's single RNG)")
        if cfg.mcmc:
            from tasai.inference.mcmc import require_emcee
            require_emcee()
        if explore < 0 or explore_polish < 1 or not basin_dchi2 > 0 or not basin_sep > 0:
            raise ValueError("explore >= 0, explore_polish >= 1, basin_dchi2 > 0 and basin_sep > 0 are required")
        self.explore = int(explore)
        self.explore_polish = int(explore_polish)
        self.basin_dchi2 = float(basin_dchi2)
        self.basin_sep = float(basin_sep)
        # the fractional systematic of the count likelihood: inference.systematic when the config sets it, else
        # what the caller passes (a run: its instrument's noise.systematic)
        cs = getattr(cfg, "systematic", None)
        self.systematic = float(cs if cs is not None else systematic)
        if not (math.isfinite(self.systematic) and self.systematic >= 0):
            raise ConfigError("inference.systematic", f"must be a finite fraction >= 0, got {self.systematic!r}")
        self.likelihood = str(getattr(cfg, "likelihood", "auto"))
        self.models = list(models)
        self._by_name = {m.name: m for m in self.models}
        self.cfg = cfg
        self.rng = rng
        self.log = log
        self._fits: dict[str, FitResult] = {}
        self._pending: set[str] = set()
        self._n_boundary = 0
        self._frozen: dict[str, float] = {}
        self.state: InferenceState | None = None

    # -------------------------------------------------------------------------------------------- api

    def freeze(self, values: dict[str, float]) -> None:
        """Fix each named parameter at the given value in every model that lists it in
        ``frozen_after_discovery`` (models not listing it are unaffected)."""
        for k, v in values.items():
            if not math.isfinite(float(v)):
                raise ConfigError(f"freeze.{k}", f"value must be finite, got {v!r}")
            self._frozen[k] = float(v)
        for m in self.models:
            for k, v in values.items():
                if k not in m.frozen_after_discovery:
                    continue
                if k in m.free:
                    m.free.remove(k)
                    m.bounds.pop(k, None)
                    f = self._fits.get(m.name)
                    if f is not None:  # keep the warm start of the remaining parameters
                        f.values.pop(k, None)
                m.fixed[k] = float(v)
        if self.log:
            self.log("freeze", {"values": dict(values),
                                "models": [m.name for m in self.models if set(values) & set(m.frozen_after_discovery)]})

    def count_data(self, data) -> CountData:
        """The likelihood's view of a data set (:func:`count_data`) with this engine's systematic."""
        return count_data(data, self.systematic, self.likelihood)

    def _X(self, data, sigma_e):
        n = len(data)
        if n == 0:
            raise ValueError("InferenceEngine.update needs at least one measurement")
        sig_e = np.zeros(n) if sigma_e is None else np.asarray(sigma_e, float).reshape(-1)
        if len(sig_e) != n:
            raise ValueError(f"sigma_e has {len(sig_e)} entries for {n} measurements")
        sigma = np.asarray(data.sigma, float)
        if np.any(~np.isfinite(sigma)) or np.any(sigma <= 0):
            raise ValueError("every measurement needs a finite sigma > 0")
        cd = self.count_data(data)
        return (as_hkl(data.hkl), np.asarray(data.E, float), np.asarray(data.I, float), sigma, sig_e, cd)

    def update(self, data, sigma_e, *, batch_boundary: bool = True) -> InferenceState:
        X = self._X(data, sigma_e)
        if batch_boundary:
            self._n_boundary += 1
        for m in self.models:
            self._fits[m.name] = self._fit_model(m, X, batch_boundary)
        self._nested_repair(X)
        wts = W.model_weights({n: f.aic for n, f in self._fits.items()}, {m.name: m.prior for m in self.models})
        for m in self.models:
            f = self._fits[m.name]
            if f.needs_escalation and wts[m.name] >= self.cfg.escalate_min_weight:
                self._pending.add(m.name)
            elif not f.needs_escalation:
                self._pending.discard(m.name)
            if batch_boundary and m.name in self._pending and self.cfg.mcmc:
                self._fits[m.name] = self._escalate(m, X, f)
                self._pending.discard(m.name)
        self.state = InferenceState(dict(self._fits), self.models, self.cfg.bound_penalty)
        return self.state

    def escalate(self, data, sigma_e, name: str) -> FitResult:
        """Run the MCMC stage for one model now (e.g. offline validation); updates the current state."""
        if self.state is None:
            self.update(data, sigma_e)
        X = self._X(data, sigma_e)
        m = self._by_name[name]
        self._fits[name] = self._escalate(m, X, self._fits[name], reason="requested")
        self.state = InferenceState(dict(self._fits), self.models, self.cfg.bound_penalty)
        return self._fits[name]

    def added_point_chi2(self, name: str, data, sigma_e, hkl, E, y, sigma, sigma_e_new=None,
                         max_nfev: int | None = None) -> np.ndarray:
        """For each row i: how much model ``name``'s best objective rises when the one point (hkl[i], E[i])
        with value y[i] +- sigma[i] is added to ``data`` and the model is refitted (a warm local fit from its
        current estimate, at most ``max_nfev`` evaluations, default ``multistart_nfev``; the objective is the
        engine's, chi2 plus the prior part with ``prior_in_fit``).  A fit stopped by the cap can only
        overstate the rise.
        A model without free parameters gets ((y - I) / sigma)^2 exactly.  The menu uses it to score a
        probe by what it would do to the leader *after* the leader adapts (``audit.menu.refit_rows``)."""
        m = self._by_name[name]
        hkl = as_hkl(np.asarray(hkl, float))
        E = np.asarray(E, float).reshape(-1)
        y = np.asarray(y, float).reshape(-1)
        sigma = np.asarray(sigma, float).reshape(-1)
        se_new = np.zeros(len(E)) if sigma_e_new is None else np.asarray(sigma_e_new, float).reshape(-1)
        if m.p == 0:
            return ((y - np.asarray(m.obs.intensity(dict(m.fixed), hkl, E, se_new), float)) / sigma) ** 2
        f = self._fits.get(name)
        if f is None or any(k not in f.values for k in m.free):
            raise ValueError(f"added_point_chi2: model {name!r} has no fit yet (call update first)")
        X = self._X(data, sigma_e)
        lo, hi, _, _ = m.arrays()
        cap = int(max_nfev if max_nfev is not None else self.cfg.multistart_nfev)
        # the reference objective is a local optimum of the data alone from the same start (a fit reported
        # at an MCMC posterior mean, or stopped early, is not one: its chi2 would make every rise look smaller)
        start = local_fit(self._resid(m, X), m.free, np.array([f.values[k] for k in m.free]), lo, hi, cap)
        x0, base = start.x, start.chi2
        out = np.empty(len(E))
        for i in range(len(E)):
            # the hypothetical point has no counts: its term is Gaussian, (y - I)/sigma
            Xi = (np.vstack([X[0], hkl[i:i + 1]]), np.append(X[1], E[i]), np.append(X[2], y[i]),
                  np.append(X[3], sigma[i]), np.append(X[4], se_new[i]), X[5].extend(y[i:i + 1], sigma[i:i + 1]))
            fit = local_fit(self._resid(m, Xi), m.free, x0, lo, hi, cap)
            out[i] = max(fit.chi2 - base, 0.0) if math.isfinite(fit.chi2) else math.inf
        return out

    def log_ratio_without(self, data, sigma_e, groups, names: tuple[str, str] | None = None) -> dict[str, float]:
        """For each group label of ``groups`` (one per point: the scan or batch it belongs to), ln of the
        evidence ratio of ``names`` = (leader, runner-up) (default: the current state's) on the data without
        that group's points, both models refitted (warm local fits from their current estimates, at most
        ``max_nfev`` evaluations each; weights as in :class:`InferenceState`).  A group holding every point
        is left out of the map (nothing would be left to fit)."""
        st = self.state
        if st is None:
            raise ValueError("log_ratio_without: no fit yet (call update first)")
        a, b = names or (st.leader, st.runner_up)
        if b is None:
            return {}
        X = self._X(data, sigma_e)
        g = np.asarray(list(groups), dtype=object)
        if len(g) != len(X[2]):
            raise ValueError(f"groups has {len(g)} labels for {len(X[2])} points")
        pri = {m.name: m.prior for m in self.models}
        tot = sum(pri.values())
        out: dict[str, float] = {}
        for lab in dict.fromkeys(g.tolist()):
            keep = np.flatnonzero(g != lab)
            if len(keep) == 0:
                continue
            Xk = (X[0][keep], X[1][keep], X[2][keep], X[3][keep], X[4][keep], X[5].subset(keep))
            aic = {}
            for name in (a, b):
                m = self._by_name[name]
                if m.p == 0:
                    r = self._resid(m, Xk)(np.zeros(0))
                    aic[name] = W.aic(float(r @ r), 0)
                    continue
                lo, hi, _, _ = m.arrays()
                x0 = np.array([self._fits[name].values[k] for k in m.free])
                f = local_fit(self._resid(m, Xk), m.free, x0, lo, hi, self.cfg.max_nfev)
                aic[name] = W.aic(float(f.chi2 - self._pen(m, f.x)), m.p)
            out[str(lab)] = float((-0.5 * aic[a] + math.log(pri[a] / tot)) - (-0.5 * aic[b] + math.log(pri[b] / tot)))
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"fits": {n: f.to_dict() for n, f in self._fits.items()}, "pending": sorted(self._pending),
                "n_boundary": self._n_boundary, "frozen": dict(self._frozen)}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        if d.get("frozen"):
            self.freeze(d["frozen"])
        self._fits = {n: FitResult.from_dict(f) for n, f in d.get("fits", {}).items() if n in self._by_name}
        self._pending = set(d.get("pending", ())) & set(self._by_name)
        self._n_boundary = int(d.get("n_boundary", 0))
        if len(self._fits) == len(self.models):
            self.state = InferenceState(dict(self._fits), self.models, self.cfg.bound_penalty)

    # ------------------------------------------------------------------------------------- internals

    def _resid(self, m: CandidateModel, X):
        if len(X) == 5:   # (hkl, E, I, sigma, sigma_e): Gaussian data
            X = (*X, CountData.build(X[2], X[3]))
        hkl, E, I, sigma, sig_e, cd = X
        base = dict(m.fixed)
        free = m.free
        obs = m.obs

        prior = self._prior_terms(m)

        def resid(x):
            p = dict(base)
            p.update(zip(free, map(float, x)))
            r = cd.residuals(obs.intensity(p, hkl, E, sig_e))
            if prior is None:
                return r
            mu, s, has = prior
            return np.concatenate([r, ((np.asarray(x, float) - mu) / s)[has]])
        return resid

    def _prior_terms(self, m: CandidateModel):
        """(mu, s, mask) of the free parameters whose Gaussian prior enters the fit (the parameter's own
        ``prior_in_fit``, else ``inference.prior_in_fit``), else None."""
        if m.p == 0:
            return None
        glob = bool(getattr(self.cfg, "prior_in_fit", False))
        use = np.array([m.prior_in_fit.get(k, glob) for k in m.free], bool)
        if not use.any():
            return None
        _, _, pm, ps = m.arrays()
        has = np.isfinite(pm) & np.isfinite(ps) & (ps > 0) & use
        if not has.any():
            return None
        return np.where(has, pm, 0.0), np.where(has, ps, 1.0), has

    def _pen(self, m: CandidateModel, x) -> np.ndarray | float:
        """The prior part of the objective, sum ((theta - mu)/s)^2, for one vector or rows of vectors."""
        prior = self._prior_terms(m)
        if prior is None:
            return 0.0
        mu, s, has = prior
        z = ((np.asarray(x, float) - mu) / s) * has
        return np.sum(z * z, axis=-1)

    def _objective(self, m: CandidateModel, X):
        """Vectorised objective over rows of parameter vectors: data chi2 (+ the prior part with MAP)."""
        c2 = walker_chi2(m, X)
        if self._prior_terms(m) is None:
            return c2
        return lambda Z: c2(Z) + self._pen(m, np.atleast_2d(np.asarray(Z, float)))

    def _fit_model(self, m: CandidateModel, X, boundary: bool) -> FitResult:
        t0 = time.perf_counter()
        n = len(X[2])
        resid = self._resid(m, X)
        cfg = self.cfg
        if m.p == 0:
            r = resid(np.zeros(0))
            chi2 = float(r @ r) if np.all(np.isfinite(r)) else math.inf
            out = FitResult({}, {}, np.zeros((0, 0)), [], chi2, n, chi2 / max(n, 1), W.aic(chi2, 0), [],
                            "laplace", math.isfinite(chi2), 1, False, None, (time.perf_counter() - t0) * 1e3)
            Ifit = m.obs.intensity(dict(m.fixed), X[0], X[1], X[4])
            self._annotate(out, m, X, Ifit)
            return out
        lo, hi, pm, ps = m.arrays()
        prev = self._fits.get(m.name)
        nfev = 0
        dof = max(n - m.p, 1)
        if prev is None or any(k not in prev.values for k in m.free):
            hints = [self._hint(m, prev, lo, hi)]
            starts = np.vstack([np.array(hints), draw_starts(self.rng, cfg.n_starts, lo, hi, pm, ps)])
            best, nfev = fit_from_starts(resid, m.free, starts, lo, hi, cfg.multistart_nfev)
            pol = local_fit(resid, m.free, best.x, lo, hi, cfg.max_nfev)
            nfev += pol.nfev
            best = pol if pol.chi2 <= best.chi2 else best
        else:
            x0 = np.array([prev.values[k] for k in m.free])
            best = local_fit(resid, m.free, x0, lo, hi, cfg.max_nfev)
            nfev += best.nfev
            from tasai.inference.laplace import pinned
            poor = (not best.success) or (best.chi2 - self._pen(m, best.x)) / dof > cfg.escalate_chi2 or bool(
                np.any(pinned(best.x, lo, hi, cfg.bound_tol)))
            # a fit that *becomes* poor gets multi-starts at once; one that stays poor (e.g. the wrong
            # Hamiltonian) gets them at batch boundaries only, so mid-batch updates stay fast
            was_poor = (not prev.success) or prev.redchi > cfg.escalate_chi2 or bool(prev.at_bounds)
            scheduled = boundary and (self._n_boundary % cfg.multistart_every == 0)
            if (poor and (boundary or not was_poor)) or scheduled:
                starts = draw_starts(self.rng, cfg.n_starts, lo, hi, pm, ps)
                alt, k = fit_from_starts(resid, m.free, starts, lo, hi, cfg.multistart_nfev)
                nfev += k
                if alt.chi2 < best.chi2:
                    pol = local_fit(resid, m.free, alt.x, lo, hi, cfg.max_nfev)
                    nfev += pol.nfev
                    best = pol if pol.chi2 <= alt.chi2 else alt
        basins: list[dict[str, Any]] = []
        if self.explore and n > m.p:
            best, basins, k = self._explore(m, X, resid, best, lo, hi, pm, ps)
            nfev += k
        out = self._result(m, X, best.x, best.chi2, best.success, nfev, t0)
        out.basins = basins
        return out

    def _explore(self, m: CandidateModel, X, resid, best, lo, hi, pm, ps):
        """Global exploration of chi2 (see the class docstring): returns (best fit, basins, nfev)."""
        span = hi - lo
        U = lo + span * self.rng.uniform(0.0, 1.0, size=(self.explore, m.p))
        P = draw_starts(self.rng, self.explore, lo, hi, pm, ps)
        Z = np.vstack([U, P])
        c2 = self._objective(m, X)(Z)
        c2 = np.where(np.isfinite(c2), c2, np.inf)
        starts: list[np.ndarray] = []
        for j in np.argsort(c2, kind="stable"):
            if not np.isfinite(c2[j]) or len(starts) >= self.explore_polish:
                break
            if all(np.max(np.abs(Z[j] - z) / span) > 4 * self.basin_sep for z in starts):
                starts.append(Z[j])
        opts = [best]
        nfev = 0
        for z in starts:
            f = local_fit(resid, m.free, z, lo, hi, self.cfg.multistart_nfev)
            nfev += f.nfev
            if np.isfinite(f.chi2):
                opts.append(f)
        opts.sort(key=lambda f: f.chi2)
        top = opts[0]
        if top is not best:  # a better basin than the warm fit: polish it
            pol = local_fit(resid, m.free, top.x, lo, hi, self.cfg.max_nfev)
            nfev += pol.nfev
            top = pol if pol.chi2 <= top.chi2 else top
            opts[0] = top
        kept = [top]
        for f in opts[1:]:
            if f.chi2 - top.chi2 > self.basin_dchi2:
                break
            if all(np.max(np.abs(f.x - g.x) / span) > self.basin_sep for g in kept):
                kept.append(f)
        basins = [{"values": dict(zip(m.free, map(float, f.x))), "chi2": float(f.chi2 - self._pen(m, f.x))}
                  for f in kept[1:]]
        return top, basins, nfev

    def _hint(self, m, prev, lo, hi) -> np.ndarray:
        out = []
        for i, k in enumerate(m.free):
            if prev is not None and k in prev.values:
                out.append(prev.values[k])
            elif k in m.start:
                out.append(m.start[k])
            elif k in m.prior_mean:
                out.append(m.prior_mean[k])
            else:
                out.append(0.5 * (lo[i] + hi[i]))
        return np.array(out, float)

    def _result(self, m: CandidateModel, X, x, chi2, success, nfev, t0, method="laplace", mcmc=None,
                cov=None) -> FitResult:
        hkl, E, I, sigma, sig_e, cd = X
        n = len(I)
        lo, hi, pm, ps = m.arrays()
        chi2 = float(chi2 - self._pen(m, x))      # ``chi2`` arrives as the fitted objective
        values = dict(zip(m.free, map(float, x)))
        G = m.obs.gradient(m.params(values), hkl, E, sig_e, names=m.free, bounds=m.bounds)
        Ifit = m.obs.intensity(m.params(values), hkl, E, sig_e)
        # the expected Fisher information of the likelihood at the fit (Poisson / NB on the count path)
        lcov, pin, jcov = laplace_cov(G, cd.fisher_sigma(Ifit), np.asarray(x, float), lo, hi, self.cfg.bound_tol,
                                      ps, joint=True)
        if cov is None:
            cov = lcov
            plan = jcov
        else:
            plan = np.asarray(cov, float)
        at_bounds = [k for k, b in zip(m.free, pin) if b]
        stderr = dict(zip(m.free, map(float, np.sqrt(np.maximum(np.diag(cov), 0.0)))))
        redchi = chi2 / max(n - m.p, 1)
        needs = (method == "laplace" and n >= m.p + 2
                 and ((redchi > self.cfg.escalate_chi2) or bool(at_bounds)))
        out = FitResult(values, stderr, cov, list(m.free), float(chi2), n, float(redchi), W.aic(chi2, m.p),
                        at_bounds, method, bool(success), int(nfev), bool(needs), mcmc,
                        (time.perf_counter() - t0) * 1e3, plan)
        self._annotate(out, m, X, Ifit)
        return out

    def _annotate(self, f: FitResult, m: CandidateModel, X, Ifit) -> None:
        """The fit's statistic name, per-point terms and quality (:func:`fit_quality`)."""
        cd = X[5]
        f.statistic = {"poisson": "deviance", "gaussian": "chi2", "mixed": "mixed"}[cd.kind]
        f.terms = cd.terms(Ifit)
        f.quality = fit_quality(cd, Ifit, f, m)

    def _nested_repair(self, X) -> None:
        for child in self.models:
            for pname in child.nested_in:
                parent = self._by_name[pname]
                fc, fp = self._fits[child.name], self._fits[pname]
                if not fp.chi2 > fc.chi2 + 1e-9 * (1.0 + abs(fc.chi2)):
                    continue
                if parent.p == 0:
                    continue
                t0 = time.perf_counter()
                cfull = child.params(fc.values)
                lo, hi, _, _ = parent.arrays()
                x0 = np.array([cfull.get(k, fp.values.get(k, 0.5 * (a + b))) for k, a, b in zip(parent.free, lo, hi)])
                resid = self._resid(parent, X)
                f = local_fit(resid, parent.free, x0, lo, hi, self.cfg.max_nfev)
                if f.chi2 - self._pen(parent, f.x) < fp.chi2:
                    self._fits[pname] = self._result(parent, X, f.x, f.chi2, f.success, fp.nfev + f.nfev, t0)
                    if self.log:
                        self.log("nested_repair", {"model": pname, "from": child.name, "chi2_before": _fin(fp.chi2),
                                                   "chi2_after": _fin(f.chi2)})

    def _escalate(self, m: CandidateModel, X, f: FitResult, reason: str | None = None) -> FitResult:
        from tasai.inference.mcmc import run_mcmc
        if m.p == 0:
            return f
        t0 = time.perf_counter()
        lo, hi, _, _ = m.arrays()
        resid = self._resid(m, X)

        x = np.array([f.values[k] for k in m.free])
        why = reason or ("high reduced chi2" if f.redchi > self.cfg.escalate_chi2 else "parameters at bounds")
        with activity(f"MCMC for {m.name}"):
            res = run_mcmc(self._objective(m, X), x, np.asarray(f.cov, float), lo, hi, self.rng,
                           self.cfg.mcmc_walkers, self.cfg.mcmc_steps, self.cfg.mcmc_burn, vectorized=True)
        chi2, success, nfev = f.chi2 + self._pen(m, x), f.success, f.nfev + res["n_walkers"] * res["n_steps"]
        if res["best_chi2"] < chi2 - 1e-9:  # the chain found a better basin: polish there
            pol = local_fit(resid, m.free, res["best"], lo, hi, self.cfg.max_nfev)
            nfev += pol.nfev
            if pol.chi2 < res["best_chi2"]:
                x, chi2, success = pol.x, pol.chi2, pol.success
            else:
                x, chi2, success = res["best"], res["best_chi2"], True
        out = self._result(m, X, x, chi2, success, nfev, t0, method="mcmc", mcmc=res, cov=res["cov"])
        if self.log:
            self.log("escalation", {"model": m.name, "reason": why, "redchi_before": _fin(f.redchi),
                                    "at_bounds": list(f.at_bounds), "redchi_after": _fin(out.redchi),
                                    "acceptance": res["acceptance"], "n_samples": res["n_samples"],
                                    "ms": out.ms})
        return out


def _stack_modes(modes: list) -> Modes | None:
    """Concatenate per-walker :class:`tasai.physics.backend.Modes` along the point axis, or None when they cannot
    share one observation-model call (different mode counts, line shapes, or widths given for some only)."""
    m0 = modes[0]
    shape, shape_kind, has_w = m0.energies.shape, m0.lineshape, m0.widths is not None
    for m in modes[1:]:
        if m.energies.shape != shape or m.lineshape != shape_kind or (m.widths is not None) != has_w:
            return None
    widths = None
    if has_w:
        widths = np.concatenate([np.broadcast_to(m.widths, m.energies.shape) for m in modes], axis=0)
    return Modes(np.concatenate([m.energies for m in modes], axis=0),
                 np.concatenate([m.weights for m in modes], axis=0), widths, shape_kind)


def count_data(data, systematic: float = 0.0, likelihood: str = "auto") -> CountData:
    """The likelihood's view of a data set (:class:`tasai.inference.likelihood.CountData`): the count path
    for every point with raw counts and an exposure (an exposure the record lacks is inferred from its
    counts / intensity, :func:`tasai.inference.likelihood.infer_exposure`), Gaussian elsewhere."""
    n = len(data)
    I = np.asarray(data.I, float)
    counts = getattr(data, "counts", None)
    counts = np.full(n, np.nan) if counts is None else np.asarray(counts, float).reshape(-1)
    expo = getattr(data, "exposure", None)
    expo = np.full(n, np.nan) if expo is None else np.asarray(expo, float).reshape(-1)
    miss = ~np.isfinite(expo) & np.isfinite(counts)
    if miss.any():
        # only raw detector counts (integers) say how many counts an intensity was made of; the equivalent
        # counts of a Gaussian simulation or a table do not
        integer = miss & (np.abs(counts - np.round(counts)) <= 1e-9)
        if integer.any():
            ct = np.asarray(getattr(data, "count_time", np.full(n, np.nan)), float)
            guess = infer_exposure(np.where(integer, counts, np.nan), I, ct)
            expo = np.where(integer, guess, expo)
    return CountData.build(I, np.asarray(data.sigma, float), counts, expo, systematic, likelihood)


#: |signed residual| above which a point counts as outside the model's reach (``FitResult.quality``)
OUTLIER_RESIDUAL = 3.0


def fit_quality(cd: CountData, Ifit: np.ndarray, f: FitResult, m: CandidateModel) -> dict[str, Any]:
    """How far to believe a fit, from the data and the fitted intensities alone:

    * ``per_dof``: the statistic (deviance or χ²) over n - p, with ``expected_per_dof`` and the 2-sd
      ``range`` it would have if the model were right: per count point the exact Poisson mean and variance
      of the deviance at the fitted expected counts (below ~1 count per point the mean is well under 1; the
      systematic floor, which lowers the deviance of high-count points, is not included), 1 and 2 per
      Gaussian point; the p fitted parameters take p off the mean;
    * ``verdict``: "consistent", "above" (the model misses structure in the data, or the errors are too
      small) or "below" (the errors - e.g. the systematic floor - are larger than the scatter);
    * ``n_outliers``: points whose signed residual exceeds :data:`OUTLIER_RESIDUAL` (outside the model's
      reach), beside ``expected_outliers`` (the Gaussian tail fraction, 0.27 %, of n) and the ``worst``
      three (index, residual);
    * ``at_bounds``: free parameters pinned at a bound (their interval is one-sided)."""
    n = len(cd)
    dof = max(n - m.p, 1)
    mean, var = cd.expected(Ifit)
    exp = (mean - m.p) / dof if n > m.p else float("nan")
    sd = math.sqrt(var) / dof
    per = float(f.chi2) / dof if math.isfinite(f.chi2) else float("inf")
    lo, hi = exp - 2 * sd, exp + 2 * sd
    verdict = ("consistent" if lo <= per <= hi else ("above" if per > hi else "below")) if n > m.p else "no dof"
    r = cd.residuals(Ifit)
    r = np.where(np.isfinite(r), r, np.inf)
    big = np.abs(r) > OUTLIER_RESIDUAL
    worst = np.argsort(-np.abs(r), kind="stable")[:3]
    fin = lambda v: float(v) if math.isfinite(v) else None  # noqa: E731  (JSON has no inf / nan)
    return {"statistic": {"poisson": "deviance", "gaussian": "chi2", "mixed": "mixed"}[cd.kind],
            "n": n, "dof": dof, "n_counts": int(np.sum(cd.poisson)), "per_dof": fin(per),
            "expected_per_dof": fin(exp), "range": [fin(lo), fin(hi)], "verdict": verdict,
            "n_outliers": int(big.sum()), "expected_outliers": float(0.0027 * n),
            "worst": [{"index": int(i), "residual": fin(r[i])} for i in worst if big[i]],
            "at_bounds": list(f.at_bounds)}


def walker_chi2(m: CandidateModel, X):
    """The statistic (deviance / χ², :class:`tasai.inference.likelihood.CountData`) of model ``m`` on data
    ``X`` = (hkl, E, I, sigma, sigma_e[, count data]) for a whole set of parameter vectors θ (W, p) -> (W,).

    The backend is asked for the modes once per parameter vector (any :class:`tasai.physics.backend.ForwardModel`
    takes scalar parameters); the line shapes, thermal and form factors, amplitude, background and χ² of all
    W vectors are then one :meth:`tasai.physics.observation.ObservationModel.spectrum` call on the data tiled W
    times (the observation model is evaluated point by point, so this equals W separate
    ``intensity`` calls).  Mode sets that cannot be stacked (different mode counts or line shapes between
    walkers) are evaluated with one ``spectrum`` call each - the same numbers, only slower."""
    if len(X) == 5:   # (hkl, E, I, sigma, sigma_e): Gaussian data
        X = (*X, CountData.build(X[2], X[3]))
    hkl, E, I, sigma, sig_e, cd = X
    hkl = as_hkl(hkl)
    E = np.asarray(E, float).reshape(-1)
    n = len(E)
    obs = m.obs
    names = list(obs.model.param_names)
    base = dict(m.fixed)
    free = list(m.free)
    sig_t_cache: dict[int, Any] = {}

    def chi2(thetas: np.ndarray) -> np.ndarray:
        thetas = np.atleast_2d(np.asarray(thetas, float))
        W = len(thetas)
        ps = []
        for t in thetas:
            p = dict(base)
            p.update(zip(free, map(float, t)))
            ps.append(obs.full_params(p))
        modes = [obs.model.modes({k: p[k] for k in names}, hkl) for p in ps]
        # the 4-D convolution evaluates the backend again at its own parameters (group velocities, the sampled
        # fallback's nodes): stacked walkers would all get the first walker's, so each is evaluated alone
        stacked = None if getattr(obs, "_kernels", None) is not None else _stack_modes(modes)
        if stacked is None:
            pred = np.stack([obs.spectrum(p, hkl, E, sig_e, modes=md) for p, md in zip(ps, modes)])
        else:
            if W not in sig_t_cache:
                sig_t_cache[W] = None if sig_e is None else np.tile(np.asarray(sig_e, float).reshape(-1), W)
            pred = obs.spectrum(ps[0], np.tile(hkl, (W, 1)), np.tile(E, W), sig_t_cache[W],
                                modes=stacked).reshape(W, n)
        amp = np.array([p["amplitude"] for p in ps])
        bkg = np.array([p["background"] for p in ps])
        slope = np.array([p["background_slope"] for p in ps])
        return cd.statistic(bkg[:, None] + slope[:, None] * E[None, :] + amp[:, None] * pred)
    return chi2
