"""``armcal monitor``: stream an ENC3 board and show every intact SAMPLE.

With ``--jsonl`` one JSON object a line: one per intact SAMPLE frame in
arrival order (``seq``, ``t_us``, ``counts``, ``valid``, ``angles_deg`` with
``null`` where not valid, plus ``flags``, ``words``, ``host_utc``), then one
last ``{"summary": {...}}`` line with the link counters.  Board resets,
unplugs and stalls in between are survived and reported on stderr.  It
stops after ``--count`` samples or ``--duration`` seconds (or Ctrl-C /
SIGTERM), sends STOP and exits 0.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING

from calibrate.errors import ArmcalError, InputError
from daq.cli.options import positive_arg as _positive
from daq.display import shown
from daq.numbers import parse_float, parse_int

if TYPE_CHECKING:
    from calibrate.arm import ArmModel
    from daq.board.driver import BoardDriver, Reading

STATUS_PERIOD_S = 0.1
SUMMARY_KEYS = (
    "samples", "crc_errors", "lost_samples", "invalid_readings", "board_resets", "reconnects",
    "disconnects", "stalls", "overruns", "bad_frames", "dropped_bytes", "magnet_warnings",
    "retries", "seq_discontinuities", "invalid_by_reason",
)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "monitor",
        parents=[common],
        help="stream the ENC3 board and print every intact sample",
        description=(
            "Open the ENC3 board, start streaming and print each intact SAMPLE frame. "
            "Keeps going across board resets, unplugs and stalls; stops after --count "
            "samples or --duration seconds (or Ctrl-C), sends STOP and exits 0. "
            "With --jsonl: one JSON object per sample, then a summary line."
        ),
    )
    p.add_argument("--port", metavar="PORT",
                   help="device path or pyserial URL, e.g. /dev/serial/by-id/usb-...-if00, "
                        "/dev/ttyACM0, socket://host:4000 (default: $ARMCAL_PORT or the config)")
    p.add_argument("--baud", type=_positive(parse_int), metavar="B",
                   help="link baud rate: 115200, 230400, 460800 or 1000000 (default 115200)")
    p.add_argument("--rate", type=_positive(parse_int), metavar="HZ",
                   help="samples per second asked of the board (default: $ARMCAL_RATE_HZ or 100)")
    p.add_argument("--count", type=_positive(parse_int), metavar="N",
                   help="stop after N intact samples")
    p.add_argument("--duration", type=_positive(parse_float), metavar="S",
                   help="stop after S seconds")
    p.add_argument("--jsonl", action="store_true",
                   help="one JSON object per sample, then a {\"summary\": ...} line")
    p.set_defaults(func=run_monitor)


def _summary(drv: BoardDriver, printed: int) -> dict:
    snap = drv.stats.snapshot()
    out = {k: snap[k] for k in SUMMARY_KEYS}
    out["samples"] = printed  # intact SAMPLE frames printed
    out["received"] = snap["samples"]  # including any after --count was reached
    return out


def _fmt_angle(a: float | None) -> str:
    return f"{a:8.3f}" if a is not None else "   —    "


def display_angles_deg(r: Reading, arm: ArmModel) -> list[float | None]:
    """The joint angles of a reading through ``arm`` (deg), None where an encoder word is not valid.

    The board hands out counts; angles belong to the arm model.  ``armcal
    monitor`` shows the station's nominal mounting (``ArmModel.nominal``).
    """
    angles = arm.angles_deg(r.counts)
    return [float(a) if v else None for a, v in zip(angles, r.valid)]


def monitor_record(r: Reading, arm: ArmModel) -> dict:
    """The JSON record ``armcal monitor --jsonl`` prints: the reading and its display angles."""
    return {**r.as_record(), "angles_deg": display_angles_deg(r, arm)}


def _human_line(r: Reading, arm: ArmModel) -> str:
    angles = " ".join(_fmt_angle(a) for a in display_angles_deg(r, arm))
    counts = " ".join(f"{c:4d}" for c in r.counts)
    flags = "".join("✓" if v else "✗" for v in r.valid)
    extra = " OVERRUN" if r.overrun else ""
    bad = ", ".join(f"enc{i}:{why}" for i, why in enumerate(r.reasons) if why)
    return (f"seq {r.seq:5d}  t {r.t_us / 1e6:11.6f} s  counts {counts}  "
            f"angles_deg {angles}  {flags}{extra}{'  ' + bad if bad else ''}")


def _status_line(r: Reading | None, drv: BoardDriver, arm: ArmModel) -> str:
    st = drv.stats
    head = _human_line(r, arm) if r is not None else "waiting for samples"
    link = "ok" if drv.connected else "GONE"
    return (f"{head}  | link {link}  n {st.samples}  crc {st.crc_errors}  "
            f"lost {st.lost_samples}  invalid {st.invalid_readings}  "
            f"resets {st.board_resets}  reconnects {st.reconnects}")


def run_monitor(args: argparse.Namespace) -> int:
    """``armcal monitor``: stream until --count / --duration / a signal, send STOP, return 0.

    Raises
    ------
    InputError
        No port configured, or a rate the board does not promise.
    TransportError, BoardTimeout, ProtocolError
        The port cannot be opened, or the board does not answer IDENT / START,
        or is not an ENC3 v1 board (the CLI prints one line and exits 6, 7, 5).
    """
    from calibrate.arm import ArmModel
    from daq.board.driver import BoardDriver, LinkSettings
    from daq.board.events import LinkEvent
    from daq.settings import load_settings

    settings = load_settings(args.config, port=args.port, baud=args.baud, rate_hz=args.rate)
    if not settings.port:
        raise InputError("no board port: give --port, set ARMCAL_PORT, or 'port' in the config")
    err = sys.stderr
    out = sys.stdout
    live = not args.jsonl and out.isatty()

    def on_event(event: LinkEvent) -> None:
        kind, detail = event.kind, event.detail()
        text = {
            "boot": f"board reset ({detail.get('reason')}): restarting the stream",
            "disconnected": f"board gone from {detail.get('port')} ({detail.get('reason')}): "
                            "waiting for it to come back",
            "stall": f"no frame for {detail.get('seconds')} s: reopening the port",
            "reconnected": f"board back on {detail.get('port')}: streaming again",
            "port_refused": f"cannot reopen {detail.get('port')}: {detail.get('reason')} (still trying)",
            "wrong_board": f"a different board answered at {detail.get('port')}: serial {detail.get('serial')}, "
                           f"expected {detail.get('expected')}; not reading it (still trying)",
        }.get(kind, f"{kind}: {detail}")
        text = shown(text, 1000)  # a port name or a board's serial may hold control characters
        lead = "\n" if live else ""
        print(f"{lead}armcal monitor: {text}", file=err, flush=True)

    drv = BoardDriver(settings.port, link=LinkSettings(rate_hz=settings.rate_hz), baud=settings.baud, on_event=on_event)
    printer = _Printer(args, out, live, drv, ArmModel.nominal(settings.station))
    stop_now = threading.Event()
    old_term = signal.signal(signal.SIGTERM, lambda *_: stop_now.set())
    try:
        info = drv.open()
        print(f"armcal monitor: board {info.serial} firmware {info.firmware} on {settings.port}, "
              f"{settings.rate_hz} Hz (max {info.max_rate_hz})", file=err, flush=True)
        drv.start()
        _stream(drv, printer, args, stop_now)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, old_term)
        connected_at_end = drv.connected
        try:
            if drv.connected and drv.streaming:
                drv.stop()
                _drain(drv, printer, args)
        except ArmcalError as exc:
            print(f"armcal monitor: could not stop the stream: {exc}", file=err)
        finally:
            drv.close()
    summary = _summary(drv, printer.printed)
    summary["connected_at_end"] = connected_at_end
    if args.jsonl:
        print(json.dumps({"summary": summary}), file=out, flush=True)
    else:
        if live:
            print(file=out)
        print("summary: " + "  ".join(f"{k} {v}" for k, v in summary.items()
                                        if k != "invalid_by_reason"), file=out, flush=True)
    return 0


class _Printer:
    def __init__(self, args, out, live, drv, arm: ArmModel):
        self.args, self.out, self.live, self.drv, self.arm = args, out, live, drv, arm
        self.printed = 0
        self.last: Reading | None = None
        self.last_status = 0.0

    def show(self, r: Reading) -> None:
        self.printed += 1
        self.last = r
        if self.args.jsonl:
            self.out.write(json.dumps(monitor_record(r, self.arm)) + "\n")
        elif not self.live:
            self.out.write(_human_line(r, self.arm) + "\n")
        self.refresh()

    def refresh(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.live and (force or now - self.last_status >= STATUS_PERIOD_S):
            self.last_status = now
            self.out.write("\r\x1b[K" + _status_line(self.last, self.drv, self.arm))
            self.out.flush()


def _stream(drv: BoardDriver, printer: _Printer, args, stop_now: threading.Event) -> None:
    deadline = time.monotonic() + args.duration if args.duration else None
    while not stop_now.is_set():
        if args.count is not None and printer.printed >= args.count:
            break
        wait = 0.1
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            wait = min(wait, left)
        r = drv.get(timeout_s=wait)
        if r is None:
            printer.out.flush()
            printer.refresh(force=True)
            continue
        printer.show(r)


def _drain(drv: BoardDriver, printer: _Printer, args) -> None:
    """Frames the board sent before its STOP ACK: printed unless --count is reached."""
    while args.count is None or printer.printed < args.count:
        r = drv.get(timeout_s=0.05)
        if r is None:
            break
        printer.show(r)
    printer.out.flush()
