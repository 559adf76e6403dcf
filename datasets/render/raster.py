"""Anti-aliased coverage of convex ground polygons, and their clipping to the camera frustum.

Coverage is computed by supersampling: the polygons are filled (``cv2.fillPoly`` with 8
fractional bits) on a canvas ``S`` times finer than the image over their bounding box, then
area-averaged down (``cv2.INTER_AREA``), so a pixel's value is the fraction of its ``S x S``
sample centres inside the polygon: a bar 1.5 px wide gets 0.5 coverage on its edge pixels
instead of a jagged 0/1 pattern.

``cv2.fillPoly`` fills a pixel of the fine canvas when its centre lies within the polygon
*widened* by about half a fine pixel (its scan lines include both end pixels). Each polygon is
therefore eroded by that half pixel first (edges moved inwards by ``0.5 max(|n_x|, |n_y|)`` fine
pixels), which makes the coverage an unbiased estimate of the area fraction (tests check it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

_SHIFT = 8  # fractional bits of cv2.fillPoly coordinates
_ONE = 1 << _SHIFT


@dataclass(frozen=True)
class Coverage:
    """Coverage of some polygons over a region of interest of an image.

    Attributes:
        x0, y0: top-left pixel of the region in the image.
        values: (h, w) float32 coverage times the polygon's value, in [0, 1].
        supersampling: the factor used.
    """

    x0: int
    y0: int
    values: np.ndarray
    supersampling: int

    @property
    def slices(self) -> tuple[slice, slice]:
        h, w = self.values.shape
        return slice(self.y0, self.y0 + h), slice(self.x0, self.x0 + w)


def clip_polygon(points: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clipping of a convex polygon (K, 3) to ``n . p >= d`` for every
    plane row ``(n_x, n_y, n_z, d)``; returns (M, 3), M = 0 if nothing is left."""
    poly = np.asarray(points, dtype=np.float64)
    for plane in planes:
        if len(poly) == 0:
            break
        n, d = plane[:3], plane[3]
        s = poly @ n - d
        out = []
        k = len(poly)
        for i in range(k):
            a, b = poly[i], poly[(i + 1) % k]
            sa, sb = s[i], s[(i + 1) % k]
            if sa >= 0.0:
                out.append(a)
            if (sa >= 0.0) != (sb >= 0.0):
                t = sa / (sa - sb)
                out.append(a + t * (b - a))
        poly = np.array(out).reshape(-1, 3)
    return poly


def _erode_convex(poly: np.ndarray) -> np.ndarray | None:
    """Move every edge of a convex polygon (K, 2), either orientation, inwards by
    ``0.5 max(|n_x|, |n_y|)``; None if it vanishes."""
    out, ok = _erode_convex_batch(np.asarray(poly, dtype=np.float64)[None])
    return out[0] if ok[0] else None


def _erode_convex_batch(polys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_erode_convex` of n convex polygons with K vertices each, (n, K, 2): the eroded
    polygons and a mask (n,) of those that survive (non-degenerate, not vanished)."""
    n, k = polys.shape[:2]
    if k < 3:
        return polys, np.zeros(n, dtype=bool)
    e = np.roll(polys, -1, axis=1) - polys
    length = np.hypot(e[..., 0], e[..., 1])
    area2 = np.sum(e[..., 1] * polys[..., 0] - e[..., 0] * polys[..., 1], axis=1)  # shoelace
    ok = (np.abs(area2) > 1e-12) & np.all(length > 1e-9, axis=1)
    sign = np.where(area2 > 0, 1.0, -1.0)[:, None, None]
    safe_len = np.where(length > 1e-9, length, 1.0)[..., None]
    # inward normal: for a counter-clockwise polygon (positive area) it is (-e_y, e_x)
    nrm = sign * np.stack([-e[..., 1], e[..., 0]], axis=-1) / safe_len
    offset = 0.5 * np.maximum(np.abs(nrm[..., 0]), np.abs(nrm[..., 1]))
    c = np.einsum("nkj,nkj->nk", nrm, polys) + offset  # edge line i: n_i . q = c_i
    nj, cj = np.roll(nrm, 1, axis=1), np.roll(c, 1, axis=1)  # previous edge meets i at vertex i
    det = nj[..., 0] * nrm[..., 1] - nj[..., 1] * nrm[..., 0]
    parallel = np.abs(det) < 1e-12
    sdet = np.where(parallel, 1.0, det)
    out = np.stack([(cj * nrm[..., 1] - c * nj[..., 1]) / sdet,
                    (nj[..., 0] * c - nrm[..., 0] * cj) / sdet], axis=-1)
    shifted = polys + nrm * offset[..., None]
    out = np.where(parallel[..., None], shifted, out)
    e2 = np.roll(out, -1, axis=1) - out
    new_area2 = np.sum(e2[..., 1] * out[..., 0] - e2[..., 0] * out[..., 1], axis=1)
    ok &= (new_area2 * sign[:, 0, 0] > 0.0) & (np.abs(new_area2) <= np.abs(area2))
    return out, ok


def coverage(
    polygons: list[np.ndarray],
    values: list[float],
    shape_hw: tuple[int, int],
    max_supersampling: int = 8,
    budget_px: int = 6_000_000,
) -> Coverage | None:
    """Anti-aliased coverage of convex polygons in pixel coordinates.

    Args:
        polygons: convex polygons (K, 2), pixel coordinates of the image (centres at integers).
        values: per polygon, the value in [0, 1] its coverage is multiplied by (overlaps: the
            later polygon wins).
        shape_hw: image size (h, w).
        max_supersampling: largest factor ``S``; the factor is chosen so that the fine canvas
            holds at most ``budget_px`` pixels (and at least 2).
        budget_px: fine-canvas size budget.

    Returns:
        The coverage over the bounding box of the polygons inside the image, or None if
        nothing of them falls inside the image.
    """
    h_img, w_img = shape_hw
    polys = [np.asarray(p, dtype=np.float64) for p in polygons if p is not None and len(p) >= 3]
    vals = [v for p, v in zip(polygons, values) if p is not None and len(p) >= 3]
    if not polys:
        return None
    allp = np.concatenate(polys)
    x0 = max(int(math.floor(allp[:, 0].min() - 0.5)), 0)
    y0 = max(int(math.floor(allp[:, 1].min() - 0.5)), 0)
    x1 = min(int(math.ceil(allp[:, 0].max() + 0.5)) + 1, w_img)
    y1 = min(int(math.ceil(allp[:, 1].max() + 0.5)) + 1, h_img)
    if x1 <= x0 or y1 <= y0:
        return None
    w, h = x1 - x0, y1 - y0
    S = int(max(2, min(max_supersampling, math.floor(math.sqrt(budget_px / (w * h))))))
    canvas = np.zeros((h * S, w * S), dtype=np.uint8)
    origin = np.array([x0, y0], dtype=np.float64)
    limit = float(1 << 30) / _ONE  # fillPoly coordinates are int32 with _SHIFT fraction bits
    by_value: dict[int, list[np.ndarray]] = {}
    by_size: dict[int, list[int]] = {}
    for i, poly in enumerate(polys):
        by_size.setdefault(len(poly), []).append(i)
    for idx in by_size.values():  # erode polygons of the same vertex count together
        fine = (np.stack([polys[i] for i in idx]) - origin + 0.5) * S - 0.5
        eroded, ok = _erode_convex_batch(fine)
        fixed = np.round(np.clip(eroded, -limit, limit) * _ONE).astype(np.int32)
        for j, i in enumerate(idx):
            level = int(round(255.0 * min(max(float(vals[i]), 0.0), 1.0)))
            if ok[j] and level > 0:
                by_value.setdefault(level, []).append(fixed[j])
    if not by_value:
        return None
    for level in sorted(by_value):
        cv2.fillPoly(canvas, by_value[level], int(level), lineType=cv2.LINE_8, shift=_SHIFT)
    small = cv2.resize(canvas, (w, h), interpolation=cv2.INTER_AREA)
    return Coverage(x0, y0, small.astype(np.float32) * np.float32(1.0 / 255.0), S)


def _half_plane_coverage(s: np.ndarray, nx: np.ndarray, ny: np.ndarray) -> np.ndarray:
    """Exact area of the unit pixel square (centred at the pixel centre) on the inner side of a
    straight edge: ``s`` the signed distance of the centre (positive inside), ``(nx, ny)`` the
    edge's unit normal. The square's extent along the normal is the sum of two uniform
    variables of widths ``|nx|`` and ``|ny|``, so the coverage is their (trapezoidal) CDF."""
    A = np.maximum(np.abs(nx), np.abs(ny))
    B = np.minimum(np.abs(nx), np.abs(ny))
    t = s + 0.5 * (A + B)  # from the square's outermost corner, along the normal
    Bs = np.maximum(B, 1e-9)
    lo = t * t / (2.0 * A * Bs)
    mid = (t - 0.5 * B) / A
    r = A + B - t
    hi = 1.0 - r * r / (2.0 * A * Bs)
    out = np.where(t < B, lo, np.where(t <= A, mid, hi))
    return np.clip(np.where(t <= 0.0, 0.0, np.where(t >= A + B, 1.0, out)), 0.0, 1.0)


def polygon_coverage_at(poly: np.ndarray, x: np.ndarray, y: np.ndarray,
                        samples: int = 8) -> np.ndarray:
    """Area fraction of the unit pixels centred at ``(x, y)`` (pixel coordinates, centres at
    integers) inside the convex polygon ``poly`` (K, 2), either orientation.

    Exact (analytic) for a pixel crossed by one edge: the trapezoidal coverage of that edge's
    half plane; a pixel crossed by two or more edges (a corner, a sliver thinner than a pixel) is
    point-sampled on a ``samples x samples`` grid."""
    P = np.asarray(poly, dtype=np.float64)
    x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    e = np.roll(P, -1, axis=0) - P
    length = np.hypot(e[:, 0], e[:, 1])
    keep = length > 1e-9
    P, e, length = P[keep], e[keep], length[keep]
    area2 = float(np.sum(e[:, 1] * P[:, 0] - e[:, 0] * P[:, 1]))
    if len(P) < 3 or abs(area2) < 1e-12:
        return np.zeros(x.shape)
    sign = 1.0 if area2 > 0 else -1.0
    nx = sign * -e[:, 1] / length  # inward normals
    ny = sign * e[:, 0] / length
    c = nx * P[:, 0] + ny * P[:, 1]
    s = x[..., None] * nx + y[..., None] * ny - c  # (..., K) signed distance, + inside
    reach = 0.5 * (np.abs(nx) + np.abs(ny))  # the square's half extent along each normal
    inside = np.all(s >= reach, axis=-1)  # wholly inside every edge
    edge = ~inside & ~np.any(s <= -reach, axis=-1)  # crossed by an edge (the rest: outside)
    out = inside.astype(np.float64)
    if not np.any(edge):
        return out
    s = s[edge]  # (M, K)
    cov = (s >= reach).astype(np.float64)
    cut = (s > -reach) & (s < reach)  # the trapezoid only where an edge crosses the pixel
    cov[cut] = _half_plane_coverage(s[cut], np.broadcast_to(nx, s.shape)[cut],
                                    np.broadcast_to(ny, s.shape)[cut])
    val = np.prod(cov, axis=-1)
    multi = np.sum(cut, axis=-1) >= 2
    if np.any(multi):
        g = (np.arange(samples) + 0.5) / samples - 0.5
        gx, gy = np.meshgrid(g, g)
        qx = x[edge][multi][:, None] + gx.ravel()[None, :]
        qy = y[edge][multi][:, None] + gy.ravel()[None, :]
        hit = np.all(qx[..., None] * nx + qy[..., None] * ny - c >= 0.0, axis=-1)
        val[multi] = hit.mean(axis=-1)
    out[edge] = val
    return out


def analytic_coverage(
    polygons: list[np.ndarray],
    shape_hw: tuple[int, int],
    budget_px: int = 400_000,
) -> Coverage | None:
    """Coverage of convex polygons (no overlaps) like :func:`coverage`, but exact along the
    edges (:func:`polygon_coverage_at`; supersampled only in pixels that two edges cross), so
    an edge at any sub-pixel phase is placed right (the ``S x S`` sample grid of
    :func:`coverage` rounds a straight edge's coverage to ``1 / S`` along a whole row or column
    when the edge is level or upright). Evaluated over each polygon's bounding box; None when
    nothing falls inside the image or when the boxes hold more than ``budget_px`` pixels (use
    :func:`coverage` then)."""
    h_img, w_img = shape_hw
    boxes = []
    for poly in polygons:
        if poly is None or len(poly) < 3:
            continue
        P = np.asarray(poly, dtype=np.float64)
        x0 = max(int(math.floor(P[:, 0].min() - 0.5)), 0)
        y0 = max(int(math.floor(P[:, 1].min() - 0.5)), 0)
        x1 = min(int(math.ceil(P[:, 0].max() + 0.5)) + 1, w_img)
        y1 = min(int(math.ceil(P[:, 1].max() + 0.5)) + 1, h_img)
        if x1 > x0 and y1 > y0:
            boxes.append((P, x0, y0, x1, y1))
    if not boxes or sum((x1 - x0) * (y1 - y0) for _, x0, y0, x1, y1 in boxes) > budget_px:
        return None
    X0 = min(b[1] for b in boxes)
    Y0 = min(b[2] for b in boxes)
    X1 = max(b[3] for b in boxes)
    Y1 = max(b[4] for b in boxes)
    values = np.zeros((Y1 - Y0, X1 - X0), dtype=np.float32)
    for P, x0, y0, x1, y1 in boxes:
        xx = np.arange(x0, x1, dtype=np.float64)[None, :]
        yy = np.arange(y0, y1, dtype=np.float64)[:, None]
        cov = polygon_coverage_at(P, xx, yy).astype(np.float32)
        region = values[y0 - Y0:y1 - Y0, x0 - X0:x1 - X0]
        np.maximum(region, cov, out=region)
    return Coverage(X0, Y0, values, 0)
