"""The Log-GP engine against brute-force dense linear algebra."""
import numpy as np
import pytest

from tasai.planning.gp import LogGP, _nll_and_grad, lognormal_variance, matern52, refit_points, last_refit

from gp_data import nll_inputs, spin_wave_data as _data


def _dense(gp, H, E, I, S, Hs, Es):
    """Posterior mean/variance by plain dense algebra (np.linalg.solve) under gp's hyperparameters."""
    h = gp.hyper
    X = gp.normalise(H, E)
    Xs = gp.normalise(Hs, Es)
    z = np.log(np.maximum(I, 0) + h.eps)
    nz = (S / (np.maximum(I, 0) + h.eps)) ** 2 + h.tau2 + gp.jitter * h.s2
    d = lambda A, B: np.sqrt((((A[:, None, :] - B[None, :, :]) / h.l) ** 2).sum(-1))
    K = h.s2 * matern52(d(X, X)) + np.diag(nz)
    Ks = h.s2 * matern52(d(Xs, X))
    mu = h.mean + Ks @ np.linalg.solve(K, z - h.mean)
    var = h.s2 - np.einsum("ij,ji->i", Ks, np.linalg.solve(K, Ks.T))
    return mu, var


def test_refit_schedule():
    assert refit_points(60) == [5, 7, 9, 12, 15, 19, 24, 30, 38, 48, 60]
    pts = refit_points(400)
    assert all(b - a <= 25 for a, b in zip(pts, pts[1:]))
    assert last_refit(4) == 0 and last_refit(61) == 60


def test_incremental_equals_dense_and_refit():
    H, E, I, S = _data(80)
    Hs, Es = np.random.default_rng(1).uniform(0, 0.5, 300), np.random.default_rng(2).uniform(0, 40, 300)
    gp = LogGP((0, 0.5), (0, 40))
    cache = None
    for n in (3, 10, 11, 37, 50, 61, 80):          # arbitrary chunking, crossing refits
        gp.update(H[:n], E[:n], I[:n], S[:n])
        if cache is None:
            cache = gp.attach(Hs, Es)
    assert gp.n_fit == last_refit(80) == 75 and len(gp) == 80
    mu_d, var_d = _dense(gp, H, E, I, S, Hs, Es)
    mu_p, var_p = gp.predict(Hs, Es)
    mu_c, var_c = cache.latent()
    np.testing.assert_allclose(mu_p, mu_d, atol=1e-8)
    np.testing.assert_allclose(var_p, var_d, atol=1e-8)
    np.testing.assert_allclose(mu_c, mu_d, atol=1e-8)
    np.testing.assert_allclose(var_c, var_d, atol=1e-8)
    # a fresh model from the same data is bit-identical (what resume relies on)
    gp2 = LogGP((0, 0.5), (0, 40))
    gp2.update(H, E, I, S)
    c2 = gp2.attach(Hs, Es)
    assert np.array_equal(c2.mu, cache.mu) and np.array_equal(c2.var, cache.var)
    assert gp2.hyper.as_dict() == gp.hyper.as_dict()


def test_changed_history_rebuilds():
    H, E, I, S = _data(30)
    gp = LogGP((0, 0.5), (0, 40))
    gp.update(H, E, I, S)
    I2 = I.copy()
    I2[3] *= 2
    gp.update(H, E, I2, S)
    ref = LogGP((0, 0.5), (0, 40))
    ref.update(H, E, I2, S)
    assert np.array_equal(gp.predict(H, E)[0], ref.predict(H, E)[0])


def test_per_point_noise_on_the_diagonal():
    gp = LogGP((0, 1), (0, 10), eps=0.1, fit_hyper=False)
    H = np.array([0.2, 0.5, 0.8])
    E = np.array([5.0, 5.0, 5.0])
    I = np.array([1.0, 2.0, 1.0])
    S = np.array([0.1, 0.2, 0.05])
    gp.update(H, E, I, S)
    h = gp.hyper
    np.testing.assert_allclose(gp.nz, (S / (I + 0.1)) ** 2 + h.tau2 + gp.jitter * h.s2)
    # a point with enormous sigma carries (almost) no information
    gp_a = LogGP((0, 1), (0, 10), eps=0.1, fit_hyper=False)
    gp_a.update(H[:2], E[:2], I[:2], S[:2])
    gp_b = LogGP((0, 1), (0, 10), eps=0.1, fit_hyper=False)
    gp_b.update(H, E, np.r_[I[:2], 50.0], np.r_[S[:2], 1e6])
    np.testing.assert_allclose(gp_a.predict([0.8], [5.0])[0], gp_b.predict([0.8], [5.0])[0], atol=1e-6)
    # a precise point pins the latent mean to its log value
    gp_c = LogGP((0, 1), (0, 10), eps=0.1, fit_hyper=False)
    gp_c.update([0.5], [5.0], [2.0], [1e-5])
    mu, var = gp_c.predict([0.5], [5.0])
    h = gp_c.hyper
    shrink = h.s2 / (h.s2 + gp_c.nz[0])               # one point: exact posterior in closed form
    assert mu[0] == pytest.approx(h.mean + shrink * (np.log(2.1) - h.mean), abs=1e-12)
    assert var[0] == pytest.approx(h.s2 * (1 - shrink), rel=1e-9)


def test_bad_measurements_are_named():
    gp = LogGP((0, 1), (0, 10))
    with pytest.raises(ValueError, match="measurement 1"):
        gp.update([0.1, 0.2], [1.0, 2.0], [1.0, 1.0], [0.1, 0.0])


def test_nll_gradient_matches_finite_differences():
    H, E, I, S = _data(40, seed=3)
    y, sz2, D2h, D2e = nll_inputs(LogGP((0, 0.5), (0, 40)), H, E, I, S)
    th = np.log([0.7, 0.1, 0.07, 1e-3])
    f, g = _nll_and_grad(th, D2h, D2e, y, sz2, 1e-8)
    for j in range(4):
        d = np.zeros(4)
        d[j] = 1e-5
        fd = (_nll_and_grad(th + d, D2h, D2e, y, sz2, 1e-8)[0] - _nll_and_grad(th - d, D2h, D2e, y, sz2, 1e-8)[0]) / 2e-5
        assert g[j] == pytest.approx(fd, rel=1e-4, abs=1e-6)


def test_fit_improves_likelihood_over_start():
    H, E, I, S = _data(60, seed=4)
    gp = LogGP((0, 0.5), (0, 40))
    gp.update(H, E, I, S)
    h = gp.hyper
    X = gp.normalise(H[:gp.n_fit], E[:gp.n_fit])
    z, sz2 = gp.transform(I[:gp.n_fit], S[:gp.n_fit])
    D2h = (X[:, None, 0] - X[None, :, 0]) ** 2
    D2e = (X[:, None, 1] - X[None, :, 1]) ** 2
    fit = _nll_and_grad(np.log([h.s2, *h.l, h.tau2]), D2h, D2e, z - h.mean, sz2, 1e-8)[0]
    start = _nll_and_grad(np.log([np.var(z), 0.2, 0.2, 1e-3]), D2h, D2e, z - h.mean, sz2, 1e-8)[0]
    assert fit < start


def test_lognormal_variance():
    mu, s2 = 0.3, 0.4
    assert lognormal_variance(np.array([mu]), np.array([s2]))[0] == pytest.approx((np.exp(s2) - 1) * np.exp(2 * mu + s2))
    x = np.exp(np.random.default_rng(0).normal(mu, np.sqrt(s2), 400000))
    assert lognormal_variance(np.array([mu]), np.array([s2]))[0] == pytest.approx(x.var(), rel=0.02)
    assert np.isfinite(lognormal_variance(np.array([800.0]), np.array([1.0]))).all()


def test_conditioned_variance_is_the_dense_batch_posterior():
    H, E, I, S = _data(30, seed=5)
    Hs, Es = np.meshgrid(np.linspace(0, 0.5, 12), np.linspace(0, 40, 12), indexing="ij")
    Hs, Es = Hs.ravel(), Es.ravel()
    gp = LogGP((0, 0.5), (0, 40))
    gp.update(H, E, I, S)
    cache = gp.attach(Hs, Es)
    idx = [5, 77, 130]
    noise = 0.01
    v = cache.conditioned_variance(idx, noise=noise)
    # dense: add the three points with noise variance `noise` (values irrelevant for the variance)
    h = gp.hyper
    X = np.vstack([gp.normalise(H, E), gp.normalise(Hs[idx], Es[idx])])
    nz = np.r_[gp.nz, np.full(3, noise)]
    d = lambda A, B: np.sqrt((((A[:, None, :] - B[None, :, :]) / h.l) ** 2).sum(-1))
    K = h.s2 * matern52(d(X, X)) + np.diag(nz)
    Ks = h.s2 * matern52(d(gp.normalise(Hs, Es), X))
    dense = h.s2 - np.einsum("ij,ji->i", Ks, np.linalg.solve(K, Ks.T))
    np.testing.assert_allclose(v, np.maximum(dense, 0), atol=1e-8)
