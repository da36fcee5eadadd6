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
