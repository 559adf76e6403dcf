"""IMU-fault monitoring (fusion.imu_monitor) and the ILS beam checks (fusion.factors.ils):
each check with known answers, then through NavigationFilter and EkfFilter."""
import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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


def test_a_plausible_gyro_offset_trips_the_consequence_check_and_the_estimate_comes_back():
    # 0.3 rad/s on the yaw gyro from 6 s: not stuck, not implausible; vision and GNSS
    # velocity are gated out together (baro and ILS do not see the yaw)
    from fusion.outputs import FilterEvent, StateEstimate
    from fuzz import corpus
    from fuzz.targets import run_filter

    nom = corpus.nominal()
    bias = np.array([0.0, 0.0, 0.3])
    stream = corpus._span(corpus.ImuSample, 6.0, 100.0, lambda r: dataclasses.replace(
        r, omega_BinB_radps=r.omega_BinB_radps + bias))(list(nom.records))
    out = run_filter(stream)
    kinds = [o.kind for o in out.outputs if isinstance(o, FilterEvent)]
    assert "imu_suspect" in kinds and "imu_fault" not in kinds
    last = out.estimates[-1]
    assert isinstance(last, StateEstimate) and last.t_ns > 15.0e9
    assert np.linalg.norm(last.p_BinN_m - nom.truth[last.t_ns].p_BinN_m) < 1.0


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
                  and o.kind in ("imu_fault", "imu_suspect", "ils_stuck", "ils_consistency")]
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
