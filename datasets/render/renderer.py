"""The camera image renderer: a runway scene seen from a camera pose, as the sensor delivers it.

Pipeline of :meth:`Renderer.render` (colours are display values ``[0, 1]``; vignetting,
exposure and gain, per-pixel factors, are applied while composing, which ends in 8-bit DN):

1. **Ideal pinhole image** on a canvas in *undistorted* pixels (larger than the image when the
   lens distorts, so that every delivered pixel has a source):

   * background at ``1 / background_scale`` resolution (float32): sky (gradient by elevation
     above the anti-aliased horizon line), grass (at half that resolution) and tarmac from
     periodic texture tiles mapped by the ground-plane homography (``cv2.warpPerspective`` per
     128 px tile, two mip levels blended per pixel from its ground footprint; each warp reads
     a copy of the tile repeated a few times, shifted by whole periods so that OpenCV seldom
     needs its slow wrapping border path), the runway
     outline, repair patches and tyre marks as anti-aliased polygons; haze (transmission
     ``exp(-beta d)`` with ``d`` the distance to the ground point; towards the horizon ground
     and sky both tend to the airlight colour); times vignetting, exposure and gain; 8 bits;
   * scaled up to full resolution; along the runway outline (the background pixels next to
     its edge) grass and runway layer (tarmac and decals) are kept apart and mixed again at
     full resolution with the outline's exact coverage, so that no background-resolution
     grass/tarmac blend lies outside the edges (``_remix_band``);
   * every painted mark of ``Runway.painted_marks()`` as anti-aliased polygons
     (``datasets.render.raster``; the threshold bars with exact edge coverage), hazed by its
     distance, with paint contrast and a ground-fixed wear texture; where the outline covers a
     pixel in part, the paint covers the runway layer's share of it, not the grass.
2. **Geometry of the lens and the shutter** in one ``cv2.remap``: radial distortion (the
   camera's k1, k2; maps cached per camera) and, optionally, rolling shutter (row ``v`` is
   exposed ``(v - (h - 1) / 2) * line_s`` after the centre; the image motion is the analytic
   flow of the camera's angular and linear rates).
3. **Optics**: defocus (Gaussian), motion blur (a line kernel: the image motion during the
   exposure at the runway, or at the image centre without it).
4. **Sensor**: shot noise (Poisson, as Gaussian) and read noise in electrons of a
   ``full_well_e`` sensor, one standard normal per pixel (a window of a per-seed pool of
   normals, its start drawn from ``(seed, frame_id)``) scaled by the std of the pixel's grey
   level and added to the three channels alike (luminance noise), rounded and saturated to 8
   bits (int8 arithmetic).

:meth:`RenderedFrame.encode` compresses to PNG or JPEG (``options.encoding``).

Truth (:class:`datasets.records.FrameTruth`) comes from the projection model
(``datasets.camera``), not from the image: undistorted corners, distorted (and rolling-shutter
displaced) corners, visibility, key features, distance to the threshold, runway in view.

Random draws (textures, patches, tyre marks) come from ``seed``; the noise of a frame from
``(seed, frame_id)`` so a frame can be reproduced alone.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike

from datasets.camera import Camera, CameraIntrinsics
from datasets.frames import F64, R_from_euler, R_FRDtoC, quat_wxyz_from_R
from datasets.records import CameraFrame, FrameTruth
from datasets.render import raster
from datasets.render.options import ImageEncoding, RenderOptions
from datasets.render.textures import (
    GRASS_DETAIL_TEXEL_M,
    GRASS_TEXEL_M,
    TARMAC_TEXEL_M,
    make_textures,
)
from datasets.runway import MarkKind, Runway

#: polygons are clipped at this depth in front of the camera, m
NEAR_M = 0.05
#: guard band of the polygon clipping, in image sizes around the canvas
_GUARD = 3.0
#: background tile size, px of the background image
_TILE_PX = 128
#: block of the texture warps, px (rows; twice that in columns)
_BLOCK_PX = 128
#: blocks that do not fit are halved (rows) down to this many rows
_MIN_BLOCK_PX = 8
#: a texture level is repeated to at least this many texels a side for unwrapped warps
_TILED_MIN_PX = 512
#: the grass is drawn at 1 / _GRASS_SCALE of the background resolution
_GRASS_SCALE = 2
#: coarse grid step for haze and sky colour, px of the background image
_GRID_PX = 8
#: the runway layer (and the grass/runway band) reach this many background pixels beyond the
#: runway's bounding box
_BAND_MARGIN = 2
#: sky optical depth scale: a sky ray at elevation e crosses SKY_HAZE_M / sin(e) of haze, m
SKY_HAZE_M = 600.0
#: rotation tolerance of R_CtoR
_ROT_TOL = 1e-6
#: decal layers: (colour factor of tarmac or absolute BGR, opacity range)
_TYRE_BGR = (0.07, 0.07, 0.08)
#: where tyre marks are, m after the bars (Z_R)
TYRE_MARK_Z_M = (60.0, 450.0)


@dataclass(frozen=True, eq=False)
class _Band:
    """The grass/runway boundary of one frame at background resolution: ``b1`` the background
    pixels next to (or being) both a covered one and a not wholly covered one (the canvas pixels
    inside them are re-mixed at full resolution), ``b2`` those within 1 of ``b1`` (every
    bilinear source of those canvas pixels), and
    at ``b2`` the pure grass and pure runway-layer (tarmac and decals) values, float32 (n, 3),
    before haze, sky and gain."""

    b1y: np.ndarray
    b1x: np.ndarray
    b2y: np.ndarray
    b2x: np.ndarray
    grass: np.ndarray
    runway: np.ndarray


@dataclass(frozen=True, eq=False)
class _CanvasBand:
    """The re-mixed canvas pixels: sorted linear indices ``lin`` (``y w + x``), the exact runway
    coverage ``a`` and the composed runway-layer value ``runway`` (n, 3) DN under the paint."""

    lin: np.ndarray
    a: np.ndarray
    runway: np.ndarray


@dataclass(frozen=True)
class RenderedFrame:
    """One rendered exposure.

    Attributes:
        image: (h, w, 3) uint8 BGR as the sensor delivers it (distorted, degraded); read-only.
        truth: the frame's :class:`FrameTruth`.
        encoding: how :meth:`encode` compresses it.
        jpeg_quality: JPEG quality used by :meth:`encode`.
        timings_s: wall-clock seconds per pipeline stage.
    """

    image: np.ndarray = field(repr=False)
    truth: FrameTruth
    encoding: ImageEncoding = ImageEncoding.PNG
    jpeg_quality: int = 90
    timings_s: dict[str, float] = field(default_factory=dict, compare=False)

    def encode(self) -> bytes:
        """The image compressed as ``encoding`` (PNG or JPEG at ``jpeg_quality``)."""
        if self.encoding is ImageEncoding.JPEG:
            ok, buf = cv2.imencode(".jpg", self.image,
                                   [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        else:
            ok, buf = cv2.imencode(".png", self.image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:  # pragma: no cover - cv2 only fails on invalid images
            raise RuntimeError("image encoding failed")
        return buf.tobytes()

    def camera_frame(self, exposure_s: float) -> CameraFrame:
        """The encoded frame as a :class:`CameraFrame` record."""
        return CameraFrame(t_ns=self.truth.t_ns, camera=self.truth.camera,
                           frame_id=self.truth.frame_id, exposure_s=float(exposure_s),
                           encoding=self.encoding.value, data=self.encode())


# ------------------------------------------------------------------------------------------------
# Poses
# ------------------------------------------------------------------------------------------------
#: view frame V (forward, right, down) aligned with the runway: forward = Z_R, right = X_R
R_VtoR: F64 = R_FRDtoC.copy()


def camera_pose_on_approach(
    distance_m: float, height_m: float, lateral_m: float = 0.0,
    yaw_deg: float = 0.0, pitch_deg: float = 0.0, roll_deg: float = 0.0,
) -> tuple[F64, F64]:
    """Camera pose ``(R_CtoR, p_CinR_m)`` from an approach description.

    Args:
        distance_m: distance before the threshold bars (``-Z_R`` of the camera), m.
        height_m: height above the runway plane (``-Y_R``), m, > 0.
        lateral_m: offset right of the centre line (``X_R``), m.
        yaw_deg, pitch_deg, roll_deg: camera attitude relative to looking along the runway
            (aerospace ZYX of the camera's forward-right-down axes in the runway-aligned
            forward-right-down frame): zero looks along Z_R with image x along X_R; negative
            pitch looks down, positive yaw looks right, positive roll turns the camera's right
            side down.
    """
    vals = np.array([distance_m, height_m, lateral_m, yaw_deg, pitch_deg, roll_deg], dtype=float)
    if not np.all(np.isfinite(vals)):
        raise ValueError(f"pose values must be finite, got {vals.tolist()}")
    if height_m <= 0.0:
        raise ValueError(f"height_m must be positive (camera above the runway), got {height_m}")
    R_FRDtoV = R_from_euler(*np.radians([roll_deg, pitch_deg, yaw_deg]))
    R_CtoR = R_VtoR @ R_FRDtoV @ R_FRDtoC.T
    return R_CtoR, np.array([lateral_m, -height_m, -distance_m], dtype=float)


def runway_free_poses(
    camera: Camera, runway: Runway, n: int, seed: int = 0,
    distance_range_m: tuple[float, float] = (300.0, 4000.0),
    height_range_m: tuple[float, float] = (30.0, 400.0),
) -> list[tuple[F64, F64]]:
    """``n`` camera poses ``(R_CtoR, p_CinR_m)`` from which no part of the runway is in the
    image: positions around the airfield (the circuit and the approach turn), headings anywhere
    but at the runway, pitched -15..+5 deg and rolled -30..30 deg (turning), drawn from ``seed``.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = np.random.default_rng(seed)
    geometry = _Geometry.of(camera.intrinsics)
    poses: list[tuple[F64, F64]] = []
    attempts = 0
    while len(poses) < n:
        attempts += 1
        if attempts > 1000 * max(n, 1):  # pragma: no cover - needs an absurd camera
            raise ValueError("could not find runway-free poses for this camera")
        dist = rng.uniform(*distance_range_m)
        bearing = rng.uniform(-math.pi, math.pi)  # of the aircraft from the runway origin
        p = np.array([dist * math.sin(bearing), -rng.uniform(*height_range_m),
                      -dist * math.cos(bearing)])
        R, _ = camera_pose_on_approach(1.0, 1.0, 0.0, rng.uniform(-180.0, 180.0),
                                       rng.uniform(-15.0, 5.0), rng.uniform(-30.0, 30.0))
        if not _runway_in_view(geometry, runway, R, p):
            poses.append((R, p))
    return poses


def scattered_approach_poses(n: int, seed: int, distance_range_m: tuple[float, float] = (80.0, 600.0)
                             ) -> list[tuple[F64, F64]]:
    """``n`` camera poses ``(R_CtoR, p_CinR_m)`` scattered about the 3 deg path, at distances
    evenly spaced over ``distance_range_m``: height +-3 m about the path (at least 4 m),
    lateral +-8 m, yaw +-1.5 deg, pitch -5..-2 deg, roll +-4 deg, drawn from ``seed`` (the
    static frames of the vision covariance checks)."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = np.random.default_rng(seed)
    poses = []
    for dist in np.linspace(distance_range_m[0], distance_range_m[1], n):
        height = dist * np.tan(np.radians(3.0)) + rng.uniform(-3.0, 3.0)
        poses.append(camera_pose_on_approach(dist, max(height, 4.0), rng.uniform(-8.0, 8.0),
                                             rng.uniform(-1.5, 1.5), rng.uniform(-5.0, -2.0),
                                             rng.uniform(-4.0, 4.0)))
    return poses


# ------------------------------------------------------------------------------------------------
# Per-camera geometry (cached)
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Geometry:
    """Canvas of undistorted pixels covering a camera's image, and the distortion maps."""

    intrinsics: CameraIntrinsics
    u0: int  # canvas pixel (0, 0) is undistorted pixel (u0, v0)
    v0: int
    width: int
    height: int
    map_x: np.ndarray | None  # (h, w) float32 canvas coordinates of every output pixel
    map_y: np.ndarray | None
    undist_border_px: np.ndarray  # (M, 2) undistorted image border (convex hull)
    #: the maps in OpenCV's fixed-point form (cv2.convertMaps), ~2x faster to remap with
    fixed_maps: tuple[np.ndarray, np.ndarray] | None = None

    @staticmethod
    def of(intrinsics: CameraIntrinsics) -> _Geometry:
        return _geometry(intrinsics)

    @property
    def K_canvas(self) -> F64:
        K = self.intrinsics.K
        K[0, 2] -= self.u0
        K[1, 2] -= self.v0
        return K


@lru_cache(maxsize=8)
def _geometry(cam: CameraIntrinsics) -> _Geometry:
    w, h = cam.width_px, cam.height_px
    s = np.linspace(0.0, 1.0, 257)
    border = np.concatenate([
        np.stack([-0.5 + s * w, np.full_like(s, -0.5)], 1),
        np.stack([np.full_like(s, w - 0.5), -0.5 + s * h], 1),
        np.stack([w - 0.5 - s * w, np.full_like(s, h - 0.5)], 1),
        np.stack([np.full_like(s, -0.5), h - 0.5 - s * h], 1),
    ])
    if not cam.has_distortion:
        return _Geometry(cam, 0, 0, w, h, None, None, border)
    ub = cam.undistort_pixels(border)
    if not np.all(np.isfinite(ub)):  # pragma: no cover - excluded by the monotonicity check
        raise ValueError("camera distortion cannot be undistorted over the image border")
    u0 = int(math.floor(ub[:, 0].min())) - 2
    v0 = int(math.floor(ub[:, 1].min())) - 2
    cw = int(math.ceil(ub[:, 0].max())) + 3 - u0
    ch = int(math.ceil(ub[:, 1].max())) + 3 - v0
    if cw * ch > 4 * w * h:
        raise ValueError(f"camera {cam}: the distortion needs an undistorted canvas of {cw} x {ch} "
                         "px, more than 4 times the image; the renderer does not support it")
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    und = cam.undistort_pixels(np.stack([uu, vv], axis=-1))
    map_x = (und[..., 0] - u0).astype(np.float32)
    map_y = (und[..., 1] - v0).astype(np.float32)
    hull = cv2.convexHull(ub.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    fixed = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
    return _Geometry(cam, u0, v0, cw, ch, map_x, map_y, hull, fixed)


# ------------------------------------------------------------------------------------------------
# Pose validation and flow
# ------------------------------------------------------------------------------------------------
def _check_pose(R_CtoR: ArrayLike, p_CinR_m: ArrayLike) -> tuple[F64, F64]:
    R = np.array(R_CtoR, dtype=np.float64)
    p = np.array(p_CinR_m, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R_CtoR must be a 3x3 rotation matrix, got shape {R.shape}")
    if p.shape != (3,):
        raise ValueError(f"p_CinR_m must be a 3-vector, got shape {p.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(p))):
        raise ValueError("camera pose must be finite (R_CtoR or p_CinR_m holds NaN/inf)")
    if np.max(np.abs(R @ R.T - np.eye(3))) > _ROT_TOL or abs(np.linalg.det(R) - 1.0) > _ROT_TOL:
        raise ValueError("R_CtoR must be a rotation matrix (orthonormal, det +1)")
    if p[1] >= 0.0:
        raise ValueError(f"camera must be above the runway plane (p_CinR_m[1] = Y_R < 0, "
                         f"height = -Y_R), got Y_R = {p[1]} m")
    return R, p


def _vector(value: ArrayLike, name: str) -> F64:
    v = np.array(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be a finite 3-vector, got {value!r}")
    return v


def _flow_px_per_s(K: F64, R: F64, p: F64, omega_C: F64, v_C: F64,
                   u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image motion (du/dt, dv/dt) in undistorted px/s of the static scene at pixels (u, v) of
    the canvas whose camera matrix is K (ground depth from the pose; sky: rotation only)."""
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    dy_R = R[1, 0] * x + R[1, 1] * y + R[1, 2]  # Y_R of the ray (x, y, 1)
    inv_Z = np.where(dy_R > 0.0, dy_R / -p[1], 0.0)  # 1 / depth of the ground point
    wx, wy, wz = omega_C
    xd = -wy + wz * y + x * y * wx - x * x * wy + inv_Z * (-v_C[0] + x * v_C[2])
    yd = wx * (1.0 + y * y) - wy * x * y - wz * x + inv_Z * (-v_C[1] + y * v_C[2])
    return fx * xd + s * yd, fy * yd


def _runway_in_view(geometry: _Geometry, runway: Runway, R: F64, p: F64) -> bool:
    """Whether any part of the paved runway lies inside the delivered image.

    The outline is clipped to the frustum and projected (undistorted pixels); the runway is in
    view when a point of its densely sampled boundary, distorted, falls inside the image, or a
    point of the image's (undistorted) border lies inside it (the runway fills the image).
    """
    cam = geometry.intrinsics
    poly = _project_polygon(runway.outline_inR_m(), R, p, cam.K,
                            (geometry.width, geometry.height))
    if poly is None:
        return False
    s = np.linspace(0.0, 1.0, 200, endpoint=False)[:, None]
    a, b = poly, np.roll(poly, -1, axis=0)
    edge_pts = (a[None, :, :] + s[:, :, None] * (b - a)[None, :, :]).reshape(-1, 2)
    raw = cam.distort_pixels(edge_pts) if cam.has_distortion else edge_pts
    if bool(np.any(cam.in_image(raw))):
        return True
    border = geometry.undist_border_px
    e = b - a
    cross = e[None, :, 0] * (border[:, None, 1] - a[None, :, 1]) - e[None, :, 1] * (
        border[:, None, 0] - a[None, :, 0])
    inside = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
    return bool(np.any(inside))


def _frustum_planes(K: F64, width: float, height: float) -> np.ndarray:
    """Clip planes (n, d) in C: depth >= NEAR_M and a guard band around the canvas."""
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    gu, gv = _GUARD * width, _GUARD * height
    u_lo, u_hi, v_lo, v_hi = -gu, width + gu, -gv, height + gv
    # u >= u_lo  <=>  fx x + s y + (cx - u_lo) z >= 0 (z > 0), etc.
    return np.array([
        [0.0, 0.0, 1.0, NEAR_M],
        [fx, s, cx - u_lo, 0.0],
        [-fx, -s, u_hi - cx, 0.0],
        [0.0, fy, cy - v_lo, 0.0],
        [0.0, -fy, v_hi - cy, 0.0],
    ])


def _project_polygon(poly_inR: F64, R: F64, p: F64, K: F64,
                     size_wh: tuple[int, int]) -> np.ndarray | None:
    """A ground polygon (K, 3) in R clipped to the frustum (depth >= NEAR_M, a guard band of
    ``_GUARD`` times ``size_wh`` around the image), in the pixels of camera matrix ``K``; None if
    nothing is left."""
    return _project_polygons([poly_inR], R, p, K, size_wh)[0]


def _project_polygons(polys_inR: list[F64], R: F64, p: F64, K: F64,
                      size_wh: tuple[int, int]) -> list[np.ndarray | None]:
    """:func:`_project_polygon` of many polygons: the 4-vertex ones (all marks) are tested in one
    batch; polygons entirely inside the frustum are projected directly, those entirely outside
    one plane dropped, and only the rest clipped vertex by vertex."""
    planes = _frustum_planes(K, *size_wh)
    out: list[np.ndarray | None] = [None] * len(polys_inR)
    quads = [i for i, q in enumerate(polys_inR) if len(q) == 4]
    rest = [i for i, q in enumerate(polys_inR) if len(q) != 4]
    if quads:
        pts_C = (np.stack([polys_inR[i] for i in quads]) - p) @ R  # (n, 4, 3)
        side = pts_C @ planes[:, :3].T - planes[:, 3]  # (n, 4, planes)
        inside = np.all(side >= 0.0, axis=(1, 2))
        outside = np.any(np.all(side < 0.0, axis=1), axis=1)
        uvw = pts_C @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[..., :2] / uvw[..., 2:3]
        for k, i in enumerate(quads):
            if inside[k]:
                out[i] = uv[k]
            elif not outside[k]:
                rest.append(i)
    for i in rest:
        pts_C = (np.asarray(polys_inR[i], dtype=np.float64) - p) @ R
        clipped = raster.clip_polygon(pts_C, planes)
        if len(clipped) >= 3:
            uvw = clipped @ K.T
            out[i] = uvw[:, :2] / uvw[:, 2:3]
    return out


# ------------------------------------------------------------------------------------------------
# Renderer
# ------------------------------------------------------------------------------------------------
class Renderer:
    """Renders frames of one camera looking at one runway.

    Args:
        camera: ``datasets.camera.Camera`` (intrinsics, distortion; its name labels the truth).
        runway: ``datasets.runway.Runway`` (outline, marker, painted marks).
        options: :class:`RenderOptions` (default: the ``default`` preset).
        seed: seed of the textures, repair patches, tyre marks and per-frame noise.
    """

    def __init__(self, camera: Camera, runway: Runway, options: RenderOptions | None = None,
                 seed: int = 0) -> None:
        if not isinstance(camera, Camera):
            raise TypeError(f"camera must be a datasets.camera.Camera, got {type(camera).__name__}")
        if not isinstance(runway, Runway):
            raise TypeError(f"runway must be a datasets.runway.Runway, got {type(runway).__name__}")
        options = RenderOptions() if options is None else options
        if not isinstance(options, RenderOptions):
            raise TypeError(f"options must be RenderOptions, got {type(options).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self._camera = camera
        self._runway = runway
        self._options = options
        self._seed = int(seed)
        self._geometry = _Geometry.of(camera.intrinsics)
        rng = np.random.default_rng(self._seed)
        self._textures = make_textures(options, rng)
        self._marks = runway.painted_marks()
        self._mark_polys = {id(m): m.polygon_inR_m() for m in self._marks}
        self._corners_inR = runway.marker.corners_inR_m()
        self._key_inR = runway.marker.key_points_inR_m()
        self._decals = self._make_decals(rng)
        #: id(texture level) -> (level, level repeated), see _tiled
        self._tiled_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        #: exposure x gain: display value 1 -> DN
        self._scale = np.float32(255.0 * options.gain * 2.0 ** options.exposure_ev)
        #: vignetting x exposure x gain on the canvas (h, w) and at background resolution,
        #: or None without vignetting (all multiplicative: applied while composing)
        self._gain_canvas, self._gain_bg = self._gain_maps()
        #: the background gain map in three channels (one cv2.multiply while composing)
        self._gain_bg3 = (None if self._gain_bg is None
                          else cv2.cvtColor(self._gain_bg, cv2.COLOR_GRAY2BGR))
        k = 255.0 * options.gain / options.full_well_e  # DN per electron
        dn = np.arange(256, dtype=np.float64)
        var = (k * dn if options.shot_noise else 0.0 * dn) + (k * options.read_noise_e) ** 2
        #: (1, 256) float32 noise std in DN per grey level
        self._noise_std_lut = np.sqrt(var).astype(np.float32).reshape(1, 256)
        #: int8 noise (+-127 DN) cannot clip a draw within 8 std
        self._noise_fits_int8 = bool(8.0 * self._noise_std_lut.max() <= 127.0)

    # --- public -------------------------------------------------------------------------------
    @property
    def camera(self) -> Camera:
        return self._camera

    @property
    def runway(self) -> Runway:
        return self._runway

    @property
    def options(self) -> RenderOptions:
        return self._options

    def render(
        self,
        R_CtoR: ArrayLike,
        p_CinR_m: ArrayLike,
        omega_CinC_radps: ArrayLike = (0.0, 0.0, 0.0),
        v_CinR_mps: ArrayLike = (0.0, 0.0, 0.0),
        exposure_s: float = 0.002,
        t_ns: int = 0,
        frame_id: int = 0,
    ) -> RenderedFrame:
        """Render one exposure.

        Args:
            R_CtoR: (3, 3) camera attitude at the exposure centre.
            p_CinR_m: (3,) camera centre in R, m; must be above the runway plane (Y_R < 0).
            omega_CinC_radps: camera angular rate in C, rad/s (motion blur, rolling shutter).
            v_CinR_mps: camera velocity in R, m/s.
            exposure_s: exposure duration, s (>= 0; motion blur length).
            t_ns: exposure centre, integer ns (the truth's ``t_ns``).
            frame_id: frame number (the truth's ``frame_id``; seeds the frame's noise).

        Raises:
            ValueError: NaN/inf or malformed pose, camera on or under the runway plane, a
                negative or non-finite exposure, a negative time or frame id.
        """
        R, p = _check_pose(R_CtoR, p_CinR_m)
        omega_C = _vector(omega_CinC_radps, "omega_CinC_radps")
        v_C = R.T @ _vector(v_CinR_mps, "v_CinR_mps")
        if isinstance(exposure_s, bool) or not isinstance(exposure_s, (int, float, np.floating)) \
                or not math.isfinite(exposure_s) or exposure_s < 0.0:
            raise ValueError(f"exposure_s must be a finite number >= 0, got {exposure_s!r}")
        for name, value in (("t_ns", t_ns), ("frame_id", frame_id)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        timings: dict[str, float] = {}
        clock = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            timings[name] = now - clock
            clock = now

        geo = self._geometry
        K_c = geo.K_canvas
        img, trans_c, band = self._background(R, p, K_c)
        lap("background")
        self._paint(img, trans_c, R, p, K_c, band)
        lap("markings")
        flow_c = (lambda u, v: _flow_px_per_s(K_c, R, p, omega_C, v_C, u, v))
        img = self._lens_and_shutter(img, flow_c)
        lap("distortion")
        img = self._blur(img, R, p, K_c, flow_c, float(exposure_s))
        lap("blur")
        image = self._sensor(img, int(frame_id))
        lap("sensor")
        truth = self._truth(R, p, omega_C, v_C, int(t_ns), int(frame_id))
        lap("truth")
        opts = self._options
        image.flags.writeable = False  # like the record arrays: copy to draw on it
        return RenderedFrame(image, truth, opts.encoding, opts.jpeg_quality, timings)

    def hook(self):
        """An ``ImageHook`` for ``datasets.simulator.simulate(image_hook=...)``: renders every
        exposure of this renderer's camera (others are skipped: None) into a ``CameraFrame``
        encoded as ``options.encoding``; the truth of each frame is kept in
        :attr:`truths` of the returned hook."""
        return RenderHook({self._camera.name: self})

    # --- scene set-up -------------------------------------------------------------------------
    def _make_decals(
        self, rng: np.random.Generator,
    ) -> list[tuple[np.ndarray, tuple[float, ...], float]]:
        """(polygon (K, 3) in R, BGR, opacity) of repair patches and tyre marks, from ``rng``."""
        opts, rw = self._options, self._runway
        half = 0.5 * rw.width_m
        z_lo, z_hi = rw.threshold_z_m, rw.end_z_m
        out: list[tuple[np.ndarray, tuple[float, ...], float]] = []
        tarmac = np.array(opts.tarmac_bgr)
        for _ in range(opts.repair_patches):
            w, l = rng.uniform(1.5, min(8.0, 0.6 * rw.width_m)), rng.uniform(2.0, 14.0)
            xc = rng.uniform(-half + 0.5 * w, half - 0.5 * w)
            zc = rng.uniform(z_lo + 0.5 * l, z_hi - 0.5 * l)
            shade = rng.choice([0.72, 0.82, 1.12])
            bgr = tuple(np.clip(tarmac * shade, 0, 1))
            out.append((_rect(xc - w / 2, xc + w / 2, zc - l / 2, zc + l / 2), bgr,
                        float(rng.uniform(0.6, 0.95))))
        if opts.tyre_marks:
            z0, z1 = TYRE_MARK_Z_M
            z1 = min(z1, z_hi)
            track = min(2.5, 0.2 * rw.width_m)
            for _ in range(40 if z1 > z0 else 0):
                side = rng.choice([-1.0, 1.0])
                xc = side * track + rng.normal(0.0, 0.5)
                wid = rng.uniform(0.25, 0.6)
                l = rng.uniform(10.0, 70.0)
                zs = rng.uniform(z0, max(z0, z1 - l))
                out.append((_rect(xc - wid / 2, xc + wid / 2, zs, zs + l), _TYRE_BGR,
                            float(rng.uniform(0.12, 0.4))))
        return out

    def _gain_maps(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Vignetting ``1 - v r^2 / r_corner^2`` (r from the principal point in the delivered
        image) times exposure and gain, sampled on the canvas (undistorted pixels, mapped
        through the distortion) and box-averaged to background resolution."""
        v = self._options.vignetting
        if v == 0.0:
            return None, None
        cam, geo = self._camera.intrinsics, self._geometry
        uu, vv = np.meshgrid(np.arange(geo.width, dtype=np.float64) + geo.u0,
                             np.arange(geo.height, dtype=np.float64) + geo.v0)
        if cam.has_distortion:
            raw = cam.distort_pixels(np.stack([uu, vv], axis=-1))
            uu, vv = np.nan_to_num(raw[..., 0]), np.nan_to_num(raw[..., 1])
        r2 = (uu - cam.cx_px) ** 2 + (vv - cam.cy_px) ** 2
        r2_corner = max((cx - cam.cx_px) ** 2 + (cy - cam.cy_px) ** 2
                        for cx in (-0.5, cam.width_px - 0.5) for cy in (-0.5, cam.height_px - 0.5))
        gain = (np.clip(1.0 - v * r2 / r2_corner, 0.0, 1.0) * float(self._scale)).astype(np.float32)
        b = self._options.background_scale
        bw, bh = -(-geo.width // b), -(-geo.height // b)
        padded = cv2.copyMakeBorder(gain, 0, bh * b - geo.height, 0, bw * b - geo.width,
                                    cv2.BORDER_REPLICATE)
        return gain, cv2.resize(padded, (bw, bh), interpolation=cv2.INTER_AREA)

    # --- stage 1: background ----------------------------------------------------------------
    def _background(self, R: F64, p: F64, K_c: F64,
                    ) -> tuple[np.ndarray, np.ndarray, _CanvasBand | None]:
        """Sky, ground textures, runway, decals and haze at background resolution, scaled up;
        along the runway outline, grass and runway layer re-mixed at full resolution with the
        outline's exact coverage (:meth:`_remix_band`).

        Returns the canvas image (h, w, 3) uint8 DN, the haze transmission at background
        resolution (bh, bw) float32 (or (1, 1) ones without haze) and the re-mixed band.
        """
        opts, geo, tex = self._options, self._geometry, self._textures
        b = opts.background_scale
        bw, bh = -(-geo.width // b), -(-geo.height // b)
        # background pixel (i, j) <-> canvas pixel (b i + (b - 1) / 2, ...)
        A_b = np.array([[b, 0.0, 0.5 * (b - 1)], [0.0, b, 0.5 * (b - 1)], [0.0, 0.0, 1.0]])
        K_b = np.linalg.inv(A_b) @ K_c
        H_ground = K_b @ np.column_stack([R.T[:, 0], R.T[:, 2], -R.T @ p])  # (x, z, 1) -> bg px
        G = np.linalg.inv(H_ground)  # bg px -> ground (x, z, 1)
        height = -p[1]

        # Horizon: f(u, v) = Y_R of the ray through the pixel (> 0: ground), linear in (u, v).
        Kinv = np.linalg.inv(K_b)
        lin = R[1] @ Kinv  # f = lin . (u, v, 1)
        norm = math.hypot(lin[0], lin[1])
        us = np.arange(bw, dtype=np.float32)
        vs = np.arange(bh, dtype=np.float32)
        if norm > 1e-15:
            dist_px = (np.float32(lin[0] / norm) * us[None, :]
                       + np.float32(lin[1] / norm) * vs[:, None] + np.float32(lin[2] / norm))
            sky = np.clip(0.5 - dist_px, 0.0, 1.0)
        else:  # looking straight down or up
            sky = np.full((bh, bw), 1.0 if lin[2] <= 0 else 0.0, dtype=np.float32)
        any_ground = bool(sky.min() < 1.0)
        any_sky = bool(sky.max() > 0.0)

        # Coarse grid: haze transmission of ground and sky, sky colour.
        gw, gh = max(2, -(-bw // _GRID_PX)), max(2, -(-bh // _GRID_PX))
        gu = (np.arange(gw) + 0.5) * (bw / gw) - 0.5
        gv = (np.arange(gh) + 0.5) * (bh / gh) - 0.5
        GU, GV = np.meshgrid(gu, gv)
        rays_C = np.stack([GU, GV, np.ones_like(GU)], axis=-1) @ Kinv.T
        rays_R = rays_C @ R.T
        rays_R /= np.linalg.norm(rays_R, axis=-1, keepdims=True)
        dy = rays_R[..., 1]
        beta = opts.haze_extinction_per_km / 1000.0
        with np.errstate(divide="ignore", invalid="ignore"):
            d_ground = np.where(dy > 1e-9, height / dy, np.inf)
            t_ground = np.exp(-beta * d_ground) if beta > 0 else np.ones_like(dy)
            sin_el = np.clip(-dy, 0.0, 1.0)
            t_sky = (np.exp(-beta * SKY_HAZE_M / np.maximum(sin_el, 1e-3)) if beta > 0
                     else np.ones_like(dy))
        t_ground = np.where(dy > 1e-9, t_ground, 0.0 if beta > 0 else 1.0)
        up = np.clip(sin_el / 0.5, 0.0, 1.0) ** 0.7
        hor, zen = np.array(opts.sky_horizon_bgr), np.array(opts.sky_zenith_bgr)
        air = np.array(opts.airlight_bgr, dtype=np.float32)
        sky_col = hor + (zen - hor) * up[..., None]
        sky_col = sky_col * t_sky[..., None] + air * (1.0 - t_sky[..., None])
        size = (bw, bh)
        t_bg = cv2.resize(t_ground.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)

        img = None  # all sky: the sky's weight is 1 everywhere
        band = None
        if any_ground:
            img = np.empty((bh, bw, 3), dtype=np.float32)  # all filled by _ground
            band = self._ground(img, H_ground, G, sky, K_b, R, p)
        # compose: haze, sky and gain g (vignetting x exposure x gain) as a multiply-add and a
        # multiply that ends in 8 bits, with the sky's weight m (the anti-aliased horizon):
        #   ground (img t + air (1 - t)) g, sky sky_col g, out = ground (1 - m) + sky m,
        #   out = (img P + Q) g, P = t (1 - m), Q = air (1 - t) + (sky_col - air (1 - t)) m,
        # the smooth fields air (1 - t) and sky_col scaled up from the coarse grid
        q = None
        if any_ground and beta > 0:
            q = cv2.resize((air * (1.0 - t_ground)[..., None]).astype(np.float32), size,
                           interpolation=cv2.INTER_LINEAR)
        if any_sky:
            q_sky = cv2.resize(sky_col.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
            row_lo, row_hi = sky.min(axis=1), sky.max(axis=1)
            if q is None:
                q = np.zeros_like(q_sky) if any_ground else q_sky
            if any_ground:
                all_sky = row_lo >= 1.0
                q[all_sky] = q_sky[all_sky]
                mixed = np.flatnonzero((row_hi > 0.0) & ~all_sky)
                if len(mixed):
                    r = slice(int(mixed[0]), int(mixed[-1]) + 1)
                    q[r] += (q_sky[r] - q[r]) * sky[r][..., None]
        P = None
        if any_ground:
            P = t_bg.copy() if beta > 0 else None
            if any_sky:
                P = 1.0 - sky if P is None else P * (1.0 - sky)
            if P is not None:
                cv2.multiply(img, cv2.cvtColor(P, cv2.COLOR_GRAY2BGR), dst=img)
            if q is not None:
                cv2.add(img, q, dst=img)
        else:
            img = q
        if self._gain_bg is not None:
            img = cv2.multiply(img, self._gain_bg3, dtype=cv2.CV_8U)
        else:
            img = cv2.convertScaleAbs(img, alpha=float(self._scale))
        # 8-bit DN: scale up to the canvas (exact pixel-centre alignment: bg grid x b)
        if b > 1:
            full = cv2.resize(img, (bw * b, bh * b), interpolation=cv2.INTER_LINEAR)
            img = full[: geo.height, : geo.width]
        img = np.ascontiguousarray(img)
        canvas_band = None
        if band is not None and len(band.b1y):
            canvas_band = self._remix_band(img, band, P, q, R, p, K_c, (bh, bw))
        t_out = t_bg if beta > 0 else np.ones((1, 1), dtype=np.float32)  # (1, 1): no haze
        return img, t_out, canvas_band

    def _remix_band(self, img: np.ndarray, band: _Band, P: np.ndarray | None,
                    q: np.ndarray | None, R: F64, p: F64, K_c: F64,
                    shape_b: tuple[int, int]) -> _CanvasBand | None:
        """Re-mix grass and runway layer at full resolution along the runway outline, in place.

        The background scaled up holds, within a background pixel of the outline, a blend of
        grass and tarmac made at background resolution (its weight and extent depend on the
        texture and the sub-pixel phase of the edge). There, every canvas pixel is set to
        ``(1 - a) U(grass) + a U(runway)``: ``U`` the same bilinear scaling up of the two pure
        layers (composed with haze, sky and gain), ``a`` the exact coverage of the outline
        projected at full resolution (:func:`raster.polygon_coverage_at`)."""
        geo, b = self._geometry, self._options.background_scale
        bh, bw = shape_b
        outline = _project_polygon(self._runway.outline_inR_m(), R, p, K_c,
                                   (geo.width, geo.height))
        if outline is None:
            return None
        iy, ix = band.b2y, band.b2x
        gain = (self._gain_bg[iy, ix][:, None] if self._gain_bg is not None
                else self._scale)
        layers = []
        for vals in (band.grass, band.runway):
            c = vals * P[iy, ix][:, None] if P is not None else vals.copy()
            if q is not None:
                c += q[iy, ix]
            c *= gain
            L = np.empty((bh, bw, 3), dtype=np.float32)  # read only at the band's pixels
            L[iy, ix] = c
            layers.append(L)
        d = np.arange(b)
        fy = (band.b1y[:, None, None] * b + d[None, :, None]).repeat(b, axis=2).ravel()
        fx = (band.b1x[:, None, None] * b + d[None, None, :]).repeat(b, axis=1).ravel()
        ok = (fy < geo.height) & (fx < geo.width)
        fy, fx = fy[ok], fx[ok]
        # cv2.resize INTER_LINEAR by b: source (x + 0.5) / b - 0.5, clamped at the border
        sy = (fy + 0.5) / b - 0.5
        sx = (fx + 0.5) / b - 0.5
        y0, x0 = np.floor(sy), np.floor(sx)
        wy, wx = (sy - y0)[:, None], (sx - x0)[:, None]
        y0, x0 = y0.astype(np.intp), x0.astype(np.intp)
        ya, yb = np.clip(y0, 0, bh - 1), np.clip(y0 + 1, 0, bh - 1)
        xa, xb = np.clip(x0, 0, bw - 1), np.clip(x0 + 1, 0, bw - 1)

        def up(L: np.ndarray) -> np.ndarray:
            return ((L[ya, xa] * (1.0 - wx) + L[ya, xb] * wx) * (1.0 - wy)
                    + (L[yb, xa] * (1.0 - wx) + L[yb, xb] * wx) * wy)

        grass, runway = up(layers[0]), up(layers[1])
        a = raster.polygon_coverage_at(outline, fx, fy).astype(np.float32)
        img[fy, fx] = np.clip(np.rint(grass + (runway - grass) * a[:, None]), 0, 255)
        lin = fy * geo.width + fx
        order = np.argsort(lin)
        return _CanvasBand(lin[order], a[order], runway[order].astype(np.float32))

    def _ground(self, img: np.ndarray, H_ground: F64, G: F64, sky: np.ndarray, K_b: F64,
                R: F64, p: F64) -> _Band | None:
        """Grass everywhere, tarmac and decals over the runway (anti-aliased outline); in place.
        Returns the grass/runway band (None without the runway in the canvas)."""
        tex, opts, rw = self._textures, self._options, self._runway
        bh, bw = img.shape[:2]
        detG = float(np.linalg.det(G))
        half = 0.5 * rw.width_m
        outline = _project_polygon(rw.outline_inR_m(), R, p, K_b, (bw, bh))
        rw_cov = raster.coverage([outline], [1.0], (bh, bw), max_supersampling=4,
                                 budget_px=4_000_000) if outline is not None else None
        # Grass at half the background resolution (its detail is far below what matters), scaled
        # up; then tarmac over the runway's bounding box at background resolution.
        gs = _GRASS_SCALE
        gw, gh = -(-bw // gs), -(-bh // gs)
        A_g = np.array([[gs, 0.0, 0.5 * (gs - 1)], [0.0, gs, 0.5 * (gs - 1)], [0.0, 0.0, 1.0]])
        H_g = np.linalg.inv(A_g) @ H_ground
        G_g = np.linalg.inv(H_g)
        detG_g = float(np.linalg.det(G_g))
        grass = np.zeros((gh, gw, 3), dtype=np.float32)
        fp_g = self._tile_log2_footprint(G_g, detG_g, 0, 0, gw, gh)
        for ty in range(0, gh, _TILE_PX):
            for tx in range(0, gw, _TILE_PX):
                th, tw = min(_TILE_PX, gh - ty), min(_TILE_PX, gw - tx)
                log2_fp = fp_g[ty:ty + th, tx:tx + tw]
                rows = np.flatnonzero(np.isfinite(log2_fp).any(axis=1))
                if len(rows) == 0:
                    continue  # all sky
                # rows above the horizon stay black (sky covers them) but for a margin that the
                # anti-aliased horizon and the scaling up blend with
                r0 = max(int(rows[0]) - 2, 0)
                T = np.array([[1.0, 0.0, -tx], [0.0, 1.0, -(ty + r0)], [0.0, 0.0, 1.0]])
                self._warp(tex.grass, GRASS_TEXEL_M, log2_fp[r0:], T @ H_g, (0.0, 0.0),
                           grass[ty + r0:ty + th, tx:tx + tw])
        if gs > 1 and (gw * gs, gh * gs) == (bw, bh):
            cv2.resize(grass, (bw, bh), dst=img, interpolation=cv2.INTER_LINEAR)
        elif gs > 1:
            img[:] = cv2.resize(grass, (gw * gs, gh * gs), interpolation=cv2.INTER_LINEAR)[:bh, :bw]
        else:
            img[:] = grass
        fp = self._tile_log2_footprint(G, detG, 0, 0, bw, bh)
        # near grass: blade detail at background resolution where it is still visible
        if opts.grass_texture_contrast > 0.0:
            detail = tex.grass_detail
            visible_log2 = math.log2(GRASS_DETAIL_TEXEL_M) + len(detail) - 2.0
            for ty in range(0, bh, _TILE_PX):
                for tx in range(0, bw, _TILE_PX):
                    th, tw = min(_TILE_PX, bh - ty), min(_TILE_PX, bw - tx)
                    log2_fp = fp[ty:ty + th, tx:tx + tw]
                    if not float(log2_fp.min()) < visible_log2:
                        continue  # sky, or so far that the detail has averaged out
                    m = _BAND_MARGIN  # the band's pure grass layer reaches this far in
                    if _fully_covered(rw_cov, max(tx - m, 0), max(ty - m, 0),
                                      min(tx + tw + m, bw) - max(tx - m, 0),
                                      min(ty + th + m, bh) - max(ty - m, 0)):
                        continue  # all tarmac: the runway replaces the grass
                    T = np.array([[1.0, 0.0, -tx], [0.0, 1.0, -ty], [0.0, 0.0, 1.0]])
                    mult = np.empty((th, tw, 3), dtype=np.float32)
                    self._warp(detail, GRASS_DETAIL_TEXEL_M, log2_fp, T @ H_ground, (0.0, 0.0),
                               mult)
                    dst = img[ty:ty + th, tx:tx + tw]
                    cv2.multiply(dst, mult, dst=dst)
        # The runway layer (tarmac, then decals) over the runway's bounding box plus a margin,
        # and the grass/runway band: background pixels within 1 of the outline's edge. Its
        # pure grass and pure runway values are kept so that _background can mix them again at
        # full resolution with the exact coverage of the outline (a background-resolution mix
        # scaled up would put a texture-dependent grass/tarmac blend just outside the edges).
        if rw_cov is None:
            return None
        m = _BAND_MARGIN
        ys, xs = rw_cov.slices
        ey0, ey1 = max(ys.start - m, 0), min(ys.stop + m, bh)
        ex0, ex1 = max(xs.start - m, 0), min(xs.stop + m, bw)
        a_ext = np.zeros((ey1 - ey0, ex1 - ex0), dtype=np.float32)
        a_ext[ys.start - ey0:ys.stop - ey0, xs.start - ex0:xs.stop - ex0] = rw_cov.values
        k3 = np.ones((3, 3), dtype=np.uint8)
        # b1: a pixel with a neighbour (or itself) covered and one not wholly covered (the
        # supersampled coverage can read 0 or 1 in a pixel the edge crosses, its neighbour
        # across the edge does not)
        b1 = cv2.dilate((a_ext > 0.0).astype(np.uint8), k3) & cv2.dilate(
            (a_ext < 1.0).astype(np.uint8), k3, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        b2 = cv2.dilate(b1, k3)
        need = cv2.dilate((a_ext > 0.0).astype(np.uint8), np.ones((5, 5), dtype=np.uint8))
        b1y, b1x = np.nonzero(b1)
        b2y, b2x = np.nonzero(b2)
        grass_vals = img[b2y + ey0, b2x + ex0]
        layer = np.zeros((ey1 - ey0, ex1 - ex0, 3), dtype=np.float32)
        # texture -> ground: tarmac texel (i, j) at x = -half + s (i + 0.5), z = z_thr + s (j + 0.5)
        z_thr = rw.threshold_z_m
        tiles = []
        for ty in range(ey0, ey1, _TILE_PX):
            for tx in range(ex0, ex1, _TILE_PX):
                th, tw = min(_TILE_PX, ey1 - ty), min(_TILE_PX, ex1 - tx)
                oy, ox = ty - ey0, tx - ex0
                if not need[oy:oy + th, ox:ox + tw].any():
                    continue
                tiles.append((oy, ox, th, tw))
                T = np.array([[1.0, 0.0, -tx], [0.0, 1.0, -ty], [0.0, 0.0, 1.0]])
                self._warp(tex.tarmac, TARMAC_TEXEL_M, fp[ty:ty + th, tx:tx + tw],
                           T @ H_ground, (-half, z_thr), layer[oy:oy + th, ox:ox + tw])
        # decals (repair patches, tyre marks) on the runway layer, grouped by colour
        groups: dict[tuple[float, ...], tuple[list, list]] = {}
        projected = _project_polygons([d[0] for d in self._decals], R, p, K_b, (bw, bh))
        for (poly, bgr, opacity), uv in zip(self._decals, projected):
            if uv is not None:
                polys, vals = groups.setdefault(bgr, ([], []))
                polys.append(uv)
                vals.append(opacity)
        for bgr, (polys, vals) in groups.items():
            cov = raster.coverage(polys, vals, (bh, bw), max_supersampling=4, budget_px=2_000_000)
            if cov is None:
                continue
            cy, cx = cov.slices
            y0, y1 = max(cy.start, ey0), min(cy.stop, ey1)
            x0, x1 = max(cx.start, ex0), min(cx.stop, ex1)
            if y1 <= y0 or x1 <= x0:
                continue
            region = layer[y0 - ey0:y1 - ey0, x0 - ex0:x1 - ex0]
            a = cov.values[y0 - cy.start:y1 - cy.start, x0 - cx.start:x1 - cx.start, None]
            region += (np.array(bgr, dtype=np.float32) - region) * a
        runway_vals = layer[b2y, b2x]
        # the runway layer over the grass by the (background-resolution) coverage
        for oy, ox, th, tw in tiles:
            a = a_ext[oy:oy + th, ox:ox + tw]
            if float(a.max()) <= 0.0:
                continue
            dst = img[ey0 + oy:ey0 + oy + th, ex0 + ox:ex0 + ox + tw]
            cv2.blendLinear(dst, layer[oy:oy + th, ox:ox + tw], 1.0 - a, a, dst=dst)
        return _Band(b1y + ey0, b1x + ex0, b2y + ey0, b2x + ex0, grass_vals, runway_vals)

    @staticmethod
    def _tile_log2_footprint(G: F64, detG: float, tx: int, ty: int, tw: int, th: int) -> np.ndarray:
        """(th, tw) log2 of the ground footprint of every background pixel of a tile, m: half
        the log2 of the ground area ``|det G| / w^3`` (the homography Jacobian), with
        ``w = 1 / depth`` linear in the pixel; +inf off the ground (at and above the horizon)."""
        u = np.arange(tx, tx + tw, dtype=np.float32) * np.float32(G[2, 0])
        v = np.arange(ty, ty + th, dtype=np.float32) * np.float32(G[2, 1]) + np.float32(G[2, 2])
        w = np.add.outer(v, u)
        off = w <= 0
        np.maximum(w, np.float32(1e-30), out=w)
        out = cv2.log(w)  # in place of np.log2: ~3x faster, within 1e-3 of a level
        out *= np.float32(-1.5 / math.log(2.0))
        out += np.float32(0.5 * math.log2(abs(detG)))
        out[off] = np.inf
        return out

    @staticmethod
    def _mip_lo(levels: list[np.ndarray], texel_m: float, log2_fp: np.ndarray) -> int:
        """The lower of the two mip levels :meth:`_warp` blends over a region."""
        level_min = min(max(float(log2_fp.min()) - math.log2(texel_m), 0.0), len(levels) - 1.0)
        return int(math.floor(level_min))

    def _warp(self, levels: list[np.ndarray], texel_m: float, log2_fp: np.ndarray,
              H_ground_to_px: F64, origin_xz: tuple[float, float], dst: np.ndarray,
              lo: int | None = None) -> None:
        """Warp the texture into ``dst`` (h, w, 3) in place, blending the two mip levels around
        each pixel's footprint (``log2_fp``, per pixel) so that no seam shows where the level
        changes (trilinear filtering, one or two warps per tile); ``lo``: the lower level, as
        chosen over a larger region (:meth:`_mip_lo`), instead of over ``dst``."""
        top = len(levels) - 1
        # level = clip(log2_fp - log2(texel), 0, top) per pixel; only its range and, when two
        # levels blend, frac = clip(level - lo, 0, 1) = clip(log2_fp - log2(texel) - lo, 0, 1)
        c = math.log2(texel_m)
        level_min = min(max(float(log2_fp.min()) - c, 0.0), float(top))
        level_max = min(max(float(log2_fp.max()) - c, 0.0), float(top))
        if lo is None:
            lo = int(math.floor(level_min))
        hi = min(lo + 1, top)

        def warp(k: int, out: np.ndarray) -> None:
            s = texel_m * (1 << k)
            A = np.array([[s, 0.0, origin_xz[0] + 0.5 * s], [0.0, s, origin_xz[1] + 0.5 * s],
                          [0.0, 0.0, 1.0]])  # texel (i, j) -> ground (x, z)
            self._warp_level(levels[k], H_ground_to_px @ A, out)

        # beyond lo + 1 (near the horizon): level lo + 1
        if hi == lo or level_max - lo < 1e-3:
            warp(lo, dst)
            return
        if level_min - lo > 1.0 - 1e-3:
            warp(hi, dst)
            return
        frac = log2_fp - np.float32(c + lo)
        np.clip(frac, 0.0, 1.0, out=frac)
        warp(lo, dst)
        upper = np.empty_like(dst)
        warp(hi, upper)
        if dst.ndim == 2:
            upper -= dst
            upper *= frac
            dst += upper
        else:  # one pass: (dst (1 - frac) + upper frac) / (1 + 1e-5)
            cv2.blendLinear(dst, upper, 1.0 - frac, frac, dst=dst)

    def _tiled(self, tile: np.ndarray) -> np.ndarray:
        """The periodic ``tile`` repeated to at least ``2 n`` and 512 texels a side (cached)."""
        hit = self._tiled_cache.get(id(tile))
        if hit is not None and hit[0] is tile:
            return hit[1]
        n = tile.shape[0]
        reps = max(2, -(-_TILED_MIN_PX // n))
        big = np.tile(tile, (reps, reps) + (1,) * (tile.ndim - 2))
        self._tiled_cache[id(tile)] = (tile, big)
        return big

    def _warp_level(self, tile: np.ndarray, M: F64, out: np.ndarray) -> None:
        """``cv2.warpPerspective`` of the periodic ``tile`` by ``M`` (texel -> px of ``out``)
        with ``BORDER_WRAP``, in blocks: a block whose texel coordinates fit in a repeated copy
        of the tile (:meth:`_tiled`) once shifted by whole periods samples it without any
        wrapping (the values are the same, the border path of OpenCV costs ~2.5x); blocks that
        do not fit (near the horizon, or with pixels off the ground) warp the tile with wrap."""
        h, w = out.shape[:2]
        n = tile.shape[0]
        Minv = np.linalg.inv(M)  # px -> texel
        big = self._tiled(tile)
        limit = big.shape[0] - 2.0

        def block(bx: int, by: int, bw: int, bh: int) -> None:
            corners = np.array([[bx, by, 1.0], [bx + bw - 1, by, 1.0],
                                [bx, by + bh - 1, 1.0], [bx + bw - 1, by + bh - 1, 1.0]])
            q = corners @ Minv.T
            T = np.array([[1.0, 0.0, -bx], [0.0, 1.0, -by], [0.0, 0.0, 1.0]])
            dst = out[by:by + bh, bx:bx + bw]
            if np.all(q[:, 2] > 0.0):  # on the ground: the block maps to a convex quad
                ij = q[:, :2] / q[:, 2:3]
                lo_ij = np.floor(ij.min(axis=0) / n) * n
                span = float((ij.max(axis=0) - lo_ij).max())
                if span < limit:
                    S = np.array([[1.0, 0.0, lo_ij[0]], [0.0, 1.0, lo_ij[1]],
                                  [0.0, 0.0, 1.0]])  # texel of the copy -> texel
                    cv2.warpPerspective(big, T @ M @ S, (bw, bh), dst=dst,
                                        flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
                    return
                if span < 64.0 * limit and bh > _MIN_BLOCK_PX:  # split: smaller spans
                    hh = bh // 2
                    block(bx, by, bw, hh)
                    block(bx, by + hh, bw, bh - hh)
                    return
            cv2.warpPerspective(tile, T @ M, (bw, bh), dst=dst,
                                flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)

        for by in range(0, h, _BLOCK_PX):
            for bx in range(0, w, 2 * _BLOCK_PX):
                block(bx, by, min(2 * _BLOCK_PX, w - bx), min(_BLOCK_PX, h - by))

    # --- stage 1b: markings -----------------------------------------------------------------
    def _paint(self, img: np.ndarray, trans: np.ndarray, R: F64, p: F64, K_c: F64,
               band: _CanvasBand | None = None) -> None:
        """Every painted mark, anti-aliased at full resolution, hazed, worn; in place.

        Paint lies on the runway: in a pixel that the runway outline covers only in part (a
        side line's outer edge, bars at the runway start), the paint covers runway layer, not
        the pixel's grass/tarmac mix, so there the paint replaces the runway layer's value
        (``out = mix + alpha (paint - runway)``)."""
        opts, geo = self._options, self._geometry
        if opts.paint_contrast == 0.0:
            return
        marks = [m for m in self._marks if m.kind in opts.painted]
        projected = _project_polygons([self._mark_polys[id(m)] for m in marks], R, p, K_c,
                                      (geo.width, geo.height))
        bars, others = [], []
        for mark, uv in zip(marks, projected):
            if uv is not None:
                (bars if mark.kind is MarkKind.THRESHOLD_BAR else others).append(uv)
        paint = np.array(opts.paint_bgr, dtype=np.float32)
        air = np.array(opts.airlight_bgr, dtype=np.float32)
        H_ground = K_c @ np.column_stack([R.T[:, 0], R.T[:, 2], -R.T @ p])
        G = np.linalg.inv(H_ground)
        detG = float(np.linalg.det(G))
        for group in (bars, others):
            # the bars (what the marker detector measures) with exact edge coverage while their
            # boxes are small, the rest (and bars filling the image) supersampled
            cov = (raster.analytic_coverage(group, (geo.height, geo.width))
                   if group is bars and group else None)
            if cov is None:
                cov = raster.coverage(group, [1.0] * len(group), (geo.height, geo.width),
                                      max_supersampling=opts.max_supersampling)
            if cov is None:
                continue
            ys, xs = cov.slices
            alpha = cov.values * np.float32(opts.paint_contrast)
            if opts.paint_wear > 0.0:
                h, w = alpha.shape
                wear = np.zeros(alpha.shape, dtype=np.float32)
                log2_fp = self._tile_log2_footprint(G, detG, xs.start, ys.start, w, h)
                # the mip levels are chosen over the whole region (as one warp would), the
                # texture is warped only in the blocks that hold paint
                lo = self._mip_lo(self._textures.wear, TARMAC_TEXEL_M, log2_fp)
                bh_, bw_ = _BLOCK_PX, 2 * _BLOCK_PX
                for by in range(0, h, bh_):
                    for bx in range(0, w, bw_):
                        if not alpha[by:by + bh_, bx:bx + bw_].any():
                            continue
                        x0, y0 = xs.start + bx, ys.start + by
                        T = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
                        self._warp(self._textures.wear, TARMAC_TEXEL_M,
                                   log2_fp[by:by + bh_, bx:bx + bw_], T @ H_ground, (0.0, 0.0),
                                   wear[by:by + bh_, bx:bx + bw_], lo=lo)
                alpha *= 1.0 - np.float32(opts.paint_wear) * wear
            # blend only the painted pixels (a fraction of the region of interest)
            iy, ix = np.nonzero(alpha)
            if len(iy) == 0:
                continue
            a = alpha[iy, ix][:, None]
            gy, gx = iy + ys.start, ix + xs.start
            colour = np.broadcast_to(paint, (len(iy), 3))
            if trans.shape != (1, 1):  # transmission at background resolution (smooth)
                b = opts.background_scale
                t = trans[np.minimum(gy // b, trans.shape[0] - 1),
                          np.minimum(gx // b, trans.shape[1] - 1)][:, None]
                colour = colour * t + air * (1.0 - t)
            gain = (self._gain_canvas[gy, gx][:, None] if self._gain_canvas is not None
                    else self._scale)
            region = img[gy, gx].astype(np.float32)
            under = region
            if band is not None and len(band.lin):
                lin = gy * geo.width + gx
                pos = np.minimum(np.searchsorted(band.lin, lin), len(band.lin) - 1)
                hit = np.flatnonzero((band.lin[pos] == lin) & (band.a[pos] < 1.0))
                if len(hit):
                    under = region.copy()
                    under[hit] = band.runway[pos[hit]]
            region += (colour * gain - under) * a
            img[gy, gx] = np.clip(np.rint(region), 0, 255).astype(np.uint8)

    # --- stage 2: lens and shutter ----------------------------------------------------------
    def _lens_and_shutter(self, img: np.ndarray, flow_c) -> np.ndarray:
        geo, opts = self._geometry, self._options
        cam = self._camera.intrinsics
        line_s = opts.rolling_shutter_line_s
        if geo.map_x is None and line_s == 0.0:
            return img
        if line_s == 0.0 and geo.fixed_maps is not None:
            return cv2.remap(img, geo.fixed_maps[0], geo.fixed_maps[1],
                             interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if geo.map_x is None:
            ys, xs = np.mgrid[0:cam.height_px, 0:cam.width_px].astype(np.float32)
            map_x, map_y = xs, ys
        else:
            map_x, map_y = geo.map_x.copy(), geo.map_y.copy()
        if line_s > 0.0:
            # sample the flow on a coarse grid of canvas points, scale up (it is smooth)
            step = 16
            gy = np.arange(0, cam.height_px + step, step, dtype=np.float64)
            gx = np.arange(0, cam.width_px + step, step, dtype=np.float64)
            gyc = np.clip(gy, 0, cam.height_px - 1).astype(int)
            gxc = np.clip(gx, 0, cam.width_px - 1).astype(int)
            cu = map_x[np.ix_(gyc, gxc)].astype(np.float64)
            cv = map_y[np.ix_(gyc, gxc)].astype(np.float64)
            fu, fv = flow_c(cu, cv)
            tau = (gy[:, None] - 0.5 * (cam.height_px - 1)) * line_s
            du = cv2.resize((fu * tau).astype(np.float32), (len(gx) * step, len(gy) * step),
                            interpolation=cv2.INTER_LINEAR)
            dv = cv2.resize((fv * tau).astype(np.float32), (len(gx) * step, len(gy) * step),
                            interpolation=cv2.INTER_LINEAR)
            # grid node k sits at pixel k * step; resize puts it at step * (k + 0.5) - 0.5
            off = step // 2
            map_x -= du[off:off + cam.height_px, off:off + cam.width_px]
            map_y -= dv[off:off + cam.height_px, off:off + cam.width_px]
        return cv2.remap(img, map_x, map_y, interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)

    # --- stage 3: optics --------------------------------------------------------------------
    def _blur_vector_px(self, R: F64, p: F64, K_c: F64, flow_c, exposure_s: float) -> np.ndarray:
        """Image motion during the exposure, px: the flow at the marker when it is in front of
        the camera and inside the canvas, else at the image centre."""
        centre = self._corners_inR.reshape(-1, 3).mean(axis=0)
        c_C = R.T @ (centre - p)
        uv = None
        if c_C[2] > NEAR_M:
            q = K_c @ c_C
            q = q[:2] / q[2]
            if 0 <= q[0] < self._geometry.width and 0 <= q[1] < self._geometry.height:
                uv = q
        if uv is None:
            cam = self._camera.intrinsics
            uv = np.array([cam.cx_px - self._geometry.u0, cam.cy_px - self._geometry.v0])
        fu, fv = flow_c(np.array([uv[0]]), np.array([uv[1]]))
        return np.array([fu[0], fv[0]]) * exposure_s

    def _blur(self, img: np.ndarray, R: F64, p: F64, K_c: F64, flow_c,
              exposure_s: float) -> np.ndarray:
        opts = self._options
        if opts.defocus_sigma_px > 0.0:
            # the kernel reaches the pixel centres within 3 sigma (+ half a pixel of margin):
            # sigma 0.5 -> 3 x 3 (the next taps, 4 sigma out, weigh 3e-4)
            k = 2 * int(math.ceil(3.0 * opts.defocus_sigma_px - 0.5)) + 1
            img = cv2.GaussianBlur(img, (k, k), opts.defocus_sigma_px,
                                   borderType=cv2.BORDER_REPLICATE)
        if opts.motion_blur and exposure_s > 0.0:
            kernel = motion_kernel(self._blur_vector_px(R, p, K_c, flow_c, exposure_s))
            if kernel is not None:
                img = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        return img

    # --- stage 4: sensor --------------------------------------------------------------------
    def _sensor(self, img: np.ndarray, frame_id: int) -> np.ndarray:
        """Shot and read noise on the 8-bit image (DN, gain already applied while composing):
        ``var_DN = k DN + (k read_noise_e)^2`` with ``k = 255 gain / full_well_e`` DN per
        electron, one standard normal draw per pixel, added to the three channels.

        The draws are a window of a pool of ``2 h w`` standard normals drawn once per renderer
        seed (:func:`_noise_pool`); the window's start comes from ``(seed, frame_id)``, so a
        frame's noise is reproducible alone and differs from frame to frame (drawing fresh
        normals would cost as much as the rest of this stage).

        The image is an integer, so ``round(DN + n) = DN + round(n)``: the noise is rounded
        once per pixel to int8 (when its std is small enough that int8 cannot clip it), copied
        to the three channels and added with saturation on the image shifted to signed bytes
        (``DN ^ 0x80 = DN - 128``): 8-bit passes instead of float32 ones."""
        if not self._options.has_noise:
            return img
        grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        std = cv2.LUT(grey, self._noise_std_lut)  # float32 std per grey level
        h, w = grey.shape
        n = h * w
        pool = _noise_pool(n, self._seed)
        start = int(np.random.default_rng([self._seed, frame_id]).integers(0, len(pool) - n + 1))
        z = pool[start:start + n].reshape(h, w)
        if not self._noise_fits_int8:
            noise = cv2.multiply(z, std)
            # one pass: add, round and saturate to [0, 255]
            return cv2.add(img, cv2.merge([noise, noise, noise]), dtype=cv2.CV_8U)
        n8 = cv2.multiply(z, std, dtype=cv2.CV_8S)  # round(z std), saturated to int8
        n3 = cv2.cvtColor(n8.view(np.uint8), cv2.COLOR_GRAY2BGR).view(np.int8)
        signed = np.bitwise_xor(img, np.uint8(128)).view(np.int8)  # DN - 128
        cv2.add(signed, n3, dst=signed)  # saturates to [-128, 127] = DN in [0, 255]
        out = signed.view(np.uint8)
        np.bitwise_xor(out, np.uint8(128), out=out)
        return out

    # --- truth --------------------------------------------------------------------------------
    def _truth(self, R: F64, p: F64, omega_C: F64, v_C: F64, t_ns: int,
               frame_id: int) -> FrameTruth:
        cam = self._camera.intrinsics
        corners = self._corners_inR
        n = corners.shape[0]
        pts_C = (corners.reshape(-1, 3) - p) @ R
        und, in_front = cam.project_undistorted(pts_C)
        raw = self._raw_pixels(und, R, p, omega_C, v_C)
        visible = in_front & cam.in_image(raw)
        key_C = (self._key_inR - p) @ R
        key_und, key_front = cam.project_undistorted(key_C)
        d_C = R.T @ np.array([0.0, 0.0, 1.0])
        if d_C[2] > 1e-12:
            vp = cam.K @ (d_C / d_C[2])
            vp_und = vp[:2]
        else:  # the side lines' vanishing point is behind the camera
            vp_und = np.array([np.nan, np.nan])
        uv_key = np.vstack([key_und, vp_und[None, :]])
        uv_key_raw = self._raw_pixels(uv_key, R, p, omega_C, v_C)
        return FrameTruth(
            t_ns=t_ns, camera=self._camera.name, frame_id=frame_id, p_CinR_m=p,
            q_CtoR_wxyz=quat_wxyz_from_R(R), corners_px=und.reshape(n, 4, 2),
            corners_raw_px=raw.reshape(n, 4, 2), corners_visible=visible.reshape(n, 4),
            uv_key_px=uv_key,
            distance_to_threshold_m=float(self._runway.threshold_z_m - p[2]),
            runway_in_view=_runway_in_view(self._geometry, self._runway, R, p),
            uv_key_raw_px=uv_key_raw,
        )

    def _raw_pixels(self, und: np.ndarray, R: F64, p: F64, omega_C: F64, v_C: F64) -> np.ndarray:
        """Undistorted pixels (n, 2) of the exposure centre -> pixels of the delivered image
        (distortion, and the rolling-shutter shift of the row that sees them)."""
        cam = self._camera.intrinsics
        raw = cam.distort_pixels(und) if cam.has_distortion else und.copy()
        line_s = self._options.rolling_shutter_line_s
        if line_s > 0.0:
            K = cam.K
            ok = np.all(np.isfinite(und), axis=1)
            fu, fv = _flow_px_per_s(K, R, p, omega_C, v_C, und[ok, 0], und[ok, 1])
            q = und[ok]
            r = raw[ok]
            for _ in range(8):  # fixed point: the row's time shifts the point, which moves the row
                tau = (r[:, 1] - 0.5 * (cam.height_px - 1)) * line_s
                shifted = q + np.stack([fu, fv], axis=1) * tau[:, None]
                r = cam.distort_pixels(shifted) if cam.has_distortion else shifted
            raw[ok] = r
        return raw


def _fully_covered(cov: raster.Coverage | None, x0: int, y0: int, w: int, h: int) -> bool:
    """Whether coverage ``cov`` is 1 over the whole rectangle (x0, y0, w, h)."""
    if cov is None:
        return False
    ys, xs = cov.slices
    if x0 < xs.start or y0 < ys.start or x0 + w > xs.stop or y0 + h > ys.stop:
        return False
    return bool(cov.values[y0 - ys.start:y0 - ys.start + h,
                           x0 - xs.start:x0 - xs.start + w].min() >= 1.0)


@lru_cache(maxsize=2)
def _noise_pool(n_px: int, seed: int) -> np.ndarray:
    """``2 n_px`` float32 standard normals from ``seed`` (read-only; shared by the renderers
    of a seed and image size)."""
    pool = np.random.default_rng([seed, n_px, 0x6E6F697365]).standard_normal(
        2 * n_px, dtype=np.float32)
    pool.flags.writeable = False
    return pool


def motion_kernel(blur_px: np.ndarray) -> np.ndarray | None:
    """Normalised line kernel (anti-aliased) of the image motion ``blur_px`` (du, dv) during the
    exposure; None when shorter than 0.25 px."""
    length = float(np.hypot(*blur_px))
    if not math.isfinite(length) or length < 0.25:
        return None
    length = min(length, 200.0)
    half = int(math.ceil(0.5 * length)) + 1
    S = 8
    size = 2 * half + 1
    canvas = np.zeros((size * S, size * S), dtype=np.float32)
    d = np.asarray(blur_px, dtype=np.float64) / float(np.hypot(*blur_px)) * length
    c = (half + 0.5) * S - 0.5
    a = (c - 0.5 * d * S) * 16
    b = (c + 0.5 * d * S) * 16
    cv2.line(canvas, (int(round(a[0])), int(round(a[1]))), (int(round(b[0])), int(round(b[1]))),
             1.0, thickness=max(1, S // 2), lineType=cv2.LINE_AA, shift=4)
    k = cv2.resize(canvas, (size, size), interpolation=cv2.INTER_AREA)
    total = float(k.sum())
    return (k / total).astype(np.float32) if total > 0 else None


def _rect(x0: float, x1: float, z0: float, z1: float) -> np.ndarray:
    return np.array([[x0, 0.0, z0], [x1, 0.0, z0], [x1, 0.0, z1], [x0, 0.0, z1]])


# ------------------------------------------------------------------------------------------------
# Simulator hook
# ------------------------------------------------------------------------------------------------
class RenderHook:
    """``ImageHook`` rendering the exposures of the cameras it has a renderer for.

    Args:
        renderers: camera name -> :class:`Renderer`.
        every: render every ``every``-th frame of each camera (1: all), others give None.

    Attributes:
        truths: the :class:`FrameTruth` of every rendered frame, in rendering order.
        render_s: wall-clock seconds spent rendering and encoding.
    """

    def __init__(self, renderers: dict[str, Renderer], every: int = 1) -> None:
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be a positive integer, got {every!r}")
        self._renderers = dict(renderers)
        self._every = every
        self.truths: list[FrameTruth] = []
        self.render_s = 0.0

    def __call__(self, ctx: Any) -> CameraFrame | None:
        exp = ctx.exposure
        renderer = self._renderers.get(exp.camera)
        if renderer is None or exp.frame_id % self._every:
            return None
        t = time.perf_counter()
        frame = renderer.render(ctx.R_CtoR, ctx.p_CinR_m, ctx.omega_CinC_radps, ctx.v_CinR_mps,
                                exposure_s=exp.exposure_s, t_ns=exp.t_ns, frame_id=exp.frame_id)
        record = frame.camera_frame(exp.exposure_s)
        self.render_s += time.perf_counter() - t
        self.truths.append(frame.truth)
        return record
