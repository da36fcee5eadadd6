"""Facility scan files: one record per file (:class:`ScanFile`), the reader interface (:class:`DataReader`,
the plugin kind ``reader``) and reading by content.

A reader turns one file of one format into a :class:`ScanFile`: every numeric column as the file names it,
which column plays which part (h, k, l, E, counts, the normalising monitor or timer, count time,
temperature, field), the preset the file counted to (:class:`Normalisation`), and per file the instrument,
the lattice, the UB matrix or orientation and the provenance.  Reading never needs a config beside the
file.  Points are never moved: (h, k, l, E) are what the file recorded.

:func:`read_scan` picks the reader by content: every registered reader's ``sniff(path, head)`` is asked
(``head`` is the file's first 8 kB as text); the file's extension is never enough on its own.
:func:`read_paths` reads several files and folders (a folder: every file in it, recursively, sorted by
name; a file in a folder that no reader claims is listed as refused with the reason, a file named on the
command line that no reader claims is an error).  :func:`scan_points` turns a scan into measurement
points with one normalisation shared by every file of a data set (:func:`common_normalisation`).

Intensity: counts normalised to the preset the file names, ``intensity = counts * reference / normaliser``
with ``normaliser`` the per-point value of the preset's channel (the monitor, or the count time) and
``reference`` the preset value (``counts / 60 mcu``, ``counts / 1e+07 M1``, ``counts / 1 s``).  The raw
counts and the normaliser are kept on every point (``counts``, ``monitor`` or ``count_time``, and
``source["norm"]``): the expected counts of a point are ``intensity * exposure`` with ``exposure =
normaliser / reference`` (the measurement record's ``exposure``, which the Poisson likelihood uses).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from tasai.errors import UsageError

HEAD_BYTES = 8192
#: roles a scan's columns can play, in the order ``tasai data`` shows them
ROLES = ("h", "k", "l", "E", "counts", "monitor", "time", "temperature", "field")


class DataFileError(UsageError):
    """A file that cannot be read: one line naming the file, the line and what was expected."""

    def __init__(self, path: str | Path, message: str, line: int | None = None):
        self.path, self.line = str(path), line
        super().__init__(f"{path}: line {line}: {message}" if line is not None else f"{path}: {message}")


@dataclass
class Normalisation:
    """What a file counted to: ``mode`` "monitor" or "time", ``channel`` the column holding the per-point
    normaliser (``mcu``, ``M1``, ``Monitor``, ``time``...), ``preset`` the value counted to (the reference of
    the intensity), ``unit`` of the channel (``s`` for time, else the channel's name), ``origin`` where the
    preset was read (a header line, the command, or inferred from a constant column)."""
    mode: str
    channel: str
    preset: float
    origin: str = ""

    @property
    def channel_unit(self) -> str:
        return "s" if self.mode == "time" else self.channel

    @property
    def unit(self) -> str:
        if self.mode == "time" and self.preset == 1.0:
            return "counts/s"
        return f"counts / {self.preset:g} {self.channel_unit}"

    def as_dict(self) -> dict[str, Any]:
        return {"mode": self.mode, "channel": self.channel, "preset": self.preset, "unit": self.unit,
                "origin": self.origin}


@dataclass
class ScanFile:
    """One facility scan file as read, nothing derived that the file did not say (or a note says so).

    ``data``: every numeric column by its name in the file; ``roles``: role -> column name (ROLES; a role
    the file lacks is absent); ``lines``: the file line of each point.  ``instrument``: ``fixed`` ("Ei" or
    "Ef" or None), ``fixed_energy`` (meV), ``mono_d``/``ana_d`` (Angstrom), ``collimation`` (arcmin, in
    beam order), ``mosaic`` (arcmin: mono, sample, ana), ``senses`` (mono, sample, ana as +-1), ``name``.
    ``lattice``: a, b, c (Angstrom), alpha, beta, gamma (degree); ``ub``: 3x3 nested list (the file's
    convention in ``ub_convention``); ``orientation``: the scattering-plane vectors when the file gives
    those instead.  ``provenance``: file, format, scan, command, date, title, ... ``kind``: "tas" when
    the file has (h, k, l, E) for every point, else "alignment" (a motor scan) - ``reason`` says why."""
    path: str
    format: str
    columns: list[str]
    data: dict[str, np.ndarray]
    roles: dict[str, str]
    lines: np.ndarray
    norm: Normalisation | None
    instrument: dict[str, Any] = field(default_factory=dict)
    lattice: dict[str, float] | None = None
    ub: list[list[float]] | None = None
    ub_convention: str | None = None
    orientation: dict[str, Any] | None = None
    provenance: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    kind: str = "tas"
    reason: str | None = None
    scan_variable: str | None = None
    angles: dict[str, str] = field(default_factory=dict)   # tasai's a1..a6 (ILL order) -> the file's column
    text: dict[str, list[str]] = field(default_factory=dict)   # columns that hold words, by name

    def __len__(self) -> int:
        return len(self.lines)

    def column(self, role: str) -> np.ndarray | None:
        """The values of the column playing ``role`` (None when the file has none)."""
        name = self.roles.get(role)
        return None if name is None else self.data[name]

    @property
    def is_tas(self) -> bool:
        return self.kind == "tas"

    def as_dict(self, points: bool = True) -> dict[str, Any]:
        """What ``tasai data --json`` prints for this file."""
        out: dict[str, Any] = {
            "file": self.path, "format": self.format, "kind": self.kind, "reason": self.reason,
            "n_points": len(self), "columns": self.columns, "roles": dict(self.roles),
            "scan_variable": self.scan_variable, "angles": dict(self.angles),
            "normalisation": self.norm.as_dict() if self.norm else None,
            "instrument": self.instrument, "lattice": self.lattice, "ub": self.ub,
            "ub_convention": self.ub_convention, "orientation": self.orientation,
            "provenance": self.provenance, "notes": list(self.notes)}
        if points:
            rows = []
            for i in range(len(self)):
                row = {"line": int(self.lines[i])}
                for role in ROLES:
                    a = self.column(role)
                    if a is not None:
                        row[role] = _num(a[i])
                rows.append(row)
            out["points"] = rows
        return out


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


class DataReader:
    """The contract of a ``reader`` plugin: name a format, recognise it by content, read one file.

    ``sniff(path, head)`` gets the file's first 8 kB as text (undecodable bytes replaced) and returns True
    when the file is of this format; it must be cheap and must not raise.  ``read(path)`` returns a
    :class:`ScanFile` or raises :class:`DataFileError` (one line: the file, the line, what was expected)."""
    name: str = ""
    summary: str = ""

    def sniff(self, path: Path, head: str) -> bool:  # pragma: no cover - interface
        raise NotImplementedError

    def read(self, path: Path) -> ScanFile:  # pragma: no cover - interface
        raise NotImplementedError


# ---------------------------------------------------------------------------------------------- helpers
# building blocks for readers (exported through tasai.api)


def numeric_table(path: Path | str, rows: list[tuple[int, str]], names: list[str], *, min_fields: int | None = None
                  ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Parse whitespace-separated numeric rows ``[(line_no, text), ...]`` under the column ``names``.

    Every row must have ``len(names)`` fields (a shorter row is named as truncated, a longer one as not
    matching the header); every field a number.  Returns ({name: column}, line numbers)."""
    n = len(names)
    if not rows:
        return {nm: np.zeros(0) for nm in names}, np.zeros(0, int)
    split = [r.split() for _, r in rows]
    lens = np.fromiter((len(s) for s in split), int, len(split))
    bad = np.flatnonzero(lens != n)
    if len(bad):
        i = int(bad[0])
        line = rows[i][0]
        if lens[i] < n and (min_fields is None or lens[i] >= min_fields) and i == len(rows) - 1:
            raise DataFileError(path, f"{lens[i]} fields where the header names {n} columns: the file is "
                                      f"truncated (last row cut short)", line)
        raise DataFileError(path, f"{lens[i]} fields where the header names {n} columns ({' '.join(names[:6])}"
                                  f"{' ...' if n > 6 else ''})", line)
    try:
        arr = np.array(split, dtype=float)
    except ValueError:
        for (line, _), s in zip(rows, split):
            for nm, v in zip(names, s):
                try:
                    float(v)
                except ValueError:
                    raise DataFileError(path, f"column {nm!r}: {v!r} is not a number", line) from None
        raise
    return {nm: arr[:, j] for j, nm in enumerate(names)}, np.array([r[0] for r in rows], int)


def mixed_table(path: Path | str, rows: list[tuple[int, str]], names: list[str], sep: str | None = None
                ) -> tuple[dict[str, np.ndarray], dict[str, list[str]], np.ndarray]:
    """Like :func:`numeric_table`, for tables that mix numbers and words (NIST ICE: ``FLIP`` = ``B``, ``N/A``):
    every row must have ``len(names)`` fields (split on ``sep``, default whitespace); a column whose every
    field is a number is numeric, any other is kept as text.  Returns (numeric, text, line numbers)."""
    n = len(names)
    split = [[f.strip() for f in r.split(sep)] if sep else r.split() for _, r in rows]
    if sep:
        split = [[f for f in s if f != ""] if len(s) != n else s for s in split]
    lens = np.fromiter((len(s) for s in split), int, len(split))
    bad = np.flatnonzero(lens != n)
    if len(bad):
        i = int(bad[0])
        what = ": the file is truncated (last row cut short)" if lens[i] < n and i == len(rows) - 1 else ""
        raise DataFileError(path, f"{lens[i]} fields where the header names {n} columns{what}", rows[i][0])
    cells = np.array(split, dtype=object).reshape(len(split), n)
    numeric: dict[str, np.ndarray] = {}
    text: dict[str, list[str]] = {}
    for j, nm in enumerate(names):
        col = cells[:, j]
        try:
            numeric[nm] = col.astype(float)
        except ValueError:
            text[nm] = [str(x) for x in col]
    return numeric, text, np.array([r[0] for r in rows], int)


def find_column(names: Iterable[str], *candidates: str) -> str | None:
    """The first of ``candidates`` (case-insensitive) that is among ``names``, as spelled in ``names``."""
    low = {n.lower(): n for n in names}
    for c in candidates:
        if c.lower() in low:
            return low[c.lower()]
    return None


def lattice_dict(values: Iterable[float], path: Path | str, line: int | None) -> dict[str, float]:
    """a, b, c, alpha, beta, gamma from six numbers, checked (lengths > 0, angles in (0, 180))."""
    v = [float(x) for x in values]
    if len(v) != 6 or not all(math.isfinite(x) for x in v):
        raise DataFileError(path, f"a lattice needs six numbers a, b, c, alpha, beta, gamma; got {v}", line)
    if min(v[:3]) <= 0 or not all(0 < x < 180 for x in v[3:]):
        raise DataFileError(path, f"lattice {v}: lengths must be > 0 A and angles in (0, 180) degrees", line)
    return dict(zip(("a", "b", "c", "alpha", "beta", "gamma"), v))


#: d-spacings (Angstrom) of the usual monochromator/analyser crystals, for files that name the crystal only
CRYSTAL_D = {"pg002": 3.355, "pg004": 1.6775, "pg006": 1.1183, "si111": 3.1356, "si220": 1.9201,
             "si311": 1.6375, "ge111": 3.2663, "ge220": 2.0001, "ge311": 1.7058, "cu111": 2.0871,
             "cu220": 1.2780, "cu200": 1.807, "be002": 1.7915, "be110": 1.1430, "heusler111": 3.4350,
             "heu111": 3.4350}


def crystal_d(name: str | None) -> float | None:
    """The d-spacing of a crystal named like ``PG002``, ``pg(002)``, ``Si 111`` (None if unknown)."""
    if not name:
        return None
    key = re.sub(r"[\s()\[\]_\-]", "", name.lower())
    return CRYSTAL_D.get(key)


def energy_from_k(k: float) -> float:
    """Neutron energy (meV) of wave number k (1/Angstrom): E = hbar^2 k^2 / 2m = 2.0721 k^2."""
    return 2.072124 * k * k


def energy_from_wavelength(lam: float) -> float:
    return 81.80421 / (lam * lam)


def constant(a: np.ndarray | None, rtol: float = 1e-3) -> bool:
    """Is the column (nearly) the same on every point?"""
    if a is None or len(a) == 0:
        return False
    a = np.asarray(a, float)
    finite = a[np.isfinite(a)]
    if len(finite) != len(a):
        return False
    span = float(finite.max() - finite.min())
    return span <= rtol * max(abs(float(np.median(finite))), 1e-12)


def infer_normalisation(data: dict[str, np.ndarray], monitors: Iterable[str], time: str | None,
                        origin: str = "inferred") -> Normalisation | None:
    """The preset when a file does not say it: the first monitor column that is constant over the scan
    (the file counted to it), else a constant time column, else None."""
    for m in monitors:
        if m in data and constant(data[m]) and float(np.median(data[m])) > 0:
            return Normalisation("monitor", m, float(np.median(data[m])),
                                 f"{origin}: column {m!r} is the same on every point")
    if time and time in data and constant(data[time]) and float(np.median(data[time])) > 0:
        return Normalisation("time", time, float(np.median(data[time])),
                             f"{origin}: column {time!r} is the same on every point")
    return None


# ---------------------------------------------------------------------------------------------- reading


def _head(path: Path) -> str:
    with open(path, "rb") as f:
        raw = f.read(HEAD_BYTES)
    return raw.decode("utf-8", errors="replace")


def facility_readers(registry=None) -> list[DataReader]:
    """Every registered reader (built-ins and plugins), built once per registry."""
    if registry is None:
        from tasai.plugins import default_registry
        registry = default_registry()
    cache = registry.__dict__.setdefault("_reader_objects", {})
    out = []
    for name in registry.names("reader"):
        if name not in cache:
            obj = registry.create("reader", name)
            if not getattr(obj, "name", ""):
                obj.name = name
            cache[name] = obj
        out.append(cache[name])
    return out


def sniff(path: str | Path, registry=None) -> DataReader | None:
    """The reader that claims ``path`` by its content (None when none does)."""
    path = Path(path)
    head = _head(path)
    for r in facility_readers(registry):
        try:
            if r.sniff(path, head):
                return r
        except Exception:           # a sniffer must not raise; one that does simply does not claim
            continue
    return None


def read_scan(path: str | Path, registry=None) -> ScanFile:
    """Read one facility scan file (SPICE, ILL, NICOS, ICE, ICP or a plugin's format), chosen by content.

    Raises :class:`DataFileError` (a UsageError: exit 2, one line) for a file no reader claims or one that
    its reader cannot read."""
    path = Path(path)
    if not path.is_file():
        raise DataFileError(path, "no such file")
    r = sniff(path, registry)
    if r is None:
        raise DataFileError(path, unknown_format(path, registry))
    scan = r.read(path)
    scan.provenance.setdefault("file", str(path))
    scan.provenance.setdefault("format", scan.format)
    return scan


def unknown_format(path: Path, registry=None) -> str:
    with open(path, "rb") as f:
        raw = f.read(HEAD_BYTES)
    try:
        raw.decode("utf-8")
        binary = b"\x00" in raw
    except UnicodeDecodeError as exc:
        binary = exc.start < len(raw) - 4          # not just a character cut at the 8 kB boundary
    if binary:
        return ("line 1: neither an HDF5 (NXtas) file nor a UTF-8 text table or facility scan file (binary "
                "content)")
    first = ""
    for ln in _head(path).splitlines():
        if ln.strip():
            first = ln.strip()
            break
    names = ", ".join(f"{r.name}" for r in facility_readers(registry))
    return (f"line 1: not a triple-axis format tasai reads (readers: {names}; also NXtas and CSV/TSV tables); "
            f"the file begins {first[:60]!r}")


@dataclass
class Refused:
    path: str
    reason: str


def expand_paths(paths: Iterable[str | Path]) -> list[tuple[Path, bool]]:
    """Files named, and the files of folders named (recursively, sorted; hidden ones skipped), each with
    whether it was named itself (True) or found in a folder (False)."""
    out: list[tuple[Path, bool]] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(q for q in p.rglob("*") if q.is_file()
                           and not any(part.startswith(".") for part in q.relative_to(p).parts))
            if not found:
                raise UsageError(f"{p}: an empty folder")
            out += [(q, False) for q in found]
        elif p.is_file():
            out.append((p, True))
        else:
            raise UsageError(f"{p}: no such file or folder")
    return out


def read_paths(paths: Iterable[str | Path], registry=None) -> tuple[list[ScanFile], list[Refused]]:
    """Read files and folders.  A named file that no reader claims is an error; a file found in a folder
    that no reader claims (a README, a log, a config) is returned as refused with the reason.  A file that
    a reader claims but cannot read is an error either way (nothing is dropped silently)."""
    scans, refused = [], []
    for path, named in expand_paths(paths):
        r = sniff(path, registry)
        if r is None:
            if named:
                raise DataFileError(path, unknown_format(path, registry))
            refused.append(Refused(str(path), unknown_format(path, registry)))
            continue
        scan = r.read(path)
        scan.provenance.setdefault("file", str(path))
        scan.provenance.setdefault("format", scan.format)
        scans.append(scan)
    return scans, refused


# ---------------------------------------------------------------------------------------------- points


def common_normalisation(scans: list[ScanFile], override: str | None = None) -> Normalisation:
    """One normalisation for every file of a data set, so their intensities compare.

    ``override`` ``"CHANNEL"`` or ``"CHANNEL:VALUE"`` (e.g. ``mcu:60``, ``time:1``) chooses it.  Otherwise:
    the channel of the files' own presets when they all share it, with the most common preset value as
    the reference; when they differ, the first monitor channel every file records (monitor normalisation
    corrects for the source's drift), else time.  A data set without a common channel is an error naming
    the files."""
    if not scans:
        raise UsageError("no scans to normalise")
    if override:
        chan, _, val = override.partition(":")
        chan = chan.strip()
        for s in scans:
            if _column_for_channel(s, chan) is None:
                raise UsageError(f"--norm {override}: {s.path} has no column {chan!r} (columns: "
                                 f"{', '.join(s.columns)})")
        mode = "time" if chan.lower() in ("time", "t", "seconds", "min") else "monitor"
        if val:
            try:
                ref = float(val)
            except ValueError:
                raise UsageError(f"--norm {override}: {val!r} is not a number (use CHANNEL or CHANNEL:VALUE, "
                                 "e.g. mcu:60 or time:1)") from None
            if not ref > 0:
                raise UsageError(f"--norm {override}: the reference must be > 0")
        else:
            same = [s.norm.preset for s in scans if s.norm and s.norm.channel.lower() == chan.lower()]
            ref = _most_common(same) if same else 1.0
        return Normalisation(mode, chan, ref, "--norm")
    missing = [s.path for s in scans if s.norm is None]
    if missing:
        raise UsageError(f"{missing[0]}: the file says neither its preset nor a constant monitor or time column; "
                         "choose the normalisation with --norm CHANNEL[:VALUE]")
    chans = {s.norm.channel.lower() for s in scans}
    if len(chans) == 1:
        first = scans[0].norm
        ref = _most_common([s.norm.preset for s in scans])
        if len(scans) == 1:
            return first
        return Normalisation(first.mode, first.channel, ref, f"the files' preset channel; reference the most "
                             f"common preset ({ref:g})")
    # mixed presets: a monitor channel every file has, in the order the files name them
    for s in scans:
        if s.norm.mode != "monitor":
            continue
        chan = s.norm.channel
        if all(_column_for_channel(t, chan) is not None for t in scans):
            same = [t.norm.preset for t in scans if t.norm.channel.lower() == chan.lower()]
            ref = _most_common(same)
            return Normalisation("monitor", chan, ref, f"mixed presets ({', '.join(sorted(chans))}): every file "
                                 f"records {chan!r}; reference the most common {chan} preset ({ref:g})")
    if all(s.column("time") is not None for s in scans):
        times = [s.norm.preset for s in scans if s.norm.mode == "time"] or [1.0]
        ref = _most_common(times)
        return Normalisation("time", "time", ref, f"mixed presets ({', '.join(sorted(chans))}): normalised by "
                             f"count time; reference {ref:g} s")
    a = scans[0]
    b = next(s for s in scans if s.norm.channel.lower() != a.norm.channel.lower())
    raise UsageError(f"{a.path} counts to {a.norm.channel} and {b.path} to {b.norm.channel}, and no monitor or "
                     "time column is common to every file: read them separately or choose --norm CHANNEL[:VALUE]")


def run_normalisation(counts_per_unit: float = 1.0) -> str:
    """The ``--norm`` that puts facility points on a tasai run's own scale: counts per count time, per
    ``counts_per_unit`` (tasai's instruments report intensity = counts / (counts_per_unit * t))."""
    return f"time:{1.0 / float(counts_per_unit):.12g}"


def _most_common(vals: list[float]) -> float:
    u, c = np.unique(np.round(np.asarray(vals, float), 9), return_counts=True)
    return float(u[np.argmax(c)])


def _column_for_channel(scan: ScanFile, channel: str) -> str | None:
    if scan.norm is not None and scan.norm.channel.lower() == channel.lower():
        return scan.roles.get("monitor") if scan.norm.mode == "monitor" else scan.roles.get("time")
    if channel.lower() in ("time", "t", "seconds"):
        return scan.roles.get("time")
    return find_column(scan.columns, channel)


def scan_points(scan: ScanFile, norm: Normalisation | None = None, nominal_time: float = 60.0) -> list[dict]:
    """The scan's points as measurement fields (h, k, l, E, counts, count_time, monitor, intensity, sigma,
    angles, provenance, source), normalised by ``norm`` (default the scan's own).

    ``source`` of each point holds the file, format, scan number, file line and point number, temperature
    and field when recorded, and ``norm``: {mode, channel, value (this point's normaliser), reference,
    unit, exposure = value / reference}.  ``sigma`` is the Poisson sqrt(max(counts, 1)) / exposure."""
    if not scan.is_tas:
        raise UsageError(f"{scan.path}: {scan.reason or 'not a triple-axis scan'}; it has no (h, k, l, E) points")
    norm = norm or scan.norm
    if norm is None:
        raise UsageError(f"{scan.path}: the file says neither its preset nor a constant monitor or time column; "
                         "choose the normalisation with --norm CHANNEL[:VALUE]")
    col = _column_for_channel(scan, norm.channel)
    if col is None:
        raise UsageError(f"{scan.path}: no column {norm.channel!r} to normalise by (columns: {', '.join(scan.columns)})")
    value = np.asarray(scan.data[col], float)
    if norm.mode == "time" and col.lower() == "min":          # ICP counts its time in minutes
        value = value * 60.0
    counts = scan.column("counts")
    # a point the scan was stopped on before it counted: normaliser 0 and no counts - not a measurement
    # (SPICE writes the preset into mcu before counting: time and raw monitor 0 mark such a point too)
    zero = value == 0
    for c in {scan.roles.get("time"), find_column(scan.columns, "monitor")} - {None}:
        zero = zero | (np.asarray(scan.data[c], float) == 0)
    uncounted = zero & (counts == 0)
    keep = ~uncounted
    if uncounted.any():
        lines = ", ".join(str(int(x)) for x in scan.lines[uncounted][:5]) + (" ..." if uncounted.sum() > 5 else "")
        note = (f"{int(uncounted.sum())} point{'s' if uncounted.sum() > 1 else ''} never counted (no counts, and the "
                f"time or monitor is 0; line {lines}): skipped")
        if note not in scan.notes:
            scan.notes.append(note)
    bad = np.flatnonzero(keep & ~(np.isfinite(value) & (value > 0)))
    if len(bad):
        i = int(bad[0])
        raise DataFileError(scan.path, f"column {col!r}: {value[i]:g}; the normaliser must be > 0", int(scan.lines[i]))
    badc = np.flatnonzero(keep & ~(np.isfinite(counts) & (counts >= 0)))
    if len(badc):
        i = int(badc[0])
        raise DataFileError(scan.path, f"column {scan.roles['counts']!r}: {counts[i]:g}; counts must be >= 0",
                            int(scan.lines[i]))
    with np.errstate(divide="ignore", invalid="ignore"):
        exposure = value / norm.preset
        inten = counts / exposure
        sigma = np.sqrt(np.maximum(counts, 1.0)) / exposure
    t = scan.column("time")
    if t is not None and scan.roles.get("time", "").lower() == "min":
        t = t * 60.0
    mon = scan.column("monitor")
    if norm.mode == "monitor":
        mon = value
    hkle = [scan.column(r) for r in ("h", "k", "l", "E")]
    temp, fld = scan.column("temperature"), scan.column("field")
    angles = {m: scan.data[c] for m, c in scan.angles.items()}
    point_col = find_column(scan.columns, "Pt.", "PNT", "Pt", "point")
    base = {"file": scan.path, "format": scan.format, "scan": scan.provenance.get("scan")}
    nd = {"mode": norm.mode, "channel": norm.channel, "reference": norm.preset, "unit": norm.unit}
    pts = []
    for i in np.flatnonzero(keep):
        tt = float(t[i]) if t is not None and np.isfinite(t[i]) and t[i] > 0 else None
        src = {**base, "line": int(scan.lines[i]),
               "norm": {**nd, "value": float(value[i]), "exposure": float(exposure[i])}}
        if point_col is not None:
            src["point"] = int(scan.data[point_col][i])
        if tt is None:
            src["count_time_nominal"] = True
        if temp is not None and np.isfinite(temp[i]):
            src["temperature"] = float(temp[i])
        if fld is not None and np.isfinite(fld[i]):
            src["field"] = float(fld[i])
        pts.append({"h": float(hkle[0][i]), "k": float(hkle[1][i]), "l": float(hkle[2][i]), "E": float(hkle[3][i]),
                    "counts": float(counts[i]), "count_time": tt if tt is not None else float(nominal_time),
                    "monitor": float(mon[i]) if mon is not None and np.isfinite(mon[i]) else None,
                    "intensity": float(inten[i]), "sigma": float(sigma[i]), "exposure": float(exposure[i]),
                    "angles": {m: float(a[i]) for m, a in angles.items() if np.isfinite(a[i])} or None,
                    "provenance": {"phase": "seed", "policy": "imported"}, "source": src})
    return pts
