"""A loopback OpenAI-compatible chat-completions server for tests and benchmarks.

Real HTTP on ``127.0.0.1`` (a free port), scripted answers, latency, status codes
(e.g. 429 with ``Retry-After``, 500), usage fields; every request is recorded. Each
response is written in ONE ``sendall`` with ``TCP_NODELAY`` so calls do not pay the
~40 ms delayed-ACK stall.

API (import with ``from openai_server import OpenAIServer, Reply, openai_server``;
``tests/`` is on ``sys.path`` under pytest's default import mode)::

    with OpenAIServer() as server:                 # or the ``openai_server`` fixture
        server.script(Reply('{"Image number": 2}'),          # answers in order
                      Reply(status=429, retry_after=1),
                      Reply("...", delay=0.5, usage=(120, 30)))
        agent = LiteLLMAgent("openai/test", api_base=server.url)
        ...
        server.requests[0].texts()     # text parts of every message
        server.requests[0].images()    # data URLs, in order
        server.requests[0].time        # time.monotonic() when it arrived

``server.get_reply = Reply(drip=...)`` (or ``endless=True``) sends the GET model list slowly.
When the script runs out, ``server.default`` (a :class:`Reply`, default: a 500 saying
"no scripted answer left") answers. ``server.reset()`` clears script and requests.
``server.responder`` (a function of the :class:`RecordedRequest` returning a :class:`Reply`, a
string, or None for the script) answers by content instead, e.g. by a word of the system prompt,
so concurrent calls get the same answers whatever their order.
"""

from __future__ import annotations

import json
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Callable, Iterator

try:  # the fixture needs pytest; benchmarks use the server without it
    import pytest
except ModuleNotFoundError:  # pragma: no cover
    pytest = None

SCRIPTED_ANSWER = json.dumps(
    {
        "Image number": 1,
        "Reasoning": "scripted",
        "Faithfulness": "No",
        "Translation": [0.1, 0, 0],
        "Dominant rotation axis": "z",
        "Angle": 5,
    }
)
"""An answer the evaluator and the proposer both read: a "No" verdict (view 1) and a small move about z."""
HOLD_LIMIT = 120.0
"""Seconds a held answer (:attr:`Reply.hold`) waits at most: a test that forgets to let it go still ends."""

_REASONS = {
    200: "OK",
    400: "Bad Request",
    401: "Unauthorized",
    404: "Not Found",
    413: "Payload Too Large",
    429: "Too Many Requests",
    500: "Internal Server Error",
    502: "Bad Gateway",
    503: "Service Unavailable",
}


@dataclass
class Reply:
    """One scripted response.

    content : the assistant message text (status 200).
    status : HTTP status; non-200 sends an OpenAI-style error body.
    retry_after : seconds for a ``Retry-After`` header (None: no header).
    delay : seconds to wait before answering (a client timeout shorter than this fires).
    usage : (prompt_tokens, completion_tokens) or None for no ``usage`` field.
    body : raw bytes to send instead of the generated JSON body (e.g. broken JSON).
    reset : send the headers and half of the body, then reset the connection (a server that
        dies mid-answer; the client sees its connection closed before the promised length).
    finish : why the answer ended, in neutral words each protocol spells its own way: "stop",
        "length" (the output token limit) or "safety" (a content filter).
    drip : seconds between bytes: the (valid) body is sent one byte at a time, each read by the
        client answered well within any read timeout (None: in one write).
    endless : send the headers of a chunked body, then a chunk of one space every 0.2 s until the
        client goes away: a body that never ends.
    reasoning : the model's thinking text, sent apart from the answer in the provider's own field.
    hold : an event the answer waits for (at most :data:`HOLD_LIMIT` seconds, or until the server closes)
        before its ``delay``: a test holds calls until it has done something (None: no wait).

    Streaming: a request that asks for a stream (``"stream": true``; Gemini's ``streamGenerateContent``)
    gets the answer in the provider's streaming wire format (:meth:`OpenAIServer.stream_events`),
    written as one chunk of a chunked body per event:

    pieces : the answer (and the reasoning) is cut into this many pieces, one event each.
    piece_delay : seconds between events (the first is sent at once).
    stream_break : None (the whole stream), ``"cut"`` (the connection closes after half of the events,
        no end marker: a server that died), ``"error"`` (the provider's error event after half of them)
        or ``"endless"`` (after half, keep-alives every 0.2 s until the client goes away). ``reset``
        cuts a stream too.
    """

    content: str = ""
    status: int = 200
    retry_after: float | None = None
    delay: float = 0.0
    usage: tuple[int, int] | None = (100, 20)
    body: bytes | None = None
    headers: dict[str, str] = field(default_factory=dict)
    reset: bool = False
    finish: str = "stop"
    drip: float | None = None
    endless: bool = False
    reasoning: str = ""
    pieces: int = 4
    piece_delay: float = 0.0
    stream_break: str | None = None
    hold: threading.Event | None = None


@dataclass
class RecordedRequest:
    """One request the server received (``json`` is the parsed body, or None; header names lower-case)."""

    method: str
    path: str
    headers: dict[str, str]
    body: bytes
    json: Any
    time: float

    @property
    def messages(self) -> list[dict]:
        return list((self.json or {}).get("messages", []))

    def texts(self) -> list[str]:
        """Every text in the conversation, in order (plain string contents and text parts)."""
        out = []
        for msg in self.messages:
            content = msg.get("content")
            if isinstance(content, str):
                out.append(content)
            elif isinstance(content, list):
                out += [p.get("text", "") for p in content if p.get("type") == "text"]
        return out

    def images(self) -> list[str]:
        """Every image URL in the conversation, in order (data URLs for vlmpose)."""
        out = []
        for msg in self.messages:
            content = msg.get("content")
            if isinstance(content, list):
                for p in content:
                    if p.get("type") == "image_url":
                        url = p["image_url"]
                        out.append(url["url"] if isinstance(url, dict) else url)
        return out


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server: "_HTTPServer"

    def setup(self) -> None:
        super().setup()
        self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - keep test output quiet
        pass

    def _read_body(self) -> bytes:
        length = int(self.headers.get("Content-Length") or 0)
        return self.rfile.read(length) if length else b""

    def do_GET(self) -> None:  # noqa: N802
        owner = self.server.owner
        request = owner._record(self, b"")
        status, payload = owner.answer_get(request)
        slow = owner.get_reply
        if slow is not None and (slow.drip is not None or slow.endless):
            self._trickle(status, payload, dict(slow.headers), slow)
            return
        self._send(status, payload)

    def do_POST(self) -> None:  # noqa: N802
        owner = self.server.owner
        body = self._read_body()
        request = owner._record(self, body)
        side = owner.side_answer(request)
        if side is not None:  # a lookup beside the chat route (e.g. Ollama's /api/show): no scripted reply used
            self._send(*side)
            return
        problems = owner.problems(request)
        if problems:  # a request the real provider would refuse: its own 400 body, and noted for the test
            with owner._lock:
                owner.violations += problems
            self._send(*owner.rejection(request, problems))
            return
        reply = owner._next_reply(request)
        if reply.hold is not None and not owner._held(reply.hold):
            return
        if reply.delay and owner._closing.wait(reply.delay):
            return
        status, payload, headers = owner.answer(reply, request)
        if reply.retry_after is not None:
            headers["Retry-After"] = f"{reply.retry_after:g}"
        if reply.drip is not None or reply.endless:
            self._trickle(status, payload, headers, reply)
            return
        if status == 200 and reply.body is None and owner.wants_stream(request):
            self._stream(owner.stream_events(reply, request), reply, request)
            return
        self._send(status, payload, headers, reset=reply.reset)

    def _stream(self, events: list[bytes], reply: Reply, request: RecordedRequest) -> None:
        """A streamed answer: one chunk per event, :attr:`Reply.piece_delay` apart, broken as
        :attr:`Reply.stream_break` says; how it ended goes to ``owner.stream_ends``."""
        owner = self.server.owner
        broken = "cut" if reply.reset and not reply.stream_break else reply.stream_break
        half = max(1, len(events) // 2)
        head = [
            "HTTP/1.1 200 OK",
            f"Content-Type: {owner.stream_content_type}",
            "Transfer-Encoding: chunked",
            "Cache-Control: no-cache",
        ] + [f"{k}: {v}" for k, v in reply.headers.items()]
        self.close_connection = True
        outcome = "complete"
        try:
            self.wfile.write(("\r\n".join(head) + "\r\n\r\n").encode("latin-1"))
            for i, event in enumerate(events):
                if broken and i == half:
                    outcome = self._break_stream(broken, request)
                    return
                if i and reply.piece_delay and self._client_gone_within(reply.piece_delay):
                    outcome = "client closed"
                    return
                self._chunk(event)
                owner.note_sent(request, i)
            self.wfile.write(b"0\r\n\r\n")
            self.wfile.flush()
        except OSError:
            outcome = "client closed"
        finally:
            owner.stream_ends.append((outcome, time.monotonic()))

    def _chunk(self, data: bytes) -> None:
        self.wfile.write(f"{len(data):x}\r\n".encode() + data + b"\r\n")
        self.wfile.flush()

    def _break_stream(self, how: str, request: RecordedRequest) -> str:
        owner = self.server.owner
        if how == "cut":  # no end marker, no last chunk: the connection just closes
            self.wfile.flush()
            return "cut"
        if how == "error":
            self._chunk(owner.stream_error(request))
            self.wfile.write(b"0\r\n\r\n")
            self.wfile.flush()
            return "error sent"
        while not self._client_gone_within(0.2):  # endless
            keep = owner.keepalive()
            if keep:
                self._chunk(keep)
        return "client closed"

    def _client_gone_within(self, seconds: float) -> bool:
        """Wait ``seconds`` (or until the server closes); True as soon as the client closed its end."""
        import select

        end = time.monotonic() + seconds
        closing = self.server.owner._closing
        while True:
            left = end - time.monotonic()
            if closing.is_set():
                return True
            if left <= 0:
                return False
            readable, _, _ = select.select([self.connection], [], [], min(left, 0.02))
            if readable:
                try:
                    if self.connection.recv(1, socket.MSG_PEEK) == b"":
                        return True
                except OSError:
                    return True
                time.sleep(min(left, 0.02))

    def _trickle(self, status: int, payload: bytes, headers: dict[str, str], reply: Reply) -> None:
        """A slow body (:attr:`Reply.drip`) or one that never ends (:attr:`Reply.endless`)."""
        closing = self.server.owner._closing
        length = "Transfer-Encoding: chunked" if reply.endless else f"Content-Length: {len(payload)}"
        lines = [f"HTTP/1.1 {status} {_REASONS.get(status, 'Status')}", "Content-Type: application/json", length]
        lines += [f"{k}: {v}" for k, v in headers.items()]
        self.close_connection = True
        try:
            self.wfile.write(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))
            self.wfile.flush()
            if reply.endless:
                while not closing.wait(0.2):
                    self.wfile.write(b"1\r\n \r\n")
                    self.wfile.flush()
                return
            for i in range(len(payload)):
                if closing.wait(reply.drip):
                    return
                self.wfile.write(payload[i : i + 1])
                self.wfile.flush()
        except OSError:  # the client gave up and closed the connection
            pass

    def _send(self, status: int, payload: bytes, headers: dict[str, str] | None = None, *, reset: bool = False) -> None:
        lines = [
            f"HTTP/1.1 {status} {_REASONS.get(status, 'Status')}",
            "Content-Type: application/json",
            f"Content-Length: {len(payload)}",
        ]
        lines += [f"{k}: {v}" for k, v in (headers or {}).items()]
        head = ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1")
        data = head + (payload[: len(payload) // 2] if reset else payload)
        try:
            self.wfile.write(data)  # one write: headers and body together
            self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True
        if reset:  # SO_LINGER 0: close() sends RST, as a crashed server or a dropped link does
            time.sleep(0.05)
            self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.close_connection = True


def _completion(reply: Reply, request: RecordedRequest, owner: "OpenAIServer") -> dict:
    with owner._lock:
        owner._counter += 1
        n = owner._counter
    out: dict[str, Any] = {
        "id": f"chatcmpl-test-{n}",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": (request.json or {}).get("model", "test"),
        "choices": [
            {
                "index": 0,
                "finish_reason": {"safety": "content_filter"}.get(reply.finish, reply.finish),
                "message": {"role": "assistant", "content": reply.content},
            }
        ],
    }
    if reply.reasoning and owner.REASONING_FIELD:
        out["choices"][0]["message"][owner.REASONING_FIELD] = reply.reasoning
    if reply.usage is not None:
        p, c = reply.usage
        out["usage"] = {"prompt_tokens": p, "completion_tokens": c, "total_tokens": p + c}
    return out


def sse(obj: Any, event: str | None = None) -> bytes:
    """One server-sent event holding ``obj`` as JSON (with an ``event:`` line when given)."""
    head = f"event: {event}\n" if event else ""
    return (head + "data: " + json.dumps(obj) + "\n\n").encode()


def split(text: str, pieces: int) -> list[str]:
    """``text`` cut into at most ``pieces`` consecutive non-empty pieces (none for an empty text)."""
    n = max(1, pieces)
    cuts = [len(text) * i // n for i in range(n + 1)]
    return [text[a:b] for a, b in zip(cuts, cuts[1:]) if b > a]


class _HTTPServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 128  # many concurrent clients (the bench runner) without SYN drops
    owner: "OpenAIServer"


class OpenAIServer:
    """Loopback OpenAI-compatible server; use as a context manager (or ``start``/``close``).

    url : base URL to give as ``api_base`` (``http://127.0.0.1:<port>/v1``).
    requests : every :class:`RecordedRequest` received, in arrival order.
    default : the :class:`Reply` used when the script is empty.
    """

    REASONING_FIELD: str | None = "reasoning_content"
    """The message / delta field that carries :attr:`Reply.reasoning` (vLLM's and DeepSeek's spelling)."""
    stream_content_type = "text/event-stream"

    def _held(self, hold: threading.Event) -> bool:
        """Wait until ``hold`` is set: True when it was, False when the server closed or the wait ran out."""
        deadline = time.monotonic() + HOLD_LIMIT
        while not hold.wait(0.05):
            if self._closing.is_set() or time.monotonic() > deadline:
                return False
        return True

    def __init__(self, *replies: Reply, default: Reply | None = None) -> None:
        self.requests: list[RecordedRequest] = []
        self.stream_ends: list[tuple[str, float]] = []  # (how a stream ended, time.monotonic()) per stream
        self.first_sent: dict[int, float] = {}  # id(request) -> time.monotonic() its first event went out
        self.violations: list[str] = []  # what ``problems`` found in the requests received
        self.default = default or Reply("no scripted answer left", status=500)
        self.responder: Callable[[RecordedRequest], Reply | str | None] | None = None
        self.get_reply: Reply | None = None  # its drip / endless apply to GET answers (the model list) too
        self._script: deque[Reply] = deque(replies)
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._counter = 0
        self._httpd: _HTTPServer | None = None
        self._thread: threading.Thread | None = None

    # -- lifecycle ---------------------------------------------------------------
    def start(self) -> "OpenAIServer":
        self._closing.clear()
        self._httpd = _HTTPServer(("127.0.0.1", 0), _Handler)
        self._httpd.owner = self
        self._thread = threading.Thread(
            target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05}, name="openai-test-server", daemon=True
        )
        self._thread.start()
        return self

    def close(self) -> None:
        self._closing.set()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None

    def __enter__(self) -> "OpenAIServer":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def port(self) -> int:
        if self._httpd is None:
            raise RuntimeError("the server is not running")
        return self._httpd.server_address[1]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    # -- the protocol (provider servers in provider_servers.py override these) -----
    def answer(self, reply: Reply, request: RecordedRequest) -> tuple[int, bytes, dict[str, str]]:
        """(status, body, headers) for a scripted ``reply`` to ``request``."""
        if reply.body is not None:
            payload = reply.body
        elif reply.status == 200:
            payload = json.dumps(_completion(reply, request, self)).encode()
        else:
            payload = json.dumps(
                {
                    "error": {
                        "message": reply.content or f"scripted HTTP {reply.status}",
                        "type": "server_error",
                        "code": reply.status,
                    }
                }
            ).encode()
        return reply.status, payload, dict(reply.headers)

    # -- streaming (the OpenAI chat-completion chunk format; provider servers override these) --
    def wants_stream(self, request: RecordedRequest) -> bool:
        """Whether ``request`` asked for a streamed answer."""
        return isinstance(request.json, dict) and request.json.get("stream") is True

    def stream_events(self, reply: Reply, request: RecordedRequest) -> list[bytes]:
        """The answer as this provider streams it: one item per event, in order."""
        body = request.json or {}
        with self._lock:
            self._counter += 1
            n = self._counter
        base = {
            "id": f"chatcmpl-test-{n}",
            "object": "chat.completion.chunk",
            "created": int(time.time()),
            "model": body.get("model", "test"),
        }

        def chunk(delta: dict, finish: str | None = None) -> bytes:
            return sse({**base, "choices": [{"index": 0, "delta": delta, "finish_reason": finish}]})

        events = [chunk({"role": "assistant", "content": ""})]
        if reply.reasoning and self.REASONING_FIELD:
            events += [chunk({self.REASONING_FIELD: piece}) for piece in split(reply.reasoning, reply.pieces)]
        events += [chunk({"content": piece}) for piece in split(reply.content, reply.pieces)]
        events.append(chunk({}, {"safety": "content_filter"}.get(reply.finish, reply.finish)))
        if reply.usage is not None and (body.get("stream_options") or {}).get("include_usage"):
            p, c = reply.usage
            events.append(
                sse(
                    {
                        **base,
                        "choices": [],
                        "usage": {"prompt_tokens": p, "completion_tokens": c, "total_tokens": p + c},
                    }
                )
            )
        return events + [b"data: [DONE]\n\n"]

    def stream_error(self, request: RecordedRequest) -> bytes:
        """The provider's error event in the middle of a stream."""
        return sse(
            {
                "error": {
                    "message": "The server had an error while processing your request.",
                    "type": "server_error",
                    "code": None,
                }
            }
        )

    def keepalive(self) -> bytes:
        """What the provider sends on a quiet stream (b"": nothing)."""
        return b": keep-alive\n\n"

    def note_sent(self, request: RecordedRequest, index: int) -> None:
        if index == 1:  # the first event with words in it (event 0 opens the message)
            self.first_sent.setdefault(id(request), time.monotonic())

    def answer_get(self, request: RecordedRequest) -> tuple[int, bytes]:
        """(status, body) for a GET (the model list)."""
        return 200, json.dumps({"object": "list", "data": [{"id": "test", "object": "model"}]}).encode()

    def side_answer(self, request: RecordedRequest) -> tuple[int, bytes] | None:
        """(status, body) for a POST that is not a model call, or None (none here)."""
        return None

    def problems(self, request: RecordedRequest) -> list[str]:
        """What the real provider would refuse in ``request`` (none here: this server takes any body)."""
        return []

    def rejection(self, request: RecordedRequest, problems: list[str]) -> tuple[int, bytes]:
        """(status, body) refusing a request with ``problems``."""
        return 400, json.dumps(
            {"error": {"message": "; ".join(problems), "type": "invalid_request_error", "code": None}}
        ).encode()

    # -- scripting ---------------------------------------------------------------
    def script(self, *replies: Reply | str) -> "OpenAIServer":
        """Queue replies (a plain string is ``Reply(content=string)``)."""
        with self._lock:
            self._script.extend(Reply(r) if isinstance(r, str) else r for r in replies)
        return self

    def reset(self) -> None:
        with self._lock:
            self._script.clear()
            self.requests.clear()
            self.violations.clear()

    @property
    def chat_requests(self) -> list[RecordedRequest]:
        return [r for r in self.requests if r.path.rstrip("/").endswith("/chat/completions")]

    def _next_reply(self, request: RecordedRequest | None = None) -> Reply:
        if self.responder is not None and request is not None:
            answer = self.responder(request)
            if answer is not None:
                return Reply(answer) if isinstance(answer, str) else answer
        with self._lock:
            return self._script.popleft() if self._script else self.default

    def _record(self, handler: _Handler, body: bytes) -> RecordedRequest:
        try:
            parsed = json.loads(body) if body else None
        except ValueError:
            parsed = None
        rec = RecordedRequest(
            handler.command,
            handler.path,
            {k.lower(): v for k, v in handler.headers.items()},
            body,
            parsed,
            time.monotonic(),
        )
        with self._lock:
            self.requests.append(rec)
        return rec


def _openai_server() -> Iterator[OpenAIServer]:
    """A running :class:`OpenAIServer` for one test."""
    with OpenAIServer() as server:
        yield server


if pytest is not None:
    openai_server = pytest.fixture(_openai_server, name="openai_server")
