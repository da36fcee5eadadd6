"""Limits learnt from refusals: an instrument that refuses a point and says which motor limit it hit
(RequestRefused(..., limits=...), as the NICOS driver does from NICOS's own reason) is not asked again for any
point beyond that limit, live or after a resume."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tasai.config import load_config
from tasai.data.runlog import read_records
from tasai.errors import RequestRefused
from tasai.run.controller import build_instrument, resume_experiment, run_experiment

PILOT = Path(__file__).resolve().parents[1] / "examples" / "pilot.toml"
A4 = 70.0     # the "real" instrument's |a4| limit; the planner's model allows 130


class NarrowTAS:
    """The simulated TAS behind a tighter sample two-theta than the planner's model knows."""

    def __init__(self, cfg):
        self.inner = build_instrument(cfg)
        self.model = self.inner.model
        self.asked: list[tuple] = []

    def measure(self, req):
        self.asked.append((req.h, req.k, req.l, req.E))
        a4 = float(self.model.angles(np.array([[req.h, req.k, req.l]]), np.array([req.E]))["a4"][0])
        if abs(a4) > A4:
            raise RequestRefused(f"target position {a4:.2f} deg outside limits for stt", req.id,
                                 limits={"a4": (-A4, A4)})
        return self.inner.measure(req)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _cfg():
    return load_config(PILOT, ["run.budget=20", "window.h_max=2.2", "discovery.grid_points=10"])[0]


def test_one_refusal_teaches_the_limit(tmp_path):
    cfg = _cfg()
    inst = NarrowTAS(cfg)
    res = run_experiment(cfg, out=tmp_path / "run", instrument=inst)
    recs = read_records(tmp_path / "run")
    refusals = [r["data"] for r in recs if r["kind"] == "refusal"]
    assert len(refusals) == 1 and refusals[0]["limits"] == {"a4": [-A4, A4]}
    beyond = [p for p in inst.asked
              if abs(float(inst.model.angles(np.array([p[:3]]), np.array([p[3]]))["a4"][0])) > A4]
    assert len(beyond) == 1, "asked again for points beyond the limit the instrument showed"
    assert res.summary["n_measurements"] == cfg.run.budget
    # a resume replays the refusal and so the exclusion: it plans exactly as the original run did
    log = (tmp_path / "run" / "log.jsonl").read_text().splitlines()
    cut = next(i for i, line in enumerate(log) if json.loads(line)["kind"] == "refusal") + 12
    (tmp_path / "run" / "log.jsonl").write_text("\n".join(log[:cut]) + "\n")
    kept = sum(json.loads(line)["kind"] == "measurement" for line in log[:cut])
    for ck in (tmp_path / "run" / "checkpoints").glob("*.json"):     # as if killed right after line `cut`
        if json.loads(ck.read_text()).get("n_measurements", 0) > kept:
            ck.unlink()
    (tmp_path / "run" / "summary.json").unlink()
    resumed = resume_experiment(tmp_path / "run", notify=lambda m: None)
    assert resumed.summary["n_measurements"] == cfg.run.budget
    assert len([r for r in read_records(tmp_path / "run") if r["kind"] == "refusal"]) == 1
