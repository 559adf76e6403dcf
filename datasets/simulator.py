"""The synthetic approach simulator: scenario -> truth trajectory -> sensor records.

``simulate(scenario)`` flies the approach (``datasets.trajectory``), runs every sensor model of
``datasets.sensors`` on the truth and returns a :class:`SimulationResult` holding the records
(sorted by arrival time, as a consumer receives them), the truth records and the trajectory.
Image rendering plugs in through ``image_hook`` (see ``datasets.sensors.vision.ImageHook``).

Random streams: one ``numpy.random.SeedSequence`` per scenario seed, spawned into independent
streams per component (turbulence, IMU, GNSS, baro, ILS, each camera) so that switching one
sensor off does not change the others' noise.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from datasets.frames import quat_wxyz_from_R
from datasets.geodesy import normal_gravity_mps2
from datasets.records import Record, Truth
from datasets.scenario import Scenario
from datasets.sensors import SensorContext, baro, gnss, ils, imu, vision
from datasets.trajectory import NS, ApproachPlan, Trajectory, fly_approach
from datasets.turbulence import dryden_gusts

#: progress(stage, fraction_done) callback
Progress = Callable[[str, float], None]

_STREAMS = ("turbulence", "imu", "gnss", "baro", "ils", "camera")


@dataclass(frozen=True)
class SimulationResult:
    """Output of :func:`simulate`.

    Attributes:
        scenario: the scenario simulated (with the seed actually used).
        trajectory: the truth trajectory.
        records: every measurement record, sorted by arrival time (then capture time).
        truth: truth records at every IMU sample.
        metadata: string key/values describing the run (written into the MCAP).
        timings_s: wall-clock seconds per stage.
    """

    scenario: Scenario
    trajectory: Trajectory
    records: list[Record]
    truth: list[Truth]
    metadata: dict[str, str]
    timings_s: dict[str, float] = field(default_factory=dict)

    def of_type(self, kind: type) -> list[Any]:
        return [r for r in self.records if isinstance(r, kind)]

    def write_mcap(self, path: str | Path, with_truth: bool = True) -> Path:
        """Write the records (and truth) to an MCAP file; returns the path."""
        from datasets.logs.mcap_log import McapLogWriter

        out = Path(path)
        with McapLogWriter(out, metadata=self.metadata) as writer:
            items: list[Record] = list(self.records)
            if with_truth:
                items = sorted(items + list(self.truth), key=_arrival)
            for rec in items:
                writer.write(rec)
        return out


def _arrival(rec: Record) -> tuple[int, int]:
    return (getattr(rec, "arrival_t_ns", rec.t_ns), rec.t_ns)


def random_streams(sc: Scenario) -> tuple[dict[str, np.random.SeedSequence],
                                          dict[str, np.random.Generator]]:
    """One independent seed sequence and generator per stream (:data:`_STREAMS`) from the
    scenario's seed, so a sensor's noise does not change when another sensor's settings do."""
    streams = dict(zip(_STREAMS, np.random.SeedSequence(sc.seed).spawn(len(_STREAMS))))
    return streams, {k: np.random.default_rng(v) for k, v in streams.items()}


def fly_scenario(sc: Scenario, rng: dict[str, np.random.Generator]):
    """``(truth trajectory, gravity m/s^2)`` of the scenario's approach (guidance, Dryden gusts
    from ``rng["turbulence"]`` when the scenario is noisy)."""
    from dataclasses import replace

    frame = sc.runway.frame
    g = normal_gravity_mps2(frame.lat_deg, frame.height_m)
    plan = ApproachPlan(
        start_distance_m=sc.start_distance_m, end_distance_m=sc.end_distance_m,
        glide_path_deg=sc.glide_path_deg, aim_z_m=sc.aim_z_m,
        lateral_offset_m=sc.lateral_offset_m, vertical_offset_m=sc.vertical_offset_m,
        correction_time_s=sc.correction_time_s, wind_inN_mps=sc.wind_inN_mps,
        imu_rate_hz=sc.imu_rate_hz,
    )
    aircraft = replace(sc.aircraft, approach_airspeed_mps=sc.airspeed_mps)
    ground_speed = max(sc.airspeed_mps - np.hypot(*sc.wind_inN_mps[:2]), 5.0)
    n_max = int((sc.start_distance_m - sc.end_distance_m) / ground_speed * 1.5 * sc.imu_rate_hz) + 10
    gusts = None
    if sc.noise and sc.turbulence.w20_mps > 0:
        mean_height = 0.5 * (sc.start_distance_m + sc.end_distance_m + 2 * sc.aim_z_m) * np.tan(
            np.radians(sc.glide_path_deg))
        gusts = dryden_gusts(n_max, plan.dt_ns / NS, sc.airspeed_mps, mean_height,
                             sc.turbulence.w20_mps, rng["turbulence"])
    return fly_approach(plan, aircraft, frame.R_NtoR, g, gusts_inR_mps=gusts, max_steps=n_max), g


def simulate(
    scenario: Scenario,
    seed: int | None = None,
    image_hook: vision.ImageHook | None = None,
    progress: Progress | None = None,
) -> SimulationResult:
    """Simulate one approach. ``seed`` overrides the scenario's."""
    sc = scenario if seed is None else scenario.with_seed(seed)
    streams, rng = random_streams(sc)
    timings: dict[str, float] = {}
    report = progress or (lambda stage, frac: None)

    runway = sc.runway
    frame = runway.frame
    t = time.perf_counter()
    report("trajectory", 0.0)
    traj, g = fly_scenario(sc, rng)
    timings["trajectory"] = time.perf_counter() - t

    ctx = SensorContext(traj, frame, runway.elevation_m, noise=sc.noise)
    records: list[Record] = []
    metadata: dict[str, str] = {
        "generator": "runwaynav simulate", "scenario": sc.name, "scenario_source": sc.source,
        "seed": str(sc.seed), "noise": str(sc.noise).lower(), "runway": runway.name,
        "aircraft": sc.aircraft.name, "gravity_mps2": repr(g),
        "origin_lat_deg": repr(frame.lat_deg), "origin_lon_deg": repr(frame.lon_deg),
        "origin_height_m": repr(frame.height_m), "heading_deg": repr(float(np.degrees(frame.heading_rad))),
        "imu_rate_hz": repr(sc.imu_rate_hz), "imu_grade": sc.imu.grade,
        "duration_s": repr(traj.duration_s),
    }

    t = time.perf_counter(); report("imu", 0.2)
    imu_out = imu.simulate(ctx, sc.imu, rng["imu"])
    records += imu_out.samples
    timings["imu"] = time.perf_counter() - t

    b_baro = np.zeros(len(traj.t_ns))
    if sc.gnss is not None:
        t = time.perf_counter(); report("gnss", 0.35)
        records += gnss.simulate(ctx, sc.gnss, rng["gnss"])
        metadata["gnss_p_AinB_m"] = ",".join(repr(v) for v in sc.gnss.p_AinB_m)
        metadata["gnss_latency_ms"] = repr(sc.gnss.latency_ms)
        timings["gnss"] = time.perf_counter() - t
    if sc.baro is not None:
        t = time.perf_counter(); report("baro", 0.45)
        bo = baro.simulate(ctx, sc.baro, rng["baro"])
        records += bo.samples
        if len(bo.t_ns):
            b_baro = np.interp(traj.t_ns.astype(float), bo.t_ns.astype(float), bo.b_baro_m)
        metadata["baro_qnh_reference_hpa"] = repr(bo.qnh_reference_hpa)
        metadata["baro_temperature_offset_k"] = repr(bo.dT_reference_k)
        metadata["runway_elevation_amsl_m"] = repr(runway.elevation_m)
        timings["baro"] = time.perf_counter() - t
    if sc.ils is not None and runway.ils is not None:
        t = time.perf_counter(); report("ils", 0.55)
        records += ils.simulate(ctx, sc.ils, runway.ils, rng["ils"])
        metadata["ils_p_IinB_m"] = ",".join(repr(v) for v in sc.ils.p_IinB_m)
        timings["ils"] = time.perf_counter() - t
    cam_rngs = [np.random.default_rng(s) for s in streams["camera"].spawn(max(len(sc.cameras), 1))]
    for i, cam_opt in enumerate(sc.cameras):
        t = time.perf_counter(); report(f"camera {cam_opt.camera.name}", 0.6 + 0.3 * i / len(sc.cameras))
        vo = vision.simulate(ctx, cam_opt, runway, cam_rngs[i], image_hook=image_hook)
        records += vo.exposures + vo.fixes + vo.frames
        metadata[f"camera_{cam_opt.camera.name}"] = cam_opt.camera.name
        timings[f"camera {cam_opt.camera.name}"] = time.perf_counter() - t

    t = time.perf_counter(); report("truth", 0.9)
    n = len(traj.f_BinB_mps2)
    q_BtoN = quat_wxyz_from_R(traj.R_BtoN)
    truth = [
        Truth(
            t_ns=int(traj.t_ns[k]), p_BinN_m=traj.p_BinN_m[k], v_BinN_mps=traj.v_BinN_mps[k],
            q_BtoN_wxyz=q_BtoN[k],
            b_acc_mps2=imu_out.b_acc_mps2[min(k, n - 1)], b_gyro_radps=imu_out.b_gyro_radps[min(k, n - 1)],
            b_baro_m=float(b_baro[k]),
        )
        for k in range(len(traj.t_ns))
    ]
    records.sort(key=_arrival)
    timings["truth"] = time.perf_counter() - t
    report("done", 1.0)
    return SimulationResult(sc, traj, records, truth, metadata, timings)
