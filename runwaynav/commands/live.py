"""``runwaynav live``: telemetry in over a live MAVLink link, the fused state out as MAVLink.

    runwaynav live CONNECTION [--out result.mcap] [--send CONNECTION] [--runway NAME|FILE]
                   [--accept-system N] [--signing-key-file KEY] [--duration-s S] ...

``CONNECTION`` is a pymavlink connection string (``udpin:0.0.0.0:14550``, ``tcp:host:5760``,
``/dev/ttyUSB0``). A receiver thread (:class:`datasets.mavlink_link.MavlinkLink`) reads and
decodes the telemetry, filters senders and signing, and queues the records (bounded,
drop-oldest, counted); the navigation filter runs on the main thread, one record at a time in
arrival order as ``runwaynav replay`` feeds a log. Each estimate is sent at once (rate-limited
to ``--rate-hz``) as ODOMETRY and GLOBAL_POSITION_INT with our HEARTBEAT and ESTIMATOR_STATUS
(:mod:`runwaynav.mavlink_out`, ``docs/live.md``), then written to the result MCAP on the same
topics as ``replay``.

The local frame: ``--runway``, else the stand-in site runway at the first 3-D GNSS fix
(:mod:`runwaynav.rig`). Records received before the frame exists are kept (bounded) and fed
once it does. The frame (and the decoder's metadata: baro QNH at that fix, IMU noise of logged
samples) is fixed when the first baro sample after the fix arrives, or 1 s of sender time after
it, so that it is the one ``replay`` of the recording chooses.

Recording: every accepted packet goes to ``PREFIX.received.tlog`` and every packet sent to
``PREFIX.sent.tlog`` (``--record PREFIX``; default the ``--out`` path without ``.mcap``).
``runwaynav replay PREFIX.received.tlog`` reproduces the session's estimates exactly when no
record was dropped and the sender did not reboot (see ``docs/live.md``).

Restarts: a sender reboot (its clock steps back) or more than ``--restart-gap-s`` of sender time
without IMU restarts the filter (a ``live_restart`` event; ODOMETRY ``reset_counter`` + 1).
"""
from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

#: records kept while waiting for the local frame (older ones are dropped, counted)
PRE_ANCHOR_RECORDS = 20_000
#: outputs kept back from the result MCAP while packets are waiting (then written at once)
MAX_UNWRITTEN = 500
#: once behind by more than --max-age-s, drop down to records younger than max age / this
CATCH_UP_FRACTION = 10
#: sender time after the first 3-D fix at which the frame is fixed even without a baro sample
ANCHOR_WAIT_NS = 1_000_000_000


def register(sub) -> None:
    r = sub.add_parser("live", help="live MAVLink telemetry in, fused state out as MAVLink")
    r.add_argument("connection", help="pymavlink connection: udpin:0.0.0.0:14550, tcp:host:port, "
                   "/dev/ttyUSB0")
    r.add_argument("--out", default=None, help="result .mcap (estimates, statuses, events)")
    r.add_argument("--send", default=None, help="pymavlink connection for the output (e.g. "
                   "udpout:127.0.0.1:14551); default: reply on the input connection")
    r.add_argument("--record", default=None, help="prefix of the .received.tlog / .sent.tlog "
                   "recordings (default: --out without .mcap, else live-<UTC time>)")
    r.add_argument("--no-record", action="store_true", help="do not record the packets")
    r.add_argument("--runway", default=None, help="runway name or TOML file (default: a site "
                   "frame at the first 3-D GNSS fix)")
    r.add_argument("--baud", type=int, default=57600, help="serial baud rate")
    r.add_argument("--accept-system", type=int, default=None,
                   help="system id to accept (default: the first HEARTBEAT's)")
    r.add_argument("--accept-component", type=int, default=None, help="component id to accept")
    r.add_argument("--signing-key-file", default=None,
                   help="file holding the 32-byte MAVLink 2 signing key (raw, or 64 hex digits)")
    r.add_argument("--system-id", type=int, default=1, help="our system id (default 1)")
    r.add_argument("--component-id", type=int, default=197,
                   help="our component id (default 197, MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)")
    r.add_argument("--messages", default="odometry,global_position_int",
                   help="per-estimate messages: odometry, global_position_int (comma separated)")
    r.add_argument("--rate-hz", type=float, default=50.0,
                   help="most estimates sent per second (0: every estimate)")
    r.add_argument("--global-position-hz", type=float, default=10.0,
                   help="most GLOBAL_POSITION_INT per second")
    r.add_argument("--status-hz", type=float, default=5.0, help="ESTIMATOR_STATUS rate")
    r.add_argument("--output-timeout-s", type=float, default=0.5,
                   help="no estimate for this long: the output is stale (status says so)")
    r.add_argument("--queue-size", type=int, default=2000,
                   help="records waiting for the filter; beyond it the oldest are dropped")
    r.add_argument("--gnss-latency-ms", type=float, default=None,
                   help="GNSS receiver latency subtracted from fix times (default: the "
                   "telemetry's metadata, e.g. the autopilot's delay parameter; else 0)")
    r.add_argument("--max-age-s", type=float, default=0.5,
                   help="drop (and count) records that waited longer than this for the filter: "
                   "when the machine cannot keep up, the newest data is used (0: never drop)")
    r.add_argument("--restart-gap-s", type=float, default=1.0,
                   help="restart the filter after this much sender time without IMU")
    r.add_argument("--estimator", choices=("graph", "ekf"), default="graph")
    r.add_argument("--config", default=None, help="fusion options TOML")
    from runwaynav.commands.replay import add_integrity_arguments
    add_integrity_arguments(r)
    r.add_argument("--duration-s", type=float, default=None, help="stop after this wall time")
    r.add_argument("--idle-exit-s", type=float, default=None,
                   help="stop after this long without a packet (once one has arrived)")
    r.add_argument("--json", default=None, help="write the session summary JSON here")
    r.set_defaults(func=run)


# --- latency statistics with bounded memory ---------------------------------------------------------
class LatencyHistogram:
    """Latencies in log-spaced bins (1 % wide, 1 µs to 1000 s): percentiles within 1 % with
    flat memory, however long the session."""

    RATIO = 1.01
    MIN_NS = 1_000
    BINS = 2100  # 1 µs * 1.01^2100 > 1000 s

    def __init__(self) -> None:
        import numpy as np

        self._h = np.zeros(self.BINS + 1, dtype=np.int64)
        self._log_ratio = math.log(self.RATIO)
        self.count = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        ns = max(int(ns), 0)
        k = 0 if ns <= self.MIN_NS else int(math.log(ns / self.MIN_NS) / self._log_ratio) + 1
        self._h[min(k, self.BINS)] += 1
        self.count += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile_ms(self, q: float) -> float | None:
        """The upper edge of the bin holding the q-th percentile (capped at the maximum)."""
        import numpy as np

        if self.count == 0:
            return None
        k = int(np.searchsorted(np.cumsum(self._h), max(math.ceil(q / 100.0 * self.count), 1)))
        edge_ns = self.MIN_NS * self.RATIO ** k
        return min(edge_ns, self.max_ns) / 1e6

    def summary(self) -> dict[str, Any]:
        return {"count": self.count, "median": self.percentile_ms(50), "p99": self.percentile_ms(99),
                "max": self.max_ns / 1e6 if self.count else None}


def _signing_key(path: str | None) -> bytes | None:
    from datasets.errors import ConfigError

    if path is None:
        return None
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigError(path, "signing key", f"cannot read: {exc.strerror or exc}") from None
    text = raw.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(raw) == 32:
        return raw
    raise ConfigError(path, "signing key", f"must hold 32 raw bytes or 64 hex digits, got {len(raw)} bytes")


class _Writer:
    """The result MCAP, written as outputs come (same topics as ``runwaynav replay``)."""

    def __init__(self, path: str, metadata: dict[str, str]) -> None:
        from datasets.logs import McapLogWriter
        from fusion.outputs import AidStatus, FilterEvent, SmoothedState, StateEstimate, json_schema

        self._w = McapLogWriter(path, metadata=metadata)
        from fusion import outputs as fo

        self._types = (StateEstimate, SmoothedState, AidStatus, FilterEvent)
        self._integrity = {name: getattr(fo, name) for name in ("IntegrityStatus", "IntegrityEvent")
                           if hasattr(fo, name)}
        self._schemas = {cls: json_schema(cls) for cls in (*self._types, *self._integrity.values())}

    def write(self, o: Any) -> None:
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
        from fusion.outputs import AidStatus, FilterEvent, SmoothedState, StateEstimate

        t = int(max(o.t_ns, 0))
        w = self._w
        if isinstance(o, (StateEstimate, SmoothedState)):
            topic = "/fusion/state" if isinstance(o, StateEstimate) else "/fusion/smoothed"
            w.write_json(topic, f"runwaynav.{type(o).__name__}", self._schemas[type(o)], o.payload(), t)
            msg = PoseInFrame(frame_id="ned")
            msg.timestamp.seconds, msg.timestamp.nanos = t // 1_000_000_000, t % 1_000_000_000
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in o.p_BinN_m)
            qw, qx, qy, qz = (float(v) for v in o.q_BtoN_wxyz)
            msg.pose.orientation.w, msg.pose.orientation.x = qw, qx
            msg.pose.orientation.y, msg.pose.orientation.z = qy, qz
            w.write_foxglove(topic + "/pose", msg, t)
        elif isinstance(o, AidStatus):
            w.write_json(f"/fusion/aid/{o.sensor}", "runwaynav.AidStatus", self._schemas[AidStatus],
                         o.payload(), int(max(o.arrival_t_ns, 0)), t)
        elif isinstance(o, FilterEvent):
            w.write_json("/fusion/events", "runwaynav.FilterEvent", self._schemas[FilterEvent],
                         o.payload(), t)
        elif type(o) is self._integrity.get("IntegrityStatus"):
            w.write_json("/integrity/status", "runwaynav.IntegrityStatus", self._schemas[type(o)],
                         o.payload(), t)
        elif type(o) is self._integrity.get("IntegrityEvent"):
            w.write_json("/integrity/events", "runwaynav.IntegrityEvent", self._schemas[type(o)],
                         o.payload(), t)

    def write_summary(self, summary: dict[str, Any], t_ns: int) -> None:
        self._w.write_json("/live/summary", "runwaynav.LiveSummary", {"type": "object"},
                           summary, max(int(t_ns), 0))

    def close(self) -> None:
        self._w.close()


class LiveSession:
    """The live loop: link in, filter, sender out, recordings. ``run()`` returns the summary."""

    def __init__(self, args: argparse.Namespace) -> None:
        from datasets.errors import ConfigError
        from datasets.mavlink_link import LinkOptions, MavlinkLink
        from fusion.options import FusionOptions, load_fusion_options
        from runwaynav.mavlink_out import OutputOptions

        # import the filter now (GTSAM takes a second to load), not when the first fix arrives
        import fusion.filter  # noqa: F401
        import runwaynav.commands.replay  # noqa: F401
        import runwaynav.rig  # noqa: F401

        self.args = args
        self.options = load_fusion_options(args.config) if args.config else FusionOptions()
        key = _signing_key(args.signing_key_file)
        messages = tuple(m.strip().lower() for m in args.messages.split(",") if m.strip())
        self.out_options = OutputOptions(
            args.system_id, args.component_id, messages, rate_hz=args.rate_hz,
            global_position_hz=args.global_position_hz, status_hz=args.status_hz,
            timeout_s=args.output_timeout_s, signing_key=key)
        lat = args.gnss_latency_ms
        for flag, value, lo, hi in (("--restart-gap-s", args.restart_gap_s, 0.05, 3600.0),
                                    ("--gnss-latency-ms", lat, 0.0, 5000.0),
                                    ("--max-age-s", args.max_age_s, 0.0, 3600.0)):
            if value is not None and not (math.isfinite(value) and lo <= value <= hi):
                raise ConfigError("command line", flag, f"must be within [{lo:g}, {hi:g}], got {value}")
        self.max_age_ns = int(args.max_age_s * 1e9)
        self.too_late = 0
        self._behind = False
        self.pre_fed = 0
        self._first_records: list[Any] = []
        self.integrity_note = ""
        self.integrity: dict[str, Any] = {"statuses": 0, "available": 0, "alerts": 0,
                                          "excluded": [], "last": None}
        if args.no_record:
            self.prefix = None
        elif args.record:
            self.prefix = args.record
        elif args.out:
            self.prefix = str(Path(args.out).with_suffix(""))
        else:
            self.prefix = time.strftime("live-%Y%m%dT%H%M%SZ", time.gmtime())
        self.received_path = f"{self.prefix}.received.tlog" if self.prefix else None
        self.sent_path = f"{self.prefix}.sent.tlog" if self.prefix else None
        own = ((args.system_id, args.component_id),)
        self.link = MavlinkLink(LinkOptions(
            args.connection, baud=args.baud, accept_system=args.accept_system,
            accept_component=args.accept_component, signing_key=key, queue_size=args.queue_size,
            record_to=Path(self.received_path) if self.received_path else None,
            ignore_ids=own))
        self.filt: Any = None
        self.fusion_options = self.options
        self.gnss_shift_ns = 0
        self.rig: Any = None
        self.metadata: dict[str, str] = {}
        self.writer: _Writer | None = None
        self.sender: Any = None
        self._out_conn: Any = None
        self.pre: deque = deque(maxlen=PRE_ANCHOR_RECORDS)
        self.pre_dropped = 0
        self._fix: Any = None
        self._first_t_ns: int | None = None
        self._last_imu_ns: int | None = None
        self.restarts: deque[dict[str, Any]] = deque(maxlen=100)  # the latest; all are counted
        self.restart_count = 0
        self.link_events: Counter = Counter()
        self.sent_latency = LatencyHistogram()
        self.processed_latency = LatencyHistogram()
        self.cpu_latency = LatencyHistogram()
        self.counts: Counter = Counter()
        self.last_t_ns = 0
        self._stop = False
        self._unwritten: list[Any] = []

    # --- output connection ------------------------------------------------------------------
    def _open_output(self) -> None:
        from datasets.errors import DatasetError
        from runwaynav.mavlink_out import StateSender

        if self.args.send:
            from pymavlink import mavutil
            try:
                conn = mavutil.mavlink_connection(self.args.send, baud=self.args.baud,
                                                  source_system=self.args.system_id,
                                                  source_component=self.args.component_id,
                                                  autoreconnect=True)
            except Exception as exc:  # pymavlink raises OSError, ValueError, serial errors
                raise DatasetError(self.args.send, f"cannot open the output link: {exc}") from exc
            self._out_conn = conn

            def write(buf: bytes) -> bool:
                try:
                    conn.write(buf)
                    return True
                except (OSError, ValueError):
                    return False
        else:
            write = self.link.send
        self.sender = StateSender(self.out_options, write, record_to=self.sent_path)

    # --- the frame and the filter ------------------------------------------------------------
    def _anchor_ready(self, rec: Any) -> bool:
        """True once the frame can be fixed as ``replay`` fixes it (see the module doc)."""
        from datasets.records import BaroSample, GnssFix, GnssFixType

        t = int(getattr(rec, "t_ns", 0))
        if self._first_t_ns is None:
            self._first_t_ns = t
        if self._fix is None:
            if isinstance(rec, GnssFix) and rec.fix_type >= GnssFixType.FIX_3D:
                self._fix = rec
            # a given runway needs no fix: start after a while without one (vision-only)
            return self.args.runway is not None and t - self._first_t_ns >= 5 * ANCHOR_WAIT_NS
        if isinstance(rec, BaroSample) and rec.t_ns >= self._fix.t_ns:
            return True
        return t >= self._fix.t_ns + ANCHOR_WAIT_NS

    def _start_filter(self) -> None:
        from runwaynav.commands.replay import make_filter, make_integrity_monitor

        if self.args.integrity or self.args.integrity_config:
            self.filt, note = make_integrity_monitor(
                self.fusion_options, self.args.integrity_config, self.rig.runway, self.metadata,
                self.rig.cameras, self._first_records)
            self.integrity_note = note
        else:
            self.filt = make_filter(self.args.estimator, self.fusion_options, self.rig.runway,
                                    self.metadata, self.rig.cameras)
        self._last_imu_ns = None

    def _anchor(self) -> None:
        """Fix the frame, the metadata and the options as ``replay`` would for the recording,
        then feed the records kept so far."""
        from fusion.outputs import FilterEvent
        from runwaynav.commands.replay import _gnss_latency_ms, options_for_log
        from runwaynav.rig import rig_for_log

        records = list(self.pre)
        self.pre.clear()
        self._first_records = records  # which sensors are there, for the integrity monitor
        self.metadata = self.link.metadata(records)
        latency = _gnss_latency_ms(self.metadata, self.args.gnss_latency_ms)
        self.gnss_shift_ns = int(round(latency * 1e6))
        records = [self._shift(r) for r in records]
        self.fusion_options, notes = options_for_log(self.options, self.metadata)
        self.rig = rig_for_log(self.metadata, records, runway=self.args.runway)
        rw = self.rig.runway
        noise = self.fusion_options.imu.resolved(self.metadata.get("imu_grade"))
        rep = self.link.report
        stream = rep.streams.get(rep.used.get("ImuSample", ""))
        rate_hz = stream.rate_hz if stream is not None and stream.rate_hz > 0 else 100.0
        self.sender.set_frame(rw.frame, float(getattr(rw, "geoid_undulation_m", 0.0)),
                              gyro_var_radps2=float(noise.gyro_noise_density) ** 2 * rate_hz,
                              vision=bool(self.rig.cameras))
        if self.args.out:
            meta = {**self.metadata, "generator": "runwaynav live", "estimator": self.args.estimator,
                    "vision_coupling": self.fusion_options.vision_coupling.value,
                    "connection": self.args.connection, "rig": self.rig.note,
                    "gnss_latency_ms_applied_live": f"{latency:g}"}
            self.writer = _Writer(self.args.out, {k: str(v) for k, v in meta.items()})
            for n in notes:
                self.writer.write(FilterEvent(0, "metadata", n))
        self._start_filter()
        self._first_records = []
        print(f"live: local frame from {self.rig.note}", file=sys.stderr)
        self.pre_fed = len(records)
        for rec in records:
            self._process(rec, None)

    def _shift(self, rec: Any) -> Any:
        """A GNSS fix with capture time ``arrival - latency`` (``replay``'s rule)."""
        from dataclasses import replace

        from datasets.records import GnssFix

        if self.gnss_shift_ns and isinstance(rec, GnssFix):
            return replace(rec, t_ns=max(rec.arrival_t_ns - self.gnss_shift_ns, 0))
        return rec

    def _restart(self, t_ns: int, reason: str) -> None:
        from fusion.outputs import FilterEvent

        self._flush()
        self._finish_filter()
        self.restarts.append({"t_ns": int(t_ns), "reason": reason})
        self.restart_count += 1
        self.sender.reset_counter += 1
        self._start_filter()
        ev = FilterEvent(int(t_ns), "live_restart", reason)
        if self.writer is not None:
            self.writer.write(ev)
        print(f"live: filter restarted at t = {t_ns / 1e9:.3f} s: {reason}", file=sys.stderr)

    def _finish_filter(self) -> None:
        if self.filt is not None and hasattr(self.filt, "finish"):
            for o in self.filt.finish():
                if self.writer is not None:
                    self.writer.write(o)

    # --- per record --------------------------------------------------------------------------
    def _process(self, rec: Any, recv_ns: int | None) -> None:
        import numpy as np

        from datasets.records import ImuSample
        from fusion.outputs import AidStatus, FilterEvent, StateEstimate

        cpu0 = time.thread_time_ns()
        if isinstance(rec, ImuSample):
            last = self._last_imu_ns
            if last is not None and rec.t_ns - last > self.args.restart_gap_s * 1e9:
                self._restart(rec.t_ns, f"{(rec.t_ns - last) / 1e9:.2f} s of sender time without IMU")
            if last is None or rec.t_ns > last:
                self._last_imu_ns = rec.t_ns
            omega = rec.omega_BinB_radps
        else:
            omega = np.zeros(3)
        outs = self.filt.push(rec)
        for o in outs:
            if isinstance(o, StateEstimate):
                self.counts["estimates"] += 1
                if self.sender.estimate(o, omega) and recv_ns is not None and self.sender.sent_ns:
                    self.sent_latency.add(self.sender.sent_ns - recv_ns)
                    self.cpu_latency.add(self.sender.sent_cpu_ns - cpu0)
                self.last_t_ns = max(self.last_t_ns, int(o.t_ns))
            elif isinstance(o, AidStatus):
                self.sender.aid(o.sensor, o.test_ratio)
                self.counts[f"{o.sensor} {'fused' if o.fused else 'rejected ' + o.reason}"] += 1
            elif isinstance(o, FilterEvent):
                self.counts[f"event {o.kind}"] += 1
            elif type(o).__name__ == "IntegrityStatus":
                self.sender.integrity(o)
                ig = self.integrity
                ig["statuses"] += 1
                ig["available"] += bool(o.available)
                ig["alerts"] += bool(o.alert)
                ig["excluded"] = list(o.excluded)
                ig["last"] = {"t_ns": int(o.t_ns), "hpl_m": float(o.hpl_m), "vpl_m": float(o.vpl_m),
                              "hal_m": float(o.hal_m), "val_m": float(o.val_m),
                              "available": bool(o.available), "alert": bool(o.alert)}
        if recv_ns is not None:
            self.processed_latency.add(time.monotonic_ns() - recv_ns)
        if self.writer is not None:
            self._unwritten.extend(outs)
            if len(self._unwritten) >= MAX_UNWRITTEN:
                self._flush()
        self._trim_filter_lists()

    def _flush(self) -> None:
        """Write the outputs kept back (done when no packet is waiting, so that writing never
        delays an estimate; bounded by :data:`MAX_UNWRITTEN`)."""
        if self.writer is not None:
            for o in self._unwritten:
                self.writer.write(o)
        self._unwritten.clear()

    def _trim_filter_lists(self) -> None:
        """The filter keeps per-update timings in plain lists; a live session must not grow."""
        for name in ("update_ms", "output_ms"):
            lst = getattr(self.filt, name, None)
            if isinstance(lst, list) and len(lst) > 20_000:
                del lst[:-10_000]

    def _on_event(self, ev: Any) -> None:
        self.link_events[ev.kind] += 1
        print(f"live: link {ev.kind}: {ev.detail}", file=sys.stderr)
        if ev.kind == "reboot" and self.filt is not None:
            self._restart(max(ev.t_ns, self.last_t_ns), f"sender reboot ({ev.detail})")

    def _on_record(self, rec: Any, recv_ns: int) -> None:
        from datasets.records import AutopilotEstimate

        if isinstance(rec, AutopilotEstimate):  # references, never fused (as in replay)
            self.counts["autopilot estimates (not fused)"] += 1
            return
        if self.filt is None:
            if len(self.pre) == self.pre.maxlen:
                self.pre_dropped += 1
            self.pre.append(rec)
            if self._anchor_ready(rec):
                self._anchor()
            return
        self._process(self._shift(rec), recv_ns)

    # --- main loop ------------------------------------------------------------------------------
    def _age_limit(self, items: list[tuple[int, Any]]) -> int:
        """How old a record of this batch may be (ns, 0: no limit): ``--max-age-s``; once a
        record was too old, a tenth of it until the queue is caught up (the oldest waiting
        record younger than that), so that catching up lands on fresh data rather than settling
        on records just under the limit."""
        if not self.max_age_ns or not items:
            return 0
        catch_up = self.max_age_ns // CATCH_UP_FRACTION
        if self._behind and time.monotonic_ns() - items[0][0] <= catch_up:
            self._behind = False
        return catch_up if self._behind else self.max_age_ns

    def stop(self, *_: Any) -> None:
        self._stop = True

    def run(self) -> dict[str, Any]:
        from datasets.mavlink_link import LinkEvent

        self._open_output()
        self.link.start()
        print(f"live: listening on {self.args.connection}", file=sys.stderr, flush=True)
        t_start = time.monotonic()
        last_packet = None
        try:
            while not self._stop:
                now = time.monotonic()
                if self.args.duration_s is not None and now - t_start >= self.args.duration_s:
                    break
                items = self.link.get_items()
                if not items:  # idle: write what is kept back, then wait for packets
                    self._flush()
                    items = self.link.get_items(timeout_s=0.02)
                limit = self._age_limit(items)
                for recv_ns, item in items:
                    if isinstance(item, LinkEvent):
                        self._on_event(item)
                    elif limit and self.filt is not None and time.monotonic_ns() - recv_ns > limit:
                        self.too_late += 1  # behind: the oldest go, the filter stays current
                        self._behind = True
                    else:
                        self._on_record(item, recv_ns)
                    self.sender.tick()
                if items:
                    last_packet = time.monotonic()
                self.sender.tick()
                if (self.args.idle_exit_s is not None and last_packet is not None
                        and time.monotonic() - last_packet >= self.args.idle_exit_s):
                    break
        finally:
            self.link.close()
            self._flush()
            self._finish_filter()
            summary = self.summary(time.monotonic() - t_start)
            if self.writer is not None:
                self.writer.write_summary(summary, self.last_t_ns)
                self.writer.close()
            self.sender.close()
            if self._out_conn is not None:
                try:
                    self._out_conn.close()
                except OSError:
                    pass
        return summary

    def summary(self, wall_s: float) -> dict[str, Any]:
        st = self.link.stats()
        ss = self.sender.stats if self.sender is not None else None
        return {
            "connection": self.args.connection,
            "wall_s": wall_s,
            "rig": self.rig.note if self.rig is not None else None,
            "link": {"packets": st.packets, "accepted": st.accepted, "records": st.records,
                     "dropped": st.dropped, "lost": st.lost, "reordered": st.reordered,
                     "reboots": st.reboots, "reconnects": st.reconnects, "system": st.system,
                     "queue_high_water": st.queue_high_water,
                     "rejected": dict(sorted(st.rejected.items()))},
            "link_events": dict(self.link_events),
            "before_frame_fed": self.pre_fed,
            "before_frame_dropped": self.pre_dropped,
            "too_late_dropped": self.too_late,
            "restart_count": self.restart_count,
            "restarts": list(self.restarts),
            "sent": {"packets": dict(ss.packets), "failed": ss.failed,
                     "estimates_sent": ss.estimates_sent, "estimates_skipped": ss.estimates_skipped,
                     "stale": ss.stale, "max_gap_s": ss.max_gap_s} if ss else {},
            "latency_sent_ms": self.sent_latency.summary(),
            "latency_processed_ms": self.processed_latency.summary(),
            "latency_cpu_ms": self.cpu_latency.summary(),
            "outputs": dict(sorted(self.counts.items())),
            "integrity": ({**self.integrity, "note": self.integrity_note}
                          if (self.args.integrity or self.args.integrity_config) else None),
            "recordings": {"received": self.received_path, "sent": self.sent_path},
        }


def run(args: argparse.Namespace) -> int:
    session = LiveSession(args)
    previous = {s: signal.signal(s, session.stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        summary = session.run()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    link, sent, lat = summary["link"], summary["sent"], summary["latency_sent_ms"]
    print(f"live {args.connection}: {summary['wall_s']:.1f} s, {link['accepted']} packets accepted, "
          f"{link['records']} records ({link['dropped']} dropped from the queue, "
          f"{summary['too_late_dropped']} too late, {link['lost']} lost, "
          f"{link['reordered']} reordered), {summary['outputs'].get('estimates', 0)} estimates, "
          f"{sent.get('estimates_sent', 0)} sent, {summary['restart_count']} restart(s)")
    if lat["count"]:
        print(f"  latency packet in -> estimate out: median {lat['median']:.2f} ms, "
              f"p99 {lat['p99']:.2f} ms, max {lat['max']:.2f} ms")
    ig = summary.get("integrity")
    if ig and ig["last"]:
        last = ig["last"]
        print(f"  integrity: {ig['statuses']} statuses, available {ig['available']}, alerts "
              f"{ig['alerts']}, excluded {', '.join(ig['excluded']) or 'none'}; last HPL "
              f"{last['hpl_m']:.1f} m / HAL {last['hal_m']:.0f} m, VPL {last['vpl_m']:.1f} m / "
              f"VAL {last['val_m']:.0f} m")
    if link["rejected"]:
        print("  rejected: " + ", ".join(f"{k} {v}" for k, v in link["rejected"].items()))
    if summary["rig"] is None:
        print("  no local frame: no 3-D GNSS fix received (no estimate)")
    return 0
