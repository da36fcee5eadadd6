"""``tasai bench NAME [--seeds 0-4] [--json FILE] [--plot FILE] [--set key=value ...]`` and
``tasai bench table [--results DIR] [--readme FILE] [--check]`` (README's benchmark table from the committed
results)."""
from __future__ import annotations

import sys


def register(sub) -> None:
    from tasai.bench import BENCHMARKS
    names = [*BENCHMARKS, "table"]
    p = sub.add_parser("bench", help="run one of the paper's benchmarks, the paper's numbers beside "
                                     "(or 'table': README's benchmark table from benchmarks/results/)")
    p.add_argument("name", choices=names, metavar="NAME", help=", ".join(names))
    p.add_argument("--seeds", default="0-4", help="seed list, e.g. 0-4 or 0,3 (default 0-4)")
    p.add_argument("--json", metavar="FILE", help="write the full result JSON")
    p.add_argument("--plot", metavar="FILE", help="write a figure")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a protocol parameter")
    p.add_argument("--workers", type=int, metavar="N",
                   help="run the seeds in N local worker processes, BLAS pinned to one thread each (default 1: "
                        "serial); the results are the serial run's but for timings")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the seeds on a Dask distributed cluster, e.g. tcp://host:8786 (extra 'dask'; the "
                        "workers must run the same tasai)")
    p.add_argument("--results", metavar="DIR", help="table: the results folder (default benchmarks/results)")
    p.add_argument("--readme", metavar="FILE", help="table: the README to update (default README.md)")
    p.add_argument("--check", action="store_true",
                   help="table: do not write; exit 1 when the README's table differs from the results")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.name == "table":
        from tasai.bench.table import table_command
        return table_command(args.results, args.readme, args.check)
    from tasai.bench import dump_json, format_table, parse_seeds, run_benchmark
    seeds = parse_seeds(args.seeds)
    quiet = getattr(args, "quiet", False)
    progress = (lambda m: None) if quiet else (lambda m: print(f"  .. {m}", file=sys.stderr, flush=True))
    mod, out, doc = run_benchmark(args.name, seeds, args.set, progress, json_path=args.json,
                                  workers=args.workers, scheduler=args.scheduler)
    print(format_table(args.name, out, doc["summary"], doc["paper"]))
    if args.json:
        dump_json(doc, args.json)
    if args.plot:
        if hasattr(mod, "plot"):
            mod.plot(doc, args.plot)
        else:
            print(f"note: benchmark {args.name} has no plot", file=sys.stderr)
    return 0
