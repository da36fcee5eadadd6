"""Synthetic data shared by the Log-GP tests: counts from one spin-wave branch on a small background."""
import numpy as np


def spin_wave_data(n, seed=0):
    """``n`` random points (H in [0, 0.5], E in [0, 40] meV) counted for 6000 s: (H, E, I, sigma)."""
    rng = np.random.default_rng(seed)
    H = rng.uniform(0, 0.5, n)
    E = rng.uniform(0, 40, n)
    lam = (0.01 + 0.5 / np.pi / ((E - 10 * (1 - np.cos(2 * np.pi * H))) ** 2 + 0.25)) * 6000
    c = rng.poisson(lam)
    return H, E, c / 6000, np.sqrt(np.maximum(c, 1)) / 6000


def nll_inputs(gp, H, E, I, S):
    """What the marginal-likelihood evaluation takes for these points: centred log intensities y, their
    variances sz2 and the squared normalised distances along H and E."""
    X = gp.normalise(H, E)
    y = np.log(I + 0.01)
    y = y - y.mean()
    sz2 = (S / (I + 0.01)) ** 2
    D2h = (X[:, None, 0] - X[None, :, 0]) ** 2
    D2e = (X[:, None, 1] - X[None, :, 1]) ** 2
    return y, sz2, D2h, D2e
