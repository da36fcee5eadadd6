"""The geometry of any cell (issue 25.4): |Q| from the reciprocal metric tensor for hexagonal, monoclinic and
triclinic cells against hand formulas, the B-matrix and UB routes, the recorded |Q| of a real HB-3 scan, the one
lattice of a config, and the <j0> / dipole form factors against an independent evaluation of the tables."""
import numpy as np
import pytest

from tasai.config import ExperimentConfig, InstrumentConfig, ObservationConfig, load_config, validate_config
from tasai.errors import ConfigError
from tasai.physics.backend import ForwardModel, Modes
from tasai.physics.formfactor import J0, J2, form_factor, j0, j2, qmag as ff_qmag
from tasai.physics.lattice import b_matrix, qmag, qmag_ub, reciprocal_metric
from tasai.physics.observation import ObservationModel
from tasai.physics.tas import TASModel
from shared_data import require

WINDOW = {"h_min": 0.0, "h_max": 1.0, "e_min": 1.0, "e_max": 10.0}


def test_hexagonal_q_by_hand():
    # MnTe (NiAs type, the HB-3 experiment's cell): 1/d^2 = 4/3 (h^2 + hk + k^2)/a^2 + l^2/c^2
    a, c = 4.1285, 6.6515
    lat = (a, a, c, 90.0, 90.0, 120.0)
    hkl = np.array([[1, 0, 0], [1, 1, 0], [1, 0, 1], [1.5, 0, 1.5], [2, -1, 0.5], [0, 0, 2]], float)
    h, k, l = hkl.T
    hand = 2 * np.pi * np.sqrt(4 / 3 * (h * h + h * k + k * k) / a ** 2 + l * l / c ** 2)
    np.testing.assert_allclose(qmag(hkl, lat), hand, rtol=1e-13)
    # (1, 0, 0): 4 pi / (sqrt 3 a) = 1.7573 1/A; (1, 1, 0): 4 pi / a; an orthogonal reading is 15 % low at (1, 0, 0)
    assert qmag([[1, 0, 0]], lat)[0] == pytest.approx(4 * np.pi / (np.sqrt(3) * a), rel=1e-13)
    assert qmag([[1, 1, 0]], lat)[0] == pytest.approx(4 * np.pi / a, rel=1e-13)
    assert qmag([[1, 0, 0]], (a, a, c))[0] / qmag([[1, 0, 0]], lat)[0] == pytest.approx(np.sqrt(3) / 2, rel=1e-12)


def test_monoclinic_and_triclinic_q_by_hand():
    # monoclinic, unique axis b: 1/d^2 = (h^2/a^2 + k^2 sin^2 b / b^2 + l^2/c^2 - 2 h l cos b / (a c)) / sin^2 b
    a, b, c, beta = 5.0, 6.0, 7.0, 100.0
    lat = (a, b, c, 90.0, beta, 90.0)
    hkl = np.array([[1, 0, 1], [1, 0, -1], [0, 1, 0], [1, 2, 3], [-2, 1, 1]], float)
    h, k, l = hkl.T
    cb, sb = np.cos(np.radians(beta)), np.sin(np.radians(beta))
    inv_d2 = (h * h / a ** 2 + k * k * sb * sb / b ** 2 + l * l / c ** 2 - 2 * h * l * cb / (a * c)) / sb ** 2
    np.testing.assert_allclose(qmag(hkl, lat), 2 * np.pi * np.sqrt(inv_d2), rtol=1e-13)
    # (1 0 1) and (1 0 -1) differ in a monoclinic cell (not in an orthogonal one)
    q = qmag(hkl, lat)
    assert q[0] > q[1] * 1.05
    # triclinic: the metric route (G* = G^-1) and the Busing-Levy B (G* = B^T B) agree; and with the
    # reciprocal lengths and angles by hand: |Q|^2/(2pi)^2 = h^2 a*^2 + ... + 2 h k a* b* cos gamma* + ...
    tri = (4.1, 5.3, 6.7, 78.0, 95.0, 103.0)
    B = b_matrix(tri)
    np.testing.assert_allclose(B.T @ B, reciprocal_metric(tri), rtol=1e-12, atol=1e-15)
    al, be, ga = np.radians(tri[3:])
    V = np.prod(tri[:3]) * np.sqrt(1 - np.cos(al) ** 2 - np.cos(be) ** 2 - np.cos(ga) ** 2
                                   + 2 * np.cos(al) * np.cos(be) * np.cos(ga))
    ast, bst, cst = tri[1] * tri[2] * np.sin(al) / V, tri[0] * tri[2] * np.sin(be) / V, tri[0] * tri[1] * np.sin(ga) / V
    cal = (np.cos(be) * np.cos(ga) - np.cos(al)) / (np.sin(be) * np.sin(ga))
    cbe = (np.cos(al) * np.cos(ga) - np.cos(be)) / (np.sin(al) * np.sin(ga))
    cga = (np.cos(al) * np.cos(be) - np.cos(ga)) / (np.sin(al) * np.sin(be))
    h, k, l = 1.0, -2.0, 0.5
    hand = 2 * np.pi * np.sqrt(h * h * ast ** 2 + k * k * bst ** 2 + l * l * cst ** 2 + 2 * h * k * ast * bst * cga
                               + 2 * h * l * ast * cst * cbe + 2 * k * l * bst * cst * cal)
    assert qmag([[h, k, l]], tri)[0] == pytest.approx(hand, rel=1e-12)


def test_ub_route_and_the_tas_model_use_the_same_metric():
    lat = (4.1285, 4.1285, 6.6515, 90.0, 90.0, 120.0)
    rng = np.random.default_rng(3)
    hkl = rng.uniform(-2, 2, (50, 3))
    # any rotation U leaves |Q| unchanged: |2 pi U B hkl| = the metric's |Q|
    U, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    np.testing.assert_allclose(qmag_ub(hkl, U @ b_matrix(lat)), qmag(hkl, lat), rtol=1e-12)
    # the TAS kinematics (Busing-Levy B, scattering plane (1 0 1) x (0 1 0)... here (1 0 0) x (0 0 1)) gives the same |Q|
    m = TASModel(InstrumentConfig(lattice=lat, orient1=(1, 0, 0), orient2=(0, 0, 1)))
    inplane = hkl * np.array([1.0, 0.0, 1.0])
    np.testing.assert_allclose(m.kinematics(inplane, np.zeros(50)).q, qmag(inplane, lat), rtol=1e-12)
    np.testing.assert_allclose(ff_qmag(hkl, lat), qmag(hkl, lat), rtol=0)


@pytest.mark.realdata
def test_q_of_a_real_hb3_scan_from_its_header():
    """HB-3 (SPICE) records h, k, l and |Q| per point and the lattice and UB in the header: our |Q| from the
    header's hexagonal lattice, and from its UB, match the recorded q column to its 4 printed decimals."""
    from tasai.api import read_scan
    folder = require("mnte-hb3-exp813", "Datafiles")
    checked = 0
    for scan in (40, 45, 60):
        f = read_scan(folder / f"HB3_exp0813_scan{scan:04d}.dat")
        lat = [f.lattice[k] for k in ("a", "b", "c", "alpha", "beta", "gamma")]
        hkl = np.c_[f.column("h"), f.column("k"), f.column("l")]
        q_file = f.data["q"]
        assert lat[5] == 120.0
        np.testing.assert_allclose(qmag(hkl, lat), q_file, atol=6e-4)
        np.testing.assert_allclose(qmag_ub(hkl, np.array(f.ub)), q_file, atol=6e-4)
        # the orthogonal reading of the same numbers is off by more than 5 %
        assert np.all(np.abs(qmag(hkl, lat[:3]) / q_file - 1) > 0.05)
        checked += len(q_file)
    assert checked >= 30


def test_one_lattice_per_config():
    base = {"window": WINDOW}
    hexa = [4.1285, 4.1285, 6.6515, 90.0, 90.0, 120.0]
    # given once, as instrument.lattice: the form factor uses it
    cfg = ExperimentConfig.model_validate({**base, "instrument": {"lattice": hexa},
                                           "observation": {"form_factor": "Mn2+"}})
    assert cfg.observation.lattice == tuple(hexa)
    # given once, as observation.lattice (six numbers): the instrument uses it
    cfg = ExperimentConfig.model_validate({**base, "observation": {"form_factor": "Mn2+", "lattice": hexa}})
    assert cfg.instrument.lattice == tuple(hexa)
    # three numbers are still valid: orthogonal axes
    cfg = ExperimentConfig.model_validate({**base, "observation": {"lattice": [4, 4, 10]},
                                           "instrument": {"lattice": [4, 4, 10, 90, 90, 90]}})
    assert cfg.observation.lattice == (4.0, 4.0, 10.0, 90.0, 90.0, 90.0)
    # two different cells: refused, naming the key
    with pytest.raises(ConfigError, match=r"^observation\.lattice: \[4\.0, 4\.0, 10\.0, 90\.0, 90\.0, 90\.0\] differs "
                                          r"from instrument\.lattice"):
        ExperimentConfig.model_validate({**base, "observation": {"lattice": [4, 4, 10]}, "instrument": {"lattice": hexa}})
    # a form factor without any lattice: an error naming the key, never a 1 A cubic cell
    with pytest.raises(ConfigError, match=r"^instrument\.lattice: observation\.form_factor = 'Fe3\+' needs the crystal's lattice"):
        ExperimentConfig.model_validate({**base, "observation": {"form_factor": "Fe3+"}})
    # bad cells name the key
    for bad, what in (([4, 4], "got 2"), ([4, 4, 4, 90, 90, 200], r"angles must be in \(0, 180\)"),
                      ([4, 4, 4, 120, 120, 120], "do not form a cell"), ([4, -1, 4], "lengths must be > 0")):
        with pytest.raises(ConfigError, match=rf"^observation\.lattice: .*{what}"):
            validate_config({**base, "observation": {"lattice": bad}})
        with pytest.raises(ConfigError, match=rf"^instrument\.lattice: .*{what}"):
            validate_config({**base, "instrument": {"lattice": bad}})
    # the pilot (both given, equal) still loads, and its dump reloads to the same config
    cfg, _ = load_config()
    assert cfg.observation.lattice == cfg.instrument.lattice == (4.0, 4.0, 10.0, 90.0, 90.0, 90.0)
    assert ExperimentConfig.model_validate(cfg.model_dump()) == cfg


class Flat(ForwardModel):
    name = "flat"
    param_names = ("E0",)

    def modes(self, p, hkl):
        return Modes(np.full(len(hkl), p["E0"]), np.ones(len(hkl)))


def test_the_missing_lattice_figure():
    """What the silent 1 A cubic cell cost at (0.7, 0.7, 0) of the 4 x 4 x 10 A pilot cell, Fe3+: a factor 24."""
    hkl = np.array([[0.7, 0.7, 0.0]])
    right = j0("Fe3+", qmag(hkl, (4.0, 4.0, 10.0))) ** 2
    old = j0("Fe3+", qmag(hkl, (1.0, 1.0, 1.0))) ** 2
    assert right / old == pytest.approx(24.0, rel=0.05)
    m = ObservationModel(Flat(), ObservationConfig(form_factor="Fe3+", lattice=(4, 4, 10), lineshape="gaussian"))
    bare = ObservationModel(Flat(), ObservationConfig(lineshape="gaussian"))
    r = m.spectrum({"E0": 3.0}, hkl, [3.0], [1.0]) / bare.spectrum({"E0": 3.0}, hkl, [3.0], [1.0])
    assert r[0] == pytest.approx(right[0], rel=1e-12)


def test_j2_and_dipole_form_factor_against_an_independent_evaluation():
    pt = pytest.importorskip("periodictable")
    ions = {"Mn2+": (pt.Mn, 2), "Fe2+": (pt.Fe, 2), "Fe3+": (pt.Fe, 3), "Co2+": (pt.Co, 2), "Ni2+": (pt.Ni, 2),
            "Cu2+": (pt.Cu, 2), "Cr3+": (pt.Cr, 3)}
    assert set(J0) == set(J2) == set(ions)
    q = np.linspace(0.0, 8.0, 81)
    for ion, (el, charge) in ions.items():
        ff = el.magnetic_ff[charge]
        np.testing.assert_allclose(j0(ion, q), ff.j0_Q(q), atol=2e-4)    # the tables' 3-4 printed digits
        np.testing.assert_allclose(j2(ion, q), ff.j2_Q(q), atol=2e-4)
    # hand value: Fe3+ <j2> at s = 0.3 (|Q| = 1.2 pi), from its printed coefficients
    s2 = 0.09
    hand = s2 * (1.3602 * np.exp(-11.998 * s2) + 1.5188 * np.exp(-5.003 * s2) + 0.4705 * np.exp(-1.991 * s2) + 0.0038)
    assert j2("Fe3+", np.array([4 * np.pi * 0.3]))[0] == pytest.approx(hand, rel=1e-12)
    # the dipole approximation: <j0> + (1 - 2/g) <j2>; g = 2 is <j0>; <j2>(0) = 0, so F(0) = <j0>(0) for any g
    for ion in J0:
        np.testing.assert_allclose(form_factor(ion, q, "dipole", 2.0), j0(ion, q), rtol=0, atol=0)
        g = 2.4
        np.testing.assert_allclose(form_factor(ion, q, "dipole", g), j0(ion, q) + (1 - 2 / g) * j2(ion, q), rtol=1e-14)
        assert j2(ion, np.array([0.0]))[0] == 0.0
        assert np.all(j2(ion, q[1:40]) > 0)
    # an orbital contribution (g > 2) widens F(Q): Co2+ with g = 4.3 at |Q| = 3 1/A lies above <j0>
    assert form_factor("Co2+", np.array([3.0]), "dipole", 4.3)[0] > j0("Co2+", np.array([3.0]))[0] + 0.05
    with pytest.raises(ConfigError, match=r"^observation\.form_factor_approx: unknown approximation 'j4'"):
        form_factor("Fe3+", q, "j4")
    # through the config and the observation model
    obs = ObservationConfig(form_factor="Co2+", form_factor_approx="dipole", lande_g=4.3, lattice=(4, 4, 10),
                            lineshape="gaussian")
    m, bare = ObservationModel(Flat(), obs), ObservationModel(Flat(), ObservationConfig(lineshape="gaussian"))
    hkl = np.array([[1.0, 0.5, 0.0], [1.5, 1.5, 1.0]])
    r = m.spectrum({"E0": 3.0}, hkl, [3.0, 3.0], [1.0, 1.0]) / bare.spectrum({"E0": 3.0}, hkl, [3.0, 3.0], [1.0, 1.0])
    np.testing.assert_allclose(r, form_factor("Co2+", qmag(hkl, (4, 4, 10)), "dipole", 4.3) ** 2, rtol=1e-12)
    with pytest.raises(ConfigError, match=r"^observation\.lande_g: .*greater than 0"):
        validate_config({"window": WINDOW, "observation": {"lande_g": 0}})
