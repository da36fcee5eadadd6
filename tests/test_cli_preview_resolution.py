"""``tasai preview`` and ``tasai resolution`` through ``tasai.cli.main``: exit codes and JSON keys."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tasai.cli import main
from tasai.config import InstrumentConfig
from tasai.physics.tas import TASModel

SMALL = ["--set", "window.n_h=13", "--set", "window.n_e=12"]


def test_resolution_json(capsys):
    rc = main(["resolution", "--at", "1,1,0,5", "--at", "0.1,0.1,0,10", "--at=-1,0,0,3", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    pts = out["points"]
    assert len(pts) == 3
    a, b, c = pts
    assert a["reachable"] and a["reason"] is None
    assert a["axes"] == ["Qx", "Qy", "E", "Qz"]
    assert set(a["angles"]) == {"a1", "a2", "a3", "a4", "a5", "a6"}
    M = np.array(a["matrix"])
    assert M.shape == (4, 4)
    assert a["fwhm_e_projected"] == pytest.approx(2.354820045 * math.sqrt(np.linalg.inv(M)[2, 2]), rel=1e-9)
    assert a["fwhm_e_slice"] == pytest.approx(2.354820045 / math.sqrt(M[2, 2]), rel=1e-9)
    ref = TASModel(InstrumentConfig()).resolution(np.array([[1.0, 1.0, 0]]), [5.0])
    assert a["fwhm_e_projected"] == pytest.approx(ref.fwhm_e_projected[0])
    assert not b["reachable"] and "scattering triangle does not close" in b["reason"]
    assert b["matrix"] is None and b["fwhm_e_projected"] is None
    assert c["reachable"] and c["h"] == -1.0


def test_resolution_text_set_and_errors(capsys):
    assert main(["resolution", "--at", "1,1,0,5", "--set", "instrument.hcol=[48.0,40.0,40.0,120.0]",
                 "--set", "instrument.mono_mosaic=35.0", "--set", "instrument.ana_mosaic=35.0"]) == 0
    out = capsys.readouterr().out
    assert "FWHM_E projected 1.51" in out and "A4=" in out and "rows/columns Qx, Qy, E, Qz" in out
    # units and frame stated: angles in degrees, k and Q in inverse Angstrom, M and R0 explained
    assert "r.l.u., E = 5 meV" in out and "|Q|=2.2214 Å⁻¹" in out and "A4=-44.742°" in out
    assert "Qx along Q, Qy perpendicular to Q in the scattering plane, Qz vertical" in out
    assert "Å² (Q-Q), Å/meV (Q-E), 1/meV² (E-E)" in out and "(relative)" in out
    # the direct beam is refused and the refusal names the limit
    assert main(["resolution", "--at", "0.05,0,0,0"]) == 0
    out = capsys.readouterr().out
    assert "unreachable: A4=-1.69° is in the direct beam: |A4| < instrument.min_abs_a4 = 4°" in out
    assert main(["resolution", "--at", "1,1,0"]) == 2
    assert "--at" in capsys.readouterr().err
    assert main(["resolution"]) == 2
    assert "at least one point" in capsys.readouterr().err
    assert main(["resolution", "--at", "1,1,0,5", "--set", "instrument.efixed=-3"]) == 2
    err = capsys.readouterr().err
    assert "instrument.efixed" in err and len(err.strip().splitlines()) == 1
    assert main(["resolution", "/nonexistent/x.toml", "--at", "1,1,0,5"]) == 2


def test_preview_truth_json_and_plot(tmp_path, capsys):
    js, png = tmp_path / "map.json", tmp_path / "map.png"
    rc = main(["preview", *SMALL, "--json", str(js), "--plot", str(png)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "truth" in out and "reachable" in out
    d = json.loads(js.read_text())
    for key in ("source", "params", "param_sources", "H", "E", "intensity", "reachable", "sigma_e", "modes", "axes"):
        assert key in d
    assert d["source"] == "truth" and len(d["H"]) == 13 and len(d["E"]) == 12
    I = np.array([[np.nan if v is None else v for v in row] for row in d["intensity"]])
    ok = np.array(d["reachable"])
    assert I.shape == (13, 12) and np.array_equal(np.isfinite(I), ok)
    assert (~ok).any() and ok.any()  # the pilot window has an unreachable corner
    assert len(d["modes"]) == 13
    m0 = d["modes"][0]
    assert set(m0) == {"q", "energies", "weights"} and m0["q"] == [0.5, 0.5, 0.0]
    assert png.stat().st_size > 1000
    # the map is the observation model with the CN projected width at each reachable point
    assert np.nanmin(I) >= 0.5 - 1e-9  # the pilot background


def test_preview_candidate_and_errors(tmp_path, capsys):
    js = tmp_path / "m.json"
    assert main(["preview", *SMALL, "--model", "M1", "--json", str(js)]) == 0
    d = json.loads(js.read_text())
    assert d["source"] == "model M1"
    assert set(d["param_sources"].values()) <= {"value", "prior_mean", "midpoint of bounds", "observation default"}
    capsys.readouterr()
    assert main(["preview", *SMALL, "--model", "NOPE"]) == 2
    assert "NOPE" in capsys.readouterr().err
    assert main(["preview", *SMALL, "--set", "window.n_h=0"]) == 2


def test_resolution_plot_and_preview_either_convolution(tmp_path, capsys):
    png = tmp_path / "ell.png"
    assert main(["resolution", "--at", "1.2,1.2,0,8", "--at", "0.05,0,0,0", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "wrote" in out and "(1 point)" in out and png.stat().st_size > 10000     # the unreachable one skipped
    assert main(["resolution", "--at", "1.2,1.2,0,8", "--plot", str(tmp_path / "nodir" / "x.png")]) == 2
    assert main(["resolution", "--at", "0.05,0,0,0", "--plot", str(png)]) == 2       # nothing reachable
    # preview: the same map convolved either way; a steep mode's 4-D convolution moves intensity
    maps = {}
    for form in ("projected", "linearised"):
        js = tmp_path / f"{form}.json"
        assert main(["preview", *SMALL, "--resolution", form, "--json", str(js)]) == 0
        d = json.loads(js.read_text())
        assert d["resolution"] == form
        maps[form] = np.array([[np.nan if v is None else v for v in row] for row in d["intensity"]])
    a, b = maps["projected"], maps["linearised"]
    assert np.array_equal(np.isfinite(a), np.isfinite(b))
    assert np.nanmax(np.abs(a - b)) > 0.05 * np.nanmax(a)
    with pytest.raises(SystemExit) as e:
        main(["preview", *SMALL, "--resolution", "bogus"])
    assert e.value.code == 2
