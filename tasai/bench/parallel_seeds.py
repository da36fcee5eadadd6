"""``tasai bench parallel-seeds``: one benchmark's seeds run serially and spread over worker processes, in one
run - the wall time at each worker count, and a check that every figure but the timings is the same.

``--set bench=NAME`` (a benchmark with ``PARALLEL_SEEDS``), ``--set 'bench_set=[...]'`` (its ``--set``
overrides), ``--set 'workers=[1, 2]'``; the seeds are this command's ``--seeds``.  One row per worker count:
``wall_s`` (the inner benchmark's whole run, serial parts included: diagnostics computed once per run stay
in the calling process), ``speedup`` over the first worker count, ``identical`` (its result document equals
the first one's in every figure but the timings: :func:`tasai.bench.parallel.figures`).  The machine's load
average before and after each run is recorded beside it, because a shared machine's other work shows in
the speedup.
"""
from __future__ import annotations

import os
import time
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput, seed_spec
from tasai.errors import UsageError

NAME = "parallel-seeds"
PAPER: dict[str, Any] = {}


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    bench: str = Field(default="bilayer", description="the benchmark whose seeds are run")
    bench_set: list[str] = Field(default_factory=lambda: ['policies=["none","hybrid","max_disagreement"]'],
                                 description="its --set overrides")
    workers: list[int] = Field(default_factory=lambda: [1, 2], description="worker counts, in order (1 = serial)")


def run(protocol: Protocol, seeds: list[int], progress) -> BenchOutput:
    from tasai.bench import BENCHMARKS, run_benchmark
    from tasai.bench.parallel import figures
    if protocol.bench not in BENCHMARKS or protocol.bench == NAME:
        raise UsageError(f"bench.{NAME}.bench: {protocol.bench!r} is not a benchmark to time")
    if not protocol.workers or min(protocol.workers) < 1:
        raise UsageError(f"bench.{NAME}.workers: {protocol.workers}; give worker counts >= 1")
    rows, ref, load = [], None, {}
    for w in protocol.workers:
        before = os.getloadavg()
        t0 = time.perf_counter()
        _, _, doc = run_benchmark(protocol.bench, seeds, protocol.bench_set, progress, workers=w)
        wall = time.perf_counter() - t0
        after = os.getloadavg()
        fig = figures(doc)
        if ref is None:
            ref = (wall, fig)
        rows.append({"policy": f"workers={w}", "seed": seed_spec(seeds), "workers": w, "wall_s": round(wall, 1),
                     "speedup": round(ref[0] / wall, 3), "identical": fig == ref[1],
                     "n_runs": len(doc["runs"]), "git_commit": doc["provenance"]["git_commit"]})
        load[f"workers={w}"] = {"loadavg_1_5_15_before": [round(x, 2) for x in before],
                                "loadavg_1_5_15_after": [round(x, 2) for x in after]}
        progress(f"{protocol.bench} seeds {seed_spec(seeds)} at {w} worker(s): {wall:.1f} s, identical to "
                 f"{protocol.workers[0]} worker(s): {fig == ref[1]}")
    notes = [f"{protocol.bench} --seeds {seed_spec(seeds)} " + " ".join(f"--set {s!r}" for s in protocol.bench_set)
             + f" at {protocol.workers} local worker processes (spawned, BLAS pinned to one thread each), run "
             f"one after the other on {os.cpu_count()} cores",
             "wall_s is the inner benchmark's whole run (its once-per-run diagnostics stay serial); speedup = "
             "wall at the first worker count / wall here; identical = same result document in every figure but "
             "the timings",
             "load averages (1, 5, 15 min) before and after each run are in extra.load: other work on a shared "
             "machine lowers the speedup"]
    return BenchOutput(runs=rows, noise_model=f"that of {protocol.bench}", metrics=["wall_s", "speedup",
                                                                                      "identical"],
                       notes=notes, extra={"load": load}, success_key="identical")


def plot(output, path: str) -> None:
    """Wall time and speedup against the number of workers, with the load average of each run beside its bar."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    runs = output["runs"] if isinstance(output, dict) else output.runs
    load = (output.get("extra") or {}).get("load", {}) if isinstance(output, dict) else (output.extra or {}).get("load", {})
    w = [int(r["workers"]) for r in runs]
    fig, (a, b) = plt.subplots(1, 2, figsize=(8.5, 3.6))
    a.bar([str(x) for x in w], [r["wall_s"] for r in runs], color="C0")
    a.set_xlabel("workers")
    a.set_ylabel("wall time (s)")
    b.plot(w, [r["speedup"] for r in runs], "o-", label="measured")
    b.plot(w, w, ":", color="black", label="ideal")
    b.set_xlabel("workers")
    b.set_ylabel("speedup")
    b.legend(frameon=False, fontsize=8)
    if load:
        a.set_title("load before -> after: " + "; ".join(f"{k}: {v}" for k, v in list(load.items())[:2]), fontsize=7)
    fig.suptitle("seeds in parallel (figures identical to the serial run)" if all(r.get("identical") for r in runs)
                 else "seeds in parallel")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
