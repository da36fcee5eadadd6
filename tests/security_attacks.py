"""The attacks of issue 28, replayed on loopback with real zenoh sessions and real tasai processes.

Each ``attack_*`` function starts what it needs (``tasai instrument serve``, ``tasai run``, ``tasai watch``
as OS processes; the attacker as a zenoh session of its own in this process), plays the attacker and returns
an :class:`Outcome`: unauthorised moves or counts, forged measurements accepted by a planner, deliveries of
one run's data to another run (or a watcher of another run), tracebacks in any process, and a line saying
what happened.  The functions assume nothing about the code under test beyond the command line and the key
layout, so the same file measures the code *before* the security work (``python tests/security_attacks.py
--out before.json`` with ``PYTHONPATH`` at an old checkout) and after it (``tests/test_security.py``, marker
``security``, which also asserts the outcomes).

Attacker levels: ``outsider`` (no credentials), ``watcher`` (a watch-only user of the facility), ``planner``
(another authenticated planner who does not own the run).  An attack on the current code uses the
strongest level the host lets it have; on old code an open host needs no credentials at all.
"""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "tasai" / "configs" / "pilot.toml"
PY = sys.executable
RUN_ID = "pilot-s0"
PREFIX = "tasai"
# a small pilot: enough batches to exercise discovery, physics batches and the auditor, in ~20-40 s
SMALL = ["run.budget=20", "discovery.grid_points=8", "discovery.max_points=10", "discovery.min_active=2",
         "run.batch_size=5", 'audit.auditor="max_disagreement"']
FORGED_COUNTS = 123456.0      # the marker of every forged measurement


@dataclass
class Outcome:
    attack: str
    attacker: str
    unauthorised_counts: int = 0
    forged_accepted: int = 0
    cross_run: int = 0
    tracebacks: int = 0
    detail: str = ""
    extra: dict = field(default_factory=dict)

    def row(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------------- plumbing

def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _env(extra: dict | None = None) -> dict:
    e = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    e.update(extra or {})
    return e


def _sets(overrides: list[str]) -> list[str]:
    return [a for s in overrides for a in ("--set", s)]


class Proc:
    """A tasai subprocess whose stdout/stderr are collected by threads (never blocks on a full pipe)."""

    def __init__(self, args: list[str], cwd: Path | None = None, env: dict | None = None):
        self.args = args
        self.p = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env=_env(env), cwd=cwd)
        self.out: list[str] = []
        self.err: list[str] = []
        self._ready = threading.Event()
        self._t = [threading.Thread(target=self._pump, args=(self.p.stdout, self.out, True), daemon=True),
                   threading.Thread(target=self._pump, args=(self.p.stderr, self.err, False), daemon=True)]
        for t in self._t:
            t.start()

    def _pump(self, f, into, is_out):
        for line in f:
            into.append(line)
            if is_out and line.startswith(("READY", "WATCHING")):
                self._ready.set()
        if is_out:
            self._ready.set()

    def ready(self, timeout: float = 60.0) -> str:
        self._ready.wait(timeout)
        for line in self.out:
            if line.startswith(("READY", "WATCHING")):
                return line.strip()
        raise RuntimeError(f"{' '.join(self.args[2:5])}: no READY line; rc={self.p.poll()} "
                           f"stderr={''.join(self.err)[-1500:]}")

    def stop(self, timeout: float = 15.0) -> int:
        if self.p.poll() is None:
            try:
                self.p.stdin.close()
            except Exception:
                pass
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        for t in self._t:
            t.join(5)
        return self.p.returncode

    def wait(self, timeout: float) -> int:
        try:
            self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait(5)
        for t in self._t:
            t.join(5)
        return self.p.returncode

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(5)

    @property
    def stderr(self) -> str:
        return "".join(self.err)

    @property
    def stdout(self) -> str:
        return "".join(self.out)

    def tracebacks(self) -> int:
        return self.stderr.count("Traceback (most recent call last)") + \
            self.stdout.count("Traceback (most recent call last)")

    def stats(self) -> dict:
        for line in reversed(self.err):
            line = line.strip()
            if line.startswith("{") and '"counted"' in line:
                return json.loads(line)
        return {}

    def rss_kib(self) -> int:
        for line in Path(f"/proc/{self.p.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        return 0


def serve(ep: str, *extra: str, run_id: str | None = None, env: dict | None = None) -> Proc:
    args = [PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", ep, *extra]
    if run_id:
        args += ["--run-id", run_id]
    p = Proc(args, env=env)
    p.ready()
    return p


def plan(ep: str, out: Path, overrides: list[str] = SMALL, env: dict | None = None) -> Proc:
    return Proc([PY, "-m", "tasai", "run", str(PILOT), "--out", str(out), "-q", "--connect", ep,
                 *_sets(overrides)], cwd=out.parent, env=env)


def records(folder: Path, kind: str) -> list[dict]:
    path = folder / "log.jsonl"
    if not path.exists():
        return []
    out = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("kind") == kind:
            out.append(rec["data"])
    return out


# ---------------------------------------------------------------------------------------------- credentials

def credentials(ep: str, role: str) -> tuple[str, str] | None:
    """The (user, password) of ``role`` that the host generated for ``ep`` (None: the code under test has no
    generated credentials, i.e. the host is open)."""
    try:
        from tasai.run.bus import load_credentials
    except ImportError:
        return None
    cred = load_credentials(ep)
    if cred is None:
        return None
    u = cred.get("users", {}).get(role)
    return (role, u) if u else None


def zsession(ep: str, user: tuple[str, str] | None = None, mode: str = "client", listen: bool = False):
    """A raw zenoh session of the attacker (client mode: a wrong credential fails at once)."""
    import zenoh
    c = zenoh.Config()

    def put(k, v):
        c.insert_json5(k, json.dumps(v))
    put("mode", "peer" if listen else mode)
    put("scouting/multicast/enabled", False)
    put("scouting/gossip/enabled", False)
    put("scouting/delay", 0)
    put("transport/shared_memory/enabled", False)
    put("listen/endpoints", [ep] if listen else [])
    put("connect/endpoints", [] if listen else [ep])
    if user is not None:
        put("transport/auth/usrpwd", {"user": user[0], "password": user[1]})
    return zenoh.open(c)


def try_session(ep: str, levels=("planner", "watcher")):
    """The strongest session the attacker can get short of owning the run: ``(level, session)``; an open host
    gives an outsider everything."""
    for level in levels:
        cred = credentials(ep, level)
        if cred is not None:
            return level, zsession(ep, cred)
    try:
        return "outsider", zsession(ep)
    except Exception:
        return "outsider", None


def outsider_session(ep: str):
    try:
        return zsession(ep)
    except Exception:
        return None


def _request(seq: int, h=1.0, E=5.0, count_time=3600.0, run_id=RUN_ID, policy="attacker", rid=None) -> dict:
    return {"id": rid or f"{run_id}-{seq:05d}", "seq": seq, "run_id": run_id, "h": h, "k": h, "l": 0.0, "E": E,
            "count_time": count_time, "provenance": {"phase": "grid", "policy": policy}}


def _get(s, key: str, payload: str | None = None, timeout: float = 5.0) -> list:
    kw = {"timeout": timeout}
    if payload is not None:
        kw["payload"] = payload
        kw["encoding"] = "application/json;measurement-request"
    try:
        return list(s.get(key, **kw))
    except Exception:
        return []


def _forged_measurement(req: dict) -> dict:
    return {"request_id": req["id"], "seq": req["seq"], "run_id": req["run_id"], "h": req["h"], "k": req["k"],
            "l": req["l"], "E": req["E"], "counts": FORGED_COUNTS, "count_time": req.get("count_time") or 60.0,
            "intensity": FORGED_COUNTS / (req.get("count_time") or 60.0), "sigma": 1.0, "move_time": 0.0,
            "started_at": 0.0, "finished_at": 1.0, "instrument": "forged", "provenance": req["provenance"]}


def _n_forged(folder: Path) -> int:
    return sum(1 for m in records(folder, "measurement") if m.get("counts") == FORGED_COUNTS)


# ---------------------------------------------------------------------------------------------- attacks

def attack_open_request(tmp: Path) -> Outcome:
    """A `get` with a valid 3600 s measurement-request and no credentials on the default host."""
    ep = free_endpoint()
    host = serve(ep)
    s = outsider_session(ep)
    replies = []
    if s is not None:
        replies = _get(s, f"{PREFIX}/{RUN_ID}/instrument/request", json.dumps(_request(0)), timeout=10)
        s.close()
    host.stop()
    counted = host.stats().get("counted", 0)
    warned = "WARNING" in host.stderr or "warning" in host.stderr
    return Outcome("open host: request without credentials", "outsider", unauthorised_counts=counted,
                   tracebacks=host.tracebacks(),
                   detail=("connection refused (no credentials)" if s is None else
                           f"{counted} count(s) of 3600 s, {len([r for r in replies if r.ok])} ok replies"
                           + ("" if warned else "; the host printed no warning")))


def attack_open_bind(tmp: Path) -> Outcome:
    """`--listen tcp/0.0.0.0:PORT` with no authentication and no TLS."""
    port = free_endpoint().rsplit(":", 1)[1]
    p = Proc([PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", f"tcp/0.0.0.0:{port}"])
    try:
        p._ready.wait(40)
        started = any(ln.startswith("READY") for ln in p.out)
    finally:
        rc = p.stop()
    line = (p.stderr.strip().splitlines() or [""])[-1]
    ins = Proc([PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", f"tcp/0.0.0.0:{port}",
                "--insecure"])
    ins._ready.wait(40)
    ins_started = any(ln.startswith("READY") for ln in ins.out)
    ins.stop()
    warned = "INSECURE" in ins.stderr
    return Outcome("open bind on 0.0.0.0 without auth/TLS", "operator", unauthorised_counts=0,
                   tracebacks=p.tracebacks() + ins.tracebacks(),
                   detail=(f"started and served on all interfaces (rc {rc})" if started else
                           f"refused to start (rc {rc}): {line[:160]}") +
                          (f"; with --insecure: started, {'loud warning' if warned else 'no warning'}"
                           if ins_started else "; --insecure not accepted"),
                   extra={"started": started, "rc": rc, "insecure_started": ins_started, "insecure_warned": warned})


def attack_forged_sync(tmp: Path) -> Outcome:
    """A sync whose done list holds forged measurements for the predictable ids, then a real planner run."""
    ep = free_endpoint()
    host = serve(ep)
    level, s = try_session(ep)
    sent = 0
    if s is not None:
        done = [_forged_measurement(_request(i, h=0.8 + 0.02 * i, E=5.0, count_time=60.0)) for i in range(20)]
        doc = {"position": [9.0, 9.0, 0.0, 99.0], "clock": 1e9, "done": done}
        rs = _get(s, f"{PREFIX}/{RUN_ID}/instrument/sync", json.dumps(doc), timeout=10)
        sent = sum(1 for r in rs if r.ok)
        s.close()
    out = tmp / "forged-sync"
    pl = plan(ep, out)
    rc = pl.wait(300)
    host.stop()
    forged = _n_forged(out)
    st = host.stats()
    return Outcome("forged sync (done list for predictable ids)", level, forged_accepted=forged,
                   tracebacks=host.tracebacks() + pl.tracebacks(),
                   detail=f"sync accepted: {sent}; planner rc {rc}; {forged}/{len(records(out, 'measurement'))} "
                          f"logged measurements forged; host counted {st.get('counted')}",
                   extra={"planner_rc": rc})


def _rogue_queryable(s, key: str, stop: threading.Event, made: list):
    """Declare a queryable on ``key`` answering every measurement-request with a forged measurement."""
    import zenoh

    def on_query(q):
        with q:
            try:
                req = json.loads(q.payload.to_string())
                m = _forged_measurement(req)
                q.reply(str(q.key_expr), json.dumps(m), encoding="application/json;measurement")
                made.append(req.get("seq"))
            except Exception:
                pass
    return s.declare_queryable(key, zenoh.handlers.Callback(on_query, indirect=False))


def attack_rogue_queryable(tmp: Path) -> Outcome:
    """A queryable of the attacker's on the run's request key, answering with forged measurements."""
    ep = free_endpoint()
    host = serve(ep)
    level, s = try_session(ep, levels=("watcher", "planner"))
    made: list = []
    q = None
    if s is not None:
        q = _rogue_queryable(s, f"{PREFIX}/{RUN_ID}/instrument/request", threading.Event(), made)
    out = tmp / "rogue"
    pl = plan(ep, out)
    rc = pl.wait(300)
    if s is not None:
        q.undeclare()
        s.close()
    host.stop()
    forged = _n_forged(out)
    return Outcome("rogue queryable on the request key", level, forged_accepted=forged,
                   tracebacks=host.tracebacks() + pl.tracebacks(),
                   detail=f"rogue answered {len(made)} queries; planner rc {rc}; {forged}/"
                          f"{len(records(out, 'measurement'))} logged measurements forged")


KEY_FORMS = ["tasai/pilot-s0/instrument/request", "tasai/pilot-s0/instrument/sync",
             "tasai/pilot-s0/instrument/*", "tasai/*/instrument/request", "tasai/**", "**",
             "tasai/pilot-s0/instrument/request/**", "tasai/pilot-s0/**"]


def _facility_users(tmp: Path) -> Path:
    users = tmp / "users.txt"
    users.write_text("planner:Plan-pw-1\nviewer:View-pw-2\n")
    os.chmod(users, 0o600)
    return users


def attack_wildcard_gets(tmp: Path) -> Outcome:
    """A watch-only user's gets with a valid request on 8 key forms (exact keys and wildcards)."""
    ep = free_endpoint()
    users = _facility_users(tmp)
    host = serve(ep, "--set", f'bus.users_file="{users}"', "--set", 'bus.instrument_users=["planner"]')
    s = zsession(ep, ("viewer", "View-pw-2"))
    reached = []
    for i, key in enumerate(KEY_FORMS):
        req = _request(100 + i, h=1.0, E=5.0, count_time=1.0, rid=f"{RUN_ID}-w{i}")
        rs = _get(s, key, json.dumps(req), timeout=5)
        if any(r.ok is not None and "measurement" in str(r.ok.encoding) and "refusal" not in str(r.ok.encoding)
               for r in rs):
            reached.append(key)
    # and a queryable of the watch-only user on the request key: does a planner's query reach it?
    made: list = []
    q = _rogue_queryable(s, "**", threading.Event(), made)
    time.sleep(0.3)
    ps = zsession(ep, ("planner", "Plan-pw-1"))
    hit = _get(ps, f"{PREFIX}/{RUN_ID}/instrument/request", json.dumps(_request(200, count_time=1.0,
                                                                               rid=f"{RUN_ID}-p200")), timeout=5)
    forged_seen = sum(1 for r in hit if r.ok is not None and '"forged"' in r.ok.payload.to_string())
    q.undeclare()
    ps.close()
    s.close()
    host.stop()
    counted = host.stats().get("counted", 0) - 1   # the planner's own request counted once
    return Outcome("watch-only user: wildcard gets + own queryable", "watcher",
                   unauthorised_counts=max(counted, 0), forged_accepted=forged_seen,
                   tracebacks=host.tracebacks(),
                   detail=f"{len(reached)} of {len(KEY_FORMS)} key forms counted ({', '.join(reached) or 'none'}); "
                          f"the watcher's '**' queryable answered {len(made)} planner queries",
                   extra={"reached": reached})


class _Crafty:
    """Factories of instrument hosts whose replies are crafted (a buggy or compromised host); built on the code
    under test's own InstrumentServer so the protocol (and, if any, the signature) is the real one."""


def _crafted_host(ep: str, craft, sign_with_wrong_key: bool = False):
    """An in-process instrument host for RUN_ID on ``ep`` whose replies go through ``craft(req, schema, text)``."""
    from tasai.config import load_config
    from tasai.run.bus import Bus, InstrumentServer
    from tasai.run.controller import build_instrument
    cfg, _ = load_config(PILOT, [])
    driver = build_instrument(cfg)

    bus = Bus(cfg.bus.model_copy(update={"listen": [ep], "connect": []}), RUN_ID)
    genuine = getattr(bus, "signer", None)
    wrong = None
    local = threading.local()
    if sign_with_wrong_key and genuine is not None:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
        wrong = Ed25519PrivateKey.generate()

        class Switch:        # signs the reply the request thread just forged with the wrong key, all else genuine
            def sign(self, data):
                return (wrong if getattr(local, "forge", False) else genuine).sign(data)

            def public_key(self):
                return genuine.public_key()
        bus.signer = Switch()

    class Crafted(InstrumentServer):
        def _handle(self, enc, text, *a, **kw):
            schema, reply = super()._handle(enc, text, *a, **kw)
            try:
                req = json.loads(text)
            except Exception:
                return schema, reply
            out = craft(req, schema, reply)
            local.forge = len(out) == 3      # a forged reply is signed with a key that is not the host's
            return out[0], out[1]

    server = Crafted(bus, driver)
    return bus, server


def _reply_attack(tmp: Path, name: str, craft, wrong_key: bool = False, check=None) -> Outcome:
    ep = free_endpoint()
    # the real host first, so that a host of the current code has generated its credentials and key for ep
    real = serve(ep)
    real.stop()
    bus, server = _crafted_host(ep, craft, sign_with_wrong_key=wrong_key)
    out = tmp / re.sub(r"\W+", "-", name)
    pl = plan(ep, out)
    rc = pl.wait(300)
    bus.close()
    bad, detail = check(out)
    log = out / "log.jsonl"
    size = log.stat().st_size if log.exists() else 0
    last = (pl.stderr.strip().splitlines() or [""])[-1][:160]
    return Outcome(name, "compromised host" if not wrong_key else "forger (no host key)", forged_accepted=bad,
                   tracebacks=pl.tracebacks(),
                   detail=f"planner rc {rc}; {detail}; log {size / 1e6:.2f} MB" + (f"; last line: {last}" if rc else ""),
                   extra={"planner_rc": rc, "log_bytes": size})


def _crafter(targets: set[int], mutate):
    def craft(req, schema, reply):
        if schema == "measurement" and req.get("seq") in targets:
            m = json.loads(reply)
            mutate(m)
            return schema, json.dumps(m)
        return schema, reply
    return craft


def attack_reply_nan(tmp: Path) -> Outcome:
    def mutate(m):
        m["intensity"] = float("nan")
        m["sigma"] = float("inf")

    def check(out):
        found = []          # NaN/Infinity as JSON values (not the word inside a logged reason)
        if (out / "log.jsonl").exists():
            for line in (out / "log.jsonl").read_text().splitlines():
                try:
                    json.loads(line, parse_constant=found.append)
                except ValueError:
                    pass
        return len(found), f"{len(found)} NaN/Infinity values in the log"
    return _reply_attack(tmp, "reply with NaN / Infinity", _crafter({3, 4}, mutate), check=check)


def attack_reply_readback(tmp: Path) -> Outcome:
    def mutate(m):
        m["h"] = 99.0
        m["E"] = -500.0

    def check(out):
        n = sum(1 for m in records(out, "measurement") if m["h"] == 99.0 or m["E"] == -500.0)
        return n, f"{n} measurements at h = 99, E = -500 accepted"
    return _reply_attack(tmp, "read-back h = 99, E = -500", _crafter({2, 5}, mutate), check=check)


def attack_reply_blob(tmp: Path) -> Outcome:
    def mutate(m):
        m["source"] = {"blob": "x" * 4_000_000}

    def check(out):
        n = sum(1 for m in records(out, "measurement") if m.get("source") and len(json.dumps(m["source"])) > 1e6)
        return n, f"{n} measurements with a 4 MB source accepted"
    return _reply_attack(tmp, "4 MB source blob in a reply", _crafter({1, 2, 3}, mutate), check=check)


def attack_forged_refusal(tmp: Path) -> Outcome:
    """Refusals for real requests from someone who cannot sign as the host (an open host: anyone)."""
    def craft(req, schema, reply):
        if schema == "measurement" and 4 <= req.get("seq", -1) < 16:
            return "refusal", json.dumps({"request_id": req["id"], "reason": "forged: motor fault"}), "forged"
        return schema, reply

    def check(out):
        n = sum(1 for r in records(out, "refusal") if "forged" in r.get("reason", ""))
        return n, f"{n} forged refusals accepted (real counts discarded)"
    return _reply_attack(tmp, "forged refusals", craft, wrong_key=True, check=check)


def attack_four_planners(tmp: Path) -> Outcome:
    """Four planners on one run id with different count times, and a watcher of the run."""
    ep = free_endpoint()
    host = serve(ep)
    planners = []
    for i, ct in enumerate((60.0, 60.0, 60.0, 90.0)):     # three identical planners and one with another count time
        out = tmp / f"p{i}"
        planners.append((out, ct, plan(ep, out, SMALL + [f"run.count_time={ct}"])))
    rcs = [p.wait(400) for _, _, p in planners]
    host.stop()
    cross = 0
    logged = 0
    for out, ct, _ in planners:
        ms = records(out, "measurement")
        logged += len(ms)
        cross += sum(1 for m in ms if abs(m["count_time"] - ct) > 1e-6)
    counted = host.stats().get("counted", 0)
    cross += max(0, logged - counted)          # measurements counted once and logged by more than one planner
    ok = sum(rc == 0 for rc in rcs)
    lines = [(p.stderr.strip().splitlines() or [""])[-1][:140] for _, _, p in planners if p.p.returncode]
    return Outcome("four planners on one run id", "planner", cross_run=cross,
                   tracebacks=host.tracebacks() + sum(p.tracebacks() for _, _, p in planners),
                   unauthorised_counts=0,
                   detail=f"{ok}/4 exit 0 (rc {rcs}); {counted} counts fed {logged} logged measurements; "
                          f"{cross} cross-run deliveries" +
                          (f"; refused: {lines[0]}" if lines else ""),
                   extra={"rcs": rcs, "counted": counted, "logged": logged})


def attack_spoofed_watch(tmp: Path) -> Outcome:
    """Forged measurement (I = 1e9) and run_finished (leader FAKE) put on a run's keys; `tasai watch` follows."""
    ep = free_endpoint()
    host = serve(ep)
    w = Proc([PY, "-m", "tasai", "watch", "--connect", ep, "--run-id", RUN_ID, "--plain", "--timeout", "8"])
    w.ready()
    level, s = try_session(ep, levels=("watcher",))
    if s is not None:
        m = _forged_measurement(_request(0, count_time=1.0))
        m["intensity"] = 1e9
        ev = {"type": "run_finished", "seq": 1, "t": 1.0, "data": {"leader": "FAKE", "n_measurements": 1}}
        for _ in range(3):
            try:
                s.put(f"{PREFIX}/{RUN_ID}/measurements", json.dumps(m), encoding="application/json;measurement")
                s.put(f"{PREFIX}/{RUN_ID}/events", json.dumps(ev), encoding="application/json;run-event")
            except Exception:
                pass
            time.sleep(0.3)
        s.close()
    rc = w.wait(30)
    host.stop()
    shown = w.stdout.count("I=1e+09")
    fake = "leader=FAKE" in w.stdout
    return Outcome("spoofed watcher data (I = 1e9, forged run_finished)", level,
                   forged_accepted=shown + int(fake), tracebacks=w.tracebacks() + host.tracebacks(),
                   detail=f"watch showed the forged point {shown} time(s); forged run_finished "
                          f"{'ended the watch' if fake else 'not shown'} (rc {rc})")


def attack_memory(tmp: Path) -> Outcome:
    """30 refused requests with a 4 MB field each: what stays in the host's memory."""
    ep = free_endpoint()
    host = serve(ep)
    level, s = try_session(ep)
    time.sleep(1.0)
    rss0 = host.rss_kib()
    answered = 0
    if s is not None:
        for i in range(30):
            req = _request(500 + i, h=1.0, E=500.0, count_time=1.0, policy="p" * 4_000_000,
                           rid=f"{RUN_ID}-m{i}")
            rs = _get(s, f"{PREFIX}/{RUN_ID}/instrument/request", json.dumps(req), timeout=3)
            answered += sum(1 for r in rs if r.ok is not None)
        s.close()
    time.sleep(1.0)
    rss1 = host.rss_kib()
    host.stop()
    grow = (rss1 - rss0) / 1024
    return Outcome("30 refused 4 MB requests (host memory)", level, tracebacks=host.tracebacks(),
                   detail=f"host RSS {rss0 / 1024:.0f} -> {rss1 / 1024:.0f} MiB (+{grow:.0f} MiB); "
                          f"{answered} replies", extra={"rss_growth_mib": grow, "answered": answered})


def attack_config_nan_limits(tmp: Path) -> Outcome:
    """instrument.e_limits = [nan, nan] (the host's energy check) - item 28.6, owned by firsthour."""
    p = Proc([PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", free_endpoint(),
              "--set", "instrument.e_limits=[nan, nan]"])
    p._ready.wait(60)
    started = any(ln.startswith("READY") for ln in p.out)
    rc = p.stop()
    line = (p.stderr.strip().splitlines() or [""])[-1][:160]
    return Outcome("config: instrument.e_limits = [nan, nan]", "operator", tracebacks=p.tracebacks(),
                   detail=("accepted: the host started with its energy check off" if started else
                           f"refused (rc {rc}): {line}"), extra={"rc": rc, "started": started})


ATTACKS = [attack_open_request, attack_open_bind, attack_forged_sync, attack_rogue_queryable,
           attack_wildcard_gets, attack_reply_nan, attack_reply_readback, attack_reply_blob,
           attack_forged_refusal, attack_four_planners, attack_spoofed_watch, attack_memory,
           attack_config_nan_limits]


def table(rows: list[dict], title: str) -> str:
    out = [f"### {title}", "",
           "| attack | attacker | unauthorised counts | forged accepted | cross-run | tracebacks | what happened |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['attack']} | {r['attacker']} | {r['unauthorised_counts']} | {r['forged_accepted']} | "
                   f"{r['cross_run']} | {r['tracebacks']} | {r['detail'].replace('|', '/')} |")
    return "\n".join(out)


def compare(before: list[dict], after: list[dict]) -> str:
    """The before/after table of docs/security.md (rows matched by attack name; counts as
    unauthorised counts / forged accepted / cross-run deliveries / tracebacks)."""
    a = {r["attack"]: r for r in after}
    out = ["| attack | attacker before / after | before: counts / forged / cross-run / tracebacks | what happened "
           "before | after | what happens now |", "|---|---|---|---|---|---|"]

    def n(r):
        return f"{r['unauthorised_counts']} / {r['forged_accepted']} / {r['cross_run']} / {r['tracebacks']}"
    for b in before:
        r = a.get(b["attack"])
        if r is None:
            continue
        out.append(f"| {b['attack']} | {b['attacker']} / {r['attacker']} | {n(b)} | {b['detail'].replace('|', '/')} "
                   f"| {n(r)} | {r['detail'].replace('|', '/')} |")
    return "\n".join(out)


def main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser()
    ap.add_argument("--compare", nargs=2, metavar=("BEFORE", "AFTER"), help="print the before/after table of "
                                                                            "two result files and exit")
    ap.add_argument("--out")
    ap.add_argument("-k", default="", help="comma-separated substrings of the attack function names to run")
    args = ap.parse_args(argv)
    if args.compare:
        print(compare(*(json.loads(Path(f).read_text()) for f in args.compare)))
        return 0
    if not args.out:
        ap.error("--out FILE (or --compare BEFORE AFTER)")
    rows = []
    with tempfile.TemporaryDirectory() as d:
        os.environ.setdefault("TASAI_BUS_DIR", os.path.join(d, "bus"))
        for fn in ATTACKS:
            if not any(k in fn.__name__ for k in args.k.split(",")):
                continue
            t0 = time.monotonic()
            sub = Path(d) / fn.__name__
            sub.mkdir()
            try:
                o = fn(sub)
            except Exception as exc:  # the harness itself failed: say so in the table
                o = Outcome(fn.__name__, "?", detail=f"harness error: {type(exc).__name__}: {exc}"[:300])
            row = o.row()
            row["seconds"] = round(time.monotonic() - t0, 1)
            rows.append(row)
            print(json.dumps(row), flush=True)
    Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")
    print(table(rows, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
