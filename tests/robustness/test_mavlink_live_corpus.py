"""Hostile live MAVLink input on loopback UDP: every bad packet counted, the good ones through."""
import socket
import time

import pytest

from datasets.mavlink_link import LinkOptions, MavlinkLink
from datasets.records import ImuSample
from fuzz import builders


def _port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _send(port, packets, gap_s=0.0005):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for p in packets:
            s.sendto(p, ("127.0.0.1", port))
            time.sleep(gap_s)


def _run(packets, want=None, timeout_s=5.0, settle_s=0.3, **options):
    """Send ``packets``; collect until ``want`` IMU samples came (or ``timeout_s``), then wait
    ``settle_s`` more for late rejections."""
    port = _port()
    got = []
    with MavlinkLink(LinkOptions(f"udpin:127.0.0.1:{port}", **options)) as link:
        time.sleep(0.1)
        _send(port, packets)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got += link.get(timeout_s=0.05)
            if want is not None and sum(isinstance(r, ImuSample) for r in got) >= want:
                break
        time.sleep(settle_s)
        got += link.get()
        stats = link.stats()
    return [r for r in got if isinstance(r, ImuSample)], stats


def _malformed(stats):
    return sum(n for k, n in stats.rejected.items() if "malformed" in k)


def test_crc_errors_truncated_frames_unknown_ids_and_mixed_versions():
    v1, v2 = builders.mavlink(1), builders.mavlink(2)
    good = builders.telemetry_packets(v2, 40)
    good += builders.telemetry_packets(v1, 40, t0_ms=1000 + 20 * 40, heartbeat=False)
    bad = []
    for k in range(10):
        crc = bytearray(v2.scaled_imu_encode(5000 + k, 0, 0, -1000, 0, 0, 0, 0, 0, 0).pack(v2))
        crc[-1] ^= 0xFF
        bad.append(bytes(crc))  # CRC error
    unknown = b"\xfd\x05\x00\x00\x07\x01\x01\xff\xff\xff" + b"\x00" * 7  # message id 0xFFFFFF
    bad += [unknown] * 5
    packets = good[:30] + bad + good[30:]
    imu, stats = _run(packets, want=80)
    n_imu = sum(1 for p in good if p[7 if p[0] == 0xFD else 5] == 26)  # SCALED_IMU is id 26
    assert len(imu) == n_imu == 80  # MAVLink 1 and 2 mixed: every good sample through
    assert _malformed(stats) >= 10  # the CRC errors
    crc = [k for k in stats.rejected if "CRC" in k]
    assert len(crc) == 1, crc  # one kind, not one key per packet (bounded report)
    assert sum(stats.rejected.values()) >= 15  # and the unknown ids
    t = [r.t_ns for r in imu]
    assert t == sorted(t)


def test_truncated_frames_cost_nothing_else():
    v2 = builders.mavlink(2)
    good = builders.telemetry_packets(v2, 50)
    packets = []
    cut = 0
    for k, p in enumerate(good):
        if k % 10 == 5 and len(p) > 12:
            packets.append(p[: len(p) // 2])  # a frame cut short; the parser resynchronises
            cut += 1
        packets.append(p)
    imu, stats = _run(packets, want=50)
    # each cut frame is alone in its datagram: dropped at the datagram's end and counted; the
    # whole packet in the next datagram is no longer swallowed (it cost up to 2 packets before)
    assert len(imu) == 50
    assert stats.rejected["bytes after the last whole packet of a datagram (dropped)"] > 0


def test_wrong_system_ids_are_counted():
    a, b = builders.mavlink(2, system=1), builders.mavlink(2, system=42)
    imu, stats = _run(builders.telemetry_packets(b, 20) + builders.telemetry_packets(a, 20),
                      want=20, accept_system=1)
    assert len(imu) == 20
    assert stats.rejected["wrong system id 42"] == len(builders.telemetry_packets(b, 20))


def test_replayed_and_forged_signed_packets_are_rejected():
    key = bytes(range(32))
    signed = builders.telemetry_packets(builders.mavlink(2, key=key), 20)
    forged = builders.telemetry_packets(builders.mavlink(2, key=bytes(32)), 20)
    unsigned_v1 = builders.telemetry_packets(builders.mavlink(1), 20)
    imu, stats = _run(signed + forged + unsigned_v1 + signed[3:12], settle_s=1.0,
                      accept_system=1, signing_key=key)
    assert len(imu) == 20  # only the first copy of the correctly signed stream
    assert _malformed(stats) >= len(forged) + len(unsigned_v1) + 9


def test_a_ground_station_heartbeat_does_not_capture_the_link():
    gcs = builders.mavlink(2, system=255)
    hb = gcs.heartbeat_encode(6, 8, 0, 0, 4, 3).pack(gcs)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
    imu, stats = _run([hb] + builders.telemetry_packets(builders.mavlink(2, system=1), 20),
                      want=20, timeout_s=2.0)
    assert len(imu) == 20 and stats.system == 1


def test_garbage_flood_keeps_memory_bounded():
    v2 = builders.mavlink(2)
    junk = [bytes(range(256)) * 4] * 200
    beats = [v2.heartbeat_encode(1, 3, 0, 0, 4, 3).pack(v2)] * 5  # see the xfail below
    imu, stats = _run(junk + beats + builders.telemetry_packets(v2, 20), want=18, queue_size=50)
    assert len(imu) >= 18 and stats.queue_high_water <= 50
    assert len(stats.rejected) < 20  # reasons are kinds, not one key per packet


def test_a_garbage_datagram_does_not_swallow_the_next_one():
    # was (xfail): a false frame start (0xFD) inside a garbage UDP datagram made the parser wait
    # for the rest of a "frame" and take it from the next datagram (the HEARTBEAT), so the link
    # stayed unlocked; over UDP a packet never spans datagrams: the rest is dropped, counted
    from datasets.mavlink_link import DATAGRAM_TAIL

    v2 = builders.mavlink(2)
    garbage = bytes(range(256)) * 4
    imu, stats = _run([garbage] + builders.telemetry_packets(v2, 20), want=20, timeout_s=2.0)
    assert len(imu) == 20
    # the bytes from the last false frame start on are dropped (counted in bytes)
    assert 0 < stats.rejected[DATAGRAM_TAIL] < len(garbage)


def test_a_packet_cut_at_a_datagram_end_is_dropped_not_joined():
    # half a packet in one datagram, its other half alone in the next: neither half is a
    # packet; the packets after both are all read
    v2 = builders.mavlink(2)
    good = builders.telemetry_packets(v2, 20)
    imu_pk = v2.scaled_imu_encode(999_000, 0, 0, -1000, 0, 0, 0, 0, 0, 0).pack(v2)
    half = len(imu_pk) // 2
    imu, stats = _run(good[:1] + [imu_pk[:half], imu_pk[half:]] + good[1:], want=20,
                      timeout_s=2.0)
    assert len(imu) == 20 and all(r.t_ns != 999_000 * 1_000_000 for r in imu)
    assert stats.rejected["bytes after the last whole packet of a datagram (dropped)"] == half


def test_unknown_message_ids_are_named_as_such():
    v2 = builders.mavlink(2)
    unknown = b"\xfd\x05\x00\x00\x07\x01\x01\xff\xff\xff" + b"\x00" * 7
    imu, stats = _run(builders.telemetry_packets(v2, 20) + [unknown] * 3, want=20)
    assert not any("wrong system id 0" in k for k in stats.rejected)
    assert any("unknown message id" in k for k in stats.rejected)


def test_the_link_fuzz_target_keeps_the_contract_on_its_seeds():
    # the `link` fuzz target: datagrams into MavlinkLink.receive_datagram, no socket
    from fuzz import targets

    for seed in targets.TARGETS["link"].seeds():
        stats = targets.feed_link(seed)  # raises Finding on a breach
        assert stats.packets > 0
    plain = targets.feed_link(targets._link_seeds()[0])
    assert plain.accepted == plain.packets - 1 and plain.system == 1  # one duplicate HEARTBEAT


def test_an_offline_link_splits_datagrams_as_the_socket_receiver_does():
    # the same function the receiver thread calls, without a socket: a garbage datagram with a
    # false frame start costs nothing after it
    from datasets.mavlink_link import DATAGRAM_TAIL, LinkOptions, MavlinkLink

    v2 = builders.mavlink(2)
    link = MavlinkLink.offline(LinkOptions("offline"))
    assert link.receive_datagram(b"\x00\x01\xfd\x09") == 1  # one BAD_DATA (the prefix)
    for p in builders.telemetry_packets(v2, 5):
        assert link.receive_datagram(p) == 1
    imu = [r for r in link.get() if isinstance(r, ImuSample)]
    assert len(imu) == 5 and link.stats().rejected[DATAGRAM_TAIL] == 2
