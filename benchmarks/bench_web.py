"""Benchmark of the web console: its CPU, its update rate with many pages, the sample-to-page latency.

Run:  python3 benchmarks/bench_web.py [--seconds 10] [--pages 20]

A simulated board streams at 100 Hz with the arm moving (every joint swings
slowly, so every reading is new), the daemon runs in this process, and
``armcal web --port 0`` runs as a subprocess, as on a station.  Pages are
Server-Sent Event clients on threads of this process, each reading
``/api/events`` as a browser does.  For each phase the benchmark prints:

* the web process's CPU, % of one core (its user + system time from
  /proc over the wall time of the phase);
* the reading events each page received a second (lowest and median page);
* the latency from the daemon receiving a sample (the reading's
  ``host_monotonic_s``) to a page receiving it (both on this machine's
  monotonic clock), p50 and p95;

for the baseline (the console running, no page open), one page, and
``--pages`` pages at once; then the time from an unplug of the board to the
page's "board gone", and from the replug to "board ok".

Targets: one page at most 5 % of one core, ``--pages`` pages each at least
10 updates a second, an unplug shown within 2 s.
"""

from __future__ import annotations

import argparse
import http.client
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _bench import add_smoke, print_machine, table  # noqa: E402

from daq.service.daemon import Daemon  # noqa: E402
from daq.settings import Settings  # noqa: E402
from firmware_sim.api import BoardSpec  # noqa: E402
from firmware_sim.board import SimulatedBoard  # noqa: E402
from firmware_sim.faults import Fault  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


class Page(threading.Thread):
    """One page: follows /api/events and keeps when each reading came and how late."""

    def __init__(self, host: str, port: int, token: str, stop: threading.Event):
        super().__init__(daemon=True)
        self.host, self.port, self.token, self.stop_event = host, port, token, stop
        self.arrivals: list[float] = []
        self.latencies_s: list[float] = []
        self.boards: list[tuple[float, str]] = []
        self.counting = False
        self.ready = threading.Event()

    def run(self) -> None:
        conn = http.client.HTTPConnection(self.host, self.port, timeout=5)
        conn.request("GET", "/api/events", headers={"x-armcal-token": self.token})
        resp = conn.getresponse()
        assert resp.status == 200, resp.status
        self.ready.set()
        event = None
        while not self.stop_event.is_set():
            try:
                line = resp.fp.readline()
            except TimeoutError:
                continue
            if not line:
                break
            now = time.monotonic()
            text = line.decode().rstrip("\n")
            if text.startswith("event: "):
                event = text[7:]
            elif text.startswith("data: "):
                data = json.loads(text[6:])
                if event == "reading" and self.counting:
                    self.arrivals.append(now)
                    self.latencies_s.append(now - float(data["host_monotonic_s"]))
                elif event == "board":
                    self.boards.append((now, data["state"]))
        conn.close()


def percentile(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    v = sorted(values)
    return v[min(len(v) - 1, round(q / 100 * (len(v) - 1)))]


COLUMNS = ["phase", "pages", "cpu %", "Hz min", "Hz median", "p50 ms", "p95 ms"]


def phase(name: str, pid: int, pages: list[Page], seconds: float) -> dict:
    for p in pages:
        p.arrivals.clear()
        p.latencies_s.clear()
        p.counting = True
    c0, t0 = cpu_s(pid), time.monotonic()
    time.sleep(seconds)
    c1, t1 = cpu_s(pid), time.monotonic()
    for p in pages:
        p.counting = False
    wall = t1 - t0
    rates = sorted(len(p.arrivals) / wall for p in pages)
    lat = [x for p in pages for x in p.latencies_s]
    row = {"phase": name, "cpu_pct": 100 * (c1 - c0) / wall, "pages": len(pages),
           "rate_min": rates[0] if rates else math.nan, "rate_median": percentile(rates, 50),
           "p50_ms": 1000 * percentile(lat, 50), "p95_ms": 1000 * percentile(lat, 95)}
    row["cells"] = [name, row["pages"], f"{row['cpu_pct']:.1f}", f"{row['rate_min']:.1f}",
                    f"{row['rate_median']:.1f}", f"{row['p50_ms']:.1f}", f"{row['p95_ms']:.1f}"]
    return row


def swing(t: float) -> tuple[float, float, float]:
    """The arm moving slowly over the plate: every reading differs from the last."""
    return (-4.0 + 6.0 * math.sin(0.5 * t), -15.0 + 4.0 * math.sin(0.37 * t), 120.0 + 5.0 * math.sin(0.29 * t))


def first_line(proc: subprocess.Popen) -> str:
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    if not line.startswith("http"):
        raise SystemExit(f"armcal web did not start: {line!r}")
    return line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each phase (default 10)")
    ap.add_argument("--pages", type=int, default=20, help="pages of the crowded phase (default 20)")
    add_smoke(ap)
    args = ap.parse_args(argv)
    follow_s, unplug_s = (2.0, 3.0) if not args.smoke else (0.5, 1.0)
    if args.smoke:
        args.seconds, args.pages = 0.5, 2
    print_machine()
    tmp = Path(tempfile.mkdtemp(prefix="armcal-bench-web-"))
    board = SimulatedBoard(BoardSpec(seed=1), link=str(tmp / "enc3"))
    board.start()
    settings = Settings(db=tmp / "armcal.sqlite", socket=tmp / "run" / "armcal.sock", port=board.link, rate_hz=100)
    daemon = Daemon(settings, operator="bench")
    daemon.start()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARMCAL_")}
    env["ARMCAL_SYSTEM_CONFIG"] = str(tmp / "none.toml")
    proc = subprocess.Popen([sys.executable, "-m", "daq", "web", "--socket", str(settings.socket), "--db",
                             str(settings.db), "--port", "0"], stdout=subprocess.PIPE, text=True, env=env,
                            cwd=ROOT)
    stop = threading.Event()
    try:
        url = first_line(proc)
        base, token = url.split("/?token=")
        host, port = base.removeprefix("http://").rsplit(":", 1)
        board.set_motion(swing)
        time.sleep(follow_s)  # the console follows the stream
        baseline = phase("no page", proc.pid, [], args.seconds)
        one = [Page(host, int(port), token, stop)]
        one[0].start()
        one[0].ready.wait(10)
        single = phase("one page", proc.pid, one, args.seconds)
        crowd = one + [Page(host, int(port), token, stop) for _ in range(args.pages - 1)]
        for p in crowd[1:]:
            p.start()
        for p in crowd:
            p.ready.wait(10)
        many = phase(f"{args.pages} pages", proc.pid, crowd, args.seconds)
        print(table(COLUMNS, [r["cells"] for r in (baseline, single, many)]), flush=True)
        print(f"one page costs {single['cpu_pct'] - baseline['cpu_pct']:.1f} % of a core over the idle console; "
              f"{args.pages} pages cost {many['cpu_pct'] / max(single['cpu_pct'], 1e-9):.1f}x one page")
        # an unplug, as the first page sees it
        watcher = one[0]
        board.set_motion(None)
        time.sleep(follow_s / 2)
        t_unplug = time.monotonic()
        board.inject(Fault.UNPLUG, seconds=unplug_s)
        gone = next_state(watcher, "gone", t_unplug, 10.0)
        t_back = t_unplug + unplug_s
        ok = next_state(watcher, "ok", t_back, 15.0)
        print(f"unplug -> 'board gone' on the page: {gone:.2f} s; replug -> 'board ok': {ok:.2f} s")
        targets = [single["cpu_pct"] <= 5.0, many["rate_min"] >= 10.0, gone <= 2.0]
        print("targets: one page <= 5 % of a core, every page >= 10 Hz with "
              f"{args.pages} pages, unplug shown within 2 s: {'met' if all(targets) else 'NOT met'}")
        return 0 if all(targets) else 1
    finally:
        stop.set()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=15)
        daemon.close()
        board.stop()
        shutil.rmtree(tmp, ignore_errors=True)  # the database, socket and pty link: nothing left behind


def next_state(page: Page, state: str, since: float, timeout_s: float) -> float:
    """Seconds from ``since`` to the first board event in ``state`` the page got after it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for t, s in list(page.boards):
            if t >= since and s == state:
                return t - since
        time.sleep(0.01)
    return math.inf


if __name__ == "__main__":
    sys.exit(main())
