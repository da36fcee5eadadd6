"""An experiment is more than one cut (issue 25.5): a [domain] of several cuts (constant-Q and constant-E
included) and of the recorded points of data files; the path coordinate by hand; nothing is ever projected;
``tasai fit``, ``tasai run --seed-data`` and the run's own seeds share one rule for what lies on the candidate
set; a run on three cuts; a [window] stays exactly the one cut it was."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tasai.config import load_config, validate_config
from tasai.data.domain import domain_candidates, experiment_domain, locate, require_on_domain
from tasai.errors import ConfigError, UsageError
from tasai.physics.lattice import b_matrix
from tasai.physics.window import Cut, PathDomain, grid_candidates

ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "examples" / "pilot.toml"
MULTICUT = ROOT / "examples" / "multicut.toml"
FORMATS = ROOT / "tests" / "data" / "formats"
CUTS = [{"name": "a", "origin": [0, 0, 0], "direction": [1, 1, 0], "h_min": 0.5, "h_max": 1.0, "e_min": 1, "e_max": 5,
         "n_h": 6, "n_e": 5},
        {"name": "b", "origin": [1, 1, 0], "direction": [1, 0, 0], "h_min": 0.0, "h_max": 0.5, "e_min": 1, "e_max": 5,
         "n_h": 6, "n_e": 5},                                   # starts where a ends: no jump
        {"name": "q", "origin": [1.5, 0.5, 0], "e_min": 2, "e_max": 10, "n_e": 9},        # constant Q
        {"name": "e", "origin": [0, 0, 0], "direction": [0, 1, 0], "h_min": 0.5, "h_max": 1.5, "e_min": 4.0,
         "e_max": 4.0, "n_h": 11, "n_e": 7}]                    # constant E


def _cfg(domain=None, **extra):
    base = {"instrument": {"lattice": [4.0, 4.0, 10.0, 90, 90, 90]}}
    base.update({"domain": domain} if domain is not None else {"window": {"h_min": 0.5, "h_max": 1.7, "e_min": 0.5,
                                                                          "e_max": 30.0}})
    base.update(extra)
    return validate_config(base)


def test_window_or_domain_and_the_cut_tables():
    with pytest.raises(ConfigError, match=r"^window: required key is missing: the candidate set is a \[window\]"):
        validate_config({})
    with pytest.raises(ConfigError, match=r"^domain: give either \[window\] .* not both"):
        validate_config({"window": {"h_min": 0, "h_max": 1, "e_min": 1, "e_max": 2}, "domain": {"cuts": CUTS}})
    with pytest.raises(ConfigError, match=r"^domain: .*a domain needs cuts"):
        validate_config({"domain": {}})
    with pytest.raises(ConfigError, match=r"^domain\.cuts\[0\]: .*e_max \(1\.0\) must be >= e_min \(2\.0\)"):
        validate_config({"domain": {"cuts": [{"e_min": 2, "e_max": 1}]}})
    with pytest.raises(ConfigError, match=r"^domain\.cuts\[0\]: .*direction \[0\.0, 0\.0, 0\.0\] must be non-zero"):
        validate_config({"domain": {"cuts": [{"direction": [0, 0, 0], "h_max": 1, "e_min": 1, "e_max": 2}]}})
    # a [window] config is the one Cut it always was, with the same candidates
    cfg, _ = load_config(PILOT)
    dom = experiment_domain(cfg)
    assert isinstance(dom, Cut)
    a, b = domain_candidates(dom, cfg), grid_candidates(Cut.from_config(cfg.window), 61, 60)
    assert np.array_equal(a.H, b.H) and np.array_equal(a.E, b.E) and np.array_equal(a.hkl, b.hkl) and not a.extra


def test_the_path_coordinate_by_hand():
    cfg = _cfg({"cuts": CUTS})
    dom = experiment_domain(cfg)
    assert isinstance(dom, PathDomain) and len(dom) == 4
    a_star = 2 * np.pi / 4.0                       # 1/A per r.l.u. along a* (and b*) of the 4 x 4 x 10 A cell
    la = 0.5 * np.sqrt(2) * a_star                 # cut a: (H, H, 0), H 0.5 .. 1
    lb = 0.5 * a_star                              # cut b: starts at (1, 1, 0) where a ends
    jump_bq = np.hypot(0.0, 0.5) * a_star          # (1.5, 1, 0) -> (1.5, 0.5, 0)
    jump_qe = np.hypot(1.5, 0.0) * a_star          # (1.5, 0.5, 0) -> (0, 0.5, 0)
    le = 1.0 * a_star
    p = dom.parts
    np.testing.assert_allclose([p[0].offset, p[0].length], [0.0, la], rtol=1e-12)
    np.testing.assert_allclose([p[1].offset, p[1].length], [la, lb], rtol=1e-12)           # no jump
    np.testing.assert_allclose([p[2].offset, p[2].length], [la + lb + jump_bq, 0.0], rtol=1e-12)
    np.testing.assert_allclose([p[3].offset, p[3].length], [la + lb + jump_bq + jump_qe, le], rtol=1e-12)
    assert dom.h_range == pytest.approx((0.0, la + lb + jump_bq + jump_qe + le))
    assert dom.e_range == (1.0, 10.0)
    # candidates: 6x5 + 6x5 (less the shared (1, 1, 0) column) + 9 constant-Q + 11 constant-E, each on its part
    c = domain_candidates(dom, cfg)
    assert len(c) == 30 + 25 + 9 + 11
    assert np.bincount(c.extra["part"]).tolist() == [30, 25, 9, 11]
    assert set(np.round(c.E[c.extra["part"] == 3], 9)) == {4.0}
    assert np.all(np.ptp(c.hkl[c.extra["part"] == 2], axis=0) == 0)
    # the candidates' H is where they are on the path, and hkl(H) gives their Q back
    np.testing.assert_allclose(dom.hkl(c.H), c.hkl, atol=1e-12)
    np.testing.assert_allclose(locate(dom, c.hkl, c.E), c.H, atol=1e-12)
    # a point on no part: NaN, never a projection (0.01 r.l.u. off cut a, or E outside a part's range)
    assert np.all(np.isnan(locate(dom, [[0.7, 0.71, 0.0], [0.7, 0.7, 0.0]], [3.0, 6.0])))
    # the per-candidate direction along the path is a unit length in Q on cuts, zero at constant Q
    qd = 2 * np.pi * c.extra["direction"] @ b_matrix(cfg.instrument.lattice).T
    np.testing.assert_allclose(np.linalg.norm(qd[c.extra["part"] != 2], axis=1), 1.0, rtol=1e-12)
    assert np.all(qd[c.extra["part"] == 2] == 0)


def _pt(h, k, l, E, i=0):
    return {"h": h, "k": k, "l": l, "E": E, "intensity": 1.0, "sigma": 0.1, "count_time": 60.0, "counts": 60,
            "request_id": f"x-{i}-{h}-{k}", "seq": 0, "run_id": "x", "provenance": {"phase": "physics", "batch": i}}


def test_fit_and_seed_data_share_one_rule():
    """The issue's case: an (H, 0, 0) scan against the pilot's (H, H, 0) window is refused by `tasai fit` and
    `--seed-data` with the same line (it was projected onto (H, H, 0) and called decisive); with an (H, 0, 0)
    cut in a [domain] both accept it."""
    from tasai.data.datafile import PointSet, seed_records
    from tasai.data.fit import fit_points
    cfg, _ = load_config(PILOT)
    pts = [_pt(0.7, 0.7, 0.0, 5.0, 0), _pt(0.9, 0.9, 0.0, 8.0, 0), _pt(1.0, 0.0, 0.0, 4.0, 1), _pt(1.1, 0.0, 0.0, 4.0, 1)]
    line = (r"x\.csv: point 2: \(h, k, l, E\) = \(1, 0, 0, 4\) is on no part of the candidate set \(2 of 4 such "
            r"points\) - \[window\] Q = \(0\.0, 0\.0, 0\.0\) \+ H\*\(1\.0, 1\.0, 0\.0\), H in \[0\.5, 1\.7\], E in "
            r"\[0\.5, 30\] meV; tasai never projects a point onto a cut")
    with pytest.raises(UsageError, match=line):
        seed_records(PointSet(pts, "x.csv", "csv", []), "r", cfg)
    with pytest.raises(UsageError, match=line):
        fit_points(cfg, pts, data_info={"file": "x.csv"})
    # E outside the window: also on no part
    with pytest.raises(UsageError, match=r"point 0: \(h, k, l, E\) = \(0\.7, 0\.7, 0, 40\) is on no part"):
        require_on_domain(experiment_domain(cfg), [[0.7, 0.7, 0.0]], [40.0], "x.csv")
    # a [domain] with both cuts accepts them all; a point 5e-4 r.l.u. off (files print 4 decimals) is on its cut
    raw = cfg.model_dump()
    raw.pop("window")
    raw["domain"] = {"cuts": [{"origin": [0, 0, 0], "direction": [1, 1, 0], "h_min": 0.5, "h_max": 1.7, "e_min": 0.5,
                               "e_max": 30.0}, {"origin": [0, 0, 0], "direction": [1, 0, 0], "h_min": 0.5,
                                                "h_max": 1.5, "e_min": 0.5, "e_max": 30.0}]}
    cfg2 = validate_config(raw)
    H = require_on_domain(experiment_domain(cfg2), [[p["h"], p["k"], p["l"]] for p in pts] + [[1.2, 0.0005, 0.0]],
                          [p["E"] for p in pts] + [4.0], "x.csv")
    assert np.all(np.isfinite(H))
    recs = seed_records(PointSet(pts, "x.csv", "csv", []), "r", cfg2)
    assert [(r["h"], r["k"]) for r in recs] == [(p["h"], p["k"]) for p in pts]      # never moved


def test_recorded_points_are_a_domain():
    """[domain] points = data files: every recorded (h, k, l, E) of each triple-axis scan is a candidate (one
    part per scan, in path order), unmoved; the files' own points lie on it, others do not."""
    from tasai.api import read_scan
    files = [str(FORMATS / "HB1A_exp0718_scan0222.dat"), str(FORMATS / "scan0001.dat")]
    cfg = _cfg({"points": files})
    dom = experiment_domain(cfg)
    assert isinstance(dom, PathDomain) and [p.kind for p in dom.parts] == ["points", "points"]
    c = domain_candidates(dom, cfg)
    scans = [read_scan(f) for f in files]
    hkl = np.vstack([np.c_[s.column("h"), s.column("k"), s.column("l")] for s in scans])
    E = np.concatenate([s.column("E") for s in scans])
    uniq = np.unique(np.round(np.c_[hkl, E], 9), axis=0)
    assert len(c) == len(uniq)                                    # every recorded point once, nothing added
    assert {tuple(r) for r in np.round(np.c_[c.hkl, c.E], 9)} == {tuple(r) for r in uniq}
    H = require_on_domain(dom, hkl, E, "files")
    assert np.all(np.isfinite(H))
    # the (0 1 L) scan of HB-1A: its path coordinate is the arc length in 1/A along L (c* = 2 pi / c of the
    # config's one lattice, here c = 10 A; h and k wobble by 1e-3 r.l.u. in the file)
    part = dom.parts[[p.name.startswith("HB1A") for p in dom.parts].index(True)]
    l = part.hkl_pts[:, 2]
    np.testing.assert_allclose(np.ptp(part.s_pts), 2 * np.pi * np.ptp(l) / 10.0, rtol=2e-3)
    assert np.all(np.isnan(locate(dom, [[0.0, 1.5, 0.1], [0.0, 1.0, 0.1]], [0.0, 5.0])))    # not recorded
    # a glob pattern names the files it matches
    same = experiment_domain(_cfg({"points": [str(FORMATS / "HB1A_*.dat"), str(FORMATS / "scan0001.dat")]}))
    assert [p.name for p in same.parts] == [p.name for p in dom.parts]
    with pytest.raises(ConfigError, match=r"^domain\.points: .*the pattern matches no file"):
        experiment_domain(_cfg({"points": [str(FORMATS / "nothing*.dat")]}))
    with pytest.raises(ConfigError, match=r"^domain\.points: .*no such file"):
        experiment_domain(_cfg({"points": [str(FORMATS / "nothing-here.dat")]}))


def test_seeds_must_lie_on_the_domain():
    from tasai.run.controller import run_experiment
    # beyond the path's end, and in the jump between the (H,H,0) and (H,0,0) cuts (H = 2.67 .. 5.93 1/A)
    for seeds, bad in (("[[1.0, 5.0], [50.0, 5.0]]", r"seeds\[1\]: \(H, E\) = \(50, 5\)"),
                       ("[[4.0, 5.0]]", r"seeds\[0\]: \(H, E\) = \(4, 5\)")):
        cfg, _ = load_config(MULTICUT, ["run.budget=3", f"seeds={seeds}", "discovery.grid_points=0"])
        with pytest.raises(ConfigError, match=rf"^{bad} is on no part of the domain"):
            run_experiment(cfg)


def test_a_run_on_three_cuts(tmp_path):
    """The loop on examples/multicut.toml ((H,H,0), (H,0,0), a constant-Q scan): every point measured is a
    candidate of one of its cuts, the grid reaches all three, the physics phase runs, and the report draws it."""
    out = tmp_path / "run"
    env = {"OPENBLAS_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "tasai", "run", str(MULTICUT), "--out", str(out), "-q",
                        "--set", "run.budget=25", "--set", "discovery.max_points=15",
                        "--set", "discovery.grid_points=10"], capture_output=True, text=True, env={**os.environ, **env})
    assert r.returncode == 0, r.stderr
    cfg, _ = load_config(MULTICUT)
    dom = experiment_domain(cfg)
    ms = [json.loads(ln)["data"] for ln in (out / "log.jsonl").read_text().splitlines()
          if json.loads(ln).get("kind") == "measurement"]
    assert len(ms) == 25
    hkl = np.array([[m["h"], m["k"], m["l"]] for m in ms])
    _, part = dom.locate(hkl, [m["E"] for m in ms])
    assert np.all(part >= 0) and set(part.tolist()) == {0, 1, 2}
    assert "physics" in {m["provenance"]["phase"] for m in ms}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["leader"] == "M4"
    r = subprocess.run([sys.executable, "-m", "tasai", "report", str(out)], capture_output=True, text=True)
    assert r.returncode == 0 and (out / "map.png").is_file(), r.stderr


def test_a_scattering_plane_as_rows():
    """[[domain.planes]]: n_v rows along u in boustrophedon order; the path steps by the row spacing (1/A) from the
    end of one row to the start of the next; every (U, V, E) grid point is a candidate once."""
    plane = {"origin": [0.5, 0.5, 0], "u": [1, 1, 0], "v": [1, -1, 0], "u_min": 0.0, "u_max": 0.5, "v_min": 0.0,
             "v_max": 0.2, "n_u": 6, "n_v": 3, "e_min": 2.0, "e_max": 6.0, "n_e": 5}
    cfg = _cfg({"planes": [plane]})
    dom = experiment_domain(cfg)
    assert [p.name for p in dom.parts] == ["plane 1 row 1", "plane 1 row 2", "plane 1 row 3"]
    a_star = 2 * np.pi / 4.0
    row = 0.5 * np.sqrt(2) * a_star              # |u| * 0.5 in 1/A
    step = 0.1 * np.sqrt(2) * a_star             # the row spacing |v| * 0.1
    np.testing.assert_allclose([p.offset for p in dom.parts], [0, row + step, 2 * (row + step)], rtol=1e-12)
    # row 2 runs backwards: it starts where row 1 ends, shifted by v * 0.1
    s2, e2 = dom.parts[1].start_end()
    np.testing.assert_allclose(s2, [1.0 + 0.1, 1.0 - 0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(e2, [0.5 + 0.1, 0.5 - 0.1, 0.0], atol=1e-12)
    c = domain_candidates(dom, cfg)
    assert len(c) == 6 * 3 * 5
    np.testing.assert_allclose(locate(dom, c.hkl, c.E), c.H, atol=1e-12)
    with pytest.raises(ConfigError, match=r"^domain\.planes\[0\]: .*must be non-zero and not parallel"):
        _cfg({"planes": [{**plane, "v": [2, 2, 0]}]})


def test_preview_and_resolution_of_a_domain(tmp_path):
    pytest.importorskip("matplotlib")
    from tasai.commands.preview import build_map, plot
    cfg, _ = load_config(MULTICUT)
    p = build_map(cfg)
    assert p["window"]["H"] == "path coordinate (1/A)" and p["n_reachable"] > 0
    plot(p, str(tmp_path / "map.png"))
    assert (tmp_path / "map.png").stat().st_size > 0


def test_seeds_as_points():
    """seeds = [[h, k, l, E], ...]: measured where given when they lie on the candidate set (a domain's cut, or
    the [window] cut), refused naming seeds[i] otherwise - never projected."""
    from tasai.run.controller import run_experiment
    cfg, _ = load_config(MULTICUT, ["run.budget=2", "seeds=[[1.2, 0.0, 0.0, 6.0], [1.0, 0.5, 0.0, 7.5]]"])
    res = run_experiment(cfg)
    got = [(m.h, m.k, m.l, m.E, m.provenance.phase) for m in res.measurements]
    assert got == [(1.2, 0.0, 0.0, 6.0, "seed"), (1.0, 0.5, 0.0, 7.5, "seed")]
    cfg, _ = load_config(MULTICUT, ["run.budget=2", "seeds=[[1.2, 0.1, 0.0, 6.0]]"])
    with pytest.raises(ConfigError, match=r"^seeds\[0\]: \(h, k, l, E\) = \(1\.2, 0\.1, 0, 6\) is on no part of the "
                                          r"candidate set: \[domain\]"):
        run_experiment(cfg)
    cfg, _ = load_config(PILOT, ["run.budget=2", "seeds=[[1.0, 0.0, 0.0, 6.0]]"])
    with pytest.raises(ConfigError, match=r"^seeds\[0\]: \(h, k, l, E\) = \(1, 0, 0, 6\) is on no part of the "
                                          r"candidate set: \[window\] Q = \(0\.0, 0\.0, 0\.0\) \+ H\*\(1\.0, 1\.0, 0\.0\)"):
        run_experiment(cfg)


def test_the_issues_bt7_scan_is_refused_by_fit(tmp_path):
    """The real NIST BT7 constant-E scan along (1.7..2.3, 0, 0) against the pilot's (H, H, 0) window: `tasai fit`
    exits 2 with the line naming the file and its first point, and writes no folder (it used to be projected onto
    (H, H, 0) and called decisive)."""
    out = tmp_path / "fit"
    r = subprocess.run([sys.executable, "-m", "tasai", "fit", str(PILOT), "--data", str(FORMATS / "scan0004.bt7"),
                        "--out", str(out), "-q"], capture_output=True, text=True,
                       env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    assert r.returncode == 2, r.stderr
    assert ("scan0004.bt7: point 0: (h, k, l, E) = (1.69999, 0, -2.15367e-05, 4) is on no part of the candidate "
            "set (25 of 25 such points)") in r.stderr
    assert "Traceback" not in r.stderr and not out.exists()
