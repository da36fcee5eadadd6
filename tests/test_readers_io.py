"""Facility files through tasai's data paths: several files and folders at once (``load_data``), one
normalisation for all of them, raw counts and the normaliser kept on every point and in the measurement
records, NXtas written from facility files with the right intensity unit and NXmonitor mode/preset (and
read back with the normaliser), ``tasai fit --data`` and ``tasai run --seed-data`` on facility files, and
the one-line errors."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from tasai.data.datafile import load_data, measurement_record
from tasai.errors import UsageError

ROOT = Path(__file__).parent.parent
DATA = Path(__file__).parent / "data" / "formats"
NICOS = [DATA / "nicos_escan_time.dat", DATA / "nicos_qscan_mon.dat"]
PILOT = str(ROOT / "examples" / "pilot.toml")


def tasai(*args, check=True, cwd=None):
    r = subprocess.run([sys.executable, "-m", "tasai", *map(str, args)], capture_output=True, text=True, timeout=900,
                       cwd=cwd)
    if check:
        assert r.returncode == 0, r.stderr[-3000:]
    return r


def test_two_files_one_normalisation_raw_counts_kept():
    ps = load_data(NICOS)
    assert ps.format == "nicos" and len(ps) == 11 and ps.files == [str(f) for f in NICOS]
    # the E scan counted by time (t=0.5, mon = 500 per point), the Q scan to mon = 800: both record 'mon', so
    # both are normalised to it, the reference the Q scan's preset
    assert ps.norm.channel == "mon" and ps.norm.preset == 800 and ps.unit == "counts / 800 mon"
    p = ps.points[0]             # nicos_escan_time.dat line 106: "... ; 0.500  500  12"
    assert (p["counts"], p["monitor"], p["count_time"]) == (12, 500, 0.5)
    assert p["intensity"] == pytest.approx(12 * 800 / 500) and p["sigma"] == pytest.approx(np.sqrt(12) * 800 / 500)
    assert p["source"]["norm"] == {"mode": "monitor", "channel": "mon", "reference": 800.0, "unit": "counts / 800 mon",
                                   "value": 500.0, "exposure": 0.625}
    # the measurement record a fit or a run logs keeps the file, the line and the normaliser
    rec = measurement_record(p, 0, ps.source)
    assert rec["source"]["file"] == str(NICOS[0]) and rec["source"]["line"] == 106
    assert rec["source"]["norm"]["value"] == 500 and rec["counts"] == 12 and rec["instrument"] == "VTAS (nicos)"
    # (h, k, l, E) as recorded, never projected
    assert [(q["h"], q["k"], q["E"]) for q in ps.points[6:8]] == [(0.7, 0.7, 6.0), (0.75, 0.75, 6.0)]


def test_norm_override_and_time_normalisation():
    ps = load_data(NICOS, norm="time:1")
    assert ps.unit == "counts/s"
    q = ps.points[-1]            # nicos_qscan_mon.dat line 110: "... ; 0.800  800  580"
    assert q["intensity"] == pytest.approx(580 / 0.8) and q["count_time"] == 0.8


def test_folder_with_notes_and_alignment_and_refused(tmp_path):
    shutil.copy(DATA / "HB1A_exp0718_scan0222.dat", tmp_path / "a.dat")
    shutil.copy(DATA / "scan0001.dat", tmp_path / "b.dat")
    (tmp_path / "README.txt").write_text("beam time notes, no data\n")
    ps = load_data([tmp_path])
    assert len(ps) == 196 + 41 and ps.format == "spice" and len(ps.refused) == 1
    assert ps.norm.channel == "mcu" and any("refused 1 file" in n for n in ps.notes)


def test_facility_files_and_tables_do_not_mix(tmp_path):
    csv = tmp_path / "t.csv"
    csv.write_text("h,k,l,E,counts,count_time\n1,1,0,3,6,60\n")
    with pytest.raises(UsageError, match="cannot be read together"):
        load_data([NICOS[0], csv])


def test_the_sans_file_and_an_empty_folder_exit_2(tmp_path):
    r = tasai("fit", PILOT, "--data", DATA / "not-tas-grasp-sans.dat", check=False)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "not-tas-grasp-sans.dat: line 1: not a triple-axis format" in r.stderr and len(r.stderr.splitlines()) == 1
    (tmp_path / "empty").mkdir()
    r = tasai("data", tmp_path / "empty", check=False)
    assert r.returncode == 2 and "an empty folder" in r.stderr


# ---------------------------------------------------------------------------------------------- NXtas


def test_export_facility_files_as_nxtas_with_units_and_read_back(tmp_path):
    out = tmp_path / "flex.nxs"
    r = tasai("export", "--data", DATA / "scan0005", "--nexus", out)
    assert "9 points from 1 file (ill); intensity in counts / 1e+07 M1" in r.stdout
    with h5py.File(out, "r") as f:
        e = f["entry"]
        assert e["data/intensity"].attrs["units"] == "counts / 1e+07 M1"
        assert e["control/mode"][()] == b"monitor" and e["control/preset"][()] == 1e7
        assert list(e["instrument/detector/data"][:3]) == [238, 341, 276]      # raw counts (lines 41-43)
        assert list(e["control/count_time"][:2]) == [2948.94, 1481.93]
        assert e["sample/unit_cell"][()].tolist() == [5.7293, 5.7293, 9.6177, 90.0, 90.0, 120.0]
        assert e["instrument/fixed_energy"].attrs["fixed"] == "ef"
        assert e["instrument/fixed_energy"][()] == pytest.approx(2.072124 * 1.54985 ** 2, rel=1e-6)
    from tasai.data.datafile import load_points
    ps = load_points(out)
    assert ps.unit == "counts / 1e+07 M1" and ps.points[0]["source"]["norm"]["value"] == 1e7
    assert [p["counts"] for p in ps.points[:3]] == [238, 341, 276]
    from nexusformat.nexus.validate import validate_application
    res = validate_application(str(out), application="NXtas")
    assert res is not None and res[1] == 0, res


def test_nxtas_of_a_tasai_run_says_counts_per_counts_per_unit(tmp_path):
    """tasai's instruments report counts / (counts_per_unit * t): the unit says so, monitor requests or not."""
    from tasai.data.nexus import write_nxtas
    pts = [{"h": 0.5, "k": 0.5, "l": 0.0, "E": 5.0, "counts": 300.0, "count_time": 2.0, "monitor": 2000.0,
            "intensity": 1.5, "sigma": 0.1, "request_id": f"r-{i}", "seq": i, "run_id": "r",
            "provenance": {"phase": "grid", "policy": "grid"}} for i in range(3)]
    for cpu, unit in ((1.0, "counts/s"), (100.0, "counts / 0.01 s")):
        path = write_nxtas(tmp_path / f"r{cpu:g}.nxs", {"run": {"name": "r"},
                                                         "instrument": {"noise": {"counts_per_unit": cpu}}}, pts)
        with h5py.File(path, "r") as f:
            assert f["entry/data/intensity"].attrs["units"] == unit
            assert f["entry/control/mode"][()] == b"monitor" and f["entry/control/preset"][()] == 2000.0


# ---------------------------------------------------------------------------------------------- fit and run


def test_fit_two_facility_files(tmp_path):
    out = tmp_path / "fit"
    r = tasai("fit", PILOT, "--data", *NICOS, "--out", out, "--no-report")
    assert "2 files (nicos): 11 points (nicos); intensity in counts / 800 mon" in r.stderr + r.stdout
    assert "intensities in counts / 800 mon" in r.stdout
    assert "background=" in r.stdout and "counts / 800 mon" in r.stdout.split("background=")[1].splitlines()[0]
    s = json.loads((out / "summary.json").read_text())
    assert s["data"]["unit"] == "counts / 800 mon" and s["data"]["files"] == [str(f.resolve()) for f in NICOS]
    recs = [json.loads(ln)["data"] for ln in (out / "log.jsonl").read_text().splitlines()
            if json.loads(ln)["kind"] == "measurement"]
    assert len(recs) == 11 and recs[0]["source"]["norm"]["value"] == 500 and recs[0]["counts"] == 12
    assert recs[0]["exposure"] == pytest.approx(500 / 800)        # what the Poisson likelihood multiplies by


def test_seed_data_from_facility_files_on_the_runs_scale(tmp_path):
    out = tmp_path / "run"
    r = tasai("run", PILOT, "--out", out, "-q", "--seed-data", *NICOS, "--set", "run.budget=16",
              "--set", "discovery.grid_points=4", "--set", "discovery.max_points=8", "--set", "window.n_h=21",
              "--set", "window.n_e=20", check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    recs = [json.loads(ln)["data"] for ln in (out / "log.jsonl").read_text().splitlines()
            if json.loads(ln)["kind"] == "measurement"]
    seed = recs[:11]
    assert all(m["provenance"]["phase"] == "seed" and m["provenance"]["policy"] == "imported" for m in seed)
    # counts per count time (the pilot's counts_per_unit is 1): the same scale as the run's own points
    assert seed[0]["intensity"] == pytest.approx(12 / 0.5) and seed[0]["source"]["norm"]["unit"] == "counts/s"
    assert seed[-1]["counts"] == 580 and seed[-1]["source"]["line"] == 110
    assert seed[0]["exposure"] == pytest.approx(0.5) and seed[-1]["exposure"] == pytest.approx(0.8)


def test_a_config_that_differs_from_the_files_is_said():
    """Reading needs no config; a fit's config may override the files' instrument - and the fit says so."""
    from tasai.config import load_config
    from tasai.data.datafile import config_overrides
    cfg, _ = load_config(PILOT, [])
    assert config_overrides(load_data(NICOS), cfg) == []          # the peer was built from this very instrument
    notes = config_overrides(load_data([DATA / "scan0005"]), cfg)
    assert notes[0] == ("the config's lattice [4.0, 4.0, 10.0, 90.0, 90.0, 90.0] overrides the lattice "
                        "[5.7293, 5.7293, 9.6177, 90.0, 90.0, 120.0] of 1 file")
    assert "fixed Ef = 14.7 meV overrides" in notes[1] and "Ef = 4.97731 meV" in notes[1]


def test_a_text_file_that_is_not_a_table_is_an_unknown_format(tmp_path):
    """Prose with commas (a README) is not shown as a table whose 'columns' are its words."""
    f = tmp_path / "notes.md"
    f.write_text("# Beam time notes\n\nFrom the HB-3 run, MnTe, 5 K.\n")
    r = tasai("data", f, check=False)
    assert r.returncode == 2 and "line 1: not a triple-axis format" in r.stderr and "no column for" not in r.stderr
