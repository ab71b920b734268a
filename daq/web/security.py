"""The console's tokens: one made at start, one of each person's own; asked of every request.

Each token stands for a login (:mod:`daq.web.grants`): the gate leaves the
request's :class:`~daq.web.grants.Identity` in the ASGI scope, and every
action the API takes records that login, never a name the browser sends.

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

from http.cookies import CookieError, SimpleCookie
from typing import TYPE_CHECKING
from urllib.parse import parse_qsl, quote, urlencode

from starlette.types import (  # the ASGI spec's types, as starlette names them
    ASGIApp,
    Receive,
    Scope,
    Send,
)

if TYPE_CHECKING:
    from daq.web.grants import GrantBook

COOKIE = "armcal_token"
HEADER = "x-armcal-token"
QUERY = "token"
SAFE_METHODS = frozenset({"GET", "HEAD"})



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


IDENTITY = "armcal.identity"
"""Where the gate leaves the request's :class:`daq.web.grants.Identity` in the ASGI scope."""
TOKEN_IN_SCOPE = "armcal.token"
"""... and the token it came with (the page puts it in its own HTML, for the header of its changes)."""


class TokenGate:
    """ASGI middleware: a known token on every request, in the header as well on every change.

    Parameters
    ----------
    app : ASGI app
        What a request with a token reaches (with its identity in the scope).
    book : GrantBook
        Whose each token is (the start token and ``armcal web grant``'s).
    """

    def __init__(self, app: ASGIApp, book: GrantBook):
        self.app = app
        self.book = book

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = _headers(scope)
        method = str(scope.get("method", "GET")).upper()
        query = parse_qsl(scope.get("query_string", b"").decode("latin-1"), keep_blank_values=True)
        in_query = next((v for k, v in query if k == QUERY), None)
        in_header, in_cookie = headers.get(HEADER), _cookie(headers)
        if method in SAFE_METHODS and in_query is not None and self.book.lookup(in_query) is not None:
            # the printed URL: keep the token in the cookie, then show the page without it in the URL
            rest = urlencode([(k, v) for k, v in query if k != QUERY])
            location = same_site_path(str(scope.get("path", "/"))) + (f"?{rest}" if rest else "")
            await send({"type": "http.response.start", "status": 303, "headers": [
                (b"location", location.encode("latin-1")), (b"set-cookie", cookie_header(in_query)),
                (b"cache-control", b"no-store"), (b"content-length", b"0")]})
            await send({"type": "http.response.body", "body": b""})
            return
        by_header = self.book.lookup(in_header)
        who = by_header if method not in SAFE_METHODS else by_header or self.book.lookup(in_cookie)
        if who is not None:
            scope[IDENTITY] = who
            scope[TOKEN_IN_SCOPE] = in_header if by_header is not None else in_cookie
            await self.app(scope, receive, send)
            return
        await send({"type": "http.response.start", "status": 401,
                    "headers": [(b"content-length", b"0"), (b"cache-control", b"no-store")]})
        await send({"type": "http.response.body", "body": b""})
