"""The bus: distributed runs over zenoh (planner, instrument host and auditor host as separate processes).

Key-expression layout (``P`` = ``[bus] prefix``, default ``tasai``; ``R`` = the run id)::

    P/R/instrument/request   queryable  measurement-request in  ->  measurement | refusal out (signed)
    P/R/instrument/state     queryable  (no payload)           ->  instrument state (position, clock, instance)
    P/R/instrument/claim     queryable  {"op": "claim"|"release", "nonce"} + lease secret -> state | refusal
    P/R/measurements         publications (BLOCK): every *new* measurement the instrument host counted (signed)
    P/R/events               publications (BLOCK): run-event messages from the planner
    P/R/auditor/decide       queryable  audit-request in       ->  audit-decision out
    P/alive/instrument/R     liveliness token of the instrument host serving run R
    P/alive/auditor/R        liveliness token of the auditor host serving run R
    P/alive/planner/R        liveliness token of the planner running R

Topology: the instrument host is the hub.  It listens (peer mode); the planner, the auditor host and any
``tasai watch`` connect to it in client mode, and zenoh routes between the clients through the hub
(peers do not forward for other peers, so the clients must not be peers).  On one machine nothing needs
configuring: the host listens on loopback and writes generated credentials (mode 0600) that the others find::

    tasai instrument serve run.toml                      # tcp/127.0.0.1:7447; prints READY ... and the credential file
    tasai auditor serve run.toml --connect tcp/127.0.0.1:7447
    tasai run run.toml --connect tcp/127.0.0.1:7447
    tasai watch --connect tcp/127.0.0.1:7447 --run-id pilot-s0

Across machines the host needs users, roles and TLS (it refuses to listen off loopback without them, unless
``--insecure``; docs/security.md has the whole recipe)::

    tasai instrument serve run.toml --listen tls/0.0.0.0:7447     # with, in its TOML:
    [bus]
    users_file = "/etc/tasai/users.txt"     # 'user:password' lines; every peer authenticates
    roles = { planner = ["alice"], auditor = ["llm-host"], watcher = ["viewer"] }   # deny by default
    tls_cert = "instr.pem"                  # tls_key = "instr.key"; tls_root_ca for mutual TLS
    host_key = "/etc/tasai/host.key"        # Ed25519: the host signs every reply
    # and on the planner's side:
    user = "alice"                          # password_env = "TASAI_BUS_PASSWORD" (or password_file)
    tls_root_ca = "ca.pem"                  # connect to tls/instr-host:7447
    host_public_key = "host.pub"            # replies not signed by this key are ignored

Every payload is JSON validated against its schema (:mod:`tasai.schemas`) on *both* sides.  The reply
encoding names the schema (``application/json;measurement``, ``application/json;refusal``, ...), so a
reply is decoded with the schema it claims and rejected if it does not match.

Semantics
---------
* **Timeouts everywhere.**  Every query carries an explicit timeout; "no ok reply" (no replier, a denied
  query, a replier killed mid-request, an expired lease) is a failure, never a result.
* **One owner per run.**  The planner claims the run with a secret (kept in its run folder,
  ``bus-lease.json``, mode 0600, so ``tasai resume`` is the same owner); the first claim holds the run (a
  lease the host keeps in its record) until the planner releases it when the run finishes.  A request
  without the holder's secret is refused; another planner's claim is refused with a line saying so
  (:class:`RunOwned`).  Request ids carry the run's nonce (``R-NONCE-SEQ``), derived from the secret.
* **Idempotent by request id; the host's record is authoritative.**  :class:`InstrumentServer` keeps
  ``id -> reply`` for the last ``bus.table_size`` requests in memory and every measurement in its own
  record on disk (appended and fsynced before the reply leaves); a repeated id returns the stored reply and
  never counts again; the same id with a different request is refused; a refused request's payload is never
  kept.  A restarted host restores its lease, its table and the instrument's position and clock from that
  record; :class:`RemoteInstrument` notices the new instance, claims the run again and resends the
  in-flight request with the *same* id.  No client can hand the host a measurement, a position or a clock.
  The simulated instrument derives the noise of request ``seq`` from the run seed and ``seq``
  (tasai.run.streams), so a re-count of a request whose reply was never recorded is identical to the lost
  one: the planner receives every measurement exactly once and the run matches an uninterrupted one.
* **Replies the planner can trust.**  The host signs every reply and every published measurement with its
  Ed25519 key (over the key expression, the schema, the request's digest and the text); the planner (and
  ``tasai watch``) use only what verifies against the host's public key, and only a measurement that is
  finite, schema-valid, at most ``bus.max_message_bytes`` and whose read-back (h, k, l, E) is within
  ``bus.readback_tolerance_*`` of the request; anything else is ignored with the reason
  (``reply_rejected``) and the request resent, and after ``bus.reply_attempts`` such replies the point is
  logged as refused.
* **Dead peers are seen through liveliness.**  Killing a host (even ``kill -9``) drops its token within
  milliseconds (the OS closes the socket); a hung host is detected when the link lease expires
  (``[bus] lease``, default 2 s).  :class:`RemoteInstrument` then pauses, reports ``instrument_lost`` /
  ``instrument_back`` through ``on_event``, and continues when the instrument returns (up to
  ``[bus] reconnect_timeout``).  :class:`RemoteAuditor` falls back to a deterministic auditor when the
  remote one is dead, slow (``[bus] audit_timeout``) or replies with an invalid decision, and marks the
  decision ``fallback=True`` with the reason.
* **Access control** (:func:`access_control`): every peer authenticates (zenoh usrpwd: challenge/response,
  the password never crosses the wire); the listening host denies by default and allows each role exactly
  the operations on exactly the keys it needs; a wildcard key expression is allowed only where every key it
  covers is, so ``P/R/instrument/*``, ``P/**`` or ``**`` reach nothing.  Whoever sent a request, the
  instrument host re-validates it: size, lease, schema, run id, reachability with the driver's own model, then
  the driver's own limits (kinematics, motor limits, count-time bounds).  Passwords are read from
  ``password_env`` or ``password_file`` at open time, never stored in a printed config (:func:`redact`).
* **Bounded.**  zenoh reassembles no message above ``max(bus.max_audit_bytes, bus.max_message_bytes)``; a
  queryable answers an oversized payload with an error without reading it; subscribers drop oversized
  samples.
* **Embedded default.**  :func:`embedded_pair` runs the instrument server and its client on *one* zenoh
  session with no listen and no connect endpoints (peer mode, scouting off): no network port is opened,
  yet every measurement goes through the same queryable, schema validation and idempotency code as a
  distributed run.  Local queryables answer local gets; the cost is about 0.1-0.3 ms per measurement
  (``tasai.bench.latency_bus``).
* **Process hygiene.**  Queryables are drained by daemon Python threads (channel handlers) and
  liveliness/subscriber callbacks run as non-blocking ``indirect=False`` callbacks, so an unclosed session
  can never keep the interpreter alive at exit; every :class:`Bus` is also closed by an ``atexit`` hook.
  Shared memory is off by default (``[bus] shared_memory``) so no ``/dev/shm`` file is left behind.
"""
from __future__ import annotations

import atexit
import collections
import hashlib
import ipaddress
import json
import math
import os
import queue
import re
import secrets
import socket
import sys
import threading
import time
import uuid
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import jsonschema

from tasai.config import BusConfig
from tasai.errors import ConfigError, RequestRefused, TransportError, UsageError, ValidationError
from tasai.instrument import InstrumentDriver, InstrumentModel, Position
from tasai.messages import AuditDecision, AuditReply, AuditRequest, Measurement, MeasurementRequest, Refusal, RunEvent
from tasai.planning.policy import Auditor
from tasai.schemas import decode, decode_obj, encode, validate

__all__ = [
    "BusError", "Keys", "Bus", "InstrumentServer", "RemoteInstrument", "AuditorServer", "RemoteAuditor",
    "EventPublisher", "Watcher", "watch", "embedded_pair", "connect_instrument", "connect_auditor",
    "zenoh_config", "redact", "read_password", "check_endpoint", "free_tcp_port", "RunOwned", "is_loopback",
    "load_credentials", "access_control", "check_listen_security", "run_lease",
]


class BusError(TransportError):
    """The bus could not deliver: no peer, a timeout, an invalid reply, a peer error."""


class RunOwned(UsageError):
    """Another planner holds the run's lease on the instrument host (one owner per run; exit 2 like another
    process writing the run folder)."""


# ---------------------------------------------------------------------------------------------- layout

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _chunk(value: str, what: str) -> str:
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ConfigError(what, f"{value!r} is not usable in a key expression: use letters, digits, '_', '-', '.'")
    return value


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run (see the module docstring)."""
    prefix: str
    run_id: str

    def __post_init__(self):
        for part in self.prefix.split("/"):
            _chunk(part, "bus.prefix")
        _chunk(self.run_id, "run_id")

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.run_id}"

    @property
    def request(self) -> str:
        return f"{self.base}/instrument/request"

    @property
    def state(self) -> str:
        return f"{self.base}/instrument/state"

    @property
    def claim(self) -> str:
        return f"{self.base}/instrument/claim"

    @property
    def measurements(self) -> str:
        return f"{self.base}/measurements"

    @property
    def events(self) -> str:
        return f"{self.base}/events"

    @property
    def decide(self) -> str:
        return f"{self.base}/auditor/decide"

    def alive(self, component: str) -> str:
        return f"{self.prefix}/alive/{_chunk(component, 'component')}/{self.run_id}"


def _enc(name: str) -> str:
    return f"application/json;{name}"


def _enc_name(encoding: Any) -> str | None:
    s = str(encoding)
    if s.startswith("application/json;"):
        return s.split(";", 1)[1]
    return None


# ---------------------------------------------------------------------------------------------- config

_ENDPOINT = re.compile(r"^(tcp|tls|udp|quic|ws|unixsock-stream)/(.+)$")


def check_endpoint(ep: str, key: str) -> str:
    m = _ENDPOINT.match(ep) if isinstance(ep, str) else None
    if not m:
        raise ConfigError(key, f"{ep!r} is not an endpoint; use tcp/HOST:PORT, tls/HOST:PORT, quic/HOST:PORT, "
                               f"ws/HOST:PORT, udp/HOST:PORT or unixsock-stream/PATH")
    if m.group(1) != "unixsock-stream":
        addr = m.group(2).split("#", 1)[0]
        host, sep, port = addr.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ConfigError(key, f"{ep!r}: expected {m.group(1)}/HOST:PORT with a port 0-65535")
    return ep


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A currently free TCP port (bind to port 0 and release it; a small race is possible)."""
    with socket.socket(socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET) as s:
        s.bind((host.strip("[]"), 0))
        return s.getsockname()[1]


def resolve_port0(endpoints: Iterable[str]) -> list[str]:
    """Replace a port 0 in tcp/tls/ws/quic endpoints with a free port, so it can be reported (READY line)."""
    out = []
    for ep in endpoints:
        m = _ENDPOINT.match(ep)
        if m and m.group(1) in ("tcp", "tls", "ws", "quic", "udp"):
            addr, hash_, rest = m.group(2).partition("#")
            host, _, port = addr.rpartition(":")
            if port == "0" and m.group(1) != "udp":
                ep = f"{m.group(1)}/{host}:{free_tcp_port(host)}{hash_}{rest}"
        out.append(ep)
    return out


def read_password(cfg: BusConfig) -> str | None:
    """The password from ``password_env`` or ``password_file``; None when no user is configured."""
    if cfg.password_env and cfg.password_file:
        raise ConfigError("bus.password_env", "give either password_env or password_file, not both")
    pw = None
    if cfg.password_env:
        pw = os.environ.get(cfg.password_env)
        if pw is None:
            raise ConfigError("bus.password_env", f"environment variable {cfg.password_env!r} is not set")
    elif cfg.password_file:
        try:
            with open(cfg.password_file, encoding="utf-8") as f:
                pw = f.readline().rstrip("\r\n")
        except OSError as exc:
            raise ConfigError("bus.password_file", f"cannot read {cfg.password_file!r}: {exc.strerror}") from None
    if cfg.user and not pw:
        raise ConfigError("bus.user", f"user {cfg.user!r} needs a password: set bus.password_env (an environment "
                                      f"variable name) or bus.password_file")
    if pw and not cfg.user:
        raise ConfigError("bus.user", "a password is configured but no user; set bus.user")
    return pw


_SECRET = re.compile(r"(pass(word)?|secret|token|api[_-]?key|credential)", re.I)


def redact(obj: Any) -> Any:
    """A copy of a config mapping with secret values replaced by '***' (names of env vars/files are kept)."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            ks = str(k)
            if _SECRET.search(ks) and not ks.endswith(("_env", "_file", "_env_var")) and v not in (None, ""):
                out[k] = "***"
            else:
                out[k] = redact(v)
        return out
    if isinstance(obj, list):
        return [redact(v) for v in obj]
    return obj


def _check_file(path: str | None, key: str) -> None:
    if path is not None and not os.path.isfile(path):
        raise ConfigError(key, f"file {path!r} not found")


# ---------------------------------------------------------------------------------------------- security

def _host_of(ep: str) -> str | None:
    m = _ENDPOINT.match(ep) if isinstance(ep, str) else None
    if not m or m.group(1) == "unixsock-stream":
        return None
    return m.group(2).split("#", 1)[0].rpartition(":")[0].strip("[]")


def is_loopback(ep: str) -> bool:
    """True for endpoints only this machine can reach: unix sockets and 127.0.0.0/8, ::1, ``localhost``."""
    if isinstance(ep, str) and ep.startswith("unixsock-stream/"):
        return True
    host = _host_of(ep)
    if host is None:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _normal_ep(ep: str) -> str:
    """The endpoint as a host names it (``localhost`` and any 127.x address are 127.0.0.1)."""
    m = _ENDPOINT.match(ep)
    host = _host_of(ep)
    if m is None or host is None:
        return ep
    port = m.group(2).split("#", 1)[0].rpartition(":")[2]
    if host == "localhost" or (host.count(".") == 3 and host.startswith("127.")):
        host = "127.0.0.1"
    elif ":" in host:
        host = f"[{host}]"
    return f"{m.group(1)}/{host}:{port}"


def _tag(ep: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", _normal_ep(ep)).strip("_")[:180]


def bus_dir(cfg: BusConfig | None = None, create: bool = False) -> Path:
    """Where hosts keep generated credentials, keys and their record: ``bus.credentials_dir``, else
    ``$TASAI_BUS_DIR``, else ``~/.local/share/tasai/bus`` (mode 0700)."""
    d = (cfg.credentials_dir if cfg is not None and cfg.credentials_dir else None) or os.environ.get("TASAI_BUS_DIR") \
        or os.path.join(os.path.expanduser("~"), ".local", "share", "tasai", "bus")
    p = Path(d)
    if create:
        p.mkdir(parents=True, exist_ok=True, mode=0o700)
        try:
            os.chmod(p, 0o700)
        except OSError:
            pass
    return p


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` with mode 0600 (created so: never readable by others, not even briefly)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, text.encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)


def _private_key_pem(key) -> str:
    from cryptography.hazmat.primitives import serialization
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption()).decode()


def _public_key_pem(key) -> str:
    from cryptography.hazmat.primitives import serialization
    return key.public_key().public_bytes(serialization.Encoding.PEM,
                                         serialization.PublicFormat.SubjectPublicKeyInfo).decode()


def _load_private_key(path: str, field: str):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    try:
        key = serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
    except OSError as exc:
        raise ConfigError(field, f"cannot read {path!r}: {exc.strerror}") from None
    except (ValueError, TypeError) as exc:
        raise ConfigError(field, f"{path!r} is not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ConfigError(field, f"{path!r} is not an Ed25519 key (make one with `openssl genpkey -algorithm "
                                 f"ed25519 -out host.key`)")
    return key


def _load_public_key(pem: str | bytes, field: str, where: str):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
    try:
        key = serialization.load_pem_public_key(pem.encode() if isinstance(pem, str) else pem)
    except (ValueError, TypeError) as exc:
        raise ConfigError(field, f"{where} is not a PEM public key ({exc})") from None
    if not isinstance(key, Ed25519PublicKey):
        raise ConfigError(field, f"{where} is not an Ed25519 public key")
    return key


def host_signing_key(cfg: BusConfig, listen: list[str]):
    """The host's Ed25519 key: ``bus.host_key``, else the one generated (once) beside the credentials of its
    first listen endpoint.  Returns ``(key, path or None)``."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    if cfg.host_key:
        return _load_private_key(cfg.host_key, "bus.host_key"), Path(cfg.host_key)
    if not listen:
        return None, None
    d = bus_dir(cfg, create=True)
    path = d / f"{_tag(listen[0])}.key"
    if path.exists():
        return _load_private_key(str(path), "bus.host_key"), path
    key = Ed25519PrivateKey.generate()
    _write_private(path, _private_key_pem(key))
    return key, path


GENERATED_ROLES = ("planner", "auditor", "watcher")


def host_credentials(cfg: BusConfig, listen: list[str], key) -> tuple[Path, dict[str, Any]]:
    """Write (or reuse) the credential file of a listening host: ``DIR/<endpoint>.json``, mode 0600, with the
    host's public key and - when the host has no ``users_file`` and is not insecure - one generated password
    per role (planner, auditor, watcher) and their ``user:password`` dictionary ``DIR/<endpoint>.users``.
    A restarted host reuses the passwords, so connected clients get back in."""
    d = bus_dir(cfg, create=True)
    path = d / f"{_tag(listen[0])}.json"
    old: dict[str, Any] = {}
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            old = {}
    generate = not cfg.users_file and not cfg.insecure
    users: dict[str, str] = {}
    if generate:
        prev = old.get("users") if isinstance(old.get("users"), dict) else {}
        users = {r: (prev.get(r) if isinstance(prev.get(r), str) and len(prev.get(r)) >= 20
                     else secrets.token_urlsafe(24)) for r in GENERATED_ROLES}
    doc = {"endpoints": [_normal_ep(e) for e in listen], "host_public_key": _public_key_pem(key) if key else None,
           "users": users, "written_by": f"tasai pid {os.getpid()}"}
    if generate:
        upath = d / f"{_tag(listen[0])}.users"
        _write_private(upath, "".join(f"{u}:{pw}\n" for u, pw in users.items()))
        doc["users_file"] = str(upath)
    _write_private(path, json.dumps(doc, indent=1) + "\n")
    if key is not None:
        pub = d / f"{_tag(listen[0])}.pub"
        pub.write_text(_public_key_pem(key))
    return path, doc


def load_credentials(ep: str, cfg: BusConfig | None = None) -> dict[str, Any] | None:
    """The credential file for connecting to ``ep``: ``bus.credentials`` if given, else the one a host on this
    machine wrote for that endpoint (None if there is none)."""
    if cfg is not None and cfg.credentials:
        try:
            doc = json.loads(Path(cfg.credentials).read_text())
        except OSError as exc:
            raise ConfigError("bus.credentials", f"cannot read {cfg.credentials!r}: {exc.strerror}") from None
        except ValueError:
            raise ConfigError("bus.credentials", f"{cfg.credentials!r} is not a tasai credential file (JSON)") from None
        if not isinstance(doc, dict):
            raise ConfigError("bus.credentials", f"{cfg.credentials!r} is not a tasai credential file")
        return doc
    path = bus_dir(cfg) / f"{_tag(ep)}.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def check_listen_security(cfg: BusConfig, listen: list[str]) -> list[str]:
    """Refuse an unsafe listen endpoint (ConfigError naming it) or, with ``bus.insecure``, return the loud
    warnings to print.  A non-loopback endpoint needs ``users_file`` and TLS (``tls/`` or ``quic/`` with
    ``tls_cert``); a loopback one is authenticated with generated credentials unless ``users_file`` is given."""
    warnings: list[str] = []
    for i, ep in enumerate(listen):
        if is_loopback(ep):
            if cfg.insecure and not cfg.users_file:
                warnings.append(f"INSECURE: {ep} accepts anyone on this machine without authentication "
                                f"(bus.insecure / --insecure)")
            continue
        missing = []
        if not cfg.users_file:
            missing.append("authentication (bus.users_file)")
        if not (ep.startswith(("tls/", "quic/")) and cfg.tls_cert):
            missing.append("TLS (a tls/HOST:PORT endpoint with bus.tls_cert and bus.tls_key)")
        if not missing:
            continue
        if not cfg.insecure:
            raise ConfigError(f"bus.listen[{i}]", f"{ep} is reachable from other machines and has no "
                                                  f"{' and no '.join(missing)}; configure them (docs/security.md), "
                                                  f"listen on loopback (tcp/127.0.0.1:PORT), or pass --insecure "
                                                  f"to run an open instrument host anyway")
        warnings.append(f"INSECURE: {ep} is reachable from other machines with no {' and no '.join(missing)}: "
                        f"anyone who can reach it may move the motors and count (--insecure)")
    return warnings


def _role_users(cfg: BusConfig, users_file: str, generated: bool) -> dict[str, list[str]]:
    """Users per role on a listening host (deny by default: a user in no role may do nothing)."""
    known = _usernames(users_file)
    if generated:
        return {r: [r] for r in GENERATED_ROLES if r in known}
    if cfg.roles is not None:
        out = {r: list(u) for r, u in cfg.roles.items()}
        for r, us in out.items():
            unknown = [u for u in us if u not in known]
            if unknown:
                raise ConfigError(f"bus.roles.{r}", f"{unknown} are not in users_file {users_file!r} "
                                                    f"(users there: {known})")
        return out
    if cfg.instrument_users is not None:
        unknown = [u for u in cfg.instrument_users if u not in known]
        if unknown:
            raise ConfigError("bus.instrument_users", f"{unknown} are not in users_file {users_file!r} "
                                                      f"(users there: {known})")
        return {"planner": list(cfg.instrument_users),
                "watcher": [u for u in known if u not in cfg.instrument_users]}
    out: dict[str, list[str]] = {}
    nameless = []
    for u in known:
        if u in ("planner", "instrument", "auditor", "watcher"):
            out.setdefault(u, []).append(u)
        else:
            nameless.append(u)
    if nameless:
        raise ConfigError("bus.roles", f"users {nameless} of {users_file!r} have no role; give "
                                       f"[bus.roles] planner = [...], auditor = [...], watcher = [...] "
                                       f"(users named after a role get that role)")
    return out


def access_control(prefix: str, roles: dict[str, list[str]]) -> dict[str, Any]:
    """zenoh access control of a listening host: **deny by default**; each role is allowed exactly the
    messages it needs on exactly its keys.  zenoh allows a message only if an allow rule's key expression
    *includes* the message's key expression, so a wildcard query, subscription or queryable
    (``P/R/instrument/*``, ``P/**``, ``**``) is denied unless the role may use every key it covers
    (``tests/test_bus.py::test_acl_*`` checks this against zenoh with real sessions)."""
    P = prefix
    inst = [f"{P}/*/instrument/request", f"{P}/*/instrument/state", f"{P}/*/instrument/claim"]
    decide = [f"{P}/*/auditor/decide"]
    watched = [f"{P}/*/events", f"{P}/*/measurements"]
    alive = [f"{P}/alive/*/*"]
    R = {
        # planner: asks the instrument and the auditor, publishes events, watches its run
        "planner-asks": (["query"], ["ingress"], inst + decide),
        "planner-answers": (["reply"], ["egress"], inst + decide),
        "planner-sees-queryables": (["declare_queryable"], ["egress"], inst + decide),
        "planner-publishes": (["put"], ["ingress"], [f"{P}/*/events"]),
        "planner-sees-subscribers": (["declare_subscriber"], ["egress"], [f"{P}/*/events"]),
        "planner-token": (["liveliness_token"], ["ingress"], [f"{P}/alive/planner/*"]),
        # watcher: subscribes to events and measurements
        "watch-subscribe": (["declare_subscriber"], ["ingress"], watched),
        "watch-receive": (["put"], ["egress"], watched),
        "alive-watch": (["declare_liveliness_subscriber", "liveliness_query"], ["ingress"], alive),
        "alive-receive": (["liveliness_token", "reply"], ["egress"], alive),
        # auditor host: serves decide
        "auditor-serves": (["declare_queryable"], ["ingress"], decide),
        "auditor-asked": (["query"], ["egress"], decide),
        "auditor-answers": (["reply"], ["ingress"], decide),
        "auditor-token": (["liveliness_token"], ["ingress"], [f"{P}/alive/auditor/*"]),
        # a remote instrument host (when the hub is another process)
        "instrument-serves": (["declare_queryable"], ["ingress"], inst),
        "instrument-asked": (["query"], ["egress"], inst),
        "instrument-answers": (["reply"], ["ingress"], inst),
        "instrument-publishes": (["put"], ["ingress"], [f"{P}/*/measurements"]),
        "instrument-sees-subscribers": (["declare_subscriber"], ["egress"], [f"{P}/*/measurements"]),
        "instrument-token": (["liveliness_token"], ["ingress"], [f"{P}/alive/instrument/*"]),
    }
    by_role = {
        "planner": ["planner-asks", "planner-answers", "planner-sees-queryables", "planner-publishes",
                    "planner-sees-subscribers", "planner-token", "watch-subscribe", "watch-receive", "alive-watch",
                    "alive-receive"],
        "watcher": ["watch-subscribe", "watch-receive", "alive-watch", "alive-receive"],
        "auditor": ["auditor-serves", "auditor-asked", "auditor-answers", "auditor-token", "alive-watch",
                    "alive-receive"],
        "instrument": ["instrument-serves", "instrument-asked", "instrument-answers", "instrument-publishes",
                       "instrument-sees-subscribers", "instrument-token", "alive-watch", "alive-receive"],
    }
    rules = [{"id": rid, "messages": m, "flows": f, "permission": "allow", "key_exprs": k}
             for rid, (m, f, k) in R.items()]
    subjects, policies = [], []
    for role, users in roles.items():
        if not users:
            continue
        subjects.append({"id": f"role-{role}", "usernames": list(users)})
        policies.append({"rules": by_role[role], "subjects": [f"role-{role}"]})
    if not subjects:      # nobody may do anything; zenoh wants at least one subject per policy list
        return {"enabled": True, "default_permission": "deny", "rules": [], "subjects": [], "policies": []}
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# signatures: the host signs every reply (and every measurement it publishes) with Ed25519 over the key, the
# schema, the digest of the request it answers and the reply text; the planner verifies before it logs
_SIG_DOMAIN = b"tasai-bus-signature-1\n"


def signed_bytes(key: str, schema: str, request: bytes | None, text: str) -> bytes:
    return b"".join([_SIG_DOMAIN, key.encode(), b"\n", schema.encode(), b"\n",
                     hashlib.sha256(request or b"").digest(), b"\n", text.encode()])


def _strict_json(text: str) -> Any:
    """JSON without NaN/Infinity (Python's json accepts them; the run log and the physics must never)."""
    def bad(c):
        raise ValidationError(f"non-finite number {c} in a message")
    return json.loads(text, parse_constant=bad)


def run_lease(folder: Path | None) -> dict[str, str]:
    """The planner's lease secret and run nonce for a distributed run: kept in ``folder/bus-lease.json``
    (mode 0600) so ``tasai resume`` re-attaches as the same owner; a new pair when there is no folder.
    The nonce (public: it is in every request id) is derived from the secret (never sent)."""
    if folder is not None:
        path = Path(folder) / "bus-lease.json"
        try:
            doc = json.loads(path.read_text())
            if isinstance(doc.get("token"), str) and len(doc["token"]) >= 32:
                return {"token": doc["token"], "nonce": _nonce_of(doc["token"])}
        except (OSError, ValueError, AttributeError):
            pass
    token = secrets.token_hex(32)
    lease = {"token": token, "nonce": _nonce_of(token)}
    if folder is not None:
        save_run_lease(folder, lease)
    return lease


def save_run_lease(folder: Path, lease: dict[str, str]) -> None:
    """Keep the lease secret in the run folder (``bus-lease.json``, mode 0600) for ``tasai resume``."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    _write_private(Path(folder) / "bus-lease.json", json.dumps({"token": lease["token"]}) + "\n")


def _nonce_of(token: str) -> str:
    return hashlib.sha256(b"tasai-run-nonce\n" + token.encode()).hexdigest()[:16]


def _sha(b: bytes | str) -> str:
    return hashlib.sha256(b.encode() if isinstance(b, str) else b).hexdigest()


def zenoh_config(cfg: BusConfig, *, listen: list[str] | None = None, connect: list[str] | None = None,
                 embedded: bool = False, role: str = "planner", security: dict[str, Any] | None = None):
    """The ``zenoh.Config`` for a session (see the module docstring for the choices).

    Multicast and gossip scouting are always off; a session listens only on the given endpoints (none in
    embedded mode).  ``security`` is :func:`session_security`'s result (computed here when not given: for a
    listening host that may write its generated credentials).  Returns ``(config, mode)``."""
    import zenoh

    listen, connect, mode = _session_endpoints(cfg, listen, connect, embedded)
    c = zenoh.Config()

    def put(key: str, value: Any) -> None:
        c.insert_json5(key, json.dumps(value))

    put("mode", mode)
    put("scouting/multicast/enabled", False)
    put("scouting/gossip/enabled", False)
    put("scouting/delay", 0)
    put("listen/endpoints", listen)
    put("connect/endpoints", connect)
    put("transport/shared_memory/enabled", bool(cfg.shared_memory))
    put("transport/link/tx/lease", int(cfg.lease * 1000))
    put("transport/link/tx/keep_alive", 4)
    put("transport/unicast/open_timeout", int(min(cfg.timeout, 30.0) * 1000))
    put("connect/retry", {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2})
    if embedded:
        return c, mode
    # no message larger than the largest tasai payload (plus framing) is reassembled at all
    put("transport/link/rx/max_message_size", int(max(cfg.max_audit_bytes, cfg.max_message_bytes) + 65536))
    sec = security if security is not None else session_security(cfg, listen, connect, role)
    if sec.get("usrpwd"):
        put("transport/auth/usrpwd", sec["usrpwd"])
    if sec.get("acl"):
        put("access_control", sec["acl"])
    tls = _tls_settings(cfg, listen, connect)
    if tls is not None:
        put("transport/link/tls", tls)
    return c, mode


def _session_endpoints(cfg: BusConfig, listen: list[str] | None, connect: list[str] | None,
                       embedded: bool) -> tuple[list[str], list[str], str]:
    """The checked listen and connect endpoints (the config's unless given; none embedded) and the session
    mode (``auto``: peer when it listens or has nothing to connect to, else client)."""
    listen = list(cfg.listen if listen is None else listen)
    connect = list(cfg.connect if connect is None else connect)
    for i, ep in enumerate(listen):
        check_endpoint(ep, f"bus.listen[{i}]")
    for i, ep in enumerate(connect):
        check_endpoint(ep, f"bus.connect[{i}]")
    if embedded:
        listen, connect = [], []
    mode = cfg.session_mode
    if mode == "auto":
        mode = "peer" if (listen or not connect) else "client"
    if mode == "client" and not connect:
        raise ConfigError("bus.connect", "client mode needs at least one endpoint to connect to")
    return listen, connect, mode


def session_security(cfg: BusConfig, listen: list[str], connect: list[str], role: str = "planner") -> dict[str, Any]:
    """Authentication, access control and signing keys of a session.

    A listening host: refuses unsafe endpoints (:func:`check_listen_security`), loads or generates its
    Ed25519 key, writes its credential file, authenticates every peer (``users_file``, or the generated
    per-role passwords on loopback) and applies :func:`access_control`.  A connecting side: ``bus.user`` and
    its password, else the credential file of the endpoint (``bus.credentials`` or the one a host on this
    machine wrote) for ``role``; the host's public key from ``bus.host_public_key`` or that file."""
    out: dict[str, Any] = {"usrpwd": None, "acl": None, "signer": None, "verifier": None, "warnings": [],
                           "credential_file": None, "generated": False, "key_file": None}
    pw = read_password(cfg)
    usrpwd: dict[str, str] = {}
    if cfg.user:
        usrpwd.update(user=cfg.user, password=pw or "")
    if listen:
        out["warnings"] = check_listen_security(cfg, listen)
        if cfg.users_file:
            _check_file(cfg.users_file, "bus.users_file")
        if cfg.instrument_users is not None and not cfg.users_file:
            raise ConfigError("bus.instrument_users", "restricting who may send requests needs bus.users_file "
                                                      "(the 'user:password' lines of the listening host)")
        key, key_path = host_signing_key(cfg, listen)
        cred_path, doc = host_credentials(cfg, listen, key)
        # a host verifies what it serves itself (one session) with its own key, unless told another one
        out.update(signer=key, verifier=key.public_key() if key is not None else None,
                   key_file=str(key_path) if key_path else None, credential_file=str(cred_path))
        users_file = cfg.users_file or doc.get("users_file")
        out["generated"] = bool(doc.get("users"))
        if users_file:
            usrpwd["dictionary_file"] = users_file
            out["acl"] = access_control(cfg.prefix, _role_users(cfg, users_file, out["generated"]))
    else:
        if cfg.host_key:
            out["signer"] = _load_private_key(cfg.host_key, "bus.host_key")
        doc = load_credentials(connect[0], cfg) if connect else None
        if doc is not None:
            out["credential_file"] = cfg.credentials or str(bus_dir(cfg) / f"{_tag(connect[0])}.json")
            users = doc.get("users") if isinstance(doc.get("users"), dict) else {}
            if not cfg.user and isinstance(users.get(role), str):
                usrpwd.update(user=role, password=users[role])
            if doc.get("host_public_key"):
                out["verifier"] = _load_public_key(doc["host_public_key"], "bus.credentials",
                                                   out["credential_file"])
    if cfg.host_public_key:
        try:
            pem = Path(cfg.host_public_key).read_bytes()
        except OSError as exc:
            raise ConfigError("bus.host_public_key", f"cannot read {cfg.host_public_key!r}: {exc.strerror}") from None
        out["verifier"] = _load_public_key(pem, "bus.host_public_key", repr(cfg.host_public_key))
    if usrpwd:
        out["usrpwd"] = usrpwd
    return out


def _tls_settings(cfg: BusConfig, listen: list[str], connect: list[str]) -> dict[str, Any] | None:
    """The zenoh ``transport/link/tls`` settings (None when no endpoint uses TLS and none is configured); a
    missing file or a certificate without its key is a ConfigError naming the field."""
    uses_tls = any(ep.startswith(("tls/", "quic/")) for ep in listen + connect)
    if not (uses_tls or cfg.tls_root_ca or cfg.tls_cert):
        return None
    tls: dict[str, Any] = {}
    for key in ("tls_root_ca", "tls_cert", "tls_key"):
        _check_file(getattr(cfg, key), f"bus.{key}")
    if (cfg.tls_cert is None) != (cfg.tls_key is None):
        raise ConfigError("bus.tls_key" if cfg.tls_key is None else "bus.tls_cert",
                          "tls_cert and tls_key must be given together")
    if cfg.tls_root_ca:
        tls["root_ca_certificate"] = cfg.tls_root_ca
    if any(ep.startswith(("tls/", "quic/")) for ep in listen):
        if not cfg.tls_cert:
            raise ConfigError("bus.tls_cert", "a tls/ or quic/ listen endpoint needs tls_cert and tls_key")
        tls["listen_certificate"] = cfg.tls_cert
        tls["listen_private_key"] = cfg.tls_key
    if any(ep.startswith(("tls/", "quic/")) for ep in connect) and not cfg.tls_root_ca:
        raise ConfigError("bus.tls_root_ca", "a tls/ or quic/ connect endpoint needs tls_root_ca "
                                             "(the CA that signed the host's certificate)")
    if cfg.tls_mtls:
        if not cfg.tls_cert:
            raise ConfigError("bus.tls_cert", "tls_mtls = true needs tls_cert and tls_key")
        tls["enable_mtls"] = True
        tls["connect_certificate"] = cfg.tls_cert
        tls["connect_private_key"] = cfg.tls_key
    return tls


def _usernames(path: str) -> list[str]:
    names = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if line and not line.startswith("#") and ":" in line:
                names.append(line.split(":", 1)[0])
    return names


# ---------------------------------------------------------------------------------------------- session

_OPEN_BUSES: "weakref.WeakSet[Bus]" = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    for b in list(_OPEN_BUSES):
        try:
            b.close()
        except Exception:
            pass


class Bus:
    """A zenoh session for one run, with the key layout, validated payloads and explicit timeouts.

    ``Bus(cfg, run_id, listen=..., connect=..., embedded=False)`` opens at once; use it as a context
    manager or call :meth:`close` (idempotent).  A client-mode session retries the connection until
    ``cfg.timeout`` and then raises :class:`BusError` (nothing listening, or wrong credentials)."""

    def __init__(self, cfg: BusConfig | None = None, run_id: str = "run", *, listen: list[str] | None = None,
                 connect: list[str] | None = None, embedded: bool = False, connect_timeout: float | None = None,
                 role: str = "planner"):
        import zenoh

        self.cfg = cfg if cfg is not None else BusConfig()
        self.keys = Keys(self.cfg.prefix, run_id)
        self.embedded = embedded
        self.role = role
        listen = resolve_port0(self.cfg.listen if listen is None else listen) if not embedded else []
        self.listen = listen
        self.connect = [] if embedded else list(self.cfg.connect if connect is None else connect)
        _, _, mode = _session_endpoints(self.cfg, self.listen, self.connect, embedded)
        sec = {} if embedded else session_security(self.cfg, self.listen if mode != "client" else [],
                                                    self.connect, role)
        self.signer = sec.get("signer")
        self.verifier = sec.get("verifier")
        self.security_warnings: list[str] = list(sec.get("warnings") or [])
        self.credential_file: str | None = sec.get("credential_file")
        self.key_file: str | None = sec.get("key_file")
        self.generated_credentials = bool(sec.get("generated"))
        self.authenticated = bool(sec.get("usrpwd"))
        self.access_control = bool(sec.get("acl"))
        zcfg, self.mode = zenoh_config(self.cfg, listen=self.listen, connect=self.connect, embedded=embedded,
                                       role=role, security=sec)
        self._closed = False
        self._lock = threading.Lock()
        self._entities: list[Any] = []
        self._threads: list[threading.Thread] = []
        wait = self.cfg.timeout if connect_timeout is None else connect_timeout
        deadline = time.monotonic() + wait
        pause = threading.Event()
        while True:
            try:
                self.session = zenoh.open(zcfg)
                break
            except zenoh.ZError as exc:
                msg = str(exc)
                if "Address already in use" in msg or "listener" in msg.lower() or self.mode != "client":
                    raise BusError(f"bus: cannot open a zenoh session ({self._where()}): {msg}") from None
                if time.monotonic() >= deadline:
                    who = (f"user {sec['usrpwd'].get('user')!r}" if sec.get("usrpwd") and sec["usrpwd"].get("user")
                           else "no credentials (none configured and no credential file of this endpoint)")
                    raise BusError(f"bus: could not connect to {', '.join(self.connect)} within {wait:g} s "
                                   f"(nothing listening, or the host refused our credentials: {who}; is the "
                                   f"instrument host running?)") from None
                pause.wait(0.05)
        _OPEN_BUSES.add(self)

    def _where(self) -> str:
        parts = []
        if self.listen:
            parts.append("listen " + ", ".join(self.listen))
        if self.connect:
            parts.append("connect " + ", ".join(self.connect))
        return "; ".join(parts) or "embedded"

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception:
                pass
        self._entities.clear()
        try:
            self.session.close()
        except Exception:
            pass
        # let the queryable workers leave zenoh's channel before the interpreter can finalise (a thread
        # still inside a zenoh recv at exit aborts the process)
        me = threading.current_thread()
        for th in self._threads:
            if th is not me:
                th.join(2.0)
        _OPEN_BUSES.discard(self)

    def _track(self, ent):
        self._entities.append(ent)
        return ent

    def describe(self) -> dict[str, Any]:
        """A printable summary (no secrets)."""
        return {"mode": "embedded" if self.embedded else self.mode, "listen": self.listen,
                "connect": self.connect, "run_id": self.keys.run_id, "prefix": self.keys.prefix,
                "user": self.cfg.user, "auth": self.authenticated, "acl": self.access_control,
                "signed": self.signer is not None, "verifies": self.verifier is not None,
                "tls": any(e.startswith(("tls/", "quic/")) for e in self.listen + self.connect)}

    def limit(self, key: str) -> int:
        """The largest payload accepted on ``key`` (audit messages may be larger than the rest)."""
        return self.cfg.max_audit_bytes if key.endswith("/auditor/decide") else self.cfg.max_message_bytes

    # ------------------------------------------------------------------ primitives
    def query_all(self, key: str, payload: str | None, timeout: float, encoding: str | None = None,
                  attachment: bytes | None = None) -> list[tuple[str | None, str, bytes | None]]:
        """One query; every ok reply as ``(encoding_name, text, attachment)``, in arrival order.

        Raises :class:`BusError` with ``.kind`` = 'empty' (no reply at all), 'timeout' or 'error' when there
        is no ok reply."""
        import zenoh

        if self._closed:
            raise _bus_error("closed", "bus: session is closed")
        kw: dict[str, Any] = {"timeout": float(timeout), "consolidation": zenoh.ConsolidationMode.NONE}
        if payload is not None:
            kw["payload"] = payload
            kw["encoding"] = encoding or "application/json"
        if attachment is not None:
            kw["attachment"] = attachment
        t0 = time.monotonic()
        try:
            replies = list(self.session.get(key, **kw))
        except zenoh.ZError as exc:
            raise _bus_error("error", f"bus: query {key} failed: {exc}") from None
        if not replies and time.monotonic() - t0 >= 0.95 * float(timeout):
            # a replier that never finalised within the timeout (zenoh does not always add its Timeout reply
            # when replies are not consolidated)
            raise _bus_error("timeout", f"bus: no reply on {key} within {timeout:g} s")
        errors, oks = [], []
        for r in replies:
            if r.ok is not None:
                try:
                    if len(r.ok.payload) > self.limit(key):
                        errors.append(f"reply of {len(r.ok.payload)} bytes exceeds the limit of "
                                      f"{self.limit(key)} (bus.max_message_bytes)")
                        continue
                    att = r.ok.attachment.to_bytes() if r.ok.attachment is not None else None
                    oks.append((_enc_name(r.ok.encoding), r.ok.payload.to_string(), att))
                except (ValueError, UnicodeDecodeError):
                    errors.append("reply is not UTF-8 text")
                continue
            try:
                errors.append(r.err.payload.to_string()[:500])
            except Exception:
                errors.append("unreadable error reply")
        if oks:
            return oks
        if not errors:
            raise _bus_error("empty", f"bus: no reply on {key}")
        if all(e == "Timeout" for e in errors):
            raise _bus_error("timeout", f"bus: no reply on {key} within {timeout:g} s")
        raise _bus_error("error", f"bus: {key}: {'; '.join(e for e in errors if e != 'Timeout')[:500]}")

    def verified(self, key: str, payload: str | None, replies, required: bool | None = None):
        """The first of ``replies`` signed by the instrument host's key over (key, schema, request, text);
        with no key known, the first reply (only when unsigned replies are allowed: ``bus.insecure``)."""
        if self.verifier is None:
            if required is None:
                required = not (self.embedded or self.cfg.insecure)
            if required:
                raise ConfigError("bus.host_public_key", "no public key of the instrument host is known, so its "
                                                         "replies cannot be verified: set bus.host_public_key (or "
                                                         "bus.credentials), or bus.insecure = true")
            return replies[0][0], replies[0][1]
        from cryptography.exceptions import InvalidSignature
        req = payload.encode() if payload is not None else None
        bad = 0
        for enc, text, att in replies:
            if not att or len(att) != 64:
                bad += 1
                continue
            try:
                self.verifier.verify(att, signed_bytes(key, enc or "", req, text))
            except InvalidSignature:
                bad += 1
                continue
            return enc, text
        raise _bus_error("unsigned", f"bus: {bad} repl{'y' if bad == 1 else 'ies'} on {key} not signed by the "
                                     f"instrument host's key (forged or corrupted); ignored")

    def query(self, key: str, payload: str | None, timeout: float, encoding: str | None = None,
              attachment: bytes | None = None, verify: bool = False):
        """One query; returns ``(encoding_name, text)`` of the first ok reply (with ``verify``: the first one
        the instrument host signed, :meth:`verified`).

        Raises :class:`BusError` with ``.kind`` = 'empty' (no reply at all), 'timeout', 'error' or
        'unsigned'."""
        replies = self.query_all(key, payload, timeout, encoding, attachment)
        if verify:
            return self.verified(key, payload, replies)
        return replies[0][0], replies[0][1]

    def serve(self, key: str, handler: Callable[..., tuple[str, str]], name: str = "serve",
              with_attachment: bool = False) -> None:
        """Declare a queryable on ``key``; ``handler(encoding_name, text[, attachment]) -> (schema_name,
        reply_text)``.

        The handler runs on a daemon worker thread (one per queryable, so requests are serialised); an
        exception becomes an error reply (never a silent empty reply).  A payload larger than the key's limit
        is answered with an error and never parsed.  With a signing key every reply carries its signature
        (attachment) over the key, the schema, the request and the reply text."""
        import zenoh

        q = self._track(self.session.declare_queryable(key, zenoh.handlers.FifoChannel(64)))
        limit = self.limit(key)

        def loop():
            try:
                for query in q:
                    with query:
                        try:
                            raw = query.payload.to_bytes() if query.payload is not None else None
                            if raw is not None and len(raw) > limit:
                                self.oversized += 1
                                query.reply_err(f"payload of {len(raw)} bytes exceeds the limit of {limit} bytes "
                                                f"(bus.max_message_bytes); not read")
                                continue
                            text = raw.decode() if raw is not None else None
                            enc = _enc_name(query.encoding) if raw is not None else None
                            if with_attachment:
                                att = query.attachment.to_bytes() if query.attachment is not None else None
                                rname, rtext = handler(enc, text, att)
                            else:
                                rname, rtext = handler(enc, text)
                            sig = None
                            if self.signer is not None:
                                sig = self.signer.sign(signed_bytes(key, rname, raw, rtext))
                            query.reply(key, rtext, encoding=_enc(rname), attachment=sig)
                        except Exception as exc:  # noqa: BLE001  -> an explicit error reply
                            try:
                                query.reply_err(f"{type(exc).__name__}: {exc}"[:2000])
                            except Exception:
                                pass
            except Exception:
                pass  # session closed under us

        th = threading.Thread(target=loop, name=f"tasai-bus-{name}", daemon=True)
        self._threads.append(th)
        th.start()

    oversized = 0

    def publisher(self, key: str, schema_name: str):
        import zenoh

        return self._track(self.session.declare_publisher(
            key, encoding=_enc(schema_name), congestion_control=zenoh.CongestionControl.BLOCK))

    def publish(self, pub, key: str, schema_name: str, text: str) -> None:
        """Put ``text`` on a publisher of ``key``, signed when this session has the host's key."""
        sig = self.signer.sign(signed_bytes(key, schema_name, None, text)) if self.signer is not None else None
        pub.put(text, attachment=sig)

    def subscribe(self, key: str, callback: Callable[..., None], with_attachment: bool = False) -> None:
        """Callback ``(schema_name, text[, attachment])`` on zenoh's own thread for samples on exactly ``key``
        (a sample on another key, e.g. a wildcard put, or larger than the limit is dropped); keep it short."""
        import zenoh
        limit = self.limit(key)

        def cb(sample):
            try:
                if str(sample.key_expr) != key or len(sample.payload) > limit:
                    return
                if with_attachment:
                    att = sample.attachment.to_bytes() if sample.attachment is not None else None
                    callback(_enc_name(sample.encoding), sample.payload.to_string(), att)
                else:
                    callback(_enc_name(sample.encoding), sample.payload.to_string())
            except Exception:
                pass

        self._track(self.session.declare_subscriber(key, zenoh.handlers.Callback(cb, indirect=False)))

    def token(self, component: str):
        """Declare this process's liveliness token ``P/alive/{component}/{run_id}`` (after its queryables)."""
        return self._track(self.session.liveliness().declare_token(self.keys.alive(component)))

    def alive(self, component: str, timeout: float = 1.0) -> bool:
        try:
            return any(r.ok is not None for r in
                       self.session.liveliness().get(self.keys.alive(component), timeout=timeout))
        except Exception:
            return False

    def track_alive(self, component: str) -> "Liveness":
        return Liveness(self, component)


def _bus_error(kind: str, msg: str) -> BusError:
    e = BusError(msg)
    e.kind = kind
    return e


class Liveness:
    """Tracks a peer's liveliness token: ``alive`` (Event), ``changes`` counter, ``wait_alive(t)``."""

    def __init__(self, bus: Bus, component: str):
        import zenoh

        self.component = component
        self.alive = threading.Event()
        self.lost = threading.Event()
        self.changes = 0
        self._lock = threading.Lock()

        def cb(sample):
            with self._lock:
                self.changes += 1
                if sample.kind == zenoh.SampleKind.PUT:
                    self.lost.clear()
                    self.alive.set()
                else:
                    self.alive.clear()
                    self.lost.set()

        bus._track(bus.session.liveliness().declare_subscriber(
            bus.keys.alive(component), zenoh.handlers.Callback(cb, indirect=False), history=True))

    def wait_alive(self, timeout: float) -> bool:
        return self.alive.wait(timeout)


# ---------------------------------------------------------------------------------------------- instrument

_STATE_SCHEMA = {
    "type": "object",
    "required": ["instance", "name", "position", "clock", "n_done"],
    "properties": {
        "instance": {"type": "string", "minLength": 1},
        "name": {"type": "string"},
        "position": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
        "clock": {"type": "number"},
        "n_done": {"type": "integer", "minimum": 0},
        "describe": {"type": "object"},
    },
    "additionalProperties": False,
}
_CLAIM_SCHEMA = {
    "type": "object",
    "required": ["op"],
    "properties": {
        "op": {"enum": ["claim", "release"]},
        "nonce": {"type": ["string", "null"], "pattern": "^[0-9a-f]{16}$"},
    },
    "additionalProperties": False,
}

_VALIDATORS: dict[int, Any] = {}


def _check(schema: dict, payload: Any, name: str) -> Any:
    v = _VALIDATORS.get(id(schema))
    if v is None:
        cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
        cls.check_schema(schema)
        v = _VALIDATORS[id(schema)] = cls(schema)
    err = next(iter(v.iter_errors(payload)), None)
    if err is not None:
        path = ".".join(str(p) for p in err.absolute_path) or "(top level)"
        raise ValidationError(f"{name}: {path}: {err.message[:300]}")
    return payload


def _finite_or_reason(obj: Any, where: str = "") -> str | None:
    """Where a non-finite number sits in ``obj`` (None when every number is finite)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return f"{where or 'value'} is {obj}"
    if isinstance(obj, dict):
        for k, v in obj.items():
            r = _finite_or_reason(v, f"{where}.{k}" if where else str(k))
            if r:
                return r
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            r = _finite_or_reason(v, f"{where}[{i}]")
            if r:
                return r
    return None


class InstrumentServer:
    """Hosts an :class:`InstrumentDriver` on the bus.

    Every request is re-validated: size, lease (the first planner to claim the run holds it; a request
    without the holder's secret is refused), JSON Schema, pydantic model, run id, reachability with the
    driver's own model, then the driver's own checks (kinematics, motor limits, count-time bounds).  A refused
    request moves nothing and its payload is never kept.  The replies exactly-once needs are kept by request
    id: the last ``bus.table_size`` in memory and every measurement in the host's own record on disk
    (``state_dir``, appended and fsynced before the reply leaves), from which a restarted host restores its
    lease, its table and the instrument's position and clock.  The host's record is authoritative: nothing a
    client sends becomes a measurement."""

    def __init__(self, bus: Bus, driver: InstrumentDriver, *, publish: bool = True,
                 on_measure: Callable[[Measurement], None] | None = None, state_dir: str | Path | None = None,
                 fresh: bool = False):
        self.bus = bus
        self.driver = driver
        self.instance = uuid.uuid4().hex
        # id -> (sha256 of the canonical request, schema name, reply text); bounded, oldest dropped first
        self.table: "collections.OrderedDict[str, tuple[str, str, str]]" = collections.OrderedDict()
        self.table_size = int(bus.cfg.table_size)
        self.max_seq = -1
        self.counted = 0          # measurements counted by the driver in this process
        self.refused = 0
        self.answered = 0         # resent ids answered from the table (no new count)
        self.restored = 0         # measurements restored from the host's record at start
        self.lease: dict[str, Any] | None = None
        self._lock = threading.Lock()
        self._on_measure = on_measure
        self._record: Path | None = None
        if state_dir is None and not bus.embedded and (bus.listen or bus.connect):
            state_dir = bus_dir(bus.cfg, create=True) / "state"
        if state_dir is not None:
            d = Path(state_dir)
            d.mkdir(parents=True, exist_ok=True, mode=0o700)
            where = _tag((bus.listen or bus.connect)[0]) if (bus.listen or bus.connect) else "local"
            self._record = d / f"{where}--{bus.keys.prefix.replace('/', '_')}--{bus.keys.run_id}.jsonl"
            if fresh and self._record.exists():
                self._record.unlink()
            self._restore()
        self._pub = bus.publisher(bus.keys.measurements, "measurement") if publish else None
        bus.serve(bus.keys.request, self._on_request, "instrument-request", with_attachment=True)
        bus.serve(bus.keys.state, self._on_state, "instrument-state")
        bus.serve(bus.keys.claim, self._on_claim, "instrument-claim", with_attachment=True)
        bus.token("instrument")   # last: the queryables exist before anyone sees us alive

    # -- the host's own record
    def _append(self, rec: dict[str, Any]) -> None:
        if self._record is None:
            return
        line = json.dumps(rec, sort_keys=True) + "\n"
        fd = os.open(self._record, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        try:
            os.write(fd, line.encode())
            os.fsync(fd)
        finally:
            os.close(fd)

    def _restore(self) -> None:
        try:
            lines = self._record.read_text().splitlines()
        except OSError:
            return
        last: Measurement | None = None
        done: dict[str, Measurement] = {}
        for line in lines:
            try:
                rec = _strict_json(line)
            except (ValueError, ValidationError):
                continue          # a torn last line (killed mid-write): that reply never left
            if "lease" in rec and isinstance(rec["lease"], dict):
                self.lease = rec["lease"]
            elif rec.get("release"):
                self.lease = None
                self.table.clear()
                last, done = None, {}
            elif isinstance(rec.get("reply"), dict):
                r = rec["reply"]
                try:
                    m = Measurement.model_validate_json(r["text"])
                except Exception:
                    continue
                self._remember(r["id"], r["sha"], "measurement", r["text"], m.seq)
                done[m.request_id] = m
                last = m
        self.restored = len(done)
        if last is not None:
            keep = dict(list(done.items())[-self.table_size:])
            self.driver.sync(Position(last.h, last.k, last.l, last.E), last.finished_at, keep)

    def _remember(self, rid: str, sha: str, schema: str, text: str, seq: int) -> None:
        self.table[rid] = (sha, schema, text)
        self.table.move_to_end(rid)
        while len(self.table) > self.table_size:
            self.table.popitem(last=False)
        self.max_seq = max(self.max_seq, seq)

    def adopt(self, position: Position, clock: float, done: dict[str, Measurement] | None) -> None:
        """Embedded runs only (one process, the planner's log is the record): take the planner's position,
        clock and measurements, as a resumed run needs.  A host on a network never takes them from a client."""
        if not self.bus.embedded:
            raise BusError("adopt: only an embedded instrument takes the planner's record")
        with self._lock:
            self.driver.sync(Position(*position.as_tuple()), float(clock), done)
            for rid, m in (done or {}).items():
                self._remember(rid, "", "measurement", encode("measurement", m), m.seq)

    # -- handlers
    def _refuse(self, rid: str, reason: str, limits: dict | None = None) -> tuple[str, str]:
        self.refused += 1
        lim = {str(k)[:16]: (float(lo), float(hi)) for k, (lo, hi) in list((limits or {}).items())[:8]} or None
        return "refusal", encode("refusal", Refusal(request_id=str(rid)[:200], reason=reason[:1000], limits=lim))

    def _on_request(self, enc: str | None, text: str | None, token: bytes | None = None) -> tuple[str, str]:
        with self._lock:
            return self._handle(enc, text, token)

    def handle(self, text: str, token: bytes | None = None) -> tuple[str, str]:
        """Handle one request text (the wire path, callable directly)."""
        with self._lock:
            return self._handle("measurement-request", text, token)

    def _lease_problem(self, token: bytes | None, rid: str) -> str | None:
        if self.bus.embedded:
            return None
        if self.lease is None:
            return (f"lease: run {self.bus.keys.run_id!r} is not claimed; a planner claims it first "
                    f"(RemoteInstrument does)")
        if token is None or _sha(token) != self.lease.get("token_sha256"):
            return (f"lease: run {self.bus.keys.run_id!r} is held by another planner (since "
                    f"{time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime(self.lease.get('since', 0)))} UTC); "
                    f"request refused")
        nonce = self.lease.get("nonce")
        if nonce and not rid.startswith(f"{self.bus.keys.run_id}-{nonce}-"):
            return f"id: {rid!r} does not carry this run's nonce ({self.bus.keys.run_id}-{nonce}-SEQ)"
        return None

    def _handle(self, enc: str | None, text: str | None, token: bytes | None = None) -> tuple[str, str]:
        if text is None:
            return self._refuse("?", "measurement-request: empty payload")
        rid = "?"
        try:
            raw = _strict_json(text)
        except (json.JSONDecodeError, UnicodeDecodeError, ValidationError) as exc:
            return self._refuse(rid, f"measurement-request: not valid JSON: {str(exc)[:200]}")
        if isinstance(raw, dict) and isinstance(raw.get("id"), str):
            rid = raw["id"][:200]
        problem = self._lease_problem(token, rid)
        if problem:
            return self._refuse(rid, problem)
        if enc not in (None, "measurement-request"):
            return self._refuse(rid, f"payload encoding names schema {enc!r}; expected measurement-request")
        try:
            req: MeasurementRequest = decode_obj("measurement-request", raw)
        except ValidationError as exc:
            return self._refuse(rid, str(exc))
        sha = _sha(json.dumps(req.model_dump(mode="json"), sort_keys=True))
        have = self.table.get(req.id)
        if have is not None:
            if have[0] and have[0] != sha:      # "" = adopted from an embedded planner's log: no request kept
                return self._refuse(req.id, f"id: request id {req.id!r} was already used for a different request")
            self.answered += 1
            return have[1], have[2]
        if req.seq <= self.max_seq - self.table_size:
            return self._refuse(req.id, f"seq: {req.seq} is older than the last {self.table_size} requests this "
                                        f"host remembers (latest seq {self.max_seq}); ids are never reused")
        if req.run_id != self.bus.keys.run_id:
            return self._refuse(req.id, f"run_id: request is for run {req.run_id!r}; this instrument serves run "
                                        f"{self.bus.keys.run_id!r}")
        model = getattr(self.driver, "model", None)
        if model is not None:
            import numpy as np
            try:
                reach = model.reachable(np.array([[req.h, req.k, req.l]]), np.array([req.E]))
                ok = bool(np.asarray(reach.ok)[0])
            except Exception as exc:  # a model that cannot evaluate the point refuses it
                ok, reach = False, None
                reason = f"kinematics: cannot evaluate ({req.h}, {req.k}, {req.l}, E={req.E}): {exc}"
            if not ok:
                if reach is not None:
                    reason = reach.reasons[0] or "kinematics: point not reachable"
                out = self._refuse(req.id, reason)
                self._remember(req.id, sha, out[0], out[1], req.seq)
                return out
        try:
            m = self.driver.measure(req)
        except RequestRefused as exc:
            out = self._refuse(req.id, exc.reason, getattr(exc, "limits", None))
            self._remember(req.id, sha, out[0], out[1], req.seq)
            return out
        if m.request_id != req.id:
            raise BusError(f"driver returned measurement {m.request_id!r} for request {req.id!r}")
        bad = _finite_or_reason(m.model_dump(mode="python"))
        if bad:
            out = self._refuse(req.id, f"instrument: the driver's measurement has {bad}; not a measurement")
            self._remember(req.id, sha, out[0], out[1], req.seq)
            return out
        text_out = encode("measurement", m)
        if len(text_out) > self.bus.cfg.max_message_bytes:
            out = self._refuse(req.id, f"instrument: the driver's measurement is {len(text_out)} bytes, over "
                                       f"bus.max_message_bytes = {self.bus.cfg.max_message_bytes}")
            self._remember(req.id, sha, out[0], out[1], req.seq)
            return out
        self.counted += 1
        self._append({"reply": {"id": req.id, "sha": sha, "text": text_out}})
        self._remember(req.id, sha, "measurement", text_out, req.seq)
        if self._pub is not None:
            try:
                self.bus.publish(self._pub, self.bus.keys.measurements, "measurement", text_out)
            except Exception:
                pass
        if self._on_measure is not None:
            self._on_measure(m)
        return "measurement", text_out

    def state(self) -> dict[str, Any]:
        p = self.driver.position()
        try:
            desc = json.loads(json.dumps(self.driver.describe(), default=str))
        except Exception:
            desc = {"name": getattr(self.driver, "name", "instrument")}
        return {"instance": self.instance, "name": str(getattr(self.driver, "name", "instrument")),
                "position": [float(x) for x in p.as_tuple()], "clock": float(self.driver.clock()),
                "n_done": len(self.table), "describe": desc if isinstance(desc, dict) else {"value": desc}}

    def _on_state(self, enc, text) -> tuple[str, str]:
        with self._lock:
            return "instrument-state", json.dumps(_check(_STATE_SCHEMA, self.state(), "instrument-state"))

    def _on_claim(self, enc, text, token: bytes | None = None) -> tuple[str, str]:
        """``{"op": "claim", "nonce": HEX}`` with the planner's secret as attachment: the first claim of the run
        holds it (a lease kept in the host's record); the holder may claim again (resume, reconnect) and
        ``release`` it at the end of the run.  Anyone else gets a refusal naming the reason."""
        if text is None:
            raise ValidationError("instrument-claim: empty payload")
        doc = _check(_CLAIM_SCHEMA, _strict_json(text), "instrument-claim")
        if not token or len(token) < 16:
            return self._refuse("claim", "lease: a claim needs the planner's lease secret")
        with self._lock:
            sha = _sha(token)
            if self.lease is not None and self.lease.get("token_sha256") != sha:
                return self._refuse("claim", (
                    f"lease: run {self.bus.keys.run_id!r} is held by another planner since "
                    f"{time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime(self.lease.get('since', 0)))} UTC; "
                    f"give this run another id (run.name or run.seed), or wait until that run finishes (or "
                    f"restart the host with --drop-lease if it will never resume)"))
            if doc["op"] == "release":
                if self.lease is not None:
                    self.lease = None
                    self.table.clear()
                    self.max_seq = -1
                    if self._record is not None:
                        try:
                            self._record.unlink()
                        except OSError:
                            pass
                return "instrument-state", json.dumps(self.state())
            if self.lease is None:
                self.lease = {"token_sha256": sha, "nonce": doc.get("nonce"), "since": time.time()}
                self._append({"lease": self.lease})
            return "instrument-state", json.dumps(self.state())


class RemoteInstrument(InstrumentDriver):
    """The planner's :class:`InstrumentDriver` for an instrument host on the bus.

    It first claims the run (:meth:`InstrumentServer._on_claim`; another planner's lease is a
    :class:`RunOwned` error).  ``measure`` sends the request as a query (timeout ``cfg.timeout`` + the count
    time) with the lease secret, treats "no ok reply" as a failure, waits while the instrument's liveliness
    token is gone, and resends the *same* request id until it gets the measurement (or a refusal, raised as
    :class:`RequestRefused`).  A reply is used only if the host signed it and it is finite, schema-valid, of
    bounded size and answers the request with a read-back position within ``bus.readback_tolerance_*``;
    otherwise it is ignored with the reason (``on_event('reply_rejected', ...)``) and the request resent; after
    ``bus.reply_attempts`` invalid replies the point counts as refused.  ``on_event(type, data)`` is also told
    ``instrument_lost`` / ``instrument_back``."""

    def __init__(self, bus: Bus, model: InstrumentModel | None, *, timeout: float | None = None,
                 reconnect_timeout: float | None = None, on_event: Callable[[str, dict], None] | None = None,
                 wait: float | None = None, owns_bus: bool = False, lease: dict[str, str] | None = None):
        self.bus = bus
        self.model = model
        self.timeout = float(timeout if timeout is not None else bus.cfg.timeout)
        self.reconnect_timeout = float(reconnect_timeout if reconnect_timeout is not None
                                       else bus.cfg.reconnect_timeout)
        self.on_event = on_event
        self.owns_bus = owns_bus
        self.lease = dict(lease) if lease else {"token": secrets.token_hex(32), "nonce": None}
        self._token = self.lease["token"].encode()
        self.live = bus.track_alive("instrument")
        self.done: dict[str, Measurement] = {}
        self.retries = 0          # resends of an in-flight request
        self.rejected = 0         # replies refused by the checks (signature, finiteness, schema, read-back)
        self.max_silent = 25      # empty replies in a row from a live host before giving up (ACL denial)
        self.outages = 0
        self._pause = threading.Event()
        w = self.timeout if wait is None else wait
        if not self.live.wait_alive(w):
            raise BusError(f"bus: no instrument serving run {bus.keys.run_id!r} appeared within {w:g} s "
                           f"({bus._where()})")
        if bus.verifier is None and not (bus.embedded or bus.cfg.insecure):
            raise ConfigError("bus.host_public_key", f"no public key of the instrument host at "
                                                     f"{', '.join(bus.connect or bus.listen)} is known, so its "
                                                     f"measurements cannot be verified: set bus.host_public_key "
                                                     f"(the host prints where its key is), or bus.credentials")
        st = self._claim(w)
        self.instance = st["instance"]
        self.name = st["name"]
        self._describe = st.get("describe") or {"name": self.name}
        self._pos = Position(*st["position"])
        self._clock = float(st["clock"])

    # -- state
    def _verified_query(self, key: str, payload: str | None, timeout: float, encoding: str | None = None):
        return self.bus.query(key, payload, timeout, encoding=encoding, attachment=self._token,
                              verify=not self.bus.embedded)

    def _state_doc(self, enc: str | None, text: str) -> dict[str, Any]:
        if enc == "refusal":
            raise RunOwned(decode("refusal", text).reason)
        if enc != "instrument-state":
            raise BusError(f"bus: state reply has schema {enc!r}")
        return _check(_STATE_SCHEMA, _strict_json(text), "instrument-state")

    def _claim(self, timeout: float, op: str = "claim") -> dict[str, Any]:
        """Claim (or release) the run on the host; the host's state.  Another planner's lease: RunOwned."""
        deadline = time.monotonic() + timeout
        doc = json.dumps({"op": op, "nonce": self.lease.get("nonce")})
        while True:
            try:
                enc, text = self._verified_query(self.bus.keys.claim, doc,
                                                 min(self.timeout, max(0.05, deadline - time.monotonic())),
                                                 encoding=_enc("instrument-claim"))
                return self._state_doc(enc, text)
            except BusError as exc:
                if getattr(exc, "kind", "") == "error" or time.monotonic() >= deadline:
                    raise
                self._pause.wait(0.02)

    def _state(self, timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            try:
                enc, text = self._verified_query(self.bus.keys.state, None,
                                                 min(self.timeout, max(0.05, deadline - time.monotonic())))
                return self._state_doc(enc, text)
            except BusError as exc:
                if getattr(exc, "kind", "") == "error" or time.monotonic() >= deadline:
                    raise
                self._pause.wait(0.02)

    def position(self) -> Position:
        return self._pos

    def clock(self) -> float:
        return self._clock

    def describe(self) -> dict[str, Any]:
        return dict(self._describe, remote=True, run_id=self.bus.keys.run_id)

    def sync(self, position: Position, clock: float, done: dict[str, Measurement] | None = None) -> None:
        """A resumed planner re-attaches: it re-claims the run and adopts the host's state.  Nothing is sent
        to the host but the claim: the host's own record is authoritative (it never takes measurements,
        a position or a clock from a client)."""
        if done:
            self.done.update(done)
        server = getattr(self, "server", None)
        if self.bus.embedded and server is not None:
            # one process, no network: the planner's log is the record, so the in-process driver adopts it
            # (a resumed embedded run continues exactly where the log ends)
            server.adopt(position, clock, done)
        st = self._claim(self.timeout)
        self.instance = st["instance"]
        self._pos = Position(*st["position"])
        self._clock = float(st["clock"])

    def release(self) -> None:
        """The run is finished: give the lease back (the host forgets the run's table and record)."""
        try:
            self._claim(min(self.timeout, 5.0), op="release")
        except (BusError, RunOwned, ConfigError):
            pass

    def _event(self, kind: str, data: dict) -> None:
        if self.on_event is not None:
            try:
                self.on_event(kind, data)
            except Exception:
                pass

    # -- measuring
    def measure(self, request: MeasurementRequest) -> Measurement:
        text = encode("measurement-request", request)
        timeout = self.timeout + self._expected_duration(request)
        give_up: float | None = None
        backoff = 0.01
        lost_reported = False
        attempt = 0
        empties = 0
        unsigned = 0
        invalid: list[str] = []
        while True:
            if not self.live.alive.is_set():
                if not lost_reported:
                    self.outages += 1
                    lost_reported = True
                    self._event("instrument_lost", {"request_id": request.id, "seq": request.seq})
                if give_up is None:
                    give_up = time.monotonic() + self.reconnect_timeout
                left = give_up - time.monotonic()
                if left <= 0 or not self.live.wait_alive(left):
                    raise BusError(f"bus: instrument for run {self.bus.keys.run_id!r} did not return within "
                                   f"{self.reconnect_timeout:g} s (request {request.id} not measured)")
            if attempt > 0:
                # a restarted host is a new instance: claim the run again before resending
                if not self._resync_if_new():
                    if give_up is None:
                        give_up = time.monotonic() + self.reconnect_timeout
                    if time.monotonic() > give_up:
                        raise BusError(f"bus: instrument for run {self.bus.keys.run_id!r} did not answer for "
                                       f"{self.reconnect_timeout:g} s (request {request.id} not measured)")
                    self.live.lost.wait(backoff)
                    backoff = min(backoff * 2, 0.5)
                    continue
                if lost_reported:
                    self._event("instrument_back", {"request_id": request.id, "seq": request.seq,
                                                    "instance": self.instance})
                    lost_reported = False
            attempt += 1
            try:
                enc, reply = self._verified_query(self.bus.keys.request, text, timeout,
                                                  encoding=_enc("measurement-request"))
                return self._accept_reply(request, enc, reply)
            except _Rejected as exc:
                why = str(exc)
            except BusError as exc:
                if getattr(exc, "kind", "") in ("error", "closed"):
                    raise
                if exc.kind == "unsigned":
                    # no reply the host signed: forged, or the planner trusts another key than the host's. Not
                    # a verdict on this point (nothing is logged for it): resend, then stop the run, resumable
                    unsigned += 1
                    if unsigned >= self.bus.cfg.reply_attempts:
                        raise BusError(f"bus: {unsigned} replies to {request.id} were not signed by the instrument "
                                       f"host's key (bus.host_public_key / the credential file): forged, or the "
                                       f"host has another key; request not measured") from None
                    self._event("reply_rejected", {"request_id": request.id, "seq": request.seq,
                                                   "reason": str(exc)[:500], "attempt": unsigned})
                    self.rejected += 1
                    self.live.lost.wait(backoff)
                    backoff = min(backoff * 2, 0.5)
                    continue
                else:
                    self.retries += 1
                    if exc.kind == "empty" and self.live.alive.is_set():
                        empties += 1
                        if empties >= self.max_silent:   # ~10 s of silence from a host that answers state queries
                            raise BusError(f"bus: the instrument host of run {self.bus.keys.run_id!r} is alive but "
                                           f"does not answer measurement requests (is user "
                                           f"{self.bus.cfg.user or self.bus.role!r} allowed to send them? see "
                                           f"bus.roles; or its replies are larger than zenoh accepts, "
                                           f"bus.max_message_bytes)") from None
                    else:
                        empties = 0
                    if give_up is None:
                        give_up = time.monotonic() + self.reconnect_timeout
                    if time.monotonic() > give_up:
                        raise BusError(f"bus: request {request.id} got no reply for {self.reconnect_timeout:g} s: "
                                       f"{exc}") from None
                    # a dead host drops its token at once; no reply while it looks alive is a declaration race
                    # or a transient link drop: back off a little and resend the same id
                    self.live.lost.wait(backoff)
                    backoff = min(backoff * 2, 0.5)
                    continue
            # a reply that failed the checks: say why, resend the same id; in the end it is a refusal
            self.rejected += 1
            invalid.append(why)
            self._event("reply_rejected", {"request_id": request.id, "seq": request.seq, "reason": why[:500],
                                           "attempt": len(invalid)})
            if len(invalid) >= self.bus.cfg.reply_attempts:
                raise RequestRefused(f"bus: {len(invalid)} replies to {request.id} were rejected; the last: "
                                     f"{why}"[:1000], request.id)
            self.live.lost.wait(backoff)
            backoff = min(backoff * 2, 0.5)

    def _accept_reply(self, request: MeasurementRequest, enc: str, reply: str) -> Measurement:
        """The host's answer to ``request``: a refusal is raised as RequestRefused; a measurement that answers
        it is stored and moves the position and the clock; a reply that fails a check raises _Rejected."""
        if len(reply) > self.bus.cfg.max_message_bytes:
            raise _Rejected(f"reply of {len(reply)} bytes exceeds bus.max_message_bytes = "
                            f"{self.bus.cfg.max_message_bytes}")
        try:
            raw = _strict_json(reply)
        except (ValueError, ValidationError) as exc:
            raise _Rejected(f"reply to {request.id} is not finite JSON: {str(exc)[:200]}") from None
        if enc == "refusal":
            try:
                ref: Refusal = decode_obj("refusal", raw)
            except ValidationError as exc:
                raise _Rejected(f"invalid refusal: {exc}") from None
            if ref.request_id != request.id:
                raise _Rejected(f"refusal for {ref.request_id!r} in reply to {request.id!r}")
            raise RequestRefused(ref.reason, request.id, limits=ref.limits)
        if enc != "measurement":
            raise _Rejected(f"reply to {request.id} has schema {enc!r}; expected measurement or refusal")
        try:
            m: Measurement = decode_obj("measurement", raw)
        except ValidationError as exc:
            raise _Rejected(f"invalid measurement: {exc}") from None
        if m.request_id != request.id or m.seq != request.seq or m.run_id != request.run_id:
            raise _Rejected(f"measurement {m.request_id!r}/seq {m.seq} does not answer request "
                            f"{request.id!r}/seq {request.seq}")
        bad = _finite_or_reason(raw)
        if bad:
            raise _Rejected(f"measurement {m.request_id}: {bad}")
        th, tE = self.bus.cfg.readback_tolerance_hkl, self.bus.cfg.readback_tolerance_E
        for name, got, want, tol in (("h", m.h, request.h, th), ("k", m.k, request.k, th), ("l", m.l, request.l, th),
                                     ("E", m.E, request.E, tE)):
            if abs(got - want) > tol:
                raise _Rejected(f"measurement {m.request_id}: read-back {name} = {got:g} is {abs(got - want):.3g} "
                                f"from the requested {want:g} (tolerance {tol:g}, "
                                f"bus.readback_tolerance_{'E' if name == 'E' else 'hkl'})")
        if request.count_time is not None and not m.count_time <= 1.5 * request.count_time + 1.0:
            raise _Rejected(f"measurement {m.request_id}: count_time {m.count_time:g} s for a request of "
                            f"{request.count_time:g} s")
        self.done[m.request_id] = m
        while len(self.done) > self.bus.cfg.table_size:
            self.done.pop(next(iter(self.done)))
        self._pos = Position(m.h, m.k, m.l, m.E)
        self._clock = float(m.finished_at)
        return m

    def _expected_duration(self, request: MeasurementRequest) -> float:
        """Seconds a real instrument may need: count time plus the model's move time (0 if unknown).
        A slower count is still safe: a timed-out query is resent with the same id and the host, which
        serialises requests, answers it from its table once the count is done."""
        t = float(request.count_time or 0.0)
        if self.model is not None:
            try:
                import numpy as np
                mv = self.model.move_time(self._pos, np.array([[request.h, request.k, request.l]]),
                                          np.array([request.E]))
                t += float(np.nan_to_num(np.asarray(mv, float)[0], nan=0.0, posinf=0.0))
            except Exception:
                pass
        return t

    def _resync_if_new(self) -> bool:
        """After an outage or a failed attempt: if the host is a new instance (restarted), claim the run
        again (a host that restored its record knows our lease) before resending.  Returns False if the host
        vanished again meanwhile."""
        try:
            st = self._state(min(self.timeout, 5.0))
        except BusError:
            return False
        if st["instance"] != self.instance:
            try:
                st = self._claim(self.timeout)
            except BusError:
                return False
            self.instance = st["instance"]
        return True

    def close(self) -> None:
        if self.owns_bus:
            self.bus.close()


class _Rejected(Exception):
    """A reply that fails the planner's checks (the request is resent)."""


# ---------------------------------------------------------------------------------------------- auditor

class AuditorServer:
    """Hosts an :class:`Auditor` (or committee) on ``P/R/auditor/decide``; both directions validated."""

    def __init__(self, bus: Bus, auditor: Auditor, calls: list | None = None):
        """``calls``: the list the auditor's call log appends to (the committee's ``log`` callback); what it
        gathers during a decision is sent back with it (an ``audit-reply``) and the list is emptied."""
        self.bus = bus
        self.auditor = auditor
        self.decisions = 0
        self.calls = calls
        self._lock = threading.Lock()
        bus.serve(bus.keys.decide, self._on_decide, "auditor")
        bus.token("auditor")

    def _on_decide(self, enc: str | None, text: str | None) -> tuple[str, str]:
        if text is None:
            raise ValidationError("audit-request: empty payload")
        if enc not in (None, "audit-request"):
            raise ValidationError(f"payload encoding names schema {enc!r}; expected audit-request")
        req: AuditRequest = decode("audit-request", text)
        with self._lock:                     # one decision at a time: its call records are its own
            if self.calls is not None:
                del self.calls[:]
            d = self.auditor.decide(req)
            self.decisions += 1
            calls = list(self.calls[-64:]) if self.calls is not None else []
            if self.calls is not None:
                del self.calls[:]
        return "audit-reply", encode("audit-reply", AuditReply(decision=d, calls=calls))


def check_decision(d: AuditDecision, req: AuditRequest) -> str | None:
    """Why a decision is not acceptable for ``req`` (None if it is)."""
    if d.mode not in req.allowed_modes:
        return f"mode {d.mode!r} is not allowed (allowed: {req.allowed_modes})"
    ids = {it.id for it in req.menu.items}
    bad = [i for i in d.inject_ids if i not in ids]
    if bad:
        return f"inject_ids {bad} are not on menu {req.menu.id}"
    if len(d.inject_ids) > req.max_inject:
        return f"{len(d.inject_ids)} injections exceed max_inject={req.max_inject}"
    if len(set(d.inject_ids)) != len(d.inject_ids):
        return "inject_ids repeat an id"
    return None


class RemoteAuditor(Auditor):
    """An :class:`Auditor` that asks the auditor host; falls back to ``fallback`` (deterministic) when the
    remote one is dead, slow, errs or returns an invalid decision (``fallback=True``, with the reason)."""

    def __init__(self, bus: Bus, fallback: Auditor, *, timeout: float | None = None, grace: float = 2.0,
                 owns_bus: bool = False, log: Callable[[dict], None] | None = None):
        self.bus = bus
        self.log = log
        self.fallback = fallback
        self.timeout = float(timeout if timeout is not None else bus.cfg.audit_timeout)
        self.grace = grace
        self.owns_bus = owns_bus
        self.live = bus.track_alive("auditor")
        self.live.wait_alive(min(grace, self.timeout))
        self.name = f"remote({getattr(fallback, 'name', 'auditor')} fallback)"
        self.fallbacks = 0

    def _fallback(self, req: AuditRequest, why: str) -> AuditDecision:
        self.fallbacks += 1
        d = self.fallback.decide(req)
        d = d.model_copy(update={"fallback": True,
                                 "fallback_reason": (f"remote auditor: {why}" + (f"; {d.fallback_reason}"
                                                     if d.fallback_reason else ""))[:1000]})
        return d

    def decide(self, request: AuditRequest) -> AuditDecision:
        text = encode("audit-request", request)
        if not self.live.alive.is_set():
            # a host seen before may be reconnecting (e.g. the hub restarted): give it a short grace;
            # one never seen costs nothing
            if self.live.changes == 0 or not self.live.wait_alive(self.grace):
                return self._fallback(request, "not alive")
        try:
            enc, reply = self.bus.query(self.bus.keys.decide, text, self.timeout, encoding=_enc("audit-request"))
        except BusError as exc:
            return self._fallback(request, str(exc))
        if enc not in ("audit-reply", "audit-decision"):
            return self._fallback(request, f"reply has schema {enc!r}")
        try:
            if enc == "audit-reply":
                r: AuditReply = decode("audit-reply", reply)
                d, calls = r.decision, r.calls
            else:                            # a host that sends the bare decision
                d, calls = decode("audit-decision", reply), []
        except ValidationError as exc:
            return self._fallback(request, f"invalid decision: {exc}")
        if self.log is not None:
            for c in calls:                  # the host's LLM calls, into the planner's run log
                self.log(c)
        why = check_decision(d, request)
        if why:
            return self._fallback(request, f"invalid decision: {why}")
        return d

    def close(self) -> None:
        if self.owns_bus:
            self.bus.close()


# ---------------------------------------------------------------------------------------------- events

class EventPublisher:
    """Publishes run events (and, optionally, measurements) for watchers; BLOCK congestion control."""

    def __init__(self, bus: Bus, *, token: bool = True):
        self.bus = bus
        self._events = bus.publisher(bus.keys.events, "run-event")
        if token:
            bus.token("planner")

    def publish(self, event: RunEvent | dict[str, Any]) -> None:
        ev = event if isinstance(event, RunEvent) else RunEvent.model_validate(event)
        text = encode("run-event", ev)
        if len(text) > self.bus.cfg.max_message_bytes:     # watchers drop it anyway; send a note instead
            text = encode("run-event", RunEvent(type=ev.type, seq=ev.seq, t=ev.t, data={
                "truncated": f"{len(text)} bytes > bus.max_message_bytes; see the run log"}))
        self.bus.publish(self._events, self.bus.keys.events, "run-event", text)

    def event(self, type: str, seq: int, t: float, **data: Any) -> None:
        self.publish(RunEvent(type=type, seq=seq, t=t, data=json.loads(json.dumps(data, default=str))))


class Watcher:
    """Subscribes to a run's events and measurements; items arrive in ``.queue`` as
    ``("event", RunEvent)``, ``("measurement", Measurement)``, ``("alive", (component, bool))`` or
    ``("invalid", reason)`` (a payload that failed validation)."""

    def __init__(self, bus: Bus, maxsize: int = 10000):
        import zenoh

        self.bus = bus
        self.queue: "queue.Queue[tuple[str, Any]]" = queue.Queue(maxsize)

        def put(item):
            try:
                self.queue.put_nowait(item)
            except queue.Full:
                pass

        def on_event(enc, text):
            try:
                put(("event", decode_obj("run-event", _strict_json(text))))
            except (ValueError, ValidationError) as exc:
                put(("invalid", str(exc)[:300]))

        key = bus.keys.measurements

        def on_meas(enc, text, att):
            # only what the instrument host signed (when its key is known), and only this run's
            if bus.verifier is not None:
                from cryptography.exceptions import InvalidSignature
                try:
                    if not att:
                        raise InvalidSignature()
                    bus.verifier.verify(att, signed_bytes(key, enc or "", None, text))
                except InvalidSignature:
                    put(("invalid", "measurement not signed by the instrument host; ignored"))
                    return
            try:
                m = decode_obj("measurement", _strict_json(text))
            except (ValueError, ValidationError) as exc:
                put(("invalid", str(exc)[:300]))
                return
            if m.run_id != bus.keys.run_id:
                put(("invalid", f"measurement of run {m.run_id!r} on run {bus.keys.run_id!r}; ignored"))
                return
            put(("measurement", m))

        bus.subscribe(bus.keys.events, on_event)
        bus.subscribe(bus.keys.measurements, on_meas, with_attachment=True)

        def on_alive(sample):
            comp = str(sample.key_expr).split("/")[-2]
            put(("alive", (comp, sample.kind == zenoh.SampleKind.PUT)))

        bus._track(bus.session.liveliness().declare_subscriber(
            f"{bus.keys.prefix}/alive/*/{bus.keys.run_id}", zenoh.handlers.Callback(on_alive, indirect=False),
            history=True))

    def get(self, timeout: float) -> tuple[str, Any] | None:
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None


def watch(bus: Bus) -> Watcher:
    return Watcher(bus)


# ---------------------------------------------------------------------------------------------- helpers

def embedded_pair(driver: InstrumentDriver, *, run_id: str = "embedded", cfg: BusConfig | None = None,
                  on_event: Callable[[str, dict], None] | None = None) -> tuple[RemoteInstrument, Callable[[], None]]:
    """An in-process instrument behind the bus code: one zenoh session with no endpoints (no port opened),
    the :class:`InstrumentServer` and the :class:`RemoteInstrument` both on it.  Returns the client and a
    closer (idempotent) that closes the session and the driver."""
    base = cfg if cfg is not None else BusConfig()
    bus = Bus(base, run_id, embedded=True)
    try:
        server = InstrumentServer(bus, driver, publish=False)
        client = RemoteInstrument(bus, getattr(driver, "model", None), on_event=on_event, wait=5.0)
    except BaseException:
        bus.close()
        raise
    client.server = server

    def closer() -> None:
        bus.close()
        try:
            driver.close()
        except Exception:
            pass

    return client, closer


def connect_instrument(cfg: BusConfig, run_id: str, model: InstrumentModel | None, *,
                       on_event: Callable[[str, dict], None] | None = None,
                       lease: dict[str, str] | None = None) -> RemoteInstrument:
    """The planner side of a distributed run: connect to the instrument host serving ``run_id`` and claim
    the run with ``lease`` (:func:`run_lease`).  The returned instrument owns its session (``close()``
    closes it)."""
    if not cfg.connect and not cfg.listen:
        raise ConfigError("bus.connect", "a distributed run needs bus.connect (e.g. ['tcp/127.0.0.1:7447']) "
                                         "or bus.listen")
    # a planner that connects does not also listen (a TOML shared with the host may list bus.listen)
    bus = Bus(cfg, run_id, listen=[] if cfg.connect else None)
    try:
        return RemoteInstrument(bus, model, on_event=on_event, owns_bus=True, lease=lease)
    except BaseException:
        bus.close()
        raise


def connect_auditor(cfg: BusConfig, run_id: str, fallback: Auditor, *, bus: Bus | None = None,
                    log: Callable[[dict], None] | None = None) -> RemoteAuditor:
    """Connect to the auditor host of ``run_id`` (reusing ``bus`` if given); falls back to ``fallback``.
    ``log`` receives the LLM call records the host sends back with each decision."""
    if bus is None:
        if not cfg.connect and not cfg.listen:
            raise ConfigError("bus.connect", "a remote auditor needs bus.connect or bus.listen")
        b = Bus(cfg, run_id, listen=[] if cfg.connect else None)
        try:
            return RemoteAuditor(b, fallback, owns_bus=True, log=log)
        except BaseException:
            b.close()
            raise
    return RemoteAuditor(bus, fallback, log=log)
