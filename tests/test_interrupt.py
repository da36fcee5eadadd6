"""Ctrl-C is clean: a real ``tasai run`` process gets a real SIGINT (or SIGTERM) while it waits for the instrument
inside the in-process bus, while it fits, and while it samples (MCMC).  Each time it exits 130 (143) with one line
that says where it stopped, leaves a log that verifies line by line (no torn line, nothing twice), and
``tasai resume`` says where it resumes and then finishes equal to the uninterrupted run."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from killing import signal_when

from tasai.data.runlog import read_records, verify_log

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
BUDGET = 15
# grid of 10, then one physics batch; two MCMC escalations of M4 (about 3 s each) right after measurement 10
SHORT = ["--set", f"run.budget={BUDGET}", "--set", "discovery.grid_points=10", "--set", "discovery.max_points=10",
         "--set", "window.n_h=31", "--set", "window.n_e=30", "--set", "inference.mcmc_steps=1500"]


def _env(**kw):
    return dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", **kw)


def _kinds(folder: Path, kind: str) -> list[dict]:
    try:
        return [r["data"] for r in read_records(folder) if r["kind"] == kind]
    except FileNotFoundError:
        return []


def _n(folder: Path, kind: str) -> int:
    return len(_kinds(folder, kind)) if (folder / "log.jsonl").exists() else 0


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    r = subprocess.run([PY, "-m", "tasai", "run", "--out", str(out), "-q", *SHORT], env=_env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def _interrupt(out: Path, cond, delay: float, slow: bool, sig=signal.SIGINT, repeat: int = 1):
    cmd = [PY, str(ROOT / "tests" / "slow_instrument.py")] if slow else [PY, "-m", "tasai"]
    return signal_when([*cmd, "run", "--out", str(out), "-q", *SHORT], _env(), lambda: cond(out), "the signal point",
                       sig=sig, delay=delay, repeat=repeat, timeout=180)


def _check_clean_stop(out: Path, rc: int, err: str, status: int = 130, signame: str = "SIGINT") -> tuple[int, str]:
    """Exit status, one line naming where it stopped, a log that verifies; returns (measurements, phase)."""
    assert rc == status, err[-3000:]
    assert "Traceback" not in err and "emcee" not in err, err[-3000:]
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    chk = verify_log(out)                       # every line verifies ...
    assert chk.torn is None                      # ... and no write was cut in half
    meas = [r["data"] for r in chk.records if r["kind"] == "measurement"]
    ids = [m["request_id"] for m in meas]
    assert len(ids) == len(set(ids))
    last = chk.records[-1]["data"]
    assert last["type"] == "stopped" and last["data"]["reason"] == "interrupted" and last["data"]["signal"] == signame
    line = lines[0]
    assert line.startswith(f"tasai: interrupted ({signame}) "), line
    assert f" at {len(meas)}/{BUDGET} measurements, phase " in line, line
    assert line.endswith(f"continue with: tasai resume {out}"), line
    phase = line.split(", phase ")[1].split(";")[0]
    return len(meas), phase


def _interrupt_lands(tmp_path: Path, after: int, delays, marker: str, where: str) -> tuple[Path, int, str]:
    """Interrupt a fresh run ``delay`` s after its ``after``-th measurement, for each delay in turn, until the
    message shows ``marker`` (the interrupt landed ``where``); returns the run folder, its measurements and
    phase.  Fails the test when no delay lands there."""
    for delay in delays:
        out = tmp_path / f"run-{delay}"
        rc, _, err = _interrupt(out, lambda o: _n(o, "measurement") >= after, delay, slow=False)
        n, phase = _check_clean_stop(out, rc, err)
        if marker in err:
            return out, n, phase
    pytest.fail(f"no interrupt landed {where}; last: {err}")


def _resume_equals_reference(out: Path, reference: Path, n: int, phase: str) -> None:
    r = subprocess.run([PY, "-m", "tasai", "resume", str(out), "-q"], env=_env(), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"tasai: resuming pilot-s0 at {n}/{BUDGET} measurements, phase {phase}" in r.stderr, r.stderr
    got, want = _kinds(out, "measurement"), _kinds(reference, "measurement")
    assert got == want                          # same points, counts and clock: nothing lost or repeated
    s1 = json.loads((out / "summary.json").read_text())
    s2 = json.loads((reference / "summary.json").read_text())
    assert s1["phases"] == s2["phases"] and s1["n_measurements"] == BUDGET
    assert s1["stop_reason"] == s2["stop_reason"] == "budget"


def test_sigint_while_waiting_for_the_instrument_twice(reference, tmp_path):
    """The instrument takes 0.4 s per count: Ctrl-C (pressed twice) lands while the planner waits for request 11
    inside the in-process bus; the request is logged, its answer is not - resume sends it again."""
    out = tmp_path / "run"
    rc, _, err = _interrupt(out, lambda o: _n(o, "measurement") >= 11 and _n(o, "request") > _n(o, "measurement"),
                            0.05, slow=True, repeat=2)
    n, phase = _check_clean_stop(out, rc, err)
    assert "while waiting for the instrument (request pilot-s0-00011)" in err, err
    assert n == 11 and phase == "physics"
    assert _n(out, "request") == 12
    _resume_equals_reference(out, reference, n, phase)


def test_sigint_while_fitting(reference, tmp_path):
    """After the 5th measurement the controller fits the four candidate models (0.5-2 s, machine-dependent)."""
    out, n, phase = _interrupt_lands(tmp_path, 5, (0.2, 0.5, 0.05, 1.0), "while fitting at 5/15", "inside the fit")
    assert phase == "grid"
    _resume_equals_reference(out, reference, n, phase)


def test_sigint_during_mcmc(reference, tmp_path):
    """After the 10th measurement M4 escalates to emcee (~3 s): the interrupt waits for the step in progress and
    is raised outside emcee (no dump of the likelihood's arguments)."""
    # the fits before the MCMC take a machine-dependent moment (3.5 s was not enough at load 8 on 2 cores)
    out, n, phase = _interrupt_lands(tmp_path, 10, (1.5, 2.5, 0.8, 3.5, 6.0, 10.0), "while MCMC for M4",
                                     "inside the MCMC")
    assert n == 10
    _resume_equals_reference(out, reference, n, phase)


def test_sigterm_stops_as_cleanly_with_143(tmp_path):
    out = tmp_path / "run"
    rc, _, err = _interrupt(out, lambda o: _n(o, "measurement") >= 3, 0.0, slow=True, sig=signal.SIGTERM)
    _check_clean_stop(out, rc, err, status=143, signame="SIGTERM")


def test_deferred_block_holds_the_interrupt_until_it_ends():
    import time
    from tasai import interrupt
    done = []
    with interrupt.handling():
        with pytest.raises(KeyboardInterrupt):
            with interrupt.deferred():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)                # the handler runs in here, and holds the interrupt
                done.append("whole block")
        assert done == ["whole block"]
        assert interrupt.requested() == signal.SIGINT and interrupt.exit_status() == 130
        with pytest.raises(KeyboardInterrupt):  # something swallowed it: the next check raises it again
            interrupt.check()
    assert interrupt.requested() is None        # nothing left behind for the next command in this process
    interrupt.check()
