"""The operator's interactive capture session (``armcal capture`` with no hole).

On a terminal the session runs on prompt_toolkit: a two-line toolbar at the
bottom shows, live, the joint angles, the tip (with its uncertainty), the
elbow, the board's health, the pose counts and what the session is doing;
it is redrawn in place and cut to the terminal's width (80 columns are
enough).  The operator rests the tip in a hole and types its tag, ``C7 40``
or ``C7 40 down``; the line has history (up/down arrows) and completes hole
labels and commands (Tab).  Ctrl-C cancels the capture in progress (the
daemon stores nothing) or clears the line; Ctrl-D or ``quit`` ends the
session, which the daemon then records as ended.

Commands: ``undo``, ``list``, ``next``, ``count``, ``force TAG``, ``verify``,
``plan``, ``help``, ``quit``.  In verify mode (``verify``; ``calibrate`` goes
back) the poses are stored as verification poses, which ``armcal verify``
checks and no fit ever uses; the prompt says ``verify>``.

On a pipe it reads one tag or command a line and prints a status line
before each (for scripts and tests).

The live view is its own connection to the daemon, followed on a thread that
subscribes again by itself after a daemon restart or a board replug; the
commands use another connection.

A session has a ``mode`` (``"capture"`` for now) that names what a typed tag
does; other modes can reuse the prompt, the toolbar and the commands.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from typing import TextIO

from calibrate.errors import ArmcalError, CaptureRefused, Refusal, Remedy, TransportError
from calibrate.station import all_holes
from daq.cli.pose_text import describe_pose, duplicate_refusal
from daq.cli.remedies import CLI_REMEDIES
from daq.display import shown
from daq.service.capture import parse_tag
from daq.service.ipc import DaemonClient
from daq.service.replies import (
    BoardEvent,
    ListReply,
    PlanStep,
    Reading,
    ReadingEvent,
    is_stale,
    stale_words,
)
from daq.service.requests import (
    CaptureRequest,
    EndRequest,
    ListRequest,
    NextRequest,
    PlanRequest,
    SessionRequest,
    UndoRequest,
    checked,
)
from daq.settings import Settings, default_operator

HELP = """\
  C7 40          capture: the tip rests in hole C7, plate at 40 mm (elbow read from the arm)
  C7 40 down     the same, saying the elbow (refused if the arm is the other way)
  force C7 40    store it even though it does not match (recorded as forced), or repeat a pose
  undo           take back the last pose of this session (kept in the database, excluded)
  list           the poses of this session
  next           the poses to take next (planned from every pose of the station)
  count          how many poses are stored, and whether a calibration is possible yet
  verify         verify mode: the next poses are verification poses (never used by a fit)
  calibrate      back to calibration poses
  plan           the verification plan: which holes, heights and elbows are left to take
  help           this text
  quit           end the session (also Ctrl-D); Ctrl-C cancels a capture or clears the line"""

COMMANDS = ("undo", "list", "next", "count", "force", "verify", "calibrate", "plan", "help", "quit")
RESUBSCRIBE_S = 3.0  # no event for this long: subscribe again


@dataclass(frozen=True)
class Received:
    """A streamed reading and when it reached this process (``time.monotonic()`` seconds)."""

    reading: Reading
    received_s: float

    def age_s(self, now_s: float) -> float:
        """How old the reading is now: its age when the daemon sent it plus the time since it came."""
        return self.reading.age_s + max(0.0, now_s - self.received_s)


def live_lines(latest: Received | None, now_s: float | None = None, fresh_s: float = 0.5) -> tuple[str, str]:
    """The live view: (arm line, board line) for the last reading received (or its absence).

    A reading older than the station's freshness limit (the daemon's
    ``fresh_limit_s``, else ``fresh_s``) is shown as STALE with its age, never
    as the arm's angles and tip.
    """
    now = time.monotonic() if now_s is None else now_s
    if latest is None:
        return "angles -- waiting for readings", "board: waiting for readings"
    reading, age = latest.reading, latest.age_s(now)
    if reading.stale or is_stale(age, reading.fresh_limit_s or fresh_s):
        return f"angles -- {stale_words(age)}", f"board: no reading for {age:.0f} s (unplugged or reset?)"
    a, tip = reading.angles_deg, reading.tip_m
    if a is None or tip is None:
        bad = [f"joint {j + 1} {r or 'invalid'}" for j, (v, r) in enumerate(zip(reading.valid, reading.reasons)) if not v]
        return "angles --", "board: " + ", ".join(bad) + f", reading {age:.2f} s old"
    t = [v * 1000.0 for v in tip]
    u = reading.tip_u_mm
    unc = f" ±{u:.1f}" if u is not None else ""  # k = 1: calibration (or prior) and quantisation
    warn = "  MAGNET MOVING" if any(reading.warnings) else ""
    arm = (f"angles {a[0]:7.2f} {a[1]:7.2f} {a[2]:7.2f} deg  tip {t[0]:+7.1f} {t[1]:+7.1f} {t[2]:+6.1f} mm{unc}  "
           f"{reading.elbow}{warn}")
    return arm, f"board ok, reading {age:.2f} s old"


def cut(text: str, width: int) -> str:
    """``text`` cut to ``width`` columns (one left free so the terminal never wraps)."""
    width = max(10, width - 1)
    return text if len(text) <= width else text[: width - 1] + "…"


class CaptureSession:
    """One interactive session.

    Parameters
    ----------
    settings : Settings
        Socket path and the settle timeout.
    operator : str, optional
        Recorded with the capture session the daemon starts for it.
    temperature_c : float, optional
        The temperature at the arm (°C), recorded with the session (default:
        the station's configured one).
    stdin, stdout : file
        The terminal (or pipe).
    mode : str
        What a typed tag does (``"capture"``).
    """

    def __init__(self, settings: Settings, operator: str | None, stdin: TextIO, stdout: TextIO,
                 mode: str = "capture", temperature_c: float | None = None):
        self.settings = settings
        self.operator = operator
        self.temperature_c = temperature_c
        self.mode = mode
        self.stdin = stdin
        self.out = stdout
        self.client = DaemonClient(settings.socket)
        self.latest: Received | None = None
        self.board_note = ""
        self.tty = stdin.isatty() and stdout.isatty()
        self.session_poses = 0
        self.total_poses = 0
        self.session_id: int | None = None
        self.lost = False
        self.doing = ""  # what the session is doing, for the toolbar
        self.stop = threading.Event()
        self._follower: threading.Thread | None = None
        self._stream: DaemonClient | None = None
        self._capture: threading.Thread | None = None
        self._say_lock = threading.Lock()
        self.purpose = "calibration"

    # ------------------------------------------------------------- output

    def say(self, text: str, block: bool = False) -> None:
        """Print ``text`` as one line with control characters shown escaped (a ``block`` keeps its lines)."""
        lines = text.rstrip("\n").split("\n") if block else [text.rstrip("\n")]
        with self._say_lock:
            self.out.write("\n".join(shown(line, 2000) for line in lines) + "\n")
            self.out.flush()

    def toolbar_lines(self, width: int) -> list[str]:
        arm, board = live_lines(self.latest, fresh_s=self.settings.reading_fresh_s)
        if self.board_note and board.startswith("board: no reading"):
            board += f"; {self.board_note}"
        # while a capture runs the counts cannot change: what it is doing takes their place
        second = f"{board} | " + (self.doing or f"{self.session_poses} in session, {self.total_poses} stored")
        return [cut(shown(arm, 400), width), cut(shown(second, 400), width)]

    def _toolbar(self) -> str:
        from prompt_toolkit.application import get_app

        try:
            width = get_app().output.get_size().columns
        except Exception:  # noqa: BLE001 - no terminal size (no app, a pipe): the toolbar still draws
            width = 80
        return "\n".join(self.toolbar_lines(width))

    def prompt(self) -> str:
        mode = " verify" if self.purpose == "verification" else ""
        return f"{self.session_poses} pose(s){mode} >"

    # ------------------------------------------------------------ the stream

    def _follow(self) -> None:
        """Follow the reading stream; subscribe again after any loss (daemon restart, board replug)."""
        while not self.stop.is_set():
            stream = DaemonClient(self.settings.socket, timeout_s=RESUBSCRIBE_S)
            self._stream = stream
            try:
                stream.connect()
                for event in stream.subscribe(rate_hz=5):
                    if self.stop.is_set():
                        break
                    if isinstance(event, ReadingEvent):
                        self.latest = Received(event.data, time.monotonic())
                        self.board_note = ""
                    elif isinstance(event, BoardEvent):
                        self.board_note = f"board {event.kind}"
            except (ArmcalError, OSError) as err:  # daemon gone or restarting: subscribe again
                self.board_note = f"live view lost ({err})"
            finally:
                stream.close()
            if not self.stop.is_set():
                self.board_note = self.board_note or "reconnecting the live view"
                self.stop.wait(0.5)

    def start_live(self) -> None:
        if self._follower is None or not self._follower.is_alive():
            self._follower = threading.Thread(target=self._follow, name="armcal-live", daemon=True)
            self._follower.start()

    def stop_live(self) -> None:
        self.stop.set()
        stream = self._stream
        if stream is not None:
            try:
                if stream._sock is not None:
                    import socket

                    stream._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._follower is not None:
            self._follower.join(timeout=RESUBSCRIBE_S + 2.0)

    # ------------------------------------------------------------ the daemon

    def connect(self) -> None:
        """Connect (again), start a capture session for the operator."""
        self.client.close()
        self.client.connect()
        r = self.client.send(checked(SessionRequest, operator=self.operator, temperature_c=self.temperature_c))
        self.lost = False
        self.session_poses = 0
        self.session_id = r.session_id
        try:
            self.total_poses = self.client.send(ListRequest(session_id=self.session_id)).pose_count
        except ArmcalError:
            pass
        temp = r.temperature_c
        self.say(f"capture session {r.session_id} (operator {r.operator or 'not given'}, temperature "
                 f"{'not given' if temp is None else f'{temp:g} °C'}); "
                 f"rest the tip in a hole and type its tag, like 'C7 40'; 'help' for commands")
        if r.temperature_warning:
            self.say(f"warning: {r.temperature_warning}: the certificate will say so")

    def same_daemon_again(self) -> bool:
        """Reconnect after the daemon closed this (idle) connection; True when the same daemon still
        holds this session, so the command can be sent again as it never arrived."""
        before = self.client.greeting
        self.client.close()
        try:
            greeting = self.client.connect()
        except ArmcalError:
            return False
        return before is not None and greeting.pid == before.pid and greeting.session_id == self.session_id

    def end(self) -> None:
        """Tell the daemon this session is over (it records the end)."""
        if self.session_id is None or self.lost:
            return
        try:
            self.client.send(EndRequest(session_id=self.session_id))
        except ArmcalError:
            pass

    # ------------------------------------------------------------ commands

    def handle(self, line: str, retried: bool = False) -> bool:
        """Do one command; False when the session should end."""
        words = line.split()
        if not words:
            return True
        cmd = words[0].lower()
        try:
            if cmd in ("quit", "exit", "q"):
                return False
            if cmd in ("help", "?", "h"):
                self.say(HELP, block=True)
                return True
            if cmd == "verify" and len(words) == 1:
                self.purpose = "verification"
                self.say("verify mode: poses are stored as verification poses (never used by a fit); "
                         "'plan' lists what to take, 'calibrate' goes back")
                return True
            if cmd == "calibrate" and len(words) == 1:
                self.purpose = "calibration"
                self.say("calibration mode: poses are stored for calibration")
                return True
            if self.lost:
                self.connect()
            if cmd == "undo":
                undone = self.client.send(UndoRequest(session_id=self.session_id))
                p = undone.pose
                self.session_poses, self.total_poses = undone.session_poses, undone.pose_count
                at_mm = "-" if p.height_mm is None else f"{p.height_mm:g}"
                self.say(f"undone pose {p.id}: {p.hole} at {at_mm} mm, elbow {p.elbow} "
                         f"(kept in the database, excluded); {undone.session_poses} in this session")
            elif cmd == "list":
                self.show_list()
            elif cmd == "next":
                self.show_next()
            elif cmd == "plan":
                plan = self.client.send(PlanRequest(session_id=self.session_id))
                left, total = plan.remaining, len(plan.plan)
                self.say(f"verification plan: {total - len(left)} of {total} poses taken in this session"
                         + ("; type 'verify' first" if self.purpose != "verification" and left else ""))
                by_location: dict[tuple[str, float], list[PlanStep]] = {}
                for s in left:  # one line a location: the plan fits on the screen
                    by_location.setdefault((s.hole, s.height_mm), []).append(s)
                for (hole, height), steps in by_location.items():
                    elbows = " and ".join(s.elbow for s in steps)
                    self.say(f"  {hole:<4}{height:>3g} mm  elbow {elbows:<11}  {steps[0].why}")
            elif cmd in ("count", "status"):
                listed = self.client.send(ListRequest(session_id=self.session_id))
                self.session_poses, self.total_poses = listed.session_poses, listed.pose_count
                self.say(self.count_text(listed))
            else:
                force = cmd == "force"
                self.capture(" ".join(words[1:]) if force else line, force)
        except CaptureRefused as err:
            tag = " ".join(words[1:]) if cmd == "force" else line.strip()
            if err.refusal is Refusal.CANCELLED:
                self.say(f"cancelled {tag}: nothing stored")
            else:
                remedies = {**CLI_REMEDIES, Remedy.FORCE: f"type 'force {tag}' to store it anyway"}
                text = (duplicate_refusal(err, f"type 'force {tag}'") if err.refusal is Refusal.DUPLICATE
                        else err.worded(remedies))
                self.say("REFUSED: " + text)
        except TransportError as err:
            if not retried and not self.lost and self.same_daemon_again():
                return self.handle(line, retried=True)  # an idle connection the daemon closed: the session goes on
            self.lost = True
            self.say(f"error: {err}; the next command reconnects (a new capture session)")
        except ArmcalError as err:
            self.say(f"error: {err}")
        return True

    @staticmethod
    def count_text(r: ListReply) -> str:
        possible = "a calibration is possible" if r.calibration_possible else r.calibration_reason
        return f"{r.session_poses} pose(s) in this session, {r.pose_count} stored in all; {possible}"

    def show_list(self) -> None:
        r = self.client.send(ListRequest(session_id=self.session_id))
        self.session_poses, self.total_poses = r.session_poses, r.pose_count
        if not r.poses:
            self.say("no pose in this session yet")
        for p in r.poses:
            mark = " (undone)" if p.excluded else (" (forced)" if p.forced else "")
            if p.purpose == "verification":
                mark += " verification"
            height = "-" if p.height_mm is None else f"{p.height_mm:g}"
            self.say(f"  pose {p.id:>5}  {p.hole or '-':<4} {height:>4} mm  elbow {p.elbow or '-':<5} "
                     f"counts {' '.join(map(str, p.counts))}{mark}")
        self.say(self.count_text(r))

    def show_next(self) -> None:
        self.doing = "planning..."
        try:
            r = self.client.send(NextRequest(n=5), timeout_s=60.0)
        finally:
            self.doing = ""
        worst = "-" if r.current_max_u_mm is None else f"{r.current_max_u_mm:.2f}"
        self.say(f"take next ({r.n_taken} pose(s) at this station; worst tip uncertainty {worst} mm):")
        for s in r.plan:
            note = "" if s.pays else "  (pays little)"
            self.say(f"  {s.hole:<4} {s.height_mm:>2g} {s.elbow:<5} -> {s.predicted_max_u_mm:.2f} mm{note}")
        self.say(r.advice)

    def capture(self, text: str, force: bool) -> None:
        hole, height, elbow = parse_tag(text)
        self.say(f"capturing {hole} at {height:g} mm: hold the tip still in the hole...")
        self.doing = f"capturing {hole} {height:g}: hold still (^C cancels)"
        try:
            req = checked(CaptureRequest, hole=hole, height_mm=height, elbow=elbow, force=force,
                          operator=self.operator, purpose=self.purpose)
            r = self.client.send(req, timeout_s=self.settings.settle_timeout_s + 15.0)
        finally:
            self.doing = ""
        if r.session_id != self.session_id:  # another client started a session meanwhile
            self.say(f"another client started a session since; yours goes on as capture session "
                     f"{r.session_id} (operator {self.operator or 'not given'})")
            self.session_id = r.session_id
        self.session_poses, self.total_poses = r.session_poses, r.pose_count
        self.say(describe_pose(r))

    # ------------------------------------------------------------ the loops

    def run(self) -> int:
        self.connect()
        self.start_live()
        try:
            return self._loop_prompt() if self.tty else self._loop_lines()
        finally:
            self.end()
            self.stop_live()
            self.client.close()

    def _loop_lines(self) -> int:
        while True:
            arm, board = live_lines(self.latest, fresh_s=self.settings.reading_fresh_s)
            self.say(f"[{arm} | {board}] {self.prompt()}")
            line = self.stdin.readline()
            if not line or not self.handle(line.strip()):
                self.say("session ended")
                return 0

    def _busy(self) -> bool:
        return self._capture is not None and self._capture.is_alive()

    def _wait_capture(self) -> None:
        """Wait for the capture thread to end (the daemon's settle timeout and a margin at most)."""
        if self._capture is not None:
            self._capture.join(timeout=self.settings.settle_timeout_s + 20.0)

    def cancel(self) -> None:
        """Ctrl-C during a capture: ask the daemon to cancel it."""
        if self._busy():
            self.doing = "cancelling..."
            self.client.send_cancel()

    def _loop_prompt(self) -> int:
        from prompt_toolkit import PromptSession
        from prompt_toolkit.completion import WordCompleter
        from prompt_toolkit.history import InMemoryHistory
        from prompt_toolkit.key_binding import KeyBindings
        from prompt_toolkit.patch_stdout import patch_stdout

        plate = self.settings.station.plate
        labels = [h.label for h in all_holes(plate, plate.heights_mm[0])]
        words = [*COMMANDS, *labels, *(f"{h:g}" for h in plate.heights_mm), "up", "down"]
        keys = KeyBindings()

        @keys.add("c-c", eager=True)
        def _(event):  # cancel the capture in progress, else clear the line
            if self._busy():
                self.cancel()
            else:
                event.app.current_buffer.reset()

        session: PromptSession[str] = PromptSession(
            history=InMemoryHistory(), completer=WordCompleter(words, ignore_case=True, match_middle=False),
            complete_while_typing=False, key_bindings=keys, bottom_toolbar=self._toolbar,
            refresh_interval=0.25,
        )
        terminal = self.out
        with patch_stdout(raw=True):
            self.out = sys.stdout  # the proxy that prints above the prompt and the toolbar
            while True:
                try:
                    line = session.prompt(lambda: "verify> " if self.purpose == "verification" else f"{self.mode}> ").strip()
                except EOFError:  # Ctrl-D
                    break
                except KeyboardInterrupt:
                    continue
                if not line:
                    continue
                if self._busy():
                    if line.split()[0].lower() in ("quit", "exit", "q"):
                        self.cancel()
                        self._wait_capture()
                        break
                    self.say("a capture is in progress: wait for it, or Ctrl-C to cancel it")
                    continue
                words = line.split()
                if words[0].lower() in ("quit", "exit", "q"):
                    break
                first = words[0].lower()
                if (first in COMMANDS or first in ("?", "h", "status", "exit")) and first != "force":
                    try:
                        self.handle(line)
                    except KeyboardInterrupt:
                        self.say("interrupted")
                    continue
                # a capture runs on its own thread: the prompt and the toolbar stay live, Ctrl-C cancels it
                self._capture = threading.Thread(target=self.handle, args=(line,), name="armcal-capture", daemon=True)
                self._capture.start()
            if self._busy():
                self.cancel()
                self._wait_capture()
        self.out = terminal
        self.say("session ended")
        return 0


def run_session(settings: Settings, operator: str | None = None, verify: bool = False,
                temperature_c: float | None = None) -> int:
    """Run the interactive session on this process's terminal (in verify mode with ``verify``)."""
    operator = operator or default_operator()
    session = CaptureSession(settings, operator, sys.stdin, sys.stdout, temperature_c=temperature_c)
    if verify:
        session.purpose = "verification"
    return session.run()

