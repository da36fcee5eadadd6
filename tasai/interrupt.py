"""Clean interrupts: Ctrl-C (SIGINT) and SIGTERM stop a run at once, but never in the middle of a write.

:func:`handling` (used by the CLI around a command) installs handlers that record the signal and raise
:class:`KeyboardInterrupt` in the main thread, exactly like Python's default - except inside a
:func:`deferred` block (a run-log append, one MCMC step), where the interrupt is held and raised when the
block ends.  Code that catches broad exceptions on purpose (an auditor that falls back, a transport that
turns a broken query into an error reply) asks :func:`requested` before recording anything, so an
interrupt can never be logged as a refusal or a fallback decision.

A second signal while the run is already stopping is ignored (the clean-up closes the bus and the log);
a third exits at once with the same status.

Without :func:`handling` (tasai used as a library) nothing is installed: :func:`deferred` then only holds
nothing, and :func:`requested` is False unless a signal was seen.
"""
from __future__ import annotations

import contextlib
import os
import signal
import threading
from typing import Iterator

_state = {"signal": None, "count": 0, "depth": 0, "pending": False, "raised": False}
_activity: list[str] = []


_seen = {"interrupted": False}


def was_interrupted() -> bool:
    """A signal ended the last :func:`handling` block (kept after the block: the CLI's exit path asks)."""
    return _seen["interrupted"]


def requested() -> int | None:
    """The signal number of an interrupt seen since :func:`handling` began, else None."""
    return _state["signal"]


def exit_status() -> int:
    """128 + the signal number (130 for SIGINT, 143 for SIGTERM)."""
    return 128 + int(_state["signal"] or signal.SIGINT)


def signal_name() -> str:
    s = _state["signal"] or signal.SIGINT
    return signal.Signals(s).name


def _handler(signum, frame):
    _state["count"] += 1
    _seen["interrupted"] = True
    if _state["signal"] is None:
        _state["signal"] = signum
    if _state["count"] >= 3:
        os._exit(128 + int(_state["signal"]))
    if _state["raised"]:
        return                      # already stopping: let the clean-up finish
    if _state["depth"] > 0:
        _state["pending"] = True    # raised when the deferred block ends
        return
    _state["raised"] = True
    raise KeyboardInterrupt


def _raise_pending() -> None:
    if _state["pending"] and _state["depth"] == 0 and not _state["raised"]:
        _state["pending"] = False
        _state["raised"] = True
        raise KeyboardInterrupt


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold an interrupt until the block ends (for short critical sections only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
    _raise_pending()


def check() -> None:
    """Raise :class:`KeyboardInterrupt` if an interrupt was requested (again, if something swallowed it)."""
    if _state["signal"] is not None and _state["depth"] == 0:
        _state["raised"] = True
        raise KeyboardInterrupt


@contextlib.contextmanager
def activity(what: str) -> Iterator[None]:
    """Name what the run is doing (``fitting``, ``MCMC for M4``, ``waiting for the instrument``), for the
    one-line message an interrupt prints."""
    _activity.append(what)
    try:
        yield
    finally:
        # an interrupt leaves the stack as it was when it struck: the message can still say where
        if _state["signal"] is None:
            _activity.pop()


def current_activity() -> str | None:
    return _activity[-1] if _activity else None


@contextlib.contextmanager
def handling(signals=(signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
    """Install the handlers for the duration of the block (main thread only; restored afterwards)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {}
    _state.update(signal=None, count=0, depth=0, pending=False, raised=False)
    _activity.clear()
    for s in signals:
        try:
            old[s] = signal.signal(s, _handler)
        except (ValueError, OSError):  # pragma: no cover - not settable here
            pass
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        _state.update(signal=None, count=0, depth=0, pending=False, raised=False)
        _activity.clear()
