"""PySpinW forward backend: linear spin-wave theory of a user-described magnet on pyspinw's Rust core.

``backend = "pyspinw"`` with ``model`` one of

* ``custom``: the magnet is described in ``backend_options.description``, either a TOML table (inline
  in the experiment config) or the path of a ``.toml`` file holding that table, or of a ``.py`` file that
  defines a dict ``DESCRIPTION`` (the file is executed: only use your own files);
* the presets ``fm_square`` and ``afm_square`` (same parameters, conventions and weights as the analytic
  models of the same name), ``blind_pyspinw_single`` and ``blind_pyspinw_gapped`` (the paper's PySpinW
  blind-benchmark truths: lattice 3 x 3 x 6 A, S = 1, k = (1/2, 0, 0) AFM chain along a; parameters J1,
  and J1, D).

The description is tasai's magnet description format (:class:`tasai.api.MagnetDescription`, shared with
the sunny backend; ``examples/descriptions/pyspinw_afm.toml`` is a worked example), and the presets are
:func:`tasai.api.magnet_preset`.

Conventions
-----------
* H = sum_bonds S_i^T M S_j + sum_i S_i^T A_i S_i (tasai's description conventions): J > 0
  antiferromagnetic (PySpinW and Sunny agree), every bond listed once (pyspinw adds the reverse bond);
  a scalar J becomes a ``HeisenbergExchange``, J + DM + G or a matrix a general ``Exchange`` (3x3, Cartesian
  x along a, z along a x b: pyspinw's frame); bonds of a distance shell are expanded by the description.
  The presets map tasai's model signs onto this (``fm_square`` uses J = -J1, -J2).
* Single-ion terms: each anisotropy becomes pyspinw's ``Anisotropy(site, A)``.  With the description's
  default ``single_ion = "renormalized"`` A is multiplied by 1 - 1/(2S), so -D (n.S)^2 has tasai's gap
  D(2S-1) (pyspinw's own convention is plain LSWT, gap 2SD: ``single_ion = "classical"``).
* Ordered state (the description's ``order``, docs/magnets.md): collinear commensurate (cell R of the
  supercell gets direction * cos(2 pi k.R)) or explicit ``[[moments]]``, computed in a ``DirectSupercell``;
  a spiral (``order = "spiral"``) in pyspinw's rotating frame (``helical_supercell``) only where that is
  exact - every coupling and single-ion matrix symmetric about the spiral axis and 2k != G, because for
  2k = G pyspinw's rotating-frame intensities are wrong (1.25x for k = 1/2) and it does not warn; asking
  for the rotating frame there warns - else in the commensurate supercell of k.  ``ground_state =
  "given"`` takes the moments as described (for ``custom`` it is the user's responsibility that they are
  the ground state); ``"minimize"`` uses :func:`tasai.api.minimise_ground_state` at each parameter set
  (cached like the Hamiltonian).  The presets check stability like the analytic models (zero weight when
  unstable).
* Modes: the E > 0 half of the spectrum (the largest half of the sorted eigenvalues), as many modes as
  magnetic sites in the supercell (folded copies carry ~zero weight); in the rotating frame three per site
  (omega(q), omega(q + k), omega(q - k)).  Weights: the S_perp correlation
  per spin (pyspinw ``intensity_unit='spin'``, ``components='Sperp'``), or S_perp/(S/2) with
  ``weight_unit = "spin/(S/2)"`` (the ``fm_square`` preset, matching the analytic weight 1).  No Bose
  factor, form factor or resolution: tasai's ObservationModel adds them.
* Goldstone modes: ``omega_floor`` (meV, default 0) scales each weight by min(1, omega/omega_floor), i.e.
  the weight's 1/omega is capped at 1/omega_floor; the ``afm_square`` preset sets it from the parameters
  exactly as the analytic model (v q_res/2), so both backends agree at Goldstone points too; the chain
  presets use the same rule for their cone (v = 4 pi S J1, floor 2 pi S J1 q_res, q_res = 0.01 r.l.u.).

Performance: one Hamiltonian is built per distinct parameter set and kept in an LRU cache
(``cache_size``); q points go to the Rust core in one vectorised call.
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Any, Callable, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (as_hkl, BackendSpec, ConfigError, did_you_mean, ForwardModel, hookimpl, MAGNET_PRESETS,
                       MagnetDescription, magnet_preset, MissingDependencyError, Modes, parse_magnet_description)

class PySpinWOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    description: dict[str, Any] | str | None = Field(
        default=None, description="model 'custom': a description table, or a .toml/.py file path")
    lattice: tuple[float, float, float] | None = Field(
        default=None, description="fm_square/afm_square presets: a, b, c (A); default 4, 4, 10")
    q_res: float | None = Field(default=None, gt=0, le=0.5,
                                description="afm_square and chain presets: Goldstone regularisation radius "
                                            "(r.l.u.), default 0.01")
    cache_size: int = Field(default=64, ge=1, le=100000, description="Hamiltonians kept (LRU)")


# ---------------------------------------------------------------------------------------------- the model


#: what only pyspinw's 3-D viewer (``pyspinw.gui.viewer``) needs; tasai never opens the viewer
_GUI_ONLY = ("PySide6", "shiboken6", "OpenGL", "imageio")


def _viewer_stub():
    """pyspinw 1.1.0b2's ``__init__`` imports its Qt viewer unconditionally (the only module that needs Qt,
    OpenGL and imageio).  Without those, a stand-in ``pyspinw.gui.viewer`` lets the calculation import; its
    functions say what is missing."""
    import types

    def _no_viewer(*args, **kwargs):
        raise RuntimeError("pyspinw's viewer needs PySide6, PyOpenGL and imageio (pip install pyspinw "
                           "with its dependencies); tasai's pyspinw backend does not use it")
    mod = types.ModuleType("pyspinw.gui.viewer", "stand-in for pyspinw's Qt viewer (not installed)")
    mod.show_object = mod.snapshot = _no_viewer
    return mod


def _from_the_viewer(exc: ImportError) -> bool:
    """The import failed in pyspinw's viewer: a GUI-only package is missing, or present but unloadable
    (e.g. PySide6 without libGL on a headless host)."""
    if isinstance(exc, ModuleNotFoundError) and (exc.name or "").split(".")[0] in _GUI_ONLY:
        return True
    tb = exc.__traceback__
    while tb is not None:
        if tb.tb_frame.f_code.co_filename.replace("\\", "/").endswith("pyspinw/gui/viewer.py"):
            return True
        tb = tb.tb_next
    return False


def _import_pyspinw():
    import sys
    try:
        import logging
        import warnings
        logging.getLogger("pyspinw").setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                import pyspinw  # noqa: F401
            except ImportError as exc:
                if not _from_the_viewer(exc):
                    raise
                for name in [m for m in sys.modules if m == "pyspinw" or m.startswith("pyspinw.")]:
                    del sys.modules[name]           # the half-imported package
                sys.modules["pyspinw.gui.viewer"] = _viewer_stub()
                import pyspinw  # noqa: F401
    except Exception as exc:  # ImportError or a broken binary dependency (libGL, ...)
        raise MissingDependencyError(
            f"backend 'pyspinw' needs the pyspinw package (pip install 'pyspinw==1.1.0b2', or "
            f"pip install 'tasai[pyspinw]'); importing it failed: {exc}") from None
    return pyspinw


class PySpinWModel(ForwardModel):
    """LSWT of a :class:`MagnetDescription` on pyspinw's Rust core."""

    def __init__(self, description: MagnetDescription, name: str = "custom", cache_size: int = 64,
                 stability: Callable[[Mapping[str, float]], tuple[str, str] | None] | None = None,
                 floor: Callable[[Mapping[str, float]], float] | None = None, conventions: str = ""):
        self._ps = _import_pyspinw()
        from pyspinw.exchange import Exchange   # the general 3x3 exchange (not exported at the top level)
        self._exchange_class = Exchange
        self._rotating = description.uses_rotating_frame()
        self._gs_cache: dict[tuple, dict] = {}
        if description.order == "spiral" and description.frame == "rotating" and description.two_k_is_G():
            import warnings
            warnings.warn(f"{name}: spiral with 2k = G (k = {list(description.propagation)}) in the rotating "
                          f"frame: PySpinW's energies are right but its intensities are not (the in-plane "
                          f"component comes out 1.5x); use frame = 'supercell'", stacklevel=2)
        self.desc = description
        self.name = name
        self.param_names = tuple(description.params)
        self.cache_size = cache_size
        self._cache: OrderedDict[tuple, Any] = OrderedDict()
        self._stability = stability
        self._floor = floor
        self.n_modes = description.n_magnetic()
        self.conventions = conventions or (
            "H = sum_bonds S_i^T M S_j + sum S^T A S, J > 0 AFM, bonds once; single-ion " + description.single_ion +
            " (renormalized: gap D(2S-1)); E > 0 modes; weight = S_perp per spin" +
            (" / (S/2)" if description.weight_unit != "spin" else "") + " (no Bose, no form factor)")
        self.builds = 0

    # ---- parameters
    def _values(self, params: Mapping[str, float], where: str = "params") -> dict[str, float]:
        p = self.finite_params(params, where)
        for s in self.desc.magnetic_sites():
            S = self.desc.value(s.S, p)
            if S <= 0:
                key = f"{where}.{s.S}" if isinstance(s.S, str) else "description.sites.S"
                raise ConfigError(key, f"spin length of site {s.name!r} must be > 0, got {S}", value=S)
        return p

    def check_params(self, params, where="params"):
        out = super().check_params(params, where)
        self._values(out, where)
        if self._stability is not None:
            bad = self._stability(out)
            if bad is not None:
                raise ConfigError(f"{where}.{bad[0]}", bad[1], value=out[bad[0]])
        return out

    # ---- building
    def hamiltonian(self, p: Mapping[str, float]):
        key = tuple(p[n] for n in self.param_names)
        ham = self._cache.get(key)
        if ham is not None:
            self._cache.move_to_end(key)
            return ham
        ham = self._build(p)
        self.builds += 1
        self._cache[key] = ham
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return ham

    def ground_state(self, p: Mapping[str, float]) -> dict | None:
        """The classical ground state used at ``p`` (``ground_state = "minimize"``), else None."""
        if self.desc.ground_state != "minimize":
            return None
        key = tuple(p[n] for n in self.param_names)
        gs = self._gs_cache.get(key)
        if gs is None:
            from tasai.api import minimise_ground_state
            gs = self._gs_cache[key] = minimise_ground_state(self.desc, p)
            if len(self._gs_cache) > self.cache_size:
                self._gs_cache.pop(next(iter(self._gs_cache)))
        return gs

    def _build(self, p):
        ps = self._ps
        d = self.desc
        lat = tuple(d.lattice) + ((90.0, 90.0, 90.0) if len(d.lattice) == 3 else ())
        cell = ps.UnitCell(*lat)
        size = d.supercell_size()
        gs = self.ground_state(p)
        pattern = d.moment_pattern(p, None if gs is None else gs["directions"])
        msites = d.magnetic_sites()
        sites = {}
        for s in msites:
            m0 = pattern[s.name][0, 0, 0]
            sites[s.name] = ps.Site(*s.position, *m0, name=s.name)
        supercell = None
        if self._rotating:
            k = np.asarray(d.propagation if gs is None or gs["k"] is None else gs["k"], float)
            supercell = ps.helical_supercell(np.asarray(d.spiral_axis_unit(), float), k)
        elif size != (1, 1, 1):
            supercell = ps.DirectSupercell(*size)
            for s in msites:
                setter = supercell.spins_for(sites[s.name])
                pat = pattern[s.name]
                for idx in np.ndindex(*size):
                    setter[idx] = tuple(pat[idx])
        structure = ps.Structure(list(sites.values()), cell, supercell=supercell)
        names = [s.name for s in msites]
        exchanges = []
        for b in d.bonds():
            s1, s2 = sites[names[b.i]], sites[names[b.j]]
            if d.is_heisenberg(b.entry):
                exchanges.append(ps.HeisenbergExchange(s1, s2, j=d.value(d.couplings[b.entry].J, p),
                                                       cell_offset=b.offset))
            else:
                exchanges.append(self._exchange_class(s1, s2, b.offset, d.bond_matrix(b, p)))
        anis = [ps.Anisotropy(sites[s.name], d.site_anisotropy(i, p, "classical"))
                for i, s in enumerate(msites) if d.has_single_ion(i)]
        return ps.Hamiltonian(structure, exchanges, anis)

    # ---- evaluation
    def modes(self, params: Mapping[str, float], hkl) -> Modes:
        p = self._values(params)
        q = as_hkl(hkl)
        n = self.n_modes
        if self._stability is not None and self._stability(p) is not None:
            unstable = True
        else:
            unstable = False
        ham = self.hamiltonian(p)
        E, I = ham._energies_and_intensities(q_vectors=np.ascontiguousarray(q), use_rust=True,
                                             use_rotating=self._rotating, intensity_unit="spin",
                                             components="Sperp")
        E = np.real(np.asarray(E))
        I = np.real(np.asarray(I))
        if E.ndim == 1:
            E, I = E[None, :], I[None, :]
        order = np.argsort(E, axis=1)[:, -n:]
        e = np.take_along_axis(E, order, 1)
        w = np.take_along_axis(I, order, 1)
        if not (np.all(np.isfinite(e)) and np.all(np.isfinite(w))):
            bad = np.where(~(np.isfinite(e).all(1) & np.isfinite(w).all(1)))[0]
            raise ConfigError("params", f"pyspinw returned non-finite modes at {len(bad)} q points (first "
                                        f"{q[bad[0]].tolist()}) for {p}: the ordered state is probably unstable")
        e = np.maximum(e, 0.0)
        w = np.maximum(w, 0.0)
        w = self.desc.lswt_weights(e, w, p, None if self._floor is None else self._floor(p))
        if unstable:
            w = np.zeros_like(w)
        return Modes(e, w)


_CHAIN_CONVENTIONS = ("AFM chain along a (3x3x6 A, S = 1, k = (1/2,0,0)), J1 > 0 AFM, D easy axis c with gap "
                      "convention D(2S-1); weight S_perp per spin, Goldstone floor 2 pi S J1 q_res")

#: what each preset's model reports as its conventions
PRESET_CONVENTIONS = {
    "fm_square": "as analytic fm_square (J > 0 FM, D(2S-1), weight S_perp/(S/2))",
    "afm_square": "as analytic afm_square (J > 0 AFM, D(2S-1), weight S_perp per spin, Goldstone floor v q_res/2), "
                  "2x2 DirectSupercell",
    "blind_pyspinw_single": _CHAIN_CONVENTIONS,
    "blind_pyspinw_gapped": _CHAIN_CONVENTIONS,
}


def make(model: str, description=None, lattice=None, q_res=None, cache_size: int = 64) -> PySpinWModel:
    """``factory(model, **backend_options)`` of the pyspinw backend."""
    if model == "custom":
        if description is None:
            raise ConfigError("backend_options.description", "model 'custom' needs a description (a table or a "
                                                            ".toml/.py file path)")
        if lattice is not None or q_res is not None:
            raise ConfigError("backend_options", "lattice / q_res apply to the presets only; put the lattice "
                                                 "in the description")
        return PySpinWModel(parse_magnet_description(description), "custom", cache_size)
    if model not in MAGNET_PRESETS:
        raise ConfigError("model", f"unknown pyspinw model {model!r};"
                                   f"{did_you_mean(model, ('custom',) + MAGNET_PRESETS)} choose 'custom' or a preset: "
                                   f"{list(MAGNET_PRESETS)}", value=model)
    if description is not None:
        raise ConfigError("backend_options.description", f"preset {model!r} takes no description; use "
                                                        f"model = 'custom'")
    preset = magnet_preset(model, lattice, q_res)
    return PySpinWModel(preset.description, model, cache_size, stability=preset.stability, floor=preset.floor,
                        conventions=PRESET_CONVENTIONS[model])


@hookimpl
def tasai_forward_backends():
    yield BackendSpec(name="pyspinw", factory=make, options=PySpinWOptions,
                      summary="linear spin-wave theory on PySpinW's Rust core (user description or presets)",
                      models=("custom",) + MAGNET_PRESETS)
