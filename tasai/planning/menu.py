"""The candidate menu: a small, bounded list of vetted probes the numerical planner hands to auditors.

An auditor (deterministic rule or LLM committee) may only pick ids from this menu, so every probe on it
has already passed the planner's checks: it is one of the reachable candidates of the cut, the instrument
model re-checks its reachability, it is not too close to a measured point, and its move cost is known.

For each probe the menu states the **falsification value** of the current leader against each competitor
(Supplementary S4.1)::

    G_c = (I_c - I_leader)^2 / (2 (sigma^2 + v_leader + v_c)),      z_c = sqrt(2 G_c)

with ``sigma`` the measurement uncertainty predicted *under the leader* (the hypothesis the probe tries to
falsify): ``tasai.physics.noise.predict_sigma(I_leader, count_time, noise_cfg)``, and v_m = g_m^T Sigma_m g_m the
predictive variance of model m's intensity from its fit covariance (``predictive_variance = true``, the
default).  The variance terms keep a probe from looking decisive where two fits differ only because their
parameters are still uncertain (far from the data): there a measurement would refine the parameters, not
separate the models.  With ``predictive_variance = false`` (or models without free parameters) this is the
Supplementary S4.1 value dI^2/(2 sigma^2).  The row score is
``max_c G_c / (1 + move_weight * move_time)`` (``move_weight`` = 0 by default: score = G, as in the
reference ablations).

**Refit-aware rows** (``refit_rows`` = 32 by default): the linear value above assumes the leader's prediction
moves only along its Laplace uncertainty, which a nonlinear model can beat - e.g. a Lorentzian peak measured
at its centre leaves an amplitude-position trade the Gauss-Newton curvature does not see, so the leader
bends to meet a probe that "should" refute it.  The ``refit_rows`` best probes by the linear score (spread by
the diversity rule) are therefore re-scored by refitting: G_c = Δχ²_leader / 2, the rise of the leader's best
objective when the probe returns the competitor's prediction I_c with uncertainty sqrt(σ(I_c)² + v_c)
(:meth:`tasai.inference.InferenceEngine.added_point_chi2`, a warm local fit per row and competitor), and the
menu is chosen from those rows.  A leader without free parameters keeps the linear value (it cannot adapt).

Rows are chosen greedily by score with a diversity rule (no two rows within ``diversity_h`` in H *and*
``diversity_e`` in E), and get ids D00, D01, ... in that order.  Each row is labelled with the first
configured family whose (H, E) box holds it (``other`` if none); a row is a **falsification probe** when
its family has ``falsification = true`` and ``max_c z_c >= falsify_z``.  With no families configured the
whole window is one falsification family named ``window`` (then a falsification probe is simply a row
predicted to refute the leader at ``falsify_z`` sigma).

:func:`contrast` evaluates the same G at arbitrary points (the bare Log-GP uses it to label its picks for the
router's falsification coverage).

Competitors: ``"runner_up"`` (the top-two menu of ``max_disagreement``) or ``"all"`` (every live model
with posterior >= ``min_posterior``, the menu of ``max_disagreement_all`` and of the trap's LLM).
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from tasai.config import FamilyConfig, MenuConfig, NoiseConfig
from tasai.messages import CandidateMenu, MenuItem
from tasai.physics.noise import predict_sigma

DEFAULT_FAMILIES = (FamilyConfig(name="window", falsification=True),)


def _predict_sigma(I: np.ndarray, count_time: float, noise_cfg: NoiseConfig | None) -> np.ndarray:
    return np.asarray(predict_sigma(I, count_time, noise_cfg if noise_cfg is not None else NoiseConfig()), float)


def predictive_variance(state, name: str, hkl, E, sigma_e) -> np.ndarray:
    """g^T Sigma g: the variance of model ``name``'s predicted intensity from its fit covariance (zeros for
    a model without free parameters or without a covariance)."""
    fits = getattr(state, "fits", None)
    fit = fits.get(name) if isinstance(fits, dict) else None
    cov = None if fit is None else (getattr(fit, "cov_plan", None) if getattr(fit, "cov_plan", None) is not None
                                    else getattr(fit, "cov", None))
    if cov is None or not getattr(fit, "free", None) or not hasattr(state, "gradient"):
        return np.zeros(len(E))
    g = np.asarray(state.gradient(name, hkl, E, sigma_e), float)
    cov = np.asarray(cov, float)
    if g.ndim != 2 or g.shape[1] != cov.shape[0] or not np.all(np.isfinite(cov)):
        return np.zeros(len(E))
    v = np.einsum("ij,jk,ik->i", g, cov, g)
    return np.where(np.isfinite(v), np.maximum(v, 0.0), 0.0)


def contrast_g(pred: np.ndarray, sigma: np.ndarray, var: np.ndarray) -> np.ndarray:
    """G_c = (I_c - I_leader)^2 / (2 (sigma^2 + v_leader + v_c)) for rows 1.. of ``pred`` (row 0 = leader)."""
    return (pred[1:] - pred[0][None, :]) ** 2 / (2.0 * (sigma[None, :] ** 2 + var[0][None, :] + var[1:]))


def contrast(state, names: Sequence[str], hkl, E, sigma_e, noise_cfg: NoiseConfig | None, count_time: float,
             use_predictive_variance: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(G, predictions, sigma) of the leader ``names[0]`` against each of ``names[1:]`` at the points: G is
    (len(names) - 1, N), with the menu's formula (module docstring) and sigma under the leader."""
    hkl = np.asarray(hkl, float)
    E = np.asarray(E, float)
    pred = np.vstack([np.asarray(state.predict(n, hkl, E, sigma_e), float).reshape(-1) for n in names])
    sigma = np.maximum(_predict_sigma(np.maximum(pred[0], 0.0), count_time, noise_cfg), 1e-12)
    var = np.zeros_like(pred)
    if use_predictive_variance:
        var = np.vstack([predictive_variance(state, n, hkl, E, sigma_e) for n in names])
    return contrast_g(pred, sigma, var), pred, sigma


def competitor_names(state, mode: str, min_posterior: float = 1e-4) -> list[str]:
    """Competitors of the leader: ``[runner_up]`` or every other model with posterior >= min_posterior."""
    if mode not in ("runner_up", "all"):
        raise ValueError(f"competitors must be 'runner_up' or 'all', got {mode!r}")
    leader = state.leader
    if mode == "runner_up":
        return [state.runner_up] if state.runner_up is not None and state.runner_up != leader else []
    post = state.posterior
    names = [n for n in sorted(post, key=lambda n: (-post[n], n)) if n != leader and post[n] >= min_posterior]
    return names


def menu_competitors(cfg: MenuConfig, auditor: Any = None) -> str:
    """Which competitors a run's menu uses: the config's choice, or (``auto``) the auditor's preference
    (attribute ``menu_competitors``), else ``runner_up``."""
    if cfg.competitors != "auto":
        return cfg.competitors
    return getattr(auditor, "menu_competitors", None) or "runner_up"


def family_of(H: np.ndarray, E: np.ndarray, families: Sequence[FamilyConfig]) -> tuple[np.ndarray, np.ndarray]:
    """Per point: index of the first family holding it (-1 = none) and whether that family falsifies."""
    H = np.asarray(H, float)
    E = np.asarray(E, float)
    idx = np.full(len(E), -1)
    for j in range(len(families) - 1, -1, -1):  # reversed so the first matching family wins
        f = families[j]
        inside = (H >= f.h_min) & (H <= f.h_max) & (E >= f.e_min) & (E <= f.e_max)
        idx = np.where(inside, j, idx)
    fals = np.array([families[j].falsification if j >= 0 else False for j in idx], bool)
    return idx, fals


def near_measured(H: np.ndarray, E: np.ndarray, dH: np.ndarray, dE: np.ndarray, tol_h: float, tol_e: float) -> np.ndarray:
    """True where a point lies within (tol_h, tol_e) of any of the points (dH, dE) (both strict)."""
    if len(dE) == 0 or len(E) == 0:
        return np.zeros(len(E), bool)
    out = np.zeros(len(E), bool)
    step = max(1, 2_000_000 // max(len(dE), 1))
    for a in range(0, len(E), step):  # chunked to bound memory; each chunk is one vectorised test
        close = (np.abs(H[a:a + step, None] - dH[None, :]) < tol_h) & (np.abs(E[a:a + step, None] - dE[None, :]) < tol_e)
        out[a:a + step] = close.any(axis=1)
    return out


def build_menu(state, candidates, data, position, instrument, cfg: MenuConfig, noise_cfg: NoiseConfig | None,
               count_time: float, batch: int, run_id: str, competitors: str = "runner_up",
               planned: Sequence[tuple[float, float]] = (), refit=None) -> CandidateMenu:
    """Build the menu for the batch about to be planned (see the module docstring).

    ``state`` is the inference state (``.posterior``, ``.leader``, ``.runner_up``,
    ``.predict(name, hkl, E, sigma_e)``), ``candidates`` the reachable :class:`tasai.physics.window.Candidates`,
    ``data`` the :class:`tasai.planning.policy.Dataset` so far, ``position`` the instrument's current
    :class:`tasai.instrument.Position`, ``instrument`` the :class:`tasai.instrument.InstrumentModel`.
    ``planned`` (H, E) points already chosen this batch are excluded like measured ones.  ``refit(name, hkl, E,
    y, sigma, sigma_e)`` (the inference engine's :meth:`~tasai.inference.InferenceEngine.added_point_chi2` on
    the data so far) enables ``cfg.refit_rows``."""
    leader = state.leader
    comps = competitor_names(state, competitors, cfg.min_posterior)
    menu_id = f"{run_id}-b{batch:03d}"
    empty = CandidateMenu(id=menu_id, batch=batch, leader=leader, competitors=comps, items=[])
    if not comps or len(candidates) == 0:
        return empty
    H, E, hkl, sig_e = candidates.H, candidates.E, candidates.hkl, candidates.sigma_e
    keep = np.asarray(instrument.reachable(hkl, E).ok, bool)
    dH = np.concatenate([np.asarray(data.H, float), np.asarray([p[0] for p in planned], float)])
    dE = np.concatenate([np.asarray(data.E, float), np.asarray([p[1] for p in planned], float)])
    keep &= ~near_measured(H, E, dH, dE, cfg.exclusion_h, cfg.exclusion_e)
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        return empty
    H, E, hkl, sig_e = H[idx], E[idx], hkl[idx], sig_e[idx]
    names = [leader] + comps
    pred = np.vstack([np.asarray(state.predict(n, hkl, E, sig_e), float).reshape(-1) for n in names])
    ok = np.all(np.isfinite(pred), axis=0)
    if cfg.min_predicted > 0:
        ok &= pred.max(axis=0) >= cfg.min_predicted
    sigma = np.maximum(_predict_sigma(np.maximum(pred[0], 0.0), count_time, noise_cfg), 1e-12)
    ok &= np.isfinite(sigma)
    if not ok.any():
        return empty
    H, E, hkl, sig_e, sigma, pred = H[ok], E[ok], hkl[ok], sig_e[ok], sigma[ok], pred[:, ok]
    var = np.zeros_like(pred)
    if cfg.predictive_variance:
        var = np.vstack([predictive_variance(state, n, hkl, E, sig_e) for n in names])
    G = contrast_g(pred, sigma, var)  # (C, N)
    gmax = G.max(axis=0)
    move = np.asarray(instrument.move_time(position, hkl, E), float)
    score = gmax / (1.0 + cfg.move_weight * move)

    div_h = cfg.exclusion_h if cfg.diversity_h is None else cfg.diversity_h
    div_e = cfg.exclusion_e if cfg.diversity_e is None else cfg.diversity_e

    def diverse(score: np.ndarray, n: int, allowed: np.ndarray) -> np.ndarray:
        avail = allowed.copy()
        order: list[int] = []
        s = stable_scores(score)
        for _ in range(n):
            if not avail.any():
                break
            j = int(np.argmax(np.where(avail, s, -np.inf)))  # ties -> lowest index: deterministic
            order.append(j)
            avail &= ~((np.abs(H - H[j]) < div_h) & (np.abs(E - E[j]) < div_e))
            avail[j] = False
        return np.asarray(order, int)

    allowed = np.ones(len(E), bool)
    if cfg.refit_rows > 0 and refit is not None:
        pool = diverse(score, max(cfg.refit_rows, cfg.n_items), allowed)
        rescored = False
        for ci, c in enumerate(comps):
            y = pred[ci + 1, pool]
            s_new = np.sqrt(np.maximum(_predict_sigma(np.maximum(y, 0.0), count_time, noise_cfg), 1e-12) ** 2
                            + var[ci + 1, pool])
            d = refit(leader, hkl[pool], E[pool], y, s_new, sig_e[pool])
            if d is None:          # the leader has nothing to refit: keep the linear value
                break
            G[ci, pool] = 0.5 * np.asarray(d, float)
            rescored = True
        if rescored:
            gmax = G.max(axis=0)
            score = gmax / (1.0 + cfg.move_weight * move)
            allowed = np.zeros(len(E), bool)
            allowed[pool] = True
    sel = diverse(score, cfg.n_items, allowed)
    families = list(cfg.families) or list(DEFAULT_FAMILIES)
    fam_idx, fam_fals = family_of(H[sel], E[sel], families)
    zmax = np.sqrt(2.0 * gmax[sel])
    items = []
    for r, j in enumerate(sel):
        fam = families[fam_idx[r]].name if fam_idx[r] >= 0 else "other"
        items.append(MenuItem(
            id=f"D{r:02d}", h=float(hkl[j, 0]), k=float(hkl[j, 1]), l=float(hkl[j, 2]), E=float(E[j]),
            family=fam, move_time=float(max(move[j], 0.0)),
            G={c: float(G[ci, j]) for ci, c in enumerate(comps)}, score=float(score[j]),
            predicted={n: float(pred[ni, j]) for ni, n in enumerate(names)}, sigma=float(sigma[j]),
            is_falsification_probe=bool(fam_fals[r] and zmax[r] >= cfg.falsify_z)))
    return CandidateMenu(id=menu_id, batch=batch, leader=leader, competitors=comps, items=items)


def stable_scores(score: np.ndarray, rel: float = 1e-9, floor: float = 1e-9) -> np.ndarray:
    """Scores on a grid no numerical noise can flip: steps of ``rel`` x the best score (at least ``floor``,
    a falsification value of 1e-9 nats carries no information).  Last-bit differences between runs (e.g.
    summation order) would otherwise reorder near-ties and a replayed (resumed) run would diverge from its
    log; exact ties then go to the lowest candidate index.  Non-finite scores rank last."""
    x = np.asarray(score, float)
    fin = np.isfinite(x)
    if not fin.any():
        return np.full(x.shape, -np.inf)
    step = max(float(np.max(x[fin])) * rel, floor)
    return np.where(fin, np.floor(np.where(fin, x, 0.0) / step), -np.inf)


def menu_point(menu: CandidateMenu, item_id: str, cut) -> tuple[float, float, tuple[float, float, float]]:
    """(H, E, hkl) of a menu row, H projected on the cut; KeyError naming the menu if the id is absent."""
    for it in menu.items:
        if it.id == item_id:
            hkl = (it.h, it.k, it.l)
            return float(cut.H_of(np.asarray([hkl]))[0]), it.E, hkl
    raise KeyError(f"{item_id!r} is not on menu {menu.id} (ids: {[it.id for it in menu.items]})")
