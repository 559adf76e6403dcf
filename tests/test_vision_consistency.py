"""Consistency of the detector's reported pose covariance on rendered frames: the NEES of the pose
error (Pose3 tangent of docs/frames.md) under ``cov_pose`` stays near its 6-dof expectation."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from datasets.camera import load_camera
from datasets.frames import R_from_quat_wxyz
from datasets.render.renderer import Renderer, camera_pose_on_approach, scattered_approach_poses
from datasets.runway import load_runway
from vision import MarkerDetector
from vision.evaluation import pose_nees, pose_tangent_error


def test_pose_tangent_error_convention():
    from datasets.frames import so3_exp

    R = so3_exp(np.array([0.1, -0.2, 0.3]))
    p = np.array([1.0, -20.0, -300.0])
    d = np.array([1e-3, -2e-3, 3e-3, 0.1, -0.2, 0.3])
    R_est, p_est = R @ so3_exp(d[:3]), p + R @ d[3:]
    assert np.allclose(pose_tangent_error(R_est, p_est, R, p), d, atol=1e-9)
    assert pose_nees(R_est, p_est, np.diag(d**2), R, p) == pytest.approx(6.0, rel=1e-5)


def test_pose_nees_on_rendered_poses(camera_name="sztaki-narrow"):
    """30 static frames, 80-600 m, random offsets and attitudes, default render options with a
    JPEG round trip: the mean NEES is in a sane band around 6 (the uncorrected line-fit
    covariance gave 10-50). (The wide camera on such static frames gives a mean of ~11, with
    a tail at 370-600 m: see docs/vision.md.)"""
    cam = load_camera(camera_name)
    runway = load_runway("septfonds")
    renderer = Renderer(cam, runway, seed=5)
    detector = MarkerDetector(cam, runway.marker)
    nees = []
    for k, (R, p) in enumerate(scattered_approach_poses(30, seed=7)):
        frame = renderer.render(R, p, frame_id=k)
        image = cv2.imdecode(np.frombuffer(frame.encode(), np.uint8), cv2.IMREAD_UNCHANGED)
        det = detector.detect(image)
        if not det.detected:
            continue
        tr = frame.truth
        nees.append(pose_nees(det.R_CtoR, det.p_CinR_m, det.cov_pose,
                              R_from_quat_wxyz(tr.q_CtoR_wxyz), tr.p_CinR_m))
    nees = np.array(nees)
    assert len(nees) >= 25
    assert 2.5 < nees.mean() < 12.0, nees.round(1)
    assert 1.5 < np.median(nees) < 10.0, nees.round(1)
    assert np.mean(nees > 22.5) < 0.1, nees.round(1)  # chi2_6 99.9 %: a few, not a habit


def test_pose_nees_on_the_simulated_wide_approach():
    """The septfonds-wide scenario flown by the simulator (motion blur, rolling shutter of the
    renderer's default preset), every 12th frame within 700 m: NEES in a sane band."""
    from datasets.render import Renderer as R_, RenderOptions
    from datasets.scenario import load_scenario
    from datasets.simulator import simulate

    sc = load_scenario("septfonds-wide")
    cam = sc.cameras[0].camera
    options = sc.render[0] if getattr(sc, "render", ()) else RenderOptions()
    renderer = R_(cam, sc.runway, options, seed=sc.seed * 16)
    detector = MarkerDetector(cam, sc.runway.marker)
    nees = []

    def hook(ctx):
        exp = ctx.exposure
        if exp.camera != cam.name or exp.frame_id % 12:
            return None
        if -ctx.p_CinR_m[2] - sc.runway.marker_setback_m > 700.0:
            return None
        frame = renderer.render(ctx.R_CtoR, ctx.p_CinR_m, ctx.omega_CinC_radps, ctx.v_CinR_mps,
                                exposure_s=exp.exposure_s, t_ns=exp.t_ns, frame_id=exp.frame_id)
        image = cv2.imdecode(np.frombuffer(frame.encode(), np.uint8), cv2.IMREAD_UNCHANGED)
        det = detector.detect(image)
        if det.detected:
            tr = frame.truth
            nees.append(pose_nees(det.R_CtoR, det.p_CinR_m, det.cov_pose,
                                  R_from_quat_wxyz(tr.q_CtoR_wxyz), tr.p_CinR_m))
        return None

    simulate(sc, image_hook=hook)
    nees = np.array(nees)
    assert len(nees) >= 20
    assert 3.0 < nees.mean() < 10.0, nees.round(1)
    assert 1.5 < np.median(nees) < 8.0, nees.round(1)
    assert np.mean(nees > 22.5) < 0.1, nees.round(1)


@pytest.mark.parametrize("camera_name, distance_m", [("sztaki-narrow", 350.0),
                                                     ("sztaki-wide", 650.0)])
def test_calibration_recomputes_the_detectors_covariance(camera_name, distance_m):
    """``benchmarks.bench_vision_covariance`` re-derives the covariance parameters from
    detections made once with the model's floors off: they leave the pose unchanged, and its
    ``reported_cov_pose`` equals the detector's ``cov_pose`` under other parameters too."""
    from dataclasses import replace

    from benchmarks.bench_vision_covariance import (collection_options, reported_cov_pose,
                                                    sample_from_detection)
    from vision import DetectorOptions

    cam = load_camera(camera_name)
    runway = load_runway("septfonds")
    R, p = camera_pose_on_approach(distance_m, distance_m * np.tan(np.radians(3.0)) + 1.0, 3.0,
                                   0.4, -4.0, 2.0)
    frame = Renderer(cam, runway, seed=2).render(R, p, frame_id=1)
    image = cv2.imdecode(np.frombuffer(frame.encode(), np.uint8), cv2.IMREAD_UNCHANGED)
    base = collection_options()
    det0 = MarkerDetector(cam, runway.marker, base).detect(image)
    assert det0.detected, det0.reason
    R_true = R_from_quat_wxyz(frame.truth.q_CtoR_wxyz)
    args = (camera_name, 0, distance_m, cam.intrinsics.K, runway.marker.corners_inR_m())
    s0 = sample_from_detection(*args, det0, R_true, frame.truth.p_CinR_m)
    for options in (DetectorOptions(), replace(base, cov_residual_scale=0.3,
                                               cov_height_bias_px=0.015,
                                               cov_correlation_floor=0.03,
                                               cov_narrow_bar_px=0.6,
                                               cov_corner_floor_px=0.08)):
        det = MarkerDetector(cam, runway.marker, options).detect(image)
        assert det.detected, det.reason
        assert np.array_equal(det.R_CtoR, det0.R_CtoR)
        assert np.array_equal(det.p_CinR_m, det0.p_CinR_m)
        assert not np.allclose(det.cov_pose, det0.cov_pose, rtol=1e-3)
        assert np.allclose(reported_cov_pose(s0, options), det.cov_pose, rtol=1e-9, atol=0.0)
        # the model taken off a detection made with it gives the refinement's covariances
        s = sample_from_detection(*args, det, R_true, frame.truth.p_CinR_m, options=options)
        assert np.allclose(s.cov_line_px2, s0.cov_line_px2, rtol=1e-9, atol=1e-15)
    with pytest.raises(ValueError, match="not a detection"):
        sample_from_detection(*args, MarkerDetector(cam, runway.marker).detect(
            np.zeros((cam.intrinsics.height_px, cam.intrinsics.width_px), np.uint8)),
            R_true, frame.truth.p_CinR_m)


def test_reported_corner_covariance_model():
    """The reported corner covariance: the refinement's isotropic floor replaced by the model's,
    plus ``(cov_narrow_bar_px / w)^2`` along the near edge (w its length in px)."""
    from vision import DetectorOptions
    from vision.detector import _model_corner_cov
    from vision.refine import RefineOptions

    o = DetectorOptions(refine=RefineOptions(corner_sigma_floor_px=0.04), cov_corner_floor_px=0.01,
                        cov_narrow_bar_px=0.5)
    # one bar, near edge from (10, 20) to (13, 24): w = 5 px along u = (0.6, 0.8)
    corners = np.array([[[10.0, 20.0], [13.0, 24.0], [12.0, 30.0], [9.0, 26.0]],
                        [[np.nan, np.nan]] * 4])
    line = np.array([[2.0, 0.3], [0.3, 1.0]]) * 1e-3 + 0.04**2 * np.eye(2)
    cov = _model_corner_cov(np.broadcast_to(line, (2, 4, 2, 2)).copy(), corners, o)
    u = np.array([0.6, 0.8])
    want = line - 0.04**2 * np.eye(2) + 0.01**2 * np.eye(2) + (0.5 / 5.0) ** 2 * np.outer(u, u)
    assert np.allclose(cov[0], want, rtol=1e-12, atol=1e-15)
    assert np.allclose(cov[1], line - (0.04**2 - 0.01**2) * np.eye(2), rtol=1e-12, atol=1e-15)
    for bad in (0.0, -0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="cov_corner_floor_px"):
            DetectorOptions(cov_corner_floor_px=bad)
