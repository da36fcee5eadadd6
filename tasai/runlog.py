"""The durable run log.

A run folder holds

* ``config.json``   the resolved configuration (and ``config.toml``, the text it came from, if any);
* ``log.jsonl``     append-only records ``{"kind": ..., "data": ...}``: every request before it is sent,
                    every measurement or refusal as it arrives, audit decisions and run events.  Each
                    line is flushed and fsynced before anything acts on it;
* ``checkpoints/``  a JSON snapshot at every phase boundary;
* ``seed_data.json`` the points imported with ``tasai run --seed-data FILE`` (written with the folder; a
                    resumed run takes them from here);
* ``summary.json``  written (atomically) at the end, and refreshed at checkpoints;
* ``run.nxs``       the NeXus NXtas file of the measurements, kept current by an observer
                    (:class:`tasai.nexus.NexusObserver`) and completed with the summary.

Observers (``RunLog.observe(obj)``) see every appended record (``obj.record(kind, data)``, after it is
durable) and the summary (``obj.on_summary(summary)``, after it is written); they derive files from the log
and must never fail the run.

A run killed at any point is resumed by *replay*: the controller runs again from the start with the same
seed, and every request whose record is already in the log takes the logged measurement instead of
counting again.  Planning is deterministic given the data, so the resumed run makes exactly the choices
the killed one did; nothing is lost or measured twice.  A torn last line (killed mid-write) is dropped.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

from .errors import UsageError

LOG = "log.jsonl"
CONFIG = "config.json"
SUMMARY = "summary.json"
KINDS = ("request", "measurement", "refusal", "audit", "event")


def atomic_write(path: Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=str(path.parent))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        dfd = os.open(str(path.parent), os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def read_records(folder: Path) -> list[dict[str, Any]]:
    """All complete records of a run log, in order (a torn trailing line is ignored)."""
    path = Path(folder) / LOG
    if not path.exists():
        return []
    out = []
    with open(path, "rb") as f:
        data = f.read()
    for raw in data.split(b"\n"):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw)
        except json.JSONDecodeError:
            break  # torn last line
        out.append(rec)
    return out


class RunLog:
    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self._f = None
        self.observers: list[Any] = []

    def observe(self, observer: Any) -> None:
        """Tell ``observer`` about every record appended (and the summary) from now on."""
        self.observers.append(observer)

    # ------------------------------------------------------------------ creation
    @classmethod
    def create(cls, folder: str | Path, config: dict[str, Any], config_text: str | None = None,
               exist_ok: bool = False, files: dict[str, str] | None = None) -> "RunLog":
        """Create a run folder atomically: it appears complete (with its config and ``files``, name -> text,
        e.g. the imported seed data) or not at all."""
        folder = Path(folder)
        if folder.exists() and any(folder.iterdir()):
            if not exist_ok:
                raise UsageError(f"--out: run folder {folder} already exists and is not empty "
                                 f"(use `tasai resume {folder}` to continue it, or choose another folder)")
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=str(folder.parent)))
        # key order is meaningful (e.g. the order of a model's parameters): never sort the config's keys
        atomic_write(tmp / CONFIG, json.dumps(config, indent=2, default=_json_default))
        if config_text is not None:
            atomic_write(tmp / "config.toml", config_text)
        for name, text in (files or {}).items():
            atomic_write(tmp / name, text)
        (tmp / LOG).touch()
        (tmp / "checkpoints").mkdir()
        if folder.exists():
            folder.rmdir()
        os.replace(tmp, folder)
        return cls(folder)

    @classmethod
    def open(cls, folder: str | Path) -> "RunLog":
        folder = Path(folder)
        if not (folder / CONFIG).is_file():
            raise UsageError(f"{folder}: not a tasai run folder (no {CONFIG})")
        log = cls(folder)
        log._repair()
        return log

    def _repair(self) -> None:
        """Drop a torn trailing line so appends start on a record boundary."""
        path = self.folder / LOG
        if not path.exists():
            path.touch()
            return
        data = path.read_bytes()
        if not data or data.endswith(b"\n"):
            return
        cut = data.rfind(b"\n") + 1
        with open(path, "r+b") as f:
            f.truncate(cut)
            f.flush()
            os.fsync(f.fileno())

    def config(self) -> dict[str, Any]:
        return json.loads((self.folder / CONFIG).read_text())

    # ------------------------------------------------------------------ appending
    def append(self, kind: str, data: dict[str, Any]) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown record kind {kind!r}")
        if self._f is None:
            self._f = open(self.folder / LOG, "a", buffering=1)
        self._f.write(json.dumps({"kind": kind, "data": data}, sort_keys=True, default=_json_default) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())
        for obs in self.observers:
            obs.record(kind, data)

    def records(self) -> list[dict[str, Any]]:
        return read_records(self.folder)

    def iter_kind(self, kind: str) -> Iterator[dict[str, Any]]:
        for r in self.records():
            if r["kind"] == kind:
                yield r["data"]

    def checkpoint(self, name: str, payload: dict[str, Any]) -> Path:
        n = len(list((self.folder / "checkpoints").glob("*.json")))
        path = self.folder / "checkpoints" / f"{n:03d}-{name}.json"
        atomic_write(path, json.dumps(payload, indent=2, sort_keys=True, default=_json_default))
        return path

    def write_summary(self, summary: dict[str, Any]) -> None:
        atomic_write(self.folder / SUMMARY, json.dumps(summary, indent=2, sort_keys=True, default=_json_default))
        for obs in self.observers:
            obs.on_summary(summary)

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
        for obs in self.observers:
            if hasattr(obs, "close"):
                obs.close()


def _json_default(o: Any):
    import numpy as np
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "model_dump"):
        return o.model_dump(mode="json")
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
