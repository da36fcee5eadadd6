"""Triple-axis spectrometer model: kinematics, spectrometer angles, Cooper-Nathans resolution, motor times.

With an ``[instrument.geometry]`` section the resolution is Popovici's (:mod:`tasai.physics.popovici`).

Everything here is pure computation on arrays of points; nothing loops over points in Python.

Units and conventions
---------------------
* ``hkl`` in reciprocal-lattice units, energy transfer ``E = Ei - Ef`` in meV (E > 0: neutron energy loss).
* ``k`` in Å⁻¹ with ``E = HBAR2_2M * k**2``, ``HBAR2_2M = 2.072142`` meV Å².
* The reciprocal basis follows Busing & Levy (1967): ``B`` has the reciprocal lengths a*, b*, c* *without*
  the 2π (units 1/Å), so the Cartesian scattering vector is ``Q = 2π · B · hkl`` in Å⁻¹.
* The sample frame is built from ``orient1`` (x) and ``orient2`` (in plane, y); z is the scattering-plane
  normal.  A TAS without tilts reaches only points with zero out-of-plane component.
* Scattering senses ``(s_M, s_S, s_A)``: +1 = counter-clockwise seen from above.  The signed Bragg angles
  are ``A1 = s_M·θ_M``, ``A2 = 2·A1``, ``A5 = s_A·θ_A``, ``A6 = 2·A5``, the signed sample scattering angle
  ``A4 = s_S·2θ_S``.  ``A3`` (sample rotation) is the lab angle from k_i to Q minus the angle from
  ``orient1`` to Q in the sample frame, i.e. ``A3 = 0`` puts ``orient1`` along k_i; wrapped to (-180, 180].
  Angles are in degrees.
* Reachable means: E within ``e_limits``, both Bragg conditions possible, Q in the scattering plane, the
  scattering triangle closes, every angle within its ``limits`` and ``|A4| >= min_abs_a4`` (default 4°).
  The last rule keeps the detector out of the direct beam: where the triangle barely closes
  (|Q| ≈ |k_i - k_f|) A4 goes to 0 and the analyser would look straight into the unscattered beam.  With
  the default 40'-40' collimation around the sample, the direct beam is ~1° FWHM in A4, and its wings
  and the beam stop spoil a few degrees more; 4° is the default, and each instrument sets its own.

Cooper-Nathans resolution
-------------------------
Eight Gaussian angular variables describe a neutron path: horizontal deviations α₀..α₃ of the flight
directions (source→mono, mono→sample, sample→analyser, analyser→detector) and the vertical ones β₀..β₃.
The collimators weight them with ``G = diag(1/σ²)`` (σ = FWHM/2.3548, in rad).  A mosaic crystal reflects
when one of its blocks is oriented correctly; the required block rotations are linear in the path
variables (horizontal ``(α_in + α_out)/2``, vertical ``(β_out - β_in)/(2 sin θ)``), weighted by the mosaic
widths ``F``.  Integrating over the path variables that leave k_i and k_f unchanged gives a Gaussian in the
six components of (δk_i, δk_f), with covariance ``A (G + Cᵀ F C)⁻¹ Aᵀ``, where ``A`` maps path variables to
(longitudinal, transverse, vertical) wave-vector changes (the longitudinal one from Bragg's law,
``δk = -k cot θ δθ``).  The linear map ``Bq`` from (δk_i, δk_f) to (δQ_x, δQ_y, δQ_z, δE) with Q_x ∥ Q
(δQ = δk_i - δk_f, δE = 2·HBAR2_2M·(k_i δk_i∥ - k_f δk_f∥)) gives the covariance of (Q, E).  The sample
mosaic convolves the result with Gaussians of variance (|Q| η_S)² along Q_y and (|Q| η_S,v)² along Q_z.
The matrix ``M`` reported is the inverse covariance, ``R ∝ exp(-½ Xᵀ M X)``, in the ResLib order
``(Qx, Qy, E, Qz)`` of :data:`tasai.instrument.AXES`.

* ``fwhm_e_projected = 2.3548·sqrt((M⁻¹)_EE)``: the energy width integrated over Q (incoherent/vanadium
  width).  This is the Gaussian broadening tasai uses.
* ``fwhm_e_slice = 2.3548/sqrt(M_EE)``: the energy width at fixed Q (the paper's reference code used this).

``R0`` is the Cooper-Nathans prefactor in the normalisation conventions of ResLib (monitor correction on,
Chesser-Axe factor, k_f/k_i), with the sample mosaic applied volume-preserving (``R0`` scales by
``sqrt(det M_after / det M_before)``).

Motor models (``InstrumentConfig.motors.model``)
-----------------------------------------------
* ``"simple"`` (paper §3.7): ``t = max(|ΔH|/v_H, |ΔE|/v_E) + overhead``.  ΔH is the distance in the cut
  coordinate: with a cut direction d, ``|Δhkl|₂ / |d|₂`` (a move along (H,H,0) by ΔH moves h and k together
  and costs |ΔH|); without one, the largest of |Δh|, |Δk|, |Δl|.
* ``"angles"``: per-motor speeds (°/s) and optional accelerations (°/s², trapezoidal profile) for A1..A6;
  motors move in parallel, ``t = max_m t_m + settle·(number of motors that move) + angle_overhead``.  A start
  position that is not reachable (e.g. the parked default Q = 0) uses the nearest closing triangle.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from tasai.config import InstrumentConfig
from tasai.errors import ConfigError
from tasai.instrument import AXES, InstrumentModel, Position, Reach, Resolution
from tasai.physics.lattice import b_matrix as _b_matrix

HBAR2_2M = 2.072142          # meV Å², hbar^2 / (2 m_n)
FWHM = 2.0 * np.sqrt(2.0 * np.log(2.0))   # 2.35482...
ARCMIN = np.pi / (180.0 * 60.0)
MOTORS = ("a1", "a2", "a3", "a4", "a5", "a6")
_PLANE_TOL = 1e-6            # Å⁻¹, largest out-of-plane Q component still treated as in plane


# ---------------------------------------------------------------------------------------------- lattice


def b_matrix(lattice: Iterable[float]) -> np.ndarray:
    """Busing-Levy B matrix (1/Å, no 2π) of ``instrument.lattice`` (:func:`tasai.physics.lattice.b_matrix`)."""
    return _b_matrix(tuple(lattice), key="instrument.lattice")


def sample_frame(Bm: np.ndarray, orient1, orient2) -> np.ndarray:
    """Rows: unit vectors x (∥ B·orient1), y (in plane), z (plane normal) in the Cartesian reciprocal frame."""
    v1 = Bm @ np.asarray(orient1, float)
    v2 = Bm @ np.asarray(orient2, float)
    n = np.cross(v1, v2)
    if np.linalg.norm(v1) < 1e-12 or np.linalg.norm(n) < 1e-12 * np.linalg.norm(v1) * max(np.linalg.norm(v2), 1e-300):
        raise ConfigError("instrument.orient2", f"orient1 {tuple(orient1)} and orient2 {tuple(orient2)} must be "
                                                "non-zero and not parallel")
    x = v1 / np.linalg.norm(v1)
    z = n / np.linalg.norm(n)
    y = np.cross(z, x)
    return np.stack([x, y, z])


# ---------------------------------------------------------------------------------------------- model


@dataclass
class Kinematics:
    """Per-point kinematic quantities (arrays of shape (N,)); NaN where undefined."""
    ki: np.ndarray
    kf: np.ndarray
    q: np.ndarray            # |Q| in Å⁻¹
    q_frame: np.ndarray      # (N, 3) Q in the sample frame, Å⁻¹
    theta_m: np.ndarray      # signed mono Bragg angle, rad
    theta_a: np.ndarray      # signed analyser Bragg angle, rad
    two_theta: np.ndarray    # signed sample scattering angle, rad
    phi: np.ndarray          # lab angle from k_i to Q, rad


class TASModel(InstrumentModel):
    """A triple-axis spectrometer built from :class:`tasai.config.InstrumentConfig` (see the module doc)."""

    def __init__(self, config: InstrumentConfig, cut_direction=None):
        # the model is what a planner may compute with: never the simulated instrument's hidden truth
        self.config = config.without_truth()
        c = self.config
        self.kinematics_kind = c.kinematics
        self.efixed = float(c.efixed)
        self.fixed = c.fixed
        self.tau_m = 2 * np.pi / c.mono_d
        self.tau_a = 2 * np.pi / c.ana_d
        self.senses = tuple(int(s) for s in c.senses)
        for i, s in enumerate(self.senses):
            if s not in (1, -1):
                raise ConfigError(f"instrument.senses[{i}]", f"a scattering sense must be +1 or -1, got {s}")
        self.B = b_matrix(c.lattice)
        self.frame = sample_frame(self.B, c.orient1, c.orient2)
        # hkl -> sample-frame Cartesian (Å⁻¹), including the 2π
        self.T = 2 * np.pi * self.frame @ self.B
        lim = {}
        for m in MOTORS:
            lo, hi = c.limits.get(m, (-np.inf, np.inf))
            if not lo <= hi:
                raise ConfigError(f"instrument.limits.{m}", f"lower limit {lo} is above upper limit {hi}")
            lim[m] = (float(lo), float(hi))
        unknown = sorted(set(c.limits) - set(MOTORS))
        if unknown:
            raise ConfigError(f"instrument.limits.{unknown[0]}", f"unknown motor; motors are {list(MOTORS)}")
        self.limits = lim
        # the direct beam: no measurement with the detector at (nearly) zero scattering angle
        self.min_abs_a4 = float(c.min_abs_a4)
        self.e_limits = tuple(float(x) for x in c.e_limits)
        # Cooper-Nathans constants
        f = ARCMIN / FWHM
        self._alpha = np.asarray(c.hcol, float) * f
        self._beta = np.asarray(c.vcol, float) * f
        if np.any(self._alpha <= 0) or np.any(self._beta <= 0):
            raise ConfigError("instrument.hcol", f"collimations must be > 0 arc minutes, got hcol={c.hcol}, vcol={c.vcol}")
        self._eta = np.array([c.mono_mosaic, c.mono_vmosaic or c.mono_mosaic,
                              c.ana_mosaic, c.ana_vmosaic or c.ana_mosaic]) * f
        self._eta_s = c.sample_mosaic * f
        self._eta_sv = (c.sample_vmosaic or c.sample_mosaic) * f
        #: Popovici's sizes and distances (cm), or None for Cooper-Nathans
        self.geometry = c.geometry
        self.resolution_method = "popovici" if c.geometry is not None else "cooper-nathans"
        self.motors = c.motors
        unknown = sorted(set(c.motors.speeds) - set(MOTORS))
        if unknown:
            raise ConfigError(f"instrument.motors.speeds.{unknown[0]}", f"unknown motor; motors are {list(MOTORS)}")
        missing = [m for m in MOTORS if m not in c.motors.speeds]
        if c.motors.model == "angles" and missing:
            raise ConfigError("instrument.motors.speeds", f"the angle motor model needs a speed for {missing}")
        for m, v in c.motors.speeds.items():
            if not v > 0:
                raise ConfigError(f"instrument.motors.speeds.{m}", f"a motor speed must be > 0 °/s, got {v}")
        for m, v in c.motors.accel.items():
            if m not in MOTORS:
                raise ConfigError(f"instrument.motors.accel.{m}", f"unknown motor; motors are {list(MOTORS)}")
            if not v > 0:
                raise ConfigError(f"instrument.motors.accel.{m}", f"an acceleration must be > 0 °/s², got {v}")
        self.cut_direction = None
        if cut_direction is not None:
            self.set_cut(cut_direction)

    # ----------------------------------------------------------------------------------- helpers

    def set_cut(self, direction) -> None:
        """Measure simple-model ΔH along this cut direction (r.l.u.)."""
        d = np.asarray(direction, float).reshape(3)
        if not np.linalg.norm(d) > 0:
            raise ConfigError("window.direction", f"the cut direction must be non-zero, got {tuple(d)}")
        self.cut_direction = d

    @staticmethod
    def _prep(hkl, E):
        hkl = np.asarray(hkl, float)
        if hkl.ndim == 1:
            hkl = hkl.reshape(1, 3)
        if hkl.ndim != 2 or hkl.shape[1] != 3:
            raise ValueError(f"hkl must have shape (N, 3), got {hkl.shape}")
        E = np.broadcast_to(np.asarray(E, float).reshape(-1), (len(hkl),)).astype(float)
        return hkl, E

    def energies(self, E):
        """(Ei, Ef) in meV for energy transfers E."""
        E = np.asarray(E, float)
        if self.fixed == "ef":
            return self.efixed + E, np.full_like(E, self.efixed)
        return np.full_like(E, self.efixed), self.efixed - E

    def q_sample(self, hkl) -> np.ndarray:
        """(N, 3) scattering vector in the sample frame, Å⁻¹."""
        return np.asarray(hkl, float) @ self.T.T

    def kinematics(self, hkl, E, clip: bool = False) -> Kinematics:
        """ki, kf, |Q|, Bragg angles and the sample angles; NaN where undefined (``clip``: nearest triangle)."""
        hkl, E = self._prep(hkl, E)
        Ei, Ef = self.energies(E)
        with np.errstate(invalid="ignore", divide="ignore"):
            ki = np.sqrt(np.where(Ei > 0, Ei, np.nan) / HBAR2_2M)
            kf = np.sqrt(np.where(Ef > 0, Ef, np.nan) / HBAR2_2M)
            qv = self.q_sample(hkl)
            q = np.linalg.norm(qv, axis=1)
            sm, ss, sa = self.senses
            xm = self.tau_m / (2 * ki)
            xa = self.tau_a / (2 * kf)
            if clip:
                xm, xa = np.clip(xm, -1, 1), np.clip(xa, -1, 1)
            th_m = sm * np.arcsin(np.where(np.abs(xm) <= 1, xm, np.nan))
            th_a = sa * np.arcsin(np.where(np.abs(xa) <= 1, xa, np.nan))
            cos2t = (ki ** 2 + kf ** 2 - q ** 2) / (2 * ki * kf)
            if clip:
                cos2t = np.clip(cos2t, -1, 1)
            cos2t = np.where(np.abs(cos2t) <= 1 + 1e-12, np.clip(cos2t, -1, 1), np.nan)
            tt = ss * np.arccos(cos2t)
            phi = np.arctan2(-kf * np.sin(tt), ki - kf * np.cos(tt))
        return Kinematics(ki, kf, q, qv, th_m, th_a, tt, phi)

    def _angles_from(self, kin: Kinematics) -> dict[str, np.ndarray]:
        psi = np.arctan2(kin.q_frame[:, 1], kin.q_frame[:, 0])
        a3 = np.degrees(kin.phi - psi)
        a3 = (a3 + 180.0) % 360.0 - 180.0
        a3 = np.where(a3 == -180.0, 180.0, a3)
        a1 = np.degrees(kin.theta_m)
        a5 = np.degrees(kin.theta_a)
        return {"a1": a1, "a2": 2 * a1, "a3": a3, "a4": np.degrees(kin.two_theta), "a5": a5, "a6": 2 * a5}

    # ----------------------------------------------------------------------------------- interface

    def angles(self, hkl, E) -> dict[str, np.ndarray]:
        """Spectrometer angles A1..A6 in degrees, each (N,); NaN where the point cannot be set."""
        hkl, E = self._prep(hkl, E)
        if self.kinematics_kind == "none":
            return {m: np.full(len(E), np.nan) for m in MOTORS}
        return self._angles_from(self.kinematics(hkl, E))

    def hkle_from_angles(self, angles) -> tuple[np.ndarray, np.ndarray]:
        """The inverse of :meth:`angles`: (hkl (N, 3), E (N,)) at which the spectrometer stands for the given
        angles (a mapping ``a1..a6`` -> degrees, scalars or (N,) arrays; the read-back of real motors).

        k_i and k_f come from the monochromator and analyser *arms* (A2, A6: ``k = τ / (2 |sin(A/2)|)``), |Q| from
        the sample arm A4 and the direction of Q in the sample frame from A3 (the convention of the module doc);
        A1 and A5 (the crystal rotations) set the reflected intensity, not the wave vector.  The result lies in
        the scattering plane."""
        a = {m: np.atleast_1d(np.asarray(angles[m], float)) for m in ("a2", "a3", "a4", "a6")}
        with np.errstate(invalid="ignore", divide="ignore"):
            ki = self.tau_m / (2 * np.abs(np.sin(np.radians(a["a2"]) / 2)))
            kf = self.tau_a / (2 * np.abs(np.sin(np.radians(a["a6"]) / 2)))
            tt = np.radians(a["a4"])
            q = np.sqrt(np.maximum(ki ** 2 + kf ** 2 - 2 * ki * kf * np.cos(tt), 0.0))
            phi = np.arctan2(-kf * np.sin(tt), ki - kf * np.cos(tt))
            psi = phi - np.radians(a["a3"])
        qf = np.stack([q * np.cos(psi), q * np.sin(psi), np.zeros_like(q)], axis=1)
        hkl = np.linalg.solve(self.T, qf.T).T
        E = HBAR2_2M * (ki ** 2 - kf ** 2)
        return hkl, E

    def reachable(self, hkl, E) -> Reach:
        hkl, E = self._prep(hkl, E)
        n = len(E)
        reasons: list[str | None] = [None] * n
        ok = np.ones(n, bool)

        def fail(mask, make):
            idx = np.flatnonzero(mask & ok)
            for i in idx:
                reasons[i] = make(i)
            ok[idx] = False

        lo, hi = self.e_limits
        fail((E < lo) | (E > hi), lambda i: f"E={E[i]:.4g} meV outside e_limits [{lo:g}, {hi:g}]")
        if self.kinematics_kind == "none":
            return Reach(ok, reasons)
        Ei, Ef = self.energies(E)
        fail(Ei <= 0, lambda i: f"incident energy Ei={Ei[i]:.4g} meV <= 0 (E={E[i]:.4g} meV, fixed "
                                 f"{self.fixed.upper()}={self.efixed:g} meV)")
        fail(Ef <= 0, lambda i: f"final energy Ef={Ef[i]:.4g} meV <= 0 (E={E[i]:.4g} meV, fixed "
                                 f"{self.fixed.upper()}={self.efixed:g} meV)")
        kin = self.kinematics(hkl, E)
        with np.errstate(invalid="ignore"):
            bad_m = ~(self.tau_m / (2 * kin.ki) <= 1)
            bad_a = ~(self.tau_a / (2 * kin.kf) <= 1)
        fail(bad_m, lambda i: f"mono Bragg condition impossible: ki={kin.ki[i]:.4g} Å⁻¹ < τ_M/2="
                               f"{self.tau_m / 2:.4g} Å⁻¹ (d_M={self.config.mono_d:g} Å, Ei={Ei[i]:.4g} meV)")
        fail(bad_a, lambda i: f"analyser Bragg condition impossible: kf={kin.kf[i]:.4g} Å⁻¹ < τ_A/2="
                               f"{self.tau_a / 2:.4g} Å⁻¹ (d_A={self.config.ana_d:g} Å, Ef={Ef[i]:.4g} meV)")
        qz = kin.q_frame[:, 2]
        fail(np.abs(qz) > _PLANE_TOL, lambda i: f"Q=({hkl[i, 0]:g}, {hkl[i, 1]:g}, {hkl[i, 2]:g}) is out of the "
                                               f"scattering plane (Q_z={qz[i]:.4g} Å⁻¹; plane spanned by "
                                               f"orient1 {tuple(self.config.orient1)} and orient2 "
                                               f"{tuple(self.config.orient2)})")
        dk = np.abs(kin.ki - kin.kf)
        sk = kin.ki + kin.kf
        tol = 1e-9
        fail(kin.q < dk - tol, lambda i: f"scattering triangle does not close: |Q|={kin.q[i]:.4g} Å⁻¹ < "
                                         f"|ki-kf|={dk[i]:.4g} Å⁻¹ (E={E[i]:.4g} meV)")
        fail(kin.q > sk + tol, lambda i: f"scattering triangle does not close: |Q|={kin.q[i]:.4g} Å⁻¹ > "
                                         f"ki+kf={sk[i]:.4g} Å⁻¹ (E={E[i]:.4g} meV)")
        ang = self._angles_from(kin)
        for m in MOTORS:
            a = ang[m]
            lo_m, hi_m = self.limits[m]
            with np.errstate(invalid="ignore"):
                bad = (a < lo_m - 1e-9) | (a > hi_m + 1e-9)
            fail(bad, lambda i, m=m, a=a, lo_m=lo_m, hi_m=hi_m:
                 f"{m.upper()}={a[i]:.4g}° outside [{lo_m:g}, {hi_m:g}]")
        a4, a4_min = ang["a4"], self.min_abs_a4
        with np.errstate(invalid="ignore"):
            direct = np.abs(a4) < a4_min - 1e-9
        fail(direct, lambda i: f"A4={a4[i]:.4g}° is in the direct beam: |A4| < instrument.min_abs_a4 = {a4_min:g}°")
        fail(~np.isfinite(kin.two_theta), lambda i: "scattering triangle does not close")
        return Reach(ok, reasons)

    def resolution(self, hkl, E, r0: bool = False) -> Resolution:
        """The resolution at every point: Popovici's (:mod:`tasai.physics.popovici`) when the config has an
        ``[instrument.geometry]`` section, else Cooper-Nathans' (see the module doc); NaN where unreachable."""
        hkl, E = self._prep(hkl, E)
        n = len(E)
        if self.kinematics_kind == "none":
            return Resolution(np.full((n, 4, 4), np.nan), AXES, np.zeros(n), np.zeros(n),
                              None, np.ones(n, bool))
        ok = self.reachable_mask(hkl, E)
        M = np.full((n, 4, 4), np.nan)
        fp = np.full(n, np.nan)
        fs = np.full(n, np.nan)
        R0 = np.full(n, np.nan) if r0 else None
        idx = np.flatnonzero(ok)
        if len(idx):
            kin = self.kinematics(hkl[idx], E[idx])
            args = (kin.ki, kin.kf, kin.q, kin.theta_m, kin.theta_a, kin.two_theta, kin.phi, self._alpha,
                    self._beta, self._eta, self._eta_s, self._eta_sv)
            if self.geometry is not None:
                from tasai.physics.popovici import popovici
                Mi, cov_e, R0i = popovici(*args, self.geometry, want_r0=r0)
            else:
                Mi, cov_e, R0i = cooper_nathans(*args, want_r0=r0)
            M[idx] = Mi
            fp[idx] = FWHM * np.sqrt(cov_e)
            fs[idx] = FWHM / np.sqrt(Mi[:, 2, 2])
            if r0:
                R0[idx] = R0i
        return Resolution(M, AXES, fp, fs, R0, ok)

    def reachable_mask(self, hkl, E) -> np.ndarray:
        """Like :meth:`reachable` but only the boolean mask (no reason strings), fast."""
        hkl, E = self._prep(hkl, E)
        lo, hi = self.e_limits
        ok = (E >= lo) & (E <= hi)
        if self.kinematics_kind == "none":
            return ok
        kin = self.kinematics(hkl, E)
        with np.errstate(invalid="ignore"):
            ok &= np.isfinite(kin.theta_m) & np.isfinite(kin.theta_a) & np.isfinite(kin.two_theta)
            ok &= np.abs(kin.q_frame[:, 2]) <= _PLANE_TOL
            ok &= (kin.q >= np.abs(kin.ki - kin.kf) - 1e-9) & (kin.q <= kin.ki + kin.kf + 1e-9)
            ang = self._angles_from(kin)
            for m in MOTORS:
                lo_m, hi_m = self.limits[m]
                ok &= (ang[m] >= lo_m - 1e-9) & (ang[m] <= hi_m + 1e-9)
            ok &= np.abs(ang["a4"]) >= self.min_abs_a4 - 1e-9
        return ok

    def sigma_e(self, hkl, E) -> np.ndarray:
        """Gaussian sigma (meV) of the projected energy resolution (0 for kinematics='none'); NaN where unreachable."""
        r = self.resolution(hkl, E)
        return np.where(r.ok, r.fwhm_e_projected / FWHM, np.nan)

    # ----------------------------------------------------------------------------------- motors

    def move_time(self, start: Position, hkl, E) -> np.ndarray:
        hkl, E = self._prep(hkl, E)
        s_hkl = np.broadcast_to(np.array([start.h, start.k, start.l], float), hkl.shape)
        s_E = np.full(len(E), float(start.E))
        return self._move_pairs(s_hkl, s_E, hkl, E)

    def path_move_times(self, start: Position, hkl, E) -> np.ndarray:
        """Seconds for each leg start -> p0 -> p1 -> ... (N,), vectorised over legs."""
        hkl, E = self._prep(hkl, E)
        if len(E) == 0:
            return np.zeros(0)
        s_hkl = np.vstack([[start.h, start.k, start.l], hkl[:-1]])
        s_E = np.concatenate([[float(start.E)], E[:-1]])
        return self._move_pairs(s_hkl, s_E, hkl, E)

    def _move_pairs(self, s_hkl, s_E, hkl, E) -> np.ndarray:
        mc = self.motors
        if mc.model == "simple" or self.kinematics_kind == "none":
            d = hkl - s_hkl
            if self.cut_direction is not None:
                dH = np.linalg.norm(d, axis=1) / np.linalg.norm(self.cut_direction)
            else:
                dH = np.max(np.abs(d), axis=1)
            return np.maximum(dH / mc.v_h, np.abs(E - s_E) / mc.v_e) + mc.overhead
        a0 = self._angles_from(self.kinematics(s_hkl, s_E, clip=True))
        a1 = self._angles_from(self.kinematics(hkl, E))
        tmax = np.zeros(len(E))
        nmove = np.zeros(len(E))
        for m in MOTORS:
            dist = np.abs(a1[m] - a0[m])
            if m == "a3":
                dist = np.minimum(dist, 360.0 - dist) if self.limits["a3"][1] - self.limits["a3"][0] >= 360 else dist
            dist = np.nan_to_num(dist, nan=0.0)
            v = mc.speeds[m]
            acc = mc.accel.get(m)
            if acc is None:
                t = dist / v
            else:
                t = np.where(dist >= v * v / acc, dist / v + v / acc, 2 * np.sqrt(dist / acc))
            tmax = np.maximum(tmax, t)
            nmove += dist > 1e-9
        out = tmax + mc.settle * nmove + mc.angle_overhead
        return np.where(np.isfinite(a1["a4"]) & np.isfinite(a1["a1"]) & np.isfinite(a1["a5"]), out, np.inf)

    def describe(self) -> dict:
        c = self.config
        return {"fixed": c.fixed, "efixed": c.efixed, "mono_d": c.mono_d, "ana_d": c.ana_d,
                "mosaic": [c.mono_mosaic, c.sample_mosaic, c.ana_mosaic], "hcol": list(c.hcol),
                "vcol": list(c.vcol), "senses": list(c.senses), "lattice": list(c.lattice),
                "orient1": list(c.orient1), "orient2": list(c.orient2), "motors": c.motors.model, "min_abs_a4": c.min_abs_a4,
                "kinematics": c.kinematics, "axes": list(AXES),
                "resolution_method": self.resolution_method if c.kinematics == "tas" else None,
                "geometry": c.geometry.model_dump() if c.geometry is not None else None}


# ---------------------------------------------------------------------------------------------- CN core


def _inv2(a, b, d):
    """Inverse of the symmetric 2x2 [[a, b], [b, d]] (arrays): (ia, ib, id, det)."""
    det = a * d - b * b
    return d / det, -b / det, a / det, det


def cooper_nathans(ki, kf, q, theta_m, theta_a, two_theta, phi, alpha, beta, eta, eta_s, eta_sv,
                   want_r0: bool = False):
    """Vectorised Cooper-Nathans matrices for N points (all angles in rad, widths as Gaussian sigmas).

    Path variables: alpha_0..alpha_3 (horizontal) and beta_0..beta_3 (vertical), collimator weights
    ``G = diag(1/alpha^2, 1/beta^2)``; mosaic weights for the block rotations ``C x``: mono in plane
    ``(a0 + a1)/2``, mono tilt ``(b0 - b1)/(2 sin th_M)``, analyser ``(a2 + a3)/2``, ``(b2 - b3)/(2 sin th_A)``.
    ``W = G + C^T F C`` separates into four 2x2 blocks (mono/analyser x horizontal/vertical), so k_i and k_f
    are uncorrelated and their covariances follow in closed form from the 2x2 inverses:

    * k_i: longitudinal ``(ki / (2 tan th_M)) (a0 - a1)`` (Bragg's law), transverse ``ki a1``, vertical ``ki b1``;
    * k_f: longitudinal ``(kf / (2 tan th_A)) (a2 - a3)``, transverse ``kf a2``, vertical ``kf b2``.

    Returns ``(M, var_E, R0)``: ``M`` (N, 4, 4) in (Qx, Qy, E, Qz) with Qx along Q, the projected energy
    variance (M^-1)_EE (N,), and R0 (N,) or None."""
    n = len(ki)
    a0, a1, a2, a3 = (1.0 / alpha ** 2)
    b0, b1, b2, b3 = (1.0 / beta ** 2)
    fm, fmv, fa, fav = (1.0 / eta ** 2)
    # horizontal blocks (constant): mono (a0, a1) and analyser (a2, a3)
    pm = _inv2(a0 + fm / 4, fm / 4, a1 + fm / 4)
    pa = _inv2(a2 + fa / 4, fa / 4, a3 + fa / 4)
    # vertical blocks (depend on the Bragg angles)
    sm2 = fmv / (4 * np.sin(theta_m) ** 2)
    sa2 = fav / (4 * np.sin(theta_a) ** 2)
    vm = _inv2(b0 + sm2, -sm2, b1 + sm2)
    va = _inv2(b2 + sa2, -sa2, b3 + sa2)
    # k_i covariance (longitudinal, transverse), and k_f
    gm = ki / (2 * np.tan(theta_m))
    ki_ll = gm ** 2 * (pm[0] - 2 * pm[1] + pm[2])
    ki_lt = gm * ki * (pm[1] - pm[2])
    ki_tt = ki ** 2 * pm[2]
    ga = kf / (2 * np.tan(theta_a))
    kf_ll = ga ** 2 * (pa[0] - 2 * pa[1] + pa[2])
    kf_lt = ga * kf * (pa[0] - pa[1])
    kf_tt = kf ** 2 * pa[0]
    var_z = ki ** 2 * vm[2] + kf ** 2 * va[0]
    # (Qx, Qy, E) rows: Q = k_i - k_f with k_i at angle -phi and k_f at -(phi - 2theta) from Q
    cp, sp = np.cos(phi), np.sin(phi)
    c2, s2 = np.cos(phi - two_theta), np.sin(phi - two_theta)
    Bi = np.empty((n, 3, 2))
    Bi[:, 0, 0], Bi[:, 0, 1] = cp, sp
    Bi[:, 1, 0], Bi[:, 1, 1] = -sp, cp
    Bi[:, 2, 0], Bi[:, 2, 1] = 2 * HBAR2_2M * ki, 0.0
    Bf = np.empty((n, 3, 2))
    Bf[:, 0, 0], Bf[:, 0, 1] = -c2, -s2
    Bf[:, 1, 0], Bf[:, 1, 1] = s2, -c2
    Bf[:, 2, 0], Bf[:, 2, 1] = -2 * HBAR2_2M * kf, 0.0
    Ki = np.empty((n, 2, 2))
    Ki[:, 0, 0], Ki[:, 0, 1], Ki[:, 1, 0], Ki[:, 1, 1] = ki_ll, ki_lt, ki_lt, ki_tt
    Kf = np.empty((n, 2, 2))
    Kf[:, 0, 0], Kf[:, 0, 1], Kf[:, 1, 0], Kf[:, 1, 1] = kf_ll, kf_lt, kf_lt, kf_tt
    cov3 = Bi @ Ki @ np.swapaxes(Bi, 1, 2) + Bf @ Kf @ np.swapaxes(Bf, 1, 2)
    det0 = np.linalg.det(cov3) * var_z if want_r0 else None
    cov3[:, 1, 1] += (q * eta_s) ** 2          # sample mosaic: rotation of Q in plane
    vz = var_z + (q * eta_sv) ** 2             # and out of plane
    M3 = np.linalg.inv(cov3)
    M = np.zeros((n, 4, 4))
    M[:, :3, :3] = 0.5 * (M3 + np.swapaxes(M3, 1, 2))
    M[:, 3, 3] = 1.0 / vz
    R0 = None
    if want_r0:
        detF = fm * fmv * fa * fav
        detW = pm[3] * pa[3] * vm[3] * va[3]
        rm = ki ** 3 / np.tan(theta_m)
        ra = kf ** 3 / np.tan(theta_a)
        r0 = rm * ra * (2 * np.pi) ** 4 / (64 * np.pi ** 2 * np.sin(theta_m) * np.sin(theta_a)) * np.sqrt(detF / detW)
        # monitor correction: the monitor sees the monochromator variables (a0, a1, b0, b1) only
        rmon = rm * (2 * np.pi) ** 2 / (8 * np.pi * np.sin(theta_m)) * np.sqrt(fm * fmv / (pm[3] * vm[3]))
        r0 = r0 / rmon * ki
        r0 = r0 / (2 * np.pi) ** 2 / np.sqrt(det0)          # Chesser-Axe: sqrt(det M) before the sample mosaic
        r0 = r0 * kf / ki
        det1 = np.linalg.det(cov3) * vz
        R0 = np.abs(r0 * np.sqrt(det0 / det1))              # sample mosaic: volume-preserving
    return M, cov3[:, 2, 2].copy(), R0


def model_from_config(config: InstrumentConfig, window=None) -> TASModel:
    """The TAS model for an experiment; with a window, simple-model ΔH is measured along its cut."""
    return TASModel(config, cut_direction=None if window is None else window.direction)
