"""A station of 1,000,000 poses against one of 1,000, side by side in one run.

Run: ``nice -n 10 python3 benchmarks/bench_scale.py [--sizes 1000 1000000] [--captures 12]``
(about five minutes at 1 M; ``--smoke``: one tiny store, two captures, seconds).

For each size a station database is built once (straight SQL inserts of a
simulated arm's 10-bit readings over every plate slot in import sessions of
10,000, 1 % verification poses, 0.1 % excluded with their audit rows, and three
nightly calibrations each listing every pose it was fitted to, as the nightly
job at that size writes them), then, on that database:

* **daemon**: ``armcal sim`` and ``armcal serve`` (their own processes) and
  ``--captures`` captures at slots the store leaves free, each followed by what
  the page asks after a capture (``/api/slots``, ``/api/plan``, ``/api/status``,
  through ``armcal web``); printed: the median and worst capture latency
  (request to stored reply, the settle wait included), the daemon's peak RSS
  (``VmHWM``) and what the board lost meanwhile (lost samples, disconnects);
* **web**: ``armcal web`` (its own process) on the same daemon: each list
  API's first page, the page that ends the walk of the oldest poses (the
  deepest cursor), the station view (station, status, slots, plan) and the lab
  view (poses, sessions, calibrations, trend) as the sum of their requests'
  times, and its peak RSS;
* **poses --json**: ``armcal poses --json`` (its own process): the time to
  its first line, the whole run, its peak RSS (``wait4``);
* **import**: ``armcal import`` of a CSV of that many rows
  (:func:`bench_import.write_csv`) into a new database: wall time, peak RSS.

Targets at 1 M (docs/web.md, benchmarks/README.md): daemon <= 300 MB and its
capture median within 1.5x of the 1,000-pose one with nothing lost by the
board; web <= 300 MB; every page <= 1 s; the station and lab views <= 3 s;
``poses --json`` <= 150 MB, first line <= 2 s; ``import`` <= 60 s.  Each figure
at 1 M is printed with its ratio to the same figure at the smaller size, as a
markdown table; the exit status is 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import http.client
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from daq.store.tables import NewSession

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

import bench_daemon_load as load  # noqa: E402 - the sim, serve and control helpers
import bench_import  # noqa: E402 - the CSV writer and the wait4 runner
from _bench import print_machine, print_table  # noqa: E402

from calibrate.simulate import perturbed_arm, simulate_poses  # noqa: E402
from calibrate.station import StationConfig, all_holes  # noqa: E402
from daq.service.ipc import DaemonClient  # noqa: E402

SESSION_POSES = 10_000
SIM_SEED = 3
"""``armcal sim --seed``: its true arm is ``perturbed_arm(station, default_rng(SIM_SEED))``, and the
stores' poses and their calibration are of that arm (a capture is then judged as at a real station)."""
TARGETS = {"daemon_mb": 300.0, "web_mb": 300.0, "page_s": 1.0, "view_s": 3.0, "poses_mb": 150.0,
           "first_line_s": 2.0, "import_s": 60.0, "capture_ratio": 1.5}
Slot = tuple[str, float, str]


# ---------------------------------------------------------------- the store


def all_slots(station: StationConfig) -> list[Slot]:
    plate = station.plate
    return [(h.label, float(z), e) for z in plate.heights_mm for h in all_holes(plate, z) for e in ("up", "down")]


def capture_slots(station: StationConfig, n: int) -> list[Slot]:
    """The slots the builder leaves free for the captures (reachable at the plate's middle rows)."""
    rng = np.random.default_rng(7)
    slots = [s for s in all_slots(station) if s[0][1:] in ("6", "7", "8", "9")]
    return [slots[i] for i in rng.choice(len(slots), size=n, replace=False)]


def build_store(path: Path, n: int, free: list[Slot], station: StationConfig, record_row: tuple | None) -> float:
    """``n`` poses (see the module docstring) straight into a new database, with the calibrations when
    ``record_row`` is given; returns the seconds it took."""
    from daq.store.storage import open_store

    t0 = time.perf_counter()
    rng = np.random.default_rng(2026)
    true = perturbed_arm(station, np.random.default_rng(SIM_SEED))
    taken = set(free)
    slots = [s for s in all_slots(station) if s not in taken]
    base_counts, base_targets = simulate_poses(true, station, slots, rng)
    with open_store(path) as store:
        conn = store.db.conn
        done = 0
        while done < n:
            k = min(SESSION_POSES, n - done)
            sid = store.sessions.start(NewSession(operator="bench", source="import",
                started_utc="2026-01-01T00:00:00Z"))
            pick = rng.integers(0, len(slots), size=k)
            counts = np.clip(base_counts[pick] + rng.integers(-1, 2, size=(k, 3)), 0, 1023)
            purpose = np.where(rng.random(k) < 0.01, "verification", "calibration")
            rows = [(sid, slots[j][0], slots[j][1], *map(float, base_targets[j]), slots[j][2], *map(int, c), str(p),
                     "2026-01-01T00:00:00Z") for j, c, p in zip(pick, counts, purpose)]
            with store.poses.counting_in_bulk() as counted:  # as an import counts its rows: a chunk at a time
                conn.executemany(
                    "INSERT INTO poses (session_id, hole, height_mm, x_m, y_m, z_m, elbow, count1, count2, count3,"
                    " purpose, created_utc) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", rows)
                counted(int(conn.execute("SELECT max(id) FROM poses").fetchone()[0]))
            store.sessions.end(sid)
            done += k
        ids = [r[0] for r in conn.execute("SELECT id FROM poses WHERE excluded = 0 ORDER BY id")]
        out = [int(i) for i in rng.choice(ids, size=max(1, n // 1000), replace=False)]
        with store.transaction():
            for pid in out:
                store.poses.exclude(pid, "tip slipped", actor="bench")
        if record_row is None:  # no calibrations (a smoke run of a benchmark that reads only poses)
            return time.perf_counter() - t0
        gone = set(out)
        kept = json.dumps([i for i in ids if i not in gone])
        with store.transaction():
            for night in range(3):
                conn.execute(
                    "INSERT INTO calibrations (created_utc, method, param_set, seed, values_json, report_json,"
                    " pose_ids_json, n_poses, holdout_sum_rms_m, sum_rms_estimated_m, promoted, promoted_reason,"
                    " station_json) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 0, ?, ?)",
                    (f"2026-01-0{night + 2}T03:00:00Z", *record_row[:5], kept, len(ids) - len(out),
                     *record_row[5:]))
            last = conn.execute("SELECT max(id) FROM calibrations").fetchone()[0]
            store.calibrations.set_active(int(last), reason="bench", actor="bench")
    return time.perf_counter() - t0


def fitted_record(tmp: Path, station: StationConfig, n: int = 300) -> tuple:
    """One real nightly fit (on ``n`` simulated poses): the row the big stores' calibrations copy."""
    from calibrate.simulate import capture_plan
    from daq.nightly.run import calibrate_and_promote
    from daq.store.storage import PoseRecord, open_store

    rng = np.random.default_rng(11)
    true = perturbed_arm(station, np.random.default_rng(SIM_SEED))
    plan = capture_plan(station, n, rng)
    counts, targets = simulate_poses(true, station, plan, rng)
    with open_store(tmp / "fit.sqlite") as store:
        store.poses.import_records([PoseRecord(hole=h, height_mm=z, elbow=e, x_m=t[0], y_m=t[1], z_m=t[2], count1=int(c[0]),
                                       count2=int(c[1]), count3=int(c[2])) for (h, z, e), c, t in
                            zip(plan, counts, targets)])
        calibrate_and_promote(store, station)
        return tuple(store.db.conn.execute(
            "SELECT method, param_set, seed, values_json, report_json, holdout_sum_rms_m, sum_rms_estimated_m,"
            " promoted_reason, station_json FROM calibrations ORDER BY id DESC LIMIT 1").fetchone())


# ---------------------------------------------------------------- the processes


def peak_mb(pid: int) -> float:
    """A live process's peak resident memory (``VmHWM``), MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


@dataclass
class Web:
    base: str
    token: str
    times: dict[str, list[float]] = field(default_factory=dict)

    def get(self, name: str, path: str) -> dict:
        host, port = self.base.removeprefix("http://").split(":")
        conn = http.client.HTTPConnection(host, int(port), timeout=120)
        t0 = time.perf_counter()
        conn.request("GET", path, headers={"x-armcal-token": self.token})
        resp = conn.getresponse()
        body = resp.read()
        self.times.setdefault(name, []).append(time.perf_counter() - t0)
        conn.close()
        if resp.status != 200:
            raise SystemExit(f"GET {path}: {resp.status} {body[:300]!r}")
        return json.loads(body)

    def first(self, name: str) -> float:
        return self.times[name][0]


def start_web(py: list[str], cfg: Path, db: Path, sock: Path, log: Path) -> tuple[subprocess.Popen, Web]:
    proc = subprocess.Popen([*py, "web", "--config", str(cfg), "--db", str(db), "--socket", str(sock), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=log.open("wb"), text=True, start_new_session=True)
    assert proc.stdout is not None
    url = proc.stdout.readline().strip()
    if "?token=" not in url:
        raise SystemExit(f"armcal web did not start: {log.read_text()[-500:]}")
    base, token = url.split("/?token=")
    return proc, Web(base, token)


def station_view(web: Web) -> tuple[float, float]:
    """What the station view asks before it is ready (the plate, the board, the map: the sum of the
    requests' times), and the plan it fills in once it comes (the page does not wait for it)."""
    names = ("station", "status", "slots", "plan")
    paths = ("/api/station", "/api/status", "/api/slots", "/api/plan?n=8")
    before = {k: len(web.times.get(k, [])) for k in names}
    for name, path in zip(names, paths):
        web.get(name, path)
    return sum(web.times[k][before[k]] for k in names[:3]), web.times["plan"][before["plan"]]


def lab_view(web: Web) -> float:
    names = ("poses", "sessions", "calibrations", "trend")
    paths = ("/api/poses?order=newest&limit=200&excluded=yes", "/api/sessions?order=newest&limit=200",
             "/api/calibrations?order=newest&limit=200", "/api/trend")
    before = {k: len(web.times.get(k, [])) for k in names}
    for name, path in zip(names, paths):
        web.get(name, path)
    return sum(web.times[k][before[k]] for k in names)


def capture_all(sock: Path, ctl: Path, slots: list[Slot], web: Web) -> dict:
    """Capture each slot as the page does, then ask what the page asks after a capture."""
    latencies, views = [], []
    with DaemonClient(sock, timeout_s=60.0) as client:
        for hole, height, elbow in slots:
            moved = load.control(ctl, cmd="pose", hole=hole, height_mm=height, elbow=elbow)
            want = [int(c) for c in moved["counts"]]
            while [int(c) for c in client.request("latest")["reading"]["counts"]] != want:
                time.sleep(0.02)
            t0 = time.perf_counter()
            client.request("capture", timeout_s=60.0, hole=hole, height_mm=height, elbow=elbow, settle_timeout_s=20.0)
            latencies.append(time.perf_counter() - t0)
            views.append(station_view(web))
        stats = client.request("status")["board"]["stats"]
    return {"latencies_s": latencies, "views_s": views, "stats": stats}


def one_size(n: int, args: argparse.Namespace, tmp: Path, record_row: tuple) -> dict:
    station = StationConfig()
    free = capture_slots(station, args.captures)
    run = tmp / f"n{n}"
    run.mkdir()
    db, link, ctl, sock, cfg = run / "armcal.sqlite", run / "enc3", run / "enc3.ctl", run / "armcal.sock", run / "cfg"
    cfg.write_text("[armcal]\nsettle_s = 0.3\nsettle_timeout_s = 20.0\n")
    out: dict = {"n": n, "build_s": build_store(db, n, free, station, record_row)}
    py = [sys.executable, "-m", "daq"]
    sim = load.start([*py, "sim", "--config", str(cfg), "--link", str(link), "--control", str(ctl), "--seed", str(SIM_SEED)],
                     run / "sim.log")
    procs: list[subprocess.Popen] = [sim]
    try:
        deadline = time.monotonic() + load.START_TIMEOUT_S
        while not (link.exists() and ctl.exists()):
            if sim.poll() is not None or time.monotonic() > deadline:
                raise SystemExit("armcal sim did not start: " + (run / "sim.log").read_text()[-500:])
            time.sleep(0.05)
        serve = load.start([*py, "serve", "--config", str(cfg), "--port", str(link), "--db", str(db),
                            "--socket", str(sock), "--operator", "bench"], run / "serve.log")
        procs.append(serve)
        load.wait_answering(sock, serve, "armcal serve")
        web_proc, web = start_web(py, cfg, db, sock, run / "web.log")
        procs.append(web_proc)
        with DaemonClient(sock, timeout_s=30.0) as client:
            before = client.request("status")["board"]["stats"]
        out["station_view_first_s"], out["plan_first_s"] = station_view(web)  # the first plan sums every pose
        out["lab_view_s"] = lab_view(web)
        caps = capture_all(sock, ctl, free, web)
        out["station_view_s"] = max(v[0] for v in caps["views_s"])
        out["plan_after_capture_s"] = max(v[1] for v in caps["views_s"])
        out["lab_view_s"] = max(out["lab_view_s"], lab_view(web))
        out.update(walk_pages(web))
        out["capture_s"] = caps["latencies_s"]
        out["lost_samples"] = caps["stats"].get("lost_samples", 0) - before.get("lost_samples", 0)
        out["disconnects"] = caps["stats"].get("disconnects", 0) - before.get("disconnects", 0)
        out["daemon_mb"], out["web_mb"] = peak_mb(serve.pid), peak_mb(web_proc.pid)
        out["pages_s"] = {k: max(v) for k, v in web.times.items()}
    finally:
        for p in reversed(procs):
            load.stop(p)
    out.update(poses_json(py, db))
    out.update(import_csv(run, n))
    return out


def walk_pages(web: Web) -> dict:
    """The deepest page: the oldest poses (a cursor near the start), reached by its cursor."""
    first = web.get("poses oldest", "/api/poses?order=oldest&limit=200")
    total = first["total"]
    newest = web.get("poses newest", "/api/poses?order=newest&limit=1")["poses"][0]["id"]
    web.get("poses deepest", f"/api/poses?order=newest&limit=200&cursor={min(201, newest)}")
    web.get("poses only excluded", "/api/poses?order=newest&limit=200&excluded=only")
    return {"poses_total": total}


# A child's peak RSS from wait4 counts what it held before its exec: a fork of this process (100 MB of
# numpy and the stores) would read as 100 MB whatever it runs.  A small launcher forks it instead.
LAUNCH = (
    "import os, sys\n"
    "pid = os.fork()\n"
    "if pid == 0:\n"
    "    os.execv(sys.argv[1], sys.argv[1:])\n"
    "_, status, usage = os.wait4(pid, 0)\n"
    "sys.stderr.write(f'peak_kb {usage.ru_maxrss} cpu_s {usage.ru_utime + usage.ru_stime}\\n')\n"
    "sys.exit(os.waitstatus_to_exitcode(status))\n"
)


def launched(argv: list[str]) -> subprocess.Popen:
    """``argv`` started through :data:`LAUNCH` (stdout a pipe; its peak on stderr's last line)."""
    return subprocess.Popen([sys.executable, "-S", "-c", LAUNCH, *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def peak_of(proc: subprocess.Popen) -> tuple[float, float]:
    """(peak RSS MB, CPU s: user and system) of a :func:`launched` process, once it ends."""
    assert proc.stderr is not None
    err = proc.stderr.read()
    if proc.wait() != 0:
        raise SystemExit(f"failed: {err[-500:]}")
    words = err.strip().splitlines()[-1].split()
    return int(words[1]) / 1024.0, float(words[3])


def poses_json(py: list[str], db: Path) -> dict:
    """``armcal poses --json``: its first line's time, the whole run, its peak RSS."""
    t0 = time.perf_counter()
    proc = launched([*py, "poses", "--db", str(db), "--json"])
    assert proc.stdout is not None
    proc.stdout.readline()
    first = time.perf_counter() - t0
    lines = 1 + sum(1 for _ in proc.stdout)
    mb, cpu = peak_of(proc)
    return {"poses_first_line_s": first, "poses_mb": mb, "poses_s": time.perf_counter() - t0, "poses_cpu_s": cpu,
            "poses_lines": lines}


def import_csv(run: Path, n: int) -> dict:
    """``armcal import`` of ``n`` rows into a new database: wall time, peak RSS."""
    csv_path = run / "poses.csv"
    bench_import.write_csv(csv_path, n)
    t0 = time.perf_counter()
    proc = launched([sys.executable, "-m", "daq", "import", "--db", str(run / "imported.sqlite"), str(csv_path)])
    assert proc.stdout is not None
    proc.stdout.read()
    mb, cpu = peak_of(proc)
    wall = time.perf_counter() - t0
    csv_path.unlink()
    return {"import_s": wall, "import_mb": mb, "import_cpu_s": cpu}


# ---------------------------------------------------------------- report


def report(small: dict, big: dict) -> tuple[list[str], list[list[str]], bool]:
    """The table's header and one row a figure (the smaller size, the larger, their ratio, the target at
    the larger and whether it is met), and whether every target is met."""
    med = statistics.median
    rows: list[tuple[str, float, float, str, Callable[[float], bool] | None]] = [
        ("build the store (setup), s", small["build_s"], big["build_s"], "", None),
        ("daemon peak RSS, MB", small["daemon_mb"], big["daemon_mb"], "<= 300", lambda v: v <= TARGETS["daemon_mb"]),
        ("capture median, s", med(small["capture_s"]), med(big["capture_s"]), "<= 1.5x", None),
        ("capture worst, s", max(small["capture_s"]), max(big["capture_s"]), "", None),
        ("board lost samples", small["lost_samples"], big["lost_samples"], "0", lambda v: v == 0),
        ("board disconnects", small["disconnects"], big["disconnects"], "0", lambda v: v == 0),
        ("web peak RSS, MB", small["web_mb"], big["web_mb"], "<= 300", lambda v: v <= TARGETS["web_mb"]),
        ("station view, first, s", small["station_view_first_s"], big["station_view_first_s"], "<= 3",
         lambda v: v <= TARGETS["view_s"]),
        ("station view after a capture (worst), s", small["station_view_s"], big["station_view_s"], "<= 3",
         lambda v: v <= TARGETS["view_s"]),
        ("lab view, s", small["lab_view_s"], big["lab_view_s"], "<= 3", lambda v: v <= TARGETS["view_s"]),
        ("plan, first after start, s", small["plan_first_s"], big["plan_first_s"], "", None),
        ("plan after a capture (worst), s", small["plan_after_capture_s"], big["plan_after_capture_s"], "", None),
    ]
    for name in sorted(k for k in big["pages_s"] if k != "plan"):
        rows.append((f"slowest GET {name}, s", small["pages_s"][name], big["pages_s"][name], "<= 1",
                     lambda v: v <= TARGETS["page_s"]))
    rows += [
        ("poses --json first line, s", small["poses_first_line_s"], big["poses_first_line_s"], "<= 2",
         lambda v: v <= TARGETS["first_line_s"]),
        ("poses --json whole, s", small["poses_s"], big["poses_s"], "", None),
        ("poses --json CPU (user + system), s", small["poses_cpu_s"], big["poses_cpu_s"], "", None),
        ("poses --json peak RSS, MB", small["poses_mb"], big["poses_mb"], "<= 150", lambda v: v <= TARGETS["poses_mb"]),
        ("import, s", small["import_s"], big["import_s"], "<= 60", lambda v: v <= TARGETS["import_s"]),
        ("import CPU (user + system), s", small["import_cpu_s"], big["import_cpu_s"], "<= 60",
         lambda v: v <= TARGETS["import_s"]),
        ("import peak RSS, MB", small["import_mb"], big["import_mb"], "", None),
    ]
    header = ["figure", f"{small['n']:,}", f"{big['n']:,}", "ratio", f"target at {big['n']:,}"]
    capture_ok = med(big["capture_s"]) <= TARGETS["capture_ratio"] * med(small["capture_s"])
    lines, all_met = [], True
    for name, a, b, target, ok in rows:
        ratio = b / a if a else float("nan")
        met = bool(ok(b) if ok else capture_ok)
        all_met = all_met and (met or not target)
        lines.append([name, f"{a:.3f}", f"{b:.3f}", f"{ratio:.2f}x",
                      "" if not target else f"{target} {'met' if met else 'MISSED'}"])
    return header, lines, all_met


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs=2, default=[1000, 1_000_000], metavar=("SMALL", "LARGE"),
                    help="the two station sizes, poses (default 1000 1000000)")
    ap.add_argument("--captures", type=int, default=12, help="captures at each size (default 12)")
    ap.add_argument("--smoke", action="store_true",
                    help="one tiny store and two captures, its figures in both columns: a check that it runs")
    args = ap.parse_args(argv)
    if args.smoke:  # one size: the processes' start is what a smoke run pays, and it proves nothing of scale
        args.sizes, args.captures = [200, 200], 2
    print_machine()
    print(f"bench_scale: sizes {args.sizes[0]:,} and {args.sizes[1]:,} poses, {args.captures} captures each",
          flush=True)
    with tempfile.TemporaryDirectory(prefix="armcal-scale-") as tmp:
        record_row = fitted_record(Path(tmp), StationConfig(), 60 if args.smoke else 300)
        results = [one_size(args.sizes[0], args, Path(tmp), record_row)]
        results.append(results[0] if args.smoke else one_size(args.sizes[1], args, Path(tmp), record_row))
    header, lines, all_met = report(*results)
    print_table(header, lines)
    return 0 if all_met else 1


if __name__ == "__main__":
    raise SystemExit(main())
