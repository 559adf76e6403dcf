"""MAVLink out: our fused state as standard messages, our own heartbeat, and what was sent.

What ``runwaynav live`` sends (``docs/live.md`` says why these):

* ``ODOMETRY`` (#331) per sent estimate: pose in ``MAV_FRAME_LOCAL_NED`` (frame N: NED at the
  runway origin, or at the site point when no runway is known), attitude ``R_BtoN`` as
  ``q`` (w, x, y, z), velocity and body rates in ``MAV_FRAME_BODY_FRD``, covariances in the
  message's upper-triangle layout (see :func:`odometry_covariances`); ``time_usec`` is the
  estimate's time on the vehicle's clock (the decoder's monotonic timeline);
* ``GLOBAL_POSITION_INT`` (#33) with the same estimate as latitude/longitude, so that a ground
  station shows it without knowing our origin;
* ``ESTIMATOR_STATUS`` (#230) at ``status_hz``: the solution flags, the position accuracies
  (1 sigma from the covariance) and the latest GNSS/baro test ratios;
* ``HEARTBEAT`` (#0) at ``heartbeat_hz`` as ``MAV_TYPE_ONBOARD_CONTROLLER`` with our own system
  and component ids.

Also here, for tests and benchmarks that need real telemetry on a real socket:
:func:`records_to_tlog` writes records (a simulated approach) as a ``.tlog`` of the messages
``datasets.logs.mavlink_log.TelemetryDecoder`` reads back to the same records, and
:func:`play_tlog` streams a ``.tlog`` at its recorded rate (optionally with loss, duplicates,
reordering and bursts) to a pymavlink connection.
"""
from __future__ import annotations

import math
import random
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from datasets.errors import ConfigError, DatasetError
from datasets.records import BaroSample, CameraExposure, GnssFix, ImuSample, Record

#: MAVLink ESTIMATOR_STATUS flag bits (``ESTIMATOR_STATUS_FLAGS``)
EST_ATTITUDE, EST_VEL_HORIZ, EST_VEL_VERT = 1, 2, 4
EST_POS_HORIZ_REL, EST_POS_HORIZ_ABS, EST_POS_VERT_ABS = 8, 16, 32
EST_GPS_GLITCH = 1024
#: MAVLink enum values used (from the common dialect)
MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID = 18, 8
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD = 1, 12
MAV_ESTIMATOR_TYPE_VIO, MAV_ESTIMATOR_TYPE_GPS_INS = 3, 5
MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY = 197
#: messages :class:`StateSender` can send per estimate
STATE_MESSAGES = ("odometry", "global_position_int")
#: the decoder's boot clock must be > 0: simulated times are shifted by this much in a tlog
TLOG_BOOT_OFFSET_NS = 10_000_000_000
#: a tlog written by :func:`records_to_tlog` claims its packets were received from this UNIX time
TLOG_EPOCH_S = 1_750_000_000.0


def _dialect():
    from pymavlink.dialects.v20 import ardupilotmega
    return ardupilotmega


class _Capture:
    """File-like sink for ``MAVLink.send``: keeps the last packet's bytes."""

    def __init__(self) -> None:
        self.buf = b""

    def write(self, buf: bytes) -> None:
        self.buf = bytes(buf)


class Packer:
    """Packs messages as MAVLink 2 with one system/component id and a running sequence number
    (signed when ``signing_key`` is given)."""

    def __init__(self, system_id: int, component_id: int, signing_key: bytes | None = None) -> None:
        mod = _dialect()
        self._sink = _Capture()
        self.mav = mod.MAVLink(self._sink, srcSystem=system_id, srcComponent=component_id)
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 0
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100000)

    def pack(self, msg: Any) -> bytes:
        self.mav.send(msg)
        return self._sink.buf


# --- state -> message fields ---------------------------------------------------------------------
def _upper_triangle(C: np.ndarray) -> list[float]:
    n = C.shape[0]
    return [float(C[i, j]) for i in range(n) for j in range(i, n)]


def _euler_zyx(R: np.ndarray) -> tuple[float, float, float]:
    pitch = math.asin(max(-1.0, min(1.0, -float(R[2, 0]))))
    return math.atan2(float(R[2, 1]), float(R[2, 2])), pitch, math.atan2(float(R[1, 0]), float(R[0, 0]))


def odometry_covariances(R_BtoN: np.ndarray, cov_pose: np.ndarray, cov_vel_inN: np.ndarray,
                         gyro_var_radps2: float) -> tuple[list[float], list[float]]:
    """ODOMETRY ``pose_covariance`` and ``velocity_covariance`` (21 floats each).

    ``cov_pose`` is GTSAM's ``[rotation (body, right perturbation), translation (body)]``; the
    message wants ``(x, y, z, roll, pitch, yaw)`` with x, y, z in N: ``dp_N = R_BtoN dt_B`` and
    ``d(roll, pitch, yaw) = W^-1 dtheta_B`` (``W`` maps ZYX Euler rates to body rates).
    ``cov_vel_inN`` (m/s)^2 in N becomes body FRD: ``R^T P R``; the body-rate block is
    ``gyro_var_radps2 I`` (the gyro's white noise per sample: the rates are the IMU's, minus
    the bias estimate). A covariance that is not finite is sent as NaN in the first element
    ("unknown", per the message definition).
    """
    nan21 = [float("nan")] + [0.0] * 20
    roll, pitch, _ = _euler_zyx(R_BtoN)
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    pose = nan21
    if np.all(np.isfinite(cov_pose)) and abs(cp) > 1e-6:
        W = np.array([[1.0, 0.0, -sp], [0.0, cr, sr * cp], [0.0, -sr, cr * cp]])
        J = np.zeros((6, 6))
        J[0:3, 3:6] = R_BtoN
        J[3:6, 0:3] = np.linalg.inv(W)
        pose = _upper_triangle(J @ cov_pose @ J.T)
    vel = nan21
    if np.all(np.isfinite(cov_vel_inN)):
        C = np.zeros((6, 6))
        C[0:3, 0:3] = R_BtoN.T @ cov_vel_inN @ R_BtoN
        C[3:6, 3:6] = np.eye(3) * gyro_var_radps2
        vel = _upper_triangle(C)
    return pose, vel


@dataclass(frozen=True)
class OutputOptions:
    """What ``runwaynav live`` sends and how often.

    Attributes:
        system_id, component_id: our MAVLink ids (default 1 / 197,
            ``MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY``: a navigation component of vehicle 1).
        messages: per-estimate messages, a subset of :data:`STATE_MESSAGES`.
        rate_hz: most estimates sent per second of wall time (0: every estimate).
        global_position_hz: most GLOBAL_POSITION_INT per second (a ground station's display
            rate; the geodetic conversion costs about as much as the rest of the output).
        heartbeat_hz: HEARTBEAT rate.
        status_hz: ESTIMATOR_STATUS rate.
        timeout_s: no estimate sent for this long makes the output stale: HEARTBEAT
            ``MAV_STATE_CRITICAL`` and ESTIMATOR_STATUS with no solution flags, repeated every
            ``timeout_s`` until estimates flow again.
        signing_key: sign what we send (MAVLink 2 signing) with this 32-byte key.
    """

    system_id: int = 1
    component_id: int = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
    messages: tuple[str, ...] = STATE_MESSAGES
    rate_hz: float = 50.0
    global_position_hz: float = 10.0
    heartbeat_hz: float = 1.0
    status_hz: float = 5.0
    timeout_s: float = 0.5
    signing_key: bytes | None = None

    def __post_init__(self) -> None:
        for name in ("system_id", "component_id"):
            if not 1 <= int(getattr(self, name)) <= 255:
                raise ConfigError("output", name, f"must be within [1, 255], got {getattr(self, name)}")
        bad = [m for m in self.messages if m not in STATE_MESSAGES]
        if bad or not self.messages:
            raise ConfigError("output", "messages", f"choose from {', '.join(STATE_MESSAGES)}; got "
                              f"{', '.join(self.messages) or 'none'}")
        if not 0 <= self.rate_hz <= 10_000:
            raise ConfigError("output", "rate_hz", f"must be within [0, 10000], got {self.rate_hz}")
        for name in ("heartbeat_hz", "status_hz", "global_position_hz"):
            if not 0.01 <= getattr(self, name) <= 1000:
                raise ConfigError("output", name, f"must be within [0.01, 1000], got {getattr(self, name)}")
        if not 0.01 <= self.timeout_s <= 60:
            raise ConfigError("output", "timeout_s", f"must be within [0.01, 60] s, got {self.timeout_s}")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ConfigError("output", "signing_key", "must be exactly 32 bytes")


@dataclass
class SendStats:
    """Counters of :class:`StateSender`: packets per message type, write failures, estimates
    sent and skipped by the rate limit, stale periods, and the longest wall-time gap between two
    estimates sent (s)."""

    packets: dict[str, int]
    failed: int = 0
    estimates_sent: int = 0
    estimates_skipped: int = 0
    stale: int = 0
    max_gap_s: float = 0.0


class StateSender:
    """Encodes estimates as MAVLink and writes them, with our heartbeat and status, to ``write``.

    Call :meth:`set_frame` once the local frame is known, then :meth:`estimate` per estimate,
    :meth:`aid` / :meth:`integrity` with the filter's other outputs and :meth:`tick` often.

    Args:
        options: :class:`OutputOptions`.
        write: sends one packet; returns False if it could not (counted in ``stats.failed``).
        record_to: write every sent packet here as a ``.tlog`` (UNIX stamp + bytes).
        clock: wall clock in seconds (monotonic), injectable for tests.
    """

    def __init__(self, options: OutputOptions, write: Callable[[bytes], bool], *,
                 record_to: str | Path | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.options = options
        self._write = write
        self._packer = Packer(options.system_id, options.component_id, options.signing_key)
        self._clock = clock
        self._fh = None
        if record_to is not None:
            try:
                self._fh = open(record_to, "wb")
            except OSError as exc:
                raise DatasetError(record_to, f"cannot write the sent-packet recording: {exc}") from exc
        self.frame: Any = None
        self.geoid_undulation_m = 0.0
        self.gyro_var_radps2 = float("nan")
        self.estimator_type = MAV_ESTIMATOR_TYPE_GPS_INS
        self.reset_counter = 0
        self.stats = SendStats(packets={})
        self._mod = _dialect()
        self._last_estimate: float | None = None
        self._last_global = -math.inf
        #: ``time.monotonic_ns()`` / ``time.thread_time_ns()`` right after the first packet of
        #: the latest estimate left (0: not sent)
        self.sent_ns = 0
        self.sent_cpu_ns = 0
        self._last_hb = -math.inf
        self._last_status = -math.inf
        self._last_stale = -math.inf
        self._latest: Any = None
        self._ratios: dict[str, float] = {}
        self._integrity: Any = None

    def set_frame(self, frame: Any, geoid_undulation_m: float, *, gyro_var_radps2: float,
                  vision: bool) -> None:
        """The local frame N of the estimates (``datasets.geodesy.LocalFrame``, known once the
        runway or site is chosen), the geoid undulation subtracted from ellipsoidal heights for
        GLOBAL_POSITION_INT ``alt``, the body-rate variance of ODOMETRY
        (:func:`odometry_covariances`) and whether cameras are fused (``estimator_type``)."""
        self.frame = frame
        self.geoid_undulation_m = float(geoid_undulation_m) if math.isfinite(geoid_undulation_m) else 0.0
        self.gyro_var_radps2 = float(gyro_var_radps2)
        self.estimator_type = MAV_ESTIMATOR_TYPE_VIO if vision else MAV_ESTIMATOR_TYPE_GPS_INS

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    # --- sending --------------------------------------------------------------------------------
    def _send(self, msg: Any) -> bool:
        buf = self._packer.pack(msg)
        ok = self._write(buf)
        name = msg.get_type()
        self.stats.packets[name] = self.stats.packets.get(name, 0) + 1
        if not ok:
            self.stats.failed += 1
        if self._fh is not None:
            self._fh.write(int(time.time() * 1e6).to_bytes(8, "big") + buf)
        return ok

    def aid(self, sensor: str, test_ratio: float) -> None:
        """Keep the latest test ratio of an aid (for ESTIMATOR_STATUS)."""
        if math.isfinite(test_ratio):
            self._ratios[sensor] = float(test_ratio)

    def integrity(self, status: Any) -> None:
        """Keep the latest integrity status (``fusion.integrity.IntegrityStatus``)."""
        self._integrity = status

    def estimate(self, est: Any, omega_BinB_radps: np.ndarray) -> bool:
        """Send the estimate unless the rate limit says it is too soon; True if it was sent."""
        self._latest = est
        now = self._clock()
        o = self.options
        if self._last_estimate is not None and o.rate_hz > 0 and now - self._last_estimate < 1.0 / o.rate_hz:
            self.stats.estimates_skipped += 1
            return False
        if self.frame is None:
            raise RuntimeError("StateSender.set_frame must be called before estimates are sent")
        if self._last_estimate is not None:
            self.stats.max_gap_s = max(self.stats.max_gap_s, now - self._last_estimate)
        self._last_estimate = now
        R = _R_from_quat(est.q_BtoN_wxyz)
        t_us = max(int(est.t_ns) // 1000, 0)
        p = np.asarray(est.p_BinN_m, float)
        v = np.asarray(est.v_BinN_mps, float)
        w = np.asarray(omega_BinB_radps, float) - np.asarray(est.b_gyro_radps, float)
        m = self._mod.MAVLink
        mav = self._packer.mav
        self.sent_ns = 0
        if "odometry" in o.messages:
            pose_cov, vel_cov = odometry_covariances(R, np.asarray(est.cov_pose, float),
                                                     np.asarray(est.cov_vel, float), self.gyro_var_radps2)
            vb = R.T @ v
            msg = m.odometry_encode(mav, t_us, MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD,
                                    *map(float, p), [float(x) for x in est.q_BtoN_wxyz],
                                    *map(float, vb), *map(float, w), pose_cov, vel_cov,
                                    self.reset_counter % 256, self.estimator_type,
                                    self._quality())
            self._send(msg)
            self.sent_ns, self.sent_cpu_ns = time.monotonic_ns(), time.thread_time_ns()
        if "global_position_int" in o.messages and now - self._last_global >= 1.0 / o.global_position_hz:
            self._last_global = now
            lat, lon, h = (float(x) for x in self.frame.ned_to_geodetic(p))
            yaw = _euler_zyx(R)[2]
            msg = m.global_position_int_encode(
                mav, (t_us // 1000) & 0xFFFFFFFF, int(round(lat * 1e7)), int(round(lon * 1e7)),
                _clip(round((h - self.geoid_undulation_m) * 1000), -2**31, 2**31 - 1),
                _clip(round(-p[2] * 1000), -2**31, 2**31 - 1),
                *(_clip(round(x * 100), -32768, 32767) for x in v),
                int(round(math.degrees(yaw) * 100)) % 36000)
            self._send(msg)
            if not self.sent_ns:
                self.sent_ns, self.sent_cpu_ns = time.monotonic_ns(), time.thread_time_ns()
        self.stats.estimates_sent += 1
        self.tick(now)
        return True

    def _quality(self) -> int:
        """ODOMETRY quality: -1 on an integrity alert, 1..100 from ``1 - HPL/HAL`` while the
        integrity is available, 0 (unknown) otherwise and without integrity monitoring."""
        s = self._integrity
        if s is None:
            return 0
        if getattr(s, "alert", False):
            return -1
        if not getattr(s, "available", False):
            return 0
        hpl, hal = float(getattr(s, "hpl_m", math.nan)), float(getattr(s, "hal_m", math.nan))
        if not (math.isfinite(hpl) and math.isfinite(hal) and hal > 0):
            return 0
        return int(max(1, min(100, round(100 * (1 - hpl / hal)))))

    def tick(self, now: float | None = None) -> None:
        """Heartbeat, status and the stale check; call often (each loop of the live command)."""
        now = self._clock() if now is None else now
        o = self.options
        stale = self._last_estimate is None or now - self._last_estimate > o.timeout_s
        if stale and self._latest is not None and now - self._last_stale >= o.timeout_s:
            self._last_stale = now
            self.stats.stale += 1
            self._status(stale=True)
            self._heartbeat(stale=True)
            self._last_hb = now
        if now - self._last_hb >= 1.0 / o.heartbeat_hz:
            self._last_hb = now
            self._heartbeat(stale)
        if not stale and now - self._last_status >= 1.0 / o.status_hz:
            self._last_status = now
            self._status(stale=False)

    def _heartbeat(self, stale: bool) -> None:
        if self._latest is None:
            state = MAV_STATE_STANDBY
        elif stale or self._quality() < 0:
            state = MAV_STATE_CRITICAL
        else:
            state = MAV_STATE_ACTIVE
        self._send(self._mod.MAVLink.heartbeat_encode(
            self._packer.mav, MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, state))

    def _status(self, stale: bool) -> None:
        est = self._latest
        if est is None:
            return
        P = _position_cov_inN(est)
        flags = 0
        h_acc = v_acc = float("nan")
        if not stale and P is not None:
            flags = (EST_ATTITUDE | EST_VEL_HORIZ | EST_VEL_VERT | EST_POS_HORIZ_REL
                     | EST_POS_HORIZ_ABS | EST_POS_VERT_ABS)
            h_acc = math.sqrt(max(P[0, 0], P[1, 1], 0.0))
            v_acc = math.sqrt(max(P[2, 2], 0.0))
        if self._quality() < 0:
            flags |= EST_GPS_GLITCH
        r = self._ratios
        m = self._mod.MAVLink
        self._send(m.estimator_status_encode(
            self._packer.mav, max(int(est.t_ns) // 1000, 0), flags, r.get("gnss_velocity", 0.0),
            r.get("gnss", 0.0), r.get("baro", 0.0), 0.0, 0.0, 0.0, h_acc, v_acc))
        s = self._integrity
        if s is not None and not stale:
            t_ms = (max(int(est.t_ns), 0) // 1_000_000) & 0xFFFFFFFF
            for name, value in (("HPL", s.hpl_m), ("VPL", s.vpl_m)):
                self._send(m.named_value_float_encode(self._packer.mav, t_ms, name.encode(),
                                                      float(value)))


def _clip(x: float, lo: int, hi: int) -> int:
    return int(max(lo, min(hi, x)))


def _R_from_quat(q: Sequence[float]) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _position_cov_inN(est: Any) -> np.ndarray | None:
    P = np.asarray(est.cov_pose, float)
    if not np.all(np.isfinite(P)):
        return None
    R = _R_from_quat(est.q_BtoN_wxyz)
    return R @ P[3:6, 3:6] @ R.T


# --- records -> tlog (simulated telemetry) ---------------------------------------------------------
def records_to_tlog(records: Iterable[Record], path: str | Path, *, system_id: int = 1,
                    component_id: int = 1, heartbeat_period_s: float = 1.0) -> dict[str, int]:
    """Write records as a ``.tlog`` of the telemetry ``TelemetryDecoder`` reads back.

    ``ImuSample`` -> HIGHRES_IMU (``time_usec`` boot time; float32 values), ``GnssFix`` ->
    GPS_INPUT (``time_usec`` = the fix's arrival time, because the decoder takes a GNSS log time
    as the moment the fix was delivered; 3-D velocity and accuracies, which GPS_RAW_INT cannot
    carry), ``BaroSample`` -> SCALED_PRESSURE (``time_boot_ms``), ``CameraExposure`` ->
    CAMERA_TRIGGER; a HEARTBEAT every ``heartbeat_period_s`` of sender time. Other records are
    not telemetry and are counted as skipped. Times are shifted by
    :data:`TLOG_BOOT_OFFSET_NS` (a boot clock of 0 means "no time" to the decoder). Packets are
    written in the order of the time the decoder will give them (stable), each stamped as
    received at ``TLOG_EPOCH_S`` + that time, so a reader and a live link see the same order.

    Returns:
        message type (or ``skipped``) -> count.
    """
    mod = _dialect()
    packer = Packer(system_id, component_id)
    m, mav = mod.MAVLink, packer.mav
    items: list[tuple[int, int, Any]] = []  # (decoded time ns, order, message)
    counts: dict[str, int] = {}
    last_t = None
    for k, r in enumerate(records):
        if isinstance(r, ImuSample):
            t = int(r.t_ns) + TLOG_BOOT_OFFSET_NS
            t = t // 1000 * 1000
            f, w = (float(x) for x in r.f_BinB_mps2), (float(x) for x in r.omega_BinB_radps)
            msg = m.highres_imu_encode(mav, t // 1000, *f, *w, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                       0b111111)
        elif isinstance(r, GnssFix):
            t = (int(r.arrival_t_ns) + TLOG_BOOT_OFFSET_NS) // 1000 * 1000
            v = [float(x) for x in r.v_inN_mps]
            nan_to0 = (lambda x: float(x) if math.isfinite(x) else 0.0)
            msg = m.gps_input_encode(mav, t // 1000, 0, 0, 0, 0, int(r.fix_type),
                                     int(round(r.lat_deg * 1e7)), int(round(r.lon_deg * 1e7)),
                                     float(r.height_m), 0.0, 0.0, *v, nan_to0(r.vel_acc_mps),
                                     nan_to0(r.h_acc_m), nan_to0(r.v_acc_m), int(r.satellites))
        elif isinstance(r, BaroSample):
            t = (int(r.t_ns) + TLOG_BOOT_OFFSET_NS) // 1_000_000 * 1_000_000
            msg = m.scaled_pressure_encode(mav, t // 1_000_000, r.pressure_pa / 100.0, 0.0,
                                           int(round((r.temperature_k - 273.15) * 100)))
        elif isinstance(r, CameraExposure):
            t = (int(r.t_ns) + TLOG_BOOT_OFFSET_NS) // 1000 * 1000
            msg = m.camera_trigger_encode(mav, t // 1000, int(r.frame_id) & 0xFFFFFFFF)
        else:
            counts["skipped"] = counts.get("skipped", 0) + 1
            continue
        if last_t is None or t - last_t >= heartbeat_period_s * 1e9:
            items.append((t, 2 * k, m.heartbeat_encode(mav, 1, 3, 0, 0, 4)))
            last_t = t
        items.append((t, 2 * k + 1, msg))
    items.sort(key=lambda it: (it[0], it[1]))
    with open(path, "wb") as fh:
        for t, _, msg in items:
            buf = packer.pack(msg)
            stamp = int(round(TLOG_EPOCH_S * 1e6)) + t // 1000
            fh.write(stamp.to_bytes(8, "big") + buf)
            counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    return counts


def read_tlog_packets(path: str | Path) -> list[tuple[float, bytes]]:
    """The ``(receive time s, packet bytes)`` pairs of a ``.tlog`` (parsed with pymavlink, so a
    damaged stretch is skipped the way the readers skip it)."""
    from pymavlink import mavutil

    p = Path(path)
    if not p.is_file() or p.stat().st_size == 0:
        raise DatasetError(p, "no such tlog, or empty")
    conn = mavutil.mavlink_connection(str(p), robust_parsing=True, notimestamps=False)
    out: list[tuple[float, bytes]] = []
    try:
        pos = -1
        while True:
            msg = conn.recv_msg()
            if msg is not None:
                if msg.get_type() != "BAD_DATA":
                    out.append((float(msg._timestamp), bytes(msg.get_msgbuf())))
                continue
            here = conn.f.tell()
            if here >= p.stat().st_size or here == pos:
                return out
            pos = here
    finally:
        conn.close()


@dataclass(frozen=True)
class Impairments:
    """What :func:`play_tlog` does to the stream (fractions of packets, seeded).

    Attributes:
        loss: dropped.
        duplicate: sent twice.
        reorder: held back and sent after the next one.
        burst_every_s: every this many seconds of the log the sender stalls and then sends
            ``burst_s`` worth of packets at once (0: no bursts).
        burst_s: length of a stall.
        seed: random seed.
    """

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    burst_every_s: float = 0.0
    burst_s: float = 0.2
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ConfigError("impairments", name, f"must be within [0, 1), got {getattr(self, name)}")
        if self.burst_every_s < 0 or self.burst_s < 0:
            raise ConfigError("impairments", "burst_every_s", "must not be negative")


def play_tlog(path: str | Path, send: Callable[[bytes], Any], *, speed: float = 1.0,
              impairments: Impairments = Impairments(), duration_s: float | None = None,
              loop: bool = False, stop: Callable[[], bool] = lambda: False) -> dict[str, int]:
    """Send a ``.tlog``'s packets at their recorded rate (``speed`` times faster).

    ``loop`` starts again at the end until ``duration_s`` (wall time) is over; each pass shifts
    nothing (the receiver sees the sender's clock restart: a reboot). Returns counters:
    ``sent``, ``lost``, ``duplicated``, ``reordered``.
    """
    if not speed > 0:
        raise ConfigError("play", "speed", f"must be > 0, got {speed}")
    packets = read_tlog_packets(path)
    if not packets:
        raise DatasetError(Path(path), "no MAVLink packets in the tlog")
    imp = impairments
    rng = random.Random(imp.seed)
    counts = {"sent": 0, "lost": 0, "duplicated": 0, "reordered": 0}
    start = time.monotonic()
    held: bytes | None = None
    passes = 0
    while True:
        t0_log = packets[0][0]
        t0_wall = time.monotonic()
        for stamp, buf in packets:
            if stop() or (duration_s is not None and time.monotonic() - start >= duration_s):
                return counts
            log_s = (stamp - t0_log) / speed
            if imp.burst_every_s > 0:
                phase = (stamp - t0_log) % imp.burst_every_s
                if phase < imp.burst_s:  # stalled: these go out together at the stall's end
                    log_s = (stamp - t0_log - phase + imp.burst_s) / speed
            wait = t0_wall + log_s - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            if rng.random() < imp.loss:
                counts["lost"] += 1
                continue
            if held is None and rng.random() < imp.reorder:
                held = buf
                counts["reordered"] += 1
                continue
            send(buf)
            counts["sent"] += 1
            if rng.random() < imp.duplicate:
                send(buf)
                counts["duplicated"] += 1
            if held is not None:
                send(held)
                counts["sent"] += 1
                held = None
        passes += 1
        if not loop:
            break
    return counts


def udp_sender(host: str, port: int) -> tuple[Callable[[bytes], Any], Callable[[], None]]:
    """A ``send(bytes)`` to ``host:port`` over UDP and its ``close()``."""
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(buf: bytes) -> None:
        try:
            sock.sendto(buf, (host, port))
        except OSError:
            pass

    return send, sock.close


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m runwaynav.mavlink_out TLOG HOST:PORT [--speed X] [--loss F] ...``: stream a
    tlog over UDP (the sender process of the live tests and benchmark)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m runwaynav.mavlink_out",
                                 description="stream a .tlog over UDP at its recorded rate")
    ap.add_argument("tlog")
    ap.add_argument("dest", help="HOST:PORT")
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--loss", type=float, default=0.0)
    ap.add_argument("--duplicate", type=float, default=0.0)
    ap.add_argument("--reorder", type=float, default=0.0)
    ap.add_argument("--burst-every-s", type=float, default=0.0)
    ap.add_argument("--burst-s", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration-s", type=float, default=None)
    ap.add_argument("--loop", action="store_true")
    ap.add_argument("--start-delay-s", type=float, default=0.0)
    a = ap.parse_args(argv)
    host, _, port = a.dest.rpartition(":")
    from datasets.errors import RunwaynavError
    try:
        imp = Impairments(a.loss, a.duplicate, a.reorder, a.burst_every_s, a.burst_s, a.seed)
        send, close = udp_sender(host or "127.0.0.1", int(port))
        time.sleep(max(a.start_delay_s, 0.0))
        try:
            counts = play_tlog(a.tlog, send, speed=a.speed, impairments=imp,
                               duration_s=a.duration_s, loop=a.loop)
        finally:
            close()
    except (RunwaynavError, ValueError) as exc:
        print(f"play: error: {exc}")
        return 2
    print(" ".join(f"{k}={v}" for k, v in counts.items()))
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())
