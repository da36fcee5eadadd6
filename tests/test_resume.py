"""Kill -9 a run mid-way (and between phases), resume it, and get exactly the uninterrupted run."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from killing import kill_when

from tasai.data.runlog import read_records

ROOT = Path(__file__).parent.parent
SHORT = ["--set", "run.budget=40", "--set", "discovery.grid_points=10", "--set", "discovery.max_points=20",
         "--set", "window.n_h=31", "--set", "window.n_e=30"]


def _env():
    return dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")


def _run(out: Path):
    r = subprocess.run([sys.executable, "-m", "tasai", "run", "--out", str(out), "-q", *SHORT], env=_env(),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]


def _measurements(folder: Path):
    return [r["data"] for r in read_records(folder) if r["kind"] == "measurement"]


def _kill_after(out: Path, n: int):
    kill_when([sys.executable, "-m", "tasai", "run", "--out", str(out), "-q", *SHORT], _env(),
              lambda: (out / "log.jsonl").exists() and len(_measurements(out)) >= n, f"measurement {n}",
              poll=0.02)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    _run(out)
    return out


@pytest.mark.parametrize("kill_at", [pytest.param(7, marks=pytest.mark.slow), 23])  # inside the grid (slow: ~50 s); inside the physics phase
def test_kill_and_resume_equals_uninterrupted(reference, tmp_path, kill_at):
    out = tmp_path / "run"
    _kill_after(out, kill_at)
    n_before = len(_measurements(out))
    assert 0 < n_before < 40
    r = subprocess.run([sys.executable, "-m", "tasai", "resume", str(out), "-q"], env=_env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    got, want = _measurements(out), _measurements(reference)
    assert [m["request_id"] for m in got] == [m["request_id"] for m in want]
    assert got == want  # same points, counts, clock: nothing lost or repeated
    ids = [m["request_id"] for m in got]
    assert len(ids) == len(set(ids))
    s1 = json.loads((out / "summary.json").read_text())
    s2 = json.loads((reference / "summary.json").read_text())
    assert s1["phases"] == s2["phases"] and s1["n_measurements"] == 40
    assert any(r["kind"] == "event" and r["data"]["type"] == "run_resumed" for r in read_records(out))


def test_resume_of_finished_run_measures_nothing(reference, tmp_path):
    import shutil
    out = tmp_path / "copy"
    shutil.copytree(reference, out)
    before = _measurements(out)
    r = subprocess.run([sys.executable, "-m", "tasai", "resume", str(out), "-q"], env=_env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _measurements(out) == before


def test_audited_run_with_refit_menu_resumes_exactly(tmp_path):
    """An audited run whose menu re-scores rows by refitting the leader (bilayer, max_disagreement, free
    parameters): killed inside its second audited batch and resumed, its measurements, menus and decisions
    equal the uninterrupted run's."""
    cfg = str(ROOT / "examples" / "bilayer.toml")
    sets = ["--set", "run.budget=18", "--set", "audit.auditor=max_disagreement", "--set", "audit.menu.refit_rows=16"]

    def cmd(out):
        return [sys.executable, "-m", "tasai", "run", cfg, "--out", str(out), "-q", *sets]
    ref = tmp_path / "ref"
    r = subprocess.run(cmd(ref), env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = tmp_path / "run"
    kill_when(cmd(out), _env(), lambda: (out / "log.jsonl").exists() and len(_measurements(out)) >= 10,
              "measurement 10", poll=0.01)
    assert 10 <= len(_measurements(out)) < 18
    r = subprocess.run([sys.executable, "-m", "tasai", "resume", str(out), "-q"], env=_env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _measurements(out) == _measurements(ref)

    def audits(folder):
        return [r["data"] for r in read_records(folder) if r["kind"] == "audit"]
    assert len(audits(ref)) == 3 and audits(out) == audits(ref)
