"""PySpinW forward backend: linear spin-wave theory of a user-described magnet on pyspinw's Rust core.

``backend = "pyspinw"`` with ``model`` one of

* ``custom``: the magnet is described in ``backend_options.description``, either a TOML table (inline
  in the experiment config) or the path of a ``.toml`` file holding that table, or of a ``.py`` file that
  defines a dict ``DESCRIPTION`` (the file is executed: only use your own files);
* the presets ``fm_square`` and ``afm_square`` (same parameters, conventions and weights as the analytic
  models of the same name), ``blind_pyspinw_single`` and ``blind_pyspinw_gapped`` (the paper's PySpinW
  blind-benchmark truths: lattice 3 x 3 x 6 A, S = 1, k = (1/2, 0, 0) AFM chain along a; parameters J1,
  and J1, D).

The description (see :class:`Description`; ``examples/descriptions/pyspinw_afm.toml`` is a worked example)::

    lattice = [4.0, 4.0, 10.0]            # a, b, c (A) [, alpha, beta, gamma (deg)]
    params = ["J1", "J2", "D", "S"]       # the model's parameters, in this order
    propagation = [0.5, 0.5, 0.0]         # optional commensurate k with components 0 or 1/2
    supercell = [2, 2, 1]                 # optional; default from k
    [[sites]]                             # magnetic sites of the chemical cell
    name = "Fe"; position = [0, 0, 0]; S = "S"; direction = [0, 0, 1]
    [[moments]]                           # optional explicit per-supercell-cell moment directions
    site = "Fe"; cell = [1, 0, 0]; direction = [0, 0, -1]
    [[couplings]]                         # each bond once; J > 0 antiferromagnetic
    sites = ["Fe", "Fe"]; offset = [1, 0, 0]; J = "J1"     # a number, "name" or "-name"
    [[anisotropy]]                        # -D (n.S)^2, D > 0 easy axis n
    site = "Fe"; axis = [0, 0, 1]; D = "D"

Conventions
-----------
* H = sum_bonds J S_i.S_j - sum_i D_i (n_i.S_i)^2: J > 0 antiferromagnetic (PySpinW and Sunny agree), every
  bond listed once (pyspinw adds the reverse bond).  The presets map tasai's model signs onto this
  (``fm_square`` uses J = -J1, -J2).
* Gap convention: tasai's renormalised D(2S-1); the backend passes pyspinw a = -D (1 - 1/(2S)) (pyspinw's
  own convention is plain LSWT, a gap 2SD).
* Ordered state: the moments are placed as described, cell R of the supercell gets direction *
  cos(2 pi k.R) (so k components must be 0 or 1/2: collinear commensurate order, computed in a
  ``DirectSupercell``; the rotating frame is never used, because pyspinw's rotating-frame intensities
  are 1.25x too large for k = 1/2).  The state is taken as given, not minimised: for ``custom`` it is
  the user's responsibility that it is the ground state.  The presets check stability like the
  analytic models (zero weight when unstable).
* Modes: the E > 0 half of the spectrum (the largest half of the sorted eigenvalues), as many modes as
  magnetic sites in the supercell (folded copies carry ~zero weight).  Weights: the S_perp correlation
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

import math
import tomllib
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, Literal, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tasai.api import (as_hkl, BackendSpec, ConfigError, did_you_mean, ForwardModel, hookimpl, MissingDependencyError,
                       Modes)

Vec3 = tuple[float, float, float]
Int3 = tuple[int, int, int]
Value = float | str


class _D(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SiteDesc(_D):
    name: str = Field(min_length=1)
    position: Vec3 = (0.0, 0.0, 0.0)
    S: Value = Field(description="spin length: a number or a parameter name")
    direction: Vec3 = (0.0, 0.0, 1.0)


class MomentDesc(_D):
    site: str
    cell: Int3
    direction: Vec3


class CouplingDesc(_D):
    sites: tuple[str, str]
    offset: Int3 = (0, 0, 0)
    J: Value = Field(description="meV, J > 0 antiferromagnetic; a number, 'name' or '-name'")


class AnisotropyDesc(_D):
    site: str
    axis: Vec3 = (0.0, 0.0, 1.0)
    D: Value = Field(description="meV, D > 0 easy axis, gap convention D(2S-1); a number, 'name' or '-name'")


class Description(_D):
    """A magnet for LSWT: cell, ordered moments, bilinear couplings, single-ion anisotropy, parameters."""
    lattice: tuple[float, ...] = Field(description="a, b, c (A) and optionally alpha, beta, gamma (deg)")
    params: list[str] = Field(default_factory=list, description="parameter names, in order")
    sites: list[SiteDesc] = Field(min_length=1)
    propagation: Vec3 | None = None
    supercell: Int3 | None = None
    moments: list[MomentDesc] = Field(default_factory=list)
    couplings: list[CouplingDesc] = Field(default_factory=list)
    anisotropy: list[AnisotropyDesc] = Field(default_factory=list)
    weight_unit: Literal["spin", "spin/(S/2)"] = "spin"
    omega_floor: float = Field(default=0.0, ge=0, description="meV; Goldstone weight cap, see module docs")

    @field_validator("lattice")
    @classmethod
    def _lat(cls, v):
        if len(v) not in (3, 6):
            raise ValueError(f"lattice needs 3 lengths or 3 lengths + 3 angles, got {len(v)} numbers")
        if min(v[:3]) <= 0:
            raise ValueError(f"lattice lengths must be > 0, got {list(v[:3])}")
        if len(v) == 6 and not all(0 < x < 180 for x in v[3:]):
            raise ValueError(f"lattice angles must be in (0, 180) degrees, got {list(v[3:])}")
        return v

    @model_validator(mode="after")
    def _refs(self):
        names = [s.name for s in self.sites]
        if len(set(names)) != len(names):
            raise ValueError(f"site names must be unique, got {names}")
        if len(set(self.params)) != len(self.params):
            raise ValueError(f"params must be unique, got {self.params}")
        for s in self.sites:
            if np.linalg.norm(s.direction) == 0:
                raise ValueError(f"site {s.name!r}: direction must be non-zero")
        for i, c in enumerate(self.couplings):
            for s in c.sites:
                if s not in names:
                    raise ValueError(f"couplings[{i}]: unknown site {s!r}; sites are {names}")
            if c.sites[0] == c.sites[1] and tuple(c.offset) == (0, 0, 0):
                raise ValueError(f"couplings[{i}]: a site cannot couple to itself in the same cell")
        for i, a in enumerate(self.anisotropy):
            if a.site not in names:
                raise ValueError(f"anisotropy[{i}]: unknown site {a.site!r}; sites are {names}")
            if np.linalg.norm(a.axis) == 0:
                raise ValueError(f"anisotropy[{i}]: axis must be non-zero")
        for i, m in enumerate(self.moments):
            if m.site not in names:
                raise ValueError(f"moments[{i}]: unknown site {m.site!r}; sites are {names}")
        used = set()
        for v in [s.S for s in self.sites] + [c.J for c in self.couplings] + [a.D for a in self.anisotropy]:
            if isinstance(v, str):
                used.add(v.lstrip("-").strip())
        undeclared = sorted(used - set(self.params))
        if undeclared:
            raise ValueError(f"parameters {undeclared} are used but not listed in params {self.params}")
        unused = [p for p in self.params if p not in used]
        if unused:
            raise ValueError(f"params {unused} are listed but used by no site, coupling or anisotropy")
        if self.propagation is not None:
            for x in self.propagation:
                if not (math.isclose(x % 1.0, 0.0, abs_tol=1e-9) or math.isclose(x % 1.0, 0.5, abs_tol=1e-9)
                        or math.isclose(x % 1.0, 1.0, abs_tol=1e-9)):
                    raise ValueError(f"propagation {list(self.propagation)}: components must be 0 or 1/2 "
                                     f"(collinear commensurate order); give explicit supercell + moments instead")
        sc = self.supercell_size()
        for i, m in enumerate(self.moments):
            if any(not (0 <= c < n) for c, n in zip(m.cell, sc)):
                raise ValueError(f"moments[{i}].cell {list(m.cell)} is outside the supercell {list(sc)}")
        return self

    def supercell_size(self) -> Int3:
        need = (1, 1, 1) if self.propagation is None else tuple(
            2 if math.isclose(x % 1.0, 0.5, abs_tol=1e-9) else 1 for x in self.propagation)
        if self.supercell is None:
            return need
        for n, m in zip(self.supercell, need):
            if n < 1 or n % m:
                raise ValueError(f"supercell {list(self.supercell)} is incompatible with propagation "
                                 f"{list(self.propagation)} (needs multiples of {list(need)})")
        return tuple(self.supercell)

    # ---- evaluation helpers shared with the Sunny backend
    def value(self, v: Value, p: Mapping[str, float]) -> float:
        if isinstance(v, str):
            s = v.strip()
            neg = s.startswith("-")
            return -float(p[s.lstrip("-").strip()]) if neg else float(p[s])
        return float(v)

    def moment_pattern(self, p: Mapping[str, float]) -> dict[str, np.ndarray]:
        """site name -> (n_a, n_b, n_c, 3) moment vectors (length S) in every supercell cell."""
        sc = self.supercell_size()
        k = np.zeros(3) if self.propagation is None else np.asarray(self.propagation, float)
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in sc], indexing="ij"), -1)  # (na, nb, nc, 3)
        sign = np.rint(np.cos(2 * np.pi * idx @ k))
        out = {}
        for s in self.sites:
            S = self.value(s.S, p)
            d = np.asarray(s.direction, float)
            d = d / np.linalg.norm(d)
            out[s.name] = sign[..., None] * S * d
        for m in self.moments:
            d = np.asarray(m.direction, float)
            if np.linalg.norm(d) == 0:
                raise ConfigError("description.moments", f"direction of site {m.site!r} cell {list(m.cell)} is zero")
            S = self.value(next(s.S for s in self.sites if s.name == m.site), p)
            out[m.site][tuple(m.cell)] = S * d / np.linalg.norm(d)
        return out

    def n_magnetic(self) -> int:
        return len(self.sites) * int(np.prod(self.supercell_size()))


def parse_description(desc: Any, where: str = "backend_options.description") -> Description:
    """A TOML table (dict), a Description, or a path to a .toml / .py file -> validated Description."""
    if isinstance(desc, Description):
        return desc
    if isinstance(desc, (str, Path)):
        path = Path(desc).expanduser()
        if not path.is_file():
            raise ConfigError(where, f"description file {str(path)!r} does not exist", value=str(desc))
        if path.suffix == ".toml":
            try:
                desc = tomllib.loads(path.read_text())
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError(where, f"{path}: invalid TOML: {exc}") from None
        elif path.suffix == ".py":
            ns: dict[str, Any] = {"__file__": str(path)}
            exec(compile(path.read_text(), str(path), "exec"), ns)  # the user's own file, by design
            if not isinstance(ns.get("DESCRIPTION"), dict):
                raise ConfigError(where, f"{path} must define a dict DESCRIPTION")
            desc = ns["DESCRIPTION"]
        else:
            raise ConfigError(where, f"description file must end in .toml or .py, got {path.name!r}")
    if not isinstance(desc, dict):
        raise ConfigError(where, f"expected a table or a file path, got {type(desc).__name__}")
    try:
        return Description.model_validate(desc)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        key = f"{where}.{loc}" if loc else where
        raise ConfigError(key, err["msg"].removeprefix("Value error, "), value=err.get("input")) from None


# ---------------------------------------------------------------------------------------------- presets


def _square(afm: bool, lattice) -> dict:
    sgn = "" if afm else "-"
    d = {"lattice": list(lattice or (4.0, 4.0, 10.0)), "params": ["J1", "J2", "D", "S"],
         "sites": [{"name": "M", "S": "S", "direction": [0, 0, 1]}],
         "couplings": [{"sites": ["M", "M"], "offset": o, "J": sgn + j}
                       for j, offs in (("J1", ([1, 0, 0], [0, 1, 0])), ("J2", ([1, 1, 0], [1, -1, 0])))
                       for o in offs],
         "anisotropy": [{"site": "M", "axis": [0, 0, 1], "D": "D"}]}
    if afm:
        d["propagation"] = [0.5, 0.5, 0.0]
    else:
        d["weight_unit"] = "spin/(S/2)"
    return d


def _chain(gapped: bool) -> dict:
    d = {"lattice": [3.0, 3.0, 6.0], "params": ["J1", "D"] if gapped else ["J1"],
         "sites": [{"name": "M", "S": 1.0, "direction": [0, 0, 1]}], "propagation": [0.5, 0.0, 0.0],
         "couplings": [{"sites": ["M", "M"], "offset": [1, 0, 0], "J": "J1"}]}
    if gapped:
        d["anisotropy"] = [{"site": "M", "axis": [0, 0, 1], "D": "D"}]
    return d


def _afm_square_extra(q_res: float):
    def stable(p):
        if p["J1"] <= 0:
            return "J1", f"J1 = {p['J1']} <= 0: the Neel state needs antiferromagnetic J1 > 0"
        if p["J2"] >= p["J1"] / 2:
            return "J2", f"J2 = {p['J2']} >= J1/2 = {p['J1'] / 2}: the Neel state is unstable (need J2 < J1/2)"
        if p["D"] < 0:
            return "D", f"D = {p['D']} < 0: easy-plane anisotropy, the Neel state along c is unstable"
        return None

    def floor(p):  # the analytic model's omega_min = v q_res / 2
        return np.pi * p["S"] * q_res * math.sqrt(max(8 * p["J1"] * (p["J1"] - 2 * p["J2"]), 0.0))
    return stable, floor


def _fm_square_stable(p):
    if p["J1"] < 0:
        return "J1", f"J1 = {p['J1']} < 0: the ferromagnetic state is unstable (need J1 >= 0)"
    if p["J1"] + 2 * p["J2"] < 0:
        return "J2", f"J2 = {p['J2']} < -J1/2: the ferromagnetic state is unstable (need J1 + 2 J2 >= 0)"
    if p["D"] * (2 * p["S"] - 1) < 0:
        return "D", f"D = {p['D']}: D(2S-1) < 0 is easy-plane, the moment along c is unstable"
    return None


def _chain_floor(q_res: float):
    def floor(p):  # gapless cone omega ~ 2SJ |2 pi q| near k: v = 4 pi S J1, floor v q_res / 2 (S = 1)
        return 2 * np.pi * 1.0 * max(p["J1"], 0.0) * q_res
    return floor


def _chain_stable(p):
    if p["J1"] <= 0:
        return "J1", f"J1 = {p['J1']} <= 0: the k = (1/2, 0, 0) chain needs antiferromagnetic J1 > 0"
    if p.get("D", 0.0) < 0:
        return "D", f"D = {p['D']} < 0: easy-plane anisotropy, the moment along c is unstable"
    return None


PRESETS = ("fm_square", "afm_square", "blind_pyspinw_single", "blind_pyspinw_gapped")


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


def _import_pyspinw():
    try:
        import logging
        import warnings
        logging.getLogger("pyspinw").setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import pyspinw  # noqa: F401
    except Exception as exc:  # ImportError or a broken binary dependency (libGL, ...)
        raise MissingDependencyError(
            f"backend 'pyspinw' needs the pyspinw package (pip install 'pyspinw==1.1.0b2', or "
            f"pip install 'tasai[pyspinw]'); importing it failed: {exc}") from None
    return pyspinw


class PySpinWModel(ForwardModel):
    """LSWT of a :class:`Description` on pyspinw's Rust core."""

    def __init__(self, description: Description, name: str = "custom", cache_size: int = 64,
                 stability: Callable[[Mapping[str, float]], tuple[str, str] | None] | None = None,
                 floor: Callable[[Mapping[str, float]], float] | None = None, conventions: str = ""):
        self._ps = _import_pyspinw()
        self.desc = description
        self.name = name
        self.param_names = tuple(description.params)
        self.cache_size = cache_size
        self._cache: OrderedDict[tuple, Any] = OrderedDict()
        self._stability = stability
        self._floor = floor
        self.n_modes = description.n_magnetic()
        self.conventions = conventions or (
            "H = sum_bonds J S_i.S_j - sum D (n.S)^2, J > 0 AFM, bonds once; gap D(2S-1) (pyspinw "
            "a = -D(1-1/(2S))); E > 0 modes; weight = S_perp per spin" +
            (" / (S/2)" if description.weight_unit != "spin" else "") + " (no Bose, no form factor)")
        self.builds = 0

    # ---- parameters
    def _values(self, params: Mapping[str, float], where: str = "params") -> dict[str, float]:
        missing = [n for n in self.param_names if n not in params]
        if missing:
            raise ConfigError(where, f"model {self.name!r} needs parameters {missing}; it takes "
                                     f"{list(self.param_names)}")
        p = {n: float(params[n]) for n in self.param_names}
        for n, v in p.items():
            if not np.isfinite(v):
                raise ConfigError(f"{where}.{n}", f"{n} = {v!r} must be finite", value=v)
        for s in self.desc.sites:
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

    def _build(self, p):
        ps = self._ps
        d = self.desc
        lat = tuple(d.lattice) + ((90.0, 90.0, 90.0) if len(d.lattice) == 3 else ())
        cell = ps.UnitCell(*lat)
        size = d.supercell_size()
        pattern = d.moment_pattern(p)
        sites, spin = {}, {}
        for s in d.sites:
            S = d.value(s.S, p)
            m0 = pattern[s.name][0, 0, 0]
            sites[s.name] = ps.Site(*s.position, *m0, name=s.name)
            spin[s.name] = S
        supercell = None
        if size != (1, 1, 1):
            supercell = ps.DirectSupercell(*size)
            for s in d.sites:
                setter = supercell.spins_for(sites[s.name])
                pat = pattern[s.name]
                for idx in np.ndindex(*size):
                    setter[idx] = tuple(pat[idx])
        structure = ps.Structure(list(sites.values()), cell, supercell=supercell)
        exchanges = [ps.HeisenbergExchange(sites[c.sites[0]], sites[c.sites[1]], j=d.value(c.J, p),
                                           cell_offset=tuple(int(x) for x in c.offset)) for c in d.couplings]
        anis = []
        for a in d.anisotropy:
            S = spin[a.site]
            ax = np.asarray(a.axis, float)
            anis.append(ps.AxisMagnitudeAnisotropy(sites[a.site], a=-d.value(a.D, p) * (1 - 1 / (2 * S)),
                                                   direction=ax / np.linalg.norm(ax)))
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
                                             use_rotating=False, intensity_unit="spin", components="Sperp")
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
        if self.desc.weight_unit != "spin":
            Sbar = float(np.mean([self.desc.value(s.S, p) for s in self.desc.sites]))
            w = w / (Sbar / 2)
        floor = self._floor(p) if self._floor is not None else self.desc.omega_floor
        if floor > 0:
            w = w * np.minimum(1.0, e / floor)
        if unstable:
            w = np.zeros_like(w)
        return Modes(e, w)


def make(model: str, description=None, lattice=None, q_res=None, cache_size: int = 64) -> PySpinWModel:
    """``factory(model, **backend_options)`` of the pyspinw backend."""
    if model == "custom":
        if description is None:
            raise ConfigError("backend_options.description", "model 'custom' needs a description (a table or a "
                                                            ".toml/.py file path)")
        if lattice is not None or q_res is not None:
            raise ConfigError("backend_options", "lattice / q_res apply to the presets only; put the lattice "
                                                 "in the description")
        return PySpinWModel(parse_description(description), "custom", cache_size)
    if model not in PRESETS:
        raise ConfigError("model", f"unknown pyspinw model {model!r};{did_you_mean(model, ('custom',) + PRESETS)} choose 'custom' or a preset: "
                                   f"{list(PRESETS)}", value=model)
    if description is not None:
        raise ConfigError("backend_options.description", f"preset {model!r} takes no description; use "
                                                        f"model = 'custom'")
    if model in ("fm_square", "afm_square"):
        if lattice is not None and (len(lattice) != 3 or min(lattice) <= 0):
            raise ConfigError("backend_options.lattice", f"need three positive lengths, got {lattice!r}")
        if model == "fm_square":
            if q_res is not None:
                raise ConfigError("backend_options.q_res", "q_res applies to afm_square only")
            return PySpinWModel(parse_description(_square(False, lattice)), model, cache_size,
                                stability=_fm_square_stable,
                                conventions="as analytic fm_square (J > 0 FM, D(2S-1), weight S_perp/(S/2))")
        stable, floor = _afm_square_extra(0.01 if q_res is None else float(q_res))
        return PySpinWModel(parse_description(_square(True, lattice)), model, cache_size, stability=stable,
                            floor=floor, conventions="as analytic afm_square (J > 0 AFM, D(2S-1), weight S_perp "
                                                     "per spin, Goldstone floor v q_res/2), 2x2 DirectSupercell")
    if lattice is not None:
        raise ConfigError("backend_options.lattice", f"preset {model!r} has its own lattice (3 x 3 x 6 A)")
    return PySpinWModel(parse_description(_chain(model.endswith("gapped"))), model, cache_size,
                        stability=_chain_stable, floor=_chain_floor(0.01 if q_res is None else float(q_res)),
                        conventions="AFM chain along a (3x3x6 A, S = 1, k = (1/2,0,0)), J1 > 0 AFM, D easy axis "
                                    "c with gap convention D(2S-1); weight S_perp per spin, Goldstone floor "
                                    "2 pi S J1 q_res")


@hookimpl
def tasai_forward_backends():
    yield BackendSpec(name="pyspinw", factory=make, options=PySpinWOptions,
                      summary="linear spin-wave theory on PySpinW's Rust core (user description or presets)",
                      models=("custom",) + PRESETS)
