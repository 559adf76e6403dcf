"""``runwaynav analyze LOG --video FILE``: a recorded video synchronised with the log, the
detector's fixes fused with the log's sensors, the vision errors against the fused solution.

1. **The frame clock.** The frames' capture times come from the source (``datasets.video``:
   container times of a video file, ``timestamps.csv`` or names of an image folder). They are
   put on the log's clock (``datasets.video.ClockMap``): ``--video-offset-ms`` when given
   (declared exact; with triggers in the log the trigger estimate is still made and reported
   beside it), else the log's camera triggers (``CameraExposure`` records: MAVLink
   CAMERA_TRIGGER, DataFlash CAM / TRIG, the simulator's exposures) paired with the frames by
   :func:`datasets.video.pair_triggers` (offset and rate, robust to dropped frames and lost,
   duplicated or jittered triggers), else an error saying which of the two is needed.
2. **Detection.** The frames go through :class:`runwaynav.camera_worker.CameraWorker` (every
   frame, not paced: ``HandOff.BLOCK``, ``realtime=False``) with the ``MarkerDetector`` of the
   camera and marker: a ``CameraExposure`` per frame at its mapped capture time and a
   ``VisionFix`` per detection arriving ``--vision-latency-ms`` (default
   :data:`DEFAULT_FIX_LATENCY_MS`) later — the filter's delayed-measurement path, with a
   modelled latency because the host's reading of a file is not the camera's; the detector's
   measured times are reported beside it.
3. **Fusion.** The log's own camera records (its triggers, and vision fixes of a vision
   sensor) are replaced by the video's; the rest of the log is unchanged. ``analyze`` then runs
   as without video.
4. **What is reported** (:func:`vision_table`): each fix against the fused solution (our
   smoothed states, the camera pose through the mount), per distance bin of the fused camera
   position (the seed's Table 1 bins), and the detection rate per bin; detection overlays of a
   few frames (one per distance bin, nearest its centre, and the first frame without a
   detection) drawn by ``vision.report.draw_overlay``.
"""
from __future__ import annotations

import argparse
import base64
import math
import sys
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from datasets.errors import ConfigError, DatasetError

#: modelled delay of a fix after its capture in an offline run, ms (the detector's median is
#: ~43 ms on a 2048 x 1536 wide-camera frame, docs/vision.md, and the simulator's vision delay
#: 60 ms; 100 ms leaves a margin for a slower onboard computer); ``--vision-latency-ms``
DEFAULT_FIX_LATENCY_MS = 100.0
#: width of the overlay thumbnails in the report, px
OVERLAY_WIDTH_PX = 640
#: the fused solution is interpolated only across gaps shorter than this, s
MAX_GAP_S = 0.5
#: fewest frame / trigger pairs for a clock
MIN_PAIRS = 5


def add_video_arguments(parser: argparse.ArgumentParser) -> None:
    v = parser.add_argument_group("video (docs/analyze.md, 'A recorded video')")
    v.add_argument("--video", default=None, metavar="FILE",
                   help="recorded video file or image folder of the flight: the marker detector "
                   "runs on its frames and the fixes are fused (needs a runway)")
    v.add_argument("--camera", default=None, metavar="NAME|FILE",
                   help="camera model with its mount (default: the log's only camera)")
    v.add_argument("--marker", default=None, metavar="NAME|FILE",
                   help="threshold marker to detect (default: the runway's)")
    v.add_argument("--video-offset-ms", type=float, default=None, metavar="MS",
                   help="known offset: log time = frame time + MS (default: estimated from the "
                   "log's camera triggers)")
    v.add_argument("--video-first-seq", type=int, default=None, metavar="N",
                   help="sequence number of the trigger of the video's first frame (default: "
                   "the lowest in the log)")
    v.add_argument("--vision-latency-ms", type=float, default=DEFAULT_FIX_LATENCY_MS,
                   metavar="MS", help="modelled delay of each fix after its frame's capture "
                   f"(default {DEFAULT_FIX_LATENCY_MS:g})")


def check_video_arguments(args: argparse.Namespace) -> None:
    """Refuse option combinations that cannot work (ConfigError, one line)."""
    if args.video is None:
        for flag in ("camera", "marker", "video_offset_ms", "video_first_seq"):
            if getattr(args, flag) is not None:
                raise ConfigError("command line", "--" + flag.replace("_", "-"), "only with --video")
        return
    off = args.video_offset_ms
    if off is not None and not (math.isfinite(off) and abs(off) <= 1e9):
        raise ConfigError("command line", "--video-offset-ms",
                          f"must be finite and within +-1e9 ms, got {off}")
    lat = args.vision_latency_ms
    if not (math.isfinite(lat) and 0.0 <= lat <= 2000.0):
        raise ConfigError("command line", "--vision-latency-ms",
                          f"must be within [0, 2000] ms (the smoother's window), got {lat}")
    if args.video_first_seq is not None and args.video_first_seq < 0:
        raise ConfigError("command line", "--video-first-seq", "must be >= 0")


def camera_for_video(args: argparse.Namespace, metadata: Mapping[str, str]) -> dict[str, str] | None:
    """The ``cameras`` argument of ``rig_for_log``: ``{name: --camera}``, or None (the log's)."""
    if args.video is None or args.camera is None:
        return None
    from datasets.camera import load_camera

    return {load_camera(args.camera).name: args.camera}


@dataclass
class VideoRun:
    """The video's part of an analysis.

    Attributes:
        records: CameraExposure and VisionFix records on the log's clock, in arrival order.
        camera_name: the records' ``camera`` (the filter's name of the camera).
        camera: the camera model.
        summary: JSON-ready: source, camera, marker, counts, clock, pairing, latencies.
        overlays: sample frames: ``frame``, ``t_s``, ``distance_m`` (the detection's own, or
            None), ``detected``, ``reason``, ``jpeg_base64``.
    """

    records: list[Any]
    camera_name: str
    camera: Any
    summary: dict[str, Any]
    overlays: list[dict[str, Any]] = field(default_factory=list)


def _triggers(records: Sequence[Any], camera_name: str | None) -> tuple[list[int], list[int]]:
    """The log's trigger events: those of ``camera_name`` if it has any (a simulated log names
    each camera), else all (a MAVLink log's triggers are of the reader's one camera)."""
    from datasets.records import CameraExposure

    trig = [r for r in records if isinstance(r, CameraExposure)]
    own = [r for r in trig if r.camera == camera_name]
    trig = own or trig
    return [int(r.frame_id) for r in trig], [int(r.t_ns) for r in trig]


def frame_clock(args: argparse.Namespace, frame_times_ns: Sequence[int], records: Sequence[Any],
                camera_name: str | None = None) -> tuple[Any, dict[str, Any]]:
    """The source -> log clock (see the module doc) and its summary.

    Raises:
        DatasetError: neither an offset nor triggers that match the frames.
    """
    from datasets.video import ClockMap, pair_triggers

    seq, t_ap = _triggers(records, camera_name)
    pairing = None
    if seq:
        pairing = pair_triggers(frame_times_ns, seq, t_ap, first_seq=args.video_first_seq,
                                with_drift=len(frame_times_ns) >= 3, min_pairs=MIN_PAIRS)
    info: dict[str, Any] = {"triggers_in_log": len(seq),
                            "pairing": pairing.summary() if pairing is not None else None}
    if args.video_offset_ms is not None:
        clock = ClockMap.fixed(int(round(args.video_offset_ms * 1e6)))
        info.update(mode="fixed", note="--video-offset-ms (declared exact)"
                    + ("; the trigger estimate beside it" if pairing and pairing.clock else ""))
    elif pairing is not None and pairing.clock is not None:
        clock = pairing.clock
        info.update(mode="camera_trigger",
                    note=f"fit through {pairing.pairs_used} frame / trigger pairs (first frame = "
                    f"trigger seq {pairing.first_seq if pairing.first_seq is not None else min(seq)}, "
                    "then the trigger nearest each frame's mapped time); sigma = residual RMS / "
                    "sqrt(n) at the middle of the fit")
    elif pairing is not None:
        raise DatasetError(args.video, f"the frames do not match the log's {len(seq)} camera "
                           f"triggers: {pairing.reason}. Give --video-offset-ms MS (log time = "
                           "frame time + MS), or --video-first-seq N if the video did not start "
                           "at the first trigger")
    else:
        raise DatasetError(args.video, f"cannot put the frames on the log's clock: {args.log} has "
                           "no camera trigger events (MAVLink CAMERA_TRIGGER, DataFlash CAM / "
                           "TRIG); give --video-offset-ms MS (log time = frame time + MS)")
    info.update(offset_ms=clock.offset_ns / 1e6, offset_sigma_ms=clock.offset_sigma_ns / 1e6,
                drift_ppm=clock.drift * 1e6, residual_rms_ms=clock.residual_rms_ns / 1e6,
                pairs_used=pairing.pairs_used if pairing else 0,
                pairs_rejected=pairing.pairs_rejected if pairing else 0)
    return clock, info


class _OverlaySampler:
    """Keeps (by reference) one detected frame per distance bin, the one nearest the bin's
    centre by the detection's own distance, and the first frame without a detection."""

    def __init__(self, bins: Sequence[tuple[float, float]]) -> None:
        self.bins = list(bins)
        self.kept: dict[Any, tuple[float, Any, Any, int]] = {}
        self._lock = threading.Lock()

    def __call__(self, frame: Any, det: Any, t_ns: int) -> None:
        with self._lock:
            if not det.detected:
                self.kept.setdefault("missed", (0.0, frame, det, t_ns))
                return
            d = -float(det.p_CinR_m[2])
            for lo, hi in self.bins:
                if lo <= d < hi:
                    score = abs(d - 0.5 * (lo + hi))
                    old = self.kept.get((lo, hi))
                    if old is None or score < old[0]:
                        self.kept[(lo, hi)] = (score, frame, det, t_ns)
                    return

    def overlays(self, camera: Any) -> list[dict[str, Any]]:
        import cv2

        from vision.report import draw_overlay

        out = []
        keys = [b for b in self.bins if b in self.kept] + (["missed"] if "missed" in self.kept else [])
        for key in keys:
            _, frame, det, t_ns = self.kept[key]
            img = draw_overlay(frame.image, camera, det)
            if img.shape[1] > OVERLAY_WIDTH_PX:
                h = int(round(img.shape[0] * OVERLAY_WIDTH_PX / img.shape[1]))
                img = cv2.resize(img, (OVERLAY_WIDTH_PX, h), interpolation=cv2.INTER_AREA)
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
            if not ok:
                continue
            out.append({"frame": int(frame.index), "t_s": t_ns / 1e9,
                        "distance_m": -float(det.p_CinR_m[2]) if det.detected else None,
                        "detected": bool(det.detected), "reason": det.reason,
                        "jpeg_base64": base64.b64encode(buf.tobytes()).decode("ascii")})
        return out


def _check_overlap(args: argparse.Namespace, clock: Any, times: Sequence[int],
                   records: Sequence[Any], warnings: list[str]) -> None:
    """The frames mapped onto the log's clock must fall inside the log (DatasetError if none
    does, or one maps before the log's clock began); frames outside it are a warning."""
    t_log = [int(r.t_ns) for r in records]
    lo, hi = min(t_log), max(t_log)
    mapped = np.array([clock.to_autopilot_ns(int(t)) for t in times], dtype=np.int64)
    span = f"{mapped[0] / 1e9:.3f} to {mapped[-1] / 1e9:.3f} s"
    if mapped[0] < 0 or mapped[-1] < lo or mapped[0] > hi:
        raise DatasetError(args.video, f"the frames map to {span} of the log's clock but the log "
                           f"spans {lo / 1e9:.3f} to {hi / 1e9:.3f} s: the offset "
                           f"({clock.offset_ns / 1e6:.3f} ms) cannot be right")
    outside = int(((mapped < lo) | (mapped > hi)).sum())
    if outside:
        warnings.append(f"video: {outside} of {len(times)} frames map outside the log "
                        f"({span}; the log spans {lo / 1e9:.3f} to {hi / 1e9:.3f} s)")


def run_video(args: argparse.Namespace, records: Sequence[Any], rig: Any,
              warnings: list[str]) -> VideoRun:
    """Synchronise ``--video`` with the log and run the detector on every frame.

    Raises:
        ConfigError: no runway to detect against, no camera.
        DatasetError: the video cannot be read or put on the log's clock.
    """
    from datasets.camera import load_camera
    from datasets.runway import load_marker
    from datasets.video import LiveSource, open_video
    from fusion.evaluation import DISTANCE_BINS_M
    from runwaynav.camera_worker import CameraWorker, HandOff, WorkerOptions
    from runwaynav.commands import progress_bar
    from vision import MarkerDetector

    if rig.site:
        raise ConfigError("command line", "--video", "needs --runway NAME|FILE (a vision fix is a "
                          "pose in the runway's frame, and the log names no runway)")
    if args.camera is not None:
        camera = load_camera(args.camera)
        name = camera.name  # rig_for_log was given {camera.name: --camera}
    elif len(rig.cameras) == 1:
        name, camera = next(iter(rig.cameras.items()))  # the filter knows it by this name
    else:
        raise ConfigError("command line", "--video", "needs --camera NAME|FILE (the log names "
                          f"{len(rig.cameras) or 'no'} cameras)")
    marker = load_marker(args.marker) if args.marker else rig.runway.marker
    source = open_video(args.video)
    try:
        if isinstance(source, LiveSource):
            raise DatasetError(args.video, "analyze needs a recorded video (a file or an image "
                               "folder), not a live camera or stream")
        times = source.frame_times_ns()
        clock, clock_info = frame_clock(args, times, records, name)
        _check_overlap(args, clock, times, records, warnings)
    except BaseException:
        source.close()
        raise
    bins = [(0.0, DISTANCE_BINS_M[0][0]), *DISTANCE_BINS_M, (DISTANCE_BINS_M[-1][1], math.inf)]
    sampler = _OverlaySampler(bins)
    options = WorkerOptions(camera_name=name, handoff=HandOff.BLOCK, realtime=False,
                            clock=clock, fix_latency_ms=float(args.vision_latency_ms),
                            queue_size=max(4 * len(times) + 16, 1000))
    out: list[Any] = []
    error = None
    worker = CameraWorker(source, MarkerDetector(camera, marker), options, on_detection=sampler)
    with progress_bar() as bar, worker:
        task = bar.add_task("video: detecting", total=len(times))
        try:
            while not worker.finished:
                out.extend(worker.get(timeout_s=0.2))
                bar.update(task, completed=worker.stats().processed)
            out.extend(worker.get())
        except DatasetError as exc:  # a damaged video: what was read is used, said so
            error = str(exc)
            warnings.append(f"video: {exc}; using the frames before it")
            print(f"runwaynav: warning: video: {exc}", file=sys.stderr)
    stats = worker.stats().summary()
    out.sort(key=lambda r: (r.arrival_t_ns, r.t_ns))
    first_t = clock.to_autopilot_ns(times[0]) / 1e9
    summary = {
        "source": str(args.video), "camera": name,
        "marker": str(args.marker) if args.marker else f"the runway's ({rig.runway.name})",
        "frames": len(times), "captured": stats["captured"], "processed": stats["processed"],
        "detected": stats["detected"], "not_detected": stats["not_detected"],
        "fix_latency_ms": float(args.vision_latency_ms),
        "detect_ms": {"p50": stats["detect_ms_p50"], "p99": stats["detect_ms_p99"]},
        "frames_span_s": [first_t, clock.to_autopilot_ns(times[-1]) / 1e9],
        "clock": clock_info, "error": error,
    }
    return VideoRun(out, name, camera, summary, sampler.overlays(camera))


def merge(inputs: Sequence[Any], video: VideoRun, notes: list[str]) -> list[Any]:
    """The log's records without its own camera records, with the video's, by arrival time."""
    import heapq

    from datasets.records import CameraExposure, VisionFix

    dropped = {"CameraExposure": 0, "VisionFix": 0}
    kept = []
    for r in inputs:
        if isinstance(r, (CameraExposure, VisionFix)):
            dropped[type(r).__name__] += 1
        else:
            kept.append(r)
    if dropped["CameraExposure"]:
        notes.append(f"--video: the log's {dropped['CameraExposure']} camera triggers serve the "
                     "frame clock only (the filter gets the video's exposures)")
    if dropped["VisionFix"]:
        notes.append(f"--video: the log's own {dropped['VisionFix']} vision fixes are replaced by "
                     "the video's detections")
    return list(heapq.merge(kept, video.records, key=lambda r: getattr(r, "arrival_t_ns", r.t_ns)))


def _fused_poses(outputs: Sequence[Any]):
    """(t_s, p_BinN (n, 3), R_BtoN (n, 3, 3)) of the smoothed states (else the current ones)."""
    from datasets.frames import R_from_quat_wxyz
    from fusion.outputs import SmoothedState, StateEstimate

    st = [o for o in outputs if isinstance(o, SmoothedState)]
    if len(st) < 2:
        st = [o for o in outputs if isinstance(o, StateEstimate)]
    st.sort(key=lambda o: o.t_ns)
    t = np.array([o.t_ns for o in st], float) / 1e9
    p = np.array([o.p_BinN_m for o in st], float).reshape(-1, 3)
    R = np.array([R_from_quat_wxyz(o.q_BtoN_wxyz) for o in st], float).reshape(-1, 3, 3)
    return t, p, R


def vision_table(outputs: Sequence[Any], video: VideoRun, runway: Any) -> dict[str, Any]:
    """Each fix against the fused solution, per distance bin (``fusion.evaluation`` bins).

    Per bin: ``frames`` (frames whose fused camera position is in the bin), ``detected``,
    ``detection_rate``, ``fused`` (fixes the filter fused), and per axis (altitude ``-Y_R``,
    lateral ``X_R``, longitudinal ``Z_R`` in m; yaw, pitch, roll in degrees) the ``bias`` (mean
    of fix minus fused) and ``std`` (ddof 1) over the bin's fixes.
    """
    from datasets.frames import R_from_quat_wxyz
    from datasets.records import CameraExposure, VisionFix
    from fusion.evaluation import DISTANCE_BINS_M
    from fusion.outputs import AidStatus
    from vision.evaluation import frame_error

    t, p, R = _fused_poses(outputs)
    R_NtoR = np.asarray(runway.frame.R_NtoR, float)
    ex = video.camera.extrinsics
    R_BtoC, p_CinB = np.asarray(ex.R_BtoC, float), np.asarray(ex.p_CinB_m, float)

    def fused_camera(t_ns: int):
        ts = t_ns / 1e9
        if len(t) < 2 or not t[0] <= ts <= t[-1]:
            return None
        i = int(np.clip(np.searchsorted(t, ts), 1, len(t) - 1))
        if t[i] - t[i - 1] > MAX_GAP_S:
            return None
        w = (ts - t[i - 1]) / (t[i] - t[i - 1]) if t[i] > t[i - 1] else 0.0
        p_B = (1 - w) * p[i - 1] + w * p[i]
        R_BN = R[i - 1] if w < 0.5 else R[i]
        return R_NtoR @ R_BN @ R_BtoC.T, R_NtoR @ (p_B + R_BN @ p_CinB)

    last: dict[int, bool] = {}  # a fix's last status says whether it was fused
    for o in outputs:
        if isinstance(o, AidStatus) and o.sensor == "vision":
            last[int(o.t_ns)] = bool(o.fused)
    fused_t = {k for k, v in last.items() if v}
    frame_d, no_solution = [], 0
    for r in video.records:
        if isinstance(r, CameraExposure):
            pose = fused_camera(r.t_ns)
            if pose is None:
                no_solution += 1
            else:
                frame_d.append(-float(pose[1][2]))
    fix_d, errs, fused_flags = [], [], []
    for r in video.records:
        if isinstance(r, VisionFix):
            pose = fused_camera(r.t_ns)
            if pose is None:
                continue
            R_fix = R_from_quat_wxyz(r.q_CtoR_wxyz)
            errs.append(frame_error(R_fix, np.asarray(r.p_CinR_m, float), pose[0], pose[1]))
            fix_d.append(-float(pose[1][2]))
            fused_flags.append(int(r.t_ns) in fused_t)
    frame_d_a, fix_d_a = np.asarray(frame_d), np.asarray(fix_d)
    E = np.asarray(errs, float).reshape(-1, 6)
    fused_a = np.asarray(fused_flags, bool)
    names = ("altitude_m", "lateral_m", "longitudinal_m", "yaw_deg", "pitch_deg", "roll_deg")
    rows = []
    for lo, hi in DISTANCE_BINS_M:
        nf = int(((frame_d_a >= lo) & (frame_d_a < hi)).sum())
        sel = (fix_d_a >= lo) & (fix_d_a < hi)
        row: dict[str, Any] = {"bin_m": [lo, hi], "frames": nf, "detected": int(sel.sum()),
                               "detection_rate": (int(sel.sum()) / nf) if nf else None,
                               "fused": int(fused_a[sel].sum()) if sel.any() else 0}
        for k, name in enumerate(names):
            col = E[sel, k]
            row[name] = {"bias": float(col.mean()) if col.size else None,
                         "std": float(col.std(ddof=1)) if col.size > 1 else None}
        rows.append(row)
    return {"bins": rows, "reference": "our smoothed states" if len(t) else "none",
            "frames_without_fused_solution": no_solution,
            "fixes_compared": int(len(errs))}
