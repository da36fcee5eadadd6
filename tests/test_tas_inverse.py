"""The inverse kinematics the EPICS driver uses (read-back angles -> h, k, l, E) and its counts -> intensity rule;
both without the bluesky extra (tasai.integrations.bluesky imports nothing heavy at module level)."""
from __future__ import annotations

import numpy as np

from tasai.config import InstrumentConfig, NoiseConfig
from tasai.physics.tas import TASModel


def test_hkle_from_angles_inverts_angles_over_reachable_points():
    m = TASModel(InstrumentConfig(lattice=(4.0, 5.0, 10.0, 90.0, 90.0, 120.0), orient1=(1, 0, 0), orient2=(0, 1, 0)))
    rng = np.random.default_rng(3)
    hkl = np.stack([rng.uniform(-2, 2, 400), rng.uniform(-2, 2, 400), np.zeros(400)], axis=1)
    E = rng.uniform(-5, 30, 400)
    ok = m.reachable_mask(hkl, E)
    assert ok.sum() > 100
    back_hkl, back_E = m.hkle_from_angles(m.angles(hkl[ok], E[ok]))
    assert np.abs(back_hkl - hkl[ok]).max() < 1e-9 and np.abs(back_E - E[ok]).max() < 1e-9
    # a motor off by 0.1 deg moves the point: the driver reports where the spectrometer stands, not the request
    a = {k: v[0] for k, v in m.angles(hkl[ok][:1], E[ok][:1]).items()}
    a["a4"] += 0.1
    h2, _ = m.hkle_from_angles(a)
    assert np.abs(h2[0] - hkl[ok][0]).max() > 1e-4


def test_intensity_from_counts_is_the_poisson_rule_of_the_noise_model():
    from tasai.physics import noise
    from tasai.integrations.bluesky import intensity_from_counts
    cfg = NoiseConfig(kind="poisson", counts_per_unit=2.0, systematic=0.03, floor=1e-4)
    rng = np.random.default_rng(0)
    counts, inten, sig = noise.sample(np.array([0.0, 0.3, 5.0, 80.0]), 30.0, cfg, rng)
    i2, s2 = intensity_from_counts(counts, 30.0, cfg)
    assert np.allclose(i2, inten) and np.allclose(s2, sig)
