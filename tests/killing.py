"""Shared by the kill -9 tests: start a ``tasai`` subprocess and SIGKILL it the moment a condition holds."""
from __future__ import annotations

import os
import signal
import subprocess
import time
from typing import Callable, Sequence

import pytest


def kill_when(args: Sequence[str], env: dict, condition: Callable[[], bool], what: str,
              timeout: float = 240.0, poll: float = 0.005, cwd=None) -> None:
    """Run ``args`` (in ``cwd``); as soon as ``condition()`` is true, kill -9 the process and wait for it.  Fails
    the test (with the end of its stderr) if the process exits first, or ``what`` is not reached within
    ``timeout`` s."""
    p = subprocess.Popen(list(args), env=env, cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE)
    try:
        t0 = time.time()
        while not condition():
            if p.poll() is not None:
                pytest.fail(f"run ended before {what}: {p.stderr.read().decode()[-2000:]}")
            if time.time() - t0 > timeout:
                pytest.fail(f"{what} not reached within {timeout:.0f} s")
            time.sleep(poll)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stderr.close()
