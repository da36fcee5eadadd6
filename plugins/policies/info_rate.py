"""``info_rate``: the physics-informed refinement policy (paper section 3.2 and Supplementary S4.1).

For every candidate x and every *live* model m (posterior weight > ``live_threshold``), at m's current fit:

* refinement information (Laplace):  R_m(x) = ½ ln(1 + g_mᵀ Σ_m g_m / σ_m²), with g_m = dI_m/dθ at the
  fit, Σ_m the fit's planning covariance (the escalated MCMC covariance, else the joint Laplace inverse,
  which keeps the correlated width of a parameter pinned at a bound - treating it as known would hide
  exactly the direction that needs data) and σ_m the predicted measurement uncertainty
  at the predicted intensity I_m(x) for the count time (``tasai.physics.noise.predict_sigma`` with the run's
  noise model);
* model contrast (falsification value):  G_c(x), the expected log-likelihood ratio one point carries between
  the leader L and each live competitor c (``tasai.physics.noise.expected_llr``, symmetrised): for count noise
  the Kullback-Leibler divergence of the counts law the fit uses (Poisson, negative binomial with the
  systematic), for Gaussian noise (I_L - I_c)² / (2 σ_Lc²) with σ_Lc² = ½(σ_L² + σ_c²) - the small-difference
  limit of the count form;
* forced diagnostic coverage: while no measurement lies within ``diagnostic_radius`` (in H) of a
  high-symmetry point of the cut, the best candidate of that column receives ``diagnostic_boost`` x the
  largest information in the pool.  High-symmetry points are, by default, the H values where
  Q = origin + H·direction has every component a multiple of ½ (zone centres and boundaries, e.g. H =
  0.5, 1.0, 1.5 on the pilot's (H,H,0) cut) inside the candidates' H range, and with ``diagnostic_outside``
  > 0 also those at most that far outside it (their nearest columns stand in: with 0.03 a window H ∈
  [0.02, 0.48] gets diagnostic columns near Γ and the zone boundary); ``diagnostic_h`` lists them
  explicitly instead.  The best
  candidate of a column is the one with the highest posterior-weighted predicted signal-to-noise
  (I - background)/σ, i.e. where the live models put the branch.

The one-step information handed to the sequencer is

    info(x) = Σ_m w_m R_m(x) + contrast_weight · Σ_{c≠L} w_c G_c(x) + diagnostic(x)

(weights w renormalised over the live models), and the sequencer ranks by α = info^γ / (count + move).
With ``criterion = "a_optimal"`` the refinement part R_m is instead the fraction of the trace of Σ_m that
the point removes, (|Σ_m g|²/(σ² + gᵀΣ_m g))/tr Σ_m (and for a set S, 1 - tr Σ_{m,S}/tr Σ_m with Σ_{m,S} the
Laplace posterior after S): it targets the summed parameter variances (the RMS error) instead of the
volume of the credible region, which the log det can shrink by refining parameters already well known.
Other chi2 basins of a fit (``FitResult.basins``, reported when the inference engine runs its global
exploration) are competitors of that fit: with ``basin_contrast`` (default) each adds
v_b G(I, I_b) (the same expected log-likelihood ratio) to the contrast term, v_b = w_m exp(-Δχ²_b/2) / (1 + Σ_b' exp(-Δχ²_b'/2)), so
points that tell the basins apart gain value (fits without basins are unaffected).

Adaptive count time (``count_times``, a menu in seconds; off by default = the run's fixed count time):
every candidate gets the menu time t maximising its one-step rate info(t)^γ / (t + move) with the move
from the current position; info, the set gain and the marginal gains are then those of the point counted
for its t (σ from the noise model at t), and ``pool.count_time`` carries the times to the sequencer and the
instrument.  Exact for batch size 1; in a batch the later points' moves are not known to the policy.

``pool.gain_fn(S)`` is the joint information of a set S,

    Σ_m w_m ½ log det(I + Σ_m^{½} G_Sᵀ W_S G_S Σ_m^{½}) + contrast_weight · Σ_{i∈S} C(i) + diagnostic bonus
    of each distinct high-symmetry column in S,

which has diminishing returns in the refinement part (the contrast part is additive: independent
points add log-likelihood ratios) and equals ``info`` for a single point.  ``pool.extra["marginal_gain"]
(S)`` returns gain(S ∪ {j}) - gain(S) for every candidate j at once (matrix-determinant lemma, one
p x p solve per model), for greedy set builders.  Components are in ``pool.extra``: ``info_refine``,
``contrast``, ``diagnostic``, ``predicted`` (posterior-mean intensity), ``sigma`` and ``live``.
"""
from __future__ import annotations

import math
from typing import Literal, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from tasai.api import hookimpl, LoopContext, RefinementPolicy, RefinementPolicySpec, ScoredPool, UsageError


class InfoRateOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    gamma: float = Field(default=0.7, gt=0, le=2, description="exponent of the information rate info^γ/(t+move)")
    contrast_weight: float = Field(default=1.0, ge=0, description="weight of the leader-vs-competitor contrast term")
    live_threshold: float = Field(default=1e-3, ge=0, lt=1, description="models with posterior above this are live")
    forced_seeds: bool = Field(default=True, description="boost unmeasured high-symmetry columns (diagnostic seeds)")
    diagnostic_h: list[float] | None = Field(default=None, description="explicit high-symmetry H values of the cut")
    diagnostic_radius: float = Field(default=0.03, gt=0, description="a column counts as measured within this |ΔH|")
    diagnostic_boost: float = Field(default=2.0, ge=0, description="diagnostic info = boost x the pool's largest info")
    diagnostic_outside: float = Field(default=0.0, ge=0, description="also use high-symmetry points up to this far "
                                      "(r.l.u.) outside the candidates' H range, via their nearest column")
    noise: dict | None = Field(default=None, description="a [instrument.noise] table overriding the instrument's")
    criterion: Literal["d_optimal", "a_optimal"] = Field(
        default="d_optimal", description="refinement information: 'd_optimal' = ½ log det gain (the paper's "
        "InfoGain, nats); 'a_optimal' = fraction of the posterior variance trace tr(Σ) a point or set removes")
    a_params: list[str] | None = Field(
        default=None, description="a_optimal: the parameters whose variance trace counts (e.g. the exchanges, "
        "not the fitted amplitude and background, whose variances are in other units); None = every free "
        "parameter.  Names a model does not fit are ignored; a model fitting none of them counts all")
    basin_contrast: bool = Field(default=True, description="treat the other chi2 basins a fit reports "
                                 "(FitResult.basins, from the engine's global exploration) as competitors of the "
                                 "best fit: contrast term weighted by each basin's likelihood ratio")
    count_times: list[float] | None = Field(
        default=None, description="adaptive count time: a menu of count times (s); each candidate gets the one "
        "that maximises its information rate info(t)^γ / (t + move from the current position).  None = the "
        "run's fixed count time (the paper)")

    @field_validator("count_times")
    @classmethod
    def _menu(cls, v):
        if v is None:
            return v
        if not v or any(not (math.isfinite(t) and t > 0) for t in v):
            raise ValueError("count_times must be a non-empty list of finite times > 0 s")
        return sorted(set(float(t) for t in v))


def high_symmetry_h(cut, H: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """H values where every component of the cut's Q is a multiple of ½, inside the candidates' H range
    widened by ``tol`` on each side."""
    Hu = np.unique(np.round(H, 9))
    lo, hi = float(Hu.min()) - tol, float(Hu.max()) + tol
    d = np.asarray(cut.direction, float)
    o = np.asarray(cut.origin, float)
    # candidate H values where one component hits a half-integer, then keep those where all do
    out = []
    nz = np.flatnonzero(np.abs(d) > 1e-12)
    if len(nz) == 0:
        return np.zeros(0)
    j = nz[0]
    k0 = int(np.ceil(2 * (o[j] + min(lo * d[j], hi * d[j])) - 1e-9))
    k1 = int(np.floor(2 * (o[j] + max(lo * d[j], hi * d[j])) + 1e-9))
    for k in range(k0, k1 + 1):
        h = (k / 2 - o[j]) / d[j]
        q = o + h * d
        if np.all(np.abs(2 * q - np.round(2 * q)) < 1e-6) and lo <= h <= hi:
            out.append(h)
    return np.array(sorted(out))


def high_symmetry_candidates(c) -> np.ndarray:
    """A domain's high-symmetry H (path coordinate): where a candidate's Q has every component a multiple of ½."""
    hkl = np.asarray(c.hkl, float)
    hs = np.all(np.abs(2 * hkl - np.round(2 * hkl)) < 1e-6, axis=1)
    return np.unique(np.round(np.asarray(c.H, float)[hs], 9))


class InfoRatePolicy(RefinementPolicy):
    name = "info_rate"

    def __init__(self, **options):
        self.opt = InfoRateOptions(**options)
        self.gamma = self.opt.gamma

    def score(self, ctx: LoopContext, candidates) -> ScoredPool:
        st = ctx.inference
        if st is None:
            raise UsageError("the info_rate refinement policy needs ctx.inference (an InferenceState): "
                             "run it in the physics phase after at least one inference update")
        from tasai.api import expected_llr, noise_from_context, predict_sigma
        noise = noise_from_context(ctx, self.opt.noise, "refinement.options.noise")
        o = self.opt
        c = candidates
        N = len(c)
        t = np.full(N, float(ctx.count_time))
        post = st.posterior
        live = [n for n in st.ranking() if post[n] > o.live_threshold] or [st.leader]
        wl = np.array([post[n] for n in live])
        wl = wl / wl.sum()
        leader = live[0] if st.leader not in live else st.leader
        preds, grads, Ls = {}, {}, {}
        Lt: dict[str, np.ndarray] = {}      # a_params: rows of L for the targeted parameters (trace of their block)
        for n in live:
            preds[n] = st.predict(n, c.hkl, c.E, c.sigma_e)
            f = st.fits[n]
            if f.free:
                grads[n] = st.gradient(n, c.hkl, c.E, c.sigma_e)
                Ls[n] = _sqrt_psd(f.planning_cov() if hasattr(f, "planning_cov") else np.asarray(f.cov, float))
                if o.a_params is not None:  # the trace of the targeted parameters' block: L's rows for them
                    rows = [i for i, k in enumerate(getattr(f, "free", ())) if k in o.a_params]
                    if rows and len(rows) < len(Ls[n]):
                        Lt[n] = Ls[n][rows]

        basins = []  # (weight, model, predicted intensity) of other chi2 basins of the live fits
        if o.basin_contrast and o.contrast_weight > 0:
            from tasai.api import as_hkl
            for n, w in zip(live, wl):
                f = st.fits[n]
                bs = getattr(f, "basins", None) or []
                if not bs:
                    continue
                lr = np.exp(-0.5 * np.maximum(np.array([b["chi2"] for b in bs]) - f.chi2, 0.0))
                vb = lr / (1.0 + lr.sum())
                mdl = st.model(n)
                for b, v in zip(bs, vb):
                    Ib = mdl.obs.intensity(mdl.params(b["values"]), as_hkl(c.hkl), np.asarray(c.E, float), c.sigma_e)
                    basins.append((w * v, n, Ib))

        def components(tv: np.ndarray):
            """(refine, contrast, {model: A}, {model: sigma}) at per-candidate count times ``tv``."""
            sg = {n: predict_sigma(preds[n], tv, noise) for n in live}
            A_ = {n: (grads[n] @ Ls[n]) / sg[n][:, None] for n in grads}
            ref = np.zeros(N)
            for n, w in zip(live, wl):
                if n not in A_:
                    continue
                if o.criterion == "a_optimal":
                    ref += w * _a_gain(A_[n], Lt.get(n, Ls[n]), np.eye(A_[n].shape[1]))
                else:
                    ref += w * 0.5 * np.log1p(np.einsum("ij,ij->i", A_[n], A_[n]))
            con = np.zeros(N)
            if o.contrast_weight > 0:
                IL = preds[leader]
                for n, w in zip(live, wl):
                    if n == leader:
                        continue
                    con += w * expected_llr(IL, preds[n], tv, noise)
                for v, n, Ib in basins:
                    con += v * expected_llr(preds[n], Ib, tv, noise)
            return ref, con, A_, sg

        menu = None
        if o.count_times is not None and N:
            # adaptive count time: per candidate, the menu time with the best one-step information rate from
            # the current position (for a batch the later points' moves are not known here: this is exact
            # for batch size 1 and a one-step approximation otherwise)
            menu = np.asarray(o.count_times, float)
            mt = np.asarray(ctx.instrument.move_time(ctx.position, c.hkl, c.E), float).reshape(N)
            mt = np.where(np.isfinite(mt), mt, 0.0)
            rates = np.empty((len(menu), N))
            for k, tk in enumerate(menu):
                r_k, c_k, _, _ = components(np.full(N, tk))
                rates[k] = np.maximum(r_k + o.contrast_weight * c_k, 0.0) ** o.gamma / (tk + mt)
            t = menu[np.argmax(rates, axis=0)]
        refine, contrast, As, sigs = components(t)
        info = refine + o.contrast_weight * contrast
        Ibar = sum(w * preds[n] for n, w in zip(live, wl))
        sbar = np.sqrt(sum(w * sigs[n] ** 2 for n, w in zip(live, wl)))
        diag = np.zeros(N)
        column = np.full(N, -1)
        diag_h = np.zeros(0)
        if o.forced_seeds and N:
            diag_h = (np.asarray(o.diagnostic_h, float) if o.diagnostic_h is not None
                      else high_symmetry_h(ctx.cut, c.H, tol=max(o.diagnostic_outside, 1e-6))
                      if ctx.cut.direction is not None else high_symmetry_candidates(c))
            if len(diag_h):
                bkg = sum(w * st.params(n).get("background", 0.0) for n, w in zip(live, wl))
                snr = (Ibar - bkg) / sbar
                top = float(info.max()) if np.isfinite(info).any() and info.max() > 0 else 1.0
                for k, h in enumerate(diag_h):
                    if len(ctx.data) and np.any(np.abs(np.asarray(ctx.data.H) - h) <= o.diagnostic_radius):
                        continue
                    if any(abs(p.H - h) <= o.diagnostic_radius for p in ctx.planned):
                        continue
                    dist = np.abs(c.H - h)
                    near = dist <= max(o.diagnostic_radius, float(dist.min()) + 1e-9)
                    if not near.any():
                        continue
                    col = np.flatnonzero(near)
                    column[col] = k
                    best = col[np.argmax(snr[col])]
                    diag[best] = o.diagnostic_boost * top
        info = info + diag
        bonus_of = diag.copy()
        cw = o.contrast_weight
        a_opt = o.criterion == "a_optimal"
        weights = {n: w for n, w in zip(live, wl)}

        def gain_fn(indices: Sequence[int]) -> float:
            idx = np.asarray(list(indices), int)
            if idx.size == 0:
                return 0.0
            g = 0.0
            for n, A in As.items():
                As_ = A[idx]
                M = np.eye(A.shape[1]) + As_.T @ As_
                if a_opt:
                    Lc = Lt.get(n, Ls[n])
                    tr = float(np.sum(Lc * Lc))
                    g += weights[n] * (1.0 - float(np.trace(Lc @ np.linalg.solve(M, Lc.T))) / tr if tr > 0 else 0.0)
                else:
                    g += weights[n] * 0.5 * np.linalg.slogdet(M)[1]
            g += cw * float(contrast[idx].sum())
            if diag.any():
                seen = {}
                for i in idx:
                    if bonus_of[i] > 0 and column[i] >= 0:
                        seen[column[i]] = max(seen.get(column[i], 0.0), bonus_of[i])
                g += sum(seen.values())
            return float(g)

        def marginal_gain(indices: Sequence[int]) -> np.ndarray:
            idx = np.asarray(list(indices), int)
            out = cw * contrast.copy()
            for n, A in As.items():
                p = A.shape[1]
                M = np.eye(p) + (A[idx].T @ A[idx] if idx.size else 0.0)
                if a_opt:
                    out += weights[n] * _a_gain(A, Lt.get(n, Ls[n]), M)
                    continue
                X = np.linalg.solve(M, A.T)
                out += weights[n] * 0.5 * np.log1p(np.einsum("ij,ji->i", A, X))
            if diag.any():
                covered = {int(column[i]) for i in idx if bonus_of[i] > 0}
                d = bonus_of.copy()
                for k in covered:
                    d[column == k] = 0.0
                out += d
            return out

        extra = {"info_refine": refine, "contrast": contrast, "diagnostic": diag, "predicted": Ibar,
                 "sigma": sbar, "live": list(live), "leader": leader, "diagnostic_h": diag_h,
                 "marginal_gain": marginal_gain, "count_time_menu": menu}
        return ScoredPool(candidates=c, info=info, count_time=t, gamma=o.gamma, bonus=None, gain_fn=gain_fn,
                          extra=extra)


def _a_gain(A: np.ndarray, L: np.ndarray, M: np.ndarray) -> np.ndarray:
    """A-optimal marginal gain of each row a_j of ``A`` (= g_jᵀL/σ_j) given the information M = I + A_SᵀA_S
    of a set S already chosen: the posterior covariance is Σ_S = L M⁻¹ Lᵀ, adding j removes
    |L M⁻¹ a_j|² / (1 + a_jᵀ M⁻¹ a_j) from its trace (Sherman-Morrison); returned as a fraction of tr(Σ).
    With ``L`` restricted to some rows (``a_params``), the same for the trace of those parameters' block."""
    tr = float(np.sum(L * L))
    if tr <= 0 or A.size == 0:
        return np.zeros(len(A))
    X = np.linalg.solve(M, A.T)                       # (p, N)
    num = np.sum((L @ X) ** 2, axis=0)
    den = 1.0 + np.einsum("ij,ji->i", A, X)
    return num / den / tr


def _sqrt_psd(S: np.ndarray) -> np.ndarray:
    """A matrix L with L Lᵀ = S for a symmetric positive semi-definite S."""
    if S.size == 0:
        return S
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(0.5 * (S + S.T))
        return V * np.sqrt(np.maximum(w, 0.0))


def make(**options) -> InfoRatePolicy:
    return InfoRatePolicy(**options)


@hookimpl
def tasai_refinement_policies():
    yield RefinementPolicySpec(name="info_rate", factory=make, options=InfoRateOptions,
                               summary="Laplace information rate + leader/competitor contrast + diagnostic seeds")
