"""The magnet description format shared by the linear spin-wave (LSWT) backends, and its presets.

A :class:`MagnetDescription` is one magnet as an LSWT code needs it: the chemical cell, the magnetic
sites with their spin lengths and ordered moments, the bilinear couplings (each bond once, as a scalar J,
or J + Dzyaloshinskii-Moriya vector + symmetric anisotropic part, or a full 3x3 matrix; listed bond by
bond or generated for a whole distance shell), the single-ion anisotropies (easy axis, easy plane,
K_xx/K_yy/K_zz or a full 3x3 matrix), and the names of the parameters the numbers may refer to.  The
``pyspinw``, ``sunny`` and ``two_sublattice`` backends take it as ``backend_options.description``
(``model = "custom"``); docs/magnets.md is the user's guide.  In TOML::

    lattice = [4.1285, 4.1285, 6.6515, 90, 90, 120]   # a, b, c (A) [, alpha, beta, gamma (deg)]
    params = ["J1", "J2", "D", "S"]       # the model's parameters, in this order
    spacegroup = 194                      # optional: sites are Wyckoff representatives, bonds class representatives
    propagation = [0.5, 0.5, 0.0]         # optional k (components 0 or 1/2 unless order = "spiral")
    supercell = [2, 2, 1]                 # optional; default from k
    order = "collinear"                   # or "spiral" with spiral_axis = [0, 0, 1] and frame = "auto"
    ground_state = "given"                # or "minimize": the classical ground state of the couplings
    single_ion = "renormalized"           # or "classical" (see Conventions)
    [[sites]]                             # magnetic sites of the chemical cell
    name = "Fe"; position = [0, 0, 0]; S = "S"; direction = [0, 0, 1]
    [[moments]]                           # optional explicit per-supercell-cell moment directions
    site = "Fe"; cell = [1, 0, 0]; direction = [0, 0, -1]
    [[couplings]]                         # one bond, listed once; J > 0 antiferromagnetic
    sites = ["Fe", "Fe"]; offset = [1, 0, 0]; J = "J1"
    [[couplings]]                         # every bond of the 2nd distance shell (optionally: of these sites)
    shell = 2; J = "J2"
    [[couplings]]                         # J + DM vector + symmetric anisotropic part (or matrix = 3x3)
    sites = ["Fe", "Fe"]; offset = [0, 0, 1]; J = "J3"; DM = [0, 0, "Dz"]; G = [[0,0,0],[0,0,0],[0,0,"Gzz"]]
    [[anisotropy]]                        # -D (n.S)^2, D > 0 easy axis n
    site = "Fe"; axis = [0, 0, 1]; D = "D"
    [[anisotropy]]                        # +D (n.S)^2, D > 0 easy plane normal to n
    site = "Fe"; plane = [0, 0, 1]; D = "Dp"
    [[anisotropy]]                        # K_xx Sx^2 + K_yy Sy^2 + K_zz Sz^2, or matrix = 3x3 (S^T A S)
    site = "Fe"; K = ["Kx", 0, 0]         # or Kxx = "Kx" (Kyy, Kzz: 0 when absent)

Every number may be a number, a parameter name, or an arithmetic expression of the parameters
(``"-J1"``, ``"0.5*J2"``, ``"J1 - 2*J2"``, ``"sqrt(2)*D"``: + - * / **, parentheses, sqrt, sin, cos,
tan, exp, log, abs, pi).

Conventions (all explicit, all shared by the backends):

* H = sum_bonds S_i^T M S_j + sum_i S_i^T A_i S_i.  Each bond is listed (or generated) once and the code
  adds the reverse bond; J > 0 is antiferromagnetic.  M = J 1 + [DM]_x + G with [DM]_x the antisymmetric
  matrix of D.(S_i x S_j) (M_xy = D_z, M_yz = D_x, M_zx = D_y) and G symmetric (3 numbers: its diagonal).
* Vectors and matrices (moment directions, DM, G, anisotropy axes and matrices) are Cartesian: x along a,
  y in the a-b plane, z along a x b (SpinW's and PySpinW's frame).  ``offset`` and ``position`` are in
  lattice units.  A bond goes from site ``sites[0]`` in cell 0 to ``sites[1]`` in cell ``offset``.
* Distance shells: shell n is the n-th smallest distinct distance (to ``tolerance`` A, default 1e-3)
  between any two magnetic sites of the crystal; ``sites`` then keeps only the bonds between those two
  sites.  Shell couplings are isotropic (a DM vector has no meaning without a symmetry to orient it).
* Single-ion terms: ``single_ion = "renormalized"`` (the default, tasai's convention and Sunny's
  ``:dipole`` mode) multiplies every single-ion matrix by (1 - 1/(2S)) before the classical LSWT, so the
  easy-axis gap of ``-D (n.S)^2`` on a ferromagnet is D(2S-1), the quantum value; ``"classical"`` uses
  the matrix as written (SpinW's and PySpinW's plain LSWT: gap 2SD).
* Order: cell R of the supercell carries direction * cos(2 pi k.R) (so k components are 0 or 1/2:
  collinear commensurate order), unless ``[[moments]]`` give cells explicitly; with ``order = "spiral"``
  the cell-0 moment rotated about ``spiral_axis`` by 2 pi k.R (right-handed), in PySpinW's rotating frame
  where that is exact (:meth:`MagnetDescription.uses_rotating_frame`), else the commensurate supercell.
  ``ground_state = "given"`` takes the state as written, ``"minimize"`` the classical minimum
  (:mod:`tasai.physics.groundstate`).  With ``spacegroup`` the orbits, bond images (R M R^T) and
  single-ion images are expanded by :mod:`tasai.physics.spacegroup`.  Weights: S_perp per spin, or per S/2 with ``weight_unit =
  "spin/(S/2)"``; ``omega_floor`` (meV) caps a Goldstone mode's 1/omega weight at 1/omega_floor
  (:meth:`MagnetDescription.lswt_weights`).

The presets (:data:`MAGNET_PRESETS`, built by :func:`magnet_preset`) are the analytic models'
``fm_square`` and ``afm_square`` with the same parameters, signs and weights, and the paper's PySpinW
blind-benchmark truths ``blind_pyspinw_single`` and ``blind_pyspinw_gapped`` (lattice 3 x 3 x 6 A, S = 1,
k = (1/2, 0, 0) AFM chain along a; parameters J1, and J1, D).  Each comes with its stability rule (an
unstable parameter set gets zero weight, and ``check_params`` refuses it) and its Goldstone floor.
"""
from __future__ import annotations

import ast
import math
import operator
import tomllib
from pathlib import Path
from typing import Any, Callable, Literal, Mapping, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator

from tasai.errors import ConfigError, did_you_mean

Vec3 = tuple[float, float, float]
Int3 = tuple[int, int, int]
Value = float | str
VVec3 = tuple[Value, Value, Value]
VMat3 = tuple[VVec3, VVec3, VVec3]


# ---------------------------------------------------------------------------------------------- expressions

_BINOPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv,
           ast.Pow: operator.pow}
_UNOPS = {ast.USub: operator.neg, ast.UAdd: operator.pos}
_FUNCS = {"sqrt": math.sqrt, "sin": math.sin, "cos": math.cos, "tan": math.tan, "exp": math.exp,
          "log": math.log, "abs": abs}
_CONSTS = {"pi": math.pi}


def _check_expr(node: ast.AST, text: str) -> set[str]:
    """The parameter names an expression uses; ValueError naming the first construct it does not allow."""
    if isinstance(node, ast.Expression):
        return _check_expr(node.body, text)
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
        return set()
    if isinstance(node, ast.Name):
        return set() if node.id in _CONSTS else {node.id}
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        return _check_expr(node.left, text) | _check_expr(node.right, text)
    if isinstance(node, ast.UnaryOp) and type(node.op) in _UNOPS:
        return _check_expr(node.operand, text)
    if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in _FUNCS
            and len(node.args) == 1 and not node.keywords):
        return _check_expr(node.args[0], text)
    raise ValueError(f"expression {text!r}: {ast.unparse(node)!r} is not allowed (numbers, parameter names, "
                     f"+ - * / **, parentheses and {', '.join(sorted(_FUNCS))}, pi)")


def _eval_expr(node: ast.AST, p: Mapping[str, float]) -> float:
    if isinstance(node, ast.Expression):
        return _eval_expr(node.body, p)
    if isinstance(node, ast.Constant):
        return float(node.value)
    if isinstance(node, ast.Name):
        return _CONSTS[node.id] if node.id in _CONSTS else float(p[node.id])
    if isinstance(node, ast.BinOp):
        return _BINOPS[type(node.op)](_eval_expr(node.left, p), _eval_expr(node.right, p))
    if isinstance(node, ast.UnaryOp):
        return _UNOPS[type(node.op)](_eval_expr(node.operand, p))
    return float(_FUNCS[node.func.id](_eval_expr(node.args[0], p)))


_PARSED: dict[str, tuple[ast.AST, frozenset]] = {}


def parse_value(v: Value) -> tuple[ast.AST | None, frozenset]:
    """(parsed expression or None for a number, the parameter names it uses); ValueError if malformed."""
    if not isinstance(v, str):
        return None, frozenset()
    hit = _PARSED.get(v)
    if hit is None:
        try:
            tree = ast.parse(v.strip(), mode="eval")
        except SyntaxError:
            raise ValueError(f"expression {v!r} is not valid arithmetic") from None
        hit = _PARSED[v] = (tree, frozenset(_check_expr(tree, v)))
    return hit


def value_names(v) -> set[str]:
    """Parameter names used by a value, or by every value of a nested list/tuple of values."""
    if isinstance(v, (list, tuple)):
        return set().union(*[value_names(x) for x in v]) if v else set()
    if v is None:
        return set()
    return set(parse_value(v)[1])


def evaluate(v: Value, p: Mapping[str, float]) -> float:
    """A number, or the value of the expression ``v`` at parameter values ``p``."""
    tree, _ = parse_value(v)
    return float(v) if tree is None else _eval_expr(tree, p)


# ---------------------------------------------------------------------------------------------- lattice


def lattice_vectors(lattice) -> np.ndarray:
    """Rows a, b, c (A) in the Cartesian frame of the descriptions: x along a, y in the a-b plane, z along
    a x b (the frame of SpinW, PySpinW and ase's ``cellpar_to_cell``)."""
    a, b, c = lattice[:3]
    al, be, ga = np.radians(lattice[3:6]) if len(lattice) == 6 else (np.pi / 2,) * 3
    ca, cb, cg, sg = np.cos(al), np.cos(be), np.cos(ga), np.sin(ga)
    cy = (ca - cb * cg) / sg
    return np.array([[a, 0.0, 0.0], [b * cg, b * sg, 0.0], [c * cb, c * cy, c * math.sqrt(max(1 - cb**2 - cy**2, 0.0))]])


class Bond(NamedTuple):
    """One bond of the Hamiltonian: from magnetic site ``i`` in cell 0 to site ``j`` in cell ``offset``;
    ``entry`` is the index of the ``[[couplings]]`` entry it comes from, ``distance`` its length (A);
    ``rot`` the Cartesian rotation of the symmetry operation that made it from its entry's representative
    (None: the representative itself) and ``reversed`` whether that image runs j -> i."""
    i: int
    j: int
    offset: Int3
    entry: int
    distance: float
    rot: Any = None
    reversed: bool = False


def _canonical(i: int, j: int, off) -> tuple[int, int, Int3]:
    off = tuple(int(x) for x in off)
    if i < j or (i == j and off > tuple(-x for x in off)):
        return i, j, off
    return j, i, tuple(-x for x in off)


def pair_distances(lattice, positions, radius: float) -> list[tuple[float, int, int, Int3]]:
    """Every bond (canonical orientation, each once) between the ``positions`` (fractional) shorter than
    ``radius`` (A), as (distance, i, j, offset), sorted by distance."""
    L = lattice_vectors(lattice)
    pos = np.asarray(positions, float)
    recip = np.linalg.inv(L).T   # rows: a*, b*, c* without 2 pi
    n = [int(math.ceil(radius * np.linalg.norm(r))) + 1 for r in recip]
    grid = np.stack(np.meshgrid(*[np.arange(-m, m + 1) for m in n], indexing="ij"), -1).reshape(-1, 3)
    out = []
    for i in range(len(pos)):
        for j in range(i, len(pos)):
            d = np.linalg.norm((pos[j] - pos[i] + grid) @ L, axis=1)
            keep = (d < radius) & (d > 1e-9)
            for off, dist in zip(grid[keep], d[keep]):
                ci, cj, co = _canonical(i, j, off)
                if (ci, cj, co) == (i, j, tuple(int(x) for x in off)):
                    out.append((float(dist), i, j, co))
    out.sort(key=lambda t: (round(t[0], 6), t[1], t[2], t[3]))
    return out


def distance_shells(lattice, positions, n: int, tol: float = 1e-3) -> list[float]:
    """The ``n`` smallest distinct distances (A, to ``tol``) between magnetic sites of the crystal."""
    L = lattice_vectors(lattice)
    radius = 1.5 * float(max(np.linalg.norm(L, axis=1)))
    for _ in range(8):
        ds = [t[0] for t in pair_distances(lattice, positions, radius)]
        shells: list[float] = []
        for d in ds:
            if not shells or d - shells[-1] > tol:
                shells.append(d)
        if len(shells) > n:   # the box reached beyond shell n: the first n are complete
            return shells[:n]
        radius *= 1.6
    raise ValueError(f"could not find {n} distance shells")


# ---------------------------------------------------------------------------------------------- tables


class _D(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _matrix(v, what: str):
    """A 3x3 value matrix, or 3 values (the diagonal)."""
    if v is None:
        return None
    if len(v) == 3 and all(not isinstance(x, (list, tuple)) for x in v):
        return ((v[0], 0.0, 0.0), (0.0, v[1], 0.0), (0.0, 0.0, v[2]))
    if len(v) != 3 or any(not isinstance(r, (list, tuple)) or len(r) != 3 for r in v):
        raise ValueError(f"{what} must be a 3x3 matrix (three rows of three) or its diagonal (three values)")
    return tuple(tuple(r) for r in v)


class SiteDesc(_D):
    name: str = Field(min_length=1)
    position: Vec3 = (0.0, 0.0, 0.0)
    S: Value = Field(description="spin length: a number or a parameter expression")
    direction: Vec3 = (0.0, 0.0, 1.0)
    directions: list[Vec3] | None = Field(default=None, description="with a spacegroup: one moment direction per "
                                                                    "member of the site's orbit, in orbit order")


class MomentDesc(_D):
    site: str
    cell: Int3
    direction: Vec3


class CouplingDesc(_D):
    sites: tuple[str, str] | None = Field(default=None, description="the bond's two sites (with shell: a filter)")
    offset: Int3 | None = Field(default=None, description="cell of sites[1] (lattice units); default 0 0 0")
    shell: int | None = Field(default=None, ge=1, description="every bond of the n-th distance shell")
    distance: float | None = Field(default=None, gt=0, description="every bond of this length (A)")
    tolerance: float = Field(default=1e-3, gt=0, description="A; distance shells within it are one")
    J: Value | None = Field(default=None, description="meV, J > 0 antiferromagnetic (isotropic part)")
    DM: VVec3 | None = Field(default=None, description="meV, Dzyaloshinskii-Moriya vector, D.(S_i x S_j)")
    G: Any = Field(default=None, description="meV, symmetric anisotropic exchange (3x3 or its diagonal)")
    matrix: Any = Field(default=None, description="meV, the full 3x3 exchange matrix M: S_i^T M S_j")

    @field_validator("G")
    @classmethod
    def _g(cls, v):
        m = _matrix(v, "G")
        if m is not None:
            for a in range(3):
                for b in range(a):
                    if m[a][b] != m[b][a]:
                        raise ValueError(f"G must be symmetric (G[{a}][{b}] = {m[a][b]!r} but G[{b}][{a}] = "
                                         f"{m[b][a]!r}); put antisymmetric exchange in DM")
        return m

    @field_validator("matrix")
    @classmethod
    def _m(cls, v):
        return _matrix(v, "matrix")

    @model_validator(mode="after")
    def _form(self):
        if self.matrix is not None and any(x is not None for x in (self.J, self.DM, self.G)):
            raise ValueError("give either matrix, or J / DM / G, not both")
        if self.matrix is None and all(x is None for x in (self.J, self.DM, self.G)):
            raise ValueError("a coupling needs J, DM, G or matrix")
        gen = self.shell is not None or self.distance is not None
        if self.shell is not None and self.distance is not None:
            raise ValueError("give shell or distance, not both")
        if gen:
            if self.offset is not None:
                raise ValueError("shell/distance generate the bonds: leave offset out (or list one bond without "
                                 "shell)")
            if self.matrix is not None or self.DM is not None or self.G is not None:
                raise ValueError("bonds generated by distance shell take an isotropic J only (DM, G and matrix "
                                 "need each bond's orientation: list those bonds one by one)")
        elif self.sites is None:
            raise ValueError("a coupling needs sites (and offset), or shell / distance to generate its bonds")
        return self

    def names(self) -> set[str]:
        return value_names([self.J, self.DM, self.G, self.matrix])


class AnisotropyDesc(_D):
    site: str
    axis: Vec3 | None = Field(default=None, description="easy axis n of -D (n.S)^2")
    plane: Vec3 | None = Field(default=None, description="normal n of the easy plane of +D (n.S)^2")
    D: Value | None = Field(default=None, description="meV, D > 0 easy axis (axis) / easy plane (plane)")
    K: VVec3 | None = Field(default=None, description="meV, K_xx Sx^2 + K_yy Sy^2 + K_zz Sz^2")
    matrix: Any = Field(default=None, description="meV, the 3x3 matrix A of S^T A S")

    @field_validator("matrix")
    @classmethod
    def _m(cls, v):
        m = _matrix(v, "matrix")
        if m is not None:
            for a in range(3):
                for b in range(a):
                    if m[a][b] != m[b][a]:
                        raise ValueError(f"a single-ion matrix must be symmetric (matrix[{a}][{b}] = {m[a][b]!r}, "
                                         f"matrix[{b}][{a}] = {m[b][a]!r})")
        return m

    @model_validator(mode="before")
    @classmethod
    def _legacy(cls, data):
        # today's files: {site, D} (axis defaults to c) and {site, axis, D}
        if isinstance(data, dict) and "D" in data and not any(k in data for k in ("axis", "plane")):
            data = dict(data, axis=(0.0, 0.0, 1.0))
        # SpinW's names: Kxx, Kyy, Kzz (each optional, 0 if absent) are K = [Kxx, Kyy, Kzz]
        if isinstance(data, dict) and any(k in data for k in ("Kxx", "Kyy", "Kzz")):
            if "K" in data:
                raise ValueError("give K = [Kxx, Kyy, Kzz] or the separate Kxx / Kyy / Kzz, not both")
            data = {k: v for k, v in data.items() if k not in ("Kxx", "Kyy", "Kzz")} | {
                "K": (data.get("Kxx", 0.0), data.get("Kyy", 0.0), data.get("Kzz", 0.0))}
        return data

    @model_validator(mode="after")
    def _form(self):
        forms = [f for f in ("axis", "plane", "K", "matrix") if getattr(self, f) is not None]
        if len(forms) != 1:
            raise ValueError(f"give exactly one of axis + D, plane + D, K or matrix (got {forms or 'none'})")
        if forms[0] in ("axis", "plane"):
            if self.D is None:
                raise ValueError(f"{forms[0]} needs D")
            if np.linalg.norm(getattr(self, forms[0])) == 0:
                raise ValueError(f"{forms[0]} must be non-zero")
        elif self.D is not None:
            raise ValueError(f"D goes with axis or plane, not with {forms[0]}")
        return self

    def names(self) -> set[str]:
        return value_names([self.D, self.K, self.matrix])


def _vmat(m, p) -> np.ndarray:
    return np.array([[evaluate(x, p) for x in row] for row in m], float)


def dm_matrix(d) -> np.ndarray:
    """The antisymmetric matrix of D.(S_i x S_j): S_i^T [D]_x S_j = D.(S_i x S_j)."""
    dx, dy, dz = d
    return np.array([[0.0, dz, -dy], [-dz, 0.0, dx], [dy, -dx, 0.0]])


class MagneticSite(NamedTuple):
    """One magnetic site of the chemical cell after the space group's expansion: its name (the table's
    name, with ``_k`` appended for the k-th member of a Wyckoff orbit of more than one), position
    (fractional), spin length (a value), the ordered-moment direction in cell 0 (Cartesian), the index of
    the ``[[sites]]`` entry it comes from and the Cartesian rotation of the operation that made it."""
    name: str
    position: tuple
    S: Value
    direction: tuple
    entry: int
    rot: Any


class MagnetDescription(_D):
    """A magnet for LSWT: cell, ordered moments, bilinear couplings, single-ion anisotropy, parameters."""
    lattice: tuple[float, ...] = Field(description="a, b, c (A) and optionally alpha, beta, gamma (deg)")
    params: list[str] = Field(default_factory=list, description="parameter names, in order")
    spacegroup: int | str | None = Field(default=None, description="number, symbol or 'hall:N': sites are "
                                                                    "Wyckoff representatives, couplings bond "
                                                                    "representatives, both expanded by symmetry")
    sites: list[SiteDesc] = Field(min_length=1)
    propagation: Vec3 | None = None
    order: Literal["collinear", "spiral"] = Field(
        default="collinear", description="collinear: cell R carries direction * cos(2 pi k.R) (k components 0 "
                                         "or 1/2); spiral: direction rotated about spiral_axis by 2 pi k.R")
    spiral_axis: Vec3 | None = Field(default=None, description="Cartesian normal of the spiral plane")
    frame: Literal["auto", "rotating", "supercell"] = Field(
        default="auto", description="spiral: PySpinW's rotating frame or a commensurate supercell (auto: the "
                                    "rotating frame where it is exact)")
    ground_state: Literal["given", "minimize"] = Field(
        default="given", description="given: the moments as described; minimize: the classical ground state "
                                     "of the couplings (in the magnetic supercell, or a single-k spiral)")
    minimize_restarts: int = Field(default=8, ge=1, le=200, description="random starts of the minimisation")
    supercell: Int3 | None = None
    moments: list[MomentDesc] = Field(default_factory=list)
    couplings: list[CouplingDesc] = Field(default_factory=list)
    anisotropy: list[AnisotropyDesc] = Field(default_factory=list)
    single_ion: Literal["renormalized", "classical"] = Field(
        default="renormalized", description="renormalized: single-ion matrices x (1 - 1/(2S)) (gap D(2S-1)); "
                                            "classical: as written (SpinW/PySpinW plain LSWT, gap 2SD)")
    weight_unit: Literal["spin", "spin/(S/2)"] = "spin"
    omega_floor: float = Field(default=0.0, ge=0, description="meV; Goldstone weight cap, see module docs")
    _bonds: list[Bond] = PrivateAttr(default_factory=list)
    _msites: list[MagneticSite] = PrivateAttr(default_factory=list)
    _siterms: list[tuple[int, int, Any]] = PrivateAttr(default_factory=list)
    _hall: int | None = PrivateAttr(default=None)

    @field_validator("lattice")
    @classmethod
    def _lat(cls, v):
        if len(v) not in (3, 6):
            raise ValueError(f"lattice needs 3 lengths or 3 lengths + 3 angles, got {len(v)} numbers")
        if min(v[:3]) <= 0:
            raise ValueError(f"lattice lengths must be > 0, got {list(v[:3])}")
        if len(v) == 6 and not all(0 < x < 180 for x in v[3:]):
            raise ValueError(f"lattice angles must be in (0, 180) degrees, got {list(v[3:])}")
        L = lattice_vectors(v)
        if not np.isfinite(L).all() or abs(np.linalg.det(L)) < 1e-9 * float(np.prod(v[:3])):
            raise ValueError(f"lattice angles {list(v[3:])} do not make a cell")
        return v

    @model_validator(mode="after")
    def _refs(self):
        if len(set(s.name for s in self.sites)) != len(self.sites):
            raise ValueError(f"site names must be unique, got {[s.name for s in self.sites]}")
        if len(set(self.params)) != len(self.params):
            raise ValueError(f"params must be unique, got {self.params}")
        for s in self.sites:
            if np.linalg.norm(s.direction) == 0:
                raise ValueError(f"site {s.name!r}: direction must be non-zero")
        self._msites = self._expand_sites()
        names = [s.name for s in self._msites]
        tables = set(names) | {s.name for s in self.sites}
        pos = np.array([s.position for s in self._msites], float)
        for a in range(len(pos)):
            for b in range(a):
                dd = (pos[a] - pos[b]) % 1.0
                if np.all(np.minimum(dd, 1 - dd) < 1e-6):
                    raise ValueError(f"sites {names[b]!r} and {names[a]!r} sit at the same position {list(pos[a])}")
        for i, c in enumerate(self.couplings):
            for s in c.sites or ():
                if s not in names:
                    raise ValueError(f"couplings[{i}]: unknown site {s!r}; sites are {names}")
            if c.shell is None and c.distance is None and c.sites[0] == c.sites[1] and tuple(c.offset or (0, 0, 0)) == (0, 0, 0):
                raise ValueError(f"couplings[{i}]: a site cannot couple to itself in the same cell")
        for i, a in enumerate(self.anisotropy):
            if a.site not in tables:
                raise ValueError(f"anisotropy[{i}]: unknown site {a.site!r}; sites are {names}")
        for i, m in enumerate(self.moments):
            if m.site not in names:
                raise ValueError(f"moments[{i}]: unknown site {m.site!r}; sites are {names}")
        used: set[str] = set()
        for where, items in (("sites", [s.S for s in self.sites]), ("couplings", self.couplings),
                             ("anisotropy", self.anisotropy)):
            for k, v in enumerate(items):
                try:
                    used |= v.names() if hasattr(v, "names") else value_names(v)
                except ValueError as exc:
                    raise ValueError(f"{where}[{k}]: {exc}") from None
        undeclared = sorted(used - set(self.params))
        if undeclared:
            raise ValueError(f"parameters {undeclared} are used but not listed in params {self.params}")
        unused = [p for p in self.params if p not in used]
        if unused:
            raise ValueError(f"params {unused} are listed but used by no site, coupling or anisotropy")
        self._bonds = self._expand_bonds()
        self._siterms = self._expand_single_ion()
        if self._hall is not None:
            self._check_symmetric()
        self._check_order()          # after the bonds: the rotating frame depends on their matrices
        sc = self.supercell_size()
        for i, m in enumerate(self.moments):
            if any(not (0 <= c < n) for c, n in zip(m.cell, sc)):
                raise ValueError(f"moments[{i}].cell {list(m.cell)} is outside the supercell {list(sc)}")
        return self

    # ---- order
    def _check_order(self):
        k = self.propagation
        if self.order == "collinear":
            if self.spiral_axis is not None:
                raise ValueError("spiral_axis goes with order = 'spiral'")
            if self.frame != "auto":
                raise ValueError("frame applies to order = 'spiral' only")
            if k is not None:
                for x in k:
                    if not (math.isclose(x % 1.0, 0.0, abs_tol=1e-9) or math.isclose(x % 1.0, 0.5, abs_tol=1e-9)
                            or math.isclose(x % 1.0, 1.0, abs_tol=1e-9)):
                        raise ValueError(f"propagation {list(k)}: with order = 'collinear' the components must "
                                         f"be 0 or 1/2; use order = 'spiral' (with spiral_axis) or give an "
                                         f"explicit supercell + moments")
            return
        if k is None:
            raise ValueError("order = 'spiral' needs propagation (the spiral's k, r.l.u.)")
        if self.spiral_axis is None or np.linalg.norm(self.spiral_axis) == 0:
            raise ValueError("order = 'spiral' needs a non-zero spiral_axis (the Cartesian normal of the plane)")
        n = np.asarray(self.spiral_axis, float) / np.linalg.norm(self.spiral_axis)
        for s in self._msites:
            d = np.asarray(s.direction, float)
            if abs(d @ n) > 1e-9 * np.linalg.norm(d):
                raise ValueError(f"site {s.name!r}: direction {list(s.direction)} must be perpendicular to "
                                 f"spiral_axis {list(self.spiral_axis)} (a planar spiral)")
        if self.moments:
            raise ValueError("order = 'spiral' takes no [[moments]]: the spiral sets every cell")
        if self.frame == "supercell" or (self.frame == "auto" and self.supercell is not None):
            self.commensurate_cell()   # raises for an incommensurate k

    def commensurate_cell(self, max_den: int = 48) -> Int3:
        """The smallest supercell in which k is a reciprocal lattice vector (each component p/q with q <=
        ``max_den``); ValueError for an incommensurate k."""
        from fractions import Fraction
        out = []
        for x in self.propagation:
            f = Fraction(x).limit_denominator(max_den)
            if abs(float(f) - x) > 1e-9:
                raise ValueError(f"propagation {list(self.propagation)} is incommensurate (component {x} is no "
                                 f"fraction p/q with q <= {max_den}): only the rotating frame computes it")
            out.append(f.denominator)
        return tuple(out)

    def spiral_axis_unit(self) -> np.ndarray:
        return np.asarray(self.spiral_axis, float) / np.linalg.norm(self.spiral_axis)

    def uses_rotating_frame(self) -> bool:
        """True when the backend should compute the spiral in PySpinW's rotating frame (order 'spiral' and
        frame 'rotating', or 'auto' with a Hamiltonian symmetric about the axis, 2k != G and no supercell)."""
        if self.order != "spiral":
            return False
        if self.frame == "rotating":
            return True
        if self.frame == "supercell" or self.supercell is not None:
            return False
        if self.two_k_is_G():
            return False
        return self.rotation_symmetric() is None

    def two_k_is_G(self) -> bool:
        """2k is a reciprocal lattice vector (k components 0 or 1/2): the rotating frame's intensities are
        wrong there (PySpinW does not warn; MATLAB SpinW does)."""
        if self.propagation is None:
            return False
        return all(math.isclose((2 * x) % 1.0, 0.0, abs_tol=1e-9) or math.isclose((2 * x) % 1.0, 1.0, abs_tol=1e-9)
                   for x in self.propagation)

    def rotation_symmetric(self) -> str | None:
        """None when every coupling and single-ion matrix is symmetric under rotations about the spiral
        axis (so the rotating frame is exact), else the first term that is not."""
        n = self.spiral_axis_unit()
        rng = np.random.default_rng(12345)
        p = {k: float(rng.uniform(0.3, 1.7)) for k in self.params}
        t = 0.7
        K = dm_matrix(n)   # cross-product matrix [n]_x up to sign
        R = np.eye(3) + math.sin(t) * K.T + (1 - math.cos(t)) * (K.T @ K.T)
        for b in self._bonds:
            M = self.bond_matrix(b, p)
            if not np.allclose(R @ M @ R.T, M, atol=1e-9 * max(1.0, float(np.abs(M).max()))):
                return f"couplings[{b.entry}] (bond {self._msites[b.i].name} -> {self._msites[b.j].name} {list(b.offset)})"
        for i in range(len(self._msites)):
            A = self.site_anisotropy(i, p, "classical")
            if not np.allclose(R @ A @ R.T, A, atol=1e-9 * max(1.0, float(np.abs(A).max()))):
                return f"the single-ion terms of site {self._msites[i].name!r}"
        return None

    # ---- sites, bonds, single-ion terms
    def _expand_sites(self) -> list[MagneticSite]:
        if self.spacegroup is None:
            for s in self.sites:
                if s.directions is not None:
                    raise ValueError(f"site {s.name!r}: directions (one per orbit member) needs a spacegroup")
            return [MagneticSite(s.name, tuple(float(x) for x in s.position), s.S, tuple(s.direction), k, None)
                    for k, s in enumerate(self.sites)]
        from tasai.physics import spacegroup as sg
        try:
            self._hall = sg.hall_number(self.spacegroup)
        except ValueError as exc:
            raise ValueError(f"spacegroup: {exc}") from None
        except ImportError as exc:
            raise ValueError(f"spacegroup: {exc}") from None
        L = lattice_vectors(self.lattice)
        rots, _ = sg.operations(self._hall)
        out = []
        for k, s in enumerate(self.sites):
            members, ops = sg.orbit(s.position, self._hall)
            if s.directions is not None and len(s.directions) != len(members):
                raise ValueError(f"site {s.name!r}: directions lists {len(s.directions)} moments but the orbit of "
                                 f"{list(s.position)} in {sg.describe(self._hall)} has {len(members)} sites")
            for m, (pos, op) in enumerate(zip(members, ops)):
                name = s.name if len(members) == 1 else f"{s.name}_{m + 1}"
                d = s.direction if s.directions is None else s.directions[m]
                if np.linalg.norm(d) == 0:
                    raise ValueError(f"site {name!r}: direction must be non-zero")
                out.append(MagneticSite(name, tuple(float(x) for x in pos), s.S, tuple(float(x) for x in d), k,
                                        sg.cartesian_rotation(rots[op], L)))
        return out

    def magnetic_sites(self) -> list[MagneticSite]:
        """The magnetic sites of the chemical cell (the space group's orbits expanded): what backends list."""
        return list(self._msites)

    def _expand_bonds(self) -> list[Bond]:
        """Every bond once (listed ones as given, shell ones in canonical orientation, then each one's
        symmetry images with the space group); a bond reached by two entries is an error naming both."""
        names = [s.name for s in self._msites]
        pos = np.array([s.position for s in self._msites], float)
        L = lattice_vectors(self.lattice)
        out: list[Bond] = []
        seen: dict[tuple, int] = {}

        def add(i, j, off, entry, rot=None, rev=False):
            key = _canonical(i, j, off)
            if key in seen:
                if seen[key] == entry and self._hall is not None:
                    return   # the same entry's image: checked for consistency in _check_symmetric
                raise ValueError(f"couplings[{entry}] and couplings[{seen[key]}] both give the bond "
                                 f"{names[key[0]]} -> {names[key[1]]} offset {list(key[2])}: list each bond once")
            seen[key] = entry
            d = float(np.linalg.norm((pos[j] - pos[i] + np.asarray(off)) @ L))
            out.append(Bond(i, j, tuple(int(x) for x in off), entry, d, rot, rev))

        for e, c in enumerate(self.couplings):
            if c.shell is None and c.distance is None:
                reps = [(names.index(c.sites[0]), names.index(c.sites[1]), tuple(c.offset or (0, 0, 0)))]
            else:
                if c.shell is not None:
                    try:
                        dist = distance_shells(self.lattice, pos, c.shell, c.tolerance)[-1]
                    except ValueError:
                        raise ValueError(f"couplings[{e}]: shell {c.shell} not found") from None
                else:
                    dist = float(c.distance)
                pairs = [t for t in pair_distances(self.lattice, pos, dist + 2 * c.tolerance)
                         if abs(t[0] - dist) <= c.tolerance]
                if c.sites is not None:
                    want = {names.index(c.sites[0]), names.index(c.sites[1])}
                    pairs = [t for t in pairs if {t[1], t[2]} == want]
                if not pairs:
                    what = f"shell {c.shell} ({dist:.4f} A)" if c.shell is not None else f"distance {dist} A"
                    raise ValueError(f"couplings[{e}]: no bond at {what}" +
                                     (f" between {list(c.sites)}" if c.sites is not None else ""))
                reps = [(i, j, off) for _, i, j, off in pairs]
            for i, j, off in reps:
                add(i, j, off, e)
                if self._hall is None or c.shell is not None or c.distance is not None:
                    continue      # a distance shell is already closed under the symmetry
                from tasai.physics import spacegroup as sg
                for a, b, o, R in sg.bond_images(i, j, off, pos, self._hall, L):
                    ca = _canonical(a, b, o)
                    rev = ca != (a, b, tuple(o))
                    add(ca[0], ca[1], ca[2], e, R, rev)
        return out

    def _expand_single_ion(self) -> list[tuple[int, int, Any]]:
        """(magnetic site index, anisotropy entry, Cartesian rotation or None) for every single-ion term: an
        entry naming a [[sites]] table applies to each member of its orbit, rotated by the symmetry."""
        out = []
        names = [s.name for s in self._msites]
        for k, a in enumerate(self.anisotropy):
            if a.site in names and not any(s.name == a.site and len([m for m in self._msites if m.entry == j]) > 1
                                           for j, s in enumerate(self.sites)):
                out.append((names.index(a.site), k, None))
                continue
            entry = next(j for j, s in enumerate(self.sites) if s.name == a.site)
            members = [i for i, m in enumerate(self._msites) if m.entry == entry]
            for i in members:
                out.append((i, k, self._msites[i].rot if self._hall is not None else None))
        return out

    def _check_symmetric(self):
        """With a space group: every image of a coupling (and of a single-ion term) that lands on the same
        bond (site) must carry the same matrix, i.e. the representative's matrix obeys the bond's (site's)
        symmetry.  Checked at pseudo-random parameter values."""
        from tasai.physics import spacegroup as sg
        rng = np.random.default_rng(2024)
        p = {k: float(rng.uniform(0.3, 1.7)) for k in self.params}
        pos = np.array([s.position for s in self._msites], float)
        L = lattice_vectors(self.lattice)
        names = [s.name for s in self._msites]
        table = {(b.i, b.j, b.offset): self.bond_matrix(b, p) for b in self._bonds}
        for e, c in enumerate(self.couplings):
            if self.is_heisenberg(e):
                continue
            M0 = self.exchange_matrix(e, p)
            reps = [b for b in self._bonds if b.entry == e and b.rot is None]
            for b in reps:
                for a, bb, o, R in sg.bond_images(b.i, b.j, b.offset, pos, self._hall, L):
                    M = R @ M0 @ R.T
                    ca = _canonical(a, bb, o)
                    if ca != (a, bb, tuple(o)):
                        M = M.T
                    if not np.allclose(M, table[ca], atol=1e-9 * max(1.0, float(np.abs(M0).max()))):
                        raise ValueError(
                            f"couplings[{e}]: the exchange matrix breaks the symmetry of {sg.describe(self._hall)}: "
                            f"two operations map bond {names[b.i]} -> {names[b.j]} {list(b.offset)} onto "
                            f"{names[ca[0]]} -> {names[ca[1]]} {list(ca[2])} with different matrices (e.g. a DM "
                            f"vector the bond's symmetry forbids)")
        for k, a in enumerate(self.anisotropy):
            A0 = self._raw_single_ion(k, p)
            for i, kk, R in self._siterms:
                if kk != k:
                    continue
                Ai = A0 if R is None else R @ A0 @ R.T
                for a2, R2 in sg.site_images(i, pos, self._hall, L):
                    if a2 != i:
                        continue
                    if not np.allclose(R2 @ Ai @ R2.T, Ai, atol=1e-9 * max(1.0, float(np.abs(A0).max()))):
                        raise ValueError(f"anisotropy[{k}]: the single-ion matrix breaks the site symmetry of "
                                         f"{names[i]!r} in {sg.describe(self._hall)}")

    def supercell_size(self) -> Int3:
        if self.order == "spiral":
            if self.supercell is not None:
                need = self.commensurate_cell()
                for n, m in zip(self.supercell, need):
                    if n < 1 or n % m:
                        raise ValueError(f"supercell {list(self.supercell)} does not hold the spiral k = "
                                         f"{list(self.propagation)} (needs multiples of {list(need)})")
                return tuple(self.supercell)
            if self.uses_rotating_frame():
                return (1, 1, 1)
            return self.commensurate_cell()
        need = (1, 1, 1) if self.propagation is None else tuple(
            2 if math.isclose(x % 1.0, 0.5, abs_tol=1e-9) else 1 for x in self.propagation)
        if self.supercell is None:
            return need
        for n, m in zip(self.supercell, need):
            if n < 1 or n % m:
                raise ValueError(f"supercell {list(self.supercell)} is incompatible with propagation "
                                 f"{list(self.propagation)} (needs multiples of {list(need)})")
        return tuple(self.supercell)

    # ---- the expanded Hamiltonian
    def bonds(self) -> list[Bond]:
        """Every bond of the Hamiltonian, each once (shells and symmetry images expanded): what a backend
        lists, with :meth:`bond_matrix` its exchange matrix."""
        return list(self._bonds)

    def shell_table(self, n: int, tol: float = 1e-3) -> list[tuple[float, list[Bond]]]:
        """The first ``n`` distance shells of the crystal: (distance in A, its bonds with entry -1)."""
        pos = [s.position for s in self._msites]
        shells = distance_shells(self.lattice, pos, n, tol)
        pairs = pair_distances(self.lattice, pos, shells[-1] + 2 * tol)
        return [(d, [Bond(i, j, off, -1, t) for t, i, j, off in pairs if abs(t - d) <= tol]) for d in shells]

    def exchange_matrix(self, entry: int, p: Mapping[str, float]) -> np.ndarray:
        """The 3x3 exchange matrix M (meV, Cartesian) of ``couplings[entry]`` (its representative bond) at ``p``."""
        c = self.couplings[entry]
        if c.matrix is not None:
            return _vmat(c.matrix, p)
        m = np.eye(3) * (evaluate(c.J, p) if c.J is not None else 0.0)
        if c.DM is not None:
            m = m + dm_matrix([evaluate(x, p) for x in c.DM])
        if c.G is not None:
            m = m + _vmat(c.G, p)
        return m

    def bond_matrix(self, bond: Bond, p: Mapping[str, float]) -> np.ndarray:
        """The exchange matrix of one bond of :meth:`bonds`: its entry's matrix, rotated to a symmetry image
        (R M R^T) and transposed if the image runs the other way."""
        M = self.exchange_matrix(bond.entry, p)
        if bond.rot is not None:
            M = bond.rot @ M @ bond.rot.T
        return M.T if bond.reversed else M

    def is_heisenberg(self, entry: int) -> bool:
        c = self.couplings[entry]
        return c.matrix is None and c.DM is None and c.G is None

    def _raw_single_ion(self, entry: int, p: Mapping[str, float]) -> np.ndarray:
        a = self.anisotropy[entry]
        if a.axis is not None or a.plane is not None:
            n = np.asarray(a.axis if a.axis is not None else a.plane, float)
            n = n / np.linalg.norm(n)
            D = evaluate(a.D, p)
            return (-D if a.axis is not None else D) * np.outer(n, n)
        if a.K is not None:
            return np.diag([evaluate(x, p) for x in a.K])
        return _vmat(a.matrix, p)

    def _convention_factor(self, S: float, convention: str, where: str) -> float:
        f = 1.0 - 1.0 / (2.0 * S)
        if self.single_ion == "renormalized" and convention == "classical":
            return f
        if self.single_ion == "classical" and convention == "renormalized":
            if f <= 0:
                raise ConfigError("description.anisotropy", f"site {where!r}: S = {S} has no quadrupolar single-ion "
                                                            f"term in the renormalized convention")
            return 1.0 / f
        return 1.0

    def single_ion_matrix(self, entry: int, p: Mapping[str, float], convention: str = "classical") -> np.ndarray:
        """The 3x3 matrix A (meV, Cartesian) of ``anisotropy[entry]`` at ``p`` (on its first site) for an LSWT
        code of the given ``convention``: "classical" (plain LSWT, as PySpinW: the description's
        ``single_ion`` factor applied) or "renormalized" (a code that applies (1 - 1/(2S)) itself, as
        Sunny's :dipole)."""
        a = self.anisotropy[entry]
        i = next(t[0] for t in self._siterms if t[1] == entry)
        S = evaluate(self._msites[i].S, p)
        return self._raw_single_ion(entry, p) * self._convention_factor(S, convention, a.site)

    def site_anisotropy(self, site: int, p: Mapping[str, float], convention: str = "classical") -> np.ndarray:
        """The summed single-ion matrix of magnetic site ``site`` (index in :meth:`magnetic_sites`) at ``p``."""
        A = np.zeros((3, 3))
        ms = self._msites[site]
        S = evaluate(ms.S, p)
        for i, k, R in self._siterms:
            if i != site:
                continue
            Ak = self._raw_single_ion(k, p)
            if R is not None:
                Ak = R @ Ak @ R.T
            A = A + Ak * self._convention_factor(S, convention, ms.name)
        return A

    def single_ion_entries(self, site: int) -> list[int]:
        """The ``[[anisotropy]]`` entries acting on magnetic site ``site``."""
        return [k for i, k, _ in self._siterms if i == site]

    def has_single_ion(self, site: int) -> bool:
        return bool(self.single_ion_entries(site))

    # ---- evaluation at parameter values p (what a backend builds its Hamiltonian from)
    def value(self, v: Value, p: Mapping[str, float]) -> float:
        """A number, or the value of the parameter expression ``v`` (``"name"``, ``"-name"``, ``"2*J1"``) at ``p``."""
        return evaluate(v, p)

    def moment_pattern(self, p: Mapping[str, float], directions: Mapping[str, np.ndarray] | None = None
                       ) -> dict[str, np.ndarray]:
        """site name -> (n_a, n_b, n_c, 3) moment vectors (length S) in every supercell cell.  ``directions``
        (site name -> (n_a, n_b, n_c, 3) or (3,)) replaces the described ones (a minimised ground state)."""
        sc = self.supercell_size()
        k = np.zeros(3) if self.propagation is None else np.asarray(self.propagation, float)
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in sc], indexing="ij"), -1)  # (na, nb, nc, 3)
        phase = 2 * np.pi * idx @ k
        out = {}
        for s in self._msites:
            S = self.value(s.S, p)
            d = np.asarray(s.direction, float)
            if directions is not None and s.name in directions:
                d = np.asarray(directions[s.name], float)
                if d.ndim == 4:
                    out[s.name] = S * d / np.linalg.norm(d, axis=-1, keepdims=True)
                    continue
            d = d / np.linalg.norm(d)
            if self.order == "spiral":
                n = self.spiral_axis_unit()
                c, sn = np.cos(phase)[..., None], np.sin(phase)[..., None]
                out[s.name] = S * (d * c + np.cross(n, d) * sn)
            else:
                out[s.name] = np.rint(np.cos(phase))[..., None] * S * d
        for m in self.moments:
            d = np.asarray(m.direction, float)
            if np.linalg.norm(d) == 0:
                raise ConfigError("description.moments", f"direction of site {m.site!r} cell {list(m.cell)} is zero")
            if directions is not None and m.site in directions:
                continue
            S = self.value(next(s.S for s in self._msites if s.name == m.site), p)
            out[m.site][tuple(m.cell)] = S * d / np.linalg.norm(d)
        return out

    def n_magnetic(self) -> int:
        """Magnetic sites in the supercell (= the number of LSWT modes with E > 0; the rotating frame has
        three branches per site: omega(q), omega(q + k), omega(q - k))."""
        if self.uses_rotating_frame():
            return 3 * len(self._msites)
        return len(self._msites) * int(np.prod(self.supercell_size()))

    def lswt_weights(self, e: np.ndarray, w: np.ndarray, p: Mapping[str, float],
                     floor: float | None = None) -> np.ndarray:
        """The description's weight conventions applied to LSWT weights ``w`` at energies ``e`` (same
        shape): divided by S/2 (the mean spin length) with ``weight_unit = "spin/(S/2)"``, then scaled by
        min(1, e / floor) where floor (meV) is ``floor`` (a preset's Goldstone floor) or else
        ``omega_floor``."""
        if self.weight_unit != "spin":
            Sbar = float(np.mean([self.value(s.S, p) for s in self._msites]))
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
