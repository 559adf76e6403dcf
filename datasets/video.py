"""Camera frame sources (video file, image folder, device, network stream) and clock mapping.

Every frame comes with an honest capture time on the *source* clock:

- a video file: the container's presentation time of the frame (``CAP_PROP_POS_MSEC``);
- an image folder: a ``timestamps.csv`` beside the images (``file,t_ns``), or nanosecond times in
  the file names (``frame_001234567890.png``, the last run of digits); without either the folder
  is refused rather than given invented times;
- a device or network stream: the host's monotonic clock when the frame was grabbed (the source
  gives nothing better), with the grab latency left to the clock map's offset.

:class:`ClockMap` maps source times onto the autopilot's clock, ``t_ap = offset + (1 + drift) *
t_src``, estimated by a robust line fit through pairs of the same events on both clocks (a
frame's time in the video and the autopilot's CAMERA_TRIGGER of it; or TIMESYNC / SYSTEM_TIME
pairs), with the offset's standard uncertainty reported. A known fixed offset can be given
instead. :func:`pair_triggers` makes the frame / trigger pairs (``runwaynav live --video`` and
``runwaynav analyze --video``): from the triggers' sequence numbers and times, then the nearest
trigger in mapped time, so that dropped frames and lost, duplicated or jittered triggers do not
shift the pairs; :meth:`FrameSource.frame_times_ns` gives a recorded source's frame times
without keeping its images.
"""
from __future__ import annotations

import abc
import csv
import logging
import math
import os
import re
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from datasets.errors import DatasetError

log = logging.getLogger(__name__)

_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


@dataclass(frozen=True)
class VideoFrame:
    """One frame from a source.

    Attributes:
        index: frame number in the source (0-based; an image of a folder that cannot be decoded
            is skipped but keeps its number).
        t_src_ns: capture time on the source clock, integer ns.
        image: the decoded image, (H, W, 3) uint8 BGR or (H, W) uint8.
        clock: where ``t_src_ns`` came from: ``container``, ``file``, ``host``.
        warnings: what the image codec reported while decoding the frame (a damaged JPEG
            decodes, with part of the picture wrong: :func:`decode_image`); empty if nothing.
    """

    index: int
    t_src_ns: int
    image: np.ndarray
    clock: str
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class DecodedImage:
    """:func:`decode_image`'s result: the image (None if it could not be decoded) and the
    messages the codec printed while decoding it."""

    image: np.ndarray | None
    warnings: tuple[str, ...]


#: what libjpeg, libpng and OpenCV's image codecs print to the C standard error
_CODEC_LINE = re.compile(r"^(libpng (error|warning)|Corrupt JPEG data|Premature end of JPEG|"
                         r"Invalid SOS|Bogus |Unsupported marker|Warning:|\[ *(WARN|ERROR))",
                         re.IGNORECASE)
_FD2_LOCK = threading.Lock()
_FD2_SINK: list[int] = []  # one temporary file per process, reused by every decode


def _fd2_sink() -> int:
    """The descriptor of the process's temporary file that takes the codec's output (made on
    first use, emptied before each decode; held under ``_FD2_LOCK``)."""
    if not _FD2_SINK:
        fd, path = tempfile.mkstemp(prefix="runwaynav-codec-")
        os.unlink(path)  # anonymous: gone with the process
        _FD2_SINK.append(fd)
    fd = _FD2_SINK[0]
    os.lseek(fd, 0, os.SEEK_SET)
    os.ftruncate(fd, 0)
    return fd


def decode_image(data: bytes | np.ndarray, flags: int | None = None) -> DecodedImage:
    """Decode an encoded image (``cv2.imdecode``, default ``IMREAD_UNCHANGED``) and return what
    the codec reported instead of letting it print to the process's standard error.

    libjpeg and libpng write their warnings and errors straight to file descriptor 2
    (``Corrupt JPEG data: 1518 extraneous bytes before marker 0xd9``, ``libpng error: IDAT: CRC
    error``): a JPEG with a flipped bit still decodes, with part of the picture wrong, and the
    only sign of it is that line. The descriptor is redirected to a temporary file for the
    decode (one file per process, reused; one decode at a time in the process); the codec's lines become
    :attr:`DecodedImage.warnings`, anything else written to it meanwhile (another thread's
    log) is passed on to the real standard error.
    """
    import cv2

    buf = np.frombuffer(data, np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) \
        else np.asarray(data, np.uint8).ravel()
    if buf.size == 0:
        return DecodedImage(None, ("no data",))
    mode = cv2.IMREAD_UNCHANGED if flags is None else flags
    with _FD2_LOCK:
        try:
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError):  # no standard error to take over: decode as it is
            return DecodedImage(cv2.imdecode(buf, mode), ())
        try:
            sink = _fd2_sink()
            os.dup2(sink, 2)
            try:
                image = cv2.imdecode(buf, mode)
            finally:
                os.dup2(saved, 2)
            size = os.lseek(sink, 0, os.SEEK_CUR)
            text = os.pread(sink, size, 0).decode("utf-8", "replace") if size else ""
        finally:
            os.close(saved)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    codec = tuple(ln for ln in lines if _CODEC_LINE.match(ln))
    other = [ln for ln in lines if not _CODEC_LINE.match(ln)]
    if other:
        sys.stderr.write("\n".join(other) + "\n")
    return DecodedImage(image, codec)


def read_image(path: str | Path, flags: int | None = None) -> DecodedImage:
    """:func:`decode_image` of a file's bytes.

    Raises:
        DatasetError: naming the file, when it cannot be read or decoded.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise DatasetError(path, f"cannot read it: {exc.strerror or exc}") from None
    if not data:
        raise DatasetError(path, "empty file, not an image")
    out = decode_image(data, flags)
    if out.image is None:
        why = f": {'; '.join(out.warnings)}" if out.warnings else ""
        raise DatasetError(path, f"cannot decode this image{why}")
    return out


class FrameSource(abc.ABC):
    """Frames in capture order; a context manager; iterating yields :class:`VideoFrame`."""

    def __init__(self, name: str) -> None:
        self.name = name
        #: frames skipped because they could not be read or decoded (image folders)
        self.unreadable = 0
        #: frames that decoded with codec warnings (:attr:`VideoFrame.warnings`)
        self.decode_warnings = 0

    @abc.abstractmethod
    def frames(self) -> Iterator[VideoFrame]:
        """Frames in capture order. Raises DatasetError naming the source on damage."""

    def __iter__(self) -> Iterator[VideoFrame]:
        return self.frames()

    def frame_times_ns(self) -> list[int]:
        """The capture time of every frame, in order, without keeping the images (a recorded
        source only: for post-flight synchronisation before the frames are processed).

        Raises:
            DatasetError: a live source (its frames have no times before they are grabbed), or
                a damaged source.
        """
        raise DatasetError(self.name, "a live camera or stream has no recorded frame times: "
                           "give a video file or an image folder")

    def close(self) -> None:
        """Release the source."""

    def __enter__(self) -> "FrameSource":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class VideoFileSource(FrameSource):
    """A video file read with OpenCV; times are the container's presentation times."""

    def __init__(self, path: str | Path) -> None:
        super().__init__(str(path))
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetError(self.path, "no such video file")
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise DatasetError(self.path, "OpenCV cannot open this as a video")
        self.fps = float(self._cap.get(cv2.CAP_PROP_FPS)) or float("nan")

    def _time_ns(self, cap: object, index: int, last: int | None) -> int:
        """The presentation time of the frame just grabbed / read from ``cap``, ns."""
        import cv2

        ms = float(cap.get(cv2.CAP_PROP_POS_MSEC))  # type: ignore[attr-defined]
        if not math.isfinite(ms) or ms < 0:
            raise DatasetError(self.path, f"frame {index} has no presentation time", index)
        t = int(round(ms * 1e6))
        if last is not None and t <= last:
            if math.isfinite(self.fps) and self.fps > 0:
                t = last + int(round(1e9 / self.fps))  # some containers repeat the last pts
            else:
                raise DatasetError(self.path, f"frame {index} time does not increase", index)
        return t

    def frames(self) -> Iterator[VideoFrame]:
        index, last = 0, None
        while True:
            ok, image = self._cap.read()
            if not ok or image is None:
                if index == 0:
                    raise DatasetError(self.path, "no frame could be decoded")
                return
            last = self._time_ns(self._cap, index, last)
            yield VideoFrame(index, last, image, "container")
            index += 1

    def frame_times_ns(self) -> list[int]:
        """Every frame's time, read without decoding the images (a capture of its own: the
        frames of :meth:`frames` are not consumed); the same times :meth:`frames` gives."""
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        try:
            times: list[int] = []
            last = None
            while cap.grab():
                last = self._time_ns(cap, len(times), last)
                times.append(last)
        finally:
            cap.release()
        if not times:
            raise DatasetError(self.path, "no frame could be decoded")
        return times

    def close(self) -> None:
        self._cap.release()


def _digits_time(name: str) -> int | None:
    runs = re.findall(r"\d+", Path(name).stem)
    return int(runs[-1]) if runs else None


class ImageFolderSource(FrameSource):
    """Images in a folder with a capture time for each (``timestamps.csv`` or digits in names).

    Args:
        folder: the folder.
        timestamps: a CSV with header ``file,t_ns`` (default ``folder/timestamps.csv`` if present).
    """

    def __init__(self, folder: str | Path, timestamps: str | Path | None = None) -> None:
        super().__init__(str(folder))
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DatasetError(self.folder, "no such image folder")
        files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in _IMAGE_EXT)
        if not files:
            raise DatasetError(self.folder, f"no images ({', '.join(_IMAGE_EXT)}) in the folder")
        csv_path = Path(timestamps) if timestamps else self.folder / "timestamps.csv"
        if csv_path.is_file():
            times = self._read_csv(csv_path)
            missing = [f.name for f in files if f.name not in times]
            if missing:
                raise DatasetError(csv_path, f"no time for {len(missing)} image(s), e.g. {missing[0]}")
            self._items = sorted(((times[f.name], f) for f in files), key=lambda x: x[0])
            self._clock = "file"
        else:
            stamped = [(_digits_time(f.name), f) for f in files]
            if any(t is None for t, _ in stamped):
                bad = next(f.name for t, f in stamped if t is None)
                raise DatasetError(self.folder, f"no timestamps.csv and no time in the name {bad!r}: "
                                   "frame times cannot be made up")
            self._items = sorted(stamped, key=lambda x: x[0])  # type: ignore[arg-type, return-value]
            self._clock = "file"
        ts = [t for t, _ in self._items]
        dup = [a for a, b in zip(ts, ts[1:]) if a == b]
        if dup:
            raise DatasetError(self.folder, f"two images share the time {dup[0]} ns")

    @staticmethod
    def _read_csv(path: Path) -> dict[str, int]:
        out: dict[str, int] = {}
        try:
            with open(path, newline="") as fh:
                reader = csv.DictReader(fh)
                if reader.fieldnames is None or not {"file", "t_ns"} <= set(reader.fieldnames):
                    raise DatasetError(path, "needs a header 'file,t_ns'")
                for row, rec in enumerate(reader, start=2):
                    try:
                        t = int(rec["t_ns"])
                    except (TypeError, ValueError):
                        raise DatasetError(path, f"line {row}: t_ns {rec['t_ns']!r} is not an integer",
                                           row) from None
                    if t < 0:
                        raise DatasetError(path, f"line {row}: t_ns must be >= 0", row)
                    out[rec["file"]] = t
        except UnicodeDecodeError as exc:
            raise DatasetError(path, "not a text CSV file") from exc
        return out

    def frame_times_ns(self) -> list[int]:
        return [int(t) for t, _ in self._items]

    def frames(self) -> Iterator[VideoFrame]:
        """The decodable images in time order. An image that cannot be read or decoded is
        skipped, logged and counted (:attr:`FrameSource.unreadable`), and the ones after it
        still come; one that decodes with codec warnings (a damaged JPEG) comes with them
        (:attr:`VideoFrame.warnings`, counted in :attr:`FrameSource.decode_warnings`). A folder
        none of whose images can be decoded raises :class:`DatasetError`."""
        first_problem = None
        for index, (t, path) in enumerate(self._items):  # an unreadable image keeps its number
            try:
                out = read_image(path)
            except DatasetError as exc:
                self.unreadable += 1
                first_problem = first_problem or exc.reason
                log.warning("image skipped: %s", exc)
                if self.unreadable == len(self._items):  # not one image: the folder is unusable
                    raise DatasetError(self.folder, f"none of its {len(self._items)} images can "
                                       f"be decoded (the first: {first_problem})") from None
                continue
            if out.warnings:
                self.decode_warnings += 1
                log.warning("%s: decoded with warnings: %s", path, "; ".join(out.warnings))
            yield VideoFrame(index, int(t), out.image, self._clock, out.warnings)


class LiveSource(FrameSource):
    """A camera device (``0``, ``/dev/video0``) or a network stream (``rtsp://...``).

    Frames are time-stamped with the host's monotonic clock right after the grab.
    """

    def __init__(self, spec: str | int) -> None:
        super().__init__(str(spec))
        import cv2

        self._cap = cv2.VideoCapture(spec)
        if not self._cap.isOpened():
            raise DatasetError(str(spec), "cannot open the camera or stream")

    def frames(self) -> Iterator[VideoFrame]:
        index = 0
        while True:
            ok = self._cap.grab()
            t = time.monotonic_ns()
            if not ok:
                return
            ok, image = self._cap.retrieve()
            if not ok or image is None:
                return
            yield VideoFrame(index, t, image, "host")
            index += 1

    def close(self) -> None:
        self._cap.release()


def open_video(spec: str | Path) -> FrameSource:
    """A source from a spec: a folder, a video file, a device number, or a stream URL."""
    text = str(spec)
    if re.fullmatch(r"\d+", text):
        return LiveSource(int(text))
    if re.match(r"^[a-z][a-z0-9+.-]*://", text):
        return LiveSource(text)
    path = Path(text)
    if path.is_dir():
        return ImageFolderSource(path)
    if path.is_file():
        return VideoFileSource(path)
    if text.startswith("/dev/"):
        return LiveSource(text)
    raise DatasetError(text, "not a folder, a video file, a device number or a stream URL")


@dataclass(frozen=True)
class ClockMap:
    """``t_ap = offset_ns + (1 + drift) * t_src``.

    Attributes:
        offset_ns: offset, ns.
        drift: relative rate difference (dimensionless; 1e-5 = 10 ppm).
        offset_sigma_ns: standard uncertainty of the mapped time near the middle of the fit.
        residual_rms_ns: scatter of the pairs about the line.
        pairs_used: pairs inside the robust fit (outliers excluded).
    """

    offset_ns: float
    drift: float = 0.0
    offset_sigma_ns: float = 0.0
    residual_rms_ns: float = 0.0
    pairs_used: int = 0

    @classmethod
    def fixed(cls, offset_ns: int) -> "ClockMap":
        """A known, fixed offset (uncertainty 0 by declaration)."""
        return cls(float(offset_ns))

    def to_autopilot_ns(self, t_src_ns: int) -> int:
        return int(round(self.offset_ns + (1.0 + self.drift) * t_src_ns))

    @classmethod
    def fit(cls, t_src_ns: Sequence[int], t_ap_ns: Sequence[int], with_drift: bool = True,
            outlier_sigma: float = 4.0) -> "ClockMap":
        """Robust least-squares line through event pairs (iteratively dropping > 4-sigma
        outliers, e.g. a trigger matched to the wrong frame).

        Raises:
            ValueError: fewer than 2 pairs (3 with drift), or non-finite times.
        """
        return cls.fit_with_mask(t_src_ns, t_ap_ns, with_drift, outlier_sigma)[0]

    @classmethod
    def fit_with_mask(cls, t_src_ns: Sequence[int], t_ap_ns: Sequence[int], with_drift: bool = True,
                      outlier_sigma: float = 4.0) -> tuple["ClockMap", np.ndarray]:
        """:meth:`fit`, and which pairs it kept (bool mask; False: an outlier)."""
        x = np.asarray(t_src_ns, dtype=np.float64)
        y = np.asarray(t_ap_ns, dtype=np.float64)
        need = 3 if with_drift else 2
        if x.shape != y.shape or x.ndim != 1 or len(x) < need:
            raise ValueError(f"need at least {need} pairs of equal length")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError("clock pairs must be finite")
        x0 = float(np.mean(x))
        keep = np.ones(len(x), dtype=bool)
        for _ in range(10):
            xs, ys = x[keep] - x0, y[keep] - x[keep]
            if with_drift:
                # the slope in seconds: with ns the two columns differ by ~1e12 over an hour and
                # lstsq's default rcond drops the constant one
                A = np.vstack([np.ones_like(xs), xs / 1e9]).T
                coef, *_ = np.linalg.lstsq(A, ys, rcond=None)
                coef[1] /= 1e9
                pred = coef[0] + coef[1] * (x - x0)
            else:
                coef = np.array([np.mean(ys), 0.0])
                pred = np.full_like(x, coef[0])
            r = (y - x) - pred
            sigma = float(np.std(r[keep], ddof=len(coef) if with_drift else 1)) if keep.sum() > need else 0.0
            new = np.abs(r) <= max(outlier_sigma * sigma, 1000.0)  # floor: 1 us, MAVLink resolution
            if np.array_equal(new, keep) or new.sum() < need:
                break
            keep = new
        n = int(keep.sum())
        a, b = float(coef[0]), float(coef[1])
        return cls(offset_ns=a - b * x0, drift=b, offset_sigma_ns=sigma / math.sqrt(max(n, 1)),
                   residual_rms_ns=sigma, pairs_used=n), keep


#: a trigger repeating the sequence number of an earlier one within this time is the same
#: trigger received twice (a re-sent or duplicated message), ns
DUPLICATE_TRIGGER_NS = 1_000_000
#: largest believable rate difference of two clocks (crystals: ~100 ppm); beyond it the pairs
#: are not of the same events
MAX_CLOCK_DRIFT = 1e-3


@dataclass(frozen=True)
class TriggerPairing:
    """What :func:`pair_triggers` made of a video's frames and the autopilot's camera triggers.

    Every frame is in exactly one of: paired (``pairs_used``), ``outliers`` (paired, refused by
    the robust fit), ``ambiguous`` (two triggers within the tolerance, or one trigger nearest
    to two frames), ``frames_without_trigger`` (inside the triggers' span: a trigger was lost),
    ``frames_outside`` (before the first or after the last trigger). Every trigger received is
    paired, an outlier's, a candidate of an ambiguous frame, ``duplicate_triggers`` (its
    sequence number received again), ``triggers_without_frame`` (inside the video's span: a
    frame was dropped) or ``triggers_outside`` (before the first or after the last frame).

    Attributes:
        clock: the source -> autopilot map fitted through the kept pairs (None: ``reason``).
        reason: why there is no clock ("" when there is one).
        frame_pos, trigger_seq, t_src_ns, t_ap_ns: the kept pairs (position of the frame in
            the list given, the trigger's sequence number and both times).
        period_ns: the trigger period on the autopilot's clock (NaN when unknown).
        tolerance_ns: how far from its expected time a frame's trigger may be.
        first_seq: the trigger taken as the first frame's.
    """

    clock: ClockMap | None
    reason: str
    frame_pos: tuple[int, ...]
    trigger_seq: tuple[int, ...]
    t_src_ns: tuple[int, ...]
    t_ap_ns: tuple[int, ...]
    period_ns: float
    tolerance_ns: float
    first_seq: int | None
    frames: int
    triggers: int
    duplicate_triggers: int = 0
    ambiguous: int = 0
    outliers: int = 0
    frames_without_trigger: int = 0
    frames_outside: int = 0
    triggers_without_frame: int = 0
    triggers_outside: int = 0

    @property
    def pairs_used(self) -> int:
        return len(self.frame_pos)

    @property
    def pairs_rejected(self) -> int:
        """Candidate pairs refused: ambiguous ones and the fit's outliers."""
        return self.ambiguous + self.outliers

    def summary(self) -> dict[str, object]:
        """JSON-ready counts and the clock (ms)."""
        c = self.clock
        return {
            "frames": self.frames, "triggers": self.triggers, "first_seq": self.first_seq,
            "period_ms": self.period_ns / 1e6 if math.isfinite(self.period_ns) else None,
            "tolerance_ms": self.tolerance_ns / 1e6 if math.isfinite(self.tolerance_ns) else None,
            "pairs_used": self.pairs_used, "pairs_rejected": self.pairs_rejected,
            "ambiguous": self.ambiguous, "outliers": self.outliers,
            "duplicate_triggers": self.duplicate_triggers,
            "frames_without_trigger": self.frames_without_trigger,
            "frames_outside_triggers": self.frames_outside,
            "triggers_without_frame": self.triggers_without_frame,
            "triggers_outside_video": self.triggers_outside,
            "offset_ms": c.offset_ns / 1e6 if c else None,
            "offset_sigma_ms": c.offset_sigma_ns / 1e6 if c else None,
            "drift_ppm": c.drift * 1e6 if c else None,
            "residual_rms_ms": c.residual_rms_ns / 1e6 if c else None,
            "reason": self.reason,
        }


def pair_triggers(frames_t_src_ns: Sequence[int], trigger_seq: Sequence[int],
                  trigger_t_ap_ns: Sequence[int], *, first_seq: int | None = None,
                  tolerance: float = 0.3, with_drift: bool = True, min_pairs: int = 3,
                  outlier_sigma: float = 4.0) -> TriggerPairing:
    """Pair a video's frames with the autopilot's camera triggers and fit the clock through them,
    surviving dropped frames, dropped and duplicated triggers and jitter.

    1. Triggers with a sequence number already received within :data:`DUPLICATE_TRIGGER_NS` are
       the same trigger twice: dropped (counted).
    2. The trigger period ``P`` and line ``t_ap = a + P seq`` from the sequence numbers and times
       (median step per sequence number, then a least-squares line through the triggers within
       ``P/4`` of it): a lost trigger is a gap in the sequence, not a shift. The frames' median
       spacing must be ``P`` within -20 / +25 % (one trigger per frame), else no clock.
    3. The anchor: the first frame is the exposure of trigger ``first_seq`` (default: the lowest
       sequence number received), so its expected autopilot time is ``a + P first_seq``.
    4. The frames in order, each matched to the one trigger within ``tolerance * P`` of its time
       mapped by the line fitted through the pairs so far (offset; with ``with_drift`` also the
       rate once the pairs span ten periods). A dropped frame leaves a gap in the frame times
       (they are honest) and no trigger moves.
    5. The robust fit (:meth:`ClockMap.fit`) through those pairs, then every frame matched again
       with it: no trigger within the tolerance, two triggers within it, or one trigger nearest
       to two frames leave the frame unpaired (counted); the final fit drops > ``outlier_sigma``
       pairs (counted as outliers).
    6. No clock (``reason`` says why) when fewer than ``min_pairs`` pairs remain, fewer than
       half of the frames inside the triggers' span pair, or the pairs do not lie on one clock
       line (rate beyond :data:`MAX_CLOCK_DRIFT`, or a scatter above a third of the tolerance).

    What no pairing can see: a first frame that is not ``first_seq``'s exposure (the video
    started late, or the log holds triggers of an earlier recording) shifts every pair by whole
    periods; and a container that re-times its frames at a constant rate hides dropped frames
    (every later frame is then paired one trigger early).

    Args:
        frames_t_src_ns: the frames' capture times on the source clock, strictly increasing.
        trigger_seq, trigger_t_ap_ns: the triggers' sequence numbers and autopilot times.
        first_seq: sequence number of the first frame's trigger (default: the lowest received).
        tolerance: how far from the expected time a trigger may be, as a fraction of the
            period (0 < tolerance < 0.5; default 0.3).
        with_drift: fit the rate difference as well as the offset.
        min_pairs: fewest pairs for a clock (at least 2, 3 with drift).

    Raises:
        ValueError: inputs of unequal length, frame times not strictly increasing, a tolerance
            outside (0, 0.5).
    """
    x = np.asarray(frames_t_src_ns, dtype=np.int64).reshape(-1)
    seq_in = np.asarray(trigger_seq, dtype=np.int64).reshape(-1)
    t_in = np.asarray(trigger_t_ap_ns, dtype=np.int64).reshape(-1)
    if len(seq_in) != len(t_in):
        raise ValueError("trigger sequences and times differ in length")
    if len(x) > 1 and not np.all(np.diff(x) > 0):
        raise ValueError("frame times must be strictly increasing")
    if not 0.0 < tolerance < 0.5:
        raise ValueError(f"tolerance must be within (0, 0.5) of the period, got {tolerance}")
    min_pairs = max(int(min_pairs), 3 if with_drift else 2)
    counts: dict[str, int] = {}

    def result(clock: ClockMap | None, reason: str, period: float = math.nan,
               pairs: Sequence[tuple[int, int, int, int]] = ()) -> TriggerPairing:
        cols = list(zip(*pairs)) if pairs else [(), (), (), ()]
        return TriggerPairing(clock, reason, *(tuple(int(v) for v in c) for c in cols),
                              period_ns=period, tolerance_ns=tolerance * period,
                              first_seq=first_seq, frames=len(x), triggers=len(seq_in), **counts)

    if not len(x):
        return result(None, "the video has no frames")
    if not len(seq_in):
        return result(None, "the log has no camera triggers")
    # 1. the same trigger received twice
    order = np.lexsort((t_in, seq_in))
    kept: list[int] = []
    dup = 0
    for i in order:
        j = kept[-1] if kept else None
        if j is not None and seq_in[i] == seq_in[j] and abs(int(t_in[i]) - int(t_in[j])) <= \
                DUPLICATE_TRIGGER_NS:
            dup += 1
            continue
        kept.append(int(i))
    counts["duplicate_triggers"] = dup
    seq, t = seq_in[kept], t_in[kept]
    # 2. the trigger period and line from the sequence numbers
    useq, first = np.unique(seq, return_index=True)
    ut = t[first].astype(np.float64)
    if len(useq) < 2:
        return result(None, f"only one trigger (seq {int(useq[0])}): no trigger period")
    steps = np.diff(ut) / np.diff(useq).astype(np.float64)
    period = float(np.median(steps))
    if not period > 0:
        return result(None, "the trigger times do not increase with their sequence numbers")
    s_mid = float(np.median(useq))
    a = float(np.median(ut - period * (useq - s_mid)))
    inl = np.abs(ut - (a + period * (useq - s_mid))) < 0.25 * period
    if inl.sum() >= 2:
        slope, a = np.polyfit(useq[inl] - s_mid, ut[inl], 1)
        if slope > 0:
            period = float(slope)
    tol = tolerance * period
    if len(x) > 1:
        frame_period = float(np.median(np.diff(x)))
        if not 0.8 <= frame_period / period <= 1.25:
            return result(None, f"the frames are {frame_period / 1e6:.1f} ms apart but the "
                          f"triggers {period / 1e6:.1f} ms: not one trigger per frame", period)
    # 3. the anchor
    s0 = int(useq[0]) if first_seq is None else int(first_seq)
    by_time = np.argsort(t, kind="stable")
    t_sorted = t[by_time].astype(np.float64)

    def candidates(pred: float) -> np.ndarray:
        lo = np.searchsorted(t_sorted, pred - tol, side="left")
        hi = np.searchsorted(t_sorted, pred + tol, side="right")
        return by_time[lo:hi]

    # 4. sequential matching with a running line fit (v = t_ap - t_src = c0 + b u, u = x - x0)
    x0 = float(x[0])
    c0, b = a + period * (s0 - s_mid) - x0, 0.0
    n = su = sv = suu = suv = 0.0
    src1: list[int] = []
    ap1: list[int] = []
    for xk in x:
        u = float(xk) - x0
        c = candidates(float(xk) + c0 + b * u)
        if len(c) != 1:
            continue
        y = int(t[c[0]])
        src1.append(int(xk))
        ap1.append(y)
        v = y - float(xk)
        n, su, sv, suu, suv = n + 1, su + u, sv + v, suu + u * u, suv + u * v
        den = n * suu - su * su
        if with_drift and n >= 3 and src1[-1] - src1[0] > 10 * period and den > 0:
            b = (n * suv - su * sv) / den
            c0 = (sv - b * su) / n
        else:
            b, c0 = 0.0, sv / n
    if len(src1) < min_pairs:
        return result(None, f"{len(src1)} of the {len(x)} frames have a trigger within "
                      f"{tol / 1e6:.1f} ms of their expected time (first frame = trigger seq "
                      f"{s0}, period {period / 1e6:.1f} ms); at least {min_pairs} needed", period)
    clock1, _ = ClockMap.fit_with_mask(src1, ap1, with_drift, outlier_sigma)
    # 5. every frame again with the fitted clock; one trigger per frame, one frame per trigger
    claims: dict[int, list[tuple[float, int]]] = {}
    amb_triggers: set[int] = set()
    ambiguous = without = outside = 0
    t_lo, t_hi = t_sorted[0] - tol, t_sorted[-1] + tol
    for k, xk in enumerate(x):
        pred = clock1.offset_ns + (1.0 + clock1.drift) * float(xk)
        c = candidates(pred)
        if len(c) == 0:
            if t_lo <= pred <= t_hi:
                without += 1
            else:
                outside += 1
        elif len(c) > 1:
            ambiguous += 1
            amb_triggers.update(int(j) for j in c)
        else:
            claims.setdefault(int(c[0]), []).append((abs(float(t[c[0]]) - pred), k))
    pairs: list[tuple[int, int, int, int]] = []
    for j, cl in claims.items():
        cl.sort()
        k = cl[0][1]
        pairs.append((k, int(seq[j]), int(x[k]), int(t[j])))
        if len(cl) > 1:
            ambiguous += len(cl) - 1
            amb_triggers.add(j)
    pairs.sort()
    counts.update(ambiguous=ambiguous, frames_without_trigger=without, frames_outside=outside)
    if len(pairs) < min_pairs:
        return result(None, f"{len(pairs)} frame / trigger pairs after the fit; at least "
                      f"{min_pairs} needed", period)
    clock, keep = ClockMap.fit_with_mask([p[2] for p in pairs], [p[3] for p in pairs],
                                         with_drift, outlier_sigma)
    good = [p for p, ok in zip(pairs, keep) if ok]
    counts["outliers"] = len(pairs) - len(good)
    overlap = len(x) - outside
    if len(good) < max(min_pairs, 0.5 * overlap):
        return result(None, f"only {len(good)} of the {overlap} frames within the triggers' span "
                      f"pair with a trigger within {tol / 1e6:.1f} ms of their expected time; at "
                      "least half must", period)
    if abs(clock.drift) > MAX_CLOCK_DRIFT or clock.residual_rms_ns > tol / 3:
        return result(None, f"the pairs do not lie on one clock line (rate {clock.drift * 1e6:.0f} "
                      f"ppm, scatter {clock.residual_rms_ns / 1e6:.1f} ms for a {tol / 1e6:.1f} ms "
                      "tolerance): the triggers are not these frames' exposures", period)
    paired_seq = {p[1] for p in pairs}
    paired_j = {j for j in claims}
    span_lo = clock.to_autopilot_ns(int(x[0])) - tol
    span_hi = clock.to_autopilot_ns(int(x[-1])) + tol
    t_without = t_outside = 0
    for j in range(len(seq)):
        if j in paired_j or j in amb_triggers:
            continue
        if int(seq[j]) in paired_seq:
            counts["duplicate_triggers"] += 1  # the same seq again, at another time
        elif span_lo <= float(t[j]) <= span_hi:
            t_without += 1
        else:
            t_outside += 1
    counts.update(triggers_without_frame=t_without, triggers_outside=t_outside)
    return result(clock, "", period, good)
