"""``armcal board check``: read a live board for a few seconds and say what each encoder needs.

The reading is the driver's (:class:`daq.board.driver.BoardDriver`: the same
port, session and checks as the daemon's); what the readings show and the
verdict are :mod:`daq.board.check`'s, a pure function of the counts; this
module opens, reads, prints.  Exit 0 when the board is ready (warnings are
said, not blocking), 1 when a fault must be fixed first; a port that cannot be
opened or a board that does not answer is one error line and the error's code
(6, 7, 5).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import TYPE_CHECKING, Any

from calibrate.errors import InputError
from daq.cli.options import positive_arg
from daq.numbers import parse_float, parse_int

if TYPE_CHECKING:
    from daq.board.check import CheckStats, EncoderStats, Verdict
    from daq.board.driver import BoardDriver
    from daq.enc3.codec import Info

MAX_CHECK_S = 3600.0
_READ_POLL_S = 0.1


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    board = sub.add_parser(
        "board",
        parents=[common],
        help="bring-up of a real ENC3 board: armcal board check",
        description="Tools for the station builder's ENC3 board (docs/hardware.md).",
    )
    act = board.add_subparsers(dest="action", metavar="ACTION")
    act.required = True
    p = act.add_parser(
        "check",
        parents=[common],
        help="read the board with the arm held still and say what each encoder needs",
        description=(
            "Stream the board for --seconds with the arm held still and report, per encoder, the valid "
            "fraction, the share of samples with each status bit (parity error, OCF 0, COF, LIN, MagINC, "
            "MagDEC), the count's noise at rest (counts RMS) and, for the link, the achieved rate and the "
            "frames lost; then a verdict in words. Exit 0: ready (warnings are said, not blocking); "
            "1: a fault to fix first; 5, 6, 7: not an ENC3 board, no port, no answer."
        ),
    )
    p.add_argument("--port", metavar="PORT",
                   help="device path or pyserial URL, e.g. /dev/ttyACM0 or /dev/serial/by-id/usb-...-if00 "
                        "(default: $ARMCAL_PORT or the config)")
    p.add_argument("--seconds", type=positive_arg(parse_float), default=10.0, metavar="S",
                   help=f"how long to read, at most {MAX_CHECK_S:g} (default 10)")
    p.add_argument("--rate", type=positive_arg(parse_int), metavar="HZ",
                   help="samples per second asked of the board (default: $ARMCAL_RATE_HZ or the config's "
                        "rate_hz, 100); the verdict judges the capture's settle window at this rate")
    p.add_argument("--baud", type=positive_arg(parse_int), metavar="B",
                   help="link baud rate (default 115200; a USB board ignores it)")
    p.add_argument("--json", action="store_true",
                   help="one JSON document (with a format field) instead of the report")
    p.set_defaults(func=run_board_check)


def _read(drv: BoardDriver, seconds: float) -> list:
    drv.start()
    got = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        r = drv.get(timeout_s=min(_READ_POLL_S, left))
        if r is not None:
            got.append(r)
    return got


def run_board_check(args: argparse.Namespace) -> int:
    """``armcal board check``: read, judge, print; the verdict's exit code.

    Raises
    ------
    InputError
        No port configured, or a rate the board does not promise.
    TransportError, BoardTimeout, ProtocolError
        The port cannot be opened, the board does not answer, or it is not an ENC3 board.
    """
    from calibrate.errors import ArmcalError
    from daq.board.check import CheckRules, CheckTally, LinkCounters, judge
    from daq.board.driver import BoardDriver, LinkSettings
    from daq.settings import load_settings

    if args.seconds > MAX_CHECK_S:
        raise InputError(f"--seconds {args.seconds:g} is more than {MAX_CHECK_S:g}")
    settings = load_settings(args.config, port=args.port, baud=args.baud, rate_hz=args.rate)
    if not settings.port:
        raise InputError("no board port: give --port, set ARMCAL_PORT, or 'port' in the config "
                         "('armcal ports' lists the boards)")
    drv = BoardDriver(settings.port, link=LinkSettings(rate_hz=settings.rate_hz), baud=settings.baud)
    info = drv.open()
    try:
        readings = _read(drv, args.seconds)
        try:
            drv.stop()
        except ArmcalError:
            pass  # what was read is judged; a board that then fails to stop shows in its counters
    finally:
        drv.close()
    st = drv.stats
    link = LinkCounters(lost_frames=st.lost_samples, crc_errors=st.crc_errors, board_resets=st.board_resets,
                        disconnects=st.disconnects)
    stats = CheckTally().add_all(readings).stats(link)
    rules = CheckRules(rate_hz=settings.rate_hz, settle_s=settings.settle_s,
                       settle_tolerance_counts=settings.settle_tolerance_counts)
    verdict = judge(stats, rules)
    if args.json:
        print(json.dumps(check_document(info, settings.port, args.seconds, stats, verdict)))
    else:
        print("\n".join(check_report(info, settings.port, args.seconds, stats, verdict)))
    return verdict.exit_code


_RATES = (("parity_error", "parity_errors"), ("ocf_0", "ocf_0"), ("cof", "cof"), ("lin", "lin"),
          ("mag_inc", "mag_inc"), ("mag_dec", "mag_dec"), ("magnet_range", "magnet_range"))


def _encoder_record(e: EncoderStats, verdict: Verdict) -> dict[str, Any]:
    found = verdict.about(e.encoder)
    return {
        "encoder": e.encoder,
        "samples": e.samples,
        "valid_fraction": e.share(e.valid),
        "rates": {key: e.share(getattr(e, name)) for key, name in _RATES},
        "noise_counts_rms": e.noise_counts_rms,
        "spread_counts": e.spread_counts,
        "verdict": verdict.level_of(e.encoder).word,
        "findings": [{"level": f.level.word, "code": f.code.value, "words": f.words} for f in found],
    }


def check_document(info: Info, port: str, seconds: float, stats: CheckStats, verdict: Verdict) -> dict[str, Any]:
    """What ``armcal board check --json`` prints (``format`` :data:`daq.board.check.CHECK_FORMAT`)."""
    from daq.board.check import CHECK_FORMAT

    return {
        "format": CHECK_FORMAT,
        "port": port,
        "board": {"serial": info.serial, "firmware": info.firmware, "max_rate_hz": info.max_rate_hz},
        "seconds": seconds,
        "link": {
            "samples": stats.samples,
            "achieved_rate_hz": stats.achieved_rate_hz,
            "lost_frames": stats.link.lost_frames,
            "crc_errors": stats.link.crc_errors,
            "board_resets": stats.link.board_resets,
            "disconnects": stats.link.disconnects,
            "findings": [{"level": f.level.word, "code": f.code.value, "words": f.words} for f in verdict.about(None)],
        },
        "encoders": [_encoder_record(e, verdict) for e in stats.encoders],
        "verdict": verdict.level.word,
        "exit_code": verdict.exit_code,
    }


def _pct(share: float) -> str:
    return f"{share * 100:.3g} %"


def check_report(info: Info, port: str, seconds: float, stats: CheckStats, verdict: Verdict) -> list[str]:
    """The report's lines: the board, the link, each encoder's figures, every finding, the verdict."""
    from daq.board.check import Level
    from daq.display import shown

    rate = "-" if stats.achieved_rate_hz is None else f"{stats.achieved_rate_hz:.1f} Hz"
    lines = [
        f"board {shown(info.serial, 40)} firmware {info.firmware} on {shown(port, 300)}, read for {seconds:g} s",
        f"link: {stats.samples} samples at {rate}, {stats.link.lost_frames} lost, {stats.link.crc_errors} CRC "
        f"errors, {stats.link.board_resets} resets",
    ]
    for e in stats.encoders:
        noise = "-" if e.noise_counts_rms is None else f"{e.noise_counts_rms:.2f} counts RMS (spread {e.spread_counts})"
        lines.append(
            f"encoder {e.encoder}: valid {_pct(e.share(e.valid))}  parity {_pct(e.share(e.parity_errors))}  "
            f"OCF=0 {_pct(e.share(e.ocf_0))}  COF {_pct(e.share(e.cof))}  LIN {_pct(e.share(e.lin))}  "
            f"MagINC {_pct(e.share(e.mag_inc))}  MagDEC {_pct(e.share(e.mag_dec))}  noise {noise}")
    lines.append("")
    for f in verdict.findings:
        subject = "board" if f.encoder is None else f"encoder {f.encoder}"
        lines.append(f"{f.level.word.upper():5}  {subject}: {f.words}")
    what = {Level.OK: "ready", Level.WARN: "ready, with the warnings above",
            Level.FAULT: "not ready: fix what is marked FAULT, then check again"}[verdict.level]
    lines.append(f"verdict: {verdict.level.word}: {what} (exit {verdict.exit_code})")
    return lines
