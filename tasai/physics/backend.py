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

from tasai.errors import ConfigError, PluginContractError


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

    def finite_params(self, params: Mapping[str, float], where: str = "params") -> dict[str, float]:
        """This model's parameter values from ``params`` (other keys ignored), each present and finite, else a
        :class:`ConfigError` naming the missing names or the non-finite one."""
        missing = [n for n in self.param_names if n not in params]
        if missing:
            raise ConfigError(where, f"model {self.name!r} needs parameters {missing}; it takes "
                                     f"{list(self.param_names)}")
        p = {n: float(params[n]) for n in self.param_names}
        for n, v in p.items():
            if not np.isfinite(v):
                raise ConfigError(f"{where}.{n}", f"{n} = {v!r} must be finite", value=v)
        return p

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


#: the largest |energy| (meV) a backend may return: 100 eV is no spin wave; such numbers are in another unit
MAX_MODE_ENERGY = 1e5


def _fmt_params(params: Mapping[str, float]) -> str:
    return ", ".join(f"{k}={float(v):.6g}" for k, v in params.items())


def _where_bad(bad: np.ndarray, hkl: np.ndarray) -> str:
    rows = np.flatnonzero(np.any(bad.reshape(len(bad), -1), axis=1)) if bad.ndim > 1 else np.flatnonzero(bad)
    first = tuple(float(f"{x:.4g}") for x in hkl[rows[0]]) if len(rows) and len(hkl) > rows[0] else ()
    return f"at {len(rows)} of {len(hkl)} points (first at hkl = {first})"


class CheckedModel(ForwardModel):
    """A backend's :class:`ForwardModel` behind the kernel's contract check: every :meth:`modes` and
    :meth:`mode_gradients` result is checked at the boundary (type, shapes for the N points asked, finite,
    weights and widths >= 0, energies within +-MAX_MODE_ENERGY meV) and a breach raises
    :class:`tasai.errors.PluginContractError` naming the backend, the model, the parameters and the points -
    instead of a NaN travelling into the fits and surfacing as a linear-algebra error far away.  Everything
    else is the wrapped model's (attributes are delegated)."""

    def __init__(self, inner: ForwardModel, backend: str | None = None):
        self.__dict__["_inner"] = inner
        self.__dict__["_secret"] = False
        self.__dict__["_label"] = (f"backend {backend!r} (model {getattr(inner, 'name', '') or '?'!r})"
                                   if backend else f"backend model {getattr(inner, 'name', '') or '?'!r}")

    def __getattr__(self, attr):
        inner = self.__dict__.get("_inner")
        if inner is None or attr.startswith("__"):
            raise AttributeError(attr)
        return getattr(inner, attr)

    def __setattr__(self, attr, value):
        setattr(self._inner, attr, value)

    def hide_values(self) -> None:
        """Leave the parameter values out of contract errors (a simulated instrument's hidden truth: its
        error may travel to a planner host)."""
        self.__dict__["_secret"] = True

    @property
    def wrapped(self) -> ForwardModel:
        return self._inner

    @property
    def name(self) -> str:
        return self._inner.name

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(self._inner.param_names)

    @property
    def conventions(self) -> str:
        return self._inner.conventions

    def check_params(self, params, where: str = "params"):
        return self._inner.check_params(params, where=where)

    def _fail(self, what: str, params, at: str = "", why: str = "") -> None:
        vals = "the hidden truth's parameters" if self._secret else _fmt_params(params)
        raise PluginContractError(f"{self._label} {what} for {vals}" + (f" {at}" if at else "")
                                  + (f" ({why})" if why else "")
                                  + "; see 'Unstable parameter regions' in docs/plugin_hooks.md")

    def modes(self, params, hkl) -> Modes:
        m = self._inner.modes(params, hkl)
        self.check_modes(m, params, hkl)
        return m

    def check_modes(self, m, params, hkl) -> None:
        """Raise :class:`PluginContractError` unless ``m`` is a valid :class:`Modes` for the points ``hkl``."""
        pts = as_hkl(hkl)
        n = len(pts)
        if not isinstance(m, Modes):
            self._fail(f"returned {type(m).__name__} from modes() instead of tasai.api.Modes", params)
        E, W = m.energies, m.weights
        if E.ndim != 2 or E.shape[0] != n:
            self._fail(f"returned energies of shape {E.shape} for {n} points (expected ({n}, M))", params)
        if m.widths is not None:
            try:
                np.broadcast_to(np.asarray(m.widths, float), E.shape)
            except ValueError:
                self._fail(f"returned widths of shape {np.shape(m.widths)} for energies of shape {E.shape}", params)
        if m.lineshape not in (None, "lorentzian", "gaussian"):
            self._fail(f"returned lineshape {m.lineshape!r} (allowed: 'lorentzian', 'gaussian' or None)", params)
        for label, a in (("energies", E), ("weights", W)) + ((("widths", np.asarray(m.widths, float)),)
                                                           if m.widths is not None else ()):
            ok = np.isfinite(a)
            if not ok.all():
                kind = "NaN" if np.isnan(a).any() else "infinite"
                self._fail(f"returned {kind} {label}", params, _where_bad(~np.broadcast_to(ok, E.shape), pts))
        if (W < 0).any():
            self._fail("returned negative weights", params, _where_bad(W < 0, pts),
                       "weights are >= 0; 0 for an absent mode")
        if m.widths is not None and (np.asarray(m.widths, float) < 0).any():
            self._fail("returned negative widths (HWHM or sigma in meV, >= 0)", params)
        big = np.abs(E) > MAX_MODE_ENERGY
        if big.any():
            self._fail(f"returned energies up to {np.abs(E).max():.3g} meV", params, _where_bad(big, pts),
                       f"modes() returns meV, |E| <= {MAX_MODE_ENERGY:g}")

    def mode_gradients(self, params, hkl, names=None, rel_step: float = 1e-5):
        g = self._inner.mode_gradients(params, hkl, names=names, rel_step=rel_step)
        for p, (dE, dW) in g.items():
            for label, a in (("energy", dE), ("weight", dW)):
                a = np.asarray(a, float)
                if not np.isfinite(a).all():
                    self._fail(f"returned non-finite {label} gradients d/d{p}", params,
                               _where_bad(~np.isfinite(a), as_hkl(hkl)))
        return g


def checked(model: ForwardModel, backend: str | None = None) -> ForwardModel:
    """``model`` behind :class:`CheckedModel` (once: a checked model is returned as it is)."""
    if isinstance(model, CheckedModel):
        return model
    return CheckedModel(model, backend or getattr(model, "tasai_backend", None))
