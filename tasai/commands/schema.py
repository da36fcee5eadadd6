"""``tasai schema NAME``: print a message or config JSON Schema."""
from __future__ import annotations

import json

from tasai.schemas import SCHEMA_NAMES


def register(sub) -> None:
    p = sub.add_parser("schema", help="print the JSON Schema of a wire message or of the experiment config")
    p.add_argument("name", nargs="?", help=f"one of: {', '.join(SCHEMA_NAMES)}")
    p.add_argument("--list", action="store_true", help="list schema names")
    p.set_defaults(func=run)


def run(args) -> int:
    from tasai.errors import UsageError
    from tasai.schemas import schema
    if args.list or not args.name:
        if not args.list:
            raise UsageError(f"schema: give a NAME, one of: {', '.join(SCHEMA_NAMES)}")
        print("\n".join(SCHEMA_NAMES))
        return 0
    print(json.dumps(schema(args.name), indent=2))
    return 0
