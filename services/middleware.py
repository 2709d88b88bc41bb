"""ASGI middleware wrapped around every request: the body size limit and the security headers."""

from __future__ import annotations

from services.errors import error_response


class BodyLimit:
    """Refuse request bodies over ``max_bytes`` with 413 before the app reads them (by Content-Length,
    or while a chunked body arrives: it is buffered up to the limit, then handed on)."""

    def __init__(self, app, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])

        def too_large():
            return error_response(413, "body_too_large", f"the request body is larger than {self.max_bytes} bytes")

        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            return await too_large()(scope, receive, send)
        body, more = b"", True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_bytes:
                return await too_large()(scope, receive, send)
        pending = [{"type": "http.request", "body": body, "more_body": False}]

        async def replay():
            return pending.pop() if pending else await receive()

        await self.app(scope, replay, send)


#: On every response: the dashboard keeps a token in localStorage, so no script but its own may run.
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' blob: data:; object-src 'none'; frame-ancestors 'none'; "
    "base-uri 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
}


class SecurityHeaders:
    """Add :data:`SECURITY_HEADERS` to every response but FastAPI's docs pages'."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def with_headers(message):
            if message["type"] == "http.response.start":
                path = scope.get("path", "")
                if not path.startswith(("/docs", "/redoc")):  # FastAPI's docs pages load their own CDN assets
                    headers = list(message.get("headers", []))
                    headers += [(k.lower().encode(), v.encode()) for k, v in SECURITY_HEADERS.items()]
                    message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)
