"""The driver against a minimal scripted peer: handshake checks, errors, URLs.

The peer speaks just enough ENC3 on a pty (or a TCP socket, for the
``socket://`` URL) to exercise the driver's own decisions: which boards it
accepts, how it fails on a missing or silent port, how it retries a lost
answer.  The full fault matrix runs against the simulated board in
``test_driver_sim.py``.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import pytest

from calibrate.arm import ArmModel
from calibrate.errors import BoardTimeout, InputError, ProtocolError, TransportError
from calibrate.station import StationConfig
from daq.board.driver import BACKOFF_S, BoardDriver, LinkSettings
from daq.cli.board_cmds import display_angles_deg
from daq.enc3.codec import (
    Ack,
    FrameParser,
    FrameType,
    Ident,
    Info,
    Read,
    Sample,
    Start,
    Stop,
    encode_word,
)


class Peer:
    """A scripted board on a file descriptor (pty master or socket)."""

    def __init__(self, fd: int, info: Info | None = None, ignore_first: int = 0,
                 refuse: dict | None = None):
        self.fd = fd
        self.refuse = dict(refuse or {})  # TYPE -> [status, ...] answered instead, in turn
        self.info = info or Info(1, 1, 4, 3, 10, "PEER0001", 500)
        self.ignore_first = ignore_first  # commands not answered (lost answers)
        self.commands: list = []
        self.seq = 0
        self.rate_hz = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _sample(self, streamed: bool) -> bytes:
        s = Sample(self.seq, self.seq * 1000, 1 if streamed else 0,
                   (encode_word(512), encode_word(256), encode_word(self.seq % 1024)))
        self.seq = (self.seq + 1) & 0xFFFF
        return s.encode()

    def _run(self):
        parser = FrameParser()
        next_t = time.monotonic()
        os.set_blocking(self.fd, False)
        while not self._stop.is_set():
            try:
                data = os.read(self.fd, 256)
            except BlockingIOError:
                data = b""
            except OSError:
                return
            out = b""
            for f in parser.feed(data):
                self.commands.append(f)
                if len(self.commands) <= self.ignore_first:
                    continue
                ftype = f.encode()[1]
                if self.refuse.get(ftype):
                    out += Ack(ftype, self.refuse[ftype].pop(0)).encode()
                    continue
                if isinstance(f, Ident):
                    out += self.info.encode()
                elif isinstance(f, Start):
                    self.rate_hz = f.rate_hz
                    out += Ack(FrameType.START, 0).encode()
                    next_t = time.monotonic()
                elif isinstance(f, Stop):
                    self.rate_hz = 0
                    out += Ack(FrameType.STOP, 0).encode()
                elif isinstance(f, Read):
                    out += self._sample(False)
            if self.rate_hz and time.monotonic() >= next_t:
                out += self._sample(True)
                next_t += 1.0 / self.rate_hz
            if out:
                try:
                    os.write(self.fd, out)
                except OSError:
                    return
            time.sleep(0.002)

    def close(self):
        self._stop.set()
        self._thread.join(2)


@pytest.fixture
def pty_peer(request):
    peers = []
    fds = []

    def make(**kw):
        master, slave = os.openpty()
        fds.extend([master, slave])
        peer = Peer(master, **kw)
        peers.append(peer)
        return os.ttyname(slave), peer

    yield make
    for p in peers:
        p.close()
    for fd in fds:
        try:
            os.close(fd)
        except OSError:
            pass


@pytest.mark.timeout(20)
def test_handshake_stream_read_and_stop(pty_peer):
    path, _peer = pty_peer()
    with BoardDriver(path, link=LinkSettings(rate_hz=200)) as drv:
        assert drv.info.serial == "PEER0001" and drv.info.max_rate_hz == 500
        drv.start()
        got = [drv.get(timeout_s=5) for _ in range(20)]
        assert all(r is not None for r in got)
        seqs = [r.seq for r in got]
        assert seqs == list(range(seqs[0], seqs[0] + 20))
        r = got[0]
        assert r.counts[:2] == (512, 256) and r.valid == (True, True, True)
        half = 0.5 * 360 / 1024  # a count reads as the centre of its bin
        angles = display_angles_deg(r, ArmModel.nominal(StationConfig()))
        assert angles[0] == pytest.approx(half) and angles[1] == pytest.approx(-90.0 + half)
        assert r.host_utc.endswith("Z") and r.host_monotonic_s > 0
        drv.stop()
        while drv.get(timeout_s=0.3) is not None:  # frames queued before the ACK
            pass
        one = drv.read_one()
        assert not one.streamed and one.valid == (True, True, True)
        assert drv.stats.lost_samples == 0 and drv.stats.crc_errors == 0


@pytest.mark.timeout(20)
def test_lost_answer_is_retried(pty_peer):
    path, peer = pty_peer(ignore_first=2)
    with BoardDriver(path, link=LinkSettings(ack_timeout_s=0.2, retries=3)) as drv:
        assert drv.info.serial == "PEER0001"
        assert drv.stats.retries == 2
    assert sum(isinstance(c, Ident) for c in peer.commands) == 3


@pytest.mark.timeout(20)
@pytest.mark.parametrize("info", [
    Info(2, 1, 0, 3, 10, "V2BOARD", 500),
    Info(1, 1, 0, 2, 10, "TWOENC", 500),
    Info(1, 1, 0, 3, 12, "TWELVEB", 500),
])
def test_wrong_board_is_a_protocol_error(pty_peer, info):
    path, _ = pty_peer(info=info)
    drv = BoardDriver(path)
    with pytest.raises(ProtocolError, match="protocol"):
        drv.open()
    assert drv._thread is None and drv._ser is None


@pytest.mark.timeout(20)
def test_rate_above_board_max_is_refused_before_sending(pty_peer):
    path, peer = pty_peer()
    with BoardDriver(path) as drv, pytest.raises(InputError, match="500"):
        drv.start(2000)
    assert not any(isinstance(c, Start) for c in peer.commands)


@pytest.mark.timeout(20)
def test_refusals_fail_the_command_and_busy_is_retried(pty_peer):
    path, peer = pty_peer(refuse={FrameType.START: [1], FrameType.READ: [3, 3]})
    with BoardDriver(path, link=LinkSettings(ack_timeout_s=0.2)) as drv:
        with pytest.raises(ProtocolError, match="refused START: bad argument"):
            drv.start(100)
        assert not drv.streaming
        r = drv.read_one()  # answered BUSY twice, then a SAMPLE
        assert not r.streamed
        assert drv.stats.busy_answers == 2
    assert sum(isinstance(c, Read) for c in peer.commands) == 3


@pytest.mark.timeout(20)
def test_silent_port_times_out():
    master, slave = os.openpty()
    try:
        # it gives up (the test's timeout would say if it did not); when is the session's
        # rule, tested on a fake clock in test_board_session.py
        with pytest.raises(BoardTimeout, match="IDENT"):
            BoardDriver(os.ttyname(slave), link=LinkSettings(ack_timeout_s=0.3, retries=2)).open()
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.timeout(20)
def test_missing_port_names_it(tmp_path):
    path = str(tmp_path / "ttyNOPE")
    with pytest.raises(TransportError, match=r"no such port .*ttyNOPE"):
        BoardDriver(path).open()


def test_permission_message_mentions_dialout():
    from daq.board.driver import describe_open_error

    err = PermissionError(13, "Permission denied")
    assert "dialout" in describe_open_error("/dev/ttyACM0", err)


def test_a_busy_port_names_the_daemon_that_usually_holds_it():
    from daq.board.driver import describe_open_error

    said = describe_open_error("/dev/ttyACM0", OSError(16, "Device or resource busy"))
    assert "in use by another program" in said and "systemctl stop armcal" in said


@pytest.mark.timeout(20)
def test_busy_port_is_reported(pty_peer):
    path, _ = pty_peer()
    with BoardDriver(path), pytest.raises(TransportError, match="in use"):
        BoardDriver(path).open()


@pytest.mark.timeout(20)
def test_socket_url_shares_the_code_path():
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    holder = {}

    def accept():
        conn, _ = server.accept()
        holder["conn"] = conn
        holder["peer"] = Peer(conn.fileno())

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    try:
        with BoardDriver(f"socket://127.0.0.1:{port}", link=LinkSettings(rate_hz=100)) as drv:
            drv.start()
            assert drv.get(timeout_s=5) is not None
    finally:
        t.join(2)
        if "peer" in holder:
            holder["peer"].close()
            holder["conn"].close()
        server.close()


@pytest.mark.timeout(20)
def test_loop_url_opens_but_an_echo_is_not_a_board():
    with pytest.raises(BoardTimeout):
        BoardDriver("loop://", link=LinkSettings(ack_timeout_s=0.2, retries=1)).open()


@pytest.mark.timeout(30)
def test_a_pty_number_reused_by_another_terminal_is_never_reopened(tmp_path):
    # The board's pty goes away and its link stays behind (its program was
    # killed); the next pty opened on the machine takes the same number.
    # Reopening the link would configure that terminal and write IDENT to it.
    from support import wait_for

    master, slave = os.openpty()
    tty.setraw(slave)
    device = os.ttyname(slave)
    link = tmp_path / "enc3"
    os.symlink(device, link)
    peer = Peer(master)
    said: list[tuple[str, dict]] = []
    drv = BoardDriver(str(link), link=LinkSettings(ack_timeout_s=0.2, retries=1), on_event=lambda ev: said.append((ev.kind, ev.detail())))
    held: list[int] = []
    try:
        drv.open()
        peer.close()
        os.close(master)
        os.close(slave)
        wait_for(lambda: any(kind == "disconnected" for _, kind, _ in drv.events), 10.0,
                 what="the driver to see the pty go")
        # the driver closed its end before it said so: the number is free now
        other = None
        for _ in range(20):
            m, s = os.openpty()
            held += [m, s]
            if os.ttyname(s) == device:
                other = m
                break
        if other is None:
            pytest.skip(f"{device} was taken by another program before this test could")
        # the reopen loop's backoff runs through every delay, refusing the path each time
        wait_for(lambda: sum(kind == "port_refused" for _, kind, _ in drv.events) > len(BACKOFF_S), 15.0,
                 what="the driver to refuse the reused pty at every delay")
        os.set_blocking(other, False)
        try:
            seen = os.read(other, 4096)
        except BlockingIOError:
            seen = b""
        assert seen == b""
        refusals = [d for _, kind, d in drv.events if kind == "port_refused"]
        assert refusals and "another program's terminal" in refusals[-1]["reason"]
        # recorded at each attempt, said once
        reused = "another program's terminal"
        assert sum(reused in d["reason"] for d in refusals) >= 2
        assert sum(k == "port_refused" and reused in d["reason"] for k, d in said) == 1
        assert not drv.connected
    finally:
        drv.close()
        for fd in held:
            os.close(fd)


def _pty_numbered(device: str, held: list[int]) -> tuple[int, int] | None:
    """A new pty with the number ``device`` had (free again once every descriptor of it closed)."""
    for _ in range(20):
        m, s = os.openpty()
        held += [m, s]
        if os.ttyname(s) == device:
            return m, s
    return None


def _unplug_behind_the_link(drv: BoardDriver, peer: Peer, master: int, slave: int) -> None:
    from support import wait_for

    peer.close()
    os.close(master)
    os.close(slave)
    wait_for(lambda: any(kind == "disconnected" for _, kind, _ in drv.events), 10.0,
             what="the driver to see the pty go")
    time.sleep(0.3)  # the driver closes its end: the number is free


def _recreated_on_the_same_number(where) -> bool:
    """The link's owner restarts: the pty goes, a new one with the same number comes and the link
    is made again; False when another program took the number first (nothing asserted then)."""
    from support import wait_for

    master, slave = os.openpty()
    tty.setraw(slave)
    device = os.ttyname(slave)
    where.mkdir()
    link = where / "enc3"
    os.symlink(device, link)
    peer = Peer(master)
    said: list[tuple[str, dict]] = []
    drv = BoardDriver(str(link), link=LinkSettings(ack_timeout_s=0.2, retries=1), on_event=lambda ev: said.append((ev.kind, ev.detail())))
    held: list[int] = []
    peers: list[Peer] = []
    try:
        drv.open()
        drv.start(100)
        assert drv.get(timeout_s=5) is not None
        _unplug_behind_the_link(drv, peer, master, slave)
        link.unlink()
        time.sleep(0.5)  # the driver tries the missing link a few times meanwhile
        new = _pty_numbered(device, held)
        if new is None:
            return False
        tty.setraw(new[1])
        peers.append(Peer(new[0]))
        os.symlink(device, link)  # the same name, a new link to a new pty
        wait_for(lambda: drv.connected, 10.0, what="the driver to reopen the recreated link")
        while drv.get(timeout_s=0.5) is not None and drv.stats.reconnects == 0:
            pass
        assert drv.get(timeout_s=5) is not None  # streaming again from the new pty
        kinds = [k for k, _ in said]
        assert kinds.count("reconnected") == 1 and "wrong_board" not in kinds
        assert not any("another program's terminal" in d.get("reason", "") for k, d in said)
        missing = [d for k, d in said if k == "port_refused"]
        assert len(missing) == 1 and "no such port" in missing[0]["reason"]  # said once, not per retry
        return True
    finally:
        drv.close()
        for p in peers:
            p.close()
        for fd in held:
            os.close(fd)


#: a child with ptys of its own: a new devpts instance in a mount namespace of its own, where no
#: other program takes a number (exit 97 where that cannot be had)
PRIVATE_PTYS = ["unshare", "--mount", "sh", "-c",
                "mount -t devpts -o newinstance,ptmxmode=0666 devpts /dev/pts && "
                'mount --bind /dev/pts/ptmx /dev/ptmx || exit 97; exec "$0" "$@"']
_IN_PRIVATE = ("import pathlib, sys; from test_driver_peer import _recreated_on_the_same_number as scenario; "
               "sys.exit(0 if scenario(pathlib.Path(sys.argv[1])) else 3)")


@pytest.mark.timeout(60)
def test_a_link_its_owner_recreates_on_a_new_pty_is_reopened_and_its_board_checked(tmp_path):
    # An emulator (or a bridge) outside armcal restarts: its pty closes, the
    # link goes, a new pty opens (the machine hands out the lowest free number,
    # most often the same one) and the link is made again pointing at it. Other
    # programs (the suite's other workers) open ptys too, so the scenario runs
    # where its ptys are its own (as root: a mount namespace with its own
    # devpts); elsewhere it is tried again when another program took the
    # number in the second it was free.
    if shutil.which("unshare") and subprocess.run(["unshare", "--mount", "true"], capture_output=True,
                                                   timeout=10).returncode == 0:
        here = Path(__file__).resolve()
        path = os.pathsep.join(str(p) for p in (here.parent, here.parents[2], here.parents[3]))
        run = subprocess.run([*PRIVATE_PTYS, sys.executable, "-c", _IN_PRIVATE, str(tmp_path / "private")],
                             capture_output=True, text=True, timeout=50, env={**os.environ, "PYTHONPATH": path})
        if run.returncode != 97:
            assert run.returncode == 0, run.stderr[-3000:]
            return
    for attempt in range(3):
        if _recreated_on_the_same_number(tmp_path / f"try{attempt}"):
            return
    pytest.skip("the pty's number was taken by another program before this test could, three times")


@pytest.mark.timeout(40)
def test_a_recreated_link_to_another_board_is_refused_and_said_once(tmp_path):
    from support import wait_for

    master, slave = os.openpty()
    tty.setraw(slave)
    link = tmp_path / "enc3"
    os.symlink(os.ttyname(slave), link)
    peer = Peer(master)
    said: list[tuple[str, dict]] = []
    drv = BoardDriver(str(link), link=LinkSettings(ack_timeout_s=0.2, retries=1), on_event=lambda ev: said.append((ev.kind, ev.detail())))
    m2, s2 = os.openpty()
    tty.setraw(s2)
    other = Peer(m2, info=Info(1, 1, 4, 3, 10, "OTHER002", 500))
    try:
        drv.open()
        _unplug_behind_the_link(drv, peer, master, slave)
        link.unlink()
        os.symlink(os.ttyname(s2), link)
        # three tries answered and judged (the IDENT seen by the other board comes before its verdict)
        wait_for(lambda: sum(isinstance(c, Ident) for c in other.commands) >= 3
                 and sum(kind == "wrong_board" for _, kind, _ in drv.events) >= 3, 15.0,
                 what="the driver to try the other board several times")
        assert not drv.connected
        wrong = [d for k, d in said if k == "wrong_board"]
        assert len(wrong) == 1 and wrong[0]["serial"] == "OTHER002" and wrong[0]["expected"] == "PEER0001"
        assert sum(kind == "wrong_board" for _, kind, _ in drv.events) >= 3  # every attempt is recorded
    finally:
        drv.close()
        other.close()
        os.close(m2)
        os.close(s2)
