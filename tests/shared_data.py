"""Where the shared real data is: ``$TASAI_SHARED_DATA``, else the first ``shared/data`` beside the checkout or
beside one of its parents (CI: ``../shared/data`` next to the clone; a worktree: ``../../shared/data``).

Tests of the large real data sets are marked ``realdata`` (their own CI step); they skip when the folder
is missing, unless ``TASAI_REQUIRE_SHARED_DATA=1`` (CI) makes that a failure."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def shared_data() -> Path | None:
    env = os.environ.get("TASAI_SHARED_DATA")
    if env:
        return Path(env)
    for base in (ROOT, *ROOT.parents):
        cand = base / "shared" / "data"
        if cand.is_dir() and base != ROOT:
            return cand
    return None


def require(*parts: str) -> Path:
    """The shared-data path ``parts`` (skip, or fail under TASAI_REQUIRE_SHARED_DATA=1, when it is missing)."""
    base = shared_data()
    path = base.joinpath(*parts) if base is not None else None
    if path is None or not path.exists():
        msg = f"shared data {'/'.join(parts)} not found (looked for shared/data beside {ROOT} and its parents)"
        if os.environ.get("TASAI_REQUIRE_SHARED_DATA", "") not in ("", "0"):
            pytest.fail(msg)
        pytest.skip(msg)
    return path
