"""The vision sensor over MAVLink and the camera worker (issue 9).

- the codec of ``datasets.vision_mavlink``: every field of a VisionFix through packed MAVLink 2
  bytes and back (hypothesis), for ODOMETRY and VISION_POSITION_ESTIMATE;
- the telemetry decoder: a frame's three messages become a CameraExposure and a VisionFix, with
  the CAMERA_TRIGGER's time; broken, foreign and incomplete messages are counted rejections;
- the camera worker: latest-frame-wins hand-off under a 30 Hz source with a slow detector
  (skips counted, nothing queued), blocking hand-off, bounded output, thread == process;
- two processes on loopback: ``runwaynav vision-sensor`` on rendered frames -> UDP ->
  ``MavlinkLink`` -> ``NavigationFilter`` with the simulation's IMU/GNSS gives the fixes and the
  estimates of the in-process chain.
"""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets import vision_mavlink as vm
from datasets.errors import ConfigError, DatasetError
from datasets.frames import R_from_euler, R_from_quat_wxyz, quat_wxyz_from_R, so3_log
from datasets.logs.mavlink_log import TelemetryDecoder
from datasets.records import CameraExposure, CameraFrame, FrameTruth, VisionFix
from datasets.video import ImageFolderSource
from runwaynav.camera_worker import CameraWorker, HandOff, WorkerMode, WorkerOptions
from vision.detector import Detection

ROOT = Path(__file__).resolve().parents[1]


def _mav(system=1, component=100):
    from pymavlink.dialects.v20 import common

    return common, common.MAVLink(None, srcSystem=system, srcComponent=component)


def _wire(messages, system=1, component=100):
    """Pack with one sender and parse with a fresh MAVLink 2 parser: the decoded messages."""
    common, mav = _mav(system, component)
    parser = common.MAVLink(None)
    out = []
    for m in messages:
        buf = m.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        msgs = parser.parse_buffer(buf) or []
        assert len(msgs) == 1, m.get_type()
        out.append(msgs[0])
    return out


def _spd(rng_values, scale):
    A = np.asarray(rng_values, float).reshape(6, 6)
    return (A @ A.T + np.eye(6)) * scale


def _fix(t_ns=1_202_300_000, latency_ns=48_000_000, frame_id=7, p=(3.0, -16.0, -300.0),
         rpy=(0.01, -0.06, 0.03), cov_pose=None, uv=None, cov_key=None, cost=0.25):
    rng = np.random.default_rng(frame_id)
    return VisionFix(
        t_ns=t_ns, arrival_t_ns=t_ns + latency_ns, camera="cam0", frame_id=frame_id,
        p_CinR_m=np.array(p, float), q_CtoR_wxyz=quat_wxyz_from_R(R_from_euler(*rpy)),
        cov_pose=_spd(rng.normal(size=36), 1e-4) if cov_pose is None else cov_pose,
        uv_key_px=rng.uniform(0, 2000, (3, 2)) if uv is None else uv,
        cov_key=_spd(rng.normal(size=36), 0.1) if cov_key is None else cov_key,
        corners_px=np.zeros((0, 4, 2)), match_cost=cost)


def _assert_same_fix(a: VisionFix, b: VisionFix, *, pos_m=1e-4, rel=1e-5, px=1e-3):
    """Equal within float32 transport (times exact to the microsecond)."""
    assert a.t_ns == b.t_ns and a.frame_id == b.frame_id
    assert abs(a.arrival_t_ns - b.arrival_t_ns) < 1000
    np.testing.assert_allclose(a.p_CinR_m, b.p_CinR_m, atol=pos_m, rtol=0)
    dth = so3_log(R_from_quat_wxyz(a.q_CtoR_wxyz).T @ R_from_quat_wxyz(b.q_CtoR_wxyz))
    assert np.linalg.norm(dth) < 1e-6
    for name in ("cov_pose", "cov_key"):
        x, y = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(x, y, rtol=0, atol=rel * np.abs(x).max())
    np.testing.assert_allclose(a.uv_key_px, b.uv_key_px, atol=px, rtol=0)
    assert a.match_cost == pytest.approx(b.match_cost, rel=1e-6, abs=1e-7)


# --- codec ----------------------------------------------------------------------------------------
_angles = st.floats(-0.6, 0.6)


@settings(max_examples=40)
@given(p=st.tuples(st.floats(-200, 200), st.floats(-300, -0.5), st.floats(-3000, -1)),
       rpy=st.tuples(_angles, _angles, _angles), frame_id=st.integers(0, 2**32 - 1),
       t_us=st.integers(1, 2**40), latency_us=st.integers(0, vm.MAX_LATENCY_US),
       seed=st.integers(0, 2**16), kind=st.sampled_from(["odometry", "vision_position_estimate"]))
def test_a_fix_survives_the_wire(p, rpy, frame_id, t_us, latency_us, seed, kind):
    rng = np.random.default_rng(seed)
    fix = _fix(t_ns=t_us * 1000, latency_ns=latency_us * 1000, frame_id=frame_id, p=p, rpy=rpy,
               cov_pose=_spd(rng.normal(size=36), 1e-4), cov_key=_spd(rng.normal(size=36), 0.5),
               uv=rng.uniform(-500, 2500, (3, 2)), cost=float(rng.uniform(0, 5)))
    _, mav = _mav()
    key_msg, pose_msg = _wire(vm.fix_messages(mav, fix, kind))
    assert key_msg.get_type() == "DEBUG_FLOAT_ARRAY" and vm.is_key_message(key_msg)
    key = vm.decode_key(key_msg)
    decode = vm.decode_odometry if kind == "odometry" else vm.decode_vision_position_estimate
    pose = decode(pose_msg)
    back = vm.vision_fix(pose, key, fix.t_ns, "cam0")
    # float32 on the wire: 1e-7 relative of |p| (<= 3 km), 6e-8 relative of each covariance
    _assert_same_fix(fix, back, pos_m=4e-7 * max(np.abs(p).max(), 1.0) + 1e-6,
                     rel=2e-6 if kind == "odometry" else 2e-5, px=3e-4)


def test_frames_and_layout_are_as_documented():
    """A level camera on the centre line looking along the runway: null rotation in F, x_F
    negative before the bars, z_F = -altitude; the covariance is rotated, not re-scaled."""
    cov = np.diag([1e-6, 2e-6, 3e-6, 0.01, 0.02, 0.03])  # [rot C, trans C]
    fix = _fix(p=(2.0, -15.0, -250.0), rpy=(0, 0, 0), cov_pose=cov)  # R_CtoR = I: level, forward
    _, mav = _mav()
    odo = _wire([vm.odometry_message(mav, fix)])[0]
    assert (odo.frame_id, odo.child_frame_id) == (vm.MAV_FRAME_LOCAL_FRD, vm.MAV_FRAME_BODY_FRD)
    assert odo.estimator_type == vm.MAV_ESTIMATOR_TYPE_VISION
    np.testing.assert_allclose([odo.x, odo.y, odo.z], [-250.0, 2.0, -15.0])
    np.testing.assert_allclose(odo.q, [1, 0, 0, 0], atol=1e-7)
    assert np.isnan(odo.velocity_covariance[0]) and np.isnan(odo.vx)
    full = np.zeros((6, 6))
    full[np.triu_indices(6)] = odo.pose_covariance
    # x_F = z_C (translation var 0.03), y_F = x_C (0.01), z_F = y_C (0.02); then rotations
    np.testing.assert_allclose(np.diag(full), [0.03, 0.01, 0.02, 3e-6, 1e-6, 2e-6], rtol=1e-6)
    key = _wire([vm.key_message(mav, replace(fix, frame_id=70_001))])[0]
    assert key.array_id == 70_001 & 0xFFFF and key.data[1] == 1.0 and key.data[0] == 1.0
    assert key.data[2] == 48_000.0  # latency, us
    trig = _wire([vm.trigger_message(mav, fix.t_ns, fix.frame_id)])[0]
    assert (trig.time_usec, trig.seq) == (fix.t_ns // 1000, fix.frame_id)


@pytest.mark.parametrize("mutate, match", [
    (lambda m: setattr(m, "q", [0.5, 0.5, 0.0, 0.0]), "unit quaternion"),
    (lambda m: setattr(m, "x", float("nan")), "position not finite"),
    (lambda m: setattr(m, "frame_id", 1), "ODOMETRY frames"),
    (lambda m: setattr(m, "estimator_type", 1), "estimator type"),
    (lambda m: setattr(m, "pose_covariance", [float("nan")] + [0.0] * 20), "covariance unknown"),
    (lambda m: setattr(m, "pose_covariance", [-1.0] + [0.0] * 20), "non-positive"),
])
def test_bad_odometry_is_refused(mutate, match):
    _, mav = _mav()
    msg = _wire([vm.odometry_message(mav, _fix())])[0]
    mutate(msg)
    with pytest.raises(vm.VisionMessageError, match=match):
        vm.decode_odometry(msg)


def test_bad_key_arrays_are_refused():
    _, mav = _mav()
    msg = _wire([vm.key_message(mav, _fix())])[0]
    for index, value, match in ((0, 2.0, "layout version"), (2, -1.0, "latency"),
                                (1, 0.5, "high word"), (4, float("inf"), "not finite")):
        bad = list(msg.data)
        bad[index] = value
        broken = _wire([mav.debug_float_array_encode(msg.time_usec, b"RWN_KEY", msg.array_id,
                                                     bad)])[0]
        with pytest.raises(vm.VisionMessageError, match=match):
            vm.decode_key(broken)
    with pytest.raises(vm.VisionMessageError, match="latency"):
        vm.key_message(mav, _fix(latency_ns=(vm.MAX_LATENCY_US + 1) * 1000))
    with pytest.raises(vm.VisionMessageError, match="uint32"):
        vm.trigger_message(mav, 1000, 2**32)


# --- the telemetry decoder ----------------------------------------------------------------------
def _frame_messages(fix, kind="odometry", trigger=True):
    _, mav = _mav()
    out = [vm.heartbeat_message(mav)]
    if trigger:
        out.append(vm.trigger_message(mav, fix.t_ns, fix.frame_id))
    return out + vm.fix_messages(mav, fix, kind)


def _decode(messages, **kw):
    dec = TelemetryDecoder(**kw)
    out = []
    for m in messages:
        out += dec.feed(m)
    return out + dec.finish(), dec.report


@pytest.mark.parametrize("kind", ["odometry", "vision_position_estimate"])
def test_decoder_makes_an_exposure_and_a_fix(kind):
    fixes = [_fix(t_ns=1_000_000_000 + k * 100_000_000, frame_id=40 + k) for k in range(3)]
    msgs = _wire([m for f in fixes for m in _frame_messages(f, kind)])
    records, report = _decode(msgs, camera_name="wide")
    exposures = [r for r in records if isinstance(r, CameraExposure)]
    got = [r for r in records if isinstance(r, VisionFix)]
    assert [e.frame_id for e in exposures] == [40, 41, 42]
    assert [e.t_ns for e in exposures] == [f.t_ns for f in fixes]
    assert len(got) == 3 and not report.rejected
    assert report.used["VisionFix"] == ("ODOMETRY" if kind == "odometry" else
                                        "VISION_POSITION_ESTIMATE")
    for a, b in zip(fixes, got):
        assert b.camera == "wide"
        _assert_same_fix(a, replace(b, camera="cam0"), rel=2e-5)


def test_decoder_counts_what_it_cannot_use():
    _, mav = _mav()
    good = _fix(frame_id=5)
    # the trigger of frame 5 says another time than its key features: the wrong frame
    wrong = [vm.trigger_message(mav, good.t_ns + 1000, 5)] + vm.fix_messages(mav, good)
    # a foreign debug array is ignored; an autopilot's ODOMETRY (not vision) is a stream only
    foreign = [mav.debug_float_array_encode(5, b"OTHER", 1, [1.0] * 58),
               mav.odometry_encode(7, 1, 12, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                   [1.0] * 21, [1.0] * 21, 0, 1, 0)]
    # key features whose pose never comes: counted when they fall out of the window
    orphans = [vm.key_message(mav, _fix(t_ns=2_000_000_000 + k * 1000, frame_id=100 + k))
               for k in range(TelemetryDecoder.VISION_PENDING + 2)]
    records, report = _decode(_wire(wrong + foreign + orphans))
    assert not [r for r in records if isinstance(r, VisionFix)]
    rej = report.rejected
    assert rej["RWN_KEY: frame 5 exposure time differs from its CAMERA_TRIGGER"] == 1
    assert not [k for k in rej if k.startswith("ODOMETRY")]
    assert report.streams["ODOMETRY (not runwaynav vision)"].count == 1
    assert rej["vision fix incomplete: its pose never arrived"] == 2


def test_decoder_without_the_trigger_uses_the_key_time():
    fix = _fix(frame_id=9)
    records, report = _decode(_wire(_frame_messages(fix, trigger=False)))
    (got,) = [r for r in records if isinstance(r, VisionFix)]
    assert got.t_ns == fix.t_ns and got.frame_id == 9 and not report.rejected


# --- the camera worker -------------------------------------------------------------------------
class _SlowDetector:
    """A detector double with a fixed processing time that finds nothing (hand-off tests)."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.calls = 0

    def detect(self, image):
        self.calls += 1
        time.sleep(self.seconds)
        return Detection.rejected("test double: no marker", 6)


def _folder(tmp_path, n, period_ns, t0_ns=1_000_000_000):
    tmp_path.mkdir(parents=True, exist_ok=True)
    img = np.zeros((48, 64), np.uint8)
    for k in range(n):
        cv2.imwrite(str(tmp_path / f"frame_{t0_ns + k * period_ns:015d}.png"), img)
    return tmp_path


def test_a_30hz_source_and_a_slow_detector_skip_frames_and_queue_nothing(tmp_path):
    folder = _folder(tmp_path / "f", 45, 33_333_333)  # 1.5 s at 30 Hz
    det = _SlowDetector(0.1)  # 10 Hz at best
    with CameraWorker(ImageFolderSource(folder), det, WorkerOptions(camera_name="c")) as w:
        assert w.wait(20.0)
        items = w.get_items()
        s = w.stats()
    records = [r for _, r in items]
    stamps = [t for t, _ in items]
    assert stamps == sorted(stamps) and stamps[-1] - stamps[0] > 1.3e9  # paced at 30 Hz
    assert s.captured == 45 and s.processed + s.skipped == s.captured
    assert s.processed == det.calls and 5 <= s.processed <= 20 and s.skipped >= 25
    assert s.detected == 0 and s.not_detected == {"test double: no marker": s.processed}
    # every frame was announced at capture, in order, with its own time
    exp = [r for r in records if isinstance(r, CameraExposure)]
    assert [e.frame_id for e in exp] == list(range(45))
    assert all(e.arrival_t_ns - e.t_ns < 20_000_000 for e in exp)
    assert s.detect_ms and min(s.detect_ms) >= 99.0 and s.late_ms_max < 500.0
    assert max(s.detect_cpu_ms) < 50.0  # a sleeping detector takes wall time, not CPU time


def test_blocking_hand_off_processes_every_frame_and_the_output_is_bounded(tmp_path):
    folder = _folder(tmp_path / "f", 12, 33_333_333)
    det = _SlowDetector(0.01)
    opts = WorkerOptions(handoff=HandOff.BLOCK, realtime=False, queue_size=5, first_frame_id=100)
    with CameraWorker(ImageFolderSource(folder), det, opts) as w:
        assert w.wait(20.0)
        left = w.get()
        s = w.stats()
    assert s.processed == 12 and s.skipped == 0
    assert len(left) == 5 and s.dropped == 7  # nobody called get(): oldest dropped, counted
    assert [r.frame_id for r in left] == list(range(107, 112))


class _FailingSource(ImageFolderSource):
    """An image folder whose device is lost after ``n`` frames."""

    def __init__(self, folder, n):
        super().__init__(folder)
        self.n = n

    def frames(self):
        for k, frame in enumerate(super().frames()):
            if k == self.n:
                raise DatasetError(self.name, "device lost")
            yield frame


def test_a_source_failure_reaches_the_consumer(tmp_path):
    folder = _folder(tmp_path / "f", 5, 100_000_000)
    with CameraWorker(_FailingSource(folder, 3), _SlowDetector(0.0),
                      WorkerOptions(realtime=False, handoff=HandOff.BLOCK)) as w:
        assert w.wait(10.0)
        assert len(w.get()) == 3
        with pytest.raises(DatasetError, match="device lost"):
            w.get()
        assert "device lost" in w.stats().error


def test_an_undecodable_image_is_skipped_counted_and_the_next_ones_still_come(tmp_path, capfd):
    folder = _folder(tmp_path / "f", 4, 100_000_000)
    (folder / f"frame_{1_150_000_000:015d}.png").write_bytes(b"not a png")  # between 1 and 2
    img = (np.random.default_rng(0).random((48, 64)) * 255).astype(np.uint8)
    jpg = bytearray(cv2.imencode(".jpg", img)[1].tobytes())
    jpg[-2:-2] = bytes(16)  # stray bytes before the end marker: decodes, with a codec warning
    (folder / f"frame_{1_250_000_000:015d}.jpg").write_bytes(bytes(jpg))
    det = _SlowDetector(0.0)
    with CameraWorker(ImageFolderSource(folder), det,
                      WorkerOptions(realtime=False, handoff=HandOff.BLOCK)) as w:
        assert w.wait(10.0)
        records = w.get()
        s = w.stats()
    assert s.error is None and s.finished
    assert s.captured == s.processed == det.calls == 5  # 4 PNGs and the damaged JPEG
    assert s.unreadable == 1 and s.decode_warnings == 1
    assert s.summary()["unreadable"] == 1 and s.summary()["decode_warnings"] == 1
    exposures = [r for r in records if isinstance(r, CameraExposure)]
    # frame numbers are the folder positions: the unreadable image (position 2) keeps its own
    assert [r.frame_id for r in exposures] == [0, 1, 3, 4, 5]
    assert "Corrupt JPEG" not in capfd.readouterr().err  # reported, not printed by libjpeg


def test_worker_options_are_checked():
    with pytest.raises(ConfigError, match="speed"):
        WorkerOptions(speed=0.0)
    with pytest.raises(ConfigError, match="queue_size"):
        WorkerOptions(queue_size=0)
    with pytest.raises(ConfigError, match="mode"):
        WorkerOptions(mode="thread")


# --- rendered approach: thread == process, and two processes on loopback --------------------------
@pytest.fixture(scope="module")
def approach(tmp_path_factory):
    """A short rendered approach (every frame within 150 m) as an image folder, with the
    in-process chain's fixes (``runwaynav.pipeline``) and the simulation's records."""
    from datasets.scenario import load_scenario
    from runwaynav.pipeline import simulate_with_detector

    sc = replace(load_scenario("septfonds-wide"), start_distance_m=190.0)
    res, run = simulate_with_detector(sc, image_every=1, vision_range_m=150.0)
    folder = tmp_path_factory.mktemp("frames")
    frames = [r for r in res.records if isinstance(r, CameraFrame)]
    for f in frames:
        (folder / f"frame_{f.t_ns:015d}.jpg").write_bytes(f.data)
    ids = [f.frame_id for f in frames]
    assert ids == list(range(ids[0], ids[0] + len(ids))) and len(ids) >= 30
    assert all(f.t_ns % 1000 == 0 for f in frames)  # whole microseconds: exact on the wire
    fixes = {r.frame_id: r for r in res.records if isinstance(r, VisionFix)}
    assert len(fixes) >= 0.8 * len(frames)
    return sc, res, folder, ids[0], fixes


def test_process_mode_gives_the_thread_mode_fixes(approach):
    sc, _, folder, first, fixes = approach
    from vision import MarkerDetector

    det = MarkerDetector(sc.cameras[0].camera, sc.runway.marker)
    got = {}
    for mode in (WorkerMode.THREAD, WorkerMode.PROCESS):
        opts = WorkerOptions(camera_name="wide", mode=mode, handoff=HandOff.BLOCK, realtime=False,
                             first_frame_id=first, max_frames=6)
        with CameraWorker(ImageFolderSource(folder), det, opts) as w:
            assert w.wait(60.0)
            got[mode] = [r for r in w.get() if isinstance(r, VisionFix)]
    a, b = got[WorkerMode.THREAD], got[WorkerMode.PROCESS]
    assert len(a) == len(b) >= 4
    for x, y in zip(a, b):
        ref = fixes[x.frame_id]  # and both are the in-process chain's fix
        for f in (x, y):
            assert f.t_ns == ref.t_ns
            np.testing.assert_array_equal(f.p_CinR_m, ref.p_CinR_m)
            np.testing.assert_array_equal(f.cov_key, ref.cov_key)


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _fuse(records, sc, metadata):
    from fusion.filter import NavigationFilter
    from fusion.options import FusionOptions
    from fusion.outputs import StateEstimate

    filt = NavigationFilter(FusionOptions(), sc.runway, metadata,
                            cameras={"wide": sc.cameras[0].camera})
    est = []
    for r in records:
        est += [o for o in filt.push(r) if isinstance(o, StateEstimate)]
    return est, filt.counts.get("vision", {}).get("fused", 0)


def test_two_processes_on_loopback_fuse_like_the_in_process_chain(approach, tmp_path):
    from datasets.logs import TlogReader
    from datasets.mavlink_link import LinkOptions, MavlinkLink

    sc, res, folder, first, fixes = approach
    port = _free_port()
    cmd = [sys.executable, "-m", "runwaynav.cli", "vision-sensor", "--video", str(folder),
           "--camera", "sztaki-wide", "--marker", "septfonds", "--send",
           f"udpout:127.0.0.1:{port}", "--first-frame-id", str(first),
           "--speed", "0.5", "--json"]  # 5 Hz: most frames processed even on a busy machine
    received = []
    tlog = tmp_path / "vision.tlog"
    with MavlinkLink(LinkOptions(f"udpin:127.0.0.1:{port}", record_to=tlog,
                                 camera_name="wide")) as link:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        try:
            deadline = time.monotonic() + 90.0
            while proc.poll() is None and time.monotonic() < deadline:
                received += link.get(timeout_s=0.1)
            out, err = proc.communicate(timeout=10.0)
        finally:
            if proc.poll() is None:
                proc.kill()
        time.sleep(0.2)
        received += link.get(timeout_s=0.2)
        stats = link.stats()
    assert proc.returncode == 0, err
    assert not stats.rejected, stats.rejected
    exposures = [r for r in received if isinstance(r, CameraExposure)]
    got = {r.frame_id: r for r in received if isinstance(r, VisionFix)}
    assert all(r.camera == "wide" for r in got.values())
    n_frames = len(list(folder.glob("*.jpg")))
    assert [e.frame_id for e in exposures] == list(range(first, first + n_frames))
    assert len(got) >= 0.5 * len(fixes), out  # frames may be skipped on a busy machine
    summary = json.loads(out)
    assert summary["captured"] == n_frames == summary["processed"] + summary["skipped"]
    assert summary["sent"]["ODOMETRY"] == summary["detected"] == len(got)  # none lost on loopback
    assert summary["sent"]["CAMERA_TRIGGER"] == n_frames and summary["send_errors"] == 0
    replayed = [r for r in TlogReader(tlog).records() if isinstance(r, VisionFix)]
    replayed.sort(key=lambda r: r.frame_id)  # the reader orders by arrival time
    assert [replace(r, camera="wide") for r in replayed] == [got[k] for k in sorted(got)]
    for fid, fix in got.items():
        ref = fixes[fid]
        _assert_same_fix(replace(ref, arrival_t_ns=fix.arrival_t_ns), fix, pos_m=1e-4, rel=1e-5)
        assert fix.arrival_t_ns > fix.t_ns

    # the same records except the vision fixes: the in-process ones (with the sender's arrival
    # times, so both runs see the same order) against the received ones
    base = [r for r in res.records
            if not isinstance(r, (VisionFix, CameraExposure, CameraFrame, FrameTruth))]
    base += [replace(e, camera="wide") for e in exposures]
    ref_fixes = [replace(fixes[fid], arrival_t_ns=f.arrival_t_ns) for fid, f in got.items()]

    def order(recs):
        return sorted(recs, key=lambda r: (getattr(r, "arrival_t_ns", r.t_ns), r.t_ns))

    est_ref, fused_ref = _fuse(order(base + ref_fixes), sc, res.metadata)
    est_net, fused_net = _fuse(order(base + list(got.values())), sc, res.metadata)
    assert fused_ref == fused_net >= 0.5 * len(got)
    assert len(est_ref) == len(est_net) > 100
    dp = max(float(np.abs(a.p_BinN_m - b.p_BinN_m).max()) for a, b in zip(est_ref, est_net))
    dv = max(float(np.abs(a.v_BinN_mps - b.v_BinN_mps).max()) for a, b in zip(est_ref, est_net))
    print(f"loopback: {len(got)} fixes received, {fused_net} fused; largest estimate "
          f"difference {dp:.2e} m, {dv:.2e} m/s over {len(est_net)} estimates")
    assert dp < 1e-3 and dv < 1e-3, (dp, dv)  # float32 transport: far below a millimetre


def test_cli_refuses_bad_input(tmp_path, capsys):
    from runwaynav.cli import main

    assert main(["vision-sensor", "--video", str(tmp_path / "none"), "--camera", "sztaki-wide",
                 "--marker", "septfonds", "--send", "udpout:127.0.0.1:9"]) == 2
    assert "not a folder, a video file" in capsys.readouterr().err
    assert main(["vision-sensor", "--video", str(tmp_path), "--camera", "sztaki-wide",
                 "--marker", "septfonds", "--send", "udpout:127.0.0.1:9",
                 "--system-id", "0"]) == 2
    assert "--system-id" in capsys.readouterr().err


def test_a_video_file_goes_out_with_its_container_times_and_the_offset(tmp_path, capsys):
    """Frames of a video file (no marker in them): every capture is announced with the
    container's time plus ``--time-offset-ms``; the summary counts the frames without a fix."""
    from datasets.mavlink_link import LinkOptions, MavlinkLink
    from runwaynav.cli import main

    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    if not writer.isOpened():
        pytest.skip("OpenCV has no MJPG writer here")
    for k in range(8):
        writer.write(np.full((48, 64, 3), 20 * k, np.uint8))
    writer.release()
    port = _free_port()
    with MavlinkLink(LinkOptions(f"udpin:127.0.0.1:{port}")) as link:
        status = main(["vision-sensor", "--video", str(path), "--camera", "sztaki-wide",
                       "--marker", "septfonds", "--send", f"udpout:127.0.0.1:{port}",
                       "--speed", "4", "--time-offset-ms", "1000", "--first-frame-id", "3"])
        time.sleep(0.2)
        got = link.get(timeout_s=0.5)
    assert status == 0
    exposures = [r for r in got if isinstance(r, CameraExposure)]
    assert [e.frame_id for e in exposures] == list(range(3, 11))
    assert [e.t_ns for e in exposures] == [1_000_000_000 + k * 40_000_000 for k in range(8)]
    assert not [r for r in got if isinstance(r, VisionFix)]
    out = capsys.readouterr().out
    assert "8 frames," in out and "0 detected" in out
    assert "bad image: 64 x 48 px, but camera 'sztaki-wide' is 2048 x 1536 px" in out
