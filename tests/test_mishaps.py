"""Ordinary mishaps end in one line and a documented exit status (README "Exit statuses"), never a traceback:
nothing listening at ``--connect`` (3, and ``watch --timeout`` bounds the wait), an output file in a missing
directory (2), a distributed run interrupted while its instrument host hangs (130, resumable), resumed while the
host is gone (3) and, once finished, resumed with the host gone (0: reported, not replayed)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from killing import signal_when

from tasai.data.runlog import read_records, verify_log

pytestmark = pytest.mark.timeout(240)

ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "tasai" / "configs" / "pilot.toml"
PY = sys.executable
BUDGET = 15
SETS = [f"run.budget={BUDGET}", "discovery.grid_points=10", "discovery.max_points=10", "window.n_h=31",
        "window.n_e=30", "inference.mcmc=false", "bus.timeout=3", "bus.reconnect_timeout=4"]


def _sets(xs):
    return [a for s in xs for a in ("--set", s)]


def _env():
    return dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")


def _cli(args, cwd, timeout=300):
    t0 = time.monotonic()
    r = subprocess.run([PY, "-m", "tasai", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                       env=_env(), stdin=subprocess.DEVNULL)
    return r, time.monotonic() - t0


def _one_line(r, status: int) -> str:
    assert r.returncode == status, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def _meas(folder: Path) -> list[dict]:
    """The logged measurements, request ids without a distributed run's nonce (``R-NONCE-SEQ`` -> ``R-SEQ``)."""
    import re
    return [dict(r["data"], request_id=re.sub(r"-[0-9a-f]{16}-(\d{5})$", r"-\1", r["data"]["request_id"]))
            for r in read_records(folder) if r["kind"] == "measurement"]


def test_nothing_listening_run_and_watch(tcp_endpoint, tmp_path):
    r, dt = _cli(["run", "--connect", tcp_endpoint, "--out", str(tmp_path / "r"), "-q", "--set", "bus.timeout=2"],
                 tmp_path)
    line = _one_line(r, 3)
    assert line == (f"tasai: error: bus: could not connect to {tcp_endpoint} within 2 s (nothing listening, or the "
                    f"host refused our credentials: no credentials (none configured and no credential file of this "
                    f"endpoint); is the instrument host running?)")
    assert not (tmp_path / "r").exists()               # no run folder for a run that never started
    r, dt = _cli(["watch", "--connect", tcp_endpoint, "--run-id", "x", "--timeout", "2", "--plain"], tmp_path)
    assert f"within 2 s" in _one_line(r, 3)
    assert dt < 20                                     # --timeout bounds the wait (was bus.timeout = 30 s)
    r, _ = _cli(["watch", "--connect", tcp_endpoint, "--run-id", "x", "--timeout", "0"], tmp_path)
    assert "--timeout: 0 s; give a positive number of seconds" in _one_line(r, 2)


def test_preview_plot_into_a_missing_directory(tmp_path):
    r, _ = _cli(["preview", "--plot", "/no/such/dir/x.png"], tmp_path)
    assert _one_line(r, 2) == "tasai: error: --plot: cannot write /no/such/dir/x.png: the directory /no/such/dir " \
                              "does not exist"
    assert r.stdout == ""                              # refused before any work


def _host(procs, ep):
    p = procs.start([PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", ep, *_sets(SETS)])
    assert "run=pilot-s0" in procs.read_ready(p)
    return p


def test_distributed_interrupt_while_host_hangs_then_resume(procs, tcp_endpoint, tmp_path):
    """The instrument host is frozen (SIGSTOP) while the planner waits for request 8: Ctrl-C ends the planner with
    130 and one line.  With the host gone, resume says so in one line (3); when the host dies in the middle of
    the resumed run, so does the planner once bus.reconnect_timeout is over (3, and how to continue).  With a
    new host, resume finishes equal to the one-process run, every measurement once; resumed again with that host
    gone, the finished run is reported, not replayed."""
    ref = tmp_path / "ref"
    r, _ = _cli(["run", str(PILOT), "--out", str(ref), "-q", *_sets(SETS)], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    host = _host(procs, tcp_endpoint)
    out = tmp_path / "dist"
    frozen = []

    def reached():
        if not (out / "log.jsonl").exists():
            return False
        recs = read_records(out)
        n_m = sum(r["kind"] == "measurement" for r in recs)
        if n_m >= 7 and not frozen:
            host.send_signal(signal.SIGSTOP)           # the host hangs from here on
            frozen.append(n_m)
        return bool(frozen) and sum(r["kind"] == "request" for r in recs) > n_m

    rc, _, err = signal_when([PY, "-m", "tasai", "run", str(PILOT), "--out", str(out), "-q", "--connect", tcp_endpoint,
                              *_sets(SETS)], _env(), reached, "a request the frozen host does not answer", delay=1.0,
                             timeout=120, poll=0.002, cwd=tmp_path)
    assert rc == 130 and "Traceback" not in err, err[-3000:]
    n = len(_meas(out))
    nonce = json.loads((out / "bus-lease.json").read_text())["token"] and \
        next(r["data"]["id"] for r in read_records(out) if r["kind"] == "request").split("-")[2]
    assert err.strip().splitlines() == [
        f"tasai: interrupted (SIGINT) while waiting for the instrument (request pilot-s0-{nonce}-{n:05d}) at "
        f"{n}/{BUDGET} measurements, phase grid; the run log is consistent - continue with: tasai resume {out}"]
    assert verify_log(out).torn is None
    host.send_signal(signal.SIGKILL)
    host.wait(10)
    r, dt = _cli(["resume", str(out), "-q"], tmp_path)
    assert r.returncode == 3 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert r.stderr.strip().splitlines()[-1].startswith(
        f"tasai: error: bus: could not connect to {tcp_endpoint} within 3 s")
    assert len(_meas(out)) == n                        # nothing logged by the failed attempt
    # the host dies for good in the middle of the resumed run: after bus.reconnect_timeout, one line (3)
    host = _host(procs, tcp_endpoint)
    p = subprocess.Popen([PY, "-m", "tasai", "resume", str(out), "-q"], cwd=tmp_path, env=_env(),
                         stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while len(_meas(out)) < n + 2 and p.poll() is None and time.monotonic() - t0 < 120:
            time.sleep(0.01)
        host.send_signal(signal.SIGKILL)
        host.wait(10)
        _, err = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 3 and "Traceback" not in err, err[-3000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"tasai: error: bus: instrument for run 'pilot-s0' did not return within 4 s"), last
    assert last.endswith(f"; the run log is consistent - once the host is back, continue with: tasai resume {out}")
    assert verify_log(out).torn is None
    host = _host(procs, tcp_endpoint)
    r, _ = _cli(["resume", str(out), "-q"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    got = _meas(out)
    assert len({m["request_id"] for m in got}) == len(got) == BUDGET
    assert got == _meas(ref)
    # finished, and its host gone for good: resume reports it (0) instead of waiting for the host
    procs.stop(host)
    before = (out / "log.jsonl").read_bytes()
    r, dt = _cli(["resume", str(out)], tmp_path)
    assert _one_line(r, 0) == (f"tasai: {out} is a finished run ({BUDGET}/{BUDGET} measurements, stopped: budget); "
                               f"nothing to resume")
    assert "stopped: budget" in r.stdout
    assert (out / "log.jsonl").read_bytes() == before
    assert dt < 3 + 20                                 # no wait for the missing host
