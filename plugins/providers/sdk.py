"""LLM providers that call hosted APIs through their official SDKs.

* ``anthropic``: the Anthropic Messages API (``anthropic`` SDK);
* ``openai``: OpenAI Chat Completions or the Responses API (``openai`` SDK);
* ``gemini``: the Gemini API ``generateContent`` (``google-genai`` SDK);
* ``openai_compatible``: any endpoint speaking the OpenAI chat-completions wire format (vLLM, llama.cpp
  server, Ollama) at ``base_url``; the key is optional.  It sends the caller's JSON Schema (the committee's
  contract, menu ids as an ``enum``) so the server constrains its decoding: option ``structured`` =
  ``auto`` (default: ``response_format`` of type ``json_schema``, which llama.cpp's ``llama-server``, vLLM
  and Ollama all honour; a server that answers such a request with HTTP 400/404/422/501 is asked again
  without it, once, and from then on unconstrained - said in every reply's ``usage``), ``response_format``
  (always; a refusal is an error), ``json_schema`` (llama.cpp's own top-level request field),
  ``guided_json`` (vLLM's extra field) or ``off``.

Every provider takes ``model``, ``base_url``, ``timeout`` (seconds), ``max_retries`` (SDK retries; 0 in
tests), ``max_tokens``, ``temperature``, ``key`` (explicit key; prefer the keys file or the environment)
and ``keys_file``.  SDKs are imported inside the factories.  SDK exceptions are mapped onto
:class:`tasai.planning.providers.ProviderError` kinds; key material never enters a message.
"""
from __future__ import annotations

from abc import abstractmethod

import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from tasai.api import get_key, hookimpl, LLMProviderSpec, MissingDependencyError, Provider, ProviderError


class SDKOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    model: str | None = Field(default=None, description="model name; None = the provider's default")
    base_url: str | None = Field(default=None, description="API base URL (a proxy, an on-site server, a test)")
    timeout: float = Field(default=120.0, gt=0, le=3600, description="seconds per call")
    max_retries: int = Field(default=2, ge=0, le=10, description="SDK retries on 429/5xx/connection errors")
    max_tokens: int = Field(default=1024, ge=1, le=200_000)
    temperature: float | None = Field(default=None, ge=0, le=2)
    key: str | None = Field(default=None, description="explicit API key (prefer the keys file or the env var)",
                            repr=False)
    keys_file: str | None = Field(default=None, description="JSON {alias: key}; default $TASAI_KEYS_FILE")


class OpenAIOptions(SDKOptions):
    api: Literal["chat", "responses"] = Field(default="chat", description="Chat Completions or Responses API")


STRUCTURED = ("auto", "response_format", "json_schema", "guided_json", "off")


class OpenAICompatibleOptions(OpenAIOptions):
    structured: Literal["auto", "response_format", "json_schema", "guided_json", "off"] = Field(
        default="auto", description="how the reply's JSON Schema reaches the server: auto (response_format, "
        "dropped once if the server refuses it), response_format, json_schema (llama.cpp's field), guided_json "
        "(vLLM's field) or off")


class GeminiOptions(SDKOptions):
    api_version: str = Field(default="v1beta", description="Gemini API version segment of the URL")


DEFAULT_MODELS = {
    "anthropic": "claude-opus-4-5",
    "openai": "gpt-5.2",
    "gemini": "gemini-3-pro-preview",
}


def _status_kind(status: int | None) -> str:
    if status in (401, 403):
        return "auth"
    if status == 429:
        return "rate_limit"
    return "http"


def _safe(msg: Any, key: str | None, limit: int = 300) -> str:
    text = str(msg)
    if key:
        text = text.replace(key, "***")
    return text[:limit]


class _SDKProvider(Provider):
    """Shared plumbing: lazy key lookup, lazy client, exception mapping."""

    spec: LLMProviderSpec

    def __init__(self, spec: LLMProviderSpec, *, model: str | None, base_url: str | None, timeout: float,
                 max_retries: int, max_tokens: int, temperature: float | None, key: str | None,
                 keys_file: str | None):
        super().__init__(model or DEFAULT_MODELS.get(spec.name, ""), timeout=timeout)
        _check_installed(SDK_MODULES[spec.name])
        self.name = spec.name
        self.spec = spec
        self.base_url = base_url
        self.max_retries = int(max_retries)
        self.max_tokens = int(max_tokens)
        self.temperature = temperature
        self._explicit_key = key
        self._keys_file = keys_file
        self._client = None

    def _key(self) -> str | None:
        return get_key(self.spec, self._explicit_key, self._keys_file)

    def preflight(self) -> None:
        self._key()            # raises ProviderError(missing_key) when required and absent

    def client(self):
        if self._client is None:
            key = self._key()  # raises ProviderError(missing_key) when required and absent
            self._client = self._make_client(key)
            self._key_for_redaction = key
        return self._client

    @abstractmethod
    def _make_client(self, key: str | None):
        """Build the SDK client (each provider implements it)."""

    def _complete(self, prompt, *, system, timeout):
        client = self.client()
        try:
            return self._call(client, prompt, system, timeout)
        except ProviderError:
            raise
        except Exception as exc:  # noqa: BLE001 - mapped onto kinds below
            raise self._map(exc) from None

    @abstractmethod
    def _call(self, client, prompt, system, timeout):
        """One SDK request returning a ProviderReply (each provider implements it)."""

    def _map(self, exc: Exception) -> ProviderError:
        key = getattr(self, "_key_for_redaction", None)
        name = type(exc).__name__
        status = getattr(exc, "status_code", None)
        if status is None and isinstance(getattr(exc, "code", None), int):
            status = exc.code
        if "Timeout" in name or isinstance(exc, TimeoutError):
            return ProviderError("timeout", f"no reply within {self.timeout:g} s ({name})", provider=self.name)
        if status is not None:
            return ProviderError(_status_kind(status), f"HTTP {status}: {_safe(exc, key)}", provider=self.name,
                                 status=int(status))
        if isinstance(exc, (json.JSONDecodeError, ValueError, KeyError, TypeError, AttributeError, IndexError)):
            return ProviderError("malformed", f"unreadable reply ({name}: {_safe(exc, key, 160)})",
                                 provider=self.name)
        if "Connection" in name or "Connect" in name or isinstance(exc, OSError):
            return ProviderError("connection", f"{name}: {_safe(exc, key)}", provider=self.name)
        return ProviderError("http", f"{name}: {_safe(exc, key)}", provider=self.name)

    def close(self):
        c, self._client = self._client, None
        if c is not None and hasattr(c, "close"):
            try:
                c.close()
            except Exception:  # noqa: BLE001
                pass


SDK_MODULES = {"anthropic": "anthropic", "openai": "openai", "openai_compatible": "openai", "gemini": "google.genai"}
SDK_PACKAGES = {"anthropic": "anthropic", "openai": "openai", "google.genai": "google-genai"}


def _check_installed(module: str) -> None:
    """Fail at build time (not mid-run) when the SDK is absent; does not import it."""
    import importlib.util
    try:
        found = importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        raise MissingDependencyError(f"this provider needs the '{module}' package: pip install "
                                     f"{SDK_PACKAGES.get(module, module)}")


def _need(module: str, extra: str):
    import importlib
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDependencyError(f"the {extra} provider needs the '{module}' package: pip install "
                                     f"{extra if extra != 'gemini' else 'google-genai'} ({exc})") from None


# ---------------------------------------------------------------------------------------- anthropic


class AnthropicProvider(_SDKProvider):
    def _make_client(self, key):
        anthropic = _need("anthropic", "anthropic")
        kw: dict[str, Any] = {"api_key": key, "max_retries": self.max_retries, "timeout": self.timeout}
        if self.base_url:
            kw["base_url"] = self.base_url
        return anthropic.Anthropic(**kw)

    def _call(self, client, prompt, system, timeout):
        kw: dict[str, Any] = {"model": self.model, "max_tokens": self.max_tokens,
                              "messages": [{"role": "user", "content": prompt}], "timeout": timeout}
        if system:
            kw["system"] = system
        if self.temperature is not None:
            kw["temperature"] = self.temperature
        msg = client.messages.create(**kw)
        parts = [b.text for b in (msg.content or []) if getattr(b, "type", None) == "text"]
        if not parts:
            raise ProviderError("refused" if getattr(msg, "stop_reason", None) == "refusal" else "malformed",
                                f"no text block in the reply (stop_reason={getattr(msg, 'stop_reason', None)})",
                                provider=self.name)
        u = getattr(msg, "usage", None)
        usage = {"input_tokens": getattr(u, "input_tokens", None), "output_tokens": getattr(u, "output_tokens", None)}
        return "".join(parts), usage


# ---------------------------------------------------------------------------------------- openai


class OpenAIProvider(_SDKProvider):
    def __init__(self, spec, *, api: str = "chat", **kw):
        super().__init__(spec, **kw)
        self.api = api

    def _make_client(self, key):
        openai = _need("openai", "openai")
        kw: dict[str, Any] = {"api_key": key or "not-needed", "max_retries": self.max_retries,
                              "timeout": self.timeout}
        if self.base_url:
            kw["base_url"] = self.base_url
        return openai.OpenAI(**kw)

    def _call(self, client, prompt, system, timeout, structured: dict[str, Any] | None = None):
        if self.api == "responses":
            kw: dict[str, Any] = {"model": self.model, "input": prompt, "max_output_tokens": self.max_tokens,
                                  "timeout": timeout}
            if system:
                kw["instructions"] = system
            if self.temperature is not None:
                kw["temperature"] = self.temperature
            kw.update(structured.get("responses", {}) if structured else {})
            r = client.responses.create(**kw)
            text = getattr(r, "output_text", None)
            if not isinstance(text, str) or not text:
                raise ProviderError("malformed", f"no output text (status={getattr(r, 'status', None)})",
                                    provider=self.name)
            u = getattr(r, "usage", None)
            return text, {"input_tokens": getattr(u, "input_tokens", None),
                          "output_tokens": getattr(u, "output_tokens", None)}
        messages = ([{"role": "system", "content": system}] if system else []) + [{"role": "user", "content": prompt}]
        kw = {"model": self.model, "messages": messages, "max_tokens": self.max_tokens, "timeout": timeout}
        if self.temperature is not None:
            kw["temperature"] = self.temperature
        kw.update(structured.get("chat", {}) if structured else {})
        r = client.chat.completions.create(**kw)
        choices = getattr(r, "choices", None)
        if not choices:
            raise ProviderError("malformed", "the reply has no choices", provider=self.name)
        msg = choices[0].message
        text = getattr(msg, "content", None)
        if not isinstance(text, str) or not text:
            refusal = getattr(msg, "refusal", None)
            raise ProviderError("refused" if refusal else "malformed",
                                "the model refused" if refusal else "the first choice holds no text",
                                provider=self.name)
        u = getattr(r, "usage", None)
        return text, {"input_tokens": getattr(u, "prompt_tokens", None),
                      "output_tokens": getattr(u, "completion_tokens", None)}


SCHEMA_NAME = "tasai_reply"
#: statuses with which a server says it does not take a request field (not a transient failure)
UNSUPPORTED_STATUSES = (400, 404, 422, 501)


def wire_schema(schema: dict[str, Any]) -> dict[str, Any]:
    """The schema as sent on the wire: without ``$schema`` (servers' grammar converters reject or ignore it)."""
    return {k: v for k, v in schema.items() if k != "$schema"}


def structured_fields(how: str, schema: dict[str, Any]) -> dict[str, Any]:
    """The request fields that carry ``schema`` for mode ``how`` (see the module docstring), per API."""
    s = wire_schema(schema)
    if how in ("auto", "response_format"):
        return {"chat": {"response_format": {"type": "json_schema",
                                             "json_schema": {"name": SCHEMA_NAME, "strict": True, "schema": s}}},
                "responses": {"text": {"format": {"type": "json_schema", "name": SCHEMA_NAME, "strict": True,
                                                  "schema": s}}}}
    if how in ("json_schema", "guided_json"):
        extra = {"extra_body": {how: s}}
        return {"chat": extra, "responses": extra}
    return {}


class OpenAICompatibleProvider(OpenAIProvider):
    """OpenAI wire format at an arbitrary ``base_url`` (vLLM ``/v1``, llama.cpp, Ollama ``/v1``), sending the
    reply's JSON Schema for constrained decoding (option ``structured``)."""

    accepts_schema = True

    def __init__(self, spec, *, structured: str = "auto", **kw):
        if not kw.get("base_url"):
            from tasai.api import ConfigError
            raise ConfigError("base_url", "the openai_compatible provider needs base_url, e.g. "
                              "'http://localhost:8000/v1' (vLLM) or 'http://localhost:11434/v1' (Ollama)")
        if not kw.get("model"):
            from tasai.api import ConfigError
            raise ConfigError("model", "the openai_compatible provider needs the served model name")
        if structured not in STRUCTURED:
            from tasai.api import ConfigError
            raise ConfigError("structured", f"{structured!r}: choose one of {', '.join(STRUCTURED)}", structured)
        super().__init__(spec, **kw)
        self.structured = structured
        #: False once a server refused the schema field under structured="auto"
        self.schema_supported: bool | None = None

    def _complete(self, prompt, *, system, timeout, schema=None):
        how = self.structured if schema is not None else "off"
        if how == "auto" and self.schema_supported is False:
            how = "off"
        if how == "off":
            text, usage = super()._complete(prompt, system=system, timeout=timeout)
            return text, {**usage, "constrained": False}
        client = self.client()
        try:
            text, usage = self._call(client, prompt, system, timeout, structured_fields(how, schema))
            self.schema_supported = True
        except ProviderError:
            raise
        except Exception as exc:  # noqa: BLE001 - mapped onto kinds below
            err = self._map(exc)
            if not (how == "auto" and self.schema_supported is None and err.status in UNSUPPORTED_STATUSES):
                raise err from None
            # the server may not take response_format: ask once more without it; if that passes, stop sending it
            try:
                text, usage = super()._complete(prompt, system=system, timeout=timeout)
            except ProviderError:
                raise err from None
            self.schema_supported = False
            return text, {**usage, "constrained": False,
                          "constraint_refused": f"HTTP {err.status}: {err.message[:160]}"}
        return text, {**usage, "constrained": "response_format" if how == "auto" else how}


# ---------------------------------------------------------------------------------------- gemini


class GeminiProvider(_SDKProvider):
    def __init__(self, spec, *, api_version: str = "v1beta", **kw):
        super().__init__(spec, **kw)
        self.api_version = api_version

    def _make_client(self, key):
        _need("google.genai", "gemini")
        from google import genai
        from google.genai import types
        ho: dict[str, Any] = {"timeout": int(self.timeout * 1000), "api_version": self.api_version,
                              "retry_options": types.HttpRetryOptions(attempts=self.max_retries + 1)}
        if self.base_url:
            ho["base_url"] = self.base_url
        return genai.Client(api_key=key, http_options=types.HttpOptions(**ho))

    def _call(self, client, prompt, system, timeout):
        from google.genai import types
        cfg: dict[str, Any] = {"max_output_tokens": self.max_tokens,
                               "http_options": types.HttpOptions(
                                   timeout=int(timeout * 1000), api_version=self.api_version,
                                   retry_options=types.HttpRetryOptions(attempts=self.max_retries + 1),
                                   **({"base_url": self.base_url} if self.base_url else {}))}
        if system:
            cfg["system_instruction"] = system
        if self.temperature is not None:
            cfg["temperature"] = self.temperature
        r = client.models.generate_content(model=self.model, contents=prompt,
                                           config=types.GenerateContentConfig(**cfg))
        cands = getattr(r, "candidates", None) or []
        parts = []
        for c in cands[:1]:
            content = getattr(c, "content", None)
            for p in (getattr(content, "parts", None) or []):
                t = getattr(p, "text", None)
                if isinstance(t, str) and not getattr(p, "thought", False):
                    parts.append(t)
        if not parts:
            reason = getattr(cands[0], "finish_reason", None) if cands else None
            block = getattr(getattr(r, "prompt_feedback", None), "block_reason", None)
            raise ProviderError("refused" if (block or str(reason).endswith("SAFETY")) else "malformed",
                                f"no text in the reply (finish_reason={reason}, block_reason={block})",
                                provider=self.name)
        u = getattr(r, "usage_metadata", None)
        return "".join(parts), {"input_tokens": getattr(u, "prompt_token_count", None),
                                "output_tokens": getattr(u, "candidates_token_count", None)}


# ---------------------------------------------------------------------------------------- registration


def _factory(cls, spec_name):
    def make(**options):
        spec = SPECS[spec_name]
        return cls(spec, **options)
    make.__name__ = f"make_{spec_name}"
    return make


SPECS: dict[str, LLMProviderSpec] = {}
SPECS["anthropic"] = LLMProviderSpec(
    name="anthropic", factory=_factory(AnthropicProvider, "anthropic"), options=SDKOptions,
    summary="Anthropic Messages API via the anthropic SDK", key_env_var="ANTHROPIC_API_KEY", needs_key="anthropic")
SPECS["openai"] = LLMProviderSpec(
    name="openai", factory=_factory(OpenAIProvider, "openai"), options=OpenAIOptions,
    summary="OpenAI Chat Completions or Responses API via the openai SDK", key_env_var="OPENAI_API_KEY",
    needs_key="openai")
SPECS["gemini"] = LLMProviderSpec(
    name="gemini", factory=_factory(GeminiProvider, "gemini"), options=GeminiOptions,
    summary="Gemini API generateContent via the google-genai SDK", key_env_var="GEMINI_API_KEY", needs_key="gemini")
SPECS["openai_compatible"] = LLMProviderSpec(
    name="openai_compatible", factory=_factory(OpenAICompatibleProvider, "openai_compatible"),
    options=OpenAICompatibleOptions,
    summary="An on-site OpenAI-compatible endpoint (vLLM, llama.cpp, Ollama) at base_url; key optional",
    key_env_var="OPENAI_COMPATIBLE_API_KEY", needs_key=None)


@hookimpl
def tasai_llm_providers():
    yield from SPECS.values()
