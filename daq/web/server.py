"""Serve the console: bind the address, print the URL (first line), run uvicorn.

The console binds 127.0.0.1 unless another address is given, and then says
so on stderr.  Port 0 takes a free port; the URL printed is the one bound,
with the token (the only time the token is shown).
"""

from __future__ import annotations

import ipaddress
import socket
import sys
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from calibrate.errors import InputError, TransportError
from daq.web.security import new_token

if TYPE_CHECKING:
    from daq.settings import Settings
    from daq.store.files import Output

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8470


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
        sock.listen(128)
    except OSError as err:
        sock.close()
        raise TransportError(f"cannot listen on {host}:{port}: {err.strerror}") from err
    sock.set_inheritable(True)
    return sock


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
    """The URL with its token in ``path`` (mode 0640: the owner and its group), for a service."""
    from daq.store.files import write_atomic

    try:
        path.parent.mkdir(mode=0o750, parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create the folder of {path}: {err.strerror}") from err
    write_atomic(path, url + "\n", mode=0o640, protect=[settings.db], output=_url_file_output())


def remove_url(path: Path) -> None:
    """Remove the URL file at the end, only while it still is one (never a file put in its place)."""
    from daq.store.files import remove_written

    remove_written(path, _url_file_output())


def serve(settings: Settings, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
          out: TextIO | None = None, err: TextIO | None = None, token: str | None = None,
          url_file: Path | None = None) -> int:
    """Run the console until SIGINT or SIGTERM; returns the exit code.

    The first line written to ``out`` is the URL with the token; ``url_file``
    also gets it (and is removed at the end), so a service's operators can
    open the console without reading the journal.
    """
    import uvicorn

    from daq.web.app import make_app

    out = out or sys.stdout
    err = err or sys.stderr
    token = token or new_token()
    sock = bind(host, port)
    try:
        app = make_app(settings, token)
        url = url_of(host, sock, token)
        if url_file is not None:
            write_url(url_file, url, settings)
        print(url, file=out, flush=True)
        if not is_loopback(host):
            print(f"armcal web: listening on {host}, not only on this machine: anyone who can reach "
                  f"port {sock.getsockname()[1]} and has the token can capture", file=err, flush=True)
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on",
                                timeout_graceful_shutdown=1, server_header=False)
        uvicorn.Server(config).run(sockets=[sock])
    finally:
        sock.close()
        if url_file is not None:
            remove_url(url_file)
    return 0
