"""The console's server within bounds: connections, time-outs, bodies, ids, errors, hosts, signals.

The rules are pure functions and ASGI middleware, driven here without a
socket (requests handed to the app as ASGI messages); one in-process server
on loopback takes the slowloris crowd and each stop signal, so no process
is started and nothing is timed.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import resource
import signal
import socket
import threading
import urllib.request

import pytest

from daq.settings import Settings
from daq.web.app import make_app
from daq.web.grants import GrantBook, Identity
from daq.web.guard import Bounded, ConnectionTable, HostCheck, Limits, connection_cap, host_of
from daq.web.security import same_site_path
from daq.web.server import ConsoleOptions, serve

TOKEN = "t" * 43
HOSTS = (frozenset({"127.0.0.1", "localhost", "[::1]"}), 8470)


def request(app, method: str = "GET", path: str = "/", headers: dict | None = None,
            chunks: list[bytes] | None = None, receive=None) -> tuple[int, dict, bytes]:
    """One request handed to an ASGI app; its status, headers and body."""
    hdrs = {"host": "127.0.0.1:8470", "x-armcal-token": TOKEN, **(headers or {})}
    raw_path, _, query = path.partition("?")
    scope = {"type": "http", "method": method, "path": raw_path, "raw_path": raw_path.encode(),
             "query_string": query.encode(), "headers": [(k.encode(), v.encode()) for k, v in hdrs.items()],
             "http_version": "1.1", "scheme": "http", "server": ("127.0.0.1", 8470),
             "client": ("127.0.0.1", 5555), "root_path": "", "asgi": {"version": "3.0"}, "state": {}}
    chunks = chunks or [b""]
    messages = [{"type": "http.request", "body": c, "more_body": i < len(chunks) - 1} for i, c in enumerate(chunks)]
    out: list[dict] = []

    async def default_receive():
        if messages:
            return messages.pop(0)
        await asyncio.Event().wait()  # then nothing more, as a client that waits for the answer

    async def send(message):
        out.append(message)

    async def run():
        await app(scope, receive or default_receive, send)

    # a thread of its own: Playwright's sync API (the browser tests, in this process too) keeps a loop running here
    failed: list[BaseException] = []
    worker = threading.Thread(target=lambda: _run_catching(run, failed))
    worker.start()
    worker.join(timeout=60)
    if failed:
        raise failed[0]
    start = next(m for m in out if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in out if m["type"] == "http.response.body")
    return start["status"], {k.decode(): v.decode() for k, v in start.get("headers", [])}, body


def _run_catching(coro_fn, failed: list[BaseException]) -> None:
    try:
        asyncio.run(coro_fn())
    except BaseException as err:  # noqa: BLE001 - handed back to the test's thread
        failed.append(err)


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bounds")
    book = GrantBook(tmp / "web-tokens.json", Identity("ana"), TOKEN)
    return make_app(Settings(db=tmp / "none.sqlite", socket=tmp / "none.sock"), book,
                    limits=Limits(body_timeout_s=0.05), hosts=HOSTS)


def error_of(status_body: tuple[int, dict, bytes]) -> tuple[int, str]:
    status, headers, body = status_body
    assert headers["content-type"] == "application/json" and body.count(b"\n") <= 1, body
    return status, json.loads(body)["error"]["message"]


# ------------------------------------------------------------------ the connection table (pure)

def test_a_full_table_closes_the_longest_idle_never_a_busy_one():
    table = ConnectionTable(cap=3)
    assert table.opened("a", 0.0) == [] and table.opened("b", 1.0) == [] and table.opened("c", 2.0) == []
    table.busy("a")  # a request in progress: never closed for room
    assert table.opened("d", 3.0) == ["b"]
    table.closed("b")
    table.busy("c")
    table.busy("d")
    assert table.opened("e", 4.0) == ["e"]  # nothing idle to close: the newcomer goes
    table.closed("e")
    table.idle("c", 5.0)  # between two keep-alive requests
    assert table.opened("f", 6.0) == ["c"]


def test_a_thousand_idle_sockets_leave_room_for_the_next_request():
    table = ConnectionTable(cap=64)
    for i in range(1100):  # each closes the longest idle one once the table is full
        for victim in table.opened(i, float(i)):
            table.closed(victim)
    assert len(table) == 64
    assert table.opened("request", 2000.0) == [1100 - 64]  # the newcomer is admitted
    table.busy("request")
    assert not table.overdue("request", 9999.0, 10.0)


def test_the_head_time_out_counts_from_the_opening_not_from_the_last_byte():
    table = ConnectionTable(cap=8)
    table.opened("slow", 100.0)
    assert not table.overdue("slow", 109.9, 10.0) and table.overdue("slow", 110.0, 10.0)
    table.busy("slow")
    assert not table.overdue("slow", 500.0, 10.0)


@pytest.mark.parametrize("wanted, nofile, cap", [(256, 1024, 256), (256, 100, 36), (256, 20, 1), (8, 10**6, 8)])
def test_the_connection_cap_stays_below_the_descriptor_limit(wanted, nofile, cap):
    assert connection_cap(wanted, nofile) == cap


# ------------------------------------------------------------------ hosts and redirects

@pytest.mark.parametrize("value, parsed", [
    ("127.0.0.1:8470", ("127.0.0.1", 8470)), ("LOCALHOST:8470", ("localhost", 8470)),
    ("[::1]:8470", ("[::1]", 8470)), ("example.org", ("example.org", None)), ("a:b", None),
    ("[::1]x", None), (":80", None), ("h:٨٠", None)])
def test_a_host_header_is_read_strictly(value, parsed):
    assert host_of(value) == parsed


def test_only_the_consoles_own_names_and_port_are_served(app):
    for host in ("evil.example:8470", "127.0.0.1:8471", "127.0.0.1", "attacker.example"):
        status, message = error_of(request(app, path="/api/station", headers={"host": host}))
        assert status == 421 and "Host" in message, host
    check = HostCheck(app, *HOSTS)
    assert not check.allowed([(b"host", b"127.0.0.1:8470"), (b"host", b"evil.example:8470")])
    assert request(app, path="/api/station")[0] == 200


@pytest.mark.parametrize("path, location", [
    ("//evil.example/x", "/evil.example/x"), ("/\\evil.example", "/evil.example"),
    ("/lab", "/lab"), ("/a b", "/a%20b")])
def test_the_printed_url_never_redirects_off_the_console(path, location):
    assert same_site_path(path) == location


def test_the_token_redirect_of_a_double_slash_path_stays_here(app):
    status, headers, _ = request(app, path=f"//evil.example/x?token={TOKEN}", headers={"x-armcal-token": ""})
    assert status == 303 and headers["location"] == "/evil.example/x"


# ------------------------------------------------------------------ bodies, ids, errors

def test_a_body_past_the_limit_is_refused_by_its_length_and_by_what_comes(app):
    status, message = error_of(request(app, "POST", "/api/capture", headers={"content-length": str(300 << 20)}))
    assert status == 413 and "larger than 65536 bytes" in message
    status, message = error_of(request(app, "POST", "/api/capture", chunks=[b"x" * 40_000, b"x" * 40_000]))
    assert status == 413
    status, _ = error_of(request(app, "POST", "/api/capture", headers={"content-length": "1e9"}))
    assert status == 400


def test_a_body_that_never_comes_is_a_408(app):
    async def never():
        await asyncio.Event().wait()

    status, message = error_of(request(app, "POST", "/api/cancel", receive=never))
    assert status == 408 and "did not arrive" in message


@pytest.mark.parametrize("path", [f"/api/poses/{2**63}/exclude", f"/api/poses/{10**30}/include",
                                  "/api/poses/0/exclude"])
def test_an_id_past_what_sqlite_stores_names_nothing(app, path):
    status, message = error_of(request(app, "POST", path, chunks=[b'{"reason": "x"}']))
    assert status == 404 and message.startswith("no pose with id")


@pytest.mark.parametrize("path", [f"/certificate/{2**64}", f"/api/poses?session={2**63}"])
def test_an_id_past_what_sqlite_stores_is_a_404_on_reads_too(app, path):
    assert error_of(request(app, path=path))[0] == 404


@pytest.mark.parametrize("path", ["/api/capture", "/api/cancel", "/api/poses/1/exclude"])
def test_deeply_nested_json_is_one_400(app, path):
    status, message = error_of(request(app, "POST", path, chunks=[b"[" * 30_000 + b"]" * 30_000]))
    assert status == 400 and "\n" not in message


def test_no_such_page_or_method_is_json(app):
    assert error_of(request(app, path="/nothing-here")) == (404, "no such page")
    assert error_of(request(app, path="/api/capture"))[0] == 405
    assert error_of(request(app, path="/static/nothing.js"))[0] == 404


def test_whatever_a_request_raises_is_one_json_500_and_one_log_line(caplog):
    async def broken(scope, receive, send):
        raise ZeroDivisionError("a bug")

    with caplog.at_level(logging.ERROR, logger="armcal.web"):
        status, message = error_of(request(Bounded(broken, Limits()), path="/api/x"))
    assert status == 500 and "bug" not in message
    assert [(r.levelno, r.exc_info) for r in caplog.records] == [(logging.ERROR, None)]
    assert "ZeroDivisionError: a bug" in caplog.records[0].getMessage()


# ------------------------------------------------------------------ a real server on loopback

def _crowd_then_stop(port: int, sig: int, crowd: int, result: dict) -> None:
    """Open ``crowd`` idle sockets, then one valid request, then send ``sig`` to this process."""
    idle: list[socket.socket] = []
    try:
        for _ in range(crowd):
            s = socket.socket()
            s.setblocking(False)
            s.connect_ex(("127.0.0.1", port))
            idle.append(s)
        req = urllib.request.Request(f"http://127.0.0.1:{port}/api/station", headers={"x-armcal-token": TOKEN})
        with urllib.request.urlopen(req, timeout=30) as resp:
            result["status"] = resp.status
    except OSError as err:
        result["error"] = repr(err)
    finally:
        for s in idle:
            s.close()
        signal.pthread_kill(threading.main_thread().ident, sig)


@pytest.fixture(scope="module")
def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.timeout(60)
@pytest.mark.parametrize("sig, crowd", [(signal.SIGHUP, 256), (signal.SIGTERM, 0), (signal.SIGINT, 0)])
def test_each_stop_signal_ends_it_cleanly_and_a_crowd_never_locks_a_request_out(tmp_path, free_port, caplog,
                                                                                  sig, crowd):
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    needed = 2 * crowd + 256  # the crowd's sockets on both ends, at most, and the rest
    if soft < needed and (hard == resource.RLIM_INFINITY or hard >= needed):
        resource.setrlimit(resource.RLIMIT_NOFILE, (needed, hard))
    elif soft < needed:
        pytest.skip(f"the descriptor limit ({hard}) is below the {needed} this test needs")
    url_file = tmp_path / "run" / "url"
    out = io.StringIO()
    result: dict = {}
    port = free_port if sig == signal.SIGHUP else 0
    settings = Settings(db=tmp_path / "none.sqlite", socket=tmp_path / "none.sock")

    def wait_then_go() -> None:
        for _ in range(3000):
            if out.getvalue().endswith("\n"):
                break
            threading.Event().wait(0.01)
        bound = int(out.getvalue().split(":")[2].split("/")[0])
        assert url_file.exists() and url_file.stat().st_mode & 0o077 == 0
        _crowd_then_stop(bound, sig, crowd, result)

    helper = threading.Thread(target=wait_then_go, daemon=True)
    helper.start()
    try:
        with caplog.at_level(logging.WARNING):
            code = serve(settings, ConsoleOptions(port=port, token=TOKEN, url_file=url_file,
                                                  limits=Limits(max_connections=64)), out, io.StringIO())
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    helper.join(timeout=30)
    assert code == 0 and not url_file.exists()
    assert result == {"status": 200}
    assert not [r for r in caplog.records if r.exc_info or "Traceback" in r.getMessage()]
    assert len(caplog.records) <= 2, [r.getMessage() for r in caplog.records]


@pytest.mark.timeout(30)
def test_the_head_timer_closes_a_silent_socket(tmp_path):
    """A socket that sends nothing is closed once the head time-out passes (a wait on its end, not a clock)."""
    out = io.StringIO()
    settings = Settings(db=tmp_path / "none.sqlite", socket=tmp_path / "none.sock")
    closed: dict = {}

    def go() -> None:
        while not out.getvalue().endswith("\n"):
            threading.Event().wait(0.01)
        port = int(out.getvalue().split(":")[2].split("/")[0])
        with socket.create_connection(("127.0.0.1", port), timeout=20) as s:
            s.sendall(b"GET / HTTP/1.1\r\nHo")  # and then nothing more
            closed["eof"] = s.recv(1) == b""
        signal.pthread_kill(threading.main_thread().ident, signal.SIGTERM)

    t = threading.Thread(target=go, daemon=True)
    t.start()
    assert serve(settings, ConsoleOptions(port=0, token=TOKEN, limits=Limits(header_timeout_s=0.2)),
                 out, io.StringIO()) == 0
    t.join(timeout=10)
    assert closed == {"eof": True}

