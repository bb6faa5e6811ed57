"""Two pure ASGI middlewares around the whole app (outside Starlette's own error middleware).

* :class:`BodySizeLimit` refuses a request body over ``Settings.max_body_bytes`` with 413: at once
  when ``Content-Length`` says so (nothing is read), else as soon as the ``http.request`` messages
  streamed so far add up to more, so a huge chunked body costs no more memory than the limit.
* :class:`LastResort` answers 500 ``{"error": "InternalError"}`` for an exception nothing else
  handled, and never lets one reach the ASGI server: uvicorn closes the connection after an
  exception that follows a started response, which broke the next request of a keep-alive client
  after every 500 (issue 12, item 5).

:func:`install_limits` wraps an app's middleware stack in both (docs/limits.md).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import orjson
from fastapi import FastAPI
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from odoviz_server.errors import LimitError

log = logging.getLogger("odoviz_server.api")


def install_limits(app: FastAPI, max_body_bytes: int) -> None:
    """Make ``app`` run inside ``LastResort(BodySizeLimit(<its middleware stack>))``.

    The stack is Starlette's own (ServerErrorMiddleware outermost, then any ``add_middleware``
    ones), so these two stay outermost whatever other middlewares are added, before or after.
    """
    build: Callable[[], ASGIApp] = app.build_middleware_stack

    def build_with_limits() -> ASGIApp:
        return LastResort(BodySizeLimit(build(), max_body_bytes))

    app.build_middleware_stack = build_with_limits  # type: ignore[method-assign]


def _json_response(status: int, body: dict[str, object], close: bool = False) -> list[Message]:
    """The two ASGI messages of a small JSON answer (``Connection: close`` when ``close``)."""
    payload = orjson.dumps(body)
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode())]
    if close:  # the rest of the body is never read, so the connection cannot carry another request
        headers.append((b"connection", b"close"))
    return [{"type": "http.response.start", "status": status, "headers": headers},
            {"type": "http.response.body", "body": payload}]


def body_limit_error(limit: int, declared: int | None = None) -> LimitError:
    """The LimitError of a body over ``limit`` bytes (``declared``: its Content-Length, when known)."""
    what = "the request body" + (f" ({declared} bytes)" if declared is not None else "")
    return LimitError(what, limit, "max_body_bytes", "ODOVIZ_MAX_BODY_BYTES")


class BodySizeLimit:
    """Refuse HTTP request bodies over ``max_bytes`` with 413 (see the module docstring).

    Args:
        app: the ASGI app to guard.
        max_bytes: the most body bytes a request may send.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            # Before the first receive(): uvicorn sends no "100 Continue", the client sends nothing.
            for message in _json_response(413, body_limit_error(self.max_bytes, declared).to_dict(), close=True):
                await send(message)
            return
        state = {"received": 0, "refused": False, "started": False}

        async def counting_receive() -> Message:
            if state["refused"]:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                state["received"] += len(message.get("body", b""))
                if state["received"] > self.max_bytes:
                    state["refused"] = True
                    if not state["started"]:
                        for answer in _json_response(413, body_limit_error(self.max_bytes).to_dict(), close=True):
                            await send(answer)
                    # The app sees a client that went away; whatever it answers is dropped below.
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: Message) -> None:
            if state["refused"]:
                return
            if message["type"] == "http.response.start":
                state["started"] = True
            await send(message)

        try:
            await self.app(scope, counting_receive, guarded_send)
        except Exception:
            if not state["refused"]:
                raise
            # The app failed reading the body we cut off: the 413 is already sent.


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


class LastResort:
    """Turn any exception of ``app`` into a 500 JSON answer, or, once a response has started,
    into nothing: the server never sees it, so the connection stays usable (see the module
    docstring). Starlette's error middleware inside has logged it already when it answered;
    what it did not answer is logged here."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception as error:
            if started:
                # Answered (Starlette's 500, logged by api/error_responses.py), or a streaming body cut
                # short: the server closes that connection itself as the response is incomplete.
                log.debug("error after the response started on %s %s: %r", scope.get("method"),
                          scope.get("path"), error)
                return
            log.error("unexpected error on %s %s", scope.get("method"), scope.get("path"), exc_info=error)
            body: dict[str, object] = {"error": "InternalError", "message": "internal server error (see the server log)"}
            for message in _json_response(500, body):
                await send(message)
