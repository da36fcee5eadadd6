"""``tasai report DIR``: figures and a short markdown report of a run folder.

Writes into DIR:

* ``map.png`` - the measured intensities on the (H, E) cut (colour = log10 counts/s, marker = phase,
  repeated points ringed with their count) with the leader's fitted dispersion over them; beside it the
  leader's fitted intensity map and - for a simulated run - the hidden truth's map (``--no-map`` skips
  these two maps);
* ``residuals.png`` - data against the leader's fit: measured vs fitted intensity, and the normalised
  residual (I - fit)/sigma against measurement number (repeats of one point joined);
* ``posterior.png`` - each model's posterior on a log-odds axis, log10(P / (1 - P)), against the number of
  measurements, over non-overlapping phase bands, with the audit (falsification) probes marked;
* ``params.png`` - the final leader's free parameters with their standard errors as fitted at every batch
  boundary, against the measurement count;
* ``report.md`` - the parameter table, run facts, the audit (every audited batch with its injected menu
  rows, fallbacks and LLM calls per provider), the run's warnings as sentences, and the figures.

The fitted curves come from the run's own models and the parameters in ``summary.json`` and the log; only
the "hidden truth" panel reads the simulated instrument's ``[truth]``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

PHASE_STYLE = {  # colour, marker
    "seed": ("black", "P"), "grid": ("tab:blue", "o"), "discovery": ("tab:cyan", "s"),
    "physics": ("tab:red", "^"), "audit": ("tab:purple", "D"), "refinement": ("tab:orange", "v"),
    "mapping": ("tab:green", "X"),
}
BAND_COLOURS = {"seed": "#dddddd", "grid": "#d6e6f5", "discovery": "#d5f2f5", "handoff": "#eeeeee",
                "physics": "#f8dcdc", "refinement": "#fbe6cf", "mapping": "#dcf0dc"}


def register(sub) -> None:
    p = sub.add_parser("report", help="write figures and a markdown report for a run folder")
    p.add_argument("folder")
    p.add_argument("--no-map", action="store_true", help="skip the fitted and truth intensity maps (faster)")
    p.set_defaults(func=run)


def _load(folder: Path):
    from tasai.errors import UsageError
    from tasai.data.runlog import read_records
    if not (folder / "config.json").is_file():
        raise UsageError(f"{folder}: not a tasai run folder (no config.json)")
    recs = read_records(folder)
    meas = [r["data"] for r in recs if r["kind"] == "measurement"]
    batches = [r["data"]["data"] for r in recs if r["kind"] == "event" and r["data"]["type"] == "batch_planned"]
    summary = json.loads((folder / "summary.json").read_text()) if (folder / "summary.json").is_file() else None
    return json.loads((folder / "config.json").read_text()), meas, batches, summary, recs


def _fmt(x) -> str:
    return f"{x:.3g}" if isinstance(x, (int, float)) and not isinstance(x, bool) else str(x)


# ---------------------------------------------------------------------------------------------- warnings


def warning_sentence(w: dict) -> str:
    """One warning event's data as a sentence a person reads (the raw keys only for kinds we do not know)."""
    kind = w.get("event", "warning")
    if kind == "nested_repair":
        return (f"The fit of {w.get('model')} came out worse than that of {w.get('from')}, which is nested in "
                f"it, and was restarted from {w.get('from')}'s optimum (chi2 {_fmt(w.get('chi2_before'))} -> "
                f"{_fmt(w.get('chi2_after'))}).")
    if kind == "freeze":
        vals = ", ".join(f"{k} = {_fmt(v)}" + (" counts/s" if k == "background" else "")
                         for k, v in (w.get("values") or {}).items())
        return f"At the handoff {vals} was fixed for models {', '.join(w.get('models') or [])}."
    detail = w.get("detail")
    if detail:
        s = str(detail).strip()
        return s[0].upper() + s[1:] + ("" if s.endswith(".") else ".")
    rest = ", ".join(f"{k} {_fmt(v)}" for k, v in w.items() if k != "event")
    return f"{str(kind).replace('_', ' ').capitalize()}" + (f": {rest}." if rest else ".")


def _group_warnings(warns: list[dict]) -> list[str]:
    """Sentences, a repeated one said once with its count."""
    out: dict[str, int] = {}
    for w in warns:
        key = warning_sentence(w) if w.get("event") != "nested_repair" else \
            (f"The fit of {w.get('model')} came out worse than that of {w.get('from')}, which is nested in it, "
             f"and was restarted from {w.get('from')}'s optimum")
        out[key] = out.get(key, 0) + 1
    return [k + ("" if k.endswith(".") else ".") + (f" ({n} times)" if n > 1 else "") for k, n in out.items()]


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
        out += ["", "## Warnings", ""] + [f"- {s}" for s in _group_warnings(warns)]
    return out


# ---------------------------------------------------------------------------------------------- models


class _Run:
    """What the figures need from a run folder: the cut, the instrument model, the measured points and the
    final leader's fitted observation model."""

    def __init__(self, raw: dict, meas: list[dict], summary: dict | None):
        from tasai.config import validate_config
        from tasai.inference import build_candidates
        from tasai.plugins import default_registry
        from tasai.physics.tas import model_from_config
        from tasai.data.domain import experiment_domain, locate
        from tasai.physics.window import PathDomain
        self.cfg = validate_config(raw)
        self.reg = default_registry()
        self.cut = experiment_domain(self.cfg)
        self.model = model_from_config(self.cfg.instrument, self.cfg.window)
        self.meas = meas
        self.hkl = np.array([[m["h"], m["k"], m["l"]] for m in meas], float).reshape(-1, 3)
        self.E = np.array([m["E"] for m in meas], float)
        if not meas:
            self.H = np.zeros(0)
        elif isinstance(self.cut, PathDomain):
            self.H = locate(self.cut, self.hkl, self.E)
        else:
            self.H = self.cut.H_of(self.hkl)
        self.I = np.array([m["intensity"] for m in meas], float)
        self.sig = np.array([m["sigma"] for m in meas], float)
        self.phase = [m["provenance"]["phase"] for m in meas]
        self.probe = np.array([bool(m["provenance"].get("is_falsification_probe")) or m["provenance"]["phase"] == "audit"
                               for m in meas], bool)
        self.summary = summary
        # a fit of measured data (tasai fit): never a simulated truth, whatever the config's [instrument.truth]
        self.measured = bool(summary and summary.get("data"))
        self.leader = summary.get("leader") if summary else None
        self.cm = None
        self.values: dict[str, float] = {}
        if self.leader and self.leader in summary.get("models", {}):
            cms = {c.name: c for c in build_candidates(self.cfg, self.reg)}
            if self.leader in cms:
                self.cm = cms[self.leader]
                self.values = {**self.cm.fixed, **(summary.get("frozen") or {}),
                               **{p: v["value"] for p, v in summary["models"][self.leader]["params"].items()}}

    def count_data(self):
        """The likelihood's view of the points (counts and exposure where known, :mod:`tasai.inference.likelihood`)."""
        from tasai.inference.engine import count_data
        from tasai.inference.likelihood import record_counts
        from tasai.planning.policy import Dataset
        ce = np.array([record_counts(m) for m in self.meas], float).reshape(-1, 2)
        d = Dataset(self.H, self.hkl, self.E, self.I, self.sig, np.array([m["count_time"] for m in self.meas], float),
                    list(self.phase), np.zeros(len(self.E), bool), ce[:, 0], ce[:, 1])
        ic = self.cfg.inference
        s = ic.systematic if ic.systematic is not None else self.cfg.instrument.noise.systematic
        return count_data(d, s, ic.likelihood)

    def sigma_e(self, hkl, E):
        return np.nan_to_num(self.model.sigma_e(hkl, E), nan=0.0)

    def fitted(self, hkl, E) -> np.ndarray:
        return self.cm.obs.intensity(self.values, hkl, E, self.sigma_e(hkl, E))

    def dispersion(self, n: int = 241):
        """H (n,), the leader's mode energies (n, M) with NaN where a mode has no weight or leaves the window."""
        H = np.linspace(*self.cut.h_range, n)
        hkl = self.cut.hkl(H)
        full = self.cm.obs.full_params(self.values)
        modes = self.cm.obs.model.modes({k: full[k] for k in self.cm.obs.model.param_names}, hkl)
        En, W = np.array(modes.energies, float), np.array(modes.weights, float)
        wmax = np.nanmax(W) if W.size else 0.0
        e0, e1 = self.cut.e_range
        pad = 0.05 * (e1 - e0)
        keep = (W > 1e-3 * wmax) & (En >= e0 - pad) & (En <= e1 + pad)
        return H, np.where(keep, En, np.nan)

    def grid(self, n_h: int = 121, n_e: int = 100):
        H = np.linspace(*self.cut.h_range, n_h)
        E = np.linspace(*self.cut.e_range, n_e)
        HH, EE = np.meshgrid(H, E, indexing="ij")
        hkl = self.cut.hkl(HH.ravel())
        ok = self.model.reachable_mask(hkl, EE.ravel())
        return H, E, HH, EE, hkl, ok

    def truth_map(self, n_h: int = 121, n_e: int = 100):
        """The simulated instrument's hidden truth on the cut (None for a real instrument or measured data)."""
        if self.cfg.instrument.truth is None or self.measured:
            return None
        from tasai.physics.observation import truth_observation
        H, E, HH, EE, hkl, ok = self.grid(n_h, n_e)
        t = self.cfg.instrument.truth
        I = truth_observation(self.cfg, self.reg).intensity(dict(t.params), hkl, EE.ravel(), self.sigma_e(hkl, EE.ravel()))
        return H, E, np.where(ok, I, np.nan).reshape(HH.shape)

    def fit_map(self, n_h: int = 121, n_e: int = 100):
        H, E, HH, EE, hkl, ok = self.grid(n_h, n_e)
        I = self.fitted(hkl, EE.ravel())
        return H, E, np.where(ok, I, np.nan).reshape(HH.shape)

    def repeats(self) -> list[np.ndarray]:
        """Index groups of measurements at the same (H, E) (to 1e-6), only groups of two or more."""
        if not len(self.E):
            return []
        key = np.round(np.c_[self.H, self.E], 6)
        _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        return [np.flatnonzero(inv == g) for g in np.flatnonzero(cnt > 1)]


# ---------------------------------------------------------------------------------------------- figures


def _phase_legend(fig, phases: list[str], extra=None, y: float = 0.0, colour: bool = True, ncol: int = 8):
    """Phases (marker, and colour unless the colour means something else) in one row below the axes."""
    from matplotlib.lines import Line2D
    handles = [Line2D([], [], ls="", marker=PHASE_STYLE.get(p, ("grey", "o"))[1],
                      color=PHASE_STYLE.get(p, ("grey", "o"))[0] if colour else "white",
                      mec="black", mew=0.6, ms=7, label=p) for p in phases]
    handles += list(extra or [])
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), ncol), frameon=False, fontsize=9,
               bbox_to_anchor=(0.5, y))


def _scatter_by_phase(ax, run: _Run, x, y, **kw):
    for ph in dict.fromkeys(run.phase):
        sel = np.array([p == ph for p in run.phase])
        col, mk = PHASE_STYLE.get(ph, ("grey", "o"))
        ax.scatter(x[sel], y[sel], marker=mk, **{"color": col, **kw})


def _log_norm(values):
    from matplotlib.colors import Normalize
    v = np.log10(np.maximum(np.asarray(values, float)[np.isfinite(values)], 1e-3))
    if not v.size:
        return Normalize(-1, 1)
    lo, hi = np.percentile(v, 1), np.percentile(v, 99.5)
    return Normalize(lo, hi if hi > lo else lo + 1)


def plot_scan(run: _Run, path: Path, plt) -> None:
    """A fixed-Q cut (zero H range): the energy scan, measured with error bars, the leader's fitted line and,
    for a simulation, the hidden truth's; the leader's mode energies as vertical lines."""
    from matplotlib.lines import Line2D
    fig, ax = plt.subplots(figsize=(9, 5))
    e0, e1 = run.cut.e_range
    Eg = np.linspace(e0, e1, 400)
    hkl = np.repeat(run.cut.hkl([run.cut.h_range[0]]), len(Eg), axis=0)
    extra = []
    if run.cm is not None:
        ax.plot(Eg, run.fitted(hkl, Eg), color="black", lw=1.5, zorder=2)
        extra.append(Line2D([], [], color="black", lw=1.5, label=f"leader {run.leader}: fit"))
        _, Ed = run.dispersion(n=2)
        for e in np.unique(np.round(Ed[0][np.isfinite(Ed[0])], 6)):
            ax.axvline(e, color="black", lw=0.8, ls=":", zorder=1)
        if np.isfinite(Ed[0]).any():
            extra.append(Line2D([], [], color="black", lw=0.8, ls=":", label="fitted mode energies"))
    if run.cfg.instrument.truth is not None and not run.measured:
        from tasai.physics.observation import truth_observation
        t = run.cfg.instrument.truth
        It = truth_observation(run.cfg, run.reg).intensity(dict(t.params), hkl, Eg, run.sigma_e(hkl, Eg))
        ax.plot(Eg, It, color="tab:green", lw=1.2, ls="--", zorder=2)
        extra.append(Line2D([], [], color="tab:green", lw=1.2, ls="--", label="hidden truth (simulation only)"))
    for ph in dict.fromkeys(run.phase):
        sel = np.array([p == ph for p in run.phase])
        col, mk = PHASE_STYLE.get(ph, ("grey", "o"))
        ax.errorbar(run.E[sel], run.I[sel], yerr=run.sig[sel], fmt=mk, color=col, mec="black", mew=0.4, ms=6,
                    elinewidth=0.8, zorder=3)
    for g in run.repeats():
        ax.annotate(f"×{len(g)}", (run.E[g[0]], run.I[g].max()), xytext=(5, 6), textcoords="offset points",
                    fontsize=8, color="magenta")
    if run.repeats():
        extra.append(Line2D([], [], ls="", marker="$×n$", ms=12, color="magenta", label="repeats of one point"))
    ax.set_yscale("log")
    ax.set_xlim(e0, e1)
    ax.set_xlabel("energy transfer E (meV)")
    ax.set_ylabel("intensity (counts/s)")
    q = tuple(round(float(x), 4) for x in run.cut.hkl([run.cut.h_range[0]])[0])
    ax.set_title(f"{run.cfg.run.name}: energy scan at Q = {q} r.l.u. ({len(run.E)} measurements)", fontsize=11)
    _phase_legend(fig, list(dict.fromkeys(run.phase)), extra, y=0.0, ncol=4)
    fig.subplots_adjust(left=0.1, right=0.97, top=0.92, bottom=0.24)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_map(run: _Run, path: Path, with_maps: bool, plt) -> None:
    from matplotlib.lines import Line2D
    h0, h1 = run.cut.h_range
    if h1 - h0 <= 1e-12:
        return plot_scan(run, path, plt)
    panels = [("measured", None)]
    if with_maps and run.cm is not None:
        panels.append(("fit", run.fit_map()))
    if with_maps:
        tm = run.truth_map()
        if tm is not None:
            panels.append(("truth", tm))
    norm = _log_norm(run.I)
    ratios = [1.5] + [1.0] * (len(panels) - 1)          # the measured panel is the one to read
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * sum(ratios) + 1.0, 5.6), squeeze=False,
                             sharex=True, sharey=True, gridspec_kw={"width_ratios": ratios})
    axes = axes[0]
    disp = run.dispersion() if run.cm is not None else None
    e0, e1 = run.cut.e_range
    if run.cfg.window is not None:
        d = run.cut.direction if getattr(run.cut, "direction", None) is not None else run.cfg.window.direction
        xlabel = f"H (r.l.u.), Q = {tuple(run.cfg.window.origin)} + H·{tuple(float(x) for x in d)}"
    else:
        xlabel = f"path coordinate (1/Å) through the domain's {len(run.cut.parts)} parts"
    im = None
    for ax, (kind, data) in zip(axes, panels):
        if kind == "measured":
            ax.set_facecolor("#f4f4f4")
            for ph in dict.fromkeys(run.phase):
                sel = np.array([p == ph for p in run.phase])
                mk = PHASE_STYLE.get(ph, ("grey", "o"))[1]
                im = ax.scatter(run.H[sel], run.E[sel], c=np.log10(np.maximum(run.I[sel], 1e-3)), cmap="viridis",
                                norm=norm, marker=mk, s=46, edgecolors="black", linewidths=0.5, zorder=3)
            h0, h1 = run.cut.h_range
            ax.set_xlim(h0 - 0.02 * (h1 - h0), h1 + 0.02 * (h1 - h0))
            ax.set_ylim(e0 - 0.02 * (e1 - e0), e1 + 0.02 * (e1 - e0))
            placed: list[np.ndarray] = []      # label positions in pixels: no two count labels on top of each other
            for g in run.repeats():
                ax.scatter(run.H[g[0]], run.E[g[0]], s=190, facecolors="none", edgecolors="magenta", linewidths=1.4,
                           zorder=4)
                at = ax.transData.transform((run.H[g[0]], run.E[g[0]]))
                for off in ((8, 6), (-24, 6), (8, -14), (-24, -14), (8, 18), (-24, 18), (8, -26), (-24, -26)):
                    pos = at + np.array(off) * fig.dpi / 72.0
                    if all(np.abs(pos - q).max() > 14 * fig.dpi / 72.0 for q in placed):
                        break
                placed.append(pos)
                ax.annotate(f"×{len(g)}", (run.H[g[0]], run.E[g[0]]), xytext=off, textcoords="offset points",
                            fontsize=8, color="magenta", zorder=5, fontweight="bold")
            n_pos = len(np.unique(np.round(np.c_[run.H, run.E], 6), axis=0)) if len(run.E) else 0
            ax.set_title(f"Measured intensity ({len(run.E)} measurements at {n_pos} positions)", fontsize=11)
        else:
            H, E, I = data
            im = ax.pcolormesh(H, E, np.log10(np.maximum(I, 1e-3)).T, shading="auto", cmap="viridis", norm=norm)
            ax.scatter(run.H, run.E, s=6, c="white", edgecolors="black", linewidths=0.3, zorder=3)
            ax.set_title(f"Leader {run.leader}: fitted intensity" if kind == "fit"
                         else "Hidden truth (simulated instrument only)", fontsize=11)
        if disp is not None and kind != "truth":
            Hd, Ed = disp
            for j in range(Ed.shape[1]):
                ax.plot(Hd, Ed[:, j], color="white", lw=3.0, alpha=0.9, zorder=2)
                ax.plot(Hd, Ed[:, j], color="black", lw=1.2, ls="--", zorder=2)
        ax.set_xlabel(xlabel, fontsize=9)
        h0, h1 = run.cut.h_range
        ax.set_xlim(h0 - 0.02 * (h1 - h0), h1 + 0.02 * (h1 - h0))
        ax.set_ylim(e0 - 0.02 * (e1 - e0), e1 + 0.02 * (e1 - e0))
    axes[0].set_ylabel("energy transfer E (meV)")
    right = 0.9 if len(panels) > 1 else 0.84
    fig.subplots_adjust(left=0.06 if len(panels) > 1 else 0.12, right=right, top=0.88, bottom=0.2, wspace=0.08)
    cax = fig.add_axes([right + 0.012, 0.2, 0.013, 0.68])
    fig.colorbar(im, cax=cax, label="log10 intensity (counts/s)")
    extra = []
    if disp is not None:
        extra.append(Line2D([], [], color="black", ls="--", lw=1.2, label=f"leader {run.leader}: fitted dispersion"))
    if run.repeats():
        extra.append(Line2D([], [], ls="", marker="o", ms=11, mfc="none", mec="magenta", label="repeated point (×count)"))
    _phase_legend(fig, list(dict.fromkeys(run.phase)), extra, y=0.0, colour=False)
    title = f"{run.cfg.run.name}: measurements on the cut (colour: intensity, marker: phase)"
    if run.leader:
        title += f", leader {run.leader}"
    fig.suptitle(title, fontsize=12)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_residuals(run: _Run, path: Path, plt) -> None:
    from matplotlib.lines import Line2D
    fit = run.fitted(run.hkl, run.E)
    cd = run.count_data()
    # signed deviance residuals where the points carry counts (the statistic the fit minimised), else (I - fit)/σ
    z = cd.residuals(fit)
    n = np.arange(1, len(run.E) + 1)
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(12, 4.8))
    lo = max(min(np.nanmin(run.I[run.I > 0]) if np.any(run.I > 0) else 1e-2, np.nanmin(fit)) * 0.7, 1e-3)
    hi = max(np.nanmax(run.I), np.nanmax(fit)) * 1.4
    a0.plot([lo, hi], [lo, hi], color="grey", lw=1, zorder=1)
    for ph in dict.fromkeys(run.phase):
        sel = np.array([p == ph for p in run.phase])
        col, mk = PHASE_STYLE.get(ph, ("grey", "o"))
        a0.errorbar(fit[sel], run.I[sel], yerr=run.sig[sel], fmt=mk, color=col, mec="black", mew=0.4, ms=5,
                    elinewidth=0.8, capsize=0, zorder=3)
    a0.set_xscale("log")
    a0.set_yscale("log")
    a0.set_xlim(lo, hi)
    a0.set_ylim(lo, hi)
    a0.set_xlabel(f"fitted intensity, leader {run.leader} (counts/s)")
    a0.set_ylabel("measured intensity (counts/s)")
    a0.set_title("Measured against fitted (grey: equal)", fontsize=11)
    a1.axhspan(-2, 2, color="#eeeeee", zorder=0)
    a1.axhline(0, color="grey", lw=1, zorder=1)
    for g in run.repeats():
        a1.plot(n[g], z[g], color="magenta", lw=0.7, alpha=0.45, zorder=2)
    _scatter_by_phase(a1, run, n, z, s=26, edgecolors="black", linewidths=0.4, zorder=3)
    lim = max(4.0, min(np.nanmax(np.abs(z)) * 1.1, 50.0)) if len(z) else 4.0
    clipped = np.abs(z) > lim
    if clipped.any():
        a1.scatter(n[clipped], np.clip(z[clipped], -lim * 0.97, lim * 0.97), marker="x", color="black", s=30, zorder=4)
    a1.set_ylim(-lim, lim)
    a1.set_xlim(0, len(n) + 1)
    a1.set_xlabel("measurement number")
    word = {"poisson": "deviance", "gaussian": "χ²", "mixed": "deviance + χ²"}[cd.kind]
    a1.set_ylabel("signed deviance residual" if cd.kind != "gaussian" else "normalised residual (I - fit) / σ")
    chi2 = float(np.sum(z ** 2))
    npar = sum(1 for v in (run.summary or {}).get("models", {}).get(run.leader, {}).get("params", {}).values()
               if v.get("free"))
    dof = max(len(z) - npar, 1)
    q = ((run.summary or {}).get("models", {}).get(run.leader, {}) or {}).get("quality") or {}
    rng = f", expected {q['range'][0]:.2f}-{q['range'][1]:.2f}" if q.get("range") else ""
    a1.set_title(f"Residuals: {word}/dof = {chi2:.1f}/{dof} = {chi2 / dof:.2f}{rng} (band ±2)", fontsize=10)
    extra = [Line2D([], [], color="magenta", lw=0.7, alpha=0.6, label="repeats of one point (joined)")] \
        if run.repeats() else []
    if clipped.any():
        extra.append(Line2D([], [], ls="", marker="x", color="black", label=f"beyond ±{lim:.0f} (clipped)"))
    _phase_legend(fig, list(dict.fromkeys(run.phase)), extra, y=0.0)
    fig.suptitle(f"{run.cfg.run.name}: data against the fit of the leader {run.leader}", fontsize=12)
    fig.subplots_adjust(left=0.07, right=0.98, top=0.86, bottom=0.19, wspace=0.25)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _bands(summary: dict | None, phases: list[str]) -> list[tuple[str, int, int]]:
    """Non-overlapping (phase, start, end) bands in measurement counts; the audit probes are marked
    separately, so 'audit' never makes a band of its own."""
    raw: list[tuple[str, int, int]] = []
    n = len(phases)
    if summary and summary.get("phases"):
        for ph in summary["phases"]:
            raw.append((ph["phase"], int(ph["start"]), int(ph["end"] if ph["end"] is not None else n)))
    else:
        i = 0
        while i < n:
            j = i
            while j < n and phases[j] == phases[i]:
                j += 1
            raw.append((phases[i], i, j))
            i = j
    out: list[tuple[str, int, int]] = []
    last = 0
    for ph, a, b in sorted(raw, key=lambda t: t[1]):
        if ph == "audit":
            continue
        a = max(a, last)
        if b <= a:
            continue
        if out and out[-1][0] == ph:       # the same phase on both sides of audit probes: one band
            out[-1] = (ph, out[-1][1], b)
        else:
            out.append((ph, a, b))
        last = b
    return out


def plot_posterior(run: _Run, batches: list[dict], path: Path, plt, decisive_ratio: float) -> None:
    from matplotlib.lines import Line2D
    n = np.array([b["n_measurements"] for b in batches], float)
    names = sorted({k for b in batches for k in b.get("posterior", {})})
    fig, ax = plt.subplots(figsize=(10.5, 5))
    lo_clip, hi_clip = -12.0, 12.0
    n_max = max(float(n.max()) if len(n) else 1.0, float(len(run.phase)), 1.0)
    for ph, a, b in _bands(run.summary, run.phase):
        ax.axvspan(a, b, color=BAND_COLOURS.get(ph, "#eeeeee"), zorder=0, lw=0)
        wide = (b - a) >= 0.08 * n_max
        ax.text((a + b) / 2, 0.985, ph, ha="center", va="top", fontsize=8, transform=ax.get_xaxis_transform(),
                rotation=0 if wide else 90, color="#333333")
    styles = ["-", "--", "-.", ":"]
    markers = ["o", "s", "^", "D", "v", "P", "X", "*"]
    handles = []
    for k, name in enumerate(names):
        odds = []
        for b in batches:
            lo = (b.get("log10_odds") or {}).get(name)
            if lo is None:
                p = (b.get("posterior") or {}).get(name)
                lo = None if p is None else math.log10(max(p, 1e-300) / max(1 - p, 1e-300))
            odds.append(np.nan if lo is None else lo)
        odds = np.array(odds, float)
        col, ls, mk = f"C{k}", styles[k % len(styles)], markers[k % len(markers)]
        ax.plot(n, np.clip(odds, lo_clip, hi_clip), ls=ls, marker=mk, color=col, ms=4, lw=1.6, zorder=3 + k * 0.01,
                mfc="white" if k % 2 else col)
        fin = odds[-1] if len(odds) else np.nan
        lab = f"{name}: {fin:+.3g} at the end" if np.isfinite(fin) else name
        handles.append(Line2D([], [], ls=ls, marker=mk, color=col, ms=4, lw=1.6, mfc="white" if k % 2 else col,
                              label=lab))
    thr = math.log10(decisive_ratio)
    ax.axhline(thr, color="black", lw=0.8, ls=":", zorder=2)
    ax.text(0.005, thr + 0.1, f" odds {decisive_ratio:g}:1 (the decisive ratio)", transform=ax.get_yaxis_transform(),
            va="bottom", fontsize=8)
    ax.axhline(0, color="grey", lw=0.6, zorder=1)
    probes = np.flatnonzero(run.probe) + 1
    if len(probes):
        ax.plot(probes, np.full(len(probes), lo_clip - 0.5), ls="", marker="|", ms=14, mew=2, color="tab:purple",
                zorder=4)
        handles.append(Line2D([], [], ls="", marker="|", ms=12, mew=2, color="tab:purple",
                              label=f"audit probe measured ({len(probes)})"))
    for y in (lo_clip, hi_clip):
        ax.axhline(y, color="grey", lw=0.6, ls="--", zorder=1)
    ax.set_ylim(lo_clip - 1.0, hi_clip + 1.5)
    ax.set_xlim(0, n_max + 0.5)
    ax.set_xlabel("measurements")
    ax.set_ylabel("log10 posterior odds, P / (1 - P)")
    ax.set_title(f"{run.cfg.run.name}: posterior of each model (values beyond the dashed lines at ±{hi_clip:g} "
                 "drawn on them)", fontsize=11)
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False, fontsize=9,
              title="model: final log10 odds", title_fontsize=9)
    fig.subplots_adjust(left=0.08, right=0.74, top=0.91, bottom=0.11)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_params(run: _Run, batches: list[dict], path: Path, plt) -> bool:
    """The final leader's free parameters against the measurement count; False when the log has no fits."""
    from tasai.physics.units import param_unit
    lead = run.leader
    rows = [(b["n_measurements"], b["fits"][lead]["params"]) for b in batches
            if isinstance(b.get("fits"), dict) and lead in b["fits"]]
    if not rows or run.summary is None:
        return False
    final = run.summary["models"][lead]["params"]
    order = list(run.cm.obs.param_names) if run.cm is not None else []
    names = sorted((p for p, v in final.items() if v.get("free")),
                   key=lambda p: order.index(p) if p in order else len(order))
    if not names:
        return False
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 1.9 * len(names) + 1.0), sharex=True, squeeze=False)
    for ax, p in zip(axes[:, 0], names):
        n = np.array([r[0] for r in rows if p in r[1]], float)
        v = np.array([np.nan if r[1][p][0] is None else r[1][p][0] for r in rows if p in r[1]], float)
        e = np.array([np.nan if r[1][p][1] is None else r[1][p][1] for r in rows if p in r[1]], float)
        fv, fe = final[p]["value"], final[p]["stderr"]
        ax.axhspan(fv - fe, fv + fe, color="#dddddd", zorder=0, lw=0)
        ax.axhline(fv, color="grey", lw=0.8, zorder=1)
        # keep the late, precise points readable: the y range follows the second half of the run, earlier
        # values outside it are drawn as arrows at the edge
        half = v[len(v) // 2:]
        he = np.nan_to_num(e[len(e) // 2:], nan=0.0)
        lo, hi = np.nanmin(v), np.nanmax(v)
        if np.isfinite(half).any():
            lo, hi = np.nanmin(half - he), np.nanmax(half + he)
            span = max(hi - lo, 1e-12)
            lo, hi = lo - 0.6 * span, hi + 0.6 * span
        ok = np.isfinite(e)
        inside = (v >= lo) & (v <= hi)
        ax.errorbar(n[ok & inside], v[ok & inside], yerr=e[ok & inside], fmt="o", color="tab:blue", ms=4, capsize=2,
                    elinewidth=1, zorder=3)
        if (~ok & inside).any():
            ax.plot(n[~ok & inside], v[~ok & inside], "o", mfc="none", color="tab:blue", ms=4, zorder=3)
        pad = 0.04 * (hi - lo)
        above, below = v > hi, v < lo
        ax.plot(n[above], np.full(above.sum(), hi - pad), "^", mfc="white", color="tab:blue", ms=6, zorder=3)
        ax.plot(n[below], np.full(below.sum(), lo + pad), "v", mfc="white", color="tab:blue", ms=6, zorder=3)
        if np.isfinite(lo) and np.isfinite(hi) and hi > lo:
            ax.set_ylim(lo, hi)
        unit = param_unit(p)
        ax.set_ylabel(f"{p}" + (f" ({unit})" if unit else ""))
        ax.set_title(f"{p} = {fv:.5g} ± {fe:.2g}" + (f" {unit}" if unit else "") + " at the end", fontsize=9,
                     loc="right")
    axes[-1, 0].set_xlabel("measurements (fit at each batch boundary)")
    fig.suptitle(f"{run.cfg.run.name}: parameters of {lead} with standard errors\n(grey: final ±1σ; open "
                 "triangles: earlier values off this scale; open circles: no standard error)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


# ---------------------------------------------------------------------------------------------- command


def run(args) -> int:
    folder = Path(args.folder)
    raw, meas, batches, summary, recs = _load(folder)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        from tasai.errors import MissingDependencyError
        raise MissingDependencyError("report: matplotlib is needed for figures: pip install matplotlib "
                                     "(part of tasai's base install)") from None
    rn = _Run(raw, meas, summary)
    files: list[tuple[str, str]] = []
    if meas:
        plot_map(rn, folder / "map.png", not args.no_map, plt)
        files.append(("map.png", "Measured intensities on the cut with the leader's fitted dispersion"
                      + ("" if args.no_map else "; the leader's fitted map and, for a simulation, the hidden truth")))
        if rn.cm is not None:
            plot_residuals(rn, folder / "residuals.png", plt)
            files.append(("residuals.png", "Data against the leader's fit"))
    if batches:
        plot_posterior(rn, batches, folder / "posterior.png", plt, rn.cfg.stop.decisive_ratio)
        files.append(("posterior.png", "Posterior of each model on a log-odds axis, phases and audit probes"))
        if rn.leader and plot_params(rn, batches, folder / "params.png", plt):
            files.append(("params.png", f"Parameters of {rn.leader} against the number of measurements"))
    from tasai.physics.units import param_unit, with_unit
    lines = [f"# Run report: {folder.name}", ""]
    if summary:
        t = summary["time"]
        from tasai.commands.run import _ratio_text, trust_lines
        ev = summary.get("evidence_text") or _ratio_text(summary.get("evidence_ratio"))
        lines += [f"- measurements: {summary['n_measurements']}", f"- leader: {summary['leader']} "
                  f"(decisive: {summary['decisive']}, evidence {ev})",
                  f"- beam time: counting {t['science_s']:.0f} s, moves {t['move_s']:.0f} s, total {t['total_s']:.0f} s",
                  "- phases: " + ", ".join(f"{p['phase']} [{p['start']}, {p['end']})" for p in summary["phases"]), "",
                  "| model | posterior | AIC | parameters |", "|---|---|---|---|"]
        unit = (summary.get("data") or {}).get("unit")      # measured data: the unit of its normalisation
        if unit:
            lines.insert(-3, f"- intensities in {unit} (the data's normalisation)")
        for name, m in sorted(summary["models"].items(), key=lambda kv: -kv[1]["posterior"]):
            pars = ", ".join(with_unit(f"{p} = {v['value']:.5g} ± {v['stderr']:.2g}", param_unit(p, intensity=unit))
                             for p, v in m["params"].items() if v.get("free"))
            lines.append(f"| {name} | {m['posterior']:.4g} | {m['aic']:.2f} | {pars} |")
        tl = trust_lines(summary)
        if tl or rn.measured and rn.cfg.instrument.truth is not None:
            lines += ["", "## How far to believe the fit", ""]
            lines += [f"- {x.strip()}" for x in tl]
            if rn.measured and rn.cfg.instrument.truth is not None:
                lines.append("- measured data: the config's [instrument.truth] is ignored (no simulated truth is drawn)")
    lines += audit_lines(recs)
    if files:
        lines += ["", "## Figures", ""]
        for f, caption in files:
            lines += [f"{caption}:", "", f"![{caption}]({f})", ""]
    (folder / "report.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {', '.join([f for f, _ in files] + ['report.md'])} in {folder}")
    return 0
