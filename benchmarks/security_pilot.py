"""The distributed pilot secured (TLS, users, roles, signed replies) against the open one, in one run.

    python benchmarks/security_pilot.py --out benchmarks/results/security/pilot.json [--repeats 2]
        [--open-python /path/to/old/venv/bin/python] [--budget 40]

Variants, interleaved ``--repeats`` times on loopback, each an instrument host (``tasai instrument serve``) and a
planner (``tasai run --connect``) as separate processes, the same short pilot and seed:

* ``open-main`` (only with ``--open-python``): the code before issue 28 (no authentication, no access control,
  no signatures), run by that interpreter (e.g. a venv with an editable install of an older checkout);
* ``insecure``: this code with ``--insecure`` (no authentication, no access control, no TLS; the host still
  signs and the planner verifies with the key beside the host's credential file);
* ``secured``: this code with a private CA, a TLS endpoint, a users file with roles (planner, auditor,
  watcher), the host's own Ed25519 key and the planner configured with the user, the CA and the public key.

Reported: the planner's wall time (process start to exit), median over the repeats, and the measurements,
which must be identical across the variants (the same seed; security changes nothing measured).  The request
ids of this code carry the run nonce, so measurements are compared without their ids.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "tasai" / "configs" / "pilot.toml"
SHORT = ["discovery.grid_points=10", "discovery.max_points=15", "discovery.min_active=3", "run.batch_size=5",
         'audit.auditor="max_disagreement"']


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(extra=None):
    e = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    e.update(extra or {})
    return e


def _sets(xs):
    return [a for x in xs for a in ("--set", x)]


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_pki(d: Path) -> dict[str, str]:
    """A throwaway CA, the host's TLS certificate (SAN localhost, 127.0.0.1), the users file and the host's
    Ed25519 signing key - what docs/security.md tells a facility to make."""
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=tasai-test-ca",
             "-keyout", "ca.key", "-out", "ca.pem", cwd=d)
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=instrument-host", "-keyout", "instr.key",
             "-out", "instr.csr", cwd=d)
    _openssl("x509", "-req", "-in", "instr.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-days", "2",
             "-extfile", "ext.cnf", "-out", "instr.pem", cwd=d)
    _openssl("genpkey", "-algorithm", "ed25519", "-out", "host.key", cwd=d)
    _openssl("pkey", "-in", "host.key", "-pubout", "-out", "host.pub", cwd=d)
    users = d / "users.txt"
    users.write_text("alice:Alice-planner-pw-7\nllm:Auditor-pw-8\nviewer:Viewer-pw-9\n")
    for f in ("users.txt", "host.key", "instr.key", "ca.key"):
        os.chmod(d / f, 0o600)
    return {"dir": str(d)}


def run_variant(name: str, py: str, d: Path, budget: int, out: Path) -> dict:
    port = _port()
    over = SHORT + [f"run.budget={budget}"]
    env = _env({"TASAI_BUS_DIR": str(d / f"bus-{name}")})
    host_extra, plan_extra = [], []
    if name in ("open-main",):
        ep_l = ep_c = f"tcp/127.0.0.1:{port}"
    elif name == "insecure":
        ep_l = ep_c = f"tcp/127.0.0.1:{port}"
        host_extra = ["--insecure"]
        plan_extra = _sets(["bus.insecure=true"])
    else:
        ep_l, ep_c = f"tls/127.0.0.1:{port}", f"tls/localhost:{port}"
        host_extra = _sets([f'bus.users_file="{d / "users.txt"}"',
                            'bus.roles={planner=["alice"], auditor=["llm"], watcher=["viewer"]}',
                            f'bus.tls_cert="{d / "instr.pem"}"', f'bus.tls_key="{d / "instr.key"}"',
                            f'bus.host_key="{d / "host.key"}"'])
        plan_extra = _sets(['bus.user="alice"', 'bus.password_env="TASAI_BENCH_PW"', f'bus.tls_root_ca="{d / "ca.pem"}"',
                            f'bus.host_public_key="{d / "host.pub"}"'])
        env["TASAI_BENCH_PW"] = "Alice-planner-pw-7"
    host = subprocess.Popen([py, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", ep_l, *_sets(over),
                             *host_extra], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    ready = host.stdout.readline().strip()
    if not ready.startswith("READY"):
        host.kill()
        raise RuntimeError(f"{name}: host did not start: {ready} {host.stderr.read()[-2000:]}")
    t0 = time.perf_counter()
    r = subprocess.run([py, "-m", "tasai", "run", str(PILOT), "--out", str(out), "-q", "--connect", ep_c,
                        *_sets(over), *plan_extra], capture_output=True, text=True, env=env, timeout=1800,
                       stdin=subprocess.DEVNULL, cwd=out.parent)
    wall = time.perf_counter() - t0
    host.stdin.close()
    host.wait(30)
    err = host.stderr.read()
    if r.returncode != 0:
        raise RuntimeError(f"{name}: planner rc {r.returncode}: {r.stderr[-2000:]}")
    meas = []
    for line in (out / "log.jsonl").read_text().splitlines():
        rec = json.loads(line.rsplit(', "crc32"', 1)[0] + "}") if '"crc32"' in line else json.loads(line)
        if rec["kind"] == "measurement":
            m = dict(rec["data"])
            m.pop("request_id", None)
            meas.append(m)
    return {"variant": name, "wall_s": round(wall, 2), "n_measurements": len(meas), "ready": ready,
            "tracebacks": (r.stderr + err).count("Traceback"), "measurements": meas}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--budget", type=int, default=40)
    ap.add_argument("--open-python", help="interpreter of the code before issue 28 (the open baseline)")
    args = ap.parse_args(argv)
    variants = (["open-main"] if args.open_python else []) + ["insecure", "secured"]
    rows = []
    with tempfile.TemporaryDirectory() as td:
        d = Path(td)
        make_pki(d)
        for rep in range(args.repeats):
            for v in variants:
                out = d / f"{v}-{rep}" / "run"
                out.parent.mkdir()
                py = args.open_python if v == "open-main" else sys.executable
                row = run_variant(v, py, d, args.budget, out)
                row["repeat"] = rep
                rows.append(row)
                print(f"{v} repeat {rep}: {row['wall_s']} s, {row['n_measurements']} measurements", flush=True)
    ref = rows[0]["measurements"]
    same = all(r["measurements"] == ref for r in rows)
    summary = {}
    for v in variants:
        walls = [r["wall_s"] for r in rows if r["variant"] == v]
        summary[v] = {"median_wall_s": round(statistics.median(walls), 2), "walls_s": walls}
    base = "open-main" if args.open_python else "insecure"
    over = summary["secured"]["median_wall_s"] - summary[base]["median_wall_s"]
    result = {"command": "python benchmarks/security_pilot.py " + " ".join(argv or sys.argv[1:]),
              "budget": args.budget, "repeats": args.repeats, "variants": summary,
              "overhead_vs": base, "overhead_s": round(over, 2),
              "overhead_pct": round(100 * over / summary[base]["median_wall_s"], 1),
              "identical_measurements": same, "load_avg_start": os.getloadavg(),
              "runs": [{k: v for k, v in r.items() if k != "measurements"} for r in rows]}
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "runs"}, indent=1))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
