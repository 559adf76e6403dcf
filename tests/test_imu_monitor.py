"""IMU-fault monitoring (fusion.imu_monitor) and the ILS beam checks (fusion.factors.ils):
each check with known answers, then through NavigationFilter and EkfFilter."""
import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets.frames import so3_exp
from fusion import imu_monitor
from fusion.factors.ils import IlsBeamMonitor
from fusion.imu_monitor import AidRejectionMonitor, ImuMonitor, bridge_noise
from fusion.options import FusionOptions, ImuMonitorOptions, ImuNoise

DT = 5_000_000  # 200 Hz
F0 = np.array([0.3, 0.0, -9.8])


def _noisy(rng, n, w0=np.zeros(3), f0=F0, sigma=1e-3):
    """n (t, f, w) samples with white noise (a working sensor)."""
    return [(k * DT, f0 + sigma * rng.standard_normal(3), w0 + sigma * rng.standard_normal(3))
            for k in range(n)]


def _feed(mon, samples):
    changes = []
    for t, f, w in samples:
        changes += [(t, c) for c in mon.check(t, f, w)]
    return changes


def test_stuck_gyro_is_declared_at_the_nth_identical_sample_and_bridged_by_zero_rate():
    rng = np.random.default_rng(1)
    mon = ImuMonitor(ImuMonitorOptions(stuck_samples=20))
    good = _noisy(rng, 100)
    stuck = [(100 * DT + k * DT, F0 + 1e-3 * rng.standard_normal(3), np.full(3, 30.0)) for k in range(40)]
    changes = _feed(mon, good + stuck)
    assert len(changes) == 1
    t, c = changes[0]
    assert (c.sensor, c.faulty, c.check) == ("gyro", True, "stuck")
    assert c.onset_t_ns == 100 * DT and t == 119 * DT  # the 20th identical vector
    assert "20 bit-identical samples (30, 30, 30) rad/s" in c.detail
    f, w = mon.bridge(F0, np.full(3, 30.0))
    assert np.array_equal(w, np.zeros(3)) and np.array_equal(f, F0)  # the accelerometer is healthy
    assert mon.faulty_sensors() == ("gyro",)


def test_nineteen_identical_samples_are_not_a_fault():
    rng = np.random.default_rng(2)
    mon = ImuMonitor(ImuMonitorOptions(stuck_samples=20))
    samples = _noisy(rng, 50) + [(50 * DT + k * DT, F0, np.full(3, 0.1)) for k in range(19)] + \
        [(69 * DT + s[0], s[1], s[2]) for s in _noisy(rng, 50)]
    assert _feed(mon, samples) == [] and not mon.faulty


def test_stuck_accelerometer_is_bridged_by_the_mean_before_the_onset():
    rng = np.random.default_rng(3)
    mon = ImuMonitor(ImuMonitorOptions(stuck_samples=20, history_samples=50))
    good = _noisy(rng, 200)
    f_stuck = np.array([1.0, 2.0, -3.0])
    stuck = [(200 * DT + k * DT, f_stuck, 1e-3 * rng.standard_normal(3)) for k in range(20)]
    (t, c), = _feed(mon, good + stuck)
    assert (c.sensor, c.check) == ("accelerometer", "stuck")
    expected = np.mean([f for _, f, _ in good[-50:]], axis=0)
    f, w = mon.bridge(f_stuck, np.array([0.01, 0.02, 0.03]))
    np.testing.assert_allclose(f, expected, rtol=0, atol=1e-15)
    assert np.array_equal(w, [0.01, 0.02, 0.03])


def test_noiseless_samples_may_repeat():
    mon = ImuMonitor(ImuMonitorOptions(), noiseless=True)
    assert _feed(mon, [(k * DT, F0, np.zeros(3)) for k in range(500)]) == []


def test_saturation_of_one_axis():
    rng = np.random.default_rng(4)
    mon = ImuMonitor(ImuMonitorOptions(saturation_samples=5, gyro_range_radps=34.9))
    samples = _noisy(rng, 20)
    for k in range(5):
        w = 1e-3 * rng.standard_normal(3)
        w[1] = 34.9 - 1e-4 * k  # at the range limit, not bit-identical
        samples.append((20 * DT + k * DT, F0 + 1e-3 * rng.standard_normal(3), w))
    (t, c), = _feed(mon, samples)
    assert (c.sensor, c.check, c.onset_t_ns, t) == ("gyro", "saturated", 20 * DT, 24 * DT)


def test_an_implausible_rate_is_a_fault_only_when_held_longer_than_a_manoeuvre():
    rng = np.random.default_rng(5)
    o = ImuMonitorOptions(max_rate_radps=3.5, implausible_hold_s=1.0)
    w_high = np.array([4.0, 0.0, 0.0])
    burst = _noisy(rng, 190, w0=w_high)  # 0.95 s above 3.5 rad/s, then normal again
    mon = ImuMonitor(o)
    assert _feed(mon, burst + [(190 * DT + s[0], s[1], s[2]) for s in _noisy(rng, 100)]) == []
    mon = ImuMonitor(o)
    changes = _feed(mon, _noisy(rng, 300, w0=w_high))
    (t, c), = changes
    assert (c.sensor, c.check, c.onset_t_ns) == ("gyro", "implausible", 0)
    assert t == 200 * DT  # exactly 1.0 s after the first sample above the bound


def test_a_faulty_sensor_recovers_after_healthy_samples_for_recovery_s():
    rng = np.random.default_rng(6)
    mon = ImuMonitor(ImuMonitorOptions(stuck_samples=20, recovery_s=2.0))
    stuck = [(k * DT, F0 + 1e-3 * rng.standard_normal(3), np.full(3, 0.5)) for k in range(30)]
    healthy = [(30 * DT + s[0], s[1], s[2]) for s in _noisy(rng, 500)]
    changes = _feed(mon, stuck + healthy)
    assert [(c.faulty, c.check) for _, c in changes] == [(True, "stuck"), (False, "recovered")]
    t_rec, rec = changes[1]
    assert rec.onset_t_ns == 30 * DT and t_rec == 30 * DT + 400 * DT
    assert not mon.faulty


def test_bridge_noise_raises_only_the_bridged_sensor():
    n = ImuNoise().resolved("tactical")
    o = ImuMonitorOptions()
    g = bridge_noise(n, o, ("gyro",))
    assert g.gyro_noise_density == o.bridge_gyro_noise_density and g.accel_noise_density == n.accel_noise_density
    a = bridge_noise(n, o, ("accelerometer",), bias_priors=True)
    assert a.accel_noise_density == o.bridge_accel_noise_density and a.gyro_noise_density == n.gyro_noise_density
    assert a.gyro_bias_prior == o.bridge_gyro_bias_prior


def _attempts(mon, sensor, t0_s, n, rejected, period_s=0.1):
    trips = []
    for k in range(n):
        t = int((t0_s + k * period_s) * 1e9)
        trip = mon.observe(sensor, t, not rejected, "innovation_gate" if rejected else "")
        if trip is not None:
            trips.append(trip)
    return trips


def test_consequence_check_needs_two_independent_groups_rejected_together():
    o = ImuMonitorOptions(consequence_window_s=2.0, consequence_min_attempts=3,
                          consequence_reject_fraction=0.5, consequence_min_groups=2)
    mon = AidRejectionMonitor(o)
    assert _attempts(mon, "gnss", 0.0, 10, True) == []  # one receiver: not the IMU
    assert _attempts(mon, "gnss_velocity", 0.0, 10, True) == []  # the same group
    assert _attempts(mon, "baro", 0.0, 30, False) == []
    trips = _attempts(mon, "vision", 0.5, 3, True)  # a second group: the 3rd attempt trips
    assert len(trips) == 1 and set(trips[0].groups) == {"gnss", "vision"}
    assert trips[0].groups["vision"] == (3, 3) and "vision 3/3" in trips[0].detail


def test_consequence_check_is_vetoed_while_vision_fuses(monkeypatch):
    # GNSS and baro rejected together while the camera's pose keeps fusing: a fault of those
    # two aids (the camera would be gated out by a propagation that wrong), not the IMU
    o = ImuMonitorOptions(consequence_window_s=2.0, consequence_min_attempts=3,
                          consequence_reject_fraction=0.5, consequence_min_groups=2)
    mon = AidRejectionMonitor(o)
    assert _attempts(mon, "vision", 0.0, 10, False) == []
    assert _attempts(mon, "gnss", 0.0, 10, True) == []
    assert _attempts(mon, "baro", 0.5, 10, True) == [] and mon.vetoed > 0
    # vision rejected in half of its attempts counts among the rejected groups: no veto
    assert len(_attempts(mon, "vision", 1.0, 10, True)) == 1
    # too few vision attempts in the window say nothing: the trip stands
    mon = AidRejectionMonitor(o)
    assert _attempts(mon, "vision", 0.0, 2, False) == []
    assert len(_attempts(mon, "gnss", 0.3, 3, True) + _attempts(mon, "baro", 0.3, 3, True)) == 1
    monkeypatch.setattr(imu_monitor, "VISION_VETO", False)
    mon = AidRejectionMonitor(o)
    _attempts(mon, "vision", 0.0, 10, False)
    _attempts(mon, "gnss", 0.0, 10, True)
    assert len(_attempts(mon, "baro", 0.5, 10, True)) == 1


def test_consequence_check_forgets_attempts_outside_the_window_and_other_reasons():
    o = ImuMonitorOptions(consequence_window_s=2.0, consequence_min_attempts=3)
    mon = AidRejectionMonitor(o)
    assert _attempts(mon, "gnss", 0.0, 5, True) == []
    assert _attempts(mon, "vision", 3.0, 5, True) == []  # the GNSS rejections are 3 s old
    for k in range(10):  # too old / flag down say nothing about the estimate
        assert mon.observe("ils_glideslope", int((3.0 + 0.05 * k) * 1e9), False, "flag_down") is None
    assert _attempts(mon, "gnss", 3.4, 2, False) == []  # fused: GNSS below the fraction
    assert _attempts(mon, "vision", 4.0, 1, True) == []


def test_ils_stuck_value_after_the_given_samples_and_span():
    m = IlsBeamMonitor(stuck_samples=10, stuck_min_s=0.9, window=0, tail=1e-3, readmit_tail=0.05)
    verdicts = [m.stuck("gs", k * 100_000_000, 0.0123) for k in range(12)]
    assert [v[0] for v in verdicts] == [False] * 9 + [True] * 3  # 10th sample, 0.9 s
    assert "repeated bit-identically 10 times over 0.90 s" in verdicts[9][1]
    assert m.stuck("gs", 1_200_000_000, 0.0124) == (False, "gs no longer stuck: DDM changed to 0.0124 at t=1200000000 ns")
    # a duplicated record (same time) does not count as a repeat
    m3 = IlsBeamMonitor(3, 0.0, 0, 1e-3, 0.05)
    assert [m3.stuck("gs", t, 0.5)[0] for t in (0, 0, 0, 0, 1, 2)] == [False] * 5 + [True]
    # the same 10 repeats within 0.45 s (a 20 Hz receiver): not yet stuck
    m2 = IlsBeamMonitor(10, 0.9, 0, 1e-3, 0.05)
    assert not any(m2.stuck("loc", k * 50_000_000, 0.001)[0] for k in range(10))


def test_ils_windowed_consistency_known_answers():
    m = IlsBeamMonitor(0, 0.0, window=20, tail=1e-3, readmit_tail=0.05)
    # chi2(20): 0.999 quantile 45.31, 0.95 quantile 31.41
    assert not any(m.consistency("gs", 1.0)[0] for _ in range(40))  # sum 20
    m = IlsBeamMonitor(0, 0.0, window=20, tail=1e-3, readmit_tail=0.05)
    out = [m.consistency("gs", 2.3) for _ in range(20)]  # sum 46 > 45.31 at the 20th
    assert [r for r, _ in out] == [False] * 19 + [True]
    assert "sum of the last 20 NIS 46.0 above the chi-square(20) limit 45.3" in out[-1][1]
    back = [m.consistency("gs", 1.0) for _ in range(20)]  # readmitted once a window is calm
    assert [r for r, _ in back] == [True] * 19 + [False] and "readmitted" in back[-1][1]
    assert not m.consistency("gs", float("nan"))[0]


# -- through the filters -------------------------------------------------------------------
def _stuck_gyro_stream():
    from fuzz import corpus

    nom = corpus.nominal()
    edit = corpus._span(corpus.ImuSample, 6.0, 100.0, corpus._set_all("omega_BinB_radps", 30.0))
    return nom, edit(list(nom.records))


def _run(filt, stream):
    outs = []
    for r in stream:
        outs.extend(filt.push(r))
    outs.extend(filt.finish())
    return outs


def _after(outs, nom, t0_ns, kind):
    return [o for o in outs if isinstance(o, kind) and o.t_ns >= t0_ns and o.t_ns in nom.truth]


@pytest.mark.parametrize("estimator", ["graph", "ekf"])
def test_stuck_gyro_is_detected_bridged_and_the_estimate_comes_back_honestly(estimator):
    from fusion import evaluation
    from fusion.ekf import EkfFilter
    from fusion.outputs import FilterEvent, SmoothedState, StateEstimate
    from fuzz.targets import approach, new_filter

    nom, stream = _stuck_gyro_stream()
    if estimator == "graph":
        filt = new_filter()
    else:
        _, sc, meta = approach()
        filt = EkfFilter(FusionOptions(), sc.runway, meta, {c.camera.name: c.camera for c in sc.cameras})
    outs = _run(filt, stream)
    events = [o for o in outs if isinstance(o, FilterEvent) and o.kind == "imu_fault"]
    assert len(events) == 1 and "gyro stuck" in events[0].message and "30, 30, 30" in events[0].message
    assert 6.0e9 <= events[0].t_ns <= 6.2e9  # 20 samples after the onset at 6 s
    assert filt.counts["imu"]["rejected"]["imu_fault"] > 1500
    est = _after(outs, nom, 8_000_000_000, StateEstimate)
    errs = [np.linalg.norm(e.p_BinN_m - nom.truth[e.t_ns].p_BinN_m) for e in est]
    assert est and est[-1].t_ns > 15.0e9 and errs[-1] < 0.2 and max(errs) < 2.0
    nees = evaluation.pose_nees(_after(outs, nom, 6_300_000_000, SmoothedState), nom.truth)
    assert len(nees) >= 8 and np.mean(nees) < 14.45  # the 97.5 % point of chi-square(6)
    for sensor in ("gnss", "vision", "baro", "ils_glideslope"):
        assert filt.counts[sensor]["fused"] >= 0.9 * nom.fused[sensor]


def _yaw_offset_stream(nom, rate_radps=0.3):
    from fuzz import corpus

    bias = np.array([0.0, 0.0, rate_radps])
    return corpus._span(corpus.ImuSample, 6.0, 100.0, lambda r: dataclasses.replace(
        r, omega_BinB_radps=r.omega_BinB_radps + bias))(list(nom.records))


def test_a_plausible_gyro_offset_is_found_against_vision_within_half_a_second():
    # 0.3 rad/s on the yaw gyro from 6 s: not stuck, not implausible; the attitude the fixes
    # imply drifts from the gyro's at 0.3 rad/s (the consequence check needed 3.1 s: vision and
    # GNSS velocity gated out together at 9.1 s)
    from fusion import evaluation
    from fusion.outputs import FilterEvent, SmoothedState, StateEstimate
    from fuzz import corpus
    from fuzz.targets import run_filter

    nom = corpus.nominal()
    t0 = min(r.t_ns for r in nom.records)
    out = run_filter(_yaw_offset_stream(nom))
    events = [o for o in out.outputs if isinstance(o, FilterEvent)]
    kinds = [o.kind for o in events]
    assert "imu_rate_error" in kinds and "imu_suspect" not in kinds and "imu_fault" not in kinds
    (ev,) = [o for o in events if o.kind == "imu_rate_error"]
    assert t0 + 6.0e9 < ev.t_ns <= t0 + 6.5e9, (ev.t_ns - t0) / 1e9
    assert "gyro bias prior inflated to 0.5 rad/s" in ev.message
    rate = [float(x) for x in ev.message.split("(")[1].split(")")[0].split(",")]
    assert abs(rate[2] - 0.3) < 0.02 and abs(rate[0]) < 0.02 and abs(rate[1]) < 0.02
    last = out.estimates[-1]
    assert isinstance(last, StateEstimate) and last.t_ns > 15.0e9
    assert np.linalg.norm(last.p_BinN_m - nom.truth[last.t_ns].p_BinN_m) < 0.1  # 0.024 m
    late = [np.linalg.norm(e.p_BinN_m - nom.truth[e.t_ns].p_BinN_m) for e in out.estimates
            if e.t_ns >= t0 + 9.0e9 and e.t_ns in nom.truth]
    assert late and max(late) < 0.2  # 0.104 m (0.31-4.3 m with the consequence check alone)
    nees = evaluation.pose_nees(_after(out.outputs, nom, t0 + 6_300_000_000, SmoothedState), nom.truth)
    assert len(nees) >= 8 and np.mean(nees) < 14.45  # 6.3
    for sensor in ("vision", "gnss", "gnss_velocity", "baro"):
        assert out.fused(sensor) >= 0.95 * nom.fused[sensor]


def test_the_ekf_finds_the_gyro_offset_against_vision_too():
    # the same stream through EkfFilter (it shares ImuMonitor): 0.65 m off at the end with the
    # consequence check alone (imu_suspect at 9.1 s, vision 59 of 151 fused), 0.02 m now
    from fusion.ekf import EkfFilter
    from fusion.outputs import FilterEvent, StateEstimate
    from fuzz import corpus
    from fuzz.targets import approach

    nom = corpus.nominal()
    t0 = min(r.t_ns for r in nom.records)
    _, sc, meta = approach()
    filt = EkfFilter(FusionOptions(), sc.runway, meta, {c.camera.name: c.camera for c in sc.cameras})
    outs = _run(filt, _yaw_offset_stream(nom))
    events = [o for o in outs if isinstance(o, FilterEvent) and o.kind.startswith("imu")]
    assert [o.kind for o in events] == ["imu_rate_error"], [o.kind for o in events]
    assert t0 + 6.0e9 < events[0].t_ns <= t0 + 6.5e9
    est = _after(outs, nom, t0, StateEstimate)
    assert est[-1].t_ns > 15.0e9
    assert np.linalg.norm(est[-1].p_BinN_m - nom.truth[est[-1].t_ns].p_BinN_m) < 0.1  # 0.021 m
    assert filt.counts["vision"]["fused"] >= 0.9 * nom.fused["vision"]  # 146 of 151


def test_without_the_rate_check_the_consequence_check_still_finds_the_offset(monkeypatch):
    # RATE_LIMIT infinite (no vision, in effect): vision and GNSS velocity are gated out
    # together (baro and ILS do not see the yaw), found through the consequence
    from fusion.outputs import FilterEvent, StateEstimate
    from fuzz import corpus
    from fuzz.targets import run_filter

    monkeypatch.setattr(imu_monitor, "RATE_LIMIT", float("inf"))
    nom = corpus.nominal()
    out = run_filter(_yaw_offset_stream(nom))
    kinds = [o.kind for o in out.outputs if isinstance(o, FilterEvent)]
    assert "imu_suspect" in kinds and "imu_fault" not in kinds and "imu_rate_error" not in kinds
    last = out.estimates[-1]
    assert isinstance(last, StateEstimate) and last.t_ns > 15.0e9
    assert np.linalg.norm(last.p_BinN_m - nom.truth[last.t_ns].p_BinN_m) < 1.0


def test_a_fault_of_two_aids_at_once_is_not_taken_for_an_imu_fault():
    # a 15 m GNSS step and a 10 m baro step together from 4 s: both gated out together, which
    # the consequence check alone took for the IMU (imu_suspect at 5.0 s, re-initialised from
    # the next, stepped GNSS fix: 14.2 m off at the end); vision fuses throughout and the gyro
    # agrees with it, so the two aids are the suspects
    from faults import apply_faults, context_for_simulation
    from fusion.outputs import FilterEvent
    from fuzz import corpus
    from fuzz.targets import run_filter

    nom = corpus.nominal()
    sc = dict(corpus.fault_scenarios())
    stream = apply_faults(nom.records, sc["gnss-step"] + sc["baro-step"],
                          context_for_simulation(nom.result))
    out = run_filter(stream)
    kinds = [o.kind for o in out.outputs if isinstance(o, FilterEvent)]
    assert not {"imu_suspect", "imu_rate_error", "imu_fault"} & set(kinds), kinds
    last = out.estimates[-1]
    assert np.linalg.norm(last.p_BinN_m - nom.truth[last.t_ns].p_BinN_m) < 0.2  # 0.03 m
    assert out.fused("vision") >= 0.95 * nom.fused["vision"]
    assert out.rejected("gnss").get("innovation_gate", 0) > 0.5 * nom.fused["gnss"]


@pytest.mark.parametrize("name", ["septfonds-wide", "loan09-c2land"])
def test_nominal_noisy_approaches_never_trip_the_monitors(name):
    # no false IMU (or ILS) alarm over several seeds of the built-in scenarios (400 m)
    from datasets.scenario import load_scenario
    from datasets.simulator import simulate
    from fusion.filter import NavigationFilter
    from fusion.outputs import FilterEvent

    for seed in (11, 12, 13):
        sc = dataclasses.replace(load_scenario(name), seed=seed, start_distance_m=400.0)
        res = simulate(sc)
        filt = NavigationFilter(FusionOptions(), sc.runway, res.metadata,
                                {c.camera.name: c.camera for c in sc.cameras})
        outs = _run(filt, res.records)
        alarms = [o for o in outs if isinstance(o, FilterEvent)
                  and o.kind in ("imu_fault", "imu_suspect", "imu_rate_error", "ils_stuck",
                                 "ils_consistency")]
        assert alarms == [], (seed, alarms)
        rejected = {k: v["rejected"] for k, v in filt.counts.items()}
        assert not any(r.get(x) for r in rejected.values() for x in ("imu_fault", "stuck_value", "inconsistent"))


def test_monitor_options_from_toml(tmp_path):
    from datasets.errors import ConfigError
    from fusion.options import load_fusion_options

    p = tmp_path / "fusion.toml"
    p.write_text("ils_consistency_window = 30\n[imu_monitor]\nstuck_samples = 40\nmax_rate_radps = 2.0\n")
    o = load_fusion_options(p)
    assert o.imu_monitor.stuck_samples == 40 and o.imu_monitor.max_rate_radps == 2.0
    assert o.ils_consistency_window == 30 and FusionOptions().imu_monitor.stuck_samples == 20
    p.write_text("[imu_monitor]\nstuck_sample = 40\n")
    with pytest.raises(ConfigError, match="stuck_sample"):
        load_fusion_options(p)


def test_a_gyro_stuck_for_3_s_at_a_small_rate_is_bridged_then_integrated_again():
    # stuck at (0.2, 0.2, 0.2) rad/s from 6 s to 9 s: a plausible value, caught as stuck;
    # 2 s of healthy samples later the gyro is integrated again (event imu_recovered)
    from fusion.outputs import FilterEvent
    from fuzz import corpus
    from fuzz.targets import run_filter

    nom = corpus.nominal()
    stream = corpus._span(corpus.ImuSample, 6.0, 3.0, corpus._set_all("omega_BinB_radps", 0.2))(list(nom.records))
    out = run_filter(stream)
    ev = {o.kind: o for o in out.outputs if isinstance(o, FilterEvent)}
    assert "imu_fault" in ev and "imu_recovered" in ev
    assert 10.9e9 <= ev["imu_recovered"].t_ns <= 11.1e9  # 2 s after the last stuck sample
    assert out.counts["imu"]["rejected"]["imu_fault"] < 1000  # 6.1 s to 11 s at 200 Hz
    last = out.estimates[-1]
    assert np.linalg.norm(last.p_BinN_m - nom.truth[last.t_ns].p_BinN_m) < 0.3


class _NumpyChannel(imu_monitor._Channel):
    """The checks in their first, numpy formulation: the reference of the plain-float one."""

    def _checks(self, t, v):
        o = self.o
        last = None if self.last is None else np.array(self.last)
        if last is not None and np.array_equal(v, last):
            self.same_n += 1
        else:
            self.same_n, self.same_t0 = 1, t
        self.last = tuple(v.tolist())
        if np.any(np.abs(v) >= o.saturation_fraction * self.full_range):
            if self.sat_n == 0:
                self.sat_t0 = t
            self.sat_n += 1
        else:
            self.sat_n = 0
        peak = float(np.max(np.abs(v)))
        norm = peak * float(np.linalg.norm(v / peak)) if 0.0 < peak < 1e150 else peak
        if norm > self.limit:
            if self.high_t0 is None:
                self.high_t0 = t
        else:
            self.high_t0 = None
        if self.stuck_check and o.stuck_samples > 0 and self.same_n >= o.stuck_samples:
            return ("stuck", self.same_t0, "")
        if o.saturation_samples > 0 and self.sat_n >= o.saturation_samples:
            return ("saturated", self.sat_t0, "")
        if self.high_t0 is not None and t - self.high_t0 >= o.implausible_hold_s * imu_monitor.NS:
            return ("implausible", self.high_t0, "")
        return None


_AXIS = st.one_of(st.floats(-3.0, 3.0), st.floats(-40.0, 40.0), st.sampled_from(
    [0.0, -0.0, 34.9, 35.0, 3.5, 1e200, -1e200, float("inf"), float("nan")]))


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.tuples(_AXIS, _AXIS, _AXIS), st.integers(1, 30)), min_size=1,
                max_size=12))
def test_the_plain_float_checks_decide_as_the_numpy_ones(runs):
    """Runs of repeated samples (stuck), values at and beyond the range (saturated, overflow,
    inf, NaN) and above the plausible rate: the same decisions, onsets and recoveries."""
    o = ImuMonitorOptions(stuck_samples=5, saturation_samples=3, implausible_hold_s=0.05,
                          recovery_s=0.1)
    args = (imu_monitor.GYRO, o, 35.0, 3.5, "rad/s", True)
    new, ref = imu_monitor._Channel(*args), _NumpyChannel(*args)
    t = 0
    for value, n in runs:
        v = np.array(value, float)
        for _ in range(n):
            t += 5_000_000
            a, b = new.update(t, v.copy()), ref.update(t, v.copy())
            assert (a is None) == (b is None), (t, value)
            if a is not None:
                assert (a.faulty, a.check, a.onset_t_ns) == (b.faulty, b.check, b.onset_t_ns)
            assert new.faulty == ref.faulty


# -- the signed mean-shift test of the ILS beams -------------------------------------------
def test_ils_mean_shift_catches_a_one_signed_error_the_chi_square_window_misses():
    from fusion.factors import ils

    assert ils.MEAN_SHIFT_WINDOWS == (5, 10, 20) and ils.MEAN_SHIFT_LIMIT == 4.5
    # z = +1.0 twenty times: |sum| / sqrt(20) = 4.47, below 4.5; NIS sum 20: nothing
    m = IlsBeamMonitor(0, 0.0, window=20, tail=1e-3, readmit_tail=0.05)
    assert not any(m.consistency("gs", 1.0, 1.0)[0] for _ in range(20))
    # z = +1.1: the 20-window reaches 22 / sqrt(20) = 4.92 at the 20th attempt, while the NIS
    # sum (24.2) is far below the chi-square(20) limit (45.3)
    m = IlsBeamMonitor(0, 0.0, window=20, tail=1e-3, readmit_tail=0.05)
    out = [m.consistency("gs", 1.21, 1.1) for _ in range(20)]
    assert [r for r, _ in out] == [False] * 19 + [True]
    assert "the last 20 whitened innovations sum to +22.0, |sum| / sqrt(20) = 4.92 above 4.5" in out[-1][1]
    # the same magnitudes with alternating signs are white: never
    m = IlsBeamMonitor(0, 0.0, window=20, tail=1e-3, readmit_tail=0.05)
    assert not any(m.consistency("gs", 1.21, 1.1 * (-1) ** k)[0] for k in range(200))
    # five of -2.1: 10.5 / sqrt(5) = 4.70 at the fifth, before the window is even full
    m = IlsBeamMonitor(0, 0.0, window=20, tail=1e-3, readmit_tail=0.05)
    out = [m.consistency("loc", 4.41, -2.1) for _ in range(5)]
    assert [r for r, _ in out] == [False] * 4 + [True] and "sum to -10.5" in out[-1][1]
    # four of them, then a gap in the signed record (no z): the test starts again
    m = IlsBeamMonitor(0, 0.0, window=20, tail=1e-3, readmit_tail=0.05)
    for _ in range(4):
        m.consistency("loc", 4.41, -2.1)
    assert m.consistency("loc", 4.41, float("nan")) == (False, None)
    assert not any(m.consistency("loc", 4.41, -2.1)[0] for _ in range(4))


def test_ils_mean_shift_readmits_only_a_window_without_a_sign():
    m = IlsBeamMonitor(0, 0.0, window=20, tail=1e-3, readmit_tail=0.05)
    assert [m.consistency("gs", 4.41, -2.1)[0] for _ in range(5)][-1]
    # 20 calm attempts by the chi-square test (NIS sum 10 < 31.4) but all of one sign:
    # |sum| / sqrt(20) = 3.13 above 1.96, not readmitted (a bend passing through zero)
    assert all(m.consistency("gs", 0.5, -0.7)[0] for _ in range(25))
    # alternating signs: the 20-window's sum falls to 0 and the beam is readmitted
    out = [m.consistency("gs", 0.5, 0.7 * (-1) ** k) for k in range(20)]
    back = [k for k, (r, _) in enumerate(out) if not r]
    assert back and "readmitted" in out[back[0]][1]
    k = back[0]  # the window then holds 20 - (k + 1) of -0.7 and k + 1 alternating values
    total = -0.7 * (20 - (k + 1)) + sum(0.7 * (-1) ** j for j in range(k + 1))
    assert abs(total) / np.sqrt(20) < 1.96
    prev = -0.7 * (20 - k) + sum(0.7 * (-1) ** j for j in range(k))
    assert abs(prev) / np.sqrt(20) >= 1.96  # not one attempt earlier
    # without z (the caller gives none) the readmission is the chi-square window's alone
    m = IlsBeamMonitor(0, 0.0, window=20, tail=1e-3, readmit_tail=0.05)
    [m.consistency("gs", 2.3) for _ in range(20)]
    assert [m.consistency("gs", 1.0)[0] for _ in range(20)] == [True] * 19 + [False]


# -- the rate check against vision (GyroVisionCheck) ---------------------------------------
_R_BtoC = so3_exp([1.2, -0.3, 1.4])  # some camera mount
_R0 = so3_exp([0.1, 0.05, 2.0])  # the initial attitude B -> R


def _rate_scene(rng, seconds, omega_true, offset=np.zeros(3), onset_s=1e9, sigma_rad=2e-3,
                every=20):
    """(kind, t_ns, payload) events in arrival order: 200 Hz gyro at a constant true body rate
    (the true attitude ``R0 Exp(omega t)``, exact), the gyro reading ``omega + offset`` from
    ``onset_s``, and every ``every``-th sample a vision fix of that attitude with an error of
    ``sigma_rad`` per axis (camera tangent) arriving 70 ms after its capture."""
    n = int(seconds * 200)
    events = []
    for k in range(n):
        t = k * DT
        w = omega_true + (offset if t >= onset_s * 1e9 else 0.0) + 1e-4 * rng.standard_normal(3)
        events.append((t, 0, ("imu", w)))
        if k % every == 0 and k > 0:
            R_BtoR = _R0 @ so3_exp(omega_true * (t / 1e9))
            R_CtoR = R_BtoR @ _R_BtoC.T @ so3_exp(sigma_rad * rng.standard_normal(3))
            events.append((t + 70_000_000, 1, ("fix", t, R_CtoR)))
    events.sort(key=lambda e: (e[0], e[1]))
    return events


def _run_rate(events, sigma_rad=2e-3, bias_sigma=1e-3, check=None):
    check = check or imu_monitor.GyroVisionCheck()
    trips = []
    for t, _, (kind, *p) in events:
        if kind == "imu":
            check.gyro(t, p[0])
        else:
            r = check.fix("cam", p[0], p[1], np.eye(3) * sigma_rad ** 2, _R_BtoC, bias_sigma)
            if r is not None:
                trips.append((t, r))
    return check, trips


def test_so3_log_inverts_so3_exp():
    rng = np.random.default_rng(20)
    for _ in range(200):
        v = rng.standard_normal(3)
        v *= rng.uniform(1e-9, 3.0) / np.linalg.norm(v)
        np.testing.assert_allclose(imu_monitor.so3_log(so3_exp(v)), v, rtol=0, atol=1e-9)


def test_rate_check_integrates_the_held_gyro_samples_exactly():
    # samples held over [t_k, t_k+1); the attitude at a time between samples integrates the
    # held sample's part: the product of Exp(omega_k dt_k), compared with so3_exp
    rng = np.random.default_rng(21)
    c = imu_monitor.GyroVisionCheck()
    ws = [rng.uniform(-1, 1, 3) for _ in range(50)]
    for k, w in enumerate(ws):
        c.gyro(k * DT, w)
    R = c._integrate_to(0)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-15)
    t_a = 10 * DT + 1_234_567  # inside the 11th interval
    expected = np.eye(3)
    for k in range(10):
        expected = expected @ so3_exp(ws[k] * DT / 1e9)
    expected = expected @ so3_exp(ws[10] * 1_234_567 / 1e9)
    np.testing.assert_allclose(c._integrate_to(t_a), expected, rtol=0, atol=1e-12)
    t_b = 30 * DT + 17  # continues from t_a: the rest of the 11th interval, then whole ones
    expected = expected @ so3_exp(ws[10] * (DT - 1_234_567) / 1e9)
    for k in range(11, 30):
        expected = expected @ so3_exp(ws[k] * DT / 1e9)
    expected = expected @ so3_exp(ws[30] * 17 / 1e9)
    np.testing.assert_allclose(c._integrate_to(t_b), expected, rtol=0, atol=1e-12)
    assert c._integrate_to(t_a) is None  # before the integrated time: out of order
    assert c._integrate_to(60 * DT) is None  # after the last sample


def test_rate_check_is_quiet_on_a_turning_aircraft_and_finds_an_offset_within_half_a_second():
    rng = np.random.default_rng(22)
    omega = np.array([0.02, -0.01, 0.05])  # a steady turn: the gyro and the camera agree
    check, trips = _run_rate(_rate_scene(rng, 20.0, omega))
    assert trips == [] and check.fixes_used == 199 and check.max_statistic < imu_monitor.RATE_LIMIT
    offset = np.array([0.0, 0.0, 0.3])
    check, trips = _run_rate(_rate_scene(rng, 10.0, omega, offset, onset_s=6.0))
    (t, r), = trips
    assert 6.3e9 <= r.t_ns <= 6.5e9  # three fixes after the onset, confirmed by the next
    np.testing.assert_allclose(r.rate_BinB_radps, offset, atol=0.02)
    assert abs(r.onset_t_ns - 6.0e9) <= 0.1e9 and r.statistic > imu_monitor.RATE_LIMIT
    assert "deg/s in body axes against camera 'cam'" in r.detail
    assert check.fix("cam", 9_000_000_000, np.eye(3), np.eye(3), _R_BtoC, 1e-3) is None  # latched
    # a small offset takes longer, but is found; below the noise it is not
    _, trips = _run_rate(_rate_scene(rng, 12.0, omega, np.array([0.02, 0.0, 0.0]), onset_s=6.0))
    assert trips and trips[0][1].t_ns < 7.5e9
    _, trips = _run_rate(_rate_scene(rng, 12.0, omega, np.array([0.001, 0.0, 0.0]), onset_s=6.0))
    assert trips == []


def test_rate_check_does_not_blame_the_gyro_for_a_vision_fault():
    rng = np.random.default_rng(23)
    omega = np.array([0.0, 0.0, 0.08])
    events = _rate_scene(rng, 10.0, omega)
    # one fix 10 degrees off (a false detection): the ramp needs three fixes after its onset,
    # and the residual says the fixes do not fit one rate
    k = [i for i, e in enumerate(events) if e[2][0] == "fix"][50]
    t, order, (_, t_c, R) = events[k]
    events[k] = (t, order, ("fix", t_c, R @ so3_exp([0.0, 0.17, 0.0])))
    check, trips = _run_rate(events)
    assert trips == []
    # a frozen camera during the turn: the same fix again and again is not a measurement
    events = _rate_scene(rng, 10.0, omega)
    fixes = [i for i, e in enumerate(events) if e[2][0] == "fix"]
    held = events[fixes[40]][2][2]
    for i in fixes[40:]:
        t, order, (_, t_c, _) = events[i]
        events[i] = (t, order, ("fix", t_c, held))
    check, trips = _run_rate(events)
    assert trips == [] and check.fixes_repeated == len(fixes) - 41


def test_rate_check_counts_bad_fixes_without_raising():
    c = imu_monitor.GyroVisionCheck()
    for k in range(100):
        c.gyro(k * DT, np.zeros(3))
    c.gyro(100 * DT, [float("nan")] * 3)  # not integrated
    c.gyro(50 * DT, np.zeros(3))  # not newer
    c.gyro(101 * DT, "abc")  # not a vector
    bad = [(np.full((3, 3), np.nan), np.eye(3)), (np.eye(3), np.zeros((3, 3))),
           (np.eye(3), -np.eye(3)), (np.eye(2), np.eye(3)), (np.eye(3), np.full((3, 3), np.inf)),
           (np.eye(3), np.eye(3) * 1e-300), (np.eye(3), np.eye(3) * 1e300)]
    for R, P in bad:
        assert c.fix("cam", 10 * DT, R, P, _R_BtoC, 1e-3) is None
    assert c.fixes_skipped == len(bad) and c.fixes_used == 0
    assert c.fix("cam", 200 * DT, np.eye(3), np.eye(3) * 1e-6, _R_BtoC, 1e-3) is None  # ahead of the gyro
    assert c.fixes_skipped == len(bad) + 1


def test_the_monitor_takes_the_fix_record_values_and_counts_unusable_ones():
    from datasets.frames import R_from_quat_wxyz, quat_wxyz_from_R

    rng = np.random.default_rng(24)
    for _ in range(50):  # the quaternion convention is the records' (w, x, y, z)
        q = rng.standard_normal(4)
        np.testing.assert_allclose(imu_monitor._quat_matrix(tuple(q)), R_from_quat_wxyz(q),
                                   rtol=0, atol=1e-12)
    mon = ImuMonitor(ImuMonitorOptions())
    _feed(mon, _noisy(rng, 100))
    assert not mon.faulty
    q = quat_wxyz_from_R(_R0 @ _R_BtoC.T)
    bad = [(np.zeros(4), np.eye(6)), ([float("nan")] * 4, np.eye(6)), (q[:3], np.eye(6)),
           (q, np.eye(3)), (q, "abc"), ("abcd", np.eye(6)), (None, np.eye(6))]
    for qq, P in bad:
        assert mon.vision_fix("cam", 50 * DT, qq, P, 1.0, _R_BtoC, 1e-3) is None
    assert mon.rate.fixes_skipped == len(bad) and mon.rate.fixes_used == 0
    assert mon.vision_fix("cam", 50 * DT, q, np.eye(6) * 1e-6, 1.0, _R_BtoC, 1e-3) is None
    assert mon.rate.fixes_used == 1
    off = ImuMonitor(ImuMonitorOptions(enabled=False))
    assert off.vision_fix("cam", 0, q, np.eye(6), 1.0, _R_BtoC, 1e-3) is None and off.rate.fixes_used == 0
