"""Analytic forward models: closed-form spin-wave dispersions and spectral weights, vectorised over points.

Every model maps parameters and (N, 3) points ``hkl`` (r.l.u.) to :class:`tasai.physics.backend.Modes`.  Bose factor,
form factor, amplitude, background and the instrument's energy resolution are added by
:class:`tasai.physics.observation.ObservationModel`; the weights below are what multiplies an *area-normalised* line
shape there.

Conventions (each model's ``conventions`` string repeats the part that concerns it)
----------------------------------------------------------------------------------------------------------
* **Heisenberg signs.**  ``fm_square`` / ``bilayer_fm`` / ``mono_fm``: H = -J sum_<ij> S_i.S_j, so J > 0 is
  ferromagnetic (paper section 3.6).  ``afm_square``: H = +J1 sum_NN S_i.S_j + J2 sum_NNN S_i.S_j, J > 0
  antiferromagnetic.  Each bond counted once.
* **Single-ion gap.**  -D sum (S^z)^2 with D > 0 easy axis enters as the renormalised LSWT shift D(2S-1)
  (it vanishes at S = 1/2), not the plain LSWT 2SD.  PySpinW gives the same numbers with a = -D(1-1/(2S)).
* **Weights.**
  - ``fm_square``: one mode, weight 1 for Q in the HK0 plane (= S_perp / (S/2), the LSWT transverse
    correlation of a moment along c).  With ``lattice=(a, b, c)`` the out-of-plane polarisation factor
    (1 + Qz^2/Q^2) is included, so the weight is exactly S_perp/(S/2) everywhere (at Q = 0 exactly, where
    the direction of Q is undefined, the factor is taken as 1; pyspinw reports 2 there).
  - ``afm_square``: one (doubly degenerate) mode, weight = LSWT S_perp per spin summed over the E > 0
    modes, (S/2)(A_Q - B_Q)/omega with Q absolute (times (1 + Qz^2/Q^2) when ``lattice`` is given).  This is
    the same number PySpinW returns (``intensity_unit='spin'``) in a commensurate 2x2 supercell.  The paper
    writes B_q = 4 S J1 gamma1(q) with q measured from Q_AF; because gamma1(Q_AF + q) = -gamma1(q),
    (A + B_q) = (A - B_Q): the reference code's (A + B)/omega is the same shape without the S/2 factor.
    (So amplitude 100 here is 1.25x the reference code's I0 = 100 at S = 5/2.)
  - ``bilayer_fm`` / ``mono_fm`` / ``ghost_*``: the reference code uses an *unnormalised* Lorentzian
    A*gamma/((E-E0)^2+gamma^2) (peak A/gamma).  The weights here carry the factor pi so that the
    observation model's area-normalised Lorentzian reproduces those intensities exactly:
    bilayer w_ac = pi cos^2(pi z_bi L), w_op = pi sin^2(pi z_bi L); ghost w_ac = pi, w_op = pi * w_op.
    With amplitude = 100 and background = 0.1 (resolution 'none') the observed intensity is the notes'.
  - trap: Gaussian line shapes whose *peak* heights are ridge_amp and pocket_amp (weights carry
    sigma*sqrt(2 pi)); use amplitude = 1, background = 0.3.
  - blind scenarios: area-normalised Lorentzian A*gamma/(x^2+gamma^2)/pi, so the weight is A (the first
    branch's A is the observation amplitude; ``blind_two_branches`` takes A2 relative to it).

Goldstone points and the regularisation of ``afm_square``
----------------------------------------------------------
With D = 0 the AFM spectrum is gapless at Q_AF-equivalent points (H = 0.5, 1.5 on (H,H,0)) where the
LSWT weight diverges like 1/|q|, and at nuclear zone centres (H = 1.0) where it vanishes like |q|.  The
integrable 1/|q| singularity is regularised by the Q resolution: the weight's denominator is
omega_eff = max(omega, omega_min) with omega_min = v * q_res / 2, v = 2 pi S sqrt(8 J1 (J1 - 2 J2)) meV/r.l.u.
the spin-wave velocity of the gapless cone.  For a linear cone, the mean of 1/|q| over a disc of radius
q_res equals 1/(q_res/2), so at the singular point the regularised weight equals the LSWT weight averaged
over a resolution-sized disc (default q_res = 0.01 r.l.u., about 0.016 1/A at a = 4 A, a typical thermal
TAS Q width).  The floor only acts where omega < omega_min, i.e. within q_res/2 of a gapless point; gapped
models with a gap above omega_min (the pilot truth: gap 1.416 meV vs omega_min 0.23 meV) are untouched.
Energies are computed as sqrt((A-B)(A+B)) clamped at 0 and the weight as (A-B)/omega_eff, so zone centres
give 0 rather than 0/0.  No penalties, no NaN.

Unstable parameters
-------------------
``check_params`` (used for config validation) raises :class:`tasai.errors.ConfigError` naming the parameter
when the assumed ordered state is not stable (AFM: J1 <= 0, J2 >= J1/2 or D < 0; FM: J1 < 0, J1 + 2 J2 < 0
or D(2S-1) < 0).  Inside fits, :meth:`modes` does not raise for these: it returns finite energies and
*zero weight* (the assumed ground state does not exist, so it scatters nothing).  Values outside a
parameter's domain (S <= 0, negative widths or amplitudes) always raise.
"""
from __future__ import annotations

from abc import abstractmethod

from typing import Any, Mapping, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import as_hkl, BackendSpec, ConfigError, did_you_mean, ForwardModel, hookimpl, Modes

TWO_PI = 2.0 * np.pi
SQRT_2PI = np.sqrt(2.0 * np.pi)


class AnalyticOptions(BaseModel):
    """Options of the analytic backend (each applies only to the models listed in its description)."""
    model_config = ConfigDict(extra="forbid")
    description: Any = Field(default=None, description="not taken: the analytic backend refuses a magnet "
                                                        "description with the reason (use pyspinw)")
    lattice: tuple[float, float, float] | None = Field(
        default=None, description="fm_square, afm_square: a, b, c (A) to include the polarisation factor "
                                  "1 + Qz^2/Q^2 of moments along c; None = Q in the HK0 plane")
    q_res: float | None = Field(default=None, gt=0, le=0.5,
                                description="afm_square: Q-resolution radius (r.l.u.) of the Goldstone "
                                            "regularisation; default 0.01")
    gamma: float | None = Field(default=None, ge=0, description="bilayer_fm, mono_fm: Lorentzian HWHM (meV) "
                                                                "of both modes; None = observation linewidth")
    ridge_e0: float | None = Field(default=None, description="trap: ridge energy at h = 0 (default 0.18)")
    ridge_slope: float | None = Field(default=None, description="trap: ridge slope dE/dh (default 0.55)")
    ridge_sigma: float | None = Field(default=None, gt=0, description="trap: ridge Gaussian sigma (default 0.05)")
    pocket_h: float | None = Field(default=None, description="trap: pocket centre h (default 0.30)")
    pocket_e: float | None = Field(default=None, description="trap: pocket centre E (default 0.75)")
    pocket_sigma_h: float | None = Field(default=None, gt=0, description="trap: pocket sigma in h (default 0.06)")
    pocket_sigma_e: float | None = Field(default=None, gt=0, description="trap: pocket sigma in E (default 0.04)")


def _cos(hkl: np.ndarray, col: int) -> np.ndarray:
    return np.cos(TWO_PI * hkl[:, col])


def _polarisation(hkl: np.ndarray, lattice) -> np.ndarray | float:
    """1 + Qz^2/Q^2 for moments along c (spin fluctuations in the ab plane); 1 without a lattice."""
    if lattice is None:
        return 1.0
    a, b, c = lattice
    qx, qy, qz = hkl[:, 0] / a, hkl[:, 1] / b, hkl[:, 2] / c
    q2 = qx * qx + qy * qy + qz * qz
    with np.errstate(invalid="ignore", divide="ignore"):
        f = np.where(q2 > 0, qz * qz / np.where(q2 > 0, q2, 1.0), 0.0)
    return 1.0 + f


class AnalyticModel(ForwardModel):
    """Common machinery: parameter lookup, domain checks, stability checks."""

    #: parameter -> (predicate on the value, what is allowed): violations always raise ConfigError
    domain: dict = {}
    summary: str = ""

    def __init__(self, **options):
        self.options = options

    # ---- parameters
    def _values(self, params: Mapping[str, float], where: str = "params") -> dict[str, float]:
        try:
            p = {n: float(params[n]) for n in self.param_names}
        except KeyError:
            missing = [n for n in self.param_names if n not in params]
            raise ConfigError(where, f"model {self.name!r} needs parameters {missing}; it takes "
                                     f"{list(self.param_names)}") from None
        for n, (ok, allowed) in self.domain.items():
            if not np.isfinite(p[n]) or not ok(p[n]):
                raise ConfigError(f"{where}.{n}", f"{n} = {p[n]!r} is not allowed for model {self.name!r}: "
                                                  f"must be {allowed}", value=p[n])
        return p

    def stability_error(self, p: Mapping[str, float]) -> tuple[str, str] | None:
        """(parameter, reason) when the assumed ordered state is unstable, else None."""
        return None

    def check_params(self, params: Mapping[str, float], where: str = "params") -> dict[str, float]:
        out = super().check_params(params, where)
        self._values(out, where)
        bad = self.stability_error(out)
        if bad is not None:
            raise ConfigError(f"{where}.{bad[0]}", bad[1], value=out[bad[0]])
        return out

    def modes(self, params: Mapping[str, float], hkl) -> Modes:
        return self._modes(self._values(params), as_hkl(hkl))

    @abstractmethod
    def _modes(self, p: dict[str, float], hkl: np.ndarray) -> Modes:
        """Modes for validated parameter values ``p`` at points ``hkl`` (each model implements it)."""


_POS = (lambda v: v > 0, "> 0")
_NONNEG = (lambda v: v >= 0, ">= 0")


# ---------------------------------------------------------------------------------------------- square FM


class FMSquare(AnalyticModel):
    name = "fm_square"
    param_names = ("J1", "J2", "D", "S")
    domain = {"S": _POS}
    summary = "square-lattice FM J1-J2-D (paper section 3.6), any (h, k)"
    conventions = ("H = -J1 sum_NN S.S - J2 sum_NNN S.S - D sum (Sz)^2, J > 0 ferromagnetic; "
                   "omega = 2S[J1(2 - cos2pi h - cos2pi k) + J2(2 - 2 cos2pi h cos2pi k)] + D(2S-1); "
                   "one mode, weight 1 in the HK0 plane (= S_perp/(S/2)); zero weight if the FM state is "
                   "unstable (J1 < 0, J1 + 2 J2 < 0 or D(2S-1) < 0)")

    def stability_error(self, p):
        if p["J1"] < 0:
            return "J1", f"J1 = {p['J1']} < 0: the ferromagnetic state is unstable (need J1 >= 0)"
        if p["J1"] + 2 * p["J2"] < 0:
            return "J2", (f"J2 = {p['J2']} < -J1/2 = {-p['J1'] / 2}: the ferromagnetic state is unstable "
                          f"(need J1 + 2 J2 >= 0)")
        if p["D"] * (2 * p["S"] - 1) < 0:
            return "D", f"D = {p['D']}: D(2S-1) < 0 is easy-plane, the moment along c is unstable (need D >= 0)"
        return None

    @staticmethod
    def _terms(hkl):
        ch, ck = _cos(hkl, 0), _cos(hkl, 1)
        return 2.0 - ch - ck, 2.0 - 2.0 * ch * ck

    def _modes(self, p, hkl):
        t1, t2 = self._terms(hkl)
        S = p["S"]
        e = 2 * S * (p["J1"] * t1 + p["J2"] * t2) + p["D"] * (2 * S - 1)
        stable = self.stability_error(p) is None
        w = np.broadcast_to(_polarisation(hkl, self.options.get("lattice")) * float(stable), e.shape)
        return Modes(e[:, None], np.array(w, float)[:, None])

    def mode_gradients(self, params, hkl, names: Sequence[str] | None = None, rel_step: float = 1e-5):
        """Analytic: d omega/dJ1 = 2S t1, d/dJ2 = 2S t2, d/dD = 2S-1, d/dS = 2(J1 t1 + J2 t2) + 2D; weights
        do not depend on the parameters (piecewise constant)."""
        p = self._values(params)
        hkl = as_hkl(hkl)
        t1, t2 = self._terms(hkl)
        S = p["S"]
        dE = {"J1": 2 * S * t1, "J2": 2 * S * t2, "D": np.full(len(hkl), 2 * S - 1.0),
              "S": 2 * (p["J1"] * t1 + p["J2"] * t2) + 2 * p["D"]}
        zero = np.zeros((len(hkl), 1))
        return {n: (dE[n][:, None], zero.copy()) for n in (names or self.param_names)}


# ---------------------------------------------------------------------------------------------- square AFM


class AFMSquare(AnalyticModel):
    name = "afm_square"
    param_names = ("J1", "J2", "D", "S")
    domain = {"S": _POS}
    summary = "square-lattice Neel AFM J1-J2-D about Q_AF = (1/2, 1/2, 0) (paper section 3.6)"
    conventions = ("H = J1 sum_NN S.S + J2 sum_NNN S.S - D sum (Sz)^2, J > 0 antiferromagnetic; "
                   "A = 4SJ1 - 4SJ2(1 - g2) + D(2S-1), B = 4SJ1 g1 with g1, g2 of absolute Q "
                   "(= -B_q of the paper, q from Q_AF), omega = sqrt(A^2 - B^2); weight = S_perp per spin "
                   "= (S/2)(A - B)/max(omega, omega_min), omega_min = v q_res/2 (Goldstone regularisation, "
                   "see module docs); zero weight if Neel-unstable (J1 <= 0, J2 >= J1/2, D < 0)")

    def stability_error(self, p):
        if p["J1"] <= 0:
            return "J1", f"J1 = {p['J1']} <= 0: the Neel state needs antiferromagnetic J1 > 0"
        if p["J2"] >= p["J1"] / 2:
            return "J2", (f"J2 = {p['J2']} >= J1/2 = {p['J1'] / 2}: the Neel state is unstable "
                          f"(need J2 < J1/2)")
        if p["D"] < 0:
            return "D", f"D = {p['D']} < 0: easy-plane anisotropy, the Neel state along c is unstable (need D >= 0)"
        return None

    @property
    def q_res(self) -> float:
        q = self.options.get("q_res")
        return 0.01 if q is None else float(q)

    @staticmethod
    def _gammas(hkl):
        ch, ck = _cos(hkl, 0), _cos(hkl, 1)
        return 0.5 * (ch + ck), ch * ck

    def _core(self, p, hkl):
        S, J1, J2, D = p["S"], p["J1"], p["J2"], p["D"]
        g1, g2 = self._gammas(hkl)
        A = 4 * S * J1 - 4 * S * J2 * (1 - g2) + D * (2 * S - 1)
        B = 4 * S * J1 * g1
        x, y = A - B, A + B
        om = np.sqrt(np.maximum(x * y, 0.0))
        vv = 8 * J1 * (J1 - 2 * J2)
        v = TWO_PI * S * np.sqrt(max(vv, 0.0))
        om_min = v * self.q_res / 2
        return g1, g2, A, B, x, y, om, v, vv, om_min

    def _modes(self, p, hkl):
        g1, g2, A, B, x, y, om, v, vv, om_min = self._core(p, hkl)
        stable = self.stability_error(p) is None
        if not stable:
            return Modes(om[:, None], np.zeros((len(hkl), 1)))
        den = np.maximum(om, om_min)
        pol = _polarisation(hkl, self.options.get("lattice"))
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.where(den > 0, 0.5 * p["S"] * np.maximum(x, 0.0) / np.where(den > 0, den, 1.0), 0.0) * pol
        return Modes(om[:, None], w[:, None])

    def mode_gradients(self, params, hkl, names: Sequence[str] | None = None, rel_step: float = 1e-5):
        """Analytic derivatives of omega = sqrt(A^2-B^2) and w = (S/2)(A-B)/max(omega, omega_min).

        At exact Goldstone points (omega = 0) d omega/dp is set to 0 (the true derivative is singular);
        for Neel-unstable parameters everything is 0 (weight identically 0)."""
        p = self._values(params)
        hkl = as_hkl(hkl)
        names = list(names or self.param_names)
        S, J1, J2, D = p["S"], p["J1"], p["J2"], p["D"]
        g1, g2, A, B, x, y, om, v, vv, om_min = self._core(p, hkl)
        n = len(hkl)
        if self.stability_error(p) is not None:
            return {k: (np.zeros((n, 1)), np.zeros((n, 1))) for k in names}
        dA = {"J1": np.full(n, 4 * S), "J2": -4 * S * (1 - g2), "D": np.full(n, 2 * S - 1.0),
              "S": 4 * J1 - 4 * J2 * (1 - g2) + 2 * D}
        dB = {"J1": 4 * S * g1, "J2": np.zeros(n), "D": np.zeros(n), "S": 4 * J1 * g1}
        # omega_min = pi S q_res sqrt(vv), vv = 8 J1 (J1 - 2 J2)
        sq = np.sqrt(max(vv, 0.0))
        c = np.pi * self.q_res
        if sq > 0:
            dmin = {"J1": c * S * (8 * (2 * J1 - 2 * J2)) / (2 * sq), "J2": c * S * (-16 * J1) / (2 * sq),
                    "D": 0.0, "S": c * sq}
        else:
            dmin = {"J1": 0.0, "J2": 0.0, "D": 0.0, "S": 0.0}
        floored = om < om_min
        den = np.maximum(om, om_min)
        pol = _polarisation(hkl, self.options.get("lattice"))
        safe_om = np.where(om > 0, om, 1.0)
        out = {}
        for k in names:
            dom = np.where(om > 0, (A * dA[k] - B * dB[k]) / safe_om, 0.0)
            dden = np.where(floored, dmin[k], dom)
            dx = dA[k] - dB[k]
            dS = 1.0 if k == "S" else 0.0
            with np.errstate(invalid="ignore", divide="ignore"):
                sden = np.where(den > 0, den, 1.0)
                dw = np.where(den > 0, 0.5 * dS * x / sden + 0.5 * S * (dx / sden - x * dden / sden ** 2), 0.0)
            out[k] = (dom[:, None], (dw * pol)[:, None])
        return out


# ---------------------------------------------------------------------------------------------- bilayer FM


def _omega_mono(p, hkl):
    S = p["S"]
    return 2 * p["J_par"] * S * (2 - _cos(hkl, 0) - _cos(hkl, 1)) + p["D"] * (2 * S - 1)


class BilayerFM(AnalyticModel):
    name = "bilayer_fm"
    param_names = ("J_par", "J_perp", "D", "S", "z_bi", "z_perp")
    domain = {"S": _POS}
    summary = "square FM bilayer: acoustic + optic modes (notes section 3.3)"
    conventions = ("J > 0 ferromagnetic; omega_ac = 2 J_par S (2 - cos2pi h - cos2pi k) + D(2S-1), "
                   "omega_op = omega_ac + 2 z_perp S J_perp; weights pi cos^2(pi z_bi l), pi sin^2(pi z_bi l) "
                   "(pi: the reference's unnormalised Lorentzian, see module docs); widths = option gamma")

    def _widths(self, n, m):
        g = self.options.get("gamma")
        return None if g is None else np.full((n, m), float(g))

    def _modes(self, p, hkl):
        e_ac = _omega_mono(p, hkl)
        e_op = e_ac + 2 * p["z_perp"] * p["S"] * p["J_perp"]
        phi = np.pi * p["z_bi"] * hkl[:, 2]
        c2 = np.cos(phi) ** 2
        return Modes(np.stack([e_ac, e_op], 1), np.pi * np.stack([c2, 1 - c2], 1), self._widths(len(hkl), 2),
                     "lorentzian")


class MonoFM(BilayerFM):
    name = "mono_fm"
    param_names = ("J_par", "D", "S", "z_bi")
    summary = "single-branch comparator of bilayer_fm with the same acoustic weight (notes section 3.3)"
    conventions = ("J > 0 ferromagnetic; omega = 2 J_par S (2 - cos2pi h - cos2pi k) + D(2S-1); weight "
                   "pi cos^2(pi z_bi l); widths = option gamma")

    def _modes(self, p, hkl):
        c2 = np.cos(np.pi * p["z_bi"] * hkl[:, 2]) ** 2
        return Modes(_omega_mono(p, hkl)[:, None], np.pi * c2[:, None], self._widths(len(hkl), 1), "lorentzian")


# ---------------------------------------------------------------------------------------------- ghost optic


class GhostOptic(AnalyticModel):
    name = "ghost_optic"
    param_names = ("E_ac", "E_op", "w_op", "gamma")
    domain = {"gamma": _POS, "w_op": _NONNEG}
    summary = "fixed-Q acoustic + weak optic Lorentzians (notes section 3.4)"
    conventions = ("Q-independent; Lorentzians of HWHM gamma at E_ac (weight pi) and E_op (weight pi*w_op): "
                   "with amplitude A the peaks are A/gamma and A*w_op/gamma, the notes' A*gamma/(x^2+gamma^2)")

    def _modes(self, p, hkl):
        n = len(hkl)
        e = np.tile([p["E_ac"], p["E_op"]], (n, 1))
        w = np.tile([np.pi, np.pi * p["w_op"]], (n, 1))
        return Modes(e, w, np.full((n, 2), p["gamma"]), "lorentzian")


class GhostAcoustic(AnalyticModel):
    name = "ghost_acoustic"
    param_names = ("E_ac", "gamma")
    domain = {"gamma": _POS}
    summary = "comparator of ghost_optic without the optic line (w_op = 0)"
    conventions = "Q-independent; one Lorentzian of HWHM gamma at E_ac with weight pi (peak amplitude/gamma)"

    def _modes(self, p, hkl):
        n = len(hkl)
        return Modes(np.full((n, 1), p["E_ac"]), np.full((n, 1), np.pi), np.full((n, 1), p["gamma"]),
                     "lorentzian")


# ---------------------------------------------------------------------------------------------- trap


class TrapRidgePocket(AnalyticModel):
    name = "trap_ridge_pocket"
    param_names = ("offset", "ridge_amp", "pocket_amp")
    domain = {"ridge_amp": _NONNEG, "pocket_amp": _NONNEG}
    summary = "synthetic ridge + pocket (multimodel trap, notes section 3.5); M4/M2/M3 are parameter choices"
    conventions = ("h = first hkl component; ridge: Gaussian in E of sigma 0.05 centred at 0.18 + 0.55 h + offset "
                   "with peak ridge_amp; pocket: Gaussian at (h, E) = (0.30, 0.75), sigma (0.06, 0.04), peak "
                   "pocket_amp; use amplitude 1 and background 0.3 (M4: 0/120/9, M2: 0.001/119.4/9, "
                   "M3: 0.0005/119.9/0)")
    DEFAULTS = {"ridge_e0": 0.18, "ridge_slope": 0.55, "ridge_sigma": 0.05, "pocket_h": 0.30,
                "pocket_e": 0.75, "pocket_sigma_h": 0.06, "pocket_sigma_e": 0.04}

    def _opt(self, k):
        v = self.options.get(k)
        return self.DEFAULTS[k] if v is None else float(v)

    def _modes(self, p, hkl):
        h = hkl[:, 0]
        n = len(h)
        sr, se, sh = self._opt("ridge_sigma"), self._opt("pocket_sigma_e"), self._opt("pocket_sigma_h")
        e_r = self._opt("ridge_e0") + self._opt("ridge_slope") * h + p["offset"]
        w_r = np.full(n, p["ridge_amp"] * sr * SQRT_2PI)
        w_p = p["pocket_amp"] * se * SQRT_2PI * np.exp(-0.5 * ((h - self._opt("pocket_h")) / sh) ** 2)
        e = np.stack([e_r, np.full(n, self._opt("pocket_e"))], 1)
        widths = np.tile([sr, se], (n, 1))
        return Modes(e, np.stack([w_r, w_p], 1), widths, "gaussian")


# ---------------------------------------------------------------------------------------------- blind scenarios


def _one_minus_cos(hkl):
    return 1.0 - _cos(hkl, 0)


class _Blind(AnalyticModel):
    domain = {"gamma": _POS}

    def _one(self, e, gamma, weights=None):
        n = len(e) if e.ndim == 1 else e.shape[0]
        e = e[:, None] if e.ndim == 1 else e
        w = np.ones_like(e) if weights is None else weights
        return Modes(e, w, np.full(e.shape, gamma), "lorentzian")


class BlindSingleBranch(_Blind):
    name = "blind_single_branch"
    param_names = ("J", "D", "gamma")
    summary = "blind benchmark: omega = 2J(1 - cos 2pi H) + D (notes section 3.6)"
    conventions = ("H = first hkl component; area-normalised Lorentzian of HWHM gamma, weight 1 "
                   "(A = observation amplitude)")

    def _modes(self, p, hkl):
        return self._one(2 * p["J"] * _one_minus_cos(hkl) + p["D"], p["gamma"])


class BlindTwoBranches(_Blind):
    name = "blind_two_branches"
    param_names = ("J1", "J2", "D", "A2", "gamma")
    domain = {"gamma": _POS, "A2": _NONNEG}
    summary = "blind benchmark: two branches 2J1(1-cos) + D and 2J2(1-cos) + D + 5 (notes section 3.6)"
    conventions = ("H = first hkl component; area-normalised Lorentzians of HWHM gamma, weights 1 and A2 "
                   "(A2 relative to the first branch; A1 = observation amplitude)")

    def _modes(self, p, hkl):
        t = _one_minus_cos(hkl)
        e = np.stack([2 * p["J1"] * t + p["D"], 2 * p["J2"] * t + p["D"] + 5.0], 1)
        w = np.tile([1.0, p["A2"]], (len(hkl), 1))
        return self._one(e, p["gamma"], w)


class BlindWeakSignal(_Blind):
    name = "blind_weak_signal"
    param_names = ("J", "gamma")
    summary = "blind benchmark: gapless omega = 2J(1 - cos 2pi H), weak (A = 0.1, bkg 0.05 via observation)"
    conventions = "H = first hkl component; area-normalised Lorentzian of HWHM gamma, weight 1"

    def _modes(self, p, hkl):
        return self._one(2 * p["J"] * _one_minus_cos(hkl), p["gamma"])


class BlindSharpFeature(BlindWeakSignal):
    name = "blind_sharp_feature"
    summary = "blind benchmark: omega = 2J(1 - cos 2pi H) with a sharp line (gamma = 0.1)"


class BlindGapMode(_Blind):
    name = "blind_gap_mode"
    param_names = ("J", "Delta", "gamma")
    summary = "blind benchmark: omega = sqrt(Delta^2 + (2J sin pi H)^2) (notes section 3.6)"
    conventions = "H = first hkl component; area-normalised Lorentzian of HWHM gamma, weight 1"

    def _modes(self, p, hkl):
        return self._one(np.sqrt(p["Delta"] ** 2 + (2 * p["J"] * np.sin(np.pi * hkl[:, 0])) ** 2), p["gamma"])


# ---------------------------------------------------------------------------------------------- registration

MODELS: dict[str, type[AnalyticModel]] = {c.name: c for c in (
    FMSquare, AFMSquare, BilayerFM, MonoFM, GhostOptic, GhostAcoustic, TrapRidgePocket, BlindSingleBranch,
    BlindTwoBranches, BlindWeakSignal, BlindSharpFeature, BlindGapMode)}

#: which options each model accepts
MODEL_OPTIONS: dict[str, tuple[str, ...]] = {
    "fm_square": ("lattice",), "afm_square": ("lattice", "q_res"), "bilayer_fm": ("gamma",),
    "mono_fm": ("gamma",), "trap_ridge_pocket": tuple(TrapRidgePocket.DEFAULTS),
}


#: what the analytic backend does not do, said where someone asks it to
NO_DESCRIPTION = ("the analytic backend has closed forms of its built-in models only ({models}); it takes no "
                  "magnet description (no custom cells or bonds, exchange matrices, DM, single-ion tensors, space "
                  "groups, spirals or minimised ground states): use backend = 'pyspinw' for any description, or "
                  "'two_sublattice' for a collinear two-sublattice magnet")


def make(model: str, **options) -> AnalyticModel:
    """Build analytic model ``model``; ``options`` are the backend_options (see :class:`AnalyticOptions`)."""
    if model == "custom" or options.get("description") is not None:
        raise ConfigError("backend_options.description" if options.get("description") is not None else "model",
                          NO_DESCRIPTION.format(models=", ".join(sorted(MODELS))), value=model)
    options.pop("description", None)
    try:
        cls = MODELS[model]
    except KeyError:
        raise ConfigError("model", f"unknown analytic model {model!r};{did_you_mean(model, MODELS)} choose one of "
                                   f"{sorted(MODELS)}",
                          value=model) from None
    given = {k: v for k, v in options.items() if v is not None}
    unknown = [k for k in given if k not in AnalyticOptions.model_fields]
    if unknown:
        raise ConfigError(f"backend_options.{unknown[0]}", f"unknown option for the analytic backend; known: "
                                                         f"{sorted(AnalyticOptions.model_fields)}")
    allowed = MODEL_OPTIONS.get(model, ())
    for k in given:
        if k not in allowed:
            raise ConfigError(f"backend_options.{k}", f"model {model!r} takes no option {k!r}; it takes "
                                                      f"{list(allowed) or 'none'}", value=given[k])
    if "lattice" in given:
        lat = tuple(float(x) for x in given["lattice"])
        if len(lat) != 3 or min(lat) <= 0:
            raise ConfigError("backend_options.lattice", f"need three positive lengths (A), got {given['lattice']!r}")
        given["lattice"] = lat
    return cls(**given)


@hookimpl
def tasai_forward_backends():
    yield BackendSpec(name="analytic", factory=make, options=AnalyticOptions,
                      summary="closed-form spin-wave models (square FM/AFM, bilayer, ghost-optic, trap, blind)",
                      models=tuple(MODELS))
