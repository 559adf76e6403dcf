"""Options of the fusion subsystem: one frozen dataclass, a documented default on every field.

``FusionOptions()`` is the default filter; :func:`load_fusion_options` reads the same fields from
a TOML file (``runwaynav replay --config fusion.toml``), for example::

    lag_s = 2.0                 # fixed-lag window of the smoother, s
    node_spacing_s = 0.2        # a state node at least this often (plus one per measurement)
    vision_coupling = "pose"    # or "key-features"

    [gnss]
    gate_sigma = 5.0            # innovation gate, sigma
    robust = "huber"            # none | huber | cauchy
    robust_threshold = 1.345    # kernel threshold, in whitened units (sigma)

    [imu]
    grade = "industrial"        # default: the grade in the log's metadata

A bad value raises :class:`~datasets.errors.ConfigError` naming the file and the dotted key.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Literal

import pydantic

from datasets import config
from datasets.errors import ConfigError
from datasets.sensors.imu import IMU_GRADES
from datasets.sensors.vision import POSE_ERROR_CORRELATED_FRACTION

NS = 1_000_000_000


class VisionCoupling(enum.Enum):
    """How a vision fix enters the graph."""

    POSE = "pose"  #: the 6D camera pose in R with the detector's covariance (loose coupling)
    KEY_FEATURES = "key-features"  #: the three key image features (tight coupling, seed 000 §2)


#: default ``vision_bias_fraction`` per coupling: the correlated share of the detector's error
#: per whitened component (each conditioned on the ones before it), measured on its fixes over
#: three approaches with their own ground texture and checked on four others (docs/fusion.md,
#: "Vision-error state"). Pose (rot x, y, z, trans x, y, z in C): camera pitch and roll carry
#: it (``datasets.sensors.vision.POSE_ERROR_CORRELATED_FRACTION``, the simulator's default);
#: key features (u_L, v_L, u_R, v_R, u_V, v_V): the right corner's and the vanishing point's v
#: given the others, E[w(t) w(t + 1..3 s)] 0.12-0.16 and 0.30-0.32. The other components are
#: near white. The time constant is ``vision_bias_tau_s`` (10 s).
VISION_BIAS_FRACTION = {
    VisionCoupling.POSE: POSE_ERROR_CORRELATED_FRACTION,
    VisionCoupling.KEY_FEATURES: (0.05, 0.05, 0.05, 0.35, 0.05, 0.55),
}


class Attachment(enum.Enum):
    """How a measurement without a node at its capture time enters the graph."""

    SPLIT = "split"  #: a node of its own, splitting the IMU interval that spans it
    PREDICT = "predict"  #: on the grid node before it, through the IMU increment (fusion.predicted)


class RobustKind(enum.Enum):
    """Robust loss of a sensor's factors (M-estimators of ``gtsam.noiseModel.mEstimator``)."""

    NONE = "none"
    HUBER = "huber"
    CAUCHY = "cauchy"


@dataclass(frozen=True)
class SensorFusion:
    """Per-sensor fusion settings.

    Attributes:
        enabled: fuse this sensor (else every measurement is rejected with reason ``disabled``).
        gate_sigma: innovation gate in standard deviations (PX4 EKF2 / ArduPilot EKF3 style):
            a measurement whose normalised innovation squared exceeds the chi-square quantile
            of the same tail probability as ``gate_sigma`` in one dimension is rejected.
        robust: robust kernel of the factors.
        robust_threshold: kernel threshold in whitened units (Huber 1.345, Cauchy 2.385).
        sigma_scale: multiplies the measurement's standard deviations (1 = as reported).
    """

    enabled: bool = True
    gate_sigma: float = 5.0
    robust: RobustKind = RobustKind.NONE
    robust_threshold: float = 1.345
    sigma_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0.5 <= self.gate_sigma <= 1e3:
            raise ValueError("gate_sigma must be within [0.5, 1000]")
        if not self.robust_threshold > 0 or not self.sigma_scale > 0:
            raise ValueError("robust_threshold and sigma_scale must be > 0")


@dataclass(frozen=True)
class ImuNoise:
    """IMU noise for the preintegration (continuous-time densities, as GTSAM takes them).

    ``None`` fields come from the grade (``datasets.sensors.imu.IMU_GRADES``); ``grade=None`` takes
    the grade named in the log's metadata (``imu_grade``), else ``"tactical"``.

    Attributes:
        grade: IMU grade name.
        accel_noise_density: m/s^2/sqrt(Hz).
        gyro_noise_density: rad/s/sqrt(Hz).
        accel_bias_rw: accelerometer bias random walk, m/s^3/sqrt(Hz); from the grade it is
            ``sqrt(rw^2 + 2 sigma_instability^2 / tau)`` (the Gauss-Markov instability as a walk).
        gyro_bias_rw: gyro bias random walk, rad/s^2/sqrt(Hz), same rule.
        accel_bias_prior: 1-sigma prior of the accelerometer bias, m/s^2 (default: turn-on bias).
        gyro_bias_prior: 1-sigma prior of the gyro bias, rad/s (default: turn-on bias).
        integration_sigma: integration (discretisation) noise density, m/s/sqrt(Hz) (1e-4).
    """

    grade: str | None = None
    accel_noise_density: float | None = None
    gyro_noise_density: float | None = None
    accel_bias_rw: float | None = None
    gyro_bias_rw: float | None = None
    accel_bias_prior: float | None = None
    gyro_bias_prior: float | None = None
    integration_sigma: float = 1e-4

    def __post_init__(self) -> None:
        if self.grade is not None and self.grade not in IMU_GRADES:
            raise ValueError(f"unknown IMU grade {self.grade!r} (known: {', '.join(IMU_GRADES)})")

    def resolved(self, metadata_grade: str | None) -> "ImuNoise":
        """Every ``None`` filled in from the grade."""
        name = self.grade or (metadata_grade if metadata_grade in IMU_GRADES else "tactical")
        g = IMU_GRADES[name]

        def pick(v: float | None, default: float) -> float:
            return float(default if v is None else v)

        rw_a = (g.accel_random_walk ** 2 + 2 * g.accel_bias_instability ** 2 / g.bias_correlation_s) ** 0.5
        rw_g = (g.gyro_random_walk ** 2 + 2 * g.gyro_bias_instability ** 2 / g.bias_correlation_s) ** 0.5
        return ImuNoise(
            grade=name,
            accel_noise_density=pick(self.accel_noise_density, g.accel_noise_density),
            gyro_noise_density=pick(self.gyro_noise_density, g.gyro_noise_density),
            accel_bias_rw=pick(self.accel_bias_rw, rw_a),
            gyro_bias_rw=pick(self.gyro_bias_rw, rw_g),
            accel_bias_prior=pick(self.accel_bias_prior, max(g.accel_turn_on_bias, 1e-4)),
            gyro_bias_prior=pick(self.gyro_bias_prior, max(g.gyro_turn_on_bias, 1e-6)),
            integration_sigma=self.integration_sigma,
        )


@dataclass(frozen=True)
class ImuMonitorOptions:
    """IMU-fault monitoring (:mod:`fusion.imu_monitor`; TOML table ``[imu_monitor]``).

    Attributes:
        enabled: run the checks (default True).
        stuck_samples: this many consecutive bit-identical gyro (or accelerometer) vectors is a
            stuck sensor (default 20: 0.1 s at 200 Hz; a working sensor's noise never repeats
            a float vector exactly); 0 switches the check off. Off anyway for a noiseless
            simulation (metadata ``noise = false``).
        gyro_range_radps, accel_range_mps2: the sensor's measuring range (defaults 34.9 rad/s =
            2000 deg/s and 156.9 m/s^2 = 16 g, the common MEMS ranges).
        saturation_fraction: an axis at or beyond this fraction of the range is saturated
            (default 0.99).
        saturation_samples: this many saturated samples in a row is a fault (default 5).
        max_rate_radps: a rotation rate no aircraft of the approach classes holds (default 3.5
            rad/s, 200 deg/s) ...
        max_specific_force_mps2: ... nor a specific force (default 58.8 m/s^2, 6 g) ...
        implausible_hold_s: ... for longer than this (default 1.0 s).
        recovery_s: a faulty sensor is healthy again after passing every check this long
            (default 2.0 s).
        history_samples: healthy samples kept for the accelerometer's constant-force bridge
            (default 200: 1 s at 200 Hz).
        bridge_gyro_noise_density: gyro noise density while the gyro is bridged by the
            zero-rate model, rad/s/sqrt(Hz) (default 0.05: an approach's attitude wanders by
            ~0.05 rad in 1 s of turbulence).
        bridge_gyro_bias_rw: gyro bias random walk while bridged, rad/s^2/sqrt(Hz) (default 1e-3).
        bridge_accel_noise_density: accelerometer noise density while it is bridged by the
            constant-force model, m/s^2/sqrt(Hz) (default 0.5).
        bridge_accel_bias_rw: accelerometer bias random walk while bridged (default 1e-2).
        bridge_gyro_bias_prior, bridge_accel_bias_prior: bias priors after the consequence
            check declared the IMU faulty (its raw samples still integrated, the bias states
            left free to absorb an offset): defaults 0.5 rad/s and 1.0 m/s^2.
        consequence_window_s: window of the consequence check, s (default 2.0).
        consequence_min_attempts: gated attempts an aid group needs in the window to count
            (default 3).
        consequence_reject_fraction: share of them rejected at the gate (default 0.5). Aids
            fusing well do not veto the trip: baro and ILS do not see a yaw error.
        consequence_min_groups: independent aid groups (GNSS, vision, baro, ILS) rejected
            together that make the IMU the suspect (default 2; 0 switches the check off).
        consequence_limit: re-initialisations by the consequence check within 30 s of one
            another after which the IMU is declared faulty and its noise inflated as for a
            bridge, for the rest of the run (default 2).
    """

    enabled: bool = True
    stuck_samples: int = 20
    gyro_range_radps: float = 34.9
    accel_range_mps2: float = 156.9
    saturation_fraction: float = 0.99
    saturation_samples: int = 5
    max_rate_radps: float = 3.5
    max_specific_force_mps2: float = 58.8
    implausible_hold_s: float = 1.0
    recovery_s: float = 2.0
    history_samples: int = 200
    bridge_gyro_noise_density: float = 0.05
    bridge_gyro_bias_rw: float = 1e-3
    bridge_accel_noise_density: float = 0.5
    bridge_accel_bias_rw: float = 1e-2
    bridge_gyro_bias_prior: float = 0.5
    bridge_accel_bias_prior: float = 1.0
    consequence_window_s: float = 2.0
    consequence_min_attempts: int = 3
    consequence_reject_fraction: float = 0.5
    consequence_min_groups: int = 2
    consequence_limit: int = 2

    def __post_init__(self) -> None:
        for name in ("gyro_range_radps", "accel_range_mps2", "saturation_fraction", "max_rate_radps",
                     "max_specific_force_mps2", "implausible_hold_s", "recovery_s",
                     "bridge_gyro_noise_density", "bridge_gyro_bias_rw", "bridge_accel_noise_density",
                     "bridge_accel_bias_rw", "bridge_gyro_bias_prior", "bridge_accel_bias_prior",
                     "consequence_window_s", "consequence_reject_fraction"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"imu_monitor.{name} must be > 0")
        for name in ("stuck_samples", "saturation_samples", "consequence_min_attempts",
                     "consequence_min_groups", "consequence_limit"):
            if not 0 <= getattr(self, name) <= 1_000_000:
                raise ValueError(f"imu_monitor.{name} must be within [0, 1e6]")
        if not 1 <= self.history_samples <= 1_000_000:
            raise ValueError("imu_monitor.history_samples must be within [1, 1e6]")
        if self.saturation_fraction > 1 or self.consequence_reject_fraction > 1:
            raise ValueError("imu_monitor fractions must be <= 1")


@dataclass(frozen=True)
class FusionOptions:
    """Settings of :class:`fusion.filter.NavigationFilter`.

    Attributes:
        lag_s: fixed-lag window, s (2 s: covers the 110 ms GNSS and ~80 ms vision delays with a
            wide margin). A measurement older than the newest node minus ``lag_s`` is rejected
            (``too_old``) and never reaches GTSAM.
        node_spacing_s: a grid node at every multiple of this on the clock (at most this far
            apart); every measurement adds a node at its own capture time.
        update_period_s: the smoother is updated each time the IMU clock crosses a multiple of
            this (the pending nodes and factors go in as one batch).
        max_pending: bound of the buffer of measurements ahead of the IMU.
        max_ahead_s: a measurement more than this ahead of the newest IMU sample is rejected.
        max_imu_gap_s: a larger gap between IMU samples is reported (the sample holds anyway).
        vision_coupling: :class:`VisionCoupling`.
        gnss, gnss_velocity, baro, ils, vision: :class:`SensorFusion` per aiding source.
        baro_attachment, ils_attachment: :class:`Attachment` of the high-rate scalar sensors
            (``predict`` keeps the window at ~20 nodes/s instead of ~55; ``split`` is exact too
            but several times slower).
        gnss_attachment, vision_attachment: the same for GNSS (position and velocity) and vision
            fixes: ``predict`` (GNSS default) writes the fix on its grid anchor, ``split``
            (vision default) gives every fix a node of its own. Predicted vision made the
            lateral p95 within 300 m of ``septfonds-gnss-loss`` 8-30 mm worse (0.039 / 0.059 /
            0.171 m against 0.031 / 0.050 / 0.141 m per bin; ``docs/fusion.md``), so vision
            splits by default. With ``camera_extrinsic_correction`` vision always splits.
        exposure_nodes: every camera exposure announcement makes a node (split vision only),
            so the late fix finds its node; without (default) the fix splits the interval
            itself when it arrives: the same node, made only for frames that have a fix.
        gnss_bias: model the receiver's slowly varying position error as a state per node
            (``G(k)``, Vector3 in N, first-order Gauss-Markov as a random walk
            ``g_b = g_a + w, w ~ N(0, 2 sigma^2 (t_b - t_a) / tau)``); the fix's reported variance
            minus ``sigma^2`` is the white part. Without it the correlated error is fused as
            white noise and the filter is overconfident (NEES far above chi-square).
        gnss_bias_sigma_h_m, gnss_bias_sigma_v_m: 1-sigma of that error, horizontal (per axis)
            and vertical, m (SBAS receiver: 0.5, 0.8).
        gnss_bias_tau_s: its correlation time, s.
        ils_bias: model each ILS beam's slow error as a state per node (``L(k)`` localizer,
            ``E(k)`` glide slope, DDM, Gauss-Markov as a random walk like ``gnss_bias``); the
            rest of ``loc_sigma_ddm`` / ``gs_sigma_ddm`` is white. Needs
            ``ils_attachment = predict``.
        ils_bias_sigma_loc_ddm, ils_bias_sigma_gs_ddm: 1-sigma of those errors, DDM.
        ils_bias_tau_s: their correlation time, s.
        vision_bias: model the detector's slowly varying error (bar heights and corners
            sub-pixel, correlated over seconds) as a state per node and camera (``W(k, j)``,
            ``fusion.graph``): with ``L L^T = P`` the fix's covariance, the fix model is
            ``h(X) + L w`` and the white part ``L (I - diag(rho^2)) L^T``; ``w`` is
            Gauss-Markov of std ``rho_k`` per component (dimensionless: the fix's own sigmas)
            as a random walk ``w_b = w_a + n, n ~ N(0, 2 diag(rho^2) (t_b - t_a) / tau)``. With either vision
            attachment (split: ``w`` of the fix's own node); not used with
            ``camera_extrinsic_correction`` in pose coupling (the mount correction, a
            constant pose error, takes its place there). On by default.
        vision_bias_fraction: ``rho``, the correlated share of the fix's standard deviation
            (``rho^2`` of its variance), in (0, 1): one value for all six components, or six
            (per whitened component, in the order of the fix's covariance: pose ``[rot x, y, z,
            trans x, y, z]`` in C, each conditioned on the ones before it (Cholesky);
            key features ``[u_L, v_L, u_R, v_R, u_V, v_V]``). The white part is then
            ``L (I - diag(rho^2)) L^T``. None (default): the coupling's measured
            :data:`VISION_BIAS_FRACTION`.
        vision_bias_tau_s: its correlation time, s.
        vision_bias_from_first_fix: create camera ``j``'s ``W(k, j)`` only from its first fused
            fix on (the fix's node and every newer one; a late fix before it extends the chain
            back), with the prior the random walk would have reached since the start,
            ``P_0 + 2 diag(rho^2) (t - t_0) / tau``: the same estimate as the state on every
            node from the initialisation (False), with no values before the camera's first fix.
        camera_extrinsic_correction: estimate a correction ``dT`` of each camera's mount as a
            state (``C(j)``, Pose3, right perturbation: ``T_CtoB' = T_CtoB dT``, prior identity),
            kept in the window for the whole run; pose coupling only.
        extrinsic_rotation_sigma_deg, extrinsic_translation_sigma_m: 1-sigma of its prior.
        baro_sigma_m: barometric altitude white noise, m (2.5 Pa ~ 0.21 m at sea level).
        baro_bias_prior_m: 1-sigma prior of the baro bias (QNH error), m.
        baro_bias_rw_m: baro bias random walk, m/sqrt(s).
        baro_correlated_sigma_m, baro_correlation_time_s: a first-order Gauss-Markov part of the
            barometric error (1-sigma, m; time constant, s) that is not a filter state: the
            baro consistency test's null distribution of correlated whitened innovations
            (``fusion.factors.ils.IlsBeamMonitor``, ``fusion.factors.baro``). 0 (default): white,
            as the simulator's barometer; an autopilot's log or link (``imu_grade`` consumer)
            gets the values calibrated on dronekit log171 unless configured
            (``runwaynav.commands.replay.AUTOPILOT_BARO_ERROR``, ``docs/fusion.md``).
        loc_sigma_ddm, gs_sigma_ddm: ILS deviation noise (white + slow error), DDM.
        imu: :class:`ImuNoise`.
        init_tilt_sigma_deg: roll/pitch prior from accelerometer levelling (GNSS start), deg.
        init_yaw_sigma_deg: yaw prior from the GNSS ground track (crab angle unknown), deg.
        init_velocity_sigma_mps: velocity prior when it comes from two position fixes, m/s.
        relinearize_threshold: scale of the per-variable ISAM2 relinearisation thresholds
            (``fusion.graph.relinearize_thresholds``: 1 = pose 0.02 rad / 1 m, ...).
        relinearize_at_start: the first ``relinearizeSkip`` (10) smoother updates after a
            (re)start relinearise every variable (default True). The first estimate can be
            degrees off (the GNSS ground track's yaw: 4.5 deg in the noiseless test), and
            ISAM2's partial check would leave the oldest nodes linearised there until they leave
            the window; with the key-features coupling the noiseless run then stays 3-7 cm off
            for 10 s (docs/fusion.md, "Noiseless"). False: ISAM2's check only.
        marginalise_every_s: the smoother's key timestamps are rounded down to multiples of
            this, so GTSAM marginalises old nodes in blocks once per period instead of at every
            update. 0.5 s: the GTSAM window is then 2.5-3.5 s of nodes instead of 3-4 s with
            1 s. (Chosen when each marginalisation re-eliminated the whole window, GTSAM's
            ``IncrementalFixedLagSmoother``: p99 11-12 ms against 17-20 ms with 1 s; with
            ``fusion.graph.FixedLagIsam2`` a marginalisation re-eliminates nothing, so the block
            only sets the window's length and the marginalisation step's rhythm.)
        covariance_period_s: how often the marginal covariance of the newest node (used by the
            gates) is recomputed, s.
        linearize_once: once the newest marginal is within ``linearize_once_rotation_sigma_deg``
            (each attitude axis) and ``linearize_once_position_sigma_m`` (each axis), every
            Python measurement factor (not the robust ones) is linearised once at the estimate
            and enters GTSAM as a C++ ``LinearContainerFactor`` (``fusion.graph``): fixed-lag
            marginalisation re-linearises the whole window, and the Python callbacks were most
            of its cost. At that point the linearisation error is second order in errors of
            ~1 deg / 1 m (below 1e-3 m in every model of ``fusion.factors``); marginalisation
            fixes the linearisation of every factor anyway once its node leaves the window.
        linearize_once_rotation_sigma_deg, linearize_once_position_sigma_m: those thresholds.
        linearize_from_gate: with ``linearize_once``, the predicted measurements (baro, ILS,
            GNSS; ``fusion.predicted``) are frozen from the Jacobians their innovation gate
            computed at the same estimate (``fusion.graph.SmootherGraph.frozen``: the same
            linear factor, no second evaluation of the models); ``False``: GTSAM linearises
            their Python factors (the reference, and the benchmark's baseline).
        smoothed_covariance_period_s: compute the marginal pose/velocity covariances of the grid
            nodes on multiples of this period as they leave the window (for NEES; ~1 ms per
            node); 0 switches it off.
        imu_monitor: :class:`ImuMonitorOptions` (IMU-fault detection, ``fusion.imu_monitor``).
        ils_stuck_samples, ils_stuck_min_s: an ILS beam whose DDM repeats bit-identically for
            at least this many samples spanning at least this long is stuck (a frozen receiver
            output) and rejected (``stuck_value``) until it changes (defaults 10 samples and
            0.9 s: 1 s at 10 Hz; a live beam's noise never repeats a float exactly); 0 samples
            switches the check off.
        ils_consistency_window: windowed consistency test of each ILS beam: the sum of the
            last this many normalised innovations squared (every attempt with an innovation)
            is tested against chi-square(window) (default 20: 2 s at 10 Hz; 0 switches it off).
            Beam bends and other correlated errors make the innovations non-white long before
            a single one fails the 5-sigma gate.
        ils_consistency_tail: the beam is declared inconsistent (rejected, ``inconsistent``)
            when that sum exceeds the chi-square quantile of this upper tail (default 1e-3) ...
        ils_readmit_tail: ... and readmitted once a whole window since then stays below the
            quantile of this tail (default 0.05).
        gnss_mean_shift_limit: the GNSS receiver's consistency test
            (``fusion.factors.gnss.GnssReceiverMonitor``: the ILS beams' test on each N/E/D
            axis of the velocity's whitened innovations ``z = nu / sqrt(S)``, fused or not,
            run while vision or ILS was fused within ``lag_s``): ``|sum of the last m z| /
            sqrt(m)`` (m = 5, 10, 20 attempts) above this limit, in white-noise sigmas,
            declares the receiver inconsistent: its position and velocity are rejected
            (``inconsistent``) until a window is consistent again. A spoofer's coherent
            pull-off keeps its sign; real receivers' innovations are correlated and outlast
            the white limit of the ILS test (4.5): the default 10 is above the largest on the
            real log171 inside its comparison window (8.09, the vertical velocity at take-off)
            and on 12 nominal 900 m approaches (3.58) (``docs/reliability.md``); 0 switches
            it off.
        gnss_consistency_window: the test's window of attempts (default 20: 4 s at 5 Hz),
            also the readmission window; the windowed NIS test is the ILS beams' one on the
            same scaled innovations (the velocity's variance ``(limit / 4.5)^2`` times the
            reported one).
    """

    lag_s: float = 2.0
    node_spacing_s: float = 0.2
    update_period_s: float = 0.1
    max_pending: int = 512
    max_ahead_s: float = 1.0
    max_imu_gap_s: float = 0.05
    vision_coupling: VisionCoupling = VisionCoupling.POSE
    gnss: SensorFusion = field(default_factory=SensorFusion)
    gnss_velocity: SensorFusion = field(default_factory=SensorFusion)
    baro: SensorFusion = field(default_factory=SensorFusion)
    ils: SensorFusion = field(default_factory=SensorFusion)
    vision: SensorFusion = field(default_factory=SensorFusion)
    baro_attachment: Attachment = Attachment.PREDICT
    ils_attachment: Attachment = Attachment.PREDICT
    gnss_attachment: Attachment = Attachment.PREDICT
    vision_attachment: Attachment = Attachment.SPLIT
    exposure_nodes: bool = False
    gnss_bias: bool = True
    gnss_bias_sigma_h_m: float = 0.5
    gnss_bias_sigma_v_m: float = 0.8
    gnss_bias_tau_s: float = 120.0
    ils_bias: bool = True
    ils_bias_sigma_loc_ddm: float = 0.001
    ils_bias_sigma_gs_ddm: float = 0.0015
    ils_bias_tau_s: float = 30.0
    vision_bias: bool = True
    vision_bias_fraction: float | tuple[float, ...] | None = None
    vision_bias_tau_s: float = 10.0
    vision_bias_from_first_fix: bool = True
    camera_extrinsic_correction: bool = False
    extrinsic_rotation_sigma_deg: float = 1.0
    extrinsic_translation_sigma_m: float = 0.05
    baro_sigma_m: float = 0.25
    baro_bias_prior_m: float = 30.0
    baro_bias_rw_m: float = 0.03
    baro_correlated_sigma_m: float = 0.0
    baro_correlation_time_s: float = 0.0
    loc_sigma_ddm: float = 0.0013
    gs_sigma_ddm: float = 0.0018
    imu: ImuNoise = field(default_factory=ImuNoise)
    init_tilt_sigma_deg: float = 5.0
    init_yaw_sigma_deg: float = 30.0
    init_velocity_sigma_mps: float = 2.0
    relinearize_threshold: float = 0.5
    relinearize_at_start: bool = True
    marginalise_every_s: float = 0.5
    covariance_period_s: float = 2.0
    smoothed_covariance_period_s: float = 1.0
    linearize_once: bool = True
    linearize_once_rotation_sigma_deg: float = 3.0
    linearize_once_position_sigma_m: float = 5.0
    linearize_from_gate: bool = True
    imu_monitor: ImuMonitorOptions = field(default_factory=ImuMonitorOptions)
    ils_stuck_samples: int = 10
    ils_stuck_min_s: float = 0.9
    ils_consistency_window: int = 20
    ils_consistency_tail: float = 1e-3
    ils_readmit_tail: float = 0.05
    gnss_mean_shift_limit: float = 10.0
    gnss_consistency_window: int = 20

    def __post_init__(self) -> None:
        if not 0.2 <= self.lag_s <= 60.0:
            raise ValueError("lag_s must be within [0.2, 60] s")
        if not 0.005 <= self.node_spacing_s <= self.lag_s / 2:
            raise ValueError("node_spacing_s must be within [0.005 s, lag_s / 2]")
        if not 0.001 <= self.update_period_s <= self.lag_s / 4:
            raise ValueError("update_period_s must be within [0.001 s, lag_s / 4]")
        rho = self.vision_bias_fraction  # None stays None (the coupling's default, even after replace())
        if rho is None:
            rho = VISION_BIAS_FRACTION[self.vision_coupling]
        elif not isinstance(rho, (int, float)):
            rho = tuple(float(r) for r in rho)
            object.__setattr__(self, "vision_bias_fraction", rho)
            if len(rho) != 6:
                raise ValueError(f"vision_bias_fraction must be one value or six, got {len(rho)}")
        if not all(0.0 < r < 1.0 for r in (rho if isinstance(rho, tuple) else (float(rho),))):
            raise ValueError("vision_bias_fraction must be within (0, 1)")
        if self.smoothed_covariance_period_s < 0:
            raise ValueError("smoothed_covariance_period_s must be >= 0")
        if not 1 <= self.max_pending <= 1_000_000:
            raise ValueError("max_pending must be within [1, 1e6]")
        for name in ("max_ahead_s", "max_imu_gap_s", "baro_sigma_m", "gnss_bias_sigma_h_m",
                     "gnss_bias_sigma_v_m", "gnss_bias_tau_s", "vision_bias_tau_s", "ils_bias_sigma_loc_ddm",
                     "ils_bias_sigma_gs_ddm", "ils_bias_tau_s", "extrinsic_rotation_sigma_deg",
                     "extrinsic_translation_sigma_m", "baro_bias_prior_m",
                     "baro_bias_rw_m", "loc_sigma_ddm", "gs_sigma_ddm", "init_tilt_sigma_deg",
                     "init_yaw_sigma_deg", "init_velocity_sigma_mps", "relinearize_threshold",
                     "marginalise_every_s", "linearize_once_rotation_sigma_deg",
                     "linearize_once_position_sigma_m", "covariance_period_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if not (0 <= self.baro_correlated_sigma_m <= 100
                and 0 <= self.baro_correlation_time_s <= 1e4):
            raise ValueError("baro_correlated_sigma_m must be within [0, 100] m and "
                             "baro_correlation_time_s within [0, 1e4] s")
        if self.baro_correlated_sigma_m > 0 and not self.baro_correlation_time_s > 0:
            raise ValueError("baro_correlated_sigma_m > 0 needs baro_correlation_time_s > 0")
        if not (0 <= self.ils_stuck_samples <= 100_000 and 0 <= self.ils_consistency_window <= 100_000):
            raise ValueError("ils_stuck_samples and ils_consistency_window must be within [0, 1e5]")
        if not self.ils_stuck_min_s >= 0:
            raise ValueError("ils_stuck_min_s must be >= 0")
        if not (0 < self.ils_consistency_tail < self.ils_readmit_tail < 1):
            raise ValueError("need 0 < ils_consistency_tail < ils_readmit_tail < 1")
        if not (self.gnss_mean_shift_limit == 0 or 1.0 <= self.gnss_mean_shift_limit <= 1e3):
            raise ValueError("gnss_mean_shift_limit must be 0 (off) or within [1, 1e3] sigmas")
        if not 0 <= self.gnss_consistency_window <= 100_000:
            raise ValueError("gnss_consistency_window must be within [0, 1e5]")

    @property
    def gnss_bias_sigma_m(self) -> "np.ndarray":
        """(h, h, v) 1-sigma of the GNSS bias state, m."""
        import numpy as np
        return np.array([self.gnss_bias_sigma_h_m] * 2 + [self.gnss_bias_sigma_v_m])

    @property
    def ils_bias_states(self) -> bool:
        """ILS beam-error states are in the graph (``ils_bias`` with predicted attachment)."""
        return self.ils_bias and self.ils_attachment is Attachment.PREDICT

    @property
    def vision_predicted(self) -> bool:
        """Vision fixes attach to their grid anchor (``vision_attachment = predict`` without
        ``camera_extrinsic_correction``); camera exposures then make no node."""
        return (self.vision_attachment is Attachment.PREDICT
                and not (self.camera_extrinsic_correction
                         and self.vision_coupling is VisionCoupling.POSE))

    @property
    def vision_bias_rho(self) -> "np.ndarray":
        """``vision_bias_fraction`` as six values (whitened fix components; None: the
        coupling's default :data:`VISION_BIAS_FRACTION`)."""
        import numpy as np
        rho = self.vision_bias_fraction
        if rho is None:
            rho = VISION_BIAS_FRACTION[self.vision_coupling]
        return np.broadcast_to(np.asarray(rho, float), (6,)).copy()

    @property
    def vision_bias_states(self) -> bool:
        """Vision-error states are in the graph (``vision_bias``, unless the camera-mount
        correction of the pose coupling takes its place)."""
        return self.vision_bias and not (self.camera_extrinsic_correction
                                         and self.vision_coupling is VisionCoupling.POSE)

    @property
    def lag_ns(self) -> int:
        return int(round(self.lag_s * NS))

    @property
    def node_spacing_ns(self) -> int:
        return int(round(self.node_spacing_s * NS))

    @property
    def update_period_ns(self) -> int:
        return int(round(self.update_period_s * NS))

    @property
    def smoother_lag_s(self) -> float:
        """Lag given to GTSAM: ``lag_s`` plus the marginalisation block, one update period and
        one node spacing (+0.05 s), so a node the timeline still accepts measurements on is never
        marginalised in the same update that removes or adds a factor on it."""
        return (self.lag_s + self.marginalise_every_s + self.update_period_s + self.node_spacing_s
                + 0.05)

    def with_coupling(self, coupling: VisionCoupling) -> "FusionOptions":
        return replace(self, vision_coupling=coupling)


# --------------------------------------------------------------------------------------------
# TOML
# --------------------------------------------------------------------------------------------

Pos = pydantic.confloat(gt=0, allow_inf_nan=False)


class _Sensor(config.Schema):
    enabled: bool = True
    gate_sigma: float = pydantic.Field(5.0, ge=0.5, le=1000, allow_inf_nan=False)
    robust: Literal["none", "huber", "cauchy"] = "none"
    robust_threshold: float = pydantic.Field(1.345, gt=0, le=100, allow_inf_nan=False)
    sigma_scale: float = pydantic.Field(1.0, gt=0, le=1000, allow_inf_nan=False)


class _Imu(config.Schema):
    grade: Literal[tuple(IMU_GRADES)] | None = None  # type: ignore[valid-type]
    accel_noise_density: Pos | None = None  # type: ignore[valid-type]
    gyro_noise_density: Pos | None = None  # type: ignore[valid-type]
    accel_bias_rw: Pos | None = None  # type: ignore[valid-type]
    gyro_bias_rw: Pos | None = None  # type: ignore[valid-type]
    accel_bias_prior: Pos | None = None  # type: ignore[valid-type]
    gyro_bias_prior: Pos | None = None  # type: ignore[valid-type]
    integration_sigma: float = pydantic.Field(1e-4, gt=0, le=1, allow_inf_nan=False)


class _ImuMonitor(config.Schema):
    enabled: bool = True
    stuck_samples: int = pydantic.Field(20, ge=0, le=1_000_000)
    gyro_range_radps: Pos = 34.9  # type: ignore[valid-type]
    accel_range_mps2: Pos = 156.9  # type: ignore[valid-type]
    saturation_fraction: float = pydantic.Field(0.99, gt=0, le=1, allow_inf_nan=False)
    saturation_samples: int = pydantic.Field(5, ge=0, le=1_000_000)
    max_rate_radps: Pos = 3.5  # type: ignore[valid-type]
    max_specific_force_mps2: Pos = 58.8  # type: ignore[valid-type]
    implausible_hold_s: Pos = 1.0  # type: ignore[valid-type]
    recovery_s: Pos = 2.0  # type: ignore[valid-type]
    history_samples: int = pydantic.Field(200, ge=1, le=1_000_000)
    bridge_gyro_noise_density: Pos = 0.05  # type: ignore[valid-type]
    bridge_gyro_bias_rw: Pos = 1e-3  # type: ignore[valid-type]
    bridge_accel_noise_density: Pos = 0.5  # type: ignore[valid-type]
    bridge_accel_bias_rw: Pos = 1e-2  # type: ignore[valid-type]
    bridge_gyro_bias_prior: Pos = 0.5  # type: ignore[valid-type]
    bridge_accel_bias_prior: Pos = 1.0  # type: ignore[valid-type]
    consequence_window_s: Pos = 2.0  # type: ignore[valid-type]
    consequence_min_attempts: int = pydantic.Field(3, ge=0, le=1_000_000)
    consequence_reject_fraction: float = pydantic.Field(0.5, gt=0, le=1, allow_inf_nan=False)
    consequence_min_groups: int = pydantic.Field(2, ge=0, le=1_000_000)
    consequence_limit: int = pydantic.Field(2, ge=0, le=1_000_000)


class _Fusion(config.Schema):
    lag_s: float = pydantic.Field(2.0, ge=0.2, le=60, allow_inf_nan=False)
    node_spacing_s: float = pydantic.Field(0.2, ge=0.005, le=30, allow_inf_nan=False)
    update_period_s: float = pydantic.Field(0.1, ge=0.001, le=15, allow_inf_nan=False)
    max_pending: int = pydantic.Field(512, ge=1, le=1_000_000)
    max_ahead_s: float = pydantic.Field(1.0, gt=0, le=60, allow_inf_nan=False)
    max_imu_gap_s: float = pydantic.Field(0.05, gt=0, le=10, allow_inf_nan=False)
    vision_coupling: Literal["pose", "key-features"] = "pose"
    gnss: _Sensor = _Sensor()
    gnss_velocity: _Sensor = _Sensor()
    baro: _Sensor = _Sensor()
    ils: _Sensor = _Sensor()
    vision: _Sensor = _Sensor()
    baro_attachment: Literal["split", "predict"] = "predict"
    ils_attachment: Literal["split", "predict"] = "predict"
    gnss_attachment: Literal["split", "predict"] = "predict"
    vision_attachment: Literal["split", "predict"] = "split"
    exposure_nodes: bool = False
    gnss_bias: bool = True
    gnss_bias_sigma_h_m: float = pydantic.Field(0.5, gt=0, le=1000, allow_inf_nan=False)
    gnss_bias_sigma_v_m: float = pydantic.Field(0.8, gt=0, le=1000, allow_inf_nan=False)
    gnss_bias_tau_s: float = pydantic.Field(120.0, gt=0, le=1e6, allow_inf_nan=False)
    ils_bias: bool = True
    ils_bias_sigma_loc_ddm: float = pydantic.Field(0.001, gt=0, le=1, allow_inf_nan=False)
    ils_bias_sigma_gs_ddm: float = pydantic.Field(0.0015, gt=0, le=1, allow_inf_nan=False)
    ils_bias_tau_s: float = pydantic.Field(30.0, gt=0, le=1e6, allow_inf_nan=False)
    vision_bias: bool = True
    vision_bias_fraction: (Annotated[float, pydantic.Field(gt=0, lt=1, allow_inf_nan=False)]
                           | Annotated[list[Annotated[float, pydantic.Field(gt=0, lt=1, allow_inf_nan=False)]],
                                       pydantic.Field(min_length=6, max_length=6)] | None) = None
    vision_bias_tau_s: float = pydantic.Field(10.0, gt=0, le=1e6, allow_inf_nan=False)
    vision_bias_from_first_fix: bool = True
    camera_extrinsic_correction: bool = False
    extrinsic_rotation_sigma_deg: float = pydantic.Field(1.0, gt=0, le=90, allow_inf_nan=False)
    extrinsic_translation_sigma_m: float = pydantic.Field(0.05, gt=0, le=10, allow_inf_nan=False)
    baro_sigma_m: float = pydantic.Field(0.25, gt=0, le=100, allow_inf_nan=False)
    baro_bias_prior_m: float = pydantic.Field(30.0, gt=0, le=1e4, allow_inf_nan=False)
    baro_bias_rw_m: float = pydantic.Field(0.03, gt=0, le=100, allow_inf_nan=False)
    baro_correlated_sigma_m: float = pydantic.Field(0.0, ge=0, le=100, allow_inf_nan=False)
    baro_correlation_time_s: float = pydantic.Field(0.0, ge=0, le=1e4, allow_inf_nan=False)
    loc_sigma_ddm: float = pydantic.Field(0.0013, gt=0, le=1, allow_inf_nan=False)
    gs_sigma_ddm: float = pydantic.Field(0.0018, gt=0, le=1, allow_inf_nan=False)
    imu: _Imu = _Imu()
    init_tilt_sigma_deg: float = pydantic.Field(5.0, gt=0, le=90, allow_inf_nan=False)
    init_yaw_sigma_deg: float = pydantic.Field(30.0, gt=0, le=180, allow_inf_nan=False)
    init_velocity_sigma_mps: float = pydantic.Field(2.0, gt=0, le=100, allow_inf_nan=False)
    relinearize_threshold: float = pydantic.Field(0.5, gt=0, le=100, allow_inf_nan=False)
    relinearize_at_start: bool = True
    marginalise_every_s: float = pydantic.Field(0.5, gt=0, le=60, allow_inf_nan=False)
    covariance_period_s: float = pydantic.Field(2.0, gt=0, le=3600, allow_inf_nan=False)
    smoothed_covariance_period_s: float = pydantic.Field(1.0, ge=0, le=3600, allow_inf_nan=False)
    linearize_once: bool = True
    linearize_once_rotation_sigma_deg: float = pydantic.Field(3.0, gt=0, le=180, allow_inf_nan=False)
    linearize_once_position_sigma_m: float = pydantic.Field(5.0, gt=0, le=1e4, allow_inf_nan=False)
    linearize_from_gate: bool = True
    imu_monitor: _ImuMonitor = _ImuMonitor()
    ils_stuck_samples: int = pydantic.Field(10, ge=0, le=100_000)
    ils_stuck_min_s: float = pydantic.Field(0.9, ge=0, le=3600, allow_inf_nan=False)
    ils_consistency_window: int = pydantic.Field(20, ge=0, le=100_000)
    ils_consistency_tail: float = pydantic.Field(1e-3, gt=0, lt=1, allow_inf_nan=False)
    ils_readmit_tail: float = pydantic.Field(0.05, gt=0, lt=1, allow_inf_nan=False)
    gnss_mean_shift_limit: float = pydantic.Field(10.0, ge=0, le=1e3, allow_inf_nan=False)
    gnss_consistency_window: int = pydantic.Field(20, ge=0, le=100_000)


def _sensor(s: _Sensor) -> SensorFusion:
    return SensorFusion(s.enabled, s.gate_sigma, RobustKind(s.robust), s.robust_threshold,
                        s.sigma_scale)


def load_fusion_options(path: str | Path) -> FusionOptions:
    """Read :class:`FusionOptions` from a TOML file (every key optional).

    Raises:
        ConfigError: unreadable file, invalid TOML, unknown key or bad value (file and key named).
    """
    source, s = config.load("fusion", _Fusion, path)
    try:
        return FusionOptions(
            lag_s=s.lag_s, node_spacing_s=s.node_spacing_s, update_period_s=s.update_period_s,
            max_pending=s.max_pending, max_ahead_s=s.max_ahead_s, max_imu_gap_s=s.max_imu_gap_s,
            vision_coupling=VisionCoupling(s.vision_coupling),
            gnss=_sensor(s.gnss), gnss_velocity=_sensor(s.gnss_velocity), baro=_sensor(s.baro),
            ils=_sensor(s.ils), vision=_sensor(s.vision),
            baro_attachment=Attachment(s.baro_attachment), ils_attachment=Attachment(s.ils_attachment),
            gnss_attachment=Attachment(s.gnss_attachment),
            vision_attachment=Attachment(s.vision_attachment), exposure_nodes=s.exposure_nodes,
            gnss_bias=s.gnss_bias, gnss_bias_sigma_h_m=s.gnss_bias_sigma_h_m,
            gnss_bias_sigma_v_m=s.gnss_bias_sigma_v_m, gnss_bias_tau_s=s.gnss_bias_tau_s,
            ils_bias=s.ils_bias, ils_bias_sigma_loc_ddm=s.ils_bias_sigma_loc_ddm,
            ils_bias_sigma_gs_ddm=s.ils_bias_sigma_gs_ddm, ils_bias_tau_s=s.ils_bias_tau_s,
            vision_bias=s.vision_bias, vision_bias_fraction=s.vision_bias_fraction,
            vision_bias_tau_s=s.vision_bias_tau_s, vision_bias_from_first_fix=s.vision_bias_from_first_fix,
            camera_extrinsic_correction=s.camera_extrinsic_correction,
            extrinsic_rotation_sigma_deg=s.extrinsic_rotation_sigma_deg,
            extrinsic_translation_sigma_m=s.extrinsic_translation_sigma_m,
            baro_sigma_m=s.baro_sigma_m, baro_bias_prior_m=s.baro_bias_prior_m,
            baro_bias_rw_m=s.baro_bias_rw_m, baro_correlated_sigma_m=s.baro_correlated_sigma_m,
            baro_correlation_time_s=s.baro_correlation_time_s, loc_sigma_ddm=s.loc_sigma_ddm,
            gs_sigma_ddm=s.gs_sigma_ddm, imu=ImuNoise(**s.imu.model_dump()),
            init_tilt_sigma_deg=s.init_tilt_sigma_deg, init_yaw_sigma_deg=s.init_yaw_sigma_deg,
            init_velocity_sigma_mps=s.init_velocity_sigma_mps,
            relinearize_threshold=s.relinearize_threshold,
            relinearize_at_start=s.relinearize_at_start, marginalise_every_s=s.marginalise_every_s,
            covariance_period_s=s.covariance_period_s,
            smoothed_covariance_period_s=s.smoothed_covariance_period_s,
            linearize_once=s.linearize_once,
            linearize_once_rotation_sigma_deg=s.linearize_once_rotation_sigma_deg,
            linearize_once_position_sigma_m=s.linearize_once_position_sigma_m,
            linearize_from_gate=s.linearize_from_gate,
            imu_monitor=ImuMonitorOptions(**s.imu_monitor.model_dump()),
            ils_stuck_samples=s.ils_stuck_samples, ils_stuck_min_s=s.ils_stuck_min_s,
            ils_consistency_window=s.ils_consistency_window,
            ils_consistency_tail=s.ils_consistency_tail, ils_readmit_tail=s.ils_readmit_tail,
            gnss_mean_shift_limit=s.gnss_mean_shift_limit,
            gnss_consistency_window=s.gnss_consistency_window,
        )
    except ValueError as exc:  # cross-field checks (node spacing vs lag, ...)
        text = str(exc)
        key = text.split(" ", 1)[0]
        raise ConfigError(source, key, text) from None
