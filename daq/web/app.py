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
from starlette.requests import Request
from starlette.responses import HTMLResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from daq.settings import Settings
from daq.web.api import Console
from daq.web.live import LiveFeed
from daq.web.security import TokenGate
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


def page_html(token: str) -> str:
    """The page, with the token its scripts send in the header of every change."""
    text = (STATIC / "index.html").read_text(encoding="utf-8")
    return text.replace("{{TOKEN}}", html.escape(token, quote=True))


def make_app(settings: Settings, token: str, feed: LiveFeed | None = None) -> ASGIApp:
    """The console as an ASGI app: the token gate in front of everything."""
    feed = feed or LiveFeed(settings)
    console = Console(settings, feed)
    page = page_html(token)

    async def index(request: Request) -> Response:
        return HTMLResponse(page, headers={"content-security-policy": PAGE_CSP, "cache-control": "no-store"})

    @asynccontextmanager
    async def lifespan(app: Starlette) -> AsyncIterator[None]:
        feed.start(asyncio.get_running_loop())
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
        Route("/api/sessions", console.sessions),
        Route("/api/plan", console.plan),
        Route("/api/calibrations", console.calibrations),
        Route("/api/trend", console.trend),
        Route("/api/capture", console.capture, methods=["POST"]),
        Route("/api/cancel", console.cancel, methods=["POST"]),
        Route("/api/poses/{pid}/{action:str}", console.exclude, methods=["POST"]),
        Route("/certificate/{cid}", console.certificate),
        *verification_routes(console),
        Mount("/static", app=StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(routes=routes, lifespan=lifespan)
    app.state.console = console
    return SafeHeaders(TokenGate(app, token))
