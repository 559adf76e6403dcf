"""Detector stage 5: fine tuning on the top view of the marker (seed 000, section 3.3).

From the homography ``H_RtoU`` of the matched bar corners (marker plane ``(x_R, z_R)`` to
undistorted pixels), the marker area is resampled into a *top view*: an axis-aligned grid in
``(x_R, z_R)``, each cell looked up through ``H_RtoU`` and the lens distortion in the original
image (``cv2.remap``, bilinear), i.e. undistortion happens in the same step. The grid is sampled
``oversample`` times finer than the image along each axis, so no image resolution is lost, but
holds at most ``max_footprint_ratio * oversample**2`` samples per image pixel of the marker
area's footprint in the image (more would only interpolate); a homography that puts a bar
behind the camera is refused before its top view.

In the top view every bar is an axis-aligned rectangle at a known place, so the bar detection is
repeated there at full resolution: for each of the four sides of every marker bar (also the bars
the match missed), each top-view line crossing the side (away from the corners) is searched for
the strongest intensity step of the side's polarity within ``search_frac`` of the bar size; the
edge is located to sub-pixel precision as the centroid of the steps around it (near and far
sides in the last round: above a floor of ``weight_floor_frac`` of the largest), computed in
undistorted image coordinates (see :func:`_edge_points`), and a line is fitted to each side's
points (total least squares, one 3-sigma rejection round). The refined
corners are the intersections of adjacent sides, and their 2 x 2 covariances follow from the
line fits: with the normal offset variance ``var_i(s) = sigma_i^2 (1/n_i + (s - s_i)^2 / S_i)``
of line i at the corner, ``Sigma = N^-1 diag(var_1, var_2) N^-T`` (``N`` the two unit normals).
The whole stage is repeated ``iterations`` times with the homography of the refined corners.

A bar is confirmed only when all four sides were found and the top view is brighter inside it
(the middle half of the bar) than in strips just outside its four sides by ``min_contrast`` grey
levels: this verifies a match of few bars against the whole marker.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from datasets.camera import Camera
from vision.kernels import bar_contrasts, edge_points, fit_lines, line_corners, side_table
from vision.pose import PoseError, homography_from_points

__all__ = ["RefineOptions", "Refined", "top_view", "refine_corners", "shifted_contrasts",
           "reading_order"]


@dataclass(frozen=True)
class RefineOptions:
    """Stage 5 parameters.

    Attributes:
        oversample: top-view samples per image pixel along each axis (default 2).
        min_px_per_m, max_px_per_m: limits of the top-view scale, px/m (defaults 2, 60).
        max_side_px: largest top-view side, px (default 2000).
        max_footprint_ratio: the top view holds at most this many times ``oversample**2``
            samples per image pixel of the marker area's footprint in the image (the part in
            front of the camera and inside the frame); a larger one is resampled coarser
            (default 2; correct matches use 2-4 samples per pixel, ``oversample**2`` where the
            scale is uniform; a wrong match's homography can put a top view of millions of
            samples over a sliver of the image, docs/vision.md).
        footprint_free_samples: top views of up to this many samples are not rescaled by
            ``max_footprint_ratio`` (default 250000, ~2 ms of resampling: the scale floor
            ``min_px_per_m`` deliberately oversamples the far marker, 10-30 samples per image
            pixel in top views of a few 10^4 samples).
        margin_frac: top-view margin around the marker, fraction of the bar width / length
            (default 1.0 laterally, 0.3 along the runway; see ``margin_frac_z``).
        margin_frac_z: margin along ``z_R``, fraction of the bar length (default 0.3).
        corner_frac: the ends of each side this fraction of its length are skipped (default 0.15).
        search_frac: half search window across a side, fraction of the bar width (sides along the
            runway) or length (near and far sides) (default 0.35 and 0.2, see ``search_frac_z``).
        search_frac_z: the same for the near and far sides (default 0.2).
        moment_px: half window of the edge centroid, image px (default 1.5; at most a third of
            the bar's smaller image size is used).
        min_points: fewest edge points per side (default 2: far bars of the wide camera are only
            ~2.5 px tall, so their sides give few lines); a bar with a weaker side is dropped.
        min_strength: smallest intensity derivative of an edge point, grey levels per image
            pixel (default 5).
        sigma_floor_px: lower bound of the per-point edge noise, px (default 0.05).
        corner_sigma_floor_px: model-error floor added (in quadrature, isotropic) to every corner
            covariance, px (default 0.04: the residual bias of the edge localisation measured on
            noise-free synthetic images, which averaging along the sides does not remove).
        iterations: refinement rounds (default 2).
        min_contrast: smallest inside-minus-outside mean grey level of a confirmed bar
            (default 20).
        weight_floor_frac: the near / far edge centroid weighs each intensity step by its excess
            over this fraction of the largest step on the line (default 0.15; 0 = all positive
            steps).
            Texture on the tarmac side of an edge otherwise adds small positive steps there
            and pulls the edge outwards: bars measured ~0.05 px too tall at 400-600 m
            (docs/vision.md); 0.15 halves that bias and lowers the spread. Applied to the
            near and far sides in the last round only, so the rounds that place the top view
            and confirm bars, and the side edges (yaw, lateral), are the plain centroid.
    """

    oversample: float = 2.0
    min_px_per_m: float = 2.0
    max_px_per_m: float = 60.0
    max_side_px: int = 2000
    max_footprint_ratio: float = 2.0
    footprint_free_samples: int = 250_000
    margin_frac: float = 1.0
    margin_frac_z: float = 0.3
    corner_frac: float = 0.15
    search_frac: float = 0.35
    search_frac_z: float = 0.2
    moment_px: float = 1.5
    min_points: int = 2
    min_strength: float = 5.0
    sigma_floor_px: float = 0.05
    corner_sigma_floor_px: float = 0.04
    iterations: int = 2
    min_contrast: float = 20.0
    weight_floor_frac: float = 0.15

    def __post_init__(self) -> None:
        if not (self.oversample > 0 and 0 < self.min_px_per_m <= self.max_px_per_m):
            raise ValueError("RefineOptions: need oversample > 0 and 0 < min <= max px_per_m")
        if not (0 <= self.corner_frac < 0.5 and 0 < self.search_frac and 0 < self.search_frac_z):
            raise ValueError("RefineOptions: corner_frac in [0, 0.5), search fractions > 0")
        if self.min_points < 2 or self.iterations < 1 or self.max_side_px < 16:
            raise ValueError("RefineOptions: min_points >= 2, iterations >= 1, max_side_px >= 16")
        if not (self.max_footprint_ratio > 0.0 and self.footprint_free_samples >= 0):
            raise ValueError("RefineOptions: max_footprint_ratio > 0, footprint_free_samples >= 0")
        if not 0.0 <= self.weight_floor_frac < 1.0:
            raise ValueError("RefineOptions: weight_floor_frac must be in [0, 1)")


@dataclass(frozen=True)
class Refined:
    """Result of :func:`refine_corners`.

    Attributes:
        corners_px: (B, 4, 2) refined undistorted corners per marker bar (NaN: bar not found).
        cov_px2: (B, 4, 2, 2) corner covariances, px^2 (NaN where not found).
        H_RtoU: homography of the refined corners.
        edge_sigma_px: (B, 4) rms residual of each side's line fit, px (NaN where not found).
    """

    corners_px: np.ndarray
    cov_px2: np.ndarray
    H_RtoU: np.ndarray
    edge_sigma_px: np.ndarray


@dataclass(frozen=True)
class _TopView:
    image: np.ndarray
    valid: np.ndarray
    x0_m: float
    z0_m: float
    sx: float  # px per m along x_R (columns)
    sz: float  # px per m along z_R (rows)


def top_view(gray: np.ndarray, camera: Camera, H_RtoU: np.ndarray, x_range_m, z_range_m,
             px_per_m: tuple[float, float]) -> _TopView:
    """Resample the marker area ``x_range_m x z_range_m`` at ``px_per_m = (sx, sz)``.

    Row i, column j of the result is the image at ``(x0 + j / sx, z0 + i / sz)`` in R, sampled
    bilinearly from a float copy of the covered image region (no rounding to whole grey levels).
    Without lens distortion the mapping is one homography and ``cv2.warpPerspective`` does it;
    with distortion the per-pixel map goes through ``Camera.distort_pixels`` and ``cv2.remap``.
    """
    sx, sz = px_per_m
    x0m, z0m = float(x_range_m[0]), float(z_range_m[0])
    nx = max(2, int(np.ceil((x_range_m[1] - x0m) * sx)) + 1)
    nz = max(2, int(np.ceil((z_range_m[1] - z0m) * sz)) + 1)
    # top-view pixel (j, i, 1) -> undistorted image pixel
    T = H_RtoU @ np.array([[1.0 / sx, 0.0, x0m], [0.0, 1.0 / sz, z0m], [0.0, 0.0, 1.0]])
    h, wd = gray.shape
    if not camera.intrinsics.has_distortion:
        jj = np.array([0, nx - 1, nx - 1, 0], float)
        ii = np.array([0, 0, nz - 1, nz - 1], float)
        q = np.stack([jj, ii, np.ones(4)], axis=1) @ T.T
        if np.any(q[:, 2] <= 0):
            return _top_view_remap(gray, camera, T, nx, nz, x0m, z0m, sx, sz)
        uv = q[:, :2] / q[:, 2:3]
        x0 = int(max(0, np.floor(uv[:, 0].min())))
        y0 = int(max(0, np.floor(uv[:, 1].min())))
        x1 = int(min(wd - 1, np.ceil(uv[:, 0].max())))
        y1 = int(min(h - 1, np.ceil(uv[:, 1].max())))
        if x1 <= x0 or y1 <= y0:
            return _TopView(np.zeros((nz, nx), np.float32), np.zeros((nz, nx), bool), x0m, z0m,
                            float(sx), float(sz))
        roi = gray[y0:y1 + 1, x0:x1 + 1].astype(np.float32)
        M = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ T
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        img = cv2.warpPerspective(roi, M, (nx, nz), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        if np.all((uv >= 0) & (uv <= np.array([wd - 1, h - 1]))):
            # the four corners inside the image: so is the whole (convex) top view
            return _TopView(img, np.ones((nz, nx), bool), x0m, z0m, float(sx), float(sz))
        # valid: top-view pixels whose source lies inside the image (the ROI is clipped to it)
        ones = np.ones(roi.shape, np.uint8)
        valid = cv2.warpPerspective(ones, M, (nx, nz),
                                    flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
        return _TopView(img, valid, x0m, z0m, float(sx), float(sz))
    return _top_view_remap(gray, camera, T, nx, nz, x0m, z0m, sx, sz)


def _top_view_remap(gray, camera, T, nx, nz, x0m, z0m, sx, sz) -> _TopView:
    jj, ii = np.meshgrid(np.arange(nx, dtype=np.float64), np.arange(nz, dtype=np.float64))
    w = T[2, 0] * jj + T[2, 1] * ii + T[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (T[0, 0] * jj + T[0, 1] * ii + T[0, 2]) / w
        v = (T[1, 0] * jj + T[1, 1] * ii + T[1, 2]) / w
    uv = np.stack([u, v], axis=-1)
    if camera.intrinsics.has_distortion:
        uv = camera.intrinsics.distort_pixels(uv)
    mapx = uv[..., 0].astype(np.float32)
    mapy = uv[..., 1].astype(np.float32)
    h, wd = gray.shape
    with np.errstate(invalid="ignore"):
        valid = (w > 0) & (mapx >= 0) & (mapx <= wd - 1) & (mapy >= 0) & (mapy <= h - 1)
    if not valid.any():
        return _TopView(np.zeros(mapx.shape, np.float32), valid, x0m, z0m, float(sx), float(sz))
    x0 = int(np.floor(mapx[valid].min()))
    y0 = int(np.floor(mapy[valid].min()))
    x1 = int(np.ceil(mapx[valid].max()))
    y1 = int(np.ceil(mapy[valid].max()))
    roi = gray[y0:y1 + 1, x0:x1 + 1].astype(np.float32)
    mx = np.where(valid, mapx - x0, -10.0).astype(np.float32)
    my = np.where(valid, mapy - y0, -10.0).astype(np.float32)
    img = cv2.remap(roi, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return _TopView(img, valid, x0m, z0m, float(sx), float(sz))


def _visible_polygon(q: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """The part of the convex polygon with homogeneous undistorted-pixel vertices ``q`` (n, 3)
    that lies in front of the camera (``w > 0``) and inside the image rectangle
    ``[0, width_px - 1] x [0, height_px - 1]``, as (k, 2) pixels (k = 0: none of it).

    Sutherland-Hodgman clipping against the five half-spaces in homogeneous coordinates, so a
    vertex behind the camera or near ``w = 0`` is never divided by its ``w``. With lens
    distortion the rectangle stands for the image's border in undistorted pixels (an
    approximation: the border is curved there)."""
    q = np.asarray(q, np.float64)
    eps = 1e-12 * float(np.max(np.abs(q))) if q.size else 0.0
    planes = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [-1.0, 0.0, width_px - 1.0],
                       [0.0, 1.0, 0.0], [0.0, -1.0, height_px - 1.0]])
    offset = np.array([eps, 0.0, 0.0, 0.0, 0.0])
    poly = [v for v in q]
    for n, e in zip(planes, offset):
        out = []
        for a, b in zip(poly, poly[1:] + poly[:1]):
            da, db = float(n @ a) - e, float(n @ b) - e
            if da >= 0.0:
                out.append(a)
            if (da >= 0.0) != (db >= 0.0):
                out.append(a + (da / (da - db)) * (b - a))
        poly = out
        if len(poly) < 3:
            return np.zeros((0, 2))
    p = np.array(poly)
    return p[:, :2] / p[:, 2:3]


def _polygon_area(poly: np.ndarray) -> float:
    """Area of a simple polygon (k, 2) (shoelace), 0 for fewer than three vertices."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(x[:-1] @ y[1:] - y[:-1] @ x[1:] + x[-1] * y[0] - y[-1] * x[0]))


def _footprint_px2(H: np.ndarray, x_range_m, z_range_m, shape: tuple[int, int]) -> float:
    """Area, undistorted px^2, of the image (through ``H``) of the rectangle ``x_range_m x
    z_range_m`` in R, as far as it lies in front of the camera and inside the image of
    ``shape`` (rows, columns)."""
    x0, x1 = float(x_range_m[0]), float(x_range_m[1])
    z0, z1 = float(z_range_m[0]), float(z_range_m[1])
    q = np.array([[x0, z0, 1.0], [x1, z0, 1.0], [x1, z1, 1.0], [x0, z1, 1.0]]) @ H.T
    if q[:, 2].min() > 0.0:
        uv = q[:, :2] / q[:, 2:3]
        if uv.min() >= 0.0 and uv[:, 0].max() <= shape[1] - 1 and uv[:, 1].max() <= shape[0] - 1:
            # all of it in the image: half the cross product of the diagonals
            (a, b), (c, d), (e, f), (g, k) = uv.tolist()
            return 0.5 * abs((e - a) * (k - d) - (f - b) * (g - c))
    return _polygon_area(_visible_polygon(q, shape[1], shape[0]))


def _to_image(H: np.ndarray, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    q = np.stack([x, z, np.ones_like(x)], axis=-1) @ H.T
    return q[..., :2] / q[..., 2:3]


@dataclass(frozen=True)
class _Side:
    """One side of one bar to search: its top-view lines and window (see :func:`_edge_points`)."""

    index: int          # bar * 4 + (0 left, 1 right, 2 near, 3 far)
    lines: np.ndarray   # top-view rows (left/right) or columns (near/far) crossing the side
    start: int          # first top-view position of the window along the lines
    n_pos: int          # window length, samples
    moment: int         # half window of the centroid, top-view px
    across_cols: bool   # the lines are rows (the side runs along z_R)
    sign: float         # +1 dark-to-bright along the position, -1 bright-to-dark


def _edge_points(tv: _TopView, img: np.ndarray, H: np.ndarray, sides: list[_Side],
                 min_strength: float, top_px_per_image_px: float, floor_frac: float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted image points (n, 2) of the edges of ``sides`` (all of one orientation), one
    per top-view line crossing a side, and the side index of each point.

    Along each line the forward differences of the top view (sign-flipped for a bright-to-dark
    side) are searched for their largest value in the window (away from its ends by the
    centroid half window); the edge is the centroid of the differences within ``moment`` of it
    (mean-shift centred), each weighed by its excess over ``floor_frac`` of the line's largest
    one, taken in *image* coordinates: the differences sit at
    the images (through ``H``) of the midpoints between samples, and ``sum(d_i u_i) / sum(d_i)``
    is the "area" edge position along the image line, exact for an area-sampled step and free
    of the top view's non-uniform scale (a centroid in top-view coordinates is biased where the
    perspective compresses one side). Sides with the same window length and centroid window
    are searched together in one vectorised pass. Where a window reaches past the image, the
    line is searched on the run of valid samples around the window's middle if it holds
    ``2 moment + 4`` samples and more than half the window (the near edge of a marker just
    above the image's bottom row: seed 3 of septfonds-narrow at 93.7 m, where a line with any
    sample outside the image was dropped and so every near side, docs/vision.md).
    """
    out_uv, out_side = [], []
    groups: dict[tuple[int, int], list[_Side]] = {}
    for sd in sides:
        groups.setdefault((sd.n_pos, sd.moment), []).append(sd)
    for (n_pos, m), group in groups.items():
        lines = np.concatenate([sd.lines for sd in group])
        if lines.size == 0:
            continue
        sizes = [sd.lines.size for sd in group]
        starts = np.repeat(np.array([sd.start for sd in group]), sizes)
        sign = np.repeat(np.array([sd.sign for sd in group], np.float32), sizes)
        index = np.repeat(np.array([sd.index for sd in group]), sizes)
        across = group[0].across_cols
        pos = starts[:, None] + np.arange(n_pos)[None, :]
        if across:
            V = img[lines[:, None], pos]
            valid = tv.valid[lines[:, None], pos]
        else:
            V = img[pos, lines[:, None]]
            valid = tv.valid[pos, lines[:, None]]
        # where the window reaches past the image: the run of valid samples a .. b - 1 around
        # its middle, if it still holds 2 m + 4 samples and more than half the window
        mid = n_pos // 2
        j = np.arange(n_pos)[None, :]
        bad = ~valid
        a = np.max(np.where(bad & (j < mid), j + 1, 0), axis=1)
        b = np.min(np.where(bad & (j > mid), j, n_pos), axis=1)
        ok = valid[:, mid] & (b - a >= max(2 * m + 4, n_pos // 2 + m + 2))
        lo_d, hi_d = a, b - 1  # the differences lo_d .. hi_d - 1 of the run
        d = sign[:, None] * (V[:, 1:] - V[:, :-1])  # at pos + 0.5, grey levels per top-view px
        D = d.shape[1]
        jd = np.arange(D)[None, :]
        inside = (jd >= lo_d[:, None] + m) & (jd < hi_d[:, None] - m)
        k = np.argmax(np.where(inside, d, -np.inf), axis=1)
        r = np.arange(len(lines))
        peak = d[r, k] * top_px_per_image_px  # grey levels per image px
        keep = ok & (peak >= min_strength) & (k > lo_d + m) & (k < hi_d - m - 1)
        if not keep.any():
            continue
        lines, k, starts, index = lines[keep], k[keep], starts[keep], index[keep]
        lo, hi = lo_d[keep][:, None], hi_d[keep][:, None]
        dk = d[keep]
        rows = np.arange(len(k))[:, None]
        offs = np.arange(-m, m + 1)[None, :]
        for _ in range(2):  # mean shift: centre the window on the centroid, not the first max
            win = np.clip(k[:, None] + offs, lo, hi - 1)
            w = np.maximum(dk[rows, win], 0.0)
            sw = w.sum(axis=1, dtype=np.float64)  # float64 sums: independent of the order
            with np.errstate(invalid="ignore", divide="ignore"):
                c = (w * win).sum(axis=1) / sw
            k = np.where(sw > 0, np.clip(np.rint(c), lo[:, 0] + m, hi[:, 0] - 1 - m),
                         k).astype(int)
        win = k[:, None] + offs
        # weights: the steps above floor_frac of the line's largest one (low-level texture on
        # one side of the edge would pull the centroid towards that side)
        w = dk[rows, win]
        w = np.maximum(w - floor_frac * np.max(w, axis=1, keepdims=True), 0.0)
        t = (starts[:, None] + win) + 0.5  # top-view positions of the differences
        li = np.broadcast_to(lines[:, None].astype(np.float64), t.shape)
        if across:
            xs, zs = tv.x0_m + t / tv.sx, tv.z0_m + li / tv.sz
        else:
            xs, zs = tv.x0_m + li / tv.sx, tv.z0_m + t / tv.sz
        uv = _to_image(H, xs, zs)
        sw = w.sum(axis=1, dtype=np.float64)
        good = sw > 0
        out_uv.append((w[good, :, None] * uv[good]).sum(axis=1) / sw[good, None])
        out_side.append(index[good])
    if not out_uv:
        return np.zeros((0, 2)), np.zeros(0, np.intp)
    return np.concatenate(out_uv), np.concatenate(out_side)


def _fit_lines(pts: np.ndarray, side: np.ndarray, n_sides: int, min_points: int):
    """TLS line per side through its points, with one 3-sigma rejection round, all sides at once.

    Returns ``(centroid (S, 2), direction (S, 2), normal (S, 2), sigma (S,), n (S,), S (S,))``:
    per side the centroid and unit direction / normal of the line, the rms normal residual
    (0 for two points), the points kept and the sum of their squared positions along the line
    from the centroid. Sides with fewer than ``min_points`` points (before the rejection) have
    ``n = 0``.
    """
    # the sums per side in one compiled pass (vision.kernels.fit_lines), in point order as
    # np.bincount would take them
    return fit_lines(np.ascontiguousarray(pts, np.float64), np.ascontiguousarray(side, np.int64),
                     int(n_sides), int(min_points))


def _corners(fits, la: np.ndarray, lb: np.ndarray, floor: float):
    """Intersections (..., 2) of lines ``la`` and ``lb`` and their covariances (..., 2, 2):
    with the normal offset variance ``var_i(s) = sigma_i^2 (1/n_i + s^2 / S_i)`` of line i at
    the corner (``s`` along the line from its centroid), ``Sigma = N^-1 diag(var_1, var_2)
    N^-T``; NaN where the lines are (nearly) parallel."""
    la, lb = np.asarray(la), np.asarray(lb)
    shape = np.broadcast_shapes(la.shape, lb.shape)
    c, d, nrm, sigma, n, S = (np.ascontiguousarray(v, np.float64) for v in fits)
    x, cov = line_corners(c, d, nrm, sigma, n, S,
                          np.broadcast_to(la, shape).astype(np.int64).ravel(),  # writable:
                          np.broadcast_to(lb, shape).astype(np.int64).ravel(),  # one signature
                          float(floor))
    return x.reshape(shape + (2,)), cov.reshape(shape + (2, 2))


def _contrast(tv: _TopView, marker) -> np.ndarray:
    """(B,) mean grey level inside the middle of each bar minus that of the brightest of the
    strips just outside its four sides (``-inf`` where the top view holds no part of them);
    rectangle means of the valid top view (:func:`vision.kernels.bar_contrasts`)."""
    bars = marker.bars
    return _rect_contrast(tv, np.array([b.x_left_m for b in bars]),
                          np.array([b.x_right_m for b in bars]),
                          np.array([b.z_near_m for b in bars]), np.array([b.z_far_m for b in bars]))


def _rect_contrast(tv: _TopView, xl: np.ndarray, xr: np.ndarray, zn: np.ndarray,
                   zf: np.ndarray) -> np.ndarray:
    """:func:`_contrast` of the rectangles ``[xl, xr] x [zn, zf]`` (m in R, any shape): the
    boxes, their sums over the boxes themselves and the means in one compiled call
    (:func:`vision.kernels.bar_contrasts`; at close range the top view has millions of pixels
    and the boxes a fraction of them, so the integral images of
    :func:`_rect_contrast_reference` -- two float64 passes over all of it, a masked copy when
    part of it is outside the image -- cost 10-20x more)."""
    shape = np.broadcast_shapes(np.shape(xl), np.shape(xr), np.shape(zn), np.shape(zf))
    flat = [np.ascontiguousarray(np.broadcast_to(v, shape), np.float64).ravel()
            for v in (xl, xr, zn, zf)]
    out = bar_contrasts(np.ascontiguousarray(tv.image, np.float32),
                        np.ascontiguousarray(tv.valid, np.bool_), bool(tv.valid.all()),
                        float(tv.x0_m), float(tv.z0_m), float(tv.sx), float(tv.sz), *flat)
    return out.reshape(shape)


def _rect_contrast_reference(tv: _TopView, xl: np.ndarray, xr: np.ndarray, zn: np.ndarray,
                             zf: np.ndarray) -> np.ndarray:
    """:func:`_rect_contrast` as numpy array operations on integral images (its test
    reference)."""
    hh, ww = tv.image.shape
    all_valid = bool(tv.valid.all())
    if all_valid:
        S_img = cv2.integral(tv.image, sdepth=cv2.CV_64F)
    else:
        S_img = cv2.integral(np.where(tv.valid, tv.image, 0.0).astype(np.float64))
        S_n = cv2.integral(tv.valid.astype(np.float64))
    W, L = xr - xl, zf - zn
    # inside, left, right, near and far strips: (5, B) rectangles in R
    x0 = np.stack([xl + 0.25 * W, xl - 0.35 * W, xr + 0.1 * W, xl + 0.2 * W, xl + 0.2 * W])
    x1 = np.stack([xr - 0.25 * W, xl - 0.1 * W, xr + 0.35 * W, xr - 0.2 * W, xr - 0.2 * W])
    z0 = np.stack([zn + 0.25 * L, zn + 0.2 * L, zn + 0.2 * L, zn - 0.2 * L, zf + 0.05 * L])
    z1 = np.stack([zf - 0.25 * L, zf - 0.2 * L, zf - 0.2 * L, zn - 0.05 * L, zf + 0.2 * L])
    j0 = np.clip(np.ceil((x0 - tv.x0_m) * tv.sx), 0, ww).astype(int)
    j1 = np.clip(np.floor((x1 - tv.x0_m) * tv.sx), -1, ww - 1).astype(int)
    i0 = np.clip(np.ceil((z0 - tv.z0_m) * tv.sz), 0, hh).astype(int)
    i1 = np.clip(np.floor((z1 - tv.z0_m) * tv.sz), -1, hh - 1).astype(int)
    empty = (j1 < j0) | (i1 < i0)
    j1, i1 = np.maximum(j1, j0 - 1), np.maximum(i1, i0 - 1)  # empty boxes sum to 0

    def rect(S: np.ndarray) -> np.ndarray:
        return S[i1 + 1, j1 + 1] - S[i0, j1 + 1] - S[i1 + 1, j0] + S[i0, j0]

    if all_valid:  # the pixel count of a box is its area
        cnt = np.where(empty, 0.0, (i1 - i0 + 1.0) * (j1 - j0 + 1.0))
    else:
        cnt = np.where(empty, 0.0, np.rint(rect(S_n)))
    mean = rect(S_img) / np.maximum(cnt, 1.0)
    outside = np.max(np.where(cnt[1:] > 0, mean[1:], -np.inf), axis=0)
    ok = (cnt[0] > 0) & np.isfinite(outside)
    return np.where(ok, mean[0] - np.where(ok, outside, 0.0), -np.inf)


def _round_top_view(gray: np.ndarray, camera: Camera, marker, H: np.ndarray, o: RefineOptions):
    """The top view of one refinement round under ``H`` and its two smoothed copies:
    ``(tv, along_z, along_x, px_x, px_z)``, ``along_z`` smoothed (1-2-1) along ``z_R`` for the
    sides along the runway, ``along_x`` along ``x_R`` for the near and far sides; ``px_x``,
    ``px_z`` image px per metre at the marker centre. The smoothed copies are the reference of
    the edge search (:func:`_edge_points`); :func:`refine_corners` uses
    :func:`_round_top_view_raw` and smooths only the searched samples
    (:func:`vision.kernels.edge_points`)."""
    tv, px_x, px_z = _round_top_view_raw(gray, camera, marker, H, o)
    k121 = np.array([0.25, 0.5, 0.25], np.float32)
    along_z = cv2.sepFilter2D(tv.image, -1, np.ones(1, np.float32), k121,
                              borderType=cv2.BORDER_REPLICATE)  # smoothed along the rows' z
    along_x = cv2.sepFilter2D(tv.image, -1, k121, np.ones(1, np.float32),
                              borderType=cv2.BORDER_REPLICATE)
    return tv, along_z, along_x, px_x, px_z


def _round_top_view_raw(gray: np.ndarray, camera: Camera, marker, H: np.ndarray,
                        o: RefineOptions) -> tuple[_TopView, float, float]:
    """The top view of one refinement round under ``H``: ``(tv, px_x, px_z)``, ``px_x``,
    ``px_z`` image px per metre at the marker centre."""
    bars = marker.bars
    wmin = min(b.width_m for b in bars)
    lmin = min(b.length_m for b in bars)
    x_lo = bars[0].x_left_m - o.margin_frac * wmin
    x_hi = bars[-1].x_right_m + o.margin_frac * wmin
    z_lo = -o.margin_frac_z * lmin
    z_hi = marker.far_z_m + o.margin_frac_z * lmin
    # image px per metre at the marker centre, along x_R and z_R
    xc, zc = 0.5 * (x_lo + x_hi), 0.5 * marker.far_z_m
    e = 0.5
    pts = _to_image(H, np.array([xc - e, xc + e, xc, xc]), np.array([zc, zc, zc - e, zc + e]))
    px_x = np.linalg.norm(pts[1] - pts[0]) / (2 * e)
    px_z = np.linalg.norm(pts[3] - pts[2]) / (2 * e)
    if not (np.isfinite(px_x) and np.isfinite(px_z) and px_x > 0.0 and px_z > 0.0):
        raise PoseError(f"degenerate homography: {px_x:.3g} x {px_z:.3g} px per m at the marker")
    sx = float(np.clip(o.oversample * px_x, o.min_px_per_m, o.max_px_per_m))
    sz = float(np.clip(o.oversample * px_z, o.min_px_per_m, o.max_px_per_m))
    sx = min(sx, o.max_side_px / (x_hi - x_lo))
    sz = min(sz, o.max_side_px / (z_hi - z_lo))
    for rescaled in (False, True):
        # the margins must hold the search and centroid windows of the outer sides; at most
        # half the marker each (a homography that shrinks the marker far below a pixel made
        # them, and so the top view, unbounded: 51 TiB asked for, the image fuzzer's finding),
        # so the top view has at most 2 max_side_px per side
        mx = min(o.search_frac * wmin + o.moment_px / px_x + 3.0 / sx, 0.5 * (x_hi - x_lo))
        mz = min(o.search_frac_z * lmin + o.moment_px / px_z + 3.0 / sz, 0.5 * (z_hi - z_lo))
        xr = (min(x_lo, bars[0].x_left_m - mx), max(x_hi, bars[-1].x_right_m + mx))
        zr = (min(z_lo, -mz), max(z_hi, marker.far_z_m + mz))
        if rescaled:
            break
        # at most max_footprint_ratio * oversample^2 samples per image pixel of the area's
        # visible footprint (above footprint_free_samples): the image holds no more detail
        # than that, and a wrong match's homography can spread a top view of millions of
        # samples over a sliver of the image
        n_samples = (xr[1] - xr[0]) * sx * (zr[1] - zr[0]) * sz
        if n_samples <= o.footprint_free_samples:
            break
        cap = max(o.max_footprint_ratio * o.oversample**2 * _footprint_px2(H, xr, zr, gray.shape),
                  float(o.footprint_free_samples))
        if n_samples <= cap:
            break
        f = np.sqrt(cap / n_samples)
        sx, sz = max(o.min_px_per_m, sx * f), max(o.min_px_per_m, sz * f)
    tv = top_view(gray, camera, H, xr, zr, (sx, sz))
    return tv, px_x, px_z


def _side_table(marker, tv: _TopView, px_x: float, px_z: float, o: RefineOptions):
    """:func:`_side_table_reference` in one compiled call (``vision.kernels.side_table``)."""
    bars = marker.bars
    n_rows, n_cols = tv.image.shape
    return side_table(np.array([b.x_left_m for b in bars]), np.array([b.x_right_m for b in bars]),
                      np.array([b.z_near_m for b in bars]), np.array([b.z_far_m for b in bars]),
                      float(tv.x0_m), float(tv.z0_m), float(tv.sx), float(tv.sz), int(n_rows),
                      int(n_cols), float(px_x), float(px_z), float(o.corner_frac),
                      float(o.search_frac), float(o.search_frac_z), float(o.moment_px))


def _side_table_reference(marker, tv: _TopView, px_x: float, px_z: float, o: RefineOptions):
    """The sides of every marker bar to search in the top view ``tv``, as the arrays of
    :func:`vision.kernels.edge_points`: ``(side_index, across, line_lo, line_hi, start, n_pos,
    moment, sign)``, one entry per side (bar * 4 + 0 left, 1 right, 2 near, 3 far) whose lines
    and window fit in the top view.

    The lines crossing a side are the top-view rows (left / right) or columns (near / far)
    within the side, away from the corners by ``corner_frac`` of its length; the window is
    ``+-search_frac`` of the bar width (``search_frac_z`` of its length) around the side plus
    the centroid half window ``moment_px`` (image px, at most a third of the bar's top-view
    size) and one sample; ``px_x``, ``px_z`` are image px per metre at the marker centre.
    """
    bars = marker.bars
    xl = np.array([b.x_left_m for b in bars])
    xr = np.array([b.x_right_m for b in bars])
    zn = np.array([b.z_near_m for b in bars])
    zf = np.array([b.z_far_m for b in bars])
    sx, sz = tv.sx, tv.sz
    n_rows, n_cols = tv.image.shape
    L, W = zf - zn, xr - xl
    r_lo = np.maximum(np.ceil((zn + o.corner_frac * L - tv.z0_m) * sz), 0)
    r_hi = np.minimum(np.floor((zf - o.corner_frac * L - tv.z0_m) * sz), n_rows - 1)
    c_lo = np.maximum(np.ceil((xl + o.corner_frac * W - tv.x0_m) * sx), 0)
    c_hi = np.minimum(np.floor((xr - o.corner_frac * W - tv.x0_m) * sx), n_cols - 1)
    hx = np.maximum(2, np.rint(o.search_frac * W * sx))
    hz = np.maximum(2, np.rint(o.search_frac_z * L * sz))
    mx = np.maximum(1, np.minimum(np.rint(o.moment_px * sx / px_x), np.floor(W * sx / 3)))
    mz = np.maximum(1, np.minimum(np.rint(o.moment_px * sz / px_z), np.floor(L * sz / 3)))
    # (B, 4): sides left, right, near, far
    pos = np.stack([xl, xr, zn, zf], axis=1)
    across = np.broadcast_to(np.array([True, True, False, False]), pos.shape)
    origin = np.where(across, tv.x0_m, tv.z0_m)
    scale = np.where(across, sx, sz)
    half = np.where(across, hx[:, None], hz[:, None])
    m = np.where(across, mx[:, None], mz[:, None])
    lo = np.where(across, r_lo[:, None], c_lo[:, None])
    hi = np.where(across, r_hi[:, None], c_hi[:, None])
    n_len = np.where(across, n_cols, n_rows)
    centre = np.rint((pos - origin) * scale)
    p0 = np.maximum(0, centre - half - m - 1)
    p1 = np.minimum(n_len, centre + half + m + 2)
    use = (hi >= lo) & (p1 - p0 >= 2 * m + 4)
    index = 4 * np.arange(len(bars))[:, None] + np.arange(4)[None, :]
    sign = np.broadcast_to(np.array([1.0, -1.0, 1.0, -1.0]), pos.shape)
    i64 = np.int64
    return (index[use].astype(i64), np.ascontiguousarray(across[use]), lo[use].astype(i64),
            hi[use].astype(i64), p0[use].astype(i64), (p1 - p0)[use].astype(i64),
            m[use].astype(i64), np.ascontiguousarray(sign[use]))


def refine_corners(gray: np.ndarray, camera: Camera, marker, H_RtoU: np.ndarray,
                   options: RefineOptions = RefineOptions()) -> Refined:
    """Stage 5: refined undistorted corners of every marker bar visible in the top view.

    Raises:
        PoseError: if no bar could be refined (so no homography).
    """
    o = options
    B = len(marker.bars)
    H = H_RtoU
    corners = np.full((B, 4, 2), np.nan)
    cov = np.full((B, 4, 2, 2), np.nan)
    sig = np.full((B, 4), np.nan)
    # corner c of bar b is the intersection of sides (0 left, 1 right, 2 near, 3 far)
    pair_a = 4 * np.arange(B)[:, None] + np.array([0, 1, 1, 0])[None, :]
    pair_b = 4 * np.arange(B)[:, None] + np.array([2, 2, 3, 3])[None, :]
    corners_xz1 = np.concatenate([marker.corners_inR_m()[:, :, [0, 2]].reshape(-1, 2),
                                  np.ones((4 * B, 1))], axis=1)
    for it in range(int(o.iterations)):
        # the weight floor only on the near / far sides (the bar height) and in the last round:
        # the earlier rounds (which place the top view and decide which bars are confirmed)
        # keep the plain centroid
        floor = o.weight_floor_frac if it == int(o.iterations) - 1 else 0.0
        # a homography that puts a bar behind the camera (w <= 0 at a corner: no view of the
        # marker from an approach, where all of it lies ahead) is refused before its top view:
        # a wrong match's first round can confirm junk whose homography does (the close
        # benchmark's 20 m frame: a 1441 x 1711 top view through the per-pixel remap, 105 ms)
        w = corners_xz1 @ H[2]
        if not np.all(np.isfinite(w)):
            raise PoseError("degenerate homography: not finite at the bar corners")
        if not np.all(w > 0.0):
            raise PoseError("the homography puts a bar of the marker behind the camera")
        tv, px_x, px_z = _round_top_view_raw(gray, camera, marker, H, o)
        # every side of every bar in one compiled pass, the 1-2-1 smoothing of the searched
        # samples included (vision.kernels; _edge_points on the smoothed copies of
        # _round_top_view is the numpy reference of the same search)
        tab = _side_table(marker, tv, px_x, px_z, o)
        uv, side = edge_points(
            tv.image, tv.valid, np.ascontiguousarray(H, np.float64), tv.x0_m, tv.z0_m,
            tv.sx, tv.sz, *tab, np.where(tab[1], tv.sx / px_x, tv.sz / px_z),
            np.where(tab[1], 0.0, floor), float(o.min_strength))
        fits = _fit_lines(uv, side, 4 * B, int(o.min_points))
        bar_ok = np.all(fits[4].reshape(B, 4) > 0, axis=1)
        bar_ok &= _contrast(tv, marker) >= o.min_contrast
        if not bar_ok.any():
            raise PoseError("no bar found in the top view")
        new_c, new_cov = _corners(fits, pair_a, pair_b, o.sigma_floor_px)
        new_cov = new_cov + o.corner_sigma_floor_px**2 * np.eye(2)
        new_c[~bar_ok] = np.nan
        new_cov[~bar_ok] = np.nan
        new_sig = np.where(bar_ok[:, None], fits[3].reshape(B, 4), np.nan)
        found = np.all(np.isfinite(new_c.reshape(B, -1)), axis=1)
        if not found.any():
            raise PoseError("no bar found in the top view")
        corners, cov, sig = new_c, new_cov, new_sig
        H = homography_from_points(marker.corners_inR_m()[found][:, :, [0, 2]],
                                   corners[found])
    return Refined(corners, cov, H, sig)


def shifted_contrasts(gray: np.ndarray, camera: Camera, marker, H_RtoU: np.ndarray,
                      shifts_m: np.ndarray, options: RefineOptions = RefineOptions()
                      ) -> np.ndarray:
    """(S, B) contrast of every marker bar under the readings that move the marker by
    ``shifts_m`` (S,) along ``x_R``: reading ``d`` takes what ``H_RtoU`` maps to ``x`` to be at
    ``x + d``, so bar b is looked for at ``[x_left - d, x_right - d]`` of ``H_RtoU``'s plane.

    The contrast is that of the bar confirmation of :func:`refine_corners` (mean grey level of
    the bar's middle minus the brightest strip just outside its four sides, ``-inf`` where the
    top view holds no part of them), on one top view covering every shifted marker at the
    refinement's scale. Used to decide between readings of a partly refined marker that
    confirm the same bars (``vision.detector``): under the right reading a bar that was not
    refined (too small, worn) is still brighter than its surroundings; under a reading shifted
    by whole bars some positions fall on plain ground or next to a bar.
    """
    o = options
    bars = marker.bars
    d = np.asarray(shifts_m, float).reshape(-1, 1)
    xl = np.array([b.x_left_m for b in bars])[None, :] - d
    xr = np.array([b.x_right_m for b in bars])[None, :] - d
    zn = np.broadcast_to(np.array([b.z_near_m for b in bars]), xl.shape)
    zf = np.broadcast_to(np.array([b.z_far_m for b in bars]), xl.shape)
    wmax = float(np.max(xr - xl))
    lmax = float(np.max(zf - zn))
    x_lo, x_hi = float(xl.min()) - 0.5 * wmax, float(xr.max()) + 0.5 * wmax
    z_lo, z_hi = float(zn.min()) - 0.3 * lmax, float(zf.max()) + 0.3 * lmax
    xc, zc, e = 0.5 * (x_lo + x_hi), 0.5 * (z_lo + z_hi), 0.5
    pts = _to_image(H_RtoU, np.array([xc - e, xc + e, xc, xc]), np.array([zc, zc, zc - e, zc + e]))
    px_x = np.linalg.norm(pts[1] - pts[0]) / (2 * e)
    px_z = np.linalg.norm(pts[3] - pts[2]) / (2 * e)
    sx = float(np.clip(o.oversample * px_x, o.min_px_per_m, o.max_px_per_m))
    sz = float(np.clip(o.oversample * px_z, o.min_px_per_m, o.max_px_per_m))
    sx = min(sx, o.max_side_px / (x_hi - x_lo))
    sz = min(sz, o.max_side_px / (z_hi - z_lo))
    tv = top_view(gray, camera, H_RtoU, (x_lo, x_hi), (z_lo, z_hi), (sx, sz))
    return _rect_contrast(tv, xl, xr, np.ascontiguousarray(zn), np.ascontiguousarray(zf))


def reading_order(gray: np.ndarray, camera: Camera, marker, corners_px: np.ndarray,
                  readings: list[np.ndarray], options: RefineOptions = RefineOptions(),
                  min_bar_px: float = 20.0) -> list[int]:
    """The order in which to refine the ``readings`` of a match: the reading under which the
    most marker bars show in the image first, the others after it in their given order.

    ``readings``: (B,) candidate index per marker bar (-1: missing) each, e.g. a match and the
    same candidates moved by whole bars (``vision.detector``); ``corners_px``: the candidates'
    distorted corners (M, 4, 2). Per reading, the homography of its candidates' corners places
    a coarse top view (``oversample`` at most 0.5, i.e. 1/16 of the refinement's samples at the
    default 2, and at most 10 samples across the narrowest bar) and a bar "shows" where its
    contrast (:func:`_contrast`) reaches
    ``min_contrast``. A reading is moved first only when it shows strictly more bars than the
    first one: a symmetric pattern (septfonds: spacings 4.5, 4.5, 6, 4.5, 4.5 m) matched by
    three bars ties in the DP, and at 50-70 m the DP's reading was the wrong one in half the
    frames, which cost a whole refinement (two top-view rounds) confirming only half of the
    bars before the right one. The order does not change the refinement's result when one
    reading confirms every bar (stage 5b stops there), only the work before it.

    Only for large bars: when the first reading's candidates are narrower than ``min_bar_px``
    (median near-edge length, distorted px; default 20, the narrow camera's bars at ~150 m) a
    refinement costs ~1 ms and the order is kept as given, unscored.
    """
    if len(readings) < 2:
        return list(range(len(readings)))
    c = corners_px[readings[0][readings[0] >= 0]]
    if c.size == 0 or np.median(np.linalg.norm(c[:, 1] - c[:, 0], axis=-1)) < min_bar_px:
        return list(range(len(readings)))
    # coarse: ~10 samples across the narrowest bar at most (its contrast strips are a quarter
    # of it wide), whatever the bars' image size
    wmin = min(b.width_m for b in marker.bars)
    coarse = replace(options, oversample=min(float(options.oversample), 0.5),
                     max_px_per_m=max(options.min_px_per_m,
                                      min(options.max_px_per_m, 10.0 / wmin)))
    P = marker.corners_inR_m()[:, :, [0, 2]]
    shown = []
    for hyp in readings:
        found = hyp >= 0
        try:
            uv0 = camera.intrinsics.undistort_pixels(corners_px[hyp[found]])
            H0 = homography_from_points(P[found], uv0)
            tv, _, _ = _round_top_view_raw(gray, camera, marker, H0, coarse)
            shown.append(int(np.sum(_contrast(tv, marker) >= options.min_contrast)))
        except (PoseError, np.linalg.LinAlgError):
            shown.append(-1)
    best = int(np.argmax(shown))  # the first of the most shown
    if shown[best] <= shown[0]:
        return list(range(len(readings)))
    return [best] + [i for i in range(len(readings)) if i != best]
