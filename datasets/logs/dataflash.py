"""ArduPilot DataFlash (``.bin``) logs parsed with numpy: framing, FMT records, typed columns.

Why we parse DataFlash ourselves instead of through pymavlink's ``DFReader`` (pymavlink stays
for tlogs and the live link): speed and damage handling.

* Speed, on ``dronekit_la_testdata_log171.bin`` (2.98 MB, 91,530 messages, 242.6 s of flight),
  least CPU time of 3 runs each in one process, ``python -m benchmarks replay_log`` (2026-12-14
  21:39 UTC, load average 9.6 on 2 cores): the parse alone 0.101 s here against 0.861 s for
  ``DFReader_binary``'s index pass and ``recv_msg`` loop (8.6x; 2400x and 280x real time); the
  whole read into records (``open_log(...).read_all()``) 0.711 s against 2.518 s with DFReader
  feeding the same decoder (3.5x; 341x and 96x real time). DFReader builds a Python object,
  sets its clock stamp and indexes it for each of the 91,530 messages; here only the 49,330 of
  the types the decoder maps become (tuple) objects, their values scaled a whole column at a
  time, and the attitude quaternions are computed per column
  (:meth:`~datasets.logs.mavlink_log.DataflashDecoder.batch_columns`). What is left of the
  read is the decoder and the records themselves (2026-12-15: 0.49 s at load 5.6, the decoder
  testing :attr:`DataflashMessage._attr_names` instead of raising for the columns a message
  lacks; ``docs/fusion.md``, "The EKF baseline and the log read").
* Damage: ``DFReader`` looped for ever on a FMT declaring fewer bytes than its header (in its
  constructor, too), raised out of its index pass on a FMT with an unknown format character or
  columns not matching its format (losing the whole file), and printed a line per damaged byte
  from compiled code. Here each of these is one counted finding and the rest of the file reads.

The format (ArduPilot ``libraries/AP_Logger/LogStructure.h``): each record is the header
``0xA3 0x95``, a type byte and a fixed-size little-endian body. Type 0x80 (``FMT``, 89 bytes)
defines a type: ``Type`` (B), ``Length`` (B, the whole record), ``Name`` (4 chars), ``Format``
(16 chars, one per column, :data:`FORMAT_CHARS`) and ``Columns`` (64 chars, comma separated).
Values are scaled as pymavlink's ``DFMessage`` does (``c``/``C``/``e``/``E`` divided by 100,
``L`` degrees times 1e-7), so the decoder sees the same numbers: ``tests/test_mavlink_logs.py``
compares every record, the report and the metadata with the ``DFReader`` path on the real logs.

Damage rules (:func:`scan`): bytes that do not start a record of a defined type are skipped to
the next header (a resynchronisation, counted by place); a FMT that cannot be used (unknown
format character, columns not matching the format, a length other than its format's, a
redefinition of FMT itself) is counted and dropped, so its messages are
skipped too; an incomplete last record (a truncated file) is counted. A type is used from its
FMT on (ArduPilot writes a type's FMT before its first message).
"""
from __future__ import annotations

import array
import operator
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

#: the two bytes every record starts with
HEADER = b"\xa3\x95"
#: the FMT record's type and its length (header included)
FMT_TYPE, FMT_LENGTH = 0x80, 89

#: format character -> (numpy dtype, divisor or None, kind): pymavlink's FORMAT_TO_STRUCT, where
#: a multiplier m in (0, 1) is applied as a division by 1 / m (its more accurate way)
FORMAT_CHARS: dict[str, tuple[str, float | None, str]] = {
    "a": ("V64", None, "array"), "b": ("i1", None, "int"), "B": ("u1", None, "int"),
    "g": ("<f2", None, "float"), "h": ("<i2", None, "int"), "H": ("<u2", None, "int"),
    "i": ("<i4", None, "int"), "I": ("<u4", None, "int"), "f": ("<f4", None, "float"),
    "n": ("S4", None, "text"), "N": ("S16", None, "text"), "Z": ("S64", None, "text"),
    "c": ("<i2", 1 / 0.01, "scaled"), "C": ("<u2", 1 / 0.01, "scaled"),
    "e": ("<i4", 1 / 0.01, "scaled"), "E": ("<u4", 1 / 0.01, "scaled"),
    "L": ("<i4", 1 / 1.0e-7, "scaled"), "d": ("<f8", None, "float"), "M": ("i1", None, "int"),
    "q": ("<i8", None, "int"), "Q": ("<u8", None, "int"),
}

#: attribute names a message class keeps for itself (a column of that name is not readable)
_RESERVED = {"get_type", "to_dict", "count", "index"}


def _text(raw: bytes) -> str:
    """pymavlink's text decoding: UTF-8, else ISO-8859-1, cut at the first NUL."""
    try:
        s = raw.decode("utf-8")
    except UnicodeDecodeError:
        s = raw.decode("ISO-8859-1")
    cut = s.find("\0")
    return s if cut == -1 else s[:cut]


@dataclass(frozen=True)
class MessageFormat:
    """One FMT definition.

    Attributes:
        type_id: the type byte of its messages.
        name: message name (``IMU``, ``GPS``...).
        length: record length in bytes, the 3-byte header included.
        format: one format character per column (:data:`FORMAT_CHARS`).
        columns: column names, in body order.
        offset: where its FMT record starts in the file (-1 for the built-in FMT).
    """

    type_id: int
    name: str
    length: int
    format: str
    columns: tuple[str, ...]
    offset: int = -1
    dtype: np.dtype = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        names = [f"f{i}" for i in range(len(self.format))]
        dt = np.dtype({"names": names, "formats": [FORMAT_CHARS[c][0] for c in self.format]})
        object.__setattr__(self, "dtype", dt)  # packed: offsets are the running sizes


BUILTIN_FMT = MessageFormat(FMT_TYPE, "FMT", FMT_LENGTH, "BBnNZ",
                            ("Type", "Length", "Name", "Format", "Columns"))


def parse_fmt(body: bytes, offset: int) -> MessageFormat | str:
    """The format a FMT body (86 bytes) defines, or why it cannot be used."""
    type_id, length = body[0], body[1]
    name, fmt, cols = _text(body[2:6]), _text(body[6:22]), _text(body[22:86])
    if type_id == FMT_TYPE:  # logs start with FMT describing itself: only that is accepted
        if (length, fmt) == (FMT_LENGTH, BUILTIN_FMT.format):
            return BUILTIN_FMT
        return f"redefines FMT as {length} bytes {fmt!r}"
    bad = sorted({c for c in fmt if c not in FORMAT_CHARS})
    if bad:
        return f"unknown format character(s) {''.join(bad)!r} in {name!r}"
    columns = tuple(cols.split(",")) if cols else ()
    if len(columns) != len(fmt):
        return f"{name!r}: {len(columns)} columns for {len(fmt)} format characters"
    mf = MessageFormat(type_id, name, length, fmt, columns, offset)
    if mf.dtype.itemsize + 3 != length:
        return f"{name!r} declares {length} bytes, its format {fmt!r} needs {mf.dtype.itemsize + 3}"
    return mf


@dataclass(frozen=True)
class DataflashScan:
    """Where the records of a DataFlash file are, and what is not a record.

    Attributes:
        formats: every usable definition in file order; ``formats[0]`` is the built-in FMT.
        offsets: start of each record (int64, file order).
        format_ids: index into ``formats`` of each record's definition (int32).
        skipped: ``(offset, bytes)`` of each run of bytes that is not a record.
        bad_formats: ``(offset, reason)`` of each FMT record that cannot be used.
        tail: ``(offset, bytes)`` of an incomplete last record, or None.
    """

    formats: list[MessageFormat]
    offsets: np.ndarray
    format_ids: np.ndarray
    skipped: list[tuple[int, int]]
    bad_formats: list[tuple[int, str]]
    tail: tuple[int, int] | None

    @property
    def n_messages(self) -> int:
        """Records that are messages (a dropped FMT is not one)."""
        return len(self.offsets) - len(self.bad_formats)


def scan(data: bytes | memoryview) -> DataflashScan:
    """Walk the records of ``data`` from its first byte (see the module docstring's rules)."""
    raw = data if isinstance(data, bytes) else bytes(data)
    n = len(raw)
    formats = [BUILTIN_FMT]
    current = [-1] * 256  # type byte -> index into formats
    current[FMT_TYPE] = 0
    lengths = [FMT_LENGTH]
    offsets = array.array("q")  # 8 bytes a record, not a Python int: logs reach 10^7 records
    ids = array.array("i")
    skipped: list[tuple[int, int]] = []
    bad: list[tuple[int, str]] = []
    tail = None
    find = raw.find
    off = 0
    while off + 3 <= n:
        if raw[off] == 0xA3 and raw[off + 1] == 0x95:
            fid = current[raw[off + 2]]
            if fid >= 0:
                size = lengths[fid]
                if off + size > n:
                    tail = (off, n - off)
                    off = n
                    break
                offsets.append(off)
                ids.append(fid)
                if fid == 0:  # FMT (it cannot be redefined)
                    got = parse_fmt(raw[off + 3:off + FMT_LENGTH], off)
                    if isinstance(got, str):
                        bad.append((off, got))
                        ids[-1] = -1  # not a message
                    elif got is not BUILTIN_FMT:
                        current[got.type_id] = len(formats)
                        formats.append(got)
                        lengths.append(got.length)
                off += size
                continue
        nxt = find(HEADER, off + 1)
        if nxt == -1 or nxt + 3 > n:  # no record after this: the end is damaged or cut
            tail = (off, n - off)
            off = n
            break
        if skipped and skipped[-1][0] + skipped[-1][1] == off:
            skipped[-1] = (skipped[-1][0], nxt - skipped[-1][0])
        else:
            skipped.append((off, nxt - off))
        off = nxt
    if off < n:
        tail = (off, n - off)
    return DataflashScan(formats, np.frombuffer(offsets, np.int64).copy(),
                         np.frombuffer(ids, np.int32).copy(), skipped, bad, tail)


class DataflashMessage(tuple):
    """One decoded message: a tuple of its values with the columns as attributes.

    Values are Python ``int``/``float``/``str`` as pymavlink's ``DFMessage`` gives them; a missing
    column raises ``AttributeError(column)`` like ``DFMessage``. Extra values a decoder computed
    for the whole column (``extra`` of :func:`messages`) are attributes too.
    """

    __slots__ = ()
    _name = ""
    _columns: tuple[str, ...] = ()
    #: the names readable as attributes (columns and extras): a reader can test a name here
    #: instead of paying for the AttributeError of a missing one
    _attr_names: frozenset[str] = frozenset()

    def get_type(self) -> str:
        return self._name

    def to_dict(self) -> dict[str, Any]:
        return {"mavpackettype": self._name, **{c: getattr(self, c) for c in self._columns}}

    def __getattr__(self, name: str) -> Any:
        raise AttributeError(name)

    def __repr__(self) -> str:
        return f"{self._name} {self.to_dict()}"


def _message_class(fmt: MessageFormat, extra: Sequence[str]) -> type:
    ns: dict[str, Any] = {"__slots__": (), "_name": fmt.name, "_columns": fmt.columns}
    names = set()
    for i, col in enumerate(fmt.columns):  # a repeated name is the last column (as pymavlink)
        if col.isidentifier() and not col.startswith("_") and col not in _RESERVED:
            ns[col] = property(operator.itemgetter(i))
            names.add(col)
    for j, name in enumerate(extra):
        ns[name] = property(operator.itemgetter(len(fmt.columns) + j))
        names.add(name)
    ns["_attr_names"] = frozenset(names)
    return type(f"DF_{fmt.name}", (DataflashMessage,), ns)


def columns(raw: np.ndarray, fmt: MessageFormat, offsets: np.ndarray) -> list[np.ndarray | list]:
    """The columns of the messages at ``offsets``: numpy arrays, scaled (float64) where the
    format character says so; text and array columns as lists of str / array.array."""
    width = fmt.length - 3
    if len(offsets) == 0 or width == 0:
        return [[] for _ in fmt.format]
    body = np.empty((len(offsets), width), np.uint8)
    index = np.arange(3, 3 + width)
    step = max(1, (1 << 21) // width)  # the gather's int64 index stays below 16 MB
    for a in range(0, len(offsets), step):
        body[a:a + step] = raw[offsets[a:a + step, None] + index]
    rec = body.reshape(-1).view(fmt.dtype)
    out = []
    for i, c in enumerate(fmt.format):
        col = rec[f"f{i}"]
        _, div, kind = FORMAT_CHARS[c]
        if kind == "scaled":
            out.append(col.astype(np.float64) / div)
        elif kind == "text":
            if fmt.name == "FILE" and c == "Z":  # FILE contents as bytes (trailing NULs cut)
                out.append([bytes(v) for v in col.tolist()])
            else:
                out.append([_text(v) for v in col.tolist()])
        elif kind == "array":
            out.append([array.array("h", bytes(v)) for v in col.tolist()])
        else:
            out.append(col)
    return out


def messages(raw: bytes, sc: DataflashScan, wanted: Iterable[str],
             extra: Callable[[str, dict[str, Any]], dict[str, list]] | None = None
             ) -> Iterator[DataflashMessage]:
    """The messages whose name is in ``wanted``, in file order.

    Args:
        raw: the file's bytes.
        sc: its :func:`scan`.
        wanted: message names to decode (the others are only counted by the caller).
        extra: called once per definition with its columns (name -> array); the lists it
            returns (one value per message) become attributes of the messages.
    """
    want = set(wanted)
    fids = [k for k, f in enumerate(sc.formats) if f.name in want]
    if not fids:
        return
    buf = np.frombuffer(raw, np.uint8)
    ids = sc.format_ids
    sel = np.flatnonzero(np.isin(ids, fids))
    if len(sel) == 0:
        return
    # the wanted records grouped by definition, in file order within each (one pass, however
    # many definitions a damaged file has)
    order = np.argsort(ids[sel], kind="stable")
    groups = np.split(sel[order], np.flatnonzero(np.diff(ids[sel][order])) + 1)
    per_fid: dict[int, Iterator[DataflashMessage]] = {}
    for group in groups:
        fid = int(ids[group[0]])
        fmt = sc.formats[fid]
        offs = sc.offsets[group]
        cols = columns(buf, fmt, offs)
        named = {name: col for name, col in zip(fmt.columns, cols)}
        more = extra(fmt.name, named) if extra is not None else {}
        cls = _message_class(fmt, tuple(more))
        values = [c.tolist() if isinstance(c, np.ndarray) else c for c in cols]
        values += [list(v) for v in more.values()]
        rows = zip(*values) if values else [()] * len(offs)  # a type without columns
        per_fid[fid] = map(cls, rows)
    for fid in ids[sel].tolist():
        yield next(per_fid[fid])
