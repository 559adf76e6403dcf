"""Fault models: each does what it says, inside its window only, and never breaks a record."""
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets import atmosphere
from datasets.errors import ConfigError
from datasets.records import (BaroSample, GnssFix, IlsDeviation, ImuSample, Record, VisionFix)
from datasets.scenario import load_scenario
from datasets.simulator import simulate
from faults import (FAULT_TYPES, Window, apply_faults, context_for_log, context_for_simulation,
                    faults_from_tables)
from faults import models as fm


@pytest.fixture(scope="module")
def run():
    sc = replace(load_scenario("septfonds-wide"), noise=False, start_distance_m=700.0)
    res = simulate(sc)
    return res, context_for_simulation(res)


def _fixes(records):
    return [r for r in records if isinstance(r, GnssFix)]


def _ned(ctx, f):
    return ctx.frame.geodetic_to_ned(f.lat_deg, f.lon_deg, f.height_m)


def _apply(res, ctx, *faults):
    return apply_faults(res.records, list(faults), ctx)


def test_step_inside_the_window_only(run):
    res, ctx = run
    out = _apply(res, ctx, fm.GnssStep(window=Window(start_s=10, end_s=20), offset_inN_m=(0, 15, -2)))
    for a, b in zip(_fixes(res.records), _fixes(out)):
        s = (a.t_ns - ctx.t0_ns) / 1e9
        d = _ned(ctx, b) - _ned(ctx, a)
        want = [0, 15, -2] if 10 <= s <= 20 else [0, 0, 0]
        np.testing.assert_allclose(d, want, atol=1e-6)
    assert len(out) == len(res.records)


def test_ramp_grows_from_the_onset(run):
    res, ctx = run
    out = _apply(res, ctx, fm.GnssRamp(window=Window(start_s=5), rate_inN_mps=(0.5, 0, 0)))
    onset = None
    for a, b in zip(_fixes(res.records), _fixes(out)):
        if (a.t_ns - ctx.t0_ns) / 1e9 >= 5:
            onset = onset or a.t_ns
            assert (_ned(ctx, b) - _ned(ctx, a))[0] == pytest.approx(0.5 * (a.t_ns - onset) / 1e9, abs=1e-6)
            np.testing.assert_array_equal(a.v_inN_mps, b.v_inN_mps)


def test_distance_windows_use_the_truth(run):
    res, ctx = run
    out = _apply(res, ctx, fm.Outage(sensor="gnss", window=Window(from_distance_m=400)))
    d = [ctx.distance_of(f.t_ns) for f in _fixes(out)]
    assert d and min(d) > 400 - 1.0
    assert len(_fixes(out)) < len(_fixes(res.records))


def test_dropouts_frozen_delayed_slow(run):
    res, ctx = run
    n = len(_fixes(res.records))
    drop = _fixes(_apply(res, ctx, fm.Dropouts(sensor="gnss", probability=0.5, seed=1)))
    assert 0.35 * n < len(drop) < 0.65 * n
    frozen = _fixes(_apply(res, ctx, fm.Frozen(sensor="gnss", window=Window(start_s=8))))
    late = [f for f in frozen if (f.t_ns - ctx.t0_ns) / 1e9 >= 8]
    assert len({(f.lat_deg, f.lon_deg, f.height_m) for f in late}) == 1
    assert len({f.t_ns for f in late}) == len(late)
    delayed = _fixes(_apply(res, ctx, fm.Delayed(sensor="gnss", delay_ms=300)))
    assert all(b.arrival_t_ns - a.arrival_t_ns == 300_000_000 and a.t_ns == b.t_ns
               for a, b in zip(_fixes(res.records), delayed))
    slow = _fixes(_apply(res, ctx, fm.Slow(sensor="gnss", keep_every=5)))
    assert len(slow) == (n + 4) // 5


def test_latency_feeds_stale_positions_with_fresh_stamps(run):
    res, ctx = run
    fixes = _fixes(res.records)
    out = _fixes(_apply(res, ctx, fm.GnssLatency(lag_ms=400)))
    k = 20
    assert out[k].t_ns == fixes[k].t_ns
    assert out[k].lat_deg == fixes[k - 2].lat_deg and out[k].lon_deg == fixes[k - 2].lon_deg  # 5 Hz


def test_time_jump_and_sbas_loss(run):
    res, ctx = run
    jump = _fixes(_apply(res, ctx, fm.TimeJump(window=Window(start_s=3), jump_ms=1500)))
    assert any(b.t_ns - a.t_ns == 1_500_000_000 for a, b in zip(_fixes(res.records), jump))
    lost = _fixes(_apply(res, ctx, fm.SbasLoss(window=Window(start_s=3), seed=2)))
    late = [f for f in lost if (f.t_ns - ctx.t0_ns) / 1e9 >= 3]
    assert late and all(not f.sbas and f.fix_type == 3 and f.h_acc_m > 1.5 for f in late)
    err = [np.linalg.norm(_ned(ctx, b) - _ned(ctx, a)) for a, b in zip(_fixes(res.records), lost)
           if (a.t_ns - ctx.t0_ns) / 1e9 >= 3]
    assert 0 < max(err) < 20


def test_jamming_rises_then_loses_the_fix(run):
    res, ctx = run
    out = _fixes(_apply(res, ctx, fm.Jamming(window=Window(start_s=2), ramp_s=6, max_sigma_m=30, seed=4)))
    s = [(f.t_ns - ctx.t0_ns) / 1e9 for f in out]
    assert not [x for x in s if x > 2 + 6 + 0.2]  # lost after the ramp
    acc = [f.h_acc_m for f, x in zip(out, s) if x >= 2]
    assert acc[-1] > 10 * acc[0] / 2 and np.all(np.diff(acc) >= -1e-9)


def test_spoofing_is_dynamically_consistent(run):
    res, ctx = run
    a = np.array([0.0, 0.4, 0.0])
    out = _fixes(_apply(res, ctx, fm.Spoofing(window=Window(start_s=2), accel_inN_mps2=tuple(a),
                                              max_offset_m=50)))
    base = _fixes(res.records)
    off = np.array([_ned(ctx, b) - _ned(ctx, x) for x, b in zip(base, out)])
    dv = np.array([b.v_inN_mps - x.v_inN_mps for x, b in zip(base, out)])
    t = np.array([(f.t_ns - ctx.t0_ns) / 1e9 for f in base])
    ramp = (t >= 2) & (off[:, 1] < 49.9)
    # the velocity offset is the derivative of the position offset: no jump a filter could see
    np.testing.assert_allclose(np.gradient(off[ramp, 1], t[ramp])[2:-2], dv[ramp, 1][2:-2], atol=0.05)
    assert off[:, 1].max() == pytest.approx(50.0, abs=1e-6)
    assert all(b.h_acc_m == x.h_acc_m for x, b in zip(base, out))


def test_ils_faults(run):
    res, ctx = run
    ils = [r for r in res.records if isinstance(r, IlsDeviation)]
    bias = [r for r in _apply(res, ctx, fm.IlsBias(gs_ddm=0.02)) if isinstance(r, IlsDeviation)]
    assert all(b.gs_ddm - a.gs_ddm == pytest.approx(0.02) for a, b in zip(ils, bias))
    flag = [r for r in _apply(res, ctx, fm.IlsLoss(window=Window(start_s=5), flagged=True))
            if isinstance(r, IlsDeviation)]
    assert any(not r.gs_valid for r in flag) and all(r.loc_valid for r in flag)
    quiet = [r for r in _apply(res, ctx, fm.IlsLoss(window=Window(start_s=5), flagged=False))
             if isinstance(r, IlsDeviation)]
    late = [r for r in quiet if (r.t_ns - ctx.t0_ns) / 1e9 >= 5]
    assert all(r.gs_valid for r in late) and len({r.gs_ddm for r in late}) == 1
    # a false lobe at 2 theta (reversed sense): on the false path the receiver reads a small,
    # unsaturated DDM with the sense reversed, so for the aircraft's deviation about the true
    # path it indicates the mirrored deviation (not a saturated bad value the filters reject)
    lobe = fm.FalseGlideslope(glide_path_deg=3.0, lobe_factor=2.0)
    above = lobe.apply([IlsDeviation(0, 0.0, 0.03)], ctx)[0]
    assert above.gs_ddm == pytest.approx(-0.03) and above.gs_valid and above.loc_ddm == 0.0
    lobed = [r for r in _apply(res, ctx, lobe) if isinstance(r, IlsDeviation)]
    assert len(lobed) == len(ils)
    late = [(a, b) for a, b in zip(ils, lobed) if a.gs_ddm != b.gs_ddm]
    assert late, "the window must change some glide-slope records"
    from datasets.runway import DDM_SATURATION
    for a, b in late:
        assert b.gs_ddm == pytest.approx(-a.gs_ddm) and abs(b.gs_ddm) < DDM_SATURATION
        assert b.gs_valid and b.loc_ddm == a.loc_ddm
    assert max(abs(b.gs_ddm) for _, b in late) < 0.2  # plausible: within the indicator's scale
    # an odd lobe keeps the sense; a non-integer lobe is no lobe
    assert fm.FalseGlideslope(lobe_factor=3.0).apply([IlsDeviation(0, 0.0, 0.03)], ctx)[0].gs_ddm == 0.03
    with pytest.raises(ValueError):
        fm.FalseGlideslope(lobe_factor=2.5).apply([IlsDeviation(0, 0.0, 0.03)], ctx)
    bends = [r for r in _apply(res, ctx, fm.BeamBends(gs_amplitude_ddm=0.03)) if isinstance(r, IlsDeviation)]
    d = np.array([b.gs_ddm - a.gs_ddm for a, b in zip(ils, bends)])
    assert 0.025 < np.abs(d).max() <= 0.03 + 1e-12


def test_baro_faults(run):
    res, ctx = run
    baro = [r for r in res.records if isinstance(r, BaroSample)]
    q = ctx.qnh_hpa * 100

    def alt(b):
        return float(atmosphere.altitude_m(b.pressure_pa, q))

    step = [r for r in _apply(res, ctx, fm.BaroStep(offset_m=10)) if isinstance(r, BaroSample)]
    assert all(alt(b) - alt(a) == pytest.approx(10.0, abs=1e-6) for a, b in zip(baro, step))
    wrong = [r for r in _apply(res, ctx, fm.BaroWrongQnh(error_hpa=3)) if isinstance(r, BaroSample)]
    assert all(alt(b) - alt(a) == pytest.approx(3 * 8.3, abs=1.5) for a, b in zip(baro, wrong))
    drift = [r for r in _apply(res, ctx, fm.BaroDrift(rate_mps=0.5)) if isinstance(r, BaroSample)]
    assert alt(drift[-1]) - alt(baro[-1]) == pytest.approx(0.5 * (baro[-1].t_ns - baro[0].t_ns) / 1e9, abs=1e-3)


def test_vision_faults(run):
    res, ctx = run
    fixes = [r for r in res.records if isinstance(r, VisionFix)]
    assert fixes
    false = [r for r in _apply(res, ctx, fm.FalseDetections(probability=1.0, offset_m=100))
             if isinstance(r, VisionFix)]
    assert all(np.linalg.norm(b.p_CinR_m - a.p_CinR_m) == pytest.approx(100.0) for a, b in zip(fixes, false))
    late = [r for r in _apply(res, ctx, fm.Delayed(sensor="vision", delay_ms=150, jitter_ms=60, seed=3))
            if isinstance(r, VisionFix)]
    arrivals = [r.arrival_t_ns for r in sorted(late, key=lambda r: r.t_ns)]
    assert arrivals != sorted(arrivals)  # extra delay with jitter reorders results
    frozen = [r for r in _apply(res, ctx, fm.Frozen(sensor="vision", window=Window(start_s=5)))
              if isinstance(r, VisionFix)]
    assert len({tuple(r.p_CinR_m) for r in frozen if (r.t_ns - ctx.t0_ns) / 1e9 >= 5}) == 1


@pytest.mark.parametrize("sensor", ["gnss", "baro", "ils", "imu", "vision"])
def test_garbage_stays_valid_records(run, sensor):
    res, ctx = run
    out = _apply(res, ctx, fm.Garbage(sensor=sensor, window=Window(start_s=1, end_s=20), seed=5))
    assert len(out) == len(res.records)
    assert out != res.records


def test_log_context_from_gnss_fixes(run):
    res, ctx = run
    lctx = context_for_log(res.records, ctx.frame)
    f = _fixes(res.records)[30]
    assert lctx.distance_of(f.t_ns) == pytest.approx(ctx.distance_of(f.t_ns), abs=1.0)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.sampled_from(sorted(FAULT_TYPES)), min_size=1, max_size=4),
       st.integers(0, 2**31), st.floats(0, 20), st.floats(0, 20))
def test_any_fault_chain_yields_valid_sorted_records(run, names, seed, start, length):
    res, ctx = run
    recs = res.records[::7]  # a thinned run keeps this fast
    faults = [FAULT_TYPES[n](window=Window(start_s=start, end_s=start + length), seed=seed) for n in names]
    out = apply_faults(recs, faults, ctx)
    assert all(isinstance(r, Record) for r in out)
    keys = [(getattr(r, "arrival_t_ns", r.t_ns), r.t_ns) for r in out]
    assert keys == sorted(keys)
    # no default-configured fault touches the IMU: those records pass through unchanged
    assert [r for r in out if isinstance(r, ImuSample)] == [r for r in recs if isinstance(r, ImuSample)]


def test_every_type_loads_from_toml_tables():
    tables = [{"type": name, "start_s": 1.0} for name in FAULT_TYPES]
    faults = faults_from_tables("f.toml", tables)
    assert [f.NAME for f in faults] == list(FAULT_TYPES)


@pytest.mark.parametrize("table, key", [
    ({"type": "gnss.warp"}, "fault[0].type"),
    ({"type": "gnss.step", "offset": [1, 2, 3]}, "fault[0].offset"),
    ({"type": "gnss.step", "offset_inN_m": [1, 2]}, "fault[0].offset_inN_m"),
    ({"type": "gnss.noise", "sigma_m": -1.0}, "fault[0].sigma_m"),
    ({"type": "dropouts", "probability": 2.0}, "fault[0].probability"),
    ({"type": "outage", "sensor": "radar"}, "fault[0].sensor"),
    ({"type": "gnss.step", "start_s": 5.0, "end_s": 1.0}, "fault[0]"),
    ({"type": "gnss.ramp", "start_s": "soon"}, "fault[0].start_s"),
    ({"type": "ils.loss", "flagged": 1}, "fault[0].flagged"),
])
def test_bad_fault_tables_name_the_key(table, key):
    with pytest.raises(ConfigError) as exc:
        faults_from_tables("bad.toml", [table])
    assert "bad.toml" in str(exc.value) and key in str(exc.value)


def test_load_faults_file(tmp_path):
    from faults import load_faults
    f = tmp_path / "f.toml"
    f.write_text('[[fault]]\ntype = "gnss.step"\nfrom_distance_m = 600.0\n'
                 'offset_inN_m = [0.0, 15.0, 0.0]\n[[fault]]\ntype = "baro.drift"\nrate_mps = 0.1\n')
    faults = load_faults(f)
    assert [type(x).__name__ for x in faults] == ["GnssStep", "BaroDrift"]
    assert faults[0].window.from_distance_m == 600.0
    g = tmp_path / "g.toml"
    g.write_text('[[faults]]\ntype = "gnss.step"\n')
    with pytest.raises(ConfigError, match="faults"):
        load_faults(g)


def test_glr_calibration_reproduces_the_simulated_fixes_and_its_tail_fit():
    """faults.glr_calibration computes the ramp test's nominal statistics on the GNSS fixes
    alone: they must be the fixes of the full simulation of the same seed."""
    from scipy import stats

    from faults import glr_calibration as gc

    sc = replace(load_scenario("septfonds-wide"), start_distance_m=450.0)
    full = _fixes(simulate(sc, seed=7).records)
    _, _, alone = gc.gnss_fixes("septfonds-wide", 7, 450.0)
    assert len(alone) == len(full) > 50
    assert all(a == b for a, b in zip(alone, full))
    # the tail model: maxima drawn from it give back N_eff and the threshold's exceedance rate
    rng = np.random.default_rng(5)
    n_eff, k = 400.0, 1
    u = rng.random(4000)  # P(max <= x) = exp(-N Q(x))  ->  Q(x) = -ln(u) / N
    maxima = stats.chi2.isf(-np.log(u) / n_eff, k)
    assert gc.tail_fit(maxima, k, 0.95) == pytest.approx(n_eff, rel=0.25)
    thr = gc.threshold(n_eff, k, 0.05)
    assert np.mean(maxima > thr) == pytest.approx(0.05, abs=0.015)
