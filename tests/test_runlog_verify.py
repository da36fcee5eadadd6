"""A run log that cannot lie, on real run folders: every record carries its number and a CRC-32; ``tasai resume``
verifies the whole log, repairs only a torn tail (and says so), refuses a corrupt, missing or repeated line with
its line number and exit status 2, refuses an emptied or truncated log, reads logs of an older tasai (no
checksums), reports a finished run instead of replaying it - and never measures a logged request id again."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tasai.errors import UsageError
from tasai.data.runlog import CorruptLogError, RunLog, read_records, verify_log

PY = sys.executable
BUDGET = 15
SHORT = ["--set", f"run.budget={BUDGET}", "--set", "discovery.grid_points=10", "--set", "discovery.max_points=10",
         "--set", "window.n_h=31", "--set", "window.n_e=30", "--set", "inference.mcmc=false"]


def _env():
    return dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")


def _cli(*args, timeout=300):
    return subprocess.run([PY, "-m", "tasai", *args], env=_env(), capture_output=True, text=True, timeout=timeout)


def _meas(folder: Path) -> list[dict]:
    return [r["data"] for r in read_records(folder) if r["kind"] == "measurement"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    r = _cli("run", "--out", str(out), "-q", *SHORT)
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def _lines(folder: Path) -> list[bytes]:
    return (folder / "log.jsonl").read_bytes().splitlines(True)


def _cut(reference: Path, dest: Path, n_meas: int) -> Path:
    """The folder of the reference run as if it had been killed right after its ``n_meas``-th measurement."""
    shutil.copytree(reference, dest)
    lines = _lines(dest)
    at = [i for i, ln in enumerate(lines) if b'"kind": "measurement"' in ln][n_meas - 1]
    (dest / "log.jsonl").write_bytes(b"".join(lines[: at + 1]))
    (dest / "summary.json").unlink()
    for p in (dest / "checkpoints").glob("*.json"):
        if json.loads(p.read_text())["n_measurements"] > n_meas:
            p.unlink()
    return dest


def _measurement_line(folder: Path, k: int) -> int:
    """0-based index of the line of the k-th (0-based) measurement record."""
    return [i for i, ln in enumerate(_lines(folder)) if b'"kind": "measurement"' in ln][k]


def _refused(folder: Path, line_no: int, why: str):
    before = (folder / "log.jsonl").read_bytes()
    r = _cli("resume", str(folder), "-q")
    assert r.returncode == 2, r.stderr[-2000:]
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in r.stderr, r.stderr
    assert f"log.jsonl: line {line_no}: " in err[0] and why in err[0], err[0]
    assert (folder / "log.jsonl").read_bytes() == before          # nothing appended, nothing measured
    return err[0]


def test_records_carry_number_and_checksum(reference):
    recs = [json.loads(ln) for ln in _lines(reference)]
    assert [r["n"] for r in recs] == list(range(len(recs)))
    assert all(len(r["crc32"]) == 8 for r in recs)
    chk = verify_log(reference)
    assert chk.legacy == 0 and chk.torn is None and len(chk.records) == len(recs)
    assert json.loads((reference / "summary.json").read_text())["stop_reason"] == "budget"


def test_corrupt_middle_line_is_refused_with_its_line_number(reference, tmp_path):
    out = _cut(reference, tmp_path / "run", 12)
    lines = _lines(out)
    i = _measurement_line(out, 5)
    lines[i] = lines[i].replace(b'"intensity": ', b'"intensity": 1', 1)   # a digit more: still valid JSON
    (out / "log.jsonl").write_bytes(b"".join(lines))
    _refused(out, i + 1, "checksum mismatch")
    lines[i] = b'{"kind": "measurement", "data": {"garbage\n'                  # not even JSON
    (out / "log.jsonl").write_bytes(b"".join(lines))
    _refused(out, i + 1, "not valid JSON")


def test_missing_or_repeated_line_is_refused(reference, tmp_path):
    out = _cut(reference, tmp_path / "run", 12)
    lines = _lines(out)
    i = _measurement_line(out, 4)
    (out / "log.jsonl").write_bytes(b"".join(lines[:i] + lines[i + 1:]))    # a measurement deleted
    _refused(out, i + 1, f"record number {i + 1} where {i} was expected")
    (out / "log.jsonl").write_bytes(b"".join(lines[: i + 1] + lines[i:]))    # a measurement repeated
    _refused(out, i + 2, f"record number {i} where {i + 1} was expected")


def test_emptied_log_is_refused(reference, tmp_path):
    out = _cut(reference, tmp_path / "run", 12)
    (out / "log.jsonl").write_bytes(b"")
    msg = _refused(out, 1, "the log holds 0 measurements but checkpoints/")
    assert "was written after 10" in msg
    # truncated at a record boundary below what a checkpoint saw: refused as well
    out2 = _cut(reference, tmp_path / "run2", 12)
    lines = _lines(out2)
    i = _measurement_line(out2, 6)
    (out2 / "log.jsonl").write_bytes(b"".join(lines[: i + 1]))
    _refused(out2, i + 2, "the log holds 7 measurements")


def test_empty_log_of_a_run_that_never_started_starts_explicitly(reference, tmp_path):
    out = _cut(reference, tmp_path / "run", 1)
    (out / "log.jsonl").write_bytes(b"")
    shutil.rmtree(out / "checkpoints")
    (out / "checkpoints").mkdir()
    r = _cli("resume", str(out), "-q")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "log.jsonl is empty: the run recorded nothing before it stopped; starting it from the beginning" in r.stderr
    assert _meas(out) == _meas(reference)


def test_torn_tail_is_repaired_and_said(reference, tmp_path):
    out = _cut(reference, tmp_path / "run", 12)
    lines = _lines(out)
    i = _measurement_line(out, 11)
    (out / "log.jsonl").write_bytes(b"".join(lines[:i]) + lines[i][:57])   # killed while writing measurement 12
    r = _cli("resume", str(out), "-q")
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"dropped a torn last line {i + 1} (57 bytes, an unfinished write when the run stopped)" in r.stderr
    assert f"resuming pilot-s0 at 11/{BUDGET} measurements, phase physics (1 request sent but not answered" in r.stderr
    got = _meas(out)
    assert got == _meas(reference)
    assert len({m["request_id"] for m in got}) == len(got) == BUDGET     # nothing measured twice
    assert verify_log(out).torn is None


def test_record_missing_only_its_newline_is_kept(reference, tmp_path):
    out = _cut(reference, tmp_path / "run", 12)
    data = (out / "log.jsonl").read_bytes()
    (out / "log.jsonl").write_bytes(data[:-1])
    n_lines = len(data.splitlines())
    assert len(_meas(out)) == 11                       # a reader does not trust it yet ...
    log = RunLog.open(out)                             # ... resume keeps it: the whole record is there
    log.close()
    assert log.notes == [f"{out / 'log.jsonl'}: line {n_lines} was complete but for its newline; completed it"]
    assert (out / "log.jsonl").read_bytes() == data and len(_meas(out)) == 12


def test_log_of_an_older_tasai_resumes(reference, tmp_path):
    """Records without n/crc32 (as tasai wrote them before checksums) are read; new records get checksums."""
    out = _cut(reference, tmp_path / "run", 12)
    old = []
    for ln in _lines(out):
        rec = json.loads(ln)
        old.append(json.dumps({"kind": rec["kind"], "data": rec["data"]}, sort_keys=True) + "\n")
    (out / "log.jsonl").write_text("".join(old))
    r = _cli("resume", str(out), "-q")
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"{len(old)} records were written by an older tasai without checksums" in r.stderr
    assert _meas(out) == _meas(reference)
    chk = verify_log(out)
    assert chk.legacy == len(old) and len(chk.records) > len(old)
    # a line without checksum after checksummed ones is not an older log: refused
    lines = _lines(out)
    lines.insert(len(old) + 2, old[3].encode())
    (out / "log.jsonl").write_bytes(b"".join(lines))
    with pytest.raises(CorruptLogError, match=f"line {len(old) + 3}: record without a checksum"):
        verify_log(out)


def test_a_request_measured_twice_in_an_old_log_is_refused(reference, tmp_path):
    """The old resume could append a second measurement for a logged id: such a log is refused, by line."""
    out = _cut(reference, tmp_path / "run", 12)
    old = [json.dumps({"kind": r["kind"], "data": r["data"]}, sort_keys=True) + "\n" for r in read_records(out)]
    i = next(k for k, ln in enumerate(old) if '"kind": "measurement"' in ln)
    old.append(old[i])
    (out / "log.jsonl").write_text("".join(old))
    _refused(out, len(old), f"a second answer to request 'pilot-s0-00000' (the first is at line {i + 1})")


def test_finished_run_is_reported_not_replayed(reference, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    before = (out / "log.jsonl").read_bytes()
    r = _cli("resume", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr.strip() == f"tasai: {out} is a finished run ({BUDGET}/{BUDGET} measurements, stopped: budget); " \
                               f"nothing to resume"
    assert "stopped: budget" in r.stdout and f"measurements: {BUDGET}" in r.stdout
    assert (out / "log.jsonl").read_bytes() == before


def test_one_writer_at_a_time(reference, tmp_path):
    out = _cut(reference, tmp_path / "run", 12)
    log = RunLog.open(out)
    try:
        r = _cli("resume", str(out), "-q")
        assert r.returncode == 2 and "another tasai process is writing this run folder" in r.stderr, r.stderr
        with pytest.raises(UsageError, match="another tasai process"):
            RunLog.open(out)
    finally:
        log.close()
    RunLog.open(out).close()


def test_killed_after_its_last_measurement_finishes_on_resume(reference, tmp_path):
    """All points logged, killed before run_finished and the summary: resume measures nothing, writes the end of
    the run (stopped, run_finished, summary.json) - and the next resume reports it finished."""
    out = _cut(reference, tmp_path / "run", BUDGET)
    n_lines = len(_lines(out))
    r = _cli("resume", str(out), "-q")
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"resuming pilot-s0 at {BUDGET}/{BUDGET} measurements" in r.stderr
    assert _meas(out) == _meas(reference)
    tail = [r["data"]["type"] for r in read_records(out)[n_lines:] if r["kind"] == "event"]
    assert tail == ["run_resumed", "stopped", "run_finished"]
    assert json.loads((out / "summary.json").read_text())["stop_reason"] == "budget"
    r = _cli("resume", str(out), "-q")
    assert r.returncode == 0 and "is a finished run" in r.stderr, r.stderr
