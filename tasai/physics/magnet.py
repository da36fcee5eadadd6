"""The magnet description format shared by the linear spin-wave (LSWT) backends, and its presets.

A :class:`MagnetDescription` is one magnet as an LSWT backend needs it: the chemical cell, the magnetic
sites with their spin lengths and ordered moments, the bilinear couplings (each bond once), the
single-ion anisotropies, and the names of the parameters the numbers may refer to.  The ``pyspinw`` and
``sunny`` backends both take it as ``backend_options.description`` (``model = "custom"``) and build their
Hamiltonian from it; a third-party LSWT backend can take the same tables.  In TOML::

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

Conventions: H = sum_bonds J S_i.S_j - sum_i D_i (n_i.S_i)^2, J > 0 antiferromagnetic; the gap convention
of D is tasai's renormalised D(2S-1); cell R of the supercell carries direction * cos(2 pi k.R) (so k
components are 0 or 1/2: collinear commensurate order).  The ordered state is taken as given, not
minimised.  Weights: S_perp per spin, or per S/2 with ``weight_unit = "spin/(S/2)"``; ``omega_floor``
(meV) caps a Goldstone mode's 1/omega weight at 1/omega_floor (:meth:`MagnetDescription.lswt_weights`).

The presets (:data:`MAGNET_PRESETS`, built by :func:`magnet_preset`) are the analytic models'
``fm_square`` and ``afm_square`` with the same parameters, signs and weights, and the paper's PySpinW
blind-benchmark truths ``blind_pyspinw_single`` and ``blind_pyspinw_gapped`` (lattice 3 x 3 x 6 A, S = 1,
k = (1/2, 0, 0) AFM chain along a; parameters J1, and J1, D).  Each comes with its stability rule (an
unstable parameter set gets zero weight, and ``check_params`` refuses it) and its Goldstone floor.
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Callable, Literal, Mapping, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tasai.errors import ConfigError, did_you_mean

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


class MagnetDescription(_D):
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

    # ---- evaluation at parameter values p (what a backend builds its Hamiltonian from)
    def value(self, v: Value, p: Mapping[str, float]) -> float:
        """A number, or the value of parameter ``"name"`` / minus that of ``"-name"`` in ``p``."""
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
        """Magnetic sites in the supercell (= the number of LSWT modes with E > 0)."""
        return len(self.sites) * int(np.prod(self.supercell_size()))

    def lswt_weights(self, e: np.ndarray, w: np.ndarray, p: Mapping[str, float],
                     floor: float | None = None) -> np.ndarray:
        """The description's weight conventions applied to LSWT weights ``w`` at energies ``e`` (same
        shape): divided by S/2 (the mean spin length) with ``weight_unit = "spin/(S/2)"``, then scaled by
        min(1, e / floor) where floor (meV) is ``floor`` (a preset's Goldstone floor) or else
        ``omega_floor``."""
        if self.weight_unit != "spin":
            Sbar = float(np.mean([self.value(s.S, p) for s in self.sites]))
            w = w / (Sbar / 2)
        floor = self.omega_floor if floor is None else floor
        if floor > 0:
            w = w * np.minimum(1.0, e / floor)
        return w


def parse_magnet_description(desc: Any, where: str = "backend_options.description") -> MagnetDescription:
    """A TOML table (dict), a :class:`MagnetDescription`, or the path of a ``.toml`` file holding that table
    or of a ``.py`` file defining a dict ``DESCRIPTION`` (executed: only use your own files) -> a validated
    :class:`MagnetDescription`.  Errors are one :class:`ConfigError` naming ``where`` plus the bad field."""
    if isinstance(desc, MagnetDescription):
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
        return MagnetDescription.model_validate(desc)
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


#: the preset magnets, by name (``model`` of the LSWT backends besides ``custom``)
MAGNET_PRESETS = ("fm_square", "afm_square", "blind_pyspinw_single", "blind_pyspinw_gapped")

#: a stability rule: parameter values -> None when the ordered state is stable, else (parameter, reason)
Stability = Callable[[Mapping[str, float]], tuple[str, str] | None]


class MagnetPreset(NamedTuple):
    """A preset magnet: its description, its stability rule and its Goldstone floor (meV, from the
    parameter values; None: the description's ``omega_floor``)."""
    description: MagnetDescription
    stability: Stability
    floor: Callable[[Mapping[str, float]], float] | None


def magnet_preset(name: str, lattice=None, q_res: float | None = None) -> MagnetPreset:
    """The preset magnet ``name`` (one of :data:`MAGNET_PRESETS`).

    ``lattice`` (a, b, c in A; default 4, 4, 10) applies to ``fm_square`` and ``afm_square`` only; ``q_res``
    (r.l.u., default 0.01), the Goldstone regularisation radius, to ``afm_square`` (floor v q_res / 2, as
    the analytic model) and the chains (floor 2 pi S J1 q_res).  A bad name or an option the preset does
    not take is one :class:`ConfigError` naming the ``backend_options`` key."""
    if name not in MAGNET_PRESETS:
        raise ConfigError("model", f"unknown magnet preset {name!r};{did_you_mean(name, MAGNET_PRESETS)} "
                                   f"choose one of {list(MAGNET_PRESETS)}", value=name)
    if name in ("fm_square", "afm_square"):
        if lattice is not None and (len(lattice) != 3 or min(lattice) <= 0):
            raise ConfigError("backend_options.lattice", f"need three positive lengths, got {lattice!r}")
        if name == "fm_square":
            if q_res is not None:
                raise ConfigError("backend_options.q_res", "q_res applies to afm_square only")
            return MagnetPreset(parse_magnet_description(_square(False, lattice)), _fm_square_stable, None)
        stable, floor = _afm_square_extra(0.01 if q_res is None else float(q_res))
        return MagnetPreset(parse_magnet_description(_square(True, lattice)), stable, floor)
    if lattice is not None:
        raise ConfigError("backend_options.lattice", f"preset {name!r} has its own lattice (3 x 3 x 6 A)")
    return MagnetPreset(parse_magnet_description(_chain(name.endswith("gapped"))), _chain_stable,
                        _chain_floor(0.01 if q_res is None else float(q_res)))
