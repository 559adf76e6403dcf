"""Bad measurements into NavigationFilter.push: counted rejections, the filter carrying on with a
finite estimate, the valid sensors still fused."""
import dataclasses
import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from datasets.records import GnssFix, ImuSample, VisionFix
from fuzz import corpus
from fuzz.targets import approach, mutate_records, new_filter, run_filter

from .conftest import failures_by_class


def _quick_cases():
    """Every absurd magnitude and an eighth of the other cases (every input class), for
    `make test`; ``python -m fuzz table filter`` runs all of them."""
    cases = list(corpus.filter_cases(quick=True))
    return [c for k, c in enumerate(cases) if k % 8 == 0 or "absurd" in c.input_class]


def test_bad_measurements_are_rejected_and_the_filter_carries_on():
    failures, rows = failures_by_class(iter(_quick_cases()))
    assert not failures, failures
    assert len(rows) == 4 and sum(r.tried for r in rows.values()) >= 20


def test_clock_restarts_and_imu_gaps_reinitialise():
    # were: after an IMU gap of 2 s the filter dead-reckoned on the held sample, ended 20 m off
    # and gated every good fix out; after a clock restart every IMU sample was "backwards"
    # and no estimate came out again
    failures, rows = failures_by_class(corpus.clock_cases())
    assert not failures, failures


def test_objects_that_are_not_records():
    failures, rows = failures_by_class(list(corpus.push_garbage_cases())[:2])
    assert not failures, failures


def test_a_stuck_gyro_does_not_bend_the_estimate_silently():
    # was: the gyro stuck at 30 rad/s (inside the absurd-value bound) was integrated; the
    # estimate ended 340 m off with most aids gated out and no event. Now the IMU monitor
    # (fusion.imu_monitor) declares the gyro stuck after 20 bit-identical samples (event
    # imu_fault), bridges it by a zero-rate model with inflated noise and re-initialises from
    # the aids: end error ~0.02 m, every aid fused at >= 90 % of its nominal count
    failures, _ = failures_by_class(corpus.imu_fault_cases())
    assert not failures, failures


def _fixes_with(**changes):
    recs, _, _ = approach()
    return [dataclasses.replace(r, **changes) if isinstance(r, GnssFix) else r for r in recs]


def test_absurd_gnss_altitude_is_rejected_not_initialised_on():
    # was: a fix at -100 km initialised the filter there; every good measurement then failed
    # the gate and the estimate stayed 1e5 m off without a word
    out = run_filter(_fixes_with(height_m=-1e5))
    assert out.rejected("gnss").get("bad_value", 0) > 0 and out.fused("gnss") == 0
    assert out.estimates  # initialised from vision instead
    assert all(abs(e.p_BinN_m[2]) < 1e3 for e in out.estimates)


def test_huge_gnss_velocity_is_rejected_without_overflow():
    # was: RuntimeWarning "overflow encountered in dot" from the speed check
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        f = new_filter()
        recs, _, _ = approach()
        fix = next(r for r in recs if isinstance(r, GnssFix))
        out = f.push(dataclasses.replace(fix, v_inN_mps=np.array([1e300, 0.0, 0.0])))
    assert [o.reason for o in out if hasattr(o, "reason")] == ["bad_value"]


@pytest.mark.parametrize("change", [
    {"cov_pose": np.eye(6) * 1e-300},  # was: GTSAM IndeterminateLinearSystem out of push
    {"p_CinR_m": np.array([1e9, -1e9, 1e9])},  # was: the same, after initialising there
])
def test_degenerate_vision_fixes_are_rejected(change):
    recs, _, _ = approach()
    stream = [dataclasses.replace(r, **change) if isinstance(r, VisionFix) else r for r in recs]
    out = run_filter(stream)
    assert out.fused("vision") == 0 and out.rejected("vision").get("bad_value", 0) > 0
    assert out.estimates  # from GNSS


@settings(max_examples=8, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(min_size=4, max_size=48))
def test_property_any_damaged_stream(data):
    stream, _ = mutate_records(approach()[0], data)
    run_filter(stream)  # raises Finding when push raises or an estimate is not finite


def test_nan_that_the_records_refuse_is_a_clear_error():
    recs, _, _ = approach()
    imu = next(r for r in recs if isinstance(r, ImuSample))
    with pytest.raises(ValueError, match="f_BinB_mps2 must be finite"):
        dataclasses.replace(imu, f_BinB_mps2=np.array([math.nan, 0.0, 0.0]))
