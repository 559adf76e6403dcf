"""``vision.warmup``: the synthetic view the camera worker warms the detector up on. Its
geometry has known answers, and the detector finds the marker in it at the pose it was drawn
from (so the warm-up runs every stage)."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets.camera import load_camera
from datasets.runway import load_marker
from vision import MarkerDetector
from vision.warmup import WARM_UP_FILLS, glide_path_pose, synthetic_view


@settings(max_examples=50, deadline=None)
@given(st.floats(20.0, 3000.0), st.floats(1.0, 6.0))
def test_glide_path_pose_looks_at_the_threshold_from_the_glide_path(distance_m, glide_deg):
    R_CtoR, p_CinR_m = glide_path_pose(distance_m, glide_deg)
    np.testing.assert_allclose(R_CtoR.T @ R_CtoR, np.eye(3), atol=1e-12)
    assert np.linalg.det(R_CtoR) == pytest.approx(1.0)
    # height over distance is the path's tangent; the camera is on the centre line
    assert -p_CinR_m[1] / -p_CinR_m[2] == pytest.approx(math.tan(math.radians(glide_deg)))
    assert p_CinR_m[0] == 0.0
    # the optical axis (camera z) points from the camera at the threshold's centre
    to_threshold = -p_CinR_m / np.linalg.norm(p_CinR_m)
    np.testing.assert_allclose(R_CtoR[:, 2], to_threshold, atol=1e-12)
    # camera x is runway X (no roll), camera y points down (+Y_R component)
    np.testing.assert_allclose(R_CtoR[:, 0], [1.0, 0.0, 0.0])
    assert R_CtoR[1, 1] > 0.0


def test_the_view_puts_the_marker_where_the_camera_projects_it():
    cam, marker = load_camera("sztaki-wide"), load_marker("septfonds")
    v = synthetic_view(cam, marker, fill=0.15, noise_sigma=0.0)
    i = cam.intrinsics
    assert v.image.shape == (i.height_px, i.width_px) and v.image.dtype == np.uint8
    # the bars' centres are bright, the runway between them dark, the ground in between
    for bar in marker.bars:
        c = np.array([0.5 * (bar.x_left_m + bar.x_right_m), 0.0, 0.5 * bar.length_m])
        (u, w), = cam.project_world(c[None], v.R_CtoR, v.p_CinR_m)[0]
        assert v.image[int(round(w)), int(round(u))] == 230
    gap = np.array([0.5 * (marker.bars[0].x_right_m + marker.bars[1].x_left_m), 0.0, 5.0])
    (u, w), = cam.project_world(gap[None], v.R_CtoR, v.p_CinR_m)[0]
    assert v.image[int(round(w)), int(round(u))] == 60
    assert v.image[5, 5] == 120
    # the marker spans `fill` of the image width
    ends = np.array([[marker.bars[0].x_left_m, 0.0, 0.0], [marker.bars[-1].x_right_m, 0.0, 0.0]])
    uv, _ = cam.project_world(ends, v.R_CtoR, v.p_CinR_m)
    assert (uv[1, 0] - uv[0, 0]) / i.width_px == pytest.approx(0.15, rel=1e-3)


def test_a_noiseless_edge_is_sampled_by_its_area():
    """A bar's near edge (z = 0, where the runway starts: ground below it), nearly a horizontal
    line in the image: a column's values step from ground to paint by the covered fraction."""
    cam, marker = load_camera("sztaki-narrow"), load_marker("septfonds")
    v = synthetic_view(cam, marker, fill=0.15, noise_sigma=0.0)
    bar = marker.bars[2]
    near = np.array([[0.5 * (bar.x_left_m + bar.x_right_m), 0.0, 0.0]])
    (u, w), = cam.project_world(near, v.R_CtoR, v.p_CinR_m)[0]
    col = v.image[:, int(round(u))].astype(float)
    row = int(math.floor(w + 0.5))  # the pixel the edge crosses
    frac = (w + 0.5) - row  # paint above the edge (smaller v): this pixel's share of it
    expected = 120.0 + (230.0 - 120.0) * frac
    assert col[row] == pytest.approx(expected, abs=1.5)  # uint8 rounding, the 1/8 px sampling
    assert col[row - 2] == 230 and col[row + 2] == 120


@pytest.mark.parametrize("camera", ["sztaki-narrow", "sztaki-wide"])
@pytest.mark.parametrize("marker", ["septfonds", "loan09"])
@pytest.mark.parametrize("fill", [0.1, 0.15])
def test_the_detector_recovers_the_pose_it_was_drawn_from(camera, marker, fill):
    cam, mk = load_camera(camera), load_marker(marker)
    v = synthetic_view(cam, mk, fill=fill)
    det = MarkerDetector(cam, mk).detect(v.image)
    assert det.detected, det.reason
    distance_m = -v.p_CinR_m[2]
    assert np.linalg.norm(det.p_CinR_m - v.p_CinR_m) < 1e-3 * distance_m
    dR = det.R_CtoR.T @ v.R_CtoR
    assert math.degrees(math.acos(min(1.0, (np.trace(dR) - 1) / 2))) < 0.05


def test_the_first_warm_up_view_is_detected_for_every_builtin_camera_and_marker():
    """What the camera worker relies on: one of the warm-up views is found (it tries them in
    turn), so the late stages have run before the first frame."""
    for camera in ("sztaki-narrow", "sztaki-wide", "c2land"):
        for marker in ("septfonds", "loan09"):
            cam, mk = load_camera(camera), load_marker(marker)
            det = MarkerDetector(cam, mk)
            found = [f for f in WARM_UP_FILLS if det.detect(synthetic_view(cam, mk, fill=f).image)
                     .detected]
            assert found, (camera, marker)


def test_bad_arguments_are_refused():
    cam, mk = load_camera("c2land"), load_marker("septfonds")
    with pytest.raises(ValueError, match="fill"):
        synthetic_view(cam, mk, fill=0.0)
    with pytest.raises(ValueError, match="noise_sigma"):
        synthetic_view(cam, mk, noise_sigma=-1.0)


def test_close_shallow_views_of_the_wide_camera_are_detected():
    """Open until 2026-12-15 (docs/vision.md, open findings): the bars' sides slant strongly in
    the image, the transposed scan's near and far edges ran on into them (bent chains, now
    split into their straight pieces) and the matcher charged the axes' convergence."""
    cam, mk = load_camera("sztaki-wide"), load_marker("septfonds")
    det = MarkerDetector(cam, mk)
    for fill in (0.25, 0.3, 0.35):  # 87, 72, 62 m on a 3 deg path
        v = synthetic_view(cam, mk, fill=fill, glide_deg=3.0)
        d = det.detect(v.image)
        assert d.detected, (fill, d.reason)
        distance_m = -v.p_CinR_m[2]
        assert np.linalg.norm(d.p_CinR_m - v.p_CinR_m) < 1e-3 * distance_m, fill
        dR = d.R_CtoR.T @ v.R_CtoR
        assert math.degrees(math.acos(min(1.0, (np.trace(dR) - 1) / 2))) < 0.05, fill


def test_the_same_close_views_at_5_deg_are_detected():
    cam, mk = load_camera("sztaki-wide"), load_marker("septfonds")
    det = MarkerDetector(cam, mk)
    for fill in (0.25, 0.3, 0.35):
        assert det.detect(synthetic_view(cam, mk, fill=fill, glide_deg=5.0).image).detected, fill
