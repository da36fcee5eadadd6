"""Memory of the planner's heavy parts (rows for ``tasai bench latency``).

* ``peak memory: enhanced Log-GP ...``: the Python/numpy allocation peak (``tracemalloc``) of a fresh enhanced
  Log-GP policy given the discovery latency problem (300 measurements, the 10 201-candidate grid) making one
  cold-start suggestion and ten steady-state ones - the candidate cache is the largest array the planner keeps
  (N x M).
* ``peak memory: Cooper-Nathans resolution, 10 000 points``: the allocation peak of the vectorised resolution
  matrices for a 100 x 100 grid of the pilot's window.
* ``peak RSS: the pilot run``: the resident-set peak (VmHWM) of a child process running ``tasai run`` (the main
  job: 90 measurements, four candidate models, embedded bus), interpreter and libraries included.

Each row: ``{"component", "peak_mb", "goal_mb"}``.  The goals are regression budgets set with
the first measurement on this 2-core machine (74 MB, 9 MB and 163 MB then), about 1.5-2x above it.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import tracemalloc

import numpy as np


def _traced(fn) -> float:
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak / 2 ** 20


def _loggp():
    from tasai.plugins import default_registry
    from tasai.bench.latency_discovery import _ctx, _problem
    world, data, rng, noise = _problem()
    pol = default_registry().create("discovery", "enhanced_loggp")

    def go():
        ctx = _ctx(world, data, rng)
        for _ in range(11):
            p = pol.suggest(ctx, 1)[0]
            I, s = world.measure(p.H, p.E, noise)
            data.append(p.H, p.hkl, p.E, I, s, 60.0, "discovery")
    return _traced(go)


def _resolution():
    from tasai.config import builtin_config, validate_config
    from tasai.physics.tas import TASModel
    cfg = validate_config(builtin_config("pilot"))
    tas = TASModel(cfg.instrument, cut_direction=cfg.window.direction)
    H, E = np.meshgrid(np.linspace(0.5, 1.7, 100), np.linspace(2.0, 10.0, 100), indexing="ij")
    H = H.ravel()
    hkl = np.c_[H, H, np.zeros(len(H))]
    return _traced(lambda: tas.resolution(hkl, E.ravel()))


# VmHWM (the resident high-water mark of this program's memory map) rather than getrusage's ru_maxrss, which
# on Linux also remembers the forked parent's size from before exec
_CHILD = ("import sys\n"
          "from tasai.cli import main\n"
          "rc = main(['run', '-q', '--out', sys.argv[1]])\n"
          "hwm = [ln.split()[1] for ln in open('/proc/self/status') if ln.startswith('VmHWM:')]\n"
          "print(hwm[0] if hwm else -1)\n"
          "sys.exit(rc)\n")


def _pilot_rss() -> float:
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        r = subprocess.run([sys.executable, "-c", _CHILD, os.path.join(d, "run")], capture_output=True, text=True,
                           env=env, timeout=600)
        if r.returncode != 0:
            raise RuntimeError(f"pilot run failed: {r.stderr[-2000:]}")
        kib = int(r.stdout.strip().splitlines()[-1])
        if kib < 0:
            raise RuntimeError("peak RSS: /proc/self/status has no VmHWM on this system")
        return kib / 1024.0


def rows() -> list[dict]:
    return [
        {"component": "peak memory: enhanced Log-GP, N=300 over 10 201 candidates", "peak_mb": _loggp(),
         "goal_mb": 120.0},
        {"component": "peak memory: Cooper-Nathans resolution, 10 000 points", "peak_mb": _resolution(),
         "goal_mb": 20.0},
        {"component": "peak RSS: the pilot run (tasai run, 90 measurements)", "peak_mb": _pilot_rss(),
         "goal_mb": 300.0},
    ]


if __name__ == "__main__":
    for r in rows():
        print(r)
