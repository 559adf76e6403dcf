"""The detector on frames of the project's renderer (``datasets.render``): an approach, and
runway-free frames."""
from __future__ import annotations

import numpy as np
import pytest

from datasets.camera import load_camera
from datasets.frames import so3_log
from datasets.render.renderer import Renderer, camera_pose_on_approach, runway_free_poses
from datasets.runway import load_runway
from vision import MarkerDetector


@pytest.fixture(scope="module")
def setup():
    cam = load_camera("sztaki-narrow")
    runway = load_runway("septfonds")
    return cam, runway, Renderer(cam, runway, seed=3), MarkerDetector(cam, runway.marker)


@pytest.mark.parametrize("distance_m, lateral_m, roll_deg, tol_m", [
    (500.0, 4.0, 2.0, 1.5), (300.0, -6.0, -3.0, 0.5), (150.0, 1.0, 4.0, 0.2),
    (80.0, -1.0, -2.0, 0.1)])
def test_rendered_approach_frame(setup, distance_m, lateral_m, roll_deg, tol_m):
    cam, runway, renderer, detector = setup
    height = distance_m * np.tan(np.radians(3.0)) + 2.0
    R, p = camera_pose_on_approach(distance_m, height, lateral_m, 0.5, -4.0, roll_deg)
    frame = renderer.render(R, p, frame_id=int(distance_m))
    det = detector.detect(frame.image)
    assert det.detected, det.reason
    assert abs(det.p_CinR_m[1] - p[1]) < tol_m  # altitude
    assert abs(det.p_CinR_m[0] - p[0]) < tol_m  # lateral
    assert abs(det.p_CinR_m[2] - p[2]) < 4 * tol_m  # longitudinal
    assert np.degrees(np.linalg.norm(so3_log(det.R_CtoR.T @ R))) < 0.3
    truth = frame.truth
    found = np.isfinite(det.corners_px[:, 0, 0]) & truth.corners_visible.all(axis=1)
    assert np.abs(det.corners_px[found] - truth.corners_px[found]).max() < 0.8
    # key features within 4 sigma of their propagated covariance (+0.1 px model floor)
    sd = np.sqrt(np.diag(det.cov_key)).reshape(3, 2)
    assert np.all(np.abs(det.uv_key_px - truth.uv_key_px) < 4.0 * sd + 0.1)


def test_runway_free_frames_are_rejected(setup):
    cam, runway, renderer, detector = setup
    for i, (R, p) in enumerate(runway_free_poses(cam, runway, 6, seed=11)):
        frame = renderer.render(R, p, frame_id=i)
        assert not frame.truth.runway_in_view
        d = detector.detect(frame.image)
        assert not d.detected and d.reason.startswith("no marker")


@pytest.mark.parametrize("distance_m, lateral_m", [(120.0, 3.0), (400.0, -4.0)])
def test_side_lines_and_the_uncalibrated_method(setup, distance_m, lateral_m):
    """The side-line detector finds both runway edges; seed 001's method on them gives the
    height and the lateral offset (zero roll: the base is horizontal in the image)."""
    from vision.pose import project_inR
    from vision.uncalibrated import estimate

    cam, runway, renderer, detector = setup
    height = distance_m * np.tan(np.radians(3.0)) + 2.0
    R, p = camera_pose_on_approach(distance_m, height, lateral_m, 0.0, -4.0, 0.0)
    det = detector.detect(renderer.render(R, p, frame_id=7).image)
    assert det.detected, det.reason
    half = 0.5 * runway.marker.runway_width_m
    K = cam.intrinsics.K
    for side, x in ((det.side_lines.left, -half), (det.side_lines.right, half)):
        assert side.found, side.reason
        a, b = project_inR(K, R, p, np.array([[x, 0, 0.0], [x, 0, 60.0]]))
        n = np.array([a[1] - b[1], b[0] - a[0]]) / np.linalg.norm(b - a)
        assert np.all(np.abs((side.segment_px - a) @ n) < 0.5)  # on the true edge line, px
    est = estimate(det.side_lines.left.segment_px, det.side_lines.right.segment_px, half)
    assert est.height_m == pytest.approx(height, rel=0.03)
    assert est.lateral_deviation_m == pytest.approx(lateral_m, abs=0.3)


@pytest.mark.parametrize("frame_id, p_CinR_m, q_CtoR_wxyz", [
    # exact truth poses of septfonds-wide (seed 1) exposures at 942, 834 and 830 m where the
    # verification alone read bars 0, 1, 3, 4 as 1, 2, 4, 5 (or the mirror of it): corners
    # 8-9 px off with a reprojection rms of 0.2-0.6 px. At these ranges (bars 2-3 px) which
    # bars get refined changes with sub-millimetre pose changes, so the poses are given in full
    # (and change with the renderer and the detector: re-found by scanning the approach at
    # 780-1060 m for frames the unchecked detector reads a bar off and the checked one right;
    # 2026-12-15, with stage 5's reading order: 8 such frames, 1014-818 m).
    (467, (0.875828468982498, -65.16708091282321, -942.2846355641605),
     (0.996992857717655, -0.07206486050022372, 0.021172357127623324, -0.019069054374232144)),
    (518, (0.018564176086953942, -58.71381276666261, -829.6878315438088),
     (0.997243214860793, -0.05746538224198621, 0.04266509175406932, -0.019580352486852706)),
    (516, (-0.04599881765092376, -58.92595503683529, -834.1161753008985),
     (0.9974162077942343, -0.05712483720080287, 0.041965518739469604, -0.011685745208493283))])
def test_far_wide_frames_are_read_on_the_right_bars(frame_id, p_CinR_m, q_CtoR_wxyz):
    """The reading check (stage 5c) puts the refined bars of a distant, partly refined marker
    on the bars they are; without it the same frames come out shifted by a whole bar."""
    import cv2

    from datasets.frames import R_from_quat_wxyz
    from datasets.render import RenderOptions
    from datasets.scenario import load_scenario
    from vision.detector import DetectorOptions
    from vision.evaluation import WRONG_READING_PX, corner_error_px

    sc = load_scenario("septfonds-wide")
    cam = sc.cameras[0].camera
    options = sc.render[0] if getattr(sc, "render", ()) else RenderOptions()
    renderer = Renderer(cam, sc.runway, options, seed=16)
    frame = renderer.render(R_from_quat_wxyz(np.array(q_CtoR_wxyz)), np.array(p_CinR_m),
                            frame_id=frame_id)
    image = cv2.imdecode(np.frombuffer(frame.encode(), np.uint8), cv2.IMREAD_UNCHANGED)
    truth = frame.truth.corners_px
    det = MarkerDetector(cam, sc.runway.marker).detect(image)
    assert det.detected, det.reason
    assert corner_error_px(det.corners_px, truth) < 1.0
    unchecked = MarkerDetector(cam, sc.runway.marker, DetectorOptions(resolve_readings=False))
    old = unchecked.detect(image)
    assert old.detected and corner_error_px(old.corners_px, truth) > WRONG_READING_PX
