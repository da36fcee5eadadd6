"""Units of the numbers tasai prints.

Model parameters carry no unit metadata in the backend contract; the units follow tasai's conventions:
exchange constants, anisotropies, gaps, mode energies and widths are in meV, the spin length and the
weights/ratios are dimensionless, the observation's ``background`` is in counts/s and its ``amplitude`` in
counts/s·meV (it multiplies a spectral weight times a lineshape normalised to unit area in meV).
A backend may state its own with a ``param_units`` mapping (name -> unit) on its model.
"""
from __future__ import annotations

import re
from typing import Mapping

INTENSITY = "counts/s"
_ENERGY = re.compile(r"^(J|D|K|Delta|E_|gamma|gap)")
_DIMENSIONLESS = re.compile(r"^(S|z_|w_|A\d|ratio)")


def param_unit(name: str, declared: Mapping[str, str] | None = None, intensity: str | None = None) -> str:
    """The unit of parameter ``name`` ('' = dimensionless or unknown).  ``intensity``: the data's intensity
    unit when it is not tasai's counts/s (facility files: counts per their monitor preset, ``counts / 60 mcu``)."""
    if declared and name in declared:
        return declared[name]
    if name == "background":
        return intensity or INTENSITY
    if name == "amplitude":
        return f"({intensity})·meV" if intensity and " " in intensity else f"{intensity or INTENSITY}·meV"
    if _DIMENSIONLESS.match(name):
        return ""
    if _ENERGY.match(name):
        return "meV"
    return ""


def with_unit(value: str, unit: str) -> str:
    return f"{value} {unit}" if unit else value
