"""The vision sensor's MAVLink messages (``runwaynav vision-sensor``): encoding and decoding.

One frame of the vision front-end travels as three standard MAVLink 2 messages of the
``common`` dialect (layout and reasons in ``docs/formats/vision-sensor.md``):

1. ``CAMERA_TRIGGER`` (112) at capture: ``time_usec`` = exposure centre, ``seq`` = frame id;
2. ``DEBUG_FLOAT_ARRAY`` (350) named ``RWN_KEY`` when the detector is done: the three key image
   features, their 6x6 covariance, the matching cost, the processing latency and the frame id
   (``array_id`` = low 16 bits, ``data[1]`` = high 16 bits);
3. ``ODOMETRY`` (331) right after it: the camera pose in the runway FRD frame F with its 6x6
   covariance (or ``VISION_POSITION_ESTIMATE`` (102), Euler angles, on request).

Frames (``docs/frames.md``): **F** is the runway frame R re-ordered into a local FRD frame,
``x_F = Z_R`` (along the runway, landing direction), ``y_F = X_R`` (right), ``z_F = Y_R``
(down): the NED frame of the runway origin turned by the runway heading about the down axis
(``MAV_FRAME_LOCAL_FRD``). The pose is that of the camera's FRD frame C' (``x = z_C`` optical
axis, ``y = x_C``, ``z = y_C``; ``MAV_FRAME_BODY_FRD``), so a level camera on the centre line
looking along the runway has the null rotation. The covariance is that of ``[dp_F, dtheta_F]``
with ``p = p_hat + dp_F`` and ``R_C'toF = Exp(dtheta_F) R_hat`` (rotation about the F axes),
an exact linear image of ``VisionFix.cov_pose`` (GTSAM ``Pose3`` tangent, right perturbation).

Values are float32 on the wire: positions keep ~1e-7 relative precision (0.1 mm at 1 km), far
below the vision noise; times are whole microseconds. Decoding failures raise
:class:`VisionMessageError` (a ``ValueError``: the telemetry decoder counts it as a rejection).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from datasets.frames import R_FRDtoC, R_from_euler, R_from_quat_wxyz, euler_from_R, quat_wxyz_from_R
from datasets.records import VisionFix

#: MAVLink enum values used (common.xml)
MAV_FRAME_BODY_FRD = 12
MAV_FRAME_LOCAL_FRD = 20
MAV_ESTIMATOR_TYPE_VISION = 2
MAV_TYPE_CAMERA = 30
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_COMP_ID_CAMERA = 100

#: name of the key-feature DEBUG_FLOAT_ARRAY
KEY_ARRAY_NAME = "RWN_KEY"
#: layout version written in data[0]
KEY_FORMAT_VERSION = 1
#: latency is carried in whole microseconds in a float32: exact below 2^24 us (16.7 s)
MAX_LATENCY_US = 2**24 - 1
_I_VERSION, _I_SEQ_HI, _I_LATENCY_US, _I_COST = 0, 1, 2, 3
_UV = slice(4, 10)
_COV = slice(10, 31)
KEY_ARRAY_LENGTH = 58
_TRIU = np.triu_indices(6)

#: runway frame R -> runway FRD frame F (x_F = Z_R, y_F = X_R, z_F = Y_R)
R_RtoF = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


class VisionMessageError(ValueError):
    """A vision-sensor message that cannot be turned into (part of) a ``VisionFix``."""


@dataclass(frozen=True)
class KeyFeatures:
    """The content of one ``RWN_KEY`` array.

    Attributes:
        time_usec: exposure centre on the sender's clock, us.
        frame_id: frame sequence number (the ``CAMERA_TRIGGER`` seq).
        latency_us: exposure centre to result, on the sender's clock, us.
        match_cost: representation-matching cost.
        uv_key_px: (3, 2) undistorted key features (as ``VisionFix.uv_key_px``).
        cov_key: (6, 6) their covariance, px^2.
    """

    time_usec: int
    frame_id: int
    latency_us: int
    match_cost: float
    uv_key_px: np.ndarray
    cov_key: np.ndarray


@dataclass(frozen=True)
class CameraPose:
    """The pose part of a fix (from ``ODOMETRY`` or ``VISION_POSITION_ESTIMATE``).

    Attributes:
        time_usec: exposure centre on the sender's clock, us.
        p_CinR_m: (3,) camera position in R, m.
        R_CtoR: (3, 3) camera attitude in R.
        cov_pose: (6, 6) as ``VisionFix.cov_pose``.
    """

    time_usec: int
    p_CinR_m: np.ndarray
    R_CtoR: np.ndarray
    cov_pose: np.ndarray


# --- frames and covariances -------------------------------------------------------------------
def pose_in_F(p_CinR_m: np.ndarray, R_CtoR: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(p_CinF_m, R_C'toF)``: the camera FRD frame C' in the runway FRD frame F."""
    return R_RtoF @ np.asarray(p_CinR_m, float), R_RtoF @ np.asarray(R_CtoR, float) @ R_FRDtoC


def pose_in_R(p_CinF_m: np.ndarray, R_CptoF: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pose_in_F`: ``(p_CinR_m, R_CtoR)``."""
    R_CtoR = R_RtoF.T @ np.asarray(R_CptoF, float) @ R_FRDtoC.T
    return R_RtoF.T @ np.asarray(p_CinF_m, float), R_CtoR


def _tangent_to_F(R_CtoR: np.ndarray) -> np.ndarray:
    """T with ``[dp_F, dtheta_F] = T [dtheta_C, dt_C]`` (Pose3 right perturbation -> F)."""
    M = R_RtoF @ np.asarray(R_CtoR, float)  # = R_CtoF
    T = np.zeros((6, 6))
    T[:3, 3:] = M
    T[3:, :3] = M
    return T


def cov_pose_to_F(cov_pose: np.ndarray, R_CtoR: np.ndarray) -> np.ndarray:
    """``VisionFix.cov_pose`` as the covariance of ``[dp_F (m), dtheta_F (rad)]``."""
    T = _tangent_to_F(R_CtoR)
    return T @ np.asarray(cov_pose, float) @ T.T


def cov_F_to_pose(cov_F: np.ndarray, R_CtoR: np.ndarray) -> np.ndarray:
    """Inverse of :func:`cov_pose_to_F` (T is orthogonal)."""
    T = _tangent_to_F(R_CtoR)
    out = T.T @ np.asarray(cov_F, float) @ T
    return 0.5 * (out + out.T)


def _euler_rate_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """E with ``dtheta_F = E [droll, dpitch, dyaw]`` for ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([[cy * cp, -sy, 0.0], [sy * cp, cy, 0.0], [-sp, 0.0, 1.0]])


def _triu(cov: np.ndarray) -> list[float]:
    c = 0.5 * (np.asarray(cov, float) + np.asarray(cov, float).T)
    return [float(v) for v in c[_TRIU]]


def _from_triu(values: Any, what: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (21,):
        raise VisionMessageError(f"{what}: expected 21 covariance values, got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise VisionMessageError(f"{what}: covariance unknown or not finite")
    out = np.zeros((6, 6))
    out[_TRIU] = v
    out = out + out.T - np.diag(np.diag(out))
    if np.any(np.diag(out) <= 0):
        raise VisionMessageError(f"{what}: covariance with a non-positive variance")
    return out


def _usec(t_ns: int) -> int:
    us = int(round(int(t_ns) / 1000))
    if not 0 <= us < 2**64:
        raise VisionMessageError(f"time {t_ns} ns does not fit a uint64 of microseconds")
    return us


# --- encoding ---------------------------------------------------------------------------------
def heartbeat_message(mav: Any) -> Any:
    """The camera component's HEARTBEAT (``MAV_TYPE_CAMERA``, no autopilot, active)."""
    return mav.heartbeat_encode(MAV_TYPE_CAMERA, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)


def trigger_message(mav: Any, t_ns: int, frame_id: int) -> Any:
    """``CAMERA_TRIGGER`` for the exposure centred at ``t_ns`` of frame ``frame_id``."""
    if not 0 <= int(frame_id) < 2**32:
        raise VisionMessageError(f"frame id {frame_id} does not fit a uint32")
    return mav.camera_trigger_encode(_usec(t_ns), int(frame_id))


def key_message(mav: Any, fix: VisionFix) -> Any:
    """``DEBUG_FLOAT_ARRAY`` ``RWN_KEY`` of a fix (key features, covariance, latency, frame id)."""
    if not 0 <= fix.frame_id < 2**32:
        raise VisionMessageError(f"frame id {fix.frame_id} does not fit a uint32")
    latency_us = _usec(fix.arrival_t_ns) - _usec(fix.t_ns)
    if latency_us > MAX_LATENCY_US:
        raise VisionMessageError(f"latency {latency_us} us beyond {MAX_LATENCY_US} us")
    data = [0.0] * KEY_ARRAY_LENGTH
    data[_I_VERSION] = float(KEY_FORMAT_VERSION)
    data[_I_SEQ_HI] = float(fix.frame_id >> 16)
    data[_I_LATENCY_US] = float(latency_us)
    data[_I_COST] = float(fix.match_cost)
    data[_UV] = [float(v) for v in np.asarray(fix.uv_key_px).ravel()]
    data[_COV] = _triu(fix.cov_key)
    return mav.debug_float_array_encode(_usec(fix.t_ns), KEY_ARRAY_NAME.encode(),
                                        fix.frame_id & 0xFFFF, data)


def odometry_message(mav: Any, fix: VisionFix) -> Any:
    """``ODOMETRY`` of a fix: pose of C' in F, covariance of ``[dp_F, dtheta_F]``."""
    R_CtoR = R_from_quat_wxyz(fix.q_CtoR_wxyz)
    p_F, R_F = pose_in_F(fix.p_CinR_m, R_CtoR)
    q = quat_wxyz_from_R(R_F)
    nan = float("nan")
    vel_cov = [nan] + [0.0] * 20  # "unknown": NaN in the first element
    return mav.odometry_encode(
        _usec(fix.t_ns), MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD, *(float(v) for v in p_F),
        [float(v) for v in q], nan, nan, nan, nan, nan, nan,
        _triu(cov_pose_to_F(fix.cov_pose, R_CtoR)), vel_cov, 0, MAV_ESTIMATOR_TYPE_VISION, 0)


def vision_position_estimate_message(mav: Any, fix: VisionFix) -> Any:
    """``VISION_POSITION_ESTIMATE`` of a fix: C' in F with ZYX Euler angles; the covariance of
    ``[dp_F, droll, dpitch, dyaw]``."""
    R_CtoR = R_from_quat_wxyz(fix.q_CtoR_wxyz)
    p_F, R_F = pose_in_F(fix.p_CinR_m, R_CtoR)
    roll, pitch, yaw = euler_from_R(R_F)
    if abs(math.cos(pitch)) < 1e-3:
        raise VisionMessageError("camera pointing straight up or down: Euler angles singular")
    A = np.eye(6)
    A[3:, 3:] = np.linalg.inv(_euler_rate_matrix(roll, pitch, yaw))
    cov = A @ cov_pose_to_F(fix.cov_pose, R_CtoR) @ A.T
    return mav.vision_position_estimate_encode(_usec(fix.t_ns), *(float(v) for v in p_F), roll,
                                               pitch, yaw, _triu(cov), 0)


def fix_messages(mav: Any, fix: VisionFix, pose_message: str = "odometry") -> list[Any]:
    """The messages of one fix, in sending order: ``RWN_KEY`` then the pose."""
    if pose_message == "odometry":
        pose = odometry_message(mav, fix)
    elif pose_message == "vision_position_estimate":
        pose = vision_position_estimate_message(mav, fix)
    else:
        raise VisionMessageError(f"pose message {pose_message!r}: odometry or "
                                 "vision_position_estimate")
    return [key_message(mav, fix), pose]


# --- decoding ---------------------------------------------------------------------------------
def _name(msg: Any) -> str:
    name = msg.name
    if isinstance(name, (bytes, bytearray)):
        name = bytes(name).split(b"\0", 1)[0].decode("ascii", "replace")
    return str(name).rstrip("\0")


def is_key_message(msg: Any) -> bool:
    """Whether a ``DEBUG_FLOAT_ARRAY`` is a runwaynav ``RWN_KEY`` array."""
    return _name(msg) == KEY_ARRAY_NAME


def decode_key(msg: Any) -> KeyFeatures:
    """The key features of an ``RWN_KEY`` ``DEBUG_FLOAT_ARRAY``."""
    if not is_key_message(msg):
        raise VisionMessageError(f"DEBUG_FLOAT_ARRAY {_name(msg)!r} is not {KEY_ARRAY_NAME}")
    data = np.asarray(list(msg.data) + [0.0] * (KEY_ARRAY_LENGTH - len(msg.data)), np.float64)
    if data[_I_VERSION] != KEY_FORMAT_VERSION:
        raise VisionMessageError(f"{KEY_ARRAY_NAME} layout version {data[_I_VERSION]:g} "
                                 f"(this reader knows {KEY_FORMAT_VERSION})")
    seq_hi, latency = data[_I_SEQ_HI], data[_I_LATENCY_US]
    if not (0 <= seq_hi < 2**16 and seq_hi == int(seq_hi)):
        raise VisionMessageError(f"{KEY_ARRAY_NAME}: bad frame id high word {seq_hi}")
    if not (0 <= latency <= MAX_LATENCY_US and latency == int(latency)):
        raise VisionMessageError(f"{KEY_ARRAY_NAME}: bad latency {latency} us")
    uv = data[_UV].reshape(3, 2)
    if not (np.all(np.isfinite(uv)) and math.isfinite(data[_I_COST])):
        raise VisionMessageError(f"{KEY_ARRAY_NAME}: key features not finite")
    return KeyFeatures(int(msg.time_usec), (int(seq_hi) << 16) | int(msg.array_id), int(latency),
                       float(data[_I_COST]), uv, _from_triu(data[_COV], KEY_ARRAY_NAME))


def _rotation_F(q_wxyz: Any, what: str) -> np.ndarray:
    q = np.asarray(list(q_wxyz), np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise VisionMessageError(f"{what}: quaternion not finite")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-3:
        raise VisionMessageError(f"{what}: quaternion norm {n:.4f}, not a unit quaternion")
    return R_from_quat_wxyz(q / n)


def _position(msg: Any, what: str) -> np.ndarray:
    p = np.array([msg.x, msg.y, msg.z], np.float64)
    if not np.all(np.isfinite(p)):
        raise VisionMessageError(f"{what}: position not finite")
    return p


def is_vision_odometry(msg: Any) -> bool:
    """Whether an ``ODOMETRY`` claims to be a vision sensor's (frames F / C', estimator VISION);
    other ODOMETRY (an autopilot's or ``runwaynav live``'s estimate) is not a measurement."""
    return ((msg.frame_id, msg.child_frame_id) == (MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD)
            and getattr(msg, "estimator_type", MAV_ESTIMATOR_TYPE_VISION)
            == MAV_ESTIMATOR_TYPE_VISION)


def decode_odometry(msg: Any) -> CameraPose:
    """The camera pose of a runwaynav ``ODOMETRY`` (local FRD parent, body FRD child, vision)."""
    if (msg.frame_id, msg.child_frame_id) != (MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD):
        raise VisionMessageError(f"ODOMETRY frames ({msg.frame_id}, {msg.child_frame_id}), "
                                 f"expected LOCAL_FRD ({MAV_FRAME_LOCAL_FRD}) / BODY_FRD "
                                 f"({MAV_FRAME_BODY_FRD})")
    if getattr(msg, "estimator_type", MAV_ESTIMATOR_TYPE_VISION) != MAV_ESTIMATOR_TYPE_VISION:
        raise VisionMessageError(f"ODOMETRY estimator type {msg.estimator_type}, expected "
                                 f"VISION ({MAV_ESTIMATOR_TYPE_VISION})")
    p_CinR, R_CtoR = pose_in_R(_position(msg, "ODOMETRY"), _rotation_F(msg.q, "ODOMETRY"))
    cov_F = _from_triu(msg.pose_covariance, "ODOMETRY")
    return CameraPose(int(msg.time_usec), p_CinR, R_CtoR, cov_F_to_pose(cov_F, R_CtoR))


def decode_vision_position_estimate(msg: Any) -> CameraPose:
    """The camera pose of a ``VISION_POSITION_ESTIMATE`` in the convention of this module."""
    rpy = (float(msg.roll), float(msg.pitch), float(msg.yaw))
    if not all(math.isfinite(a) for a in rpy):
        raise VisionMessageError("VISION_POSITION_ESTIMATE: attitude not finite")
    if abs(math.cos(rpy[1])) < 1e-3:
        raise VisionMessageError("VISION_POSITION_ESTIMATE: pitch at +-90 deg (Euler singular)")
    R_F = R_from_euler(*rpy)
    p_CinR, R_CtoR = pose_in_R(_position(msg, "VISION_POSITION_ESTIMATE"), R_F)
    cov = _from_triu(msg.covariance, "VISION_POSITION_ESTIMATE")
    A = np.eye(6)
    A[3:, 3:] = _euler_rate_matrix(*rpy)
    return CameraPose(int(msg.usec), p_CinR, R_CtoR, cov_F_to_pose(A @ cov @ A.T, R_CtoR))


def vision_fix(pose: CameraPose, key: KeyFeatures, t_ns: int, camera: str) -> VisionFix:
    """The ``VisionFix`` of a frame's two parts; ``t_ns`` is its exposure time on the receiver's
    timeline (the matching ``CAMERA_TRIGGER``'s), ``arrival_t_ns = t_ns + latency``."""
    if pose.time_usec != key.time_usec:
        raise VisionMessageError(f"pose at {pose.time_usec} us and key features at "
                                 f"{key.time_usec} us are not the same frame")
    return VisionFix(
        t_ns=int(t_ns), arrival_t_ns=int(t_ns) + key.latency_us * 1000, camera=camera,
        frame_id=key.frame_id, p_CinR_m=pose.p_CinR_m, q_CtoR_wxyz=quat_wxyz_from_R(pose.R_CtoR),
        cov_pose=pose.cov_pose, uv_key_px=key.uv_key_px, cov_key=key.cov_key,
        corners_px=np.zeros((0, 4, 2)), match_cost=key.match_cost)
