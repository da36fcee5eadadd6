"""Stopping that means what it says: a run stops at its budget, at decisive-and-precise evidence
(``stop.max_rel_stderr``) or when its beam time is used up (``stop.max_beam_time``); the reason is printed at the
end, recorded in summary.json (``stop_reason``, ``stop_detail``) and logged as a ``stopped`` event."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tasai.config import load_config
from tasai.run.controller import run_experiment
from tasai.data.runlog import read_records

SHORT = ["run.budget=40", "discovery.grid_points=10", "discovery.max_points=10", "window.n_h=31", "window.n_e=30",
         "inference.mcmc=false"]


def _run(tmp_path, extra):
    cfg, raw = load_config(None, SHORT + extra)
    out = tmp_path / "run"
    res = run_experiment(cfg, out=out, raw=raw)
    stopped = [r["data"]["data"] for r in read_records(out) if r["kind"] == "event" and r["data"]["type"] == "stopped"]
    return res, json.loads((out / "summary.json").read_text()), stopped


def test_decisive_and_precise_stops_early(tmp_path):
    res, summary, stopped = _run(tmp_path, ["stop.max_rel_stderr=0.05"])
    n = summary["n_measurements"]
    assert summary["stop_reason"] == "decisive and precise" and 10 < n < 40 and n % 5 == 0
    assert summary["decisive"] and summary["evidence_ratio"] >= 100
    lead = summary["models"][summary["leader"]]["params"]
    assert all(abs(p["stderr"]) <= 0.05 * abs(p["value"]) for k, p in lead.items() if p["free"]
               and k not in ("background", "background_slope"))     # the fitted background is a nuisance here
    assert f"after {n} of 40 measurements" in summary["stop_detail"] and "within 0.05 relative stderr" in \
        summary["stop_detail"]
    assert stopped == [{"reason": "decisive and precise", "detail": summary["stop_detail"], "n_measurements": n}]


def test_time_limit_starts_no_measurement_after_it(tmp_path):
    out = tmp_path / "run"
    sets = [a for x in SHORT + ["stop.max_beam_time=900"] for a in ("--set", x)]
    r = subprocess.run([sys.executable, "-m", "tasai", "run", "--out", str(out), "-q", *sets],
                       env=dict(os.environ, OPENBLAS_NUM_THREADS="1"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    ms = [x["data"] for x in read_records(out) if x["kind"] == "measurement"]
    assert summary["stop_reason"] == "time limit" and len(ms) < 40
    assert all(m["started_at"] < 900 for m in ms) and ms[-1]["finished_at"] >= 900   # the last one ran past it
    assert summary["time"]["total_s"] == pytest.approx(ms[-1]["finished_at"])
    assert f"stopped: time limit - the instrument clock reached {ms[-1]['finished_at']:.0f} s of the 900 s of " \
           f"stop.max_beam_time" in r.stdout.splitlines()
    stopped = [x["data"]["data"] for x in read_records(out) if x["kind"] == "event" and x["data"]["type"] == "stopped"]
    assert [s["reason"] for s in stopped] == ["time limit"]
