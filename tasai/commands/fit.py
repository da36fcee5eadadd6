"""``tasai fit CONFIG --data FILE [--out DIR] [--set key=value ...]``: the inference engine alone on data
measured elsewhere (an NXtas file such as a run's ``run.nxs``, or a CSV/TSV table; formats in
:mod:`tasai.data.datafile`, the fitting sequence in :mod:`tasai.data.fit`).

Prints the summary a run prints (posterior per candidate, parameters +- stderr, AIC) and writes a fit folder
``DIR`` (default ``./tasai-fits/NAME-TIMESTAMP``) like a run folder: ``config.json``, ``log.jsonl`` (the
imported points as measurement records and the fit's batch events), ``summary.json`` and, with matplotlib,
the report figures (``map.png``, ``posterior.png``, ``report.md``; ``tasai report DIR`` redraws them)."""
from __future__ import annotations

import sys
import time
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("fit", help="fit the candidate models of CONFIG to data measured elsewhere (--data FILE)")
    p.add_argument("config", help="experiment TOML with the candidate [[models]]")
    p.add_argument("--data", required=True, metavar="FILE", help="NXtas (.nxs) file or CSV/TSV table")
    p.add_argument("--out", help="fit folder (default: ./tasai-fits/NAME-TIMESTAMP)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    p.add_argument("--no-report", action="store_true", help="skip the figures")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from tasai.config import load_config
    from tasai.data.datafile import load_points, measurement_record
    from tasai.data.fit import fit_points
    from tasai.messages import RunEvent
    from tasai.data.runlog import RunLog
    from tasai.commands.run import print_summary, progress_printer
    text = Path(args.config).read_text() if Path(args.config).is_file() else None
    cfg, raw = load_config(args.config, list(args.set))
    ps = load_points(args.data, count_time=cfg.run.count_time, run_id=f"fit-{cfg.run.name}")
    progress = progress_printer(args.quiet)
    progress(f"{ps.source}: {len(ps)} points ({ps.format})" + "".join(f"; {n}" for n in ps.notes))
    # every point must be a valid measurement record before anything is written
    records = [measurement_record(p, i, ps.source) for i, p in enumerate(ps.points)]
    out = Path(args.out) if args.out else Path("tasai-fits") / f"{cfg.run.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    log = RunLog.create(out, raw, text)
    try:
        for r in records:
            log.append("measurement", r)

        def on_batch(entry):
            ev = RunEvent(type="batch_planned", seq=entry["n_measurements"], t=0.0,
                          data={**entry, "mode": "fit", "injected": []})
            log.append("event", ev.model_dump(mode="json"))
        summary = fit_points(cfg, ps.points, progress=progress, on_batch=on_batch,
                             data_info={"file": str(Path(args.data).resolve()), "format": ps.format,
                                        "n_points": len(ps)})
        log.write_summary(summary)
    finally:
        log.close()
    print_summary(summary, out, label="fit folder")
    if summary.get("frozen"):
        print("frozen after the data's discovery part: " + ", ".join(f"{k}={v:.4g}" for k, v in summary["frozen"].items()))
    if not args.no_report:
        from argparse import Namespace

        from tasai.errors import MissingDependencyError
        from tasai.commands import report
        try:
            report.run(Namespace(folder=str(out), no_map=False))
        except MissingDependencyError as exc:
            print(f"tasai: figures skipped: {exc}", file=sys.stderr)
    return 0
