"""``tasai ariane serve CONFIG [--listen HOST:PORT] [--out DIR] [--allow ADDR ...] [--insecure-open]``.

Serves the ARIANE protocol that NICOS's ``qaiscan``/``qaigrid`` speak (:mod:`tasai.integrations.ariane`): NICOS
measures, tasai's planner chooses every point.  Set the experiment device's ``ariane_host`` to the printed
endpoint.  Prints one line ``READY ariane listen=HOST:PORT out=DIR`` once bound, then serves until SIGTERM,
SIGINT or end of stdin (ignored when stdin is ``/dev/null``; ``--no-stdin``), finishes the scan in progress
(its summary is written) and exits 0.  Started again with the same ``--out``, it resumes an unfinished scan.
"""
from __future__ import annotations

import sys
import threading


def register(sub) -> None:
    p = sub.add_parser("ariane", help="serve the ARIANE protocol for NICOS's qaiscan (tasai chooses the points)")
    asub = p.add_subparsers(dest="action", metavar="ACTION")
    s = asub.add_parser("serve", help="answer qaiscan's requests until SIGTERM/SIGINT/stdin EOF")
    s.add_argument("config", help="experiment TOML (candidate models, observation, instrument model, stopping)")
    s.add_argument("--listen", default="127.0.0.1:11657", metavar="HOST:PORT",
                   help="address to bind (default 127.0.0.1:11657, ARIANE's port; port 0 = pick a free one)")
    s.add_argument("--out", default="tasai-ariane", metavar="DIR",
                   help="folder of the scans' run folders (scan-001, ...); an unfinished one is resumed")
    s.add_argument("--allow", action="append", default=[], metavar="ADDRESS",
                   help="client address allowed to connect (needed for a non-loopback --listen; repeatable)")
    s.add_argument("--insecure-open", action="store_true",
                   help="bind a non-loopback address without an allow list (any host that reaches it may steer "
                        "the scan; warned)")
    s.add_argument("--monitor-rate", type=float, metavar="PER_S",
                   help="monitor counts per second: normalise counts per monitor instead of per count time")
    s.add_argument("--seed", type=int, help="override run.seed")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    s.add_argument("--no-stdin", action="store_true", help="do not stop at end of stdin")
    s.set_defaults(func=serve)
    p.set_defaults(func=lambda args: _need_action())


def _need_action() -> int:
    from tasai.errors import UsageError
    raise UsageError("ariane: give an action: `tasai ariane serve CONFIG --listen 127.0.0.1:11657`")


def serve(args) -> int:
    from tasai.commands.instrument import Shutdown
    from tasai.config import load_config
    from tasai.errors import UsageError
    from tasai.integrations.ariane import ArianeServer, ArianeService
    overrides = list(args.set)
    if args.seed is not None:
        overrides.append(f"run.seed={args.seed}")
    if args.monitor_rate is not None and not args.monitor_rate > 0:
        raise UsageError(f"--monitor-rate: {args.monitor_rate} is not a positive rate (monitor counts per second)")
    cfg, _ = load_config(args.config, overrides)
    shutdown = Shutdown(not args.no_stdin)

    def say(msg: str) -> None:
        print(f"tasai: {msg}", file=sys.stderr, flush=True)

    service = ArianeService(cfg, args.out, monitor_rate=args.monitor_rate, progress=say)
    server = ArianeServer(service, args.listen, allow=args.allow, insecure_open=args.insecure_open, warn=say)
    stop = threading.Event()
    loop = threading.Thread(target=server.serve, args=(stop,), name="tasai-ariane", daemon=True)
    try:
        print(f"READY ariane listen={server.endpoint} out={args.out} "
              f"access={'allow ' + ','.join(args.allow) if args.allow else ('OPEN' if args.insecure_open else 'loopback')}",
              flush=True)
        loop.start()
        why = shutdown.wait()
        stop.set()
        loop.join(5)
        say(f"ARIANE server stopping ({why}) after {server.requests} request(s)")
        service.close()
    finally:
        stop.set()
        server.close()
    return 0
