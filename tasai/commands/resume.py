"""``tasai resume DIR``: continue an interrupted run from its log, losing and repeating nothing."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("resume", help="continue an interrupted run from its folder")
    p.add_argument("folder")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from tasai.run.controller import resume_experiment
    from tasai.commands.run import check_refused, print_summary, progress_printer
    progress = progress_printer(args.quiet)
    try:
        res = resume_experiment(args.folder, progress=progress)
    finally:
        progress.close()
    print_summary(res.summary, res.folder)
    check_refused(res.summary, res.folder)
    return 0
