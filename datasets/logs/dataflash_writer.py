"""Writing ArduPilot DataFlash (``.bin``) logs: FMT records and typed messages.

:class:`DataflashWriter` writes the format :mod:`datasets.logs.dataflash` reads (header
``0xA3 0x95``, a type byte, a little-endian body; type 0x80 ``FMT`` defines the others), with
the same format characters and the same scaling in reverse (``c``/``C``/``e``/``E`` multiplied by
100, ``L`` degrees by 1e7, rounded to the nearest integer). :func:`records_to_dataflash` writes
records (a simulated approach) as the messages
:class:`~datasets.logs.mavlink_log.DataflashDecoder` maps back to them, so that a simulated
flight can be analysed as a DataFlash log (``runwaynav analyze flight.bin --video ...``, with
its CAM exposures) the way a recorded one is.
"""
from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import BinaryIO

from datasets.errors import DatasetError
from datasets.logs.dataflash import FMT_LENGTH, FMT_TYPE, FORMAT_CHARS, HEADER
from datasets.records import BaroSample, CameraExposure, GnssFix, ImuSample, Record

#: numpy dtype of :data:`~datasets.logs.dataflash.FORMAT_CHARS` -> struct character
_STRUCT = {"i1": "b", "u1": "B", "<i2": "h", "<u2": "H", "<i4": "i", "<u4": "I", "<f4": "f",
           "<f8": "d", "<i8": "q", "<u8": "Q", "<f2": "e", "S4": "4s", "S16": "16s",
           "S64": "64s", "V64": "64s"}

#: the messages :func:`records_to_dataflash` writes: name -> (type id, format, columns); the
#: columns ArduPilot's ``LogStructure.h`` names, in fewer fields
RECORD_FORMATS: dict[str, tuple[int, str, str]] = {
    "IMU": (0x81, "QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    "BARO": (0x82, "QBff", "TimeUS,I,Press,Temp"),
    "GPS": (0x83, "QBBIHBfLLffff", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ"),
    "GPA": (0x84, "QBffff", "TimeUS,I,HAcc,VAcc,SAcc,Und"),
    "CAM": (0x85, "QBI", "TimeUS,I,Img"),  # Img 32-bit (ArduPilot's is 16-bit)
}


class DataflashWriter:
    """Writes FMT-defined messages to a binary stream.

    Args:
        fh: the stream (opened ``"wb"``); the FMT of FMT itself is written at once.
    """

    def __init__(self, fh: BinaryIO) -> None:
        self._fh = fh
        self._types: dict[str, tuple[int, struct.Struct, tuple[float | None, ...]]] = {}
        self._ids: set[int] = {FMT_TYPE}
        self._fmt = struct.Struct("<BBB4s16s64s")
        fh.write(self._fmt_record(FMT_TYPE, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns",
                                  FMT_LENGTH))

    def _fmt_record(self, type_id: int, name: str, fmt: str, columns: str, length: int) -> bytes:
        return HEADER + self._fmt.pack(FMT_TYPE, type_id, length, name.encode("ascii"),
                                       fmt.encode("ascii"), columns.encode("ascii"))

    def define(self, name: str, type_id: int, fmt: str, columns: str) -> None:
        """Write the FMT of a message type.

        Raises:
            ValueError: a name of more than 4 characters, a used type id, an unknown format
                character, a column count other than the format's, or a record over 255 bytes.
        """
        if not 0 < len(name) <= 4 or not name.isascii():
            raise ValueError(f"DataFlash message name {name!r}: 1 to 4 ASCII characters")
        if name in self._types or type_id in self._ids or not 0 <= type_id <= 255:
            raise ValueError(f"DataFlash type {name!r} / id {type_id}: already defined or not a byte")
        cols = columns.split(",")
        bad = [c for c in fmt if c not in FORMAT_CHARS]
        if bad or len(cols) != len(fmt) or len(fmt) > 16 or len(columns) > 64:
            raise ValueError(f"DataFlash type {name}: format {fmt!r} (unknown {bad}) does not fit "
                             f"its {len(cols)} columns, or is too long")
        st = struct.Struct("<" + "".join(_STRUCT[FORMAT_CHARS[c][0]] for c in fmt))
        length = 3 + st.size
        if length > 255:
            raise ValueError(f"DataFlash type {name}: {length} bytes per record (at most 255)")
        self._types[name] = (type_id, st, tuple(FORMAT_CHARS[c][1] for c in fmt))
        self._ids.add(type_id)
        self._fh.write(self._fmt_record(type_id, name, fmt, columns, length))

    def write(self, name: str, *values: float | int | bytes) -> None:
        """Write one message of a defined type; scaled columns take the reader's value (e.g.
        degrees for ``L``), which is multiplied and rounded here.

        Raises:
            ValueError: a value count other than the type's, or a value its column cannot hold.
        """
        type_id, st, scales = self._types[name]
        packed = [v if s is None else int(round(float(v) * s)) for v, s in zip(values, scales)]
        try:
            body = st.pack(*packed)
        except struct.error as exc:
            raise ValueError(f"DataFlash {name} {values!r}: {exc}") from None
        self._fh.write(HEADER + bytes((type_id,)) + body)


def records_to_dataflash(records: Iterable[Record], path: str | Path, *,
                         boot_offset_ns: int = 10_000_000_000) -> dict[str, int]:
    """Write records as a ``.bin`` of the messages the DataFlash decoder reads back.

    ``ImuSample`` -> IMU, ``BaroSample`` -> BARO (Pa, deg C), ``GnssFix`` -> GPS then GPA at the
    fix's arrival time (the decoder takes a GNSS log time as the moment of delivery; Alt is the
    fix's ellipsoidal height and GPA's ``Und`` 0, so Alt + Und is that height; velocity as
    ground speed, course and ``VZ`` down), ``CameraExposure`` -> CAM (``Img`` = the frame id).
    Values are float32 as in ArduPilot; times whole microseconds, shifted by ``boot_offset_ns``
    (the decoder's boot clock starts above 0). Messages are written in time order (stable).
    Other records are counted as ``skipped``.

    Returns:
        message type (or ``skipped``) -> count.

    Raises:
        DatasetError: a record time that is negative after the shift.
    """
    items: list[tuple[int, int, str, Sequence]] = []
    counts: dict[str, int] = {}
    for k, r in enumerate(records):
        if isinstance(r, ImuSample):
            t = int(r.t_ns)
            rows = [("IMU", (0, *map(float, r.omega_BinB_radps), *map(float, r.f_BinB_mps2)))]
        elif isinstance(r, BaroSample):
            t = int(r.t_ns)
            rows = [("BARO", (0, float(r.pressure_pa), float(r.temperature_k) - 273.15))]
        elif isinstance(r, GnssFix):
            t = int(r.arrival_t_ns)
            vn, ve, vd = (float(x) for x in r.v_inN_mps)
            course_deg = math.degrees(math.atan2(ve, vn)) % 360.0
            rows = [("GPS", (0, int(r.fix_type), 0, 0, int(r.satellites), float("nan"),
                             float(r.lat_deg), float(r.lon_deg), float(r.height_m),
                             math.hypot(vn, ve), course_deg, vd)),
                    ("GPA", (0, float(r.h_acc_m), float(r.v_acc_m), float(r.vel_acc_mps), 0.0))]
        elif isinstance(r, CameraExposure):
            t = int(r.t_ns)
            rows = [("CAM", (0, int(r.frame_id) & 0xFFFFFFFF))]
        else:
            counts["skipped"] = counts.get("skipped", 0) + 1
            continue
        t_us = (t + boot_offset_ns) // 1000
        if t_us < 0:
            raise DatasetError(Path(path), f"record at t_ns={t} is before the boot clock's 0")
        for j, (name, values) in enumerate(rows):
            items.append((t_us, 4 * k + j, name, values))
    items.sort(key=lambda it: (it[0], it[1]))
    with open(path, "wb") as fh:
        w = DataflashWriter(fh)
        for name, (tid, fmt, cols) in RECORD_FORMATS.items():
            w.define(name, tid, fmt, cols)
        for t_us, _, name, values in items:
            w.write(name, t_us, *values)
            counts[name] = counts.get(name, 0) + 1
    return counts
