"""The 4-D resolution convolution (tasai.physics.resolution_convolution) against a brute-force Monte Carlo
over the ellipsoid written here, against rescalculator's ConvRes port, and the focusing asymmetry."""
from __future__ import annotations

import numpy as np
import pytest

from tasai.config import InstrumentConfig, ObservationConfig
from tasai.errors import ConfigError
from tasai.physics import resolution_convolution as rc
from tasai.physics.backend import ForwardModel, Modes
from tasai.physics.observation import ObservationModel
from tasai.physics.tas import TASModel

GAMMA = 0.3            # meV, Lorentzian HWHM of the test modes


class CosMode(ForwardModel):
    """omega = gap + W (1 - cos 2 pi h) / 2 along a*, unit weight (test-only backend): steep for W = 20 meV
    (up to 40 meV Å), flat for W = 1 meV."""
    name = "cos"
    param_names = ("gap", "W")

    def modes(self, params, hkl):
        h = np.asarray(hkl, float)[:, 0]
        return Modes(params["gap"] + params["W"] * (1 - np.cos(2 * np.pi * h)) / 2, np.ones(len(h)))


class TwoModes(CosMode):
    """The cos mode and a flat one at 6 meV with half the weight."""

    def modes(self, params, hkl):
        m = super().modes(params, hkl)
        n = len(m.energies)
        return Modes(np.c_[m.energies[:, 0], np.full(n, 6.0)], np.c_[np.ones(n), np.full(n, 0.5)])


STEEP = {"gap": 3.0, "W": 20.0}
FLAT = {"gap": 3.0, "W": 1.0}
#: (params, h) of the peer points: the steep mode on both sides of h = 1 (focusing / defocusing) and at its
#: inflection point, the flat mode at three Q
POINTS = [(STEEP, 1.15), (STEEP, 0.85), (STEEP, 1.25), (FLAT, 1.1), (FLAT, 1.3), (FLAT, 1.5)]


@pytest.fixture(scope="module")
def tas():
    # the thermal TAS of notes/peer-libraries.md section 2 (HB-3-like): Ef 14.7 meV, PG(002), 48-40-40-120
    cfg = InstrumentConfig(hcol=(48, 40, 40, 120), vcol=(120,) * 4, mono_mosaic=35, ana_mosaic=35,
                           sample_mosaic=30, mono_d=3.354, ana_d=3.354, limits={})
    return TASModel(cfg)


def _scan(tas, params, h0, half=8.0, n=61):
    w0 = float(CosMode().modes(params, np.array([[h0, 0, 0]])).energies[0, 0])
    E = np.linspace(w0 - half, w0 + half, n)
    hkl = np.tile([h0, 0.0, 0.0], (n, 1))
    assert tas.reachable_mask(hkl, E).all()
    return hkl, E


def _stats(E, y):
    """(centre of mass, FWHM by linear interpolation, integral) of a scan."""
    A = np.trapezoid(y, E)
    c = np.trapezoid(y * E, E) / A
    hm = y.max() / 2
    i = np.flatnonzero(y >= hm)
    lo = E[i[0] - 1] + (hm - y[i[0] - 1]) * (E[i[0]] - E[i[0] - 1]) / (y[i[0]] - y[i[0] - 1])
    hi = E[i[-1]] + (hm - y[i[-1]]) * (E[i[-1] + 1] - E[i[-1]]) / (y[i[-1] + 1] - y[i[-1]])
    return c, hi - lo, A


def _brute_mc(model, params, kernel, n=60000, seed=0):
    """Monte Carlo over the full 4-D ellipsoid: Δ ~ N(0, M⁻¹), the Lorentzian cross-section at X0 + Δ."""
    z = np.random.default_rng(seed).standard_normal((n, 4))
    L = np.linalg.cholesky(kernel.cov)                                # (N, 4, 4)
    d = np.einsum("nij,sj->nsi", L, z)                                # (N, S, 4)
    q = kernel.hkl[:, None, :] + np.einsum("nij,nsj->nsi", kernel.to_hkl, d[..., [0, 1, 3]])
    m = model.modes(params, q.reshape(-1, 3))
    x = (kernel.E[:, None] + d[..., 2])[..., None] - m.energies.reshape(len(kernel), n, -1)
    lor = GAMMA / np.pi / (x ** 2 + GAMMA ** 2)
    return np.mean(np.sum(m.weights.reshape(len(kernel), n, -1) * lor, axis=2), axis=1)


def _close(a, b, tol=0.02):
    """centre within tol x FWHM, FWHM and integral within tol (relative)."""
    (ca, wa, Aa), (cb, wb, Ab) = a, b
    return abs(ca - cb) <= tol * wb and abs(wa / wb - 1) <= tol and abs(Aa / Ab - 1) <= tol


@pytest.mark.parametrize("params,h0", POINTS)
def test_sampled_matches_brute_force_monte_carlo(tas, params, h0):
    model = CosMode()
    hkl, E = _scan(tas, params, h0)
    k = rc.resolution_kernel(tas, hkl, E)
    sam = rc.convolved_spectrum(model, params, k, "sampled", GAMMA)
    mc = _brute_mc(model, params, k)
    s, m = _stats(E, sam), _stats(E, mc)
    assert _close(s, m), (s, m)


def test_linearised_is_exact_for_a_linear_dispersion_and_projected_for_a_flat_one(tas):
    class Linear(ForwardModel):
        name, param_names = "linear", ("c",)

        def modes(self, params, hkl):
            return Modes(8.0 + params["c"] * (np.asarray(hkl)[:, 0] - 1.2), np.ones(len(hkl)))

    model = Linear()
    hkl = np.tile([1.2, 0.0, 0.0], (41, 1))
    E = np.linspace(2.0, 14.0, 41)
    k = rc.resolution_kernel(tas, hkl, E)
    for c in (-25.0, 0.0, 25.0):
        lin = rc.convolved_spectrum(model, {"c": c}, k, "linearised", GAMMA)
        sam = rc.convolved_spectrum(model, {"c": c}, k, "sampled", GAMMA)
        assert np.max(np.abs(lin - sam)) < 5e-3 * lin.max()          # the sampled form's quadrature error
        mc = _brute_mc(model, {"c": c}, k, n=40000, seed=1)
        assert np.max(np.abs(lin - mc)) < 0.02 * lin.max()
    # flat: the linearised width is the projected one, sqrt(C_EE)
    v0 = rc.mode_slopes(model, {"c": 0.0}, k)
    assert rc.linearised_sigma(k, v0)[:, 0] == pytest.approx(tas.sigma_e(hkl, E), rel=1e-9)


def test_focusing_widths_follow_the_ellipsoid_tilt(tas):
    """Constant-Q scans at Q0 + q and Q0 - q through a steep mode symmetric about Q0 = (1, 0, 0): the
    slopes are equal and opposite, so the two widths differ only through the ellipsoid's Q-E tilt; the
    narrow (focused) side is the one whose slope along the scan has the tilt's sign, and the widths are
    the closed-form sqrt(aᵀ C a) at each side."""
    model = CosMode()
    out = {}
    for h0 in (1.15, 0.85):
        hkl, E = _scan(tas, STEEP, h0, half=10.0, n=81)
        k = rc.resolution_kernel(tas, hkl, E)
        y = rc.convolved_spectrum(model, STEEP, k, "sampled", GAMMA)
        v = rc.mode_slopes(model, STEEP, k)[len(E) // 2, 0]          # meV Å along (Qx, Qy, Qz)
        c = k.cov[len(E) // 2]
        tilt = c[2, :2] @ np.linalg.inv(c[:2, :2])                  # E change per in-plane ΔQ on the ellipsoid
        sig = rc.linearised_sigma(k.subset(slice(len(E) // 2, len(E) // 2 + 1)), v[None, None, :])[0, 0]
        lor_fwhm = 2 * GAMMA
        out[h0] = {"fwhm": _stats(E, y)[1], "align": float(v[:2] @ tilt), "sig": sig, "lor": lor_fwhm}
    a, b = out[1.15], out[0.85]
    focused, defocused = (a, b) if a["fwhm"] < b["fwhm"] else (b, a)
    assert defocused["fwhm"] > 1.5 * focused["fwhm"]
    assert focused["align"] > 0 > defocused["align"]                # the focused slope runs along the tilt
    # the ratio is the one the tilt predicts: Voigt FWHM (Olivero) of the closed-form Gaussian widths
    def voigt_fwhm(sig, lor):
        fg = 2.35482 * sig
        return 0.5346 * lor + np.sqrt(0.2166 * lor ** 2 + fg ** 2)
    pred = voigt_fwhm(b["sig"], b["lor"]) / voigt_fwhm(a["sig"], a["lor"])
    assert b["fwhm"] / a["fwhm"] == pytest.approx(pred, rel=0.05)


def test_several_modes_at_once_and_r0_norm(tas):
    model = TwoModes()
    hkl, E = _scan(tas, STEEP, 1.15, half=9.0)
    k = rc.resolution_kernel(tas, hkl, E)
    both = rc.sampled_spectrum(model, STEEP, k, GAMMA, per_mode=True)
    assert both.shape == (len(E), 2)
    assert both[:, 0] == pytest.approx(rc.sampled_spectrum(CosMode(), STEEP, k, GAMMA), rel=1e-12)
    mc = _brute_mc(model, STEEP, k)
    assert np.max(np.abs(both.sum(axis=1) - mc)) < 0.03 * mc.max()
    area = rc.convolved_spectrum(model, STEEP, k, "linearised", GAMMA)
    r0 = rc.convolved_spectrum(model, STEEP, k, "linearised", GAMMA, norm="r0")
    assert r0 == pytest.approx(area * k.r0 * (2 * np.pi) ** 2 / np.sqrt(np.linalg.det(np.linalg.inv(k.cov))))


def test_observation_model_forms(tas):
    model = CosMode()
    hkl, E = _scan(tas, STEEP, 1.15)
    p = dict(STEEP, amplitude=2.0, background=0.1)
    proj = ObservationModel(model, ObservationConfig(linewidth=GAMMA, resolution="projected"))
    alias = ObservationModel(model, ObservationConfig(linewidth=GAMMA))           # "instrument"
    sig = tas.sigma_e(hkl, E)
    assert proj.intensity(p, hkl, E, sig) == pytest.approx(alias.intensity(p, hkl, E, sig))
    lin = ObservationModel(model, ObservationConfig(linewidth=GAMMA, resolution="linearised"), instrument=tas)
    k = rc.resolution_kernel(tas, hkl, E)
    want = 0.1 + 2.0 * rc.convolved_spectrum(model, STEEP, k, "linearised", GAMMA)
    assert lin.intensity(p, hkl, E) == pytest.approx(want)
    # the steep mode: the full convolution is narrower than the projected Gaussian on the focusing side
    # (h = 1.15) and broader on the defocusing side (h = 0.85)
    assert _stats(E, lin.intensity(p, hkl, E) - 0.1)[1] < 0.8 * _stats(E, proj.intensity(p, hkl, E, sig) - 0.1)[1]
    hkl2, E2 = _scan(tas, STEEP, 0.85)
    sig2 = tas.sigma_e(hkl2, E2)
    assert (_stats(E2, lin.intensity(p, hkl2, E2) - 0.1)[1]
            > 1.5 * _stats(E2, proj.intensity(p, hkl2, E2, sig2) - 0.1)[1])
    g = lin.gradient(p, hkl, E, names=["W", "amplitude"])
    assert g.shape == (len(E), 2) and np.all(np.isfinite(g))
    with pytest.raises(ConfigError, match="observation.resolution"):
        ObservationModel(model, ObservationConfig(resolution="sampled"))
    toy = TASModel(InstrumentConfig(kinematics="none"))
    with pytest.raises(ConfigError, match="kinematics = 'none'"):
        ObservationModel(model, ObservationConfig(resolution="linearised"), instrument=toy)
    with pytest.raises(ValueError, match="resolution_order"):
        ObservationConfig(resolution_order=(0, 5, 3))


def _rescalculator_scan(params, hkl, E, accuracy=(15, 0)):
    """rescalculator 2.0.1's ConvolutionCalculator (ResLib ConvRes, 'fixed' method) on the same scan."""
    pytest.importorskip("rescalculator")
    from lattice_calculator import Lattice
    from rescalculator import ConvolutionCalculator, TASResolution
    n = len(E)
    exp = {"efixed": 14.7, "infin": -1, "dir1": 1, "dir2": 1, "hcol": np.array([48, 40, 40, 120.0]),
           "vcol": np.array([120.0] * 4), "mono": {"tau": "pg(002)", "mosaic": 35},
           "ana": {"tau": "pg(002)", "mosaic": 35}, "sample": {"mosaic": 30, "vmosaic": 30}, "horifoc": -1,
           "moncor": 1}
    # its convolution indexes the frame vectors per point: the orientation must be given once per point
    lat = Lattice(a=4.0, b=4.0, c=10.0, alpha=90, beta=90, gamma=90, orient1=np.tile([[1.0, 0, 0]], (n, 1)),
                  orient2=np.tile([[0, 1.0, 0]], (n, 1)))
    lat.npts = n

    def sqw(H, K, L, W, p):
        om = p["gap"] + p["W"] * (1 - np.cos(2 * np.pi * H)) / 2
        return (GAMMA / np.pi / ((W - om) ** 2 + GAMMA ** 2))[None, :]

    cc = ConvolutionCalculator(TASResolution(lat, backend="numpy"), backend="numpy")
    return cc.convolve(sqw, None, hkl[:, 0], hkl[:, 1], hkl[:, 2], E, [exp] * n, params, method="fixed",
                       accuracy=accuracy)


@pytest.mark.parametrize("params,h0", POINTS)
def test_against_rescalculator_convres(tas, params, h0):
    """Centre, FWHM and integrated intensity of constant-Q scans within 2 % of rescalculator's ResLib
    convolution, in its normalisation (norm = 'r0')."""
    model = CosMode()
    hkl, E = _scan(tas, params, h0, n=41)
    ref = _rescalculator_scan(params, hkl, E)
    k = rc.resolution_kernel(tas, hkl, E)
    for form in ("sampled",) + (("linearised",) if params is FLAT or h0 == 1.25 else ()):
        ours = rc.convolved_spectrum(model, params, k, form, GAMMA, norm="r0")
        assert _close(_stats(E, ours), _stats(E, ref)), (form, _stats(E, ours), _stats(E, ref))


def test_detailed_balance_mode_by_mode_and_finite_at_zero_energy(tas):
    """With a temperature the integrated energy-gain peak is exp(-w/kT) times the loss peak (area norm), and
    the convolved intensity stays finite through E = 0 (the thermal factor sits at the mode energy)."""
    model = CosMode()
    T = 30.0
    p = dict(FLAT, amplitude=1.0, background=0.0)
    obs = ObservationModel(model, ObservationConfig(linewidth=0.05, lineshape="gaussian", resolution="sampled",
                                                    temperature=T), instrument=tas)     # no Lorentzian tails
    h0 = 1.3
    w0 = float(model.modes(FLAT, np.array([[h0, 0, 0]])).energies[0, 0])
    E = np.linspace(0.3, 2 * w0 - 0.3, 121)                   # the loss peak only (the gain scan: its mirror)
    hkl = np.tile([h0, 0.0, 0.0], (len(E), 1))
    assert tas.reachable_mask(hkl, -E).all()
    loss, gain = obs.intensity(p, hkl, E), obs.intensity(p, hkl, -E)
    ratio = np.trapezoid(gain, E) / np.trapezoid(loss, E)
    assert ratio == pytest.approx(np.exp(-w0 / (0.08617333262 * T)), rel=0.02)
    E0 = np.linspace(-1, 1, 21)
    mid = obs.intensity(p, np.tile([h0, 0.0, 0.0], (21, 1)), E0)
    assert np.all(np.isfinite(mid)) and mid.max() < loss.max()


def test_an_axis_with_one_node_keeps_its_variance_in_the_closed_form(tas):
    class Linear(ForwardModel):
        name, param_names = "linear", ()

        def modes(self, params, hkl):
            h = np.asarray(hkl)
            return Modes(8.0 + 20.0 * (h[:, 0] - 1.2) - 5.0 * h[:, 1] + 3.0 * h[:, 2], np.ones(len(h)))

    hkl = np.tile([1.2, 0.0, 0.0], (41, 1))
    E = np.linspace(2.0, 14.0, 41)
    k = rc.resolution_kernel(tas, hkl, E)
    lin = rc.convolved_spectrum(Linear(), {}, k, "linearised", GAMMA)
    one = rc.sampled_spectrum(Linear(), {}, k, GAMMA, order=(1, 1, 1))
    assert one == pytest.approx(lin, rel=1e-6)                  # no nodes, linear: the linearised form itself
    model = CosMode()
    hkl, E = _scan(tas, STEEP, 0.85)
    k = rc.resolution_kernel(tas, hkl, E)
    full = rc.sampled_spectrum(model, STEEP, k, GAMMA, order=(6, 6, 3))
    flat_z = rc.sampled_spectrum(model, STEEP, k, GAMMA, order=(6, 6, 1))   # the mode does not depend on Qz
    assert np.max(np.abs(flat_z - full)) < 2e-3 * full.max()
