"""Request-level guards that run before any route: the body size limit.

A pure ASGI middleware, so it sees the raw byte stream: a declared ``Content-Length`` over
the limit is refused before the body is read, and a body that streams past the limit
(chunked, or a lying header) is cut off as soon as it does.
"""

from __future__ import annotations

import json
from http import HTTPStatus

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api_schemas import Problem
from service.problems import BODY_TOO_LARGE, PROBLEM_MEDIA_TYPE


class BodyTooLarge(HTTPException):
    """Raised from ``receive`` when the streamed body passes the limit; the app's
    HTTPException handler turns it into the 413 problem document."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, detail=f"The request body exceeds the limit of {limit} bytes")


class BodySizeLimit:
    """Refuse request bodies larger than ``max_bytes`` with 413 (problem+json)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            await self._refuse(scope, send)
            return

        received = 0
        response_started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise BodyTooLarge(self.max_bytes)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal response_started
            if message["type"] == "http.response.start":
                response_started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge:
            # reached only if the body was read outside a route (the route's handler answers
            # otherwise); a response already under way cannot be replaced
            if response_started:
                raise
            await self._refuse(scope, send)

    async def _refuse(self, scope: Scope, send: Send) -> None:
        body = Problem(
            type=BODY_TOO_LARGE,
            title=HTTPStatus(413).phrase,
            status=413,
            detail=f"The request body exceeds the limit of {self.max_bytes} bytes",
            instance=scope.get("path"),
        )
        payload = json.dumps(body.model_dump(mode="json", exclude_none=True)).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
                    (b"content-length", str(len(payload)).encode()),
                    # the unread body stays on the socket: the connection cannot be reused
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": payload})


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", []):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None
