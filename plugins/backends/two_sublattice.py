"""``two_sublattice``: closed-form linear spin-wave theory of a collinear two-sublattice magnet, from a magnet
description.

``backend = "two_sublattice"``, ``model = "custom"``, ``backend_options.description`` = the same magnet
description the ``pyspinw`` and ``sunny`` backends take (:class:`tasai.api.MagnetDescription`): switching a
candidate between this backend and PySpinW is one key.  It handles exactly the magnets whose ordered state has
two sublattices with opposite moments and no supercell (``propagation`` absent or zero): e.g. an A-type
antiferromagnet such as MnTe (Mn on (0, 0, 0) and (0, 0, 1/2), ferromagnetic planes stacked antiferro-
magnetically), or any k = 0 two-site Néel state.  Anything else is refused with the reason (use ``pyspinw``).

Why: the replay benchmark fits thousands of recorded points many times over; PySpinW takes ~0.1 s per parameter
set for 1000 points, this backend ~1 ms, with the same numbers (``tests/test_two_sublattice.py`` checks energies
and weights against PySpinW).

Theory (H = sum_bonds J S_i.S_j - sum_i D (n.S_i)^2, J > 0 antiferromagnetic, every bond once; the gap
convention D(2S-1) of tasai, i.e. the plain-LSWT D scaled by 1 - 1/(2S), as the pyspinw backend passes it).
With J_AA(q) = sum over the same-sublattice neighbours of one site of J exp(2 pi i q.delta) (equal for both
sublattices, checked) and J_AB(q) the same over the other sublattice (delta = the real bond vector, basis
positions included), a = J_AB(0) - J_AA(0) + J_AA(q), b = |J_AB(q)|, cos phi = Re J_AB(q) / b, and K the
anisotropy energy of a transverse deviation (K = -D_eff for an axis n perpendicular to the moments, i.e.
easy-plane D < 0 gives K > 0 along n; an axis along the moments adds D_eff to both transverse directions):

    omega_1 = S sqrt((a + b)(a - b + 2 K_v) + ...)       (in-phase u, out-of-phase v)
    omega_2 = S sqrt((a - b)(a + b + 2 K_v) + ...)       (out-of-phase u, in-phase v)

(u = the transverse direction perpendicular to n, v = along n; the general forms with K_u, K_v are in
:func:`_modes`).  Each mode is a harmonic pair of conjugate sublattice sums, so its T = 0 one-magnon weight is
the pair's ground-state variance; the neutron sees the sum over both sites with the basis phase, which weights
the in-phase sum by (1 + cos phi)/2 and the out-of-phase one by (1 - cos phi)/2.  Weight = S_perp per spin
(pyspinw ``intensity_unit='spin'``): 1/2 sum over u, v of (1 - (Q_hat.e)^2) <|delta_e|^2>.  The description's
``omega_floor`` caps a Goldstone mode's 1/omega (:meth:`MagnetDescription.lswt_weights`).

Options beyond the description:

* ``domains`` (default 1): average the polarisation factor over this many magnetic domains rotated by 360/n
  degrees about ``domain_axis`` (default c): ``domains = 3`` for the three in-plane domains of a hexagonal
  easy-plane magnet.  PySpinW computes one domain; ``domains = 1`` is what the test compares.
* ``linewidth`` (default None): the name of an extra fitted parameter, the magnons' intrinsic Lorentzian HWHM
  (meV), returned as the modes' widths (so the observation model convolves it with the resolution).

Directions (moments, anisotropy axes) are Cartesian with x along a and z along c (SpinW's convention), |Q| and
Q_hat from the cell's reciprocal metric.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (as_hkl, BackendSpec, ConfigError, ForwardModel, hookimpl, MagnetDescription, Modes,
                       parse_magnet_description)

TWO_PI = 2.0 * np.pi


class TwoSublatticeOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    description: dict | str | None = Field(default=None, description="the magnet description (a table or a "
                                                                     ".toml/.py file path)")
    domains: int = Field(default=1, ge=1, le=12, description="magnetic domains rotated by 360/n degrees about "
                                                              "domain_axis, averaged")
    domain_axis: tuple[float, float, float] = Field(default=(0.0, 0.0, 1.0), description="Cartesian axis of "
                                                                                           "the domain rotation")
    q_res: float | None = Field(default=None, gt=0, le=1.0, description="A^-1: Goldstone regularisation radius; "
                                "the weight's 1/omega is capped at the gapless mode's energy q_res/2 from the zone "
                                "centre (averaged over x, y, z), the mean of 1/|q| over a resolution-sized ball")
    linewidth: str | None = Field(default=None, description="name of an extra parameter: the intrinsic "
                                                            "Lorentzian HWHM (meV) of both modes")


def _cell_vectors(lattice) -> tuple[np.ndarray, np.ndarray]:
    """Direct (rows a, b, c) and reciprocal (rows a*, b*, c*, with 2 pi) Cartesian vectors, x along a, z along c."""
    a, b, c = (float(x) for x in lattice[:3])
    al, be, ga = (np.radians(float(x)) for x in (tuple(lattice[3:]) or (90.0, 90.0, 90.0)))
    av = np.array([a, 0.0, 0.0])
    bv = np.array([b * np.cos(ga), b * np.sin(ga), 0.0])
    cx = c * np.cos(be)
    cy = c * (np.cos(al) - np.cos(be) * np.cos(ga)) / np.sin(ga)
    cv = np.array([cx, cy, np.sqrt(max(c * c - cx * cx - cy * cy, 0.0))])
    direct = np.stack([av, bv, cv])
    recip = TWO_PI * np.linalg.inv(direct).T
    return direct, recip


class TwoSublatticeModel(ForwardModel):
    """Closed-form LSWT of a collinear two-sublattice magnet (see the module doc)."""

    def __init__(self, description: MagnetDescription, domains: int = 1, domain_axis=(0.0, 0.0, 1.0),
                 linewidth: str | None = None, q_res: float | None = None):
        d = description
        self.desc = d
        self.name = "custom"
        if d.order != "collinear" or d.ground_state != "given":
            raise ConfigError("backend_options.description.order", "the two_sublattice backend takes a collinear "
                                                                   "order as given (order = 'collinear', ground_state "
                                                                   "= 'given'); use pyspinw")
        sites = d.magnetic_sites()
        if len(sites) != 2:
            raise ConfigError("backend_options.description.sites", f"the two_sublattice backend needs exactly two "
                                                                  f"magnetic sites, got {len(sites)}; use pyspinw")
        if d.supercell_size() != (1, 1, 1) or d.moments:
            raise ConfigError("backend_options.description.propagation", "the two_sublattice backend takes k = 0 "
                                                                          "orders without supercell or explicit "
                                                                          "moments; use pyspinw")
        u0 = np.asarray(sites[0].direction, float)
        u1 = np.asarray(sites[1].direction, float)
        u0, u1 = u0 / np.linalg.norm(u0), u1 / np.linalg.norm(u1)
        if not np.allclose(u0, -u1, atol=1e-9):
            raise ConfigError("backend_options.description.sites", f"the two moments must be antiparallel, got "
                                                                  f"{sites[0].direction} and {sites[1].direction}")
        if isinstance(sites[0].S, str) != isinstance(sites[1].S, str) or sites[0].S != sites[1].S:
            raise ConfigError("backend_options.description.sites", "both sites need the same spin length S")
        self.x = u0                                    # the moment direction of sublattice A
        self.names = [s.name for s in sites]
        self.pos = {s.name: np.asarray(s.position, float) for s in sites}
        # anisotropy: every form (axis, plane, K, matrix) is a matrix A (description.single_ion_matrix); the
        # transverse frame (u, v) is the axis/plane normal perpendicular to the moments if there is one, else
        # c (or a); at evaluation A must be diagonal in (x, u, v) and equal on both sites (checked)
        perp_axes = []
        for i, a in enumerate(d.anisotropy):
            n = a.axis if a.axis is not None else a.plane
            if n is None:
                continue
            n = np.asarray(n, float)
            n = n / np.linalg.norm(n)
            par = abs(abs(n @ self.x) - 1.0) < 1e-9
            perp = abs(n @ self.x) < 1e-9
            if not (par or perp):
                raise ConfigError(f"backend_options.description.anisotropy[{i}]."
                                  f"{'axis' if a.axis is not None else 'plane'}",
                                  f"axis {list(n)} must be along or perpendicular to the moments "
                                  f"{list(sites[0].direction)}")
            if perp:
                perp_axes.append(n)
        if perp_axes and not all(np.allclose(abs(n @ perp_axes[0]), 1.0) for n in perp_axes):
            raise ConfigError("backend_options.description.anisotropy", "all axes perpendicular to the moments "
                                                                        "must be the same axis")
        if perp_axes:
            self.v = perp_axes[0]
        else:
            trial = np.array([0.0, 0.0, 1.0]) if abs(self.x[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
            self.v = trial - (trial @ self.x) * self.x
            self.v /= np.linalg.norm(self.v)
        self.u = np.cross(self.v, self.x)
        self.direct, self.recip = _cell_vectors(d.lattice)
        self.domains = int(domains)
        ax = np.asarray(domain_axis, float)
        if not np.linalg.norm(ax) > 0:
            raise ConfigError("backend_options.domain_axis", f"must be non-zero, got {list(domain_axis)}")
        self.domain_axis = ax / np.linalg.norm(ax)
        self.linewidth = linewidth
        self.q_res = None if q_res is None else float(q_res)
        if linewidth is not None and linewidth in d.params:
            raise ConfigError("backend_options.linewidth", f"{linewidth!r} is already a parameter of the description")
        self.param_names = tuple(d.params) + ((linewidth,) if linewidth else ())
        # bonds split into same- and cross-sublattice lists, as both directions of each bond
        self._bonds = {"AA": [], "BB": [], "AB": []}
        A, B = self.names
        for b in d.bonds():
            if not d.is_heisenberg(b.entry):
                raise ConfigError(f"backend_options.description.couplings[{b.entry}]", "the two_sublattice backend "
                                  "takes isotropic J only (no DM, G or matrix); use pyspinw")
            s0, s1 = self.names[b.i], self.names[b.j]
            J = d.couplings[b.entry].J
            delta = self.pos[s1] + np.asarray(b.offset, float) - self.pos[s0]
            if s0 == s1:
                self._bonds["AA" if s0 == A else "BB"].append((delta, J))
            elif s0 == A:
                self._bonds["AB"].append((delta, J))
            else:
                self._bonds["AB"].append((-delta, J))
        # both sublattices must see the same same-sublattice couplings for any parameter values (checked once,
        # at generic values and points, so that evaluation need not compare them)
        probe_p = {n: 1.0 + 0.37 * i for i, n in enumerate(self.param_names)}
        probe_q = np.random.default_rng(12345).uniform(-1, 1, (16, 3))
        if not np.allclose(self._j("AA", probe_q, probe_p).real, self._j("BB", probe_q, probe_p).real,
                           rtol=1e-9, atol=1e-12):
            raise ConfigError("backend_options.description.couplings", "the two sublattices have different "
                                                                      "same-sublattice couplings; use pyspinw")
        self.__dict__.pop("_geo_cache", None)
        self.conventions = ("H = sum_bonds J S_i.S_j + sum S^T A S, J > 0 AFM, bonds once; single-ion "
                            + d.single_ion + " (renormalized: A x (1 - 1/(2S)), gap D(2S-1)); two E > 0 modes; "
                            "weight = S_perp per spin"
                            + (" / (S/2)" if d.weight_unit != "spin" else "")
                            + (f", averaged over {self.domains} domains" if self.domains > 1 else "")
                            + " (no Bose, no form factor)")

    # ---- parameters
    def _values(self, params: Mapping[str, float], where: str = "params") -> dict[str, float]:
        p = self.finite_params(params, where)
        S = self.desc.value(self.desc.magnetic_sites()[0].S, p)
        if S <= 0:
            raise ConfigError(f"{where}.S", f"spin length must be > 0, got {S}", value=S)
        if self.linewidth and p[self.linewidth] < 0:
            raise ConfigError(f"{where}.{self.linewidth}", f"linewidth must be >= 0, got {p[self.linewidth]}",
                              value=p[self.linewidth])
        return p

    def check_params(self, params, where="params"):
        out = super().check_params(params, where)
        p = self._values(out, where)
        e = self._modes(p, np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.5], [1 / 3, 1 / 3, 0.0],
                                     [0.5, 0.0, 0.5], [1 / 3, 1 / 3, 0.5]]), check=True)
        if e is not None:
            raise ConfigError(where, e)
        return out

    # ---- evaluation
    def _geometry(self, hkl: np.ndarray) -> dict:
        """Parameter-free sums per point, cached by the points (fits evaluate the same points many times): for
        each bond kind and each coupling value, the summed phase factors; and the polarisation factors."""
        flat = hkl.reshape(-1)
        w = np.cos(np.arange(len(flat)) * 0.7071)          # a cheap fingerprint of the points (not a hash)
        key = (hkl.shape, float(flat @ w), float(flat.sum()), tuple(flat[:3]), tuple(flat[-3:]))
        cache = self.__dict__.setdefault("_geo_cache", {})
        g = cache.get(key)
        if g is not None:
            return g
        g = {}
        for kind, bonds in self._bonds.items():
            sums: dict = {}
            for delta, J in bonds:
                ph = TWO_PI * hkl @ delta
                term = np.exp(1j * ph) if kind == "AB" else 2 * np.cos(ph) + 0j
                k = J if isinstance(J, str) else ("#", float(J))
                sums[k] = sums.get(k, 0) + term
            g[kind] = sums
        g["grad"] = None                    # d/d(h, k, l) of the same sums, filled on first use
        g["pol"] = self._polarisation(hkl)
        if len(cache) >= 8:
            cache.pop(next(iter(cache)))
        cache[key] = g
        return g

    def _grad_sums(self, hkl: np.ndarray) -> dict:
        g = self._geometry(hkl)
        if g["grad"] is None:
            out = {}
            for kind, bonds in self._bonds.items():
                sums: dict = {}
                for delta, J in bonds:
                    ph = TWO_PI * hkl @ delta
                    if kind == "AB":          # d/dq exp(i 2 pi q.delta) = i 2 pi delta exp(...)
                        term = (1j * TWO_PI * np.exp(1j * ph))[:, None] * delta[None, :]
                    else:                     # d/dq 2 cos(2 pi q.delta) = -4 pi delta sin(...)
                        term = (-2 * TWO_PI * np.sin(ph))[:, None] * delta[None, :] + 0j
                    k = J if isinstance(J, str) else ("#", float(J))
                    sums[k] = sums.get(k, 0) + term
                out[kind] = sums
            g["grad"] = out
        return g["grad"]

    def _dj(self, kind: str, hkl: np.ndarray, p) -> np.ndarray:
        out = np.zeros((len(hkl), 3), complex)
        for J, term in self._grad_sums(hkl)[kind].items():
            j = J[1] if isinstance(J, tuple) else self.desc.value(J, p)
            out = out + j * term
        return out

    def mode_q_gradients(self, params: Mapping[str, float], hkl) -> np.ndarray:
        """d omega / d(h, k, l) (N, 2, 3) in meV per r.l.u., analytic, in the order of :meth:`modes` (0 where a
        mode is at zero energy: the cone's apex)."""
        p = self._values(params)
        hkl = as_hkl(hkl)
        S = self.desc.value(self.desc.sites[0].S, p)
        a, b, jab, ku, kv = self._ab(p, hkl)
        da = self._dj("AA", hkl, p).real
        djab = self._dj("AB", hkl, p)
        with np.errstate(invalid="ignore", divide="ignore"):
            db = np.where(b[:, None] > 1e-12, (np.conj(jab)[:, None] * djab).real / np.where(b > 1e-12, b, 1.0)[:, None],
                          0.0)
        p_u, m_v = np.maximum(a + b + 2 * ku, 0.0), np.maximum(a - b + 2 * kv, 0.0)
        m_u, p_v = np.maximum(a - b + 2 * ku, 0.0), np.maximum(a + b + 2 * kv, 0.0)
        w1, w2 = S * np.sqrt(p_u * m_v), S * np.sqrt(m_u * p_v)
        plus, minus = da + db, da - db
        with np.errstate(invalid="ignore", divide="ignore"):
            g1 = S * S * (plus * m_v[:, None] + p_u[:, None] * minus) / (2 * w1[:, None])
            g2 = S * S * (minus * p_v[:, None] + m_u[:, None] * plus) / (2 * w2[:, None])
        g1 = np.where((w1 > 1e-9)[:, None], g1, 0.0)
        g2 = np.where((w2 > 1e-9)[:, None], g2, 0.0)
        return np.stack([g1, g2], axis=1)

    def _ab(self, p, hkl):
        """a(q), b(q) = |J_AB(q)|, J_AB(q) and the anisotropy stiffnesses ku, kv (see :meth:`_modes`, which also
        checks what this assumes)."""
        d = self.desc
        zero = np.zeros((1, 3))
        jab = self._j("AB", hkl, p)
        a = (self._j("AB", zero, p).real[0] - self._j("AA", zero, p).real[0]) + self._j("AA", hkl, p).real
        frame = np.stack([self.x, self.u, self.v])
        A0 = frame @ d.site_anisotropy(0, p, "classical") @ frame.T
        return a, np.abs(jab), jab, A0[1, 1] - A0[0, 0], A0[2, 2] - A0[0, 0]

    def _j(self, kind: str, hkl: np.ndarray, p) -> np.ndarray:
        out = np.zeros(len(hkl), complex)
        for J, term in self._geometry(hkl)[kind].items():
            j = J[1] if isinstance(J, tuple) else self.desc.value(J, p)
            out = out + j * term
        return out

    def _modes(self, p, hkl, check: bool = False, floor_pass: bool = False):
        d = self.desc
        S = d.value(d.magnetic_sites()[0].S, p)
        jaa = self._j("AA", hkl, p).real
        jbb = self._j("BB", hkl, p).real if check else jaa    # equal sublattices: checked in check mode
        if check and not np.allclose(jaa, jbb, rtol=1e-9, atol=1e-12):
            msg = "the two sublattices have different same-sublattice couplings; use pyspinw"
            if check:
                return msg
            raise ConfigError("backend_options.description.couplings", msg)
        zero = np.zeros((1, 3))
        jab = self._j("AB", hkl, p)
        a = (self._j("AB", zero, p).real[0] - self._j("AA", zero, p).real[0]) + jaa
        b = np.abs(jab)
        with np.errstate(invalid="ignore", divide="ignore"):
            cphi = np.where(b > 0, jab.real / np.where(b > 0, b, 1.0), 1.0)
        # anisotropy energies of a transverse deviation along u and v (per unit deviation squared, one site;
        # both sites carry the same terms, checked at construction)
        frame = np.stack([self.x, self.u, self.v])
        Ax = []
        for i in range(2):
            Ax.append(frame @ d.site_anisotropy(i, p, "classical") @ frame.T)
        scale = max(float(np.abs(Ax[0]).max()), float(np.abs(Ax[1]).max()), 1e-300)
        if not np.allclose(Ax[0], Ax[1], rtol=0, atol=1e-12 * scale):
            msg = "both sites need the same single-ion anisotropy; use pyspinw"
            if check:
                return msg
            raise ConfigError("backend_options.description.anisotropy", msg)
        off = Ax[0] - np.diag(np.diag(Ax[0]))
        if np.abs(off).max() > 1e-12 * scale:
            msg = ("the single-ion matrix is not diagonal in the frame (moment, u, v) = "
                   f"({self.x.tolist()}, {self.u.tolist()}, {self.v.tolist()}); use pyspinw")
            if check:
                return msg
            raise ConfigError("backend_options.description.anisotropy", msg)
        # energies of a transverse deviation along u and v (S^T A S = A_xx (S^2 - du^2 - dv^2) + A_uu du^2 + ...)
        ku = Ax[0][1, 1] - Ax[0][0, 0]
        kv = Ax[0][2, 2] - Ax[0][0, 0]
        # mode 1: in-phase u (P_u), out-of-phase v (M_v); mode 2: out-of-phase u (M_u), in-phase v (P_v)
        p_u, m_v = a + b + 2 * ku, a - b + 2 * kv
        m_u, p_v = a - b + 2 * ku, a + b + 2 * kv
        if check:
            bad = (p_u < -1e-9) | (m_v < -1e-9) | (m_u < -1e-9) | (p_v < -1e-9)
            if np.any(bad):
                return (f"the described ordered state is unstable for {p} (a negative spin-wave stiffness at "
                        f"q = {hkl[np.flatnonzero(bad)[0]].tolist()} r.l.u.)")
            return None
        tiny = 1e-12
        p_u, m_v, m_u, p_v = (np.maximum(x, 0.0) for x in (p_u, m_v, m_u, p_v))
        w1 = S * np.sqrt(p_u * m_v)
        w2 = S * np.sqrt(m_u * p_v)
        with np.errstate(invalid="ignore", divide="ignore"):
            var_pu = S * np.sqrt(m_v / np.maximum(p_u, tiny))     # <|P_u|^2>, mode 1
            var_mv = S * np.sqrt(p_u / np.maximum(m_v, tiny))     # <|M_v|^2>, mode 1
            var_mu = S * np.sqrt(p_v / np.maximum(m_u, tiny))     # <|M_u|^2>, mode 2
            var_pv = S * np.sqrt(m_u / np.maximum(p_v, tiny))     # <|P_v|^2>, mode 2
        inph, outph = (1 + cphi) / 2, (1 - cphi) / 2
        fu, fv = self._geometry(hkl)["pol"]
        # per spin: divide the two-site sum by 2; P and M are sums of two deviations (|P|^2 = 4 |A|^2 at
        # full in-phase), so the observed |A + B|^2 is |P|^2 (1 + cos phi)/2 and the same for M
        wt1 = 0.5 * (fu * inph * var_pu + fv * outph * var_mv)
        wt2 = 0.5 * (fu * outph * var_mu + fv * inph * var_pv)
        e = np.stack([w1, w2], 1)
        w = np.stack([wt1, wt2], 1)
        w = np.where(np.isfinite(w), w, 0.0)
        floor = self._floor(p) if (self.q_res and not check and not floor_pass) else None
        w = d.lswt_weights(e, w, p, floor)
        widths = None
        if self.linewidth:
            widths = np.full(e.shape, p[self.linewidth])
        return Modes(e, w, widths)

    def _polarisation(self, hkl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(1 - (Q_hat.u)^2, 1 - (Q_hat.v)^2) per point, averaged over the domains."""
        q = hkl @ self.recip
        qn = np.linalg.norm(q, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            qh = np.where(qn[:, None] > 0, q / np.where(qn > 0, qn, 1.0)[:, None], 0.0)
        fu = np.zeros(len(hkl))
        fv = np.zeros(len(hkl))
        k = self.domain_axis
        for i in range(self.domains):
            t = TWO_PI * i / self.domains
            # Rodrigues rotation of u and v about the domain axis
            def rot(v):
                return v * np.cos(t) + np.cross(k, v) * np.sin(t) + k * (k @ v) * (1 - np.cos(t))
            fu += 1.0 - (qh @ rot(self.u)) ** 2
            fv += 1.0 - (qh @ rot(self.v)) ** 2
        return fu / self.domains, fv / self.domains

    def _floor(self, p) -> float:
        """The Goldstone floor (meV): the lower mode's energy q_res/2 (A^-1) from the zone centre, averaged over
        the three Cartesian directions (the energies are periodic in the chemical reciprocal lattice, so every
        magnetic zone centre has the same cone)."""
        r = 0.5 * self.q_res
        dq = r * np.eye(3) @ np.linalg.inv(self.recip)          # Cartesian steps -> r.l.u.
        m = self._modes(p, dq, check=False, floor_pass=True)
        return float(np.mean(np.min(m.energies, axis=1)))

    def modes(self, params: Mapping[str, float], hkl) -> Modes:
        return self._modes(self._values(params), as_hkl(hkl))


def make(model: str, description=None, domains: int = 1, domain_axis=(0.0, 0.0, 1.0),
         linewidth: str | None = None, q_res: float | None = None) -> TwoSublatticeModel:
    """``factory(model, **backend_options)``: ``model = "custom"`` with a description."""
    if model != "custom":
        raise ConfigError("model", f"the two_sublattice backend has one model, 'custom' (a magnet description), "
                                   f"got {model!r}", value=model)
    if description is None:
        raise ConfigError("backend_options.description", "model 'custom' needs a description (a table or a "
                                                        ".toml/.py file path)")
    if not isinstance(domains, int) or not 1 <= domains <= 12:
        raise ConfigError("backend_options.domains", f"must be an integer in [1, 12], got {domains!r}", value=domains)
    return TwoSublatticeModel(parse_magnet_description(description), domains=domains, domain_axis=domain_axis,
                              linewidth=linewidth, q_res=q_res)


@hookimpl
def tasai_forward_backends():
    yield BackendSpec(name="two_sublattice", factory=make, options=TwoSublatticeOptions,
                      summary="closed-form LSWT of a collinear two-sublattice magnet (A-type, k = 0 Neel) from a "
                              "magnet description; ~100x faster than pyspinw, same numbers",
                      models=("custom",))
