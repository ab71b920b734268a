"""The daemon under load: many viewers, one operator capturing.

Run: ``python3 benchmarks/bench_daemon_load.py [--clients 50 200] [--subscribers 10]
[--captures 30] [--seconds 90]`` (about a minute per client count; not part of the test suite).

For each client count, a fresh station: the simulated board (``armcal sim``,
its own process), the daemon (``armcal serve``, its own process) on a new
database, then

- a worker process with N request clients, each asking ``status`` every
  ``--poll-s`` seconds and timing the answer, and ``--subscribers`` clients
  following the reading stream at 5 Hz (a refused or dropped client connects
  again after a second, as a console would);
- this process as the operator: one capture client that moves the simulated
  arm to the next hole of a capture plan (through the simulator's control
  socket), waits until the daemon reads it there, and captures it, in a loop.

Both loops end by count and by time (``--captures``, ``--seconds``); every
socket is a Unix socket on this machine.  Before the load, one client alone
asks ``status`` ``--baseline`` times: the baseline the loaded figures are
divided by.

Captures are then checked against the database: *stored* (answered stored and
in the database as tagged), *lost* (answered stored, not in the database),
*duplicated* (a location in the database more often than it was stored, or a
pose not confirmed to anyone), *starved* (no answer, the connection dropped,
or refused because no settled reading came in time although the arm was
still). Goal: status p99 at most 250 ms at 50 clients with 0 captures lost,
duplicated or starved.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
from _bench import add_smoke, print_machine, print_table

from calibrate.errors import ArmcalError, CaptureRefused
from calibrate.simulate import capture_plan
from calibrate.station import StationConfig
from daq.service.ipc import DaemonClient

GOAL_P99_S = 0.250
START_TIMEOUT_S = 30.0
RECONNECT_S = 1.0
WARMUP_S = 5.0  # the viewers' connections are made in the first seconds


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def wait_answering(sock: Path, proc: subprocess.Popen, what: str) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        if proc.poll() is not None:
            raise SystemExit(f"{what} exited at start ({proc.returncode})")
        try:
            with DaemonClient(sock, timeout_s=2.0) as client:
                client.request("status")
            return
        except ArmcalError:
            if time.monotonic() > deadline:
                raise SystemExit(f"{what} did not answer within {START_TIMEOUT_S:g} s") from None
            time.sleep(0.1)


def control(path: Path, **request) -> dict:
    """One request to the simulator's control socket."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10.0)
        s.connect(str(path))
        s.sendall((json.dumps(request) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)


# ---------------------------------------------------------------- the viewers (worker process)


def run_viewers(sock: Path, clients: int, subscribers: int, poll_s: float, stop_file: Path,
                max_s: float) -> dict:
    """N status pollers and M subscribers until ``stop_file`` exists (or ``max_s``); their figures."""
    stop = threading.Event()
    lock = threading.Lock()
    started = time.perf_counter()
    fig: dict = {"latencies_s": [], "at_s": [], "status_errors": 0, "connect_refused": 0, "dropped": 0, "events": 0,
                 "why": {}}

    def count(key: str, n: int = 1) -> None:
        with lock:
            fig[key] += n

    def poller(k: int) -> None:
        stop.wait(k * poll_s / max(1, clients))  # spread the first requests over one period
        while not stop.is_set():
            try:
                with DaemonClient(sock, timeout_s=10.0) as client:
                    while not stop.is_set():
                        t0 = time.perf_counter()
                        client.request("status")
                        with lock:
                            fig["latencies_s"].append(time.perf_counter() - t0)
                            fig["at_s"].append(t0 - started)
                        stop.wait(poll_s)
            except ArmcalError as err:
                count("connect_refused" if "already serves" in str(err) else "status_errors")
                with lock:
                    why = f"{type(err).__name__}: {str(err)[:70]}"
                    fig["why"][why] = fig["why"].get(why, 0) + 1
                stop.wait(RECONNECT_S)
            except OSError:
                count("dropped")
                stop.wait(RECONNECT_S)

    def subscriber() -> None:
        while not stop.is_set():
            try:
                with DaemonClient(sock, timeout_s=5.0) as client:
                    for _event in client.subscribe(rate_hz=5):
                        count("events")
                        if stop.is_set():
                            break
            except (ArmcalError, OSError):
                count("dropped")
                stop.wait(RECONNECT_S)

    threads = [threading.Thread(target=poller, args=(k,), daemon=True) for k in range(clients)]
    threads += [threading.Thread(target=subscriber, daemon=True) for _ in range(subscribers)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + max_s
    while not stop_file.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    stop.set()
    for t in threads:
        t.join(timeout=15.0)
    return fig


# ---------------------------------------------------------------- the operator (this process)


def run_captures(sock: Path, ctl: Path, plan: list, max_s: float) -> dict:
    """Capture the plan's poses one after another; each outcome by kind."""
    out = {"asked": 0, "stored_replies": [], "starved": 0, "refused_other": [], "capture_s": []}
    deadline = time.monotonic() + max_s
    client: DaemonClient | None = None
    for hole, height, elbow in plan:
        if time.monotonic() > deadline:
            break
        moved = control(ctl, cmd="pose", hole=hole, height_mm=height, elbow=elbow)
        if not moved.get("ok"):
            raise SystemExit(f"the simulator refused pose {hole} {height} {elbow}: {moved.get('error')}")
        want = [int(c) for c in moved["counts"]]
        out["asked"] += 1
        t0 = time.perf_counter()
        try:
            if client is None:
                client = DaemonClient(sock, timeout_s=30.0)
                client.connect()
            # the daemon reads the arm at the new hole before the capture is asked
            while [int(c) for c in client.request("latest")["reading"]["counts"]] != want:
                if time.monotonic() > deadline:
                    raise TimeoutError("the daemon never read the new pose")
                time.sleep(0.02)
            r = client.request("capture", timeout_s=30.0, hole=hole, height_mm=height, elbow=elbow,
                               settle_timeout_s=10.0)
            out["stored_replies"].append({"id": r["pose"]["id"], "hole": hole, "height_mm": height,
                                          "elbow": elbow})
            out["capture_s"].append(time.perf_counter() - t0)
        except CaptureRefused as err:
            if (err.detail or {}).get("reason") == "not_settled":
                out["starved"] += 1
            else:
                out["refused_other"].append(str(err))
        except (ArmcalError, OSError, TimeoutError):  # no answer: dropped, evicted or timed out
            out["starved"] += 1
            if client is not None:
                client.close()
            client = None
    if client is not None:
        client.close()
    return out


def check_database(db: Path, stored: list[dict]) -> dict:
    from daq.store.storage import open_store

    with open_store(db, create=False) as store:
        poses = store.poses.rows(include_excluded=True, purpose=None)
    by_id = {p.id: p for p in poses}
    lost = sum(1 for s in stored if s["id"] not in by_id or by_id[s["id"]].hole != s["hole"])
    confirmed = {s["id"] for s in stored}
    tags: dict[tuple, int] = {}
    for p in poses:
        tags[(p.hole, p.height_mm, p.elbow)] = tags.get((p.hole, p.height_mm, p.elbow), 0) + 1
    duplicated = sum(n - 1 for n in tags.values() if n > 1) + sum(1 for p in poses if p.id not in confirmed)
    return {"in_db": len(poses), "lost": lost, "duplicated": duplicated}


# ---------------------------------------------------------------- one run


def start(cmd: list[str], log: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARMCAL_")}
    with open(log, "wb") as fh:
        return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def one_run(args: argparse.Namespace, clients: int) -> dict:
    station = StationConfig()
    plan = capture_plan(station, args.captures, np.random.default_rng(clients))
    with tempfile.TemporaryDirectory(prefix="armcal-load-") as tmp:
        tmpd = Path(tmp)
        link, ctl, sock, db = tmpd / "enc3", tmpd / "enc3.ctl", tmpd / "run" / "armcal.sock", tmpd / "armcal.sqlite"
        cfg = tmpd / "armcal.toml"
        cfg.write_text("[armcal]\nsettle_s = 0.3\nsettle_timeout_s = 10.0\n")
        py = [sys.executable, "-m", "daq"]
        sim = start([*py, "sim", "--config", str(cfg), "--link", str(link), "--control", str(ctl), "--seed", "3"],
                    tmpd / "sim.log")
        serve = viewers = None
        try:
            deadline = time.monotonic() + START_TIMEOUT_S
            while not (link.exists() and ctl.exists()):
                if sim.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit("armcal sim did not start: " + (tmpd / "sim.log").read_text()[-500:])
                time.sleep(0.05)
            serve = start([*py, "serve", "--config", str(cfg), "--port", str(link), "--db", str(db),
                           "--socket", str(sock), "--operator", "bench"], tmpd / "serve.log")
            wait_answering(sock, serve, "armcal serve")

            with DaemonClient(sock, timeout_s=10.0) as client:  # the baseline: one client alone
                base = []
                for _ in range(args.baseline):
                    t0 = time.perf_counter()
                    client.request("status")
                    base.append(time.perf_counter() - t0)

            stop_file, result_file = tmpd / "stop", tmpd / "viewers.json"
            viewers = subprocess.Popen(
                [sys.executable, __file__, "--worker", str(sock), str(clients), str(args.subscribers),
                 str(args.poll_s), str(stop_file), str(result_file), str(args.seconds + 30.0)])
            time.sleep(min(5.0, 1.0 + clients * args.poll_s / 20))  # the viewers connect
            t0 = time.monotonic()
            caps = run_captures(sock, ctl, plan, args.seconds)
            wall = time.monotonic() - t0
            stop_file.touch()
            viewers.wait(timeout=60)
            fig = json.loads(result_file.read_text())
            st = None
            with DaemonClient(sock, timeout_s=10.0) as client:
                st = client.request("status")
        finally:
            for p in (viewers, serve, sim):
                if p is not None:
                    stop(p)
        db_check = check_database(db, caps["stored_replies"])
    lat = fig["latencies_s"]
    # the steady state: once every viewer is connected (the first WARMUP_S are the burst of connections)
    steady = [v for v, t in zip(lat, fig["at_s"]) if t >= WARMUP_S]
    return {
        "steady_p99_s": percentile(steady, 99), "steady_p50_s": percentile(steady, 50),
        "clients": clients, "subscribers": args.subscribers, "status_requests": len(lat),
        "baseline_p50_s": percentile(base, 50), "baseline_p99_s": percentile(base, 99),
        "p50_s": percentile(lat, 50), "p95_s": percentile(lat, 95), "p99_s": percentile(lat, 99),
        "max_s": max(lat) if lat else float("nan"),
        "status_errors": fig["status_errors"], "connect_refused": fig["connect_refused"],
        "viewer_drops": fig["dropped"], "stream_events": fig["events"],
        "viewer_errors": sorted(fig["why"].items(), key=lambda kv: -kv[1])[:3],
        "captures_asked": caps["asked"], "captures_stored": len(caps["stored_replies"]) - db_check["lost"],
        "captures_lost": db_check["lost"], "captures_duplicated": db_check["duplicated"],
        "captures_starved": caps["starved"], "captures_refused_other": caps["refused_other"],
        "capture_median_s": statistics.median(caps["capture_s"]) if caps["capture_s"] else float("nan"),
        "wall_s": wall, "daemon_dropped_events": (st or {}).get("daemon", {}).get("dropped_events"),
    }


def report(r: dict) -> None:
    ms = lambda v: f"{v * 1e3:.1f}"  # noqa: E731
    print(f"--- {r['clients']} status clients + {r['subscribers']} subscribers, one capture client "
          f"({r['wall_s']:.0f} s, load average {os.getloadavg()[0]:.1f})")
    print(f"status: {r['status_requests']} answered, p50 {ms(r['p50_s'])} ms, p95 {ms(r['p95_s'])} ms, "
          f"p99 {ms(r['p99_s'])} ms, max {ms(r['max_s'])} ms; alone p50 {ms(r['baseline_p50_s'])} ms, "
          f"p99 {ms(r['baseline_p99_s'])} ms (p99 ratio {r['p99_s'] / r['baseline_p99_s']:.1f}x)")
    print(f"  after the first {WARMUP_S:g} s (every viewer connected): p50 {ms(r['steady_p50_s'])} ms, "
          f"p99 {ms(r['steady_p99_s'])} ms")
    print(f"viewers: {r['connect_refused']} connection(s) refused at the client limit, {r['viewer_drops']} dropped, "
          f"{r['status_errors']} other error(s); {r['stream_events']} stream events received")
    for why, n in r["viewer_errors"]:
        print(f"  {n} x {why}")
    print(f"captures: {r['captures_asked']} asked, {r['captures_stored']} stored, {r['captures_lost']} lost, "
          f"{r['captures_duplicated']} duplicated, {r['captures_starved']} starved, "
          f"{len(r['captures_refused_other'])} refused otherwise; median {r['capture_median_s']:.2f} s a capture")
    for why in r["captures_refused_other"][:3]:
        print(f"  refused: {why}")


SUMMARY = ["status clients", "status p50 ms", "p99 ms", "alone p99 ms", "p99 ratio", "captures stored",
           "lost", "duplicated", "starved"]


def summary_row(r: dict) -> list[object]:
    """One run as a row of the summary table."""
    return [r["clients"], f"{r['p50_s'] * 1e3:.1f}", f"{r['p99_s'] * 1e3:.1f}", f"{r['baseline_p99_s'] * 1e3:.1f}",
            f"{r['p99_s'] / r['baseline_p99_s']:.1f}", f"{r['captures_stored']}/{r['captures_asked']}",
            r["captures_lost"], r["captures_duplicated"], r["captures_starved"]]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--worker":
        sock, clients, subs, poll_s, stop_file, result_file, max_s = argv[1:8]
        fig = run_viewers(Path(sock), int(clients), int(subs), float(poll_s), Path(stop_file), float(max_s))
        Path(result_file).write_text(json.dumps(fig))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, nargs="+", default=[50, 200], help="status clients, one run each")
    ap.add_argument("--subscribers", type=int, default=10, help="stream subscribers at 5 Hz (default 10)")
    ap.add_argument("--poll-s", type=float, default=0.2, help="each status client's period (default 0.2 s)")
    ap.add_argument("--captures", type=int, default=30, help="captures a run (default 30)")
    ap.add_argument("--seconds", type=float, default=90.0, help="longest capture loop a run (default 90 s)")
    ap.add_argument("--baseline", type=int, default=200, help="status requests of the lone client (default 200)")
    ap.add_argument("--json", action="store_true", help="also print each run as one JSON line")
    add_smoke(ap)
    args = ap.parse_args(argv)
    if args.smoke:
        args.clients, args.subscribers, args.captures, args.seconds, args.baseline = [2], 1, 1, 20.0, 5
    print_machine()
    ok = True
    summary = []
    for n in args.clients:
        r = one_run(args, n)
        report(r)
        summary.append(summary_row(r))
        if args.json:
            print(json.dumps(r))
        if n <= 50:
            ok &= (r["p99_s"] <= GOAL_P99_S and r["captures_lost"] == 0 and r["captures_duplicated"] == 0
                   and r["captures_starved"] == 0)
    print_table(SUMMARY, summary)
    print("goal (50 clients: status p99 <= 250 ms, 0 captures lost, duplicated or starved): "
          + ("met" if ok else "NOT met"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
