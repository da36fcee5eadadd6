"""Latency of the physics components (rows for ``tasai bench latency``).

* the broadened intensity of the analytic AFM model (the pilot truth: ``afm_square`` J1=1.25, J2=0.2,
  D=0.02, S=2.5, Fe3+ form factor) at 1000 (Q, E) points on the pilot cut, with the per-point Cooper-Nathans
  σ_E precomputed as the planner caches it (goal ≤ 1 ms; paper §4.4: "2 ms for intensity calculation");
* the dispersion alone at 100 points (paper: 0.5 ms);
* the vectorised Cooper-Nathans resolution (matrix + both energy widths) at 1000 points (goal ≤ 20 ms;
  the paper gives no number) and the reachability mask (goal ≤ 1 ms); with ``rows(peer=True)`` also the
  peer rescalculator 2.0.1 NumPy backend on the same points, for reference.

Each row: ``{"component", "ms" (median), "p90", "min_ms", "cpu_ms" (median thread CPU time), "goal_ms",
"paper_ms", "repeats"}``; a component that
cannot run has ``ms = None`` and ``skipped`` naming the reason.  Timings use one BLAS thread (set by
``import tasai``) and ``time.perf_counter``.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np


def _time(fn: Callable[[], object], repeats: int, warmup: int = 2) -> dict:
    """Wall-clock median (``ms``), 90th percentile, minimum and median thread CPU time of ``fn``, in ms."""
    for _ in range(warmup):
        fn()
    ts = np.empty(repeats)
    cpu = np.empty(repeats)
    for i in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        cpu[i] = time.thread_time() - c0
        ts[i] = time.perf_counter() - t0
    return {"ms": float(np.median(ts) * 1e3), "p90": float(np.percentile(ts, 90) * 1e3),
            "min_ms": float(ts.min() * 1e3), "cpu_ms": float(np.median(cpu) * 1e3)}


def _points(n: int, seed: int = 0):
    from tasai.run.streams import RunStreams
    rng = RunStreams(seed).scenario_rng()
    H = rng.uniform(0.5, 1.7, n)
    E = rng.uniform(0.5, 12.0, n)
    return np.c_[H, H, np.zeros(n)], E


def _row(component, fn, repeats, goal, paper, **extra):
    try:
        t = _time(fn, repeats)
    except Exception as exc:  # a component that cannot run is reported, not hidden
        return {"component": component, "ms": None, "p90": None, "goal_ms": goal, "paper_ms": paper,
                "skipped": f"skipped: {type(exc).__name__}: {exc}"}
    return {"component": component, **t, "goal_ms": goal, "paper_ms": paper, "repeats": repeats, **extra}


def rows(peer: bool = False) -> list[dict]:
    """The timing rows; ``peer=True`` adds rescalculator's CN on the same points (informational, no goal)."""
    from tasai.config import builtin_config, validate_config
    from tasai.physics.observation import truth_observation
    from tasai.plugins import default_registry
    from tasai.physics.tas import TASModel

    raw = builtin_config("pilot")
    raw["instrument"]["truth"]["resolution"] = "projected"   # the intensity row times the projected form
    cfg = validate_config(raw)
    tas = TASModel(cfg.instrument, cut_direction=cfg.window.direction)
    hkl, E = _points(1000)
    ok = tas.reachable_mask(hkl, E)
    hkl, E = hkl[ok], E[ok]
    out: list[dict] = []

    reg = default_registry()
    truth = cfg.instrument.truth
    skip = None
    if truth is None or truth.backend not in reg.names("backend"):
        have = reg.names("backend") or ["(none)"]
        skip = (f"skipped: the pilot truth backend {getattr(truth, 'backend', None)!r} is not installed "
                f"(backends: {', '.join(have)})")
    if skip:
        for comp, goal, paper in (("intensity", 1.0, 2.0),
                                  ("dispersion, 100 points", 0.5, 0.5)):
            out.append({"component": comp, "ms": None, "p90": None, "goal_ms": goal, "paper_ms": paper,
                        "skipped": skip})
    else:
        obs = truth_observation(cfg, reg)
        fwd = obs.model
        params = obs.full_params(truth.params)
        sig = tas.sigma_e(hkl, E)
        phys = {k: params[k] for k in fwd.param_names}
        out.append(_row("intensity", lambda: obs.intensity(params, hkl, E, sigma_e=sig), 50, 1.0, 2.0,
                        detail=f"{len(E)} points, analytic {truth.model}, CN-broadened line shapes"))
        out.append(_row("dispersion, 100 points", lambda: fwd.modes(phys, hkl[:100]), 100, 0.5, 0.5))

    out.append(_row(f"Cooper-Nathans resolution, {len(E)} points", lambda: tas.resolution(hkl, E), 30, 20.0, None))
    out.append(_row(f"reachability mask, {len(E)} points", lambda: tas.reachable_mask(hkl, E), 50, 1.0, None))
    if not peer:
        return out
    try:
        import rescalculator  # noqa: F401
        from lattice_calculator import Lattice
        from rescalculator import TASResolution
        c = cfg.instrument
        exp = {"efixed": c.efixed, "infin": -1, "dir1": 1, "dir2": 1, "hcol": np.array(c.hcol, float),
               "vcol": np.array(c.vcol, float), "mono": {"tau": "pg(002)", "mosaic": c.mono_mosaic},
               "ana": {"tau": "pg(002)", "mosaic": c.ana_mosaic},
               "sample": {"mosaic": c.sample_mosaic, "vmosaic": c.sample_mosaic}, "horifoc": -1, "moncor": 1}
        lat = Lattice(a=4.0, b=4.0, c=10.0, alpha=90, beta=90, gamma=90, orient1=np.array([[1, 0, 0]]),
                      orient2=np.array([[0, 1, 0]]))
        lat.npts = len(E)
        peer = TASResolution(lat, backend="numpy")
        exps = [exp] * len(E)
        out.append(_row(f"peer rescalculator 2.0.1 CN (numpy), {len(E)} points",
                        lambda: peer.ResMatS(hkl[:, 0], hkl[:, 1], hkl[:, 2], E, exps), 5, None, None))
    except ImportError as exc:
        out.append({"component": "peer rescalculator CN", "ms": None, "p90": None, "goal_ms": None,
                    "paper_ms": None, "skipped": f"skipped: {exc}"})
    return out


if __name__ == "__main__":  # pragma: no cover
    for r in rows(peer=True):
        print(r)  # python -m tasai.bench.latency_physics  (adds the peer row)
