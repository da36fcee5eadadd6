"""``tasai run [CONFIG] [--out DIR] [--seed N] [--set dotted.key=value ...] [--connect ENDPOINT]``.

With no CONFIG it runs the built-in pilot (the AFM J1-J2-D system on the simulated TAS, one process)."""
from __future__ import annotations

import json
import sys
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
    p.add_argument("--credentials", metavar="FILE",
                   help="the credential file the instrument host printed (default: found by endpoint)")
    p.add_argument("--seed-data", metavar="FILE", nargs="+",
                   help="start from points measured elsewhere: files or folders of any format tasai reads (SPICE, "
                        "ILL, NICOS, NIST ICE/ICP, NXtas, CSV/TSV; `tasai data` shows what is read); phase seed, "
                        "provenance imported, never re-measured; they count toward run.budget; or from a "
                        "dispersion table (h, k, l, E, sigma_E): fitted first, its parameters and model weights "
                        "become the candidates' priors")
    p.add_argument("--norm", metavar="CHANNEL[:VALUE]",
                   help="normalisation of --seed-data facility files (default: the run's counts per count time)")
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
    ratio = summary.get("evidence_text") or _ratio_text(summary.get("evidence_ratio"))
    print(f"measurements: {summary['n_measurements']}   leader: {summary['leader']}   "
          f"decisive: {summary['decisive']}   evidence ratio (leader/runner-up posterior): {ratio}")
    if summary.get("stop_reason"):
        print(f"stopped: {summary['stop_reason']}" + (f" - {summary['stop_detail']}" if summary.get("stop_detail") else ""))
    t = summary["time"]
    print(f"beam time: counting {t['science_s']:.0f} s, moves {t['move_s']:.0f} s, total {t['total_s']:.0f} s"
          f" ({fmt_duration(t['total_s'])})")
    unit = (summary.get("data") or {}).get("unit")       # measured data: the unit of its normalisation
    if unit:
        print(f"intensities in {unit}")
    for name, m in sorted(summary["models"].items(), key=lambda kv: -kv[1]["posterior"]):
        pars = "  ".join(with_unit(f"{p}={v['value']:.4g}±{v['stderr']:.2g}", param_unit(p, intensity=unit))
                         for p, v in m["params"].items() if v.get("free"))
        print(f"  {name:<6} P={m['posterior']:.4g}  AIC={m['aic']:.2f}  {pars}")
    for line in trust_lines(summary):
        print(line)


def _ratio_text(r) -> str:
    """An evidence ratio (a float) as text: log10 with the cap (summaries written before evidence_text)."""
    from tasai.inference.weights import ratio_text_of
    return ratio_text_of(r)


def trust_lines(summary: dict) -> list[str]:
    """The fit-trust lines of a summary (``summary["trust"]``, :func:`tasai.data.fit.trust`): the leader's
    deviance (or chi2) per degree of freedom with its expected range, and every warning."""
    t = summary.get("trust") or {}
    q = t.get("quality") or {}
    out = []
    if q:
        word = {"deviance": "deviance", "chi2": "chi2", "mixed": "deviance + chi2"}.get(q.get("statistic"), "chi2")
        nan = float("nan")
        lo, hi = (nan if v is None else v for v in q.get("range", [nan, nan]))
        how = (f"Poisson on {q.get('n_counts', 0)} points with counts" if q.get("n_counts") == q.get("n") else
               f"Poisson on {q.get('n_counts', 0)}, Gaussian on {q.get('n', 0) - q.get('n_counts', 0)} points")
        per = q.get("per_dof")
        out.append(f"fit of {t.get('leader')}: {word}/dof {nan if per is None else per:.3g} (expected "
                   f"{lo:.3g}-{hi:.3g}, {q.get('verdict')}); likelihood: {how}; {q.get('n_outliers', 0)} points "
                   f"with |residual| > 3")
    for w in t.get("warnings", []):
        out.append(f"  warning: {w}")
    return out


def check_refused(summary: dict, folder) -> None:
    """A run the instrument refused wholesale (``stop_reason`` ``refused``: every point of a batch refused, so
    nothing more was requested) ends in exit status 1 with the refusals' reasons, after its summary."""
    if summary.get("stop_reason") == "refused":
        from tasai.errors import TasaiError
        raise TasaiError(f"{summary.get('stop_detail')}; nothing more was requested - the run folder {folder} "
                         f"holds the {summary.get('n_measurements', 0)} measurements made before")


def run(args) -> int:
    from tasai.config import load_config, read_toml
    from tasai.run.controller import run_experiment
    overrides = list(args.set)
    if args.seed is not None:
        overrides.append(f"run.seed={args.seed}")
    if args.connect:
        overrides.append("bus.mode=\"zenoh\"")
        overrides.append("bus.connect=" + json.dumps(args.connect))
    if getattr(args, "credentials", None):
        overrides.append("bus.credentials=" + json.dumps(args.credentials))
    text = Path(args.config).read_text() if args.config and Path(args.config).is_file() else None
    cfg, raw = load_config(args.config, overrides)
    seed = None
    seed_dispersion = None
    if getattr(args, "seed_data", None):
        from tasai.data.dispersion import looks_like_dispersion
        seed_paths = [args.seed_data] if isinstance(args.seed_data, str) else list(args.seed_data)
        if len(seed_paths) == 1 and Path(seed_paths[0]).is_file() and looks_like_dispersion(seed_paths[0]):
            from tasai.data.dispersion import fit_dispersion, load_dispersion, prior_overrides
            table = load_dispersion(seed_paths[0])
            note = progress_printer(args.quiet)
            note(f"{table.source}: a dispersion table of {len(table)} mode energies: fitting the candidates to it "
                 f"for their priors")
            seed_dispersion, _, _ = fit_dispersion(cfg, table)
            note.close()
            cfg, raw = load_config(args.config, overrides + prior_overrides(cfg, seed_dispersion))
            seed_dispersion["table"] = table.to_dict()
        else:
            from tasai.data.datafile import config_overrides, load_data
            from tasai.data.readers import run_normalisation
            # facility files go on the run's own scale (counts per count time, per counts_per_unit) unless
            # --norm says otherwise, so the seed points and the run's new ones compare
            seed = load_data(seed_paths, count_time=cfg.run.count_time,
                             norm=getattr(args, "norm", None) or run_normalisation(cfg.instrument.noise.counts_per_unit))
            if not (args.quiet or getattr(args, "quiet", False)):
                notes = seed.notes + config_overrides(seed, cfg)
                print(f"seed data: {seed.source}: {len(seed)} points ({seed.format})" + "".join(f"; {n}" for n in notes),
                      file=sys.stderr)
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
    if seed_dispersion is not None:
        (Path(res.folder) / "seed_dispersion.json").write_text(json.dumps(seed_dispersion, indent=1, default=float))
    if srv is None:
        print_summary(res.summary, res.folder)
        check_refused(res.summary, res.folder)
        return 0
    from tasai.integrations.web import serve_forever
    try:            # the run is complete and logged: Ctrl-C from here on just closes the page
        print_summary(res.summary, res.folder)
        print(f"web: the run has finished; the page stays at {srv.url} until Ctrl-C", flush=True)
        serve_forever(srv)
    except KeyboardInterrupt:
        srv.stop()
    return 0
