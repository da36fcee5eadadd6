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
