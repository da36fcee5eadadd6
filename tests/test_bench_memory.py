"""The latency bench's memory rows, and how bench tables show their rows (only their metrics, yes/no as k/n)."""
import numpy as np
import pytest

from tasai.bench import latency, latency_memory


def test_traced_peak_counts_numpy_allocations():
    def alloc():
        a = np.ones(2 ** 20)          # 8 MiB
        b = a * 2.0                   # another 8 MiB alive at the same time
        return float(b.sum())
    peak = latency_memory._traced(alloc)
    assert 16.0 <= peak < 17.5
    assert latency_memory._traced(lambda: None) < 0.5


def test_resolution_memory_row_and_goal_bookkeeping(monkeypatch):
    mb = latency_memory._resolution()
    assert 0.5 < mb < 20.0                     # 10 000 4x4 matrices and their temporaries
    monkeypatch.setattr(latency_memory, "rows", lambda: [
        {"component": "a", "peak_mb": 10.0, "goal_mb": 20.0},
        {"component": "b", "peak_mb": 30.0, "goal_mb": 20.0}])
    monkeypatch.setattr(latency, "_child", latency.component_rows)   # in this process, so the stub rows count
    out = latency.run(latency.Protocol(components=["latency_memory"]), [0], lambda m: None)
    assert [r["meets_goal"] for r in out.runs] == [True, False]
    assert "peak_mb" in out.metrics and "goal_mb" in out.metrics
    from tasai.bench import format_table, summarise
    text = format_table("latency", out, summarise(out), {})
    assert "peak_mb=10" in text and "ms=" not in text          # a row shows only the metrics it has


@pytest.mark.slow
def test_pilot_rss_row_is_the_child_s_own_peak():
    parent = np.ones(50 * 2 ** 20)          # 400 MB alive in this (forking) process
    assert 50.0 < latency_memory._pilot_rss() < 300.0
    assert parent[-1] == 1.0


def test_yes_no_metrics_are_counted_not_medianed():
    """A median of [1, 1, 1, 0, 1] reads 1 and hides the run that failed; a yes/no metric shows k/n."""
    from tasai.bench import BenchOutput, format_table, summarise
    out = BenchOutput(runs=[{"policy": "p", "seed": s, "ok": s != 3, "t": 8 + 5 * (s == 3)} for s in range(5)],
                      noise_model="n/a", metrics=["ok", "t"])
    summ = summarise(out)
    assert summ["p"]["ok"]["count"] == "4/5" and "count" not in summ["p"]["t"]
    assert "ok=4/5" in format_table("x", out, summ, {})
