"""``runwaynav vision-sensor``: the vision front-end alone, publishing over MAVLink.

    runwaynav vision-sensor --video frames/ --camera sztaki-wide --marker septfonds \\
        --send udpout:127.0.0.1:14550

Frames from ``--video`` (a folder, a video file, a device, a stream URL: ``datasets.video``) go
through the camera worker (``runwaynav.camera_worker``); each capture is announced at once by a
``CAMERA_TRIGGER`` and each detection, when ready, is sent as an ``RWN_KEY``
``DEBUG_FLOAT_ARRAY`` followed by an ``ODOMETRY`` (or ``VISION_POSITION_ESTIMATE``) — the
layout is in ``docs/formats/vision-sensor.md``. A HEARTBEAT of the camera component goes out
once a second. Any runwaynav (``datasets.mavlink_link``, ``TlogReader``) decodes them back into
``CameraExposure`` and ``VisionFix`` records. At the end a summary of the worker's counters is
printed (``--json``: one JSON object).
"""
from __future__ import annotations

import argparse


def register(sub) -> None:
    v = sub.add_parser("vision-sensor",
                       help="run only the vision front-end on a video source and publish "
                            "exposures and fixes over MAVLink")
    v.add_argument("--video", required=True,
                   help="image folder, video file, device number or stream URL")
    v.add_argument("--camera", required=True, help="built-in camera name or camera TOML file")
    v.add_argument("--marker", required=True, help="built-in marker name or marker TOML file")
    v.add_argument("--send", required=True, metavar="CONNECTION",
                   help="pymavlink connection to publish on (udpout:HOST:PORT, tcp:HOST:PORT, "
                        "/dev/ttyUSB0, ...)")
    v.add_argument("--baud", type=int, default=57600, help="serial baud rate (default 57600)")
    v.add_argument("--system-id", type=int, default=1,
                   help="MAVLink system id (default 1: the aircraft's)")
    v.add_argument("--component-id", type=int, default=100,
                   help="MAVLink component id (default 100, MAV_COMP_ID_CAMERA)")
    v.add_argument("--pose-message", choices=("odometry", "vision-position-estimate"),
                   default="odometry", help="message carrying the pose (default odometry)")
    v.add_argument("--mode", choices=("thread", "process"), default="thread",
                   help="run the detector in a thread or a process (default thread)")
    v.add_argument("--speed", type=float, default=1.0,
                   help="playback speed of file sources (default 1: their own frame times)")
    v.add_argument("--max-frames", type=int, default=None, help="stop after N frames")
    v.add_argument("--first-frame-id", type=int, default=0,
                   help="frame id (CAMERA_TRIGGER seq) of the first frame (default 0)")
    v.add_argument("--time-offset-ms", type=float, default=0.0,
                   help="added to the source's frame times (the sender clock's offset)")
    v.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    v.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    import math
    import sys
    import threading

    from datasets.camera import load_camera
    from datasets.errors import ConfigError
    from datasets.runway import load_marker
    from datasets.video import ClockMap, open_video
    from runwaynav.camera_worker import CameraWorker, WorkerMode, WorkerOptions
    from runwaynav.vision_publisher import VisionPublisher
    from vision import MarkerDetector

    for name, value, lo, hi in (("--system-id", args.system_id, 1, 255),
                                ("--component-id", args.component_id, 1, 255)):
        if not lo <= value <= hi:
            raise ConfigError(name, "", f"must be within [{lo}, {hi}], got {value}")
    if not math.isfinite(args.time_offset_ms):
        raise ConfigError("--time-offset-ms", "", f"must be finite, got {args.time_offset_ms}")
    camera = load_camera(args.camera)
    marker = load_marker(args.marker)
    options = WorkerOptions(
        camera_name=camera.name, mode=WorkerMode(args.mode), speed=args.speed,
        max_frames=args.max_frames, first_frame_id=args.first_frame_id,
        clock=ClockMap.fixed(int(round(args.time_offset_ms * 1e6))))
    source = open_video(args.video)
    publisher = VisionPublisher(args.send, args.system_id, args.component_id,
                                pose_message=args.pose_message.replace("-", "_"), baud=args.baud)
    stop = threading.Event()
    try:
        publisher.heartbeat()
        beat = threading.Thread(target=_beat, args=(publisher, stop), daemon=True)
        beat.start()
        worker = CameraWorker(source, MarkerDetector(camera, marker), options,
                              on_record=publisher.publish)
        with worker:
            try:
                while not worker.wait(0.5):
                    pass
            except KeyboardInterrupt:  # a live camera runs until stopped: then the summary
                print("runwaynav: interrupted", file=sys.stderr)
        stats = worker.stats()
    finally:
        stop.set()
        publisher.close()
    summary = {"video": args.video, "send": args.send, **stats.summary(),
               "sent": dict(publisher.sent), "send_errors": publisher.errors}
    if args.json:  # NaN (no fix, no latency) as null: strict JSON
        print(json.dumps({k: None if isinstance(v, float) and math.isnan(v) else v
                          for k, v in summary.items()}, allow_nan=False))
    else:
        print(f"{args.video}: {stats.captured} frames, {stats.processed} processed, "
              f"{stats.detected} detected, {stats.skipped} skipped; capture -> fix p50 "
              f"{summary['latency_ms_p50']:.1f} ms, p99 {summary['latency_ms_p99']:.1f} ms; "
              f"sent {sum(publisher.sent.values())} messages to {args.send}"
              + (f", {publisher.errors} send error(s)" if publisher.errors else ""))
        for reason, n in sorted(stats.not_detected.items()):
            print(f"  not detected ({n}): {reason}")
    if stats.error is not None:
        print(f"runwaynav: error: {stats.error}", file=sys.stderr)
        return 2
    return 0


def _beat(publisher, stop) -> None:
    while not stop.wait(1.0):
        publisher.heartbeat()
