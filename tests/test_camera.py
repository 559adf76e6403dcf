"""Tests of datasets.camera: closed forms, round trips, Jacobians, OpenCV cross-checks, bad files."""

from __future__ import annotations

import math
import tempfile
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from datasets.camera import (
    Camera,
    CameraExtrinsics,
    CameraIntrinsics,
    CameraValueError,
    camera_to_toml,
    load_camera,
)
from datasets.errors import ConfigError
from datasets.frames import R_BtoC_from_mount, R_from_euler

SETTINGS = settings(max_examples=60, deadline=None)

#: A camera with skew and visible barrel distortion, monotonic over its image.
DISTORTED = CameraIntrinsics(
    1280, 1024, 1000.0, 1010.0, 630.2, 515.7, skew_px=2.5, k1=-0.25, k2=0.06
)
SKEWLESS = CameraIntrinsics(1280, 1024, 1000.0, 1010.0, 630.2, 515.7, k1=-0.25, k2=0.06)
BUILTINS = ["sztaki-narrow", "sztaki-wide", "c2land"]


# --- strategies ----------------------------------------------------------------------------------
@st.composite
def intrinsics(draw: st.DrawFn, skew: bool = True) -> CameraIntrinsics:
    w = draw(st.integers(64, 4096))
    h = draw(st.integers(64, 4096))
    fx = draw(st.floats(0.5, 3.0)) * w
    fy = fx * draw(st.floats(0.8, 1.25))
    cx = draw(st.floats(0.3, 0.7)) * (w - 1)
    cy = draw(st.floats(0.3, 0.7)) * (h - 1)
    s = draw(st.floats(-3.0, 3.0)) if skew else 0.0
    k1 = draw(st.floats(-0.3, 0.3))
    k2 = draw(st.floats(-0.1, 0.1))
    try:
        return CameraIntrinsics(w, h, fx, fy, cx, cy, s, k1, k2)
    except CameraValueError:
        assume(False)
        raise  # unreachable


def pixels_in(cam: CameraIntrinsics, fu: float, fv: float) -> np.ndarray:
    return np.array([-0.5 + fu * cam.width_px, -0.5 + fv * cam.height_px])


unit = st.floats(0.0, 1.0)
angles_deg = st.floats(-180.0, 180.0)


# --- closed forms --------------------------------------------------------------------------------
@pytest.mark.parametrize("cam", [DISTORTED, SKEWLESS, load_camera("sztaki-narrow").intrinsics])
def test_optical_axis_projects_to_principal_point(cam: CameraIntrinsics) -> None:
    uv, in_front = cam.project([0.0, 0.0, 37.0])
    assert in_front
    np.testing.assert_allclose(uv, [cam.cx_px, cam.cy_px], atol=1e-12)
    np.testing.assert_allclose(cam.unproject([cam.cx_px, cam.cy_px]), [0.0, 0.0, 1.0], atol=1e-15)


@pytest.mark.parametrize(
    "name, width, height, fov_h_deg",
    [
        ("sztaki-narrow", 2048, 1536, 32.8),
        ("sztaki-wide", 2048, 1536, 60.97),
        ("c2land", 1280, 1024, 63.35),
    ],
)
def test_builtin_values(name: str, width: int, height: int, fov_h_deg: float) -> None:
    cam = load_camera(name)
    k = cam.intrinsics
    assert cam.name == name
    assert (k.width_px, k.height_px) == (width, height)
    assert abs(k.fov_h_deg - fov_h_deg) < 0.05
    assert (k.cx_px, k.cy_px) == ((width - 1) / 2, (height - 1) / 2)
    assert (k.skew_px, k.k1, k.k2) == (0.0, 0.0, 0.0)
    assert cam.extrinsics == CameraExtrinsics()
    # Square pixels: vertical FOV follows from the horizontal one and the aspect ratio.
    assert abs(k.fx_px / k.fy_px - 1.0) < 1e-4
    fov_v = 2 * math.degrees(math.atan(height / width * math.tan(math.radians(k.fov_h_deg) / 2)))
    assert abs(k.fov_v_deg - fov_v) < 0.01


def test_sztaki_focal_lengths_from_sensor_size() -> None:
    narrow, wide = load_camera("sztaki-narrow").intrinsics, load_camera("sztaki-wide").intrinsics
    assert narrow.fx_px == pytest.approx(12 / 7.065 * 2048) and narrow.fy_px == pytest.approx(
        12 / 5.299 * 1536
    )
    assert wide.fx_px == pytest.approx(6 / 7.065 * 2048) and wide.fy_px == pytest.approx(
        6 / 5.299 * 1536
    )


def test_K_and_pinhole_closed_form() -> None:
    K = DISTORTED.K
    np.testing.assert_array_equal(K, [[1000.0, 2.5, 630.2], [0.0, 1010.0, 515.7], [0.0, 0.0, 1.0]])
    p = np.array([0.3, -0.2, 2.0])
    uv, _ = DISTORTED.project_undistorted(p)
    np.testing.assert_allclose(uv, (K @ (p / p[2]))[:2], rtol=1e-15)
    # Distorted: x_d = x (1 + k1 r^2 + k2 r^4).
    x, y = p[:2] / p[2]
    s = 1 + DISTORTED.k1 * (x * x + y * y) + DISTORTED.k2 * (x * x + y * y) ** 2
    np.testing.assert_allclose(DISTORTED.project(p)[0], (K @ [x * s, y * s, 1.0])[:2], rtol=1e-15)


def test_not_in_front_is_nan_and_masked() -> None:
    p = np.array([[0.1, 0.2, 5.0], [0.1, 0.2, 0.0], [0.1, 0.2, -3.0], [0.1, 0.2, 1e-10]])
    for fn in (DISTORTED.project, DISTORTED.project_undistorted):
        uv, in_front = fn(p)
        assert in_front.tolist() == [True, False, False, False]
        assert np.all(np.isfinite(uv[0])) and np.all(np.isnan(uv[1:]))
    for jac in (DISTORTED.project_jacobian, DISTORTED.project_undistorted_jacobian):
        J = jac(p)
        assert np.all(np.isfinite(J[0])) and np.all(np.isnan(J[1:]))


def test_vectorised_shapes_and_inputs_not_mutated() -> None:
    rng = np.random.default_rng(1)
    p = rng.normal(size=(2, 4, 3)) + [0.0, 0.0, 6.0]
    p.flags.writeable = False  # any in-place write raises
    uv, in_front = DISTORTED.project(p)
    assert uv.shape == (2, 4, 2) and in_front.shape == (2, 4)
    assert DISTORTED.project_jacobian(p).shape == (2, 4, 2, 3)
    assert DISTORTED.unproject(uv).shape == (2, 4, 3)
    assert DISTORTED.undistort_pixels(uv).shape == (2, 4, 2)
    assert DISTORTED.in_image(uv).shape == (2, 4)
    uv.flags.writeable = False
    DISTORTED.undistort_pixels(uv)
    DISTORTED.distort_pixels(uv)
    ext = CameraExtrinsics.from_mount_deg(1.0, -5.0, 2.0, [0.5, 0.0, 0.1])
    ext.camera_to_body(ext.body_to_camera(p))
    with pytest.raises(ValueError, match="shape"):
        DISTORTED.project(np.zeros((4, 2)))


def test_in_image_edges_and_margin() -> None:
    cam = CameraIntrinsics(100, 50, 80.0, 80.0, 49.5, 24.5)
    uv = np.array(
        [[-0.5, -0.5], [99.5, 49.5], [-0.6, 10.0], [10.0, 49.6], [np.nan, 1.0], [5.0, 5.0]]
    )
    assert cam.in_image(uv).tolist() == [True, True, False, False, False, True]
    assert cam.in_image(uv, margin_px=5.5).tolist() == [False, False, False, False, False, True]


def test_points_beyond_distortion_fold_are_nan() -> None:
    # Barrel distortion folds at r_max = sqrt(-1 / (3 k1)) = 1.29 (k2 = 0); the image is inside.
    cam = CameraIntrinsics(640, 480, 600.0, 600.0, 319.5, 239.5, k1=-0.2)
    assert cam.r_max == pytest.approx(math.sqrt(1 / 0.6))
    uv, in_front = cam.project([[1.0, 0.0, 1.0], [3.0, 0.0, 1.0]])  # r = 1 and r = 3
    assert in_front.all() and np.isfinite(uv[0]).all() and np.isnan(uv[1]).all()
    assert np.isnan(cam.project_jacobian([3.0, 0.0, 1.0])).all()
    assert np.isnan(cam.distort_pixels([319.5 + 600.0 * 3.0, 239.5])).all()
    # A distorted radius larger than the model can produce has no undistortion.
    assert np.isnan(cam.undistort_pixels([319.5 + 600.0 * 2.0, 239.5])).all()
    assert np.isnan(cam.unproject([319.5 + 600.0 * 2.0, 239.5])).all()


def test_negative_mount_pitch_looks_down() -> None:
    cam = Camera(
        "c",
        CameraIntrinsics(640, 480, 500.0, 500.0, 319.5, 239.5),
        CameraExtrinsics.from_mount_deg(0.0, -10.0, 0.0),
    )
    # A point straight ahead (body x) appears above the image centre when the camera looks down.
    uv, _ = cam.intrinsics.project(cam.extrinsics.body_to_camera([100.0, 0.0, 0.0]))
    assert uv[1] < 239.5
    assert uv[0] == pytest.approx(319.5)
    # A point 10 deg below the body x axis is on the optical axis.
    d = [math.cos(math.radians(10)), 0.0, math.sin(math.radians(10))]
    np.testing.assert_allclose(cam.extrinsics.body_to_camera(d), [0.0, 0.0, 1.0], atol=1e-15)


# --- round trips ---------------------------------------------------------------------------------
@SETTINGS
@given(intrinsics(), unit, unit, st.floats(0.01, 1e4))
def test_unproject_then_project_gives_pixel(
    cam: CameraIntrinsics, fu: float, fv: float, depth: float
) -> None:
    uv = pixels_in(cam, fu, fv)
    ray = cam.unproject(uv)
    assert abs(np.linalg.norm(ray) - 1.0) < 1e-14 and ray[2] > 0.0
    uv2, in_front = cam.project(depth * ray)
    assert in_front
    np.testing.assert_allclose(uv2, uv, atol=1e-8 * max(1.0, cam.fx_px / 1e3))


@SETTINGS
@given(intrinsics(), st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(0.01, 1e4))
def test_project_then_unproject_gives_ray(
    cam: CameraIntrinsics, x: float, y: float, depth: float
) -> None:
    p = depth * np.array([x, y, 1.0])
    uv, in_front = cam.project(p)
    assert in_front
    assume(np.all(np.isfinite(uv)))  # NaN only beyond the fold
    np.testing.assert_allclose(cam.unproject(uv), p / np.linalg.norm(p), atol=1e-11)


@SETTINGS
@given(intrinsics(), unit, unit)
def test_undistort_then_distort(cam: CameraIntrinsics, fu: float, fv: float) -> None:
    uv = pixels_in(cam, fu, fv)
    und = cam.undistort_pixels(uv)
    assert np.all(np.isfinite(und))  # unique undistortion everywhere in the image
    np.testing.assert_allclose(cam.distort_pixels(und), uv, atol=1e-12 * cam.fx_px * 4)


@SETTINGS
@given(intrinsics(), st.floats(-1.5, 1.5), st.floats(-1.5, 1.5))
def test_distort_then_undistort(cam: CameraIntrinsics, x: float, y: float) -> None:
    uv = cam.project_undistorted([x, y, 1.0])[0]
    dist = cam.distort_pixels(uv)
    assume(np.all(np.isfinite(dist)))
    np.testing.assert_allclose(cam.undistort_pixels(dist), uv, atol=1e-12 * cam.fx_px * 4)


@SETTINGS
@given(
    angles_deg,
    st.floats(-89.0, 89.0),
    angles_deg,
    st.lists(st.floats(-10.0, 10.0), min_size=3, max_size=3),
    st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
)
def test_extrinsics_round_trip(
    roll: float, pitch: float, yaw: float, p_CinB: list[float], p_inB: list[float]
) -> None:
    ext = CameraExtrinsics.from_mount_deg(roll, pitch, yaw, p_CinB)
    p_inC = ext.body_to_camera(p_inB)
    np.testing.assert_allclose(ext.camera_to_body(p_inC), p_inB, atol=1e-9)
    np.testing.assert_allclose(
        np.linalg.norm(p_inC), np.linalg.norm(np.subtract(p_inB, p_CinB)), rtol=1e-12, atol=1e-9
    )
    again = CameraExtrinsics.from_mount_deg(*ext.mount_deg, p_CinB_m=p_CinB)
    np.testing.assert_allclose(again.R_BtoC, ext.R_BtoC, atol=1e-12)


@SETTINGS
@given(
    intrinsics(),
    angles_deg,
    st.floats(-90.0, 90.0),
    angles_deg,
    st.lists(st.floats(-10.0, 10.0), min_size=3, max_size=3),
    st.text(st.characters(codec="utf-8"), min_size=1, max_size=20),
)
def test_toml_round_trip(
    cam: CameraIntrinsics, roll: float, pitch: float, yaw: float, p_CinB: list[float], name: str
) -> None:
    camera = Camera(name, cam, CameraExtrinsics.from_mount_deg(roll, pitch, yaw, p_CinB))
    text = camera_to_toml(camera)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cam.toml"
        path.write_text(text, encoding="utf-8")
        back = load_camera(path)
    assert back.name == name
    assert back.intrinsics == cam  # floats are written exactly
    np.testing.assert_array_equal(back.extrinsics.p_CinB_m, camera.extrinsics.p_CinB_m)
    np.testing.assert_allclose(back.extrinsics.R_BtoC, camera.extrinsics.R_BtoC, atol=1e-14)


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_toml_round_trip_is_exact(name: str, tmp_path: Path) -> None:
    cam = load_camera(name)
    path = tmp_path / "x.toml"
    path.write_text(camera_to_toml(cam))
    assert load_camera(path) == cam


def test_name_defaults_to_file_stem(tmp_path: Path) -> None:
    path = tmp_path / "left-wing.toml"
    path.write_text(MINIMAL)
    cam = load_camera(path)
    assert cam.name == "left-wing"
    assert cam.intrinsics.skew_px == cam.intrinsics.k1 == cam.intrinsics.k2 == 0.0
    assert cam.extrinsics == CameraExtrinsics()  # optional table: forward-looking at the origin


def test_example_from_docs_loads(tmp_path: Path) -> None:
    doc = (Path(__file__).resolve().parents[1] / "docs" / "formats" / "camera.md").read_text()
    example = doc.split("```toml\n", 1)[1].split("```", 1)[0]
    path = tmp_path / "doc.toml"
    path.write_text(example)
    cam = load_camera(path)
    assert cam.name == "my-cam"
    np.testing.assert_allclose(cam.extrinsics.mount_deg, [0.0, -5.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(cam.extrinsics.p_CinB_m, [0.5, 0.0, 0.1])


# --- Jacobians -----------------------------------------------------------------------------------
def _central_difference(f, p: np.ndarray, h: float = 1e-6) -> np.ndarray:
    J = np.empty((2, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        J[:, i] = (f(p + d) - f(p - d)) / (2 * h)
    return J


JACOBIANS = [
    pytest.param(lambda c: c.project, lambda c: c.project_jacobian, id="project"),
    pytest.param(
        lambda c: c.project_undistorted, lambda c: c.project_undistorted_jacobian, id="undistorted"
    ),
]


@pytest.mark.parametrize("fn, jac", JACOBIANS)
@pytest.mark.parametrize(
    "cam", [DISTORTED, CameraIntrinsics(640, 480, 500.0, 480.0, 300.0, 250.0, -4.0, 0.1, -0.02)]
)
def test_jacobian_matches_central_differences(fn, jac, cam: CameraIntrinsics) -> None:
    rng = np.random.default_rng(7)
    pts = np.column_stack([rng.uniform(-3, 3, 20), rng.uniform(-2, 2, 20), rng.uniform(2, 20, 20)])
    J = jac(cam)(pts)
    for p, Jp in zip(pts, J):
        num = _central_difference(lambda q: fn(cam)(q)[0], p, h=1e-6 * p[2])
        np.testing.assert_allclose(Jp, num, rtol=1e-6, atol=1e-6 * cam.fx_px / p[2])


# --- OpenCV cross-checks (OpenCV's camera matrix has no skew, so skew_px = 0 here) ---------------
def _cv_dist(cam: CameraIntrinsics) -> np.ndarray:
    return np.array([cam.k1, cam.k2, 0.0, 0.0, 0.0])


@SETTINGS
@given(intrinsics(skew=False))
def test_project_matches_cv2_project_points(cam: CameraIntrinsics) -> None:
    rng = np.random.default_rng(3)
    uv_in = np.column_stack(
        [rng.uniform(-0.5, cam.width_px - 0.5, 50), rng.uniform(-0.5, cam.height_px - 0.5, 50)]
    )
    p = cam.unproject(uv_in) * rng.uniform(1.0, 500.0, (50, 1))
    uv, _ = cam.project(p)
    uv_cv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K, _cv_dist(cam))
    np.testing.assert_allclose(uv, uv_cv.reshape(-1, 2), rtol=0, atol=1e-9 * cam.fx_px)


@SETTINGS
@given(intrinsics(skew=False))
def test_undistort_matches_cv2_undistort_points(cam: CameraIntrinsics) -> None:
    rng = np.random.default_rng(4)
    uv = np.column_stack(
        [rng.uniform(-0.5, cam.width_px - 0.5, 50), rng.uniform(-0.5, cam.height_px - 0.5, 50)]
    )
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-13)
    und_cv = cv2.undistortPoints(
        uv.reshape(-1, 1, 2), cam.K, _cv_dist(cam), P=cam.K, criteria=criteria
    )
    # OpenCV iterates a fixed point to a pixel-level epsilon; ours converges to 1e-12 normalized.
    # Near the fold of strong distortion OpenCV's fixed point can leave the monotonic branch
    # (found: 64 x 264 px, fx 32, k1 0.25, k2 -0.0156: its answer re-distorts to NaN, ours to
    # the input within 6e-14), so it is the reference only where it is an inverse; ours must be
    # one everywhere.
    und_cv = und_cv.reshape(-1, 2)
    ours = cam.undistort_pixels(uv)
    np.testing.assert_allclose(cam.distort_pixels(ours), uv, rtol=0, atol=1e-6)
    with np.errstate(invalid="ignore"):
        cv_ok = np.all(np.abs(cam.distort_pixels(und_cv) - uv) < 1e-6, axis=1)
    assert cv_ok.sum() >= 0.9 * len(uv)  # OpenCV fails only near the fold
    np.testing.assert_allclose(ours[cv_ok], und_cv[cv_ok], rtol=0, atol=1e-6)


def test_undistort_converges_tighter_than_cv2_default() -> None:
    # Strong distortion at the corners: cv2's default 5 iterations is visibly off, ours is exact.
    cam = CameraIntrinsics(2048, 1536, 1100.0, 1100.0, 1023.5, 767.5, k1=-0.3, k2=0.08)
    corner = np.array([[-0.5, -0.5]])
    und = cam.undistort_pixels(corner)
    np.testing.assert_allclose(cam.distort_pixels(und), corner, atol=1e-9)
    tight = cv2.undistortPoints(
        corner.reshape(1, 1, 2),
        cam.K,
        _cv_dist(cam),
        P=cam.K,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-14),
    )
    np.testing.assert_allclose(und, tight.reshape(1, 2), atol=1e-6)


# --- camera pose / world projection --------------------------------------------------------------
def test_project_world_matches_body_chain() -> None:
    ext = CameraExtrinsics.from_mount_deg(2.0, -6.0, 1.0, [1.2, -0.1, 0.3])
    cam = Camera("nose", DISTORTED, ext)
    R_BtoR = R_from_euler(0.05, -0.03, 0.02)  # any attitude
    p_BinR_m = np.array([3.0, -40.0, -900.0])
    pts_R = np.array([[-15.0, 0.0, 0.0], [15.0, 0.0, 0.0], [0.0, 0.0, 300.0]])
    R_CtoR, p_CinR_m = cam.camera_pose(R_BtoR, p_BinR_m)
    uv, in_front = cam.project_world(pts_R, R_CtoR, p_CinR_m)
    p_inB = (pts_R - p_BinR_m) @ R_BtoR  # R_BtoR.T @ (p - p_B) per row
    uv_ref, front_ref = DISTORTED.project(ext.body_to_camera(p_inB))
    np.testing.assert_allclose(uv, uv_ref, rtol=1e-12)
    assert in_front.tolist() == front_ref.tolist()


def test_with_extrinsics_and_value_semantics() -> None:
    a = load_camera("c2land")
    b = a.with_extrinsics(CameraExtrinsics.from_mount_deg(0.0, -3.0, 0.0, [0.5, 0.0, 0.0]))
    assert b.intrinsics == a.intrinsics and b.name == a.name and b != a
    assert load_camera("c2land") == a and hash(load_camera("c2land")) == hash(a)
    assert len({a, b, load_camera("c2land")}) == 2
    with pytest.raises(ValueError):
        b.extrinsics.R_BtoC[0, 0] = 2.0  # read-only
    src = np.array([0.5, 0.0, 0.1])
    ext = CameraExtrinsics(R_BtoC_from_mount(0.0, 0.0, 0.0), src)
    src[0] = 9.0  # the caller's array is copied
    assert ext.p_CinB_m[0] == 0.5
    assert (
        CameraExtrinsics(np.eye(3) @ ext.R_BtoC, np.array([-0.0, 0.0, 0.0])) == CameraExtrinsics()
    )
    assert hash(CameraExtrinsics(ext.R_BtoC, np.array([-0.0, 0.0, 0.0]))) == hash(
        CameraExtrinsics()
    )


# --- validation of values ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"fx_px": -1.0}, "fx_px"),
        ({"fy_px": 0.0}, "fy_px"),
        ({"fx_px": float("nan")}, "fx_px"),
        ({"k1": float("inf")}, "k1"),
        ({"width_px": 0}, "width_px"),
        ({"height_px": 480.0}, "height_px"),
        ({"width_px": True}, "width_px"),
        ({"cx_px": 640.0}, "cx_px"),
        ({"cy_px": -0.6}, "cy_px"),
        ({"k1": -0.6}, "k1"),  # folds at r = 0.75 < corner radius 0.8
        ({"k1": 0.1, "k2": -0.5}, "k2"),  # k1 alone would be fine
    ],
)
def test_intrinsics_validation_names_field(kwargs: dict, field: str) -> None:
    base = {"width_px": 640, "height_px": 480, "fx_px": 500.0, "fy_px": 500.0, "cx_px": 319.5}
    args = base | {"cy_px": 239.5} | kwargs
    with pytest.raises(ValueError, match=field) as info:
        CameraIntrinsics(**args)
    assert isinstance(info.value, CameraValueError) and info.value.field == field


def test_extrinsics_validation() -> None:
    with pytest.raises(ValueError, match="orthonormal"):
        CameraExtrinsics(np.eye(3) * 1.01)
    with pytest.raises(ValueError, match="det"):
        CameraExtrinsics(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="p_CinB_m"):
        CameraExtrinsics(np.eye(3), np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="R_BtoC"):
        CameraExtrinsics(np.eye(2))
    with pytest.raises(ValueError, match="name"):
        Camera("", DISTORTED)


# --- bad files -----------------------------------------------------------------------------------
MINIMAL = """\
[camera]
width_px = 640
height_px = 480
fx_px = 500.0
fy_px = 500.0
cx_px = 319.5
cy_px = 239.5
"""


@pytest.mark.parametrize(
    "text, key, reason",
    [
        (MINIMAL.replace("fx_px = 500.0\n", ""), "camera.fx_px", "missing"),
        ("name = 'x'\n", "camera", "missing"),
        (MINIMAL.replace("fx_px = 500.0", 'fx_px = "500"'), "camera.fx_px", "number"),
        (MINIMAL.replace("width_px = 640", "width_px = 640.0"), "camera.width_px", "integer"),
        (MINIMAL.replace("fx_px = 500.0", "fx_px = -500.0"), "camera.fx_px", "positive"),
        (MINIMAL + "focal_mm = 12.0\n", "camera.focal_mm", "unknown key"),
        ("colour = 'red'\n" + MINIMAL, "colour", "unknown key"),
        (MINIMAL + "k1 = -0.6\n", "camera.k1", "monotonic"),
        (MINIMAL + "k1 = 0.1\nk2 = -0.5\n", "camera.k2", "monotonic"),
        (MINIMAL.replace("cx_px = 319.5", "cx_px = 700.0"), "camera.cx_px", "outside"),
        (MINIMAL + "fy_px_ = nan\n", "camera.fy_px_", "unknown key"),
        (MINIMAL.replace("fy_px = 500.0", "fy_px = nan"), "camera.fy_px", "finite"),
        (
            MINIMAL + "[extrinsics]\nR_BtoC_rpy_deg = [0.0, -5.0]\n",
            "extrinsics.R_BtoC_rpy_deg",
            "3",
        ),
        (
            MINIMAL + "[extrinsics]\np_CinB_m = [0.0, 'a', 0.0]\n",
            "extrinsics.p_CinB_m[1]",
            "number",
        ),
        (
            MINIMAL + "[extrinsics]\nR_BtoC_rpy_deg = [0.0, inf, 0.0]\n",
            "extrinsics.R_BtoC_rpy_deg",
            "finite",
        ),
        (MINIMAL + "[extrinsics]\npitch_deg = -5.0\n", "extrinsics.pitch_deg", "unknown key"),
        ("name = ''\n" + MINIMAL, "name", "non-empty"),
        ("name = 3\n" + MINIMAL, "name", "string"),
    ],
)
def test_bad_file_names_file_and_key(text: str, key: str, reason: str, tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_camera(path)
    err = info.value
    assert err.source == str(path) and err.key == key
    assert str(path) in str(err) and key in str(err)
    assert reason in err.reason.lower()


def test_not_toml_file(tmp_path: Path) -> None:
    path = tmp_path / "cam.toml"
    path.write_text("[camera\nwidth_px = 640\n")
    with pytest.raises(ConfigError, match="invalid TOML") as info:
        load_camera(path)
    assert info.value.source == str(path) and info.value.key == "" and str(path) in str(info.value)
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(ConfigError, match="UTF-8") as info:
        load_camera(path)
    assert str(path) in str(info.value)


def test_nonexistent_path_lists_builtins(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="no such file") as info:
        load_camera(path)
    assert str(path) in str(info.value) and info.value.key == ""
    with pytest.raises(ConfigError, match="sztaki-narrow"):
        load_camera("sztaki-medium")


def test_downward_camera_round_trips_without_warning(tmp_path: Path) -> None:
    # Pitch -90 deg is gimbal lock for the mount angles: roll/yaw are not unique, R still is.
    cam = Camera("belly", DISTORTED, CameraExtrinsics.from_mount_deg(30.0, -90.0, 0.0))
    np.testing.assert_allclose(
        cam.extrinsics.body_to_camera([0.0, 0.0, 5.0]), [0, 0, 5], atol=1e-14
    )
    path = tmp_path / "belly.toml"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        path.write_text(camera_to_toml(cam))
    back = load_camera(path)
    np.testing.assert_allclose(back.extrinsics.R_BtoC, cam.extrinsics.R_BtoC, atol=1e-14)
