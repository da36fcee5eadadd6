"""The four-dimensional convolution of spin-wave modes with the resolution ellipsoid (Cooper-Nathans, or Popovici's
with ``[instrument.geometry]``: the instrument's matrix, whichever it is).

The measured intensity at the spectrometer setting X0 = (Q0, E0) is the cross-section weighted by the
resolution function around it,

    I(X0) = ∫ R(X - X0) S(X) d⁴X,     R(Δ) = R0 · exp(-½ Δᵀ M Δ)   (ResLib's convention),

with ``M`` the Cooper-Nathans matrix of :mod:`tasai.physics.tas` (axes ``(Qx, Qy, E, Qz)``: Qx ∥ Q, Qy = ẑ × Q̂
in the scattering plane, Qz along the plane normal ẑ = orient1 × orient2; Å⁻¹ and meV) and ``R0`` its
prefactor.  For a mode ``S = w(Q) · L(E - ω(Q); γ)`` (``L`` area-normalised: a Lorentzian of HWHM γ, or a
Gaussian of sigma γ) the energy integral is done in closed form for every Q, because the conditional
distribution of ΔE at fixed ΔQ is a Gaussian of mean ``c·ΔQ`` (``c = C_EQ C_QQ⁻¹``, C = M⁻¹ the covariance)
and variance ``1/M_EE`` (the fixed-Q slice width): what remains is a Voigt profile in
``E0 + c·ΔQ - ω(Q0 + ΔQ)``, averaged over the Q marginal ``N(0, C_QQ)``.  Three forms:

* ``projected`` - the dispersion is ignored inside the ellipsoid: a Gaussian of the Q-integrated
  ("vanadium") energy width ``sqrt(C_EE)`` (what :class:`tasai.physics.observation.ObservationModel` did
  before this module, and still does for ``resolution = "projected"``, alias ``"instrument"``).
* ``linearised`` - ``ω(Q0 + ΔQ) ≈ ω0 + v·ΔQ`` with the group velocity ``v = ∇_Q ω`` at the point (from
  the backend's ``mode_q_gradients`` if it has one, else a vectorised forward difference, one backend call
  on 3N points).  Then ``E - ω`` is a linear function ``aᵀΔ`` of the 4-D displacement with
  ``a = (-v_x, -v_y, 1, -v_z)``, so the profile is a Voigt of Gaussian width ``sqrt(aᵀ C a)``: closed form, as
  cheap as ``projected``.  For a flat mode (v = 0) it *is* the projected width; for a steep mode it holds the
  focusing effect (the sign of v relative to the ellipsoid's tilt).
* ``sampled`` - for curved dispersions and several modes at once: the Q marginal is written as a Gaussian
  mixture, ``N(0, C_QQ) = ∫ N(m, R) N(m; 0, λ C_QQ) dm`` with ``R = (1-λ) C_QQ``; the centres ``m`` are
  Gauss-Hermite nodes of ``N(0, λ C_QQ)`` (a tensor grid ``order = (n_x, n_y, n_z)`` along the whitened axes;
  an axis given one node keeps λ = 0, its whole variance in ``R``), and each component's integral is done in
  closed form with the dispersion expanded to second order over it: the backend is evaluated at the node and
  at node ± s_j (``R = Σ_j s_j s_jᵀ``), giving a slope ``g_j`` and a curvature ``h_j`` along each s_j, so
  ``E - ω`` has mean ``E + c·m - ω(m) - ½ Σ h_j`` and variance ``slice + Σ (c·s_j - g_j)² + ½ Σ h_j²``
  (a sigma-point expansion; exact for a linear dispersion).  The integrand over the nodes is then smooth even
  for a steep mode with a sharp line (a plain Gauss-Hermite over Q would have to resolve a peak of width
  ``s_slice / |v|``).  Weights ``w(Q)`` are taken at the nodes.  Defaults ``order = (6, 6, 1)``, ``λ = 0.65``:
  within 1 % of a brute-force 4-D Monte Carlo on the pilot's AFM magnon (tests and ``tasai bench latency``).

Normalisation.  ``norm = "area"`` (the observation default) keeps each mode's integrated intensity: the
resolution function is unit-normalised, exactly as the projected form, so the three forms share one
``amplitude``.  ``norm = "r0"`` is ResLib's ConvRes normalisation (what rescalculator's
``ConvolutionCalculator`` returns): the resolution function ``R0 exp(-½ΔᵀMΔ)`` whose integral is
``R0 (2π)² / sqrt(det M)``, i.e. the unit-normalised result times that volume.  ``R0`` is the Cooper-Nathans
prefactor with the monitor correction on, i.e. the counts *per
monitor count* of a monitor whose efficiency ∝ 1/k_i (a thin 1/v detector), which cancels the k_i
dependence of the incident flux; ``R0`` then keeps the Chesser-Axe ``k_f/k_i`` factor of the cross-section,
the analyser reflectivity ``k_f³ cot θ_A`` and the sample-mosaic volume correction.  Counting per time
instead (not modelled) would add the monochromator's ``k_i³ cot θ_M`` flux and drop the 1/k_i monitor.

The observation model's form factor is evaluated at the point X0 (it varies by far less than the line shape
across the ellipsoid).  With a temperature, each mode enters with its thermal weight at its own energy,
``w (n(ω)+1)`` at +ω and its energy-gain mirror ``w n(ω)`` at -ω (:func:`thermal_modes`): the exact
``(n(E)+1) χ''(E)`` of a sharp mode, evaluated at the dispersion inside the ellipsoid, so detailed balance
holds mode by mode and nothing diverges at E = 0 (a Bose factor taken at the setting E times a convolved
χ'' would: the 4-D convolution of χ'' is not odd in E when the dispersion is not symmetric about Q0).

Everything is vectorised over points, modes and nodes; no Python loop runs over points.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
from scipy.special import voigt_profile

from tasai.physics.backend import ForwardModel, Modes

#: observation.resolution values: the first is the default; "instrument" is accepted as an alias of "projected"
RESOLUTION_FORMS = ("projected", "linearised", "sampled", "none")
#: the axes of the 4-D displacement (ResLib order, as :data:`tasai.instrument.AXES`)
_Q = [0, 1, 3]          # indices of Qx, Qy, Qz
_E = 2
DEFAULT_ORDER = (6, 6, 1)
DEFAULT_LAMBDA = 0.65
FD_STEP = 1e-4          # Å⁻¹, forward-difference step of the group velocity
FALLBACK_CHUNK = 512    # points per sampled evaluation of the linearised form's fallback


def canonical_form(name: str) -> str:
    """``"instrument"`` -> ``"projected"``; the others unchanged."""
    return "projected" if name == "instrument" else name


@dataclass
class ResolutionKernel:
    """The resolution ellipsoid of N points, ready for convolution.

    ``cov`` (N, 4, 4): covariance ``M⁻¹`` of (ΔQx, ΔQy, ΔE, ΔQz) in Å⁻² / meV (zeros where unreachable, i.e.
    no broadening); ``to_hkl`` (N, 3, 3): columns are the r.l.u. displacement of 1 Å⁻¹ along Qx, Qy, Qz;
    ``r0`` (N,) ResLib's prefactor (NaN where unreachable); ``ok`` (N,) reachable."""
    hkl: np.ndarray
    E: np.ndarray
    cov: np.ndarray
    to_hkl: np.ndarray
    r0: np.ndarray
    ok: np.ndarray

    def __len__(self) -> int:
        return len(self.E)

    def subset(self, idx) -> "ResolutionKernel":
        return ResolutionKernel(self.hkl[idx], self.E[idx], self.cov[idx], self.to_hkl[idx], self.r0[idx],
                                self.ok[idx])

    @property
    def r0_volume(self) -> np.ndarray:
        """The integral of ResLib's resolution function ``R0 exp(-½ΔᵀMΔ)``: ``R0 (2π)² sqrt(det C)`` (N,)."""
        with np.errstate(invalid="ignore"):
            return self.r0 * (2 * np.pi) ** 2 * np.sqrt(np.maximum(np.linalg.det(self.cov), 0.0))

    @property
    def sigma_projected(self) -> np.ndarray:
        """Gaussian sigma (meV) of the Q-integrated energy width, sqrt(C_EE)."""
        return np.sqrt(self.cov[:, _E, _E])

    @property
    def sigma_slice(self) -> np.ndarray:
        """Gaussian sigma (meV) of the fixed-Q energy width, 1/sqrt(M_EE)."""
        c = self.cov
        cqq = c[:, _Q][:, :, _Q]
        ceq = c[:, _E, _Q]
        with np.errstate(invalid="ignore", divide="ignore"):
            var = c[:, _E, _E] - np.einsum("ni,ni->n", ceq, _solve(cqq, ceq))
        return np.sqrt(np.maximum(np.nan_to_num(var), 0.0))


def _solve(A, b):
    """Batched solve A x = b for (N, 3, 3), (N, 3); singular rows (unreachable: A = 0) give 0."""
    out = np.zeros_like(b)
    good = np.abs(np.linalg.det(A)) > 0
    if np.any(good):
        out[good] = np.linalg.solve(A[good], b[good][..., None])[..., 0]
    return out


def resolution_kernel(instrument, hkl, E) -> ResolutionKernel:
    """The :class:`ResolutionKernel` of a :class:`tasai.physics.tas.TASModel` at points (hkl (N, 3), E (N,)).

    Raises ``ValueError`` for an instrument without a resolution matrix (``kinematics = "none"``)."""
    hkl = np.asarray(hkl, float).reshape(-1, 3)
    E = np.broadcast_to(np.asarray(E, float).reshape(-1), (len(hkl),)).astype(float)
    if getattr(instrument, "kinematics_kind", "tas") == "none":
        raise ValueError("instrument.kinematics = 'none' has no spectrometer and so no resolution matrix; use "
                         "observation.resolution = 'projected' or 'none'")
    res = instrument.resolution(hkl, E, r0=True)
    ok = np.asarray(res.ok, bool) & np.all(np.isfinite(res.matrix.reshape(len(E), -1)), axis=1)
    n = len(E)
    cov = np.zeros((n, 4, 4))
    if np.any(ok):
        Mi = res.matrix[ok]
        c = np.linalg.inv(Mi)
        cov[ok] = 0.5 * (c + np.swapaxes(c, 1, 2))
    # the local frame in the sample frame: x̂ = Q̂, ŷ = ẑ × x̂, ẑ the plane normal; hkl = T⁻¹ q_frame
    q = instrument.q_sample(hkl)
    qn = np.linalg.norm(q, axis=1)
    xh = np.where(qn[:, None] > 0, q / np.where(qn > 0, qn, 1.0)[:, None], np.array([1.0, 0.0, 0.0]))
    zh = np.broadcast_to(np.array([0.0, 0.0, 1.0]), xh.shape)
    yh = np.cross(zh, xh)
    axes = np.stack([xh, yh, zh], axis=2)                      # (N, 3 frame, 3 local)
    to_hkl = np.linalg.solve(instrument.T, axes.transpose(1, 0, 2).reshape(3, -1)).reshape(3, n, 3)
    to_hkl = to_hkl.transpose(1, 0, 2)
    r0 = np.where(ok, res.r0, np.nan) if res.r0 is not None else np.full(n, np.nan)
    return ResolutionKernel(hkl, E, cov, to_hkl, r0, ok)


# ---------------------------------------------------------------------------------------------- slopes


def mode_slopes(model: ForwardModel, params: Mapping[str, float], kernel: ResolutionKernel,
                modes: Modes | None = None, hkl=None, step: float = FD_STEP) -> np.ndarray:
    """Group velocities ``∂ω/∂Q`` (N, M, 3) in meV·Å along the kernel's local axes (Qx, Qy, Qz).

    Uses ``model.mode_q_gradients(params, hkl)`` (``∂ω/∂(h, k, l)``, (N, M, 3)) when the backend has it,
    otherwise a forward difference of step ``step`` Å⁻¹ along each local axis: one backend call on 3N
    points.  ``hkl`` defaults to the kernel's points (the sampled form passes its nodes)."""
    hkl = kernel.hkl if hkl is None else np.asarray(hkl, float)
    to_hkl = kernel.to_hkl if len(hkl) == len(kernel) else np.repeat(kernel.to_hkl, len(hkl) // len(kernel), axis=0)
    grad = getattr(model, "mode_q_gradients", None)
    if callable(grad):
        g = np.asarray(grad(params, hkl), float)           # (N, M, 3) per r.l.u.
        return np.einsum("nmi,nij->nmj", g, to_hkl)
    m0 = modes if modes is not None else model.modes(params, hkl)
    n = len(hkl)
    shifted = hkl[None, :, :] + step * np.moveaxis(to_hkl, 2, 0)    # (3, N, 3)
    m1 = model.modes(params, shifted.reshape(-1, 3))
    e1 = m1.energies.reshape(3, n, -1)
    return np.moveaxis((e1 - m0.energies[None]) / step, 0, 2)


def _modes_and_slopes(model: ForwardModel, params, kernel: ResolutionKernel, step: float = FD_STEP):
    """The modes at the kernel's points and their forward-difference slopes from one backend call on 4N points."""
    n = len(kernel)
    pts = np.concatenate([kernel.hkl[None], kernel.hkl[None] + step * np.moveaxis(kernel.to_hkl, 2, 0)])
    m = model.modes(params, pts.reshape(-1, 3))
    e = m.energies.reshape(4, n, -1)
    v = np.moveaxis((e[1:] - e[0]) / step, 0, 2)
    first = slice(0, n)
    widths = None if m.widths is None else np.broadcast_to(m.widths, m.energies.shape)[first]
    return Modes(e[0], m.weights[first], widths, m.lineshape), v


# ---------------------------------------------------------------------------------------------- profiles


KB = 0.08617333262  # meV/K


def thermal_modes(modes: Modes, temperature: float) -> Modes:
    """The modes at +ω with weight ``w (n(ω)+1)`` and their mirrors at -ω with weight ``w n(ω)`` (T in K;
    T = 0: no mirrors' weight); |ω| is floored at 1e-4 meV."""
    e = modes.energies
    w = np.maximum(np.abs(e), 1e-4)
    if temperature > 0:
        with np.errstate(over="ignore"):
            n = 1.0 / np.expm1(w / (KB * temperature))
    else:
        n = np.zeros_like(w)
    widths = None if modes.widths is None else np.broadcast_to(modes.widths, e.shape)
    return Modes(np.concatenate([e, -e], axis=1), np.concatenate([modes.weights * (n + 1), modes.weights * n], axis=1),
                 None if widths is None else np.concatenate([widths, widths], axis=1), modes.lineshape)


class _Thermal(ForwardModel):
    """A backend seen through :func:`thermal_modes` (so the sampled form finds the mirrors at its nodes)."""

    def __init__(self, model: ForwardModel, temperature: float):
        self.model, self.temperature = model, float(temperature)
        self.name, self.param_names = model.name, tuple(model.param_names)

    def modes(self, params, hkl) -> Modes:
        return thermal_modes(self.model.modes(params, hkl), self.temperature)

    def __getattr__(self, name):
        # the backend's analytic slopes, if it has them, seen through the mirrors: d(-w)/dQ = -dw/dQ
        if name == "mode_q_gradients" and callable(getattr(self.__dict__.get("model"), "mode_q_gradients", None)):
            inner = self.__dict__["model"].mode_q_gradients
            return lambda params, hkl: np.concatenate([g := np.asarray(inner(params, hkl), float), -g], axis=1)
        raise AttributeError(name)


def line_profile(x, sigma, gamma, shape: str) -> np.ndarray:
    """Area-normalised line shape at offsets ``x``: Voigt (Lorentzian HWHM ``gamma`` ⊗ Gaussian ``sigma``) or,
    for ``shape = "gaussian"``, a Gaussian of sigma ``sqrt(sigma² + gamma²)``; arrays broadcast."""
    x, s, g = np.broadcast_arrays(np.asarray(x, float), np.asarray(sigma, float), np.asarray(gamma, float))
    if shape == "gaussian":
        tot = np.maximum(np.sqrt(s ** 2 + g ** 2), 1e-6)
        return np.exp(-0.5 * (x / tot) ** 2) / (tot * np.sqrt(2 * np.pi))
    s2 = np.where((s <= 0) & (g <= 0), 1e-6, s)
    return voigt_profile(x, s2, g)


def _widths(modes: Modes, default_gamma: float) -> np.ndarray:
    if modes.widths is not None:
        return np.broadcast_to(modes.widths, modes.energies.shape)
    return np.full(modes.energies.shape, float(default_gamma))


def linearised_sigma(kernel: ResolutionKernel, slopes: np.ndarray) -> np.ndarray:
    """Gaussian sigma (N, M) of ``E - ω0 - v·ΔQ`` under the ellipsoid: ``sqrt(aᵀ C a)``,
    ``a = (-v_x, -v_y, 1, -v_z)``."""
    c = kernel.cov
    vx, vy, vz = slopes[..., 0], slopes[..., 1], slopes[..., 2]
    cq = lambda i, j: c[:, i, j][:, None]          # noqa: E731  (N, 1) entries of the covariance
    var = (cq(2, 2) - 2 * (vx * cq(0, 2) + vy * cq(1, 2) + vz * cq(3, 2))
           + vx * vx * cq(0, 0) + vy * vy * cq(1, 1) + vz * vz * cq(3, 3)
           + 2 * (vx * vy * cq(0, 1) + vx * vz * cq(0, 3) + vy * vz * cq(1, 3)))
    return np.sqrt(np.maximum(var, 0.0))


def linearised_profiles(kernel: ResolutionKernel, modes: Modes, slopes: np.ndarray, default_gamma: float = 0.0,
                        shape: str = "lorentzian", min_sigma: float = 0.0) -> np.ndarray:
    """(N, M) line shapes at the kernel's energies for each mode, dispersion linearised at the point."""
    sig = np.maximum(linearised_sigma(kernel, slopes), min_sigma)
    return line_profile(kernel.E[:, None] - modes.energies, sig, _widths(modes, default_gamma),
                        modes.lineshape or shape)


def _q_whitening(kernel: ResolutionKernel) -> tuple[np.ndarray, np.ndarray]:
    """(L (N, 3, 3), good (N,)): the Cholesky factor of each point's Q block, C_QQ = L Lᵀ, and which points
    have one (a singular block - an unreachable point - keeps L = 0)."""
    cqq = kernel.cov[:, _Q][:, :, _Q]
    L = np.zeros_like(cqq)
    good = np.abs(np.linalg.det(cqq)) > 0
    if np.any(good):
        L[good] = np.linalg.cholesky(cqq[good])
    return L, good


def curved_points(model: ForwardModel, params: Mapping[str, float], kernel: ResolutionKernel, modes: Modes,
                  slopes: np.ndarray, tol: float, min_sigma: float = 0.0) -> np.ndarray:
    """(N,) bool: the points where the linearised form does not hold - a mode's second-order change across
    the Q ellipsoid exceeds ``tol`` x its linearised Gaussian width.

    With C_QQ = L Lᵀ and s_j = L e_j (one sigma along each whitened axis), h_j = ω(Q0 + s_j) + ω(Q0 - s_j)
    - 2 ω(Q0) is the curvature along s_j; the second-order expansion of the module doc shifts the line by
    ½ Σ h_j and widens it by ½ Σ h_j² in variance, so the error of the linearisation is
    d = sqrt((½ Σ h_j)² + ½ Σ h_j²), compared with sqrt(aᵀ C a) of :func:`linearised_sigma` (floored at
    ``min_sigma``).  Only modes carrying weight count (above 1e-6 of the point's strongest).  At a gapless
    mode's zone centre (a cone: v = 0 at the apex, ω = |v| |ΔQ| around it) h_j is of order the whole
    resolution-broadened cone, so the flag is raised there and only near there.  One backend call on 6N
    points."""
    n = len(kernel)
    L, good = _q_whitening(kernel)
    if not np.any(good):
        return np.zeros(n, bool)
    steps = np.concatenate([np.moveaxis(L, 2, 0), -np.moveaxis(L, 2, 0)])          # (6, N, 3) in Å⁻¹
    pts = kernel.hkl[None] + np.einsum("nij,knj->kni", kernel.to_hkl, steps)
    e = model.modes(params, pts.reshape(-1, 3)).energies.reshape(6, n, -1)
    h = e[:3] + e[3:] - 2.0 * modes.energies[None]                                  # (3, N, M)
    d = np.sqrt((0.5 * h.sum(axis=0)) ** 2 + 0.5 * np.sum(h ** 2, axis=0))
    sig = np.maximum(linearised_sigma(kernel, slopes), max(min_sigma, 1e-9))
    w = np.abs(np.asarray(modes.weights, float))
    live = w > 1e-6 * np.maximum(w.max(axis=1, keepdims=True), 1e-300)
    return good & np.any(live & (d > tol * sig), axis=1)


def gauss_hermite_nodes(order=DEFAULT_ORDER) -> tuple[np.ndarray, np.ndarray]:
    """Tensor-product probabilists' Gauss-Hermite nodes (S, 3) and weights (S,) summing to 1 for N(0, I₃)."""
    order = tuple(int(o) for o in order)
    if len(order) != 3 or min(order) < 1:
        raise ValueError(f"resolution order must be three integers >= 1 (Qx, Qy, Qz nodes), got {order}")
    xs, ws = zip(*(np.polynomial.hermite_e.hermegauss(o) for o in order))
    g = np.meshgrid(*xs, indexing="ij")
    w = np.meshgrid(*ws, indexing="ij")
    z = np.stack([a.ravel() for a in g], axis=1)
    wt = w[0].ravel() * w[1].ravel() * w[2].ravel()
    return z, wt / wt.sum()


def sampled_spectrum(model: ForwardModel, params: Mapping[str, float], kernel: ResolutionKernel,
                     default_gamma: float = 0.0, shape: str = "lorentzian", order=DEFAULT_ORDER,
                     lam: float = DEFAULT_LAMBDA, min_sigma: float = 0.0, per_mode: bool = False) -> np.ndarray:
    """Σ_m w_m ⊗ R at the kernel's points (N,) (or (N, M) with ``per_mode``), by the Gaussian-mixture
    Gauss-Hermite rule of the module doc.  One backend call on 7·N·S points (each node and node ± s_j)."""
    if not 0.0 <= lam < 1.0:
        raise ValueError(f"resolution lambda must be in [0, 1), got {lam}")
    z, w = gauss_hermite_nodes(order)
    n, s = len(kernel), len(w)
    # λ per whitened axis: an axis with one node carries no share (its whole variance stays analytic)
    lam_d = np.array([lam if int(o) > 1 else 0.0 for o in order])
    # whitening: C_QQ = L Lᵀ (unreachable points: L = 0, all nodes at the centre)
    L, _ = _q_whitening(kernel)
    dq = np.einsum("nij,sj->nsi", L, np.sqrt(lam_d) * z)                     # (N, S, 3) node centres, Å⁻¹
    hkl_nodes = kernel.hkl[:, None, :] + np.einsum("nij,nsj->nsi", kernel.to_hkl, dq)
    flat = hkl_nodes.reshape(-1, 3)
    # the residual (component) covariance R = L (I - Λ) Lᵀ = Σ_j s_j s_jᵀ with s_j = sqrt(1 - λ_j) L e_j; the
    # dispersion is evaluated at the node and at node ± s_j (one backend call on 7·N·S points): slope g_j and
    # curvature h_j along each s_j (a second-order, sigma-point expansion over the component)
    S = L * np.sqrt(1.0 - lam_d)[None, None, :]                                 # (N, 3 axes, 3 j)
    steps = np.concatenate([np.zeros((1, n, 3)), np.moveaxis(S, 2, 0), -np.moveaxis(S, 2, 0)])  # (7, N, 3)
    pts = hkl_nodes[None, :, :, :] + np.einsum("nij,knj->kni", kernel.to_hkl, steps)[:, :, None, :]
    m_all = model.modes(params, pts.reshape(-1, 3))
    nm = m_all.energies.shape[1]
    e_all = m_all.energies.reshape(7, n, s, nm)
    e0 = e_all[0]
    g = 0.5 * (e_all[1:4] - e_all[4:7])                                          # (3, N, S, M)
    h = e_all[1:4] + e_all[4:7] - 2.0 * e0
    m = Modes(e0.reshape(n * s, nm), m_all.weights.reshape(7, n * s, nm)[0],
              None if m_all.widths is None else np.broadcast_to(m_all.widths, m_all.energies.shape)
              .reshape(7, n * s, nm)[0], m_all.lineshape)
    # each mixture component: the conditional E mean c·ΔQ (c = C_EQ C_QQ⁻¹) shifts it by c·m and the
    # conditional (slice) variance stays; with r = Σ_j u_j s_j (u ~ N(0, I)), E - ω(m + r) ≈ const
    # + Σ_j (c·s_j - g_j) u_j - ½ Σ_j h_j u_j²: mean -½ Σ h_j, variance Σ (c·s_j - g_j)² + ½ Σ h_j²
    ceq = kernel.cov[:, _E, _Q]
    c_coef = _solve(kernel.cov[:, _Q][:, :, _Q], ceq)                         # (N, 3): E-mean per ΔQ
    shift = np.einsum("ni,nsi->ns", c_coef, dq)                                 # (N, S)
    slice_var = np.maximum(kernel.cov[:, _E, _E] - np.einsum("ni,ni->n", ceq, c_coef), 0.0)
    cs = np.einsum("ni,nij->jn", c_coef, S)                                     # (3, N): c·s_j
    lin = cs[:, :, None, None] - g
    var = np.sum(lin ** 2, axis=0) + 0.5 * np.sum(h ** 2, axis=0) + slice_var[:, None, None]
    sig = np.maximum(np.sqrt(var), min_sigma)
    shift = shift[:, :, None] - 0.5 * np.sum(h, axis=0)                        # (N, S, M)
    gam = _widths(m, default_gamma).reshape(n, s, -1)
    x = kernel.E[:, None, None] + shift - m.energies.reshape(n, s, -1)
    prof = line_profile(x, sig, gam, m.lineshape or shape)
    per = np.einsum("s,nsm->nm", w, m.weights.reshape(n, s, -1) * prof)
    return per if per_mode else per.sum(axis=1)


def convolved_spectrum(model: ForwardModel, params: Mapping[str, float], kernel: ResolutionKernel, form: str,
                       default_gamma: float = 0.0, shape: str = "lorentzian", norm: str = "area",
                       order=DEFAULT_ORDER, lam: float = DEFAULT_LAMBDA, min_sigma: float = 0.0,
                       modes: Modes | None = None, temperature: float | None = None,
                       fallback: float | None = None) -> np.ndarray:
    """Σ_m w_m L_m ⊗ R (N,) in the ``linearised`` or ``sampled`` form; ``norm = "r0"``: ResLib's ConvRes
    normalisation (times :attr:`ResolutionKernel.r0_volume`), ``"area"``: a unit-normalised resolution.
    ``temperature`` (K): the thermal weights and energy-gain mirrors of :func:`thermal_modes`.
    ``fallback`` (linearised only): the points :func:`curved_points` flags at this tolerance are evaluated by the
    sampled form instead (a cone's apex inside the ellipsoid, where the linearisation does not hold)."""
    form = canonical_form(form)
    if temperature is not None:
        model = _Thermal(model, temperature)
        modes = None if modes is None else thermal_modes(modes, temperature)
    if form == "linearised":
        if modes is None and not callable(getattr(model, "mode_q_gradients", None)):
            m, v = _modes_and_slopes(model, params, kernel)          # one backend call on 4N points
        else:
            m = modes if modes is not None else model.modes(params, kernel.hkl)
            v = mode_slopes(model, params, kernel, modes=m)
        out = np.sum(m.weights * linearised_profiles(kernel, m, v, default_gamma, shape, min_sigma), axis=1)
        if fallback is not None:
            bad = np.flatnonzero(curved_points(model, params, kernel, m, v, fallback, min_sigma))
            if bad.size:
                out = out.copy()
                for i in range(0, bad.size, FALLBACK_CHUNK):       # bounded memory: 7 x nodes backend points each
                    b = bad[i:i + FALLBACK_CHUNK]
                    out[b] = sampled_spectrum(model, params, kernel.subset(b), default_gamma, shape, order, lam,
                                              min_sigma)
    elif form == "sampled":
        out = sampled_spectrum(model, params, kernel, default_gamma, shape, order, lam, min_sigma)
    else:
        raise ValueError(f"convolved_spectrum: form must be 'linearised' or 'sampled', got {form!r}")
    if norm == "r0":
        out = out * np.nan_to_num(kernel.r0_volume, nan=0.0)
    elif norm != "area":
        raise ValueError(f"resolution norm must be 'area' or 'r0', got {norm!r}")
    return out


class KernelCache:
    """The last few kernels by the bytes of (hkl, E): a fit evaluates the same points many times."""

    def __init__(self, instrument, size: int = 8):
        self.instrument = instrument
        self.size = size
        self._d: dict = {}

    def __call__(self, hkl: np.ndarray, E: np.ndarray) -> ResolutionKernel:
        hkl = np.ascontiguousarray(hkl, float)
        E = np.ascontiguousarray(E, float)
        key = (hkl.shape, hash(hkl.tobytes()), hash(E.tobytes()))
        k = self._d.get(key)
        if k is None:
            k = resolution_kernel(self.instrument, hkl, E)
            if len(self._d) >= self.size:
                self._d.pop(next(iter(self._d)))
            self._d[key] = k
        return k

