"""``datasets.logs.dataflash_writer``: what it writes, our DataFlash parser and pymavlink's
``DFReader`` read back as the same numbers, and the decoder maps back to the records."""
import io
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets.logs.base import open_log
from datasets.logs.dataflash import messages, scan
from datasets.logs.dataflash_writer import DataflashWriter, records_to_dataflash
from datasets.records import BaroSample, CameraExposure, GnssFix, GnssFixType, ImuSample

f32 = st.floats(-1e4, 1e4, allow_nan=False, width=32)


def _records(n_imu=400):
    out = []
    for k in range(n_imu):
        t = 1_000_000 + k * 5_000_000
        out.append(ImuSample(t, np.array([0.1 * k % 3, -0.2, -9.8]),
                             np.array([0.01, 0.002 * k % 1, -0.02])))
        if k % 8 == 0:
            out.append(BaroSample(t + 7, 95_000.0 - k, 288.15 - 0.01 * k))
        if k % 40 == 0:
            out.append(GnssFix(t_ns=t - 80_000_000, arrival_t_ns=t, lat_deg=44.1234567 + 1e-6 * k,
                               lon_deg=-1.2345678, height_m=300.25 - 0.5 * k,
                               v_inN_mps=np.array([50.0, -3.0, 2.0]), h_acc_m=0.8, v_acc_m=1.2,
                               vel_acc_mps=0.1, fix_type=GnssFixType(4), satellites=12, sbas=True))
        if k % 20 == 0:
            out.append(CameraExposure(t + 3_000, t + 3_000, "cam0", 70_000 + k // 20, 0.0))
    return out


def test_records_round_trip_through_the_decoder(tmp_path):
    recs = _records()
    path = tmp_path / "sim.bin"
    counts = records_to_dataflash(recs + ["not a record"], path, boot_offset_ns=2_000_000_000)
    assert counts == {"IMU": 400, "BARO": 50, "GPS": 10, "GPA": 10, "CAM": 20, "skipped": 1}
    back = list(open_log(path).records())
    for kind in (ImuSample, BaroSample, GnssFix, CameraExposure):
        a = [r for r in recs if isinstance(r, kind)]
        b = [r for r in back if isinstance(r, kind)]
        assert len(a) == len(b), kind
        for x, y in zip(a, b):
            t_src = x.arrival_t_ns if kind is GnssFix else x.t_ns
            assert (y.arrival_t_ns if kind is GnssFix else y.t_ns) == (
                t_src + 2_000_000_000) // 1000 * 1000
            if kind is ImuSample:  # float32 in the log
                np.testing.assert_allclose(y.f_BinB_mps2, x.f_BinB_mps2, rtol=1e-6, atol=1e-6)
                np.testing.assert_allclose(y.omega_BinB_radps, x.omega_BinB_radps, atol=1e-7)
            elif kind is BaroSample:
                assert y.pressure_pa == pytest.approx(x.pressure_pa, abs=0.01)
                assert y.temperature_k == pytest.approx(x.temperature_k, abs=1e-4)
            elif kind is GnssFix:
                # 'L' columns are whole 1e-7 degrees (~1 cm)
                assert abs(y.lat_deg - x.lat_deg) <= 0.5e-7 and abs(y.lon_deg - x.lon_deg) <= 0.5e-7
                assert y.height_m == pytest.approx(x.height_m, abs=1e-4)
                np.testing.assert_allclose(y.v_inN_mps, x.v_inN_mps, atol=1e-5)
                assert (y.h_acc_m, y.v_acc_m, y.vel_acc_mps) == pytest.approx(
                    (x.h_acc_m, x.v_acc_m, x.vel_acc_mps), abs=1e-6)
                assert y.fix_type == x.fix_type and y.satellites == 12 and y.sbas
            else:
                assert y.frame_id == x.frame_id


def test_pymavlink_reads_what_we_write(tmp_path):
    from pymavlink import DFReader

    path = tmp_path / "sim.bin"
    records_to_dataflash(_records(60), path)
    df = DFReader.DFReader_binary(str(path))
    seen = {}
    while (m := df.recv_msg()) is not None:
        seen.setdefault(m.get_type(), []).append(m)
    assert {k: len(v) for k, v in seen.items() if k != "FMT"} == {
        "IMU": 60, "BARO": 8, "GPS": 2, "GPA": 2, "CAM": 3}
    g = seen["GPS"][1]
    assert g.Lat == pytest.approx(44.1234567 + 40e-6, abs=1e-7) and g.Lng == pytest.approx(
        -1.2345678, abs=1e-7)
    assert g.GCrs == pytest.approx(math.degrees(math.atan2(-3.0, 50.0)) % 360, abs=1e-4)
    assert [c.Img for c in seen["CAM"]] == [70_000 + k for k in range(3)]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**63), st.integers(-128, 127), f32,
                          st.floats(-200.0, 200.0), st.floats(-179.9, 179.9), st.text(
                              st.characters(min_codepoint=33, max_codepoint=126), max_size=4)),
                max_size=30))
def test_any_values_read_back_as_written(rows):
    buf = io.BytesIO()
    w = DataflashWriter(buf)
    w.define("TST", 0x90, "QbfcLn", "TimeUS,B,F,C,L,N")
    for q, b, f, c, lat, name in rows:
        w.write("TST", q, b, f, c, lat, name.encode())
    data = buf.getvalue()
    sc = scan(data)
    assert not sc.skipped and not sc.bad_formats and sc.tail is None
    got = list(messages(data, sc, ["TST"]))
    assert len(got) == len(rows)
    for m, (q, b, f, c, lat, name) in zip(got, rows):
        assert m.TimeUS == q and m.B == b and m.F == np.float32(f)
        assert m.C == pytest.approx(round(c * 100) / 100, abs=1e-9)
        assert m.L == pytest.approx(round(lat * 1e7) / 1e7, abs=1e-12)
        assert m.N == name


@pytest.mark.parametrize("args, match", [
    (("ABC", 0x91, "Qf", "TimeUS,V"), "already defined"),
    (("XYZ", 0x90, "Qf", "TimeUS,V"), "already defined"),
    (("BAD", 0x92, "Qx", "TimeUS,V"), "unknown"),
    (("BAD", 0x92, "Qf", "TimeUS"), "does not fit"),
    (("TOOLONG", 0x93, "Q", "TimeUS"), "4 ASCII"),
    (("BIG", 0x94, "ZZZZ", "A,B,C,D"), "at most 255"),
])
def test_bad_definitions_are_refused(args, match):
    w = DataflashWriter(io.BytesIO())
    w.define("ABC", 0x90, "Qf", "TimeUS,V")
    with pytest.raises(ValueError, match=match):
        w.define(*args)


def test_values_a_column_cannot_hold_are_refused():
    w = DataflashWriter(io.BytesIO())
    w.define("SCL", 0x95, "Qc", "TimeUS,C")
    with pytest.raises(ValueError, match="SCL"):
        w.write("SCL", 1)  # one value short
    with pytest.raises(ValueError, match="SCL"):
        w.write("SCL", 1, 400.0)  # 40000 centi-units: not an int16
