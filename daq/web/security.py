"""The console's token: made at start, asked of every request.

The URL printed at start carries the token once (``/?token=...``, as
Jupyter's does); the first request with it gets the token in a cookie marked
``HttpOnly`` and ``SameSite=Strict`` and is sent on to the same page without
it.  From then on every request must carry the cookie (or the
``X-Armcal-Token`` header, for scripts), and every request that changes
something (any method but GET and HEAD) must carry the header as well: a page
of another site can make the browser send a form with the cookie, never with
a header, so it can neither capture nor exclude.  The page reads the header's
value from its own HTML, which another site cannot read.

A request without a valid token gets ``401`` and an empty body: nothing of the
station is shown to it.
"""

from __future__ import annotations

import hmac
import secrets
from collections.abc import Awaitable, Callable, MutableMapping
from http.cookies import CookieError, SimpleCookie
from typing import Any
from urllib.parse import parse_qsl, quote, urlencode

COOKIE = "armcal_token"
HEADER = "x-armcal-token"
QUERY = "token"
SAFE_METHODS = frozenset({"GET", "HEAD"})

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


def new_token() -> str:
    """A fresh token: 32 random bytes, URL-safe (43 characters)."""
    return secrets.token_urlsafe(32)


def _same(given: str | None, token: str) -> bool:
    return given is not None and hmac.compare_digest(given.encode(), token.encode())


def _headers(scope: Scope) -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in scope.get("headers", ()):
        out[k.decode("latin-1").lower()] = v.decode("latin-1")
    return out


def _cookie(headers: dict[str, str]) -> str | None:
    raw = headers.get("cookie")
    if not raw:
        return None
    jar: SimpleCookie = SimpleCookie()
    try:
        jar.load(raw)
    except CookieError:  # a malformed cookie header is no token
        return None
    morsel = jar.get(COOKIE)
    return morsel.value if morsel is not None else None


def cookie_header(token: str) -> bytes:
    """The ``Set-Cookie`` value that keeps the token in the browser."""
    return f"{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/".encode()


def same_site_path(path: str) -> str:
    """``path`` as a redirect that stays on this site: one leading slash (``//evil.example/x`` is a
    path here, never another host), every other character percent-encoded but the path's own."""
    return "/" + quote(path.lstrip("/\\"), safe="/-._~!$&'()*+,;=:@")


class TokenGate:
    """ASGI middleware: the token on every request, the header on every change.

    Parameters
    ----------
    app : ASGI app
        What a request with the token reaches.
    token : str
        The token made at start.
    """

    def __init__(self, app: ASGIApp, token: str):
        self.app = app
        self.token = token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = _headers(scope)
        method = str(scope.get("method", "GET")).upper()
        query = parse_qsl(scope.get("query_string", b"").decode("latin-1"), keep_blank_values=True)
        in_query = next((v for k, v in query if k == QUERY), None)
        in_header = headers.get(HEADER)
        in_cookie = _cookie(headers)
        if method in SAFE_METHODS and _same(in_query, self.token):
            # the printed URL: keep the token in the cookie, then show the page without it in the URL
            rest = urlencode([(k, v) for k, v in query if k != QUERY])
            location = same_site_path(str(scope.get("path", "/"))) + (f"?{rest}" if rest else "")
            await send({"type": "http.response.start", "status": 303, "headers": [
                (b"location", location.encode("latin-1")), (b"set-cookie", cookie_header(self.token)),
                (b"cache-control", b"no-store"), (b"content-length", b"0")]})
            await send({"type": "http.response.body", "body": b""})
            return
        has_token = _same(in_cookie, self.token) or _same(in_header, self.token)
        if has_token and (method in SAFE_METHODS or _same(in_header, self.token)):
            await self.app(scope, receive, send)
            return
        await send({"type": "http.response.start", "status": 401,
                    "headers": [(b"content-length", b"0"), (b"cache-control", b"no-store")]})
        await send({"type": "http.response.body", "body": b""})
