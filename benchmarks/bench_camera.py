"""The camera worker live: capture -> fix -> filter latency at 10 Hz, skips and memory at 30 Hz.

Figures (``python -m benchmarks camera``):

1. **10 Hz, end to end.** A ``septfonds-wide`` approach simulated from 220 m with every camera
   frame rendered (2048 x 1536 JPEG) inside 200 m, written as an image folder and played back
   at its own 10 Hz by the :class:`~runwaynav.camera_worker.CameraWorker` while a consumer
   thread feeds a ``NavigationFilter`` the simulation's IMU/GNSS/baro/ILS records in real time
   and pushes every exposure and fix as it arrives — the live loop of ``runwaynav live``. Per
   fix, p50/p99 of the stages of capture -> ``filter.push(fix)`` returned (fix gated and in
   the smoother's batch), readable when the load inflates the total: the wait for the
   detector, its wall and CPU time, the hand-off to the consumer (and how much of it the
   consumer spent inside a push with / without a smoother update), the fix's own push, and
   the end-to-end figure, plus the worst fix's stages; the filter's update p99 and "lag max"
   (how far the consumer fell behind the IMU's real time). Variants in the same run
   (:data:`VARIANTS`): the loop of the previous session, then the worker's warm-up, camera
   records first, a 1 ms thread switch interval, the detector in a process. Target of issue
   9: capture -> fused p99 <= 40 ms (the seed's sensor: 60 ms).
2. **30 Hz, detector too slow.** The same frames cycled at 30 Hz for 10 s with latest-frame-wins:
   frames captured / processed / skipped, and the process's resident memory at 1 s and at the
   end (no growth expected: one frame in the hand-off, bounded queues).

The machine is shared: the figures move with its load (printed with them).
"""
from __future__ import annotations

import os
import queue
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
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


@dataclass(frozen=True)
class Variant:
    """One configuration of the 10 Hz run (all in the same benchmark run, one after another).

    ``camera_first``: the consumer takes a ready camera record before each sensor record (else,
    as the first version of this loop, only after every sensor record due). ``switch_s``:
    ``sys.setswitchinterval`` during the run (None: Python's 5 ms). ``warm_up``: the worker's
    detector warm-up on the first frame."""

    name: str
    mode: WorkerMode
    camera_first: bool
    warm_up: bool
    switch_s: float | None = None


VARIANTS = (
    Variant("before: thread", WorkerMode.THREAD, False, False),
    Variant("thread+warm", WorkerMode.THREAD, False, True),
    Variant("thread+warm+first", WorkerMode.THREAD, True, True),
    Variant("thread+...+switch 1ms", WorkerMode.THREAD, True, True, 0.001),
    Variant("process+warm+first", WorkerMode.PROCESS, True, True),
)

#: the stages of one fix, ms (docs/live.md, "latency budget")
STAGES = ("wait", "detect", "detect_cpu", "handoff", "behind_update", "behind_push", "push", "e2e")


def _overlap_ns(a: int, b: int, spans: list[tuple[int, int, bool]], updated: bool) -> int:
    """Time within [a, b] the consumer spent in pushes that did (``updated``) or did not run a
    smoother update."""
    total = 0
    for s0, s1, up in reversed(spans):
        if s1 <= a:
            break
        if up is updated:
            total += max(0, min(b, s1) - max(a, s0))
    return total


def _live(sc, res, folder: Path, v: Variant, warm_image: np.ndarray) -> dict:
    """Worker + filter consumer in real time; the stages of each fix's latency."""
    from fusion.filter import NavigationFilter
    from fusion.options import FusionOptions

    cam = sc.cameras[0].camera
    inbox: queue.Queue = queue.Queue()
    worker = CameraWorker(ImageFolderSource(folder), MarkerDetector(cam, sc.runway.marker),
                          WorkerOptions(camera_name=cam.name, mode=v.mode, warm_up=v.warm_up),
                          on_record=lambda r: inbox.put(r))
    sensors = [r for r in res.records
               if not isinstance(r, (CameraExposure, VisionFix, CameraFrame))
               and type(r).__name__ not in ("Truth", "FrameTruth")]
    sensors.sort(key=lambda r: (_arrival(r), r.t_ns))
    filt = NavigationFilter(FusionOptions(), sc.runway, res.metadata, cameras={cam.name: cam})
    t_first = min(int(p.stem.split("_")[-1]) for p in folder.glob("*.jpg"))
    spans: list[tuple[int, int, bool]] = []  # the consumer's sensor pushes: start, end, updated
    fixes: list[tuple[VisionFix, int, int]] = []  # fix, its push's start and end
    lag_ms = 0.0

    def push_sensor(rec) -> None:
        last = filt.update_ms[-1] if filt.update_ms else None
        a = time.monotonic_ns()
        filt.push(rec)
        updated = bool(filt.update_ms) and filt.update_ms[-1] is not last  # a new float
        spans.append((a, time.monotonic_ns(), updated))

    def push_camera(rec) -> None:
        a = time.monotonic_ns()
        filt.push(rec)
        b = time.monotonic_ns()
        spans.append((a, b, False))
        if isinstance(rec, VisionFix):
            fixes.append((rec, a, b))

    # the records before the first frame first (the filter initialises on GNSS), as fast as it goes
    k = 0
    while k < len(sensors) and _arrival(sensors[k]) < t_first:
        filt.push(sensors[k])
        k += 1
    n_updates0 = len(filt.update_ms)
    old_switch = sys.getswitchinterval()
    load0 = os.getloadavg()[0]
    worker.start_detector(warm_image if v.warm_up else None)
    if v.switch_s is not None:
        sys.setswitchinterval(v.switch_s)
    worker.start()
    t0 = time.monotonic_ns()
    try:
        while not (worker.finished and inbox.empty()):
            now = time.monotonic_ns()
            due_t = t_first + (now - t0)
            while k < len(sensors) and _arrival(sensors[k]) <= due_t:
                while v.camera_first and not inbox.empty():
                    push_camera(inbox.get_nowait())
                lag_ms = max(lag_ms, (due_t - _arrival(sensors[k])) / 1e6)
                push_sensor(sensors[k])
                k += 1
            try:
                rec = inbox.get(timeout=0.002)
            except queue.Empty:
                continue
            push_camera(rec)
    finally:
        sys.setswitchinterval(old_switch)
        worker.close()
    s = worker.stats()
    timing = {t.frame_id: t for t in s.timings}
    stages: dict[str, list[float]] = {k: [] for k in STAGES}
    worst = None
    for fix, a, b in fixes:
        t = timing.get(int(fix.frame_id))
        if t is None:
            continue
        st = t.stages_ms()
        row = {"wait": st["wait"], "detect": st["detect"], "detect_cpu": st["detect_cpu"],
               "handoff": (a - t.done_ns) / 1e6,
               "behind_update": _overlap_ns(t.emitted_ns, a, spans, True) / 1e6,
               "behind_push": _overlap_ns(t.emitted_ns, a, spans, False) / 1e6,
               "push": (b - a) / 1e6, "e2e": (b - t.capture_ns) / 1e6}
        for key in STAGES:
            stages[key].append(row[key])
        if worst is None or row["e2e"] > worst["e2e"]:
            worst = row
    fused = filt.counts.get("vision", {}).get("fused", 0)
    upd = list(filt.update_ms)[n_updates0:] if len(filt.update_ms) < filt.update_ms.maxlen else []
    return {"stats": s, "stages": {k: np.array(x) for k, x in stages.items()}, "fused": fused,
            "lag_ms": lag_ms, "worst": worst, "update_ms": np.array(upd), "load": load0,
            "load_end": os.getloadavg()[0]}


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
        warm_image = cv2.imread(str(sorted(folder.glob("*.jpg"))[0]), cv2.IMREAD_GRAYSCALE)
        print("10 Hz, detector + filter consumer in real time; per fix, ms (p50 / p99):")
        print("  wait: capture -> detector start; detect: its wall time (cpu: its CPU time); "
              "handoff: detector done -> the fix's push starts, of it behind_update / "
              "behind_push: the consumer busy in a push with / without a smoother update; "
              "push: the fix's own push; e2e: capture -> that push returned")
        head = "".join(f"{k:>15}" for k in STAGES)
        print(f"  {'variant':<22} {'load':>9} {'proc':>4} {'skip':>4} {'fused':>5}{head}"
              f" {'update p99':>10} {'lag max':>7}")
        # RUNWAYNAV_CAMERA_ROUNDS=N: the variants N times in turn (the load moves between
        # rows; rounds interleave the comparison)
        rounds = max(1, int(os.environ.get("RUNWAYNAV_CAMERA_ROUNDS", "1")))
        for v in [v for _ in range(rounds) for v in VARIANTS]:
            r = _live(sc, res, folder, v, warm_image)
            s = r["stats"]
            cells = "".join(f"{_pct(r['stages'][k], 50):>7.1f}/{_pct(r['stages'][k], 99):<7.1f}"
                            for k in STAGES)
            print(f"  {v.name:<22} {r['load']:>4.1f}-{r['load_end']:<4.1f} {s.processed:>4} "
                  f"{s.skipped:>4} {r['fused']:>5}{cells} {_pct(r['update_ms'], 99):>10.1f} "
                  f"{r['lag_ms']:>7.1f}")
            w = r["worst"]
            if w is not None:
                print(f"  {'':<22} worst fix: " + ", ".join(f"{k} {w[k]:.1f}" for k in STAGES)
                      + (f"; warm-up {s.warm_up_ms:.0f} ms" if v.warm_up else ""))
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
                  f"{rss[0]:.0f} MB at 1 s, {rss[-1]:.0f} MB at the end; load average "
                  f"{os.getloadavg()[0]:.1f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
