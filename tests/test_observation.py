"""The observation model: line shapes (area-normalised Voigt, Gaussian and Lorentzian limits), Bose factor,
form factor, amplitude/background and gradients, checked against independent numerics."""
import numpy as np
import pytest
from scipy.integrate import quad

from tasai.physics.backend import ForwardModel, Modes
from tasai.config import ObservationConfig
from tasai.errors import ConfigError
from tasai.physics.formfactor import J0, j0, qmag
from tasai.physics.observation import KB, ObservationModel


class OneMode(ForwardModel):
    """A test backend: one or two flat modes with parameters (E0, w, E1, w1) and optional widths."""
    name = "test"
    param_names = ("E0", "w", "E1", "w1")

    def __init__(self, widths=None, lineshape=None):
        self._widths, self._shape = widths, lineshape

    def modes(self, p, hkl):
        n = len(hkl)
        e = np.tile([p["E0"], p["E1"]], (n, 1))
        w = np.tile([p["w"], p["w1"]], (n, 1))
        wid = None if self._widths is None else np.tile(self._widths, (n, 1))
        return Modes(e, w, wid, self._shape)


P = dict(E0=5.0, w=2.0, E1=9.0, w1=0.0)


def om(widths=None, lineshape=None, **kw):
    return ObservationModel(OneMode(widths, lineshape), ObservationConfig(**kw))


def q_of(n):
    return np.tile([0.5, 0.5, 0.0], (n, 1))


def test_voigt_is_area_normalised_and_equals_a_numerical_convolution():
    m = om(widths=[0.2, 0.2])
    sig, gam = 0.3, 0.2
    E = np.array([3.5, 4.6, 5.0, 5.25, 6.3])
    got = m.spectrum(P, q_of(len(E)), E, sigma_e=np.full(len(E), sig))
    # independent: integrate Gaussian(y) * Lorentzian(x - y) numerically
    lor = lambda x: gam / np.pi / (x * x + gam * gam)  # noqa: E731
    gau = lambda y: np.exp(-0.5 * (y / sig) ** 2) / (sig * np.sqrt(2 * np.pi))  # noqa: E731
    ref = [2.0 * quad(lambda y: gau(y) * lor(e - 5.0 - y), -12 * sig, 12 * sig, limit=200)[0] for e in E]
    np.testing.assert_allclose(got, ref, rtol=1e-6)
    Eg = np.linspace(-400, 400, 400001)
    area = np.trapezoid(m.spectrum(P, q_of(len(Eg)), Eg, sigma_e=np.full(len(Eg), sig)), Eg)
    assert area == pytest.approx(2.0, rel=1e-3)          # Lorentzian tails beyond +-400 meV: 3e-4


def test_limits_lorentzian_and_gaussian():
    E = np.linspace(0, 10, 11)
    lor = om(widths=[0.5, 0.5]).spectrum(P, q_of(11), E)            # no resolution: pure Lorentzian
    np.testing.assert_allclose(lor, 2.0 * 0.5 / np.pi / ((E - 5) ** 2 + 0.25), rtol=1e-10)
    gau = om(lineshape="gaussian").spectrum(P, q_of(11), E, sigma_e=np.full(11, 0.7))
    np.testing.assert_allclose(gau, 2.0 * np.exp(-0.5 * ((E - 5) / 0.7) ** 2) / (0.7 * np.sqrt(2 * np.pi)), rtol=1e-12)
    # Gaussian intrinsic width (sigma) adds in quadrature with the resolution
    gw = om(widths=[0.4, 0.4], lineshape="gaussian").spectrum(P, q_of(11), E, sigma_e=np.full(11, 0.3))
    np.testing.assert_allclose(gw, 2.0 * np.exp(-0.5 * ((E - 5) / 0.5) ** 2) / (0.5 * np.sqrt(2 * np.pi)), rtol=1e-12)
    # resolution 'none' ignores sigma_e; min_sigma_e floors it
    none = om(widths=[0.5, 0.5], resolution="none").spectrum(P, q_of(11), E, sigma_e=np.full(11, 3.0))
    np.testing.assert_allclose(none, lor, rtol=1e-12)
    fl = om(lineshape="gaussian", min_sigma_e=0.7).spectrum(P, q_of(11), E, sigma_e=np.full(11, np.nan))
    np.testing.assert_allclose(fl, gau, rtol=1e-12)


def test_modes_sum():
    E = np.linspace(0, 12, 25)
    m = om(widths=[0.5, 0.8])
    both = m.spectrum(dict(P, w1=1.5), q_of(25), E)
    ref = 2.0 * 0.5 / np.pi / ((E - 5) ** 2 + 0.25) + 1.5 * 0.8 / np.pi / ((E - 9) ** 2 + 0.64)
    np.testing.assert_allclose(both, ref, rtol=1e-10)


def test_bose_factor():
    T = 10.0
    E = np.array([0.5, 2.0, 5.0, 8.0])
    cold = om(lineshape="gaussian").spectrum(P, q_of(4), E, sigma_e=np.full(4, 1.0))
    warm = om(lineshape="gaussian", temperature=T).spectrum(P, q_of(4), E, sigma_e=np.full(4, 1.0))
    kb = 8.617333262e-5 * 1e3   # CODATA Boltzmann constant, meV/K
    assert KB == pytest.approx(kb, rel=1e-12)
    # detailed balance: [n(E) + 1] (V(E - w) - V(E + w)) against the cold V(E - w) (tests/test_detailed_balance.py)
    gau = lambda x: np.exp(-0.5 * x ** 2) / np.sqrt(2 * np.pi)  # noqa: E731
    mirror = (gau(E - 5.0) - gau(E + 5.0)) / gau(E - 5.0)
    np.testing.assert_allclose(warm / cold, mirror / (1 - np.exp(-E / (kb * T))), rtol=1e-12)
    z = om(lineshape="gaussian", temperature=T).spectrum(P, q_of(1), np.array([0.0]), sigma_e=np.array([1.0]))
    assert np.isfinite(z).all()


def test_form_factor_values():
    lat = (4.0, 4.0, 10.0)
    hkl = np.array([[0.5, 0.5, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    Q = qmag(hkl, lat)
    np.testing.assert_allclose(Q, [2 * np.pi * np.sqrt(0.5) / 4, 2 * np.pi * np.sqrt(2) / 4, 2 * np.pi / 10], rtol=1e-14)
    s2 = (Q / (4 * np.pi)) ** 2
    # Fe3+ <j0>: A=0.3972 a=13.244 B=0.6295 b=4.903 C=-0.0314 c=0.350 D=0.0044 (ILL neutron data booklet)
    ref = 0.3972 * np.exp(-13.244 * s2) + 0.6295 * np.exp(-4.903 * s2) - 0.0314 * np.exp(-0.350 * s2) + 0.0044
    np.testing.assert_allclose(j0("Fe3+", Q), ref, rtol=1e-12)
    for ion in J0:
        assert j0(ion, np.array([0.0]))[0] == pytest.approx(1.0, abs=2e-3)            # normalised at Q = 0
        assert np.all(np.diff(j0(ion, np.linspace(0, 4, 50))) < 0)                    # decreasing at small Q
    m = om(lineshape="gaussian", form_factor="Fe3+", lattice=lat)
    bare = om(lineshape="gaussian")
    E = np.full(3, 5.0)
    sig = np.ones(3)
    np.testing.assert_allclose(m.spectrum(P, hkl, E, sig) / bare.spectrum(P, hkl, E, sig), ref ** 2, rtol=1e-12)
    with pytest.raises(ConfigError, match=r"observation\.form_factor: unknown ion 'Xx9\+'"):
        om(form_factor="Xx9+", lattice=lat).spectrum(P, hkl, E, sig)
    with pytest.raises(ConfigError, match=r"instrument\.lattice: observation\.form_factor = 'Fe3\+' needs the crystal's lattice"):
        om(form_factor="Fe3+")                       # never a made-up 1 A cubic cell


def test_intensity_and_gradients():
    m = om(widths=[0.5, 0.5], amplitude=100.0, background=0.5, temperature=5.0)
    E = np.linspace(1, 10, 19)
    sig = np.full(19, 0.4)
    q = q_of(19)
    spec = m.spectrum(m.full_params(P), q, E, sig)
    np.testing.assert_allclose(m.intensity(P, q, E, sig), 0.5 + 100 * spec, rtol=1e-14)
    np.testing.assert_allclose(m.intensity(dict(P, amplitude=3.0, background=0.0), q, E, sig), 3 * spec, rtol=1e-14)
    names = ["E0", "w", "amplitude", "background"]
    g = m.gradient(P, q, E, sig, names=names)
    assert g.shape == (19, 4)
    np.testing.assert_allclose(g[:, 2], spec, rtol=1e-14)
    np.testing.assert_allclose(g[:, 3], 1.0)
    np.testing.assert_allclose(g[:, 1], 100 * spec / 2.0, rtol=1e-6)               # linear in the weight
    h = 1e-6
    fd = (m.intensity(dict(P, E0=5 + h), q, E, sig) - m.intensity(dict(P, E0=5 - h), q, E, sig)) / (2 * h)
    np.testing.assert_allclose(g[:, 0], fd, rtol=1e-5, atol=1e-6)


def test_gradient_stays_inside_bounds_at_an_edge():
    """At a parameter's bound the finite difference is one-sided: the backend never sees a value outside."""
    from tasai.physics.backend import ForwardModel, Modes
    from tasai.config import ObservationConfig
    from tasai.physics.observation import ObservationModel

    seen = []

    class Ramp(ForwardModel):
        name = "ramp"
        param_names = ("w",)

        def modes(self, params, hkl):
            w = float(params["w"])
            seen.append(w)
            if w < 0:
                raise ValueError("w outside its domain")
            n = len(hkl)
            return Modes(np.full((n, 1), 5.0), np.full((n, 1), w))

    obs = ObservationModel(Ramp(), ObservationConfig(amplitude=2.0, linewidth=0.5))
    hkl = np.zeros((3, 3))
    E = np.array([4.0, 5.0, 6.0])
    g = obs.gradient({"w": 0.0}, hkl, E, names=["w"], bounds={"w": (0.0, 1.0)})
    assert min(seen) >= 0.0
    expect = 2.0 * obs.spectrum({"w": 1.0, "amplitude": 2.0, "background": 0.0}, hkl, E)  # I = A w L
    np.testing.assert_allclose(g[:, 0], expect, rtol=1e-6)
    seen.clear()
    g2 = obs.gradient({"w": 0.3}, hkl, E, names=["w"])  # interior: central difference, unchanged
    assert min(seen) < 0.3 < max(seen)
    np.testing.assert_allclose(g2[:, 0], expect, rtol=1e-6)


def test_gradient_with_the_prefactor_computed_once_is_the_same_numbers():
    """gradient() computes the parameter-free form-factor/Bose prefactor once for all its differences: the
    result is the difference of full spectrum() calls, bit for bit."""
    m = om(widths=[0.5, 0.5], amplitude=100.0, background=0.5, temperature=5.0, form_factor="Fe3+",
           lattice=(4.0, 4.0, 10.0))
    E = np.linspace(1, 10, 19)
    sig = np.full(19, 0.4)
    q = np.column_stack([np.linspace(0.2, 1.4, 19), np.linspace(0.2, 1.4, 19), np.zeros(19)])
    p = m.full_params(P)
    g = m.gradient(P, q, E, sig, names=["E0", "amplitude"])
    h = 1e-4 * 5.0
    up, dn = dict(p, E0=5.0 + h), dict(p, E0=5.0 - h)
    expect = 100.0 * (m.spectrum(up, q, E, sig) - m.spectrum(dn, q, E, sig)) / ((5.0 + h) - (5.0 - h))
    assert np.array_equal(g[:, 0], expect)
    assert np.array_equal(g[:, 1], m.spectrum(p, q, E, sig))
    assert not np.allclose(m._prefactor(q, E), 1.0)      # the prefactor is not trivial here
