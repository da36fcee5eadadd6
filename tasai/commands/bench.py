"""``tasai bench NAME [--seeds 0-4] [--json FILE] [--plot FILE] [--set key=value ...]``."""
from __future__ import annotations

import sys


def register(sub) -> None:
    from ..bench import BENCHMARKS
    p = sub.add_parser("bench", help="run one of the paper's benchmarks, the paper's numbers beside")
    p.add_argument("name", choices=list(BENCHMARKS), metavar="NAME", help=", ".join(BENCHMARKS))
    p.add_argument("--seeds", default="0-4", help="seed list, e.g. 0-4 or 0,3 (default 0-4)")
    p.add_argument("--json", metavar="FILE", help="write the full result JSON")
    p.add_argument("--plot", metavar="FILE", help="write a figure")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a protocol parameter")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..bench import dump_json, format_table, parse_seeds, run_benchmark
    seeds = parse_seeds(args.seeds)
    quiet = getattr(args, "quiet", False)
    progress = (lambda m: None) if quiet else (lambda m: print(f"  .. {m}", file=sys.stderr, flush=True))
    mod, out, doc = run_benchmark(args.name, seeds, args.set, progress)
    print(format_table(args.name, out, doc["summary"], doc["paper"]))
    if args.json:
        dump_json(doc, args.json)
    if args.plot:
        if hasattr(mod, "plot"):
            mod.plot(doc, args.plot)
        else:
            print(f"note: benchmark {args.name} has no plot", file=sys.stderr)
    return 0
