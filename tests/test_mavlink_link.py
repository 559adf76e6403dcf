"""Live MAVLink input on loopback: real UDP sockets, a sender thread, bounded and filtered."""
import socket
import struct
import threading
import time

import pytest

from datasets.errors import ConfigError
from datasets.logs import TlogReader
from datasets.mavlink_link import LinkOptions, MavlinkLink
from datasets.records import GnssFix, ImuSample


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _mav(system=1, key=None, version=2):
    if version == 2:
        from pymavlink.dialects.v20 import ardupilotmega as mod
    else:
        from pymavlink.dialects.v10 import ardupilotmega as mod
    m = mod.MAVLink(None, srcSystem=system, srcComponent=1)
    if key is not None:
        m.signing.secret_key = key
        m.signing.sign_outgoing = True
        m.signing.link_id = 0
        m.signing.timestamp = int((time.time() - 1420070400) * 100000)
    return mod, m


def _stream(m, n=100, t0_ms=1000, heartbeat_every=None):
    """HEARTBEAT, then n SCALED_IMU at 50 Hz with a GPS fix every 10 (and more heartbeats)."""
    mod = m.__class__.__module__
    out = [m.heartbeat_encode(1, 3, 0, 0, 4, 3).pack(m)]
    for k in range(n):
        if heartbeat_every and k and k % heartbeat_every == 0:
            out.append(m.heartbeat_encode(1, 3, 0, 0, 4, 3).pack(m))
        out.append(m.scaled_imu_encode(t0_ms + 20 * k, 0, 0, -1000, 1, 2, 3, 0, 0, 0).pack(m))
        if k % 10 == 0:
            out.append(m.gps_raw_int_encode(0, 3, int(44.18e7), int(1.62e7), 150_000, 80, 120,
                                            2500, 9000, 12).pack(m))
    del mod
    return out


def _send(port, packets, gap_s=0.0005):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for p in packets:
            s.sendto(p, ("127.0.0.1", port))
            if gap_s:
                time.sleep(gap_s)


def _collect(link, want, timeout_s=5.0):
    got = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and len(got) < want:
        got += link.get(timeout_s=0.05)
    return got


def test_live_records_equal_replay_of_the_recording(tmp_path):
    port = _free_port()
    rec = tmp_path / "live.tlog"
    _, m = _mav()
    packets = _stream(m)
    with MavlinkLink(LinkOptions(f"udpin:127.0.0.1:{port}", record_to=rec)) as link:
        time.sleep(0.1)
        _send(port, packets)
        got = _collect(link, 100)
        stats = link.stats()
    imu = [r for r in got if isinstance(r, ImuSample)]
    assert len(imu) == 100 and stats.system == 1 and stats.dropped == 0
    assert imu[0].t_ns == 1_000_000_000 and imu[-1].t_ns == 1_000_000_000 + 99 * 20_000_000
    assert [r for r in got if isinstance(r, GnssFix)]
    replay = [r for r in TlogReader(rec).read_all() if isinstance(r, ImuSample)]
    assert replay == imu  # the recording replays to the same records


def test_only_the_accepted_system_gets_through():
    port = _free_port()
    _, a = _mav(system=1)
    _, b = _mav(system=7)
    with MavlinkLink(LinkOptions(f"udpin:127.0.0.1:{port}", accept_system=1)) as link:
        time.sleep(0.1)
        _send(port, _stream(b, 30) + _stream(a, 30))
        got = _collect(link, 30)
        time.sleep(0.1)
        stats = link.stats()
    assert len([r for r in got if isinstance(r, ImuSample)]) == 30
    assert stats.rejected["wrong system id 7"] == 34  # heartbeat + 30 IMU + 3 GPS


def test_signing_accepts_signed_rejects_unsigned_forged_and_replayed():
    key = bytes(range(32))
    port = _free_port()
    _, good = _mav(key=key)
    _, forged = _mav(key=bytes(32))
    _, plain = _mav()
    signed = _stream(good, 20)
    with MavlinkLink(LinkOptions(f"udpin:127.0.0.1:{port}", accept_system=1,
                                 signing_key=key)) as link:
        time.sleep(0.1)
        _send(port, signed)
        got = _collect(link, 20)
        _send(port, _stream(plain, 20) + _stream(forged, 20) + signed[5:10])  # replay at the end
        time.sleep(0.3)
        late = link.get()
        stats = link.stats()
    assert len([r for r in got if isinstance(r, ImuSample)]) == 20
    assert not late
    bad = sum(n for k, n in stats.rejected.items() if "malformed" in k)
    assert bad >= 20 + 20 + 5


def test_flood_is_bounded_and_counted():
    port = _free_port()
    _, m = _mav()
    packets = _stream(m, 3000)
    with MavlinkLink(LinkOptions(f"udpin:127.0.0.1:{port}", queue_size=200)) as link:
        time.sleep(0.1)
        _send(port, packets, gap_s=0.00002)
        time.sleep(0.5)
        stats = link.stats()
        got = link.get()
    assert len(got) <= 200 and stats.queue_high_water <= 200
    assert stats.records == stats.dropped + len(got)
    assert stats.dropped > 0


def test_garbage_datagrams_do_not_stop_the_link():
    port = _free_port()
    _, m = _mav()
    with MavlinkLink(LinkOptions(f"udpin:127.0.0.1:{port}")) as link:
        time.sleep(0.1)
        # a false frame start swallows the next packets until its CRC fails: the parser then
        # resynchronises, and the next HEARTBEAT locks the link
        _send(port, [b"\xfd\x09garbage" * 3, b"\x00" * 50, bytes(range(256))])
        _send(port, _stream(m, 60, heartbeat_every=10))
        got = _collect(link, 50, timeout_s=2.0)
        stats = link.stats()
    assert len([r for r in got if isinstance(r, ImuSample)]) >= 45
    assert sum(n for k, n in stats.rejected.items() if "malformed" in k) >= 2


@pytest.mark.parametrize("kw, key", [
    ({"connection": ""}, "connection"),
    ({"accept_system": 0}, "accept_system"),
    ({"signing_key": b"short"}, "signing_key"),
    ({"queue_size": 0}, "queue_size"),
])
def test_bad_options(kw, key):
    args = {"connection": "udpin:127.0.0.1:14550", **kw}
    with pytest.raises(ConfigError, match=key):
        LinkOptions(**args)


def test_stream_transports_keep_frames_that_span_reads():
    # TCP: frames cut across reads are joined (only datagrams are parsed whole)
    from datasets.mavlink_link import _is_datagram

    class Stream:  # pymavlink's serial and TCP connections have no UDP port
        port = None

    assert not _is_datagram(Stream())
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    _, m = _mav()
    joined = b"".join(_stream(m, 30))
    with MavlinkLink(LinkOptions(f"tcpin:127.0.0.1:{port}")) as link:
        with socket.create_connection(("127.0.0.1", port), timeout=5) as c:
            for k in range(0, len(joined), 7):  # 7-byte writes: every frame spans reads
                c.sendall(joined[k:k + 7])
                time.sleep(0.0005)
            got = _collect(link, 33)  # 30 IMU samples, 3 GPS fixes
    assert sum(isinstance(r, ImuSample) for r in got) == 30


def test_send_never_overlaps_the_receivers_recv_on_udp():
    """pymavlink's UDP server adds each sender to ``conn.clients`` in ``recv`` while ``write``
    iterates over that set; a ``send`` from the main thread during the receiver thread's
    ``recv`` raised "Set changed size during iteration" (a live session died on it). The link
    holds one lock around both: a ``recv`` made slow here never sees a ``write`` inside it."""
    port = _free_port()
    with MavlinkLink(LinkOptions(f"udpin:127.0.0.1:{port}")) as link:
        conn = link._conn
        inside, overlaps, recvs = threading.Event(), [], []
        orig_recv, orig_write = conn.recv, conn.write

        def slow_recv(n=None):
            inside.set()
            try:
                time.sleep(0.02)
                recvs.append(1)
                return orig_recv(n)
            finally:
                inside.clear()

        def checked_write(buf):
            overlaps.append(inside.is_set())
            return orig_write(buf)

        conn.recv, conn.write = slow_recv, checked_write
        _, m = _mav()
        beat = m.heartbeat_encode(1, 3, 0, 0, 4, 3).pack(m)
        deadline = time.monotonic() + 0.6
        while time.monotonic() < deadline:
            link.send(beat)
            time.sleep(0.001)
    assert len(recvs) >= 10 and len(overlaps) >= 50
    assert not any(overlaps)
