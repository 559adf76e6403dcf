"""The filter under fault models: an estimate to the end, finite, with its NEES reported (the
whole table: ``python -m fuzz table faults``, docs/reliability.md)."""
import math

import pytest

from fuzz import corpus

#: one fault per sensor family; the rest run in ``python -m fuzz table faults``
SAMPLE = ["gnss-garbage", "gnss-loss", "gnss-spoofing", "ils-loss", "baro-drift",
          "vision-false-detections"]


def test_every_builtin_fault_scenario_builds():
    names = [n for n, faults in corpus.fault_scenarios()]
    assert set(SAMPLE) <= set(names) and len(names) >= 20
    assert all(faults for n, faults in corpus.fault_scenarios() if n != "nominal")


@pytest.mark.parametrize("name", SAMPLE)
def test_filter_keeps_estimating_under_the_fault(name):
    (run,) = corpus.fault_runs([name])  # raises Finding on NaN, a crash or a bad covariance
    assert run.to_the_end, run
    assert math.isfinite(run.end_error_m) and run.samples > 0 and run.nees_mean is not None


#: chi-square(6) 97.5 % point: the NEES mean of an honest covariance stays well below it
NEES_HIGH = 14.45


@pytest.mark.parametrize("name", ["ils-beam-bends", "ils-glideslope-frozen"])
def test_ils_faults_leave_the_covariance_honest(name):
    # was: NEES mean 11.3 (beam bends, 0.73 of the nodes inside the 95 % band) and 15.2
    # (frozen glide slope, 0.60): the correlated / stuck DDM was fused as white noise. Now the
    # windowed consistency test and the stuck-value check of each beam
    # (fusion.factors.ils.IlsBeamMonitor) reject it. With the detector-like correlated vision
    # error (simulator default) and the vision-error state (filter default) the bends leaked
    # through the windowed test alone (NEES 13.2, 0.53 inside, max error 0.54 m: strict xfail,
    # issue 8): the signed mean-shift test of the whitened innovations rejects them 0.7 s
    # earlier and keeps a one-signed beam out across the bend's zero crossing
    (run,) = corpus.fault_runs([name])
    assert run.to_the_end and run.nees_mean is not None
    assert run.nees_mean < 8.0 and run.nees_inside_95 >= 0.85, run
    assert run.max_error_m < 0.45, run


def test_baro_drift_leaves_the_covariance_honest():
    # was (issue 8, 2026-12-15): NEES mean 12.2, 0.60 of the nodes inside the 95 % band (no
    # fault: 6.6, 1.00): the 0.5 m/s drift was partly followed by the bias state and the
    # height, each innovation inside the gate (whitened +2..+4, all of one sign). Now the
    # barometer's windowed consistency and signed mean-shift test (IlsBeamMonitor keyed "baro",
    # fusion.factors.baro) rejects it 1.2 s after the onset: 6.7, 1.00
    (run,) = corpus.fault_runs(["baro-drift"])
    assert run.to_the_end and run.nees_mean is not None
    assert run.nees_mean < 8.0 and run.nees_inside_95 >= 0.85, run
    assert run.max_error_m < 0.45, run


def test_gnss_spoofing_is_rejected_and_leaves_the_covariance_honest():
    # was: NEES mean 11.5 (0.73 of the nodes inside the 95 % band), max error after the onset
    # 0.94 m: the slow GNSS error state absorbed the coherent pull-off, the position passed
    # the gate until 5.6 s after the onset and the velocity (gated from 1.4 s) was dragged
    # east (0.52 m/s against a 0.026 m/s sigma). Now the receiver's consistency test
    # (fusion.factors.gnss.GnssReceiverMonitor) rejects it 1.8 s after the onset
    (run,) = corpus.fault_runs(["gnss-spoofing"])
    assert run.to_the_end and run.nees_mean is not None
    assert run.nees_mean < 8.0 and run.nees_inside_95 >= 0.9, run
    assert run.max_error_m < 0.6, run


def test_gnss_spoofing_rejects_the_receiver_only_against_vision_or_ils():
    from datasets.records import CameraExposure, IlsDeviation, VisionFix
    from fusion.outputs import AidStatus, FilterEvent
    from fuzz.targets import run_filter

    stream, onset = corpus.fault_stream("gnss-spoofing")
    out = run_filter(stream, "spoofed")
    events = [o for o in out.outputs if isinstance(o, FilterEvent) and o.kind == "gnss_consistency"]
    assert events and "GNSS receiver inconsistent" in events[-1].message, events
    t_reject = events[0].t_ns
    assert onset + 0.5e9 < t_reject < onset + 3e9, (t_reject - onset) / 1e9
    after = [o for o in out.outputs if isinstance(o, AidStatus)
             and o.sensor in ("gnss", "gnss_velocity") and o.t_ns > t_reject and o.innovation.size]
    assert len(after) > 40 and all(o.reason == "inconsistent" for o in after), after[:3]
    assert not any("readmitted" in e.message for e in events)
    # against the IMU alone an inconsistency is as much the IMU's as the receiver's (log171's
    # saturated last seconds): without vision and ILS the test rejects nothing
    stream, _ = corpus.fault_stream("gnss-spoofing", drop=(VisionFix, CameraExposure, IlsDeviation))
    out = run_filter(stream, "spoofed, GNSS + IMU + baro only")
    assert out.fused("gnss") > 0
    assert not any(isinstance(o, AidStatus) and o.reason == "inconsistent" for o in out.outputs)
