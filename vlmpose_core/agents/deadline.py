"""A deadline for one whole model call: connect, request, headers and body together.

httpx (which litellm uses for every provider, directly or through the OpenAI and Anthropic SDKs)
bounds each network operation, not a request: a server that drips its answer one byte every
second, or sends a chunked body that never ends, answers every read in time and is never cut
off. :func:`call_deadline` sets a deadline for the calls this thread makes inside it; the sync
httpx transport, wrapped once by :func:`install` (whatever client, pool or proxy mount litellm
builds), then

- lowers each of the request's connect / write / pool / read timeouts to the time left,
- lowers each single socket read (headers included: a server may drip those too) to the time left
  and refuses a read once none is left, through every stream httpcore's sync backend opens
  (:func:`_install_stream_clamp`; a kept-alive connection made earlier is clamped by the deadline of
  the thread reading it now),
- checks the deadline between the pieces of the body as they arrive, and
- shuts the socket down when the deadline passes while a read waits (a server silent after its
  headers),

and a request past its deadline raises :class:`httpx.ReadTimeout`, which litellm reports as its
``Timeout``: the call is classified and retried like any timeout. Outside a deadline (or on
another thread) the transport behaves as before. Imported with litellm (it imports httpx).

:func:`cuttable` gives a call a ``cut()`` that any thread may call to end it at once (a Stop in the
viewer): the socket the call's thread waits on (headers or body) is shut down and its next read or
write fails; :func:`was_cut` then tells the caller the failure was the cut, not the server.
"""

from __future__ import annotations

import socket
import threading
import time
from contextlib import contextmanager
from typing import Any, Callable, Iterator

import httpx

_local = threading.local()
_install_lock = threading.Lock()
_busy: dict[int, Any] = {}  # thread id -> the network stream that thread reads or writes now
_cut: set[int] = set()  # threads whose call was cut: their reads and writes fail at once
_PAST = "timed out: the whole call ran past its deadline"


@contextmanager
def call_deadline(seconds: float) -> Iterator[None]:
    """HTTP requests this thread makes inside the block end by ``seconds`` from now (a deadline
    already set outside, if sooner, stays)."""
    before = getattr(_local, "deadline", None)
    mine = time.monotonic() + seconds
    _local.deadline = mine if before is None else min(before, mine)
    try:
        yield
    finally:
        _local.deadline = before


@contextmanager
def cuttable() -> Iterator[Callable[[], None]]:
    """Inside the block, ``cut()`` (from any thread) ends this thread's HTTP call at once; after the block it
    does nothing (a thread's id is reused by later threads: a late cut must not end their calls)."""
    me = threading.get_ident()
    open_ = [True]
    guard = threading.Lock()

    def cut() -> None:
        with guard:
            if not open_[0]:
                return
            _cut.add(me)  # before looking: a read that starts now sees it; one under way is woken below
        stream = _busy.get(me)
        if stream is not None:
            _shutdown(stream)

    try:
        yield cut
    finally:
        with guard:
            open_[0] = False
            _cut.discard(me)


def last_content_type() -> str:
    """The Content-Type of the last response this thread received inside a :func:`call_deadline` ('' if none)."""
    return str(getattr(_local, "content_type", ""))


def was_cut() -> bool:
    """Whether this thread's call was cut (inside :func:`cuttable`)."""
    return threading.get_ident() in _cut


def _shutdown(stream: Any) -> None:
    try:
        sock = stream.get_extra_info("socket")
        if isinstance(sock, socket.socket):
            sock.shutdown(socket.SHUT_RDWR)
    except Exception:  # noqa: BLE001 - already closed, or a stream without a socket
        pass


def install() -> None:
    """Wrap ``httpx.HTTPTransport.handle_request`` once so requests honour :func:`call_deadline`."""
    with _install_lock:
        original = httpx.HTTPTransport.handle_request
        if getattr(original, "_vlmpose_deadline", False):
            return

        def handle_request(self: Any, request: Any) -> Any:
            deadline = getattr(_local, "deadline", None)
            if deadline is None:
                return original(self, request)
            _clamp_timeouts(request, deadline)
            response = original(self, request)
            _local.content_type = str(response.headers.get("content-type", ""))
            response.stream = _DeadlineStream(response, deadline, request)
            return response

        handle_request._vlmpose_deadline = True  # type: ignore[attr-defined]
        httpx.HTTPTransport.handle_request = handle_request  # type: ignore[method-assign]
        _install_stream_clamp()


class _ClampedStream:
    """An httpcore network stream whose reads and writes never wait past this thread's deadline."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner

    def read(self, max_bytes: int, timeout: float | None = None) -> bytes:
        with self._busy():
            return self._inner.read(max_bytes, _clamped(timeout, "read"))

    def write(self, buffer: bytes, timeout: float | None = None) -> None:
        with self._busy():
            self._inner.write(buffer, _clamped(timeout, "write"))

    @contextmanager
    def _busy(self) -> Iterator[None]:
        """This thread waits on this stream meanwhile (a :func:`cuttable` cut shuts it down)."""
        import httpcore

        me = threading.get_ident()
        _busy[me] = self._inner
        try:
            if me in _cut:
                raise httpcore.ReadError("the call was cut")
            yield
        finally:
            _busy.pop(me, None)

    def start_tls(self, *args: Any, **kwargs: Any) -> "_ClampedStream":
        return _ClampedStream(self._inner.start_tls(*args, **kwargs))

    def close(self) -> None:
        self._inner.close()

    def get_extra_info(self, info: str) -> Any:
        return self._inner.get_extra_info(info)


def _clamped(timeout: float | None, what: str) -> float | None:
    """``timeout`` lowered to this thread's time left; httpcore's timeout error when none is left."""
    import httpcore

    deadline = getattr(_local, "deadline", None)
    if deadline is None:
        return timeout
    left = deadline - time.monotonic()
    if left <= 0:
        raise (httpcore.ReadTimeout if what == "read" else httpcore.WriteTimeout)(_PAST)
    return left if timeout is None else min(timeout, left)


def _install_stream_clamp() -> None:
    """Wrap the streams httpcore's (public) ``SyncBackend`` opens in :class:`_ClampedStream` (once)."""
    import httpcore

    backend = httpcore.SyncBackend
    if getattr(backend.connect_tcp, "_vlmpose_deadline", False):
        return
    connect_tcp, connect_unix = backend.connect_tcp, backend.connect_unix_socket

    def tcp(self: Any, *args: Any, **kwargs: Any) -> Any:
        return _ClampedStream(connect_tcp(self, *args, **kwargs))

    def unix(self: Any, *args: Any, **kwargs: Any) -> Any:
        return _ClampedStream(connect_unix(self, *args, **kwargs))

    tcp._vlmpose_deadline = True  # type: ignore[attr-defined]
    backend.connect_tcp, backend.connect_unix_socket = tcp, unix  # type: ignore[method-assign]


def _left(deadline: float, request: Any) -> float:
    """Seconds left before ``deadline``; httpx.ReadTimeout when none are."""
    left = deadline - time.monotonic()
    if left <= 0:
        raise httpx.ReadTimeout(_PAST, request=request)
    return left


def _clamp_timeouts(request: Any, deadline: float) -> None:
    """No single wait of ``request`` (connect, write, pool, each read) may outlast the deadline."""
    left = _left(deadline, request)
    timeouts = dict(request.extensions.get("timeout") or {})
    for name in ("connect", "read", "write", "pool"):
        value = timeouts.get(name)
        timeouts[name] = left if value is None else min(value, left)
    request.extensions = {**request.extensions, "timeout": timeouts}


class _DeadlineStream(httpx.SyncByteStream):
    """A response body that ends with httpx.ReadTimeout at the deadline, however the server sends it."""

    def __init__(self, response: Any, deadline: float, request: Any) -> None:
        self._inner, self._deadline, self._request = response.stream, deadline, request
        self._socket = _socket_of(response)
        self._timer = threading.Timer(max(0.0, deadline - time.monotonic()), self._cut)
        self._timer.daemon = True
        self._timer.start()

    def _cut(self) -> None:
        """At the deadline: wake a read that waits (it then fails and is reported as the timeout)."""
        if self._socket is not None:
            try:
                self._socket.shutdown(socket.SHUT_RDWR)
            except OSError:  # already closed
                pass

    def __iter__(self) -> Iterator[bytes]:
        try:
            for chunk in self._inner:
                _left(self._deadline, self._request)
                yield chunk
        except Exception:
            _left(self._deadline, self._request)  # past the deadline: whatever broke is the timeout
            raise

    def close(self) -> None:
        self._timer.cancel()
        self._inner.close()


def _socket_of(response: Any) -> socket.socket | None:
    stream = (getattr(response, "extensions", None) or {}).get("network_stream")
    try:
        sock = stream.get_extra_info("socket") if stream is not None else None
    except Exception:  # a transport without one
        return None
    return sock if isinstance(sock, socket.socket) else None
