"""``tasai magnet``: a description from a CIF (one J per distance shell) and the expanded form of a
description; the worked example's files (examples/magnet) are what the command writes."""
import json
import os
from pathlib import Path

import numpy as np
import pytest

from tasai.cli import main
from tasai.config import load_config
from tasai.data.cif import read_cif, spin_guess
from tasai.physics.magnet import parse_magnet_description

ROOT = Path(__file__).resolve().parents[1]
EX = ROOT / "examples" / "magnet"

PBNM = """data_vanadate
_cell_length_a 5.28
_cell_length_b 5.61
_cell_length_c 7.55
_cell_angle_alpha 90
_cell_angle_beta 90
_cell_angle_gamma 90
_space_group_IT_number 62
_symmetry_space_group_name_H-M 'P b n m'
loop_
_symmetry_equiv_pos_as_xyz
'x, y, z'
'-x, -y, z+1/2'
'x+1/2, -y+1/2, -z'
'-x+1/2, y+1/2, -z+1/2'
'-x, -y, -z'
'x, y, -z+1/2'
'-x+1/2, y+1/2, z'
'x+1/2, -y+1/2, z+1/2'
loop_
_atom_site_label
_atom_site_type_symbol
_atom_site_fract_x
_atom_site_fract_y
_atom_site_fract_z
V1 V3+ 0.5 0.0 0.0
Y1 Y3+ 0.98 0.07 0.25
"""


def test_the_worked_example_is_what_the_command_writes(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    out = tmp_path / "MnTe.toml"
    assert main(["magnet", "examples/magnet/MnTe.cif", "--shells", "3", "--out", str(out)]) == 0
    assert out.read_text() == (EX / "MnTe.toml").read_text()
    d = parse_magnet_description(out)
    assert d.spacegroup == 194 and [s.name for s in d.magnetic_sites()] == ["Mn1_1", "Mn1_2"]
    assert d.params == ["J1", "J2", "J3"] and d.ground_state == "minimize"
    counts = {}
    for b in d.bonds():
        counts[d.couplings[b.entry].J] = counts.get(d.couplings[b.entry].J, 0) + 1
    assert counts == {"J1": 2, "J2": 6, "J3": 12}
    assert main(["magnet", "examples/magnet/MnTe.cif", "--out", str(out)]) == 2          # never overwritten
    assert main(["magnet", "examples/magnet/MnTe.cif", "--out", str(out), "--force"]) == 0


def test_edited_description_and_run_config_are_valid(monkeypatch):
    monkeypatch.chdir(ROOT)
    d = parse_magnet_description(EX / "mnte_edited.toml")
    shells = parse_magnet_description(ROOT / "examples" / "descriptions" / "mnte.toml")
    key = lambda b: (b.i, b.j, b.offset)  # noqa: E731
    assert sorted(map(key, d.bonds())) == sorted(map(key, shells.bonds()))
    p = dict(J1=1.9, J2=-0.06, J3=0.25, D=0.03)
    for i in range(2):
        np.testing.assert_allclose(d.site_anisotropy(i, p), shells.site_anisotropy(i, p), atol=1e-15)
    cfg, _ = load_config(EX / "mnte-run.toml")
    assert [m.name for m in cfg.models] == ["J1J3D", "J1J2J3D"]


def test_show_a_description(capsys):
    assert main(["magnet", str(EX / "mnte_edited.toml"), "--shells", "4", "--json",
                 "--params", "J1=2,J2=-0.1,J3=0.4,D=0.03"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert len(r["sites"]) == 2 and len(r["bonds"]) == 20
    assert [s["bonds"] for s in r["shells"]] == [2, 6, 12, 2]
    # A-type with moments in the plane: E = S^2 (-2 J1 - 6 J2 ... ) per cell, the plane term 0
    assert r["ground_state"]["energy_meV_per_cell"] == pytest.approx(6.25 * (-2 * 2 + 6 * -0.1 - 12 * 0.4), abs=1e-9)
    u = np.array(r["ground_state"]["directions"]["Mn1_1"][0])
    assert abs(u[2]) < 1e-6


def test_non_standard_setting_is_written_in_p1(tmp_path, monkeypatch):
    cif = tmp_path / "vanadate.cif"
    cif.write_text(PBNM)
    st = read_cif(cif)
    v = next(a for a in st.atoms if a.element == "V")
    assert len(v.orbit) == 4 and v.oxidation == 3
    monkeypatch.chdir(tmp_path)
    assert main(["magnet", str(cif), "--shells", "2"]) == 0
    d = parse_magnet_description(tmp_path / "vanadate.toml")
    assert d.spacegroup is None and len(d.magnetic_sites()) == 4        # Pbnm is not spglib's Pnma: P1
    assert all(s.S == 1.0 for s in d.magnetic_sites())                  # V3+: d2, S = 1


@pytest.mark.parametrize("el, ox, S", [("Mn", 2, 2.5), ("Fe", 3, 2.5), ("Cu", 2, 0.5), ("Ni", 2, 1.0),
                                        ("Co", 2, 1.5), ("V", 4, 0.5), ("Gd", 3, 3.5), ("Er", 3, 1.5),
                                        ("Ce", 3, 0.5), ("Mn", None, None)])
def test_spin_guess(el, ox, S):
    assert spin_guess(el, ox) == S


def test_bad_input_is_one_line(tmp_path, capsys):
    bad = tmp_path / "x.cif"
    bad.write_text("this is not a cif\n")
    assert main(["magnet", str(bad)]) == 2
    no_mag = tmp_path / "nacl.cif"
    no_mag.write_text(PBNM.replace("V1 V3+", "Na1 Na1+"))
    assert main(["magnet", str(no_mag), "--out", str(tmp_path / "n.toml")]) == 2
    assert "no magnetic ion among ['Na', 'Y']" in capsys.readouterr().err
    assert main(["magnet", str(EX / "MnTe.cif"), "--shells", "0"]) == 2
    assert main(["magnet", str(EX / "mnte_edited.toml"), "--params", "J1=1"]) == 2
    assert main(["magnet", str(EX / "mnte_edited.toml"), "--ions", "Mn"]) == 2


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_a_run_on_the_description_from_the_cif(tmp_path, monkeypatch):
    """examples/magnet/mnte-run.toml (truth and candidates: the edited description written from the CIF),
    shortened, the candidates on the closed-form two_sublattice backend (the same description, the same
    numbers as pyspinw, faster): it runs, fits both candidates and writes its summary."""
    monkeypatch.chdir(ROOT)
    out = tmp_path / "run"
    assert main(["run", "examples/magnet/mnte-run.toml", "--out", str(out), "-q", "--set", "run.budget=10",
                 "--set", "discovery.grid_points=5", "--set", "discovery.max_points=8",
                 "--set", 'models.J1J3D.backend="two_sublattice"',
                 "--set", 'models.J1J2J3D.backend="two_sublattice"']) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["n_measurements"] == 10 and set(s["models"]) == {"J1J3D", "J1J2J3D"}
    assert all(np.isfinite(m["aic"]) for m in s["models"].values())
