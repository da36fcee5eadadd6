"""``tasai report DIR``: figures and a short markdown report of a run folder.

Writes into DIR: ``map.png`` (measurements over the true map - or, for a real instrument, the leader's
predicted map - coloured by phase), ``posterior.png`` (posterior evolution with phase bands) and
``report.md`` (the parameter table, run facts, the audit - every audited batch with its injected menu rows,
fallbacks and LLM calls per provider - and the run's warnings).  Needs matplotlib (``pip install tasai[plot]``)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

PHASE_COLOURS = {"seed": "black", "grid": "tab:blue", "discovery": "tab:cyan", "physics": "tab:red",
                 "audit": "tab:purple", "refinement": "tab:orange",
                 "mapping": "tab:green"}


def register(sub) -> None:
    p = sub.add_parser("report", help="write figures and a markdown report for a run folder")
    p.add_argument("folder")
    p.add_argument("--no-map", action="store_true", help="skip the intensity map (faster)")
    p.set_defaults(func=run)


def _load(folder: Path):
    from ..errors import UsageError
    from ..runlog import read_records
    if not (folder / "config.json").is_file():
        raise UsageError(f"{folder}: not a tasai run folder (no config.json)")
    recs = read_records(folder)
    meas = [r["data"] for r in recs if r["kind"] == "measurement"]
    batches = [r["data"]["data"] for r in recs if r["kind"] == "event" and r["data"]["type"] == "batch_planned"]
    summary = json.loads((folder / "summary.json").read_text()) if (folder / "summary.json").is_file() else None
    return json.loads((folder / "config.json").read_text()), meas, batches, summary, recs


def _fmt(x) -> str:
    return f"{x:.3g}" if isinstance(x, (int, float)) and not isinstance(x, bool) else str(x)


def audit_lines(recs: list[dict]) -> list[str]:
    """The report's audit section: one row per audited batch (mode, injected menu rows with their
    falsification value, fallbacks and why), LLM calls per provider, and the run's warnings."""
    audits = [r["data"] for r in recs if r["kind"] == "audit"]
    events = [r["data"] for r in recs if r["kind"] == "event"]
    calls = [e["data"] for e in events if e["type"] == "llm_call"]
    warns = [e["data"] for e in events if e["type"] == "warning"]
    out: list[str] = []
    if audits:
        d0 = audits[0]["decision"]
        n_fb = sum(bool(a["decision"].get("fallback")) for a in audits)
        n_inj = sum(len(a["decision"].get("inject_ids", [])) for a in audits)
        out += ["", "## Audit", "",
                f"- auditor: {d0.get('auditor')}; {len(audits)} audited batches, {n_inj} menu probes injected, "
                f"{n_fb} fallbacks", "",
                "| batch | leader vs | mode | injected (H, E, G) | fallback / reason |", "|---|---|---|---|---|"]
        for a in audits:
            d, m = a["decision"], a["menu"]
            items = {it["id"]: it for it in m.get("items", [])}
            inj = "; ".join(
                f"{i} ({items[i]['h']:.3g}, {items[i]['E']:.3g} meV, G {max(items[i]['G'].values() or [0]):.3g})"
                if i in items else i for i in d.get("inject_ids", [])) or "-"
            why = (f"**fallback**: {d.get('fallback_reason')}" if d.get("fallback") else (d.get("reason") or ""))
            who = f" ({d['provider']}/{d['model']})" if d.get("provider") else ""
            why = why.replace("|", "/")[:160]
            out.append(f"| {a['batch']} | {m.get('leader')} vs {', '.join(m.get('competitors', []))} | "
                       f"{d.get('mode')} | {inj} | {why}{who} |")
    if calls:
        by: dict[tuple[str, str], list[dict]] = {}
        for c in calls:
            by.setdefault((c.get("provider"), c.get("model")), []).append(c)
        out += ["", "| provider | model | calls | valid | median latency (s) | problems |", "|---|---|---|---|---|---|"]
        for (prov, model), cs in sorted(by.items(), key=lambda kv: str(kv[0])):
            lat = [c["latency_s"] for c in cs if c.get("latency_s") is not None]
            probs = sorted({str(c["problem"]).split(":", 1)[0] for c in cs if c.get("problem")})
            out.append(f"| {prov} | {model} | {len(cs)} | {sum(bool(c.get('valid')) for c in cs)} | "
                       f"{_fmt(float(np.median(lat))) if lat else '-'} | {', '.join(probs) or '-'} |")
    if warns:
        out += ["", "## Warnings", ""] + [f"- {w.get('event', 'warning')}: {w.get('detail', w)}" for w in warns]
    return out


def _truth_map(raw: dict, summary: dict | None):
    from ..config import validate_config
    from ..observation import truth_observation
    from ..plugins import default_registry
    from ..window import Cut
    cfg = validate_config(raw)
    reg = default_registry()
    cut = Cut.from_config(cfg.window)
    H = np.linspace(*cut.h_range, max(cfg.window.n_h, 2))
    E = np.linspace(*cut.e_range, max(cfg.window.n_e, 2))
    HH, EE = np.meshgrid(H, E, indexing="ij")
    hkl = cut.hkl(HH.ravel())
    from ..tas import model_from_config
    model = model_from_config(cfg.instrument, cfg.window)     # no driver: a truth-free run folder draws too
    ok = model.reachable(hkl, EE.ravel()).ok
    sig = np.nan_to_num(model.sigma_e(hkl, EE.ravel()), nan=0.0)
    if cfg.instrument.truth is not None:   # read only to draw it, and labelled as the hidden truth
        t = cfg.instrument.truth
        I = truth_observation(cfg, reg).intensity(dict(t.params), hkl, EE.ravel(), sig)
        label = "hidden truth of the simulated instrument"

    elif summary and summary.get("leader"):
        from ..inference import build_candidates
        cm = {c.name: c for c in build_candidates(cfg, reg)}[summary["leader"]]
        vals = dict(cm.fixed)                       # fixed parameters (e.g. S), then frozen, then fitted
        vals.update(summary.get("frozen") or {})
        vals.update({p: v["value"] for p, v in summary["models"][summary["leader"]]["params"].items()})
        I = cm.obs.intensity(vals, hkl, EE.ravel(), sig)
        label = f"leader {summary['leader']} (fit)"
    else:
        return None
    I = np.where(ok, I, np.nan).reshape(HH.shape)
    return H, E, I, label


def run(args) -> int:
    folder = Path(args.folder)
    raw, meas, batches, summary, recs = _load(folder)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        from ..errors import MissingDependencyError
        raise MissingDependencyError("report: matplotlib is needed for figures: pip install 'tasai[plot]'") from None
    from ..config import validate_config
    from ..window import Cut
    cut = Cut.from_config(validate_config(raw).window)
    Hm = cut.H_of(np.array([[m["h"], m["k"], m["l"]] for m in meas])) if meas else np.zeros(0)
    Em = np.array([m["E"] for m in meas])
    phases = [m["provenance"]["phase"] for m in meas]
    files = []
    fig, ax = plt.subplots(figsize=(7, 5))
    tm = None if args.no_map else _truth_map(raw, summary)
    if tm is not None:
        H, E, I, label = tm
        im = ax.pcolormesh(H, E, np.log10(np.maximum(I, 1e-3)).T, shading="auto", cmap="viridis")
        fig.colorbar(im, ax=ax, label=f"log10 I ({label})")
    for ph in dict.fromkeys(phases):
        sel = np.array([p == ph for p in phases])
        ax.scatter(Hm[sel], Em[sel], s=18, c=PHASE_COLOURS.get(ph, "grey"), edgecolors="white", linewidths=0.5, label=ph)
    ax.set_xlabel("H (r.l.u. along the cut)")
    ax.set_ylabel("E (meV)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "map.png", dpi=120)
    plt.close(fig)
    files.append("map.png")
    if batches:
        fig, ax = plt.subplots(figsize=(7, 4))
        n = [b["n_measurements"] for b in batches]
        names = sorted({k for b in batches for k in b.get("posterior", {})})
        for name in names:
            ax.plot(n, [b.get("posterior", {}).get(name, np.nan) for b in batches], marker="o", ms=3, label=name)
        if summary:
            for ph in summary.get("phases", []):
                ax.axvspan(ph["start"], ph["end"] or n[-1], alpha=0.12, color=PHASE_COLOURS.get(ph["phase"], "grey"))
                ax.text(ph["start"], 1.02, ph["phase"], fontsize=7, transform=ax.get_xaxis_transform())
        ax.set_xlabel("measurements")
        ax.set_ylabel("posterior")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(folder / "posterior.png", dpi=120)
        plt.close(fig)
        files.append("posterior.png")
    lines = [f"# Run report: {folder.name}", ""]
    if summary:
        t = summary["time"]
        lines += [f"- measurements: {summary['n_measurements']}", f"- leader: {summary['leader']} "
                  f"(decisive: {summary['decisive']}, evidence ratio {_fmt(summary['evidence_ratio'])})",
                  f"- time: science {t['science_s']:.0f} s, moves {t['move_s']:.0f} s, total {t['total_s']:.0f} s",
                  "- phases: " + ", ".join(f"{p['phase']} [{p['start']}, {p['end']})" for p in summary["phases"]), "",
                  "| model | posterior | AIC | parameters |", "|---|---|---|---|"]
        for name, m in sorted(summary["models"].items(), key=lambda kv: -kv[1]["posterior"]):
            pars = ", ".join(f"{p} = {v['value']:.5g} ± {v['stderr']:.2g}" for p, v in m["params"].items() if v.get("free"))
            lines.append(f"| {name} | {m['posterior']:.4g} | {m['aic']:.2f} | {pars} |")
    lines += audit_lines(recs)
    lines += ["", *[f"![{f}]({f})" for f in files], ""]
    (folder / "report.md").write_text("\n".join(lines))
    print(f"wrote {', '.join(files + ['report.md'])} in {folder}")
    return 0
