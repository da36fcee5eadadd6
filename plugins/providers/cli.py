"""LLM providers that run a local agent CLI as a subprocess, with the prompt on stdin.

* ``claude_cli``: Claude Code, ``claude -p [--model MODEL]``;
* ``gemini_cli``: Gemini CLI, ``gemini [-m MODEL]`` (headless because stdin is not a terminal);
* ``codex_cli``: Codex CLI, ``codex exec -m MODEL -`` (``-`` = read the prompt from stdin).

No shell is involved: the argument vector is passed to :class:`subprocess.Popen` as a list.  The child
runs in its own session; on timeout the whole process group is killed (so a CLI that forked helpers
cannot keep the pipes open) and the call fails with ``ProviderError(kind="timeout")``.  A system message,
if any, is put in front of the prompt on stdin.  The CLIs manage their own credentials, so these
providers need no key.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess

from pydantic import BaseModel, ConfigDict, Field

from tasai.api import ConfigError, hookimpl, LLMProviderSpec, Provider, ProviderError


class CLIOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    model: str | None = Field(default=None, description="model name; None = the CLI's default")
    executable: str | None = Field(default=None, description="program name or path (default: the CLI's name)")
    extra_args: list[str] = Field(default_factory=list, description="arguments added before the model flag")
    timeout: float = Field(default=120.0, gt=0, le=3600, description="seconds; the process group is killed after")
    env: dict[str, str] = Field(default_factory=dict, description="extra environment variables for the child")
    cwd: str | None = Field(default=None, description="working directory of the child")
    max_output_bytes: int = Field(default=4_000_000, ge=1000, description="larger stdout is an error")


DEFAULT_MODEL_LABEL = "cli-default"


class CLIProvider(Provider):
    """Run ``[executable, *base_args, *extra_args, *model_args(model), *tail_args]`` with the prompt on stdin."""

    program: str = ""
    base_args: tuple[str, ...] = ()
    tail_args: tuple[str, ...] = ()
    default_model: str | None = None

    def __init__(self, *, model: str | None = None, executable: str | None = None, extra_args: list[str] | None = None,
                 timeout: float = 120.0, env: dict[str, str] | None = None, cwd: str | None = None,
                 max_output_bytes: int = 4_000_000):
        model = model or self.default_model
        super().__init__(model or DEFAULT_MODEL_LABEL, timeout=timeout)
        self._model_flag = model  # None = let the CLI choose
        self.executable = executable or self.program
        self.extra_args = [str(a) for a in (extra_args or [])]
        self.env = dict(env or {})
        self.cwd = cwd
        self.max_output_bytes = int(max_output_bytes)
        if cwd is not None and not os.path.isdir(cwd):
            raise ConfigError("cwd", f"not a directory: {cwd!r}", cwd)

    def model_args(self, model: str | None) -> list[str]:  # pragma: no cover - overridden
        return []

    def argv(self) -> list[str]:
        exe = self.executable
        path = exe if os.sep in exe else shutil.which(exe, path=self.env.get("PATH", os.environ.get("PATH")))
        if not path or not os.path.isfile(path) or not os.access(path, os.X_OK):
            raise ProviderError("unavailable", f"the '{exe}' executable was not found on PATH (install it or set "
                                f"the provider option executable)", provider=self.name)
        return [path, *self.base_args, *self.extra_args, *self.model_args(self._model_flag), *self.tail_args]

    def preflight(self) -> None:
        self.argv()            # raises ProviderError(unavailable) when the executable is not found

    def _complete(self, prompt, *, system, timeout):
        argv = self.argv()
        text_in = f"{system}\n\n{prompt}" if system else prompt
        env = {**os.environ, **self.env}
        try:
            proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    env=env, cwd=self.cwd, start_new_session=True, shell=False)
        except OSError as exc:
            raise ProviderError("unavailable", f"could not start {argv[0]!r}: {exc.strerror}", provider=self.name) from None
        try:
            out, err = proc.communicate(input=text_in.encode("utf-8"), timeout=timeout)
        except subprocess.TimeoutExpired:
            self._kill(proc)
            raise ProviderError("timeout", f"{os.path.basename(argv[0])} gave no reply within {timeout:g} s; "
                                f"process group killed", provider=self.name) from None
        except BaseException:
            self._kill(proc)
            raise
        if proc.returncode != 0:
            tail = err.decode("utf-8", "replace").strip()[-300:]
            raise ProviderError("process", f"{os.path.basename(argv[0])} exited with status {proc.returncode}"
                                + (f": {tail}" if tail else ""), provider=self.name)
        if len(out) > self.max_output_bytes:
            raise ProviderError("malformed", f"output of {len(out)} bytes exceeds max_output_bytes="
                                f"{self.max_output_bytes}", provider=self.name)
        text = out.decode("utf-8", "replace").strip()
        if not text:
            raise ProviderError("malformed", "the CLI printed nothing on stdout", provider=self.name)
        return text, {"stdout_bytes": len(out), "stderr_bytes": len(err)}

    @staticmethod
    def _kill(proc: subprocess.Popen) -> None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # the child leads its own group (start_new_session)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            proc.communicate(timeout=5)
        except Exception:  # noqa: BLE001
            proc.kill()


class ClaudeCLI(CLIProvider):
    name = "claude_cli"
    program = "claude"
    base_args = ("-p",)

    def model_args(self, model):
        return ["--model", model] if model else []


class GeminiCLI(CLIProvider):
    name = "gemini_cli"
    program = "gemini"

    def model_args(self, model):
        return ["-m", model] if model else []


class CodexCLI(CLIProvider):
    name = "codex_cli"
    program = "codex"
    base_args = ("exec",)
    tail_args = ("-",)
    default_model = "gpt-5.2-codex"

    def model_args(self, model):
        return ["-m", model] if model else []


SPECS = {
    "claude_cli": LLMProviderSpec(name="claude_cli", factory=ClaudeCLI, options=CLIOptions,
                                  summary="Claude Code CLI: `claude -p [--model M]`, prompt on stdin"),
    "gemini_cli": LLMProviderSpec(name="gemini_cli", factory=GeminiCLI, options=CLIOptions,
                                  summary="Gemini CLI: `gemini [-m M]`, prompt on stdin (headless)"),
    "codex_cli": LLMProviderSpec(name="codex_cli", factory=CodexCLI, options=CLIOptions,
                                 summary="Codex CLI: `codex exec -m M -`, prompt on stdin"),
}


@hookimpl
def tasai_llm_providers():
    yield from SPECS.values()

