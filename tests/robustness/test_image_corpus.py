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
