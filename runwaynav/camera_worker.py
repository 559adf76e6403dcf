"""The camera worker: frames from a ``datasets.video`` source in, exposures and vision fixes out.

The filter must never wait for the detector. The worker runs the source and the detector on
their own threads (and the detector, on request, in its own process) and hands records back as
they happen — the delayed-measurement path of the filter for real:

- at capture, a :class:`~datasets.records.CameraExposure` (``t_ns`` = the frame's time mapped
  onto the consumer's clock, ``arrival_t_ns`` = when it was announced);
- when the detector is done, a :class:`~datasets.records.VisionFix` of the same ``t_ns`` and
  ``frame_id`` with ``arrival_t_ns = t_ns + (done - capture)``, both measured on the host's
  monotonic clock (capture: the grab for a device or stream, the frame's due time in a paced
  file; a file played at ``speed`` != 1 has that duration times ``speed``, on its own
  timeline). Frames without a detection give no fix (their reasons are counted). The
  statistics' latencies are wall-clock.

Hand-off: one slot between capture and detector. With :attr:`HandOff.LATEST` (the default, for
live use) a frame still waiting when the next is captured is replaced and counted as
``skipped``: nothing queues without bound when the camera is faster than the detector. With
:attr:`HandOff.BLOCK` (offline: every frame of a file processed) the capture waits instead.
Records wait for the consumer in a queue of ``queue_size``; beyond it the oldest are dropped
and counted.

File sources (video files, image folders) are paced at their own frame times (``realtime``,
``speed``) so they behave like a camera; live sources are paced by the device.

API (also used by ``runwaynav live --video`` and ``runwaynav vision-sensor``)::

    detector = MarkerDetector(camera, marker)
    with CameraWorker(open_video(spec), detector, WorkerOptions(camera_name="wide")) as worker:
        while not worker.finished:
            for record in worker.get(timeout_s=0.05):   # CameraExposure | VisionFix
                filt.push(record)
        for record in worker.get():                     # the last ones
            filt.push(record)
        print(worker.stats())                           # captured, processed, skipped, latency

``stats().timings`` says where each fix's time went (:class:`FixTiming`: the wait for the
detector, its wall and CPU time, the hand-off; ``docs/live.md``, "latency budget"). Or use
``get_items`` for ``(monotonic ns when produced, record)`` pairs, or pass ``on_record``
to be called (from the worker's threads) as soon as each record exists. ``options.clock``
(a ``datasets.video.ClockMap``) puts the frame times on the consumer's timeline — for a live
camera (host monotonic clock) next to an autopilot's IMU (its boot clock) the offset between
the two. ``get`` raises the source's ``DatasetError`` once everything before it has been
delivered.

Thread or process (``WorkerMode``): OpenCV releases the GIL, the detector's Python/numpy stages
mostly do not, so in a thread the detector competes with the consumer (the filter) for the
interpreter; in a process it does not, at the price of a copy of the grey image into shared
memory per frame. ``python -m benchmarks camera`` measures both. The process is started with
``multiprocessing``'s *spawn* method (never a fork of a process with running threads), so the
main script of a program using PROCESS mode needs the usual ``if __name__ == "__main__"`` guard.
"""
from __future__ import annotations

import enum
import itertools
import logging
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from datasets.camera import Camera
from datasets.errors import ConfigError, DatasetError, RunwaynavError
from datasets.records import CameraExposure, Record, VisionFix
from datasets.runway import Marker
from datasets.video import ClockMap, FrameSource, LiveSource, VideoFrame
from vision.warmup import WARM_UP_FILLS, synthetic_view

log = logging.getLogger("runwaynav.camera")

#: how long the detector process may take on a frame before it counts as dead, s
DETECT_TIMEOUT_S = 30.0
#: ... and on the warm-up, which may compile the detector's kernels (a stale numba cache: 14 s
#: of CPU measured at load 12 on 2 cores, 30 s of wall time)
WARM_UP_TIMEOUT_S = 300.0


class HandOff(enum.Enum):
    """What happens to a frame the detector has not started when the next one is captured."""

    LATEST = "latest"  # replaced by the newer frame, counted as skipped
    BLOCK = "block"  # the capture waits (offline processing of every frame)


class WorkerMode(enum.Enum):
    """Where the detector runs."""

    THREAD = "thread"
    PROCESS = "process"


@dataclass(frozen=True)
class WorkerOptions:
    """Settings of a :class:`CameraWorker`.

    Attributes:
        camera_name: the ``camera`` of the records (the filter's camera key). Default ``cam0``.
        mode: :class:`WorkerMode` (default THREAD).
        handoff: :class:`HandOff` (default LATEST: skip, never queue frames).
        realtime: pace file sources at their frame times (default True); live sources are
            always paced by the device.
        speed: playback speed factor of paced file sources (default 1.0).
        clock: maps the source's frame times onto the consumer's clock (default: identity).
        exposure_s: exposure duration written in the announcements, s (default 0: unknown).
        queue_size: records waiting for :meth:`CameraWorker.get`; beyond, the oldest are
            dropped and counted (default 1000).
        latency_window: latencies kept for the statistics (default 10000).
        max_frames: stop after this many captured frames (default None: the whole source).
        first_frame_id: ``frame_id`` of the source's first frame (default 0); frame k of the
            source is ``first_frame_id + k``.
        fix_latency_ms: None (default): each record arrives when it did on the host (measured,
            as above). A number: a modelled constant delay instead, for an offline run of a
            recorded video (``runwaynav analyze --video``), where the host's reading and
            hand-off waits are not the camera's: each exposure is announced at its capture
            (``arrival_t_ns = t_ns``) and each fix arrives this long after it; the records are
            then the same on every run. The statistics' latencies stay measured.
        warm_up: run the detector once in :meth:`CameraWorker.start_detector`, before the
            first frame (default True): its first call loads code and compiled kernels (the
            numba cache of ``vision.kernels``: 0.4-2.5 s measured on a first frame with a
            marker; 30-44 s in a fresh process whose cache is stale, which compiles them),
            which would otherwise be the first fix's latency and skip the frames behind it.
            On the image given to ``start_detector``, then, unless the marker was found in it,
            on synthetic views of the marker (:func:`vision.warmup.synthetic_view`; a frame
            without the marker warms only the early stages).
    """

    camera_name: str = "cam0"
    mode: WorkerMode = WorkerMode.THREAD
    handoff: HandOff = HandOff.LATEST
    realtime: bool = True
    speed: float = 1.0
    clock: ClockMap = field(default_factory=lambda: ClockMap.fixed(0))
    exposure_s: float = 0.0
    queue_size: int = 1000
    latency_window: int = 10_000
    max_frames: int | None = None
    first_frame_id: int = 0
    fix_latency_ms: float | None = None
    warm_up: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.camera_name, str) or not self.camera_name:
            raise ConfigError("camera worker", "camera_name", "must be a non-empty string")
        for name, cls in (("mode", WorkerMode), ("handoff", HandOff)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError("camera worker", name, f"must be a {cls.__name__}")
        where = "camera worker"
        if not (np.isfinite(self.speed) and 0.01 <= self.speed <= 1000):
            raise ConfigError(where, "speed", f"must be in [0.01, 1000], got {self.speed}")
        if not (np.isfinite(self.exposure_s) and 0 <= self.exposure_s < 1):
            raise ConfigError(where, "exposure_s", f"must be in [0, 1) s, got {self.exposure_s}")
        if not 1 <= self.queue_size <= 10_000_000:
            raise ConfigError(where, "queue_size", f"must be in [1, 1e7], got {self.queue_size}")
        if not 1 <= self.latency_window <= 10_000_000:
            raise ConfigError("camera worker", "latency_window", "must be within [1, 1e7]")
        if self.max_frames is not None and self.max_frames < 1:
            raise ConfigError("camera worker", "max_frames", f"must be >= 1, got {self.max_frames}")
        if not 0 <= self.first_frame_id < 2**31:
            raise ConfigError(where, "first_frame_id",
                              f"must be within [0, 2^31), got {self.first_frame_id}")
        if self.fix_latency_ms is not None and not (np.isfinite(self.fix_latency_ms)
                                                    and 0 <= self.fix_latency_ms <= 60_000):
            raise ConfigError(where, "fix_latency_ms",
                              f"must be within [0, 60000] ms, got {self.fix_latency_ms}")


@dataclass(frozen=True)
class WorkerStats:
    """Counters of a :class:`CameraWorker` (a snapshot).

    Attributes:
        captured: frames taken from the source (each announced by a CameraExposure).
        processed: frames the detector ran on.
        detected: processed frames with a fix.
        skipped: frames replaced in the hand-off before the detector took them.
        dropped: records dropped because the consumer did not call ``get`` in time.
        not_detected: reason -> count of processed frames without a fix.
        latency_ms: capture -> fix available, per detected frame (the last ``latency_window``).
        detect_ms: detector wall time per processed frame (same window).
        detect_cpu_ms: CPU time of the thread running the detector per processed frame (less
            dependent on the machine's load than the wall times; OpenCV's own worker threads
            are not included).
        late_ms_max: how far the pacing fell behind a file's frame times at worst, ms.
        finished: the source is exhausted and every taken frame is processed.
        error: the source's error, if it stopped on one.
        timings: :class:`FixTiming` of each fix (the last ``latency_window``).
        warm_up_ms: wall time of the detector's warm-up run (:meth:`CameraWorker.start_detector`),
            NaN when none ran.
        warm_up_detected: whether the warm-up found the marker (so every stage of the detector
            ran before the first frame), None when none ran.
        unreadable: images the source skipped because they could not be read or decoded
            (``FrameSource.unreadable``; the frames after them still come).
        decode_warnings: frames that decoded with codec warnings (a damaged JPEG: part of the
            picture may be wrong; ``VideoFrame.warnings``).
    """

    captured: int
    processed: int
    detected: int
    skipped: int
    dropped: int
    not_detected: dict[str, int]
    latency_ms: tuple[float, ...]
    detect_ms: tuple[float, ...]
    detect_cpu_ms: tuple[float, ...]
    late_ms_max: float
    finished: bool
    error: str | None
    timings: tuple[FixTiming, ...] = ()
    warm_up_ms: float = float("nan")
    warm_up_detected: bool | None = None
    unreadable: int = 0
    decode_warnings: int = 0

    def stage_percentile_ms(self, stage: str, q: float) -> float:
        """Percentile ``q`` of one stage of :meth:`FixTiming.stages_ms` over the fixes; NaN
        when there is none."""
        values = [t.stages_ms()[stage] for t in self.timings]
        return float(np.percentile(values, q)) if values else float("nan")

    def percentile_ms(self, q: float, which: str = "latency") -> float:
        """Percentile ``q`` (0..100) of ``latency_ms``, ``detect_ms`` or ``detect_cpu_ms``
        (``which``: latency, detect, detect_cpu); NaN when empty."""
        values = {"latency": self.latency_ms, "detect": self.detect_ms,
                  "detect_cpu": self.detect_cpu_ms}[which]
        return float(np.percentile(values, q)) if values else float("nan")

    def summary(self) -> dict[str, Any]:
        """A JSON-ready summary (percentiles instead of the raw latencies)."""
        return {
            "captured": self.captured, "processed": self.processed, "detected": self.detected,
            "skipped": self.skipped, "dropped": self.dropped,
            "unreadable": self.unreadable, "decode_warnings": self.decode_warnings,
            "not_detected": dict(self.not_detected),
            "latency_ms_p50": self.percentile_ms(50), "latency_ms_p99": self.percentile_ms(99),
            "latency_ms_max": max(self.latency_ms) if self.latency_ms else float("nan"),
            "detect_ms_p50": self.percentile_ms(50, "detect"),
            "detect_ms_p99": self.percentile_ms(99, "detect"),
            "detect_cpu_ms_p50": self.percentile_ms(50, "detect_cpu"),
            "detect_cpu_ms_p99": self.percentile_ms(99, "detect_cpu"),
            "late_ms_max": self.late_ms_max, "finished": self.finished, "error": self.error,
            "stages_ms": {stage: {"p50": self.stage_percentile_ms(stage, 50),
                                  "p99": self.stage_percentile_ms(stage, 99)}
                          for stage in ("wait", "detect", "detect_cpu", "emit")},
            "warm_up_ms": self.warm_up_ms, "warm_up_detected": self.warm_up_detected,
        }


@dataclass(frozen=True)
class FixTiming:
    """Where the time of one fix went, ``time.monotonic_ns()`` of the host (the stages of the
    latency budget, ``docs/live.md``).

    Attributes:
        frame_id: the fix's ``frame_id``.
        capture_ns: the frame's capture (as for the fix's latency).
        start_ns: the detector took the frame (``start - capture``: the wait in the hand-off
            slot, a previous frame still being detected, or the detector thread waiting for a
            CPU / the interpreter).
        done_ns: the detector returned (``done - start``: its wall time).
        emitted_ns: the fix was handed to the consumer (queue or ``on_record``).
        cpu_ns: the detector's CPU time on the frame (its thread, or the child process's).
    """

    frame_id: int
    capture_ns: int
    start_ns: int
    done_ns: int
    emitted_ns: int
    cpu_ns: int

    def stages_ms(self) -> dict[str, float]:
        """``wait``, ``detect`` (wall), ``detect_cpu``, ``emit``, ``capture_to_fix`` in ms."""
        return {"wait": (self.start_ns - self.capture_ns) / 1e6,
                "detect": (self.done_ns - self.start_ns) / 1e6, "detect_cpu": self.cpu_ns / 1e6,
                "emit": (self.emitted_ns - self.done_ns) / 1e6,
                "capture_to_fix": (self.emitted_ns - self.capture_ns) / 1e6}


@dataclass
class _Slot:
    frame: VideoFrame
    t_ns: int
    capture_mono_ns: int


class _ProcessDetector:
    """The detector in a child process; grey images travel through shared memory."""

    def __init__(self, detector: Any) -> None:
        import multiprocessing as mp
        from multiprocessing import shared_memory

        cam = detector.camera.intrinsics
        self._shape = (int(cam.height_px), int(cam.width_px))
        self._shm = shared_memory.SharedMemory(create=True, size=self._shape[0] * self._shape[1])
        ctx = mp.get_context("spawn")  # never fork a process with running threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_child_main, args=(child, detector, self._shm.name,
                                                           self._shape), daemon=True,
                                 name="runwaynav-detector")
        self._proc.start()
        child.close()
        if not self._conn.poll(60.0) or self._conn.recv() != "ready":
            self.close()
            raise RunwaynavError("the detector process did not start")
        self._buf = np.ndarray(self._shape, np.uint8, self._shm.buf)
        self.last_cpu_ns = 0  # CPU time of the last detect() in the child

    def detect(self, image: np.ndarray, timeout_s: float = DETECT_TIMEOUT_S) -> Any:
        from vision.detector import Detection
        from vision.image import ImageError, to_gray_u8

        try:
            gray = to_gray_u8(image)
        except ImageError as exc:
            return Detection.rejected(f"bad image: {exc}", 0)
        if gray.shape != self._shape:
            return Detection.rejected(f"bad image: {gray.shape[1]} x {gray.shape[0]} px, but the "
                                      f"camera is {self._shape[1]} x {self._shape[0]} px", 0)
        self._buf[...] = gray
        self._conn.send("frame")
        if not self._conn.poll(timeout_s):
            raise RunwaynavError(f"the detector process did not answer within {timeout_s:g} s")
        det, self.last_cpu_ns = self._conn.recv()
        return det

    def close(self) -> None:
        try:
            self._conn.send(None)
        except (OSError, ValueError, BrokenPipeError):
            pass
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=2.0)
        self._conn.close()
        self._buf = None
        self._shm.close()
        self._shm.unlink()


def _child_main(conn: Any, detector: Any, shm_name: str, shape: tuple[int, int]) -> None:
    from multiprocessing import shared_memory

    shm = shared_memory.SharedMemory(name=shm_name)
    try:
        image = np.ndarray(shape, np.uint8, shm.buf)
        conn.send("ready")
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                return
            if msg is None:
                return
            t0 = time.thread_time_ns()
            det = detector.detect(image)
            conn.send((det, time.thread_time_ns() - t0))
    finally:
        image = None
        shm.close()


class CameraWorker:
    """Frames from ``source`` through ``detector``; records via :meth:`get` or ``on_record``.

    Args:
        source: a ``datasets.video`` frame source (the worker closes it).
        detector: anything with ``detect(image) -> vision.Detection`` (a ``MarkerDetector``);
            in PROCESS mode it must be picklable and have ``camera`` (a ``MarkerDetector`` is).
        options: :class:`WorkerOptions`.
        on_record: called with each record as soon as it exists, from the worker's threads,
            instead of queueing it for :meth:`get`.
        on_detection: called from the detector's thread with ``(frame, detection, t_ns)`` for
            every processed frame (``t_ns``: its capture time on the consumer's clock), before
            its fix is emitted — e.g. to draw overlays of a few frames. It must be quick.
    """

    def __init__(self, source: FrameSource, detector: Any, options: WorkerOptions = WorkerOptions(),
                 on_record: Callable[[Record], None] | None = None,
                 on_detection: Callable[[VideoFrame, Any, int], None] | None = None) -> None:
        if not isinstance(source, FrameSource):
            raise TypeError(f"source must be a datasets.video.FrameSource, got {type(source)}")
        if not callable(getattr(detector, "detect", None)):
            raise TypeError("detector must have a detect(image) method")
        self.source = source
        self.options = options
        self._detector = detector
        self._on_record = on_record
        self._on_detection = on_detection
        self._lock = threading.Lock()
        self._slot_cv = threading.Condition(self._lock)
        self._out_cv = threading.Condition(threading.Lock())
        self._slot: _Slot | None = None
        self._queue: deque[tuple[int, Record]] = deque()
        self._capture_done = False
        self._finished = threading.Event()
        self._stop = threading.Event()
        self._error: DatasetError | None = None
        self._counts = Counter()
        self._reasons: Counter = Counter()
        self._latency_ms: deque[float] = deque(maxlen=options.latency_window)
        self._detect_ms: deque[float] = deque(maxlen=options.latency_window)
        self._detect_cpu_ms: deque[float] = deque(maxlen=options.latency_window)
        self._late_ms_max = 0.0
        self._timings: deque[FixTiming] = deque(maxlen=options.latency_window)
        self._warm_up_ms = float("nan")
        self._warm_up_detected: bool | None = None
        self._warmed = False
        self._detecting = False
        self._threads: list[threading.Thread] = []
        self._proc: _ProcessDetector | None = None
        self._started = False
        paced = options.realtime and not isinstance(source, LiveSource)
        self._paced_speed = float(options.speed) if paced else 1.0

    # --- life cycle ------------------------------------------------------------------------
    def start_detector(self, warm_image: np.ndarray | None = None) -> None:
        """Start the detector process now (PROCESS mode) and warm the detector up
        (``options.warm_up``: one detection on ``warm_image``, e.g. the source's first frame,
        then, while none finds the marker, on synthetic views of it
        (:func:`vision.warmup.synthetic_view`), so that every stage has run once), so that a
        later :meth:`start` of the capture does not wait for either (``runwaynav live`` starts
        the capture when the telemetry has begun, and must not stall then). Called by
        :meth:`start` if not before; once is enough."""
        if self.options.mode is WorkerMode.PROCESS and self._proc is None:
            self._proc = _ProcessDetector(self._detector)
        if self._warmed or not self.options.warm_up:
            return
        self._warmed = True
        camera = getattr(self._detector, "camera", None)
        marker = getattr(self._detector, "marker", None)
        views: Any = ()
        if isinstance(camera, Camera) and isinstance(marker, Marker):
            views = (synthetic_view(camera, marker, fill=f).image for f in WARM_UP_FILLS)
        images = itertools.chain([] if warm_image is None else [warm_image], views)
        t0 = time.monotonic_ns()
        for image in images:  # the synthetic views until one is detected (every stage ran)
            if self._proc is not None:  # a process that does not answer is dead: say so now
                det = self._proc.detect(image, timeout_s=WARM_UP_TIMEOUT_S)
            else:
                try:
                    det = self._detector.detect(image)
                except Exception:  # the real frames will say what is wrong
                    log.exception("camera detector warm-up failed")
                    break
            self._warm_up_detected = bool(getattr(det, "detected", False))
            if self._warm_up_detected:
                break
        self._warm_up_ms = (time.monotonic_ns() - t0) / 1e6

    def start(self) -> "CameraWorker":
        """Start the detector (process first, so no frame waits for its start) and the capture."""
        if self._started:
            raise RuntimeError("CameraWorker.start called twice")
        self._started = True
        self.start_detector()
        self._threads = [
            threading.Thread(target=self._detect_loop, name="camera-detect", daemon=True),
            threading.Thread(target=self._capture_loop, name="camera-capture", daemon=True)]
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        """Stop capturing, let the detector finish its frame, release everything."""
        self._stop.set()
        with self._slot_cv:
            self._slot_cv.notify_all()
        for t in self._threads:
            t.join(timeout=30.0)
        if self._proc is not None:
            self._proc.close()
            self._proc = None
        self.source.close()

    def __enter__(self) -> "CameraWorker":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def finished(self) -> bool:
        """The source is exhausted (or failed, or stopped) and the last frame is processed."""
        return self._finished.is_set()

    def wait(self, timeout_s: float) -> bool:
        """Wait until :attr:`finished`; returns it."""
        return self._finished.wait(timeout_s)

    @property
    def has_records(self) -> bool:
        """Records are waiting for :meth:`get` (a cheap check, no lock: a consumer busy with
        other work looks before each piece of it, so that a fix never waits behind a batch)."""
        return bool(self._queue)

    @property
    def detecting(self) -> bool:
        """The detector is working on a frame (a fix may come any moment)."""
        return self._detecting

    # --- consumer side -----------------------------------------------------------------------
    def get(self, timeout_s: float = 0.0) -> list[Record]:
        """Records produced since the last call, in order; waits up to ``timeout_s`` for one.

        Raises:
            DatasetError: the source failed, once every record before the failure is delivered.
        """
        return [rec for _, rec in self.get_items(timeout_s)]

    def get_items(self, timeout_s: float = 0.0) -> list[tuple[int, Record]]:
        """As :meth:`get`, with the ``time.monotonic_ns()`` at which each record was produced
        (as ``MavlinkLink.get_items``). For a fix, the capture happened
        ``arrival_t_ns - t_ns`` before it."""
        with self._out_cv:
            if not self._queue and timeout_s > 0 and not self._finished.is_set():
                self._out_cv.wait_for(lambda: bool(self._queue) or self._finished.is_set(),
                                      timeout=timeout_s)
            out = list(self._queue)
            self._queue.clear()
        if not out and self._error is not None and self._finished.is_set():
            raise self._error
        return out

    def stats(self) -> WorkerStats:
        with self._lock:
            c = self._counts
            return WorkerStats(c["captured"], c["processed"], c["detected"], c["skipped"],
                               c["dropped"], dict(self._reasons), tuple(self._latency_ms),
                               tuple(self._detect_ms), tuple(self._detect_cpu_ms),
                               self._late_ms_max, self._finished.is_set(),
                               None if self._error is None else str(self._error),
                               tuple(self._timings), self._warm_up_ms, self._warm_up_detected,
                               getattr(self.source, "unreadable", 0),
                               getattr(self.source, "decode_warnings", 0))

    # --- worker threads ----------------------------------------------------------------------
    def _emit(self, record: Record) -> int:
        """Hand ``record`` over; returns the ``time.monotonic_ns()`` it was handed over at."""
        now = time.monotonic_ns()
        if self._on_record is not None:
            self._on_record(record)
            return now
        with self._out_cv:
            if len(self._queue) >= self.options.queue_size:
                self._queue.popleft()
                with self._lock:
                    self._counts["dropped"] += 1
            self._queue.append((now, record))
            self._out_cv.notify_all()
        return now

    def _on_timeline(self, wall_ns: int) -> int:
        """A wall-clock duration on the frames' timeline (a file played at ``speed``)."""
        return wall_ns if self._paced_speed == 1.0 else int(round(wall_ns * self._paced_speed))

    def _capture_loop(self) -> None:
        o = self.options
        paced = o.realtime and not isinstance(self.source, LiveSource)
        start_mono = first_src = None
        try:
            for frame in self.source.frames():
                if self._stop.is_set():
                    break
                now = time.monotonic_ns()
                if paced:
                    if start_mono is None:
                        start_mono, first_src = now, frame.t_src_ns
                    due = start_mono + int((frame.t_src_ns - first_src) / o.speed)
                    if due > now:
                        self._stop.wait((due - now) / 1e9)
                        now = time.monotonic_ns()
                    else:
                        with self._lock:
                            self._late_ms_max = max(self._late_ms_max, (now - due) / 1e6)
                if frame.clock == "host":  # stamped with time.monotonic_ns() at the grab
                    now = min(now, frame.t_src_ns)
                t_ns = o.clock.to_autopilot_ns(frame.t_src_ns)
                self._announce(frame, t_ns, now)
                with self._slot_cv:
                    self._counts["captured"] += 1
                    if o.handoff is HandOff.BLOCK:
                        self._slot_cv.wait_for(lambda: self._slot is None or self._stop.is_set())
                    elif self._slot is not None:
                        self._counts["skipped"] += 1
                    self._slot = _Slot(frame, t_ns, now)
                    self._slot_cv.notify_all()
                    n = self._counts["captured"]
                if o.max_frames is not None and n >= o.max_frames:
                    break
        except DatasetError as exc:
            self._error = exc
            log.warning("camera source stopped: %s", exc)
        except Exception as exc:  # OpenCV and device errors are not all DatasetErrors
            log.exception("camera source %s failed", self.source.name)
            self._error = DatasetError(self.source.name, f"the source failed: "
                                       f"{type(exc).__name__}: {exc}")
        finally:
            with self._slot_cv:
                self._capture_done = True
                self._slot_cv.notify_all()

    def _announce(self, frame: VideoFrame, t_ns: int, capture_mono_ns: int) -> None:
        delay = (0 if self.options.fix_latency_ms is not None
                 else self._on_timeline(time.monotonic_ns() - capture_mono_ns))
        self._emit(CameraExposure(t_ns, t_ns + max(delay, 0), self.options.camera_name,
                                  self.options.first_frame_id + frame.index,
                                  self.options.exposure_s))

    def _detect_loop(self) -> None:
        from vision.detector import detection_to_vision_fix

        detector = self._proc if self._proc is not None else self._detector
        try:
            while True:
                with self._slot_cv:
                    self._slot_cv.wait_for(lambda: self._slot is not None or self._capture_done
                                           or self._stop.is_set())
                    slot, self._slot = self._slot, None
                    self._detecting = slot is not None
                    self._slot_cv.notify_all()
                if slot is None:
                    return
                t0 = time.monotonic_ns()
                cpu0 = time.thread_time_ns()
                try:
                    det = detector.detect(slot.frame.image)
                except Exception as exc:  # a detector that raises is a bug or a dead process
                    log.exception("camera detector failed on frame %d", slot.frame.index)
                    self._error = DatasetError(self.source.name, f"detector failed on frame "
                                               f"{slot.frame.index}: {type(exc).__name__}: {exc}")
                    self._stop.set()
                    return
                done = time.monotonic_ns()
                cpu_ns = (self._proc.last_cpu_ns if self._proc is not None
                          else time.thread_time_ns() - cpu0)
                fix: VisionFix | None = None
                reason = det.reason
                if self._on_detection is not None:
                    try:
                        self._on_detection(slot.frame, det, slot.t_ns)
                    except Exception:  # the observer's bug must not stop the camera
                        log.exception("on_detection failed on frame %d", slot.frame.index)
                if det.detected:
                    latency_ms = self.options.fix_latency_ms
                    delay = (self._on_timeline(done - slot.capture_mono_ns) if latency_ms is None
                             else int(round(latency_ms * 1e6)))
                    try:
                        fix = detection_to_vision_fix(
                            det, slot.t_ns, slot.t_ns + delay,
                            self.options.camera_name,
                            self.options.first_frame_id + slot.frame.index)
                    except ValueError as exc:  # a detection the record refuses: counted
                        reason = f"invalid fix: {exc}"
                with self._lock:
                    self._counts["processed"] += 1
                    self._detect_ms.append((done - t0) / 1e6)
                    self._detect_cpu_ms.append(cpu_ns / 1e6)
                    if fix is None:
                        self._reasons[reason] += 1
                    else:
                        self._counts["detected"] += 1
                        self._latency_ms.append((done - slot.capture_mono_ns) / 1e6)
                if fix is not None:
                    emitted = self._emit(fix)
                    timing = FixTiming(int(fix.frame_id), slot.capture_mono_ns, t0, done,
                                       emitted, int(cpu_ns))
                    with self._lock:
                        self._timings.append(timing)
                self._detecting = False  # after the hand-off: has_records or detecting holds
        finally:
            self._finished.set()
            with self._out_cv:
                self._out_cv.notify_all()
