"""Sunny.jl forward backend (through ``juliacall``): the same magnet descriptions as the pyspinw backend.

``backend = "sunny"``, ``model`` = ``custom`` (with ``backend_options.description``, a
:class:`tasai.api.MagnetDescription` table or file) or one of the presets of :func:`tasai.api.magnet_preset`:
``fm_square``, ``afm_square``, ``blind_pyspinw_single``, ``blind_pyspinw_gapped``.

How a description becomes Sunny calls (:func:`sunny_commands` returns them as data, :func:`julia_source`
renders them; both are pure Python and tested without Julia):

* ``Crystal(lattice_vectors(a, b, c, alpha, beta, gamma), positions, 1; types)``: spacegroup P1, so no
  symmetry propagation beyond what the description lists;
* ``System(cryst, [i => Moment(s=S_i, g=2)], :dipole; dims=supercell)``.  ``:dipole`` mode applies
  Sunny's classical-to-quantum factor (1 - 1/(2S)) to single-ion terms, which is exactly tasai's D(2S-1)
  gap convention, so D is passed unchanged;
* ``set_dipole!(sys, direction, (i, j, k, atom))`` for every supercell cell (moments = the description's
  pattern, cos(2 pi k.R) signs);
* ``set_exchange!(sys, J, Bond(i, j, offset))``, J > 0 antiferromagnetic, each bond once (Sunny adds the
  reverse bond), and ``set_onsite_coupling!(sys, S -> -D*(n.S)^2, atom)``;
* ``SpinWaveTheory(sys; measure=ssf_perp(sys))`` and ``intensities_bands(swt, qs)`` with q in r.l.u. of
  the chemical cell: energies ``disp`` and S_perp weights ``data`` (bands x q), no form factor.

Sunny's intensity normalisation is assumed to be per chemical-cell site, like pyspinw's
``intensity_unit='spin'``; the Julia-marked test compares both backends and pins it where Julia exists.

Julia is not available on every machine (it is not on tasai's CI).  Constructing a Sunny model without
``juliacall`` (or without a Julia that juliacall can find, or without Sunny.jl) raises
:class:`tasai.errors.MissingDependencyError` naming what is missing and how to install it; there is no
fallback to another backend.
"""
from __future__ import annotations

import json
from collections import OrderedDict
from typing import Any, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (as_hkl, BackendSpec, ConfigError, did_you_mean, ForwardModel, hookimpl, MAGNET_PRESETS,
                       MagnetDescription, magnet_preset, MissingDependencyError, Modes, parse_magnet_description)

INSTALL_HINT = ("install the extra with `pip install 'tasai[sunny]'` (juliacall), a Julia >= 1.10 that "
                "juliacall can find (or let juliapkg download one: needs network), and Sunny.jl "
                "(julia> ] add Sunny)")


class SunnyOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    description: dict[str, Any] | str | None = Field(
        default=None, description="model 'custom': a description table, or a .toml/.py file path")
    lattice: tuple[float, float, float] | None = Field(default=None, description="fm_square/afm_square presets")
    q_res: float | None = Field(default=None, gt=0, le=0.5,
                                description="afm_square and chain presets: Goldstone regularisation radius")
    cache_size: int = Field(default=64, ge=1, le=100000)


# ---------------------------------------------------------------------------------------------- translation


def sunny_commands(desc: MagnetDescription, params: Mapping[str, float]) -> list[dict]:
    """The Sunny.jl calls that build ``desc`` at parameter values ``params``, as data.

    Each entry is ``{"fn": name, "args": [...], "kwargs": {...}}``; values are plain numbers, lists and
    strings (``{"julia": "..."}`` marks a Julia expression such as a closure or a symbol)."""
    p = {k: float(v) for k, v in params.items()}
    lat = list(desc.lattice) + ([90.0, 90.0, 90.0] if len(desc.lattice) == 3 else [])
    if desc.uses_rotating_frame():
        raise ConfigError("backend_options.description.frame", "the sunny backend computes spirals in a "
                                                               "commensurate supercell only: set frame = 'supercell'")
    if desc.ground_state != "given":
        raise ConfigError("backend_options.description.ground_state", "the sunny backend takes the ordered state "
                                                                      "as given; use pyspinw for ground_state = "
                                                                      "'minimize'")
    msites = desc.magnetic_sites()
    names = [s.name for s in msites]
    spins = [desc.value(s.S, p) for s in msites]
    for s, S in zip(msites, spins):
        if S <= 0:
            raise ConfigError("params", f"spin length of site {s.name!r} must be > 0, got {S}")
    size = list(desc.supercell_size())
    cmds: list[dict] = [
        {"fn": "lattice_vectors", "args": lat, "kwargs": {}, "out": "latvecs"},
        {"fn": "Crystal", "args": [{"julia": "latvecs"}, [list(map(float, s.position)) for s in msites], 1],
         "kwargs": {"types": names}, "out": "cryst"},
        {"fn": "System", "args": [{"julia": "cryst"},
                                  {"julia": "[" + ", ".join(f"{i + 1} => Moment(s={S!r}, g=2)"
                                                            for i, S in enumerate(spins)) + "]"},
                                  {"julia": ":dipole"}],
         "kwargs": {"dims": tuple(size)}, "out": "sys"},
    ]
    pattern = desc.moment_pattern(p)
    for a, s in enumerate(msites):
        pat = pattern[s.name]
        for idx in np.ndindex(*size):
            v = pat[idx]
            cmds.append({"fn": "set_dipole!", "args": [{"julia": "sys"}, [float(x) for x in v / np.linalg.norm(v)],
                                                       (idx[0] + 1, idx[1] + 1, idx[2] + 1, a + 1)], "kwargs": {}})
    for b in desc.bonds():
        J = (desc.value(desc.couplings[b.entry].J, p) if desc.is_heisenberg(b.entry)
             else {"julia": _jl_matrix(desc.bond_matrix(b, p))})
        cmds.append({"fn": "set_exchange!", "args": [{"julia": "sys"}, J,
                                                     {"julia": f"Bond({b.i + 1}, {b.j + 1}, "
                                                               f"[{', '.join(str(int(x)) for x in b.offset)}])"}],
                     "kwargs": {}})
    for i, ms in enumerate(msites):
        if not desc.has_single_ion(i):
            continue
        axis_only = [desc.anisotropy[k] for k in desc.single_ion_entries(i)]
        if (desc.single_ion == "renormalized" and len(axis_only) == 1 and axis_only[0].axis is not None
                and desc.spacegroup is None):
            an = axis_only[0]
            n = np.asarray(an.axis, float)
            n = n / np.linalg.norm(n)
            D = desc.value(an.D, p)
            dot = " + ".join(f"{float(n[c])!r}*S[{c + 1}]" for c in range(3))
            op = f"S -> {-D!r}*({dot})^2"
        else:   # Sunny's :dipole mode renormalises S^T A S itself: pass A in that convention
            A = desc.site_anisotropy(i, p, "renormalized")
            terms = [f"{float(A[a, c])!r}*S[{a + 1}]*S[{c + 1}]" for a in range(3) for c in range(3) if A[a, c] != 0.0]
            op = "S -> " + (" + ".join(terms) if terms else "0.0*S[3]")
        cmds.append({"fn": "set_onsite_coupling!",
                     "args": [{"julia": "sys"}, {"julia": op}, i + 1],
                     "kwargs": {}})
    cmds.append({"fn": "SpinWaveTheory", "args": [{"julia": "sys"}], "kwargs": {"measure": {"julia": "ssf_perp(sys)"}},
                 "out": "swt"})
    return cmds


def _jl_matrix(m) -> str:
    """A 3x3 numpy matrix as a Julia matrix literal."""
    return "[" + "; ".join(" ".join(repr(float(x)) for x in row) for row in np.asarray(m)) + "]"


def _jl(v) -> str:
    if isinstance(v, dict) and "julia" in v:
        return v["julia"]
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        inner = ", ".join(_jl(x) for x in v)
        if isinstance(v, tuple):
            return f"({inner},)" if len(v) == 1 else f"({inner})"
        return f"[{inner}]"
    raise TypeError(f"cannot render {v!r} as Julia")


def julia_source(commands: list[dict], fname: str = "tasai_build") -> str:
    """Render :func:`sunny_commands` output as a Julia function returning the SpinWaveTheory."""
    lines = [f"function {fname}()"]
    for c in commands:
        args = ", ".join(_jl(a) for a in c["args"])
        kw = ", ".join(f"{k}={_jl(v)}" for k, v in c["kwargs"].items())
        call = f"{c['fn']}({args}{'; ' + kw if kw else ''})"
        lines.append(f"    {c['out']} = {call}" if c.get("out") else f"    {call}")
    lines.append("    return swt")
    lines.append("end")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- runtime


def _import_julia():
    """Import juliacall and Sunny.jl, or raise MissingDependencyError saying what is missing."""
    try:
        import juliacall  # noqa: F401  (resolving Julia happens at import)
    except ModuleNotFoundError:
        raise MissingDependencyError(f"backend 'sunny' needs the Python package juliacall, which is not "
                                     f"installed: {INSTALL_HINT}") from None
    except Exception as exc:
        raise MissingDependencyError(f"backend 'sunny': juliacall is installed but could not start Julia "
                                     f"({type(exc).__name__}: {exc}); {INSTALL_HINT}") from None
    jl = juliacall.Main
    try:
        jl.seval("using Sunny")
    except Exception as exc:
        raise MissingDependencyError(f"backend 'sunny': Julia runs but Sunny.jl is not available "
                                     f"({type(exc).__name__}: {exc}); {INSTALL_HINT}") from None
    return jl


class SunnyModel(ForwardModel):
    def __init__(self, description: MagnetDescription, name: str = "custom", cache_size: int = 64,
                 stability=None, floor=None, conventions: str = ""):
        self.desc = description
        self.name = name
        self.param_names = tuple(description.params)
        self._stability = stability
        self._floor = floor
        self.cache_size = cache_size
        self._cache: OrderedDict = OrderedDict()
        self.conventions = conventions or ("Sunny :dipole LSWT; H = sum_bonds J S_i.S_j - sum D (n.S)^2, J > 0 "
                                           "AFM, gap D(2S-1); E > 0 bands; weight = ssf_perp per site")
        self._jl = _import_julia()  # raises MissingDependencyError before any state is needed
        self._jl.seval("tasai_qs(Q) = [Sunny.Vec3(Q[i, 1], Q[i, 2], Q[i, 3]) for i in axes(Q, 1)]")

    def check_params(self, params, where="params"):
        out = super().check_params(params, where)
        if self._stability is not None:
            bad = self._stability(out)
            if bad is not None:
                raise ConfigError(f"{where}.{bad[0]}", bad[1], value=out[bad[0]])
        return out

    def _swt(self, p):
        key = tuple(p[n] for n in self.param_names)
        swt = self._cache.get(key)
        if swt is None:
            fname = f"tasai_build_{len(self._cache)}_{abs(hash(key)) % 10**9}"
            self._jl.seval(julia_source(sunny_commands(self.desc, p), fname))
            swt = getattr(self._jl, fname)()
            self._cache[key] = swt
            if len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return swt

    def modes(self, params, hkl) -> Modes:
        missing = [n for n in self.param_names if n not in params]
        if missing:
            raise ConfigError("params", f"model {self.name!r} needs parameters {missing}")
        p = {n: float(params[n]) for n in self.param_names}
        q = as_hkl(hkl)
        res = self._jl.intensities_bands(self._swt(p), self._jl.tasai_qs(q))
        e = np.asarray(res.disp, float).T  # (nq, nbands)
        w = np.maximum(np.asarray(res.data, float).T, 0.0)
        e = np.maximum(e, 0.0)
        w = self.desc.lswt_weights(e, w, p, None if self._floor is None else self._floor(p))
        if self._stability is not None and self._stability(p) is not None:
            w = np.zeros_like(w)
        return Modes(e, w)


def resolve(model: str, description=None, lattice=None, q_res=None):
    """(MagnetDescription, stability, floor) for a model name and options (presets: :func:`magnet_preset`)."""
    if model == "custom":
        if description is None:
            raise ConfigError("backend_options.description", "model 'custom' needs a description")
        return parse_magnet_description(description), None, None
    if model not in MAGNET_PRESETS:
        raise ConfigError("model", f"unknown sunny model {model!r};"
                                   f"{did_you_mean(model, ('custom',) + MAGNET_PRESETS)} "
                                   f"choose 'custom' or a preset: {list(MAGNET_PRESETS)}",
                          value=model)
    if description is not None:
        raise ConfigError("backend_options.description", f"preset {model!r} takes no description")
    return tuple(magnet_preset(model, lattice, q_res))


def make(model: str, description=None, lattice=None, q_res=None, cache_size: int = 64) -> SunnyModel:
    desc, stability, floor = resolve(model, description, lattice, q_res)
    return SunnyModel(desc, model, cache_size, stability=stability, floor=floor)


@hookimpl
def tasai_forward_backends():
    yield BackendSpec(name="sunny", factory=make, options=SunnyOptions,
                      summary="linear spin-wave theory in Sunny.jl via juliacall (needs Julia + Sunny.jl)",
                      models=("custom",) + MAGNET_PRESETS)
