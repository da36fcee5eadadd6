"""info_rate refinement policy: the InfoGain and contrast formulas on hand-computed cases, the set gain
(diminishing returns, marginal gains), live-model selection, diagnostic seeds, registration and speed."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from tasai.physics.backend import ForwardModel, Modes
from tasai.config import InferenceConfig, NoiseConfig, ObservationConfig
from tasai.errors import ConfigError, UsageError
from tasai.inference import CandidateModel, FitResult, InferenceEngine, InferenceState
from tasai.instrument import Position
from tasai.physics.noise import predict_sigma
from tasai.physics.observation import ObservationModel
from tasai.planning.policy import Dataset, LoopContext, Proposal
from tasai.physics.window import Candidates, Cut
from tasai_plugins.policies.info_rate import InfoRatePolicy, high_symmetry_h

NOISE = {"kind": "poisson", "counts_per_unit": 20.0, "systematic": 0.03}


class Line(ForwardModel):
    """One mode whose energy depends on H linearly: E0 + slope*H."""
    name = "line"
    param_names = ("E0", "slope")

    def modes(self, params, hkl):
        H = np.asarray(hkl)[:, 0]
        return Modes(params["E0"] + params["slope"] * H, np.ones(len(H)))


OBS = ObservationConfig(amplitude=10.0, background=0.1, linewidth=0.5, resolution="none")
CUT = Cut(np.zeros(3), np.array([1.0, 1.0, 0.0]), (0.0, 1.0), (0.5, 20.0))


def cands(n_h=20, n_e=25, h=(0.0, 1.0)):
    H = np.repeat(np.linspace(*h, n_h), n_e)
    E = np.tile(np.linspace(0.5, 20.0, n_e), n_h)
    return Candidates(H, E, CUT.hkl(H), np.zeros(len(H)))


def ctx_for(state, c, data=None, planned=None, t=10.0):
    return LoopContext(cut=CUT, data=data if data is not None else Dataset.empty(), instrument=None,
                       position=Position(0, 0, 0, 5), rng=np.random.default_rng(0), candidates=c, count_time=t,
                       inference=state, planned=planned or [])


def state_with(models_fits):
    models = [m for m, _ in models_fits]
    return InferenceState({m.name: f for m, f in models_fits}, models)


def linear_fit(name="lin", aic=0.0, cov=None, values=None):
    obs = ObservationModel(Line(), OBS)
    m = CandidateModel(name, obs, ["amplitude", "background"], {"amplitude": (0, 100), "background": (0, 5)},
                       {"E0": 5.0, "slope": 4.0})
    cov = np.array([[0.5, 0.01], [0.01, 0.002]]) if cov is None else cov
    values = values or {"amplitude": 10.0, "background": 0.1}
    f = FitResult(values, {k: math.sqrt(cov[i, i]) for i, k in enumerate(values)}, cov, list(values), aic, 10,
                  1.0, aic, [])
    return m, f


def test_infogain_matches_hand_computation():
    m, f = linear_fit()
    st = state_with([(m, f)])
    c = cands()
    pool = InfoRatePolicy(noise=NOISE, forced_seeds=False).score(ctx_for(st, c), c)
    p = m.params(f.values)
    I = m.obs.intensity(p, c.hkl, c.E)
    g = np.c_[m.obs.spectrum(p, c.hkl, c.E), np.ones(len(c))]       # dI/d(amplitude), dI/d(background)
    sig = np.sqrt(np.maximum(I * 20 * 10, 1.0)) / 200.0
    sig = np.sqrt(sig ** 2 + (0.03 * I) ** 2)
    expect = 0.5 * np.log(1 + np.einsum("ij,jk,ik->i", g, f.cov, g) / sig ** 2)
    assert np.allclose(pool.info, expect, rtol=1e-6)
    assert np.allclose(pool.extra["sigma"], predict_sigma(I, 10.0, NoiseConfig(**NOISE)))
    assert np.all(pool.count_time == 10.0) and pool.gamma == 0.7
    # one point: gain_fn equals info; sets have diminishing returns
    i, j = int(np.argmax(pool.info)), int(np.argsort(-pool.info)[1])
    assert pool.gain_fn([i]) == pytest.approx(pool.info[i], rel=1e-9)
    assert pool.gain_fn([]) == 0.0
    assert pool.gain_fn([i, j]) < pool.info[i] + pool.info[j]
    assert pool.gain_fn([i, j]) > max(pool.info[i], pool.info[j])
    assert pool.gain_fn([i, i]) < 2 * pool.info[i]
    mg = pool.extra["marginal_gain"]([i])
    assert mg[j] == pytest.approx(pool.gain_fn([i, j]) - pool.gain_fn([i]), rel=1e-9)
    assert np.allclose(pool.extra["marginal_gain"]([]), pool.info)


def test_joint_gain_is_half_logdet():
    m, f = linear_fit()
    st = state_with([(m, f)])
    c = cands()
    pool = InfoRatePolicy(noise=NOISE, forced_seeds=False).score(ctx_for(st, c), c)
    S = [3, 60, 200, 201]
    p = m.params(f.values)
    g = np.c_[m.obs.spectrum(p, c.hkl[S], c.E[S]), np.ones(len(S))]
    sig = predict_sigma(m.obs.intensity(p, c.hkl[S], c.E[S]), 10.0, NoiseConfig(**NOISE))
    L = np.linalg.cholesky(f.cov)
    M = np.eye(2) + L.T @ (g / sig[:, None] ** 2).T @ g @ L
    assert pool.gain_fn(S) == pytest.approx(0.5 * np.linalg.slogdet(M)[1], rel=1e-9)


def _nb_contrast(Ia, Ib, t, noise):
    """By hand: the symmetrised KL divergence between the counts laws of two predicted intensities - negative
    binomial, mean I r t, shape 1/s^2 (tasai.inference.likelihood) - whose log-likelihood is linear in n."""
    r = noise.counts_per_unit * t
    a, b, k = np.maximum(Ia * r, 1e-9), np.maximum(Ib * r, 1e-9), 1.0 / noise.systematic ** 2
    kl_ab = a * np.log(a / b) - (a + k) * np.log((a + k) / (b + k))
    kl_ba = b * np.log(b / a) - (b + k) * np.log((b + k) / (a + k))
    return 0.5 * (kl_ab + kl_ba)


def test_contrast_term_between_fixed_models():
    obs = ObservationModel(Line(), OBS)
    a = CandidateModel("A", obs, [], {}, {"E0": 5.0, "slope": 4.0}, prior=1.0)
    b = CandidateModel("B", obs, [], {}, {"E0": 6.0, "slope": 4.0}, prior=1.0)
    z = np.zeros((0, 0))
    fa = FitResult({}, {}, z, [], 10.0, 5, 2.0, 10.0, [])
    fb = FitResult({}, {}, z, [], 12.0, 5, 2.0, 12.0, [])
    st = InferenceState({"A": fa, "B": fb}, [a, b])
    c = cands()
    pool = InfoRatePolicy(noise=NOISE, contrast_weight=1.0, forced_seeds=False).score(ctx_for(st, c), c)
    IA = obs.intensity(a.params({}), c.hkl, c.E)
    IB = obs.intensity(b.params({}), c.hkl, c.E)
    nz = NoiseConfig(**NOISE)
    var = 0.5 * (predict_sigma(IA, 10.0, nz) ** 2 + predict_sigma(IB, 10.0, nz) ** 2)
    wB = st.posterior["B"]                                  # 1/(1+e) with AIC difference 2
    assert wB == pytest.approx(1 / (1 + math.e))
    assert np.allclose(pool.extra["info_refine"], 0.0)
    assert np.allclose(pool.info, wB * _nb_contrast(IA, IB, 10.0, nz))
    # where the two predictions are close, the counts law's contrast is the Gaussian (dI)^2 / (2 sigma^2)
    close = np.abs(IA - IB) < 0.05 * IA
    assert close.any() and np.allclose(_nb_contrast(IA, IB, 10.0, nz)[close], ((IA - IB) ** 2 / (2 * var))[close],
                                       rtol=0.1)
    assert pool.extra["live"] == ["A", "B"]
    # weight 0 switches it off
    p0 = InfoRatePolicy(noise=NOISE, contrast_weight=0.0, forced_seeds=False).score(ctx_for(st, c), c)
    assert np.allclose(p0.info, 0.0)


def test_models_below_live_threshold_are_ignored():
    m1, f1 = linear_fit("a", aic=0.0)
    m2, f2 = linear_fit("b", aic=30.0, values={"amplitude": 30.0, "background": 0.5})   # weight ~ e^-15 < 1e-3
    st = state_with([(m1, f1), (m2, f2)])
    c = cands()
    pool = InfoRatePolicy(noise=NOISE, forced_seeds=False).score(ctx_for(st, c), c)
    solo = InfoRatePolicy(noise=NOISE, forced_seeds=False).score(ctx_for(state_with([(m1, f1)]), c), c)
    assert pool.extra["live"] == ["a"]
    assert np.allclose(pool.info, solo.info)


def test_high_symmetry_points_and_forced_diagnostic_seeds():
    cut = Cut(np.zeros(3), np.array([1.0, 1.0, 0.0]), (0.5, 1.7), (0.5, 30.0))
    assert np.allclose(high_symmetry_h(cut, np.linspace(0.5, 1.7, 25)), [0.5, 1.0, 1.5])
    assert len(high_symmetry_h(Cut(np.zeros(3), np.array([1.0, 1.0, 0.0]), (0.02, 0.48), (0, 1)),
                               np.linspace(0.02, 0.48, 10))) == 0
    fm = Cut(np.zeros(3), np.array([1.0, 1.0, 0.0]), (0.02, 0.48), (0, 1))
    assert np.allclose(high_symmetry_h(fm, np.linspace(0.02, 0.48, 10), tol=0.03), [0.0, 0.5])
    assert np.allclose(high_symmetry_h(Cut(np.array([0.0, 0.5, 0]), np.array([1.0, 0, 0]), (0, 1), (0, 1)),
                                       np.linspace(0, 1, 11)), [0.0, 0.5, 1.0])
    m, f = linear_fit()
    st = state_with([(m, f)])
    c = cands(n_h=21)                                        # H = 0, 0.05, ..., 1: HS points 0, 0.5, 1
    pol = InfoRatePolicy(noise=NOISE, diagnostic_boost=2.0)
    base = InfoRatePolicy(noise=NOISE, forced_seeds=False).score(ctx_for(st, c), c).info
    pool = pol.score(ctx_for(st, c), c)
    hit = np.flatnonzero(pool.extra["diagnostic"])
    assert sorted(np.round(c.H[hit], 6).tolist()) == [0.0, 0.5, 1.0]
    assert np.allclose(pool.extra["diagnostic"][hit], 2.0 * base.max())
    # each boosted candidate is its column's brightest point (on the predicted branch)
    I = m.obs.intensity(m.params(f.values), c.hkl, c.E)
    for i in hit:
        col = np.flatnonzero(np.isclose(c.H, c.H[i]))
        assert I[i] == pytest.approx(I[col].max())
    # a measured (or planned) point near H = 0.5 removes that seed; gain_fn counts a column once
    d = Dataset.empty()
    d.append(0.51, CUT.hkl([0.51])[0], 7.0, 1.0, 0.1, 10.0, "physics")
    pool2 = pol.score(ctx_for(st, c, data=d, planned=[Proposal(H=1.0, E=5.0, hkl=(1.0, 1.0, 0.0))]), c)
    hit2 = np.flatnonzero(pool2.extra["diagnostic"])
    assert np.round(c.H[hit2], 6).tolist() == [0.0]
    i = int(hit2[0])
    assert pool2.gain_fn([i]) == pytest.approx(pool2.info[i])
    assert pool2.gain_fn([i, i]) - pool2.gain_fn([i]) < pool2.extra["diagnostic"][i]


def test_needs_inference_and_noise():
    c = cands()
    with pytest.raises(UsageError, match="ctx.inference"):
        InfoRatePolicy(noise=NOISE).score(ctx_for(None, c), c)
    m, f = linear_fit()
    with pytest.raises(UsageError, match="noise"):
        InfoRatePolicy().score(ctx_for(state_with([(m, f)]), c), c)


def test_registered_with_validated_options():
    from tasai.plugins import Registry, get_plugin_manager
    reg = Registry(get_plugin_manager(load_entrypoints=False))
    spec = reg.get("refinement", "info_rate")
    assert spec.options is not None and spec.options().gamma == 0.7
    pol = reg.create("refinement", "info_rate", gamma=0.5, contrast_weight=2.0)
    assert pol.gamma == 0.5
    with pytest.raises(ConfigError, match="gamma"):
        reg.create("refinement", "info_rate", gamma=-1)
    with pytest.raises(ConfigError, match="unknown key"):
        reg.create("refinement", "info_rate", gammma=0.5)


def test_scoring_1000_candidates_is_fast_with_a_real_fit():
    obs = ObservationModel(Line(), OBS)
    m = CandidateModel("lin", obs, ["E0", "slope", "amplitude", "background"],
                       {"E0": (2, 8), "slope": (0, 10), "amplitude": (1, 50), "background": (0, 2)}, {})
    rng = np.random.default_rng(0)
    H = rng.uniform(0, 1, 40)
    E = 5 + 4 * H + rng.normal(0, 0.7, 40)
    hkl = CUT.hkl(H)
    I = obs.intensity({"E0": 5, "slope": 4, "amplitude": 10, "background": 0.1}, hkl, E)
    d = Dataset.empty()
    for k in range(40):
        d.append(H[k], hkl[k], E[k], I[k] + 0.05 * rng.standard_normal(), 0.05 + 0.03 * I[k], 10.0, "physics")
    st = InferenceEngine([m], InferenceConfig(mcmc=False), rng).update(d, np.zeros(40))
    c = cands(n_h=40, n_e=25)
    assert len(c) == 1000
    pol = InfoRatePolicy(noise=NOISE)
    ctx = ctx_for(st, c)
    pol.score(ctx, c)
    ts = []
    for _ in range(15):
        t0 = time.perf_counter()
        pol.score(ctx, c)
        ts.append(time.perf_counter() - t0)
    assert np.median(ts) < 0.05          # generous on a shared machine; `tasai bench latency` reports the figure


def test_a_optimal_criterion_hand_computed():
    """a_optimal: a point removes |Σg|²/(σ²+gᵀΣg) of tr Σ (as a fraction of tr Σ); a set S leaves the Laplace
    posterior (Σ⁻¹ + Gᵀ W G)⁻¹; marginal gains agree with gain_fn differences."""
    m, f = linear_fit()
    st = state_with([(m, f)])
    c = cands()
    pool = InfoRatePolicy(noise=NOISE, forced_seeds=False, criterion="a_optimal").score(ctx_for(st, c), c)
    p = m.params(f.values)
    I = m.obs.intensity(p, c.hkl, c.E)
    g = np.c_[m.obs.spectrum(p, c.hkl, c.E), np.ones(len(c))]
    sig = predict_sigma(I, 10.0, NoiseConfig(**NOISE))
    S = f.cov
    Sg = g @ S
    expect = np.sum(Sg * Sg, 1) / (sig ** 2 + np.einsum("ij,ij->i", Sg, g)) / np.trace(S)
    assert np.allclose(pool.info, expect, rtol=1e-9)
    idx = [3, 60, 200, 201]
    post = np.linalg.inv(np.linalg.inv(S) + (g[idx] / sig[idx, None] ** 2).T @ g[idx])
    assert pool.gain_fn(idx) == pytest.approx(1.0 - np.trace(post) / np.trace(S), rel=1e-9)
    mg = pool.extra["marginal_gain"](idx[:2])
    for j in (0, 77, 300):
        assert mg[j] == pytest.approx(pool.gain_fn(idx[:2] + [j]) - pool.gain_fn(idx[:2]), rel=1e-8, abs=1e-14)
    assert 0 < pool.gain_fn(idx) < 1
    # the criteria rank differently (not the same number under another name)
    d = InfoRatePolicy(noise=NOISE, forced_seeds=False).score(ctx_for(st, c), c)
    assert not np.allclose(d.info / d.info.max(), pool.info / pool.info.max())
    with pytest.raises(Exception):
        InfoRatePolicy(criterion="e_optimal")


class _Motors:
    """Duck-typed motors (the policy only asks for move times): the slower axis plus a 3 s overhead."""

    def move_time(self, start, hkl, E):
        hkl = np.asarray(hkl, float).reshape(-1, 3)
        E = np.asarray(E, float).reshape(-1)
        return np.maximum(np.abs(hkl[:, 0] - start.h) / 0.01, np.abs(E - start.E) / 0.5) + 3.0


def test_adaptive_count_time_picks_the_best_rate_per_candidate():
    """count_times: each candidate gets the menu time t maximising info(t)^γ/(t + move from the current
    position), and its info, set gain and marginal gains are those of a point counted for its own t."""
    m, f = linear_fit()
    st = state_with([(m, f)])
    c = cands()
    menu = [2.0, 10.0, 60.0]
    ctx = ctx_for(st, c)
    ctx.instrument = _Motors()
    pool = InfoRatePolicy(noise=NOISE, forced_seeds=False, count_times=menu).score(ctx, c)
    mt = _Motors().move_time(ctx.position, c.hkl, c.E)
    fixed = {t: InfoRatePolicy(noise=NOISE, forced_seeds=False).score(ctx_for(st, c, t=t), c) for t in menu}
    rates = np.array([np.maximum(fixed[t].info, 0.0) ** 0.7 / (t + mt) for t in menu])
    k = np.argmax(rates, axis=0)
    assert np.array_equal(pool.count_time, np.asarray(menu)[k])
    assert len(set(pool.count_time.tolist())) >= 2          # the menu is used, not one time for all
    want = np.array([fixed[menu[kj]].info[j] for j, kj in enumerate(k)])
    assert np.allclose(pool.info, want, rtol=1e-12)
    # joint information of a set: ½ log det(I + Σ Gᵀ W G) with each point's σ at its own count time
    idx = [int(np.flatnonzero(k == 0)[0]), int(np.flatnonzero(k == 2)[0]), 200]
    p = m.params(f.values)
    g = np.c_[m.obs.spectrum(p, c.hkl, c.E), np.ones(len(c))][idx]
    I = m.obs.intensity(p, c.hkl, c.E)[idx]
    sig = predict_sigma(I, pool.count_time[idx], NoiseConfig(**NOISE))
    M = np.eye(2) + f.cov @ (g / sig[:, None] ** 2).T @ g
    assert pool.gain_fn(idx) == pytest.approx(0.5 * np.linalg.slogdet(M)[1], rel=1e-9)
    mg = pool.extra["marginal_gain"](idx[:2])
    assert mg[200] == pytest.approx(pool.gain_fn(idx) - pool.gain_fn(idx[:2]), rel=1e-8)
    # a longer move never gets a shorter count time for the same information curve: the same column's
    # candidates seen from two positions
    far = ctx_for(st, c)
    far.instrument = _Motors()
    far.position = Position(1.0, 1.0, 0, 20.0)
    pf = InfoRatePolicy(noise=NOISE, forced_seeds=False, count_times=menu).score(far, c)
    mf = _Motors().move_time(far.position, c.hkl, c.E)
    longer = mf > mt + 1.0
    assert np.all(pf.count_time[longer] >= pool.count_time[longer])
    with pytest.raises(Exception):
        InfoRatePolicy(count_times=[])
    with pytest.raises(Exception):
        InfoRatePolicy(count_times=[10.0, -1.0])


def test_basin_contrast_hand_computed():
    """Other chi2 basins of a fit (FitResult.basins) are competitors of the best fit: contrast v_b (I - I_b)² /
    (σ² + σ_b²) with v_b = exp(-Δχ²_b/2) / (1 + Σ exp(-Δχ²/2)); off with basin_contrast=False."""
    m, f = linear_fit()
    f.basins = [{"values": {"amplitude": 6.0, "background": 0.1}, "chi2": f.chi2 + 2.0},
                {"values": {"amplitude": 10.0, "background": 1.5}, "chi2": f.chi2 + 5.0}]
    st = state_with([(m, f)])
    c = cands()
    pool = InfoRatePolicy(noise=NOISE, forced_seeds=False).score(ctx_for(st, c), c)
    noise = NoiseConfig(**NOISE)
    I = m.obs.intensity(m.params(f.values), c.hkl, c.E)
    s = predict_sigma(I, 10.0, noise)
    lr = np.exp(-0.5 * np.array([2.0, 5.0]))
    want = np.zeros(len(c))
    for b, v in zip(f.basins, lr / (1 + lr.sum())):
        Ib = m.obs.intensity(m.params(b["values"]), c.hkl, c.E)
        want += v * _nb_contrast(I, Ib, 10.0, noise)
    assert np.allclose(pool.extra["contrast"], want, rtol=1e-12)
    assert np.allclose(pool.info, pool.extra["info_refine"] + want)
    off = InfoRatePolicy(noise=NOISE, forced_seeds=False, basin_contrast=False).score(ctx_for(st, c), c)
    assert np.all(off.extra["contrast"] == 0.0)
    assert np.allclose(off.info, pool.extra["info_refine"])
