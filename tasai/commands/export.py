"""``tasai export DIR --nexus [FILE]``: write a run folder's data in a facility format.

``--nexus`` writes the NeXus NXtas file (:mod:`tasai.data.nexus`) from the folder's log and summary: to
``DIR/run.nxs`` by default (the file a run keeps current), or to FILE.  Works on a finished run and on an
interrupted one (then without the summary, status "running")."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("export", help="write a run folder's data as NeXus NXtas (--nexus [FILE])")
    p.add_argument("folder", help="run folder")
    p.add_argument("--nexus", nargs="?", const="", metavar="FILE",
                   help="write NXtas (default FILE: DIR/run.nxs)")
    p.set_defaults(func=run)


def run(args) -> int:
    from tasai.errors import UsageError
    from tasai.data.nexus import export_run
    if args.nexus is None:
        raise UsageError("export: choose a format: --nexus [FILE] (NeXus NXtas)")
    path, n, complete = export_run(args.folder, args.nexus or None)
    print(f"wrote {path}: NXtas, {n} points, {'complete' if complete else 'run not finished (no summary)'}")
    return 0
