"""``NavigationFilter``: records in (one at a time, arrival order), estimates and aid statuses out.

    filt = NavigationFilter(FusionOptions(), runway, metadata, cameras={"wide": camera})
    for record in log:                     # arrival order, as a live system sees them
        for out in filt.push(record):      # StateEstimate | SmoothedState | AidStatus | FilterEvent
            ...
    tail = filt.finish()                   # the nodes still in the window, smoothed

**Pipeline.** IMU samples fill the raw buffer of :class:`fusion.timeline.Timeline`; every
measurement is checked against the timeline (:class:`~fusion.timeline.Verdict`), waits when it
is ahead of the IMU, is rejected when older than the window, and otherwise either gets a state
node at its capture time (appended or by splitting an IMU interval; vision by default) or is
written on its grid anchor node through the IMU increment (``fusion.predicted``; baro, ILS and
GNSS by default, vision with ``vision_attachment = predict``). Its factor (``fusion.factors``)
is gated on the innovation and queued; the smoother (:class:`fusion.graph.SmootherGraph`) is
updated each time the IMU clock crosses a multiple of ``update_period_s``.

**Correlated sensor errors.** The GNSS receiver's position error and the ILS beams' errors are
correlated over tens of seconds to minutes; fused as white noise they make the smoother
overconfident (NEES ~300 instead of 6) and let the ILS localizer's slow error bias the lateral
estimate. With the defaults they are states of every node (``G``: GNSS, m in N; ``L``, ``E``:
localizer, glide slope, DDM; ``fusion.graph``), the GNSS model is ``h_gnss(X) + g`` and the ILS
model ``h_ils(X) + b``; only the rest of the reported variance is white. The detector's slow
error is a state too (``vision_bias``, on by default: ``fusion.graph``, ``W(k, j)``, per whitened
component of the fix, on the fix's own node with split vision).

**Camera mount.** With ``camera_extrinsic_correction`` the vision pose factor carries a mount
correction state per camera (``fusion.graph.vision_pose_corrected_factor``);
:meth:`NavigationFilter.camera_corrections` reports the estimates.

**Innovation and gate** (per aid, as PX4 EKF2's ``estimator_aid_source``)::

    nu = z - h(x_hat)                         x_hat: the node's current estimate / prediction
    S  = R + sum_k J_k P_k J_k^T              J_k = dh/dx_k, P_k = marginal of key k
    NIS = nu^T S^-1 nu,   test_ratio = NIS / chi2_k^-1(1 - 2 Q(gate_sigma))

and the measurement is fused when ``test_ratio <= 1`` (5 sigma in 1-D: NIS <= 25). ``P_k`` is
the marginal covariance of the newest smoothed node, refreshed every ``covariance_period_s`` (an
approximation: it ignores cross-covariances between keys and the prediction since that node).

**Output predictor.** At each IMU sample the newest smoothed node ``(R, p, v, b)`` at ``t_n`` is
propagated with the IMU received since (GTSAM preintegration ``predict``), as the autopilots'
output predictors do; the result carries the node's marginal covariance.

**Initialisation** from either source, whichever is complete first:
*vision*: two fixes of one camera at most 1 s apart give the body pose
``T_BtoN = T_RtoN T_CtoR T_BtoC`` at the second and the velocity from the position difference;
*GNSS*: one fix gives position (``p_B = p_A - R p_AinB``) and velocity; roll and pitch come from
accelerometer levelling (``f_B ~ -R^T g``), yaw from the ground track (the crab angle is
unknown: ``init_yaw_sigma_deg``). The priors are loose; the first fixes are fused as factors at
the first node.

**Failures.** A GTSAM exception during an update is caught and reported (``FilterEvent``
``smoother_reset`` with the batch's context); the smoother restarts from the last good estimate
of the newest smoothed node with its marginal covariance as prior, and the measurement
factors of the failed batch are counted rejected (``smoother_error``).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np
from scipy import stats

from datasets.frames import R_from_euler, R_from_quat_wxyz
from datasets.runway import DDM_SATURATION
from datasets.records import (
    BaroSample, CameraExposure, GnssFix, GnssFixType, IlsDeviation, ImuSample, Record, VisionFix,
)
from datasets.sensors.imu import IMU_GRADES
from fusion.aid_consistency import CONSISTENCY_SENSORS, AidConsistency
from fusion.factors.baro import baro_altitude_above_origin_m, baro_factor, baro_model
from fusion.factors.gnss import (
    gnss_position_factor, gnss_position_model, gnss_velocity_factor, gnss_velocity_model,
)
from fusion.factors.ils import (
    IlsBeamMonitor, glideslope_factor, glideslope_model, localizer_factor, localizer_model,
)
from fusion.imu_monitor import AidRejectionMonitor, ImuMonitor, bridge_noise
from fusion.factors.vision import (
    BEHIND_CAMERA_RESIDUAL_PX, PointBehindCameraError, key_features_factor, key_features_model, mount_pose,
    vision_pose_factor, vision_pose_prior_factor, vision_pose_residual,
)
from fusion.graph import (
    B, C, CommitError, E, G, L, NodeCovariance, NodeValue, SmootherGraph, V, W, X, Z,
    gnss_biased_position_factor, imu_params, vision_pose_corrected_factor,
)
from fusion.noise import RobustKernel, check_covariance, noise_model
from fusion.options import Attachment, FusionOptions, SensorFusion, VisionCoupling
from fusion.predicted import (
    ImuOffset, NavModel, PoseModel, PredictedTerm, predicted_model, predicted_nav_model,
)
from fusion.outputs import (
    AidStatus, FilterEvent, Output, Reason, Sensor, SmoothedState, StateEstimate,
)
from fusion.timeline import (
    MAX_ANGULAR_RATE_RADPS, MAX_SPECIFIC_FORCE_MPS2, NS, ImuRejection, Node, PendingBuffer, Placement,
    Timeline, Verdict,
)

log = logging.getLogger("runwaynav.fusion")

_EMPTY = np.zeros(0)
_EMPTY2 = np.zeros((0, 0))
_NAN6 = np.full((6, 6), np.nan)
_NAN3 = np.full((3, 3), np.nan)
_ZERO6 = np.zeros(6)
_IMU_REASON = {ImuRejection.TIME_BACKWARDS: Reason.TIME_BACKWARDS,
               ImuRejection.DUPLICATE: Reason.IMU_DUPLICATE, ImuRejection.ABSURD: Reason.IMU_ABSURD}
#: records that are not measurements (images need the vision front-end first)
_IGNORED = frozenset({"Truth", "FrameTruth", "CameraFrame"})
_ILS_BEAMS = frozenset({Sensor.LOCALIZER, Sensor.GLIDESLOPE})
#: accuracies assumed when a GNSS receiver does not report them (NaN): horizontal, vertical
#: position (m) and velocity (m/s), 1 sigma
GNSS_DEFAULT_ACCURACY = (3.0, 5.0, 0.3)
#: largest plausible distance from the runway origin, m (beyond: an absurd fix)
MAX_RANGE_M = 1e6
#: latency samples kept per list (``update_ms``, ``output_ms``): ~8 minutes of IMU outputs
LATENCY_HISTORY = 100_000
#: plausible GNSS heights above the ellipsoid, m (the Dead Sea shore to far above any approach)
GNSS_HEIGHT_RANGE_M = (-1_000.0, 50_000.0)
#: an IMU silent for longer than this is not bridged by holding its last sample: the filter
#: re-initialises from the next fixes, ns
IMU_REINIT_GAP_NS = 1_000_000_000
#: IMU samples rejected as backwards in a row, in order among themselves, over this span: the
#: IMU clock restarted (reboot, wrap); the filter follows it and re-initialises, ns
IMU_CLOCK_RESET_NS = 500_000_000
#: smallest reported GNSS 1-sigma accepted, m or m/s; below it the factor's weight overflows
MIN_GNSS_SIGMA = 1e-3
#: smallest eigenvalue of a vision covariance accepted (rad^2, m^2 or px^2); below it GTSAM's
#: linear system becomes indeterminate
MIN_VISION_VARIANCE = 1e-12


class MeasurementError(ValueError):
    """A measurement cannot be used; ``reason`` is a :class:`Reason`."""

    def __init__(self, reason: Reason, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


@dataclass
class _Model:
    """Linearised measurement at the node estimate: innovation ``z - h``, Jacobians per key
    kind (``"x"`` pose tangent, ``"v"`` velocity, ``"z"`` baro bias), covariance R, factor."""

    innovation: np.ndarray
    jac: dict[str, np.ndarray]
    R: np.ndarray
    factor: gtsam.NonlinearFactor | PredictedTerm  # a PredictedTerm is stacked per anchor
    P_extra: dict[str, np.ndarray] = field(default_factory=dict)  # covariances of other keys


@dataclass
class _Meas:
    sensor: Sensor
    t_ns: int
    arrival_t_ns: int
    key: tuple
    build: Callable[[Node, NodeValue], _Model] | None  # None: only a node (exposure)
    options: SensorFusion | None = None
    init: Any = None  # what initialisation can use (GNSS position/velocity, vision fix)
    #: (pose model, z, R, noise, additive state "z" baro / "l" localizer / "e" glide slope or
    #: None): attach through the IMU (fusion.predicted)
    predict: tuple[PoseModel, np.ndarray, np.ndarray, gtsam.noiseModel.Base, str | None] | None = None
    #: (model maker ``anchor value -> NavModel``, z, R, noise, additive state "g" GNSS bias or
    #: None): a vector measurement attached through the IMU (fusion.predicted.NavModel)
    predict_nav: tuple[Callable[[NodeValue], NavModel], np.ndarray, np.ndarray,
                       gtsam.noiseModel.Base, str | None] | None = None
    camera_j: int = 0  #: camera number (vision-error state W(k, j))


def _floats(text: str | None, n: int) -> np.ndarray | None:
    if text is None:
        return None
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        return None
    return v if v.shape == (n,) and np.all(np.isfinite(v)) else None


def _meta_float(meta: Mapping[str, str], key: str) -> float | None:
    try:
        v = float(meta[key])
    except (KeyError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _quat(rot: gtsam.Rot3) -> np.ndarray:
    q = rot.toQuaternion()
    out = np.array([q.w(), q.x(), q.y(), q.z()])
    return -out if out[0] < 0 else out


_NOISE_CACHE: dict[tuple, gtsam.noiseModel.Base] = {}


def _noise(cov: np.ndarray, opt: SensorFusion) -> gtsam.noiseModel.Base:
    """Noise model of sigmas / covariance ``cov`` with the sensor's kernel; the (immutable)
    models of scalar and diagonal sensors repeat their sigmas, so they are shared."""
    a = np.asarray(cov, dtype=float)
    key = (a.shape, a.tobytes(), opt.robust.value, opt.robust_threshold)
    m = _NOISE_CACHE.get(key)
    if m is None:
        m = noise_model(a, RobustKernel(opt.robust.value), opt.robust_threshold)
        if a.ndim == 1 and len(_NOISE_CACHE) < 4096:
            _NOISE_CACHE[key] = m
    return m


class NavigationFilter:
    """Factor-graph navigation filter fed one record at a time.

    Args:
        options: :class:`FusionOptions`.
        runway: the runway (``Runway``): frame N/R, ILS geometry, marker key points.
        metadata: the log's metadata (``runwaynav simulate`` writes ``gravity_mps2``,
            ``imu_grade``, ``gnss_p_AinB_m``, ``ils_p_IinB_m``, ``baro_qnh_reference_hpa``,
            ``baro_temperature_offset_k``, ``runway_elevation_amsl_m``). Missing entries: normal
            gravity at the origin, zero lever arms, no baro conversion (baro rejected with
            ``no_geometry``), each reported as a ``FilterEvent`` on the first push.
        cameras: camera models by name (``datasets.camera.Camera``: intrinsics, extrinsics).
    """

    def __init__(self, options: FusionOptions, runway: Any, metadata: Mapping[str, str] | None = None,
                 cameras: Mapping[str, Any] | None = None, *,
                 latency_history: int = LATENCY_HISTORY) -> None:
        from datasets.geodesy import normal_gravity_mps2

        if isinstance(latency_history, bool) or not isinstance(latency_history, int) or \
                latency_history < 1:
            raise ValueError(f"latency_history must be an integer >= 1, got {latency_history!r}")

        self.options = options
        self.runway = runway
        self.frame = runway.frame
        self.R_NtoR = np.asarray(self.frame.R_NtoR, dtype=float)
        meta = dict(metadata or {})
        self._events: list[FilterEvent] = []
        g = _meta_float(meta, "gravity_mps2")
        if g is None or not 9.7 < g < 9.9:
            g = normal_gravity_mps2(self.frame.lat_deg, self.frame.height_m)
            self._note("metadata", f"no usable gravity_mps2; normal gravity {g:.5f} m/s^2 used")
        self.gravity_mps2 = float(g)
        self._g_inN = np.array([0.0, 0.0, self.gravity_mps2])
        grade = meta.get("imu_grade")
        if options.imu.grade is None and grade not in IMU_GRADES:
            self._note("metadata", f"IMU grade {grade!r} unknown; 'tactical' noise assumed")
        self.imu_noise = options.imu.resolved(grade)
        self.p_AinB_m = _floats(meta.get("gnss_p_AinB_m"), 3)
        if self.p_AinB_m is None:
            self.p_AinB_m = np.zeros(3)
            self._note("metadata", "no gnss_p_AinB_m: GNSS antenna assumed at the IMU")
        self.p_IinB_m = _floats(meta.get("ils_p_IinB_m"), 3)
        if self.p_IinB_m is None:
            self.p_IinB_m = np.zeros(3)
            self._note("metadata", "no ils_p_IinB_m: ILS antenna assumed at the IMU")
        self.qnh_hpa = _meta_float(meta, "baro_qnh_reference_hpa")
        self.baro_dT_k = _meta_float(meta, "baro_temperature_offset_k") or 0.0
        self.elevation_amsl_m = _meta_float(meta, "runway_elevation_amsl_m")
        if self.elevation_amsl_m is None:
            self.elevation_amsl_m = float(getattr(runway, "elevation_m", float("nan")))
        if self.qnh_hpa is None:
            self._note("metadata", "no baro_qnh_reference_hpa: barometer not fused")
        self.cameras = dict(cameras or {})
        self._mounts = {n: (np.asarray(c.extrinsics.R_BtoC, float), np.asarray(c.extrinsics.p_CinB_m, float))
                        for n, c in self.cameras.items()}
        self.key_points_inR = np.asarray(runway.marker.key_points_inR_m(), dtype=float)
        self._camera_index = {n: j for j, n in enumerate(sorted(self.cameras))}
        if options.camera_extrinsic_correction and options.vision_coupling is not VisionCoupling.POSE:
            self._note("options", "camera_extrinsic_correction applies to the pose coupling only: "
                                  "not estimated with key features")
        self.counts: dict[str, dict[str, Any]] = {}
        #: wall-clock milliseconds of the latest smoother updates and current-state outputs
        #: (bounded: a replay of any length keeps the last ``latency_history`` of each, default
        #: :data:`LATENCY_HISTORY`, 32 B a sample; a live session that keeps its own statistics
        #: passes a small one)
        self.update_ms: deque[float] = deque(maxlen=latency_history)
        self.output_ms: deque[float] = deque(maxlen=latency_history)
        #: the updates' CPU time of this thread (what a loaded machine does not inflate; not
        #: kept for the outputs: the clock read costs ~2 us, a sixth of an output)
        self.update_cpu_ms: deque[float] = deque(maxlen=latency_history)
        #: CPU time of the marginalisation step after each update (nodes leaving the window,
        #: their smoothed covariances), ms
        self.marginalise_cpu_ms: deque[float] = deque(maxlen=latency_history)
        self._gate_cache: dict[tuple[float, int], float] = {}
        # IMU-fault monitoring and the ILS beam checks (fusion.imu_monitor, fusion.factors.ils):
        # they outlive re-initialisations
        self._imu_mon = ImuMonitor(options.imu_monitor, noiseless=meta.get("noise") == "false")
        self._aid_mon = AidRejectionMonitor(options.imu_monitor)
        self._nominal_imu_noise = self.imu_noise
        self._ils_mon = IlsBeamMonitor(options.ils_stuck_samples, options.ils_stuck_min_s,
                                       options.ils_consistency_window, options.ils_consistency_tail,
                                       options.ils_readmit_tail)
        # the barometer's windowed consistency and signed mean-shift test and the GNSS
        # receiver's consistency test, with their rules (fusion.aid_consistency; the EKF's too);
        # the GNSS test needs vision or ILS fused within lag_s
        self._consistency = AidConsistency(options, options.lag_s)
        self._reset_state()

    # ------------------------------------------------------------------------------------------
    def _reset_state(self) -> None:
        o = self.options
        self.timeline = Timeline(o.lag_ns, o.node_spacing_ns, int(o.max_ahead_s * NS),
                                 int(o.max_imu_gap_s * NS))
        self.graph: SmootherGraph | None = None
        self.pending: PendingBuffer[_Meas] = PendingBuffer(o.max_pending)
        self._candidates: list[tuple[_Meas, Any]] = []  # (measurement, init data) before init
        self._seen: dict[tuple, int] = {}
        self._next_commit_ns: int | None = None
        self._out: tuple[Node, NodeValue, gtsam.PreintegratedImuMeasurements, int] | None = None
        self._out_params = gtsam.PreintegrationParams.MakeSharedD(self.gravity_mps2)

    def _note(self, kind: str, message: str, t_ns: int = 0) -> None:
        log.info("%s: %s", kind, message)
        self._events.append(FilterEvent(int(t_ns), kind, message))

    @property
    def initialised(self) -> bool:
        return self.graph is not None

    def camera_corrections(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Estimated mount corrections ``dT`` per camera (``camera_extrinsic_correction``):
        ``(R (3, 3), t_m (3,))`` with ``T_CtoB' = T_CtoB dT``; empty when not estimated."""
        if self.graph is None:
            return {}
        names = {j: n for n, j in self._camera_index.items()}
        out = {}
        for j in self.graph.corrections:
            dT = self.graph.correction(j)
            out[names[j]] = (dT.rotation().matrix(), np.asarray(dT.translation(), float))
        return out

    @property
    def clock_ns(self) -> int:
        t = self.timeline.imu.latest_t_ns
        return 0 if t is None else t

    # -- public API ----------------------------------------------------------------------------
    def push(self, record: Record) -> list[Output]:
        """Feed one record (arrival order); returns what it produced, never raises for bad data."""
        out: list[Output] = list(self._events)
        self._events.clear()
        if isinstance(record, ImuSample):
            self._on_imu(self._imu_checked(record, out), out)
        elif type(record).__name__ in _IGNORED:
            pass  # truth and images are not measurements of this filter
        elif not isinstance(record, Record):
            out.append(self._reject_raw(Sensor.OTHER, record, Reason.UNSUPPORTED,
                                        f"{type(record).__name__} is not a record"))
        else:
            try:
                measurements = self._measurements(record)
            except MeasurementError as exc:
                out.append(self._reject_raw(self._sensor_of(record), record, exc.reason, str(exc)))
                measurements = []
            except ValueError as exc:  # e.g. a covariance the noise model refuses
                out.append(self._reject_raw(self._sensor_of(record), record, Reason.BAD_VALUE, str(exc)))
                measurements = []
            for m in measurements:
                self._submit(m, out)
        self._watch_aids(out, record)
        out.extend(self._events)
        self._events.clear()
        return out

    def finish(self) -> list[Output]:
        """End of data: fuse what is pending and publish every node left in the window."""
        out: list[Output] = list(self._events)
        self._events.clear()
        for m in self.pending.drain():
            out.append(self._status(m, Reason.AHEAD_OF_IMU, detail="no IMU data after its time"))
        for m, _ in self._candidates:
            out.append(self._status(m, Reason.BEFORE_INIT, detail="the filter never initialised"))
        self._candidates.clear()
        if self.graph is not None:
            self._commit(out)
            g = self.graph
            for node in self.timeline.nodes:
                if not node.committed:
                    continue
                cov = g.pose_vel_covariance(node) if g.wants_covariance(node) else None
                out.append(self._smoothed(node, g.value(node), cov))
        out.extend(self._events)
        self._events.clear()
        return out

    # -- counting and statuses -------------------------------------------------------------
    def _count(self, sensor: Sensor, reason: Reason | None, delta: int = 1) -> None:
        c = self.counts.setdefault(sensor.value, {"fused": 0, "rejected": Counter()})
        if reason is None:
            c["fused"] += delta
        else:
            c["rejected"][reason.value] += delta

    def _status(self, m: _Meas, reason: Reason | None, innovation: np.ndarray = _EMPTY,
                S: np.ndarray = _EMPTY2, ratio: float = float("nan"), detail: str = "") -> AidStatus:
        self._count(m.sensor, reason)
        if reason is not None:
            log.info("%s at t=%d ns rejected: %s %s", m.sensor.value, m.t_ns, reason.value, detail)
        return AidStatus(m.sensor.value, m.t_ns, m.arrival_t_ns, innovation, S, ratio,
                         reason is None, "" if reason is None else reason.value, detail)

    def _sensor_of(self, record: Any) -> Sensor:
        return {GnssFix: Sensor.GNSS, BaroSample: Sensor.BARO, IlsDeviation: Sensor.LOCALIZER,
                VisionFix: Sensor.VISION, CameraExposure: Sensor.EXPOSURE}.get(type(record), Sensor.OTHER)

    def _reject_raw(self, sensor: Sensor, record: Any, reason: Reason, detail: str) -> AidStatus:
        t = int(getattr(record, "t_ns", 0)) if isinstance(getattr(record, "t_ns", 0), (int, np.integer)) else 0
        arrival = getattr(record, "arrival_t_ns", None)
        m = _Meas(sensor, t, int(arrival) if isinstance(arrival, (int, np.integer)) else max(t, self.clock_ns),
                  (), None)
        return self._status(m, reason, detail=detail)

    # -- IMU ---------------------------------------------------------------------------------
    #: (first, last, count) of the run of IMU samples rejected as backwards in a row
    _imu_back_run: tuple[int, int, int] | None = None

    def _on_imu(self, s: ImuSample, out: list[Output]) -> None:
        tl = self.timeline
        rej = tl.imu.append(s)
        if rej is ImuRejection.TIME_BACKWARDS:  # a clock that restarted: follow it, re-initialise
            run = self._imu_back_run
            run = (run[0], s.t_ns, run[2] + 1) if run and run[1] < s.t_ns else (s.t_ns, s.t_ns, 1)
            self._imu_back_run = run
            if run[1] - run[0] >= IMU_CLOCK_RESET_NS:
                self._note("reinitialised", f"the IMU clock went back from t={tl.imu.latest_t_ns} "
                                            f"to t={run[0]} ns and kept going: re-initialising", s.t_ns)
                self._imu_back_run = None
                self._reset_state()
                tl = self.timeline
                rej = tl.imu.append(s)
        if rej is not None:
            m = _Meas(Sensor.IMU, s.t_ns, s.t_ns, (), None)
            out.append(self._status(m, _IMU_REASON[rej], detail=f"latest IMU t={tl.imu.latest_t_ns}"))
            return
        self._imu_back_run = None
        t = s.t_ns
        if tl.imu.last_gap_ns > tl.imu.max_gap_ns:
            self._note("imu_gap", f"{tl.imu.last_gap_ns / 1e6:.1f} ms without IMU before t={t}; "
                                  "the previous sample was held", t)
            if self.initialised and tl.imu.last_gap_ns > IMU_REINIT_GAP_NS:  # no dead reckoning
                self._note("reinitialised", f"{tl.imu.last_gap_ns / 1e9:.1f} s without IMU: "
                                            "re-initialising from the next fixes", t)
                imu = tl.imu
                self._reset_state()
                imu.trim_before(t)
                self.timeline.imu = imu
                tl = self.timeline
        if not self.initialised:
            tl.imu.trim_before(t - self.options.lag_ns)
            self._try_initialise(out)
            if not self.initialised:
                return
        for tg in tl.due_grid_times():
            if tg >= tl.oldest.t_ns:
                self._node(tg, grid=True)
        for m in self.pending.pop_until(t):
            self._submit(m, out)
        if self._next_commit_ns is not None and t >= self._next_commit_ns:
            period = self.options.update_period_ns
            self._next_commit_ns = (t // period + 1) * period
            self._commit(out)
        t0 = time.perf_counter()
        est = self._output(t)
        if est is not None:
            self.output_ms.append((time.perf_counter() - t0) * 1e3)
            out.append(est)

    # -- measurement records -> measurements ------------------------------------------------
    def _measurements(self, rec: Record) -> list[_Meas]:
        o = self.options
        arrival = int(getattr(rec, "arrival_t_ns", max(rec.t_ns, self.clock_ns)))
        t = int(rec.t_ns)
        if isinstance(rec, GnssFix):
            if rec.fix_type < GnssFixType.FIX_3D:
                raise MeasurementError(Reason.FLAG_DOWN, f"fix type {rec.fix_type.name}")
            h_acc, v_acc, vel_acc = (d if math.isnan(x) else x for x, d in zip(
                (rec.h_acc_m, rec.v_acc_m, rec.vel_acc_mps), GNSS_DEFAULT_ACCURACY))
            sig = np.array([h_acc, h_acc, v_acc])
            if not (np.all(sig >= MIN_GNSS_SIGMA) and np.all(sig < 1e4)
                    and MIN_GNSS_SIGMA <= vel_acc < 1e3):
                raise MeasurementError(Reason.BAD_VALUE, f"accuracy {sig} m / {vel_acc} m/s")
            if not GNSS_HEIGHT_RANGE_M[0] < rec.height_m < GNSS_HEIGHT_RANGE_M[1]:
                raise MeasurementError(Reason.BAD_VALUE, f"height {rec.height_m:.6g} m outside "
                                       f"{GNSS_HEIGHT_RANGE_M} m")
            p_AinN = np.asarray(self.frame.geodetic_to_ned(rec.lat_deg, rec.lon_deg, rec.height_m), float)
            if not np.all(np.isfinite(p_AinN)) or np.linalg.norm(p_AinN) > MAX_RANGE_M:
                raise MeasurementError(Reason.BAD_VALUE, f"fix {np.linalg.norm(p_AinN):.0f} m from the runway")
            v_AinN = np.asarray(rec.v_inN_mps, float)
            if not float(np.abs(v_AinN).max()) <= 500 or np.linalg.norm(v_AinN) > 500:
                raise MeasurementError(Reason.BAD_VALUE, f"velocity {v_AinN} m/s")
            if o.gnss_bias:  # the correlated part is the state G(k); the rest is white
                sig_w = np.sqrt(np.maximum(sig ** 2 - o.gnss_bias_sigma_m ** 2, 0.05 ** 2))
            else:
                sig_w = sig
            sp = sig_w * o.gnss.sigma_scale
            out = [_Meas(Sensor.GNSS, t, arrival, ("gnss", t), self._gnss_pos(p_AinN, sp), o.gnss)]
            out[0].init = ("gnss", p_AinN, v_AinN, sig, vel_acc)
            sv = np.full(3, vel_acc * o.gnss_velocity.sigma_scale)
            out.append(_Meas(Sensor.GNSS_VELOCITY, t, arrival, ("gnss_v", t), self._gnss_vel(v_AinN, sv), o.gnss_velocity))
            if o.gnss_attachment is Attachment.PREDICT:
                out[0].predict_nav = self._gnss_pos_predicted(p_AinN, sp)
                out[1].predict_nav = self._gnss_vel_predicted(t, v_AinN, sv)
            return out
        if isinstance(rec, BaroSample):
            if self.qnh_hpa is None or not math.isfinite(self.elevation_amsl_m):
                raise MeasurementError(Reason.NO_GEOMETRY, "no reference QNH / elevation in the metadata")
            if not 1_000.0 <= rec.pressure_pa <= 120_000.0:
                raise MeasurementError(Reason.BAD_VALUE, f"pressure {rec.pressure_pa} Pa")
            alt = baro_altitude_above_origin_m(rec.pressure_pa, self.qnh_hpa, self.baro_dT_k, self.elevation_amsl_m)
            sigma = o.baro_sigma_m * o.baro.sigma_scale
            m = _Meas(Sensor.BARO, t, arrival, ("baro", t), self._baro(alt, sigma), o.baro)
            if o.baro_attachment is Attachment.PREDICT:
                m.predict = (baro_model, np.array([alt]), np.array([[sigma ** 2]]),
                             _noise(np.array([sigma]), o.baro), "z")
            return [m]
        if isinstance(rec, IlsDeviation):
            ils = getattr(self.runway, "ils", None)
            if ils is None:
                raise MeasurementError(Reason.NO_GEOMETRY, "the runway has no ILS")
            out = []
            for sensor, valid, ddm, sigma, sigma_b, kind, model, factor in (
                    (Sensor.LOCALIZER, rec.loc_valid, rec.loc_ddm, o.loc_sigma_ddm,
                     o.ils_bias_sigma_loc_ddm, "l", localizer_model, localizer_factor),
                    (Sensor.GLIDESLOPE, rec.gs_valid, rec.gs_ddm, o.gs_sigma_ddm,
                     o.ils_bias_sigma_gs_ddm, "e", glideslope_model, glideslope_factor)):
                m = _Meas(sensor, t, arrival, (sensor.value, t), None, o.ils)
                if not valid:
                    m.build = _rejecting(Reason.FLAG_DOWN, "beam flag down")
                elif not math.isfinite(ddm) or abs(ddm) >= DDM_SATURATION:
                    m.build = _rejecting(Reason.BAD_VALUE, f"DDM {ddm} (saturation {DDM_SATURATION})")
                elif self._ils_stuck(sensor, t, ddm):
                    m.build = _rejecting(Reason.STUCK, f"DDM {ddm!r} frozen")
                else:
                    sig = sigma * o.ils.sigma_scale
                    m.build = self._ils(ils, ddm, sig, model, factor)
                    if o.ils_attachment is Attachment.PREDICT:
                        if o.ils_bias_states:  # the slow part is the state; the rest white
                            sig = math.sqrt(max(sigma ** 2 - sigma_b ** 2, (0.1 * sigma) ** 2)) * o.ils.sigma_scale
                        m.predict = (self._ils_pose_model(ils, model, o.ils_bias_states),
                                     np.array([ddm]), np.array([[sig ** 2]]),
                                     _noise(np.array([sig]), o.ils), kind if o.ils_bias_states else None)
                out.append(m)
            return out
        if isinstance(rec, CameraExposure):
            return [_Meas(Sensor.EXPOSURE, t, arrival, ("exposure", rec.camera, rec.frame_id), None)]
        if isinstance(rec, VisionFix):
            if rec.camera not in self.cameras:
                raise MeasurementError(Reason.UNKNOWN_CAMERA, f"camera {rec.camera!r} (known: {', '.join(self.cameras) or 'none'})")
            if not float(np.abs(rec.p_CinR_m).max()) <= MAX_RANGE_M:
                raise MeasurementError(Reason.BAD_VALUE, f"camera at {rec.p_CinR_m} m in R")
            for name in ("cov_pose", "cov_key"):
                cov = getattr(rec, name)
                low = float(np.linalg.eigvalsh(0.5 * (cov + cov.T))[0])
                if not low >= MIN_VISION_VARIANCE:
                    raise MeasurementError(Reason.BAD_VALUE, f"{name} smallest eigenvalue {low:.3g}"
                                           f" (at least {MIN_VISION_VARIANCE:g} needed)")
            m = _Meas(Sensor.VISION, t, arrival, ("vision", rec.camera, rec.frame_id), self._vision(rec), o.vision)
            m.init = ("vision", rec)
            if o.vision_predicted:
                m.predict_nav = self._vision_predicted(rec)
                m.camera_j = self._camera_index[rec.camera]
            return [m]
        raise MeasurementError(Reason.UNSUPPORTED, f"{type(rec).__name__} is not a measurement")

    # -- measurement models ------------------------------------------------------------------
    def _gnss_pos(self, p_AinN: np.ndarray, sig: np.ndarray) -> Callable[[Node, NodeValue], _Model]:
        lever, opt = self.p_AinB_m, self.options.gnss

        with_bias = self.options.gnss_bias

        def build(node: Node, v: NodeValue) -> _Model:
            R, p = v.pose.rotation().matrix(), np.asarray(v.pose.translation())
            h, J = gnss_position_model(R, p, lever)
            i = node.index
            if with_bias:
                return _Model(p_AinN - h - v.gb, {"x": J, "g": np.eye(3)}, np.diag(sig ** 2),
                              gnss_biased_position_factor(X(i), G(i), p_AinN, lever, _noise(sig, opt)))
            return _Model(p_AinN - h, {"x": J}, np.diag(sig ** 2),
                          gnss_position_factor(X(i), p_AinN, lever, _noise(sig, opt)))
        return build

    def _gnss_vel(self, v_AinN: np.ndarray, sig: np.ndarray) -> Callable[[Node, NodeValue], _Model]:
        lever, opt = self.p_AinB_m, self.options.gnss_velocity

        def build(node: Node, v: NodeValue) -> _Model:
            omega = self.timeline.imu.sample_at(node.t_ns)[1] - np.asarray(v.bias.gyroscope())
            R = v.pose.rotation().matrix()
            h, Jx, Jv = gnss_velocity_model(R, v.vel, omega, lever)
            return _Model(v_AinN - h, {"x": Jx, "v": Jv}, np.diag(sig ** 2),
                          gnss_velocity_factor(X(node.index), V(node.index), v_AinN, omega, lever, _noise(sig, opt)))
        return build

    def _baro(self, alt_m: float, sigma_m: float) -> Callable[[Node, NodeValue], _Model]:
        opt = self.options.baro

        def build(node: Node, v: NodeValue) -> _Model:
            R, p = v.pose.rotation().matrix(), np.asarray(v.pose.translation())
            h, Jx, Jz = baro_model(R, p, v.zb)
            return _Model(np.array([alt_m - h]), {"x": Jx, "z": Jz}, np.array([[sigma_m ** 2]]),
                          baro_factor(X(node.index), Z(node.index), alt_m, _noise(np.array([sigma_m]), opt)))
        return build

    def _ils(self, ils: Any, ddm: float, sigma: float, model: Callable, factor: Callable) -> Callable[[Node, NodeValue], _Model]:
        opt, lever, R_NR = self.options.ils, self.p_IinB_m, self.R_NtoR

        def build(node: Node, v: NodeValue) -> _Model:
            R, p = v.pose.rotation().matrix(), np.asarray(v.pose.translation())
            h, J = model(ils, R_NR, R, p, lever)
            f = factor(X(node.index), ils, R_NR, lever, ddm, _noise(np.array([sigma]), opt))
            return _Model(np.array([ddm - h]), {"x": J}, np.array([[sigma ** 2]]), f)
        return build

    def _gnss_pos_predicted(self, p_AinN: np.ndarray, sig: np.ndarray) -> tuple:
        """GNSS position through the IMU increment: ``h = p_m + R_m p_AinB [+ g]``."""
        lever, with_bias = self.p_AinB_m, self.options.gnss_bias
        eye = np.eye(3)

        def model(R: np.ndarray, p: np.ndarray, v: np.ndarray, gb: np.ndarray | None):
            h, J = gnss_position_model(R, p, lever)
            if with_bias:
                return h + gb, J, None, eye
            return h, J, None, None
        return (lambda value: model, p_AinN, np.diag(sig ** 2), _noise(sig, self.options.gnss),
                "g" if with_bias else None)

    def _gnss_vel_predicted(self, t_ns: int, v_AinN: np.ndarray, sig: np.ndarray) -> tuple:
        """GNSS velocity through the IMU increment: ``h = v_m + R_m (omega x p_AinB)``, with the
        gyro sample at the fix time corrected by the anchor's bias estimate."""
        lever = self.p_AinB_m

        def make(value: NodeValue) -> NavModel:
            omega = self.timeline.imu.sample_at(t_ns)[1] - np.asarray(value.bias.gyroscope())

            def model(R: np.ndarray, p: np.ndarray, v: np.ndarray, s: np.ndarray | None):
                h, Jx, Jv = gnss_velocity_model(R, v, omega, lever)
                return h, Jx, Jv, None
            return model
        return make, v_AinN, np.diag(sig ** 2), _noise(sig, self.options.gnss_velocity), None

    def _vision_predicted(self, rec: VisionFix) -> tuple:
        """Vision fix through the IMU increment (pose or key features, the same models as
        :meth:`_vision`), ``z = 0`` for the pose residual ``Log(T_meas^-1 T_CtoR(X_m))``."""
        opt = self.options.vision
        R_BtoC, p_CinB = self._mounts[rec.camera]
        robust = RobustKernel(opt.robust.value)
        R_NR = self.R_NtoR
        scale2 = opt.sigma_scale ** 2
        if self.options.vision_coupling is VisionCoupling.POSE:
            cov = check_covariance(rec.cov_pose, "VisionFix.cov_pose") * scale2
            T_meas = gtsam.Pose3(gtsam.Rot3(R_from_quat_wxyz(rec.q_CtoR_wxyz)), np.asarray(rec.p_CinR_m, float))
            T_CtoB = mount_pose(R_BtoC, p_CinB)

            def model(R: np.ndarray, p: np.ndarray, v: np.ndarray, s: np.ndarray | None):
                e, J = vision_pose_residual(gtsam.Pose3(gtsam.Rot3(R), p), T_CtoB, R_NR, T_meas)
                return np.asarray(e), J, None, None
            z = np.zeros(6)
        else:
            cov = check_covariance(rec.cov_key, "VisionFix.cov_key") * scale2
            K = np.asarray(self.cameras[rec.camera].intrinsics.K, float)
            z = np.asarray(rec.uv_key_px, float).ravel()
            pts = self.key_points_inR
            behind = z + BEHIND_CAMERA_RESIDUAL_PX
            zero = np.zeros((6, 6))

            def model(R: np.ndarray, p: np.ndarray, v: np.ndarray, s: np.ndarray | None):
                try:
                    h, J = key_features_model(K, R, p, R_BtoC, p_CinB, R_NR, pts)
                except PointBehindCameraError:  # inside the smoother: a large constant residual
                    return behind, zero, None, None
                return h, J, None, None
        if not self.options.vision_bias_states:
            return (lambda value: model, z, cov, noise_model(cov, robust, opt.robust_threshold), None)
        # the detector's slow error as a state (FusionOptions.vision_bias): h(X) + L w, with
        # L L^T = cov; the white part is L (I - diag(rho^2)) L^T
        _, L_fix, white = self._vision_error_model(rec, cov)
        plain = model

        def biased(R: np.ndarray, p: np.ndarray, v: np.ndarray, w: np.ndarray | None):
            h, J, J_v, _ = plain(R, p, v, None)
            return h + L_fix @ w, J, J_v, L_fix
        return (lambda value: biased, z, white, noise_model(white, robust, opt.robust_threshold), "w")

    def _vision_error_cov(self, j: int) -> np.ndarray:
        """The gate's covariance of camera ``j``'s vision-error state: the newest node's
        marginal, or the random walk's since the start while the camera has no state yet
        (``SmootherGraph.vision_error_cov``)."""
        return self._graph().vision_error_cov(j)

    def _vision_error_model(self, rec: VisionFix, cov: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
        """(camera number j, ``L`` with ``L L^T = cov``, white covariance
        ``L (I - diag(rho^2)) L^T``) of the vision-error state (``FusionOptions.vision_bias``):
        the fix's total covariance stays ``cov``."""
        L_fix = np.linalg.cholesky(cov)
        white = (L_fix * (1.0 - self.options.vision_bias_rho ** 2)) @ L_fix.T
        return self._camera_index[rec.camera], L_fix, 0.5 * (white + white.T)

    def _ils_pose_model(self, ils: Any, model: Callable, with_bias: bool) -> PoseModel:
        """``h = ddm(antenna) [+ b]`` with ``b`` the beam's slow error state (``with_bias``)."""
        lever, R_NR = self.p_IinB_m, self.R_NtoR
        one = np.ones((1, 1))

        def pose_model(R: np.ndarray, p: np.ndarray, b: float):
            h, J = model(ils, R_NR, R, p, lever)
            if with_bias:
                return np.array([h + b]), J, one
            return np.array([h]), J, None
        return pose_model

    def _vision(self, rec: VisionFix) -> Callable[[Node, NodeValue], _Model]:
        opt = self.options.vision
        R_BtoC, p_CinB = self._mounts[rec.camera]
        R_CtoR = R_from_quat_wxyz(rec.q_CtoR_wxyz)
        scale2 = opt.sigma_scale ** 2
        robust = RobustKernel(opt.robust.value)
        if self.options.vision_coupling is VisionCoupling.POSE:
            cov = check_covariance(rec.cov_pose, "VisionFix.cov_pose") * scale2
            T_meas = gtsam.Pose3(gtsam.Rot3(R_CtoR), np.asarray(rec.p_CinR_m, float))
            T_CtoB = mount_pose(R_BtoC, p_CinB)

            if self.options.camera_extrinsic_correction:
                j = self._camera_index[rec.camera]
                o = self.options
                prior = np.diag([math.radians(o.extrinsic_rotation_sigma_deg) ** 2] * 3
                                + [o.extrinsic_translation_sigma_m ** 2] * 3)

                def build_corrected(node: Node, v: NodeValue) -> _Model:
                    g = self._graph()
                    g.ensure_correction(j, prior)
                    e, J = vision_pose_residual(v.pose, T_CtoB.compose(g.correction(j)), self.R_NtoR, T_meas)
                    f = vision_pose_corrected_factor(X(node.index), C(j), T_CtoB, self.R_NtoR, T_meas,
                                                     noise_model(cov, robust, opt.robust_threshold))
                    return _Model(-np.asarray(e), {"x": J, "c": gtsam.Pose3.LogmapDerivative(e)}, cov, f,
                                  {"c": prior})
                return build_corrected

            if self.options.vision_bias_states:  # e(X) + L w on the fix's node (module docstring)
                j, L_fix, white = self._vision_error_model(rec, cov)

                def build_w(node: Node, v: NodeValue) -> _Model:
                    e, J = vision_pose_residual(v.pose, T_CtoB, self.R_NtoR, T_meas)
                    f = vision_pose_factor(X(node.index), R_BtoC, p_CinB, self.R_NtoR, R_CtoR,
                                           rec.p_CinR_m, white, robust=robust, threshold=opt.robust_threshold,
                                           error_state=(W(node.index, j), L_fix))
                    return _Model(-(np.asarray(e) + L_fix @ v.wb.get(j, _ZERO6)), {"x": J, "w": L_fix},
                                  white, f, {"w": self._vision_error_cov(j)})
                return build_w

            def build(node: Node, v: NodeValue) -> _Model:
                e, J = vision_pose_residual(v.pose, T_CtoB, self.R_NtoR, T_meas)
                f = vision_pose_prior_factor(X(node.index), R_BtoC, p_CinB, self.R_NtoR, R_CtoR,
                                       rec.p_CinR_m, cov, robust=robust, threshold=opt.robust_threshold)
                return _Model(-np.asarray(e), {"x": J}, cov, f)
            return build
        cov_k = check_covariance(rec.cov_key, "VisionFix.cov_key") * scale2
        K = np.asarray(self.cameras[rec.camera].intrinsics.K, float)
        z = np.asarray(rec.uv_key_px, float).ravel()
        pts = self.key_points_inR
        with_w = self.options.vision_bias_states
        if with_w:  # h(X) + L w on the fix's node (module docstring)
            j, L_fix, white = self._vision_error_model(rec, cov_k)

        def build_key(node: Node, v: NodeValue) -> _Model:
            R, p = v.pose.rotation().matrix(), np.asarray(v.pose.translation())
            try:
                h, J = key_features_model(K, R, p, R_BtoC, p_CinB, self.R_NtoR, pts)
            except PointBehindCameraError as exc:
                raise MeasurementError(Reason.BAD_VALUE, f"at the estimate: {exc}") from None
            if with_w:
                f = key_features_factor(X(node.index), K, R_BtoC, p_CinB, self.R_NtoR, pts,
                                        rec.uv_key_px, white, robust=robust, threshold=opt.robust_threshold,
                                        error_state=(W(node.index, j), L_fix))
                return _Model(z - h - L_fix @ v.wb.get(j, _ZERO6), {"x": J, "w": L_fix}, white, f,
                              {"w": self._vision_error_cov(j)})
            f = key_features_factor(X(node.index), K, R_BtoC, p_CinB, self.R_NtoR, pts,
                                    rec.uv_key_px, cov_k, robust=robust, threshold=opt.robust_threshold)
            return _Model(z - h, {"x": J}, cov_k, f)
        return build_key

    # -- placement ---------------------------------------------------------------------------
    def _submit(self, m: _Meas, out: list[Output]) -> None:
        if m.options is not None and not m.options.enabled:
            out.append(self._status(m, Reason.DISABLED))
            return
        if not self.initialised:
            if m.sensor in (Sensor.GNSS, Sensor.VISION, Sensor.GNSS_VELOCITY, Sensor.EXPOSURE):
                self._candidates.append((m, m.init))
                self._candidates = self._candidates[-64:]
            else:
                out.append(self._status(m, Reason.BEFORE_INIT))
            return
        verdict = self.timeline.verdict(m.t_ns)
        if verdict is Verdict.OK:
            if (m.predict is not None or m.predict_nav is not None) and m.build is not None:
                self._place_predicted(m, out)
            else:
                self._place(m, out)
        elif verdict is Verdict.WAIT:
            if not self.pending.push(m.t_ns, m):
                out.append(self._status(m, Reason.PENDING_FULL, detail=f"{len(self.pending)} waiting"))
        elif verdict is Verdict.AHEAD:
            out.append(self._status(m, Reason.AHEAD_OF_IMU,
                                    detail=f"{(m.t_ns - self.clock_ns) / 1e6:.1f} ms after the IMU clock"))
        else:
            cutoff = self.timeline.acceptance_cutoff_ns()
            reason = Reason.BEFORE_INIT if m.t_ns < self._t_init_ns else Reason.TOO_OLD
            out.append(self._status(m, reason, detail=f"{(cutoff - m.t_ns) / 1e6:.1f} ms before the window"))

    def _graph(self) -> SmootherGraph:
        """The smoother (only called once initialised: every caller checks ``initialised``)."""
        if self.graph is None:
            raise RuntimeError("NavigationFilter: the smoother is used before initialisation")
        return self.graph

    def _node(self, t_ns: int, grid: bool = False) -> Node:
        g = self._graph()
        ch = self.timeline.ensure_node(t_ns, grid)
        if ch.placement is not Placement.EXISTING and ch.left is not None:
            g.add_node(ch.node, g.predict(self.timeline, ch.left, t_ns))
            g.add_intervals(ch.added, ch.removed)
        return ch.node

    def _place(self, m: _Meas, out: list[Output]) -> None:
        g = self._graph()
        if m.key:
            if m.key in self._seen:
                out.append(self._status(m, Reason.DUPLICATE))
                return
        if m.sensor is Sensor.EXPOSURE and (self.options.vision_predicted
                                             or not self.options.exposure_nodes):
            # the frame's fix attaches to its grid anchor or makes its own node: none needed now
            self._seen[m.key] = m.t_ns
            out.append(self._status(m, None, detail="no node: the fix places itself"))
            return
        try:
            # the node exists even if the measurement is then rejected: a split of an IMU
            # interval changes no information, only where the state is represented
            node = self._node(m.t_ns)
            model = None if m.build is None else m.build(node, g.value(node))
        except MeasurementError as exc:
            out.append(self._status(m, exc.reason, detail=str(exc)))
            return
        except ValueError as exc:
            out.append(self._status(m, Reason.BAD_VALUE, detail=str(exc)))
            return
        if m.key:
            self._seen[m.key] = m.t_ns
        if model is None:  # exposure: the node is the whole point
            out.append(self._status(m, None, detail=f"node at t={node.t_ns}"))
            return
        self._gate_and_queue(m, model, out)

    def _gate_and_queue(self, m: _Meas, model: _Model, out: list[Output]) -> None:
        """Innovation covariance, gate, and the factor into the batch (module docstring)."""
        g = self._graph()
        S = np.array(model.R, dtype=float)
        cov = g.newest_cov
        if cov is not None:
            blocks = None
            for kind, J in model.jac.items():
                P = model.P_extra.get(kind)
                if P is None:
                    if blocks is None:
                        blocks = {"x": cov.pose, "v": cov.vel, "z": cov.zb, "b": cov.bias,
                                  "g": cov.gb, "l": cov.ilsb[:1, :1], "e": cov.ilsb[1:, 1:]}
                    P = blocks[kind]
                S += J @ P @ J.T
            if self.imu_noise is not self._nominal_imu_noise:  # bridged / inflated IMU
                S += self._bridge_growth(m.t_ns, model.jac)
        nu = np.asarray(model.innovation, float)
        if nu.shape == (1,):  # scalar aids (baro, ILS): no linear solve
            s0 = float(S[0, 0])
            nis = float(nu[0]) ** 2 / s0 if s0 > 0 else float("inf")
        else:
            try:
                nis = float(nu @ np.linalg.solve(S, nu))
            except np.linalg.LinAlgError:
                nis = float("inf")
        ratio = nis / self._gate(m.options.gate_sigma if m.options else 5.0, len(nu))
        if m.sensor in _ILS_BEAMS:  # windowed consistency test (fusion.factors.ils.IlsBeamMonitor)
            z = float(nu[0]) / math.sqrt(float(S[0, 0])) if S[0, 0] > 0 else None
            rejected, change = self._ils_mon.consistency(m.sensor.value, nis, z)
            if change:
                self._note("ils_consistency", change, m.t_ns)
            if rejected:
                out.append(self._status(m, Reason.INCONSISTENT, nu, S, ratio, detail=f"NIS {nis:.3g}"))
                return
        elif m.sensor in CONSISTENCY_SENSORS:  # baro and GNSS (fusion.aid_consistency)
            rejected, events = self._consistency.attempt(m.sensor, m.t_ns, nu, S, nis, ratio)
            for kind, words in events:
                self._note(kind, words, m.t_ns)
            if rejected:
                out.append(self._status(m, Reason.INCONSISTENT, nu, S, ratio,
                                        detail=self._consistency.detail(m.sensor, nis)))
                return
        if not math.isfinite(ratio) or ratio > 1.0:
            self._consistency.gated(m.sensor, m.t_ns)  # a GNSS one holds the baro test
            out.append(self._status(m, Reason.GATE, nu, S, ratio, detail=f"NIS {nis:.3g}"))
            return
        g.add_factor(model.factor, m, self.timeline)  # the timeline: a first fix begins W's chain
        self._consistency.fused(m.sensor, m.t_ns)  # vision and ILS: the references
        out.append(self._status(m, None, nu, S, ratio))

    @property
    def gnss_rejected_axes(self) -> frozenset[str]:
        """The velocity axes for which the GNSS consistency test rejects the receiver now
        (``fusion.aid_consistency.AidConsistency``; empty: not rejected)."""
        return self._consistency.gnss_rejected_axes

    def _anchor(self, t_ns: int) -> Node | None:
        """The grid node at or before ``t_ns`` (the first node before the first grid node)."""
        tl = self.timeline
        sp = tl.node_spacing_ns
        g = (t_ns // sp) * sp
        node = tl.node_at(g)
        if node is None and g < tl.oldest.t_ns <= t_ns:  # before the first grid node
            node = tl.oldest
        return node

    def _place_predicted(self, m: _Meas, out: list[Output]) -> None:
        """Fuse ``m`` on its anchor node through the IMU increment (``fusion.predicted``)."""
        g = self._graph()
        if m.predict is None and m.predict_nav is None:
            raise RuntimeError("_place_predicted needs a predicted model")
        if m.key in self._seen:
            out.append(self._status(m, Reason.DUPLICATE))
            return
        anchor = self._anchor(m.t_ns)
        if anchor is None or anchor.t_ns < self.timeline.acceptance_cutoff_ns():
            out.append(self._status(m, Reason.TOO_OLD, detail="its anchor node left the window"))
            return
        v = g.value(anchor)
        i = anchor.index
        nav = m.predict_nav is not None
        if nav:
            make, z, R, noise, kind = m.predict_nav
        else:
            pose_model, z, R, noise, kind = m.predict
        try:
            offset = ImuOffset.from_pim(g.preintegrate(self.timeline, anchor.t_ns, m.t_ns, v.bias),
                                        self._g_inN)
            R_a, p_a = v.pose.rotation().matrix(), np.asarray(v.pose.translation())
            b_acc = np.asarray(v.bias.accelerometer())
            if nav:
                pose_model = make(v)
                s_value = (v.gb if kind == "g" else v.wb.get(m.camera_j, _ZERO6) if kind == "w"
                           else None)
                h, jac = predicted_nav_model(offset, pose_model, R_a, p_a, v.vel, b_acc, s_value)
                J_b = jac.pop("s", None)
            else:
                bias_value = {"z": v.zb, "l": float(v.ilsb[0]), "e": float(v.ilsb[1]), None: 0.0}[kind]
                h, jac = predicted_model(offset, pose_model, R_a, p_a, v.vel, b_acc, bias_value)
                J_b = jac.pop("z", None)
        except MeasurementError as exc:
            out.append(self._status(m, exc.reason, detail=str(exc)))
            return
        except ValueError as exc:
            out.append(self._status(m, Reason.BAD_VALUE, detail=str(exc)))
            return
        if kind is not None and J_b is not None:
            jac[kind] = J_b
        if kind == "w":
            bias_key: int | None = W(i, m.camera_j)
            extra = {"w": self._vision_error_cov(m.camera_j)}
        else:
            bias_key = {"z": Z, "l": L, "e": E, "g": G, None: lambda _: None}[kind](i)
            extra = {}
        # the gate's linearisation at the anchor's estimate: the smoother freezes the factor
        # there (linearize_once) without evaluating the model again (SmootherGraph.frozen)
        lin = None
        if bias_key is None:
            lin = (h - z, (jac["x"], jac["v"], jac["b"]))
        elif J_b is not None:
            lin = (h - z, (jac["x"], jac["v"], jac["b"], J_b))
        factor = PredictedTerm(X(i), V(i), B(i), bias_key, offset, pose_model, z, noise, nav, lin)
        self._seen[m.key] = m.t_ns
        self._gate_and_queue(m, _Model(z - h, jac, R, factor, extra), out)

    def _gate(self, sigma: float, dof: int) -> float:
        key = (sigma, dof)
        q = self._gate_cache.get(key)
        if q is None:
            tail = 2.0 * stats.norm.sf(sigma)
            q = float(stats.chi2.isf(tail, dof))
            self._gate_cache[key] = q
        return q

    # -- smoother updates --------------------------------------------------------------------
    def _commit(self, out: list[Output]) -> None:
        g = self._graph()
        if g.batch.empty():
            return
        t0, c0 = time.perf_counter(), time.thread_time()
        base = g.newest_committed
        try:
            g.commit(self.timeline, defer_marginalisation=True)
        except CommitError as exc:
            self._recover(exc, base, out)
            return
        # the update ends when the output predictor has the new estimate; the marginalisation
        # of the nodes leaving the window (and their published covariances) comes after it,
        # timed on its own (``marginalise_cpu_ms``)
        self._rebase()
        c1 = time.thread_time()
        self.update_cpu_ms.append((c1 - c0) * 1e3)
        self.update_ms.append((time.perf_counter() - t0) * 1e3)
        try:
            leaving = g.marginalise(self.timeline)
        except CommitError as exc:
            self._recover(exc, g.newest_committed, out)
            return
        self.marginalise_cpu_ms.append((time.thread_time() - c1) * 1e3)
        for node, value, cov in leaving:
            out.append(self._smoothed(node, value, cov))
        oldest = self.timeline.oldest.t_ns
        if len(self._seen) > 4096:
            self._seen = {k: t for k, t in self._seen.items() if t >= oldest}

    def _recover(self, exc: CommitError, base: Node | None, out: list[Output]) -> None:
        t = self.timeline.newest.t_ns
        for tag in exc.tags:
            if isinstance(tag, _Meas):
                self._count(tag.sensor, None, -1)
                out.append(self._status(tag, Reason.SMOOTHER_ERROR, detail=str(exc)))
        g = self._graph()
        if base is None or g.newest_cov is None:
            self._note("smoother_reset", f"{exc}; no good estimate yet: re-initialising from scratch", t)
            imu = self.timeline.imu
            self._reset_state()
            self.timeline.imu = imu
            return
        value = g.value(base)
        cov = g.newest_cov
        g.drop_factors()
        gone = g.restart(self.timeline, base, value, cov)
        self._note("smoother_reset", f"{exc}; restarted at node t={base.t_ns} ns from its last "
                                     f"estimate ({len(gone)} older nodes dropped)", t)
        try:
            g.commit(self.timeline)
        except CommitError as exc2:
            self._note("smoother_reset", f"restart failed too ({exc2}); re-initialising", t)
            imu = self.timeline.imu
            self._reset_state()
            self.timeline.imu = imu
            return
        self._rebase()

    def _smoothed(self, node: Node, v: NodeValue, cov: tuple[np.ndarray, np.ndarray] | None) -> SmoothedState:
        return SmoothedState(
            node.t_ns, np.asarray(v.pose.translation(), float), np.asarray(v.vel, float),
            _quat(v.pose.rotation()), np.asarray(v.bias.accelerometer(), float),
            np.asarray(v.bias.gyroscope(), float), float(v.zb), node.grid,
            cov[0] if cov is not None else _NAN6, cov[1] if cov is not None else _NAN3)

    # -- output predictor --------------------------------------------------------------------
    def _rebase(self) -> None:
        g = self._graph()
        node = g.newest_committed
        if node is None:
            return
        v = g.value(node)
        pim = gtsam.PreintegratedImuMeasurements(self._out_params, v.bias)
        t_end = self.timeline.imu.latest_t_ns or node.t_ns
        for f, w, dt in self.timeline.imu.segment(node.t_ns, max(t_end, node.t_ns)):
            pim.integrateMeasurement(f, w, dt)
        self._out = (node, v, pim, max(t_end, node.t_ns))
        # what every output until the next update shares: the node's NavState and bias arrays
        b_acc = np.array(v.bias.accelerometer(), float)
        b_gyro = np.array(v.bias.gyroscope(), float)
        b_acc.flags.writeable = b_gyro.flags.writeable = False
        self._out_const = (v.navstate(), v.bias, b_acc, b_gyro)

    def _output(self, t_ns: int) -> StateEstimate | None:
        if self._out is None:
            return None
        node, v, pim, t_done = self._out
        if t_ns > t_done:
            imu = self.timeline.imu
            piece = imu.newest_piece(t_done) if t_ns == imu.latest_t_ns else None
            if piece is not None:  # one sample since the last output (the usual case)
                pim.integrateMeasurement(*piece)
            else:
                for f, w, dt in imu.segment(t_done, t_ns):
                    pim.integrateMeasurement(f, w, dt)
            self._out = (node, v, pim, t_ns)
        nav0, bias, b_acc, b_gyro = self._out_const
        nav = pim.predict(nav0, bias)
        cov = self.graph.newest_cov if self.graph is not None else None
        if cov is not None and self.imu_noise is not self._nominal_imu_noise:  # bridged IMU
            cov = self._bridged_output_cov(cov, nav, t_ns - node.t_ns)
        return StateEstimate(
            t_ns, nav.position(), nav.velocity(), _quat(nav.attitude()), b_acc, b_gyro, v.zb,
            node.t_ns, cov.pose if cov is not None else _NAN6, cov.vel if cov is not None else _NAN3)

    # -- initialisation ----------------------------------------------------------------------
    _t_init_ns: int = -(2 ** 62)

    def _try_initialise(self, out: list[Output]) -> None:
        imu = self.timeline.imu
        latest = imu.latest_t_ns
        if latest is None:
            return
        choice = None
        visions = [(m, d) for m, d in self._candidates if m.sensor is Sensor.VISION and d is not None]
        for (m2, d2) in reversed(visions):
            if not imu.covers(m2.t_ns):
                continue
            for (m1, d1) in reversed(visions):
                r1, r2 = d1[1], d2[1]
                if r1.camera == r2.camera and 0 < m2.t_ns - m1.t_ns <= NS and imu.covers(m1.t_ns):
                    choice = ("vision", m2.t_ns, r1, r2)
                    break
            if choice:
                break
        if choice is None:
            for m, d in reversed(self._candidates):
                if m.sensor is Sensor.GNSS and d is not None and imu.covers(m.t_ns):
                    choice = ("gnss", m.t_ns, d)
                    break
        if choice is None:
            return
        o = self.options
        t0 = choice[1]
        if choice[0] == "vision":
            value, cov = self._init_from_vision(choice[2], choice[3])
            how = f"vision ({choice[3].camera}, frames {choice[2].frame_id} and {choice[3].frame_id})"
        else:
            value, cov = self._init_from_gnss(t0, choice[2])
            how = "GNSS fix (accelerometer levelling, yaw from the ground track)"
        if value is None:
            return
        node = self.timeline.start(t0)
        imu.trim_before(t0)
        self.graph = SmootherGraph(o, self.imu_noise, self.gravity_mps2, t0, len(self.cameras))
        self.graph.add_node(node, value)
        self.graph.add_prior(node, value, cov)
        self.graph.newest_cov = cov
        self._t_init_ns = t0
        self._next_commit_ns = t0
        p = np.asarray(value.pose.translation())
        self._note("initialised", f"from {how} at t={t0} ns, p_BinN=({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) m", t0)
        cands, self._candidates = self._candidates, []
        for m, _ in sorted(cands, key=lambda c: c[0].t_ns):
            if m.t_ns < t0:
                out.append(self._status(m, Reason.BEFORE_INIT))
            else:
                self._submit(m, out)

    def _prior_cov(self, pose_cov: np.ndarray, vel_sigma: float) -> NodeCovariance:
        n = self.imu_noise
        bias = np.diag([n.accel_bias_prior ** 2] * 3 + [n.gyro_bias_prior ** 2] * 3)
        return NodeCovariance(pose_cov, np.eye(3) * vel_sigma ** 2, bias,
                              np.array([[self.options.baro_bias_prior_m ** 2]]),
                              np.diag(self.options.gnss_bias_sigma_m ** 2),
                              np.diag([self.options.ils_bias_sigma_loc_ddm ** 2,
                                       self.options.ils_bias_sigma_gs_ddm ** 2]),
                              {j: np.diag(self.options.vision_bias_rho ** 2)
                               for j in self._camera_index.values()})

    def _body_pose(self, rec: VisionFix) -> gtsam.Pose3:
        R_BtoC, p_CinB = self._mounts[rec.camera]
        T_CtoR = gtsam.Pose3(gtsam.Rot3(R_from_quat_wxyz(rec.q_CtoR_wxyz)), np.asarray(rec.p_CinR_m, float))
        T_RtoN = gtsam.Pose3(gtsam.Rot3(self.R_NtoR.T), np.zeros(3))
        return T_RtoN.compose(T_CtoR).compose(mount_pose(R_BtoC, p_CinB).inverse())

    def _init_from_vision(self, r1: VisionFix, r2: VisionFix) -> tuple[NodeValue | None, NodeCovariance]:
        o = self.options
        T1, T2 = self._body_pose(r1), self._body_pose(r2)
        dt = (r2.t_ns - r1.t_ns) / NS
        vel = (np.asarray(T2.translation()) - np.asarray(T1.translation())) / dt
        tilt = math.radians(o.init_tilt_sigma_deg)
        pose_cov = np.diag([tilt ** 2] * 3 + [25.0] * 3)
        value = NodeValue(T2, vel, gtsam.imuBias.ConstantBias(), 0.0)
        # the velocity of a position difference is as uncertain as the two fixes over dt (0.1 s
        # apart at 10 Hz: 0.3 m fixes give 4 m/s); a fixed 2 m/s prior was overconfident
        var_p = sum(float(np.linalg.eigvalsh(np.asarray(r.cov_pose, float)[3:, 3:])[-1]) for r in (r1, r2))
        return value, self._prior_cov(pose_cov, max(o.init_velocity_sigma_mps, math.sqrt(var_p) / dt))

    def _init_from_gnss(self, t_ns: int, d: tuple) -> tuple[NodeValue | None, NodeCovariance]:
        o = self.options
        _, p_AinN, v_AinN, sig, vel_acc = d
        f, _ = self.timeline.imu.sample_at(t_ns)
        roll = math.atan2(-f[1], -f[2])
        pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
        yaw = math.atan2(v_AinN[1], v_AinN[0]) if math.hypot(v_AinN[0], v_AinN[1]) > 1.0 else 0.0
        R = R_from_euler(roll, pitch, yaw)
        p_B = p_AinN - R @ self.p_AinB_m
        tilt, ys = math.radians(o.init_tilt_sigma_deg), math.radians(o.init_yaw_sigma_deg)
        s_p = max(5.0, 3.0 * float(np.max(sig)))
        pose_cov = np.diag([tilt ** 2, tilt ** 2, ys ** 2] + [s_p ** 2] * 3)
        value = NodeValue(gtsam.Pose3(gtsam.Rot3(R), p_B), np.asarray(v_AinN, float),
                          gtsam.imuBias.ConstantBias(), 0.0)
        return value, self._prior_cov(pose_cov, max(o.init_velocity_sigma_mps, 3 * vel_acc))

    # -- IMU-fault monitoring (fusion.imu_monitor) -------------------------------------------
    def _imu_checked(self, s: ImuSample, out: list[Output]) -> ImuSample:
        """The direct checks on a sample the timeline will accept; returns the sample to
        integrate: ``s`` itself, or while a sensor is faulty its bridge (the raw sample counted
        rejected, ``imu_fault``). A sensor declared faulty re-initialises the filter from the
        aids with the bridge's noise (the state since the fault's onset is not trusted)."""
        mon = self._imu_mon
        latest = self.timeline.imu.latest_t_ns
        f, w = s.f_BinB_mps2, s.omega_BinB_radps
        if latest is not None and s.t_ns <= latest or not (
                np.shape(f) == (3,) and np.shape(w) == (3,)
                and float(np.abs(f).max()) <= MAX_SPECIFIC_FORCE_MPS2
                and float(np.abs(w).max()) <= MAX_ANGULAR_RATE_RADPS):
            return s  # the timeline rejects it (NaN fails the bounds) and says why
        for ch in mon.check(s.t_ns, f, w):
            if ch.faulty:
                self.imu_noise = bridge_noise(self.imu_noise, self.options.imu_monitor, (ch.sensor,))
                model = "zero rate" if ch.sensor == "gyro" else "the last healthy second's mean"
                n = self.imu_noise
                self._note("imu_fault", f"{ch.sensor} {ch.check}: {ch.detail}; bridged by {model} "
                           f"(noise densities {n.gyro_noise_density:.3g} rad/s/sqrt(Hz), "
                           f"{n.accel_noise_density:.3g} m/s^2/sqrt(Hz)); re-initialising from "
                           f"the aids", s.t_ns)
                self._reinitialise(keep_imu=False)
            else:
                faulty = mon.faulty_sensors()
                self.imu_noise = bridge_noise(self._nominal_imu_noise, self.options.imu_monitor, faulty)
                if self.graph is not None:  # the next intervals integrate with this noise
                    self.graph.params = imu_params(self.imu_noise, self.gravity_mps2)
                self._note("imu_recovered", f"{ch.sensor}: {ch.detail}; its samples are "
                                            "integrated again", s.t_ns)
        if not mon.faulty:
            return s
        f_b, w_b = mon.bridge(f, w)
        bad = ", ".join(mon.faulty_sensors())
        out.append(self._status(_Meas(Sensor.IMU, s.t_ns, s.t_ns, (), None), Reason.IMU_FAULT,
                                detail=f"{bad} faulty: bridged"))
        return dataclasses.replace(s, f_BinB_mps2=f_b, omega_BinB_radps=w_b)

    def _watch_aids(self, out: list[Output], record: Any = None) -> None:
        """The consequence check: every aid status of this push to the monitor; when the
        independent aids are rejected together, the IMU (the shared propagation) is the suspect
        and the filter re-initialises from the aids; after ``consequence_limit`` such trips the
        IMU is declared faulty and its noise inflated as for a bridge. A vision fix goes to the
        rate check (``ImuMonitor.vision_fix``): a gyro rate error against the camera raises
        the gyro's bias prior (its samples still integrated, the bias state absorbs the offset)
        and the filter re-initialises from the aids."""
        if isinstance(record, VisionFix) and record.camera in self._mounts:
            rate = self._imu_mon.vision_fix(
                record.camera, record.t_ns, record.q_CtoR_wxyz, record.cov_pose,
                self.options.vision.sigma_scale ** 2, self._mounts[record.camera][0],
                self._nominal_imu_noise.gyro_bias_prior)
            if rate is not None:
                self.imu_noise = bridge_noise(self.imu_noise, self.options.imu_monitor, (),
                                              bias_priors=("gyro",))
                self._note("imu_rate_error", f"{rate.detail}; gyro bias prior inflated to "
                           f"{self.imu_noise.gyro_bias_prior:.3g} rad/s (its samples still "
                           "integrated); re-initialising from the aids", rate.t_ns)
                if self.initialised:
                    self._reinitialise(keep_imu=True)
                return
        if not self.initialised:
            return
        for o in out:
            if not isinstance(o, AidStatus):
                continue
            trip = self._aid_mon.observe(o.sensor, o.t_ns, o.fused, o.reason)
            if trip is None:
                continue
            what = "the IMU (the shared propagation) is the suspect"
            if trip.declared_faulty:
                self.imu_noise = bridge_noise(self.imu_noise, self.options.imu_monitor,
                                              ("gyro", "accelerometer"), bias_priors=True)
                what = (f"IMU declared faulty after {trip.trips} such trips: noise "
                        f"inflated to the bridge's ({self.imu_noise.gyro_noise_density:.3g} rad/s/"
                        f"sqrt(Hz), {self.imu_noise.accel_noise_density:.3g} m/s^2/sqrt(Hz))")
            self._note("imu_suspect", f"{trip.detail}; {what}; re-initialising from the aids",
                       trip.t_ns)
            self._reinitialise(keep_imu=True)
            return

    def _bridge_growth(self, t_ns: int, jac: dict[str, np.ndarray]) -> np.ndarray:
        """``J Q J^T`` of the process noise between the newest smoothed node and ``t_ns`` while
        the IMU noise is inflated (a bridge): the gate's marginal is the node's, and with the
        bridge's noise the prediction since that node is no longer negligible. Rotation
        ``n_g^2 dt``, position ``(n_a^2 + g^2 n_g^2) dt^3 / 3``, velocity
        ``n_a^2 dt + g^2 n_g^2 dt^3 / 3`` (isotropic; tilt errors turn gravity into acceleration)."""
        node = self._graph().newest_committed
        dt = max(t_ns - node.t_ns, 0) / NS + self.options.update_period_s if node else 1.0
        n = self.imu_noise
        gg = (self.gravity_mps2 * n.gyro_noise_density) ** 2
        q_r = n.gyro_noise_density ** 2 * dt
        q_p = (n.accel_noise_density ** 2 + gg) * dt ** 3 / 3.0
        q_v = n.accel_noise_density ** 2 * dt + gg * dt ** 3 / 3.0
        k = next(iter(jac.values())).shape[0]
        out = np.zeros((k, k))
        Jx = jac.get("x")
        if Jx is not None:
            out += (Jx[:, :3] * q_r) @ Jx[:, :3].T + (Jx[:, 3:] * q_p) @ Jx[:, 3:].T
        Jv = jac.get("v")
        if Jv is not None:
            out += (Jv * q_v) @ Jv.T
        return out

    def _bridged_output_cov(self, cov: NodeCovariance, nav: gtsam.NavState, dt_ns: int) -> NodeCovariance:
        """The current state's covariance while the IMU is bridged: the node's marginal plus
        what the prediction over ``dt`` adds, the velocity's uncertainty ``P_v dt^2`` (large
        right after a re-initialisation) and the bridge's process noise (:meth:`_bridge_growth`'s
        terms); cross-covariances neglected. With a working IMU both are negligible and the
        node's marginal is published as it is."""
        dt = max(dt_ns, 0) / NS
        n = self.imu_noise
        gg = (self.gravity_mps2 * n.gyro_noise_density) ** 2
        R = nav.attitude().matrix()  # the pose tangent's translation is in B
        pose = np.array(cov.pose, float)
        pose[:3, :3] += np.eye(3) * n.gyro_noise_density ** 2 * dt
        pose[3:, 3:] += R.T @ cov.vel @ R * dt ** 2 + np.eye(3) * (n.accel_noise_density ** 2 + gg) * dt ** 3 / 3.0
        vel = cov.vel + np.eye(3) * (n.accel_noise_density ** 2 * dt + gg * dt ** 3 / 3.0)
        return dataclasses.replace(cov, pose=pose, vel=vel)

    @property
    def ils_rejected_beams(self) -> frozenset[str]:
        """ILS beams the beam checks reject now (``fusion.factors.ils.IlsBeamMonitor``)."""
        return self._ils_mon.rejected_beams

    def _ils_stuck(self, sensor: Sensor, t_ns: int, ddm: float) -> bool:
        """Stuck-value check of one ILS beam (``fusion.factors.ils.IlsBeamMonitor``)."""
        stuck, change = self._ils_mon.stuck(sensor.value, t_ns, ddm)
        if change:
            self._note("ils_stuck", change, t_ns)
        return stuck

    def _reinitialise(self, keep_imu: bool) -> None:
        """Forget the state; the next GNSS fix or vision pair starts it again."""
        imu = self.timeline.imu
        self._reset_state()
        self._aid_mon.reset()
        self._ils_mon.reset()  # its innovations were against the state being dropped
        self._consistency.reset()
        if keep_imu:
            self.timeline.imu = imu


def _rejecting(reason: Reason, detail: str) -> Callable[[Node, NodeValue], _Model]:
    def build(node: Node, v: NodeValue) -> _Model:
        raise MeasurementError(reason, detail)
    return build
