"""``tasai bench latency``: per-component planner latency (paper section 4.4, Table S1).

Rows come from component modules, each with ``rows() -> list[dict]`` of
``{"component", "ms" (median), "p90" or "p99", "goal_ms", "paper_ms"}``:
``latency_physics`` (intensity, Cooper-Nathans), ``latency_inference`` (physics suggestion, local fit),
``latency_discovery`` (enhanced Log-GP vs gpCAM), ``latency_bus`` (zenoh round trip) and ``latency_memory``
(allocation and resident-set peaks, ``{"peak_mb", "goal_mb"}`` instead of ``ms``).
Medians over repeats are measured in this process with one BLAS thread.
"""
from __future__ import annotations

import importlib

from pydantic import BaseModel, ConfigDict

from . import BenchOutput

NAME = "latency"
MODULES = ("latency_physics", "latency_inference", "latency_discovery", "latency_bus", "latency_memory")
PAPER = {
    "physics suggestion (1000 candidates)": {"ms": 16.0},
    "local fit": {"ms": 100.0},
    "enhanced Log-GP suggestion (N=300)": {"ms": 848.0},
    "dispersion, 100 points": {"ms": 0.5},
    "intensity": {"ms": 2.0},
}


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    components: list[str] = list(MODULES)


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    runs, skipped, notes = [], {}, []
    for name in protocol.components:
        progress(f"latency: {name}")
        try:
            mod = importlib.import_module(f"tasai.bench.{name}")
        except ModuleNotFoundError as exc:
            skipped[name] = f"skipped: {exc}"
            continue
        for row in mod.rows():
            r = {"policy": row["component"], "seed": 0, **{k: v for k, v in row.items() if k != "component"}}
            if r.get("ms") is not None and r.get("goal_ms") is not None:
                r["meets_goal"] = bool(r["ms"] <= r["goal_ms"])
            if r.get("peak_mb") is not None and r.get("goal_mb") is not None:
                r["meets_goal"] = bool(r["peak_mb"] <= r["goal_mb"])
            runs.append(r)
    return BenchOutput(runs=runs, noise_model="n/a (timing and memory only)",
                       metrics=["ms", "p90", "p99", "goal_ms", "peak_mb", "goal_mb"],
                       skipped=skipped, notes=notes, success_key="meets_goal")


def plot(output, path: str) -> None:
    """Table S1 as a chart: median latency per component (ms, log axis) beside the paper's number and the
    goal; memory rows (MB) in a second panel."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from ..errors import UsageError
    runs = output["runs"] if isinstance(output, dict) else output.runs
    paper = output.get("paper", PAPER) if isinstance(output, dict) else PAPER
    t_rows = [r for r in runs if r.get("ms") is not None]
    m_rows = [r for r in runs if r.get("peak_mb") is not None]
    if not t_rows and not m_rows:
        raise UsageError("nothing to plot: no latency rows")
    fig, axes = plt.subplots(1, 2, figsize=(13, 0.42 * max(len(t_rows), len(m_rows), 3) + 2.0),
                             gridspec_kw={"width_ratios": [2, 1]})
    ax = axes[0]
    y = np.arange(len(t_rows))
    ax.barh(y, [r["ms"] for r in t_rows], height=0.5, color="tab:blue", label="tasai (median)")
    for i, r in enumerate(t_rows):
        pm = (paper.get(r["policy"]) or {}).get("ms", r.get("paper_ms"))
        if pm is not None:
            ax.plot([pm], [i], "D", color="tab:red", ms=6, label="paper" if "paper" not in
                    [h.get_label() for h in ax.get_lines()] else None)
        if r.get("goal_ms") is not None:
            ax.plot([r["goal_ms"]], [i], "|", color="black", ms=14, mew=2,
                    label="goal" if "goal" not in [h.get_label() for h in ax.get_lines()] else None)
    ax.set_yticks(y)
    ax.set_yticklabels([r["policy"] for r in t_rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("latency (ms, log scale)")
    ax.set_title("planner latency per component", fontsize=10)
    ax.legend(fontsize=8, loc="lower right", frameon=False)
    ax = axes[1]
    if m_rows:
        y = np.arange(len(m_rows))
        ax.barh(y, [r["peak_mb"] for r in m_rows], height=0.5, color="tab:green")
        for i, r in enumerate(m_rows):
            if r.get("goal_mb") is not None:
                ax.plot([r["goal_mb"]], [i], "|", color="black", ms=14, mew=2)
        ax.set_yticks(y)
        ax.set_yticklabels([r["policy"] for r in m_rows], fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel("peak memory (MB); tick: goal")
        ax.set_title("memory", fontsize=10)
    else:
        ax.set_axis_off()
    fig.suptitle("latency bench (paper Table S1)", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
