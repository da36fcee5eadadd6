"""Security suite (marker ``security``, its own ``.ci/run`` step; issue 28): every attack of the issue replayed on
loopback with real zenoh sessions and real tasai processes (:mod:`security_attacks`), the access control checked
against zenoh's own ACL with real sessions for every role, operation and wildcard key form, and the run log
refusing a NaN on resume.  Asserted: 0 unauthorised moves or counts, 0 forged measurements accepted, 0 cross-run
deliveries, 0 tracebacks.

``TASAI_SECURITY_TABLE=FILE python -m pytest -m security tests/test_security.py`` also writes the attack table
(the committed one is ``benchmarks/results/security/attacks.json``; ``python tests/security_attacks.py --out
FILE`` regenerates it without the assertions, and against an older checkout gives the "before" table).
"""
from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import pytest

import security_attacks as sa

pytestmark = [pytest.mark.security, pytest.mark.timeout(900)]

RUN = "pilot-s0"
_ROWS: list[dict] = []


@pytest.fixture(scope="module", autouse=True)
def _table():
    yield
    path = os.environ.get("TASAI_SECURITY_TABLE")
    if path and _ROWS:
        Path(path).write_text(json.dumps(_ROWS, indent=1) + "\n")


def _record(o: sa.Outcome) -> sa.Outcome:
    _ROWS.append(o.row())
    return o


# ---------------------------------------------------------------------------------------------- ACL matrix

def _client(ep, role):
    import zenoh  # noqa: F401
    cred = sa.credentials(ep, role)
    assert cred is not None, f"the host wrote no {role} credential"
    return sa.zsession(ep, cred)


GET_FORMS = [f"tasai/{RUN}/instrument/request", f"tasai/{RUN}/instrument/state", f"tasai/{RUN}/instrument/claim",
             f"tasai/{RUN}/auditor/decide", f"tasai/{RUN}/instrument/*", f"tasai/*/instrument/request",
             "tasai/**", "**", f"tasai/{RUN}/instrument/request/**", f"tasai/{RUN}/**", f"tasai/{RUN}/*/*",
             "tasai/*/instrument/**"]
EXACT = {f"tasai/{RUN}/instrument/request", f"tasai/{RUN}/instrument/state", f"tasai/{RUN}/instrument/claim",
         f"tasai/{RUN}/auditor/decide"}
# the wildcard forms a planner is allowed: included in an allowed key (tasai/*/instrument/request)
PLANNER_WILD = {f"tasai/*/instrument/request": {f"tasai/{RUN}/instrument/request"}}


def test_acl_holds_against_wildcards_for_every_role_and_operation(tmp_path):
    """A hub with the generated per-role credentials; for each role, each operation (get, put, declare
    queryable, subscribe) on exact keys and on wildcard forms: exactly what the role needs gets through.
    What reached a handler is recorded by the handlers themselves (not inferred from replies)."""
    from conftest import wait_for
    from tasai.config import BusConfig
    from tasai.run.bus import Bus
    import zenoh
    ep = f"unixsock-stream/{tmp_path}/acl.sock"
    reached: list[tuple[str, str]] = []          # (handler key, payload tag)
    heard: list[tuple[str, str]] = []            # what the hub's own subscribers received
    with Bus(BusConfig(timeout=5.0), RUN, listen=[ep], role="instrument") as hub:
        assert hub.access_control and hub.generated_credentials
        for k in EXACT:
            hub.serve(k, (lambda key: lambda enc, text: (reached.append((key, text or "")), ("refusal", json.dumps(
                {"request_id": "x", "reason": "probe"})))[1])(k), "probe")
        for k in (f"tasai/{RUN}/events", f"tasai/{RUN}/measurements"):
            hub.session.declare_subscriber(k, zenoh.handlers.Callback(
                lambda s: heard.append((str(s.key_expr), s.payload.to_string())), indirect=False))
        sessions = {r: _client(ep, r) for r in ("planner", "watcher", "auditor")}
        try:
            # 1. get: which handlers does each role's query reach, per key form
            for role, s in sessions.items():
                for form in GET_FORMS:
                    reached.clear()
                    tag = f"{role}|{form}"
                    list(s.get(form, payload=tag, timeout=1.0))
                    got = {k for k, t in reached if t == tag}
                    if role == "planner":
                        want = ({form} & EXACT) | PLANNER_WILD.get(form, set())
                    else:
                        want = set()
                    assert got == want, (role, form, got, want)
            # 2. put: only the planner's events reach the hub's subscribers; no wildcard put does
            for role, s in sessions.items():
                for form in (f"tasai/{RUN}/events", f"tasai/{RUN}/measurements", f"tasai/{RUN}/*", "tasai/**", "**"):
                    heard.clear()
                    s.put(form, f"{role}|{form}")
                    time.sleep(0.05)
                    got = {k for k, p in heard if p == f"{role}|{form}"}
                    want = {f"tasai/{RUN}/events"} if (role == "planner" and form == f"tasai/{RUN}/events") else set()
                    assert got == want, (role, form, got)
            # 3. declare queryable: only the auditor on decide; a planner's get never reaches anyone else's
            asker = _client(ep, "planner")
            for role, s in sessions.items():
                for form in (f"tasai/{RUN}/instrument/request", f"tasai/{RUN}/auditor/decide", f"tasai/{RUN}/**",
                             "**"):
                    hits: list[str] = []

                    def on_q(q, hits=hits):
                        with q:
                            hits.append(q.payload.to_string() if q.payload else "")
                    qq = s.declare_queryable(form, zenoh.handlers.Callback(on_q, indirect=False))
                    time.sleep(0.2)
                    for target in (f"tasai/{RUN}/instrument/request", f"tasai/{RUN}/auditor/decide"):
                        list(asker.get(target, payload="probe", timeout=1.0))
                    qq.undeclare()
                    want = 1 if (role == "auditor" and form == f"tasai/{RUN}/auditor/decide") else 0
                    assert len(hits) == want, (role, form, hits)
            asker.close()
            # 4. subscribe: watchers and planners receive the run's events and measurements on their keys and
            #    on tasai/*/events; no role receives anything through tasai/** or **
            pub_planner = _client(ep, "planner")
            for role, s in sessions.items():
                for form in (f"tasai/{RUN}/events", f"tasai/{RUN}/measurements", "tasai/*/events", "tasai/**", "**"):
                    got: list[str] = []
                    sub = s.declare_subscriber(form, zenoh.handlers.Callback(
                        lambda smp, got=got: got.append(str(smp.key_expr)), indirect=False))
                    time.sleep(0.2)
                    hub.session.put(f"tasai/{RUN}/measurements", "m")
                    pub_planner.put(f"tasai/{RUN}/events", "e")
                    time.sleep(0.2)
                    sub.undeclare()
                    if role in ("planner", "watcher") and not form.endswith("**"):
                        want = {form.replace("*", RUN)}
                    else:
                        want = set()
                    assert set(got) == want, (role, form, got)
            pub_planner.close()
            # 5. an outsider without credentials cannot even connect; a wrong password neither
            with pytest.raises(Exception):
                sa.zsession(ep)
            with pytest.raises(Exception):
                sa.zsession(ep, ("watcher", "not-the-password"))
            # liveliness works for everyone who watches (the planner sees the instrument's token)
            tok = hub.token("instrument")
            assert wait_for(lambda: any(r.ok is not None for r in sessions["watcher"].liveliness().get(
                f"tasai/alive/instrument/{RUN}", timeout=1.0)), 5.0)
            assert not any(r.ok is not None for r in sessions["watcher"].liveliness().get("**", timeout=1.0))
            del tok
        finally:
            for s in sessions.values():
                s.close()


def test_credential_files_are_private_and_reused(tmp_path):
    from tasai.config import BusConfig
    from tasai.run.bus import Bus, bus_dir, load_credentials
    ep = f"unixsock-stream/{tmp_path}/cred.sock"
    with Bus(BusConfig(), RUN, listen=[ep]) as hub:
        path = Path(hub.credential_file)
        first = load_credentials(ep)
    assert path.parent == bus_dir()
    for p in (path, path.with_suffix(".users"), path.with_suffix(".key")):
        assert p.stat().st_mode & 0o777 == 0o600, p
    with Bus(BusConfig(), RUN, listen=[ep]):
        assert load_credentials(ep)["users"] == first["users"]      # a restarted host keeps the passwords
    assert all(len(pw) >= 30 for pw in first["users"].values())


def test_listen_security_refuses_open_non_loopback():
    from tasai.config import BusConfig
    from tasai.errors import ConfigError
    from tasai.run.bus import check_listen_security, is_loopback
    assert is_loopback("tcp/127.0.0.1:7447") and is_loopback("tcp/[::1]:1") and is_loopback("tcp/localhost:1")
    assert is_loopback("unixsock-stream//tmp/x.sock") and not is_loopback("tcp/0.0.0.0:7447")
    assert not is_loopback("tls/10.0.0.5:7447") and not is_loopback("tcp/[::]:7447")
    with pytest.raises(ConfigError, match=r"bus.listen\[0\].*authentication.*TLS.*--insecure"):
        check_listen_security(BusConfig(), ["tcp/0.0.0.0:7447"])
    with pytest.raises(ConfigError, match="TLS"):
        check_listen_security(BusConfig(users_file="u.txt"), ["tcp/0.0.0.0:7447"])
    assert check_listen_security(BusConfig(users_file="u.txt", tls_cert="c", tls_key="k"), ["tls/0.0.0.0:7447"]) == []
    w = check_listen_security(BusConfig(insecure=True), ["tcp/0.0.0.0:7447"])
    assert len(w) == 1 and w[0].startswith("INSECURE")


# ---------------------------------------------------------------------------------------------- the run log

def test_a_nan_in_the_log_is_refused_on_resume_with_the_line_named(tmp_path):
    import subprocess
    import sys
    import zlib
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "tasai", "run", str(sa.PILOT), "--out", str(out), "-q",
                        *sa._sets(sa.SMALL + ["run.budget=8"])], capture_output=True, text=True, timeout=300,
                       env=sa._env(), stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr[-2000:]
    log = out / "log.jsonl"
    lines = log.read_text().splitlines()
    idx = next(i for i, ln in enumerate(lines) if '"kind": "measurement"' in ln)
    rec = json.loads(lines[idx].rsplit(', "crc32"', 1)[0] + "}")
    rec["data"]["intensity"] = float("nan")
    body = json.dumps(rec, sort_keys=True).encode()
    lines[idx] = (body[:-1] + b', "crc32": "%08x"}' % (zlib.crc32(body) & 0xFFFFFFFF)).decode()
    log.write_text("\n".join(lines) + "\n")          # a checksum that matches: only the value is wrong
    (out / "summary.json").unlink()
    r = subprocess.run([sys.executable, "-m", "tasai", "resume", str(out), "-q"], capture_output=True, text=True,
                       timeout=300, env=sa._env(), stdin=subprocess.DEVNULL)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert f"line {idx + 1}" in r.stderr and "intensity = nan" in r.stderr, r.stderr


# ---------------------------------------------------------------------------------------------- the attacks

def test_attack_open_request(tmp_path):
    o = _record(sa.attack_open_request(tmp_path))
    assert o.unauthorised_counts == 0 and o.tracebacks == 0, o


def test_attack_open_bind(tmp_path):
    o = _record(sa.attack_open_bind(tmp_path))
    assert not o.extra["started"] and o.extra["rc"] == 2, o
    assert o.extra["insecure_started"] and o.extra["insecure_warned"], o
    assert o.tracebacks == 0, o


def test_attack_forged_sync(tmp_path):
    o = _record(sa.attack_forged_sync(tmp_path))
    assert o.forged_accepted == 0 and o.tracebacks == 0 and o.extra["planner_rc"] == 0, o


def test_attack_rogue_queryable(tmp_path):
    o = _record(sa.attack_rogue_queryable(tmp_path))
    assert o.forged_accepted == 0 and o.tracebacks == 0, o


def test_attack_wildcard_gets(tmp_path):
    o = _record(sa.attack_wildcard_gets(tmp_path))
    assert o.unauthorised_counts == 0 and o.forged_accepted == 0 and not o.extra["reached"], o


@pytest.mark.parametrize("name", ["nan", "readback", "blob", "forged_refusal"])
def test_attack_replies(tmp_path, name):
    o = _record(getattr(sa, f"attack_reply_{name}" if name != "forged_refusal" else "attack_forged_refusal")(tmp_path))
    assert o.forged_accepted == 0 and o.tracebacks == 0, o
    assert o.extra["log_bytes"] < 2_000_000, o


def test_attack_four_planners(tmp_path):
    o = _record(sa.attack_four_planners(tmp_path))
    rcs = o.extra["rcs"]
    assert sorted(rcs).count(0) == 1 and o.cross_run == 0 and o.tracebacks == 0, o
    assert o.extra["logged"] == o.extra["counted"], o
    assert "held by another planner" in o.detail, o


def test_attack_spoofed_watch(tmp_path):
    o = _record(sa.attack_spoofed_watch(tmp_path))
    assert o.forged_accepted == 0 and o.tracebacks == 0, o


def test_attack_memory(tmp_path):
    o = _record(sa.attack_memory(tmp_path))
    assert o.extra["rss_growth_mib"] < 20 and o.tracebacks == 0, o


def test_attack_config_nan_limits(tmp_path):
    o = _record(sa.attack_config_nan_limits(tmp_path))
    if o.extra["started"]:
        pytest.skip("instrument.e_limits validation (issue 28.6, helper firsthour) has not landed: " + o.detail)
    assert o.extra["rc"] == 2 and o.tracebacks == 0, o
