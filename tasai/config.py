"""The experiment configuration (TOML), its validation, and dotted ``--set`` overrides.

Every table forbids unknown keys.  Errors are reported as one line naming the dotted key, the value and
what is allowed (:class:`tasai.errors.ConfigError`).  Plugin-specific settings live in an ``options``
table next to the plugin name and are validated against the plugin's own options model.
"""
from __future__ import annotations

import copy
import json
import math
import tomllib
import typing
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tasai.errors import ConfigError, did_you_mean


class _Cfg(BaseModel):
    # every number of a config is finite: NaN would silently switch a limit check off (NaN compares false),
    # and an infinite count time, bound or limit is never what an experimenter means
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


#: the largest count time a measurement request may carry (s; :class:`tasai.messages.MeasurementRequest`)
MAX_COUNT_TIME = 1e5
#: motor limits beyond one full turn either way are not an angle any spectrometer axis can be set to (degrees)
MAX_MOTOR_ANGLE = 360.0


# ---------------------------------------------------------------------------------------------- physics


def check_lattice(v: Any) -> tuple[float, float, float, float, float, float]:
    """A crystal cell as six numbers (a, b, c in A, alpha, beta, gamma in degrees) from three (orthogonal axes)
    or six; ``ValueError`` says what is wrong (inside pydantic it becomes a line naming the key)."""
    if isinstance(v, (str, bytes)) or not hasattr(v, "__len__"):
        raise ValueError(f"a lattice is 3 numbers (a, b, c) or 6 (a, b, c, alpha, beta, gamma), got {v!r}")
    try:
        vals = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"a lattice is 3 or 6 numbers (a, b, c [, alpha, beta, gamma]), got {v!r}") from None
    if len(vals) == 3:
        vals = vals + (90.0, 90.0, 90.0)
    if len(vals) != 6:
        raise ValueError(f"a lattice is 3 numbers (a, b, c in A; orthogonal axes) or 6 (a, b, c, alpha, beta, gamma "
                         f"in A and degrees), got {len(vals)}: {list(vals)}")
    if not all(math.isfinite(x) for x in vals):
        raise ValueError(f"lattice values must be finite, got {list(vals)}")
    if min(vals[:3]) <= 0:
        raise ValueError(f"lattice lengths must be > 0 A, got {list(vals[:3])}")
    if not all(0.0 < x < 180.0 for x in vals[3:]):
        raise ValueError(f"lattice angles must be in (0, 180) degrees, got {list(vals[3:])}")
    ca, cb, cg = (math.cos(math.radians(x)) for x in vals[3:])
    if 1 - ca * ca - cb * cb - cg * cg + 2 * ca * cb * cg <= 1e-12:
        raise ValueError(f"lattice angles {list(vals[3:])} do not form a cell (zero or negative volume)")
    return vals  # type: ignore[return-value]



class ObservationConfig(_Cfg):
    """How modes become counts-per-second: I = background + amplitude * |F(Q)|^2 * n(E,T)+1 * sum_m w_m L_m(E)."""
    amplitude: float = Field(default=1.0, ge=0)
    background: float = Field(default=0.0, ge=0)
    background_slope: float = Field(default=0.0, description="counts per meV: the background is background + "
                                    "background_slope * E (free it in a model for a linear-in-E background)")
    temperature: float | None = Field(default=None, ge=0, description="K: detailed balance on both sides of the "
                                      "spectrum, [n(E)+1] chi''(E) with the signed E (0 = no energy gain); None = "
                                      "the paper's model: no Bose factor, energy-loss modes only")
    form_factor: str | None = Field(default=None, description="magnetic ion, e.g. 'Fe3+'; None = 1")
    form_factor_approx: Literal["j0", "dipole"] = Field(
        default="j0", description="'j0' = <j0>; 'dipole' = <j0> + (1 - 2/g) <j2> with g = lande_g")
    lande_g: float = Field(default=2.0, gt=0, description="Lande g of the ion (dipole form factor); 2 = spin only")
    lattice: tuple[float, float, float, float, float, float] | None = Field(
        default=None, description="the crystal's cell for |Q| (form factor): a, b, c (A; orthogonal) or a, b, c, "
                                  "alpha, beta, gamma (A, degrees).  The same cell as instrument.lattice: give it "
                                  "once (either fills the other; two different cells are an error)")

    @field_validator("lattice", mode="before")
    @classmethod
    def _lattice(cls, v):
        return None if v is None else check_lattice(v)
    linewidth: float = Field(default=0.0, ge=0, description="intrinsic HWHM (meV) if the model gives none")
    lineshape: Literal["lorentzian", "gaussian"] = "lorentzian"
    resolution: Literal["instrument", "projected", "linearised", "sampled", "none"] = Field(
        default="instrument", description="'projected' (alias 'instrument') = Cooper-Nathans projected energy "
        "width; 'linearised' = 4-D convolution with the dispersion linearised at the point; 'sampled' = 4-D "
        "convolution by Gauss-Hermite over the ellipsoid (tasai.physics.resolution_convolution)")
    resolution_norm: Literal["area", "r0"] = Field(
        default="area", description="linearised/sampled: 'area' keeps each mode's integrated intensity (as "
        "'projected'); 'r0' = ResLib's ConvRes normalisation, resolution function R0 exp(-X'MX/2), per monitor count")
    resolution_order: tuple[int, int, int] = Field(
        default=(6, 6, 1), description="sampled: Gauss-Hermite nodes along the whitened Qx, Qy, Qz axes (an axis "
        "with one node is covered by the second-order expansion alone)")
    resolution_mixture: float = Field(
        default=0.65, ge=0.0, lt=1.0, description="sampled: share lambda of the Q covariance carried by the nodes")
    resolution_fallback: float | None = Field(
        default=None, gt=0.0, description="linearised: the points where a mode's second-order change across the "
        "Q ellipsoid exceeds this multiple of its linearised width (a gapless mode's zone centre, where the group "
        "velocity at the point says nothing about the cone around it) are evaluated by the sampled form; None = "
        "linearised everywhere")

    @field_validator("resolution_order")
    @classmethod
    def _check_order(cls, v):
        if min(v) < 1 or max(v) > 15:
            raise ValueError(f"each of the three Gauss-Hermite node counts must be in 1..15, got {tuple(v)}")
        return v
    min_sigma_e: float = Field(default=0.0, ge=0, description="meV floor on the Gaussian resolution sigma")


class ParamConfig(_Cfg):
    """A model parameter: fixed (value) or free (bounds, optional Gaussian prior)."""
    value: float | None = None
    min: float | None = None
    max: float | None = None
    prior_mean: float | None = None
    prior_sigma: float | None = Field(default=None, gt=0)
    fixed: bool = False
    prior_in_fit: bool | None = Field(default=None, description="the Gaussian prior enters the fitted objective "
                                      "(MAP) for this parameter; None = inference.prior_in_fit")

    @model_validator(mode="after")
    def _check(self):
        if self.fixed:
            if self.value is None:
                raise ValueError("a fixed parameter needs a value")
        else:
            if self.min is None or self.max is None:
                raise ValueError("a free parameter needs min and max (its bounds)")
            if not self.min < self.max:
                raise ValueError(f"min ({self.min}) must be below max ({self.max})")
            if self.prior_mean is not None and not (self.min <= self.prior_mean <= self.max):
                raise ValueError(f"prior_mean {self.prior_mean} is outside [min, max] = [{self.min}, {self.max}]")
        return self


class CandidateModelConfig(_Cfg):
    """A candidate Hamiltonian for inference."""
    name: str = Field(min_length=1, max_length=64)
    backend: str = "analytic"
    model: str
    backend_options: dict[str, Any] = Field(default_factory=dict)
    params: dict[str, ParamConfig]
    prior: float = Field(default=1.0, gt=0, description="prior weight P(M); normalised over models")
    nested_in: list[str] = Field(default_factory=list, description="names of models this one is a special case of")
    observation: dict[str, Any] = Field(default_factory=dict, description="overrides of [observation]")
    frozen_after_discovery: list[str] = Field(
        default_factory=list, description="parameters (e.g. background) frozen at their discovery-phase value")

    def start_values(self) -> tuple[dict[str, float], dict[str, str]]:
        """A value for every parameter and where it came from: ``value``, else ``prior_mean``, else the
        midpoint of the bounds (what a preview or the live page draws before any fit)."""
        vals, src = {}, {}
        for k, pc in self.params.items():
            if pc.value is not None:
                vals[k], src[k] = float(pc.value), "value"
            elif pc.prior_mean is not None:
                vals[k], src[k] = float(pc.prior_mean), "prior_mean"
            else:
                vals[k], src[k] = 0.5 * (float(pc.min) + float(pc.max)), "midpoint of bounds"
        return vals, src


class TruthConfig(_Cfg):
    """The hidden truth of a simulated instrument.  Only the instrument sees it."""
    backend: str = "analytic"
    model: str
    backend_options: dict[str, Any] = Field(default_factory=dict)
    params: dict[str, float]
    observation: dict[str, Any] = Field(default_factory=dict, description="overrides of [observation]")
    resolution: Literal["sampled", "linearised", "projected", "observation"] = Field(
        default="sampled", description="how the simulated instrument resolves the truth: the full 4-D "
        "convolution ('sampled', default, or 'linearised'), the projected energy width ('projected'), or the "
        "truth's [observation] setting ('observation'); an explicit truth.observation.resolution wins, and with "
        "kinematics = 'none' (no resolution matrix) the observation's setting applies")


# ---------------------------------------------------------------------------------------------- instrument


class MotorConfig(_Cfg):
    model: Literal["simple", "angles"] = "simple"
    # simple (H, E) model, paper section 3.7
    v_h: float = Field(default=0.12, gt=0, description="r.l.u./s along the cut")
    v_e: float = Field(default=2.0, gt=0, description="meV/s")
    overhead: float = Field(default=3.0, ge=0, description="s per move, paid even for a zero move")
    # angle-space model
    speeds: dict[str, float] = Field(default_factory=lambda: {"a1": 0.5, "a2": 1.0, "a3": 1.0, "a4": 1.0,
                                                             "a5": 0.5, "a6": 1.0})
    settle: float = Field(default=1.0, ge=0, description="s settling per moving motor (angle model)")
    accel: dict[str, float] = Field(default_factory=dict, description="angle model: deg/s^2 per motor "
                                    "(trapezoidal profile); a motor not listed accelerates instantly")
    angle_overhead: float = Field(default=0.0, ge=0, description="s per move in the angle model, paid even for a zero move")


class NoiseConfig(_Cfg):
    kind: Literal["poisson", "gaussian", "none"] = "poisson"
    counts_per_unit: float = Field(default=1.0, gt=0, description="counts per second per unit intensity")
    systematic: float = Field(default=0.0, ge=0, description="fractional systematic floor added in quadrature")
    floor: float = Field(default=1e-4, gt=0, description="minimum sigma")
    gaussian_var_slope: float = Field(default=0.03, ge=0, description="gaussian: var = slope*max(I_ref, ref_min) + offset")
    gaussian_var_offset: float = Field(default=0.10, ge=0)
    gaussian_ref_min: float = Field(default=0.1, ge=0)
    gaussian_sigma: float | None = Field(default=None, gt=0, description="gaussian: fixed sigma if given")


# the Popovici geometry: sizes and distances in cm, as ResLib's EXP fields and Takin's Popovici tab
_CM = "cm"


class BeamAperture(_Cfg):
    """The source (the beam's cross-section at the guide exit or the source), the detector or the monitor."""
    width: float = Field(gt=0, description="cm, horizontal, perpendicular to the beam")
    height: float = Field(gt=0, description="cm, vertical")
    shape: Literal["rectangular", "circular"] = Field(
        default="rectangular", description="'rectangular' (second moment width^2/12) or 'circular' (width = "
        "height = the diameter; second moment d^2/16)")

    @model_validator(mode="after")
    def _check(self):
        if self.shape == "circular" and self.width != self.height:
            raise ValueError(f"a circular aperture has one diameter: width ({self.width:g} cm) and height "
                             f"({self.height:g} cm) must be equal")
        return self


class CrystalGeometry(_Cfg):
    """A monochromator or analyser: its size and (optional) curvatures."""
    width: float = Field(gt=0, description="cm, horizontal, along the crystal face")
    height: float = Field(gt=0, description="cm, vertical")
    depth: float = Field(gt=0, description="cm, thickness (perpendicular to the face)")
    rh: float | Literal["optimal"] | None = Field(
        default=None, description="cm, horizontal radius of curvature; 'optimal' = the focusing radius "
        "2 L L' / ((L + L') sin theta) at every point; omitted = flat")
    rv: float | Literal["optimal"] | None = Field(
        default=None, description="cm, vertical radius of curvature; 'optimal' = 2 L L' sin theta / (L + L') at "
        "every point; omitted = flat")

    @field_validator("rh", "rv", mode="before")
    @classmethod
    def _radius(cls, v):
        if v is None or v == "optimal":
            return v
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
        if not ok:
            raise ValueError(f"a radius of curvature is a number > 0 (cm) or 'optimal' (the focusing radius at every "
                             f"point); omit the key for a flat crystal; got {v!r}")
        return float(v)


class SampleGeometry(_Cfg):
    """The sample: a cylinder (diameter, height) or a cuboid (width, depth, height with depth along Q)."""
    shape: Literal["cylindrical", "cuboid"] = Field(
        default="cylindrical", description="'cylindrical' (axis vertical; second moment d^2/16 in the plane) or "
        "'cuboid' (second moments width^2/12 etc.; as ResLib, depth along Q and width perpendicular to Q in the "
        "plane at every point)")
    diameter: float | None = Field(default=None, gt=0, description="cm, cylindrical")
    width: float | None = Field(default=None, gt=0, description="cm, cuboid: in the plane, perpendicular to Q")
    depth: float | None = Field(default=None, gt=0, description="cm, cuboid: along Q")
    height: float = Field(gt=0, description="cm, vertical")

    @model_validator(mode="after")
    def _check(self):
        if self.shape == "cylindrical":
            if self.diameter is None or self.width is not None or self.depth is not None:
                raise _LimitError("diameter", "a cylindrical sample is given by diameter and height (cm); width and "
                                  "depth are for shape = 'cuboid'", self.diameter)
        elif self.width is None or self.depth is None or self.diameter is not None:
            raise _LimitError("width", "a cuboid sample is given by width (perpendicular to Q), depth (along Q) and "
                              "height (cm); diameter is for shape = 'cylindrical'", self.width)
        return self


class Distances(_Cfg):
    """The four arms (cm), and the monochromator-monitor distance."""
    source_mono: float = Field(gt=0, description="cm, source (guide exit) to monochromator")
    mono_sample: float = Field(gt=0, description="cm, monochromator to sample")
    sample_ana: float = Field(gt=0, description="cm, sample to analyser")
    ana_detector: float = Field(gt=0, description="cm, analyser to detector")
    mono_monitor: float | None = Field(default=None, gt=0, description="cm, monochromator to monitor; omitted = "
                                       "mono_sample (the monitor just before the sample)")


class GeometryConfig(_Cfg):
    """Popovici's instrument geometry (all lengths in cm).  With this section the resolution matrix is
    Popovici's (M. Popovici, Acta Cryst. A31, 507 (1975)); without it, Cooper-Nathans'."""
    distances: Distances
    source: BeamAperture
    mono: CrystalGeometry
    sample: SampleGeometry
    ana: CrystalGeometry
    detector: BeamAperture
    monitor: BeamAperture | None = Field(default=None, description="the beam monitor's window; omitted = the "
                                         "source's size (a monitor that sees the whole beam)")


class InstrumentConfig(_Cfg):
    driver: str = "simulated_tas"
    name: str = "simulated-tas"
    efixed: float = Field(default=14.7, gt=0, description="meV")
    fixed: Literal["ef", "ei"] = "ef"
    mono_d: float = Field(default=3.355, gt=0, description="Angstrom; PG(002)")
    ana_d: float = Field(default=3.355, gt=0)
    mono_mosaic: float = Field(default=30.0, gt=0, description="arc minutes")
    ana_mosaic: float = Field(default=30.0, gt=0)
    sample_mosaic: float = Field(default=30.0, gt=0)
    sample_vmosaic: float | None = Field(default=None, gt=0)
    mono_vmosaic: float | None = Field(default=None, gt=0)
    ana_vmosaic: float | None = Field(default=None, gt=0)
    hcol: tuple[float, float, float, float] = (80.0, 40.0, 40.0, 80.0)
    vcol: tuple[float, float, float, float] = (120.0, 120.0, 120.0, 120.0)
    senses: tuple[int, int, int] = Field(default=(1, -1, 1), description="mono, sample, analyser scattering senses")
    lattice: tuple[float, float, float, float, float, float] = Field(
        default=(4.0, 4.0, 10.0, 90.0, 90.0, 90.0),
        description="the sample's cell: a, b, c (A; orthogonal) or a, b, c, alpha, beta, gamma (A, degrees); the one "
                    "lattice of the experiment (kinematics, resolution and the form factor's |Q|)")
    orient1: tuple[float, float, float] = (1.0, 0.0, 0.0)
    orient2: tuple[float, float, float] = (0.0, 1.0, 0.0)
    limits: dict[str, tuple[float, float]] = Field(default_factory=lambda: {
        "a1": (5.0, 85.0), "a2": (10.0, 170.0), "a3": (-180.0, 180.0), "a4": (-130.0, 130.0),
        "a5": (5.0, 85.0), "a6": (10.0, 170.0)})
    min_abs_a4: float = Field(
        default=4.0, ge=0.0, lt=180.0,
        description="degrees: smallest |A4| (sample scattering angle) that can be measured; below it the "
                    "analyser and detector sit in the direct beam")
    e_limits: tuple[float, float] = Field(default=(-20.0, 60.0), description="meV allowed energy transfer")
    count_time_limits: tuple[float, float] = Field(default=(0.1, 3600.0), description="s")
    motors: MotorConfig = Field(default_factory=MotorConfig)
    noise: NoiseConfig = Field(default_factory=NoiseConfig)
    geometry: GeometryConfig | None = Field(
        default=None, description="Popovici's sizes and distances (cm); present = the Popovici resolution matrix, "
        "absent = Cooper-Nathans")
    kinematics: Literal["tas", "none"] = Field(
        default="tas", description="'none' only for abstract toy benchmarks with no spectrometer (fixed-Q toys)")
    start: tuple[float, float, float, float] = Field(default=(0.0, 0.0, 0.0, 5.0), description="h, k, l, E")
    truth: TruthConfig | None = Field(default=None, description="the simulated instrument's hidden truth; only "
                                      "the instrument driver holds it (never the planner's copy)")
    options: dict[str, Any] = Field(default_factory=dict)

    @field_validator("e_limits")
    @classmethod
    def _e_limits(cls, v):
        lo, hi = v
        if not lo < hi:
            raise ValueError(f"[{lo:g}, {hi:g}] meV: the lower limit must be below the upper one")
        return v

    @field_validator("count_time_limits")
    @classmethod
    def _count_time_limits(cls, v):
        lo, hi = v
        if not 0 < lo <= hi <= MAX_COUNT_TIME:
            raise ValueError(f"[{lo:g}, {hi:g}] s: need 0 < lower <= upper <= {MAX_COUNT_TIME:g} s (the largest "
                             f"count time a request may carry)")
        return v

    @field_validator("limits")
    @classmethod
    def _motor_limits(cls, v):
        for m, (lo, hi) in v.items():
            if not lo < hi:
                raise _LimitError(m, f"[{lo:g}, {hi:g}] degrees: the lower limit must be below the upper one",
                                  [lo, hi])
            if max(abs(lo), abs(hi)) > MAX_MOTOR_ANGLE:
                raise _LimitError(m, f"[{lo:g}, {hi:g}] degrees: a motor limit must lie within "
                                     f"[-{MAX_MOTOR_ANGLE:g}, {MAX_MOTOR_ANGLE:g}] degrees", [lo, hi])
        return v

    @field_validator("lattice", mode="before")
    @classmethod
    def _lattice(cls, v):
        return check_lattice(v)

    def without_truth(self) -> "InstrumentConfig":
        """The planner's instrument config: kinematics, resolution, motors, limits and the noise model - the
        same config with ``truth = None``."""
        return self if self.truth is None else self.model_copy(update={"truth": None})


# ---------------------------------------------------------------------------------------------- planning


class WindowConfig(_Cfg):
    """The measured cut: Q = origin + H * direction, H in [h_min, h_max], E in [e_min, e_max]."""
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: tuple[float, float, float] = (1.0, 1.0, 0.0)
    h_min: float
    h_max: float
    e_min: float
    e_max: float
    n_h: int = Field(default=61, ge=1, le=5000, description="candidate grid points along H")
    n_e: int = Field(default=60, ge=1, le=5000, description="candidate grid points along E")

    @model_validator(mode="after")
    def _check(self):
        if self.h_max < self.h_min:
            raise ValueError(f"h_max ({self.h_max}) must be >= h_min ({self.h_min})")
        if not self.e_max > self.e_min:
            raise ValueError(f"e_max ({self.e_max}) must be > e_min ({self.e_min})")
        return self


class CutConfig(_Cfg):
    """One cut of a ``[domain]``: Q = origin + H * direction, H in [h_min, h_max], E in [e_min, e_max].
    ``h_min = h_max`` is a constant-Q cut (an energy scan), ``e_min = e_max`` a constant-E cut."""
    name: str | None = Field(default=None, max_length=64, description="a label (default 'cut N')")
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    h_min: float = 0.0
    h_max: float = 0.0
    e_min: float
    e_max: float
    n_h: int = Field(default=61, ge=1, le=5000, description="candidate points along H (1 for a constant-Q cut)")
    n_e: int = Field(default=60, ge=1, le=5000, description="candidate points along E (1 for a constant-E cut)")

    @model_validator(mode="after")
    def _check(self):
        if self.h_max < self.h_min:
            raise ValueError(f"h_max ({self.h_max}) must be >= h_min ({self.h_min})")
        if self.e_max < self.e_min:
            raise ValueError(f"e_max ({self.e_max}) must be >= e_min ({self.e_min})")
        if self.h_max > self.h_min and not any(abs(x) > 0 for x in self.direction):
            raise ValueError(f"direction {list(self.direction)} must be non-zero for a cut with h_max > h_min")
        return self


class PlaneConfig(_Cfg):
    """A region of a scattering plane: Q = origin + U * u + V * v (U in [u_min, u_max], V in [v_min, v_max]) at every E
    in [e_min, e_max].  It enters the domain as ``n_v`` rows along u, visited in boustrophedon order (the path runs
    along a row and steps by the row spacing to the next: docs/geometry.md)."""
    name: str | None = Field(default=None, max_length=64)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    u: tuple[float, float, float] = (1.0, 0.0, 0.0)
    v: tuple[float, float, float] = (0.0, 1.0, 0.0)
    u_min: float
    u_max: float
    v_min: float
    v_max: float
    e_min: float
    e_max: float
    n_u: int = Field(default=21, ge=1, le=5000)
    n_v: int = Field(default=11, ge=1, le=500)
    n_e: int = Field(default=30, ge=1, le=5000)

    @model_validator(mode="after")
    def _check(self):
        for lo, hi in (("u_min", "u_max"), ("v_min", "v_max"), ("e_min", "e_max")):
            if getattr(self, hi) < getattr(self, lo):
                raise ValueError(f"{hi} ({getattr(self, hi)}) must be >= {lo} ({getattr(self, lo)})")
        cross = (self.u[1] * self.v[2] - self.u[2] * self.v[1], self.u[2] * self.v[0] - self.u[0] * self.v[2],
                 self.u[0] * self.v[1] - self.u[1] * self.v[0])
        if not any(abs(x) > 1e-12 for x in cross):
            raise ValueError(f"u {list(self.u)} and v {list(self.v)} must be non-zero and not parallel")
        return self


class DomainConfig(_Cfg):
    """The candidate set of an experiment when it is more than one cut: several cuts (each with its own
    origin, direction and ranges; constant-Q and constant-E included) and/or the recorded (h, k, l, E) points of
    data files or folders.  No point is ever moved: a candidate is a point of a cut or a recorded point."""
    cuts: list[CutConfig] = Field(default_factory=list)
    planes: list[PlaneConfig] = Field(default_factory=list, description="regions of a scattering plane (as rows)")
    points: list[str] = Field(default_factory=list, description="data files, folders or glob patterns (any format "
                              "tasai reads) whose recorded (h, k, l, E) points are candidates")

    @model_validator(mode="after")
    def _check(self):
        if not self.cuts and not self.points and not self.planes:
            raise ValueError("a domain needs cuts ([[domain.cuts]]), planes ([[domain.planes]]) or points (data "
                             "files or folders)")
        return self


class DiscoveryConfig(_Cfg):
    policy: str = "enhanced_loggp"
    grid_points: int = Field(default=25, ge=0, description="coarse-grid points before the active policy")
    max_points: int = Field(default=40, ge=0, description="discovery budget before a forced handoff")
    min_active: int = Field(default=5, ge=0, description="active points before the handoff rule may fire")
    handoff: Literal["auto", "fixed"] = "auto"
    signal_snr: float = Field(default=3.0, gt=0, description="auto handoff: a point is signal if (I-bkg)/sigma > this")
    min_signal_points: int = Field(default=6, ge=1)
    min_signal_h_bins: int = Field(default=3, ge=1, description="distinct H bins (of 10) holding signal")
    options: dict[str, Any] = Field(default_factory=dict)
    hand_back: bool = Field(default=False, description="after the handoff, when no candidate model fits (every "
                            "model's deviance per dof at least misfit_ratio x its expected value and above the "
                            "2-sd range counting noise allows), say so in the run log and give the batches back "
                            "to this discovery policy (model-agnostic mapping) until a candidate fits again")
    misfit_ratio: float = Field(default=3.0, gt=1, description="hand_back: deviance per dof over its expected "
                                "value (tasai.inference.likelihood) above which a model does not fit")
    misfit_min_dof: int = Field(default=10, ge=1, description="hand_back: no verdict on fewer degrees of freedom")


class RefinementConfig(_Cfg):
    policy: str = "info_rate"
    gamma: float = Field(default=0.7, gt=0, le=2)
    options: dict[str, Any] = Field(default_factory=dict)


class SequencerConfig(_Cfg):
    name: str = "greedy"
    options: dict[str, Any] = Field(default_factory=dict)


class CommitteeMember(_Cfg):
    provider: str
    model: str | None = None
    options: dict[str, Any] = Field(default_factory=dict)


class CommitteeConfig(_Cfg):
    members: list[CommitteeMember] = Field(default_factory=list)
    decider: str = Field(default="rotate", description="'rotate' or the index/provider name of a pinned decider")
    timeout: float = Field(default=120.0, gt=0, le=3600)
    templates: str | None = Field(default=None, description="folder overriding the built-in prompt templates")
    keys_file: str | None = None
    max_reply_chars: int = Field(default=20000, ge=100)
    fallback_rule: str = Field(default="max_disagreement",
                               description="deterministic rule (tasai.planning.audit) used when the committee gives no valid answer")


class FamilyConfig(_Cfg):
    """A named region of (H, E) used to label menu probes; ``falsification`` marks falsification regions."""
    name: str
    h_min: float = -1e9
    h_max: float = 1e9
    e_min: float = -1e9
    e_max: float = 1e9
    falsification: bool = False


class MenuConfig(_Cfg):
    """The vetted candidate menu the numerical planner hands to auditors."""
    n_items: int = Field(default=12, ge=1, le=64)
    families: list[FamilyConfig] = Field(default_factory=list)
    exclusion_h: float = Field(default=0.06, ge=0, description="drop probes this close (H) to a measured point...")
    exclusion_e: float = Field(default=1.5, ge=0, description="...and this close in E")
    min_predicted: float = Field(default=0.0, ge=0, description="drop probes whose predicted intensity is below this")
    falsify_z: float = Field(default=2.0, ge=0, description="flag a probe as falsification when z >= this in a falsification family")
    diversity_h: float | None = Field(default=None, ge=0, description="menu rows at least this far apart in H... (None = exclusion_h)")
    diversity_e: float | None = Field(default=None, ge=0, description="...or this far apart in E (None = exclusion_e)")
    move_weight: float = Field(default=0.0, ge=0, description="row score = max G / (1 + move_weight * move_time[s])")
    min_posterior: float = Field(default=1e-4, ge=0, le=1, description="a competitor is live when its posterior >= this")
    competitors: Literal["auto", "runner_up", "all"] = Field(
        default="auto", description="G against the runner-up or every live competitor; auto = the auditor's choice")
    predictive_variance: bool = Field(
        default=True, description="G = dI^2 / (2 (sigma^2 + v_leader + v_competitor)), v = the fits' predictive "
                                  "variance g^T Sigma g; false = the measurement sigma only")
    refit_rows: int = Field(
        default=32, ge=0, le=512, description="re-score this many probes (the best by the linear G, spread by the "
        "diversity rule) by refitting the leader: G = the rise of its best chi2 / 2 when the probe returns the "
        "competitor's prediction; the menu is chosen from them.  0 = the linear formula only")


class AuditConfig(_Cfg):
    auditor: str = "none"
    max_inject: int = Field(default=2, ge=0)
    scenario: str = Field(default="generic", description="prompt hint name for LLM auditors")
    menu: MenuConfig = Field(default_factory=MenuConfig)
    options: dict[str, Any] = Field(default_factory=dict)
    committee: CommitteeConfig = Field(default_factory=CommitteeConfig)


class MappingConfig(_Cfg):
    """The optional ``mapping`` phase (:mod:`tasai.planning.mapping`): once the fitted model is decisive, fits the data
    and predicts its map precisely (and, with ``stop.max_rel_stderr`` set, has that parameter precision), the
    rest of the budget goes to the map-aware policy ``policy`` instead of stopping."""
    policy: str | None = Field(default=None, description="refinement-kind plugin of the mapping phase (e.g. "
                               "'map_idw'); None = no mapping phase")
    options: dict[str, Any] = Field(default_factory=dict)
    map_error: float = Field(default=0.02, gt=0, lt=1, description="start once the fitted map's expected error "
                             "(Laplace propagation, truth-weighted as the blind scorer) is at most this")
    max_redchi: float = Field(default=3.0, gt=0, description="...and the leader's reduced chi^2 is at most this")
    min_physics: int = Field(default=0, ge=0, description="...and at least this many physics-phase points were measured")
    n_ref: int = Field(default=30, ge=2, le=200, description="reference grid (n_ref x n_ref) of the map-error check")
    pool_agreeing: bool = Field(default=True, description="decisive about the map: rivals whose fitted map agrees "
                                "with the leader's to map_error (a nested class at its boundary, e.g. a second "
                                "branch of weight 0) are pooled with the leader before the decisive ratio is "
                                "checked; false = the leader alone must be decisive")


class StopConfig(_Cfg):
    """When a run stops (README "Stopping"): at ``run.budget`` measurements; earlier when ``max_rel_stderr`` is
    set and the leader is decisive and that precise; earlier when ``max_beam_time`` is set and used up."""
    decisive_ratio: float = Field(default=100.0, gt=1)
    max_rel_stderr: float | None = Field(default=None, gt=0, description="stop when every free parameter is this precise")
    min_measurements: int = Field(default=0, ge=0)
    max_beam_time: float | None = Field(default=None, gt=0, description="seconds of instrument time (counting + "
                                        "moves); no measurement starts once the instrument clock has reached it")


class InferenceConfig(_Cfg):
    n_starts: int = Field(default=6, ge=1, le=200)
    escalate_chi2: float = Field(default=5.0, gt=0)
    mcmc: bool = Field(default=True, description="escalate to emcee when local fits fail (needs the mcmc extra)")
    mcmc_steps: int = Field(default=600, ge=50)
    mcmc_walkers: int = Field(default=24, ge=4)
    bound_penalty: bool = False
    multistart_every: int = Field(default=4, ge=1, description="extra multi-starts every N batch-boundary updates")
    multistart_nfev: int = Field(default=80, ge=10, description="function-evaluation cap of one cheap multi-start")
    max_nfev: int = Field(default=400, ge=10, description="function-evaluation cap of a warm / polishing fit")
    bound_tol: float = Field(default=1e-3, gt=0, lt=0.5, description="a parameter within this fraction of its range "
                                                                     "of a bound counts as pinned at the bound")
    mcmc_burn: float = Field(default=0.5, ge=0, lt=1, description="fraction of MCMC steps discarded as burn-in")
    escalate_min_weight: float = Field(default=1e-3, ge=0, le=1, description="escalate only models whose AIC "
                                       "weight is at least this (dead models do not steer the planner)")
    prior_in_fit: bool = Field(default=False, description="MAP: the free parameters' Gaussian priors (prior_mean "
                               "+- prior_sigma) enter the fitted objective; chi2 / AIC stay the data's")
    explore: int = Field(default=0, ge=0, le=100_000, description="global chi2 exploration at every update: "
                         "this many parameter vectors (uniform in the bounds, as many from the priors) scored at "
                         "once, the best distinct ones polished; other optima kept as FitResult.basins; 0 = off")
    explore_polish: int = Field(default=6, ge=1, le=1000, description="exploration: distinct vectors polished")
    basin_dchi2: float = Field(default=9.0, gt=0, description="exploration: keep optima within this chi2 of the best")
    likelihood: Literal["auto", "poisson", "gaussian"] = Field(
        default="auto", description="'auto': Poisson (negative binomial with the systematic) where a point has raw "
        "counts and an exposure, Gaussian where it has not; 'poisson' requires counts everywhere; 'gaussian' is "
        "the old weighted least squares on (I, sigma) (tasai.inference.likelihood)")
    systematic: float | None = Field(
        default=None, ge=0, le=1, description="fractional systematic of the count likelihood (Var n = mu + "
        "(s mu)^2); None = the instrument's noise.systematic")


class BusConfig(_Cfg):
    mode: Literal["embedded", "zenoh"] = "embedded"
    connect: list[str] = Field(default_factory=list)
    listen: list[str] = Field(default_factory=list)
    user: str | None = None
    password_env: str | None = Field(default=None, description="environment variable holding the password")
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    timeout: float = Field(default=30.0, gt=0)
    prefix: str = "tasai"
    # distributed runs (tasai.run.bus); additive fields
    session_mode: Literal["auto", "peer", "client"] = Field(
        default="auto", description="zenoh mode: 'auto' = peer when listening, client when only connecting")
    password_file: str | None = Field(default=None, description="file whose first line is the password")
    users_file: str | None = Field(
        default=None, description="listening side: file of 'user:password' lines; peers must authenticate")
    tls_mtls: bool = Field(default=False, description="mutual TLS: both sides present a certificate")
    shared_memory: bool = Field(default=False, description="zenoh shared-memory transport (/dev/shm files)")
    lease: float = Field(default=2.0, ge=0.2, le=600, description="s; link lease, bounds hung-peer detection")
    reconnect_timeout: float = Field(
        default=600.0, gt=0, description="s the planner waits for a lost instrument before giving up")
    audit_timeout: float = Field(default=180.0, gt=0, description="s to wait for a remote auditor's decision")
    instrument_users: list[str] | None = Field(
        default=None, description="listening side with users_file: only these users may send measurement "
                                  "requests (others may watch); None = every authenticated user")
    # security (issue 28; tasai.run.bus and docs/security.md)
    insecure: bool = Field(default=False, description="allow a listen endpoint without authentication (and a "
                                                      "non-loopback one without TLS), and unsigned replies")
    roles: dict[Literal["planner", "instrument", "auditor", "watcher"], list[str]] | None = Field(
        default=None, description="listening side with users_file: the users of each role (deny by default)")
    credentials: str | None = Field(default=None, description="connecting side: the credential file a host "
                                                              "generated (JSON; user, password, host key)")
    credentials_dir: str | None = Field(default=None, description="where hosts write generated credentials, keys "
                                                                  "and their record (default $TASAI_BUS_DIR or "
                                                                  "~/.local/share/tasai/bus)")
    host_key: str | None = Field(default=None, description="instrument host: its Ed25519 private key (PEM)")
    host_public_key: str | None = Field(default=None, description="planner/watcher: the instrument host's "
                                                                  "Ed25519 public key (PEM)")
    max_message_bytes: int = Field(default=65536, ge=4096, le=64 * 2**20,
                                   description="largest request, measurement, state or event payload")
    max_audit_bytes: int = Field(default=2**20, ge=65536, le=256 * 2**20,
                                 description="largest audit request or decision payload")
    readback_tolerance_hkl: float = Field(default=0.05, gt=0, le=1.0,
                                          description="r.l.u.; largest |read-back - requested| of h, k, l")
    readback_tolerance_E: float = Field(default=0.5, gt=0, le=10.0,
                                        description="meV; largest |read-back - requested| of E")
    reply_attempts: int = Field(default=3, ge=1, le=100,
                                description="invalid replies to one request before it is logged as refused")
    table_size: int = Field(default=256, ge=8, le=100000,
                            description="replies the host keeps in memory for resent ids (all are on disk)")


class RunConfig(_Cfg):
    name: str = "run"
    seed: int = Field(default=0, ge=0)
    budget: int = Field(default=90, ge=1, le=100000)
    batch_size: int = Field(default=5, ge=1, le=1000)
    count_time: float = Field(default=60.0, gt=0, description="s per point; within instrument.count_time_limits "
                              "(checked with the instrument's table)")


class ExperimentConfig(_Cfg):
    run: RunConfig = Field(default_factory=RunConfig)
    instrument: InstrumentConfig = Field(default_factory=InstrumentConfig)
    observation: ObservationConfig = Field(default_factory=ObservationConfig)
    window: WindowConfig | None = Field(default=None, description="the one cut of a one-cut experiment")
    domain: DomainConfig | None = Field(default=None, description="several cuts and/or recorded points "
                                        "(instead of [window])")
    models: list[CandidateModelConfig] = Field(default_factory=list)
    discovery: DiscoveryConfig = Field(default_factory=DiscoveryConfig)
    refinement: RefinementConfig = Field(default_factory=RefinementConfig)
    sequencer: SequencerConfig = Field(default_factory=SequencerConfig)
    audit: AuditConfig = Field(default_factory=AuditConfig)
    stop: StopConfig = Field(default_factory=StopConfig)
    mapping: MappingConfig = Field(default_factory=MappingConfig)
    inference: InferenceConfig = Field(default_factory=InferenceConfig)
    bus: BusConfig = Field(default_factory=BusConfig)
    seeds: list[tuple[float, float] | tuple[float, float, float, float]] = Field(
        default_factory=list, description="points measured first: (H, E) on the cut (a domain: H = its path "
                                          "coordinate) or (h, k, l, E) on the candidate set")
    # the truth is reachable as truth.params.<name> (an alias of instrument.truth); planner-side code gets
    # without_truth(), the simulated driver alone the full config

    @model_validator(mode="after")
    def _check(self):
        names = [m.name for m in self.models]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"models: duplicate model names {sorted(dup)}")
        for m in self.models:
            for parent in m.nested_in:
                if parent not in names:
                    raise ValueError(f"models.{m.name}.nested_in: unknown model {parent!r}; models are {names}")
        if (self.window is None) == (self.domain is None):
            if self.window is None:
                raise ConfigError("window", "required key is missing: the candidate set is a [window] (one cut) or a "
                                            "[domain] (several cuts and/or recorded points)")
            raise ConfigError("domain", "give either [window] (one cut) or [domain] (several cuts and/or recorded "
                                        "points), not both")
        # the limits the instrument host enforces on every request, checked here before anything moves
        lo, hi = self.instrument.count_time_limits
        t = self.run.count_time
        if not lo <= t <= hi:
            raise _LimitError("run.count_time", f"{t:g} s is outside instrument.count_time_limits [{lo:g}, {hi:g}] s "
                              f"(the instrument would refuse every request)", t)
        self._one_lattice()
        return self

    def _one_lattice(self) -> None:
        """The crystal has one cell: ``instrument.lattice`` (kinematics, resolution) and ``observation.lattice``
        (the form factor's |Q|) are the same numbers.  Given in one place it fills the other; given in both they
        must agree; given in neither, the form factor has no lattice and says so (never a made-up cell)."""
        inst_set = "lattice" in self.instrument.model_fields_set
        obs = self.observation.lattice
        if obs is not None and inst_set:
            if any(abs(x - y) > 1e-9 * max(1.0, abs(y)) for x, y in zip(obs, self.instrument.lattice)):
                raise ConfigError("observation.lattice", f"{list(obs)} differs from instrument.lattice "
                                  f"{list(self.instrument.lattice)}: the crystal has one cell - give it once, as "
                                  "instrument.lattice", value=list(obs))
        elif obs is None and inst_set:
            self.observation = self.observation.model_copy(update={"lattice": self.instrument.lattice})
        elif obs is not None:
            self.instrument = self.instrument.model_copy(update={"lattice": obs})
        if self.observation.form_factor and self.observation.lattice is None:
            raise ConfigError("instrument.lattice", f"observation.form_factor = {self.observation.form_factor!r} "
                              "needs the crystal's lattice for |Q|: set instrument.lattice = [a, b, c, alpha, beta, "
                              "gamma] (A, degrees; three numbers for orthogonal axes)")

    def without_truth(self) -> "ExperimentConfig":
        """The planner's config: everything but the simulated instrument's hidden truth
        (``instrument.truth = None``).  The controller, the policies, the auditors and the run summary only
        ever see this; the truth stays with the driver built from the full config."""
        if self.instrument.truth is None:
            return self
        return self.model_copy(update={"instrument": self.instrument.without_truth()})

    def observation_for(self, overrides: dict[str, Any]) -> ObservationConfig:
        data = self.observation.model_dump()
        data.update(overrides)
        return ObservationConfig.model_validate(data)


# ---------------------------------------------------------------------------------------------- loading


def _fmt_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models an annotation can hold (through Optional, unions, lists and dicts)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    for arg in typing.get_args(annotation):
        out += [m for m in _models_in(arg) if m not in out]
    return out


def _keys_at(model: type[BaseModel] | None, loc: tuple) -> list[str]:
    """The valid keys of the table at ``loc`` (the location of an unknown key) inside ``model``."""
    nodes = [model] if model is not None else []
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        named = [m for m in nodes if m.__name__ == part]  # pydantic names the union member it tried
        if named:
            nodes = named
            continue
        nxt: list[type[BaseModel]] = []
        found = False
        for m in nodes:
            f = m.model_fields.get(part) or next((f for f in m.model_fields.values() if f.alias == part), None)
            if f is not None:
                found = True
                nxt += _models_in(f.annotation)
        if found:  # otherwise ``part`` is a key of a dict of models (e.g. models[0].params.J1): stay
            nodes = nxt
    keys: list[str] = []
    for m in nodes:
        keys += [f.alias or n for n, f in m.model_fields.items() if (f.alias or n) not in keys]
    return keys


class _LimitError(ValueError):
    """A check naming its own dotted key below the validated model's location (a cross-field check of
    :class:`ExperimentConfig` names e.g. ``run.count_time``, a motor check ``a1`` below ``instrument.limits``)."""

    def __init__(self, key: str, message: str, value: Any = None):
        self.key, self.message, self.value = key, message, value
        super().__init__(message)


def _raise_pydantic(exc: ValidationError, prefix: str = "", data: Any = None, model: type[BaseModel] | None = None,
                    hint: str = "see `tasai schema experiment-config`", top_level: tuple[str, ...] = ()) -> None:
    err = exc.errors()[0]
    cause = (err.get("ctx") or {}).get("error")
    if isinstance(cause, _LimitError):
        key = ".".join([prefix] * bool(prefix) + [_fmt_loc(tuple(err.get("loc", ())))] * bool(err.get("loc"))
                       + [cause.key])
        raise ConfigError(key, cause.message, cause.value) from None
    raw_loc = tuple(err.get("loc", ()))
    loc = _fmt_loc(raw_loc)
    key = f"{prefix}.{loc}" if prefix and loc != "(top level)" else (prefix or loc)
    msg = err.get("msg", "invalid value")
    if err.get("type") == "value_error" and msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
        if isinstance(cause, ValueError):   # our own validators' messages already quote the value
            raise ConfigError(key, msg, err.get("input")) from None
    if err.get("type") == "finite_number":
        msg = "must be a finite number"
    if err.get("type") == "extra_forbidden":
        valid = _keys_at(model, raw_loc) + (list(top_level) if len(raw_loc) == 1 else [])
        guess = did_you_mean(str(raw_loc[-1]) if raw_loc else "", valid)
        if guess:
            msg = f"unknown key.{guess} ({hint})"
        elif valid:
            msg = f"unknown key; allowed: {', '.join(valid)}"
        else:
            msg = f"unknown key (check the spelling; {hint})"
    elif err.get("type") == "missing":
        msg = "required key is missing"
    val = err.get("input", None)
    if err.get("type") not in ("missing",) and not isinstance(val, dict):
        msg = f"{msg} (got {val!r})"
    raise ConfigError(key, msg, val) from None


def validate_config(data: dict[str, Any]) -> ExperimentConfig:
    data = copy.deepcopy(data)
    if "truth" in data:  # alias: [truth] is the simulated instrument's hidden truth
        truth = data.pop("truth")
        data.setdefault("instrument", {})
        if isinstance(data["instrument"], dict):
            base = data["instrument"].get("truth") or {}
            if isinstance(base, dict) and isinstance(truth, dict):
                merged = {**base, **truth}
                if isinstance(base.get("params"), dict) and isinstance(truth.get("params"), dict):
                    merged["params"] = {**base["params"], **truth["params"]}
                data["instrument"]["truth"] = merged
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as exc:
        _raise_pydantic(exc, model=ExperimentConfig, top_level=("truth",))
    raise AssertionError("unreachable")


def validate_options(model: type[BaseModel], options: dict[str, Any], where: str) -> dict[str, Any]:
    """Validate a plugin's options table; return it as plain keyword arguments.

    A bad value raises :class:`ConfigError` naming ``{where}.options.<key>``; an unknown key names the
    nearest valid one."""
    obj = validate_model(model, options or {}, f"{where}.options")
    return {k: getattr(obj, k) for k in type(obj).model_fields}


def validate_model(model: type[BaseModel], data: Any, where: str, *,
                   hint: str = "see `tasai plugins --json`") -> BaseModel:
    """``model.model_validate(data)``, with a failure raised as one :class:`ConfigError` line naming the
    dotted key under ``where``, the value and what is allowed (the nearest valid name for an unknown key)."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        _raise_pydantic(exc, prefix=where, model=model, hint=hint)
    raise AssertionError("unreachable")


def parse_value(text: str) -> Any:
    """Parse a ``--set`` value as TOML (numbers, booleans, strings, arrays, inline tables); fall back to a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``dotted.key=value`` overrides.  List items are addressed by index or, for ``models``, by name."""
    data = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(item, "an override must look like dotted.key=value")
        key, _, raw = item.partition("=")
        key = key.strip()
        parts = key.split(".")
        if not key or any(not p for p in parts):
            raise ConfigError(key or item, "empty key segment in override")
        node: Any = data
        for i, part in enumerate(parts[:-1]):
            nxt_is_index = parts[i + 1].isdigit()
            if isinstance(node, list):
                node = _list_item(node, part, ".".join(parts[: i + 1]))
                continue
            if part not in node or node[part] is None:
                node[part] = [] if nxt_is_index else {}
            node = node[part]
        last = parts[-1]
        value = parse_value(raw.strip())
        if isinstance(node, list):
            if last.isdigit() and int(last) < len(node):
                node[int(last)] = value
            else:
                raise ConfigError(key, f"no list item {last!r}")
        elif isinstance(node, dict):
            node[last] = value
        else:
            raise ConfigError(key, f"cannot set a key inside a {type(node).__name__} value")
    return data


def _list_item(node: list, part: str, key: str) -> Any:
    if part.isdigit():
        idx = int(part)
        if idx >= len(node):
            raise ConfigError(key, f"index {idx} is out of range (the list has {len(node)} items)")
        return node[idx]
    for item in node:
        if isinstance(item, dict) and item.get("name") == part:
            return item
    names = [it.get("name") for it in node if isinstance(it, dict)]
    raise ConfigError(key, f"no item named {part!r}; items are {names}")


def read_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(str(path), "config file not found")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"malformed TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(str(path), "config file is not UTF-8 text") from None


def load_config(path: str | Path | None = None, overrides: list[str] | None = None,
                data: dict[str, Any] | None = None) -> tuple[ExperimentConfig, dict[str, Any]]:
    """Read, override and validate a config.  Returns the model and the raw (overridden) mapping."""
    if data is None:
        data = read_toml(path) if path is not None else builtin_config("pilot")
    data = apply_overrides(data, overrides or [])
    return validate_config(data), data


def builtin_config(name: str) -> dict[str, Any]:
    from importlib import resources
    try:
        text = resources.files("tasai").joinpath("configs", f"{name}.toml").read_text()
    except FileNotFoundError:
        raise ConfigError(name, "no built-in config of that name") from None
    return tomllib.loads(text)


def config_json_schema() -> dict[str, Any]:
    return ExperimentConfig.model_json_schema()


def finite(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def dumps(data: Any) -> str:
    return json.dumps(data, indent=2, sort_keys=True, default=str)


# ---------------------------------------------------------------------------------------------- TOML out


def _toml_key(k: str) -> str:
    import re
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)   # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(str(k))} = {_toml_value(x)}" for k, x in v.items()
                                if x is not None) + " }" if v else "{}"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def to_toml(data: dict[str, Any], header: str = "") -> str:
    """A mapping as TOML text (tables, arrays of tables, inline values; ``None`` is left out, as TOML has no
    null).  ``tomllib.loads(to_toml(d))`` gives ``d`` back without its ``None`` values."""
    out: list[str] = [f"# {ln}" if ln else "#" for ln in header.splitlines()]

    def table(d: dict, path: list[str], array: bool = False) -> None:
        scalars = [(k, v) for k, v in d.items() if v is not None and not _is_table(v) and not _is_table_array(v)]
        subs = [(k, v) for k, v in d.items() if _is_table(v) or _is_table_array(v)]
        if path:
            name = ".".join(_toml_key(p) for p in path)
            if scalars or array or not subs:
                out.append("")
                out.append(f"[[{name}]]" if array else f"[{name}]")
        for k, v in scalars:
            out.append(f"{_toml_key(str(k))} = {_toml_value(v)}")
        for k, v in subs:
            if _is_table(v):
                table(v, path + [str(k)])
            else:
                for item in v:
                    table(item, path + [str(k)], array=True)

    table(data, [])
    return "\n".join(out).lstrip("\n") + "\n"


def _is_table(v: Any) -> bool:
    return isinstance(v, dict) and bool(v)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def resolved_toml(cfg: ExperimentConfig, *, truth: bool = True) -> str:
    """``config.toml`` of a run folder: the resolved config (every default filled in, ``--set`` overrides
    applied) as TOML; ``truth=False`` leaves the hidden truth out (a planner host never writes it)."""
    data = cfg.model_dump(mode="json", by_alias=True, exclude_none=True)
    if not truth:
        data.get("instrument", {}).pop("truth", None)
    return to_toml(data, header="The resolved configuration of this run: the config file with every --set override "
                                "applied and every\ndefault filled in (`tasai run config.toml` repeats the run)."
                                + ("" if truth else "\nThe hidden truth is not here: only the instrument host holds it."))
