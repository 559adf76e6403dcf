"""Simulator: exact consistency when noiseless, honest statistics when noisy, sane dynamics."""
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from datasets import atmosphere
from datasets.errors import ConfigError
from datasets.frames import R_from_quat_wxyz, euler_from_R, so3_log
from datasets.records import (BaroSample, CameraExposure, GnssFix, IlsDeviation, ImuSample,
                              VisionFix)
from datasets.scenario import load_scenario
from datasets.simulator import simulate
from datasets.strapdown import NavState, integrate
from datasets.trajectory import NS


@pytest.fixture(scope="module")
def noiseless():
    sc = replace(load_scenario("septfonds-wide"), noise=False)
    return simulate(sc)


@pytest.fixture(scope="module")
def noisy():
    return simulate(load_scenario("septfonds-wide"), seed=7)


def _truth_state(res, k):
    tr = res.trajectory
    return NavState(int(tr.t_ns[k]), tr.p_BinN_m[k], tr.v_BinN_mps[k], tr.R_BtoN[k])


def test_noiseless_strapdown_reproduces_truth_over_60s(noiseless):
    tr = noiseless.trajectory
    imu = noiseless.of_type(ImuSample)
    n = int(60 * NS / tr.dt_ns)
    assert len(imu) >= n, "the built-in approach must last at least 60 s"
    states = integrate(_truth_state(noiseless, 0), imu[:n], tr.gravity_inN_mps2)
    p = np.array([s.p_BinN_m for s in states])
    dp = np.linalg.norm(p - tr.p_BinN_m[1 : n + 1], axis=1)
    dv = np.linalg.norm(np.array([s.v_BinN_mps for s in states]) - tr.v_BinN_mps[1 : n + 1], axis=1)
    dth = max(np.linalg.norm(so3_log(s.R_BtoN.T @ tr.R_BtoN[k + 1])) for k, s in enumerate(states))
    assert dp.max() < 0.01  # the bar: 1 cm over 60 s ...
    assert dp.max() < 1e-6  # ... and in fact it is exact to rounding
    assert dv.max() < 1e-8 and dth < 1e-9
    assert states[-1].t_ns == int(tr.t_ns[n])


def test_noiseless_gtsam_preintegration_reproduces_truth(noiseless):
    gtsam = pytest.importorskip("gtsam")
    tr = noiseless.trajectory
    imu = noiseless.of_type(ImuSample)
    params = gtsam.PreintegrationParams.MakeSharedD(float(tr.gravity_inN_mps2[2]))
    params.setAccelerometerCovariance(np.eye(3) * 1e-6)
    params.setGyroscopeCovariance(np.eye(3) * 1e-8)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    dt = tr.dt_ns / NS
    for start in (0, 4000, 9000):
        pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
        for s in imu[start : start + 400]:  # 2 s windows
            pim.integrateMeasurement(s.f_BinB_mps2, s.omega_BinB_radps, dt)
        x0 = gtsam.NavState(gtsam.Rot3(tr.R_BtoN[start]), tr.p_BinN_m[start], tr.v_BinN_mps[start])
        x1 = pim.predict(x0, gtsam.imuBias.ConstantBias())
        end = start + 400
        # GTSAM's tangent-space preintegration updates the rotation to first order per step,
        # so it departs from the exact scheme by ~1e-6 rad / 1e-6 m over 2 s, far below noise
        assert np.linalg.norm(x1.position() - tr.p_BinN_m[end]) < 1e-4
        assert np.linalg.norm(x1.velocity() - tr.v_BinN_mps[end]) < 1e-4
        assert np.linalg.norm(so3_log(x1.attitude().matrix().T @ tr.R_BtoN[end])) < 1e-5


def test_state_at_matches_samples_and_interpolates_exactly(noiseless):
    tr = noiseless.trajectory
    k = 1234
    s = tr.state_at(int(tr.t_ns[k]))
    np.testing.assert_array_equal(s.p_BinN_m, tr.p_BinN_m[k])
    # halfway through a step, integrating the first half matches
    mid = tr.state_at(int(tr.t_ns[k]) + tr.dt_ns // 2)
    imu = noiseless.of_type(ImuSample)[k]
    half = integrate(_truth_state(noiseless, k), [imu], tr.gravity_inN_mps2,
                     t_end_ns=int(tr.t_ns[k]) + tr.dt_ns // 2)[0]
    np.testing.assert_allclose(half.p_BinN_m, mid.p_BinN_m, atol=1e-12)
    np.testing.assert_allclose(half.R_BtoN, mid.R_BtoN, atol=1e-14)
    with pytest.raises(ValueError):
        tr.state_at(int(tr.t_ns[-1]) + 1)


def test_noiseless_sensors_are_exact(noiseless):
    res = noiseless
    frame = res.scenario.runway.frame
    tr = res.trajectory
    lever = np.array(res.scenario.gnss.p_AinB_m)
    fixes = res.of_type(GnssFix)
    assert len(fixes) > 300
    for f in fixes[::25]:
        s = tr.state_at(f.t_ns)
        p_A = s.p_BinN_m + s.R_BtoN @ lever
        np.testing.assert_allclose(frame.geodetic_to_ned(f.lat_deg, f.lon_deg, f.height_m), p_A, atol=1e-4)
        assert f.arrival_t_ns - f.t_ns == 110_000_000
    elev = res.scenario.runway.elevation_m
    for b in res.of_type(BaroSample)[::50]:
        alt = elev - tr.state_at(b.t_ns).p_BinN_m[2]
        assert atmosphere.altitude_m(b.pressure_pa, 1013.25e2) == pytest.approx(alt, abs=1e-6)
    ils = res.scenario.runway.ils
    for d in res.of_type(IlsDeviation)[::50]:
        s = tr.state_at(d.t_ns)
        p_R = frame.ned_to_runway(s.p_BinN_m + s.R_BtoN @ np.array(res.scenario.ils.p_IinB_m))
        assert d.loc_ddm == pytest.approx(float(ils.localizer_ddm(p_R)), abs=1e-12)
        assert d.gs_ddm == pytest.approx(float(ils.glideslope_ddm(p_R)), abs=1e-12)
    cam = res.scenario.cameras[0].camera
    vfix = res.of_type(VisionFix)
    assert len(vfix) > 50
    for v in vfix[::10]:
        s = tr.state_at(v.t_ns)
        R_CtoR = frame.R_NtoR @ s.R_BtoN @ cam.extrinsics.R_BtoC.T
        p_CinR = frame.ned_to_runway(s.p_BinN_m + s.R_BtoN @ cam.extrinsics.p_CinB_m)
        np.testing.assert_allclose(v.p_CinR_m, p_CinR, atol=1e-9)
        np.testing.assert_allclose(R_from_quat_wxyz(v.q_CtoR_wxyz), R_CtoR, atol=1e-9)
        # key features are the projections of (-W/2,0,0), (W/2,0,0) and the direction (0,0,1)
        K = cam.intrinsics.K
        W = res.scenario.runway.marker.runway_width_m
        for i, P in enumerate(([-W / 2, 0, 0], [W / 2, 0, 0])):
            pc = R_CtoR.T @ (np.array(P) - p_CinR)
            np.testing.assert_allclose(v.uv_key_px[i], (K @ pc)[:2] / pc[2], atol=1e-6)
        d = K @ (R_CtoR.T @ [0, 0, 1.0])
        np.testing.assert_allclose(v.uv_key_px[2], d[:2] / d[2], atol=1e-6)


def test_truth_biases_zero_when_noiseless(noiseless):
    assert all(not t.b_acc_mps2.any() and not t.b_gyro_radps.any() for t in noiseless.truth[::100])
    assert all(abs(t.b_baro_m) < 1e-6 for t in noiseless.truth[::100])


def test_approach_dynamics_are_realistic(noisy):
    sc, tr = noisy.scenario, noisy.trajectory
    frame = sc.runway.frame
    p_R = frame.ned_to_runway(tr.p_BinN_m)
    assert -p_R[0, 2] == pytest.approx(sc.start_distance_m)
    assert -p_R[-1, 2] == pytest.approx(sc.end_distance_m, abs=1.0)
    # the pilot removes the initial offsets: on the path at the end within a few metres
    h_path = (sc.aim_z_m - p_R[:, 2]) * np.tan(np.radians(sc.glide_path_deg))
    assert p_R[0, 0] == pytest.approx(sc.lateral_offset_m)
    assert abs(p_R[-1, 0]) < 4.0
    assert abs(-p_R[-1, 1] - h_path[-1]) < 4.0
    rpy = np.degrees([euler_from_R(R) for R in tr.R_BtoN[::20]])
    assert np.abs(rpy[:, 0]).max() < sc.aircraft.max_bank_deg + 5
    assert -8 < rpy[:, 1].min() and rpy[:, 1].max() < 15  # light turbulence on a 60 kg UAV
    # coordinated flight: little side force compared with the bank-induced lateral force
    assert np.sqrt(np.mean(tr.f_BinB_mps2[:, 1] ** 2)) < 0.3
    speed_air = np.linalg.norm(tr.v_BinN_mps - np.array(sc.wind_inN_mps), axis=1)
    assert abs(np.median(speed_air) - sc.airspeed_mps) < 1.0
    # smooth: no step in specific force between consecutive samples beyond turbulence levels
    assert np.abs(np.diff(tr.f_BinB_mps2, axis=0)).max() < 0.5


def test_imu_noise_matches_grade(noisy):
    from datasets.sensors.imu import IMU_GRADES
    g = IMU_GRADES[noisy.scenario.imu.grade]
    tr = noisy.trajectory
    imu = noisy.of_type(ImuSample)
    truth = noisy.truth
    f = np.array([s.f_BinB_mps2 for s in imu]) - tr.f_BinB_mps2
    b = np.array([t.b_acc_mps2 for t in truth[: len(imu)]])
    resid = f - b
    rate = NS / tr.dt_ns
    np.testing.assert_allclose(resid.std(axis=0), g.accel_noise_density * np.sqrt(rate), rtol=0.05)
    w = np.array([s.omega_BinB_radps for s in imu]) - tr.omega_BinB_radps
    bw = np.array([t.b_gyro_radps for t in truth[: len(imu)]])
    np.testing.assert_allclose((w - bw).std(axis=0), g.gyro_noise_density * np.sqrt(rate), rtol=0.05)


def _with_camera(sc, **changes):
    return replace(sc, cameras=tuple(replace(c, **changes) for c in sc.cameras))


def _pose_errors(res):
    """(t_s, pose error in the tangent of the true camera pose (rot, trans in C), fix, true
    R_CtoR, true p_CinR_m) per fix."""
    frame, tr = res.scenario.runway.frame, res.trajectory
    cam = res.scenario.cameras[0].camera
    out = []
    for v in res.of_type(VisionFix):
        s = tr.state_at(v.t_ns)
        R_true = frame.R_NtoR @ s.R_BtoN @ cam.extrinsics.R_BtoC.T
        p_true = frame.ned_to_runway(s.p_BinN_m + s.R_BtoN @ cam.extrinsics.p_CinB_m)
        R_m = R_from_quat_wxyz(v.q_CtoR_wxyz)
        e = np.concatenate([so3_log(R_true.T @ R_m), R_true.T @ (v.p_CinR_m - p_true)])
        out.append((v.t_ns / NS, e, v, R_true, p_true))
    return out


def _whitened_errors(res):
    rows = _pose_errors(res)
    t = np.array([r[0] for r in rows])
    w = np.array([np.linalg.solve(np.linalg.cholesky(r[2].cov_pose), r[1]) for r in rows])
    lag = np.isclose(t[1:] - t[:-1], 0.1, atol=1e-3)  # consecutive fixes 0.1 s apart
    return w, np.mean(w[1:][lag] * w[:-1][lag], axis=0)


@pytest.mark.parametrize("rho0", [0.8, 0.0])
def test_vision_fix_errors_are_correlated_as_configured(rho0):
    """``correlated_fraction``: the whitened pose error ``L^-1 d`` (``L L^T = cov_pose``) keeps
    unit variance per component, and its correlation over consecutive fixes is
    ``rho_k^2 exp(-dt / tau)`` (a short tau here, for many independent stretches in one
    approach; on seeds 11-14: 0.48-0.67 for the expected 0.52, |.| < 0.1 where rho is 0)."""
    sc = _with_camera(load_scenario("septfonds-narrow"), correlated_fraction=(rho0, 0, 0, 0, 0, 0),
                      correlated_tau_s=0.5)
    w, prod = _whitened_errors(simulate(sc, seed=11))
    assert len(w) > 250
    assert np.all(np.abs(np.mean(w * w, axis=0) - 1.0) < 0.3), np.mean(w * w, axis=0)
    assert abs(prod[0] - rho0 ** 2 * np.exp(-0.1 / 0.5)) < 0.2, prod
    assert np.all(np.abs(prod[1:]) < 0.15), prod  # the white components


def test_vision_fixes_are_consistent_nees(noisy):
    # white fixes (correlated_fraction 0): the mean of n independent chi-square(6) NEES; with
    # the default correlated share the fixes of one approach are not independent samples
    noisy = simulate(_with_camera(noisy.scenario, correlated_fraction=0.0), seed=7)
    cam = noisy.scenario.cameras[0].camera
    nees, nis = [], []
    for _, e, v, R_true, p_true in _pose_errors(noisy):
        nees.append(e @ np.linalg.solve(v.cov_pose, e))
        K = cam.intrinsics.K
        W = noisy.scenario.runway.marker.runway_width_m
        uv = []
        for P in ([-W / 2, 0, 0], [W / 2, 0, 0]):
            pc = R_true.T @ (np.array(P) - p_true)
            uv.append((K @ pc)[:2] / pc[2])
        d = K @ (R_true.T @ [0, 0, 1.0])
        uv.append(d[:2] / d[2])
        ek = (v.uv_key_px - np.array(uv)).ravel()
        nis.append(ek @ np.linalg.pinv(v.cov_key, rcond=1e-10) @ ek)
    n = len(nees)
    assert n > 100
    # chi-square with 6 dof: mean 6, the mean of n samples has std sqrt(12/n)
    assert abs(np.mean(nees) - 6.0) < 4 * np.sqrt(12 / n)
    assert np.mean(nis) < 6.0 + 4 * np.sqrt(12 / n)
    d = [(v.arrival_t_ns - v.t_ns) / 1e6 for v in noisy.of_type(VisionFix)]
    assert 55 < np.mean(d) < 65 and min(d) >= 20


def test_gnss_errors_match_reported_accuracy():
    # many short runs so the correlated error is sampled often enough
    sc = replace(load_scenario("septfonds-wide"), start_distance_m=400.0, cameras=())
    z = []
    for seed in range(12):
        res = simulate(sc, seed=seed)
        frame, tr = sc.runway.frame, res.trajectory
        lever = np.array(sc.gnss.p_AinB_m)
        for f in res.of_type(GnssFix)[::10]:
            s = tr.state_at(f.t_ns)
            e = frame.geodetic_to_ned(f.lat_deg, f.lon_deg, f.height_m) - (s.p_BinN_m + s.R_BtoN @ lever)
            z.append(e / np.array([f.h_acc_m, f.h_acc_m, f.v_acc_m]))
    z = np.array(z)
    assert 0.6 < np.sqrt(np.mean(z**2)) < 1.4


def test_timing_of_records(noisy):
    recs = noisy.records
    arr = [getattr(r, "arrival_t_ns", r.t_ns) for r in recs]
    assert arr == sorted(arr)
    imu_t = {s.t_ns for s in noisy.of_type(ImuSample)}
    exps = noisy.of_type(CameraExposure)
    assert exps and all(e.t_ns not in imu_t for e in exps)  # exposures fall between IMU samples
    assert all(0 < e.arrival_t_ns - e.t_ns <= 2_000_000 for e in exps)
    assert np.all(np.diff([e.t_ns for e in exps]) == 100_000_000)
    # every vision fix refers to an announced exposure of the same time
    by_id = {(e.camera, e.frame_id): e.t_ns for e in exps}
    assert all(by_id[(v.camera, v.frame_id)] == v.t_ns for v in noisy.of_type(VisionFix))


def test_same_seed_same_run_and_streams_are_independent():
    sc = replace(load_scenario("septfonds-wide"), start_distance_m=300.0)
    a, b = simulate(sc, seed=3), simulate(sc, seed=3)
    assert a.records == b.records
    c = simulate(sc, seed=4)
    assert a.of_type(GnssFix) != c.of_type(GnssFix)
    no_ils = simulate(replace(sc, ils=None), seed=3)
    assert no_ils.of_type(GnssFix) == a.of_type(GnssFix)
    assert no_ils.of_type(ImuSample) == a.of_type(ImuSample)
    assert not no_ils.of_type(IlsDeviation)


def test_gnss_loss_scenario_has_no_fixes_inside_600m():
    sc = load_scenario("septfonds-gnss-loss")
    sc = replace(sc, start_distance_m=900.0)
    res = simulate(sc)
    frame = sc.runway.frame
    fixes = res.of_type(GnssFix)
    d = [-frame.geodetic_to_runway(f.lat_deg, f.lon_deg, f.height_m)[2] for f in fixes]
    assert fixes and min(d) > 595.0
    assert res.of_type(ImuSample)[-1].t_ns > fixes[-1].t_ns + 10 * NS


@pytest.mark.parametrize("name", ["septfonds-narrow", "septfonds-wide", "septfonds-gnss-loss",
                                  "loan09-c2land"])
def test_builtin_scenarios_fly(name):
    sc = load_scenario(name)
    assert sc.cameras
    res = simulate(replace(sc, start_distance_m=700.0))
    assert res.of_type(VisionFix), f"{name}: the marker is never detected"
    assert res.trajectory.duration_s > 15


@pytest.mark.parametrize("aircraft", ["airliner", "light", "k50"])
def test_aircraft_classes_fly(tmp_path, aircraft):
    f = tmp_path / "s.toml"
    f.write_text(f'[approach]\naircraft = "{aircraft}"\nstart_distance_m = 800\n'
                 'lateral_offset_m = 20\n[wind]\nturbulence = "moderate"\n')
    res = simulate(load_scenario(f))
    v = np.linalg.norm(res.trajectory.v_BinN_mps, axis=1)
    assert abs(np.median(v) - res.scenario.aircraft.approach_airspeed_mps) < 3.0
    assert np.all(np.isfinite(res.trajectory.p_BinN_m))


BAD = {
    "unknown key": ("[approach]\nrunwya = 'septfonds'\n", "approach.runwya", "unknown key"),
    "wrong type": ("[approach]\nstart_distance_m = 'far'\n", "approach.start_distance_m", ""),
    "out of range": ("[approach]\nglide_path_deg = 45\n", "approach.glide_path_deg", ""),
    "bad runway": ("[approach]\nrunway = 'nowhere'\n", "approach.runway", "nowhere"),
    "bad grade": ("[imu]\ngrade = 'magic'\n", "imu.grade", ""),
    "start before end": ("[approach]\nstart_distance_m = 40\n", "approach.start_distance_m", ""),
    "bad outage": ("[[gnss.outage]]\nfrom_distance_m = 100\nto_distance_m = 500\n", "gnss.outage[0]", ""),
    "dup camera": ("[[camera]]\nmodel='c2land'\n[[camera]]\nmodel='c2land'\n", "camera[1].name", "duplicate"),
    "nan": ("[wind]\nnorth_mps = nan\n", "wind.north_mps", ""),
    "camera file": ("[[camera]]\nmodel = 'missing.toml'\n", "camera[0].model", "missing.toml"),
    "correlated share": ("[[camera]]\nmodel='c2land'\ncorrelated_fraction = [0.7, 0.1]\n",
                         "camera[0].correlated_fraction", ""),
    "correlated share 1": ("[[camera]]\nmodel='c2land'\ncorrelated_fraction = 1.0\n",
                           "camera[0].correlated_fraction", ""),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scenario_files_name_file_and_key(tmp_path, case):
    text, key, words = BAD[case]
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_scenario(f)
    msg = str(exc.value)
    assert str(f) in msg and key in msg and words in msg


def test_scenario_not_toml(tmp_path):
    f = tmp_path / "x.toml"
    f.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(ConfigError, match="x.toml"):
        load_scenario(f)
    with pytest.raises(ConfigError, match="built-ins"):
        load_scenario("no-such-scenario")


def test_relative_references_resolve_against_the_file(tmp_path):
    (tmp_path / "cam.toml").write_text(
        "[camera]\nwidth_px = 640\nheight_px = 480\nfx_px = 500\nfy_px = 500\n"
        "cx_px = 319.5\ncy_px = 239.5\n")
    f = tmp_path / "s.toml"
    f.write_text("[[camera]]\nmodel = 'cam.toml'\nname = 'mine'\n")
    sc = load_scenario(f)
    assert sc.cameras[0].camera.name == "mine" and sc.cameras[0].camera.intrinsics.width_px == 640
    assert Path(sc.source) == f
