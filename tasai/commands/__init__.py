"""The subcommands of the ``tasai`` CLI (one module each, with ``register(subparsers)``) and what they share."""
from __future__ import annotations

import os
from pathlib import Path


def check_output_path(path: str | os.PathLike, key: str) -> Path:
    """An output file the user named (``--plot``, ``--json``): fail early, in one line naming the option,
    if it cannot be written - before any work is done."""
    from tasai.errors import UsageError
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise UsageError(f"{key}: {path} is a directory; give a file name")
    if not parent.is_dir():
        raise UsageError(f"{key}: cannot write {path}: the directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise UsageError(f"{key}: cannot write {path}: the directory {parent} is not writable")
    return p
