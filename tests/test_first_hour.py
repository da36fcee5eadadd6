"""The first hour, part two (issue 33): each mishap a new user met, asserted as it now behaves, with real
``tasai`` processes where the mishap is a CLI behaviour (the house style of tests/test_mishaps.py).

Limits fail at the start with the real reason: every limit the instrument host enforces is checked against
the config before the first move (one line, exit 2, no run folder); a batch the host refuses entirely stops
the run with the refusals' reasons; an unknown model name names its ``[[models]]`` entry."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "tasai" / "configs" / "pilot.toml"
PY = sys.executable
FAST = ["run.budget=10", "discovery.grid_points=5", "discovery.max_points=5", "window.n_h=21", "window.n_e=20",
        "inference.mcmc=false"]


def _sets(xs):
    return [a for s in xs for a in ("--set", s)]


def _env(**kw):
    return dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", **kw)


def _cli(args, cwd, timeout=240, env=None):
    return subprocess.run([PY, "-m", "tasai", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env=env or _env(), stdin=subprocess.DEVNULL)


def _one_line(r, status: int) -> str:
    assert r.returncode == status, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


# before -> after (issue 33.2 and 28.6): the exact line each bad limit now gives
LIMITS = [
    # was: "the info_rate refinement policy needs ctx.inference" after a run folder was made
    ("run.count_time=5000", "run.count_time: 5000 s is outside instrument.count_time_limits [0.1, 3600] s "
                            "(the instrument would refuse every request)"),
    # was: a pydantic traceback and a half-made run folder
    ("run.count_time=200000", "run.count_time: 200000 s is outside instrument.count_time_limits [0.1, 3600] s"),
    ("run.count_time=inf", "run.count_time: must be a finite number (got inf)"),
    ("run.count_time=1e9", "run.count_time: 1e+09 s is outside instrument.count_time_limits [0.1, 3600] s"),
    # was: accepted, and the host's energy check silently off (NaN compares false)
    ("instrument.e_limits=[nan,nan]", "instrument.e_limits[0]: must be a finite number (got nan)"),
    ("instrument.e_limits=[30,-5]", "instrument.e_limits: [30, -5] meV: the lower limit must be below the upper one"),
    # was: accepted
    ("instrument.limits.a3=[-1e9,1e9]", "instrument.limits.a3: [-1e+09, 1e+09] degrees: a motor limit must lie "
                                        "within [-360, 360] degrees"),
    ("instrument.limits.a4=[100,-100]", "instrument.limits.a4: [100, -100] degrees: the lower limit must be below "
                                        "the upper one"),
    ("instrument.count_time_limits=[-1,3600]", "instrument.count_time_limits: [-1, 3600] s: need 0 < lower <= "
                                               "upper <= 100000 s"),
    ("instrument.count_time_limits=[600,60]", "instrument.count_time_limits: [600, 60] s: need 0 < lower <= upper"),
    ("instrument.start=[nan,0,0,5]", "instrument.start[0]: must be a finite number (got nan)"),
    ("instrument.lattice=[4,4,0,90,90,90]", "instrument.lattice: lattice lengths must be > 0 A, got [4.0, 4.0, 0.0]"),
    # a seed the host would refuse: named before the first move
    ("seeds=[[0.6,3.0],[0.9,80.0]]", "seeds[1]: (H, E) = (0.9, 80) is outside the window H in [0.5, 1.7], "
                                     "E in [0.5, 30] meV"),
    # was: "model: unknown analytic model ..." without saying which of the four [[models]]
    ("models.M2.model=afm_sqare", "models[1] (M2).model: unknown analytic model 'afm_sqare'; Did you mean "
                                  "'afm_square'?"),
    ("models.M3.backend=analytc", "models[2] (M3).backend: Unknown forward backend 'analytc'. Did you mean "
                                  "'analytic'?"),
    ("models.M2.backend_options.lattise=[4,4,10]", "models[1] (M2).backend_options.lattise: unknown key"),
]


@pytest.mark.parametrize("override, expected", LIMITS, ids=[o for o, _ in LIMITS])
def test_a_bad_limit_fails_at_the_start_in_one_line(tmp_path, override, expected):
    out = tmp_path / "r"
    r = _cli(["run", "--set", override, "--out", str(out), "-q"], tmp_path)
    line = _one_line(r, 2)
    assert line.startswith(f"tasai: error: {expected}"), line
    assert not out.exists()              # nothing made: no half-made run folder
    assert r.stdout == ""


def test_the_same_checks_guard_the_instrument_host(tmp_path, tcp_endpoint):
    """The instrument host validates its config the same way: it refuses to start (one line, 2) instead of
    serving with its energy check switched off."""
    r = _cli(["instrument", "serve", str(PILOT), "--listen", tcp_endpoint, "--set", "instrument.e_limits=[nan,nan]"],
             tmp_path, timeout=60)
    assert _one_line(r, 2) == "tasai: error: instrument.e_limits[0]: must be a finite number (got nan)"


def test_a_batch_refused_entirely_stops_the_run_with_the_reasons(procs, tcp_endpoint, tmp_path):
    """The host is configured with tighter count-time limits than the planner's copy of the config: every
    request of the first batch is refused.  The run stops there with the host's reason (exit 1, one line after
    the summary), logs every refusal and finishes its folder - never "the info_rate refinement policy needs
    ctx.inference" (what a run without measurements met in the physics phase before)."""
    host = procs.start([PY, "-m", "tasai", "instrument", "serve", str(PILOT), "--listen", tcp_endpoint,
                        *_sets(FAST + ["instrument.count_time_limits=[0.1,30]", "run.count_time=30"])])
    assert "run=pilot-s0" in procs.read_ready(host)
    out = tmp_path / "run"
    r = _cli(["run", str(PILOT), "--connect", tcp_endpoint, "--out", str(out), "-q",
              *_sets(FAST + ["bus.timeout=10"])], tmp_path)
    line = _one_line(r, 1)
    assert line == ("tasai: error: the instrument refused every point of batch 0: count_time=60 s outside "
                    "count_time_limits [0.1, 30] (5 of 5); nothing more was requested - the run folder "
                    f"{out} holds the 0 measurements made before"), line
    assert "stopped: refused - the instrument refused every point of batch 0" in r.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stop_reason"] == "refused" and summary["n_measurements"] == 0
    recs = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert sum(x["kind"] == "refusal" for x in recs) == 5 and sum(x["kind"] == "request" for x in recs) == 5
    # resuming it is reported as finished, not retried
    r = _cli(["resume", str(out)], tmp_path)
    assert r.returncode == 1 and "is a finished run (0/10 measurements, stopped: refused)" in r.stderr


# ---------------------------------------------------------------------------------------------- 33.3 plugins

SQRT_CHAIN = '''"""A chain whose energy is NaN below Delta = 0.9 (as a sqrt of a negative would be): a contract breach."""
import numpy as np
from tasai.api import BackendSpec, ForwardModel, Modes, as_hkl, hookimpl


class Chain(ForwardModel):
    name = "sqrt_chain"
    param_names = ("J", "Delta")

    def modes(self, params, hkl):
        p = self.check_params(params)
        h = as_hkl(hkl)[:, 0]
        e = p["Delta"] + 2.0 * p["J"] * (1.0 - np.cos(2 * np.pi * h))
        if 0.0 < p["Delta"] < 0.9 or p["Delta"] < 0.0:
            e = e * np.nan
        return Modes(energies=e[:, None], weights=np.full((len(h), 1), 0.25))


@hookimpl
def tasai_forward_backends():
    yield BackendSpec(name="sqrtchain", factory=lambda model: Chain(), models=("sqrt_chain",), summary="test")
'''

TYPO_HOOK = '''from tasai.api import hookimpl


@hookimpl
def tasai_forward_backend():          # misspelled: the hook is tasai_forward_backends
    return []
'''


def _dist(root: Path, dist: str, plugin: str, module: str, source: str) -> Path:
    """A minimal installed distribution (dist-info with the entry point + the module) on ``root``: what pip
    would leave, without building anything."""
    info = root / f"{dist}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[tasai]\n{plugin} = {module}\n")
    (root / f"{module}.py").write_text(source)
    return root


def _chain_config(tmp_path: Path) -> Path:
    text = (ROOT / "examples" / "plugin-package" / "chain.toml").read_text()
    for a, b in [('driver = "box_tas"', 'driver = "simulated_tas"'), ('backend = "chain"', 'backend = "sqrtchain"'),
                 ('model = "fm_chain"', 'model = "sqrt_chain"'), ("backend_options = { spin = 0.5 }\n", ""),
                 ("fwhm_e = 0.4\nq_max = 1.0\n", ""), ("params = { J = 1.0, Delta = 0.8 }", "params = { J = 1.0, Delta = 1.0 }"),
                 ("Delta = { min = 0.0, max = 3.0, prior_mean = 0.5, prior_sigma = 0.5 }",
                  "Delta = { min = -2.0, max = 3.0, prior_mean = -0.5, prior_sigma = 0.5 }")]:
        assert a in text, a
        text = text.replace(a, b)
    cfg = tmp_path / "sqrt_chain.toml"
    cfg.write_text(text)
    return cfg


def test_a_backend_returning_nan_is_named(tmp_path):
    """was: ``numpy.linalg.LinAlgError: Eigenvalues did not converge`` (a traceback from inference/laplace.py)."""
    site = _dist(tmp_path / "site", "sqrtchain", "sqrtchain", "sqrtchain_backend", SQRT_CHAIN)
    env = _env(PYTHONPATH=str(site))
    env.pop("TASAI_DISABLE_PLUGIN_AUTOLOAD", None)
    r = _cli(["run", str(_chain_config(tmp_path)), "--out", str(tmp_path / "r"), "-q"], tmp_path, env=env)
    line = _one_line(r, 1)
    assert line.startswith("tasai: error: backend 'sqrtchain' (model 'sqrt_chain') returned NaN energies for J="), line
    assert ", Delta=-0.5 at 5 of 5 points (first at hkl = (" in line
    assert line.endswith("see 'Unstable parameter regions' in docs/plugin_hooks.md")
    assert "Unstable parameter regions" in (ROOT / "docs" / "plugin_hooks.md").read_text()


def test_a_misspelled_hook_is_one_line_naming_plugin_and_hook(tmp_path):
    """was: a raw two-line ``UserWarning`` (with the source line of warnings.warn) on every command."""
    site = _dist(tmp_path / "site", "typo-plugin", "typo", "typo_plugin", TYPO_HOOK)
    env = _env(PYTHONPATH=str(site))
    env.pop("TASAI_DISABLE_PLUGIN_AUTOLOAD", None)
    r = _cli(["plugins", "--kind", "sequencer"], tmp_path, env=env)
    assert _one_line(r, 0) == ('tasai: warning: plugin "typo" from distribution typo-plugin is skipped: typo_plugin '
                               "implements 'tasai_forward_backend', which is not a tasai hook. Did you mean "
                               "'tasai_forward_backends'?")
    assert "greedy" in r.stdout


def test_the_backend_boundary_checks_shape_sign_and_unit():
    """The checks of tasai.physics.backend.CheckedModel, one by one (what `tasai run` meets above)."""
    import numpy as np
    from tasai.errors import PluginContractError
    from tasai.physics.backend import ForwardModel, Modes, checked

    class Bad(ForwardModel):
        name, param_names = "bad", ("J",)

        def __init__(self, out):
            self.out = out

        def modes(self, params, hkl):
            return self.out(len(hkl))

    hkl = np.zeros((4, 3))
    cases = [(lambda n: Modes(np.ones((n - 1, 1)), np.ones((n - 1, 1))), "returned energies of shape (3, 1) for 4 points"),
             (lambda n: Modes(np.full((n, 1), np.inf), np.ones((n, 1))), "returned infinite energies for J=2 at 4 of 4"),
             (lambda n: Modes(np.ones((n, 1)), -np.ones((n, 1))), "returned negative weights for J=2 at 4 of 4"),
             (lambda n: Modes(np.full((n, 1), 3e6), np.ones((n, 1))), "returned energies up to 3e+06 meV for J=2"),
             (lambda n: np.ones((n, 1)), "returned ndarray from modes() instead of tasai.api.Modes")]
    for out, expected in cases:
        fm = checked(Bad(out), "mine")
        with pytest.raises(PluginContractError, match=None) as exc:
            fm.modes({"J": 2.0}, hkl)
        assert str(exc.value).startswith("backend 'mine' (model 'bad') ") and expected in str(exc.value), str(exc.value)
    good = checked(Bad(lambda n: Modes(np.ones((n, 2)), np.zeros((n, 2)))), "mine")
    assert good.modes({"J": 1.0}, hkl).energies.shape == (4, 2) and good.name == "bad" and checked(good) is good


# ---------------------------------------------------------------------------------------------- 33.5, 33.6 files

def test_run_folder_follows_the_umask_and_holds_the_resolved_config(tmp_path):
    """was: folder 700, files 600 whatever the umask; README listed a config.toml that was never written."""
    import stat
    import tomllib
    from tasai.config import load_config, validate_config
    for umask, want_dir, want_file in ((0o022, 0o755, 0o644), (0o077, 0o700, 0o600), (0o002, 0o775, 0o664)):
        out = tmp_path / f"r{umask:03o}"
        p = subprocess.run([PY, "-m", "tasai", "run", "--out", str(out), "-q", *_sets(FAST + ["run.budget=5"])],
                           cwd=tmp_path, capture_output=True, text=True, timeout=240, env=_env(),
                           preexec_fn=lambda m=umask: os.umask(m))
        assert p.returncode == 0, p.stderr[-2000:]
        modes = {q.relative_to(out).as_posix(): stat.S_IMODE(q.stat().st_mode) for q in [out, *out.rglob("*")]}
        assert {"config.toml", "config.json", "log.jsonl", "run.nxs", "summary.json"} <= set(modes)
        assert all(m == (want_dir if (out / q).is_dir() else want_file) for q, m in modes.items()), (oct(umask), modes)
    # config.toml is the resolved config: the overrides in, every default filled in, and the same config back
    saved = tomllib.loads((out / "config.toml").read_text())
    assert saved["run"]["budget"] == 5 and saved["window"]["n_h"] == 21 and saved["inference"]["mcmc"] is False
    assert saved["instrument"]["count_time_limits"] == [0.1, 3600.0]        # a default, written out
    assert validate_config(saved) == load_config(None, FAST + ["run.budget=5"])[0]


def test_an_unwritable_out_names_the_folder(tmp_path):
    """was: the error named an internal temporary folder (``.x.kyr89pw0``)."""
    (tmp_path / "afile").write_text("")
    r = _cli(["run", "--out", str(tmp_path / "afile" / "x"), "-q"], tmp_path)
    assert _one_line(r, 1) == (f"tasai: error: cannot create the run folder {tmp_path / 'afile' / 'x'}: "
                               f"{tmp_path / 'afile'} is a file, not a folder")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    if os.geteuid() != 0:               # root writes anywhere: the permission case needs an ordinary user
        r = _cli(["run", "--out", str(ro / "x"), "-q"], tmp_path)
        assert _one_line(r, 1) == f"tasai: error: cannot create the run folder {ro / 'x'}: Permission denied"
    assert not any(q.name.startswith(".") for q in tmp_path.rglob("*"))      # no temporary folder left behind


def _mount_small_tmpfs(where: Path, size: str) -> list[str] | None:
    """A command prefix that runs a command with a ``size`` tmpfs mounted at ``where`` (in its own mount
    namespace: nothing outlives the command), or None where mounting is not allowed."""
    import shutil
    if shutil.which("unshare") is None:
        return None
    where.mkdir(parents=True, exist_ok=True)
    pre = ["unshare", "-m"] if os.geteuid() == 0 else ["unshare", "-rm"]
    probe = subprocess.run([*pre, "sh", "-c", f"mount -t tmpfs -o size={size} tmpfs {where}"], capture_output=True)
    return None if probe.returncode else pre


def test_a_full_disk_names_the_file_and_how_to_resume(tmp_path):
    """was: ``tasai: error:: No space left on device`` (no file)."""
    disk = tmp_path / "disk"
    pre = _mount_small_tmpfs(disk, "100k")
    if pre is None:
        pytest.skip("cannot mount a small tmpfs here (needs unshare and mount rights)")
    out = disk / "run"
    cmd = " ".join([PY, "-m", "tasai", "run", "--out", str(out), "-q", *_sets(FAST[1:] + ["run.budget=40"])])
    r = subprocess.run([*pre, "sh", "-c", f"mount -t tmpfs -o size=100k tmpfs {disk} && {cmd}"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=240, env=_env())
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr[-3000:]
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"tasai: error: cannot write {out}/"), last
    assert last.endswith(f": No space left on device; the run log is consistent - once the folder is writable again "
                         f"(e.g. space freed), continue with: tasai resume {out}"), last


def _pty(args, cwd) -> tuple[int, str]:
    """``python ARGS`` on a fresh pseudo-terminal (a person's terminal: the bar is drawn); (rc, all output)."""
    import pty
    master, slave = pty.openpty()
    p = subprocess.Popen([PY, *args], stdin=slave, stdout=slave, stderr=slave, cwd=cwd, env=_env(), close_fds=True)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    return p.wait(timeout=60), b"".join(chunks).decode("utf-8", "replace")


def test_resume_draws_its_bar_at_once(tmp_path):
    """was: after ``tasai: resuming ...`` nothing moved for ~9 s (the replay refits every logged batch) before the
    bar appeared.  Now the bar is drawn right after that line, saying it replays the log, and counts the
    replayed batches up."""
    import signal
    from killing import signal_when
    out = tmp_path / "r"
    sets = _sets(["run.budget=20", "discovery.grid_points=10", "discovery.max_points=10", "window.n_h=21",
                  "window.n_e=20", "inference.mcmc=false"])

    def logged():
        return (out / "log.jsonl").exists() and (out / "log.jsonl").read_text().count('"measurement"') >= 12
    rc, _, err = signal_when([PY, "-m", "tasai", "run", "--out", str(out), "-q", *sets], _env(), logged,
                             "12 measurements", sig=signal.SIGINT, cwd=tmp_path)
    assert rc == 130, err
    rc, text = _pty(["-m", "tasai", "resume", str(out)], tmp_path)
    assert rc == 0, text
    frames = [f.strip() for f in text.replace("\n", "\r").split("\r") if f.strip()]
    i = next(i for i, f in enumerate(frames) if f.startswith("tasai: resuming pilot-s0 at "))
    n = int(frames[i].split(" at ")[1].split("/")[0])
    # the very next thing on the terminal is the bar, replaying; the replayed batches count up on it
    assert frames[i + 1].startswith("replay") and f"0/20 meas. | replaying {n} logged measurements" in frames[i + 1], \
        frames[i:i + 3]
    assert any(f"replaying the log: 5/{n}" in f for f in frames[i + 1:]), frames[i:]
    assert any("20/20 meas." in f for f in frames), frames[-5:]


def test_two_sigterms_end_in_the_clean_line_without_interpreter_shutdown(tmp_path):
    """was: after the clean line, 3 of ~30 double SIGTERMs printed ``FATAL: exception not rethrown`` (a zenoh
    reply still in flight reached Python from a Rust thread while the interpreter finalised, and was unwound by
    force).  Now an interrupted ``tasai`` flushes its streams and ends with ``os._exit``: no interpreter
    shutdown runs at all - shown by an ``atexit`` hook that a normal exit runs and an interrupted one does not."""
    import signal
    from killing import signal_when
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text("import atexit, sys\n"
                                           "atexit.register(lambda: print('INTERPRETER-FINALIZED', file=sys.stderr))\n")
    env = _env(PYTHONPATH=str(site))
    ok = subprocess.run([PY, "-m", "tasai", "plugins", "--kind", "sequencer"], capture_output=True, text=True,
                        env=env, timeout=120)
    assert ok.returncode == 0 and "INTERPRETER-FINALIZED" in ok.stderr     # the hook works on a normal exit
    for i in range(3):
        out = tmp_path / f"r{i}"

        def waiting():
            log = out / "log.jsonl"
            return log.exists() and log.read_text().count('"measurement"') >= 2 + i
        rc, _, err = signal_when([PY, "-m", "tasai", "run", "--out", str(out), "-q", *_sets(FAST)], env, waiting,
                                 f"{2 + i} measurements", sig=signal.SIGTERM, repeat=2, cwd=tmp_path)
        assert rc == 143, err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("tasai: interrupted (SIGTERM)"), err
        assert "FATAL" not in err and "INTERPRETER-FINALIZED" not in err


# ---------------------------------------------------------------------------------------------- 33.7 live page

def test_the_live_page_state_keeps_the_batch_and_gives_units():
    """was: "Queued batch" empty during a run (a simulated instrument measures a batch in milliseconds, then the
    planner fits for seconds: the list of unmeasured points is empty nearly all the time) and no units.  Now
    the page's state holds the current batch point by point (measured with its I, or waiting), and every
    parameter its unit; the map marks the phases by shape (the colour is the measured intensity)."""
    from tasai.config import load_config
    from tasai.integrations.web import PHASE_SYMBOLS, WebState
    cfg, _ = load_config(None)
    st = WebState("pilot-s0", "folder", cfg)
    st.event({"type": "batch_queued", "data": {"batch": 3, "mode": "physics", "planned": [
        {"h": 0.8, "k": 0.8, "l": 0.0, "E": 10.0, "phase": "physics"},
        {"h": 1.0, "k": 1.0, "l": 0.0, "E": 12.0, "phase": "audit", "menu_id": "D03"}]}})
    st.measurement({"seq": 7, "h": 0.8, "k": 0.8, "l": 0.0, "E": 10.0, "intensity": 12.5, "sigma": 1.1,
                    "count_time": 60, "move_time": 3, "finished_at": 500, "provenance": {"phase": "physics", "batch": 3}})
    snap = st.snapshot()
    assert [q["H"] for q in snap["queue"]] == [1.0]                            # the map's "queued" markers
    b = snap["batch"]
    assert b["batch"] == 3 and [q["measured"] for q in b["points"]] == [True, False]
    assert b["points"][0]["I"] == 12.5 and b["points"][1]["menu_id"] == "D03"
    st.event({"type": "batch_planned", "data": {"batch": 3, "n_measurements": 8, "leader": "M4", "posterior": {"M4": 1.0},
              "leader_params": {"J1": {"value": 1.2, "stderr": 0.1, "free": True},
                                "amplitude": {"value": 100.0, "stderr": 3.0, "free": True},
                                "background": {"value": 0.5, "stderr": 0.1, "free": True}}}})
    units = {k: v["unit"] for k, v in st.snapshot()["params"]["params"].items()}
    assert units == {"J1": "meV", "amplitude": "counts/s·meV", "background": "counts/s"}
    assert set(snap["phase_symbols"]) >= {"grid", "discovery", "physics", "audit", "seed"}
    assert len(set(PHASE_SYMBOLS.values())) == len(PHASE_SYMBOLS)               # one shape per phase


# ---------------------------------------------------------------------------------------------- 33.4 scale

def test_a_big_table_is_read_as_columns_and_binned_to_the_resolution(tmp_path):
    """The columnar reader and the binning of ``tasai fit --bin`` (the scale path; the 10^6-point figures are in
    ``tasai bench fit-scale``, not here): the counts and exposures of the cells add up to the points', every
    cell is narrower than the asked fraction of the resolution, and a bad cell is named by row and line."""
    import numpy as np
    from tasai.bench.fit_scale import make_table
    from tasai.config import load_config
    from tasai.data.bigdata import bin_columns, read_table_columns
    from tasai.errors import UsageError
    cfg, _ = load_config(None)
    table = tmp_path / "t.csv"
    make_table(table, 3000, 0, 1.0)
    cols = read_table_columns(table, 60.0)
    assert cols is not None and len(cols) == 3000 and cols.format == "csv"
    b = bin_columns(cfg, cols, 0.25)
    assert b.binning["points"] == 3000 and b.binning["cells"] == len(b) < 3000
    assert b.counts.sum() == cols.counts.sum() and b.exposure.sum() == pytest.approx(cols.exposure.sum())
    assert b.binning["dE_meV"] == pytest.approx(0.25 * b.binning["resolution_fwhm_E_meV"])
    assert np.all(b.intensity == b.counts / b.exposure)
    lines = table.read_text().splitlines()
    fields = lines[7].split(",")
    fields[4] = "nan"                                  # the counts of data row 7 (line 8)
    lines[7] = ",".join(fields)
    table.write_text("\n".join(lines) + "\n")
    with pytest.raises(UsageError, match=r"t\.csv: row 7 \(line 8\): field 'counts': 'nan' is not a finite number"):
        read_table_columns(table, 60.0)


def test_tasai_fit_bin_reports_progress_and_what_it_binned(tmp_path):
    from tasai.bench.fit_scale import make_table
    table = tmp_path / "t.csv"
    make_table(table, 2000, 1, 1.0)
    out = tmp_path / "fit"
    r = _cli(["fit", str(PILOT), "--data", str(table), "--out", str(out), "--no-report", "--bin", "0.25",
              "--set", "inference.mcmc=false"], tmp_path, timeout=280)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["binning"]["points"] == 2000 and s["n_measurements"] == s["binning"]["cells"]
    assert s["data"]["n_points"] == 2000 and s["leader"] == "M4"
    assert f"binned: 2000 points binned into {s['binning']['cells']} cells of 0.25 x the resolution" in r.stdout
    assert "points (csv) read in" in r.stderr and "fit 1/1: 4 models on" in r.stderr   # progress on the terminal
    r = _cli(["fit", str(PILOT), "--data", str(table), "--out", str(tmp_path / "x"), "--bin", "2"], tmp_path)
    assert _one_line(r, 2) == "tasai: error: --bin: 2: give a fraction of the resolution width in (0, 1], e.g. 0.25"
