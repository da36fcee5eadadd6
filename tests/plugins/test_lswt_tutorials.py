"""SpinW's and Sunny's published tutorial systems through tasai's magnet description and the pyspinw backend:
mode energies against PySpinW called directly (its own objects, bonds listed by hand) to 1e-6 meV, against
the closed forms where one exists, and against the numbers the tutorials state.  The descriptions are
``examples/descriptions/tutorials/*.toml``; the Hamiltonians are from the tutorials (SpinW tutorials 1, 2,
3, 9, 12, 14 and their Sunny ports ``examples/spinw_tutorials/SW*.jl``)."""
from pathlib import Path

import numpy as np
import pytest

from tasai.physics.groundstate import spiral_energy, supercell_energy
from tasai.physics.magnet import parse_magnet_description
from tasai.plugins import Registry

try:
    from tasai_plugins.backends.pyspinw_backend import _import_pyspinw
    ps = _import_pyspinw()
except Exception as exc:  # noqa: BLE001
    pytest.skip(f"pyspinw not importable: {exc}", allow_module_level=True)

from pyspinw.anisotropy import Anisotropy  # noqa: E402
from pyspinw.exchange import Exchange  # noqa: E402

TUT = Path(__file__).resolve().parents[2] / "examples" / "descriptions" / "tutorials"
TOL = 1e-6   # meV

#: what each test measured: system -> {"direct": max |E_tasai - E_pyspinw direct| (meV), "closed": max
#: |E - closed form| (meV) or None, "stated": [(what, tutorial's value, ours)]}.  With
#: TASAI_TUTORIAL_RESULTS=FILE.md the module writes them as the table of docs/magnets.md (and FILE.json).
RESULTS: dict = {}


@pytest.fixture(scope="module", autouse=True)
def _write_results():
    yield
    import json
    import os
    out = os.environ.get("TASAI_TUTORIAL_RESULTS")
    if not out or not RESULTS:
        return
    rows = ["| system (tutorial) | description | max \\|E - PySpinW direct\\| | max \\|E - closed form\\| | "
            "stated by the tutorial (or exact) | tasai |", "|---|---|---|---|---|---|"]
    for name, r in RESULTS.items():
        stated = "; ".join(f"{w}: {a}" for w, a, _ in r["stated"]) or "-"
        ours = "; ".join(f"{b}" for _, _, b in r["stated"]) or "-"
        closed = "-" if r["closed"] is None else f"{r['closed']:.1e} meV"
        rows.append(f"| {name} | `{r['file']}` | {r['direct']:.1e} meV | {closed} | {stated} | {ours} |")
    Path(out).write_text("\n".join(rows) + "\n")
    Path(out).with_suffix(".json").write_text(json.dumps(RESULTS, indent=1, default=float))


def _record(name, file, md, E, closed=None, stated=()):
    RESULTS[name] = {"file": file, "direct": float(np.abs(np.sort(md.energies, 1) - np.sort(E, 1)).max()),
                     "closed": None if closed is None else float(closed), "stated": list(stated)}


@pytest.fixture(scope="module")
def reg():
    return Registry()


def _model(reg, name):
    return reg.create("backend", "pyspinw", "custom", description=str(TUT / name))


def _direct(ham, q, n, rotating=False):
    E, I = ham._energies_and_intensities(q_vectors=np.ascontiguousarray(q, float), use_rust=True,
                                         use_rotating=rotating, intensity_unit="spin", components="Sperp")
    E, I = np.real(E), np.real(I)
    o = np.argsort(E, 1)[:, -n:]
    return np.take_along_axis(E, o, 1), np.take_along_axis(I, o, 1)


def _path(*corners, n=41):
    pts = [np.linspace(a, b, n) for a, b in zip(corners[:-1], corners[1:])]
    return np.vstack(pts) + 1e-7


def _cmp(md, E, I):
    np.testing.assert_allclose(np.sort(md.energies, 1), np.sort(E, 1), rtol=0, atol=TOL)
    # total S_perp weight per q (degenerate modes share theirs arbitrarily); at a Goldstone point of a
    # magnetic Bragg peak the weight diverges as 1/omega and the round-off of the state dominates: skip those
    ok = I.sum(1) < 1e3
    np.testing.assert_allclose(md.weights.sum(1)[ok], I.sum(1)[ok], rtol=1e-6, atol=1e-9)


def test_sw01_fm_chain(reg):
    q = _path([0, 0, 0], [1, 0, 0])
    md = _model(reg, "sw01_fm_chain.toml").modes({"J": -1.0}, q)
    s = ps.Site(0, 0, 0, 0, 0, 1.0, name="Cu")
    ham = ps.Hamiltonian(ps.Structure([s], ps.UnitCell(3, 8, 8)), [ps.HeisenbergExchange(s, s, j=-1.0, cell_offset=(1, 0, 0))], [])
    E, I = _direct(ham, q, 1)
    _cmp(md, E, I)
    closed = 2 * 1 * 1 * (1 - np.cos(2 * np.pi * q[:, 0]))
    np.testing.assert_allclose(md.energies[:, 0], closed, atol=1e-9)
    assert md.energies.max() == pytest.approx(4.0, abs=1e-6)          # 4 S |J| at h = 1/2
    _record("FM chain (SW01)", "sw01_fm_chain.toml", md, E, np.abs(md.energies[:, 0] - closed).max(),
            [("band top 4 S abs(J) (closed form)", "4 meV", f"{md.energies.max():.6f} meV")])


def test_sw02_afm_chain(reg):
    q = _path([0, 0, 0], [1, 0, 0])
    md = _model(reg, "sw02_afm_chain.toml").modes({"J": 1.0}, q)
    s = ps.Site(0, 0, 0, 0, 0, 1.0, name="Cu")
    sc = ps.DirectSupercell(2, 1, 1)
    st = sc.spins_for(s)
    st[0, 0, 0], st[1, 0, 0] = (0, 0, 1.0), (0, 0, -1.0)
    ham = ps.Hamiltonian(ps.Structure([s], ps.UnitCell(3, 8, 8), supercell=sc),
                         [ps.HeisenbergExchange(s, s, j=1.0, cell_offset=(1, 0, 0))], [])
    E, I = _direct(ham, q, 2)
    _cmp(md, E, I)
    closed = 2 * 1 * 1 * np.abs(np.sin(2 * np.pi * q[:, 0]))
    np.testing.assert_allclose(md.energies, np.c_[closed, closed], atol=1e-6)   # two degenerate bands
    _record("AFM chain (SW02)", "sw02_afm_chain.toml", md, E, np.abs(md.energies - closed[:, None]).max(),
            [("two degenerate bands", "yes", f"max split {np.ptp(md.energies, 1).max():.1e} meV")])
    # minimising the energy from a ferromagnetic start finds the same Neel state
    d = parse_magnet_description(TUT / "sw02_afm_chain.toml").model_dump()
    m2 = reg.create("backend", "pyspinw", "custom", description=dict(d, ground_state="minimize", propagation=None,
                                                                    supercell=[2, 1, 1]))
    assert m2.ground_state({"J": 1.0})["energy"] == pytest.approx(-1.0, abs=1e-9)   # per cell: -J S^2
    np.testing.assert_allclose(m2.modes({"J": 1.0}, q).energies, md.energies, atol=TOL)


def test_sw03_frustrated_chain_incommensurate(reg):
    p = {"J1": -1.0, "J2": 2.0}
    m = _model(reg, "sw03_frustrated_chain.toml")
    gs = m.ground_state(p)
    k = gs["k"][0] % 1.0
    assert min(abs(k - 0.2300534561), abs(k - (1 - 0.2300534561))) < 1e-8      # the tutorial's k
    assert gs["energy"] == pytest.approx(-33 / 16 * abs(p["J1"]), abs=1e-10)    # the tutorial's -33/16 |J1|
    assert np.cos(2 * np.pi * k) == pytest.approx(-p["J1"] / (4 * p["J2"]), abs=1e-9)
    assert m._rotating                                                        # computed in the rotating frame
    q = _path([0, 0, 0], [1, 0, 0])
    md = m.modes(p, q)
    s = ps.Site(0, 0, 0, 1.0, 0, 0, name="M")
    kk = np.arccos(1 / 8) / (2 * np.pi)
    ham = ps.Hamiltonian(ps.Structure([s], ps.UnitCell(3, 8, 8),
                                      supercell=ps.helical_supercell(np.array([0., 0, 1]), np.array([kk, 0., 0]))),
                         [ps.HeisenbergExchange(s, s, j=-1.0, cell_offset=(1, 0, 0)),
                          ps.HeisenbergExchange(s, s, j=2.0, cell_offset=(2, 0, 0))], [])
    E, I = _direct(ham, q, 3, rotating=True)
    _cmp(md, E, I)
    # closed form of a single-k spiral: one of the three rotating-frame branches is omega(q)
    Jq = lambda x: 2 * p["J1"] * np.cos(2 * np.pi * x) + 2 * p["J2"] * np.cos(4 * np.pi * x)  # noqa: E731
    h = q[:, 0]
    w = np.sqrt((Jq(h) - Jq(kk)) * ((Jq(h + kk) + Jq(h - kk)) / 2 - Jq(kk)))
    assert np.abs(md.energies - w[:, None]).min(1).max() < 1e-6
    _record("frustrated J1-J2 chain, incommensurate (SW03)", "sw03_frustrated_chain.toml", md, E,
            np.abs(md.energies - w[:, None]).min(1).max(),
            [("k", "0.2300534561", f"{min(k, 1 - k):.10f}"), ("E per site", "-33/16 = -2.0625 meV", f"{gs['energy']:.10f} meV")])


def test_sw09_kagome_dm_by_symmetry(reg):
    p = {"J": 1.0, "Dz": -0.08}
    d = parse_magnet_description(TUT / "sw09_kagome_dm.toml")
    assert [s.name for s in d.magnetic_sites()] == ["M_1", "M_2", "M_3"]
    bonds = d.bonds()
    assert len(bonds) == 6 and all(abs(b.distance - 3.0) < 1e-9 for b in bonds)      # all six nn bonds
    for b in bonds:                                  # every bond: J 1 + DM (0 0 +-0.08), rotated by P-3
        M = d.bond_matrix(b, p)
        np.testing.assert_allclose((M + M.T) / 2, np.eye(3), atol=1e-12)
        assert abs(abs(M[0, 1]) - 0.08) < 1e-12 and abs(M[0, 2]) < 1e-12 and abs(M[1, 2]) < 1e-12
    m = _model(reg, "sw09_kagome_dm.toml")
    gs = m.ground_state(p)
    u = np.array([gs["directions"][f"M_{i}"].reshape(3) for i in (1, 2, 3)])
    np.testing.assert_allclose(u @ u.T, np.where(np.eye(3) > 0, 1.0, -0.5), atol=1e-6)   # 120 degrees, in plane
    assert np.abs(u[:, 2]).max() < 1e-6
    assert gs["energy"] == pytest.approx(6 * (-0.5 - 0.08 * np.sqrt(3) / 2), abs=1e-9)
    q = np.r_[_path([-0.5, 0, 0], [0, 0, 0], [0.5, 0.5, 0], n=21), np.random.default_rng(1).uniform(-1, 1, (10, 3))]
    md = m.modes(p, q)
    # PySpinW directly: its own sites, the six bonds listed by hand with the DM vectors of P-3, the
    # minimised moments
    cell = ps.UnitCell(6, 6, 8, 90, 90, 120)
    sites = [ps.Site(*pos, *u[i], name=f"M{i}") for i, pos in enumerate([(0.5, 0, 0), (0, 0.5, 0), (0.5, 0.5, 0)])]
    ex = [Exchange(sites[b.i], sites[b.j], b.offset, d.bond_matrix(b, p)) for b in bonds]
    ham = ps.Hamiltonian(ps.Structure(sites, cell), ex, [])
    E, I = _direct(ham, q, 3)
    _cmp(md, E, I)
    flat = md.energies[np.arange(len(q)), np.argmin(np.abs(md.energies - 0.97), 1)]
    assert flat.max() - flat.min() < 1e-6 and round(float(flat.mean()), 2) == 0.97   # "a flat band at about 0.97 meV"
    _record("kagome k = 0 with DM, P-3 (SW09)", "sw09_kagome_dm.toml", md, E, None,
            [("flat band", "about 0.97 meV", f"{flat.mean():.4f} meV (spread {np.ptp(flat):.0e})")])


def _tri_closed(p, q, S=1.5):
    Jq = lambda x: 2 * p["J"] * (np.cos(2 * np.pi * x[:, 0]) + np.cos(2 * np.pi * x[:, 1])  # noqa: E731
                                 + np.cos(2 * np.pi * (x[:, 0] + x[:, 1])))
    k = np.array([[1 / 3, 1 / 3, 0]])
    jk = Jq(k)[0]
    return S * np.sqrt(np.maximum((Jq(q) - jk + 2 * p["D"]) * ((Jq(q + k) + Jq(q - k)) / 2 - jk), 0))


def test_sw12_triangular_easy_plane(reg):
    p = {"J": 1.0, "D": 0.2}
    m = _model(reg, "sw12_triangular_easy_plane.toml")
    gs = m.ground_state(p)
    assert gs["energy"] == pytest.approx(3 * 1.5 ** 2 * (-0.5), abs=1e-9)      # 3 bonds per site at 120 degrees
    q = np.r_[_path([0, 0, 0], [1, 1, 0], n=31), np.random.default_rng(4).uniform(-1, 1, (10, 3))]
    md = m.modes(p, q)
    assert md.energies.shape == (len(q), 9)                                     # 3 x 3 magnetic cell
    # PySpinW directly: the 120-degree state in a 3 x 3 DirectSupercell, shell bonds listed by hand
    s = ps.Site(0, 0, 0, 1.5, 0, 0, name="M")
    sc = ps.DirectSupercell(3, 3, 1)
    st = sc.spins_for(s)
    for i in range(3):
        for j in range(3):
            t = 2 * np.pi * (i + j) / 3
            st[i, j, 0] = (1.5 * np.cos(t), 1.5 * np.sin(t), 0.0)
    ham = ps.Hamiltonian(ps.Structure([s], ps.UnitCell(3, 3, 4, 90, 90, 120), supercell=sc),
                         [ps.HeisenbergExchange(s, s, j=1.0, cell_offset=o) for o in [(1, 0, 0), (0, 1, 0), (1, 1, 0)]],
                         [Anisotropy(s, np.diag([0, 0, 0.2]))])
    E, I = _direct(ham, q, 9)
    _cmp(md, E, I)
    # the closed form of the spiral: every supercell mode is omega(q + G) for a G of the 3 x 3 cell
    folds = np.stack([_tri_closed(p, q + [a / 3, b / 3, 0]) for a in range(3) for b in range(3)], 1)
    # (at the Goldstone points both are sqrt(round-off), ~1e-5 meV)
    np.testing.assert_allclose(np.sort(md.energies, 1), np.sort(folds, 1), atol=2e-5)
    # the same magnet as a spiral in the rotating frame (exact: J and +D S_z^2 are symmetric about z)
    d = parse_magnet_description(TUT / "sw12_triangular_easy_plane.toml").model_dump()
    d.update(supercell=None, ground_state="given", order="spiral", propagation=[1 / 3, 1 / 3, 0], spiral_axis=[0, 0, 1])
    rot = reg.create("backend", "pyspinw", "custom", description=d)
    assert rot._rotating
    mr = rot.modes(p, q)
    er = mr.energies
    assert np.abs(er - _tri_closed(p, q)[:, None]).min(1).max() < 2e-5
    # 2k != G: the rotating frame's weights are right - the same total S_perp as the 3 x 3 supercell of k
    sup = reg.create("backend", "pyspinw", "custom", description=dict(d, frame="supercell")).modes(p, q)
    assert sup.energies.shape[1] == 9
    ok = sup.weights.sum(1) < 1e3
    np.testing.assert_allclose(mr.weights.sum(1)[ok], sup.weights.sum(1)[ok], rtol=1e-5)   # 2e-6 next to Gamma
    _record("triangular AFM, easy plane (SW12)", "sw12_triangular_easy_plane.toml", md, E,
            np.abs(np.sort(md.energies, 1) - np.sort(folds, 1)).max(),
            [("120-degree order (tutorial); its E per site -3 J S^2 / 2", "-3.375 meV", f"{gs['energy']:.6f} meV")])


def test_sw14_yvo3_tensors_on_several_sites(reg):
    p = dict(Jab=2.6, Jc=3.1, delta=0.35, K1=0.90, K2=0.97, d=1.15)
    d = parse_magnet_description(TUT / "sw14_yvo3.toml")
    assert [len(d.single_ion_entries(i)) for i in range(2)] == [1, 1]
    np.testing.assert_allclose(d.site_anisotropy(1, p), np.diag([-0.9, 0, 0]))     # classical: as written
    m = _model(reg, "sw14_yvo3.toml")
    gs = m.ground_state(p)
    u = np.concatenate([gs["directions"]["V1"].reshape(-1, 3), gs["directions"]["V2"].reshape(-1, 3)])
    # Neel (G-type) order along c with a uniform canting towards a (the tutorial: "Neel order with canting")
    assert np.all(np.abs(np.abs(u[:, 2]) - np.abs(u[0, 2])) < 1e-6) and np.abs(u[0, 2]) > 0.9
    assert np.all(np.abs(u[:, 1]) < 1e-6) and 0.05 < np.abs(u[0, 0]) < 0.5
    q = np.r_[_path([0.75, 0.75, 0], [0.5, 0.5, 0], [0.5, 0.5, 1], n=21), np.random.default_rng(2).uniform(-1, 1, (10, 3))]
    md = m.modes(p, q)
    assert md.energies.shape == (len(q), 8) and md.energies.min() > 0.5          # gapped: a stable minimum
    # PySpinW directly: the two sites in a 2 x 2 x 1 DirectSupercell with the minimised moments, the
    # exchange matrices and the -K1 S_x^2 tensors written out by hand
    Jc1 = lambda s: np.array([[p["K2"] - p["Jc"] * (1 + s * p["delta"]), 0, -s * p["d"]],  # noqa: E731
                              [0, -p["Jc"] * (1 + s * p["delta"]), 0], [s * p["d"], 0, -p["Jc"] * (1 + s * p["delta"])]])
    v1 = ps.Site(0, 0, 0, *(0.5 * u[0]), name="V1")
    v2 = ps.Site(0, 0, 0.5, *(0.5 * u[4]), name="V2")
    sc = ps.DirectSupercell(2, 2, 1)
    for site, arr in ((v1, gs["directions"]["V1"]), (v2, gs["directions"]["V2"])):
        st = sc.spins_for(site)
        for idx in np.ndindex(2, 2, 1):
            st[idx] = tuple(0.5 * arr[idx])
    ex = [ps.HeisenbergExchange(s, s, j=2.6, cell_offset=o) for s in (v1, v2) for o in [(1, 0, 0), (0, 1, 0)]]
    ex += [Exchange(v1, v2, (0, 0, 0), Jc1(+1)), Exchange(v2, v1, (0, 0, 1), Jc1(-1))]
    an = [Anisotropy(s, np.diag([-0.9, 0, 0])) for s in (v1, v2)]
    ham = ps.Hamiltonian(ps.Structure([v1, v2], ps.UnitCell(5.2821 / np.sqrt(2), 5.6144 / np.sqrt(2), 7.5283),
                                      supercell=sc), ex, an)
    E, I = _direct(ham, q, 8)
    _cmp(md, E, I)
    _record("YVO3: K tensors on both sites, matrix exchange with DM (SW14)", "sw14_yvo3.toml", md, E, None,
            [("Neel order with canting", "yes", f"canting {np.degrees(np.arcsin(abs(u[0, 0]))):.2f} deg towards a")])


def test_minimised_energies_are_the_classical_energies():
    """The minimiser's energy is the energy of the state it returns (supercell and spiral)."""
    d = parse_magnet_description(TUT / "sw14_yvo3.toml")
    p = dict(Jab=2.6, Jc=3.1, delta=0.35, K1=0.90, K2=0.97, d=1.15)
    from tasai.physics.groundstate import minimise
    gs = minimise(d, p)
    spins = np.stack([0.5 * gs["directions"][n] for n in ("V1", "V2")], 3).reshape(-1, 3)
    assert supercell_energy(d, p, spins) == pytest.approx(gs["energy"], abs=1e-12)
    d3 = parse_magnet_description(TUT / "sw03_frustrated_chain.toml")
    assert spiral_energy(d3, {"J1": -1.0, "J2": 2.0}, k=[np.arccos(1 / 8) / (2 * np.pi), 0, 0]) == pytest.approx(-33 / 16)
