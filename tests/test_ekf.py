"""EKF baseline: exact on a noiseless run, consistent (NEES) on noisy runs, delay compensation,
gates, arrival-order independence, typed rejections."""
from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np
import pytest
from scipy import stats

from datasets.frames import R_from_quat_wxyz, so3_log
from datasets.records import BaroSample, GnssFix, ImuSample, VisionFix
from datasets.scenario import load_scenario
from datasets.simulator import simulate
from fusion.ekf import EkfFilter, EkfOptions, EkfState
from fusion.options import FusionOptions, VisionCoupling
from fusion.outputs import AidStatus, FilterEvent, Reason, SmoothedState, StateEstimate

NS = 1_000_000_000


def _scenario(noise: bool):
    return dataclasses.replace(load_scenario("septfonds-wide"), noise=noise, start_distance_m=400)


@pytest.fixture(scope="module")
def noiseless():
    return simulate(_scenario(False))


@pytest.fixture(scope="module")
def noisy():
    return simulate(_scenario(True), seed=1)


def _filter(sim, options: EkfOptions | None = None, initial: EkfState | None = None) -> EkfFilter:
    sc = sim.scenario
    return EkfFilter(options or EkfOptions(), sc.runway, sim.metadata,
                     cameras=[c.camera for c in sc.cameras], initial=initial)


def _truth_start(sim) -> EkfState:
    t = sim.truth[0]
    P = np.diag([1e-4] * 3 + [1.0] * 3 + [0.1] * 3 + [0.05 ** 2] * 3 + [0.002 ** 2] * 3 + [25.0])
    return EkfState(t.t_ns, R_from_quat_wxyz(t.q_BtoN_wxyz), t.p_BinN_m.copy(),
                    t.v_BinN_mps.copy(), np.zeros(3), np.zeros(3), 0.0, P)


def _run(f: EkfFilter, records) -> tuple[list[StateEstimate], list[AidStatus], list]:
    est, status, other = [], [], []
    for r in records:
        for o in f.push(r):
            (est if isinstance(o, StateEstimate) else status if isinstance(o, AidStatus)
             else other).append(o)
    return est, status, other


def _errors(sim, est: list[StateEstimate]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    truth = {t.t_ns: t for t in sim.truth}
    pos = np.array([np.linalg.norm(e.p_BinN_m - truth[e.t_ns].p_BinN_m) for e in est])
    att = np.array([np.linalg.norm(so3_log(R_from_quat_wxyz(truth[e.t_ns].q_BtoN_wxyz).T
                                           @ R_from_quat_wxyz(e.q_BtoN_wxyz))) for e in est])
    t = np.array([e.t_ns for e in est], dtype=float) / NS
    return t, pos, np.degrees(att)


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("coupling", list(VisionCoupling), ids=lambda c: c.value)
def test_noiseless_run_from_truth_stays_on_truth(noiseless, coupling):
    opt = EkfOptions(fusion=FusionOptions(vision_coupling=coupling))
    f = _filter(noiseless, opt, initial=_truth_start(noiseless))
    est, status, _ = _run(f, noiseless.records)
    assert len(est) == len(noiseless.of_type(ImuSample))
    _, pos, att = _errors(noiseless, est)
    assert pos.max() < 0.01 and att.max() < 0.01  # 1 cm, 0.01 deg (measured: 3.7e-5 m, 5e-5 deg)
    # every measurement was fused at its capture time with a (near) zero innovation
    assert all(s.fused for s in status)
    counts = Counter(s.sensor for s in status)
    assert counts["gnss"] == len(noiseless.of_type(GnssFix))
    assert counts["vision"] == len(noiseless.of_type(VisionFix))
    assert counts["baro"] == len(noiseless.of_type(BaroSample))
    worst = max(float(np.max(np.abs(s.innovation))) for s in status)
    assert worst < 1e-3  # m, m/s, DDM, rad or px


def test_noiseless_run_initialises_from_vision_and_converges(noiseless):
    est, status, other = _run(_filter(noiseless), noiseless.records)
    events = [o for o in other if isinstance(o, FilterEvent)]
    assert events and "vision fix" in events[0].message
    t, pos, att = _errors(noiseless, est)
    late = t > t[0] + 1.0
    assert pos[late].max() < 0.01 and att[late].max() < 0.01
    # the start came with the first GNSS fix (its velocity): only what arrived before it was lost
    first_gnss_arrival = noiseless.of_type(GnssFix)[0].arrival_t_ns
    before = [s for s in status if s.reason == Reason.BEFORE_INIT.value]
    assert before and all(s.arrival_t_ns < first_gnss_arrival for s in before)
    assert all(s.fused for s in status if s.arrival_t_ns > first_gnss_arrival)


def _nees(sim) -> tuple[np.ndarray, np.ndarray]:
    """(t, NEES of [dtheta, dt, dv]) at every IMU sample of a run with the default filter."""
    truth = {t.t_ns: t for t in sim.truth}
    f = _filter(sim)
    ts, out = [], []
    for r in sim.records:
        f.push(r)
        if isinstance(r, ImuSample) and f.state is not None:
            x, tr = f.state, truth[f.state.t_ns]
            R_true = R_from_quat_wxyz(tr.q_BtoN_wxyz)
            e = np.concatenate([so3_log(x.R_BtoN.T @ R_true),
                                x.R_BtoN.T @ (tr.p_BinN_m - x.p_BinN_m),
                                tr.v_BinN_mps - x.v_BinN_mps])
            ts.append(x.t_ns)
            out.append(float(e @ np.linalg.solve(x.P[:9, :9], e)))
    return np.array(ts), np.array(out)


def test_nees_inside_chi_square_bounds_over_a_monte_carlo_set():
    seeds = (1, 2, 3)
    runs = [_nees(simulate(_scenario(True), seed=s)) for s in seeds]
    n = min(len(r[1]) for r in runs)
    t = runs[0][0][:n]
    nees = np.array([r[1][:n] for r in runs])
    settled = t > t[0] + 2 * NS  # after 2 s of convergence
    m, dof = len(seeds), 9
    lo, hi = stats.chi2.ppf([0.025, 0.975], dof * m) / m
    avg = nees[:, settled].mean(axis=0)  # Monte Carlo average at each time
    inside = np.mean((avg > lo) & (avg < hi))
    assert inside >= 0.9, (inside, avg.mean())  # measured: 0.995 (seeds 1-3), 0.955 (4-6)
    # the time-average of (nearly independent) 1 Hz samples lies in its own two-sided bounds
    sub = nees[:, settled][:, ::200]
    lo_t, hi_t = stats.chi2.ppf([0.005, 0.995], dof * sub.size) / sub.size
    assert lo_t < sub.mean() < hi_t, (sub.mean(), lo_t, hi_t)


@pytest.mark.parametrize("noise", [False, True], ids=["noiseless", "noisy"])
def test_delayed_gnss_fused_at_capture_time_beats_fusing_at_arrival(noiseless, noisy, noise):
    sim = noisy if noise else noiseless
    records = [r for r in sim.records if isinstance(r, (ImuSample, GnssFix, BaroSample))]
    rms = {}
    for compensate in (True, False):
        f = _filter(sim, EkfOptions(delay_compensation=compensate))
        est, status, _ = _run(f, records)
        t, pos, _ = _errors(sim, est)
        late = t > t[0] + 5.0
        rms[compensate] = float(np.sqrt(np.mean(pos[late] ** 2)))
        gnss = [s for s in status if s.sensor == "gnss"]
        assert gnss and all(s.fused for s in gnss)
    latency_s = float(sim.metadata["gnss_latency_ms"]) / 1e3
    assert latency_s == pytest.approx(0.110)
    if noise:  # measured: 1.44 m vs 3.28 m
        assert rms[True] < 0.6 * rms[False]
    else:  # measured: 4e-5 m vs 2.46 m (~ ground speed x 110 ms)
        assert rms[True] < 0.01 and rms[False] > 1.0


def test_innovation_gate_rejects_an_outlier(noisy):
    frame = noisy.scenario.runway.frame
    fixes = noisy.of_type(GnssFix)
    bad = fixes[len(fixes) // 2]
    lat, lon, h = frame.ned_to_geodetic(frame.geodetic_to_ned(bad.lat_deg, bad.lon_deg,
                                                               bad.height_m) + [30.0, 0.0, 0.0])
    outlier = dataclasses.replace(bad, lat_deg=float(lat), lon_deg=float(lon), height_m=float(h))
    records = [outlier if r is bad else r for r in noisy.records]
    _, status, _ = _run(_filter(noisy), records)
    s = [s for s in status if s.sensor == "gnss" and s.t_ns == bad.t_ns]
    assert len(s) == 1 and not s[0].fused and s[0].reason == Reason.GATE.value
    assert s[0].test_ratio > 1.0 and s[0].innovation[0] == pytest.approx(30.0, abs=3.0)
    others = [x for x in status if x.sensor == "gnss" and x.t_ns != bad.t_ns]
    assert np.mean([x.fused for x in others]) > 0.95
    assert all(x.test_ratio <= 1.0 for x in others if x.fused)


def test_arrival_order_within_the_history_does_not_change_the_estimate(noisy):
    """Measurements delivered in a shuffled order (each up to 0.3 s late) give the estimate of
    the in-order run: the replay fuses everything at its capture time, in capture order. (Both
    start from the same state: a start from the first fix to arrive depends on the order.)"""
    rng = np.random.default_rng(3)
    first_6s = [r for r in noisy.records if r.t_ns < 6 * NS]
    imu = [r for r in first_6s if isinstance(r, ImuSample)]
    meas = [r for r in first_6s if not isinstance(r, ImuSample)]
    late = {id(r): r.t_ns + int(rng.uniform(0.0, 0.3) * NS) for r in meas}
    shuffled = sorted(imu + meas, key=lambda r: (late.get(id(r), r.t_ns), isinstance(r, ImuSample)))
    ordered = sorted(imu + meas, key=lambda r: (r.t_ns, not isinstance(r, ImuSample)))
    results = []
    for records in (ordered, shuffled):
        f = _filter(noisy, initial=_truth_start(noisy))
        _run(f, records)
        results.append(f.state)
    a, b = results
    assert a.t_ns == b.t_ns
    assert np.linalg.norm(a.p_BinN_m - b.p_BinN_m) < 1e-3
    assert np.degrees(np.linalg.norm(so3_log(a.R_BtoN.T @ b.R_BtoN))) < 0.01
    np.testing.assert_allclose(a.P, b.P, rtol=1e-6, atol=1e-12)


def test_typed_rejections(noisy):
    f = _filter(noisy)
    imu = noisy.of_type(ImuSample)
    fixes = noisy.of_type(VisionFix)
    records = [r for r in noisy.records if r.t_ns < 4 * NS + imu[0].t_ns]
    _run(f, records)
    assert f.initialised
    fix = fixes[5]
    # a singular covariance: rejected as a bad value, not fused, no exception
    singular = dataclasses.replace(fix, t_ns=f.state.t_ns - 50_000_000,
                                   arrival_t_ns=f.state.t_ns, cov_pose=np.zeros((6, 6)))
    out = f.push(singular)
    assert [o.reason for o in out if isinstance(o, AidStatus)] == [Reason.BAD_VALUE.value]
    # older than the history
    old = dataclasses.replace(fix, t_ns=f.state.t_ns - int(2.5 * NS), arrival_t_ns=f.state.t_ns)
    out = f.push(old)
    assert [o.reason for o in out if isinstance(o, AidStatus)] == [Reason.TOO_OLD.value]
    # an unknown camera
    other = dataclasses.replace(fix, camera="nope", t_ns=f.state.t_ns - 10_000_000,
                                arrival_t_ns=f.state.t_ns)
    out = f.push(other)
    assert [o.reason for o in out if isinstance(o, AidStatus)] == [Reason.UNKNOWN_CAMERA.value]
    # the IMU going backwards
    out = f.push(imu[10])
    assert [o.reason for o in out if isinstance(o, AidStatus)] == [Reason.TIME_BACKWARDS.value]


def test_initial_state_before_the_imu_is_refused(noiseless):
    start = _truth_start(noiseless)
    start.t_ns -= 1
    f = _filter(noiseless, initial=start)
    with pytest.raises(ValueError, match="older than the first IMU sample"):
        f.push(noiseless.of_type(ImuSample)[0])


def test_start_from_a_fix_delivered_before_the_imu_covers_it(noiseless):
    """Records delivered at their capture time (a fix ahead of the IMU clock) still start the
    filter once the IMU reaches the fix."""
    ordered = sorted(noiseless.records, key=lambda r: (r.t_ns, not isinstance(r, ImuSample)))
    ordered = [r for r in ordered if r.t_ns < 2 * NS]
    est, _, other = _run(_filter(noiseless), ordered)
    events = [o for o in other if isinstance(o, FilterEvent)]
    assert len(events) == 1 and "vision fix" in events[0].message
    first_fix = noiseless.of_type(VisionFix)[0]
    assert events[0].t_ns == first_fix.t_ns
    _, pos, _ = _errors(noiseless, est)
    assert pos[-1] < 0.01


def test_finish_rejects_what_waits_for_the_imu(noisy):
    f = _filter(noisy)
    _run(f, [r for r in noisy.records if r.t_ns < 2 * NS])
    baro = next(b for b in noisy.of_type(BaroSample) if b.t_ns > f.clock_ns)
    assert f.push(baro) == []  # ahead of the IMU: waits
    out = f.finish()
    assert [(o.sensor, o.reason) for o in out if isinstance(o, AidStatus)] == [
        ("baro", Reason.AHEAD_OF_IMU.value)]
    assert f.counts["baro"]["rejected"][Reason.AHEAD_OF_IMU.value] == 1


def test_accuracy_targets_on_the_gnss_loss_scenario():
    """Issue 5 targets on built-in ``septfonds-gnss-loss`` (GNSS lost 600 m out; started at
    1000 m to keep the test short), EKF with the pose coupling: altitude p95 <= 0.5 m within
    300 m and <= 0.2 m within 100 m, lateral p95 <= 0.5 m within 300 m (measured with the
    scenario's seed: 0.123 m, 0.037 m, 0.123 m; from the full 2000 m: 0.109, 0.032, 0.103 m)."""
    sc = dataclasses.replace(load_scenario("septfonds-gnss-loss"), start_distance_m=1000.0)
    sim = simulate(sc)
    est, status, other = _run(_filter(sim), sim.records)
    assert any(isinstance(o, FilterEvent) and "GNSS fix" in o.message for o in other)
    truth = {t.t_ns: t for t in sim.truth}
    R_NtoR = sc.runway.frame.R_NtoR
    rows = np.array([np.concatenate([[-(R_NtoR @ truth[e.t_ns].p_BinN_m)[2]],
                                     R_NtoR @ (e.p_BinN_m - truth[e.t_ns].p_BinN_m)])
                     for e in est])
    dist, lateral, altitude = rows[:, 0], rows[:, 1], -rows[:, 2]
    within300, within100 = dist < 300.0, dist < 100.0
    assert within100.sum() > 100
    assert np.percentile(np.abs(altitude[within300]), 95) <= 0.5
    assert np.percentile(np.abs(altitude[within100]), 95) <= 0.2
    assert np.percentile(np.abs(lateral[within300]), 95) <= 0.5
    # within 300 m the aiding is vision, baro and ILS only (GNSS lost at 600 m)
    last_gnss_t = max(r.t_ns for r in sim.of_type(GnssFix))
    assert all(truth_dist > 550.0 for truth_dist in dist[[e.t_ns <= last_gnss_t for e in est]])
    assert sum(s.fused for s in status if s.sensor == "vision") > 100


def test_final_states_on_the_node_grid(noiseless):
    """Each grid multiple of ``node_spacing_s`` gets one SmoothedState (the first IMU sample at
    or after it) once it leaves the history; ``finish`` publishes the rest."""
    f = _filter(noiseless, initial=_truth_start(noiseless))
    _, _, other = _run(f, noiseless.records)
    smoothed = [o for o in other if isinstance(o, SmoothedState)]
    during = len(smoothed)
    smoothed += [o for o in f.finish() if isinstance(o, SmoothedState)]
    spacing = FusionOptions().node_spacing_ns
    t = np.array([s.t_ns for s in smoothed])
    assert during > 0 and len(smoothed) > during
    np.testing.assert_array_equal(t // spacing, np.arange(len(t)))  # one per grid cell, in order
    assert np.all(t % spacing < 5_000_001)  # at most one IMU step after the multiple
    truth = {r.t_ns: r for r in noiseless.truth}
    assert max(np.linalg.norm(s.p_BinN_m - truth[s.t_ns].p_BinN_m) for s in smoothed) < 0.01
    assert all(s.grid and np.all(np.isfinite(s.cov_pose)) for s in smoothed)


def test_missing_metadata_is_reported_and_the_baro_refused(noiseless):
    md = {k: v for k, v in noiseless.metadata.items()
          if k not in ("gnss_p_AinB_m", "baro_qnh_reference_hpa")}
    sc = noiseless.scenario
    f = EkfFilter(EkfOptions(), sc.runway, md, cameras=[c.camera for c in sc.cameras],
                  initial=_truth_start(noiseless))
    est, status, other = _run(f, [r for r in noiseless.records if r.t_ns < NS])
    notes = [o.message for o in other if isinstance(o, FilterEvent) and o.kind == "metadata"]
    assert any("gnss_p_AinB_m" in n for n in notes) and any("baro" in n for n in notes)
    baro = [s for s in status if s.sensor == "baro"]
    assert baro and all(s.reason == Reason.NO_GEOMETRY.value for s in baro)
    assert est  # the filter runs on


def test_unreported_gnss_accuracy_takes_the_defaults_and_far_fixes_are_rejected(noisy):
    """A receiver that reports no accuracy (NaN, as many MAVLink logs) is fused with the graph
    filter's defaults; a fix thousands of km from the runway is a bad value, not fused."""
    fixes = [r for r in noisy.records if isinstance(r, GnssFix)]
    far = {id(r) for r in fixes[7::10]}
    unreported = {id(r) for r in fixes[5::3]} - far
    records = []
    for r in noisy.records:
        if id(r) in unreported:
            r = dataclasses.replace(r, h_acc_m=float("nan"), v_acc_m=float("nan"),
                                    vel_acc_mps=float("nan"))
        elif id(r) in far:
            r = dataclasses.replace(r, lat_deg=-r.lat_deg)  # the other hemisphere
        records.append(r)
    f = _filter(noisy, initial=_truth_start(noisy))
    _, status, _ = _run(f, records)
    by_time = {(s.sensor, s.t_ns): s for s in status}
    t_unreported = [r.t_ns for r in fixes if id(r) in unreported]
    fused = [by_time[("gnss", t)].fused for t in t_unreported if ("gnss", t) in by_time]
    assert len(fused) > 10 and np.mean(fused) > 0.9
    vel = [by_time[("gnss_velocity", t)].fused for t in t_unreported if ("gnss_velocity", t) in by_time]
    assert len(vel) > 10 and np.mean(vel) > 0.9
    far_status = [by_time[("gnss", r.t_ns)] for r in fixes[7::10]]
    assert far_status and all(not s.fused and s.reason == Reason.BAD_VALUE.value
                              and "from the runway" in s.detail for s in far_status)


def test_ekf_ils_beam_checks_keep_the_covariance_honest_under_beam_bends():
    # was: NEES mean 17.3 (0.51 of the states inside the 95 % band) under the ils-beam-bends
    # fault model; the windowed consistency test of each beam (fusion.factors.ils) rejects it
    from faults import apply_faults, context_for_simulation
    from fusion import evaluation
    from fuzz import corpus
    from fuzz.targets import approach

    nom = corpus.nominal()
    faults = dict(corpus.fault_scenarios())["ils-beam-bends"]
    stream = apply_faults(nom.records, faults, context_for_simulation(nom.result))
    _, sc, meta = approach()
    f = EkfFilter(FusionOptions(), sc.runway, meta, {c.camera.name: c.camera for c in sc.cameras})
    outs = [o for r in stream for o in f.push(r)] + f.finish()
    events = [o for o in outs if isinstance(o, FilterEvent) and o.kind == "ils_consistency"]
    assert any("inconsistent" in e.message for e in events)
    assert f.counts["ils_glideslope"]["rejected"].get("inconsistent", 0) > 50
    nees = evaluation.pose_nees([o for o in outs if isinstance(o, SmoothedState)], nom.truth)
    assert len(nees) > 50 and np.mean(nees) < 8.0
