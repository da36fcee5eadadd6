"""``tasai export DIR --nexus [FILE]`` and ``tasai export --data FILE... --nexus FILE``: write data in a
facility format.

``--nexus`` writes the NeXus NXtas file (:mod:`tasai.data.nexus`) from a run folder's log and summary: to
``DIR/run.nxs`` by default (the file a run keeps current), or to FILE.  Works on a finished run and on an
interrupted one (then without the summary, status "running").

``--data FILE...`` converts facility scan files (SPICE, ILL, NICOS, NIST ICE/ICP; several files or a
folder) into one NXtas file: (h, k, l, E) as recorded, the raw counts, each point's monitor and count time,
the intensity normalised to the files' shared preset (``--norm CHANNEL[:VALUE]`` chooses another) with its
unit and the NXmonitor's mode and preset, the instrument, lattice and UB of the first file."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("export", help="write a run folder's data, or facility files (--data), as NeXus NXtas")
    p.add_argument("folder", nargs="?", help="run folder")
    p.add_argument("--nexus", nargs="?", const="", metavar="FILE",
                   help="write NXtas (default FILE: DIR/run.nxs)")
    p.add_argument("--data", nargs="+", metavar="FILE", help="facility data files or folders to convert")
    p.add_argument("--norm", metavar="CHANNEL[:VALUE]", help="with --data: the normalisation (default: the preset "
                                                             "the files name)")
    p.set_defaults(func=run)


def run(args) -> int:
    from tasai.errors import UsageError
    if args.nexus is None:
        raise UsageError("export: choose a format: --nexus [FILE] (NeXus NXtas)")
    if args.data:
        from tasai.data.nexus import export_data
        if args.folder:
            raise UsageError("export: give a run folder or --data FILE..., not both")
        if not args.nexus:
            raise UsageError("export --data: name the NXtas file to write: --nexus FILE")
        path, ps, notes = export_data(args.data, args.nexus, norm=args.norm)
        print(f"wrote {path}: NXtas, {len(ps)} points from {len(ps.files)} file{'s' if len(ps.files) != 1 else ''} "
              f"({ps.format}); intensity in {ps.unit}" + "".join(f"; {n}" for n in ps.notes[1:] + notes))
        return 0
    if not args.folder:
        raise UsageError("export: name a run folder (or convert facility files with --data FILE... --nexus FILE)")
    from tasai.data.nexus import export_run
    path, n, complete = export_run(args.folder, args.nexus or None)
    print(f"wrote {path}: NXtas, {n} points, {'complete' if complete else 'run not finished (no summary)'}")
    return 0
