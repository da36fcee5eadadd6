"""The Log-GP engine cross-checked against an independent implementation: scikit-learn's
GaussianProcessRegressor with the same kernel (s2 * Matern-5/2 with two length scales), the same per-point
noise on the diagonal and the same constant mean.  scikit-learn is a test-only dependency (the ``dev``
extra); the kernel never imports it."""
import numpy as np
import pytest

from tasai.planning.gp import LogGP, _nll_and_grad

from gp_data import nll_inputs, spin_wave_data as _data

gaussian_process = pytest.importorskip("sklearn.gaussian_process", reason="scikit-learn (the dev extra) is not "
                                       "installed: pip install -e '.[dev]'")
kernels = gaussian_process.kernels


def _sklearn_gp(gp: LogGP, *, s2, l, tau2, optimizer=None, tau_in_alpha=True):
    """A GaussianProcessRegressor on the Log-GP's own inputs (normalised window) and targets (z - mean)."""
    h = gp.hyper
    X = gp.normalise(gp.H, gp.E)
    z, sz2 = gp.transform(gp.Iraw, gp.Sraw)
    bounds = gp.log_bounds
    k = kernels.ConstantKernel(s2, tuple(np.exp(bounds[0]))) * kernels.Matern(
        length_scale=np.asarray(l, float), length_scale_bounds=tuple(np.exp(bounds[1])), nu=2.5)
    alpha = sz2 + gp.jitter * h.s2
    if tau_in_alpha:
        alpha = alpha + tau2
    else:
        k = k + kernels.WhiteKernel(tau2, tuple(np.exp(bounds[3])))
    reg = gaussian_process.GaussianProcessRegressor(k, alpha=alpha, optimizer=optimizer, normalize_y=False)
    return reg.fit(X, z - h.mean), X, z - h.mean, sz2


@pytest.mark.parametrize("n", [12, 60])
def test_posterior_matches_sklearn_at_the_same_hyperparameters(n):
    H, E, I, S = _data(n, seed=n)
    gp = LogGP((0, 0.5), (0, 40))
    gp.update(H, E, I, S)
    h = gp.hyper
    reg, X, y, _ = _sklearn_gp(gp, s2=h.s2, l=h.l, tau2=h.tau2)
    rng = np.random.default_rng(1)
    Hs, Es = rng.uniform(0, 0.5, 300), rng.uniform(0, 40, 300)
    mu, var = gp.predict(Hs, Es)
    mu_sk, sd_sk = reg.predict(gp.normalise(Hs, Es), return_std=True)
    np.testing.assert_allclose(mu, mu_sk + h.mean, rtol=1e-7, atol=1e-7 * h.s2)
    np.testing.assert_allclose(var, sd_sk ** 2, rtol=1e-6, atol=1e-7 * h.s2)
    # the log marginal likelihood the hyperparameters are fitted by is the same function
    theta = np.log([h.s2, h.l[0], h.l[1], h.tau2])
    D2h = (X[:, None, 0] - X[None, :, 0]) ** 2
    D2e = (X[:, None, 1] - X[None, :, 1]) ** 2
    _, sz2 = gp.transform(gp.Iraw, gp.Sraw)
    nll, _ = _nll_and_grad(theta, D2h, D2e, y, sz2, gp.jitter)
    assert nll == pytest.approx(-reg.log_marginal_likelihood_value_, rel=1e-9, abs=1e-8)


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")
def test_fitted_hyperparameters_are_as_good_as_sklearns_optimiser():
    """Both maximise the same marginal likelihood over the same bounds (tau2 as a WhiteKernel in
    scikit-learn); the Log-GP's two deterministic L-BFGS-B starts reach sklearn's optimum (3 restarts) to
    within 0.05 nats, or beat it."""
    H, E, I, S = _data(48, seed=3)
    gp = LogGP((0, 0.5), (0, 40))
    gp.update(H, E, I, S)
    assert gp.n_fit == 48 and gp.n_refits > 0
    h = gp.hyper
    reg, X, y, sz2 = _sklearn_gp(gp, s2=1.0, l=(0.2, 0.2), tau2=1e-3, optimizer="fmin_l_bfgs_b",
                                 tau_in_alpha=False)
    reg.n_restarts_optimizer = 3
    reg.random_state = 0
    reg.fit(X, y)
    sk = reg.kernel_
    s2_sk, l_sk, tau2_sk = sk.k1.k1.constant_value, sk.k1.k2.length_scale, sk.k2.noise_level
    D2h = (X[:, None, 0] - X[None, :, 0]) ** 2
    D2e = (X[:, None, 1] - X[None, :, 1]) ** 2
    ours, _ = _nll_and_grad(np.log([h.s2, h.l[0], h.l[1], h.tau2]), D2h, D2e, y, sz2, gp.jitter)
    theirs, _ = _nll_and_grad(np.log([s2_sk, l_sk[0], l_sk[1], tau2_sk]), D2h, D2e, y, sz2, gp.jitter)
    assert ours <= theirs + 0.05, (ours, theirs, h, sk)
    assert theirs == pytest.approx(-reg.log_marginal_likelihood_value_, abs=1e-6)


def _reference_nll_and_grad(theta, D2h, D2e, y, sz2, jitter, work=None):
    """The textbook evaluation (dense K^-1 by solving against the identity, full N x N products): what
    the in-place LAPACK evaluation replaced; kept here as the reference it must agree with."""
    from scipy.linalg import cho_solve, cholesky
    s2, lh, le, tau2 = np.exp(theta)
    n = len(y)
    qh, qe = D2h / lh ** 2, D2e / le ** 2
    a = np.sqrt(5.0) * np.sqrt(qh + qe)
    R = (1.0 + a + a * a / 3.0) * np.exp(-a)
    K = s2 * R + np.diag(sz2 + tau2 + jitter * s2)
    L = cholesky(K, lower=True)
    alpha = cho_solve((L, True), y)
    nll = 0.5 * y @ alpha + np.log(np.diag(L)).sum() + 0.5 * n * np.log(2 * np.pi)
    W = cho_solve((L, True), np.eye(n)) - np.outer(alpha, alpha)
    common = s2 * (5.0 / 3.0) * (1.0 + a) * np.exp(-a)
    g = 0.5 * np.array([np.sum(W * s2 * R) + jitter * s2 * np.trace(W), np.sum(W * common * qh),
                        np.sum(W * common * qe), tau2 * np.trace(W)])
    return nll, g


@pytest.mark.parametrize("n", [7, 150])
def test_likelihood_and_gradient_equal_the_reference_evaluation(n):
    from tasai.planning.gp import _Work
    H, E, I, S = _data(n, seed=n + 1)
    y, sz2, D2h, D2e = nll_inputs(LogGP((0, 0.5), (0, 40)), H, E, I, S)
    work = _Work(n)
    for theta in (np.log([0.5, 0.1, 0.07, 1e-3]), np.log([2.0, 0.6, 0.02, 1e-5]), np.log([1e-2, 0.01, 3.0, 0.3])):
        ref, gref = _reference_nll_and_grad(theta, D2h, D2e, y, sz2, 1e-8)
        for w in (None, work, work):        # fresh buffers, and the same buffers reused
            nll, g = _nll_and_grad(theta, D2h, D2e, y, sz2, 1e-8, w)
            assert nll == pytest.approx(ref, rel=1e-10, abs=1e-9)
            np.testing.assert_allclose(g, gref, rtol=1e-8, atol=1e-9 * np.abs(gref).max())
        # and the gradient is the derivative of the likelihood (central differences)
        fd = np.array([(_nll_and_grad(theta + d, D2h, D2e, y, sz2, 1e-8)[0]
                        - _nll_and_grad(theta - d, D2h, D2e, y, sz2, 1e-8)[0]) / 2e-6 for d in np.eye(4) * 1e-6])
        np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-5 * max(1.0, np.abs(g).max()))


def test_fit_on_all_points_equals_the_fit_with_the_reference_evaluation(monkeypatch):
    """The hyperparameters of a full-data fit (fit_max raised; the last scheduled refit below N = 260 is at
    243 points) are those the reference evaluation gives from the same two starts, to round-off."""
    import tasai.planning.gp as G
    H, E, I, S = _data(260, seed=11)
    fits = []
    fast = G._nll_and_grad
    for fn in (fast, _reference_nll_and_grad):
        monkeypatch.setattr(G, "_nll_and_grad", fn)
        gp = LogGP((0, 0.5), (0, 40), fit_max=10_000)
        gp.update(H, E, I, S)
        assert gp.n_fit == 243
        fits.append(np.array([gp.hyper.s2, *gp.hyper.l, gp.hyper.tau2]))
    np.testing.assert_allclose(fits[0], fits[1], rtol=1e-6)
    # a non-positive-definite covariance is reported as an infinite cost, never raised
    D2 = np.zeros((3, 3))
    nll, g = fast(np.log([1.0, 0.1, 0.1, 1e-6]), D2, D2, np.ones(3), -np.ones(3) * 2, 0.0)
    assert nll == 1e25 and not g.any()
