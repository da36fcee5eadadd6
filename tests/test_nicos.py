"""The ``nicos`` instrument driver against a real NICOS daemon (the test peer of :mod:`nicospeer`).

Marked ``nicos`` (excluded from the default run; ``.ci/run`` runs them as their own step).  The session
fixture builds the peer environment once (cached under ``~/.cache/tasai-test-peers``) and starts a NICOS
cache and daemon on free loopback ports; every test skips with the reason when that is impossible.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import nicospeer

pytestmark = [pytest.mark.nicos, pytest.mark.timeout(900)]

ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "examples" / "pilot_nicos.toml"
PASSWORD = "peer-secret"
# the peer's sample two-theta stops short of tasai's a4 limits (+-130): points at |a4| in (110, 130] are
# reachable for the planner's model and refused by NICOS - the instrument has the last word
PEER_LIMITS = {"stt": (-110.0, 110.0)}


def _cfg(*overrides):
    from tasai.config import load_config
    cfg, _ = load_config(str(PILOT), list(overrides))
    return cfg


def _unavailable(msg):
    # CI sets TASAI_REQUIRE_NICOS_PEER=1: there a peer that cannot be built is a failure, not a skip
    (pytest.fail if os.environ.get("TASAI_REQUIRE_NICOS_PEER") == "1" else pytest.skip)(msg)


@pytest.fixture(scope="session")
def peer(tmp_path_factory):
    try:
        py, root = nicospeer.build_env(log=lambda s: print(s, file=sys.stderr))
    except nicospeer.PeerUnavailable as exc:
        _unavailable(f"NICOS test peer cannot be built: {exc}")
    p = nicospeer.NicosPeer(py, root, tmp_path_factory.mktemp("nicos-peer"), _cfg(), password=PASSWORD,
                            limits=PEER_LIMITS)
    try:
        p.start()
    except nicospeer.PeerUnavailable as exc:
        p.stop()
        _unavailable(f"NICOS test peer cannot be started: {exc}")
    saved = {k: os.environ.get(k) for k in ("NICOS_ROOT", "TASAI_NICOS_PASSWORD")}
    os.environ["NICOS_ROOT"] = str(root)
    os.environ["TASAI_NICOS_PASSWORD"] = PASSWORD
    try:
        yield p
    finally:
        p.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _overrides(peer, *more):
    return [f"instrument.options.port={peer.daemon_port}", *more]


def _driver(peer, *more):
    from tasai_plugins.instruments.nicos import NicosTAS
    cfg = _cfg(*_overrides(peer, *more))
    return NicosTAS(cfg.instrument, window=cfg.window)


def _req(i, h, k, l, E, t=0.5, run="t"):
    from tasai.messages import MeasurementRequest, Provenance
    return MeasurementRequest(id=f"{run}-{i:05d}", seq=i, run_id=run, h=h, k=k, l=l, E=E, count_time=t,
                              provenance=Provenance(phase="grid", policy="test"))


def _scans_for(peer, rid):
    return [s for s in peer.scans() if s["info"] == f"tasai {rid}"]


def test_measure_reads_back_from_nicos(peer):
    d = _driver(peer)
    try:
        n0 = len(peer.oracle.calls)
        m = d.measure(_req(1, 0.8, 0.8, 0.0, 6.0, run="rb"))
        # positions are NICOS's read-back, counts are what NICOS's detector counted (one oracle call)
        assert abs(m.h - 0.8) < 1e-3 and abs(m.k - 0.8) < 1e-3 and abs(m.E - 6.0) < 1e-2
        assert len(peer.oracle.calls) == n0 + 1
        assert m.counts == peer.oracle.calls[-1]["counts"]
        assert m.count_time == pytest.approx(0.5)
        assert m.move_time > 0.1                     # real motors moved (from the start point)
        assert m.source["system"] == "nicos" and m.source["scan"] >= 1
        scans = _scans_for(peer, "rb-00001")
        assert len(scans) == 1 and scans[0]["number"] == m.source["scan"] and len(scans[0]["rows"]) == 1
        # the NICOS motor read-back is tasai's a1..a6 (the peer's psi zero matches tasai's a3)
        ang = d.model.angles(np.array([[m.h, m.k, m.l]]), np.array([m.E]))
        for a in ("a1", "a2", "a3", "a4", "a5", "a6"):
            assert m.angles[a] == pytest.approx(float(ang[a][0]), abs=0.01), a
        # a repeated id is the stored measurement, not a new count
        assert d.measure(_req(1, 0.8, 0.8, 0.0, 6.0, run="rb")) == m
        assert len(peer.oracle.calls) == n0 + 1
    finally:
        d.close()


def test_point_outside_nicos_limits_is_refused_with_nicos_reason(peer):
    from tasai.errors import RequestRefused
    d = _driver(peer)
    try:
        before = d.position()
        n0 = len(peer.oracle.calls)
        # Q=(2.2,2.2,0), E=5 needs a4 = -116 deg: inside tasai's limits, outside NICOS's stt limits
        assert d.model.reachable(np.array([[2.2, 2.2, 0.0]]), np.array([5.0])).ok[0]
        with pytest.raises(RequestRefused) as ei:
            d.measure(_req(1, 2.2, 2.2, 0.0, 5.0, run="lim"))
        reason = ei.value.reason
        print("refusal:", reason)
        assert reason.startswith("NICOS") and "outside limits for stt" in reason
        assert len(peer.oracle.calls) == n0 and not _scans_for(peer, "lim-00001")   # nothing counted
        after = d.position()
        assert np.allclose(before.as_tuple(), after.as_tuple(), atol=1e-3)        # nothing moved
        # the driver goes on
        m = d.measure(_req(2, 0.9, 0.9, 0.0, 8.0, run="lim"))
        assert abs(m.h - 0.9) < 1e-3
    finally:
        d.close()


def _in_thread(fn):
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as exc:  # handed to the test
            out["error"] = exc
    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th, out


def _wait(cond, what, timeout=60.0):
    t0 = time.time()
    while not cond():
        if time.time() - t0 > timeout:
            pytest.fail(f"{what} not reached within {timeout:.0f} s")
        time.sleep(0.02)


@pytest.mark.parametrize("moment", ["reply", "count"])
def test_kill9_daemon_mid_request_counts_exactly_once(peer, moment):
    """kill -9 the daemon at a chosen moment of a request, restart it: the driver waits, reads NICOS's scan
    files and either recovers the finished count ("reply": counted, reply lost) or sends it again ("count":
    killed while counting - no data row, nothing was counted)."""
    d = _driver(peer)
    rid = f"k9{moment}-00001"
    try:
        n0, f0 = len(peer.oracle.calls), len(peer.scanfiles())
        peer.hold(moment)
        th, out = _in_thread(lambda: d.measure(_req(1, 0.7, 0.7, 0.0, 9.0, run=f"k9{moment}")))
        _wait(peer.held, f"the daemon held at {moment!r}")
        t_kill = time.time()
        peer.kill_daemon()
        peer.hold(None)
        time.sleep(1.0)
        peer.start_daemon()
        th.join(180)
        assert not th.is_alive(), "measure did not return after the daemon came back"
        assert "error" not in out, out.get("error")
        m = out["value"]
        print(f"{moment}: back after {time.time() - t_kill:.1f} s; recovered={d.recovered} resent={d.resent} "
              f"scan={m.source['scan']}")
        scans = _scans_for(peer, rid)
        complete = [s for s in scans if s["rows"]]
        assert len(complete) == 1 and complete[0]["number"] == m.source["scan"]
        assert len(peer.oracle.calls) == n0 + 1              # NICOS's detector counted exactly once
        assert m.counts == peer.oracle.calls[-1]["counts"]
        assert abs(m.h - 0.7) < 1e-3 and abs(m.E - 9.0) < 1e-2
        assert d.reconnects == 1
        if moment == "reply":
            assert m.source["recovered"] and d.recovered == 1 and d.resent == 0
            assert len(scans) == 1 and len(peer.scanfiles()) == f0 + 1
        else:
            # the killed count left a scan file without a data row (NICOS writes the header with the first
            # point): that proves nothing was counted, and the request went again
            assert not m.source["recovered"] and d.resent == 1 and d.recovered == 0
            assert len(scans) == 1 and len(peer.scanfiles()) == f0 + 2
        # the driver goes on after the restart
        m2 = d.measure(_req(2, 0.75, 0.75, 0.0, 9.0, run=f"k9{moment}"))
        assert len(_scans_for(peer, f"k9{moment}-00002")) == 1 and m2.counts == peer.oracle.calls[-1]["counts"]
    finally:
        peer.hold(None)
        d.close()


def test_slow_count_beyond_timeout_is_an_error_not_a_hang(peer):
    from tasai_plugins.instruments.nicos import NicosError
    d = _driver(peer, "instrument.options.timeout=3")
    try:
        t0 = time.time()
        with pytest.raises(NicosError) as ei:
            d.measure(_req(1, 0.8, 0.8, 0.0, 7.0, t=30.0, run="slow"))
        took = time.time() - t0
        print(f"slow count: error after {took:.1f} s: {ei.value}")
        assert "timeout=3" in str(ei.value) and took < 20
        m = d.measure(_req(2, 0.8, 0.8, 0.0, 7.5, t=0.5, run="slow"))   # NICOS is usable again
        assert m.count_time == pytest.approx(0.5)
    finally:
        d.close()


def _tasai(args, env_extra=None, timeout=900):
    env = dict(os.environ)
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-m", "tasai", *args], env=env, stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_wrong_password_exits_2_with_one_line(peer, tmp_path):
    r = _tasai(["run", str(PILOT), "--out", str(tmp_path / "run"), "-q", *sum((["--set", o] for o in
                                                                             _overrides(peer)), [])],
               {"TASAI_NICOS_PASSWORD": "wrong"}, timeout=120)
    print(r.stderr)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "refused the login" in lines[0] and "TASAI_NICOS_PASSWORD" in lines[0]
    assert "Traceback" not in r.stderr


def _log(folder):
    recs = [json.loads(line) for line in (Path(folder) / "log.jsonl").read_text().splitlines() if line.strip()]
    return recs


def _measurements(folder):
    return [r["data"] for r in _log(folder) if r["kind"] == "measurement"]


def _exactly_once(peer, ms, calls):
    """Every measurement has exactly one complete NICOS scan file, and NICOS counted nothing else."""
    ids = [m["request_id"] for m in ms]
    assert len(ids) == len(set(ids))
    by_info = {}
    for s in peer.scans():
        if s["rows"]:
            by_info.setdefault(s["info"], []).append(s)
    for m in ms:
        files = by_info.get(f"tasai {m['request_id']}", [])
        assert len(files) == 1, (m["request_id"], files)
        assert files[0]["number"] == m["source"]["scan"]
        assert float(files[0]["rows"][0][-1]) == m["counts"]
    assert len(calls) == len(ms)


def _idle(peer):
    """Wait until NICOS has finished every queued script (e.g. one left by a test that failed mid-run), so
    the oracle's count of detector calls starts clean: scripts queue, so an empty one done means idle."""
    _driver(peer).close()


def _pilot(peer, folder, seed=0, name="pilot_nicos"):
    """Run the pilot through NICOS; check exactly-once and read-back; return its figures."""
    cfg = _cfg()
    _idle(peer)
    n0 = len(peer.oracle.calls)
    t0 = time.time()
    # a run name of its own: request ids (and so NICOS's scan-file info) never collide between tests
    r = _tasai(["run", str(PILOT), "--out", str(folder), "--seed", str(seed), "-q",
                *sum((["--set", o] for o in _overrides(peer, f"run.name={name}")), [])])
    wall = time.time() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((folder / "summary.json").read_text())
    ms = _measurements(folder)
    _exactly_once(peer, ms, peer.oracle.calls[n0:])
    for m in ms:          # NICOS's read-back, close to what was asked
        req = m["source"]["requested"]
        assert np.allclose([m["h"], m["k"], m["l"]], req[:3], atol=1e-3) and abs(m["E"] - req[3]) < 1e-2
        assert m["source"]["system"] == "nicos" and m["angles"] is not None
    truth = cfg.instrument.truth.params
    m4 = s["models"]["M4"]["params"]
    pred = np.array([m["source"]["predicted_move_time"] for m in ms if m["source"]["move_time_measured"]])
    meas = np.array([m["move_time"] for m in ms if m["source"]["move_time_measured"]])
    return {"seed": seed, "n": len(ms), "wall": wall, "summary": s, "m4": m4, "truth": truth,
            "pull": {k: abs(m4[k]["value"] - truth[k]) / m4[k]["stderr"] for k in ("J1", "J2", "D")},
            "pred": float(pred.sum()), "meas": float(meas.sum()), "n_moves": len(meas),
            "ratio_total": float(pred.sum() / meas.sum()), "ratio_median": float(np.median(pred / np.maximum(meas, 1e-9)))}


def test_pilot_through_nicos(peer, tmp_path):
    """The pilot (seed -> discovery -> physics) through the NICOS daemon: M4 decisive, parameters within 3
    sigma of the truth, every point NICOS's read-back; the planner's move-time model against NICOS's motors."""
    f = _pilot(peer, tmp_path / "pilot")
    s, m4 = f["summary"], f["m4"]
    lines = [f"pilot through NICOS: {f['n']} measurements, wall {f['wall']:.0f} s, leader {s['leader']}, "
             f"decisive {s['decisive']}, evidence ratio {s['evidence_ratio']:.3g}",
             "posterior " + ", ".join(f"{k}={v['posterior']:.3g}" for k, v in s["models"].items())]
    for k in ("J1", "J2", "D"):
        lines.append(f"  {k} = {m4[k]['value']:.4f} +- {m4[k]['stderr']:.4f}  (truth {f['truth'][k]}, "
                     f"{f['pull'][k]:.2f} sigma)")
    lines.append(f"move time: NICOS {f['meas']:.1f} s over {f['n_moves']} moves, planner predicted {f['pred']:.1f} s; "
                 f"predicted/measured = {f['ratio_total']:.3f} (total), {f['ratio_median']:.3f} (median per move)")
    lines.append(f"science {s['time']['science_s']:.0f} s, moves {s['time']['move_s']:.0f} s (instrument clock)")
    print("\n" + "\n".join(lines))
    (Path(os.environ.get("TASAI_NICOS_REPORT", tmp_path / "report.txt"))).write_text("\n".join(lines) + "\n")
    assert s["leader"] == "M4" and s["decisive"]
    assert all(v <= 3 for v in f["pull"].values()), f["pull"]
    assert 0.5 < f["ratio_total"] < 2.0


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_pilot_through_nicos_seeds(peer, tmp_path):
    """Seeds 0-4 of the pilot through NICOS (~3 min each; slow: not in CI's nicos step): k/n decisive M4
    within 3 sigma, medians of wall time and move-time ratio."""
    rows = [_pilot(peer, tmp_path / f"s{seed}", seed, name="pilot_nicos_seeds") for seed in range(5)]
    ok = [r["summary"]["leader"] == "M4" and r["summary"]["decisive"] and max(r["pull"].values()) <= 3 for r in rows]
    lines = [f"seed {r['seed']}: leader {r['summary']['leader']} decisive {r['summary']['decisive']} "
             f"max pull {max(r['pull'].values()):.2f} sigma, wall {r['wall']:.0f} s, "
             f"move ratio {r['ratio_total']:.3f}" for r in rows]
    lines.append(f"M4 decisive within 3 sigma: {sum(ok)}/{len(ok)}; median wall {np.median([r['wall'] for r in rows]):.0f} s; "
                 f"median predicted/measured move time {np.median([r['ratio_total'] for r in rows]):.3f}")
    print("\n" + "\n".join(lines))
    (Path(os.environ.get("TASAI_NICOS_REPORT", tmp_path / "report.txt"))).write_text("\n".join(lines) + "\n")
    assert sum(ok) == len(ok)


def test_kill9_daemon_mid_run_every_measurement_exactly_once(peer, tmp_path):
    """tasai run through NICOS; kill -9 the daemon after the 8th measurement and restart it a second later:
    the run finishes and every measurement is in the log exactly once and in NICOS exactly once."""
    out = tmp_path / "k9run"
    _idle(peer)
    n0 = len(peer.oracle.calls)
    args = [sys.executable, "-m", "tasai", "run", str(PILOT), "--out", str(out), "--seed", "1", "-q",
            *sum((["--set", o] for o in _overrides(peer, "run.budget=20", "run.name=pilot_nicos_k9")), [])]
    p = subprocess.Popen(args, env=dict(os.environ), cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        def n_measured():
            try:
                return sum(1 for line in (out / "log.jsonl").read_text().splitlines() if '"measurement"' in line)
            except OSError:
                return 0
        _wait(lambda: n_measured() >= 8 or p.poll() is not None, "8 measurements", timeout=300)
        assert p.poll() is None, p.stderr.read()[-2000:]
        time.sleep(0.3)                       # land inside the next request (a move or a count)
        peer.kill_daemon()
        killed_at = n_measured()
        time.sleep(1.0)
        peer.start_daemon()
        stdout, stderr = p.communicate(timeout=600)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, stderr[-3000:]
    ms = _measurements(out)
    run_files = [f for f in peer.scans() if (f["info"] or "").startswith("tasai pilot_nicos_k9-s1-")]
    empty = sum(1 for f in peer.scans() if f["info"] is None)
    print(f"\nkill -9 at {killed_at} measurements; run finished with {len(ms)}; daemon starts {peer.daemon_starts}; "
          f"recovered from a scan file: {sum(1 for m in ms if m['source']['recovered'])}; scan files of this run "
          f"{len(run_files)}, killed counts (file without data) in the session {empty}")
    assert len(ms) == 20
    _exactly_once(peer, ms, peer.oracle.calls[n0:])


def test_monitor_preset(peer):
    """preset = "mon": the request's count time becomes a monitor preset (monitor_rate); the count time is
    the one NICOS's detector reports."""
    d = _driver(peer, "instrument.options.preset=mon", "instrument.options.monitor_rate=1000")
    try:
        m = d.measure(_req(1, 0.85, 0.85, 0.0, 10.0, t=0.7, run="mon"))
        assert m.source["values"]["mon"] == 700 and m.count_time == pytest.approx(0.7)
        assert m.counts == peer.oracle.calls[-1]["counts"] and peer.oracle.calls[-1]["t"] == pytest.approx(0.7)
    finally:
        d.close()


def test_run_logs_nicos_refusals_and_goes_on(peer, tmp_path):
    """A window reaching past NICOS's stt limits (but inside tasai's model): the point NICOS refuses is in
    the run log as a refusal with NICOS's reason and the stt limits it showed, nothing was counted for it, the
    planner drops every candidate beyond those limits (it was 18 refusals of 48 requests before it learnt them),
    and the run finishes."""
    out = tmp_path / "limits"
    _idle(peer)
    n0 = len(peer.oracle.calls)
    r = _tasai(["run", str(PILOT), "--out", str(out), "-q", *sum((["--set", o] for o in _overrides(
        peer, "run.name=pilot_nicos_limits", "run.budget=30", "window.h_max=2.4")), [])])
    assert r.returncode == 0, r.stderr[-3000:]
    recs = _log(out)
    refusals = [x["data"] for x in recs if x["kind"] == "refusal"]
    ms = [x["data"] for x in recs if x["kind"] == "measurement"]
    print(f"\n{len(refusals)} refused by NICOS, {len(ms)} measured; first: {refusals[0]['reason'] if refusals else None}")
    assert refusals and all("outside limits for stt" in x["reason"] for x in refusals)
    assert len(refusals) == 1 and refusals[0]["limits"] == {"a4": [-110.0, 110.0]}, refusals
    warns = [x["data"]["data"] for x in recs if x["kind"] == "event" and x["data"]["type"] == "warning"]
    assert any(w.get("event") == "candidates_excluded" and "a4 in [-110, 110]" in w["detail"] for w in warns)
    assert not {x["request_id"] for x in refusals} & {m["request_id"] for m in ms}
    assert len(ms) == 30
    _exactly_once(peer, ms, peer.oracle.calls[n0:])
    assert not any(s["info"] == f"tasai {x['request_id']}" for s in peer.scans() for x in refusals)


def test_nicos_driver_under_instrument_serve(peer, tmp_path):
    """The NICOS driver hosted by `tasai instrument serve` (the instrument host next to NICOS), a planner in
    another process with a truth-free config on the bus: every measurement is NICOS's, counted exactly once."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    sets = sum((["--set", o] for o in _overrides(peer, "run.name=pilot_nicos_served", "run.budget=15")), [])
    _idle(peer)
    n0 = len(peer.oracle.calls)
    host = subprocess.Popen([sys.executable, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", ep,
                             "--no-stdin", *sets], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, env=dict(os.environ))
    try:
        line = host.stdout.readline()
        assert line.startswith("READY instrument"), (line, host.stderr.read() if host.poll() is not None else "")
        assert "driver=nicos" in line
        # the planner drops the config's [instrument.truth] (the peer's oracle reads it) before planning
        r = _tasai(["run", str(PILOT), "--out", str(tmp_path / "served"), "-q", "--connect", ep, *sets])
        assert r.returncode == 0, r.stderr[-3000:]
    finally:
        host.terminate()
        try:
            host.wait(60)
        except subprocess.TimeoutExpired:
            host.kill()
    ms = _measurements(tmp_path / "served")
    assert len(ms) == 15 and all(m["source"]["system"] == "nicos" for m in ms)
    _exactly_once(peer, ms, peer.oracle.calls[n0:])
