"""``runwaynav detect`` and ``runwaynav evaluate-vision`` (argument handling; the evaluation
itself is exercised on a short stretch)."""
from __future__ import annotations

import json

import cv2
import numpy as np

from datasets.camera import camera_to_toml
from datasets.runway import load_marker
from runwaynav.cli import main

from test_vision_images import approach_pose, render_marker_image, small_camera

MARKER = load_marker("septfonds")


def _setup(tmp_path):
    cam = small_camera()
    cam_file = tmp_path / "cam.toml"
    cam_file.write_text(camera_to_toml(cam))
    R, p = approach_pose(150.0)
    img, und, _ = render_marker_image(cam, MARKER, R, p)
    good = tmp_path / "frame.png"
    cv2.imwrite(str(good), img)
    empty, _, _ = render_marker_image(cam, MARKER, R, p, with_marker=False)
    none = tmp_path / "empty.png"
    cv2.imwrite(str(none), empty)
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not an image")
    return cam_file, good, none, bad, p, und


def test_detect_json_lines(tmp_path, capsys):
    cam_file, good, none, bad, p, und = _setup(tmp_path)
    status = main(["detect", str(good), str(bad), str(none), "--camera", str(cam_file),
                   "--marker", "septfonds", "--json", "--overlay", str(tmp_path / "ov")])
    lines = capsys.readouterr().out.strip().splitlines()
    assert status == 1  # one unreadable image; the others still ran
    assert len(lines) == 3
    a, b, c = (json.loads(s) for s in lines)
    assert a["image"] == str(good) and a["detected"] and a["reason"] == ""
    assert np.allclose(a["p_CinR_m"], p, atol=0.3)
    assert np.array(a["R_CtoR"]).shape == (3, 3)
    assert set(a["key_features_px"]) == {"left_corner", "right_corner", "vanishing_point"}
    assert np.allclose(np.array(a["bar_corners_px"]), und, atol=0.5)
    assert a["cost"] >= 0 and a["elapsed_ms"] > 0
    assert not b["detected"] and "unreadable" in b["reason"] and b["p_CinR_m"] == [None] * 3
    assert not c["detected"] and c["reason"].startswith("no marker")
    assert (tmp_path / "ov" / "frame_overlay.png").exists()
    assert (tmp_path / "ov" / "empty_overlay.png").exists()


def test_detect_text_output(tmp_path, capsys):
    cam_file, good, none, _, _, _ = _setup(tmp_path)
    assert main(["detect", str(good), str(none), "--camera", str(cam_file),
                 "--marker", "septfonds"]) == 0
    out = capsys.readouterr().out
    assert "frame.png: detected" in out and "empty.png: not detected: no marker" in out


def test_detect_unknown_marker_is_a_one_line_error(tmp_path, capsys):
    cam_file, good, *_ = _setup(tmp_path)
    assert main(["detect", str(good), "--camera", str(cam_file), "--marker", "nowhere"]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_evaluate_vision_rejects_bad_arguments(capsys):
    assert main(["evaluate-vision", "--scenario", "septfonds-narrow", "--seed", "-1"]) == 2
    assert main(["evaluate-vision", "--scenario", "septfonds-narrow", "--every", "0"]) == 2
    assert main(["evaluate-vision", "--scenario", "no-such-scenario"]) == 2


def test_evaluation_summary_bins_and_continuity():
    from vision.evaluation import Evaluation, FrameResult, format_table

    ev = Evaluation()
    err = np.array([0.1, -0.2, 0.3, 0.01, 0.02, 0.03])
    # detected from 60 to 400 m, a miss at 450 m, detected again at 520 m, one runway-free frame
    for d, det in ((60, True), (80, True), (150, True), (400, True), (450, False), (520, True)):
        ev.frames.append(FrameResult(float(d), True, True, det, err if det else np.full(6, np.nan),
                                     5.0))
    ev.frames.append(FrameResult(700.0, False, False, False, np.full(6, np.nan), 5.0))
    ev.runway_free_frames, ev.false_detections = 4, 1
    s = ev.summary()
    b50 = s["bins"][0]
    assert b50["bin_m"] == [50.0, 100.0] and b50["frames"] == 2 and b50["detection_rate"] == 1.0
    assert b50["altitude_m"]["bias"] == 0.1 and b50["altitude_m"]["std"] == 0.0
    assert s["bins"][4]["detection_rate"] == 0.5  # 400-500 m: 400 detected, 450 missed
    assert s["first_detection_m"] == 520.0 and s["continuous_from_m"] == 400.0
    assert s["false_detections"] == 1 and s["runway_free_frames"] == 5
    assert "altitude [m] bias" in format_table(s)
    json.dumps(s, allow_nan=False)  # valid JSON


def test_evaluation_counts_wrong_readings_per_bin_and_beyond_600_m():
    from vision.evaluation import WRONG_READING_PX, Evaluation, FrameResult, corner_error_px

    truth = np.arange(48, dtype=float).reshape(6, 4, 2)
    found = truth.copy()
    found[[0, 3]] = np.nan
    assert corner_error_px(found, truth) == 0.0
    assert corner_error_px(found + [3.0, 4.0], truth) == 5.0
    assert np.isnan(corner_error_px(np.full((6, 4, 2), np.nan), truth))
    ev = Evaluation()
    err = np.zeros(6)
    for d, det, ce in ((450, True, 0.3), (650, True, 0.4), (660, True, 8.0), (720, False, np.nan),
                       (910, True, WRONG_READING_PX + 0.1), (930, True, WRONG_READING_PX)):
        ev.frames.append(FrameResult(float(d), True, True, det, err, 5.0, "", 6.0, ce))
    s = ev.summary()
    assert s["wrong_readings"] == 2 and s["bins"][4]["wrong_readings"] == 0
    far = {tuple(b["bin_m"]): b for b in s["far_bins"]}
    assert list(far) == [(600.0, 700.0), (700.0, 800.0), (800.0, 900.0), (900.0, 1000.0)]
    assert far[(600.0, 700.0)]["detections"] == 2 and far[(600.0, 700.0)]["wrong_readings"] == 1
    assert far[(700.0, 800.0)]["frames"] == 1 and far[(700.0, 800.0)]["detections"] == 0
    assert far[(900.0, 1000.0)]["wrong_readings"] == 1
    assert far[(900.0, 1000.0)]["nees"] == {"mean": 6.0, "median": 6.0}
    json.dumps(s, allow_nan=False)


def test_frame_error_convention():
    from datasets.render.renderer import camera_pose_on_approach
    from vision.evaluation import frame_error

    R0, p0 = camera_pose_on_approach(300.0, 20.0, 1.0, 0.0, -3.0, 0.0)
    R1, p1 = camera_pose_on_approach(300.5, 20.2, 1.1, 0.1, -3.0, 0.2)
    e = frame_error(R1, p1, R0, p0)
    # altitude = -Y_R (0.2 m higher), lateral = X_R, longitudinal = Z_R (0.5 m farther: -0.5)
    assert np.allclose(e[:3], [0.2, 0.1, -0.5])
    assert np.allclose(e[3:], [0.1, 0.0, 0.2], atol=1e-9)
