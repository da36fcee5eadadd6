"""The zenoh bus: key layout, validated round trips, refusals, idempotency, auth, auditor fallback.

``TinyDriver`` is a small but honest :class:`InstrumentDriver` (limits, move time, clock, seeded noise from
the run seed's noise stream and seq, :mod:`tasai.run.streams`), so these tests do not depend on the simulated TAS; the multi-process tests in
``test_distributed.py`` use the real ``simulated_tas`` through ``tasai instrument serve``.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from tasai.config import BusConfig
from tasai.errors import ConfigError, RequestRefused
from tasai.instrument import InstrumentDriver, InstrumentModel, Position, Reach, Resolution
from tasai.messages import (AuditDecision, AuditRequest, CandidateMenu, Measurement, MeasurementRequest, MenuItem,
                            Provenance)
from tasai.planning.policy import Auditor
from tasai.run.streams import RunStreams

pytestmark = pytest.mark.timeout(60)


# ---------------------------------------------------------------------------------------------- tiny driver

class TinyModel(InstrumentModel):
    """|h|,|k|,|l| <= 2 and -5 <= E <= 40 meV are reachable; simple (H, E) motor model."""
    e_limits = (-5.0, 40.0)

    def reachable(self, hkl, E):
        hkl = np.atleast_2d(np.asarray(hkl, float))
        E = np.asarray(E, float)
        q_ok = np.all(np.abs(hkl) <= 2.0, axis=1)
        e_ok = (E >= self.e_limits[0]) & (E <= self.e_limits[1])
        reasons = [None if (a and b) else ("kinematics: |h|,|k|,|l| must be <= 2" if not a else
                                          f"E: {e:g} meV is outside e_limits {list(self.e_limits)}")
                   for a, b, e in zip(q_ok, e_ok, E)]
        return Reach(q_ok & e_ok, reasons)

    def angles(self, hkl, E):
        return {"a4": np.asarray(hkl, float)[:, 0] * 40.0}

    def resolution(self, hkl, E):
        n = len(np.asarray(E))
        m = np.tile(np.eye(4), (n, 1, 1))
        return Resolution(m, ("Qx", "Qy", "E", "Qz"), np.ones(n), np.ones(n))

    def move_time(self, start, hkl, E):
        hkl = np.atleast_2d(np.asarray(hkl, float))
        return 3.0 + np.abs(hkl[:, 0] - start.h) / 0.1 + np.abs(np.asarray(E, float) - start.E) / 2.0


class TinyDriver(InstrumentDriver):
    """Counts a Gaussian peak at E = 10 meV; motor limit a4 <= 60 deg (h <= 1.5); count time 0.1-100 s.
    Noise of request ``seq`` comes from ``RunStreams(seed).noise_rng(seq)`` so a re-count is identical."""
    name = "tiny"

    def __init__(self, seed: int = 0):
        self.model = TinyModel()
        self.seed = seed
        self._pos = Position(0.0, 0.0, 0.0, 5.0)
        self._clock = 0.0
        self.table: dict[str, Measurement] = {}
        self.counts_made = 0

    def measure(self, req: MeasurementRequest) -> Measurement:
        if req.id in self.table:
            return self.table[req.id]
        if not self.model.reachable(np.array([[req.h, req.k, req.l]]), np.array([req.E])).ok[0]:
            raise RequestRefused("kinematics: not reachable", req.id)
        if req.h * 40.0 > 60.0:
            raise RequestRefused(f"motor a4: {req.h * 40.0:g} deg exceeds the limit 60 deg", req.id)
        t = req.count_time if req.count_time is not None else 1.0
        if not 0.1 <= t <= 100.0:
            raise RequestRefused(f"count_time: {t:g} s is outside [0.1, 100] s", req.id)
        rng = RunStreams(self.seed).noise_rng(req.seq)
        mv = float(self.model.move_time(self._pos, np.array([[req.h, req.k, req.l]]), np.array([req.E]))[0])
        rate = 5.0 + 100.0 * np.exp(-0.5 * ((req.E - 10.0) / 1.5) ** 2)
        counts = float(rng.poisson(rate * t))
        start = self._clock
        self._clock += mv + t
        self._pos = Position(req.h, req.k, req.l, req.E)
        self.counts_made += 1
        m = Measurement(request_id=req.id, seq=req.seq, run_id=req.run_id, h=req.h, k=req.k, l=req.l, E=req.E,
                        counts=counts, count_time=t, intensity=counts / t, sigma=max(np.sqrt(counts), 1.0) / t,
                        move_time=mv, started_at=start, finished_at=self._clock, instrument=self.name,
                        provenance=req.provenance)
        self.table[req.id] = m
        return m

    def position(self):
        return self._pos

    def clock(self):
        return self._clock

    def sync(self, position, clock, done=None):
        self._pos = Position(*position.as_tuple())
        self._clock = float(clock)
        if done:
            self.table.update(done)


def make_request(seq: int, run_id: str = "r1", h: float = 0.5, E: float = 8.0, **kw) -> MeasurementRequest:
    data = dict(id=f"{run_id}-{seq:05d}", seq=seq, run_id=run_id, h=h, k=0.0, l=0.0, E=E, count_time=2.0,
                provenance=Provenance(phase="grid", policy="test"))
    data.update(kw)
    return MeasurementRequest(**data)


# ---------------------------------------------------------------------------------------------- fixtures

def _shm_files() -> set[str]:
    try:
        return {f for f in os.listdir("/dev/shm") if f.endswith(".zenoh")}
    except OSError:
        return set()


def test_shared_memory_is_off_unless_asked_for():
    """The product default (the conftest also forces it off in this process, so the /dev/shm check below
    cannot see a wrong default; this reads the config tasai builds)."""
    from tasai.run.bus import zenoh_config
    for kw in ({}, {"listen": ["tcp/127.0.0.1:0"]}):
        c, _ = zenoh_config(BusConfig(**kw))
        assert c.get_json("transport/shared_memory/enabled") == "false"
    c, _ = zenoh_config(BusConfig(shared_memory=True), embedded=True)
    assert c.get_json("transport/shared_memory/enabled") == "true"


@pytest.fixture(autouse=True, scope="module")
def _no_shared_memory_files_left():
    before = _shm_files()
    yield
    assert _shm_files() - before == set(), "a zenoh session left shared-memory files in /dev/shm"


@pytest.fixture
def hub(unix_endpoint):
    """An instrument host (peer, listening on a private unix socket) with a TinyDriver."""
    from tasai.run.bus import Bus, InstrumentServer
    cfg = BusConfig(timeout=5.0)
    with Bus(cfg, "r1", listen=[unix_endpoint]) as bus:
        drv = TinyDriver(seed=3)
        server = InstrumentServer(bus, drv)
        yield bus, drv, server, unix_endpoint


@pytest.fixture
def planner_bus(hub):
    from tasai.run.bus import Bus
    with Bus(BusConfig(timeout=5.0), "r1", connect=[hub[3]]) as bus:
        yield bus


# ---------------------------------------------------------------------------------------------- layout/config

def test_key_layout_and_bad_names():
    from tasai.run.bus import Keys
    k = Keys("lab", "run-1")
    assert k.request == "lab/run-1/instrument/request"
    assert k.state == "lab/run-1/instrument/state"
    assert k.events == "lab/run-1/events"
    assert k.measurements == "lab/run-1/measurements"
    assert k.decide == "lab/run-1/auditor/decide"
    assert k.alive("instrument") == "lab/alive/instrument/run-1"
    with pytest.raises(ConfigError, match="run_id"):
        Keys("lab", "a/b")
    with pytest.raises(ConfigError, match="bus.prefix"):
        Keys("la b", "r")


def test_config_errors_name_the_key(monkeypatch, tmp_path):
    from tasai.run.bus import Bus, redact, zenoh_config
    with pytest.raises(ConfigError, match=r"bus.connect\[0\]"):
        zenoh_config(BusConfig(connect=["127.0.0.1:7447"]))
    with pytest.raises(ConfigError, match="bus.password_env.*NOPE_PW"):
        monkeypatch.delenv("NOPE_PW", raising=False)
        zenoh_config(BusConfig(connect=["tcp/127.0.0.1:1"], user="u", password_env="NOPE_PW"))
    with pytest.raises(ConfigError, match="bus.user"):
        zenoh_config(BusConfig(connect=["tcp/127.0.0.1:1"], user="u"))
    with pytest.raises(ConfigError, match="bus.tls_cert"):
        zenoh_config(BusConfig(listen=["tls/127.0.0.1:0"]))
    with pytest.raises(ConfigError, match="bus.tls_root_ca"):
        zenoh_config(BusConfig(connect=["tls/localhost:1"]))
    with pytest.raises(ConfigError, match="bus.users_file"):
        zenoh_config(BusConfig(listen=["tcp/127.0.0.1:0"], users_file=str(tmp_path / "missing.txt")))
    r = redact({"bus": {"user": "planner", "password": "s3cret", "password_env": "PW"},
                "keys": [{"api_key": "sk-123"}]})
    assert r == {"bus": {"user": "planner", "password": "***", "password_env": "PW"}, "keys": [{"api_key": "***"}]}
    # an in-use port is a clear error, not a silent session without a listener
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        from tasai.run.bus import BusError
        with pytest.raises(BusError, match="Address already in use"):
            Bus(BusConfig(), "r", listen=[f"tcp/127.0.0.1:{port}"])


# ---------------------------------------------------------------------------------------------- round trips

def test_round_trip_validated_both_sides(hub, planner_bus):
    from tasai.run.bus import RemoteInstrument
    bus, drv, server, _ = hub
    ri = RemoteInstrument(planner_bus, TinyModel())
    assert ri.position().as_tuple() == (0.0, 0.0, 0.0, 5.0) and ri.clock() == 0.0
    m = ri.measure(make_request(0, E=10.0))
    assert isinstance(m, Measurement) and m.request_id == "r1-00000" and m.seq == 0
    assert m.counts == drv.table["r1-00000"].counts and m.counts > 0
    assert ri.position().as_tuple() == (0.5, 0.0, 0.0, 10.0) and ri.clock() == pytest.approx(m.finished_at)
    # idempotent by id: a repeat returns the stored measurement, the driver does not count again
    again = ri.measure(make_request(0, E=10.0))
    assert again == m and drv.counts_made == 1 and server.counted == 1
    # same id, different request: refused
    with pytest.raises(RequestRefused, match="already used"):
        ri.measure(make_request(0, E=12.0))
    assert drv.counts_made == 1


def test_malformed_and_out_of_limit_requests_are_refused_nothing_moves(hub, planner_bus):
    from tasai.run.bus import RemoteInstrument
    bus, drv, server, _ = hub
    ri = RemoteInstrument(planner_bus, TinyModel())
    ri.measure(make_request(0))
    pos, clock = drv.position(), drv.clock()
    key = planner_bus.keys.request
    good = json.loads(make_request(1).model_dump_json())
    cases = {
        "not json": "{nope",
        "missing field": json.dumps({k: v for k, v in good.items() if k != "E"}),
        "wrong type": json.dumps({**good, "h": "one"}),
        "extra field": json.dumps({**good, "force": True}),
        "negative count time": json.dumps({**good, "count_time": -1.0}),
    }
    for what, text in cases.items():
        enc, reply = planner_bus.query(key, text, 5.0, encoding="application/json;measurement-request",
                                       attachment=ri._token, verify=True)
        assert enc == "refusal", what
        ref = json.loads(reply)
        assert "measurement-request" in ref["reason"], (what, ref)
    # schema-valid but outside the instrument's limits: refused by reachability / the driver's own limits
    for req, pattern in ((make_request(2, E=70.0), "e_limits"), (make_request(3, h=1.9), "motor a4"),
                         (make_request(4, count_time=500.0), "count_time"),
                         (make_request(5, run_id="other"), "run_id")):
        with pytest.raises(RequestRefused, match=pattern):
            ri.measure(req)
    assert drv.position() == pos and drv.clock() == clock and drv.counts_made == 1
    # a reply that claims another schema is rejected by the client
    enc, _ = planner_bus.query(key, json.dumps(good), 5.0, encoding="application/json;audit-request",
                               attachment=ri._token)
    assert enc == "refusal"
    # without the lease secret nothing is even parsed: refused, nothing moves
    enc, reply = planner_bus.query(key, json.dumps(good), 5.0, encoding="application/json;measurement-request")
    assert enc == "refusal" and "lease" in json.loads(reply)["reason"]
    assert drv.position() == pos and drv.clock() == clock and drv.counts_made == 1


def test_instrument_host_refuses_the_direct_beam_whatever_the_planner_thinks(unix_endpoint):
    """The host's own TAS model applies instrument.min_abs_a4, even for a planner whose model does not."""
    from tasai.run.bus import Bus, InstrumentServer, RemoteInstrument
    from tasai.config import InstrumentConfig
    from tasai.physics.tas import TASModel
    from tasai_plugins.instruments.simulated_tas import make
    truth = {"backend": "analytic", "model": "afm_square", "params": {"J1": 1.25, "J2": 0.2, "D": 0.02, "S": 2.5}}
    drv = make(InstrumentConfig(truth=truth), seed=0)
    with Bus(BusConfig(timeout=5.0), "r1", listen=[unix_endpoint]) as hb:
        InstrumentServer(hb, drv)
        with Bus(BusConfig(timeout=5.0), "r1", connect=[unix_endpoint]) as pb:
            lax = TASModel(InstrumentConfig(min_abs_a4=0.0))
            assert lax.reachable(np.array([[0.05, 0.0, 0.0]]), np.array([0.0])).ok[0]
            ri = RemoteInstrument(pb, lax)
            with pytest.raises(RequestRefused, match=r"A4=-1.69° is in the direct beam.*min_abs_a4 = 4°"):
                ri.measure(make_request(0, h=0.05, E=0.0))
            assert ri.measure(make_request(1, h=1.0, E=5.0)).counts >= 0
    assert drv.clock() > 0


def test_no_instrument_is_a_clear_error_not_a_hang(unix_endpoint):
    from tasai.run.bus import Bus, BusError, RemoteInstrument
    with Bus(BusConfig(), "r1", listen=[unix_endpoint]) as bus:
        with pytest.raises(BusError, match="no instrument serving run 'r1'"):
            RemoteInstrument(bus, TinyModel(), wait=0.3)
    # client mode with nothing listening: gives up after the timeout
    with pytest.raises(BusError, match="could not connect"):
        Bus(BusConfig(timeout=0.3), "r1", connect=[unix_endpoint])


def _inet_socket_inodes() -> set[str]:
    """Inodes of this process's sockets that are TCP/UDP sockets (any state)."""
    mine = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            t = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if t.startswith("socket:["):
            mine.add(t[8:-1])
    inet = set()
    for f in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/net/{f}").read_text().splitlines()[1:]
        except OSError:
            continue
        inet.update(line.split()[9] for line in lines if len(line.split()) > 9)
    return mine & inet


def test_embedded_pair_round_trip_opens_no_network_socket():
    from tasai.run.bus import embedded_pair
    before = _inet_socket_inodes()
    ri, close = embedded_pair(TinyDriver(seed=7), run_id="emb")
    try:
        assert _inet_socket_inodes() - before == set()
        ms = [ri.measure(make_request(i, run_id="emb", E=4.0 + i)) for i in range(5)]
        direct = TinyDriver(seed=7)
        ref = [direct.measure(make_request(i, run_id="emb", E=4.0 + i)) for i in range(5)]
        assert ms == ref
        assert ri.server.counted == 5 and ri.bus.listen == [] and ri.bus.connect == []
        with pytest.raises(RequestRefused):
            ri.measure(make_request(9, run_id="emb", E=99.0))
    finally:
        close()
    close()  # idempotent
    assert ri.bus.closed


# ---------------------------------------------------------------------------------------------- access control

def test_wrong_password_cannot_make_the_instrument_count(tmp_path, monkeypatch):
    from tasai.run.bus import Bus, BusError, InstrumentServer, RemoteInstrument
    users = tmp_path / "users.txt"
    users.write_text("planner:right-pw\n")
    ep = f"unixsock-stream/{tmp_path}/auth.sock"
    drv = TinyDriver()
    with Bus(BusConfig(users_file=str(users)), "r1", listen=[ep]) as host:
        InstrumentServer(host, drv)
        monkeypatch.setenv("TASAI_TEST_PW", "wrong-pw")
        bad = BusConfig(user="planner", password_env="TASAI_TEST_PW", timeout=0.5)
        with pytest.raises(BusError, match="could not connect"):
            Bus(bad, "r1", connect=[ep])
        # no credentials at all: refused too
        with pytest.raises(BusError, match="could not connect"):
            Bus(BusConfig(timeout=0.5), "r1", connect=[ep])
        assert drv.counts_made == 0
        pwfile = tmp_path / "pw"
        pwfile.write_text("right-pw\n")
        good = BusConfig(user="planner", password_file=str(pwfile), timeout=5.0)
        with Bus(good, "r1", connect=[ep]) as b:
            assert "right-pw" not in json.dumps(b.describe())
            ri = RemoteInstrument(b, TinyModel())
            ri.measure(make_request(0))
        assert drv.counts_made == 1


def test_watch_only_user_cannot_make_the_instrument_count(tmp_path, monkeypatch):
    from tasai.run.bus import Bus, BusError, InstrumentServer, RemoteInstrument, Watcher
    users = tmp_path / "users.txt"
    users.write_text("planner:p-pw\nviewer:v-pw\n")
    ep = f"unixsock-stream/{tmp_path}/acl.sock"
    drv = TinyDriver()
    with pytest.raises(ConfigError, match="bus.instrument_users.*nobody"):
        Bus(BusConfig(users_file=str(users), instrument_users=["nobody"]), "r1", listen=[ep])
    host_cfg = BusConfig(users_file=str(users), instrument_users=["planner"])
    with Bus(host_cfg, "r1", listen=[ep]) as host:
        InstrumentServer(host, drv)
        monkeypatch.setenv("VIEW_PW", "v-pw")
        monkeypatch.setenv("PLAN_PW", "p-pw")
        with Bus(BusConfig(user="viewer", password_env="VIEW_PW", timeout=5.0), "r1", connect=[ep]) as vb:
            Watcher(vb)                                   # watching is allowed
            # ...claiming the run (and so any request) is not: the host's ACL drops the query (no reply)
            with pytest.raises(BusError, match="no reply"):
                RemoteInstrument(vb, TinyModel(), wait=2.0)
            with pytest.raises(BusError, match="no reply"):
                vb.query(vb.keys.request, make_request(0).model_dump_json(), 2.0,
                         encoding="application/json;measurement-request")
        assert drv.counts_made == 0
        with Bus(BusConfig(user="planner", password_env="PLAN_PW", timeout=5.0), "r1", connect=[ep]) as pb:
            RemoteInstrument(pb, TinyModel()).measure(make_request(0))
        assert drv.counts_made == 1


def _openssl(*args, cwd):
    import subprocess
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


@pytest.mark.skipif(not any(os.access(os.path.join(p, "openssl"), os.X_OK)
                            for p in os.environ.get("PATH", "").split(os.pathsep)), reason="needs openssl")
def test_tls_with_a_private_ca(tmp_path, tcp_endpoint):
    from tasai.run.bus import Bus, BusError, InstrumentServer, RemoteInstrument
    d = tmp_path
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=testca",
             "-keyout", "ca.key", "-out", "ca.pem", cwd=d)
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=instr", "-keyout", "instr.key",
             "-out", "instr.csr", cwd=d)
    _openssl("x509", "-req", "-in", "instr.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-days", "2", "-extfile", "ext.cnf", "-out", "instr.pem", cwd=d)
    port = tcp_endpoint.rsplit(":", 1)[1]
    ep_listen, ep_connect = f"tls/127.0.0.1:{port}", f"tls/localhost:{port}"
    drv = TinyDriver()
    from tasai.run.bus import run_lease
    lease = {"token": run_lease(None)["token"], "nonce": None}   # one planner throughout (the second host
    # restores its lease); no id nonce: these ids are r1-SEQ
    with Bus(BusConfig(tls_cert=str(d / "instr.pem"), tls_key=str(d / "instr.key")), "r1",
             listen=[ep_listen]) as host:
        InstrumentServer(host, drv)
        with Bus(BusConfig(tls_root_ca=str(d / "ca.pem"), timeout=5.0), "r1", connect=[ep_connect]) as b:
            RemoteInstrument(b, TinyModel(), lease=lease).measure(make_request(0))
        # a client that trusts another CA cannot connect
        _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=other",
                 "-keyout", "o.key", "-out", "other.pem", cwd=d)
        with pytest.raises(BusError, match="could not connect"):
            Bus(BusConfig(tls_root_ca=str(d / "other.pem"), timeout=0.5), "r1", connect=[ep_connect])
    assert drv.counts_made == 1
    # mutual TLS: the host also demands a client certificate signed by the CA
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=planner", "-keyout", "pl.key",
             "-out", "pl.csr", cwd=d)
    _openssl("x509", "-req", "-in", "pl.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-days", "2", "-extfile", "ext.cnf", "-out", "pl.pem", cwd=d)
    host_cfg = BusConfig(tls_cert=str(d / "instr.pem"), tls_key=str(d / "instr.key"), tls_root_ca=str(d / "ca.pem"),
                         tls_mtls=True)
    with Bus(host_cfg, "r1", listen=[ep_listen]) as host:
        InstrumentServer(host, drv)
        with pytest.raises(BusError, match="could not connect"):     # no client certificate
            Bus(BusConfig(tls_root_ca=str(d / "ca.pem"), timeout=0.5), "r1", connect=[ep_connect])
        mine = BusConfig(tls_root_ca=str(d / "ca.pem"), tls_cert=str(d / "pl.pem"), tls_key=str(d / "pl.key"),
                         tls_mtls=True, timeout=5.0)
        with Bus(mine, "r1", connect=[ep_connect]) as b:
            RemoteInstrument(b, TinyModel(), lease=lease).measure(make_request(1))
    assert drv.counts_made == 2


# ---------------------------------------------------------------------------------------------- auditor

def _audit_request(run_id="r1") -> AuditRequest:
    items = [MenuItem(id=f"D{i:02d}", h=0.5, k=0.5, l=0.0, E=5.0 + i, family="midzone", move_time=10.0,
                      G={"b": 1.0}, score=1.0 - 0.1 * i, sigma=0.5) for i in range(3)]
    return AuditRequest(run_id=run_id, batch=1, batch_size=5, n_measurements=30, budget=90, max_inject=2,
                        allowed_modes=["physics", "loggp_active"], points_since_loggp=5,
                        posterior={"a": 0.6, "b": 0.4}, entropy=0.67, margin=0.2, coverage=0.1,
                        ambiguity="a vs b", window={"H": [0.5, 1.7], "E": [0.5, 30.0]}, recent=[],
                        menu=CandidateMenu(id="m1", batch=1, leader="a", competitors=["b"], items=items))


class FixedAuditor(Auditor):
    name = "fixed"

    def __init__(self, ids=("D01",), mode="physics"):
        self.ids, self.mode, self.calls = list(ids), mode, 0

    def decide(self, request):
        self.calls += 1
        return AuditDecision(mode=self.mode, inject_ids=self.ids, reason="fixed rule", auditor=self.name)


def test_remote_auditor_round_trip_and_fallbacks(unix_endpoint):
    from tasai.run.bus import AuditorServer, Bus, RemoteAuditor
    req = _audit_request()
    fallback = FixedAuditor(ids=(), mode="physics")
    fallback.name = "deterministic"
    with Bus(BusConfig(), "r1", listen=[unix_endpoint]) as host, \
            Bus(BusConfig(timeout=5.0), "r1", connect=[unix_endpoint]) as planner:
        remote = FixedAuditor(ids=("D02",), mode="loggp_active")
        AuditorServer(host, remote)
        ra = RemoteAuditor(planner, fallback, timeout=5.0, grace=2.0)
        d = ra.decide(req)
        assert d.inject_ids == ["D02"] and d.mode == "loggp_active" and not d.fallback and remote.calls == 1
        # an invalid decision (an id not on the menu) is never passed on
        remote.ids = ["D99"]
        d = ra.decide(req)
        assert d.fallback and "D99" in d.fallback_reason and d.auditor == "deterministic"
    # the auditor host is gone: immediate fallback marked as such
    with Bus(BusConfig(), "r1", listen=[unix_endpoint]) as planner:
        ra = RemoteAuditor(planner, fallback, grace=0.2)
        d = ra.decide(req)
        assert d.fallback and "not alive" in d.fallback_reason and d.inject_ids == []


def test_remote_auditor_brings_back_the_hosts_llm_call_records(unix_endpoint):
    """What the host's auditor logged while deciding (an LLM committee's prompts, replies, latencies)
    travels back with the decision and reaches the planner's log callback - once, with that decision."""
    from tasai.run.bus import AuditorServer, Bus, RemoteAuditor
    calls: list[dict] = []

    class Logging(FixedAuditor):
        def decide(self, request):
            calls.append({"role": "proposer", "provider": "openai", "model": "m", "prompt": "P" * 3000,
                          "reply": '{"mode": "physics"}', "latency_s": 0.25, "valid": True, "batch": request.batch})
            calls.append({"role": "decider", "provider": "gemini", "model": "g", "valid": False,
                          "problem": "timeout: no reply", "batch": request.batch})
            return super().decide(request)

    got: list[dict] = []
    with Bus(BusConfig(), "r1", listen=[unix_endpoint]) as host, \
            Bus(BusConfig(timeout=5.0), "r1", connect=[unix_endpoint]) as planner:
        calls.append({"stale": "from before the request"})
        AuditorServer(host, Logging(ids=("D02",)), calls=calls)
        ra = RemoteAuditor(planner, FixedAuditor(ids=()), timeout=5.0, grace=2.0, log=got.append)
        d1 = ra.decide(_audit_request())
        d2 = ra.decide(_audit_request())
    assert d1.inject_ids == d2.inject_ids == ["D02"] and not d1.fallback
    assert [c["role"] for c in got] == ["proposer", "decider"] * 2 and got[0]["prompt"] == "P" * 3000
    assert got[1]["problem"] == "timeout: no reply" and calls == []


def test_remote_auditor_slow_falls_back(unix_endpoint):
    import threading
    from tasai.run.bus import AuditorServer, Bus, RemoteAuditor
    gate = threading.Event()

    class Slow(FixedAuditor):
        def decide(self, request):
            gate.wait(5.0)   # stands in for an LLM that does not answer in time
            return super().decide(request)

    with Bus(BusConfig(), "r1", listen=[unix_endpoint]) as host, \
            Bus(BusConfig(timeout=5.0), "r1", connect=[unix_endpoint]) as planner:
        AuditorServer(host, Slow())
        ra = RemoteAuditor(planner, FixedAuditor(ids=()), timeout=0.3)
        d = ra.decide(_audit_request())
        gate.set()
        assert d.fallback and "within 0.3 s" in d.fallback_reason


# ---------------------------------------------------------------------------------------------- events

def test_events_and_measurements_reach_a_watcher(hub, planner_bus):
    from tasai.run.bus import Bus, EventPublisher, RemoteInstrument, Watcher
    bus, drv, server, ep = hub
    with Bus(BusConfig(timeout=5.0), "r1", connect=[ep]) as wbus:
        w = Watcher(wbus)
        pub = EventPublisher(planner_bus)
        from conftest import wait_for
        # wait until the watcher's subscription is known to the publisher (puts before that are dropped)
        assert wait_for(lambda: pub._events.matching_status.matching, 5.0)
        ri = RemoteInstrument(planner_bus, TinyModel())
        for i in range(20):
            pub.event("batch_planned", seq=i, t=float(i), points=[[0.5, 1.0 + i]])
        ri.measure(make_request(0))
        got = {"event": [], "measurement": [], "alive": []}

        def drain():
            while (item := w.get(0.01)) is not None:
                got[item[0]].append(item[1])
            return len(got["event"]) == 20 and len(got["measurement"]) == 1
        assert wait_for(drain, 5.0), {k: len(v) for k, v in got.items()}
        assert [e.seq for e in got["event"]] == list(range(20))   # BLOCK, in order, nothing dropped
        assert got["measurement"][0].request_id == "r1-00000"
        assert ("instrument", True) in got["alive"]


def test_watch_command_shows_posterior_measurements_and_ends_at_run_finished(hub, planner_bus, procs):
    from conftest import wait_for
    from tasai.run.bus import EventPublisher, RemoteInstrument
    bus, drv, server, ep = hub
    p = procs.start([sys.executable, "-m", "tasai", "watch", "--connect", ep, "--run-id", "r1", "--plain",
                     "--timeout", "30"])
    assert procs.read_ready(p, marker="WATCHING").startswith("WATCHING run=r1")
    pub = EventPublisher(planner_bus)
    assert wait_for(lambda: pub._events.matching_status.matching, 10.0)
    ri = RemoteInstrument(planner_bus, TinyModel())
    pub.event("run_started", seq=0, t=0.0, run_id="r1", budget=10)
    pub.event("phase_changed", seq=0, t=0.0, phase="physics")
    ri.measure(make_request(0, E=10.0))
    pub.event("batch_planned", seq=1, t=90.0, batch=1, mode="physics", posterior={"M1": 0.25, "M4": 0.75},
              leader="M4", evidence_ratio=3.0)
    pub.event("run_finished", seq=1, t=95.0, n_measurements=1)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert "event run_started" in out and "phase=physics" in out
    assert "measured #0 (h, k, l)=(0.500, 0.000, 0.000) r.l.u. E=10.00 meV  I=" in out and " counts/s in 2 s" in out
    assert "leader=M4" in out and "event run_finished" in out
    assert "posterior M4=0.75 M1=0.25" in out                  # the plain line carries the posterior too
    from tasai.commands.watch import WatchState
    from tasai.messages import RunEvent
    st = WatchState("r1")
    st.update("alive", ("instrument", True))
    st.update("event", RunEvent(type="batch_planned", seq=5, t=1.0, data={"posterior": {"a": 0.9, "b": 0.1},
                                                                         "leader": "a", "queue": [{"H": 1.0}]}))
    view = st.render()
    assert "instrument:up" in view and "posterior  P(a)=0.9  P(b)=0.1" in view and "queue (1): H=1" in view
    # the planner's batch_queued event fills the queue; each measured point leaves it
    line = st.update("event", RunEvent(type="batch_queued", seq=5, t=1.0, data={"batch": 2, "mode": "physics", "planned": [
        {"h": 0.5, "k": 0.0, "l": 0.0, "E": 10.0, "phase": "audit", "menu_id": "D03"},
        {"h": 0.6, "k": 0.0, "l": 0.0, "E": 12.5, "phase": "physics"}]}))
    assert ("queued 2: (0.500,0.000,0.000) r.l.u. E=10.00 meV audit D03; (0.600,0.000,0.000) r.l.u. E=12.50 meV "
            "physics") in line
    assert "queue (2): (0.500,0.000,0.000) r.l.u. E=10.00 meV audit D03" in st.render()
    req = make_request(5, h=0.5, E=10.0)
    st.update("measurement", Measurement(request_id=req.id, seq=5, run_id="r1", h=0.5, k=0.0, l=0.0, E=10.0,
                                         counts=10.0, count_time=2.0, intensity=5.0, sigma=1.6, move_time=1.0,
                                         started_at=0.0, finished_at=3.0, instrument="t", provenance=req.provenance))
    view = st.render()
    assert "queue (1): (0.600,0.000,0.000) r.l.u. E=12.50 meV physics" in view and "D03" not in view.split("latest")[0]
    assert "#5    (h,k,l)=(0.500,0.000,0.000) r.l.u.  E= 10.00 meV  I=        5 ± 1.6 counts/s  grid" in view
