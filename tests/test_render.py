"""The image renderer: truth against the projection model, degradations one at a time, frames
without the runway, the simulator hook and the command line."""
from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from datasets.camera import Camera, CameraIntrinsics, camera_to_toml, load_camera
from datasets.frames import R_from_quat_wxyz
from datasets.records import CameraFrame, FrameTruth, VisionFix
from datasets.render import (
    ImageEncoding,
    RenderedFrame,
    Renderer,
    RenderOptions,
    RenderOptionsError,
    RenderPreset,
    camera_pose_on_approach,
    motion_kernel,
    runway_free_poses,
)
from datasets.render.raster import coverage
from datasets.runway import MarkKind, load_runway

RUNWAY = load_runway("septfonds")
#: small camera so tests stay fast: 640 x 480, 34 deg horizontal field of view
CAM = Camera("test", CameraIntrinsics(640, 480, 1050.0, 1050.0, 319.5, 239.5))
#: flat scene: no texture, no decals, no degradation, PNG (markings on plain tarmac)
FLAT = RenderOptions.preset(
    "clean", tarmac_texture_contrast=0.0, grass_texture_contrast=0.0, repair_patches=0,
    tyre_marks=False,
)
#: the flat scene with only the threshold bars painted (isolates them for centroids)
BARS = replace(FLAT, painted={MarkKind.THRESHOLD_BAR})


def look_at_bars(distance_m: float, height_m: float, lateral_m: float = 0.0, roll_deg: float = 0.0):
    """Pose looking at the middle of the bars."""
    pitch = -math.degrees(math.atan2(height_m, distance_m + 7.0))
    yaw = math.degrees(math.atan2(-lateral_m, distance_m + 7.0))
    return camera_pose_on_approach(distance_m, height_m, lateral_m, yaw, pitch, roll_deg)


def paint_only(renderer_opts: RenderOptions, camera: Camera, R, p) -> tuple[np.ndarray, FrameTruth]:
    """(grey difference image with - without paint, truth) on the flat scene."""
    with_paint = Renderer(camera, RUNWAY, renderer_opts).render(R, p)
    without = Renderer(camera, RUNWAY, replace(renderer_opts, paint_contrast=0.0)).render(R, p)
    diff = (cv2.cvtColor(with_paint.image, cv2.COLOR_BGR2GRAY).astype(float)
            - cv2.cvtColor(without.image, cv2.COLOR_BGR2GRAY).astype(float))
    return diff, with_paint.truth


def quad_centroid(q: np.ndarray) -> np.ndarray:
    """Area centroid of a polygon (K, 2)."""
    x, y = q[:, 0], q[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = cross.sum() / 2
    return np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6 * a)


def weighted_centroid(img: np.ndarray, quad: np.ndarray, margin: int = 2) -> np.ndarray:
    x0 = int(math.floor(quad[:, 0].min())) - margin
    x1 = int(math.ceil(quad[:, 0].max())) + margin + 1
    y0 = int(math.floor(quad[:, 1].min())) - margin
    y1 = int(math.ceil(quad[:, 1].max())) + margin + 1
    w = img[y0:y1, x0:x1]
    ys, xs = np.mgrid[y0:y1, x0:x1]
    return np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum()


# ------------------------------------------------------------------------------------------------
# Geometry: truth against the projection model, and the image against the truth
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("distance_m, height_m, lateral_m, roll_deg", [
    (300.0, 16.0, 0.0, 0.0), (600.0, 32.0, 0.0, 0.0), (250.0, 14.0, 6.0, 8.0),
])
def test_bar_centroids_match_projected_corners(distance_m, height_m, lateral_m, roll_deg):
    """Intensity-weighted centroid of every rendered bar (paint minus no paint, so only the
    marks remain) = area centroid of the quad of its truth corners, within 0.1 px; bars 1-3 px
    wide at 600 m included."""
    R, p = look_at_bars(distance_m, height_m, lateral_m, roll_deg)
    diff, truth = paint_only(BARS, CAM, R, p)
    assert truth.runway_in_view and truth.corners_visible.all()
    widths = np.linalg.norm(truth.corners_px[:, 1] - truth.corners_px[:, 0], axis=1)
    if distance_m == 600.0:
        assert 1.0 < widths.min() and widths.max() < 3.5  # the hard case of the issue
    for quad in truth.corners_px:
        err = np.linalg.norm(weighted_centroid(diff, quad) - quad_centroid(quad))
        assert err < 0.1, (quad, err)
    # partial coverage, not 0/1: the total paint equals the bars' projected area
    def quad_area(q):
        d1, d2 = q[2] - q[0], q[3] - q[1]
        return 0.5 * abs(d1[0] * d2[1] - d1[1] * d2[0])

    area = sum(quad_area(q) for q in truth.corners_px)
    contrast = 255.0 * (np.mean(BARS.paint_bgr) - np.mean(BARS.tarmac_bgr))
    mask = np.zeros_like(diff, dtype=np.uint8)
    for q in truth.corners_px:
        cv2.fillConvexPoly(mask, np.round(q).astype(np.int32), 1)
    mask = cv2.dilate(mask, np.ones((5, 5), np.uint8)).astype(bool)
    assert diff[mask].sum() / contrast == pytest.approx(area, rel=0.03)


def test_bar_edges_lie_on_the_projected_edges():
    """Near frame: along image rows through every bar, the edge positions measured from the
    paint coverage lie on the projected left and right bar edges within 0.1 px (8-bit images).
    Edge position
    from the coverage sum over a window across the edge: for a straight edge the row's covered
    length in the window is exact (``u_edge = b + 1/2 - sum(cov[a..b])`` for a rising edge),
    also for the slanted edges of perspective."""
    R, p = look_at_bars(80.0, 9.0)
    diff, truth = paint_only(BARS, CAM, R, p)
    contrast = 255.0 * (np.mean(BARS.paint_bgr) - np.mean(BARS.tarmac_bgr))
    cov = diff / contrast
    checked = 0
    for quad in truth.corners_px:
        nl, nr, fr, fl = quad
        assert np.linalg.norm(nr - nl) > 12  # wide enough for separate edge windows
        for frac in (0.3, 0.5, 0.7):
            v = int(round(nl[1] + frac * (fl[1] - nl[1])))
            u_left = nl[0] + (v - nl[1]) / (fl[1] - nl[1]) * (fl[0] - nl[0])
            u_right = nr[0] + (v - nr[1]) / (fr[1] - nr[1]) * (fr[0] - nr[0])
            a, b = int(u_left) - 3, int(u_left) + 3
            assert cov[v, a] < 0.01 and cov[v, b] > 0.99
            measured_left = b + 0.5 - cov[v, a:b + 1].sum()
            a, b = int(u_right) - 3, int(u_right) + 3
            assert cov[v, a] > 0.99 and cov[v, b] < 0.01
            measured_right = a - 0.5 + cov[v, a:b + 1].sum()
            assert measured_left == pytest.approx(u_left, abs=0.1)
            assert measured_right == pytest.approx(u_right, abs=0.1)
            checked += 1
    assert checked == 3 * len(truth.corners_px)


#: flat grass and a dark flat runway (they differ by ~80 grey levels), only the bars painted
GRASS_EDGES = replace(BARS, tarmac_bgr=(0.05, 0.05, 0.05))


def _edge_from_profile(profile: np.ndarray, inner: float, outer: float) -> float:
    """Sub-pixel edge position (index units) in a profile that starts inside (level ``inner``)
    and ends outside (``outer``): the coverage sum, exact for a straight edge whose partial
    pixels lie inside the profile."""
    cov = (profile - outer) / (inner - outer)
    return -0.5 + float(cov.sum())


@pytest.mark.parametrize("distance_m, height_m, lateral_m, roll_deg", [
    (60.0, 19.0, 0.0, 0.0), (100.0, 21.0, 0.0, 0.0), (150.0, 24.0, 0.0, 0.0),
    (90.0, 20.0, 4.0, 3.0), (130.0, 23.0, -3.0, -2.0),
])
def test_edges_against_the_grass_lie_on_the_projected_edges(distance_m, height_m, lateral_m,
                                                            roll_deg):
    """Septfonds has its bars at the runway start: grass lies right below their near edges and
    along the runway sides. On flat grass and a dark flat runway (8-bit, no blur or noise), along
    image columns across every bar's near edge (paint to grass) and along rows across both
    runway sides (tarmac to grass) the edge measured from the coverage sum lies on the projected
    edge: each within 0.06 px (the flat grass still varies by a grey level: ~0.04 px), mean
    within 0.02 px (the renderer before the full-resolution
    grass/tarmac band put the edge 0.1 px off, mixing tarmac into the grass below the bars)."""
    R, p = look_at_bars(distance_m, height_m, lateral_m, roll_deg)
    frame = Renderer(CAM, RUNWAY, GRASS_EDGES).render(R, p)
    grey = cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY).astype(float)
    truth = frame.truth
    assert truth.corners_visible.all()
    errors = []
    for nl, nr, fr, fl in truth.corners_px:
        assert fl[1] < nl[1] - 8  # tall enough for a profile clear of the far edge
        for frac in np.linspace(0.35, 0.65, 4):  # columns away from the slanted side edges
            u = int(round(nl[0] + frac * (nr[0] - nl[0])))
            v_true = nl[1] + (u - nl[0]) / (nr[0] - nl[0]) * (nr[1] - nl[1])
            a, b = int(round(v_true)) - 2, int(round(v_true)) + 3  # a: paint, b: grass
            col = grey[:, u]
            assert col[a - 1] - col[b + 2] > 80  # paint against grass
            errors.append(a + _edge_from_profile(col[a:b + 1], col[a - 1], col[b + 2]) - v_true)
    # runway sides (no side line painted), rows between the bars' far edge and the horizon; the
    # profile spans the pixels a slanted edge covers in part, plus one on each side
    left, right, vp = truth.uv_key_px  # runway corners at the threshold, vanishing point
    far_v = float(truth.corners_px[:, 2:, 1].max())
    for v in np.linspace(far_v - 3, 0.5 * (far_v + vp[1]), 6).round().astype(int):
        for corner, inner_dir in ((left, +1), (right, -1)):
            slope = (vp[0] - corner[0]) / (vp[1] - corner[1])  # du / dv of the edge
            u_true = corner[0] + (v - corner[1]) * slope
            half = int(math.ceil(0.5 * (1.0 + abs(slope)) + 0.5)) + 1
            row = grey[v]
            uc = int(round(u_true))
            lo, hi = uc - half, uc + half  # profile row[lo..hi]
            out_level = lambda i: 0.5 * (row[i] + row[i + (1 if i > uc else -1)])
            if inner_dir > 0:  # left side: grass | tarmac; read from the tarmac outwards
                prof = row[lo:hi + 1][::-1]
                errors.append(hi - _edge_from_profile(prof, row[hi + 1], out_level(lo - 1))
                              - u_true)
            else:
                prof = row[lo:hi + 1]
                errors.append(lo + _edge_from_profile(prof, row[lo - 1], out_level(hi + 1))
                              - u_true)
            assert abs(row[lo - 1] - row[hi + 1]) > 60  # grass against tarmac
    errors = np.array(errors)
    assert np.abs(errors).max() < 0.06, errors.round(3)
    assert abs(errors.mean()) < 0.02, errors.round(3)


def test_truth_against_the_camera_model():
    R, p = look_at_bars(300.0, 16.0, 3.0, 5.0)
    truth = Renderer(CAM, RUNWAY, FLAT).render(R, p, t_ns=123, frame_id=4).truth
    pts_C = (RUNWAY.marker.corners_inR_m().reshape(-1, 3) - p) @ R
    uv, _ = CAM.intrinsics.project_undistorted(pts_C)
    np.testing.assert_allclose(truth.corners_px.reshape(-1, 2), uv, atol=1e-9)
    np.testing.assert_allclose(truth.corners_raw_px, truth.corners_px, atol=1e-9)  # no distortion
    key, _ = CAM.intrinsics.project_undistorted((RUNWAY.marker.key_points_inR_m() - p) @ R)
    np.testing.assert_allclose(truth.uv_key_px[:2], key, atol=1e-9)
    d = R.T @ [0.0, 0.0, 1.0]
    np.testing.assert_allclose(truth.uv_key_px[2], (CAM.intrinsics.K @ (d / d[2]))[:2], atol=1e-9)
    np.testing.assert_allclose(R_from_quat_wxyz(truth.q_CtoR_wxyz), R, atol=1e-12)
    assert (truth.t_ns, truth.frame_id, truth.camera) == (123, 4, "test")
    assert truth.distance_to_threshold_m == pytest.approx(300.0 - RUNWAY.marker_setback_m)


def test_corner_visibility_flags():
    """Near and off to the side: some bars leave the image; the flags say which corners."""
    R, p = camera_pose_on_approach(40.0, 6.0, 0.0, 12.0, -8.0, 0.0)
    truth = Renderer(CAM, RUNWAY, FLAT).render(R, p).truth
    inside = CAM.intrinsics.in_image(truth.corners_raw_px)
    np.testing.assert_array_equal(truth.corners_visible, inside)
    assert truth.corners_visible.any() and not truth.corners_visible.all()


DIST_CAM = Camera("dist", CameraIntrinsics(400, 300, 520.0, 520.0, 199.5, 149.5, k1=-0.18, k2=0.03))


def test_distortion_applied_matches_the_camera_model():
    """Distorted camera: truth raw corners = ``distort_pixels`` of the undistorted ones, and the
    rendered bars sit where ``distort_pixels`` puts the undistorted render's bars."""
    pin = Camera("pin", replace(DIST_CAM.intrinsics, k1=0.0, k2=0.0))
    R, p = camera_pose_on_approach(120.0, 9.0, 2.0, 7.0, -6.0, 4.0)
    diff_d, truth_d = paint_only(BARS, DIST_CAM, R, p)
    diff_u, truth_u = paint_only(BARS, pin, R, p)
    np.testing.assert_allclose(truth_d.corners_px, truth_u.corners_px, atol=1e-9)
    np.testing.assert_allclose(truth_d.corners_raw_px,
                               DIST_CAM.intrinsics.distort_pixels(truth_d.corners_px), atol=1e-9)
    assert np.abs(truth_d.corners_raw_px - truth_d.corners_px).max() > 1.0  # distortion matters
    for q_und, q_raw in zip(truth_u.corners_px, truth_d.corners_raw_px):
        c_und = weighted_centroid(diff_u, q_und)
        expected = DIST_CAM.intrinsics.distort_pixels(c_und)
        assert np.linalg.norm(weighted_centroid(diff_d, q_raw) - expected) < 0.15


# ------------------------------------------------------------------------------------------------
# Anti-aliased rasteriser
# ------------------------------------------------------------------------------------------------
def test_exact_edge_coverage_matches_the_pixel_area_inside():
    """``raster.polygon_coverage_at``: per pixel, the area of the pixel square inside a convex
    polygon (either orientation): the coverages sum to the polygon's area (to 1e-3), and a pixel
    that one edge crosses matches a 64 x 64 point sampling of it (within its 1/64 resolution)."""
    from datasets.render.raster import analytic_coverage, polygon_coverage_at

    rng = np.random.default_rng(3)
    g = (np.arange(64) + 0.5) / 64 - 0.5
    for k in range(12):
        pts = rng.uniform(6.0, 26.0, (6, 2))
        poly = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
        poly = poly[::-1] if k % 2 else poly
        e = np.roll(poly, -1, 0) - poly
        area = 0.5 * abs(np.sum(e[:, 1] * poly[:, 0] - e[:, 0] * poly[:, 1]))
        yy, xx = np.mgrid[0:32, 0:32]
        cov = polygon_coverage_at(poly, xx, yy)
        assert cov.sum() == pytest.approx(area, rel=1e-3)
        box = analytic_coverage([poly], (32, 32))
        assert box.values.sum() == pytest.approx(area, rel=1e-3)
        # pixels crossed by exactly one edge (no other edge within 0.75 px): point sampling
        nrm = np.stack([-e[:, 1], e[:, 0]], 1) / np.hypot(e[:, 0], e[:, 1])[:, None]
        nrm *= np.sign(np.einsum("kl,kl->k", poly.mean(axis=0) - poly, nrm))[:, None]  # inward
        centres = np.stack([xx, yy], -1).astype(float)
        dist = np.einsum("ijkl,kl->ijk", centres[..., None, :] - poly, nrm)
        one = (np.sum(np.abs(dist) < 0.75, axis=-1) == 1) & (cov > 0) & (cov < 1)
        iy, ix = np.nonzero(one)
        assert len(iy) > 8
        gx, gy = np.meshgrid(g, g)
        sx = ix[:, None] + gx.ravel()[None, :]
        sy = iy[:, None] + gy.ravel()[None, :]
        inside = np.ones(sx.shape, dtype=bool)
        for (px, py), (nx, ny) in zip(poly, nrm):
            inside &= (sx - px) * nx + (sy - py) * ny >= 0.0
        assert np.abs(inside.mean(axis=1) - cov[iy, ix]).max() < 1.0 / 64 + 1e-9


def test_coverage_is_an_unbiased_area_fraction():
    rng = np.random.default_rng(3)
    errs = []
    for _ in range(60):
        c = rng.uniform(10, 20, 2)
        a = rng.uniform(0, np.pi)
        w, h = rng.uniform(1.0, 4.0, 2)
        Rm = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        q = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2 @ Rm.T + c
        cov = coverage([q[::-1] if rng.random() < 0.5 else q], [1.0], (32, 32), max_supersampling=8)
        assert cov.supersampling == 8
        errs.append(cov.values.sum() / (w * h) - 1.0)
    assert abs(np.mean(errs)) < 0.01 and np.max(np.abs(errs)) < 0.08


# ------------------------------------------------------------------------------------------------
# Degradations: each changes what it should and nothing else
# ------------------------------------------------------------------------------------------------
POSE_300 = look_at_bars(300.0, 16.0)


def render(opts: RenderOptions, pose=POSE_300, **kw) -> RenderedFrame:
    return Renderer(CAM, RUNWAY, opts, seed=2).render(*pose, **kw)


def test_noise_has_the_configured_std_and_changes_nothing_else():
    clean = RenderOptions.preset("clean")
    noisy = replace(clean, shot_noise=True, read_noise_e=20.0, full_well_e=2000.0)
    a = render(clean).image.astype(float)
    b = render(noisy).image.astype(float)
    grey = cv2.cvtColor(a.astype(np.float32), cv2.COLOR_BGR2GRAY)
    k = 255.0 / noisy.full_well_e
    std_model = np.sqrt(k * grey + (k * noisy.read_noise_e) ** 2)
    z = (b - a) / std_model[..., None]
    assert z.mean() == pytest.approx(0.0, abs=0.02)
    assert z.std() == pytest.approx(1.0, rel=0.04)  # quantisation adds 1/12 DN^2
    # same frame id: same noise; next frame: different noise, same scene
    again = Renderer(CAM, RUNWAY, noisy, seed=2).render(*POSE_300).image
    np.testing.assert_array_equal(again, b.astype(np.uint8))
    other = Renderer(CAM, RUNWAY, noisy, seed=2).render(*POSE_300, frame_id=1).image
    assert not np.array_equal(other, again)
    assert np.abs(other.astype(float) - a).mean() < 4.0
    assert render(clean).truth == render(noisy).truth


def test_jpeg_artefacts_grow_as_quality_drops_and_png_is_lossless():
    frame = render(RenderOptions.preset("clean"))
    png = cv2.imdecode(np.frombuffer(frame.encode(), np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(png, frame.image)
    errs = []
    for q in (95, 60, 20):
        f = replace(frame, encoding=ImageEncoding.JPEG, jpeg_quality=q)
        data = f.encode()
        assert data[:2] == b"\xff\xd8"
        dec = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        errs.append(float(np.sqrt(np.mean((dec.astype(float) - frame.image) ** 2))))
    assert 0.0 < errs[0] < errs[1] < errs[2]


def edge_variance(cov_row: np.ndarray) -> float:
    """Variance of the derivative of a rising edge profile (the blur's second moment)."""
    d = np.diff(cov_row)
    d = np.clip(d, 0, None)
    x = np.arange(len(d))
    m = (d * x).sum() / d.sum()
    return float((d * (x - m) ** 2).sum() / d.sum())


def row_edge(truth: FrameTruth, bar: int, frac: float = 0.5) -> tuple[int, float, float]:
    """(row, u of the bar's left edge on it, edge slope du/dv)."""
    nl, nr, fr, fl = truth.corners_px[bar]
    v = int(round(nl[1] + frac * (fl[1] - nl[1])))
    slope = (fl[0] - nl[0]) / (fl[1] - nl[1])
    return v, nl[0] + (v - nl[1]) * slope, slope


def test_defocus_widens_edges_by_its_sigma():
    """A Gaussian of std sigma adds sigma^2 (1 + slope^2) to the variance of a row's edge
    profile (the row crosses the edge obliquely), and keeps the total paint."""
    pose = look_at_bars(60.0, 7.0)
    sharp, truth = paint_only(BARS, CAM, *pose)
    blurred, _ = paint_only(replace(BARS, defocus_sigma_px=2.0), CAM, *pose)
    v, u0, slope = row_edge(truth, 3)
    seg = slice(int(u0) - 9, int(u0) + 10)
    grow = edge_variance(blurred[v, seg]) - edge_variance(sharp[v, seg])
    assert grow == pytest.approx(4.0 * (1.0 + slope**2), rel=0.1)
    assert blurred.sum() == pytest.approx(sharp.sum(), rel=0.01)  # blur keeps the paint


def test_motion_blur_follows_the_angular_rate_and_the_exposure():
    """Yaw rate w about y_C moves the image by fx w per second: over an exposure of 6 px the
    horizontal edge profile widens by L^2 / 12; vertical profiles (rows) are untouched."""
    pose = look_at_bars(60.0, 7.0)
    opts = replace(FLAT, motion_blur=True)
    omega = [0.0, 6.0 / CAM.intrinsics.fx_px / 0.01, 0.0]  # 6 px over 10 ms
    still = Renderer(CAM, RUNWAY, opts).render(*pose, exposure_s=0.01)
    moving = Renderer(CAM, RUNWAY, opts).render(*pose, omega_CinC_radps=omega, exposure_s=0.01)
    short = Renderer(CAM, RUNWAY, opts).render(*pose, omega_CinC_radps=omega, exposure_s=0.0)
    np.testing.assert_array_equal(short.image, still.image)  # no exposure time: no blur
    g_still = cv2.cvtColor(still.image, cv2.COLOR_BGR2GRAY).astype(float)
    g_move = cv2.cvtColor(moving.image, cv2.COLOR_BGR2GRAY).astype(float)
    v, u0, _ = row_edge(still.truth, 3)
    seg = slice(int(u0) - 9, int(u0) + 10)
    grow = edge_variance(g_move[v, seg]) - edge_variance(g_still[v, seg])
    assert grow == pytest.approx(36.0 / 12.0, rel=0.25)
    k = motion_kernel(np.array([6.0, 0.0]))
    assert k.sum() == pytest.approx(1.0) and k.shape[0] == k.shape[1]
    rows = np.nonzero(k.sum(axis=1) > 1e-3)[0]
    assert len(rows) <= 2  # a horizontal line kernel
    assert motion_kernel(np.array([0.1, 0.1])) is None


def bar_contrast(image: np.ndarray, truth: FrameTruth) -> float:
    """Mean grey of the bar interiors minus the tarmac just before the bars."""
    g = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(float)
    vals = []
    for q in truth.corners_px:
        c = quad_centroid(q)
        vals.append(g[int(round(c[1])), int(round(c[0]))])
    before = truth.corners_px[:, 0].mean(axis=0) + [0.0, 4.0]
    return float(np.mean(vals) - g[int(round(before[1])), int(round(before[0]))])


def test_haze_lowers_contrast_as_exp_minus_beta_distance():
    beta_per_km = 2.0
    ratios = []
    for d in (150.0, 400.0):
        pose = look_at_bars(d, d * 0.06)
        clear = render(FLAT, pose)
        hazy = render(replace(FLAT, haze_extinction_per_km=beta_per_km), pose)
        # the bars' distance from the camera
        dist = np.linalg.norm(RUNWAY.marker.corners_inR_m().reshape(-1, 3).mean(0) - pose[1])
        ratio = bar_contrast(hazy.image, hazy.truth) / bar_contrast(clear.image, clear.truth)
        assert ratio == pytest.approx(math.exp(-beta_per_km / 1000 * dist), abs=0.03)
        ratios.append(ratio)
        assert hazy.truth == clear.truth
    assert ratios[1] < ratios[0]


def test_vignetting_exposure_and_gain():
    clean = RenderOptions.preset("clean")
    a = render(clean).image.astype(float)
    v = render(replace(clean, vignetting=0.4)).image.astype(float)
    assert v[240, 320] == pytest.approx(a[240, 320], abs=1.0)
    corner_gain = v[1:4, 1:4].mean() / a[1:4, 1:4].mean()
    assert corner_gain == pytest.approx(0.6, abs=0.02)
    dark = render(replace(clean, exposure_ev=-1.0)).image.astype(float)
    # 8-bit rounding happens twice (background, then paint and resampling): <= 1.5 DN
    np.testing.assert_allclose(dark, a / 2, atol=1.5)
    assert np.abs(dark - a / 2).mean() < 0.3
    same = render(replace(clean, exposure_ev=-1.0, gain=2.0)).image.astype(float)
    np.testing.assert_allclose(same, a, atol=1.5)
    assert np.abs(same - a).mean() < 0.1


def test_rolling_shutter_moves_rows_as_the_truth_says():
    """With a yaw rate and a line time, lower rows are exposed later and shifted; the raw
    truth corners follow the rendered bars."""
    pose = camera_pose_on_approach(120.0, 20.0, 0.0, 0.0, -4.0, 0.0)  # bars ~100 rows low
    omega = [0.0, 0.5, 0.0]
    opts = replace(BARS, rolling_shutter_line_s=5e-5)
    diff_rs = None
    frames = []
    for o in (opts, replace(opts, paint_contrast=0.0)):
        frames.append(Renderer(CAM, RUNWAY, o).render(*pose, omega_CinC_radps=omega))
    diff_rs = (cv2.cvtColor(frames[0].image, cv2.COLOR_BGR2GRAY).astype(float)
               - cv2.cvtColor(frames[1].image, cv2.COLOR_BGR2GRAY).astype(float))
    truth = frames[0].truth
    shift = truth.corners_raw_px - truth.corners_px
    assert np.abs(shift[..., 0]).max() > 1.0  # the rows of the bars moved
    for q in truth.corners_raw_px:
        assert np.linalg.norm(weighted_centroid(diff_rs, q) - quad_centroid(q)) < 0.2


def test_presets_differ_as_documented():
    clean = RenderOptions.preset(RenderPreset.CLEAN)
    assert not clean.has_noise and clean.encoding is ImageEncoding.PNG
    assert RenderOptions.preset("default") == RenderOptions()
    poor = RenderOptions.preset("poor-contrast")
    assert poor.paint_contrast < RenderOptions().paint_contrast
    assert poor.encoding is ImageEncoding.JPEG and poor.jpeg_quality < RenderOptions().jpeg_quality
    good = render(RenderOptions.preset("clean"))
    bad = render(poor)
    assert bar_contrast(bad.image, bad.truth) < 0.5 * bar_contrast(good.image, good.truth)


# ------------------------------------------------------------------------------------------------
# Frames without the runway
# ------------------------------------------------------------------------------------------------
def test_runway_free_frames_have_no_marking_pixels():
    poses = runway_free_poses(CAM, RUNWAY, 4, seed=5)
    assert len(poses) == 4
    for R, p in poses:
        with_paint = Renderer(CAM, RUNWAY, FLAT).render(R, p)
        no_paint = Renderer(CAM, RUNWAY, replace(FLAT, paint_contrast=0.0)).render(R, p)
        np.testing.assert_array_equal(with_paint.image, no_paint.image)
        assert not with_paint.truth.runway_in_view
        assert not with_paint.truth.corners_visible.any()
    # and the check is not vacuous: from the approach the paint shows
    R, p = POSE_300
    unpainted = Renderer(CAM, RUNWAY, replace(FLAT, paint_contrast=0.0)).render(R, p).image
    assert not np.array_equal(Renderer(CAM, RUNWAY, FLAT).render(R, p).image, unpainted)


def test_runway_in_view_flag():
    R, p = camera_pose_on_approach(300.0, 16.0, 0.0, 0.0, -3.0, 0.0)
    assert Renderer(CAM, RUNWAY, FLAT).render(R, p).truth.runway_in_view
    R_away, p_away = camera_pose_on_approach(300.0, 16.0, 0.0, 90.0, -3.0, 0.0)
    t = Renderer(CAM, RUNWAY, FLAT).render(R_away, p_away).truth
    assert not t.runway_in_view
    assert np.isnan(t.uv_key_px[2]).all()  # the side lines' vanishing point is at infinity
    up = camera_pose_on_approach(300.0, 16.0, 0.0, 0.0, 40.0, 0.0)  # sky only
    assert not Renderer(CAM, RUNWAY, FLAT).render(*up).truth.runway_in_view


# ------------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("R, p, match", [
    (np.eye(3), [0.0, np.nan, -300.0], "finite"),
    (np.full((3, 3), np.nan), [0.0, -10.0, -300.0], "finite"),
    (np.eye(3), [0.0, 5.0, -300.0], "above the runway"),
    (np.eye(3), [0.0, 0.0, -300.0], "above the runway"),
    (2 * np.eye(3), [0.0, -10.0, -300.0], "rotation"),
    (np.eye(2), [0.0, -10.0, -300.0], "3x3"),
    (np.eye(3), [0.0, -10.0], "3-vector"),
])
def test_bad_poses_raise_clear_value_errors(R, p, match):
    with pytest.raises(ValueError, match=match):
        Renderer(CAM, RUNWAY, FLAT).render(R, p)


def test_bad_rates_exposure_and_ids():
    r = Renderer(CAM, RUNWAY, FLAT)
    R, p = POSE_300
    with pytest.raises(ValueError, match="omega_CinC_radps"):
        r.render(R, p, omega_CinC_radps=[np.inf, 0, 0])
    with pytest.raises(ValueError, match="exposure_s"):
        r.render(R, p, exposure_s=-1.0)
    with pytest.raises(ValueError, match="frame_id"):
        r.render(R, p, frame_id=-1)
    with pytest.raises(ValueError, match="height_m"):
        camera_pose_on_approach(300.0, 0.0)
    with pytest.raises(ValueError):
        CameraIntrinsics(0, 480, 1000.0, 1000.0, 0.0, 0.0)  # zero-size image cannot exist
    with pytest.raises(TypeError, match="Camera"):
        Renderer("cam", RUNWAY)
    with pytest.raises(ValueError, match="seed"):
        Renderer(CAM, RUNWAY, seed=-1)


@pytest.mark.parametrize("field, value", [
    ("jpeg_quality", 0), ("jpeg_quality", 101), ("jpeg_quality", 90.5), ("gain", 0.0),
    ("paint_contrast", 1.5), ("haze_extinction_per_km", -1.0), ("defocus_sigma_px", math.nan),
    ("tarmac_bgr", (0.1, 0.2)), ("paint_bgr", (0.1, 2.0, 0.3)), ("season", "monsoon"),
    ("encoding", "gif"), ("background_scale", 0), ("motion_blur", 1), ("repair_patches", -1),
])
def test_bad_options_name_the_field(field, value):
    with pytest.raises(RenderOptionsError, match=field):
        RenderOptions(**{field: value})


def test_unknown_preset():
    with pytest.raises(RenderOptionsError, match="preset"):
        RenderOptions.preset("sunny")


# ------------------------------------------------------------------------------------------------
# Simulator hook and command line
# ------------------------------------------------------------------------------------------------
SHORT = """
seed = 3
noise = false
[approach]
start_distance_m = 300
end_distance_m = 260
[render]
preset = "default"
[[camera]]
name = "nose"
model = "{model}"
R_BtoC_rpy_deg = [0, -10, 0]
p_CinB_m = [0.6, 0.0, 0.1]
rate_hz = 4.0
[camera.render]
jpeg_quality = 80
"""


def small_camera_file(tmp_path) -> str:
    cam = Camera("small", CameraIntrinsics(480, 360, 420.0, 420.0, 239.5, 179.5))
    path = tmp_path / "small.toml"
    path.write_text(camera_to_toml(cam))
    return str(path)


def test_truth_is_consistent_with_the_simulator(tmp_path):
    """Frames rendered through the hook carry the simulator's camera pose
    (``camera_pose_inR``) and, where the simulated detector reports, its true corners."""
    from datasets.scenario import load_scenario
    from datasets.sensors import SensorContext
    from datasets.sensors.vision import camera_pose_inR
    from datasets.simulator import simulate

    (tmp_path / "s.toml").write_text(SHORT.format(model="sztaki-wide"))
    sc = load_scenario(tmp_path / "s.toml")
    cam = sc.cameras[0].camera
    hook = Renderer(cam, sc.runway, sc.render[0], seed=1).hook()
    result = simulate(sc, image_hook=hook)
    frames = result.of_type(CameraFrame)
    assert len(frames) == len(hook.truths) >= 5
    assert all(f.encoding == "jpeg" for f in frames)
    ctx = SensorContext(result.trajectory, sc.runway.frame, sc.runway.elevation_m, noise=False)
    fixes = {f.frame_id: f for f in result.of_type(VisionFix)}
    assert fixes
    for frame, truth in zip(frames, hook.truths):
        assert (frame.t_ns, frame.frame_id) == (truth.t_ns, truth.frame_id)
        R, p, _, _ = camera_pose_inR(ctx, cam, truth.t_ns)
        np.testing.assert_allclose(truth.p_CinR_m, p, atol=1e-9)
        np.testing.assert_allclose(R_from_quat_wxyz(truth.q_CtoR_wxyz), R, atol=1e-9)
        if truth.frame_id in fixes:  # noiseless detector = true projection
            fix = fixes[truth.frame_id]
            np.testing.assert_allclose(truth.corners_px, fix.corners_px, atol=1e-6)
            np.testing.assert_allclose(truth.uv_key_px, fix.uv_key_px, atol=1e-6)
    img = cv2.imdecode(np.frombuffer(frames[0].data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (1536, 2048, 3)


def test_cli_render_writes_the_frame(tmp_path, capsys):
    from runwaynav.cli import main

    cam = small_camera_file(tmp_path)
    out = tmp_path / "f.png"
    assert main(["render", "--camera", cam, "--runway", "septfonds", "--distance-m", "300",
                 "--height-m", "16", "--lateral-m", "2", "--yaw-deg", "0", "--pitch-deg", "-3",
                 "--roll-deg", "1", "--preset", "clean", "--annotate", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img.shape == (360, 480, 3)
    text = capsys.readouterr().out
    assert "runway in view: yes" in text and "vanishing point" in text
    jpg = tmp_path / "f.jpg"
    truth_file = tmp_path / "t.json"
    assert main(["render", "--camera", cam, "--runway", "loan09", "--out", str(jpg),
                 "--truth", str(truth_file)]) == 0
    assert jpg.read_bytes()[:2] == b"\xff\xd8"
    import json
    truth = json.loads(truth_file.read_text())
    assert np.array(truth["corners_px"]).shape == (6, 4, 2)
    assert np.array(truth["corners_visible"]).dtype == bool and truth["runway_in_view"] is True
    assert truth["distance_to_threshold_m"] == pytest.approx(300.0 - 6.0)


@pytest.mark.parametrize("argv, words", [
    (["--height-m", "-1"], "above the runway"),
    (["--preset", "sunny"], "--preset"),
    (["--out", "x.bmp"], ".png"),
    (["--runway", "nowhere"], "nowhere"),
])
def test_cli_render_errors_are_one_line(tmp_path, capsys, argv, words):
    from runwaynav.cli import main

    args = ["render", "--camera", small_camera_file(tmp_path), "--runway", "septfonds",
            "--out", str(tmp_path / "f.png")]
    for i in range(0, len(argv), 2):  # later options override
        args += argv[i:i + 2]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err


def test_cli_simulate_images_writes_frames_truth_and_annotations(tmp_path, capsys):
    from mcap.reader import make_reader

    from datasets.logs import read_records
    from runwaynav.cli import main

    (tmp_path / "s.toml").write_text(SHORT.format(model=small_camera_file(tmp_path)))
    out = tmp_path / "run.mcap"
    assert main(["simulate", "--scenario", str(tmp_path / "s.toml"), "--images",
                 "--image-every", "2", "--out", str(out)]) == 0
    assert "rendered" in capsys.readouterr().out
    records = read_records(out)
    frames = [r for r in records if isinstance(r, CameraFrame)]
    truths = [r for r in records if isinstance(r, FrameTruth)]
    assert len(frames) == len(truths) >= 3
    assert [f.frame_id for f in frames] == [t.frame_id for t in truths]
    assert all(t.frame_id % 2 == 0 for t in truths)
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        chans = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert chans["/camera/nose/image"] == "foxglove.CompressedImage"
    assert chans["/camera/nose/truth"] == "runwaynav.FrameTruth"
    assert chans["/camera/nose/annotations"] == "foxglove.ImageAnnotations"
    img = cv2.imdecode(np.frombuffer(frames[0].data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (360, 480, 3)


def test_scenario_render_tables(tmp_path):
    from datasets.errors import ConfigError
    from datasets.scenario import load_scenario

    f = tmp_path / "s.toml"
    f.write_text(SHORT.format(model="c2land"))
    sc = load_scenario(f)
    assert sc.render[0] == RenderOptions.preset("default", jpeg_quality=80)
    f.write_text(SHORT.format(model="c2land").replace("jpeg_quality = 80", "jpeg_quality = 0"))
    with pytest.raises(ConfigError, match=r"camera\[0\]\.render\.jpeg_quality"):
        load_scenario(f)
    f.write_text(SHORT.format(model="c2land").replace('preset = "default"', 'preset = "x"'))
    with pytest.raises(ConfigError, match=r"render\.preset"):
        load_scenario(f)
    f.write_text(SHORT.format(model="c2land").replace('preset = "default"', "haze = 1"))
    with pytest.raises(ConfigError, match=r"render\.haze: unknown key"):
        load_scenario(f)
    assert load_scenario("septfonds-wide").render == (RenderOptions(),)
    assert load_camera("c2land").name == "c2land"


def test_hook_renders_only_its_cameras_and_every_nth_frame():
    from types import SimpleNamespace

    from datasets.records import CameraExposure
    from datasets.render import RenderHook

    R, p = POSE_300
    hook = RenderHook({"test": Renderer(CAM, RUNWAY, FLAT)}, every=2)

    def ctx(camera: str, frame_id: int):
        exp = CameraExposure(t_ns=1000 + frame_id, arrival_t_ns=2000 + frame_id, camera=camera,
                             frame_id=frame_id, exposure_s=0.002)
        return SimpleNamespace(exposure=exp, R_CtoR=R, p_CinR_m=p, omega_CinC_radps=np.zeros(3),
                               v_CinR_mps=np.zeros(3))

    assert hook(ctx("other", 0)) is None
    assert hook(ctx("test", 1)) is None
    frame = hook(ctx("test", 2))
    assert isinstance(frame, CameraFrame) and frame.encoding == "png" and frame.frame_id == 2
    assert [t.frame_id for t in hook.truths] == [2] and hook.truths[0].t_ns == 1002
    with pytest.raises(ValueError, match="every"):
        RenderHook({}, every=0)


def test_painted_kinds_select_the_marks():
    only_bars = RenderOptions(painted=["threshold_bar"])
    assert only_bars.painted == frozenset({MarkKind.THRESHOLD_BAR})
    with pytest.raises(RenderOptionsError, match="painted"):
        RenderOptions(painted=["zebra"])
    # the designation is painted without the bars' option, not with it
    R, p = look_at_bars(80.0, 9.0)
    all_marks, _ = paint_only(FLAT, CAM, R, p)
    bars, truth = paint_only(BARS, CAM, R, p)
    assert all_marks.sum() > 1.5 * bars.sum()
    far_edge_v = truth.corners_px[:, 2:, 1].min()
    assert np.abs(bars[: int(far_edge_v) - 3]).max() == 0  # nothing beyond the bars


def test_scattered_approach_poses_keep_their_draws():
    """The static frames of the covariance checks: the same draws as the loop they replaced
    (a change would silently move the calibration), spaced over the range, above 4 m."""
    from datasets.render import camera_pose_on_approach, scattered_approach_poses

    poses = scattered_approach_poses(5, seed=7, distance_range_m=(100.0, 500.0))
    rng = np.random.default_rng(7)
    for (R, p), dist in zip(poses, np.linspace(100.0, 500.0, 5)):
        height = dist * np.tan(np.radians(3.0)) + rng.uniform(-3.0, 3.0)
        R0, p0 = camera_pose_on_approach(dist, max(height, 4.0), rng.uniform(-8.0, 8.0),
                                         rng.uniform(-1.5, 1.5), rng.uniform(-5.0, -2.0),
                                         rng.uniform(-4.0, 4.0))
        np.testing.assert_array_equal(R, R0)
        np.testing.assert_array_equal(p, p0)
    assert scattered_approach_poses(0, seed=1) == []
    with pytest.raises(ValueError, match="n must be"):
        scattered_approach_poses(-1, seed=1)
