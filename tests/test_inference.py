"""Inference engine: AIC/weight/entropy formulas on hand-computed cases, fits recovering known parameters,
bound handling, escalation triggers, frozen parameters, nested repair and state round trips.

The forward model here is a small FM toy of our own (the paper's §3.6 dispersion) so these tests do not
depend on the analytic backend plugin."""
from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest

from tasai.physics.backend import ForwardModel, Modes
from tasai.config import InferenceConfig, ObservationConfig
from tasai.errors import ConfigError, MissingDependencyError
from tasai.inference import CandidateModel, FitResult, InferenceEngine, InferenceState
from tasai.inference import weights as W
from tasai.inference.fitting import draw_starts
from tasai.inference.laplace import laplace_cov
from tasai.physics.observation import ObservationModel
from tasai.planning.policy import Dataset


class FMToy(ForwardModel):
    name = "fm_toy"
    param_names = ("J1", "J2", "D", "S")

    def modes(self, params, hkl):
        c = np.cos(2 * np.pi * np.asarray(hkl)[:, 0])
        S = params["S"]
        w = 2 * S * (2 * params["J1"] * (1 - c) + 2 * params["J2"] * (1 - c * c)) + params["D"] * (2 * S - 1)
        return Modes(w, np.ones_like(w))


class Flat(ForwardModel):
    """A fixed spectrum (one mode at E0): amplitude/background enter linearly."""
    name = "flat"
    param_names = ("E0",)

    def modes(self, params, hkl):
        n = len(hkl)
        return Modes(np.full(n, params["E0"]), np.ones(n))


OBS = ObservationConfig(amplitude=1.0, background=0.01, linewidth=0.5, temperature=5.0, resolution="none")
TRUTH = {"J1": 5.3, "J2": 0.6, "D": 0.28, "S": 1.0}
BOUNDS = {"J1": (3.0, 7.0), "J2": (0.0, 1.2), "D": (0.0, 1.0)}


def fm_obs():
    return ObservationModel(FMToy(), OBS)


def synth(truth=TRUTH, n=24, seed=0, t=10.0, rate=20.0, obs=None):
    obs = obs or fm_obs()
    rng = np.random.default_rng(seed)
    H = np.linspace(0.04, 0.46, n)
    hkl = np.c_[H, H, np.zeros(n)]
    w = obs.model.modes(truth, hkl).energies[:, 0]
    E = w + rng.uniform(-0.6, 0.6, n)
    I0 = obs.intensity(truth, hkl, E)
    c = rng.poisson(I0 * rate * t)
    I = c / (rate * t)
    s = np.sqrt(np.maximum(c, 1)) / (rate * t)
    d = Dataset.empty()
    for i in range(n):
        d.append(H[i], hkl[i], E[i], I[i], s[i], t, "physics")
    return d


def fm_model(name="fm", **kw):
    args = dict(name=name, obs=fm_obs(), free=["J1", "J2", "D"], bounds=dict(BOUNDS), fixed={"S": 1.0},
                prior_mean={"J1": 4.2, "J2": 0.35, "D": 0.12}, prior_sigma={"J1": 1.0, "J2": 0.3, "D": 0.15})
    args.update(kw)
    return CandidateModel(**args)


def nn_model(**kw):
    args = dict(name="nn", obs=fm_obs(), free=["J1", "D"], bounds={"J1": BOUNDS["J1"], "D": BOUNDS["D"]},
                fixed={"S": 1.0, "J2": 0.0}, nested_in=["fm"])
    args.update(kw)
    return CandidateModel(**args)


def engine(models, **cfg):
    cfg.setdefault("mcmc", False)
    return InferenceEngine(models, InferenceConfig(**cfg), np.random.default_rng(0))


# ---------------------------------------------------------------------------------------------- formulas


def test_aic_is_chi2_plus_two_p():
    assert W.aic(10.0, 3) == 16.0
    assert W.aic(7.5, 0) == 7.5


def test_weights_hand_computed_equal_and_unequal_priors():
    w = W.model_weights({"a": 10.0, "b": 14.0}, {"a": 1.0, "b": 1.0})
    assert w["a"] == pytest.approx(1 / (1 + math.exp(-2)), rel=1e-12)
    # priors 0.2/0.8: w_a/w_b = exp(-5)*0.2 / (exp(-7)*0.8) = 0.25 e^2
    w = W.model_weights({"a": 10.0, "b": 14.0}, {"a": 2.0, "b": 8.0})
    r = 0.25 * math.exp(2)
    assert w["a"] == pytest.approx(r / (1 + r), rel=1e-12)
    assert sum(w.values()) == pytest.approx(1.0)


def test_evidence_ratio_entropy_margin():
    a, p = {"a": 10.0, "b": 14.0, "c": 30.0}, {"a": 1.0, "b": 1.0, "c": 1.0}
    assert W.evidence_ratio(a, p, "a", "b") == pytest.approx(math.exp(2), rel=1e-12)
    assert W.log_evidence_ratio(a, p, "a", "b") == pytest.approx(2.0)
    # huge differences are exact in log space and capped (finite JSON) in linear space
    assert W.evidence_ratio({"a": 0.0, "b": 5000.0}, {"a": 1, "b": 1}, "a", "b") == W.RATIO_CAP
    assert W.log_evidence_ratio({"a": 0.0, "b": 5000.0}, {"a": 1, "b": 1}, "a", "b") == pytest.approx(2500.0)
    assert W.evidence_ratio(a, p, "a", None) == W.RATIO_CAP
    assert W.entropy({"a": 0.5, "b": 0.5}) == pytest.approx(math.log(2))
    # floor 1e-12 on each weight, not renormalised
    assert W.entropy({"a": 1.0, "b": 0.0}) == pytest.approx(-1e-12 * math.log(1e-12), rel=1e-9)
    assert W.margin({"a": 0.7, "b": 0.2, "c": 0.1}) == pytest.approx(0.5)
    assert W.margin({"a": 1.0}) == 1.0


def test_state_decisive_and_ranking():
    obs = ObservationModel(Flat(), ObservationConfig(linewidth=0.5, resolution="none"))
    models = [CandidateModel("a", obs, [], {}, {"E0": 5.0}, prior=1.0),
              CandidateModel("b", obs, [], {}, {"E0": 6.0}, prior=1.0)]
    fits = {"a": FitResult({}, {}, np.zeros((0, 0)), [], 10.0, 5, 2.0, 10.0, []),
            "b": FitResult({}, {}, np.zeros((0, 0)), [], 10.0 + 2 * math.log(150), 5, 2.0, 10.0 + 2 * math.log(150), [])}
    st = InferenceState(fits, models)
    assert st.leader == "a" and st.runner_up == "b"
    assert st.evidence_ratio == pytest.approx(150.0)
    assert st.decisive(100.0) and not st.decisive(200.0)
    assert st.margin == pytest.approx(150 / 151 - 1 / 151)
    json.dumps(st.to_dict())


# ---------------------------------------------------------------------------------------------- fits


def test_fit_recovers_known_parameters_within_errors():
    d = synth(n=30, seed=1)
    eng = engine([fm_model()])
    st = eng.update(d, np.zeros(len(d)))
    f = st.fits["fm"]
    assert f.success and f.method == "laplace" and f.at_bounds == []
    for p in ("J1", "J2", "D"):
        assert abs(f.values[p] - TRUTH[p]) < 4 * f.stderr[p] + 1e-9, (p, f.values[p], f.stderr[p])
    assert 0.3 < f.redchi < 3.0
    assert f.aic == pytest.approx(f.chi2 + 6)
    assert f.n == len(d)
    assert f.cov.shape == (3, 3) and np.allclose(f.cov, f.cov.T)


def test_starts_come_from_the_prior_and_the_rng_never_the_truth():
    lo, hi = np.array([3.0, 0.0]), np.array([7.0, 1.2])
    pm, ps = np.array([4.2, np.nan]), np.array([0.01, np.nan])
    a = draw_starts(np.random.default_rng(3), 50, lo, hi, pm, ps)
    b = draw_starts(np.random.default_rng(3), 50, lo, hi, pm, ps)
    assert np.array_equal(a, b)
    assert np.all((a > lo) & (a < hi))
    assert np.allclose(a[:, 0], 4.2, atol=0.06)          # Gaussian prior N(4.2, 0.01)
    assert a[:, 1].std() > 0.2                            # no prior: uniform in the bounds


def test_laplace_covariance_is_inverse_fisher_for_a_linear_model():
    # I = background + amplitude * spec: exactly linear, so the Laplace covariance is (GᵀWG + Σ0⁻¹)⁻¹
    obs = ObservationModel(Flat(), ObservationConfig(linewidth=0.5, resolution="none"))
    m = CandidateModel("lin", obs, ["amplitude", "background"], {"amplitude": (0.0, 100.0), "background": (0.0, 10.0)},
                       {"E0": 5.0})
    rng = np.random.default_rng(0)
    E = np.linspace(2, 8, 25)
    hkl = np.zeros((25, 3))
    I0 = obs.intensity({"E0": 5.0, "amplitude": 20.0, "background": 1.0}, hkl, E)
    sig = 0.05 * I0 + 0.05
    d = Dataset.empty()
    for i in range(25):
        d.append(0.0, hkl[i], E[i], I0[i] + sig[i] * rng.standard_normal(), sig[i], 1.0, "physics")
    f = engine([m]).update(d, np.zeros(25)).fits["lin"]
    spec = obs.spectrum({"E0": 5.0}, hkl, E)
    G = np.c_[spec, np.ones(25)]
    F = (G / sig[:, None] ** 2).T @ G
    P = np.diag([12 / 100.0 ** 2, 12 / 10.0 ** 2])        # weak prior: uniform-over-bounds variance
    assert np.allclose(f.cov, np.linalg.inv(F + P), rtol=1e-4)
    # and the weighted least-squares solution itself
    x = np.linalg.solve(F, (G / sig[:, None] ** 2).T @ d.I)
    assert f.values["amplitude"] == pytest.approx(x[0], rel=1e-4)
    assert f.values["background"] == pytest.approx(x[1], rel=1e-4, abs=1e-6)


def test_parameter_at_bound_is_listed_and_excluded_from_the_joint_covariance():
    d = synth(n=30, seed=2)                                    # truth D = 0.28, below the lower bound 0.5
    f = engine([fm_model(bounds={"J1": (3, 7), "J2": (0, 1.2), "D": (0.5, 1.0)},
                         prior_mean={}, prior_sigma={})]).update(d, np.zeros(30)).fits["fm"]
    assert "D" in f.at_bounds
    k = f.free.index("D")
    assert np.all(f.cov[k, np.arange(3) != k] == 0)
    assert f.stderr["D"] > 0 and np.isfinite(f.stderr["D"])
    assert f.needs_escalation
    # the planning covariance is the joint inverse (F + prior precision)^-1 that ignores the bound: computed
    # here from finite differences of the intensity, it keeps the pinned direction's correlations
    obs = fm_obs()
    x = np.array([f.values[n] for n in f.free])
    lo, hi = np.array([3.0, 0.0, 0.5]), np.array([7.0, 1.2, 1.0])

    def inten(v):
        return obs.intensity({"S": 1.0, **dict(zip(f.free, v))}, d.hkl, d.E)
    G = np.empty((len(d), 3))
    for j in range(3):
        h = 1e-6 * (hi[j] - lo[j])
        e = np.eye(3)[j] * h
        G[:, j] = (inten(x + e) - inten(x)) / h if x[j] - lo[j] < h else (inten(x + e) - inten(x - e)) / (2 * h)
    A = G / d.sigma[:, None]
    joint = np.linalg.inv(A.T @ A + np.diag(12 / (hi - lo) ** 2))
    np.testing.assert_allclose(f.planning_cov(), joint, rtol=2e-3, atol=1e-12)
    assert np.all(f.planning_cov()[k, np.arange(3) != k] != 0)
    assert f.planning_cov()[k, k] >= f.cov[k, k] * (1 - 1e-9)


def test_laplace_pinned_stderr_is_one_sided_curvature():
    G = np.array([[1.0, 2.0], [1.0, -1.0], [0.5, 1.0]])
    sig = np.ones(3)
    lo, hi = np.array([0.0, 0.0]), np.array([10.0, 10.0])
    cov, pin = laplace_cov(G, sig, np.array([0.0, 5.0]), lo, hi, 1e-3)
    H = G.T @ G + np.diag(12 / (hi - lo) ** 2)
    assert pin.tolist() == [True, False]
    assert cov[0, 0] == pytest.approx(1 / H[0, 0])
    assert cov[1, 1] == pytest.approx(1 / H[1, 1])         # conditional on the pinned one
    assert cov[0, 1] == 0


def test_zero_free_parameter_models_use_chi2_only():
    obs = ObservationModel(Flat(), ObservationConfig(linewidth=0.5, background=0.1, amplitude=10, resolution="none"))
    a = CandidateModel("A", obs, [], {}, {"E0": 5.0}, prior=0.95)
    b = CandidateModel("B", obs, [], {}, {"E0": 5.5}, prior=0.05)
    E = np.array([4.5, 5.0, 5.5])
    hkl = np.zeros((3, 3))
    I = obs.intensity({"E0": 5.5}, hkl, E)
    d = Dataset.empty()
    for i in range(3):
        d.append(0.0, hkl[i], E[i], I[i], 0.2, 1.0, "physics")
    st = engine([a, b]).update(d, np.zeros(3))
    chi2_a = float(np.sum(((I - obs.intensity({"E0": 5.0}, hkl, E)) / 0.2) ** 2))
    assert st.fits["A"].chi2 == pytest.approx(chi2_a)
    assert st.fits["A"].aic == pytest.approx(chi2_a) and st.fits["B"].aic == pytest.approx(0.0)
    expect = 0.05 / (0.05 + 0.95 * math.exp(-chi2_a / 2))
    assert st.posterior["B"] == pytest.approx(expect)
    assert st.gradient("A", hkl, E, None).shape == (3, 0)


def test_nested_parent_never_fits_worse_than_its_child():
    # the child (J2 = 0) is the truth; the parent starts in a far corner with one cheap start and a tiny
    # evaluation cap, so on its own it stays trapped - the repair refits it from the child's optimum
    d = synth(truth={**TRUTH, "J2": 0.0}, n=20, seed=4)
    trapped = dict(prior_mean={}, prior_sigma={}, start={"J1": 3.01, "J2": 1.19, "D": 0.99})
    alone = engine([fm_model(**trapped)], n_starts=1, multistart_nfev=10, max_nfev=10).update(d, np.zeros(len(d)))
    child = engine([nn_model(nested_in=[])]).update(d, np.zeros(len(d))).fits["nn"]
    assert alone.fits["fm"].chi2 > child.chi2 + 5.0                   # the set-up really traps the parent
    events = []
    eng = InferenceEngine([fm_model(**trapped), nn_model()],
                          InferenceConfig(mcmc=False, n_starts=1, multistart_nfev=10, max_nfev=10),
                          np.random.default_rng(0), log=lambda t, x: events.append((t, x)))
    st = eng.update(d, np.zeros(len(d)))
    assert [e[0] for e in events] == ["nested_repair"] and events[0][1]["model"] == "fm"
    assert events[0][1]["chi2_before"] > events[0][1]["chi2_after"]
    # (the child's J2 = 0 sits on the parent's bound; the refit starts just inside it)
    assert st.fits["fm"].chi2 <= st.fits["nn"].chi2 * (1 + 1e-6)


def test_misspecified_model_escalates_at_batch_boundary_only():
    d = synth(n=24, seed=5)
    events = []
    eng = InferenceEngine([nn_model(nested_in=[])], InferenceConfig(mcmc=True, mcmc_steps=60, mcmc_walkers=8),
                          np.random.default_rng(0), log=lambda t, x: events.append((t, x)))
    st = eng.update(d, np.zeros(len(d)), batch_boundary=False)
    f = st.fits["nn"]
    assert f.redchi > 5 and f.needs_escalation and f.method == "laplace" and not events
    st = eng.update(d, np.zeros(len(d)), batch_boundary=True)
    assert st.fits["nn"].method == "mcmc"
    assert [e[0] for e in events] == ["escalation"]
    ev = events[0][1]
    assert ev["model"] == "nn" and ev["reason"] in ("high reduced chi2", "parameters at bounds")
    mc = st.fits["nn"].mcmc
    assert np.allclose(st.fits["nn"].cov, mc["cov"])
    assert st.fits["nn"].stderr["J1"] == pytest.approx(math.sqrt(mc["cov"][0, 0]))


def test_good_fit_does_not_escalate():
    d = synth(n=30, seed=1)
    events = []
    eng = InferenceEngine([fm_model()], InferenceConfig(mcmc=True), np.random.default_rng(0),
                          log=lambda t, x: events.append(t))
    st = eng.update(d, np.zeros(len(d)))
    assert st.fits["fm"].method == "laplace" and "escalation" not in events


def test_missing_emcee_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "emcee", None)
    with pytest.raises(MissingDependencyError, match="emcee"):
        InferenceEngine([fm_model()], InferenceConfig(mcmc=True), np.random.default_rng(0))
    InferenceEngine([fm_model()], InferenceConfig(mcmc=False), np.random.default_rng(0))  # fine without


def test_freeze_fixes_only_models_that_list_the_parameter():
    obs = fm_obs()
    a = CandidateModel("a", obs, ["J1", "D", "background"], {"J1": (3, 7), "D": (0, 1), "background": (0, 1)},
                       {"S": 1.0, "J2": 0.0}, frozen_after_discovery=["background"])
    b = CandidateModel("b", obs, ["J1", "D", "background"], {"J1": (3, 7), "D": (0, 1), "background": (0, 1)},
                       {"S": 1.0, "J2": 0.0})
    eng = engine([a, b])
    eng.freeze({"background": 0.02})
    assert "background" not in a.free and a.fixed["background"] == 0.02
    assert "background" in b.free
    st = eng.update(synth(n=20, seed=6), np.zeros(20))
    assert "background" not in st.fits["a"].values and st.fits["a"].aic == pytest.approx(st.fits["a"].chi2 + 4)
    assert st.fits["b"].aic == pytest.approx(st.fits["b"].chi2 + 6)


def test_state_dict_round_trip_and_json():
    d = synth(n=20, seed=7)
    eng = engine([fm_model(), nn_model()])
    st = eng.update(d, np.zeros(20))
    sd = json.loads(json.dumps(eng.state_dict()))
    eng2 = engine([fm_model(), nn_model()])
    eng2.load_state_dict(sd)
    assert eng2.state is not None
    for n in ("fm", "nn"):
        assert eng2.state.fits[n].values == pytest.approx(st.fits[n].values)
        assert np.allclose(eng2.state.fits[n].cov, st.fits[n].cov)
    assert eng2.state.posterior == pytest.approx(st.posterior)
    json.dumps(st.to_dict())
    # predict / gradient at the fit
    hkl = np.array([[0.2, 0.2, 0.0], [0.3, 0.3, 0.0]])
    assert st.predict("fm", hkl, [10.0, 20.0], None).shape == (2,)
    assert st.gradient("fm", hkl, [10.0, 20.0], None).shape == (2, 3)


def test_bad_candidate_definitions_name_the_key():
    with pytest.raises(ConfigError, match="models.x.params"):
        CandidateModel("x", fm_obs(), ["J1", "bogus"], {"J1": (3, 7), "bogus": (0, 1)}, {"S": 1, "J2": 0, "D": 0})
    with pytest.raises(ConfigError, match="needs parameters"):
        CandidateModel("x", fm_obs(), ["J1"], {"J1": (3, 7)}, {"S": 1})
    with pytest.raises(ConfigError, match="bounds"):
        CandidateModel("x", fm_obs(), ["J1"], {}, {"S": 1, "J2": 0, "D": 0})
    with pytest.raises(ConfigError, match="nested_in"):
        engine([fm_model(nested_in=["nope"])])


def test_build_candidates_from_config():
    pytest.importorskip("tasai_plugins.backends.analytic")
    from tasai.config import validate_config
    from tasai.inference import build_candidates
    cfg = validate_config({
        "window": {"h_min": 0.0, "h_max": 0.5, "e_min": 0.5, "e_max": 40.0},
        "observation": {"background": 0.01, "linewidth": 0.5, "resolution": "none"},
        "models": [
            {"name": "J1J2", "model": "fm_square", "params": {
                "J1": {"min": 2, "max": 10, "prior_mean": 4, "prior_sigma": 2}, "J2": {"min": -0.5, "max": 2},
                "D": {"min": 0, "max": 1}, "S": {"value": 1, "fixed": True}, "background": {"min": 0, "max": 1}},
             "frozen_after_discovery": ["background"]},
            {"name": "NN", "model": "fm_square", "nested_in": ["J1J2"], "prior": 3.0, "params": {
                "J1": {"min": 2, "max": 10}, "J2": {"value": 0, "fixed": True}, "D": {"min": 0, "max": 1},
                "S": {"value": 1, "fixed": True}}}]})
    ms = build_candidates(cfg)
    full, nn = ms
    assert full.free == ["J1", "J2", "D", "background"] and full.prior_mean == {"J1": 4.0}
    assert full.fixed["amplitude"] == 1.0 and nn.fixed["background"] == 0.01
    assert nn.nested_in == ["J1J2"] and nn.prior == 3.0
    d = synth(n=20, seed=8)
    st = InferenceEngine(ms, InferenceConfig(mcmc=False), np.random.default_rng(0)).update(d, np.zeros(20))
    assert st.leader == "J1J2"


def test_bound_penalty_option_costs_two_in_log_weight():
    obs = ObservationModel(Flat(), ObservationConfig(linewidth=0.5, resolution="none"))
    models = [CandidateModel("a", obs, [], {}, {"E0": 5.0}), CandidateModel("b", obs, [], {}, {"E0": 6.0})]
    z = np.zeros((0, 0))
    fits = {"a": FitResult({}, {}, z, [], 10.0, 5, 2.0, 10.0, ["x"]), "b": FitResult({}, {}, z, [], 10.0, 5, 2.0, 10.0, [])}
    assert InferenceState(fits, models).posterior["a"] == pytest.approx(0.5)
    st = InferenceState(fits, models, bound_penalty=True)
    assert st.posterior["a"] == pytest.approx(math.exp(-2) / (1 + math.exp(-2)))
    assert st.aic["a"] == 10.0 and st.leader == "b"


# ---------------------------------------------------------------------------------------------- batched MCMC


class TwoModeToy(ForwardModel):
    """Two modes with widths, and a third mode above J1 = 6 (so walker mode sets differ in shape)."""
    name = "two_mode_toy"
    param_names = ("J1", "J2", "D", "S")

    def modes(self, params, hkl):
        c = np.cos(2 * np.pi * np.asarray(hkl)[:, 0])
        w = 2 * params["S"] * 2 * params["J1"] * (1 - c) + params["D"]
        e = [w, w + 4 * params["J2"]]
        if params["J1"] > 6.0:
            e.append(w + 1.0)
        E = np.stack(e, axis=1)
        return Modes(E, np.full(E.shape, 0.5), widths=np.full(E.shape, 0.3 + 0.1 * params["D"]))


def test_walker_chi2_equals_per_vector_residuals():
    from tasai.physics.backend import as_hkl
    from tasai.inference.engine import walker_chi2
    for fwd in (FMToy(), TwoModeToy()):
        obs = ObservationModel(fwd, OBS)
        d = synth(n=20, seed=2, obs=obs)
        m = fm_model(obs=obs, free=["J1", "J2", "D", "amplitude"], bounds={**BOUNDS, "amplitude": (0.5, 2.0)})
        X = (as_hkl(d.hkl), np.asarray(d.E, float), np.asarray(d.I, float), np.asarray(d.sigma, float),
             np.linspace(0.0, 0.4, len(d)))
        resid = engine([m])._resid(m, X)
        lo, hi, _, _ = m.arrays()
        th = lo + np.random.default_rng(3).random((13, 4)) * (hi - lo)
        ref = np.array([float(resid(t) @ resid(t)) for t in th])
        got = walker_chi2(m, X)(th)
        assert got.shape == (13,)
        assert np.allclose(got, ref, rtol=1e-12, atol=0)
        assert np.ptp(ref) > 1.0  # the values differ between walkers, so the check is not vacuous


def test_vectorized_mcmc_gives_the_same_chain_as_per_walker():
    pytest.importorskip("emcee")
    from tasai.physics.backend import as_hkl
    from tasai.inference.engine import walker_chi2
    from tasai.inference.mcmc import run_mcmc
    d = synth(n=24, seed=1)
    m = fm_model()
    X = (as_hkl(d.hkl), np.asarray(d.E, float), np.asarray(d.I, float), np.asarray(d.sigma, float),
         np.zeros(len(d)))
    eng = engine([m])
    f = eng.update(d, np.zeros(len(d))).fits["fm"]
    resid = eng._resid(m, X)
    lo, hi, _, _ = m.arrays()
    x = np.array([f.values[k] for k in m.free])
    one = run_mcmc(lambda t: float(resid(t) @ resid(t)), x, f.cov, lo, hi, np.random.default_rng(4), 12, 120)
    vec = run_mcmc(walker_chi2(m, X), x, f.cov, lo, hi, np.random.default_rng(4), 12, 120, vectorized=True)
    for k in ("mean", "q05", "q95", "cov"):
        assert np.allclose(one[k], vec[k], rtol=1e-9, atol=1e-12), k
    assert one["acceptance"] == vec["acceptance"] and 0.05 < vec["acceptance"] < 0.95


def test_global_exploration_escapes_a_wrong_basin_and_records_the_others():
    """InferenceEngine(explore=N): the vectorised global scoring + polishing finds the best chi2 basin from a
    start hint in a wrong corner (a single local start can stay there), and other basins within basin_dchi2
    are recorded (distinct, worse, sorted) and survive the state round trip; explore=0 records none."""
    d = synth(n=10, seed=3)
    hint = {"J1": 6.9, "J2": 0.05, "D": 0.95}     # a wrong corner of the detailed-balance landscape (T = 5 K)
    plain, explored = [], []
    for s in range(4):
        for ex, out in ((0, plain), (400, explored)):
            m = fm_model(start=dict(hint), prior_mean={}, prior_sigma={})
            eng = InferenceEngine([m], InferenceConfig(mcmc=False, n_starts=1), np.random.default_rng(s), explore=ex)
            out.append(eng.update(d, None).fits["fm"])
    best = min(f.chi2 for f in plain + explored)
    assert max(f.chi2 for f in plain) > best + 10            # one local start can stay in the wrong basin
    assert all(f.chi2 == pytest.approx(best, abs=1e-3) for f in explored)
    assert all(f.basins == [] for f in plain)
    found = []
    for n, sd in ((4, 0), (6, 0), (6, 2)):
        m = fm_model()
        eng = InferenceEngine([m], InferenceConfig(mcmc=False), np.random.default_rng(0), explore=300,
                              basin_dchi2=9.0, basin_sep=0.02)
        st = eng.update(synth(n=n, seed=sd), None)
        f = st.fits["fm"]
        span = np.array([b - a for a, b in BOUNDS.values()])
        x0 = np.array([f.values[k] for k in m.free])
        c2 = [b["chi2"] for b in f.basins]
        assert c2 == sorted(c2) and all(f.chi2 <= c <= f.chi2 + 9.0 for c in c2)
        for b in f.basins:
            assert np.max(np.abs(np.array([b["values"][k] for k in m.free]) - x0) / span) > 0.02
        found += f.basins
        back = FitResult.from_dict(json.loads(json.dumps(f.to_dict())))
        assert back.basins == f.basins
    assert found                                              # few points: the likelihood is multimodal
    with pytest.raises(ValueError):
        InferenceEngine([fm_model()], InferenceConfig(mcmc=False), np.random.default_rng(0), explore=-1)


def test_prior_in_fit_is_the_map_estimate_and_reports_the_data_chi2():
    """MAP: the fit minimises chi2_data + sum((theta - mu)/s)^2 (checked against an independent scipy
    minimisation from many starts); FitResult.chi2 / aic stay the data's; off by default = maximum likelihood."""
    from scipy.optimize import minimize
    d = synth(n=6, seed=3)          # few points: the prior matters
    m = fm_model()
    X = (d.hkl, d.E, d.I, d.sigma, np.zeros(len(d)))
    mu = np.array([4.2, 0.35, 0.12])
    s = np.array([1.0, 0.3, 0.15])
    lo = np.array([b[0] for b in BOUNDS.values()])
    hi = np.array([b[1] for b in BOUNDS.values()])

    def chi2_data(x):
        p = {"J1": x[0], "J2": x[1], "D": x[2], "S": 1.0}
        r = (d.I - m.obs.intensity(p, d.hkl, d.E, None)) / d.sigma
        return float(r @ r)

    def best_of(fun):
        rng = np.random.default_rng(0)
        outs = [minimize(fun, lo + (hi - lo) * rng.uniform(0.05, 0.95, 3), method="L-BFGS-B",
                         bounds=list(zip(lo, hi))) for _ in range(40)]
        return min(outs, key=lambda o: o.fun)

    ref_map = best_of(lambda x: chi2_data(x) + float(np.sum(((x - mu) / s) ** 2)))
    f = engine([fm_model()], prior_in_fit=True, n_starts=12).update(d, np.zeros(len(d))).fits["fm"]
    x = np.array([f.values[k] for k in ("J1", "J2", "D")])
    obj = chi2_data(x) + float(np.sum(((x - mu) / s) ** 2))
    assert obj <= ref_map.fun + 1e-3 * (1 + ref_map.fun)          # at least as good as the independent optimum
    np.testing.assert_allclose(x, ref_map.x, atol=2e-2)
    assert f.chi2 == pytest.approx(chi2_data(x), rel=1e-6)           # the data's chi2, not the objective
    assert f.aic == pytest.approx(f.chi2 + 6)
    # maximum likelihood (the default) gives a different estimate with a lower data chi2
    f0 = engine([fm_model()], n_starts=12).update(d, np.zeros(len(d))).fits["fm"]
    x0 = np.array([f0.values[k] for k in ("J1", "J2", "D")])
    assert f0.chi2 <= f.chi2 + 1e-9 and np.max(np.abs(x0 - x)) > 1e-3
    assert np.sum(((x - mu) / s) ** 2) < np.sum(((x0 - mu) / s) ** 2)   # the MAP estimate sits nearer the prior


def test_prior_in_fit_escalation_samples_the_posterior_and_keeps_the_data_chi2():
    d = synth(n=24, seed=5)
    m = nn_model(nested_in=[], prior_mean={"J1": 4.0, "D": 0.2}, prior_sigma={"J1": 0.5, "D": 0.1})
    eng = InferenceEngine([m], InferenceConfig(mcmc=True, mcmc_steps=60, mcmc_walkers=8, prior_in_fit=True),
                          np.random.default_rng(0))
    eng.update(d, np.zeros(len(d)), batch_boundary=False)
    f = eng.update(d, np.zeros(len(d)), batch_boundary=True).fits["nn"]
    assert f.method == "mcmc"
    p = {"J1": f.values["J1"], "D": f.values["D"], "J2": 0.0, "S": 1.0}
    r = (d.I - m.obs.intensity(p, d.hkl, d.E, None)) / d.sigma
    assert f.chi2 == pytest.approx(float(r @ r), rel=1e-6) and f.aic == pytest.approx(f.chi2 + 4)
    # the chain's log-probability included the prior: its best point's -2 log p exceeds the data chi2 there
    best = np.asarray(f.mcmc["best"], float)
    pb = {"J1": best[0], "D": best[1], "J2": 0.0, "S": 1.0}
    rb = (d.I - m.obs.intensity(pb, d.hkl, d.E, None)) / d.sigma
    pen = ((best[0] - 4.0) / 0.5) ** 2 + ((best[1] - 0.2) / 0.1) ** 2
    assert f.mcmc["best_chi2"] == pytest.approx(float(rb @ rb) + pen, rel=1e-6)
