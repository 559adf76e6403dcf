"""Detector stage 2: edge chains and line segments (seed 000, section 3.1).

Edge points of one kind are linked into chains: two points on adjacent scan lines belong to the
same chain when they are at most ``link_px`` apart along the line (``link_px = 1`` is plain
8-connectivity). Chains are connected components of that relation, i.e. trees in general.
Components with fewer than ``min_points`` points (singletons, by default) are dropped. Each chain
is pruned to its main branch by iterated least squares: the line ``pos = a * t + b`` (``t`` the
scan-line coordinate) is fitted, points farther than ``prune_px`` from it (side branches, corner
blobs) are removed, and the fit repeated. A chain that branches (two or more points on one scan
line, e.g. an L of a bar's far edge and a steep side edge) is first reduced to its dominant
straight branch: the line through two of its points with the most points within ``prune_px``
(all pairs of up to ``branch_samples`` evenly spaced points are tried). The survivors give one
line segment per chain, from the first to the last scan line it covers.

A chain the pruning cannot reduce to one line without dropping a branch of its own (at least
``branch_min_points`` points) is a tree of several straight pieces: in the transposed scan of a
close bar whose sides slant, the near (far) edge continues into a side edge of the same polarity
with one point per scan line, an L or a V that never branches, and a chain can run on along the
runway's start line into the next bar's edges. Such a chain is split: its dominant straight
branch (the same line vote) becomes one chain per connected piece, and the points left over,
as chains of their own, are pruned and split the same way (up to ``split_rounds`` times), so
that every straight piece of ``branch_min_points`` or more points gives a segment. Chains
the pruning reduces to one line are not touched.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from vision.edges import EdgeKind, EdgePoints
from vision.kernels import branch_vote, sorted_components

__all__ = ["ChainOptions", "Segments", "chain_segments", "chain_segments_many"]


@dataclass(frozen=True)
class ChainOptions:
    """Stage 2 parameters.

    Attributes:
        link_px: largest step along the scan line between linked points of adjacent scan lines,
            px (default 4: edges up to atan(4 / row_step) = 63 deg from the scan normal).
        min_points: smallest chain kept, points (default 2: singletons removed).
        prune_px: branch pruning distance from the fitted line, px (default 1.0).
        prune_iterations: number of prune-and-refit rounds (default 2).
        branch_samples: points tried as line ends in a branching chain (default 10).
        branch_min_points: only chains with at least this many points are searched for their
            main branch (default 12; shorter ones are pruned by the least-squares rounds alone).
        branch_max_per_line: ... and at most this many points per scan line on average
            (default 1.6: an edge with one side branch; denser blobs are texture).
        split_rounds: a chain whose pruning drops ``branch_min_points`` or more of its points is
            split into its straight pieces, the rest split again, up to this many times
            (default 6; 0 keeps one segment per chain: the transposed scan then loses the near
            and far edges of close bars with slanting sides, docs/vision.md).
    """

    link_px: int = 4
    min_points: int = 2
    prune_px: float = 1.0
    prune_iterations: int = 2
    branch_samples: int = 10
    branch_min_points: int = 12
    branch_max_per_line: float = 1.6
    split_rounds: int = 6

    def __post_init__(self) -> None:
        if int(self.link_px) != self.link_px or self.link_px < 1:
            raise ValueError(f"ChainOptions.link_px must be a positive integer, got {self.link_px}")
        if int(self.min_points) != self.min_points or self.min_points < 2:
            raise ValueError(f"ChainOptions.min_points must be an integer >= 2, "
                             f"got {self.min_points}")
        if not self.prune_px > 0.0:
            raise ValueError(f"ChainOptions.prune_px must be positive, got {self.prune_px}")
        if int(self.prune_iterations) != self.prune_iterations or self.prune_iterations < 0:
            raise ValueError("ChainOptions.prune_iterations must be a non-negative integer")
        if int(self.split_rounds) != self.split_rounds or self.split_rounds < 0:
            raise ValueError(f"ChainOptions.split_rounds must be a non-negative integer, "
                             f"got {self.split_rounds}")


@dataclass(frozen=True)
class Segments:
    """Line segments of one edge kind, in image coordinates (distorted px).

    Attributes:
        kind: :class:`~vision.edges.EdgeKind`.
        p0_px, p1_px: (n, 2) end points ``(x, y)``: for LEFT/RIGHT ``p0`` is the top end (smaller
            y), for TOP/BOTTOM the left end (smaller x).
        n_points: (n,) edge points supporting each segment.
        strength: (n,) mean |Sobel response| along each segment.
        rms_px: (n,) rms distance of the supporting points from the segment's line, px.
    """

    kind: EdgeKind
    p0_px: np.ndarray
    p1_px: np.ndarray
    n_points: np.ndarray
    strength: np.ndarray
    rms_px: np.ndarray

    def __len__(self) -> int:
        return int(self.n_points.size)

    @property
    def length_px(self) -> np.ndarray:
        return np.linalg.norm(self.p1_px - self.p0_px, axis=1)


def _fit(lab: np.ndarray, t: np.ndarray, x: np.ndarray, w: np.ndarray, n_lab: int
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-label weighted least squares ``x = a t + b``; returns (a, b, count)."""
    S = np.bincount(lab, w, n_lab)
    St = np.bincount(lab, w * t, n_lab)
    Sx = np.bincount(lab, w * x, n_lab)
    Stt = np.bincount(lab, w * t * t, n_lab)
    Stx = np.bincount(lab, w * t * x, n_lab)
    den = S * Stt - St * St
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(den > 1e-9, (S * Stx - St * Sx) / den, 0.0)
        b = np.where(S > 0, (Sx - a * St) / np.where(S > 0, S, 1.0), 0.0)
    return a, b, S


def _main_branch(lab: np.ndarray, t: np.ndarray, x: np.ndarray, n_lab: int,
                 options: ChainOptions, chains: np.ndarray | None = None) -> np.ndarray:
    """Weights (n,): 1 on the dominant straight branch of each branching chain, 0 off it.

    All branching chains at once: per chain the ``branch_samples`` evenly spaced points (in
    scan order), every pair of them as a line hypothesis, the points of the chain within
    ``prune_px`` of each line counted, the first hypothesis with the most inliers kept.
    ``chains``, if given, are the labels voted on instead of the branching ones (the same
    size and thinness conditions apply).
    """
    w = np.ones_like(t)
    # a chain branches when one of its scan lines holds two points
    key = lab.astype(np.int64) * 1_000_003 + np.rint(t).astype(np.int64)
    uniq, counts = np.unique(key, return_counts=True)
    if chains is None:
        branching = np.unique(uniq[counts > 1] // 1_000_003)
    else:
        branching = np.unique(np.asarray(chains, np.int64))
    size = np.bincount(lab, minlength=n_lab)
    n_lines = np.bincount(uniq // 1_000_003, minlength=n_lab)
    # an edge with a side branch has few points per scan line; texture blobs have many (they are
    # left to the least-squares pruning, and rarely survive it as segments)
    thin = size[branching] <= options.branch_max_per_line * n_lines[branching]
    branching = branching[(size[branching] >= options.branch_min_points) & thin]
    branching = branching[size[branching] >= 4]
    if branching.size == 0:
        return w
    # the points of each voted chain together, in scan order (a stable sort of those points
    # only: sorting all the points cost ~2.6 ms of ~13 on a 2048 x 1536 frame at 100 m)
    voted = np.zeros(n_lab, bool)
    voted[branching] = True
    order = np.nonzero(voted[lab])[0]
    order = order[np.argsort(lab[order], kind="stable")]
    starts = np.searchsorted(lab[order], branching)
    n_c = size[branching]
    # sample points: round(linspace(0, n - 1, k)); distinct when n >= k (else all points)
    k = int(options.branch_samples)
    ks = np.minimum(k, n_c)
    frac = np.arange(k) / np.maximum(ks - 1, 1)[:, None]  # (C, k)
    samp = np.rint(frac * (n_c - 1)[:, None]).astype(np.int64)
    samp[:, -1] = n_c - 1
    valid_s = np.arange(k)[None, :] < ks[:, None]
    samp = np.where(valid_s, np.minimum(samp, (n_c - 1)[:, None]), 0)
    # the votes (every point of a chain against every hypothesis of its chain) in one compiled
    # loop (vision.kernels.branch_vote; numpy reference _vote_reference: 5-6 ms of whole-array
    # gathers on a 2048 x 1536 frame at 100 m)
    branch_vote(np.ascontiguousarray(t, np.float64), np.ascontiguousarray(x, np.float64),
                np.ascontiguousarray(order, np.int64), np.ascontiguousarray(starts, np.int64),
                np.ascontiguousarray(n_c, np.int64), np.ascontiguousarray(samp, np.int64),
                np.ascontiguousarray(ks, np.int64), float(options.prune_px), w)
    return w


def _vote_reference(t: np.ndarray, x: np.ndarray, order: np.ndarray, starts: np.ndarray,
                    n_c: np.ndarray, samp: np.ndarray, ks: np.ndarray, prune_px: float,
                    w: np.ndarray) -> None:
    """The numpy formulation of ``vision.kernels.branch_vote`` (in place on ``w``): chain
    ``c`` is ``order[starts[c]:starts[c] + n_c[c]]``, its hypotheses the lines through the
    pairs of its first ``ks[c]`` samples ``samp[c]`` (positions in the chain, pairs in
    ``np.triu_indices`` order), the first with the most points within ``prune_px`` wins."""
    k = samp.shape[1]
    valid_s = np.arange(k)[None, :] < ks[:, None]
    ia, ib = np.triu_indices(k, 1)
    P0i = order[starts[:, None] + samp[:, ia]]  # (C, pairs) point indices
    P1i = order[starts[:, None] + samp[:, ib]]
    dt = t[P1i] - t[P0i]
    dx = x[P1i] - x[P0i]
    nrm = np.hypot(dt, dx)
    usable = (nrm > 0) & valid_s[:, ia] & valid_s[:, ib]
    with np.errstate(divide="ignore", invalid="ignore"):
        nt, nx = -dx / nrm, dt / nrm
    # every point of a branching chain against every hypothesis of its chain (grouped by chain)
    cm = np.repeat(np.arange(starts.size), n_c)
    group = np.concatenate([[0], np.cumsum(n_c)[:-1]])
    members = order[np.repeat(starts - group, n_c) + np.arange(cm.size)]
    dist = np.abs((t[members, None] - t[P0i[cm]]) * nt[cm]
                  + (x[members, None] - x[P0i[cm]]) * nx[cm])
    inl = (dist <= prune_px) & usable[cm]
    votes = np.add.reduceat(inl.astype(np.int64), group, axis=0)  # (C, pairs)
    votes = np.where(usable, votes, -1)
    best = np.argmax(votes, axis=1)
    sel = usable.any(axis=1)[cm]
    w[members[sel]] = inl[sel, best[cm[sel]]].astype(np.float64)


def _prune(lab: np.ndarray, t: np.ndarray, x: np.ndarray, w: np.ndarray, n_lab: int,
           options: ChainOptions) -> np.ndarray:
    """The iterated least-squares pruning: ``prune_iterations`` rounds of the weighted line
    fit per chain and the points within ``prune_px`` of it (of the whole chain) kept."""
    for _ in range(int(options.prune_iterations)):
        a, b, _n = _fit(lab, t, x, w, n_lab)
        w = (np.abs(x - (a[lab] * t + b[lab])) <= options.prune_px).astype(np.float64)
    return w


def _split_bent(line: np.ndarray, pos: np.ndarray, lab: np.ndarray, t: np.ndarray,
                x: np.ndarray, w: np.ndarray, n_lab: int, length: int, options: ChainOptions
                ) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """Split the chains whose pruning dropped ``branch_min_points`` or more points into their
    straight pieces (module docstring).

    Per round, all such chains at once (those thin enough for the vote of
    :func:`_main_branch`): the vote's line, pruned as usual, gives the dominant branch, whose
    connected pieces (of ``(line, pos)``, the chains' own linking) become new chains; the points
    left over are linked into chains of their own, those of ``branch_min_points`` or more
    pruned like any fresh chain (the vote if they branch, then least squares), the smaller
    dropped. A straight chain is left as it was.

    Returns:
        ``(lab, w, n_lab, parent)``: the labels and weights of the points, the new label count,
        and per label the input chain it came from (``parent[i] == i`` for the input labels).
    """
    parent = np.arange(n_lab)
    min_pts = max(int(options.branch_min_points), 4)
    # only the points of chains that dropped a branch are looked at again (a chain the pruning
    # reduced to one line keeps its points and weights); each round works on the rest chains of
    # the round before
    dropped = np.bincount(lab, 1.0 - w, n_lab)
    dropped[0] = 0.0
    work = np.nonzero(dropped[lab] >= options.branch_min_points)[0]
    if work.size == 0:
        return lab, w, n_lab, parent
    lab, w = lab.copy(), w.copy()
    for _ in range(int(options.split_rounds)):
        if work.size == 0:
            break
        ls = lab[work]
        key = ls * 1_000_003 + np.rint(t[work]).astype(np.int64)
        n_lines = np.bincount(np.unique(key) // 1_000_003, minlength=n_lab)
        size = np.bincount(ls, minlength=n_lab)
        drop = np.bincount(ls, 1.0 - w[work], n_lab)
        ok = ((drop >= options.branch_min_points) & (size >= min_pts)
              & (size <= options.branch_max_per_line * n_lines))
        bent = np.nonzero(ok)[0]
        if bent.size == 0:
            break
        sel = work[ok[ls]]
        ls, ts, xs = lab[sel], t[sel], x[sel]
        inl = _prune(ls, ts, xs, _main_branch(ls, ts, xs, n_lab, options, chains=bent),
                     n_lab, options) > 0
        new_lab = np.zeros(sel.size, np.int64)
        new_w = np.zeros(sel.size)
        n_new = n_lab
        work = np.zeros(0, np.int64)
        for branch in (True, False):
            idx = np.nonzero(inl == branch)[0]
            if idx.size == 0:
                continue
            n_c, lc = _components(line[sel[idx]], pos[sel[idx]], length, int(options.link_px))
            new_lab[idx] = n_new + lc - 1
            if branch:
                new_w[idx] = 1.0
            else:
                cnt = np.bincount(lc, minlength=n_c)
                big = cnt[lc] >= options.branch_min_points
                if big.any():
                    lb = lc[big]
                    wb = _main_branch(lb, ts[idx[big]], xs[idx[big]], n_c, options)
                    new_w[idx[big]] = _prune(lb, ts[idx[big]], xs[idx[big]], wb, n_c, options)
                    work = sel[idx[big]]
            n_new += n_c - 1
        par = np.zeros(n_new, np.int64)
        par[:n_lab] = parent
        par[new_lab] = parent[ls]
        lab[sel], w[sel] = new_lab, new_w
        parent, n_lab = par, n_new
    return lab, w, n_lab, parent


def _components(line: np.ndarray, pos: np.ndarray, length: int, link_px: int
                ) -> tuple[int, np.ndarray]:
    """Chain labels of points ``(line, pos)``: connected components of "on the same or an
    adjacent scan line and at most ``link_px`` apart along it" (labels 1..n in the order of each
    chain's first point in scan order; 0 is unused). Equal to ``cv2.connectedComponents``
    (8-connectivity) of the scan mask with every point widened to ``link_px`` pixels along its
    line, computed on the points instead of the full scan grid."""
    n = line.size
    stride = np.int64(length + 2 * link_px + 2)
    key = line.astype(np.int64) * stride + pos.astype(np.int64)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    # same line: the next point, if at most link_px further; next line: every point with pos
    # within +-link_px; the components by union-find in one compiled pass (vision.kernels),
    # numbered by their first point in scan order
    n_comp, lab_sorted = sorted_components(ks, int(stride), int(link_px))
    lab = np.empty(n, np.int64)
    lab[order] = lab_sorted + 1
    return n_comp + 1, lab


def chain_segments(points: EdgePoints, options: ChainOptions = ChainOptions()) -> Segments:
    """Stage 2: chains of ``points`` pruned to straight segments."""
    return chain_segments_many([points], options)[0]


def chain_segments_many(points: list[EdgePoints], options: ChainOptions = ChainOptions()
                        ) -> list[Segments]:
    """Stage 2 for several edge kinds in one vectorised pass (each kind's chains on their own:
    the kinds' scan lines are kept apart, so no chain mixes two kinds); the same result as
    :func:`chain_segments` on each."""
    empty = np.zeros((0, 2))
    out: list[Segments | None] = [None] * len(points)
    live = []
    for i, pt in enumerate(points):
        if len(pt) == 0:
            out[i] = Segments(pt.kind, empty, empty, np.zeros(0, int), np.zeros(0), np.zeros(0))
        else:
            live.append(i)
    if not live:
        return out
    length = max(points[i].scan_shape[1] for i in live)
    offs, o = [], 0
    for i in live:
        offs.append(o)
        o += points[i].scan_shape[0] + 2  # a gap line: no links across kinds
    line = np.concatenate([points[i].line.astype(np.int64) + off for i, off in zip(live, offs)])
    pos = np.concatenate([points[i].pos for i in live])
    t_all = np.concatenate([points[i].line_coord_px() for i in live])
    x_all = np.concatenate([points[i].pos_sub_px for i in live])
    s_all = np.concatenate([points[i].strength for i in live])
    which = np.concatenate([np.full(len(points[i]), j) for j, i in enumerate(live)])
    n_lab, lab = _components(line, pos, length, int(options.link_px))
    kind_of = np.zeros(n_lab, np.int64)
    kind_of[lab] = which
    counts = np.bincount(lab, minlength=n_lab)
    keep = counts[lab] >= options.min_points
    lab, t = lab[keep], t_all[keep]
    x, s = x_all[keep], s_all[keep]
    w = _prune(lab, t, x, _main_branch(lab, t, x, n_lab, options), n_lab, options)
    if options.split_rounds > 0:
        lab, w, n_lab, parent = _split_bent(line[keep], pos[keep], lab, t, x, w, n_lab, length,
                                            options)
        kind_of = kind_of[parent]
    a, b, cnt = _fit(lab, t, x, w, n_lab)
    good = w > 0
    lab, t, x, s = lab[good], t[good], x[good], s[good]
    res = x - (a[lab] * t + b[lab])
    cnt = np.bincount(lab, minlength=n_lab)
    ids = np.nonzero(cnt >= options.min_points)[0]
    ids = ids[ids > 0]
    t_lo = np.full(n_lab, np.inf)
    t_hi = np.full(n_lab, -np.inf)
    if lab.size:
        by = np.argsort(lab, kind="stable")
        ls = lab[by]
        heads = np.nonzero(np.concatenate([[True], ls[1:] != ls[:-1]]))[0]
        t_lo[ls[heads]] = np.minimum.reduceat(t[by], heads)
        t_hi[ls[heads]] = np.maximum.reduceat(t[by], heads)
    ids = ids[t_hi[ids] > t_lo[ids]]  # must span two scan lines at least
    c = cnt[ids].astype(np.float64)
    strength = np.bincount(lab, s, n_lab)[ids] / c
    rms = np.sqrt(np.bincount(lab, res * res, n_lab)[ids] / c)
    t0, t1 = t_lo[ids], t_hi[ids]
    x0, x1 = a[ids] * t0 + b[ids], a[ids] * t1 + b[ids]
    for j, i in enumerate(live):
        sel = kind_of[ids] == j
        kind = points[i].kind
        if kind.vertical:
            p0, p1 = np.column_stack([x0[sel], t0[sel]]), np.column_stack([x1[sel], t1[sel]])
        else:
            p0, p1 = np.column_stack([t0[sel], x0[sel]]), np.column_stack([t1[sel], x1[sel]])
        out[i] = Segments(kind, p0, p1, cnt[ids][sel], strength[sel], rms[sel])
    return out
