"""JSON-lines control interface of the simulated board, over a Unix socket.

One request a line, one reply a line, UTF-8 JSON objects::

    {"cmd": "status"}
    {"cmd": "pose", "hole": "C7", "height_mm": 40, "elbow": "up"}
    {"cmd": "angles", "deg": [10.0, -20.0, 90.0]}
    {"cmd": "fault", "kind": "unplug", "seconds": 2}
    {"cmd": "fault", "kind": "encoder_status", "joint": 1, "flag": "lin", "count": 10}
    {"cmd": "rates", "spec": "bitflip=0.01,garbage=0.01"}
    {"cmd": "sent", "start": 0, "limit": 1000}
    {"cmd": "encoder", "joint": 2, "fields": {"field": "weak", "flicker_fraction": 0.2}}

Every reply has ``"ok"``; a failed request gets ``{"ok": false, "error": "..."}``.
The server is a single thread multiplexing its clients with ``selectors``.
"""

from __future__ import annotations

import json
import os
import selectors
import socket
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from armcal.errors import ArmcalError, InputError, TransportError
from firmware_sim.faults import Fault, parse_fault_rates

if TYPE_CHECKING:  # the client's side (send, armcal sim-ctl) loads no numerics
    import numpy as np

    from firmware_sim.encoders import EncoderImperfections
    from firmware_sim.engine import SentSample

MAX_LINE_BYTES = 65536


class ControlledBoard(Protocol):
    """What the control protocol drives: :class:`firmware_sim.board.SimulatedBoard`, which
    starts this server (so this module names the board's interface, not the board)."""

    @property
    def counts(self) -> tuple[int, int, int]: ...
    @property
    def true_tip_m(self) -> np.ndarray: ...
    @property
    def stats(self) -> dict[str, int]: ...
    @property
    def sent_count(self) -> int: ...
    def status(self) -> dict[str, Any]: ...
    def sent_since(self, index: int, limit: int | None = None) -> tuple[int, list[SentSample]]: ...
    def set_pose(self, hole: str, height_mm: float, elbow: str) -> np.ndarray: ...
    def set_joint_angles_deg(self, angles_deg: tuple[float, float, float]) -> np.ndarray: ...
    def set_seat(self, position: str, end: str, elbow: str, length_mm: float) -> np.ndarray: ...
    def set_fault_rates(self, rates: Mapping[Fault, float] | Mapping[str, float],
                        jitter_counts: int | None = None) -> None: ...
    def inject(self, fault: Fault | str, **params: Any) -> None: ...
    @property
    def encoders(self) -> tuple[EncoderImperfections, ...]: ...
    def set_encoders(self, encoders: Sequence[EncoderImperfections]) -> None: ...


def handle_request(board: ControlledBoard, request: Any) -> dict[str, Any]:
    """Carry out one control request on ``board``; the reply as a dict."""
    try:
        if not isinstance(request, dict) or "cmd" not in request:
            raise InputError('a request is a JSON object with a "cmd" field')
        req = dict(request)
        cmd = req.pop("cmd")
        if cmd == "status":
            return {"ok": True, **board.status()}
        if cmd == "pose":
            try:
                hole, height, elbow = req["hole"], req["height_mm"], req.get("elbow", "up")
            except KeyError as err:
                raise InputError(f"pose needs {err.args[0]!r}") from err
            angles = board.set_pose(str(hole), float(height), str(elbow))
            return {"ok": True, "angles_deg": angles.tolist(), "counts": list(board.counts),
                    "true_tip_m": board.true_tip_m.tolist()}
        if cmd == "seat":
            try:
                position, end, length = req["position"], req["end"], req["length_mm"]
            except KeyError as err:
                raise InputError(f"seat needs {err.args[0]!r}") from err
            angles = board.set_seat(str(position), str(end), str(req.get("elbow", "up")), float(length))
            return {"ok": True, "angles_deg": angles.tolist(), "counts": list(board.counts),
                    "true_tip_m": board.true_tip_m.tolist()}
        if cmd == "angles":
            deg = req.get("deg")
            if not isinstance(deg, list) or len(deg) != 3:
                raise InputError('angles needs "deg": three numbers (degrees)')
            from calibrate.kinematics import float3

            angles = board.set_joint_angles_deg(float3(deg))
            return {"ok": True, "angles_deg": angles.tolist(), "counts": list(board.counts),
                    "true_tip_m": board.true_tip_m.tolist()}
        if cmd == "fault":
            kind = req.pop("kind", None)
            if kind is None:
                raise InputError('fault needs "kind"')
            board.inject(kind, **req)
            return {"ok": True, "stats": board.stats}
        if cmd == "rates":
            rates, jitter = parse_fault_rates(str(req.get("spec", "")))
            board.set_fault_rates(rates, jitter_counts=jitter)
            return {"ok": True, "rates": board.status()["rates"]}
        if cmd == "sent":
            first, entries = board.sent_since(int(req.get("start", 0)), int(req.get("limit", 1000)))
            rows = [
                {"seq": s.seq, "t_us": s.t_us, "flags": s.flags, "words": list(s.words),
                 "intact": s.intact, "fault": s.fault}
                for s in entries
            ]
            return {"ok": True, "total": board.sent_count, "start": first, "samples": rows}
        if cmd == "encoder":
            return {"ok": True, "encoders": _set_encoder(board, req.get("joint"), req.get("fields"))}
        raise InputError(f"unknown command {cmd!r} (status, pose, seat, angles, fault, rates, sent, encoder)")
    except (ArmcalError, ValueError, TypeError) as err:
        return {"ok": False, "error": str(err)}


def _set_encoder(board: ControlledBoard, joint: Any, fields: Any) -> list[dict[str, Any]]:
    """One encoder's imperfections (``joint`` 1..3): ``fields`` over the ones it has; all three, as JSON."""
    from firmware_sim.encoders import checked_encoder

    if joint not in (1, 2, 3) or isinstance(joint, bool):
        raise InputError('encoder needs "joint": 1, 2 or 3')
    if not isinstance(fields, dict):
        raise InputError('encoder needs "fields": an object of EncoderImperfections fields')
    encoders = list(board.encoders)
    encoders[joint - 1] = checked_encoder({**encoders[joint - 1].model_dump(), **fields}, f"encoder {joint}")
    board.set_encoders(encoders)
    return [e.model_dump(mode="json") for e in board.encoders]


class ControlServer:
    """Serves :func:`handle_request` on a Unix socket, one thread for all clients."""

    def __init__(self, board: ControlledBoard, path: str | Path) -> None:
        self.board = board
        self.path = Path(path)
        self._sel = selectors.DefaultSelector()
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._listener: socket.socket | None = None
        self._wake_r, self._wake_w = socket.socketpair()

    def start(self) -> None:
        """Bind the socket (replacing a stale one) and start serving."""
        if self.path.exists():
            if not self.path.is_socket():
                raise InputError(f"control path {self.path} exists and is not a socket")
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(str(self.path))
                probe.close()
                raise InputError(f"control socket {self.path} is in use by another simulator")
            except OSError:
                probe.close()
                self.path.unlink()
        lst = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            lst.bind(str(self.path))
        except OSError as err:
            lst.close()
            raise InputError(f"cannot create control socket {self.path}: {err.strerror}") from err
        lst.listen(8)
        lst.setblocking(False)
        self._listener = lst
        self._sel.register(lst, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._serve, name="sim-control", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop serving, close every connection and remove the socket file."""
        self._stopping = True
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        for key in list(self._sel.get_map().values()):
            key.fileobj.close()  # type: ignore[union-attr]
        self._sel.close()
        self._wake_w.close()
        if self._listener is not None:
            try:
                os.unlink(self.path)
            except OSError:
                pass
            self._listener = None

    def _serve(self) -> None:
        buffers: dict[socket.socket, bytearray] = {}
        while not self._stopping:
            for key, _ in self._sel.select(timeout=1.0):
                if key.data == "wake":
                    return
                if key.data == "listen":
                    if self._listener is None:
                        continue
                    try:
                        conn, _addr = self._listener.accept()
                    except OSError:
                        continue
                    conn.setblocking(False)
                    buffers[conn] = bytearray()
                    self._sel.register(conn, selectors.EVENT_READ, "client")
                    continue
                client = key.fileobj
                if not isinstance(client, socket.socket):
                    continue
                try:
                    chunk = client.recv(4096)
                except BlockingIOError:
                    continue
                except OSError:
                    chunk = b""
                buf = buffers[client]
                buf += chunk
                while b"\n" in buf:
                    line, _, rest = bytes(buf).partition(b"\n")
                    buf[:] = rest
                    self._reply(client, line)
                if not chunk or len(buf) > MAX_LINE_BYTES:
                    self._sel.unregister(client)
                    client.close()
                    del buffers[client]

    def _reply(self, conn: socket.socket, line: bytes) -> None:
        if not line.strip():
            return
        try:
            request = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            reply: dict[str, Any] = {"ok": False, "error": f"request is not JSON: {err}"}
        else:
            reply = handle_request(self.board, request)
        data = (json.dumps(reply) + "\n").encode()
        conn.setblocking(True)
        conn.settimeout(5.0)
        try:
            conn.sendall(data)
        except OSError:
            pass
        finally:
            conn.setblocking(False)


def send(sock_path: str | Path, request: dict[str, Any], timeout_s: float = 10.0) -> dict[str, Any]:
    """Send one request to a simulator's control socket and return its reply.

    Parameters
    ----------
    sock_path : str or Path
        The control socket (``armcal sim --control``).
    request : dict
        For example ``{"cmd": "pose", "hole": "C7", "height_mm": 40, "elbow": "up"}``.
    timeout_s : float
        How long to wait for the reply.

    Returns
    -------
    dict
        The reply; ``reply["ok"]`` is False with ``reply["error"]`` when the
        simulator refused the request.

    Raises
    ------
    TransportError
        The socket cannot be reached or the simulator does not answer.
    """
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        sock.connect(str(sock_path))
        sock.sendall((json.dumps(request) + "\n").encode())
        buf = bytearray()
        while b"\n" not in buf:
            chunk = sock.recv(65536)
            if not chunk:
                raise TransportError(f"simulator at {sock_path} closed the connection without replying")
            buf += chunk
    except FileNotFoundError as err:
        raise TransportError(f"no simulator control socket at {sock_path}") from err
    except TimeoutError as err:
        raise TransportError(f"simulator at {sock_path} did not reply within {timeout_s:g} s") from err
    except OSError as err:
        raise TransportError(f"cannot reach the simulator at {sock_path}: {err.strerror or err}") from err
    finally:
        sock.close()
    try:
        return json.loads(bytes(buf).partition(b"\n")[0])
    except json.JSONDecodeError as err:
        raise TransportError(f"simulator at {sock_path} sent a reply that is not JSON") from err
