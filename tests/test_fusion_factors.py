"""Measurement factors: analytic Jacobians vs finite differences, zero error at the truth of a
noiseless simulated run, recovery of a perturbed pose in a small IMU graph, robust kernels."""
from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from datasets.frames import R_from_euler, R_from_quat_wxyz, so3_exp
from datasets.records import BaroSample, GnssFix, IlsDeviation, ImuSample, VisionFix
from datasets.scenario import load_scenario
from datasets.simulator import simulate
from fusion.factors import (
    PointBehindCameraError, baro_altitude_above_origin_m, baro_factor, glideslope_factor,
    gnss_position_factor, gnss_velocity_factor, key_features_factor, key_features_model,
    localizer_factor, vision_pose_factor,
)
from fusion.factors.vision import BEHIND_CAMERA_RESIDUAL_PX
from fusion.noise import RobustKernel, noise_model

X, V, Z, BIAS = gtsam.symbol("x", 0), gtsam.symbol("v", 0), gtsam.symbol("z", 0), gtsam.symbol("b", 0)
W = gtsam.symbol("w", 0)
#: a fixed lower-triangular L (the detector-error state's L L^T = P): dr/dw = L
L_W = np.tril(np.arange(1.0, 37.0).reshape(6, 6) / 10.0) + np.eye(6)

SCENARIO = load_scenario("septfonds-wide")
RUNWAY = SCENARIO.runway
ILS = RUNWAY.ils
R_NtoR = RUNWAY.frame.R_NtoR
CAM = SCENARIO.cameras[0].camera
K = CAM.intrinsics.K
R_BtoC = CAM.extrinsics.R_BtoC
p_CinB = np.asarray(CAM.extrinsics.p_CinB_m)
KEY_inR = RUNWAY.marker.key_points_inR_m()
LEVER_GNSS = np.array(SCENARIO.gnss.p_AinB_m)
LEVER_ILS = np.array(SCENARIO.ils.p_IinB_m)


# ------------------------------------------------------------------------------------------------
# Factor builders: (name, build(state, rng) -> factor). All use unit noise so that the whitened
# Jacobian GTSAM returns is the analytic Jacobian itself.
# ------------------------------------------------------------------------------------------------
def _identity(n: int) -> np.ndarray:
    return np.eye(n)


def _rand_pose_meas(rng) -> tuple[np.ndarray, np.ndarray]:
    return R_NtoR @ so3_exp(rng.normal(size=3) * 0.3) @ R_BtoC.T, rng.normal(size=3) * 50.0


BUILDERS = {
    "gnss_position": lambda s, rng: gnss_position_factor(X, rng.normal(size=3) * 10, LEVER_GNSS,
                                                        np.ones(3)),
    "gnss_velocity": lambda s, rng: gnss_velocity_factor(X, V, rng.normal(size=3) * 30,
                                                        rng.normal(size=3) * 0.3, LEVER_GNSS,
                                                        np.ones(3)),
    "baro": lambda s, rng: baro_factor(X, Z, float(rng.normal() * 50), np.ones(1)),
    "localizer": lambda s, rng: localizer_factor(X, ILS, R_NtoR, LEVER_ILS, 0.05, np.ones(1)),
    "glideslope": lambda s, rng: glideslope_factor(X, ILS, R_NtoR, LEVER_ILS, -0.02, np.ones(1)),
    "vision_pose": lambda s, rng: vision_pose_factor(X, R_BtoC, p_CinB, R_NtoR,
                                                    *_rand_pose_meas(rng), _identity(6)),
    "key_features": lambda s, rng: key_features_factor(X, K, R_BtoC, p_CinB, R_NtoR, KEY_inR,
                                                      rng.normal(size=(3, 2)) * 100 + 500,
                                                      _identity(6)),
    "vision_pose_error_state": lambda s, rng: vision_pose_factor(
        X, R_BtoC, p_CinB, R_NtoR, *_rand_pose_meas(rng), _identity(6), error_state=(W, L_W)),
    "key_features_error_state": lambda s, rng: key_features_factor(
        X, K, R_BtoC, p_CinB, R_NtoR, KEY_inR, rng.normal(size=(3, 2)) * 100 + 500, _identity(6),
        error_state=(W, L_W)),
}


def _values(pose: gtsam.Pose3, v: np.ndarray, b: float) -> gtsam.Values:
    vals = gtsam.Values()
    vals.insert(X, pose)
    vals.insert(V, v)
    vals.insert(Z, np.array([b]))
    vals.insert(W, np.linspace(-1.5, 2.0, 6) * b)  # the detector-error state (whitened units)
    return vals


def _perturbed(vals: gtsam.Values, key: int, delta: np.ndarray) -> gtsam.Values:
    out = gtsam.Values(vals)
    if key == X:
        out.update(X, vals.atPose3(X).retract(delta))
    else:
        out.update(key, vals.atVector(key) + delta)
    return out


def test_the_detector_error_state_adds_L_w_to_the_residual():
    """``error_state = (w, L)``: r(X, w) = r(X) + L w exactly, for both vision couplings, and
    a bad L is refused."""
    pose, v, b, rng = _state((600.0, 3.0, 0.1, 0.05, 0.02, -0.01, 7))
    vals = _values(pose, v, b)
    w = vals.atVector(W)
    R_meas, p_meas = _rand_pose_meas(rng)
    z = rng.normal(size=(3, 2)) * 100 + 500
    pairs = [(vision_pose_factor(X, R_BtoC, p_CinB, R_NtoR, R_meas, p_meas, _identity(6)),
              vision_pose_factor(X, R_BtoC, p_CinB, R_NtoR, R_meas, p_meas, _identity(6),
                                 error_state=(W, L_W))),
             (key_features_factor(X, K, R_BtoC, p_CinB, R_NtoR, KEY_inR, z, _identity(6)),
              key_features_factor(X, K, R_BtoC, p_CinB, R_NtoR, KEY_inR, z, _identity(6),
                                  error_state=(W, L_W)))]
    for plain, biased in pairs:
        assert list(biased.keys()) == [X, W]
        np.testing.assert_allclose(biased.unwhitenedError(vals),
                                   plain.unwhitenedError(vals) + L_W @ w, rtol=0, atol=1e-9)
    for bad in (np.eye(5), np.full((6, 6), np.nan)):
        with pytest.raises(ValueError, match="error_state matrix L"):
            vision_pose_factor(X, R_BtoC, p_CinB, R_NtoR, R_meas, p_meas, _identity(6),
                               error_state=(W, bad))


def _numerical_jacobian(factor, vals: gtsam.Values, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for key in factor.keys():
        dim = 6 if key == X else vals.atVector(key).size
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = eps
            ep = factor.unwhitenedError(_perturbed(vals, key, d))
            em = factor.unwhitenedError(_perturbed(vals, key, -d))
            cols.append((ep - em) / (2 * eps))
    return np.column_stack(cols)


approach_states = st.tuples(
    st.floats(200.0, 1800.0),  # distance before the bars, m
    st.floats(-40.0, 40.0),  # lateral, m
    st.floats(-0.3, 0.3),  # height factor around the 3 deg path
    st.floats(-0.25, 0.25), st.floats(-0.1, 0.1), st.floats(-0.1, 0.1),  # roll, pitch, yaw
    st.integers(0, 2**32 - 1),
)


def _state(sample) -> tuple[gtsam.Pose3, np.ndarray, float, np.random.Generator]:
    dist, lat, hfac, roll, pitch, yaw, seed = sample
    height = dist * math.tan(math.radians(3.0)) * (1.0 + hfac) + 2.0
    p_inR = np.array([lat, -height, -dist])
    p_inN = R_NtoR.T @ p_inR
    R_BtoN = R_from_euler(roll, pitch, RUNWAY.frame.heading_rad + yaw)
    rng = np.random.default_rng(seed)
    return gtsam.Pose3(gtsam.Rot3(R_BtoN), p_inN), rng.normal(size=3) * 20, float(rng.normal()), rng


@pytest.mark.parametrize("name", sorted(BUILDERS))
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(sample=approach_states)
def test_analytic_jacobian_matches_finite_differences(name, sample):
    pose, v, b, rng = _state(sample)
    vals = _values(pose, v, b)
    factor = BUILDERS[name](pose, rng)
    A, _ = factor.linearize(vals).jacobian()  # unit noise: whitened == analytic
    err = factor.unwhitenedError(vals)
    assume(not np.allclose(err, BEHIND_CAMERA_RESIDUAL_PX))
    J_num = _numerical_jacobian(factor, vals)
    scale = max(1.0, float(np.max(np.abs(J_num))))
    np.testing.assert_allclose(A, J_num, rtol=1e-5, atol=1e-6 * scale)


# ------------------------------------------------------------------------------------------------
# Zero error at the truth of a noiseless simulated run
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def noiseless():
    sc = dataclasses.replace(load_scenario("septfonds-wide"), noise=False, start_distance_m=400)
    return simulate(sc)


def _truth_values(sim, t_ns: int) -> tuple[gtsam.Values, object]:
    s = sim.trajectory.state_at(t_ns)
    vals = _values(gtsam.Pose3(gtsam.Rot3(s.R_BtoN), s.p_BinN_m), s.v_BinN_mps, 0.0)
    return vals, s


def _factors_for(sim, rec, X=X, V=V, Z=Z):
    """Factors of one record at its capture time (as a filter would build them) on keys X, V, Z."""
    md = sim.metadata
    frame = sim.scenario.runway.frame
    if isinstance(rec, GnssFix):
        s = sim.trajectory.state_at(rec.t_ns)
        p = frame.geodetic_to_ned(rec.lat_deg, rec.lon_deg, rec.height_m)
        lever = np.array([float(x) for x in md["gnss_p_AinB_m"].split(",")])
        return [gnss_position_factor(X, p, lever, np.full(3, rec.h_acc_m)),
                gnss_velocity_factor(X, V, rec.v_inN_mps, s.omega_BinB_radps, lever,
                                     np.full(3, rec.vel_acc_mps))]
    if isinstance(rec, BaroSample):
        alt = baro_altitude_above_origin_m(
            rec.pressure_pa, float(md["baro_qnh_reference_hpa"]),
            float(md["baro_temperature_offset_k"]), float(md["runway_elevation_amsl_m"]))
        return [baro_factor(X, Z, alt, np.array([0.2]))]
    if isinstance(rec, IlsDeviation):
        lever = np.array([float(x) for x in md["ils_p_IinB_m"].split(",")])
        return [localizer_factor(X, ILS, frame.R_NtoR, lever, rec.loc_ddm, [1e-3]),
                glideslope_factor(X, ILS, frame.R_NtoR, lever, rec.gs_ddm, [1e-3])]
    if isinstance(rec, VisionFix):
        return [vision_pose_factor(X, R_BtoC, p_CinB, frame.R_NtoR,
                                   R_from_quat_wxyz(rec.q_CtoR_wxyz), rec.p_CinR_m, rec.cov_pose),
                key_features_factor(X, K, R_BtoC, p_CinB, frame.R_NtoR, KEY_inR, rec.uv_key_px,
                                    rec.cov_key)]
    return []


# Tolerance on the unwhitened residual per sensor, in its units (m, m/s, DDM, rad/m, px).
ZERO_TOL = {GnssFix: 1e-6, BaroSample: 1e-6, IlsDeviation: 1e-9, VisionFix: 1e-6}


@pytest.mark.parametrize("kind", [GnssFix, BaroSample, IlsDeviation, VisionFix],
                         ids=lambda k: k.__name__)
def test_error_is_zero_at_truth_of_noiseless_run(noiseless, kind):
    records = noiseless.of_type(kind)
    assert len(records) > 10
    worst = 0.0
    for rec in records:
        vals, _ = _truth_values(noiseless, rec.t_ns)
        for f in _factors_for(noiseless, rec):
            worst = max(worst, float(np.max(np.abs(f.unwhitenedError(vals)))))
    assert worst < ZERO_TOL[kind]
    # and a 1 m error at the truth is visible: the test can fail
    rec = records[len(records) // 2]
    vals, s = _truth_values(noiseless, rec.t_ns)
    shifted = _values(gtsam.Pose3(gtsam.Rot3(s.R_BtoN), s.p_BinN_m + [0.0, 1.0, -1.0]),
                      s.v_BinN_mps + 1.0, 0.0)
    assert max(float(np.max(np.abs(f.unwhitenedError(shifted))))
               for f in _factors_for(noiseless, rec)) > 100 * ZERO_TOL[kind]


def test_key_features_carry_the_pose_fix_information(noiseless):
    """The simulator's ``cov_key = J_k P J_k^T`` (numerical ``J_k`` in the camera tangent) and the
    factor's analytic Jacobian in the body tangent give, at the truth of every noiseless fix, the
    pose fix's information moved to the body: ``J^T cov_key^-1 J = Ad^T P^-1 Ad`` with
    ``Ad = Ad(T_CtoB^-1)``; it is full rank (no unobservable direction of the body pose)."""
    from fusion.factors.vision import mount_pose

    Ad = mount_pose(R_BtoC, p_CinB).inverse().AdjointMap()
    fixes = noiseless.of_type(VisionFix)
    assert len(fixes) > 100
    for rec in fixes:
        s = noiseless.trajectory.state_at(rec.t_ns)
        _, J = key_features_model(K, s.R_BtoN, s.p_BinN_m, R_BtoC, p_CinB, R_NtoR, KEY_inR)
        info_key = J.T @ np.linalg.solve(rec.cov_key, J)
        info_pose = Ad.T @ np.linalg.solve(rec.cov_pose, Ad)
        scale = float(np.max(np.abs(info_pose)))
        np.testing.assert_allclose(info_key, info_pose, rtol=0, atol=1e-6 * scale)
        assert np.linalg.eigvalsh(0.5 * (info_key + info_key.T))[0] > 1e-9 * scale


def _gauss_newton_step(factor, pose: gtsam.Pose3) -> gtsam.Pose3:
    """One Gauss-Newton step of a lone 6-dof factor on X from ``pose``."""
    A, b = factor.linearize(_values(pose, np.zeros(3), 0.0)).jacobian()
    return pose.retract(np.linalg.lstsq(A, b, rcond=None)[0])


def test_one_gauss_newton_step_is_exact_for_the_pose_factor_not_for_key_features(noiseless):
    """Why the key-features coupling needs relinearisation (docs/fusion.md, "Noiseless"): from
    a linearisation point off the truth by ``delta`` (0.5 deg, 0.5 m, within ISAM2's default
    relinearisation thresholds), one Gauss-Newton step of the pose factor lands on the truth
    exactly (``Log(Exp(e) Exp(-e)) = 0``), that of the key-features factor (the same information)
    leaves an error of second order in ``delta``: a quarter of it for ``delta / 2``, millimetres
    to centimetres at these ranges; iterated, it converges to the truth in three steps."""
    rng = np.random.default_rng(5)
    fixes = noiseless.of_type(VisionFix)
    for rec in (fixes[0], fixes[len(fixes) // 2], fixes[-1]):
        s = noiseless.trajectory.state_at(rec.t_ns)
        truth = gtsam.Pose3(gtsam.Rot3(s.R_BtoN), s.p_BinN_m)
        pose_f, key_f = _factors_for(noiseless, rec)
        for _ in range(3):
            u = rng.normal(size=6)
            delta = np.r_[u[:3] * math.radians(0.5) / np.linalg.norm(u[:3]),
                          u[3:] * 0.5 / np.linalg.norm(u[3:])]
            errs = []
            for scale in (1.0, 0.5):
                start = truth.retract(scale * delta)
                pose_step = truth.localCoordinates(_gauss_newton_step(pose_f, start))
                assert np.abs(pose_step).max() < 1e-9
                errs.append(truth.localCoordinates(_gauss_newton_step(key_f, start)))
            full, half = (np.linalg.norm(e[3:]) for e in errs)
            assert 1e-3 < full < 0.1  # m: far above the 1 cm / 0.01 deg a noiseless run must reach
            assert 3.6 < full / half < 4.4  # second order
            rot_full, rot_half = (np.linalg.norm(e[:3]) for e in errs)
            assert 3.6 < rot_full / rot_half < 4.4
            pose = truth.retract(delta)
            for _ in range(3):
                pose = _gauss_newton_step(key_f, pose)
            assert np.abs(truth.localCoordinates(pose)).max() < 1e-9


# ------------------------------------------------------------------------------------------------
# A small graph: nodes at a sensor's capture times, IMU preintegration between them
# ------------------------------------------------------------------------------------------------
def _preintegrated(imu: list[ImuSample], t_a: int, t_b: int, g: float):
    params = gtsam.PreintegrationParams.MakeSharedD(g)
    params.setAccelerometerCovariance(np.eye(3) * 1e-3)
    params.setGyroscopeCovariance(np.eye(3) * 1e-5)
    params.setIntegrationCovariance(np.eye(3) * 1e-5)
    pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    for k, s in enumerate(imu[:-1]):
        lo, hi = max(s.t_ns, t_a), min(imu[k + 1].t_ns, t_b)
        if hi > lo:
            pim.integrateMeasurement(s.f_BinB_mps2, s.omega_BinB_radps, (hi - lo) / 1e9)
    return pim


GRAPH_CASES = {
    # sensor: (record type, number of consecutive records, one node each)
    "gnss": (GnssFix, 4), "baro": (BaroSample, 4), "ils": (IlsDeviation, 4),
    "vision_pose": (VisionFix, 3), "key_features": (VisionFix, 3),
}


def _observed(name: str, pose: gtsam.Pose3) -> np.ndarray:
    """What a sensor pins down, whose recovery the graph test checks: altitude (m), antenna
    position (m), localizer and glide-slope angles (mrad), or the full pose (m, rad)."""
    R, p = pose.rotation().matrix(), np.asarray(pose.translation())
    if name == "baro":
        return np.array([p[2]])
    if name == "gnss":
        return p + R @ LEVER_GNSS
    if name == "ils":
        p_I = R_NtoR @ (p + R @ LEVER_ILS)
        return np.array([ILS.localizer_angle_rad(p_I), ILS.glideslope_angle_rad(p_I)]) * 1000.0
    return np.concatenate([p, gtsam.Rot3.Logmap(pose.rotation())])  # full pose


@pytest.mark.parametrize("name", sorted(GRAPH_CASES))
def test_small_graph_recovers_perturbed_pose(noiseless, name):
    kind, n = GRAPH_CASES[name]
    recs = noiseless.of_type(kind)[20:20 + n]
    imu = noiseless.of_type(ImuSample)
    g = float(noiseless.metadata["gravity_mps2"])
    graph = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    rng = np.random.default_rng(7)
    truths = []
    bias_key = BIAS
    graph.add(gtsam.PriorFactorConstantBias(bias_key, gtsam.imuBias.ConstantBias(),
                                            gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    init.insert(bias_key, gtsam.imuBias.ConstantBias())
    # rad, m (body); sensors that cannot see the attitude get a prior with the true attitude
    full_pose = name in ("vision_pose", "key_features")
    d_rot = np.array([0.02, -0.03, 0.02]) if full_pose else np.zeros(3)
    delta = np.concatenate([d_rot, [1.5, -2.0, 1.0]])
    rot_sigma = [0.5] * 3 if full_pose else [1e-3] * 3  # rad
    for i, rec in enumerate(recs):
        xk, vk, zk = gtsam.symbol("x", i), gtsam.symbol("v", i), gtsam.symbol("z", i)
        s = noiseless.trajectory.state_at(rec.t_ns)
        truth = gtsam.Pose3(gtsam.Rot3(s.R_BtoN), s.p_BinN_m)
        truths.append(truth)
        init.insert(xk, truth.retract(delta + rng.normal(size=6) * 0.01))
        init.insert(vk, s.v_BinN_mps + 0.2)
        init.insert(zk, np.array([0.0]))
        graph.add(gtsam.PriorFactorVector(zk, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 1e-4)))
        if i == 0:
            # prior on the first node, off the truth by delta: only the sensor can bring it back
            graph.add(gtsam.PriorFactorPose3(xk, truth.retract(delta),
                                             gtsam.noiseModel.Diagonal.Sigmas(
                                                 np.array(rot_sigma + [100.0] * 3))))
            graph.add(gtsam.PriorFactorVector(vk, s.v_BinN_mps,
                                              gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
        else:
            pim = _preintegrated(imu, recs[i - 1].t_ns, rec.t_ns, g)
            graph.add(gtsam.ImuFactor(gtsam.symbol("x", i - 1), gtsam.symbol("v", i - 1),
                                      xk, vk, bias_key, pim))
        factors = _factors_for(noiseless, rec, xk, vk, zk)
        if name == "vision_pose":  # only the coupling under test
            factors = factors[:1]
        elif name == "key_features":
            factors = factors[1:]
        for f in factors:
            graph.add(f)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(300)
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    result = gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize()
    for i, truth in enumerate(truths):
        est = result.atPose3(gtsam.symbol("x", i))
        start = init.atPose3(gtsam.symbol("x", i))
        d_est = np.abs(_observed(name, est) - _observed(name, truth))
        d_start = np.abs(_observed(name, start) - _observed(name, truth))
        assert np.max(d_start) > 0.5  # the start was off (m, or mrad for ILS)
        # measured: < 1e-6 m (baro), 1.3e-5 m (GNSS), 3.3e-5 mrad (ILS), 1.2e-4 m / rad (vision)
        tol = 1e-3  # m, rad (full poses) or mrad (ILS angles)
        assert np.max(d_est) < tol, (name, i, d_est)


# ------------------------------------------------------------------------------------------------
# Robust kernels
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kernel", [RobustKernel.HUBER, RobustKernel.CAUCHY])
def test_robust_kernel_downweights_an_outlier(kernel):
    truth = gtsam.Pose3(gtsam.Rot3(R_from_euler(0.0, 0.05, RUNWAY.frame.heading_rad)),
                        R_NtoR.T @ np.array([5.0, -40.0, -800.0]))

    def solve(robust: RobustKernel) -> float:
        graph = gtsam.NonlinearFactorGraph()
        fixes = [truth.translation() + truth.rotation().rotate(LEVER_GNSS)] * 5
        fixes.append(fixes[0] + np.array([20.0, -15.0, 10.0]))  # one outlier, 27 m off
        for p in fixes:
            graph.add(gnss_position_factor(X, p, LEVER_GNSS,
                                           noise_model(np.full(3, 0.5), robust,
                                                       1.345 if robust is RobustKernel.HUBER
                                                       else 2.385)))
        # the attitude is known; the position comes from the six fixes only
        graph.add(gtsam.PriorFactorPose3(X, truth, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([1e-3, 1e-3, 1e-3, 1e3, 1e3, 1e3]))))
        init = gtsam.Values()
        init.insert(X, truth.retract(np.array([0, 0, 0, 3.0, 3.0, 3.0])))
        res = gtsam.LevenbergMarquardtOptimizer(graph, init).optimize()
        return float(np.linalg.norm(res.atPose3(X).translation() - truth.translation()))

    err_l2, err_robust = solve(RobustKernel.NONE), solve(kernel)
    assert err_l2 > 3.0  # the outlier drags the least-squares fix by ~27/6 m
    assert err_robust < 0.1 * err_l2  # measured: 4.49 m vs Huber 0.13 m, Cauchy 0.011 m


# ------------------------------------------------------------------------------------------------
# Invalid input
# ------------------------------------------------------------------------------------------------
def test_nan_measurements_raise():
    nan3 = np.array([np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="not finite"):
        gnss_position_factor(X, nan3, LEVER_GNSS, np.ones(3))
    with pytest.raises(ValueError, match="not finite"):
        gnss_velocity_factor(X, V, nan3, np.zeros(3), LEVER_GNSS, np.ones(3))
    with pytest.raises(ValueError, match="not finite"):
        baro_factor(X, Z, float("nan"), np.ones(1))
    with pytest.raises(ValueError, match="not finite"):
        localizer_factor(X, ILS, R_NtoR, LEVER_ILS, float("nan"), np.ones(1))
    with pytest.raises(ValueError, match="saturation"):
        glideslope_factor(X, ILS, R_NtoR, LEVER_ILS, 0.4, np.ones(1))
    with pytest.raises(ValueError, match="not finite"):
        vision_pose_factor(X, R_BtoC, p_CinB, R_NtoR, np.eye(3), nan3, np.eye(6))
    with pytest.raises(ValueError, match="not finite"):
        key_features_factor(X, K, R_BtoC, p_CinB, R_NtoR, KEY_inR, np.full((3, 2), np.nan),
                            np.eye(6))
    with pytest.raises(ValueError):
        baro_altitude_above_origin_m(-1.0, 1013.25, 0.0, 150.0)


def test_bad_noise_raises():
    singular = np.eye(6)
    singular[5, 5] = 0.0
    with pytest.raises(ValueError, match="singular"):
        key_features_factor(X, K, R_BtoC, p_CinB, R_NtoR, KEY_inR, np.zeros((3, 2)), singular)
    with pytest.raises(ValueError, match="singular"):
        noise_model(np.diag([1.0, 1e-14]))
    with pytest.raises(ValueError, match="positive"):
        noise_model([1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="finite"):
        noise_model([1.0, np.nan])
    with pytest.raises(ValueError, match="symmetric"):
        noise_model(np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="dimension"):
        gnss_position_factor(X, np.zeros(3), LEVER_GNSS, np.ones(2))
    assert isinstance(noise_model(np.eye(2), RobustKernel.CAUCHY), gtsam.noiseModel.Robust)


def test_points_behind_camera():
    # the aircraft past the bars, looking away from them: every corner is behind the camera
    R_BtoN = R_from_euler(0.0, 0.0, RUNWAY.frame.heading_rad)
    p_BinN = R_NtoR.T @ np.array([0.0, -30.0, 50.0])
    with pytest.raises(PointBehindCameraError, match="behind the camera") as info:
        key_features_model(K, R_BtoN, p_BinN, R_BtoC, p_CinB, R_NtoR, KEY_inR)
    assert isinstance(info.value, ValueError) and info.value.depth < 0
    f = key_features_factor(X, K, R_BtoC, p_CinB, R_NtoR, KEY_inR, np.zeros((3, 2)), np.eye(6))
    vals = _values(gtsam.Pose3(gtsam.Rot3(R_BtoN), p_BinN), np.zeros(3), 0.0)
    np.testing.assert_array_equal(f.unwhitenedError(vals), np.full(6, BEHIND_CAMERA_RESIDUAL_PX))
    A, _ = f.linearize(vals).jacobian()
    assert np.all(A == 0.0)


# ------------------------------------------------------------------------------------------------
# C++ replacements used by the filter: the same Gauss-Newton system as the Python reference
# ------------------------------------------------------------------------------------------------
def _random_cov(rng, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n)) * np.array([0.01] * 3 + [0.5] * 3)[:n]
    return A @ A.T + np.diag([1e-4] * 3 + [0.01] * 3)[:n, :n]


def _same_system(ref, fast, vals) -> None:
    """Equal error, and equal information matrix / gradient of the linearisation."""
    np.testing.assert_allclose(fast.error(vals), ref.error(vals), rtol=1e-9, atol=1e-12)
    Ar, br = ref.linearize(vals).jacobian()
    Af, bf = fast.linearize(vals).jacobian()
    scale = max(1.0, float(np.max(np.abs(Ar.T @ Ar))))
    np.testing.assert_allclose(Af.T @ Af, Ar.T @ Ar, rtol=1e-7, atol=1e-9 * scale)
    gscale = max(1.0, float(np.max(np.abs(Ar.T @ br))))
    np.testing.assert_allclose(Af.T @ bf, Ar.T @ br, rtol=1e-7, atol=1e-9 * gscale)


@pytest.mark.parametrize("robust", [RobustKernel.NONE, RobustKernel.HUBER, RobustKernel.CAUCHY])
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(sample=approach_states)
def test_vision_pose_prior_factor_equals_the_custom_factor(robust, sample):
    from fusion.factors.vision import vision_pose_prior_factor

    pose, _, _, rng = _state(sample)
    vals = _values(pose, np.zeros(3), 0.0)
    R_meas, p_meas = _rand_pose_meas(rng)
    p_cam = np.asarray(pose.translation()) + pose.rotation().matrix() @ p_CinB
    p_meas = p_meas * 0.05 + R_NtoR @ p_cam  # a fix near the camera: a plausible residual
    cov = _random_cov(rng, 6)
    ref = vision_pose_factor(X, R_BtoC, p_CinB, R_NtoR, R_meas, p_meas, cov, robust=robust)
    fast = vision_pose_prior_factor(X, R_BtoC, p_CinB, R_NtoR, R_meas, p_meas, cov, robust=robust)
    assert isinstance(fast, gtsam.PriorFactorPose3)
    _same_system(ref, fast, vals)


def test_the_baro_consistency_hook_rejects_a_drift_with_the_whitened_innovations():
    """fusion.filter's barometer hook (``IlsBeamMonitor`` keyed "baro", the constants of
    fusion.factors.baro): a nominal run is never rejected; a 0.5 m/s drift from 4 s is rejected
    (``inconsistent``, event ``baro_consistency``) for the rest of the run, at the first attempt
    where the whitened innovations ``nu / sqrt(S)`` of the statuses fail the mean-shift test."""
    import re

    from scipy import stats

    from faults import apply_faults, context_for_simulation
    from faults.scenario import faults_from_tables
    from fusion.factors.baro import (
        BARO_CONSISTENCY_TAIL, BARO_CONSISTENCY_WINDOW, BARO_READMIT_TAIL,
    )
    from fusion.factors.ils import MEAN_SHIFT_LIMIT, MEAN_SHIFT_WINDOWS
    from fusion.outputs import AidStatus, FilterEvent

    assert (BARO_CONSISTENCY_WINDOW, BARO_CONSISTENCY_TAIL, BARO_READMIT_TAIL) == (20, 1e-3, 0.05)
    res = simulate(dataclasses.replace(SCENARIO, start_distance_m=400.0))
    t0_ns = min(r.t_ns for r in res.records)

    def run(records):
        f, out = _filter_run(res, records)
        baro = [o for o in out if isinstance(o, AidStatus) and o.sensor == "baro"]
        events = [o for o in out if isinstance(o, FilterEvent) and o.kind == "baro_consistency"]
        return f, baro, events

    f, baro, events = run(res.records)
    assert not events and "inconsistent" not in f.counts["baro"]["rejected"]
    assert f.counts["baro"]["fused"] > 300 and "baro" not in f._consistency.baro.inconsistent

    drift = faults_from_tables("test", [{"type": "baro.drift", "rate_mps": 0.5, "start_s": 4.0}])
    f, baro, events = run(apply_faults(res.records, drift, context_for_simulation(res)))
    assert len(events) == 1 and "a drift" in events[0].message, events
    # the attempts the hook tested: every status with an innovation (not before initialisation)
    # but those beyond the gate while admitted (a gross error is the gate's)
    seen = [o for o in baro if o.innovation.size and o.reason != "innovation_gate"]
    k = next(i for i, o in enumerate(seen) if o.reason == "inconsistent")
    assert events[0].t_ns == seen[k].t_ns and 4.0 < (seen[k].t_ns - t0_ns) / 1e9 < 6.0
    assert all(not o.fused and o.reason == "inconsistent" for o in seen[k:])  # never readmitted
    assert f.counts["baro"]["rejected"]["inconsistent"] == len(seen) - k
    assert f.counts["baro"]["fused"] == sum(o.fused for o in seen[:k])
    z = np.array([o.innovation[0] / math.sqrt(o.innovation_cov[0, 0]) for o in seen[:k + 1]])
    nis = z ** 2
    limit = stats.chi2.isf(BARO_CONSISTENCY_TAIL, BARO_CONSISTENCY_WINDOW)

    def verdict(j):  # the monitor's test after attempt j, from the statuses alone
        n = BARO_CONSISTENCY_WINDOW
        if j + 1 >= n and nis[j + 1 - n:j + 1].sum() > limit:
            return ("nis", n)
        for m in MEAN_SHIFT_WINDOWS:
            if m <= j + 1 and abs(z[j + 1 - m:j + 1].sum()) / math.sqrt(m) > MEAN_SHIFT_LIMIT:
                return ("shift", m)
        return None

    assert all(verdict(j) is None for j in range(k)) and verdict(k) is not None
    kind, m = verdict(k)
    assert kind == "shift"  # the one-signed drift fails the mean-shift test first
    found = re.search(r"the last (\d+) whitened innovations sum to ([-+][0-9.]+)",
                      events[0].message)
    assert found and int(found[1]) == m
    assert float(found[2]) == pytest.approx(z[k + 1 - m:].sum(), abs=0.051) and float(found[2]) > 0
    # a re-initialisation forgets the verdict (its innovations were against the dropped state)
    assert f._consistency.baro.inconsistent == {"baro"}
    f._reinitialise(keep_imu=True)
    assert not f._consistency.baro.inconsistent and not f.initialised


def _filter_run(res, records):
    """(the graph filter with default options, its outputs) after ``records`` of the simulation
    ``res`` and ``finish``."""
    from fusion.filter import NavigationFilter
    from fusion.options import FusionOptions

    f = NavigationFilter(FusionOptions(), res.scenario.runway, dict(res.metadata),
                         {c.camera.name: c.camera for c in res.scenario.cameras})
    out = []
    for r in records:
        out.extend(f.push(r))
    out.extend(f.finish())
    return f, out


def test_the_baro_test_is_held_while_gnss_is_gated_without_vision():
    """fusion.filter's barometer hook: within BARO_TEST_HOLD_S of a GNSS attempt beyond its gate
    the estimate is the suspect and the baro is not tested, unless vision is fused in as long.
    A 0.5 m/s drift with a 10 m GNSS step (gated to the end) at the same onset: caught with
    the vision fixes, fused (the hold) without them; without vision the drift alone is caught."""
    from datasets.records import CameraExposure
    from faults import apply_faults, context_for_simulation
    from faults.scenario import faults_from_tables
    from fusion.outputs import FilterEvent

    res = simulate(dataclasses.replace(SCENARIO, start_distance_m=400.0))
    ctx = context_for_simulation(res)
    drift = {"type": "baro.drift", "rate_mps": 0.5, "start_s": 4.0}
    step = {"type": "gnss.step", "offset_inN_m": [0.0, 10.0, 0.0], "start_s": 4.0}

    def run(tables, vision):
        records = apply_faults(res.records, faults_from_tables("test", tables), ctx)
        if not vision:
            records = [r for r in records if not isinstance(r, (VisionFix, CameraExposure))]
        f, out = _filter_run(res, records)
        n_events = sum(isinstance(o, FilterEvent) and o.kind == "baro_consistency" for o in out)
        return f.counts, n_events

    counts, n = run([drift, step], vision=True)
    assert counts["gnss"]["rejected"].get("innovation_gate", 0) > 40
    assert counts["vision"]["fused"] > 0
    assert n == 1 and counts["baro"]["rejected"]["inconsistent"] > 200
    counts, n = run([drift, step], vision=False)
    assert counts["gnss"]["rejected"].get("innovation_gate", 0) > 40
    assert counts.get("vision", {}).get("fused", 0) == 0
    assert n == 0 and "inconsistent" not in counts["baro"]["rejected"]
    counts, n = run([drift], vision=False)
    assert "innovation_gate" not in counts["gnss"]["rejected"]
    assert n == 1 and counts["baro"]["rejected"]["inconsistent"] > 200


def _ar1_sum_variance(m, rho):
    """var(sum of m) of a unit-variance AR(1) with coefficient rho (the exact form)."""
    return m * (1 + rho) / (1 - rho) - 2 * rho * (1 - rho ** m) / (1 - rho) ** 2


def test_the_correlated_error_monitor_uses_the_gauss_markov_null():
    """IlsBeamMonitor(correlated_sigma, correlation_s): the whitened innovations' covariance
    C = I + sigma_c^2 exp(-|dt| / tau) / sqrt(S_i S_j); at a uniform rate and a constant S
    the sum of the last m has variance m + (sigma_c^2 / S) (m (1 + rho) / (1 - rho) - 2 rho
    (1 - rho^m) / (1 - rho)^2), rho = exp(-dt / tau). What the white test rejects (twenty z of
    +1.1: 4.92) is no shift there; a larger shift is found at the attempt the exact form says."""
    from fusion.factors.ils import MEAN_SHIFT_LIMIT, MEAN_SHIFT_WINDOWS, IlsBeamMonitor

    sigma_c, tau, dt, S = 0.5, 0.5, 0.1, 1.0  # sigma_c^2 / S = 0.25
    rho = math.exp(-dt / tau)

    def feed(mon, zs, k0=0):
        return [mon.consistency("baro", z * z, z, t_ns=int(round((k0 + k) * dt * 1e9)), variance=S)
                for k, z in enumerate(zs)]

    white = IlsBeamMonitor(0, 0.0, 20, 1e-3, 0.05)
    assert [r for r, _ in [white.consistency("baro", 1.21, 1.1) for _ in range(20)]][-1]
    mon = IlsBeamMonitor(0, 0.0, 20, 1e-3, 0.05, correlated_sigma=sigma_c, correlation_s=tau)
    assert not any(r for r, _ in feed(mon, [1.1] * 200))
    # z = +2.5: found at attempt m, the first m (of 5, 10, 20) with 2.5 m / sd_m > 4.5 (m = 10:
    # 5.07, m = 5: 4.02; the window not yet full, so the NIS sum is not tested); white: 5.59 at 5
    sd = {m: math.sqrt(m + (sigma_c ** 2 / S) * _ar1_sum_variance(m, rho))
          for m in MEAN_SHIFT_WINDOWS}
    m = min(m for m in MEAN_SHIFT_WINDOWS if 2.5 * m / sd[m] > MEAN_SHIFT_LIMIT)
    assert m == 10
    mon = IlsBeamMonitor(0, 0.0, 20, 1e-3, 0.05, correlated_sigma=sigma_c, correlation_s=tau)
    out = feed(mon, [2.5] * 20)
    k = next(i for i, (r, _) in enumerate(out) if r)
    assert k + 1 == m, (k, sd)
    words = f"the last {m} whitened innovations sum to +{2.5 * m:.1f}, |sum| / sd {sd[m]:.2f}"
    assert words in out[k][1]
    # then zeros: readmitted at the first j (>= 9: a window since the rejection) whose window
    # of 20 holds few enough 2.5s, n = 19 - j: NIS 6.25 n below the 0.05 quantile and
    # |sum z| = 2.5 n below 1.96 sd_20 (the correlated sd: 7.61; sqrt(20) would hold it to j = 16)
    q05 = IlsBeamMonitor._quadratic_form_quantile(
        mon._correlation([(k * dt, 1.0) for k in range(20)]), 0.05)
    sd20 = math.sqrt(20 + (sigma_c ** 2 / S) * _ar1_sum_variance(20, rho))
    j = next(j for j in range(9, 25) if 6.25 * (19 - j) < q05 and 2.5 * (19 - j) < 1.96 * sd20)
    assert j == 14
    rej = [r for r, _ in feed(mon, [0.0] * 25, k0=20)]
    assert all(rej[:j]) and not any(rej[j:])


def test_the_correlated_error_quantile_of_the_nis_sum():
    """The NIS-sum limit of a correlated-error monitor: Pearson's three-moment quantile of
    z^T z, z ~ N(0, C): the chi-square quantile itself for C = I, within 3 % of a Monte Carlo
    quantile at 1e-3 and 0.05 for log171's calibration at 10 Hz (S = 1.26^2 and 0.5^2)."""
    from scipy import stats

    from fusion.factors.ils import IlsBeamMonitor
    from runwaynav.commands.replay import AUTOPILOT_BARO_ERROR

    q = IlsBeamMonitor._quadratic_form_quantile
    assert q(np.eye(20), 1e-3) == pytest.approx(stats.chi2.isf(1e-3, 20), rel=1e-12)
    sigma_c = AUTOPILOT_BARO_ERROR["baro_correlated_sigma_m"]
    tau = AUTOPILOT_BARO_ERROR["baro_correlation_time_s"]
    mon = IlsBeamMonitor(0, 0.0, 20, 1e-3, 0.05, correlated_sigma=sigma_c, correlation_s=tau)
    rng = np.random.default_rng(7)
    for sqrt_S in (1.26, 0.5):
        td = [(0.1 * k, 1.0 / sqrt_S) for k in range(20)]
        C = mon._correlation(td)
        t = np.arange(20) * 0.1
        expected = np.eye(20) + (sigma_c / sqrt_S) ** 2 * np.exp(-np.abs(t[:, None] - t) / tau)
        assert np.allclose(C, expected, rtol=1e-12, atol=0)
        x = (rng.standard_normal((400_000, 20)) ** 2) @ np.linalg.eigvalsh(C)
        for tail in (1e-3, 0.05):
            assert q(C, tail) == pytest.approx(np.quantile(x, 1 - tail), rel=0.03)
    # the white chi-square(20) limit (45.3) is 26 % low for S = 1.26^2 (61.0), 76 % for 0.5^2
    C = mon._correlation([(0.1 * k, 1 / 1.26) for k in range(20)])
    assert q(C, 1e-3) == pytest.approx(61.0, abs=0.05)
    assert stats.chi2.isf(1e-3, 20) < 0.75 * q(C, 1e-3)


def test_the_correlated_error_monitor_refuses_bad_settings_and_missing_inputs():
    from fusion.factors.ils import IlsBeamMonitor
    from fusion.options import FusionOptions

    for kw in ({"correlated_sigma": -0.1, "correlation_s": 1.0},
               {"correlated_sigma": 0.5, "correlation_s": 0.0},
               {"correlated_sigma": float("nan"), "correlation_s": 1.0},
               {"correlated_sigma": 0.5, "correlation_s": float("inf")}):
        with pytest.raises(ValueError):
            IlsBeamMonitor(0, 0.0, 20, 1e-3, 0.05, **kw)
    mon = IlsBeamMonitor(0, 0.0, 20, 1e-3, 0.05, correlated_sigma=0.5, correlation_s=0.5)
    with pytest.raises(ValueError, match="needs t_ns and a positive variance"):
        mon.consistency("baro", 1.0, 1.0)
    assert mon.consistency("baro", float("inf"), None) == (False, None)  # no innovation: nothing
    with pytest.raises(ValueError, match="baro_correlation_time_s > 0"):
        FusionOptions(baro_correlated_sigma_m=0.5)
    with pytest.raises(ValueError, match="baro_correlated_sigma_m must be within"):
        FusionOptions(baro_correlated_sigma_m=-1.0, baro_correlation_time_s=1.0)
    assert FusionOptions().baro_correlated_sigma_m == 0.0  # the simulator's white barometer


def test_the_baro_correlated_error_options_from_toml(tmp_path):
    from datasets.errors import ConfigError
    from fusion.options import load_fusion_options

    good = tmp_path / "good.toml"
    good.write_text("baro_correlated_sigma_m = 0.62\nbaro_correlation_time_s = 0.57\n")
    o = load_fusion_options(good)
    assert (o.baro_correlated_sigma_m, o.baro_correlation_time_s) == (0.62, 0.57)
    for text in ("baro_correlated_sigma_m = 0.5\n", "baro_correlated_sigma_m = -0.5\n",
                 "baro_correlation_time_s = nan\n"):
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(ConfigError, match="baro_correl"):
            load_fusion_options(bad)
