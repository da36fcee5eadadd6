"""Magnetic form factors in the dipole approximation, <j0(s)> with s = |Q|/(4 pi).

Coefficients (A, a, B, b, C, c, D) of <j0> = A exp(-a s^2) + B exp(-b s^2) + C exp(-c s^2) + D, from the
standard International Tables / ILL neutron data booklet fits.
"""
from __future__ import annotations

import numpy as np

from tasai.errors import ConfigError

J0 = {
    "Mn2+": (0.4220, 17.684, 0.5948, 6.005, 0.0043, -0.609, -0.0219),
    "Fe2+": (0.0263, 34.960, 0.3668, 15.943, 0.6188, 5.594, -0.0119),
    "Fe3+": (0.3972, 13.244, 0.6295, 4.903, -0.0314, 0.350, 0.0044),
    "Co2+": (0.4332, 14.355, 0.5857, 4.608, -0.0382, 0.134, 0.0179),
    "Ni2+": (0.0163, 35.883, 0.3916, 13.223, 0.6052, 4.339, -0.0133),
    "Cu2+": (0.0232, 34.969, 0.4023, 11.564, 0.5882, 3.843, -0.0137),
    "Cr3+": (-0.3094, 0.027, 0.3680, 17.035, 0.6559, 6.524, 0.2856),
}


def j0(ion: str, qmag: np.ndarray) -> np.ndarray:
    try:
        A, a, B, b, C, c, D = J0[ion]
    except KeyError:
        raise ConfigError("observation.form_factor", f"unknown ion {ion!r}; known: {sorted(J0)}") from None
    s2 = (np.asarray(qmag, float) / (4 * np.pi)) ** 2
    return A * np.exp(-a * s2) + B * np.exp(-b * s2) + C * np.exp(-c * s2) + D


def qmag(hkl: np.ndarray, lattice: tuple[float, float, float]) -> np.ndarray:
    """|Q| in inverse Angstrom for an orthogonal lattice (a, b, c)."""
    a, b, c = lattice
    hkl = np.asarray(hkl, float)
    return 2 * np.pi * np.sqrt((hkl[:, 0] / a) ** 2 + (hkl[:, 1] / b) ** 2 + (hkl[:, 2] / c) ** 2)
