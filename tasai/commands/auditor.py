"""``tasai auditor serve CONFIG (--listen ENDPOINT | --connect ENDPOINT) [--run-id ID] [--set k=v ...]``.

Hosts the auditor (or LLM committee) configured in ``[audit]`` on ``{prefix}/{run_id}/auditor/decide``
(:class:`tasai.run.bus.AuditorServer`).  Usually it connects to the instrument host (the hub) as a client; it
may also listen itself.  Prints ``READY auditor run=ID ...`` and serves until SIGTERM, SIGINT or end of
stdin.  The planner falls back to its deterministic auditor whenever this host is dead or slow.
CONFIG needs no ``[truth]``; if it has one (the same TOML as the instrument host's) it is dropped on load:
the auditor never holds the simulated instrument's truth.
"""
from __future__ import annotations

import json
import sys

from tasai.commands.instrument import Shutdown, add_bus_args, announce_security, call_factory, load


def register(sub) -> None:
    p = sub.add_parser("auditor", help="host the configured auditor or LLM committee on the zenoh bus")
    asub = p.add_subparsers(dest="action", metavar="ACTION")
    s = asub.add_parser("serve", help="serve the configured auditor until SIGTERM/SIGINT/stdin EOF")
    add_bus_args(s)
    s.set_defaults(func=serve)
    p.set_defaults(func=_need_action)


def _need_action(args) -> int:
    from tasai.errors import UsageError
    raise UsageError("auditor: give an action: `tasai auditor serve CONFIG --connect tcp/HOST:PORT`")


def build_auditor(cfg, registry=None, log=None):
    """The auditor named in ``[audit] auditor``, built the way the controller builds it."""
    from tasai.errors import ConfigError
    from tasai.plugins import Registry
    reg = registry or Registry()
    name = cfg.audit.auditor
    if name == "none" and "none" not in reg.names("auditor"):
        raise ConfigError("audit.auditor", "'none' configures no auditor; there is nothing to serve "
                                           f"(choose one of: {', '.join(reg.names('auditor'))})")
    spec = reg.get("auditor", name)
    opts = dict(cfg.audit.options)
    if spec.options:
        return reg.create("auditor", name, **opts)
    return call_factory(spec.factory, log=log, committee=cfg.audit.committee, registry=reg, **opts)


def serve(args) -> int:
    from tasai.run.bus import AuditorServer, Bus, redact

    cfg, buscfg, run_id = load(args, need_listen=False)
    cfg = cfg.without_truth()       # the auditor is planner-side: a simulated truth in its TOML is dropped at once
    shutdown = Shutdown(not args.no_stdin)

    calls: list[dict] = []     # a decision's LLM call records: sent back with it to the planner's run log

    def log(data):
        calls.append(data)
        try:
            print(json.dumps({"llm_call": redact(data)}, default=str)[:4000], file=sys.stderr, flush=True)
        except Exception:
            pass

    auditor = build_auditor(cfg, log=log)
    from tasai.planning.policy import auditor_problems
    for problem in auditor_problems(auditor):     # e.g. a committee member without its key
        print(f"tasai auditor: warning: {problem}", file=sys.stderr, flush=True)
    try:
        with Bus(buscfg, run_id, role="auditor") as bus:
            server = AuditorServer(bus, auditor, calls=calls)
            announce_security(bus, "auditor")
            where = (f"listen={','.join(bus.listen)}" if bus.listen else "") + \
                    (f" connect={','.join(bus.connect)}" if bus.connect else "")
            print(f"READY auditor run={run_id} {where.strip()} auditor={cfg.audit.auditor}", flush=True)
            why = shutdown.wait()
            print(json.dumps({"stopped": why, "decisions": server.decisions}), file=sys.stderr, flush=True)
    finally:
        try:
            auditor.close()
        except Exception:
            pass
    return 0
