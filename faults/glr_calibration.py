"""Nominal distribution and power of the GNSS ramp GLR (``fusion.integrity.GnssRampTest``).

The test uses the GNSS fixes alone, so its statistic can be computed on many more approaches
than a campaign of the whole monitor affords: the fixes of seed ``s`` are those of
``datasets.simulator.simulate`` of the same scenario and seed (the same random streams: the
trajectory with its turbulence, then the receiver), without the other sensors.

    python -m faults.glr_calibration --seeds 100:300 [--window 6] [--out stats.json]

prints, per axis group (horizontal chi2_2, vertical chi2_1), the quantiles of the per-approach
maximum of the statistic over the nominal approaches, the thresholds for per-approach false
alert probabilities (from the tail fit below), and, for 0.5 m/s ramps north, east and down
from 700, 600 and 500 m, the time from the first faulty fix to the first fix whose statistic
crosses the thresholds (the monitor decides about 0.2 s later: 0.11 s latency, then the next
decision epoch).

Tail fit: the maximum over an approach of correlated chi-square statistics is modelled as
``P(max > x) = 1 - exp(-N_eff Q_k(x))``; ``N_eff`` is fitted at an upper quantile ``q`` of
the nominal maxima (``--fit-quantile``, 0.95: the upper tail was measured slightly heavier
than the fit at the median) and the threshold for a per-approach probability ``alpha`` is
``Q_k^-1(-ln(1 - alpha) / N_eff)``.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

import numpy as np
from scipy import stats

NS = 1_000_000_000
RAMPS = {"north": (0.5, 0.0, 0.0), "east": (0.0, 0.5, 0.0), "down": (0.0, 0.0, 0.5)}
ONSETS_M = (700.0, 600.0, 500.0)


def gnss_fixes(scenario_name: str, seed: int, start_distance_m: float | None = None):
    """``(scenario, sensor context, fixes)`` of one approach: the GNSS fixes of
    ``simulate(scenario, seed)`` without simulating the other sensors."""
    from datasets.scenario import load_scenario
    from datasets.sensors import SensorContext, gnss
    from datasets.simulator import fly_scenario, random_streams

    sc = load_scenario(scenario_name)
    if start_distance_m is not None:
        sc = replace(sc, start_distance_m=start_distance_m)
    sc = sc.with_seed(seed)
    _, rng = random_streams(sc)
    traj, _ = fly_scenario(sc, rng)
    ctx = SensorContext(traj, sc.runway.frame, sc.runway.elevation_m, noise=sc.noise)
    return sc, ctx, gnss.simulate(ctx, sc.gnss, rng["gnss"])


def approach_statistics(scenario_name: str, seed: int, window_s: float,
                        start_distance_m: float | None = None) -> dict:
    """The GLR statistics (raw, not divided by a threshold) per fix of one nominal approach and
    of the same approach with each ramp of :data:`RAMPS` from each onset of :data:`ONSETS_M`
    (the first 25 fixes from the onset)."""
    from fusion.integrity import GnssRampTest
    from fusion.options import FusionOptions

    fo = FusionOptions()
    sc, ctx, fixes = gnss_fixes(scenario_name, seed, start_distance_m)
    frame = sc.runway.frame
    P = np.array([frame.geodetic_to_ned(f.lat_deg, f.lon_deg, f.height_m) for f in fixes], float)
    T = np.array([f.t_ns for f in fixes], np.int64)
    D = np.array([ctx.distance_to_threshold_m(p) for p in P])

    def run(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        test = GnssRampTest(frame, window_s, fo.gnss_bias_sigma_m, fo.gnss_bias_tau_s, (1.0, 1.0))
        h, v = np.zeros(len(fixes)), np.zeros(len(fixes))
        for i, f in enumerate(fixes):
            r = test.add(int(f.t_ns), P[i] + offsets[i], np.asarray(f.v_inN_mps, float),
                         np.array([f.h_acc_m, f.h_acc_m, f.v_acc_m]), float(f.vel_acc_mps))
            if r is not None:
                h[i], v[i] = r
        return h, v

    h, v = run(np.zeros_like(P))
    out = {"seed": seed, "fixes": len(fixes), "max_h": float(h.max()), "max_v": float(v.max()),
           "ramps": {}}
    for onset_m in ONSETS_M:
        k0 = int(np.argmax(D <= onset_m))  # the first faulty fix (faults/metrics.py's onset)
        elapsed = np.where(np.arange(len(T)) >= k0, (T - T[k0]) / NS, 0.0)
        for name, rate in RAMPS.items():
            rh, rv = run(elapsed[:, None] * np.asarray(rate))
            sel = slice(k0, k0 + 25)
            out["ramps"][f"{name}@{onset_m:.0f}"] = {
                "elapsed_s": elapsed[sel].tolist(), "h": rh[sel].tolist(), "v": rv[sel].tolist()}
    return out


def tail_fit(maxima: np.ndarray, dof: int, quantile: float) -> float:
    """``N_eff`` of ``P(max > x) = 1 - exp(-N_eff Q_k(x))`` at the given quantile."""
    x = float(np.quantile(maxima, quantile))
    return float(-np.log(quantile) / stats.chi2.sf(x, dof))


def threshold(n_eff: float, dof: int, alpha: float) -> float:
    return float(stats.chi2.isf(-np.log1p(-alpha) / n_eff, dof))


def detection_times(rows: list[dict], key: str, group: str, thr: float) -> np.ndarray:
    """Elapsed time of the first fix with the statistic above ``thr`` (inf: not within 25)."""
    out = []
    for r in rows:
        x = r["ramps"][key]
        i = next((i for i, s in enumerate(x[group]) if s > thr), None)
        out.append(x["elapsed_s"][i] if i is not None else np.inf)
    return np.array(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="septfonds-wide")
    ap.add_argument("--start-distance", type=float, default=900.0)
    ap.add_argument("--seeds", default="100:300", help="first:end (end excluded)")
    ap.add_argument("--window", type=float, default=6.0)
    ap.add_argument("--fit-quantile", type=float, default=0.95)
    ap.add_argument("--alpha", type=float, default=1e-3, help="per-approach false alert, per group")
    ap.add_argument("--thresholds", default="", help="h,v to evaluate the power at (default: fitted)")
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    first, end = (int(s) for s in a.seeds.split(":"))
    rows = []
    for seed in range(first, end):
        rows.append(approach_statistics(a.scenario, seed, a.window, a.start_distance))
        print(f"seed {seed}: max h {rows[-1]['max_h']:.1f}, v {rows[-1]['max_v']:.1f}",
              file=sys.stderr, flush=True)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(rows, fh)
    thr = {}
    print(f"{len(rows)} nominal approaches, {np.mean([r['fixes'] for r in rows]):.0f} fixes each, "
          f"window {a.window:g} s")
    for group, dof in (("h", 2), ("v", 1)):
        M = np.array([r[f"max_{group}"] for r in rows])
        n_eff = tail_fit(M, dof, a.fit_quantile)
        thr[group] = threshold(n_eff, dof, a.alpha)
        qs = np.quantile(M, [0.5, 0.9, 0.99])
        print(f"{group} (chi2_{dof}): per-approach max median {qs[0]:.1f}, 90% {qs[1]:.1f}, "
              f"99% {qs[2]:.1f}, largest {M.max():.1f}; N_eff {n_eff:.0f}; threshold for "
              f"{a.alpha:g} per approach {thr[group]:.1f} ({int(np.sum(M > thr[group]))} of "
              f"{len(M)} maxima above)")
    if a.thresholds:
        thr = dict(zip("hv", (float(s) for s in a.thresholds.split(","))))
    for key in rows[0]["ramps"]:
        group = "v" if key.startswith("down") else "h"
        t = detection_times(rows, key, group, thr[group])
        print(f"ramp 0.5 m/s {key} m: first fix above {thr[group]:.1f} after median "
              f"{np.median(t):.2f} s, max {t.max():.2f} s; later than 1.8 s (decision > 2 s) in "
              f"{int(np.sum(t > 1.8 + 1e-6))} of {len(t)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
