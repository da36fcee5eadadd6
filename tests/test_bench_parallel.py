"""Seeds in parallel (issue 29 item 5): serial, ``--workers 2`` and a Dask ``LocalCluster`` give the same
result document in every figure but the timings; workers pin BLAS; unsupported requests are errors."""
from __future__ import annotations

import pytest

from tasai.bench import run_benchmark
from tasai.errors import UsageError

#: the cheapest bench that runs the real loop: trap, N = 8 (the none row abstains after the seeds)
BENCH, SEEDS, SET = "trap", [0, 1], ['policies=["none","max_disagreement"]']


def _figures(doc: dict) -> dict:
    from tasai.bench.parallel import figures
    return figures(doc)


@pytest.mark.slow      # 24 s at load 3, 41-64 s at load 7-9 on the shared 2-core machine: over the 30 s budget
def test_serial_workers_and_dask_agree_in_every_figure():
    distributed = pytest.importorskip("distributed")
    _, _, serial = run_benchmark(BENCH, SEEDS, SET)
    _, _, pooled = run_benchmark(BENCH, SEEDS, SET, workers=2)
    assert pooled["provenance"]["seeds_run"]["workers"] == 2
    assert "--workers 2" in pooled["provenance"]["command"]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=50) as cluster:
        _, _, dask = run_benchmark(BENCH, SEEDS, SET, scheduler=cluster.scheduler_address)
    assert dask["provenance"]["seeds_run"]["mode"] == "dask distributed"
    ref = _figures(serial)
    assert [(r["policy"], r["seed"]) for r in ref["runs"]] == [(p, s) for p in ("none", "max_disagreement")
                                                                for s in SEEDS]
    assert _figures(pooled) == ref
    assert _figures(dask) == ref


def test_two_workers_agree_with_serial():
    """The default suite's share of the check above: one run per worker (trap, max_disagreement, seeds 0-1)."""
    sset = ['policies=["max_disagreement"]']
    _, _, serial = run_benchmark(BENCH, [0, 1], sset)
    _, _, pooled = run_benchmark(BENCH, [0, 1], sset, workers=2)
    assert pooled["provenance"]["seeds_run"]["workers"] == 2
    assert _figures(pooled) == _figures(serial)


def test_workers_pin_blas_to_one_thread():
    pytest.importorskip("threadpoolctl")
    from tasai.bench import parallel
    with parallel.using(parallel.make_pool(workers=2)) as pool:
        got = list(pool.map([(parallel.blas_threads, ())] * 2))
    assert got == [1, 1]


def test_a_bench_without_parallel_seeds_says_so():
    with pytest.raises(UsageError, match="runs its seeds in one process"):
        run_benchmark("scheduling", [0], [], workers=2)
    with pytest.raises(UsageError, match="exclude each other"):
        run_benchmark("trap", [0], [], workers=2, scheduler="tcp://127.0.0.1:1")


def test_missing_dask_is_a_clear_error(monkeypatch):
    import builtins
    real = builtins.__import__

    def no_distributed(name, *a, **k):
        if name == "distributed" or name.startswith("distributed."):
            raise ImportError("No module named 'distributed'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_distributed)
    from tasai.bench import parallel
    with pytest.raises(UsageError, match=r"tasai\[dask\]"):
        parallel.make_pool(scheduler="tcp://127.0.0.1:1")
