"""Magnetic form factors, with s = |Q| / (4π) = sin θ / λ (1/Å).

Two approximations, per ion (``observation.form_factor = "Fe3+"``, ``observation.form_factor_approx``):

* ``"j0"`` (the default): F(Q) = <j0(s)>, exact for a spin-only ion (L = 0, g = 2);
* ``"dipole"``: F(Q) = <j0(s)> + (1 - 2/g) <j2(s)> with the ion's Landé g (``observation.lande_g``); g = 2 gives
  back <j0>.  The dipole approximation of Brown (International Tables for Crystallography Vol. C, 4.4.5).

Radial integrals as the standard analytic fits (Brown, ITC Vol. C Tables 4.4.5.2 and 4.4.5.3; the same numbers
as the ILL neutron data booklet), coefficients (A, a, B, b, C, c, D):

    <j0(s)> = A exp(-a s²) + B exp(-b s²) + C exp(-c s²) + D
    <j2(s)> = s² [A exp(-a s²) + B exp(-b s²) + C exp(-c s²) + D]

|Q| for the form factor comes from the crystal's lattice (any cell, :mod:`tasai.physics.lattice`).
"""
from __future__ import annotations

import numpy as np

from tasai.errors import ConfigError
from tasai.physics.lattice import qmag as _qmag

J0 = {
    "Mn2+": (0.4220, 17.684, 0.5948, 6.005, 0.0043, -0.609, -0.0219),
    "Fe2+": (0.0263, 34.960, 0.3668, 15.943, 0.6188, 5.594, -0.0119),
    "Fe3+": (0.3972, 13.244, 0.6295, 4.903, -0.0314, 0.350, 0.0044),
    "Co2+": (0.4332, 14.355, 0.5857, 4.608, -0.0382, 0.134, 0.0179),
    "Ni2+": (0.0163, 35.883, 0.3916, 13.223, 0.6052, 4.339, -0.0133),
    "Cu2+": (0.0232, 34.969, 0.4023, 11.564, 0.5882, 3.843, -0.0137),
    "Cr3+": (-0.3094, 0.027, 0.3680, 17.035, 0.6559, 6.524, 0.2856),
}

J2 = {
    "Mn2+": (2.0515, 15.556, 1.8841, 6.063, 0.4787, 2.232, 0.0027),
    "Fe2+": (1.6490, 16.559, 1.9064, 6.133, 0.5206, 2.137, 0.0035),
    "Fe3+": (1.3602, 11.998, 1.5188, 5.003, 0.4705, 1.991, 0.0038),
    "Co2+": (1.9049, 11.644, 1.3159, 4.357, 0.3146, 1.645, 0.0017),
    "Ni2+": (1.7080, 11.016, 1.2147, 4.103, 0.3150, 1.533, 0.0018),
    "Cu2+": (1.5189, 10.478, 1.1512, 3.813, 0.2918, 1.398, 0.0017),
    "Cr3+": (1.6262, 15.066, 2.0618, 6.284, 0.5281, 2.368, 0.0023),
}

APPROXIMATIONS = ("j0", "dipole")


def _coeffs(table: dict, ion: str, which: str):
    try:
        return table[ion]
    except KeyError:
        raise ConfigError("observation.form_factor", f"unknown ion {ion!r} for <{which}>; known: {sorted(table)}",
                          value=ion) from None


def _s2(qmag) -> np.ndarray:
    return (np.asarray(qmag, float) / (4 * np.pi)) ** 2


def j0(ion: str, qmag: np.ndarray) -> np.ndarray:
    """<j0(s)> of ``ion`` at |Q| = ``qmag`` (1/Å)."""
    A, a, B, b, C, c, D = _coeffs(J0, ion, "j0")
    s2 = _s2(qmag)
    return A * np.exp(-a * s2) + B * np.exp(-b * s2) + C * np.exp(-c * s2) + D


def j2(ion: str, qmag: np.ndarray) -> np.ndarray:
    """<j2(s)> of ``ion`` at |Q| = ``qmag`` (1/Å); 0 at Q = 0."""
    A, a, B, b, C, c, D = _coeffs(J2, ion, "j2")
    s2 = _s2(qmag)
    return s2 * (A * np.exp(-a * s2) + B * np.exp(-b * s2) + C * np.exp(-c * s2) + D)


def form_factor(ion: str, qmag: np.ndarray, approx: str = "j0", g: float = 2.0) -> np.ndarray:
    """F(Q): ``"j0"`` -> <j0>; ``"dipole"`` -> <j0> + (1 - 2/g) <j2> (Landé ``g``)."""
    if approx == "j0":
        return j0(ion, qmag)
    if approx == "dipole":
        if not (np.isfinite(g) and g > 0):
            raise ConfigError("observation.lande_g", f"the Landé g factor must be > 0, got {g!r}", value=g)
        return j0(ion, qmag) + (1.0 - 2.0 / g) * j2(ion, qmag)
    raise ConfigError("observation.form_factor_approx", f"unknown approximation {approx!r}; allowed: "
                                                       f"{list(APPROXIMATIONS)}", value=approx)


def qmag(hkl: np.ndarray, lattice) -> np.ndarray:
    """|Q| in 1/Å for any lattice: 3 numbers (a, b, c; orthogonal) or 6 (a, b, c, alpha, beta, gamma)."""
    return _qmag(hkl, lattice, key="observation.lattice")
