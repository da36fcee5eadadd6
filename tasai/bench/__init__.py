"""The benchmark harness behind ``tasai bench NAME [--seeds 0-4] [--json FILE] [--plot FILE] [--set k=v]``.

Each benchmark is a module ``tasai.bench.<module>`` exposing

* ``NAME``      the benchmark name (``tasai bench NAME``);
* ``Protocol``  a pydantic model of its parameters (defaults = ``../shared/spec/benchmarks.md``);
  ``--set key=value`` overrides are validated against it and recorded in the output;
* ``PAPER``     the paper's numbers for the same rows, ``{policy: {metric: value}}``;
* ``run(protocol, seeds, progress) -> BenchOutput``;
* optionally ``plot(output, path)``.

The harness computes, per policy and metric, the median and quartiles over seeds (never a chosen seed),
and ``success`` as ``k/n``.
"""
from __future__ import annotations

import importlib
import json
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..config import apply_overrides, validate_options
from ..errors import UsageError

#: benchmark name -> module
BENCHMARKS = {
    "blind": "tasai.bench.blind",
    "refinement": "tasai.bench.refinement",
    "discrimination": "tasai.bench.discrimination",
    "scheduling": "tasai.bench.scheduling",
    "mcts": "tasai.bench.mcts",
    "pilot": "tasai.bench.pilot",
    "coverage": "tasai.bench.coverage",
    "ghost-optic": "tasai.bench.ghost_optic",
    "bilayer": "tasai.bench.bilayer",
    "trap": "tasai.bench.trap",
    "latency": "tasai.bench.latency",
}


@dataclass
class BenchOutput:
    runs: list[dict[str, Any]]                 # {"policy": P, "seed": S, metric: value, ...}
    noise_model: str
    metrics: list[str]                         # metric keys to summarise, in display order
    skipped: dict[str, str] = field(default_factory=dict)   # policy -> "skipped: reason"
    notes: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    success_key: str | None = "success"        # boolean run key counted as k/n


def parse_seeds(text: str) -> list[int]:
    out: list[int] = []
    try:
        for part in str(text).split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part:
                a, b = part.split("-", 1)
                a, b = int(a), int(b)
                if b < a:
                    raise ValueError
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise UsageError(f"--seeds: {text!r} is not a seed list like 0-4 or 0,2,5") from None
    if not out or min(out) < 0:
        raise UsageError(f"--seeds: {text!r} must name at least one non-negative seed")
    return out


def load(name: str):
    if name not in BENCHMARKS:
        raise UsageError(f"unknown benchmark '{name}'. Choose one of: {', '.join(BENCHMARKS)}")
    return importlib.import_module(BENCHMARKS[name])


def make_protocol(mod, overrides: list[str]):
    base = mod.Protocol().model_dump()
    data = apply_overrides(base, overrides)
    return mod.Protocol(**validate_options(mod.Protocol, data, where=f"bench.{mod.NAME}"))


def _num(v) -> float | None:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)) and math.isfinite(v):
        return float(v)
    return None


def summarise(out: BenchOutput) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    policies = list(dict.fromkeys(r["policy"] for r in out.runs))
    for pol in policies:
        rows = [r for r in out.runs if r["policy"] == pol]
        s: dict[str, Any] = {}
        for m in out.metrics:
            vals = [_num(r.get(m)) for r in rows]
            vals = [v for v in vals if v is not None]
            if vals:
                q1, med, q3 = np.percentile(vals, [25, 50, 75])
                s[m] = {"median": float(med), "q1": float(q1), "q3": float(q3), "n": len(vals)}
                flags = [r.get(m) for r in rows if isinstance(r.get(m), bool)]
                if flags and len(flags) == len(vals):     # a yes/no metric: say how many, not a median
                    s[m]["count"] = f"{sum(flags)}/{len(flags)}"
            else:
                s[m] = {"median": None, "q1": None, "q3": None, "n": 0}
        if out.success_key:
            judged = [r for r in rows if r.get(out.success_key) is not None]
            if judged:
                k = sum(1 for r in judged if r.get(out.success_key))
                s["success"] = f"{k}/{len(judged)}"
        summary[pol] = s
    for pol, why in out.skipped.items():
        summary[pol] = {"skipped": why}
    return summary


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, str):
        return v
    a = abs(v)
    if a == 0:
        return "0"
    if a >= 1000 or a < 0.001:
        return f"{v:.3g}"
    if a >= 100:
        return f"{v:.0f}"
    if a >= 10:
        return f"{v:.1f}"
    return f"{v:.3g}"


def format_table(name: str, out: BenchOutput, summary: dict[str, Any], paper: dict[str, Any]) -> str:
    lines = [f"benchmark {name}   noise: {out.noise_model}"]
    for pol, s in summary.items():
        if "skipped" in s:
            lines.append(f"  {pol:<26} {s['skipped']}")
            continue
        cells = []
        rows = [r for r in out.runs if r.get("policy") == pol]
        for m in out.metrics:
            if rows and not any(m in r for r in rows):
                continue                     # a metric this row does not have (e.g. ms of a memory row)
            v = s.get(m, {})
            if v.get("median") is None:
                cell = f"{m}=n/a"
            elif v.get("count"):
                cell = f"{m}={v['count']}"
            else:
                cell = f"{m}={_fmt(v['median'])} [{_fmt(v['q1'])}-{_fmt(v['q3'])}]"
            pv = (paper.get(pol) or {}).get(m)
            if pv is not None:
                cell += f" (paper {_fmt(pv) if not isinstance(pv, str) else pv})"
            cells.append(cell)
        if "success" in s:
            ps = (paper.get(pol) or {}).get("success")
            cells.append(f"success={s['success']}" + (f" (paper {ps})" if ps is not None else ""))
        lines.append(f"  {pol:<26} " + "  ".join(cells))
    for n in out.notes:
        lines.append(f"  note: {n}")
    return "\n".join(lines)


def run_benchmark(name: str, seeds: list[int], overrides: list[str], progress: Callable[[str], None] | None = None):
    mod = load(name)
    protocol = make_protocol(mod, overrides)
    out: BenchOutput = mod.run(protocol, seeds, progress or (lambda msg: None))
    summary = summarise(out)
    doc = {"benchmark": name, "config": protocol.model_dump(mode="json"), "overrides": list(overrides),
           "seeds": seeds, "noise_model": out.noise_model, "runs": out.runs, "summary": summary,
           "paper": getattr(mod, "PAPER", {}), "notes": out.notes}
    if out.extra:
        doc["extra"] = out.extra
    return mod, out, doc


def dump_json(doc: dict[str, Any], path: str) -> None:
    from ..runlog import _json_default
    with open(path, "w") as f:
        json.dump(doc, f, indent=2, default=_json_default)
