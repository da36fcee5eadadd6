"""``tasai bench fit-scale``: ``tasai fit`` on data at facility scale (issue 33.4).

A table of ``n`` points is drawn from the pilot's hidden truth (the simulated TAS's observation model at
uniformly random (H, E) of the pilot's window, Poisson counts for ``count_time`` s per point, its own
``SeedSequence.spawn()`` child per seed), written as a CSV file and fitted by a real ``tasai fit`` child
process with the pilot's four candidate models: wall time and peak resident memory (the child's own
``ru_maxrss``, from ``os.wait4``) per row, in one run.  The goal (not a timed test): 10^6 points in <= 60 s and
<= 1 GB on the 2-core machine, with progress on the terminal.  The row records whether the fit binned the
points (``--bin``, a fraction of the resolution) and how many cells it fitted, and the leader and its J1.

Only this generator reads the truth; the fit sees the CSV file (and the config's candidate models) alone."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput

NAME = "fit-scale"
PAPER: dict = {}


class Row(BaseModel):
    model_config = ConfigDict(extra="forbid")
    n: int = Field(ge=3, description="points in the table")
    bin: float | None = Field(default=None, gt=0, le=1, description="tasai fit --bin FRACTION (None: no binning)")


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    rows: list[Row] = Field(default=[Row(n=10_000), Row(n=10_000, bin=0.25), Row(n=1_000_000, bin=0.25),
                                     Row(n=1_000_000, bin=0.1)],
                            description="the tables fitted, in this order")
    count_time: float = Field(default=1.0, gt=0, description="s per point")
    goal_s: float = 60.0
    goal_mb: float = 1024.0


def make_table(path: Path, n: int, seed: int, count_time: float) -> None:
    """``n`` points of the pilot's truth with Poisson counts, as a CSV table (h, k, l, E, counts, count_time)."""
    from tasai.config import builtin_config, validate_config
    from tasai.physics.observation import truth_observation
    from tasai.physics.tas import model_from_config
    from tasai.physics.window import Cut
    from tasai.run.streams import RunStreams
    cfg = validate_config(builtin_config("pilot"))
    obs = truth_observation(cfg)
    tas = model_from_config(cfg.instrument, cfg.window)
    cut = Cut.from_config(cfg.window)
    w = cfg.window
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[1])
    del RunStreams
    with open(path, "w") as f:
        f.write("h,k,l,E,counts,count_time\n")
        chunk = 200_000
        done = 0
        while done < n:
            m = min(chunk, n - done)
            H = rng.uniform(w.h_min, w.h_max, m)
            E = rng.uniform(w.e_min, w.e_max, m)
            hkl = cut.hkl(H)
            ok = tas.reachable_mask(hkl, E)
            hkl, E = hkl[ok], E[ok]
            sig = np.nan_to_num(tas.sigma_e(hkl, E), nan=0.0)
            I = obs.intensity(cfg.instrument.truth.params, hkl, E, sigma_e=sig)
            counts = rng.poisson(np.maximum(I, 0) * count_time)
            rows = np.column_stack([hkl, E, counts, np.full(len(E), count_time)])
            np.savetxt(f, rows, fmt=["%.6f", "%.6f", "%.1f", "%.5f", "%d", "%g"], delimiter=",")
            done += len(E)


def _fit(table: Path, out: Path, bin_frac: float | None, progress) -> dict:
    cmd = [sys.executable, "-m", "tasai", "fit", "--data", str(table), "--out", str(out), "--no-report",
           "--set", "inference.mcmc=false", str(Path(__file__).parent.parent / "configs" / "pilot.toml")]
    if bin_frac is not None:
        cmd += ["--bin", str(bin_frac)]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    err_path = out.with_suffix(".stderr")
    t0 = time.perf_counter()
    with open(err_path, "w") as err, open(os.devnull, "w") as devnull:
        p = subprocess.Popen(cmd, stdout=devnull, stderr=err, env=env)
        _, status, usage = os.wait4(p.pid, 0)        # this child's own peak RSS (ru_maxrss, kB on Linux)
        p.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    stderr = err_path.read_text()
    if p.returncode != 0:
        raise RuntimeError(f"tasai fit failed ({p.returncode}): {stderr[-2000:]}")
    import json
    s = json.loads((out / "summary.json").read_text())
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    lead = s["models"][s["leader"]]["params"] if s.get("leader") else {}
    return {"wall_s": round(wall, 1), "peak_mb": round(usage.ru_maxrss / 1024, 1), "leader": s.get("leader"),
            **{f"{k}_fit": lead[k]["value"] for k in ("J1", "J2", "D") if k in lead},
            **{f"{k}_stderr": lead[k]["stderr"] for k in ("J1", "J2", "D") if k in lead},
            "binning": s.get("binning"), "n_fitted": (s.get("binning") or {}).get("cells", s["n_measurements"]),
            "progress_lines": len(lines), "progress": lines}


def run(protocol: Protocol, seeds: list[int], progress) -> BenchOutput:
    from tasai.config import builtin_config, validate_config
    truth = validate_config(builtin_config("pilot")).instrument.truth.params     # scoring only
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for seed in seeds:
            tables: dict[int, Path] = {}
            for j, row in enumerate(protocol.rows):
                table = tables.get(row.n)
                if table is None:
                    table = tables[row.n] = tmp / f"pilot-{row.n}-s{seed}.csv"
                    progress(f"writing {row.n} points (seed {seed})")
                    make_table(table, row.n, seed, protocol.count_time)
                label = f"{row.n} points" + (f", --bin {row.bin:g}" if row.bin else ", no binning")
                progress(f"tasai fit: {label}")
                r = _fit(table, tmp / f"fit-{j}-s{seed}", row.bin, progress)
                for k in ("J1", "J2", "D"):
                    if f"{k}_fit" in r:
                        r[f"{k}_error_pct"] = 100.0 * (r[f"{k}_fit"] - truth[k]) / truth[k]
                        r[f"{k}_error_sigmas"] = (r[f"{k}_fit"] - truth[k]) / r[f"{k}_stderr"] \
                            if r.get(f"{k}_stderr") else None
                r.update(policy=label, seed=seed, n_points=row.n, bin=row.bin,
                         within_goal=bool(r["wall_s"] <= protocol.goal_s and r["peak_mb"] <= protocol.goal_mb))
                progress(f"{label}: {r['wall_s']} s, {r['peak_mb']} MB, {r['n_fitted']} fitted, leader {r['leader']}, "
                         f"J1 {r.get('J1_error_pct', float('nan')):+.2f} %")
                runs.append(r)
    return BenchOutput(runs=runs, noise_model="poisson",
                       metrics=["wall_s", "peak_mb", "n_fitted", "J1_error_pct", "J1_error_sigmas", "J2_error_pct"],
                       success_key="within_goal",
                       notes=[f"goal: 10^6 points in <= {protocol.goal_s:g} s and <= {protocol.goal_mb:g} MB (peak RSS of "
                              "the tasai fit child, interpreter included) on this 2-core machine; success = within "
                              "the goal", "J1/J2 errors against the generator's truth (scoring only): binning to a "
                              "fraction f of the resolution evaluates the model at each cell's mean position (the "
                              "cell's E spread is added to the resolution), a bias second order in f that 10^6 "
                              "points resolve"])


def plot(output, path: str) -> None:
    """Wall time and peak memory of each `tasai fit` row against the number of points, with the goal lines."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    runs = output["runs"] if isinstance(output, dict) else output.runs
    cfg = output.get("config", {}) if isinstance(output, dict) else {}
    fig, (a, b) = plt.subplots(1, 2, figsize=(9.5, 4.0))
    for k, r in enumerate(runs):
        for ax, key in ((a, "wall_s"), (b, "peak_mb")):
            ax.plot([r["n_points"]], [r[key]], "os^Dv"[k % 5], color=f"C{k}", label=r["policy"] if ax is a else None)
    for ax, key, unit in ((a, "goal_s", "wall time (s)"), (b, "goal_mb", "peak memory (MB)")):
        if cfg.get(key):
            ax.axhline(float(cfg[key]), color="black", ls=":", lw=0.8)
        ax.set_xscale("log")
        ax.set_xlabel("points")
        ax.set_ylabel(unit)
    a.legend(frameon=False, fontsize=8)
    fig.suptitle("tasai fit at facility scale (goal lines dotted)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
