"""Loopback HTTP servers that speak the wire formats of the LLM provider APIs.

``LLMServer`` listens on 127.0.0.1 (a free port) in a daemon thread and answers

* Anthropic ``POST /v1/messages``,
* OpenAI ``POST /v1/chat/completions`` and ``POST /v1/responses``,
* Gemini ``POST /v1beta/models/{model}:generateContent``,

with behaviours queued by the test (:class:`Reply`, :class:`Status`, :class:`Sleep`, :class:`Raw`).  Each
request is recorded (path, headers, decoded JSON body) so tests can assert what the SDK sent.  The
official SDKs talk to it unmodified: only ``base_url`` points here.
"""
from __future__ import annotations

import json
import re
import threading
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Callable


@dataclass
class Reply:
    """A normal completion whose text is ``text``."""
    text: str


@dataclass
class Status:
    """An HTTP error status with the provider's error envelope."""
    code: int
    message: str = "error"


@dataclass
class Sleep:
    """Wait ``seconds`` before answering with ``then`` (a client with a shorter timeout gives up)."""
    seconds: float
    then: Any = None


@dataclass
class Raw:
    """Send ``body`` verbatim with ``status`` and ``content_type`` (e.g. broken JSON)."""
    body: bytes
    status: int = 200
    content_type: str = "application/json"


@dataclass
class Recorded:
    method: str
    path: str
    headers: dict[str, str]
    body: Any


_GEMINI = re.compile(r"^/v1(?:beta|alpha)?/models/(?P<model>[^/:]+):generateContent$")


def _anthropic_ok(body: dict, text: str) -> dict:
    return {"id": "msg_loopback", "type": "message", "role": "assistant", "model": body.get("model", "?"),
            "content": [{"type": "text", "text": text}], "stop_reason": "end_turn", "stop_sequence": None,
            "usage": {"input_tokens": _ntok(body), "output_tokens": max(1, len(text) // 4)}}


def _openai_chat_ok(body: dict, text: str) -> dict:
    n_in, n_out = _ntok(body), max(1, len(text) // 4)
    return {"id": "chatcmpl-loopback", "object": "chat.completion", "created": 1_700_000_000,
            "model": body.get("model", "?"),
            "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop",
                         "logprobs": None}],
            "usage": {"prompt_tokens": n_in, "completion_tokens": n_out, "total_tokens": n_in + n_out}}


def _openai_responses_ok(body: dict, text: str) -> dict:
    n_in, n_out = _ntok(body), max(1, len(text) // 4)
    return {"id": "resp_loopback", "object": "response", "created_at": 1_700_000_000, "status": "completed",
            "model": body.get("model", "?"), "error": None, "incomplete_details": None,
            "instructions": body.get("instructions"), "metadata": {}, "parallel_tool_calls": True,
            "temperature": None, "tool_choice": "auto", "tools": [], "top_p": None,
            "output": [{"type": "message", "id": "msg_loopback", "status": "completed", "role": "assistant",
                        "content": [{"type": "output_text", "text": text, "annotations": []}]}],
            "usage": {"input_tokens": n_in, "output_tokens": n_out, "total_tokens": n_in + n_out,
                      "input_tokens_details": {"cached_tokens": 0},
                      "output_tokens_details": {"reasoning_tokens": 0}}}


def _gemini_ok(model: str, body: dict, text: str) -> dict:
    n_in, n_out = _ntok(body), max(1, len(text) // 4)
    return {"candidates": [{"content": {"role": "model", "parts": [{"text": text}]}, "finishReason": "STOP",
                            "index": 0}],
            "usageMetadata": {"promptTokenCount": n_in, "candidatesTokenCount": n_out,
                              "totalTokenCount": n_in + n_out},
            "modelVersion": model}


def _ntok(body: Any) -> int:
    return max(1, len(json.dumps(body)) // 4)


def _error_body(api: str, code: int, message: str) -> dict:
    if api == "anthropic":
        kind = {400: "invalid_request_error", 401: "authentication_error", 403: "permission_error",
                404: "not_found_error", 429: "rate_limit_error", 529: "overloaded_error"}.get(code, "api_error")
        return {"type": "error", "error": {"type": kind, "message": message}}
    if api == "gemini":
        status = {400: "INVALID_ARGUMENT", 401: "UNAUTHENTICATED", 403: "PERMISSION_DENIED", 404: "NOT_FOUND",
                  429: "RESOURCE_EXHAUSTED", 500: "INTERNAL", 503: "UNAVAILABLE"}.get(code, "UNKNOWN")
        return {"error": {"code": code, "message": message, "status": status}}
    kind = {401: "invalid_api_key", 429: "rate_limit_exceeded"}.get(code, "server_error")
    return {"error": {"message": message, "type": kind, "param": None, "code": kind}}


class LLMServer:
    """A threaded loopback server; use as a context manager or call :meth:`close`.

    ``enqueue(*behaviours)`` queues answers in order; when the queue is empty ``default`` answers (a
    callable ``(api, body) -> behaviour`` may be given instead of a fixed behaviour).
    """

    def __init__(self, default: Any = None):
        self.default = default if default is not None else Status(500, "no behaviour queued")
        self.requests: list[Recorded] = []
        self._queue: list[Any] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # keep test output quiet
                pass

            def do_POST(self):
                server._handle(self)

            def do_GET(self):
                server._send(self, 404, {"error": {"message": "not found"}})

        self._httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05},
                                        daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ API

    @property
    def port(self) -> int:
        return self._httpd.server_address[1]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def enqueue(self, *behaviours: Any) -> "LLMServer":
        with self._lock:
            self._queue.extend(behaviours)
        return self

    def reset(self, default: Any = None) -> "LLMServer":
        """Forget queued behaviours and recorded requests (to reuse one server across tests)."""
        with self._lock:
            self._queue.clear()
            self.requests.clear()
            self.default = default if default is not None else Status(500, "no behaviour queued")
        return self

    def close(self) -> None:
        self._stop.set()
        self._httpd.shutdown()
        self._httpd.server_close()

    def __enter__(self) -> "LLMServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _next(self, api: str, body: Any) -> Any:
        with self._lock:
            if self._queue:
                return self._queue.pop(0)
        d = self.default
        return d(api, body) if callable(d) else d

    def _handle(self, h: BaseHTTPRequestHandler) -> None:
        n = int(h.headers.get("Content-Length") or 0)
        raw = h.rfile.read(n) if n else b""
        try:
            body = json.loads(raw) if raw else None
        except json.JSONDecodeError:
            body = raw
        path = h.path.split("?", 1)[0]
        with self._lock:
            self.requests.append(Recorded("POST", path, {k.lower(): v for k, v in h.headers.items()}, body))
        m = _GEMINI.match(path)
        if path.endswith("/messages"):
            api = "anthropic"
        elif path.endswith("/chat/completions"):
            api = "openai_chat"
        elif path.endswith("/responses"):
            api = "openai_responses"
        elif m:
            api = "gemini"
        else:
            self._send(h, 404, {"error": {"message": f"no route {path}"}})
            return
        behaviour = self._next(api, body)
        while isinstance(behaviour, Sleep):
            if self._stop.wait(behaviour.seconds):
                return
            behaviour = behaviour.then if behaviour.then is not None else Reply("late")
        try:
            if isinstance(behaviour, Reply):
                if api == "anthropic":
                    out = _anthropic_ok(body or {}, behaviour.text)
                elif api == "openai_chat":
                    out = _openai_chat_ok(body or {}, behaviour.text)
                elif api == "openai_responses":
                    out = _openai_responses_ok(body or {}, behaviour.text)
                else:
                    out = _gemini_ok(m.group("model"), body or {}, behaviour.text)
                self._send(h, 200, out)
            elif isinstance(behaviour, Status):
                self._send(h, behaviour.code, _error_body("anthropic" if api == "anthropic" else
                                                          "gemini" if api == "gemini" else "openai",
                                                          behaviour.code, behaviour.message))
            elif isinstance(behaviour, Raw):
                self._send_bytes(h, behaviour.status, behaviour.body, behaviour.content_type)
            else:
                raise TypeError(f"unknown behaviour {behaviour!r}")
        except (BrokenPipeError, ConnectionResetError):
            pass  # the client gave up (timeout)

    def _send(self, h: BaseHTTPRequestHandler, code: int, payload: Any) -> None:
        self._send_bytes(h, code, json.dumps(payload).encode(), "application/json")

    @staticmethod
    def _send_bytes(h: BaseHTTPRequestHandler, code: int, data: bytes, content_type: str) -> None:
        try:
            h.send_response(code)
            h.send_header("Content-Type", content_type)
            h.send_header("Content-Length", str(len(data)))
            if code == 429:
                h.send_header("Retry-After", "0")
            h.end_headers()
            h.wfile.write(data)
            h.wfile.flush()
        except (BrokenPipeError, ConnectionResetError):
            pass


def servers(n: int, default: Any = None) -> list[LLMServer]:
    return [LLMServer(default) for _ in range(n)]


#: API keys for the one process of a distributed test that should hold them (the servers accept any key)
FAKE_KEYS = {"ANTHROPIC_API_KEY": "sk-ant-test", "OPENAI_API_KEY": "sk-oai-test", "GEMINI_API_KEY": "g-test"}


def without_keys(monkeypatch, tmp_path) -> None:
    """No provider key in this process's environment (nor in a keys file): processes it starts inherit none."""
    for k in (*FAKE_KEYS, "GOOGLE_API_KEY"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("TASAI_KEYS_FILE", str(tmp_path / "absent.json"))


def committee_members(anthropic: LLMServer, openai: LLMServer, gemini: LLMServer) -> str:
    """The members of ``audit.committee.members`` (a TOML array's contents) on these three servers."""
    return ", ".join(
        f'{{provider="{n}", model="{n}-test", options={{base_url="{s.url}{"/v1" if n == "openai" else ""}", '
        f'max_retries=0}}}}' for n, s in zip(("anthropic", "openai", "gemini"), (anthropic, openai, gemini)))


Behaviour = Reply | Status | Sleep | Raw
ScriptFn = Callable[[str, Any], Any]
