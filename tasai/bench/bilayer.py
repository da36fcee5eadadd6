"""``tasai bench bilayer``: bilayer ferromagnet audit ablation on the shared action space (paper section 5.3.2,
Table 5, Supplementary S5 / Table S6).

Every row runs the real loop on ``examples/bilayer.toml``; every controller chooses, per batch, between bare
Log-GP remapping (``loggp_active``) and ``physics`` refinement, with the same menu, batch size and budget:

* ``none``             no audit: physics every batch;
* ``hybrid``           the deterministic ``hybrid_router`` (mode only, no injections); its ``loggp_active``
                       batches use the Log-GP with the example's ``[discovery.options]``: the reference's
                       energy taper, motion term and box exclusions, aimed at the leader-vs-runner-up
                       disagreement (``target = "disagreement"``: the batch contrast gain x s^2/s0^2 instead
                       of the reference's bare sigma_I^2, which stays next to the seeds where the models
                       agree); it also labels
                       its picks for the router's falsification coverage;
* ``max_disagreement`` top-two max-disagreement injections (2 per batch) with ``physics`` filling the batch
                       (``md_mode_rule = "physics"``, what the reference runner actually did);
* ``max_disagreement_router`` the same injections with the hybrid router choosing the mode (the paper's
                       "same action space as Hybrid");
* ``llm``              the LLM committee (skipped unless ``llm_members`` is given).

Metrics (notes section 7.7): ``time_to_decisive``, ``wrong_leader_dwell``, ``falsification_fraction`` (batches
with >= 1 falsification-probe measurement: an injected menu probe flagged by the planner, or any point inside
the optic region; the Log-GP's coverage labels do not count by themselves), ``optic_hit_fraction`` (batches
with >= 1 point at E >= 6 meV within 0.35 meV of the true optic branch), ``success``.

The output also states, from the truth (a diagnostic, never seen by a planner), how much evidence one probe
after the seeds can carry at best (:func:`one_probe_bound`): the decisive rule needs ln(ratio) +
ln(P(M_A)/P(M_B)) = 9.4 nats, and the best single probe in the window carries ~8 nats in expectation even
with both models frozen at the truth's shared parameters (refitting the leader only lowers it), so with
``batch_size = 1`` decisive at 4 measurements needs a lucky noise draw (its chance is sampled, not taken
from a normal approximation).

Seeds: as in :mod:`tasai.bench.ghost_optic` - the headline's three seed energies at H = 0.24 come from the
candidates' priors (J_par 1.8 +- 0.4), ``--set seeds=paper`` is the paper's variant on the true acoustic
energy (7.598 meV +- 0.03); the ``none`` row states the evidence its measured points carry.
"""
from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput
from tasai.run.streams import RunStreams
from tasai.errors import UsageError
from tasai.bench.ghost_optic import (LLM_METRICS, add_decisive_by, add_design_evidence, apply_seed_rule, llm_notes, load_example,
                                     none_notes, plot_traces, LLM_HINT_FIELD, RIVAL_FIELD, apply_rival_rule, rival_note, policy_setup, region_flagged, run_rows, seed_note, ttd_over_successes)

NAME = "bilayer"
PARALLEL_SEEDS = True   # runs go through tasai.bench.parallel.run_map (ghost_optic.run_rows)
TRUE_MODEL = "M_B"
PAPER = {  # Table S6 medians (five seeds, batch 5, N = 30); Table 5 fractions (one seed)
    "none": {"time_to_decisive": 23, "wrong_leader_dwell": 5, "falsification_fraction": 0.0,
             "optic_hit_fraction": 0.56, "success": "5/5"},
    "hybrid": {"time_to_decisive": 8, "wrong_leader_dwell": 0, "falsification_fraction": 0.17,
               "optic_hit_fraction": 0.50, "success": "5/5"},
    "max_disagreement": {"time_to_decisive": 8, "wrong_leader_dwell": 0, "falsification_fraction": 0.64,
                         "optic_hit_fraction": 0.64, "success": "5/5"},
    "llm": {"time_to_decisive": 8, "wrong_leader_dwell": 0, "falsification_fraction": 0.50,
            "optic_hit_fraction": 0.50, "success": "5/5"},
}
AUDITORS = {"none": "none", "hybrid": "hybrid_router", "max_disagreement": "max_disagreement",
            "max_disagreement_router": "max_disagreement", "llm": "llm_committee"}


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    policies: list[str] = ["none", "hybrid", "max_disagreement", "max_disagreement_router", "llm"]
    batch_size: int = Field(default=5, ge=1)
    budget: int = Field(default=30, ge=1)
    max_inject: int = Field(default=2, ge=0)
    decisive_ratio: float = Field(default=100.0, gt=1)
    md_mode_rule: str = Field(default="physics", description="the max_disagreement row's mode: physics | hybrid_router")
    optic_e_min: float = Field(default=6.0, description="optic hit: E >= this ...")
    optic_tol: float = Field(default=0.35, gt=0, description="... and |E - omega_op(H)| <= this (meV)")
    bound: bool = Field(default=True, description="state the one-probe evidence bound (one_probe_bound, ~2 s)")
    bound_draws: int = Field(default=20000, ge=0, description="noise draws of the one-probe bound's sampled P "
                             "(0 = only the normal approximation)")
    seeds: str = Field(default="prior", description="seed rule: 'prior' (energies from the candidates' priors, "
                       "the headline) or 'paper' (the paper's seeds on the true acoustic energy at H = 0.24: a "
                       "labelled variant)")
    decisive_by: int = Field(default=8, ge=1, description="decisive_by_N: decisive at or before N measurements")
    rival: str = RIVAL_FIELD
    ceiling_draws: int = Field(default=400, ge=0, description="noise draws of the first-batch ceiling "
                               "(first_batch_ceiling, ~6 s); 0 = do not compute it")
    config: str | None = Field(default=None, description="experiment TOML (default examples/bilayer.toml)")
    llm_members: list[dict] = Field(default_factory=list)
    llm_hint: str = LLM_HINT_FIELD
    overrides: list[str] = Field(default_factory=list)


def optic_region(truth_params: dict, cut, e_min: float, tol: float):
    """The optic-hit region of the *true* bilayer (a metric only: the planner never sees it)."""
    p = truth_params

    def region(H, E):
        hkl = cut.hkl(np.asarray(H, float))
        S = p["S"]
        w_ac = 2 * p["J_par"] * S * (2 - np.cos(2 * np.pi * hkl[:, 0]) - np.cos(2 * np.pi * hkl[:, 1])) \
            + p["D"] * (2 * S - 1)
        w_op = w_ac + 2 * p["z_perp"] * S * p["J_perp"]
        E = np.asarray(E, float)
        return (E >= e_min) & (np.abs(E - w_op) <= tol)
    return region


def _grid_seeds_sigma(cfg):
    """The bench config's candidate grid, its seed points and sigma(I) of its noise model (for the diagnostics
    below, which measure the truth without noise)."""
    from tasai.physics.noise import predict_sigma
    from tasai.physics.window import Cut, grid_candidates, make_candidates
    cut = Cut.from_config(cfg.window)
    cand = grid_candidates(cut, cfg.window.n_h, cfg.window.n_e, None)
    seeds = make_candidates(cut, np.asarray([s[0] for s in cfg.seeds], float),
                            np.asarray([s[1] for s in cfg.seeds], float), None)

    def sigma(I):
        return np.asarray(predict_sigma(np.maximum(I, 0.0), cfg.run.count_time, cfg.instrument.noise), float)
    return cand, seeds, sigma


def one_probe_bound(cfg, true_model: str, ratio: float, max_probes: int = 200, draws: int = 20000,
                    seed: int = 2) -> dict | None:
    """How much evidence one probe after the seeds can add for the true model, in expectation.

    Two numbers per competitor c.  *Frozen*: c fixed at the truth's values of its free parameters (the shared
    acoustic branch: J_par, and the amplitude / background of [observation]); a probe at x carries
    G(x) = (I_true - I_c)^2 / (2 sigma^2) nats, sigma from the noise model at the true intensity.  *Refit*: the
    seeds and the probe measured without noise, c refitted by the run's inference engine to them (its fit to the
    seeds, then :meth:`~tasai.inference.InferenceEngine.added_point_chi2` - the refit the menu's ``refit_rows``
    uses), gain = the rise of c's chi2 minus the true model's, / 2; evaluated on up to ``max_probes`` candidates
    spread over those with frozen G >= half its maximum.  The log-likelihood ratio of a probe is ~ N(G, 2G),
    which gives the chance that one probe suffices for the frozen models (exact: Gaussian noise of known sigma).
    With the competitor refitted the ratio is not Gaussian (the refit absorbs large deviations), so
    ``refit_p_one_probe_sampled`` is sampled: ``draws`` noise draws of the seeds + the best refit probe, both
    models refitted exactly (:class:`ProfileRefit`; None when the pair is not of that form), the fraction whose
    ratio reaches the decisive rule (with a 95 % Wilson upper bound when none does);
    ``refit_p_one_probe_enough`` is the normal approximation N(G, 2G), which overstates it.  None when a free
    parameter has no truth counterpart."""
    from tasai.inference import InferenceEngine, build_candidates
    from tasai.planning.policy import Dataset
    obs_t = cfg.observation_for(cfg.instrument.truth.observation)
    shared = {**cfg.instrument.truth.params, "amplitude": obs_t.amplitude, "background": obs_t.background}
    models = build_candidates(cfg)
    by = {m.name: m for m in models}
    if true_model not in by or not cfg.seeds or any(k not in shared for m in models for k in m.free):
        return None
    cand, seeds, sigma = _grid_seeds_sigma(cfg)

    def predict(m, c):
        return np.asarray(m.obs.intensity({**m.fixed, **{k: float(shared[k]) for k in m.free}}, c.hkl, c.E,
                                          c.sigma_e), float)

    def p_enough(need, total):
        return float(0.5 * math.erfc((need - total) / math.sqrt(4.0 * total))) if total > 0 else 0.0

    tm = by[true_model]
    It, Is = predict(tm, cand), predict(tm, seeds)
    st, ss = sigma(It), sigma(Is)
    seed_data = Dataset.empty()
    for i in range(len(seeds.E)):
        seed_data.append(seeds.H[i], seeds.hkl[i], seeds.E[i], Is[i], ss[i], cfg.run.count_time, "seed")
    engine = InferenceEngine(models, cfg.inference.model_copy(update={"mcmc": False}), RunStreams(0).inference_rng())
    st0 = engine.update(seed_data, seeds.sigma_e)
    out = {}
    for m in models:
        if m.name == true_model:
            continue
        G = (It - predict(m, cand)) ** 2 / (2.0 * st ** 2)
        g_seed = float(np.sum((Is - predict(m, seeds)) ** 2 / (2.0 * ss ** 2)))
        j = int(np.argmax(G))
        pool = np.flatnonzero(G >= 0.5 * G[j])
        pool = pool[np.linspace(0, len(pool) - 1, min(max_probes, len(pool))).astype(int)]
        rise = {n: engine.added_point_chi2(n, seed_data, seeds.sigma_e, cand.hkl[pool], cand.E[pool], It[pool],
                                           st[pool], cand.sigma_e[pool]) for n in (m.name, true_model)}
        refit = 0.5 * (rise[m.name] - rise[true_model])
        rj = int(np.argmax(refit))
        need = math.log(ratio) + math.log(m.prior / tm.prior)
        refit_seed = 0.5 * (st0.fits[m.name].chi2 - st0.fits[true_model].chi2)
        sampled = sampled_hi = None
        prof = ProfileRefit.build(cfg, m.name, true_model) if draws > 0 else None
        if prof is not None:
            from tasai.bench import wilson_interval
            llr = prof.sample_llr([int(pool[rj])], draws, RunStreams(seed).rng("noise"))
            k = int(np.sum(llr >= need))
            sampled, sampled_hi = k / draws, wilson_interval(k, draws)[1]
        out[m.name] = {
            "refit_p_one_probe_sampled": sampled, "refit_p_one_probe_sampled_hi95": sampled_hi,
            "sample_draws": draws if sampled is not None else 0,
            "needed_nats": need, "seed_nats": g_seed, "probe_nats": float(G[j]),
            "probe_H": float(cand.H[j]), "probe_E": float(cand.E[j]),
            "p_one_probe_enough": p_enough(need, g_seed + float(G[j])),
            "refit_seed_nats": float(refit_seed), "refit_probe_nats": float(refit[rj]),
            "refit_probe_H": float(cand.H[pool[rj]]), "refit_probe_E": float(cand.E[pool[rj]]),
            "refit_p_one_probe_enough": p_enough(need, float(refit_seed + refit[rj])), "refit_probes": len(pool)}
    return out


class ProfileRefit:
    """The exact global refit of the bilayer pair (one nonlinear free parameter J_par on a grid, the amplitude
    in closed form) to the seeds plus any candidates of the bench grid, measured from the truth - the
    machinery of :func:`first_batch_ceiling` and of the sampled P of :func:`one_probe_bound`.  Uses the truth:
    a diagnostic, never seen by a planner."""

    @classmethod
    def build(cls, cfg, leader: str, true_model: str):
        from tasai.inference import build_candidates
        models = {m.name: m for m in build_candidates(cfg)}
        if set(models) != {leader, true_model} or any(sorted(m.free) != ["J_par", "amplitude"]
                                                      for m in models.values()):
            return None
        self = cls()
        self.A, self.B = A, B = models[leader], models[true_model]
        obs_t = cfg.observation_for(cfg.instrument.truth.observation)   # [observation] with the truth's overrides
        self.truth = truth = {**cfg.instrument.truth.params, "amplitude": obs_t.amplitude}
        self.bkg = bkg = obs_t.background
        if any(abs(m.fixed.get("background", bkg) - bkg) > 1e-12 for m in (A, B)) or "J_par" not in truth:
            return None       # the closed-form amplitude needs the candidates' background to be the truth's
        self.cand, self.seeds, sig = cand, seeds, _ = _grid_seeds_sigma(cfg)

        def I(m, J, amp, c):
            return np.asarray(m.obs.intensity({**m.fixed, "J_par": J, "amplitude": amp}, c.hkl, c.E, c.sigma_e),
                              float)
        self.I = I
        self.yC = I(B, truth["J_par"], truth["amplitude"], cand) - bkg
        self.yS = I(B, truth["J_par"], truth["amplitude"], seeds) - bkg
        self.wC, self.wS = 1 / sig(self.yC + bkg) ** 2, 1 / sig(self.yS + bkg) ** 2
        Js = np.linspace(truth["J_par"] - 0.3, truth["J_par"] + 0.3, 601)
        shape = {n: (np.stack([I(m, J, 1.0, cand) - bkg for J in Js], 1),
                     np.stack([I(m, J, 1.0, seeds) - bkg for J in Js], 1)) for n, m in (("A", A), ("B", B))}
        self.fC, self.fS = shape["A"]
        self.fBC, self.fBS = shape["B"]
        self.need = math.log(cfg.stop.decisive_ratio) + math.log(A.prior / B.prior)
        return self

    def sample_llr(self, S, draws: int, rng) -> np.ndarray:
        """ln(evidence ratio) true model / leader of the seeds + candidates ``S`` in ``draws`` noise draws."""
        S = np.asarray(S, int)
        y0 = np.concatenate([self.yS, self.yC[S]])
        sd = np.concatenate([1 / np.sqrt(self.wS), 1 / np.sqrt(self.wC[S])])
        w = 1 / sd ** 2
        fa, fb = np.vstack([self.fS, self.fC[S]]), np.vstack([self.fBS, self.fBC[S]])
        y = y0[None, :] + rng.normal(0.0, 1.0, (draws, len(y0))) * sd[None, :]      # (draws, points)

        def chi(f):                       # (draws,) exact profile chi2 minimised over the J grid
            ff = (w[:, None] * f ** 2).sum(0)                       # (J,)
            fy = (y * w[None, :]) @ f                               # (draws, J)
            return ((w[None, :] * y ** 2).sum(1)[:, None] - fy ** 2 / ff[None, :]).min(1)
        return 0.5 * (chi(fa) - chi(fb))


def first_batch_ceiling(cfg, leader: str = "M_A", true_model: str = "M_B", draws: int = 400,
                        seed: int = 1) -> dict | None:
    """How often can *any* first batch after the seeds be decisive?  A diagnostic that uses the truth.

    Both candidates have one nonlinear free parameter (J_par) and a linear one (the amplitude), so their
    global refit to any set of points is exact on a J_par grid with the amplitude in closed form (checked
    against the inference engine's multi-start fit: ``profile_chi2`` vs ``engine_chi2``).  Two designs,
    each measured ``draws`` times with the benchmark's noise (seeds included) and both models refitted:

    * ``pair_fill`` - the protocol's action space: the best pair of probes found (all pairs of the 250 best
      single probes) given a refinement fill of batch_size - max_inject points, the leader's D-optimal
      (J_par, amplitude) points after the seeds (the zone-boundary flanks where the physics mode measures);
    * ``greedy5`` - all points of the batch injected, each maximising the leader's refitted chi2 given the
      points before it (the truth's noise-free intensities).

    ``p_decisive`` is the fraction of draws with ln(evidence ratio) >= ln(decisive ratio) + ln(prior odds).
    None when the candidates are not this two-parameter pair."""
    from tasai.inference import InferenceEngine
    from tasai.planning.policy import Dataset
    P = ProfileRefit.build(cfg, leader, true_model)
    if P is None:
        return None
    A, B, I, truth, bkg = P.A, P.B, P.I, P.truth, P.bkg
    cand, seeds = P.cand, P.seeds
    yC, yS, wC, wS, fC, fS = P.yC, P.yS, P.wC, P.wS, P.fC, P.fS

    def sums(idx):
        idx = list(idx)
        return ((wS[:, None] * fS ** 2).sum(0) + (wC[idx, None] * fC[idx] ** 2).sum(0),
                (wS[:, None] * fS * yS[:, None]).sum(0) + (wC[idx, None] * fC[idx] * yC[idx, None]).sum(0),
                float((wS * yS ** 2).sum() + (wC[idx] * yC[idx] ** 2).sum()))

    def add_one(s, idx=slice(None)):   # the monolayer's exact refitted chi2 with each candidate idx added
        ff, fy, yy = s
        f, w, y = fC[idx], wC[idx], yC[idx]
        nff, nfy, nyy = ff[None] + w[:, None] * f ** 2, fy[None] + w[:, None] * f * y[:, None], yy + w * y ** 2
        return (nyy[:, None] - nfy ** 2 / nff).min(1)

    greedy: list[int] = []
    for _ in range(cfg.run.batch_size):
        T = add_one(sums(greedy))
        T[greedy] = -1
        greedy.append(int(np.argmax(T)))

    # D-optimal refinement triple for the monolayer at the truth's shared parameters, after the seeds
    th = np.array([truth["J_par"], truth["amplitude"]])

    def jac(c):
        out = []
        for q in range(2):
            h = 1e-4 * max(1.0, abs(th[q]))
            p, m_ = th.copy(), th.copy()
            p[q] += h
            m_[q] -= h
            out.append((I(A, *p, c) - I(A, *m_, c)) / (2 * h))
        return np.stack(out, 1)
    gC, gS = jac(cand), jac(seeds)
    F = (gS * wS[:, None]).T @ gS
    fill: list[int] = []
    for _ in range(max(cfg.run.batch_size - cfg.audit.max_inject, 0)):
        gain = np.log1p(wC * np.einsum("ni,ij,nj->n", gC, np.linalg.inv(F + 1e-12 * np.eye(2)), gC))
        gain[fill] = -1
        j = int(np.argmax(gain))
        fill.append(j)
        F += wC[j] * np.outer(gC[j], gC[j])
    base = sums(fill)
    T1 = add_one(base)
    top = np.argsort(-T1)[:250]
    best = (-1.0, (0, 0))
    for a, i in enumerate(top[:-1]):
        s = sums(fill + [int(i)])
        T = add_one(s, top[a + 1:])
        k = int(np.argmax(T))
        if T[k] > best[0]:
            best = (float(T[k]), (int(i), int(top[a + 1 + k])))
    pair = list(best[1])

    need = P.need
    rng = RunStreams(seed).rng("noise")   # the simulated noise draws of the Monte Carlo (tasai.run.streams)

    def evaluate(S):
        llr = P.sample_llr(S, draws, rng)
        return float(np.mean(llr)), float(np.mean(llr >= need))

    # cross-check of the exact profile refit against the run's inference engine (multi-start lmfit fits)
    data = Dataset.empty()
    pts = [(seeds, i) for i in range(len(seeds.E))] + [(cand, j) for j in greedy]
    for c, i in pts:
        yy = (yS[i] if c is seeds else yC[i]) + bkg
        data.append(c.H[i], c.hkl[i], c.E[i], yy, 1 / math.sqrt(wS[i] if c is seeds else wC[i]), cfg.run.count_time,
                    "x")
    engine = InferenceEngine([A, B], cfg.inference.model_copy(update={"mcmc": False}), RunStreams(0).inference_rng())
    st = engine.update(data, np.zeros(len(data)))
    ff, fy, yy = sums(greedy)
    profile = float((yy - fy ** 2 / ff).min())
    result = {"need": need, "draws": draws, "profile_chi2": profile, "engine_chi2": float(st.fits[leader].chi2)}
    for key, S in (("greedy5", greedy), ("pair_fill", pair + fill)):
        mean, p = evaluate(S)
        result[key] = {"mean_ln_ratio": mean, "p_decisive": p,
                       "points": [[float(cand.H[j]), float(cand.E[j])] for j in S]}
    return result


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    from tasai.planning.audit import audit_metrics, falsification_fraction, region_hit_fraction
    from tasai.config import load_config
    from tasai.physics.noise import describe
    from tasai.physics.window import Cut
    if protocol.md_mode_rule not in ("hybrid_router", "physics"):
        raise UsageError(f"bench.bilayer.md_mode_rule: {protocol.md_mode_rule!r}; use hybrid_router or physics")
    raw = load_example("bilayer", protocol.config)
    fixed = apply_rival_rule(raw, protocol.rival, NAME)
    seed_pts = apply_seed_rule(raw, protocol.seeds, "bench.bilayer.seeds")
    common, pov, skipped = policy_setup("bilayer", protocol, raw, AUDITORS)
    for pol, opt in (("max_disagreement", protocol.md_mode_rule), ("max_disagreement_router", "hybrid_router")):
        if pol in pov:
            pov[pol].append(f'audit.options.mode_rule="{opt}"')
    cfg0, _ = load_config(data=raw, overrides=common)
    region = optic_region(cfg0.instrument.truth.params, Cut.from_config(cfg0.window), protocol.optic_e_min,
                          protocol.optic_tol)

    def metrics(history, cfg):
        m = audit_metrics(history, TRUE_MODEL, protocol.decisive_ratio)
        add_decisive_by(m, protocol.decisive_by)
        m["falsification_fraction"] = falsification_fraction(region_flagged(history, region, menu_flags_only=True))
        m["optic_hit_fraction"] = region_hit_fraction(history, region)
        m["loggp_fraction"] = float(np.mean([h["mode"] == "loggp_active" for h in history if h.get("phase") != "seed"]
                                            or [0.0]))
        return m

    target = str((cfg0.discovery.options or {}).get("target", "none"))
    rows, traces = run_rows(raw, pov, seeds, progress, metrics, common, skipped)
    ttd_over_successes(rows)
    notes = [
        "every row runs tasai.run.controller.run_experiment on examples/bilayer.toml; rows differ only in the auditor",
        f"max_disagreement mode rule: {protocol.md_mode_rule} (max_disagreement_router: hybrid_router); "
        "injections: top-two G rows of the vetted menu",
        f"optic hit: E >= {protocol.optic_e_min:g} meV and |E - omega_op(H)| <= {protocol.optic_tol:g} meV of the "
        "true optic branch (metric only)",
        "time_to_decisive is the median over successful runs (Supplementary S5 convention)",
        "loggp_active batches: Log-GP with the reference's taper, motion and box options "
        + (f"aimed at the leader-vs-runner-up disagreement (target = {target}: score = batch contrast gain x s^2/s0^2, "
           "not the reference's bare sigma_I^2)" if target != "none" else "and the reference's bare sigma_I^2 (target = none)")
        + "; its coverage labels (z >= falsify_z) feed the router only",
        seed_note(protocol.seeds, seed_pts),
        rival_note(protocol.rival, fixed, cfg0),
    ]
    add_design_evidence(rows, traces, cfg0, TRUE_MODEL)
    notes += none_notes(rows, "none", "; the reference's none never re-measured a point (it consumed its candidate "
                        "list), and its walk along the flanks reached the optic branch (paper none: "
                        "optic_hit_fraction 0.56, decisive at 23)")
    bound = one_probe_bound(cfg0, TRUE_MODEL, protocol.decisive_ratio, draws=protocol.bound_draws) \
        if protocol.bound else None
    for name, b in (bound or {}).items():
        notes.append(
            f"bound (from the truth, diagnostic only): decisive against {name} needs {b['needed_nats']:.2f} nats. "
            f"Models frozen at the truth's parameters: seeds {b['seed_nats']:.2f} + best probe "
            f"({b['probe_H']:.3f}, {b['probe_E']:.2f} meV) {b['probe_nats']:.2f} nats, P(one probe suffices) = "
            f"{b['p_one_probe_enough']:.2f}; with {name} refitted to the noise-free seeds + probe: seeds "
            f"{b['refit_seed_nats']:.2f} + best of {b['refit_probes']} probes ({b['refit_probe_H']:.3f}, "
            f"{b['refit_probe_E']:.2f} meV) {b['refit_probe_nats']:.2f} nats, P = "
            f"{b['refit_p_one_probe_enough']:.2f} by the normal approximation"
            + (f", sampled over {b['sample_draws']} noise draws with both models refitted exactly: "
               f"{b['refit_p_one_probe_sampled']:.2g} (95 % upper bound {b['refit_p_one_probe_sampled_hi95']:.2g})"
               if b.get("refit_p_one_probe_sampled") is not None else "")
            + f" (batch 1 decisive at {len(cfg0.seeds) + 1} needs that)")
    notes += llm_notes(rows)
    ceiling = first_batch_ceiling(cfg0, "M_A", TRUE_MODEL, protocol.ceiling_draws) \
        if protocol.ceiling_draws > 0 and protocol.batch_size > 1 else None
    if ceiling:
        pf, g5 = ceiling["pair_fill"], ceiling["greedy5"]
        notes.append(
            f"first-batch ceiling (from the truth, diagnostic only; first_batch_ceiling, {ceiling['draws']} noise "
            f"draws, both models refitted exactly): in this action space ({protocol.max_inject} injected + "
            f"{protocol.batch_size - protocol.max_inject} refinement points) the best design found with the truth "
            f"is decisive at the first batch end in {pf['p_decisive']:.2f} of runs (mean ln ratio "
            f"{pf['mean_ln_ratio']:.1f}, {ceiling['need']:.2f} needed); with all {protocol.batch_size} points "
            f"injected {g5['p_decisive']:.2f}; even that best pair is first-batch decisive in all {len(seeds)} "
            f"seeds with probability {pf['p_decisive'] ** len(seeds):.2f}")
    return BenchOutput(runs=rows, noise_model=describe(cfg0.instrument.noise),
                       metrics=["time_to_decisive", "decisive_first_batch", f"decisive_by_{protocol.decisive_by}",
                                "wrong_leader_dwell", "falsification_fraction", "optic_hit_fraction", "loggp_fraction",
                                "final_p_true", "design_nats", "distinct_points", *LLM_METRICS],
                       skipped=skipped, notes=notes, extra={"traces": traces, "one_probe_bound": bound,
                                                                "first_batch_ceiling": ceiling})


def plot(output, path: str) -> None:
    plot_traces(output, path, TRUE_MODEL, "bilayer FM ablation: P(M_B) and measured energies")
