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
    # white vision fixes: the EKF fuses each fix as independent (it has no vision-error state;
    # with the simulator's default frame-to-frame correlated share, the detector's, its
    # average NEES was 10.7 here, 0.73 inside the bounds: the factor graph's W(k) state)
    sc = _scenario(True)
    sc = dataclasses.replace(sc, cameras=tuple(dataclasses.replace(c, correlated_fraction=0.0)
                                               for c in sc.cameras))
    seeds = (1, 2, 3)
    runs = [_nees(simulate(sc, seed=s)) for s in seeds]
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



def _ekf_fault_run(name: str | None, drop: tuple[type, ...] = ()):
    """(the EKF, its outputs, the fault's onset, the nominal run) on ``fuzz.corpus``'s 400 m
    approach under the built-in fault scenario ``name`` (None: no fault), ``drop``'s record
    types removed, as ``fuzz.corpus.fault_runs`` runs the graph filter."""
    from fuzz import corpus
    from fuzz.targets import approach

    nom = corpus.nominal()
    stream, onset = corpus.fault_stream(name, drop)
    _, sc, meta = approach()
    f = EkfFilter(FusionOptions(), sc.runway, meta, {c.camera.name: c.camera for c in sc.cameras})
    outs = [o for r in stream for o in f.push(r)] + f.finish()
    return f, outs, onset, nom


_CONSISTENCY = {"baro-drift": ("baro_consistency", ("baro",)),
                "gnss-spoofing": ("gnss_consistency", ("gnss", "gnss_velocity"))}


@pytest.mark.parametrize("name", sorted(_CONSISTENCY))
def test_ekf_rejects_the_baro_drift_and_the_gnss_spoofer_as_the_graph_filter_does(name):
    # the graph filter's baro and GNSS consistency tests with its rules
    # (fusion.aid_consistency); was (2026-12-15, no test in the EKF): baro-drift NEES mean
    # 11.8, 0.68 inside the 95 % band (no fault: 6.5, 0.91); gnss-spoofing 31.7, 0.50, max
    # error after the onset 0.77 m. Now: 6.4 / 0.91 (caught 1.04 s after the onset) and
    # 11.4 / 0.59 / 0.40 m (rejected 1.80 s after the onset, as the graph; what stays above
    # the no-fault NEES is the pull-off fused before, which a filter does not undo)
    from fusion import evaluation

    kind, sensors = _CONSISTENCY[name]
    f, outs, onset, nom = _ekf_fault_run(name)
    events = [o for o in outs if isinstance(o, FilterEvent) and o.kind == kind]
    assert events and "inconsistent" in events[0].message, events
    t_reject = events[0].t_ns
    assert onset + 0.5 * NS < t_reject < onset + 3 * NS, (t_reject - onset) / NS
    after = [o for o in outs if isinstance(o, AidStatus) and o.sensor in sensors
             and o.t_ns > t_reject and o.innovation.size]
    assert len(after) > 40 and all(o.reason == "inconsistent" for o in after), after[:3]
    assert not any("readmitted" in e.message or "consistent again" in e.message for e in events)
    nees = evaluation.nees_summary(evaluation.pose_nees(
        [o for o in outs if isinstance(o, SmoothedState)], nom.truth))
    errs = [float(np.linalg.norm(e.p_BinN_m - nom.truth[e.t_ns].p_BinN_m)) for e in outs
            if isinstance(e, StateEstimate) and e.t_ns in nom.truth and e.t_ns >= onset]
    if name == "baro-drift":
        assert nees["mean"] < 8.0 and nees["inside_95_fraction"] >= 0.85, nees
        # a re-initialisation forgets the verdict (its innovations were against the old state)
        assert f._consistency.baro.inconsistent == {"baro"}
        f._restart()
        assert not f._consistency.baro.inconsistent
    else:
        assert nees["mean"] < 15.0 and max(errs) < 0.55, (nees, max(errs))
        assert f._consistency.gnss_rejected_axes
        # against the IMU alone an inconsistency is as much the IMU's as the receiver's: without
        # vision and ILS the test rejects nothing
        from datasets.records import CameraExposure, IlsDeviation

        g, outs, _, _ = _ekf_fault_run(name, drop=(VisionFix, CameraExposure, IlsDeviation))
        assert g.counts["gnss"]["fused"] > 0
        assert not any(isinstance(o, AidStatus) and o.reason == "inconsistent" for o in outs)


def test_ekf_nominal_run_has_no_baro_or_gnss_consistency_rejection():
    f, outs, _, _ = _ekf_fault_run(None)
    assert not [o for o in outs if isinstance(o, FilterEvent)
                and o.kind in ("baro_consistency", "gnss_consistency")]
    for sensor in ("baro", "gnss", "gnss_velocity"):
        assert f.counts[sensor]["fused"] > 40 and "inconsistent" not in f.counts[sensor]["rejected"]
    # the tests ran: the GNSS one had vision to test against, the baro one every attempt
    assert f._consistency.gnss.enabled and f._consistency._gnss_reference_ns is not None
    assert len(f._consistency.baro._nis["baro"]) == f._consistency.baro.window


# --- the compiled kernels against their numpy formulation ------------------------------------
def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _propagate_numpy(P, R, p, v, bg_n, bi_l, f, w, g, dt, q_rate, gnss_var, ils_var, active,
                     tau_g, tau_l):
    """The EKF's propagation as it was written in numpy (module docstring, Propagation)."""
    from datasets.frames import so3_exp

    A = np.zeros((15, 15))
    A[0:3, 0:3] = -_skew(w)
    A[0:3, 12:15] = -np.eye(3)
    A[3:6, 3:6] = A[0:3, 0:3]
    A[3:6, 6:9] = R.T
    A[6:9, 0:3] = -R @ _skew(f)
    A[6:9, 9:12] = -R
    Ad = A * dt
    Phi = np.eye(21)
    Phi[:15, :15] += Ad + 0.5 * (Ad @ Ad)
    phi_g, phi_l = np.exp(-dt / tau_g), np.exp(-dt / tau_l)
    Phi[16:19, 16:19] = np.eye(3) * phi_g
    Phi[19:21, 19:21] = np.eye(2) * phi_l
    q = np.zeros(21)
    q[:16] = q_rate * dt
    if active:
        q[16:19] = gnss_var * (1.0 - phi_g ** 2)
    q[19:21] = ils_var * (1.0 - phi_l ** 2)
    P = Phi @ P @ Phi.T + np.diag(q)
    P = 0.5 * (P + P.T)
    a = R @ f + g
    return (P, R @ so3_exp(w * dt), p + v * dt + 0.5 * a * dt * dt, v + a * dt, bg_n * phi_g,
            bi_l * phi_l)


def _random_spd(rng, n):
    M = rng.normal(size=(n, n))
    return M @ M.T / n + np.eye(n) * 1e-3


@pytest.mark.parametrize("seed", range(6))
def test_propagation_kernel_matches_its_numpy_formulation(seed):
    from datasets.frames import so3_exp
    from fusion.ekf import _propagate_nb

    rng = np.random.default_rng(seed)
    P = _random_spd(rng, 21)
    R = so3_exp(rng.normal(size=3))
    p, v, bg_n, bi_l = rng.normal(size=3) * 100, rng.normal(size=3) * 30, rng.normal(size=3), \
        rng.normal(size=2) * 0.01
    f, g = rng.normal(size=3) * 5, np.array([0.0, 0.0, 9.81])
    w = rng.normal(size=3) * (1e-7 if seed == 0 else 0.5)  # seed 0: the small-angle series
    dt = [0.005, 0.02, 0.1, 1e-4, 0.0204, 0.3][seed]
    q_rate, gnss_var, ils_var = rng.uniform(0, 1e-3, 16), rng.uniform(0, 4, 3), \
        rng.uniform(0, 1e-4, 2)
    active = seed % 2 == 0
    ref = _propagate_numpy(P, R, p, v, bg_n, bi_l, f, w, g, dt, q_rate, gnss_var, ils_var,
                           active, 120.0, 30.0)
    got = [P.copy(), R.copy(), p.copy(), v.copy(), bg_n.copy(), bi_l.copy()]
    _propagate_nb(*got, f, w, g, dt, q_rate, gnss_var, ils_var, active, 120.0, 30.0)
    for name, a, b in zip(("P", "R", "p", "v", "b_gnss", "b_ils"), got, ref):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13 * max(1.0, np.abs(b).max()),
                                   err_msg=name)
    np.testing.assert_array_equal(got[0], got[0].T)  # symmetric exactly


def test_propagation_kernel_closed_forms():
    """No rotation: the strapdown is exact for a constant specific force; no noise and zero P
    stay zero; a constant rate turns R by Exp(w T) over any split of T."""
    from datasets.frames import so3_exp
    from fusion.ekf import _propagate_nb

    R0 = so3_exp(np.array([0.1, -0.2, 0.3]))
    f, g = np.array([0.5, -0.2, -9.0]), np.array([0.0, 0.0, 9.8])
    P, R, p, v = np.zeros((21, 21)), R0.copy(), np.array([1.0, 2.0, 3.0]), np.array([50.0, 1.0, -2.0])
    b3, b2 = np.zeros(3), np.zeros(2)
    T, n = 2.0, 40
    for _ in range(n):
        _propagate_nb(P, R, p, v, b3, b2, f, np.zeros(3), g, T / n, np.zeros(16), np.zeros(3),
                      np.zeros(2), True, 120.0, 30.0)
    a = R0 @ f + g
    np.testing.assert_allclose(p, [1.0, 2.0, 3.0] + np.array([50.0, 1.0, -2.0]) * T + 0.5 * a * T * T,
                               rtol=1e-13)
    np.testing.assert_allclose(v, np.array([50.0, 1.0, -2.0]) + a * T, rtol=1e-13)
    assert not np.any(P)
    np.testing.assert_allclose(R, R0, atol=1e-15)
    w = np.array([0.3, -0.1, 0.2])
    R = R0.copy()
    for dt in (0.1, 0.25, 0.15, 0.5):
        _propagate_nb(P, R, p, v, b3, b2, f, w, g, dt, np.zeros(16), np.zeros(3), np.zeros(2),
                      True, 120.0, 30.0)
    np.testing.assert_allclose(R, R0 @ so3_exp(w * 1.0), atol=1e-14)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)


def _update_numpy(P, H, Rm, S, y, R):
    """The EKF's Joseph-form update and error-state reset as written in numpy."""
    from datasets.frames import so3_exp

    K = np.linalg.solve(S, H @ P).T
    dx = K @ y
    I_KH = np.eye(21) - K @ H
    P = I_KH @ P @ I_KH.T + K @ Rm @ K.T
    P = 0.5 * (P + P.T)
    G = np.eye(21)
    G[0:3, 0:3] = np.eye(3) - 0.5 * _skew(dx[0:3])
    G[3:6, 3:6] = so3_exp(-dx[0:3])
    return G @ P @ G.T, R @ so3_exp(dx[0:3]), dx, R @ dx[3:6]


@pytest.mark.parametrize("k", [1, 2, 3, 6])
def test_update_kernel_matches_its_numpy_formulation(k):
    from datasets.frames import so3_exp
    from fusion.ekf import _update_nb

    rng = np.random.default_rng(k)
    P, R = _random_spd(rng, 21), so3_exp(rng.normal(size=3))
    H = rng.normal(size=(k, 21))
    Rm = _random_spd(rng, k)
    S = H @ P @ H.T + Rm
    S = 0.5 * (S + S.T)
    y = rng.normal(size=k)
    P_ref, R_ref, dx_ref, dp_ref = _update_numpy(P, H, Rm, S, y, R)
    P_got, R_got = P.copy(), R.copy()
    dx, dp = _update_nb(P_got, H, Rm, S, y, R_got)
    for name, a, b in (("P", P_got, P_ref), ("R", R_got, R_ref), ("dx", dx, dx_ref),
                       ("dp", dp, dp_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-12 * np.abs(b).max(), err_msg=name)
    # the update reduces the variance along the measured direction
    assert np.all(np.linalg.eigvalsh(P_got) > 0)


def test_quaternion_of_the_state_matches_scipy_in_every_branch():
    from datasets.frames import quat_wxyz_from_R, so3_exp
    from fusion.ekf import _quat_wxyz

    rng = np.random.default_rng(3)
    rotations = [so3_exp(rng.normal(size=3) * s) for s in (1e-9, 0.3, 1.0, 3.0) for _ in range(25)]
    # near pi about each axis: the trace is smallest and each diagonal element wins once
    rotations += [so3_exp(np.pi * 0.999 * e) for e in np.eye(3)] + [np.eye(3),
                                                                    so3_exp([0, 0, np.pi])]
    for R in rotations:
        q = _quat_wxyz(R)
        np.testing.assert_allclose(q, quat_wxyz_from_R(R), atol=2e-15)
        assert q[0] >= 0.0 and abs(np.linalg.norm(q) - 1.0) < 1e-15
        np.testing.assert_allclose(R_from_quat_wxyz(q), R, atol=1e-14)  # round trip


def test_state_arrays_become_float_and_bad_shapes_are_refused():
    x = EkfState(0, np.eye(3).astype(int), [1, 2, 3], [0, 0, 0], np.zeros(3), np.zeros(3), 0.0,
                 np.eye(16))
    assert x.p_BinN_m.dtype == np.float64 and x.R_BtoN.dtype == np.float64
    assert x.P.shape == (21, 21) and x.P.flags.c_contiguous
    c = x.copy()
    c.p_BinN_m[0] = 5.0
    assert x.p_BinN_m[0] == 1.0  # a copy owns its arrays
    with pytest.raises(ValueError, match="p_BinN_m must have shape"):
        EkfState(0, np.eye(3), np.zeros(2), np.zeros(3), np.zeros(3), np.zeros(3), 0.0, np.eye(21))
    with pytest.raises(ValueError, match="finite"):
        EkfState(0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 0.0,
                 np.full((21, 21), np.nan))


def test_innovation_kernel_matches_numpy_and_refuses_singular_or_non_finite_covariances():
    from fusion.ekf import _innovation_nb

    rng = np.random.default_rng(7)
    P = _random_spd(rng, 21)
    for k in (1, 2, 3, 6):
        H, Rm, y = rng.normal(size=(k, 21)), _random_spd(rng, k), rng.normal(size=k)
        S_ref = H @ P @ H.T + Rm
        S_ref = 0.5 * (S_ref + S_ref.T)
        S, nis, regular = _innovation_nb(P, H, Rm, y)
        assert regular
        np.testing.assert_allclose(S, S_ref, rtol=1e-13)
        assert nis == pytest.approx(float(y @ np.linalg.solve(S_ref, y)), rel=1e-11)
    H = np.zeros((2, 21))  # S = R = 0: singular, as numpy's solve raises for it
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.solve(np.zeros((2, 2)), np.ones(2))
    assert _innovation_nb(P, H, np.zeros((2, 2)), np.ones(2))[1:] == (pytest.approx(np.nan,
                                                                                   nan_ok=True), False)
    H[0, 0] = np.nan  # not finite: a NaN NIS (which no gate passes), not a refusal
    S, nis, regular = _innovation_nb(P, H, np.eye(2), np.ones(2))
    assert regular and np.isnan(nis) and not nis <= 1.0
