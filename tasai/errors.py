"""Exception types and the CLI's exit statuses (each a single line on stderr, never a traceback):

====  ==========================================================================================
0     done (a run: finished - by its budget, its stop rule or its time limit)
1     a run-time failure tasai reports on purpose (:class:`TasaiError`, a file that cannot be written)
2     bad usage or configuration, or a run folder that cannot be trusted (:class:`UsageError`)
3     an instrument or auditor host could not be reached or stopped answering (:class:`TransportError`)
130   interrupted by Ctrl-C (SIGINT); 143 by SIGTERM - the run log is consistent: ``tasai resume DIR``
141   the reader of stdout went away (e.g. ``tasai plugins | head``)
====  ==========================================================================================

Anything else that escapes is a bug and keeps its traceback."""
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


class TransportError(TasaiError):
    """An instrument or auditor host could not be reached, or stopped answering (CLI exit status 3)."""


class Interrupted(KeyboardInterrupt):
    """A run stopped by a signal; ``str()`` is the one line to print (where it stopped, how to resume)."""

    def __init__(self, message: str, status: int = 130):
        self.status = status
        super().__init__(message)


class PluginError(UsageError):
    """Plugin lookup or registration failed (unknown name, name clash, broken built-in)."""


class MissingDependencyError(UsageError):
    """An optional dependency needed by the chosen plugin is not installed."""


class PluginContractError(TasaiError):
    """A plugin returned something its contract forbids (a backend's NaN energies, modes of the wrong shape):
    the message names the plugin, what it returned and for which input (exit status 1)."""


class PluginWarning(UserWarning):
    """A third-party plugin is skipped (it failed to load or breaks the hook contract).  The CLI prints it as
    one line, ``tasai: warning: ...``, naming the plugin, its distribution and what is wrong."""


class RequestRefused(TasaiError):
    """The instrument refused a measurement request; ``reason`` says which limit or check failed.

    ``limits`` (optional): what the refusal showed about the instrument, as the allowed range of each motor it
    names, in the instrument model's motor names (``{"a4": (-110.0, 110.0)}``).  The controller then drops every
    candidate outside them, so the planner stops proposing points the instrument refuses for the same reason."""

    def __init__(self, reason: str, request_id: str | None = None,
                 limits: dict[str, tuple[float, float]] | None = None):
        self.reason = reason
        self.request_id = request_id
        self.limits = {str(m): (float(lo), float(hi)) for m, (lo, hi) in (limits or {}).items()} or None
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
