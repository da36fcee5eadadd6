"""Dispersion tables (tasai.data.dispersion) and their fits (tasai.inference.dispersion, tasai fit
--dispersion): the one-to-one nearest-mode pairing, parameters and covariance against the truth of a
synthetic table, AIC weights over candidates, and the command's files, figure and one-line errors."""
import json
from pathlib import Path

import numpy as np
import pytest

from tasai.cli import main
from tasai.config import load_config
from tasai.data.dispersion import fit_dispersion, load_dispersion, looks_like_dispersion
from tasai.errors import UsageError
from tasai.inference.dispersion import assign
from tasai.plugins import Registry

TRUE = dict(J1=1.3, J2=0.25, D=0.05, S=1.0)

CONFIG = """
[run]
name = "fm-dispersion"
seed = 3
[window]
origin = [0.0, 0.0, 0.0]
direction = [1.0, 0.0, 0.0]
h_min = 0.0
h_max = 0.5
e_min = 0.1
e_max = 20.0
[[models]]
name = "J1D"
backend = "analytic"
model = "fm_square"
params = { J1 = { min = 0.2, max = 4.0 }, J2 = { value = 0.0, fixed = true }, D = { min = 0.0, max = 0.5 }, S = { value = 1.0, fixed = true } }
[[models]]
name = "J1J2D"
backend = "analytic"
model = "fm_square"
params = { J1 = { min = 0.2, max = 4.0 }, J2 = { min = -0.5, max = 1.0 }, D = { min = 0.0, max = 0.5 }, S = { value = 1.0, fixed = true } }
"""


def _table(tmp_path, sigma=0.05, seed=0, header="h,k,l,E,sigma_E"):
    m = Registry().create("backend", "analytic", "fm_square")
    h = np.linspace(0.05, 0.5, 10)
    q = np.r_[np.c_[h, 0 * h, 0 * h], np.c_[h, h, 0 * h]]
    e = m.modes(TRUE, q).energies[:, 0]
    rng = np.random.default_rng(seed)
    E = e + rng.normal(0, sigma, len(e))
    path = tmp_path / "table.csv"
    lines = ["# synthetic FM square lattice, J1 = 1.3, J2 = 0.25, D = 0.05 meV", header]
    lines += [f"{a:.4f},{b:.4f},{c:.4f},{x:.5f},{sigma}" for (a, b, c), x in zip(q, E)]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_assignment_is_one_to_one_nearest_and_skips_weightless_modes():
    energies = np.array([[1.0, 2.0, 5.0, 9.0]])
    weights = np.array([[1.0, 0.0, 0.5, 0.2]])          # mode 1 (E = 2) is a weightless folded copy
    E = np.array([1.9, 4.0, 8.0])
    sig = np.ones(3)
    got = assign(E, sig, np.zeros(3, int), np.zeros(3, int), energies, weights)
    assert got.tolist() == [0, 2, 3]                     # not 1.9 -> the weightless mode at 2.0
    # one to one: two energies near the same mode do not both take it
    got = assign(np.array([4.9, 5.1]), np.ones(2), np.zeros(2, int), np.zeros(2, int), energies, weights)
    assert sorted(got.tolist()) == [2, 3] or sorted(got.tolist()) == [0, 2]
    assert len(set(got.tolist())) == 2
    # a named mode (1-based among the modes with weight) is kept
    got = assign(np.array([4.9]), np.ones(1), np.array([3]), np.zeros(1, int), energies, weights)
    assert got.tolist() == [3]
    # more energies than modes: the surplus goes to the nearest
    got = assign(np.array([1.0, 1.1, 5.0, 9.0, 9.1]), np.ones(5), np.zeros(5, int), np.zeros(5, int), energies, weights)
    assert sorted(got.tolist()) == [0, 0, 2, 3, 3]


def test_fit_recovers_parameters_and_weights(tmp_path):
    cfg_path = tmp_path / "cfg.toml"
    cfg_path.write_text(CONFIG)
    cfg, _ = load_config(str(cfg_path), [])
    table = load_dispersion(_table(tmp_path))
    assert len(table) == 20 and table.notes[0].startswith("synthetic")
    summary, state, fitter = fit_dispersion(cfg, table)
    assert summary["leader"] == "J1J2D" and summary["decisive"]
    f = state.fits["J1J2D"]
    for p in ("J1", "J2", "D"):
        assert abs(f.values[p] - TRUE[p]) < 3.5 * f.stderr[p], (p, f.values[p], f.stderr[p])
    assert f.chi2 < 20 + 4 * np.sqrt(2 * 17)
    # the covariance is the inverse Fisher of the energies (plus the weak prior curvature)
    w = np.array(list(state.posterior.values()))
    assert np.isclose(w.sum(), 1.0) and state.evidence_ratio > 100
    assert summary["models"]["J1J2D"]["cov"] and np.allclose(np.sqrt(np.diag(f.cov)), [f.stderr[p] for p in f.free])
    # AIC = chi2 + 2 p, as for intensity fits
    assert f.aic == pytest.approx(f.chi2 + 2 * 3)


def test_same_seed_same_result(tmp_path):
    cfg_path = tmp_path / "cfg.toml"
    cfg_path.write_text(CONFIG)
    cfg, _ = load_config(str(cfg_path), [])
    table = load_dispersion(_table(tmp_path))
    a = fit_dispersion(cfg, table)[0]
    b = fit_dispersion(cfg, table)[0]
    assert a["models"] == b["models"]


def test_command_writes_summary_table_and_figure(tmp_path, capsys):
    cfg_path = tmp_path / "cfg.toml"
    cfg_path.write_text(CONFIG)
    out = tmp_path / "fit"
    rc = main(["fit", str(cfg_path), "--dispersion", str(_table(tmp_path)), "--out", str(out), "-q"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["kind"] == "dispersion" and s["leader"] == "J1J2D" and s["n_energies"] == 20
    assert json.loads((out / "dispersion.json").read_text())["points"][0]["sigma_E"] == 0.05
    assert (out / "dispersion.png").stat().st_size > 10000
    text = capsys.readouterr().out
    assert "leader: J1J2D" in text and "J1=" in text


@pytest.mark.parametrize("body, msg", [
    ("h,k,l,E\n0,0,0,1\n", "has no sigma_E column"),
    ("h,k,l,E,sigma_E\n0,0,0,x,1\n", r"line 2: E = 'x' is not a number"),
    ("h,k,l,E,sigma_E\n0,0,0,1,0\n", r"line 2: sigma_E = 0 must be > 0"),
    ("h,k,l,E,sigma_E,mode\n0,0,0,1,1,0\n", r"line 2: mode = 0 must be >= 1"),
    ("h,k,l,E,sigma_E\n", "no data rows"),
])
def test_bad_tables_are_one_line(tmp_path, body, msg):
    p = tmp_path / "bad.csv"
    p.write_text(body)
    with pytest.raises(UsageError, match=msg):
        load_dispersion(p)
    cfg_path = tmp_path / "cfg.toml"
    cfg_path.write_text(CONFIG)
    assert main(["fit", str(cfg_path), "--dispersion", str(p), "-q"]) == 2


def test_dispersion_tables_are_told_from_measurement_tables(tmp_path):
    assert looks_like_dispersion(_table(tmp_path))
    m = tmp_path / "meas.csv"
    m.write_text("h,k,l,E,counts,monitor\n0.5,0,0,2,10,1000\n")
    assert not looks_like_dispersion(m)
    t = _table(tmp_path, header="QH\tQK\tQL\tEN\tdE".replace("\t", ","))
    assert looks_like_dispersion(t) and len(load_dispersion(t)) == 20


def test_prior_overrides_carry_the_fit_into_a_run(tmp_path):
    from tasai.data.dispersion import prior_overrides
    cfg_path = tmp_path / "cfg.toml"
    cfg_path.write_text(CONFIG)
    cfg, _ = load_config(str(cfg_path), [])
    summary, state, _ = fit_dispersion(cfg, load_dispersion(_table(tmp_path)))
    sets = prior_overrides(cfg, summary)
    cfg2, raw2 = load_config(str(cfg_path), sets)
    m = {x.name: x for x in cfg2.models}
    f = state.fits["J1J2D"]
    assert m["J1J2D"].params["J1"].prior_mean == pytest.approx(f.values["J1"])
    assert m["J1J2D"].params["J1"].prior_sigma == pytest.approx(max(f.stderr["J1"], 1e-3 * 3.8))
    assert m["J1J2D"].params["J1"].value == pytest.approx(f.values["J1"])
    assert m["J1J2D"].prior == pytest.approx(state.posterior["J1J2D"])
    assert m["J1D"].prior == pytest.approx(max(state.posterior["J1D"], 1e-6))
    assert m["J1D"].params["J2"].fixed                              # fixed parameters are untouched


@pytest.mark.slow
def test_run_seeded_with_a_dispersion_table(tmp_path):
    """tasai run PILOT --seed-data TABLE: the table is fitted first, the run starts from its priors."""
    root = Path(__file__).resolve().parents[1]
    m = Registry().create("backend", "analytic", "afm_square", lattice=(4.0, 4.0, 10.0))
    H = np.linspace(0.55, 1.45, 12)
    e = m.modes(dict(J1=1.25, J2=0.2, D=0.02, S=2.5), np.c_[H, H, 0 * H]).energies[:, 0]
    t = tmp_path / "d.csv"
    t.write_text("h,k,l,E,sigma_E\n" + "".join(f"{h},{h},0,{x},0.2\n" for h, x in zip(H, e)))
    out = tmp_path / "run"
    assert main(["run", str(root / "examples" / "pilot.toml"), "--seed-data", str(t), "--out", str(out), "-q",
                 "--set", "run.budget=10", "--set", "discovery.grid_points=10", "--set", "discovery.max_points=10",
                 "--set", "window.n_h=31", "--set", "window.n_e=30"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    seeded = json.loads((out / "seed_dispersion.json").read_text())
    m4 = next(x for x in cfg["models"] if x["name"] == "M4")
    assert m4["params"]["J1"]["prior_mean"] == pytest.approx(seeded["models"]["M4"]["params"]["J1"]["value"])
    assert json.loads((out / "summary.json").read_text())["n_measurements"] == 10   # no imported points


def test_mnte_hb3_table_fit_is_the_committed_result(monkeypatch):
    """examples/magnet/mnte_dispersion_fit.json is what `tasai fit ... --dispersion` gives on the committed table."""
    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(root)
    cfg, _ = load_config("examples/magnet/mnte-dispersion.toml")
    summary, state, _ = fit_dispersion(cfg, load_dispersion("examples/magnet/mnte_hb3_dispersion.csv"))
    ref = json.loads((root / "examples" / "magnet" / "mnte_dispersion_fit.json").read_text())
    assert summary["leader"] == ref["leader"]
    for name, m in ref["models"].items():
        assert summary["models"][name]["chi2"] == pytest.approx(m["chi2"], rel=1e-4)
        for p, v in m["params"].items():
            assert summary["models"][name]["params"][p]["value"] == pytest.approx(v["value"], rel=1e-4, abs=1e-6)


@pytest.mark.realdata
def test_mnte_hb3_table_is_what_the_script_extracts(tmp_path):
    """examples/magnet/mnte_hb3_dispersion.csv is what examples/magnet/hb3_dispersion.py extracts from the real
    HB-3 scans."""
    import importlib.util
    from shared_data import require
    data = require("mnte-hb3-exp813", "Datafiles")
    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("hb3_dispersion", root / "examples" / "magnet" / "hb3_dispersion.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "t.csv"
    assert mod.main(data, out) == 0
    assert out.read_text() == (root / "examples" / "magnet" / "mnte_hb3_dispersion.csv").read_text()
