"""The generated bad-input corpus: every case of every input class, and the reliability table.

Each input class is a generator of :class:`Case` objects; running a case gives an
:class:`Outcome` with the four columns of the table in ``docs/reliability.md``:

* ``handled``: a clear error naming the input (``DatasetError``/``ConfigError``, a not-detected
  image with a reason) or a counted rejection, with no other exception escaping;
* ``estimate``: (filter cases) an estimate still comes out at the end of the run and is within
  :data:`MAX_END_ERROR_M` of the truth, so the bad input neither stopped nor silently bent it;
* ``kept``: the valid data survived: a damaged log still gives every record of its undamaged
  prefix; a filter still fuses the sensors the damage did not touch.

``tests/robustness`` runs the same generators (so the table and the tests cannot drift apart);
``python -m fuzz table`` prints the table.
"""
from __future__ import annotations

import dataclasses
import math
import random
import sys
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from datasets.records import (BaroSample, CameraExposure, GnssFix, IlsDeviation, ImuSample,
                              VisionFix)
from fuzz import builders
from fuzz.targets import (Finding, approach, builtin_config_seeds, load_config, read_log,
                          run_filter)

#: largest end-of-run position error of the 400 m approach for "estimate still produced", m
MAX_END_ERROR_M = 10.0
#: a sensor untouched by a case still fuses at least this fraction of its nominal count
KEPT_FRACTION = 0.9
SUFFIX = {"mcap": ".mcap", "tlog": ".tlog", "dataflash": ".bin"}


@dataclass
class Case:
    """One bad input: ``run()`` returns its :class:`Outcome` (or raises :class:`Finding`)."""

    input_class: str
    name: str
    run: Callable[[], "Outcome"]


@dataclass
class Outcome:
    """Result of one case; ``None`` in a column means "does not apply"."""

    handled: bool
    estimate: bool | None = None
    kept: bool | None = None
    detail: str = ""


# --- logs --------------------------------------------------------------------------------------
def _boundaries(fmt: str, data: bytes) -> list[int]:
    return {"mcap": builders.mcap_boundaries, "tlog": builders.tlog_boundaries,
            "dataflash": builders.dataflash_boundaries}[fmt](data)


def log_seeds(fmt: str, real: bool = True) -> list[tuple[str, bytes]]:
    """(label, bytes) of the valid files damaged for format ``fmt``: a built one and, when the
    shared logs are present, a slice of a real one (whole record boundaries)."""
    if fmt == "mcap":
        return [("built", builders.mcap_bytes(False)), ("built-zstd", builders.mcap_bytes(True))]
    if fmt == "tlog":
        out = [("built", builders.built_tlog())]
        name, limit = builders.FSBATT, 6_000
    else:
        out = [("built", builders.built_dataflash())]
        name, limit = builders.LOG80K, 10_000
    data = builders.real_log(name) if real else None
    if data is not None:
        out.append((f"{name}[:{limit}]",
                    builders.prefix_at_boundary(data, _boundaries(fmt, data), limit)))
    return out


class _Prefix:
    """Records read from the prefixes of one file, cached: what damage at an offset must keep."""

    def __init__(self, fmt: str, data: bytes) -> None:
        self.fmt, self.data = fmt, data
        self.bounds = _boundaries(fmt, data)
        self._n: dict[int, int] = {}

    def count(self, end: int) -> int:
        """Records of the longest whole-record prefix ending at or before ``end``."""
        cut = max((b for b in self.bounds if b <= end), default=0)
        if cut not in self._n:
            out = read_log(self.data[:cut], SUFFIX[self.fmt]) if cut else None
            self._n[cut] = len(out.records) if out else 0
        return self._n[cut]


def _log_case(cls: str, name: str, fmt: str, data: bytes, prefix: _Prefix | None,
              damage_at: int | None, suffix: str | None = None) -> Case:
    def run() -> Outcome:
        out = read_log(data, suffix or SUFFIX[fmt])
        kept = None
        if prefix is not None and damage_at is not None:
            want = prefix.count(damage_at)
            kept = len(out.records) >= want
            detail = f"{len(out.records)} records (prefix before the damage: {want})"
        else:
            detail = f"{len(out.records)} records"
        why = out.error.reason if out.error else (out.problem or "")
        return Outcome(True, None, kept, f"{detail}; {why}"[:200])
    return Case(cls, name, run)


def log_cases(fmt: str, real: bool = True, random_cuts: int = 25, flips: int = 25,
              seed: int = 1) -> Iterator[Case]:
    """Damaged files of one format: every record boundary cut, random cuts, bit flips, wrong
    magic, zero length, huge declared lengths, and the wrong file type for the extension."""
    rng = random.Random(seed)
    for label, data in log_seeds(fmt, real):
        pre = _Prefix(fmt, data)
        for b in pre.bounds[:-1]:  # the last boundary is the whole file
            yield _log_case(f"{fmt}: truncated at a record boundary", f"{label} cut {b}", fmt,
                            data[:b], pre, b)
        for _ in range(random_cuts):
            c = rng.randrange(1, len(data))
            yield _log_case(f"{fmt}: truncated at a random offset", f"{label} cut {c}", fmt,
                            data[:c], pre, c)
        for k in range(flips):
            d = bytearray(data)
            where = sorted(rng.randrange(len(d)) for _ in range(rng.choice((1, 2, 8, 32))))
            for j in where:
                d[j] ^= 1 << rng.randrange(8)
            yield _log_case(f"{fmt}: bit flips", f"{label} flips {k} at {where[:3]}", fmt,
                            bytes(d), pre, where[0])
        for k, magic in enumerate((b"\x00" * 8, b"\xff" * 8, b"MCAP0\r\n\x89", b"\xa3\x95",
                                   b"\xfd\xfe", b"PK\x03\x04")):
            yield _log_case(f"{fmt}: wrong magic", f"{label} magic {k}", fmt,
                            magic + data[len(magic):], pre, 0)
        yield from _huge_lengths(fmt, label, data, pre, rng)
    yield _log_case(f"{fmt}: zero length", "empty", fmt, b"", None, None)
    others = [d for f in SUFFIX if f != fmt for _, d in log_seeds(f, False)[:1]]
    foreign = others + [b"hello, this is not a log\n", b"[camera]\nwidth_px = 640\n",
                        b"\x89PNG\r\n\x1a\n" + bytes(200), bytes(range(256)) * 8]
    for k, d in enumerate(foreign):
        yield _log_case(f"{fmt}: wrong file type for the extension", f"foreign {k}", fmt, d,
                        None, None)


def _huge_lengths(fmt: str, label: str, data: bytes, pre: _Prefix,
                  rng: random.Random) -> Iterator[Case]:
    cls = f"{fmt}: huge or wrong declared lengths"
    if fmt == "mcap":
        fields = builders.mcap_length_fields(data)
        for off in rng.sample(fields, min(12, len(fields))):
            for value in (2**63 - 1, 2**40, len(data)):
                d = bytearray(data)
                d[off:off + 8] = value.to_bytes(8, "little")
                yield _log_case(cls, f"{label} length@{off}={value}", fmt, bytes(d), pre, off - 1)
    elif fmt == "dataflash":
        fmts = builders.dataflash_fmt_offsets(data)
        for off in rng.sample(fmts, min(8, len(fmts))):
            for value in (0, 1, 3, 255):
                d = bytearray(data)
                d[off + 4] = value  # the declared length of the described message
                yield _log_case(cls, f"{label} FMT@{off} length={value}", fmt, bytes(d), pre, off)
    else:
        starts = pre.bounds[:-1]
        for off in rng.sample(starts, min(16, len(starts))):
            d = bytearray(data)
            d[off + 9] = 255  # payload length byte of the MAVLink packet
            yield _log_case(cls, f"{label} packet@{off} length=255", fmt, bytes(d), pre, off)


def big_log_cases(cuts: int = 3, seed: int = 2) -> Iterator[Case]:
    """Random cuts and flips of the whole real logs (sampled: they are big)."""
    rng = random.Random(seed)
    for name, fmt in ((builders.LOG80K, "dataflash"), (builders.FSBATT, "tlog"),
                      (builders.PLANE, "dataflash")):
        data = builders.real_log(name)
        if data is None:
            continue
        pre = _Prefix(fmt, data)
        for _ in range(cuts):
            c = rng.randrange(1, len(data))
            yield _log_case(f"{fmt}: truncated at a random offset", f"{name} cut {c}", fmt,
                            data[:c], pre, c)
        d = bytearray(data)
        where = sorted(rng.randrange(len(d)) for _ in range(64))
        for j in where:
            d[j] ^= 0xFF
        yield _log_case(f"{fmt}: bit flips", f"{name} 64 flipped bytes", fmt, bytes(d), pre,
                        where[0])


# --- configuration files -------------------------------------------------------------------------
_WRONG = {"string": "x", "bool": True, "array": [1, "a"], "table": {"a": 1}}
_OUT_OF_RANGE = {"negative": -1, "zero": 0, "huge": 1e308, "inf": math.inf, "nan": math.nan,
                 "big int": 2**63 - 1}


def _leaves(t: Any, path: tuple = ()) -> Iterator[tuple]:
    if isinstance(t, dict):
        for k, v in t.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(t, list) and t and all(isinstance(x, dict) for x in t):
        for i, v in enumerate(t):
            yield from _leaves(v, path + (i,))
    elif path:
        yield path


def _tables(t: Any, path: tuple = ()) -> Iterator[tuple]:
    if isinstance(t, dict):
        yield path
        for k, v in t.items():
            yield from _tables(v, path + (k,))
    elif isinstance(t, list):
        for i, v in enumerate(t):
            if isinstance(v, dict):
                yield from _tables(v, path + (i,))


def _edit(table: Any, path: tuple, value: Any = None, delete: bool = False) -> dict:
    import copy

    out = copy.deepcopy(table)
    cur = out
    for p in path[:-1]:
        cur = cur[p]
    if delete:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    return out


def _toml(table: dict) -> bytes:
    import tomli_w

    return tomli_w.dumps(table).encode()


def _dotted(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _config_case(cls: str, name: str, kind: str, text: bytes,
                 must_name: str | None = None) -> Case:
    from datasets.errors import ConfigError

    def run() -> Outcome:
        res = load_config(kind, text)
        if must_name is not None:  # an unknown key: the error must say which
            named = isinstance(res, ConfigError) and res.key.split(".")[-1] == must_name
            return Outcome(named, None, None, str(res)[:200])
        return Outcome(True, None, None, str(res)[:200] if isinstance(res, Exception) else "loaded")
    return Case(cls, name, run)


def config_cases(per_file: int | None = None, seed: int = 3) -> Iterator[Case]:
    """Every built-in file (plus a fusion and a faults file) with a key missing, a wrong type,
    an out-of-range value or an unknown key; and files that are not TOML at all."""
    rng = random.Random(seed)
    for n, (kind, text) in enumerate(builtin_config_seeds()):
        table = tomllib.loads(text.decode())
        leaves = list(_leaves(table))
        if per_file is not None:
            leaves = rng.sample(leaves, min(per_file, len(leaves)))
        tag = f"{kind}#{n}"
        for p in leaves:
            yield _config_case("config: missing key", f"{tag} -{_dotted(p)}", kind,
                               _toml(_edit(table, p, delete=True)))
            for what, v in _WRONG.items():
                yield _config_case("config: wrong type", f"{tag} {_dotted(p)}={what}", kind,
                                   _toml(_edit(table, p, v)))
            for what, v in _OUT_OF_RANGE.items():
                yield _config_case("config: out-of-range value", f"{tag} {_dotted(p)}={what}",
                                   kind, _toml(_edit(table, p, v)))
        for p in _tables(table):
            yield _config_case("config: unknown key", f"{tag} {_dotted(p) or '<top>'}.zz_unknown",
                               kind, _toml(_edit(table, p + ("zz_unknown",), 1)),
                               must_name="zz_unknown")
    deep = b"a = " + b"[" * 5000 + b"]" * 5000
    for k, text in enumerate((b"", b"\xff\xfe\x00", b"[camera\n", deep, b"x = 1\nx = 2\n",
                              b"\x89PNG\r\n\x1a\n" + bytes(64))):
        for kind in ("camera", "scenario", "fusion", "faults"):
            yield _config_case("config: not TOML / empty / nested too deep",
                               f"{kind} junk {k}", kind, text)


# --- images --------------------------------------------------------------------------------------
def _detector():
    from datasets.camera import load_camera
    from datasets.runway import load_marker
    from vision import MarkerDetector

    cam = load_camera("c2land")
    return MarkerDetector(cam, load_marker("loan09")), cam


def _image_case(cls: str, name: str, make: Callable[[], Any], encoded: bool = False) -> Case:
    def run() -> Outcome:
        import cv2

        det, _ = _detector()
        img = make()
        if encoded:
            buf = np.frombuffer(img, np.uint8)
            img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
            if img is None:
                return Outcome(True, None, None, "cannot decode: reported unreadable")
        try:
            d = det.detect(img)
        except Exception as exc:
            raise Finding(f"detect({name}): {type(exc).__name__} escaped: {exc}") from exc
        return Outcome(bool(d.detected or d.reason), None, None, d.reason or "detected")
    return Case(cls, name, run)


def image_cases(encoded_variants: int = 12, seed: int = 4) -> Iterator[Case]:
    """Arrays the detector must refuse or handle, and damaged PNG/JPEG files."""
    import cv2

    rng = np.random.default_rng(seed)
    prng = random.Random(seed)
    W, H = 1280, 1024
    arrays: dict[str, Callable[[], Any]] = {
        "empty": lambda: np.zeros((0, 0), np.uint8),
        "1 x 1": lambda: np.zeros((1, 1), np.uint8),
        "2 channels": lambda: np.zeros((H, W, 2), np.uint8),
        "5 channels": lambda: np.zeros((H, W, 5), np.uint8),
        "4-D": lambda: np.zeros((H, W, 3, 1), np.uint8),
        "16-bit": lambda: rng.integers(0, 65536, (H, W), dtype=np.uint16),
        "16-bit big-endian": lambda: rng.integers(0, 65536, (H, W)).astype(">u2"),
        "colour BGR": lambda: rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        "colour BGRA": lambda: rng.integers(0, 256, (H, W, 4), dtype=np.uint8),
        "float NaN": lambda: np.full((H, W), np.nan, np.float32),
        "float > 1": lambda: np.full((H, W), 2.0),
        "int8": lambda: np.zeros((H, W), np.int8),
        "bool": lambda: np.zeros((H, W), bool),
        "complex": lambda: np.zeros((H, W), complex),
        "object": lambda: np.zeros((4, 4), object),
        "wrong size": lambda: np.zeros((480, 640), np.uint8),
        "not an array": lambda: [[0, 1], [2, 3]],
        "None": lambda: None,
        "non-contiguous": lambda: np.zeros((H, 2 * W), np.uint8)[:, ::2],
    }
    for name, make in arrays.items():
        yield _image_case("image: empty / 1x1 / wrong depth / 16-bit / colour / dtype", name, make)
    base = np.zeros((H, W, 3), np.uint8)
    cv2.rectangle(base, (500, 400), (780, 620), (255, 255, 255), -1)
    for ext in (".png", ".jpg"):
        ok, enc = cv2.imencode(ext, base)
        data = enc.tobytes()
        yield _image_case("image: corrupt PNG/JPEG", f"{ext} zero length", lambda: b"", True)
        yield _image_case("image: corrupt PNG/JPEG", f"{ext} header only",
                          lambda d=data: d[:16], True)
        for _ in range(encoded_variants):
            c = prng.randrange(1, len(data))
            yield _image_case("image: corrupt PNG/JPEG", f"{ext} cut {c}",
                              lambda d=data, c=c: d[:c], True)
            flip = bytearray(data)
            for _ in range(prng.choice((1, 4, 32))):
                flip[prng.randrange(len(flip))] ^= 0xFF
            yield _image_case("image: corrupt PNG/JPEG", f"{ext} flipped",
                              lambda f=bytes(flip): f, True)


# --- the filter's input ----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class _Nominal:
    records: tuple
    truth: dict
    fused: dict[str, int]
    result: Any  # the SimulationResult (fault contexts need its trajectory)


_NOMINAL: list[_Nominal] = []

_SENSORS_OF = {ImuSample: ("imu",), GnssFix: ("gnss", "gnss_velocity"), BaroSample: ("baro",),
               IlsDeviation: ("ils_localizer", "ils_glideslope"), VisionFix: ("vision",),
               CameraExposure: ("camera_exposure",)}


def nominal() -> _Nominal:
    """The whole 400 m simulated approach (about 15 s) and its nominal fused counts."""
    if not _NOMINAL:
        from datasets.scenario import load_scenario
        from datasets.simulator import simulate

        sc = dataclasses.replace(load_scenario("septfonds-wide"), start_distance_m=400.0)
        res = simulate(sc)
        approach()  # the same scenario: warm the shared filter factory
        out = run_filter(res.records, "nominal")
        fused = {k: v["fused"] for k, v in out.counts.items()}
        _NOMINAL.append(_Nominal(tuple(res.records), {t.t_ns: t for t in res.truth}, fused, res))
    return _NOMINAL[0]


def _filter_case(cls: str, name: str, edit: Callable[[list], list],
                 touched: tuple[type, ...], lost_s: float = 0.0, shift_ns: int = 0) -> Case:
    """``lost_s``: seconds of every sensor the case makes unusable (an IMU gap, the time to
    re-initialise); ``shift_ns``: added to the last estimate's time to find its truth."""
    def run() -> Outcome:
        nom = nominal()
        try:
            stream = edit(list(nom.records))
        except (ValueError, TypeError) as exc:  # the record's own validation refused it
            return Outcome(True, None, None, f"refused when built: {exc}"[:200])
        out = run_filter(stream, f"NavigationFilter ({name})")
        imu_t = [r.t_ns for r in nom.records if isinstance(r, ImuSample)]
        last = out.estimates[-1] if out.estimates else None
        tr = nom.truth.get(last.t_ns + shift_ns) if last is not None else None
        err = math.inf if tr is None else float(np.linalg.norm(last.p_BinN_m - tr.p_BinN_m))
        estimate = (tr is not None and last.t_ns + shift_ns > imu_t[-1] - 500_000_000
                    and err < MAX_END_ERROR_M)
        skip = {s for cls_ in touched for s in _SENSORS_OF.get(cls_, ())}
        keep = KEPT_FRACTION * (1.0 - lost_s / ((imu_t[-1] - imu_t[0]) / 1e9))
        short = {s: (out.fused(s), n) for s, n in nom.fused.items()
                 if s not in skip and out.fused(s) < keep * n}
        rej = {s: out.rejected(s) for s in skip if out.rejected(s)}
        detail = f"end error {err:.2g} m; rejected {rej}" + (f"; lost {short}" if short else "")
        return Outcome(True, estimate, not short, detail[:300])
    return Case(cls, name, run)


def _every(kind: type, fn: Callable[[Any], Any], frac: float = 0.3,
           after_s: float = 4.0) -> Callable[[list], list]:
    """Apply ``fn`` to a fraction of the records of ``kind`` after ``after_s`` seconds."""
    def edit(recs: list) -> list:
        t0 = recs[0].t_ns
        out = []
        for k, r in enumerate(recs):
            if isinstance(r, kind) and r.t_ns > t0 + after_s * 1e9 and (k * 7919) % 100 < frac * 100:
                new = fn(r)
                out.extend(new if isinstance(new, list) else [new])
            else:
                out.append(r)
        return out
    return edit


def _shift(dt: int) -> Callable[[Any], Any]:
    def fn(r):
        kw = {"t_ns": r.t_ns + dt}
        if hasattr(r, "arrival_t_ns"):
            kw["arrival_t_ns"] = r.arrival_t_ns + dt
        return dataclasses.replace(r, **kw)
    return fn


def _set(name: str, value: Any) -> Callable[[Any], Any]:
    def fn(r):
        old = getattr(r, name)
        if isinstance(old, np.ndarray):
            new = np.array(old, float)
            new.reshape(-1)[0] = value
            return dataclasses.replace(r, **{name: new})
        return dataclasses.replace(r, **{name: value})
    return fn


def _span(kind: type | None, start_s: float, length_s: float, fn: Callable[[Any], Any] | None = None):
    """Drop (or change with ``fn``) the records of ``kind`` (None: all) in a time span."""
    def edit(recs: list) -> list:
        t0 = recs[0].t_ns
        a, b = t0 + int(start_s * 1e9), t0 + int((start_s + length_s) * 1e9)
        out = []
        for r in recs:
            inside = a <= r.t_ns < b and (kind is None or isinstance(r, kind))
            if not inside:
                out.append(r)
            elif fn is not None:
                out.append(fn(r))
        return out
    return edit


_MEASUREMENT_FIELDS = {
    GnssFix: ("lat_deg", "lon_deg", "height_m", "v_inN_mps", "h_acc_m", "v_acc_m", "vel_acc_mps"),
    BaroSample: ("pressure_pa", "temperature_k"),
    IlsDeviation: ("loc_ddm", "gs_ddm"),
    VisionFix: ("p_CinR_m", "q_CtoR_wxyz", "cov_pose", "uv_key_px", "cov_key", "match_cost"),
    CameraExposure: ("exposure_s",),
    ImuSample: ("f_BinB_mps2", "omega_BinB_radps"),
}
_ABSURD = [
    (ImuSample, "f_BinB_mps2", 1e6, "acceleration 1e6 m/s^2"),
    (ImuSample, "omega_BinB_radps", 1e3, "rotation rate 1e3 rad/s"),
    (GnssFix, "height_m", -1e5, "altitude -1e5 m"),
    (GnssFix, "height_m", 1e7, "altitude 1e7 m"),
    (GnssFix, "lat_deg", 1e3, "latitude 1e3 deg"),
    (GnssFix, "v_inN_mps", 1e300, "velocity 1e300 m/s"),
    (GnssFix, "h_acc_m", 1e-300, "accuracy 1e-300 m"),
    (GnssFix, "h_acc_m", 1e300, "accuracy 1e300 m"),
    (BaroSample, "pressure_pa", 1e-3, "pressure 1e-3 Pa"),
    (BaroSample, "pressure_pa", 1e9, "pressure 1e9 Pa"),
    (IlsDeviation, "loc_ddm", 1e3, "DDM 1e3"),
    (VisionFix, "p_CinR_m", 1e9, "camera 1e9 m away"),
    (VisionFix, "cov_pose", 1e-300, "covariance 1e-300"),
    (VisionFix, "cov_pose", 1e300, "covariance 1e300"),
    (VisionFix, "cov_pose", -1.0, "covariance negative"),
    (VisionFix, "uv_key_px", 1e12, "key feature 1e12 px"),
    (CameraExposure, "exposure_s", -1e6, "exposure -1e6 s"),
]


def _scaled_cov(value: float):
    def fn(r):
        return dataclasses.replace(r, cov_pose=np.eye(6) * value)
    return fn


def filter_cases(quick: bool = False) -> Iterator[Case]:
    """Measurement streams with NaN/Inf, absurd magnitudes and broken times."""
    kinds = list(_MEASUREMENT_FIELDS)
    for kind, names in _MEASUREMENT_FIELDS.items():
        for name in names:
            for value in ((math.nan, math.inf) if not quick else (math.nan,)):
                yield _filter_case("filter: NaN / Inf in a measurement",
                                   f"{kind.__name__}.{name}={value}",
                                   _every(kind, _set(name, value)), (kind,))
    for kind, name, value, what in _ABSURD:
        fn = _scaled_cov(value) if name == "cov_pose" else _set(name, value)
        yield _filter_case("filter: absurd magnitudes", what, _every(kind, fn), (kind,))
    cls = "filter: time backwards / duplicated / old / future / wraps / jumps"
    for kind in kinds:
        n = kind.__name__
        yield _filter_case(cls, f"{n} 0.5 s backwards", _every(kind, lambda r: [r, _shift(-500_000_000)(r)]), (kind,))
        yield _filter_case(cls, f"{n} duplicated", _every(kind, lambda r: [r, r]), (kind,))
        if kind is not ImuSample:
            yield _filter_case(cls, f"{n} older than the window (-10 s)", _every(kind, _shift(-10 * 10**9)), (kind,))
            yield _filter_case(cls, f"{n} far in the future (+1e6 s)", _every(kind, _shift(10**15)), (kind,))
    yield _filter_case(cls, "GnssFix clock jump +1000 s after 6 s", _span(GnssFix, 6.0, 100.0, _shift(10**12)), (GnssFix,))
    yield _filter_case(cls, "GnssFix clock wrap to 0 after 6 s",
                       _span(GnssFix, 6.0, 100.0, lambda r: dataclasses.replace(r, t_ns=r.t_ns - r.t_ns // 2, arrival_t_ns=r.arrival_t_ns - r.t_ns // 2)), (GnssFix,))
    cls = "filter: sensor starts mid-approach / stops"
    for kind in (GnssFix, BaroSample, IlsDeviation, VisionFix):
        yield _filter_case(cls, f"{kind.__name__} starts after 6 s", _span(kind, 0.0, 6.0), (kind,))
        yield _filter_case(cls, f"{kind.__name__} stops after 5 s", _span(kind, 5.0, 100.0), (kind,))


def clock_cases() -> Iterator[Case]:
    """Failures of the whole clock (all sensors): the filter must carry on or say why not."""
    cls = "filter: whole clock wraps / jumps, IMU stops"
    nom = nominal()
    t_mid = nom.records[len(nom.records) // 2].t_ns

    def wrap(recs):
        out = []
        for r in recs:
            if r.t_ns > t_mid:
                r = _shift(-t_mid)(r)
            out.append(r)
        return out
    yield _filter_case(cls, "every clock wraps back to 0 mid-approach", wrap, (), lost_s=1.5,
                       shift_ns=t_mid)
    yield _filter_case(cls, "IMU stops for 2 s", _span(ImuSample, 6.0, 2.0), (), lost_s=3.0)
    yield _filter_case(cls, "IMU stops for 5 s", _span(ImuSample, 6.0, 5.0), (), lost_s=6.0)


def imu_fault_cases() -> Iterator[Case]:
    """An IMU giving plausible garbage (inside the absurd-value bounds) from 6 s on: input
    validation cannot catch it; the IMU monitor (``fusion.imu_monitor``) does: stuck, bridged,
    re-initialised from the aids."""
    yield _filter_case("filter: IMU stuck at a plausible wrong rate", "gyro stuck at 30 rad/s",
                       _span(ImuSample, 6.0, 100.0, _set_all("omega_BinB_radps", 30.0)),
                       (ImuSample,))


def _set_all(name: str, value: float) -> Callable[[Any], Any]:
    def fn(r):
        return dataclasses.replace(r, **{name: np.full(np.shape(getattr(r, name)), value)})
    return fn


def push_garbage_cases() -> Iterator[Case]:
    """Objects that are not records pushed between valid ones."""
    for name, obj in (("None", None), ("str", "imu"), ("dict", {"t_ns": 1}), ("bytes", b"\0"),
                      ("float", 1.5)):
        yield _filter_case("filter: not a record pushed", name,
                           _every(ImuSample, lambda r, o=obj: [o, r], frac=0.05), ())


# --- fault models ------------------------------------------------------------------------------
#: onset of every fault in :func:`fault_runs`, s after the start of the 400 m approach
FAULT_ONSET_S = 4.0


def fault_scenarios() -> list[tuple[str, list]]:
    """(name, faults) of every built-in fault scenario, each fault starting at
    :data:`FAULT_ONSET_S` (the files' distance windows start before the 400 m approach)."""
    from importlib import resources

    from faults.scenario import faults_from_tables

    folder = resources.files("faults") / "builtin" / "scenario"
    out = []
    for f in sorted(folder.iterdir(), key=lambda p: p.name):
        if not f.name.endswith(".toml"):
            continue
        tables = tomllib.loads(f.read_text()).get("fault", [])
        for t in tables:
            for key in ("start_s", "end_s", "from_distance_m", "to_distance_m"):
                t.pop(key, None)
            t["start_s"] = FAULT_ONSET_S
        out.append((f.name[:-5], faults_from_tables(f.name, tables)))
    return out


@dataclass
class FaultRun:
    """The filter under one fault model: errors of the current estimate after the onset,
    ``nees`` of the smoothed poses (6 dof) over the whole run."""

    name: str
    to_the_end: bool
    end_error_m: float
    max_error_m: float
    nees_mean: float | None
    nees_inside_95: float | None
    samples: int


def fault_stream(name: str | None, drop: tuple[type, ...] = ()) -> tuple[list, int]:
    """(the records of :func:`nominal` under the built-in fault scenario ``name`` of
    :func:`fault_scenarios`, None: no fault, without the record types ``drop``; the fault's
    onset, ns: :data:`FAULT_ONSET_S` after the first IMU sample)."""
    return _faulted(dict(fault_scenarios())[name] if name is not None else [], drop)


def _faulted(faults: list, drop: tuple[type, ...] = ()) -> tuple[list, int]:
    """:func:`fault_stream` of the faults themselves."""
    from faults import apply_faults, context_for_simulation

    nom = nominal()
    stream = list(nom.records)
    if faults:
        stream = apply_faults(stream, faults, context_for_simulation(nom.result))
    if drop:
        stream = [r for r in stream if not isinstance(r, drop)]
    t0 = min(r.t_ns for r in nom.records if isinstance(r, ImuSample))
    return stream, t0 + int(FAULT_ONSET_S * 1e9)


def fault_runs(names: list[str] | None = None) -> Iterator[FaultRun]:
    """Run the filter under each fault model (and the nominal run); raise Finding on NaN or a
    crash (:func:`fuzz.targets.run_filter`)."""
    from fusion import evaluation
    from fusion.outputs import SmoothedState

    nom = nominal()
    imu_t = [r.t_ns for r in nom.records if isinstance(r, ImuSample)]
    for name, faults in [("(no fault)", [])] + fault_scenarios():
        if names is not None and name not in names:
            continue
        stream, onset = _faulted(faults)
        out = run_filter(stream, f"NavigationFilter under {name}")
        errs = [float(np.linalg.norm(e.p_BinN_m - nom.truth[e.t_ns].p_BinN_m))
                for e in out.estimates if e.t_ns in nom.truth and e.t_ns >= onset]
        smoothed = [o for o in out.outputs if isinstance(o, SmoothedState)]
        summ = evaluation.nees_summary(evaluation.pose_nees(smoothed, nom.truth))
        end = bool(out.estimates) and out.estimates[-1].t_ns > imu_t[-1] - 500_000_000
        yield FaultRun(name, end, errs[-1] if errs else math.inf, max(errs, default=math.inf),
                       summ["mean"], summ["inside_95_fraction"], summ["samples"])


def fault_table(names: list[str] | None = None) -> list[str]:
    rows = ["| fault model (onset 4 s) | estimate to the end | end error (m) | max error after "
            "onset (m) | "
            "NEES mean (6 dof) | NEES inside 95 % | samples |",
            "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in fault_runs(names):
        nees = "n/a" if r.nees_mean is None else f"{r.nees_mean:.1f}"
        inside = "n/a" if r.nees_inside_95 is None else f"{r.nees_inside_95:.2f}"
        rows.append(f"| {r.name} | {'yes' if r.to_the_end else 'NO'} | {r.end_error_m:.2f} | "
                    f"{r.max_error_m:.2f} | {nees} | {inside} | {r.samples} |")
    return rows


# --- the table ---------------------------------------------------------------------------------
@dataclass
class Row:
    input_class: str
    tried: int = 0
    handled: int = 0
    estimate: list[bool] = field(default_factory=list)
    kept: list[bool] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)


def run_cases(cases: Iterator[Case], rows: dict[str, Row]) -> None:
    """Run cases into rows (a Finding counts as not handled, with its message)."""
    for case in cases:
        row = rows.setdefault(case.input_class, Row(case.input_class))
        row.tried += 1
        try:
            out = case.run()
        except Finding as exc:
            row.failures.append(f"{case.name}: {exc}"[:300])
            continue
        row.handled += out.handled
        if not out.handled:
            row.failures.append(f"{case.name}: not handled: {out.detail}")
        if out.estimate is not None:
            row.estimate.append(out.estimate)
            if not out.estimate:
                row.failures.append(f"{case.name}: no (good) estimate: {out.detail}")
        if out.kept is not None:
            row.kept.append(out.kept)
            if not out.kept:
                row.failures.append(f"{case.name}: data lost: {out.detail}")


def _cell(values: list[bool]) -> str:
    return f"{sum(values)} / {len(values)}" if values else "n/a"


GROUPS: dict[str, Callable[[], Iterator[Case]]] = {
    "mcap": lambda: log_cases("mcap"),
    "tlog": lambda: log_cases("tlog"),
    "dataflash": lambda: log_cases("dataflash"),
    "big": big_log_cases,
    "config": config_cases,
    "image": image_cases,
    "filter": lambda: (c for g in (filter_cases(), clock_cases(), push_garbage_cases(),
                                   imu_fault_cases()) for c in g),
}


def main(argv: list[str]) -> int:
    """``python -m fuzz table [group ...]``: run the corpus, print the markdown table;
    ``python -m fuzz table faults``: the filter under every fault model."""
    if argv[:1] == ["faults"]:
        t0 = time.perf_counter()
        print("\n".join(fault_table(argv[1:] or None)))
        print(f"\n{time.perf_counter() - t0:.0f} s")
        return 0
    groups = argv or list(GROUPS)
    rows: dict[str, Row] = {}
    t0 = time.perf_counter()
    for g in groups:
        t = time.perf_counter()
        run_cases(GROUPS[g](), rows)
        print(f"[{g}: {time.perf_counter() - t:.1f} s]", file=sys.stderr)
    print("| input class | cases tried | handled cleanly | estimate still produced | data kept |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for r in rows.values():
        print(f"| {r.input_class} | {r.tried} | {r.handled} / {r.tried} | {_cell(r.estimate)} | "
              f"{_cell(r.kept)} |")
    print(f"\n{sum(r.tried for r in rows.values())} cases in {time.perf_counter() - t0:.0f} s")
    for r in rows.values():
        for f in r.failures[:8]:
            print(f"- {r.input_class}: {f}")
        if len(r.failures) > 8:
            print(f"- {r.input_class}: ... {len(r.failures) - 8} more")
    return 0
