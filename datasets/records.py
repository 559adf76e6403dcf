"""Measurement and truth records: frozen dataclasses, one per kind, every one with ``t_ns``.

``t_ns`` is always the *capture* time (integer nanoseconds on the simulation or log clock): the
instant the quantity was true. Records that reach the consumer later also carry ``arrival_t_ns``,
when they become available (``arrival_t_ns >= t_ns``). Arrays are float64, read-only, and have the
documented shapes; construction validates shapes and rejects NaN/Inf where a value is required.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

from datasets.frames import F64


class GnssFixType(enum.IntEnum):
    """Fix type, numbered as MAVLink ``GPS_FIX_TYPE``."""

    NO_FIX = 1
    FIX_2D = 2
    FIX_3D = 3
    DGPS = 4  # includes SBAS-augmented fixes
    RTK_FLOAT = 5
    RTK_FIXED = 6


def _array(value: Any, shape: tuple[int, ...], name: str, finite: bool = True) -> F64:
    arr = np.array(value, dtype=np.float64)  # copy: never alias the caller's array
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if finite and not np.isfinite(arr).all():  # the method: half the cost of np.all(...)
        raise ValueError(f"{name} must be finite")
    arr.flags.writeable = False
    return arr


class Record:
    """Base of all records: validation of ``t_ns``/arrays and value equality with arrays."""

    #: field name -> (shape, must be finite). Filled by subclasses.
    ARRAYS: ClassVar[dict[str, tuple[tuple[int, ...], bool]]] = {}
    t_ns: int

    def __post_init__(self) -> None:
        for name, (shape, finite) in self.ARRAYS.items():
            value = getattr(self, name)
            if name in _DYNAMIC and value is not None:
                shape = (np.asarray(value).shape[0],) + shape[1:]
            object.__setattr__(self, name, _array(value, shape, f"{type(self).__name__}.{name}", finite))
        _check_time(self, "t_ns")
        if hasattr(self, "arrival_t_ns"):
            _check_time(self, "arrival_t_ns")
            if self.arrival_t_ns < self.t_ns:  # type: ignore[attr-defined]
                raise ValueError(f"{type(self).__name__}: arrival_t_ns before t_ns")

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in fields(self):  # type: ignore[arg-type]
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if not np.array_equal(a, b, equal_nan=True):
                    return False
            elif isinstance(a, float) and isinstance(b, float) and a != a and b != b:
                continue  # NaN equals NaN, as inside arrays
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


_DYNAMIC = {"corners_px", "corners_raw_px"}


def _check_time(rec: Any, name: str) -> None:
    value = getattr(rec, name)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{type(rec).__name__}.{name} must be an integer (nanoseconds), got {value!r}")
    object.__setattr__(rec, name, int(value))


@dataclass(frozen=True, eq=False)
class ImuSample(Record):
    """One IMU sample over the interval ``[t_ns, t_ns + dt)`` that ends at the next sample.

    Attributes:
        t_ns: sample time (the start of the interval it represents).
        f_BinB_mps2: specific force in body FRD, m/s^2 (accelerometer output; ~(0, 0, -g) level).
        omega_BinB_radps: angular rate of B relative to N in body FRD, rad/s.
    """

    ARRAYS = {"f_BinB_mps2": ((3,), True), "omega_BinB_radps": ((3,), True)}
    t_ns: int
    f_BinB_mps2: F64
    omega_BinB_radps: F64


@dataclass(frozen=True, eq=False)
class GnssFix(Record):
    """A GNSS fix of the antenna position.

    Attributes:
        t_ns: measurement (epoch) time; the receiver reports it ``arrival_t_ns - t_ns`` later.
        lat_deg, lon_deg: WGS84 geodetic latitude/longitude, degrees.
        height_m: height of the antenna above the WGS84 ellipsoid, m.
        v_inN_mps: velocity north/east/down, m/s.
        h_acc_m, v_acc_m: 1-sigma horizontal (per axis) / vertical position accuracy reported,
            m; NaN when the receiver did not report it.
        vel_acc_mps: 1-sigma velocity accuracy reported, m/s (per axis); NaN when not reported.
        fix_type: :class:`GnssFixType`.
        satellites: satellites used.
        sbas: whether SBAS corrections were applied.
    """

    ARRAYS = {"v_inN_mps": ((3,), True)}
    t_ns: int
    arrival_t_ns: int
    lat_deg: float
    lon_deg: float
    height_m: float
    v_inN_mps: F64
    h_acc_m: float
    v_acc_m: float
    vel_acc_mps: float
    fix_type: GnssFixType = GnssFixType.FIX_3D
    satellites: int = 0
    sbas: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "fix_type", GnssFixType(self.fix_type))
        for name in ("lat_deg", "lon_deg", "height_m", "h_acc_m", "v_acc_m", "vel_acc_mps"):
            object.__setattr__(self, name, float(getattr(self, name)))
        for name in ("lat_deg", "lon_deg", "height_m"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"GnssFix.{name} must be finite")
        for name in ("h_acc_m", "v_acc_m", "vel_acc_mps"):  # NaN: the receiver did not say
            value = getattr(self, name)
            if not (np.isnan(value) or (np.isfinite(value) and value > 0)):
                raise ValueError(f"GnssFix.{name} must be positive, or NaN when not reported")
        if not (-90.0 <= self.lat_deg <= 90.0 and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError("GnssFix latitude/longitude out of range")


@dataclass(frozen=True, eq=False)
class BaroSample(Record):
    """Static pressure and air temperature.

    Attributes:
        t_ns: sample time.
        pressure_pa: static pressure, Pa.
        temperature_k: air temperature, K.
    """

    t_ns: int
    pressure_pa: float
    temperature_k: float

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (np.isfinite(self.pressure_pa) and self.pressure_pa > 0):
            raise ValueError("BaroSample.pressure_pa must be finite and positive")
        if not (np.isfinite(self.temperature_k) and self.temperature_k > 0):
            raise ValueError("BaroSample.temperature_k must be finite and positive")


@dataclass(frozen=True, eq=False)
class IlsDeviation(Record):
    """ILS receiver output: difference in depth of modulation (DDM) of both beams.

    Sign convention (ours): ``loc_ddm > 0`` when the aircraft is right of the course line
    (fly left), ``gs_ddm > 0`` when above the glide path (fly down). A beam whose flag is down
    (``*_valid`` False) carries a meaningless value.
    """

    t_ns: int
    loc_ddm: float
    gs_ddm: float
    loc_valid: bool = True
    gs_valid: bool = True


@dataclass(frozen=True, eq=False)
class CameraExposure(Record):
    """Announcement of an exposure, sent when the exposure happens, before any result.

    Attributes:
        t_ns: centre of the exposure.
        arrival_t_ns: when the announcement reaches the filter.
        camera: camera name.
        frame_id: frame sequence number of that camera.
        exposure_s: exposure duration, s.
    """

    t_ns: int
    arrival_t_ns: int
    camera: str
    frame_id: int
    exposure_s: float


@dataclass(frozen=True, eq=False)
class CameraFrame(Record):
    """An encoded camera image.

    Attributes:
        t_ns: centre of the exposure.
        camera, frame_id, exposure_s: as in :class:`CameraExposure`.
        encoding: ``"png"`` or ``"jpeg"``.
        data: the encoded image bytes.
    """

    t_ns: int
    camera: str
    frame_id: int
    exposure_s: float
    encoding: str
    data: bytes = field(repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.encoding not in ("png", "jpeg"):
            raise ValueError(f"CameraFrame.encoding must be 'png' or 'jpeg', got {self.encoding!r}")
        object.__setattr__(self, "data", bytes(self.data))


@dataclass(frozen=True, eq=False)
class VisionFix(Record):
    """Result of the vision front-end for one frame, in the runway frame R.

    Attributes:
        t_ns: exposure centre of the frame (capture time).
        arrival_t_ns: when processing finished and the result reached the filter.
        camera, frame_id: which frame.
        p_CinR_m: camera position in R, m.
        q_CtoR_wxyz: camera attitude ``R_CtoR`` as a unit quaternion.
        cov_pose: 6x6 covariance in the GTSAM ``Pose3`` tangent space of ``(R_CtoR, p_CinR)``:
            ``[rotation (rad), translation (m)]``, both in C (right perturbation).
        uv_key_px: 3x2 key image features in *undistorted* pixels: left corner (-W/2, 0, 0),
            right corner (+W/2, 0, 0), vanishing point of the side lines (direction (0, 0, 1)).
        cov_key: 6x6 covariance of ``uv_key_px.ravel()``, px^2.
        corners_px: Nx4x2 undistorted pixel corners of the marker's N bars, per bar in the order
            near-left, near-right, far-right, far-left; NaN where a corner was not found.
        match_cost: representation-matching cost (0 for a perfect match).
    """

    ARRAYS = {
        "p_CinR_m": ((3,), True),
        "q_CtoR_wxyz": ((4,), True),
        "cov_pose": ((6, 6), True),
        "uv_key_px": ((3, 2), True),
        "cov_key": ((6, 6), True),
        "corners_px": ((0, 4, 2), False),
    }
    t_ns: int
    arrival_t_ns: int
    camera: str
    frame_id: int
    p_CinR_m: F64
    q_CtoR_wxyz: F64
    cov_pose: F64
    uv_key_px: F64
    cov_key: F64
    corners_px: F64
    match_cost: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        q = self.q_CtoR_wxyz
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > 1e-6:
            raise ValueError(f"VisionFix.q_CtoR_wxyz must be a unit quaternion (norm {n})")


@dataclass(frozen=True, eq=False)
class Truth(Record):
    """Ground truth of the simulator at one instant.

    Attributes:
        t_ns: time.
        p_BinN_m: body (IMU) origin in N, m.
        v_BinN_mps: body velocity in N, m/s.
        q_BtoN_wxyz: attitude ``R_BtoN``.
        b_acc_mps2: accelerometer bias in B, m/s^2.
        b_gyro_radps: gyroscope bias in B, rad/s.
        b_baro_m: barometric altitude error (QNH offset + drift), m.
    """

    ARRAYS = {
        "p_BinN_m": ((3,), True),
        "v_BinN_mps": ((3,), True),
        "q_BtoN_wxyz": ((4,), True),
        "b_acc_mps2": ((3,), True),
        "b_gyro_radps": ((3,), True),
    }
    t_ns: int
    p_BinN_m: F64
    v_BinN_mps: F64
    q_BtoN_wxyz: F64
    b_acc_mps2: F64
    b_gyro_radps: F64
    b_baro_m: float = 0.0


@dataclass(frozen=True, eq=False)
class FrameTruth(Record):
    """Ground truth of one rendered camera frame (``datasets.render``).

    Attributes:
        t_ns: exposure centre of the frame (the :class:`CameraFrame` of the same ``t_ns``).
        camera, frame_id: which frame.
        p_CinR_m: camera position in R at ``t_ns``, m.
        q_CtoR_wxyz: camera attitude ``R_CtoR`` at ``t_ns`` (unit quaternion, scalar first).
        corners_px: Nx4x2 bar corners in *undistorted* pixels (the vision convention of
            ``docs/frames.md``), per bar near-left, near-right, far-right, far-left; NaN for a
            corner behind the camera.
        corners_raw_px: Nx4x2 the same corners in the delivered (distorted, rolling-shutter)
            image; NaN behind the camera or beyond the distortion fold.
        corners_visible: Nx4 bool, the raw corner is in front of the camera and inside the image
            ``[-0.5, w - 0.5] x [-0.5, h - 0.5]``.
        uv_key_px: 3x2 key features in undistorted pixels: left runway corner (-W/2, 0, 0), right
            corner (+W/2, 0, 0), vanishing point of direction (0, 0, 1); NaN behind the camera.
        distance_to_threshold_m: along-runway distance from the camera to the threshold line
            (``Z_R = -marker_setback_m``), m; positive before it.
        runway_in_view: some part of the paved runway is inside the image.
        uv_key_raw_px: 3x2 the key features in the delivered image (for overlays); NaN where
            not defined (behind the camera, beyond the fold).
    """

    ARRAYS = {
        "p_CinR_m": ((3,), True),
        "q_CtoR_wxyz": ((4,), True),
        "corners_px": ((0, 4, 2), False),
        "corners_raw_px": ((0, 4, 2), False),
        "uv_key_px": ((3, 2), False),
        "uv_key_raw_px": ((3, 2), False),
    }
    #: bool array fields: name -> shape (leading 0: N, as corners_px)
    BOOL_ARRAYS: ClassVar[dict[str, tuple[int, ...]]] = {"corners_visible": (0, 4)}
    t_ns: int
    camera: str
    frame_id: int
    p_CinR_m: F64
    q_CtoR_wxyz: F64
    corners_px: F64
    corners_raw_px: F64
    corners_visible: np.ndarray
    uv_key_px: F64
    distance_to_threshold_m: float
    runway_in_view: bool
    uv_key_raw_px: F64 = field(default_factory=lambda: np.full((3, 2), np.nan))

    def __post_init__(self) -> None:
        super().__post_init__()
        n = self.corners_px.shape[0]
        if self.corners_raw_px.shape[0] != n:
            raise ValueError(f"FrameTruth.corners_raw_px must have {n} bars like corners_px, "
                             f"got {self.corners_raw_px.shape[0]}")
        vis = np.array(self.corners_visible)
        if vis.dtype != np.bool_ or vis.shape != (n, 4):
            raise ValueError(f"FrameTruth.corners_visible must be a bool array of shape ({n}, 4), "
                             f"got {vis.dtype} {vis.shape}")
        vis.flags.writeable = False
        object.__setattr__(self, "corners_visible", vis)
        if not isinstance(self.camera, str) or not self.camera:
            raise ValueError(f"FrameTruth.camera must be a non-empty string, got {self.camera!r}")
        if isinstance(self.frame_id, (bool, np.bool_)) or not isinstance(
                self.frame_id, (int, np.integer)):
            raise TypeError(f"FrameTruth.frame_id must be an integer, got {self.frame_id!r}")
        object.__setattr__(self, "frame_id", int(self.frame_id))
        object.__setattr__(self, "distance_to_threshold_m", float(self.distance_to_threshold_m))
        if not np.isfinite(self.distance_to_threshold_m):
            raise ValueError("FrameTruth.distance_to_threshold_m must be finite")
        if not isinstance(self.runway_in_view, (bool, np.bool_)):
            raise TypeError(
                f"FrameTruth.runway_in_view must be a bool, got {self.runway_in_view!r}")
        object.__setattr__(self, "runway_in_view", bool(self.runway_in_view))
        qn = float(np.linalg.norm(self.q_CtoR_wxyz))
        if abs(qn - 1.0) > 1e-6:
            raise ValueError(f"FrameTruth.q_CtoR_wxyz must be a unit quaternion (norm {qn})")


@dataclass(frozen=True, eq=False)
class AutopilotEstimate(Record):
    """The autopilot's own navigation estimate read from a log: a reference, not a measurement.

    Any part the source message lacks is NaN.

    Attributes:
        t_ns: time of the estimate (the sender's clock).
        source: the message it came from (``XKF1``, ``EKF1``, ``POS``, ``AHR2``, ``ATT``,
            ``GLOBAL_POSITION_INT``, ``ATTITUDE``, ``AHRS2``...).
        lat_deg, lon_deg: WGS84 position, degrees.
        height_m: height as the autopilot reports it (AMSL for ArduPilot), m.
        p_BinO_m: position in NED relative to the autopilot's EKF origin O, m.
        v_inN_mps: velocity north/east/down, m/s.
        q_BtoN_wxyz: attitude ``R_BtoN`` (unit quaternion).
    """

    ARRAYS = {"p_BinO_m": ((3,), False), "v_inN_mps": ((3,), False), "q_BtoN_wxyz": ((4,), False)}
    t_ns: int
    source: str
    lat_deg: float
    lon_deg: float
    height_m: float
    p_BinO_m: F64
    v_inN_mps: F64
    q_BtoN_wxyz: F64

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("lat_deg", "lon_deg", "height_m"):
            value = float(getattr(self, name))
            if np.isinf(value):
                raise ValueError(f"AutopilotEstimate.{name} must be finite or NaN")
            object.__setattr__(self, name, value)
        q = self.q_BtoN_wxyz
        if np.isfinite(q).all() and abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
            raise ValueError("AutopilotEstimate.q_BtoN_wxyz must be a unit quaternion or NaN")


#: Every record type, for readers/writers that dispatch on type.
RECORD_TYPES: tuple[type[Record], ...] = (
    ImuSample, GnssFix, BaroSample, IlsDeviation, CameraExposure, CameraFrame, VisionFix, Truth,
    FrameTruth, AutopilotEstimate,
)
