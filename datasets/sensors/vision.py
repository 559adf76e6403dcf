"""Camera exposures and simulated vision fixes (the detector's output, from truth plus noise).

Each camera exposes at ``rate_hz``; every exposure is announced at once (``CameraExposure``,
arrival 1 ms after the exposure centre, as the seed paper's sensor does) and, when the marker is
detectable, a ``VisionFix`` arrives after the processing delay (mean + jitter).

The fix is statistically what a corner-based detector produces: bar corners are the true
(undistorted) projections plus white pixel noise sigma; the pose covariance is the Gauss-Newton
covariance of planar PnP on those corners, ``P = sigma^2 (J^T J)^-1`` with ``J`` the Jacobian of
the corner projections with respect to the GTSAM ``Pose3`` tangent of ``(R_CtoR, p_CinR)``; the
reported pose is the truth perturbed by a draw from ``P``, and the key features (runway corners
and side-line vanishing point) are projected from that perturbed pose, with covariance
``J_k P J_k^T``. A noiseless run reports the true pose and features (with the same covariances).

The marker is detectable when every corner is in front of the camera and inside the image
(margin 2 px) and every bar is at least ``min_bar_width_px`` wide and ``min_bar_length_px`` long
(foreshortened) in the image.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from datasets.frames import F64, quat_wxyz_from_R, so3_exp
from datasets.records import CameraExposure, CameraFrame, VisionFix
from datasets.sensors import SensorContext
from datasets.trajectory import NS

_EPS = 1e-6
#: the share of each whitened pose-error component (rot x, y, z, trans x, y, z in C, each
#: conditioned on the ones before it) correlated from frame to frame, as the marker detector
#: shows it on rendered approaches (docs/fusion.md "Vision-error state": E[w(t) w(t + s)] on
#: three approaches of their own ground texture, 0.27 / 0.31 / 0.14 at 1 / 3 / 10 s in camera
#: pitch, 0.14 / 0.17 / -0.05 in roll, |.| <= 0.08 elsewhere); with
#: :data:`POSE_ERROR_CORRELATED_TAU_S` the simulator's default and the fusion's pose-coupling
#: default
POSE_ERROR_CORRELATED_FRACTION = (0.55, 0.05, 0.3, 0.05, 0.05, 0.05)
#: its time constant, s
POSE_ERROR_CORRELATED_TAU_S = 10.0


@dataclass(frozen=True)
class CameraOptions:
    """One camera of a scenario.

    Attributes:
        camera: the camera model (``datasets.camera.Camera``, intrinsics and extrinsics).
        rate_hz: exposure rate (default 10 Hz).
        exposure_ms: exposure duration.
        phase_ms: offset of the exposures from the IMU sample grid (exposures fall between IMU
            samples, as they do on real hardware).
        announce_delay_ms: delay of the exposure announcement.
        processing_delay_ms: mean delay from exposure to the vision result (default 60 ms).
        jitter_ms: std of that delay (the delay is at least 20 ms).
        pixel_sigma_px: corner noise, px.
        min_bar_width_px: the narrowest bar must be at least this wide to be detected.
        min_bar_length_px: ... and its foreshortened length (near to far edge) at least this
            long. The default 5 px puts first detection near 450 m with the SZTAKI wide and
            760 m with the narrow camera on the Septfonds marker (the seed saw 470 m and 550 m).
        max_range_m: no detection beyond this camera-to-marker distance.
        correlated_fraction: the share ``rho_k`` of each whitened pose-error component that
            is correlated from frame to frame (one value, or six in the order of ``cov_pose``:
            rot x, y, z, trans x, y, z in C, each conditioned on the ones before it). The
            fix's pose error is ``d = L (sqrt(1 - rho^2) n + w)`` with ``L L^T = cov_pose``,
            ``n`` white and ``w`` a first-order Gauss-Markov vector of std ``rho`` and time
            constant ``correlated_tau_s``, so each fix's error still has the reported
            covariance. The default is what the marker detector shows on rendered approaches
            (the same ground texture under the same bars, frame after frame; docs/fusion.md,
            "Vision-error state"): camera pitch and roll carry it. 0 gives white fixes.
        correlated_tau_s: time constant of ``w``, s.
    """

    camera: object
    rate_hz: float = 10.0
    exposure_ms: float = 2.0
    phase_ms: float = 2.3
    announce_delay_ms: float = 1.0
    processing_delay_ms: float = 60.0
    jitter_ms: float = 10.0
    pixel_sigma_px: float = 0.5
    min_bar_width_px: float = 2.0
    min_bar_length_px: float = 5.0
    max_range_m: float = 3000.0
    correlated_fraction: float | tuple[float, ...] = POSE_ERROR_CORRELATED_FRACTION
    correlated_tau_s: float = POSE_ERROR_CORRELATED_TAU_S

    def __post_init__(self) -> None:
        if not 0.1 <= self.rate_hz <= 100:
            raise ValueError("camera rate_hz must be within [0.1, 100]")
        if self.processing_delay_ms < 0 or self.jitter_ms < 0 or self.pixel_sigma_px <= 0:
            raise ValueError("camera delays must be >= 0 and pixel_sigma_px > 0")
        rho = self.correlated_fraction
        if not isinstance(rho, (int, float)):
            rho = tuple(float(r) for r in rho)
            object.__setattr__(self, "correlated_fraction", rho)
        vals = rho if isinstance(rho, tuple) else (float(rho),)
        if len(vals) not in (1, 6) or not all(0.0 <= r < 1.0 for r in vals):
            raise ValueError("camera correlated_fraction must be one value or six, each within [0, 1)")
        if not self.correlated_tau_s > 0:
            raise ValueError("camera correlated_tau_s must be > 0")


@dataclass(frozen=True)
class FrameContext:
    """Everything an image renderer needs to draw one exposure.

    Attributes:
        exposure: the announcement (time, camera, frame id, exposure duration).
        camera: camera model.
        runway: runway model (markings, marker, frame).
        R_CtoR, p_CinR_m: camera pose in R at the exposure centre.
        omega_CinC_radps: camera angular rate in C (for motion blur).
        v_CinR_mps: camera velocity in R.
    """

    exposure: CameraExposure
    camera: object
    runway: object
    R_CtoR: F64
    p_CinR_m: F64
    omega_CinC_radps: F64
    v_CinR_mps: F64


#: A renderer: returns the encoded frame for an exposure, or None to skip it.
ImageHook = Callable[[FrameContext], "CameraFrame | None"]


def camera_pose_inR(ctx: SensorContext, camera, t_ns: int) -> tuple[F64, F64, F64, F64]:
    """(R_CtoR, p_CinR_m, omega_CinC_radps, v_CinR_mps) of a camera at ``t_ns``."""
    s = ctx.state(t_ns)
    ext = camera.extrinsics
    R_NtoR = ctx.frame.R_NtoR
    R_CtoB = ext.R_BtoC.T
    R_CtoR = R_NtoR @ s.R_BtoN @ R_CtoB
    lever = np.asarray(ext.p_CinB_m, dtype=float)
    p_CinR = ctx.frame.ned_to_runway(s.p_BinN_m + s.R_BtoN @ lever)
    omega_C = ext.R_BtoC @ s.omega_BinB_radps
    v_CinR = R_NtoR @ (s.v_BinN_mps + s.R_BtoN @ np.cross(s.omega_BinB_radps, lever))
    return R_CtoR, p_CinR, omega_C, v_CinR


def _project(K: F64, R_CtoR: F64, p_CinR: F64, P_inR: F64) -> tuple[F64, F64]:
    """Undistorted pixels (n, 2) and depths (n,) of points P_inR (n, 3)."""
    p_C = (P_inR - p_CinR) @ R_CtoR  # rows: R_CtoR^T (P - p)
    z = p_C[:, 2]
    uvw = p_C @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def _retract(R: F64, p: F64, d: F64) -> tuple[F64, F64]:
    """Pose3 retraction (first-order exact): R Exp(d_rot), p + R d_trans."""
    return R @ so3_exp(d[:3]), p + R @ d[3:]


def _jacobian(K: F64, R: F64, p: F64, pts: F64) -> F64:
    """d(uv.ravel())/d(pose tangent), central differences, (2n, 6)."""
    J = np.zeros((2 * len(pts), 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = _EPS
        up, _ = _project(K, *_retract(R, p, d), pts)
        um, _ = _project(K, *_retract(R, p, -d), pts)
        J[:, i] = ((up - um) / (2 * _EPS)).ravel()
    return J


def _key_points(K: F64, R: F64, p: F64, key_inR: F64) -> F64:
    """(3, 2) key features: runway corners and the side-line vanishing point."""
    corners, _ = _project(K, R, p, key_inR)
    d_C = R.T @ np.array([0.0, 0.0, 1.0])  # direction (0,0,1) of R seen in C
    vp = K @ d_C
    return np.vstack([corners, vp[:2] / vp[2]])


def _key_jacobian(K: F64, R: F64, p: F64, key_inR: F64) -> F64:
    J = np.zeros((6, 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = _EPS
        kp = _key_points(K, *_retract(R, p, d), key_inR)
        km = _key_points(K, *_retract(R, p, -d), key_inR)
        J[:, i] = ((kp - km) / (2 * _EPS)).ravel()
    return J


@dataclass(frozen=True)
class VisionOutput:
    exposures: list[CameraExposure]
    fixes: list[VisionFix]
    frames: list[CameraFrame]


def simulate(
    ctx: SensorContext, opt: CameraOptions, runway, rng: np.random.Generator,
    image_hook: ImageHook | None = None,
) -> VisionOutput:
    cam = opt.camera
    K = np.asarray(cam.intrinsics.K, dtype=float)
    corners_inR = np.asarray(runway.marker.corners_inR_m(), dtype=float).reshape(-1, 3)
    n_bars = len(corners_inR) // 4
    key_inR = np.asarray(runway.marker.key_points_inR_m(), dtype=float)
    centre_inR = corners_inR.mean(axis=0)
    exposures: list[CameraExposure] = []
    fixes: list[VisionFix] = []
    frames: list[CameraFrame] = []
    sigma = opt.pixel_sigma_px
    rho = np.broadcast_to(np.asarray(opt.correlated_fraction, dtype=float), (6,))
    white = np.sqrt(1.0 - rho * rho)
    w = rho * rng.standard_normal(6) if ctx.noise else np.zeros(6)  # stationary start
    t_w = None  # time of the last fix (the Gauss-Markov state's)
    for frame_id, t in enumerate(ctx.sample_times(opt.rate_hz, int(opt.phase_ms * 1e6))):
        t = int(t)
        exp = CameraExposure(t, t + int(opt.announce_delay_ms * 1e6), cam.name, frame_id,
                             opt.exposure_ms / 1e3)
        exposures.append(exp)
        R, p, omega_C, v_R = camera_pose_inR(ctx, cam, t)
        if image_hook is not None:
            frame = image_hook(FrameContext(exp, cam, runway, R, p, omega_C, v_R))
            if frame is not None:
                frames.append(frame)
        if np.linalg.norm(centre_inR - p) > opt.max_range_m:
            continue
        # detectability on the *distorted* image the detector sees
        p_C = (corners_inR - p) @ R
        if np.any(p_C[:, 2] <= 0.1):
            continue
        uv_dist, _ = cam.intrinsics.project(p_C)
        if not np.all(cam.intrinsics.in_image(uv_dist, margin_px=2.0)):
            continue
        uv, _ = _project(K, R, p, corners_inR)
        bars = uv.reshape(n_bars, 4, 2)
        bar_width = np.minimum(np.linalg.norm(bars[:, 1] - bars[:, 0], axis=1),
                               np.linalg.norm(bars[:, 2] - bars[:, 3], axis=1))
        bar_length = np.linalg.norm(0.5 * (bars[:, 2] + bars[:, 3] - bars[:, 0] - bars[:, 1]), axis=1)
        if bar_width.min() < opt.min_bar_width_px or bar_length.min() < opt.min_bar_length_px:
            continue
        J = _jacobian(K, R, p, corners_inR)
        info = J.T @ J
        if np.linalg.cond(info) > 1e14:
            continue
        P = sigma * sigma * np.linalg.inv(info)
        P = 0.5 * (P + P.T)
        if ctx.noise:
            if t_w is not None:
                a = np.exp(-(t - t_w) / 1e9 / opt.correlated_tau_s)
                w = a * w + np.sqrt(1.0 - a * a) * rho * rng.standard_normal(6)
            t_w = t
            d = np.linalg.cholesky(P + 1e-18 * np.eye(6)) @ (white * rng.standard_normal(6) + w)
            R_m, p_m = _retract(R, p, d)
            corners_m = uv + rng.standard_normal(uv.shape) * sigma
            delay = opt.processing_delay_ms + rng.standard_normal() * opt.jitter_ms
        else:
            R_m, p_m, corners_m = R, p, uv
            delay = opt.processing_delay_ms
        Jk = _key_jacobian(K, R_m, p_m, key_inR)
        cov_key = Jk @ P @ Jk.T
        fixes.append(VisionFix(
            t_ns=t, arrival_t_ns=t + int(max(delay, 20.0) * 1e6), camera=cam.name,
            frame_id=frame_id, p_CinR_m=p_m, q_CtoR_wxyz=quat_wxyz_from_R(R_m),
            cov_pose=P, uv_key_px=_key_points(K, R_m, p_m, key_inR),
            cov_key=0.5 * (cov_key + cov_key.T), corners_px=corners_m.reshape(n_bars, 4, 2),
            match_cost=0.0,
        ))
    return VisionOutput(exposures, fixes, frames)
