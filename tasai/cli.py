"""The ``tasai`` command line.  Each subcommand lives in its own module under :mod:`tasai.commands`
with a ``register(subparsers)`` function; usage and config errors exit 2 with one line, no traceback."""
from __future__ import annotations

import argparse
import importlib
import sys

from .errors import TasaiError, UsageError

#: subcommand modules, in help order
COMMANDS = ("run", "resume", "fit", "export", "plugins", "schema", "preview", "resolution", "report", "bench",
            "instrument", "auditor", "watch")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse usage errors: one line, exit 2
        self.print_usage(sys.stderr)
        _usage_exit(f"{self.prog}: error: {message}")


def _usage_exit(msg: str):
    print(msg, file=sys.stderr)
    raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    p = _Parser(prog="tasai", description="Autonomous triple-axis spin-wave experiments.")
    p.add_argument("--version", action="version", version=f"tasai {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"tasai.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"tasai.commands.{name}":
                continue
            raise
        mod.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv:
        argv = ["run"]  # the main job: the built-in pilot
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
        sys.stdout.flush()          # inside the handlers below: a closed pipe is reported here, not at exit
    except UsageError as exc:
        print(f"tasai: error: {exc}", file=sys.stderr)
        return 2
    except TasaiError as exc:       # a run that failed on purpose-built grounds (e.g. a lost instrument): one line
        print(f"tasai: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("tasai: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (e.g. `tasai plugins | head`): no traceback, and none at interpreter exit
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    return int(rc or 0)
