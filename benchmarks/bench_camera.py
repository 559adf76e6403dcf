"""The camera worker live: capture -> fix -> filter latency at 10 Hz, skips and memory at 30 Hz.

Figures (``python -m benchmarks camera``):

1. **10 Hz, end to end.** A ``septfonds-wide`` approach simulated from 220 m with every camera
   frame rendered (2048 x 1536 JPEG) inside 200 m, written as an image folder and played back
   at its own 10 Hz by the :class:`~runwaynav.camera_worker.CameraWorker` while a consumer
   thread feeds a ``NavigationFilter`` the simulation's IMU/GNSS/baro/ILS records in real time
   and pushes every exposure and fix as it arrives — the live loop of ``runwaynav live``. Per
   detected frame: capture -> fix available (worker) and capture -> ``filter.push(fix)``
   returned (fix gated and in the smoother's batch), p50/p99/max, for the detector in a thread
   and in a process; "cpu": the detector's CPU time per frame (less load-dependent than the
   wall times); "lag max": how far the consumer fell behind the IMU's real time. Target
   of issue 9: capture -> fused p99 <= 40 ms (the seed's sensor: 60 ms).
2. **30 Hz, detector too slow.** The same frames cycled at 30 Hz for 10 s with latest-frame-wins:
   frames captured / processed / skipped, and the process's resident memory at 1 s and at the
   end (no growth expected: one frame in the hand-off, bounded queues).

The machine is shared: the figures move with its load (printed with them).
"""
from __future__ import annotations

import os
import queue
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from datasets.records import CameraExposure, CameraFrame, VisionFix
from datasets.render import Renderer, RenderHook
from datasets.scenario import load_scenario
from datasets.simulator import simulate
from datasets.video import ImageFolderSource
from runwaynav.camera_worker import CameraWorker, WorkerMode, WorkerOptions
from vision import MarkerDetector

START_M, RANGE_M = 220.0, 200.0
CYCLE_S = 10.0


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _arrival(record) -> int:
    return int(getattr(record, "arrival_t_ns", record.t_ns))


def _approach(folder: Path):
    sc = replace(load_scenario("septfonds-wide"), start_distance_m=START_M)
    cam = sc.cameras[0]
    hook = RenderHook({cam.camera.name: Renderer(cam.camera, sc.runway, sc.render[0], seed=16)})

    def in_range(ctx):
        return None if -float(ctx.p_CinR_m[2]) > RANGE_M else hook(ctx)

    res = simulate(sc, image_hook=in_range)
    frames = [r for r in res.records if isinstance(r, CameraFrame)]
    for f in frames:
        (folder / f"frame_{f.t_ns:015d}.jpg").write_bytes(f.data)
    return sc, res, frames


def _live(sc, res, folder: Path, mode: WorkerMode) -> dict:
    """Worker + filter consumer in real time; latencies per fix."""
    from fusion.filter import NavigationFilter
    from fusion.options import FusionOptions

    cam = sc.cameras[0].camera
    inbox: queue.Queue = queue.Queue()
    worker = CameraWorker(ImageFolderSource(folder), MarkerDetector(cam, sc.runway.marker),
                          WorkerOptions(camera_name=cam.name, mode=mode),
                          on_record=lambda r: inbox.put((time.monotonic_ns(), r)))
    sensors = [r for r in res.records
               if not isinstance(r, (CameraExposure, VisionFix, CameraFrame))
               and type(r).__name__ not in ("Truth", "FrameTruth")]
    sensors.sort(key=lambda r: (_arrival(r), r.t_ns))
    filt = NavigationFilter(FusionOptions(), sc.runway, res.metadata, cameras={cam.name: cam})
    t_first = min(int(p.stem.split("_")[-1]) for p in folder.glob("*.jpg"))
    e2e_ms: list[float] = []
    push_ms: list[float] = []
    lag_ms = 0.0
    # the records before the first frame first (the filter initialises on GNSS), as fast as it goes
    k = 0
    while k < len(sensors) and _arrival(sensors[k]) < t_first:
        filt.push(sensors[k])
        k += 1
    worker.start()
    t0 = time.monotonic_ns()
    try:
        while not (worker.finished and inbox.empty()):
            now = time.monotonic_ns()
            due_t = t_first + (now - t0)
            while k < len(sensors) and _arrival(sensors[k]) <= due_t:
                lag_ms = max(lag_ms, (due_t - _arrival(sensors[k])) / 1e6)
                filt.push(sensors[k])
                k += 1
            try:
                emitted, rec = inbox.get(timeout=0.002)
            except queue.Empty:
                continue
            a = time.perf_counter_ns()
            filt.push(rec)
            done = time.monotonic_ns()
            if isinstance(rec, VisionFix):
                capture = emitted - (rec.arrival_t_ns - rec.t_ns)
                e2e_ms.append((done - capture) / 1e6)
                push_ms.append((time.perf_counter_ns() - a) / 1e6)
    finally:
        worker.close()
    s = worker.stats()
    fused = filt.counts.get("vision", {}).get("fused", 0)
    return {"stats": s, "e2e": np.array(e2e_ms), "push": np.array(push_ms), "fused": fused,
            "lag_ms": lag_ms}


def _cycled(folder: Path, frames, rate_hz: float, seconds: float) -> Path:
    out = folder.parent / "cycled"
    out.mkdir()
    n = int(rate_hz * seconds)
    period = int(round(1e9 / rate_hz))
    for k in range(n):
        src = folder / f"frame_{frames[k % len(frames)].t_ns:015d}.jpg"
        os.link(src, out / f"frame_{1_000_000_000 + k * period:015d}.jpg")
    return out


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bench_camera_"))
    try:
        folder = tmp / "frames"
        folder.mkdir()
        t = time.perf_counter()
        sc, res, frames = _approach(folder)
        print(f"camera worker: {len(frames)} frames of {sc.cameras[0].camera.name} "
              f"(2048 x 1536 JPEG) within {RANGE_M:.0f} m, rendered in "
              f"{time.perf_counter() - t:.1f} s; load average {os.getloadavg()[0]:.1f} on "
              f"{os.cpu_count()} cores")
        print("10 Hz, detector + filter consumer in real time (ms):")
        print(f"  {'mode':<8} {'proc':>5} {'skip':>5} {'fused':>5}  {'detect p50':>10} "
              f"{'cpu p50':>8} {'cpu p99':>8} "
              f"{'fix p50':>8} {'fix p99':>8}  {'e2e p50':>8} {'e2e p99':>8} {'e2e max':>8} "
              f"{'push p99':>8} {'lag max':>8}")
        for mode in (WorkerMode.THREAD, WorkerMode.PROCESS):
            r = _live(sc, res, folder, mode)
            s = r["stats"]
            lat = np.array(s.latency_ms)
            print(f"  {mode.value:<8} {s.processed:>5} {s.skipped:>5} {r['fused']:>5}  "
                  f"{s.percentile_ms(50, 'detect'):>10.1f} "
                  f"{s.percentile_ms(50, 'detect_cpu'):>8.1f} "
                  f"{s.percentile_ms(99, 'detect_cpu'):>8.1f} {_pct(lat, 50):>8.1f} "
                  f"{_pct(lat, 99):>8.1f}  {_pct(r['e2e'], 50):>8.1f} {_pct(r['e2e'], 99):>8.1f} "
                  f"{(r['e2e'].max() if len(r['e2e']) else float('nan')):>8.1f} "
                  f"{_pct(r['push'], 99):>8.1f} {r['lag_ms']:>8.1f}")
        print("  target (issue 9): capture -> fused p99 <= 40 ms; seed sensor 60 ms")
        cyc = _cycled(folder, frames, 30.0, CYCLE_S)
        cam = sc.cameras[0].camera
        for mode in (WorkerMode.THREAD, WorkerMode.PROCESS):
            rss = []
            worker = CameraWorker(ImageFolderSource(cyc), MarkerDetector(cam, sc.runway.marker),
                                  WorkerOptions(camera_name=cam.name, mode=mode))
            with worker:
                t0 = time.monotonic()
                n_rec = 0
                while not worker.finished:
                    n_rec += len(worker.get(timeout_s=0.05))
                    if not rss and time.monotonic() - t0 > 1.0:
                        rss.append(_rss_mb())
                rss.append(_rss_mb())
                s = worker.stats()
            print(f"30 Hz for {CYCLE_S:.0f} s, {mode.value}: {s.captured} captured, {s.processed} "
                  f"processed, {s.skipped} skipped ({s.skipped / max(s.captured, 1):.0%}), "
                  f"{s.dropped} dropped; fix p99 {s.percentile_ms(99):.1f} ms; RSS "
                  f"{rss[0]:.0f} MB at 1 s, {rss[-1]:.0f} MB at the end")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
