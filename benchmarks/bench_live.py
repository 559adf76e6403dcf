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
    live = subprocess.Popen(
        [PY, "-m", "runwaynav.cli", "live", f"udpin:127.0.0.1:{port}", "--json", str(summary),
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
    print(f"    memory: {_memory(s['rss'])}")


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
        s = _session(tmp, "latency", tlog, ["--rate-hz", "0", "--out", str(tmp / "latency.mcap")],
                     [], 40.0)
        _print("latency (recorded rate, every estimate sent, result MCAP written)", s)
        s = _session(tmp, "soak", tlog, ["--queue-size", "2000"],
                     ["--speed", "10", "--loop", "--duration-s", str(soak_s)], soak_s)
        _print(f"soak (10x rate, {soak_s:.0f} s, looped: a reboot per pass)", s)
        s = _session(tmp, "flood", tlog, ["--queue-size", "2000", "--output-timeout-s", "0.5"],
                     ["--speed", f"{flood_speed:g}", "--loop", "--duration-s", str(flood_s), "--loss", "0.2",
                      "--duplicate", "0.1", "--reorder", "0.1", "--burst-every-s", "5",
                      "--burst-s", "1.0"], flood_s)
        _print(f"flood ({flood_speed:g}x, 20 % loss, 10 % duplicates, 10 % reordered, bursts; "
               f"{flood_s:.0f} s)", s)
    print(f"  load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
