"""Bad images: the detector returns a not-detected result with the reason, never raises; the
CLI says which file it could not read."""
import numpy as np
import pytest

from fuzz import corpus
from vision.image import ImageError, to_gray_u8

from .conftest import failures_by_class


def test_every_bad_image_is_a_not_detected_reason():
    failures, rows = failures_by_class(corpus.image_cases(encoded_variants=6))
    assert not failures, failures
    assert rows["image: corrupt PNG/JPEG"].tried >= 20


@pytest.mark.parametrize("make, reason", [
    (lambda: np.zeros((0, 0), np.uint8), "empty"),
    (lambda: np.zeros((1, 1), np.uint8), "at least 16 x 16"),
    (lambda: np.zeros((64, 64, 2), np.uint8), "1, 3 or 4 channels"),
    (lambda: np.zeros((64, 64), np.int8), "unsupported image dtype int8"),
    (lambda: np.full((64, 64), np.nan), "NaN"),
])
def test_reasons_say_what_is_wrong(make, reason):
    with pytest.raises(ImageError, match=reason):
        to_gray_u8(make())


def test_big_endian_16_bit_equals_native():
    # was: ">u2" (a raw big-endian frame) refused as an unsupported dtype
    a = (np.arange(64 * 64, dtype=np.uint16).reshape(64, 64) * 13)
    np.testing.assert_array_equal(to_gray_u8(a.astype(">u2")), to_gray_u8(a))


def test_cli_detect_names_unreadable_files(tmp_path, capsys):
    import cv2

    from runwaynav.cli import main

    img = np.zeros((1024, 1280), np.uint8)
    ok, png = cv2.imencode(".png", img)
    files = {"empty.png": b"", "cut.png": png.tobytes()[:100], "text.jpg": b"hello"}
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    status = main(["detect", "--camera", "c2land", "--marker", "loan09",
                   *(str(tmp_path / n) for n in files), str(tmp_path / "missing.png")])
    out = capsys.readouterr()
    assert status == 1 and "Traceback" not in out.err
    for name in (*files, "missing.png"):
        line = next(ln for ln in out.out.splitlines() if name in ln)
        assert "not detected" in line and "unreadable image" in line


def test_the_image_fuzz_target_keeps_the_contract_on_its_seeds():
    # the `image` fuzz target's checks (fuzz.targets.check_image) on its seeds: a rendered
    # frame (JPEG) is detected, the other seeds are refused with a reason
    from fuzz import targets

    target = targets.TARGETS["image"]
    seeds = target.seeds()
    for seed in seeds:
        target.one_input(seed)  # raises Finding on a breach
    import cv2
    det = targets.check_image(cv2.imdecode(np.frombuffer(seeds[0][1:], np.uint8),
                                           cv2.IMREAD_UNCHANGED), "seed 0")
    assert det.detected


def test_diagonal_stripes_are_refused_quickly():
    # was (found by the `image` fuzzer): 2.6 s CPU (another such frame 18 s) in
    # vision/quads.py side_pairs, 100x a normal frame; now QuadOptions.max_segments caps the
    # quadratic pairwise tests (0.26 s measured)
    import time

    from fuzz import targets

    # a 0..255 ramp with one dark pixel, 257 bytes repeated over 1280 x 1024: each row is the
    # one above shifted by 5 px
    tile = np.insert(np.arange(256).astype(np.uint8), 233, 14)
    img = np.resize(tile, 1024 * 1280).reshape(1024, 1280)
    t0 = time.process_time()
    det = targets.detector().detect(img)
    assert not det.detected and det.reason
    assert time.process_time() - t0 < 0.5  # a normal frame: 0.02-0.1 s


#: found by the `image` fuzzer (run 2, libFuzzer's out-of-memory artifact): this pattern repeated
#: over a 1280 x 1024 uint8 frame made `detect` take 12.9 s CPU and 3.8 GB peak RSS
OOM_PATTERN = bytes.fromhex(
    "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f2021" + "e7" * 46 +
    "22232425262728292a2b2c2d2e2f30313233343536373839ba3b3c3d3e3f404142434445464748494a4b4c"
    "2d2e2f303132333435363738393a3b3c3d3e3f404142434445464748494a4b4c4d4e4f50510000000398"
    + "00" * 78 + "7a7b7c7d7e7f808182838485868788898a8b8c8d8e8f909192939495969798999a9b9c9d9e9f"
    "a0a1a2a3a4a5a6a7a8a9aaabacadaeafb0b1b2b3b4b5b6b7b8b9babbbcbdbebfc0c1c2c3c4e5e6e7"
    + "00" * 19 + "fbfcfdfeff")


def test_diagonal_stripes_do_not_exhaust_memory():
    # was: 9 453 x 9 440 side segments, 13.8 s CPU and 3.8 GB in side_pairs
    import tracemalloc

    from fuzz import targets

    img = np.resize(np.frombuffer(OOM_PATTERN, np.uint8), 1024 * 1280).reshape(1024, 1280)
    tracemalloc.start()
    try:
        det = targets.detector().detect(img)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert not det.detected and peak < 500e6  # numpy's buffers are traced


def test_side_pairs_cap_keeps_the_longest_segments_and_indexes_the_originals():
    from vision.chains import Segments
    from vision.edges import EdgeKind
    from vision.quads import QuadOptions, longest, side_pairs

    def segs(kind, x, length):
        n = len(x)
        p0 = np.column_stack([x, np.full(n, 100.0)])
        p1 = np.column_stack([x, 100.0 + np.asarray(length, float)])
        return Segments(kind, p0, p1, np.full(n, 10), np.ones(n), np.zeros(n))

    # left segments at x = 0, 10, ..., the long ones at odd positions; one right at x = 500
    n = 20
    lengths = np.where(np.arange(n) % 2 == 1, 80.0, 40.0)
    left = segs(EdgeKind.LEFT, 10.0 * np.arange(n), lengths)
    right = segs(EdgeKind.RIGHT, np.array([300.0]), [80.0])
    top3 = longest(left, 3)
    assert len(top3) == 3 and set(top3) <= set(range(1, n, 2)) and list(top3) == sorted(top3)
    assert list(longest(left, n + 5)) == list(range(n))
    li, ri = side_pairs(left, right, QuadOptions())
    assert sorted(li) == list(range(n)) and set(ri) == {0}
    li, ri = side_pairs(left, right, QuadOptions(max_segments=5))
    assert len(li) == 5 and all(i % 2 == 1 for i in li) and set(ri) == {0}


@pytest.mark.parametrize("scale", [1e-3, 1e-6, 1e-12, 0.0, float("nan")])
def test_a_homography_that_shrinks_the_marker_is_refused_without_a_huge_top_view(scale):
    # was (found by the `image` fuzzer, run 4, on damaged JPEGs of a rendered frame): a match
    # whose homography shrinks the marker far below a pixel made stage 5's top-view margins
    # (centroid window / px per m) and so the top view unbounded: MemoryError for 51.1 TiB
    # out of `detect`, and another input 27 s of CPU at 3.9 GB peak RSS; now the margins are
    # at most half the marker and a degenerate scale is a PoseError
    import resource
    import time

    from datasets.camera import load_camera
    from datasets.runway import load_marker
    from vision.pose import PoseError
    from vision.refine import RefineOptions, refine_corners

    gray = np.full((1024, 1280), 100, np.uint8)
    H = np.array([[scale, 0.0, 640.0], [0.0, scale, 512.0], [0.0, 0.0, 1.0]])
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.process_time()
    with pytest.raises(PoseError):
        refine_corners(gray, load_camera("c2land"), load_marker("septfonds"), H, RefineOptions())
    assert time.process_time() - t0 < 2.0  # 0.2 s measured at 1e-3, ~0 below
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 500_000  # kB
