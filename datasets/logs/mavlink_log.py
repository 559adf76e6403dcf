"""MAVLink telemetry logs (``.tlog``) and ArduPilot DataFlash logs (``.bin``) as records.

pymavlink parses the MAVLink packets of tlogs (and of the live link); DataFlash records are
parsed by :mod:`datasets.logs.dataflash` (numpy, several times faster than pymavlink's
``DFReader`` and robust to the damage that made it hang; that module says why and how much).
This module wraps both behind :class:`~datasets.logs.base.LogReader` and maps messages to our
records:

| record | tlog messages | DataFlash messages |
| --- | --- | --- |
| :class:`ImuSample` | HIGHRES_IMU; SCALED_IMU/2/3, RAW_IMU (ArduPilot scaling: mG, mrad/s) | IMU (instance 0) |
| :class:`GnssFix` | GPS_RAW_INT, GPS2_RAW, GPS_INPUT | GPS (+ GPA accuracies and geoid undulation) |
| :class:`BaroSample` | SCALED_PRESSURE/2/3 | BARO (instance 0) |
| :class:`CameraExposure` | CAMERA_TRIGGER | CAM, TRIG |
| :class:`VisionFix` | RWN_KEY DEBUG_FLOAT_ARRAY + ODOMETRY or VISION_POSITION_ESTIMATE (``runwaynav vision-sensor``, docs/formats/vision-sensor.md) | |
| :class:`AutopilotEstimate` | ATTITUDE, GLOBAL_POSITION_INT, AHRS2/3 | XKF1/NKF1 (core 0), EKF1, POS, AHR2, ATT |

Autopilot estimates are references for comparison, never fused. EKF positions (PN/PE/PD) are
relative to the EKF origin; with an ORGN message (or GPS_GLOBAL_ORIGIN) they are also converted
to latitude/longitude through ``datasets.geodesy``.

One stream per record type is used (the first IMU/baro/GNSS source seen, or the one chosen with
``prefer``); the others are counted in :meth:`MavlinkLogReader.report`.

Time: ``t_ns`` comes from the sender's clock (``time_usec``, ``time_boot_ms``, ``TimeUS``,
``TimeMS``), never from the tlog's receive stamp where the sender gave one. The boot clock is
made monotonic across the whole log: a backwards step of more than ``reboot_threshold_s`` is a
reboot (or, near 2^32 ms, a wrap) and starts a new segment that continues the timeline; a
forward step of more than ``gap_threshold_s`` is reported as a gap. Messages without a usable
sender time (GPS_RAW_INT with a zero or UNIX ``time_usec``) take the tlog receive time mapped
onto the boot clock (offset: the smallest receive-minus-boot difference seen so far). Every such
finding is a :class:`TimeEvent` in the report.

GNSS capture time is the log time minus ``gnss_latency_ms`` (default 0: logs do not say how
late the receiver was; ``arrival_t_ns`` keeps the log time). Heights: DataFlash GPA carries
the geoid undulation (``Und``) on newer firmware and MAVLink 2 carries ``alt_ellipsoid``; when
neither is present the height is AMSL and the report says so.

Bad messages (CRC errors, values that are NaN or absurd, fixes without a 3D solution) are
rejected and counted by reason, never passed on. Damage below the message level is counted too:
bytes the parser skipped to resynchronise, an incomplete last record (a truncated file), FMT
records that cannot be used (dropped, with the messages they describe). Reports stay bounded on
a live link: at most :data:`MAX_TIME_EVENTS` time events and :data:`MAX_REJECTION_KINDS`
rejection reasons are kept, the rest only counted; the boot clock keeps at most
:data:`MAX_CLOCK_SEGMENTS` segment offsets however often the sender reboots.
"""
from __future__ import annotations

import logging
import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from datasets import atmosphere
from datasets.errors import DatasetError
from datasets.logs.base import LogReader, LogSummary
from datasets.frames import R_from_euler, quat_wxyz_from_R
from datasets.geodesy import LocalFrame
from datasets import vision_mavlink as _vm
from datasets.records import (AutopilotEstimate, BaroSample, CameraExposure, GnssFix,
                              GnssFixType, ImuSample, Record)

G0 = 9.80665
_MS = 1_000_000
_US = 1_000
_WRAP_MS = 2**32  # time_boot_ms is uint32 milliseconds
#: IMU streams slower than this cannot propagate a navigation state
MIN_IMU_RATE_HZ = 20.0
#: limits beyond which a value is rejected as absurd
MAX_ACCEL_MPS2 = 50 * G0
MAX_GYRO_RADPS = 40.0
#: common full scales: samples at or beyond them are saturated (kept, and counted)
GYRO_FULL_SCALE_RADPS = math.radians(2000.0) * 0.99
ACCEL_FULL_SCALE_MPS2 = 16 * G0 * 0.99
DATAFLASH_MAGIC = b"\xa3\x95"
#: attribute of a DataFlash message holding its attitude quaternion computed in a batch
Q_COLUMN = "_q_BtoN_wxyz"
#: time events kept in a report; later ones are only counted (bounded memory on a live link)
MAX_TIME_EVENTS = 1000
#: distinct rejection reasons kept in a report; later ones are counted under one key
MAX_REJECTION_KINDS = 200
#: noise densities of logged autopilot IMU samples (accel m/s^2/sqrt(Hz), gyro rad/s/sqrt(Hz)):
#: decimated (~50 Hz) low-passed samples of a vibrating airframe; measured on log171 in flight
#: from sample-to-sample differences, 0.04 and 0.036 (docs/analyze.md)
LOGGED_IMU_NOISE = (0.05, 0.03)
#: autopilot parameters holding the GNSS receiver delay in ms, in order of preference
GNSS_DELAY_PARAMS = ("GPS_DELAY_MS", "EK3_GPS_DELAY", "EK2_GPS_DELAY", "EKF_POS_DELAY")

log = logging.getLogger("runwaynav.logs")


@dataclass(frozen=True)
class TimeEvent:
    """Something found on a clock: ``kind`` is reboot, wrap, gap, backwards or rejoin (a stream
    whose next clock segment was no longer kept, see :class:`_BootClock`)."""

    kind: str
    stream: str
    t_ns: int
    size_s: float
    detail: str


@dataclass
class StreamStats:
    """Counts and time span of one message stream."""

    count: int = 0
    first_t_ns: int | None = None
    last_t_ns: int | None = None

    def add(self, t_ns: int) -> None:
        self.count += 1
        if self.first_t_ns is None or t_ns < self.first_t_ns:
            self.first_t_ns = t_ns
        if self.last_t_ns is None or t_ns > self.last_t_ns:
            self.last_t_ns = t_ns

    @property
    def rate_hz(self) -> float:
        if self.count < 2 or self.first_t_ns is None or self.last_t_ns is None:
            return 0.0
        span = (self.last_t_ns - self.first_t_ns) / 1e9
        return (self.count - 1) / span if span > 0 else 0.0


@dataclass
class MavlinkLogReport:
    """What reading a MAVLink/DataFlash log found.

    Attributes:
        format: ``tlog`` or ``dataflash``.
        streams: per source message type (``IMU``, ``RAW_IMU``...), counts and rates.
        used: record type name -> the message type that feeds it.
        time_events: reboots, wraps, gaps and backward steps found on the clocks.
        rejected: reason -> count of messages not turned into records.
        warnings: plain-language findings (sparse IMU, AMSL heights, unknown GNSS latency...).
        messages: total messages parsed.
    """

    format: str
    streams: dict[str, StreamStats] = field(default_factory=dict)
    used: dict[str, str] = field(default_factory=dict)
    time_events: list[TimeEvent] = field(default_factory=list)
    rejected: Counter = field(default_factory=Counter)
    warnings: list[str] = field(default_factory=list)
    messages: int = 0
    #: time events beyond :data:`MAX_TIME_EVENTS`, counted by kind (a live link runs for hours)
    time_events_dropped: Counter = field(default_factory=Counter)

    def add_event(self, event: TimeEvent) -> None:
        """Keep ``event`` (the first :data:`MAX_TIME_EVENTS`), else only count it."""
        if len(self.time_events) < MAX_TIME_EVENTS:
            self.time_events.append(event)
        else:
            self.time_events_dropped[event.kind] += 1


#: clock segments (sender boots) a :class:`_BootClock` keeps at most: a stream that fell further
#: behind (silent across that many reboots) rejoins the newest segment (a ``rejoin`` event)
MAX_CLOCK_SEGMENTS = 256


class _BootClock:
    """Makes sender boot times monotonic over reboots and wraps (one clock per log).

    Segment i (one per sender boot, or clock wrap) adds an offset (ns) to the raw times on it.
    Each stream follows the segments on its own: a stream that steps back by more than the
    threshold moves to the next segment, creating it if no other stream has yet; a new stream
    starts on segment 0 (offset 0).

    Memory is bounded on a live link whose sender reboots for hours: each stream holds the
    offset of its own segment (``stream_off``), and of the segment list only the part a known
    stream can still move to is kept (``_offsets``: segments ``_base`` to the newest): from the
    lowest next segment of the known streams, and at most :data:`MAX_CLOCK_SEGMENTS`. The times
    are those of the whole list (``tests/robustness/test_memory_bounds.py`` checks it against
    that reference) except for a stream whose next segment is no longer kept: one silent across
    more than :data:`MAX_CLOCK_SEGMENTS` reboots, or first seen after segments were dropped,
    that then steps back; the whole list would put it on a segment of a boot long past (its
    times far behind the others), here it rejoins the newest segment (a ``rejoin`` event).
    """

    def __init__(self, report: MavlinkLogReport, reboot_threshold_s: float,
                 gap_threshold_s: float) -> None:
        self.report = report
        self.reboot_ns = int(reboot_threshold_s * 1e9)
        self.gap_ns = int(gap_threshold_s * 1e9)
        self.n_segments = 1  # segments made so far (the first, offset 0, included)
        self._base = 0  # index of the first segment kept in _offsets
        self._offsets: list[int] = [0]  # offsets of segments _base .. n_segments - 1
        self.max_out_ns = 0
        self.stream_seg: dict[str, int] = {}
        self.stream_off: dict[str, int] = {}
        self.stream_last_raw: dict[str, int] = {}

    @property
    def segments_kept(self) -> int:
        """How many segment offsets are held (bounded by :data:`MAX_CLOCK_SEGMENTS`)."""
        return len(self._offsets)

    def _next_segment(self, stream: str, seg: int, last: int, raw_ns: int, step: int,
                      wrap_ns: int | None) -> tuple[int, int]:
        """(segment, offset) of a stream on ``seg`` that stepped back by more than the threshold."""
        seg += 1
        if seg == self.n_segments:
            wrapped = wrap_ns is not None and last > 0.9 * wrap_ns
            offset = (self.stream_off.get(stream, 0) + wrap_ns) if wrapped else (
                self.max_out_ns - raw_ns + _MS)
            self._offsets.append(offset)
            self.n_segments += 1
            self.report.add_event(TimeEvent(
                "wrap" if wrapped else "reboot", stream, self.max_out_ns, step / 1e9,
                f"{stream} time went from {last / 1e9:.3f} s to {raw_ns / 1e9:.3f} s"))
        elif seg < self._base:  # silent across the segments still kept, or new after them
            seg = self.n_segments - 1
            offset = self._offsets[-1]
            self.report.add_event(TimeEvent(
                "rejoin", stream, raw_ns + offset, step / 1e9,
                f"{stream} time went from {last / 1e9:.3f} s to {raw_ns / 1e9:.3f} s after the "
                "clock segments it would follow were dropped: on the newest one"))
        else:
            offset = self._offsets[seg - self._base]
        return seg, offset

    def _trim(self) -> None:
        """Drop the segments no known stream can move to (below every stream's next one), and
        all but the newest :data:`MAX_CLOCK_SEGMENTS`."""
        low = min(self.stream_seg.values(), default=0) + 1
        base = min(max(low, self.n_segments - MAX_CLOCK_SEGMENTS), self.n_segments - 1)
        if base > self._base:
            del self._offsets[:base - self._base]
            self._base = base

    def to_ns(self, stream: str, raw_ns: int, wrap_ns: int | None = None) -> int:
        off = self.stream_off.get(stream)
        if off is None:  # a new stream: segment 0
            self.stream_seg[stream] = 0
            off = self.stream_off[stream] = 0
        last = self.stream_last_raw.get(stream)
        if last is not None:
            step = raw_ns - last
            if step < -self.reboot_ns:
                seg, off = self._next_segment(stream, self.stream_seg[stream], last, raw_ns, step,
                                              wrap_ns)
                self.stream_seg[stream] = seg
                self.stream_off[stream] = off
                self._trim()
            elif step < 0:
                self.report.add_event(TimeEvent(
                    "backwards", stream, raw_ns + off, step / 1e9,
                    f"{stream} time stepped back {-step / 1e6:.1f} ms"))
            elif step > self.gap_ns:
                self.report.add_event(TimeEvent(
                    "gap", stream, last + off, step / 1e9,
                    f"no {stream} for {step / 1e9:.2f} s"))
        self.stream_last_raw[stream] = raw_ns
        out = raw_ns + off
        if out > self.max_out_ns:
            self.max_out_ns = out
        return out


def _stats(streams: dict[str, StreamStats], name: str) -> StreamStats:
    """``streams[name]``, created empty if new (``setdefault`` would build one every call)."""
    st = streams.get(name)
    if st is None:
        st = streams[name] = StreamStats()
    return st


def _field(msg: Any, name: str, default: Any = None) -> Any:
    """``getattr(msg, name, default)``; for a message of :mod:`datasets.logs.dataflash`, a
    column its type does not have gives ``default`` without the AttributeError (2015 logs have
    no ``TimeUS`` and no ``I``: two exceptions per IMU message otherwise)."""
    names = getattr(type(msg), "_attr_names", None)
    if names is not None and name not in names:
        return default
    return getattr(msg, name, default)


def _finite(*values: float) -> bool:
    for v in values:  # a loop, not all() of a generator: ~150,000 values a log
        if not (isinstance(v, (int, float)) and math.isfinite(v)):
            return False
    return True


class MavlinkDecoder:
    """Turns pymavlink messages into records: the mapping, the clock and the report.

    Shared by the log readers (which feed it the messages of a file) and the live link (which
    feeds it messages as they arrive). ``feed(msg)`` returns the records a message yields;
    ``finish()`` returns the ones still held back and completes the report.

    Args:
        gnss_latency_ms: receiver latency subtracted from the GNSS log time to get its capture
            time (default 0: unknown).
        reboot_threshold_s: a clock stepping back by more than this is a reboot/wrap.
        gap_threshold_s: a stream silent for longer than this is reported as a gap.
        camera_name: name given to the camera of camera-trigger messages.
    """

    FORMAT = ""

    def __init__(self, *, gnss_latency_ms: float = 0.0, reboot_threshold_s: float = 1.0,
                 gap_threshold_s: float = 2.0, camera_name: str = "cam0") -> None:
        if not (math.isfinite(gnss_latency_ms) and 0 <= gnss_latency_ms <= 5000):
            raise ValueError(f"gnss_latency_ms must be within [0, 5000], got {gnss_latency_ms}")
        self.gnss_latency_ns = int(round(gnss_latency_ms * _MS))
        self.camera_name = camera_name
        self.report = MavlinkLogReport(self.FORMAT)
        clock = _BootClock(self.report, reboot_threshold_s, gap_threshold_s)
        self.state: dict[str, Any] = {"clock": clock, "report": self.report,
                                      "recv_offset_ns": None}
        self._map = self._mappers()
        self._saturated = 0

    def _mappers(self) -> dict[str, Callable[[Any, dict[str, Any]], list[Record]]]:
        raise NotImplementedError

    @property
    def message_types(self) -> frozenset[str]:
        """The message types records (or state: origin, home, parameters) come from; a reader
        may count the others without decoding them."""
        return frozenset(self._map)

    def _flush(self, state: dict[str, Any]) -> list[Record]:
        """Records still held back at the end (none by default)."""
        return []

    def feed(self, msg: Any) -> list[Record]:
        """The records one message yields (rejections are counted in the report)."""
        report = self.report
        report.messages += 1
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            # one kind per reason: "invalid MAVLink CRC in msgID 26 0x887b should be 0x777b"
            # is counted as "invalid MAVLink CRC in msgID 26" (a noisy radio sends thousands)
            reason = (getattr(msg, "reason", "") or "bad data").split(":")[0].split(" 0x")[0]
            self._count(f"malformed packet ({reason.strip()[:80]})")
            return []
        fn = self._map.get(mtype)
        if fn is None:
            if mtype.startswith("UNKNOWN_"):  # an id the dialect does not know: cannot decode
                self._count("unknown message id (not in the MAVLink dialect)")
            return []
        try:
            return fn(msg, self.state)
        except (ValueError, TypeError, AttributeError, OverflowError) as exc:
            self._count(f"{mtype}: {type(exc).__name__}: {exc}"[:120],
                        f"{mtype}: {type(exc).__name__} (more reasons not kept)")
            return []

    def _count(self, reason: str, overflow: str = "other reasons (not kept)") -> None:
        """Count a rejection; past :data:`MAX_REJECTION_KINDS` reasons, new ones go under
        ``overflow`` so that a long live session cannot grow the report without bound."""
        rejected = self.report.rejected
        if reason not in rejected and len(rejected) >= MAX_REJECTION_KINDS:
            reason = overflow
        rejected[reason] += 1

    def finish(self) -> list[Record]:
        """Records held back until the end; completes the report's warnings."""
        state, report = self.state, self.report
        try:  # a held-back message (a GPS waiting for its GPA) can be as damaged as any other
            out = self._flush(state)
        except (ValueError, TypeError, AttributeError, OverflowError) as exc:
            self._count(f"held-back message: {type(exc).__name__}: {exc}"[:120])
            out = []
        self._saturated = int(state.get("saturated", 0))
        for mtype, n in state.get("no_origin", {}).items():
            report.warnings.append(
                f"{n} {mtype} estimate(s) before any EKF origin (ORGN / GPS_GLOBAL_ORIGIN): their "
                "latitude/longitude are NaN, positions only relative to the origin")
        self._finish_report(report)
        return out

    def metadata(self, records: list[Record]) -> dict[str, str]:
        """What a consumer needs that the log implies, as string metadata (``docs/analyze.md``).

        * ``imu_grade`` ``consumer`` and ``imu_accel_noise_density`` / ``imu_gyro_noise_density``
          (:data:`LOGGED_IMU_NOISE`): an autopilot logs decimated, filtered MEMS samples of a
          vibrating airframe, not the delta angles/velocities of the sensor;
        * ``gnss_latency_ms``: the autopilot's own GNSS delay parameter (:data:`GNSS_DELAY_PARAMS`)
          when the log has one (``gnss_latency_source`` names it); ``gnss_latency_applied_ms`` is
          what this decoder already subtracted from the fix times;
        * ``baro_qnh_reference_hpa``: the QNH that puts the pressure at the first 3-D GNSS fix at
          that fix's AMSL height (``baro_reference`` says from what); the stand-in site runway is
          anchored at the same fix, so the baro altitude above it starts at 0;
        * ``gnss_geoid_undulation_m`` when the log carries it (GPA ``Und``);
        * ``autopilot_home`` / ``autopilot_origin``: ``lat,lon,alt`` (deg, deg, m AMSL) of the
          home position (DataFlash CMD 0, HOME_POSITION) and of the EKF origin (ORGN,
          GPS_GLOBAL_ORIGIN). ArduPilot's legacy EKF (``EKF1``) positions are relative to home.
        """
        state = self.state
        meta = {"log_format": self.FORMAT, "imu_grade": "consumer",
                "imu_accel_noise_density": f"{LOGGED_IMU_NOISE[0]:g}",
                "imu_gyro_noise_density": f"{LOGGED_IMU_NOISE[1]:g}",
                "gnss_latency_applied_ms": f"{self.gnss_latency_ns / _MS:g}"}
        params: dict[str, float] = state.get("params", {})
        for name in GNSS_DELAY_PARAMS:
            value = params.get(name)
            if value is not None and math.isfinite(value) and 0 < value <= 5000:
                meta["gnss_latency_ms"] = f"{value:g}"
                meta["gnss_latency_source"] = f"log parameter {name}"
                break
        und = state.get("undulation_m")
        if und is not None:
            meta["gnss_geoid_undulation_m"] = f"{und:.3f}"
        fix = next((r for r in records if isinstance(r, GnssFix)
                    and r.fix_type >= GnssFixType.FIX_3D), None)
        baro = [r for r in records if isinstance(r, BaroSample)]
        if fix is not None and baro:
            near = min(baro, key=lambda b: abs(b.t_ns - fix.t_ns))
            if abs(near.t_ns - fix.t_ns) <= 1_000_000_000:
                h_amsl = fix.height_m - (und or 0.0)
                qnh_pa = near.pressure_pa / float(atmosphere.pressure_pa(h_amsl, 1.0))
                if 50_000.0 < qnh_pa < 120_000.0:
                    meta["baro_qnh_reference_hpa"] = f"{qnh_pa / 100.0:.3f}"
                    meta["baro_reference"] = (
                        f"pressure {near.pressure_pa:.1f} Pa at t = {near.t_ns / 1e9:.3f} s is the "
                        f"first 3-D GNSS fix's height, {h_amsl:.2f} m AMSL")
        for key in ("home", "origin"):
            value = state.get(f"{key}_llh")
            if value is not None:
                meta[f"autopilot_{key}"] = ",".join(f"{v:.8f}" for v in value)
        return meta

    def _finish_report(self, rep: MavlinkLogReport) -> None:
        imu = rep.used.get("ImuSample")
        if imu is None:
            rep.warnings.append("no IMU stream: the state cannot be propagated")
        elif rep.streams[imu].rate_hz < MIN_IMU_RATE_HZ:
            rep.warnings.append(
                f"IMU ({imu}) at {rep.streams[imu].rate_hz:.1f} Hz is too slow to propagate "
                f"(needs >= {MIN_IMU_RATE_HZ:.0f} Hz): only position/velocity from GNSS and "
                "attitude from the autopilot can be used")
        if "GnssFix" not in rep.used:
            rep.warnings.append("no GNSS fixes with a 3D solution")
        if self.gnss_latency_ns == 0 and "GnssFix" in rep.used:
            rep.warnings.append("GNSS receiver latency unknown: capture time = log time "
                                "(set gnss_latency_ms)")
        if self._saturated:
            rep.warnings.append(f"{self._saturated} IMU sample(s) at full scale (2000 deg/s or "
                                "16 g): saturated, kept")
        if rep.time_events_dropped:
            rep.warnings.append(f"{sum(rep.time_events_dropped.values())} more time events not "
                                f"kept (beyond {MAX_TIME_EVENTS}): "
                                f"{dict(rep.time_events_dropped)}")
        for kind in ("reboot", "wrap"):
            n = sum(e.kind == kind for e in rep.time_events) + rep.time_events_dropped[kind]
            if n:
                rep.warnings.append(f"{n} clock {kind}(s): timeline continued across them")
        n = sum(e.kind == "rejoin" for e in rep.time_events) + rep.time_events_dropped["rejoin"]
        if n:
            rep.warnings.append(f"{n} time(s) a stream stepped back after the clock segments it "
                                f"would follow were dropped (more than {MAX_CLOCK_SEGMENTS} "
                                "reboots behind): put on the newest segment")

    # --- shared helpers for mappers -------------------------------------------------------------
    def _stream(self, state: dict[str, Any], kind: str, mtype: str, t_ns: int) -> bool:
        """Count a message of ``mtype``; True if it is the stream chosen for record ``kind``."""
        rep: MavlinkLogReport = state["report"]
        _stats(rep.streams, mtype).add(t_ns)
        chosen = rep.used.setdefault(kind, mtype)
        return chosen == mtype

    def _reject(self, state: dict[str, Any], reason: str) -> list[Record]:
        """Count a rejected message in the report (``state["report"]``), bounded like
        :meth:`_count`: a reason can name a frame (a vision sender whose triggers disagree
        made one reason per frame, the report growing by one key a frame)."""
        self._count(reason)
        return []

    def _imu(self, state: dict[str, Any], mtype: str, t_ns: int, f: tuple, w: tuple) -> list[Record]:
        if not self._stream(state, "ImuSample", mtype, t_ns):
            return []
        if not _finite(*f, *w):
            return self._reject(state, f"{mtype}: non-finite value")
        f_max, w_max = max(map(abs, f)), max(map(abs, w))
        if f_max > MAX_ACCEL_MPS2 or w_max > MAX_GYRO_RADPS:
            return self._reject(state, f"{mtype}: absurd magnitude")
        if w_max >= GYRO_FULL_SCALE_RADPS or f_max >= ACCEL_FULL_SCALE_MPS2:
            state["saturated"] = state.get("saturated", 0) + 1
        return [ImuSample(t_ns, np.array(f, float), np.array(w, float))]

    def _baro(self, state: dict[str, Any], mtype: str, t_ns: int, p_pa: float,
              temp_c: float) -> list[Record]:
        if not self._stream(state, "BaroSample", mtype, t_ns):
            return []
        if not _finite(p_pa, temp_c) or not 1_000.0 < p_pa < 120_000.0 or not -90 < temp_c < 90:
            return self._reject(state, f"{mtype}: pressure/temperature out of range")
        return [BaroSample(t_ns, float(p_pa), float(temp_c) + 273.15)]

    def _gnss(self, state: dict[str, Any], mtype: str, arrival_ns: int, *, fix: int, lat: float,
              lon: float, height_m: float, v_inN: tuple, h_acc: float, v_acc: float,
              vel_acc: float, sats: int, amsl: bool) -> list[Record]:
        if not self._stream(state, "GnssFix", mtype, arrival_ns):
            return []
        if fix < 3:
            return self._reject(state, f"{mtype}: no 3D fix")
        if not _finite(lat, lon, height_m, *v_inN) or (lat == 0.0 and lon == 0.0) or not (
                -90 <= lat <= 90 and -180 <= lon <= 180 and -1_000 < height_m < 50_000):
            return self._reject(state, f"{mtype}: position out of range")
        if amsl and not state.get("amsl_warned"):
            state["amsl_warned"] = True
            state["report"].warnings.append(
                f"{mtype} heights are AMSL (no geoid undulation in the log)")
        t_ns = max(arrival_ns - self.gnss_latency_ns, 0)
        return [GnssFix(
            t_ns=t_ns, arrival_t_ns=arrival_ns, lat_deg=lat, lon_deg=lon, height_m=height_m,
            v_inN_mps=np.array(v_inN, float),
            h_acc_m=h_acc if _finite(h_acc) and h_acc > 0 else float("nan"),
            v_acc_m=v_acc if _finite(v_acc) and v_acc > 0 else float("nan"),
            vel_acc_mps=vel_acc if _finite(vel_acc) and vel_acc > 0 else float("nan"),
            fix_type=GnssFixType(min(int(fix), 6)), satellites=int(sats),
            sbas=int(fix) == 4,
        )]

    def _estimate(self, state: dict[str, Any], mtype: str, t_ns: int, *,
                  lat: float = math.nan, lon: float = math.nan, height: float = math.nan,
                  p_inO: tuple = (math.nan,) * 3, v_inN: tuple = (math.nan,) * 3,
                  rpy_rad: tuple | None = None, q_wxyz: tuple | None = None,
                  q_of_rpy: np.ndarray | None = None) -> list[Record]:
        """``q_of_rpy``: the quaternion of ``rpy_rad`` when the caller already has it (computed
        for a whole column, :meth:`DataflashDecoder.batch_columns`)."""
        rep: MavlinkLogReport = state["report"]
        _stats(rep.streams, mtype).add(t_ns)
        rep.used.setdefault(f"AutopilotEstimate:{mtype}", mtype)
        if rpy_rad is not None:
            if not _finite(*rpy_rad):
                return self._reject(state, f"{mtype}: non-finite attitude")
            q = quat_wxyz_from_R(R_from_euler(*rpy_rad)) if q_of_rpy is None else q_of_rpy
        elif q_wxyz is not None and _finite(*q_wxyz) and abs(math.hypot(*q_wxyz) - 1) < 1e-3:
            q = np.asarray(q_wxyz, float) / math.hypot(*q_wxyz)
        else:
            q = np.full(4, math.nan)
        origin: LocalFrame | None = state.get("origin")
        if origin is not None and math.isnan(lat) and _finite(*p_inO):
            la, lo, h = origin.ned_to_geodetic(np.asarray(p_inO, float))
            lat, lon, height = float(la), float(lo), float(h)
        if (lat == 0.0 and lon == 0.0) or not (_finite(lat, lon) and abs(lat) <= 90
                                               and abs(lon) <= 180):
            lat = lon = math.nan  # "no position yet" is sent as (0, 0)
        return [AutopilotEstimate(t_ns, mtype, lat, lon, height, np.asarray(p_inO, float),
                                  np.asarray(v_inN, float), q)]

    def _set_origin(self, state: dict[str, Any], lat: float, lon: float, alt: float) -> None:
        if _finite(lat, lon, alt) and not (lat == 0 and lon == 0) and abs(lat) <= 90:
            state["origin"] = LocalFrame(float(lat), float(lon), float(alt))
            state["origin_llh"] = (float(lat), float(lon), float(alt))

    @staticmethod
    def _set_home(state: dict[str, Any], lat: float, lon: float, alt: float) -> None:
        if _finite(lat, lon, alt) and not (lat == 0 and lon == 0) and abs(lat) <= 90:
            state["home_llh"] = (float(lat), float(lon), float(alt))

    @staticmethod
    def _set_param(state: dict[str, Any], name: Any, value: Any) -> None:
        if isinstance(name, bytes):
            name = name.decode("ascii", "replace")
        if isinstance(name, str) and isinstance(value, (int, float)):
            state.setdefault("params", {})[name.rstrip("\x00")] = float(value)

    def _camera(self, state: dict[str, Any], mtype: str, t_ns: int, seq: int) -> list[Record]:
        if not self._stream(state, "CameraExposure", mtype, t_ns):
            return []
        # the log carries no exposure duration: 0.0 means "not known"
        return [CameraExposure(t_ns, t_ns, self.camera_name, int(seq), 0.0)]


class TelemetryDecoder(MavlinkDecoder):
    """MAVLink telemetry (a ``.tlog`` file or a live link) to records.

    Sender times: ``time_boot_ms`` and boot-relative ``time_usec``. ArduPilot's RAW_IMU is
    scaled like SCALED_IMU (mG, mrad/s); only ArduPilot scaling is assumed.
    """

    FORMAT = "tlog"

    def _boot_ns(self, msg: Any, state: dict[str, Any], stream: str) -> int | None:
        """Sender boot time of a message in ns (monotonic), or None if it has none."""
        clock: _BootClock = state["clock"]
        if hasattr(msg, "time_boot_ms"):
            raw = int(msg.time_boot_ms) * _MS
            t = clock.to_ns(stream, raw, _WRAP_MS * _MS)
        elif hasattr(msg, "time_usec") and 0 < int(msg.time_usec) < 10**15:  # < 31 years: boot
            t = clock.to_ns(stream, int(msg.time_usec) * _US)
        else:
            return None
        recv = getattr(msg, "_timestamp", None)
        if recv is not None and math.isfinite(recv):
            off = int(recv * 1e9) - t
            if state["recv_offset_ns"] is None or off < state["recv_offset_ns"]:
                state["recv_offset_ns"] = off
        return t

    def _time(self, msg: Any, state: dict[str, Any], stream: str) -> int | None:
        t = self._boot_ns(msg, state, stream)
        if t is not None:
            return t
        recv = getattr(msg, "_timestamp", None)
        off = state["recv_offset_ns"]
        if recv is None or off is None:
            state["report"].rejected[f"{stream}: no sender time and no clock reference yet"] += 1
            return None
        return max(int(recv * 1e9) - off, 0)

    # --- the runwaynav vision sensor (datasets.vision_mavlink, docs/formats/vision-sensor.md) --
    #: frames whose parts (trigger time, key features, pose) wait for the rest, per decoder
    VISION_PENDING = 64

    @staticmethod
    def _sender(msg: Any) -> tuple[int, int]:
        try:
            return int(msg.get_srcSystem()), int(msg.get_srcComponent())
        except (AttributeError, TypeError):
            return 0, 0

    def _vision_trigger(self, msg: Any, state: dict[str, Any], t_ns: int) -> None:
        """Remember the exposure time of (sender, seq) for the vision fix that follows."""
        trig = state.setdefault("vision_triggers", {})  # (sender, seq) -> (time_usec, t_ns)
        trig[(self._sender(msg), int(msg.seq))] = (int(msg.time_usec), t_ns)
        while len(trig) > self.VISION_PENDING:
            del trig[next(iter(trig))]

    def _vision_mappers(self) -> dict[str, Callable[[Any, dict[str, Any]], list[Record]]]:
        """RWN_KEY arrays and ODOMETRY / VISION_POSITION_ESTIMATE poses of one sender and
        exposure time pair into a VisionFix; its time is the CAMERA_TRIGGER's of the same seq."""

        def fix(state: dict[str, Any], sender: tuple[int, int], parts: dict) -> list[Record]:
            key, (pose, mtype) = parts["key"][0], parts["pose"]
            trig = state.get("vision_triggers", {}).get((sender, key.frame_id))
            if trig is not None and trig[0] != key.time_usec:
                return self._reject(state, f"{_vm.KEY_ARRAY_NAME}: frame {key.frame_id} exposure "
                                    "time differs from its CAMERA_TRIGGER")
            if trig is not None:
                t = trig[1]
            elif key.time_usec > 0:  # the trigger was lost: the same sender clock
                t = state["clock"].to_ns(_vm.KEY_ARRAY_NAME, key.time_usec * _US)
            else:
                return self._reject(state, f"{_vm.KEY_ARRAY_NAME}: no exposure time")
            if not self._stream(state, "VisionFix", mtype, t):
                return []
            return [_vm.vision_fix(pose, key, t, self.camera_name)]

        def part(msg: Any, state: dict[str, Any], kind: str, value: Any) -> list[Record]:
            pending = state.setdefault("vision_parts", {})  # (sender, time_usec) -> parts
            sender = self._sender(msg)
            slot = pending.setdefault((sender, value.time_usec), {})
            if kind in slot:
                return self._reject(state, f"{msg.get_type()}: second {kind} for one frame")
            slot[kind] = (value, msg.get_type())
            if "key" in slot and "pose" in slot:
                del pending[(sender, value.time_usec)]
                return fix(state, sender, slot)
            while len(pending) > self.VISION_PENDING:
                old = pending.pop(next(iter(pending)))
                missing = "pose" if "key" in old else _vm.KEY_ARRAY_NAME
                self._reject(state, f"vision fix incomplete: its {missing} never arrived")
            return []

        def key(msg: Any, state: dict[str, Any]) -> list[Record]:
            if not _vm.is_key_message(msg):
                return []  # somebody else's debug array
            return part(msg, state, "key", _vm.decode_key(msg))

        def odometry(msg: Any, state: dict[str, Any]) -> list[Record]:
            if not _vm.is_vision_odometry(msg):  # an autopilot's or runwaynav live's estimate
                name = "ODOMETRY (not runwaynav vision)"
                state["report"].streams.setdefault(name, StreamStats()).add(
                    int(msg.time_usec) * _US)
                return []
            return part(msg, state, "pose", _vm.decode_odometry(msg))

        def vision_position(msg: Any, state: dict[str, Any]) -> list[Record]:
            return part(msg, state, "pose", _vm.decode_vision_position_estimate(msg))

        return {"DEBUG_FLOAT_ARRAY": key, "ODOMETRY": odometry,
                "VISION_POSITION_ESTIMATE": vision_position}

    def _mappers(self) -> dict[str, Callable[[Any, dict[str, Any]], list[Record]]]:
        def scaled_imu(msg: Any, state: dict[str, Any]) -> list[Record]:
            t = self._time(msg, state, msg.get_type())
            if t is None:
                return []
            f = (msg.xacc * G0 / 1000.0, msg.yacc * G0 / 1000.0, msg.zacc * G0 / 1000.0)
            w = (msg.xgyro / 1000.0, msg.ygyro / 1000.0, msg.zgyro / 1000.0)
            return self._imu(state, msg.get_type(), t, f, w)

        def highres_imu(msg: Any, state: dict[str, Any]) -> list[Record]:
            t = self._time(msg, state, "HIGHRES_IMU")
            if t is None:
                return []
            return self._imu(state, "HIGHRES_IMU", t, (msg.xacc, msg.yacc, msg.zacc),
                             (msg.xgyro, msg.ygyro, msg.zgyro))

        def gps(msg: Any, state: dict[str, Any]) -> list[Record]:
            mtype = msg.get_type()
            # GPS_RAW_INT.time_usec is UNIX or 0 on ArduPilot: use the receive time mapping
            recv = getattr(msg, "_timestamp", None)
            off = state["recv_offset_ns"]
            if recv is None or off is None:
                return self._reject(state, f"{mtype}: no clock reference yet")
            t = max(int(recv * 1e9) - off, 0)
            alt_ell = getattr(msg, "alt_ellipsoid", 0)
            amsl = not alt_ell
            height = (alt_ell if alt_ell else msg.alt) / 1000.0
            vel = msg.vel / 100.0 if msg.vel != 65535 else float("nan")
            cog = math.radians(msg.cog / 100.0) if msg.cog != 65535 else float("nan")
            v = (vel * math.cos(cog), vel * math.sin(cog), 0.0)
            h_acc = getattr(msg, "h_acc", 0) / 1000.0 or (
                msg.eph / 100.0 * 1.0 if msg.eph != 65535 else float("nan"))
            v_acc = getattr(msg, "v_acc", 0) / 1000.0 or (
                msg.epv / 100.0 * 1.5 if msg.epv != 65535 else float("nan"))
            vel_acc = getattr(msg, "vel_acc", 0) / 1000.0 or float("nan")
            return self._gnss(state, mtype, t, fix=msg.fix_type, lat=msg.lat / 1e7,
                              lon=msg.lon / 1e7, height_m=height, v_inN=v, h_acc=h_acc,
                              v_acc=v_acc, vel_acc=vel_acc, sats=msg.satellites_visible,
                              amsl=amsl)

        def gps_input(msg: Any, state: dict[str, Any]) -> list[Record]:
            t = self._time(msg, state, "GPS_INPUT")
            if t is None:
                return []
            return self._gnss(state, "GPS_INPUT", t, fix=msg.fix_type, lat=msg.lat / 1e7,
                              lon=msg.lon / 1e7, height_m=msg.alt, v_inN=(msg.vn, msg.ve, msg.vd),
                              h_acc=msg.horiz_accuracy, v_acc=msg.vert_accuracy,
                              vel_acc=msg.speed_accuracy, sats=msg.satellites_visible, amsl=True)

        def pressure(msg: Any, state: dict[str, Any]) -> list[Record]:
            t = self._time(msg, state, msg.get_type())
            if t is None:
                return []
            return self._baro(state, msg.get_type(), t, msg.press_abs * 100.0,
                              msg.temperature / 100.0)

        def trigger(msg: Any, state: dict[str, Any]) -> list[Record]:
            t = self._time(msg, state, "CAMERA_TRIGGER")
            if t is None:
                return []
            self._vision_trigger(msg, state, t)
            return self._camera(state, "CAMERA_TRIGGER", t, msg.seq)

        def clock_only(msg: Any, state: dict[str, Any]) -> list[Record]:
            self._boot_ns(msg, state, msg.get_type())  # feeds the receive->boot clock mapping
            return []

        def attitude(msg: Any, state: dict[str, Any]) -> list[Record]:
            t = self._time(msg, state, "ATTITUDE")
            if t is None:
                return []
            return self._estimate(state, "ATTITUDE", t, rpy_rad=(msg.roll, msg.pitch, msg.yaw))

        def global_position(msg: Any, state: dict[str, Any]) -> list[Record]:
            t = self._time(msg, state, "GLOBAL_POSITION_INT")
            if t is None:
                return []
            return self._estimate(state, "GLOBAL_POSITION_INT", t, lat=msg.lat / 1e7,
                                  lon=msg.lon / 1e7, height=msg.alt / 1000.0,
                                  v_inN=(msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0))

        def ahrs(msg: Any, state: dict[str, Any]) -> list[Record]:
            t = self._time(msg, state, msg.get_type())
            if t is None:
                return []
            return self._estimate(state, msg.get_type(), t, lat=msg.lat / 1e7, lon=msg.lng / 1e7,
                                  height=msg.altitude, rpy_rad=(msg.roll, msg.pitch, msg.yaw))

        def origin(msg: Any, state: dict[str, Any]) -> list[Record]:
            self._set_origin(state, msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
            return []

        def local_position(msg: Any, state: dict[str, Any]) -> list[Record]:
            t = self._time(msg, state, "LOCAL_POSITION_NED")
            if t is None:
                return []
            return self._estimate(state, "LOCAL_POSITION_NED", t, p_inO=(msg.x, msg.y, msg.z),
                                  v_inN=(msg.vx, msg.vy, msg.vz))

        m: dict[str, Callable[[Any, dict[str, Any]], list[Record]]] = {
            "HIGHRES_IMU": highres_imu, "GPS_RAW_INT": gps, "GPS2_RAW": gps,
            "GPS_INPUT": gps_input, "CAMERA_TRIGGER": trigger,
            "ATTITUDE": attitude, "SYSTEM_TIME": clock_only,
            "GLOBAL_POSITION_INT": global_position, "AHRS2": ahrs, "AHRS3": ahrs,
            "GPS_GLOBAL_ORIGIN": origin, "LOCAL_POSITION_NED": local_position,
        }
        m.update(self._vision_mappers())
        for name in ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU"):
            m[name] = scaled_imu
        for name in ("SCALED_PRESSURE", "SCALED_PRESSURE2", "SCALED_PRESSURE3"):
            m[name] = pressure

        def param_value(msg: Any, state: dict[str, Any]) -> list[Record]:
            self._set_param(state, msg.param_id, msg.param_value)
            return []

        def home_position(msg: Any, state: dict[str, Any]) -> list[Record]:
            self._set_home(state, msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
            return []

        m["PARAM_VALUE"], m["HOME_POSITION"] = param_value, home_position
        return m


class DataflashDecoder(MavlinkDecoder):
    """ArduPilot DataFlash messages to records; times ``TimeUS``/``TimeMS``.

    Only the primary instance (``I == 0`` or the unnumbered message) of IMU, BARO and GPS is
    used. The 2015 format's GPS carries boot time in ``T`` (``TimeMS`` is GPS time of week).
    """

    FORMAT = "dataflash"

    def _time(self, msg: Any, state: dict[str, Any], stream: str, field_: str | None = None) -> int:
        clock: _BootClock = state["clock"]
        names = (field_,) if field_ else ("TimeUS", "TimeMS")
        for name in names:
            value = _field(msg, name)
            if value is None:
                continue
            if name == "TimeUS":
                return clock.to_ns(stream, int(value) * _US)
            return clock.to_ns(stream, int(value) * _MS, _WRAP_MS * _MS)
        raise ValueError(f"{stream} has no time field")

    #: messages whose Roll/Pitch/Yaw (degrees) become an attitude quaternion
    ATTITUDE_TYPES = ("XKF1", "NKF1", "EKF1", "AHR2", "ATT")

    @classmethod
    def batch_columns(cls, mtype: str, columns: dict[str, np.ndarray]) -> dict[str, list]:
        """Values computed for a whole column at once by a reader that has columns
        (:mod:`datasets.logs.dataflash`): the attitude quaternion (:data:`Q_COLUMN`) of the
        :data:`ATTITUDE_TYPES`, None where an angle is not finite. The same numbers as the
        per-message ``quat_wxyz_from_R(R_from_euler(...))`` (``tests/test_mavlink_logs.py``
        compares them), for a few microseconds per message instead of about a hundred."""
        if mtype not in cls.ATTITUDE_TYPES or not all(c in columns for c in ("Roll", "Pitch", "Yaw")):
            return {}
        try:
            rpy = np.stack([np.asarray(columns[c], np.float64) for c in ("Roll", "Pitch", "Yaw")],
                           axis=1)
        except (TypeError, ValueError):  # a damaged FMT made them text: per message
            return {}
        ok = np.all(np.isfinite(rpy), axis=1)
        q: list = [None] * len(rpy)
        if ok.any():
            r, p, y = np.radians(rpy[ok]).T
            R = np.moveaxis(R_from_euler(r, p, y), -1, 0)  # (n, 3, 3)
            for i, qi in zip(np.flatnonzero(ok).tolist(), quat_wxyz_from_R(R)):
                q[i] = qi
        return {Q_COLUMN: q}

    def _mappers(self) -> dict[str, Callable[[Any, dict[str, Any]], list[Record]]]:
        def primary(msg: Any) -> bool:
            return int(_field(msg, "I", 0) or 0) == 0

        def rpy_rad(msg: Any) -> tuple[float, float, float]:
            return tuple(math.radians(a) for a in (msg.Roll, msg.Pitch, msg.Yaw))

        def instance(msg: Any, state: dict[str, Any], field_: str | None = None):
            """(stream name, time, primary?) of a multi-instance message; non-primary
            instances are counted in the report only."""
            mtype = msg.get_type()
            first = primary(msg)
            name = mtype if first else f"{mtype}[{msg.I}]"
            t = self._time(msg, state, name, field_)
            if not first:
                _stats(state["report"].streams, name).add(t)
            return name, t, first

        def imu(msg: Any, state: dict[str, Any]) -> list[Record]:
            name, t, first = instance(msg, state)
            if not first:
                return []
            return self._imu(state, name, t, (msg.AccX, msg.AccY, msg.AccZ),
                             (msg.GyrX, msg.GyrY, msg.GyrZ))

        def baro(msg: Any, state: dict[str, Any]) -> list[Record]:
            name, t, first = instance(msg, state)
            if not first:
                return []
            return self._baro(state, name, t, msg.Press, msg.Temp)

        def gps_record(msg: Any, acc: Any | None, state: dict[str, Any], t: int) -> list[Record]:
            und = getattr(acc, "Und", None) if acc is not None else None
            height = msg.Alt + und if und is not None else msg.Alt
            if und is not None and _finite(und):
                state.setdefault("undulation_m", float(und))
            crs = math.radians(msg.GCrs)
            v = (msg.Spd * math.cos(crs), msg.Spd * math.sin(crs), msg.VZ)
            hdop = getattr(msg, "HDop", float("nan"))
            h_acc = acc.HAcc if acc is not None else hdop * 1.0
            v_acc = acc.VAcc if acc is not None else hdop * 1.5
            vel_acc = acc.SAcc if acc is not None else float("nan")
            return self._gnss(state, msg.get_type(), t, fix=int(msg.Status), lat=msg.Lat,
                              lon=msg.Lng, height_m=height, v_inN=v, h_acc=h_acc, v_acc=v_acc,
                              vel_acc=vel_acc, sats=msg.NSats, amsl=und is None)

        def flush(state: dict[str, Any]) -> list[Record]:
            """Emit a GPS fix still waiting for its GPA (a log without GPA, or the last fix)."""
            pending = state.pop("gps_pending", None)
            return [] if pending is None else gps_record(pending[0], None, state, pending[1])

        def gpa(msg: Any, state: dict[str, Any]) -> list[Record]:
            pending = state.get("gps_pending")
            if not primary(msg) or pending is None:
                return []
            if getattr(msg, "TimeUS", None) != getattr(pending[0], "TimeUS", -1):
                return flush(state)
            state.pop("gps_pending")
            return gps_record(pending[0], msg, state, pending[1])

        def gps(msg: Any, state: dict[str, Any]) -> list[Record]:
            _, t, first = instance(msg, state, "T" if hasattr(msg, "T") else None)
            if not first:
                return []
            out = flush(state)
            if hasattr(msg, "TimeUS"):  # modern logs write GPA right after GPS: pair them
                state["gps_pending"] = (msg, t)
                return out
            return out + gps_record(msg, None, state, t)

        def count_only(msg: Any, state: dict[str, Any]) -> list[Record]:
            name = msg.get_type()
            _stats(state["report"].streams, name).add(self._time(msg, state, name))
            return []

        def cam(msg: Any, state: dict[str, Any]) -> list[Record]:
            mtype = msg.get_type()
            t = self._time(msg, state, mtype)
            return self._camera(state, mtype, t, getattr(msg, "Img", getattr(msg, "I", 0)))

        def ekf(msg: Any, state: dict[str, Any]) -> list[Record]:
            mtype = msg.get_type()
            if int(_field(msg, "C", 0) or 0) != 0:  # other EKF cores (lanes): not used
                return []
            t = self._time(msg, state, mtype)
            if state.get("origin") is None:
                state.setdefault("no_origin", Counter())[mtype] += 1
            return self._estimate(state, mtype, t, p_inO=(msg.PN, msg.PE, msg.PD),
                                  v_inN=(msg.VN, msg.VE, msg.VD),
                                  rpy_rad=rpy_rad(msg), q_of_rpy=getattr(msg, Q_COLUMN, None))

        def pos(msg: Any, state: dict[str, Any]) -> list[Record]:
            t = self._time(msg, state, "POS")
            return self._estimate(state, "POS", t, lat=msg.Lat, lon=msg.Lng, height=msg.Alt)

        def ahr2(msg: Any, state: dict[str, Any]) -> list[Record]:
            t = self._time(msg, state, "AHR2")
            return self._estimate(state, "AHR2", t, lat=msg.Lat, lon=msg.Lng, height=msg.Alt,
                                  rpy_rad=rpy_rad(msg), q_of_rpy=getattr(msg, Q_COLUMN, None))

        def att(msg: Any, state: dict[str, Any]) -> list[Record]:
            t = self._time(msg, state, "ATT")
            return self._estimate(state, "ATT", t,
                                  rpy_rad=rpy_rad(msg), q_of_rpy=getattr(msg, Q_COLUMN, None))

        def orgn(msg: Any, state: dict[str, Any]) -> list[Record]:
            if int(getattr(msg, "Type", 0) or 0) == 0:  # 0: EKF origin, 1: AHRS home
                self._set_origin(state, msg.Lat, msg.Lng, msg.Alt)
            return []

        def parm(msg: Any, state: dict[str, Any]) -> list[Record]:
            self._set_param(state, msg.Name, msg.Value)
            return []

        def cmd(msg: Any, state: dict[str, Any]) -> list[Record]:
            if int(getattr(msg, "CNum", -1)) == 0:  # mission item 0 is home
                self._set_home(state, msg.Lat, msg.Lng, msg.Alt)
            return []

        self._flush = flush
        m: dict[str, Callable[[Any, dict[str, Any]], list[Record]]] = {
            "IMU": imu, "BARO": baro, "GPA": gpa, "GPS": gps, "CAM": cam, "TRIG": cam,
            "XKF1": ekf, "NKF1": ekf, "EKF1": ekf, "POS": pos, "AHR2": ahr2, "ATT": att,
            "ORGN": orgn, "PARM": parm, "CMD": cmd}
        for name in ("IMU2", "IMU3", "BAR2", "BAR3", "GPS2"):  # older logs' secondary sensors
            m[name] = count_only
        return m


class MavlinkLogReader(LogReader):
    """Base of the tlog and DataFlash readers: feeds a file's messages to a :class:`MavlinkDecoder`.

    Args:
        path: the log file.
        **options: passed to the decoder (``gnss_latency_ms``, ``reboot_threshold_s``,
            ``gap_threshold_s``, ``camera_name``).
    """

    DECODER: type[MavlinkDecoder] = MavlinkDecoder

    def __init__(self, path: str | Path, **options: Any) -> None:
        super().__init__(path)
        if not self.path.is_file():
            raise DatasetError(self.path, "no such file")
        if self.path.stat().st_size == 0:
            raise DatasetError(self.path, f"empty file (expected a {self.DECODER.FORMAT} log)")
        self._options = options
        self.DECODER(**options)  # check the options now, not at the first read
        self._report: MavlinkLogReport | None = None
        self._records: list[Record] | None = None
        self._problem: DatasetError | None = None
        self._metadata: dict[str, str] = {}
        self._damage = _Damage()
        self._decoder: MavlinkDecoder | None = None

    def _messages(self) -> Iterator[Any]:
        raise NotImplementedError

    # --- LogReader ---------------------------------------------------------------------------
    def records(self, *, types: tuple[type[Record], ...] | None = None) -> Iterator[Record]:
        self._load()
        assert self._records is not None
        for rec in self._records:
            if types is None or isinstance(rec, types):
                yield rec
        if self._problem is not None:
            raise DatasetError(self._problem.path, self._problem.reason, self._problem.offset,
                               partial=[r for r in self._records
                                        if types is None or isinstance(r, types)])

    @property
    def metadata(self) -> dict[str, str]:
        """Defaults the log implies for its consumers (:meth:`MavlinkDecoder.metadata`)."""
        self._load()
        return dict(self._metadata)

    def report(self) -> MavlinkLogReport:
        """What was found while reading (streams, time events, rejections, warnings)."""
        self._load()
        assert self._report is not None
        return self._report

    def summary(self) -> LogSummary:
        base = super().summary()
        rep = self.report()
        other = {f"{name} ({'used' if name in rep.used.values() else 'not used'})": s.count
                 for name, s in sorted(rep.streams.items())}
        other.update({f"rejected: {reason}": n for reason, n in sorted(rep.rejected.items())})
        return LogSummary(base.path, base.counts, base.start_t_ns, base.end_t_ns, other,
                          base.problem)

    # --- reading -------------------------------------------------------------------------------
    def _load(self) -> None:
        if self._records is not None:
            return
        decoder = self.DECODER(**self._options)
        self._decoder = decoder
        self._report = decoder.report
        self._damage = _Damage()
        out: list[Record] = []
        try:
            for msg in self._messages():
                out.extend(decoder.feed(msg))
        except DatasetError as exc:
            self._problem = exc
        except Exception as exc:  # pymavlink raises bare errors on damaged files
            self._problem = DatasetError(self.path, f"cannot parse past message "
                                         f"{decoder.report.messages}: {type(exc).__name__}: {exc}")
        out.extend(decoder.finish())
        self._metadata = decoder.metadata(out)
        self._damage.into(decoder.report, self.path)
        out.sort(key=lambda r: (getattr(r, "arrival_t_ns", r.t_ns), r.t_ns))
        self._records = out


class TlogReader(MavlinkLogReader):
    """MAVLink telemetry log (``.tlog``): 8-byte receive time stamp + one MAVLink packet, repeated."""

    DECODER = TelemetryDecoder

    def _messages(self) -> Iterator[Any]:
        from pymavlink import mavutil

        # mavlogfile streams the packets; mavlink_connection would pick mavmmaplog, whose index
        # pass at open raises AttributeError on a file truncated inside a packet
        conn = mavutil.mavlogfile(str(self.path), robust_parsing=True, notimestamps=False)
        size = os.path.getsize(self.path)
        try:
            pos = -1
            end = 0  # where the last whole packet (good or bad) ended
            while True:
                msg = conn.recv_msg()
                if msg is not None:
                    end = conn.f.tell()
                    yield msg
                    continue
                here = conn.f.tell()
                if here >= size or here == pos:  # end of file, or no progress: stop
                    if end < size:  # a time stamp or packet cut short
                        self._damage.tail(end, size - end)
                    return
                pos = here
        finally:
            conn.close()

class DataflashReader(MavlinkLogReader):
    """ArduPilot DataFlash binary log (``.bin``): FMT-described records, parsed by
    :mod:`datasets.logs.dataflash` (not pymavlink: its module docstring says why)."""

    DECODER = DataflashDecoder

    def _messages(self) -> Iterator[Any]:
        from datasets.logs import dataflash

        try:
            raw = self.path.read_bytes()
        except OSError as exc:
            raise DatasetError(self.path, f"cannot read the file: {exc}") from exc
        if raw[:2] != DATAFLASH_MAGIC:
            raise DatasetError(self.path, f"not a DataFlash log (starts with {raw[:2]!r}, "
                               f"expected {DATAFLASH_MAGIC!r})", offset=0)
        sc = dataflash.scan(raw)
        damage = self._damage
        for off, n in sc.skipped:
            damage.skipped(off, n)
        for off, reason in sc.bad_formats:
            damage.bad_format(off, reason)
        if sc.tail is not None:
            damage.tail(*sc.tail)
        decoder = self._decoder
        assert isinstance(decoder, DataflashDecoder)
        fed = 0
        for msg in dataflash.messages(raw, sc, decoder.message_types, decoder.batch_columns):
            fed += 1
            yield msg
        decoder.report.messages += sc.n_messages - fed  # the types no record comes from


class _Damage:
    """Byte-level damage a reader stepped over: resynchronisations, dropped FMT records and an
    incomplete last record; :meth:`into` counts them in the report and says them in words."""

    def __init__(self) -> None:
        self.skips: list[tuple[int, int]] = []  # (offset, bytes)
        self.tail_at: tuple[int, int] | None = None  # (offset, bytes)
        self.bad_formats: list[tuple[int, str]] = []  # (offset, reason) of FMT records dropped

    def skipped(self, offset: int, n: int) -> None:
        self.skips.append((offset, n))

    def tail(self, offset: int, n: int) -> None:
        self.tail_at = (offset, n)

    def bad_format(self, offset: int, reason: str) -> None:
        self.bad_formats.append((offset, reason))

    def into(self, report: MavlinkLogReport, path: Path) -> None:
        """Count what was found as rejections and say it in the report's warnings (and log)."""
        found: list[str] = []
        if self.skips:
            report.rejected["damaged bytes skipped (parser resynchronised)"] += len(self.skips)
            total = sum(n for _, n in self.skips)
            found.append(f"{total} damaged byte(s) skipped at {len(self.skips)} place(s), the "
                         f"first at offset {self.skips[0][0]}")
        if self.bad_formats:
            report.rejected["unusable FMT record (its messages skipped)"] += len(self.bad_formats)
            off, reason = self.bad_formats[0]
            found.append(f"{len(self.bad_formats)} damaged FMT record(s) dropped (the first at "
                         f"offset {off}: {reason}): the messages they describe are skipped")
        if self.tail_at is not None:
            report.rejected["incomplete record at the end of the file"] += 1
            off, n = self.tail_at
            found.append(f"the last {n} byte(s) (from offset {off}) are not a complete record: "
                         "the file is truncated or its end is damaged")
        for text in found:
            report.warnings.append(text)
            log.info("%s: %s", path, text)


def is_dataflash(head: bytes) -> bool:
    """DataFlash logs start with the record header 0xA3 0x95 of their first FMT record."""
    return head[:2] == DATAFLASH_MAGIC and len(head) > 2 and head[2] == 0x80
