"""``gguf``: a GGUF language model run in-process on the CPU (optional extra ``local``: ``gpt4all``).

For instrument networks without internet, and facilities that may not send data to a cloud API.  The
runtime is gpt4all's prebuilt llama.cpp; the model is loaded from a local file with
``GPT4All(model_name=FILE, model_path=DIR, allow_download=False, device="cpu")`` - nothing is ever
downloaded at run time.

Options: ``model`` (path of the ``.gguf`` file; required), ``context_length``, ``temperature``,
``max_tokens``, ``threads``, ``chat_template`` (a preset - ``chatml`` (SmolLM2, Qwen), ``llama3``,
``gemma``, ``phi3``, ``raw`` - or a user-turn template holding ``{prompt}``), ``system_template`` (holding
``{system}``; default: the preset's), ``reply_prefix`` (text the assistant turn starts with, default
``{``; it is part of the returned reply), ``stop_after_json``, ``prompt_batch`` and ``timeout``.

Two runtimes (option ``runtime``):

* ``gpt4all`` (default): in-process.  gpt4all 2.8.2 has no constrained decoding (no grammar or JSON-schema
  sampling), so this runtime does not constrain: it starts the reply with ``reply_prefix``, stops
  generating once the first JSON object is closed, and leaves the contract to the committee's parser and
  fallback.
* ``llama-server``: llama.cpp's server binary (option ``server``, else ``$TASAI_LLAMA_SERVER``, else
  ``llama-server`` on ``PATH``), started by the provider as a child process on ``127.0.0.1`` and a free
  port at the first call, stopped by :meth:`~GGUFProvider.close`.  The prompt is the same chat template
  as with gpt4all; the committee's JSON Schema goes in the request's ``json_schema`` field (option
  ``constrain``, default true), which llama.cpp turns into a grammar its sampler cannot leave - so the
  reply is the contract's object by construction and ``reply_prefix`` is not used.  With ``constrain =
  false`` the runtime is the same and the reply is free (it starts with ``reply_prefix`` as with gpt4all and,
  with ``stop_after_json``, stops at the first ``}`` - the contract's object is flat): the difference
  between the two is the constraint alone.

:attr:`GGUFProvider.stats` counts the calls and the replies that held a complete JSON object; the
committee's run log states, per call, whether the reply passed the contract and (``usage.constrained``)
whether the runtime constrained it.

A missing runtime or model file is one line from :meth:`~GGUFProvider.preflight` naming what to install
or set; generation that exceeds the timeout is stopped between tokens (``ProviderError("timeout")``).
"""
from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
import urllib.error
import urllib.request
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from tasai.api import ConfigError, hookimpl, LLMProviderSpec, Provider, ProviderError

PROVIDER_NAME = "gguf"
INSTALL_HINT = "pip install 'tasai[local]' (gpt4all 2.8.2)"
SERVER_ENV = "TASAI_LLAMA_SERVER"
SERVER_HINT = (f"set the provider option server (or ${SERVER_ENV}) to a llama.cpp llama-server binary, or put "
               "llama-server on PATH (docs/local-llm.md says how to build one)")

#: (system turn holding {system}, user turn holding {prompt} and opening the assistant turn)
CHAT_TEMPLATES: dict[str, tuple[str, str]] = {
    "chatml": ("<|im_start|>system\n{system}<|im_end|>\n",
               "<|im_start|>user\n{prompt}<|im_end|>\n<|im_start|>assistant\n"),
    "llama3": ("<|start_header_id|>system<|end_header_id|>\n\n{system}<|eot_id|>",
               "<|start_header_id|>user<|end_header_id|>\n\n{prompt}<|eot_id|>"
               "<|start_header_id|>assistant<|end_header_id|>\n\n"),
    "gemma": ("<start_of_turn>user\n{system}\n\n",
              "{prompt}<end_of_turn>\n<start_of_turn>model\n"),
    "phi3": ("<|system|>\n{system}<|end|>\n", "<|user|>\n{prompt}<|end|>\n<|assistant|>\n"),
    "raw": ("{system}\n\n", "{prompt}\n"),
}


class GGUFOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    model: str = Field(description="path of the .gguf model file (never downloaded)")
    context_length: int = Field(default=4096, ge=256, le=131072, description="context window in tokens (n_ctx)")
    temperature: float = Field(default=0.2, ge=0, le=2)
    max_tokens: int = Field(default=160, ge=1, le=8192, description="tokens generated per reply at most")
    threads: int | None = Field(default=None, ge=1, le=256, description="CPU threads; None = the runtime's choice")
    chat_template: str = Field(default="chatml", description=f"a preset ({', '.join(CHAT_TEMPLATES)}) or a user "
                               "turn holding {prompt} that opens the assistant turn")
    system_template: str | None = Field(default=None, description="system turn holding {system}; None = the "
                                        "preset's (required with a custom chat_template)")
    reply_prefix: str = Field(default="{", max_length=200, description="text the assistant turn starts with "
                              "(returned as part of the reply)")
    stop_after_json: bool = Field(default=True, description="stop generating when the first JSON object closes")
    prompt_batch: int = Field(default=128, ge=1, le=4096,
                              description="prompt tokens evaluated per step (n_batch; gpt4all's own default is 8)")
    timeout: float = Field(default=120.0, gt=0, le=3600, description="seconds per call; generation stops after")
    runtime: Literal["gpt4all", "llama-server"] = Field(
        default="gpt4all", description="gpt4all (in-process, unconstrained) or llama-server (llama.cpp's server as "
        "a loopback child process; grammar-constrained replies)")
    server: str | None = Field(default=None, description=f"llama-server binary (runtime llama-server); default "
                               f"${SERVER_ENV}, then llama-server on PATH")
    constrain: bool = Field(default=True, description="runtime llama-server: constrain decoding to the reply's JSON "
                            "Schema (false: free generation on the same runtime)")
    server_start_timeout: float = Field(default=180.0, gt=0, le=3600,
                                        description="seconds for llama-server to load the model and be healthy")


def _runtime_installed() -> bool:
    try:
        return importlib.util.find_spec("gpt4all") is not None
    except (ImportError, ValueError):
        return False


def _gpt4all_template(text: str) -> str:
    """gpt4all formats templates with ``str.format`` ({0} = the message): escape every other brace."""
    return text.replace("{", "{{").replace("}", "}}")


class JSONEnd:
    """Feed text pieces; :attr:`done` turns true when the first top-level JSON object is closed."""

    def __init__(self):
        self.depth = 0
        self.in_str = False
        self.esc = False
        self.started = False
        self.done = False

    def feed(self, piece: str) -> bool:
        for ch in piece:
            if self.done:
                break
            if self.in_str:
                if self.esc:
                    self.esc = False
                elif ch == "\\":
                    self.esc = True
                elif ch == '"':
                    self.in_str = False
            elif ch == '"' and self.started:
                self.in_str = True
            elif ch == "{":
                self.depth += 1
                self.started = True
            elif ch == "}" and self.started:
                self.depth -= 1
                if self.depth == 0:
                    self.done = True
        return self.done


class GGUFProvider(Provider):
    name = PROVIDER_NAME

    def __init__(self, *, model: str, context_length: int = 4096, temperature: float = 0.2, max_tokens: int = 160,
                 threads: int | None = None, chat_template: str = "chatml", system_template: str | None = None,
                 reply_prefix: str = "{", stop_after_json: bool = True, prompt_batch: int = 128,
                 timeout: float = 120.0, runtime: str = "gpt4all", server: str | None = None, constrain: bool = True,
                 server_start_timeout: float = 180.0):
        if runtime not in ("gpt4all", "llama-server"):
            raise ConfigError("runtime", f"{runtime!r}: choose gpt4all or llama-server", runtime)
        path = os.path.abspath(os.path.expanduser(str(model)))
        super().__init__(os.path.basename(path) or str(model), timeout=timeout)
        self.path = path
        self.context_length = int(context_length)
        self.temperature = float(temperature)
        self.max_tokens = int(max_tokens)
        self.threads = threads
        if chat_template in CHAT_TEMPLATES:
            sys_t, user_t = CHAT_TEMPLATES[chat_template]
            sys_t = system_template if system_template is not None else sys_t
        else:
            if "{prompt}" not in chat_template:
                raise ConfigError("chat_template", f"{chat_template[:60]!r} is neither a preset "
                                  f"({', '.join(CHAT_TEMPLATES)}) nor a template holding {{prompt}}", chat_template)
            if system_template is None:
                raise ConfigError("system_template", "a custom chat_template needs a system_template holding "
                                  "{system}")
            user_t, sys_t = chat_template, system_template
        if "{system}" not in sys_t:
            raise ConfigError("system_template", f"{sys_t[:60]!r} must hold {{system}}", sys_t)
        self.system_template = sys_t
        self.user_template = user_t
        self.reply_prefix = reply_prefix
        self.stop_after_json = bool(stop_after_json)
        self.prompt_batch = int(prompt_batch)
        self._gpt = None
        self._lock = threading.Lock()
        self.runtime = runtime
        self.server = server
        self.constrain = bool(constrain)
        self.server_start_timeout = float(server_start_timeout)
        #: the committee hands the schema only to a runtime that can constrain to it
        self.accepts_schema = runtime == "llama-server" and self.constrain
        self._proc: subprocess.Popen | None = None
        self._port: int | None = None
        self._server_log: str | None = None
        #: seconds llama-server took to load the model and answer /health (None before the first call)
        self.load_s: float | None = None
        #: calls, replies holding a complete JSON object, timeouts, generated tokens
        self.stats = {"calls": 0, "json_complete": 0, "timeouts": 0, "tokens": 0}

    # -------------------------------------------------------------- availability

    def server_binary(self) -> str | None:
        """The llama-server executable this provider would start (None: none found)."""
        cand = self.server or os.environ.get(SERVER_ENV)
        if cand:
            cand = os.path.abspath(os.path.expanduser(cand))
            return cand if os.path.isfile(cand) and os.access(cand, os.X_OK) else None
        return shutil.which("llama-server")

    def preflight(self) -> None:
        if self.runtime == "llama-server":
            if self.server_binary() is None:
                named = self.server or os.environ.get(SERVER_ENV)
                raise ProviderError("unavailable", (f"llama-server binary {named!r} is not an executable file; "
                                                    if named else "no llama-server found; ") + SERVER_HINT,
                                    provider=self.name)
            if not os.path.isfile(self.path):
                raise ProviderError("unavailable", f"model file not found: {self.path!r} (set the provider option "
                                    "model to the path of a .gguf file)", provider=self.name)
            return
        if not _runtime_installed():
            raise ProviderError("unavailable", f"the gguf provider needs the gpt4all runtime: {INSTALL_HINT}",
                                provider=self.name)
        if not os.path.isfile(self.path):
            raise ProviderError("unavailable", f"model file not found: {self.path!r} (set the provider option "
                                "model to the path of a .gguf file)", provider=self.name)

    def _load(self):
        if self._gpt is None:
            self.preflight()
            from gpt4all import GPT4All
            kw: dict[str, Any] = {"model_path": os.path.dirname(self.path), "allow_download": False,
                                  "device": "cpu", "n_ctx": self.context_length, "verbose": False}
            if self.threads is not None:
                kw["n_threads"] = int(self.threads)
            try:
                self._gpt = GPT4All(model_name=os.path.basename(self.path), **kw)
            except Exception as exc:  # noqa: BLE001 - the runtime raises ValueError/RuntimeError on a bad file
                raise ProviderError("unavailable", f"the runtime could not load {self.path!r}: "
                                    f"{type(exc).__name__}: {str(exc)[:200]}", provider=self.name) from None
        return self._gpt

    # -------------------------------------------------------------- calls

    def _complete(self, prompt, *, system, timeout, schema=None):
        if self.runtime == "llama-server":
            return self._complete_server(prompt, system=system, timeout=timeout, schema=schema)
        with self._lock:           # one generation at a time per loaded model
            gpt = self._load()
            deadline = time.monotonic() + timeout
            end = JSONEnd()
            end.feed(self.reply_prefix)
            state = {"tokens": 0, "timed_out": False}

            def on_token(_token_id: int, piece: str) -> bool:
                state["tokens"] += 1
                if time.monotonic() > deadline:
                    state["timed_out"] = True
                    return False
                return not (self.stop_after_json and end.feed(piece))

            sys_turn = self.system_template.replace("{system}", system or "")
            user_t = self.user_template.split("{prompt}")
            tmpl = "{0}".join(_gpt4all_template(part) for part in user_t) + _gpt4all_template(self.reply_prefix)
            try:
                with gpt.chat_session(system_prompt=sys_turn, prompt_template=tmpl):
                    text = gpt.generate(prompt, max_tokens=self.max_tokens, temp=self.temperature,
                                        n_batch=self.prompt_batch, callback=on_token)
            except ProviderError:
                raise
            except Exception as exc:  # noqa: BLE001 - e.g. a prompt longer than the context window
                raise ProviderError("malformed", f"generation failed: {type(exc).__name__}: {str(exc)[:200]}",
                                    provider=self.name) from None
            self.stats["calls"] += 1
            self.stats["tokens"] += state["tokens"]
            if state["timed_out"]:
                self.stats["timeouts"] += 1
                raise ProviderError("timeout", f"generation exceeded {timeout:g} s after {state['tokens']} tokens",
                                    provider=self.name)
            reply = self.reply_prefix + (text or "")
            if end.done:
                self.stats["json_complete"] += 1
            return reply, {"output_tokens": state["tokens"], "json_complete": end.done}

    # -------------------------------------------------------------- runtime llama-server

    def _start_server(self) -> None:
        """Start llama-server on 127.0.0.1 and a free port (its own process group); wait until healthy."""
        self.preflight()
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        threads = str(self.threads or 1)
        cmd = [self.server_binary(), "-m", self.path, "--host", "127.0.0.1", "--port", str(port), "-t", threads,
               "-tb", threads, "-c", str(self.context_length), "-b", str(max(self.prompt_batch, 32)), "-np", "1",
               "--no-webui"]
        fd, log = tempfile.mkstemp(prefix="tasai-llama-server-", suffix=".log")
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fd, stderr=subprocess.STDOUT,
                                start_new_session=True)
        os.close(fd)
        self._proc, self._port, self._server_log = proc, port, log
        while time.monotonic() - t0 < self.server_start_timeout:
            if proc.poll() is not None:
                self._proc = None
                raise ProviderError("unavailable", f"llama-server exited with {proc.returncode} while loading "
                                    f"{self.path!r}: {_tail(log)}", provider=self.name)
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
                    if r.status == 200:
                        self.load_s = time.monotonic() - t0
                        return
            except OSError:
                pass
            time.sleep(0.2)
        self._stop_server()
        raise ProviderError("unavailable", f"llama-server did not load {self.path!r} within "
                            f"{self.server_start_timeout:g} s: {_tail(log)}", provider=self.name)

    def _complete_server(self, prompt, *, system, timeout, schema):
        with self._lock:           # one generation at a time per server (it runs one slot)
            if self._proc is None or self._proc.poll() is not None:
                self._start_server()
            constrained = schema is not None and self.constrain
            prefix = "" if constrained else self.reply_prefix
            text = (self.system_template.replace("{system}", system or "")
                    + self.user_template.replace("{prompt}", prompt) + prefix)
            body: dict[str, Any] = {"prompt": text, "n_predict": self.max_tokens, "temperature": self.temperature,
                                    "cache_prompt": True, "stream": False}
            if constrained:
                body["json_schema"] = {k: v for k, v in schema.items() if k != "$schema"}
            elif self.stop_after_json:     # the contract's object is flat: its first "}" closes it
                body["stop"] = ["}"]
            req = urllib.request.Request(f"http://127.0.0.1:{self._port}/completion", data=json.dumps(body).encode(),
                                         headers={"Content-Type": "application/json"}, method="POST")
            try:
                with urllib.request.urlopen(req, timeout=timeout) as r:
                    out = json.loads(r.read().decode("utf-8"))
            except urllib.error.HTTPError as exc:
                detail = exc.read().decode("utf-8", "replace")[:300]
                raise ProviderError("http", f"llama-server HTTP {exc.code}: {detail}", provider=self.name,
                                    status=exc.code) from None
            except (TimeoutError, socket.timeout):
                self.stats["timeouts"] += 1
                raise ProviderError("timeout", f"no reply from llama-server within {timeout:g} s",
                                    provider=self.name) from None
            except (OSError, ValueError) as exc:
                raise ProviderError("connection", f"llama-server: {type(exc).__name__}: {str(exc)[:200]}",
                                    provider=self.name) from None
            content = out.get("content")
            if not isinstance(content, str):
                raise ProviderError("malformed", "llama-server's reply holds no content", provider=self.name)
            reply = prefix + content
            if not constrained and out.get("stopping_word") == "}":
                reply += "}"               # llama-server leaves the stop string out of the content
            end = JSONEnd()
            end.feed(reply)
            n = int(out.get("tokens_predicted") or 0)
            self.stats["calls"] += 1
            self.stats["tokens"] += n
            self.stats["json_complete"] += int(end.done)
            timings = out.get("timings") or {}
            return reply, {"output_tokens": n, "input_tokens": out.get("tokens_evaluated"),
                           "json_complete": end.done, "constrained": "json_schema" if constrained else False,
                           "prompt_tokens_per_s": timings.get("prompt_per_second"),
                           "tokens_per_s": timings.get("predicted_per_second")}

    def _stop_server(self) -> None:
        p, self._proc = self._proc, None
        if p is not None and p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(timeout=10)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=10)
        if self._server_log:
            try:
                os.unlink(self._server_log)
            except OSError:
                pass
            self._server_log = None

    def close(self):
        with self._lock:
            self._stop_server()
            g, self._gpt = self._gpt, None
        if g is not None:
            try:
                g.close()
            except Exception:  # noqa: BLE001
                pass


def _tail(path: str, n: int = 4) -> str:
    try:
        with open(path, errors="replace") as f:
            return " | ".join(f.read().strip().splitlines()[-n:])[-400:]
    except OSError:
        return "(no log)"


SPEC = LLMProviderSpec(name=PROVIDER_NAME, factory=GGUFProvider, options=GGUFOptions,
                       summary="a local GGUF model file on the CPU: in-process (gpt4all's llama.cpp; extra 'local') "
                               "or llama.cpp's llama-server as a loopback child (grammar-constrained); never "
                               "downloads")


@hookimpl
def tasai_llm_providers():
    yield SPEC
