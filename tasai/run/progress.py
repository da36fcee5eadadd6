"""Progress of a run for a person at a terminal (``tasai run`` / ``tasai resume``).

The controller reports each finished batch as a :class:`BatchStatus`.  :func:`make_progress` picks how it is
shown:

* ``quiet``: nothing;
* stderr is a terminal: one progress bar (tqdm) - measurements done / budget, phase, leader and its
  posterior, beam time used and its estimate to the end of the budget (mean beam time per measurement so
  far), wall time and its estimate - redrawn in place; warnings are printed above it;
* otherwise (a log file, a pipe, CI): one plain line per batch, and the warnings.

Why tqdm (not rich): one small pure-Python package without dependencies, it redraws one line on any
terminal, and it writes nothing we did not ask for when the stream is not a terminal (we do not use it then).
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import Any, TextIO


@dataclass
class BatchStatus:
    n: int                                  # measurements done
    budget: int
    phase: str
    mode: str
    leader: str | None = None
    posterior: dict[str, float] = field(default_factory=dict)
    evidence_ratio: float | None = None
    beam_s: float = 0.0                     # beam time used: counting + moves, s
    science_s: float = 0.0                  # counting time, s
    replayed: bool = False                  # a batch replayed from the log by ``tasai resume``

    @property
    def beam_eta_s(self) -> float | None:
        """Beam time still needed for the rest of the budget at the mean beam time per measurement so far."""
        if self.n <= 0:
            return None
        return max(self.budget - self.n, 0) * self.beam_s / self.n

    def line(self) -> str:
        """The plain one-line form (no terminal)."""
        lead = ""
        if self.leader is not None:
            top = sorted(self.posterior.items(), key=lambda kv: -kv[1])[:3]
            lead = f"leader {self.leader}  " + " ".join(f"P({k})={v:.3f}" for k, v in top)
            if self.evidence_ratio is not None:
                from tasai.inference.weights import ratio_text_of
                lead += f"  {ratio_text_of(self.evidence_ratio)}"
        eta = self.beam_eta_s
        beam = f"beam {self.beam_s:.0f} s" + (f" (+{eta:.0f} s to budget)" if eta is not None else "")
        return f"[{self.phase:>9}] {self.n:4d}/{self.budget} meas.  {self.mode:<12} {beam}  {lead}".rstrip()


def fmt_duration(s: float | None) -> str:
    """Seconds as '42 s', '12.5 min' or '3.2 h'."""
    if s is None or s != s:
        return "?"
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.2f} h"


class _Quiet:
    def __call__(self, msg: str) -> None:
        pass

    def status(self, st: BatchStatus) -> None:
        pass

    def begin(self, budget: int, logged: int, phase: str) -> None:
        pass

    def close(self) -> None:
        pass


class _Lines:
    """One timestamped line per batch and per message (today's format, plus units)."""

    def __init__(self, stream: TextIO):
        self.stream = stream
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        print(f"{time.perf_counter() - self.t0:7.1f}s {msg}", file=self.stream, flush=True)

    def status(self, st: BatchStatus) -> None:
        self(st.line())

    def begin(self, budget: int, logged: int, phase: str) -> None:
        pass                             # the "resuming ..." line says it; one line per replayed batch follows

    def close(self) -> None:
        pass


def _columns(stream) -> int | None:
    """None when the terminal reports a usable width (tqdm follows it), else a fixed 140 columns (a pty
    without a size, e.g. under ``script`` or a test's pty, reports 0 x 0 and tqdm would draw nothing)."""
    import os
    try:
        cols = os.get_terminal_size(stream.fileno()).columns
    except (OSError, ValueError, AttributeError):
        cols = 0
    return None if cols >= 40 else 140


class _Bar:
    """A tqdm bar on a terminal; messages go above it."""

    FORMAT = "{desc} |{bar:24}| {n_fmt}/{total_fmt} meas. | {info}"

    def __init__(self, stream: TextIO):
        self.stream = stream
        self.bar = None
        self.t0 = time.perf_counter()
        self.n0 = 0
        self.info = ""
        self.logged = 0

    def _ensure(self, st: BatchStatus):
        if self.bar is None:
            from tqdm import tqdm
            owner = self

            class _Tqdm(tqdm):
                @property
                def format_dict(self):
                    d = super().format_dict
                    d["info"] = owner.info
                    return d

            cols = _columns(self.stream)
            sized = {} if cols is None else {"ncols": cols, "nrows": 24}
            self.bar = _Tqdm(total=st.budget, initial=st.n, desc=f"{st.phase:<9}", file=self.stream,
                             bar_format=self.FORMAT,
                             dynamic_ncols=cols is None, leave=True, mininterval=0, smoothing=0, **sized)
        return self.bar

    def __call__(self, msg: str) -> None:
        if self.bar is None:
            print(msg, file=self.stream, flush=True)
        else:
            self.bar.write(msg, file=self.stream)

    def begin(self, budget: int, logged: int, phase: str) -> None:
        """Draw the bar at once when a run resumes: replaying the log (refitting every logged batch, no instrument)
        takes seconds, and a lone "resuming ..." line looked like a hang."""
        self.logged = logged
        self.info = f"replaying {logged} logged measurements (refitting; the instrument is not asked)"
        bar = self._ensure(BatchStatus(n=0, budget=budget, phase="replay", mode="replay", replayed=True))
        bar.set_description_str(f"{'replay':<9}", refresh=False)
        bar.refresh()

    def status(self, st: BatchStatus) -> None:
        if st.replayed:                  # replayed from the log: the wall-time rate starts after it
            self.n0, self.t0 = st.n, time.perf_counter()
        wall = time.perf_counter() - self.t0
        done_here = st.n - self.n0
        wall_eta = (st.budget - st.n) * wall / done_here if done_here > 0 else None
        lead = "leader -"
        if st.leader is not None:
            lead = f"leader {st.leader} P={st.posterior.get(st.leader, float('nan')):.3f}"
        self.info = (f"{lead} | beam {fmt_duration(st.beam_s)}, ETA {fmt_duration(st.beam_eta_s)} | "
                     f"wall {fmt_duration(wall)}, ETA {fmt_duration(wall_eta)}")
        if st.replayed and st.n < getattr(self, "logged", 0):
            self.info = f"replaying the log: {st.n}/{self.logged} | {self.info}"
        bar = self._ensure(st)
        bar.set_description_str(f"{st.phase:<9}", refresh=False)
        bar.n = min(st.n, st.budget)
        bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def make_progress(quiet: bool, stream: TextIO | None = None) -> Any:
    """The progress sink for ``Controller(progress=...)``: callable with a message, ``.status(BatchStatus)``
    per batch, ``.close()`` at the end."""
    stream = sys.stderr if stream is None else stream
    if quiet:
        return _Quiet()
    isatty = getattr(stream, "isatty", None)
    if isatty is not None and isatty():
        return _Bar(stream)
    return _Lines(stream)
