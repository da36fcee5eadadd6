"""Both sides of the spectrum (issue 25.7): with a temperature, I(-E)/I(E) = exp(-E/kT) for every backend
(the analytic presets, PySpinW, Sunny where Julia is installed, and the example plugin distribution), the
Bose factor with the signed E, T = 0 (no energy gain) and T = None (the paper's Stokes-only model)."""
import importlib
import sys
from pathlib import Path

import numpy as np
import pytest

from tasai.config import ObservationConfig
from tasai.physics.observation import KB, ObservationModel
from tasai.plugins import default_registry

ROOT = Path(__file__).resolve().parents[1]

#: a parameter set for every built-in model (the values of the examples and the benchmarks)
PARAMS = {
    "fm_square": {"J1": 1.0, "J2": 0.1, "D": 0.05, "S": 2.5},
    "afm_square": {"J1": 1.25, "J2": 0.2, "D": 0.02, "S": 2.5},
    "bilayer_fm": {"J_par": 2.0, "J_perp": 0.45, "D": 0.10, "S": 1.0, "z_bi": 0.35, "z_perp": 1.0},
    "mono_fm": {"J_par": 2.0, "D": 0.10, "S": 1.0, "z_bi": 0.35},
    "ghost_optic": {"E_ac": 5.0, "E_op": 15.0, "w_op": 0.05, "gamma": 0.5},
    "ghost_acoustic": {"E_ac": 5.0, "gamma": 0.5},
    "trap_ridge_pocket": {"offset": 0.0, "ridge_amp": 120.0, "pocket_amp": 9.0},
    "blind_single_branch": {"J": 5.0, "D": 0.1, "gamma": 0.5},
    "blind_two_branches": {"J1": 5.0, "J2": 3.0, "D": 0.1, "A2": 0.5, "gamma": 0.5},
    "blind_weak_signal": {"J": 5.0, "gamma": 0.5},
    "blind_sharp_feature": {"J": 5.0, "gamma": 0.1},
    "blind_gap_mode": {"J": 5.0, "Delta": 2.0, "gamma": 0.5},
    "blind_pyspinw_single": {"J1": 2.5},
    "blind_pyspinw_gapped": {"J1": 3.5, "D": 0.3},
    "fm_chain": {"J": 1.0, "Delta": 0.5},
    "custom": {"J1": 1.9, "J2": -0.06, "J3": 0.25, "D": 0.03},      # examples/descriptions/mnte.toml (MnTe)
}
MNTE = ROOT / "examples" / "descriptions" / "mnte.toml"
T = 50.0
HKL = np.array([[0.61, 0.61, 0.0], [0.3, 0.1, 0.0], [1.2, 0.2, 0.0], [1.23, 0.0, 0.0], [1.2, 0.0, 1.2]])


def _backends():
    reg = default_registry()
    out = []
    for b in reg.names("backend"):
        for m in reg.get("backend", b).models:     # "custom": the MnTe description (hexagonal, two sites)
            out.append(pytest.param(b, m, id=f"{b}-{m}"))
    out.append(pytest.param("example_chain", "fm_chain", id="plugin-package-fm_chain"))
    return out


def _model(backend, model):
    if backend == "example_chain":              # examples/plugin-package, imported from its source tree
        sys.path.insert(0, str(ROOT / "examples" / "plugin-package"))
        try:
            return importlib.import_module("tasai_example_chain.backend").make(model)
        finally:
            sys.path.pop(0)
    if backend == "sunny":
        pytest.importorskip("juliacall")
    if backend == "pyspinw":
        from tasai_plugins.backends.pyspinw_backend import _import_pyspinw
        try:        # pyspinw's calculation without its Qt viewer, as the backend imports it
            _import_pyspinw()
        except Exception as exc:
            pytest.skip(f"pyspinw is not usable: {exc}")
    opts = {"description": str(MNTE)} if model == "custom" else {}
    return default_registry().create("backend", backend, model, **opts)


@pytest.mark.parametrize("backend,model", _backends())
def test_detailed_balance_for_every_backend(backend, model):
    fwd = _model(backend, model)
    p = PARAMS[model]
    obs = ObservationModel(fwd, ObservationConfig(temperature=T, linewidth=0.2))
    modes = fwd.modes(p, HKL)
    n = len(HKL)
    # energies: at the modes (the issue's I(-w)/I(w)) and off them, where lines overlap
    live = np.where(modes.weights > 0, modes.energies, np.nan)
    w = np.nanmax(np.where(live > 0.05, live, np.nan), axis=1)
    w = np.where(np.isfinite(w), w, 4.0)
    for E in (w, w + 0.37, np.full(n, 4.0), np.full(n, 0.8)):
        sig = np.full(n, 0.6)                       # the same resolution at +E and -E
        gain = obs.spectrum(p, HKL, -E, sig)
        loss = obs.spectrum(p, HKL, E, sig)
        ok = loss > 1e-250 * np.max(loss)
        assert ok.sum() >= 2, (backend, model, loss)
        np.testing.assert_allclose(gain[ok] / loss[ok], np.exp(-E[ok] / (KB * T)), rtol=1e-9, atol=0)
        assert np.all(gain >= 0)


def test_the_issues_figure_and_the_bose_factor():
    """One mode at w = 4 meV, T = 50 K: exp(-w/kT) = 0.395 (was 6e-4 with |E| and +w modes only)."""
    from test_observation import OneMode
    m = ObservationModel(OneMode(widths=[0.3, 0.3]), ObservationConfig(temperature=50.0))
    P = dict(E0=4.0, w=1.0, E1=9.0, w1=0.0)
    q = np.tile([0.5, 0.5, 0.0], (2, 1))
    I = m.spectrum(P, q, np.array([4.0, -4.0]), np.full(2, 0.5))
    assert I[1] / I[0] == pytest.approx(np.exp(-4.0 / (KB * 50.0)), rel=1e-12)
    assert I[1] / I[0] == pytest.approx(0.395, abs=5e-4)
    # the Bose factor with the signed E times chi'' = sum w [V(E - w) - V(E + w)], by hand (Gaussian lines)
    g = ObservationModel(OneMode(lineshape="gaussian"), ObservationConfig(temperature=10.0))
    E = np.array([-6.0, -3.0, 0.5, 2.0, 5.0, 8.0])
    sig = 1.0
    gau = lambda x: np.exp(-0.5 * (x / sig) ** 2) / (sig * np.sqrt(2 * np.pi))  # noqa: E731
    chi = 1.0 * (gau(E - 4.0) - gau(E + 4.0))
    hand = chi / (1 - np.exp(-E / (KB * 10.0)))
    q6 = np.tile([0.5, 0.5, 0.0], (6, 1))
    np.testing.assert_allclose(g.spectrum(P, q6, E, np.full(6, sig)), hand, rtol=1e-12)
    # finite and continuous through E = 0 (kT * dchi''/dE there)
    z = g.spectrum(P, np.tile([0.5, 0.5, 0.0], (3, 1)), np.array([-1e-3, 0.0, 1e-3]), np.ones(3))
    assert np.all(np.isfinite(z)) and np.ptp(z) < 5e-3 * z[1]
    slope = 2 * 4.0 / sig ** 2 * gau(4.0)          # d/dE [V(E-4) - V(E+4)] at 0
    assert z[1] == pytest.approx(KB * 10.0 * slope, rel=1e-3)


def test_zero_and_no_temperature():
    from test_observation import OneMode
    P = dict(E0=4.0, w=1.0, E1=9.0, w1=0.0)
    E = np.array([-4.0, -1.0, 1.0, 4.0])
    q = np.tile([0.5, 0.5, 0.0], (4, 1))
    sig = np.full(4, 0.5)
    # T = 0: no energy gain at all; energy loss = chi''(E)
    z = ObservationModel(OneMode(widths=[0.3, 0.3]), ObservationConfig(temperature=0.0)).spectrum(P, q, E, sig)
    assert np.all(z[:2] == 0.0) and np.all(z[2:] > 0)
    # low T tends to T = 0
    cold = ObservationModel(OneMode(widths=[0.3, 0.3]), ObservationConfig(temperature=0.5)).spectrum(P, q, E, sig)
    np.testing.assert_allclose(cold[2:], z[2:], rtol=1e-9)
    assert cold[0] / cold[3] == pytest.approx(np.exp(-4.0 / (KB * 0.5)), rel=1e-9)
    # T = None: the paper's model, no thermal factor and no mirror modes (unchanged): sum w V(E - w)
    none = ObservationModel(OneMode(widths=[0.3, 0.3]), ObservationConfig()).spectrum(P, q, E, sig)
    from scipy.special import voigt_profile
    np.testing.assert_allclose(none, voigt_profile(E - 4.0, 0.5, 0.3), rtol=1e-12)
