"""``runwaynav live`` on loopback: latency, a soak at 10x the message rate, an impaired flood.

Each run is two real processes: ``python -m runwaynav.mavlink_out`` streams a simulated
approach (``records_to_tlog``: HIGHRES_IMU 200 Hz, GPS_INPUT 5 Hz, SCALED_PRESSURE 25 Hz, a
38 s flight) over UDP on 127.0.0.1 into ``python -m runwaynav.cli live``. Figures:

1. **latency** at the recorded rate, every estimate sent (``--rate-hz 0``): packet in (parsed
   by the receiver thread) -> the estimate's first packet written, median / p99 / max, and
   receive -> filter done for every record; from the session's own histogram (10 µs bins).
2. **soak** at 10x the recorded rate (``--speed 10``, the approach looped: every pass is a
   sender reboot for the receiver) for ``RUNWAYNAV_LIVE_SOAK_S`` seconds (default 60; the issue
   asks for 600 once): resident memory of the live process sampled every 2 s (first quarter vs
   last sample, and the slope over the second half), records dropped (drop-oldest, counted),
   the longest gap between two packets sent.
3. **flood**: 10x with 20 % loss, 10 % duplicates, 10 % reordering and bursts for
   ``RUNWAYNAV_LIVE_FLOOD_S`` seconds (default 30): the same figures. ``RUNWAYNAV_LIVE_FLOOD_SPEED``
   (default 10) sets its rate: at 2x this machine keeps up (nothing too late), so the filter is
   restarted only at the sender's reboots (one per pass) and lives as long as it would on a
   healthy link (issue 8: a reboot missed let the filter's latency lists fill).

Run: ``python -m benchmarks live`` (``RUNWAYNAV_LIVE_SOAK_S=600`` for the full soak).

Memory hunting: ``RUNWAYNAV_LIVE_TRACE=DIR`` runs each live process under :func:`trace_live`
(``python -m benchmarks.bench_live trace-live FILE ...``), which every
``RUNWAYNAV_LIVE_TRACE_S`` seconds (default 30) appends to ``DIR/NAME.trace.txt`` the RSS, the
C heap (glibc ``mallinfo2``: in use / free), the Python objects by type that grew, and, with
``RUNWAYNAV_LIVE_TRACE_FRAMES`` > 0 (default 0: tracing off, the process runs at full speed),
the top 20 tracemalloc differences by traceback against the previous and the first snapshot;
``RUNWAYNAV_LIVE_TRACE_TRIM=1`` then calls glibc's ``malloc_trim(0)`` and notes the RSS after it
(how much of the RSS is free heap the allocator kept, not memory in use). Between samples the C
heap is read every second; a change of its total (in use + free) by more than 1 MB is noted
with the session's state (queue, records too late, restarts), to find what makes it.
``RUNWAYNAV_LIVE_ONLY=flood`` (or ``soak``, ``latency``) runs only that session and
``RUNWAYNAV_LIVE_NO_RECORD=1`` adds ``--no-record``.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _approach_tlog(path: Path) -> Path:
    from datasets.scenario import load_scenario
    from datasets.simulator import simulate
    from runwaynav.mavlink_out import records_to_tlog

    sc = load_scenario("septfonds-wide")
    sc = replace(sc, start_distance_m=900.0, cameras=(), ils=None,
                 gnss=replace(sc.gnss, latency_ms=0.0, latency_jitter_ms=0.0))
    records_to_tlog(simulate(sc).records, path)
    return path


def _session(tmp: Path, name: str, tlog: Path, live_args: list[str], play_args: list[str],
             wall_s: float) -> dict:
    """One live process fed by one player process; returns the live summary plus memory."""
    port = _port()
    summary = tmp / f"{name}.json"
    err = tmp / f"{name}.err"
    trace_dir = os.environ.get("RUNWAYNAV_LIVE_TRACE")
    head = ([PY, "-m", "benchmarks.bench_live", "trace-live",
             str(Path(trace_dir).resolve() / f"{name}.trace.txt")] if trace_dir
            else [PY, "-m", "runwaynav.cli"])
    if os.environ.get("RUNWAYNAV_LIVE_NO_RECORD"):
        live_args = [*live_args, "--no-record"]
    live = subprocess.Popen(
        [*head, "live", f"udpin:127.0.0.1:{port}", "--json", str(summary),
         "--record", str(tmp / name), "--idle-exit-s", "2", "--duration-s", str(wall_s + 120),
         *live_args], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=open(err, "w"),
        start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while "live: listening" not in err.read_text():
            if live.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"live did not start: {err.read_text()[-500:]}")
            time.sleep(0.05)
        player = subprocess.Popen(
            [PY, "-m", "runwaynav.mavlink_out", str(tlog), f"127.0.0.1:{port}", *play_args],
            cwd=ROOT, stdout=subprocess.PIPE, text=True, start_new_session=True)
        rss: list[tuple[float, float]] = []
        t0 = time.monotonic()
        while player.poll() is None:
            m = _rss_mb(live.pid)
            if m is not None:
                rss.append((time.monotonic() - t0, m))
            time.sleep(2.0)
            if time.monotonic() - t0 > wall_s + 60:
                os.killpg(player.pid, signal.SIGKILL)
        played = player.communicate()[0].strip()
        live.wait(timeout=wall_s + 150)
    finally:
        if live.poll() is None:
            os.killpg(live.pid, signal.SIGKILL)
            live.wait()
    s = json.loads(summary.read_text())
    s["played"] = played
    s["rss"] = rss
    for suffix in (".received.tlog", ".sent.tlog"):
        p = tmp / f"{name}{suffix}"
        s.setdefault("recording_mb", {})[suffix] = p.stat().st_size / 1e6 if p.exists() else 0.0
        p.unlink(missing_ok=True)
    return s


def _memory(rss: list[tuple[float, float]]) -> str:
    if len(rss) < 4:
        return "too short to sample"
    t, m = np.array(rss).T
    half = t >= t[-1] / 2
    slope = np.polyfit(t[half] / 60.0, m[half], 1)[0] if half.sum() >= 3 else float("nan")
    q = m[t <= t[-1] / 4]
    return (f"RSS {q.mean():.0f} MB (first quarter) -> {m[-1]:.0f} MB (end), max {m.max():.0f} MB, "
            f"second-half slope {slope:+.2f} MB/min")


def _print(name: str, s: dict) -> None:
    link, sent, lat, proc = s["link"], s["sent"], s["latency_sent_ms"], s["latency_processed_ms"]
    print(f"  {name}: {s['wall_s']:.0f} s; player {s['played']}")
    print(f"    link: {link['packets']} packets, {link['accepted']} accepted, {link['records']} "
          f"records, dropped {link['dropped']} (queue high water {link['queue_high_water']}), "
          f"lost {link['lost']}, reordered {link['reordered']}, duplicates "
          f"{link['rejected'].get('duplicate packet', 0)}, reboots {link['reboots']}, "
          f"restarts {s['restart_count']}, too late {s['too_late_dropped']}")
    print(f"    sent: {sent['estimates_sent']} estimates ({sent['estimates_skipped']} skipped by the "
          f"rate limit), stale periods {sent['stale']}, longest gap between estimates "
          f"{sent['max_gap_s'] * 1e3:.0f} ms")
    if lat["count"]:
        print(f"    latency in -> estimate out: median {lat['median']:.2f} ms, p99 {lat['p99']:.2f} ms, "
              f"max {lat['max']:.1f} ms ({lat['count']} estimates); in -> filter done: median "
              f"{proc['median']:.2f} ms, p99 {proc['p99']:.2f} ms")
        cpu = s.get("latency_cpu_ms")
        if cpu and cpu["count"]:
            print(f"    main-thread CPU time from taking the packet to the estimate out: median "
                  f"{cpu['median']:.2f} ms, p99 {cpu['p99']:.2f} ms, max {cpu['max']:.1f} ms "
                  "(the latency without waiting for a CPU)")
    trim = s.get("heap_trim")
    print(f"    memory: {_memory(s['rss'])}"
          + (f"; C heap trimmed {trim['trims']} times when idle ({trim['released']} gave memory "
             "back)" if trim and trim["available"] else ""))


def main() -> None:
    soak_s = float(os.environ.get("RUNWAYNAV_LIVE_SOAK_S", "60"))
    flood_s = float(os.environ.get("RUNWAYNAV_LIVE_FLOOD_S", "30"))
    flood_speed = float(os.environ.get("RUNWAYNAV_LIVE_FLOOD_SPEED", "10"))
    load = os.getloadavg()
    print(f"benchmark live: loopback UDP, simulated approach tlog; load average at start "
          f"{load[0]:.1f} on {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        tlog = _approach_tlog(tmp / "approach.tlog")
        only = os.environ.get("RUNWAYNAV_LIVE_ONLY")
        if only in (None, "", "latency"):
            s = _session(tmp, "latency", tlog,
                         ["--rate-hz", "0", "--out", str(tmp / "latency.mcap")], [], 40.0)
            _print("latency (recorded rate, every estimate sent, result MCAP written)", s)
        if only in (None, "", "soak"):
            s = _session(tmp, "soak", tlog, ["--queue-size", "2000"],
                         ["--speed", "10", "--loop", "--duration-s", str(soak_s)], soak_s)
            _print(f"soak (10x rate, {soak_s:.0f} s, looped: a reboot per pass)", s)
        if only in (None, "", "flood"):
            s = _session(tmp, "flood", tlog, ["--queue-size", "2000", "--output-timeout-s", "0.5"],
                         ["--speed", f"{flood_speed:g}", "--loop", "--duration-s", str(flood_s),
                          "--loss", "0.2", "--duplicate", "0.1", "--reorder", "0.1",
                          "--burst-every-s", "5", "--burst-s", "1.0"], flood_s)
            _print(f"flood ({flood_speed:g}x, 20 % loss, 10 % duplicates, 10 % reordered, "
                   f"bursts; {flood_s:.0f} s)", s)
    print(f"  load average at the end {os.getloadavg()[0]:.1f}")


def _c_heap() -> tuple[int, int] | None:
    """(bytes in use, bytes free) of glibc's malloc heap (``mallinfo2``), None without it."""
    import ctypes

    class _Mallinfo2(ctypes.Structure):
        _fields_ = [(f, ctypes.c_size_t) for f in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
            "fordblks", "keepcost")]

    try:
        fn = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return None
    fn.restype = _Mallinfo2
    m = fn()
    return m.uordblks + m.hblkhd, m.fordblks


def trace_live(out: Path, argv: list[str]) -> int:
    """``runwaynav`` with ``argv`` in this process, a sampler thread appending to ``out`` every
    ``RUNWAYNAV_LIVE_TRACE_S`` s: RSS, the C heap, Python objects by type that grew and (with
    ``RUNWAYNAV_LIVE_TRACE_FRAMES`` > 0) tracemalloc's top 20 differences by traceback."""
    import gc
    import threading
    import tracemalloc
    from collections import Counter

    from runwaynav import cli

    every_s = float(os.environ.get("RUNWAYNAV_LIVE_TRACE_S", "30"))
    frames = int(os.environ.get("RUNWAYNAV_LIVE_TRACE_FRAMES", "0"))
    trim = bool(os.environ.get("RUNWAYNAV_LIVE_TRACE_TRIM"))
    if frames > 0:
        tracemalloc.start(frames)
    stop = threading.Event()
    t0 = time.monotonic()

    def sample(fh, first, prev, prev_types):
        rss = _rss_mb(os.getpid())
        heap = _c_heap()
        types = Counter(type(o).__name__ for o in gc.get_objects())
        fh.write(f"\n== t = {time.monotonic() - t0:.0f} s: RSS {rss:.1f} MB; C heap "
                 + (f"in use {heap[0] / 1e6:.2f} MB, free {heap[1] / 1e6:.2f} MB" if heap else "n/a")
                 + f"; {sum(types.values())} gc objects; load {os.getloadavg()[0]:.1f}\n")
        if trim:
            import ctypes

            ctypes.CDLL("libc.so.6").malloc_trim(0)
            fh.write(f"  after malloc_trim(0): RSS {_rss_mb(os.getpid()):.1f} MB\n")
        if prev_types is not None:
            grew = sorted(((n - prev_types.get(k, 0), k) for k, n in types.items()), reverse=True)
            fh.write("  objects grown: " + ", ".join(f"{k} {d:+d}" for d, k in grew[:12] if d)
                     + "\n")
        snap = None
        if frames > 0:
            snap = tracemalloc.take_snapshot().filter_traces(
                [tracemalloc.Filter(False, tracemalloc.__file__)])
            cur, peak = tracemalloc.get_traced_memory()
            fh.write(f"  tracemalloc: {cur / 1e6:.2f} MB traced (peak {peak / 1e6:.2f})\n")
            for label, base in (("since the previous", prev), ("since the first", first)):
                if base is None:
                    continue
                fh.write(f"  top 20 {label} snapshot:\n")
                for st in snap.compare_to(base, "traceback")[:20]:
                    fh.write(f"    {st.size_diff / 1024:+9.1f} KiB {st.count_diff:+7d} blocks "
                             f"(now {st.size / 1024:.1f} KiB)\n")
                    for line in st.traceback.format()[-2 * frames:]:
                        fh.write(f"        {line}\n")
        fh.flush()
        return snap, types

    def session_state() -> str:
        for o in gc.get_objects():
            if type(o).__name__ == "LiveSession" and hasattr(o, "counts"):  # constructed
                q = len(getattr(o.link, "_queue", ()))
                last = o.restarts[-1]["reason"] if o.restarts else ""
                return (f"queue {q}, too late {o.too_late}, restarts {o.restart_count} (last: "
                        f"{last[:60]}), estimates {o.counts.get('estimates', 0)}")
        return "no session yet"

    def sampler() -> None:
        with open(out, "w") as fh:
            fh.write(f"trace of runwaynav {' '.join(argv)} every {every_s:g} s, "
                     f"tracemalloc frames {frames}\n")
            first = prev = types = None
            while True:
                snap, types = sample(fh, first, prev, types)
                first = first or snap
                prev = snap
                due = time.monotonic() + every_s
                heap = _c_heap()
                while time.monotonic() < due:
                    if stop.wait(min(1.0, max(due - time.monotonic(), 0.0))):
                        return
                    now = _c_heap()
                    if heap and now and abs(sum(now) - sum(heap)) > 1e6:
                        fh.write(f"  t = {time.monotonic() - t0:.0f} s: C heap {sum(heap) / 1e6:.2f}"
                                 f" -> {sum(now) / 1e6:.2f} MB (in use {now[0] / 1e6:.2f}), RSS "
                                 f"{_rss_mb(os.getpid()):.1f} MB; {session_state()}\n")
                        fh.flush()
                    heap = now

    thread = threading.Thread(target=sampler, name="trace-live", daemon=True)
    thread.start()
    try:
        return cli.main(argv)
    finally:
        stop.set()
        thread.join(timeout=60)


if __name__ == "__main__":
    if sys.argv[1:2] == ["trace-live"]:
        sys.exit(trace_live(Path(sys.argv[2]), sys.argv[3:]))
    main()
