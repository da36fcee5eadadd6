"""Distributed runs: instrument host, auditor host and planner as separate OS processes on loopback.

* kill -9 of the instrument host mid-run and restart: every measurement arrives exactly once and the run
  is identical to an uninterrupted embedded one (the restarted host gets the planner's view and the
  simulated instrument's noise comes from the run seed's noise stream and seq);
* the ``tasai instrument serve`` command: READY line, clean exit on SIGTERM and on stdin EOF;
* the three-process pilot (instrument, auditor, planner) matches the embedded run with the same seed, and a
  ``tasai watch --plain`` attached to the hub shows the phases, batches, posterior/leader and measurements;
* kill -9 of the auditor host mid-run and restart: the decisions while it is dead are the planner's
  deterministic fallback (recorded ``fallback=True``), the restarted host decides the rest, every
  measurement is logged exactly once and the measurements equal the embedded run.

The short pilot (budget 40, shortened discovery) keeps the default suite fast; the full pilot is ``slow``.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from killing import kill_when

from tasai.config import BusConfig, load_config
from tasai.messages import MeasurementRequest, Provenance

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "tasai" / "configs" / "pilot.toml"
PY = sys.executable


def _shm() -> set[str]:
    try:
        return {f for f in os.listdir("/dev/shm") if "zenoh" in f or f.endswith(".zenoh")}
    except OSError:
        return set()


def _serve_cmd(ep: str, run_id: str, *extra: str) -> list[str]:
    return [PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", ep, "--run-id", run_id, *extra]


def _requests(model, run_id: str, n: int) -> list[MeasurementRequest]:
    """n reachable points on the pilot cut (H, H, 0), spread in H and E."""
    H = np.linspace(0.55, 1.65, 4 * n)
    E = 2.0 + (np.arange(4 * n) * 7.3) % 26.0
    hkl = np.stack([H, H, np.zeros_like(H)], axis=1)
    ok = np.asarray(model.reachable(hkl, E).ok)
    idx = np.flatnonzero(ok)[:: 2][:n]
    assert len(idx) == n, "not enough reachable pilot points"
    return [MeasurementRequest(id=f"{run_id}-{i:05d}", seq=i, run_id=run_id, h=float(H[j]), k=float(H[j]), l=0.0,
                               E=float(E[j]), count_time=60.0, provenance=Provenance(phase="grid", policy="test"))
            for i, j in enumerate(idx)]


def _pilot_driver(seed: int = 0):
    from tasai.run.controller import build_instrument
    cfg, _ = load_config(PILOT, [f"run.seed={seed}"])
    return build_instrument(cfg)


def test_instrument_serve_ready_and_clean_exit(procs, tcp_endpoint):
    shm0 = _shm()
    p = procs.start(_serve_cmd(tcp_endpoint, "cli-1"))
    line = procs.read_ready(p)
    assert line.startswith("READY instrument run=cli-1 listen=" + tcp_endpoint), line
    p.stdin.close()                         # end of stdin -> clean exit
    assert p.wait(10) == 0
    assert "stdin EOF" in p.stderr.read()
    p = procs.start(_serve_cmd("tcp/127.0.0.1:0", "cli-2"))
    line = procs.read_ready(p)
    port = int(line.split("listen=tcp/127.0.0.1:")[1].split()[0])   # port 0 -> the real port is reported
    assert port > 0
    p.send_signal(signal.SIGTERM)
    assert p.wait(10) == 0
    assert "SIGTERM" in p.stderr.read()
    # bad input: one line, exit 2
    r = subprocess.run([PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", "tcp/localhost"],
                       capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert r.returncode == 2 and "bus.listen[0]" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert _shm() - shm0 == set()


def test_kill9_instrument_mid_run_every_measurement_exactly_once(procs, tcp_endpoint):
    from tasai.run.bus import Bus, RemoteInstrument, embedded_pair
    shm0 = _shm()
    run_id = "kill-1"
    n, kill_after = 24, 8
    ref_driver = _pilot_driver(0)
    reqs = _requests(ref_driver.model, run_id, n)
    # the reference: the same requests through the embedded bus, no fault
    emb, close = embedded_pair(ref_driver, run_id=run_id)
    try:
        reference = [emb.measure(r) for r in reqs]
    finally:
        close()

    cmd = _serve_cmd(tcp_endpoint, run_id)
    first = procs.start(cmd)
    procs.read_ready(first)
    got: list = []
    events: list[tuple[str, dict]] = []
    reached = threading.Event()
    restarted: list = []
    errors: list = []

    def killer():
        try:
            reached.wait(60)
            first.send_signal(signal.SIGKILL)      # kill -9, whatever it is doing
            first.wait(10)
            threading.Event().wait(0.3)            # real outage: the planner must pause, not fail
            second = procs.start(cmd)
            restarted.append(second)
            procs.read_ready(second)
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    with Bus(BusConfig(timeout=10.0, reconnect_timeout=60.0), run_id, connect=[tcp_endpoint]) as bus:
        ri = RemoteInstrument(bus, ref_driver.model, on_event=lambda k, d: events.append((k, d)))
        for r in reqs:
            got.append(ri.measure(r))
            if len(got) == kill_after:
                reached.set()
    th.join(30)
    assert not errors, errors
    assert [m.request_id for m in got] == [r.id for r in reqs]          # nothing lost, nothing duplicated
    assert got == reference                                             # identical to the uninterrupted run
    kinds = [k for k, _ in events]
    assert kinds.count("instrument_lost") == 1 and kinds.count("instrument_back") == 1, events
    assert ri.outages == 1
    second = restarted[0]
    second.stdin.close()
    assert second.wait(10) == 0
    stats = json.loads(second.stderr.read().strip().splitlines()[-1])
    # the restarted host counted exactly what the planner had not received before the kill
    lost_at = next(d["seq"] for k, d in events if k == "instrument_lost")
    assert stats["counted"] == n - lost_at
    assert first.returncode == -signal.SIGKILL
    assert _shm() - shm0 == set()


def test_hung_instrument_is_seen_through_the_lease_and_resumes(procs, tcp_endpoint):
    """SIGSTOP (a hung host, socket left open): the planner sees it lost when the lease expires, pauses,
    and after SIGCONT continues with the same host instance (no resync, nothing counted twice)."""
    from tasai.run.bus import Bus, RemoteInstrument
    run_id = "hang-1"
    n = 12
    ref_driver = _pilot_driver(0)
    reqs = _requests(ref_driver.model, run_id, n)
    reference = [ref_driver.measure(r) for r in reqs]
    host = procs.start(_serve_cmd(tcp_endpoint, run_id, "--set", "bus.lease=0.5"))
    procs.read_ready(host)
    events: list = []
    got: list = []
    reached = threading.Event()

    def hang():
        reached.wait(60)
        host.send_signal(signal.SIGSTOP)
        threading.Event().wait(2.0)       # longer than the 0.5 s lease
        host.send_signal(signal.SIGCONT)

    th = threading.Thread(target=hang, daemon=True)
    th.start()
    try:
        with Bus(BusConfig(timeout=10.0, lease=0.5, reconnect_timeout=60.0), run_id, connect=[tcp_endpoint]) as bus:
            ri = RemoteInstrument(bus, ref_driver.model, on_event=lambda k, d: events.append((k, d)))
            for r in reqs:
                got.append(ri.measure(r))
                if len(got) == 4:
                    reached.set()
            instance = ri.instance
    finally:
        th.join(10)
        if host.poll() is None:
            host.send_signal(signal.SIGCONT)
    assert got == reference
    assert [k for k, _ in events] == ["instrument_lost", "instrument_back"], events
    assert events[1][1]["instance"] == instance          # the same process came back: no resync needed
    host.stdin.close()
    assert host.wait(10) == 0
    stats = json.loads(host.stderr.read().strip().splitlines()[-1])
    assert stats["counted"] == n                          # every request counted exactly once


def test_authenticated_host_cli_refuses_wrong_password_and_never_prints_secrets(procs, tcp_endpoint, tmp_path):
    from tasai.run.bus import Bus, BusError, RemoteInstrument
    users = tmp_path / "users.txt"
    users.write_text("planner:Plan-Secret-42\n")
    host = procs.start(_serve_cmd(tcp_endpoint, "auth-1", "--set", f'bus.users_file="{users}"'))
    ready = procs.read_ready(host)
    assert "auth=usrpwd" in ready
    driver = _pilot_driver(0)
    req = _requests(driver.model, "auth-1", 1)[0]
    bad = BusConfig(user="planner", password_env="TASAI_T_PW", timeout=0.5)
    os.environ["TASAI_T_PW"] = "not-the-password"
    try:
        with pytest.raises(BusError, match="could not connect"):
            Bus(bad, "auth-1", connect=[tcp_endpoint])
        os.environ["TASAI_T_PW"] = "Plan-Secret-42"
        with Bus(bad.model_copy(update={"timeout": 10.0}), "auth-1", connect=[tcp_endpoint]) as bus:
            m = RemoteInstrument(bus, driver.model).measure(req)
        assert m.request_id == req.id
    finally:
        os.environ.pop("TASAI_T_PW", None)
    host.stdin.close()
    assert host.wait(10) == 0
    out, err = host.stdout.read(), host.stderr.read()
    stats = json.loads(err.strip().splitlines()[-1])
    assert stats["counted"] == 1
    assert "Plan-Secret-42" not in ready + out + err


def test_simulated_tas_host_refuses_bad_requests_over_the_wire_and_nothing_moves(procs, tcp_endpoint):
    from tasai.run.bus import Bus, RemoteInstrument
    from tasai.errors import RequestRefused
    run_id = "refuse-1"
    host = procs.start(_serve_cmd(tcp_endpoint, run_id))
    procs.read_ready(host)
    driver = _pilot_driver(0)
    good = _requests(driver.model, run_id, 2)
    with Bus(BusConfig(timeout=10.0), run_id, connect=[tcp_endpoint]) as bus:
        ri = RemoteInstrument(bus, driver.model)
        ri.measure(good[0])
        before = json.loads(bus.query(bus.keys.state, None, 5.0)[1])
        raw = json.loads(good[1].model_dump_json())
        for text in ("[]", json.dumps({**raw, "E": "NaN"}), json.dumps({**raw, "count_time": 0})):
            enc, reply = bus.query(bus.keys.request, text, 5.0, attachment=ri._token, verify=True)
            assert enc == "refusal" and "measurement-request" in json.loads(reply)["reason"]
        # without the run's lease secret a request is not even read
        enc, reply = bus.query(bus.keys.request, json.dumps(raw), 5.0, verify=True)
        assert enc == "refusal" and "lease" in json.loads(reply)["reason"]
        bad = [good[1].model_copy(update={"E": 500.0}),                               # energy limits
               good[1].model_copy(update={"h": 1.0, "k": 0.2}),                        # off the (H, H, 0) cut
               good[1].model_copy(update={"count_time": 99999.0})]                     # count-time bounds
        bad = [r.model_copy(update={"id": f"{run_id}-bad{i}", "seq": 100 + i}) for i, r in enumerate(bad)]
        reasons = []
        for r in bad:
            with pytest.raises(RequestRefused) as ei:
                ri.measure(r)
            reasons.append(ei.value.reason)
        assert all(reasons), reasons
        after = json.loads(bus.query(bus.keys.state, None, 5.0)[1])
        assert after["position"] == before["position"] and after["clock"] == before["clock"]
        assert ri.measure(good[1]).request_id == good[1].id       # the host still serves good requests
    host.stdin.close()
    assert host.wait(10) == 0
    stats = json.loads(host.stderr.read().strip().splitlines()[-1])
    assert stats["counted"] == 2 and stats["refused"] == 7, stats


def _audit_request(run_id: str):
    from tasai.messages import AuditRequest, CandidateMenu, MenuItem
    items = [MenuItem(id=f"D{i:02d}", h=0.8 + 0.1 * i, k=0.8 + 0.1 * i, l=0.0, E=6.0 + 2 * i, family="midzone",
                      move_time=12.0, G={"M2": 0.5 * i}, score=1.0 + 0.2 * i, sigma=0.4,
                      predicted={"M4": 3.0, "M2": 2.0}, is_falsification_probe=(i == 2)) for i in range(4)]
    return AuditRequest(run_id=run_id, batch=3, batch_size=5, n_measurements=40, budget=90, max_inject=2,
                        allowed_modes=["physics", "loggp_active"], last_mode="physics", points_since_loggp=8,
                        posterior={"M4": 0.7, "M2": 0.3}, entropy=0.61, margin=0.4, coverage=0.05,
                        ambiguity="M4 leads M2", window={"H": [0.5, 1.7], "E": [0.5, 30.0]}, recent=[],
                        menu=CandidateMenu(id="m3", batch=3, leader="M4", competitors=["M2"], items=items))


def test_auditor_serve_decides_remotely_and_a_dead_host_falls_back(procs, tcp_endpoint):
    from tasai.run.bus import Bus, RemoteAuditor
    from tasai.plugins import Registry
    run_id = "aud-1"
    host = procs.start([PY, "-m", "tasai", "auditor", "serve", str(PILOT), "--listen", tcp_endpoint, "--run-id",
                        run_id, "--set", 'audit.auditor="max_disagreement"'])
    assert "auditor=max_disagreement" in procs.read_ready(host)
    reg = Registry()
    local = reg.create("auditor", "max_disagreement")
    fallback = reg.create("auditor", "none")
    req = _audit_request(run_id)
    with Bus(BusConfig(timeout=10.0), run_id, connect=[tcp_endpoint]) as bus:
        ra = RemoteAuditor(bus, fallback, timeout=10.0)
        d = ra.decide(req)
        expected = local.decide(req)
        assert not d.fallback and d == expected and d.inject_ids, d
        host.send_signal(signal.SIGKILL)
        host.wait(10)
        d2 = ra.decide(req)
        # whether the host's liveliness token is already gone when the next decision is asked for depends on
        # how fast zenoh notices the dropped link; either way the planner falls back, and says why
        assert d2.fallback and ("not alive" in d2.fallback_reason or "no reply" in d2.fallback_reason), d2
        assert d2.model_copy(update={"fallback": False, "fallback_reason": None}) == fallback.decide(req)


def _run_cli(args, cwd, env=None, timeout=300):
    e = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    e.update(env or {})
    return subprocess.run([PY, "-m", "tasai", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env=e, stdin=subprocess.DEVNULL)


SHORT = ["run.budget=40", "discovery.grid_points=10", "discovery.max_points=15", "discovery.min_active=3",
         "run.batch_size=5", "audit.auditor=\"max_disagreement\""]
SHORT_BUDGET = 40
FULL = ["audit.auditor=\"max_disagreement\""]     # the pilot as shipped (budget 90), with a deterministic auditor


def _sets(overrides: list[str]) -> list[str]:
    return [a for s in overrides for a in ("--set", s)]


_NONCE = re.compile(r"^(.*)-[0-9a-f]{16}-(\d{5})$")


def _records(folder: Path, kind: str) -> list[dict]:
    """The records of ``kind``, request ids without the run nonce a distributed run puts in them
    (``R-NONCE-SEQ`` -> ``R-SEQ``), so a distributed run compares with an embedded one."""
    from tasai.data.runlog import read_records
    out = []
    for r in read_records(folder):
        if r["kind"] != kind:
            continue
        d = dict(r["data"])
        for k in ("id", "request_id"):
            if isinstance(d.get(k), str):
                d[k] = _NONCE.sub(r"\1-\2", d[k])
        out.append(d)
    return out


@pytest.fixture(scope="module")
def embedded_run(tmp_path_factory):
    """``embedded_run(overrides)`` -> the folder of the embedded (one-process) run, made once per module."""
    made: dict[tuple[str, ...], Path] = {}

    def get(overrides: list[str]) -> Path:
        key = tuple(overrides)
        if key not in made:
            out = tmp_path_factory.mktemp("embedded") / "run"
            r = _run_cli(["run", str(PILOT), "--out", str(out), "-q", *_sets(overrides)], cwd=out.parent)
            assert r.returncode == 0, r.stderr[-3000:]
            made[key] = out
        return made[key]
    return get


def _stats_line(p) -> dict:
    """The JSON stats line a host prints on stderr at a clean exit (stdin EOF)."""
    p.stdin.close()
    assert p.wait(15) == 0
    return json.loads(p.stderr.read().strip().splitlines()[-1])


def _check_exactly_once(meas: list[dict], budget: int) -> None:
    assert len(meas) == budget
    assert [m["seq"] for m in meas] == list(range(budget))
    assert len({m["request_id"] for m in meas}) == budget


def _three_process_pilot(procs, tcp_endpoint, tmp_path, embedded_run, overrides: list[str], budget: int) -> None:
    shm0 = _shm()
    ref = embedded_run(overrides)
    sets = _sets(overrides)
    run_id = "pilot-s0"
    inst = procs.start([PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", tcp_endpoint, *sets])
    assert f"run={run_id}" in procs.read_ready(inst)
    aud = procs.start([PY, "-m", "tasai", "auditor", "serve", str(PILOT), "--connect", tcp_endpoint, *sets])
    assert "READY auditor" in procs.read_ready(aud)
    watch = procs.start([PY, "-m", "tasai", "watch", "--connect", tcp_endpoint, "--run-id", run_id, "--plain",
                         "--timeout", "20"])
    assert procs.read_ready(watch, marker="WATCHING").startswith(f"WATCHING run={run_id}")
    dist = _run_cli(["run", str(PILOT), "--out", str(tmp_path / "dist"), "-q", "--connect", tcp_endpoint, *sets],
                    cwd=tmp_path)
    assert dist.returncode == 0, dist.stderr[-3000:]
    a, b = _records(ref, "measurement"), _records(tmp_path / "dist", "measurement")
    _check_exactly_once(b, budget)
    assert a == b                                       # the same result as the embedded run, seed for seed
    audits = _records(tmp_path / "dist", "audit")
    assert audits and not any(r["decision"]["fallback"] for r in audits)     # every decision came from the host
    assert [r["decision"] for r in audits] == [r["decision"] for r in _records(ref, "audit")]
    inst_stats, aud_stats = _stats_line(inst), _stats_line(aud)
    assert inst_stats["counted"] == budget
    assert aud_stats["decisions"] == len(audits)
    # the operator's view: phases, batches with posterior and leader, the measurements as they arrive
    out, err = watch.communicate(timeout=30)
    assert watch.returncode == 0, err[-2000:]
    lines = out.splitlines()
    planned = [ln for ln in lines if ln.startswith("event batch_planned")]
    last = [e for e in _records(tmp_path / "dist", "event") if e["type"] == "batch_planned"][-1]["data"]
    assert planned and f"leader={last['leader']}" in planned[-1] and "posterior " + last["leader"] in planned[-1]
    assert f"batch={last['batch']}" in planned[-1]
    # every batch was queued (its planned points) before it was measured
    queued = [ln for ln in lines if ln.startswith("event batch_queued")]
    assert len(queued) == len(planned) and all("; queued " in ln for ln in queued)
    assert any(ln.startswith("event phase_changed") and "phase=physics" in ln for ln in lines)
    assert sum(ln.startswith("measured #") for ln in lines) == budget
    assert any(ln.startswith(f"measured #{budget - 1} ") for ln in lines)
    assert any(ln.startswith("event run_finished") for ln in lines)
    assert _shm() - shm0 == set()


@pytest.mark.timeout(180)
@pytest.mark.slow  # ~50 s: four processes and an embedded reference run
def test_three_processes_short_pilot_matches_embedded_and_watch_sees_it(procs, tcp_endpoint, tmp_path,
                                                                        embedded_run):
    _three_process_pilot(procs, tcp_endpoint, tmp_path, embedded_run, SHORT, SHORT_BUDGET)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_three_processes_full_pilot_matches_embedded(procs, tcp_endpoint, tmp_path, embedded_run):
    _three_process_pilot(procs, tcp_endpoint, tmp_path, embedded_run, FULL, 90)


@pytest.mark.timeout(180)
@pytest.mark.slow  # ~50 s: three processes and fake LLM servers
def test_llm_committee_on_the_auditor_host_with_its_keys(procs, tcp_endpoint, tmp_path, monkeypatch):
    """The committee runs on the auditor host, the only process with the API keys, against loopback Anthropic,
    OpenAI and Gemini servers; the planner's run log holds every decision and every LLM call record (prompt,
    reply, provider, model, latency) the host made, as an embedded committee's log would."""
    from llm_servers import FAKE_KEYS, LLMServer, Reply, committee_members, without_keys

    def first_row(api, body):
        ids = re.findall(r"(D\d{2}) \| ", json.dumps(body))
        return Reply(json.dumps({"mode": "physics", "inject_ids": ids[:1], "reason": "the planner's top row"}))
    keys = dict(FAKE_KEYS)
    without_keys(monkeypatch, tmp_path)  # neither the planner nor the instrument host has a key
    servers = [LLMServer(first_row) for _ in range(3)]
    try:
        members = committee_members(*servers)
        overrides = [o for o in SHORT if not o.startswith("audit.auditor")] + [
            'audit.auditor="llm_committee"', f"audit.committee.members=[{members}]", "audit.committee.timeout=10"]
        sets = _sets(overrides)
        inst = procs.start([PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", tcp_endpoint, *sets])
        procs.read_ready(inst)
        aud = procs.start([PY, "-m", "tasai", "auditor", "serve", str(PILOT), "--connect", tcp_endpoint, *sets],
                          env=keys)
        assert "auditor=llm_committee" in procs.read_ready(aud)
        dist = _run_cli(["run", str(PILOT), "--out", str(tmp_path / "dist"), "-q", "--connect", tcp_endpoint, *sets],
                        cwd=tmp_path)
        assert dist.returncode == 0, dist.stderr[-3000:]
        audits = _records(tmp_path / "dist", "audit")
        events = _records(tmp_path / "dist", "event")
        calls = [e["data"] for e in events if e["type"] == "llm_call"]
        assert audits and not any(a["decision"]["fallback"] for a in audits)
        assert {a["decision"]["provider"] for a in audits} <= {"anthropic", "openai", "gemini"}
        assert len({a["decision"]["provider"] for a in audits}) >= 2          # the decider rotated
        assert len(calls) == 3 * len(audits) and all(c["valid"] and c["latency_s"] > 0 for c in calls)
        assert {c["model"] for c in calls} == {"anthropic-test", "openai-test", "gemini-test"}
        assert all("CANDIDATE MENU" in c["prompt"] and c["reply"] for c in calls)
        assert sum(len(s.requests) for s in servers) == len(calls)
        # the planner needs no key of its own: no auditor warning (the remote auditor has nothing to report)
        assert not [e for e in events if e["type"] == "warning" and e["data"].get("event") == "auditor_unavailable"]
        _check_exactly_once(_records(tmp_path / "dist", "measurement"), SHORT_BUDGET)
    finally:
        for s in servers:
            s.close()


@pytest.mark.timeout(180)
@pytest.mark.slow  # ~50 s: three processes and a restarted auditor host
def test_kill9_auditor_mid_run_falls_back_and_the_restarted_host_takes_over(procs, tcp_endpoint, tmp_path,
                                                                           embedded_run):
    from tasai.run.bus import Bus, Watcher
    from tasai.commands.watch import WatchState
    shm0 = _shm()
    ref = embedded_run(SHORT)
    sets = _sets(SHORT)
    run_id = "pilot-s0"
    inst = procs.start([PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", tcp_endpoint, *sets])
    procs.read_ready(inst)
    aud_cmd = [PY, "-m", "tasai", "auditor", "serve", str(PILOT), "--connect", tcp_endpoint, *sets]
    first = procs.start(aud_cmd)
    procs.read_ready(first)
    seen: list[tuple[str, dict]] = []       # (stage when the test received it, audit event data)
    second = None
    with Bus(BusConfig(timeout=10.0), run_id, connect=[tcp_endpoint]) as wbus:
        w = Watcher(wbus)
        out_dir = tmp_path / "dist"
        with open(tmp_path / "planner.out", "w") as fo, open(tmp_path / "planner.err", "w") as fe:
            planner = subprocess.Popen([PY, "-m", "tasai", "run", str(PILOT), "--out", str(out_dir), "-q",
                                        "--connect", tcp_endpoint, *sets], cwd=tmp_path, stdin=subprocess.DEVNULL,
                                       stdout=fo, stderr=fe,
                                       env=dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1"))
        procs.items.append(planner)              # killed at teardown if the test fails
        stage = "alive"
        view = WatchState(run_id)
        deadline = time.monotonic() + 150
        finished = False
        while not finished and time.monotonic() < deadline:
            item = w.get(0.2)
            if item is None:
                if planner.poll() is not None and w.queue.empty():
                    break
                continue
            view.update(*item)                             # the terminal view of `tasai watch`
            kind, obj = item
            if kind != "event":
                continue
            if obj.type == "run_finished":
                finished = True
            if obj.type != "audit":
                continue
            seen.append((stage, obj.data))
            if stage == "alive" and not obj.data["fallback"]:
                first.send_signal(signal.SIGKILL)          # kill -9 the auditor host mid-run
                first.wait(10)
                stage = "dead"
            elif stage == "dead" and obj.data["fallback"]:
                second = procs.start(aud_cmd)              # restart it once the planner has fallen back
                procs.read_ready(second)
                stage = "restarted"
        rc = planner.wait(60)
    assert rc == 0, (tmp_path / "planner.err").read_text()[-3000:]
    assert first.returncode == -signal.SIGKILL
    assert second is not None, f"the planner never fell back after the kill: {seen}"
    # the planner's log: every measurement exactly once, and the same measurements as the embedded run
    meas = _records(out_dir, "measurement")
    _check_exactly_once(meas, SHORT_BUDGET)
    assert len({r["id"] for r in _records(out_dir, "request")}) == SHORT_BUDGET
    assert meas == _records(ref, "measurement")
    # the audit records: remote decisions, then the fallback while the host was dead, then the new host
    audits = _records(out_dir, "audit")
    flags = "".join("F" if r["decision"]["fallback"] else "R" for r in audits)
    assert re.fullmatch(r"R+F+R+", flags), flags
    for r in audits:
        if r["decision"]["fallback"]:
            assert r["decision"]["fallback_reason"].startswith("remote auditor: "), r["decision"]
    # the fallback is the same deterministic rule: the decisions are those of the embedded run
    strip = {"fallback": False, "fallback_reason": None}
    assert [{**r["decision"], **strip} for r in audits] == [r["decision"] for r in _records(ref, "audit")]
    # what the operator saw over the bus agrees with the log (BLOCK delivery: no audit event lost)
    assert [(d["batch"], d["fallback"]) for _, d in seen] == [(r["batch"], r["decision"]["fallback"]) for r in audits]
    # the operator's terminal view at the end: phase, batch, posterior with the leader, latest measurements
    last = [e for e in _records(out_dir, "event") if e["type"] == "batch_planned"][-1]["data"]
    screen = view.render()
    assert f"phase physics   batch {last['batch']}   measurements {SHORT_BUDGET}/{SHORT_BUDGET}" in screen, screen
    assert f"posterior  P({last['leader']})=" in screen and f"leader {last['leader']}" in screen, screen
    assert f"  #{SHORT_BUDGET - 1:<4} (h,k,l)=" in screen and "planner:" in screen, screen
    # the restarted host decided exactly the trailing remote decisions; the instrument counted each point once
    trailing = len(flags) - flags.rindex("F") - 1
    assert _stats_line(second)["decisions"] == trailing
    assert _stats_line(inst)["counted"] == SHORT_BUDGET
    assert _shm() - shm0 == set()


@pytest.mark.timeout(180)
@pytest.mark.slow  # ~60-110 s: three processes, a kill and a reconnect
def test_planner_killed_and_resumed_reattaches_to_the_running_instrument(procs, tcp_endpoint, tmp_path,
                                                                         embedded_run):
    """kill -9 of the *planner* mid-run; `tasai resume DIR` re-attaches to the same (still running) instrument
    host: nothing is lost or measured twice and the run equals the embedded one."""
    shm0 = _shm()
    ref = embedded_run(SHORT)
    sets = _sets(SHORT)
    inst = procs.start([PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", tcp_endpoint, *sets])
    assert "run=pilot-s0" in procs.read_ready(inst)
    out = tmp_path / "dist"
    e = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    kill_when([PY, "-m", "tasai", "run", str(PILOT), "--out", str(out), "-q", "--connect", tcp_endpoint, *sets], e,
              lambda: (out / "log.jsonl").exists() and len(_records(out, "measurement")) >= 17,
              "measurement 17 of the planner", timeout=120, poll=0.02, cwd=tmp_path)
    n_before = len(_records(out, "measurement"))
    assert 0 < n_before < SHORT_BUDGET
    r = _run_cli(["resume", str(out), "-q"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    got = _records(out, "measurement")
    _check_exactly_once(got, SHORT_BUDGET)
    want = _records(ref, "measurement")
    bad = [(i, {k: (g[k], w[k]) for k in g if g[k] != w[k]}) for i, (g, w) in enumerate(zip(got, want)) if g != w]
    assert not bad, bad[:2]
    stats = _stats_line(inst)
    # the host counted each request once: any in-flight request at the kill was answered from its table
    assert stats["counted"] == SHORT_BUDGET
    assert _shm() - shm0 == set()


def _truth_free_pilot(path: Path) -> Path:
    """The planner's copy of the pilot: the same TOML with its ``[instrument.truth]`` table left out."""
    out, skip = [], False
    for line in PILOT.read_text().splitlines():
        if line.startswith("["):
            head = line.split("#")[0].strip()
            skip = head in ("[truth]", "[instrument.truth]") or head.startswith(("[truth.", "[instrument.truth."))
        if not skip:
            out.append(line)
    path.write_text("\n".join(out) + "\n")
    cfg, raw = load_config(path)
    assert cfg.instrument.truth is None and "truth" not in raw and "truth" not in raw["instrument"]
    return path


@pytest.mark.timeout(400)
def test_planner_with_a_truth_free_config_finishes_the_pilot_against_the_instrument_host(procs, tcp_endpoint,
                                                                                        tmp_path):
    """`tasai run --connect` with a planner config that has no [truth] at all: the instrument host holds the
    full config; the pilot (as shipped) ends with M4 decisive and nothing of the truth is in the planner's
    run folder.  Without an instrument host the same config is refused, naming the missing table."""
    planner = _truth_free_pilot(tmp_path / "planner.toml")
    alone = _run_cli(["run", str(planner), "--out", str(tmp_path / "alone"), "-q"], cwd=tmp_path)
    assert alone.returncode == 2 and "instrument.truth" in alone.stderr and "Traceback" not in alone.stderr
    assert not (tmp_path / "alone").exists()
    inst = procs.start([PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", tcp_endpoint])
    assert "run=pilot-s0" in procs.read_ready(inst)
    out = tmp_path / "dist"
    r = _run_cli(["run", str(planner), "--out", str(out), "-q", "--connect", tcp_endpoint], cwd=tmp_path,
                 timeout=380)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["leader"] == "M4" and summary["decisive"] is True, summary["models"]["M4"]["posterior"]
    assert "leader: M4   decisive: True" in r.stdout
    _check_exactly_once(_records(out, "measurement"), summary["n_measurements"])
    import tomllib
    for saved in (json.loads((out / "config.json").read_text()), tomllib.loads((out / "config.toml").read_text())):
        assert "truth" not in saved and not (saved.get("instrument") or {}).get("truth")
    assert _stats_line(inst)["counted"] == summary["n_measurements"]
