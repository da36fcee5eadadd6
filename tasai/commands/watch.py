"""``tasai watch --connect ENDPOINT --run-id ID [--config CONFIG] [--plain] [--follow] [--timeout S]``;
``tasai watch --web [--host H] [--port P] (--connect ENDPOINT --run-id ID [--config CONFIG] | --folder DIR)``.

With ``--web`` the view is a live page in the browser (:mod:`tasai.integrations.web`) instead of the terminal: from the
bus, or from a run folder (``--folder``, which also replays a finished run); it serves until Ctrl-C.

A live terminal view of a distributed run: which hosts are alive, the phase, the queue (the batch the
planner queued - its ``batch_queued`` event - minus the points measured since), the model posterior and evidence ratio, the latest measurements and events.
It subscribes to ``{prefix}/{run_id}/events`` and ``{prefix}/{run_id}/measurements`` and to the hosts'
liveliness tokens; it never sends anything to the instrument.  Every payload is schema-validated; an
invalid one is shown as such.  On a terminal the view is redrawn in place; with ``--plain`` (or when
stdout is not a terminal) one line per update is printed.  It ends at ``run_finished`` (unless
``--follow``), after ``--timeout`` seconds without updates, or on Ctrl-C.  With nothing listening at the
endpoint it gives up after ``--timeout`` seconds (default ``bus.timeout``) with one line and exit status 3.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from collections import deque
from typing import Any
from tasai.inference.weights import ratio_text_of


def register(sub) -> None:
    p = sub.add_parser("watch", help="live view of a distributed run (queue, posterior, latest measurements)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint of the instrument host (the hub), e.g. tcp/127.0.0.1:7447")
    p.add_argument("--run-id", help="run id to watch on the bus (the planner's default is {run.name}-s{seed})")
    p.add_argument("--folder", metavar="DIR", help="watch a run folder instead of the bus (replays a finished run; "
                                                   "needs --web)")
    p.add_argument("--config", help="experiment TOML whose [bus] table gives prefix, credentials and TLS")
    p.add_argument("--credentials", metavar="FILE", help="the credential file the instrument host printed "
                                                          "(default: found by endpoint on this machine)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    p.add_argument("--plain", action="store_true", help="one line per update (default when not a terminal)")
    p.add_argument("--follow", action="store_true", help="keep watching after run_finished")
    p.add_argument("--timeout", type=float, default=None, help="stop after this many seconds without updates")
    add_web_args(p, "serve a live page in the browser instead of the text view")
    p.set_defaults(func=run)


def add_web_args(p, help_web: str) -> None:
    g = p.add_argument_group("web view (pip install 'tasai[web]')")
    g.add_argument("--web", action="store_true", help=help_web)
    g.add_argument("--host", default="127.0.0.1",
                   help="address the page is served on (default 127.0.0.1; any other address requires the token "
                        "printed at start)")
    g.add_argument("--port", type=int, default=8765, help="port of the page (default 8765; 0 picks a free one)")
    g.add_argument("--require-token", action="store_true", help="require the token on loopback too")


def check_web_args(args) -> None:
    from tasai.errors import UsageError
    if not args.web:
        for flag, val, dflt in (("--host", args.host, "127.0.0.1"), ("--port", args.port, 8765),
                                ("--require-token", args.require_token, False)):
            if val != dflt:
                raise UsageError(f"{flag}: only used with --web")
        return
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port: {args.port} is not a port; use 0-65535 (0 picks a free one)")


def _fmt_num(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _fmt_point(q: Any) -> str:
    """A queued point: ``(h,k,l) E=.. phase [menu id]`` when it has h, k, l and E, else its key=value pairs."""
    if not isinstance(q, dict):
        return str(q)
    if all(isinstance(q.get(k), (int, float)) for k in ("h", "k", "l", "E")):
        extra = " ".join(str(q[k]) for k in ("phase", "menu_id") if q.get(k))
        return f"({q['h']:.3f},{q['k']:.3f},{q['l']:.3f}) r.l.u. E={q['E']:.2f} meV" + (f" {extra}" if extra else "")
    return ", ".join(f"{k}={_fmt_num(v)}" for k, v in q.items())


class WatchState:
    """What the view shows, updated item by item from a :class:`tasai.run.bus.Watcher`."""

    def __init__(self, run_id: str, n_meas: int = 8, n_events: int = 8):
        self.run_id = run_id
        self.alive: dict[str, bool] = {}
        self.phase: str | None = None
        self.batch: int | None = None
        self.n_measurements = 0
        self.budget: int | None = None
        self.mode: str | None = None
        self.posterior: dict[str, float] = {}
        self.leader: str | None = None
        self.ratio: float | None = None
        self.log10_ratio: float | None = None
        self.trust: dict[str, Any] | None = None
        self.queue: list[Any] = []
        self.measurements: deque = deque(maxlen=n_meas)
        self.events: deque = deque(maxlen=n_events)
        self.invalid = 0
        self.finished = False

    def update(self, kind: str, obj: Any) -> str:
        """Apply one item; return a one-line description of it."""
        if kind == "alive":
            comp, up = obj
            self.alive[comp] = up
            return f"{comp} {'alive' if up else 'LOST'}"
        if kind == "invalid":
            self.invalid += 1
            return f"invalid payload: {obj}"
        if kind == "measurement":
            m = obj
            self.measurements.append(m)
            for i, q in enumerate(self.queue):     # a queued point, once measured, leaves the queue
                if isinstance(q, dict) and all(isinstance(q.get(k), (int, float)) and abs(q[k] - v) < 1e-6
                                               for k, v in (("h", m.h), ("k", m.k), ("l", m.l), ("E", m.E))):
                    del self.queue[i]
                    break
            self.n_measurements = max(self.n_measurements, m.seq + 1)
            return (f"measured #{m.seq} (h, k, l)=({m.h:.3f}, {m.k:.3f}, {m.l:.3f}) r.l.u. E={m.E:.2f} meV  "
                    f"I={m.intensity:.4g}±{m.sigma:.2g} counts/s in {m.count_time:.4g} s  {m.provenance.phase}")
        ev = obj
        d = ev.data or {}
        self.events.append(ev)
        self.n_measurements = max(self.n_measurements, ev.seq)
        if ev.type == "run_started" or ev.type == "run_resumed":
            self.budget = d.get("budget", self.budget)
        if ev.type == "phase_changed" and d.get("phase"):
            self.phase = str(d["phase"])
        if "batch" in d and isinstance(d["batch"], int):
            self.batch = d["batch"]
        if d.get("mode"):
            self.mode = str(d["mode"])
        if isinstance(d.get("posterior"), dict) and d["posterior"]:
            self.posterior = {str(k): float(v) for k, v in d["posterior"].items() if isinstance(v, (int, float))}
        if d.get("leader"):
            self.leader = str(d["leader"])
        if isinstance(d.get("evidence_ratio"), (int, float)):
            self.ratio = float(d["evidence_ratio"])
            self.log10_ratio = d.get("log10_evidence_ratio") if isinstance(d.get("log10_evidence_ratio"),
                                                                           (int, float)) else None
        if isinstance(d.get("trust"), dict):
            self.trust = d["trust"]
        for key in ("queue", "planned"):
            if isinstance(d.get(key), list):
                self.queue = list(d[key])
        if ev.type == "run_finished":
            self.finished = True
        brief = ", ".join(f"{k}={_fmt_num(v)}" for k, v in d.items() if not isinstance(v, (dict, list)))[:160]
        post = d.get("posterior")
        if isinstance(post, dict) and post:
            top = sorted(((str(k), v) for k, v in post.items() if isinstance(v, (int, float))), key=lambda kv: -kv[1])
            brief = (brief + "; " if brief else "") + "posterior " + " ".join(f"{k}={v:.3g}" for k, v in top[:4])
        if isinstance(d.get("injected"), list) and d["injected"]:
            brief += f"; injected {len(d['injected'])}"
        if ev.type == "batch_queued" and isinstance(d.get("planned"), list):
            brief += f"; queued {len(d['planned'])}: " + "; ".join(_fmt_point(q) for q in d["planned"][:8])
        return f"event {ev.type} at seq {ev.seq} t={ev.t:.0f} s (beam clock)" + (f": {brief}" if brief else "")

    def render(self) -> str:
        up = "  ".join(f"{c}:{'up' if a else 'DOWN'}" for c, a in sorted(self.alive.items())) or "(no hosts seen)"
        lines = [f"tasai watch  run {self.run_id}   {up}",
                 f"phase {self.phase or '?'}   batch {self.batch if self.batch is not None else '?'}   "
                 f"measurements {self.n_measurements}" + (f"/{self.budget}" if self.budget else "") +
                 (f"   mode {self.mode}" if self.mode else "")]
        if self.posterior:
            top = sorted(self.posterior.items(), key=lambda kv: -kv[1])
            lines.append("posterior  " + "  ".join(f"P({k})={v:.3g}" for k, v in top) +
                         (f"   leader {self.leader}" if self.leader else "") +
                         (f"   {ratio_text_of(self.ratio, self.log10_ratio)}" if self.ratio is not None else ""))
        if self.trust:
            from tasai.commands.run import trust_lines
            lines.extend(trust_lines({"trust": self.trust}))
        if self.queue:
            lines.append(f"queue ({len(self.queue)}): " + "; ".join(_fmt_point(q) for q in self.queue[:8]))
        lines.append("latest measurements:")
        for m in reversed(self.measurements):
            lines.append(f"  #{m.seq:<4} (h,k,l)=({m.h:.3f},{m.k:.3f},{m.l:.3f}) r.l.u.  E={m.E:6.2f} meV  "
                         f"I={m.intensity:9.4g} ± {m.sigma:.2g} counts/s  {m.provenance.phase}")
        lines.append("events:")
        for e in reversed(self.events):
            lines.append(f"  {e.type:<14} seq {e.seq:<4} t={e.t:.0f} s")
        if self.invalid:
            lines.append(f"({self.invalid} invalid payloads ignored)")
        return "\n".join(lines)


def run(args) -> int:
    from tasai.run.bus import Bus, Watcher
    from tasai.config import BusConfig, load_config
    from tasai.errors import UsageError
    check_web_args(args)
    if args.folder is not None:
        if not args.web:
            raise UsageError("--folder: the run-folder view is the web page; add --web")
        if args.connect or args.run_id:
            raise UsageError("--folder: watch either a run folder or the bus (--connect/--run-id), not both")
        folder = Path(args.folder)
        if not (folder / "config.json").is_file():
            raise UsageError(f"--folder: {folder} is not a tasai run folder (no config.json)")
        from tasai.integrations.web import announce, folder_server, serve_forever
        srv = folder_server(folder, host=args.host, port=args.port, require_token=args.require_token)
        srv.start()
        announce(srv)
        serve_forever(srv)
        return 0
    cfg = None
    if args.config:
        cfg, _ = load_config(args.config, list(args.set))
        bus_cfg = cfg.bus
    else:
        bus_cfg = BusConfig()
    if args.connect:
        bus_cfg = bus_cfg.model_copy(update={"connect": list(args.connect)})
    if args.credentials:
        bus_cfg = bus_cfg.model_copy(update={"credentials": args.credentials})
    if not bus_cfg.connect:
        raise UsageError("--connect: give the endpoint of the instrument host, e.g. --connect tcp/127.0.0.1:7447"
                         + (" (or --folder DIR for a run folder)" if args.web else ""))
    if not args.run_id:
        raise UsageError("--run-id: give the run id to watch on the bus (the planner's default is {run.name}-s{seed})")
    if args.web:
        from tasai.integrations.web import announce, bus_server, serve_forever
        srv = bus_server(bus_cfg, args.run_id, host=args.host, port=args.port, require_token=args.require_token,
                         cfg=cfg)
        srv.start()
        print(f"WATCHING run={args.run_id} connect={','.join(bus_cfg.connect)}", flush=True)
        announce(srv)
        serve_forever(srv)
        return 0
    plain = args.plain or not sys.stdout.isatty()
    state = WatchState(args.run_id)
    if args.timeout is not None and args.timeout <= 0:
        raise UsageError(f"--timeout: {args.timeout:g} s; give a positive number of seconds")
    # --timeout also bounds the wait for the connection (default: bus.timeout)
    with Bus(bus_cfg, args.run_id, listen=[], connect_timeout=args.timeout, role="watcher") as bus:
        w = Watcher(bus)
        print(f"WATCHING run={args.run_id} connect={','.join(bus.connect)}", flush=True)
        last = time.monotonic()
        drawn = 0.0
        try:
            while True:
                item = w.get(0.2)
                now = time.monotonic()
                if item is not None:
                    last = now
                    line = state.update(*item)
                    if plain:
                        print(line, flush=True)
                if not plain and (item is None or now - drawn > 0.2):
                    sys.stdout.write("\x1b[H\x1b[2J" + state.render() + "\n")
                    sys.stdout.flush()
                    drawn = now
                if state.finished and not args.follow:
                    break
                if args.timeout is not None and now - last > args.timeout:
                    print(f"no update for {args.timeout:g} s; stopping", file=sys.stderr)
                    break
        except KeyboardInterrupt:
            pass
    if not plain:
        print(state.render())
    return 0
