"""How long the threshold-marker detector takes per frame, on one core.

Figures: median and 90th-percentile CPU time (``time.process_time``, all threads of the process;
OpenCV is limited to one thread) of ``MarkerDetector.detect`` on rendered
``septfonds`` approach frames (default render degradations, JPEG round trip) at 100-600 m for the
2048 x 1536 ``sztaki-narrow`` camera and for a 1280 x 1024 camera of the same field of view,
per-stage medians, and the ratio against a baseline run in the same process: one full-frame
3 x 3 ``cv2.Sobel`` pass (CV_16S) on the same image, timed the same way. CPU time and the ratio
are what to compare between runs: on a shared machine wall time also counts the other jobs.
Targets of issue 4: median <= 16 ms at 2048 x 1536 and <= 8 ms at 1280 x 1024. The detector's
compiled kernels (``vision.kernels``, numba) are loaded or compiled by the first
``MarkerDetector`` of the process; that and its first call are reported separately, the timed
figures are steady state.

Close frames (issue 9's latency budget: the detector's p99 CPU time must stay below ~35 ms):
the same figures for the 2048 x 1536 ``septfonds-wide`` camera (its render options) on frames
every 5 m from 100 m down to 20 m before the bars, on the glide path that crosses the bars at
12 m (the simulated ``septfonds-wide`` approach is 14.6 m up at 50 m), 3 m right of the centre
line, camera pitch -9 deg (its 10 deg tilt, the aircraft ~1 deg nose up): median, p90 and
p99 over the frames, the ratio of the median and of the p99 to the Sobel baseline on the same
frames, and the per-distance figures. Below ~35 m the marker no longer fits in the image and
the detector rejects the frame (3 match attempts): those frames are timed too.
"""
from __future__ import annotations

import os
import time

import cv2
import numpy as np

from datasets.camera import Camera, CameraIntrinsics, load_camera
from datasets.render.renderer import Renderer, camera_pose_on_approach
from datasets.runway import load_runway
from datasets.scenario import load_scenario
from vision import MarkerDetector
from vision.chains import chain_segments_many
from vision.edges import EdgeKind, column_scan, row_scan
from vision.image import to_gray_u8
from vision.matching import match_marker
from vision.quads import clamp_region, find_quads, side_pairs

DISTANCES_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0)
REPEATS = 5
#: close frames (issue 9): every 5 m from 100 m to 20 m, wide camera
CLOSE_DISTANCES_M = tuple(float(d) for d in range(100, 15, -5))


def _scaled(camera: Camera, width: int, height: int) -> Camera:
    c = camera.intrinsics
    s = width / c.width_px
    return Camera(f"{camera.name}-{width}", CameraIntrinsics(
        width, height, c.fx_px * s, c.fy_px * s, (width - 1) / 2, (height - 1) / 2))


def _frames(camera: Camera, runway) -> list[np.ndarray]:
    renderer = Renderer(camera, runway, seed=0)
    out = []
    for i, d in enumerate(DISTANCES_M):
        R, p = camera_pose_on_approach(d, d * np.tan(np.radians(3.0)) + 2.0, 2.0, 0.5, -4.0, 1.0)
        frame = renderer.render(R, p, frame_id=i)
        out.append(cv2.imdecode(np.frombuffer(frame.encode(), np.uint8), cv2.IMREAD_UNCHANGED))
    return out


def _close_frames() -> tuple[Camera, object, list[np.ndarray]]:
    """The wide camera of ``septfonds-wide``, its runway and the close frames (JPEG round
    trip), nearest last."""
    sc = load_scenario("septfonds-wide")
    camera = sc.cameras[0].camera
    renderer = Renderer(camera, sc.runway, sc.render[0], seed=0)
    out = []
    for i, d in enumerate(CLOSE_DISTANCES_M):
        R, p = camera_pose_on_approach(d, 12.0 + d * np.tan(np.radians(3.0)), 3.0, -1.0, -9.0,
                                       1.0)
        frame = renderer.render(R, p, frame_id=i)
        out.append(cv2.imdecode(np.frombuffer(frame.encode(), np.uint8), cv2.IMREAD_UNCHANGED))
    return camera, sc.runway, out


def _close(load0: float) -> None:
    """The close-frame figures (module docstring)."""
    camera, runway, frames = _close_frames()
    detector = MarkerDetector(camera, runway.marker)
    per_frame, sobel, detected = [], [], []
    for img in frames:
        detected.append(detector.detect(img).detected)
        per_frame.append(_time(lambda: detector.detect(img)))
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        sobel.append(_time(lambda: cv2.Sobel(gray, cv2.CV_16S, 1, 0, ksize=3), 20))
    t = np.array(per_frame)
    sobel_ms = float(np.median(sobel))
    med, p90, p99 = (float(np.percentile(t, q)) for q in (50, 90, 99))
    print(f"vision detect close frames, {camera.name} 2048 x 1536, "
          f"{CLOSE_DISTANCES_M[0]:.0f}-{CLOSE_DISTANCES_M[-1]:.0f} m every 5 m: median "
          f"{med:.1f} ms, p90 {p90:.1f} ms, p99 {p99:.1f} ms (max {t.max():.1f}) CPU over "
          f"{len(t)} frames; detected {sum(detected)}/{len(t)}; target p99 <= 35 ms (issue 9)")
    print("  per frame (m: ms, * = detected): " + ", ".join(
        f"{d:.0f}: {v:.0f}{'*' if ok else ''}"
        for d, v, ok in zip(CLOSE_DISTANCES_M, per_frame, detected)))
    ok = np.array(detected)
    if ok.any():
        print(f"  detected frames only: median {np.median(t[ok]):.1f} ms, "
              f"p99 {np.percentile(t[ok], 99):.1f} ms")
    print(f"  baseline: one full-frame cv2.Sobel 3x3 {sobel_ms:.3f} ms CPU; median / Sobel = "
          f"{med / sobel_ms:.0f}x, p99 / Sobel = {p99 / sobel_ms:.0f}x (target "
          f"{35.0 / sobel_ms:.0f}x); load average {load0:.1f} -> {os.getloadavg()[0]:.1f}")


def _time(fn, repeats: int = REPEATS) -> float:
    """Median CPU time of ``fn()``, ms."""
    runs = []
    for _ in range(repeats):
        t = time.process_time()
        fn()
        runs.append(time.process_time() - t)
    return float(np.median(runs)) * 1e3


def _stages(detector: MarkerDetector, image: np.ndarray) -> dict[str, float]:
    """CPU time of stages 0-4 as the detector runs them (``MarkerDetector.candidates``)."""
    o = detector.options
    gray = to_gray_u8(image)
    t = {"gray": _time(lambda: to_gray_u8(image))}
    rows = row_scan(gray, o.edges)
    t["1 row scan"] = _time(lambda: row_scan(gray, o.edges))
    lr = [rows[EdgeKind.LEFT], rows[EdgeKind.RIGHT]]
    left, right = chain_segments_many(lr, o.chains)
    t["2 L/R chains"] = _time(lambda: chain_segments_many(lr, o.chains))
    pairs = side_pairs(left, right, o.quads)
    region = clamp_region(left, right, *pairs, gray.shape, o.quads)
    t["3 pairs+region"] = _time(lambda: clamp_region(left, right, *side_pairs(left, right, o.quads),
                                                     gray.shape, o.quads))
    cols = column_scan(gray, o.edges, region)
    t["1 column scan"] = _time(lambda: column_scan(gray, o.edges, region))
    tb = [cols[EdgeKind.TOP], cols[EdgeKind.BOTTOM]]
    top, bottom = chain_segments_many(tb, o.chains)
    t["2 T/B chains"] = _time(lambda: chain_segments_many(tb, o.chains))
    quads = find_quads(left, right, top, bottom, o.quads, pairs)
    t["3 quads"] = _time(lambda: find_quads(left, right, top, bottom, o.quads, pairs))
    t["4 match"] = _time(lambda: match_marker(quads, detector._x_centre_m, detector._width_m,
                                              o.match))
    return t


def main() -> None:
    cv2.setNumThreads(1)
    load0 = os.getloadavg()[0]
    runway = load_runway("septfonds")
    narrow = load_camera("sztaki-narrow")
    for camera, target_ms in ((narrow, 16.0), (_scaled(narrow, 1280, 1024), 8.0)):
        frames = _frames(camera, runway)
        # the first detector of a process loads the compiled kernels of vision.kernels (numba's
        # cache; compiles them if the cache is missing or stale): reported, not timed below
        t_first = time.perf_counter()
        detector = MarkerDetector(camera, runway.marker)
        detector.detect(frames[0])
        first_s = time.perf_counter() - t_first
        per_frame = []
        detected = 0
        gray = cv2.cvtColor(frames[0], cv2.COLOR_BGR2GRAY)
        sobel = []
        for img in frames:
            detected += detector.detect(img).detected
            per_frame.append(_time(lambda: detector.detect(img)))
            sobel.append(_time(lambda: cv2.Sobel(gray, cv2.CV_16S, 1, 0, ksize=3), 20))
        sobel_ms = float(np.median(sobel))  # interleaved with the frames: same machine load
        med = float(np.median(per_frame))
        stages: dict[str, list[float]] = {}
        for img in frames:
            for k, v in _stages(detector, img).items():
                stages.setdefault(k, []).append(v)
        c = camera.intrinsics
        print(f"vision detect {c.width_px} x {c.height_px}: median {med:.1f} ms, "
              f"p90 {np.percentile(per_frame, 90):.1f} ms CPU over {len(frames)} frames "
              f"({', '.join(f'{int(d)} m {t:.0f}' for d, t in zip(DISTANCES_M, per_frame))} ms); "
              f"detected {detected}/{len(frames)}; target {target_ms:.0f} ms")
        print("  stages (median ms): " + ", ".join(f"{k} {np.median(v):.1f}"
                                                   for k, v in stages.items())
              + f", 5-6 refine+pose {med - sum(np.median(v) for v in stages.values()):.1f}")
        print("  constructor + first call (kernel cache load or compile, first camera only): "
              f"{first_s:.2f} s wall; "
              "the figures above are steady state (every frame detected once before timing)")
        print(f"  baseline: one full-frame cv2.Sobel 3x3 {sobel_ms:.3f} ms CPU; "
              f"detect / Sobel = {med / sobel_ms:.0f}x (target {target_ms / sobel_ms:.0f}x); "
              f"load average {os.getloadavg()[0]:.1f}")
    _close(load0)
