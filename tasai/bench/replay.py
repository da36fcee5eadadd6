"""``tasai bench replay --set data=DIR``: a recorded experiment replayed - the beam time tasai would have
saved its experimenters.

The instrument is the ``replay`` driver (:mod:`tasai_plugins.instruments.replay`) on the folder ``data``: the
candidates are the recorded points it offers (its written exclusion rules: temperature, the window's cut,
the direct beam, the elastic line below ``elastic_cutoff`` elastic FWHM, the spurion Ei = 4 Ef), each measured
once with its recorded counts, monitor and count time; moves come from the config's motor model between the
recorded positions.  The experiment config (``config``, default ``examples/mnte/replay-mnte.toml``: HFIR HB-3
exp 813, MnTe, the nested candidates J1 / J1J2 / J1J2J3 / J1J2J3D of ``examples/descriptions/mnte.toml``)
gives the instrument, the observation and the candidates.

Rows, all on the same offered points:

* ``all_data``: every offered point fitted at once (``all_starts`` multi-starts): the answer - the leading
  model, its J's and their stderr, the deviance (or chi2) per point, per scan;
* ``experimenters``: the recorded points in the order they were measured (scan number, then point), cut at
  beam time t;
* ``random``: the offered points in a random order (one per seed);
* ``tasai``: the hybrid controller (discovery -> inference -> refinement, the config's policies) choosing
  among the offered points, seeds for its own randomness, ``budget`` measurements at most.

Metric ``beam_time_h``: the instrument clock (counting + moves) at the first check where the leader is the
all-data model with evidence ratio >= ``decisive_ratio`` over the runner-up and every J of it agrees with the
all-data fit within ``agree_sigma`` combined sigma, with a stderr at most ``stderr_factor`` x the all-data one.
The ordered rows are checked at measurement counts growing geometrically (``check_growth``) and the first
success is refined by bisection to ``bisect_to`` points; tasai is checked at every batch end.  ``success`` =
reached within the row's points (all for the ordered rows, ``budget`` for tasai).  The summary gives the ratio
experimenters / tasai per tasai seed (its median and quartiles).  The forward model is the config's (the
closed-form ``two_sublattice`` LSWT, equal to PySpinW's numbers, tests/test_two_sublattice.py).
"""
from __future__ import annotations

import copy
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput

NAME = "replay"

#: Szuszkiewicz et al., PRB 73, 104403 (2006), as quoted in the data folder's README (K), and converted to
#: this config's convention (H = sum over bonds, each once, J S_i.S_j: J_here = 2 J_paper; see docs/replay.md)
PUBLISHED_K = {"J1": 21.5, "J2": -0.67, "J3": 2.87}
K_TO_MEV = 0.0861733
PAPER = {"published (Szuszkiewicz 2006, converted)": {
    k: round(2 * v * K_TO_MEV, 4) for k, v in PUBLISHED_K.items()}}

ROOT = Path(__file__).resolve().parents[2]


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    data: str = Field(default="../shared/data/mnte-hb3-exp813", description="folder of recorded scans")
    config: str = Field(default="examples/mnte/replay-mnte.toml", description="experiment config (relative to the "
                                                                             "repository root or absolute)")
    rows: list[str] = Field(default_factory=lambda: ["all_data", "experimenters", "random", "tasai"])
    decisive_ratio: float = Field(default=100.0, gt=1)
    agree_sigma: float = Field(default=2.0, gt=0)
    stderr_factor: float = Field(default=1.5, gt=0)
    all_starts: int = Field(default=8, ge=1, description="multi-starts of the all-data fit")
    all_explore: int = Field(default=600, ge=0, description="global exploration vectors of the all-data fit")
    explore: int = Field(default=100, ge=0, description="ordered rows: global exploration vectors at their first "
                         "check (later checks start from the previous check's fit); tasai: inference.explore")
    workers: int = Field(default=3, ge=1, le=16, description="rows run in this many processes at once")
    n_starts: int = Field(default=2, ge=1, description="multi-starts of every other fit (warm starts besides)")
    first_check: int = Field(default=40, ge=5)
    check_growth: float = Field(default=1.4, gt=1.0)
    bisect_to: int = Field(default=20, ge=1)
    budget: int = Field(default=600, ge=10, description="tasai: measurements at most")
    batch_size: int = Field(default=10, ge=1)
    grid_points: int | None = Field(default=None, ge=0, description="tasai: coarse discovery grid (None: the config's)")
    mcmc: bool = False
    answer: str | None = Field(default=None, description="a results file of this bench (e.g. benchmarks/results/"
                               "replay-all-data.json) whose all-data answer is adopted instead of refitting it; its "
                               "leader must be one of this config's candidates and its point count the offered one")


# ---------------------------------------------------------------------------------------------- set-up


def _resolve(path: str) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() or p.exists() else ROOT / p


def load_config(protocol: Protocol, overrides: list[str] | None = None):
    """The experiment config with ``instrument.options.data = protocol.data`` and the bench's inference settings."""
    import tomllib
    from tasai.config import apply_overrides, validate_config
    from tasai.errors import UsageError
    cpath = _resolve(protocol.config)
    if not cpath.is_file():
        raise UsageError(f"bench.replay.config: {protocol.config!r} is not a file")
    raw = tomllib.loads(cpath.read_text())
    data = _resolve(protocol.data)
    if not data.exists():
        raise UsageError(f"bench.replay.data: {protocol.data!r} does not exist (the folder of recorded scans, e.g. "
                         f"--set data=../shared/data/mnte-hb3-exp813)")
    raw.setdefault("instrument", {}).setdefault("options", {})["data"] = str(data)
    for m in raw.get("models", []):       # descriptions named relative to the repository root
        d = (m.get("backend_options") or {}).get("description")
        if isinstance(d, str) and not Path(d).is_absolute() and not Path(d).exists():
            m["backend_options"]["description"] = str(ROOT / d)
    raw.setdefault("inference", {}).update({"mcmc": bool(protocol.mcmc), "n_starts": int(protocol.n_starts),
                                            "explore": int(protocol.explore)})
    raw = apply_overrides(raw, list(overrides or []))
    return validate_config(raw)


class Scorer:
    """The all-data answer and the criterion (the bench alone sees every recorded point at once)."""

    def __init__(self, protocol: Protocol, cfg, registry=None):
        from tasai.physics.window import Cut
        from tasai.plugins import default_registry
        from tasai.run.controller import build_instrument
        self.p = protocol
        self.cfg = cfg
        self.reg = registry or default_registry()
        self.driver = build_instrument(cfg, self.reg)
        self.cut = Cut.from_config(cfg.window)
        self.offered = np.flatnonzero(self.driver.offered)
        # the experimenters' order: scan number, then point (file line)
        src = [self.driver._points[i]["source"] for i in self.offered]
        order = np.lexsort(([s.get("line", 0) for s in src], [s.get("scan") or 0 for s in src]))
        self.recorded_order = self.offered[order]

    def fresh_driver(self):
        return copy.deepcopy(self.driver)

    def engine(self, seed: int, n_starts: int | None = None, explore: int | None = None):
        from tasai.inference import InferenceEngine, build_candidates
        ic = self.cfg.inference.model_copy(update={"n_starts": int(n_starts or self.p.n_starts),
                                                   "explore": int(self.p.explore if explore is None else explore)})
        from tasai.run.streams import RunStreams
        return InferenceEngine(build_candidates(self.cfg, self.reg), ic, RunStreams(seed).inference_rng(),
                               explore=ic.explore, explore_polish=ic.explore_polish, basin_dchi2=ic.basin_dchi2)

    def fit(self, measurements, seed: int = 0, n_starts: int | None = None, engine=None, explore: int | None = None):
        """Fit measurements; ``engine`` (from :meth:`engine`) is reused when given: warm starts from its last fit."""
        from tasai.data.fit import dataset
        pts = [m.model_dump(mode="json") for m in measurements]
        d = dataset(pts, self.cut)
        sig = np.nan_to_num(self.driver.model.sigma_e(d.hkl, d.E), nan=0.0)
        eng = engine if engine is not None else self.engine(seed, n_starts, explore)
        return eng.update(d, sig), d, sig

    def measure_order(self, idx) -> list:
        """Measure recorded points ``idx`` in this order on a fresh replay driver (its clock: counts + moves)."""
        from tasai.messages import MeasurementRequest, Provenance
        drv = self.fresh_driver()
        out = []
        for j, i in enumerate(idx):
            h, k, l = self.driver.hkl[i]
            req = MeasurementRequest(id=f"order-{j:05d}", seq=j, run_id="order", h=float(h), k=float(k), l=float(l),
                                     E=float(self.driver.E[i]), count_time=60.0,
                                     provenance=Provenance(phase="physics", policy="order", batch=0))
            out.append(drv.measure(req))
        return out

    def adopt(self, answer: dict[str, Any]) -> None:
        """Take the all-data answer computed elsewhere (a worker process judges with the same answer)."""
        self.lead = answer["leader"]
        self.values = dict(answer["values"])
        self.stderr = dict(answer["stderr"])
        self.J = [k for k in self.values if k.startswith("J")]

    # ---- the answer
    def answer(self, progress) -> dict[str, Any]:
        t0 = time.perf_counter()
        meas = self.measure_order(self.recorded_order)
        st, d, sig = self.fit(meas, seed=0, n_starts=self.p.all_starts, explore=self.p.all_explore)
        lead = st.leader
        f = st.fits[lead]
        self.all_meas = meas
        self.lead = lead
        self.J = [k for k in f.free if k.startswith("J")]
        self.values = {k: float(f.values[k]) for k in f.free}
        self.stderr = {k: float(f.stderr.get(k, math.nan)) for k in f.free}
        # deviance (or chi2) per point of the leading fit, by scan
        model = st.model(lead)
        pred = st.predict(lead, d.hkl, d.E, sig)
        terms = _point_terms(d, pred)
        scans: dict[str, dict[str, Any]] = {}
        for m, t in zip(meas, terms):
            src = m.model_dump().get("source") or {}
            key = str(src.get("scan", "?"))
            row = scans.setdefault(key, {"scan": src.get("scan"), "n": 0, "sum": 0.0, "max": 0.0})
            row["n"] += 1
            row["sum"] += float(t)
            row["max"] = max(row["max"], float(t))
        for row in scans.values():
            row["per_point"] = row["sum"] / row["n"]
        fits = {n: {"chi2": _fin(ft.chi2), "aic": _fin(ft.aic), "n": int(ft.n), "free": list(ft.free),
                    "values": {k: _fin(ft.values[k]) for k in ft.free},
                    "stderr": {k: _fin(ft.stderr.get(k)) for k in ft.free},
                    "statistic": getattr(ft, "statistic", "chi2")} for n, ft in st.fits.items()}
        check = self.pyspinw_check(model, f, d.hkl)
        progress(f"all data: {len(meas)} points, leader {lead}, " +
                 ", ".join(f"{k} = {self.values[k]:.4g} +- {self.stderr[k]:.2g}" for k in self.J) +
                 f" ({time.perf_counter() - t0:.0f} s)")
        return {"n_points": len(meas), "beam_time_h": meas[-1].finished_at / 3600.0, "leader": lead,
                "posterior": {k: _fin(v) for k, v in st.posterior.items()},
                "evidence_ratio": _fin(st.evidence_ratio), "values": self.values, "stderr": self.stderr,
                "fits": fits, "statistic": getattr(f, "statistic", "chi2"),
                "per_point": {"H": d.H.tolist(), "E": d.E.tolist(), "I": d.I.tolist(), "sigma": d.sigma.tolist(),
                              "pred": np.asarray(pred).tolist(), "term": np.asarray(terms).tolist()},
                "scans": sorted(scans.values(), key=lambda r: (r["scan"] is None, r["scan"] or 0)),
                "model_conventions": getattr(model.obs.model, "conventions", ""), "pyspinw_check": check}

    def pyspinw_check(self, model, fit, hkl) -> dict[str, Any]:
        """The fitted model's dispersion at every offered Q from PySpinW (the pyspinw backend on the same
        description and values) against the forward model the bench fitted with."""
        fm = model.obs.model
        desc = getattr(fm, "desc", None)
        if desc is None:
            return {"skipped": "the forward model has no magnet description"}
        try:
            ps = self.reg.create("backend", "pyspinw", "custom",
                                 description=desc.model_dump(mode="json") if hasattr(desc, "model_dump") else desc)
        except Exception as exc:                       # a missing optional dependency is a recorded skip
            return {"skipped": f"pyspinw backend unavailable: {exc}"}
        p = model.params(fit.values)
        q = np.unique(np.round(np.asarray(hkl, float), 4), axis=0)
        a = np.sort(ps.modes({k: p[k] for k in ps.param_names}, q).energies, axis=1)
        b = np.sort(fm.modes({k: p[k] for k in fm.param_names}, q).energies, axis=1)
        return {"n_q": int(len(q)), "max_abs_dE_meV": float(np.max(np.abs(a - b))),
                "max_E_meV": float(np.max(a)), "backend": getattr(fm, "name", "")}

    # ---- the criterion
    def judge(self, leader: str | None, ratio: float | None, params: dict[str, tuple[float, float]]) -> bool:
        if leader != self.lead or ratio is None or not (ratio >= self.p.decisive_ratio):
            return False
        for k in self.J:
            v, s = params.get(k, (math.nan, math.nan))
            if not (math.isfinite(v) and math.isfinite(s) and s > 0):
                return False
            s0 = self.stderr[k]
            if s > self.p.stderr_factor * s0:
                return False
            if abs(v - self.values[k]) > self.p.agree_sigma * math.hypot(s, s0):
                return False
        return True

    def judge_state(self, st) -> tuple[bool, dict]:
        f = st.fits.get(self.lead)
        params = {k: (float(f.values.get(k, math.nan)), float(f.stderr.get(k, math.nan))) for k in self.J} if f else {}
        ok = self.judge(st.leader, float(st.evidence_ratio) if st.evidence_ratio is not None else None, params)
        return ok, {"leader": st.leader, "evidence_ratio": _fin(st.evidence_ratio),
                    "params": {k: [_fin(v), _fin(s)] for k, (v, s) in params.items()}}


def _fin(x):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _point_terms(d, pred) -> np.ndarray:
    """Per-point deviance (Poisson, from counts x exposure when the data carry them) or chi2."""
    I = np.asarray(d.I, float)
    mu = np.maximum(np.asarray(pred, float), 1e-12)
    counts = getattr(d, "counts", None)
    expo = getattr(d, "exposure", None)
    if counts is not None and expo is not None and np.all(np.isfinite(np.asarray(expo, float))):
        n = np.asarray(counts, float)
        lam = mu * np.asarray(expo, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(n > 0, n * np.log(n / lam), 0.0) - (n - lam)
        return 2.0 * t
    return ((I - mu) / np.asarray(d.sigma, float)) ** 2


# ---------------------------------------------------------------------------------------------- design


#: a model is "determined by the cut" when one prior sigma along its least-determined parameter direction moves
#: the modes along the cut by at least this rms (meV, median over prior draws): about the precision of a peak
#: centre from one energy scan of ~100 points, a tenth of HB-3's 1.22 meV elastic FWHM.  For MnTe the candidates
#: sit at 0.26-11 meV and the three-coupling model at 0.015: the verdict holds for any threshold in [0.03, 0.25]
DETERMINED_RMS = 0.1


def design(cfg, draws: int = 64, n_h: int = 41, seed: int = 0) -> dict[str, Any]:
    """What the cut can determine, from the design alone (the window's Q, the candidates' priors; no count):
    for every candidate, and for all couplings free together, the prior-whitened Jacobian of the sorted mode
    energies along the cut (``n_h`` Q's) with respect to its free physical parameters, at ``draws`` parameter
    sets drawn from the priors (clipped to the bounds): the median smallest singular value as an rms shift
    (meV per prior sigma), the singular vectors at the prior means, and the cosine of the mean-field
    Neel-temperature combination 2 J1 + 12 J3 - 6 J2 with the least-determined direction of the all-J model."""
    from tasai.inference import build_candidates
    models = build_candidates(cfg)
    H = np.linspace(cfg.window.h_min, cfg.window.h_max, n_h)
    hkl = np.asarray(cfg.window.origin, float)[None, :] + H[:, None] * np.asarray(cfg.window.direction, float)
    fm = models[0].obs.model
    desc = getattr(fm, "desc", None)      # the Hamiltonian's parameters (not a linewidth: it moves no energy)
    phys = [k for k in (desc.params if desc is not None and getattr(desc, "params", None) else fm.param_names)]
    prior: dict[str, tuple[float, float, float, float]] = {}
    for mc in cfg.models:
        for k, spec in mc.params.items():
            if k in phys and not spec.fixed and k not in prior:
                prior[k] = (spec.prior_mean, spec.prior_sigma, spec.min, spec.max)
    rng = np.random.default_rng(seed)

    def energies(vals):
        return np.sort(fm.modes(vals, hkl).energies, axis=1).ravel()

    def jac(vals, free):
        e0 = energies(vals)
        out = []
        for k in free:
            mu, sd, lo, hi = prior[k]
            h = 1e-4 * sd
            up = dict(vals)
            up[k] = vals[k] + h if vals[k] + h <= hi else vals[k] - h
            out.append((energies(up) - e0) / (up[k] - vals[k]) * sd)       # meV per prior sigma
        return np.stack(out, 1)

    sets = {mc.name: [k for k in phys if k in mc.params and not mc.params[k].fixed] for mc in cfg.models}
    sets["all couplings"] = [k for k in phys if k in prior and k.startswith("J")]
    sets["all couplings + D"] = [k for k in phys if k in prior]
    base = {k: 0.0 for k in fm.param_names}
    base.update({k: 0.3 for k in fm.param_names if k not in phys})      # e.g. a linewidth: any value
    out: dict[str, Any] = {"n_q": n_h, "draws": draws, "threshold_rms_meV": DETERMINED_RMS, "models": {}}
    samples = []
    for _ in range(draws):
        v = dict(base)
        for k, (mu, sd, lo, hi) in prior.items():
            v[k] = float(np.clip(rng.normal(mu, sd), lo, hi))
        samples.append(v)
    mean = dict(base, **{k: float(np.clip(mu, lo, hi)) for k, (mu, sd, lo, hi) in prior.items()})
    for name, free in sets.items():
        if not free:
            continue
        mins = []
        for v in samples:
            vv = {k: (v[k] if k in free else base[k]) for k in base}
            try:
                mins.append(np.linalg.svd(jac(vv, free), compute_uv=False).min())
            except Exception:           # an unstable draw (negative stiffness) is skipped
                continue
        vm = {k: (mean[k] if k in free else base[k]) for k in base}
        u, sv, vt = np.linalg.svd(jac(vm, free), full_matrices=False)
        rms = float(np.median(mins)) / math.sqrt(2 * n_h) if mins else math.nan
        out["models"][name] = {"free": free, "median_min_rms_meV": rms, "determined": bool(rms >= DETERMINED_RMS),
                               "singular_values_at_prior_means": sv.tolist(),
                               "directions_at_prior_means": vt.tolist()}
    allj = out["models"].get("all couplings")
    if allj and {"J1", "J2", "J3"} <= set(allj["free"]):
        sd = {k: prior[k][1] for k in allj["free"]}
        tn = np.array([{"J1": 2.0, "J2": -6.0, "J3": 12.0}.get(k, 0.0) * sd[k] for k in allj["free"]])  # whitened
        weak = np.asarray(allj["directions_at_prior_means"][-1])
        out["neel_cosine_with_weakest"] = float(abs(tn @ weak) / np.linalg.norm(tn))
    return out


# ---------------------------------------------------------------------------------------------- rows


def ordered_row(sc: Scorer, idx, seed: int, policy: str, progress) -> dict[str, Any]:
    """Fit the first n points of an order at growing n; the first n where the criterion holds (bisected)."""
    meas = sc.measure_order(idx)
    N = len(meas)
    cache: dict[int, tuple[bool, dict]] = {}
    eng = sc.engine(seed)

    def check(n: int):
        if n not in cache:
            st, _, _ = sc.fit(meas[:n], seed=seed, engine=eng)
            eng.explore = 0          # later checks start from this fit (and the engine's periodic multi-starts)
            cache[n] = sc.judge_state(st)
        return cache[n][0]

    ns = []
    n = min(sc.p.first_check, N)
    while True:
        ns.append(n)
        if n >= N:
            break
        n = min(N, max(n + 1, int(math.ceil(n * sc.p.check_growth))))
    hit = None
    prev = 0
    for n in ns:
        if check(n):
            hit = n
            break
        prev = n
    if hit is not None:            # bisect between the last failing and the first passing count
        lo, hi = prev, hit
        while hi - lo > sc.p.bisect_to:
            mid = (lo + hi) // 2
            if check(mid):
                hi = mid
            else:
                lo = mid
        hit = hi
    traj = [{"n": n, "beam_time_h": meas[n - 1].finished_at / 3600.0, "ok": ok, **info}
            for n, (ok, info) in sorted(cache.items())]
    progress(f"{policy} seed {seed}: " + (f"criterion at {hit} points, {meas[hit - 1].finished_at / 3600:.1f} h"
                                          if hit else f"never within {N} points"))
    return {"policy": policy, "seed": seed, "success": hit is not None,
            "beam_time_h": meas[hit - 1].finished_at / 3600.0 if hit else None,
            "measurements": hit, "n_available": N, "total_beam_time_h": meas[-1].finished_at / 3600.0,
            "trajectory": traj, "points": [[float(m.h), float(m.l), float(m.E)] for m in meas[:hit or N]]}


def _judged_run(sc: Scorer, cfg):
    """The hybrid controller as ``tasai run`` drives it, with one addition that only ends the run: before each
    physics batch the scorer's criterion is checked on the controller's current fits, and the run stops once it
    holds (nothing is measured after the answer is reached; nothing before it changes)."""
    from tasai.run.controller import Controller

    class Judged(Controller):
        def _should_stop(self) -> bool:
            if self.state is not None and sc.judge_state(self.state)[0]:
                self._judged = True
                return True
            return super()._should_stop()

        def _precise_detail(self) -> str:
            if getattr(self, "_judged", False):
                return (f"the replay bench's criterion holds after {len(self.measurements)} measurements (the "
                        "all-data answer; the scorer's check, which only ends the run)")
            return super()._precise_detail()

    ctl = Judged(cfg, registry=sc.reg, progress=None)
    try:
        return ctl.run()
    finally:
        ctl.close()


def tasai_row(sc: Scorer, seed: int, progress) -> dict[str, Any]:
    cfg = sc.cfg
    upd: dict[str, Any] = {"run": cfg.run.model_copy(update={"seed": int(seed), "budget": int(sc.p.budget),
                                                              "batch_size": int(sc.p.batch_size)})}
    if sc.p.grid_points is not None:
        upd["discovery"] = cfg.discovery.model_copy(update={"grid_points": int(sc.p.grid_points)})
    c = cfg.model_copy(update=upd)
    t0 = time.perf_counter()
    res = _judged_run(sc, c)
    meas = res.measurements
    hit = None
    traj = []
    for h in res.history:
        n = h.get("n_measurements") or 0
        if not h.get("posterior") or n == 0:
            continue
        fits = h.get("fits") or {}
        f = fits.get(sc.lead) or {}
        params = {k: tuple(float(x) if x is not None else math.nan for x in f.get("params", {}).get(k, (None, None)))
                  for k in sc.J}
        ok = sc.judge(h.get("leader"), h.get("evidence_ratio"), params)
        traj.append({"n": n, "beam_time_h": meas[n - 1].finished_at / 3600.0, "ok": ok, "leader": h.get("leader"),
                     "evidence_ratio": _fin(h.get("evidence_ratio")),
                     "params": {k: [_fin(v), _fin(s)] for k, (v, s) in params.items()}, "phase": h.get("phase")})
        if ok and hit is None:
            hit = n
    progress(f"tasai seed {seed}: " + (f"criterion at {hit} points, {meas[hit - 1].finished_at / 3600:.1f} h"
                                       if hit else f"never within {len(meas)} points") +
             f" ({time.perf_counter() - t0:.0f} s)")
    return {"policy": "tasai", "seed": seed, "success": hit is not None,
            "beam_time_h": meas[hit - 1].finished_at / 3600.0 if hit else None, "measurements": hit,
            "n_available": len(sc.offered), "total_beam_time_h": meas[-1].finished_at / 3600.0 if meas else 0.0,
            "stop_reason": res.summary.get("stop_reason"), "refused": sum(1 for e in res.events if e.get("type") == "refused"),
            "phases": res.summary.get("phases"), "trajectory": traj,
            "points": [[float(m.h), float(m.l), float(m.E)] for m in meas[:hit or len(meas)]]}


def _row(protocol: Protocol, answer: dict, policy: str, seed: int, progress=None) -> dict[str, Any]:
    """One row (policy, seed) - run in a worker process when ``workers`` > 1."""
    progress = progress or (lambda m: print(f"  .. {m}", flush=True))
    sc = Scorer(protocol, load_config(protocol))
    sc.adopt(answer)
    t0 = time.perf_counter()
    try:
        if policy == "experimenters":
            out = ordered_row(sc, sc.recorded_order, 0, "experimenters", progress)
        elif policy == "random":
            rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
            out = ordered_row(sc, rng.permutation(sc.offered), seed, "random", progress)
        else:
            out = tasai_row(sc, seed, progress)
    except Exception as exc:          # one failed row is reported with its reason, the others are kept
        out = {"policy": policy, "seed": seed, "success": None, "error": f"{type(exc).__name__}: {exc}"}
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def run(protocol: Protocol, seeds: list[int], progress) -> BenchOutput:
    cfg = load_config(protocol)
    sc = Scorer(protocol, cfg)
    progress(f"replay: {sc.driver.describe()['n_recorded']} recorded points, {len(sc.offered)} offered")
    des = design(cfg)
    progress("design (no counts): " + ", ".join(f"{n} {'determined' if d['determined'] else 'NOT determined'} "
                                                f"({d['median_min_rms_meV']:.2g} meV rms per prior sigma)"
                                                for n, d in des["models"].items()) +
             f"; Neel combination vs the weakest direction: cosine {des.get('neel_cosine_with_weakest', math.nan):.2f}")
    if protocol.answer:
        import json
        from tasai.errors import UsageError
        src = _resolve(protocol.answer)
        answer = json.loads(src.read_text())["extra"]["answer"]
        names = [m.name for m in cfg.models]
        if answer["leader"] not in names or answer["n_points"] != len(sc.offered):
            raise UsageError(f"bench.replay.answer: {protocol.answer!r} answers leader {answer['leader']!r} on "
                             f"{answer['n_points']} points; this config has candidates {names} and "
                             f"{len(sc.offered)} offered points")
        sc.adopt(answer)
        progress(f"all data: adopted from {protocol.answer} (leader {answer['leader']})")
    else:
        answer = sc.answer(progress)
    runs: list[dict[str, Any]] = []
    rows = protocol.rows
    if "all_data" in rows:
        runs.append({"policy": "all_data", "seed": 0, "success": True, "beam_time_h": answer["beam_time_h"],
                     "measurements": answer["n_points"], "leader": answer["leader"],
                     **{k: answer["values"][k] for k in sc.J}, **{f"{k}_stderr": answer["stderr"][k] for k in sc.J}})
    tasks = ([("experimenters", 0)] if "experimenters" in rows else []) + \
        [("tasai", s) for s in seeds if "tasai" in rows] + [("random", s) for s in seeds if "random" in rows]
    if protocol.workers > 1 and len(tasks) > 1:
        from concurrent.futures import ProcessPoolExecutor
        import multiprocessing as mp
        with ProcessPoolExecutor(max_workers=protocol.workers, mp_context=mp.get_context("spawn")) as ex:
            futs = [ex.submit(_row, protocol, answer, pol, s) for pol, s in tasks]
            done = [f.result() for f in futs]
    else:
        done = [_row(protocol, answer, pol, s, progress) for pol, s in tasks]
    order = {"experimenters": 0, "random": 1, "tasai": 2}
    runs += sorted(done, key=lambda r: (order.get(r["policy"], 9), r["seed"]))
    exp = next((r for r in runs if r["policy"] == "experimenters"), None)
    for r in runs:
        if r["policy"] == "tasai" and exp is not None:
            r["ratio_experimenters_over_tasai"] = (exp["beam_time_h"] / r["beam_time_h"]
                                                   if exp.get("beam_time_h") and r.get("beam_time_h") else None)
    drv = sc.driver.describe()
    notes = [f"instrument: replay of {protocol.data}: {drv['n_recorded']} recorded points, {drv['n_offered']} "
             f"offered by the rules {drv['rules']} (per scan in extra.exclusions)",
             f"all data: leader {answer['leader']}, " + ", ".join(
                 f"{k} = {answer['values'][k]:.4g} +- {answer['stderr'][k]:.2g} meV" for k in sc.J) +
             f"; statistic {answer['statistic']} {answer['fits'][answer['leader']]['chi2']:.4g} over "
             f"{answer['n_points']} points",
             "published (Szuszkiewicz et al. 2006, H = 2 sum_pairs J S_i.S_j in K, converted to this config's "
             "bonds-once meV): " + ", ".join(f"{k} = {v:.4g}" for k, v in PAPER[
                 "published (Szuszkiewicz 2006, converted)"].items()),
             f"criterion: leader {answer['leader']} with ratio >= {protocol.decisive_ratio:g}, every J within "
             f"{protocol.agree_sigma:g} combined sigma of the all-data fit, stderr <= {protocol.stderr_factor:g} x"]
    return BenchOutput(runs=runs, noise_model="recorded counts (real data); the likelihood is the inference "
                                              "engine's (Poisson where counts are known)",
                       metrics=["beam_time_h", "measurements", "ratio_experimenters_over_tasai"],
                       notes=notes, extra={"answer": answer, "design": des, "exclusions": drv["excluded"],
                                           "driver_notes": drv.get("notes", []), "rules": drv["rules"],
                                           "J": sc.J, "published_K": PUBLISHED_K})


# ---------------------------------------------------------------------------------------------- figures




def _dispersion(doc: dict):
    """(H, energies (n, modes)) of the all-data leader along the cut, from the results file's config and values
    (None when the config cannot be rebuilt here)."""
    try:
        p = Protocol(**{k: v for k, v in doc["config"].items() if k in Protocol.model_fields})
        cfg = load_config(p)
        from tasai.inference import build_candidates
        ans = doc["extra"]["answer"]
        m = next(x for x in build_candidates(cfg) if x.name == ans["leader"])
        par = m.params(ans["values"])
        H = np.linspace(cfg.window.h_min, cfg.window.h_max, 201)
        hkl = np.asarray(cfg.window.origin, float)[None, :] + H[:, None] * np.asarray(cfg.window.direction, float)
        fm = m.obs.model
        return H, np.sort(fm.modes({k: par[k] for k in fm.param_names}, hkl).energies, axis=1)
    except Exception:
        return None


def plot(doc: dict, path: str) -> None:
    """Two figures: ``path`` - the measured (H, E) points of each row at the moment it reached the criterion
    (or all it measured) over the all-data intensity map of the offered points; ``<stem>-J<suffix>`` - every
    J of the all-data model against beam time for every row, the all-data value +- 2 sigma as a band."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ans = doc["extra"]["answer"]
    pp = ans["per_point"]
    H, E, I = np.asarray(pp["H"]), np.asarray(pp["E"]), np.asarray(pp["I"])
    runs = doc["runs"]
    disp = _dispersion(doc)
    rows = [("experimenters", None), ("random", 0), ("tasai", 0)]
    fig, axs = plt.subplots(1, 3, figsize=(15, 4.6), sharey=True)
    for ax, (pol, seed) in zip(axs, rows):
        ax.scatter(H, E, c=np.log10(np.maximum(I, 0.5)), s=6, cmap="Greys", vmin=0, vmax=1.8, marker="s")
        r = next((x for x in runs if x["policy"] == pol and (seed is None or x["seed"] == seed)), None)
        if r is None:
            ax.set_title(f"{pol}: not run")
            continue
        if disp is not None:
            for j in range(disp[1].shape[1]):
                ax.plot(disp[0], disp[1][:, j], color="tab:blue", lw=1.2,
                        label=f"all-data {ans['leader']}" if j == 0 else None)
        pts = np.asarray(r.get("points") or [], float).reshape(-1, 3)
        if len(pts):
            ax.scatter(pts[:, 0] - 1.0, pts[:, 2], s=9, color="tab:red", alpha=0.7,
                       label=f"{len(pts)} points" + (f", {r['beam_time_h']:.1f} h" if r.get("beam_time_h") else ""))
        ax.set_title(f"{pol}" + (f" seed {seed}" if seed is not None else "") +
                     (" (criterion met)" if r.get("success") else " (never met)"))
        ax.set_xlabel("H in (1+H, 0, 1+H) (r.l.u.)")
        ax.legend(loc="lower right", fontsize=8)
    axs[0].set_ylabel("E (meV)")
    fig.suptitle("MnTe, HB-3 exp 813: the recorded points (grey: log10 counts / 60 mcu) and the points each row "
                 "had measured when it reached the all-data answer")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    # J's against beam time
    J = doc["extra"]["J"]
    stem = Path(path)
    jpath = stem.with_name(stem.stem + "-J" + stem.suffix)
    fig, axs = plt.subplots(1, len(J), figsize=(5 * len(J), 4.2), squeeze=False)
    colours = {"experimenters": "tab:blue", "random": "tab:grey", "tasai": "tab:red"}
    for ax, k in zip(axs[0], J):
        v0, s0 = ans["values"][k], ans["stderr"][k]
        ax.axhspan(v0 - 2 * s0, v0 + 2 * s0, color="gold", alpha=0.4, label="all data +- 2 sigma")
        for r in runs:
            tr = r.get("trajectory") or []
            if not tr:
                continue
            t = [x["beam_time_h"] for x in tr if (x.get("params") or {}).get(k, [None])[0] is not None]
            v = [x["params"][k][0] for x in tr if (x.get("params") or {}).get(k, [None])[0] is not None]
            s = [x["params"][k][1] or 0.0 for x in tr if (x.get("params") or {}).get(k, [None])[0] is not None]
            c = colours.get(r["policy"], "k")
            lab = r["policy"] if not any(l.get_label() == r["policy"] for l in ax.lines) else None
            ax.errorbar(t, v, s, color=c, alpha=0.8 if r["policy"] != "random" else 0.25, lw=1, label=lab,
                        capsize=0, marker=".", ms=3)
        ax.set_xscale("log")
        ax.set_xlabel("beam time (h, counting + moves)")
        ax.set_ylabel(f"{k} (meV)")
        ax.set_ylim(v0 - 12 * max(s0, 0.02 * abs(v0) + 1e-3), v0 + 12 * max(s0, 0.02 * abs(v0) + 1e-3))
        ax.legend(fontsize=8)
    fig.suptitle(f"{ans['leader']}: the J's of each row's fit against beam time")
    fig.tight_layout()
    fig.savefig(jpath, dpi=110)
    plt.close(fig)
