"""The bus: distributed runs over zenoh (planner, instrument host and auditor host as separate processes).

Key-expression layout (``P`` = ``[bus] prefix``, default ``tasai``; ``R`` = the run id)::

    P/R/instrument/request   queryable  measurement-request in  ->  measurement | refusal out
    P/R/instrument/state     queryable  (no payload)           ->  instrument state (position, clock, instance)
    P/R/instrument/sync      queryable  sync document in       ->  instrument state
    P/R/measurements         publications (BLOCK): every *new* measurement the instrument host counted
    P/R/events               publications (BLOCK): run-event messages from the planner
    P/R/auditor/decide       queryable  audit-request in       ->  audit-decision out
    P/alive/instrument/R     liveliness token of the instrument host serving run R
    P/alive/auditor/R        liveliness token of the auditor host serving run R
    P/alive/planner/R        liveliness token of the planner running R

Topology: the instrument host is the hub.  It listens (peer mode); the planner, the auditor host and any
``tasai watch`` connect to it in client mode, and zenoh routes between the clients through the hub
(peers do not forward for other peers, so the clients must not be peers)::

    tasai instrument serve run.toml --listen tcp/0.0.0.0:7447           # prints READY ...
    tasai auditor serve run.toml --connect tcp/instr-host:7447
    tasai run run.toml --connect tcp/instr-host:7447
    tasai watch --connect tcp/instr-host:7447 --run-id pilot-s0

with, for access control, in the TOML::

    [bus]
    users_file = "/etc/tasai/users.txt"     # instrument host: 'user:password' lines
    instrument_users = ["planner"]          # only these may send requests; others may watch
    user = "planner"                        # connecting sides
    password_env = "TASAI_BUS_PASSWORD"     # or password_file = "..."
    tls_root_ca = "ca.pem"                  # with tls/HOST:PORT endpoints; tls_cert/tls_key on the host

Every payload is JSON validated against its schema (:mod:`tasai.schemas`) on *both* sides.  The reply
encoding names the schema (``application/json;measurement``, ``application/json;refusal``, ...), so a
reply is decoded with the schema it claims and rejected if it does not match.

Semantics
---------
* **Timeouts everywhere.**  Every query carries an explicit timeout; "no ok reply" (no replier, a denied
  query, a replier killed mid-request, an expired lease) is a failure, never a result.
* **Idempotent by request id.**  :class:`InstrumentServer` keeps a table ``id -> reply``; a repeated id
  returns the stored measurement (or refusal) and never counts again; the same id with a different request
  is refused.  The table lives in the server process only: **the planner's run log is the source of
  truth**.  When an instrument host is restarted it comes up with an empty table and a new *instance* id;
  :class:`RemoteInstrument` notices the new instance, sends it the planner's view (position, clock and
  every measurement received so far, :meth:`InstrumentDriver.sync`) and resends the in-flight request with
  the *same* id.  The simulated instrument derives the noise of request ``seq`` from the run seed and ``seq`` (tasai.run.streams), so
  the re-count of a request whose reply was lost is identical to the lost one: the planner receives every
  measurement exactly once and the run matches an uninterrupted one.  (A real instrument re-counts.)
* **Dead peers are seen through liveliness.**  Killing a host (even ``kill -9``) drops its token within
  milliseconds (the OS closes the socket); a hung host is detected when the link lease expires
  (``[bus] lease``, default 2 s).  :class:`RemoteInstrument` then pauses, reports ``instrument_lost`` /
  ``instrument_back`` through ``on_event``, and continues when the instrument returns (up to
  ``[bus] reconnect_timeout``).  :class:`RemoteAuditor` falls back to a deterministic auditor when the
  remote one is dead, slow (``[bus] audit_timeout``) or replies with an invalid decision, and marks the
  decision ``fallback=True`` with the reason.
* **Access control.**  A listening host with ``users_file`` only accepts peers that authenticate with
  zenoh's usrpwd (challenge/response: the password never crosses the wire).  Connecting sides run in
  client mode by default, so a wrong password makes the connection fail instead of silently opening an
  isolated session.  TLS (``tls/HOST:PORT`` endpoints) and mutual TLS come from ``[bus] tls_*``.  Whoever
  sent a request, the instrument host re-validates it: schema, run id, reachability with the driver's own
  model, then the driver's own limits (kinematics, motor limits, count-time bounds).  Passwords are read
  from ``password_env`` or ``password_file`` at open time, never stored in a printed config
  (:func:`redact`).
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
import json
import os
import queue
import re
import socket
import threading
import time
import uuid
import weakref
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import jsonschema

from tasai.config import BusConfig
from tasai.errors import ConfigError, RequestRefused, TransportError, ValidationError
from tasai.instrument import InstrumentDriver, InstrumentModel, Position
from tasai.messages import AuditDecision, AuditReply, AuditRequest, Measurement, MeasurementRequest, Refusal, RunEvent
from tasai.planning.policy import Auditor
from tasai.schemas import decode, decode_obj, encode, validate

__all__ = [
    "BusError", "Keys", "Bus", "InstrumentServer", "RemoteInstrument", "AuditorServer", "RemoteAuditor",
    "EventPublisher", "Watcher", "watch", "embedded_pair", "connect_instrument", "connect_auditor",
    "zenoh_config", "redact", "read_password", "check_endpoint", "free_tcp_port",
]


class BusError(TransportError):
    """The bus could not deliver: no peer, a timeout, an invalid reply, a peer error."""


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
    def sync(self) -> str:
        return f"{self.base}/instrument/sync"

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


def zenoh_config(cfg: BusConfig, *, listen: list[str] | None = None, connect: list[str] | None = None,
                 embedded: bool = False):
    """The ``zenoh.Config`` for a session (see the module docstring for the choices).

    Multicast and gossip scouting are always off; a session listens only on the given endpoints (none in
    embedded mode).  Returns ``(config, mode)``."""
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
    for key, value in _access_settings(cfg, listen).items():
        put(key, value)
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


def _access_settings(cfg: BusConfig, listen: list[str]) -> dict[str, Any]:
    """The zenoh settings of user/password authentication and, on a listening host, the access control."""
    out: dict[str, Any] = {}
    pw = read_password(cfg)
    usrpwd: dict[str, str] = {}
    if cfg.user:
        usrpwd.update(user=cfg.user, password=pw or "")
    if cfg.users_file:
        _check_file(cfg.users_file, "bus.users_file")
        usrpwd["dictionary_file"] = cfg.users_file
    if usrpwd:
        out["transport/auth/usrpwd"] = usrpwd
    if cfg.instrument_users is not None and listen:
        acl = instrument_acl(cfg)
        if acl is not None:
            out["access_control"] = acl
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


def instrument_acl(cfg: BusConfig) -> dict[str, Any] | None:
    """zenoh access control for an instrument host: users outside ``instrument_users`` may not query
    ``P/*/instrument/request`` or ``P/*/instrument/sync`` (their queries are dropped at ingress); everything
    else (state, events, measurements, liveliness, the auditor) stays open to authenticated users."""
    if not cfg.users_file:
        raise ConfigError("bus.instrument_users", "restricting who may send requests needs bus.users_file "
                                                  "(the 'user:password' lines of the listening host)")
    _check_file(cfg.users_file, "bus.users_file")
    known = _usernames(cfg.users_file)
    unknown = [u for u in cfg.instrument_users or [] if u not in known]
    if unknown:
        raise ConfigError("bus.instrument_users", f"{unknown} are not in users_file {cfg.users_file!r} "
                                                  f"(users there: {known})")
    others = [u for u in known if u not in (cfg.instrument_users or [])]
    if not others:
        return None
    return {"enabled": True, "default_permission": "allow",
            "rules": [{"id": "no-instrument-requests", "messages": ["query"], "flows": ["ingress"],
                       "permission": "deny",
                       "key_exprs": [f"{cfg.prefix}/*/instrument/request", f"{cfg.prefix}/*/instrument/sync"]}],
            "subjects": [{"id": "watch-only", "usernames": others}],
            "policies": [{"rules": ["no-instrument-requests"], "subjects": ["watch-only"]}]}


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
                 connect: list[str] | None = None, embedded: bool = False, connect_timeout: float | None = None):
        import zenoh

        self.cfg = cfg if cfg is not None else BusConfig()
        self.keys = Keys(self.cfg.prefix, run_id)
        self.embedded = embedded
        listen = resolve_port0(self.cfg.listen if listen is None else listen) if not embedded else []
        self.listen = listen
        self.connect = [] if embedded else list(self.cfg.connect if connect is None else connect)
        zcfg, self.mode = zenoh_config(self.cfg, listen=self.listen, connect=self.connect, embedded=embedded)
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
                    raise BusError(f"bus: could not connect to {', '.join(self.connect)} within {wait:g} s "
                                   f"(nothing listening, or the host refused our credentials; is the instrument "
                                   f"host running?)") from None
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
                "user": self.cfg.user, "auth": bool(self.cfg.user or self.cfg.users_file),
                "tls": any(e.startswith(("tls/", "quic/")) for e in self.listen + self.connect)}

    # ------------------------------------------------------------------ primitives
    def query(self, key: str, payload: str | None, timeout: float, encoding: str | None = None):
        """One query; returns ``(encoding_name, text)`` of the first ok reply.

        Raises :class:`BusError` with ``.kind`` = 'empty' (no reply at all), 'timeout' or 'error'."""
        import zenoh

        if self._closed:
            raise _bus_error("closed", "bus: session is closed")
        kw: dict[str, Any] = {"timeout": float(timeout)}
        if payload is not None:
            kw["payload"] = payload
            kw["encoding"] = encoding or "application/json"
        try:
            replies = list(self.session.get(key, **kw))
        except zenoh.ZError as exc:
            raise _bus_error("error", f"bus: query {key} failed: {exc}") from None
        errors = []
        for r in replies:
            if r.ok is not None:
                return _enc_name(r.ok.encoding), r.ok.payload.to_string()
            try:
                errors.append(r.err.payload.to_string())
            except Exception:
                errors.append("unreadable error reply")
        if not errors:
            raise _bus_error("empty", f"bus: no reply on {key}")
        if all(e == "Timeout" for e in errors):
            raise _bus_error("timeout", f"bus: no reply on {key} within {timeout:g} s")
        raise _bus_error("error", f"bus: {key}: {'; '.join(e for e in errors if e != 'Timeout')[:500]}")

    def serve(self, key: str, handler: Callable[[str | None, str | None], tuple[str, str]],
              name: str = "serve") -> None:
        """Declare a queryable on ``key``; ``handler(encoding_name, text) -> (schema_name, reply_text)``.

        The handler runs on a daemon worker thread (one per queryable, so requests are serialised); an
        exception becomes an error reply (never a silent empty reply)."""
        import zenoh

        q = self._track(self.session.declare_queryable(key, zenoh.handlers.FifoChannel(64)))

        def loop():
            try:
                for query in q:
                    with query:
                        try:
                            text = query.payload.to_string() if query.payload is not None else None
                            enc = _enc_name(query.encoding) if query.payload is not None else None
                            rname, rtext = handler(enc, text)
                            query.reply(key, rtext, encoding=_enc(rname))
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

    def publisher(self, key: str, schema_name: str):
        import zenoh

        return self._track(self.session.declare_publisher(
            key, encoding=_enc(schema_name), congestion_control=zenoh.CongestionControl.BLOCK))

    def subscribe(self, key: str, callback: Callable[[str | None, str], None]) -> None:
        """Callback ``(schema_name, text)`` on zenoh's own thread; keep it short (e.g. put into a queue)."""
        import zenoh

        def cb(sample):
            try:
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
_SYNC_SCHEMA = {
    "type": "object",
    "required": ["position", "clock", "done"],
    "properties": {
        "position": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
        "clock": {"type": "number"},
        "done": {"type": "array", "items": {"type": "object"}},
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


class InstrumentServer:
    """Hosts an :class:`InstrumentDriver` on the bus.

    Every request is re-validated: JSON Schema, pydantic model, run id, reachability with the driver's own
    model, then the driver's own checks (kinematics, motor limits, count-time bounds).  A refused request
    moves nothing.  Replies are stored by request id (idempotency)."""

    def __init__(self, bus: Bus, driver: InstrumentDriver, *, publish: bool = True,
                 on_measure: Callable[[Measurement], None] | None = None):
        self.bus = bus
        self.driver = driver
        self.instance = uuid.uuid4().hex
        self.table: dict[str, tuple[str | None, str, str]] = {}   # id -> (request json, schema name, reply)
        self.counted = 0          # measurements counted by the driver in this process
        self.refused = 0
        self._lock = threading.Lock()
        self._on_measure = on_measure
        self._pub = bus.publisher(bus.keys.measurements, "measurement") if publish else None
        bus.serve(bus.keys.request, self._on_request, "instrument-request")
        bus.serve(bus.keys.state, self._on_state, "instrument-state")
        bus.serve(bus.keys.sync, self._on_sync, "instrument-sync")
        bus.token("instrument")   # last: the queryables exist before anyone sees us alive

    # -- handlers
    def _refuse(self, rid: str, reason: str) -> tuple[str, str]:
        self.refused += 1
        return "refusal", encode("refusal", Refusal(request_id=rid, reason=reason))

    def _on_request(self, enc: str | None, text: str | None) -> tuple[str, str]:
        with self._lock:
            return self._handle(enc, text)

    def handle(self, text: str) -> tuple[str, str]:
        """Handle one request text (the wire path, callable directly)."""
        with self._lock:
            return self._handle("measurement-request", text)

    def _handle(self, enc: str | None, text: str | None) -> tuple[str, str]:
        if text is None:
            return self._refuse("?", "measurement-request: empty payload")
        rid = "?"
        try:
            raw = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            return self._refuse(rid, f"measurement-request: not valid JSON: {exc}")
        if isinstance(raw, dict) and isinstance(raw.get("id"), str):
            rid = raw["id"][:200]
        if enc not in (None, "measurement-request"):
            return self._refuse(rid, f"payload encoding names schema {enc!r}; expected measurement-request")
        try:
            req: MeasurementRequest = decode_obj("measurement-request", raw)
        except ValidationError as exc:
            return self._refuse(rid, str(exc))
        canon = json.dumps(req.model_dump(mode="json"), sort_keys=True)
        have = self.table.get(req.id)
        if have is not None:
            if have[0] is not None and have[0] != canon:
                return self._refuse(req.id, f"id: request id {req.id!r} was already used for a different request")
            if have[1] == "measurement":
                # answering a resent id: the instrument stands where that count left it (a planner that
                # re-attached after a restart synced us back to its last *logged* point, before this one)
                m = Measurement.model_validate_json(have[2])
                if m.finished_at > float(self.driver.clock()):
                    self.driver.sync(Position(m.h, m.k, m.l, m.E), m.finished_at, None)
            return have[1], have[2]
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
                self.table[req.id] = (canon, out[0], out[1])
                return out
        try:
            m = self.driver.measure(req)
        except RequestRefused as exc:
            out = self._refuse(req.id, exc.reason)
            self.table[req.id] = (canon, out[0], out[1])
            return out
        text_out = encode("measurement", m)
        if m.request_id != req.id:
            raise BusError(f"driver returned measurement {m.request_id!r} for request {req.id!r}")
        self.counted += 1
        self.table[req.id] = (canon, "measurement", text_out)
        if self._pub is not None:
            try:
                self._pub.put(text_out)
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

    def _on_sync(self, enc, text) -> tuple[str, str]:
        if text is None:
            raise ValidationError("instrument-sync: empty payload")
        doc = _check(_SYNC_SCHEMA, json.loads(text), "instrument-sync")
        done: dict[str, Measurement] = {}
        for i, d in enumerate(doc["done"]):
            try:
                validate("measurement", d)
            except ValidationError as exc:
                raise ValidationError(f"instrument-sync: done[{i}]: {exc}") from None
            m = Measurement.model_validate(d)
            if m.run_id != self.bus.keys.run_id:
                raise ValidationError(f"instrument-sync: done[{i}].run_id: {m.run_id!r} is not this run")
            done[m.request_id] = m
        h, k, l, E = doc["position"]
        with self._lock:
            self.driver.sync(Position(h, k, l, E), float(doc["clock"]), done)
            for rid, m in done.items():
                self.table.setdefault(rid, (None, "measurement", encode("measurement", m)))
            return "instrument-state", json.dumps(self.state())


class RemoteInstrument(InstrumentDriver):
    """The planner's :class:`InstrumentDriver` for an instrument host on the bus.

    ``measure`` sends the request as a query (timeout ``cfg.timeout`` + the count time), treats "no ok
    reply" as a failure, waits while the instrument's liveliness token is gone, and resends the *same*
    request id until it gets the measurement (or a refusal, raised as :class:`RequestRefused`).
    ``on_event(type, data)`` is told ``instrument_lost`` / ``instrument_back``."""

    def __init__(self, bus: Bus, model: InstrumentModel | None, *, timeout: float | None = None,
                 reconnect_timeout: float | None = None, on_event: Callable[[str, dict], None] | None = None,
                 wait: float | None = None, owns_bus: bool = False):
        self.bus = bus
        self.model = model
        self.timeout = float(timeout if timeout is not None else bus.cfg.timeout)
        self.reconnect_timeout = float(reconnect_timeout if reconnect_timeout is not None
                                       else bus.cfg.reconnect_timeout)
        self.on_event = on_event
        self.owns_bus = owns_bus
        self.live = bus.track_alive("instrument")
        self.done: dict[str, Measurement] = {}
        self.retries = 0          # resends of an in-flight request
        self.max_silent = 25      # empty replies in a row from a live host before giving up (ACL denial)
        self.outages = 0
        self._pause = threading.Event()
        w = self.timeout if wait is None else wait
        if not self.live.wait_alive(w):
            raise BusError(f"bus: no instrument serving run {bus.keys.run_id!r} appeared within {w:g} s "
                           f"({bus._where()})")
        st = self._state(w)
        self.instance = st["instance"]
        self.name = st["name"]
        self._describe = st.get("describe") or {"name": self.name}
        self._pos = Position(*st["position"])
        self._clock = float(st["clock"])

    # -- state
    def _state(self, timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            try:
                enc, text = self.bus.query(self.bus.keys.state, None, min(self.timeout, max(0.05, deadline - time.monotonic())))
                if enc != "instrument-state":
                    raise BusError(f"bus: state reply has schema {enc!r}")
                return _check(_STATE_SCHEMA, json.loads(text), "instrument-state")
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
        self._pos = Position(*position.as_tuple())
        self._clock = float(clock)
        if done:
            self.done.update(done)
        self._send_sync(self.timeout)

    def _send_sync(self, timeout: float) -> None:
        doc = {"position": [float(x) for x in self._pos.as_tuple()], "clock": self._clock,
               "done": [m.model_dump(mode="json") for m in self.done.values()]}
        enc, text = self.bus.query(self.bus.keys.sync, json.dumps(doc), timeout, encoding=_enc("instrument-sync"))
        st = _check(_STATE_SCHEMA, json.loads(text), "instrument-state")
        self.instance = st["instance"]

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
                # a restarted host has an empty table and a new instance id: give it our view first
                if not self._resync_if_new():
                    if give_up is not None and time.monotonic() > give_up:
                        raise BusError(f"bus: instrument for run {self.bus.keys.run_id!r} did not answer for "
                                       f"{self.reconnect_timeout:g} s (request {request.id} not measured)")
                    continue
                if lost_reported:
                    self._event("instrument_back", {"request_id": request.id, "seq": request.seq,
                                                    "instance": self.instance})
                    lost_reported = False
            attempt += 1
            try:
                enc, reply = self.bus.query(self.bus.keys.request, text, timeout,
                                            encoding=_enc("measurement-request"))
            except BusError as exc:
                if getattr(exc, "kind", "") in ("error", "closed"):
                    raise
                self.retries += 1
                if exc.kind == "empty" and self.live.alive.is_set():
                    empties += 1
                    if empties >= self.max_silent:   # ~10 s of silence from a host that answers state queries
                        raise BusError(f"bus: the instrument host of run {self.bus.keys.run_id!r} is alive but "
                                       f"does not answer measurement requests (is user {self.bus.cfg.user!r} "
                                       f"allowed to send them? see bus.instrument_users)") from None
                else:
                    empties = 0
                if give_up is None:
                    give_up = time.monotonic() + self.reconnect_timeout
                if time.monotonic() > give_up:
                    raise BusError(f"bus: request {request.id} got no reply for {self.reconnect_timeout:g} s: "
                                   f"{exc}") from None
                # a dead host drops its token at once; no reply while it looks alive is a declaration race or
                # a transient link drop: back off a little and resend the same id
                self.live.lost.wait(backoff)
                backoff = min(backoff * 2, 0.5)
                continue
            return self._accept_reply(request, enc, reply)

    def _accept_reply(self, request: MeasurementRequest, enc: str, reply) -> Measurement:
        """The host's answer to ``request``: a refusal is raised as RequestRefused; a measurement that answers
        it is stored and moves the position and the clock; anything else is a BusError."""
        if enc == "refusal":
            ref: Refusal = decode("refusal", reply)
            if ref.request_id != request.id:
                raise BusError(f"bus: refusal for {ref.request_id!r} in reply to {request.id!r}")
            raise RequestRefused(ref.reason, request.id)
        if enc != "measurement":
            raise BusError(f"bus: reply to {request.id} has schema {enc!r}; expected measurement or refusal")
        m: Measurement = decode("measurement", reply)
        if m.request_id != request.id or m.seq != request.seq or m.run_id != request.run_id:
            raise BusError(f"bus: measurement {m.request_id!r}/seq {m.seq} does not answer request "
                           f"{request.id!r}/seq {request.seq}")
        self.done[m.request_id] = m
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
        """After an outage or a failed attempt: if the host is a new instance (restarted, empty table), send
        it the planner's view before resending.  Returns False if the host vanished again meanwhile."""
        try:
            st = self._state(min(self.timeout, 5.0))
        except BusError:
            return False
        if st["instance"] != self.instance:
            try:
                self._send_sync(self.timeout)
            except BusError:
                return False
        return True

    def close(self) -> None:
        if self.owns_bus:
            self.bus.close()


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
        self._events.put(encode("run-event", ev))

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
                put(("event", decode("run-event", text)))
            except ValidationError as exc:
                put(("invalid", str(exc)))

        def on_meas(enc, text):
            try:
                put(("measurement", decode("measurement", text)))
            except ValidationError as exc:
                put(("invalid", str(exc)))

        bus.subscribe(bus.keys.events, on_event)
        bus.subscribe(bus.keys.measurements, on_meas)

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
                       on_event: Callable[[str, dict], None] | None = None) -> RemoteInstrument:
    """The planner side of a distributed run: connect to the instrument host serving ``run_id``.
    The returned instrument owns its session (``close()`` closes it)."""
    if not cfg.connect and not cfg.listen:
        raise ConfigError("bus.connect", "a distributed run needs bus.connect (e.g. ['tcp/127.0.0.1:7447']) "
                                         "or bus.listen")
    # a planner that connects does not also listen (a TOML shared with the host may list bus.listen)
    bus = Bus(cfg, run_id, listen=[] if cfg.connect else None)
    try:
        return RemoteInstrument(bus, model, on_event=on_event, owns_bus=True)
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
