"""The console's Starlette app: routes, the page, its static files, the token gate and headers.

:func:`make_app` builds it from the settings and the token; the live feed
starts with the app and stops with it.  Every response says no framing, no
sniffing, no referrer; the page allows only its own scripts and styles
(``Content-Security-Policy``), so nothing on it is fetched from elsewhere and
no text it shows can run.
"""

from __future__ import annotations

import asyncio
import html
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import resources
from pathlib import Path

from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from daq.settings import Settings
from daq.web.api import EXCEPTION_HANDLERS, Console
from daq.web.grants import GrantBook
from daq.web.guard import Bounded, HostCheck, Limits, loop_errors_one_line
from daq.web.live import LiveFeed
from daq.web.security import TOKEN_IN_SCOPE, TokenGate
from daq.web.verification_api import verification_routes

PAGE_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; "
            "frame-ancestors 'none'; base-uri 'none'; form-action 'none'")
STATIC = Path(str(resources.files("daq.web") / "static"))


class SafeHeaders:
    """ASGI middleware: the headers every response carries."""

    HEADERS = ((b"x-frame-options", b"DENY"), (b"x-content-type-options", b"nosniff"),
               (b"referrer-policy", b"no-referrer"))

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), *self.HEADERS]
            await send(message)

        await self.app(scope, receive, send_with)


def page_html(token: str, template: str | None = None) -> str:
    """The page, with the token its scripts send in the header of every change (the reader's own)."""
    text = template if template is not None else (STATIC / "index.html").read_text(encoding="utf-8")
    return text.replace("{{TOKEN}}", html.escape(token, quote=True))


async def _http_error(request: Request, exc: Exception) -> Response:
    """A route's 404 or 405 (no such page, no such method) as the API's JSON error."""
    status = exc.status_code if isinstance(exc, HTTPException) else 500
    words = {404: "no such page", 405: "this method is not allowed here"}.get(status, "request refused")
    return JSONResponse({"error": {"type": "InputError", "message": words}}, status_code=status)


async def _internal_error(request: Request, exc: Exception) -> Response:
    """Anything a request raised: a JSON 500 (:class:`daq.web.guard.Bounded` logs it, one line)."""
    return JSONResponse({"error": {"type": "InternalError", "message": "the console failed on this request"}},
                        status_code=500)


def make_app(settings: Settings, book: GrantBook, feed: LiveFeed | None = None, limits: Limits | None = None,
             hosts: tuple[frozenset[str], int] | None = None) -> ASGIApp:
    """The console as an ASGI app: bounds, the Host check and the token gate in front of everything.

    ``hosts`` is the names a request's Host header may give and the port
    (None: not checked, for an app driven without a socket).
    """
    feed = feed or LiveFeed(settings)
    console = Console(settings, feed)
    template = (STATIC / "index.html").read_text(encoding="utf-8")

    async def index(request: Request) -> Response:
        page = page_html(str(request.scope.get(TOKEN_IN_SCOPE) or ""), template)
        return HTMLResponse(page, headers={"content-security-policy": PAGE_CSP, "cache-control": "no-store"})

    @asynccontextmanager
    async def lifespan(app: Starlette) -> AsyncIterator[None]:
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(loop_errors_one_line)
        feed.start(loop)
        try:
            yield
        finally:
            feed.stop()
            console.close()

    routes = [
        Route("/", index),
        Route("/lab", index),
        Route("/api/station", console.station),
        Route("/api/status", console.status),
        Route("/api/events", console.events),
        Route("/api/poses", console.poses),
        Route("/api/slots", console.slots),
        Route("/api/sessions", console.sessions),
        Route("/api/plan", console.plan),
        Route("/api/calibrations", console.calibrations),
        Route("/api/trend", console.trend),
        Route("/api/capture", console.capture, methods=["POST"]),
        Route("/api/cancel", console.cancel, methods=["POST"]),
        Route("/api/me", console.me),
        Route("/api/calibrations/{cid}/release", console.release, methods=["POST"]),
        Route("/api/poses/{pid}/{action:str}", console.exclude, methods=["POST"]),
        Route("/certificate/{cid}", console.certificate),
        *verification_routes(console),
        Mount("/static", app=StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(routes=routes, lifespan=lifespan,
                    exception_handlers={**EXCEPTION_HANDLERS, HTTPException: _http_error, Exception: _internal_error})
    app.state.console = console
    gated: ASGIApp = TokenGate(app, book)
    if hosts is not None:
        gated = HostCheck(gated, *hosts)
    return SafeHeaders(Bounded(gated, limits or Limits()))
