"""Evaluation of the detector on a rendered approach: the seed 000 Table 1 layout.

Per distance bin (distance to the threshold from the renderer's truth): bias and standard
deviation of the altitude (``-Y_R``), lateral (``X_R``) and longitudinal (``Z_R``) errors of the
camera position and of the yaw, pitch and roll errors (error = estimate - truth; the angles are
the aerospace ZYX angles of the camera's forward-right-down axes in the runway-aligned
forward-right-down frame, as ``datasets.render.camera_pose_on_approach`` defines them), and the
detection rate over the frames that see the whole marker. Also the first (farthest) detection,
the distance from which detection is continuous (every frame that sees the whole marker closer
than it is detected), and false detections on frames without the runway. Beyond the last bin,
per 100 m (``far_bins``): detections, wrong readings (the refined corners more than
:data:`WRONG_READING_PX` from the truth: the marker read shifted by whole bars) and the NEES.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from datasets.frames import R_FRDtoC, euler_from_R

__all__ = ["BINS_M", "WRONG_READING_PX", "FrameResult", "Evaluation", "evaluate",
           "attitude_ypr_deg", "format_table", "pose_tangent_error", "pose_nees",
           "corner_error_px", "rendering_hook", "evaluate_approaches", "pooled_summary"]

#: distance bins of the seed's Table 1 (plus 500-600 m), m
BINS_M: tuple[tuple[float, float], ...] = ((50.0, 100.0), (100.0, 200.0), (200.0, 300.0),
                                           (300.0, 400.0), (400.0, 500.0), (500.0, 600.0))

#: rms distance of the refined corners to the truth above which a detection is a wrong reading,
#: px (the marker read shifted by whole bars: 7-10 px on the wide camera at 800-1100 m; right
#: readings stay below ~1.2 px there)
WRONG_READING_PX = 2.0

#: R_VtoR of the renderer: the runway-aligned forward-right-down frame V in R
_R_VtoR = R_FRDtoC


def attitude_ypr_deg(R_CtoR: np.ndarray) -> np.ndarray:
    """(yaw, pitch, roll) of the camera relative to looking along the runway, degrees."""
    R_FRDtoV = _R_VtoR.T @ R_CtoR @ R_FRDtoC
    roll, pitch, yaw = euler_from_R(R_FRDtoV)
    return np.degrees([yaw, pitch, roll])


@dataclass(frozen=True)
class FrameResult:
    """One evaluated frame.

    Attributes:
        distance_m: distance to the threshold (truth), m.
        marker_in_view: every bar corner inside the image (truth).
        runway_in_view: some of the runway inside the image (truth).
        detected: the detector's answer.
        error: (9,) estimate - truth: altitude, lateral, longitudinal (m), yaw, pitch, roll (deg),
            and three NaNs reserved; NaN when not detected.
        elapsed_ms: detection time, ms.
        reason: the detector's reason when not detected.
        nees: ``e^T P^-1 e`` of the pose error in the Pose3 tangent (:func:`pose_nees`) under
            the reported ``cov_pose``; NaN when not detected.
        corner_error_px: rms distance of the detected bar corners (the bars found) to the
            truth, undistorted px; NaN when not detected.
    """

    distance_m: float
    marker_in_view: bool
    runway_in_view: bool
    detected: bool
    error: np.ndarray
    elapsed_ms: float
    reason: str = ""
    nees: float = float("nan")
    corner_error_px: float = float("nan")

    @property
    def wrong_reading(self) -> bool:
        """Detected, with the corners more than :data:`WRONG_READING_PX` from the truth."""
        return bool(self.detected and self.corner_error_px > WRONG_READING_PX)


def pose_tangent_error(R_est, p_est, R_true, p_true) -> np.ndarray:
    """(6,) pose error in the Pose3 tangent of docs/frames.md (right perturbation, in C):
    ``[Log(R_true^T R_est), R_true^T (p_est - p_true)]``."""
    from datasets.frames import so3_log

    R_true = np.asarray(R_true, float)
    return np.concatenate([so3_log(R_true.T @ np.asarray(R_est, float)),
                           R_true.T @ (np.asarray(p_est, float) - np.asarray(p_true, float))])


def pose_nees(R_est, p_est, cov_pose, R_true, p_true) -> float:
    """Normalised estimation error squared ``e^T P^-1 e`` (6 dof: mean 6 if consistent)."""
    e = pose_tangent_error(R_est, p_est, R_true, p_true)
    return float(e @ np.linalg.solve(np.asarray(cov_pose, float), e))


def corner_error_px(corners_px: np.ndarray, truth_px: np.ndarray) -> float:
    """rms distance (px) of the corners found (finite rows of ``corners_px``, (B, 4, 2)) to
    ``truth_px`` (B, 4, 2); NaN if none is found."""
    c = np.asarray(corners_px, float).reshape(-1, 2)
    t = np.asarray(truth_px, float).reshape(-1, 2)
    ok = np.all(np.isfinite(c), axis=1) & np.all(np.isfinite(t), axis=1)
    if not ok.any():
        return float("nan")
    return float(np.sqrt(np.mean(np.sum((c[ok] - t[ok]) ** 2, axis=1))))


def frame_error(R_est, p_est, R_true, p_true) -> np.ndarray:
    """(6,) altitude, lateral, longitudinal errors (m), yaw, pitch, roll errors (deg)."""
    dp = np.asarray(p_est) - np.asarray(p_true)
    da = attitude_ypr_deg(R_est) - attitude_ypr_deg(R_true)
    da = (da + 180.0) % 360.0 - 180.0
    return np.array([-dp[1], dp[0], dp[2], *da])


@dataclass
class Evaluation:
    """Accumulated results; :meth:`summary` gives the JSON object of ``evaluate-vision``."""

    frames: list[FrameResult] = field(default_factory=list)
    runway_free_frames: int = 0
    false_detections: int = 0

    def summary(self) -> dict[str, Any]:
        names = ("altitude_m", "lateral_m", "longitudinal_m", "yaw_deg", "pitch_deg", "roll_deg")
        bins = []
        for lo, hi in BINS_M:
            fr = [f for f in self.frames if lo <= f.distance_m < hi and f.marker_in_view]
            det = [f for f in fr if f.detected]
            row: dict[str, Any] = {"bin_m": [lo, hi], "frames": len(fr),
                                   "detection_rate": (len(det) / len(fr)) if fr else None}
            E = np.array([f.error for f in det]) if det else np.zeros((0, 6))
            for i, name in enumerate(names):
                col = E[:, i] if len(E) else np.zeros(0)
                row[name] = {"bias": float(col.mean()) if col.size else None,
                             "std": float(col.std(ddof=1)) if col.size > 1 else None}
            row["nees"] = _nees_summary(det)
            row["wrong_readings"] = sum(f.wrong_reading for f in det)
            bins.append(row)
        far_bins = []
        far = [f for f in self.frames if f.marker_in_view and f.distance_m >= BINS_M[-1][1]]
        if far:
            for lo in np.arange(BINS_M[-1][1], max(f.distance_m for f in far) + 1e-9, 100.0):
                fr = [f for f in far if lo <= f.distance_m < lo + 100.0]
                det = [f for f in fr if f.detected]
                far_bins.append({"bin_m": [float(lo), float(lo) + 100.0], "frames": len(fr),
                                 "detections": len(det),
                                 "wrong_readings": sum(f.wrong_reading for f in det),
                                 "nees": _nees_summary(det)})
        vis = sorted((f for f in self.frames if f.marker_in_view), key=lambda f: f.distance_m)
        detected = [f.distance_m for f in vis if f.detected]
        continuous = None
        for f in vis:  # from the nearest outwards, until the first miss
            if not f.detected:
                break
            continuous = f.distance_m
        ms = [f.elapsed_ms for f in self.frames]
        false_approach = sum(1 for f in self.frames if not f.runway_in_view and f.detected)
        free = self.runway_free_frames + sum(1 for f in self.frames if not f.runway_in_view)
        return {
            "bins": bins,
            "far_bins": far_bins,
            "wrong_readings": sum(f.wrong_reading for f in self.frames),
            "first_detection_m": max(detected) if detected else None,
            "continuous_from_m": continuous,
            "false_detections": self.false_detections + false_approach,
            "runway_free_frames": free,
            "frames": len(self.frames),
            "median_detect_ms": float(np.median(ms)) if ms else None,
            "missed": [[round(f.distance_m, 1), f.reason] for f in vis if not f.detected],
        }


def _nees_summary(det: list[FrameResult]) -> dict[str, float | None]:
    nees = np.array([f.nees for f in det if np.isfinite(f.nees)])
    return {"mean": float(nees.mean()) if nees.size else None,
            "median": float(np.median(nees)) if nees.size else None}


def _fmt(v: float | None, nd: int = 3) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{nd}f}"


def format_table(summary: dict[str, Any]) -> str:
    """The seed's Table 1 layout (rows: quantities, columns: distance bins)."""
    bins = summary["bins"]
    head = ["Distance from threshold"] + [f"{int(b['bin_m'][0])}-{int(b['bin_m'][1])} m"
                                          for b in bins]
    rows = [head]
    for name, label in (("altitude_m", "altitude [m]"), ("lateral_m", "lateral [m]"),
                        ("longitudinal_m", "longitudinal [m]"), ("yaw_deg", "yaw [deg]"),
                        ("pitch_deg", "pitch [deg]"), ("roll_deg", "roll [deg]")):
        rows.append([f"{label} bias"] + [_fmt(b[name]["bias"], 4) for b in bins])
        rows.append([f"{label} std"] + [_fmt(b[name]["std"], 4) for b in bins])
    rows.append(["pose NEES mean (6 if consistent)"]
                + [_fmt((b.get("nees") or {}).get("mean"), 2) for b in bins])
    rows.append(["detection rate"] + [_fmt(b["detection_rate"], 3) for b in bins])
    rows.append(["frames"] + [str(b["frames"]) for b in bins])
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |" for r in rows]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    s = summary
    lines.append("")
    lines.append(f"first detection: {_fmt(s['first_detection_m'], 1)} m; continuous from: "
                 f"{_fmt(s['continuous_from_m'], 1)} m; false detections: "
                 f"{s['false_detections']} of {s['runway_free_frames']} runway-free frames; "
                 f"wrong readings: {s['wrong_readings']}; "
                 f"median detection time {_fmt(s['median_detect_ms'], 1)} ms")
    return "\n".join(lines)


def evaluate(scenario, seed: int | None = None, max_distance_m: float = 800.0,
             runway_free: int = 20, every: int = 1, detector_options=None,
             progress=None) -> Evaluation:
    """Render ``scenario``'s approach with its first camera and run the detector on every frame.

    The simulator flies the approach (``datasets.simulator.simulate``); each exposure closer than
    ``max_distance_m`` to the threshold is rendered with the scenario's render options (default
    degradations), encoded and decoded as the sensor delivers it, and detected. Then
    ``runway_free`` frames from ``datasets.render.runway_free_poses`` are rendered and detected.

    Args:
        scenario: a ``datasets.scenario.Scenario`` with at least one camera.
        seed: overrides the scenario's seed (also seeds the renderer).
        max_distance_m: frames farther from the threshold are skipped, m.
        runway_free: number of extra frames without the runway.
        every: evaluate every ``every``-th frame.
        detector_options: ``vision.DetectorOptions`` (default options when None).
        progress: optional callable ``(n_done: int) -> None`` after each evaluated frame.
    """
    import time

    import cv2

    from datasets.render import Renderer, RenderOptions
    from datasets.render.renderer import runway_free_poses
    from datasets.simulator import simulate
    from vision.detector import DetectorOptions, MarkerDetector

    if not scenario.cameras:
        raise ValueError(f"scenario {scenario.name!r} has no camera")
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    cam_opt = scenario.cameras[0]
    camera = cam_opt.camera
    runway = scenario.runway
    options = scenario.render[0] if getattr(scenario, "render", ()) else RenderOptions()
    base_seed = scenario.seed if seed is None else seed
    renderer = Renderer(camera, runway, options, seed=base_seed * 16)
    detector = MarkerDetector(camera, runway.marker, detector_options or DetectorOptions())
    ev = Evaluation()

    def run(frame) -> tuple[bool, Any, float]:
        data = np.frombuffer(frame.encode(), np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        t0 = time.perf_counter()
        det = detector.detect(image)
        return det.detected, det, (time.perf_counter() - t0) * 1e3

    def on_frame(frame) -> None:
        ok, det, ms = run(frame)
        tr = frame.truth
        R_true = _R_from_truth(tr)
        err = frame_error(det.R_CtoR, det.p_CinR_m, R_true, tr.p_CinR_m) if ok else \
            np.full(6, np.nan)
        nees = pose_nees(det.R_CtoR, det.p_CinR_m, det.cov_pose, R_true, tr.p_CinR_m) if ok \
            else float("nan")
        ev.frames.append(FrameResult(float(tr.distance_to_threshold_m),
                                     bool(np.all(tr.corners_visible)), bool(tr.runway_in_view),
                                     ok, err, ms, det.reason, nees,
                                     corner_error_px(det.corners_px, tr.corners_px) if ok
                                     else float("nan")))
        if progress is not None:
            progress(len(ev.frames))

    simulate(scenario, seed=seed,
             image_hook=rendering_hook(renderer, camera.name, runway, every, max_distance_m, on_frame))
    for i, (R, p) in enumerate(runway_free_poses(camera, runway, runway_free, seed=base_seed)):
        frame = renderer.render(R, p, frame_id=10_000_000 + i)
        ok, _, _ = run(frame)
        ev.runway_free_frames += 1
        ev.false_detections += int(ok)
    return ev


def evaluate_approaches(scenario, seeds, workers: int = 1, progress=None,
                        **options) -> list[Evaluation]:
    """:func:`evaluate` on several approaches, one per seed of ``seeds`` (the seed sets the
    rendered ground texture, the paint wear and every noise draw, so each is another approach
    to the same runway), in ``workers`` processes; ``options`` are :func:`evaluate`'s keywords.

    ``progress`` is called as ``progress(done, total)`` after each finished approach. The
    results come back in the order of ``seeds``.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must not be empty")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct, got {seeds}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out: dict[int, Evaluation] = {}
    if workers == 1 or len(seeds) == 1:
        for s in seeds:
            out[s] = evaluate(scenario, seed=s, **options)
            if progress is not None:
                progress(len(out), len(seeds))
    else:
        import concurrent.futures as cf
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # numba / OpenCV threads do not survive a fork
        with cf.ProcessPoolExecutor(min(workers, len(seeds)), mp_context=ctx) as pool:
            futures = {pool.submit(evaluate, scenario, s, **options): s for s in seeds}
            for fut in cf.as_completed(futures):
                out[futures[fut]] = fut.result()
                if progress is not None:
                    progress(len(out), len(seeds))
    return [out[s] for s in seeds]


def pooled_summary(evaluations, seeds) -> dict[str, Any]:
    """The ``evaluate-vision`` summary over several approaches, as the seed's Table 1 gives it
    ("average of 4 approaches"): every bin's bias and std are over the frames of all approaches
    together, so the std holds the approach-to-approach change of the bias as well (the seed:
    "standard deviations in the table are larger than the real disturbance (bias change
    added)"), and the bias is the level an error model of the sensor needs.

    Counts (frames, false detections, runway-free frames, wrong readings) are sums;
    ``first_detection_m`` and ``continuous_from_m`` are the smallest over the approaches (every
    approach was detected from there on; None if one approach never was, or was not
    continuous). ``approaches`` lists each approach's own figures: ``seed``,
    ``first_detection_m``, ``continuous_from_m``, ``false_detections``, ``missed`` and per bin
    ``bin_m``, ``frames``, ``detection_rate`` and each axis's {``bias``, ``std``}.
    """
    evaluations = list(evaluations)
    seeds = [int(s) for s in seeds]
    if len(evaluations) != len(seeds) or not evaluations:
        raise ValueError("one seed per evaluation, at least one")
    pooled = Evaluation(frames=[f for ev in evaluations for f in ev.frames],
                        runway_free_frames=sum(ev.runway_free_frames for ev in evaluations),
                        false_detections=sum(ev.false_detections for ev in evaluations))
    summary = pooled.summary()
    per = [ev.summary() for ev in evaluations]
    axes = ("altitude_m", "lateral_m", "longitudinal_m", "yaw_deg", "pitch_deg", "roll_deg")

    def least(key: str) -> float | None:
        vals = [s[key] for s in per]
        return None if any(v is None for v in vals) else min(vals)

    summary["first_detection_m"] = least("first_detection_m")
    summary["continuous_from_m"] = least("continuous_from_m")
    summary["missed"] = [[seed, *m] for seed, s in zip(seeds, per) for m in s["missed"]]
    summary["approaches"] = [
        {"seed": seed, "first_detection_m": s["first_detection_m"],
         "continuous_from_m": s["continuous_from_m"], "false_detections": s["false_detections"],
         "missed": s["missed"],
         "bins": [{"bin_m": b["bin_m"], "frames": b["frames"],
                   "detection_rate": b["detection_rate"], **{a: b[a] for a in axes}}
                  for b in s["bins"]]}
        for seed, s in zip(seeds, per)]
    return summary


def rendering_hook(renderer, camera_name: str, runway, every: int, max_distance_m: float,
                   on_frame: Callable[[Any], None]) -> Callable[[Any], None]:
    """A simulator ``image_hook`` that renders every ``every``-th exposure of camera
    ``camera_name`` within ``max_distance_m`` of the threshold with ``renderer`` (the
    exposure's pose and motion) and hands the ``RenderedFrame`` to ``on_frame``; the simulator
    gets no frame back (nothing is stored)."""
    def hook(ctx) -> None:
        exp = ctx.exposure
        if exp.camera != camera_name or exp.frame_id % every:
            return None
        if -ctx.p_CinR_m[2] - runway.marker_setback_m > max_distance_m:
            return None
        on_frame(renderer.render(ctx.R_CtoR, ctx.p_CinR_m, ctx.omega_CinC_radps, ctx.v_CinR_mps,
                                 exposure_s=exp.exposure_s, t_ns=exp.t_ns, frame_id=exp.frame_id))
        return None
    return hook


def _R_from_truth(truth) -> np.ndarray:
    from datasets.frames import R_from_quat_wxyz

    return R_from_quat_wxyz(truth.q_CtoR_wxyz)
