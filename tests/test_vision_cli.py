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


def test_detect_reports_a_damaged_jpeg_on_its_line(tmp_path, capfd):
    cam_file, good, *_ = _setup(tmp_path)
    jpg = bytearray(cv2.imencode(".jpg", cv2.imread(str(good)))[1].tobytes())
    jpg[-2:-2] = bytes(16)  # stray bytes before the end marker: decodes, with a codec warning
    damaged = tmp_path / "damaged.jpg"
    damaged.write_bytes(bytes(jpg))
    assert main(["detect", str(good), str(damaged), "--camera", str(cam_file),
                 "--marker", "septfonds", "--json"]) == 0
    out = capfd.readouterr()
    a, b = (json.loads(s) for s in out.out.strip().splitlines())
    assert a["warnings"] == [] and any("Corrupt JPEG" in w for w in b["warnings"])
    assert "Corrupt JPEG" not in out.err  # on the image's line, not printed by libjpeg
    assert main(["detect", str(damaged), "--camera", str(cam_file), "--marker", "septfonds"]) == 0
    assert "decoded with warnings: Corrupt JPEG" in capfd.readouterr().out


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


def _approach(errors_by_distance, free=2, false=0):
    from vision.evaluation import Evaluation, FrameResult

    ev = Evaluation(runway_free_frames=free, false_detections=false)
    for d, e in errors_by_distance:
        det = e is not None
        err = np.array([e, -e, 0.0, 0.0, 0.0, 0.0]) if det else np.full(6, np.nan)
        ev.frames.append(FrameResult(float(d), True, True, det, err, 5.0,
                                     "" if det else "no marker"))
    return ev


def test_pooled_summary_pools_the_frames_of_every_approach_per_bin():
    from vision.evaluation import pooled_summary

    # two approaches with opposite altitude biases in 50-100 m: each alone has |bias| > std,
    # pooled the bias is their mean and the std holds the change between them
    a = _approach([(60, 0.10), (70, 0.12), (80, 0.11), (150, 0.2), (450, None), (520, 0.3)],
                  free=3, false=1)
    b = _approach([(60, -0.05), (70, -0.07), (150, 0.4), (250, 0.5)])
    s = pooled_summary([a, b], [7, 8])
    pooled = np.array([0.10, 0.12, 0.11, -0.05, -0.07])
    b50 = s["bins"][0]
    assert b50["frames"] == 5 and b50["detection_rate"] == 1.0
    assert np.isclose(b50["altitude_m"]["bias"], pooled.mean())
    assert np.isclose(b50["altitude_m"]["std"], pooled.std(ddof=1))
    assert np.isclose(b50["lateral_m"]["bias"], -pooled.mean())
    assert s["bins"][4]["detection_rate"] == 0.0  # only a's miss at 450 m
    assert s["frames"] == 10 and s["false_detections"] == 1 and s["runway_free_frames"] == 5
    # each approach keeps its own figures; pooled continuity is the worst approach's
    ea, eb = s["approaches"]
    assert ea["seed"] == 7 and ea["continuous_from_m"] == 150.0 and ea["first_detection_m"] == 520.0
    assert eb["seed"] == 8 and eb["continuous_from_m"] == 250.0
    assert np.isclose(ea["bins"][0]["altitude_m"]["bias"], 0.11)
    assert np.isclose(eb["bins"][0]["altitude_m"]["std"], np.std([-0.05, -0.07], ddof=1))
    assert s["continuous_from_m"] == 150.0 and s["first_detection_m"] == 250.0
    assert s["missed"] == [[7, 450.0, "no marker"]]
    json.dumps(s, allow_nan=False)


def test_pooled_summary_has_no_continuity_when_one_approach_never_detects():
    from vision.evaluation import pooled_summary

    a = _approach([(60, 0.1), (70, 0.1)])
    b = _approach([(60, None), (70, None)])
    s = pooled_summary([a, b], [1, 2])
    assert s["continuous_from_m"] is None and s["first_detection_m"] is None
    assert s["bins"][0]["detection_rate"] == 0.5


def test_evaluate_approaches_refuses_bad_arguments():
    import pytest

    from vision.evaluation import evaluate_approaches, pooled_summary

    with pytest.raises(ValueError, match="empty"):
        evaluate_approaches(None, [])
    with pytest.raises(ValueError, match="distinct"):
        evaluate_approaches(None, [1, 1])
    with pytest.raises(ValueError, match="workers"):
        evaluate_approaches(None, [1], workers=0)
    with pytest.raises(ValueError, match="one seed per"):
        pooled_summary([_approach([(60, 0.1)])], [1, 2])


def test_evaluate_vision_over_two_approaches(capsys):
    # the last 110 m of two approaches, every 4th frame, 2 runway-free frames each
    status = main(["evaluate-vision", "--scenario", "septfonds-narrow", "--seed", "4",
                   "--approaches", "2", "--max-distance-m", "110", "--every", "4",
                   "--runway-free", "2", "--json"])
    assert status == 0
    s = json.loads(capsys.readouterr().out)
    assert [a["seed"] for a in s["approaches"]] == [4, 5]
    assert s["runway_free_frames"] >= 4 and s["false_detections"] == 0
    b50 = s["bins"][0]
    per = [a["bins"][0] for a in s["approaches"]]
    assert b50["frames"] == sum(p["frames"] for p in per) > 0
    detected = sum(p["frames"] * p["detection_rate"] for p in per)
    assert np.isclose(b50["detection_rate"] * b50["frames"], detected) and detected >= 6
    misses = [m for a in s["approaches"] for m in a["missed"]]
    missed_in_bins = sum(b["frames"] * (1 - b["detection_rate"]) for b in s["bins"] if b["frames"])
    assert len(s["missed"]) == len(misses) == round(missed_in_bins)
    assert abs(b50["altitude_m"]["bias"]) < 0.05 and b50["altitude_m"]["std"] < 0.05
    # the two approaches differ (their own ground texture and noise)
    assert per[0]["altitude_m"]["bias"] != per[1]["altitude_m"]["bias"]
    assert main(["evaluate-vision", "--scenario", "septfonds-narrow", "--approaches", "0"]) == 2
    assert main(["evaluate-vision", "--scenario", "septfonds-narrow", "--workers", "0"]) == 2
