"""Serve the console: bind the address, print the URL (first line), run uvicorn.

The console binds 127.0.0.1 unless another address is given, and then says
so on stderr.  Port 0 takes a free port; the URL printed is the one bound,
with the token (the only time the token is shown).  SIGINT, SIGTERM and
SIGHUP stop it the same clean way (exit 0, the URL file removed); the
server's bounds are :mod:`daq.web.guard`'s.
"""

from __future__ import annotations

import contextlib
import ipaddress
import signal
import socket
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from calibrate.errors import InputError, TransportError
from daq.web.grants import new_token

if TYPE_CHECKING:
    import uvicorn

    from daq.settings import Settings
    from daq.store.files import Output
    from daq.web.guard import Limits

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8470
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""Each stops the console cleanly (a hang-up of its terminal too: nothing is left behind)."""
KERNEL_BACKLOG = 4096
"""Connections the kernel holds for the console while it accepts (up to net.core.somaxconn)."""
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "[::1]"})


def is_loopback(host: str) -> bool:
    """Whether ``host`` is this machine only (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host``:``port`` (0: a free port).

    Raises
    ------
    InputError
        When ``host`` is not an address of this machine or the port is not 0..65535.
    TransportError
        When the port is taken or may not be bound.
    """
    if not 0 <= port <= 65535:
        raise InputError(f"port {port} is not 0..65535")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as err:
        raise InputError(f"address {host!r} is not known here: {err.strerror}") from err
    family, _, _, _, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(addr)
        sock.listen(KERNEL_BACKLOG)  # a burst of connections waits in the kernel, the guard sorts them out
    except OSError as err:
        sock.close()
        raise TransportError(f"cannot listen on {host}:{port}: {err.strerror}") from err
    sock.set_inheritable(True)
    return sock


def host_names(host: str, sock: socket.socket) -> frozenset[str]:
    """The names a request's Host header may give: the address bound and, for a wildcard, this machine's."""
    names = {host.lower(), f"[{host.lower()}]"}
    if is_loopback(host):
        names |= LOOPBACK_NAMES
    if host in ("0.0.0.0", "::", ""):
        names |= LOOPBACK_NAMES | {socket.gethostname().lower(), socket.getfqdn().lower()}
        with contextlib.suppress(OSError):
            names |= {str(a[4][0]).lower() for a in socket.getaddrinfo(socket.gethostname(), None)}
    names.add(str(sock.getsockname()[0]).lower())
    return frozenset(names)


def console_server(config: uvicorn.Config) -> uvicorn.Server:
    """A uvicorn server that stops on each of :data:`STOP_SIGNALS` and never re-raises the signal.

    uvicorn sends a caught SIGTERM to itself again once it has stopped, which
    ends the process before the caller's clean-up (the URL file stayed);
    SIGHUP it does not catch at all.  Its listen backlog is also the event
    loop's accept batch (:func:`daq.web.guard.accept_batch`, kept small);
    once serving, the kernel's queue is made long again.
    """
    import uvicorn

    class ConsoleServer(uvicorn.Server):
        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:
            if threading.current_thread() is not threading.main_thread():
                yield
                return
            before = {sig: signal.signal(sig, self.handle_exit) for sig in STOP_SIGNALS}
            try:
                yield
            finally:
                for sig, handler in before.items():
                    signal.signal(sig, handler)

        async def startup(self, sockets: list[socket.socket] | None = None) -> None:
            await super().startup(sockets=sockets)
            for sock in sockets or ():  # the event loop accepts a small batch; the kernel holds the rest
                sock.listen(KERNEL_BACKLOG)

    return ConsoleServer(config)


def url_of(host: str, sock: socket.socket, token: str) -> str:
    """The URL a browser on this machine (or, for a wildcard address, the network) opens."""
    port = sock.getsockname()[1]
    shown = socket.gethostname() if host in ("0.0.0.0", "::", "") else host
    if ":" in shown:
        shown = f"[{shown}]"
    return f"http://{shown}:{port}/?token={token}"


def _url_file_output() -> Output:
    """How the console tells its own URL file (the only file it replaces, or removes at the end)."""
    from daq.store.files import Output

    return Output("the web console's URL file", rb"https?://\S+/\?token=\S+\n\Z")


def write_url(path: Path, url: str, settings: Settings) -> None:
    """The URL with its token in ``path`` (mode 0600: the service's own user only), for a service.

    Everyone else opens the console with a token of their own (``armcal web grant``).
    """
    from daq.store.files import write_atomic

    try:
        path.parent.mkdir(mode=0o750, parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create the folder of {path}: {err.strerror}") from err
    write_atomic(path, url + "\n", mode=0o600, protect=[settings.db], output=_url_file_output())
    try:
        path.chmod(0o600)  # a file written before keeps its bits: never the group's again
    except OSError as err:
        raise InputError(f"cannot make {path} private: {err.strerror}") from err


def remove_url(path: Path) -> None:
    """Remove the URL file at the end, only while it still is one (never a file put in its place)."""
    from daq.store.files import remove_written

    remove_written(path, _url_file_output())


@dataclass(frozen=True)
class ConsoleOptions:
    """How ``armcal web`` serves: where, which start token, the URL file, the tokens file, the bounds."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    token: str | None = None  # None: a new one
    url_file: Path | None = None
    tokens_file: Path | None = None  # None: web-tokens.json beside the database
    limits: Limits | None = None  # None: daq.web.guard's defaults


def serve(settings: Settings, options: ConsoleOptions | None = None, out: TextIO | None = None,
          err: TextIO | None = None) -> int:
    """Run the console until SIGINT or SIGTERM; returns the exit code.

    The first line written to ``out`` is the URL with the token; ``url_file``
    also gets it (mode 0600, removed at the end), for the service's own user;
    the start token is that user's login (:mod:`daq.web.grants`).
    """
    import uvicorn

    from daq.settings import default_operator
    from daq.web.app import make_app
    from daq.web.grants import GrantBook, Identity, tokens_path
    from daq.web.guard import Limits, accept_batch, guarded_protocol

    options = options or ConsoleOptions()
    host, url_file = options.host, options.url_file
    limits = options.limits or Limits()
    out = out or sys.stdout
    err = err or sys.stderr
    token = options.token or new_token()
    book = GrantBook(tokens_path(settings.db, options.tokens_file), Identity(default_operator() or "console"), token)
    book.lookup(token)  # a tokens file others may read is refused now, not at the first request
    sock = bind(host, options.port)
    try:
        app = make_app(settings, book, limits=limits, hosts=(host_names(host, sock), sock.getsockname()[1]))
        url = url_of(host, sock, token)
        if url_file is not None:
            write_url(url_file, url, settings)
        print(url, file=out, flush=True)
        if not is_loopback(host):
            print(f"armcal web: listening on {host}, not only on this machine: anyone who can reach "
                  f"port {sock.getsockname()[1]} and has the token can capture", file=err, flush=True)
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on",
                                timeout_graceful_shutdown=1, server_header=False, http=guarded_protocol(limits),
                                timeout_keep_alive=limits.keep_alive_s, backlog=accept_batch(limits))
        console_server(config).run(sockets=[sock])
    finally:
        sock.close()
        if url_file is not None:
            remove_url(url_file)
    return 0
