"""Memory bounds of a long live session (issue 8): structures that grew with the session's length.

* the decoder's boot clock (``datasets.logs.mavlink_log._BootClock``) kept one offset per sender
  reboot or clock wrap: a sender that reboots every few minutes for days grew it without bound.
  The bounded clock must give exactly the times of the unbounded one (``_ReferenceClock`` below
  is that code, as it was) wherever the unbounded one's segment is still kept.
"""
from __future__ import annotations

import sys

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from datasets.logs import mavlink_log
from datasets.logs.mavlink_log import (MAX_CLOCK_SEGMENTS, MavlinkLogReport, TimeEvent,
                                       _BootClock)

_MS = 1_000_000
WRAP_NS = 2**32 * _MS


class _ReferenceClock:
    """The unbounded clock as it was before issue 8 (one list entry per segment, never trimmed)."""

    def __init__(self, report, reboot_threshold_s, gap_threshold_s):
        self.report = report
        self.reboot_ns = int(reboot_threshold_s * 1e9)
        self.gap_ns = int(gap_threshold_s * 1e9)
        self.segments = [0]
        self.max_out_ns = 0
        self.stream_seg = {}
        self.stream_last_raw = {}

    def to_ns(self, stream, raw_ns, wrap_ns=None):
        seg = self.stream_seg.get(stream, 0)
        last = self.stream_last_raw.get(stream)
        if last is not None:
            step = raw_ns - last
            if step < -self.reboot_ns:
                seg += 1
                if seg == len(self.segments):
                    wrapped = wrap_ns is not None and last > 0.9 * wrap_ns
                    offset = (self.segments[seg - 1] + wrap_ns) if wrapped else (
                        self.max_out_ns - raw_ns + _MS)
                    self.segments.append(offset)
                    self.report.add_event(TimeEvent(
                        "wrap" if wrapped else "reboot", stream, self.max_out_ns, step / 1e9,
                        f"{stream} time went from {last / 1e9:.3f} s to {raw_ns / 1e9:.3f} s"))
                self.stream_seg[stream] = seg
            elif step < 0:
                self.report.add_event(TimeEvent(
                    "backwards", stream, raw_ns + self.segments[seg], step / 1e9,
                    f"{stream} time stepped back {-step / 1e6:.1f} ms"))
            elif step > self.gap_ns:
                self.report.add_event(TimeEvent(
                    "gap", stream, last + self.segments[seg], step / 1e9,
                    f"no {stream} for {step / 1e9:.2f} s"))
        self.stream_last_raw[stream] = raw_ns
        out = raw_ns + self.segments[seg]
        self.max_out_ns = max(self.max_out_ns, out)
        return out


def _clocks():
    ref_rep, new_rep = MavlinkLogReport("tlog"), MavlinkLogReport("tlog")
    return (_ReferenceClock(ref_rep, 1.0, 2.0), ref_rep), (_BootClock(new_rep, 1.0, 2.0), new_rep)


# one step of one stream: (stream, action, amount in ms)
_ACTIONS = ("forward", "forward", "forward", "gap", "back", "reboot", "near_wrap", "boot")
_step = st.tuples(st.integers(0, 3), st.sampled_from(_ACTIONS), st.integers(0, 12_000))


def _messages(first_ms, steps, boot_ms_streams):
    """(stream, raw_ns, wrap_ns) of every stream's first message, then of the steps: forward
    (< the gap threshold), gaps, steps back on either side of the reboot threshold (1 s),
    reboots of one stream (back to a few seconds) or of the sender (``boot``: the streams of the
    amount's bit mask, the others silent through it), and jumps to just before the 2^32 ms wrap
    (the next reboot of that stream is then a wrap where it carries ``time_boot_ms``)."""
    raw = {}
    names = [f"S{i}" for i in range(len(first_ms))]
    for name, t in zip(names, first_ms):
        raw[name] = t * _MS
        yield name, raw[name], WRAP_NS if name in boot_ms_streams else None
    for i, action, amount in steps:
        if action == "boot":
            for k, name in enumerate(names):
                if amount >> k & 1:
                    raw[name] = (amount % 97 + k) * _MS
                    yield name, raw[name], WRAP_NS if name in boot_ms_streams else None
            continue
        name = names[i % len(names)]
        t = raw[name]
        if action == "forward":
            t += (amount % 1500) * _MS
        elif action == "gap":
            t += (2001 + amount) * _MS
        elif action == "back":
            t = max(t - (amount % 1300) * _MS, 0)
        elif action == "reboot":
            t = (amount % 5000) * _MS
        else:
            t = WRAP_NS - (1 + amount) * _MS
        raw[name] = t
        yield name, t, WRAP_NS if name in boot_ms_streams else None


@settings(max_examples=300, deadline=None)
@given(first_ms=st.lists(st.integers(0, 100_000), min_size=1, max_size=4),
       steps=st.lists(_step, min_size=20, max_size=120),  # < MAX_CLOCK_SEGMENTS segments
       boot_ms=st.sets(st.sampled_from(["S0", "S1", "S2", "S3"])))
def test_the_bounded_clock_gives_the_unbounded_clocks_times(first_ms, steps, boot_ms):
    (ref, ref_rep), (new, new_rep) = _clocks()
    for stream, raw_ns, wrap_ns in _messages(first_ms, steps, boot_ms):
        assert new.to_ns(stream, raw_ns, wrap_ns) == ref.to_ns(stream, raw_ns, wrap_ns)
    assert new_rep.time_events == ref_rep.time_events
    assert new.n_segments == len(ref.segments)
    # only what a known stream can still move to is kept: its next segment and above
    low = min(ref.stream_seg.get(s, 0) for s in new.stream_seg) + 1
    assert new.segments_kept == max(1, len(ref.segments) - low)


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # the same patch each time
@given(first_ms=st.lists(st.integers(0, 100_000), min_size=2, max_size=4),
       steps=st.lists(_step, min_size=20, max_size=300),
       boot_ms=st.sets(st.sampled_from(["S0", "S1", "S2", "S3"])))
def test_with_few_segments_kept_times_differ_only_after_a_rejoin(monkeypatch, first_ms, steps,
                                                                  boot_ms):
    """Few segments kept (2): a stream that falls more than 2 boots behind and then steps back
    cannot follow the unbounded clock to a dropped segment: it rejoins the newest, and says so.
    Until the first such rejoin every time is the unbounded clock's."""
    monkeypatch.setattr(mavlink_log, "MAX_CLOCK_SEGMENTS", 2)
    (ref, ref_rep), (new, new_rep) = _clocks()
    for stream, raw_ns, wrap_ns in _messages(first_ms, steps, boot_ms):
        base = new._base
        seg_before = ref.stream_seg.get(stream, 0)
        out_ref = ref.to_ns(stream, raw_ns, wrap_ns)
        out_new = new.to_ns(stream, raw_ns, wrap_ns)
        assert new.segments_kept <= 2
        rejoined = new_rep.time_events and new_rep.time_events[-1].kind == "rejoin"
        moved_to = ref.stream_seg.get(stream, 0)
        if moved_to != seg_before and moved_to < base:  # its segment was dropped
            assert rejoined and new.stream_seg[stream] == new.n_segments - 1
            assert out_new == raw_ns + new._offsets[-1]
            return
        assert out_new == out_ref
    assert new_rep.time_events == ref_rep.time_events


def test_100000_reboots_keep_the_clock_bounded():
    """A sender that reboots 100 000 times (two streams on it) and a stream seen once at the
    start that then falls silent (it holds the lowest segment: the cap bounds the rest)."""
    rep = MavlinkLogReport("tlog")
    clock = _BootClock(rep, 1.0, 2.0)
    clock.to_ns("SILENT", 5000 * _MS, WRAP_NS)
    last_out = 0
    for boot in range(100_000):
        for t_ms in (10, 2000, 4000):
            for stream in ("IMU", "BARO"):
                out = clock.to_ns(stream, (t_ms + boot % 7) * _MS, WRAP_NS)
                assert out >= last_out - 4000 * _MS  # the timeline continues across reboots
                last_out = max(last_out, out)
        if boot == 10:
            size_early = sys.getsizeof(clock._offsets)
    assert clock.n_segments == 100_000
    assert clock.segments_kept <= MAX_CLOCK_SEGMENTS
    assert sys.getsizeof(clock._offsets) <= max(size_early, 16 * MAX_CLOCK_SEGMENTS + 100)
    assert set(clock.stream_seg) == set(clock.stream_off) == {"SILENT", "IMU", "BARO"}
    assert len(rep.time_events) <= mavlink_log.MAX_TIME_EVENTS
    assert rep.time_events_dropped["reboot"] + sum(
        e.kind == "reboot" for e in rep.time_events) == 99_999
    # every stream active: only the newest segment is kept
    clock.to_ns("SILENT", 1 * _MS, WRAP_NS)  # steps back: rejoins the newest (its own is gone)
    assert rep.time_events_dropped["rejoin"] + sum(e.kind == "rejoin" for e in rep.time_events) == 1
    clock.to_ns("IMU", 1 * _MS, WRAP_NS)
    clock.to_ns("BARO", 1 * _MS, WRAP_NS)
    assert clock.segments_kept <= 2


def test_a_stream_first_seen_after_reboots_rejoins_the_newest_segment():
    """The unbounded clock starts a new stream on segment 0 (offset 0: unchanged) and, at its
    first step back, moved it to segment 1, a boot long past. Bounded: the newest segment."""
    (ref, _), (new, new_rep) = _clocks()
    for clock in (ref, new):
        for boot in range(3):
            for t_ms in (100, 5000, 10_000):
                clock.to_ns("IMU", t_ms * _MS)
        assert clock.to_ns("CAMERA_TRIGGER", 9000 * _MS) == 9000 * _MS  # both: offset 0
    t_imu = new.to_ns("IMU", 10_500 * _MS)
    assert t_imu == ref.to_ns("IMU", 10_500 * _MS)
    t_new = new.to_ns("CAMERA_TRIGGER", 10_400 * _MS)  # steps back only relative to its 9 s
    assert t_new == ref.to_ns("CAMERA_TRIGGER", 10_400 * _MS)
    t_ref = ref.to_ns("CAMERA_TRIGGER", 200 * _MS)
    t_new = new.to_ns("CAMERA_TRIGGER", 200 * _MS)
    assert new_rep.time_events[-1].kind == "rejoin"
    assert t_ref < t_imu - 15_000 * _MS  # the old clock: the boot after the first one
    assert t_new == 200 * _MS + new._offsets[-1]
    assert abs(t_new - (t_imu - 10_300 * _MS)) < 1  # on the IMU's boot: its 0.2 s


def test_rejoins_are_said_in_the_report():
    from datasets.logs.mavlink_log import TelemetryDecoder

    dec = TelemetryDecoder()
    clock = dec.state["clock"]
    for boot in range(3):
        for t_ms in (100, 5000):
            clock.to_ns("IMU", t_ms * _MS)
    clock.to_ns("LATE", 3000 * _MS)
    clock.to_ns("LATE", 100 * _MS)
    dec.finish()
    assert any("put on the newest segment" in w for w in dec.report.warnings)


@pytest.mark.parametrize("n", [0, 1])
def test_max_clock_segments_bounds_even_one_stream_behind(monkeypatch, n):
    monkeypatch.setattr(mavlink_log, "MAX_CLOCK_SEGMENTS", 2 + n)
    clock = _BootClock(MavlinkLogReport("tlog"), 1.0, 2.0)
    clock.to_ns("SILENT", 0)
    for boot in range(50):
        clock.to_ns("IMU", 5000 * _MS)
        clock.to_ns("IMU", 100 * _MS)
        assert clock.segments_kept <= 2 + n


def _vision_fix(frame_id: int, t_ns: int):
    import numpy as np

    from datasets.frames import R_from_euler, quat_wxyz_from_R
    from datasets.records import VisionFix

    return VisionFix(
        t_ns=t_ns, arrival_t_ns=t_ns + 48_000_000, camera="cam0", frame_id=frame_id,
        p_CinR_m=np.array([3.0, -16.0, -300.0]),
        q_CtoR_wxyz=quat_wxyz_from_R(R_from_euler(0.01, -0.06, 0.03)),
        cov_pose=np.eye(6) * 1e-4, uv_key_px=np.full((3, 2), 500.0), cov_key=np.eye(6) * 0.1,
        corners_px=np.zeros((0, 4, 2)), match_cost=0.25)


def test_rejections_naming_a_frame_keep_the_report_bounded():
    """A vision sender whose CAMERA_TRIGGER times disagree with its key features: one rejection
    reason per frame (``RWN_KEY: frame N exposure time differs ...``). The decoder's other
    rejections were bounded to MAX_REJECTION_KINDS reasons; these went past the bound, one key
    per frame for as long as the link ran."""
    from pymavlink.dialects.v20 import common

    from datasets import vision_mavlink as vm
    from datasets.logs.mavlink_log import MAX_REJECTION_KINDS, TelemetryDecoder

    sender, parser = common.MAVLink(None, srcSystem=1, srcComponent=100), common.MAVLink(None)
    dec = TelemetryDecoder()
    n_frames = MAX_REJECTION_KINDS + 150
    for k in range(n_frames):
        fix = _vision_fix(k, 1_000_000_000 + k * 50_000_000)
        for m in [vm.trigger_message(sender, fix.t_ns + 1000, k)] + vm.fix_messages(sender, fix):
            buf = m.pack(sender)
            sender.seq = (sender.seq + 1) % 256
            for msg in parser.parse_buffer(buf) or []:
                assert not [r for r in dec.feed(msg) if type(r).__name__ == "VisionFix"]
    rej = dec.report.rejected
    assert rej["RWN_KEY: frame 5 exposure time differs from its CAMERA_TRIGGER"] == 1
    assert len(rej) <= MAX_REJECTION_KINDS + 1
    assert sum(rej.values()) == n_frames  # every one still counted
    assert rej["other reasons (not kept)"] == n_frames - MAX_REJECTION_KINDS
