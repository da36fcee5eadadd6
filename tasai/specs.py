"""Typed records that plugins return from the registration hooks.

Registration hooks yield *specs*, never instances: a spec names the plugin, gives a one-line summary
and a ``factory`` that builds the object when a run asks for it.  Heavy imports (pyspinw, juliacall,
provider SDKs) belong inside the factory, so building the registry stays cheap.

``options`` is an optional pydantic model: the kernel validates the plugin's config table against it
(a bad value is reported with its dotted key), and ``tasai plugins --json`` shows its JSON Schema.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

KINDS = ("backend", "discovery", "refinement", "sequencer", "auditor", "provider", "instrument", "reader")


@dataclass(frozen=True)
class PluginSpec:
    name: str
    factory: Callable[..., Any]
    summary: str
    options: Any = None  # a pydantic BaseModel subclass, or None
    kind: ClassVar[str] = ""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or not self.name.replace("_", "").replace("-", "").isalnum():
            raise ValueError(f"plugin name must be a non-empty identifier, got {self.name!r}")
        if not callable(self.factory):
            raise ValueError(f"plugin {self.name!r}: factory must be callable")
        if not isinstance(self.summary, str) or not self.summary.strip():
            raise ValueError(f"plugin {self.name!r}: summary must be a non-empty one-line string")


@dataclass(frozen=True)
class BackendSpec(PluginSpec):
    """A forward backend.  ``factory(model: str, **options) -> tasai.physics.backend.ForwardModel``.

    ``models`` lists the model names the backend provides (empty for general backends whose model is
    described by the user, like PySpinW)."""
    models: tuple[str, ...] = ()
    kind: ClassVar[str] = "backend"


@dataclass(frozen=True)
class DiscoveryPolicySpec(PluginSpec):
    """``factory(**options) -> tasai.planning.policy.DiscoveryPolicy``."""
    kind: ClassVar[str] = "discovery"


@dataclass(frozen=True)
class RefinementPolicySpec(PluginSpec):
    """``factory(**options) -> tasai.planning.policy.RefinementPolicy``."""
    kind: ClassVar[str] = "refinement"


@dataclass(frozen=True)
class SequencerSpec(PluginSpec):
    """``factory(**options) -> tasai.planning.policy.Sequencer``."""
    kind: ClassVar[str] = "sequencer"


@dataclass(frozen=True)
class AuditorSpec(PluginSpec):
    """``factory(**options) -> tasai.planning.policy.Auditor``."""
    kind: ClassVar[str] = "auditor"


@dataclass(frozen=True)
class LLMProviderSpec(PluginSpec):
    """``factory(**options) -> tasai.planning.providers.Provider``.

    ``key_env_var`` is the environment variable holding the API key (None for keyless providers such as
    local CLIs or an on-site endpoint), ``needs_key`` the alias used in a keys file."""
    key_env_var: str | None = None
    needs_key: str | None = None
    kind: ClassVar[str] = "provider"


@dataclass(frozen=True)
class InstrumentDriverSpec(PluginSpec):
    """``factory(config: tasai.config.InstrumentConfig) -> tasai.instrument.InstrumentDriver``."""
    kind: ClassVar[str] = "instrument"


@dataclass(frozen=True)
class DataReaderSpec(PluginSpec):
    """A reader of one facility file format.  ``factory() -> tasai.data.readers.DataReader`` (``sniff(path,
    head)`` recognises the format by content, ``read(path)`` returns a ``ScanFile``).  ``extensions`` lists
    the usual file endings (shown by ``tasai plugins``; detection never relies on them alone)."""
    extensions: tuple[str, ...] = ()
    kind: ClassVar[str] = "reader"


SPEC_TYPES: dict[str, type[PluginSpec]] = {
    cls.kind: cls
    for cls in (BackendSpec, DiscoveryPolicySpec, RefinementPolicySpec, SequencerSpec, AuditorSpec,
                LLMProviderSpec, InstrumentDriverSpec, DataReaderSpec)
}
