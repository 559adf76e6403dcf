"""Detector stages 1-5 on constructed images and point sets with known answers."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from datasets.runway import load_marker
from vision.chains import ChainOptions, chain_segments
from vision.edges import EdgeKind, EdgeOptions, EdgePoints, detect_edges, scan_extrema, sobel_scan
from vision.matching import MatchOptions, match_marker, pattern_ratios
from vision.pose import homography_from_points, project_inR
from vision.quads import Quads, find_quads, line_intersection
from vision.refine import RefineOptions, reading_order, refine_corners, shifted_contrasts

from test_vision_images import approach_pose, look_at, render_marker_image, small_camera


def _step_image(x_edge: float, h: int = 40, w: int = 60, lo: float = 50, hi: float = 200):
    """Vertical step: dark left of x_edge, bright right (area-sampled)."""
    x = np.arange(w)
    cover = np.clip(x + 0.5 - x_edge, 0.0, 1.0)
    row = lo + (hi - lo) * cover
    return np.rint(np.tile(row, (h, 1))).astype(np.uint8)


def _rect_image(x0, y0, x1, y1, h=120, w=160, lo=60, hi=210, ss=8):
    fine = np.zeros((h * ss, w * ss), np.uint8)
    pts = (np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) + 0.5) * ss - 0.5
    cv2.fillPoly(fine, [np.round(pts * 16).astype(np.int32)], 255, cv2.LINE_8, 4)
    a = cv2.resize(fine, (w, h), interpolation=cv2.INTER_AREA) / 255.0
    return np.rint(lo + (hi - lo) * a).astype(np.uint8)


# --- stage 1 --------------------------------------------------------------------------------------
def test_sobel_scan_equals_cv2_sobel_on_every_second_row():
    rng = np.random.default_rng(0)
    g = rng.integers(0, 256, (37, 41), dtype=np.uint8)
    full = cv2.Sobel(g, cv2.CV_16S, 1, 0, ksize=3)
    scan = sobel_scan(g, 2)
    assert scan.shape == (18, 41)
    assert np.array_equal(scan[:, 1:-1], full[1:-1:2][:, 1:-1])


@pytest.mark.parametrize("x_edge", [20.0, 20.25, 20.5, 20.8])
def test_step_edge_found_at_its_subpixel_position(x_edge):
    g = _step_image(x_edge)
    pts = detect_edges(g)
    left = pts[EdgeKind.LEFT]
    assert len(left) == len(sobel_scan(g, 2))  # one per scanned row
    assert np.allclose(left.xy_px()[:, 0], x_edge, atol=0.2)
    assert len(pts[EdgeKind.RIGHT]) == 0
    # nothing horizontal in a vertical step
    assert len(pts[EdgeKind.TOP]) == 0 and len(pts[EdgeKind.BOTTOM]) == 0


def test_polarities_of_a_bright_rectangle():
    g = _rect_image(40.0, 30.0, 100.0, 80.0)
    pts = detect_edges(g)
    assert np.allclose(np.median(pts[EdgeKind.LEFT].xy_px()[:, 0]), 40.0, atol=0.3)
    assert np.allclose(np.median(pts[EdgeKind.RIGHT].xy_px()[:, 0]), 100.0, atol=0.3)
    assert np.allclose(np.median(pts[EdgeKind.TOP].xy_px()[:, 1]), 30.0, atol=0.3)
    assert np.allclose(np.median(pts[EdgeKind.BOTTOM].xy_px()[:, 1]), 80.0, atol=0.3)


def test_threshold_removes_weak_edges():
    g = _step_image(20.0, lo=100, hi=110)  # 10 grey levels: response 40 < 60
    assert len(detect_edges(g)[EdgeKind.LEFT]) == 0
    assert len(detect_edges(g, EdgeOptions(threshold=30))[EdgeKind.LEFT]) > 0


def test_scan_extrema_of_a_known_row():
    resp = np.array([[0, 10, 100, 30, 0, -80, -90, -10, 0]], dtype=np.int16)
    line, pos, sub, strength = scan_extrema(resp, 50, True)
    assert pos.tolist() == [2] and strength.tolist() == [100]
    assert sub[0] == pytest.approx(2 + 0.5 * (10 - 30) / (10 - 200 + 30))
    line, pos, sub, strength = scan_extrema(resp, 50, False)
    assert pos.tolist() == [6] and strength.tolist() == [90]


@pytest.mark.parametrize("bad", [dict(threshold=0), dict(row_step=0), dict(row_step=1.5)])
def test_edge_options_validate(bad):
    with pytest.raises(ValueError):
        EdgeOptions(**bad)


# --- stage 2 --------------------------------------------------------------------------------------
def _points(kind, line, pos, shape=(50, 200)):
    line = np.asarray(line)
    pos = np.asarray(pos, float)
    return EdgePoints(kind, shape, line.astype(np.intp), np.rint(pos).astype(np.intp), pos,
                      np.full(line.shape, 100.0), 2)


def test_chain_of_a_straight_edge_is_one_segment():
    lines = np.arange(5, 25)
    pos = 50.0 + 0.3 * lines
    seg = chain_segments(_points(EdgeKind.LEFT, lines, pos))
    assert len(seg) == 1
    # y of scan line i is 1 + 2 i
    assert np.allclose(seg.p0_px[0], [50 + 0.3 * 5, 11.0])
    assert np.allclose(seg.p1_px[0], [50 + 0.3 * 24, 49.0])
    assert seg.n_points[0] == 20 and seg.rms_px[0] == pytest.approx(0.0, abs=1e-9)


def test_singletons_are_removed():
    seg = chain_segments(_points(EdgeKind.RIGHT, [3, 10, 20], [5.0, 60.0, 120.0]))
    assert len(seg) == 0


def test_branch_is_pruned_to_the_longer_straight_part():
    # an L: 20 points of a straight edge plus a 6-point side branch leaving it
    lines = list(range(10, 30)) + list(range(24, 30))
    pos = [80.0] * 20 + [80.0 + 2.0 * (k - 23) for k in range(24, 30)]
    seg = chain_segments(_points(EdgeKind.LEFT, lines, pos), ChainOptions(link_px=3))
    assert len(seg) == 1
    assert np.allclose(seg.p0_px[0, 0], 80.0, atol=1e-6)
    assert np.allclose(seg.p1_px[0, 0], 80.0, atol=1e-6)


def _seg_set(seg):
    return sorted((round(float(a[0]), 3), round(float(a[1]), 3), round(float(b[0]), 3),
                   round(float(b[1]), 3)) for a, b in zip(seg.p0_px, seg.p1_px))


def test_a_bent_chain_is_split_into_its_straight_pieces():
    # the transposed scan of a close bar: the near edge (20 columns at row 40) continues into a
    # slanting side edge of the same polarity (12 columns, 1.5 px per column): an L with one
    # point per scan line, which never branches
    lines = list(range(10, 30)) + list(range(30, 42))
    pos = [40.0] * 20 + [40.0 - 1.5 * (k - 29) for k in range(30, 42)]
    pts = _points(EdgeKind.BOTTOM, lines, pos)
    seg = chain_segments(pts)
    assert len(seg) == 2
    # scan line i is image column 1 + 2 i; the near edge from column 21 to 59 at y = 40
    near = np.nonzero(np.abs(seg.p0_px[:, 1] - seg.p1_px[:, 1]) < 1e-6)[0]
    assert near.size == 1
    assert np.allclose([seg.p0_px[near[0]], seg.p1_px[near[0]]], [[21.0, 40.0], [59.0, 40.0]])
    assert seg.n_points[near[0]] == 20
    side = 1 - near[0]
    assert np.allclose([seg.p0_px[side], seg.p1_px[side]], [[61.0, 38.5], [83.0, 22.0]])
    # without the split, the least-squares pruning keeps one line through the L, neither piece
    one = chain_segments(pts, ChainOptions(split_rounds=0))
    assert len(one) == 1 and not np.allclose(one.p0_px[0, 1], one.p1_px[0, 1], atol=0.5)


def test_a_chain_along_several_bars_gives_a_segment_per_piece():
    # far edges of two bars (y = 20, columns 21-45 and 79-105, the side's last point on it)
    # joined through side edges and the runway's start line (y = 30): a U-shaped path; the
    # collinear far edges are two segments, the start line a third
    lines, pos = [], []
    for k in range(10, 23):  # far edge of bar A
        lines.append(k), pos.append(20.0)
    for k in range(23, 28):  # side down to the start line
        lines.append(k), pos.append(20.0 + 2.0 * (k - 22))
    for k in range(28, 35):  # start line between the bars
        lines.append(k), pos.append(30.0)
    for k in range(35, 40):  # side up
        lines.append(k), pos.append(30.0 - 2.0 * (k - 34))
    for k in range(40, 53):  # far edge of bar B
        lines.append(k), pos.append(20.0)
    seg = chain_segments(_points(EdgeKind.TOP, lines, pos, (80, 200)))
    got = _seg_set(seg)
    assert (21.0, 20.0, 45.0, 20.0) in got and (79.0, 20.0, 105.0, 20.0) in got
    assert (55.0, 30.0, 69.0, 30.0) in got
    assert all(not (a < 60 < c and b == 20.0) for a, b, c, _ in got)  # no segment over the gap


def test_straight_chains_are_not_touched_by_the_split():
    rng = np.random.default_rng(3)
    lines, pos = [], []
    for c in range(8):  # straight noisy chains far apart, a few outliers each
        ln = np.arange(5, 5 + int(rng.integers(6, 40)))
        p = 20.0 + 22.0 * c + rng.uniform(-0.8, 0.8) * (ln - 5) / 4 + rng.normal(0, 0.2, ln.size)
        p[rng.integers(0, ln.size, 2)] += 1.6
        lines.extend(ln), pos.extend(p)
    order = np.lexsort((pos, lines))
    pts = _points(EdgeKind.LEFT, np.asarray(lines)[order], np.asarray(pos)[order], (80, 400))
    a, b = chain_segments(pts), chain_segments(pts, ChainOptions(split_rounds=0))
    assert len(a) == len(b) == 8
    for f in ("p0_px", "p1_px", "n_points", "strength", "rms_px"):
        assert np.array_equal(getattr(a, f), getattr(b, f))


@given(seed=st.integers(0, 10_000), n_chains=st.integers(1, 8))
def test_compiled_branch_vote_equals_its_numpy_reference(seed, n_chains):
    from vision.chains import _vote_reference
    from vision.kernels import branch_vote

    rng = np.random.default_rng(seed)
    sizes = rng.integers(2, 40, n_chains)
    n = int(sizes.sum())
    t = np.round(rng.uniform(0, 100, n) * 2) / 2  # repeated values: zero-length pairs occur
    x = np.round(rng.uniform(0, 30, n) * 4) / 4
    order = rng.permutation(n).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    k = 10
    ks = np.minimum(k, sizes).astype(np.int64)
    samp = np.where(np.arange(k)[None] < ks[:, None],
                    np.minimum(rng.integers(0, 40, (n_chains, k)), (sizes - 1)[:, None]), 0)
    w0 = rng.uniform(0, 1, n)
    w_ref, w_got = w0.copy(), w0.copy()
    _vote_reference(t, x, order, starts, sizes, samp, ks, 1.0, w_ref)
    branch_vote(t, x, order, starts, sizes.astype(np.int64), samp.astype(np.int64), ks, 1.0,
                w_got)
    assert np.array_equal(w_ref, w_got)


def test_transposed_kinds_map_back_to_image_coordinates():
    lines = np.arange(10, 20)
    seg = chain_segments(_points(EdgeKind.TOP, lines, np.full(10, 33.0)))
    # TOP: scan line = column; position along it = y
    assert np.allclose(seg.p0_px[0], [21.0, 33.0]) and np.allclose(seg.p1_px[0], [39.0, 33.0])


# --- stage 3 --------------------------------------------------------------------------------------
def test_rectangle_gives_one_lrbt_quad_at_its_corners():
    g = _rect_image(40.3, 30.6, 100.2, 80.4)
    pts = detect_edges(g)
    segs = {k: chain_segments(v) for k, v in pts.items()}
    q = find_quads(segs[EdgeKind.LEFT], segs[EdgeKind.RIGHT], segs[EdgeKind.TOP],
                   segs[EdgeKind.BOTTOM])
    assert len(q) == 1 and q.sides == ("LRBT",)
    expected = np.array([[40.3, 80.4], [100.2, 80.4], [100.2, 30.6], [40.3, 30.6]])
    assert np.allclose(q.corners_px[0], expected, atol=0.3)
    assert q.unequal_sides[0] < 1e-3
    assert q.beyond_px[0] < 3.0


def test_dark_rectangle_gives_no_quad():
    g = 255 - _rect_image(40.0, 30.0, 100.0, 80.0)
    pts = detect_edges(g)
    segs = {k: chain_segments(v) for k, v in pts.items()}
    assert len(find_quads(segs[EdgeKind.LEFT], segs[EdgeKind.RIGHT], segs[EdgeKind.TOP],
                          segs[EdgeKind.BOTTOM])) == 0


def test_line_intersection():
    X = line_intersection([0, 0], [2, 2], [0, 2], [2, 0])
    assert np.allclose(X, [1, 1])
    assert np.all(np.isnan(line_intersection([0, 0], [1, 0], [0, 1], [1, 1])))


# --- stage 4 --------------------------------------------------------------------------------------
MARKER = load_marker("septfonds")
XC = np.array([0.5 * (b.x_left_m + b.x_right_m) for b in MARKER.bars])
WB = np.array([b.width_m for b in MARKER.bars])


def _marker_quads(distance_m=300.0, lateral_m=0.0, roll_deg=0.0):
    cam = small_camera()
    R, p = approach_pose(distance_m, lateral_m=lateral_m, roll_deg=roll_deg)
    uv = project_inR(cam.intrinsics.K, R, p, MARKER.corners_inR_m().reshape(-1, 3))
    return uv.reshape(-1, 4, 2)


def _quads(corners):
    n = len(corners)
    return Quads(np.asarray(corners, float), np.zeros(n), np.zeros(n), ("LRBT",) * n)


def test_pattern_ratios_of_septfonds():
    r = pattern_ratios(XC, WB)
    assert r[0, 1] == pytest.approx(4.5 / 1.5) and r[2, 3] == pytest.approx(6.0 / 1.5)
    assert r[0, 5] == pytest.approx(24.0 / 1.5)


def test_exact_marker_matches_with_a_small_cost():
    m = match_marker(_quads(_marker_quads()), XC, WB)
    assert m.accepted and m.assignment.tolist() == list(range(6))
    # only the perspective terms remain: converging long axes, near edge wider than far edge
    assert m.cost < 0.1 < MatchOptions().max_cost_per_bar * 6


@given(seed=st.integers(0, 10_000), n_extra=st.integers(0, 40), drop=st.integers(-1, 5))
def test_marker_found_among_distractors(seed, n_extra, drop):
    rng = np.random.default_rng(seed)
    bars = _marker_quads(300.0 + 200 * rng.random(), lateral_m=5 * rng.standard_normal())
    keep = [i for i in range(6) if i != drop]
    # distractors: random small quads away from the marker's near-edge line
    centres = np.column_stack([rng.uniform(0, 640, n_extra), rng.uniform(0, 700, n_extra)])
    centres[:, 1] = np.where(np.abs(centres[:, 1] - bars[0, 0, 1]) < 30, centres[:, 1] + 60,
                             centres[:, 1])
    size = rng.uniform(2, 10, (n_extra, 1, 1))
    unit = np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]], float)[None]
    extra = centres[:, None, :] + size * unit * [1.0, 0.5]
    allq = np.concatenate([bars[keep], extra]) if n_extra else bars[keep]
    order = rng.permutation(len(allq))
    m = match_marker(_quads(allq[order]), XC, WB)
    assert m.accepted
    got = [int(order[a]) if a >= 0 else -1 for a in m.assignment]
    expected = [keep.index(i) if i in keep else -1 for i in range(6)]
    assert got == expected


@pytest.mark.parametrize("seed", range(5))
def test_clutter_costs_more_than_the_marker(seed):
    """Perfect rectangles of random sizes and aspect ratios (clutter, not a marker) match worse
    than the real marker seen with 0.3 px corner noise (the image-level rejection of clutter is
    in test_vision.py: real clutter also has poor goodness and fails the top-view check)."""
    rng = np.random.default_rng(seed)
    n = 60
    centres = np.column_stack([rng.uniform(0, 640, n), rng.uniform(0, 480, n)])
    size = np.stack([rng.uniform(2, 20, n), rng.uniform(2, 20, n)], axis=1)[:, None, :]
    unit = np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]], float)[None]
    clutter = match_marker(_quads(centres[:, None, :] + size * unit), XC, WB)
    bars = _marker_quads(200.0, lateral_m=rng.uniform(-10, 10), roll_deg=rng.uniform(-10, 10))
    genuine = match_marker(_quads(bars + rng.normal(0, 0.3, bars.shape)), XC, WB)
    assert genuine.accepted and genuine.assignment.tolist() == list(range(6))
    assert clutter.cost > 1.5 * genuine.cost


def test_too_few_bars_are_rejected():
    bars = _marker_quads()
    m = match_marker(_quads(bars[[2]]), XC, WB)
    assert not m.accepted and "fewer than 2" in m.reason
    m2 = match_marker(_quads(bars[[2, 3]]), XC, WB)  # two: left to the top-view check
    assert m2.accepted and m2.assignment.tolist() == [-1, -1, 0, 1, -1, -1]
    m3 = match_marker(_quads(bars[[2, 3]]), XC, WB, MatchOptions(min_matched=3))
    assert not m3.accepted and "fewer than 3" in m3.reason
    gap = match_marker(_quads(bars[[0, 2, 5]]), XC, WB)
    assert gap.accepted and gap.assignment.tolist() == [0, -1, 1, -1, -1, 2]


# the candidates of septfonds-wide seed 2's frame at 414.2 m (distorted px, rounded): the six
# bars, 6 x 5 px, whose goodness is mostly the scans' 2 px quantisation of the segment ends, and
# two strokes of the runway numerals, 12 x 6 px and nearly perfect rectangles, 31 px apart and
# 42 px beyond the bars' near edges
_WIDE_414_CORNERS = [
    [[915.7, 693.8], [923.0, 690.0], [924.0, 685.2], [917.9, 685.4]],
    [[935.5, 690.3], [941.6, 690.7], [942.4, 684.7], [936.1, 685.3]],
    [[954.2, 690.0], [960.5, 689.6], [960.6, 684.4], [954.6, 684.4]],
    [[978.7, 689.0], [985.5, 689.3], [984.9, 683.8], [979.7, 683.8]],
    [[997.7, 687.4], [1004.5, 691.4], [1003.4, 683.0], [997.2, 683.0]],
    [[1016.3, 686.4], [1023.5, 689.8], [1022.2, 685.0], [1015.2, 681.9]],
    [[947.4, 648.6], [959.7, 648.6], [959.9, 642.7], [948.1, 643.0]],
    [[978.1, 648.1], [990.3, 647.8], [989.4, 642.0], [977.4, 642.2]]]
_WIDE_414_BEYOND_PX = [4.4, 10.8, 6.8, 10.6, 4.4, 14.0, 3.4, 5.3]
_WIDE_414_UNEQUAL = [0.401, 0.041, 0.011, 0.083, 0.428, 0.007, 0.004, 0.001]


def _wide_414(keep):
    keep = list(keep)
    sides = ("LRBT",) * 4 + ("LRB", "LRBT", "LRBT", "LRBT")
    return Quads(np.array(_WIDE_414_CORNERS)[keep], np.array(_WIDE_414_BEYOND_PX)[keep],
                 np.array(_WIDE_414_UNEQUAL)[keep], tuple(sides[i] for i in keep))


def test_small_bars_are_not_rejected_for_their_quantisation():
    # the route is the seed's: the two numeral strokes (four bars missing) are cheapest, and the
    # top view refutes them (the detector's next attempt drops their candidates)
    first = match_marker(_wide_414(range(8)), XC, WB)
    assert first.accepted and set(first.assignment[first.assignment >= 0].tolist()) == {6, 7}
    # without them the route is true bars 1-3; by the seed's terms they cost 0.47 per bar, over
    # the threshold: the frame was lost (docs/vision.md)
    bars = _wide_414(range(6))
    seed_terms = match_marker(bars, XC, WB, MatchOptions(noise_px=0.0))
    assert seed_terms.assignment.tolist() == [-1, 1, 2, 3, -1, -1]
    assert not seed_terms.accepted and seed_terms.cost_per_bar > 0.45
    # noise-normalised, the same route is well inside it
    m = match_marker(bars, XC, WB)
    assert m.accepted and m.assignment.tolist() == [-1, 1, 2, 3, -1, -1]
    assert m.cost == pytest.approx(seed_terms.cost)  # the route's cost is the seed's
    assert m.cost_per_bar < 0.5 * MatchOptions().max_cost_per_bar


def test_noise_normalisation_leaves_large_bars_at_the_seed_terms():
    # 0.3 px corner noise on the marker: every term of the threshold's cost keeps between
    # L^2 / (L^2 + noise_px^2) of its weight for the smallest and the largest reference length
    # L (the bars' widths and heights); at 30 m (bars ~45 px wide, taller) that is >= 0.95, at
    # 300 m (~5 x 3-4 px) <= 0.25
    n2 = MatchOptions().noise_px ** 2
    rng = np.random.default_rng(3)
    for distance_m in (30.0, 300.0):
        bars = _marker_quads(distance_m)
        q = _quads(bars + rng.normal(0, 0.3, bars.shape))
        c = q.corners_px
        w = 0.5 * (np.linalg.norm(c[:, 1] - c[:, 0], axis=1)
                   + np.linalg.norm(c[:, 2] - c[:, 3], axis=1))
        h = np.linalg.norm(0.5 * (c[:, 2] + c[:, 3]) - 0.5 * (c[:, 0] + c[:, 1]), axis=1)
        L = np.concatenate([w, h])
        lo, hi = (x**2 / (x**2 + n2) for x in (L.min(), L.max()))
        assert (lo >= 0.95) if distance_m == 30.0 else (hi <= 0.25)
        damped = match_marker(q, XC, WB)
        seed_terms = match_marker(q, XC, WB, MatchOptions(noise_px=0.0))
        assert damped.assignment.tolist() == seed_terms.assignment.tolist() == list(range(6))
        assert seed_terms.cost_per_bar == pytest.approx(seed_terms.cost / 6, rel=1e-9)
        assert lo * seed_terms.cost_per_bar <= damped.cost_per_bar <= hi * seed_terms.cost_per_bar


def test_direction_term_follows_the_vanishing_point():
    from vision.matching import direction_cos

    # bars on the ground under a homography: their sides and axes meet at one vanishing point,
    # so every bar's axis points at every other bar's side-line vanishing point (cos 1), while
    # the axes themselves are far from parallel at this close, shallow view
    cam = small_camera()
    R, p = approach_pose(40.0, 2.5, 1.5, 0.0, 0.0)
    uv = project_inR(cam.intrinsics.K, R, p, MARKER.corners_inR_m().reshape(-1, 3))
    c = uv.reshape(-1, 4, 2)
    cos = direction_cos(c)
    assert np.allclose(cos, 1.0, atol=1e-9)
    axis = 0.5 * (c[:, 2] + c[:, 3]) - 0.5 * (c[:, 0] + c[:, 1])
    axis /= np.linalg.norm(axis, axis=1)[:, None]
    assert np.min(np.abs(axis @ axis.T)) < 0.9  # the seed's parallel-axis term would charge this
    # parallelograms (sides parallel: the vanishing point at infinity) give the angle between the
    # axes: bar 1 sheared by atan(0.5) against the upright bar 0
    par = np.array([[[0, 10], [4, 10], [4, 0], [0, 0]], [[20, 10], [24, 10], [29, 0], [25, 0]]],
                   float)
    cos = direction_cos(par)
    assert cos[0, 1] == pytest.approx(np.cos(np.arctan(0.5)), abs=1e-12)
    assert cos[1, 0] == pytest.approx(np.cos(np.arctan(0.5)), abs=1e-12)
    assert cos[0, 0] == pytest.approx(1.0) and cos[1, 1] == pytest.approx(1.0)
    # a bar whose sides meet at a known point V: the cos at another bar is that of the angle
    # between its axis and the direction to V
    v = np.array([10.0, -100.0])
    quad = np.array([[[0, 10], [8, 10], [0, 0], [0, 0]], [[30, 10], [34, 10], [34, 0], [30, 0]]],
                    float)
    quad[0, 3] = quad[0, 0] + 0.1 * (v - quad[0, 0])  # FL on NL -> V
    quad[0, 2] = quad[0, 1] + 0.1 * (v - quad[0, 1])  # FR on NR -> V
    d = v - np.array([32.0, 10.0])  # from bar 1's near-edge midpoint
    expected = abs(d @ [0.0, -1.0]) / np.linalg.norm(d)
    assert direction_cos(quad)[0, 1] == pytest.approx(expected, abs=1e-12)


def test_close_shallow_marker_pays_nothing_for_converging_axes():
    # the view of tests/test_vision.py's near, flat corner at half the distance: the middle
    # bars' axes differ by 62 deg, and the seed's parallel-axis term charged the route 0.42;
    # exact bars pay no direction cost at all now
    cam = small_camera()
    R, p = approach_pose(60.0, 2.5, 1.5, 0.0, 0.0)
    uv = project_inR(cam.intrinsics.K, R, p, MARKER.corners_inR_m().reshape(-1, 3))
    q = _quads(uv.reshape(-1, 4, 2))
    m = match_marker(q, XC, WB)
    assert m.accepted and m.assignment.tolist() == list(range(6))
    free = match_marker(q, XC, WB, MatchOptions(w_direction=0.0))
    assert m.cost == pytest.approx(free.cost, abs=1e-9)
    c = q.corners_px
    axis = 0.5 * (c[:, 2] + c[:, 3]) - 0.5 * (c[:, 0] + c[:, 1])
    axis /= np.linalg.norm(axis, axis=1)[:, None]
    cosd = np.sum(axis[:-1] * axis[1:], axis=1)
    assert np.degrees(np.arccos(cosd.min())) > 60.0
    assert 0.1 * np.sum(1.0 / cosd**2 - 1.0) > 0.4


def test_no_candidates():
    m = match_marker(Quads.empty(), XC, WB)
    assert not m.accepted and m.reason == "no bar candidates"


# --- stage 5 --------------------------------------------------------------------------------------
@pytest.mark.parametrize("distance_m", [100.0, 160.0])
def test_top_view_refinement_recovers_corners(distance_m):
    cam = small_camera()
    R, p = approach_pose(distance_m, lateral_m=2.0)
    img, und, _ = render_marker_image(cam, MARKER, R, p, pixel_noise=1.0)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    rng = np.random.default_rng(1)
    H0 = homography_from_points(MARKER.corners_inR_m().reshape(-1, 3)[:, [0, 2]],
                                und.reshape(-1, 2) + rng.normal(0, 0.7, (24, 2)))
    ref = refine_corners(gray, cam, MARKER, H0, RefineOptions())
    err = ref.corners_px - und
    assert np.all(np.isfinite(err))
    assert np.sqrt(np.mean(err**2)) < 0.15
    assert np.all(np.linalg.eigvalsh(ref.cov_px2.reshape(-1, 2, 2)) > 0)


def test_refinement_undistorts():
    cam = small_camera(k1=-0.3, k2=0.1)
    p = np.array([-3.0, -9.9, -150.0])
    R = look_at(p, (14.0, 0.0, 10.0))  # the marker in the left part of the image
    img, und, dist = render_marker_image(cam, MARKER, R, p, pixel_noise=1.0)
    assert np.abs(und - dist).max() > 1.0  # the lens really moves the marker here
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    H0 = homography_from_points(MARKER.corners_inR_m().reshape(-1, 3)[:, [0, 2]],
                                und.reshape(-1, 2) + 0.5)
    ref = refine_corners(gray, cam, MARKER, H0)
    assert np.sqrt(np.mean((ref.corners_px - und) ** 2)) < 0.1


@pytest.mark.parametrize("distance_m, gap_px, roll_deg", [(60.0, 4.0, 0.0), (80.0, 4.0, 1.0)])
def test_bars_whose_near_edge_is_just_above_the_bottom_row_are_all_refined(distance_m, gap_px,
                                                                          roll_deg):
    """The marker's near edge ``gap_px`` above the image's bottom row (the principal point moved
    to put it there), so the near sides' search windows reach past the image: each line is
    searched on its valid samples around the window's middle and all six bars are refined and
    detected (was: a line with any sample outside the image gave no point, so no near side
    did; at 60 m no bar was refined, at 80 m 4 of 6: seed 3 of septfonds-narrow at 93.7 m)."""
    from datasets.camera import Camera, CameraIntrinsics
    from vision import MarkerDetector

    R, p = approach_pose(distance_m, lateral_m=1.0, roll_deg=roll_deg)
    i = small_camera().intrinsics
    _, und0, _ = render_marker_image(small_camera(), MARKER, R, p)
    cy = i.cy_px + (i.height_px - 1 - gap_px) - und0[:, :2, 1].max()  # near corners at the gap
    cam = Camera("bottom", CameraIntrinsics(i.width_px, i.height_px, i.fx_px, i.fy_px, i.cx_px, cy))
    img, und, _ = render_marker_image(cam, MARKER, R, p, pixel_noise=1.0)
    assert np.isclose(und[:, :2, 1].max(), i.height_px - 1 - gap_px)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    H0 = homography_from_points(MARKER.corners_inR_m().reshape(-1, 3)[:, [0, 2]],
                                und.reshape(-1, 2)
                                + np.random.default_rng(1).normal(0, 0.5, (24, 2)))
    ref = refine_corners(gray, cam, MARKER, H0, RefineOptions())
    assert np.all(np.isfinite(ref.corners_px))
    assert np.sqrt(np.mean((ref.corners_px - und) ** 2)) < 0.2
    det = MarkerDetector(cam, MARKER).detect(img)
    assert det.detected and det.n_bars == 6, det.reason
    assert np.abs(det.corners_px - und).max() < 0.6


def test_visible_footprint_is_the_image_area_of_the_marker_area_in_front_of_the_camera():
    """``_footprint_px2`` against counting image pixels: a rectangle in R inside the image, one
    reaching past its border, and one whose homography puts part of it behind the camera."""
    from vision.refine import _footprint_px2

    shape = (480, 640)
    vv, uu = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    for H, xr, zr in [(np.array([[10.0, 0, 320], [0, 8.0, 100], [0, 0, 1]]), (-5, 5), (0, 30)),
                      (np.array([[40.0, 0, 320], [0, 30.0, 300], [0, 0, 1]]), (-15, 15), (0, 30)),
                      (np.array([[20.0, 0, 320], [0, 5.0, 200], [0, 0.05, 1]]),
                       (-15, 15), (-40, 20))]:
        q = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1) @ np.linalg.inv(H).T
        x, z = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        w = (np.stack([x, z, np.ones_like(x)], axis=1) @ H.T)[:, 2] / q[:, 2]  # > 0: in front
        inside = (x >= xr[0]) & (x <= xr[1]) & (z >= zr[0]) & (z <= zr[1]) & (np.sign(q[:, 2])
                                                                             * w > 0)
        assert abs(_footprint_px2(H, xr, zr, shape) - inside.sum()) < 0.02 * inside.sum() + 700


def test_the_top_view_of_a_homography_spreading_the_marker_past_the_image_is_bounded():
    """A (wrong) homography that spreads the marker area over ~4600 x 2400 px with only its
    far right part (beyond the last bar's far corner, put at (60, 45) px) in the image: the top
    view is sized by the footprint of that part (at most ``max_footprint_ratio *
    oversample**2`` samples per footprint pixel), not by the scale at the marker's centre (2.5
    million samples without the bound), and still samples all of the visible part."""
    from vision.refine import _footprint_px2, _round_top_view_raw

    cam = small_camera()
    gray = np.full((480, 640), 80, np.uint8)
    su, sv = 160.0, 100.0  # px per m
    xc, zc = MARKER.bars[-1].x_right_m, MARKER.far_z_m
    H = np.array([[su, 0.0, 60.0 - su * xc], [0.0, sv, 45.0 - sv * zc], [0.0, 0.0, 1.0]])
    o = RefineOptions()
    tv, _, _ = _round_top_view_raw(gray, cam, MARKER, H, o)
    nz, nx = tv.image.shape
    F = _footprint_px2(H, (tv.x0_m, tv.x0_m + (nx - 1) / tv.sx),
                       (tv.z0_m, tv.z0_m + (nz - 1) / tv.sz), gray.shape)
    assert 3e4 < F < 3e5
    assert tv.image.size <= 1.05 * o.max_footprint_ratio * o.oversample**2 * F
    # the visible part, F / (su sv) m^2, is all sampled at sx x sz per m^2
    assert tv.valid.sum() == pytest.approx(F / (su * sv) * tv.sx * tv.sz, rel=0.05)
    unbounded, _, _ = _round_top_view_raw(gray, cam, MARKER, H,
                                          RefineOptions(max_footprint_ratio=np.inf))
    assert unbounded.image.size > 2e6 and unbounded.image.size > 2 * tv.image.size


def test_a_homography_with_bars_behind_the_camera_is_refused_before_its_top_view(monkeypatch):
    """A homography whose horizon (``w = 0``) crosses the marker (bars beyond z_R = 10 m behind
    the camera) is a PoseError before any top view is built (was: its whole top view went
    through the per-pixel remap, the path for ``w <= 0``, and then found no bar)."""
    import vision.refine as refine
    from vision.pose import PoseError

    remapped = []
    real_remap = refine._top_view_remap
    monkeypatch.setattr(refine, "_top_view_remap",
                        lambda *args: remapped.append(1) or real_remap(*args))
    H = np.array([[30.0, 0.0, 320.0], [0.0, 20.0, 100.0], [0.0, -0.1, 1.0]])
    with pytest.raises(PoseError, match="behind the camera"):
        refine_corners(np.full((480, 640), 80, np.uint8), small_camera(), MARKER, H)
    assert remapped == []


def test_a_round_whose_homography_puts_a_bar_behind_the_camera_is_refused(monkeypatch):
    """The close benchmark's 20 m frame (the marker past the image, rejected): a wrong match
    confirms junk in its first refinement round whose homography puts bars behind the camera;
    that round is refused before its top view (was: the whole top view, 1441 x 1711, through
    the per-pixel remap, 105 ms of the frame's 174)."""
    from datasets.render.renderer import Renderer, camera_pose_on_approach
    from datasets.scenario import load_scenario
    from vision import MarkerDetector
    import vision.refine as refine

    sc = load_scenario("septfonds-wide")
    cam = sc.cameras[0].camera
    assert not cam.intrinsics.has_distortion  # so a top view in front takes warpPerspective
    R, p = camera_pose_on_approach(20.0, 12.0 + 20.0 * np.tan(np.radians(3.0)), 3.0, -1.0, -9.0,
                                   1.0)  # benchmarks/bench_vision.py's close frames, nearest
    frame = Renderer(cam, sc.runway, sc.render[0], seed=0).render(R, p, frame_id=16)
    img = cv2.imdecode(np.frombuffer(frame.encode(), np.uint8), cv2.IMREAD_UNCHANGED)
    corners = sc.runway.marker.corners_inR_m()[:, :, [0, 2]].reshape(-1, 2)
    seen, remapped = [], []
    real_round, real_remap = refine._round_top_view_raw, refine._top_view_remap

    def round_top_view(gray, camera, marker, H, o):
        seen.append(float(np.min(np.c_[corners, np.ones(len(corners))] @ H[2])))
        return real_round(gray, camera, marker, H, o)

    def remap(*args):
        remapped.append(args[3] * args[4])
        return real_remap(*args)

    monkeypatch.setattr(refine, "_round_top_view_raw", round_top_view)
    monkeypatch.setattr(refine, "_top_view_remap", remap)
    det = MarkerDetector(cam, sc.runway.marker).detect(img)
    assert not det.detected
    assert seen and min(seen) > 0.0  # every top view of a homography with the bars in front
    assert remapped == []


def test_shifted_contrasts_show_the_bars_under_each_reading():
    """Under the true homography every bar is bright; under the reading moved by one spacing
    (4.5 m: bars 0, 1, 3, 4 taken for 1, 2, 4, 5) positions 0 (off the pattern, on the grass)
    and 3 (the ground right of bar 2) show no bar, the others fall on real bars."""
    cam = small_camera()
    R, p = approach_pose(250.0, lateral_m=1.0)
    img, und, _ = render_marker_image(cam, MARKER, R, p, pixel_noise=1.0)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    H = homography_from_points(MARKER.corners_inR_m().reshape(-1, 3)[:, [0, 2]],
                               und.reshape(-1, 2))
    C = shifted_contrasts(gray, cam, MARKER, H, np.array([0.0, 4.5, 15.0]))
    assert C.shape == (3, 6)
    assert np.all(C[0] > 60)  # bars of 210 on a runway of 75
    assert np.all(C[1][[1, 2, 4, 5]] > 60) and np.all(C[1][[0, 3]] < 10)
    assert np.all(C[2][3:] > 60) and np.all(C[2][:3] < 10)  # bars 0-2 read as 3-5



def test_reading_order_puts_the_reading_showing_more_bars_first():
    """Three bars of septfonds' symmetric pattern matched: read as bars 3-5 (wrong) or 0-2
    (right, all six bars in the image). The right reading goes first whichever order the
    readings come in; when both show as many bars (only bars 0-2 painted) the order is kept."""
    cam = small_camera()
    R, p = approach_pose(120.0, lateral_m=1.0)
    right = np.array([0, 1, 2, -1, -1, -1])
    wrong = np.array([-1, -1, -1, 0, 1, 2])
    img, _, dist = render_marker_image(cam, MARKER, R, p, pixel_noise=1.0)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    o = RefineOptions()
    assert reading_order(gray, cam, MARKER, dist, [wrong, right], o, min_bar_px=0.0) == [1, 0]
    assert reading_order(gray, cam, MARKER, dist, [right, wrong], o, min_bar_px=0.0) == [0, 1]
    assert reading_order(gray, cam, MARKER, dist, [wrong], o, min_bar_px=0.0) == [0]
    # the bars are ~14 px wide here: below the default min_bar_px the order is kept
    assert reading_order(gray, cam, MARKER, dist, [wrong, right]) == [0, 1]
    half, _, dist = render_marker_image(cam, MARKER, R, p, pixel_noise=1.0, bars=(0, 1, 2))
    gray = cv2.cvtColor(half, cv2.COLOR_BGR2GRAY)
    assert reading_order(gray, cam, MARKER, dist, [wrong, right], o, min_bar_px=0.0) == [0, 1]
    assert reading_order(gray, cam, MARKER, dist, [right, wrong], o, min_bar_px=0.0) == [0, 1]

@pytest.mark.parametrize("make", [
    lambda: ChainOptions(link_px=0), lambda: ChainOptions(min_points=1),
    lambda: ChainOptions(split_rounds=-1), lambda: ChainOptions(split_rounds=1.5),
    lambda: MatchOptions(w_ratio=-1.0), lambda: MatchOptions(min_matched=0),
    lambda: RefineOptions(min_points=1), lambda: RefineOptions(corner_frac=0.6),
])
def test_stage_options_validate(make):
    with pytest.raises(ValueError):
        make()


def test_detector_options_validate():
    from vision import DetectorOptions

    with pytest.raises(TypeError):
        DetectorOptions(edges=ChainOptions())
    with pytest.raises(ValueError):
        DetectorOptions(max_rms_px=0.0)
