"""Small valid inputs to damage: built MCAP, tlog and DataFlash files, slices of the real logs.

Everything here is generated in memory (no committed binaries). The real flight logs of
``../shared/data/flightlogs/`` (see its ``SOURCES.md``) are only sliced, never copied into the
project: :func:`real_log` returns ``None`` when they are absent.

Record boundaries (``*_boundaries``) are found by walking each format's framing, so the corpus
can cut a file at every record boundary.
"""
from __future__ import annotations

import functools
import struct
from pathlib import Path

import numpy as np

from datasets.records import (AutopilotEstimate, BaroSample, CameraExposure, CameraFrame,
                              GnssFix, IlsDeviation, ImuSample, Record, Truth, VisionFix)

#: The shared flight logs (``SOURCES.md`` there): beside the checkout, as CI has them.
LOGS = Path(__file__).resolve().parents[2] / "shared" / "data" / "flightlogs"
LOG80K = "methodic_configurator_backend_log_80k.bin"
LOG171 = "dronekit_la_testdata_log171.bin"
FSBATT = "dronekit_la_testdata_fs-batt.tlog"
PLANE = "pyflightcoach_arduplane_center_0003.bin"

MCAP_MAGIC = b"\x89MCAP0\r\n"
DF_HEAD = b"\xa3\x95"
_FMT_TYPE = 0x80
_FMT_LEN = 89
NS = 1_000_000_000


def real_log(name: str) -> bytes | None:
    """The bytes of one shared flight log, or ``None`` if the folder is absent."""
    path = LOGS / name
    return path.read_bytes() if path.is_file() else None


def prefix_at_boundary(data: bytes, boundaries: list[int], max_bytes: int) -> bytes:
    """The longest prefix of ``data`` ending at a record boundary and at most ``max_bytes``."""
    cut = max((b for b in boundaries if b <= max_bytes), default=0)
    return data[:cut]


# --- records -----------------------------------------------------------------------------------
def sample_records(n_imu: int = 40) -> list[Record]:
    """A few records of every type the MCAP layout stores, in arrival order (50 Hz IMU)."""
    out: list[Record] = []
    t0 = 1_000 * 1_000_000
    for k in range(n_imu):
        t = t0 + k * 20_000_000
        out.append(ImuSample(t, np.array([0.1, -0.2, -9.8]), np.array([0.01, 0.0, -0.02])))
        if k % 5 == 0:
            out.append(BaroSample(t, 101_000.0 - k, 288.0))
        if k % 10 == 3:
            out.append(GnssFix(t, t + 50_000_000, 47.35, 6.9, 480.0 - k, np.array([60.0, 1.0, 3.0]),
                               1.5, 2.5, 0.2))
            out.append(IlsDeviation(t, 0.01, -0.02))
            out.append(AutopilotEstimate(t, "XKF1", 47.35, 6.9, 480.0, np.full(3, np.nan),
                                         np.array([60.0, 1.0, 3.0]), np.array([1.0, 0, 0, 0])))
        if k % 10 == 6:
            out.append(CameraExposure(t, t + 1_000_000, "wide", k, 0.002))
            out.append(CameraFrame(t, "wide", k, 0.002, "png", b"\x89PNG\r\n\x1a\nnot-really"))
            q = np.array([1.0, 0.0, 0.0, 0.0])
            out.append(VisionFix(t, t + 80_000_000, "wide", k, np.array([1.0, -30.0, -400.0]), q,
                                 np.eye(6) * 1e-2, np.zeros((3, 2)), np.eye(6), np.zeros((2, 4, 2)),
                                 0.1))
            out.append(Truth(t, np.array([0.0, 0.0, -30.0]), np.array([60.0, 0, 3]),
                             np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3), 0.0))
    out.sort(key=lambda r: getattr(r, "arrival_t_ns", r.t_ns))
    return out


# --- MCAP --------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=4)
def mcap_bytes(compressed: bool = False, chunk_size: int = 2048) -> bytes:
    """A small MCAP log of :func:`sample_records` (several chunks; views on)."""
    import tempfile

    from datasets.logs import CompressionType, McapLogWriter

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "seed.mcap"
        comp = CompressionType.ZSTD if compressed else CompressionType.NONE
        with McapLogWriter(path, {"scenario": "fuzz-seed"}, compression=comp,
                           chunk_size=chunk_size) as w:
            w.write_many(sample_records())
        return path.read_bytes()


def mcap_boundaries(data: bytes) -> list[int]:
    """Offsets where a top-level MCAP record starts (plus the end of the last whole one)."""
    out = [0, len(MCAP_MAGIC)] if data.startswith(MCAP_MAGIC) else [0]
    off = out[-1]
    while off + 9 <= len(data):
        (length,) = struct.unpack_from("<Q", data, off + 1)
        nxt = off + 9 + length
        if nxt > len(data):
            break
        out.append(nxt)
        off = nxt
        if data[off - 9 - length] == 0x02:  # Footer: only the closing magic follows
            if data[off:off + 8] == MCAP_MAGIC:
                out.append(off + 8)
            break
    return out


def mcap_length_fields(data: bytes) -> list[int]:
    """Offsets of the u64 length field of every top-level MCAP record."""
    return [b + 1 for b in mcap_boundaries(data)[1:-1] if b + 9 <= len(data)]


# --- MAVLink / tlog ----------------------------------------------------------------------------
def mavlink(version: int = 2, system: int = 1, key: bytes | None = None, t_sign: int | None = None):
    """A pymavlink encoder of MAVLink ``version`` for ``system`` (signing with ``key``)."""
    if version == 2:
        from pymavlink.dialects.v20 import ardupilotmega as mod
    else:
        from pymavlink.dialects.v10 import ardupilotmega as mod
    m = mod.MAVLink(None, srcSystem=system, srcComponent=1)
    if key is not None:
        import time

        m.signing.secret_key = key
        m.signing.sign_outgoing = True
        m.signing.link_id = 0
        m.signing.timestamp = t_sign if t_sign is not None else int(
            (time.time() - 1420070400) * 100000)
    return m


def telemetry_packets(m, n: int = 60, t0_ms: int = 1000, heartbeat: bool = True) -> list[bytes]:
    """HEARTBEAT, then ``n`` SCALED_IMU at 50 Hz with GPS_RAW_INT, SCALED_PRESSURE, ATTITUDE
    and GLOBAL_POSITION_INT every 10th sample."""
    out = [m.heartbeat_encode(1, 3, 0, 0, 4, 3).pack(m)] if heartbeat else []
    for k in range(n):
        t = t0_ms + 20 * k
        out.append(m.scaled_imu_encode(t, 0, 0, -1000, 1, 2, 3, 0, 0, 0).pack(m))
        if k % 10 == 0:
            out.append(m.gps_raw_int_encode(0, 3, int(47.35e7), int(6.9e7), 480_000, 80, 120,
                                            2500, 9000, 12).pack(m))
            out.append(m.scaled_pressure_encode(t, 1010.0, 0.1, 2100).pack(m))
            out.append(m.attitude_encode(t, 0.01, 0.02, 1.5, 0.0, 0.0, 0.0).pack(m))
            out.append(m.global_position_int_encode(t, int(47.35e7), int(6.9e7), 480_000, 30_000,
                                                    6000, 100, 300, 9000).pack(m))
    return out


def tlog_bytes(packets: list[bytes], t0_s: float = 1_000.0, dt_s: float = 0.005) -> bytes:
    """A tlog: each packet behind its 8-byte big-endian receive time (microseconds)."""
    return b"".join(struct.pack(">Q", int((t0_s + k * dt_s) * 1e6)) + p
                    for k, p in enumerate(packets))


@functools.lru_cache(maxsize=2)
def built_tlog() -> bytes:
    """A tlog mixing MAVLink 1 and 2 packets of the message types the reader maps."""
    v1, v2 = mavlink(1), mavlink(2)
    a = telemetry_packets(v2, 40)
    b = telemetry_packets(v1, 40, t0_ms=1000 + 20 * 40, heartbeat=False)
    return tlog_bytes(a + b)


def tlog_boundaries(data: bytes) -> list[int]:
    """Offsets where a tlog entry (time stamp + packet) starts, plus the end of the last."""
    out = [0]
    off = 0
    while off + 8 + 2 <= len(data):
        magic, length = data[off + 8], data[off + 9]
        if magic == 0xFE:
            size = 6 + length + 2
        elif magic == 0xFD and off + 10 < len(data):
            size = 10 + length + 2 + (13 if data[off + 10] & 0x01 else 0)
        else:
            break
        nxt = off + 8 + size
        if nxt > len(data):
            break
        out.append(nxt)
        off = nxt
    return out


# --- DataFlash ---------------------------------------------------------------------------------
_DF_TYPES = {  # name: (type id, format chars, columns)
    "IMU": (0x81, "QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    "BARO": (0x82, "QBff", "TimeUS,I,Press,Temp"),
    "GPS": (0x83, "QBBIHBfLLffff", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ"),
    "ATT": (0x84, "Qfff", "TimeUS,Roll,Pitch,Yaw"),
}


def _df_fmt(type_id: int, name: str, fmt_chars: str, columns: str, length: int) -> bytes:
    return (DF_HEAD + bytes([_FMT_TYPE, type_id, length]) + name.encode().ljust(4, b"\0")
            + fmt_chars.encode().ljust(16, b"\0") + columns.encode().ljust(64, b"\0"))


@functools.lru_cache(maxsize=2)
def built_dataflash(n_imu: int = 60) -> bytes:
    """A modern-format DataFlash log: FMT records, then IMU at 50 Hz, BARO, GPS and ATT."""
    import io

    from datasets.logs.dataflash_writer import DataflashWriter

    buf = io.BytesIO()
    w = DataflashWriter(buf)
    for name, (tid, chars, cols) in _DF_TYPES.items():
        w.define(name, tid, chars, cols)
    for k in range(n_imu):
        t_us = 5_000_000 + 20_000 * k
        w.write("IMU", t_us, 0, 0.01, 0.0, -0.02, 0.1, -0.2, -9.8)
        if k % 5 == 0:
            w.write("BARO", t_us, 0, 95_000.0 - k, 15.0)
            w.write("ATT", t_us, 1.0, 2.0, 90.0)
        if k % 10 == 0:
            w.write("GPS", t_us, 0, 3, 100_000_000 + t_us // 1000, 2200, 10, 1.2, -35.36,
                    149.16, 600.0, 20.0, 90.0, -1.0)
    return buf.getvalue()


def dataflash_boundaries(data: bytes) -> list[int]:
    """Offsets where a DataFlash record starts (walking the FMT-declared lengths)."""
    lengths = {_FMT_TYPE: _FMT_LEN}
    out = [0]
    off = 0
    while off + 3 <= len(data) and data[off:off + 2] == DF_HEAD:
        kind = data[off + 2]
        size = lengths.get(kind)
        if size is None or off + size > len(data):
            break
        if kind == _FMT_TYPE:
            lengths[data[off + 3]] = data[off + 4]
        off += size
        out.append(off)
    return out


def dataflash_fmt_offsets(data: bytes) -> list[int]:
    """Offsets of the FMT records (to damage their declared lengths)."""
    b = dataflash_boundaries(data)
    return [o for o in b[:-1] if data[o + 2] == _FMT_TYPE]
