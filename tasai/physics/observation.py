"""The observation model: backend modes x line shape (intrinsic width convolved with the instrument's
Gaussian energy resolution) x thermal factor x magnetic form factor x amplitude + background.

    I(Q, E) = background + amplitude * |F(Q)|^2 * [n(E, T) + 1] * sum_m w_m(Q) V(E - w_m(Q); sigma_E, gamma_m)

V is the area-normalised Voigt profile (a Lorentzian of HWHM gamma convolved with a Gaussian of sigma_E;
gamma = 0 gives a Gaussian, sigma_E = 0 a Lorentzian).  ``sigma_E`` comes from the instrument model's
Cooper-Nathans *projected* energy width; pass it per point.

Parameters are one flat mapping: the backend's physical parameters plus ``amplitude`` and ``background``
(defaults from the observation config when absent).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from scipy.special import voigt_profile

from tasai.physics.backend import ForwardModel, as_hkl
from tasai.config import ObservationConfig
from tasai.physics.formfactor import j0, qmag

KB = 0.08617333262  # meV/K
NUISANCE = ("amplitude", "background")


class ObservationModel:
    def __init__(self, model: ForwardModel, obs: ObservationConfig):
        self.model = model
        self.obs = obs
        self.param_names = tuple(model.param_names) + NUISANCE

    def full_params(self, params: Mapping[str, float]) -> dict[str, float]:
        p = {"amplitude": self.obs.amplitude, "background": self.obs.background}
        p.update({k: float(v) for k, v in params.items()})
        return p

    def _prefactor(self, hkl: np.ndarray, E: np.ndarray) -> np.ndarray:
        pre = np.ones(len(E))
        if self.obs.form_factor:
            lat = self.obs.lattice or (1.0, 1.0, 1.0)
            pre = pre * j0(self.obs.form_factor, qmag(hkl, lat)) ** 2
        if self.obs.temperature:
            x = np.maximum(np.abs(E), 0.01) / (KB * self.obs.temperature)
            pre = pre / -np.expm1(-x)
        return pre

    def spectrum(self, params: Mapping[str, float], hkl, E, sigma_e=None, modes=None, prefactor=None) -> np.ndarray:
        """The magnetic part without amplitude and background, per point (N,).  ``prefactor``: this
        ``(hkl, E)``'s form-factor/Bose factor when the caller has it already (it does not depend on params)."""
        hkl = as_hkl(hkl)
        E = np.asarray(E, float).reshape(-1)
        phys = {k: params[k] for k in self.model.param_names}
        m = modes if modes is not None else self.model.modes(phys, hkl)
        sig = np.zeros(len(E)) if sigma_e is None or self.obs.resolution == "none" else np.asarray(sigma_e, float)
        sig = np.maximum(np.nan_to_num(sig, nan=0.0), self.obs.min_sigma_e)
        if m.widths is not None:
            gam = np.broadcast_to(m.widths, m.energies.shape)
        else:
            gam = np.full(m.energies.shape, self.obs.linewidth)
        shape = m.lineshape or self.obs.lineshape
        x = E[:, None] - m.energies
        s = np.broadcast_to(sig[:, None], x.shape)
        if shape == "gaussian":
            tot = np.sqrt(s ** 2 + gam ** 2)
            tot = np.maximum(tot, 1e-6)
            prof = np.exp(-0.5 * (x / tot) ** 2) / (tot * np.sqrt(2 * np.pi))
        else:
            s2 = np.where((s <= 0) & (gam <= 0), 1e-6, s)
            prof = voigt_profile(x, s2, gam)
        pre = self._prefactor(hkl, E) if prefactor is None else prefactor
        return pre * np.sum(m.weights * prof, axis=1)

    def intensity(self, params: Mapping[str, float], hkl, E, sigma_e=None) -> np.ndarray:
        p = self.full_params(params)
        return p["background"] + p["amplitude"] * self.spectrum(p, hkl, E, sigma_e)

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


def truth_observation(cfg, registry=None) -> ObservationModel:
    """The observation model of a config's hidden truth (``[instrument.truth]``: its backend and model, the
    run's ``[observation]`` with the truth's own overrides) - what the simulated instrument counts."""
    t = cfg.instrument.truth
    if t is None:
        from tasai.errors import ConfigError
        raise ConfigError("instrument.truth", "this config has no hidden truth ([instrument.truth] table)")
    if registry is None:
        from tasai.plugins import default_registry
        registry = default_registry()
    return ObservationModel(registry.create("backend", t.backend, t.model, **t.backend_options),
                            cfg.observation_for(t.observation))
