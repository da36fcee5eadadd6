"""Exception types.  Anything derived from :class:`UsageError` makes the CLI exit with status 2
and a single line, without a traceback."""
from __future__ import annotations

import difflib
from typing import Iterable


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


def did_you_mean(word: object, choices: Iterable[str]) -> str:
    """`` Did you mean 'x'?`` for the valid name closest to ``word`` (difflib), or an empty string when none
    is close; append it to an error message about an unknown name."""
    if not isinstance(word, str):
        return ""
    pool = [c for c in choices if isinstance(c, str)]
    best = difflib.get_close_matches(word, pool, n=1, cutoff=0.6)
    if not best:
        lowered = {c.lower(): c for c in pool}
        best = [lowered[m] for m in difflib.get_close_matches(word.lower(), list(lowered), n=1, cutoff=0.6)]
    return f" Did you mean '{best[0]}'?" if best else ""
