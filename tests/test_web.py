"""The web view (``tasai watch --web``, ``tasai run --web``) without a browser: the real uvicorn server in a
subprocess, asked over loopback HTTP.

* a run folder is replayed: the snapshot's points, queue, final posterior and leader's parameters equal the
  log's and ``summary.json``'s; the event stream starts with that snapshot;
* the token: bound to 0.0.0.0 every request without the token (or with a wrong one) is refused with 401,
  the printed token opens the page (then a cookie or a bearer header suffices);
* read-only: every route answers GET only (POST/PUT/DELETE -> 405), a foreign Host header is refused on
  loopback, the page's scripts come from the server itself (no CDN);
* the bus: ``tasai watch --web --connect`` shows what a planner publishes (points, posterior, the audit
  decision's reason, the final posterior) and never publishes anything;
* CLI usage errors exit 2 with one line.
The browser tests are in ``test_web_browser.py`` (marker ``browser``).
"""
from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("starlette", reason="the web view needs starlette (pip install 'tasai[web]')")
pytest.importorskip("uvicorn", reason="the web view needs uvicorn (pip install 'tasai[web]')")
pytest.importorskip("plotly", reason="the web view serves the plotly package's plotly.min.js (pip install 'tasai[web]')")

from test_bus import TinyModel, hub, make_request, planner_bus  # noqa: E402,F401  (fixtures)

pytestmark = pytest.mark.timeout(180)
ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "tasai" / "configs" / "pilot.toml"
PY = sys.executable
SHORT = ["run.budget=30", "discovery.grid_points=10", "discovery.max_points=15", "discovery.min_active=3",
         "run.batch_size=5", "audit.auditor=\"max_disagreement\""]


def _sets(o):
    return [a for s in o for a in ("--set", s)]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("web") / "run"
    r = subprocess.run([PY, "-m", "tasai", "run", str(PILOT), "--out", str(out), "-q", *_sets(SHORT)],
                       capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def _web_url(procs, p) -> str:
    line = procs.read_ready(p, marker="WEB ")
    return line.split()[1]


def _get(url: str, headers: dict | None = None, method: str = "GET", timeout: float = 10.0):
    req = urllib.request.Request(url, headers=headers or {}, method=method)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def _records(folder: Path, kind: str) -> list[dict]:
    from tasai.data.runlog import read_records
    return [r["data"] for r in read_records(folder) if r["kind"] == kind]


def _wait_state(base: str, pred, timeout: float = 30.0, headers=None) -> dict:
    end = time.monotonic() + timeout
    st = None
    while time.monotonic() < end:
        code, _, body = _get(base + "state.json", headers)
        if code == 200:
            st = json.loads(body)
            if pred(st):
                return st
        time.sleep(0.05)
    raise AssertionError(f"state never matched; last: {json.dumps(st)[:2000] if st else None}")


def test_folder_replay_equals_log_and_summary_and_is_read_only(short_run, procs):
    p = procs.start([PY, "-m", "tasai", "watch", "--web", "--folder", str(short_run), "--port", "0"])
    url = _web_url(procs, p)
    assert re.fullmatch(r"http://127\.0\.0\.1:\d+/", url)               # loopback and no token by default
    st = _wait_state(url, lambda s: s["final"] is not None and s["final"]["source"] == "summary.json"
                     and s["map"] is not None and s["map"]["label"].endswith(f"fitted to {s['final']['n']} points"))
    meas = _records(short_run, "measurement")
    summary = json.loads((short_run / "summary.json").read_text())
    assert [pt["seq"] for pt in st["points"]] == [m["seq"] for m in meas]
    assert [(pt["E"], pt["phase"], pt["menu_id"]) for pt in st["points"]] == \
        [(m["E"], m["provenance"]["phase"], m["provenance"]["menu_id"]) for m in meas]
    assert st["final"]["posterior"] == {n: m["posterior"] for n, m in summary["models"].items()}
    lead = summary["leader"]
    assert st["params"]["model"] == lead
    assert {k: v["value"] for k, v in st["params"]["params"].items()} == \
        {k: v["value"] for k, v in summary["models"][lead]["params"].items()}
    assert st["queue"] == [] and st["status"]["finished"] and st["status"]["n"] == len(meas)
    assert st["status"]["count_s"] == pytest.approx(sum(m["count_time"] for m in meas))
    # the posterior history is the batches' (the log's batch_planned events)
    bp = [e["data"] for e in _records(short_run, "event") if e["type"] == "batch_planned"]
    assert [(r["n"], r["posterior"]) for r in st["posterior"]] == [(b["n_measurements"], b["posterior"]) for b in bp]
    # the audited batches' decision reached the view (the last audit event's reason)
    audits = [e["data"] for e in _records(short_run, "event") if e["type"] == "audit"]
    assert audits and st["decision"]["audit"]["reason"] == audits[-1]["reason"] and audits[-1]["reason"]
    # the map is a candidate's (the leader's, fitted), never the truth
    assert st["map"]["label"].startswith(f"leader {lead}")
    assert len(st["map"]["z"]) == 60 and len(st["map"]["z"][0]) == 61
    # read-only: no route takes anything but GET; a foreign Host is refused (no DNS rebinding)
    for path in ("", "events", "state.json", "static/app.js", "static/plotly.min.js"):
        for method in ("POST", "PUT", "DELETE", "PATCH"):
            assert _get(url + path, method=method)[0] == 405, (path, method)
    assert _get(url, {"Host": "evil.example:80"})[0] == 400
    # the page loads its scripts from this server only; plotly.min.js is the plotly package's own copy
    code, hdr, html = _get(url)
    assert code == 200 and b'src="/static/plotly.min.js"' in html and b"http" not in html.split(b"<body>")[0]
    assert "default-src 'self'" in hdr["content-security-policy"]
    import plotly
    code, _, js = _get(url + "static/plotly.min.js")
    assert code == 200 and js == (Path(plotly.__file__).parent / "package_data" / "plotly.min.js").read_bytes()
    # the event stream opens with the same snapshot
    with urllib.request.urlopen(url + "events", timeout=10) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        first = r.readline().decode()
    snap = json.loads(first.removeprefix("data: "))
    assert snap["type"] == "snapshot" and len(snap["points"]) == len(meas)


def test_token_is_required_on_every_request_when_bound_beyond_loopback(short_run, procs):
    p = procs.start([PY, "-m", "tasai", "watch", "--web", "--folder", str(short_run), "--host", "0.0.0.0",
                     "--port", "0"])
    url = _web_url(procs, p)
    m = re.fullmatch(r"(http://127\.0\.0\.1:\d+/)\?token=([A-Za-z0-9_\-]{20,})", url)
    assert m, url
    base, token = m.groups()
    for path in ("", "events", "state.json", "static/app.js", "static/plotly.min.js", "static/style.css", "nope"):
        code, _, body = _get(base + path)
        assert code == 401 and b"token" in body, (path, code)
        assert _get(base + path + "?token=" + token[:-1] + "x")[0] == 401
        assert _get(base + path, {"Authorization": "Bearer wrong"})[0] == 401
        assert _get(base + path, {"Cookie": "tasai_token=wrong"})[0] == 401
    code, hdr, _ = _get(url)
    assert code == 200 and f"tasai_token={token}" in hdr["set-cookie"] and "HttpOnly" in hdr["set-cookie"]
    assert _get(base + "state.json", {"Cookie": f"tasai_token={token}"})[0] == 200
    assert _get(base + "static/app.js", {"Authorization": f"Bearer {token}"})[0] == 200
    # with the token, any Host is fine (the token is the protection), yet still nothing but GET
    assert _get(base + "state.json?token=" + token, method="POST")[0] == 405


def test_run_web_serves_the_run_live_and_stays_up(tmp_path, procs):
    out = tmp_path / "run"
    p = procs.start([PY, "-m", "tasai", "run", str(PILOT), "--out", str(out), "-q", "--web", "--port", "0",
                     *_sets(SHORT)])
    url = _web_url(procs, p)
    seen = []
    st = _wait_state(url, lambda s: (seen.append(len(s["points"])) or True) and s["final"] is not None
                     and s["final"]["source"] == "summary.json", timeout=150)
    assert len(st["points"]) == len(_records(out, "measurement")) == 30
    assert any(0 < n < 30 for n in seen)                     # it was watched while measuring, not only after
    assert p.poll() is None                                   # the page stays up after the run
    p.send_signal(2)
    assert p.wait(15) == 0


def test_bus_view_shows_what_the_planner_publishes(hub, planner_bus, procs):
    from conftest import wait_for
    from tasai.run.bus import EventPublisher, RemoteInstrument
    bus, drv, server, ep = hub
    p = procs.start([PY, "-m", "tasai", "watch", "--web", "--connect", ep, "--run-id", "r1", "--port", "0"])
    url = _web_url(procs, p)
    pub = EventPublisher(planner_bus)
    assert wait_for(lambda: pub._events.matching_status.matching, 10.0)
    ri = RemoteInstrument(planner_bus, TinyModel())
    pub.event("run_started", seq=0, t=0.0, run_id="r1", budget=10)
    pub.event("phase_changed", seq=0, t=0.0, phase="physics")
    pub.event("batch_queued", seq=0, t=0.0, batch=1, mode="physics", planned=[
        {"h": 0.5, "k": 0.0, "l": 0.0, "E": 10.0, "phase": "physics"},
        {"h": 0.6, "k": 0.0, "l": 0.0, "E": 12.5, "phase": "audit", "menu_id": "D03"}])
    pub.event("audit", seq=0, t=0.0, batch=1, mode="physics", inject_ids=["D03"], auditor="llm_committee",
              reason="D03 separates M4 from M2 at the zone boundary", provider="fake", model="m", fallback=False)
    ri.measure(make_request(0, E=10.0))
    st = _wait_state(url, lambda s: len(s["points"]) == 1 and len(s["queue"]) == 1)
    assert st["queue"][0]["menu_id"] == "D03" and st["status"]["phase"] == "physics"
    assert st["decision"]["audit"]["reason"].startswith("D03 separates") and st["decision"]["audit"]["inject_ids"] == ["D03"]
    assert st["status"]["alive"].get("instrument") is True
    pub.event("batch_planned", seq=1, t=90.0, batch=1, mode="physics", posterior={"M1": 0.25, "M4": 0.75},
              leader="M4", evidence_ratio=3.0, injected=["D03"],
              leader_params={"J1": {"value": 1.2, "stderr": 0.1, "free": True}})
    pub.event("run_finished", seq=1, t=95.0, n_measurements=1, leader="M4", posterior={"M1": 0.2, "M4": 0.8})
    st = _wait_state(url, lambda s: s["status"]["finished"])
    assert st["posterior"] == [{"n": 1, "posterior": {"M1": 0.25, "M4": 0.75}}]
    assert st["final"]["posterior"] == {"M1": 0.2, "M4": 0.8} and st["params"]["params"]["J1"]["stderr"] == 0.1
    assert st["decision"]["injected"] == ["D03"]
    assert server.counted == 1                     # the view never asked the instrument for anything


def test_web_routes_are_get_only():
    from tasai.integrations.web import build_app
    app = build_app(lambda: None).app
    for r in app.routes:
        methods = getattr(r, "methods", None)
        assert methods is None or methods <= {"GET", "HEAD"}, r.path     # a Mount (static files) is GET-only too


@pytest.mark.parametrize("args,msg", [
    (["watch", "--folder", "x"], "--folder: the run-folder view is the web page; add --web"),
    (["watch", "--web", "--folder", "/nonexistent"], "not a tasai run folder"),
    (["watch", "--connect", "tcp/127.0.0.1:1", "--run-id", "r", "--port", "9"], "--port: only used with --web"),
    (["watch", "--web", "--port", "70000", "--folder", "x"], "--port: 70000 is not a port"),
    (["watch", "--web", "--connect", "tcp/127.0.0.1:1"], "--run-id:"),
    (["run", "--host", "0.0.0.0"], "--host: only used with --web"),
])
def test_web_usage_errors_exit_2_with_one_line(args, msg):
    r = subprocess.run([PY, "-m", "tasai", *args], capture_output=True, text=True, timeout=60,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_port_in_use_is_a_usage_error(short_run):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([PY, "-m", "tasai", "watch", "--web", "--folder", str(short_run), "--port", str(port)],
                           capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert r.returncode == 2 and f"--port: cannot listen on 127.0.0.1:{port}" in r.stderr, r.stderr
