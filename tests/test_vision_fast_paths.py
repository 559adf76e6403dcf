"""The vectorised stages 1, 2 and 5 against straightforward reference implementations.

The fast paths (candidate-first extremum search, the column scan without a transpose and in a
region only, chains as connected components of the point graph, all branching chains at once,
every side of every bar in one pass) must give the same points, chains and lines as the plain
definitions they replace; the references here are written for clarity, not speed.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from datasets.runway import load_marker
from vision import DetectorOptions, MarkerDetector
from vision.chains import ChainOptions, _components, _main_branch, chain_segments, \
    chain_segments_many
from vision.edges import EdgeKind, EdgeOptions, ScanRegion, column_scan, detect_edges
from vision.quads import (QuadOptions, _clamp_matrix, _clamping, _side_pairs_reference,
                          clamp_region, find_quads, side_pairs)
from vision.kernels import box_sums, edge_points
from vision.pose import homography_from_points
from vision.refine import (RefineOptions, _contrast, _corners, _edge_points, _fit_lines,
                           _rect_contrast, _rect_contrast_reference, _round_top_view, _Side,
                           _side_table, _side_table_reference, _TopView, top_view)

from test_vision_images import approach_pose, render_marker_image, small_camera

MARKER = load_marker("septfonds")


# --- stage 1 --------------------------------------------------------------------------------------
def _reference_scan(response: np.ndarray, threshold: float, positive: bool):
    """Extrema along each row by the definition: >= left, > right, beyond the threshold."""
    r = response.astype(np.int64) * (1 if positive else -1)
    c, left, right = r[:, 1:-1], r[:, :-2], r[:, 2:]
    m = (c > threshold) & (c >= left) & (c > right)
    line, pos = np.nonzero(m)
    pos = pos + 1
    vl, vc, vr = (r[line, pos + k].astype(np.float64) for k in (-1, 0, 1))
    den = vl - 2 * vc + vr
    off = np.clip(np.where(den < 0, 0.5 * (vl - vr) / np.where(den < 0, den, 1.0), 0.0), -.5, .5)
    return line, pos, pos + off, vc


def _reference_edges(gray: np.ndarray, options: EdgeOptions):
    """Stage 1 as the seed describes it: Sobel rows of the image and of its transpose."""
    out = {}
    for img, kinds in ((gray, (EdgeKind.LEFT, EdgeKind.RIGHT)),
                       (gray.T.copy(), (EdgeKind.TOP, EdgeKind.BOTTOM))):
        resp = cv2.Sobel(img, cv2.CV_16S, 1, 0, ksize=3)[1:-1:options.row_step]
        for kind, positive in zip(kinds, (True, False)):
            out[kind] = _reference_scan(resp, options.threshold, positive) + (resp.shape,)
    return out


@given(seed=st.integers(0, 10_000), h=st.integers(16, 70), w=st.integers(16, 70),
       step=st.integers(1, 3), threshold=st.sampled_from([20.0, 60.0, 60.5, 300.0]))
def test_edges_equal_the_reference_scan(seed, h, w, step, threshold):
    rng = np.random.default_rng(seed)
    g = cv2.GaussianBlur(rng.integers(0, 256, (h, w), dtype=np.uint8), (3, 3), 0.8)
    options = EdgeOptions(threshold=threshold, row_step=step)
    got, ref = detect_edges(g, options), _reference_edges(g, options)
    for kind in EdgeKind:
        line, pos, sub, strength, shape = ref[kind]
        p = got[kind]
        assert p.scan_shape == shape
        assert np.array_equal(p.line, line) and np.array_equal(p.pos, pos)
        assert np.array_equal(p.pos_sub_px, sub) and np.array_equal(p.strength, strength)


@given(seed=st.integers(0, 10_000), block=st.sampled_from([4, 8, 16]))
def test_column_scan_in_a_region_is_the_full_scan_restricted_to_it(seed, block):
    rng = np.random.default_rng(seed)
    h, w = rng.integers(20, 90, 2)
    g = cv2.GaussianBlur(rng.integers(0, 256, (h, w), dtype=np.uint8), (3, 3), 0.8)
    blocks = rng.random((-(-h // block), -(-w // block))) < 0.3
    region = ScanRegion(block, blocks)
    full, part = column_scan(g), column_scan(g, region=region)
    for kind in (EdgeKind.TOP, EdgeKind.BOTTOM):
        f = full[kind]
        xy = np.rint(f.xy_px()).astype(int)  # x = scanned column, y = row
        inside = blocks[xy[:, 1] // block, xy[:, 0] // block]
        p = part[kind]
        assert p.scan_shape == f.scan_shape
        assert np.array_equal(p.line, f.line[inside]) and np.array_equal(p.pos, f.pos[inside])
        assert np.array_equal(p.pos_sub_px, f.pos_sub_px[inside])


def test_threshold_is_exact_for_integer_and_float_responses():
    """The 8-bit magnitude shortcut of integer responses and the plain comparison of float ones
    both keep exactly the extrema strictly above the threshold."""
    from vision.edges import scan_extrema

    for dtype, peak in ((np.int16, 61), (np.float32, 60.3)):
        r = np.array([[0, 10, peak, 30, 0, -80, -90, -10, 0]], dtype=dtype)
        assert scan_extrema(r, 60.0, True)[1].tolist() == [2]
        assert scan_extrema(r, float(peak), True)[1].tolist() == []
        assert scan_extrema(r, 89.5, False)[1].tolist() == [6]
    big = np.array([[0, 300, 900, 300, 0]], dtype=np.int16)  # above the 8-bit range
    assert scan_extrema(big, 899.0, True)[1].tolist() == [2]
    assert scan_extrema(big, 900.0, True)[1].tolist() == []


def test_column_scan_of_a_textured_frame_equals_the_reference_scan():
    """The compiled column scan (``vision.kernels.column_extrema``) on a close-range-like frame
    (fine texture: ~10^4 points per kind, as the 40-60 m approach frames have) and in a region
    of several parts: the transposed-image definition's points inside the region, in its
    order."""
    rng = np.random.default_rng(7)
    h, w = 240, 320
    g = cv2.GaussianBlur(rng.integers(0, 256, (h, w), dtype=np.uint8), (3, 3), 0.7)
    options = EdgeOptions(threshold=40.0)
    ref = _reference_edges(g, options)
    block = 16
    blocks = np.zeros((-(-h // block), -(-w // block)), bool)
    blocks[1:6, 2:9] = blocks[8:13, 12:19] = blocks[0, 19] = True  # three parts
    for region in (None, ScanRegion(block, blocks)):
        got = column_scan(g, options, region)
        for kind in (EdgeKind.TOP, EdgeKind.BOTTOM):
            line, pos, sub, strength, shape = ref[kind]
            col = 1 + options.row_step * line
            keep = (np.ones(line.size, bool) if region is None
                    else blocks[pos // block, col // block])
            p = got[kind]
            assert p.scan_shape == shape and keep.sum() > (5000 if region is None else 1000)
            assert np.array_equal(p.line, line[keep]) and np.array_equal(p.pos, pos[keep])
            assert np.array_equal(p.pos_sub_px, sub[keep])
            assert np.array_equal(p.strength, strength[keep])


@given(seed=st.integers(0, 10_000), n_pairs=st.integers(0, 40), n_hor=st.integers(0, 60))
def test_compiled_clamp_test_equals_the_numpy_reference(seed, n_pairs, n_hor):
    """Stage 3's clamp matrix (``vision.kernels.clamping``) is the numpy formulation's
    (``quads._clamping``) on random side pairs and horizontal segments around them, parallel
    and degenerate ones included."""
    from vision.chains import Segments

    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 200, n_pairs)
    y0 = rng.uniform(0, 100, n_pairs)
    y1 = y0 + rng.uniform(0, 40, n_pairs)
    wd = rng.uniform(2, 60, n_pairs)
    slant = rng.normal(0, 3, (4, n_pairs))
    l0, l1 = np.column_stack([x + slant[0], y0]), np.column_stack([x + slant[1], y1])
    r0 = np.column_stack([x + wd + slant[2], y0 + rng.normal(0, 2, n_pairs)])
    r1 = np.column_stack([x + wd + slant[3], y1 + rng.normal(0, 2, n_pairs)])
    hx = rng.uniform(-10, 260, n_hor)
    hy = rng.uniform(-10, 150, n_hor)
    length = rng.uniform(0, 90, n_hor)
    tilt = rng.normal(0, 0.1, n_hor)
    p0 = np.column_stack([hx, hy])
    p1 = np.column_stack([hx + length, hy + tilt * length])
    if n_hor > 2:
        p1[0] = p0[0]  # a point segment
        if n_pairs:
            p0[1], p1[1] = l0[0], l1[0]  # along a side line: parallel to it
    hor = Segments(EdgeKind.TOP, p0, p1, np.ones(n_hor, int), np.ones(n_hor), np.zeros(n_hor))
    for tol, overhang in ((3.0, 0.5), (0.0, 0.0), (8.0, 2.0)):
        ref = _clamping(hor, l0, l1, r0, r1, tol, overhang)
        got = _clamp_matrix(hor, l0, l1, r0, r1, tol, overhang)
        assert got.shape == ref.shape == (n_pairs, n_hor)
        assert np.array_equal(got, ref)


@given(seed=st.integers(0, 10_000), n=st.integers(0, 300))
def test_compiled_extremum_finish_equals_the_numpy_reference(seed, n):
    """``vision.kernels.finish_extrema`` keeps the extrema of ``edges._finish`` (its numpy
    reference) with the same sub-pixel positions and strengths, bit for bit, on random int16
    responses (plateaus, flat and saturated ones included)."""
    from vision.edges import _finish
    from vision.kernels import finish_extrema

    rng = np.random.default_rng(seed)
    v = rng.integers(-400, 400, (3, n)).astype(np.int16)
    v[:, : n // 4] = rng.integers(-3, 3, (3, n // 4))  # many ties
    v[0, : n // 8] = v[1, : n // 8]  # left plateaus
    line = rng.integers(0, 50, n).astype(np.int64)
    pos = rng.integers(1, 500, n).astype(np.int64)
    for positive in (True, False):
        ref = _finish(v[0], v[1], v[2], line, pos, positive)
        got = finish_extrema(line, pos, v[0].copy(), v[1].copy(), v[2].copy(), positive)
        for g, r in zip(got, ref):
            assert np.array_equal(g, r)


@given(seed=st.integers(0, 10_000), n_left=st.integers(0, 50), n_right=st.integers(0, 50),
       cap=st.sampled_from([3, 600]))
def test_compiled_side_pairs_equal_the_numpy_reference(seed, n_left, n_right, cap):
    """Stage 3's side pairs (``vision.kernels.nearest_pairs``) are ``_side_pairs_reference``'s,
    in the same order (by left segment, nearest right first), also when only the ``cap``
    longest segments take part."""
    from vision.chains import Segments

    rng = np.random.default_rng(seed)

    def segs(n, kind):
        x = rng.uniform(0, 300, n)
        y0 = rng.uniform(0, 200, n)
        p0 = np.column_stack([x, y0])
        p1 = np.column_stack([x + rng.normal(0, 5, n), y0 + rng.uniform(2, 80, n)])
        return Segments(kind, p0, p1, np.ones(n, int), np.ones(n), np.zeros(n))

    left, right = segs(n_left, EdgeKind.LEFT), segs(n_right, EdgeKind.RIGHT)
    o = QuadOptions(max_segments=cap)
    got, ref = side_pairs(left, right, o), _side_pairs_reference(left, right, o)
    assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])


def test_column_scan_rejects_a_region_of_the_wrong_size():
    g = np.zeros((40, 50), np.uint8)
    with pytest.raises(ValueError, match="region grid"):
        column_scan(g, region=ScanRegion(16, np.ones((2, 2), bool)))


# --- stage 2 --------------------------------------------------------------------------------------
def _partition(labels: np.ndarray) -> set[frozenset[int]]:
    groups: dict[int, set[int]] = {}
    for i, lab in enumerate(labels.tolist()):
        groups.setdefault(lab, set()).add(i)
    return {frozenset(v) for v in groups.values()}


@given(seed=st.integers(0, 10_000), n=st.integers(1, 120), link=st.integers(1, 5))
def test_chains_are_the_components_of_the_widened_scan_mask(seed, n, link):
    """The point graph gives the partition of cv2.connectedComponents on the scan mask with
    every point widened to link_px along its line (the definition of a chain)."""
    rng = np.random.default_rng(seed)
    shape = (12, 40)
    flat = rng.choice(shape[0] * shape[1], size=min(n, shape[0] * shape[1]), replace=False)
    line, pos = np.sort(flat) // shape[1], np.sort(flat) % shape[1]
    n_lab, lab = _components(line, pos, shape[1], link)
    mask = np.zeros(shape, np.uint8)
    mask[line, pos] = 1
    if link > 1:
        mask = cv2.dilate(mask, np.ones((1, link), np.uint8))
    _, ref = cv2.connectedComponents(mask, connectivity=8)
    assert _partition(lab) == _partition(ref[line, pos])
    # labels 1..n in the order of each chain's first point
    firsts = [int(np.nonzero(lab == k)[0][0]) for k in range(1, n_lab)]
    assert firsts == sorted(firsts) and lab.min() == 1


def _reference_main_branch(lab, t, x, n_lab, o: ChainOptions):
    """The per-chain loop of the definition (ChainOptions docstring)."""
    w = np.ones_like(t)
    for c in range(n_lab):
        idx = np.nonzero(lab == c)[0]
        lines, counts = np.unique(np.rint(t[idx]), return_counts=True)
        if (idx.size < max(o.branch_min_points, 4) or not np.any(counts > 1)
                or idx.size > o.branch_max_per_line * lines.size):
            continue
        pts = np.column_stack([t[idx], x[idx]])
        k = np.unique(np.linspace(0, idx.size - 1, min(o.branch_samples, idx.size)).round()
                      .astype(int))
        best, best_inl = -1, None
        for a in range(len(k)):
            for b in range(a + 1, len(k)):
                d = pts[k[b]] - pts[k[a]]
                nrm = np.hypot(*d)
                if nrm == 0:
                    continue
                n = np.array([-d[1], d[0]]) / nrm
                inl = np.abs((pts - pts[k[a]]) @ n) <= o.prune_px
                if inl.sum() > best:
                    best, best_inl = int(inl.sum()), inl
        if best_inl is not None:
            w[idx] = best_inl
    return w


@given(seed=st.integers(0, 10_000), n_chains=st.integers(1, 6))
def test_all_branching_chains_at_once_equal_the_per_chain_vote(seed, n_chains):
    rng = np.random.default_rng(seed)
    lab, t, x = [], [], []
    for c in range(1, n_chains + 1):
        n = int(rng.integers(6, 30))
        lines = np.arange(n) + rng.integers(0, 20)
        lab.append(np.full(n, c))
        t.append(1.0 + 2.0 * lines)
        x.append(50.0 + rng.uniform(-1, 1) * lines + rng.normal(0, 0.3, n))
        nb = int(rng.integers(0, min(8, n)))  # a side branch on the last lines
        if nb:
            main_x = x[-1]
            lab.append(np.full(nb, c))
            t.append(1.0 + 2.0 * lines[-nb:])
            x.append(main_x[-nb:] + 2.0 * np.arange(1, nb + 1))
    lab, t, x = np.concatenate(lab), np.concatenate(t), np.concatenate(x)
    o = ChainOptions(link_px=3)
    got = _main_branch(lab, t, x, n_chains + 1, o)
    assert np.array_equal(got, _reference_main_branch(lab, t, x, n_chains + 1, o))


def test_chains_of_several_kinds_at_once_equal_one_kind_at_a_time():
    cam = small_camera()
    R, p = approach_pose(150.0, lateral_m=3.0)
    img, _, _ = render_marker_image(cam, MARKER, R, p, pixel_noise=2.0)
    pts = detect_edges(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    kinds = list(EdgeKind)
    many = chain_segments_many([pts[k] for k in kinds])
    for k, seg in zip(kinds, many):
        one = chain_segments(pts[k])
        assert seg.kind is k and len(seg) == len(one) > 0
        assert np.array_equal(seg.p0_px, one.p0_px) and np.array_equal(seg.p1_px, one.p1_px)
        assert np.array_equal(seg.n_points, one.n_points)


# --- stages 1-3 in the detector: the clamp region -------------------------------------------------
@pytest.mark.parametrize("distance_m, lateral_m", [(120.0, 0.0), (300.0, 6.0), (450.0, -4.0)])
def test_clamp_region_keeps_the_bar_candidates(distance_m, lateral_m):
    cam = small_camera()
    R, p = approach_pose(distance_m, lateral_m=lateral_m)
    img, und, _ = render_marker_image(cam, MARKER, R, p, pixel_noise=2.0)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    pts = detect_edges(gray)
    segs = {k: chain_segments(v) for k, v in pts.items()}
    full = find_quads(segs[EdgeKind.LEFT], segs[EdgeKind.RIGHT], segs[EdgeKind.TOP],
                      segs[EdgeKind.BOTTOM])
    fast = MarkerDetector(cam, MARKER).candidates(gray)
    slow = MarkerDetector(cam, MARKER, DetectorOptions(clamp_region=False)).candidates(gray)
    assert len(full) == len(slow) and np.allclose(full.corners_px, slow.corners_px)
    # every bar candidate of the full scan is found in the region too (at 120 m the outer
    # bars' steep sides escape the row scan: docs/vision.md)
    assert len(full) >= (4 if distance_m < 150 else 6) and len(fast) >= len(full)
    for c in full.corners_px:
        assert np.min(np.abs(fast.corners_px - c).reshape(len(fast), -1).max(axis=1)) < 1e-6
    # and the region is a small part of the image
    left, right = segs[EdgeKind.LEFT], segs[EdgeKind.RIGHT]
    region = clamp_region(left, right, *side_pairs(left, right), gray.shape)
    assert region.blocks.mean() < 0.6


# --- stage 5 --------------------------------------------------------------------------------------
def _reference_fit_line(pts: np.ndarray):
    """TLS line by SVD, one 3-sigma rejection round (kept when >= 3 points remain)."""
    def fit(q):
        c = q.mean(axis=0)
        _, _, Vt = np.linalg.svd(q - c, full_matrices=False)
        res = (q - c) @ Vt[1]
        sigma = float(np.sqrt(np.mean(res**2))) if len(q) > 2 else 0.0
        return c, Vt[0], Vt[1], sigma, res
    c, d, n, sigma, res = fit(pts)
    keep = np.abs(res) <= max(3 * sigma, 0.3)
    if not keep.all() and keep.sum() >= 3:
        pts = pts[keep]
        c, d, n, sigma, res = fit(pts)
    s = (pts - c) @ d
    return c, d, n, sigma, len(pts), float(np.sum(s * s))


@given(seed=st.integers(0, 10_000), n_sides=st.integers(1, 8))
def test_all_side_lines_at_once_equal_one_svd_fit_per_side(seed, n_sides):
    rng = np.random.default_rng(seed)
    pts, side = [], []
    for i in range(n_sides):
        n = int(rng.integers(2, 40))
        ang = rng.uniform(0, np.pi)
        s = rng.uniform(-20, 20, n)
        q = rng.uniform(0, 500, 2) + s[:, None] * [np.cos(ang), np.sin(ang)]
        q += rng.normal(0, 0.2, (n, 1)) * [-np.sin(ang), np.cos(ang)]
        if n > 5 and rng.random() < 0.5:
            q[0] += 5.0 * np.array([-np.sin(ang), np.cos(ang)])  # an outlier
        pts.append(q)
        side.append(np.full(n, i))
    order = rng.permutation(sum(len(q) for q in pts))  # points of the sides interleaved
    P, S = np.concatenate(pts)[order], np.concatenate(side)[order]
    c, d, nrm, sigma, n, Ssum = _fit_lines(P, S, n_sides, 2)
    for i in range(n_sides):
        rc, rd, rn, rs, rk, rS = _reference_fit_line(np.concatenate(pts)[np.concatenate(side)
                                                                            == i])
        assert np.allclose(c[i], rc, atol=1e-9) and n[i] == rk
        assert abs(abs(d[i] @ rd) - 1) < 1e-9 and abs(abs(nrm[i] @ rn) - 1) < 1e-9
        assert sigma[i] == pytest.approx(rs, abs=1e-9) and Ssum[i] == pytest.approx(rS, rel=1e-9)


def test_corner_covariance_is_the_line_offset_variance_propagated():
    """Corner of two perpendicular lines (closed form): x solves N x = [n.c], and with N = I
    the covariance is diag(var_1, var_2) of the two lines' normal offsets at the corner."""
    c = np.array([[10.0, 0.0], [0.0, 10.0]])
    d = np.array([[0.0, 1.0], [1.0, 0.0]])
    nrm = np.array([[1.0, 0.0], [0.0, 1.0]])
    fits = (c, d, nrm, np.array([0.2, 0.1]), np.array([20.0, 30.0]), np.array([500.0, 800.0]))
    x, cov = _corners(fits, np.array([0]), np.array([1]), 0.0)
    assert np.allclose(x[0], [10.0, 10.0])
    # var of line i at the corner: sigma^2 k/(k-2) (1/k + t^2/S), t = 10 along each line
    v1 = 0.2**2 * 20 / 18 * (1 / 20 + 100 / 500)
    v2 = 0.1**2 * 30 / 28 * (1 / 30 + 100 / 800)
    assert np.allclose(cov[0], np.diag([v1, v2]))
    # parallel lines: no corner
    x, cov = _corners(fits, np.array([0]), np.array([0]), 0.0)
    assert np.all(np.isnan(x)) and np.all(np.isnan(cov))


def test_contrast_equals_the_rectangle_means():
    rng = np.random.default_rng(2)
    sx, sz = 8.0, 2.0
    x0, z0 = -15.0, -5.0
    nx, nz = int(30 * sx), int(26 * sz)
    img = rng.uniform(40, 60, (nz, nx)).astype(np.float32)
    valid = np.ones((nz, nx), bool)
    valid[:, :6] = False
    for b in MARKER.bars:  # bright bars
        j0, j1 = int(np.ceil((b.x_left_m - x0) * sx)), int(np.floor((b.x_right_m - x0) * sx))
        i0, i1 = int(np.ceil((b.z_near_m - z0) * sz)), int(np.floor((b.z_far_m - z0) * sz))
        img[i0:i1 + 1, j0:j1 + 1] += 100.0
    tv = _TopView(img, valid, x0, z0, sx, sz)
    got = _contrast(tv, MARKER)

    def mean(xa, xb, za, zb):
        j0, j1 = int(np.ceil((xa - x0) * sx)), int(np.floor((xb - x0) * sx))
        i0, i1 = int(np.ceil((za - z0) * sz)), int(np.floor((zb - z0) * sz))
        v = valid[max(i0, 0):i1 + 1, max(j0, 0):j1 + 1]
        return img[max(i0, 0):i1 + 1, max(j0, 0):j1 + 1][v].mean() if v.any() else None

    for k, b in enumerate(MARKER.bars):
        W, L = b.width_m, b.length_m
        xl, xr, zn, zf = b.x_left_m, b.x_right_m, b.z_near_m, b.z_far_m
        inside = mean(xl + .25 * W, xr - .25 * W, zn + .25 * L, zf - .25 * L)
        outs = [m for m in (mean(xl - .35 * W, xl - .1 * W, zn + .2 * L, zf - .2 * L),
                            mean(xr + .1 * W, xr + .35 * W, zn + .2 * L, zf - .2 * L),
                            mean(xl + .2 * W, xr - .2 * W, zn - .2 * L, zn - .05 * L),
                            mean(xl + .2 * W, xr - .2 * W, zf + .05 * L, zf + .2 * L))
                if m is not None]
        assert got[k] == pytest.approx(inside - max(outs), abs=1e-3)
        assert got[k] > 80.0
    # nothing of the bars in view: -inf
    far = _TopView(img, np.zeros_like(valid), x0, z0, sx, sz)
    assert np.all(_contrast(far, MARKER) == -np.inf)


@pytest.mark.parametrize("all_valid", [True, False])
def test_box_sums_equal_integral_image_differences(all_valid):
    """The bar contrasts' box sums and valid counts (``vision.kernels.box_sums``) are those of
    the ``cv2.integral`` images of the masked top view (the formulation they replace), for
    boxes inside, across the border of the valid part and empty ones."""
    rng = np.random.default_rng(5)
    img = rng.uniform(0.0, 255.0, (120, 200)).astype(np.float32)
    valid = np.ones(img.shape, bool) if all_valid else rng.random(img.shape) < 0.7
    if not all_valid:
        valid[:, :40] = False
    S_img = cv2.integral(np.where(valid, img, 0.0).astype(np.float64))
    S_n = cv2.integral(valid.astype(np.float64))
    i0 = rng.integers(0, 121, 300)
    j0 = rng.integers(0, 201, 300)
    i1 = np.minimum(i0 + rng.integers(-3, 60, 300), 119)
    j1 = np.minimum(j0 + rng.integers(-3, 90, 300), 199)
    i1, j1 = np.maximum(i1, i0 - 1), np.maximum(j1, j0 - 1)  # empty boxes: end = start - 1
    sums, counts = box_sums(img, valid, all_valid, i0, i1, j0, j1)

    def rect(S):
        return S[i1 + 1, j1 + 1] - S[i0, j1 + 1] - S[i1 + 1, j0] + S[i0, j0]

    np.testing.assert_allclose(sums, rect(S_img), rtol=1e-12, atol=1e-6)
    assert np.array_equal(counts, np.rint(rect(S_n)))
    assert np.any(counts == 0) and np.any(counts > 1000)


@given(seed=st.integers(0, 10_000))
def test_compiled_side_table_equals_the_numpy_reference(seed):
    """The stage-5 side table (``vision.kernels.side_table``) is ``_side_table_reference``'s
    for top views of random placement, scale and size, where sides are cut off or their
    windows do not fit (so some sides are dropped)."""
    rng = np.random.default_rng(seed)
    sx, sz = rng.uniform(0.5, 40.0), rng.uniform(0.2, 20.0)
    x0, z0 = rng.uniform(-25.0, 5.0), rng.uniform(-10.0, 10.0)
    img = np.zeros((int(rng.integers(2, 400)), int(rng.integers(2, 1200))), np.float32)
    tv = _TopView(img, np.ones(img.shape, bool), x0, z0, sx, sz)
    o = RefineOptions(corner_frac=rng.uniform(0.0, 0.4), search_frac=rng.uniform(0.05, 0.6))
    px_x, px_z = sx / rng.uniform(0.5, 3.0), sz / rng.uniform(0.5, 3.0)
    got = _side_table(MARKER, tv, px_x, px_z, o)
    ref = _side_table_reference(MARKER, tv, px_x, px_z, o)
    for g, r in zip(got, ref):
        assert g.dtype == r.dtype and np.array_equal(g, r)


@pytest.mark.parametrize("part_valid", [False, True])
def test_compiled_bar_contrasts_equal_the_integral_image_reference(part_valid):
    """The bar contrasts in one compiled call (``vision.kernels.bar_contrasts``) are those of
    the numpy formulation on integral images (``_rect_contrast_reference``), for the marker's
    bars and for readings shifted along ``x_R`` (an (S, B) grid), partly outside the top view
    and (``part_valid``) partly outside the image."""
    rng = np.random.default_rng(3)
    sx, sz = 6.0, 1.5
    x0, z0 = -16.0, -6.0
    img = rng.uniform(40, 70, (int(28 * sz), int(34 * sx))).astype(np.float32)
    valid = np.ones(img.shape, bool)
    if part_valid:
        valid[:, :30] = False
        valid[:5] = False
    for b in MARKER.bars:
        j0, j1 = int(np.ceil((b.x_left_m - x0) * sx)), int(np.floor((b.x_right_m - x0) * sx))
        i0, i1 = int(np.ceil((b.z_near_m - z0) * sz)), int(np.floor((b.z_far_m - z0) * sz))
        img[i0:i1 + 1, j0:j1 + 1] += 90.0
    tv = _TopView(img, valid, x0, z0, sx, sz)
    d = np.array([-30.0, -4.5, 0.0, 4.5, 15.0])[:, None]
    xl = np.array([b.x_left_m for b in MARKER.bars])[None, :] - d
    xr = np.array([b.x_right_m for b in MARKER.bars])[None, :] - d
    zn = np.broadcast_to(np.array([b.z_near_m for b in MARKER.bars]), xl.shape)
    zf = np.broadcast_to(np.array([b.z_far_m for b in MARKER.bars]), xl.shape)
    got = _rect_contrast(tv, xl, xr, zn, zf)
    ref = _rect_contrast_reference(tv, xl, xr, zn, zf)
    assert got.shape == ref.shape == xl.shape
    assert np.array_equal(np.isinf(got), np.isinf(ref)) and np.isinf(ref).any()
    fin = np.isfinite(ref)
    assert (ref[fin] > 50).any() and (ref[fin] < 10).any()
    np.testing.assert_allclose(got[fin], ref[fin], rtol=0, atol=1e-9)


def test_top_view_is_exact_bilinear_resampling():
    """Identity homography: the top view is the image; shifted by 0.3 px it is the bilinear
    mix 0.7 / 0.3 of neighbours, without OpenCV's 1/32 px table quantisation (float source)."""
    cam = small_camera()
    g = np.random.default_rng(0).integers(0, 256, (cam.intrinsics.height_px,
                                                    cam.intrinsics.width_px)).astype(np.uint8)
    H = np.eye(3)
    tv = top_view(g, cam, H, (10.0, 60.0), (20.0, 50.0), (1.0, 1.0))
    assert np.array_equal(tv.image, g[20:51, 10:61].astype(np.float32)) and tv.valid.all()
    tv = top_view(g, cam, H, (10.3, 60.3), (20.0, 50.0), (1.0, 1.0))
    ref = 0.7 * g[20:51, 10:61].astype(float) + 0.3 * g[20:51, 11:62]
    assert np.abs(tv.image - ref).max() < 1e-3


@pytest.mark.parametrize("distance_m, lateral_m, jitter_px, cy_px",
                         [(60.0, 0.0, 0.0, None), (150.0, 4.0, 0.8, None),
                          (400.0, -6.0, 0.3, None), (60.0, 1.0, 0.3, 461.5)])
def test_compiled_edge_search_equals_the_numpy_reference(distance_m, lateral_m, jitter_px, cy_px):
    """The compiled edge search of stage 5 (``vision.kernels.edge_points``, every side in one
    pass, smoothing the searched samples itself) gives the points of the numpy formulation
    (``_edge_points`` on the top view smoothed whole by ``cv2.sepFilter2D``, sides grouped by
    window size) on the top view of a rendered marker, with and without the weight floor and
    from a homography off by up to ``jitter_px`` (the first round's start); ``cy_px`` moves the
    principal point so that the near edge lies ~4 px above the bottom row (the near sides'
    windows cut by the image: searched on their valid samples around the middle)."""
    from datasets.camera import Camera, CameraIntrinsics

    cam = small_camera()
    if cy_px is not None:
        i = cam.intrinsics
        cam = Camera("cut", CameraIntrinsics(i.width_px, i.height_px, i.fx_px, i.fy_px, i.cx_px,
                                             cy_px))
    R, p = approach_pose(distance_m, lateral_m=lateral_m)
    img, corners, _ = render_marker_image(cam, MARKER, R, p, seed=3)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    uv = corners + np.random.default_rng(1).normal(0.0, jitter_px, corners.shape)
    H = homography_from_points(MARKER.corners_inR_m()[:, :, [0, 2]], uv)
    o = RefineOptions()
    tv, along_z, along_x, px_x, px_z = _round_top_view(gray, cam, MARKER, H, o)
    tab = _side_table(MARKER, tv, px_x, px_z, o)
    for got, ref in zip(tab, _side_table_reference(MARKER, tv, px_x, px_z, o)):
        assert got.dtype == ref.dtype and np.array_equal(got, ref)  # the compiled side table
    index, across, lo, hi, start, n_pos, moment, sign = tab
    assert len(index) == 4 * MARKER.n_bars
    for floor in (0.0, 0.15):
        got_uv, got_side = edge_points(
            tv.image, tv.valid, H, tv.x0_m, tv.z0_m, tv.sx, tv.sz, *tab,
            np.where(across, tv.sx / px_x, tv.sz / px_z), np.where(across, 0.0, floor),
            float(o.min_strength))
        sides = [_Side(int(index[i]), np.arange(lo[i], hi[i] + 1), int(start[i]), int(n_pos[i]),
                       int(moment[i]), bool(across[i]), float(sign[i]))
                 for i in range(len(index))]
        ref = [_edge_points(tv, along_z, H, [sd for sd in sides if sd.across_cols],
                            o.min_strength, tv.sx / px_x),
               _edge_points(tv, along_x, H, [sd for sd in sides if not sd.across_cols],
                            o.min_strength, tv.sz / px_z, floor)]
        ref_uv = np.concatenate([r[0] for r in ref])
        ref_side = np.concatenate([r[1] for r in ref])
        # the same points per side, in line order (the reference groups sides by window size)
        a, b = np.argsort(got_side, kind="stable"), np.argsort(ref_side, kind="stable")
        assert len(got_side) == len(ref_side) > 20 * MARKER.n_bars
        assert np.array_equal(got_side[a], ref_side[b])
        np.testing.assert_allclose(got_uv[a], ref_uv[b], rtol=0, atol=1e-9)


@pytest.mark.parametrize("distance_m, lateral_m, k1", [(60.0, 0.0, 0.0), (150.0, 4.0, 0.0),
                                                       (300.0, -3.0, 0.0), (120.0, 2.0, -0.3)])
def test_compiled_side_lines_equal_the_numpy_reference(distance_m, lateral_m, k1):
    """The side-line detector with its compiled sampling grid and fit (``sidelines._one_edge``)
    gives the numpy formulation's lines (``_one_edge_reference``) on rendered runways (darker
    than the grass), for every polarity: found lines to 1e-6 px and the same points, the
    same rejections otherwise."""
    from vision.sidelines import Polarity, SideLineOptions, _one_edge, _one_edge_reference

    cam = small_camera(k1=k1, k2=0.1 if k1 else 0.0)
    R, p = approach_pose(distance_m, lateral_m=lateral_m)
    img, _, _ = render_marker_image(cam, MARKER, R, p, seed=4)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    R_RtoC = R.T
    H = cam.intrinsics.K @ np.column_stack([R_RtoC[:, 0], R_RtoC[:, 2], -R_RtoC @ p])
    H = H / H[2, 2]
    half = 0.5 * MARKER.runway_width_m
    n_found = 0
    for pol in Polarity:
        o = SideLineOptions(polarity=pol)
        for x_m, sign in ((-half, 1.0), (half, -1.0)):
            got = _one_edge(gray, cam, H, x_m, sign, 0.0, MARKER.far_z_m + 45.0, o)
            ref = _one_edge_reference(gray, cam, H, x_m, sign, 0.0, MARKER.far_z_m + 45.0, o)
            assert got.found == ref.found and got.reason == ref.reason
            if ref.found:
                n_found += 1
                assert got.n_points == ref.n_points
                np.testing.assert_allclose(got.segment_px, ref.segment_px, rtol=0, atol=1e-6)
                assert got.rms_px == pytest.approx(ref.rms_px, rel=1e-6, abs=1e-9)
    assert n_found >= 4  # both edges, dark inside and any polarity


# --- stage 4 --------------------------------------------------------------------------------------
def _reference_dp(unary, base, later, delta, wm, u, ratios, penalty, w_ratio, max_missing, B):
    """The matching DP as whole-array numpy operations per (position, previous position)."""
    m = len(unary)
    K = B + 1
    C = np.full((B, m, K), np.inf)
    back = np.full((B, m, K, 2), -1, dtype=np.int64)
    for b in range(B):
        if b <= max_missing:
            C[b, :, 1] = unary + penalty * b
        for a in range(max(0, b - 1 - max_missing), b):
            D = ratios[a, b] * wm
            r = (np.sum((delta - D[:, :, None] * u[:, None, :]) ** 2, axis=2)
                 / np.maximum(D, 1e-9) ** 2)
            pair = np.where(later, base + w_ratio * r, np.inf)
            cand = C[a][:, None, :] + pair[:, :, None]
            best_i = np.argmin(cand, axis=0)
            best = np.take_along_axis(cand, best_i[None], axis=0)[0] + penalty * (b - a - 1) \
                + unary[:, None]
            new = np.full((m, K), np.inf)
            new[:, 1:] = best[:, :-1]
            ni = np.full((m, K), -1)
            ni[:, 1:] = best_i[:, :-1]
            better = new < C[b]
            C[b] = np.where(better, new, C[b])
            back[b, :, :, 0] = np.where(better, a, back[b, :, :, 0])
            back[b, :, :, 1] = np.where(better, ni, back[b, :, :, 1])
    return C, back


@given(seed=st.integers(0, 10_000), m=st.integers(1, 14), max_missing=st.integers(0, 3))
def test_compiled_matching_dp_equals_the_numpy_recursion(seed, m, max_missing):
    from vision.kernels import match_dp
    from vision.matching import pattern_ratios

    rng = np.random.default_rng(seed)
    B = MARKER.n_bars
    ratios = pattern_ratios([0.5 * (b.x_left_m + b.x_right_m) for b in MARKER.bars],
                            [b.width_m for b in MARKER.bars])
    near = np.sort(rng.uniform(0, 400, m))[:, None] * [1.0, 0.05] + rng.normal(0, 2, (m, 2))
    unary = rng.uniform(0, 0.5, m)
    base = rng.uniform(0, 0.3, (m, m))
    later = np.triu(np.ones((m, m), bool), k=1)
    delta = near[None, :, :] - near[:, None, :]
    w = rng.uniform(5, 30, m)
    wm = 0.5 * (w[:, None] + w[None, :])
    ang = rng.normal(0, 0.05, m)
    u = np.column_stack([np.cos(ang), np.sin(ang)])
    C = np.full((B, m, B + 1), np.inf)
    back = np.full((B, m, B + 1, 2), -1, dtype=np.int64)
    match_dp(C, back, unary, base, later, delta, wm, u, ratios, 0.6, 1.0, max_missing)
    C_ref, back_ref = _reference_dp(unary, base, later, delta, wm, u, ratios, 0.6, 1.0,
                                    max_missing, B)
    assert np.array_equal(np.isinf(C), np.isinf(C_ref))
    np.testing.assert_allclose(C[np.isfinite(C)], C_ref[np.isfinite(C_ref)], rtol=1e-13)
    assert np.array_equal(back, back_ref)


# --- stages 5 / 6: homography ---------------------------------------------------------------------
@given(seed=st.integers(0, 10_000), n_bars=st.integers(1, 6),
       noise=st.sampled_from([0.0, 0.05, 0.5]))
def test_compiled_homography_equals_cv2_find_homography(seed, n_bars, noise):
    """``homography_from_points`` (normalised DLT + least squares, compiled) reprojects the
    corners of whole bars (as the detector uses it) where ``cv2.findHomography(src, dst, 0)``
    does, to 1e-3 px."""
    from vision.pose import homography_from_points

    rng = np.random.default_rng(seed)
    bars = np.sort(rng.permutation(MARKER.n_bars)[:n_bars])
    src = MARKER.corners_inR_m()[bars][:, :, [0, 2]].reshape(-1, 2)
    n = len(src)
    H0 = np.array([[30.0, -5.0, 600.0], [0.5, -3.0, 700.0], [0.0, -0.004, 1.0]])
    H0 = H0 * (1 + rng.normal(0, 0.05, (3, 3)))
    q = np.column_stack([src, np.ones(n)]) @ H0.T
    dst = q[:, :2] / q[:, 2:] + rng.normal(0, noise, (n, 2))
    ref, _ = cv2.findHomography(src, dst, 0)
    got = homography_from_points(src, dst)
    assert got[2, 2] == 1.0
    p_ref = cv2.perspectiveTransform(src[None], ref)[0]
    p_got = cv2.perspectiveTransform(src[None], got)[0]
    assert np.abs(p_got - p_ref).max() < 1e-3


def test_homography_of_collinear_points_is_refused():
    from vision.pose import PoseError, homography_from_points

    src = np.column_stack([np.arange(6.0), np.zeros(6)])
    with pytest.raises(PoseError):
        homography_from_points(src, src * 3.0 + 1.0)
