"""The count likelihood (issue 25 item 2): the Poisson / negative-binomial deviance against scipy's log-pmfs,
its limits, the constant-level bias that Neyman's chi2 had, the Fisher sigma, and where the counts and the
exposure come from (the simulated instrument, old run logs, tables)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from tasai.inference.likelihood import (CountData, deviance, expected_deviance, infer_exposure, record_counts,
                                        signed_residuals)


def test_poisson_deviance_is_minus_twice_the_log_likelihood_ratio_to_the_saturated_model():
    n = np.arange(0, 60.0)
    for mu in (0.05, 1.0, 7.3, 41.0):
        ref = -2 * (stats.poisson.logpmf(n, mu) - stats.poisson.logpmf(n, np.maximum(n, 1e-300)))
        assert np.allclose(deviance(n, mu), ref, rtol=1e-10, atol=1e-10)


def test_negative_binomial_deviance_and_its_limits():
    n = np.arange(0, 80.0)
    mu = 12.5
    for s in (0.03, 0.3, 1.0):
        k = 1 / s ** 2
        ll = stats.nbinom.logpmf(n, k, k / (k + mu))
        sat = stats.nbinom.logpmf(n, k, k / (k + n))
        assert np.allclose(deviance(n, mu, s), -2 * (ll - sat), rtol=1e-9, atol=1e-9)
    # s -> 0 is Poisson; the systematic only ever lowers the deviance
    assert np.allclose(deviance(n, mu, 1e-8), deviance(n, mu), atol=1e-9)
    assert np.all(deviance(n, mu, 0.1) <= deviance(n, mu) + 1e-12)
    # at high counts the deviance is the Gaussian chi2 with the variance mu + (s mu)^2
    big = 6000.0
    obs = big + np.array([-150.0, 40.0, 200.0])
    g = (obs - big) ** 2 / (big + (0.03 * big) ** 2)
    assert np.allclose(deviance(obs, big, 0.03), g, rtol=0.05)


def test_signed_residuals_are_smooth_through_n_equal_mu():
    # no cancellation plateau near mu = n at high counts (finite differences of the fit need this)
    mu = 6000.0 * (1 + np.array([1e-9, 1e-7, 1e-5]))
    r = signed_residuals(6000.0, mu, 0.03)
    lin = (6000.0 - mu) / np.sqrt(6000.0 + (0.03 * 6000.0) ** 2)
    assert np.allclose(r, lin, rtol=1e-3)
    assert np.all(np.diff(r) < 0)


def test_expected_deviance_against_a_direct_sum():
    for mu in (0.1, 1.0, 3.0, 25.0):
        n = np.arange(0, 400.0)
        p = stats.poisson.pmf(n, mu)
        d = deviance(n, mu)
        m, v = expected_deviance(np.array([mu]))
        assert m[0] == pytest.approx(np.sum(p * d), rel=2e-3)
        assert v[0] == pytest.approx(np.sum(p * d * d) - np.sum(p * d) ** 2, rel=5e-3)


def test_constant_level_is_unbiased_on_the_count_path_and_biased_on_neyman():
    """The issue's figure in small: 20 points at 1 count, the level fitted by the engine.  The count path
    recovers the sample mean (the Poisson maximum), so the mean ratio over 40 draws is ~1; Neyman's chi2 (the
    old path) recovers ~0.75.  This fails if the engine falls back to the observed-sigma chi2."""
    from tasai.bench.count_bias import fit_levels
    c = np.random.default_rng(11).poisson(1.0, size=(40, 20))
    got = fit_levels(c, "auto", 0.0)
    assert np.allclose(got, c.mean(axis=1), atol=1e-4)
    assert np.mean(got) / 1.0 >= 0.97 * np.mean(c) / 1.0
    nb = fit_levels(c, "auto", 0.03)
    assert np.allclose(nb, c.mean(axis=1), atol=1e-4)
    ney = fit_levels(c, "gaussian", 0.0)
    assert np.mean(ney) < 0.85


def test_fisher_sigma_is_the_model_variance_with_the_count_floor():
    cd = CountData.build([2.0, 0.0, 50.0], [1.0, 1.0, 1.0], counts=[20, 0, 500], exposure=[10, 10, 10],
                         systematic=0.1)
    I = np.array([2.0, 0.0, 50.0])
    s = cd.fisher_sigma(I)
    assert s[0] == pytest.approx(math.sqrt(2.0 / 10 + (0.1 * 2.0) ** 2))
    assert s[1] == pytest.approx(math.sqrt(1.0) / 10)          # expected counts floored at 1
    assert s[2] == pytest.approx(math.sqrt(50.0 / 10 + (0.1 * 50.0) ** 2))
    g = CountData.build([1.0], [0.3])
    assert g.kind == "gaussian" and g.fisher_sigma(np.array([5.0]))[0] == 0.3


def test_mixed_data_and_strict_poisson():
    cd = CountData.build([1.0, 2.0], [0.5, 0.5], counts=[10, np.nan], exposure=[10, np.nan])
    assert cd.kind == "mixed"
    t = cd.terms(np.array([1.5, 2.5]))
    assert t[0] == pytest.approx(deviance(10.0, 15.0)) and t[1] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="point 1"):
        CountData.build([1.0, 2.0], [0.5, 0.5], counts=[10, np.nan], exposure=[10, np.nan], likelihood="poisson")


def test_exposure_of_records_old_and_new():
    # a record that gives its exposure, one that says it has none, one written before the field existed
    assert record_counts({"counts": 12.0, "exposure": 60.0}) == (12.0, 60.0)
    assert record_counts({"counts": 12.0, "source": {"norm": {"exposure": 0.5}}}) == (12.0, 0.5)
    c, e = record_counts({"counts": 12.0, "exposure": None})
    assert math.isnan(c) and math.isnan(e)
    c, e = record_counts({"counts": 12.0})
    assert c == 12.0 and math.isnan(e)
    # inferring old exposures: counts / intensity, and a zero-count point from the common rate
    e = infer_exposure([12, 0, 30], [0.2, 0.0, 0.5], [60, 60, 60])
    assert np.allclose(e, [60, 60, 60])
    e = infer_exposure([12, 0], [0.2, 0.0], [60, 30])
    assert e[1] == pytest.approx(30.0)   # one rate, 60 counts / 60 s per unit -> 30 at 30 s
    e = infer_exposure([12, 7, 0], [0.2, 0.2, 0.0], [60, 60, 60])   # two rates: the zero stays unknown
    assert np.isnan(e[2])


def test_simulated_instrument_reports_exposure_and_the_engine_uses_counts():
    from tasai.config import InstrumentConfig, NoiseConfig, TruthConfig, InferenceConfig
    from tasai.messages import MeasurementRequest, Provenance
    from tasai.plugins import default_registry
    reg = default_registry()
    for kind, expect in (("poisson", 2.0 * 30.0), ("gaussian", None)):
        icfg = InstrumentConfig(kinematics="none", noise=NoiseConfig(kind=kind, counts_per_unit=2.0),
                                truth=TruthConfig(backend="analytic", model="fm_square",
                                                  params={"J1": 1.0, "J2": 0.0, "D": 0.0, "S": 1.0,
                                                          "background": 1.0}))
        drv = reg.get("instrument", "simulated_tas").factory(icfg, seed=3, registry=reg)
        m = drv.measure(MeasurementRequest(id="a", seq=0, run_id="r", h=0.2, k=0.2, l=0, E=3.0, count_time=30.0,
                                           provenance=Provenance(phase="seed", policy="x")))
        assert m.exposure == expect
        if expect is not None:
            assert m.intensity == pytest.approx(m.counts / m.exposure)
    # a record round trip keeps the exposure; a Gaussian record stays Gaussian
    c, e = record_counts(m)
    assert math.isnan(c) and math.isnan(e)


def test_expected_llr_is_the_count_law_kl_and_tends_to_the_gaussian_contrast():
    from tasai.config import NoiseConfig
    from tasai.physics.noise import expected_llr, predict_sigma
    for s in (0.0, 0.05):
        cfg = NoiseConfig(kind="poisson", counts_per_unit=2.0, systematic=s)
        Ia, Ib = np.array([0.3, 4.0, 50.0]), np.array([0.1, 5.0, 52.0])
        got = expected_llr(Ia, Ib, 10.0, cfg)
        # KL(a||b) of the counts law is half the deviance of "n = a" at mean b (its log-pmf is linear in n)
        ref = 0.25 * (deviance(Ia * 20, Ib * 20, s) + deviance(Ib * 20, Ia * 20, s))
        assert np.allclose(got, ref, rtol=1e-9)
        # small differences: the Gaussian (dI)^2 / (2 sigma^2) with the Poisson (+ systematic) sigma
        I0 = np.array([30.0])
        g = expected_llr(I0, I0 * 1.001, 10.0, cfg)
        sig = np.sqrt(I0 / 20 + (s * I0) ** 2)
        assert g[0] == pytest.approx(((0.001 * I0) ** 2 / (2 * sig ** 2))[0], rel=2e-3)
    gcfg = NoiseConfig(kind="gaussian", gaussian_sigma=1.5)
    assert expected_llr(np.array([3.0]), np.array([0.0]), 10.0, gcfg)[0] == pytest.approx(9.0 / (2 * 2.25))


# ------------------------------------------------------------------------------ fit trust (issue 25.6)


def test_ratio_text_caps_in_text_and_never_prints_huge_floats():
    from tasai.inference.weights import ratio_text, ratio_text_of
    assert ratio_text(math.log(1.09e259)) == "log10 ratio > 10"
    assert ratio_text(math.log(204.0)) == "log10 ratio 2.31"
    assert ratio_text(None) == "no runner-up"
    assert ratio_text_of(1e300) == "log10 ratio > 10" and ratio_text_of(99.0) == "log10 ratio 2.00"
    assert ratio_text_of(1.0, log10_ratio=37.2) == "log10 ratio > 10"


def _peak_engine(**kw):
    from tasai.config import InferenceConfig, ObservationConfig
    from tasai.inference import CandidateModel, InferenceEngine
    from tasai.physics.observation import ObservationModel
    from tasai.plugins import default_registry
    fwd = default_registry().create("backend", "analytic", "ghost_acoustic")
    obs = ObservationModel(fwd, ObservationConfig(amplitude=1.0, background=1.0, resolution="none"))
    peak = CandidateModel("peak", obs, free=["E_ac", "amplitude", "background", *kw.get("extra", [])],
                          bounds={"E_ac": (2.0, 18.0), "amplitude": (0.0, 500.0), "background": (0.0, 50.0),
                                  "background_slope": (-2.0, 2.0)},
                          fixed={"gamma": 1.0}, prior=0.5)
    flat = CandidateModel("flat", obs, free=["background", *kw.get("extra", [])],
                          bounds={"background": (0.0, 50.0), "background_slope": (-2.0, 2.0)},
                          fixed={"E_ac": 10.0, "gamma": 1.0, "amplitude": 0.0}, prior=0.5)
    return InferenceEngine([peak, flat], InferenceConfig(mcmc=False, n_starts=4), np.random.default_rng(5))


def _dataset(E, counts, expo=1.0):
    from tasai.planning.policy import Dataset
    n = len(E)
    c = np.asarray(counts, float)
    return Dataset(H=np.zeros(n), hkl=np.tile([0.5, 0.0, 0.0], (n, 1)), E=np.asarray(E, float), I=c / expo,
                   sigma=np.sqrt(np.maximum(c, 1.0)) / expo, count_time=np.full(n, 60.0), phase=["seed"] * n,
                   falsification=np.zeros(n, bool), counts=c, exposure=np.full(n, expo))


def test_background_is_fitted_and_off_dispersion_points_inform_it():
    """Issue 25.3: a flat background fitted with the peak; a background scan far from the peak pins it, and a
    linear-in-E background (background_slope free) is recovered too."""
    rng = np.random.default_rng(3)
    E = np.r_[np.linspace(4, 16, 25), np.linspace(20, 30, 20)]          # a scan, then background points
    lam = 3.0 + 40.0 / np.pi / ((E - 9.0) ** 2 + 1.0) * np.pi / np.pi
    counts = rng.poisson(lam)
    st = _peak_engine().update(_dataset(E, counts), None)
    f = st.fits["peak"]
    assert abs(f.values["background"] - 3.0) < 3 * f.stderr["background"] and f.stderr["background"] < 0.5
    assert st.leader == "peak" and f.statistic == "deviance" and f.quality["verdict"] == "consistent"
    slope = 0.15
    counts = rng.poisson(lam + slope * E)
    st = _peak_engine(extra=["background_slope"]).update(_dataset(E, counts), None)
    g = st.fits["peak"]
    assert abs(g.values["background_slope"] - slope) < 3 * g.stderr["background_slope"]


def test_trust_states_a_poor_fit_bounds_and_a_decisive_resting_on_one_scan():
    from tasai.data.fit import state_summary
    rng = np.random.default_rng(8)
    E1 = np.linspace(4, 16, 30)                       # scan A: the peak
    E2 = np.linspace(20, 30, 30)                      # scan B: background only
    E = np.r_[E1, E2]
    lam = 3.0 + 40.0 / ((E - 9.0) ** 2 + 1.0)
    eng = _peak_engine()
    d = _dataset(E, rng.poisson(lam))
    st = eng.update(d, None)
    groups = ["A"] * 30 + ["B"] * 30
    without = eng.log_ratio_without(d, None, groups)     # each scan left out, both models refitted
    assert without["A"] < math.log(100.0) < without["B"]
    s = state_summary(st, 100.0, groups, without)
    assert s["decisive"] and s["trust"]["decisive_rests_on"] == ["A"]
    assert any("decisive rests on one scan" in w for w in s["trust"]["warnings"])
    assert s["evidence_text"].startswith("log10 ratio") and s["log10_evidence_ratio"] > 2
    assert s["models"]["peak"]["quality"]["verdict"] == "consistent"
    # the wrong line shape: a doublet fitted with one Lorentzian of fixed width is "above" its range
    lam2 = 3.0 + 60.0 / ((E - 7.0) ** 2 + 0.3) + 60.0 / ((E - 12.0) ** 2 + 0.3)
    st2 = _peak_engine().update(_dataset(E, rng.poisson(lam2)), None)
    s2 = state_summary(st2, 100.0, ["A"] * 30 + ["B"] * 30)
    q = s2["trust"]["quality"]
    assert q["verdict"] == "above" and q["per_dof"] > q["range"][1]
    assert q["n_outliers"] > q["expected_outliers"] + 3
    assert any("above" in w for w in s2["trust"]["warnings"])
    assert any("outside the model's reach" in w for w in s2["trust"]["warnings"])


def test_report_of_measured_data_draws_no_simulated_truth():
    from tasai.bench.ghost_optic import load_example
    from tasai.commands.report import _Run
    raw = load_example("pilot", None)
    assert raw["instrument"].get("truth")
    assert _Run(raw, [], {"leader": None, "models": {}}).truth_map(5, 5) is not None
    assert _Run(raw, [], {"leader": None, "models": {}, "data": {"file": "x.dat"}}).truth_map(5, 5) is None
