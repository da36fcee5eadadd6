"""Deterministic falsification auditors: ``max_disagreement`` (leader vs runner-up), ``max_disagreement_all``
(leader vs every live competitor) and ``none`` (the refinement-only baseline).

They share the audit action space of every auditor: a mode (``loggp_active`` or ``physics``) and up to
``max_inject`` ids of the vetted candidate menu, measured first.  Ranking (notes §7.6): falsification
probes first, then the falsification value G = dI^2/(2 sigma^2) of the leader against the runner-up
(or, for ``_all``, the largest G over the live competitors), then the row score.  The rules live in
:mod:`tasai.planning.audit`, so the LLM committee's fallback (:func:`tasai.planning.audit.deterministic_choice`) is the same
code.
"""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (AuditDecision, Auditor, AuditorSpec, AuditRequest, decide_rule, hookimpl, RouterOptions,
                       RouterThresholds, validate_decision)


class MaxDisagreementOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    mode_rule: Literal["physics", "hybrid_router"] = Field(
        default="physics", description="'physics' every batch, or the hybrid router's mode (shared action space)")
    min_G: float = Field(default=0.0, ge=0, description="inject only rows whose G exceeds this")
    router: RouterOptions = Field(default_factory=RouterOptions)


class NoneOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RuleAuditor(Auditor):
    """One deterministic rule of :mod:`tasai.planning.audit` as an :class:`~tasai.planning.policy.Auditor`."""

    rule = "none"
    menu_competitors = "runner_up"

    def __init__(self, mode_rule: str = "physics", min_G: float = 0.0, router=None, name: str | None = None):
        self.name = name or self.rule
        self.mode_rule = mode_rule
        self.min_G = float(min_G)
        r = router if router is not None else RouterOptions()
        self.thresholds = r.thresholds() if isinstance(r, RouterOptions) else RouterThresholds(**dict(r))

    def decide(self, request: AuditRequest) -> AuditDecision:
        d = decide_rule(request, self.rule, mode_rule=self.mode_rule, min_g=self.min_G,
                        thresholds=self.thresholds, auditor=self.name)
        return validate_decision(d, request)


class MaxDisagreement(RuleAuditor):
    rule = "max_disagreement"
    menu_competitors = "runner_up"


class MaxDisagreementAll(RuleAuditor):
    rule = "max_disagreement_all"
    menu_competitors = "all"


class NoAudit(RuleAuditor):
    rule = "none"

    def __init__(self):
        super().__init__()


@hookimpl
def tasai_auditors():
    yield AuditorSpec(name="max_disagreement", factory=MaxDisagreement, options=MaxDisagreementOptions,
                      summary="Inject the menu probes that best separate the leader from the runner-up (top two)")
    yield AuditorSpec(name="max_disagreement_all", factory=MaxDisagreementAll, options=MaxDisagreementOptions,
                      summary="Inject the menu probes that best separate the leader from any live competitor")
    yield AuditorSpec(name="none", factory=NoAudit, options=NoneOptions,
                      summary="No audit: physics refinement every batch, no injections (baseline)")
