"""The closed-form two-sublattice LSWT backend against PySpinW on the MnTe description (examples/mnte/mnte.toml)."""
from pathlib import Path

import numpy as np
import pytest

from tasai.api import ConfigError, default_registry

DESC = str(Path(__file__).resolve().parents[1] / "examples" / "mnte" / "mnte.toml")



@pytest.fixture(scope="module")
def models():
    reg = default_registry()
    return reg.create("backend", "pyspinw", "custom", description=DESC), \
        reg.create("backend", "two_sublattice", "custom", description=DESC)


def _sorted(m):
    order = np.argsort(m.energies, axis=1)
    return np.take_along_axis(m.energies, order, 1), np.take_along_axis(m.weights, order, 1)


@pytest.mark.parametrize("p", [
    {"J1": 3.0, "J2": -0.1, "J3": 0.5, "D": -0.05, "S": 2.5},      # easy plane: two split modes
    {"J1": 1.5, "J2": 0.08, "J3": 0.2, "D": -0.2, "S": 2.5},
    {"J1": 2.5, "J2": -0.3, "J3": 0.0, "D": -0.01, "S": 1.5},
])
def test_energies_and_weights_match_pyspinw(models, p):
    ps, ts = models
    rng = np.random.default_rng(3)
    hkl = np.vstack([rng.uniform(-2, 2, (40, 3)),
                     np.stack([1 + np.linspace(0.02, 0.5, 12), np.zeros(12), 1 + np.linspace(0.02, 0.5, 12)], 1)])
    ea, wa = _sorted(ps.modes(p, hkl))
    eb, wb = _sorted(ts.modes(p, hkl))
    np.testing.assert_allclose(eb, ea, rtol=1e-6, atol=1e-6)
    # where the two modes are degenerate (b = 0, e.g. at l = 1.5) only their summed weight is defined
    split = np.abs(ea[:, 1] - ea[:, 0]) > 1e-6
    assert split.sum() > 30
    np.testing.assert_allclose(wb[split], wa[split], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(wb.sum(1), wa.sum(1), rtol=1e-4, atol=1e-6)


def test_isotropic_total_weight_matches(models):
    """Without anisotropy the two modes are degenerate: only their summed weight is defined."""
    ps, ts = models
    p = {"J1": 3.0, "J2": -0.1, "J3": 0.5, "D": 0.0, "S": 2.5}
    hkl = np.random.default_rng(4).uniform(-2, 2, (30, 3))
    a, b = ps.modes(p, hkl), ts.modes(p, hkl)
    np.testing.assert_allclose(np.sort(b.energies, 1), np.sort(a.energies, 1), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(b.weights.sum(1), a.weights.sum(1), rtol=1e-4)


def test_domains_and_linewidth():
    reg = default_registry()
    m = reg.create("backend", "two_sublattice", "custom", description=DESC, domains=3, linewidth="gamma")
    assert m.param_names[-1] == "gamma"
    p = {"J1": 3.0, "J2": -0.1, "J3": 0.5, "D": -0.05, "S": 2.5, "gamma": 0.7}
    out = m.modes(p, np.array([[1.2, 0.0, 1.2], [0.3, 0.4, 1.0]]))
    assert np.allclose(out.widths, 0.7)
    # the in-plane average over three 120-degree domains equals the average over a full circle
    m6 = reg.create("backend", "two_sublattice", "custom", description=DESC, domains=6, linewidth="gamma")
    np.testing.assert_allclose(out.weights, m6.modes(p, np.array([[1.2, 0.0, 1.2], [0.3, 0.4, 1.0]])).weights,
                               rtol=1e-9)


def test_refuses_what_it_cannot_do():
    reg = default_registry()
    with pytest.raises(ConfigError, match="exactly two"):
        reg.create("backend", "two_sublattice", "custom",
                   description={"lattice": [4, 4, 4], "params": ["J"], "sites": [{"name": "A", "S": 1.0}],
                                "couplings": [{"sites": ["A", "A"], "offset": [1, 0, 0], "J": "J"}]})
    with pytest.raises(ConfigError, match="antiparallel"):
        reg.create("backend", "two_sublattice", "custom",
                   description={"lattice": [4, 4, 4], "params": ["J"],
                                "sites": [{"name": "A", "S": 1.0, "direction": [1, 0, 0]},
                                          {"name": "B", "S": 1.0, "position": [0, 0, 0.5], "direction": [0, 1, 0]}],
                                "couplings": [{"sites": ["A", "B"], "J": "J"}]})
    m = reg.create("backend", "two_sublattice", "custom", description=DESC)
    with pytest.raises(ConfigError, match="unstable"):      # ferromagnetic J1 destroys the A-type state
        m.check_params({"J1": -2.0, "J2": 0.0, "J3": 0.0, "D": 0.0, "S": 2.5})


def test_analytic_q_gradients_match_finite_differences():
    """mode_q_gradients (used by the linearised 4-D resolution) against central differences of modes()."""
    reg = default_registry()
    m = reg.create("backend", "two_sublattice", "custom", description=DESC, domains=3, linewidth="gamma")
    p = {"J1": 3.0, "J2": -0.1, "J3": 0.5, "D": -0.05, "S": 2.5, "gamma": 0.5}
    hkl = np.random.default_rng(7).uniform(-1.7, 1.7, (25, 3))
    g = m.mode_q_gradients(p, hkl)
    h = 1e-6
    for ax in range(3):
        dq = np.zeros(3)
        dq[ax] = h
        fd = (m.modes(p, hkl + dq).energies - m.modes(p, hkl - dq).energies) / (2 * h)
        np.testing.assert_allclose(g[:, :, ax], fd, rtol=1e-5, atol=1e-4)
