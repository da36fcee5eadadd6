"""The deterministic hybrid router (Supplementary S5, notes §7.6) and the bare Log-GP baseline.

``hybrid_router`` chooses the mode of the next batch and injects nothing:

1. hold the current mode until it has run ``min_run_points`` (2) measurements;
2. force ``loggp_active`` whenever ``forced_interval`` (6) measurements have passed since the last
   Log-GP batch;
3. ``loggp_active`` if posterior entropy >= 0.20 nats, falsification coverage < 0.10, or margin < 0.35;
4. otherwise ``physics``.

Its state (last mode, points since the last Log-GP batch, the current run length) is read from the
:class:`~tasai.messages.AuditRequest`, so decisions are deterministic and a resumed run repeats them.
``loggp_only`` always answers ``loggp_active`` (the bare Log-GP row of the ghost-optic ablation).
"""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict

from tasai.api import (AuditDecision, Auditor, AuditorSpec, AuditRequest, decide_rule, hookimpl, RouterOptions,
                       validate_decision)


class HybridRouter(Auditor):
    name = "hybrid_router"
    menu_competitors = "runner_up"

    def __init__(self, min_run_points: int = 2, forced_interval: int = 6, entropy_min: float = 0.20,
                 coverage_min: float = 0.10, margin_min: float = 0.35):
        self.thresholds = RouterOptions(min_run_points=min_run_points, forced_interval=forced_interval,
                                        entropy_min=entropy_min, coverage_min=coverage_min,
                                        margin_min=margin_min).thresholds()

    def decide(self, request: AuditRequest) -> AuditDecision:
        return validate_decision(decide_rule(request, "hybrid_router", thresholds=self.thresholds,
                                             auditor=self.name), request)


class _NoOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LogGPOnly(Auditor):
    name = "loggp_only"
    menu_competitors = "runner_up"

    def decide(self, request: AuditRequest) -> AuditDecision:
        return validate_decision(decide_rule(request, "loggp_only", auditor=self.name), request)


@hookimpl
def tasai_auditors():
    yield AuditorSpec(name="hybrid_router", factory=HybridRouter, options=RouterOptions,
                      summary="Deterministic mode router: Log-GP on ambiguity or every 6 points, else physics")
    yield AuditorSpec(name="loggp_only", factory=LogGPOnly, options=_NoOptions,
                      summary="Bare Log-GP exploration every batch, no injections (baseline)")
