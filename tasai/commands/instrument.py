"""``tasai instrument serve CONFIG [--listen tcp/HOST:PORT] [--run-id ID] [--seed N] [--set k=v ...] [--insecure]``.

Hosts the instrument driver named in ``[instrument] driver`` on the bus (:class:`tasai.run.bus.InstrumentServer`).
Prints one line ``READY instrument run=ID listen=ENDPOINT[,..] instance=HEX`` once the queryables and the
liveliness token are declared, then serves until SIGTERM, SIGINT or end of stdin (stdin is ignored when it
is ``/dev/null``), closes the session and exits 0.  The run id defaults to ``{run.name}-s{seed}``, the
controller's default, so ``tasai run CONFIG --connect ENDPOINT`` finds it.

Secure by default (docs/security.md): ``--listen`` defaults to ``tcp/127.0.0.1:7447`` (loopback); any other
address needs ``bus.users_file`` and TLS unless ``--insecure`` is given (then a loud warning is printed).  On
loopback without a users file the host generates one password per role and writes them, with its public
key, to a credential file (mode 0600) where planners, auditors and watchers on this machine find it; the
host prints where it is (stderr) and how to use it from another machine.
"""
from __future__ import annotations

import json
import os
import signal
import stat
import sys
import threading
from typing import Any, Callable


def register(sub) -> None:
    p = sub.add_parser("instrument", help="host an instrument driver on the zenoh bus")
    isub = p.add_subparsers(dest="action", metavar="ACTION")
    s = isub.add_parser("serve", help="serve the configured instrument until SIGTERM/SIGINT/stdin EOF")
    add_bus_args(s, listen_required=True)
    s.add_argument("--seed", type=int, help="override run.seed (the simulated instrument derives its noise stream from it, tasai.run.streams)")
    s.add_argument("--drop-lease", action="store_true",
                   help="forget this run's saved lease and record (a planner that held it will never resume)")
    s.set_defaults(func=serve)
    p.set_defaults(func=lambda args: _need_action(p))


def _need_action(p) -> int:
    from tasai.errors import UsageError
    raise UsageError("instrument: give an action: `tasai instrument serve CONFIG --listen tcp/HOST:PORT`")


def add_bus_args(s, listen_required: bool = False) -> None:
    s.add_argument("config", help="experiment TOML")
    s.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (default tcp/127.0.0.1:7447, loopback; port 0 = pick a free port; "
                        "any other address needs bus.users_file and TLS, or --insecure)"
                        + ("" if listen_required else "; or use --connect"))
    s.add_argument("--insecure", action="store_true",
                   help="DANGEROUS: listen without authentication (and off loopback without TLS); anyone who "
                        "reaches the endpoint may use the host")
    s.add_argument("--credentials", metavar="FILE",
                   help="connecting side: the credential file the hub printed (default: found by endpoint)")
    s.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint of a host to connect to (e.g. the instrument host acting as hub)")
    s.add_argument("--run-id", help="run id served (default: {run.name}-s{seed}, the controller's default)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    s.add_argument("--no-stdin", action="store_true", help="do not stop at end of stdin")


def load(args, need_listen: bool):
    """Load the config with overrides; return (cfg, bus_cfg, run_id)."""
    from tasai.config import load_config
    from tasai.errors import UsageError
    overrides = list(args.set)
    if getattr(args, "seed", None) is not None:
        overrides.append(f"run.seed={args.seed}")
    cfg, _ = load_config(args.config, overrides)
    if args.listen or args.connect:          # the command line says exactly where
        listen, connect = list(args.listen), list(args.connect)
    elif need_listen:                        # a hub listens; the TOML's bus.connect is for the planners
        listen, connect = list(cfg.bus.listen), []
    elif cfg.bus.connect:                    # a client of the hub
        listen, connect = [], list(cfg.bus.connect)
    else:
        listen, connect = list(cfg.bus.listen), []
    if need_listen and not listen:
        listen = [DEFAULT_LISTEN]            # loopback: nothing outside this machine can reach it
    update = {"listen": listen, "connect": connect}
    if getattr(args, "insecure", False):
        update["insecure"] = True
    if getattr(args, "credentials", None):
        update["credentials"] = args.credentials
    bus = cfg.bus.model_copy(update=update)
    if not bus.listen and not bus.connect:
        raise UsageError("--listen/--connect: give an endpoint to listen on or to connect to")
    run_id = args.run_id or f"{cfg.run.name}-s{cfg.run.seed}"
    return cfg, bus, run_id


DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def announce_security(bus, what: str = "instrument") -> None:
    """Print (stderr) the security of a listening host: loud warnings, where the credentials and the public
    key are, and how to use them from another machine."""
    for w in bus.security_warnings:
        print(f"tasai {what}: WARNING: {w}", file=sys.stderr, flush=True)
    if bus.credential_file and bus.listen:
        where = bus.credential_file
        if bus.generated_credentials:
            print(f"tasai {what}: credentials: {where} (mode 0600; one password per role: planner, auditor, "
                  f"watcher). Planners, auditors and `tasai watch` on this machine find it by endpoint; on "
                  f"another machine copy it there (keep it private) and pass --credentials FILE or set "
                  f"bus.credentials = \"FILE\"", file=sys.stderr, flush=True)
        else:
            print(f"tasai {what}: host public key: {where} (give planners bus.credentials = that file, or "
                  f"bus.host_public_key = {where[:-5] + '.pub' if where.endswith('.json') else where})",
                  file=sys.stderr, flush=True)


def _stdin_is_null() -> bool:
    try:
        st = os.fstat(0)
        null = os.stat(os.devnull)
        return stat.S_ISCHR(st.st_mode) and st.st_rdev == null.st_rdev
    except OSError:
        return True


class Shutdown:
    """Catches SIGTERM/SIGINT (and, optionally, stdin EOF) from construction on; :meth:`wait` blocks until
    one of them happened.  Create it *before* announcing READY, so an early signal is never lost."""

    def __init__(self, watch_stdin: bool = True):
        self.stop = threading.Event()
        self.why: list[str] = []
        self._old = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._old[sig] = signal.signal(sig, self._on_signal)
        if watch_stdin and not _stdin_is_null():
            threading.Thread(target=self._reader, name="tasai-stdin", daemon=True).start()

    def _on_signal(self, signum, frame):
        self.why.append(signal.Signals(signum).name)
        self.stop.set()

    def _reader(self):
        try:
            while sys.stdin.readline():
                pass
        except Exception:
            pass
        self.why.append("stdin EOF")
        self.stop.set()

    def wait(self) -> str:
        try:
            while not self.stop.wait(0.5):
                pass
        finally:
            for sig, h in self._old.items():
                signal.signal(sig, h)
        return self.why[0] if self.why else "stop"


def wait_for_shutdown(watch_stdin: bool = True) -> str:
    """Block until SIGTERM, SIGINT or stdin EOF; return which one."""
    return Shutdown(watch_stdin).wait()


from tasai.plugins import call_factory  # noqa: E402,F401  (re-exported for the auditor host)


def serve(args) -> int:
    from tasai.run.bus import Bus, InstrumentServer
    from tasai.run.controller import build_instrument
    cfg, buscfg, run_id = load(args, need_listen=True)
    shutdown = Shutdown(not args.no_stdin)
    driver = build_instrument(cfg)
    try:
        with Bus(buscfg, run_id, role="instrument") as bus:
            server = InstrumentServer(bus, driver, fresh=bool(getattr(args, "drop_lease", False)))
            d = bus.describe()
            announce_security(bus)
            print(f"READY instrument run={run_id} listen={','.join(bus.listen)} instance={server.instance} "
                  f"driver={cfg.instrument.driver} auth={'usrpwd' if d['auth'] else 'none'} "
                  f"acl={'yes' if d['acl'] else 'no'} signed={'yes' if d['signed'] else 'no'} "
                  f"tls={'yes' if d['tls'] else 'no'}", flush=True)
            why = shutdown.wait()
            print(json.dumps({"stopped": why, "counted": server.counted, "refused": server.refused,
                              "answered": server.answered, "restored": server.restored,
                              "oversized": bus.oversized, "table": len(server.table)}), file=sys.stderr, flush=True)
    finally:
        try:
            driver.close()
        except Exception:
            pass
    return 0
