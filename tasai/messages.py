"""Typed messages (pydantic v2).  Everything that crosses a process boundary or lands in the run log is one
of these; their JSON Schemas are exported by ``tasai schema NAME`` and enforced with jsonschema at every
wire boundary (see :mod:`tasai.schemas`)."""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

Phase = Literal["seed", "grid", "discovery", "physics", "audit", "refinement", "mapping"]
Mode = Literal["loggp_active", "physics"]


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False)


class Provenance(_Msg):
    """Why a point was measured."""
    phase: Phase
    policy: str = Field(description="plugin name of the policy or sequencer that proposed the point")
    auditor: str | None = Field(default=None, description="auditor that injected the point, if any")
    menu_id: str | None = Field(default=None, description="candidate-menu row id (e.g. D03) if injected")
    batch: int | None = Field(default=None, ge=0)
    is_falsification_probe: bool = False


class MeasurementRequest(_Msg):
    """One point the planner asks the instrument to count."""
    id: str = Field(min_length=1, max_length=200, description="unique, idempotency key")
    seq: int = Field(ge=0, description="position in the run's measurement sequence")
    run_id: str = Field(min_length=1, max_length=200)
    h: float
    k: float
    l: float
    E: float = Field(description="energy transfer, meV")
    count_time: float | None = Field(default=None, gt=0, le=1e5, description="seconds; or give monitor")
    monitor: float | None = Field(default=None, gt=0, description="monitor counts to count to")
    provenance: Provenance

    @field_validator("h", "k", "l", "E")
    @classmethod
    def _finite(cls, v: float) -> float:
        import math
        if not math.isfinite(v):
            raise ValueError("must be a finite number")
        return v

    def model_post_init(self, __context: Any) -> None:
        if (self.count_time is None) == (self.monitor is None):
            raise ValueError("exactly one of count_time or monitor must be given")


class Measurement(_Msg):
    """What the instrument returns for a request."""
    request_id: str
    seq: int = Field(ge=0)
    run_id: str
    h: float
    k: float
    l: float
    E: float
    counts: float = Field(ge=0)
    count_time: float = Field(gt=0, description="seconds actually counted")
    monitor: float | None = None
    intensity: float = Field(description="counts per second (or per monitor unit)")
    exposure: float | None = Field(default=None, gt=0, description="counts per unit of intensity, so that "
                                   "intensity = counts / exposure (count_time x counts_per_unit, or the monitor "
                                   "over the monitor unit); None when counts are not raw detector counts (a "
                                   "Gaussian-noise simulation, a table of intensities): the fit is then Gaussian")
    sigma: float = Field(gt=0, description="one-sigma uncertainty of intensity, incl. systematic floor")
    move_time: float = Field(ge=0, description="seconds spent moving to the point")
    started_at: float = Field(description="instrument clock (s) when the move began")
    finished_at: float = Field(description="instrument clock (s) when counting ended")
    angles: dict[str, float] | None = None
    instrument: str = "unknown"
    provenance: Provenance
    source: dict[str, Any] | None = Field(default=None, description="the control system's own record of the count "
                                          "(e.g. NICOS scan number, data file, detector values)")


class Refusal(_Msg):
    """The instrument's refusal of a request, with the reason naming the check or limit."""
    request_id: str
    reason: str
    limits: dict[str, tuple[float, float]] | None = Field(
        default=None, description="motor -> allowed (low, high) the refusal showed (the planner drops candidates "
                                  "outside them)")


class MenuItem(_Msg):
    """One vetted probe on a candidate menu: already inside kinematic and safety limits."""
    id: str = Field(pattern=r"^D\d{2,3}$")
    h: float
    k: float
    l: float
    E: float
    family: str = Field(description="e.g. gap_check, midzone, band_edge, optic, pocket")
    move_time: float = Field(ge=0)
    G: dict[str, float] = Field(description="falsification value dI^2/(2 sigma^2) of the leader vs each competitor")
    score: float
    predicted: dict[str, float] = Field(default_factory=dict, description="model name -> predicted intensity")
    sigma: float = Field(gt=0)
    is_falsification_probe: bool = False


class CandidateMenu(_Msg):
    id: str = Field(description="menu id, unique per run and batch")
    batch: int = Field(ge=0)
    leader: str
    competitors: list[str]
    items: list[MenuItem] = Field(max_length=64)


class RecentPoint(_Msg):
    h: float
    k: float
    l: float
    E: float
    intensity: float
    sigma: float
    phase: str


class AuditRequest(_Msg):
    """The loop state an auditor may see.  It never contains the truth."""
    run_id: str
    batch: int = Field(ge=0)
    batch_size: int = Field(ge=1)
    n_measurements: int = Field(ge=0)
    budget: int = Field(ge=1)
    max_inject: int = Field(ge=0)
    allowed_modes: list[Mode]
    last_mode: Mode | None = None
    last_reason: str | None = None
    points_since_loggp: int = Field(ge=0)
    posterior: dict[str, float]
    entropy: float
    margin: float
    coverage: float = Field(description="fraction of measurements inside the falsification region(s)")
    ambiguity: str = Field(description="one line describing the current ambiguity, generated from state")
    scenario: str = Field(default="generic", description="prompt hint name")
    window: dict[str, list[float]] = Field(description="allowed ranges, e.g. {'H': [0.5, 1.7], 'E': [0.5, 30]}")
    recent: list[RecentPoint]
    menu: CandidateMenu
    last_violation: str | None = None


class AuditDecision(_Msg):
    mode: Mode
    inject_ids: list[str] = Field(default_factory=list)
    reason: str = ""
    auditor: str
    provider: str | None = None
    model: str | None = None
    fallback: bool = False
    fallback_reason: str | None = None


EventType = Literal["run_started", "run_resumed", "phase_changed", "batch_queued", "batch_planned", "fit", "escalation",
                    "audit", "llm_call", "checkpoint", "instrument_lost", "instrument_back", "refused",
                    "stopped", "run_finished", "warning"]


class RunEvent(_Msg):
    type: EventType
    seq: int = Field(ge=0, description="number of measurements recorded when the event happened")
    t: float = Field(description="instrument clock, seconds")
    data: dict[str, Any] = Field(default_factory=dict)


class AuditReply(_Msg):
    """An auditor host's answer: the decision, and the LLM call records made while reaching it (prompt,
    reply, provider, model, latency, problem - the committee's ``llm_call`` data), which the planner writes
    to its run log as ``llm_call`` events, as an embedded committee's would be."""
    decision: AuditDecision
    calls: list[dict[str, Any]] = Field(default_factory=list, max_length=64)


MESSAGE_MODELS: dict[str, type[BaseModel]] = {
    "measurement-request": MeasurementRequest,
    "measurement": Measurement,
    "refusal": Refusal,
    "candidate-menu": CandidateMenu,
    "audit-request": AuditRequest,
    "audit-decision": AuditDecision,
    "audit-reply": AuditReply,
    "run-event": RunEvent,
}
