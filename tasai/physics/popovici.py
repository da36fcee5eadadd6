"""Popovici's resolution matrix: Cooper-Nathans with the instrument's sizes and distances (``[instrument.geometry]``).

Cooper-Nathans treats the collimators as the only thing that selects neutron paths, as if source, crystals,
sample and detector were infinitely large.  Popovici (Acta Cryst. A31, 507 (1975)) describes each path by
the points where it crosses the source, the monochromator, the sample, the analyser and the detector (13
coordinates ``p``, lengths in cm) and writes everything else as linear functions of them:

* the eight flight-path angles (α₀, α₁, β₀, β₁, α₂, α₃, β₂, β₃: horizontal and vertical deviations of the four
  arms, the Cooper-Nathans order of ResLib) are ``D p``: a path's angle changes by the sideways displacement of
  its end points over the arm length;
* the mosaic-block rotations a reflection needs are ``T p = C D p - (curvature terms)``: on a flat crystal the
  block must bisect the incoming and outgoing directions, as in Cooper-Nathans (``C``); on a crystal curved
  with radius R the nominal surface normal turns by ``y/R`` along its face, which removes ``y/R`` (horizontal)
  and ``z/R`` (vertical);
* the sizes weight the coordinates with Gaussians of the same second moments as the real shapes
  (``S⁻¹ = diag(σ²)``: w²/12 for a rectangle or a cuboid's edge, d²/16 for a disc or a cylinder in its plane).

The path weight is ``exp(-½ [pᵀ S p + (Dp)ᵀ G (Dp) + (Tp)ᵀ F (Tp)])``.  Integrated over the coordinates at fixed
angles, the angles' precision is ``G + H`` with ``H = (D K⁻¹ Dᵀ)⁻¹``, ``K = S + Tᵀ F T``, which replaces the
Cooper-Nathans ``G + Cᵀ F C``; the wave-vector covariance is ``A (G + H)⁻¹ Aᵀ`` and the rest (the map ``B`` to
(Q, E), the sample mosaic, R0 with the monitor, Chesser-Axe and k_f/k_i factors) is as in
:func:`tasai.physics.tas.cooper_nathans`.  Two limits follow from this form (tests/test_popovici.py):

* with flat crystals and sizes → ∞ (``S → 0``) the marginal of ``Dp`` has precision ``Cᵀ F C``, i.e. Popovici
  → Cooper-Nathans;
* with flat crystals at any finite sizes ``H ⪰ Cᵀ F C`` (a Gaussian constraint on the coordinates can only
  sharpen the angles), so the Popovici ellipsoid lies inside the Cooper-Nathans one: every width is smaller or
  equal.  Curved (focusing) crystals break this: they trade Q resolution for intensity.

Frames and signs follow :mod:`tasai.physics.tas` (signed Bragg angles, the sample's 2θ signed by its sense,
φ the angle from k_i to Q).  The sample's coordinates are in Popovici's sample frame (x along k_i + k_f, the
bisector; y in the plane; z vertical); a cuboid's edges (depth along Q, width perpendicular to Q, as ResLib's
``sample.depth``/``width``) are turned into it by ψ = θ_S - φ at every point.  A curvature radius is signed with
the crystal's scattering sense (a crystal focuses towards the side it scatters to).  ``"optimal"`` radii are
the focusing ones, ``R_h = 2 L L' / ((L + L') |sin θ|)`` and ``R_v = 2 L L' |sin θ| / (L + L')``, which make the
curvature terms cancel the position terms in ``T``.

The monitor correction uses the monitor's own window: the monochromator's variables and the monitor's
(width horizontally, height vertically) at ``mono_monitor`` (ResLib's ``EXP.monitor``/``arms(5)``; note
ResLib couples the monitor's height into the horizontal angle and leaves the vertical one to the
monochromator alone - tasai uses width horizontally and height vertically).

Everything is vectorised over points with batched numpy linear algebra; nothing loops over points in Python.
"""
from __future__ import annotations

import numpy as np

HBAR2_2M = 2.072142          # meV Å², as tasai.physics.tas


def _second_moments(geom):
    """Variances (cm²) of the 13 Popovici coordinates' blocks: source (y, z), mono (x=depth, y=width, z),
    sample in the Q frame (along Q, perpendicular to Q, z) and whether it is a cuboid, analyser (x, y, z),
    detector (y, z), monitor (y, z)."""
    def ap(a):
        f = 16.0 if a.shape == "circular" else 12.0
        return np.array([a.width ** 2, a.height ** 2]) / f

    def xtal(c):
        return np.array([c.depth ** 2, c.width ** 2, c.height ** 2]) / 12.0

    s = geom.sample
    if s.shape == "cylindrical":
        samp = np.array([s.diameter ** 2 / 16.0, s.diameter ** 2 / 16.0, s.height ** 2 / 12.0])
    else:
        samp = np.array([s.depth ** 2, s.width ** 2, s.height ** 2]) / 12.0
    mon = ap(geom.monitor if geom.monitor is not None else geom.source)
    return ap(geom.source), xtal(geom.mono), samp, s.shape == "cuboid", xtal(geom.ana), ap(geom.detector), mon


def _inv_radius(r, L, Lp, sin_t, vertical: bool):
    """1/R (1/cm) signed with the crystal's sense, (N,): flat (None) = 0, 'optimal' = the focusing radius."""
    sgn = np.sign(sin_t)
    if r is None:
        return np.zeros_like(sin_t)
    if r == "optimal":
        a = np.abs(sin_t)
        R = 2 * L * Lp * a / (L + Lp) if vertical else 2 * L * Lp / ((L + Lp) * a)
        return sgn / R
    return sgn / float(r)


def _det_logabs(M):
    return np.linalg.slogdet(M)[1]


def popovici(ki, kf, q, theta_m, theta_a, two_theta, phi, alpha, beta, eta, eta_s, eta_sv, geom,
             want_r0: bool = False, monitor: bool = True):
    """Vectorised Popovici matrices for N points (angles in rad, widths as Gaussian sigmas in rad, ``geom`` a
    :class:`tasai.config.GeometryConfig`, lengths in cm).  Returns ``(M, var_E, R0)`` as
    :func:`tasai.physics.tas.cooper_nathans`: ``M`` (N, 4, 4) in (Qx, Qy, E, Qz), the projected energy variance,
    and R0 (N,) or None.  ``monitor = False``: R0 normalised to the source instead of the monitor (ResLib's
    ``moncor = 0``; for checks)."""
    n = len(ki)
    d = geom.distances
    L0, L1, L2, L3 = d.source_mono, d.mono_sample, d.sample_ana, d.ana_detector
    L1m = d.mono_monitor if d.mono_monitor is not None else L1
    v_src, v_mono, v_samp, cuboid, v_ana, v_det, v_mon = _second_moments(geom)
    sm, cm = np.sin(theta_m), np.cos(theta_m)
    sa, ca = np.sin(theta_a), np.cos(theta_a)
    ths = two_theta / 2
    ss, cs = np.sin(ths), np.cos(ths)

    # D: the eight angles (a0, a1, b0, b1, a2, a3, b2, b3) from the 13 coordinates
    # p = (src y, z | mono x, y, z | sample x, y, z | ana x, y, z | det y, z)
    D = np.zeros((n, 8, 13))
    D[:, 0, 0] = -1 / L0
    D[:, 0, 2] = -cm / L0
    D[:, 0, 3] = sm / L0
    D[:, 1, 2] = cm / L1
    D[:, 1, 3] = sm / L1
    D[:, 1, 5] = ss / L1
    D[:, 1, 6] = cs / L1
    D[:, 2, 1] = -1 / L0
    D[:, 2, 4] = 1 / L0
    D[:, 3, 4] = -1 / L1
    D[:, 3, 7] = 1 / L1
    D[:, 4, 5] = ss / L2
    D[:, 4, 6] = -cs / L2
    D[:, 4, 8] = -ca / L2
    D[:, 4, 9] = sa / L2
    D[:, 5, 8] = ca / L3
    D[:, 5, 9] = sa / L3
    D[:, 5, 11] = 1 / L3
    D[:, 6, 7] = -1 / L2
    D[:, 6, 10] = 1 / L2
    D[:, 7, 10] = -1 / L3
    D[:, 7, 12] = 1 / L3
    # C: the block rotations of flat crystals from the angles (mono h, mono v, ana h, ana v)
    C = np.zeros((n, 4, 8))
    C[:, 0, 0] = C[:, 0, 1] = 0.5
    C[:, 1, 2] = 1 / (2 * sm)
    C[:, 1, 3] = -1 / (2 * sm)
    C[:, 2, 4] = C[:, 2, 5] = 0.5
    C[:, 3, 6] = 1 / (2 * sa)
    C[:, 3, 7] = -1 / (2 * sa)
    T = C @ D
    # curved crystals: the local normal turns by y/R_h (horizontal) and z/R_v (vertical) along the face
    T[:, 0, 3] -= _inv_radius(geom.mono.rh, L0, L1, sm, False)
    T[:, 1, 4] -= _inv_radius(geom.mono.rv, L0, L1, sm, True)
    T[:, 2, 9] -= _inv_radius(geom.ana.rh, L2, L3, sa, False)
    T[:, 3, 10] -= _inv_radius(geom.ana.rv, L2, L3, sa, True)
    # S: the coordinates' precision, block diagonal, inverted block by block (the cuboid sample's second
    # moments turned into Popovici's sample frame: S_sample = R diag(1/v) Rᵀ for covariance R diag(v) Rᵀ)
    S = np.zeros((n, 13, 13))
    diag = 1.0 / np.concatenate([v_src, v_mono, [1.0, 1.0, 1.0], v_ana, v_det])
    S[:, np.arange(13), np.arange(13)] = diag
    if cuboid:
        psi = ths - phi
        c, s = np.cos(psi), np.sin(psi)
        rot = np.zeros((n, 3, 3))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, s, -s, c, 1.0
        S[:, 5:8, 5:8] = rot @ np.diag(1.0 / v_samp) @ np.swapaxes(rot, 1, 2)
    else:
        S[:, 5:8, 5:8] = np.diag(1.0 / v_samp)
    g = 1.0 / np.array([alpha[0], alpha[1], beta[0], beta[1], alpha[2], alpha[3], beta[2], beta[3]]) ** 2
    f = 1.0 / np.array([eta[0], eta[1], eta[2], eta[3]]) ** 2      # mono h, mono v, ana h, ana v
    G = np.diag(g)
    Tt = np.swapaxes(T, 1, 2)
    K = S + Tt @ (f[None, :, None] * T)
    H = np.linalg.inv(D @ np.linalg.solve(K, np.swapaxes(D, 1, 2)))
    H = 0.5 * (H + np.swapaxes(H, 1, 2))
    W = H + G
    # A: the six wave-vector components (ki ∥, ki ⊥, ki z, kf ∥, kf ⊥, kf z) from the angles
    A = np.zeros((n, 6, 8))
    A[:, 0, 0] = ki / (2 * np.tan(theta_m))
    A[:, 0, 1] = -A[:, 0, 0]
    A[:, 1, 1] = ki
    A[:, 2, 3] = ki
    A[:, 3, 4] = kf / (2 * np.tan(theta_a))
    A[:, 3, 5] = -A[:, 3, 4]
    A[:, 4, 4] = kf
    A[:, 5, 6] = kf
    # B: (Qx, Qy, E, Qz) from the wave vectors (the Cooper-Nathans map of tas.cooper_nathans, axes reordered)
    cp, sp = np.cos(phi), np.sin(phi)
    c2, s2 = np.cos(phi - two_theta), np.sin(phi - two_theta)
    B = np.zeros((n, 4, 6))
    B[:, 0, 0], B[:, 0, 1], B[:, 0, 3], B[:, 0, 4] = cp, sp, -c2, -s2
    B[:, 1, 0], B[:, 1, 1], B[:, 1, 3], B[:, 1, 4] = -sp, cp, s2, -c2
    B[:, 2, 0], B[:, 2, 3] = 2 * HBAR2_2M * ki, -2 * HBAR2_2M * kf
    B[:, 3, 2], B[:, 3, 5] = 1.0, -1.0
    BA = B @ A
    cov = BA @ np.linalg.solve(W, np.swapaxes(BA, 1, 2))
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    logdet0 = _det_logabs(cov) if want_r0 else None
    cov[:, 1, 1] += (q * eta_s) ** 2           # sample mosaic, as Cooper-Nathans
    cov[:, 3, 3] += (q * eta_sv) ** 2
    M = np.linalg.inv(cov)
    M = 0.5 * (M + np.swapaxes(M, 1, 2))
    R0 = None
    if want_r0:
        rm = ki ** 3 / np.tan(theta_m)
        ra = kf ** 3 / np.tan(theta_a)
        log_r0 = (np.log(np.abs(rm * ra * (2 * np.pi) ** 4 / (64 * np.pi ** 2 * sm * sa)))
                  + 0.5 * (np.sum(np.log(f)) - _det_logabs(W)))
        # the monitor: source, monochromator and the monitor's window (y, z) at mono_monitor
        dm = np.zeros((n, 4, 7))
        dm[:, 0, 0] = -1 / L0
        dm[:, 0, 2] = -cm / L0
        dm[:, 0, 3] = sm / L0
        dm[:, 1, 2] = cm / L1m
        dm[:, 1, 3] = sm / L1m
        dm[:, 1, 5] = 1 / L1m
        dm[:, 2, 1] = -1 / L0
        dm[:, 2, 4] = 1 / L0
        dm[:, 3, 4] = -1 / L1m
        dm[:, 3, 6] = 1 / L1m
        tm = C[:, :2, :4] @ dm
        tm[:, 0, 3] -= _inv_radius(geom.mono.rh, L0, L1, sm, False)
        tm[:, 1, 4] -= _inv_radius(geom.mono.rv, L0, L1, sm, True)
        s_mon = np.diag(1.0 / np.concatenate([v_src, v_mono, v_mon]))
        km = s_mon[None] + np.swapaxes(tm, 1, 2) @ (f[None, :2, None] * tm)
        hm = np.linalg.inv(dm @ np.linalg.solve(km, np.swapaxes(dm, 1, 2)))
        wm = 0.5 * (hm + np.swapaxes(hm, 1, 2)) + G[:4, :4]
        log_rmon = (np.log(np.abs(rm * (2 * np.pi) ** 2 / (8 * np.pi * sm)))
                    + 0.5 * (np.sum(np.log(f[:2])) - _det_logabs(wm)))
        r0 = np.exp(log_r0 - log_rmon) * ki if monitor else np.exp(log_r0)
        r0 = r0 / (2 * np.pi) ** 2 * np.exp(-0.5 * logdet0)       # Chesser-Axe: sqrt(det M) before the sample mosaic
        r0 = r0 * kf / ki
        R0 = np.abs(r0 * np.exp(0.5 * (logdet0 - _det_logabs(cov))))   # sample mosaic: volume-preserving
    return M, cov[:, 2, 2].copy(), R0
