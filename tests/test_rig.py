"""runwaynav.rig: which runway and cameras a log is flown against."""
from __future__ import annotations

import numpy as np
import pytest

from datasets.errors import ConfigError
from datasets.records import GnssFix, GnssFixType
from datasets.runway import SITE_RUNWAY_NAME, site_runway
from runwaynav.rig import rig_for_log


def _fix(t_ns: int, lat: float, fix_type=GnssFixType.FIX_3D) -> GnssFix:
    return GnssFix(t_ns=t_ns, arrival_t_ns=t_ns, lat_deg=lat, lon_deg=149.0, height_m=600.0,
                   v_inN_mps=np.zeros(3), h_acc_m=1.0, v_acc_m=2.0, vel_acc_mps=0.2,
                   fix_type=fix_type)


def test_scenario_in_the_metadata_gives_its_runway_and_cameras():
    rig = rig_for_log({"scenario": "septfonds-wide", "runway": "septfonds"})
    assert rig.runway.name == "septfonds" and set(rig.cameras) == {"wide"} and not rig.site


def test_given_runway_wins_over_the_metadata():
    rig = rig_for_log({"scenario": "septfonds-wide", "runway": "septfonds"}, runway="loan09")
    assert rig.runway.name == "loan09" and "given" in rig.note


def test_no_runway_anchors_a_site_frame_at_the_first_3d_fix():
    recs = [_fix(1_000, -35.0, GnssFixType.FIX_2D), _fix(2_000, -35.1), _fix(3_000, -35.2)]
    rig = rig_for_log({}, recs)
    assert rig.site and rig.runway.name == SITE_RUNWAY_NAME and rig.runway.ils is None
    frame = rig.runway.frame
    # the origin of N is the first 3-D fix: that fix maps to (0, 0, 0)
    np.testing.assert_allclose(frame.geodetic_to_ned(-35.1, 149.0, 600.0), 0.0, atol=1e-6)
    assert "-35.1000000" in rig.note


def test_nothing_to_anchor_the_frame_is_a_clear_error():
    with pytest.raises(ConfigError, match="no runway"):
        rig_for_log({}, [_fix(1_000, -35.0, GnssFixType.NO_FIX)])


def test_site_runway_round_trips_heading_into_range():
    assert site_runway(10.0, 20.0, 5.0, heading_deg=-90.0).heading_deg == pytest.approx(270.0)
