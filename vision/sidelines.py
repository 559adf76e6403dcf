"""Side-line detector: the two runway edges near the marker, from the marker's homography.

Once the marker gives the runway-plane homography ``H_RtoU`` (plane ``(x_R, z_R)`` to undistorted
pixels), the runway edges ``x_R = -W/2`` and ``x_R = +W/2`` are predicted in the image over the
region the marker defines, ``z_R`` in ``[z_near_m, marker.far_z_m + beyond_m]``. At ``samples``
places along each predicted edge the image is sampled (bilinear, through the lens distortion)
along the image direction of ``+X_R``, ``+-search_px`` around the prediction; the edge is the
centroid of the directional derivative of the expected polarity around its extremum (a painted
side stripe is bright inside the runway, so the derivative along ``+X_R`` is positive at the left
edge and negative at the right one; ``Polarity.ANY`` uses its magnitude). A line is fitted to each
edge's points in undistorted pixels (total least squares, 3-sigma rejection) and reported as the
segment between the images of its near and far end -- the input of
:func:`vision.uncalibrated.estimate`.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

import cv2
import numpy as np

from datasets.camera import Camera
from vision.kernels import side_line_fit, side_line_samples

__all__ = ["Polarity", "SideLineOptions", "SideLine", "SideLines", "detect_side_lines"]


class Polarity(enum.Enum):
    """Expected contrast of a runway edge."""

    BRIGHT_INSIDE = "bright_inside"  # painted side stripe, or tarmac brighter than the verge
    DARK_INSIDE = "dark_inside"      # unpainted tarmac darker than the grass
    ANY = "any"


@dataclass(frozen=True)
class SideLineOptions:
    """Parameters of :func:`detect_side_lines`.

    Attributes:
        z_near_m: start of the searched stretch along the runway, m in R (default 0: the bars'
            near edge line).
        beyond_m: the stretch ends this far after the marker's far end, m (default 45).
        samples: sample places per edge (default 40).
        search_px: half search window across the predicted edge, undistorted px (default 6).
        step_px: sampling step across the edge, px (default 0.5).
        moment_px: half window of the centroid, px (default 1.5).
        min_strength: smallest derivative at the edge, grey levels per px (default 8).
        min_points: fewest accepted samples for a line (default 6).
        polarity: :class:`Polarity` (default BRIGHT_INSIDE).
    """

    z_near_m: float = 0.0
    beyond_m: float = 45.0
    samples: int = 40
    search_px: float = 6.0
    step_px: float = 0.5
    moment_px: float = 1.5
    min_strength: float = 8.0
    min_points: int = 6
    polarity: Polarity = Polarity.BRIGHT_INSIDE

    def __post_init__(self) -> None:
        if self.samples < 2 or self.min_points < 2:
            raise ValueError("SideLineOptions: samples and min_points must be >= 2")
        if not (self.search_px > 0 and self.step_px > 0 and self.moment_px > 0):
            raise ValueError("SideLineOptions: search_px, step_px and moment_px must be > 0")
        if not isinstance(self.polarity, Polarity):
            raise ValueError(f"SideLineOptions.polarity must be a Polarity, got {self.polarity!r}")


@dataclass(frozen=True)
class SideLine:
    """One runway edge.

    Attributes:
        found: whether enough edge points were found.
        reason: why not (``""`` when found).
        segment_px: (2, 2) undistorted end points, near then far (NaN when not found).
        rms_px: rms distance of the accepted points from the line, px.
        n_points: accepted edge points.
    """

    found: bool
    reason: str
    segment_px: np.ndarray
    rms_px: float
    n_points: int

    @staticmethod
    def missing(reason: str) -> SideLine:
        return SideLine(False, reason, np.full((2, 2), np.nan), float("nan"), 0)


@dataclass(frozen=True)
class SideLines:
    """The left (``x_R = -W/2``) and right (``x_R = +W/2``) runway edges."""

    left: SideLine
    right: SideLine

    @staticmethod
    def missing(reason: str) -> SideLines:
        return SideLines(SideLine.missing(reason), SideLine.missing(reason))


def _h(H: np.ndarray, xz: np.ndarray) -> np.ndarray:
    q = np.column_stack([xz, np.ones(len(xz))]) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[:, :2] / q[:, 2:3]


def _inside_image(raw: np.ndarray, shape_hw: tuple[int, int]) -> np.ndarray:
    """Per search line (``raw``: lines x samples x 2 image px), all of its samples finite and
    inside the image."""
    h, w = shape_hw
    inside = np.all(np.isfinite(raw), axis=2).all(axis=1)
    inside &= (raw[..., 0].min(axis=1) >= 0) & (raw[..., 0].max(axis=1) <= w - 1)
    inside &= (raw[..., 1].min(axis=1) >= 0) & (raw[..., 1].max(axis=1) <= h - 1)
    return inside


def _one_edge(gray: np.ndarray, camera: Camera, H: np.ndarray, x_m: float, sign: float,
              z0: float, z1: float, o: SideLineOptions) -> SideLine:
    """One runway edge: :func:`_one_edge_reference` with the sampling grid and everything
    after the image sampling (derivative, peaks, centroids, line fit) in compiled loops
    (``vision.kernels.side_line_samples`` / ``side_line_fit``): the numpy formulation paid
    ~0.4 ms a side in the fixed cost of its ~90 small array operations."""
    zs = np.linspace(z0, z1, o.samples)
    s = np.arange(-o.search_px - o.moment_px, o.search_px + o.moment_px + o.step_px / 2, o.step_px)
    H = np.ascontiguousarray(H, np.float64)
    P, d, ok, pts = side_line_samples(H, float(x_m), zs, s)
    if ok.sum() < o.min_points:
        return SideLine.missing("edge not in front of the camera")
    P, d, pts = P[ok], d[ok], pts[ok]
    raw = camera.intrinsics.distort_pixels(pts) if camera.intrinsics.has_distortion else pts
    inside = _inside_image(raw, gray.shape)
    if inside.sum() < o.min_points:
        return SideLine.missing("edge outside the image")
    P, d, raw = P[inside], d[inside], raw[inside]
    x0, y0 = int(np.floor(raw[..., 0].min())), int(np.floor(raw[..., 1].min()))
    x1, y1 = int(np.ceil(raw[..., 0].max())) + 1, int(np.ceil(raw[..., 1].max())) + 1
    roi = gray[y0:y1 + 1, x0:x1 + 1].astype(np.float32)  # only the sampled region, as float
    prof = cv2.remap(roi, (raw[..., 0] - x0).astype(np.float32),
                     (raw[..., 1] - y0).astype(np.float32), cv2.INTER_LINEAR)
    mode = {Polarity.BRIGHT_INSIDE: int(sign), Polarity.DARK_INSIDE: -int(sign),
            Polarity.ANY: 0}[o.polarity]
    n_good, c, u, sigma, n_kept = side_line_fit(
        np.ascontiguousarray(prof, np.float32), s, np.ascontiguousarray(P),
        np.ascontiguousarray(d), mode, float(o.step_px), int(round(o.moment_px / o.step_px)),
        float(o.min_strength), int(o.min_points))
    if n_good < o.min_points:
        return SideLine.missing(f"only {int(n_good)} edge points")
    # the segment: the fitted line at the predicted near and far ends
    ends = _h(H, np.array([[x_m, z0], [x_m, z1]]))
    seg = c + ((ends - c) @ u)[:, None] * u[None, :]
    return SideLine(True, "", seg, float(sigma), int(n_kept))


def _one_edge_reference(gray: np.ndarray, camera: Camera, H: np.ndarray, x_m: float,
                        sign: float, z0: float, z1: float, o: SideLineOptions) -> SideLine:
    """:func:`_one_edge` as numpy array operations (the test reference of its kernels)."""
    zs = np.linspace(z0, z1, o.samples)
    P = _h(H, np.column_stack([np.full_like(zs, x_m), zs]))
    Px = _h(H, np.column_stack([np.full_like(zs, x_m + 0.1), zs]))
    d = Px - P
    nrm = np.linalg.norm(d, axis=1)
    ok = np.all(np.isfinite(P), axis=1) & (nrm > 1e-9)
    if ok.sum() < o.min_points:
        return SideLine.missing("edge not in front of the camera")
    P, d = P[ok], d[ok] / nrm[ok, None]
    s = np.arange(-o.search_px - o.moment_px, o.search_px + o.moment_px + o.step_px / 2, o.step_px)
    pts = P[:, None, :] + s[None, :, None] * d[:, None, :]
    raw = camera.intrinsics.distort_pixels(pts) if camera.intrinsics.has_distortion else pts
    inside = _inside_image(raw, gray.shape)
    if inside.sum() < o.min_points:
        return SideLine.missing("edge outside the image")
    P, d, pts, raw = P[inside], d[inside], pts[inside], raw[inside]
    x0, y0 = int(np.floor(raw[..., 0].min())), int(np.floor(raw[..., 1].min()))
    x1, y1 = int(np.ceil(raw[..., 0].max())) + 1, int(np.ceil(raw[..., 1].max())) + 1
    roi = gray[y0:y1 + 1, x0:x1 + 1].astype(np.float32)  # only the sampled region, as float
    prof = cv2.remap(roi, (raw[..., 0] - x0).astype(np.float32),
                     (raw[..., 1] - y0).astype(np.float32), cv2.INTER_LINEAR)
    g = np.gradient(prof, o.step_px, axis=1)  # grey levels per px along +X_R
    if o.polarity is Polarity.BRIGHT_INSIDE:
        g = sign * g
    elif o.polarity is Polarity.DARK_INSIDE:
        g = -sign * g
    else:
        g = np.abs(g)
    m = int(round(o.moment_px / o.step_px))
    core = slice(m, g.shape[1] - m)
    k = np.argmax(g[:, core], axis=1) + m
    r = np.arange(len(g))
    peak = g[r, k]
    win = k[:, None] + np.arange(-m, m + 1)[None, :]
    gw = np.maximum(g[r[:, None], win], 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        off = (gw * s[win]).sum(axis=1) / gw.sum(axis=1)
    good = (peak >= o.min_strength) & np.isfinite(off)
    good &= (k > m) & (k < g.shape[1] - m - 1)
    if good.sum() < o.min_points:
        return SideLine.missing(f"only {int(good.sum())} edge points")
    q = P[good] + off[good, None] * d[good]
    for _ in range(3):
        c = q.mean(axis=0)
        e = q - c
        # principal axis of the 2 x 2 scatter matrix (closed form, as an SVD of e would give)
        ang = 0.5 * np.arctan2(2.0 * float(e[:, 0] @ e[:, 1]),
                               float(e[:, 0] @ e[:, 0]) - float(e[:, 1] @ e[:, 1]))
        u = np.array([np.cos(ang), np.sin(ang)])
        res = e @ np.array([-u[1], u[0]])
        sigma = float(np.sqrt(np.mean(res**2)))
        keep = np.abs(res) <= max(3.0 * sigma, 0.3)
        if keep.all() or keep.sum() < o.min_points:
            break
        q = q[keep]
    # the segment: the fitted line at the predicted near and far ends
    ends = _h(H, np.array([[x_m, z0], [x_m, z1]]))
    seg = c + ((ends - c) @ u)[:, None] * u[None, :]
    return SideLine(True, "", seg, sigma, int(len(q)))


def detect_side_lines(gray: np.ndarray, camera: Camera, marker, H_RtoU: np.ndarray,
                      options: SideLineOptions = SideLineOptions()) -> SideLines:
    """The two runway edges around the marker (see the module docstring).

    Args:
        gray: (H, W) uint8 image as delivered (distorted).
        camera: the camera (its distortion is applied when sampling).
        marker: ``datasets.runway.Marker`` (runway width, far end of the bars).
        H_RtoU: runway-plane homography ``(x_R, z_R, 1) -> undistorted px``.
    """
    half = 0.5 * marker.runway_width_m
    z0 = options.z_near_m
    z1 = marker.far_z_m + options.beyond_m
    return SideLines(_one_edge(gray, camera, H_RtoU, -half, +1.0, z0, z1, options),
                     _one_edge(gray, camera, H_RtoU, +half, -1.0, z0, z1, options))
