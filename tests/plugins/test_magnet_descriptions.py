"""The grown magnet description (shells, exchange matrices, DM, single-ion tensors, expressions) through
the pyspinw backend, checked against hand LSWT formulas and against PySpinW called directly."""
from pathlib import Path

import numpy as np
import pytest

from tasai.errors import ConfigError
from tasai.physics.magnet import evaluate, parse_magnet_description
from tasai.plugins import Registry

try:
    from tasai_plugins.backends.pyspinw_backend import _import_pyspinw
    ps = _import_pyspinw()
except Exception as exc:  # noqa: BLE001
    pytest.skip(f"pyspinw not importable: {exc}", allow_module_level=True)

ROOT = Path(__file__).resolve().parents[2]
MNTE = ROOT / "examples" / "descriptions" / "mnte.toml"
A, C = 4.1285, 6.6515


@pytest.fixture(scope="module")
def reg():
    return Registry()


def _mnte_hand(p, q, S=2.5, K=None):  # K default: the renormalized 0.8 D of S = 5/2
    """Two-sublattice LSWT of A-type MnTe (moments in the plane, hard axis c with K (S^z)^2):
    omega = S sqrt((P -+ Q)(P +- Q + 2K)), P = J_AB(0) - J_AA(0) + J_AA(q), Q = J_AB(q)."""
    K = p["D"] * (1 - 1 / (2 * S)) if K is None else K
    h, k, l = np.asarray(q, float).T
    g = lambda h, k: np.cos(2 * np.pi * h) + np.cos(2 * np.pi * k) + np.cos(2 * np.pi * (h + k))  # noqa: E731
    jaa = lambda h, k, l: 2 * p["J2"] * g(h, k)  # noqa: E731
    jab = lambda h, k, l: 2 * np.cos(np.pi * l) * (p["J1"] + 2 * p["J3"] * g(h, k))  # noqa: E731
    P = jab(0, 0, 0) - jaa(0, 0, 0) + jaa(h, k, l)
    Q = jab(h, k, l)
    return np.sort(np.c_[S * np.sqrt((P - Q) * (P + Q + 2 * K)), S * np.sqrt((P + Q) * (P - Q + 2 * K))], 1)


MNTE_P = dict(J1=2.0, J2=-0.1, J3=0.4, D=0.05)


def test_mnte_shells_have_the_right_bonds():
    d = parse_magnet_description(MNTE)
    got = {}
    for b in d.bonds():
        got.setdefault(d.couplings[b.entry].J, []).append(b.distance)
    assert {k: len(v) for k, v in got.items()} == {"J1": 2, "J2": 6, "J3": 12}   # per cell, each bond once
    np.testing.assert_allclose(got["J1"], C / 2, rtol=1e-12)
    np.testing.assert_allclose(got["J2"], A, rtol=1e-12)
    np.testing.assert_allclose(got["J3"], np.hypot(A, C / 2), rtol=1e-12)
    # J1 joins the two sublattices, J2 stays in a plane, J3 joins the planes
    assert {(b.i, b.j) for b in d.bonds() if b.entry == 0} == {(0, 1)}
    assert {(b.i, b.j) for b in d.bonds() if b.entry == 1} == {(0, 0), (1, 1)}
    assert {(b.i, b.j) for b in d.bonds() if b.entry == 2} == {(0, 1)}


@pytest.mark.parametrize("p", [MNTE_P, dict(J1=3.1, J2=0.2, J3=0.5, D=0.01)])
def test_mnte_energies_match_the_hand_formula(reg, p):
    rng = np.random.default_rng(3)
    q = np.r_[rng.uniform(-1.5, 1.5, (60, 3)), [[0, 0, 1], [0, 0, 1.5], [0.5, 0, 1], [1 / 3, 1 / 3, 1.2]]]
    m = reg.create("backend", "pyspinw", "custom", description=str(MNTE))
    md = m.modes(p, q)
    assert md.energies.shape == (len(q), 2)
    np.testing.assert_allclose(np.sort(md.energies, 1)[:-4], _mnte_hand(p, q)[:-4], rtol=0, atol=1e-9)
    # at the Goldstone point (0 0 1) LSWT's zero mode is sqrt(round-off): ~1e-6 meV
    np.testing.assert_allclose(np.sort(md.energies, 1)[-4:], _mnte_hand(p, q)[-4:], rtol=0, atol=2e-5)
    # zone centre of the magnetic cell (0 0 1): in-plane Goldstone mode and the out-of-plane gap
    e = np.sort(m.modes(p, [[0, 0, 1.0]]).energies[0])
    jab0 = 2 * (p["J1"] + 6 * p["J3"])
    assert e[0] < 1e-5 and e[1] == pytest.approx(2 * 2.5 * np.sqrt(jab0 * 0.8 * p["D"]), abs=1e-9)


def _mnte_direct(p, S=2.5):
    """MnTe built with PySpinW's own calls, its 20 bonds listed by hand (not by tasai's shell generator)."""
    from pyspinw.anisotropy import Anisotropy
    cell = ps.UnitCell(A, A, C, 90, 90, 120)
    m1 = ps.Site(0, 0, 0, S, 0, 0, name="Mn1")
    m2 = ps.Site(0, 0, 0.5, -S, 0, 0, name="Mn2")
    ex = [ps.HeisenbergExchange(m1, m2, j=p["J1"], cell_offset=o) for o in [(0, 0, 0), (0, 0, -1)]]
    inplane = [(1, 0, 0), (0, 1, 0), (1, 1, 0)]                      # gamma = 120: a + b is a nearest neighbour
    ex += [ps.HeisenbergExchange(s, s, j=p["J2"], cell_offset=o) for s in (m1, m2) for o in inplane]
    six = inplane + [tuple(-x for x in o) for o in inplane]
    ex += [ps.HeisenbergExchange(m1, m2, j=p["J3"], cell_offset=(o[0], o[1], z)) for o in six for z in (0, -1)]
    an = [Anisotropy(s, np.diag([0, 0, p["D"] * (1 - 1 / (2 * S))])) for s in (m1, m2)]   # renormalized
    return ps.Hamiltonian(ps.Structure([m1, m2], cell), ex, an)


def test_mnte_matches_pyspinw_called_directly(reg):
    rng = np.random.default_rng(5)
    q = rng.uniform(-1.2, 1.2, (50, 3))
    E, I = _mnte_direct(MNTE_P)._energies_and_intensities(q_vectors=q, use_rust=True, use_rotating=False,
                                                          intensity_unit="spin", components="Sperp")
    E, I = np.real(E), np.real(I)
    order = np.argsort(E, 1)[:, -2:]
    md = reg.create("backend", "pyspinw", "custom", description=str(MNTE)).modes(MNTE_P, q)
    np.testing.assert_allclose(md.energies, np.take_along_axis(E, order, 1), rtol=0, atol=1e-9)
    np.testing.assert_allclose(md.weights, np.take_along_axis(I, order, 1), rtol=1e-7, atol=1e-10)


def test_single_ion_conventions(reg):
    """renormalized (the default) = classical with every single-ion matrix scaled by 1 - 1/(2S)."""
    d = parse_magnet_description(MNTE).model_dump()
    assert d["single_ion"] == "renormalized"
    q = np.random.default_rng(2).uniform(-1, 1, (20, 3))
    e_ren = reg.create("backend", "pyspinw", "custom", description=d).modes(MNTE_P, q).energies
    e_cla = reg.create("backend", "pyspinw", "custom", description=dict(d, single_ion="classical")).modes(
        dict(MNTE_P, D=0.8 * MNTE_P["D"]), q).energies
    np.testing.assert_allclose(e_ren, e_cla, atol=1e-10)
    np.testing.assert_allclose(np.sort(e_ren, 1), _mnte_hand(MNTE_P, q), atol=1e-9)


def test_shells_equal_the_hand_listed_mnte_and_two_sublattice_takes_them(reg):
    """examples/descriptions/mnte.toml (shells, plane D) = examples/mnte/mnte.toml (20 bonds listed, axis c with
    D < 0, S a parameter), through pyspinw and through the closed-form two_sublattice backend."""
    q = np.random.default_rng(8).uniform(-1.5, 1.5, (40, 3))
    listed = dict(MNTE_P, D=-MNTE_P["D"], S=2.5)
    a = reg.create("backend", "pyspinw", "custom", description=str(MNTE)).modes(MNTE_P, q)
    b = reg.create("backend", "pyspinw", "custom", description=str(ROOT / "examples/mnte/mnte.toml")).modes(listed, q)
    # the hand-listed file uses the HB-3 cell (4.128474, 6.651507): same bonds, energies independent of the metric
    np.testing.assert_allclose(a.energies, b.energies, atol=1e-9)
    t = reg.create("backend", "two_sublattice", "custom", description=str(MNTE)).modes(MNTE_P, q)
    np.testing.assert_allclose(np.sort(t.energies, 1), np.sort(a.energies, 1), atol=1e-6)


def test_anisotropy_forms_are_the_same_matrix():
    base = {"lattice": [4, 4, 4], "params": ["D"], "single_ion": "classical",
            "sites": [{"name": "M", "S": 1.5}], "couplings": [{"sites": ["M", "M"], "offset": [1, 0, 0], "J": -1}]}
    forms = [{"site": "M", "plane": [0, 0, 2], "D": "D"}, {"site": "M", "axis": [0, 0, 1], "D": "-D"},
             {"site": "M", "K": [0, 0, "D"]}, {"site": "M", "Kzz": "D"},
             {"site": "M", "matrix": [[0, 0, 0], [0, 0, 0], [0, 0, "D"]]}]
    mats = [parse_magnet_description(dict(base, anisotropy=[f])).single_ion_matrix(0, {"D": 0.3}) for f in forms]
    for m in mats:
        np.testing.assert_allclose(m, np.diag([0, 0, 0.3]), atol=1e-15)


def test_exchange_forms_and_dm_convention():
    base = {"lattice": [4, 4, 4], "params": ["J", "Dz", "G"], "sites": [{"name": "M", "S": 1}]}
    d = parse_magnet_description(dict(base, couplings=[
        {"sites": ["M", "M"], "offset": [1, 0, 0], "J": "J", "DM": [0, 0, "Dz"], "G": [0, 0, "G"]}]))
    M = d.exchange_matrix(0, dict(J=1.0, Dz=0.2, G=0.05))
    np.testing.assert_allclose(M, [[1, 0.2, 0], [-0.2, 1, 0], [0, 0, 1.05]])
    si, sj = np.array([0.3, -0.5, 0.8]), np.array([-0.1, 0.9, 0.2])
    assert si @ dm_part(M) @ sj == pytest.approx(0.2 * np.cross(si, sj)[2])   # D.(S_i x S_j)


def dm_part(M):
    return (M - M.T) / 2


def test_expressions():
    p = dict(J1=2.0, J2=0.5)
    assert evaluate("J1", p) == 2.0 and evaluate("-J1", p) == -2.0 and evaluate(" - J1", p) == -2.0
    assert evaluate("J1 - 2*J2", p) == 1.0 and evaluate("sqrt(J1**2)/2 + pi", p) == pytest.approx(1 + np.pi)
    assert evaluate(0.25, p) == 0.25


@pytest.mark.parametrize("change, key, msg", [
    ({"couplings": [{"shell": 1, "J": "J1", "DM": [0, 0, 1]}]}, "couplings.0", "isotropic J only"),
    ({"couplings": [{"shell": 1, "J": "J1"}, {"sites": ["Mn1", "Mn2"], "offset": [0, 0, 0], "J": "J1"}]},
     "description", r"couplings\[1\] and couplings\[0\] both give the bond Mn1 -> Mn2"),
    ({"couplings": [{"shell": 1, "J": "J1", "offset": [1, 0, 0]}]}, "couplings.0", "leave offset out"),
    ({"couplings": [{"shell": 1, "J": "__import__('os')"}]}, "description", "is not allowed"),
    ({"couplings": [{"shell": 1, "J": "J1 +"}]}, "description", "not valid arithmetic"),
    ({"couplings": [{"shell": 1, "J": "J9"}]}, "description", r"parameters \['J9'\] are used but not listed"),
    ({"couplings": [{"sites": ["Mn1", "Mn1"], "distance": 3.0, "J": "J1"}]}, "description", "no bond at distance 3.0"),
    ({"anisotropy": [{"site": "Mn1", "axis": [0, 0, 1], "K": [1, 1, 1]}]}, "anisotropy.0", "exactly one of"),
    ({"anisotropy": [{"site": "Mn1", "matrix": [[0, 1, 0], [0, 0, 0], [0, 0, 0]]}]}, "anisotropy.0.matrix",
     "must be symmetric"),
    ({"couplings": [{"sites": ["Mn1", "Mn2"], "J": 1, "matrix": [1, 1, 1]}]}, "couplings.0", "either matrix"),
    ({"sites": [{"name": "Mn1", "S": 2.5}, {"name": "Mn2", "S": 2.5, "position": [1, 0, 0]}]}, "description",
     "same position"),
])
def test_bad_descriptions_name_the_field(change, key, msg):
    d = {"lattice": [A, A, C, 90, 90, 120], "params": ["J1"],
         "sites": [{"name": "Mn1", "S": 2.5}, {"name": "Mn2", "S": 2.5, "position": [0, 0, 0.5]}],
         "couplings": [{"shell": 1, "J": "J1"}]}
    d.update(change)
    if "J1" not in str(d["couplings"]) and "J1" not in str(d.get("anisotropy", "")):
        d["params"] = []
    with pytest.raises(ConfigError, match=msg) as exc:
        parse_magnet_description(d, where="description")
    assert exc.value.key == ("description." + key if key != "description" else key)


def _mnte_sg(**coupling_extra):
    return {"lattice": [A, A, C, 90, 90, 120], "params": ["J1", "J2", "J3", "D"], "spacegroup": "P6_3/mmc",
            "sites": [{"name": "Mn", "position": [0, 0, 0], "S": 2.5, "directions": [[1, 0, 0], [-1, 0, 0]]}],
            "couplings": [dict({"sites": ["Mn_1", "Mn_2"], "offset": [0, 0, 0], "J": "J1"}, **coupling_extra),
                          {"sites": ["Mn_1", "Mn_1"], "offset": [1, 0, 0], "J": "J2"},
                          {"sites": ["Mn_1", "Mn_2"], "offset": [1, 0, 0], "J": "J3"}],
            "anisotropy": [{"site": "Mn", "plane": [0, 0, 1], "D": "D"}]}


def test_space_group_expands_sites_bonds_and_anisotropy(reg):
    """MnTe from P6_3/mmc, Wyckoff 2a and one bond per class = the shell description, bond for bond."""
    d = parse_magnet_description(_mnte_sg())
    assert [(s.name, s.position) for s in d.magnetic_sites()] == [("Mn_1", (0.0, 0.0, 0.0)), ("Mn_2", (0.0, 0.0, 0.5))]
    shells = parse_magnet_description(MNTE)
    key = lambda b: (b.i, b.j, b.offset)  # noqa: E731
    assert sorted(map(key, d.bonds())) == sorted(map(key, shells.bonds()))
    assert [len(d.single_ion_entries(i)) for i in range(2)] == [1, 1]
    for i in range(2):
        np.testing.assert_allclose(d.site_anisotropy(i, MNTE_P), shells.site_anisotropy(i, MNTE_P), atol=1e-14)
    q = np.random.default_rng(9).uniform(-1, 1, (30, 3))
    a = reg.create("backend", "pyspinw", "custom", description=_mnte_sg()).modes(MNTE_P, q)
    b = reg.create("backend", "pyspinw", "custom", description=str(MNTE)).modes(MNTE_P, q)
    np.testing.assert_allclose(a.energies, b.energies, atol=1e-9)
    np.testing.assert_allclose(a.weights, b.weights, rtol=1e-7, atol=1e-10)


def test_symmetry_forbidden_dm_is_refused():
    # the Mn-Mn bond along c has a 3-fold axis along it and a mirror through its middle: no DM allowed
    with pytest.raises(ConfigError, match=r"couplings\[0\]: the exchange matrix breaks the symmetry of P6_3/mmc"):
        parse_magnet_description(_mnte_sg(DM=[0, "J1", 0]))
    with pytest.raises(ConfigError, match=r"directions lists 1 moments but the orbit .* has 2 sites"):
        parse_magnet_description(dict(_mnte_sg(), sites=[{"name": "Mn", "S": 2.5, "directions": [[1, 0, 0]]}]))
    with pytest.raises(ConfigError, match="unknown space-group symbol 'P7'"):
        parse_magnet_description(dict(_mnte_sg(), spacegroup="P7"))


def test_spiral_order_checks():
    base = {"lattice": [3, 8, 8], "params": ["J"], "sites": [{"name": "M", "S": 1, "direction": [1, 0, 0]}],
            "couplings": [{"sites": ["M", "M"], "offset": [1, 0, 0], "J": "J"}]}
    with pytest.raises(ConfigError, match="components must be 0 or 1/2; use order = 'spiral'"):
        parse_magnet_description(dict(base, propagation=[0.3, 0, 0]))
    with pytest.raises(ConfigError, match="must be perpendicular to spiral_axis"):
        parse_magnet_description(dict(base, propagation=[0.3, 0, 0], order="spiral", spiral_axis=[1, 0, 0]))
    with pytest.raises(ConfigError, match="incommensurate"):
        parse_magnet_description(dict(base, propagation=[0.2300534561, 0, 0], order="spiral", spiral_axis=[0, 0, 1],
                                      frame="supercell"))
    d = parse_magnet_description(dict(base, propagation=[0.25, 0, 0], order="spiral", spiral_axis=[0, 0, 1]))
    assert d.uses_rotating_frame() and d.n_magnetic() == 3
    # an anisotropy that is not symmetric about the axis: the supercell (k = 1/4 is commensurate)
    d = parse_magnet_description(dict(base, propagation=[0.25, 0, 0], order="spiral", spiral_axis=[0, 0, 1],
                                      params=["J", "K"], anisotropy=[{"site": "M", "K": ["K", 0, 0]}]))
    assert d.rotation_symmetric() is not None and not d.uses_rotating_frame() and d.supercell_size() == (4, 1, 1)
    # 2k = G: the rotating frame's intensities are wrong, auto takes the supercell; asking for it warns
    d = parse_magnet_description(dict(base, propagation=[0.5, 0, 0], order="spiral", spiral_axis=[0, 0, 1]))
    assert d.two_k_is_G() and not d.uses_rotating_frame() and d.supercell_size() == (2, 1, 1)
    with pytest.warns(UserWarning, match="2k = G"):
        Registry().create("backend", "pyspinw", "custom", description=dict(
            base, propagation=[0.5, 0, 0], order="spiral", spiral_axis=[0, 0, 1], frame="rotating"))


def test_analytic_backend_says_it_takes_no_description(reg):
    for model, opts in (("custom", {"description": str(MNTE)}), ("afm_square", {"description": str(MNTE)})):
        with pytest.raises(ConfigError, match="takes no magnet description .* use backend = 'pyspinw'"):
            reg.create("backend", "analytic", model, **opts)
