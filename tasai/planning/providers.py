"""LLM providers: the interface the committee auditor talks to, reply and error types, and key lookup.

A provider turns one prompt into one text reply.  It never sees loop state beyond the prompt, never
retries on its own unless configured to, and reports every failure as a :class:`ProviderError` with a
machine-readable ``kind`` so the committee can fall back deterministically.

Keys are looked up like simonw/llm does: an explicit key, then the keys file (JSON ``{alias: key}``),
then the provider's environment variable.  Keys never appear in a ``repr``, a log record or an error
message.
"""
from __future__ import annotations

import json
import os
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tasai.errors import ConfigError, TasaiError

#: environment variable naming the default keys file
KEYS_FILE_ENV = "TASAI_KEYS_FILE"

ERROR_KINDS = ("timeout", "http", "auth", "rate_limit", "connection", "malformed", "missing_key",
               "unavailable", "process", "refused")
"""``timeout``: no reply within the timeout; ``http``: any other HTTP error status; ``auth``: 401/403;
``rate_limit``: 429; ``connection``: could not reach the endpoint; ``malformed``: a reply that is not
the provider's wire format or holds no text; ``missing_key``: no API key; ``unavailable``: the CLI
executable or SDK is not installed; ``process``: a CLI exited with an error; ``refused``: the model
declined (safety stop, empty candidate list)."""


class ProviderError(TasaiError):
    """A provider call failed.  ``kind`` is one of :data:`ERROR_KINDS`; ``status`` the HTTP status if any."""

    def __init__(self, kind: str, message: str, *, provider: str | None = None, status: int | None = None):
        if kind not in ERROR_KINDS:
            raise ValueError(f"ProviderError kind must be one of {ERROR_KINDS}, got {kind!r}")
        self.kind = kind
        self.message = message
        self.provider = provider
        self.status = status
        where = f"{provider}: " if provider else ""
        super().__init__(f"{where}{kind}: {message}")


@dataclass(frozen=True)
class ProviderReply:
    """One completed call.  ``usage`` holds token counts as the provider reported them (may be empty)."""
    text: str
    provider: str
    model: str
    latency_s: float
    usage: dict[str, Any] = field(default_factory=dict)


class Provider(ABC):
    """One LLM endpoint with one model.  Subclasses implement :meth:`_complete`."""

    name: str = "provider"
    #: True when :meth:`_complete` takes ``schema=`` and asks the runtime to constrain its decoding to that JSON
    #: Schema (structured outputs / grammar sampling).  Providers without it are called without the schema and
    #: leave the contract to the caller's parser, exactly as before.
    accepts_schema: bool = False

    def __init__(self, model: str, *, timeout: float = 120.0):
        if not isinstance(model, str) or not model.strip():
            raise ConfigError("model", f"a provider needs a model name (got {model!r})", model)
        if not (isinstance(timeout, (int, float)) and 0 < timeout <= 3600):
            raise ConfigError("timeout", f"must be a number of seconds in (0, 3600] (got {timeout!r})", timeout)
        self.model = model
        self.timeout = float(timeout)

    def complete(self, prompt: str, *, system: str | None = None, timeout: float | None = None,
                 schema: dict[str, Any] | None = None) -> ProviderReply:
        """Send ``prompt`` (and an optional system message); return the reply text or raise ProviderError.

        ``schema`` is the JSON Schema the reply must satisfy; a provider with :attr:`accepts_schema` passes it
        to its runtime (constrained decoding), any other ignores it.  The caller validates the reply either
        way: a constraint is a help for the model, never a substitute for the check."""
        if not isinstance(prompt, str) or not prompt:
            raise ValueError("prompt must be a non-empty string")
        t = self.timeout if timeout is None else float(timeout)
        if not t > 0:
            raise ValueError(f"timeout must be > 0 (got {timeout!r})")
        t0 = time.monotonic()
        if schema is not None and self.accepts_schema:
            text, usage = self._complete(prompt, system=system, timeout=t, schema=schema)
        else:
            text, usage = self._complete(prompt, system=system, timeout=t)
        latency = time.monotonic() - t0
        if not isinstance(text, str):
            raise ProviderError("malformed", "the reply holds no text", provider=self.name)
        return ProviderReply(text=text, provider=self.name, model=self.model, latency_s=latency,
                             usage=dict(usage or {}))

    @abstractmethod
    def _complete(self, prompt: str, *, system: str | None, timeout: float) -> tuple[str, dict[str, Any]]:
        """Return ``(text, usage)``; raise :class:`ProviderError` on any failure."""

    def preflight(self) -> None:
        """Raise :class:`ProviderError` if this provider cannot be called now (e.g. no API key, no
        executable), without calling out.  Subclasses override it; the default knows of no obstacle."""

    def check(self) -> str | None:
        """Why this provider cannot be called now (:meth:`preflight`'s error), or None.  Benchmarks use it to
        skip an LLM row with the reason instead of running every batch on the fallback."""
        try:
            self.preflight()
        except ProviderError as exc:
            return str(exc)
        return None

    def close(self) -> None:  # pragma: no cover - default no-op
        pass

    def __repr__(self) -> str:  # never shows a key
        return f"<{type(self).__name__} {self.name}:{self.model}>"


# ------------------------------------------------------------------------------------------------ keys


def default_keys_file() -> Path:
    """``$TASAI_KEYS_FILE``, else ``$XDG_CONFIG_HOME/tasai/keys.json`` (``~/.config/tasai/keys.json``)."""
    env = os.environ.get(KEYS_FILE_ENV)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "tasai" / "keys.json"


def read_keys_file(path: str | Path, *, must_exist: bool) -> dict[str, str]:
    """Read a keys file: a JSON object mapping aliases to key strings.  Values are never echoed."""
    p = Path(path).expanduser()
    if not p.is_file():
        if must_exist:
            raise ConfigError("audit.committee.keys_file", f"keys file not found: {str(p)!r}", str(p))
        return {}
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        # the decoder message quotes no key material beyond a position
        raise ConfigError("audit.committee.keys_file",
                          f"{str(p)!r} is not valid JSON (line {getattr(exc, 'lineno', '?')}); expected "
                          '{"alias": "key", ...}', str(p)) from None
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
        raise ConfigError("audit.committee.keys_file",
                          f"{str(p)!r} must hold a JSON object of string aliases to string keys", str(p))
    return data


def get_key(spec: Any, explicit: str | None = None, keys_file: str | Path | None = None, *,
            required: bool | None = None, environ: dict[str, str] | None = None) -> str | None:
    """The API key for provider ``spec`` (an :class:`tasai.specs.LLMProviderSpec` or anything with
    ``name``, ``needs_key`` and ``key_env_var``).

    Order: ``explicit``, then the keys file entry ``spec.needs_key`` (or ``spec.name``), then the
    environment variable ``spec.key_env_var``.  ``keys_file=None`` uses :func:`default_keys_file` (which
    may be absent); an explicitly named keys file must exist.  ``required`` defaults to
    ``spec.needs_key is not None``; a required key that is found nowhere raises
    ``ProviderError(kind="missing_key")`` naming the variable to set.  Optional keys return None.
    """
    name = getattr(spec, "name", str(spec))
    alias = getattr(spec, "needs_key", None)
    env_var = getattr(spec, "key_env_var", None)
    if required is None:
        required = alias is not None
    if explicit:
        return explicit
    path = Path(keys_file).expanduser() if keys_file else default_keys_file()
    keys = read_keys_file(path, must_exist=keys_file is not None)
    for a in (alias, name):
        if a and keys.get(a):
            return keys[a]
    env = os.environ if environ is None else environ
    if env_var and env.get(env_var):
        return env[env_var]
    if not required:
        return None
    how = f"set the {env_var} environment variable or add it" if env_var else "add it"
    raise ProviderError("missing_key", f"No key found for provider '{name}' - {how} to the keys file "
                        f"({str(path)!r}) under the alias '{alias or name}'", provider=name)


def build_members(committee, registry=None) -> tuple[list[Provider], list[str]]:
    """Create the member providers of ``committee`` (an ``[audit.committee]``
    :class:`tasai.config.CommitteeConfig`) through the plugin registry; their labels are the provider names.
    A bad member option is a :class:`~tasai.errors.ConfigError` naming ``audit.committee.members[i]``."""
    if registry is None:
        from tasai.plugins import default_registry
        registry = default_registry()
    members, labels = [], []
    for i, m in enumerate(committee.members):
        spec = registry.get("provider", m.provider)
        fields = set(spec.options.model_fields) if spec.options is not None else set()
        opts = dict(m.options)
        if m.model is not None:
            opts["model"] = m.model
        if "timeout" in fields:
            opts.setdefault("timeout", committee.timeout)
        if "keys_file" in fields and committee.keys_file:
            opts.setdefault("keys_file", committee.keys_file)
        try:
            members.append(registry.create("provider", m.provider, **opts))
        except ConfigError as exc:
            raise ConfigError(f"audit.committee.members[{i}]", str(exc), getattr(exc, "value", None)) from None
        labels.append(m.provider)
    return members, labels

