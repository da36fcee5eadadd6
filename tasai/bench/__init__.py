"""The benchmark harness behind ``tasai bench NAME [--seeds 0-4] [--json FILE] [--plot FILE] [--set k=v]``.

Each benchmark is a module ``tasai.bench.<module>`` exposing

* ``NAME``      the benchmark name (``tasai bench NAME``);
* ``Protocol``  a pydantic model of its parameters (defaults = ``../shared/spec/benchmarks.md``);
  ``--set key=value`` overrides are validated against it and recorded in the output;
* ``PAPER``     the paper's numbers for the same rows, ``{policy: {metric: value}}``;
* ``run(protocol, seeds, progress) -> BenchOutput``;
* optionally ``plot(output, path)``.

The harness computes, per policy and metric, the median and quartiles over seeds (never a chosen seed; the
seeds each median is over are listed with it), and counts yes/no metrics (and ``success``) as ``k/n`` with a
95 % Wilson score interval (:func:`wilson_interval`).  Every JSON document records how it was made
(:func:`provenance`: the command, the git commit, the date and the machine), so a committed result under
``benchmarks/results/`` is an artifact that README's table is generated from (:mod:`tasai.bench.table`).
"""
from __future__ import annotations

import importlib
import json
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from tasai.config import apply_overrides, validate_options
from tasai.errors import UsageError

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
    "count-bias": "tasai.bench.count_bias",
    "resolution": "tasai.bench.resolution",
    "replay": "tasai.bench.replay",
    "fit-scale": "tasai.bench.fit_scale",
    "parallel-seeds": "tasai.bench.parallel_seeds",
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


#: the binomial interval used for every k/n in a summary
INTERVAL_METHOD = "Wilson score interval, 95 %"


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion k/n (95 % for the default z): well behaved at k = 0
    and k = n, unlike the normal (Wald) interval."""
    if n <= 0:
        return (0.0, 1.0)
    if not 0 <= k <= n:
        raise ValueError(f"wilson_interval: k = {k} is not in [0, n = {n}]")
    p = k / n
    d = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, centre - half), min(1.0, centre + half))


def _count(flags: list[bool]) -> dict[str, Any]:
    k, n = sum(bool(f) for f in flags), len(flags)
    lo, hi = wilson_interval(k, n)
    return {"count": f"{k}/{n}", "k": k, "n": n, "ci95": [lo, hi]}


def seed_spec(seeds: list[int]) -> str:
    """``[0, 1, 2, 3, 5]`` -> ``"0-3,5"`` (the inverse of :func:`parse_seeds`)."""
    out: list[str] = []
    s = list(seeds)
    i = 0
    while i < len(s):
        j = i
        while j + 1 < len(s) and s[j + 1] == s[j] + 1:
            j += 1
        out.append(str(s[i]) if i == j else f"{s[i]}-{s[j]}")
        i = j + 1
    return ",".join(out)


def _git(*args: str) -> str | None:
    import subprocess
    from pathlib import Path
    root = Path(__file__).resolve().parents[2]
    try:
        r = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def machine() -> dict[str, Any]:
    """What the figures were measured on (CPU model and count, memory, OS, Python, numpy, BLAS threads)."""
    import os
    import platform
    cpu = None
    mem = None
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), None)
        with open("/proc/meminfo") as f:
            kb = next((int(ln.split()[1]) for ln in f if ln.startswith("MemTotal")), None)
            mem = f"{kb / 2 ** 20:.1f} GiB" if kb else None
    except OSError:
        pass
    return {"cpu": cpu or platform.processor() or platform.machine(), "cpu_count": os.cpu_count(), "memory": mem,
            "os": platform.platform(), "python": platform.python_version(), "numpy": np.__version__,
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS")}


def provenance(name: str, seeds: list[int], overrides: list[str], json_path: str | None = None,
               pool: dict[str, Any] | None = None) -> dict[str, Any]:
    """The command that regenerates a result, the code it ran (git commit; ``dirty`` when tracked files other
    than ``benchmarks/results/`` differ from it), the date (UTC) and the machine."""
    import datetime
    import shlex
    cmd = ["tasai", "bench", name, "--seeds", seed_spec(seeds)]
    for o in overrides:
        cmd += ["--set", o]
    if json_path:
        cmd += ["--json", json_path]
    if pool and pool.get("mode") == "process pool":
        cmd += ["--workers", str(pool["workers"])]
    elif pool and pool.get("mode") == "dask distributed":
        cmd += ["--scheduler", str(pool["scheduler"])]
    status = _git("status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)benchmarks/results")
    return {"command": " ".join(shlex.quote(c) for c in cmd), "git_commit": _git("rev-parse", "HEAD"),
            "git_dirty": (bool(status) if status is not None else None),
            "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "machine": machine(), "seeds_run": pool or {"mode": "serial", "workers": 1},
            "load_average_start": _loadavg()}


def _loadavg() -> list[float] | None:
    """The 1, 5 and 15 minute load averages: timings on a shared 2-core machine mean little without them."""
    import os
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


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
            have = [(r.get("seed"), _num(r.get(m))) for r in rows]
            have = [(sd, v) for sd, v in have if v is not None]
            vals = [v for _, v in have]
            if vals:
                q1, med, q3 = np.percentile(vals, [25, 50, 75])
                s[m] = {"median": float(med), "q1": float(q1), "q3": float(q3), "n": len(vals),
                        "seeds": [sd for sd, _ in have]}
                flags = [r.get(m) for r in rows if isinstance(r.get(m), bool)]
                if flags and len(flags) == len(vals):     # a yes/no metric: say how many, not a median
                    s[m].update(_count(flags))
            else:
                s[m] = {"median": None, "q1": None, "q3": None, "n": 0, "seeds": []}
        if out.success_key:
            judged = [r for r in rows if r.get(out.success_key) is not None]
            if judged:
                c = _count([bool(r.get(out.success_key)) for r in judged])
                s["success"] = c["count"]
                s["success_ci95"] = c["ci95"]
                s["success_seeds"] = [r.get("seed") for r in judged]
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
                cell = f"{m}={v['count']} [{v['ci95'][0]:.2f}-{v['ci95'][1]:.2f}]"
            else:
                cell = f"{m}={_fmt(v['median'])} [{_fmt(v['q1'])}-{_fmt(v['q3'])}]"
            pv = (paper.get(pol) or {}).get(m)
            if pv is not None:
                cell += f" (paper {_fmt(pv) if not isinstance(pv, str) else pv})"
            cells.append(cell)
        if "success" in s:
            ps = (paper.get(pol) or {}).get("success")
            ci = s.get("success_ci95")
            cells.append(f"success={s['success']}" + (f" [{ci[0]:.2f}-{ci[1]:.2f}]" if ci else "")
                         + (f" (paper {ps})" if ps is not None else ""))
        lines.append(f"  {pol:<26} " + "  ".join(cells))
    for n in out.notes:
        lines.append(f"  note: {n}")
    lines.append(f"  note: k/n counts carry a {INTERVAL_METHOD}")
    return "\n".join(lines)


def run_benchmark(name: str, seeds: list[int], overrides: list[str], progress: Callable[[str], None] | None = None,
                  json_path: str | None = None, workers: int | None = None, scheduler: str | None = None):
    """Run benchmark ``name`` over ``seeds``.  ``workers`` > 1 (a local process pool) or ``scheduler`` (a Dask
    scheduler address) spread the runs (:mod:`tasai.bench.parallel`) for benchmarks that declare
    ``PARALLEL_SEEDS``; the results are the serial run's in every figure but the timings."""
    import time
    from tasai.bench import parallel
    mod = load(name)
    protocol = make_protocol(mod, overrides)
    wants = scheduler is not None or (workers is not None and int(workers) != 1)
    if wants and not getattr(mod, "PARALLEL_SEEDS", False):
        able = [n for n, m in BENCHMARKS.items() if getattr(importlib.import_module(m), "PARALLEL_SEEDS", False)]
        raise UsageError(f"benchmark {name} runs its seeds in one process (--workers/--scheduler are not wired "
                         f"into it); benchmarks that spread their seeds: {', '.join(able)}")
    pool = parallel.make_pool(workers, scheduler)
    with parallel.using(pool):
        prov = provenance(name, seeds, overrides, json_path, pool.describe())   # before the run: the commit
        t0 = time.perf_counter()
        out: BenchOutput = mod.run(protocol, seeds, progress or (lambda msg: None))
        prov["wall_s"] = round(time.perf_counter() - t0, 1)
        prov["load_average_end"] = _loadavg()
    summary = summarise(out)
    doc = {"benchmark": name, "provenance": prov, "config": protocol.model_dump(mode="json"),
           "overrides": list(overrides), "seeds": seeds, "noise_model": out.noise_model, "runs": out.runs,
           "summary": summary, "interval_method": INTERVAL_METHOD, "paper": getattr(mod, "PAPER", {}),
           "notes": out.notes}
    if out.extra:
        doc["extra"] = out.extra
    return mod, out, doc


def dump_json(doc: dict[str, Any], path: str) -> None:
    """Write the result document atomically (a temporary file renamed over ``path``: never half-written)."""
    import os
    from tasai.data.runlog import _json_default
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=2, default=_json_default)
        f.write("\n")
    os.replace(tmp, path)
