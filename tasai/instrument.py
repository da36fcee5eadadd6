"""The instrument interfaces.

* :class:`InstrumentModel` is pure computation the planner can run locally: kinematic reachability with
  the reason a point is refused, spectrometer angles, the resolution (projected energy width used for
  broadening) and the motor move-time model.  All methods are vectorised over points.
* :class:`InstrumentDriver` counts.  It owns the instrument clock and position, re-validates every request
  (schema, kinematics, limits, count-time bounds) and refuses with :class:`tasai.errors.RequestRefused`.
  Drivers are idempotent by request id: a repeated id returns the stored measurement, never a new count.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tasai.messages import Measurement, MeasurementRequest

AXES = ("Qx", "Qy", "E", "Qz")  # the resolution-matrix axis order tasai reports (ResLib order)


@dataclass
class Reach:
    ok: np.ndarray                 # (N,) bool
    reasons: list[str | None]      # None where ok, else the failed check or limit


@dataclass
class Resolution:
    matrix: np.ndarray             # (N, 4, 4) Gaussian exp(-1/2 X^T M X), axes AXES, Å^-1 and meV
    axes: tuple[str, ...]
    fwhm_e_projected: np.ndarray   # (N,) meV: 2.3548*sqrt((M^-1)_EE), the incoherent (vanadium) width
    fwhm_e_slice: np.ndarray       # (N,) meV: 2.3548/sqrt(M_EE), the fixed-Q width
    r0: np.ndarray | None = None
    ok: np.ndarray | None = None


@dataclass
class Position:
    h: float
    k: float
    l: float
    E: float
    angles: dict[str, float] | None = None

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.h, self.k, self.l, self.E)


class InstrumentModel(ABC):
    @abstractmethod
    def reachable(self, hkl: np.ndarray, E: np.ndarray) -> Reach: ...

    @abstractmethod
    def angles(self, hkl: np.ndarray, E: np.ndarray) -> dict[str, np.ndarray]: ...

    @abstractmethod
    def resolution(self, hkl: np.ndarray, E: np.ndarray) -> Resolution: ...

    def sigma_e(self, hkl: np.ndarray, E: np.ndarray) -> np.ndarray:
        """Gaussian sigma (meV) of the projected energy resolution; NaN where unreachable."""
        r = self.resolution(hkl, E)
        s = r.fwhm_e_projected / 2.354820045
        if r.ok is not None:
            s = np.where(r.ok, s, np.nan)
        return s

    @abstractmethod
    def move_time(self, start: Position, hkl: np.ndarray, E: np.ndarray) -> np.ndarray:
        """Seconds to move from ``start`` to each target (N,), vectorised."""

    def path_move_times(self, start: Position, hkl: np.ndarray, E: np.ndarray) -> np.ndarray:
        """Seconds for each leg of the path start -> p0 -> p1 -> ... (N,)."""
        hkl = np.asarray(hkl, float)
        E = np.asarray(E, float)
        out = np.empty(len(E))
        pos = start
        for i in range(len(E)):
            out[i] = self.move_time(pos, hkl[i:i + 1], E[i:i + 1])[0]
            pos = Position(*hkl[i], float(E[i]))
        return out


class InstrumentDriver(ABC):
    name: str = "instrument"
    model: InstrumentModel

    @abstractmethod
    def measure(self, request: MeasurementRequest) -> Measurement:
        """Move, count and return the measurement; raise RequestRefused (nothing moves) if not allowed."""

    @abstractmethod
    def position(self) -> Position: ...

    @abstractmethod
    def clock(self) -> float:
        """Instrument time in seconds (virtual for simulations)."""

    def sync(self, position: Position, clock: float, done: dict[str, Measurement] | None = None) -> None:
        """Restore position, clock and the idempotency table when a run resumes from its log."""

    def describe(self) -> dict[str, Any]:
        return {"name": self.name}

    def close(self) -> None:
        pass


def measurements_by_id(done: dict[str, Any]) -> dict[str, Measurement]:
    """A run log's table of measurements by request id as :class:`Measurement` records (dicts are validated)."""
    return {k: (v if isinstance(v, Measurement) else Measurement.model_validate(v)) for k, v in done.items()}


class StatefulDriver(InstrumentDriver):
    """An :class:`InstrumentDriver` that keeps its state in three attributes its ``__init__`` and ``measure``
    set: ``_pos`` (the :class:`Position`), ``_clock`` (instrument time, s) and ``_done`` (the measurements by
    request id, for idempotency).  It implements ``position()``, ``clock()`` and ``sync()`` from them; a
    driver whose spectrometer cannot be moved by a resume (a real one) overrides ``sync``."""

    _pos: Position
    _clock: float
    _done: dict[str, Measurement]

    def position(self) -> Position:
        p = self._pos
        return Position(p.h, p.k, p.l, p.E, dict(p.angles) if p.angles else None)

    def clock(self) -> float:
        return self._clock

    def sync(self, position: Position, clock: float, done: dict[str, Measurement] | None = None) -> None:
        self._pos = Position(float(position.h), float(position.k), float(position.l), float(position.E),
                             position.angles)
        self._clock = float(clock)
        if done is not None:
            self._done = measurements_by_id(done)
