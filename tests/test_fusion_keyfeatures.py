"""The noiseless run with the key-features coupling (issue 5: "estimate equals truth within 1 cm /
0.01 deg"), for both vision attachments: the fixture of ``tests/test_fusion.py`` (``septfonds-wide``
from 400 m, no noise) with ``vision_coupling = key-features``.

The key-features factor is exact at the truth and carries the pose fix's information
(``tests/test_fusion_factors.py``), but one Gauss-Newton step of it is exact only to second order
in the linearisation point's error, where the pose factor's step is exact from anywhere. The
filter starts from the GNSS initialisation (attitude from levelling, yaw from the ground track:
4.5 deg off here); ISAM2's partial relinearisation check (every 10th update, walking from the
newest node) would leave the first nodes linearised at the initial attitude until they leave the
window, 3-7 cm off for ~10 s. The first updates after a start relinearise every variable
(``FusionOptions.relinearize_at_start``, default), which makes the run exact (docs/fusion.md,
"Noiseless"); finer relinearisation thresholds reach the same from the first check on.
"""
from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
import pytest

from datasets.frames import R_from_quat_wxyz, so3_log
from datasets.scenario import load_scenario
from datasets.simulator import simulate
from fusion.filter import NavigationFilter
from fusion.options import Attachment, FusionOptions, VisionCoupling
from fusion.outputs import FilterEvent, SmoothedState, StateEstimate

NS = 1_000_000_000
#: the issue's target, on the smoothed nodes after convergence
TOL_M, TOL_DEG = 0.01, 0.01
#: "after convergence": this long after the initialisation
SETTLE_S = 2.0


@functools.lru_cache(maxsize=1)
def _noiseless():
    return simulate(replace(load_scenario("septfonds-wide"), start_distance_m=400.0, noise=False))


@functools.lru_cache(maxsize=4)
def _run(attachment: str, relinearize_threshold: float, at_start: bool = True):
    res = _noiseless()
    sc = res.scenario
    options = FusionOptions(vision_coupling=VisionCoupling.KEY_FEATURES,
                            vision_attachment=Attachment(attachment),
                            relinearize_threshold=relinearize_threshold,
                            relinearize_at_start=at_start)
    cameras = {c.camera.name: c.camera for c in sc.cameras}
    f = NavigationFilter(options, sc.runway, res.metadata, cameras)
    outs = []
    for r in res.records:
        outs += f.push(r)
    outs += f.finish()
    return res, f, outs


def _errors_after(outs, res, kind, settle_s: float) -> tuple[np.ndarray, np.ndarray]:
    """|position error| (m) and |attitude error| (deg) of the ``kind`` outputs on truth samples
    at least ``settle_s`` after the initialisation."""
    (t0,) = [o.t_ns for o in outs if isinstance(o, FilterEvent) and o.kind == "initialised"]
    truth = {t.t_ns: t for t in res.truth}
    dp, dth = [], []
    for o in outs:
        if isinstance(o, kind) and o.t_ns in truth and o.t_ns >= t0 + settle_s * NS:
            tr = truth[o.t_ns]
            dp.append(np.linalg.norm(o.p_BinN_m - tr.p_BinN_m))
            dR = R_from_quat_wxyz(o.q_BtoN_wxyz).T @ R_from_quat_wxyz(tr.q_BtoN_wxyz)
            dth.append(np.degrees(np.linalg.norm(so3_log(dR))))
    return np.array(dp), np.array(dth)


def _check_exact(attachment: str, relinearize_threshold: float, at_start: bool = True) -> None:
    res, f, outs = _run(attachment, relinearize_threshold, at_start)
    (how,) = [o.message for o in outs if isinstance(o, FilterEvent) and o.kind == "initialised"]
    assert "GNSS" in how  # the start the figures are of
    assert f.counts["vision"]["fused"] > 100
    for sensor, c in f.counts.items():
        assert set(c["rejected"]) <= {"before_initialisation"}, (sensor, c)
    dp, dth = _errors_after(outs, res, SmoothedState, SETTLE_S)
    assert len(dp) > 60  # every grid node after the settling time
    assert dp.max() < TOL_M and dth.max() < TOL_DEG, (dp.max(), dth.max())


@pytest.mark.parametrize("attachment", ["split", "predict"])
def test_noiseless_key_features_run_within_the_target_with_fine_relinearisation(attachment):
    """ISAM2's check only (``relinearize_at_start`` off) with ``relinearize_threshold = 0.05``
    (pose 1e-3 rad / 0.05 m): the first nodes are
    relinearised at the first check (t = 1 s) and every smoothed node after 2 s is within
    1 cm / 0.01 deg (measured: split 6e-5 m / 5e-5 deg, predict 5.7e-3 m / 1.5e-3 deg: the
    nodes made in the first second keep their sub-threshold linearisation points)."""
    _check_exact(attachment, 0.05, at_start=False)


@pytest.mark.parametrize("attachment", ["split", "predict"])
def test_noiseless_key_features_run_gives_the_truth_back(attachment):
    """The defaults (``relinearize_threshold = 0.5``): exact because the first updates after
    the start relinearise every variable (``fusion.graph.FixedLagIsam2.update``); before that,
    2 s after the start, split 0.028 m / 0.017 deg, predict 0.072 m / 0.0096 deg."""
    _check_exact(attachment, FusionOptions().relinearize_threshold)


def test_the_current_state_follows_with_fine_relinearisation():
    """The output predictor (IMU rate, from the newest node) after convergence, split
    attachment: within the target too."""
    res, _, outs = _run("split", 0.05)
    dp, dth = _errors_after(outs, res, StateEstimate, SETTLE_S)
    assert len(dp) > 2000
    assert dp.max() < TOL_M and dth.max() < TOL_DEG, (dp.max(), dth.max())
