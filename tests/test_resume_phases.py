"""Kill -9 the built-in pilot right after a phase boundary (its checkpoint appears), resume, and check that
the run continues in the phase it was killed in and that its log equals the uninterrupted run's."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from killing import kill_when

from tasai.data.runlog import read_records

# a shortened pilot (as tests/test_resume.py, with a 10-node coarse grid so that active discovery happens):
# grid (10) -> active discovery (10, at least two batches) -> physics, budget 30
BUDGET = 30
SHORT = ["--set", f"run.budget={BUDGET}", "--set", "discovery.grid_points=10", "--set", "discovery.max_points=20",
         "--set", "discovery.options.grid_points=10",
         "--set", "discovery.min_active=10", "--set", "window.n_h=31", "--set", "window.n_e=30"]


def _env():
    return dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")


def _measurements(folder: Path):
    return [r["data"] for r in read_records(folder) if r["kind"] == "measurement"]


def _checkpoints(folder: Path) -> list[str]:
    d = folder / "checkpoints"
    return sorted(p.name for p in d.glob("*.json")) if d.is_dir() else []


def _kill_at_checkpoint(out: Path, phase: str) -> dict:
    """Start the run, SIGKILL it as soon as the checkpoint of ``phase`` is on disk; return that checkpoint."""
    def names():
        return [n for n in _checkpoints(out) if n.endswith(f"-{phase}.json")]
    kill_when([sys.executable, "-m", "tasai", "run", "--out", str(out), "-q", *SHORT], _env(), lambda: bool(names()),
              f"its {phase} checkpoint", timeout=120)
    return json.loads((out / "checkpoints" / names()[0]).read_text())


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    r = subprocess.run([sys.executable, "-m", "tasai", "run", "--out", str(out), "-q", *SHORT], env=_env(),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return out


@pytest.mark.parametrize("phase", ["discovery", "physics"])
@pytest.mark.slow  # ~20-45 s per phase
def test_kill_after_phase_boundary_resumes_in_that_phase(reference, tmp_path, phase):
    ref_summary = json.loads((reference / "summary.json").read_text())
    ref_phases = {p["phase"]: p for p in ref_summary["phases"]}
    assert phase in ref_phases, ref_summary["phases"]     # the shortened pilot does pass this boundary
    start = ref_phases[phase]["start"]

    out = tmp_path / "run"
    ckpt = _kill_at_checkpoint(out, phase)
    assert ckpt["phase"] == phase and ckpt["n_measurements"] == start
    before = _measurements(out)
    n_before = len(before)
    assert start <= n_before < ref_phases[phase]["end"], (start, n_before)   # killed inside the phase
    assert not (out / "summary.json").exists() or json.loads((out / "summary.json").read_text()).get(
        "n_measurements", 0) < BUDGET

    r = subprocess.run([sys.executable, "-m", "tasai", "resume", str(out), "-q"], env=_env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    got, want = _measurements(out), _measurements(reference)
    assert got[:n_before] == before                       # nothing logged before the kill was rewritten
    assert got == want                                     # same points, counts and clock as uninterrupted
    assert len({m["request_id"] for m in got}) == len(got) == BUDGET
    # it continued in the phase it was killed in: the first measurement after the kill is in that phase,
    # every measurement of that phase in the reference kept its phase, and no earlier phase came back
    assert got[n_before]["provenance"]["phase"] == phase
    order = [p["phase"] for p in ref_summary["phases"]]
    later = set(order[order.index(phase):])
    assert all(m["provenance"]["phase"] in later for m in got[n_before:])
    s = json.loads((out / "summary.json").read_text())
    assert s["phases"] == ref_summary["phases"] and s["n_measurements"] == BUDGET
    # the resumed run did not re-enter the phase: exactly one checkpoint per phase boundary, as uninterrupted
    assert [n.split("-", 1)[1] for n in _checkpoints(out)] == [n.split("-", 1)[1] for n in _checkpoints(reference)]
    assert any(r["kind"] == "event" and r["data"]["type"] == "run_resumed" for r in read_records(out))
