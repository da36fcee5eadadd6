"""``tasai bench latency``: per-component planner latency (paper section 4.4, Table S1).

Rows come from component modules, each with ``rows() -> list[dict]`` of
``{"component", "ms" (median), "p90" or "p99", "goal_ms", "paper_ms"}``:
``latency_physics`` (intensity, Cooper-Nathans), ``latency_resolution`` (the 4-D convolution beside
rescalculator's), ``latency_inference`` (physics suggestion, local fit),
``latency_discovery`` (enhanced Log-GP vs gpCAM), ``latency_bus`` (zenoh round trip) and ``latency_memory``
(allocation and resident-set peaks, ``{"peak_mb", "goal_mb"}`` instead of ``ms``).
Each component runs in its own fresh interpreter (so none is timed on the heap, thread pools or bus sessions
another left behind); medians over repeats are measured there with one BLAS/OpenMP thread, enforced with
``threadpoolctl`` when it is installed (whatever ``OPENBLAS_NUM_THREADS`` says) and recorded in the notes with
the load average at the start and the end; most compute rows also carry ``cpu_ms``, the median thread CPU
time of the same calls, which other processes on the machine do not inflate (wall ``ms`` they do: compare
the two before reading a slow row as slow code) and ``min_ms``.
"""
from __future__ import annotations

import importlib

from pydantic import BaseModel, ConfigDict

from tasai.bench import BenchOutput

NAME = "latency"
MODULES = ("latency_physics", "latency_resolution", "latency_inference", "latency_discovery", "latency_bus",
           "latency_memory")
PAPER = {
    "physics suggestion (1000 candidates)": {"ms": 16.0},
    "local fit": {"ms": 100.0},
    "enhanced Log-GP run mean per suggestion (300-point run, refits included)": {"ms": 848.0},
    "dispersion, 100 points": {"ms": 0.5},
    "intensity": {"ms": 2.0},
}


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    components: list[str] = list(MODULES)


def _threads():
    """A context limiting BLAS/OpenMP pools to one thread (threadpoolctl when installed) and a description of
    the pools as they are inside it."""
    import contextlib
    import os
    try:
        from threadpoolctl import threadpool_info, threadpool_limits
    except ImportError:
        env = ", ".join(f"{v}={os.environ.get(v)}" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"))
        return contextlib.nullcontext(), lambda: f"threadpoolctl not installed; {env}"

    def describe():
        pools = sorted({f"{i.get('internal_api')} {i.get('num_threads')}" for i in threadpool_info()})
        return "threadpoolctl: " + (", ".join(pools) or "no pool loaded")
    return threadpool_limits(limits=1), describe


def _load() -> str:
    import os
    try:
        return "/".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "n/a"


def component_rows(name: str) -> dict:
    """One component's rows, measured in this process under one BLAS/OpenMP thread:
    ``{"rows": [...], "threads": "..."}`` or ``{"skipped": reason}`` when its module cannot be imported."""
    import gc
    limit, describe = _threads()
    with limit:
        try:
            mod = importlib.import_module(f"tasai.bench.{name}")
        except ModuleNotFoundError as exc:
            return {"skipped": f"skipped: {exc}"}
        gc.collect()
        rows = mod.rows()
        return {"rows": rows, "threads": describe()}


def _child(name: str) -> dict:
    """:func:`component_rows` in a fresh interpreter (this Python, one BLAS/OpenMP thread), so that no
    component is timed on a heap, thread pools or bus sessions another one left behind (gpCAM's ask alone
    allocates 800 MB)."""
    import json
    import os
    import subprocess
    import sys
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    code = ("import json, sys; from tasai.bench.latency import component_rows; "
            "json.dump(component_rows(sys.argv[1]), sys.stdout, default=lambda o: o.item() if hasattr(o, 'item') "
            "else str(o))")
    p = subprocess.run([sys.executable, "-c", code, name], capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise RuntimeError(f"latency component {name} failed (exit {p.returncode}): {p.stderr.strip()[-1500:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    runs, skipped, notes = [], {}, [f"load average (1/5/15 min) at the start: {_load()}"]
    threads = {}
    for name in protocol.components:
        progress(f"latency: {name}")
        got = _child(name)
        if "skipped" in got:
            skipped[name] = got["skipped"]
            continue
        threads[name] = got["threads"]
        for row in got["rows"]:
            r = {"policy": row["component"], "seed": 0, **{k: v for k, v in row.items() if k != "component"}}
            if r.get("ms") is not None and r.get("goal_ms") is not None:
                r["meets_goal"] = bool(r["ms"] <= r["goal_ms"])
            if r.get("peak_mb") is not None and r.get("goal_mb") is not None:
                r["meets_goal"] = bool(r["peak_mb"] <= r["goal_mb"])
            runs.append(r)
    pools = sorted(set(threads.values()))
    notes.append("each component in its own process; thread pools: " + ("; ".join(pools) or "n/a"))
    notes.append(f"load average at the end: {_load()}")
    return BenchOutput(runs=runs, noise_model="n/a (timing and memory only)",
                       metrics=["ms", "min_ms", "cpu_ms", "p90", "p99", "goal_ms", "peak_mb", "goal_mb"],
                       skipped=skipped, notes=notes, success_key="meets_goal")


def plot(output, path: str) -> None:
    """Table S1 as a chart: median latency per component (ms, log axis) with the paper's number and the
    goal; the memory rows (MB) below."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.lines import Line2D
    from tasai.errors import UsageError
    runs = output["runs"] if isinstance(output, dict) else output.runs
    paper = output.get("paper", PAPER) if isinstance(output, dict) else PAPER
    t_rows = [r for r in runs if r.get("ms") is not None]
    m_rows = [r for r in runs if r.get("peak_mb") is not None]
    if not t_rows and not m_rows:
        raise UsageError("nothing to plot: no latency rows")
    panels = [(rows, kind) for rows, kind in ((t_rows, "ms"), (m_rows, "mb")) if rows]
    fig, axes = plt.subplots(len(panels), 1, figsize=(11, 0.33 * (len(t_rows) + len(m_rows)) + 1.6 * len(panels)),
                             gridspec_kw={"height_ratios": [len(r) + 1 for r, _ in panels]}, squeeze=False)
    for ax, (rows, kind) in zip(axes[:, 0], panels):
        y = np.arange(len(rows))
        val = np.array([r["ms"] if kind == "ms" else r["peak_mb"] for r in rows], float)
        ax.barh(y, val, height=0.55, color="tab:blue" if kind == "ms" else "tab:green", zorder=2)
        for i, r in enumerate(rows):
            goal = r.get("goal_ms") if kind == "ms" else r.get("goal_mb")
            if goal is not None:
                ax.plot([goal], [i], "|", color="black", ms=13, mew=2, zorder=3)
            pm = (paper.get(r["policy"]) or {}).get("ms", r.get("paper_ms")) if kind == "ms" else None
            if pm is not None:
                ax.plot([pm], [i], "D", color="tab:red", ms=6, zorder=4)
            ax.annotate(f"{val[i]:.3g} {'ms' if kind == 'ms' else 'MB'}", (val[i], i), xytext=(4, 0),
                        textcoords="offset points", va="center", fontsize=7, zorder=5)
        ax.set_yticks(y)
        ax.set_yticklabels([r["policy"] for r in rows], fontsize=8)
        ax.invert_yaxis()
        ax.grid(axis="x", color="#e5e5e5", zorder=0)
        if kind == "ms":
            ax.set_xscale("log")
            ax.set_xlabel("median latency (ms, log scale)")
            ax.set_title("planner latency per component", fontsize=10)
            ax.legend(handles=[Line2D([], [], ls="", marker="D", color="tab:red", label="paper"),
                               Line2D([], [], ls="", marker="|", ms=12, mew=2, color="black", label="goal")],
                      loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
        else:
            ax.set_xlabel("peak memory (MB)")
            ax.set_title("memory (tick: goal)", fontsize=10)
            ax.set_xlim(0, max(float(np.nanmax(val)), max((r.get("goal_mb") or 0) for r in rows)) * 1.25)
    fig.suptitle("latency bench (paper Table S1), one BLAS thread", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
