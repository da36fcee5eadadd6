"""Shared pytest setup.

* zenoh safety net: every ``zenoh.open`` made in the test process is recorded, shared memory is forced
  off (no ``/dev/shm`` files), and any session a failing test leaked is closed at ``pytest_unconfigure``
  (a leaked session with callback entities would otherwise keep the interpreter alive forever).
* fixtures: ``unix_endpoint`` (a private unix-socket endpoint), ``tcp_endpoint`` (a free loopback port),
  ``procs`` (start subprocesses that are killed at teardown, whatever happens), ``wait_for``.
"""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# instrument hosts write their generated credentials, keys and records here (inherited by every subprocess),
# never into the user's ~/.local/share/tasai/bus
if "TASAI_BUS_DIR" not in os.environ:
    import tempfile as _tempfile
    os.environ["TASAI_BUS_DIR"] = _tempfile.mkdtemp(prefix="tasai-bus-test-")

_SESSIONS: list = []

try:
    import zenoh as _zenoh
except Exception:  # zenoh is a hard dependency, but never break collection of unrelated tests
    _zenoh = None

if _zenoh is not None and not getattr(_zenoh.open, "_tasai_wrapped", False):
    _real_open = _zenoh.open

    def _open(config=None, *args, **kwargs):
        if config is not None:
            try:
                config.insert_json5("transport/shared_memory/enabled", "false")
            except Exception:
                pass
        s = _real_open(config, *args, **kwargs)
        _SESSIONS.append(s)
        return s

    _open._tasai_wrapped = True
    _zenoh.open = _open


def pytest_unconfigure(config):
    for s in _SESSIONS:
        try:
            s.close()
        except Exception:
            pass
    _SESSIONS.clear()


@pytest.fixture
def unix_endpoint(tmp_path):
    """A unix-socket endpoint private to the test (no port races between parallel runs)."""
    return f"unixsock-stream/{tmp_path}/z.sock"


@pytest.fixture
def tcp_endpoint():
    """``tcp/127.0.0.1:PORT`` with a currently free port."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"tcp/127.0.0.1:{port}"


def wait_for(pred, timeout: float = 5.0, step: float = 0.01) -> bool:
    """Poll ``pred`` (real time, for I/O only) until true or timeout."""
    end = time.monotonic() + timeout
    ev = threading.Event()
    while time.monotonic() < end:
        if pred():
            return True
        ev.wait(step)
    return bool(pred())


@pytest.fixture(name="wait_for")
def _wait_for_fixture():
    return wait_for


class Procs:
    """Subprocesses started by a test; all killed (SIGKILL after a short SIGTERM grace) at teardown."""

    def __init__(self):
        self.items: list[subprocess.Popen] = []

    def start(self, args, **kw) -> subprocess.Popen:
        env = dict(os.environ)
        env.update(kw.pop("env", {}) or {})
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        env.setdefault("OMP_NUM_THREADS", "1")
        env.setdefault("PYTHONUNBUFFERED", "1")
        p = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, env=env, **kw)
        self.items.append(p)
        return p

    @staticmethod
    def read_ready(p: subprocess.Popen, timeout: float = 30.0, marker: str = "READY") -> str:
        """Return the first stdout line starting with ``marker`` (fail on exit or timeout)."""
        out: list[str] = []
        done = threading.Event()

        def reader():
            for line in p.stdout:
                out.append(line)
                if line.startswith(marker):
                    break
            done.set()

        threading.Thread(target=reader, daemon=True).start()
        done.wait(timeout)
        for line in out:
            if line.startswith(marker):
                return line.strip()
        try:
            p.kill()
            err = p.stderr.read()
        except Exception:
            err = ""
        raise AssertionError(f"process {p.args!r} gave no {marker} line in {timeout} s; stdout={''.join(out)!r} "
                             f"stderr={err[-2000:]!r}")

    def stop(self, p: subprocess.Popen, timeout: float = 5.0) -> int | None:
        if p.poll() is None:
            try:
                p.terminate()
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        return p.returncode

    def cleanup(self):
        for p in self.items:
            try:
                if p.poll() is None:
                    p.kill()
                p.wait(5)
            except Exception:
                pass
            for f in (p.stdin, p.stdout, p.stderr):
                try:
                    if f:
                        f.close()
                except Exception:
                    pass


@pytest.fixture
def procs():
    ps = Procs()
    try:
        yield ps
    finally:
        ps.cleanup()


PYTHON = sys.executable
