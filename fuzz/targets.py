"""The contract every entry point keeps on bad input, as checks shared by the fuzzers and tests.

One function per entry point takes raw bytes and either returns what was read or raises
:class:`Finding` when the contract is broken:

* a log reader (``open_log`` on an ``.mcap``, ``.tlog`` or ``.bin`` file) ends in records, or in
  a :class:`~datasets.errors.DatasetError` that names the file and carries the records read before
  the damage (``partial``); nothing else escapes, ``summary()`` never raises;
* a configuration loader ends in a value or a :class:`~datasets.errors.ConfigError` naming the
  file (and the key when one is at fault);
* ``NavigationFilter.push`` never raises, whatever the record stream, and every estimate it gives
  is finite with a symmetric, positive semi-definite covariance.

The atheris harness (``python -m fuzz``) and the property tests (``tests/robustness``) call the
same functions, so a crash found by either is the same failure. :data:`TARGETS` lists the fuzz
targets; each one's seeds are small valid inputs from :mod:`fuzz.builders`.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datasets.errors import ConfigError, DatasetError, RunwaynavError
from datasets.records import Record
from fuzz import builders

#: slowest acceptable read of a small damaged file, s (a hang or a quadratic blow-up is a finding)
MAX_SECONDS = 20.0


class Finding(AssertionError):
    """An input broke the contract; the message says which entry point and how."""


# --- log readers -------------------------------------------------------------------------------
@dataclass
class LogOutcome:
    """What reading one (possibly damaged) log gave.

    Attributes:
        records: the records read: all of them, or the error's ``partial``.
        error: the :class:`DatasetError` raised by ``open_log`` or ``read_all``, if any.
        warnings, rejected: the MAVLink reader's report (empty for MCAP).
        problem: ``summary().problem``.
    """

    records: list[Record]
    error: DatasetError | None
    warnings: list[str]
    rejected: dict[str, int]
    problem: str | None

    @property
    def clean(self) -> bool:
        """Read without an error, a reported problem or a counted rejection."""
        return self.error is None and self.problem is None and not self.rejected


def _check_error(exc: DatasetError, path: Path, where: str) -> None:
    if str(path) not in str(exc):
        raise Finding(f"{where}: DatasetError does not name the file: {exc}")
    if not exc.reason:
        raise Finding(f"{where}: DatasetError without a reason: {exc!r}")
    if exc.partial is not None and not (isinstance(exc.partial, list)
                                        and all(isinstance(r, Record) for r in exc.partial)):
        raise Finding(f"{where}: DatasetError.partial is not a list of records: "
                      f"{type(exc.partial).__name__}")


def read_log(data: bytes, suffix: str, workdir: Path | None = None) -> LogOutcome:
    """Write ``data`` to ``input<suffix>`` and read it with ``open_log``; check the contract.

    Raises:
        Finding: anything but records or a DatasetError naming the file came out, or it took
            longer than :data:`MAX_SECONDS`.
    """
    from datasets.logs import open_log

    workdir = workdir or _workdir()
    path = workdir / f"input{suffix}"
    path.write_bytes(data)
    where = f"open_log(*{suffix}, {len(data)} bytes)"
    t0 = time.perf_counter()
    try:
        reader = open_log(path)
    except DatasetError as exc:
        _check_error(exc, path, where)
        return LogOutcome([], exc, [], {}, str(exc))
    except Exception as exc:
        raise Finding(f"{where}: {type(exc).__name__} escaped open_log: {exc}") from exc
    error: DatasetError | None = None
    try:
        with reader:
            try:
                records = reader.read_all()
            except DatasetError as exc:
                _check_error(exc, path, where)
                error, records = exc, list(exc.partial or [])
            summary = reader.summary()
            report = reader.report() if hasattr(reader, "report") else None
    except Finding:
        raise
    except Exception as exc:
        raise Finding(f"{where}: {type(exc).__name__} escaped the reader: {exc}") from exc
    if not all(isinstance(r, Record) for r in records):
        raise Finding(f"{where}: the reader returned something that is not a record")
    if summary.total != len(records):
        raise Finding(f"{where}: summary counts {summary.total} records, read_all {len(records)}")
    if (error is None) != (summary.problem is None):
        raise Finding(f"{where}: read_all error {error} but summary problem {summary.problem}")
    elapsed = time.perf_counter() - t0
    if elapsed > MAX_SECONDS:
        raise Finding(f"{where}: took {elapsed:.1f} s")
    return LogOutcome(records, error, list(report.warnings) if report else [],
                      dict(report.rejected) if report else {}, summary.problem)


# --- configuration files ---------------------------------------------------------------------
def _loaders() -> dict[str, Callable[[Path], Any]]:
    from datasets.aircraft import load_aircraft
    from datasets.camera import load_camera
    from datasets.runway import load_marker, load_runway
    from datasets.scenario import load_scenario
    from faults.scenario import load_faults
    from fusion.options import load_fusion_options

    return {"camera": load_camera, "marker": load_marker, "runway": load_runway,
            "aircraft": load_aircraft, "scenario": load_scenario,
            "fusion": load_fusion_options, "faults": load_faults}


#: configuration kinds, in the order the fuzz target's first byte selects them
CONFIG_KINDS = ("camera", "marker", "runway", "aircraft", "scenario", "fusion", "faults")


def load_config(kind: str, text: bytes, workdir: Path | None = None) -> Any:
    """Write ``text`` to ``<kind>.toml`` and load it as a ``kind`` file; check the contract.

    Returns:
        the loaded value, or the :class:`ConfigError` raised.

    Raises:
        Finding: any other exception, or a ConfigError that does not name the file.
    """
    workdir = workdir or _workdir()
    path = workdir / f"{kind}.toml"
    path.write_bytes(text)
    try:
        return _loaders()[kind](path)
    except ConfigError as exc:
        if str(path) not in str(exc) and "built-in" not in str(exc):
            raise Finding(f"load {kind}: ConfigError does not name the file: {exc}") from exc
        if not isinstance(exc.key, str) or not exc.reason:
            raise Finding(f"load {kind}: ConfigError without key/reason: {exc!r}") from exc
        return exc
    except RunwaynavError as exc:
        if str(path) not in str(exc):
            raise Finding(f"load {kind}: {type(exc).__name__} does not name the file: "
                          f"{exc}") from exc
        return exc
    except Exception as exc:
        raise Finding(f"load {kind}: {type(exc).__name__} escaped: {exc}") from exc


def builtin_config_seeds() -> Iterator[tuple[str, bytes]]:
    """(kind, TOML text) of every built-in file, plus a fusion and a faults file."""
    from importlib import resources

    root = resources.files("datasets") / "builtin"
    for kind in CONFIG_KINDS:
        folder = root / kind
        if folder.is_dir():
            for f in sorted(folder.iterdir(), key=lambda p: p.name):
                if f.name.endswith(".toml"):
                    yield kind, f.read_bytes()
    yield "fusion", (b'lag_s = 3.0\nnode_spacing_s = 0.2\n[gnss]\ngate_sigma = 4.0\n'
                     b'robust = "huber"\n[imu]\ngrade = "tactical"\n')
    yield "faults", (b'[[fault]]\ntype = "gnss.step"\noffset_inN_m = [0.0, 10.0, 0.0]\n'
                     b'start_s = 5.0\n[[fault]]\ntype = "dropouts"\nsensor = "gnss"\n'
                     b'probability = 0.3\nseed = 2\n')


# --- the filter's input -------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def approach(seconds: float = 5.0):
    """(records, scenario, metadata) of the first ``seconds`` of a simulated approach
    (``septfonds-wide`` from 400 m, noise on, its fixed seed)."""
    from datasets.scenario import load_scenario
    from datasets.simulator import simulate

    sc = dataclasses.replace(load_scenario("septfonds-wide"), start_distance_m=400.0)
    res = simulate(sc)
    t0 = min(r.t_ns for r in res.records)
    records = [r for r in res.records if r.t_ns < t0 + int(seconds * 1e9)]
    return tuple(records), res.scenario, dict(res.metadata)


def new_filter():
    """A NavigationFilter for :func:`approach` with the default options."""
    from fusion.filter import NavigationFilter
    from fusion.options import FusionOptions

    _, sc, meta = approach()
    return NavigationFilter(FusionOptions(), sc.runway, meta,
                            {c.camera.name: c.camera for c in sc.cameras})


@dataclass
class FilterOutcome:
    """What pushing one record stream gave.

    Attributes:
        outputs: every output of ``push`` and ``finish``.
        estimates: the StateEstimates among them.
        counts: the filter's fused/rejected counts per sensor.
        last_push_estimate: an estimate came out after the last measurement was pushed (the
            filter still runs after the bad input).
    """

    outputs: list[Any]
    estimates: list[Any]
    counts: dict[str, dict[str, Any]]
    last_push_estimate: bool

    def fused(self, sensor: str) -> int:
        return int(self.counts.get(sensor, {}).get("fused", 0))

    def rejected(self, sensor: str) -> dict[str, int]:
        return dict(self.counts.get(sensor, {}).get("rejected", {}))


def check_estimate(est: Any, where: str) -> None:
    """A StateEstimate is finite, its attitude a unit quaternion, its covariances symmetric PSD."""
    for name in ("p_BinN_m", "v_BinN_mps", "q_BtoN_wxyz", "b_acc_mps2", "b_gyro_radps"):
        if not np.all(np.isfinite(getattr(est, name))):
            raise Finding(f"{where}: StateEstimate.{name} not finite at t={est.t_ns}")
    if abs(float(np.linalg.norm(est.q_BtoN_wxyz)) - 1.0) > 1e-6:
        raise Finding(f"{where}: StateEstimate.q_BtoN_wxyz not a unit quaternion at t={est.t_ns}")
    for name in ("cov_pose", "cov_vel"):
        P = np.asarray(getattr(est, name), float)
        if not np.all(np.isfinite(P)):
            raise Finding(f"{where}: StateEstimate.{name} not finite at t={est.t_ns}")
        scale = max(float(np.abs(P).max()), 1e-300)
        if float(np.abs(P - P.T).max()) > 1e-6 * scale:
            raise Finding(f"{where}: StateEstimate.{name} not symmetric at t={est.t_ns}")
        if float(np.linalg.eigvalsh(0.5 * (P + P.T))[0]) < -1e-9 * scale:
            raise Finding(f"{where}: StateEstimate.{name} not positive semi-definite at "
                          f"t={est.t_ns}")


def run_filter(records: Any, where: str = "NavigationFilter") -> FilterOutcome:
    """Push every item of ``records`` (records or anything else) and finish; check the contract.

    Raises:
        Finding: ``push``/``finish`` raised, or an estimate broke :func:`check_estimate`.
    """
    from fusion.outputs import StateEstimate

    f = new_filter()
    outputs: list[Any] = []
    last_measurement = -1
    try:
        for rec in records:
            out = f.push(rec)
            if not isinstance(out, list):
                raise Finding(f"{where}: push returned {type(out).__name__}, not a list")
            outputs.extend(out)
            if not type(rec).__name__ == "ImuSample":
                last_measurement = len(outputs)
        outputs.extend(f.finish())
    except Finding:
        raise
    except Exception as exc:
        raise Finding(f"{where}: {type(exc).__name__} escaped push/finish: {exc}") from exc
    estimates = [o for o in outputs if isinstance(o, StateEstimate)]
    for est in estimates:
        check_estimate(est, where)
    after = any(isinstance(o, StateEstimate) for o in outputs[max(last_measurement, 0):])
    counts = {k: {"fused": v["fused"], "rejected": dict(v["rejected"])}
              for k, v in f.counts.items()}
    return FilterOutcome(outputs, estimates, counts, after)


#: values written into a record field by the filter fuzzer
SPECIAL_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -1.0, 1e6, -1e5, 1e300, -1e300, 1e-300,
                  5e-324, 2.0**63, 1.0)
#: shifts applied to a record's times, ns
TIME_SHIFTS = (1, -1, -10**9, 10**9, -10**10, 10**13, -10**13, 2**62, -2**62, 60 * 10**9)


class _Bytes:
    """Reads small integers from fuzz bytes; 0 once they run out."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos = data, 0

    def left(self) -> bool:
        return self.pos < len(self.data)

    def take(self, n: int) -> int:
        """An integer in ``[0, n)`` from the next bytes (``n`` >= 1)."""
        width = 1 if n <= 256 else 2 if n <= 65536 else 4
        raw = self.data[self.pos:self.pos + width]
        self.pos += width
        return int.from_bytes(raw.ljust(width, b"\0"), "little") % n


def _numeric_fields(rec: Record) -> list[str]:
    return [f.name for f in dataclasses.fields(rec)  # type: ignore[arg-type]
            if f.name not in ("t_ns", "arrival_t_ns", "frame_id", "satellites")
            and isinstance(getattr(rec, f.name), (float, np.ndarray))]


def mutate_records(base: tuple[Record, ...], data: bytes, max_ops: int = 12) -> tuple[list[Any], int]:
    """Damage a record stream as the bytes say; returns (stream, records refused when built).

    Operations: a field set to a special value (NaN, Inf, 1e300, -1e5...), a field scaled by
    1e6, times shifted (backwards, far ahead, by 2**62), a record duplicated, dropped, moved
    later, a sensor silent for a span, and a non-record pushed. A change the record's own
    validation refuses is counted (it cannot reach the filter).
    """
    stream: list[Any] = list(base)
    b = _Bytes(data)
    refused = 0
    for _ in range(max_ops):
        if not b.left() or not stream:
            break
        op, i = b.take(8), b.take(len(stream))
        rec = stream[i]
        try:
            if op in (0, 1) and isinstance(rec, Record):
                names = _numeric_fields(rec)
                if not names:
                    continue
                name = names[b.take(len(names))]
                old = getattr(rec, name)
                value = SPECIAL_FLOATS[b.take(len(SPECIAL_FLOATS))] if op == 0 else None
                if isinstance(old, np.ndarray):
                    new = np.array(old, float)
                    flat = new.reshape(-1)
                    if flat.size:
                        j = b.take(flat.size)
                        flat[j] = value if op == 0 else flat[j] * 1e6
                else:
                    new = value if op == 0 else old * 1e6
                stream[i] = dataclasses.replace(rec, **{name: new})
            elif op == 2 and isinstance(rec, Record):
                dt = TIME_SHIFTS[b.take(len(TIME_SHIFTS))]
                kw = {"t_ns": rec.t_ns + dt}
                if hasattr(rec, "arrival_t_ns"):
                    kw["arrival_t_ns"] = rec.arrival_t_ns + dt
                stream[i] = dataclasses.replace(rec, **kw)
            elif op == 3:
                stream.insert(i, rec)
            elif op == 4:
                del stream[i]
            elif op == 5:
                j = min(i + 1 + b.take(200), len(stream) - 1)
                stream.insert(j, stream.pop(i))
            elif op == 6:  # one sensor silent for a span of records
                kind, span = type(rec), 1 + b.take(2000)
                stream[i:i + span] = [r for r in stream[i:i + span] if type(r) is not kind]
            else:
                stream.insert(i, (None, "text", {"t_ns": 1}, 3.5, b"\x00")[b.take(5)])
        except (ValueError, TypeError, OverflowError):
            refused += 1  # the record's own validation refused the change: a clear error
    return stream, refused


# --- fuzz targets --------------------------------------------------------------------------------
_WORKDIR: list[Path] = []


def set_workdir(path: Path) -> None:
    """Write the generated input files to ``path`` (default: a fresh temporary folder)."""
    _WORKDIR[:] = [Path(path)]


def _workdir() -> Path:
    if not _WORKDIR:
        _WORKDIR.append(Path(tempfile.mkdtemp(prefix="runwaynav-fuzz-")))
    return _WORKDIR[0]


def _seed_logs(kind: str) -> list[bytes]:
    if kind == "mcap":
        return [builders.mcap_bytes(False), builders.mcap_bytes(True)]
    if kind == "tlog":
        seeds = [builders.built_tlog()]
        real = builders.real_log(builders.FSBATT)
        if real is not None:
            seeds.append(builders.prefix_at_boundary(real, builders.tlog_boundaries(real), 8192))
        return seeds
    seeds = [builders.built_dataflash()]
    real = builders.real_log(builders.LOG80K)
    if real is not None:
        seeds.append(builders.prefix_at_boundary(real, builders.dataflash_boundaries(real),
                                                 16384))
    return seeds


@dataclass(frozen=True)
class Target:
    """A fuzz target: ``one_input(bytes)`` raises :class:`Finding` on a contract breach."""

    name: str
    description: str
    one_input: Callable[[bytes], None]
    seeds: Callable[[], list[bytes]]


def _log_target(kind: str, suffix: str) -> Target:
    def one_input(data: bytes) -> None:
        read_log(data, suffix)

    return Target(kind, f"open_log on a {suffix} file", one_input, lambda: _seed_logs(kind))


def _config_input(data: bytes) -> None:
    if not data:
        return
    load_config(CONFIG_KINDS[data[0] % len(CONFIG_KINDS)], data[1:])


def _config_seeds() -> list[bytes]:
    return [bytes([CONFIG_KINDS.index(k)]) + text for k, text in builtin_config_seeds()]


def _filter_input(data: bytes) -> None:
    stream, _ = mutate_records(approach()[0], data)
    run_filter(stream, "NavigationFilter.push")


# --- images into the detector ------------------------------------------------------------------
#: dtypes a raw fuzzed frame is read as (the second byte of an ``image`` input picks one)
IMAGE_DTYPES = ("u1", "<u2", ">u2", "<f4", ">f8", "i1", "?", "<i4", "<f2", "c8")
#: image sides a raw fuzzed frame takes (the camera's 1280 x 1024 among them)
IMAGE_SIDES = (0, 1, 15, 16, 17, 64, 480, 640, 1024, 1280)


@functools.lru_cache(maxsize=1)
def detector():
    """The detector of the image corpus: camera ``c2land``, marker ``loan09``."""
    from datasets.camera import load_camera
    from datasets.runway import load_marker
    from vision import MarkerDetector

    return MarkerDetector(load_camera("c2land"), load_marker("loan09"))


def check_image(image: Any, where: str) -> Any:
    """``vision.image.to_gray_u8`` then ``MarkerDetector.detect`` on ``image``; check the contract.

    ``to_gray_u8`` returns a C-contiguous ``(H, W)`` uint8 array or raises ``ImageError``;
    ``detect`` never raises and returns a Detection that is detected (with a finite pose and
    key features) or says why not. Returns the Detection.
    """
    from vision.detector import Detection
    from vision.image import ImageError, to_gray_u8

    try:
        gray = to_gray_u8(image)
        if not (isinstance(gray, np.ndarray) and gray.dtype == np.uint8 and gray.ndim == 2
                and gray.flags.c_contiguous):
            raise Finding(f"{where}: to_gray_u8 gave {type(gray).__name__} "
                          f"{getattr(gray, 'dtype', '')} {getattr(gray, 'shape', '')}")
    except ImageError:
        pass
    except Finding:
        raise
    except Exception as exc:
        raise Finding(f"{where}: {type(exc).__name__} escaped to_gray_u8: {exc}") from exc
    try:
        det = detector().detect(image)
    except Exception as exc:
        raise Finding(f"{where}: {type(exc).__name__} escaped detect: {exc}") from exc
    if not isinstance(det, Detection):
        raise Finding(f"{where}: detect returned {type(det).__name__}")
    if det.detected:
        for name in ("R_CtoR", "p_CinR_m", "uv_key_px", "cov_pose", "cov_key"):
            if not np.all(np.isfinite(getattr(det, name))):
                raise Finding(f"{where}: detected, but {name} is not finite")
    elif not det.reason:
        raise Finding(f"{where}: not detected and no reason given")
    return det


def _painted(b: "_Bytes") -> np.ndarray:
    """A camera-sized frame: a fuzzed background level and noise, then up to 12 filled
    quadrangles of fuzzed corners and brightness (bar-like shapes reach the later stages)."""
    import cv2

    h, w = detector().camera.intrinsics.height_px, detector().camera.intrinsics.width_px
    img = np.full((h, w), b.take(256), np.uint8)
    noise = b.take(32)
    for _ in range(1 + b.take(12)):
        if not b.left():
            break
        pts = np.array([[b.take(w + 200) - 100, b.take(h + 200) - 100] for _ in range(4)],
                       np.int32)
        cv2.fillConvexPoly(img, pts, int(b.take(256)))
    if noise:
        rng = np.random.default_rng(b.take(1 << 16))
        img = np.clip(img + rng.normal(0.0, noise, img.shape), 0, 255).astype(np.uint8)
    return img


def _raw_image(b: "_Bytes", rest: bytes) -> np.ndarray:
    """An array of fuzzed dtype, shape and channels filled (tiled) with the remaining bytes."""
    dtype = np.dtype(IMAGE_DTYPES[b.take(len(IMAGE_DTYPES))])
    ndim = (2, 3, 3, 4, 1)[b.take(5)]
    h, w = IMAGE_SIDES[b.take(len(IMAGE_SIDES))], IMAGE_SIDES[b.take(len(IMAGE_SIDES))]
    shape = {1: (h * w,), 2: (h, w), 3: (h, w, (1, 2, 3, 4, 5)[b.take(5)]), 4: (h, w, 3, 1)}[ndim]
    n = int(np.prod(shape)) * dtype.itemsize
    raw = rest[b.pos:] or b"\0"
    buf = (raw * (n // len(raw) + 1))[:n]
    img = np.frombuffer(buf, dtype=dtype).reshape(shape)
    if b.take(2):  # a strided view, as a crop of a bigger frame gives
        img = np.repeat(img, 2, axis=1)[:, ::2] if img.ndim >= 2 else img
    return img


def _image_input(data: bytes) -> None:
    if not data:
        return
    import cv2

    mode, b = data[0] % 3, _Bytes(data[1:])
    if mode == 0:  # encoded PNG/JPEG bytes, as a file or a video frame gives them
        buf = np.frombuffer(data[1:], np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
        if img is None:
            return  # cannot decode: reported as unreadable by the callers
        check_image(img, f"detect(imdecode of {buf.size} bytes)")
    elif mode == 1:
        img = _raw_image(b, data[1:])
        check_image(img, f"detect(raw {img.dtype} {img.shape})")
    else:
        check_image(_painted(b), "detect(painted frame)")


def _image_seeds() -> list[bytes]:
    import cv2

    from datasets.camera import load_camera
    from datasets.render import Renderer, RenderOptions, camera_pose_on_approach
    from datasets.runway import load_runway

    seeds = []
    cam = load_camera("c2land")
    # 150 m before the threshold on the 3 deg slope (``runwaynav render``'s default pose): the
    # marker is detected in both encodings, so the seeds reach every stage of the detector
    h_m = 450.0 * math.tan(math.radians(3.0))
    R, p = camera_pose_on_approach(150.0, h_m, 0.0, 0.0, -math.degrees(math.atan2(h_m, 300.0)))
    frame = Renderer(cam, load_runway("loan09"), RenderOptions.preset("default"), seed=1).render(R, p)
    gray = frame.image if frame.image.ndim == 2 else cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY)
    ok, enc = cv2.imencode(".jpg", gray, [cv2.IMWRITE_JPEG_QUALITY, 60])  # 57 kB (a PNG: 670)
    seeds.append(b"\x00" + enc.tobytes())
    ok, enc = cv2.imencode(".png", gray // 64 * 64, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    seeds.append(b"\x00" + enc.tobytes())
    ok, small = cv2.imencode(".png", np.zeros((20, 20, 3), np.uint8))
    seeds.append(b"\x00" + small.tobytes())
    seeds += [b"\x01" + bytes([0, 1, 8, 9, 0]) + bytes(range(256)),
              b"\x01" + bytes([2, 2, 6, 6, 3, 1]) + bytes(64),
              b"\x02" + bytes([20, 4, 3]) + bytes(range(0, 256, 7)) * 3]
    return seeds


# --- the live link's datagrams -------------------------------------------------------------------
#: signing key of the ``link`` target's signed variant
LINK_KEY = bytes(range(32))


def split_datagrams(data: bytes) -> list[bytes]:
    """Datagrams of a ``link`` input: each is a length byte (0-255) and that many bytes."""
    out, pos = [], 0
    while pos < len(data):
        n = data[pos]
        out.append(data[pos + 1:pos + 1 + n])
        pos += 1 + n
    return out


def feed_link(data: bytes, where: str = "MavlinkLink.receive_datagram") -> Any:
    """Feed a ``link`` input to an offline :class:`~datasets.mavlink_link.MavlinkLink`: the first
    byte picks the options (bit 0 signing with :data:`LINK_KEY`, bit 1 ``accept_system=1``,
    bit 2 a queue of 8, bit 3 ignore ``(1, 2)``), the rest is datagrams
    (:func:`split_datagrams`). Checks that nothing escapes, every queued item is a record or a
    LinkEvent, the queue stays bounded and the counters add up. Returns the link's stats."""
    from datasets.mavlink_link import LinkEvent, LinkOptions, MavlinkLink

    flags = data[0] if data else 0
    options = LinkOptions("offline", signing_key=LINK_KEY if flags & 1 else None,
                          accept_system=1 if flags & 2 else None,
                          queue_size=8 if flags & 4 else 10_000,
                          ignore_ids=((1, 2),) if flags & 8 else ())
    link = MavlinkLink.offline(options)
    parsed = 0
    try:
        for k, dgram in enumerate(split_datagrams(data[1:])):
            parsed += link.receive_datagram(dgram, now=(k + 1) * 1_000_000)
            if k % 16 == 15:
                link.get_items()
        items = link.get_items()
        stats = link.stats()
    except Exception as exc:
        raise Finding(f"{where}: {type(exc).__name__} escaped: {exc}") from exc
    if len(items) > options.queue_size:
        raise Finding(f"{where}: {len(items)} items queued, the bound is {options.queue_size}")
    for _, item in items:
        if not isinstance(item, (Record, LinkEvent)):
            raise Finding(f"{where}: queued a {type(item).__name__}")
    if not (stats.accepted <= stats.packets == parsed):
        raise Finding(f"{where}: {stats.packets} packets counted, {parsed} parsed, "
                      f"{stats.accepted} accepted")
    return stats


def _link_seeds() -> list[bytes]:
    def framed(flags: int, packets: list[bytes], join: int = 1) -> bytes:
        dgrams = [b"".join(packets[i:i + join]) for i in range(0, len(packets), join)]
        return bytes([flags]) + b"".join(bytes([len(d)]) + d for d in dgrams if len(d) < 256)

    v1, v2 = builders.mavlink(1), builders.mavlink(2)
    signed = builders.mavlink(2, key=LINK_KEY)
    return [framed(0, builders.telemetry_packets(v2, 12)),
            framed(2, builders.telemetry_packets(v1, 12), join=3),
            framed(1 | 2, builders.telemetry_packets(signed, 12)),
            framed(4, [bytes(range(200))] + builders.telemetry_packets(v2, 12)),
            framed(8, builders.telemetry_packets(builders.mavlink(2, system=7), 6))]


TARGETS: dict[str, Target] = {t.name: t for t in (
    _log_target("mcap", ".mcap"),
    _log_target("tlog", ".tlog"),
    _log_target("dataflash", ".bin"),
    Target("config", "TOML loaders (first byte picks camera/marker/runway/aircraft/scenario/"
                     "fusion/faults)", _config_input, _config_seeds),
    Target("filter", "NavigationFilter.push on a damaged simulated approach", _filter_input,
           lambda: [b"", bytes(range(24)), b"\x00\x05\x02\x11" * 4]),
    Target("image", "vision.image checks + MarkerDetector.detect (first byte: 0 PNG/JPEG bytes "
                    "through cv2.imdecode, 1 a raw array of fuzzed dtype/shape, 2 a painted "
                    "camera frame)", _image_input, _image_seeds),
    Target("link", "live link datagrams into MavlinkLink.receive_datagram, no socket (first "
                   "byte: signing/system/queue/ignore options, then length-prefixed "
                   "datagrams)", lambda data: feed_link(data), _link_seeds),
)}
