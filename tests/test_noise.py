"""Counting-noise statistics with a seeded generator."""
from __future__ import annotations

import numpy as np
import pytest

from tasai.physics import noise
from tasai.config import NoiseConfig
from tasai.errors import ConfigError


def test_poisson_statistics_and_sigma():
    cfg = NoiseConfig(kind="poisson", counts_per_unit=20.0, systematic=0.0)
    rng = np.random.default_rng(1)
    I = np.full(200_000, 0.7)
    counts, inten, sig = noise.sample(I, 10.0, cfg, rng)
    lam = 0.7 * 20 * 10
    assert np.all(counts == np.round(counts)) and counts.min() >= 0
    assert counts.mean() == pytest.approx(lam, rel=0.005)
    assert counts.var() == pytest.approx(lam, rel=0.02)
    np.testing.assert_allclose(inten, counts / 200.0)
    np.testing.assert_allclose(sig, np.sqrt(np.maximum(counts, 1)) / 200.0)
    # the reported sigma describes the scatter
    assert inten.std() == pytest.approx(np.sqrt(lam) / 200.0, rel=0.02)
    assert noise.predict_sigma(0.7, 10.0, cfg) == pytest.approx(np.sqrt(lam) / 200.0)


def test_poisson_zero_counts_and_floor_and_systematic():
    cfg = NoiseConfig(kind="poisson", counts_per_unit=1.0, systematic=0.05, floor=1e-4)
    c, i, s = noise.sample(np.zeros(5), 2.0, cfg, np.random.default_rng(0))
    assert np.all(c == 0) and np.all(i == 0)
    np.testing.assert_allclose(s, 1 / 2.0)  # sqrt(max(0, 1)) / (r t)
    c, i, s = noise.sample(np.array([1000.0]), 100.0, cfg, np.random.default_rng(0))
    sp = np.sqrt(c) / 100.0
    np.testing.assert_allclose(s, np.sqrt(sp ** 2 + (0.05 * i) ** 2))
    big = NoiseConfig(kind="poisson", counts_per_unit=1e9, floor=0.01)
    assert noise.predict_sigma(1.0, 100.0, big) == pytest.approx(0.01)
    # negative truth (impossible physically) never yields negative Poisson means
    c, i, s = noise.sample(np.array([-3.0]), 1.0, cfg, np.random.default_rng(0))
    assert c[0] == 0


def test_same_seed_same_counts():
    cfg = NoiseConfig()
    a = noise.sample(np.linspace(0, 5, 50), 60.0, cfg, np.random.default_rng([7, 3]))
    b = noise.sample(np.linspace(0, 5, 50), 60.0, cfg, np.random.default_rng([7, 3]))
    c = noise.sample(np.linspace(0, 5, 50), 60.0, cfg, np.random.default_rng([7, 4]))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


def test_gaussian_variance_model():
    cfg = NoiseConfig(kind="gaussian", gaussian_var_slope=0.03, gaussian_var_offset=0.10, gaussian_ref_min=0.1)
    rng = np.random.default_rng(2)
    for level in (0.0, 2.0, 10.0):
        I = np.full(100_000, level)
        _, inten, sig = noise.sample(I, 1.0, cfg, rng)
        var = 0.03 * max(level, 0.1) + 0.10
        assert inten.mean() == pytest.approx(level, abs=0.01)
        assert inten.var() == pytest.approx(var, rel=0.02)
        # the reported sigma is the variance formula at the *observed* intensity (a detector's estimate)
        np.testing.assert_allclose(sig, np.sqrt(0.03 * np.maximum(inten, 0.1) + 0.10))
        np.testing.assert_allclose(noise.predict_sigma(level, 123.0, cfg), np.sqrt(var))
    # I_ref sets the variance of the draw instead of the truth; the report still comes from the observation
    _, inten, sig = noise.sample(np.full(100_000, 1.0), 1.0, cfg, rng, I_ref=np.full(100_000, 20.0))
    assert inten.var() == pytest.approx(0.03 * 20 + 0.1, rel=0.02)
    np.testing.assert_allclose(sig, np.sqrt(0.03 * np.maximum(inten, 0.1) + 0.10))
    fixed = NoiseConfig(kind="gaussian", gaussian_sigma=0.25)
    _, inten, sig = noise.sample(np.full(50_000, 3.0), 1.0, fixed, rng)
    assert inten.std() == pytest.approx(0.25, rel=0.02) and np.all(sig == 0.25)


def test_none_and_describe_and_errors():
    cfg = NoiseConfig(kind="none", counts_per_unit=2.0)
    c, i, s = noise.sample(np.array([1.5, 0.0]), 10.0, cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(i, [1.5, 0.0])
    np.testing.assert_allclose(c, [30.0, 0.0])
    np.testing.assert_allclose(s, [np.sqrt(30) / 20, 1 / 20])
    assert "Poisson(I*1*t)" in noise.describe(NoiseConfig())
    assert "0.03*I_obs systematic" in noise.describe(NoiseConfig(systematic=0.03))
    assert "reported sigma = sqrt(0.03*max(I_obs,0.1) + 0.1)" in noise.describe(NoiseConfig(kind="gaussian"))
    assert "0.03*max(I_ref,0.1) + 0.1" in noise.describe(NoiseConfig(kind="gaussian"))
    assert "sigma_G = 0.2" in noise.describe(NoiseConfig(kind="gaussian", gaussian_sigma=0.2))
    assert noise.describe(cfg).startswith("none:")
    with pytest.raises(ConfigError, match="count_time"):
        noise.sample(np.array([1.0]), 0.0, NoiseConfig(), np.random.default_rng(0))
    with pytest.raises(ConfigError, match="finite"):
        noise.sample(np.array([np.nan]), 1.0, NoiseConfig(), np.random.default_rng(0))


def test_noise_from_context_order_and_error():
    from types import SimpleNamespace

    import pytest

    from tasai.config import NoiseConfig
    from tasai.errors import UsageError
    from tasai.physics.noise import noise_from_context
    run = NoiseConfig(kind="poisson", counts_per_unit=7.0)
    inst = SimpleNamespace(config=SimpleNamespace(noise=NoiseConfig(kind="gaussian", gaussian_sigma=2.0)))
    ctx = SimpleNamespace(options={"noise": run}, instrument=inst)
    assert noise_from_context(ctx, {"kind": "none"}).kind == "none"          # the plugin's override first
    assert noise_from_context(ctx) is run                                       # then the run's
    assert noise_from_context(SimpleNamespace(options={}, instrument=inst)).kind == "gaussian"  # then the model's
    with pytest.raises(UsageError, match=r"^refinement\.options\.noise: .*needs the noise model"):
        noise_from_context(SimpleNamespace(options={}, instrument=SimpleNamespace()), None, "refinement.options.noise")
    with pytest.raises(Exception, match="kind"):
        noise_from_context(ctx, {"kind": "laplace"})



@pytest.mark.parametrize("kind", ["gaussian", "poisson"])
def test_reported_sigma_is_a_function_of_the_observation_only(kind):
    """The reported sigma must not be invertible to the true intensity: it is the variance formula at the
    observed intensity, so at a fixed truth it scatters with the observation."""
    cfg = NoiseConfig(kind=kind, systematic=0.03, counts_per_unit=1.0)
    I = np.full(200_000, 4.0)
    _, inten, sig = noise.sample(I, 1.0, cfg, np.random.default_rng(5))
    base = 0.03 * np.maximum(inten, 0.1) + 0.10 if kind == "gaussian" else np.maximum(inten, 1.0)
    np.testing.assert_allclose(sig, np.sqrt(base + (0.03 * inten) ** 2))
    assert np.std(sig) > 1e-3 and np.corrcoef(inten, sig)[0, 1] > 0.9
    if kind == "gaussian":  # a continuous observation: sigma essentially never equals its value at the truth
        assert np.mean(np.isclose(sig, noise.predict_sigma(4.0, 1.0, cfg), rtol=1e-9, atol=0)) < 0.001
