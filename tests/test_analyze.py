"""``runwaynav analyze``: agreement with the autopilot on a real log, faults, damaged and sparse
logs, the HTML report; the log defaults of the MAVLink readers; ``replay --runway``."""
import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

from runwaynav.cli import main

LOGS = Path(__file__).resolve().parents[2] / "shared" / "data" / "flightlogs"
LOG171 = LOGS / "dronekit_la_testdata_log171.bin"
FSBATT = LOGS / "dronekit_la_testdata_fs-batt.tlog"
PLANE = LOGS / "pyflightcoach_arduplane_center_0003.bin"

# CI always has shared/ beside the clone: there a missing log is a failure, not a skip
needs_logs = pytest.mark.skipif(not LOG171.is_file() and not os.environ.get("CI"),
                                reason="shared flight logs not present")

#: the agreement bound docs/analyze.md states for log171 (ours minus the autopilot's EKF1, over
#: the comparison window 45.1-239.2 s). The run is deterministic; the margin over the measured
#: figures (horizontal p95 1.22 / max 2.28 m, vertical p95 2.23 / max 3.09 m) is for changes of
#: the filter's numerics (others tune it), not for run-to-run noise
BOUND_171 = {"horizontal_m": {"p95": 1.5, "max": 3.0}, "vertical_m": {"p95": 2.5, "max": 3.5}}


def _analyze(tmp_path: Path, log: Path, *extra: str, name: str = "out") -> tuple[dict, str, Path]:
    out = tmp_path / name
    assert main(["analyze", str(log), "--out", str(out), *extra]) == 0
    summary = json.loads((out / "summary.json").read_text())
    return summary, (out / "report.html").read_text(), out


@pytest.fixture(scope="module")
def log171_analysis(tmp_path_factory):
    return _analyze(tmp_path_factory.mktemp("a171"), LOG171)


@pytest.fixture(scope="module")
def cut171(tmp_path_factory):
    """The first 97.6 s of log171 (ends inside a record): through takeoff (85.6 s)."""
    cut = tmp_path_factory.mktemp("cut") / "cut.bin"
    cut.write_bytes(LOG171.read_bytes()[:1_200_003])
    return cut


# --- the log defaults (datasets/logs/mavlink_log.py metadata) ---------------------------------
@needs_logs
def test_log171_metadata_gives_baro_reference_latency_and_home(cut171):
    from datasets import atmosphere
    from datasets.logs import open_log
    from datasets.records import BaroSample, GnssFix

    with open_log(cut171) as log:  # parameters, first fix and home are all in the first half
        recs, meta = log.read_all(), log.metadata
    # the autopilot's own GPS delay parameter (Copter 3.3: EKF_POS_DELAY = 200 ms)
    assert meta["gnss_latency_ms"] == "200" and "EKF_POS_DELAY" in meta["gnss_latency_source"]
    assert meta["imu_grade"] == "consumer"
    # QNH: the pressure at the first 3-D fix is that fix's height (AMSL: no undulation here)
    fix = next(r for r in recs if isinstance(r, GnssFix))
    baro = min((r for r in recs if isinstance(r, BaroSample)), key=lambda b: abs(b.t_ns - fix.t_ns))
    qnh_pa = float(meta["baro_qnh_reference_hpa"]) * 100.0
    assert float(atmosphere.altitude_m(baro.pressure_pa, qnh_pa)) == pytest.approx(fix.height_m, abs=0.01)
    assert 1000.0 < qnh_pa / 100.0 < 1040.0
    # home (CMD 0) is the reference of the legacy EKF1 positions
    lat, lon, alt = (float(x) for x in meta["autopilot_home"].split(","))
    assert lat == pytest.approx(-35.3623734, abs=1e-6) and alt == pytest.approx(588.92, abs=0.01)


# --- agreement with the autopilot --------------------------------------------------------------
@needs_logs
def test_log171_fuses_and_agrees_with_the_autopilot_within_the_stated_bound(log171_analysis):
    s, _, out = log171_analysis
    ours = s["measurements"]["ours (graph)"]
    # was: GNSS fused 209 / innovation_gate 828, baro no_geometry 2383
    assert ours["gnss"]["fused"] >= 1030 and not ours["gnss"]["rejected"].get("innovation_gate")
    assert ours["baro"]["fused"] >= 2000 and "no_geometry" not in ours["baro"]["rejected"]
    # the baro consistency test with the log profile's correlated-error model: never rejected
    # (the white test of the first try rejected 574 samples, 84.0-141.9 s, from the takeoff)
    assert "inconsistent" not in ours["baro"]["rejected"]
    assert not [e for e in s["events"] if e["kind"] == "baro_consistency"]
    assert s["reference"] == "EKF1"
    # the comparison window ends at the tumble of 239.2 s (gyro at 2000 deg/s)
    assert s["first_imu_saturation_s"] == pytest.approx(239.16, abs=0.05)
    assert s["window_s"][1] == pytest.approx(s["first_imu_saturation_s"])
    a = s["agreement"]["ours (graph) - EKF1"]["window"]
    assert a["horizontal_m"]["n"] > 1800
    for axis, bound in BOUND_171.items():
        for key, limit in bound.items():
            assert a[axis][key] <= limit, (axis, key, a[axis][key])
    # against the GNSS: ours follows it (vertically closer than the autopilot, whose EKF1 sits
    # ~1.2 m below its own fixes in flight: home altitude from one fix, baro drift)
    g = s["agreement"]["ours (graph) - GNSS"]["window"]
    assert g["horizontal_m"]["p95"] < 1.6 and g["vertical_m"]["p95"] < 1.6
    auto = s["agreement"]["EKF1 - GNSS"]["window"]
    assert g["vertical_m"]["median"] < auto["vertical_m"]["median"]
    assert s["agreement"]["EKF baseline - EKF1"]["window"]["horizontal_m"]["n"] > 1800
    assert (out / "result.mcap").stat().st_size > 100_000


@needs_logs
def test_result_mcap_has_the_replay_channels(log171_analysis):
    from mcap.reader import make_reader

    _, _, out = log171_analysis
    with open(out / "result.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic for c in summary.channels.values()}
    assert {"/fusion/state", "/fusion/state/pose", "/fusion/smoothed", "/fusion/aid/gnss",
            "/fusion/aid/baro", "/fusion/events", "/reference/ekf1/pose",
            "/reference/gnss/pose"} <= topics
    n = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
    assert n["/reference/ekf1/pose"] == 2383 and n["/reference/gnss/pose"] == 1038


@needs_logs
def test_report_has_its_sections_and_the_json_numbers(log171_analysis):
    from runwaynav.report import fmt

    s, page, _ = log171_analysis
    for section in ("summary", "agreement", "streams", "trajectory", "differences", "sensors",
                    "integrity", "events", "metadata"):
        assert f'id="{section}"' in page
    assert page.count("data:image/png;base64,") >= 3  # trajectory, differences, sensors
    for pair, a in s["agreement"].items():
        w = a["window"]
        row = re.search(r"<tr><td class=\"l\">" + re.escape(pair) + r"</td><td class=\"l\">window"
                        r"</td>(.*?)</tr>", page)
        assert row, pair
        cells = re.findall(r"<td>([^<]*)</td>", row.group(1))
        expected = [fmt(w["horizontal_m"][k]) for k in ("n", "median", "p95", "max")] + \
                   [fmt(w["vertical_m"][k]) for k in ("median", "p95", "max")]
        assert cells == expected
    a = s["agreement"]["ours (graph) - EKF1"]["window"]
    bound = re.search(r'<p id="bound">(.*?)</p>', page).group(1)
    assert f"within {fmt(a['horizontal_m']['p95'])} m (p95) / {fmt(a['horizontal_m']['max'])} m" in bound
    assert f"and {fmt(a['vertical_m']['p95'])} m / {fmt(a['vertical_m']['max'])} m vertically" in bound
    ours = s["measurements"]["ours (graph)"]["gnss"]
    assert f"<td>{ours['fused']}</td>" in page
    assert "too slow" not in page and "EKF_POS_DELAY" in page


@needs_logs
def test_log171_takeoff_baro_is_consistent_only_under_the_correlated_error_model(cut171):
    """The takeoff of log171 (spin-up 83.1 s: the baro reads 2.6 m low, then 2.9 m high at
    lift-off; ground effect): under the white null the baro consistency test rejects it there;
    under the autopilot barometer's Gauss-Markov model (replay.AUTOPILOT_BARO_ERROR, calibrated
    on this log: docs/fusion.md; given to a consumer-grade log's options, with or without
    --config, unless configured) it is fused throughout, as without the test."""
    import dataclasses

    from fusion.options import FusionOptions
    from runwaynav.commands import replay
    from runwaynav.rig import rig_for_log

    log = replay.load_log(cut171)
    options, notes = replay.options_for_log(FusionOptions(), log.metadata, profile=True)
    assert (options.baro_correlated_sigma_m, options.baro_correlation_time_s) == (0.62, 0.57)
    assert any("an autopilot's barometer" in n for n in notes)
    # --config (no profile): the same; configured values are kept
    assert replay.options_for_log(FusionOptions(), log.metadata)[0].baro_correlated_sigma_m == 0.62
    mine = FusionOptions(baro_correlated_sigma_m=0.3, baro_correlation_time_s=2.0)
    kept = replay.options_for_log(mine, log.metadata)[0]
    assert (kept.baro_correlated_sigma_m, kept.baro_correlation_time_s) == (0.3, 2.0)
    rig = rig_for_log(log.metadata, log.records)
    inputs = replay.filter_inputs(log.records)

    def baro_counts(o):
        filt = replay.make_filter("graph", o, rig.runway, log.metadata, rig.cameras)
        replay.run_filter(filt, inputs, "cut171")
        return filt.counts["baro"]

    white = baro_counts(dataclasses.replace(options, baro_correlated_sigma_m=0.0,
                                            baro_correlation_time_s=0.0))
    assert white["rejected"].get("inconsistent", 0) > 100  # from 84.0 s to the end of the cut
    ours = baro_counts(options)
    assert "inconsistent" not in ours["rejected"]
    assert ours["fused"] == white["fused"] + white["rejected"]["inconsistent"]


# --- faults --------------------------------------------------------------------------------
@needs_logs
def test_analyze_with_a_gnss_step_reports_how_the_filter_coped(tmp_path, cut171):
    faults = tmp_path / "step.toml"
    faults.write_text("# what if the GNSS had jumped 15 m east for 15 s through the takeoff\n"
                      "[[fault]]\ntype = \"gnss.step\"\nstart_s = 70.0\nend_s = 85.0\n"
                      "offset_inN_m = [0.0, 15.0, 0.0]\n")
    s, page, _ = _analyze(tmp_path, cut171, "--faults", str(faults), "--no-ekf")
    f = s["faults"]
    assert f["faults"] == ["GnssStep"] and f["t0_s"] == pytest.approx(11.46)
    faulted, clean = f["measurements_faulted"]["gnss"], f["measurements_unfaulted"]["gnss"]
    # about 73 fixes were moved (15 s at 4.9 Hz, log time 81.5-96.5 s); the gate rejected them
    assert clean["rejected"].get("innovation_gate", 0) == 0
    assert 65 <= faulted["rejected"]["innovation_gate"] <= 85
    assert faulted["fused"] + faulted["rejected"]["innovation_gate"] == clean["fused"]
    # so the estimate stayed near the unfaulted run (far from the 15 m step)
    d = f["faulted_minus_unfaulted"]["horizontal_m"]
    assert d["max"] < 2.0 and d["median"] < 0.1
    assert 'id="faults"' in page and "GnssStep" in page
    assert f"<td>{faulted['fused']}</td>" in page


# --- damaged, sparse and incomplete logs -----------------------------------------------------
@needs_logs
def test_truncated_log_gives_a_partial_analysis_with_a_warning(tmp_path, capsys):
    cut = tmp_path / "cut.bin"
    cut.write_bytes(LOG171.read_bytes()[:800_001])  # ends inside a record, ~77 s in
    s, page, _ = _analyze(tmp_path, cut, "--no-ekf")
    err = capsys.readouterr().err
    assert "warning" in err and "truncated" in err and "Traceback" not in err
    assert s["partial"] is True and "partial analysis" in page
    assert 60.0 < s["duration_s"] < 70.0  # IMU from 11.5 s to ~77 s
    a = s["agreement"]["ours (graph) - EKF1"]["window"]
    assert a["horizontal_m"]["n"] > 150 and a["horizontal_m"]["max"] < BOUND_171["horizontal_m"]["max"]


@needs_logs
def test_integrity_monitor_excludes_the_stepped_gnss_and_the_report_shows_it(tmp_path, cut171):
    from mcap.reader import make_reader

    from runwaynav.report import fmt

    faults = tmp_path / "step.toml"
    faults.write_text("[[fault]]\ntype = \"gnss.step\"\nstart_s = 70.0\nend_s = 85.0\n"
                      "offset_inN_m = [0.0, 15.0, 0.0]\n")
    s, page, out = _analyze(tmp_path, cut171, "--faults", str(faults), "--no-ekf", "--integrity")
    i = s["integrity"]
    # only the sensors the log has get a sub-solution
    assert any("monitored sensors (those in the log) gnss, baro" in n for n in s["notes"])
    # the step starts at 81.5 s: GNSS is detected and excluded within a second
    exc = [e for e in i["events"] if e["kind"] == "sensor_excluded"]
    assert exc and exc[0]["sensor"] == "gnss" and 81.4 < exc[0]["t_s"] < 82.5
    assert s["faults"]["excluded"][0] == "gnss"
    assert s["faults"]["measurements_faulted"]["gnss"]["rejected"]["integrity_excluded"] > 50
    assert i["hal_m"] == 40.0 and i["statuses"] > 500
    with open(out / "result.mcap", "rb") as f:
        counts = make_reader(f).get_summary()
    topics = {counts.channels[k].topic: n for k, n in counts.statistics.channel_message_counts.items()}
    assert topics["/integrity/status"] == i["statuses"]
    assert topics["/integrity/events"] == len(i["events"])
    sec = page.split('id="integrity"', 1)[1].split("<h2", 1)[0]
    for label, value in (("HPL median, m", i["hpl_m"]["median"]), ("VPL max, m", i["vpl_m"]["max"]),
                         ("epochs in alert", i["alerts"])):
        assert f'<td class="l">{label}</td><td>{fmt(value)}</td>' in sec
    assert "sensor_excluded" in sec and "data:image/png;base64," in sec


@needs_logs
def test_sparse_imu_and_no_fix_are_reported_not_used(tmp_path):
    s, page, _ = _analyze(tmp_path, FSBATT)  # RAW_IMU at 1.25 Hz, on the bench with no GPS fix
    assert s["propagation"] is False and not s["measurements"]
    assert any("too slow to propagate" in w for w in s["warnings"])
    assert any("no positions to analyse" in w for w in s["warnings"])
    assert "too slow to propagate" in page and s["streams"]["RAW_IMU"]["rate_hz"] < 2


@needs_logs
def test_log_without_imu_falls_back_to_gnss_against_the_autopilot(tmp_path):
    s, page, out = _analyze(tmp_path, PLANE)  # no IMU logged; GPS/GPA and POS at ~5/21 Hz
    assert s["propagation"] is False and not (out / "result.mcap").exists()
    assert any("no IMU samples" in w for w in s["warnings"])
    a = s["agreement"]["GNSS - POS"]["window"]
    # on the ground, the autopilot's position against its own GNSS (ellipsoidal through Und)
    assert a["horizontal_m"]["n"] > 800 and a["horizontal_m"]["p95"] < 1.0


def test_bad_fault_file_is_a_config_error_not_a_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[[fault]]\ntype = \"gnss.nonsense\"\n")
    log = tmp_path / "x.bin"
    log.write_bytes(b"\xa3\x95\x80" + b"\x00" * 100)
    assert main(["analyze", str(log), "--out", str(tmp_path / "o"), "--faults", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "fault[0].type" in err and "Traceback" not in err
    assert main(["analyze", str(log), "--out", str(tmp_path / "o"), "--faults", "no-such"]) == 2
    assert "gnss-loss" in capsys.readouterr().err  # the built-ins are listed


def test_builtin_fault_scenarios_give_their_fault_tables():
    from runwaynav.commands.analyze import _load_faults

    (loss,) = _load_faults("gnss-loss")  # a simulation scenario: only its [[fault]] is used
    assert type(loss).__name__ == "Outage" and loss.sensor == "gnss"
    assert loss.window.from_distance_m == 600.0


# --- replay --runway -------------------------------------------------------------------------
@needs_logs
def test_replay_runway_option_chooses_the_local_frame(tmp_path, capsys):
    # log171 flown against a runway 17,000 km away: every fix is absurd in that frame, so the
    # filter never starts (a site runway would have fused them all)
    js = tmp_path / "r.json"
    cut = tmp_path / "cut.bin"
    cut.write_bytes(LOG171.read_bytes()[:700_000])  # 60 s: the first fixes are at 45 s
    assert main(["replay", str(cut), "--out", str(tmp_path / "r.mcap"), "--json", str(js),
                 "--runway", "septfonds"]) == 0
    out = capsys.readouterr().out
    assert "runway 'septfonds' given" in out
    gnss = json.loads(js.read_text())["measurements"]["gnss"]
    assert gnss["fused"] == 0 and gnss["rejected"]


# --- the comparison itself --------------------------------------------------------------------
def test_differences_interpolate_only_inside_the_estimate_and_across_short_gaps():
    from runwaynav.commands.analyze import Track, differences

    t = np.array([0.0, 0.1, 0.2, 0.3, 2.0, 2.1])  # a 1.7 s gap: no interpolation across it
    est = Track("est", t, np.column_stack([t, np.zeros(6), -t]))
    ref_t = np.array([-1.0, 0.05, 0.25, 1.0, 2.05, 3.0])
    ref = Track("ref", ref_t, np.column_stack([ref_t + 3.0, 4.0 * np.ones(6), -ref_t]))
    d = differences(est, ref)
    assert np.allclose(d.t_s, [0.05, 0.25, 2.05])
    assert np.allclose(d.horizontal_m, 5.0) and np.allclose(d.vertical_m, 0.0)
    assert not any(math.isnan(x) for x in d.horizontal_m)


def test_gnss_latency_moves_only_fixes_without_a_capture_time_of_their_own():
    from datasets.records import GnssFix, ImuSample
    from runwaynav.commands.replay import shift_gnss_capture

    def fix(t_ns, arrival_ns):
        return GnssFix(t_ns=t_ns, arrival_t_ns=arrival_ns, lat_deg=45.0, lon_deg=1.0,
                       height_m=100.0, v_inN_mps=np.zeros(3), h_acc_m=1.0, v_acc_m=1.5,
                       vel_acc_mps=0.1)

    imu = ImuSample(5, np.zeros(3), np.zeros(3))
    logged, simulated = fix(1_000_000_000, 1_000_000_000), fix(880_000_000, 1_000_000_000)
    out, moved = shift_gnss_capture([imu, logged, simulated], 200.0)
    assert moved == 1 and out[0] is imu and out[2] is simulated
    assert out[1].t_ns == 800_000_000 and out[1].arrival_t_ns == 1_000_000_000


@needs_logs
def test_replay_integrity_needs_the_graph_estimator(tmp_path, capsys):
    cut = tmp_path / "cut.bin"
    cut.write_bytes(LOG171.read_bytes()[:300_000])
    assert main(["replay", str(cut), "--out", str(tmp_path / "r.mcap"), "--integrity",
                 "--estimator", "ekf"]) == 2
    err = capsys.readouterr().err
    assert "--integrity" in err and "not with --estimator ekf" in err and "Traceback" not in err


def test_a_small_uavs_log_raises_the_imu_monitors_rate_bound_unless_configured():
    from dataclasses import replace

    from fusion.options import FusionOptions, ImuMonitorOptions
    from runwaynav.commands.replay import options_for_log

    base = FusionOptions()
    opts, notes = options_for_log(base, {"imu_grade": "consumer"})
    assert opts.imu_monitor.max_rate_radps == base.imu_monitor.gyro_range_radps
    assert any("IMU monitor" in n for n in notes)
    opts, _ = options_for_log(base, {})  # a simulation / unknown IMU: the approach class
    assert opts.imu_monitor.max_rate_radps == ImuMonitorOptions.max_rate_radps
    mine = replace(base, imu_monitor=replace(base.imu_monitor, max_rate_radps=8.0))
    opts, _ = options_for_log(mine, {"imu_grade": "consumer"})
    assert opts.imu_monitor.max_rate_radps == 8.0


# --- the GNSS receiver's consistency test on real GNSS ------------------------------------------
@needs_logs
def test_gnss_consistency_test_rejects_no_real_gnss_on_log171():
    """The limit of ``fusion.factors.gnss.GnssReceiverMonitor`` (``gnss_mean_shift_limit``)
    is calibrated on this log: its GNSS velocity innovations are correlated (lag-1
    autocorrelation 0.74 / 0.77 / 0.86 N/E/D in the comparison window) and at take-off and in
    manoeuvres outlast the white-noise limit of the ILS beams' test (4.5) by far. The log has
    neither vision nor ILS, so the filter does not run the test at all (it needs an aid
    independent of the receiver and the IMU); the innovations it gives are replayed through
    the monitor as if it did."""
    from fusion.factors.gnss import GnssReceiverMonitor
    from fusion.factors.ils import MEAN_SHIFT_LIMIT
    from fusion.options import FusionOptions
    from fusion.outputs import AidStatus
    from runwaynav.commands import replay
    from runwaynav.rig import rig_for_log

    log = replay.load_log(LOG171)
    options, _ = replay.options_for_log(FusionOptions(), log.metadata, profile=True)
    rig = rig_for_log(log.metadata, log.records)
    filt = replay.make_filter("graph", options, rig.runway, log.metadata, rig.cameras)
    run = replay.run_filter(filt, replay.filter_inputs(log.records))
    gnss = [o for o in run.outputs
            if isinstance(o, AidStatus) and o.sensor in ("gnss", "gnss_velocity")]
    assert len(gnss) > 2000 and not any(o.reason == "inconsistent" for o in gnss)
    # the comparison window of the agreement test: from the first estimate to the tumble (239.2 s)
    t_end = 239.16e9
    vel = [o for o in gnss if o.sensor == "gnss_velocity" and o.innovation.size and o.t_ns < t_end]
    assert len(vel) > 900

    def rejected(limit: float) -> int:
        mon = GnssReceiverMonitor(limit, options.gnss_consistency_window)
        return sum(mon.velocity(o.innovation, o.innovation_cov)[0] for o in vel)

    assert rejected(options.gnss_mean_shift_limit) == 0
    assert rejected(MEAN_SHIFT_LIMIT) > 100  # the white limit: 137 attempts (27 s) rejected
