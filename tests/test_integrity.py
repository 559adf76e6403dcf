"""The integrity monitor: the maths against hand computations, options, and end-to-end runs of
the bank on simulated approaches (nominal, GNSS loss, GNSS step and ramp, baro step, ILS beam
bends and glide-slope bias)."""
import functools
import json
import math
import statistics
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, strategies as st

from datasets.errors import ConfigError
from datasets.frames import R_from_euler, quat_wxyz_from_R
from datasets.records import GnssFix, GnssFixType, ImuSample
from datasets.scenario import load_scenario
from datasets.simulator import simulate
from faults.context import context_for_simulation
from faults.models import BaroStep, BeamBends, GnssRamp, GnssStep, IlsBias, Window, apply_faults
from fusion import evaluation
from fusion.integrity import (
    ALERT_LIMITS, EXCLUDED_REASON, GnssConsistency, GnssRampTest, InnovationWindow,
    IntegrityMonitor, IntegrityOptions, coefficients, load_integrity_options, position_in_runway,
    protection_levels, ramp_glr, separation,
)
from fusion.options import FusionOptions
from fusion.outputs import (
    AidStatus, IntegrityEvent, IntegrityStatus, StateEstimate, integrity_json_schema,
)

NS = 1_000_000_000
START_M = 750.0  # runs start here; faults begin at 600 m; vision appears at ~430 m
ONSET_M = 600.0
Q_INV = statistics.NormalDist().inv_cdf  # an implementation independent of scipy


def _qinv(p):
    """Q^-1(p): the upper-tail quantile of N(0, 1)."""
    return -Q_INV(p)


# --------------------------------------------------------------------------------------------
# maths
# --------------------------------------------------------------------------------------------
def test_alert_limits_of_the_operations():
    assert ALERT_LIMITS["lpv-200"] == (40.0, 35.0)
    assert ALERT_LIMITS["gls-cat-i"] == (40.0, 10.0)
    assert IntegrityOptions().limits_m == (40.0, 35.0)
    assert IntegrityOptions(operation="gls-cat-i").limits_m == (40.0, 10.0)
    assert IntegrityOptions(operation="user", hal_m=12.0, val_m=4.0).limits_m == (12.0, 4.0)


def test_coefficients_against_a_hand_computation():
    # 4 sub-solutions, I = 1e-7, P_FA = 4e-6, p = 1e-4 per sensor:
    # K_fa = Q^-1(4e-6 / 24); horizontal axes I/4, vertical I/2, each split over 5 hypotheses
    c = coefficients(4, 1e-7, 4e-6, 1e-4)
    assert c.k_fa == pytest.approx(_qinv(4e-6 / 24), rel=1e-9)
    assert c.k_fa == pytest.approx(5.1036, abs=1e-3)  # tables: Q(5.10) = 1.70e-7
    for q, share in enumerate((2.5e-8, 2.5e-8, 5e-8)):
        assert c.k_ff[q] == pytest.approx(_qinv(share / 10), rel=1e-9)
        assert c.k_md[q] == pytest.approx(_qinv(share / (10 * 1e-4)), rel=1e-9)
    assert c.k_ff[2] == pytest.approx(5.7307, abs=1e-3)  # Q^-1(5e-9)
    assert c.k_md[2] == pytest.approx(3.8906, abs=1e-3)  # Q^-1(5e-5)
    # a fault so unlikely that it needs no missed-detection margin: K_md = Q^-1(1/2) = 0
    assert coefficients(1, 1e-3, 4e-6, 1e-6).k_md == (0.0, 0.0, 0.0)


def test_separation_and_protection_levels_by_hand():
    k = coefficients(2, 1e-7, 4e-6, 1e-4)
    x0, P0 = np.zeros(3), np.diag([1.0, 4.0, 0.25])
    # sub a: larger on every axis; sub b: the same as the published on the longitudinal axis
    sa = separation(x0, P0, np.array([1.0, -2.0, 0.5]), np.diag([2.0, 8.0, 1.0]), k.k_fa, 0.1)
    sb = separation(x0, P0, np.array([0.0, 0.0, 0.1]), np.diag([5.0, 4.0, 0.5]), k.k_fa, 0.1)
    np.testing.assert_allclose(sa.dx_m, [-1.0, 2.0, -0.5])
    np.testing.assert_allclose(sa.sigma_ss_m, [1.0, 2.0, math.sqrt(0.75)])
    np.testing.assert_allclose(sb.sigma_ss_m, [2.0, 0.1, 0.5])  # floor on the longitudinal
    # the relative floor: sigma_ss >= 0.45 sigma_j (longitudinal 0.45 * 2; vertical sqrt(0.25)
    # = 0.5 > 0.45 sqrt(0.5); P_j < P_0 is floored the same way)
    sr = separation(x0, P0, np.zeros(3), np.diag([5.0, 4.0, 0.5]), k.k_fa, 0.1, 0.45)
    np.testing.assert_allclose(sr.sigma_ss_m, [2.0, 0.9, 0.5])
    sn = separation(x0, P0, np.zeros(3), np.diag([0.5, 4.0, 0.2]), k.k_fa, 0.1, 0.45)
    np.testing.assert_allclose(sn.sigma_ss_m, [0.45 * math.sqrt(0.5), 0.9, 0.45 * math.sqrt(0.2)])
    np.testing.assert_allclose(sa.threshold_m, k.k_fa * sa.sigma_ss_m)
    assert sa.ratio == pytest.approx(max(1 / k.k_fa, 2 / (2 * k.k_fa), 0.5 / (math.sqrt(0.75) * k.k_fa)))
    hpl, vpl, pl = protection_levels(np.sqrt(np.diag(P0)), [sa, sb], k)
    by_hand = []
    for q, (s0, ssa, sja, ssb, sjb) in enumerate([(1, 1, math.sqrt(2), 2, math.sqrt(5)),
                                                  (2, 2, math.sqrt(8), 0.1, 2),
                                                  (0.5, math.sqrt(0.75), 1, 0.5, math.sqrt(0.5))]):
        by_hand.append(max(k.k_ff[q] * s0, k.k_fa * ssa + k.k_md[q] * sja,
                           k.k_fa * ssb + k.k_md[q] * sjb))
    np.testing.assert_allclose(pl, by_hand, rtol=1e-12)
    assert hpl == pytest.approx(math.hypot(by_hand[0], by_hand[1]))
    assert vpl == pytest.approx(by_hand[2])


@given(st.lists(st.tuples(st.floats(0.01, 20), st.floats(0.01, 20), st.floats(0.01, 20),
                          st.floats(-30, 30)), min_size=1, max_size=5),
       st.floats(0.01, 10), st.integers(1, 5))
def test_protection_level_bounds_every_hypothesis(subs, s0, n):
    """PL >= the fault-free bound and >= T_j + K_md sigma_j for every sub-solution, and an
    error |e_0| <= |e_j| + |dx_j| within K_md sigma_j of sub j while undetected is covered."""
    k = coefficients(n, 1e-7, 4e-6, 1e-4)
    sigma0 = np.full(3, s0)
    seps = []
    for a, b, c, dx in subs:
        Pj = np.diag([s0 ** 2 + a ** 2, s0 ** 2 + b ** 2, s0 ** 2 + c ** 2])
        seps.append(separation(np.zeros(3), np.diag(sigma0 ** 2), np.full(3, dx), Pj, k.k_fa, 0.05))
    hpl, vpl, pl = protection_levels(sigma0, seps, k)
    assert np.all(pl >= np.asarray(k.k_ff) * sigma0 - 1e-12)
    for s in seps:
        assert np.all(pl >= s.threshold_m + np.asarray(k.k_md) * s.sigma_sub_m - 1e-12)
        undetected = np.abs(s.dx_m) <= s.threshold_m
        worst_e0 = np.asarray(k.k_md) * s.sigma_sub_m + np.abs(s.dx_m)
        assert np.all(worst_e0[undetected] <= pl[undetected] + 1e-9)
    assert hpl >= max(pl[0], pl[1]) and vpl == pl[2]


@given(st.floats(-math.pi, math.pi), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5),
       st.lists(st.floats(0.01, 3.0), min_size=3, max_size=3))
def test_position_covariance_in_the_runway_axes(yaw, pitch, roll, sig):
    """Variance along each runway axis u equals u_B^T P_B u_B with u_B = R_BtoN^T R_NtoR^T e:
    the body-tangent translation block rotated into R, written another way."""
    runway = load_scenario("septfonds-wide").runway
    R_NtoR = np.asarray(runway.frame.R_NtoR, float)
    R_BtoN = R_from_euler(roll, pitch, yaw)
    A = np.random.default_rng(len(sig)).standard_normal((3, 3))
    P_t = A @ np.diag(np.square(sig)) @ A.T + 1e-3 * np.eye(3)
    cov = np.eye(6)
    cov[3:, 3:] = P_t
    p_N = np.array([-700.0, 12.0, -40.0])
    est = StateEstimate(0, p_N, np.zeros(3), quat_wxyz_from_R(R_BtoN), np.zeros(3), np.zeros(3),
                        0.0, 0, cov, np.eye(3))
    x, P = position_in_runway(est, R_NtoR)
    p_R = R_NtoR @ p_N
    np.testing.assert_allclose(x, [p_R[0], p_R[2], -p_R[1]], atol=1e-9)
    for q, e_R in enumerate((np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, -1.0, 0]))):
        u_B = R_BtoN.T @ R_NtoR.T @ e_R
        assert P[q, q] == pytest.approx(u_B @ P_t @ u_B, rel=1e-9)


def test_innovation_window_sums_and_expires():
    w = InnovationWindow(1.0, 1e-6)
    assert w.ratio(0) == (0.0, 0.0, 0)
    w.add(0, 4.0, 3)
    w.add(NS // 2, 2.0, 3)
    r, q, n = w.ratio(NS // 2)
    from scipy import stats
    assert (q, n) == (6.0, 6) and r == pytest.approx(6.0 / stats.chi2.isf(1e-6, 6))
    r, q, n = w.ratio(NS + NS // 4)  # the first left the window
    assert (q, n) == (2.0, 3)


def _fix(frame, t_s, p_N, v_N, h_acc=0.51, v_acc=0.81, vel_acc=0.05):
    lat, lon, h = frame.ned_to_geodetic(np.asarray(p_N, float))
    t = int(round(t_s * NS))
    return GnssFix(t, t + 110_000_000, float(lat), float(lon), float(h), np.asarray(v_N, float),
                   h_acc, v_acc, vel_acc, GnssFixType.DGPS, 12, True)


def test_gnss_consistency_against_a_closed_form():
    frame = load_scenario("septfonds-wide").runway.frame
    sb = np.array([0.5, 0.5, 0.8])
    g = GnssConsistency(frame, 1.0, 1e-5, sb, 120.0)
    v = np.array([30.0, -1.0, 1.5])
    p0 = np.array([-800.0, 10.0, -45.0])
    ratios = [g.add(_fix(frame, 0.2 * k, p0 + v * 0.2 * k, v)) for k in range(6)]
    assert ratios[0] is None and max(ratios[1:]) < 1e-6  # consistent: r = 0
    # the next fix 1 m north of where the velocity puts it; window: fixes 1..6 (1.0 s)
    r = g.add(_fix(frame, 1.2, p0 + v * 1.2 + [1.0, 0.0, 0.0], v))
    w2 = np.array([0.51 ** 2 - 0.25, 0.51 ** 2 - 0.25, 0.81 ** 2 - 0.64])
    var = 2 * w2 + 2 * sb ** 2 * (1 - math.exp(-1.0 / 120.0)) + (0.05 * 0.1) ** 2 * 2 + (0.05 * 0.2) ** 2 * 4
    from scipy import stats
    assert g.last[2] == pytest.approx(1.0)
    np.testing.assert_allclose(g.last[1], [1.0, 0.0, 0.0], atol=2e-6)
    assert r == pytest.approx((1.0 / var[0]) / stats.chi2.isf(1e-5, 3), rel=1e-4)
    # unusable fixes are skipped, a gap restarts the chain
    assert g.add(_fix(frame, 1.0, p0, v)) is None  # older than the newest
    assert g.add(_fix(frame, 3.0, p0 + v * 3.0, v)) is None  # after a 1.8 s gap: first of a chain


def _glr_fixes(t_s, d_m, sw2=(0.01, 0.01, 0.0161), s_vel=0.05, v=(30.0, -1.0, 1.5)):
    """Fixes for ramp_glr with the residual d (rows per fix): p = v t + d, velocity v."""
    v = np.asarray(v, float)
    return [(int(round(t * NS)), v * t + np.asarray(d, float), v, np.asarray(sw2, float), s_vel)
            for t, d in zip(t_s, d_m)]


def test_ramp_glr_is_least_squares_with_white_noise():
    """Without the correlated error and (almost) without velocity noise the GLR of onset k is
    the ordinary least-squares t statistic of the slope of [1, max(t - t_k, 0)]."""
    rng = np.random.default_rng(3)
    t = 0.2 * np.arange(16)
    d = rng.standard_normal((16, 3)) * 0.1
    d[9:, 2] += 0.4 * (t[9:] - t[8])  # a vertical ramp from fix 8
    fx = _glr_fixes(t, d, sw2=(0.01, 0.01, 0.01), s_vel=1e-9)
    sh, sv, slope, age = ramp_glr(fx, np.zeros(3), 120.0)
    best = []
    for ax in range(3):
        ts = []
        for k in range(15):
            X = np.column_stack([np.ones(16), np.maximum(t - t[k], 0.0)])
            coef = np.linalg.lstsq(X, d[:, ax] - d[0, ax], rcond=None)[0]
            ts.append(coef[1] ** 2 / (0.01 * np.linalg.inv(X.T @ X)[1, 1]))
        best.append(ts)
    best = np.array(best)
    assert sv == pytest.approx(best[2].max(), rel=1e-6)
    assert sh == pytest.approx((best[0] + best[1]).max(), rel=1e-6)
    k = int(np.argmax(best[2]))
    assert age == pytest.approx(t[-1] - t[k]) and 6 <= k <= 10
    assert slope[2] == pytest.approx(0.4, abs=0.1)


def test_ramp_glr_is_chi_square_under_its_noise_model():
    """Monte Carlo of the model (Gauss-Markov receiver error, white noise, white velocity noise
    integrated by the trapezoid): the statistic of one onset is chi2_2 (horizontal) and chi2_1
    (vertical); a test that ignores the correlated error would be far above (checked too)."""
    rng = np.random.default_rng(11)
    sb, tau, sw, s_vel, n = np.array([0.5, 0.5, 0.8]), 120.0, 0.1, 0.05, 30
    t = 0.2 * np.arange(n)
    phi = math.exp(-0.2 / tau)
    hs, vs, naive = [], [], []
    for _ in range(400):
        g = np.zeros((n, 3))
        g[0] = rng.standard_normal(3) * sb
        for i in range(1, n):
            g[i] = phi * g[i - 1] + rng.standard_normal(3) * sb * math.sqrt(1 - phi * phi)
        e = g + rng.standard_normal((n, 3)) * sw
        u = rng.standard_normal((n, 3)) * s_vel
        V = np.vstack([np.zeros(3), np.cumsum(0.2 * (u[:-1] + u[1:]) / 2, axis=0)])
        d = e - e[0] - V
        fx = [(int(round(ti * NS)), di, ui, np.full(3, sw ** 2), s_vel) for ti, di, ui in zip(t, d, u)]
        sh, sv, _, _ = ramp_glr(fx, sb, tau, min_onset_age_s=t[-1] - t[n // 2])  # onsets 0..n/2
        hs.append(sh)
        vs.append(sv)
        naive.append(ramp_glr(fx, np.zeros(3), tau, min_onset_age_s=t[-1] - t[n // 2])[1])
    # max over 16 correlated onsets: above the single-onset means (2, 1), well below a
    # union bound's tail
    from scipy import stats
    assert 2.0 < np.mean(hs) < 8.0 and 1.0 < np.mean(vs) < 5.0
    assert np.mean(np.array(vs) > stats.chi2.isf(1e-3 / 16, 1)) < 0.01
    assert np.mean(np.array(hs) > stats.chi2.isf(1e-3 / 16, 2)) < 0.01
    assert np.mean(naive) > 5 * np.mean(vs)


def test_gnss_ramp_test_on_fixes():
    frame = load_scenario("septfonds-wide").runway.frame
    g = GnssRampTest(frame, 6.0, np.array([0.5, 0.5, 0.8]), 120.0, (28.0, 23.5))
    v = np.array([30.0, -1.0, 1.5])
    p0 = np.array([-800.0, 10.0, -45.0])
    out = [g.add_fix(_fix(frame, 0.2 * k, p0 + v * 0.2 * k, v)) for k in range(20)]
    assert out[0] is None and out[1] is None and max(max(r) for r in out[2:]) < 1e-6
    # a 1 m/s ramp down from fix 19: vertical, not horizontal
    for k in range(20, 30):
        r = g.add_fix(_fix(frame, 0.2 * k, p0 + v * 0.2 * k + [0.0, 0.0, 1.0 * 0.2 * (k - 19)], v))
    assert r[1] > 1.0 and r[0] < 0.1
    assert g.last[2][2] == pytest.approx(1.0, rel=1e-3) and g.last[3] == pytest.approx(2.0)
    assert len(g._fixes) <= 31  # window of 6 s at 5 Hz
    assert g.add_fix(_fix(frame, 1.0, p0, v)) is None  # older than the newest
    assert g.add_fix(_fix(frame, 9.0, p0 + v * 9.0, v)) is None  # after a gap: chain restarts


# --------------------------------------------------------------------------------------------
# options
# --------------------------------------------------------------------------------------------
def test_options_from_a_mapping_and_a_toml_file(tmp_path):
    o = load_integrity_options({"operation": "gls-cat-i", "monitored": ["gnss", "baro"],
                                "sub_estimator": "ekf", "exclusion": False})
    assert o.limits_m == (40.0, 10.0) and o.monitored == ("gnss", "baro") and not o.exclusion
    path = tmp_path / "integrity.toml"
    path.write_text('[integrity]\noperation = "user"\nhal_m = 20.0\nval_m = 5.0\n'
                    'integrity_risk = 2e-7\n')
    o = load_integrity_options(path)
    assert o.limits_m == (20.0, 5.0) and o.integrity_risk == 2e-7
    assert load_integrity_options({}) == IntegrityOptions()


@pytest.mark.parametrize("table, key", [
    ({"operation": "cat-iii"}, "operation"),
    ({"integrity_risk": -1e-7}, "integrity_risk"),
    ({"integrity_risk": 0.7}, "integrity_risk"),
    ({"monitored": ["gnss", "radar"]}, "monitored"),
    ({"operation": "user", "hal_m": 10.0}, "val_m"),
    ({"sub_estimator": "particle"}, "sub_estimator"),
    ({"innovation_window_s": 0.0}, "innovation_window_s"),
    ({"monitored": ["gnss", "gnss"]}, "monitored"),
    ({"alert_limit_m": 3.0}, "alert_limit_m"),
])
def test_bad_options_raise_config_error_naming_the_key(table, key):
    with pytest.raises(ConfigError) as exc:
        load_integrity_options(table)
    assert key in exc.value.key


def test_bad_option_files_raise_config_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[integrity\noperation = 'lpv-200'\n")
    with pytest.raises(ConfigError):
        load_integrity_options(bad)
    with pytest.raises(ConfigError):
        load_integrity_options(tmp_path / "missing.toml")
    bad.write_text("[integrity]\nfault_probability = 'often'\n")
    with pytest.raises(ConfigError) as exc:
        load_integrity_options(bad)
    assert exc.value.key == "integrity.fault_probability"
    with pytest.raises(ValueError):
        IntegrityOptions(operation="user")


# --------------------------------------------------------------------------------------------
# end to end
# --------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _sim(name, seed):
    sc = replace(load_scenario(name), start_distance_m=START_M)
    return simulate(sc, seed=seed)


def _onset_ns(res, distance_m=ONSET_M):
    R = np.asarray(res.scenario.runway.frame.R_NtoR, float)
    return next(t.t_ns for t in res.truth if -(R @ t.p_BinN_m)[2] <= distance_m)


def _run(res, records=None, options=IntegrityOptions()):
    sc = res.scenario
    mon = IntegrityMonitor(FusionOptions(), options, sc.runway, res.metadata,
                           {c.camera.name: c.camera for c in sc.cameras})
    outs = []
    for r in (res.records if records is None else records):
        outs += mon.push(r)
    outs += mon.finish()
    return mon, outs


def _events(outs, kind=None):
    return [o for o in outs if isinstance(o, IntegrityEvent) and (kind is None or o.kind == kind)]


def _misleading(res, outs):
    """(statuses with the error above a PL and no alert, largest error / PL) of the published
    current state at the status epochs."""
    R = np.asarray(res.scenario.runway.frame.R_NtoR, float)
    truth = {t.t_ns: t for t in res.truth}
    est = {o.t_ns: o for o in outs if isinstance(o, StateEstimate)}
    bad, worst = 0, 0.0
    for s in (o for o in outs if isinstance(o, IntegrityStatus)):
        e, tr = est.get(s.t_ns), truth.get(s.t_ns)
        if e is None or tr is None or not (math.isfinite(s.hpl_m) and math.isfinite(s.vpl_m)):
            continue
        d = R @ (e.p_BinN_m - tr.p_BinN_m)
        h, v = math.hypot(d[0], d[2]), abs(d[1])
        worst = max(worst, h / s.hpl_m, v / s.vpl_m)
        bad += (h > s.hpl_m or v > s.vpl_m) and not s.alert
    return bad, worst


def _p95(res, outs, lo, hi, axis):
    R = np.asarray(res.scenario.runway.frame.R_NtoR, float)
    states = [o for o in outs if isinstance(o, StateEstimate)]
    dist, err = evaluation.errors(states, {t.t_ns: t for t in res.truth}, R)
    sel = (dist >= lo) & (dist < hi)
    assert sel.sum() > 100
    return float(np.percentile(np.abs(err[sel, axis]), 95))


def _accuracy_targets_met(res, outs):
    assert _p95(res, outs, 50, 300, 0) <= 0.5   # altitude within 300 m
    assert _p95(res, outs, 50, 100, 0) <= 0.2   # altitude within 100 m
    assert _p95(res, outs, 50, 300, 1) <= 0.5   # lateral within 300 m


@pytest.mark.parametrize("seed", [11, 12])
def test_nominal_approach_has_no_alert_and_the_error_stays_within_the_pls(seed):
    res = _sim("septfonds-wide", seed)
    recs = list(res.records)
    k = len(recs) // 2  # garbage on the way must be rejected, never raise
    bad_fix = next(r for r in recs[k:] if isinstance(r, GnssFix))
    recs[k:k] = [object(), replace(bad_fix, lat_deg=bad_fix.lat_deg + 40.0)]
    mon, outs = _run(res, recs)
    statuses = [o for o in outs if isinstance(o, IntegrityStatus)]
    assert len(statuses) == pytest.approx(res.trajectory.t_ns[-1] / 1e8, abs=3)  # 10 Hz
    assert not _events(outs, "fault_detected") and not _events(outs, "alert")
    assert not any(s.alert for s in statuses) and mon.excluded == []
    assert _events(outs, "available")
    settled = [s for s in statuses if s.available]
    assert len(settled) >= len(statuses) - 15  # available from ~1 s after the start
    assert max(s.hpl_m for s in settled) < 40.0 and max(s.vpl_m for s in settled) < 35.0
    bad, worst = _misleading(res, outs)
    assert bad == 0 and worst < 1.0
    # the published stream is the full filter's: every sensor fused, none excluded
    assert {"gnss", "baro", "ils_localizer", "vision"} <= {s for s, c in mon.counts.items() if c["fused"]}
    assert all(EXCLUDED_REASON not in c["rejected"] for c in mon.counts.values())
    assert mon.counts["gnss"]["rejected"].get("bad_value") == 1
    cost = mon.cost_summary()
    assert set(cost) == {"all", "-gnss", "-ils", "-baro", "-vision"}


def test_gnss_loss_is_no_fault():
    """septfonds-gnss-loss: GNSS stops at 600 m; the GNSS-excluded sub-solution then matches
    the published one; no data is not a fault."""
    res = _sim("septfonds-gnss-loss", 13)
    mon, outs = _run(res)
    assert not _events(outs, "fault_detected") and not _events(outs, "alert")
    assert mon.excluded == []
    bad, _ = _misleading(res, outs)
    assert bad == 0
    _accuracy_targets_met(res, outs)


def _exclusion(outs, sensor):
    ex = _events(outs, "sensor_excluded")
    assert [e.sensor for e in ex] == [sensor], [(e.kind, e.sensor, e.reason) for e in _events(outs)]
    return ex[0]


def test_gnss_step_is_detected_excluded_and_the_approach_continues():
    res = _sim("septfonds-wide", 14)
    faulty = apply_faults(res.records, [GnssStep(window=Window(from_distance_m=ONSET_M),
                                                 offset_inN_m=(10.0, 0.0, 0.0))],
                          context_for_simulation(res))
    mon, outs = _run(res, faulty)
    onset = _onset_ns(res)
    detected = _events(outs, "fault_detected")
    assert detected and detected[0].sensor == "gnss"
    ex = _exclusion(outs, "gnss")
    assert 0 < ex.t_ns - onset <= 2 * NS
    assert ex.values["candidates"] == {"gnss": pytest.approx(ex.values["candidates"]["gnss"])}
    assert mon.excluded == ["gnss"]
    after = [o for o in outs if isinstance(o, IntegrityStatus) and o.t_ns > ex.t_ns]
    assert after and all(s.excluded == ("gnss",) and s.solution == "-gnss" for s in after)
    assert not any(s.alert for s in after)
    gnss_after = [o for o in outs if isinstance(o, AidStatus) and o.sensor == "gnss"
                  and o.arrival_t_ns > ex.t_ns + NS // 2]
    assert gnss_after and all(a.reason == EXCLUDED_REASON for a in gnss_after)
    withheld = [o for o in outs if isinstance(o, AidStatus) and o.reason == EXCLUDED_REASON]
    assert {o.sensor for o in withheld} == {"gnss", "gnss_velocity"}
    assert mon.counts["gnss"]["rejected"][EXCLUDED_REASON] == sum(o.sensor == "gnss" for o in withheld)
    bad, _ = _misleading(res, outs)
    assert bad == 0
    _accuracy_targets_met(res, outs)


def _first_faulty_fix_ns(res, fault):
    """The onset as ``faults/metrics.py`` defines it: the first fix the fault changes."""
    ctx = context_for_simulation(res)
    return min(r.t_ns for r in res.records if isinstance(r, GnssFix) and fault.window.active(r.t_ns, ctx))


def test_gnss_ramp_is_detected_and_excluded():
    res = _sim("septfonds-wide", 15)
    fault = GnssRamp(window=Window(from_distance_m=ONSET_M), rate_inN_mps=(0.5, 0.0, 0.0))
    faulty = apply_faults(res.records, [fault], context_for_simulation(res))
    mon, outs = _run(res, faulty)
    ex = _exclusion(outs, "gnss")
    assert 0 < ex.t_ns - _first_faulty_fix_ns(res, fault) <= 2 * NS
    why = [e for e in _events(outs, "innovation_inconsistent") if e.sensor == "gnss"][0]
    assert why.values["test"] == "gnss_ramp_glr" and why.t_ns <= ex.t_ns
    assert why.values["slope_inN_mps"][0] == pytest.approx(0.5, abs=0.25)
    bad, _ = _misleading(res, outs)
    assert bad == 0
    _accuracy_targets_met(res, outs)


@pytest.mark.parametrize("seed, rate, within_s", [
    (21, (0.0, 0.5, 0.0), 2.0), (22, (-0.35, 0.35, 0.0), 2.0),
    (15, (0.0, 0.0, 0.5), 3.5), (23, (0.0, 0.0, 0.5), 3.5), (24, (0.0, 0.0, -0.5), 3.5)])
def test_gnss_ramps_of_half_a_metre_per_second_are_excluded(seed, rate, within_s):
    """Issue #6: a 0.5 m/s ramp is excluded by the ramp GLR, horizontally (any direction)
    within 2 s of its first faulty fix; vertically within 3.5 s (measured over 200 approaches,
    docs/integrity.md: 1.4 s median, about 1 % over 2 s horizontally; 1.8 s median, a quarter
    over 2 s and at most 3.2 s vertically, the receiver's larger vertical error)."""
    res = _sim("septfonds-wide", seed)
    fault = GnssRamp(window=Window(from_distance_m=ONSET_M), rate_inN_mps=rate)
    mon, outs = _run(res, apply_faults(res.records, [fault], context_for_simulation(res)))
    ex = _exclusion(outs, "gnss")
    assert 0 < ex.t_ns - _first_faulty_fix_ns(res, fault) <= within_s * NS
    why = [e for e in _events(outs, "innovation_inconsistent") if e.sensor == "gnss"][0]
    assert why.values["test"] in ("gnss_ramp_glr", "gnss_consistency")  # GNSS-only tests
    assert not [e for e in _events(outs) if e.t_ns < _first_faulty_fix_ns(res, fault)
                and e.kind in ("fault_detected", "alert")]
    bad, _ = _misleading(res, outs)
    assert bad == 0


def test_baro_step_is_attributed_to_the_baro():
    res = _sim("septfonds-wide", 16)
    faulty = apply_faults(res.records, [BaroStep(window=Window(from_distance_m=ONSET_M), offset_m=10.0)],
                          context_for_simulation(res))
    mon, outs = _run(res, faulty)
    ex = _exclusion(outs, "baro")
    assert 0 < ex.t_ns - _onset_ns(res) <= 2 * NS
    assert ex.values["refused"].keys() >= {"gnss", "ils", "vision"}  # inconsistent: fused the baro
    inc = [e for e in _events(outs, "innovation_inconsistent") if e.sensor == "baro"]
    assert inc and inc[0].values["ratio"] > 1.0 and inc[0].values["dof"] > 0
    bad, _ = _misleading(res, outs)
    assert bad == 0
    _accuracy_targets_met(res, outs)


def test_outputs_are_json_with_their_schemas():
    res = _sim("septfonds-wide", 14)
    faulty = apply_faults(res.records, [GnssStep(window=Window(from_distance_m=ONSET_M))],
                          context_for_simulation(res))
    _, outs = _run(res, faulty[: len(faulty) // 2])
    for cls in (IntegrityStatus, IntegrityEvent):
        schema = integrity_json_schema(cls)
        items = [o for o in outs if isinstance(o, cls)]
        assert items
        for o in items[:50]:
            payload = json.loads(json.dumps(o.payload(), allow_nan=False))
            assert set(payload) == set(schema["required"]) == set(schema["properties"])
            for name, spec in schema["properties"].items():
                kinds = spec["type"] if isinstance(spec["type"], list) else [spec["type"]]
                py = {"integer": int, "number": (int, float), "null": type(None), "boolean": bool,
                      "string": str, "array": list, "object": dict}
                assert isinstance(payload[name], tuple(t for k in kinds for t in
                                                       (py[k] if isinstance(py[k], tuple) else (py[k],))))
    assert sum(isinstance(o, ImuSample) for o in outs) == 0


def test_rebuild_after_exclusion_replays_the_history_into_new_sub_solutions():
    """Off by default (docs/integrity.md, Decisions 5); when on, the remaining sensors get
    sub-solutions excluding both sensors, rebuilt from the kept records."""
    res = _sim("septfonds-wide", 14)
    faulty = apply_faults(res.records, [GnssStep(window=Window(from_distance_m=ONSET_M))],
                          context_for_simulation(res))
    options = IntegrityOptions(monitored=("gnss", "baro"), rebuild_after_exclusion=True)
    mon, outs = _run(res, faulty[: len(faulty) * 2 // 3], options)
    ex = _exclusion(outs, "gnss")
    resets = [e for e in _events(outs, "sub_solution_reset") if e.t_ns == ex.t_ns]
    assert [e.sensor for e in resets] == ["baro"]
    assert resets[0].values["records"] > 1000 and resets[0].values["initialised"]
    assert list(mon.subs) == ["baro"] and mon.subs["baro"].name == "-baro-gnss"
    after = [o for o in outs if isinstance(o, IntegrityStatus) and o.t_ns > ex.t_ns]
    assert after and all(set(s.test_statistic) == {"baro"} for s in after)
    assert "-baro-gnss" in mon.cost_summary()


# --------------------------------------------------------------------------------------------
# identification: which sub-solution explains the fault (issue #6)
# --------------------------------------------------------------------------------------------
class _FakeSub:
    """A sub-solution as ``_try_exclusion`` sees it: initialised, with innovation ratios."""

    def __init__(self, name, ratios):
        self.name, self.initialised, self.last, self.cpu_s = name, True, object(), 0.0
        self._r = {s: (r, 0.0, 1) for s, r in ratios.items()}

    def ratios(self, t_ns):
        return dict(self._r)


def _bank(sub_ratios):
    res = _sim("septfonds-wide", 11)
    sc = res.scenario
    mon = IntegrityMonitor(FusionOptions(), IntegrityOptions(), sc.runway, res.metadata,
                           {c.camera.name: c.camera for c in sc.cameras})
    mon.subs = {j: _FakeSub(f"-{j}", r) for j, r in sub_ratios.items()}
    mon._fault = {"sensor": "gnss", "t_ns": 0}
    return mon


OK = {"gnss": 0.1, "ils": 0.1, "baro": 0.1, "vision": 0.0}


def _pub(**r):
    return {s: (r.get(s, 0.1), 0.0, 1) for s in ("gnss", "ils", "baro", "vision")}


def test_a_separation_alone_excludes_nothing():
    """ILS beam bends, the first seconds: the GNSS-excluded sub-solution follows the bent ILS
    and separates from the published one (which GNSS holds), while every innovation test still
    passes. That is also what a GNSS fault looks like: no exclusion, the fault stays detected."""
    mon = _bank({"gnss": OK, "ils": OK, "baro": OK, "vision": OK})
    out = []
    mon._try_exclusion(0, {"gnss": 1.8, "ils": 0.76, "baro": 0.2, "vision": 0.0}, {},
                       _pub(ils=0.76), out)
    assert mon.excluded == [] and mon._fault is not None
    assert [e.kind for e in out] == ["exclusion_failed"] and "separation only" in out[0].reason
    out = []  # the same again: no repeated event
    mon._try_exclusion(1, {"gnss": 1.9, "ils": 0.8, "baro": 0.2, "vision": 0.0}, {}, _pub(ils=0.8), out)
    assert out == [] and mon.excluded == []


def test_the_sensor_whose_own_test_fails_is_excluded_once_alone():
    """Later: the ILS innovation test of the published solution fails, the GNSS-excluded
    sub-solution (which fused the ILS) has become inconsistent: the ILS is excluded."""
    mon = _bank({"gnss": {**OK, "baro": 1.26}, "ils": OK, "baro": {**OK, "ils": 1.17},
                 "vision": {**OK, "ils": 1.22}})
    out = []
    mon._try_exclusion(0, {"gnss": 1.22, "ils": 1.22, "baro": 0.2, "vision": 0.0}, {},
                       _pub(ils=1.22), out)
    assert mon.excluded == ["ils"] and mon.published.name == "-ils"
    ex = [e for e in out if e.kind == "sensor_excluded"]
    assert len(ex) == 1 and set(ex[0].values["refused"]) == {"gnss", "baro", "vision"}


def test_two_consistent_explanations_exclude_neither():
    """GNSS separation and an ILS innovation failure with both sub-solutions consistent (a
    coherent GNSS pull-off the published solution follows looks the same as a bent ILS)."""
    mon = _bank({"gnss": OK, "ils": OK, "baro": {**OK, "ils": 2.0}, "vision": {**OK, "ils": 2.0}})
    out = []
    mon._try_exclusion(0, {"gnss": 1.5, "ils": 1.3, "baro": 0.1, "vision": 0.0}, {},
                       _pub(ils=1.3), out)
    assert mon.excluded == [] and [e.kind for e in out] == ["exclusion_failed"]
    assert "ambiguous" in out[0].reason


def test_a_failed_gnss_only_test_resolves_an_ambiguity():
    """GNSS vertical ramp (septfonds-wide seed 15, observed with a smoother reset of the
    ILS-excluded sub-solution): the ramp GLR of the GNSS fixes fails and the ILS-excluded
    sub-solution separates; both sub-solutions consistent. No other sensor's fault can fail a
    test of the GNSS fixes against themselves: GNSS is excluded. The same evidence from the
    GNSS innovation test alone (which a fault elsewhere can set off) stays ambiguous."""
    t = 10 * NS
    for internal, excluded in ((1.05, ["gnss"]), (0.0, [])):
        mon = _bank({"gnss": OK, "ils": OK, "baro": {**OK, "gnss": 1.1}, "vision": {**OK, "gnss": 1.1}})
        mon._ramp_ratio = (internal, t - NS // 5)
        out = []
        mon._try_exclusion(t, {"gnss": 1.05, "ils": 1.2, "baro": 0.1, "vision": 0.0}, {},
                           _pub(gnss=1.05), out)
        assert mon.excluded == excluded, [e.reason for e in out]
    mon = _bank({"gnss": OK, "ils": OK, "baro": OK, "vision": OK})
    mon._ramp_ratio = (1.05, t - 3 * NS)  # a stale result (more than 1 s old) does not count
    out = []
    mon._try_exclusion(t, {"gnss": 1.05, "ils": 1.2, "baro": 0.1, "vision": 0.0}, {}, _pub(gnss=1.05), out)
    assert mon.excluded == [] and "ambiguous" in out[0].reason


def test_a_gnss_step_is_still_excluded_at_once():
    mon = _bank({"gnss": OK, "ils": {**OK, "gnss": 5.0}, "baro": {**OK, "gnss": 5.0},
                 "vision": {**OK, "gnss": 5.0}})
    out = []
    mon._try_exclusion(0, {"gnss": 9.0, "ils": 0.1, "baro": 0.1, "vision": 0.0}, {},
                       _pub(gnss=9.0), out)
    assert mon.excluded == ["gnss"]


def _ils_fault_run(seed, fault):
    res = _sim("septfonds-wide", seed)
    faulty = apply_faults(res.records, [fault], context_for_simulation(res))
    mon, outs = _run(res, faulty)
    return res, mon, outs


def test_ils_beam_bends_are_attributed_to_the_ils_without_misleading_information():
    """Beam bends over the whole approach (the built-in ils-beam-bends). Before issue #6 the
    GNSS was excluded on the separation of the GNSS-excluded sub-solution, the published
    solution then followed the bent ILS: horizontal error up to ~70 m above the PL, no alert."""
    res, mon, outs = _ils_fault_run(17, BeamBends(gs_amplitude_ddm=0.02, loc_amplitude_ddm=0.005,
                                                  wavelength_m=300.0))
    assert mon.excluded == ["ils"], [(e.kind, e.sensor, e.reason) for e in _events(outs)]
    ex = _exclusion(outs, "ils")
    failed = _events(outs, "exclusion_failed")
    statuses = [o for o in outs if isinstance(o, IntegrityStatus)]
    # since the filter's signed mean-shift test of the beams (issue 8) the bent glide slope is
    # rejected by the published filter at 1.8 s and the ILS excluded at 1.9 s, before any
    # separation-only detection (before: GNSS suspected on the separation at 4.0 s, the ILS
    # excluded at 6.2 s); if a separation-only detection comes first, until the exclusion the
    # PLs take the measured separation of the GNSS-excluded sub-solution (or the monitor alerts)
    assert ex.t_ns - min(r.t_ns for r in res.records) < 3 * NS
    between = [s for s in statuses if failed and failed[0].t_ns <= s.t_ns < ex.t_ns]
    for s in between:
        dx = s.separation_m["gnss"]
        assert s.alert or (s.hpl_m >= math.hypot(dx[0], dx[1]) and s.vpl_m >= abs(dx[2]))
    assert not any(s.alert for s in statuses if s.t_ns > ex.t_ns)
    bad, worst = _misleading(res, outs)
    assert bad == 0 and worst < 1.0


def test_ils_glideslope_bias_is_attributed_to_the_ils():
    res, mon, outs = _ils_fault_run(17, IlsBias(window=Window(from_distance_m=ONSET_M),
                                                loc_ddm=0.01, gs_ddm=0.02))
    ex = _exclusion(outs, "ils")
    assert 0 < ex.t_ns - _onset_ns(res) <= 2 * NS
    bad, _ = _misleading(res, outs)
    assert bad == 0
    _accuracy_targets_met(res, outs)


def test_a_detection_after_an_exclusion_holds_the_alert():
    """GNSS step at 600 m (excluded), then a short baro step (500-420 m): the GNSS-free published
    solution's baro test fails with no sub-solution left. The N = 0 PLs assume the rest
    fault-free, which that disproves: the alert stays on after the baro test passes again;
    without the latch it clears."""
    res = _sim("septfonds-wide", 14)
    faults = [GnssStep(window=Window(from_distance_m=ONSET_M), offset_inN_m=(10.0, 0.0, 0.0)),
              BaroStep(window=Window(from_distance_m=500.0, to_distance_m=420.0), offset_m=10.0)]
    faulty = apply_faults(res.records, faults, context_for_simulation(res))
    end = _onset_ns(res, 300.0)
    faulty = [r for r in faulty if r.t_ns <= end]
    runs = {}
    for latch in (True, False):
        mon, outs = _run(res, faulty, IntegrityOptions(latch_after_exclusion=latch))
        assert mon.excluded == ["gnss"]
        ex = _exclusion(outs, "gnss")
        last = [o for o in outs if isinstance(o, IntegrityStatus)][-1]
        runs[latch] = (ex, _events(outs, "alert_latched"), _events(outs, "fault_cleared"), last)
    ex, latched, cleared, last = runs[True]
    assert len(latched) == 1 and latched[0].sensor == "baro" and latched[0].t_ns > ex.t_ns
    assert cleared and last.alert  # the baro test passed again, the alert held
    ex, latched, cleared, last = runs[False]
    assert not latched and cleared and not last.alert


def test_the_published_filters_own_gnss_test_excludes_the_gnss_at_once():
    """The published filter's GNSS consistency test (fusion.factors.gnss.GnssReceiverMonitor:
    a spoofer's one-signed velocity innovations) rejects the receiver: that is the GNSS's own
    test failing, excluded at once like the ILS beam checks' rejection. Left to the bank, its
    innovation test would no longer see the receiver (``inconsistent`` attempts are no NIS
    evidence, ``nis_of``)."""
    res = _sim("septfonds-wide", 11)
    sc = res.scenario
    mon = IntegrityMonitor(FusionOptions(), IntegrityOptions(), sc.runway, res.metadata,
                           {c.camera.name: c.camera for c in sc.cameras})
    fix = next(r for r in res.records if isinstance(r, GnssFix))
    out = []
    mon._own_test_checked("gnss", fix, out)  # the real filter: nothing rejected yet
    assert out == [] and mon.excluded == []

    class _Rejecting:  # the published filter, its test rejecting the receiver on one axis
        gnss_rejected_axes = frozenset({"gnss_velocity_east"})
        ils_rejected_beams = frozenset()

    mon.published.filt = _Rejecting()
    mon._own_test_checked("gnss", fix, out)
    assert mon.excluded == ["gnss"] and mon.published.name == "-gnss"
    assert [e.kind for e in out] == ["fault_detected", "sensor_excluded"]
    assert "GNSS consistency test" in out[0].reason
    assert out[0].values["axes"] == ["gnss_velocity_east"]
