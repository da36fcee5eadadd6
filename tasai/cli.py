"""The ``tasai`` command line.  Each subcommand lives in its own module under :mod:`tasai.commands`
with a ``register(subparsers)`` function.  Every ordinary mishap ends in one line on stderr and an exit
status (the table is in :mod:`tasai.errors` and the README): usage and config errors 2, an unreachable
host 3, Ctrl-C 130.  ``TASAI_TRACEBACK=1`` shows the traceback as well (for bug reports)."""
from __future__ import annotations

import argparse
import importlib
import sys

from tasai.errors import TasaiError, UsageError

#: subcommand modules, in help order
COMMANDS = ("run", "resume", "fit", "data", "export", "plugins", "schema", "preview", "resolution", "report", "bench",
            "instrument", "auditor", "watch", "magnet", "ariane")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse usage errors: one line, exit 2
        self.print_usage(sys.stderr)
        _usage_exit(f"{self.prog}: error: {message}")


def _usage_exit(msg: str):
    print(msg, file=sys.stderr)
    raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    from tasai import __version__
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


def _one_line_plugin_warnings() -> None:
    """A skipped plugin (:class:`tasai.errors.PluginWarning`) is one line on stderr, ``tasai: warning: ...``
    (not Python's two-line ``file:line: UserWarning`` with the source line); other warnings keep their form."""
    import warnings
    from tasai.errors import PluginWarning
    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if isinstance(category, type) and issubclass(category, PluginWarning):
            print(f"tasai: warning: {message}", file=file or sys.stderr, flush=True)
            return
        shown(message, category, filename, lineno, file, line)
    warnings.showwarning = show


def entry() -> None:
    """The ``tasai`` program (console script and ``python -m tasai``): :func:`main`, then the exit.

    After an interrupt (exit 130 / 143: the run log is closed and fsynced, the one line printed) the process
    ends with ``os._exit`` instead of a normal interpreter shutdown: a zenoh reply or callback still in flight
    from the interrupted query would otherwise reach Python from one of zenoh's Rust threads while the
    interpreter finalises; the thread is then unwound by force (``pthread_exit``) through Rust frames, and
    libgcc prints ``FATAL: exception not rethrown`` after the clean line and aborts (seen in 3 of ~30 double
    SIGTERMs).  Nothing is lost: the standard streams are flushed first, and no run file is open any more."""
    import os
    rc = main()
    from tasai import interrupt
    if interrupt.was_interrupted():
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:
                pass
        os._exit(rc)
    raise SystemExit(rc)


def main(argv: list[str] | None = None) -> int:
    from tasai import interrupt
    _one_line_plugin_warnings()
    with interrupt.handling():
        try:
            return _main(argv)
        except KeyboardInterrupt:   # while parsing or importing, before a command took over
            return _interrupted(None)


def _main(argv: list[str] | None) -> int:
    import os
    from tasai import interrupt
    from tasai.errors import Interrupted, TasaiError, TransportError
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv:
        argv = ["run"]  # the main job: the built-in pilot
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    debug = os.environ.get("TASAI_TRACEBACK", "") not in ("", "0")
    try:
        rc = args.func(args)
        sys.stdout.flush()          # inside the handlers below: a closed pipe is reported here, not at exit
    except KeyboardInterrupt as exc:
        return _interrupted(exc if isinstance(exc, Interrupted) else None)
    except BrokenPipeError:
        # the reader went away (e.g. `tasai plugins | head`): no traceback, and none at interpreter exit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except (TasaiError, OSError) as exc:
        if interrupt.requested():   # a failure caused by the interrupt itself (e.g. a cut-off query)
            return _interrupted(None)
        if debug:
            import traceback
            traceback.print_exc()
        if isinstance(exc, UsageError):
            print(f"tasai: error: {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, TransportError):
            print(f"tasai: error: {exc}", file=sys.stderr)
            return 3
        if isinstance(exc, OSError) and not isinstance(exc, TasaiError):
            where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
            print(f"tasai: error: {where}{exc.strerror or exc}", file=sys.stderr)
            return 1
        print(f"tasai: error: {exc}", file=sys.stderr)
        return 1
    except BaseException:
        if interrupt.requested() and not debug:
            return _interrupted(None)
        raise
    return int(rc or 0)


def _interrupted(exc) -> int:
    """One line for an interrupt; the status is 128 + the signal (130 for Ctrl-C)."""
    from tasai import interrupt
    if exc is not None:
        print(f"tasai: {exc}", file=sys.stderr)
        return exc.status
    print(f"tasai: interrupted ({interrupt.signal_name()})", file=sys.stderr)
    return interrupt.exit_status()
