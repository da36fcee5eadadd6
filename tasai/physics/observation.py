"""The observation model: backend modes x line shape (intrinsic width convolved with the instrument's
Gaussian energy resolution) x thermal factor x magnetic form factor x amplitude + background.

With a temperature T (``observation.temperature``), both sides of the spectrum obey detailed balance:

    I(Q, E) = background + amplitude * |F(Q)|^2 * [n(E, T) + 1] * chi''(Q, E)
    chi''(Q, E) = sum_m w_m(Q) [V(E - w_m(Q); sigma_E, gamma_m) - V(E + w_m(Q); sigma_E, gamma_m)]

with the *signed* energy transfer E (E > 0: the neutron loses energy) and n(E) + 1 = 1 / (1 - exp(-E / k_B T)).
chi'' is odd in E, so I(-E) / I(E) = exp(-E / k_B T) at every Q and E (the same sigma_E at both points), for
every backend: backends give the modes at w_m >= 0 only, and the observation model adds their mirror images.
At E < 0 the Bose factor is negative and chi'' too, so the energy-gain intensity is positive.  T = 0 is the
zero-temperature limit: n(E) + 1 = 1 for E > 0 and 0 for E <= 0 (no energy gain).  A mode at w = 0 carries no
intensity under detailed balance (its mirror cancels it).  At |E| < 1e-4 meV the energy is taken as +1e-4 meV
(the product is finite at E = 0, the factors are not).

Without a temperature (``temperature = None``, the paper's model): no thermal factor and no mirror modes,

    I(Q, E) = background + amplitude * |F(Q)|^2 * sum_m w_m(Q) V(E - w_m(Q); sigma_E, gamma_m)

so energy gain is not modelled (at E < 0 only the tails of the +w lines); set a temperature to measure there.

V is the area-normalised Voigt profile (a Lorentzian of HWHM gamma convolved with a Gaussian of sigma_E;
gamma = 0 gives a Gaussian, sigma_E = 0 a Lorentzian).  ``sigma_E`` comes from the instrument model's
Cooper-Nathans *projected* energy width; pass it per point.

``observation.resolution = "linearised"`` or ``"sampled"`` replaces the projected Gaussian by the full 4-D
convolution with the Cooper-Nathans ellipsoid (:mod:`tasai.physics.resolution_convolution`); the model then
needs the instrument (``ObservationModel(model, obs, instrument=TASModel(...))``) and ignores ``sigma_e``.
There the thermal factor is taken at each mode's energy inside the ellipsoid (weight w (n(w)+1) at +w and
w n(w) at the mirror -w; exact detailed balance for sharp modes and finite at E = 0), not at the setting E.

Parameters are one flat mapping: the backend's physical parameters plus ``amplitude`` and ``background``
(defaults from the observation config when absent).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from scipy.special import voigt_profile

from tasai.physics.backend import ForwardModel, as_hkl, checked
from tasai.config import ObservationConfig
from tasai.errors import ConfigError
from tasai.physics.formfactor import form_factor, qmag
from tasai.physics.resolution_convolution import KernelCache, canonical_form, convolved_spectrum

KB = 0.08617333262  # meV/K
#: parameters every candidate has besides its backend's: the amplitude, a flat background and its slope in E
#: (counts per meV; 0 and fixed unless a model frees it - a linear-in-E background is a config choice)
NUISANCE = ("amplitude", "background", "background_slope")


class ObservationModel:
    """``instrument``: the :class:`tasai.physics.tas.TASModel` whose resolution ellipsoid the ``linearised`` and
    ``sampled`` forms of ``obs.resolution`` convolve with (:mod:`tasai.physics.resolution_convolution`); the
    ``projected`` form (alias ``instrument``) takes ``sigma_e`` per call and needs none."""

    def __init__(self, model: ForwardModel, obs: ObservationConfig, instrument=None):
        self.model = checked(model)     # every backend output is checked at this boundary (the plugin is named)
        self.obs = obs
        self.param_names = tuple(model.param_names) + NUISANCE
        if obs.form_factor:
            if obs.lattice is None:
                raise ConfigError("instrument.lattice", f"observation.form_factor = {obs.form_factor!r} needs the "
                                  "crystal's lattice for |Q|: set instrument.lattice = [a, b, c, alpha, beta, gamma] "
                                  "(A, degrees; three numbers for orthogonal axes)")
            form_factor(obs.form_factor, np.zeros(1), obs.form_factor_approx, obs.lande_g)   # a bad ion: now
        self.instrument = instrument
        self.form = canonical_form(obs.resolution)
        self._kernels = None
        if self.form in ("linearised", "sampled"):
            if instrument is None:
                raise ConfigError("observation.resolution", f"{obs.resolution!r} convolves with the instrument's "
                                  "resolution ellipsoid, but this observation model has no instrument")
            if getattr(instrument, "kinematics_kind", "tas") == "none":
                raise ConfigError("observation.resolution", f"{obs.resolution!r} needs a resolution matrix, and "
                                  "instrument.kinematics = 'none' has none; allowed there: 'projected', 'none'")
            self._kernels = KernelCache(instrument)

    def full_params(self, params: Mapping[str, float]) -> dict[str, float]:
        p = {"amplitude": self.obs.amplitude, "background": self.obs.background,
             "background_slope": getattr(self.obs, "background_slope", 0.0)}
        p.update({k: float(v) for k, v in params.items()})
        return p

    def _prefactor(self, hkl: np.ndarray, E: np.ndarray) -> np.ndarray:
        pre = np.ones(len(E))
        if self.obs.form_factor:
            q = qmag(hkl, self.obs.lattice)
            pre = pre * form_factor(self.obs.form_factor, q, self.obs.form_factor_approx, self.obs.lande_g) ** 2
        T = self.obs.temperature
        if T is not None:                    # detailed balance: n(E) + 1 with the signed E (see the module doc)
            Es = _db_energy(E)
            if T > 0:
                with np.errstate(over="ignore", divide="ignore"):
                    pre = pre / -np.expm1(-Es / (KB * T))     # E < 0: negative, times chi''(E) < 0
            else:
                pre = pre * (Es > 0)                          # T = 0: no energy gain
        return pre

    def spectrum(self, params: Mapping[str, float], hkl, E, sigma_e=None, modes=None, prefactor=None) -> np.ndarray:
        """The magnetic part without amplitude and background, per point (N,).  ``prefactor``: this
        ``(hkl, E)``'s form-factor/Bose factor when the caller has it already (it does not depend on params)."""
        hkl = as_hkl(hkl)
        E = np.asarray(E, float).reshape(-1)
        phys = {k: params[k] for k in self.model.param_names}
        if self._kernels is not None:          # the 4-D convolution (resolution_convolution); sigma_e unused
            o = self.obs                       # the form factor at the point; the Bose factor at each mode energy
            ff = (form_factor(o.form_factor, qmag(hkl, o.lattice), o.form_factor_approx, o.lande_g) ** 2
                  if o.form_factor else 1.0)
            return ff * convolved_spectrum(self.model, phys, self._kernels(hkl, E), self.form, o.linewidth,
                                           o.lineshape, o.resolution_norm, o.resolution_order,
                                           o.resolution_mixture, o.min_sigma_e, modes=modes,
                                           temperature=o.temperature, fallback=o.resolution_fallback)
        m = modes if modes is not None else self.model.modes(phys, hkl)
        sig = np.zeros(len(E)) if sigma_e is None or self.obs.resolution == "none" else np.asarray(sigma_e, float)
        sig = np.maximum(np.nan_to_num(sig, nan=0.0), self.obs.min_sigma_e)
        if m.widths is not None:
            gam = np.broadcast_to(m.widths, m.energies.shape)
        else:
            gam = np.full(m.energies.shape, self.obs.linewidth)
        shape = m.lineshape or self.obs.lineshape
        s = np.broadcast_to(sig[:, None], m.energies.shape)
        if self.obs.temperature is None:
            prof = _profile(E[:, None] - m.energies, s, gam, shape)
        else:                                # chi''(E) odd in E: each mode at +w and its mirror at -w
            Es = _db_energy(E)[:, None]
            prof = _profile(Es - m.energies, s, gam, shape) - _profile(Es + m.energies, s, gam, shape)
        pre = self._prefactor(hkl, E) if prefactor is None else prefactor
        return pre * np.sum(m.weights * prof, axis=1)

    def intensity(self, params: Mapping[str, float], hkl, E, sigma_e=None) -> np.ndarray:
        p = self.full_params(params)
        return self.background(p, E) + p["amplitude"] * self.spectrum(p, hkl, E, sigma_e)

    def background(self, params: Mapping[str, float], E) -> np.ndarray:
        """The background part, ``background + background_slope * E`` per point."""
        p = self.full_params(params)
        E = np.asarray(E, float).reshape(-1)
        return p["background"] + p["background_slope"] * E

    def gradient(self, params: Mapping[str, float], hkl, E, sigma_e=None,
                 names: Sequence[str] | None = None, rel_step: float = 1e-4,
                 bounds: Mapping[str, tuple[float, float]] | None = None) -> np.ndarray:
        """dI/dp for p in ``names`` at every point: (N, P).  Amplitude and background are exact; physical
        parameters use vectorised central differences (one-sided at a ``bounds`` edge, so a parameter sitting on
        its bound is never evaluated outside its domain) of the whole spectrum (two backend calls each; the
        backend's ``mode_gradients`` is not used here, because widths may depend on parameters too)."""
        p = self.full_params(params)
        names = list(names or self.param_names)
        hkl = as_hkl(hkl)
        E = np.asarray(E, float).reshape(-1)
        out = np.empty((len(E), len(names)))
        spec = None
        pre = self._prefactor(hkl, E)            # parameter-free: once for every difference below
        for j, n in enumerate(names):
            if n == "background":
                out[:, j] = 1.0
            elif n == "background_slope":
                out[:, j] = E
            elif n == "amplitude":
                if spec is None:
                    spec = self.spectrum(p, hkl, E, sigma_e, prefactor=pre)
                out[:, j] = spec
            else:
                h = rel_step * max(abs(p[n]), 1e-2)
                lo, hi = (bounds or {}).get(n, (-np.inf, np.inf))
                a, b = max(p[n] - h, lo), min(p[n] + h, hi)  # stay inside the parameter's domain
                if b <= a:
                    out[:, j] = 0.0
                    continue
                up, dn = dict(p), dict(p)
                up[n], dn[n] = b, a
                out[:, j] = p["amplitude"] * (self.spectrum(up, hkl, E, sigma_e, prefactor=pre)
                                              - self.spectrum(dn, hkl, E, sigma_e, prefactor=pre)) / (b - a)
        return out


def _db_energy(E: np.ndarray) -> np.ndarray:
    """E with |E| < 1e-4 meV moved to +1e-4 meV: [n(E)+1] chi''(E) is finite at E = 0 but 0/0 there."""
    return np.where(np.abs(E) < _E0, _E0, E)


_E0 = 1e-4  # meV


def _profile(x: np.ndarray, s: np.ndarray, gam: np.ndarray, shape: str) -> np.ndarray:
    """The area-normalised line at offsets ``x`` (meV): Gaussian (sigma_E and a Gaussian width in quadrature)
    or Voigt (Gaussian sigma_E, Lorentzian HWHM gamma)."""
    if shape == "gaussian":
        tot = np.maximum(np.sqrt(s ** 2 + gam ** 2), 1e-6)
        return np.exp(-0.5 * (x / tot) ** 2) / (tot * np.sqrt(2 * np.pi))
    s2 = np.where((s <= 0) & (gam <= 0), 1e-6, s)
    return voigt_profile(x, s2, gam)


def truth_observation_config(instrument, observation: ObservationConfig | Mapping | None) -> ObservationConfig:
    """The observation the simulated instrument counts with: the run's ``[observation]`` (a config, a mapping
    or None for the defaults) with ``truth.observation``'s overrides, and the resolution form of
    ``truth.resolution`` (``"sampled"`` / ``"linearised"``: the full 4-D resolution) unless the
    truth's observation names one itself, the truth says ``"observation"``, or ``instrument.kinematics`` is
    ``"none"`` (no spectrometer, so no resolution matrix: the observation's own setting applies)."""
    t = instrument.truth
    if observation is None:
        data = ObservationConfig().model_dump()
    elif isinstance(observation, ObservationConfig):
        data = observation.model_dump()
    else:
        data = ObservationConfig.model_validate(dict(observation)).model_dump()
    over = dict(t.observation) if t is not None else {}
    data.update(over)
    if (t is not None and t.resolution != "observation" and "resolution" not in over
            and instrument.kinematics != "none"):
        data["resolution"] = t.resolution
    try:
        return ObservationConfig.model_validate(data)
    except Exception as exc:
        raise ConfigError("truth.observation", f"invalid observation override: {exc}") from None


def truth_observation(cfg, registry=None) -> ObservationModel:
    """The observation model of a config's hidden truth (``[instrument.truth]``: its backend and model, the
    run's ``[observation]`` with the truth's own overrides) - what the simulated instrument counts."""
    t = cfg.instrument.truth
    if t is None:
        raise ConfigError("instrument.truth", "this config has no hidden truth ([instrument.truth] table)")
    if registry is None:
        from tasai.plugins import default_registry
        registry = default_registry()
    from tasai.physics.tas import model_from_config
    ocfg = truth_observation_config(cfg.instrument, cfg.observation)
    inst = model_from_config(cfg.instrument.without_truth(), getattr(cfg, "window", None))
    return ObservationModel(registry.create("backend", t.backend, t.model, **t.backend_options), ocfg, instrument=inst)
