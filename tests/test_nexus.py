"""NeXus NXtas out (run.nxs in every run folder, `tasai export --nexus`) and data in (`tasai fit --data`,
`tasai run --seed-data`): validated with nexusformat, read back with nexusformat and scippnexus, killed with
kill -9 mid-run, fitted back to the run's own answer."""
from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from killing import kill_when

from tasai.cli import main
from tasai.data.runlog import read_records

ROOT = Path(__file__).parent.parent
PILOT = str(ROOT / "examples" / "pilot.toml")
SHORT = ["--set", "run.budget=40", "--set", "discovery.grid_points=10", "--set", "discovery.max_points=20",
         "--set", "window.n_h=31", "--set", "window.n_e=30"]


def _env():
    return dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")


def _tasai(*args, check=True):
    r = subprocess.run([sys.executable, "-m", "tasai", *args], env=_env(), capture_output=True, text=True,
                       timeout=600)
    if check:
        assert r.returncode == 0, r.stderr[-3000:]
    return r


def _measurements(folder: Path):
    return [r["data"] for r in read_records(folder) if r["kind"] == "measurement"]


def validate(path) -> tuple[int, int, str]:
    """nexusformat's NXtas validation: (warnings, errors, the validator's messages)."""
    from nexusformat.nexus.validate import validate_application
    lg = logging.getLogger("NXValidate")
    lines: list[str] = []

    class Grab(logging.Handler):
        def emit(self, rec):
            lines.append(rec.getMessage())
    h = Grab()
    old = lg.handlers[:]
    lg.handlers = [h]
    try:
        res = validate_application(str(path), application="NXtas")
    finally:
        lg.handlers = old
    assert res is not None, "\n".join(lines)
    return res[0], res[1], "\n".join(lines)


@pytest.fixture(scope="module")
def pilot(tmp_path_factory):
    """The built-in pilot, shortened (40 points, two phases of discovery then physics), in a run folder."""
    out = tmp_path_factory.mktemp("nx") / "pilot"
    _tasai("run", PILOT, "--out", str(out), "-q", *SHORT)
    return out


# ------------------------------------------------------------------------------------------ NXtas out


def test_pilot_run_nxs_validates_as_nxtas(pilot):
    nxs = pilot / "run.nxs"
    assert nxs.is_file()
    warnings, errors, msg = validate(nxs)
    assert (warnings, errors) == (0, 0), msg
    with h5py.File(nxs, "r") as f:
        assert f["entry/definition"][()] == b"NXtas"
        assert f["entry/tasai/status"][()] == b"complete"
        assert "end_time" in f["entry"]
        # the NXdata items are links to the datasets NXtas names, with their target
        for name, src in (("ei", "instrument/monochromator/ei"), ("ef", "instrument/analyser/ef"),
                          ("en", "sample/en"), ("qh", "sample/qh"), ("qk", "sample/qk"), ("ql", "sample/ql"),
                          ("data", "instrument/detector/data")):
            assert f[f"entry/data/{name}"] == f[f"entry/{src}"]
            assert f[f"entry/{src}"].attrs["target"] == f"/entry/{src}"


def test_a_broken_file_is_caught(pilot, tmp_path):
    bad = tmp_path / "broken.nxs"
    shutil.copy(pilot / "run.nxs", bad)
    with h5py.File(bad, "r+") as f:
        del f["entry/sample/qh"]            # a required NXsample field
        del f["entry/data/ef"]              # a required NXdata link
        del f["entry/instrument/source/probe"]
    warnings, errors, msg = validate(bad)
    assert errors == 3, msg
    assert "/entry/sample/qh" in msg and "/entry/data/ef" in msg and "probe" in msg


def test_read_back_equals_the_log(pilot):
    from nexusformat.nexus import nxload
    ms = _measurements(pilot)
    summary = json.loads((pilot / "summary.json").read_text())
    root = nxload(str(pilot / "run.nxs"))
    e = root["entry"]
    for key, name in (("h", "qh"), ("k", "qk"), ("l", "ql"), ("E", "en")):
        np.testing.assert_array_equal(e["sample"][name].nxvalue, [m[key] for m in ms])
        np.testing.assert_array_equal(e["data"][name].nxvalue, [m[key] for m in ms])
    np.testing.assert_array_equal(e["data/data"].nxvalue, [m["counts"] for m in ms])
    np.testing.assert_array_equal(e["data/intensity"].nxvalue, [m["intensity"] for m in ms])
    np.testing.assert_array_equal(e["data/intensity_errors"].nxvalue, [m["sigma"] for m in ms])
    np.testing.assert_array_equal(e["control/count_time"].nxvalue, [m["count_time"] for m in ms])
    np.testing.assert_allclose(e["instrument/monochromator/ei"].nxvalue, 14.7 + np.array([m["E"] for m in ms]))
    np.testing.assert_allclose(e["instrument/analyser/ef"].nxvalue, 14.7)
    for motor, path in (("a1", "instrument/monochromator/rotation_angle"), ("a2", "sample/polar_angle"),
                        ("a3", "sample/rotation_angle"), ("a4", "instrument/analyser/polar_angle"),
                        ("a5", "instrument/analyser/rotation_angle"), ("a6", "instrument/detector/polar_angle")):
        np.testing.assert_array_equal(e[path].nxvalue, [m["angles"][motor] for m in ms])
        np.testing.assert_array_equal(e[f"instrument/{motor}/value"].nxvalue, [m["angles"][motor] for m in ms])
    proc = e["tasai"]
    assert list(proc["phase"].nxvalue) == [m["provenance"]["phase"] for m in ms]
    assert list(proc["policy"].nxvalue) == [m["provenance"]["policy"] for m in ms]
    assert list(proc["batch"].nxvalue) == [m["provenance"]["batch"] for m in ms]
    assert list(proc["request_id"].nxvalue) == [m["request_id"] for m in ms]
    assert json.loads(proc["summary/data"].nxvalue) == summary
    cfg = json.loads(proc["config/data"].nxvalue)
    assert "truth" not in cfg["instrument"] and proc["config/truth_withheld"].nxvalue
    assert "truth" in json.loads((pilot / "config.json").read_text())["instrument"]  # kept in the run folder
    np.testing.assert_allclose(e["sample/unit_cell"].nxvalue, [4, 4, 10, 90, 90, 90])
    assert e["instrument/collimator_2/divergence_x"].nxvalue == 40.0
    assert e["instrument/monochromator/d_spacing"].nxvalue == 3.355
    assert e["control/mode"].nxvalue == "timer"


def test_read_back_with_scippnexus(pilot):
    snx = pytest.importorskip("scippnexus", reason="scippnexus is not installed (optional read-back check)")
    ms = _measurements(pilot)
    with snx.File(pilot / "run.nxs") as f:
        sample = f["entry/sample"][()]              # the whole group, as scippnexus interprets NXsample
        intensity = f["entry/data/intensity"][()]
        # (the counts do not load through scippnexus: it attaches data_errors / errors as variances, which
        # scipp cannot hold for the NX_INT counts NXtas asks for; h5py and nexusformat read them above)
    np.testing.assert_allclose(np.asarray(sample["orientation_matrix"].values).reshape(3, 3) @ [1, 1, 0],
                               [0.25, 0.25, 0], atol=1e-12)   # orient1 = (1,0,0) along x, 1/a = 0.25
    np.testing.assert_array_equal(sample["qh"].values, [m["h"] for m in ms])
    np.testing.assert_array_equal(sample["en"].values, [m["E"] for m in ms])
    assert str(sample["en"].unit) == "meV"
    np.testing.assert_array_equal(intensity.values, [m["intensity"] for m in ms])


def test_export_writes_the_same_file_content(pilot, tmp_path, capsys):
    out = tmp_path / "exported.nxs"
    assert main(["export", str(pilot), "--nexus", str(out)]) == 0
    assert "40 points, complete" in capsys.readouterr().out
    assert validate(out)[:2] == (0, 0)
    with h5py.File(out, "r") as a, h5py.File(pilot / "run.nxs", "r") as b:
        names: list[str] = []
        b.visit(names.append)
        for n in names:
            if isinstance(b[n], h5py.Dataset) and n not in ("entry/end_time", "entry/tasai/date"):
                x, y = a[n][()], b[n][()]
                if isinstance(x, np.ndarray) and x.dtype.kind == "f":
                    assert np.array_equal(x, y, equal_nan=True), n
                else:
                    assert (x.tolist() if isinstance(x, np.ndarray) else x) == \
                        (y.tolist() if isinstance(y, np.ndarray) else y), n
    assert main(["export", str(pilot)]) == 2      # no format chosen
    assert main(["export", str(tmp_path), "--nexus"]) == 2   # not a run folder


def _check_partial(folder: Path, what: str) -> int:
    """After a kill: run.nxs opens, validates, and holds a prefix of the log's points (at most the one being
    written is missing).  Returns its number of points."""
    ms = _measurements(folder)
    with h5py.File(folder / "run.nxs", "r") as f:
        n = f["entry/sample/qh"].shape[0]
        assert f["entry/tasai/status"][()] == b"running", what
        assert n in (len(ms), len(ms) - 1), (what, n, len(ms))
        np.testing.assert_array_equal(f["entry/sample/en"][()], [m["E"] for m in ms[:n]])
        np.testing.assert_array_equal(f["entry/data/intensity"][()], [m["intensity"] for m in ms[:n]])
        assert [x.decode() for x in f["entry/tasai/request_id"][()]] == [m["request_id"] for m in ms[:n]]
    assert validate(folder / "run.nxs")[:2] == (0, 0), what
    return n


def test_kill_9_leaves_a_readable_file_and_resume_completes_it(pilot, tmp_path):
    """kill -9 the moment the log has a new measurement - i.e. while run.nxs is being rewritten for it - twice
    (the run, then its resume), and look at the file each time; the final file equals the uninterrupted run's."""
    out = tmp_path / "run"
    args = [sys.executable, "-m", "tasai", "run", PILOT, "--out", str(out), "-q", *SHORT]
    ready = lambda n: lambda: (out / "log.jsonl").exists() and len(_measurements(out)) >= n  # noqa: E731
    kill_when(args, _env(), ready(6), "measurement 6", poll=0.002)
    _check_partial(out, "killed run")
    kill_when([sys.executable, "-m", "tasai", "resume", str(out), "-q"], _env(), ready(23), "measurement 23",
              poll=0.002)
    _check_partial(out, "killed resume")
    _tasai("resume", str(out), "-q")
    assert not list(out.glob(".run.nxs.*"))          # no temporary file left behind
    with h5py.File(out / "run.nxs", "r") as a, h5py.File(pilot / "run.nxs", "r") as b:
        assert a["entry/tasai/status"][()] == b"complete"
        for name in ("sample/qh", "sample/en", "data/data", "data/intensity", "tasai/request_id", "tasai/phase"):
            np.testing.assert_array_equal(a[f"entry/{name}"][()], b[f"entry/{name}"][()], err_msg=name)
    assert validate(out / "run.nxs")[:2] == (0, 0)


def test_run_nxs_is_readable_by_another_process_while_the_run_goes_on(tmp_path):
    """An HDF5 file held open for writing is locked against readers; run.nxs is replaced by rename instead,
    so a viewer or validator can open it at any moment of a run."""
    out = tmp_path / "live"
    p = subprocess.Popen([sys.executable, "-m", "tasai", "run", PILOT, "--out", str(out), "-q", *SHORT], env=_env(),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        seen = set()
        while p.poll() is None and len(seen) < 3:
            n_log = len(_measurements(out)) if (out / "log.jsonl").exists() else 0
            if n_log >= 5 and (out / "run.nxs").exists():
                with h5py.File(out / "run.nxs", "r") as f:     # would raise "unable to lock file" if held open
                    if f["entry/tasai/status"][()] == b"running":
                        seen.add(f["entry/sample/qh"].shape[0])
        assert len(seen) >= 2, f"read the live file at {sorted(seen)} points only: " + \
            (p.stderr.read().decode()[-2000:] if p.poll() is not None else "")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stderr.close()


# ------------------------------------------------------------------------------------------ data in


def _summary_close(a: dict, b: dict, rel: float = 1e-4):
    assert a["leader"] == b["leader"]
    for name, m in b["models"].items():
        for p, v in m["params"].items():
            if v["free"]:
                got = a["models"][name]["params"][p]["value"]
                assert abs(got - v["value"]) <= rel * max(abs(v["value"]), 1e-3) + 0.1 * v["stderr"], (name, p)
        assert a["models"][name]["aic"] == pytest.approx(m["aic"], rel=1e-4, abs=1e-3)
        assert a["models"][name]["posterior"] == pytest.approx(m["posterior"], abs=1e-6)


def test_round_trip_export_fit_gives_the_runs_summary(pilot, tmp_path):
    exported = tmp_path / "pilot.nxs"
    assert main(["export", str(pilot), "--nexus", str(exported)]) == 0
    out = tmp_path / "fit"
    r = _tasai("fit", PILOT, "--data", str(exported), "--out", str(out), *SHORT)
    run_summary = json.loads((pilot / "summary.json").read_text())
    fit_summary = json.loads((out / "summary.json").read_text())
    _summary_close(fit_summary, run_summary)
    assert fit_summary["frozen"] == run_summary["frozen"]
    assert fit_summary["n_measurements"] == 40
    assert f"leader: {run_summary['leader']}" in r.stdout and "AIC=" in r.stdout and "±" in r.stdout
    for f in ("map.png", "posterior.png", "report.md", "log.jsonl", "config.json"):
        assert (out / f).is_file(), f
    assert "| M4 |" in (out / "report.md").read_text()


def test_fit_a_hand_made_csv(pilot, tmp_path):
    """A table written by hand: counts and count times only (no phases, no sigma: Poisson errors, the
    background fitted): the same leader, parameters within a few standard errors of the run's."""
    ms = _measurements(pilot)
    csv = tmp_path / "measured.csv"
    lines = ["# measured on a thermal TAS, (H, H, 0) cut", "H_ignored,h,k,l,E (meV),counts,time (s)"]
    lines += [f"0,{m['h']:.6f},{m['k']:.6f},{m['l']:.6f},{m['E']:.5f},{int(m['counts'])},{m['count_time']:g}"
              for m in ms]
    csv.write_text("\n".join(lines) + "\n")
    out = tmp_path / "fit"
    assert main(["fit", PILOT, "--data", str(csv), "--out", str(out), "-q", "--no-report", *SHORT]) == 0
    s = json.loads((out / "summary.json").read_text())
    ref = json.loads((pilot / "summary.json").read_text())
    assert s["leader"] == ref["leader"] == "M4" and s["decisive"]
    assert s["frozen"] == {} and s["models"]["M4"]["params"]["background"]["free"]
    for p in ("J1", "J2", "D"):
        v, r = s["models"]["M4"]["params"][p], ref["models"]["M4"]["params"][p]
        assert abs(v["value"] - r["value"]) < 4 * max(v["stderr"], r["stderr"]), p
    rec = _measurements(out)
    assert len(rec) == len(ms) and {m["provenance"]["policy"] for m in rec} == {"imported"}
    # a TSV with intensity, sigma and monitor reads too (intensity as given)
    tsv = tmp_path / "measured.tsv"
    tsv.write_text("h\tk\tl\tenergy\tintensity\tsigma\tmonitor\n" + "".join(
        f"{m['h']}\t{m['k']}\t{m['l']}\t{m['E']}\t{m['intensity']}\t{m['sigma']}\t{60000}\n" for m in ms))
    from tasai.data.datafile import load_points
    ps = load_points(tsv)
    assert ps.format == "tsv" and [p["intensity"] for p in ps.points] == [m["intensity"] for m in ms]


BAD_TABLES = [
    ("h,k,l,counts,count_time\n1,1,0,3,60\n", "no column for E"),
    ("h,k,l,E,count_time\n1,1,0,3,60\n", "no counts or intensity column"),
    ("h,k,l,E,counts\n1,1,0,3,60\n", "no count time or monitor column"),
    ("h,k,l,E,intensity,count_time\n1,1,0,3,6,60\n", "needs a sigma column"),
    ("h,k,l,E,counts,count_time\n1,1,0,3,6,60\n1,1,0,abc,6,60\n", "row 2 (line 3): field 'E': 'abc' is not a number"),
    ("h,k,l,E,counts,count_time\n1,1,0,3,6,60\n1,1,0,3,6\n", "row 2 (line 3): 5 fields, the header has 6"),
    ("h,k,l,E,intensity,sigma,t\n1,1,0,3,6,-1,60\n", "row 1 (line 2): field 'sigma': -1.0 must be > 0"),
    ("h,k,l,E,counts,count_time\n1,1,0,3,-6,60\n", "field 'counts': -6.0 must be >= 0"),
    ("h,k,l,E,counts,count_time\n1,1,0,3,6,0\n", "field 'count_time': 0.0 must be > 0 s"),
    ("h,k,l,E,counts,count_time\n1,1,0,nan,6,60\n", "'nan' is not a finite number"),
    ("h,k,l,E,counts,count_time,phase\n1,1,0,3,6,60,warmup\n", "'warmup' is not a phase"),
    ("1,1,0,3,6,60\n", "the first row must be a header"),
    ("# only a comment\n", "empty table"),
    ("h,k,l,E,counts,count_time\n", "no data points"),
]


@pytest.mark.parametrize("text,expect", BAD_TABLES)
def test_bad_tables_exit_2_naming_row_or_field(tmp_path, capsys, text, expect):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    assert main(["fit", PILOT, "--data", str(path), "--out", str(tmp_path / "f"), "-q"]) == 2
    err = capsys.readouterr().err
    assert expect in err and str(path) in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "f").exists()


def test_bad_nxtas_files_exit_2_naming_the_field(pilot, tmp_path, capsys):
    cases = []
    p = tmp_path / "noqh.nxs"
    shutil.copy(pilot / "run.nxs", p)
    with h5py.File(p, "r+") as f:
        del f["entry/sample/qh"]
    cases.append((p, "/entry/sample/qh: missing"))
    p = tmp_path / "short.nxs"
    shutil.copy(pilot / "run.nxs", p)
    with h5py.File(p, "r+") as f:
        en = f["entry/sample/en"][()]
        del f["entry/sample/en"]
        f["entry/sample/en"] = en[:-1]
    cases.append((p, "/entry/sample/en has 39 points but /entry/instrument/detector/data has 40"))
    p = tmp_path / "nan.nxs"
    shutil.copy(pilot / "run.nxs", p)
    with h5py.File(p, "r+") as f:
        f["entry/sample/qk"][3] = np.nan
    cases.append((p, "/entry/sample/qk[3]: nan is not a finite number"))
    p = tmp_path / "noentry.nxs"
    with h5py.File(p, "w") as f:
        f["x"] = 1
    cases.append((p, "no NXentry group"))
    p = tmp_path / "garbage.nxs"
    p.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 64)
    cases.append((p, "cannot open as HDF5"))
    p = tmp_path / "binary.dat"
    p.write_bytes(bytes(range(256)))
    cases.append((p, "neither an HDF5 (NXtas) file nor a UTF-8 text table"))
    cases.append((tmp_path / "missing.nxs", "no such file"))
    for path, expect in cases:
        assert main(["fit", PILOT, "--data", str(path), "--out", str(tmp_path / "f"), "-q"]) == 2, path
        err = capsys.readouterr().err
        assert expect in err and "Traceback" not in err, (path, err)


# ------------------------------------------------------------------------------------------ seed data


def _seed_csv(pilot: Path, path: Path, n: int = 12) -> list[dict]:
    ms = _measurements(pilot)[:n]
    path.write_text("h,k,l,E,counts,count_time\n" + "".join(
        f"{m['h']},{m['k']},{m['l']},{m['E']},{int(m['counts'])},{m['count_time']}\n" for m in ms))
    return ms


def test_seed_data_run_is_imported_never_measured_and_resumes_exactly(pilot, tmp_path):
    csv = tmp_path / "seed.csv"
    seed = _seed_csv(pilot, csv)
    ref = tmp_path / "ref"
    _tasai("run", PILOT, "--out", str(ref), "-q", "--seed-data", str(csv), *SHORT)
    recs = read_records(ref)
    ms = [r["data"] for r in recs if r["kind"] == "measurement"]
    requested = {r["data"]["id"] for r in recs if r["kind"] == "request"}
    assert len(ms) == 40 and len(requested) == 40 - len(seed)
    for i, (m, s) in enumerate(zip(ms[:len(seed)], seed)):
        assert m["provenance"]["phase"] == "seed" and m["provenance"]["policy"] == "imported", i
        assert m["request_id"] not in requested and (m["h"], m["E"], m["counts"]) == (s["h"], s["E"], s["counts"])
    assert all(m["provenance"]["policy"] != "imported" for m in ms[len(seed):])
    assert len({m["request_id"] for m in ms}) == 40
    summary = json.loads((ref / "summary.json").read_text())
    assert summary["phase_counts"]["seed"] == len(seed)
    assert summary["time"]["science_s"] == pytest.approx(sum(m["count_time"] for m in ms[len(seed):]))
    with h5py.File(ref / "run.nxs", "r") as f:
        assert [x.decode() for x in f["entry/tasai/policy"][:len(seed)]] == ["imported"] * len(seed)
        assert np.all(np.isnan(f["entry/instrument/analyser/polar_angle"][:len(seed)]))
    assert validate(ref / "run.nxs")[:2] == (0, 0)
    # kill -9 mid-run, resume: the imported points are neither logged twice nor measured; same run
    out = tmp_path / "run"
    kill_when([sys.executable, "-m", "tasai", "run", PILOT, "--out", str(out), "-q", "--seed-data", str(csv), *SHORT],
              _env(), lambda: (out / "log.jsonl").exists() and len(_measurements(out)) >= 20, "measurement 20",
              poll=0.01)
    _tasai("resume", str(out), "-q")
    got = _measurements(out)
    assert [m["request_id"] for m in got] == [m["request_id"] for m in ms]
    assert [(m["h"], m["E"], m["counts"]) for m in got] == [(m["h"], m["E"], m["counts"]) for m in ms]
    assert json.loads((out / "summary.json").read_text())["models"] == summary["models"]


def test_seed_data_errors_exit_2(pilot, tmp_path):
    csv = tmp_path / "seed.csv"
    _seed_csv(pilot, csv, n=12)
    r = _tasai("run", PILOT, "--out", str(tmp_path / "a"), "-q", "--seed-data", str(csv), "--set", "run.budget=12",
               check=False)
    assert r.returncode == 2 and "run.budget (12)" in r.stderr and not (tmp_path / "a").exists()
    off = tmp_path / "off.csv"
    off.write_text("h,k,l,E,counts,count_time\n0.8,0.8,0,5,10,60\n0.8,0.7,0,5,10,60\n")
    r = _tasai("run", PILOT, "--out", str(tmp_path / "b"), "-q", "--seed-data", str(off), check=False)
    assert r.returncode == 2 and "point 1: (h, k, l, E) = (0.8, 0.7, 0, 5) is on no part of the candidate set" in r.stderr
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
def test_full_pilot_validates_and_round_trips(tmp_path):
    """The built-in pilot as shipped (90 points): run.nxs validates with zero errors, and fitting the exported
    file gives the run's summary back."""
    run = tmp_path / "pilot"
    _tasai("run", PILOT, "--out", str(run), "-q")
    warnings, errors, msg = validate(run / "run.nxs")
    assert (warnings, errors) == (0, 0), msg
    exported = tmp_path / "pilot.nxs"
    _tasai("export", str(run), "--nexus", str(exported))
    _tasai("fit", PILOT, "--data", str(exported), "--out", str(tmp_path / "fit"), "-q")
    _summary_close(json.loads((tmp_path / "fit" / "summary.json").read_text()),
                   json.loads((run / "summary.json").read_text()))


def test_an_nxtas_file_without_tasai_extras_reads_from_counts_and_monitor(pilot, tmp_path):
    """A file as another NeXus writer would leave it (no tasai intensity, no NXprocess): the intensity is the
    counts over the count time, sigma the detector errors over it; in monitor mode, over the monitor."""
    from tasai.data.datafile import load_points
    ms = _measurements(pilot)
    p = tmp_path / "foreign.nxs"
    shutil.copy(pilot / "run.nxs", p)
    with h5py.File(p, "r+") as f:
        for name in ("data/intensity", "data/intensity_errors", "tasai"):
            del f[f"entry/{name}"]
    ps = load_points(p)
    np.testing.assert_allclose([q["intensity"] for q in ps.points], [m["intensity"] for m in ms], rtol=1e-12)
    np.testing.assert_allclose([q["sigma"] for q in ps.points], [m["sigma"] for m in ms], rtol=1e-12)
    assert {q["provenance"]["policy"] for q in ps.points} == {"imported"}
    assert ps.points[5]["angles"] == ms[5]["angles"]
    with h5py.File(p, "r+") as f:
        mon = f["entry/control"]
        del mon["mode"], mon["data"], mon["count_time"]
        mon["mode"] = "monitor"
        mon["data"] = np.full(len(ms), 2.0e4)
        del f["entry/instrument/detector/data_errors"], f["entry/data/errors"]
    ps = load_points(p)
    np.testing.assert_allclose([q["intensity"] for q in ps.points], [m["counts"] / 2e4 for m in ms])
    np.testing.assert_allclose([q["sigma"] for q in ps.points], [max(m["counts"], 1) ** 0.5 / 2e4 for m in ms])
    assert all(q["monitor"] == 2e4 for q in ps.points)


def test_a_nexus_write_failure_never_stops_the_run(tmp_path, capsys):
    """run.nxs cannot be written (here: a folder is in the way): one warning on stderr and in the log, the run
    log goes on, and `tasai export` writes the file later."""
    from tasai.data.nexus import NexusObserver
    from tasai.data.runlog import RunLog
    log = RunLog.create(tmp_path / "run", {"run": {"name": "r"}, "instrument": {}})
    (log.folder / "run.nxs").mkdir()
    obs = NexusObserver(log)
    log.observe(obs)
    m = {"request_id": "r-00000", "seq": 0, "run_id": "r", "h": 0.5, "k": 0.5, "l": 0.0, "E": 5.0, "counts": 10.0,
         "count_time": 60.0, "monitor": None, "intensity": 10 / 60, "sigma": 0.05, "move_time": 1.0,
         "started_at": 0.0, "finished_at": 61.0, "angles": None, "instrument": "x",
         "provenance": {"phase": "grid", "policy": "p"}}
    log.append("measurement", m)
    log.append("measurement", {**m, "request_id": "r-00001", "seq": 1})
    log.close()
    err = capsys.readouterr().err
    assert err.count("NeXus file not written") == 1 and "tasai export" in err
    recs = read_records(log.folder)
    assert [r["kind"] for r in recs].count("measurement") == 2
    warn = [r["data"] for r in recs if r["kind"] == "event"]
    assert len(warn) == 1 and warn[0]["data"]["event"] == "nexus_write_failed"
    (log.folder / "run.nxs").rmdir()
    assert main(["export", str(log.folder), "--nexus"]) == 0
    with h5py.File(log.folder / "run.nxs", "r") as f:
        assert f["entry/sample/qh"].shape == (2,) and f["entry/tasai/status"][()] == b"running"
