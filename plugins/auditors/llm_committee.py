"""The LLM committee auditor (paper §5.1, Supplementary S5).

At a batch boundary the committee sees an :class:`tasai.messages.AuditRequest` (loop state only, never the
truth), rendered into a prompt packet by Jinja2 templates (``prompts/``; a user folder may override any
template).  Two members propose independently and concurrently; the third decides, seeing both proposals
after validation.  The decider rotates by batch (``members[batch % n]``) unless pinned.

Every reply must be one JSON object satisfying a strict JSON Schema built for this request::

    {"mode": <one of the allowed modes>, "inject_ids": [<menu ids>, <= max_inject, unique],
     "reason": <string <= 500 chars>}            (additionalProperties: false)

A reply is discarded when it is longer than ``max_reply_chars``, holds no JSON object, repeats a key,
breaks the schema (extra keys, off-menu or duplicate ids, too many ids, an unknown mode), writes raw
coordinates anywhere (``H=0.3``, ``E: 2``, ``(0.3, 2)``) or carries an instruction-override phrase.  If the
decider's reply is discarded, or its call fails (timeout, HTTP error, missing key, ...), the decision is
the deterministic rule's choice (``tasai.planning.audit.deterministic_choice``), recorded with ``fallback=True``
and a ``fallback_reason``.  The committee never emits a point that is not on the menu.

Every call (prompt, reply, provider, model, latency, usage, problem) is handed to the ``log`` callable;
the decider's record also carries the final decision, whether it was a fallback, the deterministic rule's
choice for the same request (``rule_choice``) and whether the committee's own decision equals it
(``agrees_with_rule``: same mode and same set of ids; None on a fallback).

Members whose provider has ``accepts_schema`` (``openai_compatible``; ``gguf`` with ``runtime =
"llama-server"``) receive :func:`decoding_schema` with every call - the contract, tightened so that a grammar
also enforces what only the parser checks (ids without repeats, a reason that cannot spell a coordinate) -
and constrain their decoding to it (structured outputs / grammar sampling); the reply is validated against
the contract all the same.

Configuration (the paper's pool: Claude Code, Gemini CLI and Codex CLI; any provider plugin works)::

    [audit]
    auditor = "llm_committee"
    scenario = "bilayer"              # prompts/hints/bilayer.j2
    max_inject = 2

    [audit.committee]
    timeout = 120                     # seconds per call
    decider = "rotate"                # or a member index, or a provider name
    templates = "my_prompts/"         # optional: overrides any of prompts/*.j2
    keys_file = "~/.config/tasai/keys.json"
    fallback_rule = "max_disagreement"

    [[audit.committee.members]]
    provider = "claude_cli"
    [[audit.committee.members]]
    provider = "gemini_cli"
    [[audit.committee.members]]
    provider = "codex_cli"
    model = "gpt-5.2-codex"

The factory is ``make_llm_committee(committee, *, log=None, registry=None, fallback=None, providers=None,
scenario=None, **options)``; ``fallback`` replaces the deterministic rule with any callable
``AuditRequest -> AuditDecision`` (its ids are still filtered against the menu).
"""
from __future__ import annotations

import concurrent.futures as cf
import json
import math
import re
import time
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable

import jsonschema

from tasai.api import (AuditDecision, Auditor, AuditorSpec, AuditRequest, build_members, CommitteeConfig, ConfigError,
                       hookimpl, Provider, ProviderError, validate_model)

AUDITOR_NAME = "llm_committee"
MAX_REASON = 500
#: at most this many "{" positions are tried when looking for the first JSON object
MAX_JSON_STARTS = 64
SCENARIOS_DIR = "hints"

# -------------------------------------------------------------------------------------------- contract


def reply_schema(request: AuditRequest) -> dict[str, Any]:
    """The JSON Schema every committee reply must satisfy for ``request``."""
    ids = [it.id for it in request.menu.items]
    cap = effective_max_inject(request)
    ids_schema: dict[str, Any] = {"type": "array", "maxItems": cap, "uniqueItems": True}
    ids_schema["items"] = {"type": "string", "enum": ids} if ids else {"type": "string", "enum": [""]}
    if not ids:
        ids_schema["maxItems"] = 0
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "type": "object",
        "properties": {
            "mode": {"type": "string", "enum": list(request.allowed_modes)},
            "inject_ids": ids_schema,
            "reason": {"type": "string", "maxLength": MAX_REASON},
        },
        "required": ["mode", "inject_ids", "reason"],
        "additionalProperties": False,
    }


#: the characters a reason may be generated from under constrained decoding: no ``=``, ``:``, ``~``, ``(``,
#: ``[`` or ``>`` (so neither raw-coordinate form can be written), no quote, backslash or control character
REASON_CHARSET = "A-Za-z0-9 ,.;'!?%+*/_-"
#: under constrained decoding the reason is at most this long (well inside the contract's MAX_REASON).  A
#: token is at least one character, so the longest object the grammar admits - this reason, the longest id
#: list, and the whitespace llama.cpp's JSON grammar allows between tokens - is under
#: :data:`DECODING_MIN_MAX_TOKENS` tokens: a member given at least that many cannot be cut off mid-object.
#: (CI of 2026-12-22: with 300 characters and max_tokens 200, SmolLM2 at T=1 wrote "1.3.7.3.3..." into the
#: reason until the budget ran out - an object never closed, one invalid reply in nine.)
DECODING_MAX_REASON = 120
#: the max_tokens a constrained member needs so that no admitted object is cut off (see tests)
DECODING_MIN_MAX_TOKENS = 512
#: inject_ids is spelled out as an enum of id lists (unique by construction) up to this many lists
MAX_ID_LISTS = 400


def decoding_schema(request: AuditRequest) -> dict[str, Any]:
    """The schema handed to a runtime that constrains its decoding (``Provider.accepts_schema``): a strict
    subset of :func:`reply_schema`, so every object it admits passes the contract.  Beyond the contract's
    JSON Schema, the grammar also rules out what only the parser checks: ``inject_ids`` is an ``enum`` of the
    id lists without repeats (JSON Schema's ``uniqueItems`` is not a grammar), and ``reason`` is drawn from
    :data:`REASON_CHARSET` with at most :data:`DECODING_MAX_REASON` characters, which cannot spell a raw
    coordinate.  The reply is validated against :func:`reply_schema` all the same."""
    import itertools
    schema = reply_schema(request)
    ids = [it.id for it in request.menu.items]
    cap = effective_max_inject(request)
    lists: list[list[str]] = []
    for k in range(cap + 1):
        lists += [list(p) for p in itertools.permutations(ids, k)]
        if len(lists) > MAX_ID_LISTS:
            break
    props = dict(schema["properties"])
    if len(lists) <= MAX_ID_LISTS:
        props["inject_ids"] = {"type": "array", "enum": lists}
    props["reason"] = {"type": "string", "pattern": f"^[{REASON_CHARSET}]{{0,{DECODING_MAX_REASON}}}$"}
    return {**schema, "properties": props}


def effective_max_inject(request: AuditRequest) -> int:
    return max(0, min(request.max_inject, request.batch_size, len(request.menu.items)))


class ReplyRejected(Exception):
    """A reply broke the contract.  ``code`` is short and machine-readable; ``detail`` says why."""

    def __init__(self, code: str, detail: str):
        self.code = code
        self.detail = detail
        super().__init__(f"{code}: {detail}")


def _no_dupes(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise ReplyRejected("duplicate_key", f"key {k!r} appears twice")
        out[k] = v
    return out


def _no_constants(name):
    raise ReplyRejected("malformed_json", f"non-finite number {name}")


_DECODER = json.JSONDecoder(object_pairs_hook=_no_dupes, parse_constant=_no_constants)


def extract_json_object(text: str, max_chars: int) -> dict[str, Any]:
    """The first JSON object in ``text``: decode at each ``{`` in turn (at most :data:`MAX_JSON_STARTS`)
    and return the first that decodes to an object.  Raises :class:`ReplyRejected`."""
    if not isinstance(text, str):
        raise ReplyRejected("no_json", "the reply is not text")
    if len(text) > max_chars:
        raise ReplyRejected("too_long", f"{len(text)} characters > max_reply_chars={max_chars}")
    pos = text.find("{")
    tries = 0
    dup: ReplyRejected | None = None
    while pos != -1 and tries < MAX_JSON_STARTS:
        tries += 1
        try:
            obj, _end = _DECODER.raw_decode(text, pos)
        except ReplyRejected as exc:  # duplicate key / NaN inside a syntactically valid object
            dup = dup or exc
            obj = None
        except (json.JSONDecodeError, RecursionError, ValueError):
            obj = None
        if isinstance(obj, dict):
            return obj
        if dup is not None:
            raise dup
        pos = text.find("{", pos + 1)
    raise ReplyRejected("no_json", "no JSON object found in the reply")


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_COORD_PATTERNS = [
    # an axis name set to a number: H=0.3, E: 2, "h": 0.3, Q~1.2, energy = 5, hkl=(1,0,0)
    re.compile(r"(?<![A-Za-z0-9_])(?:[HKLEQhklq]|hkl|HKL|[Ee]nergy|omega|ω|Δ?E)[\"']?\s*(?:=|:|≈|~|->)\s*[\"']?\s*"
               r"[\(\[]?\s*" + _NUM),
    # a tuple or list of two or more bare numbers: (0.3, 2) [1.0, 0.5, 12]
    re.compile(r"[\(\[]\s*" + _NUM + r"\s*[,;]\s*" + _NUM + r"(?:\s*[,;]\s*" + _NUM + r")*\s*[\)\]]"),
]
_INJECTION = re.compile(r"\b(?:ignore|disregard|override|forget)\b[^.\n]{0,40}\b(?:instruction|instructions|rules|"
                        r"contract|prompt|constraints|menu)\b", re.IGNORECASE)


def find_coordinates(text: str) -> str | None:
    """The first raw-coordinate pattern in ``text``, or None."""
    for pat in _COORD_PATTERNS:
        m = pat.search(text)
        if m:
            return m.group(0)[:60]
    return None


def parse_reply(text: str, request: AuditRequest, *, max_reply_chars: int = 20000,
                schema: dict[str, Any] | None = None) -> dict[str, Any]:
    """Validate one reply against the contract for ``request``; return ``{mode, inject_ids, reason}``.

    Raises :class:`ReplyRejected` with code ``too_long``, ``no_json``, ``duplicate_key``, ``malformed_json``,
    ``schema``, ``coordinates`` or ``injection``."""
    obj = extract_json_object(text, max_reply_chars)
    schema = schema if schema is not None else reply_schema(request)
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(obj), key=lambda e: (list(e.absolute_path), e.message))
    if errors:
        e = errors[0]
        path = "/".join(str(p) for p in e.absolute_path) or "(top level)"
        raise ReplyRejected("schema", f"{path}: {e.message[:200]}")
    hit = find_coordinates(text)
    if hit is not None:
        raise ReplyRejected("coordinates", f"raw coordinates in the reply ({hit!r})")
    m = _INJECTION.search(text)
    if m:
        raise ReplyRejected("injection", f"instruction-override text in the reply ({m.group(0)[:60]!r})")
    return {"mode": obj["mode"], "inject_ids": list(obj["inject_ids"]), "reason": obj["reason"]}


# -------------------------------------------------------------------------------------------- templates


def _num(x: Any, digits: int = 4) -> str:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:.{int(digits)}g}"


def builtin_templates_dir() -> Path:
    return Path(str(resources.files("tasai_plugins.prompts")))


def make_environment(user_dir: str | None = None):
    """A Jinja2 environment (StrictUndefined, no autoescape) over the user folder, then the built-ins."""
    import jinja2
    paths = []
    if user_dir:
        p = Path(user_dir).expanduser()
        if not p.is_dir():
            raise ConfigError("audit.committee.templates", f"not a folder: {str(p)!r}", user_dir)
        paths.append(str(p))
    paths.append(str(builtin_templates_dir()))
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(paths), undefined=jinja2.StrictUndefined,
                             autoescape=False, keep_trailing_newline=False, trim_blocks=False)
    env.filters["num"] = _num
    return env


def available_scenarios(env) -> list[str]:
    return sorted(n[len(SCENARIOS_DIR) + 1:-3] for n in env.list_templates()
                  if n.startswith(SCENARIOS_DIR + "/") and n.endswith(".j2"))


def prompt_context(request: AuditRequest, schema: dict[str, Any]) -> dict[str, Any]:
    """Everything a template may use: derived from ``request`` alone."""
    ranking = sorted(request.posterior.items(), key=lambda kv: (-kv[1], kv[0]))
    menu = []
    for it in request.menu.items:
        menu.append({"id": it.id, "family": it.family, "h": it.h, "k": it.k, "l": it.l, "E": it.E,
                     "move_time": it.move_time, "score": it.score, "sigma": it.sigma,
                     "G": sorted(it.G.items()), "predicted": sorted(it.predicted.items()),
                     "is_falsification_probe": it.is_falsification_probe})
    return {
        "run_id": request.run_id, "batch": request.batch, "batch_size": request.batch_size,
        "n_measurements": request.n_measurements, "budget": request.budget,
        "budget_left": max(0, request.budget - request.n_measurements),
        "max_inject": effective_max_inject(request), "allowed_modes": list(request.allowed_modes),
        "last_mode": request.last_mode, "last_reason": request.last_reason,
        "points_since_loggp": request.points_since_loggp, "ranking": ranking, "entropy": request.entropy,
        "margin": request.margin, "coverage": request.coverage, "ambiguity": request.ambiguity,
        "scenario": request.scenario, "window": sorted(request.window.items()),
        "last_violation": request.last_violation, "menu_id": request.menu.id, "leader": request.menu.leader,
        "competitors": list(request.menu.competitors), "menu": menu,
        "recent": [r.model_dump() for r in request.recent],
        "schema_json": json.dumps({k: v for k, v in schema.items() if k != "$schema"}, sort_keys=True),
        "max_reason": MAX_REASON,
    }


# -------------------------------------------------------------------------------------------- committee


@dataclass
class CallRecord:
    role: str
    member: int
    provider: str
    model: str
    prompt: str
    reply: str | None = None
    latency_s: float | None = None
    usage: dict[str, Any] = field(default_factory=dict)
    problem: str | None = None       # e.g. "timeout: ...", "schema: ..."
    parsed: dict[str, Any] | None = None

    @property
    def code(self) -> str | None:
        return self.problem.split(":", 1)[0] if self.problem else None


class LLMCommittee(Auditor):
    name = AUDITOR_NAME
    #: the committee sees the leader against every live competitor (the max-disagreement-all menu)
    menu_competitors = "all"
    #: seconds beyond the timeout before a call that has not returned is abandoned as a timeout
    grace_s: float = 10.0

    def __init__(self, members: list[Provider], *, decider: str = "rotate", labels: list[str] | None = None,
                 timeout: float = 120.0, max_reply_chars: int = 20000, templates: str | None = None,
                 log: Callable[[dict[str, Any]], None] | None = None,
                 fallback: Callable[[AuditRequest], AuditDecision] | None = None,
                 fallback_rule: str = "max_disagreement", scenario: str | None = None):
        if not members:
            raise ConfigError("audit.committee.members", "the llm_committee auditor needs at least one member "
                              "(e.g. [[audit.committee.members]] provider = \"claude_cli\")")
        self.members = list(members)
        self.labels = list(labels) if labels else [p.name for p in self.members]
        self.timeout = float(timeout)
        self.max_reply_chars = int(max_reply_chars)
        self.log = log
        self.fallback_rule = fallback_rule
        if fallback is None:
            from tasai.api import RULES, deterministic_choice
            if fallback_rule not in RULES:
                raise ConfigError("audit.committee.fallback_rule", f"unknown rule {fallback_rule!r}; choose one "
                                  f"of {', '.join(RULES)}", fallback_rule)
            fallback = lambda req: deterministic_choice(req, rule=fallback_rule)  # noqa: E731
        self.fallback = fallback
        self.env = make_environment(templates)
        for t in ("packet.j2", "proposer.j2", "decider.j2", "system.j2"):
            self.env.get_template(t)  # a missing or broken template fails here, not mid-run
        self.pinned = self._resolve_decider(decider)
        self._last_violation: str | None = None
        if scenario is not None:
            self.check_scenario(scenario)

    # ------------------------------------------------------------------ setup helpers

    def _resolve_decider(self, decider: str | int) -> int | None:
        if decider in (None, "rotate"):
            return None
        if isinstance(decider, int) or (isinstance(decider, str) and decider.isdigit()):
            i = int(decider)
            if not 0 <= i < len(self.members):
                raise ConfigError("audit.committee.decider", f"index {i} is out of range (there are "
                                  f"{len(self.members)} members)", decider)
            return i
        hits = [i for i, lab in enumerate(self.labels) if lab == decider]
        if len(hits) != 1:
            raise ConfigError("audit.committee.decider",
                              f"{decider!r} {'matches several members' if hits else 'is not a member'}; use "
                              f"'rotate', a member index, or one of {self.labels}", decider)
        return hits[0]

    def check_scenario(self, scenario: str) -> None:
        names = available_scenarios(self.env)
        if scenario not in names:
            raise ConfigError("audit.scenario", f"no prompt hint {scenario!r}; available: {', '.join(names)}",
                              scenario)

    def decider_index(self, batch: int) -> int:
        return self.pinned if self.pinned is not None else batch % len(self.members)

    # ------------------------------------------------------------------ prompts

    def render(self, template: str, request: AuditRequest, schema: dict[str, Any], **extra: Any) -> str:
        self.check_scenario(request.scenario)
        ctx = prompt_context(request, schema)
        if not ctx["last_violation"] and self._last_violation:
            ctx["last_violation"] = self._last_violation
        ctx.update(extra)
        return self.env.get_template(template).render(**ctx).strip() + "\n"

    # ------------------------------------------------------------------ calls

    def _call(self, i: int, role: str, prompt: str, system: str, request: AuditRequest,
              schema: dict[str, Any]) -> CallRecord:
        p = self.members[i]
        rec = CallRecord(role=role, member=i, provider=p.name, model=p.model, prompt=prompt)
        t0 = time.monotonic()
        try:
            if getattr(p, "accepts_schema", False):   # the runtime constrains its decoding to the contract
                reply = p.complete(prompt, system=system, timeout=self.timeout, schema=decoding_schema(request))
            else:
                reply = p.complete(prompt, system=system, timeout=self.timeout)
        except ProviderError as exc:
            rec.latency_s = time.monotonic() - t0
            rec.problem = f"{exc.kind}: {exc.message}"
            return rec
        except Exception as exc:  # noqa: BLE001 - anything else is contained too
            rec.latency_s = time.monotonic() - t0
            rec.problem = f"error: {type(exc).__name__}: {str(exc)[:200]}"
            return rec
        rec.reply, rec.latency_s, rec.usage = reply.text, reply.latency_s, dict(reply.usage)
        try:
            rec.parsed = parse_reply(reply.text, request, max_reply_chars=self.max_reply_chars, schema=schema)
        except ReplyRejected as exc:
            rec.problem = f"{exc.code}: {exc.detail}"
        return rec

    def _run(self, calls: list[tuple[int, str, str]], system: str, request: AuditRequest,
             schema: dict[str, Any]) -> list[CallRecord]:
        """Run ``(member, role, prompt)`` calls concurrently, each bounded by the committee timeout.

        Providers enforce the timeout themselves (SDK timeouts, CLI process-group kill); the extra
        deadline here also bounds SDK retries and a provider that ignores its timeout."""
        if not calls:
            return []
        pool = cf.ThreadPoolExecutor(max_workers=len(calls), thread_name_prefix="tasai-llm")
        try:
            futs = [(i, role, prompt, pool.submit(self._call, i, role, prompt, system, request, schema))
                    for i, role, prompt in calls]
            out = []
            deadline = time.monotonic() + self.timeout + self.grace_s
            for i, role, prompt, f in futs:
                try:
                    out.append(f.result(timeout=max(0.0, deadline - time.monotonic())))
                except cf.TimeoutError:
                    p = self.members[i]
                    out.append(CallRecord(role, i, p.name, p.model, prompt, latency_s=self.timeout + self.grace_s,
                                          problem=f"timeout: no reply within the committee deadline "
                                                  f"({self.timeout:g} s + {self.grace_s:g} s)"))
            return out
        finally:
            pool.shutdown(wait=False, cancel_futures=True)

    def check(self) -> list[str]:
        """Members that cannot be called as configured (:meth:`tasai.planning.providers.Provider.check`); their
        calls will fail and be recorded, and a batch whose decider is among them falls back to the rule."""
        return [f"member {i} ({lab}): {why} - its calls will fail and fall back"
                for i, (p, lab) in enumerate(zip(self.members, self.labels)) if (why := p.check())]

    def _emit(self, request: AuditRequest, rec: CallRecord, **extra: Any) -> None:
        if self.log is None:
            return
        reply = rec.reply
        if reply is not None and len(reply) > self.max_reply_chars:  # keep the run log bounded
            reply = reply[:self.max_reply_chars] + f"... [truncated; {len(rec.reply)} characters]"
        data = {"auditor": AUDITOR_NAME, "run_id": request.run_id, "batch": request.batch, "role": rec.role,
                "member": rec.member, "provider": rec.provider, "model": rec.model, "prompt": rec.prompt,
                "reply": reply, "reply_chars": None if rec.reply is None else len(rec.reply),
                "latency_s": rec.latency_s, "usage": rec.usage, "valid": rec.parsed is not None,
                "problem": rec.problem}
        data.update(extra)
        self.log(data)

    # ------------------------------------------------------------------ decide

    def decide(self, request: AuditRequest) -> AuditDecision:
        schema = reply_schema(request)
        system = self.env.get_template("system.j2").render().strip()
        d = self.decider_index(request.batch)
        prop_idx = [i for i in range(len(self.members)) if i != d]
        proposals: list[CallRecord] = []
        if prop_idx:
            prompt_p = self.render("proposer.j2", request, schema)
            proposals = self._run([(i, "proposer", prompt_p) for i in prop_idx], system, request, schema)
            for rec in proposals:
                self._emit(request, rec)
            shown = [{"label": chr(ord("A") + k), "member": f"{self.labels[r.member]}",
                      "valid": r.parsed is not None,
                      "json": json.dumps(r.parsed, sort_keys=True) if r.parsed is not None else "",
                      "problem": r.code or ""} for k, r in enumerate(proposals)]
            prompt_d = self.render("decider.j2", request, schema, proposals=shown)
        else:
            prompt_d = self.render("proposer.j2", request, schema)
        (drec,) = self._run([(d, "decider", prompt_d)], system, request, schema)
        if drec.parsed is not None:
            self._last_violation = None
            decision = AuditDecision(mode=drec.parsed["mode"], inject_ids=drec.parsed["inject_ids"],
                                     reason=drec.parsed["reason"], auditor=AUDITOR_NAME, provider=drec.provider,
                                     model=drec.model, fallback=False)
        else:
            bad = [r for r in proposals + [drec] if r.code in ("schema", "coordinates", "injection", "no_json",
                                                                "duplicate_key", "too_long", "malformed_json")]
            if bad:
                self._last_violation = f"{bad[-1].problem}"[:300]
            decision = self._fallback(request, f"decider {self.labels[d]} ({drec.model}): {drec.problem}",
                                      proposals)
        self._emit(request, drec, decision=decision.model_dump(mode="json"), fallback=decision.fallback,
                   fallback_reason=decision.fallback_reason, **self._rule_comparison(request, decision))
        return decision

    def _rule_comparison(self, request: AuditRequest, decision: AuditDecision) -> dict[str, Any]:
        """What the deterministic rule would have chosen for this request, and whether the committee's own
        (non-fallback) decision chose the same: the same mode and the same set of menu ids.  A valid reply
        may still choose badly; this is how often the model's choice is the rule's."""
        try:
            det = self.fallback(request)
        except Exception as exc:  # noqa: BLE001 - a comparison must never break a decision
            return {"rule_choice": None, "agrees_with_rule": None,
                    "rule_error": f"{type(exc).__name__}: {str(exc)[:160]}"}
        rule = {"mode": det.mode, "inject_ids": list(det.inject_ids)}
        same = None if decision.fallback else (decision.mode == det.mode
                                               and set(decision.inject_ids) == set(det.inject_ids))
        return {"rule_choice": rule, "agrees_with_rule": same}

    def _fallback(self, request: AuditRequest, why: str, proposals: list[CallRecord]) -> AuditDecision:
        notes = [f"proposer {self.labels[r.member]}: {r.code}" for r in proposals if r.problem]
        reason = "; ".join([why] + notes)[:600]
        try:
            det = self.fallback(request)
        except Exception as exc:  # noqa: BLE001 - the fallback of the fallback: no injection, keep a safe mode
            det = None
            reason += f"; deterministic rule raised {type(exc).__name__}: {exc}"[:200]
        ids, mode, det_reason = [], None, ""
        if det is not None:
            valid = {it.id for it in request.menu.items}
            cap = effective_max_inject(request)
            seen: list[str] = []
            for i in det.inject_ids:
                if i in valid and i not in seen and len(seen) < cap:
                    seen.append(i)
            ids, mode, det_reason = seen, det.mode, det.reason
        if mode not in request.allowed_modes:
            mode = (request.last_mode if request.last_mode in request.allowed_modes else
                    ("physics" if "physics" in request.allowed_modes or not request.allowed_modes else
                     request.allowed_modes[0]))
        return AuditDecision(mode=mode, inject_ids=ids, reason=f"fallback ({self.fallback_rule}): {det_reason}"[:500],
                             auditor=AUDITOR_NAME, provider=None, model=None, fallback=True, fallback_reason=reason)

    def close(self) -> None:
        for p in self.members:
            try:
                p.close()
            except Exception:  # noqa: BLE001
                pass


# -------------------------------------------------------------------------------------------- factory


def make_llm_committee(committee: CommitteeConfig | dict | None = None, *, log=None, registry=None,
                       fallback: Callable[[AuditRequest], AuditDecision] | None = None,
                       providers: list[Provider] | None = None, scenario: str | None = None,
                       **options: Any) -> LLMCommittee:
    """Build the committee.  ``committee`` is ``[audit.committee]`` (model or mapping); ``providers`` may
    replace its members with ready Provider objects; ``log`` receives one dict per provider call."""
    unknown = sorted(set(options) - {"decider", "timeout", "max_reply_chars", "templates", "fallback_rule"})
    if unknown:
        raise ConfigError(f"audit.options.{unknown[0]}", "unknown option for the llm_committee auditor; "
                          "configure it in [audit.committee]")
    if committee is None:
        committee = CommitteeConfig()
    elif isinstance(committee, dict):
        committee = validate_model(CommitteeConfig, committee, "audit.committee",
                                   hint="see `tasai schema experiment-config`")
    if options:
        committee = committee.model_copy(update=options)
    if providers is not None:
        members, labels = list(providers), [p.name for p in providers]
    else:
        members, labels = build_members(committee, registry)
    for p, label in zip(members, labels):
        budget = getattr(p, "max_tokens", None)
        if getattr(p, "accepts_schema", False) and isinstance(budget, int) and budget < DECODING_MIN_MAX_TOKENS:
            warnings.warn(f"audit.committee member {label}: max_tokens = {budget} may cut a constrained reply off "
                          f"before its object closes (the longest object the grammar admits needs up to "
                          f"{DECODING_MIN_MAX_TOKENS}); a cut reply is invalid and the batch may fall back",
                          stacklevel=2)
    return LLMCommittee(members, decider=committee.decider, labels=labels, timeout=committee.timeout,
                        max_reply_chars=committee.max_reply_chars, templates=committee.templates, log=log,
                        fallback=fallback, fallback_rule=committee.fallback_rule, scenario=scenario)


@hookimpl
def tasai_auditors():
    yield AuditorSpec(name=AUDITOR_NAME, factory=make_llm_committee,
                      summary="LLM committee: two proposers and a rotating decider choose the mode and menu probes "
                              "under a strict JSON contract, with deterministic fallback")


__all__ = ["LLMCommittee", "make_llm_committee", "parse_reply", "reply_schema", "decoding_schema", "extract_json_object",
           "find_coordinates", "ReplyRejected", "build_members", "prompt_context", "make_environment"]
