"""``runwaynav live``: telemetry in over a live MAVLink link, the fused state out as MAVLink.

    runwaynav live CONNECTION [--out result.mcap] [--send CONNECTION] [--runway NAME|FILE]
                   [--accept-system N] [--signing-key-file KEY] [--duration-s S] ...

``CONNECTION`` is a pymavlink connection string (``udpin:0.0.0.0:14550``, ``tcp:host:5760``,
``/dev/ttyUSB0``). A receiver thread (:class:`datasets.mavlink_link.MavlinkLink`) reads and
decodes the telemetry, filters senders and signing, and queues the records (bounded,
drop-oldest, counted); the navigation filter runs on the main thread, one record at a time in
arrival order as ``runwaynav replay`` feeds a log. Each estimate is sent at once (rate-limited
to ``--rate-hz``) as ODOMETRY and GLOBAL_POSITION_INT with our HEARTBEAT and ESTIMATOR_STATUS
(:mod:`runwaynav.mavlink_out`, ``docs/live.md``), then written to the result MCAP on the same
topics as ``replay``.

The local frame: ``--runway``, else the stand-in site runway at the first 3-D GNSS fix
(:mod:`runwaynav.rig`). Records received before the frame exists are kept (bounded) and fed
once it does. The frame (and the decoder's metadata: baro QNH at that fix, IMU noise of logged
samples) is fixed when the first baro sample after the fix arrives, or 1 s of sender time after
it, so that it is the one ``replay`` of the recording chooses.

Recording: every accepted packet goes to ``PREFIX.received.tlog`` and every packet sent to
``PREFIX.sent.tlog`` (``--record PREFIX``; default the ``--out`` path without ``.mcap``).
``runwaynav replay PREFIX.received.tlog`` reproduces the session's estimates exactly when no
record was dropped and the sender did not reboot (see ``docs/live.md``).

Restarts: a sender reboot (its clock steps back) or more than ``--restart-gap-s`` of sender time
without IMU restarts the filter (a ``live_restart`` event; ODOMETRY ``reset_counter`` + 1).

A camera (``--video SOURCE --camera NAME|FILE [--marker NAME|FILE] --runway ...``): the
frames go through a :class:`runwaynav.camera_worker.CameraWorker` (latest-frame-wins: frames
the detector could not take are skipped and counted); each exposure is pushed when captured and
each fix when ready, ahead of the link's records waiting (a fix never waits behind a batch of
them; the filter places it at its capture time), both put on the autopilot's clock by
:class:`LiveCamera` (``--video-offset-ms``, else CAMERA_TRIGGER pairs, else the host clock:
``--video-clock``). The filter's camera is ``--camera`` with the
mount of its file's ``[extrinsics]``. The summary's ``camera`` entry has the counts, the clock
(mode, offset, uncertainty) and the capture -> fix and capture -> fused latencies.
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import signal
import sys
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

#: records kept while waiting for the local frame (older ones are dropped, counted)
PRE_ANCHOR_RECORDS = 20_000
#: latency samples the filter keeps per list in a live session (32 B each; replay's default is
#: fusion.filter.LATENCY_HISTORY, 100 000)
LIVE_LATENCY_HISTORY = 1000
#: outputs kept back from the result MCAP while packets are waiting (then written at once)
MAX_UNWRITTEN = 500
#: once behind by more than --max-age-s, drop down to records younger than max age / this
CATCH_UP_FRACTION = 10
#: sender time after the first 3-D fix at which the frame is fixed even without a baro sample
ANCHOR_WAIT_NS = 1_000_000_000
#: --video-clock auto: autopilot time after the first IMU sample within which a CAMERA_TRIGGER
#: must arrive for the frame clock to be fitted through triggers (else: the host clock)
TRIGGER_WAIT_NS = 5_000_000_000
#: frame / trigger pairs before the trigger fit is used; refitted with each pair up to the maximum
MIN_TRIGGER_PAIRS = 5
MAX_TRIGGER_PAIRS = 200
#: camera records held while the frame clock is not known yet (older ones dropped, counted)
HELD_CAMERA_RECORDS = 500
#: IMU samples over which the scatter of (autopilot time - host receive time) is measured
HOST_SCATTER_SAMPLES = 200
#: vision fixes waiting for their fusion status (for the capture -> fused latency)
WAITING_FIXES = 256
#: the C heap's free memory is given back to the system (glibc ``malloc_trim``) while the link
#: is idle, at most this often (s): glibc keeps what a transient peak freed (+4 MB after a
#: filter restart at a 4.5 s IMU gap in a 10-minute impaired flood, RSS stepped up for good)
HEAP_TRIM_EVERY_S = 10.0
#: while the detector works on a frame the main loop waits at most this long for the link, so
#: that a fix waits at most this long when the link is quiet (else 5 ms; docs/live.md, budget)
CAMERA_POLL_BUSY_S = 0.001
# Python's thread switch interval stays at its 5 ms: 1 ms (sys.setswitchinterval) took the
# wait behind the detector's interpreter off the fixes at load 15, but the link's receiver
# thread fell behind (the host clock's scatter 28 / 106 ms -> 200 / 232 ms, two runs each;
# docs/live.md, latency budget)


def register(sub) -> None:
    r = sub.add_parser("live", help="live MAVLink telemetry in, fused state out as MAVLink")
    r.add_argument("connection", help="pymavlink connection: udpin:0.0.0.0:14550, tcp:host:port, "
                   "/dev/ttyUSB0")
    r.add_argument("--out", default=None, help="result .mcap (estimates, statuses, events)")
    r.add_argument("--send", default=None, help="pymavlink connection for the output (e.g. "
                   "udpout:127.0.0.1:14551); default: reply on the input connection")
    r.add_argument("--record", default=None, help="prefix of the .received.tlog / .sent.tlog "
                   "recordings (default: --out without .mcap, else live-<UTC time>)")
    r.add_argument("--no-record", action="store_true", help="do not record the packets")
    r.add_argument("--runway", default=None, help="runway name or TOML file (default: a site "
                   "frame at the first 3-D GNSS fix)")
    r.add_argument("--baud", type=int, default=57600, help="serial baud rate")
    r.add_argument("--accept-system", type=int, default=None,
                   help="system id to accept (default: the first HEARTBEAT's)")
    r.add_argument("--accept-component", type=int, default=None, help="component id to accept")
    r.add_argument("--signing-key-file", default=None,
                   help="file holding the 32-byte MAVLink 2 signing key (raw, or 64 hex digits)")
    r.add_argument("--system-id", type=int, default=1, help="our system id (default 1)")
    r.add_argument("--component-id", type=int, default=197,
                   help="our component id (default 197, MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)")
    r.add_argument("--messages", default="odometry,global_position_int",
                   help="per-estimate messages: odometry, global_position_int (comma separated)")
    r.add_argument("--rate-hz", type=float, default=50.0,
                   help="most estimates sent per second (0: every estimate)")
    r.add_argument("--global-position-hz", type=float, default=10.0,
                   help="most GLOBAL_POSITION_INT per second")
    r.add_argument("--status-hz", type=float, default=5.0, help="ESTIMATOR_STATUS rate")
    r.add_argument("--output-timeout-s", type=float, default=0.5,
                   help="no estimate for this long: the output is stale (status says so)")
    r.add_argument("--queue-size", type=int, default=2000,
                   help="records waiting for the filter; beyond it the oldest are dropped")
    r.add_argument("--gnss-latency-ms", type=float, default=None,
                   help="GNSS receiver latency subtracted from fix times (default: the "
                   "telemetry's metadata, e.g. the autopilot's delay parameter; else 0)")
    r.add_argument("--max-age-s", type=float, default=0.5,
                   help="drop (and count) records that waited longer than this for the filter: "
                   "when the machine cannot keep up, the newest data is used (0: never drop)")
    r.add_argument("--restart-gap-s", type=float, default=1.0,
                   help="restart the filter after this much sender time without IMU")
    r.add_argument("--estimator", choices=("graph", "ekf"), default="graph")
    r.add_argument("--config", default=None, help="fusion options TOML")
    from runwaynav.commands.replay import add_integrity_arguments
    add_integrity_arguments(r)
    r.add_argument("--duration-s", type=float, default=None, help="stop after this wall time")
    r.add_argument("--idle-exit-s", type=float, default=None,
                   help="stop after this long without a packet (once one has arrived)")
    r.add_argument("--json", default=None, help="write the session summary JSON here")
    v = r.add_argument_group("camera (docs/live.md, 'A camera')")
    v.add_argument("--video", default=None, metavar="SOURCE",
                   help="frames to detect the marker in: image folder, video file, device number "
                   "or stream URL (needs --runway and --camera)")
    v.add_argument("--camera", default=None, metavar="NAME|FILE",
                   help="camera model with its mount (the TOML's [extrinsics])")
    v.add_argument("--marker", default=None, metavar="NAME|FILE",
                   help="threshold marker to detect (default: the runway's)")
    v.add_argument("--video-offset-ms", type=float, default=None,
                   help="known offset: autopilot time = frame time + this (default: estimated, "
                   "see --video-clock)")
    v.add_argument("--video-clock", choices=("auto", "trigger", "host"), default="auto",
                   help="without --video-offset-ms: fit through the telemetry's CAMERA_TRIGGERs "
                   "(trigger), the host clock at the first IMU sample (host), or triggers when "
                   "one comes within 5 s of telemetry, else the host clock (auto, the default)")
    v.add_argument("--video-mode", choices=("thread", "process"), default="thread",
                   help="run the detector in a thread or its own process (default thread)")
    r.set_defaults(func=run)


# --- the camera (--video) ----------------------------------------------------------------------
def _trim_fifo(d: dict, keep: int) -> None:
    """Drop the oldest entries of an insertion-ordered dict down to ``keep``."""
    while len(d) > keep:
        del d[next(iter(d))]


def _finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def _peeked(source: Any) -> Any:
    """A file source whose first frame has been read, so that its time is known before the
    capture starts; the frames are yielded unchanged."""
    from datasets.errors import DatasetError
    from datasets.video import FrameSource

    class Peeked(FrameSource):
        def __init__(self) -> None:
            super().__init__(source.name)
            self._it = source.frames()
            try:
                self._first: Any = next(self._it)
            except StopIteration:
                raise DatasetError(source.name, "no frame in the video source") from None
            self.first_t_src_ns = int(self._first.t_src_ns)
            self.first_image = self._first.image

        def frames(self):  # type: ignore[no-untyped-def]
            first, self._first = self._first, None
            if first is not None:
                yield first
            yield from self._it

        def close(self) -> None:
            source.close()

    return Peeked()


class LiveCamera:
    """``--video``: the camera worker, the clock of its frames, its records on the autopilot's
    clock.

    The worker's own clock is the identity (frame times as the source gives them); this class
    maps each exposure and fix with the :class:`datasets.video.ClockMap` once it is known:

    * ``fixed``: ``--video-offset-ms``;
    * ``camera_trigger``: the telemetry's CAMERA_TRIGGERs (``CameraExposure`` records of the link,
      not fused themselves), paired with the frames by :func:`datasets.video.pair_triggers`
      (the first frame is the first trigger received, ``s0``; then each frame the trigger
      nearest its mapped time, so dropped frames, lost or duplicated triggers do not shift the
      pairs; offset only) once :data:`MIN_TRIGGER_PAIRS` pairs exist, refitted with each new
      frame or trigger while the first :data:`MAX_TRIGGER_PAIRS` frames come in
      (``--video-clock trigger`` waits for them however long it takes; ``auto`` takes them
      when the first comes in time);
    * ``host``: ``--video-clock host``, or (``auto``) no trigger within :data:`TRIGGER_WAIT_NS`
      of autopilot time after the first IMU sample: the host clock at that sample,
      ``t_ap = t_ap1 + (host - host_recv1)``; the link's latency of that sample is in the
      offset (not observable), the uncertainty reported is the scatter of ``t_ap - host_recv``
      over the first :data:`HOST_SCATTER_SAMPLES` IMU samples.

    When the capture starts: a device or stream at the first IMU sample (fixed, host) or the
    first trigger; a file (paced at its frame times like a camera) when the autopilot's clock
    reaches the first frame's mapped time (fixed), at the first trigger (camera_trigger), or at
    the decision for the host clock (its first frame is then taken as captured then).
    """

    def __init__(self, args: argparse.Namespace, camera: Any, marker: Any) -> None:
        from datasets.video import LiveSource, open_video
        from runwaynav.camera_worker import CameraWorker, WorkerMode, WorkerOptions
        from vision import MarkerDetector

        self.camera = camera
        self.spec = str(args.video)
        source = open_video(args.video)
        self.device = isinstance(source, LiveSource)
        self.first_t_src_ns: int | None = None
        #: the detector's warm-up image (a file's first frame; None: a black frame)
        self.warm_image: Any = None
        if not self.device:
            try:
                source = _peeked(source)
            except BaseException:
                source.close()
                raise
            self.first_t_src_ns = source.first_t_src_ns
            self.warm_image = source.first_image
            source.first_image = None
        self.worker = CameraWorker(source, MarkerDetector(camera, marker), WorkerOptions(
            camera_name=camera.name, mode=WorkerMode(args.video_mode)))
        self.mode: str | None = None
        self.wanted = args.video_clock  # auto, trigger, host
        self.clock: Any = None
        if args.video_offset_ms is not None:
            from datasets.video import ClockMap

            self.mode = "fixed"
            self.clock = ClockMap.fixed(int(round(args.video_offset_ms * 1e6)))
        self.started = False
        self.start_t_ap_ns: int | None = None
        self._imu1: tuple[int, int] | None = None  # (autopilot t_ns, host receive ns)
        self._host_d: list[float] = []  # t_ap - host receive, first IMU samples
        self._latest_ap_ns: int | None = None
        self._triggers: list[tuple[int, int]] = []  # (seq, autopilot t_ns), bounded
        self._first_seq: int | None = None
        self.triggers = 0
        self.pairing: Any = None  # the datasets.video.TriggerPairing of the clock in use
        self._frames: dict[int, int] = {}  # frame index -> source t_ns, for the trigger fit
        self._new_pairs = False  # a trigger or a frame since the last fit
        self._capture0_mono_ns: int | None = None
        self._held: deque = deque(maxlen=HELD_CAMERA_RECORDS)
        self.held_dropped = 0
        self.unmappable = 0
        self.waiting: dict[int, tuple[int, int]] = {}  # fix t_ns -> host (capture, ready) ns
        self.fused_latency = LatencyHistogram()  # capture -> fused
        self.ready_to_fused = LatencyHistogram()  # the detector's result -> fused
        self.error: str | None = None

    # --- telemetry side ---------------------------------------------------------------------
    def on_link_record(self, rec: Any, recv_ns: int) -> bool:
        """Note a link record; True when it is the camera's (a trigger: used for the clock,
        not pushed to the filter, which gets the worker's exposure of that frame)."""
        from datasets.records import CameraExposure, ImuSample

        if isinstance(rec, CameraExposure):
            self.triggers += 1
            seq = int(rec.frame_id)
            if self._first_seq is None:
                self._first_seq = seq
            if len(self._triggers) < 4 * MAX_TRIGGER_PAIRS:  # enough for the frames fitted
                self._triggers.append((seq, int(rec.t_ns)))
                self._new_pairs = True
            return True
        if isinstance(rec, ImuSample):
            t = int(rec.t_ns)
            if self._imu1 is None:
                self._imu1 = (t, recv_ns)
            if len(self._host_d) < HOST_SCATTER_SAMPLES:
                self._host_d.append(float(t - recv_ns))
            self._latest_ap_ns = t if self._latest_ap_ns is None else max(self._latest_ap_ns, t)
        return False

    def poll(self) -> None:
        """Start the capture when it is due (see the class doc)."""
        if self.started or self._imu1 is None:
            return
        if self.mode == "fixed":
            due = (self.device or self._latest_ap_ns is None
                   or self._latest_ap_ns >= self.clock.to_autopilot_ns(self.first_t_src_ns))
        elif self._first_seq is not None and self.wanted != "host":
            self.mode, due = "camera_trigger", True
        elif self.wanted == "host" or (
                self.wanted == "auto" and self._latest_ap_ns is not None
                and self._latest_ap_ns - self._imu1[0] >= TRIGGER_WAIT_NS):
            self.mode, due = "host", True
        else:
            due = False  # waiting for a trigger
        if due:
            self.start_t_ap_ns = self._latest_ap_ns
            self.worker.start()
            self.started = True
            print(f"live: camera {self.camera.name} started ({self.mode} clock)", file=sys.stderr)

    def _fit_triggers(self) -> None:
        from datasets.video import pair_triggers

        if self._first_seq is None or not self._frames:
            return
        frames = [self._frames[k] for k in sorted(self._frames)]
        p = pair_triggers(frames, [s for s, _ in self._triggers], [t for _, t in self._triggers],
                          first_seq=self._first_seq, with_drift=False, min_pairs=MIN_TRIGGER_PAIRS)
        if p.clock is not None and (self.clock is None or self.clock.pairs_used < p.pairs_used):
            self.clock = p.clock
            self.pairing = p

    # --- worker side ------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        """The worker has records for :meth:`take` (cheap: looked at before each link record)."""
        return self.started and self.worker.has_records

    @property
    def busy(self) -> bool:
        """A fix may come any moment (the detector is working on a frame)."""
        return self.started and (self.worker.detecting or self.worker.has_records)

    def take(self) -> list[tuple[int, Any]]:
        """The worker's new records, mapped onto the autopilot's clock (``(produced ns,
        record)``), plus those held until the clock was known."""
        from datasets.errors import DatasetError
        from datasets.records import CameraExposure

        if not self.started:
            return []
        try:
            items = self.worker.get_items()
        except DatasetError as exc:  # the source failed: counted, the session goes on
            if self.error is None:
                self.error = str(exc)
                print(f"live: camera stopped: {exc}", file=sys.stderr)
            items = []
        for produced, rec in items:
            if isinstance(rec, CameraExposure):
                capture = produced - (rec.arrival_t_ns - rec.t_ns)
                if self._capture0_mono_ns is None:
                    self._capture0_mono_ns = capture
                if self.mode == "camera_trigger" and len(self._frames) < MAX_TRIGGER_PAIRS:
                    self._frames[int(rec.frame_id)] = int(rec.t_ns)
                    self._new_pairs = True
            if len(self._held) == self._held.maxlen:
                self.held_dropped += 1
            self._held.append((produced, rec))
        if self.mode == "camera_trigger" and self._new_pairs:
            self._new_pairs = False
            self._fit_triggers()
        if self.mode == "host" and self.clock is None and self._capture0_mono_ns is not None:
            from datasets.video import ClockMap

            t_ap1, recv1 = self._imu1  # type: ignore[misc]
            t_src0 = (self.first_t_src_ns if self.first_t_src_ns is not None
                      else self._held[0][1].t_ns)  # a device: the first exposure's
            self.clock = ClockMap.fixed(t_ap1 - recv1 + self._capture0_mono_ns - t_src0)
        if self.clock is None:
            return []
        out = []
        while self._held:
            produced, rec = self._held.popleft()
            mapped = self._map(rec, produced)
            if mapped is not None:
                out.append((produced, mapped))
        return out

    def _map(self, rec: Any, produced_ns: int) -> Any:
        """``rec`` on the autopilot's clock (None, counted, when it would be before its start);
        for a fix, its host capture time is kept for the capture -> fused latency."""
        from dataclasses import replace

        from datasets.records import VisionFix

        t = self.clock.to_autopilot_ns(rec.t_ns)
        arrival = self.clock.to_autopilot_ns(rec.arrival_t_ns)
        if t < 0:
            self.unmappable += 1  # before the autopilot's clock began: an offset that is wrong
            return None
        shift = self._first_seq if self.mode == "camera_trigger" and self._first_seq else 0
        mapped = replace(rec, t_ns=t, arrival_t_ns=max(arrival, t), frame_id=rec.frame_id + shift)
        if isinstance(rec, VisionFix):
            self.waiting[t] = (produced_ns - (rec.arrival_t_ns - rec.t_ns), produced_ns)
            _trim_fifo(self.waiting, WAITING_FIXES)
        return mapped

    def on_outputs(self, outs: list[Any]) -> None:
        """The vision statuses of a push: the capture -> fused latency of each fused fix."""
        from fusion.outputs import AidStatus

        now = time.monotonic_ns()
        for o in outs:
            if isinstance(o, AidStatus) and o.sensor == "vision":
                times = self.waiting.pop(int(o.t_ns), None)
                if times is not None and o.fused:
                    self.fused_latency.add(now - times[0])
                    self.ready_to_fused.add(now - times[1])

    def summary(self) -> dict[str, Any]:
        import numpy as np

        st = self.worker.stats().summary()
        ex = self.camera.extrinsics
        clock: dict[str, Any] = {"mode": self.mode, "offset_ms": None, "offset_sigma_ms": None}
        if self.clock is not None:
            c = self.clock
            clock.update(offset_ms=c.offset_ns / 1e6, offset_sigma_ms=c.offset_sigma_ns / 1e6,
                         drift_ppm=c.drift * 1e6, pairs_used=c.pairs_used,
                         residual_rms_ms=c.residual_rms_ns / 1e6)
            if self.mode == "host":
                d = np.asarray(self._host_d)
                clock["offset_sigma_ms"] = float(np.std(d)) / 1e6 if len(d) > 1 else None
                clock["note"] = ("host clock at the first IMU sample; sigma: scatter of autopilot "
                                 f"time - host receive time over {len(d)} IMU samples (a constant "
                                 "link latency is in the offset and not in sigma)")
            elif self.mode == "fixed":
                clock["note"] = "--video-offset-ms (declared exact)"
            else:
                clock["note"] = (f"fit through {c.pairs_used} frame / CAMERA_TRIGGER pairs "
                                 f"(first frame = trigger seq {self._first_seq}, then the trigger "
                                 "nearest each frame's mapped time); sigma = residual RMS / sqrt(n)")
                if self.pairing is not None:
                    clock["pairing"] = self.pairing.summary()
        return {
            "source": self.spec, "camera": self.camera.name,
            "mount": {"from": "the camera file's [extrinsics]",
                      "R_BtoC_rpy_deg": [float(a) for a in ex.mount_deg],
                      "p_CinB_m": [float(a) for a in ex.p_CinB_m]},
            "captured": st["captured"], "processed": st["processed"], "skipped": st["skipped"],
            "detected": st["detected"], "dropped": st["dropped"],
            "not_detected": st["not_detected"],
            "held_dropped": self.held_dropped, "unmappable": self.unmappable,
            "latency_capture_to_fix_ms": {k: _finite_or_none(st[f"latency_ms_{k}"])
                                          for k in ("p50", "p99", "max")},
            "detect_ms": {k: _finite_or_none(st[f"detect_ms_{k}"]) for k in ("p50", "p99")},
            # the worker's stages of each fix (capture -> detector start, its wall and CPU
            # time, done -> handed over); after the hand-off: latency_fix_to_fused_ms
            "stages_ms": {k: {q: _finite_or_none(x) for q, x in v.items()}
                          for k, v in st["stages_ms"].items()},
            "warm_up_ms": _finite_or_none(st["warm_up_ms"]),
            "latency_capture_to_fused_ms": self.fused_latency.summary(),
            "latency_fix_to_fused_ms": self.ready_to_fused.summary(),
            "clock": clock, "triggers_received": self.triggers,
            "start_t_ap_ns": self.start_t_ap_ns, "error": self.error or st["error"],
        }

    def close(self) -> None:
        self.worker.close()


# --- memory ------------------------------------------------------------------------------------------
def _malloc_trim() -> Any:
    """glibc's ``malloc_trim`` of this process, or None where the C library has none."""
    import ctypes

    try:
        fn = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


class HeapTrimmer:
    """Gives the C heap's free memory back to the system at most every ``every_s`` seconds.

    A transient peak of C memory (GTSAM, numpy) that is freed stays in the process: glibc keeps
    freed chunks below memory still in use, so the resident size steps up at each new peak and
    never comes down though nothing leaks (the 10-minute impaired flood: in use flat at
    51.5 +- 0.5 MB, free 3.5 -> 7.7 MB at one restart, RSS +3.7 MB). ``malloc_trim(0)`` returns
    the free pages (0.3-0.5 ms for 4 MB, 14 us with nothing to return); the live loop calls
    :meth:`maybe_trim` when no packet is waiting. Without glibc it does nothing
    (``available`` False)."""

    def __init__(self, every_s: float = HEAP_TRIM_EVERY_S,
                 clock: Any = time.monotonic) -> None:
        self.every_s = float(every_s)
        self._clock = clock
        self._next = clock() + self.every_s
        self._fn = _malloc_trim()
        self.trims = 0
        self.released = 0  # trims after which glibc said memory was returned

    @property
    def available(self) -> bool:
        return self._fn is not None

    def maybe_trim(self) -> bool:
        """Trim if ``every_s`` passed since the last one; True if it trimmed."""
        now = self._clock()
        if self._fn is None or now < self._next:
            return False
        self._next = now + self.every_s
        self.trims += 1
        self.released += bool(self._fn(0))
        return True

    def summary(self) -> dict[str, Any]:
        return {"available": self.available, "every_s": self.every_s, "trims": self.trims,
                "released": self.released}


# --- latency statistics with bounded memory ---------------------------------------------------------
class LatencyHistogram:
    """Latencies in log-spaced bins (1 % wide, 1 µs to 1000 s): percentiles within 1 % with
    flat memory, however long the session."""

    RATIO = 1.01
    MIN_NS = 1_000
    BINS = 2100  # 1 µs * 1.01^2100 > 1000 s

    def __init__(self) -> None:
        import numpy as np

        self._h = np.zeros(self.BINS + 1, dtype=np.int64)
        self._log_ratio = math.log(self.RATIO)
        self.count = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        ns = max(int(ns), 0)
        k = 0 if ns <= self.MIN_NS else int(math.log(ns / self.MIN_NS) / self._log_ratio) + 1
        self._h[min(k, self.BINS)] += 1
        self.count += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile_ms(self, q: float) -> float | None:
        """The upper edge of the bin holding the q-th percentile (capped at the maximum)."""
        import numpy as np

        if self.count == 0:
            return None
        k = int(np.searchsorted(np.cumsum(self._h), max(math.ceil(q / 100.0 * self.count), 1)))
        edge_ns = self.MIN_NS * self.RATIO ** k
        return min(edge_ns, self.max_ns) / 1e6

    def summary(self) -> dict[str, Any]:
        return {"count": self.count, "median": self.percentile_ms(50), "p99": self.percentile_ms(99),
                "max": self.max_ns / 1e6 if self.count else None}


def _signing_key(path: str | None) -> bytes | None:
    from datasets.errors import ConfigError

    if path is None:
        return None
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigError(path, "signing key", f"cannot read: {exc.strerror or exc}") from None
    text = raw.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(raw) == 32:
        return raw
    raise ConfigError(path, "signing key", f"must hold 32 raw bytes or 64 hex digits, got {len(raw)} bytes")


class LiveSession:
    """The live loop: link in, filter, sender out, recordings. ``run()`` returns the summary."""

    def __init__(self, args: argparse.Namespace) -> None:
        from datasets.errors import ConfigError
        from datasets.mavlink_link import LinkOptions, MavlinkLink
        from fusion.options import FusionOptions, load_fusion_options
        from runwaynav.mavlink_out import OutputOptions

        # import the filter now (GTSAM takes a second to load), not when the first fix arrives
        import fusion.filter  # noqa: F401
        import runwaynav.commands.replay  # noqa: F401
        import runwaynav.rig  # noqa: F401

        self.args = args
        self.options = load_fusion_options(args.config) if args.config else FusionOptions()
        key = _signing_key(args.signing_key_file)
        messages = tuple(m.strip().lower() for m in args.messages.split(",") if m.strip())
        self.out_options = OutputOptions(
            args.system_id, args.component_id, messages, rate_hz=args.rate_hz,
            global_position_hz=args.global_position_hz, status_hz=args.status_hz,
            timeout_s=args.output_timeout_s, signing_key=key)
        lat = args.gnss_latency_ms
        for flag, value, lo, hi in (("--restart-gap-s", args.restart_gap_s, 0.05, 3600.0),
                                    ("--gnss-latency-ms", lat, 0.0, 5000.0),
                                    ("--max-age-s", args.max_age_s, 0.0, 3600.0)):
            if value is not None and not (math.isfinite(value) and lo <= value <= hi):
                raise ConfigError("command line", flag, f"must be within [{lo:g}, {hi:g}], got {value}")
        self.max_age_ns = int(args.max_age_s * 1e9)
        self.camera: LiveCamera | None = self._camera(args)
        self.too_late = 0
        self._behind = False
        self.pre_fed = 0
        self._first_records: list[Any] = []
        self.integrity_note = ""
        self.integrity: dict[str, Any] = {"statuses": 0, "available": 0, "alerts": 0,
                                          "excluded": [], "last": None}
        if args.no_record:
            self.prefix = None
        elif args.record:
            self.prefix = args.record
        elif args.out:
            self.prefix = str(Path(args.out).with_suffix(""))
        else:
            self.prefix = time.strftime("live-%Y%m%dT%H%M%SZ", time.gmtime())
        self.received_path = f"{self.prefix}.received.tlog" if self.prefix else None
        self.sent_path = f"{self.prefix}.sent.tlog" if self.prefix else None
        own = ((args.system_id, args.component_id),)
        try:
            self.link = MavlinkLink(LinkOptions(
                args.connection, baud=args.baud, accept_system=args.accept_system,
                accept_component=args.accept_component, signing_key=key,
                queue_size=args.queue_size,
                record_to=Path(self.received_path) if self.received_path else None,
                ignore_ids=own,
                **({"camera_name": self.camera.camera.name} if self.camera else {})))
        except BaseException:
            if self.camera is not None:
                self.camera.close()  # the source is open
            raise
        self.filt: Any = None
        self.fusion_options = self.options
        self.gnss_shift_ns = 0
        self.rig: Any = None
        self.metadata: dict[str, str] = {}
        self.writer: Any = None  # the result MCAP (fusion.outputs.ResultMcapWriter)
        self.sender: Any = None
        self._out_conn: Any = None
        self.pre: deque = deque(maxlen=PRE_ANCHOR_RECORDS)
        self.pre_dropped = 0
        self._fix: Any = None
        self._first_t_ns: int | None = None
        self._last_imu_ns: int | None = None
        self.restarts: deque[dict[str, Any]] = deque(maxlen=100)  # the latest; all are counted
        self.restart_count = 0
        self.link_events: Counter = Counter()
        self.sent_latency = LatencyHistogram()
        self.processed_latency = LatencyHistogram()
        self.cpu_latency = LatencyHistogram()
        self.counts: Counter = Counter()
        self.last_t_ns = 0
        self._stop = False
        self._unwritten: list[Any] = []
        self.heap = HeapTrimmer()

    @staticmethod
    def _camera(args: argparse.Namespace) -> "LiveCamera | None":
        """The ``--video`` camera, or None; a bad combination of options is a ConfigError."""
        from datasets.camera import load_camera
        from datasets.errors import ConfigError
        from datasets.runway import load_marker, load_runway

        if args.video is None:
            for flag in ("camera", "marker", "video_offset_ms"):
                if getattr(args, flag) is not None:
                    raise ConfigError("command line", "--" + flag.replace("_", "-"),
                                      "only with --video")
            return None
        if args.runway is None:
            raise ConfigError("command line", "--video", "needs --runway NAME|FILE (a vision fix "
                              "is a pose in the runway's frame)")
        if args.camera is None:
            raise ConfigError("command line", "--video", "needs --camera NAME|FILE")
        off = args.video_offset_ms
        if off is not None and not (math.isfinite(off) and abs(off) <= 1e9):
            raise ConfigError("command line", "--video-offset-ms",
                              f"must be finite and within +-1e9 ms, got {off}")
        if off is not None and args.video_clock != "auto":
            raise ConfigError("command line", "--video-clock",
                              "a given --video-offset-ms is the clock: give one of the two")
        camera = load_camera(args.camera)
        marker = load_marker(args.marker) if args.marker else load_runway(args.runway).marker
        return LiveCamera(args, camera, marker)

    # --- output connection ------------------------------------------------------------------
    def _open_output(self) -> None:
        from datasets.errors import DatasetError
        from runwaynav.mavlink_out import StateSender

        if self.args.send:
            from pymavlink import mavutil
            try:
                conn = mavutil.mavlink_connection(self.args.send, baud=self.args.baud,
                                                  source_system=self.args.system_id,
                                                  source_component=self.args.component_id,
                                                  autoreconnect=True)
            except Exception as exc:  # pymavlink raises OSError, ValueError, serial errors
                raise DatasetError(self.args.send, f"cannot open the output link: {exc}") from exc
            self._out_conn = conn

            def write(buf: bytes) -> bool:
                try:
                    conn.write(buf)
                    return True
                except (OSError, ValueError):
                    return False
        else:
            write = self.link.send
        self.sender = StateSender(self.out_options, write, record_to=self.sent_path)

    # --- the frame and the filter ------------------------------------------------------------
    def _anchor_ready(self, rec: Any) -> bool:
        """True once the frame can be fixed as ``replay`` fixes it (see the module doc)."""
        from datasets.records import BaroSample, GnssFix, GnssFixType

        t = int(getattr(rec, "t_ns", 0))
        if self._first_t_ns is None:
            self._first_t_ns = t
        if self._fix is None:
            if isinstance(rec, GnssFix) and rec.fix_type >= GnssFixType.FIX_3D:
                self._fix = rec
            # a given runway needs no fix: start after a while without one (vision-only)
            return self.args.runway is not None and t - self._first_t_ns >= 5 * ANCHOR_WAIT_NS
        if isinstance(rec, BaroSample) and rec.t_ns >= self._fix.t_ns:
            return True
        return t >= self._fix.t_ns + ANCHOR_WAIT_NS

    def _start_filter(self) -> None:
        from runwaynav.commands.replay import make_filter, make_integrity_monitor

        if self.args.integrity or self.args.integrity_config:
            self.filt, note = make_integrity_monitor(
                self.fusion_options, self.args.integrity_config, self.rig.runway, self.metadata,
                self.rig.cameras, self._first_records)
            self.integrity_note = note
        else:
            # live keeps its own latency statistics: the filter's lists small (100 000 samples
            # each by default, ~13 MB a filter that is never restarted fills over its hours)
            self.filt = make_filter(self.args.estimator, self.fusion_options, self.rig.runway,
                                    self.metadata, self.rig.cameras,
                                    latency_history=LIVE_LATENCY_HISTORY)
        self._last_imu_ns = None

    def _anchor(self) -> None:
        """Fix the frame, the metadata and the options as ``replay`` would for the recording,
        then feed the records kept so far."""
        from fusion.outputs import FilterEvent
        from runwaynav.commands.replay import _gnss_latency_ms, options_for_log
        from runwaynav.rig import rig_for_log

        records = list(self.pre)
        self.pre.clear()
        self._first_records = records  # which sensors are there, for the integrity monitor
        self.metadata = self.link.metadata(records)
        latency = _gnss_latency_ms(self.metadata, self.args.gnss_latency_ms)
        self.gnss_shift_ns = int(round(latency * 1e6))
        records = [self._shift(r) for r in records]
        self.fusion_options, notes = options_for_log(self.options, self.metadata)
        cams = {self.camera.camera.name: self.args.camera} if self.camera else None
        self.rig = rig_for_log(self.metadata, records, runway=self.args.runway, cameras=cams)
        rw = self.rig.runway
        noise = self.fusion_options.imu.resolved(self.metadata.get("imu_grade"))
        rep = self.link.report
        stream = rep.streams.get(rep.used.get("ImuSample", ""))
        rate_hz = stream.rate_hz if stream is not None and stream.rate_hz > 0 else 100.0
        self.sender.set_frame(rw.frame, float(getattr(rw, "geoid_undulation_m", 0.0)),
                              gyro_var_radps2=float(noise.gyro_noise_density) ** 2 * rate_hz,
                              vision=bool(self.rig.cameras))
        if self.args.out:
            meta = {**self.metadata, "generator": "runwaynav live", "estimator": self.args.estimator,
                    "vision_coupling": self.fusion_options.vision_coupling.value,
                    "connection": self.args.connection, "rig": self.rig.note,
                    "gnss_latency_ms_applied_live": f"{latency:g}"}
            from fusion.outputs import ResultMcapWriter

            self.writer = ResultMcapWriter(self.args.out, {k: str(v) for k, v in meta.items()})
            for n in notes:
                self.writer.write(FilterEvent(0, "metadata", n))
        self._start_filter()
        self._first_records = []
        print(f"live: local frame from {self.rig.note}", file=sys.stderr)
        self.pre_fed = len(records)
        for rec in records:
            self._process(rec, None)

    def _shift(self, rec: Any) -> Any:
        """A GNSS fix with capture time ``arrival - latency`` (``replay``'s rule)."""
        from dataclasses import replace

        from datasets.records import GnssFix

        if self.gnss_shift_ns and isinstance(rec, GnssFix):
            return replace(rec, t_ns=max(rec.arrival_t_ns - self.gnss_shift_ns, 0))
        return rec

    def _restart(self, t_ns: int, reason: str) -> None:
        from fusion.outputs import FilterEvent

        self._flush()
        self._finish_filter()
        self.restarts.append({"t_ns": int(t_ns), "reason": reason})
        self.restart_count += 1
        self.sender.reset_counter += 1
        self._start_filter()
        ev = FilterEvent(int(t_ns), "live_restart", reason)
        if self.writer is not None:
            self.writer.write(ev)
        print(f"live: filter restarted at t = {t_ns / 1e9:.3f} s: {reason}", file=sys.stderr)

    def _finish_filter(self) -> None:
        if self.filt is not None and hasattr(self.filt, "finish"):
            for o in self.filt.finish():
                if self.writer is not None:
                    self.writer.write(o)

    # --- per record --------------------------------------------------------------------------
    def _process(self, rec: Any, recv_ns: int | None) -> None:
        """Push one record, send and count what comes out (``recv_ns``: when the link parsed
        it, for the latency statistics; None for the camera's and the records kept back)."""
        import numpy as np

        from datasets.records import ImuSample
        from fusion.outputs import AidStatus, FilterEvent, StateEstimate

        cpu0 = time.thread_time_ns()
        if isinstance(rec, ImuSample):
            last = self._last_imu_ns
            if last is not None and rec.t_ns - last > self.args.restart_gap_s * 1e9:
                self._restart(rec.t_ns, f"{(rec.t_ns - last) / 1e9:.2f} s of sender time without IMU")
            if last is None or rec.t_ns > last:
                self._last_imu_ns = rec.t_ns
            omega = rec.omega_BinB_radps
        else:
            omega = np.zeros(3)
        outs = self.filt.push(rec)
        for o in outs:
            if isinstance(o, StateEstimate):
                self.counts["estimates"] += 1
                if self.sender.estimate(o, omega) and recv_ns is not None and self.sender.sent_ns:
                    self.sent_latency.add(self.sender.sent_ns - recv_ns)
                    self.cpu_latency.add(self.sender.sent_cpu_ns - cpu0)
                self.last_t_ns = max(self.last_t_ns, int(o.t_ns))
            elif isinstance(o, AidStatus):
                self.sender.aid(o.sensor, o.test_ratio)
                self.counts[f"{o.sensor} {'fused' if o.fused else 'rejected ' + o.reason}"] += 1
            elif isinstance(o, FilterEvent):
                self.counts[f"event {o.kind}"] += 1
            elif type(o).__name__ == "IntegrityStatus":
                self.sender.integrity(o)
                ig = self.integrity
                ig["statuses"] += 1
                ig["available"] += bool(o.available)
                ig["alerts"] += bool(o.alert)
                ig["excluded"] = list(o.excluded)
                ig["last"] = {"t_ns": int(o.t_ns), "hpl_m": float(o.hpl_m), "vpl_m": float(o.vpl_m),
                              "hal_m": float(o.hal_m), "val_m": float(o.val_m),
                              "available": bool(o.available), "alert": bool(o.alert)}
        if recv_ns is not None:
            self.processed_latency.add(time.monotonic_ns() - recv_ns)
        if self.camera is not None:
            self.camera.on_outputs(outs)
        if self.writer is not None:
            self._unwritten.extend(outs)
            if len(self._unwritten) >= MAX_UNWRITTEN:
                self._flush()

    def _flush(self) -> None:
        """Write the outputs kept back (done when no packet is waiting, so that writing never
        delays an estimate; bounded by :data:`MAX_UNWRITTEN`)."""
        if self.writer is not None:
            for o in self._unwritten:
                self.writer.write(o)
        self._unwritten.clear()

    def _on_event(self, ev: Any) -> None:
        self.link_events[ev.kind] += 1
        print(f"live: link {ev.kind}: {ev.detail}", file=sys.stderr)
        if ev.kind == "reboot" and self.filt is not None:
            self._restart(max(ev.t_ns, self.last_t_ns), f"sender reboot ({ev.detail})")

    def _on_record(self, rec: Any, recv_ns: int, from_camera: bool = False) -> None:
        from datasets.records import AutopilotEstimate

        if isinstance(rec, AutopilotEstimate):  # references, never fused (as in replay)
            self.counts["autopilot estimates (not fused)"] += 1
            return
        if self.camera is not None and not from_camera and self.camera.on_link_record(rec, recv_ns):
            self.counts["camera triggers (frame clock only)"] += 1
            return
        if self.filt is None:
            if len(self.pre) == self.pre.maxlen:
                self.pre_dropped += 1
            self.pre.append(rec)
            if self._anchor_ready(rec):
                self._anchor()
            return
        self._process(self._shift(rec), None if from_camera else recv_ns)

    # --- main loop ------------------------------------------------------------------------------
    def _age_limit(self, items: list[tuple[int, Any]]) -> int:
        """How old a record of this batch may be (ns, 0: no limit): ``--max-age-s``; once a
        record was too old, a tenth of it until the queue is caught up (the oldest waiting
        record younger than that), so that catching up lands on fresh data rather than settling
        on records just under the limit."""
        if not self.max_age_ns or not items:
            return 0
        catch_up = self.max_age_ns // CATCH_UP_FRACTION
        if self._behind and time.monotonic_ns() - items[0][0] <= catch_up:
            self._behind = False
        return catch_up if self._behind else self.max_age_ns

    def stop(self, *_: Any) -> None:
        self._stop = True

    def run(self) -> dict[str, Any]:
        from datasets.mavlink_link import LinkEvent

        self._open_output()
        if self.camera is not None:
            # a process detector starts, and the detector is warmed up, before the telemetry
            self.camera.worker.start_detector(self.camera.warm_image)
            self.camera.warm_image = None
            # what the detector loaded (numba, its kernels: +50,000 objects) stays for the
            # session: out of the collector's full passes (at load 15 a full pass took 134 ms
            # before the warm-up, 214-230 ms after it, holding the interpreter)
            gc.collect()
            gc.freeze()
        self.link.start()
        print(f"live: listening on {self.args.connection}", file=sys.stderr, flush=True)
        t_start = time.monotonic()
        last_packet = None
        try:
            while not self._stop:
                now = time.monotonic()
                if self.args.duration_s is not None and now - t_start >= self.args.duration_s:
                    break
                cam = self.camera
                if cam is not None:
                    cam.poll()
                items = self.link.get_items()
                cam_items = cam.take() if cam is not None else []
                if not items and not cam_items:  # idle: write what is kept back, then wait
                    self._flush()
                    self.heap.maybe_trim()
                    # a running camera's records are polled at least every 5 ms, every 1 ms
                    # while the detector works on a frame
                    wait = (0.02 if cam is None or not cam.started
                            else CAMERA_POLL_BUSY_S if cam.busy else 0.005)
                    items = self.link.get_items(timeout_s=wait)
                    cam_items = cam.take() if cam is not None else []
                limit = self._age_limit(items)
                # the camera's records first (a fix is placed at its capture time whatever
                # came before it), then the link's, and a camera record that comes while these
                # are pushed goes before the rest of them: a fix waits behind one push at most,
                # never behind a batch (docs/live.md, latency budget)
                for recv_ns, item in cam_items:
                    self._on_record(item, recv_ns, from_camera=True)
                    self.sender.tick()
                for recv_ns, item in items:
                    if cam is not None and cam.ready:
                        for t_cam, rec_cam in cam.take():
                            self._on_record(rec_cam, t_cam, from_camera=True)
                    if isinstance(item, LinkEvent):
                        self._on_event(item)
                    elif limit and self.filt is not None and time.monotonic_ns() - recv_ns > limit:
                        self.too_late += 1  # behind: the oldest go, the filter stays current
                        self._behind = True
                    else:
                        self._on_record(item, recv_ns)
                    self.sender.tick()
                if items or cam_items:
                    last_packet = time.monotonic()
                self.sender.tick()
                if (self.args.idle_exit_s is not None and last_packet is not None
                        and time.monotonic() - last_packet >= self.args.idle_exit_s):
                    break
        finally:
            self.link.close()
            if self.camera is not None:
                self.camera.close()
            self._flush()
            self._finish_filter()
            summary = self.summary(time.monotonic() - t_start)
            if self.writer is not None:
                self.writer.write_json("/live/summary", "runwaynav.LiveSummary",
                                       {"type": "object"}, summary, self.last_t_ns)
                self.writer.close()
            self.sender.close()
            if self._out_conn is not None:
                try:
                    self._out_conn.close()
                except OSError:
                    pass
        return summary

    def summary(self, wall_s: float) -> dict[str, Any]:
        st = self.link.stats()
        ss = self.sender.stats if self.sender is not None else None
        return {
            "connection": self.args.connection,
            "wall_s": wall_s,
            "rig": self.rig.note if self.rig is not None else None,
            "link": {"packets": st.packets, "accepted": st.accepted, "records": st.records,
                     "dropped": st.dropped, "lost": st.lost, "reordered": st.reordered,
                     "reboots": st.reboots, "reconnects": st.reconnects, "system": st.system,
                     "queue_high_water": st.queue_high_water,
                     "rejected": dict(sorted(st.rejected.items()))},
            "link_events": dict(self.link_events),
            "before_frame_fed": self.pre_fed,
            "before_frame_dropped": self.pre_dropped,
            "too_late_dropped": self.too_late,
            "heap_trim": self.heap.summary(),
            "restart_count": self.restart_count,
            "restarts": list(self.restarts),
            "sent": {"packets": dict(ss.packets), "failed": ss.failed,
                     "estimates_sent": ss.estimates_sent, "estimates_skipped": ss.estimates_skipped,
                     "stale": ss.stale, "max_gap_s": ss.max_gap_s} if ss else {},
            "latency_sent_ms": self.sent_latency.summary(),
            "latency_processed_ms": self.processed_latency.summary(),
            "latency_cpu_ms": self.cpu_latency.summary(),
            "outputs": dict(sorted(self.counts.items())),
            "integrity": ({**self.integrity, "note": self.integrity_note}
                          if (self.args.integrity or self.args.integrity_config) else None),
            "recordings": {"received": self.received_path, "sent": self.sent_path},
            "camera": self.camera.summary() if self.camera is not None else None,
        }


def run(args: argparse.Namespace) -> int:
    session = LiveSession(args)
    previous = {s: signal.signal(s, session.stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        summary = session.run()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    link, sent, lat = summary["link"], summary["sent"], summary["latency_sent_ms"]
    print(f"live {args.connection}: {summary['wall_s']:.1f} s, {link['accepted']} packets accepted, "
          f"{link['records']} records ({link['dropped']} dropped from the queue, "
          f"{summary['too_late_dropped']} too late, {link['lost']} lost, "
          f"{link['reordered']} reordered), {summary['outputs'].get('estimates', 0)} estimates, "
          f"{sent.get('estimates_sent', 0)} sent, {summary['restart_count']} restart(s)")
    if lat["count"]:
        print(f"  latency packet in -> estimate out: median {lat['median']:.2f} ms, "
              f"p99 {lat['p99']:.2f} ms, max {lat['max']:.2f} ms")
    ig = summary.get("integrity")
    if ig and ig["last"]:
        last = ig["last"]
        print(f"  integrity: {ig['statuses']} statuses, available {ig['available']}, alerts "
              f"{ig['alerts']}, excluded {', '.join(ig['excluded']) or 'none'}; last HPL "
              f"{last['hpl_m']:.1f} m / HAL {last['hal_m']:.0f} m, VPL {last['vpl_m']:.1f} m / "
              f"VAL {last['val_m']:.0f} m")
    if link["rejected"]:
        print("  rejected: " + ", ".join(f"{k} {v}" for k, v in link["rejected"].items()))
    cam = summary.get("camera")
    if cam:
        c, lat = cam["clock"], cam["latency_capture_to_fused_ms"]
        off = ("unknown" if c["offset_ms"] is None else f"{c['offset_ms']:.3f} ms"
               + ("" if c["offset_sigma_ms"] is None else f" +- {c['offset_sigma_ms']:.3f} ms"))
        print(f"  camera {cam['camera']}: {cam['captured']} frames, {cam['processed']} processed, "
              f"{cam['skipped']} skipped, {cam['detected']} detected, "
              f"{summary['outputs'].get('vision fused', 0)} fused; clock {c['mode']}, offset {off}")
        if lat["count"]:
            print(f"  latency capture -> fused: median {lat['median']:.1f} ms, "
                  f"p99 {lat['p99']:.1f} ms, max {lat['max']:.1f} ms")
    if summary["rig"] is None:
        print("  no local frame: no 3-D GNSS fix received (no estimate)")
    return 0
