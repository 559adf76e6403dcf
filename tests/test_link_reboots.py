"""A sender's reboot is reported by the live link however many clock events came before it.

The decoder's report keeps at most ``MAX_TIME_EVENTS`` time events (then only counts them); a
reordering link adds one ("backwards") per late packet, so the report filled within seconds of
the impaired flood and every later reboot went unseen by the link: the filter was never
restarted at a reboot (issue 8, docs/reliability.md).
"""
from pymavlink.dialects.v20 import ardupilotmega as mav2

from datasets.logs.mavlink_log import MAX_TIME_EVENTS
from datasets.mavlink_link import LinkEvent, LinkOptions, MavlinkLink
from datasets.records import ImuSample


def _imu(m, t_ms):
    return m.scaled_imu_encode(t_ms, 0, 0, -1000, 1, 2, 3, 0, 0, 0).pack(m)


def _reordered_then_reboot(m, t0_ms, n):
    """n IMU packets 20 ms apart, every other one 30 ms late (a clock event each), then the
    sender reboots: its clock starts again at 1 s."""
    out = [_imu(m, t0_ms + 20 * k - (30 if k % 2 else 0)) for k in range(n)]
    return out, [_imu(m, 1000 + 20 * k) for k in range(5)]


def _items(link):
    return [item for _, item in link.get_items()]


def test_reboots_after_many_backwards_steps_are_reported():
    m = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    link = MavlinkLink.offline(LinkOptions("offline"))
    link.receive_datagram(m.heartbeat_encode(1, 3, 0, 0, 4, 3).pack(m))
    reboots = 0
    t0_ms = 100_000
    for cycle in range(3):
        late, after = _reordered_then_reboot(m, t0_ms, 2 * MAX_TIME_EVENTS + 10)
        for p in late:
            link.receive_datagram(p)
        assert not [i for i in _items(link) if isinstance(i, LinkEvent) and i.kind == "reboot"]
        for p in after:
            link.receive_datagram(p)
        items = _items(link)
        events = [i for i in items if isinstance(i, LinkEvent)]
        assert [e.kind for e in events] == ["reboot"], f"cycle {cycle}: {events}"
        assert sum(isinstance(i, ImuSample) for i in items) == 5
        reboots += 1
        assert link.stats().reboots == reboots
        # the report stays bounded and keeps room: nothing is only counted
        report = link.report
        assert len(report.time_events) < MAX_TIME_EVENTS
        assert not report.time_events_dropped
        t0_ms = 1000 + 20 * 5 + 100_000


def test_a_reboot_the_report_only_counted_is_still_reported():
    # the report's list is full (another consumer of the decoder, say): the link still tells
    # its consumer of a reboot the report kept only as a count
    m = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    link = MavlinkLink.offline(LinkOptions("offline"))
    link.receive_datagram(m.heartbeat_encode(1, 3, 0, 0, 4, 3).pack(m))
    for k in range(10):
        link.receive_datagram(_imu(m, 50_000 + 20 * k))
    _items(link)
    report = link.report
    report.time_events_dropped["reboot"] += 1  # as add_event counts one beyond its bound
    link.receive_datagram(_imu(m, 50_200))
    events = [i for i in _items(link) if isinstance(i, LinkEvent)]
    assert [e.kind for e in events] == ["reboot"] and link.stats().reboots == 1
    link.receive_datagram(_imu(m, 50_220))  # counted once, not again
    assert not [i for i in _items(link) if isinstance(i, LinkEvent)]
