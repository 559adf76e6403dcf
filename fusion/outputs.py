"""What :class:`fusion.filter.NavigationFilter` yields: estimates, aid statuses and events.

One frozen dataclass per output kind (these are fusion outputs, not sensor records, so they do
not live in ``datasets.records``). Each has ``payload()`` (a JSON-ready dict) and a JSON Schema
(:func:`json_schema`) for the result MCAP written by ``runwaynav replay``.

Covariances of a pose are in the tangent space of GTSAM's ``Pose3`` at the estimate:
``[rotation (rad), translation (m)]``, both in the body frame B, right perturbation.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from datasets.frames import F64


class Sensor(str, enum.Enum):
    """Aiding sources, as named in aid statuses and the replay summary."""

    GNSS = "gnss"
    GNSS_VELOCITY = "gnss_velocity"
    BARO = "baro"
    LOCALIZER = "ils_localizer"
    GLIDESLOPE = "ils_glideslope"
    VISION = "vision"
    EXPOSURE = "camera_exposure"
    IMU = "imu"
    OTHER = "other"


class Reason(str, enum.Enum):
    """Why a measurement was not fused (PX4 EKF2-style named conditions)."""

    TOO_OLD = "too_old"  #: older than the smoother window; never given to GTSAM
    AHEAD_OF_IMU = "ahead_of_imu"  #: further ahead of the IMU clock than ``max_ahead_s``
    PENDING_FULL = "pending_buffer_full"  #: waiting buffer full
    BEFORE_INIT = "before_initialisation"  #: captured before the filter's first state
    GATE = "innovation_gate"  #: normalised innovation beyond the gate
    DUPLICATE = "duplicate"  #: same sensor and capture time (or camera frame) already seen
    BAD_VALUE = "bad_value"  #: NaN, absurd, singular covariance, saturated, wrong shape
    FLAG_DOWN = "flag_down"  #: the receiver flags the value invalid (ILS beam, no GNSS fix)
    DISABLED = "disabled"  #: sensor switched off in the options
    UNKNOWN_CAMERA = "unknown_camera"  #: no camera model of that name
    NO_GEOMETRY = "no_geometry"  #: e.g. ILS deviation on a runway without ILS, no lever arm
    SMOOTHER_ERROR = "smoother_error"  #: GTSAM raised while fusing it (smoother re-initialised)
    UNSUPPORTED = "unsupported_record"  #: not a measurement the filter knows
    TIME_BACKWARDS = "imu_time_backwards"
    IMU_DUPLICATE = "imu_duplicate"
    IMU_ABSURD = "imu_absurd_value"
    IMU_FAULT = "imu_fault"  #: the IMU sensor is declared faulty: the sample was bridged (fusion.imu_monitor)
    STUCK = "stuck_value"  #: the value repeats bit-identically (a frozen output, e.g. an ILS beam)
    INCONSISTENT = "inconsistent"  #: the sensor's windowed innovation test failed (not white)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


class _Output:
    def payload(self) -> dict[str, Any]:
        return {f.name: _jsonable(getattr(self, f.name)) for f in fields(self)}  # type: ignore[arg-type]


@dataclass(frozen=True, eq=False)
class StateEstimate(_Output):
    """Current state at IMU rate: the newest smoothed node propagated with the IMU since.

    Attributes:
        t_ns: time of the state (the IMU sample time).
        p_BinN_m, v_BinN_mps, q_BtoN_wxyz: position, velocity, attitude ``R_BtoN``.
        b_acc_mps2, b_gyro_radps, b_baro_m: bias estimates (of the node).
        node_t_ns: time of the smoothed node it was propagated from.
        cov_pose: 6x6 marginal covariance of that node's pose (tangent, see module doc).
        cov_vel: 3x3 marginal covariance of that node's velocity, (m/s)^2.
    """

    t_ns: int
    p_BinN_m: F64
    v_BinN_mps: F64
    q_BtoN_wxyz: F64
    b_acc_mps2: F64
    b_gyro_radps: F64
    b_baro_m: float
    node_t_ns: int
    cov_pose: F64
    cov_vel: F64


@dataclass(frozen=True, eq=False)
class SmoothedState(_Output):
    """A node's final smoothed estimate, published as it leaves the window (or at the end).

    ``cov_pose``/``cov_vel`` are its marginal covariances (NaN when not computed:
    see ``FusionOptions.smoothed_covariance_period_s``).
    """

    t_ns: int
    p_BinN_m: F64
    v_BinN_mps: F64
    q_BtoN_wxyz: F64
    b_acc_mps2: F64
    b_gyro_radps: F64
    b_baro_m: float
    grid: bool
    cov_pose: F64
    cov_vel: F64


@dataclass(frozen=True, eq=False)
class AidStatus(_Output):
    """One fusion attempt (PX4 EKF2 ``estimator_aid_source`` style).

    Attributes:
        sensor: :class:`Sensor` value.
        t_ns: capture time of the measurement.
        arrival_t_ns: when it reached the filter (the record's, else the IMU clock at push).
        innovation: ``z - h(x_hat)`` at the prediction (empty when not computed).
        innovation_cov: ``H P H^T + R`` (k x k).
        test_ratio: NIS divided by the gate's chi-square quantile (> 1: beyond the gate);
            NaN when no innovation was computed.
        fused: the factor went into the graph.
        reason: :class:`Reason` value, ``""`` when fused.
        detail: words for a log.
    """

    sensor: str
    t_ns: int
    arrival_t_ns: int
    innovation: F64
    innovation_cov: F64
    test_ratio: float
    fused: bool
    reason: str
    detail: str = ""


@dataclass(frozen=True, eq=False)
class FilterEvent(_Output):
    """A state change of the filter, with its reason (initialised, smoother reset, IMU gap)."""

    t_ns: int
    kind: str
    message: str


Output = StateEstimate | SmoothedState | AidStatus | FilterEvent


_NUM_ARRAY = {"type": "array", "items": {"type": ["number", "null"]}}


def json_schema(cls: type) -> dict[str, Any]:
    """JSON Schema of ``cls().payload()`` (arrays flat lists or lists of lists of numbers)."""
    props: dict[str, Any] = {}
    for f in fields(cls):
        hint = str(f.type)
        if "F64" in hint:
            props[f.name] = {"type": "array", "items": {"anyOf": [
                {"type": ["number", "null"]}, _NUM_ARRAY]}}
        elif hint == "int":
            props[f.name] = {"type": "integer"}
        elif hint == "float":
            props[f.name] = {"type": ["number", "null"]}
        elif hint == "bool":
            props[f.name] = {"type": "boolean"}
        else:
            props[f.name] = {"type": "string"}
    return {"type": "object", "title": f"runwaynav.{cls.__name__}", "properties": props,
            "required": [f.name for f in fields(cls)]}


# --------------------------------------------------------------------------------------------
# Integrity monitoring (fusion.integrity): appended, the classes above are unchanged
# --------------------------------------------------------------------------------------------
def _json_deep(value: Any) -> Any:
    """JSON-ready copy of nested dicts / sequences / arrays; NaN and inf become ``None``."""
    if isinstance(value, dict):
        return {str(k): _json_deep(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_deep(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_deep(value.tolist())
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if np.isfinite(v) else None
    return value


class _DeepOutput:
    def payload(self) -> dict[str, Any]:
        return {f.name: _json_deep(getattr(self, f.name)) for f in fields(self)}  # type: ignore[arg-type]


@dataclass(frozen=True, eq=False)
class IntegrityStatus(_DeepOutput):
    """Integrity of the published solution at one decision epoch (``fusion.integrity``).

    Axes of the runway frame R: ``lateral`` (X_R), ``longitudinal`` (Z_R), ``vertical``
    (height, -Y_R); separations are ``x_published - x_sub`` per monitored sensor, whose
    sub-solution excludes that sensor (see ``docs/integrity.md``).

    Attributes:
        t_ns: IMU time of the epoch (the published ``StateEstimate`` of the same ``t_ns``).
        hpl_m, vpl_m: horizontal / vertical protection levels, m (NaN: not computable).
        hal_m, val_m: alert limits of the operation, m.
        available: the protection levels are computable and within the alert limits.
        alert: the monitor raises an alert (after it was first available: a protection level
            above its limit or not computable, or a fault detected and not excluded).
        excluded: sensors excluded so far (in order of exclusion).
        solution: name of the published solution (``"all"``, ``"-gnss"``, ...).
        test_statistic: per monitored sensor, ``max_axis |dx| / sigma_ss`` (sigma).
        test_threshold: per monitored sensor, the detection threshold ``K_fa`` (sigma).
        separation_m: per monitored sensor, ``dx`` [lateral, longitudinal, vertical], m.
        threshold_m: per monitored sensor, ``T = K_fa sigma_ss`` per axis, m.
        innovation_ratio: per sensor of the published solution, windowed NIS divided by its
            chi-square bound (> 1: inconsistent).
        sigma_m: 1-sigma of the published solution per axis [lateral, longitudinal, vertical], m.
    """

    t_ns: int
    hpl_m: float
    vpl_m: float
    hal_m: float
    val_m: float
    available: bool
    alert: bool
    excluded: tuple[str, ...]
    solution: str
    test_statistic: dict[str, float]
    test_threshold: dict[str, float]
    separation_m: dict[str, list[float]]
    threshold_m: dict[str, list[float]]
    innovation_ratio: dict[str, float]
    sigma_m: list[float]


@dataclass(frozen=True, eq=False)
class IntegrityEvent(_DeepOutput):
    """A decision of the integrity monitor, with the numbers behind it.

    Attributes:
        t_ns: IMU time of the decision.
        kind: ``available``, ``fault_detected``, ``sensor_excluded``, ``exclusion_failed``,
            ``fault_cleared``, ``alert``, ``alert_cleared``, ``innovation_inconsistent``,
            ``innovation_consistent``, ``sub_solution_reset``, ``sub_solution_initialised``,
            ``alert_latched`` (an alert held for the rest of the run after an exclusion).
        sensor: the sensor concerned (``""`` when none).
        reason: words for a log.
        values: the numbers behind the decision (test statistics, thresholds, PLs, ...).
    """

    t_ns: int
    kind: str
    sensor: str
    reason: str
    values: dict[str, Any]


def integrity_json_schema(cls: type) -> dict[str, Any]:
    """JSON Schema of :class:`IntegrityStatus` / :class:`IntegrityEvent` payloads (the generic
    :func:`json_schema` does not know dict and tuple fields)."""
    number = {"type": ["number", "null"]}
    vec = {"type": "array", "items": number}
    types: dict[str, dict[str, Any]] = {
        "int": {"type": "integer"}, "float": number, "bool": {"type": "boolean"},
        "str": {"type": "string"},
        "tuple[str, ...]": {"type": "array", "items": {"type": "string"}},
        "dict[str, float]": {"type": "object", "additionalProperties": number},
        "dict[str, list[float]]": {"type": "object", "additionalProperties": vec},
        "list[float]": vec,
        "dict[str, Any]": {"type": "object"},
    }
    props = {f.name: types[str(f.type)] for f in fields(cls)}
    return {"type": "object", "title": f"runwaynav.{cls.__name__}", "properties": props,
            "required": [f.name for f in fields(cls)]}
