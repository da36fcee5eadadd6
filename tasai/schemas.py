"""JSON Schemas of the wire messages, exported from the pydantic models, and jsonschema validation.

Every message that crosses a process boundary (the zenoh bus, an auditor host, an LLM reply contract) is
checked with :func:`validate` against the exported schema on *both* sides, then parsed with pydantic.  The
validators check :func:`validation_schema` of each schema: the same constraints without annotations and
indirections, which jsonschema evaluates about a third faster.
"""
from __future__ import annotations

import functools
import json
from typing import Any

import jsonschema

from tasai.config import config_json_schema
from tasai.errors import UsageError, ValidationError
from tasai.messages import MESSAGE_MODELS

SCHEMA_NAMES = tuple(MESSAGE_MODELS) + ("experiment-config",)


@functools.lru_cache(maxsize=None)
def schema(name: str) -> dict[str, Any]:
    if name == "experiment-config":
        s = config_json_schema()
    elif name in MESSAGE_MODELS:
        s = MESSAGE_MODELS[name].model_json_schema()
    else:
        raise UsageError(f"unknown schema '{name}'. Choose one of: {', '.join(SCHEMA_NAMES)}")
    s = dict(s)
    s.setdefault("$schema", "https://json-schema.org/draft/2020-12/schema")
    s.setdefault("$id", f"https://tasai.dev/schemas/{name}.json")
    return s


# keywords whose values are schemas (or maps / lists of schemas); everything else is copied verbatim
_SUB = {"items", "additionalProperties", "not", "if", "then", "else", "contains", "propertyNames",
        "unevaluatedItems", "unevaluatedProperties"}
_SUB_LIST = {"anyOf", "oneOf", "allOf", "prefixItems"}
_SUB_MAP = {"properties", "patternProperties", "dependentSchemas", "$defs"}
_ANNOTATIONS = {"title", "description", "default", "examples"}


def validation_schema(s: dict[str, Any]) -> dict[str, Any]:
    """The same constraints in a form jsonschema checks faster (the wire validators use it; ``tasai schema``
    exports the full schema).  Annotations (title, description, default, examples) are dropped, local
    ``$ref``s to ``$defs`` are inlined (kept where a definition refers to itself), and pydantic's
    ``anyOf: [{"type": T, ...}, {"type": "null"}]`` becomes ``{"type": [T, "null"], ...}`` - the same set of
    instances, because every other keyword of that branch (minimum, maxLength, properties, ...) only
    constrains instances of type T.  ``tests/test_runlog_schemas.py`` checks both accept the same payloads."""
    defs = s.get("$defs", {})
    kept_defs: set[str] = set()

    def walk(node, stack: tuple[str, ...]):
        if not isinstance(node, dict):
            return node
        ref = node.get("$ref")
        if isinstance(ref, str) and ref.startswith("#/$defs/") and not (set(node) - {"$ref"} - _ANNOTATIONS):
            name = ref[len("#/$defs/"):]
            if name in defs and name not in stack:
                return walk(defs[name], stack + (name,))
            kept_defs.add(name)
            return {"$ref": ref}
        out: dict[str, Any] = {}
        for k, v in node.items():
            if k in _ANNOTATIONS or k == "$defs":
                continue
            if k in _SUB and isinstance(v, dict):
                out[k] = walk(v, stack)
            elif k in _SUB_LIST and isinstance(v, list):
                out[k] = [walk(x, stack) for x in v]
            elif k in _SUB_MAP and isinstance(v, dict):
                out[k] = {n: walk(x, stack) for n, x in v.items()}
            else:
                out[k] = v
        branches = out.get("anyOf")
        if set(out) == {"anyOf"} and isinstance(branches, list) and len(branches) == 2 and {"type": "null"} in branches:
            other = branches[0] if branches[1] == {"type": "null"} else branches[1]
            if isinstance(other, dict) and isinstance(other.get("type"), str) and other["type"] != "null" and not (
                    set(other) & {"anyOf", "oneOf", "allOf", "not", "enum", "const", "$ref", "if"}):
                return {**other, "type": [other["type"], "null"]}
        return out

    out = walk(s, ())
    for key in ("$schema", "$id"):
        if key in s:
            out[key] = s[key]

    def refs(node):
        if isinstance(node, dict):
            r = node.get("$ref")
            if isinstance(r, str) and r.startswith("#/$defs/"):
                yield r[len("#/$defs/"):]
            for v in node.values():
                yield from refs(v)
        elif isinstance(node, list):
            for v in node:
                yield from refs(v)
    kept_defs.update(n for n in refs(out) if n in defs)   # e.g. a ref inside a keyword not walked above
    pending = set(kept_defs)
    if pending:  # self-referencing definitions stay referenced: keep them (walked) under $defs
        out["$defs"] = {}
        while pending:
            name = pending.pop()
            out["$defs"][name] = walk(defs[name], (name,))
            kept_defs.update(n for n in refs(out["$defs"][name]) if n in defs)
            pending |= kept_defs - set(out["$defs"])
    return out


@functools.lru_cache(maxsize=None)
def _validator(name: str):
    s = schema(name)
    cls = jsonschema.validators.validator_for(s)
    cls.check_schema(s)
    fast = validation_schema(s)
    cls.check_schema(fast)
    return cls(fast)


def validate(name: str, payload: Any) -> Any:
    """Validate a decoded JSON payload against schema ``name``; raise ValidationError with the path."""
    errors = sorted(_validator(name).iter_errors(payload), key=lambda e: list(e.absolute_path))
    if errors:
        e = errors[0]
        path = ".".join(str(p) for p in e.absolute_path) or "(top level)"
        raise ValidationError(f"{name}: {path}: {e.message[:300]}")
    return payload


def decode(name: str, raw: bytes | str):
    """Decode JSON, validate against the schema, and parse into the pydantic model."""
    try:
        payload = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValidationError(f"{name}: not valid JSON: {exc}") from None
    return decode_obj(name, payload)


def decode_obj(name: str, payload: Any):
    """Validate an already-parsed JSON payload against the schema and parse it into the pydantic model."""
    validate(name, payload)
    try:
        return MESSAGE_MODELS[name].model_validate(payload)
    except Exception as exc:
        raise ValidationError(f"{name}: {exc}") from None


def encode(name: str, obj) -> str:
    payload = obj.model_dump(mode="json")
    validate(name, payload)
    return json.dumps(payload, sort_keys=True)
