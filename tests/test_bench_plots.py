"""Every benchmark can draw what it prints (``tasai bench NAME --plot FILE``); the four that gained a plot
are drawn here from real (short) runs through the CLI."""
from __future__ import annotations

import importlib

import pytest
from PIL import Image

from tasai.bench import BENCHMARKS
from tasai.cli import main

pytestmark = pytest.mark.timeout(300)


def test_every_benchmark_has_a_plot():
    missing = [name for name, mod in BENCHMARKS.items() if not callable(getattr(importlib.import_module(mod), "plot", None))]
    assert missing == []


@pytest.mark.parametrize("name, args", [
    ("discrimination", ["--set", 'policies=["tasai"]', "--set", "budget=5", "--set", "seed_h=[0.2,0.3,0.4]",
                        "--set", "decisive_within=5"]),
    ("pilot", ["--set", 'variants=["non-llm"]', "--set", "budget=10", "--set",
               'overrides=["discovery.grid_points=5","window.n_h=21","window.n_e=20","inference.mcmc=false"]']),
    ("coverage", ["--set", "mcmc_steps=100", "--set", "mcmc_walkers=8", "--set", "refinement.budget=10"]),
    ("latency", ["--set", 'components=["latency_physics"]']),
])
def test_bench_plot_from_a_real_run(tmp_path, capsys, name, args):
    out = tmp_path / f"{name}.png"
    assert main(["bench", name, "--seeds", "0", "--plot", str(out), *args]) == 0
    assert "has no plot" not in capsys.readouterr().err
    w, h = Image.open(out).size
    assert w >= 600 and h >= 300
