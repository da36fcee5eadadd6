"""tasai's ARIANE server (tasai ariane serve) against a client speaking NICOS qaiscan's wire format
(tests/ariane_client.py); the run through NICOS itself is tests/test_nicos_ariane.py (marker nicos)."""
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

zmq = pytest.importorskip("zmq")

from ariane_client import Client, Counter, plane_of  # noqa: E402
from tasai.config import load_config  # noqa: E402
from tasai.data.runlog import read_records  # noqa: E402
from tasai.integrations.ariane import ArianeServer, ArianeService, Plane, ProtocolError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "examples" / "pilot.toml"
CORNERS = ([0.5, 0.5, 0, 0.5], [1.7, 1.7, 0, 0.5], [0.5, 0.5, 0, 30])
SHORT = ["run.budget=18", "discovery.grid_points=6", "discovery.max_points=8", "discovery.min_active=2"]


def _reset(c: Client, corners=CORNERS):
    offset, axes, lim = plane_of(*corners)
    c.request("reset", mode="single", axes=axes.tolist(), offset=offset.tolist(), limits=lim, level_backgr=None,
              thresh_intens=None, travel_cost_max=1.0)
    return Plane(offset, axes, lim)


def _initial(c: Client, plane: Plane, counter: Counter, n=(3, 3)) -> list[list[float]]:
    """NICOS's initial grid (checkerboard), skipping what the instrument cannot reach, as qaiscan does."""
    sent = []
    for j, b in enumerate(np.linspace(*plane.limits[1], n[1])):
        for i, a in enumerate(np.linspace(*plane.limits[0], n[0])):
            if (i + j) % 2:
                continue
            try:
                det, mon = counter.count(plane.pos([a, b])[0], 60.0)
            except Exception:
                continue
            c.request("result", locs=[[a, b]], counts=[[det, mon]], matrices_ellipses=[[[1, 0], [0, 1]]],
                      travel_time=0.0, counting_time=60.0)
            sent.append([a, b])
    return sent


def _scan(c: Client, plane: Plane, counter: Counter, max_points: int = 1000, refuse=lambda loc: False):
    served, measured, refused = [], [], []
    while len(measured) < max_points:
        r = c.request("next_loc")
        if r["stop"]:
            return served, measured, refused, True
        served.append(r["loc"])
        if refuse(r["loc"]):
            c.request("problem_locs", locs=[r["loc"]], matrices_ellipses=[[[400 / 1.2 ** 2, 0], [0, 400 / 29.5 ** 2]]])
            refused.append(r["loc"])
            continue
        det, mon = counter.count(plane.pos(r["loc"])[0], 60.0)
        c.request("result", locs=[r["loc"]], counts=[[det, mon]], matrices_ellipses=[], travel_time=4.0,
                  counting_time=60.0)
        measured.append((r["loc"], det))
    return served, measured, refused, False


@pytest.fixture
def server(tmp_path):
    started = []

    def start(overrides=SHORT, **kw):
        cfg, _ = load_config(PILOT, list(overrides))
        svc = ArianeService(cfg, tmp_path / "out", **kw)
        srv = ArianeServer(svc, "127.0.0.1:0")
        stop = threading.Event()
        th = threading.Thread(target=srv.serve, args=(stop,), daemon=True)
        th.start()
        started.append((svc, srv, stop, th))
        return cfg, svc, srv

    yield start
    for svc, srv, stop, th in started:
        svc.close(timeout=60)
        stop.set()
        th.join(5)
        srv.close()


def test_plane_maps_locations_as_qaiscan_does():
    offset, axes, lim = plane_of(*CORNERS)
    assert np.allclose(offset, 0) and np.allclose(axes, [[1, 1, 0, 0], [0, 0, 0, 1]])
    p = Plane(offset, axes, lim)
    assert np.allclose(p.pos([[1.1, 7.0]]), [[1.1, 1.1, 0, 7.0]])
    assert np.allclose(p.loc([[1.1, 1.1, 0, 7.0]]), [[1.1, 7.0]])
    assert np.allclose(p.loc([[9, 9, 0, 7.0]]), [[1.7, 7.0]])          # clipped to the limits, as NICOS does
    w = p.window({"n_h": 61, "n_e": 60})
    assert w["direction"] == [1.0, 1.0, 0.0] and (w["h_min"], w["h_max"]) == pytest.approx((0.5, 1.7))
    assert (w["e_min"], w["e_max"]) == pytest.approx((0.5, 30.0)) and w["n_h"] == 61
    # a corner in the span of the axes moves into the limits: (1+h, 0, 1+h) from (1, 0, 1) at E 2..12 meV
    o2, a2, l2 = plane_of([1, 0, 1, 2], [1.5, 0, 1.5, 2], [1, 0, 1, 12])
    p2 = Plane(o2, a2, l2)
    assert np.allclose(o2, 0) and np.allclose(p2.limits, [[1, 1.5], [2, 12]])
    assert np.allclose(p2.pos([[1.25, 7.0]]), [[1.25, 0, 1.25, 7.0]])
    # one that is not stays an offset: (1, 0, L) scans
    o3, a3, l3 = plane_of([1, 0, 0, 2], [1, 0, 1, 2], [1, 0, 0, 12])
    p3 = Plane(o3, a3, l3)
    assert np.allclose(o3, [1, 0, 0, 2]) and np.allclose(p3.pos([[0.5, 3.0]]), [[1, 0, 0.5, 5.0]])
    assert p3.window({})["origin"] == [1.0, 0.0, 0.0] and p3.window({})["e_min"] == pytest.approx(2.0)
    # a Q-Q plane is not what tasai plans in: refused with the axes named
    with pytest.raises(ProtocolError, match="Q-E plane"):
        Plane([0, 0, 0, 5], [[1, 0, 0, 0], [0, 1, 0, 0]], [[0, 1], [0, 1]]).axes_roles()


def test_malformed_requests_get_an_error_reply_and_the_server_stays_up(server):
    cfg, svc, srv = server()
    c = Client(srv.endpoint)
    try:
        bad = [[b"ARIANE", b"", b"ping"],                               # 3 frames
               [b"NOT-ARIANE", b"", b"ping", b"{}"],
               [b"ARIANE", b"", b"ping", b"{not json"],
               [b"ARIANE", b"", b"ping", b"[1, 2]"],
               [b"ARIANE", b"", b"launch", b"{}"],
               [b"ARIANE", b"", b"next_loc", b"{}"],                     # before any reset
               [b"ARIANE", b"", b"reset", json.dumps({"mode": "single", "axes": [[1, 0, 0, 0], [0, 1, 0, 0]],
                                                       "limits": [[0, 1], [0, 1]]}).encode()]]
        for frames in bad:
            reply = c.raw(frames)
            assert reply is not None and len(reply) == 4 and reply[0] == b"ARIANE"
            d = json.loads(reply[3])
            assert d["success"] is False and d["error"], (frames, d)
        assert "Q-E plane" in json.loads(c.raw(bad[-1])[3])["error"]
        assert c.request("ping")["version"].startswith("tasai")
    finally:
        c.close()


def test_a_scan_through_the_protocol_is_a_tasai_run(server):
    cfg, svc, srv = server()
    c = Client(srv.endpoint)
    counter = Counter(cfg)
    try:
        plane = _reset(c)
        initial = _initial(c, plane, counter)
        served, measured, refused, stopped = _scan(c, plane, counter, refuse=lambda loc: False)
        assert stopped, "tasai says stop once its budget is spent"
        c.request("stop")
        assert c.request("heuris_experi_param")["level_backgr"] is not None
    finally:
        c.close()
    assert svc.wait(120)
    folder = svc.out / "scan-001"
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["stop_reason"] == "budget" and summary["n_measurements"] == cfg.run.budget
    recs = read_records(folder)
    reqs = [r["data"] for r in recs if r["kind"] == "request"]
    ms = [r["data"] for r in recs if r["kind"] == "measurement"]
    # every point NICOS measured after the initial grid is one tasai asked for, in order, with NICOS's counts
    assert len(reqs) == len(served) == len(measured)
    for rq, loc, (mloc, det), m in zip(reqs, served, measured, ms[len(initial):]):
        assert np.allclose(plane.loc([[rq["h"], rq["k"], rq["l"], rq["E"]]])[0], loc)
        assert m["request_id"] == rq["id"] and m["counts"] == det and m["source"]["system"] == "nicos-qaiscan"
    seeds = ms[:len(initial)]
    assert [m["provenance"]["policy"] for m in seeds] == ["ariane-initial"] * len(initial)
    assert len({m["request_id"] for m in ms}) == len(ms)
    assert (folder / "run.nxs").is_file()
    assert len(json.loads((folder / "seed_data.json").read_text())["measurements"]) == len(initial)


def test_problem_locations_are_refused_and_never_proposed_again(server):
    cfg, svc, srv = server()
    c = Client(srv.endpoint)
    counter = Counter(cfg)
    first = []

    def refuse(loc):      # NICOS refuses the first two points tasai asks for
        if len(first) < 2:
            first.append(loc)
            return True
        return False
    try:
        plane = _reset(c)
        _initial(c, plane, counter)
        served, measured, refused, stopped = _scan(c, plane, counter, refuse=refuse)
        c.request("stop")
    finally:
        c.close()
    assert svc.wait(120)
    assert len(refused) == 2 and stopped
    recs = read_records(svc.out / "scan-001")
    refusals = [r["data"] for r in recs if r["kind"] == "refusal"]
    assert len(refusals) == 2 and all("NICOS cannot measure" in r["reason"] for r in refusals)
    span = plane.span() / 20
    for loc in served[2:]:
        for bad in refused:
            assert np.sum(((np.asarray(loc) - bad) / span) ** 2) > 1.0, "a refused neighbourhood was proposed again"
    warns = [r["data"]["data"] for r in recs if r["kind"] == "event" and r["data"]["type"] == "warning"]
    assert sum(w.get("event") == "candidates_excluded" for w in warns) == 2


def test_nicos_stop_ends_the_run_with_its_reason(server):
    cfg, svc, srv = server()
    c = Client(srv.endpoint)
    counter = Counter(cfg)
    try:
        plane = _reset(c)
        _initial(c, plane, counter)
        _scan(c, plane, counter, max_points=4)
        t0 = time.monotonic()
        c.request("stop")
        assert time.monotonic() - t0 < 2.0, "stop is answered at once: NICOS waits 5 s for a reply"
    finally:
        c.close()
    assert svc.wait(120)
    s = json.loads((svc.out / "scan-001" / "summary.json").read_text())
    assert s["stop_reason"] == "stopped by NICOS" and s["n_measurements"] < cfg.run.budget


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(args, env=None):
    p = subprocess.Popen([sys.executable, "-m", "tasai", "ariane", "serve", *args, "--no-stdin"],
                         stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "OPENBLAS_NUM_THREADS": "1", **(env or {})}, start_new_session=True)
    line = p.stdout.readline()
    if not line.startswith("READY ariane"):
        p.wait(30)
        raise AssertionError(f"tasai ariane serve did not start: {line!r} {p.stderr.read()}")
    return p


def test_kill_9_mid_scan_and_restart_loses_nothing_and_counts_nothing_twice(tmp_path):
    port = _free_port()
    out = tmp_path / "out"
    args = [str(PILOT), "--listen", f"127.0.0.1:{port}", "--out", str(out), *sum((["--set", s] for s in SHORT), [])]
    p = _serve(args)
    cfg, _ = load_config(PILOT, SHORT)
    counter = Counter(cfg)
    c = Client(f"127.0.0.1:{port}", timeout=20)
    try:
        plane = _reset(c)
        initial = _initial(c, plane, counter)
        _, measured, _, _ = _scan(c, plane, counter, max_points=3)
        r = c.request("next_loc")                   # NICOS is now counting this point ...
        os.killpg(p.pid, signal.SIGKILL)            # ... when the server dies
        p.wait(10)
        p = _serve(args)                            # restarted with the same --out: resumes the scan
        det, mon = counter.count(plane.pos(r["loc"])[0], 60.0)
        c.request("result", locs=[r["loc"]], counts=[[det, mon]], matrices_ellipses=[], travel_time=4.0,
                  counting_time=60.0)
        measured.append((r["loc"], det))
        _, more, _, stopped = _scan(c, plane, counter)
        measured += more
        c.request("stop")
        assert stopped
    finally:
        c.close()
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(60)
    recs = read_records(out / "scan-001")
    ms = [r["data"] for r in recs if r["kind"] == "measurement"]
    assert len(ms) == len(initial) + len(measured) == cfg.run.budget
    assert len({m["request_id"] for m in ms}) == len(ms)
    assert [m["counts"] for m in ms[len(initial):]] == [d for _, d in measured]
    assert json.loads((out / "scan-001" / "summary.json").read_text())["stop_reason"] == "budget"


def test_non_loopback_bind_needs_an_allow_list_and_the_allow_list_holds(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tasai", "ariane", "serve", str(PILOT), "--listen", "0.0.0.0:0",
                        "--out", str(tmp_path / "o"), "--no-stdin"], capture_output=True, text=True, timeout=60,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 2 and "--allow" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    cfg, _ = load_config(PILOT, SHORT)
    svc = ArianeService(cfg, tmp_path / "out")
    srv = ArianeServer(svc, "127.0.0.1:0", allow=["127.0.0.2"])
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, args=(stop,), daemon=True)
    th.start()
    try:
        ok = Client(srv.endpoint, source="127.0.0.2")
        assert ok.request("ping")["success"]
        ok.close()
        intruder = Client(srv.endpoint, source="127.0.0.3", timeout=2)
        assert intruder.raw([b"ARIANE", b"", b"ping", b"{}"]) is None      # refused before any frame is read
        intruder.close()
        assert srv.requests == 1
    finally:
        stop.set()
        th.join(5)
        srv.close()
