"""Write the NICOS scan files of tests/data/formats/ from the real NICOS test peer (:mod:`nicospeer`).

``python tests/make_nicos_scanfile.py [OUT_DIR]`` builds (or reuses) the peer environment, starts a NICOS
cache and daemon on loopback ports with the pilot_nicos instrument, and runs two real NICOS scans through
the daemon: an energy scan at constant Q counted by time, and a Q scan counted to a monitor preset.  The
scan files NICOS's AsciiScanfileSink wrote are copied to OUT_DIR (default tests/data/formats) as
``nicos_escan_time.dat`` and ``nicos_qscan_mon.dat``.  The counts come from the peer's detector (tasai's
simulated physics behind the peer's oracle), the file layout is NICOS's own."""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import nicospeer  # noqa: E402


def main(out: Path) -> None:
    from tasai.config import load_config
    from tasai_plugins.instruments.nicos import NicosTAS
    cfg, _ = load_config(str(HERE.parent / "examples" / "pilot_nicos.toml"), [])
    py, root = nicospeer.build_env(log=lambda s: print(s, file=sys.stderr))
    work = Path(tempfile.mkdtemp(prefix="nicos-scanfile-"))
    peer = nicospeer.NicosPeer(py, root, work, cfg, password="peer-secret")
    os.environ["NICOS_ROOT"] = str(root)
    os.environ["TASAI_NICOS_PASSWORD"] = "peer-secret"
    try:
        peer.start()
        cfg, _ = load_config(str(HERE.parent / "examples" / "pilot_nicos.toml"),
                             [f"instrument.options.port={peer.daemon_port}"])
        d = NicosTAS(cfg.instrument, window=cfg.window)
        try:
            d._connect(first=True)
            before = set(peer.scanfiles())
            d._run_wait("qscan((0.8, 0.8, 0, 3.0), (0, 0, 0, 1.0), 6, t=0.5, info='tasai test: E scan')", 600)
            new = sorted(set(peer.scanfiles()) - before)
            shutil.copy(new[-1], out / "nicos_escan_time.dat")
            before = set(peer.scanfiles())
            d._run_wait("qscan((0.7, 0.7, 0, 6.0), (0.05, 0.05, 0, 0), 5, mon=800, info='tasai test: Q scan')", 600)
            new = sorted(set(peer.scanfiles()) - before)
            shutil.copy(new[-1], out / "nicos_qscan_mon.dat")
        finally:
            d.close()
    finally:
        peer.stop()
    print(f"wrote {out / 'nicos_escan_time.dat'} and {out / 'nicos_qscan_mon.dat'} (peer folder {work})")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE / "data" / "formats")
