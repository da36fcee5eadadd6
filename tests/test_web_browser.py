"""The web view in a real browser: Debian's Chromium (``apt-get install chromium``), headless, driven by
Playwright pointed at the system binary (no browser download).  Marker ``browser``: excluded from the
default run, run by its own ``.ci/run`` step; skipped with the reason when Playwright or Chromium is missing.

* ``tasai run --web`` on the pilot (with the max-disagreement auditor): the page is opened while the run
  starts, waits for points, is screenshotted during the run and at its end; at the end the DOM's measured
  points (the counter and the points in the plot) equal the log's and the posterior table equals
  ``summary.json``'s, the parameter table the leader's fit.  Measured here: the page load time (navigation
  timing, and until the first full render) and the event-to-screen latency: from the moment a measurement's
  line is complete in ``log.jsonl`` (seen by a 2 ms poll in the test) to the moment the point is drawn in
  the page's plot (the page's own timestamp after Plotly's redraw; same machine, same clock) - median and
  90th percentile over every point measured while the page was open.
* the token in the browser: bound to 0.0.0.0, the page without the token is refused (401), with the token
  it renders, and the cookie it got carries the later requests (the event stream included).

``TASAI_WEB_ARTIFACTS=DIR`` copies the screenshots and a ``web-metrics.json`` there.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.browser, pytest.mark.timeout(900)]

ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "tasai" / "configs" / "pilot.toml"
PY = sys.executable
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage"]


def _chromium() -> str | None:
    for c in (os.environ.get("TASAI_CHROMIUM"), shutil.which("chromium"), "/usr/bin/chromium"):
        if c and os.path.isfile(c) and os.access(c, os.X_OK):
            return c
    return None


@pytest.fixture(scope="module")
def browser():
    for mod in ("starlette", "uvicorn", "plotly"):
        pytest.importorskip(mod, reason=f"the web view needs {mod}: pip install 'tasai[web]'")
    pw = pytest.importorskip("playwright.sync_api", reason="no Playwright for Python: pip install 'tasai[browser]'")
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium binary (Debian: apt-get install chromium; or set TASAI_CHROMIUM); "
                    "browsers are never downloaded")
    with pw.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


def _artifacts() -> Path | None:
    d = os.environ.get("TASAI_WEB_ARTIFACTS")
    if d:
        Path(d).mkdir(parents=True, exist_ok=True)
        return Path(d)
    return None


def _wait(page, expr: str, timeout: float, what: str):
    """Poll a JS expression through the DevTools protocol (the page's CSP forbids eval, so Playwright's
    wait_for_function cannot run in it - that is the point of the CSP)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = page.evaluate(expr)
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


_TAIL = r"""
import json, sys, time
path, off, buf, seen = sys.argv[1], 0, b"", set()
while True:
    try:
        with open(path, "rb") as f:
            f.seek(off)
            data = f.read()
    except FileNotFoundError:
        data = b""
    if data:
        now = time.time()
        off += len(data)
        *lines, buf = (buf + data).split(b"\n")
        for ln in lines:
            rec = json.loads(ln)
            if rec["kind"] == "measurement" and rec["data"]["seq"] not in seen:
                seen.add(rec["data"]["seq"])
                print(rec["data"]["seq"], repr(now), flush=True)
    time.sleep(0.001)
"""


class LogTail:
    """When each measurement's line became complete in log.jsonl (wall clock, polled every 1 ms by a separate
    process, so that the browser driver in this one cannot delay the timestamps)."""

    def __init__(self, procs, folder: Path):
        self.seen: dict[int, float] = {}
        self.p = procs.start([PY, "-c", _TAIL, str(folder / "log.jsonl")])
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.p.stdout:
            seq, t = line.split()
            self.seen[int(seq)] = float(t)

    def stop(self):
        time.sleep(0.2)
        self.p.kill()
        self._t.join(5)


def _records(folder: Path, kind: str) -> list[dict]:
    from tasai.data.runlog import read_records
    return [r["data"] for r in read_records(folder) if r["kind"] == kind]


def _dom(page) -> dict:
    return page.evaluate("""() => {
      const gd = document.getElementById('map');
      const measured = (gd.data || []).filter(t => t.meta === 'measured');
      return {
        n_text: document.getElementById('n-points').textContent,
        n_plot: measured.reduce((a, t) => a + t.x.length, 0),
        E_plot: measured.flatMap(t => Array.from(t.y)),
        posterior: Object.fromEntries([...document.querySelectorAll('#posterior-table tbody tr')]
                       .map(tr => [tr.dataset.model, tr.dataset.value])),
        params: Object.fromEntries([...document.querySelectorAll('#params-table tbody tr')]
                       .map(tr => [tr.dataset.param, tr.dataset.value])),
        posterior_source: document.getElementById('posterior-source').textContent,
        decision: document.getElementById('decision-list').textContent,
        map_label: document.getElementById('map-label').textContent,
        finished: document.getElementById('status').dataset.finished,
      };
    }""")


def test_live_pilot_in_chromium_dom_equals_log_and_summary(browser, procs, tmp_path):
    out = tmp_path / "run"
    art = _artifacts()
    p = procs.start([PY, "-m", "tasai", "run", str(PILOT), "--out", str(out), "-q", "--web", "--port", "0",
                     "--set", "audit.auditor=\"max_disagreement\""])
    url = procs.read_ready(p, marker="WEB ", timeout=60).split()[1]
    tail = LogTail(procs, out)
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    t_open = time.time()
    page.goto(url)
    _wait(page, "window.tasaiView && window.tasaiView.renders > 0", 30, "the first render")
    nav = page.evaluate("(() => { const n = performance.getEntriesByType('navigation')[0];"
                        " return {dcl: n.domContentLoadedEventEnd, load: n.loadEventEnd}; })()")
    first_render = page.evaluate("window.tasaiView.firstRenderMs")
    # during the run: points appear, and never more than the log holds
    _wait(page, "Number(document.getElementById('n-points').textContent) >= 30", 300, "30 points on the page")
    during = _dom(page)
    assert during["finished"] == "false" and int(during["n_text"]) <= len(_records(out, "measurement")) < 90
    shot_during = tmp_path / "web-pilot-during.png"
    page.screenshot(path=str(shot_during), full_page=True)
    # the end: summary.json reached the page and the leader's final map is drawn
    _wait(page, "document.getElementById('status').dataset.finished === 'true' && "
                "document.getElementById('posterior-source').textContent.includes('summary.json') && "
                "/fitted to 90 points/.test(document.getElementById('map-label').textContent)", 300, "the run's end")
    time.sleep(0.5)
    dom = _dom(page)
    shot_end = tmp_path / "web-pilot-end.png"
    page.screenshot(path=str(shot_end), full_page=True)
    tail.stop()
    meas = _records(out, "measurement")
    summary = json.loads((out / "summary.json").read_text())
    assert len(meas) == 90
    assert int(dom["n_text"]) == dom["n_plot"] == len(meas)                 # the DOM's points are the log's
    assert sorted(dom["E_plot"]) == sorted(m["E"] for m in meas)
    assert {k: float(v) for k, v in dom["posterior"].items()} == \
        {n: m["posterior"] for n, m in summary["models"].items()}            # exactly summary.json's
    lead = summary["leader"]
    assert {k: float(v) for k, v in dom["params"].items()} == \
        {k: v["value"] for k, v in summary["models"][lead]["params"].items()}
    assert "max_disagreement" in dom["decision"]
    assert not errors, errors
    # event-to-screen latency over the points measured while the page was open
    v = page.evaluate("({shown: window.tasaiView.shownAt, seen: window.tasaiView.seenAt, recv: window.tasaiView.recvAt})")
    shown = v["shown"]
    keys = [s for s, t in tail.seen.items() if t > t_open and str(s) in shown and str(s) in v["seen"]]
    lat = [float(shown[str(s)]) / 1000.0 - tail.seen[s] for s in keys]
    # where it goes: log line -> read by the server; -> message in the page; -> drawn
    parts = {name: 1000 * statistics.median(vals) for name, vals in (
        ("file_to_server_ms", [v["seen"][str(s)] / 1000.0 - tail.seen[s] for s in keys]),
        ("server_to_page_ms", [(v["recv"][str(s)] - v["seen"][str(s)]) / 1000.0 for s in keys]),
        ("page_to_screen_ms", [(shown[str(s)] - v["recv"][str(s)]) / 1000.0 for s in keys]))} if keys else {}
    res = page.evaluate("(() => { const r = performance.getEntriesByType('resource')"
                        ".find(e => e.name.endsWith('plotly.min.js')); return r ? r.responseEnd - r.startTime : null; })()")
    assert len(lat) >= 60, f"only {len(lat)} points were measured while the page was open"
    assert min(lat) > 0                                  # drawn after the line existed (same clock)
    med = statistics.median(lat)
    p90 = sorted(lat)[int(0.9 * (len(lat) - 1))]
    metrics = {"load_dom_content_loaded_ms": nav["dcl"], "load_event_end_ms": nav["load"],
               "first_render_ms": first_render, "latency_median_ms": 1000 * med, "latency_p90_ms": 1000 * p90,
               "latency_max_ms": 1000 * max(lat), "latency_n": len(lat), "latency_median_parts": parts,
               "plotly_js_fetch_ms": res, "points": len(meas), "loadavg_1min": os.getloadavg()[0]}
    print("WEB-METRICS " + json.dumps(metrics))
    assert med < 1.5, metrics          # a live view: event to screen (measured 0.2-0.7 s on a loaded 2-core box)
    if art:
        shutil.copy(shot_during, art / shot_during.name)
        shutil.copy(shot_end, art / shot_end.name)
        (art / "web-metrics.json").write_text(json.dumps(metrics, indent=2))
    page.close()
    p.send_signal(2)
    assert p.wait(20) == 0


def test_token_in_the_browser(browser, procs, tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([PY, "-m", "tasai", "run", str(PILOT), "--out", str(out), "-q", "--set", "run.budget=20",
                        "--set", "discovery.grid_points=10", "--set", "discovery.max_points=12",
                        "--set", "discovery.min_active=3"], capture_output=True, text=True, timeout=300,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr[-2000:]
    p = procs.start([PY, "-m", "tasai", "watch", "--web", "--folder", str(out), "--host", "0.0.0.0", "--port", "0"])
    url = procs.read_ready(p, marker="WEB ").split()[1]
    base, token = re.fullmatch(r"(http://127\.0\.0\.1:\d+/)\?token=(\S+)", url).groups()
    ctx = browser.new_context()
    page = ctx.new_page()
    resp = page.goto(base)
    assert resp.status == 401 and "token" in page.inner_text("body")
    assert page.goto(base + "state.json").status == 401
    assert page.goto(base + "?token=not-" + token).status == 401
    assert page.goto(url).status == 200
    _wait(page, "window.tasaiView && window.tasaiView.renders > 0 && "
                "document.getElementById('status').dataset.finished === 'true'", 60, "the page with the token")
    assert int(page.inner_text("#n-points")) == len(_records(out, "measurement")) == 20
    # the cookie set by the tokened URL now carries a bare URL (and the page's own event stream)
    resp = page.goto(base)
    assert resp.status == 200
    _wait(page, "window.tasaiView && window.tasaiView.renders > 0", 60, "the page by cookie")
    # a fresh browser context (no cookie) is refused again
    other = browser.new_context().new_page()
    assert other.goto(base).status == 401
    if _artifacts():
        page.screenshot(path=str(_artifacts() / "web-token-page.png"))
        other.screenshot(path=str(_artifacts() / "web-token-refused.png"))
    ctx.close()


_FREEZE = r"""
import json, os, signal, sys, time
path, pid, at = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
off, buf = 0, b""
while True:
    try:
        with open(path, "rb") as f:
            f.seek(off)
            data = f.read()
    except FileNotFoundError:
        data = b""
    off += len(data)
    *lines, buf = (buf + data).split(b"\n")
    for ln in lines:
        rec = json.loads(ln)
        if rec["kind"] == "measurement" and rec["data"]["seq"] == at:
            os.kill(pid, signal.SIGSTOP)
            print("STOPPED", flush=True)
            sys.exit(0)
    time.sleep(0.0005)
"""


def test_watch_folder_follows_a_live_run_and_marks_the_queue(browser, procs, tmp_path):
    """``tasai watch --web --folder`` on a run in another process; the run is frozen (SIGSTOP, by a tail that
    watches its log) right after the first point of batch 6, so the page must show the rest of that batch as
    queued - with the audit probes the max-disagreement auditor put in it - then SIGCONT and the run ends."""
    out = tmp_path / "run"
    run = procs.start([PY, "-m", "tasai", "run", str(PILOT), "--out", str(out), "-q",
                       "--set", "audit.auditor=\"max_disagreement\""])
    freeze = procs.start([PY, "-c", _FREEZE, str(out / "log.jsonl"), str(run.pid), "30"])
    deadline = time.monotonic() + 60
    while not (out / "config.json").is_file():
        assert time.monotonic() < deadline and run.poll() is None, "the run folder never appeared"
        time.sleep(0.01)
    w = procs.start([PY, "-m", "tasai", "watch", "--web", "--folder", str(out), "--port", "0"])
    url = procs.read_ready(w, marker="WEB ").split()[1]
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.goto(url)
    assert procs.read_ready(freeze, marker="STOPPED", timeout=300)
    try:
        _wait(page, "Number(document.getElementById('n-points').textContent) === 31 && "
                    "document.querySelectorAll('#queue-list li.pending').length === 4 && document.querySelectorAll('#queue-list li.measured').length === 1", 30, "31 points and 4 queued")
        queued = [e for e in _records(out, "event") if e["type"] == "batch_queued"][-1]["data"]["planned"]
        time.sleep(0.3)
        dom = _dom(page)
        n_queue_plot = page.evaluate("document.getElementById('map').data.find(t => t.meta === 'queued').x.length")
        items = page.evaluate("[...document.querySelectorAll('#queue-list li.pending')].map(li => li.textContent)")
        shot = tmp_path / "web-pilot-queued.png"
        page.screenshot(path=str(shot), full_page=True)
    finally:
        os.kill(run.pid, signal.SIGCONT)
    assert dom["finished"] == "false" and int(dom["n_text"]) == dom["n_plot"] == 31
    assert n_queue_plot == 4 and len(queued) == 5
    menu = [q["menu_id"] for q in queued[1:] if q.get("menu_id")]
    assert all(any(m in it for it in items) for m in menu)           # the queued audit probes are named
    assert run.wait(300) == 0
    _wait(page, "document.getElementById('status').dataset.finished === 'true' && "
                "document.getElementById('posterior-source').textContent.includes('summary.json')", 120, "the end")
    assert int(page.inner_text("#n-points")) == len(_records(out, "measurement")) == 90
    if _artifacts():
        shutil.copy(shot, _artifacts() / shot.name)


def test_bus_view_of_a_distributed_run_with_an_llm_committee(browser, procs, tmp_path, monkeypatch, tcp_endpoint):
    """Three processes on loopback (instrument host, auditor host running an LLM committee against loopback
    Anthropic/OpenAI/Gemini servers, planner) and ``tasai watch --web --connect``: the page shows the points
    as the instrument host publishes them, and the committee's decision - decider, injected ids, rationale -
    and its calls; at the end the posterior equals the planner's summary.json (it travels in run_finished)."""
    from llm_servers import FAKE_KEYS, LLMServer, Reply, committee_members, without_keys

    def first_row(api, body):
        ids = re.findall(r"(D\d{2}) \| ", json.dumps(body))
        return Reply(json.dumps({"mode": "physics", "inject_ids": ids[:1],
                                 "reason": f"row {ids[0] if ids else '-'} splits the leader from the runner-up"}))
    keys = dict(FAKE_KEYS)
    without_keys(monkeypatch, tmp_path)
    servers = [LLMServer(first_row) for _ in range(3)]
    try:
        members = committee_members(*servers)
        sets = [a for o in ["run.budget=40", "discovery.grid_points=10", "discovery.max_points=15",
                            "discovery.min_active=3", 'audit.auditor="llm_committee"',
                            f"audit.committee.members=[{members}]", "audit.committee.timeout=10"]
                for a in ("--set", o)]
        inst = procs.start([PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", tcp_endpoint, *sets])
        procs.read_ready(inst)
        aud = procs.start([PY, "-m", "tasai", "auditor", "serve", str(PILOT), "--connect", tcp_endpoint, *sets],
                          env=keys)
        procs.read_ready(aud)
        w = procs.start([PY, "-m", "tasai", "watch", "--web", "--port", "0", "--connect", tcp_endpoint,
                         "--run-id", "pilot-s0", "--config", str(PILOT), *sets])
        url = procs.read_ready(w, marker="WEB ").split()[1]
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        _wait(page, "window.tasaiView && window.tasaiView.renders > 0", 30, "the first render")
        out = tmp_path / "dist"
        plan = procs.start([PY, "-m", "tasai", "run", str(PILOT), "--out", str(out), "-q", "--connect",
                            tcp_endpoint, *sets])
        _wait(page, "/LLM call/.test(document.getElementById('decision-list').textContent) && "
                    "/reason/.test(document.getElementById('decision-list').textContent)", 240, "a committee decision")
        mid = tmp_path / "web-bus-llm-during.png"
        page.screenshot(path=str(mid), full_page=True)
        assert plan.wait(300) == 0
        _wait(page, "document.getElementById('status').dataset.finished === 'true'", 60, "the run's end")
        time.sleep(0.5)
        dom = _dom(page)
        end = tmp_path / "web-bus-llm-end.png"
        page.screenshot(path=str(end), full_page=True)
        meas = _records(out, "measurement")
        summary = json.loads((out / "summary.json").read_text())
        assert int(dom["n_text"]) == dom["n_plot"] == len(meas) == 40
        assert {k: float(v) for k, v in dom["posterior"].items()} == \
            {n: m["posterior"] for n, m in summary["models"].items()}
        last = _records(out, "audit")[-1]["decision"]
        assert last["provider"] in {"anthropic", "openai", "gemini"} and not last["fallback"]
        assert last["reason"] in dom["decision"] and f"{last['provider']}/{last['model']}" in dom["decision"]
        src = page.inner_text("#source")             # liveliness: the hosts stay, the planner has gone
        assert "instrument:up" in src and "auditor:up" in src and "planner:DOWN" in src
        assert not errors, errors
        if _artifacts():
            shutil.copy(mid, _artifacts() / mid.name)
            shutil.copy(end, _artifacts() / end.name)
    finally:
        for s in servers:
            s.close()
