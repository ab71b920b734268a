"""Benchmark of the web console's bounds: a slowloris crowd, a huge body, a stop signal.

Run:  python3 benchmarks/bench_web_bounds.py [--crowd 1100] [--nofile 1024]
      python3 benchmarks/bench_web_bounds.py --tree /work/main   # another tree's console, to compare
      python3 benchmarks/bench_web_bounds.py --smoke             # a crowd of 50: a few seconds

``armcal web --port 0`` runs as a subprocess with no daemon behind it (the
bounds hold before the daemon is asked), its descriptor limit set to
``--nofile`` (1,024: a common default).  On loopback only, bounded in count
and time, it measures:

* the time a valid request (``GET /api/station`` with the token) takes with
  no crowd (the baseline, same run) and with ``--crowd`` idle sockets open
  (they connect and send nothing), and the ratio;
* what the console's log holds after the crowd: lines and tracebacks;
* a request announcing a 300 MB body: its status, how many bytes the
  console read before answering, its resident memory after;
* SIGTERM: the exit status and whether the URL file is gone.

It stops by itself: every socket is closed and the process stopped.  The
figures are printed as a markdown table.  Targets (docs/web.md, "Bounds"; exit
1 when one is missed): the valid request answered 200 with the crowd open, no
traceback and no EMFILE in the log, the body answered 413, and SIGTERM exits 0
with the URL file removed.
"""

from __future__ import annotations

import argparse
import os
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _bench import add_smoke, print_machine, print_table

SMOKE_CROWD = 50
CHILD = ("import sys\n"
         "tree = sys.argv.pop(1)\n"
         "if tree:  # that tree's packages, not the installed (editable) ones\n"
         "    sys.meta_path[:] = [f for f in sys.meta_path if 'editable' not in type(f).__name__.lower()]\n"
         "    sys.path.insert(0, tree)\n"
         "from daq.cli import main\n"
         "sys.exit(main())\n")


def start(tmp: Path, nofile: int, log: object, tree: str) -> tuple[subprocess.Popen, str, str, Path]:
    url_file = tmp / "run" / "url"
    env = {**os.environ, "ARMCAL_SYSTEM_CONFIG": "/nonexistent-armcal-bench/armcal.toml", "PYTHONUNBUFFERED": "1"}

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, max(nofile, resource.getrlimit(resource.RLIMIT_NOFILE)[1])))

    proc = subprocess.Popen([sys.executable, "-c", CHILD, tree, "web",
                             "--port", "0", "--db", str(tmp / "x.sqlite"), "--socket", str(tmp / "x.sock"),
                             "--url-file", str(url_file)],
                            stdout=subprocess.PIPE, stderr=log, env=env, preexec_fn=limit)
    assert proc.stdout is not None
    url = proc.stdout.readline().decode().strip()
    base, token = url.split("/?token=")
    return proc, base, token, url_file


def timed_get(base: str, token: str) -> tuple[int | str, float]:
    """A valid request's status (or why it got none within 30 s) and its time."""
    t0 = time.perf_counter()
    req = urllib.request.Request(base + "/api/station", headers={"x-armcal-token": token})
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:
            resp.read()
            return resp.status, time.perf_counter() - t0
    except OSError as err:
        return f"none ({type(err).__name__})", time.perf_counter() - t0


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def huge_body(port: int, token: str) -> tuple[str, int]:
    """Announce 300 MB, send up to 8 MB of it; the status line and how much was sent before the answer."""
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.sendall(f"POST /api/capture HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-Armcal-Token: {token}\r\n"
              f"Content-Type: application/json\r\nContent-Length: {300 << 20}\r\n\r\n".encode())
    sent = 0
    s.setblocking(False)
    answer = b""
    while sent < 8 << 20 and b"\r\n" not in answer:
        try:
            sent += s.send(b"x" * 65536)
        except (BlockingIOError, BrokenPipeError, ConnectionResetError):
            time.sleep(0.01)
        try:
            answer += s.recv(4096)
        except BlockingIOError:
            pass
        except ConnectionResetError:
            break
    s.close()
    return answer.split(b"\r\n", 1)[0].decode(errors="replace"), sent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--crowd", type=int, default=1100, help="idle sockets (default 1100)")
    ap.add_argument("--nofile", type=int, default=1024, help="the console's descriptor limit (default 1024)")
    ap.add_argument("--tree", default="", help="run the console of this source tree (default: the installed one)")
    add_smoke(ap)
    args = ap.parse_args(argv)
    crowd_n = SMOKE_CROWD if args.smoke else args.crowd
    print_machine()
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, max(soft, crowd_n + 256)), hard))
    with tempfile.TemporaryDirectory() as d, (Path(d) / "web.log").open("wb") as log_file:
        tmp = Path(d)
        proc, base, token, url_file = start(tmp, args.nofile, log_file, args.tree)
        port = int(base.rsplit(":", 1)[1])
        try:
            baseline = min(timed_get(base, token)[1] for _ in range(5))  # the same run's, no crowd
            crowd = []
            for _ in range(crowd_n):
                c = socket.socket()
                c.setblocking(False)
                c.connect_ex(("127.0.0.1", port))
                crowd.append(c)
            status, crowded = timed_get(base, token)
            for c in crowd:
                c.close()
            line, sent = huge_body(port, token)
            rss = rss_mb(proc.pid)
        finally:
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=30)
        log = (tmp / "web.log").read_text(errors="replace")
        url_left = url_file.exists()
    tracebacks, emfile = log.count("Traceback"), log.count("Too many open files")
    print_table(["figure", "value"], [
        ["valid request, no crowd (best of 5)", f"{baseline * 1000:.1f} ms"],
        [f"valid request, {crowd_n} idle sockets open (nofile {args.nofile})",
         f"status {status}, {crowded * 1000:.1f} ms ({crowded / baseline:.1f} x the baseline)"],
        ["log after the crowd", f"{len(log.splitlines())} lines, {tracebacks} tracebacks, {emfile} EMFILE"],
        ["a 300 MB body", f"'{line}' after {sent / 1e6:.1f} MB sent"],
        ["the console's RSS after the body", f"{rss:.0f} MB"],
        ["SIGTERM", f"exit {code}, URL file {'left behind' if url_left else 'removed'}"],
    ])
    met = status == 200 and tracebacks == 0 and emfile == 0 and " 413 " in f"{line} " and code == 0 and not url_left
    print(f"targets (200 with the crowd, no traceback or EMFILE, 413 to the body, SIGTERM exit 0 and the URL file "
          f"removed): {'met' if met else 'missed'}")
    return 0 if met else 1

if __name__ == "__main__":
    sys.exit(main())
