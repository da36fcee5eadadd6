"""``tasai run [CONFIG] [--out DIR] [--seed N] [--set dotted.key=value ...] [--connect ENDPOINT]``.

With no CONFIG it runs the built-in pilot (the AFM J1-J2-D system on the simulated TAS, one process)."""
from __future__ import annotations

import json
import time
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("run", help="run an experiment (no CONFIG: the built-in pilot)")
    p.add_argument("config", nargs="?", help="experiment TOML (default: the built-in pilot)")
    p.add_argument("--out", help="run folder (default: ./tasai-runs/NAME-sSEED-TIMESTAMP)")
    p.add_argument("--seed", type=int, help="override run.seed")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config value by dotted key, e.g. --set run.budget=60")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint of a remote instrument/auditor host (sets bus.mode=zenoh)")
    p.add_argument("--seed-data", metavar="FILE",
                   help="start from points measured elsewhere (NXtas file or CSV/TSV table; phase seed, "
                        "provenance imported, never re-measured; they count toward run.budget)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    from tasai.commands.watch import add_web_args
    add_web_args(p, "serve a live page of this run in the browser (it stays up after the run until Ctrl-C)")
    p.set_defaults(func=run)


def progress_printer(quiet: bool):
    """The progress sink: a bar on a terminal, one line per batch otherwise, nothing under --quiet
    (:mod:`tasai.run.progress`).  Call ``.close()`` when the run ends."""
    from tasai.run.progress import make_progress
    return make_progress(quiet)


def print_summary(summary: dict, folder, label: str = "run folder") -> None:
    from tasai.run.progress import fmt_duration
    from tasai.physics.units import param_unit, with_unit
    print(f"{label}: {folder}")
    ratio = summary["evidence_ratio"]
    ratio = f"{ratio:.3g}" if isinstance(ratio, (int, float)) else ratio
    print(f"measurements: {summary['n_measurements']}   leader: {summary['leader']}   "
          f"decisive: {summary['decisive']}   evidence ratio (leader/runner-up posterior): {ratio}")
    if summary.get("stop_reason"):
        print(f"stopped: {summary['stop_reason']}" + (f" - {summary['stop_detail']}" if summary.get("stop_detail") else ""))
    t = summary["time"]
    print(f"beam time: counting {t['science_s']:.0f} s, moves {t['move_s']:.0f} s, total {t['total_s']:.0f} s"
          f" ({fmt_duration(t['total_s'])})")
    for name, m in sorted(summary["models"].items(), key=lambda kv: -kv[1]["posterior"]):
        pars = "  ".join(with_unit(f"{p}={v['value']:.4g}±{v['stderr']:.2g}", param_unit(p))
                         for p, v in m["params"].items() if v.get("free"))
        print(f"  {name:<6} P={m['posterior']:.4g}  AIC={m['aic']:.2f}  {pars}")


def run(args) -> int:
    from tasai.config import load_config, read_toml
    from tasai.run.controller import run_experiment
    overrides = list(args.set)
    if args.seed is not None:
        overrides.append(f"run.seed={args.seed}")
    if args.connect:
        overrides.append("bus.mode=\"zenoh\"")
        overrides.append("bus.connect=" + json.dumps(args.connect))
    text = Path(args.config).read_text() if args.config and Path(args.config).is_file() else None
    cfg, raw = load_config(args.config, overrides)
    seed = None
    if getattr(args, "seed_data", None):
        from tasai.data.datafile import load_points
        seed = load_points(args.seed_data, count_time=cfg.run.count_time)
    out = Path(args.out) if args.out else Path("tasai-runs") / f"{cfg.run.name}-s{cfg.run.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    srv = None
    from tasai.commands.watch import check_web_args
    check_web_args(args)
    if args.web:
        from tasai.integrations.web import announce, folder_server
        srv = folder_server(out, host=args.host, port=args.port, require_token=args.require_token, cfg=cfg)
        srv.start()
        announce(srv)
    progress = progress_printer(args.quiet or getattr(args, "quiet", False))
    try:
        res = run_experiment(cfg, out=out, raw=raw, config_text=text, progress=progress, seed_data=seed)
    except BaseException:
        if srv is not None:
            srv.stop()
        raise
    finally:
        progress.close()
    if srv is None:
        print_summary(res.summary, res.folder)
        return 0
    from tasai.integrations.web import serve_forever
    try:            # the run is complete and logged: Ctrl-C from here on just closes the page
        print_summary(res.summary, res.folder)
        print(f"web: the run has finished; the page stays at {srv.url} until Ctrl-C", flush=True)
        serve_forever(srv)
    except KeyboardInterrupt:
        srv.stop()
    return 0
