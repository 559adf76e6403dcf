"""EKF baseline: a classical error-state Kalman filter on the same measurement models as the graph.

**State** (nominal, frame N): attitude ``R_BtoN``, position ``p_BinN_m``, velocity ``v_BinN_mps``,
accelerometer and gyro biases ``b_acc_mps2``, ``b_gyro_radps`` (in B), the barometric bias
``b_baro_m``, the GNSS receiver's correlated position error ``b_gnss_inN_m`` and the ILS beams'
slow errors ``b_ils_ddm`` (localizer, glide slope). **Error state** (21):
``[dtheta, dt, dv, db_a, db_g, db_z, db_gnss (N), db_loc, db_gs]`` with the Pose3 tangent
convention of ``docs/frames.md`` (``R = R_hat Exp(dtheta)``, ``p = p_hat + R_hat dt``), so the
first six columns of every measurement Jacobian are exactly the factors' ``d h / d xi`` of
``fusion.factors`` (one model per sensor) and the pose block of ``P`` is the covariance in the
GTSAM ``Pose3`` tangent, as :class:`fusion.outputs.StateEstimate` documents.

**Propagation** (``datasets.strapdown``, exact for the simulator's discretisation). An IMU sample
(f, omega) holds over ``[t_k, t_k+1)``; over a step ``dt`` (split at measurement times)::

    f = f_m - b_a,  w = omega_m - b_g,  a = R f + g
    p <- p + v dt + a dt^2 / 2,  v <- v + a dt,  R <- R Exp(w dt)

    error dynamics  d(dtheta)/dt = -[w]x dtheta - db_g - n_g
                    d(dt)/dt     = -[w]x dt + R^T dv
                    d(dv)/dt     = -R [f]x dtheta - R db_a - R n_a
                    biases: random walks (accelerometer, gyro, baro)
                    GNSS and ILS errors: first-order Gauss-Markov, b <- exp(-dt / tau) b
    Phi = I + A dt + (A dt)^2 / 2 (Gauss-Markov blocks exact),
    Q = diag(s_g^2, 0, s_a^2, rw_a^2, rw_g^2, rw_z^2) dt, sigma^2 (1 - exp(-2 dt / tau)) for GM

**Correlated sensor errors.** A GNSS receiver's position error (SBAS, ionosphere, multipath) and
an ILS receiver's beam errors are correlated over minutes / tens of seconds; fused as white noise
they make any filter overconfident (the NEES test shows it). The EKF therefore splits the
reported variance: ``gnss_bias_fraction`` of ``h_acc^2`` / ``v_acc^2`` is a Gauss-Markov state
(``tau = gnss_bias_tau_s``) added to the GNSS position model, the rest white; likewise
``ils_bias_fraction`` of ``loc_sigma_ddm^2`` / ``gs_sigma_ddm^2`` for the ILS beams. The
measurement functions are the factors' (``h = h_factor(x) + b``).

**Update** (Joseph form) ``dx = K y``, ``y = z - h(x_hat)``, then injected:
``R <- R Exp(dtheta)``, ``p <- p + R dt``, ``v, b <- v, b + d``, and the covariance reset to
the corrected state, ``P <- G P G^T`` with ``G_theta = I - [dtheta]x / 2`` and
``G_t = Exp(-dtheta)`` (the position error lives in the body axes, which the correction turns;
without it large attitude corrections, as after a GNSS start with an unknown crab angle, leave
the filter overconfident). Each attempt is gated:
``NIS = y^T S^-1 y`` against the chi-square quantile of the same tail probability as
``gate_sigma`` (default 5 sigma) in one dimension; the attempt yields a
:class:`fusion.outputs.AidStatus` (test ratio = NIS / quantile). At its first evaluation (a
replay keeps the decision) an attempt also goes to the graph filter's tests beyond the gate:
the ILS beam checks (``fusion.factors.ils.IlsBeamMonitor``) and the barometer's and GNSS
receiver's consistency tests with their rules (``fusion.aid_consistency``; the GNSS test's
reference window is ``fusion.lag_s``), rejected ``stuck_value`` / ``inconsistent``.

**Delay** (the autopilots' state-history replay). The filter keeps, over ``history_s``, the raw
IMU samples, a checkpoint ``(t, x, P)`` at every IMU sample time and the log of measurements
with their gate decisions. A measurement captured at ``t_c`` before the newest IMU sample
rewinds to the last checkpoint at or before ``t_c``, fuses it at ``t_c`` exactly (the IMU step
that spans ``t_c`` is split) and replays the IMU and the later measurements (with their recorded
decisions) to the present. A measurement captured ahead of the IMU waits until the IMU covers it;
one older than the history is rejected (``too_old``). With
``EkfOptions.delay_compensation = False`` every measurement is instead fused at its
*arrival* time, as a naive filter does (for comparison).

**Speed.** The propagation step, the innovation covariance with its NIS, and the update
(Joseph form and reset) are compiled numba kernels (``_propagate_nb``, ``_innovation_nb``,
``_update_nb``; ``cache=True``, loaded by :func:`warm_up` when the first filter is built:
0.2-0.5 s from the cache, about 15 s to compile when it is missing or stale), the same
formulas in the same order as the numpy they replaced (``tests/test_ekf.py`` compares them),
and the published quaternion is computed without scipy (``_quat_wxyz``). On
``dronekit_la_testdata_log171.bin`` (242.6 s, 11,916 IMU samples and 26,785 propagation steps,
the delayed GNSS fixes' replays included) this EKF takes 1.05 s of CPU against 3.98 s for the
numpy one in the same process, with the same decisions and estimates within 3e-11 m
(2026-12-15, ``docs/fusion.md``, "Measured"). What is left is mostly Python: the measurement
models, the IMU monitor's checks, the outputs and the checkpoint copies.

Outputs: per IMU sample the current state (:class:`fusion.outputs.StateEstimate`); the final
filtered state of the first IMU sample at or after every multiple of ``node_spacing_s``, once
it leaves the history (no later measurement can change it any more), as a
:class:`fusion.outputs.SmoothedState` (``grid=True``, the EKF's counterpart of the graph's
smoothed nodes; for NEES in the replay summary); ``finish()`` publishes the rest.
"""
from __future__ import annotations

import bisect
import functools
import itertools
import math
from dataclasses import dataclass, field, replace
from typing import Any, Iterable, Mapping

import gtsam
import numba
import numpy as np
from scipy import stats

from datasets.camera import Camera
from datasets.frames import R_from_euler, R_from_quat_wxyz
from datasets.geodesy import normal_gravity_mps2
from datasets.records import (
    BaroSample, CameraExposure, CameraFrame, GnssFix, GnssFixType, IlsDeviation, ImuSample,
    Record, Truth, VisionFix,
)
from datasets.runway import DDM_SATURATION, Runway
from fusion.aid_consistency import CONSISTENCY_SENSORS, AidConsistency
from fusion.factors.baro import baro_altitude_above_origin_m, baro_model
from fusion.factors.gnss import gnss_position_model, gnss_velocity_model
from fusion.factors.ils import IlsBeamMonitor, glideslope_model, localizer_model
from fusion.factors.vision import (
    key_features_model, mount_pose, vision_pose_residual,
)
from fusion.noise import check_covariance
from fusion.options import FusionOptions, SensorFusion, VisionCoupling
from fusion.filter import GNSS_DEFAULT_ACCURACY, MAX_RANGE_M
from fusion.imu_monitor import AidRejectionMonitor, ImuMonitor, bridge_noise
from fusion.outputs import AidStatus, FilterEvent, Reason, Sensor, SmoothedState, StateEstimate

__all__ = ["EkfOptions", "EkfState", "EkfFilter", "N_ERR", "gate_threshold", "warm_up"]

NS = 1_000_000_000
#: Error-state size and slices.
N_ERR = 21
TH, TR, VE, BA, BG, BZ = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15),
                          slice(15, 16))
GB, LB = slice(16, 19), slice(19, 21)  # GNSS position error (N, m); ILS loc / gs errors (DDM)


@functools.lru_cache(maxsize=256)
def gate_threshold(gate_sigma: float, dof: int) -> float:
    """Chi-square quantile with the two-sided tail probability of ``gate_sigma`` in 1-D."""
    return float(stats.chi2.isf(2.0 * stats.norm.sf(gate_sigma), dof))


@dataclass(frozen=True)
class EkfOptions:
    """Settings of :class:`EkfFilter`.

    Attributes:
        fusion: the shared per-sensor settings (gates, sigma scales, ILS / baro noise, IMU noise,
            initial sigmas, vision coupling) of :class:`fusion.options.FusionOptions`.
        delay_compensation: fuse at the capture time by state-history replay (default True);
            False fuses every measurement at its arrival time (the naive filter).
        history_s: length of the state history, s (default: ``fusion.lag_s``, 2 s); older
            measurements are rejected ``too_old``.
        init_position_sigma_m: position prior at a GNSS start, m (default 3).
        init_velocity_from_gnss_s: a vision start takes its velocity from a GNSS fix at most
            this far away in time (default 1 s); else it waits for a second vision fix.
        gnss_bias_fraction: fraction of the reported GNSS position variance that is the
            correlated receiver error (default 0.95: SBAS errors are mostly slow).
        gnss_bias_tau_s: correlation time of that error, s (default 120).
        ils_bias_fraction: fraction of ``loc_sigma_ddm^2`` / ``gs_sigma_ddm^2`` that is the slow
            beam error (default 0.6).
        ils_bias_tau_s: its correlation time, s (default 30).
    """

    fusion: FusionOptions = field(default_factory=FusionOptions)
    delay_compensation: bool = True
    history_s: float | None = None
    init_position_sigma_m: float = 3.0
    init_velocity_from_gnss_s: float = 1.0
    gnss_bias_fraction: float = 0.95
    gnss_bias_tau_s: float = 120.0
    ils_bias_fraction: float = 0.6
    ils_bias_tau_s: float = 30.0

    def __post_init__(self) -> None:
        for name in ("gnss_bias_fraction", "ils_bias_fraction"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be within [0, 1)")
        if not self.gnss_bias_tau_s > 0 or not self.ils_bias_tau_s > 0:
            raise ValueError("gnss_bias_tau_s and ils_bias_tau_s must be > 0")
        if self.history_s is not None and not 0.05 <= self.history_s <= 60.0:
            raise ValueError("history_s must be within [0.05, 60] s")
        if not self.init_position_sigma_m > 0 or not self.init_velocity_from_gnss_s > 0:
            raise ValueError("init_position_sigma_m and init_velocity_from_gnss_s must be > 0")

    @property
    def history_ns(self) -> int:
        return int(round((self.history_s if self.history_s is not None else self.fusion.lag_s) * NS))


@dataclass
class EkfState:
    """Nominal state and error covariance at ``t_ns`` (arrays are the filter's own: copy them)."""

    t_ns: int
    R_BtoN: np.ndarray
    p_BinN_m: np.ndarray
    v_BinN_mps: np.ndarray
    b_acc_mps2: np.ndarray
    b_gyro_radps: np.ndarray
    b_baro_m: float
    P: np.ndarray
    b_gnss_inN_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    b_ils_ddm: np.ndarray = field(default_factory=lambda: np.zeros(2))
    #: the GNSS error state has its prior (set by the first GNSS fix fused)
    gnss_bias_active: bool = False

    def __post_init__(self) -> None:
        P = np.asarray(self.P, dtype=float)
        if P.shape == (16, 16):  # the navigation block only: correlated errors start at zero
            full = np.zeros((N_ERR, N_ERR))
            full[:16, :16] = P
            P = full
        if P.shape != (N_ERR, N_ERR) or not np.all(np.isfinite(P)):
            raise ValueError(f"EkfState.P must be a finite {N_ERR}x{N_ERR} (or 16x16) matrix")
        self.P = np.ascontiguousarray(P)
        # C-ordered float64 arrays: the compiled propagation and update change them in place
        for name, shape in (("R_BtoN", (3, 3)), ("p_BinN_m", (3,)), ("v_BinN_mps", (3,)),
                            ("b_acc_mps2", (3,)), ("b_gyro_radps", (3,)),
                            ("b_gnss_inN_m", (3,)), ("b_ils_ddm", (2,))):
            a = np.ascontiguousarray(getattr(self, name), dtype=float)
            if a.shape != shape:
                raise ValueError(f"EkfState.{name} must have shape {shape}, got {a.shape}")
            setattr(self, name, a)

    def copy(self) -> EkfState:
        c = EkfState.__new__(EkfState)  # the arrays were checked when this state was made
        c.t_ns, c.b_baro_m = self.t_ns, float(self.b_baro_m)
        c.gnss_bias_active = self.gnss_bias_active
        c.R_BtoN, c.P = self.R_BtoN.copy(), self.P.copy()
        c.p_BinN_m, c.v_BinN_mps = self.p_BinN_m.copy(), self.v_BinN_mps.copy()
        c.b_acc_mps2, c.b_gyro_radps = self.b_acc_mps2.copy(), self.b_gyro_radps.copy()
        c.b_gnss_inN_m, c.b_ils_ddm = self.b_gnss_inN_m.copy(), self.b_ils_ddm.copy()
        return c

    @property
    def pose(self) -> gtsam.Pose3:
        return gtsam.Pose3(gtsam.Rot3(self.R_BtoN), self.p_BinN_m)


@dataclass
class _Meas:
    """A measurement in the log: what is needed to (re)fuse it, and its gate decision."""

    t_ns: int
    seq: int
    sensor: Sensor
    record: Record
    arrival_t_ns: int
    decision: bool | None = None  # None: not yet evaluated


def _gnss_accuracy(rec: GnssFix) -> tuple[float, float, float]:
    """Reported (horizontal, vertical, velocity) accuracy of a fix; the graph filter's defaults
    (``fusion.filter.GNSS_DEFAULT_ACCURACY``) where the receiver did not report them (NaN)."""
    return tuple(d if math.isnan(x) else float(x) for x, d in zip(  # type: ignore[return-value]
        (rec.h_acc_m, rec.v_acc_m, rec.vel_acc_mps), GNSS_DEFAULT_ACCURACY))


def _arrival(record: Record) -> int:
    return int(getattr(record, "arrival_t_ns", record.t_ns))


class EkfFilter:
    """Error-state EKF with state-history replay; same ``push`` API as ``NavigationFilter``.

    Args:
        options: :class:`EkfOptions`.
        runway: the runway (its ``frame`` gives N and R; ``ils`` the ILS geometry).
        metadata: the log's metadata (``gravity_mps2``, ``gnss_p_AinB_m``, ``ils_p_IinB_m``,
            ``baro_qnh_reference_hpa``, ``baro_temperature_offset_k``,
            ``runway_elevation_amsl_m``, ``imu_grade``); missing lever arms mean zero, a missing
            QNH means the baro is not fused (reason ``no_geometry``).
        cameras: camera models by name (or an iterable of :class:`datasets.camera.Camera`).
        initial: a start state (its ``t_ns`` on or after the first IMU sample); None starts from
            the first vision fix (pose, with the velocity of a GNSS fix) or GNSS fix (position and
            velocity, attitude from accelerometer levelling and the ground track).
    """

    def __init__(
        self,
        options: EkfOptions | FusionOptions,
        runway: Runway,
        metadata: Mapping[str, str] | None = None,
        cameras: Mapping[str, Camera] | Iterable[Camera] | None = None,
        initial: EkfState | None = None,
    ) -> None:
        if isinstance(options, FusionOptions):
            options = EkfOptions(fusion=options)
        if not isinstance(options, EkfOptions):
            raise TypeError(f"options must be EkfOptions or FusionOptions, got {type(options)}")
        self.options = options
        self.runway = runway
        self.frame = runway.frame
        self.R_NtoR = self.frame.R_NtoR
        md = dict(metadata or {})
        self._notes: list[FilterEvent] = []  # published with the first push
        if "gravity_mps2" in md:
            g = float(md["gravity_mps2"])
        else:
            g = normal_gravity_mps2(self.frame.lat_deg, self.frame.height_m)
            self._note(f"no gravity_mps2: normal gravity {g:.5f} m/s^2 used")
        self.g_inN = np.array([0.0, 0.0, g])
        for key, what in (("gnss_p_AinB_m", "GNSS"), ("ils_p_IinB_m", "ILS")):
            if key not in md:
                self._note(f"no {key}: {what} antenna assumed at the IMU")
        if "baro_qnh_reference_hpa" not in md:
            self._note("no baro_qnh_reference_hpa: barometer not fused (no_geometry)")
        self.p_AinB_m = _vec3(md.get("gnss_p_AinB_m"))
        self.p_IinB_m = _vec3(md.get("ils_p_IinB_m"))
        self.qnh_hpa = float(md["baro_qnh_reference_hpa"]) if "baro_qnh_reference_hpa" in md else None
        self.baro_dT_k = float(md.get("baro_temperature_offset_k", 0.0))
        self.elevation_m = float(md.get("runway_elevation_amsl_m", runway.elevation_m))
        self.imu_noise = options.fusion.imu.resolved(md.get("imu_grade"))
        if isinstance(cameras, Mapping):
            self.cameras = dict(cameras)
        else:
            self.cameras = {c.name: c for c in (cameras or ())}
        self._T_CtoB = {n: mount_pose(c.extrinsics.R_BtoC, c.extrinsics.p_CinB_m)
                        for n, c in self.cameras.items()}
        self._imu: list[ImuSample] = []
        self._imu_t: list[int] = []
        self._cps: list[EkfState] = []  # checkpoints, by time
        self._cps_t: list[int] = []  # their times
        self._log: list[_Meas] = []  # by (t_ns, seq)
        self._log_keys: list[tuple[int, int]] = []
        self._seq = itertools.count()
        self._state: EkfState | None = None
        self._initial = initial.copy() if initial is not None else None
        self._out: list[Any] = []
        self._last_vision: VisionFix | None = None  # for a vision start
        self._start_t = 0
        self._recent_gnss: list[GnssFix] = []
        self._init_wait: list[Record] = []  # measurements ahead of the IMU before the start
        #: per sensor: ``{"fused": n, "rejected": {reason: n}}`` (the replay summary's shape)
        self.counts: dict[str, dict[str, Any]] = {}
        fo = options.fusion
        self._ils_bias_var = options.ils_bias_fraction * np.array(
            [fo.loc_sigma_ddm ** 2, fo.gs_sigma_ddm ** 2])
        self._gnss_bias_var: np.ndarray | None = None  # from the first GNSS fix
        self._q_noise: Any = None  # the IMU noise self._q_rate_cache was computed for
        self._q_rate_cache = np.zeros(16)
        self._tau_gnss_s = float(options.gnss_bias_tau_s)
        self._tau_ils_s = float(options.ils_bias_tau_s)
        self._history_ns = options.history_ns
        warm_up()
        self._last_final_cell = -(2 ** 62)  # grid cell of the last SmoothedState published
        # IMU-fault monitoring (fusion.imu_monitor), as in NavigationFilter
        self._imu_mon = ImuMonitor(fo.imu_monitor, noiseless=md.get("noise") == "false")
        self._aid_mon = AidRejectionMonitor(fo.imu_monitor)
        self._nominal_imu_noise = self.imu_noise
        self._ils_mon = IlsBeamMonitor(fo.ils_stuck_samples, fo.ils_stuck_min_s, fo.ils_consistency_window,
                                       fo.ils_consistency_tail, fo.ils_readmit_tail)
        # the baro and GNSS consistency tests with the graph filter's rules
        # (fusion.aid_consistency); the GNSS test's reference window is fusion.lag_s, the graph's
        self._consistency = AidConsistency(fo, fo.lag_s)

    # --- public --------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self._state is not None

    @property
    def clock_ns(self) -> int:
        """Time of the newest IMU sample (0 before any)."""
        return self._imu_t[-1] if self._imu_t else 0

    def finish(self) -> list[Any]:
        """End of data: every measurement still waiting for the IMU is rejected."""
        self._out = []
        for m in [m for m in self._log if m.decision is None]:
            m.decision = False
            self._status(m.sensor, m.record, np.zeros(0), np.zeros((0, 0)), math.nan, False,
                         Reason.AHEAD_OF_IMU, "no IMU data after its time", arrival=m.arrival_t_ns)
        for r in self._init_wait:
            for sensor in self._sensors_of(r):
                self._status(sensor, r, np.zeros(0), np.zeros((0, 0)), math.nan, False,
                             Reason.BEFORE_INIT, "the filter never initialised")
        self._init_wait = []
        self._publish_final(self._cps)
        return self._out

    @property
    def state(self) -> EkfState | None:
        """The current state (at the newest IMU sample), or None before initialisation."""
        return self._state

    def push(self, record: Record) -> list[Any]:
        """Feed one record (in arrival order); returns the outputs it produced."""
        self._out = list(self._notes)
        self._notes = []
        if isinstance(record, ImuSample):
            self._push_imu(record)
        elif isinstance(record, (GnssFix, BaroSample, IlsDeviation, VisionFix)):
            self._push_measurement(record)
        elif isinstance(record, (CameraExposure, CameraFrame, Truth)):
            pass  # nothing to fuse: exposures matter to the graph's node placement only
        else:
            self._status(Sensor.OTHER, record, np.zeros(0), np.zeros((0, 0)), math.nan, False,
                         Reason.UNSUPPORTED, type(record).__name__)
        self._watch_aids(record)
        return self._out

    def _note(self, message: str) -> None:
        self._notes.append(FilterEvent(0, "metadata", message))

    # --- IMU -----------------------------------------------------------------------------------
    def _push_imu(self, s: ImuSample) -> None:
        if self._imu_t and s.t_ns <= self._imu_t[-1]:
            reason = Reason.IMU_DUPLICATE if s.t_ns == self._imu_t[-1] else Reason.TIME_BACKWARDS
            self._status(Sensor.IMU, s, np.zeros(0), np.zeros((0, 0)), math.nan, False, reason)
            return
        s = self._imu_checked(s)
        self._imu.append(s)
        self._imu_t.append(s.t_ns)
        if self._state is None:
            if self._initial is not None and self._initial.t_ns < self._imu_t[0]:
                raise ValueError("the initial state is older than the first IMU sample")
            if self._initial is not None and self._initial.t_ns <= s.t_ns:
                self._start(self._initial, "initial state given")
            else:
                waiting = [r for r in self._init_wait if r.t_ns <= s.t_ns]
                self._init_wait = [r for r in self._init_wait if r.t_ns > s.t_ns]
                for r in waiting:
                    if self._state is None:
                        self._start_or_refuse(r)
                    else:
                        self._push_measurement(r)
                self._trim()
                if self._state is None:
                    return
                self._out.append(self._estimate())
                return
        self._replay(len(self._cps) - 1)
        self._trim()
        self._out.append(self._estimate())

    # --- IMU-fault monitoring (fusion.imu_monitor) ---------------------------------------------
    def _imu_checked(self, s: ImuSample) -> ImuSample:
        """The direct checks: a sensor declared faulty is bridged (zero rate / constant force,
        inflated process noise; the raw sample counted ``imu_fault``), the samples since the
        fault's onset are replaced by the bridge and the filter restarts from the next aids."""
        mon = self._imu_mon
        f, w = s.f_BinB_mps2, s.omega_BinB_radps
        if not (np.isfinite(f).all() and np.isfinite(w).all()):
            return s
        for ch in mon.check(s.t_ns, f, w):
            if ch.faulty:
                self.imu_noise = bridge_noise(self.imu_noise, self.options.fusion.imu_monitor, (ch.sensor,))
                for i in range(len(self._imu) - 1, -1, -1):  # the samples since the onset
                    if self._imu_t[i] < ch.onset_t_ns:
                        break
                    fb, wb = mon.bridge(self._imu[i].f_BinB_mps2, self._imu[i].omega_BinB_radps)
                    self._imu[i] = replace(self._imu[i], f_BinB_mps2=fb, omega_BinB_radps=wb)
                self._out.append(FilterEvent(s.t_ns, "imu_fault", f"{ch.sensor} {ch.check}: {ch.detail}; "
                                 "bridged, noise inflated; restarting from the aids"))
                self._restart()
            else:
                self.imu_noise = bridge_noise(self._nominal_imu_noise, self.options.fusion.imu_monitor,
                                              mon.faulty_sensors())
                self._out.append(FilterEvent(s.t_ns, "imu_recovered", f"{ch.sensor}: {ch.detail}"))
        if not mon.faulty:
            return s
        self._status(Sensor.IMU, s, np.zeros(0), np.zeros((0, 0)), math.nan, False, Reason.IMU_FAULT,
                     f"{', '.join(mon.faulty_sensors())} faulty: bridged")
        fb, wb = mon.bridge(f, w)
        return replace(s, f_BinB_mps2=fb, omega_BinB_radps=wb)

    def _watch_aids(self, record: Any = None) -> None:
        """The consequence check (``fusion.imu_monitor.AidRejectionMonitor``) on this push's
        aid statuses: the IMU is the suspect; restart; after ``consequence_limit`` trips the IMU
        noise and bias priors are inflated. A vision fix goes to the rate check
        (``ImuMonitor.vision_fix``): a gyro rate error against the camera raises the gyro's bias
        prior and restarts from the aids, as in ``NavigationFilter``."""
        if isinstance(record, VisionFix) and record.camera in self.cameras:
            mo = self.options.fusion.imu_monitor
            rate = self._imu_mon.vision_fix(
                record.camera, record.t_ns, record.q_CtoR_wxyz, record.cov_pose,
                self.options.fusion.vision.sigma_scale ** 2,
                np.asarray(self.cameras[record.camera].extrinsics.R_BtoC, float),
                self._nominal_imu_noise.gyro_bias_prior)
            if rate is not None:
                self.imu_noise = bridge_noise(self.imu_noise, mo, (), bias_priors=("gyro",))
                self._out.append(FilterEvent(rate.t_ns, "imu_rate_error", (
                    f"{rate.detail}; gyro bias prior inflated to {self.imu_noise.gyro_bias_prior:.3g} "
                    "rad/s (its samples still integrated); restarting from the aids")))
                if self._state is not None:
                    self._restart()
                return
        if self._state is None:
            return
        for o in list(self._out):
            if not isinstance(o, AidStatus):
                continue
            trip = self._aid_mon.observe(o.sensor, o.t_ns, o.fused, o.reason)
            if trip is None:
                continue
            mo = self.options.fusion.imu_monitor
            what = "the IMU is the suspect"
            if trip.declared_faulty:
                self.imu_noise = bridge_noise(self.imu_noise, mo, ("gyro", "accelerometer"), bias_priors=True)
                what = f"IMU declared faulty after {trip.trips} trips: noise inflated"
            self._out.append(FilterEvent(trip.t_ns, "imu_suspect", f"{trip.detail}; {what}; "
                                                                   "restarting from the aids"))
            self._restart()
            return

    def _ils_checks(self, m: _Meas, nis: float, reason: Reason | None,
                    z: float | None = None) -> Reason | None:
        """The ILS beam checks of ``fusion.factors.ils.IlsBeamMonitor`` (stuck value, windowed
        consistency, signed mean shift of the whitened innovation ``z``) at a beam
        measurement's first evaluation; their state changes are events."""
        beam = m.sensor.value
        ddm = m.record.loc_ddm if m.sensor is Sensor.LOCALIZER else m.record.gs_ddm
        stuck, change = self._ils_mon.stuck(beam, m.t_ns, float(ddm))
        if change:
            self._out.append(FilterEvent(m.t_ns, "ils_stuck", change))
        rejected, change = self._ils_mon.consistency(beam, nis, z)
        if change:
            self._out.append(FilterEvent(m.t_ns, "ils_consistency", change))
        return Reason.STUCK if stuck else Reason.INCONSISTENT if rejected else reason

    def _restart(self) -> None:
        """Drop the state (its checkpoints published first); the next fix starts it again."""
        self._publish_final(self._cps)
        self._state = None
        self._cps = []
        self._cps_t = []
        self._log = [m for m in self._log if m.decision is None]
        self._log_keys = [(m.t_ns, m.seq) for m in self._log]
        self._last_vision = None
        self._recent_gnss = []
        self._aid_mon.reset()
        self._ils_mon.reset()
        self._consistency.reset()

    # --- measurements --------------------------------------------------------------------------
    def _push_measurement(self, record: Record) -> None:
        t_c = record.t_ns if self.options.delay_compensation else _arrival(record)
        if self._state is None:
            if (self._imu_t and record.t_ns > self._imu_t[-1] and self._initial is None
                    and len(self._init_wait) < self.options.fusion.max_pending):
                self._init_wait.append(record)  # retried once the IMU covers it
                return
            self._start_or_refuse(record)
            return
        if isinstance(record, GnssFix):
            self._recent_gnss = (self._recent_gnss + [record])[-5:]
        t_last = self._imu_t[-1]
        oldest = self._cps[0].t_ns
        fo = self.options.fusion
        for sensor in self._sensors_of(record):
            if t_c < oldest:
                reason = Reason.TOO_OLD if t_c >= self._start_t else Reason.BEFORE_INIT
                self._status(sensor, record, np.zeros(0), np.zeros((0, 0)), math.nan, False,
                             reason, f"captured {(t_last - t_c) / 1e6:.1f} ms before the IMU clock")
                continue
            if t_c > t_last + int(fo.max_ahead_s * NS):
                self._status(sensor, record, np.zeros(0), np.zeros((0, 0)), math.nan, False,
                             Reason.AHEAD_OF_IMU)
                continue
            if sum(1 for m in self._log if m.decision is None) >= fo.max_pending:
                self._status(sensor, record, np.zeros(0), np.zeros((0, 0)), math.nan, False,
                             Reason.PENDING_FULL)
                continue
            m = _Meas(t_c, next(self._seq), sensor, record, _arrival(record))
            key = (m.t_ns, m.seq)
            i = bisect.bisect_right(self._log_keys, key)
            self._log.insert(i, m)
            self._log_keys.insert(i, key)
        if t_c <= t_last:
            k = bisect.bisect_right(self._cps_t, t_c) - 1
            self._replay(max(k, 0))

    def _start_or_refuse(self, record: Record) -> None:
        source = self._try_start(record)
        if source is not None and source is not record:
            self._push_measurement(record)  # it gave the velocity only: fuse it as well
        elif source is None:
            for sensor in self._sensors_of(record):
                self._status(sensor, record, np.zeros(0), np.zeros((0, 0)), math.nan, False,
                             Reason.BEFORE_INIT)

    def _sensors_of(self, record: Record) -> list[Sensor]:
        if isinstance(record, GnssFix):
            return [Sensor.GNSS, Sensor.GNSS_VELOCITY]
        if isinstance(record, BaroSample):
            return [Sensor.BARO]
        if isinstance(record, IlsDeviation):
            return [Sensor.LOCALIZER, Sensor.GLIDESLOPE]
        return [Sensor.VISION]

    # --- the replay engine ---------------------------------------------------------------------
    def _replay(self, k0: int) -> None:
        """Restore checkpoint ``k0`` and run the IMU and the logged measurements to the newest
        IMU sample, saving a checkpoint at every IMU sample time passed."""
        x = self._cps[k0].copy()
        del self._cps[k0 + 1:]
        del self._cps_t[k0 + 1:]
        mi = bisect.bisect_left(self._log_keys, (x.t_ns, -1))
        si = bisect.bisect_right(self._imu_t, x.t_ns)  # first sample after the checkpoint
        t_last = self._imu_t[-1]
        while True:
            t_next = self._imu_t[si] if si < len(self._imu_t) else None
            limit = t_next if t_next is not None else t_last + 1
            while mi < len(self._log) and self._log[mi].t_ns < limit:
                m = self._log[mi]
                self._propagate(x, si - 1, m.t_ns)
                self._fuse(x, m, si - 1)
                mi += 1
            if t_next is None:
                break
            self._propagate(x, si - 1, t_next)
            self._cps.append(x.copy())
            self._cps_t.append(x.t_ns)
            si += 1
        self._state = x

    def _propagate(self, x: EkfState, k: int, t_to: int) -> None:
        """Strapdown + covariance from ``x.t_ns`` to ``t_to`` with IMU sample ``k`` held."""
        dt = (t_to - x.t_ns) / NS
        if dt <= 0.0:
            return
        s = self._imu[k]
        f = s.f_BinB_mps2 - x.b_acc_mps2
        w = s.omega_BinB_radps - x.b_gyro_radps
        # in place: x is the replay's own copy (checkpoints and published states are copies)
        _propagate_nb(x.P, x.R_BtoN, x.p_BinN_m, x.v_BinN_mps, x.b_gnss_inN_m, x.b_ils_ddm,
                      f, w, self.g_inN, dt, self._q_rate(),
                      _ZERO3 if self._gnss_bias_var is None else self._gnss_bias_var,
                      self._ils_bias_var, bool(x.gnss_bias_active), self._tau_gnss_s,
                      self._tau_ils_s)
        x.t_ns = t_to

    def _q_rate(self) -> np.ndarray:
        """Noise power per second of the first 16 error states (gyro white noise, none on the
        position, accelerometer white noise with the integration sigma, the random walks of the
        accelerometer, gyro and baro biases), for the current IMU noise."""
        n = self.imu_noise
        if self._q_noise is not n:
            q = np.zeros(16)
            q[TH] = n.gyro_noise_density ** 2
            q[VE] = n.accel_noise_density ** 2 + n.integration_sigma ** 2
            q[BA] = n.accel_bias_rw ** 2
            q[BG] = n.gyro_bias_rw ** 2
            q[BZ] = self.options.fusion.baro_bias_rw_m ** 2
            self._q_noise, self._q_rate_cache = n, q
        return self._q_rate_cache

    # --- fusion --------------------------------------------------------------------------------
    def _settings(self, sensor: Sensor) -> SensorFusion:
        fo = self.options.fusion
        return {Sensor.GNSS: fo.gnss, Sensor.GNSS_VELOCITY: fo.gnss_velocity,
                Sensor.BARO: fo.baro, Sensor.LOCALIZER: fo.ils, Sensor.GLIDESLOPE: fo.ils,
                Sensor.VISION: fo.vision}[sensor]

    def _fuse(self, x: EkfState, m: _Meas, k: int) -> None:
        """Evaluate (first time: gate and publish) or re-apply a logged measurement at ``x``."""
        if m.decision is False:
            return
        first = m.decision is None
        settings = self._settings(m.sensor)
        if not settings.enabled:
            m.decision = False
            self._status(m.sensor, m.record, np.zeros(0), np.zeros((0, 0)), math.nan, False,
                         Reason.DISABLED, arrival=m.arrival_t_ns)
            return
        try:
            y, H, Rm = self._model(x, m, k)
        except _Reject as rej:
            m.decision = False
            self._status(m.sensor, m.record, np.zeros(0), np.zeros((0, 0)), math.nan, False,
                         rej.reason, rej.detail, arrival=m.arrival_t_ns)
            return
        Rm = np.asarray(Rm, dtype=float) * settings.sigma_scale ** 2
        y = np.asarray(y, dtype=float)
        S, nis, regular = _innovation_nb(x.P, H, Rm, y)
        if not regular:
            self._refuse_singular(m, y, S)
            return
        ratio = nis / gate_threshold(settings.gate_sigma, len(y))
        if first:
            reason = None if ratio <= 1.0 else Reason.GATE
            detail = ""
            if m.sensor in (Sensor.LOCALIZER, Sensor.GLIDESLOPE):
                z = float(y[0]) / math.sqrt(float(S[0, 0])) if S[0, 0] > 0 else None
                reason = self._ils_checks(m, nis, reason, z)
            elif m.sensor in CONSISTENCY_SENSORS:  # baro and GNSS, as NavigationFilter
                rejected, events = self._consistency.attempt(m.sensor, m.t_ns, y, S, nis, ratio)
                self._out.extend(FilterEvent(m.t_ns, kind, words) for kind, words in events)
                if rejected:
                    reason = Reason.INCONSISTENT
                    detail = self._consistency.detail(m.sensor, nis)
            if reason is Reason.GATE:
                self._consistency.gated(m.sensor, m.t_ns)  # a GNSS one holds the baro test
            m.decision = reason is None
            if m.decision:
                self._consistency.fused(m.sensor, m.t_ns)  # vision and ILS: the references
            self._status(m.sensor, m.record, y, S, ratio, m.decision, reason, detail,
                         arrival=m.arrival_t_ns)
            if not m.decision:
                return
        try:
            dx, dp_inN = _update_nb(x.P, H, Rm, S, y, x.R_BtoN)  # P and R_BtoN in place
        except np.linalg.LinAlgError:  # S not finite (a re-fused measurement): x unchanged
            self._refuse_singular(m, y, S)
            return
        x.p_BinN_m = x.p_BinN_m + dp_inN
        x.v_BinN_mps = x.v_BinN_mps + dx[VE]
        x.b_acc_mps2 = x.b_acc_mps2 + dx[BA]
        x.b_gyro_radps = x.b_gyro_radps + dx[BG]
        x.b_baro_m = float(x.b_baro_m + dx[15])
        x.b_gnss_inN_m = x.b_gnss_inN_m + dx[GB]
        x.b_ils_ddm = x.b_ils_ddm + dx[LB]

    def _refuse_singular(self, m: _Meas, y: np.ndarray, S: np.ndarray) -> None:
        m.decision = False
        self._status(m.sensor, m.record, y, S, math.nan, False, Reason.BAD_VALUE,
                     "singular innovation covariance", arrival=m.arrival_t_ns)

    def _model(self, x: EkfState, m: _Meas, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(y = z - h(x), H (k, N_ERR), R (k, k))`` of a measurement at state ``x``.

        Raises:
            _Reject: the measurement cannot be fused (flag down, bad value, no geometry, ...).
        """
        rec = m.record
        fo = self.options.fusion
        if m.sensor is Sensor.GNSS:
            if rec.fix_type < GnssFixType.FIX_3D:
                raise _Reject(Reason.FLAG_DOWN, f"fix type {rec.fix_type.name}")
            h_acc, v_acc, _ = _gnss_accuracy(rec)
            if not (h_acc > 0.0 and v_acc > 0.0):
                raise _Reject(Reason.BAD_VALUE, "non-positive reported position accuracy")
            z = self.frame.geodetic_to_ned(rec.lat_deg, rec.lon_deg, rec.height_m)
            if not (np.isfinite(z).all() and np.linalg.norm(z) <= MAX_RANGE_M):
                raise _Reject(Reason.BAD_VALUE, f"fix {np.linalg.norm(z):.0f} m from the runway")
            acc2 = np.array([h_acc ** 2, h_acc ** 2, v_acc ** 2])
            frac = self.options.gnss_bias_fraction
            if not x.gnss_bias_active:
                if self._gnss_bias_var is None:
                    self._gnss_bias_var = frac * acc2
                x.P[GB, :] = 0.0
                x.P[:, GB] = 0.0
                x.P[GB, GB] = np.diag(self._gnss_bias_var)
                x.gnss_bias_active = True
            h, J = gnss_position_model(x.R_BtoN, x.p_BinN_m, self.p_AinB_m)
            H = _pose_rows(J)
            H[:, GB] = np.eye(3)
            Rm = np.diag((1.0 - frac) * acc2)
            y = z - (h + x.b_gnss_inN_m)
        elif m.sensor is Sensor.GNSS_VELOCITY:
            if rec.fix_type < GnssFixType.FIX_3D:
                raise _Reject(Reason.FLAG_DOWN, f"fix type {rec.fix_type.name}")
            vel_acc = _gnss_accuracy(rec)[2]
            if not vel_acc > 0.0:
                raise _Reject(Reason.BAD_VALUE, "non-positive reported velocity accuracy")
            omega = self._imu[k].omega_BinB_radps - x.b_gyro_radps
            h, J_X, J_V = gnss_velocity_model(x.R_BtoN, x.v_BinN_mps, omega, self.p_AinB_m)
            H = _pose_rows(J_X)
            H[:, VE] = J_V
            Rm = np.eye(3) * vel_acc ** 2
            y = rec.v_inN_mps - h
        elif m.sensor is Sensor.BARO:
            if self.qnh_hpa is None:
                raise _Reject(Reason.NO_GEOMETRY, "no reference QNH in the metadata")
            try:
                z = baro_altitude_above_origin_m(rec.pressure_pa, self.qnh_hpa, self.baro_dT_k,
                                                 self.elevation_m)
            except ValueError as exc:
                raise _Reject(Reason.BAD_VALUE, str(exc)) from None
            h, J_X, J_Z = baro_model(x.R_BtoN, x.p_BinN_m, x.b_baro_m)
            H = _pose_rows(J_X)
            H[:, BZ] = J_Z
            Rm = np.array([[fo.baro_sigma_m ** 2]])
            y = np.array([z - h])
        elif m.sensor in (Sensor.LOCALIZER, Sensor.GLIDESLOPE):
            ils = self.runway.ils
            if ils is None:
                raise _Reject(Reason.NO_GEOMETRY, "the runway has no ILS")
            loc = m.sensor is Sensor.LOCALIZER
            valid, ddm = (rec.loc_valid, rec.loc_ddm) if loc else (rec.gs_valid, rec.gs_ddm)
            if not valid:
                raise _Reject(Reason.FLAG_DOWN, "beam flag down")
            if not math.isfinite(ddm) or abs(ddm) >= DDM_SATURATION:
                raise _Reject(Reason.BAD_VALUE, f"DDM {ddm} not finite or saturated")
            model = localizer_model if loc else glideslope_model
            h, J = model(ils, self.R_NtoR, x.R_BtoN, x.p_BinN_m, self.p_IinB_m)
            H = _pose_rows(J)
            beam = 0 if loc else 1
            H[0, 19 + beam] = 1.0
            sigma = fo.loc_sigma_ddm if loc else fo.gs_sigma_ddm
            Rm = np.array([[(1.0 - self.options.ils_bias_fraction) * sigma ** 2]])
            y = np.array([ddm - (h + x.b_ils_ddm[beam])])
        else:  # vision
            T_CtoB = self._T_CtoB.get(rec.camera)
            if T_CtoB is None:
                raise _Reject(Reason.UNKNOWN_CAMERA, f"no camera model named {rec.camera!r}")
            try:
                if fo.vision_coupling is VisionCoupling.POSE:
                    Rm = check_covariance(rec.cov_pose, "VisionFix.cov_pose")
                    T_meas = gtsam.Pose3(gtsam.Rot3(R_from_quat_wxyz(rec.q_CtoR_wxyz)),
                                         rec.p_CinR_m)
                    e, J = vision_pose_residual(x.pose, T_CtoB, self.R_NtoR, T_meas)
                    y = -e
                else:
                    Rm = check_covariance(rec.cov_key, "VisionFix.cov_key")
                    cam = self.cameras[rec.camera]
                    h, J = key_features_model(
                        cam.intrinsics.K, x.R_BtoN, x.p_BinN_m, cam.extrinsics.R_BtoC,
                        np.asarray(cam.extrinsics.p_CinB_m), self.R_NtoR,
                        self.runway.marker.key_points_inR_m())
                    y = rec.uv_key_px.ravel() - h
            except ValueError as exc:  # singular covariance, PointBehindCameraError
                raise _Reject(Reason.BAD_VALUE, str(exc)) from None
            H = _pose_rows(J)
        if not np.isfinite(y).all():
            raise _Reject(Reason.BAD_VALUE, "measurement not finite")
        return y, H, Rm

    # --- initialisation ------------------------------------------------------------------------
    def _try_start(self, record: Record) -> Record | None:
        """Start the filter from a measurement when possible (see the class docstring); returns
        the record that gave the start pose, or None.

        A vision fix gives the pose; its velocity comes from a GNSS fix within
        ``init_velocity_from_gnss_s`` or from the difference with the previous vision fix. A
        GNSS fix with no vision fix seen gives position and velocity, the attitude coming from
        accelerometer levelling (roll, pitch) and the ground track (yaw).
        """
        if self._initial is not None or not self._imu_t:
            return None
        if not self._imu_t[0] <= record.t_ns <= self._imu_t[-1]:
            return None
        fo = self.options.fusion
        window = self.options.init_velocity_from_gnss_s * NS
        if isinstance(record, GnssFix) and record.fix_type >= GnssFixType.FIX_3D and fo.gnss.enabled:
            self._recent_gnss = (self._recent_gnss + [record])[-5:]
        vision_ok = (isinstance(record, VisionFix) and record.camera in self._T_CtoB
                     and fo.vision.enabled)
        previous = self._last_vision
        if vision_ok:
            self._last_vision = record
        fix = self._last_vision
        if fix is not None and fix.t_ns < self._imu_t[0]:
            fix = self._last_vision = None
        x = None
        if fix is not None:
            X = self._body_pose_from_vision(fix)
            p = np.asarray(X.translation())
            gnss = [f for f in self._recent_gnss if abs(f.t_ns - fix.t_ns) <= window]
            if gnss:
                v = np.asarray(gnss[-1].v_inN_mps, dtype=float)
            elif vision_ok and previous is not None and previous.t_ns < fix.t_ns:
                p_prev = np.asarray(self._body_pose_from_vision(previous).translation())
                v = (p - p_prev) / ((fix.t_ns - previous.t_ns) / NS)
            else:
                return None
            P = self._bias_prior()
            Ad = self._T_CtoB[fix.camera].AdjointMap()  # xi_B = Ad(T_CtoB) xi_C
            P[:6, :6] = Ad @ check_covariance(fix.cov_pose, "VisionFix.cov_pose") @ Ad.T
            P[VE, VE] = np.eye(3) * fo.init_velocity_sigma_mps ** 2
            x = EkfState(fix.t_ns, X.rotation().matrix(), p, v, np.zeros(3), np.zeros(3), 0.0, P)
            source = f"vision fix of camera {fix.camera!r} (frame {fix.frame_id})"
            used: Record = fix
        elif isinstance(record, GnssFix) and record in self._recent_gnss:
            k = bisect.bisect_right(self._imu_t, record.t_ns) - 1
            f = self._imu[k].f_BinB_mps2
            v = np.asarray(record.v_inN_mps, dtype=float)
            roll = math.atan2(-f[1], -f[2])
            pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
            yaw = math.atan2(v[1], v[0]) if math.hypot(v[0], v[1]) > 3.0 else self.frame.heading_rad
            R = R_from_euler(roll, pitch, yaw)
            p = self.frame.geodetic_to_ned(record.lat_deg, record.lon_deg, record.height_m) \
                - R @ self.p_AinB_m
            P = self._bias_prior()
            tilt, yaw_s = math.radians(fo.init_tilt_sigma_deg), math.radians(fo.init_yaw_sigma_deg)
            # roll/pitch/yaw errors are rotations about N's axes: R = Exp(d_N) R_hat, so the
            # body tangent is d_B = R_hat^T d_N
            P[TH, TH] = R.T @ np.diag([tilt ** 2, tilt ** 2, yaw_s ** 2]) @ R
            sp = max(self.options.init_position_sigma_m, *_gnss_accuracy(record)[:2])
            P[TR, TR] = np.eye(3) * sp ** 2
            P[VE, VE] = np.eye(3) * fo.init_velocity_sigma_mps ** 2
            x = EkfState(record.t_ns, R, p, v, np.zeros(3), np.zeros(3), 0.0, P)
            source = "GNSS fix (attitude from levelling and the ground track)"
            used = record
        if x is None:
            return None
        self._start(x, f"initialised from the {source}")
        self._replay(0)
        return used

    def _body_pose_from_vision(self, fix: VisionFix) -> gtsam.Pose3:
        """``X = T_NtoR^-1 T_CtoR T_CtoB^-1`` of a vision fix."""
        T_CtoR = gtsam.Pose3(gtsam.Rot3(R_from_quat_wxyz(fix.q_CtoR_wxyz)), fix.p_CinR_m)
        T_NtoR = gtsam.Pose3(gtsam.Rot3(self.R_NtoR), np.zeros(3))
        return T_NtoR.inverse().compose(T_CtoR).compose(self._T_CtoB[fix.camera].inverse())

    def _bias_prior(self) -> np.ndarray:
        n = self.imu_noise
        P = np.zeros((N_ERR, N_ERR))
        P[BA, BA] = np.eye(3) * n.accel_bias_prior ** 2
        P[BG, BG] = np.eye(3) * n.gyro_bias_prior ** 2
        P[BZ, BZ] = self.options.fusion.baro_bias_prior_m ** 2
        P[LB, LB] = np.diag(self._ils_bias_var)
        return P

    def _start(self, x: EkfState, message: str) -> None:
        if not np.any(x.P[LB, LB]):
            x.P[LB, LB] = np.diag(self._ils_bias_var)
        self._cps = [x.copy()]
        self._cps_t = [x.t_ns]
        self._state = x.copy()
        self._start_t = x.t_ns
        self._log = [m for m in self._log if m.t_ns >= x.t_ns]
        self._log_keys = [(m.t_ns, m.seq) for m in self._log]
        self._out.append(FilterEvent(x.t_ns, "initialised", message))

    def _trim(self) -> None:
        """Drop history older than ``history_s`` before the newest IMU sample."""
        cutoff = self._imu_t[-1] - self._history_ns
        if self._cps:
            k = bisect.bisect_right(self._cps_t, cutoff) - 1
            if k > 0:
                self._publish_final(self._cps[:k])
                del self._cps[:k]
                del self._cps_t[:k]
            cutoff = self._cps[0].t_ns
        i = bisect.bisect_right(self._imu_t, cutoff) - 1  # keep the sample holding at cutoff
        if i > 0:
            del self._imu[:i]
            del self._imu_t[:i]
        j = bisect.bisect_left(self._log_keys, (cutoff, -1))
        if j > 0:
            del self._log[:j]
            del self._log_keys[:j]

    # --- outputs -------------------------------------------------------------------------------
    def _publish_final(self, checkpoints: list[EkfState]) -> None:
        """A SmoothedState for each checkpoint that is the first at or after a grid multiple."""
        spacing = self.options.fusion.node_spacing_ns
        for c in checkpoints:
            cell = c.t_ns // spacing  # the last grid multiple at or before the checkpoint
            if cell <= self._last_final_cell:
                continue
            self._last_final_cell = cell
            self._out.append(SmoothedState(
                t_ns=c.t_ns, p_BinN_m=c.p_BinN_m.copy(), v_BinN_mps=c.v_BinN_mps.copy(),
                q_BtoN_wxyz=_quat_wxyz(c.R_BtoN), b_acc_mps2=c.b_acc_mps2.copy(),
                b_gyro_radps=c.b_gyro_radps.copy(), b_baro_m=float(c.b_baro_m), grid=True,
                cov_pose=c.P[:6, :6].copy(), cov_vel=c.P[VE, VE].copy(),
            ))

    def _estimate(self) -> StateEstimate:
        x = self._state
        return StateEstimate(
            t_ns=x.t_ns, p_BinN_m=x.p_BinN_m.copy(), v_BinN_mps=x.v_BinN_mps.copy(),
            q_BtoN_wxyz=_quat_wxyz(x.R_BtoN), b_acc_mps2=x.b_acc_mps2.copy(),
            b_gyro_radps=x.b_gyro_radps.copy(), b_baro_m=float(x.b_baro_m), node_t_ns=x.t_ns,
            cov_pose=x.P[:6, :6].copy(), cov_vel=x.P[VE, VE].copy(),
        )

    def _status(self, sensor: Sensor, record: Record, y: np.ndarray, S: np.ndarray, ratio: float,
                fused: bool, reason: Reason | None, detail: str = "",
                arrival: int | None = None) -> None:
        counts = self.counts.setdefault(sensor.value, {"fused": 0, "rejected": {}})
        if fused:
            counts["fused"] += 1
        else:
            counts["rejected"][reason.value] = counts["rejected"].get(reason.value, 0) + 1
        self._out.append(AidStatus(
            sensor=sensor.value, t_ns=record.t_ns,
            arrival_t_ns=_arrival(record) if arrival is None else arrival,
            innovation=np.asarray(y, dtype=float).copy(),
            innovation_cov=np.asarray(S, dtype=float).copy(), test_ratio=float(ratio),
            fused=bool(fused), reason="" if fused or reason is None else reason.value,
            detail=detail,
        ))


class _Reject(Exception):
    def __init__(self, reason: Reason, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(detail)


_ZERO3 = np.zeros(3)


def _pose_rows(J: np.ndarray) -> np.ndarray:
    J = np.atleast_2d(J)
    H = np.zeros((J.shape[0], N_ERR))
    H[:, :6] = J
    return H


def _vec3(text: str | None) -> np.ndarray:
    if text is None:
        return np.zeros(3)
    v = np.array([float(s) for s in str(text).split(",")], dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"a lever arm in the metadata must be 3 finite numbers, got {text!r}")
    return v


# --- compiled kernels (numba, ``cache=True``) -------------------------------------------------
# The propagation runs once per IMU sample and again for every sample a delayed measurement's
# replay passes (log171: 26,785 steps for 11,916 samples); the update once per fused aid. In
# numpy each was dozens of small-array operations, each paying the interpreter's cost on a
# 21 x 21 matrix; here each is one call. The formulas are the module docstring's, in the same
# order (``tests/test_ekf.py`` checks both kernels against their numpy formulation).

@numba.njit(cache=True, nogil=True)
def _so3_exp_nb(wx: float, wy: float, wz: float) -> np.ndarray:
    """``datasets.frames.so3_exp`` (Rodrigues; series near zero) of ``(wx, wy, wz)``."""
    K = np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
    K2 = K @ K
    th2 = wx * wx + wy * wy + wz * wz
    E = np.eye(3)
    if th2 < 1e-12:
        return E + K + 0.5 * K2
    th = math.sqrt(th2)
    return E + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / th2) * K2


@numba.njit(cache=True, nogil=True)
def _propagate_nb(P: np.ndarray, R: np.ndarray, p: np.ndarray, v: np.ndarray, b_gnss: np.ndarray,
                  b_ils: np.ndarray, f: np.ndarray, w: np.ndarray, g: np.ndarray, dt: float,
                  q_rate: np.ndarray, gnss_var: np.ndarray, ils_var: np.ndarray,
                  gnss_active: bool, tau_gnss_s: float, tau_ils_s: float) -> None:
    """One strapdown + covariance step of ``dt`` s, in place (module docstring, Propagation).

    ``f``, ``w``: the bias-corrected specific force and rate held over the step; ``q_rate``
    (16): the white and random-walk noise powers per second of the first 16 error states."""
    a = R @ f + g
    # the navigation block (15 states); baro, GNSS and ILS errors are decoupled in A
    A = np.zeros((15, 15))
    Sw = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    Sf = np.array([[0.0, -f[2], f[1]], [f[2], 0.0, -f[0]], [-f[1], f[0], 0.0]])
    RSf = R @ Sf
    for i in range(3):
        A[i, 12 + i] = -1.0
        for j in range(3):
            A[i, j] = -Sw[i, j]
            A[3 + i, 3 + j] = -Sw[i, j]
            A[3 + i, 6 + j] = R[j, i]
            A[6 + i, j] = -RSf[i, j]
            A[6 + i, 9 + j] = -R[i, j]
    Ad = A * dt
    Phi = np.eye(21)
    Phi[:15, :15] += Ad + 0.5 * (Ad @ Ad)
    phi_g = math.exp(-dt / tau_gnss_s)
    phi_l = math.exp(-dt / tau_ils_s)
    q = np.zeros(21)
    for i in range(16):
        q[i] = q_rate[i] * dt
    for i in range(3):
        Phi[16 + i, 16 + i] = phi_g
        if gnss_active:
            q[16 + i] = gnss_var[i] * (1.0 - phi_g * phi_g)
    for i in range(2):
        Phi[19 + i, 19 + i] = phi_l
        q[19 + i] = ils_var[i] * (1.0 - phi_l * phi_l)
    Pn = Phi @ P @ Phi.T
    for i in range(21):
        Pn[i, i] += q[i]
    for i in range(21):
        for j in range(21):
            P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
    E = _so3_exp_nb(w[0] * dt, w[1] * dt, w[2] * dt)
    Rn = R @ E
    for i in range(3):
        p[i] = p[i] + v[i] * dt + 0.5 * a[i] * dt * dt
        v[i] = v[i] + a[i] * dt
        b_gnss[i] = b_gnss[i] * phi_g
        for j in range(3):
            R[i, j] = Rn[i, j]
    for i in range(2):
        b_ils[i] = b_ils[i] * phi_l


@numba.njit(cache=True, nogil=True)
def _innovation_nb(P: np.ndarray, H: np.ndarray, Rm: np.ndarray,
                   y: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """``(S, NIS, regular)``: ``S = H P H^T + R`` symmetrised and ``y^T S^-1 y``. As numpy's
    ``solve`` does, an ``S`` that is not finite gives a NaN NIS (the gate then refuses it) and a
    singular one ``regular = False``."""
    S0 = H @ P @ H.T + Rm
    S = 0.5 * (S0 + S0.T)
    if not np.all(np.isfinite(S)):
        return S, np.nan, True
    try:
        S_inv_y = np.linalg.solve(S, y)
    except Exception:  # numba's LinAlgError: singular to machine precision
        return S, np.nan, False
    return S, float(np.dot(y, S_inv_y)), True


@numba.njit(cache=True, nogil=True)
def _update_nb(P: np.ndarray, H: np.ndarray, Rm: np.ndarray, S: np.ndarray, y: np.ndarray,
               R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joseph-form update of ``P`` and the error-state reset, in place (module docstring,
    Update); the attitude ``R`` is corrected in place too. Returns the correction ``dx`` (21)
    and the position correction in N, ``R_old dx[TR]``, which the caller adds to the rest of
    the nominal state."""
    K = np.ascontiguousarray(np.linalg.solve(S, H @ P).T)  # P H^T S^-1 (S symmetric)
    dx = K @ y
    I_KH = np.eye(21) - K @ H
    Pj = I_KH @ P @ I_KH.T + K @ Rm @ K.T
    Ps = 0.5 * (Pj + Pj.T)
    # error-state reset: the errors are re-expressed at the corrected nominal state,
    # dtheta+ = Jr(dtheta_hat) (dtheta - dtheta_hat), dt+ = Exp(-dtheta_hat) (dt - dt_hat)
    G = np.eye(21)
    d0, d1, d2 = dx[0], dx[1], dx[2]
    Sd = np.array([[0.0, -d2, d1], [d2, 0.0, -d0], [-d1, d0, 0.0]])
    G[:3, :3] = np.eye(3) - 0.5 * Sd
    G[3:6, 3:6] = _so3_exp_nb(-d0, -d1, -d2)
    Pr = G @ Ps @ G.T
    for i in range(21):
        for j in range(21):
            P[i, j] = Pr[i, j]
    dp_inN = R @ dx[3:6]
    Rn = R @ _so3_exp_nb(d0, d1, d2)
    for i in range(3):
        for j in range(3):
            R[i, j] = Rn[i, j]
    return dx, dp_inN


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    """``datasets.frames.quat_wxyz_from_R`` of one rotation matrix (w >= 0), without scipy's
    per-call overhead: Markley's method as scipy's ``Rotation.from_matrix`` (the largest of the
    trace and the diagonal picks the formula), for the orthogonal matrices the filter keeps."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R.tolist()
    tr = m00 + m11 + m22
    best = max(m00, m11, m22, tr)
    if best == m00:
        x, y, z, w = 1.0 - tr + 2.0 * m00, m10 + m01, m20 + m02, m21 - m12
    elif best == m11:
        x, y, z, w = m01 + m10, 1.0 - tr + 2.0 * m11, m21 + m12, m02 - m20
    elif best == m22:
        x, y, z, w = m02 + m20, m12 + m21, 1.0 - tr + 2.0 * m22, m10 - m01
    else:
        x, y, z, w = m21 - m12, m02 - m20, m10 - m01, 1.0 + tr
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return np.array([w / n, x / n, y / n, z / n])


_warm = False


def warm_up() -> None:
    """Load (or compile) the kernels now, with the argument types the filter passes: numba
    loads a kernel's cached machine code at its first call (0.2-0.4 s; a compile, about 10 s,
    when the cache is missing or stale), which would otherwise fall on the first IMU sample
    after the start. Called once per process by :class:`EkfFilter`'s constructor."""
    global _warm
    if _warm:
        return
    P, R, z3, z2 = np.eye(N_ERR), np.eye(3), np.zeros(3), np.zeros(2)
    _propagate_nb(P, R, z3.copy(), z3.copy(), z3.copy(), z2.copy(), z3, z3, z3, 0.01,
                  np.zeros(16), z3, z2, True, 120.0, 30.0)
    H = np.zeros((1, N_ERR))
    H[0, 0] = 1.0
    _innovation_nb(P, H, np.eye(1), np.zeros(1))
    _update_nb(P, H, np.eye(1), np.eye(1) * 2.0, np.zeros(1), R)
    _warm = True
