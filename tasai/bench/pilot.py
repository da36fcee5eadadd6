"""``tasai bench pilot``: the full hybrid loop on the AFM J1-J2-D system (paper Figs 9-10, Table 3, S5.4).

Variants (rows): ``non-llm`` (the built-in pilot config), ``symmetry-seeded`` (the same plus three
high-symmetry seed points H = 0.5, 1.0, 1.5 at the energy the M4 candidate predicts *at its prior
means* - never the truth), ``equal-priors`` (S5.4: all model priors 0.25; the posterior is also reported
at 40, 60 and 90 measurements) and ``llm`` (needs a configured committee; otherwise "skipped").
Every run uses candidates started from their priors.
"""
from __future__ import annotations

import math
import time

import numpy as np
from pydantic import BaseModel, ConfigDict

from . import BenchOutput

NAME = "pilot"
TRUE_MODEL = "M4"
PAPER = {
    "non-llm": {"n_measurements": 87, "posterior": 0.999, "J1": 1.247, "J1_stderr": 0.004, "J2": 0.198,
                "J2_stderr": 0.004, "D": 0.0201, "D_stderr": 0.0001},
    "symmetry-seeded": {"n_measurements": 86, "posterior": 0.999, "J1": 1.250, "J1_stderr": 0.004, "J2": 0.199,
                        "J2_stderr": 0.004, "D": 0.0199, "D_stderr": 0.0001},
    "llm": {"n_measurements": 90, "posterior": 0.999, "J1": 1.256, "J1_stderr": 0.010, "J2": 0.206,
            "J2_stderr": 0.009, "D": 0.0211, "D_stderr": 0.0007},
    "equal-priors": {"posterior_at_40": "M2 leads, ratio ~2.7", "posterior_at_90": "M2 leads, ratio ~2.7"},
}


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    variants: list[str] = ["non-llm", "symmetry-seeded", "equal-priors", "llm"]
    budget: int = 90
    batch_size: int = 5
    overrides: list[str] = []


def _config(variant: str, seed: int, protocol: Protocol):
    from ..config import builtin_config, load_config
    raw = builtin_config("pilot")
    ov = [f"run.seed={seed}", f"run.budget={protocol.budget}", f"run.batch_size={protocol.batch_size}",
          *protocol.overrides]
    if variant == "equal-priors":
        ov += [f"models.{m}.prior=0.25" for m in ("M1", "M2", "M3", "M4")]
    cfg, raw = load_config(data=raw, overrides=ov)
    if variant == "symmetry-seeded":
        m4 = next(m for m in cfg.models if m.name == TRUE_MODEL)
        from ..plugins import default_registry
        fm = default_registry().create("backend", m4.backend, m4.model, **m4.backend_options)
        p = {k: (v.value if v.fixed else v.prior_mean if v.prior_mean is not None else 0.5 * (v.min + v.max))
             for k, v in m4.params.items() if k in fm.param_names}
        H = np.array([0.5, 1.0, 1.5])
        hkl = np.c_[H, H, 0 * H]
        w = fm.modes(p, hkl).energies[:, 0]
        raw["seeds"] = [[float(h), float(max(cfg.window.e_min, e))] for h, e in zip(H, w)]
        cfg, raw = load_config(data=raw)
    return cfg


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    from ..controller import run_experiment
    runs, skipped, notes = [], {}, []
    for variant in protocol.variants:
        if variant == "llm":
            skipped[variant] = "skipped: no provider configured (set audit.committee.members in the config)"
            continue
        for seed in seeds:
            cfg = _config(variant, seed, protocol)
            truth = cfg.instrument.truth.params
            t0 = time.perf_counter()
            res = run_experiment(cfg, progress=None)
            wall = time.perf_counter() - t0
            s = res.summary
            m = s["models"].get(TRUE_MODEL, {})
            row = {"policy": variant, "seed": seed, "n_measurements": s["n_measurements"],
                   "posterior": m.get("posterior"), "leader": s["leader"], "decisive": s["decisive"],
                   "evidence_ratio": s["evidence_ratio"], "wall_s": wall, "total_s": s["time"]["total_s"]}
            ok = s["leader"] == TRUE_MODEL
            for p in ("J1", "J2", "D"):
                v = m.get("params", {}).get(p, {})
                row[p], row[f"{p}_stderr"] = v.get("value"), v.get("stderr")
                if v:
                    err = abs(v["value"] - truth[p])
                    ok = ok and err <= 3 * v["stderr"] + 1e-15 and err <= 0.03 * abs(truth[p])
                else:
                    ok = False
            row["success"] = bool(ok and (m.get("posterior") or 0) > 0.999)
            for n in (40, 60, 90):
                h = [e for e in res.history if e["n_measurements"] <= n and e["posterior"]]
                if h:
                    row[f"p_true_at_{n}"] = h[-1]["posterior"].get(TRUE_MODEL)
                    row[f"leader_at_{n}"] = h[-1]["leader"]
            runs.append(row)
            progress(f"pilot {variant} seed {seed}: leader {s['leader']} P(M4)={row['posterior']} "
                     f"J1={row['J1']} J2={row['J2']} D={row['D']} ({wall:.0f} s)")
    notes.append("success = leader M4 with posterior > 0.999 and J1, J2, D within 3 sigma and 3 % of the truth")
    return BenchOutput(runs=runs, noise_model="Poisson (counts = I*60 s) with a 3 % systematic floor in quadrature, "
                                              "sigma >= 1e-4",
                       metrics=["n_measurements", "posterior", "J1", "J1_stderr", "J2", "J2_stderr", "D", "D_stderr",
                                "p_true_at_40", "p_true_at_60", "p_true_at_90", "wall_s"],
                       skipped=skipped, notes=notes)
