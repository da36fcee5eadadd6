"""Shared by the kill -9 and interrupt tests: start a ``tasai`` subprocess and SIGKILL it (or send it another
signal and collect how it ended) the moment a condition holds."""
from __future__ import annotations

import os
import signal
import subprocess
import time
from typing import Callable, Sequence

import pytest


def _wait_for(p: subprocess.Popen, condition: Callable[[], bool], what: str, timeout: float, poll: float) -> None:
    """Poll ``condition()`` until it holds; fail the test (with the end of the process's stderr) if the process
    exits first, or if ``what`` is not reached within ``timeout`` s."""
    t0 = time.time()
    while not condition():
        if p.poll() is not None:
            err = p.stderr.read()
            pytest.fail(f"run ended before {what}: {(err.decode() if isinstance(err, bytes) else err)[-2000:]}")
        if time.time() - t0 > timeout:
            pytest.fail(f"{what} not reached within {timeout:.0f} s")
        time.sleep(poll)


def kill_when(args: Sequence[str], env: dict, condition: Callable[[], bool], what: str,
              timeout: float = 240.0, poll: float = 0.005, cwd=None) -> None:
    """Run ``args`` (in ``cwd``); as soon as ``condition()`` is true, kill -9 the process and wait for it.  Fails
    the test (with the end of its stderr) if the process exits first, or ``what`` is not reached within
    ``timeout`` s."""
    p = subprocess.Popen(list(args), env=env, cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE)
    try:
        _wait_for(p, condition, what, timeout, poll)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stderr.close()


def signal_when(args: Sequence[str], env: dict, condition: Callable[[], bool], what: str, sig: int = signal.SIGINT,
                delay: float = 0.0, timeout: float = 240.0, poll: float = 0.005, cwd=None, repeat: int = 1,
                on_reached: Callable[[], None] | None = None) -> tuple[int, str, str]:
    """Run ``args``; once ``condition()`` holds, wait ``delay`` s, send ``sig`` (``repeat`` times, 0.1 s apart)
    and let the process end by itself.  Returns ``(returncode, stdout, stderr)``.  Fails the test if the process
    exits before ``what`` is reached, or does not end within 60 s of the signal."""
    p = subprocess.Popen(list(args), env=env, cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(p, condition, what, timeout, poll)
        if on_reached is not None:
            on_reached()
        if delay:
            time.sleep(delay)
        for i in range(repeat):
            if i:
                time.sleep(0.1)
            if p.poll() is None:
                p.send_signal(sig)
        try:
            out, err = p.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
            pytest.fail(f"the process did not end within 60 s of signal {sig}: {err[-2000:]}")
        return p.returncode, out, err
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
