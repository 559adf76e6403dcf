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
