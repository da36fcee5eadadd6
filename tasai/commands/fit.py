"""``tasai fit CONFIG --data FILE... [--norm CHANNEL[:VALUE]] [--out DIR] [--set key=value ...]``: the
inference engine alone on data measured elsewhere; ``tasai fit CONFIG --dispersion FILE``: the candidate
models fitted to a table of measured mode energies (h, k, l, E, sigma_E[, mode, intensity];
:mod:`tasai.data.dispersion`, :mod:`tasai.inference.dispersion`), written as ``summary.json``,
``dispersion.json`` and the figure ``dispersion.png`` (the models' bands through the points).

The intensity fit works on facility scan files (SPICE, ILL, NICOS, NIST ICE/ICP; several files or a whole
experiment folder, normalised together), an NXtas file such as a run's ``run.nxs``, or a CSV/TSV table
(formats in :mod:`tasai.data.datafile` and :mod:`tasai.data.readers`, the fitting sequence in
:mod:`tasai.data.fit`).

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
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--data", metavar="FILE", nargs="+",
                   help="data files or folders: SPICE, ILL, NICOS, NIST ICE/ICP, NXtas (.nxs), CSV/TSV")
    g.add_argument("--dispersion", metavar="FILE", help="CSV/TSV table of mode energies: h, k, l, E, sigma_E "
                                                        "[, mode, intensity]")
    p.add_argument("--norm", metavar="CHANNEL[:VALUE]",
                   help="normalise facility files to this channel and reference (default: the preset they name)")
    p.add_argument("--min-weight", type=float, default=1e-3, metavar="F",
                   help="--dispersion: modes with less than F x the largest weight at a Q are not assigned")
    p.add_argument("--out", help="fit folder (default: ./tasai-fits/NAME-TIMESTAMP)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    p.add_argument("--no-report", action="store_true", help="skip the figures")
    p.add_argument("--bin", type=float, metavar="FRACTION",
                   help="combine the points of each (H, E) cell FRACTION x the instrument resolution wide (e.g. "
                        "0.25) before fitting: counts and exposures add; for data at facility scale (10^6 "
                        "points); the summary says what was binned")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from tasai.config import load_config
    from tasai.data.bigdata import BIG, count_rows
    if args.bin is not None and not 0 < args.bin <= 1:
        from tasai.errors import UsageError
        raise UsageError(f"--bin: {args.bin:g}: give a fraction of the resolution width in (0, 1], e.g. 0.25")
    if getattr(args, "dispersion", None):
        if args.bin is not None:
            from tasai.errors import UsageError
            raise UsageError("--bin: bins --data points; a --dispersion table of mode energies is fitted as it is")
        return _run_points(args)
    files = list(args.data) if isinstance(args.data, (list, tuple)) else [args.data]
    data = Path(files[0])
    one_table = len(files) == 1 and data.is_file() and not getattr(args, "norm", None)
    rows = count_rows(data) if one_table else 0
    if args.bin is not None and not one_table:
        from tasai.errors import UsageError
        raise UsageError("--bin: bins one table or NXtas file given to --data (no --norm); give the file alone")
    if one_table and (args.bin is not None or rows > BIG):
        from tasai.commands.run import progress_printer
        from tasai.data.bigdata import read_table_columns
        cfg, raw = load_config(args.config, list(args.set))     # a bad config fails before the file is read
        if cfg.window is None:
            if args.bin is not None:
                from tasai.errors import UsageError
                raise UsageError("--bin: binning works along a [window] cut; this config has a [domain]")
            return _run_points(args)
        progress = progress_printer(args.quiet)
        try:
            with open(data, "rb") as f:
                is_hdf5 = f.read(8) == b"\x89HDF\r\n\x1a\n"
            t0 = time.perf_counter()
            if not is_hdf5:
                progress(f"reading {data} ({rows} lines) as columns ...")
            cols = None if is_hdf5 else read_table_columns(data, 60.0)
            if cols is not None or args.bin is not None:
                return _run_columns(args, cols, cfg, raw, progress, t0)
        finally:
            progress.close()
    return _run_points(args)


def _run_columns(args, cols, cfg, raw, progress, t0) -> int:
    """``tasai fit`` at facility scale: columns all the way (see :mod:`tasai.data.bigdata`), progress per step."""
    from tasai.data.bigdata import Columns, bin_columns, fit_columns, records
    from tasai.data.runlog import RunLog
    from tasai.messages import Measurement, RunEvent
    from tasai.commands.run import print_summary
    import numpy as np
    if cols is None:          # a file only the per-row reader reads (NXtas, comments, a phase column): columns of it
        from tasai.data.datafile import load_data
        ps = load_data(list(args.data) if isinstance(args.data, (list, tuple)) else [args.data],
                       count_time=cfg.run.count_time, run_id=f"fit-{cfg.run.name}")
        pts = ps.points
        ex = np.array([np.nan if p.get("exposure", 0.0) is None else
                       (p["exposure"] if "exposure" in p else p["counts"] / p["intensity"] if p["intensity"] else
                        p["count_time"]) for p in pts], float)
        cols = Columns(*(np.array([p[k] for p in pts], float) for k in ("h", "k", "l", "E", "counts")), ex,
                       *(np.array([p[k] for p in pts], float) for k in ("count_time", "intensity", "sigma")),
                       source=ps.source, format=ps.format, notes=list(ps.notes))
    progress(f"{cols.source}: {len(cols)} points ({cols.format}) read in {time.perf_counter() - t0:.1f} s"
             + "".join(f"; {n}" for n in cols.notes))
    n_points = len(cols)
    if args.bin is not None:
        t1 = time.perf_counter()
        cols = bin_columns(cfg, cols, args.bin)
        progress(f"binned: {cols.binning['what']} in {time.perf_counter() - t1:.1f} s")
    run_id = f"fit-{cfg.run.name}"
    first = next(records(cols, run_id, 0, 1))
    Measurement.model_validate(first)             # the records' schema, before anything is written
    out = Path(args.out) if args.out else Path("tasai-fits") / f"{cfg.run.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    log = RunLog.create(out, raw, None)
    try:
        t1 = time.perf_counter()
        chunk = 50_000
        for a in range(0, len(cols), chunk):
            log.append_many("measurement", records(cols, run_id, a, min(a + chunk, len(cols))))
            if len(cols) > chunk:
                progress(f"log: {min(a + chunk, len(cols))}/{len(cols)} "
                         f"{'cells' if cols.binning else 'points'} written")
        progress(f"log.jsonl: {len(cols)} {'cells' if cols.binning else 'points'} in {time.perf_counter() - t1:.1f} s")

        def on_batch(entry):
            ev = RunEvent(type="batch_planned", seq=entry["n_measurements"], t=0.0,
                          data={**entry, "mode": "fit", "injected": []})
            log.append("event", ev.model_dump(mode="json"))
        summary = fit_columns(cfg, cols, progress=progress, on_batch=on_batch,
                              data_info={"file": str(Path(cols.source).resolve()), "format": cols.format,
                                         "n_points": n_points})
        summary["wall_s"] = round(time.perf_counter() - t0, 1)
        log.write_summary(summary)
    finally:
        log.close()
    print_summary(summary, out, label="fit folder")
    if summary.get("binning"):
        print(f"binned: {summary['binning']['what']}")
    if not args.no_report:
        _report(out)
    return 0


def _report(out) -> None:
    import sys as _sys
    from argparse import Namespace
    from tasai.errors import MissingDependencyError
    from tasai.commands import report
    try:
        report.run(Namespace(folder=str(out), no_map=False))
    except MissingDependencyError as exc:
        print(f"tasai: figures skipped: {exc}", file=_sys.stderr)


def _run_points(args) -> int:
    from tasai.config import load_config
    from tasai.data.datafile import config_overrides, load_data, measurement_record
    from tasai.data.fit import fit_points
    from tasai.messages import RunEvent
    from tasai.data.runlog import RunLog
    from tasai.commands.run import print_summary, progress_printer
    text = Path(args.config).read_text() if Path(args.config).is_file() else None
    cfg, raw = load_config(args.config, list(args.set))
    if args.dispersion:
        return run_dispersion(args, cfg, raw)
    ps = load_data(args.data, count_time=cfg.run.count_time, run_id=f"fit-{cfg.run.name}", norm=args.norm)
    progress = progress_printer(args.quiet)
    progress(f"{ps.source}: {len(ps)} points ({ps.format})" + "".join(f"; {n}" for n in ps.notes))
    for note in config_overrides(ps, cfg):
        progress(note)
    # every point must be a valid measurement record before anything is written
    records = [measurement_record(p, i, ps.source) for i, p in enumerate(ps.points)]
    # ... and lie on the config's candidate set (never projected onto a cut): refused before a folder exists
    from tasai.data.domain import experiment_domain, require_on_domain
    require_on_domain(experiment_domain(cfg), [[p["h"], p["k"], p["l"]] for p in ps.points],
                      [p["E"] for p in ps.points], ps.source)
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
                             data_info={"file": str(Path(ps.files[0]).resolve()) if len(ps.files) == 1 else
                                        ps.source, "files": [str(Path(f).resolve()) for f in ps.files],
                                        "format": ps.format, "n_points": len(ps), "unit": ps.unit,
                                        "normalisation": ps.norm.as_dict() if ps.norm is not None else None})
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


def run_dispersion(args, cfg, raw) -> int:
    import json
    import math

    from tasai.commands.run import progress_printer
    from tasai.data.dispersion import fit_dispersion, load_dispersion
    from tasai.errors import UsageError
    if not (0.0 <= args.min_weight < 1.0):
        raise UsageError(f"--min-weight: {args.min_weight} must be in [0, 1)")
    table = load_dispersion(args.dispersion)
    progress = progress_printer(args.quiet)
    progress(f"{table.source}: {len(table)} mode energies" + "".join(f"; {n}" for n in table.notes[:3]))
    summary, state, fitter = fit_dispersion(cfg, table, progress=progress, min_weight=args.min_weight)
    out = Path(args.out) if args.out else Path("tasai-fits") / f"{cfg.run.name}-dispersion-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out: cannot create {out}: {exc.strerror}") from None
    for name, obj in (("config.json", raw), ("dispersion.json", table.to_dict()), ("summary.json", summary)):
        tmp = out / (name + ".tmp")
        tmp.write_text(json.dumps(obj, indent=1, default=float))
        tmp.replace(out / name)
    print(f"fit folder: {out}")
    ratio = summary["evidence_ratio"]
    ratio = f"{ratio:.3g}" if isinstance(ratio, (int, float)) else ratio
    print(f"mode energies: {len(table)} at {summary['n_q']} Q   leader: {summary['leader']}   "
          f"decisive: {summary['decisive']}   evidence ratio (leader/runner-up): {ratio}")
    for name, m in sorted(summary["models"].items(), key=lambda kv: -kv[1]["posterior"]):
        pars = "  ".join(f"{p}={v['value']:.4g}±{v['stderr']:.2g}" for p, v in m["params"].items() if v.get("free"))
        dof = m["n"] - len(m["free"])
        print(f"  {name:<8} P={m['posterior']:.4g}  AIC={m['aic']:.2f}  chi2={m['chi2']:.4g} ({dof} dof)  {pars}")
    if not args.no_report:
        from tasai.errors import MissingDependencyError
        try:
            dispersion_figure(out / "dispersion.png", table, state, fitter)
            print(f"figure: {out / 'dispersion.png'}")
        except MissingDependencyError as exc:
            print(f"tasai: figure skipped: {exc}", file=sys.stderr)
    return 0


def _path_coordinate(hkl):
    """Distinct Q in table order, a path coordinate (cumulative |dQ| in r.l.u.) for each, their index by Q,
    and for each step whether it is a jump between separate cuts (longer than 3x the median step): the
    path leaves a gap there instead of drawing bands through unmeasured Q."""
    import numpy as np
    seen, order = {}, []
    for q in np.round(hkl, 6):
        t = tuple(q)
        if t not in seen:
            seen[t] = len(order)
            order.append(q)
    qs = np.array(order)
    if len(qs) < 2:
        return qs, np.zeros(1), seen, np.zeros(0, bool)
    d = np.linalg.norm(np.diff(qs, axis=0), axis=1)
    med = float(np.median(d[d > 0])) if np.any(d > 0) else 1.0
    jump = d > 3 * med
    x = np.r_[0.0, np.cumsum(np.where(jump, 2 * med, d))]
    return qs, x, seen, jump


def dispersion_figure(path, table, state, fitter, n_dense: int = 12) -> None:
    """The models' bands along the table's Q points (in table order, straight segments between them, a gap
    between separate cuts) with the measured energies and their error bars; the leader bold, the other
    candidates thin."""
    import numpy as np
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        from tasai.errors import MissingDependencyError
        raise MissingDependencyError("figures need matplotlib (pip install matplotlib)") from None
    qs, x, index, jump = _path_coordinate(table.hkl)
    dense, xd = [], []
    for a in range(len(qs)):
        if a + 1 < len(qs) and not jump[a]:
            t = np.linspace(0, 1, n_dense, endpoint=False)
            dense.append(qs[a] + t[:, None] * (qs[a + 1] - qs[a]))
            xd.append(x[a] + t * (x[a + 1] - x[a]))
        else:
            dense.append(np.vstack([qs[a], qs[a]]))
            xd.append(np.array([x[a], np.nan]))        # NaN: the line breaks here
    dense, xd = np.vstack(dense), np.concatenate(xd)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    order = state.ranking()
    colours = ["C0", "C1", "C2", "C3", "C4", "C5"]
    for r, name in enumerate(order):
        m = state.model(name)
        p = state.params(name)
        md = m.obs.model.modes(p, dense)
        e, w = np.asarray(md.energies), np.asarray(md.weights)
        vis = w >= fitter.min_weight * np.maximum(w.max(1, keepdims=True), 1e-300)
        for j in range(e.shape[1]):
            ej = np.where(vis[:, j], e[:, j], np.nan)
            ax.plot(xd, ej, "-", color=colours[r % len(colours)], lw=2.0 if r == 0 else 0.8,
                    alpha=1.0 if r == 0 else 0.6, label=f"{name} (P={state.posterior[name]:.3g})" if j == 0 else None)
    xp = np.array([x[index[tuple(q)]] for q in np.round(table.hkl, 6)])
    size = np.where(np.isfinite(table.intensity), 20 + 60 * table.intensity / np.nanmax(np.r_[table.intensity, 1e-300]), 25)
    ax.errorbar(xp, table.E, yerr=table.sigma, fmt="none", ecolor="k", lw=1, zorder=3)
    ax.scatter(xp, table.E, s=size, c="k", zorder=4, label="measured")
    starts = np.r_[0, np.flatnonzero(jump) + 1, len(qs) - 1]
    ticks = np.unique(np.r_[starts, np.flatnonzero(jump)])
    if len(ticks) < 3:
        ticks = np.linspace(0, len(qs) - 1, min(len(qs), 6)).round().astype(int)
    for a in np.flatnonzero(jump):
        ax.axvline(0.5 * (x[a] + x[a + 1]), color="0.8", lw=0.8)
    ax.set_xticks(x[ticks], [f"({q[0]:.3g},{q[1]:.3g},{q[2]:.3g})" for q in qs[ticks]], fontsize=7, rotation=20)
    ax.set_xlabel("Q (r.l.u.), along the table's points")
    ax.set_ylabel("E (meV)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    ax.set_title(f"{Path(table.source).name}: {len(table)} energies, bands of the fitted models", fontsize=9)
    fig.tight_layout()
    tmp = Path(str(path) + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)
