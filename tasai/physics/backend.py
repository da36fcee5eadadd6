"""The forward-backend interface: parameters + (h, k, l) points -> spin-wave modes.

A backend is vectorised over points.  It returns, for N points and M modes, the mode energies (meV) and
spectral weights; optionally per-mode intrinsic widths and a line shape.  Absent modes carry weight 0.
Parameter gradients of energies and weights come from :meth:`ForwardModel.mode_gradients`, analytic where
a backend overrides it, otherwise by vectorised central finite differences.

Conventions every backend documents in ``conventions`` (see ``tasai plugins --json``): the sign of J
(tasai: the Hamiltonian as written in the paper, J > 0 ferromagnetic for the FM model, J > 0
antiferromagnetic for the AFM model) and the single-ion gap convention (tasai: D(2S-1), the renormalised
LSWT shift).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from tasai.errors import ConfigError


@dataclass
class Modes:
    energies: np.ndarray            # (N, M), meV, finite (use weight 0 for absent modes)
    weights: np.ndarray             # (N, M), >= 0, arbitrary units (the observation model scales them)
    widths: np.ndarray | None = None  # (N, M) intrinsic HWHM (meV) for Lorentzians / sigma for Gaussians
    lineshape: str | None = None    # "lorentzian" | "gaussian" | None (use the observation default)

    def __post_init__(self):
        self.energies = np.asarray(self.energies, dtype=float)
        self.weights = np.asarray(self.weights, dtype=float)
        if self.energies.ndim == 1:
            self.energies = self.energies[:, None]
            self.weights = self.weights[:, None]
            if self.widths is not None:
                self.widths = np.asarray(self.widths, dtype=float)[:, None]
        if self.energies.shape != self.weights.shape:
            raise ValueError(f"energies {self.energies.shape} and weights {self.weights.shape} differ in shape")


class ForwardModel(ABC):
    """One Hamiltonian family of one backend (e.g. analytic ``afm_square``)."""

    #: model name within the backend
    name: str = ""
    #: names of the physical parameters the model takes (amplitude/background belong to the observation)
    param_names: tuple[str, ...] = ()
    #: a short statement of sign and gap conventions
    conventions: str = ""

    @abstractmethod
    def modes(self, params: Mapping[str, float], hkl: np.ndarray) -> Modes:
        """Modes at points ``hkl`` (N, 3) in r.l.u. for parameter values ``params``."""

    def check_params(self, params: Mapping[str, float], where: str = "params") -> dict[str, float]:
        missing = [p for p in self.param_names if p not in params]
        unknown = [p for p in params if p not in self.param_names]
        if missing:
            raise ConfigError(where, f"model {self.name!r} needs parameters {missing}; it takes {list(self.param_names)}")
        if unknown:
            raise ConfigError(where, f"model {self.name!r} has no parameters {unknown}; it takes {list(self.param_names)}")
        return {p: float(params[p]) for p in self.param_names}

    def mode_gradients(self, params: Mapping[str, float], hkl: np.ndarray,
                       names: Sequence[str] | None = None, rel_step: float = 1e-5):
        """d(energies)/dp and d(weights)/dp for each parameter in ``names``: dict name -> (dE, dW), each (N, M).

        Default: central finite differences, one vectorised backend call per perturbed parameter set."""
        names = list(names or self.param_names)
        base = dict(params)
        out = {}
        for p in names:
            h = rel_step * max(abs(base[p]), 1e-3)
            up, dn = dict(base), dict(base)
            up[p] += h
            dn[p] -= h
            mu, md = self.modes(up, hkl), self.modes(dn, hkl)
            out[p] = ((mu.energies - md.energies) / (2 * h), (mu.weights - md.weights) / (2 * h))
        return out


def as_hkl(hkl) -> np.ndarray:
    a = np.asarray(hkl, dtype=float)
    if a.ndim == 1:
        a = a.reshape(1, 3)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"hkl must have shape (N, 3), got {a.shape}")
    return a
