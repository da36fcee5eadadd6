"""Log-GP discovery policies: ``loggp`` (bare) and ``enhanced_loggp`` (paper section 3.1, Supplementary S1).

Both regress z = ln(I + eps) with :class:`tasai.planning.gp.LogGP` (per-point noise, Matern-5/2, hyperparameters
refitted on a schedule, incremental Cholesky and candidate-cache updates in between) and choose from the
reachable ``ctx.candidates``.  A batch of n picks is chosen sequentially; after each pick the GP
variance is conditioned on the picked points (and on ``ctx.planned``) -- the exact posterior variance of
the batch, since a GP's variance does not depend on the unseen values -- so picks spread out.

``loggp`` (bare): by default score = latent log-space variance; no grid, taper, clamp or exclusion beyond
never re-proposing a measured or planned candidate (the ghost-optic ablation's explorer).  Options give the
reference's 2-D bilayer explorer (notes section 5.4): ``score="delta_variance"`` (the linearised
sigma_I^2 = s^2 (I + eps)^2), the energy ``taper``, a ``motion_weight`` term and box exclusions from
measured points (``exclusion_h``/``exclusion_e``) and within the batch (``batch_exclusion_h``/``_e``);
``falsify_z`` only annotates picks (never changes them) for the falsification coverage.  ``target="disagreement"``
(off by default) aims a batch the mode router sends to ``loggp_active`` at where the leader and the runner-up
disagree: score = dG x s^2 / s0^2 (then taper and motion).  dG is what the pick adds to the contrast of the batch
so far (planned points included), G(S) = d^T (diag sigma^2 + U U^T)^-1 d / 2 with d the runner-up's minus the
leader's predicted intensity and U U^T their predictive covariance across the points (gradients x fit
covariances: both models may move within their fit uncertainty, so five points that one shift of the leader's
parameters would explain count once); for a single point G is the menu's contrast.  Everything comes from the
inference state, never the truth.  s^2 / s0^2 (the latent variance over its prior value) keeps the GP spreading
the batch.  G already carries the intensity scale, so sigma_I^2 is not used there (it would count brightness
twice and pull the batch back to the bright branch both models fit).  Without a leader and a runner-up
(discovery) the choice is the bare explorer's.

``enhanced_loggp``, what is adopted:

1. a coarse initial grid of ``grid_points`` (default 25) nodes: the smallest odd n x n checkerboard with
   enough nodes, in boustrophedon order (rows of constant E, H alternating), truncated, snapped to the
   nearest reachable candidates (``phase="grid"``);
2. ranking by the linear-intensity variance of the lognormal posterior,
   Var(I) = (e^{s^2} - 1) e^{2 mu + s^2} (optionally capped, ``variance_cap``);
3. consumed-area exclusion: a candidate c is consumed when some measured (or planned) point p has
   (dH / a_H)^2 + (dE / a_E(c))^2 < 1 with a_E(c) = max(exclusion_e_min, k_sigma * sigma_E(c)), sigma_E(c)
   the candidate's cached projected Cooper-Nathans resolution, and a_H = ``exclusion_h`` (r.l.u.) or by
   default ``exclusion_h_fraction`` of the H range (0.03: 0.015 r.l.u. on a 0.5 r.l.u. window, the
   reference benchmark value); with ``exclusion_h_mode="resolution"`` a_H(c) is at least k_sigma times the
   candidate's Cooper-Nathans Q width along the cut (from the instrument model's resolution matrix).  ``exclusion_e_min`` defaults to ``exclusion_e_fraction`` (0.03) of the E range.
   When fewer eligible candidates than needed remain, the ellipses are halved (at most 4 times) and then
   only measured/planned candidates are excluded -- recorded in the proposal score, never silent;
4. a soft 1-D cosine taper on the outer ``taper_fraction`` (10 %) of the energy window,
   w = 1/2 (1 - cos(pi u / 0.1)) for u < 0.1, mirrored above 0.9 (``taper="energy_h"`` also tapers H);
5. optional motion term: score / (1 + motion_weight * MoveTime(position -> candidate)) with
   ``ctx.instrument.move_time``; the position advances along the batch;
6. optional clamp of the GP input (``clamp="decile"``, the JCNS heuristic of the closed loop, made
   scale-free): from the decile medians m_0..m_9 of the intensities, the background is m_i of the first
   i <= 4 whose relative step (m_{i+1} - m_i) / |m_i| exceeds 0.35 (else m_0), tau = bkg + 0.65 (max m - bkg),
   and the GP sees max(0, min(I, tau) - bkg).  The absolute-step test (>= 0.4 in intensity units) of the
   reference is dropped because it depends on the intensity scale.  The clamp is computed from the first r
   points, r the last scheduled refit count, so it changes only when the GP refits.  Off by default.

The policy is a pure function of (data, candidates, planned points): it keeps caches for speed, but a
fresh instance given the same data reproduces the same choices bit for bit.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (boustrophedon_nodes, candidate_proposal, DiscoveryPolicy, DiscoveryPolicySpec, grid_shape,
                       hookimpl, last_refit, LogGP, LoopContext, near_measured, nearest_candidates, Position, Proposal,
                       snapped_sequence, taken_mask)


class _GPOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    epsilon: float | None = Field(default=None, gt=0,
                                  description="log offset eps in ln(I + eps); None = 10th percentile of I at each refit")
    refit_every: int = Field(default=25, ge=1, description="refit hyperparameters at least every this many points")
    refit_growth: float = Field(default=1.25, gt=1.0, le=4.0, description="...or when N has grown by this factor")
    fit_hyperparameters: bool = Field(default=True, description="False keeps the initial hyperparameters")
    length_h: float = Field(default=0.2, gt=0, description="initial H length scale (fraction of the window)")
    length_e: float = Field(default=0.2, gt=0, description="initial E length scale (fraction of the window)")


class BareOptions(_GPOptions):
    """The bare explorer scores the latent log-space variance and only skips measured/planned candidates by
    default (the ghost-optic ablation's explorer).  The options below reproduce the reference's 2-D bilayer
    explorer (notes section 5.4: sigma_I^2 * w_E / (1 + MoveTime), box exclusions (0.03, 0.4) from measured
    points and (0.03, 0.5) within a batch); every one of them is off by default."""
    score: Literal["log_variance", "delta_variance"] = Field(
        default="log_variance", description="'log_variance': s^2 of z = ln(I + eps); 'delta_variance': the "
                                            "linearised sigma_I^2 = s^2 (I + eps)^2 = s^2 e^(2 mu)")
    taper: Literal["none", "energy", "energy_h"] = Field(
        default="none", description="soft cosine taper on the outer taper_fraction of the E (and H) window")
    taper_fraction: float = Field(default=0.1, gt=0, lt=0.5)
    motion_weight: float = Field(default=0.0, ge=0, description="s in score / (1 + s * MoveTime[s])")
    exclusion_h: float = Field(default=0.0, ge=0, description="skip candidates with |dH| < this ...")
    exclusion_e: float = Field(default=0.0, ge=0, description="... and |dE| < this of a measured point (box; "
                                                            "active when both are > 0)")
    batch_exclusion_h: float = Field(default=0.0, ge=0, description="the same box around the batch's own picks "
                                                                  "and planned points ...")
    batch_exclusion_e: float = Field(default=0.0, ge=0, description="... (active when both are > 0)")
    target: Literal["none", "disagreement"] = Field(
        default="none", description="'disagreement': when the loop has a leader and a runner-up (the batches a "
                                    "mode router sends to loggp_active), score = dG x s^2 / s0^2 (x taper, "
                                    "motion): dG what a point adds to the batch's leader-vs-runner-up contrast "
                                    "with both models free to move within their fit covariance (linearised; "
                                    "one point alone: the menu's G), s^2 / s0^2 the GP's latent variance over "
                                    "its prior value (1 far from data, -> 0 at measured and picked points)")
    falsify_z: float | None = Field(
        default=None, gt=0, description="annotation only (the choice stays model-agnostic): flag a pick as a "
                                        "falsification probe when the leader-vs-runner-up contrast there, by the "
                                        "menu's formula (tasai.planning.menu.contrast), reaches z >= this; needs the "
                                        "inference state, so discovery-phase picks are never flagged")


class EnhancedOptions(_GPOptions):
    grid_points: int = Field(default=25, ge=0, le=10000, description="coarse checkerboard nodes before active picks")
    score: Literal["linear_variance", "log_variance"] = "linear_variance"
    variance_cap: float | None = Field(default=None, gt=0, description="cap sigma_I at this (score <= cap^2)")
    taper: Literal["energy", "energy_h", "none"] = "energy"
    taper_fraction: float = Field(default=0.1, gt=0, lt=0.5)
    exclusion: bool = True
    exclusion_h: float | None = Field(default=None, gt=0, description="ellipse H half-axis, r.l.u.")
    exclusion_h_mode: Literal["window", "resolution"] = Field(
        default="window", description="'window': exclusion_h or a fraction of the H range; 'resolution': "
                                      "max(that, k_sigma * the Cooper-Nathans Q width along the cut)")
    exclusion_h_fraction: float = Field(default=0.03, gt=0, le=1, description="...default: this fraction of the H range")
    exclusion_e_min: float | None = Field(default=None, ge=0, description="floor of the E half-axis, meV")
    exclusion_e_fraction: float = Field(default=0.03, ge=0, le=1, description="...default: this fraction of the E range")
    exclusion_k_sigma: float = Field(default=3.0, ge=0, description="E half-axis = max(floor, k * sigma_E)")
    motion_weight: float = Field(default=0.0, ge=0, description="s in score / (1 + s * MoveTime[s])")
    clamp: Literal["none", "decile"] = "none"


def taper_weight(u: np.ndarray, frac: float = 0.1) -> np.ndarray:
    """Soft cosine window on [0, 1]: 1/2 (1 - cos(pi u / frac)) for u < frac, mirrored for u > 1 - frac."""
    u = np.clip(np.asarray(u, float), 0.0, 1.0)
    w = np.ones_like(u)
    lo = u < frac
    hi = u > 1.0 - frac
    w[lo] = 0.5 * (1.0 - np.cos(np.pi * u[lo] / frac))
    w[hi] = 0.5 * (1.0 - np.cos(np.pi * (1.0 - u[hi]) / frac))
    return w


def window_taper(ctx: LoopContext, mode: str, frac: float) -> np.ndarray:
    """Per-candidate taper weight: ``energy`` tapers the outer ``frac`` of the E window, ``energy_h`` also H."""
    c = ctx.candidates
    if mode == "none":
        return np.ones(len(c))
    e0, e1 = ctx.cut.e_range
    w = taper_weight((c.E - e0) / ((e1 - e0) or 1.0), frac)
    if mode == "energy_h":
        h0, h1 = ctx.cut.h_range
        w = w * taper_weight((c.H - h0) / ((h1 - h0) or 1.0), frac)
    return w


def decile_clamp(I: np.ndarray) -> tuple[float, float] | None:
    """(background, tau) of the scale-free decile heuristic, or None with fewer than 10 points."""
    I = np.sort(np.asarray(I, float))
    if len(I) < 10:
        return None
    m = np.array([np.median(b) for b in np.array_split(I, 10)])
    bkg = m[0]
    for i in range(5):
        if (m[i + 1] - m[i]) / max(abs(m[i]), 1e-12) > 0.35:
            bkg = m[i]
            break
    tau = bkg + 0.65 * (m.max() - bkg)
    return float(bkg), float(tau)


class LogGPPolicy(DiscoveryPolicy):
    """The bare Log-GP explorer (also the engine of the enhanced one)."""
    name = "loggp"
    OPTIONS = BareOptions

    def __init__(self, **options):
        self.opt = self.OPTIONS(**options)
        self.gp: LogGP | None = None
        self._gp_key = None
        self.last_info: dict = {}

    # ------------------------------------------------------------------------------------------ GP
    def _gp_for(self, ctx: LoopContext) -> LogGP:
        key = (tuple(ctx.cut.h_range), tuple(ctx.cut.e_range))
        if self.gp is None or key != self._gp_key:
            o = self.opt
            self.gp = LogGP(ctx.cut.h_range, ctx.cut.e_range, eps=o.epsilon, growth=o.refit_growth, every=o.refit_every,
                            fit_hyper=o.fit_hyperparameters, init=(1.0, o.length_h, o.length_e, 1e-3))
            self._gp_key = key
        return self.gp

    def gp_inputs(self, ctx: LoopContext):
        d = ctx.data
        return d.H, d.E, d.I, d.sigma

    def fitted_cache(self, ctx: LoopContext):
        gp = self._gp_for(ctx)
        gp.update(*self.gp_inputs(ctx))
        return gp, gp.attach(ctx.candidates.H, ctx.candidates.E)

    # ------------------------------------------------------------------------------------------ scoring
    def base_score(self, ctx: LoopContext, cache, var: np.ndarray) -> np.ndarray:
        if self.opt.score == "delta_variance":
            return var * np.exp(2.0 * cache.mu)
        return var

    def eligible(self, ctx: LoopContext, taken: np.ndarray, chosen: list[int], need: int):
        """Bare: measured/planned candidates are never re-proposed; with the box options also those near a
        measured point or near this batch's picks/planned points.  If the boxes leave nothing, only
        measured/planned candidates are excluded (recorded in ``last_info``)."""
        free = ~taken
        o = self.opt
        ok = free.copy()
        boxes = []
        c = ctx.candidates
        if o.exclusion_h > 0 and o.exclusion_e > 0 and len(ctx.data):
            ok &= ~near_measured(c.H, c.E, ctx.data.H, ctx.data.E, o.exclusion_h, o.exclusion_e)
            boxes.append("measured box")
        if o.batch_exclusion_h > 0 and o.batch_exclusion_e > 0 and chosen:
            f = np.asarray(chosen, int)
            ok &= ~near_measured(c.H, c.E, c.H[f], c.E[f], o.batch_exclusion_h, o.batch_exclusion_e)
            boxes.append("batch box")
        if not boxes:
            return free, "measured/planned excluded"
        if ok.any():
            return ok, " + ".join(boxes)
        return free, f"{' + '.join(boxes)} exhausted: measured/planned excluded"

    def active(self, ctx: LoopContext, n: int, taken: np.ndarray, phase_out: list[Proposal]) -> list[Proposal]:
        if n <= 0:
            return []
        c = ctx.candidates
        gp, cache = self.fitted_cache(ctx)
        planned_idx = list(nearest_candidates(ctx, [p.H for p in ctx.planned], [p.E for p in ctx.planned])) \
            if ctx.planned else []
        fixed = planned_idx + [int(np.flatnonzero((c.H == p.H) & (c.E == p.E))[0]) for p in phase_out
                               if np.any((c.H == p.H) & (c.E == p.E))]
        chosen: list[int] = []
        out: list[Proposal] = []
        pos = ctx.position
        joint = self.joint_contrast(ctx)
        for k in range(n):
            fantasy = fixed + chosen
            var = cache.conditioned_variance(fantasy) if fantasy else cache.latent()[1]
            if joint is not None:     # targeted: what the point adds to the batch's contrast x the GP's share left
                score = joint.gain(fantasy) * var / max(float(gp.hyper.s2), 1e-300)
            else:
                score = self.base_score(ctx, cache, var)
            score = self.modulate(ctx, score, pos)
            taken_now = taken.copy()
            if chosen:
                taken_now[chosen] = True
            ok, how = self.eligible(ctx, taken_now, fantasy, n - k)
            if not ok.any():
                break
            s = np.where(ok, score, -np.inf)
            j = int(np.argmax(s))
            chosen.append(j)
            out.append(candidate_proposal(ctx, j, float(score[j]), "discovery", self.name))
            pos = Position(*[float(v) for v in c.hkl[j]], float(c.E[j]))
            self.last_info = {"exclusion": how, "n_data": len(ctx.data), "n_fit": gp.n_fit, "hyper": gp.hyper.as_dict()}
        return out

    def joint_contrast(self, ctx: LoopContext) -> "_JointContrast | None":
        """The leader-vs-runner-up batch contrast over the candidates (``target="disagreement"``), or None
        (target off, or no leader and runner-up: discovery).  From the inference state only."""
        st = ctx.inference
        if getattr(self.opt, "target", "none") == "none" or st is None or getattr(st, "runner_up", None) is None \
                or st.runner_up == st.leader:
            return None
        from tasai.api import contrast
        c = ctx.candidates
        names = [st.leader, st.runner_up]
        _, pred, sigma = contrast(st, names, c.hkl, c.E, np.asarray(c.sigma_e, float), ctx.options.get("noise"),
                                  ctx.count_time)
        U = []
        for nm in names:
            fit = st.fits.get(nm)
            g = np.asarray(st.gradient(nm, c.hkl, c.E, np.asarray(c.sigma_e, float)), float)
            if fit is None or g.ndim != 2 or g.shape[1] == 0:
                continue
            cov = np.asarray(fit.planning_cov(), float)
            if cov.shape != (g.shape[1], g.shape[1]) or not np.all(np.isfinite(cov)):
                continue
            w, V = np.linalg.eigh(0.5 * (cov + cov.T))
            U.append(g @ (V * np.sqrt(np.maximum(w, 0.0))))
        U = np.hstack(U) if U else np.zeros((len(c), 0))
        d = np.nan_to_num(np.asarray(pred[1] - pred[0], float), nan=0.0, posinf=0.0, neginf=0.0)
        if not np.any(d != 0):
            return None
        return _JointContrast(d, np.asarray(sigma, float), np.nan_to_num(U, nan=0.0, posinf=0.0, neginf=0.0))

    def modulate(self, ctx: LoopContext, score: np.ndarray, pos: Position) -> np.ndarray:
        o = self.opt
        c = ctx.candidates
        if o.taper != "none":
            score = score * window_taper(ctx, o.taper, o.taper_fraction)
        if o.motion_weight > 0:
            mt = np.asarray(ctx.instrument.move_time(pos, c.hkl, c.E), float)
            score = score / (1.0 + o.motion_weight * mt)
        return score

    def suggest(self, ctx: LoopContext, n: int) -> list[Proposal]:
        if n <= 0 or len(ctx.candidates) == 0:
            return []
        taken = taken_mask(ctx)
        out = self.active(ctx, n, taken, [])
        if self.opt.falsify_z is not None and out:
            self.flag_falsifiers(ctx, out, self.opt.falsify_z)
        return out

    @staticmethod
    def flag_falsifiers(ctx: LoopContext, props: list[Proposal], z_min: float) -> None:
        """Mark the proposals where the current leader and runner-up differ by z >= ``z_min`` (the menu's
        contrast, sigma from the run's noise model): what the falsification coverage counts."""
        st = ctx.inference
        if st is None or getattr(st, "runner_up", None) is None or st.runner_up == st.leader:
            return
        from tasai.api import contrast
        hkl = np.asarray([p.hkl for p in props], float)
        E = np.asarray([p.E for p in props], float)
        c = ctx.candidates
        idx = nearest_candidates(ctx, [p.H for p in props], E)
        G, _, _ = contrast(st, [st.leader, st.runner_up], hkl, E, np.asarray(c.sigma_e, float)[idx],
                           ctx.options.get("noise"), ctx.count_time)
        z = np.sqrt(2.0 * G[0])
        for p, zi in zip(props, z):
            p.is_falsification_probe = bool(np.isfinite(zi) and zi >= z_min)

    # ------------------------------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """Informational: the choices are recomputed from the data (a fresh instance reproduces them)."""
        return {"gp": self.gp.state_dict() if self.gp is not None else None}

    def load_state_dict(self, state: dict) -> None:
        # nothing to restore: hyperparameters are a deterministic function of data[:r] (r = the last
        # scheduled refit count) and are recomputed on the first suggest()
        pass


class _JointContrast:
    """G of a set S of points, the leader and the runner-up linearised in their free parameters with their
    fit covariances: G(S) = d^T (diag sigma^2 + U U^T)^-1 d / 2, d = I_runner - I_leader, U = [g_A L_A, g_B L_B]
    (L L^T = cov); for one point the menu's G.  ``gain(S)`` is G(S + x) - G(S) for every candidate x (Woodbury
    in the q = p_A + p_B parameter directions, vectorised)."""

    def __init__(self, d, sigma, U):
        self.d, self.w, self.U = d, 1.0 / np.maximum(sigma, 1e-12) ** 2, U

    def _g(self, a, b, M):
        return 0.5 * (a - np.einsum("...i,...i->...", b, np.linalg.solve(M, b[..., None])[..., 0]))

    def gain(self, S) -> np.ndarray:
        S = np.asarray(S, int)
        d, w, U = self.d, self.w, self.U
        q = U.shape[1]
        a = float(np.sum(w[S] * d[S] ** 2)) if len(S) else 0.0
        b = (U[S].T @ (w[S] * d[S])) if len(S) else np.zeros(q)
        M = np.eye(q) + ((U[S].T * w[S]) @ U[S] if len(S) else 0.0)
        g0 = self._g(a, b, M) if q else 0.5 * a
        if q == 0:
            return 0.5 * w * d ** 2
        a1 = a + w * d ** 2
        b1 = b[None, :] + U * (w * d)[:, None]
        M1 = M[None] + np.einsum("ni,nj->nij", U * w[:, None], U)
        return np.maximum(self._g(a1, b1, M1) - g0, 0.0)


class EnhancedLogGPPolicy(LogGPPolicy):
    name = "enhanced_loggp"
    OPTIONS = EnhancedOptions

    def __init__(self, **options):
        super().__init__(**options)
        self._grid_key = None
        self._grid_seq = np.zeros(0, int)
        self._excl = None   # (cand key, n points seen, H seen, E seen, dmin)

    # ------------------------------------------------------------------------------------------ grid
    def grid_sequence(self, ctx: LoopContext) -> np.ndarray:
        c = ctx.candidates
        key = (len(c), float(c.H.sum()), float(c.E.sum()), tuple(ctx.cut.h_range), tuple(ctx.cut.e_range))
        if key != self._grid_key:
            g = self.opt.grid_points
            if g > 0:
                n_h, n_e = grid_shape(g, True)
                Hn, En = boustrophedon_nodes(ctx.cut.h_range, ctx.cut.e_range, n_h, n_e, True, "e_rows")
                self._grid_seq = snapped_sequence(ctx, Hn[:g], En[:g])
            else:
                self._grid_seq = np.zeros(0, int)
            self._grid_key = key
        return self._grid_seq

    # ------------------------------------------------------------------------------------------ GP input
    def gp_inputs(self, ctx: LoopContext):
        d = ctx.data
        if self.opt.clamp == "none":
            return d.H, d.E, d.I, d.sigma
        r = last_refit(len(d), self.opt.refit_growth, self.opt.refit_every) if self.opt.fit_hyperparameters else len(d)
        cl = decile_clamp(d.I[:r]) if r >= 10 else None
        if cl is None:
            return d.H, d.E, d.I, d.sigma
        bkg, tau = cl
        return d.H, d.E, np.maximum(0.0, np.minimum(d.I, tau) - bkg), d.sigma

    # ------------------------------------------------------------------------------------------ scoring
    def base_score(self, ctx, cache, var):
        if self.opt.score == "log_variance":
            return var
        s = cache.linear_variance(var)
        if self.opt.variance_cap is not None:
            s = np.minimum(s, self.opt.variance_cap ** 2)
        return s

    def taper(self, ctx: LoopContext) -> np.ndarray:
        return window_taper(ctx, self.opt.taper, self.opt.taper_fraction)

    def modulate(self, ctx, score, pos):
        score = score * self.taper(ctx)
        if self.opt.motion_weight > 0:
            c = ctx.candidates
            mt = np.asarray(ctx.instrument.move_time(pos, c.hkl, c.E), float)
            score = score / (1.0 + self.opt.motion_weight * mt)
        return score

    def half_axes(self, ctx: LoopContext) -> tuple[np.ndarray, np.ndarray]:
        """Per-candidate ellipse half-axes (a_H in r.l.u., a_E in meV)."""
        c = ctx.candidates
        h0, h1 = ctx.cut.h_range
        e0, e1 = ctx.cut.e_range
        ah = self.opt.exclusion_h if self.opt.exclusion_h is not None else self.opt.exclusion_h_fraction * ((h1 - h0) or 1.0)
        emin = self.opt.exclusion_e_min if self.opt.exclusion_e_min is not None else self.opt.exclusion_e_fraction * (e1 - e0)
        sig = np.nan_to_num(np.asarray(c.sigma_e, float), nan=0.0)
        ae = np.maximum(emin, self.opt.exclusion_k_sigma * sig)
        ahv = np.full(len(c), float(ah))
        if self.opt.exclusion_h_mode == "resolution":
            ahv = np.maximum(ahv, self.opt.exclusion_k_sigma * self.sigma_h(ctx))
        return np.maximum(ahv, 1e-12), np.maximum(ae, 1e-12)

    def sigma_h(self, ctx: LoopContext) -> np.ndarray:
        """Gaussian sigma (r.l.u. of the cut coordinate H) of the Cooper-Nathans resolution along the cut,
        integrated over the other axes: sqrt(u^T C u) / |q_d| with C = M^-1 (Q block), u the unit cut direction
        in the resolution frame (Q_x along Q, Q_y in plane, Q_z vertical) and |q_d| its length in 1/A.  The
        Q_x-Q_y correlation is neglected (diagonal of C), which keeps the result independent of the frame's
        handedness.  Cached per candidate set; needs an instrument model with ``q_sample`` (TASModel)."""
        c = ctx.candidates
        along = c.extra.get("direction") if ctx.cut.direction is None else None   # a domain: per candidate
        key = (len(c), float(c.H.sum()), float(c.E.sum()),
               tuple(np.asarray(ctx.cut.direction, float)) if along is None else float(np.abs(along).sum()))
        if getattr(self, "_sig_h_key", None) == key:
            return self._sig_h
        inst = ctx.instrument
        if not hasattr(inst, "q_sample"):
            from tasai.api import ConfigError
            raise ConfigError("discovery.options.exclusion_h_mode",
                              f"'resolution' needs an instrument model with q_sample (a TAS model); "
                              f"{type(inst).__name__} has none", value="resolution")
        res = inst.resolution(c.hkl, c.E)
        C = np.linalg.inv(np.where(np.isfinite(res.matrix), res.matrix, np.eye(4)))
        Q = inst.q_sample(c.hkl)
        qn = np.linalg.norm(Q[:, :2], axis=1)
        qhat = np.where(qn[:, None] > 0, Q[:, :2] / np.maximum(qn, 1e-12)[:, None], np.array([1.0, 0.0]))
        if along is None:
            qd_vec = inst.q_sample(np.asarray(ctx.cut.direction, float).reshape(1, 3))[0]
            qd_len = max(float(np.linalg.norm(qd_vec)), 1e-12)
            qd = qd_vec / qd_len          # unit cut direction (sample frame)
            ux = qhat @ qd[:2]
            uy = qhat[:, 0] * qd[1] - qhat[:, 1] * qd[0]
            var = ux ** 2 * C[:, 0, 0] + uy ** 2 * C[:, 1, 1] + qd[2] ** 2 * C[:, 3, 3]
        else:                             # a domain's path: each candidate's own direction along the path
            qv = inst.q_sample(np.asarray(along, float))
            qd_len = np.linalg.norm(qv, axis=1)
            qd = np.where(qd_len[:, None] > 0, qv / np.maximum(qd_len, 1e-12)[:, None], 0.0)
            qd_len = np.where(qd_len > 0, qd_len, 1.0)   # a constant-Q part: no width along the path
            ux = np.sum(qhat * qd[:, :2], axis=1)
            uy = qhat[:, 0] * qd[:, 1] - qhat[:, 1] * qd[:, 0]
            var = ux ** 2 * C[:, 0, 0] + uy ** 2 * C[:, 1, 1] + qd[:, 2] ** 2 * C[:, 3, 3]
        ok = np.all(np.isfinite(res.matrix.reshape(len(c), -1)), axis=1)
        if not ok.any():
            from tasai.api import ConfigError
            raise ConfigError("discovery.options.exclusion_h_mode",
                              "'resolution' needs a Cooper-Nathans resolution, but the instrument model gives none "
                              "(kinematics = 'none'?); use 'window'", value="resolution")
        sig = np.where(ok, np.sqrt(np.maximum(var, 0.0)) / qd_len, 0.0)
        self._sig_h_key, self._sig_h = key, sig
        return sig

    def ellipse_dmin(self, ctx: LoopContext) -> np.ndarray:
        """Per candidate: min over measured points of the ellipse distance (< 1 = consumed), incremental."""
        c = ctx.candidates
        d = ctx.data
        key = (len(c), float(c.H.sum()), float(c.E.sum()), tuple(ctx.cut.h_range), tuple(ctx.cut.e_range))
        st = self._excl
        if st is None or st[0] != key or len(d) < st[1] or not (
                np.array_equal(d.H[:st[1]], st[2]) and np.array_equal(d.E[:st[1]], st[3])):
            st = (key, 0, np.zeros(0), np.zeros(0), np.full(len(c), np.inf))
        dmin = st[4]
        if len(d) > st[1]:
            ah, ae = self.half_axes(ctx)
            dmin = dmin.copy()
            for i in range(st[1], len(d), 32):
                dh = (c.H[:, None] - d.H[None, i:i + 32]) / ah[:, None]
                de = (c.E[:, None] - d.E[None, i:i + 32]) / ae[:, None]
                dmin = np.minimum(dmin, np.sqrt((dh * dh + de * de).min(axis=1)))
        self._excl = (key, len(d), d.H.copy(), d.E.copy(), dmin)
        return dmin

    def eligible(self, ctx, taken, fantasy, need):
        free = ~taken
        if not self.opt.exclusion:
            return free, "measured/planned excluded"
        dmin = self.ellipse_dmin(ctx)
        if fantasy:
            c = ctx.candidates
            ah, ae = self.half_axes(ctx)
            f = np.asarray(fantasy, int)
            dh = (c.H[:, None] - c.H[None, f]) / ah[:, None]
            de = (c.E[:, None] - c.E[None, f]) / ae[:, None]
            dmin = np.minimum(dmin, np.sqrt((dh * dh + de * de).min(axis=1)))
        scale = 1.0
        for _ in range(5):
            ok = free & (dmin >= scale)
            if ok.sum() >= min(need, free.sum()) and ok.any():
                return ok, f"ellipses x{scale:g}"
            scale *= 0.5
        return free, "ellipses exhausted: measured/planned excluded"

    def suggest(self, ctx: LoopContext, n: int) -> list[Proposal]:
        if n <= 0 or len(ctx.candidates) == 0:
            return []
        taken = taken_mask(ctx)
        seq = self.grid_sequence(ctx)
        out: list[Proposal] = []
        if len(seq):
            todo = seq[~taken[seq]][:n]
            out = [candidate_proposal(ctx, int(j), 1.0, "grid", self.name) for j in todo]
            taken[todo] = True
        if len(out) < n:
            out += self.active(ctx, n - len(out), taken, out)
        return out


@hookimpl
def tasai_discovery_policies():
    yield DiscoveryPolicySpec(name="loggp", factory=LogGPPolicy, options=BareOptions,
                              summary="Bare Log-GP: maximum GP variance; optional taper, motion term and box "
                                      "exclusions (off by default), no grid or clamp")
    yield DiscoveryPolicySpec(name="enhanced_loggp", factory=EnhancedLogGPPolicy, options=EnhancedOptions,
                              summary="Enhanced Log-GP: coarse grid, linear-intensity variance, resolution "
                                      "ellipse exclusion, energy taper, optional motion term and clamp")
