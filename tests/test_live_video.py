"""``runwaynav live --video``: a camera beside the telemetry (issue 9), on loopback.

A short simulated approach is rendered into an image folder (``timestamps.csv``: the frames'
simulation times) and the same simulation's IMU/GNSS/baro are streamed as a tlog (times
shifted by ``TLOG_BOOT_OFFSET_NS``, so the true frame -> autopilot offset is +10 s) into
``runwaynav live --video folder``:

- with the frames' CAMERA_TRIGGERs in the telemetry the offset is fitted through them and the
  detector's fixes are fused (AidStatus counts of the summary), the estimate within 3 m of the
  truth;
- with ``--video-offset-ms`` the offset is the one given;
- without either, from the host clock (offset and scatter reported), and a source bursting at
  500 Hz (faster than the detector) has its skipped frames counted while the memory stays flat.

Every process started here is killed by its id at the end of its test.
"""
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from datasets.records import CameraExposure, CameraFrame
from runwaynav.commands.live import TRIGGER_WAIT_NS
from runwaynav.mavlink_out import TLOG_BOOT_OFFSET_NS, records_to_tlog

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
TRUE_OFFSET_MS = TLOG_BOOT_OFFSET_NS / 1e6


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mb(pid):
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _live_session(tmp, tlog, *extra, name="live"):
    """``runwaynav live`` in its own process fed by the tlog player; the summary and the RSS
    samples (MB) of the live process taken every 0.1 s after its camera started."""
    port = _free_port()
    out, js, err = tmp / f"{name}.mcap", tmp / f"{name}.json", tmp / f"{name}.err"
    cmd = [PY, "-m", "runwaynav.cli", "live", f"udpin:127.0.0.1:{port}", "--out", str(out),
           "--json", str(js), "--duration-s", "60", "--idle-exit-s", "1.5", "--max-age-s", "20",
           "--runway", "septfonds", *extra]
    live = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=open(err, "w"),
                            start_new_session=True, text=True)
    player = None
    rss = []
    try:
        deadline = time.monotonic() + 60
        while "live: listening" not in err.read_text():
            assert live.poll() is None, err.read_text()
            assert time.monotonic() < deadline, "live did not start"
            time.sleep(0.05)
        player = subprocess.Popen([PY, "-m", "runwaynav.mavlink_out", str(tlog),
                                   f"127.0.0.1:{port}"], cwd=ROOT, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, start_new_session=True)
        deadline = time.monotonic() + 75
        while live.poll() is None and time.monotonic() < deadline:
            if "camera" in err.read_text() and "started" in err.read_text():
                m = _rss_mb(live.pid)
                if m is not None:
                    rss.append(m)
            time.sleep(0.1)
        stdout, _ = live.communicate(timeout=15)
        player.communicate(timeout=15)
    finally:
        for p in (live, player):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
    assert live.returncode == 0, err.read_text()
    assert player.returncode == 0
    summary = json.loads(js.read_text())
    summary["_stdout"] = stdout
    summary["_out"] = out
    return summary, rss


@pytest.fixture(scope="module")
def approach(tmp_path_factory):
    """Rendered frames (within 150 m of the threshold) in a folder with their simulation times,
    the telemetry with and without their CAMERA_TRIGGERs, and the camera (with its mount)."""
    from datasets.camera import camera_to_toml
    from datasets.render import Renderer, RenderHook
    from datasets.scenario import load_scenario
    from datasets.simulator import simulate
    from runwaynav.pipeline import _RangeHook

    tmp = tmp_path_factory.mktemp("video")
    sc = load_scenario("septfonds-wide")
    sc = replace(sc, start_distance_m=230.0, ils=None,
                 gnss=replace(sc.gnss, latency_ms=0.0, latency_jitter_ms=0.0))
    cam = sc.cameras[0]
    hook = RenderHook({cam.camera.name: Renderer(cam.camera, sc.runway, sc.render[0],
                                                 seed=sc.seed * 16)})
    result = simulate(sc, image_hook=_RangeHook(hook, 150.0))
    frames = [r for r in result.records if isinstance(r, CameraFrame)]
    ids = [f.frame_id for f in frames]
    assert len(frames) >= 25 and ids == list(range(ids[0], ids[0] + len(ids)))
    folder = tmp / "frames"
    folder.mkdir()
    lines = ["file,t_ns"]
    for f in frames:
        name = f"frame_{f.frame_id:05d}.jpg"
        (folder / name).write_bytes(f.data)
        lines.append(f"{name},{f.t_ns}")
    (folder / "timestamps.csv").write_text("\n".join(lines) + "\n")
    telemetry = [r for r in result.records if not isinstance(r, CameraExposure)]
    triggers = [r for r in result.records if isinstance(r, CameraExposure) and r.frame_id in ids]
    assert len(triggers) == len(frames)
    plain, with_triggers = tmp / "plain.tlog", tmp / "triggers.tlog"
    records_to_tlog(telemetry, plain)
    counts = records_to_tlog(telemetry + triggers, with_triggers)  # sorted by time inside
    assert counts["CAMERA_TRIGGER"] == len(frames)
    camera = tmp / "wide.toml"
    camera.write_text(camera_to_toml(cam.camera))
    return {"frames": frames, "folder": folder, "plain": plain, "triggers": with_triggers,
            "camera": str(camera), "result": result, "tmp": tmp}


def _truth_error_m(summary, result, t_from_ns):
    """Largest distance of the estimates after ``t_from_ns`` (simulation time) to the truth."""
    from mcap.reader import make_reader

    truth = {t.t_ns: t.p_BinN_m for t in result.truth}
    err = []
    with open(summary["_out"], "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=["/fusion/state"]):
            d = json.loads(msg.data)
            t = d["t_ns"] - TLOG_BOOT_OFFSET_NS
            if t >= t_from_ns and t in truth:
                err.append(float(np.linalg.norm(np.array(d["p_BinN_m"]) - truth[t])))
    assert len(err) > 200
    return max(err)


def _print_camera(label, s):
    cam = s["camera"]
    lat, fix = cam["latency_capture_to_fused_ms"], cam["latency_capture_to_fix_ms"]
    print(f"{label}: load {os.getloadavg()[0]:.1f}; {cam['captured']} captured, "
          f"{cam['processed']} processed, {cam['skipped']} skipped, {cam['detected']} detected; "
          f"capture->fix p50 {fix['p50']} p99 {fix['p99']} ms; capture->fused median "
          f"{lat['median']} p99 {lat['p99']} max {lat['max']} ms (n={lat['count']}); "
          f"clock {cam['clock']}; after the detector {cam['latency_fix_to_fused_ms']}")
    print(f"  link in -> estimate out {s['latency_sent_ms']}")


def test_triggers_map_the_frames_and_the_fixes_are_fused(approach, tmp_path):
    s, _ = _live_session(tmp_path, approach["triggers"], "--video", str(approach["folder"]),
                         "--camera", approach["camera"])
    cam, n = s["camera"], len(approach["frames"])
    _print_camera("triggers", s)
    clock = cam["clock"]
    assert clock["mode"] == "camera_trigger" and cam["triggers_received"] == n
    # the true offset is the tlog's 10 s; frame and trigger times are whole microseconds
    assert clock["offset_ms"] == pytest.approx(TRUE_OFFSET_MS, abs=1e-3)
    assert clock["pairs_used"] >= 5 and clock["offset_sigma_ms"] < 1e-3
    assert s["outputs"]["camera triggers (frame clock only)"] == n
    assert cam["captured"] == n == cam["processed"] + cam["skipped"]
    # the detector's fixes go into the filter and most are fused (how many frames the detector
    # takes depends on the machine's load: at load 6 on 2 CPUs 27 to 41 of the 44)
    fused = s["outputs"].get("vision fused", 0)
    assert cam["detected"] >= 0.25 * n and fused >= 0.7 * cam["detected"], s["outputs"]
    assert s["outputs"].get("camera_exposure fused", 0) >= 0.9 * n
    assert cam["latency_capture_to_fused_ms"]["count"] == fused
    assert cam["latency_fix_to_fused_ms"]["count"] == fused
    assert "camera wide" in s["_stdout"] and "latency capture -> fused" in s["_stdout"]
    # and the fused state navigates: within 3 m of the truth once the camera sees the marker
    assert _truth_error_m(s, approach["result"], approach["frames"][0].t_ns) < 3.0


def test_a_given_offset_is_used(approach, tmp_path):
    s, _ = _live_session(tmp_path, approach["plain"], "--video", str(approach["folder"]),
                         "--camera", approach["camera"], "--marker", "septfonds",
                         "--video-offset-ms", str(TRUE_OFFSET_MS), "--video-mode", "process")
    cam = s["camera"]
    _print_camera("fixed, process", s)
    assert cam["clock"]["mode"] == "fixed" and cam["clock"]["offset_ms"] == TRUE_OFFSET_MS
    assert cam["triggers_received"] == 0 and cam["captured"] == len(approach["frames"])
    assert s["outputs"].get("vision fused", 0) >= 0.7 * cam["detected"] > 0


def test_host_clock_and_a_source_faster_than_the_detector(approach, tmp_path):
    """No offset, no trigger: the host clock. Each frame twenty times 2 ms apart (bursts at
    500 Hz): the detector cannot keep up, the frames it did not take are counted, nothing
    queues. How many are skipped is a race between the capture thread's JPEG decode (it reads
    the file) and the detector on the same two CPUs: 162 of 880 on an idle machine with the
    numba detector (four copies 25 ms apart had given 39 of 176, and failed a 25 % bound). The
    exact hand-off count is tested with a slow detector in test_vision_sensor.py."""
    frames = approach["frames"]
    folder = tmp_path / "fast"
    folder.mkdir()
    lines = ["file,t_ns"]
    for f in frames:
        src = approach["folder"] / f"frame_{f.frame_id:05d}.jpg"
        for j in range(20):
            name = f"frame_{f.frame_id:05d}_{j}.jpg"
            os.symlink(src, folder / name)
            lines.append(f"{name},{f.t_ns + j * 2_000_000}")
    (folder / "timestamps.csv").write_text("\n".join(lines) + "\n")
    s, rss = _live_session(tmp_path, approach["plain"], "--video", str(folder),
                           "--camera", approach["camera"])
    cam = s["camera"]
    _print_camera("host clock, 500 Hz bursts", s)
    clock = cam["clock"]
    assert clock["mode"] == "host" and cam["triggers_received"] == 0
    # the file starts when the host clock is chosen, TRIGGER_WAIT_NS of telemetry after the
    # first IMU sample (simulation time ~0): its first frame is then mapped to about 10 s + 5 s
    expect_ms = TRUE_OFFSET_MS + TRIGGER_WAIT_NS / 1e6 - frames[0].t_ns / 1e6
    assert abs(clock["offset_ms"] - expect_ms) < 300.0, (clock, expect_ms)
    assert clock["offset_sigma_ms"] is not None and 0.0 <= clock["offset_sigma_ms"] < 100.0
    assert "host clock" in clock["note"]
    # so this file's frames are mapped ~1.6 s late (10 s is right): the gate refuses every fix
    assert s["outputs"].get("vision fused", 0) == 0
    assert s["outputs"].get("vision rejected innovation_gate", 0) >= 0.5 * cam["detected"]
    # skipped frames counted; nothing lost in between
    assert cam["captured"] == 20 * len(frames) == cam["processed"] + cam["skipped"]
    assert cam["skipped"] >= 0.05 * cam["captured"] and cam["dropped"] == 0
    # memory: 30 frames/s queued would add ~280 MB/s; the last third of the run's RSS is within
    # 100 MB of the first third's
    assert len(rss) >= 30, len(rss)
    third = len(rss) // 3
    print(f"RSS after the camera started: {rss[0]:.0f} -> {max(rss):.0f} MB "
          f"(first third max {max(rss[:third]):.0f}, last third max {max(rss[-third:]):.0f})")
    assert max(rss[-third:]) - max(rss[:third]) < 100.0


def test_bad_camera_options_are_one_line_errors(tmp_path, capsys):
    from runwaynav.cli import main

    base = ["live", "udpin:127.0.0.1:9", "--no-record"]
    for extra, words in (
            (["--video", str(tmp_path), "--camera", "sztaki-wide"], "needs --runway"),
            (["--video", str(tmp_path), "--runway", "septfonds"], "needs --camera"),
            (["--camera", "sztaki-wide"], "only with --video"),
            (["--video", str(tmp_path / "none"), "--runway", "septfonds", "--camera",
              "sztaki-wide"], "not a folder, a video file"),
            (["--video", str(tmp_path), "--runway", "septfonds", "--camera", "sztaki-wide"],
             "no images"),
            (["--video", str(tmp_path), "--runway", "septfonds", "--camera", "sztaki-wide",
              "--video-offset-ms", "nan"], "--video-offset-ms")):
        assert main(base + extra) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and len(err.splitlines()) == 1, err


def test_trigger_clock_survives_a_dropped_frame_and_a_lost_trigger():
    """The live trigger clock pairs by time (datasets.video.pair_triggers): the camera's frame 4
    and the telemetry's trigger of frame 12 are lost, and no later pair shifts."""
    from runwaynav.commands.live import LiveCamera

    cam = LiveCamera.__new__(LiveCamera)  # the clock part only: no source, no worker
    cam._triggers, cam._first_seq, cam.triggers, cam._new_pairs = [], None, 0, False
    cam._frames, cam.clock, cam.pairing = {}, None, None
    for k in range(30):
        if k != 12:
            t = 5_000_000_000 + k * 100_000_000
            assert cam.on_link_record(CameraExposure(t, t, "cam0", 100 + k, 0.0), 0)
    # the worker's frame index i is the i-th frame the source delivered (frame 4 never came)
    cam._frames = {i: t for i, t in enumerate(k * 100_000_000 for k in range(30) if k != 4)}
    cam._fit_triggers()
    assert cam.clock.offset_ns == pytest.approx(5e9, abs=1.0)
    p = cam.pairing
    assert p.pairs_used == 28 and p.frames_without_trigger == 1 and p.triggers_without_frame == 1
    assert cam.triggers == 29 and cam._first_seq == 100


# --- the latency budget (issue 9): warm-up, per-fix stages, the summary's breakdown -------------
class _Counting:
    """The real detector, with the time and image of each call noted."""

    def __init__(self, detector):
        self.inner, self.camera, self.marker = detector, detector.camera, detector.marker
        self.calls = []  # (time.monotonic_ns() at the call, image)

    def detect(self, image):
        self.calls.append((time.monotonic_ns(), np.asarray(image)))
        return self.inner.detect(image)


def test_the_detector_is_warmed_up_before_the_first_frame_and_each_fix_has_its_stages(approach):
    import cv2

    from datasets.camera import load_camera
    from datasets.runway import load_runway
    from datasets.video import ImageFolderSource
    from runwaynav.camera_worker import CameraWorker, HandOff, WorkerOptions
    from vision import MarkerDetector

    camera = load_camera(approach["camera"])
    det = MarkerDetector(camera, load_runway("septfonds").marker)
    first = sorted(approach["folder"].glob("*.jpg"))[0]
    warm = cv2.imread(str(first), cv2.IMREAD_GRAYSCALE)
    opts = WorkerOptions(camera_name=camera.name, handoff=HandOff.BLOCK, realtime=False,
                         max_frames=4)
    # warm-up on the given frame, before any capture, not counted as a processed frame; then
    # on synthetic views of the marker only if the marker was not found in it
    counting = _Counting(det)
    w = CameraWorker(ImageFolderSource(approach["folder"]), counting, opts)
    w.start_detector(warm)
    assert counting.calls[0][1] is warm
    n_warm = len(counting.calls)
    assert n_warm == 1 if det.detect(warm).detected else n_warm > 1
    with w:
        assert w.wait(120.0)
        w.get()
        s = w.stats()
    assert s.processed == 4 and len(counting.calls) == n_warm + 4 and s.warm_up_ms > 0
    assert s.warm_up_detected and s.summary()["warm_up_detected"] is True
    assert s.detected >= 2 and len(s.timings) == s.detected
    for t in s.timings:
        assert counting.calls[0][0] < t.capture_ns <= t.start_ns <= t.done_ns <= t.emitted_ns
        st = t.stages_ms()
        assert st["wait"] + st["detect"] + st["emit"] == pytest.approx(st["capture_to_fix"])
        assert 0 < st["detect_cpu"] <= st["detect"] + 1.0  # the detector thread's own CPU
    summary = s.summary()["stages_ms"]
    assert set(summary) == {"wait", "detect", "detect_cpu", "emit"}
    assert summary["detect"]["p50"] == pytest.approx(
        float(np.percentile([t.stages_ms()["detect"] for t in s.timings], 50)))
    # without an image: a synthetic view of the marker (vision.warmup), in which it is found,
    # so every stage ran; warm_up=False: none
    counting = _Counting(det)
    w = CameraWorker(ImageFolderSource(approach["folder"]), counting, opts)
    w.start_detector()
    shape = (int(camera.intrinsics.height_px), int(camera.intrinsics.width_px))
    assert len(counting.calls) == 1 and counting.calls[0][1].shape == shape
    assert det.detect(counting.calls[0][1]).detected and w.stats().warm_up_detected
    w.close()
    counting = _Counting(det)
    with CameraWorker(ImageFolderSource(approach["folder"]), counting,
                      replace(opts, warm_up=False, max_frames=2)) as w:
        assert w.wait(120.0)
        assert len(counting.calls) == w.stats().processed == 2
        assert np.isnan(w.stats().warm_up_ms) and w.stats().warm_up_detected is None


def test_the_summary_breaks_the_camera_latency_down(approach, tmp_path):
    """Thread mode (the interpreter shared with the filter): the worker's stages, the warm-up
    and the part after the detector are in the summary, and add up with the end-to-end figure."""
    s, _ = _live_session(tmp_path, approach["plain"], "--video", str(approach["folder"]),
                         "--camera", approach["camera"], "--video-offset-ms", str(TRUE_OFFSET_MS))
    cam = s["camera"]
    _print_camera("fixed, thread", s)
    print(f"  stages {cam['stages_ms']}, warm-up {cam['warm_up_ms']} ms")
    assert cam["warm_up_ms"] is not None and cam["warm_up_ms"] > 0  # on the file's first frame
    st = cam["stages_ms"]
    assert set(st) == {"wait", "detect", "detect_cpu", "emit"}
    assert 0 <= st["wait"]["p50"] and 0 < st["detect_cpu"]["p50"] <= st["detect"]["p50"] + 1.0
    fused = s["outputs"].get("vision fused", 0)
    assert fused >= 0.7 * cam["detected"] > 0
    after, e2e = cam["latency_fix_to_fused_ms"], cam["latency_capture_to_fused_ms"]
    assert after["count"] == e2e["count"] == fused
    # capture -> fused is capture -> fix plus the part after the detector (1 % bins)
    assert e2e["median"] >= 0.98 * after["median"]
    assert e2e["max"] >= cam["latency_capture_to_fix_ms"]["p50"] * 0.98
