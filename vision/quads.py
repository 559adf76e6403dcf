"""Detector stage 3: clamps and quadrangles (seed 000, section 3.1).

A *clamp* is a left segment and a right segment (to its right, overlapping it vertically, not
farther apart than ``max_width_px``) joined by horizontal segments: a TOP or BOTTOM segment
clamps the pair when its line meets both side lines within the side segments and within its own
extent (tolerance ``tol_px``). Of the horizontal segments of a clamp, the two extremal ones (the
highest TOP and the lowest BOTTOM) close the quadrangle: LRBT when both exist. LRT and LRB
clamps, where one side is missing, are closed by the line through the lower (upper) end points of
the side segments.

Each quadrangle has corners ``near-left, near-right, far-right, far-left`` (the near edge of a bar
is the lower one in the image) and the two *candidate goodness* costs of seed 000 section 3.2:

* ``beyond_px``: pixels of the four segments beyond the quadrangle's corners;
* ``unequal_sides``: ``(dLR / mean LR)^2 + (dTB / mean TB)^2`` for the lengths of opposite sides.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vision.chains import Segments
from vision.edges import ScanRegion
from vision.kernels import clamping, nearest_pairs

__all__ = ["QuadOptions", "Quads", "find_quads", "side_pairs", "clamp_region", "line_intersection",
           "longest"]


@dataclass(frozen=True)
class QuadOptions:
    """Stage 3 parameters.

    Attributes:
        min_width_px: smallest left-to-right distance of a clamp, px (default 2).
        max_width_px: largest left-to-right distance of a clamp, px (default 400).
        neighbours: each left segment is paired with at most this many nearest right segments
            (default 3).
        min_overlap: smallest vertical overlap of the two side segments, as a fraction of the
            shorter one (default 0.3).
        tol_px: tolerance of the "segment meets line" tests, px (default 3).
        max_overhang: a horizontal segment longer than the clamp's width at its height by more
            than this fraction of it (plus ``2 tol_px``) does not clamp the pair (default 0.5).
        max_segments: of each kind (left, right, top, bottom) only the this many longest
            segments take part (default 600). A rendered or real approach frame has tens
            (28 left / 21 right on the fuzz corpus' 150 m frame); the cap bounds the pairwise
            tests, which are quadratic, on texture: a frame of fine diagonal stripes had 9 453 x
            9 440 side segments and took 13.8 s CPU and 3.8 GB without it.
    """

    min_width_px: float = 2.0
    max_width_px: float = 400.0
    neighbours: int = 3
    min_overlap: float = 0.3
    tol_px: float = 3.0
    max_overhang: float = 0.5
    max_segments: int = 600

    def __post_init__(self) -> None:
        if not 0.0 < self.min_width_px < self.max_width_px:
            raise ValueError("QuadOptions needs 0 < min_width_px < max_width_px")
        if int(self.neighbours) != self.neighbours or self.neighbours < 1:
            raise ValueError("QuadOptions.neighbours must be a positive integer")
        if not 0.0 <= self.min_overlap <= 1.0:
            raise ValueError("QuadOptions.min_overlap must be within [0, 1]")
        if not self.tol_px >= 0.0:
            raise ValueError("QuadOptions.tol_px must be >= 0")
        if int(self.max_segments) != self.max_segments or self.max_segments < 1:
            raise ValueError("QuadOptions.max_segments must be a positive integer")


@dataclass(frozen=True)
class Quads:
    """Bar candidates.

    Attributes:
        corners_px: (M, 4, 2) near-left, near-right, far-right, far-left, distorted px.
        beyond_px: (M,) pixels of the defining segments beyond the corners.
        unequal_sides: (M,) opposite-side length cost.
        sides: (M,) which horizontal sides were found: "LRBT", "LRT" or "LRB".
    """

    corners_px: np.ndarray
    beyond_px: np.ndarray
    unequal_sides: np.ndarray
    sides: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.beyond_px.size)

    @staticmethod
    def empty() -> Quads:
        return Quads(np.zeros((0, 4, 2)), np.zeros(0), np.zeros(0), ())


def line_intersection(a0, a1, b0, b1) -> np.ndarray:
    """Intersection (..., 2) of the lines through ``a0 a1`` and ``b0 b1`` (NaN if parallel)."""
    a0, a1, b0, b1 = (np.asarray(v, dtype=np.float64) for v in (a0, a1, b0, b1))
    da, db = a1 - a0, b1 - b0
    den = da[..., 0] * db[..., 1] - da[..., 1] * db[..., 0]
    w = b0 - a0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (w[..., 0] * db[..., 1] - w[..., 1] * db[..., 0]) / den
        out = a0 + s[..., None] * da
    out[np.abs(den) < 1e-12] = np.nan
    return out


def _x_at(p0: np.ndarray, p1: np.ndarray, y: np.ndarray) -> np.ndarray:
    """x of the line p0 p1 (not horizontal) at height y."""
    d = p1 - p0
    return p0[..., 0] + (y - p0[..., 1]) * d[..., 0] / d[..., 1]


def _beyond(s0: np.ndarray, s1: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
    """Length of segment s0 s1 outside the interval c0 c1 (projected on c0 -> c1), px."""
    d = c1 - c0
    L = np.linalg.norm(d, axis=-1)
    u = d / np.maximum(L, 1e-9)[..., None]
    t0 = np.sum((s0 - c0) * u, axis=-1)
    t1 = np.sum((s1 - c0) * u, axis=-1)
    lo, hi = np.minimum(t0, t1), np.maximum(t0, t1)
    return np.maximum(0.0, -lo) + np.maximum(0.0, hi - L)


def _clamp_matrix(hor: Segments, l0, l1, r0, r1, tol: float, overhang: float) -> np.ndarray:
    """(P, H) whether horizontal segment h clamps the pair p: :func:`_clamping` in one
    compiled loop (``vision.kernels.clamping``; at close range ~400 pairs x 600 segments per
    kind, whose (P, H) numpy arrays cost ~2 ms a kind)."""
    f = [np.ascontiguousarray(a, np.float64).reshape(-1, 2)
         for a in (hor.p0_px, hor.p1_px, l0, l1, r0, r1)]
    return clamping(*f, float(tol), float(overhang))


def _clamping(hor: Segments, l0, l1, r0, r1, tol: float, overhang: float) -> np.ndarray:
    """(P, H) whether horizontal segment h clamps the pair p (meets both side segments): the
    numpy reference of :func:`_clamp_matrix`.

    A bounding-box test first selects the few (pair, segment) combinations that can clamp;
    the line intersections are computed for those only.
    """
    P, Hn = len(l0), len(hor)
    ok = np.zeros((P, Hn), bool)
    if Hn == 0 or P == 0:
        return ok
    h0, h1 = hor.p0_px, hor.p1_px
    hx_lo = np.minimum(h0[:, 0], h1[:, 0]) - tol
    hx_hi = np.maximum(h0[:, 0], h1[:, 0]) + tol
    hy_lo = np.minimum(h0[:, 1], h1[:, 1]) - tol
    hy_hi = np.maximum(h0[:, 1], h1[:, 1]) + tol
    px_lo = np.minimum(np.minimum(l0[:, 0], l1[:, 0]), np.minimum(r0[:, 0], r1[:, 0]))
    px_hi = np.maximum(np.maximum(l0[:, 0], l1[:, 0]), np.maximum(r0[:, 0], r1[:, 0]))
    py_lo = np.minimum(np.minimum(l0[:, 1], l1[:, 1]), np.minimum(r0[:, 1], r1[:, 1])) - tol
    py_hi = np.maximum(np.maximum(l0[:, 1], l1[:, 1]), np.maximum(r0[:, 1], r1[:, 1])) + tol
    cand = ((hx_lo[None] <= px_hi[:, None]) & (hx_hi[None] >= px_lo[:, None])
            & (hy_lo[None] <= py_hi[:, None]) & (hy_hi[None] >= py_lo[:, None]))
    pi, hi = np.nonzero(cand)
    if pi.size == 0:
        return ok
    g0, g1 = h0[hi], h1[hi]
    good = np.ones(pi.size, bool)
    xs = []
    for s0, s1 in ((l0[pi], l1[pi]), (r0[pi], r1[pi])):
        X = line_intersection(s0, s1, g0, g1)
        y, x = X[:, 1], X[:, 0]
        good &= (y >= np.minimum(s0[:, 1], s1[:, 1]) - tol)
        good &= (y <= np.maximum(s0[:, 1], s1[:, 1]) + tol)
        good &= (x >= hx_lo[hi]) & (x <= hx_hi[hi])
        xs.append(X)
    width = np.linalg.norm(xs[1] - xs[0], axis=-1)
    with np.errstate(invalid="ignore"):
        good &= np.linalg.norm(g1 - g0, axis=-1) <= (1.0 + overhang) * width + 2.0 * tol
    ok[pi[good], hi[good]] = True
    return ok


def longest(segments: Segments, n: int) -> np.ndarray:
    """Indices of the ``n`` longest segments, in their original order (all when fewer)."""
    if len(segments) <= n:
        return np.arange(len(segments))
    return np.sort(np.argpartition(-segments.length_px, n - 1)[:n])


def _subset(segments: Segments, idx: np.ndarray) -> Segments:
    return Segments(segments.kind, segments.p0_px[idx], segments.p1_px[idx],
                    segments.n_points[idx], segments.strength[idx], segments.rms_px[idx])


#: the pairwise tests run in blocks of at most this many (row, column) elements
_BLOCK = 1 << 18


def side_pairs(left: Segments, right: Segments, options: QuadOptions = QuadOptions()
               ) -> tuple[np.ndarray, np.ndarray]:
    """The left / right segment pairs that can form a clamp: ``(li, ri)`` indices (see
    :func:`_side_pairs_reference`, its numpy formulation), in one compiled loop
    (``vision.kernels.nearest_pairs``: at close range ~400 x 400 segments, whose pairwise
    numpy arrays cost 2-3 ms)."""
    e = np.zeros(0, np.intp)
    if len(left) == 0 or len(right) == 0:
        return e, e
    sel_l, sel_r = longest(left, options.max_segments), longest(right, options.max_segments)
    f = [np.ascontiguousarray(a, np.float64) for a in
         (left.p0_px[sel_l], left.p1_px[sel_l], right.p0_px[sel_r], right.p1_px[sel_r])]
    li, ri = nearest_pairs(*f, min(int(options.neighbours), len(sel_r)),
                           float(options.min_width_px), float(options.max_width_px),
                           float(options.min_overlap))
    return sel_l[li], sel_r[ri]


def _side_pairs_reference(left: Segments, right: Segments, options: QuadOptions = QuadOptions()
                          ) -> tuple[np.ndarray, np.ndarray]:
    """The left / right segment pairs that can form a clamp: ``(li, ri)`` indices.

    Each left segment is paired with its ``neighbours`` nearest right segments to its right
    (``min_width_px .. max_width_px`` away at its mid height) that overlap it vertically by at
    least ``min_overlap`` of the shorter one. Only the ``max_segments`` longest of each side
    take part; the indices are into ``left`` and ``right``.
    """
    e = np.zeros(0, np.intp)
    if len(left) == 0 or len(right) == 0:
        return e, e
    sel_l, sel_r = longest(left, options.max_segments), longest(right, options.max_segments)
    lp0, lp1 = left.p0_px[sel_l], left.p1_px[sel_l]
    rp0, rp1 = right.p0_px[sel_r], right.p1_px[sel_r]
    lm = 0.5 * (lp0 + lp1)
    lt, lb = lp0[:, 1], lp1[:, 1]
    rt, rb = rp0[:, 1], rp1[:, 1]
    k = min(int(options.neighbours), len(sel_r))
    rows = max(1, _BLOCK // len(sel_r))
    out_l, out_r = [], []
    for a in range(0, len(sel_l), rows):
        b = min(a + rows, len(sel_l))
        # x of each right segment's line at each left segment's mid height
        xr = _x_at(rp0[None], rp1[None], lm[a:b, None, 1])
        dx = xr - lm[a:b, None, 0]
        overlap = np.minimum(lb[a:b, None], rb[None]) - np.maximum(lt[a:b, None], rt[None])
        shorter = np.minimum((lb[a:b] - lt[a:b])[:, None], (rb - rt)[None])
        with np.errstate(invalid="ignore"):
            ok = (dx >= options.min_width_px) & (dx <= options.max_width_px)
        ok &= overlap >= options.min_overlap * shorter
        dx = np.where(ok, dx, np.inf)
        nearest = np.argsort(dx, axis=1)[:, :k]
        li = np.repeat(np.arange(a, b), k)
        ri = nearest.ravel()
        valid = np.isfinite(dx[li - a, ri])
        out_l.append(li[valid])
        out_r.append(ri[valid])
    return sel_l[np.concatenate(out_l)], sel_r[np.concatenate(out_r)]


def clamp_region(left: Segments, right: Segments, li: np.ndarray, ri: np.ndarray,
                 shape: tuple[int, int], options: QuadOptions = QuadOptions(),
                 block_px: int = 16) -> ScanRegion:
    """Where a horizontal segment clamping one of the pairs ``(li, ri)`` can lie: each pair's
    bounding box grown by ``max_overhang`` of its width plus ``3 tol_px`` on every side (a
    longer segment fails the overhang test of the clamp), rounded out to blocks of
    ``block_px`` pixels. The detector scans the transposed image only there.
    """
    h, w = shape
    nb_y, nb_x = -(-h // block_px), -(-w // block_px)
    grid = np.zeros((nb_y + 1, nb_x + 1), np.int32)
    if li.size:
        pts = np.stack([left.p0_px[li], left.p1_px[li], right.p0_px[ri], right.p1_px[ri]])
        lo, hi = pts.min(axis=0), pts.max(axis=0)  # (P, 2)
        grow = options.max_overhang * (hi[:, 0] - lo[:, 0]) + 3.0 * options.tol_px
        x0 = np.clip(np.floor((lo[:, 0] - grow) / block_px), 0, nb_x).astype(np.intp)
        x1 = np.clip(np.floor((hi[:, 0] + grow) / block_px) + 1, 0, nb_x).astype(np.intp)
        y0 = np.clip(np.floor((lo[:, 1] - grow) / block_px), 0, nb_y).astype(np.intp)
        y1 = np.clip(np.floor((hi[:, 1] + grow) / block_px) + 1, 0, nb_y).astype(np.intp)
        # 2-D difference array of the boxes, integrated
        np.add.at(grid, (y0, x0), 1)
        np.add.at(grid, (y0, x1), -1)
        np.add.at(grid, (y1, x0), -1)
        np.add.at(grid, (y1, x1), 1)
        grid = np.cumsum(np.cumsum(grid, axis=0), axis=1)
    return ScanRegion(int(block_px), grid[:nb_y, :nb_x] > 0)


def find_quads(left: Segments, right: Segments, top: Segments, bottom: Segments,
               options: QuadOptions = QuadOptions(),
               pairs: tuple[np.ndarray, np.ndarray] | None = None) -> Quads:
    """Stage 3: bar candidates from the segments of the four kinds (distorted px).

    ``pairs``: the :func:`side_pairs` of ``left`` and ``right``, if already computed.
    """
    if len(left) == 0 or len(right) == 0 or (len(top) == 0 and len(bottom) == 0):
        return Quads.empty()
    li, ri = side_pairs(left, right, options) if pairs is None else pairs
    if li.size == 0:
        return Quads.empty()
    top = _subset(top, longest(top, options.max_segments))
    bottom = _subset(bottom, longest(bottom, options.max_segments))
    l0, l1 = left.p0_px[li], left.p1_px[li]
    r0, r1 = right.p0_px[ri], right.p1_px[ri]
    tol = options.tol_px
    top_ok = _clamp_matrix(top, l0, l1, r0, r1, tol, options.max_overhang)
    bot_ok = _clamp_matrix(bottom, l0, l1, r0, r1, tol, options.max_overhang)
    # the extremal clamping segments: highest TOP, lowest BOTTOM (by mid height)
    big = 1e18
    t_y = 0.5 * (top.p0_px[:, 1] + top.p1_px[:, 1]) if len(top) else np.zeros(0)
    b_y = 0.5 * (bottom.p0_px[:, 1] + bottom.p1_px[:, 1]) if len(bottom) else np.zeros(0)
    has_t = top_ok.any(axis=1) if top_ok.size else np.zeros(len(li), bool)
    has_b = bot_ok.any(axis=1) if bot_ok.size else np.zeros(len(li), bool)
    keep = has_t | has_b
    if not keep.any():
        return Quads.empty()
    ti = np.argmin(np.where(top_ok, t_y[None], big), axis=1) if len(top) else None
    bi = np.argmax(np.where(bot_ok, b_y[None], -big), axis=1) if len(bottom) else None
    # top and bottom lines (end points): found segment, or the line through the side ends
    T0 = np.where(has_t[:, None], top.p0_px[ti] if ti is not None else l0, l0)
    T1 = np.where(has_t[:, None], top.p1_px[ti] if ti is not None else r0, r0)
    B0 = np.where(has_b[:, None], bottom.p0_px[bi] if bi is not None else l1, l1)
    B1 = np.where(has_b[:, None], bottom.p1_px[bi] if bi is not None else r1, r1)
    NL = line_intersection(l0, l1, B0, B1)
    NR = line_intersection(r0, r1, B0, B1)
    FR = line_intersection(r0, r1, T0, T1)
    FL = line_intersection(l0, l1, T0, T1)
    corners = np.stack([NL, NR, FR, FL], axis=1)
    beyond = _beyond(l0, l1, FL, NL) + _beyond(r0, r1, FR, NR)
    beyond = beyond + np.where(has_t, _beyond(T0, T1, FL, FR), 0.0)
    beyond = beyond + np.where(has_b, _beyond(B0, B1, NL, NR), 0.0)
    lenL = np.linalg.norm(FL - NL, axis=1)
    lenR = np.linalg.norm(FR - NR, axis=1)
    lenT = np.linalg.norm(FR - FL, axis=1)
    lenB = np.linalg.norm(NR - NL, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        unequal = ((lenL - lenR) / (0.5 * (lenL + lenR))) ** 2 + (
            (lenT - lenB) / (0.5 * (lenT + lenB))) ** 2
    good = keep & np.all(np.isfinite(corners.reshape(len(li), -1)), axis=1)
    good &= np.isfinite(unequal) & (lenB > 0) & (lenT > 0)
    # the near edge must be below the far edge (a bar is seen from above)
    good &= (NL[:, 1] + NR[:, 1]) > (FL[:, 1] + FR[:, 1])
    sides = np.where(has_t & has_b, "LRBT", np.where(has_t, "LRT", "LRB"))
    idx = np.nonzero(good)[0]
    return Quads(corners[idx], beyond[idx], unequal[idx], tuple(str(s) for s in sides[idx]))
