"""The NICOS test peer: build its environment once, run a NICOS cache and daemon on loopback ports, and
serve the physics its detector counts.

* :func:`build_env` makes (once, cached under ``$TASAI_TEST_PEERS`` or ``~/.cache/tasai-test-peers``)
  a virtual environment *without* system site packages holding numpy < 2 and the headless NICOS
  dependencies, and unpacks the NICOS sdist beside it (the services run from the unpacked tree: the
  wheel installs its code in an unusual place).  NICOS is GPL-2: it is downloaded from PyPI into the
  cache by this test helper, never shipped with tasai.
* :class:`Oracle` - a unix-socket server in the *test* process that holds the config's hidden truth and
  answers the peer detector's ``{h, k, l, E, t}`` with Poisson counts from tasai's simulated physics.
  It is the instrument side of the test; the driver under test never talks to it.
* :class:`NicosPeer` - writes the instrument package (``tests/nicos_peer/tasai_peer``) and its spec for
  one session, starts ``nicos-cache`` and ``nicos-daemon`` each in its own process group, waits for
  their ports, loads the ``tas`` setup, and can kill -9 / restart the daemon.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import threading
import time
from pathlib import Path

import numpy as np

NICOS_VERSION = "3.12.2"
# the headless services' dependencies (the sdist declares none); lttb/PyQt are GUI-only
PEER_REQUIREMENTS = ["numpy<2", "scipy", "pyzmq", "rsa", "ldap3", "psutil", "html2text", "toml",
                     "nicos-pyctl", "setuptools", "wheel",
                     "matplotlib<3.10"]   # nicos_mlz.panda.ariane_commands imports its (GUI-side) map helpers
HERE = Path(__file__).resolve().parent
PACKAGE = HERE / "nicos_peer" / "tasai_peer"


class PeerUnavailable(RuntimeError):
    """The peer environment could not be built or started (the reason says which step)."""


MASTER_LOCK_TTL = 6.5    # s: NICOS's cache master lock (5 s) with a margin


def cache_root() -> Path:
    root = os.environ.get("TASAI_TEST_PEERS") or os.path.join(os.path.expanduser("~"), ".cache",
                                                              "tasai-test-peers")
    return Path(root)


def _run(cmd, what: str, timeout: float = 900, **kw) -> None:
    try:
        r = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           timeout=timeout, **kw)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise PeerUnavailable(f"{what}: {exc}") from None
    if r.returncode != 0:
        tail = r.stdout.decode(errors="replace").strip().splitlines()[-3:]
        raise PeerUnavailable(f"{what} failed (exit {r.returncode}): {' | '.join(tail)}")


def build_env(root: Path | None = None, log=print) -> tuple[Path, Path]:
    """Return ``(python, nicos_root)`` of the cached peer environment, building it if needed."""
    key = hashlib.sha256(json.dumps([NICOS_VERSION, PEER_REQUIREMENTS, sys.version_info[:2]]).encode()).hexdigest()[:10]
    base = (root or cache_root()) / f"nicos-{NICOS_VERSION}-py{sys.version_info[0]}{sys.version_info[1]}-{key}"
    py = base / "venv" / "bin" / "python"
    src = base / f"nicos-{NICOS_VERSION}"
    if (base / "READY").exists() and py.exists() and (src / "bin" / "nicos-daemon").exists():
        return py, src
    if base.exists():
        shutil.rmtree(base)
    tmp = base.with_name(base.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    t0 = time.time()
    log(f"building the NICOS {NICOS_VERSION} peer environment in {base} ...")
    try:
        _build(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    # a venv used as venv/bin/python (never its bin/ scripts) survives the move to its final name
    tmp.rename(base)
    (base / "READY").write_text(f"built in {time.time() - t0:.0f} s\n")
    log(f"NICOS peer environment ready ({time.time() - t0:.0f} s)")
    return py, src


def _build(tmp: Path) -> None:
    _run([sys.executable, "-m", "venv", str(tmp / "venv")], "creating the peer venv")
    tpy = tmp / "venv" / "bin" / "python"
    _run([str(tpy), "-m", "pip", "install", "-q", *PEER_REQUIREMENTS], "installing the peer's dependencies")
    # the sdist's setup.py imports nicos (needs toml), so no build isolation: the venv above has it
    _run([str(tpy), "-m", "pip", "download", "-q", "--no-deps", "--no-binary", ":all:", "--no-build-isolation",
          f"nicos=={NICOS_VERSION}", "-d", str(tmp / "dl")], "downloading the NICOS sdist")
    sdists = list((tmp / "dl").glob("nicos-*.tar.gz"))
    if not sdists:
        raise PeerUnavailable("downloading the NICOS sdist: no nicos-*.tar.gz arrived")
    with tarfile.open(sdists[0]) as tf:
        tf.extractall(tmp, filter="data")
    (tmp / "dl" / sdists[0].name).unlink()
    if not (tmp / f"nicos-{NICOS_VERSION}" / "bin" / "nicos-daemon").exists():
        raise PeerUnavailable(f"the NICOS sdist has no bin/nicos-daemon")


# ---------------------------------------------------------------------------------------------- oracle


class Oracle:
    """The peer detector's physics: counts ~ Poisson from tasai's simulated TAS for ``cfg``'s hidden truth.

    ``set_config(cfg)`` swaps the truth (tests share one peer).  Every answer is recorded in ``calls``
    (h, k, l, E, t, counts) so a test can tell how often NICOS really counted."""

    def __init__(self, path: Path, cfg, seed: int = 12345):
        self.path = str(path)
        self.calls: list[dict] = []
        self._lock = threading.Lock()
        self._seed = seed
        self.set_config(cfg)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        if os.path.exists(self.path):
            os.unlink(self.path)
        self._sock.bind(self.path)
        self._sock.listen(16)
        self._stop = False
        self._thread = threading.Thread(target=self._serve, name="nicos-peer-oracle", daemon=True)
        self._thread.start()

    def set_config(self, cfg) -> None:
        from tasai_plugins.instruments.simulated_tas import SimulatedTAS
        with self._lock:
            inst = cfg.instrument.model_copy(update={"driver": "simulated_tas", "options": {}})
            self._sim = SimulatedTAS(inst, observation=cfg.observation, seed=cfg.run.seed)
            self._noise = cfg.instrument.noise
            self._rng = np.random.default_rng([self._seed, cfg.run.seed])

    def counts(self, h, k, l, E, t) -> int:
        from tasai.physics import noise
        with self._lock:
            I = self._sim._truth(np.array([[h, k, l]], float), np.array([E], float))
            c, _, _ = noise.sample(np.nan_to_num(I, nan=0.0), t, self._noise, self._rng)
            n = int(c[0])
            self.calls.append({"h": h, "k": k, "l": l, "E": E, "t": t, "counts": n})
        return n

    def _serve(self) -> None:
        while not self._stop:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()

    def _handle(self, conn) -> None:
        with conn:
            buf = b""
            try:
                while not buf.endswith(b"\n"):
                    chunk = conn.recv(65536)
                    if not chunk:
                        return
                    buf += chunk
                q = json.loads(buf)
                ans = {"counts": self.counts(float(q["h"]), float(q["k"]), float(q["l"]), float(q["E"]),
                                             float(q["t"]))}
            except Exception as exc:  # answered to the detector, which raises it inside NICOS
                ans = {"error": f"{type(exc).__name__}: {exc}"}
            conn.sendall((json.dumps(ans) + "\n").encode())

    def close(self) -> None:
        self._stop = True
        try:
            self._sock.close()
        finally:
            try:
                os.unlink(self.path)
            except OSError:
                pass


# ---------------------------------------------------------------------------------------------- peer

MOTORS = {"a1": "mth", "a2": "mtt", "a3": "sth", "a4": "stt", "a5": "ath", "a6": "att"}


def free_port() -> int:
    """A loopback port free for both TCP and UDP (the NICOS cache binds both)."""
    for _ in range(50):
        t = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        t.bind(("127.0.0.1", 0))
        port = t.getsockname()[1]
        u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            u.bind(("127.0.0.1", port))
        except OSError:
            continue
        finally:
            u.close()
            t.close()
        return port
    raise PeerUnavailable("no free loopback port for TCP and UDP")


def peer_spec(cfg, *, cache: str, daemon: str, dataroot: str, statedir: str, oracle: str, user: str,
              password: str, limits: dict | None = None, psi0: float = 90.0) -> dict:
    """The peer's instrument, derived from a tasai config: same lattice, orientation, d-spacings, senses and
    fixed k; motor speeds from ``[instrument.motors] speeds``; absolute limits from ``[instrument] limits``
    (``limits`` overrides by NICOS motor name); motors start at the config's ``start`` point.  ``psi0`` = 90
    puts NICOS's sample rotation on tasai's a3 scale for orient1 along a* (NICOS's psi zero is 90 deg
    from tasai's), so NICOS's motor read-back equals tasai's a1..a6 and the motion models are comparable."""
    from tasai.physics.tas import TASModel
    ic = cfg.instrument
    k_fixed = float(np.sqrt(ic.efixed / 2.072124))
    motors = {}
    for a, name in MOTORS.items():
        lim = (limits or {}).get(name, ic.limits[a])
        motors[name] = {"speed": float(ic.motors.speeds[a]), "limits": [float(lim[0]), float(lim[1])]}
    return {"cache": cache, "daemon": daemon, "dataroot": dataroot, "statedir": statedir, "oracle": oracle,
            "user": user, "password": password, "lattice": list(ic.lattice), "orient1": list(ic.orient1),
            "orient2": list(ic.orient2), "senses": list(ic.senses), "mono_d": ic.mono_d, "ana_d": ic.ana_d,
            "hcol": list(ic.hcol), "scanmode": "CKF" if ic.fixed == "ef" else "CKI", "scanconstant": k_fixed,
            "motors": motors, "psi0": psi0, "start": list(ic.start)}


def _wait_port(port: int, proc: subprocess.Popen, what: str, log: Path, timeout: float = 60.0) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            raise PeerUnavailable(f"{what} exited with {proc.returncode}: {_tail(log)}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise PeerUnavailable(f"{what} did not open port {port} within {timeout:.0f} s: {_tail(log)}")


def _tail(path: Path, n: int = 5) -> str:
    try:
        return " | ".join(path.read_text(errors="replace").strip().splitlines()[-n:])
    except OSError:
        return "(no output)"


class NicosPeer:
    """A NICOS cache + daemon for one test session (see the module docstring)."""

    user = "tasai"

    def __init__(self, python: Path, nicos_root: Path, workdir: Path, cfg, password: str = "peer-secret",
                 limits: dict | None = None, spec_extra: dict | None = None):
        self.python, self.root, self.dir = Path(python), Path(nicos_root), Path(workdir)
        self.password = password
        self.dir.mkdir(parents=True, exist_ok=True)
        pkgdir = self.dir / "pkg"
        if pkgdir.exists():
            shutil.rmtree(pkgdir)
        shutil.copytree(PACKAGE, pkgdir / "tasai_peer")
        for sub in ("log", "pid", "data", "state"):
            (self.dir / sub).mkdir(exist_ok=True)
        (pkgdir / "tasai_peer" / "vtas" / "nicos.conf").write_text(
            "[nicos]\n"
            f'user = "{_user()}"\n'
            f'group = "{_group()}"\n'
            f'pid_path = "{self.dir / "pid"}"\n'
            f'logging_path = "{self.dir / "log"}"\n'
            'setup_subdirs = ["vtas"]\n'
            'services = []\n')
        self.cache_port, self.daemon_port = free_port(), free_port()
        while self.daemon_port == self.cache_port:
            self.daemon_port = free_port()
        self.statedir = self.dir / "state"
        self.oracle = Oracle(self.dir / "oracle.sock", cfg)
        self.spec = peer_spec(cfg, cache=f"127.0.0.1:{self.cache_port}", daemon=f"127.0.0.1:{self.daemon_port}",
                              dataroot=str(self.dir / "data"), statedir=str(self.statedir),
                              oracle=self.oracle.path, user=self.user, password=password, limits=limits)
        self.spec.update(spec_extra or {})      # e.g. experiment class and ariane_host (tests/test_nicos_ariane.py)
        (self.dir / "spec.json").write_text(json.dumps(self.spec, indent=1))
        self.env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": os.environ.get("HOME", "/root"),
                    "LANG": "C.UTF-8", "INSTRUMENT": "tasai_peer.vtas", "PYTHONPATH": str(pkgdir),
                    "TASAI_PEER_SPEC": str(self.dir / "spec.json"), "OPENBLAS_NUM_THREADS": "1",
                    "OMP_NUM_THREADS": "1"}
        self.cache: subprocess.Popen | None = None
        self.daemon: subprocess.Popen | None = None
        self.daemon_starts = 0

    # -- processes
    def _spawn(self, name: str) -> subprocess.Popen:
        log = self.dir / f"{name}.out"
        f = open(log, "ab")
        try:
            return subprocess.Popen([str(self.python), str(self.root / "bin" / f"nicos-{name}")], cwd=self.dir,
                                    env=self.env, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                                    start_new_session=True)   # own process group: killed as a group
        finally:
            f.close()

    def start(self) -> "NicosPeer":
        t0 = time.time()
        self.cache = self._spawn("cache")
        _wait_port(self.cache_port, self.cache, "nicos-cache", self.dir / "cache.out")
        self.t_cache = time.time() - t0
        self.start_daemon()
        return self

    def start_daemon(self) -> None:
        # a daemon killed with -9 leaves its master lock in the cache until the lock's TTL (NICOS's 5 s
        # master timeout) runs out; a daemon started before then stays in slave mode and cannot create the TAS
        # and detector devices - a restarted real NICOS waits the same way
        wait = getattr(self, "_killed_at", 0.0) + MASTER_LOCK_TTL - time.time()
        if wait > 0:
            time.sleep(wait)
        t0 = time.time()
        self.daemon = self._spawn("daemon")
        self.daemon_starts += 1
        _wait_port(self.daemon_port, self.daemon, "nicos-daemon", self.dir / "daemon.out")
        self.t_daemon = time.time() - t0

    def kill_daemon(self) -> None:
        """kill -9 the daemon's whole process group (no clean shutdown) and reap it."""
        if self.daemon is not None and self.daemon.poll() is None:
            os.killpg(self.daemon.pid, signal.SIGKILL)
            self.daemon.wait(10)
            self._killed_at = time.time()

    def stop(self) -> None:
        for p in (self.daemon, self.cache):
            if p is not None and p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                    p.wait(10)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    try:
                        os.killpg(p.pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                    p.wait(5)
        self.oracle.close()

    # -- test hooks (see tasai_peer/vtas/devices.py)
    def hold(self, what: str | None) -> None:
        """Hold the daemon at ``"count"`` or ``"reply"`` (None releases)."""
        (self.statedir / "held").unlink(missing_ok=True)
        if what is None:
            (self.statedir / "hold").unlink(missing_ok=True)
        else:
            (self.statedir / "hold").write_text(what)

    def held(self) -> bool:
        return (self.statedir / "held").exists()

    def scanfiles(self) -> list[Path]:
        return sorted((self.dir / "data").rglob("*.dat"))

    def scans(self) -> list[dict]:
        """Every NICOS scan file: number, info, and the data rows (a count that did not finish has none)."""
        out = []
        for f in self.scanfiles():
            number, info, rows = None, None, []
            for line in f.read_text(errors="replace").splitlines():
                if line.startswith("#") and ":" in line and not line.startswith("###"):
                    key, _, val = line[1:].partition(":")
                    if key.strip() == "number":
                        number = int(val)
                    elif key.strip() == "info":
                        info = val.strip()
                elif line and not line.startswith("#"):
                    rows.append(line.split("\t"))
            out.append({"file": f.name, "number": number, "info": info, "rows": rows})
        return out


def _user() -> str:
    import pwd
    return pwd.getpwuid(os.getuid()).pw_name


def _group() -> str:
    import grp
    return grp.getgrgid(os.getgid()).gr_name
