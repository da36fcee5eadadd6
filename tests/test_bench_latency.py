"""Plumbing of ``tasai bench latency``'s rows (fast: small sizes; the timings themselves are not asserted)."""
import numpy as np
import pytest


def test_growth_exponent_is_the_log_log_slope():
    from tasai.bench.latency_discovery import growth_exponent
    ns = [100, 300, 1000]
    assert growth_exponent(ns, [2.0 * n ** 1.7 for n in ns]) == pytest.approx(1.7, abs=1e-12)
    assert growth_exponent(ns, [5.0, 5.0, 5.0]) == pytest.approx(0.0, abs=1e-12)


def test_run_timings_time_every_suggestion_of_a_whole_run():
    """A whole run from no data: one timing per measurement, the policy's grid first, refits counted."""
    from tasai.bench.latency_discovery import run_timings
    wall, cpu, refits, picks = run_timings(n=32)
    assert wall.shape == cpu.shape == (32,) and picks.shape == (32, 2)
    assert np.all(wall > 0) and np.all(cpu >= 0)
    assert refits == 2                        # the GP starts after the 25 grid points: fits at 25 and 30
    assert len({tuple(p) for p in picks}) == 32   # never the same point twice
    again = run_timings(n=32)[3]
    np.testing.assert_array_equal(picks, again)   # the run is a pure function of the seed


def test_full_fit_rows_fit_on_every_point():
    from tasai.bench.latency_discovery import full_fit_timings
    out = full_fit_timings(sizes=(20, 40), repeats=(1, 2))
    assert [o[0] for o in out] == [20, 40] and [o[5] for o in out] == [1, 2]
    for n, wall, cpu, fit, m, rep in out:
        assert 0 < fit <= wall and cpu > 0 and m == 10201


def test_latency_run_records_load_threads_and_cpu_time():
    """Each component in its own interpreter: the rows, the load average and the thread pools come back."""
    from tasai.bench import latency
    out = latency.run(latency.Protocol(components=["latency_physics"]), [0], lambda msg: None)
    assert {"ms", "min_ms", "cpu_ms", "p90"} <= set(out.metrics)
    timed = [r for r in out.runs if r.get("ms") is not None]
    assert timed and all(r["min_ms"] <= r["ms"] and r["cpu_ms"] > 0 for r in timed)
    assert out.notes[0].startswith("load average (1/5/15 min) at the start: ")
    assert out.notes[-1].startswith("load average at the end: ")
    pools = next(n for n in out.notes if n.startswith("each component in its own process; thread pools: "))
    try:
        import threadpoolctl  # noqa: F401
    except ImportError:
        assert "threadpoolctl not installed" in pools
    else:
        # inside the bench every BLAS/OpenMP pool runs one thread, whatever the environment said
        listed = pools.split("threadpoolctl: ", 1)[1].split(", ")
        assert listed and all(p.split()[-1] == "1" for p in listed), pools


def test_component_rows_report_a_missing_module_and_a_failing_child():
    from tasai.bench import latency
    assert latency.component_rows("latency_no_such_module")["skipped"].startswith("skipped: ")
    out = latency.run(latency.Protocol(components=["latency_no_such_module"]), [0], lambda msg: None)
    assert out.runs == [] and "latency_no_such_module" in out.skipped


def test_paper_figure_sits_on_the_run_mean_row():
    from tasai.bench import latency
    from tasai.bench.latency_discovery import PAPER_MS
    assert latency.PAPER["enhanced Log-GP run mean per suggestion (300-point run, refits included)"] == {"ms": PAPER_MS}
    assert not any(k.startswith("enhanced Log-GP suggestion") for k in latency.PAPER)
