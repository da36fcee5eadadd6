"""Exception types.  Anything derived from :class:`UsageError` makes the CLI exit with status 2
and a single line, without a traceback."""
from __future__ import annotations


class TasaiError(Exception):
    """Base class of every error tasai raises on purpose."""


class UsageError(TasaiError):
    """Bad input from the user: a malformed config, an unknown plugin name, an out-of-range value."""


class ConfigError(UsageError):
    """A configuration value is invalid.  The message names the dotted key, the value and what is allowed."""

    def __init__(self, key: str, message: str, value: object = None):
        self.key = key
        self.value = value
        super().__init__(f"{key}: {message}")


class PluginError(UsageError):
    """Plugin lookup or registration failed (unknown name, name clash, broken built-in)."""


class MissingDependencyError(UsageError):
    """An optional dependency needed by the chosen plugin is not installed."""


class RequestRefused(TasaiError):
    """The instrument refused a measurement request; ``reason`` says which limit or check failed."""

    def __init__(self, reason: str, request_id: str | None = None):
        self.reason = reason
        self.request_id = request_id
        super().__init__(reason)


class ValidationError(TasaiError):
    """A message crossing a process boundary did not match its JSON Schema."""
