"""Memory and latency of the fixed-lag filter over a long flight (``python -m benchmarks fusion_soak``).

No built-in scenario lasts an hour, so a stream is generated here: a level racetrack (straight
legs of ``LEG_S``, 90 deg turns at ``TURN_RATE_DEG_S``, constant airspeed ``SPEED_MPS``) around
the built-in ``septfonds`` runway, 300 m above it, with

* IMU at 200 Hz: the body-frame specific force and rate of that flight (yaw-only attitude, so
  ``f_BinB = (0, r V, -g)`` and ``omega_BinB = (0, 0, r)`` in a turn of rate ``r``) plus the white
  noise of the ``tactical`` grade; the truth is integrated from the noiseless samples with the
  filter's own discretisation (sample held over ``[t_k, t_k+1)``), so it is exact;
* GNSS at 5 Hz (antenna at the IMU, white errors 0.3 m horizontal / 0.5 m vertical and
  0.05 m/s, reported accuracies 0.7 / 1.0 m and 0.1 m/s, 110 ms latency);
* baro at 25 Hz (ISA pressure of the true altitude plus 0.2 m white noise).

The records are generated and pushed in chunks of ``CHUNK_S`` seconds (arrival order inside a
chunk), so the stream itself never sits in memory: the resident memory is the filter's.

Reported at 1, 10 and 60 minutes of flight time (those within the duration) and at the end:
current and peak resident memory (``/proc/self/statm``, ``getrusage``), the window (state nodes,
IMU samples buffered, keys held by GTSAM, factor slots in GTSAM's graph, empty ones included),
the CPU time per flown minute, the smoother update CPU time (median, p99) since the last row
and the position error of the current state (1 Hz) against the truth since the last row
(95th percentile of its norm, mean per axis).

Duration: ``RUNWAYNAV_SOAK_MINUTES`` (default 60) when run as ``python -m benchmarks
fusion_soak`` (the benchmark runner passes no arguments to a benchmark), or ``python -m
benchmarks.bench_fusion_soak --minutes 60``.
"""
from __future__ import annotations

import argparse
import math
import os
import resource
import time
from collections.abc import Iterator

import numpy as np

from datasets import atmosphere
from datasets.records import BaroSample, GnssFix, ImuSample, Record
from datasets.runway import load_runway
from datasets.sensors.imu import IMU_GRADES
from fusion import evaluation
from fusion.filter import NavigationFilter
from fusion.options import FusionOptions
from fusion.outputs import StateEstimate

NS = 1_000_000_000
IMU_HZ = 200
GNSS_EVERY = 40  # IMU samples (5 Hz)
BARO_EVERY = 8  # IMU samples (25 Hz)
GNSS_LATENCY_NS = 110_000_000
SPEED_MPS = 70.0
LEG_S = 60.0
TURN_RATE_DEG_S = 1.5  # 90 deg in 60 s
ALTITUDE_M = 300.0
CHUNK_S = 10.0
GRAVITY_MPS2 = 9.80665
QNH_HPA = 1013.25
CHECKPOINTS_MIN = (1, 10, 60)
RUNWAY = "septfonds"


def _rss_mb() -> float:
    """Current resident set size, MB (Linux ``/proc``; NaN elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        return float("nan")


def _peak_rss_mb() -> float:
    """Peak resident set size of the process so far, MB (``ru_maxrss`` is in kB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6


class RacetrackStream:
    """The generated flight: :meth:`chunks` yields ``(records in arrival order, truth)`` per
    ``CHUNK_S`` with ``truth = (t_ns (n,), p_BinN_m (n, 3))`` at the IMU samples.

    Args:
        minutes: flight duration.
        seed: noise seed.
        frame: the runway's ``LocalFrame`` (N origin, WGS84 conversion).
        elevation_m: runway elevation AMSL (baro reference).
    """

    def __init__(self, minutes: float, seed: int, frame, elevation_m: float) -> None:
        self.n = int(round(minutes * 60.0 * IMU_HZ))
        self.dt = 1.0 / IMU_HZ
        self.rng = np.random.default_rng(seed)
        self.frame = frame
        self.elevation_m = float(elevation_m)
        g = IMU_GRADES["tactical"]
        self.sigma_f = g.accel_noise_density * math.sqrt(IMU_HZ)
        self.sigma_w = g.gyro_noise_density * math.sqrt(IMU_HZ)
        # state after the last generated sample (exact discrete kinematics)
        self.yaw = 0.0
        self.p = np.array([-5000.0, 0.0, -ALTITUDE_M])
        self.v = np.array([SPEED_MPS, 0.0, 0.0])
        self.k = 0

    def _rate(self, k: np.ndarray) -> np.ndarray:
        """Yaw rate of sample k: straight leg then turn, repeating."""
        t = k * self.dt
        in_turn = (t % (2 * LEG_S)) >= LEG_S
        return np.where(in_turn, math.radians(TURN_RATE_DEG_S), 0.0)

    def chunks(self) -> Iterator[tuple[list[Record], tuple[np.ndarray, np.ndarray]]]:
        m = int(round(CHUNK_S * IMU_HZ))
        pending_gnss: list[GnssFix] = []
        while self.k < self.n:
            k = np.arange(self.k, min(self.k + m, self.n))
            r = self._rate(k)
            yaw = self.yaw + np.concatenate([[0.0], np.cumsum(r[:-1] * self.dt)])
            c, s = np.cos(yaw), np.sin(yaw)
            a_B = np.stack([np.zeros_like(r), r * SPEED_MPS, np.zeros_like(r)], axis=1)
            a_N = np.stack([c * a_B[:, 0] - s * a_B[:, 1], s * a_B[:, 0] + c * a_B[:, 1],
                            np.zeros_like(r)], axis=1)  # g + R f, f = a_B - R^T g
            v = self.v + np.concatenate([np.zeros((1, 3)), np.cumsum(a_N[:-1] * self.dt, axis=0)])
            p = self.p + np.concatenate([np.zeros((1, 3)), np.cumsum(
                (v[:-1] * self.dt + 0.5 * a_N[:-1] * self.dt ** 2), axis=0)])
            # next chunk's start
            self.yaw = yaw[-1] + r[-1] * self.dt
            self.v = v[-1] + a_N[-1] * self.dt
            self.p = p[-1] + v[-1] * self.dt + 0.5 * a_N[-1] * self.dt ** 2
            f_B = a_B + np.array([0.0, 0.0, -GRAVITY_MPS2])
            w_B = np.stack([np.zeros_like(r), np.zeros_like(r), r], axis=1)
            f_meas = f_B + self.rng.normal(0.0, self.sigma_f, f_B.shape)
            w_meas = w_B + self.rng.normal(0.0, self.sigma_w, w_B.shape)
            t_ns = k * (NS // IMU_HZ)
            records: list[Record] = []
            for j in range(len(k)):
                t = int(t_ns[j])
                while pending_gnss and pending_gnss[0].arrival_t_ns <= t:
                    records.append(pending_gnss.pop(0))
                records.append(ImuSample(t, f_meas[j], w_meas[j]))
                kk = int(k[j])
                if kk % BARO_EVERY == 0:
                    alt = -p[j, 2] + self.rng.normal(0.0, 0.2) + self.elevation_m
                    records.append(BaroSample(t, float(atmosphere.pressure_pa(alt, QNH_HPA * 100.0)), 288.15))
                if kk % GNSS_EVERY == 0:
                    p_err = p[j] + self.rng.normal(0.0, [0.3, 0.3, 0.5])
                    lat, lon, h = self.frame.ned_to_geodetic(p_err)
                    pending_gnss.append(GnssFix(t, t + GNSS_LATENCY_NS, float(lat), float(lon), float(h),
                                                v[j] + self.rng.normal(0.0, 0.05, 3), 0.7, 1.0, 0.1))
            self.k = int(k[-1]) + 1
            yield records, (t_ns, p)


def soak(minutes: float, seed: int = 1) -> list[dict]:
    """Replay ``minutes`` of the racetrack through a default :class:`NavigationFilter`; returns
    one row per checkpoint (and the end)."""
    runway = load_runway(RUNWAY)
    metadata = {"gravity_mps2": repr(GRAVITY_MPS2), "imu_grade": "tactical",
                "gnss_p_AinB_m": "0.0,0.0,0.0", "ils_p_IinB_m": "0.0,0.0,0.0",
                "baro_qnh_reference_hpa": repr(QNH_HPA), "baro_temperature_offset_k": "0.0",
                "runway_elevation_amsl_m": repr(runway.elevation_m)}
    f = NavigationFilter(FusionOptions(), runway, metadata, {})
    stream = RacetrackStream(minutes, seed, runway.frame, runway.elevation_m)
    marks = [m for m in CHECKPOINTS_MIN if m < minutes] + [minutes]
    rows: list[dict] = []
    cpu0 = time.process_time()
    cpu_last, t_last_min, n_upd_last = cpu0, 0.0, 0
    errors: list[np.ndarray] = []
    for records, (t_truth, p_truth) in stream.chunks():
        truth = dict(zip(t_truth.tolist(), p_truth))
        for r in records:
            for o in f.push(r):
                if isinstance(o, StateEstimate) and o.t_ns % NS == 0:
                    p = truth.get(o.t_ns)
                    if p is not None:
                        errors.append(o.p_BinN_m - p)
        flown_min = stream.k / IMU_HZ / 60.0
        if marks and flown_min >= marks[0] - 1e-9:
            cpu = time.process_time()
            g = f.graph
            isam = g.smoother.getISAM2() if g is not None else None
            upd = evaluation.latency_summary(list(f.update_cpu_ms)[-max(len(f.update_cpu_ms) - n_upd_last, 1):])
            rows.append({
                "minutes": marks.pop(0), "rss_mb": _rss_mb(), "peak_rss_mb": _peak_rss_mb(),
                "nodes": len(f.timeline.nodes), "imu_buffered": len(f.timeline.imu),
                "gtsam_keys": isam.getLinearizationPoint().size() if isam is not None else 0,
                "factor_slots": isam.getFactorsUnsafe().size() if isam is not None else 0,
                "cpu_s_per_min": (cpu - cpu_last) / max(flown_min - t_last_min, 1e-9),
                "update_median_ms": upd["median"], "update_p99_ms": upd["p99"],
                "error_p95_m": (float(np.percentile(np.linalg.norm(errors, axis=1), 95))
                                if errors else float("nan")),
                "error_mean_ned_m": np.mean(errors, axis=0) if errors else np.full(3, np.nan),
                "counts": {k: v["fused"] for k, v in f.counts.items()},
            })
            cpu_last, t_last_min, n_upd_last = cpu, flown_min, len(f.update_cpu_ms)
            errors = []
    return rows


def main(minutes: float | None = None) -> None:
    if minutes is None:
        env = os.environ.get("RUNWAYNAV_SOAK_MINUTES", "60")
        try:
            minutes = float(env)
        except ValueError:
            print(f"benchmark fusion_soak: RUNWAYNAV_SOAK_MINUTES={env!r} is not a number")
            return
    if not 1.0 / 60.0 <= minutes <= 24 * 60:
        print(f"benchmark fusion_soak: {minutes} minutes is outside [1 s, 24 h]")
        return
    t0 = time.process_time()
    rows = soak(minutes)
    print(f"benchmark fusion_soak: {minutes:g} min racetrack (IMU 200 Hz, GNSS 5 Hz, baro 25 Hz), "
          f"default options, {time.process_time() - t0:.0f} s CPU")
    print("  flight min  RSS MB  peak MB  nodes  IMU buf  GTSAM keys  factor slots  CPU s/min"
          "  update CPU med/p99 ms  |err| p95 m  mean err N/E/D m")
    for r in rows:
        print(f"  {r['minutes']:10g}  {r['rss_mb']:6.1f}  {r['peak_rss_mb']:7.1f}  {r['nodes']:5d}  "
              f"{r['imu_buffered']:7d}  {r['gtsam_keys']:10d}  {r['factor_slots']:12d}  "
              f"{r['cpu_s_per_min']:9.2f}  {r['update_median_ms']:7.2f} / {r['update_p99_ms']:6.2f}"
              f"  {r['error_p95_m']:10.3f}  "
              + "/".join(f"{x:+.2f}" for x in r["error_mean_ned_m"]))
    print(f"  fused at the end: {rows[-1]['counts']}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=None, help="flight duration (default 60)")
    main(ap.parse_args().minutes)
