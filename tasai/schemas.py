"""JSON Schemas of the wire messages, exported from the pydantic models, and jsonschema validation.

Every message that crosses a process boundary (the zenoh bus, an auditor host, an LLM reply contract) is
checked with :func:`validate` against the exported schema on *both* sides, then parsed with pydantic.
"""
from __future__ import annotations

import functools
import json
from typing import Any

import jsonschema

from .config import config_json_schema
from .errors import UsageError, ValidationError
from .models import MESSAGE_MODELS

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


@functools.lru_cache(maxsize=None)
def _validator(name: str):
    s = schema(name)
    cls = jsonschema.validators.validator_for(s)
    cls.check_schema(s)
    return cls(s)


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
    validate(name, payload)
    try:
        return MESSAGE_MODELS[name].model_validate(payload)
    except Exception as exc:
        raise ValidationError(f"{name}: {exc}") from None


def encode(name: str, obj) -> str:
    payload = obj.model_dump(mode="json")
    validate(name, payload)
    return json.dumps(payload, sort_keys=True)
