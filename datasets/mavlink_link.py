"""Live MAVLink telemetry in: a pymavlink connection read in a background thread, as records.

Messages are decoded by exactly the code that reads ``.tlog`` files
(:class:`datasets.logs.mavlink_log.TelemetryDecoder`), so a live session and the replay of its
recording give the same records. The link is built to survive a real radio link:

- only the configured system (and component) is accepted; without one, the link locks onto the
  first system that sends a HEARTBEAT other than a ground station's; everything else is a
  counted rejection;
- with a signing key, packets that are unsigned, badly signed or replayed (old timestamp) are
  rejected by the MAVLink 2 signing check and counted. The check is ours
  (:func:`_checked_signature`): pymavlink's records a stream's timestamp before it verifies the
  signature, so a single forged packet with a future timestamp would lock the genuine sender
  out; and the connection is MAVLink 2 from the start, because pymavlink's switch from 1 to 2
  on the first MAVLink 2 packet builds a new parser without the signing set-up;
- malformed packets (CRC errors, truncated frames, unknown ids) are counted and skipped;
- over UDP each datagram is parsed whole (:meth:`MavlinkLink.receive_datagram`): what follows
  its last whole packet (garbage with a false frame start, a frame cut short) is dropped and
  counted in bytes, never joined to the next datagram, whose first packet it would swallow
  (packets never span datagrams; over serial and TCP they do span reads, so there the parser
  keeps its buffer);
- decoded records wait in a bounded queue: when the consumer falls behind the oldest are dropped
  and counted, so a flood cannot grow memory;
- every accepted packet is written to a ``.tlog`` recording (receive stamp + bytes) when asked,
  which :class:`~datasets.logs.mavlink_log.TlogReader` replays;
- duplicated packets (same sender, sequence number and bytes within the last
  ``DUPLICATE_WINDOW`` packets of that sender) are rejected and counted; gaps in a sender's
  sequence numbers are counted as lost packets, steps back as reordered ones;
- a sender that reboots (its clock steps back by more than a second, see ``TelemetryDecoder``)
  and a link that falls silent for ``silence_s`` and comes back are reported to the consumer as
  :class:`LinkEvent` items in the queue, in order with the records around them;
- a connection that fails (a serial adapter unplugged, a TCP peer gone) is reopened every
  ``reconnect_s`` until it works again (``LinkEvent`` ``link_lost`` / ``link_restored``).

The consumer calls :meth:`MavlinkLink.get` (records only) or :meth:`MavlinkLink.get_items`
(``(receive time, record or event)`` pairs; the receive time is ``time.monotonic_ns()`` when the
packet was parsed, for latency measurements). Both wake as soon as something arrives.
"""
from __future__ import annotations

import hashlib
import socket
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Union

from datasets.errors import ConfigError, DatasetError
from datasets.logs.mavlink_log import MAX_TIME_EVENTS, TelemetryDecoder
from datasets.records import Record

#: a repeated packet is recognised among this many recent packets of the same sender
DUPLICATE_WINDOW = 64
#: MAV_TYPE of a ground control station: its HEARTBEAT does not lock the link
MAV_TYPE_GCS = 6
#: UDP socket receive buffer asked for, bytes (the kernel may cap it: net.core.rmem_max)
UDP_RECEIVE_BUFFER = 4 * 1024 * 1024
#: the decoder's report keeps this many of the latest clock events on a live link (bounded)
_KEEP_TIME_EVENTS = 500
#: the list is trimmed to :data:`_KEEP_TIME_EVENTS` this many events before the report's bound
#: (``MAX_TIME_EVENTS``), beyond which it would only count them: a packet adds at most one
_TIME_EVENT_ROOM = 8


#: rejection kind (counted in bytes) of what a datagram held after its last whole packet
DATAGRAM_TAIL = "bytes after the last whole packet of a datagram (dropped)"


def _is_datagram(conn: Any) -> bool:
    """True for a UDP connection: each datagram holds whole packets."""
    port = getattr(conn, "port", None)
    return isinstance(port, socket.socket) and port.type == socket.SOCK_DGRAM


def _initial_expected_length(mav: Any) -> int:
    """What a fresh pymavlink parser expects first: a MAVLink 1 header and its checksum."""
    import sys

    return getattr(sys.modules.get(type(mav).__module__), "HEADER_LEN_V1", 6) + 2


def _checked_signature(mav: Any, key: bytes) -> Callable[[Any, int, int], bool]:
    """A MAVLink 2 signature check for ``mav`` (pymavlink's parser) that verifies the signature
    *before* it looks at or records the timestamp; the timestamp rules are MAVLink's: per
    (link id, system, component) stream strictly increasing, and a new stream at most one
    minute behind our own timestamp."""
    signing = mav.signing

    def check(msgbuf: Any, src_system: int, src_component: int) -> bool:
        buf = bytes(msgbuf)
        if hashlib.sha256(key + buf[:-6]).digest()[:6] != buf[-6:]:
            return False
        timestamp = int.from_bytes(buf[-12:-6], "little")
        stream = (buf[-13], src_system, src_component)
        last = signing.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            return False  # a replayed (or reordered) packet
        if last is None and timestamp + 6000 * 1000 < signing.timestamp:
            return False  # a new stream more than a minute old
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True

    return check


@dataclass(frozen=True)
class LinkOptions:
    """Settings of a live MAVLink input.

    Attributes:
        connection: pymavlink connection string (``udpin:127.0.0.1:14550``, ``tcp:host:5760``,
            ``/dev/ttyUSB0``...).
        baud: serial baud rate (serial connections only).
        accept_system: MAVLink system id to accept; None locks onto the first HEARTBEAT's that
            is not a ground station's (``MAV_TYPE_GCS``).
        accept_component: component id to accept; None accepts any of the system's.
        signing_key: 32-byte MAVLink 2 signing key; when set, only correctly signed packets are
            accepted.
        queue_size: records held for the consumer; beyond it the oldest are dropped (counted).
        record_to: write every accepted packet to this ``.tlog`` file.
        gnss_latency_ms: passed to the decoder (see ``TelemetryDecoder``).
        poll_s: how long the receiver thread waits for a packet before checking for close().
        ignore_ids: (system, component) pairs whose packets are dropped without counting as
            wrong senders: our own output echoed back by a router.
        silence_s: no packet for this long is reported as a ``silence`` event (and the packet
            that ends it as ``resumed``).
        reconnect_s: wait between attempts to reopen a connection that failed.
        camera_name: the camera name given to decoded exposures and vision fixes (the name the
            filter's ``cameras`` mapping knows the camera by).
    """

    connection: str
    baud: int = 57600
    accept_system: int | None = None
    accept_component: int | None = None
    signing_key: bytes | None = None
    queue_size: int = 10_000
    record_to: Path | None = None
    gnss_latency_ms: float = 0.0
    poll_s: float = 0.05
    ignore_ids: tuple[tuple[int, int], ...] = ()
    silence_s: float = 1.0
    reconnect_s: float = 0.5
    camera_name: str = "cam0"

    def __post_init__(self) -> None:
        if not self.connection or not isinstance(self.connection, str):
            raise ConfigError("link", "connection", "a pymavlink connection string is required")
        for name in ("accept_system", "accept_component"):
            value = getattr(self, name)
            if value is not None and not 1 <= int(value) <= 255:
                raise ConfigError("link", name, f"must be within [1, 255], got {value}")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ConfigError("link", "signing_key", "must be exactly 32 bytes")
        if not 1 <= self.queue_size <= 10_000_000:
            raise ConfigError("link", "queue_size", f"must be within [1, 1e7], got {self.queue_size}")
        if not 0.001 <= self.poll_s <= 5.0:
            raise ConfigError("link", "poll_s", f"must be within [0.001, 5] s, got {self.poll_s}")
        if not 0.01 <= self.silence_s <= 3600:
            raise ConfigError("link", "silence_s", f"must be within [0.01, 3600] s, got {self.silence_s}")
        if not 0.01 <= self.reconnect_s <= 60:
            raise ConfigError("link", "reconnect_s", f"must be within [0.01, 60] s, got {self.reconnect_s}")


@dataclass(frozen=True)
class LinkEvent:
    """Something that happened on the link, queued in order with the records.

    Attributes:
        kind: ``reboot`` (the sender's clock restarted), ``silence`` (no packet for
            ``silence_s``), ``resumed`` (the first packet after a silence), ``link_lost`` (the
            connection failed), ``link_restored`` (reopened).
        detail: words for a log.
        t_ns: sender time (decoder timeline) where known, else -1.
    """

    kind: str
    detail: str
    t_ns: int = -1


Item = Union[Record, LinkEvent]


@dataclass
class LinkStats:
    """Counters of a live link (a snapshot from :meth:`MavlinkLink.stats`).

    Attributes:
        packets: packets parsed (good and bad).
        accepted: packets from the accepted system that reached the decoder.
        records: records produced.
        dropped: records dropped because the consumer fell behind.
        rejected: reason -> count (wrong system, signing, malformed, duplicates, decoder
            rejections).
        system: the system id accepted (configured or locked onto).
        queue_high_water: the most records that were waiting at once.
        lost: packets missing from the accepted senders' sequence numbers (an estimate: a
            reordered packet counts as lost when its gap is seen, and is then counted as
            ``reordered`` too).
        reordered: packets that arrived after a later one of the same sender.
        reboots: sender reboots seen (decoder clock).
        reconnects: times the connection was reopened after failing.
        sent: packets written with :meth:`MavlinkLink.send`.
    """

    packets: int = 0
    accepted: int = 0
    records: int = 0
    dropped: int = 0
    rejected: Counter = field(default_factory=Counter)
    system: int | None = None
    queue_high_water: int = 0
    lost: int = 0
    reordered: int = 0
    reboots: int = 0
    reconnects: int = 0
    sent: int = 0


class MavlinkLink:
    """Receive MAVLink telemetry in a background thread; :meth:`get` returns the new records.

    Use as a context manager (``with MavlinkLink(LinkOptions("udpin:127.0.0.1:14550")) as link``)
    or call :meth:`start` / :meth:`close`.
    """

    def __init__(self, options: LinkOptions) -> None:
        self.options = options
        self._decoder = TelemetryDecoder(gnss_latency_ms=options.gnss_latency_ms,
                                         camera_name=options.camera_name)
        self._queue: deque[tuple[int, Item]] = deque()
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)
        self._send_lock = threading.Lock()
        self._stats = LinkStats(system=options.accept_system)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: Any = None
        self._record_fh: Any = None
        self._error: BaseException | None = None
        self._recent: dict[tuple[int, int], deque[bytes]] = {}
        self._last_seq: dict[tuple[int, int], int] = {}
        self._n_time_events = 0
        self._n_reboots_dropped = 0
        self._last_packet_ns: int | None = None
        self._silent = False

    # --- life cycle ----------------------------------------------------------------------------
    def _open(self) -> Any:
        from pymavlink import mavutil

        conn = mavutil.mavlink_connection(
            self.options.connection, baud=self.options.baud, robust_parsing=True,
            source_system=255, source_component=190, autoreconnect=True)
        return self._configured(conn)

    @classmethod
    def offline(cls, options: LinkOptions) -> "MavlinkLink":
        """A link with a parser but no connection and no receiver thread: feed it datagrams
        with :meth:`receive_datagram` (tests and the ``link`` fuzz target)."""
        from pymavlink import mavutil

        link = cls(options)
        conn = mavutil.mavfile(None, options.connection, source_system=255, source_component=190)
        conn.robust_parsing = conn.mav.robust_parsing = True
        link._conn = link._configured(conn)
        return link

    def _configured(self, conn: Any) -> Any:
        """Signing check and UDP receive buffer of a new connection."""
        if self.options.signing_key is not None:
            # MAVLink 2 from the start: pymavlink switches a MAVLink 1 connection to 2 on the
            # first MAVLink 2 byte by building a new parser, which silently drops the signing
            # set-up (every packet would then pass). Signing needs MAVLink 2 anyway.
            if getattr(conn, "WIRE_PROTOCOL_VERSION", "2.0") != "2.0":
                conn.auto_mavlink_version(b"\xfd")
            conn.setup_signing(self.options.signing_key, sign_outgoing=False,
                               allow_unsigned_callback=None)
            conn.mav.check_signature = _checked_signature(conn.mav, self.options.signing_key)
        port = getattr(conn, "port", None)
        if isinstance(port, socket.socket) and port.type == socket.SOCK_DGRAM:
            try:  # room for a burst while the consumer holds the interpreter (GTSAM update)
                port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RECEIVE_BUFFER)
            except OSError:
                pass
        return conn

    def start(self) -> "MavlinkLink":
        try:
            self._conn = self._open()
        except Exception as exc:  # pymavlink raises OSError, ValueError, serial errors...
            raise DatasetError(self.options.connection, f"cannot open the link: {exc}") from exc
        if self.options.record_to is not None:
            try:
                self._record_fh = open(self.options.record_to, "wb")
            except OSError as exc:
                self._conn.close()
                raise DatasetError(self.options.record_to, f"cannot write the recording: {exc}") from exc
        self._thread = threading.Thread(target=self._run, name="mavlink-link", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the receiver and close the connection and the recording."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
        with self._lock:
            if self._record_fh is not None:
                self._record_fh.close()
                self._record_fh = None

    def __enter__(self) -> "MavlinkLink":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- consumer side ----------------------------------------------------------------------------
    def get_items(self, timeout_s: float = 0.0) -> list[tuple[int, Item]]:
        """``(receive time ns, record or LinkEvent)`` pairs received since the last call, in
        arrival order; waits up to ``timeout_s`` for the first (woken as soon as one arrives).
        The receive time is ``time.monotonic_ns()`` when the packet was parsed."""
        with self._ready:
            if not self._queue and timeout_s > 0:
                self._ready.wait_for(lambda: bool(self._queue) or self._stop.is_set(),
                                     timeout=timeout_s)
            out = list(self._queue)
            self._queue.clear()
        if self._error is not None and not out:
            raise DatasetError(self.options.connection, f"link failed: {self._error}")
        return out

    def get(self, timeout_s: float = 0.0) -> list[Record]:
        """All records received since the last call (waits up to ``timeout_s`` for the first)."""
        return [item for _, item in self.get_items(timeout_s) if not isinstance(item, LinkEvent)]

    def send(self, buf: bytes) -> bool:
        """Write a packet on the input connection (replies to the sender); False if it failed
        (no peer known yet, the connection is down)."""
        conn = self._conn
        if conn is None:
            return False
        try:
            with self._send_lock:
                conn.write(buf)
        except (OSError, ValueError):
            return False
        with self._lock:
            self._stats.sent += 1
        return True

    def stats(self) -> LinkStats:
        """A snapshot of the counters (decoder rejections included)."""
        with self._lock:
            s = self._stats
            rejected = Counter(s.rejected)
            rejected.update(self._decoder.report.rejected)
            return LinkStats(s.packets, s.accepted, s.records, s.dropped, rejected, s.system,
                             s.queue_high_water, s.lost, s.reordered, s.reboots, s.reconnects,
                             s.sent)

    @property
    def report(self):
        """The decoder's report (streams, time events, warnings) so far."""
        return self._decoder.report

    def metadata(self, records: list[Record]) -> dict[str, str]:
        """What the telemetry so far implies for a consumer (the decoder's ``metadata``: IMU
        noise of logged samples, baro QNH at the first 3-D fix, ...), as a ``.tlog`` reader
        gives it; empty when the decoder offers none."""
        with self._lock:
            fn = getattr(self._decoder, "metadata", None)
            return dict(fn(records)) if fn is not None else {}

    # --- receiver thread ------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            conn = self._conn
            if _is_datagram(conn):
                if not self._run_datagram(conn):
                    return
                continue
            try:
                msg = conn.recv_match(blocking=True, timeout=self.options.poll_s)
            except Exception as exc:  # the connection failed: reopen it until it works
                self._reconnect(exc)
                continue
            now = time.monotonic_ns()
            if msg is None:
                self._check_silence(now)
                continue
            try:
                self._handle(msg, now)
            except Exception as exc:  # keep the reason for the consumer; never die silently
                self._error = exc
                with self._ready:
                    self._ready.notify_all()
                return

    def _run_datagram(self, conn: Any) -> bool:
        """One turn of the receiver on a datagram transport (UDP): one datagram, whole.
        False if handling failed (the reason is kept for the consumer)."""
        try:
            # pymavlink's UDP server adds the sender to ``conn.clients`` in ``recv`` while
            # ``write`` iterates over that set: the two must not overlap (``send`` from the
            # main thread raised "Set changed size during iteration" in a live session)
            with self._send_lock:
                data = conn.recv()
            if not data:
                conn.select(self.options.poll_s)
                with self._send_lock:
                    data = conn.recv()
        except Exception as exc:  # the connection failed: reopen it until it works
            self._reconnect(exc)
            return True
        now = time.monotonic_ns()
        if not data:
            self._check_silence(now)
            return True
        try:
            self.receive_datagram(bytes(data), now)
        except Exception as exc:  # keep the reason for the consumer; never die silently
            self._error = exc
            with self._ready:
                self._ready.notify_all()
            return False
        return True

    def receive_datagram(self, data: bytes, now: int = 0) -> int:
        """Parse and handle every packet of one datagram; returns how many were parsed.

        Over UDP a packet never spans datagrams, so whatever the parser holds after the last
        whole packet (a false frame start in garbage, a frame cut short) is dropped here and
        counted (``DATAGRAM_TAIL``, in bytes), instead of being joined to the next datagram's
        bytes, which would swallow that datagram's first packet. The receiver thread calls this
        for each datagram; it needs only ``self._conn``'s parser, no socket (the fuzz target
        ``link`` feeds it directly). Stream transports (serial, TCP) keep the parser's buffer:
        there frames do span reads.
        """
        conn = self._conn
        if conn.first_byte:
            conn.auto_mavlink_version(data)  # may switch to a MAVLink 2 parser
        mav = conn.mav
        msgs = []
        msg = mav.parse_char(data)
        while msg is not None:
            conn.post_message(msg)
            msgs.append(msg)
            msg = mav.parse_char(b"")
        left = mav.buf_len()
        if left:
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = _initial_expected_length(mav)
            with self._lock:
                self._stats.rejected[DATAGRAM_TAIL] += left
        for msg in msgs:
            self._handle(msg, now)
        return len(msgs)

    def _reconnect(self, exc: BaseException) -> None:
        now = time.monotonic_ns()
        self._push(now, LinkEvent("link_lost", f"{type(exc).__name__}: {exc}"))
        try:
            self._conn.close()
        except Exception:  # already broken
            pass
        while not self._stop.wait(self.options.reconnect_s):
            try:
                self._conn = self._open()
            except Exception:  # still down
                continue
            with self._lock:
                self._stats.reconnects += 1
            self._push(time.monotonic_ns(), LinkEvent("link_restored", self.options.connection))
            return

    def _check_silence(self, now: int) -> None:
        last = self._last_packet_ns
        if last is not None and not self._silent and now - last > self.options.silence_s * 1e9:
            self._silent = True
            self._push(now, LinkEvent("silence", f"no packet for {(now - last) / 1e9:.2f} s"))

    def _push(self, now: int, item: Item) -> None:
        with self._ready:
            self._enqueue(now, item)
            self._ready.notify_all()

    def _enqueue(self, now: int, item: Item) -> None:
        st = self._stats
        if len(self._queue) >= self.options.queue_size:
            self._queue.popleft()
            st.dropped += 1
        self._queue.append((now, item))
        st.queue_high_water = max(st.queue_high_water, len(self._queue))

    def _handle(self, msg: Any, now: int = 0) -> None:
        with self._ready:  # the decoder and counters are shared with stats()/get()
            self._handle_locked(msg, now or time.monotonic_ns())
            if self._queue:
                self._ready.notify_all()

    def _duplicate_or_sequence(self, msg: Any, src: int, comp: int) -> bool:
        """True if ``msg`` repeats a recent packet of its sender; counts lost/reordered ones."""
        key = (src, comp)
        buf = bytes(msg.get_msgbuf())
        recent = self._recent.setdefault(key, deque(maxlen=DUPLICATE_WINDOW))
        if buf in recent:
            return True
        recent.append(buf)
        seq = msg.get_seq()
        last = self._last_seq.get(key)
        if last is not None:
            step = (seq - last) % 256
            if step == 0 or step > 128:  # behind the newest: a late (reordered) packet
                self._stats.reordered += 1
                return False
            self._stats.lost += step - 1
        self._last_seq[key] = seq
        return False

    def _handle_locked(self, msg: Any, now: int) -> None:
        st = self._stats
        st.packets += 1
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._decoder.feed(msg)  # counted as a malformed packet by the decoder
            return
        if mtype.startswith("UNKNOWN_"):  # an id the dialect does not know (no source system)
            st.rejected["unknown message id"] += 1
            return
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if (src, comp) in self.options.ignore_ids:
            st.rejected["own packet echoed back"] += 1
            return
        if st.system is None:
            if mtype != "HEARTBEAT" or src == 0:
                st.rejected["before the first HEARTBEAT"] += 1
                return
            if getattr(msg, "type", None) == MAV_TYPE_GCS:  # a ground station is not the vehicle
                st.rejected["ground station HEARTBEAT (not locked onto)"] += 1
                return
            st.system = src
        if src != st.system:
            st.rejected[f"wrong system id {src}"] += 1
            return
        if self.options.accept_component is not None and comp != self.options.accept_component:
            st.rejected[f"wrong component id {comp}"] += 1
            return
        if self._duplicate_or_sequence(msg, src, comp):
            st.rejected["duplicate packet"] += 1
            return
        st.accepted += 1
        if self._silent:
            self._silent = False
            gap = (now - (self._last_packet_ns or now)) / 1e9
            self._enqueue(now, LinkEvent("resumed", f"packets again after {gap:.2f} s"))
        self._last_packet_ns = now
        if self._record_fh is not None:
            stamp = int(getattr(msg, "_timestamp", time.time()) * 1e6)
            self._record_fh.write(stamp.to_bytes(8, "big") + bytes(msg.get_msgbuf()))
        report = self._decoder.report
        events = report.time_events
        # a reordering link adds a time event per late packet: keep the latest, and keep the
        # list below the report's own bound (MAX_TIME_EVENTS), past which the report only
        # counts new events, so that this packet's reboot is still seen in the list
        if len(events) >= MAX_TIME_EVENTS - _TIME_EVENT_ROOM:
            del events[:-_KEEP_TIME_EVENTS]
            self._n_time_events = len(events)
        records = self._decoder.feed(msg)
        for ev in events[self._n_time_events:]:
            if ev.kind == "reboot":
                st.reboots += 1
                self._enqueue(now, LinkEvent("reboot", ev.detail, ev.t_ns))
        self._n_time_events = len(events)
        missed = report.time_events_dropped["reboot"] - self._n_reboots_dropped
        if missed > 0:  # not kept by the report (cannot happen with the room above): still told
            self._n_reboots_dropped += missed
            st.reboots += missed
            for _ in range(missed):
                self._enqueue(now, LinkEvent("reboot", "sender clock stepped back (event not "
                                             "kept by the report)", -1))
        for rec in records:
            self._enqueue(now, rec)
        st.records += len(records)
