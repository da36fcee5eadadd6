"""The durable run log.

A run folder holds

* ``config.json``   the configuration as given (file + overrides; ``config.toml``: the resolved one, as TOML);
* ``log.jsonl``     append-only records ``{"kind": ..., "data": ..., "n": ..., "crc32": ...}``: every request
                    before it is sent, every measurement or refusal as it arrives, audit decisions and run
                    events.  Each line carries its record number and a CRC-32 of its canonical JSON, and is
                    flushed and fsynced before anything acts on it (an interrupt waits for the whole line);
                    one process at a time appends (an exclusive lock on the file);
* ``checkpoints/``  a JSON snapshot at every phase boundary;
* ``seed_data.json`` the points imported with ``tasai run --seed-data FILE`` (written with the folder; a
                    resumed run takes them from here);
* ``summary.json``  written (atomically) at the end;
* ``run.nxs``       the NeXus NXtas file of the measurements, kept current by an observer
                    (:class:`tasai.data.nexus.NexusObserver`) and completed with the summary.

Observers (``RunLog.observe(obj)``) see every appended record (``obj.record(kind, data)``, after it is
durable) and the summary (``obj.on_summary(summary)``, after it is written); they derive files from the log
and must never fail the run.

A run killed at any point is resumed by *replay*: the controller runs again from the start with the same
seed, and every request whose record is already in the log takes the logged measurement instead of
counting again.  Planning is deterministic given the data, so the resumed run makes exactly the choices
the killed one did; nothing is lost or measured twice.

Before a resume the whole log is verified (:func:`verify_log`): a torn last line (killed mid-write) is
dropped - or completed, when only its newline is missing - and the repair is reported; any other bad line
(altered, missing, repeated or out of order) is refused with its line number (:class:`CorruptLogError`,
exit status 2), never skipped.
"""
from __future__ import annotations

import json
import math
import os
import re
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from tasai.errors import TasaiError, UsageError
from tasai.interrupt import deferred

LOG = "log.jsonl"
CONFIG = "config.json"
SUMMARY = "summary.json"
SEED_DATA = "seed_data.json"
KINDS = ("request", "measurement", "refusal", "audit", "event")


def umask() -> int:
    """The process's umask (read without changing it for more than an instant)."""
    with _UMASK_LOCK:
        m = os.umask(0o022)
        os.umask(m)
    return m


_UMASK_LOCK = __import__("threading").Lock()
#: the mode of a file that must stay its owner's (credentials, keys): pass it as ``atomic_write(mode=...)``
PRIVATE = 0o600


def file_mode() -> int:
    """The mode a new file gets from ``open()`` under the current umask (0o666 & ~umask): run folders follow
    the umask, so a group sharing beam time reads its data when its umask says so (a temporary file from
    :mod:`tempfile` would be 0600 and its folder 0700 whatever the umask)."""
    return 0o666 & ~umask()


def dir_mode() -> int:
    return 0o777 & ~umask()


def atomic_write(path: Path, data: str | bytes, durable: bool = True, mode: int | None = None) -> None:
    """Write ``data`` to ``path`` by rename: readers see the old file or the new one, never a partial one.
    ``durable`` also fsyncs the file and its folder (survives a power cut, not only a killed process);
    ``mode`` sets the file's permissions (None: what the umask gives a new file, :func:`file_mode`; pass
    :data:`PRIVATE` for credentials).  An ``OSError`` (a full disk, a read-only folder) names ``path``, never
    the temporary file."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=str(path.parent))
    except OSError as exc:
        raise _named(exc, path) from None
    try:
        with os.fdopen(fd, "wb" if isinstance(data, bytes) else "w") as f:
            f.write(data)
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.chmod(tmp, file_mode() if mode is None else mode)
        os.replace(tmp, path)
        if durable:
            dfd = os.open(str(path.parent), os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError):
            raise _named(exc, path) from None
        raise


class RunFolderError(TasaiError):
    """A run folder that cannot be created (a read-only or missing parent, a full disk): exit status 1."""


def _named(exc: OSError, path: Path) -> OSError:
    """``exc`` about ``path`` (the file the user knows) instead of an internal temporary file or none."""
    if exc.errno is None:
        return exc
    return type(exc)(exc.errno, exc.strerror or str(exc), str(path))


# ---------------------------------------------------------------------------------------------- records
#
# One record per line: the canonical JSON of {"data": ..., "kind": ..., "n": N} (keys sorted), with
# ``, "crc32": "xxxxxxxx"`` inserted before its closing brace - the CRC-32 of exactly those canonical bytes.
# ``n`` is the record's index in the log (0, 1, 2, ...), so a lost, repeated or reordered line is detected
# as well as an altered one.  Logs written before checksums existed (records {"kind", "data"} only) are
# still read: such lines are accepted before the first checksummed record (their JSON form is checked).

_CRC_TAIL = re.compile(rb', "crc32": "([0-9a-f]{8})"\}$')


class CorruptLogError(UsageError):
    """The run log fails verification somewhere other than a torn last line."""

    def __init__(self, path: Path, line: int, why: str):
        self.path, self.line, self.why = path, line, why
        super().__init__(f"{path}: line {line}: {why}; refusing to use this log (restore it from a backup, "
                         f"or start a new run)")


def encode_record(kind: str, data: dict[str, Any], n: int) -> bytes:
    """The log line (with its trailing newline) of record number ``n``."""
    body = json.dumps({"data": data, "kind": kind, "n": int(n)}, sort_keys=True,
                      default=_json_default).encode()
    return body[:-1] + b', "crc32": "%08x"}\n' % (zlib.crc32(body) & 0xFFFFFFFF)


@dataclass
class LogCheck:
    """The result of verifying a run log: its records and where each one is."""
    records: list[dict[str, Any]] = field(default_factory=list)   # {"kind", "data"} in order
    lines: list[int] = field(default_factory=list)                # 1-based line number of each record
    legacy: int = 0                                               # records without a checksum (older tasai)
    torn: bytes | None = None                                     # an unfinished last line (killed mid-write)
    torn_line: int | None = None
    torn_record: dict[str, Any] | None = None                     # ... that is complete but for its newline
    torn_legacy: bool = False
    size: int = 0                                                 # bytes of the verified part


def _decode_line(raw: bytes, index: int, allow_legacy: bool) -> tuple[dict[str, Any] | None, str | None, bool]:
    """``(record, error, legacy)`` of one line (without its newline)."""
    m = _CRC_TAIL.search(raw)
    if m is not None:
        body = raw[: m.start()] + b"}"
        if "%08x" % (zlib.crc32(body) & 0xFFFFFFFF) != m.group(1).decode():
            return None, "checksum mismatch (the line was altered or partly overwritten)", False
        try:
            rec = json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:  # pragma: no cover - a matching CRC
            return None, f"not valid JSON ({exc})", False
        if not isinstance(rec, dict) or set(rec) != {"data", "kind", "n"}:
            return None, "not a run-log record", False
        if rec["n"] != index:
            return None, (f"record number {rec['n']} where {index} was expected (a record is missing, "
                          f"repeated or out of order)"), False
        legacy = False
    else:
        try:
            rec = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            return None, f"not valid JSON ({exc.__class__.__name__}: {exc})", False
        if not isinstance(rec, dict) or set(rec) != {"data", "kind"}:
            return None, "no checksum (crc32) and not a run-log record", False
        if not allow_legacy:
            return None, "record without a checksum after checksummed records", False
        legacy = True
    if rec["kind"] not in KINDS or not isinstance(rec["data"], dict):
        return None, f"unknown record kind {rec.get('kind')!r}", legacy
    if rec["kind"] in _FINITE_KINDS:
        bad = _non_finite(rec["data"])
        if bad:
            return None, (f"the {rec['kind']} record holds a non-finite number ({bad}): no instrument measures "
                          f"that, and a fit on it cannot be resumed"), legacy
    return {"kind": rec["kind"], "data": rec["data"]}, None, legacy


_FINITE_KINDS = ("measurement", "request")


def _non_finite(obj: Any, where: str = "") -> str | None:
    """Where a NaN or infinity sits in a decoded record (None if every number is finite)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return f"{where or 'value'} = {obj}"
    if isinstance(obj, dict):
        for k, v in obj.items():
            r = _non_finite(v, f"{where}.{k}" if where else str(k))
            if r:
                return r
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            r = _non_finite(v, f"{where}[{i}]")
            if r:
                return r
    return None


def verify_log(folder: str | Path) -> LogCheck:
    """Verify every line of ``folder/log.jsonl``.  An unfinished last line (no newline: the writer was
    killed mid-write) or a tail of NUL bytes is reported as ``torn``, not an error; any other bad line
    raises :class:`CorruptLogError` naming it."""
    path = Path(folder) / LOG
    out = LogCheck()
    if not path.exists():
        return out
    data = path.read_bytes()
    pos, line_no = 0, 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        line_no += 1
        if nl < 0 or not data[pos:].rstrip(b"\x00\n"):
            # the tail: no newline (unfinished write), or only NUL bytes (a write lost in a crash)
            tail = data[pos:]
            rec, legacy = None, False
            if nl < 0 and tail.strip(b"\x00"):
                rec, _, legacy = _decode_line(tail, len(out.records), out.legacy == len(out.records))
            out.torn, out.torn_line, out.torn_record, out.torn_legacy = tail, line_no, rec, legacy
            break
        raw = data[pos:nl]
        rec, err, legacy = _decode_line(raw, len(out.records), out.legacy == len(out.records))
        if err is not None:
            raise CorruptLogError(path, line_no, err)
        out.records.append(rec)
        out.lines.append(line_no)
        out.legacy += int(legacy)
        pos = nl + 1
        out.size = pos
    return out


def check_consistency(folder: str | Path, chk: LogCheck) -> None:
    """What a replay needs beyond intact lines: one request per id, at most one answer (measurement or refusal)
    per request and only to a request logged before it (or to a point of ``seed_data.json``), and no fewer measurements than any checkpoint or the
    summary of the folder recorded (else the log was truncated or emptied).  Raises :class:`CorruptLogError`."""
    folder = Path(folder)
    path = folder / LOG
    recs, lines = list(chk.records), list(chk.lines)
    if chk.torn_record is not None:
        recs.append(chk.torn_record)
        lines.append(chk.torn_line)
    req_at: dict[str, int] = {}
    ans_at: dict[str, int] = {}
    imported: set[str] = set()      # points of seed_data.json are logged as measurements, never requested
    if (folder / SEED_DATA).is_file():
        try:
            imported = {m["request_id"] for m in json.loads((folder / SEED_DATA).read_text())["measurements"]}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CorruptLogError(folder / SEED_DATA, 1, f"unreadable ({exc})") from None
    for r, line in zip(recs, lines):
        d = r["data"]
        if r["kind"] == "request":
            rid = d.get("id")
            if rid in req_at:
                raise CorruptLogError(path, line, f"request {rid!r} is logged twice (first at line {req_at[rid]})")
            req_at[rid] = line
        elif r["kind"] in ("measurement", "refusal"):
            rid = d.get("request_id")
            if rid in ans_at:
                raise CorruptLogError(path, line, f"a second answer to request {rid!r} (the first is at line "
                                                  f"{ans_at[rid]}): it was measured twice")
            if rid not in req_at and not (r["kind"] == "measurement" and rid in imported):
                raise CorruptLogError(path, line, f"an answer to request {rid!r}, which is not logged before it")
            ans_at[rid] = line
    n_meas = sum(r["kind"] == "measurement" for r in recs)
    for p in sorted((folder / "checkpoints").glob("*.json")) + [folder / SUMMARY]:
        try:
            n = int(json.loads(p.read_text()).get("n_measurements", 0))
        except (OSError, ValueError, AttributeError, TypeError):
            continue
        if n > n_meas:
            raise CorruptLogError(path, (lines[-1] if lines else 0) + 1,
                                  f"the log holds {n_meas} measurements but {p.relative_to(folder)} was written "
                                  f"after {n}: records are missing from the log (it was truncated or emptied)")


def read_records(folder: Path) -> list[dict[str, Any]]:
    """All verified records of a run log, in order, as ``{"kind", "data"}`` (an unfinished last line is
    ignored; a corrupt line elsewhere raises :class:`CorruptLogError`)."""
    return verify_log(folder).records


class RunLog:
    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self._f = None
        self._n = 0                         # number of the next record
        self.check: LogCheck | None = None  # what open() verified
        self.notes: list[str] = []          # what open() repaired or found, for the user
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
        tmp = None
        up = folder.parent
        while not up.exists() and up != up.parent:
            up = up.parent
        if up.exists() and not up.is_dir():
            raise RunFolderError(f"cannot create the run folder {folder}: {up} is a file, not a folder")
        try:
            folder.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=str(folder.parent)))
            os.chmod(tmp, dir_mode())     # mkdtemp makes it 0700: the run folder follows the umask instead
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
        except OSError as exc:
            # name the folder the user asked for, never the temporary one it is built in (.NAME.xxxxxxxx)
            if tmp is not None:
                import shutil
                shutil.rmtree(tmp, ignore_errors=True)
            raise RunFolderError(f"cannot create the run folder {folder}: {exc.strerror or exc}") from None
        log = cls(folder)
        log._lock()
        return log

    @classmethod
    def open(cls, folder: str | Path) -> "RunLog":
        """Open an existing run folder for appending: verify the whole log (a corrupt line anywhere but an
        unfinished last one raises :class:`CorruptLogError`, exit status 2) and repair a torn tail, saying
        so in :attr:`notes`."""
        folder = Path(folder)
        if not (folder / CONFIG).is_file():
            raise UsageError(f"{folder}: not a tasai run folder (no {CONFIG})")
        log = cls(folder)
        log._lock()
        try:
            log._repair()
        except BaseException:
            log.close()
            raise
        return log

    def _lock(self) -> None:
        """Hold the log open for appending with an exclusive lock: two processes never write one run."""
        import fcntl
        path = self.folder / LOG
        f = open(path, "ab", buffering=0)
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            raise UsageError(f"{self.folder}: another tasai process is writing this run folder "
                             f"(wait for it to end, or stop it first)") from None
        self._f = f

    def _repair(self) -> None:
        """Verify the log (:func:`verify_log`, :func:`check_consistency`), then - only then - drop (or complete)
        a torn trailing line so appends start on a record boundary."""
        path = self.folder / LOG
        chk = verify_log(self.folder)
        check_consistency(self.folder, chk)
        self.check = chk
        if chk.torn is not None:
            if chk.torn_record is not None:
                # the whole record made it but its newline did not: keep it (nothing measured is dropped)
                self._f.write(b"\n")
                os.fsync(self._f.fileno())
                chk.records.append(chk.torn_record)
                chk.lines.append(chk.torn_line)
                chk.legacy += int(chk.torn_legacy)
                self.notes.append(f"{path}: line {chk.torn_line} was complete but for its newline; completed it")
            else:
                with open(path, "r+b") as f:
                    f.truncate(chk.size)
                    f.flush()
                    os.fsync(f.fileno())
                what = "NUL bytes" if not chk.torn.strip(b"\x00\n") else "an unfinished write"
                self.notes.append(f"{path}: dropped a torn last line {chk.torn_line} ({len(chk.torn)} bytes, "
                                  f"{what} when the run stopped)")
            chk.torn = None
        if chk.legacy:
            self.notes.append(f"{path}: {chk.legacy} records were written by an older tasai without checksums "
                              f"(their JSON form was checked); new records carry checksums")
        self._n = len(chk.records)

    def config(self) -> dict[str, Any]:
        return json.loads((self.folder / CONFIG).read_text())

    # ------------------------------------------------------------------ appending
    def append(self, kind: str, data: dict[str, Any]) -> None:
        """Append one record, flushed and fsynced before returning (an interrupt waits for the whole line)."""
        if kind not in KINDS:
            raise ValueError(f"unknown record kind {kind!r}")
        line = encode_record(kind, data, self._n)
        with deferred():
            if self._f is None:
                self._lock()
                if self.check is None and (self.folder / LOG).stat().st_size:
                    self._repair()          # continue the numbering of what is there
                    line = encode_record(kind, data, self._n)
            try:
                self._f.write(line)
                os.fsync(self._f.fileno())
            except OSError as exc:       # a full disk: say which file (a torn line is repaired on resume)
                raise _named(exc, self.folder / LOG) from None
            self._n += 1
        for obs in self.observers:
            obs.record(kind, data)

    def append_many(self, kind: str, items) -> int:
        """Append records of one ``kind`` from an iterable in one write and one fsync (a fit folder's 10^6
        imported points: a per-record fsync would take hours).  Returns how many; observers see each."""
        if kind not in KINDS:
            raise ValueError(f"unknown record kind {kind!r}")
        lines = []
        items = list(items)
        with deferred():
            if self._f is None:
                self._lock()
            for data in items:
                lines.append(encode_record(kind, data, self._n + len(lines)))
            try:
                self._f.write(b"".join(lines))
                os.fsync(self._f.fileno())
            except OSError as exc:
                raise _named(exc, self.folder / LOG) from None
            self._n += len(lines)
        for data in items:
            for obs in self.observers:
                obs.record(kind, data)
        return len(lines)

    def records(self) -> list[dict[str, Any]]:
        return read_records(self.folder)

    def iter_kind(self, kind: str) -> Iterator[dict[str, Any]]:
        for r in self.records():
            if r["kind"] == kind:
                yield r["data"]

    def checkpoint(self, name: str, payload: dict[str, Any]) -> Path:
        n = len(list((self.folder / "checkpoints").glob("*.json")))
        path = self.folder / "checkpoints" / f"{n:03d}-{name}.json"
        text = json.dumps(payload, indent=2, sort_keys=True, default=_json_default)
        with deferred():
            atomic_write(path, text)
        return path

    def write_summary(self, summary: dict[str, Any]) -> None:
        text = json.dumps(summary, indent=2, sort_keys=True, default=_json_default)
        with deferred():
            atomic_write(self.folder / SUMMARY, text)
        for obs in self.observers:
            obs.on_summary(summary)

    def close(self) -> None:
        if self._f is not None:
            self._f.close()     # releases the lock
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
