"""Progress output of ``tasai run``: a bar on a terminal (a real pseudo-terminal here), one line per batch
when stderr is not a terminal, nothing under --quiet; units in the summary."""
from __future__ import annotations

import io
import os
import pty
import re
import subprocess
import sys

import pytest

from tasai.run.progress import BatchStatus, fmt_duration, make_progress

pytestmark = pytest.mark.timeout(240)

RUN = ["-m", "tasai", "run", "--set", "run.budget=10", "--set", "discovery.grid_points=5"]


def _env():
    return {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def _run_in_pty(args, cwd) -> tuple[int, str]:
    """Run ``python ARGS`` with stdin/stdout/stderr on a fresh pseudo-terminal; return (rc, all output)."""
    master, slave = pty.openpty()
    p = subprocess.Popen([sys.executable, *args], stdin=slave, stdout=slave, stderr=slave, cwd=cwd, env=_env(),
                         close_fds=True)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:    # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    return p.wait(timeout=60), b"".join(chunks).decode("utf-8", "replace")


def test_batch_status_line_and_durations():
    st = BatchStatus(n=30, budget=90, phase="physics", mode="physics", leader="M4",
                     posterior={"M4": 0.99, "M2": 0.01}, evidence_ratio=99.0, beam_s=1800.0)
    assert st.beam_eta_s == pytest.approx(3600.0)
    line = st.line()
    assert line.startswith("[  physics]   30/90 meas.") and "beam 1800 s (+3600 s to budget)" in line
    assert "leader M4  P(M4)=0.990 P(M2)=0.010  log10 ratio 2.00" in line
    assert BatchStatus(n=0, budget=5, phase="seed", mode="seed").beam_eta_s is None
    assert [fmt_duration(x) for x in (42, 750, 9000, None)] == ["42 s", "12.5 min", "2.50 h", "?"]


def test_sinks_by_stream_kind():
    class Tty(io.StringIO):
        def isatty(self):
            return True
    plain, tty = io.StringIO(), Tty()
    assert type(make_progress(True, plain)).__name__ == "_Quiet"
    assert type(make_progress(False, plain)).__name__ == "_Lines"
    assert type(make_progress(False, tty)).__name__ == "_Bar"
    q = make_progress(True, plain)
    q("warning: x")
    q.status(BatchStatus(n=5, budget=10, phase="grid", mode="grid"))
    q.close()
    assert plain.getvalue() == ""


def test_run_on_a_terminal_draws_one_bar(tmp_path):
    rc, out = _run_in_pty([*RUN, "--out", str(tmp_path / "r")], tmp_path)
    assert rc == 0, out
    # the bar is redrawn in place (carriage returns, no line per batch) with every field and its unit
    frames = [f for f in out.split("\r") if "meas. |" in f]
    assert len(frames) >= 2, out
    last = frames[-1]
    assert "10/10 meas." in last and "|████████████████████████|" in last
    assert re.search(r"leader M\d P=\d\.\d{3} \| beam \d+\.\d min, ETA 0 s \| wall \d+ s, ETA 0 s", last), last
    assert any(f.startswith("grid ") and "5/10 meas." in f for f in frames), frames
    assert "[     grid]" not in out                      # not the plain per-batch lines
    # the summary: units on every number
    assert re.search(r"beam time: counting 600 s, moves \d+ s, total \d+ s \(\d+\.\d min\)", out), out
    assert " meV  " in out and "counts/s·meV" in out


def test_run_without_a_terminal_prints_lines_and_quiet_prints_nothing(tmp_path):
    p = subprocess.run([sys.executable, *RUN, "--out", str(tmp_path / "a")], cwd=tmp_path, env=_env(),
                       capture_output=True, text=True, timeout=200)
    assert p.returncode == 0, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 2 and "\r" not in p.stderr and "█" not in p.stderr, p.stderr
    assert re.search(r"^ *\d+\.\ds \[     grid\]    5/10 meas\.  \S+ +beam (\d+) s \(\+\1 s to budget\)  leader M",
                     lines[0]), lines[0]
    assert "   10/10 meas." in lines[1] and "leader M4" in lines[1]
    assert "run folder:" in p.stdout
    q = subprocess.run([sys.executable, *RUN, "--set", "run.budget=5", "--out", str(tmp_path / "b"), "-q"], cwd=tmp_path, env=_env(),
                       capture_output=True, text=True, timeout=200)
    assert q.returncode == 0 and q.stderr == "", q.stderr
    assert "evidence ratio (leader/runner-up posterior)" in q.stdout
