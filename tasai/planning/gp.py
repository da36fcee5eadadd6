"""Gaussian-process regression in log-intensity space (the Log-GP surrogate of paper section 3.1).

Model
-----
Observations (H, E, I, sigma_I) are mapped to

    z = ln(max(I, 0) + eps),       sigma_z = sigma_I / (max(I, 0) + eps)   (delta method)

and regressed with a zero-mean GP on z - m, where m is a constant mean (the mean of z at the last
hyperparameter fit).  Inputs are normalised to the unit box of the window, x = ((H - h0)/(h1 - h0),
(E - e0)/(e1 - e0)).  The covariance is

    K = s2 * Matern52(r) + diag(sigma_z_i**2 + tau2 + jitter),   r**2 = sum_d ((x_d - x'_d) / l_d)**2

so every point keeps *its own* noise variance (the reference implementation dropped it); ``tau2`` is a
small learned excess ("model") noise shared by all points.  ``theta = ln(s2, l_H, l_E, tau2)`` is found
by maximising the marginal likelihood with L-BFGS-B (analytic gradient, bounded, two deterministic
starts; no random restarts, so a fit is a pure function of the data).  Above ``fit_max`` (200) points the
likelihood is evaluated on an evenly strided subsample of the points being fitted (the hyperparameters are
global; the GP itself always conditions on every point), which bounds a refit to about 0.1-0.3 s.

Refit schedule and incremental updates
--------------------------------------
Hyperparameters are refitted only at the data counts of :func:`refit_points` (every time N grows by
``growth`` or by ``every`` points, whichever comes first; default 1.25x / 25 points).  Between refits
new points are appended to the Cholesky factor one row at a time (O(N^2) each), and an optional
:class:`CandidateCache` keeps ``V = L^-1 k(X, X*)`` for a fixed candidate set, so that each appended
point updates the predictive mean and variance over all M candidates in O(N M) without any
triangular solve against the whole set.  Because refits depend only on ``data[:r]`` and rows are always
appended one at a time, rebuilding the model from the same data reproduces the same numbers bit for
bit (what resume needs).

Numerics: Cholesky with relative jitter (raised tenfold on failure), ``cho_solve``/``solve_triangular``
everywhere; the only full inverse is the ``K^-1`` in the hyperparameter *gradient* trace, obtained from
the Cholesky factor by LAPACK ``potri`` (one triangle, in place in buffers reused by every evaluation of a
fit).  Prediction over many candidates is chunked.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import cho_solve, cholesky, solve_triangular
from scipy.linalg.blas import dsyr as _syr
from scipy.linalg.lapack import dpotrf as _potrf, dpotri as _potri, dpotrs as _potrs
from scipy.optimize import minimize

SQRT5 = math.sqrt(5.0)
LOG2PI = math.log(2.0 * math.pi)

#: bounds of theta = ln(s2, l_H, l_E, tau2), in natural units (lengths in normalised window units)
DEFAULT_BOUNDS = ((1e-3, 1e2), (5e-3, 5.0), (5e-3, 5.0), (1e-6, 1.0))


def matern52(r: np.ndarray) -> np.ndarray:
    """Unit-variance Matern-5/2 correlation of scaled distance r >= 0."""
    a = SQRT5 * r
    return (1.0 + a + a * a / 3.0) * np.exp(-a)


def refit_points(n: int, growth: float = 1.25, every: int = 25, first: int = 5) -> list[int]:
    """The data counts at which hyperparameters are refitted, up to n: first, then
    r_{k+1} = min(max(r_k + 1, ceil(growth * r_k)), r_k + every)."""
    out = []
    r = first
    while r <= n:
        out.append(r)
        r = min(max(r + 1, math.ceil(growth * r)), r + every)
    return out


def last_refit(n: int, growth: float = 1.25, every: int = 25, first: int = 5) -> int:
    """The largest scheduled refit count <= n (0 if n < first)."""
    pts = refit_points(n, growth, every, first)
    return pts[-1] if pts else 0


def lognormal_variance(mu: np.ndarray, var: np.ndarray) -> np.ndarray:
    """Var(I) = (e^{s^2} - 1) e^{2 mu + s^2} of I + eps ~ LogNormal(mu, s^2), overflow-safe."""
    var = np.maximum(var, 0.0)
    return np.expm1(var) * np.exp(np.minimum(2.0 * mu + var, 700.0))


@dataclass
class Hyper:
    s2: float
    l: np.ndarray          # (2,) length scales, normalised units
    tau2: float
    mean: float
    eps: float

    def as_dict(self) -> dict:
        return {"s2": self.s2, "l": [float(v) for v in self.l], "tau2": self.tau2, "mean": self.mean, "eps": self.eps}

    @classmethod
    def from_dict(cls, d: dict) -> "Hyper":
        return cls(float(d["s2"]), np.asarray(d["l"], float), float(d["tau2"]), float(d["mean"]), float(d["eps"]))


class _Work:
    """Buffers of one hyperparameter fit (N x N each), reused by every likelihood evaluation: fresh N^2
    allocations page-fault and cost as much as the arithmetic on them."""

    def __init__(self, n: int):
        tri = np.tri(n, n, -1).T * 2.0               # 2 above the diagonal, 1 on it, 0 below
        tri[np.diag_indices(n)] = 1.0
        self.tri = tri
        self.a, self.ex, self.R, self.K = (np.empty((n, n)) for _ in range(4))


def _nll_and_grad(theta, D2h, D2e, y, sz2, jitter, work=None):
    """Negative log marginal likelihood and its gradient in theta = ln(s2, l_H, l_E, tau2).

    One Cholesky factorisation and the inverse from it (LAPACK potrf + potri, N^3 flops together) per
    evaluation, in place in ``work`` (:class:`_Work`, made once per fit by the caller).  The gradient
    1/2 tr(W dK/dtheta), W = K^-1 - alpha alpha^T, needs one triangle of the symmetric W: weighted by
    ``work.tri`` each trace is one dot product over N^2 numbers."""
    s2, lh, le, tau2 = np.exp(theta)
    n = len(y)
    w = work if work is not None and work.K.shape[0] == n else _Work(n)
    a, ex, R, K = w.a, w.ex, w.R, w.K
    np.multiply(D2h, 1.0 / (lh * lh), out=a)
    np.multiply(D2e, 1.0 / (le * le), out=ex)
    a += ex
    np.sqrt(a, out=a)
    a *= SQRT5                                      # a = sqrt(5) r
    np.negative(a, out=ex)
    np.exp(ex, out=ex)
    np.multiply(a, a, out=R)
    R *= 1.0 / 3.0
    R += a
    R += 1.0
    R *= ex                                         # R: the unit Matern-5/2 correlation
    np.multiply(R, s2, out=K)
    K.flat[::n + 1] += sz2 + tau2 + jitter * s2
    # K is symmetric, so K.T (Fortran order, no copy) is the same matrix in LAPACK's layout; all in place
    L, info = _potrf(K.T, lower=1, clean=0, overwrite_a=1)
    if info != 0:
        return 1e25, np.zeros(4)
    alpha, _ = _potrs(L, y, lower=1)
    nll = 0.5 * float(y @ alpha) + float(np.log(np.diagonal(L)).sum()) + 0.5 * n * LOG2PI
    if not np.isfinite(nll):
        return 1e25, np.zeros(4)
    Wf, info = _potri(L, lower=1, overwrite_c=1)    # the lower triangle of K^-1; the rest is stale
    if info != 0:
        return 1e25, np.zeros(4)
    Wf = _syr(-1.0, alpha, a=Wf, lower=1, overwrite_a=1)   # W = K^-1 - alpha alpha^T, same triangle
    W = Wf.T                                        # C order: the valid triangle is the upper one
    W *= w.tri                                      # sum(W * X) = sum(W_upper * X) for symmetric X
    trW = float(np.trace(W))
    g = np.empty(4)
    g[0] = 0.5 * s2 * (float(np.vdot(W, R)) + jitter * trW)
    a += 1.0
    ex *= a
    ex *= s2 * (5.0 / 3.0)                          # dK/d ln l_d = s2 5/3 (1 + a) e^-a q_d
    W *= ex
    g[1] = 0.5 / (lh * lh) * float(np.vdot(W, D2h))
    g[2] = 0.5 / (le * le) * float(np.vdot(W, D2e))
    g[3] = 0.5 * tau2 * trW
    return nll, g


class LogGP:
    """Log-intensity GP on a fixed (H, E) window.

    ``eps``: offset of the log transform; ``None`` chooses it at each refit as
    max(10th percentile of max(I, 0), 1e-3 * max I, 1e-9) of the fitted points (tracks the background).
    ``fit_hyper=False`` keeps the initial hyperparameters (``init``) and never optimises.
    """

    def __init__(self, h_range, e_range, eps: float | None = None, *, growth: float = 1.25, every: int = 25,
                 min_fit: int = 5, bounds=DEFAULT_BOUNDS, jitter: float = 1e-8, chunk: int = 2048,
                 fit_hyper: bool = True, init=(1.0, 0.2, 0.2, 1e-3), maxiter: int = 100, fit_max: int = 200):
        self.h0, self.h1 = float(h_range[0]), float(h_range[1])
        self.e0, self.e1 = float(e_range[0]), float(e_range[1])
        if eps is not None and not eps > 0:
            raise ValueError(f"eps must be > 0, got {eps!r}")
        self.eps_opt = eps
        self.growth, self.every, self.min_fit = float(growth), int(every), int(min_fit)
        self.log_bounds = np.log(np.asarray(bounds, float))
        self.jitter = float(jitter)
        self.chunk = int(chunk)
        self.fit_hyper = bool(fit_hyper)
        self.init = np.asarray(init, float)
        self.maxiter = int(maxiter)
        self.fit_max = int(fit_max)
        self.caches: list[CandidateCache] = []
        self.reset()

    # ------------------------------------------------------------------------------------------ state
    def reset(self) -> None:
        self.hyper: Hyper | None = None
        self.n_fit = 0
        self.n_refits = 0
        self.H = np.zeros(0)
        self.E = np.zeros(0)
        self.Iraw = np.zeros(0)
        self.Sraw = np.zeros(0)
        self.X = np.zeros((0, 2))
        self.y = np.zeros(0)          # z - mean
        self.nz = np.zeros(0)         # diagonal noise: sigma_z^2 + tau2 + jitter*s2
        self._L = np.zeros((0, 0))
        self.w = np.zeros(0)          # L^-1 y
        for c in self.caches:
            c.valid = False

    def __len__(self) -> int:
        return len(self.y)

    @property
    def L(self) -> np.ndarray:
        n = len(self.y)
        return self._L[:n, :n]

    def normalise(self, H, E) -> np.ndarray:
        H = np.asarray(H, float).reshape(-1)
        E = np.asarray(E, float).reshape(-1)
        dh = (self.h1 - self.h0) or 1.0
        de = (self.e1 - self.e0) or 1.0
        return np.column_stack([(H - self.h0) / dh, (E - self.e0) / de])

    def transform(self, I, sigma, eps: float | None = None):
        """z = ln(max(I,0) + eps) and sigma_z^2 = (sigma / (max(I,0) + eps))^2."""
        eps = self.hyper.eps if eps is None else eps
        Ip = np.maximum(np.asarray(I, float), 0.0) + eps
        return np.log(Ip), (np.asarray(sigma, float) / Ip) ** 2

    def kernel(self, A: np.ndarray, B: np.ndarray, hyper: Hyper | None = None) -> np.ndarray:
        h = hyper or self.hyper
        a = A / h.l
        b = B / h.l
        d2 = (a[:, None, 0] - b[None, :, 0]) ** 2 + (a[:, None, 1] - b[None, :, 1]) ** 2
        return h.s2 * matern52(np.sqrt(d2))

    # ------------------------------------------------------------------------------------------ data
    def update(self, H, E, I, sigma) -> None:
        """Bring the model in line with *all* data so far (oldest first).

        When the data extend what the model has seen, new points are appended one row at a time, with a
        hyperparameter refit whenever a scheduled count (:func:`refit_points`) is passed; otherwise (other
        data) the model is rebuilt.  The result depends only on the data, never on the call history."""
        H = np.asarray(H, float).reshape(-1)
        E = np.asarray(E, float).reshape(-1)
        I = np.asarray(I, float).reshape(-1)
        S = np.asarray(sigma, float).reshape(-1)
        if not (len(H) == len(E) == len(I) == len(S)):
            raise ValueError(f"H, E, I, sigma differ in length: {len(H)}, {len(E)}, {len(I)}, {len(S)}")
        if np.any(~np.isfinite(S)) or np.any(S <= 0) or np.any(~np.isfinite(I)):
            bad = int(np.flatnonzero(~np.isfinite(S) | (S <= 0) | ~np.isfinite(I))[0])
            raise ValueError(f"measurement {bad}: intensity {I[bad]!r} and sigma {S[bad]!r} must be finite, sigma > 0")
        n_old = len(self.H)
        if len(H) < n_old or not (np.array_equal(H[:n_old], self.H) and np.array_equal(E[:n_old], self.E)
                                  and np.array_equal(I[:n_old], self.Iraw) and np.array_equal(S[:n_old], self.Sraw)):
            self.reset()
        n = len(H)
        r = last_refit(n, self.growth, self.every, self.min_fit) if self.fit_hyper else 0
        if self.hyper is None or r > self.n_fit:
            self._fit(H[:r], E[:r], I[:r], S[:r])
            self._build(H[:r], E[:r], I[:r], S[:r])
        self.H, self.E, self.Iraw, self.Sraw = H.copy(), E.copy(), I.copy(), S.copy()
        for i in range(len(self.y), n):
            self._append(H[i], E[i], I[i], S[i])

    def _fit(self, H, E, I, S) -> None:
        """Hyperparameters from these points (maximum marginal likelihood; defaults when too few)."""
        eps = self.eps_opt if self.eps_opt is not None else (
            float(max(np.percentile(np.maximum(I, 0), 10), 1e-3 * float(np.max(I)), 1e-9)) if len(I) else 1e-2)
        s2, lh, le, tau2 = self.init
        if len(I) == 0:
            self.hyper = Hyper(float(s2), np.array([lh, le]), float(tau2), float(np.log(eps)), eps)
            self.n_fit = 0
            return
        z, sz2 = self.transform(I, S, eps)
        mean = float(np.mean(z))
        y = z - mean
        theta = np.log(self.init.copy())
        if self.fit_hyper and len(I) >= self.min_fit:
            X = self.normalise(H, E)
            if len(y) > self.fit_max:
                # hyperparameters are global: fit them on an evenly strided, deterministic subsample
                sel = np.unique(np.linspace(0, len(y) - 1, self.fit_max).round().astype(int))
                X, y, sz2 = X[sel], y[sel], sz2[sel]
            D2h = (X[:, None, 0] - X[None, :, 0]) ** 2
            D2e = (X[:, None, 1] - X[None, :, 1]) ** 2
            lo, hi = self.log_bounds[:, 0], self.log_bounds[:, 1]
            v = float(np.clip(np.var(y) if len(y) > 1 else 1.0, math.exp(lo[0]), math.exp(hi[0])))
            starts = [np.log([v, 0.2, 0.2, 1e-3]), np.log([v, 0.05, 0.1, 1e-3])]
            best = None
            work = _Work(len(y))            # N x N buffers shared by every evaluation of this fit
            for t0 in starts:
                t0 = np.clip(t0, lo, hi)
                res = minimize(_nll_and_grad, t0, args=(D2h, D2e, y, sz2, self.jitter, work), jac=True,
                               method="L-BFGS-B", bounds=list(zip(lo, hi)), options={"maxiter": self.maxiter})
                if best is None or res.fun < best.fun:
                    best = res
            theta = np.clip(best.x, lo, hi)
            self.n_refits += 1
        s2, lh, le, tau2 = np.exp(theta)
        self.hyper = Hyper(float(s2), np.array([lh, le]), float(tau2), mean, float(eps))
        self.n_fit = len(I)

    def _build(self, H, E, I, S) -> None:
        """Dense factorisation of the first n_fit points under the current hyperparameters."""
        h = self.hyper
        n = len(H)
        cap = max(64, int(1.5 * n) + 8)
        self._L = np.zeros((cap, cap))
        self.X = self.normalise(H, E)
        if n:
            z, sz2 = self.transform(I, S)
            self.y = z - h.mean
            self.nz = sz2 + h.tau2 + self.jitter * h.s2
            K = self.kernel(self.X, self.X)
            K[np.diag_indices(n)] += self.nz
            self._L[:n, :n] = _robust_cholesky(K)
            self.w = solve_triangular(self._L[:n, :n], self.y, lower=True, check_finite=False)
        else:
            self.y = np.zeros(0)
            self.nz = np.zeros(0)
            self.w = np.zeros(0)
        for c in self.caches:
            c._rebuild(self)

    def _append(self, H, E, I, S) -> None:
        """Add one point: a new Cholesky row (O(N^2)) and an O(N M) update of every attached cache."""
        h = self.hyper
        n = len(self.y)
        if n + 1 > self._L.shape[0]:
            cap = int(1.5 * (n + 1)) + 8
            L2 = np.zeros((cap, cap))
            L2[:n, :n] = self._L[:n, :n]
            self._L = L2
        x = self.normalise([H], [E])
        z, sz2 = self.transform([I], [S])
        nz = float(sz2[0]) + h.tau2 + self.jitter * h.s2
        kx = self.kernel(self.X, x)[:, 0] if n else np.zeros(0)
        b = solve_triangular(self._L[:n, :n], kx, lower=True, check_finite=False) if n else np.zeros(0)
        c2 = h.s2 + nz - float(b @ b)
        c = math.sqrt(max(c2, self.jitter * h.s2 + 1e-300))
        self._L[n, :n] = b
        self._L[n, n] = c
        yv = float(z[0]) - h.mean
        wv = (yv - float(b @ self.w)) / c
        self.X = np.vstack([self.X, x])
        self.y = np.append(self.y, yv)
        self.nz = np.append(self.nz, nz)
        self.w = np.append(self.w, wv)
        for cache in self.caches:
            cache._append_row(self, x, b, c, wv)

    # ------------------------------------------------------------------------------------------ predict
    def predict(self, H, E, *, noise: bool = False):
        """Latent log-space mean and variance at arbitrary points (chunked dense solves)."""
        Xs = self.normalise(H, E)
        h = self.hyper
        mu = np.full(len(Xs), h.mean)
        var = np.full(len(Xs), h.s2)
        n = len(self.y)
        if n:
            alpha = solve_triangular(self.L.T, self.w, lower=False, check_finite=False)
            for i in range(0, len(Xs), self.chunk):
                Ks = self.kernel(Xs[i:i + self.chunk], self.X)
                mu[i:i + self.chunk] += Ks @ alpha
                V = solve_triangular(self.L, Ks.T, lower=True, check_finite=False)
                var[i:i + self.chunk] -= np.einsum("ij,ij->j", V, V)
        var = np.maximum(var, 0.0)
        if noise:
            var = var + h.tau2
        return mu, var

    def predict_intensity(self, H, E):
        """Lognormal back-transform: (median-like exp(mu) - eps, mean, Var(I)) of the linear intensity."""
        mu, var = self.predict(H, E)
        return to_linear(mu, var, self.hyper.eps)

    def attach(self, H, E) -> "CandidateCache":
        """A cache of predictions over a fixed candidate set, updated incrementally with the data."""
        H = np.asarray(H, float).reshape(-1)
        E = np.asarray(E, float).reshape(-1)
        for c in self.caches:
            if len(c.Hc) == len(H) and np.array_equal(c.Hc, H) and np.array_equal(c.Ec, E):
                if not c.valid:
                    c._rebuild(self)
                return c
        c = CandidateCache(H, E)
        self.caches = self.caches[-1:] + [c]   # keep at most two candidate sets alive (memory: N x M each)
        c._rebuild(self)
        return c

    def detach_all(self) -> None:
        self.caches = []

    def state_dict(self) -> dict:
        return {"hyper": self.hyper.as_dict() if self.hyper else None, "n_fit": self.n_fit}


def to_linear(mu, var, eps):
    """(exp(mu) - eps clipped >= 0, lognormal mean - eps, lognormal Var(I)) from log-space moments."""
    return (np.maximum(np.exp(mu) - eps, 0.0), np.exp(mu + 0.5 * var) - eps, lognormal_variance(mu, var))


def _robust_cholesky(K: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor, adding relative jitter (x10 each try) only if the plain factorisation fails."""
    try:
        return cholesky(K, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        pass
    scale = float(np.mean(np.diag(K))) or 1.0
    j = 1e-10 * scale
    for _ in range(8):
        try:
            return cholesky(K + j * np.eye(len(K)), lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            j *= 10
    raise np.linalg.LinAlgError("covariance matrix is not positive definite even with jitter")


class CandidateCache:
    """Predictions over a fixed candidate set, kept current as rows are appended.

    Holds V = L^-1 k(X, X*) (N x M); the latent mean is m + V^T w and the variance s2 - colsum(V^2).
    Appending a point with Cholesky row (b, c) adds the row v = (k(x, X*) - b^T V) / c, so mean and
    variance update in O(N M) instead of a fresh O(N^2 M) triangular solve."""

    def __init__(self, H, E):
        self.Hc = np.asarray(H, float)
        self.Ec = np.asarray(E, float)
        self.valid = False

    def __len__(self) -> int:
        return len(self.Hc)

    def _rebuild(self, gp: LogGP) -> None:
        h = gp.hyper
        self.Xs = gp.normalise(self.Hc, self.Ec)
        M = len(self.Xs)
        n = len(gp.y)
        cap = max(64, int(1.5 * n) + 8)
        self._V = np.zeros((cap, M))
        self.mu = np.full(M, h.mean)
        self.var = np.full(M, h.s2)
        self.s2 = h.s2
        self.eps = h.eps
        self.n = 0
        # the rows of the last dense build by one block solve, later rows exactly as _append_row adds them,
        # so a cache attached at any time holds the same numbers as one that followed every update
        nb = min(gp.n_fit, n) if gp.n_fit else 0
        if nb:
            L = gp.L[:nb, :nb]
            for i in range(0, M, gp.chunk):
                Ks = gp.kernel(gp.X[:nb], self.Xs[i:i + gp.chunk])
                V = solve_triangular(L, Ks, lower=True, check_finite=False)
                self._V[:nb, i:i + gp.chunk] = V
                self.mu[i:i + gp.chunk] += V.T @ gp.w[:nb]
                self.var[i:i + gp.chunk] -= np.einsum("ij,ij->j", V, V)
            self.n = nb
        self._gp = gp
        self.valid = True
        Lf = gp.L
        for r in range(nb, n):
            self._append_row(gp, gp.X[r:r + 1], Lf[r, :r], Lf[r, r], gp.w[r])

    @property
    def V(self) -> np.ndarray:
        return self._V[:self.n]

    def _append_row(self, gp: LogGP, x, b, c, wv) -> None:
        if not self.valid:
            return
        n = self.n
        if n + 1 > self._V.shape[0]:
            V2 = np.zeros((int(1.5 * (n + 1)) + 8, self._V.shape[1]))
            V2[:n] = self._V[:n]
            self._V = V2
        k = gp.kernel(x, self.Xs)[0]
        v = (k - b @ self._V[:n]) / c if n else k / c
        self._V[n] = v
        self.mu += v * wv
        self.var -= v * v
        self.n = n + 1

    def latent(self):
        """Latent log-space (mean, variance >= 0) over the candidates."""
        return self.mu, np.maximum(self.var, 0.0)

    def linear_variance(self, var=None) -> np.ndarray:
        """Lognormal Var(I) over the candidates (optionally for a conditioned log-variance)."""
        return lognormal_variance(self.mu, np.maximum(self.var if var is None else var, 0.0))

    def conditioned_variance(self, idx, noise: float | None = None) -> np.ndarray:
        """Latent variance after also observing candidates ``idx`` (with noise variance ``noise``; default
        the median diagonal noise of the data).  The variance of a GP does not depend on the values, so this
        is the exact posterior variance of a batch, used to spread batch picks."""
        gp = self._gp
        var = np.maximum(self.var.copy(), 0.0)
        if noise is None:
            noise = float(np.median(gp.nz)) if len(gp.nz) else gp.hyper.tau2 + gp.jitter * gp.hyper.s2
        us = []
        for j in idx:
            j = int(j)
            cov = gp.kernel(self.Xs[j:j + 1], self.Xs)[0]
            if self.n:
                cov = cov - self.V[:, j] @ self.V
            for u in us:
                cov = cov - u[j] * u
            d = max(float(cov[j]), 0.0) + noise
            u = cov / math.sqrt(d)
            var = np.maximum(var - u * u, 0.0)
            us.append(u)
        return var
