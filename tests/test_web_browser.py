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


class LogTail:
    """When each measurement's line became complete in log.jsonl (wall clock, polled every 2 ms)."""

    def __init__(self, folder: Path):
        self.path = folder / "log.jsonl"
        self.seen: dict[int, float] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        off, buf = 0, b""
        while not self._stop.is_set():
            try:
                with open(self.path, "rb") as f:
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
                    if rec["kind"] == "measurement":
                        self.seen.setdefault(rec["data"]["seq"], now)
            time.sleep(0.002)

    def stop(self):
        self._stop.set()
        self._t.join(2)


def _records(folder: Path, kind: str) -> list[dict]:
    from tasai.runlog import read_records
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
    tail = LogTail(out)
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
    assert during["finished"] == "false" and int(during["n_text"]) <= len(_records(out, "measurement"))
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
    shown = page.evaluate("window.tasaiView.shownAt")
    lat = [float(shown[str(s)]) / 1000.0 - t for s, t in tail.seen.items() if t > t_open and str(s) in shown]
    assert len(lat) >= 60, f"only {len(lat)} points were measured while the page was open"
    assert min(lat) > 0                                  # drawn after the line existed (same clock)
    med = statistics.median(lat)
    p90 = sorted(lat)[int(0.9 * (len(lat) - 1))]
    metrics = {"load_dom_content_loaded_ms": nav["dcl"], "load_event_end_ms": nav["load"],
               "first_render_ms": first_render, "latency_median_ms": 1000 * med, "latency_p90_ms": 1000 * p90,
               "latency_max_ms": 1000 * max(lat), "latency_n": len(lat), "points": len(meas)}
    print("WEB-METRICS " + json.dumps(metrics))
    assert med < 1.0, metrics                            # a live view: well under a second, event to screen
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
