"""Vision front-end: pose (stage 6), the three-point pose, the full detector, its VisionFix, and
rejection of bad and marker-free images."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets.camera import load_camera
from datasets.frames import R_from_quat_wxyz, so3_exp, so3_log
from datasets.records import VisionFix
from datasets.runway import load_marker
from vision import Detection, MarkerDetector, detection_to_vision_fix, three_point_pose
from vision.detector import DetectorOptions, _x_shift
from vision.refine import refine_corners
from vision.pose import (PoseError, homography_from_points, key_features, key_features_jacobian,
                         pose_from_homography, pose_point_jacobian, project_inR, refine_pose)

from test_vision_images import approach_pose, render_marker_image, small_camera

MARKER = load_marker("septfonds")
NARROW = load_camera("sztaki-narrow")
K = NARROW.intrinsics.K
P_inR = MARKER.corners_inR_m().reshape(-1, 3)

cone = dict(distance_m=st.floats(50.0, 600.0), lateral_m=st.floats(-20.0, 20.0),
            glide_deg=st.floats(2.0, 6.0), roll_deg=st.floats(-15.0, 15.0),
            aim_z_m=st.floats(-20.0, 60.0))


def _retract(R, p, d):
    return R @ so3_exp(d[:3]), p + R @ d[3:]


# --- stage 6: pose ------------------------------------------------------------------------------
@given(**cone)
def test_homography_decomposition_recovers_any_pose_in_the_approach_cone(
        distance_m, lateral_m, glide_deg, roll_deg, aim_z_m):
    R, p = approach_pose(distance_m, glide_deg, lateral_m, roll_deg, aim_z_m)
    uv = project_inR(K, R, p, P_inR)
    H = homography_from_points(P_inR[:, [0, 2]], uv)
    R0, p0 = pose_from_homography(H, K)
    # exact up to the DLT's conditioning (a grazing view of a 25 m x 15 m pattern)
    assert np.linalg.norm(so3_log(R0.T @ R)) < 1e-4
    assert np.allclose(p0, p, atol=1e-3 * distance_m)


@given(**cone, seed=st.integers(0, 1000))
def test_planar_pnp_converges_from_a_perturbed_pose(distance_m, lateral_m, glide_deg, roll_deg,
                                                    aim_z_m, seed):
    R, p = approach_pose(distance_m, glide_deg, lateral_m, roll_deg, aim_z_m)
    uv = project_inR(K, R, p, P_inR)
    rng = np.random.default_rng(seed)
    R0, p0 = _retract(R, p, np.concatenate([rng.normal(0, 0.01, 3), rng.normal(0, 1.0, 3)]))
    fit = refine_pose(K, R0, p0, P_inR, uv, np.tile(0.04 * np.eye(2), (len(uv), 1, 1)))
    assert fit.rms_px < 1e-6
    assert np.allclose(fit.p_CinR_m, p, atol=1e-6 * distance_m)


def test_pose_jacobians_match_finite_differences():
    R, p = approach_pose(250.0, lateral_m=4.0, roll_deg=5.0)
    J = pose_point_jacobian(K, R, p, P_inR).reshape(-1, 6)
    Jk = key_features_jacobian(K, R, p, MARKER.runway_width_m)
    Jn = np.zeros_like(J)
    Jkn = np.zeros_like(Jk)
    e = 1e-6
    for i in range(6):
        d = np.zeros(6)
        d[i] = e
        Jn[:, i] = (project_inR(K, *_retract(R, p, d), P_inR)
                    - project_inR(K, *_retract(R, p, -d), P_inR)).ravel() / (2 * e)
        Jkn[:, i] = (key_features(K, *_retract(R, p, d), 31.0)
                     - key_features(K, *_retract(R, p, -d), 31.0)).ravel() / (2 * e)
    assert np.allclose(J, Jn, rtol=1e-5, atol=1e-3)
    assert np.allclose(Jk, Jkn, rtol=1e-5, atol=1e-3)


def test_pose_covariance_matches_monte_carlo():
    R, p = approach_pose(300.0, lateral_m=3.0)
    uv = project_inR(K, R, p, P_inR)
    sigma = 0.3
    cov_uv = np.tile(sigma**2 * np.eye(2), (len(uv), 1, 1))
    fit = refine_pose(K, R, p, P_inR, uv, cov_uv)
    rng = np.random.default_rng(0)
    errs = []
    for _ in range(300):
        f = refine_pose(K, R, p, P_inR, uv + rng.normal(0, sigma, uv.shape), cov_uv)
        errs.append(np.concatenate([so3_log(R.T @ f.R_CtoR), R.T @ (f.p_CinR_m - p)]))
    emp = np.cov(np.array(errs).T)
    ratio = np.sqrt(np.diag(emp) / np.diag(fit.cov_pose))
    assert np.all((ratio > 0.8) & (ratio < 1.2))


def test_key_features_are_the_projected_runway_corners_and_vanishing_point():
    R, p = approach_pose(200.0, lateral_m=-5.0, roll_deg=3.0)
    kf = key_features(K, R, p, 31.0)
    corners = project_inR(K, R, p, np.array([[-15.5, 0, 0], [15.5, 0, 0.0]]))
    far = project_inR(K, R, p, np.array([[0.0, 0, 1e9]]))
    assert np.allclose(kf[:2], corners) and np.allclose(kf[2], far[0], atol=1e-3)


@given(**cone)
def test_three_point_pose_eqs_3_4(distance_m, lateral_m, glide_deg, roll_deg, aim_z_m):
    R, p = approach_pose(distance_m, glide_deg, lateral_m, roll_deg, aim_z_m)
    kf = key_features(K, R, p, 31.0)
    R3, p3 = three_point_pose(kf[0], kf[1], kf[2], K, 31.0)
    assert np.linalg.norm(so3_log(R3.T @ R)) < 1e-8
    assert np.allclose(p3, p, atol=1e-7 * distance_m)


def test_pose_errors():
    with pytest.raises(PoseError, match="4 points"):
        homography_from_points(P_inR[:3, [0, 2]], np.zeros((3, 2)))
    with pytest.raises(PoseError, match="singular"):
        pose_from_homography(np.zeros((3, 3)), K)


# --- the detector -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def narrow_detector():
    return MarkerDetector(NARROW, MARKER)


@pytest.mark.parametrize("distance_m, lateral_m, roll_deg, alt_tol_m", [
    (600.0, 0.0, 0.0, 1.0), (400.0, 5.0, 4.0, 0.5), (250.0, -8.0, -6.0, 0.3),
    (150.0, 2.0, 2.0, 0.1)])
def test_detector_end_to_end(narrow_detector, distance_m, lateral_m, roll_deg, alt_tol_m):
    R, p = approach_pose(distance_m, lateral_m=lateral_m, roll_deg=roll_deg)
    img, und, _ = render_marker_image(NARROW, MARKER, R, p, seed=int(distance_m))
    det = narrow_detector.detect(img)
    assert det.detected, det.reason
    assert det.reason == "" and det.n_bars >= 3 and np.isfinite(det.cost)
    assert abs(det.p_CinR_m[1] - p[1]) < alt_tol_m
    assert abs(det.p_CinR_m[0] - p[0]) < alt_tol_m
    assert abs(det.p_CinR_m[2] - p[2]) < 4 * alt_tol_m
    assert np.degrees(np.linalg.norm(so3_log(det.R_CtoR.T @ R))) < 0.2
    found = np.isfinite(det.corners_px[:, 0, 0])
    assert np.abs(det.corners_px[found] - und[found]).max() < 0.6
    # the reported uncertainty is consistent with the actual error (within 4 sigma)
    sd = np.sqrt(np.diag(det.cov_pose))
    e_t = R.T @ (det.p_CinR_m - p)  # translation error in C (tangent coordinates)
    assert np.all(np.abs(e_t) < 4 * sd[3:] + 0.02)
    kf = key_features(K, R, p, MARKER.runway_width_m)
    assert np.abs(det.uv_key_px[:2] - kf[:2]).max() < 1.0


def test_detector_with_lens_distortion():
    cam = small_camera(k1=-0.2, k2=0.05)
    det = MarkerDetector(cam, MARKER)
    p = np.array([3.0, -8.0, -120.0])
    from test_vision_images import look_at
    R = look_at(p, (10.0, 0.0, 10.0))
    img, und, dist = render_marker_image(cam, MARKER, R, p)
    assert np.abs(und - dist).max() > 0.5
    d = det.detect(img)
    assert d.detected, d.reason
    assert np.abs(d.corners_px - und).max() < 0.4
    assert np.allclose(d.p_CinR_m, p, atol=0.5)


def test_marker_free_frame_is_rejected(narrow_detector):
    R, p = approach_pose(300.0)
    img, _, _ = render_marker_image(NARROW, MARKER, R, p, with_marker=False)
    d = narrow_detector.detect(img)
    assert not d.detected and d.reason.startswith("no marker")
    assert np.all(np.isnan(d.p_CinR_m)) and d.n_bars == 0


def test_marker_with_most_bars_missing_is_rejected(narrow_detector):
    """Two bars of six (the paper allows half to be missing) do not make a marker."""
    R, p = approach_pose(200.0)
    img, _, _ = render_marker_image(NARROW, MARKER, R, p, bars=(2, 3))
    d = narrow_detector.detect(img)
    assert not d.detected and "2 of 6 bars" in d.reason


def test_half_a_marker_is_placed_on_the_right_bars(narrow_detector):
    """Bars 3-5 alone also fit pattern positions 0-2 (same spacings); the top-view check picks
    the reading the image supports."""
    R, p = approach_pose(200.0, lateral_m=2.0)
    img, und, _ = render_marker_image(NARROW, MARKER, R, p, bars=(3, 4, 5))
    d = narrow_detector.detect(img)
    assert d.detected, d.reason
    assert np.isnan(d.corners_px[:3]).all() and np.abs(d.corners_px[3:] - und[3:]).max() < 0.5
    assert np.allclose(d.p_CinR_m, p, atol=0.5)


def test_half_a_marker_without_runway_edges_is_ambiguous():
    """Bars 0-2 alone on plain grass read as bars 0-2 or as 3-5 with the same evidence (the
    other half's positions on grass either way, no runway edges): not detected, with the
    reason; without the reading check the detector reports one of the two readings."""
    R, p = approach_pose(400.0, lateral_m=2.0)
    img, _, _ = render_marker_image(NARROW, MARKER, R, p, bars=(0, 1, 2), with_runway=False)
    d = MarkerDetector(NARROW, MARKER).detect(img)
    assert not d.detected and "ambiguous reading" in d.reason
    assert "[0, 1, 2] or [3, 4, 5]" in d.reason and np.all(np.isnan(d.corners_px))
    unchecked = MarkerDetector(NARROW, MARKER, DetectorOptions(resolve_readings=False))
    assert unchecked.detect(img).detected


def test_reading_shifted_by_one_spacing_is_corrected():
    """Bars 2 and 5 too faint to be refined (17 grey levels over the runway, below the
    refinement's 20): bars 0, 1, 3, 4 also fit positions 1, 2, 4, 5. Given the refinement of
    that wrong reading, the contrast at every position puts the bars back where they are."""
    import cv2

    R, p = approach_pose(300.0, lateral_m=2.0)
    bright, und, _ = render_marker_image(NARROW, MARKER, R, p, bars=(0, 1, 3, 4))
    faint, _, _ = render_marker_image(NARROW, MARKER, R, p, bars=(2, 5), bar_grey=92)
    img = np.maximum(bright, faint)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    det = MarkerDetector(NARROW, MARKER)
    H_true = homography_from_points(P_inR[:, [0, 2]], und.reshape(-1, 2))
    wrong = refine_corners(gray, NARROW, MARKER, H_true @ _x_shift(4.5))
    ok_wrong = np.all(np.isfinite(wrong.corners_px.reshape(6, -1)), axis=1)
    assert ok_wrong.tolist() == [False, True, True, False, True, True]
    assert np.abs(wrong.corners_px[1] - und[0]).max() < 0.5  # really the shifted reading
    refined, ok, why = det._resolve_reading(gray, wrong, ok_wrong)
    assert why == "" and ok.tolist() == [True, True, False, True, True, False]
    assert np.abs(refined.corners_px[ok] - und[ok]).max() < 0.5
    d = det.detect(img)
    assert d.detected and np.abs(d.corners_px[ok] - und[ok]).max() < 0.5


def test_pattern_shifts_of_septfonds(narrow_detector):
    """The other readings of a set of refined bars: septfonds centres -12, -7.5, -3, 3, 7.5,
    12 m."""
    def shifts(bars):
        ok = np.zeros(6, bool)
        ok[list(bars)] = True
        return narrow_detector._pattern_shifts(ok).tolist()

    assert shifts((0, 1, 3, 4)) == [4.5]
    assert shifts((1, 2, 4, 5)) == [-4.5]
    assert shifts((0, 1, 2)) == [15.0]
    assert shifts((3, 4, 5)) == [-15.0]
    assert shifts((0, 1)) == [4.5, 15.0, 19.5]
    assert shifts((2, 3)) == [] and shifts(range(6)) == [] and shifts((0, 2, 5)) == []


def test_bright_clutter_is_rejected():
    """Random bright rectangles on the grass (no marker) are not taken for the marker."""
    import cv2
    cam = small_camera()
    det = MarkerDetector(cam, MARKER)
    rng = np.random.default_rng(5)
    false = 0
    for _ in range(10):
        img = np.full((480, 640), 100, np.uint8)
        for _ in range(25):
            x, y = rng.uniform(0, 620), rng.uniform(0, 470)
            w, h = rng.uniform(2, 25), rng.uniform(2, 12)
            cv2.rectangle(img, (int(x), int(y)), (int(x + w), int(y + h)), 200, -1)
        img = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
        false += det.detect(img).detected
    assert false == 0


@pytest.mark.parametrize("image, reason", [
    (np.zeros((0, 0), np.uint8), "empty"),
    (np.zeros((1, 1), np.uint8), "1 x 1"),
    (np.zeros((480, 640), np.int32), "dtype"),
    (np.full((480, 640), np.nan, np.float32), "NaN"),
    (np.zeros((480, 640, 2), np.uint8), "channels"),
    (np.zeros((480, 640, 3, 1), np.uint8), "shape"),
    (np.full((480, 640), 2.0), "[0, 1]"),
    (np.zeros((100, 100), np.uint8), "camera"),
    ([[1, 2], [3, 4]], "numpy array"),
    (None, "numpy array"),
])
def test_bad_images_give_a_reason_not_a_traceback(image, reason):
    det = MarkerDetector(small_camera(), MARKER)
    d = det.detect(image)
    assert isinstance(d, Detection) and not d.detected
    assert d.reason.startswith("bad image") and reason in d.reason


def test_16_bit_and_float_images_are_accepted():
    cam = small_camera()
    det = MarkerDetector(cam, MARKER)
    R, p = approach_pose(150.0)
    img, _, _ = render_marker_image(cam, MARKER, R, p)
    d8 = det.detect(img)
    d16 = det.detect(img.astype(np.uint16) * 257)
    dflt = det.detect(img.astype(np.float32) / 255.0)
    assert d8.detected and d16.detected and dflt.detected
    assert np.allclose(d16.p_CinR_m, d8.p_CinR_m) and np.allclose(dflt.p_CinR_m, d8.p_CinR_m)


def test_detector_does_not_modify_the_image():
    cam = small_camera()
    R, p = approach_pose(150.0)
    img, _, _ = render_marker_image(cam, MARKER, R, p)
    before = img.copy()
    MarkerDetector(cam, MARKER).detect(img)
    assert np.array_equal(img, before)


def test_vision_fix_from_detection():
    cam = small_camera()
    R, p = approach_pose(150.0)
    img, _, _ = render_marker_image(cam, MARKER, R, p)
    d = MarkerDetector(cam, MARKER).detect(img)
    fix = detection_to_vision_fix(d, t_ns=1_000, arrival_t_ns=61_000_000, camera=cam.name,
                                  frame_id=7)
    assert isinstance(fix, VisionFix)
    assert np.allclose(R_from_quat_wxyz(fix.q_CtoR_wxyz), d.R_CtoR)
    assert np.array_equal(fix.corners_px, d.corners_px) and fix.match_cost == d.cost
    assert np.allclose(fix.cov_pose, fix.cov_pose.T)
    assert np.all(np.linalg.eigvalsh(fix.cov_pose) > 0)
    with pytest.raises(ValueError, match="no VisionFix"):
        detection_to_vision_fix(Detection.rejected("no marker: x", 6), 0, 0, "c", 0)


def test_detector_rejects_wrong_argument_types():
    with pytest.raises(TypeError):
        MarkerDetector("sztaki-narrow", MARKER)
    with pytest.raises(TypeError):
        MarkerDetector(NARROW, "septfonds")


def test_a_refuted_match_is_dropped_and_the_next_tried(monkeypatch, narrow_detector):
    """When the top view does not confirm the best match, its candidates are excluded and the
    matching runs again on the rest."""
    import vision.detector as detector_module
    from vision.matching import Match

    real = detector_module.match_marker
    calls = []

    def first_wrong(quads, x, w, options):
        calls.append(len(quads))
        if len(calls) == 1:  # candidates 0 and 1 put at the two ends: nothing fits there
            return Match(True, "", np.array([0, -1, -1, -1, -1, 1]), 0.1, len(quads))
        return real(quads, x, w, options)

    monkeypatch.setattr(detector_module, "match_marker", first_wrong)
    R, p = approach_pose(400.0)
    img, _, _ = render_marker_image(NARROW, MARKER, R, p)
    d = narrow_detector.detect(img)
    assert d.detected, d.reason
    assert len(calls) == 2 and calls[1] == calls[0] - 2
    assert d.n_bars >= 4 and np.allclose(d.p_CinR_m, p, atol=1.0)


@settings(max_examples=6, deadline=None)
@given(distance_m=st.floats(120.0, 500.0), lateral_m=st.floats(-10.0, 10.0),
       glide_deg=st.floats(2.5, 4.5), roll_deg=st.floats(-8.0, 8.0), aim_z_m=st.floats(0.0, 40.0),
       seed=st.integers(0, 100))
def test_pose_recovered_from_any_rendered_view_in_the_approach_cone(
        narrow_detector, distance_m, lateral_m, glide_deg, roll_deg, aim_z_m, seed):
    R, p = approach_pose(distance_m, glide_deg, lateral_m, roll_deg, aim_z_m)
    img, und, _ = render_marker_image(NARROW, MARKER, R, p, seed=seed)
    d = narrow_detector.detect(img)
    assert d.detected, d.reason
    tol = 0.3 * (distance_m / 100.0) ** 2  # the error grows with the square of the distance
    assert abs(d.p_CinR_m[1] - p[1]) < tol and abs(d.p_CinR_m[0] - p[0]) < tol
    assert abs(d.p_CinR_m[2] - p[2]) < 2 * tol
    assert np.degrees(np.linalg.norm(so3_log(d.R_CtoR.T @ R))) < 0.3


@pytest.mark.parametrize("lateral_m", [-1.5, 1.5, 3.0])
@pytest.mark.parametrize("seed", [0, 3])
def test_the_cones_near_flat_corner_is_detected(narrow_detector, lateral_m, seed):
    """Found by the property test above (2026-12-14): 120 m, 2.5 deg glide, aim at the
    threshold, |lateral| >= 1.5 m gave one bar candidate. The transposed scan's near and far
    edges ran on into the bars' slanting sides (bent chains, now split into their straight
    pieces) and the matcher charged the axes' perspective convergence (docs/vision.md, open
    findings, 2026-12-15)."""
    distance_m = 120.0
    R, p = approach_pose(distance_m, 2.5, lateral_m, 0.0, 0.0)
    img, _, _ = render_marker_image(NARROW, MARKER, R, p, seed=seed)
    d = narrow_detector.detect(img)
    assert d.detected, d.reason
    assert d.n_candidates >= 4 and d.n_bars == 6
    tol = 0.3 * (distance_m / 100.0) ** 2  # as the property test above
    assert abs(d.p_CinR_m[1] - p[1]) < tol and abs(d.p_CinR_m[0] - p[0]) < tol
    assert abs(d.p_CinR_m[2] - p[2]) < 2 * tol
    assert np.degrees(np.linalg.norm(so3_log(d.R_CtoR.T @ R))) < 0.3


def test_ippe_gives_the_true_pose_among_its_two():
    from vision.pose import ippe_poses

    R, p = approach_pose(450.0, lateral_m=3.0, roll_deg=2.0)
    uv = project_inR(K, R, p, P_inR)
    sols = ippe_poses(K, P_inR, uv)
    assert len(sols) == 2
    err = [np.linalg.norm(p_ - p) + np.linalg.norm(so3_log(R_.T @ R)) for R_, p_ in sols]
    assert min(err) < 1e-3


def test_narrow_bar_floor_is_along_the_near_edge_and_shrinks_with_the_bar_width():
    from vision.detector import _narrow_bar_floor

    corners = np.full((3, 4, 2), np.nan)
    corners[0] = [[0, 0], [2.5, 0], [2.5, -1], [0, -1]]  # near edge along +u, 2.5 px
    corners[1] = [[0, 0], [30, 40], [30, 39], [0, -1]]  # 50 px along (0.6, 0.8)
    cov = _narrow_bar_floor(corners, 0.45)
    assert cov.shape == (3, 4, 2, 2)
    assert np.allclose(cov[0], np.diag([(0.45 / 2.5) ** 2, 0.0]))
    u = np.array([0.6, 0.8])
    assert np.allclose(cov[1], (0.45 / 50.0) ** 2 * np.outer(u, u))
    assert np.all(cov[2] == 0.0)  # bar not found: nothing added


def test_narrow_bar_floor_widens_the_covariance_not_the_estimate():
    from vision import DetectorOptions

    R, p = approach_pose(500.0, lateral_m=3.0)
    img, _, _ = render_marker_image(NARROW, MARKER, R, p, pixel_noise=1.0)
    with_floor = MarkerDetector(NARROW, MARKER).detect(img)
    without = MarkerDetector(NARROW, MARKER, DetectorOptions(cov_narrow_bar_px=0.0)).detect(img)
    assert with_floor.detected and without.detected
    assert np.array_equal(with_floor.p_CinR_m, without.p_CinR_m)
    assert np.array_equal(with_floor.corners_px, without.corners_px)
    # P_with - P_without is positive semi-definite and not zero
    ev = np.linalg.eigvalsh(with_floor.cov_pose - without.cov_pose)
    assert ev.min() > -1e-12 * np.abs(ev).max() and ev.max() > 0
    with pytest.raises(ValueError):
        DetectorOptions(cov_narrow_bar_px=-1.0)
