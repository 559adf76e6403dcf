"""The fusion timeline on its own: IMU pieces, node placement, splits, windows (no GTSAM)."""
import numpy as np
import pytest
from hypothesis import given, strategies as st

from datasets.records import ImuSample
from fusion.timeline import (
    ImuBuffer, ImuRejection, PendingBuffer, Placement, Timeline, Verdict,
)

MS = 1_000_000


def _imu(t_ns, f=(0.0, 0.0, -9.8), w=(0.0, 0.0, 0.0)):
    return ImuSample(int(t_ns), np.array(f, float), np.array(w, float))


def _timeline(lag_ms=2000, spacing_ms=200):
    return Timeline(lag_ms * MS, spacing_ms * MS, 1000 * MS, 50 * MS)


def _fill(tl, t_end_ms, dt_ms=5):
    for t in range(0, t_end_ms + 1, dt_ms):
        assert tl.imu.append(_imu(t * MS, f=(t / 100, 0.0, -9.8))) is None


def test_segment_covers_partial_samples_exactly():
    buf = ImuBuffer(50 * MS)
    for k in range(5):
        buf.append(_imu(k * 5 * MS, f=(k, 0, 0)))
    pieces = buf.segment(2_300_000, 13_100_000)  # starts inside sample 0, ends inside sample 2
    assert [p[0][0] for p in pieces] == [0, 1, 2]
    np.testing.assert_allclose([p[2] for p in pieces], [2.7e-3, 5e-3, 3.1e-3], atol=1e-15)
    assert sum(p[2] for p in pieces) == pytest.approx(10.8e-3, abs=1e-15)
    assert buf.segment(7 * MS, 7 * MS) == []
    with pytest.raises(ValueError, match="cover"):
        buf.segment(0, 30 * MS)  # beyond the newest sample
    with pytest.raises(ValueError, match="backwards"):
        buf.segment(10 * MS, 5 * MS)


@given(st.lists(st.integers(1, 20_000_000), min_size=1, max_size=8))
def test_segments_of_a_split_add_up_to_the_whole(cuts):
    buf = ImuBuffer(50 * MS)
    for k in range(6):
        buf.append(_imu(k * 5 * MS, f=(k + 1.0, 0, 0)))
    cuts = sorted(set(cuts))
    edges = [0] + cuts + [25 * MS]
    whole = buf.segment(0, 25 * MS)
    parts = [p for a, b in zip(edges, edges[1:]) for p in buf.segment(a, b)]
    # same integral of f over time, same total time
    assert sum(p[0][0] * p[2] for p in parts) == pytest.approx(sum(p[0][0] * p[2] for p in whole))
    assert sum(p[2] for p in parts) == pytest.approx(25e-3)


def test_imu_rejections():
    buf = ImuBuffer(50 * MS)
    assert buf.append(_imu(10 * MS)) is None
    assert buf.append(_imu(5 * MS)) is ImuRejection.TIME_BACKWARDS
    assert buf.append(_imu(10 * MS)) is ImuRejection.DUPLICATE
    assert buf.append(_imu(15 * MS, f=(1e4, 0, 0))) is ImuRejection.ABSURD
    assert buf.append(_imu(15 * MS, w=(0, 100.0, 0))) is ImuRejection.ABSURD
    assert len(buf) == 1
    assert buf.append(_imu(200 * MS)) is None and buf.last_gap_ns == 190 * MS


def test_append_split_and_existing():
    tl = _timeline()
    _fill(tl, 1000)
    n0 = tl.start(100 * MS)
    a = tl.ensure_node(300 * MS)
    assert a.placement is Placement.APPENDED and a.left is n0 and len(a.added) == 1
    b = tl.ensure_node(250 * MS)
    assert b.placement is Placement.SPLIT and b.removed is a.added[0]
    assert [(iv.left.t_ns, iv.right.t_ns) for iv in b.added] == [(100 * MS, 250 * MS), (250 * MS, 300 * MS)]
    assert tl.ensure_node(250 * MS).placement is Placement.EXISTING
    assert [n.t_ns // MS for n in tl.nodes] == [100, 250, 300]
    assert [(iv.left.t_ns // MS, iv.right.t_ns // MS) for iv in tl.intervals()] == [(100, 250), (250, 300)]


def test_grid_nodes_follow_the_imu():
    tl = _timeline()
    _fill(tl, 100)
    tl.start(30 * MS)
    assert list(tl.due_grid_times()) == []
    _fill_more = [tl.imu.append(_imu(t * MS)) for t in range(105, 650, 5)]
    assert all(r is None for r in _fill_more)
    assert [t // MS for t in tl.due_grid_times()] == [200, 400, 600]
    assert list(tl.due_grid_times()) == []  # consumed


def test_verdicts_wait_ahead_too_old():
    tl = _timeline(lag_ms=500)
    assert tl.verdict(0) is Verdict.NOT_INITIALISED
    _fill(tl, 1000)
    tl.start(0)
    for t in (200, 400, 600, 800, 1000):
        tl.ensure_node(t * MS)
    assert tl.verdict(1000 * MS) is Verdict.OK
    assert tl.verdict(1003 * MS) is Verdict.WAIT  # the IMU has not reached it
    assert tl.verdict(2500 * MS) is Verdict.AHEAD  # more than max_ahead after the IMU clock
    assert tl.verdict(700 * MS) is Verdict.OK  # left neighbour 600 >= 1000 - 500
    assert tl.verdict(600 * MS) is Verdict.OK  # on a node inside the window
    # inside the lag, but its left neighbour (400) is not: the split would touch a node the
    # smoother may marginalise
    assert tl.verdict(550 * MS) is Verdict.TOO_OLD
    assert tl.verdict(100 * MS) is Verdict.TOO_OLD


def test_node_set_is_independent_of_arrival_order():
    times = [130, 170, 410, 233, 377, 301, 290, 160]

    def build(order):
        tl = _timeline()
        _fill(tl, 1000)
        tl.start(100 * MS)
        for t in order:
            tl.ensure_node(t * MS)
        return [n.t_ns for n in tl.nodes], [(iv.left.t_ns, iv.right.t_ns) for iv in tl.intervals()]

    ref = build(sorted(times))
    rng = np.random.default_rng(1)
    for _ in range(5):
        assert build(list(rng.permutation(times))) == ref


def test_drop_before_keeps_newest_and_trims_imu():
    tl = _timeline()
    _fill(tl, 1000)
    tl.start(0)
    for t in (200, 400, 600):
        tl.ensure_node(t * MS)
    gone = tl.drop_before(lambda t: t < 450 * MS)
    assert [n.t_ns // MS for n in gone] == [0, 200, 400]
    assert [n.t_ns // MS for n in tl.nodes] == [600]
    assert tl.imu.oldest_t_ns == 600 * MS
    assert tl.drop_before(lambda t: True) == []  # never the newest


def test_pending_buffer_is_bounded_and_ordered():
    p = PendingBuffer(3)
    assert p.push(30, "c") and p.push(10, "a") and p.push(20, "b")
    assert not p.push(5, "overflow")
    assert p.pop_until(20) == ["a", "b"]
    assert len(p) == 1 and p.drain() == ["c"] and len(p) == 0


def test_newest_piece_is_the_last_piece_of_the_segment():
    buf = ImuBuffer(max_gap_ns=50_000_000)
    for k in range(4):
        assert buf.append(ImuSample(k * 5_000_000, np.array([0.1 * k, 0, -9.8]), np.array([0, 0.01 * k, 0]))) is None
    t_end = buf.latest_t_ns
    for t0 in (10_000_000, 12_000_000):
        f, w, dt = buf.newest_piece(t0)
        (f2, w2, dt2), = buf.segment(t0, t_end)
        assert np.array_equal(f, f2) and np.array_equal(w, w2) and dt == dt2
    assert buf.newest_piece(9_000_000) is None  # spans two samples: use segment()
    assert buf.newest_piece(t_end) is None
