"""``tasai plugins [--kind K] [--json]``: list installed plugins by kind."""
from __future__ import annotations

import json

from tasai.specs import KINDS


def register(sub) -> None:
    p = sub.add_parser("plugins", help="list installed plugins (built-in and third-party)")
    p.add_argument("--kind", choices=KINDS, help="only this kind")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def run(args) -> int:
    from tasai.plugins import Registry
    reg = Registry()
    rows = reg.as_json(args.kind)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    kinds = [args.kind] if args.kind else list(KINDS)
    for k in kinds:
        sel = [r for r in rows if r["kind"] == k]
        print(f"{k} ({len(sel)})")
        for r in sel:
            print(f"  {r['name']:<24} {r['distribution']} {r['version']:<8} {r['summary']}")
            if args.kind:   # one kind asked for: its plugins' options too
                for o, d in (r.get("options") or {}).items():
                    dflt = "required" if d.get("required") else json.dumps(d["default"])
                    print(f"      {o} = {dflt}" + (f"   # {d['description']}" if d["description"] else ""))
    return 0
