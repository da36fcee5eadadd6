"""Map-aware planning: where should raw points go so that a model-free interpolation of them reproduces the
intensity map the fitted physics predicts?

Once the physics phase knows the Hamiltonian (decisive and precise), a facility scientist usually still wants a
*measured* map of the window - for the paper figure, or to see what the model does not contain.  The
``mapping`` phase of :mod:`tasai.run.controller` spends the remaining budget on it, using the fitted model only to
decide *where* to count; the map itself is the raw data.

The map is the inverse-distance (IDW) estimate of :mod:`tasai.planning.scoring` on an ``n x n`` reference grid over the
window (k nearest points under d² = ΔH² + ΔE²/e_scale, weights 1/d^power).  With the fitted map T on that
grid standing in for the truth, the expected map error is

    err = Σ_g E|Î_g - T_g| · T_g / Σ_g T_g²,

where Î_g = Σ_j w_gj y_j / Σ_j w_gj over the k nearest points.  Measured points enter with their observed
values (no variance left); planned and candidate points with the model's prediction and the predicted
measurement variance σ², so Î_g ~ N(μ_g, v_g) with v_g = Σ w_gj² σ_j² / (Σ w_gj)² and
E|N(m, v)| = s √(2/π) exp(-m²/2v) + m (1 - 2Φ(-m/s)), s = √v.  A candidate's *gain* is the decrease of err
when it joins the data: it replaces the k-th nearest point of every reference node it is closer to.

Everything is vectorised over candidates x reference nodes (in chunks, so memory stays bounded).
:func:`expected_model_map_error` is the same error formula for the fitted map itself (Laplace propagation of
the parameter covariance), the controller's signal that the model is precise enough to map with.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import erf

from tasai.planning.scoring import reference_grid

__all__ = ["IDWMapState", "expected_abs", "expected_model_map_error", "map_reference"]

_EXACT = 1e-12
_SQRT2PI = math.sqrt(2.0 / math.pi)


def expected_abs(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """E|X| for X ~ N(m, v), elementwise (v = 0 gives |m|)."""
    m = np.asarray(m, float)
    v = np.maximum(np.asarray(v, float), 0.0)
    s = np.sqrt(v)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(s > 0, m / np.where(s > 0, s, 1.0), 0.0)
        out = s * _SQRT2PI * np.exp(-0.5 * z * z) + m * erf(z / math.sqrt(2.0))
    return np.where(s > 0, out, np.abs(m))


def map_reference(cut, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The n x n reference nodes (H, E) over the cut's window, endpoints included (as the blind scorer)."""
    return reference_grid(cut.h_range, cut.e_range, n)


@dataclass
class IDWMapState:
    """The k nearest points of every reference node, with what the expected error needs.

    ``d2, w, y, var`` are (G, k) arrays sorted by increasing distance; empty slots (fewer than k points) have
    d2 = inf and weight 0, so a new point always fills them."""
    H_ref: np.ndarray
    E_ref: np.ndarray
    T: np.ndarray
    d2: np.ndarray
    w: np.ndarray
    y: np.ndarray
    var: np.ndarray
    k: int = 8
    power: float = 2.0
    e_scale: float = 100.0

    @classmethod
    def build(cls, H_ref, E_ref, T, H, E, y, var, *, k: int = 8, power: float = 2.0,
              e_scale: float = 100.0) -> "IDWMapState":
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        H_ref = np.asarray(H_ref, float).reshape(-1)
        E_ref = np.asarray(E_ref, float).reshape(-1)
        G = len(H_ref)
        st = cls(H_ref, E_ref, np.maximum(np.asarray(T, float).reshape(-1), 0.0),
                 np.full((G, k), np.inf), np.zeros((G, k)), np.zeros((G, k)), np.zeros((G, k)), k, power, e_scale)
        return st.extended(H, E, y, var)

    def _dist2(self, H, E) -> np.ndarray:
        return (self.H_ref[:, None] - H[None, :]) ** 2 + (self.E_ref[:, None] - E[None, :]) ** 2 / self.e_scale

    def _weight(self, d2):
        d2 = np.maximum(d2, _EXACT)
        return 1.0 / d2 if self.power == 2.0 else d2 ** (-self.power / 2.0)

    def extended(self, H, E, y, var) -> "IDWMapState":
        """A new state with these points added (each keeps only the k nearest of every node)."""
        H = np.asarray(H, float).reshape(-1)
        if len(H) == 0:
            return self
        E = np.asarray(E, float).reshape(-1)
        y = np.asarray(y, float).reshape(-1)
        var = np.broadcast_to(np.asarray(var, float), H.shape)
        d2n = self._dist2(H, E)
        G = len(self.H_ref)
        d2 = np.concatenate([self.d2, d2n], axis=1)
        yy = np.concatenate([self.y, np.broadcast_to(y, (G, len(H)))], axis=1)
        vv = np.concatenate([self.var, np.broadcast_to(var, (G, len(H)))], axis=1)
        idx = np.argsort(d2, axis=1, kind="stable")[:, : self.k]
        d2k = np.take_along_axis(d2, idx, axis=1)
        w = np.where(np.isfinite(d2k), self._weight(np.where(np.isfinite(d2k), d2k, 1.0)), 0.0)
        return IDWMapState(self.H_ref, self.E_ref, self.T, d2k, w, np.take_along_axis(yy, idx, axis=1),
                           np.take_along_axis(vv, idx, axis=1), self.k, self.power, self.e_scale)

    def node_error(self) -> np.ndarray:
        """E|Î_g - T_g| per reference node (Î = 0 where a node has no point)."""
        den = self.w.sum(axis=1)
        ok = den > 0
        safe = np.where(ok, den, 1.0)
        mu = np.where(ok, (self.w * self.y).sum(axis=1) / safe, 0.0)
        v = np.where(ok, (self.w ** 2 * self.var).sum(axis=1) / safe ** 2, 0.0)
        return expected_abs(mu - self.T, v)

    def error(self) -> float:
        """The expected map error Σ E|Î - T| T / Σ T²."""
        return float(np.sum(self.node_error() * self.T) / (np.sum(self.T ** 2) + 1e-12))

    def distances(self, H, E) -> np.ndarray:
        """(G, C) squared distances of the reference nodes to points (H, E), for :meth:`gains` ``d2=``."""
        return self._dist2(np.asarray(H, float).reshape(-1), np.asarray(E, float).reshape(-1))

    def gains(self, H, E, y, var, chunk: int = 1024, d2: np.ndarray | None = None,
              nodes: np.ndarray | None = None) -> np.ndarray:
        """Expected decrease of :meth:`error` when each candidate point (H, E) with predicted value y and
        variance var joins the data on its own (vectorised; ``chunk`` candidates at a time).  ``d2`` may be
        the candidates' :meth:`distances`, computed once and reused while the data grow.  With ``nodes``
        (reference-node indices) only those nodes' share of the decrease is summed: the gain is a sum over
        nodes, so a state that differs from another only at some nodes has the other's gains corrected there
        (:meth:`changed_nodes`)."""
        H = np.asarray(H, float).reshape(-1)
        E = np.asarray(E, float).reshape(-1)
        y = np.asarray(y, float).reshape(-1)
        var = np.broadcast_to(np.asarray(var, float), H.shape)
        norm = np.sum(self.T ** 2) + 1e-12
        rows = slice(None) if nodes is None else np.asarray(nodes, int)
        T = self.T[rows]
        w_, y_, v_ = self.w[rows], self.y[rows], self.var[rows]
        base = self.node_error()[rows]
        dk = self.d2[rows, -1]
        wk, yk, vk = w_[:, -1], y_[:, -1], v_[:, -1]
        num = (w_ * y_).sum(axis=1)
        den = w_.sum(axis=1)
        vnum = (w_ ** 2 * v_).sum(axis=1)
        # the node's sums without its k-th point: what a closer candidate joins
        num0, den0, vnum0 = num - wk * yk, den - wk, vnum - wk ** 2 * vk
        out = np.zeros(len(H))
        if len(T) == 0:
            return out
        Hn, En = self.H_ref[rows], self.E_ref[rows]
        for a in range(0, len(H), chunk):
            sl = slice(a, min(a + chunk, len(H)))
            if d2 is None:
                dd = (Hn[:, None] - H[None, sl]) ** 2 + (En[:, None] - E[None, sl]) ** 2 / self.e_scale
            else:
                dd = d2[rows, sl]                                    # (G', c)
            gi, ci = np.nonzero(dd < dk[:, None])                # only nodes a candidate would join
            if gi.size == 0:
                continue
            cj = ci + a
            wc = self._weight(dd[gi, ci])
            den1 = den0[gi] + wc
            mu1 = (num0[gi] + wc * y[cj]) / den1
            v1 = (vnum0[gi] + wc ** 2 * var[cj]) / den1 ** 2
            delta = base[gi] - expected_abs(mu1 - T[gi], v1)
            out[sl] = np.bincount(ci, weights=T[gi] * delta, minlength=sl.stop - sl.start) / norm
        return out

    def changed_nodes(self, other: "IDWMapState") -> np.ndarray:
        """Indices of the reference nodes whose k nearest points differ between this state and ``other``
        (the same reference grid)."""
        diff = (np.any(self.d2 != other.d2, axis=1) | np.any(self.y != other.y, axis=1)
                | np.any(self.var != other.var, axis=1))
        return np.flatnonzero(diff)


def expected_model_map_error(state, name: str, cut, instrument, n: int = 30,
                             sigma_e_fn=None) -> float:
    """Expected error of the fitted map of model ``name`` itself: √(2/π) Σ δ_g T_g / Σ T_g², with δ_g² =
    g_gᵀ Σ g_g (g = dI/dθ at the fit on the reference nodes, Σ = the fit's planning covariance).  Returns inf
    when the covariance is not finite."""
    H, E = map_reference(cut, n)
    hkl = cut.hkl(H)
    sig = reference_sigma_e(instrument, hkl, E) if sigma_e_fn is None else sigma_e_fn(hkl, E)
    T = np.maximum(np.asarray(state.predict(name, hkl, E, sig), float).reshape(-1), 0.0)
    fit = state.fits[name]
    if not fit.free:
        return 0.0
    C = fit.planning_cov()
    if C.size == 0 or not np.all(np.isfinite(C)):
        return math.inf
    Gm = np.asarray(state.gradient(name, hkl, E, sig), float)
    d2 = np.einsum("ij,jk,ik->i", Gm, C, Gm)
    delta = np.sqrt(np.maximum(d2, 0.0))
    return float(_SQRT2PI * np.sum(delta * T) / (np.sum(T ** 2) + 1e-12))


def reference_sigma_e(instrument, hkl, E) -> np.ndarray:
    """Projected energy resolution at the reference nodes; nodes the instrument cannot reach (no resolution
    defined there) take the median of the reachable ones."""
    sig = np.array(instrument.sigma_e(hkl, E), float).reshape(-1)
    bad = ~np.isfinite(sig)
    if bad.any():
        sig[bad] = float(np.median(sig[~bad])) if (~bad).any() else 0.0
    return sig
