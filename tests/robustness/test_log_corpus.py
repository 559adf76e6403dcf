"""Damaged MCAP, tlog and DataFlash files: a clear DatasetError or counted rejections, never a
traceback, and every record of the undamaged prefix kept."""
import struct
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from datasets.errors import DatasetError
from datasets.logs import DataflashReader, open_log
from datasets.records import ImuSample
from fuzz import builders, corpus
from fuzz.targets import read_log

from .conftest import HAVE_LOGS, failures_by_class, needs_logs

SUFFIX = corpus.SUFFIX


@pytest.mark.parametrize("fmt", ["mcap", "tlog", "dataflash"])
def test_every_damaged_file_is_handled_and_keeps_its_prefix(fmt):
    # built files always; slices of the real logs too where they are (always on CI)
    failures, rows = failures_by_class(corpus.log_cases(fmt, real=HAVE_LOGS, random_cuts=15,
                                                        flips=15))
    assert not failures, failures
    boundary = rows[f"{fmt}: truncated at a record boundary"]
    assert boundary.tried >= 100 and all(boundary.kept)  # every record boundary of the seeds
    for cls in ("bit flips", "wrong magic", "zero length", "huge or wrong declared lengths",
                "wrong file type for the extension", "truncated at a random offset"):
        assert rows[f"{fmt}: {cls}"].tried > 0


@needs_logs
def test_whole_real_logs_cut_and_flipped():
    failures, rows = failures_by_class(corpus.big_log_cases(cuts=2))
    assert not failures, failures
    assert sum(r.tried for r in rows.values()) >= 6


# --- regressions: crashes and data losses the corpus and the fuzzers found ------------------
def test_tlog_cut_inside_a_packet_keeps_the_packets_before():
    # was: mavlink_connection() chose mavmmaplog, whose index pass raised AttributeError on the
    # incomplete last packet: the whole file was lost ("cannot parse past message 0")
    data = builders.built_tlog()
    bounds = builders.tlog_boundaries(data)
    cut = bounds[10] + 7
    out = read_log(data[:cut], ".tlog")
    assert out.error is None
    whole = read_log(data[:bounds[10]], ".tlog")
    assert len(out.records) == len(whole.records) > 0
    assert out.rejected["incomplete record at the end of the file"] == 1
    assert any("not a complete record" in w for w in out.warnings)


def test_dataflash_fmt_with_an_unknown_format_char_keeps_the_rest():
    # was: DFReader's index pass raised "Unsupported format char" and nothing was read
    data = bytearray(builders.built_dataflash())
    imu_fmt = builders.dataflash_fmt_offsets(bytes(data))[1]  # the IMU FMT
    baro_fmt = builders.dataflash_fmt_offsets(bytes(data))[2]
    data[baro_fmt + 9] = ord("&")  # BARO's format string now starts with an unknown char
    out = read_log(bytes(data), ".bin")
    assert out.error is None
    assert sum(isinstance(r, ImuSample) for r in out.records) == 60  # IMU untouched
    assert not any(type(r).__name__ == "BaroSample" for r in out.records)  # BARO dropped
    assert out.rejected["unusable FMT record (its messages skipped)"] == 1
    assert imu_fmt < baro_fmt


def test_dataflash_damage_is_counted_not_printed(tmp_path, capfd):
    # was: pymavlink printed one "bad header" line per damaged byte to stderr (from compiled
    # code) and nothing was counted
    data = bytearray(builders.built_dataflash())
    bounds = builders.dataflash_boundaries(bytes(data))
    data[bounds[20]:bounds[20] + 40] = bytes(range(40))  # garbage over a record
    path = tmp_path / "garbage.bin"
    path.write_bytes(bytes(data))
    r = DataflashReader(path)
    recs = r.read_all()
    captured = capfd.readouterr()
    assert captured.out == "" and captured.err == ""
    rep = r.report()
    assert rep.rejected["damaged bytes skipped (parser resynchronised)"] >= 1
    assert any("damaged byte(s) skipped" in w for w in rep.warnings)
    assert len(recs) >= len(read_log(builders.built_dataflash(), ".bin").records) - 3


def test_dataflash_fmt_declaring_zero_bytes_does_not_hang():
    # found by the dataflash fuzz target: a FMT with Length 0 and an empty format makes
    # pymavlink's recv_msg return the same message forever without moving on (a hang)
    base = builders.built_dataflash()
    fmt = (b"\xa3\x95\x80" + bytes([0x90, 0]) + b"ZZZ\0" + bytes(16) + bytes(64))
    data = base + fmt + (b"\xa3\x95\x90" + bytes(5)) * 50 + base[builders.dataflash_boundaries(base)[5]:]
    t0 = time.perf_counter()
    out = read_log(data, ".bin")
    assert time.perf_counter() - t0 < 10.0
    n = len(read_log(base, ".bin").records)
    assert len(out.records) >= 2 * n - 15  # both copies of the good records survive
    assert out.rejected["unusable FMT record (its messages skipped)"] == 1
    assert out.rejected["damaged bytes skipped (parser resynchronised)"] >= 1


def test_gps_without_a_field_at_the_end_of_a_dataflash_log():
    # found by the dataflash fuzz target: a damaged FMT left GPS without VZ; the last GPS is
    # held back for its GPA, and building it at the end raised AttributeError out of read_all
    from fuzz.builders import _df_fmt

    base = builders.built_dataflash()
    gps = _df_fmt(0x83, "GPS", "QBBIHBfLLfff", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,"
                  "Spd,GCrs", 3 + struct.calcsize("<QBBIHBfiifff"))
    rec = b"\xa3\x95\x83" + struct.pack("<QBBIHBfiifff", 9_000_000, 0, 3, 1, 2200, 10, 1.0,
                                          int(-35.36e7), int(149.16e7), 600.0, 20.0, 90.0)
    out = read_log(base + gps + rec, ".bin")
    assert out.error is None and out.rejected["held-back message: AttributeError: VZ"] == 1
    assert sum(isinstance(r, ImuSample) for r in out.records) == 60  # everything else kept


@needs_logs
def test_dataflash_damage_pymavlink_cannot_index_past_keeps_the_prefix():
    # found by the corpus: a flipped ',' in a FMT's column list (9 columns for 8 format chars)
    # plus its FMTU made DFReader's index pass raise IndexError: the whole file was lost
    real = builders.real_log(builders.LOG80K)
    seed = builders.prefix_at_boundary(real, builders.dataflash_boundaries(real), 10_000)
    d = bytearray(seed)
    for off, value in ((1908, 44), (2370, 197), (5513, 184), (5808, 4), (6364, 16), (7473, 99),
                       (7887, 85), (7925, 60)):
        d[off] = value
    out = read_log(bytes(d), ".bin")
    want = read_log(builders.prefix_at_boundary(seed, builders.dataflash_boundaries(seed), 1908),
                    ".bin").records
    assert out.error is None and len(out.records) >= len(want)
    assert sum(out.rejected.values()) >= 1 and out.warnings


def test_dataflash_fmt_declaring_zero_bytes_before_the_clock_does_not_hang():
    # found by the dataflash fuzz target (run 5, a slow unit): the same FMT placed before the
    # messages pymavlink's constructor reads to set up its clock hangs the constructor itself
    base = builders.built_dataflash()
    b = builders.dataflash_boundaries(base)
    fmt = b"\xa3\x95\x80" + bytes([0x90, 0]) + b"ZZZ\0" + bytes(16) + bytes(64)
    data = base[:b[5]] + fmt + (b"\xa3\x95\x90" + bytes(5)) * 50 + base[b[5]:]
    t0 = time.perf_counter()
    out = read_log(data, ".bin")
    assert time.perf_counter() - t0 < 10.0
    assert len(out.records) == len(read_log(base, ".bin").records)  # nothing lost
    assert out.rejected["unusable FMT record (its messages skipped)"] == 1


def test_truncated_dataflash_says_so():
    data = builders.built_dataflash()
    bounds = builders.dataflash_boundaries(data)
    out = read_log(data[:bounds[50] + 5], ".bin")
    assert out.rejected == {"incomplete record at the end of the file": 1}
    assert len(out.records) == len(read_log(data[:bounds[50]], ".bin").records)


def test_time_events_are_bounded():
    # a live link runs for hours: a clock stepping back on every other packet must not grow
    # the report without bound
    from datasets.logs.mavlink_log import MAX_TIME_EVENTS

    m = builders.mavlink(2)
    pk = [m.heartbeat_encode(1, 3, 0, 0, 4, 3).pack(m)]
    pk += [m.scaled_imu_encode(1000 + 20 * k - (30 if k % 2 else 0), 0, 0, -1000, 1, 2, 3, 0, 0,
                               0).pack(m) for k in range(2 * MAX_TIME_EVENTS + 400)]
    r = read_log(builders.tlog_bytes(pk), ".tlog")
    assert len(r.records) == 2 * MAX_TIME_EVENTS + 400
    assert any(f"beyond {MAX_TIME_EVENTS}" in w for w in r.warnings)


def test_wrong_type_for_the_extension_names_the_file(tmp_path):
    mcap = builders.mcap_bytes()
    for suffix in (".tlog", ".bin"):
        path = tmp_path / f"really-an-mcap{suffix}"
        path.write_bytes(mcap)
        with open_log(path) as log:  # the magic wins over the extension
            assert len(log.read_all()) == len(read_log(mcap, ".mcap").records)
    path = tmp_path / "text.bin"
    path.write_text("not a log\n")
    with pytest.raises(DatasetError, match="text.bin.*not a DataFlash log"):
        open_log(path).read_all()


# --- properties -------------------------------------------------------------------------------
def _damaged(seed: bytes):
    edits = st.lists(st.tuples(st.integers(0, len(seed) - 1), st.integers(0, 255)), max_size=12)
    return st.tuples(st.integers(0, len(seed)), edits)


def _apply(seed: bytes, cut: int, edits) -> bytes:
    d = bytearray(seed[:cut])
    for off, value in edits:
        if off < len(d):
            d[off] = value
    return bytes(d)


@pytest.mark.parametrize("fmt, seed", [("mcap", builders.mcap_bytes(False)),
                                       ("tlog", builders.built_tlog()),
                                       ("dataflash", builders.built_dataflash())])
@settings(suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_property_any_damage_of_a_valid_file(fmt, seed, data):
    cut, edits = data.draw(_damaged(seed))
    damaged = _apply(seed, cut, edits)
    out = read_log(damaged, SUFFIX[fmt])  # raises Finding on a contract breach
    first = min([off for off, _ in edits if off < cut] + [cut])
    prefix = builders.prefix_at_boundary(seed, corpus._boundaries(fmt, seed), first)
    kept = len(read_log(prefix, SUFFIX[fmt]).records) if prefix else 0
    assert len(out.records) >= kept  # the records before the first damaged byte survive


@pytest.mark.parametrize("suffix", [".mcap", ".tlog", ".bin"])
@settings(suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=600))
def test_property_random_bytes(suffix, data):
    heads = {".mcap": builders.MCAP_MAGIC, ".tlog": b"", ".bin": b"\xa3\x95\x80"}
    read_log(heads[suffix] + data, suffix)
    read_log(data, suffix)


def test_huge_declared_mcap_length_does_not_allocate(tmp_path):
    data = bytearray(builders.mcap_bytes())
    off = builders.mcap_length_fields(bytes(data))[2]
    data[off:off + 8] = struct.pack("<Q", 2**62)
    out = read_log(bytes(data), ".mcap")
    assert out.error is not None and "runs past the end" in out.error.reason
    assert out.error.offset == off - 1


def test_random_offsets_of_every_seed_are_reproducible():
    # the corpus is generated from fixed seeds: two runs give the same cases
    a = [c.name for c in corpus.log_cases("tlog", real=False, random_cuts=5, flips=5)]
    b = [c.name for c in corpus.log_cases("tlog", real=False, random_cuts=5, flips=5)]
    assert a == b and len(a) > 100
