"""Fault scenarios, campaigns, metrics, plots and the ``experiment`` command."""
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from datasets.errors import ConfigError, RunwaynavError
from datasets.scenario import load_scenario
from datasets.simulator import simulate
from faults import FAULT_TYPES, Window, context_for_simulation
from faults import metrics as fm
from faults import models
from faults.experiment import (TIMING_COLUMNS, Campaign, RunSpec, execute, load_campaign,
                               run_campaign, run_one, write_results)
from faults.scenario import builtin_names, load_fault_scenario, set_key
from runwaynav.cli import main as cli

# a very short approach (450 m to 250 m, ~7 s) with a large GNSS step at 350 m
SHORT = """
name = "short-step"
base = "septfonds-wide"
[approach]
start_distance_m = 450.0
end_distance_m = 250.0
[[fault]]
type = "gnss.step"
from_distance_m = 350.0
offset_inN_m = [0.0, 30.0, 0.0]
"""
NOMINAL_SHORT = """
name = "short-nominal"
base = "septfonds-wide"
[approach]
start_distance_m = 450.0
end_distance_m = 250.0
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A campaign of 4 very short runs: 2 scenarios x 2 seeds."""
    d = tmp_path_factory.mktemp("tiny")
    (d / "step.toml").write_text(SHORT)
    (d / "nominal.toml").write_text(NOMINAL_SHORT)
    (d / "campaign.toml").write_text('name = "tiny"\nscenarios = ["nominal.toml", "step.toml"]\n'
                                     "seeds = [3, 4]\n")
    return d


@pytest.fixture(scope="module")
def cli_run(tiny):
    """The tiny campaign through the command line, 2 local worker processes."""
    out = tiny / "out-pool"
    code = cli(["experiment", str(tiny / "campaign.toml"), "--out", str(out), "--workers", "2"])
    return code, out


# --- fault scenario files ------------------------------------------------------------------------
def test_builtin_scenarios_load_and_cover_every_fault_type():
    names = builtin_names("scenario")
    seen = set()
    for n in names:
        fs = load_fault_scenario(n)
        assert fs.name == n and fs.scenario.start_distance_m <= 1000.0  # campaigns stay cheap
        seen |= {f.NAME for f in fs.faults}
    assert seen == set(FAULT_TYPES)
    # the seed's cases: GNSS and SBAS failure during the approach, ILS failure
    gnss = load_fault_scenario("gnss-loss").faults
    assert [(type(f), f.sensor, f.window.from_distance_m) for f in gnss] == [(models.Outage, "gnss", 600.0)]
    assert isinstance(load_fault_scenario("sbas-loss").faults[0], models.SbasLoss)
    ils = load_fault_scenario("ils-loss").faults
    assert ils[0].sensor == "ils" and load_fault_scenario("nominal").faults == ()


def test_fault_scenario_merges_base_and_keeps_datasets_ignorant(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(SHORT + "[fusion]\nlag_s = 3.0\n[fusion.gnss]\ngate_sigma = 7.0\n"
                 '[integrity]\noperation = "gls-cat-i"\n')
    fs = load_fault_scenario(f)
    base = load_scenario("septfonds-wide")
    sc = fs.scenario
    assert (sc.start_distance_m, sc.end_distance_m) == (450.0, 250.0)
    assert sc.cameras[0].camera.name == base.cameras[0].camera.name  # from the base
    assert sc.wind_inN_mps == base.wind_inN_mps and sc.source == str(f)
    assert fs.fusion.lag_s == 3.0 and fs.fusion.gnss.gate_sigma == 7.0
    assert fs.integrity.limits_m == (40.0, 10.0)
    assert isinstance(fs.faults[0], models.GnssStep)
    # the simulation layer still refuses fault tables: faults stay out of datasets/
    plain = tmp_path / "plain.toml"
    plain.write_text(NOMINAL_SHORT.replace('base = "septfonds-wide"\n', "")
                     + '[[fault]]\ntype = "gnss.step"\n')
    with pytest.raises(ConfigError) as exc:
        load_scenario(plain)
    assert exc.value.key == "fault" and exc.value.reason == "unknown key"


def test_relative_references_resolve_from_the_file(tmp_path):
    sub = tmp_path / "models"
    sub.mkdir()
    k50 = (Path(__file__).parents[1] / "datasets/builtin/aircraft/k50.toml").read_text()
    (sub / "plane.toml").write_text(k50.replace("approach_airspeed_mps = 27.0",
                                                "approach_airspeed_mps = 31.0"))
    text = SHORT.replace("[approach]", '[approach]\naircraft = "models/plane.toml"')
    (tmp_path / "s.toml").write_text(text)
    fs = load_fault_scenario(tmp_path / "s.toml")
    assert fs.scenario.airspeed_mps == 31.0


@pytest.mark.parametrize("extra, key", [
    ("[fusion]\nlag_s = -1.0\n", "fusion.lag_s"),
    ("[fusion]\nnot_an_option = 1\n", "fusion.not_an_option"),
    ('[integrity]\noperation = "cat-iii"\n', "integrity.operation"),
    ("[wind]\nnorth_mps = 500.0\n", "wind.north_mps"),
    ('[[fault]]\ntype = "gnss.warp"\n', "fault[1].type"),
    ("integrity = 3\n", "integrity"),
])
def test_bad_fault_scenarios_name_file_and_key(tmp_path, extra, key):
    f = tmp_path / "bad.toml"
    f.write_text(extra + SHORT if extra.startswith("integrity =") else SHORT + extra)
    with pytest.raises(ConfigError) as exc:
        load_fault_scenario(f)
    assert str(f) in str(exc.value) and key in str(exc.value)
    assert "runwaynav-" not in str(exc.value)  # the temporary file never shows


def test_unknown_scenario_lists_builtins():
    with pytest.raises(ConfigError, match="gnss-loss"):
        load_fault_scenario("no-such-scenario")


def test_overrides_reach_every_part(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(SHORT)
    fs = load_fault_scenario(f, {"fault[0].offset_inN_m": [1.0, 2.0, 3.0],
                                 "approach.lateral_offset_m": 7.0, "fusion.lag_s": 4.0})
    assert fs.faults[0].offset_inN_m == (1.0, 2.0, 3.0)
    assert fs.scenario.lateral_offset_m == 7.0 and fs.fusion.lag_s == 4.0
    for bad in ("fault[3].seed", "approach..x", "gnss.outage[0].from_distance_m"):
        with pytest.raises(ConfigError, match="s.toml"):
            load_fault_scenario(f, {bad: 1.0})


@given(st.dictionaries(st.sampled_from(["a", "b", "c"]),
                       st.dictionaries(st.sampled_from(["x", "y"]), st.integers(), max_size=2),
                       max_size=3),
       st.sampled_from(["a", "b", "d"]), st.sampled_from(["x", "z"]), st.integers())
def test_set_key_sets_only_that_key(table, top, leaf, value):
    import copy
    before = copy.deepcopy(table)
    if isinstance(table.get(top), dict) or top not in table:
        set_key("t.toml", table, f"{top}.{leaf}", value)
        assert table[top][leaf] == value
        for k in before:
            if k != top:
                assert table[k] == before[k]
        for k, v in before.get(top, {}).items():
            if k != leaf:
                assert table[top][k] == v


# --- campaigns -----------------------------------------------------------------------------------
def test_builtin_campaigns(tmp_path):
    assert {"nominal", "gnss-failure"} <= set(builtin_names("campaign"))
    nominal = load_campaign("nominal")
    assert len(nominal.runs()) >= 200 and {r.scenario for r in nominal.runs()} == {"nominal"}
    gnss = load_campaign("gnss-failure")
    runs = gnss.runs()
    assert len(runs) == len(gnss.scenarios) * 2 * len(gnss.seeds)
    assert {r.scenario for r in runs} >= {"gnss-loss", "sbas-loss"}
    # issue 6's exclusion target: step, horizontal and vertical ramp, two onsets, 10 seeds
    ramps = load_campaign("gnss-ramp-step").runs()
    assert len(ramps) == 60 and {r.scenario for r in ramps} == {"gnss-step", "gnss-ramp",
                                                                 "gnss-ramp-vertical"}
    down = load_fault_scenario("gnss-ramp-vertical").faults[0]
    assert isinstance(down, models.GnssRamp) and down.rate_inN_mps == (0.0, 0.0, 0.5)


def test_campaign_expansion_order_and_sweeps(tmp_path):
    (tmp_path / "s.toml").write_text(SHORT)
    (tmp_path / "c.toml").write_text(
        'scenarios = ["s.toml", "nominal"]\nseeds = { first = 5, count = 3 }\n'
        '[[sweep]]\nkey = "fault[0].from_distance_m"\nvalues = [400.0, 300.0]\n'
        '[[sweep]]\nkey = "approach.lateral_offset_m"\nvalues = [0.0, 10.0]\n')
    with pytest.raises(ConfigError) as exc:  # 'nominal' has no fault[0] to sweep
        load_campaign(tmp_path / "c.toml")
    assert "scenarios[1]" in str(exc.value) and "c.toml" in str(exc.value)
    (tmp_path / "c.toml").write_text(
        'scenarios = ["s.toml"]\nseeds = { first = 5, count = 3 }\n'
        '[[sweep]]\nkey = "fault[0].from_distance_m"\nvalues = [400.0, 300.0]\n'
        '[[sweep]]\nkey = "approach.lateral_offset_m"\nvalues = [0.0, 10.0]\n')
    runs = load_campaign(tmp_path / "c.toml").runs()
    assert len(runs) == 2 * 2 * 3 and [r.index for r in runs] == list(range(12))
    assert [r.seed for r in runs[:3]] == [5, 6, 7]
    assert runs[3].sweep == (("fault[0].from_distance_m", 400.0), ("approach.lateral_offset_m", 10.0))
    assert Path(runs[0].scenario_ref).is_absolute()


@pytest.mark.parametrize("body, key", [
    ('scenarios = []\n', "scenarios"),
    ('scenarios = ["nominal"]\nseeds = [1, 1]\n', "seeds"),
    ('scenarios = ["nominal"]\nseeds = { count = 0 }\n', "seeds"),
    ('scenarios = ["nominal"]\nseeds = []\n', "seeds"),
    ('scenarios = ["nominal"]\nworkers = 3\n', "workers"),
    ('scenarios = ["nope"]\n', "scenarios[0]"),
    ('scenarios = ["nominal"]\n[[sweep]]\nkey = "seed"\nvalues = [1]\n', "sweep[0].key"),
    ('scenarios = ["nominal"]\n[[sweep]]\nkey = "wind.north_mps"\nvalues = [999.0]\n', "scenarios[0]"),
])
def test_bad_campaigns_name_the_key(tmp_path, body, key):
    f = tmp_path / "c.toml"
    f.write_text(body)
    with pytest.raises(ConfigError) as exc:
        load_campaign(f)
    assert str(f) in str(exc.value) and key in str(exc.value)


# --- metrics ---------------------------------------------------------------------------------------
def _epochs(err_h, hpl, alert=None, available=None, hal=40.0):
    n = len(err_h)
    z = np.zeros(n)
    return fm.Epochs(np.arange(n, dtype=np.int64) * 100_000_000, np.asarray(err_h, float), z,
                     np.asarray(hpl, float), np.full(n, 5.0), np.full(n, hal), np.full(n, 35.0),
                     np.ones(n, bool) if available is None else np.asarray(available),
                     np.zeros(n, bool) if alert is None else np.asarray(alert))


def _metrics(epochs, events=(), onset_ns=None):
    return fm.run_metrics(np.zeros(0), np.zeros((0, 6)), np.zeros((0, 3)), epochs, list(events),
                          onset_ns, 0)[0]


def test_hmi_is_error_above_the_protection_level_without_alert():
    row = _metrics(_epochs([1.0, 12.0, 50.0, 12.0], [10.0, 10.0, 10.0, 10.0],
                           alert=[False, False, False, True]))
    assert row["hmi_h_epochs"] == 2 and row["hmi_epochs"] == 2 and row["hmi_al_epochs"] == 1
    assert row["hmi"] and row["max_ratio_h"] == pytest.approx(5.0)
    assert (row["stanford_h_nominal"], row["stanford_h_mi"], row["stanford_h_hmi"],
            row["stanford_h_alerted"]) == (1, 1, 1, 1)
    assert row["availability"] == pytest.approx(0.75)
    clean = _metrics(_epochs([1.0, 2.0], [10.0, 10.0]))
    assert not clean["hmi"] and clean["hmi_epochs"] == 0 and clean["availability"] == 1.0


@given(st.lists(st.tuples(st.floats(0, 100), st.one_of(st.floats(0, 100), st.just(math.nan)),
                          st.booleans()), min_size=1, max_size=60))
def test_stanford_regions_partition_the_epochs(samples):
    e = np.array([s[0] for s in samples])
    pl = np.array([s[1] for s in samples])
    alert = np.array([s[2] for s in samples])
    reg = fm.regions(e, pl, np.full(len(e), 40.0), alert)
    assert np.bincount(reg, minlength=len(fm.REGIONS)).sum() == len(e)
    assert np.all(reg[alert] == fm.REGIONS.index("alerted"))
    assert np.all(reg[~alert & np.isnan(pl)] == fm.REGIONS.index("unavailable"))
    hist = fm.dense_histogram(fm.stanford_histogram(e, pl))
    assert hist.sum() == len(e)  # NaN protection levels land in the top row, not nowhere
    assert hist[:, -1].sum() >= np.sum(np.isnan(pl) | (pl >= fm.STANFORD_EDGES_M[-2]))


def test_alarms_before_the_onset_are_false_and_times_count_from_it():
    s = 1_000_000_000
    events = [fm.Event(2 * s, "alert"), fm.Event(3 * s, "fault_detected", "gnss"),
              fm.Event(11 * s, "fault_detected", "gnss"), fm.Event(12 * s, "sensor_excluded", "gnss"),
              fm.Event(14 * s, "alert")]
    row = _metrics(_epochs([1.0], [5.0]), events, onset_ns=10 * s)
    assert row["false_alarms"] == 1 and row["false_detections"] == 1 and row["alerts"] == 2
    assert row["time_to_detect_s"] == pytest.approx(1.0)
    assert row["time_to_exclude_s"] == pytest.approx(2.0)
    assert row["time_to_alert_s"] == pytest.approx(4.0)
    assert row["detected"] and not row["missed_detection"] and row["excluded_sensors"] == "gnss"
    nominal = _metrics(_epochs([1.0], [5.0]), events[:2])
    assert nominal["false_alarms"] == 1 and not nominal["missed_detection"]
    missed = _metrics(_epochs([1.0], [5.0]), events[:2], onset_ns=10 * s)
    assert missed["missed_detection"] and missed["time_to_detect_s"] is None
    wrong = fm.run_metrics(np.zeros(0), np.zeros((0, 6)), np.zeros((0, 3)), _epochs([1.0], [5.0]),
                           events + [fm.Event(13 * s, "sensor_excluded", "vision")], 10 * s, 0,
                           faulted=("gnss",))[0]
    assert wrong["wrong_exclusions"] == 1 and not wrong["pre_excluded"]
    early = [fm.Event(3 * s, "sensor_excluded", "gnss")]
    pre = fm.run_metrics(np.zeros(0), np.zeros((0, 6)), np.zeros((0, 3)), _epochs([1.0], [5.0]),
                         early, 10 * s, 0, faulted=("gnss",))[0]
    assert pre["pre_excluded"] and not pre["missed_detection"] and not pre["detected"]
    lost = fm.run_metrics(np.zeros(0), np.zeros((0, 6)), np.zeros((0, 3)), _epochs([1.0], [5.0]),
                          [], 10 * s, 0, faulted=("gnss",), loss_only=True)[0]
    assert lost["loss_only"] and not lost["missed_detection"]
    assert fm.is_loss_fault(models.Outage()) and fm.is_loss_fault(models.IlsLoss(flagged=True))
    assert not fm.is_loss_fault(models.IlsLoss(flagged=False))
    assert not fm.is_loss_fault(models.GnssStep())
    assert fm.faulted_sensors([models.Outage(sensor="camera"), models.GnssStep()]) == ("gnss", "vision")
    assert fm.faulted_sensors([models.Outage(sensor="imu")]) == ()


@given(st.lists(st.lists(st.floats(-50, 50), min_size=0, max_size=20), min_size=1, max_size=6))
def test_pooled_bins_equal_the_statistics_of_all_samples(runs):
    rows = []
    for xs in runs:
        dist = np.full(len(xs), 150.0)
        err = np.zeros((len(xs), 6))
        err[:, 1] = xs
        rows.append(fm.bin_columns(dist, err))
    pooled = fm.pool_bins(rows)[1]  # the 100-200 m bin
    allx = np.array([x for xs in runs for x in xs])
    assert pooled["samples"] == len(allx)
    if len(allx):
        assert pooled["lateral_m"]["bias"] == pytest.approx(allx.mean(), abs=1e-9)
        assert pooled["lateral_m"]["std"] == pytest.approx(allx.std(), abs=1e-6)
    else:
        assert pooled["lateral_m"] == {"bias": None, "std": None}


def test_onset_from_the_window_against_the_simulated_distances():
    from dataclasses import replace
    res = simulate(replace(load_scenario("septfonds-wide"), start_distance_m=500.0, end_distance_m=300.0))
    ctx = context_for_simulation(res)
    step = models.GnssStep(window=Window(from_distance_m=400.0))
    onset = fm.fault_onset_ns(res.records, [step], ctx)
    fixes = sorted((r for r in res.records if isinstance(r, models.GnssFix)), key=lambda r: r.t_ns)
    first = next(f for f in fixes if ctx.distance_of(f.t_ns) <= 400.0)
    assert onset == first.t_ns and 395.0 < ctx.distance_of(onset) <= 400.0
    later = models.BaroStep(window=Window(start_s=3.0))
    baro = min(r.t_ns for r in res.records
               if isinstance(r, models.BaroSample) and r.t_ns >= ctx.t0_ns + 3 * 10**9)
    assert fm.fault_onset_ns(res.records, [step, later], ctx) == min(onset, baro)
    assert fm.fault_onset_ns(res.records, [], ctx) is None


# --- the worker, the executors and the command -------------------------------------------------------
def test_a_failing_run_is_a_row_and_the_campaign_goes_on(tiny):
    bad = RunSpec(0, "missing", str(tiny / "missing.toml"), 1)
    row = run_one(bad).row
    assert "ConfigError" in row["error"] and row["cpu_s"] >= 0
    results = execute([bad, RunSpec(1, "step", str(tiny / "step.toml"), 3)], workers=1)
    assert [r.row["run"] for r in results] == [0, 1]
    assert results[0].row["error"] and results[1].row["error"] == ""
    assert results[1].row["faulted"] and results[1].row["epochs"] > 0


def test_experiment_command_writes_table_summary_and_plots(cli_run):
    code, out = cli_run
    assert code == 0
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert [r["scenario"] for r in rows] == ["nominal.toml"] * 2 + ["step.toml"] * 2
    assert [int(r["seed"]) for r in rows] == [3, 4, 3, 4] and all(r["error"] == "" for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["campaign"]["runs"] == 4
    step = summary["groups"]["step.toml"]
    assert step["faulted_approaches"] == 2 and summary["groups"]["nominal.toml"]["faulted_approaches"] == 0
    assert step["approaches"] == 2 and len(step["bins"]) == 6
    # every faulted run is detected, pre-excluded (a false detection took GNSS out before the
    # onset) or missed, exactly one of them; the 30 m GNSS step is never missed
    for r in rows[2:]:
        assert r["faulted_sensors"] == "gnss"
        assert [r["detected"], r["pre_excluded"], r["missed_detection"]].count("true") == 1
        assert r["missed_detection"] == "false"
        if r["detected"] == "true":
            assert 0.0 <= float(r["time_to_detect_s"]) < 5.0 and r["excluded_sensors"] == "gnss"
    assert step["missed_detections"] == 0
    pngs = {p.name for p in (out / "plots").glob("*.png")}
    assert {"time_to_alert.png", "detection_time.png", "errors_step.toml.png",
            "stanford_step.toml_h.png", "stanford_step.toml_v.png"} <= pngs
    assert all((out / "plots" / p).stat().st_size > 5000 for p in pngs)
    npz = np.load(out / "stanford.npz")
    total = sum(npz[f"group{k}_h"].sum() for k in range(len(npz["groups"])))
    assert total == sum(int(r["epochs"]) for r in rows)


def _table(path):
    rows = list(csv.DictReader(path.open()))
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def test_dask_cluster_gives_the_process_pool_table(tiny, cli_run):
    distributed = pytest.importorskip("distributed")
    _, pool_out = cli_run
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, host="127.0.0.1") as cluster:
        out = tiny / "out-dask"
        code = cli(["experiment", str(tiny / "campaign.toml"), "--out", str(out), "--dask",
                    cluster.scheduler_address, "--no-plots"])
    assert code == 0
    assert _table(out / "runs.csv") == _table(pool_out / "runs.csv")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["campaign"]["executor"].startswith("dask tcp://127.0.0.1")


def test_command_errors_are_one_line(tiny, capsys):
    assert cli(["experiment", "no-such-campaign", "--out", str(tiny / "x")]) == 2
    assert "no-such-campaign" in capsys.readouterr().err
    assert cli(["experiment", "nominal", "--out", str(tiny / "x"), "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        assert cli(["experiment", "nominal", "--out", str(tiny / "x"), "--format", "parquet"]) == 2
        assert "pyarrow" in capsys.readouterr().err
    assert not (tiny / "x").exists()  # nothing ran, nothing written


def test_unreachable_dask_scheduler_is_a_clear_error(tiny):
    pytest.importorskip("distributed")
    campaign = load_campaign(tiny / "campaign.toml")
    with pytest.raises(RunwaynavError, match="cannot connect to the Dask scheduler"):
        run_campaign(campaign, dask_address="tcp://127.0.0.1:9", dask_timeout_s=1.0, limit=1)


def test_write_results_from_a_campaign_without_integrity_epochs(tmp_path):
    """A campaign whose every run failed still writes a table, a summary and plots."""
    campaign = Campaign("empty", "", "test", (("missing", str(tmp_path / "missing.toml")),), (1, 2))
    result = run_campaign(campaign, workers=1)
    written = write_results(result, tmp_path / "out")
    rows = list(csv.DictReader(written["table"].open()))
    assert len(rows) == 2 and all("ConfigError" in r["error"] for r in rows)
    summary = json.loads(written["summary"].read_text())
    assert summary["groups"]["missing"]["failed"] == 2
    assert summary["groups"]["missing"]["approaches"] == 0
    assert (tmp_path / "out" / "plots" / "stanford_missing_h.png").is_file()


@given(st.integers(0, 2**32 - 1), st.integers(1, 40))
def test_vectorised_errors_equal_fusion_evaluation(seed, n):
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from datasets.frames import R_from_euler
    from fusion import evaluation
    rng = np.random.default_rng(seed)

    def quat(R):
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        return np.array([w, x, y, z])

    truth, est = {}, []
    for k in range(n):
        yaw = rng.uniform(-np.pi, np.pi)  # yaw errors across the +-180 deg wrap included
        R_t = R_from_euler(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), yaw)
        R_e = R_from_euler(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), yaw + rng.normal(0, 0.3))
        p = rng.uniform(-2000, 100, 3)
        truth[k * 5] = SimpleNamespace(t_ns=k * 5, p_BinN_m=p, q_BtoN_wxyz=quat(R_t))
        est.append(SimpleNamespace(t_ns=k * 5 + (1 if k % 7 == 3 else 0),  # some without truth
                                   p_BinN_m=p + rng.normal(0, 5, 3), q_BtoN_wxyz=quat(R_e)))
    R_NtoR = R_from_euler(0.0, 0.0, rng.uniform(-np.pi, np.pi)).T
    dist, err = evaluation.errors(est, truth, R_NtoR)
    fast = fm.state_errors(est, truth, R_NtoR)
    np.testing.assert_allclose(fast.distance_m, dist, atol=1e-9)
    np.testing.assert_allclose(fast.err, err, atol=1e-7)
    kept = [e for e in est if e.t_ns in truth]
    np.testing.assert_allclose(fast.dp_N_m, [e.p_BinN_m - truth[e.t_ns].p_BinN_m for e in kept])
