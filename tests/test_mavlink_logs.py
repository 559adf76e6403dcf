"""MAVLink tlog and ArduPilot DataFlash readers, on the real flight logs and on built ones."""
import math
import os
import random
import struct
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from datasets.errors import DatasetError
from datasets.logs import DataflashReader, TlogReader, open_log
from datasets.records import BaroSample, GnssFix, ImuSample

LOGS = Path(__file__).resolve().parents[2] / "shared" / "data" / "flightlogs"
LOG171 = LOGS / "dronekit_la_testdata_log171.bin"
FSBATT = LOGS / "dronekit_la_testdata_fs-batt.tlog"
LOG80K = LOGS / "methodic_configurator_backend_log_80k.bin"
PLANE = LOGS / "pyflightcoach_arduplane_center_0003.bin"

# CI always has shared/ beside the clone: there a missing log is a failure, not a skip
needs_logs = pytest.mark.skipif(not LOG171.is_file() and not os.environ.get("CI"),
                                reason="shared flight logs not present")


@pytest.fixture(scope="module")
def log171():
    with open_log(LOG171) as log:
        return log.read_all(), log.report(), log


@needs_logs
def test_log171_streams_and_rates(log171):
    recs, rep, log = log171
    assert isinstance(log, DataflashReader)
    assert {k: v for k, v in rep.used.items() if ":" not in k} == {
        "ImuSample": "IMU", "BaroSample": "BARO", "GnssFix": "GPS"}
    # rates as SOURCES.md lists them (from TimeMS): IMU 49.1 Hz, BARO 9.8 Hz, GPS 4.9 Hz
    assert rep.streams["IMU"].rate_hz == pytest.approx(49.1, abs=0.5)
    assert rep.streams["BARO"].rate_hz == pytest.approx(9.8, abs=0.2)
    assert rep.streams["GPS"].rate_hz == pytest.approx(4.9, abs=0.2)
    for name in ("IMU2", "IMU3", "BAR2"):
        assert rep.streams[name].count > 1000 and name not in rep.used.values()
    imu = [r for r in recs if isinstance(r, ImuSample)]
    assert len(imu) == rep.streams["IMU"].count and not rep.rejected.get("IMU: absurd magnitude")
    t = np.array([r.t_ns for r in imu])
    assert np.all(np.diff(t) > 0)
    assert 11.0 < t[0] / 1e9 < 12.0 and 254.0 < t[-1] / 1e9 < 254.1  # IMU TimeMS 11460..254061
    # logging pauses for 2 s at arming (72.6 s): reported as a gap, not hidden
    assert any(e.kind == "gap" and e.stream == "IMU" and 72.0 < e.t_ns / 1e9 < 73.0
               for e in rep.time_events)
    # the gyro hits its 2000 deg/s full scale once in ACRO (239.2 s): kept and reported
    assert any("saturated" in w for w in rep.warnings)


@needs_logs
def test_log171_values_are_physical(log171):
    recs, rep, _ = log171
    imu = [r for r in recs if isinstance(r, ImuSample)]
    # on the ground before arming (~72 s): specific force is 1 g up, rates near zero
    ground = np.array([r.f_BinB_mps2 for r in imu if r.t_ns < 60e9])
    assert 9.4 < np.linalg.norm(ground.mean(axis=0)) < 10.1  # this unit reads ~9.58 at rest
    assert ground.mean(axis=0)[2] < -9.0
    fixes = [r for r in recs if isinstance(r, GnssFix)]
    lat = np.median([f.lat_deg for f in fixes])
    lon = np.median([f.lon_deg for f in fixes])
    assert lat == pytest.approx(-35.362, abs=0.01) and lon == pytest.approx(149.166, abs=0.01)
    assert all(f.satellites >= 6 and f.arrival_t_ns == f.t_ns for f in fixes)
    assert "GPS: no 3D fix" in rep.rejected
    baro = [r for r in recs if isinstance(r, BaroSample)]
    assert 90e3 < np.median([b.pressure_pa for b in baro]) < 100e3
    assert 280 < np.median([b.temperature_k for b in baro]) < 310
    assert any("AMSL" in w for w in rep.warnings)


@needs_logs
def test_gnss_latency_option_moves_capture_time():
    r = DataflashReader(LOG171, gnss_latency_ms=120.0)
    fixes = [x for x in r.read_all() if isinstance(x, GnssFix)]
    assert fixes and all(f.arrival_t_ns - f.t_ns == 120_000_000 for f in fixes)
    assert not any("latency unknown" in w for w in r.report().warnings)


@needs_logs
def test_modern_dataflash_pairs_gps_with_gpa_and_geoid():
    with open_log(PLANE) as log:
        recs = log.read_all()
        rep = log.report()
    fixes = [r for r in recs if isinstance(r, GnssFix)]
    assert len(fixes) == 209
    # GPA carries Und = -48.527: ellipsoid height = AMSL 12.55 + Und
    assert fixes[0].height_m == pytest.approx(12.55 - 48.527, abs=1e-3)
    assert fixes[0].h_acc_m == pytest.approx(2.06) and fixes[0].vel_acc_mps == pytest.approx(0.31)
    assert not any("AMSL" in w for w in rep.warnings)
    assert any("no IMU" in w for w in rep.warnings)


@needs_logs
def test_short_modern_log_parses():
    with open_log(LOG80K) as log:
        recs = log.read_all()
        rep = log.report()
    assert {type(r).__name__ for r in recs} == {"ImuSample", "BaroSample", "GnssFix",
                                                "AutopilotEstimate"}
    assert "IMU[1]" in rep.streams  # second IMU instance counted, not used


@needs_logs
def test_sparse_tlog_is_reported():
    with open_log(FSBATT) as log:
        recs = log.read_all()
        rep = log.report()
    assert isinstance(log, TlogReader)
    assert rep.used["ImuSample"] == "RAW_IMU" and rep.streams["RAW_IMU"].rate_hz < 2
    assert any("too slow to propagate" in w for w in rep.warnings)
    assert rep.rejected["GPS_RAW_INT: no 3D fix"] == 26  # on the bench, no fix
    imu = [r for r in recs if isinstance(r, ImuSample)]
    assert imu and abs(np.linalg.norm(imu[0].f_BinB_mps2) - 9.81) < 0.3
    assert any(e.kind == "gap" for e in rep.time_events)


# --- built tlogs -------------------------------------------------------------------------------
def _mav(version=2):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2
    from pymavlink.dialects.v10 import ardupilotmega as mavlink1
    mod = mavlink2 if version == 2 else mavlink1
    m = mod.MAVLink(None, srcSystem=1, srcComponent=1)
    return mod, m


def _tlog(path, packets):
    with open(path, "wb") as f:
        for t_s, buf in packets:
            f.write(struct.pack(">Q", int(t_s * 1e6)) + buf)


def _imu_packet(m, boot_ms):
    return m.scaled_imu_encode(boot_ms, 0, 0, -1000, 1, 2, 3, 0, 0, 0).pack(m)


def _gps_packet(m, fix=3):
    return m.gps_raw_int_encode(0, fix, int(44.18e7), int(1.62e7), 150_000, 80, 120, 2500,
                                9000, 12).pack(m)


def test_built_tlog_maps_units_and_times(tmp_path):
    _, m = _mav()
    pk = []
    for k in range(200):
        pk.append((1000.0 + k * 0.02, _imu_packet(m, 5000 + 20 * k)))
        if k % 10 == 5:
            pk.append((1000.0 + k * 0.02 + 0.05, _gps_packet(m)))
    f = tmp_path / "a.tlog"
    _tlog(f, pk)
    with open_log(f) as log:
        recs = log.read_all()
        rep = log.report()
    imu = [r for r in recs if isinstance(r, ImuSample)]
    assert len(imu) == 200 and imu[0].t_ns == 5_000_000_000
    np.testing.assert_allclose(imu[0].f_BinB_mps2, [0, 0, -9.80665])
    np.testing.assert_allclose(imu[0].omega_BinB_radps, [0.001, 0.002, 0.003])
    assert rep.streams["SCALED_IMU"].rate_hz == pytest.approx(50.0)
    fixes = [r for r in recs if isinstance(r, GnssFix)]
    assert len(fixes) == 20
    # receive time mapped onto the boot clock: 50 ms after the IMU sample received with it
    assert fixes[0].t_ns == pytest.approx(5_000_000_000 + 5 * 20_000_000 + 50_000_000, abs=1e6)
    assert fixes[0].lat_deg == pytest.approx(44.18) and fixes[0].height_m == pytest.approx(150.0)
    v = fixes[0].v_inN_mps
    assert math.hypot(v[0], v[1]) == pytest.approx(25.0) and v[1] == pytest.approx(25.0)  # cog 90 deg: east


def test_reboot_keeps_time_monotonic(tmp_path):
    _, m = _mav()
    pk = [(100.0 + k * 0.02, _imu_packet(m, 60_000 + 20 * k)) for k in range(100)]
    pk += [(103.0 + k * 0.02, _imu_packet(m, 500 + 20 * k)) for k in range(100)]  # reboot
    f = tmp_path / "reboot.tlog"
    _tlog(f, pk)
    r = TlogReader(f)
    t = np.array([x.t_ns for x in r.read_all()])
    assert len(t) == 200 and np.all(np.diff(t) > 0)
    assert [e.kind for e in r.report().time_events] == ["reboot"]
    assert any("reboot" in w for w in r.report().warnings)


def test_corrupt_and_unknown_packets_are_counted_not_fatal(tmp_path):
    mod1, m1 = _mav(1)
    _, m2 = _mav(2)
    pk = []
    for k in range(100):
        buf = bytearray(_imu_packet(m2 if k % 2 else m1, 1000 + 20 * k))
        if k % 10 == 3:
            buf[-1] ^= 0xFF  # CRC error
        pk.append((10.0 + k * 0.02, bytes(buf)))
    pk.append((13.0, b"\xfd\x05\x00\x00\x07\x01\x01\xff\xff\xff" + b"\x00" * 7))  # unknown id
    f = tmp_path / "bad.tlog"
    _tlog(f, pk)
    r = TlogReader(f)
    imu = [x for x in r.read_all() if isinstance(x, ImuSample)]
    assert len(imu) == 90  # MAVLink 1 and 2 both read; the 10 with CRC errors rejected
    assert sum(n for k, n in r.report().rejected.items() if k.startswith("malformed")) >= 10


def test_truncated_tlog_never_raises_a_bare_exception(tmp_path):
    _, m = _mav()
    f = tmp_path / "full.tlog"
    _tlog(f, [(1.0 + k * 0.02, _imu_packet(m, 20 * k + 1)) for k in range(50)])
    data = f.read_bytes()
    rng = random.Random(1)
    for cut in sorted({1, 7, 8, 9, 20} | {rng.randrange(len(data)) for _ in range(15)}):
        g = tmp_path / f"cut{cut}.tlog"
        g.write_bytes(data[:cut])
        try:
            recs = TlogReader(g).read_all()
        except DatasetError:
            continue
        assert len(recs) <= 50


@needs_logs
def test_truncated_and_flipped_dataflash(tmp_path):
    data = LOG80K.read_bytes()
    rng = random.Random(2)
    for cut in (3, 100, 1000, len(data) // 2, len(data) - 7):
        g = tmp_path / f"cut{cut}.bin"
        g.write_bytes(data[:cut])
        try:
            recs = DataflashReader(g).read_all()
            assert len(recs) <= 35
        except DatasetError as exc:
            assert str(g) in str(exc) and isinstance(exc.partial, list)
    flipped = bytearray(data)
    for _ in range(40):
        flipped[rng.randrange(100, len(flipped))] ^= 0xFF
    g = tmp_path / "flip.bin"
    g.write_bytes(bytes(flipped))
    try:
        DataflashReader(g).read_all()
    except DatasetError:
        pass


def test_wrong_file_types(tmp_path):
    text = tmp_path / "notes.bin"
    text.write_text("hello, this is not a log\n")
    with pytest.raises(DatasetError, match="notes.bin"):
        open_log(text).read_all()
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    with pytest.raises(DatasetError, match="empty"):
        open_log(empty)
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(bytes(random.Random(3).randrange(256) for _ in range(5000)))
    recs = TlogReader(junk).read_all()  # garbage: nothing valid, nothing invented
    assert all(isinstance(r, (ImuSample, GnssFix, BaroSample)) for r in recs)


@needs_logs
def test_inspect_prints_streams_events_and_warnings(capsys):
    from runwaynav.cli import main
    assert main(["inspect", str(LOG171)]) == 0
    out = capsys.readouterr().out
    assert "ImuSample" in out and "IMU2 (not used)" in out and "gap" in out and "AMSL" in out


# --- autopilot estimates ----------------------------------------------------------------------
@needs_logs
def test_ekf3_positions_through_the_origin_match_pos():
    from datasets.records import AutopilotEstimate
    with open_log(LOG80K) as log:
        est = [r for r in log.read_all() if isinstance(r, AutopilotEstimate)]
    xkf = [e for e in est if e.source == "XKF1"]
    pos = [e for e in est if e.source == "POS"]
    assert xkf and pos
    # XKF1 (PN/PE/PD from the ORGN origin, converted by datasets.geodesy) against POS
    from datasets.geodesy import LocalFrame
    f = LocalFrame(pos[0].lat_deg, pos[0].lon_deg, 0.0)
    a = f.geodetic_to_ned(xkf[0].lat_deg, xkf[0].lon_deg, 0.0)
    assert np.linalg.norm(a[:2]) < 0.2
    assert xkf[0].height_m == pytest.approx(pos[0].height_m, abs=0.2)
    for e in est:
        q = e.q_BtoN_wxyz
        assert np.all(np.isnan(q)) or abs(np.linalg.norm(q) - 1) < 1e-9


@needs_logs
def test_legacy_ekf_without_origin_keeps_relative_positions(log171):
    from datasets.records import AutopilotEstimate
    recs, rep, _ = log171
    ekf = [r for r in recs if isinstance(r, AutopilotEstimate) and r.source == "EKF1"]
    assert len(ekf) == 2383
    assert all(np.isnan(e.lat_deg) for e in ekf)
    flying = [e for e in ekf if e.t_ns > 100e9]
    assert max(np.linalg.norm(e.p_BinO_m[:2]) for e in flying) > 1.0  # it moved
    assert any("EKF origin" in w for w in rep.warnings)


@needs_logs
def test_autopilot_estimates_round_trip_through_mcap(tmp_path, log171):
    from datasets.logs import read_records, write_records
    from datasets.records import AutopilotEstimate
    est = [r for r in log171[0] if isinstance(r, AutopilotEstimate)][:300]
    path = write_records(tmp_path / "ap.mcap", est)
    back = read_records(path)
    assert len(back) == len(est) and all(a == b for a, b in zip(back, est))


# --- the DataFlash parser against pymavlink's DFReader ----------------------------------------
@needs_logs
@pytest.mark.parametrize("path", [LOG171, LOG80K, PLANE], ids=lambda p: p.name)
def test_dataflash_parser_equals_pymavlink_dfreader(path):
    from benchmarks.bench_replay_log import dfreader_read  # the reader's path before

    want, ref, want_meta, left = dfreader_read(path)
    r = DataflashReader(path)
    got = r.read_all()
    rep = r.report()
    assert len(got) == len(want) > 0
    bad = [k for k, (a, b) in enumerate(zip(got, want)) if not a == b]
    assert not bad, (len(bad), got[bad[0]], want[bad[0]])
    assert r.metadata == want_meta
    assert rep.messages == ref.messages
    assert rep.used == ref.used
    assert list(rep.streams) == list(ref.streams)
    assert {k: (s.count, s.first_t_ns, s.last_t_ns) for k, s in rep.streams.items()} == \
        {k: (s.count, s.first_t_ns, s.last_t_ns) for k, s in ref.streams.items()}
    assert rep.time_events == ref.time_events and rep.time_events_dropped == ref.time_events_dropped
    # the only differences: the damage this reader counts (pymavlink says nothing of it)
    tail = "incomplete record at the end of the file"
    assert rep.rejected == ref.rejected + Counter({tail: 1} if left else {})
    assert rep.warnings[:len(ref.warnings)] == ref.warnings
    assert len(rep.warnings) == len(ref.warnings) + (1 if left else 0)
    assert (path == LOG80K) == bool(left)  # its last 2 bytes are a cut record


def _df_log(tmp_path, fmts, records, name="t.bin"):
    from fuzz.builders import _df_fmt

    head = _df_fmt(0x80, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns", 89)
    path = tmp_path / name
    path.write_bytes(head + b"".join(fmts) + b"".join(records))
    return path


def test_every_format_char_decodes_as_pymavlink_does(tmp_path):
    # every DataFlash format character (two types: a Format field holds 16), at zero, all-ones
    # and random values, against pymavlink's DFMessage: the same values of the same types
    from pymavlink import DFReader

    from datasets.logs import dataflash
    from fuzz.builders import _df_fmt

    rng = random.Random(5)
    fmts, recs, names = [], [], {}
    for tid, chars in ((0x90, "abBghHiIfnN"), (0x91, "ZcCeELdMqQ")):
        cols = ",".join(f"F{c}{k}" for k, c in enumerate(chars))
        st = "<" + "".join(DFReader.FORMAT_TO_STRUCT[c][0] for c in chars)
        size = struct.calcsize(st)
        name = f"T{tid:x}"
        names[name] = cols.split(",")
        fmts.append(_df_fmt(tid, name, chars, cols, 3 + size))
        for k in range(40):
            body = bytearray(rng.randrange(256) for _ in range(size))
            if k == 0:
                body = bytearray(size)
            elif k == 1:
                body = bytearray(b"\xff" * size)
            elif k == 2 and tid == 0x90:  # text: a NUL in the middle, non-UTF-8 bytes after it
                off = struct.calcsize("<" + "".join(DFReader.FORMAT_TO_STRUCT[c][0]
                                                    for c in chars[:chars.index("n")]))
                body[off:off + 4] = b"ab\0\xe9"
            recs.append(bytes([0xA3, 0x95, tid]) + bytes(body))
    path = _df_log(tmp_path, fmts, recs)
    ref = DFReader.DFReader_binary(str(path), zero_time_base=True)
    want = []
    while (m := ref.recv_msg()) is not None:
        if m.get_type() in names:
            want.append(m)
    ref.close()
    raw = path.read_bytes()
    got = list(dataflash.messages(raw, dataflash.scan(raw), set(names)))
    assert len(got) == len(want) == 80
    for g, w in zip(got, want):
        assert g.get_type() == w.get_type()
        for col in names[w.get_type()]:
            a, b = getattr(g, col), getattr(w, col)
            assert type(a) is type(b), (col, a, b)
            assert a == b or (a != a and b != b), (col, a, b)  # NaN payloads compare unequal
    with pytest.raises(AttributeError, match="^VZ$"):
        got[0].VZ  # noqa: B018 - a missing column is an AttributeError naming it, as in DFMessage


def test_fmt_damage_is_one_counted_finding_each(tmp_path):
    from datasets.logs import dataflash
    from fuzz.builders import _df_fmt

    good = _df_fmt(0x91, "GOOD", "QH", "TimeUS,V", 3 + 10)
    bad = [_df_fmt(0x92, "ZERO", "", "", 0),            # shorter than its header: was a hang
           _df_fmt(0x93, "CHAR", "Q&", "TimeUS,V", 13),  # unknown format character
           _df_fmt(0x94, "COLS", "QH", "TimeUS", 13),    # columns do not match the format
           _df_fmt(0x95, "LEN", "QH", "TimeUS,V", 40),   # length other than the format's
           _df_fmt(0x80, "FMT", "BB", "Type,Length", 5)]  # redefines FMT
    recs = [b"\xa3\x95\x91" + struct.pack("<QH", 1000 * k, k) for k in range(5)]
    recs += [b"\xa3\x95" + bytes([t]) + bytes(10) for t in (0x92, 0x93, 0x94, 0x95)]
    recs += [b"\xa3\x95\x91" + struct.pack("<QH", 9000, 9)]
    raw = _df_log(tmp_path, [good] + bad, recs).read_bytes()
    sc = dataflash.scan(raw)
    assert [r.split(" ")[0] for _, r in sc.bad_formats] == ["'ZERO'", "unknown", "'COLS':",
                                                           "'LEN'", "redefines"]
    got = list(dataflash.messages(raw, sc, {"GOOD"}))
    assert [m.V for m in got] == [0, 1, 2, 3, 4, 9]  # the good type on both sides of the damage
    assert len(sc.skipped) == 1 and sc.skipped[0][1] == 4 * 13  # one run of 4 skipped messages
    assert sc.tail is None and sc.n_messages == 1 + 1 + 6


def test_a_message_before_its_fmt_is_skipped_and_counted(tmp_path):
    # ArduPilot writes a type's FMT before its first message; DFReader indexed the whole file
    # first and also read messages before their FMT. Here they are counted as damaged bytes.
    from fuzz.builders import _df_fmt

    fmt = _df_fmt(0x91, "GOOD", "QH", "TimeUS,V", 13)
    early = b"\xa3\x95\x91" + struct.pack("<QH", 1, 1)
    path = _df_log(tmp_path, [], [early, fmt, b"\xa3\x95\x91" + struct.pack("<QH", 2, 2)])
    r = DataflashReader(path)
    r.read_all()
    assert r.report().rejected["damaged bytes skipped (parser resynchronised)"] == 1
    assert r.report().messages == 3  # FMT, FMT, the GOOD after its FMT


def test_many_definitions_and_empty_types_read_in_linear_time(tmp_path):
    # a damaged log can redefine a type before every message, or define types without columns
    # (3-byte records, ArduPilot writes none): each is read, none is quadratic or a hang
    import time

    from datasets.logs import dataflash
    from fuzz.builders import _df_fmt

    parts = []
    for k in range(3000):
        parts.append(_df_fmt(0x91, "GOOD", "QH", "TimeUS,V", 13))
        parts.append(b"\xa3\x95\x91" + struct.pack("<QH", k, k % 65536))
        parts.append(_df_fmt(0x92, "NONE", "", "", 3) + b"\xa3\x95\x92")
    raw = _df_log(tmp_path, parts, []).read_bytes()
    t0 = time.process_time()
    sc = dataflash.scan(raw)
    got = list(dataflash.messages(raw, sc, {"GOOD", "NONE"}))
    assert time.process_time() - t0 < 10.0
    assert [m.V for m in got if m.get_type() == "GOOD"] == list(range(3000))
    assert sum(m.get_type() == "NONE" and m == () for m in got) == 3000
    assert not sc.skipped and not sc.bad_formats and sc.tail is None


def test_decoder_field_lookup_matches_getattr_for_every_message_kind():
    """``_field`` (which skips the AttributeError of a missing column for our parser's messages)
    gives what ``getattr(msg, name, default)`` gives, for our messages and for any other object."""
    from types import SimpleNamespace

    from datasets.logs.dataflash import MessageFormat, _message_class
    from datasets.logs.mavlink_log import _field

    fmt = MessageFormat(0x81, "IMU", 3 + 4 + 4, "If", ("TimeMS", "GyrX"))
    cls = _message_class(fmt, ("Q",))
    msg = cls((1234, 0.5, (1.0, 0.0, 0.0, 0.0)))
    assert cls._attr_names == {"TimeMS", "GyrX", "Q"}
    for name, default in (("TimeMS", None), ("GyrX", 0), ("Q", None), ("TimeUS", None),
                          ("I", 0), ("C", -1)):
        assert _field(msg, name, default) == getattr(msg, name, default)
    with pytest.raises(AttributeError):
        msg.TimeUS  # a missing column still raises as pymavlink's DFMessage does
    other = SimpleNamespace(TimeUS=7)  # pymavlink's messages: plain getattr
    assert _field(other, "TimeUS") == 7 and _field(other, "I", 0) == 0
