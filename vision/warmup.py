"""A synthetic view of a marker, to warm the detector up before the first real frame.

The detector's first call loads its code and compiled kernels (``vision.kernels``); the camera
worker therefore runs one detection before the capture starts. On a black frame only stages
1-2 run (no edges, "no bar candidates"), so the late stages' first call would still land on the
first real frame. :func:`synthetic_view` draws the marker as a camera on the glide path sees it
— white bars on a dark runway over lighter ground, with the renderer's exact area coverage of
the edges (``datasets.render.raster.coverage``), the camera's lens distortion and a little
noise — so every stage runs, and its pose is known:
``tests/test_vision_warmup.py`` checks the detector recovers it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from datasets.camera import Camera
from datasets.render.raster import coverage
from datasets.runway import Marker

#: the ``fill`` of the views a warm-up tries in turn, until one is detected (0.15: 289 m on the
#: narrow camera, 144 m on the wide one with the septfonds marker)
WARM_UP_FILLS = (0.15, 0.1, 0.2)
#: points per polygon side, so the distorted sides are drawn curved
_SIDE_POINTS = 16


@dataclass(frozen=True)
class SyntheticView:
    """The image and the camera pose it was drawn from.

    Attributes:
        image: grayscale, uint8, the camera's size.
        R_CtoR: camera to runway frame rotation.
        p_CinR_m: camera position in R, m (``-Y_R`` is the height, ``-Z_R`` the distance).
    """

    image: np.ndarray
    R_CtoR: np.ndarray
    p_CinR_m: np.ndarray


def glide_path_pose(distance_m: float, glide_deg: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """``(R_CtoR, p_CinR_m)`` of a camera on the runway's centre line ``distance_m`` before the
    threshold on a ``glide_deg`` path, looking along the runway and pitched down by the path
    angle (optical axis through the threshold's centre)."""
    g = math.radians(glide_deg)
    s, c = math.sin(g), math.cos(g)
    # columns: the camera's x (right), y (down), z (forward) axes in R (X right, Y down, Z along)
    R_CtoR = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    p_CinR_m = np.array([0.0, -distance_m * math.tan(g), -distance_m])
    return R_CtoR, p_CinR_m


def synthetic_view(camera: Camera, marker: Marker, *, fill: float = 0.4, glide_deg: float = 3.0,
                   noise_sigma: float = 2.0, seed: int = 0) -> SyntheticView:
    """Draw ``marker`` as seen from the glide path, at the distance where its bars span
    ``fill`` of the image width.

    Raises:
        ValueError: ``fill`` outside (0, 1], a negative ``noise_sigma``.
    """
    if not 0.0 < fill <= 1.0:
        raise ValueError(f"synthetic_view: fill must be in (0, 1], got {fill}")
    if not noise_sigma >= 0.0:
        raise ValueError(f"synthetic_view: noise_sigma must be >= 0, got {noise_sigma}")
    i = camera.intrinsics
    w_px, h_px = int(i.width_px), int(i.height_px)
    span_m = marker.bars[-1].x_right_m - marker.bars[0].x_left_m
    # the bars' near edge is at depth distance / cos(glide) along the optical axis
    distance_m = i.fx_px * span_m / (fill * w_px) * math.cos(math.radians(glide_deg))
    R_CtoR, p_CinR_m = glide_path_pose(distance_m, glide_deg)

    image = np.full((h_px, w_px), 120.0, np.float32)  # ground
    half = 0.5 * marker.runway_width_m
    runway = np.array([[-half, 0.0, 0.0], [half, 0.0, 0.0], [half, 0.0, 20.0 * distance_m],
                       [-half, 0.0, 20.0 * distance_m]])
    _paint(image, camera, R_CtoR, p_CinR_m, [runway], 60.0)
    _paint(image, camera, R_CtoR, p_CinR_m, [bar.corners_inR_m() for bar in marker.bars], 230.0)
    if noise_sigma > 0.0:
        noise = np.random.default_rng(seed).normal(0.0, noise_sigma, image.shape)
        image = image + noise
    return SyntheticView(np.clip(np.round(image), 0, 255).astype(np.uint8), R_CtoR, p_CinR_m)


def _paint(image: np.ndarray, camera: Camera, R_CtoR: np.ndarray, p_CinR_m: np.ndarray,
           polygons_inR_m: list[np.ndarray], value: float) -> None:
    """Paint planar polygons of R (their sides sampled, so distortion bends them) with
    ``value``, blended by their pixel coverage."""
    t = np.linspace(0.0, 1.0, _SIDE_POINTS, endpoint=False)[:, None]
    polys = []
    for corners in polygons_inR_m:
        pts = np.concatenate([a + t * (b - a) for a, b in zip(corners, np.roll(corners, -1, 0))])
        uv, in_front = camera.project_world(pts, R_CtoR, p_CinR_m)
        if np.all(in_front) and np.all(np.isfinite(uv)):
            polys.append(uv)
    cov = coverage(polys, [1.0] * len(polys), image.shape)
    if cov is not None:
        region = image[cov.slices]
        region += cov.values * (np.float32(value) - region)
