"""Frame sources with honest times, and the source -> autopilot clock map."""
import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets.errors import DatasetError
from datasets.video import (ClockMap, ImageFolderSource, VideoFileSource, open_video,
                            pair_triggers)


def _frame(k, w=64, h=48):
    img = np.zeros((h, w, 3), np.uint8)
    cv2.putText(img, str(k), (5, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
    return img


def test_video_file_times_come_from_the_container(tmp_path):
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert w.isOpened()
    for k in range(12):
        w.write(_frame(k))
    w.release()
    with open_video(path) as src:
        assert isinstance(src, VideoFileSource)
        frames = list(src)
    assert len(frames) == 12 and all(f.clock == "container" for f in frames)
    t = np.array([f.t_src_ns for f in frames])
    np.testing.assert_allclose(np.diff(t), 100_000_000, atol=1_000_000)
    assert frames[0].image.shape == (48, 64, 3)


def test_image_folder_with_csv_and_with_names(tmp_path):
    a = tmp_path / "a"
    a.mkdir()
    rows = ["file,t_ns"]
    for k, t in enumerate([300, 100, 200]):
        cv2.imwrite(str(a / f"img{k}.png"), _frame(k))
        rows.append(f"img{k}.png,{t}")
    (a / "timestamps.csv").write_text("\n".join(rows) + "\n")
    frames = list(open_video(a))
    assert [f.t_src_ns for f in frames] == [100, 200, 300]  # sorted by capture time
    b = tmp_path / "b"
    b.mkdir()
    for t in (5_000_000_000, 5_100_000_000):
        cv2.imwrite(str(b / f"frame_{t}.png"), _frame(0))
    assert [f.t_src_ns for f in ImageFolderSource(b)] == [5_000_000_000, 5_100_000_000]


@pytest.mark.parametrize("case", ["no times", "missing row", "bad t", "dup", "empty", "corrupt"])
def test_bad_folders_are_refused_with_the_reason(tmp_path, case):
    d = tmp_path / "d"
    d.mkdir()
    cv2.imwrite(str(d / "one.png"), _frame(1))
    if case == "missing row":
        (d / "timestamps.csv").write_text("file,t_ns\nother.png,5\n")
    elif case == "bad t":
        (d / "timestamps.csv").write_text("file,t_ns\none.png,soon\n")
    elif case == "dup":
        cv2.imwrite(str(d / "two.png"), _frame(2))
        (d / "timestamps.csv").write_text("file,t_ns\none.png,5\ntwo.png,5\n")
    elif case == "empty":
        (d / "one.png").unlink()
    elif case == "corrupt":
        (d / "one.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
        (d / "timestamps.csv").write_text("file,t_ns\none.png,5\n")
    with pytest.raises(DatasetError) as exc:
        list(open_video(d))
    assert str(d) in str(exc.value) or "timestamps.csv" in str(exc.value)
    if case == "corrupt":
        assert "none of its 1 images can be decoded" in str(exc.value)


def test_unusable_specs(tmp_path):
    with pytest.raises(DatasetError, match="nowhere"):
        open_video(tmp_path / "nowhere.mp4")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 10)
    with pytest.raises(DatasetError, match="junk.mp4"):
        list(open_video(junk))


@given(st.floats(-5e9, 5e9), st.floats(-1e-4, 1e-4), st.integers(0, 2**31))
def test_clock_fit_recovers_offset_and_drift(offset, drift, seed):
    rng = np.random.default_rng(seed)
    t_src = np.arange(200) * 100_000_000 + 7_000_000_000
    jitter = rng.normal(0, 2e6, len(t_src))  # 2 ms trigger jitter
    t_ap = offset + (1 + drift) * t_src + jitter
    t_ap[17] += 5e8  # one trigger matched to the wrong frame
    m = ClockMap.fit(t_src, t_ap)
    mid = int(t_src.mean())
    err = m.to_autopilot_ns(mid) - (offset + (1 + drift) * mid)
    assert abs(err) < 4 * m.offset_sigma_ns + 1e3
    # the mismatched trigger is always dropped; a genuine 4-sigma pair may be too (~1 % each run)
    assert 195 <= m.pairs_used <= 199 and 1.5e6 < m.residual_rms_ns < 2.5e6
    assert m.offset_sigma_ns == pytest.approx(m.residual_rms_ns / np.sqrt(m.pairs_used))


def test_fixed_offset():
    m = ClockMap.fixed(-250_000_000)
    assert m.to_autopilot_ns(1_000_000_000) == 750_000_000
    with pytest.raises(ValueError):
        ClockMap.fit([1, 2], [3, 4])


# --- pairing frames with camera triggers (pair_triggers) ---------------------------------------
P_NS = 100_000_000  # 10 Hz


def _case(n=300, offset=12_345_678_901, drift=20e-6, jitter_ns=2e6, drop_frames=(), drop_triggers=(),
          s0=40, x0=3_000_000_000, seed=0):
    """Frames (honest source times) and triggers of one camera; returns the frame times, the
    trigger seqs and times, and the true seq of each frame kept."""
    rng = np.random.default_rng(seed)
    n_all = np.arange(n)
    t_src = x0 + n_all * P_NS
    t_ap = offset + (1 + drift) * t_src + rng.normal(0, jitter_ns, n)
    frames = [k for k in n_all if k not in set(drop_frames)]
    trig = [k for k in n_all if k not in set(drop_triggers)]
    return ([int(t_src[k]) for k in frames], [s0 + k for k in trig],
            [int(round(t_ap[k])) for k in trig], [s0 + k for k in frames], (offset, drift))


def _true_at(truth, t_src):
    offset, drift = truth
    return offset + (1 + drift) * t_src


def _assert_pairs_correct(p, frames_t, true_seq):
    for pos, seq in zip(p.frame_pos, p.trigger_seq):
        assert seq == true_seq[pos], (pos, seq, true_seq[pos])
    assert p.t_src_ns == tuple(frames_t[k] for k in p.frame_pos)


def test_dropped_frames_do_not_shift_the_later_pairs():
    # frames 5, 6 and 100 lost by the camera (their triggers exist); trigger 50 and 200 lost
    ft, seq, ta, true_seq, truth = _case(drop_frames=(5, 6, 100), drop_triggers=(50, 200))
    p = pair_triggers(ft, seq, ta)
    assert p.clock is not None and p.reason == ""
    _assert_pairs_correct(p, ft, true_seq)
    assert p.pairs_used == len(ft) - 2 and p.outliers == 0 and p.ambiguous == 0
    assert p.frames_without_trigger == 2  # the frames of triggers 50 and 200
    assert p.triggers_without_frame == 3  # the triggers of frames 5, 6, 100
    # the slope through ~300 triggers with 2 ms jitter: sigma ~ 1.3 us per period
    assert p.period_ns == pytest.approx(P_NS * (1 + 20e-6), abs=6_000)
    mid = int(np.median(ft))
    # 2 ms jitter over ~300 pairs: the mapped time within 0.5 ms (4 sigma ~ 0.46 ms)
    assert abs(p.clock.to_autopilot_ns(mid) - _true_at(truth, mid)) < 0.5e6
    # over 30 s with 2 ms jitter the rate is known to ~13 ppm (1 sigma)
    assert p.clock.drift == pytest.approx(20e-6, abs=55e-6)
    # pairing frame k with trigger k (the naive rule) would shift every pair after frame 5
    # by two triggers: the case really tests the drop handling
    naive = ClockMap.fit(ft[:len(ta)], ta[:len(ft)], with_drift=False)
    assert abs(naive.to_autopilot_ns(mid) - _true_at(truth, mid)) > 100e6


def test_duplicated_and_stray_triggers_are_counted_not_paired():
    ft, seq, ta, true_seq, truth = _case(jitter_ns=1e6, seed=3)
    seq, ta = list(seq), list(ta)
    for k in (10, 11, 12):  # received twice (same seq, same time)
        seq.append(seq[k])
        ta.append(ta[k])
    seq.append(seq[30])  # the same seq again 20 ms later: frame 30 cannot tell which
    ta.append(ta[30] + 20_000_000)
    seq.append(seq[60])  # the same seq 250 ms later: far from any frame of its own
    ta.append(ta[60] + 250_000_000)
    seq.append(999)  # a stray trigger 50 ms after trigger 80 (between two frames)
    ta.append(ta[80] + 50_000_000)
    p = pair_triggers(ft, seq, ta)
    _assert_pairs_correct(p, ft, true_seq)
    assert p.duplicate_triggers == 3 + 1  # the exact repeats and the far repeat of seq 60
    assert p.ambiguous == 1 and 30 not in p.frame_pos  # the near repeat
    assert p.pairs_used == len(ft) - 1 and p.outliers == 0
    assert p.triggers_without_frame == 1  # the stray one
    mid = int(np.median(ft))
    assert abs(p.clock.to_autopilot_ns(mid) - _true_at(truth, mid)) < 0.3e6
    assert p.summary()["pairs_rejected"] == 1


def test_a_trigger_far_off_its_frame_is_an_outlier():
    ft, seq, ta, true_seq, truth = _case(jitter_ns=0.5e6, drift=0.0, seed=4)
    ta = list(ta)
    ta[77] += 25_000_000  # within the 30 ms tolerance, 50 sigma off the line
    p = pair_triggers(ft, seq, ta, with_drift=False)
    assert p.outliers == 1 and 77 not in p.frame_pos
    _assert_pairs_correct(p, ft, true_seq)
    assert abs(p.clock.offset_ns - truth[0]) < 0.2e6


def test_video_and_log_cover_different_spans():
    # the log triggered before the video began recording only if first_seq says so
    ft, seq, ta, true_seq, truth = _case(n=200, drift=0.0, s0=0)
    late = [t for t, s in zip(ft, true_seq) if s >= 20]
    late_seq = [s for s in true_seq if s >= 20]
    p = pair_triggers(late, seq, ta, first_seq=20, with_drift=False)
    _assert_pairs_correct(p, late, late_seq)
    assert p.pairs_used == len(late) and p.triggers_outside == 20
    # frames beyond the last trigger: outside, not "without trigger"
    p = pair_triggers(ft, seq[:150], ta[:150], with_drift=False)
    assert p.pairs_used == 150 and p.frames_outside == 50 and p.frames_without_trigger == 0
    # the first received trigger is lost and first_seq not given: every pair one period off
    # (what no pairing can see; docs/analyze.md says so)
    p = pair_triggers(ft, seq[1:], ta[1:], with_drift=False)
    assert abs(p.clock.offset_ns - (truth[0] + P_NS)) < 1e6


@pytest.mark.parametrize("frames_every, reason", [(3, "not one trigger per frame"),
                                                  (None, "no camera triggers")])
def test_no_clock_when_frames_and_triggers_do_not_match(frames_every, reason):
    ft, seq, ta, _, _ = _case(n=60)
    if frames_every is None:
        seq, ta = [], []
    else:
        ft = ft[::frames_every]
    p = pair_triggers(ft, seq, ta)
    assert p.clock is None and reason in p.reason and p.pairs_used == 0
    # triggers at the frames' rate on average but +-45 ms off a regular clock (another camera,
    # triggered on distance): most frames find no trigger within the tolerance
    ft, seq, ta, _, _ = _case(n=60, jitter_ns=0.0)
    assert pair_triggers(ft, seq, ta).pairs_used == 60
    rng = np.random.default_rng(1)
    uneven = [t + int(rng.uniform(-45e6, 45e6)) for t in ta]
    p = pair_triggers(ft, seq, uneven)
    assert p.clock is None and ("at least half" in p.reason or "one clock line" in p.reason), p


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31), st.floats(-1e10, 1e10), st.floats(-1e-4, 1e-4),
       st.floats(0.0, 5e6), st.integers(0, 30), st.integers(0, 30))
def test_pairing_recovers_offset_and_pairs_under_random_drops(seed, offset, drift, jitter,
                                                             n_drop_f, n_drop_t):
    rng = np.random.default_rng(seed)
    n = 250
    drop_f = set(rng.choice(np.arange(1, n - 1), n_drop_f, replace=False).tolist())
    drop_t = set(rng.choice(np.arange(1, n - 1), n_drop_t, replace=False).tolist())  # inside
    ft, seq, ta, true_seq, truth = _case(n=n, offset=int(offset), drift=drift, jitter_ns=jitter,
                                         drop_frames=drop_f, drop_triggers=drop_t, seed=seed)
    p = pair_triggers(ft, seq, ta)
    assert p.clock is not None, p.reason
    _assert_pairs_correct(p, ft, true_seq)
    both = sum(1 for k in range(n) if k not in drop_f and k not in drop_t)
    # jitter up to 5 ms against a 30 ms tolerance: a genuine pair is only lost as a > 4-sigma
    # outlier of the fit
    assert both - 3 <= p.pairs_used <= both
    assert p.frames_without_trigger == len(drop_t - drop_f)
    assert p.triggers_without_frame == len(drop_f - drop_t)
    mid = int(np.median(ft))
    # stated tolerance: the mapped time within 4 sigma of the fit (sigma ~ jitter / sqrt(n)),
    # and never worse than 1 ms
    err = abs(p.clock.to_autopilot_ns(mid) - _true_at(truth, mid))
    assert err < max(4 * p.clock.offset_sigma_ns, 1e4) and err < 1e6


def test_frame_times_without_decoding_match_the_frames(tmp_path):
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    for k in range(9):
        w.write(_frame(k))
    w.release()
    src = open_video(path)
    times = src.frame_times_ns()
    assert times == [f.t_src_ns for f in src] and len(times) == 9
    d = tmp_path / "d"
    d.mkdir()
    for t in (7_000, 5_000):
        cv2.imwrite(str(d / f"f_{t}.png"), _frame(0))
    assert open_video(d).frame_times_ns() == [5_000, 7_000]


def test_an_hour_of_pairs_with_drops_on_both_sides():
    """A 1 h recording at 10 Hz (the rate fit's columns differ by 1e12 in ns: it is solved in
    seconds), 300 frames and 300 triggers lost at random, 2 ms jitter, 20 ppm drift."""
    n = 36_000
    rng = np.random.default_rng(7)
    drop_f = set(rng.choice(np.arange(1, n - 1), 300, replace=False).tolist())
    drop_t = set(rng.choice(np.arange(1, n - 1), 300, replace=False).tolist())
    ft, seq, ta, true_seq, truth = _case(n=n, drift=20e-6, drop_frames=drop_f, drop_triggers=drop_t,
                                         seed=7)
    p = pair_triggers(ft, seq, ta)
    assert p.clock is not None, p.reason
    _assert_pairs_correct(p, ft, true_seq)
    both = n - len(drop_f | drop_t)
    assert both - 5 <= p.pairs_used <= both
    assert p.frames_without_trigger == len(drop_t - drop_f)
    assert p.triggers_without_frame == len(drop_f - drop_t)
    mid = int(np.median(ft))
    # sigma ~ 2 ms / sqrt(35 400) ~ 11 us
    assert abs(p.clock.to_autopilot_ns(mid) - _true_at(truth, mid)) < 4 * p.clock.offset_sigma_ns
    assert p.clock.drift == pytest.approx(20e-6, abs=0.1e-6)


def _noise(shape=(40, 50)):
    return (np.random.default_rng(1).random(shape) * 255).astype(np.uint8)


def test_decode_image_reports_what_the_codec_prints_instead_of_printing_it(capfd):
    from datasets.video import decode_image

    img = _noise()
    png = cv2.imencode(".png", img)[1].tobytes()
    good = decode_image(png)
    assert good.warnings == () and np.array_equal(good.image, img)
    jpg = bytearray(cv2.imencode(".jpg", img)[1].tobytes())
    jpg[-2:-2] = bytes(16)  # stray bytes before the end marker (0xFFD9)
    damaged = decode_image(bytes(jpg))
    assert damaged.image is not None and damaged.image.shape == img.shape
    assert any("Corrupt JPEG" in w for w in damaged.warnings)
    flipped = bytearray(png)
    flipped[len(flipped) // 2] ^= 0xFF
    bad = decode_image(bytes(flipped))
    assert bad.image is None and any(w.startswith("libpng error") for w in bad.warnings)
    assert decode_image(b"").image is None
    err = capfd.readouterr().err
    assert "libpng" not in err and "Corrupt JPEG" not in err


def test_decode_image_passes_other_output_on_to_stderr(monkeypatch, capfd):
    import os

    from datasets import video

    def noisy(buf, mode):
        os.write(2, b"libpng warning: iCCP: known incorrect sRGB profile\n")
        os.write(2, b"another thread's log line\n")
        return np.zeros((2, 2), np.uint8)

    monkeypatch.setattr(cv2, "imdecode", noisy)
    out = video.decode_image(b"\x89PNG")
    assert out.warnings == ("libpng warning: iCCP: known incorrect sRGB profile",)
    err = capfd.readouterr().err
    assert "another thread's log line" in err and "iCCP" not in err


def test_read_image_names_the_file(tmp_path):
    from datasets.video import read_image

    with pytest.raises(DatasetError, match="no-such.png.*cannot read"):
        read_image(tmp_path / "no-such.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(DatasetError, match="empty.png.*empty file"):
        read_image(tmp_path / "empty.png")
    (tmp_path / "text.jpg").write_bytes(b"plain text")
    with pytest.raises(DatasetError, match="text.jpg.*cannot decode"):
        read_image(tmp_path / "text.jpg")
