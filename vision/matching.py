"""Detector stage 4: representation matching of the threshold marker (seed 000, section 3.2).

The ``M`` bar candidates, ordered by the x of their near-edge midpoint, are assigned to the ``B``
bars of the marker (left to right) by dynamic programming over the table of seed 000 figure 4:
a route visits candidates of increasing index at pattern positions of increasing index, and may
skip pattern positions (a missing bar costs ``missing_penalty``; at most half of the bars may be
missing). The cost of a route is the sum of

* per candidate (its *goodness*):
  ``w_beyond * beyond_px / perimeter_px`` (segment pixels beyond the corners) and
  ``w_unequal * ((dLR / LR)^2 + (dTB / TB)^2)`` (unequal opposite sides);
* per succession of candidates ``i -> j`` placed at pattern positions ``a < b``:
  ``w_size * ((dw / w)^2 + (dh / h)^2)`` (unequal widths and heights in the image),
  ``w_direction * (1 / cos^2(angle) - 1)``, the angle the smaller of the seed's (between the
  two bars' long axes) and the perspective one (between a bar's long axis and the direction
  from it to the other bar's vanishing point, the intersection of that bar's side lines: the
  bars are parallel on the ground, so their axes converge there; the larger of both ways,
  :func:`direction_cos`), and
  ``w_ratio * |c_j - c_i - D_ab u_i|^2 / D_ab^2`` with ``D_ab = R_WD(a, b) * (w_i + w_j) / 2``:
  the ``R_WD`` term of the seed (distance / width of the top-view pattern), written as the
  vector of figure 5 -- the next bar's near-edge midpoint ``c_j`` is expected ``R_WD`` widths
  along bar i's near edge ``u_i``, because the near edges of all bars lie on one line;

plus ``missing_penalty`` per missing bar. The minimum-cost route is the match. It is rejected
(the marker is taken as absent) when it has fewer than ``min_matched`` bars or when its
*noise-normalised* cost without the missing-bar penalties, per matched bar, exceeds
``max_cost_per_bar``: every term is a relative error ``e / L`` (or its square) of the
candidates' edges, and the row and column scans (every second line) quantise the segment ends
by 2 px, an error of fixed size in px, so the true marker's cost grows as its bars shrink (the
goodness of a bar 3-5 px on its smaller side is 0.32-0.34 on average, of one 14-50 px 0.03).
For the threshold each term is weighed by ``L^2 / (L^2 + noise_px^2)`` with its reference
length ``L`` (a candidate's smaller side for its goodness, the pair's mean width for the size
and ``R_WD`` terms, their mean height for the direction and height terms), which keeps the
true marker's cost per bar about the same at every size; the route itself is chosen by the
seed's terms, whose goodness keeps poorly outlined candidates out of the homography. The seed's
rule that at most half of the marker may be missing is applied to the bars the top-view refinement
confirms (``vision.detector``): at close range the steep side edges of the outer bars escape the
row scans, so a match of two inner bars is let through to be verified there.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vision.kernels import match_dp
from vision.quads import Quads

__all__ = ["MatchOptions", "Match", "match_marker", "pattern_ratios", "direction_cos"]


@dataclass(frozen=True)
class MatchOptions:
    """Stage 4 parameters (weights just normalise the terms; defaults documented here).

    Attributes:
        w_beyond: weight of the beyond-corners term (default 1).
        w_unequal: weight of the unequal-opposite-sides term (default 1).
        w_size: weight of the unequal-consecutive-sizes term (default 0.5).
        w_direction: weight of the direction-difference term (default 0.1). The term charges
            the smaller of the angle between the two bars' axes and the angle between each
            bar's axis and the other bar's side-line vanishing point, so the axes'
            convergence under perspective is not charged (it was, as the angle between the
            axes alone, until 2026-12-15: 74 deg between the middle bars of a close, shallow
            view cost 1.2 per succession, docs/vision.md).
        w_ratio: weight of the R_WD term (default 4).
        missing_penalty: cost of a missing bar (default 0.6).
        max_cost_per_bar: the match is rejected above this noise-normalised cost (without
            missing penalties) per matched bar (default 0.45; the top-view check behind it
            rejects what slips through).
        min_matched: fewest matched bars (default 2).
        max_candidates: the candidates with the best goodness are kept when there are more
            (default 300).
        noise_px: the reference length, px, below which the scan's quantisation dominates a
            term, for the threshold's noise normalisation (default 10: with it the mean
            goodness and ``R_WD`` cost of the true bars' candidates is flattest over their
            size, 2-100 px, on septfonds-wide and -narrow seeds 1-2, docs/vision.md; 0 gives
            the seed's terms). Until 2026-12-15 the threshold took the seed's terms, and
            the true bars of the wide camera at 400-600 m (6 x 5 px) cost 0.47 per bar.
    """

    w_beyond: float = 1.0
    w_unequal: float = 1.0
    w_size: float = 0.5
    w_direction: float = 0.1
    w_ratio: float = 4.0
    missing_penalty: float = 0.6
    max_cost_per_bar: float = 0.45
    min_matched: int = 2
    max_candidates: int = 300
    noise_px: float = 10.0

    def __post_init__(self) -> None:
        for name in ("w_beyond", "w_unequal", "w_size", "w_direction", "w_ratio",
                     "missing_penalty", "max_cost_per_bar", "noise_px"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"MatchOptions.{name} must be a finite number >= 0, got {v!r}")
        if int(self.min_matched) != self.min_matched or self.min_matched < 1:
            raise ValueError("MatchOptions.min_matched must be a positive integer")
        if int(self.max_candidates) != self.max_candidates or self.max_candidates < 1:
            raise ValueError("MatchOptions.max_candidates must be a positive integer")


@dataclass(frozen=True)
class Match:
    """Result of :func:`match_marker`.

    Attributes:
        accepted: whether the best route passed the cost threshold (and had enough bars).
        reason: why not, or ``""``.
        assignment: (B,) candidate index (into the Quads given) per marker bar, -1 if missing.
        cost: total route cost (``inf`` if no route).
        n_candidates: M.
        cost_per_bar: the noise-normalised cost per matched bar that the threshold tests
            (``inf`` if no route).
    """

    accepted: bool
    reason: str
    assignment: np.ndarray
    cost: float
    n_candidates: int
    cost_per_bar: float = float("inf")


def pattern_ratios(x_centre_m: np.ndarray, width_m: np.ndarray) -> np.ndarray:
    """(B, B) ``R_WD(a, b) = (x_b - x_a) / ((w_a + w_b) / 2)`` of the top-view pattern."""
    x = np.asarray(x_centre_m, float)
    w = np.asarray(width_m, float)
    return (x[None, :] - x[:, None]) / (0.5 * (w[:, None] + w[None, :]))


def direction_cos(corners_px: np.ndarray) -> np.ndarray:
    """(M, M) ``|cos|`` of the angle between bar ``j``'s long axis (near-edge midpoint to
    far-edge midpoint) and the line from its near-edge midpoint to the vanishing point of bar
    ``i``'s side lines (``NL FL`` and ``NR FR``), for corners (M, 4, 2) NL, NR, FR, FL.

    The vanishing point is homogeneous (in coordinates centred on bar ``i``'s near-edge
    midpoint, unit norm), so sides that are parallel in the image (a distant marker) give their
    common direction, and the term becomes the seed's angle between parallel axes; 1 where the
    direction is undefined (degenerate sides, or bar ``j`` at bar ``i``'s vanishing point).
    """
    c = np.asarray(corners_px, np.float64)
    near_mid = 0.5 * (c[:, 0] + c[:, 1])
    axis = 0.5 * (c[:, 2] + c[:, 3]) - near_mid
    # side lines through (NL, FL) and (NR, FR), centred on the near-edge midpoint:
    # l = p x q = (py - qy, qx - px, px qy - qx py) for homogeneous (x, y, 1)
    p = c[:, [0, 1]] - near_mid[:, None, :]  # (M, 2 sides, 2)
    q = c[:, [3, 2]] - near_mid[:, None, :]
    la, lb = p[..., 1] - q[..., 1], q[..., 0] - p[..., 0]
    lc = p[..., 0] * q[..., 1] - q[..., 0] * p[..., 1]
    # their intersection (the vanishing point), homogeneous, unit norm
    vx = lb[:, 0] * lc[:, 1] - lc[:, 0] * lb[:, 1]
    vy = lc[:, 0] * la[:, 1] - la[:, 0] * lc[:, 1]
    vw = la[:, 0] * lb[:, 1] - lb[:, 0] * la[:, 1]
    nv = np.maximum(np.sqrt(vx * vx + vy * vy + vw * vw), 1e-300)
    vx, vy, vw = vx / nv, vy / nv, vw / nv
    # from bar j's near-edge midpoint (in bar i's coordinates) towards bar i's vanishing point
    ox = near_mid[None, :, 0] - near_mid[:, None, 0]  # (i, j)
    oy = near_mid[None, :, 1] - near_mid[:, None, 1]
    dx = vx[:, None] - ox * vw[:, None]
    dy = vy[:, None] - oy * vw[:, None]
    dot = np.abs(dx * axis[None, :, 0] + dy * axis[None, :, 1])
    den = np.sqrt(dx * dx + dy * dy) * np.hypot(axis[:, 0], axis[:, 1])[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.where(den > 1e-12, dot / den, 1.0)
    return np.clip(np.nan_to_num(cos, nan=1.0), 0.0, 1.0)


def _damping(length_px, noise_px: float):
    """``L^2 / (L^2 + noise_px^2)``: the weight of a relative-error term of reference length
    ``L`` px in the noise-normalised cost (1 for ``L`` far above ``noise_px``, ``(L /
    noise_px)^2`` far below it)."""
    L2 = np.asarray(length_px, float) ** 2
    return L2 / np.maximum(L2 + float(noise_px) ** 2, 1e-18)


def _geometry(q: Quads):
    c = q.corners_px
    near_mid = 0.5 * (c[:, 0] + c[:, 1])
    far_mid = 0.5 * (c[:, 2] + c[:, 3])
    u = c[:, 1] - c[:, 0]
    w_img = 0.5 * (np.linalg.norm(u, axis=1) + np.linalg.norm(c[:, 2] - c[:, 3], axis=1))
    u = u / np.maximum(np.linalg.norm(u, axis=1), 1e-9)[:, None]
    axis = far_mid - near_mid
    h_img = np.linalg.norm(axis, axis=1)
    axis = axis / np.maximum(h_img, 1e-9)[:, None]
    perim = sum(np.linalg.norm(c[:, (i + 1) % 4] - c[:, i], axis=1) for i in range(4))
    return near_mid, u, w_img, h_img, axis, perim


def match_marker(quads: Quads, x_centre_m, width_m, options: MatchOptions = MatchOptions()
                 ) -> Match:
    """Stage 4: assign candidates to the marker's bars (given left to right by centre x, m)."""
    B = len(width_m)
    none = np.full(B, -1)
    M = len(quads)
    if M == 0:
        return Match(False, "no bar candidates", none, np.inf, 0)
    o = options
    near_mid, u, w_img, h_img, axis, perim = _geometry(quads)
    unary = (o.w_beyond * quads.beyond_px / np.maximum(perim, 1e-9)
             + o.w_unequal * quads.unequal_sides)
    idx = np.argsort(near_mid[:, 0], kind="stable")
    if M > o.max_candidates:
        best = np.sort(np.argsort(unary[idx], kind="stable")[: o.max_candidates])
        idx = idx[best]
    near_mid, u, w_img, h_img, axis = near_mid[idx], u[idx], w_img[idx], h_img[idx], axis[idx]
    unary = unary[idx]
    m = len(idx)
    ratios = pattern_ratios(x_centre_m, width_m)
    # successions i -> j independent of the pattern positions
    wm = 0.5 * (w_img[:, None] + w_img[None, :])
    hm = 0.5 * (h_img[:, None] + h_img[None, :])
    size = (((w_img[:, None] - w_img[None, :]) / wm) ** 2
            + ((h_img[:, None] - h_img[None, :]) / hm) ** 2)
    # the direction term: the smaller of the axes' angle (the seed's: parallel bars, what a
    # distant marker's bars a few px tall allow) and the angle to the other bar's vanishing
    # point (perspective: the axes of close bars converge there)
    cos_vp = direction_cos(quads.corners_px[idx])
    cosd = np.clip(np.maximum(np.abs(axis @ axis.T), np.minimum(cos_vp, cos_vp.T)), 1e-6, 1.0)
    base = o.w_size * size + o.w_direction * (1.0 / cosd**2 - 1.0)
    later = np.triu(np.ones((m, m), bool), k=1)  # j after i in the x order
    delta = near_mid[None, :, :] - near_mid[:, None, :]  # (i, j, 2)
    max_missing = max(0, B - int(o.min_matched))
    K = B + 1  # matched count 0..B
    C = np.full((B, m, K), np.inf)
    back = np.full((B, m, K, 2), -1, dtype=np.int64)  # (previous position, previous candidate)
    # the recursion over positions, previous positions, candidates and counts in one compiled
    # loop (vision.kernels.match_dp)
    match_dp(C, back, np.ascontiguousarray(unary, float), np.ascontiguousarray(base, float),
             later, np.ascontiguousarray(delta, float), np.ascontiguousarray(wm, float),
             np.ascontiguousarray(u, float), np.ascontiguousarray(ratios, float),
             float(o.missing_penalty), float(o.w_ratio), int(max_missing))
    # finish: bars after the last matched one are missing
    total = C + o.missing_penalty * (B - 1 - np.arange(B))[:, None, None]
    k_ok = (B - np.arange(K)) <= max_missing
    total[:, :, ~k_ok] = np.inf
    flat = int(np.argmin(total))
    cost = float(total.ravel()[flat])
    if not np.isfinite(cost):
        return Match(False, f"fewer than {B - max_missing} consistent bar candidates", none,
                     np.inf, M)
    b, j, k = np.unravel_index(flat, total.shape)
    assignment = none.copy()
    route: list[tuple[int, int]] = []  # (pattern position, candidate in the x order)
    while b >= 0 and j >= 0 and k >= 1:
        assignment[b] = idx[j]
        route.append((int(b), int(j)))
        a, i = back[b, j, k]
        b, j, k = a, i, k - 1
    route.reverse()
    n_matched = len(route)
    # the threshold's cost: the route's terms, each weighed by its quantisation damping
    nq = o.noise_px
    per_bar = sum(unary[j] * _damping(min(w_img[j], h_img[j]), nq) for _, j in route)
    for (a, i), (b, j) in zip(route[:-1], route[1:]):
        D = ratios[a, b] * wm[i, j]
        e = delta[i, j] - D * u[i]
        per_bar += (o.w_size * ((w_img[i] - w_img[j]) ** 2 / max(wm[i, j] ** 2 + nq**2, 1e-18)
                                + (h_img[i] - h_img[j]) ** 2 / max(hm[i, j] ** 2 + nq**2, 1e-18))
                    + o.w_direction * (1.0 / cosd[i, j] ** 2 - 1.0) * _damping(hm[i, j], nq)
                    + o.w_ratio * float(e @ e) / max(D, 1e-9) ** 2 * _damping(wm[i, j], nq))
    per_bar = float(per_bar) / n_matched
    if per_bar > o.max_cost_per_bar:
        return Match(False, f"marker match cost {per_bar:.3g} per matched bar above "
                            f"{o.max_cost_per_bar:.3g}", assignment, cost, M, per_bar)
    return Match(True, "", assignment, cost, M, per_bar)
