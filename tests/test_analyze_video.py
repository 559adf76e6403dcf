"""``runwaynav analyze LOG --video FILE`` end to end (issue 9): a recorded video synchronised with
the log through its camera triggers, the detector's fixes fused, the report's video section.

A short simulated approach (septfonds, a half-resolution copy of the wide camera, frames within
220 m of the threshold) is rendered; its frames become an MJPG ``.avi`` at the camera's 10 Hz
(container times 0, 100, 200 ms ...), its IMU / GNSS / baro a tlog (times shifted by
``TLOG_BOOT_OFFSET_NS``) holding the rendered frames' CAMERA_TRIGGERs with two of them lost.
The true offset (log time - frame time) is then the first frame's simulation time + 10 s.
"""
import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from datasets.logs.dataflash_writer import records_to_dataflash
from datasets.records import CameraExposure, CameraFrame
from runwaynav.cli import main
from runwaynav.mavlink_out import TLOG_BOOT_OFFSET_NS, records_to_tlog
from runwaynav.report import fmt

LOST_TRIGGERS = (7, 23)  # positions among the rendered frames' triggers


@pytest.fixture(scope="module")
def approach(tmp_path_factory):
    from datasets.camera import Camera, CameraIntrinsics, camera_to_toml
    from datasets.render import Renderer, RenderHook
    from datasets.scenario import load_scenario
    from datasets.simulator import simulate
    from runwaynav.pipeline import _RangeHook

    tmp = tmp_path_factory.mktemp("analyze_video")
    sc = load_scenario("septfonds-wide")
    co = sc.cameras[0]
    i = co.camera.intrinsics
    half = CameraIntrinsics(i.width_px // 2, i.height_px // 2, i.fx_px / 2, i.fy_px / 2,
                            (i.width_px // 2 - 1) / 2, (i.height_px // 2 - 1) / 2)
    cam = Camera("wide", half, co.camera.extrinsics)
    sc = replace(sc, start_distance_m=240.0, ils=None, cameras=(replace(co, camera=cam),),
                 gnss=replace(sc.gnss, latency_ms=0.0, latency_jitter_ms=0.0))
    hook = RenderHook({cam.name: Renderer(cam, sc.runway, sc.render[0], seed=sc.seed * 16)})
    result = simulate(sc, image_hook=_RangeHook(hook, 220.0))
    frames = [r for r in result.records if isinstance(r, CameraFrame)]
    ids = [f.frame_id for f in frames]
    assert len(frames) >= 40 and ids == list(range(ids[0], ids[0] + len(ids)))
    assert set(np.diff([f.t_ns for f in frames])) == {100_000_000}
    video = tmp / "approach.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0,
                        (half.width_px, half.height_px))
    assert w.isOpened()
    for f in frames:
        w.write(cv2.imdecode(np.frombuffer(f.data, np.uint8), cv2.IMREAD_COLOR))
    w.release()
    telemetry = [r for r in result.records if not isinstance(r, (CameraExposure, CameraFrame))
                 and type(r).__name__ != "VisionFix"]
    triggers = [r for r in result.records if isinstance(r, CameraExposure) and r.frame_id in ids]
    kept = [t for k, t in enumerate(triggers) if k not in LOST_TRIGGERS]
    tlog = tmp / "flight.tlog"
    counts = records_to_tlog(telemetry + kept, tlog)
    assert counts["CAMERA_TRIGGER"] == len(frames) - len(LOST_TRIGGERS)
    plain = tmp / "plain.tlog"
    records_to_tlog(telemetry, plain)
    dataflash = tmp / "flight.bin"  # the same flight as an autopilot's DataFlash log, CAM events
    df_counts = records_to_dataflash(telemetry + kept, dataflash, boot_offset_ns=TLOG_BOOT_OFFSET_NS)
    assert df_counts["CAM"] == counts["CAMERA_TRIGGER"]
    # and as the simulator's own MCAP (with truth, on simulation time), without its images and
    # fixes (the video is the camera here)
    mcap = replace(result, records=telemetry + kept).write_mcap(tmp / "flight.mcap")
    camera = tmp / "wide.toml"
    camera.write_text(camera_to_toml(cam))
    return {"frames": frames, "video": video, "tlog": tlog, "plain": plain, "dataflash": dataflash, "mcap": mcap,
            "camera": str(camera), "result": result, "tmp": tmp,
            "true_offset_ms": (frames[0].t_ns + TLOG_BOOT_OFFSET_NS) / 1e6}


@pytest.fixture(scope="module")
def analysed(approach):
    out = approach["tmp"] / "out"
    assert main(["analyze", str(approach["tlog"]), "--out", str(out), "--runway", "septfonds",
                 "--video", str(approach["video"]), "--camera", approach["camera"],
                 "--no-ekf"]) == 0
    return json.loads((out / "summary.json").read_text()), (out / "report.html").read_text(), out


def test_offset_is_estimated_from_the_triggers(approach, analysed):
    s, _, _ = analysed
    v, n = s["video"], len(approach["frames"])
    c = v["clock"]
    assert c["mode"] == "camera_trigger" and c["triggers_in_log"] == n - len(LOST_TRIGGERS)
    # frame times are whole 100 ms, trigger times whole microseconds: the fit is exact to ~1 us
    assert c["offset_ms"] == pytest.approx(approach["true_offset_ms"], abs=0.01)
    assert c["offset_sigma_ms"] < 0.01 and abs(c["drift_ppm"]) < 1.0
    p = c["pairing"]
    assert c["pairs_used"] == n - len(LOST_TRIGGERS) and c["pairs_rejected"] == 0
    assert p["frames_without_trigger"] == len(LOST_TRIGGERS) and p["triggers_without_frame"] == 0
    assert p["period_ms"] == pytest.approx(100.0, abs=0.01)


def test_the_fixes_are_fused_and_the_state_follows_the_truth(approach, analysed):
    from mcap.reader import make_reader

    s, _, out = analysed
    v, n = s["video"], len(approach["frames"])
    assert v["frames"] == v["processed"] == n and v["detected"] >= 0.8 * n
    vision = s["measurements"]["ours (graph)"]["vision"]
    assert vision["fused"] == v["fused"] >= 0.8 * v["detected"], vision
    assert s["measurements"]["ours (graph)"]["camera_exposure"]["fused"] >= 0.9 * n
    truth = {t.t_ns: t.p_BinN_m for t in approach["result"].truth}
    err = []
    with open(out / "result.mcap", "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=["/fusion/state"]):
            d = json.loads(msg.data)
            t = d["t_ns"] - TLOG_BOOT_OFFSET_NS
            if t >= approach["frames"][0].t_ns and t in truth:
                err.append(float(np.linalg.norm(np.array(d["p_BinN_m"]) - truth[t])))
    assert len(err) > 200 and max(err) < 3.0
    # the fixes against the fused solution: per distance bin, the seed's bins
    ve = v["vision_errors"]
    bins = {tuple(b["bin_m"]): b for b in ve["bins"]}
    assert [k for k in bins] == [(50.0, 100.0), (100.0, 200.0), (200.0, 300.0), (300.0, 400.0),
                                 (400.0, 500.0), (500.0, 600.0)]
    near = bins[(100.0, 200.0)]
    assert near["frames"] >= 20 and near["detection_rate"] > 0.8 and near["fused"] > 0
    for axis in ("altitude_m", "lateral_m", "longitudinal_m"):
        assert abs(near[axis]["bias"]) < 1.0 and 0.0 < near[axis]["std"] < 2.0, (axis, near[axis])
    assert bins[(400.0, 500.0)]["frames"] == 0 and bins[(400.0, 500.0)]["detection_rate"] is None
    assert ve["fixes_compared"] >= 0.9 * v["detected"]


@pytest.mark.parametrize("kind", ["dataflash", "mcap"])
def test_dataflash_and_mcap_logs_give_the_same_clock_and_fixes(approach, analysed, kind):
    """The same flight as a DataFlash ``.bin`` (IMU, BARO, GPS + GPA, CAM events) and as the
    simulator's MCAP (its CameraExposure records, simulation time): the clock comes from their
    exposures and the analysis equals the tlog's (the tlog and the .bin carry float32 values,
    the MCAP float64; the MCAP's times are not shifted by the tlog's boot offset)."""
    s_tlog, _, _ = analysed
    out = approach["tmp"] / f"out_{kind}"
    assert main(["analyze", str(approach[kind]), "--out", str(out), "--runway",
                 "septfonds", "--video", str(approach["video"]), "--camera", approach["camera"],
                 "--no-ekf"]) == 0
    s = json.loads((out / "summary.json").read_text())
    c, ct = s["video"]["clock"], s_tlog["video"]["clock"]
    assert c["mode"] == "camera_trigger" and c["triggers_in_log"] == ct["triggers_in_log"]
    shift_ms = TLOG_BOOT_OFFSET_NS / 1e6 if kind == "mcap" else 0.0
    assert c["offset_ms"] == pytest.approx(approach["true_offset_ms"] - shift_ms, abs=0.01)
    assert (c["pairs_used"], c["pairs_rejected"]) == (ct["pairs_used"], ct["pairs_rejected"])
    assert {k: v for k, v in c["pairing"].items() if k != "offset_ms"} == pytest.approx(
        {k: v for k, v in ct["pairing"].items() if k != "offset_ms"}, abs=1e-6)
    v, vt = s["video"], s_tlog["video"]
    assert (v["frames"], v["processed"], v["detected"]) == (vt["frames"], vt["processed"],
                                                          vt["detected"])
    assert abs(v["fused"] - vt["fused"]) <= 2
    near = {tuple(b["bin_m"]): b for b in v["vision_errors"]["bins"]}[(100.0, 200.0)]
    near_t = {tuple(b["bin_m"]): b for b in vt["vision_errors"]["bins"]}[(100.0, 200.0)]
    for axis in ("altitude_m", "lateral_m", "longitudinal_m"):
        # the .bin carries the tlog's float32 values (1e-6 m apart seen); the MCAP float64 ones,
        # so its fused reference differs by a few mm (5.3 mm seen)
        tol = 0.005 if kind == "dataflash" else 0.02
        assert near[axis]["bias"] == pytest.approx(near_t[axis]["bias"], abs=tol), axis
        assert near[axis]["std"] == pytest.approx(near_t[axis]["std"], rel=0.05, abs=tol), axis


def test_report_shows_the_clock_the_table_and_overlays(analysed):
    s, page, _ = analysed
    v = s["video"]
    sec = page.split('id="video"', 1)[1].split("<h2", 1)[0]
    assert 'id="video-clock"' in sec and 'id="vision-table"' in sec and 'id="overlays"' in sec
    assert f"<td>{fmt(v['clock']['offset_ms'])}</td>" in sec
    assert f"<td>{fmt(v['clock']['offset_sigma_ms'])}</td>" in sec
    assert f'<td class="l">trigger pairs used</td><td>{v["clock"]["pairs_used"]}</td>' in sec
    # the Table 1 layout: one row per quantity, one column per bin, the JSON's numbers
    bins = v["vision_errors"]["bins"]
    row = sec.split('<td class="l">altitude [m] bias</td>', 1)[1].split("</tr>", 1)[0]
    assert row == "".join(f"<td>{fmt(b['altitude_m']['bias'])}</td>" for b in bins)
    row = sec.split('<td class="l">detection rate</td>', 1)[1].split("</tr>", 1)[0]
    assert row == "".join(f"<td>{fmt(b['detection_rate'])}</td>" for b in bins)
    # overlays: embedded JPEGs, one per distance bin with detections
    # (bins of the detection's own distance: 50-100, 100-200, 200-300 m here; at most 8 + 1)
    n = sec.count('src="data:image/jpeg;base64,')
    assert 3 <= n <= 9 and sec.count("<figcaption>") == n
    assert sec.count("detected at ") >= 3
    img = sec.split('src="data:image/jpeg;base64,', 1)[1].split('"', 1)[0]
    import base64
    decoded = cv2.imdecode(np.frombuffer(base64.b64decode(img), np.uint8), cv2.IMREAD_COLOR)
    assert decoded is not None and decoded.shape[1] == 640


def test_a_video_that_matches_no_trigger_is_a_clear_error(approach, tmp_path, capsys):
    # the same frames at a third of the rate: every third frame, 100 ms apart in the container
    # (the triggers are 100 ms apart), so 300 ms of flight per 100 ms of video: no clock line
    fast = tmp_path / "fast.avi"
    w = cv2.VideoWriter(str(fast), cv2.VideoWriter_fourcc(*"MJPG"), 3.0, (1024, 768))
    for f in approach["frames"][:12]:
        w.write(cv2.imdecode(np.frombuffer(f.data, np.uint8), cv2.IMREAD_COLOR))
    w.release()
    base = ["analyze", str(approach["tlog"]), "--out", str(tmp_path / "o"), "--runway",
            "septfonds", "--camera", approach["camera"], "--no-ekf"]
    assert main(base + ["--video", str(fast)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]  # after the log reader's warnings: the one-line error
    assert "do not match the log's" in last and "not one trigger per frame" in last
    assert "--video-offset-ms" in last
    # a log without triggers and no offset: says which of the two is needed
    base[1] = str(approach["plain"])
    assert main(base + ["--video", str(approach["video"])]) == 2
    err = capsys.readouterr().err
    assert "no camera trigger events" in err and "--video-offset-ms" in err
    assert "Traceback" not in err
    # a given offset that puts the frames outside the log
    assert main(base + ["--video", str(approach["video"]), "--video-offset-ms", "-60000"]) == 2
    err = capsys.readouterr().err
    assert "cannot be right" in err and "the log spans" in err and "Traceback" not in err
    # video options without --video, and a bad offset, are one-line errors
    assert main(base + ["--video-offset-ms", "5"]) == 2
    assert "only with --video" in capsys.readouterr().err
    assert main(base + ["--video", str(approach["video"]), "--video-offset-ms", "nan"]) == 2
    assert "--video-offset-ms" in capsys.readouterr().err


def test_a_given_offset_wins_and_the_trigger_estimate_is_shown_beside_it():
    import argparse

    from datasets.errors import DatasetError
    from datasets.records import CameraExposure
    from runwaynav.video_analysis import frame_clock

    frames = [k * 50_000_000 for k in range(40)]  # 20 Hz
    trig = [CameraExposure(2_000_000_000 + k * 50_000_000, 2_000_000_000 + k * 50_000_000, "cam0",
                           100 + k, 0.0) for k in range(40) if k != 13]
    args = argparse.Namespace(video="v.avi", log="x.tlog", video_offset_ms=1999.0,
                              video_first_seq=None)
    clock, info = frame_clock(args, frames, trig)
    assert info["mode"] == "fixed" and clock.offset_ns == 1_999_000_000
    assert info["pairing"]["offset_ms"] == pytest.approx(2000.0, abs=1e-6)
    assert info["pairing"]["frames_without_trigger"] == 1
    args.video_offset_ms = None
    clock, info = frame_clock(args, frames, trig)
    assert info["mode"] == "camera_trigger" and clock.offset_ns == pytest.approx(2e9, abs=1)
    # the video started at the log's trigger 105: anchored there with --video-first-seq
    args.video_first_seq = 105
    clock, info = frame_clock(args, frames[:30], trig)
    assert clock.offset_ns == pytest.approx(2.25e9, abs=1) and info["pairs_used"] == 29
    with pytest.raises(DatasetError, match="no camera trigger events"):
        frame_clock(args, frames, [])


def test_the_worker_models_the_fix_latency_and_reports_every_detection(tmp_path):
    """``WorkerOptions.fix_latency_ms`` (offline runs): exposures announced at capture, fixes
    arriving exactly that long after it; ``on_detection`` sees every processed frame."""
    from datasets.records import VisionFix
    from datasets.video import ClockMap, ImageFolderSource
    from runwaynav.camera_worker import CameraWorker, HandOff, WorkerOptions
    from vision.detector import Detection

    for k in range(6):
        cv2.imwrite(str(tmp_path / f"f_{1_000_000_000 + k * 50_000_000}.png"),
                    np.full((48, 64), 40 * k, np.uint8))

    class Every2nd:  # "detects" the marker in even frames
        def __init__(self):
            self.n = 0

        def detect(self, image):
            self.n += 1
            if self.n % 2 == 0:
                return Detection.rejected("no marker: test", 6)
            return Detection(True, "", np.eye(3), np.array([1.0, -10.0, -100.0]), np.eye(6) * 1e-4,
                             np.zeros((3, 2)), np.eye(6), np.zeros((6, 4, 2)),
                             np.tile(np.eye(2), (6, 4, 1, 1)), 1.0, 0.1, 6, 6)

    seen = []
    opts = WorkerOptions(camera_name="cam", handoff=HandOff.BLOCK, realtime=False,
                         clock=ClockMap.fixed(7_000_000_000), fix_latency_ms=80.0)
    with CameraWorker(ImageFolderSource(tmp_path), Every2nd(), opts,
                      on_detection=lambda f, d, t: seen.append((f.index, d.detected, t))) as w:
        assert w.wait(30.0)
        recs = w.get()
    ex = [r for r in recs if isinstance(r, CameraExposure)]
    fixes = [r for r in recs if isinstance(r, VisionFix)]
    assert [r.t_ns for r in ex] == [8_000_000_000 + k * 50_000_000 for k in range(6)]
    assert all(r.arrival_t_ns == r.t_ns for r in ex)
    assert len(fixes) == 3 and all(f.arrival_t_ns - f.t_ns == 80_000_000 for f in fixes)
    assert [(i, d) for i, d, _ in seen] == [(k, k % 2 == 0) for k in range(6)]
    assert [t for _, _, t in seen] == [r.t_ns for r in ex]
