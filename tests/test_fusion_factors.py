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
