"""The HTTP edge of the USS: what a request shows before its body is read, and how fast.

- :class:`BodyGate` (ASGI middleware), for every request with a body (``POST``, ``PUT``,
  ``PATCH``): the API key is checked from the headers alone (401 before a byte of the
  body is read), the body must be declared JSON (415 otherwise), it must arrive whole
  within ``body_timeout`` seconds (408, and the connection is closed) and within the size
  limit (413), and it must be JSON as RFC 8259 has it: ``NaN``, ``Infinity`` and numbers
  that overflow a float (``1e400``) are refused with a 422 that says so, before any route
  sees them. So every route, present and future, gets bodies that are JSON and small,
  from a caller it knows.
- :func:`header_timeout_protocol`: uvicorn's HTTP protocol with a deadline on the request
  line and headers, which uvicorn itself does not have (its ``timeout_keep_alive`` only
  covers the wait between requests): a client that sends them slowly is answered 408 and
  disconnected.
- :func:`json_safe`: replaces the numbers JSON cannot carry by text, so that a 422 that
  echoes what it was given is always JSON.
- :func:`error_response`: the answer to a :class:`skylanes.errors.SkylanesError`, the same
  from a route and from :class:`BodyGate` (a 429 of the request quota, met while the key
  is checked, has its ``Retry-After`` either way).
"""

from __future__ import annotations

import email.message
import json
import logging
import math
from typing import TYPE_CHECKING, Any

import anyio
import anyio.to_thread
from fastapi import HTTPException
from fastapi.responses import JSONResponse
from starlette.datastructures import Headers

from skylanes.errors import BusyError, NotJsonError, QuotaError, SkylanesError

if TYPE_CHECKING:
    import asyncio
    from collections.abc import Callable, Mapping

    from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = [
    "BODY_METHODS",
    "BodyGate",
    "error_response",
    "header_timeout_protocol",
    "json_safe",
    "strict_json",
]

logger = logging.getLogger(__name__)

BODY_METHODS = frozenset({"POST", "PUT", "PATCH"})
"""Methods whose requests carry a body."""


def _no_constant(name: str) -> Any:  # noqa: ANN401 - json's parse_constant hook
    msg = f"{name} is not a JSON number (JSON has no NaN or Infinity)"
    raise NotJsonError(msg)


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        msg = f"the number {text} overflows a 64-bit float"
        raise NotJsonError(msg)
    return value


def strict_json(body: bytes) -> Any:  # noqa: ANN401 - any JSON value
    """``body`` parsed as RFC 8259 JSON: no ``NaN``, no ``Infinity``, only finite numbers.

    Raises
    ------
    ValueError
        The body is not such JSON (the message says why).

    Examples
    --------
    >>> strict_json(b'{"a": [1, 2.5]}')
    {'a': [1, 2.5]}
    >>> strict_json(b'{"a": NaN}')
    Traceback (most recent call last):
    ...
    skylanes.errors.NotJsonError: NaN is not a JSON number (JSON has no NaN or Infinity)
    """
    return json.loads(body, parse_constant=_no_constant, parse_float=_finite)


def json_safe(value: Any) -> Any:  # noqa: ANN401 - any value an error may echo
    """``value`` with every non-finite float replaced by its text (``"nan"``, ``"inf"``).

    Examples
    --------
    >>> json_safe({"input": [1.0, float("nan")], "loc": ("body", 0)})
    {'input': [1.0, 'nan'], 'loc': ['body', 0]}
    """
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def error_response(exc: SkylanesError) -> JSONResponse:
    """The HTTP answer to ``exc``: its branch's status, ``detail`` and ``reason``.

    A :class:`~skylanes.errors.QuotaError` or :class:`~skylanes.errors.BusyError` also
    says when to try again (``Retry-After``, in whole seconds).

    Examples
    --------
    >>> from skylanes.errors import QuotaError
    >>> r = error_response(QuotaError("over the limit", retry_after=2.5))
    >>> r.status_code, r.headers["retry-after"], r.body
    (429, '3', b'{"detail":"over the limit","reason":"quota"}')
    """
    if exc.http_status >= 500:
        log = logger.warning if isinstance(exc, BusyError) else logger.error
        log("%s: %s", type(exc).__name__, exc)
    headers = None
    if isinstance(exc, QuotaError):  # when the same request may pass, in whole seconds
        headers = {"Retry-After": str(max(1, math.ceil(exc.retry_after)))}
    elif isinstance(exc, BusyError):
        headers = {"Retry-After": str(exc.retry_after)}
    return JSONResponse(
        {"detail": str(exc), "reason": exc.reason}, status_code=exc.http_status, headers=headers
    )


def _is_json(content_type: str | None) -> bool:
    if not content_type:
        return False
    message = email.message.Message()
    message["content-type"] = content_type
    subtype = message.get_content_subtype()
    return message.get_content_maintype() == "application" and (
        subtype == "json" or subtype.endswith("+json")
    )


def _has_body(headers: Headers) -> bool:
    if "chunked" in headers.get("transfer-encoding", "").lower():
        return True
    length = headers.get("content-length")
    return length is not None and length.strip() not in ("", "0")


class BodyGate:
    """Pure ASGI middleware: who, what and how fast, before a body reaches a route.

    Parameters
    ----------
    app
        The application.
    authenticate
        Called with the ``Authorization`` header (or ``None``) for requests to ``/v1/``;
        returns the caller, or raises :class:`fastapi.HTTPException` (401) or a
        :class:`skylanes.errors.SkylanesError` (429 past the request quota, answered by
        :func:`error_response`). It runs in a worker thread (it may read storage); the
        caller is put in the request's state as ``actor``.
    authenticate_now
        The same from what needs no storage (a key in the cache), called on the event
        loop: the caller, or ``None`` to leave it to ``authenticate`` (raises as it does).
        Without it, every request goes to ``authenticate``.
    max_body
        The largest body accepted, in bytes (413 beyond).
    body_timeout
        Seconds a client has to send the whole body (408 beyond).
    """

    def __init__(
        self,
        app: ASGIApp,
        *,
        authenticate: Callable[[str | None], object],
        max_body: int,
        body_timeout: float,
        authenticate_now: Callable[[str | None], object | None] | None = None,
    ) -> None:
        self.app = app
        self.authenticate = authenticate
        self.authenticate_now = authenticate_now
        self.max_body = max_body
        self.body_timeout = body_timeout

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in BODY_METHODS:
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        if scope["path"].startswith("/v1/"):  # every route with a body needs a key
            header = headers.get("authorization")
            try:
                actor = None if self.authenticate_now is None else self.authenticate_now(header)
                if actor is None:
                    actor = await anyio.to_thread.run_sync(self.authenticate, header)
            except HTTPException as exc:
                await _answer(scope, send, exc.status_code, exc.detail, exc.headers)
                return
            except SkylanesError as exc:
                await _send(error_response(exc), scope, send)
                return
            scope.setdefault("state", {})["actor"] = actor
        if _has_body(headers) and not _is_json(headers.get("content-type")):
            shown = headers.get("content-type") or "none"
            detail = f"the body must be JSON: send 'Content-Type: application/json' (got {shown})"
            await _answer(scope, send, 415, detail)
            return
        body = await self._read(scope, receive, send)
        if body is None:
            return
        if body:
            try:
                strict_json(body)
            except ValueError as exc:  # (json.JSONDecodeError, UnicodeDecodeError too)
                error = {
                    "type": "json_invalid",
                    "loc": ["body"],
                    "msg": f"the body is not JSON: {exc}",
                    "input": {},
                }
                await _answer(scope, send, 422, [error])
                return
        await self.app(scope, _replay(body, receive), send)

    async def _read(self, scope: Scope, receive: Receive, send: Send) -> bytes | None:
        """The whole body, or ``None`` once the client was answered (or is gone)."""
        chunks: list[bytes] = []
        size = 0
        with anyio.move_on_after(self.body_timeout) as deadline:
            while True:
                try:
                    message = await receive()
                except HTTPException as exc:  # (a size guard outside this one)
                    await _answer(scope, send, exc.status_code, exc.detail, exc.headers)
                    return None
                if message["type"] == "http.disconnect":
                    return None
                chunk = message.get("body", b"")
                size += len(chunk)
                if size > self.max_body:
                    await _answer(scope, send, 413, f"request body over {self.max_body} bytes")
                    return None
                chunks.append(chunk)
                if not message.get("more_body", False):
                    break
        if deadline.cancelled_caught:
            client = scope.get("client")
            logger.info("a body took over %g s: answered 408 (%s)", self.body_timeout, client)
            detail = f"the request body did not arrive within {self.body_timeout:g} s"
            await _answer(scope, send, 408, detail, {"connection": "close"})
            return None
        return b"".join(chunks)


def _replay(body: bytes, receive: Receive) -> Receive:
    """A ``receive`` that gives ``body`` at once, then what the client sends next."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


async def _answer(
    scope: Scope,
    send: Send,
    status: int,
    detail: object,
    headers: Mapping[str, str] | None = None,
) -> None:
    response = JSONResponse({"detail": detail}, status_code=status, headers=dict(headers or {}))
    await _send(response, scope, send)


async def _send(response: JSONResponse, scope: Scope, send: Send) -> None:
    async def nothing() -> Message:  # the body is never read
        return {"type": "http.disconnect"}

    await response(scope, nothing, send)


def header_timeout_protocol(seconds: float) -> type[asyncio.Protocol]:
    """Uvicorn's HTTP protocol (httptools) with a deadline on each request's headers.

    The deadline runs from the connection (or the first byte of a request on a kept-alive
    connection) to the end of the headers; past it the client gets a 408 and is
    disconnected. The body's own deadline is :class:`BodyGate`'s.
    """
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    class HeaderTimeoutProtocol(HttpToolsProtocol):
        header_timeout = seconds
        _header_timer: asyncio.TimerHandle | None = None

        def _arm(self) -> None:
            if self._header_timer is None:
                self._header_timer = self.loop.call_later(self.header_timeout, self._too_slow)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _too_slow(self) -> None:
            self._header_timer = None
            if not self.transport.is_closing():
                logger.info(
                    "headers took over %g s: closed (%s)", self.header_timeout, self.client
                )
                self.transport.write(
                    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain\r\n"
                    b"connection: close\r\ncontent-length: 28\r\n\r\n"
                    b"the headers came too slowly\n"
                )
                self.transport.close()

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._arm()

        def on_headers_complete(self) -> None:
            self._disarm()
            super().on_headers_complete()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

    return HeaderTimeoutProtocol
