"""The plugin manager and the registry built from it.

``get_plugin_manager()`` is a factory, not a module global: tests build a fresh manager each time.
It (1) adds the hook specs, (2) registers the built-in plugins under their entry-point names (a broken
built-in is fatal), (3) loads the ``tasai`` entry-point group (a broken third-party plugin is skipped
with a warning naming it), and (4) runs ``check_pending()`` so a misspelled hook fails loudly.

Environment switches:

* ``TASAI_DISABLE_PLUGIN_AUTOLOAD=1``: load no third-party entry points (built-ins always load);
* ``TASAI_DISABLE_PLUGINS=a,b``: block the named third-party plugins.
"""
from __future__ import annotations

import importlib
import inspect
import importlib.metadata as md
import os
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import pluggy

from tasai import hookspecs
from tasai.errors import PluginError, PluginWarning, did_you_mean
from tasai.specs import KINDS, SPEC_TYPES, PluginSpec

ENTRY_POINT_GROUP = "tasai"
PROJECT_DIST = "tasai"

#: entry-point name -> module of every built-in plugin (mirrors ``[project.entry-points.tasai]``).
BUILTIN_PLUGINS: dict[str, str] = {
    "analytic": "tasai_plugins.backends.analytic",
    "pyspinw": "tasai_plugins.backends.pyspinw_backend",
    "two_sublattice": "tasai_plugins.backends.two_sublattice",
    "sunny": "tasai_plugins.backends.sunny_backend",
    "simulated_tas": "tasai_plugins.instruments.simulated_tas",
    "replay": "tasai_plugins.instruments.replay",
    "nicos": "tasai_plugins.instruments.nicos",
    "bluesky": "tasai_plugins.instruments.bluesky",
    "discovery_basic": "tasai_plugins.policies.basic",
    "loggp": "tasai_plugins.policies.loggp",
    "info_rate": "tasai_plugins.policies.info_rate",
    "map_idw": "tasai_plugins.policies.mapping",
    "sequencers": "tasai_plugins.sequencers.basic",
    "mcts": "tasai_plugins.sequencers.mcts",
    "max_disagreement": "tasai_plugins.auditors.max_disagreement",
    "hybrid_router": "tasai_plugins.auditors.hybrid_router",
    "llm_committee": "tasai_plugins.auditors.llm_committee",
    "providers_sdk": "tasai_plugins.providers.sdk",
    "providers_cli": "tasai_plugins.providers.cli",
    "providers_gguf": "tasai_plugins.providers.gguf",
    "spice": "tasai_plugins.readers.spice",
    "ill": "tasai_plugins.readers.ill",
    "nicos_files": "tasai_plugins.readers.nicos",
    "ice": "tasai_plugins.readers.ice",
    "icp": "tasai_plugins.readers.icp",
}

KIND_LABEL = {
    "backend": "forward backend",
    "discovery": "discovery policy",
    "refinement": "refinement policy",
    "sequencer": "sequencer",
    "auditor": "auditor",
    "provider": "LLM provider",
    "instrument": "instrument driver",
    "reader": "data reader",
}


def _env_list(name: str) -> list[str]:
    return [x.strip() for x in os.environ.get(name, "").split(",") if x.strip()]


def get_plugin_manager(*, load_entrypoints: bool | None = None, blocked: Iterable[str] = ()) -> pluggy.PluginManager:
    """Build a plugin manager with the built-ins and (by default) the installed third-party plugins."""
    pm = pluggy.PluginManager("tasai")
    pm.add_hookspecs(hookspecs)
    pm._tasai_dists = {}  # plugin name -> (distribution, version)
    for name, modname in BUILTIN_PLUGINS.items():
        try:
            mod = importlib.import_module(modname)
        except Exception as exc:  # a broken built-in is fatal
            raise PluginError(f'Error importing built-in plugin "{name}" ({modname}): {exc}') from exc
        pm.register(mod, name=name)
        pm._tasai_dists[name] = (PROJECT_DIST, _version(PROJECT_DIST))
    if load_entrypoints is None:
        load_entrypoints = not os.environ.get("TASAI_DISABLE_PLUGIN_AUTOLOAD")
    block = set(blocked) | set(_env_list("TASAI_DISABLE_PLUGINS"))
    for name in block:
        if name in BUILTIN_PLUGINS:
            raise PluginError(f"plugin {name} cannot be disabled: it is a built-in")
        pm.set_blocked(name)
    if load_entrypoints:
        load_entry_points(pm)
    pm.check_pending()
    return pm


def load_entry_points(pm: pluggy.PluginManager, group: str = ENTRY_POINT_GROUP) -> list[str]:
    """Load third-party plugins from an entry-point group; skip (with a warning) any that fail."""
    loaded = []
    seen_dists: dict[str, str] = {}
    for ep in md.entry_points(group=group):
        dist = ep.dist.name if getattr(ep, "dist", None) is not None else "?"
        if ep.name in BUILTIN_PLUGINS and _canon(dist) == PROJECT_DIST:
            continue  # our own declaration of a built-in, already registered
        if pm.is_blocked(ep.name) or pm.has_plugin(ep.name):
            if pm.has_plugin(ep.name) and ep.name in BUILTIN_PLUGINS:
                warnings.warn(f'plugin "{ep.name}" from distribution {dist} is skipped: the name belongs to a '
                              f"built-in plugin", PluginWarning, stacklevel=2)
            continue
        try:
            plugin = ep.load()
        except Exception as exc:
            warnings.warn(f'plugin "{ep.name}" from distribution {dist} is skipped: importing {ep.value} failed: '
                          f"{type(exc).__name__}: {exc}", PluginWarning, stacklevel=2)
            continue
        bad = unknown_hooks(plugin)
        if bad:
            name = bad[0]
            warnings.warn(f'plugin "{ep.name}" from distribution {dist} is skipped: {ep.value} implements '
                          f"{name!r}, which is not a tasai hook.{did_you_mean(name, hookspecs.HOOK_KINDS)}"
                          + (f" (and {len(bad) - 1} more unknown hooks)" if len(bad) > 1 else ""),
                          PluginWarning, stacklevel=2)
            continue
        try:
            pm.register(plugin, name=ep.name)
            pm.check_pending()
        except Exception as exc:
            try:
                if pm.has_plugin(ep.name):
                    pm.unregister(name=ep.name)
            except Exception:
                pass
            warnings.warn(f'plugin "{ep.name}" from distribution {dist} is skipped: registering {ep.value} '
                          f"failed: {exc}", PluginWarning, stacklevel=2)
            continue
        version = ep.dist.version if getattr(ep, "dist", None) is not None else "?"
        pm._tasai_dists[ep.name] = (dist, version)
        seen_dists[ep.name] = dist
        loaded.append(ep.name)
    return loaded


def unknown_hooks(plugin: Any) -> list[str]:
    """Names of the functions of ``plugin`` marked ``@hookimpl`` that are not tasai hooks (a misspelled
    ``tasai_forward_backend``, say): pluggy would only say "unknown hook" with the module's repr."""
    out = []
    for attr in dir(plugin):
        fn = getattr(plugin, attr, None)
        if callable(fn) and hasattr(fn, f"{hookspecs.hookimpl.project_name}_impl") and attr not in hookspecs.HOOK_KINDS:
            out.append(attr)
    return out


def _canon(name: str) -> str:
    return name.lower().replace("_", "-")


def _version(dist: str) -> str:
    try:
        return md.version(dist)
    except md.PackageNotFoundError:
        from tasai import __version__
        return __version__


@dataclass(frozen=True)
class Entry:
    """One registered plugin object of one kind, with where it came from."""
    spec: PluginSpec
    plugin: str          # the pluggy plugin name (entry-point name)
    distribution: str
    version: str

    @property
    def kind(self) -> str:
        return self.spec.kind

    @property
    def name(self) -> str:
        return self.spec.name


class Registry:
    """All plugin specs by kind and name, with conflict checks and helpful lookup errors."""

    def __init__(self, pm: pluggy.PluginManager | None = None):
        self.pm = pm if pm is not None else get_plugin_manager()
        self._entries: dict[str, dict[str, Entry]] = {k: {} for k in KINDS}
        dists = getattr(self.pm, "_tasai_dists", {})
        for hookname, kind in hookspecs.HOOK_KINDS.items():
            caller = getattr(self.pm.hook, hookname)
            for impl in caller.get_hookimpls():
                pname = self.pm.get_name(impl.plugin) or repr(impl.plugin)
                dist, version = dists.get(pname, ("?", "?"))
                try:
                    result = impl.function()
                    specs = list(result) if result is not None else []
                except Exception as exc:
                    raise PluginError(f'Plugin "{pname}" failed in hook {hookname}: {exc}') from exc
                for spec in specs:
                    expected = SPEC_TYPES[kind]
                    if not isinstance(spec, expected):
                        raise PluginError(f'Plugin "{pname}" returned {type(spec).__name__} from {hookname}; '
                                          f"expected {expected.__name__}")
                    have = self._entries[kind].get(spec.name)
                    if have is not None:
                        raise PluginError(
                            f"Conflicting {KIND_LABEL[kind]} plugins named '{spec.name}': "
                            f"{have.plugin} ({have.distribution}) and {pname} ({dist}). Multiple plugins register "
                            f"this name via the '{hookname}' hook; uninstall one or block it with "
                            f"TASAI_DISABLE_PLUGINS.")
                    self._entries[kind][spec.name] = Entry(spec, pname, dist, version)

    def kinds(self) -> tuple[str, ...]:
        return KINDS

    def entries(self, kind: str | None = None) -> list[Entry]:
        if kind is not None and kind not in self._entries:
            raise PluginError(f"unknown plugin kind '{kind}'.{did_you_mean(kind, KINDS)} Choose one of: "
                              f"{', '.join(KINDS)}")
        kinds = [kind] if kind else list(KINDS)
        return [e for k in kinds for e in sorted(self._entries[k].values(), key=lambda e: e.name)]

    def names(self, kind: str) -> list[str]:
        return sorted(self._entries[kind])

    def get(self, kind: str, name: str) -> PluginSpec:
        if kind not in self._entries:
            raise PluginError(f"unknown plugin kind '{kind}'.{did_you_mean(kind, KINDS)} Choose one of: "
                              f"{', '.join(KINDS)}")
        try:
            return self._entries[kind][name].spec
        except KeyError:
            avail = ", ".join(self.names(kind)) or "(none installed)"
            raise PluginError(f"Unknown {KIND_LABEL[kind]} '{name}'.{did_you_mean(name, self.names(kind))} "
                              f"Choose one of: {avail}") from None

    def entry(self, kind: str, name: str) -> Entry:
        self.get(kind, name)
        return self._entries[kind][name]

    def create(self, kind: str, name: str, *args: Any, **options: Any) -> Any:
        """Validate ``options`` against the spec's options model (if any) and call the factory."""
        spec = self.get(kind, name)
        if spec.options is not None:
            from tasai.config import validate_options
            options = validate_options(spec.options, options, where=f"{kind}:{name}")
        obj = spec.factory(*args, **options)
        if kind == "backend":
            try:        # the kernel's contract checks name the backend a bad result came from
                obj.tasai_backend = name
            except Exception:
                pass
        return obj

    def as_json(self, kind: str | None = None) -> list[dict]:
        out = []
        for e in self.entries(kind):
            row = {"name": e.name, "kind": e.kind, "plugin": e.plugin, "distribution": e.distribution,
                   "version": e.version, "summary": e.spec.summary}
            if e.kind == "backend":
                row["models"] = list(getattr(e.spec, "models", ()))
            if e.kind == "reader":
                row["extensions"] = list(getattr(e.spec, "extensions", ()))
            if e.kind == "provider":
                row["key_env_var"] = getattr(e.spec, "key_env_var", None)
            opts = options_summary(getattr(e.spec, "options", None))
            if opts is not None:
                row["options"] = opts
            out.append(row)
        return out


def options_summary(model) -> dict[str, dict[str, Any]] | None:
    """{option: {"default", "description"}} of a plugin's pydantic options model (None without one); a
    required option has default None and ``"required": True``."""
    fields = getattr(model, "model_fields", None)
    if not fields:
        return None if fields is None else {}
    from pydantic_core import to_jsonable_python

    def default(f):
        if f.is_required():
            return None
        try:
            return to_jsonable_python(f.get_default(call_default_factory=True))
        except Exception:
            return None
    return {n: {"default": default(f), "description": f.description or "",
                **({"required": True} if f.is_required() else {})} for n, f in fields.items()}


def call_factory(factory: Callable, *args, **maybe) -> Any:
    """Call a plugin factory passing only the keyword arguments it accepts."""
    try:
        sig = inspect.signature(factory)
        params = sig.parameters
        if any(p.kind == p.VAR_KEYWORD for p in params.values()):
            kw = maybe
        else:
            kw = {k: v for k, v in maybe.items() if k in params}
    except (TypeError, ValueError):
        kw = {}
    return factory(*args, **kw)


_DEFAULT: Registry | None = None


def default_registry() -> Registry:
    """A process-wide registry (built on first use).  Tests should build their own ``Registry``."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Registry(get_plugin_manager())
    return _DEFAULT


def reset_default_registry() -> None:
    global _DEFAULT
    _DEFAULT = None
