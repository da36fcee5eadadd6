"""NICOS's own ``qaiscan`` (nicos_mlz/panda/ariane_commands.py, unchanged) driving tasai's planner through the
ARIANE protocol: a NICOS cache + daemon (the test peer of :mod:`nicospeer`, PANDA's experiment device with
``ariane_host``, the virtual TAS counting from the simulated physics) and ``tasai ariane serve`` in its own
process.  Marked ``nicos`` (own ``.ci/run`` step)."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import nicospeer

pytestmark = [pytest.mark.nicos, pytest.mark.timeout(1800)]
zmq = pytest.importorskip("zmq")

ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "examples" / "pilot_nicos.toml"
PASSWORD = "peer-secret"
QAISCAN = "qaiscan([0.5, 0.5, 0, 0.5], [1.7, 1.7, 0, 0.5], [0.5, 0.5, 0, 30], t=1, maxpoints={n}, initpoints=5)"


def _unavailable(msg):
    (pytest.fail if os.environ.get("TASAI_REQUIRE_NICOS_PEER") == "1" else pytest.skip)(msg)


def _cfg(*overrides):
    from tasai.config import load_config
    return load_config(str(PILOT), list(overrides))[0]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Client:
    """A NICOS client (NICOS's own client library) that runs a script and waits for its ``done`` event."""

    def __init__(self, root: Path, port: int):
        if str(root) not in sys.path:
            sys.path.insert(0, str(root))
        from nicos.clients.base import ConnectionData, NicosClient
        self.cond = threading.Condition()
        self.done: dict[str, dict] = {}
        self.messages: list = []
        outer = self

        class C(NicosClient):
            def signal(self, name, *args):
                with outer.cond:
                    if name == "done" and isinstance(args[0], dict) and args[0].get("reqid"):
                        outer.done[args[0]["reqid"]] = args[0]
                    elif name == "message":
                        outer.messages.append(args[0])
                    outer.cond.notify_all()

        self.client = C(lambda *a: None)
        self.client.connect(ConnectionData("127.0.0.1", port, "tasai", PASSWORD), eventmask=("livedata", "watch"))
        assert self.client.isconnected, "cannot log in to the NICOS peer daemon"

    def run(self, code: str, timeout: float) -> dict:
        reqid = self.client.run(code)
        end = time.monotonic() + timeout
        with self.cond:
            while reqid not in self.done:
                left = end - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"NICOS did not finish {code!r} in {timeout:.0f} s")
                self.cond.wait(min(left, 1.0))
        return self.done[reqid]

    def errors(self) -> list[str]:
        return [m[3] for m in self.messages if len(m) > 3 and m[2] >= 40]   # ERROR and worse

    def close(self):
        try:
            self.client.disconnect()
        except Exception:
            pass


@pytest.fixture(scope="module")
def nicos(tmp_path_factory):
    try:
        py, root = nicospeer.build_env(log=lambda s: print(s, file=sys.stderr))
    except nicospeer.PeerUnavailable as exc:
        _unavailable(f"NICOS test peer cannot be built: {exc}")
    port = _free_port()
    peer = nicospeer.NicosPeer(py, root, tmp_path_factory.mktemp("nicos-ariane"), _cfg(), password=PASSWORD,
                               spec_extra={"experiment": "nicos_mlz.panda.devices.experiment.PandaExperiment",
                                           "ariane_host": f"127.0.0.1:{port}"})
    try:
        peer.start()
    except nicospeer.PeerUnavailable as exc:
        peer.stop()
        _unavailable(f"NICOS test peer cannot be started: {exc}")
    client = _Client(root, peer.daemon_port)
    d = client.run("pass", 180)              # queued behind the daemon's own start-up
    d = client.run("AddSetup('ariane')", 180)
    assert d.get("success", True), client.errors()
    try:
        yield peer, client, port
    finally:
        client.close()
        peer.stop()


def _serve(port: int, out: Path, *more) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "tasai", "ariane", "serve", str(PILOT), "--listen",
                          f"127.0.0.1:{port}", "--out", str(out), "--no-stdin", *more],
                         stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "OPENBLAS_NUM_THREADS": "1"}, start_new_session=True)
    line = p.stdout.readline()
    if not line.startswith("READY ariane"):
        p.wait(30)
        raise AssertionError(f"tasai ariane serve did not start: {line!r} {p.stderr.read()}")
    return p


def _stop(p: subprocess.Popen) -> str:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)
    try:
        _, err = p.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        _, err = p.communicate()
    return err


def _scan_rows(peer, number: int) -> list[dict]:
    """The data rows of NICOS scan file ``number`` as {column: value}: NICOS's AsciiScanfileSink writes
    ``#   number : N`` in the header, the column names on the ``#`` line after ``### Scan data``."""
    for f in peer.scanfiles():
        text = f.read_text(errors="replace").splitlines()
        nums = [ln[1:].partition(":")[2].strip() for ln in text
                if ln.startswith("#") and ln[1:].partition(":")[0].strip() == "number"]
        if nums[:1] != [str(number)]:
            continue
        at = text.index("### Scan data")
        names = [c.strip() for c in text[at + 1][1:].split("\t")]
        rows = [ln.split("\t") for ln in text[at + 1:] if ln and not ln.startswith("#")]
        return [dict(zip(names, (r.strip() for r in row))) for row in rows]
    raise AssertionError(f"no NICOS scan file with number {number}")


def _records(folder: Path):
    from tasai.data.runlog import read_records
    return read_records(folder)


def _check_exactly_once(peer, folder: Path, scan: int):
    recs = _records(folder)
    reqs = [r["data"] for r in recs if r["kind"] == "request"]
    ms = [r["data"] for r in recs if r["kind"] == "measurement"]
    rows = _scan_rows(peer, scan)
    n_init = sum(m["provenance"]["policy"] == "ariane-initial" for m in ms)
    # every point NICOS counted is in tasai's log once, in NICOS's order, with the counts NICOS wrote
    assert len(ms) == len(rows), (len(ms), len(rows))
    assert len({m["request_id"] for m in ms}) == len(ms)
    for m, row in zip(ms, rows):
        pos = [float(row[c]) for c in ("h", "k", "l", "E")]
        assert np.allclose([m["h"], m["k"], m["l"], m["E"]], pos, atol=2e-3), (m, row)
        assert m["counts"] == float(row["ctr"]), (m["counts"], row)
    # after NICOS's initial grid, every point is one tasai asked for, in the order it asked
    asked = {q["id"]: q for q in reqs}
    for m in ms[n_init:]:
        q = asked[m["request_id"]]
        assert np.allclose([q["h"], q["k"], q["l"], q["E"]], [m["h"], m["k"], m["l"], m["E"]], atol=2e-3)
    order = [q["id"] for q in reqs if q["id"] in {m["request_id"] for m in ms}]
    assert order == [m["request_id"] for m in ms[n_init:]]
    return ms, n_init


def test_qaiscan_through_nicos_runs_tasai_and_finds_the_pilot_model(nicos, tmp_path):
    peer, client, port = nicos
    srv = _serve(port, tmp_path / "out")
    poke = zmq.Context().socket(zmq.REQ)
    poke.setsockopt(zmq.LINGER, 0)
    poke.connect(f"tcp://127.0.0.1:{port}")
    seen_bad = {}

    def malformed_frame_mid_scan():          # a stray client's malformed frame: an error reply, the scan goes on
        folder = tmp_path / "out" / "scan-001"
        while not (folder / "log.jsonl").is_file() or (folder / "log.jsonl").stat().st_size < 20000:
            time.sleep(1.0)
        poke.send_multipart([b"ARIANE", b"", b"next_loc"])
        if poke.poll(10000):
            seen_bad["reply"] = json.loads(poke.recv_multipart()[3])

    th = threading.Thread(target=malformed_frame_mid_scan, daemon=True)
    th.start()
    t0 = time.time()
    try:
        d = client.run(QAISCAN.format(n=90), 1500)
    finally:
        err = _stop(srv)
        poke.close(0)
    wall = time.time() - t0
    assert d.get("success", True), client.errors()
    assert seen_bad.get("reply", {}).get("success") is False, "the malformed frame got no error reply"
    folder = tmp_path / "out" / "scan-001"
    summary = json.loads((folder / "summary.json").read_text())
    scan = max(int(s["number"]) for s in peer.scans() if s["number"] is not None)
    ms, n_init = _check_exactly_once(peer, folder, scan)
    assert summary["leader"] == "M4" and summary["decisive"], summary
    truth = _cfg().instrument.truth.params
    fit = summary["models"]["M4"]["params"]
    for p in ("J1", "J2", "D"):
        v, e = fit[p]["value"], fit[p]["stderr"]
        assert abs(v - truth[p]) <= 3 * e, (p, v, e, truth[p])
    print(f"qaiscan via tasai: {len(ms)} points ({n_init} NICOS initial), wall {wall:.0f} s, leader "
          f"{summary['leader']} ratio {summary['evidence_ratio']:.3g}, "
          + ", ".join(f"{p} {fit[p]['value']:.4f}+-{fit[p]['stderr']:.4f}" for p in ("J1", "J2", "D")),
          file=sys.stderr)


def test_kill_9_of_the_tasai_server_mid_scan_loses_and_repeats_nothing(nicos, tmp_path):
    peer, client, port = nicos
    out = tmp_path / "out"
    srv = _serve(port, out)
    result: dict = {}

    def scan():
        try:
            result["done"] = client.run(QAISCAN.format(n=30), 1500)
        except Exception as exc:   # reported below
            result["error"] = exc

    th = threading.Thread(target=scan, daemon=True)
    th.start()
    folder = out / "scan-001"
    try:
        # wait for tasai's own points, then hold NICOS inside a count and kill -9 the server there
        end = time.monotonic() + 600
        while time.monotonic() < end:
            if (folder / "log.jsonl").is_file():
                n = sum(r["kind"] == "measurement" for r in _records(folder))
                if n >= 18:
                    break
            time.sleep(0.5)
        peer.hold("count")
        end = time.monotonic() + 120
        while not peer.held() and time.monotonic() < end:
            time.sleep(0.2)
        assert peer.held(), "NICOS never reached the held count"
        os.killpg(srv.pid, signal.SIGKILL)
        srv.wait(10)
        srv = _serve(port, out)              # the same --out: the unfinished scan is resumed
        peer.hold(None)                      # the count finishes; NICOS sends its result to the new server
        th.join(1200)
    finally:
        peer.hold(None)
        err = _stop(srv)
    assert "error" not in result, (result.get("error"), client.errors())
    assert "resumed" in err, err
    scan = max(int(s["number"]) for s in peer.scans() if s["number"] is not None)
    ms, _ = _check_exactly_once(peer, folder, scan)
    # maxpoints counts NICOS's positions, of which the unreachable grid corners are never counted; the points
    # after the kill were measured (the kill came after 18)
    assert 18 < len(ms) <= 30
