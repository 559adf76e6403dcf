"""What :class:`fusion.filter.NavigationFilter` yields: estimates, aid statuses and events.

One frozen dataclass per output kind (these are fusion outputs, not sensor records, so they do
not live in ``datasets.records``). Each has ``payload()`` (a JSON-ready dict, :func:`jsonable`)
and a JSON Schema (:func:`json_schema`) for the result MCAP, which :class:`ResultMcapWriter`
writes for ``runwaynav replay``, ``live`` and ``analyze``.

Covariances of a pose are in the tangent space of GTSAM's ``Pose3`` at the estimate:
``[rotation (rad), translation (m)]``, both in the body frame B, right perturbation.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from itertools import chain
from pathlib import Path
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


def jsonable(value: Any) -> Any:
    """JSON-ready copy of ``value``: dicts (keys as ``str``), lists and tuples (as lists) and
    numpy arrays, nested; numpy scalars as Python numbers, enums as their value; NaN and
    infinities become ``None`` (JSON has neither). Anything else is returned as it is.

    The one JSON helper of the outputs' ``payload()``, the result MCAP and the summaries of
    ``runwaynav analyze``.
    """
    if isinstance(value, np.ndarray):
        out = value.tolist()
        kind = value.dtype.kind
        # the common case without a Python call per element: integers, or floats all finite
        if kind in "biu" or (kind == "f" and all(map(math.isfinite, (
                out if value.ndim == 1 else chain.from_iterable(out) if value.ndim == 2
                else value.ravel().tolist())))):
            return out
        return jsonable(out)
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


class _Output:
    def payload(self) -> dict[str, Any]:
        return {f.name: jsonable(getattr(self, f.name)) for f in fields(self)}  # type: ignore[arg-type]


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
@dataclass(frozen=True, eq=False)
class IntegrityStatus(_Output):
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
class IntegrityEvent(_Output):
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


# --------------------------------------------------------------------------------------------
# The result MCAP (runwaynav replay, live and analyze)
# --------------------------------------------------------------------------------------------
#: channel of each output kind in the result MCAP (an AidStatus: ``/fusion/aid/<sensor>``)
RESULT_TOPICS: dict[type, str] = {
    StateEstimate: "/fusion/state", SmoothedState: "/fusion/smoothed",
    AidStatus: "/fusion/aid", FilterEvent: "/fusion/events",
    IntegrityStatus: "/integrity/status", IntegrityEvent: "/integrity/events",
}
#: suffix of the ``foxglove.PoseInFrame`` view of a state channel
POSE_VIEW_SUFFIX = "/pose"


class ResultMcapWriter:
    """The result MCAP of ``runwaynav replay``, ``live`` and ``analyze``, written output by
    output (:meth:`write`), each on its JSON channel (:data:`RESULT_TOPICS`, schema
    ``runwaynav.<class>`` from :func:`json_schema`, :func:`integrity_json_schema` for the
    integrity outputs):

    * :class:`StateEstimate` on ``/fusion/state`` and :class:`SmoothedState` on
      ``/fusion/smoothed``, each with a ``foxglove.PoseInFrame`` view (frame ``ned``) on the
      topic + ``/pose``;
    * :class:`AidStatus` on ``/fusion/aid/<sensor>`` (log time: its arrival, publish time: its
      capture time);
    * :class:`FilterEvent` on ``/fusion/events``, :class:`IntegrityStatus` on
      ``/integrity/status``, :class:`IntegrityEvent` on ``/integrity/events``.

    Log times are the output's ``t_ns`` (negative ones written as 0). Anything else given to
    :meth:`write` is not written and is counted in ``skipped`` (type name -> count). Use as a
    context manager, or call :meth:`close`.
    """

    def __init__(self, path: str | Path, metadata: Mapping[str, str]) -> None:
        from datasets.logs import McapLogWriter

        self._schemas: dict[type, dict[str, Any]] = {
            cls: (integrity_json_schema(cls) if cls in (IntegrityStatus, IntegrityEvent)
                  else json_schema(cls)) for cls in RESULT_TOPICS}
        self.skipped: dict[str, int] = {}
        self._w = McapLogWriter(path, metadata=dict(metadata))

    def write(self, output: Any) -> None:
        """Write one output of the filter (or of the integrity monitor) on its channel."""
        cls = type(output)
        topic = RESULT_TOPICS.get(cls)
        if topic is None:
            self.skipped[cls.__name__] = self.skipped.get(cls.__name__, 0) + 1
            return
        t_ns = int(max(output.t_ns, 0))
        name = f"runwaynav.{cls.__name__}"
        if cls is AidStatus:
            self._w.write_json(f"{topic}/{output.sensor}", name, self._schemas[cls],
                               output.payload(), int(max(output.arrival_t_ns, 0)), t_ns)
            return
        self._w.write_json(topic, name, self._schemas[cls], output.payload(), t_ns)
        if cls is StateEstimate or cls is SmoothedState:
            self.write_pose(topic + POSE_VIEW_SUFFIX, t_ns, output.p_BinN_m, output.q_BtoN_wxyz)

    def write_pose(self, topic: str, t_ns: int, p_inN_m: Sequence[float],
                   q_toN_wxyz: Sequence[float] | None = None) -> None:
        """A ``foxglove.PoseInFrame`` (frame ``ned``) at ``t_ns``; without ``q_toN_wxyz`` the
        orientation is the identity (a track of positions only)."""
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

        msg = PoseInFrame(frame_id="ned")
        msg.timestamp.seconds, msg.timestamp.nanos = t_ns // 1_000_000_000, t_ns % 1_000_000_000
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p_inN_m)
        if q_toN_wxyz is None:
            msg.pose.orientation.w = 1.0
        else:
            qw, qx, qy, qz = (float(v) for v in q_toN_wxyz)
            msg.pose.orientation.w, msg.pose.orientation.x = qw, qx
            msg.pose.orientation.y, msg.pose.orientation.z = qy, qz
        self._w.write_foxglove(topic, msg, t_ns)

    def write_positions(self, topic: str, t_s: Iterable[float],
                        p_inN_m: Iterable[Sequence[float]]) -> None:
        """A track beside ours (e.g. the autopilot's): positions at times ``t_s`` (s), as
        :meth:`write_pose` views with the identity orientation."""
        for t_k, p_k in zip(t_s, p_inN_m):
            self.write_pose(topic, int(max(round(float(t_k) * 1e9), 0)), p_k)

    def write_json(self, topic: str, schema_name: str, schema: Mapping[str, Any],
                   payload: Mapping[str, Any], t_ns: int) -> None:
        """Any other JSON message (e.g. ``runwaynav live``'s session summary)."""
        self._w.write_json(topic, schema_name, schema, payload, max(int(t_ns), 0))

    def close(self) -> None:
        """Finish the file. Idempotent."""
        self._w.close()

    def __enter__(self) -> "ResultMcapWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_result_mcap(path: str | Path, outputs: Iterable[Any], metadata: Mapping[str, str],
                      positions: Mapping[str, tuple[Any, Any]] | None = None) -> None:
    """The result MCAP of a whole run (:class:`ResultMcapWriter`): ``outputs`` in order, then
    ``positions``: extra tracks to show beside ours in Foxglove, topic -> ``(t_s (n,),
    p_inN_m (n, 3))`` (:meth:`ResultMcapWriter.write_positions`)."""
    with ResultMcapWriter(path, metadata) as w:
        for o in outputs:
            w.write(o)
        for topic, (t_s, p_inN_m) in (positions or {}).items():
            w.write_positions(topic, t_s, p_inN_m)
